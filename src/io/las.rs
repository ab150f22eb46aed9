//! LAS 1.0–1.4 and LAZ: the streaming reader and the LAS 1.4 writer.
//!
//! Where it sits: [`crate::io::open`] picks [`LasReader`] for `.las`/`.laz` files; it fills the
//! caller's [`Cloud`] chunk by chunk from one reused raw-record buffer
//! ([`RAW_CHUNK_POINTS`] records), so memory stays flat whatever the file size. The writer
//! [`write_las`] is used for change layers and converted clouds.
//!
//! # Reading
//!
//! The header, VLRs and EVLRs are parsed and checked here before any point is touched: the
//! magic (`LASF`), the version, scale factors (positive, finite, at most 1000, and large enough
//! that the header bounds fit 32-bit integers), the VLR chain, and the point count against what
//! the file can hold (the file length for LAS, the LAZ chunk table for LAZ). Every error names
//! the file and the byte offset or header field. LAZ records are decompressed with the `laz`
//! crate (the engine behind the `las` crate's reader, used directly because `las::Reader` is
//! not `Send`); records are decoded with manual little-endian reads.
//!
//! Each chunk carries:
//! * positions with scale and offset applied (`f64`, in the CRS's units);
//! * intensity and classification (for formats 0–5 the 5-bit class, flags stripped);
//! * GPS time (formats 1, 3–10) and colour (2, 3, 5, 7, 8, 10);
//! * extras `return_number`, `number_of_returns` (U8) and `point_source_id` (U16), the
//!   flags and scan fields of [`FLAG_FIELDS`] (the withheld flag among them), `nir` (U16) for
//!   formats 8 and 10;
//! * every field of the EXTRA_BYTES VLR as a [`ScalarField`] of its type (F64 where the
//!   descriptor has a scale or offset); fields named `nx`/`ny`/`nz`, `track_len` and
//!   `point_id` fill the normal, track length and point id columns instead (so files written
//!   by [`write_las`] round-trip).
//!
//! **Colour** is 16-bit in LAS and 8-bit in a [`Cloud`]. If any r, g or b value in the first
//! raw chunk ([`RAW_CHUNK_POINTS`] points) exceeds 255 the file is taken as 16-bit and every
//! value is shifted right by 8; otherwise values are kept as they are (clamped to 255 should a
//! later chunk exceed it), since many writers store 8-bit values unscaled.
//!
//! The CRS comes from the OGC WKT VLR (`LASF_Projection` 2112, or the EVLR) where present,
//! else from the GeoTIFF keys (34735/34736/34737); see [`crate::crs`].
//!
//! # Writing
//!
//! [`write_las`] writes LAS 1.4 point format 6 (7 with colour), LAZ when the path ends in
//! `.laz`, with every column the formats lack (normals, track length, non-sequential point
//! ids, extra fields) as extra bytes described by an EXTRA_BYTES VLR, and the CRS as an OGC
//! WKT VLR; the extras the reader gives for the record's own fields (returns, point source,
//! [`FLAG_FIELDS`]) go back into those fields. The scale keeps 0.1 mm (0.0001 units; 1e-9 degrees for a geographic CRS) unless
//! the extent needs a coarser one; the offset is the cloud's minimum rounded down.
//!
//! ```no_run
//! use citydiff::io::{las, PointReader};
//! let mut r = las::LasReader::open(std::path::Path::new("tile.laz"))?;
//! let mut chunk = citydiff::cloud::Cloud::default();
//! while r.read_chunk(&mut chunk, 1 << 16)? > 0 { /* ... */ }
//! las::write_las(std::path::Path::new("out.laz"), &chunk, r.info().crs.as_ref(),
//!                &las::LasWriteOptions::default())?;
//! # Ok::<(), citydiff::io::IoError>(())
//! ```

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::Path;

use super::{CloudInfo, Format, IoError, Location, PointReader};
use crate::cloud::{Aabb, Cloud, ScalarField, ScalarType, Schema};

/// The point record's flags and scan fields, read as extras of these names and written back
/// into the record (so that `convert` keeps them): the classification flags (bit 0 synthetic,
/// 1 key-point, 2 withheld, 3 overlap: [`WITHHELD_FLAG`]; formats 0-5 have the first three),
/// the scanner channel (formats 6-10), the scan direction and edge-of-flight-line flags, the
/// scan angle in degrees (formats 0-5: whole degrees; 6-10: steps of 0.006°) and the user
/// data.
pub const FLAG_FIELDS: [(&str, ScalarType); 6] = [
    ("classification_flags", ScalarType::U8),
    ("scanner_channel", ScalarType::U8),
    ("scan_direction", ScalarType::U8),
    ("edge_of_flight_line", ScalarType::U8),
    ("scan_angle", ScalarType::F32),
    ("user_data", ScalarType::U8),
];

/// The withheld bit of `classification_flags`: the point is to be taken as deleted (ingest
/// leaves it out).
pub const WITHHELD_FLAG: u8 = 0b0100;

/// Whether `f` is one of [`FLAG_FIELDS`], with its type: the writer puts it back into the
/// record. A field of that name and another type (a column of another format that happens to
/// share the name) stays an extra-bytes field.
fn is_flag_field(f: &ScalarField) -> bool {
    FLAG_FIELDS.iter().any(|&(n, ty)| n == f.name && ty == f.ty)
}

/// The unit of the scan angle of point formats 6-10, degrees.
const SCAN_ANGLE_STEP_DEG: f64 = 0.006;

/// A record's [`FLAG_FIELDS`].
struct PointFlags {
    class_flags: u8,
    channel: u8,
    scan_direction: u8,
    edge: u8,
    scan_angle_deg: f64,
    user_data: u8,
}
use crate::crs::{Crs, CrsKind};

/// Raw records decoded per refill of the internal buffer (and the sample for the colour rule).
pub const RAW_CHUNK_POINTS: usize = 1 << 16;

/// Largest WKT accepted from a VLR or EVLR (bytes); larger ones are ignored.
const MAX_WKT_BYTES: u64 = 1 << 20;

/// Points per compressed byte beyond which a LAZ count without chunk table is refused.
const MAX_LAZ_POINTS_PER_BYTE: u64 = 64;

/// Largest scale factor accepted (units per integer step).
const MAX_SCALE: f64 = 1e3;

// ---------------------------------------------------------------------------------------------
// Header
// ---------------------------------------------------------------------------------------------

/// Byte layout of a point record format: base length and field offsets.
#[derive(Debug, Clone, Copy)]
struct Layout {
    format: u8,
    base_len: usize,
    legacy: bool,
    gps: Option<usize>,
    rgb: Option<usize>,
    nir: Option<usize>,
}

impl Layout {
    fn of(format: u8) -> Option<Layout> {
        let (base_len, gps, rgb, nir) = match format {
            0 => (20, None, None, None),
            1 => (28, Some(20), None, None),
            2 => (26, None, Some(20), None),
            3 => (34, Some(20), Some(28), None),
            4 => (57, Some(20), None, None),
            5 => (63, Some(20), Some(28), None),
            6 => (30, Some(22), None, None),
            7 => (36, Some(22), Some(30), None),
            8 => (38, Some(22), Some(30), Some(36)),
            9 => (59, Some(22), None, None),
            10 => (67, Some(22), Some(30), Some(36)),
            _ => return None,
        };
        Some(Layout {
            format,
            base_len,
            legacy: format < 6,
            gps,
            rgb,
            nir,
        })
    }
}

/// The fixed header, checked.
#[derive(Debug, Clone)]
struct Header {
    version: (u8, u8),
    header_size: u16,
    offset_to_point_data: u64,
    n_vlrs: u32,
    compressed: bool,
    layout: Layout,
    record_len: usize,
    point_count: u64,
    scale: [f64; 3],
    offset: [f64; 3],
    bounds: Option<Aabb>,
    evlrs: Option<(u64, u32)>,
}

fn le_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn le_i32(b: &[u8], at: usize) -> i32 {
    i32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}
fn le_f64(b: &[u8], at: usize) -> f64 {
    f64::from_bits(le_u64(b, at))
}

/// A variable length record kept for interpretation.
#[derive(Debug, Clone)]
struct Vlr {
    user_id: String,
    record_id: u16,
    data: Vec<u8>,
}

struct Ctx<'a> {
    path: &'a Path,
}

impl Ctx<'_> {
    fn field(&self, field: &str, msg: String) -> IoError {
        IoError::Parse {
            path: self.path.into(),
            at: Location::Field(field.into()),
            msg,
        }
    }
    fn truncated(&self, at: u64, what: String) -> IoError {
        IoError::Truncated {
            path: self.path.into(),
            at: Location::Byte(at),
            what,
        }
    }
    fn read(&self, at: u64, source: std::io::Error) -> IoError {
        if source.kind() == std::io::ErrorKind::UnexpectedEof {
            return self.truncated(at, "unexpected end of file".into());
        }
        IoError::Read {
            path: self.path.into(),
            at: Location::Byte(at),
            source,
        }
    }
}

