//! PLY (Stanford polygon file) point clouds: the reader for all three encodings and the
//! binary little-endian writer.
//!
//! PLY is where SfM and MVS tools (COLMAP, OpenMVS, CloudCompare, MeshLab) put dense clouds,
//! and it is the format of citydiff's change layer. In the data flow this module sits at both
//! ends: [`PlyReader`] feeds a cloud into ingest chunk by chunk, and [`write_ply`] /
//! [`PlyWriter`] write results with arbitrary extra properties.
//!
//! # Reading
//!
//! [`PlyReader`] streams the `vertex` element; every other element (faces, edges, a camera
//! block) is skipped, before or after the vertices, but still checked: a text instance must
//! hold one valid value per property, a binary one must fit in the file, and a file cut short
//! in its faces is refused as truncated once the vertices are read. Properties may come in any
//! order and have any scalar type (`char`..`double` and `int8`..`float64`, plus the `int64`/`uint64`
//! extension). Names map to the [`Cloud`] columns:
//!
//! | column | PLY property names |
//! |---|---|
//! | position | `x`, `y`, `z` (required) |
//! | colour | `red`/`green`/`blue`, `r`/`g`/`b`, `diffuse_red`/... (all three needed); `uchar` as is, `ushort` `>> 8`, `float`/`double` in 0..1 scaled by 255, other integers clamped to 0..255 |
//! | normal | `nx`/`ny`/`nz`, `normal_x`/... (all three needed) |
//! | intensity | `intensity`, `scalar_intensity` (rounded, clamped to 0..65535) |
//! | track length | `track_len`, `track_length`, `track`, `num_observations`, `scalar_track_length` (rounded; a value outside 0..4294967295 is an error naming the vertex) |
//! | classification | `classification`, `class`, `scalar_classification` (clamped to 0..255) |
//! | GPS time | `gps_time`, `scalar_gps_time` |
//! | point id | `point_id` of an integer type; otherwise the 0-based vertex index |
//!
//! Every other vertex property (and a second property for a column already taken) is kept as
//! a [`crate::cloud::ScalarField`] with its file type. A `comment crs EPSG:NNNN`,
//! `comment crs EPSG:H+V` (compound, with the vertical CRS that gives z's unit),
//! `comment crs <WKT>` or `comment crs +proj=...` header line gives [`CloudInfo::crs`].
//!
//! Binary records are decoded column by column straight from a large read buffer (one tight
//! loop per property), which is what makes the reader fast; ascii lines are parsed into the
//! same little-endian record layout and decoded by the same code, so all three encodings
//! convert values identically.
//!
//! # Writing
//!
//! [`write_ply`] writes a whole cloud, [`PlyWriter`] writes chunk by chunk and patches the
//! vertex count at the end; both write `binary_little_endian` through a temporary file that is
//! renamed into place, and both take an explicit property list ([`PlyProperty`]), so a fixed
//! public layout (the change layer) is written byte for byte. [`default_properties`] gives the
//! list for a schema.
//!
//! ```
//! use citydiff::cloud::{Cloud, Schema};
//! use citydiff::io::{ply, PointReader};
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("a.ply");
//! let mut cloud = Cloud::default();
//! cloud.push_xyz([500_000.25, 4_000_000.5, 12.0], 0);
//! let props = ply::default_properties(&cloud.schema());
//! ply::write_ply(&path, &cloud, &props, &[ply::crs_comment(&citydiff::crs::Crs::from_epsg(32633)).unwrap()])?;
//! let mut r = ply::PlyReader::open(&path)?;
//! assert_eq!(r.info().crs.as_ref().and_then(|c| c.epsg), Some(32633));
//! let mut chunk = Cloud::default();
//! assert_eq!(r.read_chunk(&mut chunk, 1024)?, 1);
//! assert_eq!(chunk.xyz[0], [500_000.25, 4_000_000.5, 12.0]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::{shorten, show_value, CloudInfo, Format, IoError, Location, PointReader};
use crate::cloud::{Cloud, ScalarType, Schema};
use crate::crs::Crs;

/// Largest header accepted, in bytes (a WKT comment is a few kB).
const MAX_HEADER_BYTES: u64 = 16 << 20;
/// Longest text line accepted, header or data, in bytes.
pub(crate) const MAX_LINE_BYTES: usize = 1 << 20;
/// Size of one decode batch in bytes: small enough that the batch and the columns it fills
/// stay in the L2 cache, large enough that a read call moves a lot of data.
pub(crate) const BATCH_BYTES: usize = 1 << 18;
/// Width of the zero-padded vertex count [`PlyWriter`] patches when it finishes.
const COUNT_SLOT_DIGITS: usize = 20;

// ---------------------------------------------------------------------------------------
// Shared columnar decoding (also used by the PCD reader).
// ---------------------------------------------------------------------------------------

/// The cloud column a decoded file value goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dest {
    /// Position component 0..3.
    Coord(usize),
    /// Colour channel 0..3, converted by the value's type (see the module docs).
    Color(usize),
    /// PCL's packed colour: the 4 bytes read as a `u32` holding `0x00RRGGBB` (alpha ignored).
    PackedRgb,
    /// Normal component 0..3.
    Normal(usize),
    Intensity,
    TrackLen,
    Classification,
    GpsTime,
    /// The cloud's `point_id` (integer types only; negative values are an error).
    PointId,
    /// Extra field number n of the schema.
    Extra(usize),
    /// Read past (PCD padding).
    Skip,
}

/// One value of a fixed-size record: its type, byte offset in the record and destination.
#[derive(Debug, Clone)]
pub(crate) struct Column {
    /// Name as in the file (extras keep it).
    pub name: String,
    pub ty: ScalarType,
    /// Byte offset of the value in a row-major record.
    pub offset: usize,
    pub dest: Dest,
}

/// Numbers the `Extra` destinations in column order and returns the schema they give.
pub(crate) fn finish_columns(columns: &mut [Column]) -> Schema {
    let mut schema = Schema::default();
    for c in columns.iter_mut() {
        match c.dest {
            Dest::Color(_) | Dest::PackedRgb => schema.color = true,
            Dest::Normal(_) => schema.normal = true,
            Dest::Intensity => schema.intensity = true,
            Dest::TrackLen => schema.track_len = true,
            Dest::Classification => schema.classification = true,
            Dest::GpsTime => schema.gps_time = true,
            Dest::Extra(_) => {
                c.dest = Dest::Extra(schema.extra.len());
                schema.extra.push((c.name.clone(), c.ty));
            }
            Dest::Coord(_) | Dest::PointId | Dest::Skip => {}
        }
    }
    schema
}

/// A fixed-width value read from raw bytes.
trait Sample: Copy {
    fn read<const BE: bool>(rec: &[u8], off: usize) -> Self;
    /// The value as an unsigned id, `None` for negative values and floats.
    fn to_u64(self) -> Option<u64>;
}

/// `N` bytes at `off` of `rec`, zeros if out of range (never the case for a valid layout).
#[inline(always)]
fn arr<const N: usize>(rec: &[u8], off: usize) -> [u8; N] {
    let mut a = [0u8; N];
    if let Some(s) = rec.get(off..off + N) {
        a.copy_from_slice(s);
    }
    a
}

macro_rules! sample_int {
    ($($t:ty),*) => {$(
        impl Sample for $t {
            #[inline(always)]
            fn read<const BE: bool>(rec: &[u8], off: usize) -> Self {
                let a = arr(rec, off);
                if BE { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }
            }
            #[inline(always)]
            fn to_u64(self) -> Option<u64> {
                u64::try_from(self).ok()
            }
        }
    )*};
}
sample_int!(i8, u8, i16, u16, i32, u32, i64, u64);

macro_rules! sample_float {
    ($($t:ty),*) => {$(
        impl Sample for $t {
            #[inline(always)]
            fn read<const BE: bool>(rec: &[u8], off: usize) -> Self {
                let a = arr(rec, off);
                if BE { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }
            }
            #[inline(always)]
            fn to_u64(self) -> Option<u64> {
                None
            }
        }
    )*};
}
sample_float!(f32, f64);

/// Runs `f` over one value of every record: the innermost loop of every reader here.
#[inline(always)]
fn run<T: Sample, const BE: bool, D>(
    data: &[u8],
    stride: usize,
    off: usize,
    dst: &mut [D],
    mut f: impl FnMut(&mut D, T),
) {
    if stride == 0 {
        return;
    }
    for (d, rec) in dst.iter_mut().zip(data.chunks_exact(stride)) {
        f(d, T::read::<BE>(rec, off));
    }
}

/// Dispatches on the file type once, then runs `f` with every value as `f64`.
fn each_f64<D>(
    ty: ScalarType,
    big_endian: bool,
    data: &[u8],
    stride: usize,
    off: usize,
    dst: &mut [D],
    mut f: impl FnMut(&mut D, f64),
) {
    macro_rules! go {
        ($t:ty) => {
            if big_endian {
                run::<$t, true, D>(data, stride, off, dst, |d, v| f(d, v as f64))
            } else {
                run::<$t, false, D>(data, stride, off, dst, |d, v| f(d, v as f64))
            }
        };
    }
    match ty {
        ScalarType::I8 => go!(i8),
        ScalarType::U8 => go!(u8),
        ScalarType::I16 => go!(i16),
        ScalarType::U16 => go!(u16),
        ScalarType::I32 => go!(i32),
        ScalarType::U32 => go!(u32),
        ScalarType::I64 => go!(i64),
        ScalarType::U64 => go!(u64),
        ScalarType::F32 => go!(f32),
        ScalarType::F64 => go!(f64),
    }
}

