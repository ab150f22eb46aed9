//! PCD (PCL's Point Cloud Data format, v0.7) reading: `DATA ascii`, `binary` and
//! `binary_compressed`.
//!
//! The paper's released clouds are PCD files, so this reader is where those enter ingest.
//! Like every reader in [`crate::io`] it fills the caller's [`Cloud`] chunk by chunk.
//!
//! # Fields
//!
//! | column | PCD fields |
//! |---|---|
//! | position | `x`, `y`, `z` (required) |
//! | colour | `rgb` or `rgba`, 4 bytes (`F`, `U` or `I`) holding PCL's packed `0x00RRGGBB` (`0xAARRGGBB`; alpha dropped); else separate `r`/`g`/`b` or `red`/`green`/`blue` fields, converted as in [`crate::io::ply`] |
//! | normal | `normal_x`, `normal_y`, `normal_z` (all three needed) |
//! | intensity | `intensity` (rounded, clamped to 0..65535) |
//! | classification | `classification`, `class` |
//! | GPS time | `gps_time` |
//!
//! Every other field is kept as an extra [`crate::cloud::ScalarField`] with its type:
//! `curvature`, and `label`, which PCL uses for segment labels (`PointXYZL`,
//! `PointXYZRGBL`), not class codes. A field with `COUNT n > 1` becomes extras `name_0` ..
//! `name_{n-1}`. Fields named `_` are padding and skipped.
//!
//! In ascii files an `rgb` field of type `F` written as a plain integer (what PCL >= 1.8
//! writes, because packed colours with alpha 255 are NaN as floats) is taken as the packed
//! bits; any other text is parsed as a float whose bits are the colour.
//!
//! # Invalid points and the viewpoint
//!
//! Organized clouds (`HEIGHT > 1`, e.g. from a depth camera) mark invalid pixels with NaN
//! coordinates. These points are dropped, as PCL users expect (`removeNaNFromPointCloud`);
//! [`PcdReader::dropped_points`] counts them, and point ids number the points that remain,
//! 0-based. Infinite coordinates are not PCL's marker and are not dropped, so
//! [`crate::io::open`]'s check refuses them.
//!
//! `VIEWPOINT` (the sensor pose, translation + quaternion) is **not** applied: PCL's
//! `loadPCDFile` and CloudCompare return the points as stored, and PCL itself uses the
//! viewpoint both as a pose (viewer) and as a position in the points' frame (normal
//! orientation), so no single transform is right. [`PcdReader::viewpoint`] returns it and
//! [`CloudInfo::encoding`] mentions a non-identity one.
//!
//! # binary_compressed
//!
//! The data is one LZF block (`u32` compressed size, `u32` uncompressed size, then the
//! block) holding the fields column-major (all `x`, then all `y`, ...). It cannot be decoded
//! in pieces, so the first `read_chunk` reads and decompresses the whole block (memory: the
//! compressed and the decompressed size, at most 2 GiB) and later calls emit it chunk by
//! chunk. The sizes are checked against the file and the point count at `open`.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use super::ply::{
    check_binary_tail, check_text_tail, decode_columns, encode_token, finish_columns, line_error,
    read_full, BadValue, Column, Dest, LineReader, BATCH_BYTES,
};
use super::{CloudInfo, Format, IoError, Location, PointReader};
use crate::cloud::{Cloud, ScalarType};

/// Largest number of values per point accepted (PCL's biggest descriptor has 1980).
const MAX_VALUES_PER_POINT: usize = 4096;
/// Largest LZF expansion: 3 compressed bytes give at most 264 bytes.
const LZF_MAX_RATIO: u64 = 88;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DataKind {
    Ascii,
    Binary,
    Compressed,
}

#[derive(Debug, Clone)]
struct FieldDecl {
    name: String,
    size: usize,
    kind: char,
    count: usize,
}