/// A number for a message: scientific notation when it would run to many digits.
fn short_number(v: f64) -> String {
    if v != 0.0 && !(1e-4..1e15).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

/// Reads exactly `buf.len()` bytes at `at`.
fn read_at<R: Read + Seek>(
    r: &mut R,
    ctx: &Ctx,
    at: u64,
    buf: &mut [u8],
    what: &str,
) -> Result<(), IoError> {
    r.seek(SeekFrom::Start(at)).map_err(|e| ctx.read(at, e))?;
    r.read_exact(buf).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            ctx.truncated(at, format!("{what} ({} bytes) cut short", buf.len()))
        } else {
            ctx.read(at, e)
        }
    })
}

fn parse_header<R: Read + Seek>(r: &mut R, ctx: &Ctx, file_len: u64) -> Result<Header, IoError> {
    // Magic first, so that a short file of another format says "not a LAS file".
    let mut magic = [0u8; 4];
    let n = r.read(&mut magic).map_err(|e| ctx.read(0, e))?;
    if n < 4 && magic[..n] == b"LASF"[..n] {
        return Err(ctx.truncated(n as u64, "LAS header cut short".into()));
    }
    if &magic != b"LASF" {
        return Err(IoError::BadMagic {
            path: ctx.path.into(),
            format: "LAS/LAZ (\"LASF\")",
        });
    }
    if file_len < 227 {
        return Err(ctx.truncated(
            file_len,
            format!("LAS header needs at least 227 bytes, the file has {file_len}"),
        ));
    }
    let mut fixed = [0u8; 227];
    read_at(r, ctx, 0, &mut fixed, "LAS header")?;
    let b = &fixed[..];
    let version = (b[24], b[25]);
    if version.0 != 1 || version.1 > 4 {
        return Err(IoError::Unsupported {
            path: ctx.path.into(),
            what: format!("LAS version {}.{}", version.0, version.1),
        });
    }
    let header_size = le_u16(b, 94);
    let needed = match version.1 {
        0..=2 => 227,
        3 => 235,
        _ => 375,
    };
    if header_size < needed {
        return Err(ctx.field(
            "header size",
            format!(
                "header size {header_size} is smaller than LAS {}.{}'s {needed} bytes",
                version.0, version.1
            ),
        ));
    }
    if u64::from(header_size) > file_len {
        return Err(ctx.truncated(
            file_len,
            format!("header announces {header_size} bytes, the file has {file_len}"),
        ));
    }
    let mut full = vec![0u8; usize::from(header_size)];
    read_at(r, ctx, 0, &mut full, "LAS header")?;
    let b = &full[..];
    let offset_to_point_data = u64::from(le_u32(b, 96));
    let n_vlrs = le_u32(b, 100);
    let format_byte = b[104];
    let compressed = format_byte & 0xC0 != 0;
    let format = format_byte & 0x3F;
    let layout = Layout::of(format).ok_or_else(|| IoError::Unsupported {
        path: ctx.path.into(),
        // The top two bits flag LAZ compression; name the byte as stored when they are set,
        // so that a format byte of 99 is not reported as format 35.
        what: if compressed {
            format!(
                "LAS point data format byte {format_byte} (format {format} with the LAZ \
                 compression bits {:#04x})",
                format_byte & 0xC0
            )
        } else {
            format!("LAS point data format {format}")
        },
    })?;
    let record_len = usize::from(le_u16(b, 105));
    if record_len < layout.base_len {
        return Err(ctx.field(
            "point data record length",
            format!(
                "record length {record_len} is shorter than point format {format}'s {} bytes",
                layout.base_len
            ),
        ));
    }
    let legacy_count = u64::from(le_u32(b, 107));
    let mut point_count = legacy_count;
    let mut evlrs = None;
    if version.1 >= 4 {
        let count64 = le_u64(b, 247);
        // LAS 1.4 R15: the legacy count is 0 or equal to the 64-bit one. Two different
        // non-zero counts leave no way to know which points are meant.
        if legacy_count == 0 {
            point_count = count64;
        } else if count64 != 0 && count64 != legacy_count {
            return Err(ctx.field(
                "number of point records",
                format!(
                    "the legacy point count {legacy_count} and the 64-bit count {count64} \
                     disagree (LAS 1.4 writers give both the same value or the legacy one 0)"
                ),
            ));
        }
        let (start, n) = (le_u64(b, 235), le_u32(b, 243));
        if start > 0 && n > 0 {
            evlrs = Some((start, n));
        }
    }
    let axes = ["x", "y", "z"];
    let mut scale = [0.0; 3];
    let mut offset = [0.0; 3];
    let mut max = [0.0; 3];
    let mut min = [0.0; 3];
    for k in 0..3 {
        scale[k] = le_f64(b, 131 + 8 * k);
        offset[k] = le_f64(b, 155 + 8 * k);
        max[k] = le_f64(b, 179 + 16 * k);
        min[k] = le_f64(b, 187 + 16 * k);
        let s = scale[k];
        if !(s.is_finite() && s > 0.0 && s <= MAX_SCALE) {
            return Err(ctx.field(
                &format!("{} scale factor", axes[k]),
                format!(
                    "absurd scale factor {s:e} (must be positive, finite and at most {MAX_SCALE})"
                ),
            ));
        }
        if !offset[k].is_finite() {
            return Err(ctx.field(
                &format!("{} offset", axes[k]),
                format!("non-finite offset {}", offset[k]),
            ));
        }
        if !(min[k].is_finite() && max[k].is_finite()) {
            return Err(ctx.field(
                &format!("{} bounds", axes[k]),
                format!("non-finite bounds [{}, {}]", min[k], max[k]),
            ));
        }
    }
    let unset = min.iter().chain(max.iter()).all(|v| *v == 0.0);
    let ordered = (0..3).all(|k| min[k] <= max[k]);
    if !unset && ordered {
        for k in 0..3 {
            let lo = (min[k] - offset[k]) / scale[k];
            let hi = (max[k] - offset[k]) / scale[k];
            // Half a step of slack: writers round the bounds.
            if lo < f64::from(i32::MIN) - 1.0 || hi > f64::from(i32::MAX) + 1.0 {
                // An offset far beyond the data's own magnitude, with a span that fits at
                // this scale: the offset is what is wrong.
                let magnitude = min[k].abs().max(max[k].abs()).max(1.0);
                if offset[k].abs() > 1e3 * magnitude
                    && (max[k] - min[k]) / scale[k] <= f64::from(u32::MAX)
                {
                    return Err(ctx.field(
                        &format!("{} offset", axes[k]),
                        format!(
                            "offset {} puts the header bounds [{}, {}] outside 32-bit integers \
                             at scale factor {:e}",
                            short_number(offset[k]),
                            min[k],
                            max[k],
                            scale[k]
                        ),
                    ));
                }
                return Err(ctx.field(
                    &format!("{} scale factor", axes[k]),
                    format!(
                        "scale factor {:e} is too small: the header bounds [{}, {}] with offset {} \
                         do not fit 32-bit integers",
                        scale[k], min[k], max[k], offset[k]
                    ),
                ));
            }
        }
    }
    let bounds = (!unset && ordered).then_some(Aabb { min, max });
    if offset_to_point_data < u64::from(header_size) {
        return Err(ctx.field(
            "offset to point data",
            format!("offset to point data {offset_to_point_data} lies inside the {header_size}-byte header"),
        ));
    }
    if offset_to_point_data > file_len {
        return Err(ctx.truncated(
            file_len,
            format!("point data should start at byte {offset_to_point_data}, the file has {file_len} bytes"),
        ));
    }
    if !compressed {
        let end = (record_len as u64)
            .checked_mul(point_count)
            .and_then(|n| n.checked_add(offset_to_point_data));
        match end {
            Some(end) if end <= file_len => {
                // Records past the count would be dropped silently: a count that is wrong
                // or a damaged header. The point block ends where the waveform packets or
                // the EVLRs start (LAS 1.3 and 1.4), else at the end of the file.
                let waveform = if version.1 >= 3 { le_u64(b, 227) } else { 0 };
                let evlr = evlrs.map_or(0, |(start, _)| start);
                let block_end = [waveform, evlr]
                    .into_iter()
                    .filter(|&s| s >= end && s <= file_len)
                    .min()
                    .unwrap_or(file_len);
                let records = (block_end - offset_to_point_data) / record_len as u64;
                if records > point_count {
                    return Err(ctx.field(
                        "number of point records",
                        format!(
                            "the header announces {point_count} points of {record_len} bytes \
                             from byte {offset_to_point_data}, but the point block up to byte \
                             {block_end} holds {records}: {} would be ignored (a wrong count \
                             or a damaged header)",
                            records - point_count
                        ),
                    ));
                }
            }
            _ => {
                return Err(ctx.truncated(
                    file_len,
                    format!(
                        "header announces {point_count} points of {record_len} bytes from byte \
                         {offset_to_point_data}, but the file holds only {} (file length {file_len})",
                        (file_len - offset_to_point_data) / record_len as u64
                    ),
                ))
            }
        }
    }
    Ok(Header {
        version,
        header_size,
        offset_to_point_data,
        n_vlrs,
        compressed,
        layout,
        record_len,
        point_count,
        scale,
        offset,
        bounds,
        evlrs,
    })
}