/// Dispatches on the file type once, then runs `f` with every value as an exact id.
fn each_id<D>(
    ty: ScalarType,
    big_endian: bool,
    data: &[u8],
    stride: usize,
    off: usize,
    dst: &mut [D],
    mut f: impl FnMut(&mut D, Option<u64>),
) {
    macro_rules! go {
        ($t:ty) => {
            if big_endian {
                run::<$t, true, D>(data, stride, off, dst, |d, v: $t| f(d, v.to_u64()))
            } else {
                run::<$t, false, D>(data, stride, off, dst, |d, v: $t| f(d, v.to_u64()))
            }
        };
    }
    match ty {
        ScalarType::I8 => go!(i8),
        ScalarType::U8 => go!(u8),
        ScalarType::I16 => go!(i16),
        ScalarType::U16 => go!(u16),
        ScalarType::I32 => go!(i32),
        ScalarType::U32 => go!(u32),
        ScalarType::I64 => go!(i64),
        ScalarType::U64 => go!(u64),
        ScalarType::F32 => go!(f32),
        ScalarType::F64 => go!(f64),
    }
}

pub(crate) fn is_float(ty: ScalarType) -> bool {
    matches!(ty, ScalarType::F32 | ScalarType::F64)
}

/// A colour channel from a file value of type `ty` (see the module docs).
#[inline(always)]
fn color_u8(ty: ScalarType, v: f64) -> u8 {
    match ty {
        ScalarType::U16 => ((v as u32) >> 8) as u8,
        ScalarType::F32 | ScalarType::F64 => (v * 255.0).round() as u8,
        // `as` saturates: negative values give 0, large ones 255.
        _ => v as u8,
    }
}

/// An integer value that must be rounded first when it came from a float.
#[inline(always)]
fn rounded(ty: ScalarType, v: f64) -> f64 {
    if is_float(ty) {
        v.round()
    } else {
        v
    }
}

/// Appends `n` zeroed points to every column of `cloud`.
fn grow(cloud: &mut Cloud, n: usize) {
    let len = cloud.len() + n;
    cloud.xyz.resize(len, [0.0; 3]);
    cloud.point_id.resize(len, 0);
    if let Some(c) = &mut cloud.color {
        c.resize(len, [0; 3]);
    }
    if let Some(c) = &mut cloud.normal {
        c.resize(len, [0.0; 3]);
    }
    if let Some(c) = &mut cloud.track_len {
        c.resize(len, 0);
    }
    if let Some(c) = &mut cloud.intensity {
        c.resize(len, 0);
    }
    if let Some(c) = &mut cloud.classification {
        c.resize(len, 0);
    }
    if let Some(c) = &mut cloud.gps_time {
        c.resize(len, 0.0);
    }
    for f in &mut cloud.extra {
        f.values.resize(len, 0.0);
    }
}

/// Where a value was refused while decoding a batch: a negative point id, or a track length
/// that is not a whole number of images a `u32` holds (negative, NaN, too large). Intensity
/// and classification are clamped instead (the module docs): they only travel to the
/// outputs, while a track length decides the stable subset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct BadValue {
    /// Index into the column list.
    pub column: usize,
    /// Record within the batch.
    pub record: usize,
    /// The refused value, rounded as the column rounds it (NaN for a negative point id,
    /// which the id path does not convert).
    pub value: f64,
}

impl BadValue {
    /// What is wrong, for an error message: "negative point_id at vertex 7", "track_length
    /// -7 out of range 0..=4294967295 at point 3" (`record_word` names a record).
    pub(crate) fn describe(&self, columns: &[Column], first: u64, record_word: &str) -> String {
        let at = first + self.record as u64;
        let Some(c) = columns.get(self.column) else {
            return format!("bad value at {record_word} {at}");
        };
        if c.dest == Dest::TrackLen {
            format!(
                "track length {} out of range 0..={} at {record_word} {at} (property {})",
                show_value(self.value),
                u32::MAX,
                c.name
            )
        } else {
            format!("negative {} at {record_word} {at}", c.name)
        }
    }
}

/// The first value of a column outside `0..=max` (or NaN), as [`decode_columns`] takes them:
/// `as` would clamp a value that does not fit without a word.
struct RangeCheck {
    max: f64,
    next: usize,
    bad: Option<(usize, f64)>,
}

impl RangeCheck {
    fn new(max: f64) -> Self {
        RangeCheck {
            max,
            next: 0,
            bad: None,
        }
    }

    /// `v`, noted when it is out of range.
    #[inline(always)]
    fn take(&mut self, v: f64) -> f64 {
        if !(v >= 0.0 && v <= self.max) && self.bad.is_none() {
            self.bad = Some((self.next, v));
        }
        self.next += 1;
        v
    }

    fn result(self, column: usize) -> Result<(), BadValue> {
        match self.bad {
            None => Ok(()),
            Some((record, value)) => Err(BadValue {
                column,
                record,
                value,
            }),
        }
    }
}

/// Appends `n` points to `cloud` (whose columns match the columns' schema).
///
/// `source(i, column)` gives, for column `i`, the bytes holding its `n` values, the stride
/// between consecutive values and the offset of the value within each stride: for row-major
/// records `(batch, record_size, column.offset)`, for PCD's column-major blocks
/// `(field_block, field_size, element_offset)`. Slices shorter than `n` strides leave the
/// missing values at zero (callers check lengths before). Point ids are set only by a
/// [`Dest::PointId`] column; otherwise they stay 0 for the caller to number.
pub(crate) fn decode_columns<'a>(
    columns: &[Column],
    cloud: &mut Cloud,
    n: usize,
    big_endian: bool,
    mut source: impl FnMut(usize, &Column) -> (&'a [u8], usize, usize),
) -> Result<(), BadValue> {
    let start = cloud.len();
    grow(cloud, n);
    let be = big_endian;
    for (ci, c) in columns.iter().enumerate() {
        let (data, stride, off) = source(ci, c);
        let ty = c.ty;
        match c.dest {
            Dest::Skip => {}
            Dest::Coord(k) => each_f64(
                ty,
                be,
                data,
                stride,
                off,
                &mut cloud.xyz[start..],
                |d, v| d[k] = v,
            ),
            Dest::Color(k) => {
                if let Some(col) = cloud.color.as_mut() {
                    each_f64(ty, be, data, stride, off, &mut col[start..], |d, v| {
                        d[k] = color_u8(ty, v)
                    })
                }
            }
            Dest::PackedRgb => {
                if let Some(col) = cloud.color.as_mut() {
                    let dst = &mut col[start..];
                    let f =
                        |d: &mut [u8; 3], v: u32| *d = [(v >> 16) as u8, (v >> 8) as u8, v as u8];
                    if be {
                        run::<u32, true, _>(data, stride, off, dst, f)
                    } else {
                        run::<u32, false, _>(data, stride, off, dst, f)
                    }
                }
            }
            Dest::Normal(k) => {
                if let Some(col) = cloud.normal.as_mut() {
                    each_f64(ty, be, data, stride, off, &mut col[start..], |d, v| {
                        d[k] = v as f32
                    })
                }
            }
            Dest::Intensity => {
                if let Some(col) = cloud.intensity.as_mut() {
                    each_f64(ty, be, data, stride, off, &mut col[start..], |d, v| {
                        *d = rounded(ty, v) as u16
                    })
                }
            }
            Dest::TrackLen => {
                if let Some(col) = cloud.track_len.as_mut() {
                    let mut check = RangeCheck::new(f64::from(u32::MAX));
                    each_f64(ty, be, data, stride, off, &mut col[start..], |d, v| {
                        *d = check.take(rounded(ty, v)) as u32
                    });
                    check.result(ci)?;
                }
            }
            Dest::Classification => {
                if let Some(col) = cloud.classification.as_mut() {
                    each_f64(ty, be, data, stride, off, &mut col[start..], |d, v| {
                        *d = rounded(ty, v) as u8
                    })
                }
            }
            Dest::GpsTime => {
                if let Some(col) = cloud.gps_time.as_mut() {
                    each_f64(ty, be, data, stride, off, &mut col[start..], |d, v| *d = v)
                }
            }
            Dest::PointId => {
                let mut bad = None;
                let mut i = 0usize;
                each_id(
                    ty,
                    be,
                    data,
                    stride,
                    off,
                    &mut cloud.point_id[start..],
                    |d, v| {
                        match v {
                            Some(v) => *d = v,
                            None => {
                                if bad.is_none() {
                                    bad = Some(i)
                                }
                            }
                        }
                        i += 1;
                    },
                );
                if let Some(record) = bad {
                    return Err(BadValue {
                        column: ci,
                        record,
                        value: f64::NAN,
                    });
                }
            }
            Dest::Extra(e) => {
                if let Some(f) = cloud.extra.get_mut(e) {
                    each_f64(ty, be, data, stride, off, &mut f.values[start..], |d, v| {
                        *d = v
                    })
                }
            }
        }
    }
    Ok(())
}

/// Reads until `buf` is full or the input ends; returns the bytes read.
pub(crate) fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Why a text line could not be read.
pub(crate) enum LineError {
    Io(std::io::Error),
    TooLong,
}

/// Reads text lines with a length limit, counting lines and bytes.
pub(crate) struct LineReader<R> {
    inner: R,
    buf: Vec<u8>,
    line: u64,
    consumed: u64,
}

impl<R: BufRead> LineReader<R> {
    /// `line` is the number of lines already read from `inner`.
    pub(crate) fn new(inner: R, line: u64) -> Self {
        LineReader {
            inner,
            buf: Vec::new(),
            line,
            consumed: 0,
        }
    }

    /// 1-based number of the line last returned.
    pub(crate) fn line(&self) -> u64 {
        self.line
    }

    /// Bytes consumed since `new`.
    pub(crate) fn consumed(&self) -> u64 {
        self.consumed
    }

    pub(crate) fn into_inner(self) -> R {
        self.inner
    }

