//! GNSS/INS poses of the input images: a pose CSV, or the photos' EXIF GPS tags.
//!
//! The first input of [`crate::reconstruct::reconstruct`]: each image gets an approximate
//! position, which restricts matching to nearby images and geo-registers the model
//! ([`super::georef`]). Positions come either from a CSV ([`read_pose_csv`]) or, when no
//! pose file is given, from each photo's EXIF GPS tags ([`read_exif`]); both are then taken
//! into the projected working CRS with the CRS engine ([`to_working_crs`], [`utm_zone_crs`]).
//!
//! # Pose CSV
//!
//! One header line, then one line per image. The delimiter is `,` (or `;` or a tab, if the
//! header uses one, else whitespace); blank lines and lines starting with `#` are skipped;
//! fields may be double-quoted. Column names are case-insensitive:
//!
//! | column | names accepted | meaning |
//! |---|---|---|
//! | image | `name`, `image`, `image_name`, `file`, `filename` | file name, relative to the image folder (or its bare file name) |
//! | time | `time`, `timestamp`, `t`, `time_s`, `gps_time` | optional: seconds (any epoch) or ISO 8601 (`2014-06-07T10:24:05.656Z`) |
//! | position | `lat`/`latitude`, `lon`/`lng`/`longitude` | WGS 84 degrees (EPSG:4326), or ... |
//! | | `easting`/`e`/`x`, `northing`/`n`/`y` | ... projected, in the pose CRS (default: the working CRS) |
//! | height | `height`, `h`, `alt`, `altitude`, `z` | metres (projected: the CRS's vertical unit) |
//! | attitude | `roll`, `pitch`, `yaw` (or `heading`) | optional, degrees (INS body attitude) |
//!
//! Other columns (speed, accuracy, ...) are ignored and listed in [`PoseTable::ignored_columns`].
//! Every bad line is an [`IoError::Parse`] naming the file, the 1-based line and the column.
//!
//! ```
//! use citydiff::reconstruct::poses::{parse_pose_csv, PositionKind};
//! let csv = "name,time,lat,lon,height\n01.jpg,0.0,55.69817,13.19539,37\n02.jpg,1.5,55.69824,13.19520,38\n";
//! let t = parse_pose_csv(csv.as_bytes(), std::path::Path::new("poses.csv"))?;
//! assert_eq!(t.kind, PositionKind::Geographic);
//! assert_eq!(t.records[1].position, [13.19520, 55.69824, 38.0]); // x = lon, y = lat
//! # Ok::<(), citydiff::io::IoError>(())
//! ```

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::crs::{Crs, Transformer};
use crate::io::{IoError, Location};

/// Pose files larger than this are refused (a pose line is ~100 bytes: 10M images).
pub const MAX_POSE_FILE_BYTES: u64 = 1 << 30;

/// What the position columns hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionKind {
    /// Longitude, latitude (degrees, WGS 84), height.
    Geographic,
    /// Easting, northing, height in a projected CRS.
    Projected,
}

/// One line of a pose file (or one photo's EXIF GPS).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseRecord {
    /// Image name as written in the file.
    pub name: String,
    /// Capture time, seconds (the file's epoch; ISO times are seconds since 1970 UTC).
    pub time_s: Option<f64>,
    /// `[lon, lat, height]` (geographic) or `[easting, northing, height]` (projected).
    pub position: [f64; 3],
    /// `[roll, pitch, yaw]`, degrees, when the file has them.
    pub rpy_deg: Option<[f64; 3]>,
    /// 1-based line in the pose file (0 for EXIF).
    pub line: u64,
}

/// A parsed pose file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseTable {
    pub path: PathBuf,
    pub kind: PositionKind,
    pub records: Vec<PoseRecord>,
    /// Header columns that were not understood (kept out of the records).
    pub ignored_columns: Vec<String>,
}