/// Whether a VLR is one this reader interprets (others are skipped without reading).
fn wanted(user_id: &str, record_id: u16) -> bool {
    matches!(
        (user_id, record_id),
        ("LASF_Projection", 2112 | 34735 | 34736 | 34737)
            | ("LASF_Spec", 4)
            | ("laszip encoded", 22204)
    )
}

fn read_vlrs<R: Read + Seek>(
    r: &mut R,
    ctx: &Ctx,
    h: &Header,
    file_len: u64,
) -> Result<Vec<Vlr>, IoError> {
    let mut out = Vec::new();
    let mut pos = u64::from(h.header_size);
    for i in 0..h.n_vlrs {
        if pos + 54 > h.offset_to_point_data {
            return Err(ctx.field(
                "number of VLRs",
                format!(
                    "VLR {i} of {} would start at byte {pos}, past the point data at byte {}",
                    h.n_vlrs, h.offset_to_point_data
                ),
            ));
        }
        let mut head = [0u8; 54];
        read_at(r, ctx, pos, &mut head, "VLR header")?;
        let user_id = c_string(&head[2..18]);
        let record_id = le_u16(&head, 18);
        let len = u64::from(le_u16(&head, 20));
        let end = pos + 54 + len;
        if end > h.offset_to_point_data {
            return Err(ctx.field(
                "VLR record length",
                format!(
                    "VLR {i} ({user_id:?} {record_id}) at byte {pos} runs to byte {end}, past the point data at byte {}",
                    h.offset_to_point_data
                ),
            ));
        }
        if wanted(&user_id, record_id) {
            let mut data = vec![0u8; len as usize];
            read_at(r, ctx, pos + 54, &mut data, "VLR data")?;
            out.push(Vlr {
                user_id,
                record_id,
                data,
            });
        }
        pos = end;
    }
    if let Some((start, n)) = h.evlrs {
        let mut pos = start;
        for i in 0..n {
            if pos.checked_add(60).is_none_or(|e| e > file_len) {
                return Err(ctx.truncated(
                    file_len,
                    format!("EVLR {i} of {n} (expected from byte {pos}) missing"),
                ));
            }
            let mut head = [0u8; 60];
            read_at(r, ctx, pos, &mut head, "EVLR header")?;
            let user_id = c_string(&head[2..18]);
            let record_id = le_u16(&head, 18);
            let len = le_u64(&head, 20);
            let end = (pos + 60).checked_add(len).filter(|e| *e <= file_len);
            let Some(end) = end else {
                return Err(ctx.truncated(
                    file_len,
                    format!(
                        "EVLR {i} ({user_id:?} {record_id}) from byte {pos} announces {len} bytes"
                    ),
                ));
            };
            if wanted(&user_id, record_id) && len <= MAX_WKT_BYTES {
                let mut data = vec![0u8; len as usize];
                read_at(r, ctx, pos + 60, &mut data, "EVLR data")?;
                out.push(Vlr {
                    user_id,
                    record_id,
                    data,
                });
            }
            pos = end;
        }
    }
    Ok(out)
}

fn c_string(b: &[u8]) -> String {
    let end = b.iter().position(|c| *c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).trim().to_string()
}

// ---------------------------------------------------------------------------------------------
// Extra bytes
// ---------------------------------------------------------------------------------------------

/// Where an extra-bytes value goes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    Extra(usize),
    Normal(usize),
    TrackLen,
    PointId,
}

/// One decoded extra-bytes value: its offset in the record, type, scaling and target column.
#[derive(Debug, Clone)]
struct ExtraSlot {
    at: usize,
    ty: ScalarType,
    scale: f64,
    offset: f64,
    target: Target,
}

fn eb_type(code: u8) -> Option<ScalarType> {
    Some(match code {
        1 => ScalarType::U8,
        2 => ScalarType::I8,
        3 => ScalarType::U16,
        4 => ScalarType::I16,
        5 => ScalarType::U32,
        6 => ScalarType::I32,
        7 => ScalarType::U64,
        8 => ScalarType::I64,
        9 => ScalarType::F32,
        10 => ScalarType::F64,
        _ => return None,
    })
}

fn eb_code(ty: ScalarType) -> u8 {
    match ty {
        ScalarType::U8 => 1,
        ScalarType::I8 => 2,
        ScalarType::U16 => 3,
        ScalarType::I16 => 4,
        ScalarType::U32 => 5,
        ScalarType::I32 => 6,
        ScalarType::U64 => 7,
        ScalarType::I64 => 8,
        ScalarType::F32 => 9,
        ScalarType::F64 => 10,
    }
}

/// Size of one EXTRA_BYTES descriptor (LAS 1.4 R15, table 24).
pub const EXTRA_BYTES_DESCRIPTOR_LEN: usize = 192;

/// A named field of the EXTRA_BYTES VLR, as this reader understood it.
#[derive(Debug, Clone)]
struct ExtraDesc {
    name: String,
    ty: ScalarType,
    at: usize,
    scale: f64,
    offset: f64,
}

/// Parses EXTRA_BYTES descriptors; `extra_len` is the number of extra bytes per record.
fn parse_extra_bytes(data: &[u8], extra_len: usize, ctx: &Ctx) -> Result<Vec<ExtraDesc>, IoError> {
    let mut out = Vec::new();
    let mut at = 0usize;
    for (i, d) in data.chunks_exact(EXTRA_BYTES_DESCRIPTOR_LEN).enumerate() {
        let code = d[2];
        let options = d[3];
        let name = c_string(&d[4..36]);
        let name = if name.is_empty() {
            format!("extra_{i}")
        } else {
            name
        };
        let (base, count, size) = match code {
            0 => (None, 0, usize::from(options)),
            1..=10 => (eb_type(code), 1, 0),
            11..=20 => (eb_type(code - 10), 2, 0),
            21..=30 => (eb_type(code - 20), 3, 0),
            _ => {
                return Err(ctx.field(
                    "EXTRA_BYTES",
                    format!("descriptor {i} ({name:?}) has unknown data type {code}"),
                ))
            }
        };
        let elem = base.map_or(0, |t| t.size());
        let total = if count == 0 { size } else { elem * count };
        if at + total > extra_len {
            return Err(ctx.field(
                "EXTRA_BYTES",
                format!(
                    "descriptors need {} bytes per point (through {name:?}) but records have {extra_len} extra bytes",
                    at + total
                ),
            ));
        }
        if let Some(ty) = base {
            for e in 0..count {
                let (scale, offset) = if count == 1 {
                    (le_f64(d, 112), le_f64(d, 136))
                } else {
                    (le_f64(d, 112 + 8 * e), le_f64(d, 136 + 8 * e))
                };
                let scale = if options & 0x08 != 0 && scale.is_finite() && scale != 0.0 {
                    scale
                } else {
                    1.0
                };
                let offset = if options & 0x10 != 0 && offset.is_finite() {
                    offset
                } else {
                    0.0
                };
                out.push(ExtraDesc {
                    name: if count == 1 {
                        name.clone()
                    } else {
                        format!("{name}[{e}]")
                    },
                    ty,
                    at: at + e * elem,
                    scale,
                    offset,
                });
            }
        }
        at += total;
    }
    Ok(out)
}

/// Decodes one value of type `ty` at `b[at..]`.
fn get_value(b: &[u8], at: usize, ty: ScalarType) -> f64 {
    match ty {
        ScalarType::U8 => f64::from(b[at]),
        ScalarType::I8 => f64::from(b[at] as i8),
        ScalarType::U16 => f64::from(le_u16(b, at)),
        ScalarType::I16 => f64::from(le_u16(b, at) as i16),
        ScalarType::U32 => f64::from(le_u32(b, at)),
        ScalarType::I32 => f64::from(le_i32(b, at)),
        ScalarType::U64 => le_u64(b, at) as f64,
        ScalarType::I64 => le_u64(b, at) as i64 as f64,
        ScalarType::F32 => f64::from(f32::from_bits(le_u32(b, at))),
        ScalarType::F64 => le_f64(b, at),
    }
}