    /// The next line without its `\n` / `\r\n`; `None` at the end of the input.
    pub(crate) fn next_line(&mut self) -> Result<Option<&[u8]>, LineError> {
        self.buf.clear();
        let limit = MAX_LINE_BYTES as u64 + 1;
        let n = (&mut self.inner)
            .take(limit)
            .read_until(b'\n', &mut self.buf)
            .map_err(LineError::Io)?;
        if n == 0 {
            return Ok(None);
        }
        self.consumed += n as u64;
        self.line += 1;
        if self.buf.last() == Some(&b'\n') {
            self.buf.pop();
            if self.buf.last() == Some(&b'\r') {
                self.buf.pop();
            }
        } else if n as u64 >= limit {
            return Err(LineError::TooLong);
        }
        Ok(Some(&self.buf))
    }
}

/// Maps a [`LineError`] to an [`IoError`] at `line` of `path`.
pub(crate) fn line_error(e: LineError, path: &Path, line: u64) -> IoError {
    match e {
        LineError::Io(source) => IoError::Read {
            path: path.into(),
            at: Location::Line(line),
            source,
        },
        LineError::TooLong => IoError::Parse {
            path: path.into(),
            at: Location::Line(line),
            msg: format!("line longer than {MAX_LINE_BYTES} bytes"),
        },
    }
}

/// Refuses bytes after the end of the data a header declares (`end`): the count is wrong or
/// the file is damaged, and reading on would silently drop points. A few bytes of whitespace
/// (a newline some writers add after binary data) are not data. `declared` says what the
/// header announces ("the header announces 10 vertices (line 3)").
pub(crate) fn check_binary_tail(
    path: &Path,
    end: u64,
    file_len: u64,
    declared: &str,
) -> Result<(), IoError> {
    if end >= file_len {
        return Ok(());
    }
    let extra = file_len - end;
    if extra <= 4 {
        let mut tail = vec![0u8; extra as usize];
        let read = File::open(path)
            .and_then(|mut f| f.seek(SeekFrom::Start(end)).map(|_| f))
            .and_then(|mut f| f.read_exact(&mut tail));
        if read.is_ok() && tail.iter().all(|b| b.is_ascii_whitespace()) {
            return Ok(());
        }
    }
    Err(IoError::Parse {
        path: path.into(),
        at: Location::Byte(end),
        msg: format!(
            "{declared}, but {extra} more bytes follow them (a wrong count or a damaged file)"
        ),
    })
}

/// The text counterpart of [`check_binary_tail`]: after the declared records only blank
/// lines may follow.
pub(crate) fn check_text_tail<R: BufRead>(
    lines: &mut LineReader<R>,
    path: &Path,
    declared: &str,
) -> Result<(), IoError> {
    loop {
        let no = lines.line() + 1;
        match lines.next_line() {
            Ok(None) => return Ok(()),
            Ok(Some(l)) if l.iter().all(|b| b.is_ascii_whitespace()) => {}
            Ok(Some(_)) => {
                return Err(IoError::Parse {
                    path: path.into(),
                    at: Location::Line(no),
                    msg: format!(
                        "{declared}, but more data follows them (a wrong count or a damaged file)"
                    ),
                })
            }
            Err(e) => return Err(line_error(e, path, no)),
        }
    }
}