impl PoseTable {
    /// The record for an image: by its name relative to the image folder, else by bare file
    /// name (`"left/000123.jpg"` matches a record `"000123.jpg"` and vice versa). A bare
    /// name that several records share matches none of them.
    pub fn lookup<'a>(&'a self, index: &PoseIndex, image_name: &str) -> Option<&'a PoseRecord> {
        if let Some(&i) = index.exact.get(image_name) {
            return self.records.get(i);
        }
        match index.by_file.get(file_name(image_name)) {
            Some(Some(i)) => self.records.get(*i),
            _ => None,
        }
    }

    /// Index for [`PoseTable::lookup`].
    pub fn index(&self) -> PoseIndex {
        let mut exact = HashMap::new();
        let mut by_file: HashMap<String, Option<usize>> = HashMap::new();
        for (i, r) in self.records.iter().enumerate() {
            exact.insert(r.name.clone(), i);
            by_file
                .entry(file_name(&r.name).to_string())
                .and_modify(|e| *e = None)
                .or_insert(Some(i));
        }
        PoseIndex { exact, by_file }
    }
}

/// Name lookups of a [`PoseTable`].
#[derive(Debug, Clone, Default)]
pub struct PoseIndex {
    exact: HashMap<String, usize>,
    /// Bare file name -> record, `None` where ambiguous.
    by_file: HashMap<String, Option<usize>>,
}

fn file_name(name: &str) -> &str {
    name.rsplit(['/', '\\']).next().unwrap_or(name)
}

/// Reads a pose CSV (see the module docs).
pub fn read_pose_csv(path: &Path) -> Result<PoseTable, IoError> {
    let open_err = |source| IoError::Open {
        path: path.into(),
        source,
    };
    let file = File::open(path).map_err(open_err)?;
    let len = file.metadata().map_err(open_err)?.len();
    if len > MAX_POSE_FILE_BYTES {
        return Err(IoError::Unsupported {
            path: path.into(),
            what: format!("pose file of {len} bytes (limit {MAX_POSE_FILE_BYTES})"),
        });
    }
    let mut bytes = Vec::with_capacity(len as usize);
    BufReader::new(file)
        .take(MAX_POSE_FILE_BYTES)
        .read_to_end(&mut bytes)
        .map_err(|source| IoError::Read {
            path: path.into(),
            at: Location::Byte(bytes.len() as u64),
            source,
        })?;
    parse_pose_csv(&bytes, path)
}

/// Which column holds what.
#[derive(Default)]
struct Columns {
    name: Option<usize>,
    time: Option<usize>,
    lat: Option<usize>,
    lon: Option<usize>,
    east: Option<usize>,
    north: Option<usize>,
    height: Option<usize>,
    roll: Option<usize>,
    pitch: Option<usize>,
    yaw: Option<usize>,
}

#[derive(Clone, Copy, PartialEq)]
enum Delim {
    Char(char),
    Whitespace,
}