/// Encodes `v` as type `ty` (integers rounded and saturated) at `b[at..]`.
fn put_value(b: &mut [u8], at: usize, ty: ScalarType, v: f64) {
    let r = v.round();
    match ty {
        ScalarType::U8 => b[at] = r as u8,
        ScalarType::I8 => b[at] = (r as i8) as u8,
        ScalarType::U16 => b[at..at + 2].copy_from_slice(&(r as u16).to_le_bytes()),
        ScalarType::I16 => b[at..at + 2].copy_from_slice(&(r as i16).to_le_bytes()),
        ScalarType::U32 => b[at..at + 4].copy_from_slice(&(r as u32).to_le_bytes()),
        ScalarType::I32 => b[at..at + 4].copy_from_slice(&(r as i32).to_le_bytes()),
        ScalarType::U64 => b[at..at + 8].copy_from_slice(&(r as u64).to_le_bytes()),
        ScalarType::I64 => b[at..at + 8].copy_from_slice(&(r as i64).to_le_bytes()),
        ScalarType::F32 => b[at..at + 4].copy_from_slice(&(v as f32).to_le_bytes()),
        ScalarType::F64 => b[at..at + 8].copy_from_slice(&v.to_le_bytes()),
    }
}

// ---------------------------------------------------------------------------------------------
// CRS
// ---------------------------------------------------------------------------------------------

fn crs_from_vlrs(vlrs: &[Vlr]) -> Option<Crs> {
    let find = |id: u16| {
        vlrs.iter()
            .find(|v| v.user_id == "LASF_Projection" && v.record_id == id)
    };
    if let Some(w) = find(2112) {
        let text = String::from_utf8_lossy(&w.data);
        let text = text.trim_end_matches('\0').trim();
        if !text.is_empty() {
            return Some(Crs::from_wkt(text).unwrap_or_else(|_| Crs {
                wkt: Some(text.to_string()),
                ..Default::default()
            }));
        }
    }
    let keys = find(34735)?;
    let keys: Vec<u16> = keys
        .data
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    let doubles: Vec<f64> = find(34736)
        .map(|v| v.data.chunks_exact(8).map(|c| le_f64(c, 0)).collect())
        .unwrap_or_default();
    let ascii = find(34737)
        .map(|v| String::from_utf8_lossy(&v.data).into_owned())
        .unwrap_or_default();
    Crs::from_geotiff_keys(&keys, &doubles, &ascii)
        .ok()
        .filter(|c| c.epsg.is_some() || c.proj4.is_some() || c.vertical_epsg.is_some())
}

// ---------------------------------------------------------------------------------------------
// Reader
// ---------------------------------------------------------------------------------------------