/// Parses a text value of type `ty` into its little-endian bytes (`out` is `ty.size()` long).
/// Integer types also accept integral decimal text such as `255.0`.
pub(crate) fn encode_token(tok: &str, ty: ScalarType, out: &mut [u8]) -> Result<(), String> {
    fn int(tok: &str) -> Option<i128> {
        tok.parse::<i128>().ok().or_else(|| {
            let f: f64 = tok.parse().ok()?;
            (f.is_finite() && f.fract() == 0.0 && f.abs() < 1.9e19).then_some(f as i128)
        })
    }
    let bad = || format!("{tok:?} is not a valid {} value", type_name(ty));
    macro_rules! put_int {
        ($t:ty) => {{
            let v = int(tok)
                .and_then(|v| <$t>::try_from(v).ok())
                .ok_or_else(bad)?;
            out.copy_from_slice(&v.to_le_bytes());
        }};
    }
    match ty {
        ScalarType::I8 => put_int!(i8),
        ScalarType::U8 => put_int!(u8),
        ScalarType::I16 => put_int!(i16),
        ScalarType::U16 => put_int!(u16),
        ScalarType::I32 => put_int!(i32),
        ScalarType::U32 => put_int!(u32),
        ScalarType::I64 => put_int!(i64),
        ScalarType::U64 => put_int!(u64),
        ScalarType::F32 => {
            let v: f32 = tok.parse().map_err(|_| bad())?;
            out.copy_from_slice(&v.to_le_bytes());
        }
        ScalarType::F64 => {
            let v: f64 = tok.parse().map_err(|_| bad())?;
            out.copy_from_slice(&v.to_le_bytes());
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// PLY header.
// ---------------------------------------------------------------------------------------

/// The classic PLY name of a type (what the writer writes).
pub fn type_name(ty: ScalarType) -> &'static str {
    match ty {
        ScalarType::I8 => "char",
        ScalarType::U8 => "uchar",
        ScalarType::I16 => "short",
        ScalarType::U16 => "ushort",
        ScalarType::I32 => "int",
        ScalarType::U32 => "uint",
        ScalarType::I64 => "int64",
        ScalarType::U64 => "uint64",
        ScalarType::F32 => "float",
        ScalarType::F64 => "double",
    }
}

/// A PLY type name, classic or sized (`uchar` or `uint8`); `int64`/`uint64` are accepted as
/// an extension.
pub fn parse_type(name: &str) -> Option<ScalarType> {
    Some(match name {
        "char" | "int8" => ScalarType::I8,
        "uchar" | "uint8" => ScalarType::U8,
        "short" | "int16" => ScalarType::I16,
        "ushort" | "uint16" => ScalarType::U16,
        "int" | "int32" => ScalarType::I32,
        "uint" | "uint32" => ScalarType::U32,
        "int64" => ScalarType::I64,
        "uint64" => ScalarType::U64,
        "float" | "float32" => ScalarType::F32,
        "double" | "float64" => ScalarType::F64,
        _ => return None,
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    BinaryLe,
    BinaryBe,
}

impl Encoding {
    fn name(self) -> &'static str {
        match self {
            Encoding::Ascii => "ascii",
            Encoding::BinaryLe => "binary_little_endian",
            Encoding::BinaryBe => "binary_big_endian",
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum PropKind {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

#[derive(Debug, Clone)]
struct PropDecl {
    name: String,
    kind: PropKind,
    line: u64,
}

#[derive(Debug, Clone)]
struct ElementDecl {
    name: String,
    count: u64,
    props: Vec<PropDecl>,
    line: u64,
}

/// "3 instances of element face", for a message.
fn instances(e: &ElementDecl) -> String {
    let word = if e.count == 1 {
        "instance"
    } else {
        "instances"
    };
    format!("{} {word} of element {}", e.count, e.name)
}

impl ElementDecl {
    /// Record size if the element has no list property.
    fn fixed_size(&self) -> Option<u64> {
        self.props.iter().try_fold(0u64, |acc, p| match p.kind {
            PropKind::Scalar(t) => Some(acc + t.size() as u64),
            PropKind::List { .. } => None,
        })
    }

    /// Fewest bytes one binary instance can take (lists of length 0).
    fn min_size(&self) -> u64 {
        self.props
            .iter()
            .map(|p| match p.kind {
                PropKind::Scalar(t) => t.size() as u64,
                PropKind::List { count, .. } => count.size() as u64,
            })
            .sum()
    }
}

#[derive(Debug)]
struct Header {
    encoding: Encoding,
    elements: Vec<ElementDecl>,
    comments: Vec<String>,
    obj_info: Vec<String>,
    crs: Option<Crs>,
}

/// Reads a CRS from the text of a `comment crs ...` line (`EPSG:NNNN`, WKT or a PROJ string).
fn crs_from_comment(value: &str) -> Result<Crs, String> {
    let v = value.trim();
    if let Some(code) = v
        .get(..5)
        .filter(|p| p.eq_ignore_ascii_case("epsg:"))
        .and(v.get(5..))
    {
        // `EPSG:H+V` (a compound CRS, as the writer records one) and checked codes through
        // the parser; a code the EPSG table does not know is kept as the horizontal code
        // (of `H+V`, the vertical one is dropped, as before the compound form).
        if let Ok(crs) = Crs::parse(v) {
            return Ok(crs);
        }
        let horizontal = code.split_once('+').map_or(code, |(h, _)| h);
        let code: u32 = horizontal
            .trim()
            .parse()
            .map_err(|_| format!("bad EPSG code in crs comment: {v:?}"))?;
        return Ok(Crs::from_epsg(code));
    }
    if v.is_empty() {
        return Err("empty crs comment".into());
    }
    // WKT or a PROJ string, with its units, where the parser reads it; otherwise the text is
    // kept as WKT to write back.
    if let Ok(crs) = Crs::parse(v) {
        return Ok(crs);
    }
    // Built from `from_epsg` so that fields crs.rs may add keep their defaults.
    let mut crs = Crs::from_epsg(0);
    crs.epsg = None;
    crs.wkt = Some(v.to_string());
    Ok(crs)
}

/// The header comment that records `crs` (`crs EPSG:NNNN`, `crs EPSG:H+V` for a compound
/// CRS with its vertical code, whose z unit may differ, `crs <WKT>` on one line, or the PROJ
/// string of a CRS that has only one); `None` when the CRS has none of these. Pass it in the `comments` of [`write_ply`] or
/// [`PlyWriter::create`].
pub fn crs_comment(crs: &Crs) -> Option<String> {
    if let Some(h) = crs.epsg {
        // The compound form only where the reader can take it back (both codes known to
        // the EPSG table); otherwise the horizontal code, as before.
        let compound = crs
            .vertical_epsg
            .map(|v| format!("EPSG:{h}+{v}"))
            .filter(|t| Crs::parse(t).is_ok());
        return Some(format!(
            "crs {}",
            compound.unwrap_or_else(|| format!("EPSG:{h}"))
        ));
    }
    // The WKT it was read from, else its PROJ string (as `--crs "+proj=..."` gave it).
    let text = crs.wkt.as_deref().or(crs.proj4.as_deref())?;
    let one_line: Vec<&str> = text.split_whitespace().collect();
    (!one_line.is_empty()).then(|| format!("crs {}", one_line.join(" ")))
}

fn parse_header<R: BufRead>(lines: &mut LineReader<R>, path: &Path) -> Result<Header, IoError> {
    let perr = |line: u64, msg: String| IoError::Parse {
        path: path.into(),
        at: Location::Line(line),
        msg: format!("ply header: {msg}"),
    };
    match lines.next_line() {
        Ok(Some(l)) if l.trim_ascii_end() == b"ply" => {}
        Ok(_) | Err(LineError::TooLong) => {
            return Err(IoError::BadMagic {
                path: path.into(),
                format: "PLY",
            })
        }
        Err(e) => return Err(line_error(e, path, 1)),
    }
    let mut encoding = None;
    let mut elements: Vec<ElementDecl> = Vec::new();
    let mut comments = Vec::new();
    let mut obj_info = Vec::new();
    let mut crs: Option<Crs> = None;
    loop {
        let no = lines.line() + 1;
        if lines.consumed() > MAX_HEADER_BYTES {
            return Err(perr(
                no,
                format!("header longer than {MAX_HEADER_BYTES} bytes"),
            ));
        }
        let raw = match lines.next_line() {
            Ok(Some(l)) => l,
            Ok(None) => {
                return Err(IoError::Truncated {
                    path: path.into(),
                    at: Location::Line(no),
                    what: "ply header without end_header".into(),
                })
            }
            Err(e) => return Err(line_error(e, path, no)),
        };
        let text = std::str::from_utf8(raw)
            .map_err(|_| perr(no, "header line is not valid UTF-8".into()))?;
        let mut tok = text.split_ascii_whitespace();
        let Some(keyword) = tok.next() else { continue };
        // A line of more words than its keyword takes is not one a reader can trust.
        let end = |tok: &mut std::str::SplitAsciiWhitespace<'_>| match tok.next() {
            None => Ok(()),
            Some(w) => Err(perr(
                no,
                format!(
                    "unexpected {:?} at the end of the {keyword} line",
                    shorten(w)
                ),
            )),
        };
        // `keyword` is the first ASCII-whitespace-separated token, so this slice is safe.
        let rest = |kw: &str| {
            let t = text.trim_start_matches(|c: char| c.is_ascii_whitespace());
            t.get(kw.len()..).unwrap_or("").trim().to_string()
        };
        match keyword {
            "format" => {
                if encoding.is_some() {
                    return Err(perr(no, "second format line".into()));
                }
                let enc = match tok.next() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::BinaryLe,
                    Some("binary_big_endian") => Encoding::BinaryBe,
                    other => return Err(perr(no, format!("unknown format {other:?}"))),
                };
                match tok.next() {
                    Some("1.0") | Some("1") => {}
                    v => {
                        return Err(perr(
                            no,
                            format!("unsupported version {v:?} (expected 1.0)"),
                        ))
                    }
                }
                end(&mut tok)?;
                encoding = Some(enc);
            }
            "comment" => {
                let c = rest("comment");
                let mut words = c.splitn(2, char::is_whitespace);
                if words.next().is_some_and(|w| w.eq_ignore_ascii_case("crs")) {
                    if crs.is_some() {
                        return Err(perr(no, "more than one crs comment".into()));
                    }
                    crs = Some(
                        crs_from_comment(words.next().unwrap_or("")).map_err(|m| perr(no, m))?,
                    );
                }
                comments.push(c);
            }
            "obj_info" => obj_info.push(rest("obj_info")),
            "element" => {
                let (Some(name), Some(count)) = (tok.next(), tok.next()) else {
                    return Err(perr(no, "element line needs a name and a count".into()));
                };
                let count: u64 = count
                    .parse()
                    .map_err(|_| perr(no, format!("bad element count {count:?}")))?;
                end(&mut tok)?;
                if name == "vertex" && elements.iter().any(|e| e.name == name) {
                    return Err(perr(no, "second vertex element".into()));
                }
                elements.push(ElementDecl {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                    line: no,
                });
            }
            "property" => {
                let Some(el) = elements.last_mut() else {
                    return Err(perr(no, "property before any element".into()));
                };
                let ty_of = |t: Option<&str>| -> Result<ScalarType, IoError> {
                    let t = t.ok_or_else(|| perr(no, "property line too short".into()))?;
                    parse_type(t).ok_or_else(|| perr(no, format!("unknown property type {t:?}")))
                };
                let first = tok.next();
                let kind = if first == Some("list") {
                    let count = ty_of(tok.next())?;
                    let item = ty_of(tok.next())?;
                    if is_float(count) {
                        return Err(perr(no, "list count type must be an integer".into()));
                    }
                    PropKind::List { count, item }
                } else {
                    PropKind::Scalar(ty_of(first)?)
                };
                let Some(name) = tok.next() else {
                    return Err(perr(no, "property without a name".into()));
                };
                end(&mut tok)?;
                if el.props.iter().any(|p| p.name == name) {
                    return Err(perr(no, format!("duplicate property {name:?}")));
                }
                el.props.push(PropDecl {
                    name: name.to_string(),
                    kind,
                    line: no,
                });
            }
            "end_header" => {
                end(&mut tok)?;
                break;
            }
            other => return Err(perr(no, format!("unknown header keyword {other:?}"))),
        }
    }
    let encoding = encoding.ok_or_else(|| perr(2, "missing format line".into()))?;
    Ok(Header {
        encoding,
        elements,
        comments,
        obj_info,
        crs,
    })
}

/// Maps vertex properties to cloud columns (see the module docs).
fn vertex_columns(el: &ElementDecl, path: &Path) -> Result<Vec<Column>, IoError> {
    let mut columns = Vec::with_capacity(el.props.len());
    let mut offset = 0;
    for p in &el.props {
        let ty = match p.kind {
            PropKind::Scalar(t) => t,
            PropKind::List { .. } => {
                return Err(IoError::Unsupported {
                    path: path.into(),
                    what: format!(
                        "list property {:?} on the vertex element (line {})",
                        p.name, p.line
                    ),
                })
            }
        };
        columns.push(Column {
            name: p.name.clone(),
            ty,
            offset,
            dest: Dest::Extra(0),
        });
        offset += ty.size();
    }
    assign_dests(&mut columns);
    for (k, name) in ["x", "y", "z"].iter().enumerate() {
        if !columns.iter().any(|c| c.dest == Dest::Coord(k)) {
            return Err(IoError::Parse {
                path: path.into(),
                at: Location::Line(el.line),
                msg: format!("ply header: the vertex element has no property {name}"),
            });
        }
    }
    Ok(columns)
}

/// Gives the columns whose names (case-insensitive) the module docs list their cloud
/// column; the first property of a name wins, every other stays an extra. Columns must come
/// in with `Dest::Extra`. The writer asks the same question of the names it writes.
fn assign_dests(columns: &mut [Column]) {
    let lower: Vec<String> = columns
        .iter()
        .map(|c| c.name.to_ascii_lowercase())
        .collect();
    let find = |names: &[&str], cols: &[Column]| -> Option<usize> {
        (0..cols.len())
            .find(|&i| matches!(cols[i].dest, Dest::Extra(_)) && names.contains(&lower[i].as_str()))
    };
    for (k, name) in ["x", "y", "z"].iter().enumerate() {
        if let Some(i) = find(&[name], columns) {
            columns[i].dest = Dest::Coord(k);
        }
    }
    type Triple<'a> = ([&'a [&'a str]; 3], fn(usize) -> Dest);
    let triples: [Triple; 2] = [
        (
            [
                &["red", "r", "diffuse_red"],
                &["green", "g", "diffuse_green"],
                &["blue", "b", "diffuse_blue"],
            ],
            Dest::Color,
        ),
        (
            [
                &["nx", "normal_x"],
                &["ny", "normal_y"],
                &["nz", "normal_z"],
            ],
            Dest::Normal,
        ),
    ];
    for (names, dest) in triples {
        let found: Vec<Option<usize>> = names.iter().map(|n| find(n, columns)).collect();
        if let [Some(a), Some(b), Some(c)] = found[..] {
            for (k, i) in [a, b, c].into_iter().enumerate() {
                columns[i].dest = dest(k);
            }
        }
    }
    let singles: [(&[&str], Dest); 4] = [
        (&["intensity", "scalar_intensity"], Dest::Intensity),
        (
            &[
                "track_len",
                "track_length",
                "track",
                "num_observations",
                "scalar_track_length",
            ],
            Dest::TrackLen,
        ),
        (
            &["classification", "class", "scalar_classification"],
            Dest::Classification,
        ),
        (&["gps_time", "scalar_gps_time"], Dest::GpsTime),
    ];
    for (names, dest) in singles {
        if let Some(i) = find(names, columns) {
            columns[i].dest = dest;
        }
    }
    if let Some(i) = find(&["point_id"], columns) {
        if !is_float(columns[i].ty) {
            columns[i].dest = Dest::PointId;
        }
    }
}

// ---------------------------------------------------------------------------------------
// Reader.
// ---------------------------------------------------------------------------------------

enum Data {
    Binary {
        reader: BufReader<File>,
        big_endian: bool,
        /// Byte offset of the next vertex record.
        pos: u64,
        /// The file's length, for the walk of the elements after the vertices.
        file_len: u64,
    },
    Ascii {
        lines: LineReader<BufReader<File>>,
    },
}

/// Streaming reader of a PLY file's `vertex` element; see the module docs.
pub struct PlyReader {
    info: CloudInfo,
    comments: Vec<String>,
    obj_info: Vec<String>,
    data: Data,
    columns: Vec<Column>,
    record_size: usize,
    /// Vertices announced by the header.
    count: u64,
    /// Vertices read so far.
    next: u64,
    /// Elements stored after the vertices (a mesh's faces), walked and checked once the
    /// vertices are read.
    after: Vec<ElementDecl>,
    /// What the header announces, for the check at the end of the data that the file holds
    /// no more and no less; taken when done.
    tail: Option<String>,
    has_point_id: bool,
    scratch: Vec<u8>,
    /// Line number of each record of an ascii batch, for error messages.
    record_lines: Vec<u64>,
}

impl PlyReader {
    /// Opens `path`, parses the header, checks the announced vertex count against the file
    /// size and skips any elements stored before the vertices.
    pub fn open(path: &Path) -> Result<Self, IoError> {
        let file = File::open(path).map_err(|source| IoError::Open {
            path: path.into(),
            source,
        })?;
        let file_len = file
            .metadata()
            .map_err(|source| IoError::Open {
                path: path.into(),
                source,
            })?
            .len();
        if file_len == 0 {
            return Err(IoError::Empty { path: path.into() });
        }
        let mut lines = LineReader::new(BufReader::with_capacity(1 << 16, file), 0);
        let header = parse_header(&mut lines, path)?;
        let data_start = lines.consumed();
        let remaining = file_len.saturating_sub(data_start);

        let vi = header
            .elements
            .iter()
            .position(|e| e.name == "vertex")
            .ok_or_else(|| IoError::Parse {
                path: path.into(),
                at: Location::Field("element vertex".into()),
                msg: "ply header: no vertex element".into(),
            })?;
        let vertex = &header.elements[vi];
        let mut columns = vertex_columns(vertex, path)?;
        let schema = finish_columns(&mut columns);
        let record_size: usize = columns.iter().map(|c| c.ty.size()).sum();
        let count = vertex.count;
        let before = &header.elements[..vi];
        let after = &header.elements[vi + 1..];
        // When the vertices are the last element, a binary file's end is checked against them
        // at once; elements after them (a mesh's faces) are walked once the vertices are read.
        let last = after.is_empty();
        let later: String = after
            .iter()
            .map(|e| format!(" and {} (line {})", instances(e), e.line))
            .collect();
        let declared = format!(
            "the header announces {count} {} (line {}){later}",
            if count == 1 { "vertex" } else { "vertices" },
            vertex.line
        );

        // A header that promises more than the file holds fails here, before any allocation.
        let lie = |need: u128| {
            let earlier: String = before
                .iter()
                .filter(|e| e.count > 0)
                .map(|e| format!(" after {} (line {})", instances(e), e.line))
                .collect();
            IoError::Truncated {
                path: path.into(),
                at: Location::Byte(file_len),
                what: format!(
                    "{declared}{earlier}, which need at least {need} bytes, but only {remaining} \
                     bytes follow the header"
                ),
            }
        };
        let need: u128 = match header.encoding {
            Encoding::Ascii => {
                // At least one digit and one separator per value, one line per instance
                // (the last line may lack its newline).
                let lines: u128 = before
                    .iter()
                    .chain(after)
                    .filter(|e| !e.props.is_empty())
                    .map(|e| e.count as u128)
                    .sum();
                (lines * 2 + count as u128 * 2 * columns.len() as u128).saturating_sub(1)
            }
            _ => {
                before
                    .iter()
                    .chain(after)
                    .map(|e| e.count as u128 * e.min_size() as u128)
                    .sum::<u128>()
                    + count as u128 * record_size as u128
            }
        };
        if need > remaining as u128 {
            return Err(lie(need));
        }

        let data = match header.encoding {
            Encoding::Ascii => {
                for el in before {
                    skip_ascii_element(&mut lines, el, path)?;
                }
                Data::Ascii { lines }
            }
            enc => {
                let big_endian = enc == Encoding::BinaryBe;
                let mut reader = lines.into_inner();
                let mut pos = data_start;
                for el in before {
                    skip_binary_element(&mut reader, el, big_endian, &mut pos, file_len, path)?;
                }
                let vertex_bytes = count as u128 * record_size as u128;
                if pos as u128 + vertex_bytes > file_len as u128 {
                    return Err(IoError::Truncated {
                        path: path.into(),
                        at: Location::Byte(pos),
                        what: format!(
                            "{count} vertices of {record_size} bytes announced, {} bytes left",
                            file_len - pos.min(file_len)
                        ),
                    });
                }
                if last {
                    check_binary_tail(path, pos + vertex_bytes as u64, file_len, &declared)?;
                }
                Data::Binary {
                    reader,
                    big_endian,
                    pos,
                    file_len,
                }
            }
        };
        let has_point_id = columns.iter().any(|c| c.dest == Dest::PointId);
        let info = CloudInfo {
            path: path.into(),
            format: Format::Ply,
            encoding: format!("{} 1.0", header.encoding.name()),
            point_count: Some(count),
            bounds: None,
            crs: header.crs,
            schema,
            files: vec![path.into()],
        };
        Ok(PlyReader {
            info,
            comments: header.comments,
            obj_info: header.obj_info,
            data,
            columns,
            record_size,
            count,
            next: 0,
            after: after.to_vec(),
            tail: Some(declared),
            has_point_id,
            scratch: Vec::new(),
            record_lines: Vec::new(),
        })
    }

    /// Whether the vertex element has an integer `point_id` property (which then gives the
    /// cloud's point ids).
    pub fn has_point_id(&self) -> bool {
        self.has_point_id
    }

    /// The header's `comment` lines (text after the keyword), the crs comment included.
    pub fn comments(&self) -> &[String] {
        &self.comments
    }

    /// The header's `obj_info` lines.
    pub fn obj_info(&self) -> &[String] {
        &self.obj_info
    }
}

/// The error for a refused value (a negative point id, an integer attribute out of range).
fn bad_value(
    path: &Path,
    columns: &[Column],
    batch_start: u64,
    bad: BadValue,
    at: Location,
) -> IoError {
    IoError::Parse {
        path: path.into(),
        at,
        msg: bad.describe(columns, batch_start, "vertex"),
    }
}

/// Whether the PLY file at `path` has an integer `point_id` vertex property (reads the
/// header only).
pub fn has_point_id(path: &Path) -> Result<bool, IoError> {
    Ok(PlyReader::open(path)?.has_point_id())
}

fn skip_ascii_element(
    lines: &mut LineReader<BufReader<File>>,
    el: &ElementDecl,
    path: &Path,
) -> Result<(), IoError> {
    // An element without properties has nothing on its lines; blank lines are skipped.
    let mut left = if el.props.is_empty() { 0 } else { el.count };
    while left > 0 {
        let no = lines.line() + 1;
        match lines.next_line() {
            Ok(Some(l)) => {
                if !l.iter().all(u8::is_ascii_whitespace) {
                    check_ascii_instance(l, el).map_err(|msg| IoError::Parse {
                        path: path.into(),
                        at: Location::Line(no),
                        msg: format!("element {} (line {}): {msg}", el.name, el.line),
                    })?;
                    left -= 1;
                }
            }
            Ok(None) => {
                return Err(IoError::Truncated {
                    path: path.into(),
                    at: Location::Line(no),
                    what: format!(
                        "element {} ({} of {} lines)",
                        el.name,
                        el.count - left,
                        el.count
                    ),
                })
            }
            Err(e) => return Err(line_error(e, path, no)),
        }
    }
    Ok(())
}

/// Checks one text instance of `el` against its properties: a valid value per scalar, a
/// count and that many items per list, and nothing after them.
fn check_ascii_instance(line: &[u8], el: &ElementDecl) -> Result<(), String> {
    let text = std::str::from_utf8(line).map_err(|_| "not valid UTF-8 text".to_string())?;
    let mut tok = text.split_ascii_whitespace();
    fn value<'a>(
        tok: &mut std::str::SplitAsciiWhitespace<'a>,
        ty: ScalarType,
        name: &str,
    ) -> Result<&'a str, String> {
        let t = tok
            .next()
            .ok_or_else(|| format!("the line ends before property {name}"))?;
        let mut scratch = [0u8; 8];
        encode_token(t, ty, &mut scratch[..ty.size()])
            .map_err(|m| format!("property {name}: {m}"))?;
        Ok(t)
    }
    for p in &el.props {
        match p.kind {
            PropKind::Scalar(ty) => {
                value(&mut tok, ty, &p.name)?;
            }
            PropKind::List { count, item } => {
                let n: u64 = value(&mut tok, count, &p.name)?
                    .parse::<f64>()
                    .ok()
                    .filter(|v| *v >= 0.0)
                    .map(|v| v as u64)
                    .ok_or_else(|| {
                        format!("property {name}: negative list count", name = p.name)
                    })?;
                for _ in 0..n {
                    value(&mut tok, item, &p.name)?;
                }
            }
        }
    }
    match tok.next() {
        None => Ok(()),
        Some(t) => Err(format!("{:?} after the last property", shorten(t))),
    }
}

/// Walks past one binary element; list elements are read instance by instance.
fn skip_binary_element(
    r: &mut BufReader<File>,
    el: &ElementDecl,
    big_endian: bool,
    pos: &mut u64,
    file_len: u64,
    path: &Path,
) -> Result<(), IoError> {
    let truncated = |at: u64, i: u64| IoError::Truncated {
        path: path.into(),
        at: Location::Byte(at),
        what: format!("element {} instance {i} of {}", el.name, el.count),
    };
    let seek_err = |at: u64, source| IoError::Read {
        path: path.into(),
        at: Location::Byte(at),
        source,
    };
    if let Some(size) = el.fixed_size() {
        let bytes = el.count as u128 * size as u128;
        if *pos as u128 + bytes > file_len as u128 {
            return Err(truncated(
                file_len,
                file_len.saturating_sub(*pos) / size.max(1),
            ));
        }
        let bytes = bytes as u64;
        r.seek(SeekFrom::Start(*pos + bytes))
            .map_err(|e| seek_err(*pos, e))?;
        *pos += bytes;
        return Ok(());
    }
    let mut word = [0u8; 8];
    for i in 0..el.count {
        for p in &el.props {
            let skip = match p.kind {
                PropKind::Scalar(t) => t.size() as u64,
                PropKind::List { count, item } => {
                    let w = &mut word[..count.size()];
                    if read_full(r, w).map_err(|e| seek_err(*pos, e))? < w.len() {
                        return Err(truncated(*pos, i));
                    }
                    let mut n = 0u64;
                    let mut bad = false;
                    each_id(
                        count,
                        big_endian,
                        w,
                        w.len(),
                        0,
                        std::slice::from_mut(&mut n),
                        |d, v| match v {
                            Some(v) => *d = v,
                            None => bad = true,
                        },
                    );
                    if bad {
                        return Err(IoError::Parse {
                            path: path.into(),
                            at: Location::Byte(*pos),
                            msg: format!(
                                "negative list length in element {} instance {i}",
                                el.name
                            ),
                        });
                    }
                    *pos += w.len() as u64;
                    n.saturating_mul(item.size() as u64)
                }
            };
            if pos.saturating_add(skip) > file_len {
                return Err(truncated(*pos, i));
            }
            r.seek_relative(skip as i64)
                .map_err(|e| seek_err(*pos, e))?;
            *pos += skip;
        }
    }
    Ok(())
}

impl PlyReader {
    /// Once the vertices are read: walks the elements after them and checks that the file
    /// ends where the header says (binary data whose vertices end the file was checked when
    /// it was opened).
    fn finish_elements(&mut self, declared: &str) -> Result<(), IoError> {
        let path = &self.info.path;
        match &mut self.data {
            Data::Ascii { lines } => {
                for el in &self.after {
                    skip_ascii_element(lines, el, path)?;
                }
                check_text_tail(lines, path, declared)
            }
            Data::Binary {
                reader,
                big_endian,
                pos,
                file_len,
            } => {
                if self.after.is_empty() {
                    return Ok(());
                }
                for el in &self.after {
                    skip_binary_element(reader, el, *big_endian, pos, *file_len, path)?;
                }
                check_binary_tail(path, *pos, *file_len, declared)
            }
        }
    }
}

impl PointReader for PlyReader {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn ids_from_file(&self) -> bool {
        self.has_point_id()
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        buf.reset_to(&self.info.schema);
        let want = (self.count - self.next).min(max_points as u64) as usize;
        let rs = self.record_size;
        let per_batch = (BATCH_BYTES / rs.max(1)).max(1);
        let mut done = 0usize;
        while done < want {
            let k = per_batch.min(want - done);
            let bytes = k * rs;
            if self.scratch.len() < bytes {
                self.scratch.resize(bytes, 0);
            }
            let batch_start = self.next;
            let start = buf.len();
            match &mut self.data {
                Data::Binary {
                    reader,
                    big_endian,
                    pos,
                    ..
                } => {
                    let data = &mut self.scratch[..bytes];
                    let got = read_full(reader, data).map_err(|source| IoError::Read {
                        path: self.info.path.clone(),
                        at: Location::Byte(*pos),
                        source,
                    })?;
                    if got < bytes {
                        return Err(IoError::Truncated {
                            path: self.info.path.clone(),
                            at: Location::Byte(*pos + got as u64),
                            what: format!(
                                "vertex {} of {}",
                                batch_start + (got / rs) as u64,
                                self.count
                            ),
                        });
                    }
                    let data: &[u8] = data;
                    let at = *pos;
                    let r = decode_columns(&self.columns, buf, k, *big_endian, |_, c| {
                        (data, rs, c.offset)
                    });
                    if let Err(bad) = r {
                        let col_off = self.columns.get(bad.column).map_or(0, |c| c.offset);
                        let at = Location::Byte(at + (bad.record * rs + col_off) as u64);
                        return Err(bad_value(
                            &self.info.path,
                            &self.columns,
                            batch_start,
                            bad,
                            at,
                        ));
                    }
                    *pos += bytes as u64;
                }
                Data::Ascii { lines } => {
                    self.record_lines.clear();
                    let mut filled = 0;
                    while filled < k {
                        let no = lines.line() + 1;
                        let line = match lines.next_line() {
                            Ok(Some(l)) => l,
                            Ok(None) => {
                                return Err(IoError::Truncated {
                                    path: self.info.path.clone(),
                                    at: Location::Line(no),
                                    what: format!(
                                        "vertex {} of {}",
                                        batch_start + filled as u64,
                                        self.count
                                    ),
                                })
                            }
                            Err(e) => return Err(line_error(e, &self.info.path, no)),
                        };
                        let perr = |msg: String| IoError::Parse {
                            path: self.info.path.clone(),
                            at: Location::Line(no),
                            msg,
                        };
                        let text = std::str::from_utf8(line)
                            .map_err(|_| perr("line is not valid UTF-8".into()))?;
                        let mut toks = text.split_ascii_whitespace().peekable();
                        if toks.peek().is_none() {
                            continue;
                        }
                        let rec = &mut self.scratch[filled * rs..(filled + 1) * rs];
                        let mut nvals = 0;
                        for c in &self.columns {
                            let Some(tok) = toks.next() else { break };
                            let out = &mut rec[c.offset..c.offset + c.ty.size()];
                            encode_token(tok, c.ty, out)
                                .map_err(|m| perr(format!("property {}: {m}", c.name)))?;
                            nvals += 1;
                        }
                        let extra = toks.count();
                        if nvals < self.columns.len() || extra > 0 {
                            return Err(perr(format!(
                                "vertex {} has {} values, expected {}",
                                batch_start + filled as u64,
                                nvals + extra,
                                self.columns.len()
                            )));
                        }
                        self.record_lines.push(no);
                        filled += 1;
                    }
                    let data: &[u8] = &self.scratch[..bytes];
                    let r =
                        decode_columns(&self.columns, buf, k, false, |_, c| (data, rs, c.offset));
                    if let Err(bad) = r {
                        let line = self.record_lines.get(bad.record).copied().unwrap_or(0);
                        return Err(bad_value(
                            &self.info.path,
                            &self.columns,
                            batch_start,
                            bad,
                            Location::Line(line),
                        ));
                    }
                }
            }
            if !self.has_point_id {
                for (i, id) in buf.point_id[start..].iter_mut().enumerate() {
                    *id = batch_start + i as u64;
                }
            }
            self.next += k as u64;
            done += k;
        }
        if self.next == self.count {
            if let Some(declared) = self.tail.take() {
                self.finish_elements(&declared)?;
            }
        }
        Ok(done)
    }
}

// ---------------------------------------------------------------------------------------
// Writer.
// ---------------------------------------------------------------------------------------

/// Where the values of a written property come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PlySource {
    X,
    Y,
    Z,
    /// Colour channels (`uchar` as is, `ushort` times 257, floats divided by 255).
    Red,
    Green,
    Blue,
    Nx,
    Ny,
    Nz,
    Intensity,
    TrackLen,
    Classification,
    GpsTime,
    /// The cloud's `point_id` (exact for integer types).
    PointId,
    /// The extra field of that name.
    Extra(String),
}

/// One property of a written PLY vertex element.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlyProperty {
    /// Property name in the header.
    pub name: String,
    /// Stored type; integer types round the value and refuse one out of range.
    pub ty: ScalarType,
    pub source: PlySource,
}

impl PlyProperty {
    pub fn new(name: &str, ty: ScalarType, source: PlySource) -> Self {
        PlyProperty {
            name: name.to_string(),
            ty,
            source,
        }
    }
}

/// The property list that keeps every column of `schema`: `double x, y, z`, then `uchar
/// red, green, blue`, `float nx, ny, nz`, `ushort intensity`, `uint track_len`, `uchar
/// classification`, `double gps_time` where present, `uint point_id`, then the extra fields
/// with their own types (one whose name a property before it has, or that the reader would
/// take for a column, gets `_extra` appended). [`PlyReader`] reads such a file back to the
/// same cloud (point ids
/// must fit 32 bits; pass a `uint64` point_id property otherwise).
pub fn default_properties(schema: &Schema) -> Vec<PlyProperty> {
    use PlySource as S;
    use ScalarType as T;
    let mut v = vec![
        PlyProperty::new("x", T::F64, S::X),
        PlyProperty::new("y", T::F64, S::Y),
        PlyProperty::new("z", T::F64, S::Z),
    ];
    if schema.color {
        v.push(PlyProperty::new("red", T::U8, S::Red));
        v.push(PlyProperty::new("green", T::U8, S::Green));
        v.push(PlyProperty::new("blue", T::U8, S::Blue));
    }
    if schema.normal {
        v.push(PlyProperty::new("nx", T::F32, S::Nx));
        v.push(PlyProperty::new("ny", T::F32, S::Ny));
        v.push(PlyProperty::new("nz", T::F32, S::Nz));
    }
    if schema.intensity {
        v.push(PlyProperty::new("intensity", T::U16, S::Intensity));
    }
    if schema.track_len {
        v.push(PlyProperty::new("track_len", T::U32, S::TrackLen));
    }
    if schema.classification {
        v.push(PlyProperty::new("classification", T::U8, S::Classification));
    }
    if schema.gps_time {
        v.push(PlyProperty::new("gps_time", T::F64, S::GpsTime));
    }
    v.push(PlyProperty::new("point_id", T::U32, S::PointId));
    for (name, ty) in &schema.extra {
        // An extra field named like a property before it (a float `point_id` scalar field,
        // a LAS extra-bytes `x`), or like one the reader would take for a column (`red`,
        // `green`, `blue` on a cloud without colour), is written as `NAME_extra`: PLY names
        // must be unique, and the file must read back to the same cloud.
        let written = if v.iter().any(|p| p.name.eq_ignore_ascii_case(name)) {
            free_extra_name(name, &v)
        } else {
            name.clone()
        };
        v.push(PlyProperty::new(&written, *ty, S::Extra(name.clone())));
    }
    // Extras the reader would give a column (a triple is taken only whole, so this is known
    // only once all are listed) get their own names too; renaming can make another triple
    // whole (`r` after `red`), hence the loop.
    loop {
        let mut columns: Vec<Column> = v
            .iter()
            .map(|p| Column {
                name: p.name.clone(),
                ty: p.ty,
                offset: 0,
                dest: Dest::Extra(0),
            })
            .collect();
        assign_dests(&mut columns);
        let taken: Vec<usize> = (0..v.len())
            .filter(|&i| {
                matches!(v[i].source, S::Extra(_)) && !matches!(columns[i].dest, Dest::Extra(_))
            })
            .collect();
        if taken.is_empty() {
            return v;
        }
        for i in taken {
            v[i].name = free_extra_name(&v[i].name, &v);
        }
    }
}

/// `BASE_extra`, or `BASE_extra2`, ...: the first that no property of `v` has (in any case).
fn free_extra_name(base: &str, v: &[PlyProperty]) -> String {
    (1..)
        .map(|n| match n {
            1 => format!("{base}_extra"),
            n => format!("{base}_extra{n}"),
        })
        .find(|name| !v.iter().any(|p| p.name.eq_ignore_ascii_case(name)))
        .expect("some suffix is free")
}

fn invalid(msg: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidData, msg)
}

/// Checks a property list and comments and builds the header text. `count` is the vertex
/// count, or `None` for a zero-padded slot; returns the header and the byte offset of the
/// count digits.
fn header_text(
    props: &[PlyProperty],
    comments: &[String],
    count: Option<u64>,
) -> std::io::Result<(String, usize)> {
    if props.is_empty() {
        return Err(invalid("ply writer: no properties".into()));
    }
    for (i, p) in props.iter().enumerate() {
        if p.name.is_empty() || p.name.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err(invalid(format!(
                "ply writer: bad property name {:?}",
                p.name
            )));
        }
        if props[..i].iter().any(|q| q.name == p.name) {
            return Err(invalid(format!(
                "ply writer: duplicate property {:?}",
                p.name
            )));
        }
    }
    let mut h = String::from("ply\nformat binary_little_endian 1.0\n");
    for c in comments {
        let one_line: Vec<&str> = c.split(['\n', '\r']).collect();
        h.push_str("comment ");
        h.push_str(&one_line.join(" "));
        h.push('\n');
    }
    h.push_str("element vertex ");
    let slot = h.len();
    match count {
        Some(n) => h.push_str(&n.to_string()),
        None => h.push_str(&"0".repeat(COUNT_SLOT_DIGITS)),
    }
    h.push('\n');
    for p in props {
        h.push_str(&format!("property {} {}\n", type_name(p.ty), p.name));
    }
    h.push_str("end_header\n");
    Ok((h, slot))
}