/// Where a column's values lie in a column-major binary_compressed block.
#[derive(Debug, Clone, Copy)]
struct BlockPlace {
    /// Byte offset of the field's block.
    start: usize,
    /// Bytes per point of the field (`size * count`).
    stride: usize,
    /// Offset of this element within the field.
    offset: usize,
}

enum Data {
    Ascii {
        lines: LineReader<BufReader<File>>,
    },
    Binary {
        reader: BufReader<File>,
        pos: u64,
    },
    Compressed {
        /// The still unread file, until the first read.
        reader: Option<BufReader<File>>,
        /// Offset of the LZF data (after the two sizes).
        pos: u64,
        compressed: usize,
        uncompressed: usize,
        block: Vec<u8>,
        places: Vec<BlockPlace>,
    },
}

/// Streaming PCD reader; see the module docs.
pub struct PcdReader {
    info: CloudInfo,
    data: Data,
    columns: Vec<Column>,
    point_step: usize,
    /// Points the header announces.
    points: u64,
    /// Records consumed, dropped ones included.
    next: u64,
    /// Points returned so far (the next point id).
    emitted: u64,
    dropped: u64,
    viewpoint: [f64; 7],
    width: u64,
    height: u64,
    scratch: Vec<u8>,
    record_lines: Vec<u64>,
    keep: Vec<bool>,
    /// For ascii data: what the header announces, for the check that nothing follows the
    /// points (binary data is checked when the file is opened).
    tail: Option<String>,
}

fn scalar_type(kind: char, size: usize) -> Option<ScalarType> {
    Some(match (kind, size) {
        ('I', 1) => ScalarType::I8,
        ('I', 2) => ScalarType::I16,
        ('I', 4) => ScalarType::I32,
        ('I', 8) => ScalarType::I64,
        ('U', 1) => ScalarType::U8,
        ('U', 2) => ScalarType::U16,
        ('U', 4) => ScalarType::U32,
        ('U', 8) => ScalarType::U64,
        ('F', 4) => ScalarType::F32,
        ('F', 8) => ScalarType::F64,
        _ => return None,
    })
}

struct Header {
    fields: Vec<FieldDecl>,
    width: u64,
    height: u64,
    points: u64,
    points_line: u64,
    viewpoint: [f64; 7],
    kind: DataKind,
    fields_line: u64,
}