enum Source {
    Las(BufReader<File>),
    Laz(Box<laz::LasZipDecompressor<'static, BufReader<File>>>),
}

/// Streaming LAS/LAZ reader. See the module docs for what each chunk carries.
pub struct LasReader {
    info: CloudInfo,
    source: Source,
    header: Header,
    slots: Vec<ExtraSlot>,
    /// Raw records of the current internal chunk, and how many of them are used up.
    raw: Vec<u8>,
    raw_points: usize,
    raw_pos: usize,
    /// Records loaded from the file so far.
    loaded: u64,
    /// Points handed out so far (the next point's index).
    next_index: u64,
    /// The colour rule, decided on the first raw chunk.
    color_shift: Option<bool>,
    /// Set when LAZ decoding failed; the decompressor cannot continue.
    failed: Option<String>,
    /// Whether a LAZ chunk table checked every chunk's size against the file: the end of
    /// the data inside a chunk is then damage, not a cut-short file.
    laz_sized: bool,
}

impl LasReader {
    /// Opens a LAS or LAZ file and checks its header (see the module docs).
    pub fn open(path: &Path) -> Result<Self, IoError> {
        let ctx = Ctx { path };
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
        let mut r = BufReader::with_capacity(1 << 20, file);
        let header = parse_header(&mut r, &ctx, file_len)?;
        let vlrs = read_vlrs(&mut r, &ctx, &header, file_len)?;
        let crs = crs_from_vlrs(&vlrs);

        // Extra bytes and the schema.
        let extra_len = header.record_len - header.layout.base_len;
        let descs = match vlrs
            .iter()
            .find(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
        {
            Some(v) => parse_extra_bytes(&v.data, extra_len, &ctx)?,
            None => Vec::new(),
        };
        let mut schema = Schema {
            color: header.layout.rgb.is_some(),
            intensity: true,
            classification: true,
            gps_time: header.layout.gps.is_some(),
            ..Default::default()
        };
        schema.extra.push(("return_number".into(), ScalarType::U8));
        schema
            .extra
            .push(("number_of_returns".into(), ScalarType::U8));
        schema
            .extra
            .push(("point_source_id".into(), ScalarType::U16));
        for (name, ty) in FLAG_FIELDS {
            schema.extra.push((name.into(), ty));
        }
        if header.layout.nir.is_some() {
            schema.extra.push(("nir".into(), ScalarType::U16));
        }
        let has = |n: &str| descs.iter().any(|d| d.name.eq_ignore_ascii_case(n));
        let normals = has("nx") && has("ny") && has("nz");
        let mut slots = Vec::new();
        for d in &descs {
            let lname = d.name.to_ascii_lowercase();
            let scaled = d.scale != 1.0 || d.offset != 0.0;
            let target = match lname.as_str() {
                "nx" if normals => Target::Normal(0),
                "ny" if normals => Target::Normal(1),
                "nz" if normals => Target::Normal(2),
                "track_len" if !schema.track_len && !scaled => {
                    schema.track_len = true;
                    Target::TrackLen
                }
                "point_id"
                    if !scaled
                        && !slots
                            .iter()
                            .any(|s: &ExtraSlot| s.target == Target::PointId) =>
                {
                    Target::PointId
                }
                _ => {
                    let mut name = d.name.clone();
                    while schema.extra.iter().any(|(n, _)| *n == name) {
                        name.push_str("_extra");
                    }
                    let ty = if scaled { ScalarType::F64 } else { d.ty };
                    schema.extra.push((name, ty));
                    Target::Extra(schema.extra.len() - 1)
                }
            };
            slots.push(ExtraSlot {
                at: header.layout.base_len + d.at,
                ty: d.ty,
                scale: d.scale,
                offset: d.offset,
                target,
            });
        }
        schema.normal = normals;

        // The point source.
        let (source, laz_sized) = if header.compressed {
            let (d, sized) = open_laz(r, &ctx, &header, &vlrs, file_len)?;
            (Source::Laz(Box::new(d)), sized)
        } else {
            r.seek(SeekFrom::Start(header.offset_to_point_data))
                .map_err(|e| ctx.read(header.offset_to_point_data, e))?;
            (Source::Las(r), false)
        };

        let (major, minor) = header.version;
        let mut encoding = format!("LAS {major}.{minor} point format {}", header.layout.format);
        if header.compressed {
            encoding.push_str(" (LAZ)");
        }
        if !descs.is_empty() {
            encoding.push_str(&format!(", {} extra bytes fields", descs.len()));
        }
        let info = CloudInfo {
            path: path.into(),
            format: if header.compressed {
                Format::Laz
            } else {
                Format::Las
            },
            encoding,
            point_count: Some(header.point_count),
            bounds: header.bounds,
            crs,
            schema,
            files: vec![path.into()],
        };
        Ok(LasReader {
            info,
            source,
            header,
            slots,
            raw: Vec::new(),
            raw_points: 0,
            raw_pos: 0,
            loaded: 0,
            next_index: 0,
            color_shift: None,
            failed: None,
            laz_sized,
        })
    }

    /// The version of the file (major, minor).
    pub fn version(&self) -> (u8, u8) {
        self.header.version
    }

    /// Scale factors and offsets of x, y, z as stored in the header.
    pub fn scale_offset(&self) -> ([f64; 3], [f64; 3]) {
        (self.header.scale, self.header.offset)
    }

    /// Loads the next raw chunk; false at the end of the points.
    fn refill(&mut self) -> Result<bool, IoError> {
        if let Some(msg) = &self.failed {
            return Err(IoError::Las {
                path: self.info.path.clone(),
                msg: format!("reader failed earlier: {msg}"),
            });
        }
        let remaining = self.header.point_count - self.loaded;
        if remaining == 0 {
            return Ok(false);
        }
        let n = remaining.min(RAW_CHUNK_POINTS as u64) as usize;
        let rl = self.header.record_len;
        self.raw.resize(n * rl, 0);
        let path = &self.info.path;
        match &mut self.source {
            Source::Las(r) => {
                let at = self.header.offset_to_point_data + self.loaded * rl as u64;
                r.read_exact(&mut self.raw).map_err(|e| {
                    if e.kind() == std::io::ErrorKind::UnexpectedEof {
                        IoError::Truncated {
                            path: path.clone(),
                            at: Location::Byte(at),
                            what: format!("point records {}.. cut short", self.loaded),
                        }
                    } else {
                        IoError::Read {
                            path: path.clone(),
                            at: Location::Byte(at),
                            source: e,
                        }
                    }
                })?;
            }
            Source::Laz(d) => {
                let points = format!("points {}..{}", self.loaded, self.loaded + n as u64);
                // The laz decoders may panic on corrupt chunk data (index and debug
                // assertions); turn that into an error instead of taking the process down.
                // The decompressor is unusable afterwards, so the reader stays failed.
                let raw = &mut self.raw;
                let result = super::catch_quiet(|| d.decompress_many(raw));
                let err = match result {
                    Ok(Ok(())) => None,
                    Ok(Err(e))
                        if e.kind() == std::io::ErrorKind::UnexpectedEof && self.laz_sized =>
                    {
                        Some(IoError::Las {
                            path: path.clone(),
                            msg: format!(
                                "corrupt LAZ data in {points}: the decoder ran past the end of a \
                                 chunk whose size the chunk table gives (damaged bytes, not a \
                                 cut-short file)"
                            ),
                        })
                    }
                    Ok(Err(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                        Some(IoError::Truncated {
                            path: path.clone(),
                            at: Location::Field(format!("LAZ {points}")),
                            what: format!(
                                "compressed point data ends before the {} points the header announces",
                                self.header.point_count
                            ),
                        })
                    }
                    Ok(Err(e)) => Some(IoError::Las {
                        path: path.clone(),
                        msg: format!("LAZ decompression failed in {points}: {e}"),
                    }),
                    Err(_) => Some(IoError::Las {
                        path: path.clone(),
                        msg: format!("corrupt LAZ data in {points} (the decoder gave up)"),
                    }),
                };
                if let Some(e) = err {
                    self.failed = Some(e.to_string());
                    return Err(e);
                }
            }
        }
        self.loaded += n as u64;
        self.raw_points = n;
        self.raw_pos = 0;
        if self.color_shift.is_none() {
            self.color_shift = Some(match self.header.layout.rgb {
                Some(at) => self.raw.chunks_exact(rl).any(|rec| {
                    le_u16(rec, at) > 255 || le_u16(rec, at + 2) > 255 || le_u16(rec, at + 4) > 255
                }),
                None => false,
            });
        }
        Ok(true)
    }

    /// Decodes raw records `from..from + n` of the current chunk onto `buf`.
    fn decode(&self, buf: &mut Cloud, from: usize, n: usize) {
        let rl = self.header.record_len;
        let l = self.header.layout;
        let (s, o) = (self.header.scale, self.header.offset);
        let shift = self.color_shift.unwrap_or(false);
        let recs = &self.raw[from * rl..(from + n) * rl];
        let has_point_id = self.slots.iter().any(|x| x.target == Target::PointId);
        let Cloud {
            xyz,
            point_id,
            color,
            normal,
            track_len,
            track_images: _,
            intensity,
            classification,
            gps_time,
            extra,
        } = buf;
        for (i, rec) in recs.chunks_exact(rl).enumerate() {
            xyz.push([
                f64::from(le_i32(rec, 0)) * s[0] + o[0],
                f64::from(le_i32(rec, 4)) * s[1] + o[1],
                f64::from(le_i32(rec, 8)) * s[2] + o[2],
            ]);
            if !has_point_id {
                point_id.push(self.next_index + i as u64);
            }
            if let Some(v) = intensity {
                v.push(le_u16(rec, 12));
            }
            let (ret, nret, class, psid) = if l.legacy {
                (
                    rec[14] & 0x07,
                    (rec[14] >> 3) & 0x07,
                    rec[15] & 0x1F,
                    le_u16(rec, 18),
                )
            } else {
                (rec[14] & 0x0F, rec[14] >> 4, rec[16], le_u16(rec, 20))
            };
            if let Some(v) = classification {
                v.push(class);
            }
            extra[0].values.push(f64::from(ret));
            extra[1].values.push(f64::from(nret));
            extra[2].values.push(f64::from(psid));
            let f = if l.legacy {
                PointFlags {
                    class_flags: rec[15] >> 5,
                    channel: 0,
                    scan_direction: (rec[14] >> 6) & 1,
                    edge: rec[14] >> 7,
                    scan_angle_deg: f64::from(rec[16] as i8),
                    user_data: rec[17],
                }
            } else {
                PointFlags {
                    class_flags: rec[15] & 0x0F,
                    channel: (rec[15] >> 4) & 0x03,
                    scan_direction: (rec[15] >> 6) & 1,
                    edge: rec[15] >> 7,
                    scan_angle_deg: f64::from(le_u16(rec, 18) as i16) * SCAN_ANGLE_STEP_DEG,
                    user_data: rec[17],
                }
            };
            for (k, v) in [
                f64::from(f.class_flags),
                f64::from(f.channel),
                f64::from(f.scan_direction),
                f64::from(f.edge),
                f.scan_angle_deg,
                f64::from(f.user_data),
            ]
            .into_iter()
            .enumerate()
            {
                extra[3 + k].values.push(v);
            }
            if let (Some(v), Some(at)) = (gps_time.as_mut(), l.gps) {
                v.push(le_f64(rec, at));
            }
            if let (Some(v), Some(at)) = (color.as_mut(), l.rgb) {
                let c = |k: usize| {
                    let x = le_u16(rec, at + 2 * k);
                    if shift {
                        (x >> 8) as u8
                    } else {
                        x.min(255) as u8
                    }
                };
                v.push([c(0), c(1), c(2)]);
            }
            if let Some(at) = l.nir {
                extra[3 + FLAG_FIELDS.len()]
                    .values
                    .push(f64::from(le_u16(rec, at)));
            }
            let mut nrm = [0f32; 3];
            for slot in &self.slots {
                let v = get_value(rec, slot.at, slot.ty) * slot.scale + slot.offset;
                match slot.target {
                    Target::Extra(k) => extra[k].values.push(v),
                    Target::Normal(k) => nrm[k] = v as f32,
                    Target::TrackLen => {
                        if let Some(t) = track_len.as_mut() {
                            t.push(v.clamp(0.0, f64::from(u32::MAX)) as u32)
                        }
                    }
                    Target::PointId => point_id.push(le_u64_or(rec, slot)),
                }
            }
            if let Some(nv) = normal.as_mut() {
                nv.push(nrm);
            }
        }
    }
}

/// A point id extra-bytes value as u64 (exact for 64-bit types).
fn le_u64_or(rec: &[u8], slot: &ExtraSlot) -> u64 {
    match slot.ty {
        ScalarType::U64 | ScalarType::I64 => le_u64(rec, slot.at),
        ty => get_value(rec, slot.at, ty).max(0.0) as u64,
    }
}

/// Checks the LAZ VLR and chunk table against the header, and opens the decompressor.
fn open_laz(
    mut r: BufReader<File>,
    ctx: &Ctx,
    h: &Header,
    vlrs: &[Vlr],
    file_len: u64,
) -> Result<(laz::LasZipDecompressor<'static, BufReader<File>>, bool), IoError> {
    let las_err = |msg: String| IoError::Las {
        path: ctx.path.into(),
        msg,
    };
    let vlr = vlrs
        .iter()
        .find(|v| v.user_id == "laszip encoded" && v.record_id == 22204)
        .ok_or_else(|| las_err("compressed point format but no LASzip VLR".into()))?;
    let laz_vlr =
        laz::LazVlr::from_buffer(&vlr.data).map_err(|e| las_err(format!("bad LASzip VLR: {e}")))?;
    if laz_vlr.items_size() != h.record_len as u64 {
        return Err(las_err(format!(
            "LASzip items describe {}-byte records but the header says {}",
            laz_vlr.items_size(),
            h.record_len
        )));
    }
    let data_start = h.offset_to_point_data;
    // The compressor type is the VLR's first u16: 0 none, 1 point-wise (no chunks), 2 and 3
    // chunked.
    let chunked = vlr.data.len() >= 2 && le_u16(&vlr.data, 0) >= 2;
    // A chunk size of 0 on disk is read as variable-size chunks (as some writers mean it);
    // a table that then does not fit says so.
    let zero_chunk_size = chunked && vlr.data.len() >= 16 && le_u32(&vlr.data, 12) == 0;
    let hint = if zero_chunk_size {
        " (the LASzip VLR's chunk size is 0, read as variable-size chunks, whose table entries \
         hold a point count too: a damaged VLR?)"
    } else {
        ""
    };
    let mut verified = false;
    if chunked && h.point_count > 0 {
        // The chunk table offset is the first 8 bytes of the point data (or the file's last 8
        // bytes when a streaming writer could not seek back).
        let mut b8 = [0u8; 8];
        read_at(&mut r, ctx, data_start, &mut b8, "LAZ chunk table offset")?;
        let mut table_at = i64::from_le_bytes(b8);
        if table_at <= data_start as i64 && file_len >= 8 {
            read_at(&mut r, ctx, file_len - 8, &mut b8, "LAZ chunk table offset")?;
            table_at = i64::from_le_bytes(b8);
        }
        if table_at <= data_start as i64 {
            if laz_vlr.uses_variable_size_chunks() {
                return Err(las_err(format!(
                    "variable-size LAZ chunks but no chunk table{hint}"
                )));
            }
        } else {
            let table_at = table_at as u64;
            if table_at.saturating_add(8) > file_len {
                return Err(ctx.truncated(
                    file_len,
                    format!("LAZ chunk table (expected from byte {table_at}) missing"),
                ));
            }
            let mut t8 = [0u8; 8];
            read_at(&mut r, ctx, table_at, &mut t8, "LAZ chunk table")?;
            let n_chunks = u64::from(le_u32(&t8, 4));
            // Every chunk holds at least one byte, which bounds the table's allocation.
            if n_chunks > table_at - data_start {
                return Err(ctx.field(
                    "LAZ chunk table",
                    format!(
                        "{n_chunks} chunks cannot fit in {} bytes of point data",
                        table_at - data_start
                    ),
                ));
            }
            r.seek(SeekFrom::Start(data_start))
                .map_err(|e| ctx.read(data_start, e))?;
            let table =
                laz::laszip::ChunkTable::read_from(&mut r, &laz_vlr).map_err(|e| match e {
                    laz::LasZipError::IoError(io)
                        if io.kind() == std::io::ErrorKind::UnexpectedEof =>
                    {
                        ctx.truncated(
                            file_len,
                            format!(
                                "the LAZ chunk table of {n_chunks} chunks from byte {table_at} \
                                 is cut short{hint}"
                            ),
                        )
                    }
                    e => las_err(format!("bad LAZ chunk table at byte {table_at}: {e}{hint}")),
                })?;
            let capacity: u64 = if laz_vlr.uses_variable_size_chunks() {
                table.as_ref().iter().map(|e| e.point_count).sum()
            } else {
                table.len() as u64 * u64::from(laz_vlr.chunk_size())
            };
            if h.point_count > capacity {
                return Err(ctx.field(
                    "number of point records",
                    format!(
                        "header announces {} points but the LAZ chunk table holds at most \
                         {capacity}{hint}",
                        h.point_count
                    ),
                ));
            }
            check_layer_sizes(&mut r, ctx, &laz_vlr, data_start + 8, table.as_ref())?;
            // Points past the count would be dropped silently. With fixed-size chunks only
            // the last one may be partial, so a count that leaves a whole chunk out is wrong.
            let at_least = if laz_vlr.uses_variable_size_chunks() {
                capacity
            } else {
                (table.len() as u64).saturating_sub(1) * u64::from(laz_vlr.chunk_size()) + 1
            };
            if h.point_count < at_least {
                return Err(ctx.field(
                    "number of point records",
                    format!(
                        "header announces {} points but the LAZ chunk table's {} chunks hold at \
                         least {at_least}: the rest would be ignored (a wrong count or a damaged \
                         header)",
                        h.point_count,
                        table.len()
                    ),
                ));
            }
            verified = true;
        }
    }
    if chunked && !verified && h.point_count > 0 {
        // No chunk table: the first chunk's layers are bounded by the rest of the file (later
        // chunks' positions are only known by decoding).
        let whole = laz::laszip::ChunkTableEntry {
            point_count: h.point_count,
            byte_count: file_len.saturating_sub(data_start + 8),
        };
        check_layer_sizes(&mut r, ctx, &laz_vlr, data_start + 8, &[whole])?;
    }
    // Without a chunk table, bound the count by the compressed size (LAZ needs well over
    // 1/64 byte per point), so that a lying header cannot size buffers.
    let data_bytes = file_len - data_start;
    if !verified && h.point_count > data_bytes.saturating_mul(MAX_LAZ_POINTS_PER_BYTE) {
        return Err(ctx.field(
            "number of point records",
            format!(
                "header announces {} points but {data_bytes} bytes of LAZ data cannot hold them",
                h.point_count
            ),
        ));
    }
    r.seek(SeekFrom::Start(data_start))
        .map_err(|e| ctx.read(data_start, e))?;
    let d = laz::LasZipDecompressor::new(r, laz_vlr)
        .map_err(|e| las_err(format!("cannot start LAZ decompression: {e}")))?;
    Ok((d, verified))
}

/// How many u32 layer sizes each item of a layered (LAS 1.4, point formats 6-10) chunk
/// announces after its first raw point and point count; `None` for point-wise items.
fn layer_count(item: &laz::LazItem) -> Option<u64> {
    use laz::LazItemType as T;
    match item.item_type() {
        T::Point14 => Some(9),
        T::RGB14 | T::WavePacket14 => Some(1),
        T::RGBNIR14 => Some(2),
        T::Byte14(n) => Some(u64::from(n)),
        _ => None,
    }
}

/// Checks every layered chunk's layer sizes against the chunk's size in the chunk table,
/// before the decoder sizes its buffers from them (a corrupt size would otherwise ask for
/// gigabytes). Point-wise (LAS 1.0-1.3 style) items carry no sizes and pass unchecked.
fn check_layer_sizes(
    r: &mut BufReader<File>,
    ctx: &Ctx,
    laz_vlr: &laz::LazVlr,
    first_chunk_at: u64,
    chunks: &[laz::laszip::ChunkTableEntry],
) -> Result<(), IoError> {
    let counts: Option<Vec<u64>> = laz_vlr.items().iter().map(layer_count).collect();
    let Some(counts) = counts else {
        return Ok(());
    };
    let n_sizes: u64 = counts.iter().sum();
    let head = laz_vlr.items_size() + 4;
    let mut sizes = vec![0u8; (n_sizes * 4) as usize];
    let mut at = first_chunk_at;
    for (k, chunk) in chunks.iter().enumerate() {
        if chunk.point_count > 0 {
            let fixed = head + 4 * n_sizes;
            if chunk.byte_count < fixed {
                return Err(ctx.field(
                    "LAZ chunk table",
                    format!(
                        "chunk {k} at byte {at} holds {} bytes, less than its {fixed}-byte head",
                        chunk.byte_count
                    ),
                ));
            }
            let Some(sizes_at) = at.checked_add(head) else {
                return Err(ctx.field(
                    "LAZ chunk table",
                    format!("chunk {k} starts beyond any file (byte {at})"),
                ));
            };
            read_at(r, ctx, sizes_at, &mut sizes, "LAZ layer sizes")?;
            let total: u64 = sizes.chunks_exact(4).map(|b| u64::from(le_u32(b, 0))).sum();
            if total > chunk.byte_count - fixed {
                return Err(ctx.field(
                    "LAZ layer sizes",
                    format!(
                        "chunk {k} at byte {at}: layers announce {total} bytes but the chunk holds {}",
                        chunk.byte_count - fixed
                    ),
                ));
            }
        }
        at = at.saturating_add(chunk.byte_count);
    }
    Ok(())
}

impl PointReader for LasReader {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        buf.reset_to(&self.info.schema);
        let mut done = 0;
        while done < max_points {
            if self.raw_pos == self.raw_points && !self.refill()? {
                break;
            }
            let take = (max_points - done).min(self.raw_points - self.raw_pos);
            self.decode(buf, self.raw_pos, take);
            self.raw_pos += take;
            self.next_index += take as u64;
            done += take;
        }
        Ok(done)
    }
}

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

/// Options of [`write_las`].
#[derive(Debug, Clone, Default)]
pub struct LasWriteOptions {
    /// Scale factors (CRS units per integer step). Default: 0.0001 (0.1 mm in metres), 1e-9
    /// degrees for x and y of a geographic CRS, each made 10x coarser until the cloud's extent
    /// fits 32-bit integers.
    pub scale: Option<[f64; 3]>,
    /// Offsets. Default: the cloud's minimum, rounded down to a whole unit.
    pub offset: Option<[f64; 3]>,
    /// Write LAZ. Default: whether the path ends in `.laz`.
    pub compress: Option<bool>,
}

/// Where a written extra-bytes field takes its values from, in each chunk written.
enum Source2 {
    /// `cloud.extra[i]`.
    Field(usize),
    /// Component `k` of the normal.
    Normal(usize),
    TrackLen,
    PointId,
}

struct OutField {
    name: String,
    ty: ScalarType,
    at: usize,
    src: Source2,
}

/// What [`write_las_chunks`] must know of all the points before the first is written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LasLayerInfo {
    /// Bounds of every point (offsets and scales follow from them), `None` when empty.
    pub bounds: Option<Aabb>,
    /// Whether the point ids are 0, 1, 2, ... in write order (then they are not stored).
    pub point_ids_sequential: bool,
}

fn werr(path: &Path, msg: String) -> IoError {
    IoError::Write {
        path: path.into(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, msg),
    }
}

/// The EXTRA_BYTES VLR payload for `fields` (192 bytes per descriptor, LAS 1.4 R15).
fn extra_bytes_vlr(fields: &[OutField]) -> Vec<u8> {
    let mut out = Vec::with_capacity(fields.len() * EXTRA_BYTES_DESCRIPTOR_LEN);
    for f in fields {
        let mut d = [0u8; EXTRA_BYTES_DESCRIPTOR_LEN];
        d[2] = eb_code(f.ty);
        d[3] = 0; // no no_data, min, max, scale or offset
        let name = f.name.as_bytes();
        d[4..4 + name.len()].copy_from_slice(name);
        let desc = b"citydiff";
        d[160..160 + desc.len()].copy_from_slice(desc);
        out.extend_from_slice(&d);
    }
    out
}

/// Truncates a name to 32 bytes (the descriptor's field) at a character boundary.
fn field_name(name: &str) -> String {
    let mut end = name.len().min(32);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    name[..end].to_string()
}

/// Chooses scale and offset for one axis so that `[min, max]` fits 32-bit integers.
fn axis_transform(
    min: f64,
    max: f64,
    scale: Option<f64>,
    offset: Option<f64>,
    default_scale: f64,
) -> Option<(f64, f64)> {
    let offset = offset.unwrap_or(min.floor());
    let fits = |s: f64| {
        let lo = ((min - offset) / s).round();
        let hi = ((max - offset) / s).round();
        lo >= f64::from(i32::MIN) && hi <= f64::from(i32::MAX)
    };
    match scale {
        Some(s) => (s.is_finite() && s > 0.0 && fits(s)).then_some((s, offset)),
        None => {
            let mut s = default_scale;
            while !fits(s) {
                s *= 10.0;
                if s > MAX_SCALE {
                    return None;
                }
            }
            Some((s, offset))
        }
    }
}

/// Writes `cloud` as LAS 1.4 (LAZ for a `.laz` path unless `opts.compress` says otherwise),
/// atomically (see [`crate::io::write_atomic`]). See the module docs for the layout.
///
/// # Errors
/// [`IoError::NonFinite`] for a NaN or infinite coordinate, [`IoError::Write`] for an
/// inconsistent cloud, a scale that cannot hold the extent, or an I/O failure.
pub fn write_las(
    path: &Path,
    cloud: &Cloud,
    crs: Option<&Crs>,
    opts: &LasWriteOptions,
) -> Result<(), IoError> {
    if !cloud.is_consistent() {
        return Err(werr(path, "cloud columns have different lengths".into()));
    }
    if let Some(i) = cloud.first_non_finite() {
        return Err(IoError::NonFinite {
            path: path.into(),
            index: i as u64,
            value: format!("{:?}", cloud.xyz[i]),
        });
    }
    let info = LasLayerInfo {
        bounds: cloud.bounds(),
        point_ids_sequential: cloud
            .point_id
            .iter()
            .enumerate()
            .all(|(i, id)| *id == i as u64),
    };
    write_las_chunks(path, cloud, info, crs, opts, |sink| sink(cloud))
}

/// Writes the chunks that `fill` hands to its sink as one LAS file, streaming (the bytes are
/// those of [`write_las`] on the chunks concatenated). Every chunk has the columns of
/// `template` (only its schema and extra-field names and types are used); `info` describes
/// all the points. An error of `fill` is returned as is, and nothing is left behind.
pub fn write_las_chunks<E: From<IoError>>(
    path: &Path,
    template: &Cloud,
    info: LasLayerInfo,
    crs: Option<&Crs>,
    opts: &LasWriteOptions,
    fill: impl FnOnce(&mut dyn FnMut(&Cloud) -> Result<(), IoError>) -> Result<(), E>,
) -> Result<(), E> {
    let cloud = template;
    let compress = opts.compress.unwrap_or_else(|| {
        path.extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("laz"))
    });
    let bounds = info.bounds.unwrap_or(Aabb {
        min: [0.0; 3],
        max: [0.0; 3],
    });
    let geographic = crs.is_some_and(|c| c.kind == CrsKind::Geographic);
    let mut scale = [0.0; 3];
    let mut offset = [0.0; 3];
    for k in 0..3 {
        let default = if geographic && k < 2 { 1e-9 } else { 1e-4 };
        let (s, o) = axis_transform(
            bounds.min[k],
            bounds.max[k],
            opts.scale.map(|s| s[k]),
            opts.offset.map(|o| o[k]),
            default,
        )
        .ok_or_else(|| {
            werr(
                path,
                format!(
                    "axis {k}: extent [{}, {}] does not fit 32-bit integers with the requested scale/offset",
                    bounds.min[k], bounds.max[k]
                ),
            )
        })?;
        scale[k] = s;
        offset[k] = o;
    }