/// Checks that `cloud` has the columns `props` read.
fn check_sources(props: &[PlyProperty], cloud: &Cloud) -> std::io::Result<()> {
    for p in props {
        let ok = match &p.source {
            PlySource::X | PlySource::Y | PlySource::Z | PlySource::PointId => true,
            PlySource::Red | PlySource::Green | PlySource::Blue => cloud.color.is_some(),
            PlySource::Nx | PlySource::Ny | PlySource::Nz => cloud.normal.is_some(),
            PlySource::Intensity => cloud.intensity.is_some(),
            PlySource::TrackLen => cloud.track_len.is_some(),
            PlySource::Classification => cloud.classification.is_some(),
            PlySource::GpsTime => cloud.gps_time.is_some(),
            PlySource::Extra(n) => cloud.extra_field(n).is_some(),
        };
        if !ok {
            return Err(invalid(format!(
                "ply writer: the cloud has no column for property {:?} ({:?})",
                p.name, p.source
            )));
        }
    }
    if !cloud.is_consistent() {
        return Err(invalid("ply writer: cloud columns differ in length".into()));
    }
    Ok(())
}

/// Writes the values `value(i)` of points `0..n` into the records of `out`, converting to
/// `ty`. Returns the first point whose value does not fit.
fn put_column(
    ty: ScalarType,
    out: &mut [u8],
    rs: usize,
    off: usize,
    mut value: impl FnMut(usize) -> f64,
) -> Result<(), (usize, f64)> {
    macro_rules! int {
        ($t:ty) => {
            for (i, rec) in out.chunks_exact_mut(rs).enumerate() {
                let v = value(i);
                let r = v.round();
                if !(r >= <$t>::MIN as f64 && r <= <$t>::MAX as f64) {
                    return Err((i, v));
                }
                let b = (r as $t).to_le_bytes();
                if let Some(s) = rec.get_mut(off..off + b.len()) {
                    s.copy_from_slice(&b);
                }
            }
        };
    }
    macro_rules! float {
        ($t:ty) => {
            for (i, rec) in out.chunks_exact_mut(rs).enumerate() {
                let b = (value(i) as $t).to_le_bytes();
                if let Some(s) = rec.get_mut(off..off + b.len()) {
                    s.copy_from_slice(&b);
                }
            }
        };
    }
    match ty {
        ScalarType::I8 => int!(i8),
        ScalarType::U8 => int!(u8),
        ScalarType::I16 => int!(i16),
        ScalarType::U16 => int!(u16),
        ScalarType::I32 => int!(i32),
        ScalarType::U32 => int!(u32),
        ScalarType::I64 => int!(i64),
        ScalarType::U64 => int!(u64),
        ScalarType::F32 => float!(f32),
        ScalarType::F64 => float!(f64),
    }
    Ok(())
}