fn parse_header(lines: &mut LineReader<BufReader<File>>, path: &Path) -> Result<Header, IoError> {
    let perr = |line: u64, msg: String| IoError::Parse {
        path: path.into(),
        at: Location::Line(line),
        msg: format!("pcd header: {msg}"),
    };
    let mut names: Option<(Vec<String>, u64)> = None;
    let mut sizes: Option<(Vec<usize>, u64)> = None;
    let mut types: Option<(Vec<char>, u64)> = None;
    let mut counts: Option<(Vec<usize>, u64)> = None;
    let mut width: Option<u64> = None;
    let mut height: Option<u64> = None;
    let mut points: Option<(u64, u64)> = None;
    let mut viewpoint = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
    let mut seen_any = false;
    let (kind, data_line) = loop {
        let no = lines.line() + 1;
        if lines.consumed() > 1 << 20 {
            return Err(perr(no, "header longer than 1 MiB".into()));
        }
        let raw = match lines.next_line() {
            Ok(Some(l)) => l,
            Ok(None) if !seen_any => {
                return Err(IoError::BadMagic {
                    path: path.into(),
                    format: "PCD",
                })
            }
            Ok(None) => {
                return Err(IoError::Truncated {
                    path: path.into(),
                    at: Location::Line(no),
                    what: "pcd header without a DATA line".into(),
                })
            }
            Err(e) => return Err(line_error(e, path, no)),
        };
        let text = match std::str::from_utf8(raw) {
            Ok(t) => t,
            Err(_) if !seen_any => {
                return Err(IoError::BadMagic {
                    path: path.into(),
                    format: "PCD",
                })
            }
            Err(_) => return Err(perr(no, "header line is not valid UTF-8".into())),
        };
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut tok = text.split_ascii_whitespace();
        let keyword = tok.next().unwrap_or("").to_ascii_uppercase();
        let args: Vec<&str> = tok.collect();
        let num = |s: &str, what: &str| -> Result<u64, IoError> {
            s.parse().map_err(|_| perr(no, format!("bad {what} {s:?}")))
        };
        let one = |what: &str| -> Result<&str, IoError> {
            match args[..] {
                [a] => Ok(a),
                _ => Err(perr(no, format!("{what} needs one value"))),
            }
        };
        match keyword.as_str() {
            "VERSION" => {}
            "FIELDS" | "COLUMNS" => {
                names = Some((args.iter().map(|s| s.to_string()).collect(), no))
            }
            "SIZE" => {
                let v = args
                    .iter()
                    .map(|s| num(s, "SIZE").map(|v| v as usize))
                    .collect::<Result<_, _>>()?;
                sizes = Some((v, no));
            }
            "TYPE" => {
                let v = args
                    .iter()
                    .map(|s| match *s {
                        "I" | "U" | "F" | "i" | "u" | "f" => {
                            Ok(s.to_ascii_uppercase().chars().next().unwrap_or('?'))
                        }
                        _ => Err(perr(no, format!("unknown TYPE {s:?} (expected I, U or F)"))),
                    })
                    .collect::<Result<_, _>>()?;
                types = Some((v, no));
            }
            "COUNT" => {
                let v = args
                    .iter()
                    .map(|s| num(s, "COUNT").map(|v| v as usize))
                    .collect::<Result<_, _>>()?;
                counts = Some((v, no));
            }
            "WIDTH" => width = Some(num(one("WIDTH")?, "WIDTH")?),
            "HEIGHT" => height = Some(num(one("HEIGHT")?, "HEIGHT")?),
            "POINTS" => points = Some((num(one("POINTS")?, "POINTS")?, no)),
            "VIEWPOINT" => {
                if args.len() != 7 {
                    return Err(perr(
                        no,
                        "VIEWPOINT needs 7 values (tx ty tz qw qx qy qz)".into(),
                    ));
                }
                for (v, s) in viewpoint.iter_mut().zip(&args) {
                    *v = s
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| perr(no, format!("bad VIEWPOINT value {s:?}")))?;
                }
            }
            "DATA" => {
                let kind = match one("DATA")? {
                    "ascii" => DataKind::Ascii,
                    "binary" => DataKind::Binary,
                    "binary_compressed" => DataKind::Compressed,
                    other => return Err(perr(no, format!("unknown DATA encoding {other:?}"))),
                };
                break (kind, no);
            }
            other if !seen_any => {
                let _ = other;
                return Err(IoError::BadMagic {
                    path: path.into(),
                    format: "PCD",
                });
            }
            other => return Err(perr(no, format!("unknown header keyword {other:?}"))),
        }
        seen_any = true;
    };
    let (names, fields_line) = names.ok_or_else(|| perr(data_line, "no FIELDS line".into()))?;
    let (sizes, size_line) = sizes.ok_or_else(|| perr(data_line, "no SIZE line".into()))?;
    let (types, type_line) = types.ok_or_else(|| perr(data_line, "no TYPE line".into()))?;
    let (counts, count_line) = counts.unwrap_or_else(|| (vec![1; names.len()], fields_line));
    for (len, what, line) in [
        (sizes.len(), "SIZE", size_line),
        (types.len(), "TYPE", type_line),
        (counts.len(), "COUNT", count_line),
    ] {
        if len != names.len() {
            return Err(perr(
                line,
                format!("{what} has {len} entries for {} FIELDS", names.len()),
            ));
        }
    }
    let mut fields = Vec::with_capacity(names.len());
    for i in 0..names.len() {
        if scalar_type(types[i], sizes[i]).is_none() {
            return Err(perr(
                size_line,
                format!(
                    "field {:?}: TYPE {} with SIZE {} is not a valid type",
                    names[i], types[i], sizes[i]
                ),
            ));
        }
        if counts[i] == 0 {
            return Err(perr(
                count_line,
                format!("field {:?} has COUNT 0", names[i]),
            ));
        }
        if names[i] != "_" && names[..i].contains(&names[i]) {
            return Err(perr(fields_line, format!("duplicate field {:?}", names[i])));
        }
        fields.push(FieldDecl {
            name: names[i].clone(),
            size: sizes[i],
            kind: types[i],
            count: counts[i],
        });
    }
    let values: usize = counts.iter().fold(0usize, |a, &c| a.saturating_add(c));
    if values > MAX_VALUES_PER_POINT {
        return Err(perr(
            count_line,
            format!("{values} values per point (at most {MAX_VALUES_PER_POINT} supported)"),
        ));
    }
    let height = height.unwrap_or(1);
    let (points, points_line) = match (points, width) {
        (Some(p), _) => p,
        (None, Some(w)) => (w.saturating_mul(height), data_line),
        (None, None) => return Err(perr(data_line, "neither POINTS nor WIDTH given".into())),
    };
    let width = width.unwrap_or(points);
    if width.checked_mul(height) != Some(points) {
        return Err(perr(
            points_line,
            format!("POINTS {points} differs from WIDTH {width} x HEIGHT {height}"),
        ));
    }
    Ok(Header {
        fields,
        width,
        height,
        points,
        points_line,
        viewpoint,
        kind,
        fields_line,
    })
}