    // Standard fields first, then extra bytes for what format 6/7 has no field for.
    let has_color = cloud.color.is_some();
    let base_len = if has_color { 36 } else { 30 };
    let mut wanted: Vec<(String, ScalarType, Source2)> = Vec::new();
    if cloud.normal.is_some() {
        for (k, name) in ["nx", "ny", "nz"].iter().enumerate() {
            wanted.push((name.to_string(), ScalarType::F32, Source2::Normal(k)));
        }
    }
    if cloud.track_len.is_some() {
        wanted.push(("track_len".into(), ScalarType::U32, Source2::TrackLen));
    }
    if !info.point_ids_sequential {
        wanted.push(("point_id".into(), ScalarType::U64, Source2::PointId));
    }
    for (j, f) in cloud.extra.iter().enumerate() {
        if !matches!(
            f.name.as_str(),
            "return_number" | "number_of_returns" | "point_source_id"
        ) && !is_flag_field(f)
        {
            wanted.push((f.name.clone(), f.ty, Source2::Field(j)));
        }
    }
    let mut fields: Vec<OutField> = Vec::with_capacity(wanted.len());
    let mut at = base_len;
    for (name, ty, src) in wanted {
        let base: String = name.chars().take(24).collect();
        let mut name = field_name(&name);
        let mut k = 2;
        // Not the name of a field the reader gives from the record itself (a column of that
        // name and another type, kept here, would read back beside it).
        let standard = |n: &str| {
            FLAG_FIELDS.iter().any(|(f, _)| *f == n)
                || matches!(
                    n,
                    "return_number" | "number_of_returns" | "point_source_id" | "nir"
                )
        };
        while fields.iter().any(|f| f.name == name) || standard(&name) {
            name = field_name(&format!("{base}_{k}"));
            k += 1;
        }
        fields.push(OutField { name, ty, at, src });
        at += ty.size();
    }
    let record_len = at;
    if record_len > usize::from(u16::MAX) {
        return Err(werr(
            path,
            format!(
                "{} extra fields need {record_len}-byte records (the LAS limit is 65535)",
                fields.len()
            ),
        )
        .into());
    }