/// Parses pose CSV text; `path` is for messages.
pub fn parse_pose_csv(bytes: &[u8], path: &Path) -> Result<PoseTable, IoError> {
    let perr = |line: u64, msg: String| IoError::Parse {
        path: path.into(),
        at: Location::Line(line),
        msg,
    };
    let text = std::str::from_utf8(bytes).map_err(|e| IoError::Parse {
        path: path.into(),
        at: Location::Byte(e.valid_up_to() as u64),
        msg: "pose file is not UTF-8".into(),
    })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i as u64 + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));

    let Some((header_line, header)) = lines.next() else {
        return Err(IoError::Empty { path: path.into() });
    };
    let delim = if header.contains(',') {
        Delim::Char(',')
    } else if header.contains(';') {
        Delim::Char(';')
    } else if header.contains('\t') {
        Delim::Char('\t')
    } else {
        Delim::Whitespace
    };
    let names = split_fields(header, delim).map_err(|m| perr(header_line, m))?;
    let mut cols = Columns::default();
    let mut ignored_columns = Vec::new();
    for (i, raw) in names.iter().enumerate() {
        let key = raw.trim().to_ascii_lowercase();
        let slot = match key.as_str() {
            "name" | "image" | "image_name" | "file" | "filename" => &mut cols.name,
            "time" | "timestamp" | "t" | "time_s" | "gps_time" => &mut cols.time,
            "lat" | "latitude" => &mut cols.lat,
            "lon" | "lng" | "long" | "longitude" => &mut cols.lon,
            "easting" | "east" | "e" | "x" => &mut cols.east,
            "northing" | "north" | "n" | "y" => &mut cols.north,
            "height" | "h" | "alt" | "altitude" | "z" | "ellipsoidal_height" => &mut cols.height,
            "roll" => &mut cols.roll,
            "pitch" => &mut cols.pitch,
            "yaw" | "heading" => &mut cols.yaw,
            _ => {
                ignored_columns.push(raw.trim().to_string());
                continue;
            }
        };
        if slot.is_some() {
            return Err(perr(
                header_line,
                format!("column {:?} given twice in the header", raw.trim()),
            ));
        }
        *slot = Some(i);
    }
    let Some(name_col) = cols.name else {
        return Err(perr(
            header_line,
            "pose header has no image name column (name, image or file)".into(),
        ));
    };
    let geo = cols.lat.is_some() || cols.lon.is_some();
    let proj = cols.east.is_some() || cols.north.is_some();
    let (kind, xcol, ycol) = match (geo, proj) {
        (true, true) => {
            return Err(perr(
                header_line,
                "pose header has both lat/lon and easting/northing columns; keep one pair".into(),
            ))
        }
        (true, false) => match (cols.lon, cols.lat) {
            (Some(x), Some(y)) => (PositionKind::Geographic, x, y),
            _ => {
                return Err(perr(
                    header_line,
                    "pose header needs both lat and lon".into(),
                ))
            }
        },
        (false, true) => match (cols.east, cols.north) {
            (Some(x), Some(y)) => (PositionKind::Projected, x, y),
            _ => {
                return Err(perr(
                    header_line,
                    "pose header needs both easting and northing".into(),
                ))
            }
        },
        (false, false) => {
            return Err(perr(
                header_line,
                "pose header has no position columns (lat, lon or easting, northing)".into(),
            ))
        }
    };
    let Some(hcol) = cols.height else {
        return Err(perr(
            header_line,
            "pose header has no height column (height, alt or z)".into(),
        ));
    };
    let rpy_cols = match (cols.roll, cols.pitch, cols.yaw) {
        (Some(r), Some(p), Some(y)) => Some([r, p, y]),
        (None, None, None) => None,
        _ => {
            return Err(perr(
                header_line,
                "pose header has some of roll, pitch, yaw but not all three".into(),
            ))
        }
    };

    let mut records = Vec::new();
    let mut seen: HashMap<String, u64> = HashMap::new();
    for (line, l) in lines {
        let fields = split_fields(l, delim).map_err(|m| perr(line, m))?;
        if fields.len() != names.len() {
            return Err(perr(
                line,
                format!(
                    "expected {} fields as in the header, found {}",
                    names.len(),
                    fields.len()
                ),
            ));
        }
        let field = |c: usize| fields.get(c).map(|s| s.trim()).unwrap_or("");
        let number = |c: usize| -> Result<f64, IoError> {
            let s = field(c);
            let col = names.get(c).map(|s| s.trim()).unwrap_or("?");
            let v: f64 = s
                .parse()
                .map_err(|_| perr(line, format!("column {col:?}: {s:?} is not a number")))?;
            if !v.is_finite() {
                return Err(perr(line, format!("column {col:?}: {s:?} is not finite")));
            }
            Ok(v)
        };
        let name = field(name_col).to_string();
        if name.is_empty() {
            return Err(perr(line, "empty image name".into()));
        }
        if let Some(first) = seen.insert(name.clone(), line) {
            return Err(perr(
                line,
                format!("image {name:?} already given at line {first}"),
            ));
        }
        let (x, y, h) = (number(xcol)?, number(ycol)?, number(hcol)?);
        if kind == PositionKind::Geographic {
            if !(-90.0..=90.0).contains(&y) {
                return Err(perr(line, format!("latitude {y} is outside [-90, 90]")));
            }
            if !(-180.0..=360.0).contains(&x) {
                return Err(perr(line, format!("longitude {x} is outside [-180, 360]")));
            }
        }
        if h.abs() > 1e5 {
            return Err(perr(line, format!("height {h} is not plausible")));
        }
        let time_s = match cols.time {
            Some(c) if !field(c).is_empty() => Some(parse_time_s(field(c)).ok_or_else(|| {
                perr(
                    line,
                    format!(
                        "column \"time\": {:?} is neither seconds nor an ISO 8601 time",
                        field(c)
                    ),
                )
            })?),
            _ => None,
        };
        let rpy_deg = match rpy_cols {
            Some([r, p, yw]) => Some([number(r)?, number(p)?, number(yw)?]),
            None => None,
        };
        records.push(PoseRecord {
            name,
            time_s,
            position: [x, y, h],
            rpy_deg,
            line,
        });
    }
    if records.is_empty() {
        return Err(IoError::Empty { path: path.into() });
    }
    Ok(PoseTable {
        path: path.into(),
        kind,
        records,
        ignored_columns,
    })
}