/// Columns of the row-major record, with their destinations (see the module docs).
fn columns_of(fields: &[FieldDecl], path: &Path, fields_line: u64) -> Result<Vec<Column>, IoError> {
    let lower: Vec<String> = fields.iter().map(|f| f.name.to_ascii_lowercase()).collect();
    let find = |n: &str| lower.iter().position(|l| l == n);
    let single = |i: usize| fields[i].count == 1;
    let mut dest_of: Vec<Option<Dest>> = vec![None; fields.len()];
    for (k, n) in ["x", "y", "z"].iter().enumerate() {
        match find(n) {
            Some(i) if single(i) => dest_of[i] = Some(Dest::Coord(k)),
            Some(_) => {
                return Err(IoError::Parse {
                    path: path.into(),
                    at: Location::Line(fields_line),
                    msg: format!("pcd header: field {n} has COUNT > 1"),
                })
            }
            None => {
                return Err(IoError::Parse {
                    path: path.into(),
                    at: Location::Line(fields_line),
                    msg: format!("pcd header: no field {n}"),
                })
            }
        }
    }
    if let Some(i) = find("rgb").or_else(|| find("rgba")) {
        if single(i) && fields[i].size == 4 {
            dest_of[i] = Some(Dest::PackedRgb);
        }
    }
    if !dest_of.contains(&Some(Dest::PackedRgb)) {
        let rgb: Vec<Option<usize>> = [["r", "red"], ["g", "green"], ["b", "blue"]]
            .iter()
            .map(|n| find(n[0]).or_else(|| find(n[1])))
            .collect();
        if let [Some(a), Some(b), Some(c)] = rgb[..] {
            if [a, b, c].iter().all(|&i| single(i)) {
                for (k, i) in [a, b, c].into_iter().enumerate() {
                    dest_of[i] = Some(Dest::Color(k));
                }
            }
        }
    }
    let normals: Vec<Option<usize>> = ["normal_x", "normal_y", "normal_z"]
        .iter()
        .map(|n| find(n))
        .collect();
    if let [Some(a), Some(b), Some(c)] = normals[..] {
        if [a, b, c].iter().all(|&i| single(i)) {
            for (k, i) in [a, b, c].into_iter().enumerate() {
                dest_of[i] = Some(Dest::Normal(k));
            }
        }
    }
    for (names, dest) in [
        (&["intensity"][..], Dest::Intensity),
        (&["classification", "class"][..], Dest::Classification),
        (&["gps_time"][..], Dest::GpsTime),
    ] {
        if let Some(i) = names.iter().find_map(|n| find(n)) {
            if single(i) && dest_of[i].is_none() {
                dest_of[i] = Some(dest);
            }
        }
    }
    let mut columns = Vec::new();
    let mut offset = 0usize;
    for (i, f) in fields.iter().enumerate() {
        let ty = scalar_type(f.kind, f.size).unwrap_or(ScalarType::U8);
        for k in 0..f.count {
            let dest = if f.name == "_" {
                Dest::Skip
            } else {
                dest_of[i].unwrap_or(Dest::Extra(0))
            };
            let name = if f.count > 1 {
                format!("{}_{k}", f.name)
            } else {
                f.name.clone()
            };
            columns.push(Column {
                name,
                ty,
                offset,
                dest,
            });
            offset += f.size;
        }
    }
    Ok(columns)
}