    let mut builder = las::Builder::from(las::Version::new(1, 4));
    builder.point_format = las::point::Format::new(if has_color { 7 } else { 6 })
        .map_err(|e| werr(path, e.to_string()))?;
    builder.point_format.extra_bytes = (record_len - base_len) as u16;
    builder.point_format.is_compressed = compress;
    builder.transforms = las::Vector {
        x: las::Transform {
            scale: scale[0],
            offset: offset[0],
        },
        y: las::Transform {
            scale: scale[1],
            offset: offset[1],
        },
        z: las::Transform {
            scale: scale[2],
            offset: offset[2],
        },
    };
    builder.generating_software = format!("citydiff {}", env!("CARGO_PKG_VERSION"));
    builder.system_identifier = "citydiff".into();
    // LAS 1.4 requires the WKT bit for point formats 6-10.
    builder.has_wkt_crs = true;
    if !fields.is_empty() {
        builder.vlrs.push(las::Vlr {
            user_id: "LASF_Spec".into(),
            record_id: 4,
            description: "Extra bytes".into(),
            data: extra_bytes_vlr(&fields),
        });
    }
    let mut header = builder
        .into_header()
        .map_err(|e| E::from(werr(path, format!("las header: {e}"))))?;
    if let Some(c) = crs.filter(|c| c.to_wkt().is_none()) {
        tracing::warn!(
            "{}: the CRS {c} has no WKT form that reads back as itself (LAS keeps a CRS as \
             WKT): the file is written without a CRS; give its EPSG code or WKT",
            path.display()
        );
    }
    if let Some(wkt) = crs.and_then(Crs::to_wkt) {
        let mut bytes = wkt.into_bytes();
        bytes.push(0);
        header
            .set_wkt_crs(bytes)
            .map_err(|e| E::from(werr(path, format!("las CRS VLR: {e}"))))?;
    }