/// Writes point ids exactly (integer types) into the records of `out`.
fn put_ids(
    ty: ScalarType,
    out: &mut [u8],
    rs: usize,
    off: usize,
    ids: &[u64],
) -> Result<(), (usize, f64)> {
    macro_rules! int {
        ($t:ty) => {
            for (i, (rec, &id)) in out.chunks_exact_mut(rs).zip(ids).enumerate() {
                let v = <$t>::try_from(id).map_err(|_| (i, id as f64))?;
                let b = v.to_le_bytes();
                if let Some(s) = rec.get_mut(off..off + b.len()) {
                    s.copy_from_slice(&b);
                }
            }
        };
    }
    match ty {
        ScalarType::I8 => int!(i8),
        ScalarType::U8 => int!(u8),
        ScalarType::I16 => int!(i16),
        ScalarType::U16 => int!(u16),
        ScalarType::I32 => int!(i32),
        ScalarType::U32 => int!(u32),
        ScalarType::I64 => int!(i64),
        ScalarType::U64 => int!(u64),
        ScalarType::F32 | ScalarType::F64 => {
            return put_column(ty, out, rs, off, |i| {
                ids.get(i).copied().unwrap_or(0) as f64
            })
        }
    }
    Ok(())
}

/// Encodes points `start..start + n` of `cloud` as little-endian records into `out`.
fn encode_records(
    props: &[PlyProperty],
    rs: usize,
    cloud: &Cloud,
    start: usize,
    n: usize,
    out: &mut Vec<u8>,
) -> std::io::Result<()> {
    out.clear();
    out.resize(n * rs, 0);
    let end = start + n;
    let mut off = 0;
    for p in props {
        let ty = p.ty;
        let color = |k: usize| {
            let c = cloud
                .color
                .as_deref()
                .map(|c| &c[start..end])
                .unwrap_or(&[]);
            let scale = match ty {
                ScalarType::U16 | ScalarType::I16 => 257.0,
                ScalarType::F32 | ScalarType::F64 => 1.0 / 255.0,
                _ => 1.0,
            };
            move |i: usize| c.get(i).map_or(0.0, |c| c[k] as f64 * scale)
        };
        let normal = |k: usize| {
            let c = cloud
                .normal
                .as_deref()
                .map(|c| &c[start..end])
                .unwrap_or(&[]);
            move |i: usize| c.get(i).map_or(0.0, |c| c[k] as f64)
        };
        let xyz = &cloud.xyz[start..end];
        let r = match &p.source {
            PlySource::X => put_column(ty, out, rs, off, |i| xyz[i][0]),
            PlySource::Y => put_column(ty, out, rs, off, |i| xyz[i][1]),
            PlySource::Z => put_column(ty, out, rs, off, |i| xyz[i][2]),
            PlySource::Red => put_column(ty, out, rs, off, color(0)),
            PlySource::Green => put_column(ty, out, rs, off, color(1)),
            PlySource::Blue => put_column(ty, out, rs, off, color(2)),
            PlySource::Nx => put_column(ty, out, rs, off, normal(0)),
            PlySource::Ny => put_column(ty, out, rs, off, normal(1)),
            PlySource::Nz => put_column(ty, out, rs, off, normal(2)),
            PlySource::Intensity => {
                let c = cloud
                    .intensity
                    .as_deref()
                    .map(|c| &c[start..end])
                    .unwrap_or(&[]);
                put_column(ty, out, rs, off, |i| c.get(i).map_or(0.0, |&v| v as f64))
            }
            PlySource::TrackLen => {
                let c = cloud
                    .track_len
                    .as_deref()
                    .map(|c| &c[start..end])
                    .unwrap_or(&[]);
                put_column(ty, out, rs, off, |i| c.get(i).map_or(0.0, |&v| v as f64))
            }
            PlySource::Classification => {
                let c = cloud
                    .classification
                    .as_deref()
                    .map(|c| &c[start..end])
                    .unwrap_or(&[]);
                put_column(ty, out, rs, off, |i| c.get(i).map_or(0.0, |&v| v as f64))
            }
            PlySource::GpsTime => {
                let c = cloud
                    .gps_time
                    .as_deref()
                    .map(|c| &c[start..end])
                    .unwrap_or(&[]);
                put_column(ty, out, rs, off, |i| c.get(i).copied().unwrap_or(0.0))
            }
            PlySource::PointId => put_ids(ty, out, rs, off, &cloud.point_id[start..end]),
            PlySource::Extra(name) => {
                let c = cloud
                    .extra_field(name)
                    .map(|f| &f.values[start..end])
                    .unwrap_or(&[]);
                put_column(ty, out, rs, off, |i| c.get(i).copied().unwrap_or(0.0))
            }
        };
        if let Err((i, v)) = r {
            return Err(invalid(format!(
                "ply writer: property {} value {v} of point {} does not fit {}",
                p.name,
                start + i,
                type_name(ty)
            )));
        }
        off += ty.size();
    }
    Ok(())
}