/// Whether a viewpoint is the identity pose.
fn is_identity(vp: &[f64; 7]) -> bool {
    vp[..3].iter().all(|&v| v == 0.0) && vp[3].abs() == 1.0 && vp[4..].iter().all(|&v| v == 0.0)
}

impl PcdReader {
    /// Opens `path`, parses the header and checks the announced sizes against the file.
    pub fn open(path: &Path) -> Result<Self, IoError> {
        let open_err = |source| IoError::Open {
            path: path.into(),
            source,
        };
        let file = File::open(path).map_err(open_err)?;
        let file_len = file.metadata().map_err(open_err)?.len();
        if file_len == 0 {
            return Err(IoError::Empty { path: path.into() });
        }
        let mut lines = LineReader::new(BufReader::with_capacity(1 << 16, file), 0);
        let h = parse_header(&mut lines, path)?;
        let mut columns = columns_of(&h.fields, path, h.fields_line)?;
        let schema = finish_columns(&mut columns);
        let point_step: usize = columns.iter().map(|c| c.ty.size()).sum();
        let data_start = lines.consumed();
        let remaining = file_len.saturating_sub(data_start);
        let lie = |need: u128, what: &str| {
            IoError::Truncated {
            path: path.into(),
            at: Location::Byte(file_len),
            what: format!(
                "the header announces {} points (line {}), which need {what}{need} bytes, but only {remaining} bytes follow the header",
                h.points, h.points_line
            ),
        }
        };
        let data_bytes = h.points as u128 * point_step as u128;
        let declared = format!(
            "the header announces {} {} (line {})",
            h.points,
            if h.points == 1 { "point" } else { "points" },
            h.points_line
        );
        let data = match h.kind {
            DataKind::Ascii => {
                // One digit and one separator per value; the last newline may be missing.
                let need = (h.points as u128 * 2 * columns.len() as u128).saturating_sub(1);
                if need > remaining as u128 {
                    return Err(lie(need, "at least "));
                }
                Data::Ascii { lines }
            }
            DataKind::Binary => {
                if data_bytes > remaining as u128 {
                    return Err(lie(data_bytes, ""));
                }
                check_binary_tail(path, data_start + data_bytes as u64, file_len, &declared)?;
                Data::Binary {
                    reader: lines.into_inner(),
                    pos: data_start,
                }
            }
            DataKind::Compressed => {
                let mut reader = lines.into_inner();
                let mut sizes = [0u8; 8];
                let got = read_full(&mut reader, &mut sizes).map_err(|source| IoError::Read {
                    path: path.into(),
                    at: Location::Byte(data_start),
                    source,
                })?;
                if got < 8 {
                    return Err(IoError::Truncated {
                        path: path.into(),
                        at: Location::Byte(data_start + got as u64),
                        what: "binary_compressed sizes".into(),
                    });
                }
                let compressed =
                    u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]) as u64;
                let uncompressed =
                    u32::from_le_bytes([sizes[4], sizes[5], sizes[6], sizes[7]]) as u64;
                let perr = |at: u64, msg: String| IoError::Parse {
                    path: path.into(),
                    at: Location::Byte(at),
                    msg: format!("binary_compressed: {msg}"),
                };
                if compressed > remaining - 8 {
                    return Err(IoError::Truncated {
                        path: path.into(),
                        at: Location::Byte(file_len),
                        what: format!(
                            "binary_compressed block of {compressed} bytes, {} bytes in the file",
                            remaining - 8
                        ),
                    });
                }
                if uncompressed as u128 != data_bytes {
                    return Err(perr(
                        data_start + 4,
                        format!(
                            "uncompressed size {uncompressed} differs from {} points x {point_step} bytes",
                            h.points
                        ),
                    ));
                }
                if uncompressed > compressed.saturating_mul(LZF_MAX_RATIO) + 64 {
                    return Err(perr(
                        data_start,
                        format!("{compressed} compressed bytes cannot hold {uncompressed} bytes"),
                    ));
                }
                check_binary_tail(
                    path,
                    data_start + 8 + compressed,
                    file_len,
                    &format!("{declared} in a binary_compressed block of {compressed} bytes"),
                )?;
                if uncompressed > i32::MAX as u64 {
                    return Err(IoError::Unsupported {
                        path: path.into(),
                        what: format!(
                            "binary_compressed block of {uncompressed} bytes (at most 2 GiB)"
                        ),
                    });
                }
                let mut places = Vec::with_capacity(columns.len());
                let mut field_start = 0usize;
                let mut ci = 0usize;
                let points = h.points as usize;
                for f in &h.fields {
                    let stride = f.size * f.count;
                    for k in 0..f.count {
                        places.push(BlockPlace {
                            start: field_start,
                            stride,
                            offset: k * f.size,
                        });
                        ci += 1;
                    }
                    field_start += stride * points;
                }
                debug_assert_eq!(ci, columns.len());
                Data::Compressed {
                    reader: Some(reader),
                    pos: data_start + 8,
                    compressed: compressed as usize,
                    uncompressed: uncompressed as usize,
                    block: Vec::new(),
                    places,
                }
            }
        };
        let kind = match h.kind {
            DataKind::Ascii => "ascii",
            DataKind::Binary => "binary",
            DataKind::Compressed => "binary_compressed",
        };
        let mut encoding = format!("DATA {kind}");
        if h.height > 1 {
            encoding.push_str(&format!(
                ", organized {}x{} (NaN points dropped)",
                h.width, h.height
            ));
        }
        if !is_identity(&h.viewpoint) {
            let v = h.viewpoint;
            encoding.push_str(&format!(
                ", VIEWPOINT {} {} {} {} {} {} {} not applied",
                v[0], v[1], v[2], v[3], v[4], v[5], v[6]
            ));
        }
        let info = CloudInfo {
            path: path.into(),
            format: Format::Pcd,
            encoding,
            point_count: Some(h.points),
            bounds: None,
            crs: None,
            schema,
            files: vec![path.into()],
        };
        Ok(PcdReader {
            info,
            data,
            columns,
            point_step,
            points: h.points,
            next: 0,
            emitted: 0,
            dropped: 0,
            viewpoint: h.viewpoint,
            width: h.width,
            height: h.height,
            scratch: Vec::new(),
            record_lines: Vec::new(),
            keep: Vec::new(),
            tail: (h.kind == DataKind::Ascii).then_some(declared),
        })
    }

    /// The header's `VIEWPOINT`: translation `tx ty tz` and quaternion `qw qx qy qz`, not
    /// applied to the points (see the module docs).
    pub fn viewpoint(&self) -> [f64; 7] {
        self.viewpoint
    }

    /// `WIDTH` and `HEIGHT` of the header (`HEIGHT > 1` for organized clouds).
    pub fn dimensions(&self) -> (u64, u64) {
        (self.width, self.height)
    }

    /// Points with a NaN coordinate dropped so far (invalid pixels of organized clouds).
    pub fn dropped_points(&self) -> u64 {
        self.dropped
    }

    /// Reads and decompresses the binary_compressed block, once.
    fn load_block(&mut self) -> Result<(), IoError> {
        let Data::Compressed {
            reader,
            pos,
            compressed,
            uncompressed,
            block,
            ..
        } = &mut self.data
        else {
            return Ok(());
        };
        let Some(mut r) = reader.take() else {
            return Ok(());
        };
        if *uncompressed == 0 {
            return Ok(());
        }
        let path = &self.info.path;
        let mut raw = vec![0u8; *compressed];
        let got = read_full(&mut r, &mut raw).map_err(|source| IoError::Read {
            path: path.clone(),
            at: Location::Byte(*pos),
            source,
        })?;
        if got < raw.len() {
            return Err(IoError::Truncated {
                path: path.clone(),
                at: Location::Byte(*pos + got as u64),
                what: "binary_compressed block".into(),
            });
        }
        let out = lzf::decompress(&raw, *uncompressed).map_err(|e| IoError::Parse {
            path: path.clone(),
            at: Location::Byte(*pos),
            msg: format!("binary_compressed: corrupt LZF block ({e:?})"),
        })?;
        if out.len() != *uncompressed {
            return Err(IoError::Parse {
                path: path.clone(),
                at: Location::Byte(*pos),
                msg: format!(
                    "binary_compressed: block decompresses to {} bytes, header says {uncompressed}",
                    out.len()
                ),
            });
        }
        *block = out;
        Ok(())
    }
}