    let to_io = |e: las::Error| std::io::Error::other(e.to_string());
    let schema = cloud.schema();
    let extra: Vec<(String, ScalarType)> =
        cloud.extra.iter().map(|f| (f.name.clone(), f.ty)).collect();
    let mut failed: Option<E> = None;
    let written = super::write_atomic(path, |w| {
        // `las::Writer` needs an owned, 'static writer: a second handle on the same temporary
        // file (same offset); nothing is written through `w` itself.
        let f = w.get_ref().try_clone()?;
        let lw = las::Writer::new(BufWriter::with_capacity(1 << 20, f), header).map_err(to_io)?;
        let pd = las::PointDataBuilder::new().for_header(lw.header()).build();
        let mut lw = Some((lw, pd));
        let mut sink = |chunk: &Cloud| -> Result<(), IoError> {
            let fail = |msg: String| werr(path, msg);
            if !chunk.is_consistent() {
                return Err(fail("cloud columns have different lengths".into()));
            }
            if chunk.schema() != schema
                || chunk.extra.len() != extra.len()
                || chunk
                    .extra
                    .iter()
                    .zip(&extra)
                    .any(|(f, (n, t))| f.name != *n || f.ty != *t)
            {
                return Err(fail("a chunk's columns differ from the first's".into()));
            }
            if let Some(i) = chunk.first_non_finite() {
                return Err(IoError::NonFinite {
                    path: path.into(),
                    index: i as u64,
                    value: format!("{:?}", chunk.xyz[i]),
                });
            }
            let Some((lw, pd)) = lw.as_mut() else {
                return Err(fail("write after a failure".into()));
            };
            let std_u8 = |name: &str| chunk.extra_field(name);
            let (ret, nret, psid) = (
                std_u8("return_number"),
                std_u8("number_of_returns"),
                std_u8("point_source_id"),
            );
            let flags = FLAG_FIELDS.map(|(name, _)| std_u8(name).filter(|f| is_flag_field(f)));
            let n = chunk.len();
            let mut start = 0;
            while start < n {
                let m = (n - start).min(RAW_CHUNK_POINTS);
                let bytes = pd.resize_for(m);
                encode_records(
                    bytes,
                    record_len,
                    chunk,
                    start,
                    m,
                    &scale,
                    &offset,
                    [ret, nret, psid],
                    &flags,
                    &fields,
                );
                lw.write_points(pd)
                    .map_err(|e| werr(path, format!("las: {e}")))?;
                start += m;
            }
            Ok(())
        };
        if let Err(e) = fill(&mut sink) {
            failed = Some(e);
            return Err(std::io::Error::other("stopped"));
        }
        let Some((mut lw, _)) = lw.take() else {
            return Err(std::io::Error::other("no writer"));
        };
        let empty = lw.header().number_of_points() == 0;
        lw.close().map_err(to_io)?;
        let mut inner = lw.into_inner().map_err(to_io)?;
        inner.flush()?;
        // LAS 1.4 R15 (2.4): the legacy point count and counts by return must be 0 for point
        // formats 6-10 (a file of them keeps no legacy compatibility); the las crate fills
        // them in where the counts fit. The 64-bit counts (bytes 247..375) hold them. The
        // legacy fields lie at bytes 107..131 of the public header block.
        let f = inner.get_mut();
        f.seek(SeekFrom::Start(107))?;
        f.write_all(&[0u8; 24])?;
        f.flush()?;
        if empty {
            // The las crate leaves a file without points with the bounds it starts from,
            // [inf, -inf], which readers (ours among them) refuse: a run that finds no change
            // must still write a readable layer. The six bounds (max x, min x, ... min z,
            // f64) lie at bytes 179..227 of the public header block in every LAS version.
            let f = inner.get_mut();
            f.seek(SeekFrom::Start(179))?;
            f.write_all(&[0u8; 48])?;
            f.flush()?;
        }
        Ok(())
    });
    if let Some(e) = failed {
        return Err(e);
    }
    written.map_err(E::from)
}

/// Encodes points `start..start + m` of `cloud` as format 6/7 records with extra bytes.
#[allow(clippy::too_many_arguments)]
fn encode_records(
    bytes: &mut [u8],
    record_len: usize,
    cloud: &Cloud,
    start: usize,
    m: usize,
    scale: &[f64; 3],
    offset: &[f64; 3],
    [ret, nret, psid]: [Option<&ScalarField>; 3],
    flags: &[Option<&ScalarField>; FLAG_FIELDS.len()],
    fields: &[OutField],
) {
    bytes.fill(0);
    for (j, rec) in bytes.chunks_exact_mut(record_len).take(m).enumerate() {
        let i = start + j;
        let p = cloud.xyz[i];
        for k in 0..3 {
            let v = ((p[k] - offset[k]) / scale[k]).round() as i32;
            rec[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
        }
        if let Some(v) = &cloud.intensity {
            rec[12..14].copy_from_slice(&v[i].to_le_bytes());
        }
        let r = ret.map_or(1, |f| f.values[i].clamp(0.0, 15.0) as u8);
        let nr = nret.map_or(1, |f| f.values[i].clamp(0.0, 15.0) as u8);
        rec[14] = (r & 0x0F) | (nr << 4);
        if let Some(v) = &cloud.classification {
            rec[16] = v[i];
        }
        if let Some(f) = psid {
            put_value(rec, 20, ScalarType::U16, f.values[i].clamp(0.0, 65535.0));
        }
        let flag = |k: usize, max: f64| flags[k].map_or(0, |f| f.values[i].clamp(0.0, max) as u8);
        rec[15] = flag(0, 15.0) | (flag(1, 3.0) << 4) | (flag(2, 1.0) << 6) | (flag(3, 1.0) << 7);
        if let Some(f) = flags[4] {
            let steps = (f.values[i] / SCAN_ANGLE_STEP_DEG).round();
            rec[18..20].copy_from_slice(&(steps.clamp(-30_000.0, 30_000.0) as i16).to_le_bytes());
        }
        rec[17] = flag(5, 255.0);
        if let Some(v) = &cloud.gps_time {
            rec[22..30].copy_from_slice(&v[i].to_le_bytes());
        }
        if let Some(c) = &cloud.color {
            for k in 0..3 {
                let v = u16::from(c[i][k]) * 257;
                rec[30 + 2 * k..32 + 2 * k].copy_from_slice(&v.to_le_bytes());
            }
        }
        for f in fields {
            // The sink checked that every chunk has the template's columns.
            match f.src {
                Source2::Field(j) => put_value(rec, f.at, f.ty, cloud.extra[j].values[i]),
                Source2::Normal(k) => {
                    let n = cloud.normal.as_ref().map_or(0.0, |n| n[i][k]);
                    put_value(rec, f.at, f.ty, f64::from(n))
                }
                Source2::TrackLen => {
                    let t = cloud.track_len.as_ref().map_or(0, |t| t[i]);
                    put_value(rec, f.at, f.ty, f64::from(t))
                }
                Source2::PointId => {
                    rec[f.at..f.at + 8].copy_from_slice(&cloud.point_id[i].to_le_bytes())
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_match_the_spec_lengths() {
        let lens = [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67];
        for (f, len) in lens.iter().enumerate() {
            assert_eq!(Layout::of(f as u8).unwrap().base_len, *len, "format {f}");
        }
        assert!(Layout::of(11).is_none());
    }

    #[test]
    fn values_round_trip_through_put_and_get() {
        let mut b = [0u8; 8];
        for (ty, v) in [
            (ScalarType::U8, 200.0),
            (ScalarType::I8, -100.0),
            (ScalarType::U16, 60000.0),
            (ScalarType::I16, -30000.0),
            (ScalarType::U32, 4e9),
            (ScalarType::I32, -2e9),
            (ScalarType::U64, 9.0e15),
            (ScalarType::I64, -9.0e15),
            (ScalarType::F32, 0.5),
            (ScalarType::F64, 1.0 / 3.0),
        ] {
            put_value(&mut b, 0, ty, v);
            assert_eq!(get_value(&b, 0, ty), v, "{ty:?}");
        }
    }

    #[test]
    fn extra_bytes_descriptors_round_trip() {
        let fields = [
            OutField {
                name: "point_id".into(),
                ty: ScalarType::U64,
                at: 30,
                src: Source2::PointId,
            },
            OutField {
                name: "err".into(),
                ty: ScalarType::F32,
                at: 38,
                src: Source2::PointId,
            },
        ];
        let data = extra_bytes_vlr(&fields);
        assert_eq!(data.len(), 2 * EXTRA_BYTES_DESCRIPTOR_LEN);
        let ctx = Ctx {
            path: Path::new("x.las"),
        };
        let d = parse_extra_bytes(&data, 12, &ctx).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!(
            (d[0].name.as_str(), d[0].ty, d[0].at),
            ("point_id", ScalarType::U64, 0)
        );
        assert_eq!(
            (d[1].name.as_str(), d[1].ty, d[1].at),
            ("err", ScalarType::F32, 8)
        );
        // Records too short for the descriptors.
        assert!(parse_extra_bytes(&data, 10, &ctx).is_err());
    }

    #[test]
    fn axis_transform_keeps_tenth_mm_and_coarsens_when_needed() {
        let (s, o) = axis_transform(500_000.25, 500_900.0, None, None, 1e-4).unwrap();
        assert_eq!((s, o), (1e-4, 500_000.0));
        let (s, _) = axis_transform(0.0, 1e6, None, None, 1e-4).unwrap();
        assert_eq!(s, 1e-3);
        assert!(axis_transform(0.0, 1e6, Some(1e-4), None, 1e-4).is_none());
    }
}