/// Splits one line into fields, honouring double quotes (`""` inside quotes is a quote).
fn split_fields(line: &str, delim: Delim) -> Result<Vec<String>, String> {
    if delim == Delim::Whitespace {
        return Ok(line
            .split_whitespace()
            .map(|s| s.trim_matches('"').to_string())
            .collect());
    }
    let Delim::Char(d) = delim else {
        unreachable!()
    };
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut in_quotes = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        if in_quotes {
            if c == '"' {
                if chars.peek() == Some(&'"') {
                    cur.push('"');
                    chars.next();
                } else {
                    in_quotes = false;
                }
            } else {
                cur.push(c);
            }
        } else if c == '"' && cur.trim().is_empty() {
            cur.clear();
            in_quotes = true;
        } else if c == d {
            out.push(std::mem::take(&mut cur));
        } else {
            cur.push(c);
        }
    }
    if in_quotes {
        return Err("unterminated quoted field".into());
    }
    out.push(cur);
    Ok(out)
}

/// Seconds from a number, an ISO 8601 date-time (`YYYY-MM-DD[T ]hh:mm:ss[.fff][Z|±hh:mm]`,
/// seconds since 1970 UTC; no zone means UTC) or an EXIF date-time (`YYYY:MM:DD hh:mm:ss`).
pub fn parse_time_s(s: &str) -> Option<f64> {
    let s = s.trim();
    if let Ok(v) = s.parse::<f64>() {
        return v.is_finite().then_some(v);
    }
    let b = s.as_bytes();
    if b.len() < 19 {
        return None;
    }
    let num = |r: std::ops::Range<usize>| -> Option<i64> {
        let t = s.get(r)?;
        t.bytes()
            .all(|c| c.is_ascii_digit())
            .then(|| t.parse().ok())?
    };
    let sep_ok = matches!(b[4], b'-' | b':')
        && b[7] == b[4]
        && matches!(b[10], b'T' | b't' | b' ')
        && b[13] == b':'
        && b[16] == b':';
    if !sep_ok {
        return None;
    }
    let (y, mo, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    let (h, mi, sec) = (num(11..13)?, num(14..16)?, num(17..19)?);
    if !(1..=12).contains(&mo) || !(1..=31).contains(&d) || h > 23 || mi > 59 || sec > 60 {
        return None;
    }
    let mut rest = &s[19..];
    let mut frac = 0.0;
    if let Some(r) = rest.strip_prefix('.') {
        let n = r.bytes().take_while(|c| c.is_ascii_digit()).count();
        if n == 0 {
            return None;
        }
        frac = format!("0.{}", &r[..n]).parse().ok()?;
        rest = &r[n..];
    }
    let offset_s = match rest {
        "" | "Z" | "z" => 0,
        _ => {
            let sign = match rest.as_bytes()[0] {
                b'+' => 1,
                b'-' => -1,
                _ => return None,
            };
            let z = rest[1..].replace(':', "");
            if z.len() != 4 || !z.bytes().all(|c| c.is_ascii_digit()) {
                return None;
            }
            let hh: i64 = z[..2].parse().ok()?;
            let mm: i64 = z[2..].parse().ok()?;
            sign * (hh * 3600 + mm * 60)
        }
    };
    let days = days_from_civil(y, mo, d);
    Some((days * 86_400 + h * 3600 + mi * 60 + sec - offset_s) as f64 + frac)
}

/// Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's algorithm).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = if y >= 0 { y } else { y - 399 } / 400;
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

// ---------------------------------------------------------------------------------------
// EXIF

/// What the EXIF tags of one photo say about where it was and how it was taken.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ExifInfo {
    /// `[lon, lat, altitude]` (degrees, WGS 84; metres above sea level), from the GPS tags.
    pub gps: Option<[f64; 3]>,
    /// `DateTimeOriginal` (else `DateTime`) as [`parse_time_s`] reads it (camera local time).
    pub time_s: Option<f64>,
    /// `FocalLength`, millimetres.
    pub focal_length_mm: Option<f64>,
    /// `FocalLengthIn35mmFilm`, millimetres.
    pub focal_length_35mm: Option<f64>,
    /// `FocalPlaneXResolution` in pixels per millimetre (of the image size in
    /// `PixelXDimension`, when present).
    pub focal_plane_px_per_mm: Option<f64>,
    /// `PixelXDimension`: the image width the focal-plane resolution refers to.
    pub pixel_x_dimension: Option<u32>,
    pub make: Option<String>,
    pub model: Option<String>,
}