/// Keeps the points `start + i` of `cloud` with `keep[i]`, in order.
fn retain_from(cloud: &mut Cloud, start: usize, keep: &[bool]) {
    fn col<T: Copy>(v: &mut Vec<T>, start: usize, keep: &[bool]) {
        let mut w = start;
        for (i, &k) in keep.iter().enumerate() {
            if k {
                v[w] = v[start + i];
                w += 1;
            }
        }
        v.truncate(w);
    }
    col(&mut cloud.xyz, start, keep);
    col(&mut cloud.point_id, start, keep);
    if let Some(c) = &mut cloud.color {
        col(c, start, keep);
    }
    if let Some(c) = &mut cloud.normal {
        col(c, start, keep);
    }
    if let Some(c) = &mut cloud.track_len {
        col(c, start, keep);
    }
    if let Some(c) = &mut cloud.intensity {
        col(c, start, keep);
    }
    if let Some(c) = &mut cloud.classification {
        col(c, start, keep);
    }
    if let Some(c) = &mut cloud.gps_time {
        col(c, start, keep);
    }
    for f in &mut cloud.extra {
        col(&mut f.values, start, keep);
    }
}

/// Parses one ascii token; a packed `F` colour written as an integer keeps its bits.
fn encode_pcd_token(tok: &str, c: &Column, out: &mut [u8]) -> Result<(), String> {
    if c.dest == Dest::PackedRgb
        && c.ty == ScalarType::F32
        && tok.bytes().all(|b| b.is_ascii_digit())
    {
        let bits: u32 = tok
            .parse()
            .map_err(|_| format!("{tok:?} is not a packed colour"))?;
        out.copy_from_slice(&bits.to_le_bytes());
        return Ok(());
    }
    encode_token(tok, c.ty, out)
}