/// Points encoded per write call.
const WRITE_BATCH_POINTS: usize = 1 << 16;

fn write_records(
    w: &mut impl Write,
    props: &[PlyProperty],
    rs: usize,
    cloud: &Cloud,
    scratch: &mut Vec<u8>,
) -> std::io::Result<()> {
    let mut start = 0;
    while start < cloud.len() {
        let n = WRITE_BATCH_POINTS.min(cloud.len() - start);
        encode_records(props, rs, cloud, start, n, scratch)?;
        w.write_all(scratch)?;
        start += n;
    }
    Ok(())
}

/// Writes `cloud` to `path` as binary little-endian PLY with the vertex properties `props`
/// (in that order) and the header `comments` (one line each; see [`crs_comment`]). The file
/// appears complete or not at all.
///
/// Fails with [`IoError::Write`] when a property names a column the cloud lacks, or a value
/// does not fit its integer type.
pub fn write_ply(
    path: &Path,
    cloud: &Cloud,
    props: &[PlyProperty],
    comments: &[String],
) -> Result<(), IoError> {
    let werr = |source| IoError::Write {
        path: path.into(),
        source,
    };
    let (header, _) = header_text(props, comments, Some(cloud.len() as u64)).map_err(werr)?;
    check_sources(props, cloud).map_err(werr)?;
    let rs: usize = props.iter().map(|p| p.ty.size()).sum();
    super::write_atomic(path, |w| {
        w.write_all(header.as_bytes())?;
        write_records(w, props, rs, cloud, &mut Vec::new())
    })
}