impl ExifInfo {
    /// Focal length in pixels for an image `width_px` x `height_px`, from (first that works)
    /// `FocalLength` with `sensor_width_mm` (the sensor's long side, given by the user),
    /// `FocalLength` with `FocalPlaneXResolution`, or `FocalLengthIn35mmFilm`
    /// (`f35 / 36 mm * long side`). Returns the focal length and where it came from.
    pub fn focal_length_px(
        &self,
        width_px: u32,
        height_px: u32,
        sensor_width_mm: Option<f64>,
    ) -> Option<(f64, &'static str)> {
        let long_px = f64::from(width_px.max(height_px));
        let ok = |f: f64| (f.is_finite() && f > 0.05 * long_px && f < 50.0 * long_px).then_some(f);
        if let (Some(f), Some(sw)) = (self.focal_length_mm, sensor_width_mm) {
            if let Some(v) = ok(f / sw * long_px) {
                return Some((v, "exif FocalLength and the given sensor width"));
            }
        }
        if let (Some(f), Some(res)) = (self.focal_length_mm, self.focal_plane_px_per_mm) {
            let rescale = self
                .pixel_x_dimension
                .filter(|&w| w > 0)
                .map_or(1.0, |w| f64::from(width_px) / f64::from(w));
            if let Some(v) = ok(f * res * rescale) {
                return Some((v, "exif FocalLength and FocalPlaneXResolution"));
            }
        }
        if let Some(f35) = self.focal_length_35mm {
            if let Some(v) = ok(f35 / 36.0 * long_px) {
                return Some((v, "exif FocalLengthIn35mmFilm"));
            }
        }
        None
    }
}