impl PointReader for PcdReader {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        buf.reset_to(&self.info.schema);
        self.load_block()?;
        let rs = self.point_step;
        let per_batch = (BATCH_BYTES / rs.max(1)).max(1);
        while buf.len() < max_points && self.next < self.points {
            let k = per_batch
                .min(max_points - buf.len())
                .min((self.points - self.next) as usize);
            let bytes = k * rs;
            let start = buf.len();
            let batch_start = self.next;
            let path = &self.info.path;
            let r: Result<(), BadValue> = match &mut self.data {
                Data::Binary { reader, pos } => {
                    if self.scratch.len() < bytes {
                        self.scratch.resize(bytes, 0);
                    }
                    let data = &mut self.scratch[..bytes];
                    let got = read_full(reader, data).map_err(|source| IoError::Read {
                        path: path.clone(),
                        at: Location::Byte(*pos),
                        source,
                    })?;
                    if got < bytes {
                        return Err(IoError::Truncated {
                            path: path.clone(),
                            at: Location::Byte(*pos + got as u64),
                            what: format!(
                                "point {} of {}",
                                batch_start + (got / rs) as u64,
                                self.points
                            ),
                        });
                    }
                    *pos += bytes as u64;
                    let data: &[u8] = data;
                    decode_columns(&self.columns, buf, k, false, |_, c| (data, rs, c.offset))
                }
                Data::Compressed { block, places, .. } => {
                    let block: &[u8] = block;
                    let first = batch_start as usize;
                    decode_columns(&self.columns, buf, k, false, |i, _| match places.get(i) {
                        Some(p) => {
                            let from = p.start + first * p.stride;
                            (block.get(from..).unwrap_or(&[]), p.stride, p.offset)
                        }
                        None => (&[], 1, 0),
                    })
                }
                Data::Ascii { lines } => {
                    if self.scratch.len() < bytes {
                        self.scratch.resize(bytes, 0);
                    }
                    self.record_lines.clear();
                    let mut filled = 0;
                    while filled < k {
                        let no = lines.line() + 1;
                        let line = match lines.next_line() {
                            Ok(Some(l)) => l,
                            Ok(None) => {
                                return Err(IoError::Truncated {
                                    path: path.clone(),
                                    at: Location::Line(no),
                                    what: format!(
                                        "point {} of {}",
                                        batch_start + filled as u64,
                                        self.points
                                    ),
                                })
                            }
                            Err(e) => return Err(line_error(e, path, no)),
                        };
                        let perr = |msg: String| IoError::Parse {
                            path: path.clone(),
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
                            encode_pcd_token(tok, c, &mut rec[c.offset..c.offset + c.ty.size()])
                                .map_err(|m| perr(format!("field {}: {m}", c.name)))?;
                            nvals += 1;
                        }
                        let extra = toks.count();
                        if nvals < self.columns.len() || extra > 0 {
                            return Err(perr(format!(
                                "point {} has {} values, expected {}",
                                batch_start + filled as u64,
                                nvals + extra,
                                self.columns.len()
                            )));
                        }
                        self.record_lines.push(no);
                        filled += 1;
                    }
                    let data: &[u8] = &self.scratch[..bytes];
                    decode_columns(&self.columns, buf, k, false, |_, c| (data, rs, c.offset))
                }
            };
            // PCD has no point-id or track-length destination, so decoding cannot refuse a
            // value.
            debug_assert!(r.is_ok());
            self.next += k as u64;
            // Drop invalid (NaN) points of organized clouds. An unorganized cloud's NaN is
            // no marker: it stays for `io::open`'s check, which refuses it by its point.
            let nan = |p: &[f64; 3]| p.iter().any(|v| v.is_nan());
            if self.height > 1 && buf.xyz[start..].iter().any(nan) {
                self.keep.clear();
                self.keep.extend(buf.xyz[start..].iter().map(|p| !nan(p)));
                retain_from(buf, start, &self.keep);
                self.dropped += (k - (buf.len() - start)) as u64;
            }
            for (i, id) in buf.point_id[start..].iter_mut().enumerate() {
                *id = self.emitted + i as u64;
            }
            self.emitted += (buf.len() - start) as u64;
        }
        if self.next >= self.points {
            if let (Data::Ascii { lines }, Some(declared)) = (&mut self.data, self.tail.take()) {
                check_text_tail(lines, &self.info.path, &declared)?;
            }
            // Free the decompressed block once everything is out.
            if let Data::Compressed { block, .. } = &mut self.data {
                *block = Vec::new();
            }
        }
        Ok(buf.len())
    }
}