/// Streaming binary little-endian PLY writer for outputs written chunk by chunk.
///
/// The header is written first with a zero-padded 20-digit vertex count, which
/// [`PlyWriter::finish`] overwrites with the real count before renaming the temporary file
/// into place. Dropping the writer without `finish` removes the temporary file.
///
/// ```
/// use citydiff::cloud::Cloud;
/// use citydiff::io::ply::{default_properties, PlyWriter};
/// let dir = tempfile::tempdir()?;
/// let mut chunk = Cloud::default();
/// chunk.push_xyz([1.0, 2.0, 3.0], 0);
/// let mut w = PlyWriter::create(&dir.path().join("out.ply"), &default_properties(&chunk.schema()), &[])?;
/// w.write_chunk(&chunk)?;
/// w.write_chunk(&chunk)?;
/// assert_eq!(w.finish()?, 2);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct PlyWriter {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    props: Vec<PlyProperty>,
    record_size: usize,
    count: u64,
    count_slot: u64,
    scratch: Vec<u8>,
}

impl PlyWriter {
    /// Creates the temporary file beside `path` and writes the header.
    pub fn create(
        path: &Path,
        props: &[PlyProperty],
        comments: &[String],
    ) -> Result<Self, IoError> {
        let werr = |source| IoError::Write {
            path: path.into(),
            source,
        };
        let (header, slot) = header_text(props, comments, None).map_err(werr)?;
        let tmp = super::temp::temp_path(path);
        let file = File::create(&tmp).map_err(werr)?;
        let mut w = PlyWriter {
            path: path.into(),
            tmp,
            out: Some(BufWriter::with_capacity(1 << 20, file)),
            props: props.to_vec(),
            record_size: props.iter().map(|p| p.ty.size()).sum(),
            count: 0,
            count_slot: slot as u64,
            scratch: Vec::new(),
        };
        if let Some(out) = w.out.as_mut() {
            out.write_all(header.as_bytes()).map_err(werr)?;
        }
        Ok(w)
    }

    /// Appends the points of `chunk`.
    pub fn write_chunk(&mut self, chunk: &Cloud) -> Result<(), IoError> {
        let werr = |source| IoError::Write {
            path: self.path.clone(),
            source,
        };
        check_sources(&self.props, chunk).map_err(werr)?;
        let Some(out) = self.out.as_mut() else {
            return Err(werr(invalid("ply writer already failed".into())));
        };
        if let Err(e) = write_records(out, &self.props, self.record_size, chunk, &mut self.scratch)
        {
            return Err(werr(e));
        }
        self.count += chunk.len() as u64;
        Ok(())
    }

    /// Points written so far.
    pub fn points_written(&self) -> u64 {
        self.count
    }

    /// Patches the vertex count, syncs and renames the file into place; returns the count.
    pub fn finish(mut self) -> Result<u64, IoError> {
        let result = (|| -> std::io::Result<()> {
            let out = self
                .out
                .take()
                .ok_or_else(|| invalid("ply writer already failed".into()))?;
            let mut f = out.into_inner().map_err(|e| e.into_error())?;
            f.seek(SeekFrom::Start(self.count_slot))?;
            f.write_all(format!("{:0width$}", self.count, width = COUNT_SLOT_DIGITS).as_bytes())?;
            f.sync_all()?;
            drop(f);
            std::fs::rename(&self.tmp, &self.path)
        })();
        match result {
            Ok(()) => {
                self.tmp = PathBuf::new();
                Ok(self.count)
            }
            Err(source) => Err(IoError::Write {
                path: self.path.clone(),
                source,
            }),
        }
    }
}

impl Drop for PlyWriter {
    fn drop(&mut self) {
        self.out.take();
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn header(text: &str) -> Result<Header, IoError> {
        let mut lines = LineReader::new(Cursor::new(text.as_bytes().to_vec()), 0);
        parse_header(&mut lines, Path::new("t.ply"))
    }

    #[test]
    fn header_keywords_and_crs() {
        let h = header(
            "ply\r\nformat binary_big_endian 1.0\r\ncomment made by hand\r\nobj_info scanner 3\r\n\
             comment crs EPSG:2154\r\nelement vertex 3\r\nproperty float32 x\r\n\
             property list uint8 int32 vertex_indices\r\nend_header\r\n",
        )
        .unwrap();
        assert_eq!(h.encoding, Encoding::BinaryBe);
        assert_eq!(h.crs.as_ref().unwrap().epsg, Some(2154));
        assert_eq!(h.comments, vec!["made by hand", "crs EPSG:2154"]);
        assert_eq!(h.obj_info, vec!["scanner 3"]);
        assert_eq!(h.elements[0].count, 3);
        assert!(matches!(h.elements[0].props[1].kind, PropKind::List { .. }));
    }

    #[test]
    fn header_errors_name_the_line() {
        let e =
            header("ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n")
                .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("\"float128\"") && msg.contains("line 4"),
            "{msg}"
        );
        let e = header("ply\nformat ascii 2.0\n").unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        let e = header("plyx\n").unwrap_err();
        assert!(matches!(e, IoError::BadMagic { .. }));
        let e = header("ply\nformat ascii 1.0\nelement vertex 1\n").unwrap_err();
        assert!(matches!(e, IoError::Truncated { .. }), "{e}");
        let e = header("ply\nformat ascii 1.0\ncomment crs EPSG:xx\nend_header\n").unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
    }

    #[test]
    fn wkt_crs_comment_round_trip() {
        let c = crs_from_comment("PROJCS[\"x\", GEOGCS[\"y\"]]").unwrap();
        assert_eq!(c.epsg, None);
        assert_eq!(crs_comment(&c).unwrap(), "crs PROJCS[\"x\", GEOGCS[\"y\"]]");
        assert_eq!(crs_comment(&Crs::from_epsg(4326)).unwrap(), "crs EPSG:4326");
    }

    #[test]
    fn column_mapping() {
        let h = header(
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty uchar diffuse_red\nproperty float y\n\
             property uchar diffuse_green\nproperty double x\nproperty uchar diffuse_blue\nproperty float z\n\
             property float nx\nproperty float ny\nproperty int point_id\nproperty float track\n\
             property uchar red\nend_header\n",
        )
        .unwrap();
        let mut cols = vertex_columns(&h.elements[0], Path::new("t.ply")).unwrap();
        let schema = finish_columns(&mut cols);
        let dests: Vec<Dest> = cols.iter().map(|c| c.dest).collect();
        use Dest::*;
        assert_eq!(
            dests,
            vec![
                Color(0),
                Coord(1),
                Color(1),
                Coord(0),
                Color(2),
                Coord(2),
                Extra(0),
                Extra(1),
                PointId,
                TrackLen,
                Extra(2)
            ]
        );
        assert!(schema.color && schema.track_len && !schema.normal);
        let names: Vec<&str> = schema.extra.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, vec!["nx", "ny", "red"]);
    }

    #[test]
    fn token_encoding() {
        let mut b = [0u8; 1];
        encode_token("255", ScalarType::U8, &mut b).unwrap();
        assert_eq!(b, [255]);
        encode_token("7.0", ScalarType::U8, &mut b).unwrap();
        assert_eq!(b, [7]);
        assert!(encode_token("256", ScalarType::U8, &mut b).is_err());
        assert!(encode_token("-1", ScalarType::U8, &mut b).is_err());
        assert!(encode_token("1.5", ScalarType::U8, &mut b).is_err());
        let mut f = [0u8; 4];
        encode_token("0.1", ScalarType::F32, &mut f).unwrap();
        assert_eq!(f32::from_le_bytes(f), 0.1f32);
    }

    #[test]
    fn color_conversion() {
        assert_eq!(color_u8(ScalarType::U16, 65535.0), 255);
        assert_eq!(color_u8(ScalarType::U16, 256.0), 1);
        assert_eq!(color_u8(ScalarType::F32, 1.0), 255);
        assert_eq!(color_u8(ScalarType::F32, 0.5), 128);
        assert_eq!(color_u8(ScalarType::F64, 7.0), 255);
        assert_eq!(color_u8(ScalarType::I32, -5.0), 0);
        assert_eq!(color_u8(ScalarType::U8, 200.0), 200);
    }
}