/// Reads the EXIF tags of a photo (JPEG, TIFF, PNG, HEIF, WebP); `Ok(None)` when it has none.
pub fn read_exif(path: &Path) -> Result<Option<ExifInfo>, IoError> {
    use exif::{In, Tag, Value};
    let file = File::open(path).map_err(|source| IoError::Open {
        path: path.into(),
        source,
    })?;
    let mut r = BufReader::new(file);
    let exif = match exif::Reader::new().read_from_container(&mut r) {
        Ok(e) => e,
        Err(exif::Error::NotFound(_)) | Err(exif::Error::BlankValue(_)) => return Ok(None),
        Err(exif::Error::Io(source)) => {
            return Err(IoError::Read {
                path: path.into(),
                at: Location::Field("EXIF".into()),
                source,
            })
        }
        Err(e) => {
            return Err(IoError::Parse {
                path: path.into(),
                at: Location::Field("EXIF".into()),
                msg: e.to_string(),
            })
        }
    };
    let field = |t: Tag| exif.get_field(t, In::PRIMARY);
    let rational = |t: Tag, i: usize| -> Option<f64> {
        match &field(t)?.value {
            Value::Rational(v) => v.get(i).map(|r| r.to_f64()).filter(|x| x.is_finite()),
            Value::SRational(v) => v.get(i).map(|r| r.to_f64()).filter(|x| x.is_finite()),
            _ => None,
        }
    };
    let ascii = |t: Tag| -> Option<String> {
        match &field(t)?.value {
            Value::Ascii(v) => v
                .first()
                .map(|s| String::from_utf8_lossy(s).trim().to_string())
                .filter(|s| !s.is_empty()),
            _ => None,
        }
    };
    let uint = |t: Tag| field(t).and_then(|f| f.value.get_uint(0));
    let dms = |t: Tag| -> Option<f64> {
        let (d, m, s) = (
            rational(t, 0)?,
            rational(t, 1).unwrap_or(0.0),
            rational(t, 2).unwrap_or(0.0),
        );
        Some(d + m / 60.0 + s / 3600.0)
    };
    let bad = |tag: &str, msg: String| IoError::Parse {
        path: path.into(),
        at: Location::Field(tag.into()),
        msg,
    };

    let gps = match (dms(Tag::GPSLatitude), dms(Tag::GPSLongitude)) {
        (Some(lat), Some(lon)) => {
            let lat = match ascii(Tag::GPSLatitudeRef).as_deref() {
                Some("S") | Some("s") => -lat,
                _ => lat,
            };
            let lon = match ascii(Tag::GPSLongitudeRef).as_deref() {
                Some("W") | Some("w") => -lon,
                _ => lon,
            };
            if !(-90.0..=90.0).contains(&lat) {
                return Err(bad(
                    "GPSLatitude",
                    format!("latitude {lat} is outside [-90, 90]"),
                ));
            }
            if !(-180.0..=180.0).contains(&lon) {
                return Err(bad(
                    "GPSLongitude",
                    format!("longitude {lon} is outside [-180, 180]"),
                ));
            }
            let alt = rational(Tag::GPSAltitude, 0).unwrap_or(0.0);
            let below = uint(Tag::GPSAltitudeRef) == Some(1);
            // Some cameras write 0/0 for "no fix": both zero means no position.
            if lat == 0.0 && lon == 0.0 {
                None
            } else {
                Some([lon, lat, if below { -alt } else { alt }])
            }
        }
        _ => None,
    };
    let time_s = ascii(Tag::DateTimeOriginal)
        .or_else(|| ascii(Tag::DateTime))
        .and_then(|s| parse_time_s(&s));
    let focal_plane_px_per_mm = rational(Tag::FocalPlaneXResolution, 0).and_then(|res| {
        let mm_per_unit = match uint(Tag::FocalPlaneResolutionUnit).unwrap_or(2) {
            2 => 25.4,
            3 => 10.0,
            4 => 1.0,
            5 => 0.001,
            _ => return None,
        };
        Some(res / mm_per_unit).filter(|v| *v > 0.0)
    });
    Ok(Some(ExifInfo {
        gps,
        time_s,
        focal_length_mm: rational(Tag::FocalLength, 0).filter(|f| *f > 0.0),
        focal_length_35mm: uint(Tag::FocalLengthIn35mmFilm)
            .map(f64::from)
            .filter(|f| *f > 0.0),
        focal_plane_px_per_mm,
        pixel_x_dimension: uint(Tag::PixelXDimension),
        make: ascii(Tag::Make),
        model: ascii(Tag::Model),
    }))
}

/// Width and height of a JPEG or PNG from its header (`Ok(None)` for other formats).
pub fn image_size_px(path: &Path) -> Result<Option<(u32, u32)>, IoError> {
    let file = File::open(path).map_err(|source| IoError::Open {
        path: path.into(),
        source,
    })?;
    // Headers sit near the start; EXIF thumbnails can push SOF past 64 KiB, so allow 4 MiB.
    let mut buf = Vec::new();
    file.take(4 << 20)
        .read_to_end(&mut buf)
        .map_err(|source| IoError::Read {
            path: path.into(),
            at: Location::Byte(0),
            source,
        })?;
    if buf.starts_with(b"\x89PNG\r\n\x1a\n") {
        let w = buf
            .get(16..20)
            .map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]));
        let h = buf
            .get(20..24)
            .map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]));
        return Ok(w.zip(h).filter(|(w, h)| *w > 0 && *h > 0));
    }
    if !buf.starts_with(&[0xFF, 0xD8]) {
        return Ok(None);
    }
    let mut i = 2usize;
    while i + 4 <= buf.len() {
        if buf[i] != 0xFF {
            return Err(IoError::Parse {
                path: path.into(),
                at: Location::Byte(i as u64),
                msg: "JPEG: expected a marker".into(),
            });
        }
        let marker = buf[i + 1];
        if marker == 0xFF {
            i += 1; // fill byte
            continue;
        }
        if marker == 0xD8 || (0xD0..=0xD7).contains(&marker) || marker == 0x01 {
            i += 2;
            continue;
        }
        let seg_len = usize::from(u16::from_be_bytes([buf[i + 2], buf[i + 3]]));
        let is_sof = matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            let Some(b) = buf.get(i + 5..i + 9) else {
                break;
            };
            let h = u32::from(u16::from_be_bytes([b[0], b[1]]));
            let w = u32::from(u16::from_be_bytes([b[2], b[3]]));
            return Ok((w > 0 && h > 0).then_some((w, h)));
        }
        if marker == 0xDA || seg_len < 2 {
            break;
        }
        i += 2 + seg_len;
    }
    Err(IoError::Truncated {
        path: path.into(),
        at: Location::Byte(buf.len() as u64),
        what: "JPEG without a frame header (SOF)".into(),
    })
}

// ---------------------------------------------------------------------------------------
// CRS

/// The WGS 84 / UTM zone CRS (EPSG:326zz north, 327zz south) of a longitude and latitude,
/// degrees; standard 6° zones (without the Norway and Svalbard exceptions).
pub fn utm_zone_crs(lon_deg: f64, lat_deg: f64) -> Result<Crs, crate::crs::CrsError> {
    let lon = ((lon_deg + 180.0).rem_euclid(360.0)) - 180.0;
    let zone = (((lon + 180.0) / 6.0).floor() as i64).clamp(0, 59) as u32 + 1;
    let base = if lat_deg >= 0.0 { 32600 } else { 32700 };
    Crs::from_epsg_checked(base + zone)
}

/// Takes positions from `from` (EPSG:4326 for geographic pose files and EXIF) into the
/// working CRS, in place.
pub fn to_working_crs(pts: &mut [[f64; 3]], from: &Crs, to: &Crs) -> Result<(), IoError> {
    let t = Transformer::new(from, to)?;
    t.transform(pts)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<PoseTable, IoError> {
        parse_pose_csv(s.as_bytes(), Path::new("poses.csv"))
    }

    fn line_of(e: &IoError) -> Option<u64> {
        match e {
            IoError::Parse {
                at: Location::Line(l),
                ..
            } => Some(*l),
            _ => None,
        }
    }

    #[test]
    fn geographic_csv() {
        let t = parse(
            "# drive 3\nName,Time,Latitude,Longitude,Height,roll,pitch,yaw,speed\n\
             a.jpg,2014-06-07T10:24:05.5Z,55.5,13.25,37.5,1,2,3,9\n\n\"b, c.jpg\",12.25,-33.9,-70.1,5,0,0,180,9\n",
        )
        .unwrap();
        assert_eq!(t.kind, PositionKind::Geographic);
        assert_eq!(t.ignored_columns, vec!["speed".to_string()]);
        assert_eq!(t.records.len(), 2);
        let a = &t.records[0];
        assert_eq!(a.position, [13.25, 55.5, 37.5]);
        assert_eq!(a.rpy_deg, Some([1.0, 2.0, 3.0]));
        assert_eq!(a.time_s, Some(1_402_136_645.5));
        assert_eq!(a.line, 3);
        let b = &t.records[1];
        assert_eq!(b.name, "b, c.jpg");
        assert_eq!(b.time_s, Some(12.25));
        assert_eq!(b.line, 5);
    }

    #[test]
    fn projected_csv_whitespace_and_lookup() {
        let t = parse("image time easting northing z\nleft/1.jpg 0 387000.5 6174000.25 35\n2.jpg - 387010 6174001 36\n");
        // "-" is not a time.
        assert_eq!(line_of(&t.unwrap_err()), Some(3));
        let t = parse("image;easting;northing;z\nleft/1.jpg;387000.5;6174000.25;35\n2.jpg;387010;6174001;36\n")
            .unwrap();
        assert_eq!(t.kind, PositionKind::Projected);
        assert_eq!(t.records[0].position, [387000.5, 6174000.25, 35.0]);
        assert_eq!(t.records[0].time_s, None);
        let idx = t.index();
        assert_eq!(t.lookup(&idx, "left/1.jpg").unwrap().line, 2);
        assert_eq!(t.lookup(&idx, "1.jpg").unwrap().line, 2);
        assert_eq!(t.lookup(&idx, "right/2.jpg").unwrap().line, 3);
        assert!(t.lookup(&idx, "3.jpg").is_none());
    }

    #[test]
    fn bad_lines_are_named() {
        let cases: &[(&str, u64, &str)] = &[
            (
                "name,lat,lon,h\na,55,13,1\nb,55,x,1\n",
                3,
                "\"lon\": \"x\" is not a number",
            ),
            ("name,lat,lon,h\na,55,13\n", 2, "expected 4 fields"),
            ("name,lat,lon,h\na,95,13,1\n", 2, "latitude 95"),
            (
                "name,lat,lon,h\na,55,13,1\na,55,13,1\n",
                3,
                "already given at line 2",
            ),
            ("name,lat,lon,h\n,55,13,1\n", 2, "empty image name"),
            ("name,lat,lon,h\na,55,13,inf\n", 2, "not finite"),
            ("name,lat,lon\na,55,13\n", 1, "no height column"),
            ("name,lat,h\na,55,13\n", 1, "both lat and lon"),
            (
                "name,lat,lon,e,n,h\n",
                1,
                "both lat/lon and easting/northing",
            ),
            ("lat,lon,h\n1,2,3\n", 1, "no image name column"),
            ("name,lat,lon,h,roll\na,1,2,3,4\n", 1, "roll, pitch, yaw"),
            ("name,lat,lon,h\n\"a,55,13,1\n", 2, "unterminated"),
        ];
        for (text, line, msg) in cases {
            let e = parse(text).unwrap_err();
            assert_eq!(line_of(&e), Some(*line), "{text:?}: {e}");
            let s = e.to_string();
            assert!(s.contains(msg) && s.contains("poses.csv"), "{text:?}: {s}");
        }
        assert!(matches!(
            parse("# only a comment\n"),
            Err(IoError::Empty { .. })
        ));
        assert!(matches!(
            parse("name,lat,lon,h\n"),
            Err(IoError::Empty { .. })
        ));
        let e = parse_pose_csv(b"name,lat,lon,h\n\xff,1,2,3\n", Path::new("p.csv")).unwrap_err();
        assert!(
            matches!(
                e,
                IoError::Parse {
                    at: Location::Byte(15),
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn times() {
        assert_eq!(parse_time_s("1970-01-01T00:00:00Z"), Some(0.0));
        assert_eq!(
            parse_time_s("2000-03-01 00:00:01+01:00"),
            Some(951_868_801.0 - 3600.0)
        );
        assert_eq!(parse_time_s("2014:06:07 10:24:05"), Some(1_402_136_645.0));
        assert_eq!(parse_time_s("2014-13-07T10:24:05"), None);
        assert_eq!(parse_time_s("2014-06-07T10:24:05.Z"), None);
        assert_eq!(parse_time_s("NaN"), None);
    }

    #[test]
    fn utm_zones() {
        assert_eq!(utm_zone_crs(13.19, 55.7).unwrap().epsg, Some(32633));
        assert_eq!(utm_zone_crs(103.8, 1.3).unwrap().epsg, Some(32648));
        assert_eq!(utm_zone_crs(-70.6, -33.4).unwrap().epsg, Some(32719));
        assert_eq!(utm_zone_crs(180.0, 10.0).unwrap().epsg, Some(32601));
    }

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/lund-images")
            .join(name)
    }

    #[test]
    fn exif_gps_of_a_fixture_photo() {
        let p = fixture("01.jpg");
        let info = read_exif(&p).unwrap().expect("01.jpg has EXIF");
        let [lon, lat, alt] = info.gps.unwrap();
        // 55° 41' 53.4" N, 13° 11' 43.4" E, 37 m.
        assert!(
            (lat - (55.0 + 41.0 / 60.0 + 53.4 / 3600.0)).abs() < 1e-9,
            "{lat}"
        );
        assert!(
            (lon - (13.0 + 11.0 / 60.0 + 43.4 / 3600.0)).abs() < 1e-9,
            "{lon}"
        );
        assert_eq!(alt, 37.0);
        assert_eq!(info.focal_length_mm, Some(4.3));
        assert_eq!(info.focal_length_35mm, Some(35.0));
        assert_eq!(image_size_px(&p).unwrap(), Some((1024, 768)));
        let (f, src) = info.focal_length_px(1024, 768, None).unwrap();
        assert!((f - 35.0 / 36.0 * 1024.0).abs() < 1e-9 && src.contains("35mm"));
        let (f, _) = info.focal_length_px(1024, 768, Some(4.54)).unwrap();
        assert!((f - 4.3 / 4.54 * 1024.0).abs() < 1e-9);
        // Not an image: an error naming the file, and no size.
        let e = read_exif(&fixture("PROVENANCE.md")).unwrap_err();
        assert!(e.to_string().contains("PROVENANCE.md"), "{e}");
        assert_eq!(image_size_px(&fixture("PROVENANCE.md")).unwrap(), None);
    }
}
