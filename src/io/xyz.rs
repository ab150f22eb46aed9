//! XYZ / CSV / TXT / PTS text point clouds: a streaming, line-by-line reader.
//!
//! Where it sits: [`crate::io::open`] picks [`XyzReader`] for `.xyz`, `.csv`, `.txt` and `.pts`
//! files; it fills the caller's [`Cloud`] chunk by chunk, reading one line at a time into a
//! reused buffer, so memory stays flat whatever the file size.
//!
//! # Layout
//!
//! * **Delimiter**, detected on the first data line: `;` if present, else `,`, else tab, else
//!   runs of spaces. Commas inside whitespace-separated numbers (`1,5 2,5 3,5`, as exports in
//!   a European locale write them) are decimal commas, not separators; a decimal comma is
//!   accepted with every delimiter but `,`.
//! * **Comments**: lines starting with `#` or `//`; blank lines are skipped.
//! * **Columns**, in this order of precedence: the caller's `columns` spec; a header line (the
//!   first non-comment line, when any of its fields is not a number, or a comment line just
//!   before the data that names x, y and z, as CloudCompare's `//X,Y,Z,R,G,B`); otherwise by
//!   column count: 3 `x y z`, 4 `x y z intensity`, 6 `x y z r g b`, 7 `x y z intensity r g b`
//!   (the PTS layout), 9 `x y z r g b nx ny nz`, other counts `x y z` and extras `col4`....
//! * **Names** (case-insensitive): `x`/`east`/`easting`, `y`/`north`/`northing`,
//!   `z`/`elevation`/`height`/`altitude`; `r`/`red`, `g`/`green`, `b`/`blue` (0–255);
//!   `nx`/`ny`/`nz` (or `normal_x`...); `intensity`/`i` (0–65535); `classification`/`class`;
//!   `track_len`/`track_length`; `point_id`/`id`; `gps_time`/`time`; `_` or `skip` to ignore a
//!   column; anything else becomes an extra field of type F64.
//! * **Colour**: 8-bit values are kept; if any r, g or b value in the first
//!   [`COLOR_SAMPLE_LINES`] data lines exceeds 255 the file is taken as 16-bit (as PDAL's text
//!   writer produces) and every value is shifted right by 8; otherwise later values above 255
//!   are clamped. Values above 65535 are errors.
//! * **PTS**: a first line holding a single integer is the point count of a scan; the scan
//!   must hold exactly that many points (fewer: truncated; more: corrupt; both are errors), and
//!   a file of several scans gives each its own count line. In a `.pts` file intensity in
//!   Leica's -2048..2047 range is mapped to 0..65535 (`(v + 2048) * 16`).
//!
//! Errors name the file, the line and the column: a wrong number of fields, a field that is
//! not a number, a value out of range for its column, a non-finite coordinate, non-UTF-8
//! text, or a line longer than [`MAX_LINE_BYTES`].
//!
//! ```no_run
//! use citydiff::io::{xyz::XyzReader, PointReader};
//! let cols: Vec<String> = ["x", "y", "z", "_", "classification"].map(String::from).to_vec();
//! let mut r = XyzReader::open(std::path::Path::new("points.txt"), Some(&cols))?;
//! let mut chunk = citydiff::cloud::Cloud::default();
//! while r.read_chunk(&mut chunk, 1 << 16)? > 0 { /* ... */ }
//! # Ok::<(), citydiff::io::IoError>(())
//! ```

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use super::{shorten, CloudInfo, Format, IoError, Location, PointReader};
use crate::cloud::{Cloud, ScalarType, Schema};

/// Data lines sampled at open for the colour rule (at most 4 MiB of text).
pub const COLOR_SAMPLE_LINES: usize = 4096;
const COLOR_SAMPLE_BYTES: usize = 4 << 20;

/// Longest line accepted, in bytes (a binary file without newlines fails here, not in memory).
pub const MAX_LINE_BYTES: usize = 1 << 20;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Delim {
    Semicolon,
    Comma,
    Tab,
    Space,
}

impl Delim {
    fn detect(line: &str) -> Delim {
        if line.contains(';') {
            Delim::Semicolon
        } else if line.contains(',') && !Self::decimal_commas(line) {
            Delim::Comma
        } else if line.contains('\t') {
            Delim::Tab
        } else {
            Delim::Space
        }
    }

    /// Whether the commas of `line` are decimal commas inside whitespace-separated numbers
    /// ("1,5 2,5 3,5", as exports in a European locale write them), not field separators.
    fn decimal_commas(line: &str) -> bool {
        let mut n = 0;
        let mut comma = false;
        for t in line.split_ascii_whitespace() {
            n += 1;
            comma |= t.contains(',');
            // ("1," and ",5" would parse, as 1. and .5: the commas of "1, 2" and "a ,5".)
            let inner = !t.starts_with(',') && !t.ends_with(',');
            if !(inner && parse_num(t, Delim::Space).is_some()) {
                return false;
            }
        }
        n >= 2 && comma
    }

    fn describe(self) -> &'static str {
        match self {
            Delim::Semicolon => "semicolon-separated",
            Delim::Comma => "comma-separated",
            Delim::Tab => "tab-separated",
            Delim::Space => "space-separated",
        }
    }

    /// Calls `f` on each trimmed field; stops early when `f` returns an error.
    fn for_each<'a, E>(
        self,
        line: &'a str,
        mut f: impl FnMut(&'a str) -> Result<(), E>,
    ) -> Result<(), E> {
        match self {
            Delim::Space => line.split_ascii_whitespace().try_for_each(f),
            Delim::Semicolon => line.split(';').try_for_each(|t| f(t.trim())),
            Delim::Comma => line.split(',').try_for_each(|t| f(t.trim())),
            Delim::Tab => line.split('\t').try_for_each(|t| f(t.trim())),
        }
    }

    fn split(self, line: &str) -> Vec<&str> {
        let mut v = Vec::new();
        let _ = self.for_each(line, |t| {
            v.push(t);
            Ok::<(), ()>(())
        });
        v
    }
}

/// What one input column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Col {
    X,
    Y,
    Z,
    R,
    G,
    B,
    Nx,
    Ny,
    Nz,
    Intensity,
    Classification,
    TrackLen,
    PointId,
    GpsTime,
    Extra(usize),
    Skip,
}

fn clean_name(s: &str) -> String {
    s.trim()
        .trim_start_matches("//")
        .trim_start_matches('#')
        .trim()
        .trim_matches(['"', '\''])
        .trim()
        .to_string()
}

/// The column a name denotes (`None`: an extra field).
fn known_column(name: &str) -> Option<Col> {
    Some(match name.to_ascii_lowercase().as_str() {
        "x" | "east" | "easting" => Col::X,
        "y" | "north" | "northing" => Col::Y,
        "z" | "elevation" | "height" | "altitude" | "alt" => Col::Z,
        "r" | "red" => Col::R,
        "g" | "green" => Col::G,
        "b" | "blue" => Col::B,
        "nx" | "normal_x" | "normalx" | "n_x" => Col::Nx,
        "ny" | "normal_y" | "normaly" | "n_y" => Col::Ny,
        "nz" | "normal_z" | "normalz" | "n_z" => Col::Nz,
        "intensity" | "i" => Col::Intensity,
        "classification" | "class" => Col::Classification,
        "track_len" | "track_length" | "tracklen" => Col::TrackLen,
        "point_id" | "id" | "pointid" | "point3d_id" => Col::PointId,
        "gps_time" | "gpstime" | "time" => Col::GpsTime,
        "_" | "skip" | "-" => Col::Skip,
        _ => return None,
    })
}

/// The default column names for a file without header or spec.
fn default_columns(n: usize) -> Vec<String> {
    let base: &[&str] = match n {
        3 => &["x", "y", "z"],
        4 => &["x", "y", "z", "intensity"],
        6 => &["x", "y", "z", "r", "g", "b"],
        7 => &["x", "y", "z", "intensity", "r", "g", "b"],
        9 => &["x", "y", "z", "r", "g", "b", "nx", "ny", "nz"],
        _ => &["x", "y", "z"],
    };
    let mut v: Vec<String> = base.iter().map(|s| s.to_string()).collect();
    for k in v.len()..n {
        v.push(format!("col{}", k + 1));
    }
    v
}

/// Streaming XYZ/CSV reader. See the module docs for the accepted layouts.
pub struct XyzReader {
    info: CloudInfo,
    reader: BufReader<File>,
    line: Vec<u8>,
    line_no: u64,
    delim: Delim,
    cols: Vec<Col>,
    names: Vec<String>,
    /// The first data line, read by `open` to detect the layout, not yet handed out.
    pending: std::collections::VecDeque<(u64, String)>,
    /// Colours are 16-bit (see the module docs), decided on the first sampled lines.
    color16: bool,
    next_id: u64,
    pts_intensity: bool,
    done: bool,
    /// The scan whose count line was read last (PTS): its points are checked against it.
    scan: Option<Scan>,
}

/// A count line and the points read after it so far.
#[derive(Debug, Clone, Copy)]
struct Scan {
    line: u64,
    declared: u64,
    read: u64,
}

/// A line holding one unsigned integer alone: a PTS count line.
fn is_count_line(t: &str) -> bool {
    !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit())
}

/// One line from the reader: `None` at the end of the file.
fn next_line<'a>(
    reader: &mut BufReader<File>,
    buf: &'a mut Vec<u8>,
    line_no: &mut u64,
    path: &Path,
) -> Result<Option<&'a str>, IoError> {
    buf.clear();
    let n = reader
        .by_ref()
        .take(MAX_LINE_BYTES as u64 + 1)
        .read_until(b'\n', buf)
        .map_err(|source| IoError::Read {
            path: path.into(),
            at: Location::Line(*line_no + 1),
            source,
        })?;
    if n == 0 {
        return Ok(None);
    }
    *line_no += 1;
    if buf.len() > MAX_LINE_BYTES && buf.last() != Some(&b'\n') {
        return Err(IoError::Parse {
            path: path.into(),
            at: Location::Line(*line_no),
            msg: format!("line longer than {MAX_LINE_BYTES} bytes (not a text point cloud?)"),
        });
    }
    while matches!(buf.last(), Some(b'\n' | b'\r')) {
        buf.pop();
    }
    // Old Mac line ends (CR alone) would make the whole file one line of many columns.
    if buf.contains(&b'\r') {
        return Err(IoError::Parse {
            path: path.into(),
            at: Location::Line(*line_no),
            msg: "a carriage return inside the line: are its line ends CR alone (old Mac)? \
                  Convert them to LF or CRLF"
                .into(),
        });
    }
    match std::str::from_utf8(buf) {
        // A byte-order mark (Windows editors write one) is not part of the first field.
        Ok(s) if *line_no == 1 => Ok(Some(s.strip_prefix('\u{feff}').unwrap_or(s))),
        Ok(s) => Ok(Some(s)),
        Err(e) => Err(IoError::Parse {
            path: path.into(),
            at: Location::Line(*line_no),
            msg: format!(
                "not valid UTF-8 text (byte {} of the line)",
                e.valid_up_to() + 1
            ),
        }),
    }
}

fn is_comment(t: &str) -> bool {
    t.starts_with('#') || t.starts_with("//")
}

impl XyzReader {
    /// Opens a text point cloud; `columns` names the columns of a file without header (or
    /// overrides its header). Fails with [`IoError::Empty`] when the file has no data line.
    pub fn open(path: &Path, columns: Option<&[String]>) -> Result<Self, IoError> {
        let file = File::open(path).map_err(|source| IoError::Open {
            path: path.into(),
            source,
        })?;
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let mut line = Vec::new();
        let mut line_no = 0u64;
        let is_pts = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("pts"));
        let perr = |line: u64, msg: String| IoError::Parse {
            path: path.into(),
            at: Location::Line(line),
            msg,
        };

        // Find the header (if any) and the first data line.
        let mut comment_header: Option<(u64, String)> = None;
        let mut header: Option<(u64, String)> = None;
        let mut first: Option<(u64, String)> = None;
        let mut seen_content = false;
        let mut scan = None;
        while let Some(l) = next_line(&mut reader, &mut line, &mut line_no, path)? {
            let t = l.trim();
            if t.is_empty() {
                continue;
            }
            if is_comment(t) {
                if !seen_content {
                    comment_header = Some((line_no, t.to_string()));
                }
                continue;
            }
            let d = Delim::detect(t);
            let fields = d.split(t);
            let numeric = fields.iter().all(|f| parse_num(f, d).is_some());
            if !seen_content && is_count_line(t) {
                // PTS point count line.
                scan = Some(Scan {
                    line: line_no,
                    declared: count_of(t).map_err(|m| perr(line_no, m))?,
                    read: 0,
                });
                seen_content = true;
                continue;
            }
            if !numeric && header.is_none() && first.is_none() {
                header = Some((line_no, t.to_string()));
                seen_content = true;
                continue;
            }
            first = Some((line_no, t.to_string()));
            break;
        }
        let Some((first_no, first_line)) = first else {
            // A header naming an x column and nothing after it: no points. Another line of
            // text and nothing after it: not point text at all (a README beside the tiles).
            let names_x = |t: &str| {
                Delim::detect(t)
                    .split(t)
                    .iter()
                    .any(|f| clean_name(f).eq_ignore_ascii_case("x"))
            };
            if let Some((no, text)) = header.filter(|(_, t)| !names_x(t)) {
                let shown: String = text.chars().take(60).collect();
                return Err(perr(
                    no,
                    format!(
                        "no point line: {shown:?} is not a row of numbers and no row of numbers \
                         follows it (not XYZ text, or numbers with decimal commas?)"
                    ),
                ));
            }
            return Err(IoError::Empty { path: path.into() });
        };
        let delim = Delim::detect(&first_line);
        let n_fields = delim.split(&first_line).len();

        let split_names = |text: &str| -> Vec<String> {
            let mut v: Vec<String> = delim.split(text).iter().map(|s| clean_name(s)).collect();
            if v.len() != n_fields {
                // Headers are sometimes delimited differently from the data.
                v = Delim::detect(text)
                    .split(text)
                    .iter()
                    .map(|s| clean_name(s))
                    .collect();
            }
            v.retain(|s| !s.is_empty());
            v
        };
        let (names, source): (Vec<String>, String) = if let Some(spec) = columns {
            (
                spec.iter().map(|s| clean_name(s)).collect(),
                "given columns".into(),
            )
        } else if let Some((no, h)) = &header {
            let v = split_names(h);
            if v.len() != n_fields {
                return Err(perr(
                    *no,
                    format!(
                        "header names {} columns but line {first_no} has {n_fields} fields",
                        v.len()
                    ),
                ));
            }
            (v, "header line".into())
        } else if let Some((_, h)) = comment_header.as_ref().filter(|(_, h)| {
            let v = split_names(&h[if h.starts_with("//") { 2 } else { 1 }..]);
            v.len() == n_fields
                && ["x", "y", "z"]
                    .iter()
                    .all(|k| v.iter().any(|n| known_column(n) == known_column(k)))
        }) {
            let body = &h[if h.starts_with("//") { 2 } else { 1 }..];
            (split_names(body), "comment header".into())
        } else {
            if n_fields < 3 {
                return Err(perr(
                    first_no,
                    format!("{n_fields} field(s) on the first data line; x, y and z need 3"),
                ));
            }
            (
                default_columns(n_fields),
                format!("default for {n_fields} columns"),
            )
        };
        if names.len() != n_fields {
            return Err(perr(
                first_no,
                format!(
                    "{} column names given but the first data line has {n_fields} fields",
                    names.len()
                ),
            ));
        }

        // Columns and schema.
        let mut schema = Schema::default();
        let mut cols = Vec::with_capacity(names.len());
        for name in &names {
            let col = match known_column(name) {
                Some(c) => c,
                None => {
                    if schema.extra.iter().any(|(n, _)| n == name) {
                        return Err(perr(first_no, format!("column {name:?} appears twice")));
                    }
                    schema.extra.push((name.clone(), ScalarType::F64));
                    Col::Extra(schema.extra.len() - 1)
                }
            };
            if col != Col::Skip && !matches!(col, Col::Extra(_)) && cols.contains(&col) {
                return Err(perr(first_no, format!("column {name:?} appears twice")));
            }
            cols.push(col);
        }
        let has = |c: Col| cols.contains(&c);
        for (c, n) in [(Col::X, "x"), (Col::Y, "y"), (Col::Z, "z")] {
            if !has(c) {
                return Err(perr(first_no, format!("no {n} column among {names:?}")));
            }
        }
        let rgb = [Col::R, Col::G, Col::B].map(has);
        if rgb.iter().any(|b| *b) && !rgb.iter().all(|b| *b) {
            return Err(perr(
                first_no,
                "colour needs all of r, g and b columns".into(),
            ));
        }
        let nrm = [Col::Nx, Col::Ny, Col::Nz].map(has);
        if nrm.iter().any(|b| *b) && !nrm.iter().all(|b| *b) {
            return Err(perr(
                first_no,
                "normals need all of nx, ny and nz columns".into(),
            ));
        }
        schema.color = rgb[0];
        schema.normal = nrm[0];
        schema.intensity = has(Col::Intensity);
        schema.classification = has(Col::Classification);
        schema.track_len = has(Col::TrackLen);
        schema.gps_time = has(Col::GpsTime);

        let info = CloudInfo {
            path: path.into(),
            format: Format::Xyz,
            encoding: format!(
                "text, {}, columns {} ({source})",
                delim.describe(),
                names.join(" ")
            ),
            point_count: None,
            bounds: None,
            crs: None,
            schema,
            files: vec![PathBuf::from(path)],
        };
        let mut pending = std::collections::VecDeque::from([(first_no, first_line)]);
        let mut done = false;
        let mut color16 = false;
        if info.schema.color {
            // Sample the first lines (bounded) for the colour rule; they are handed out first.
            let rgb_at: Vec<usize> = (0..cols.len())
                .filter(|k| matches!(cols[*k], Col::R | Col::G | Col::B))
                .collect();
            let over = |l: &str| {
                let f = delim.split(l);
                rgb_at.iter().any(|k| {
                    f.get(*k)
                        .and_then(|t| parse_num(t, delim))
                        .is_some_and(|v| v > 255.0)
                })
            };
            let mut bytes = 0usize;
            loop {
                if pending.back().is_some_and(|(_, l)| over(l)) {
                    color16 = true;
                    break;
                }
                if pending.len() >= COLOR_SAMPLE_LINES || bytes >= COLOR_SAMPLE_BYTES {
                    break;
                }
                match next_line(&mut reader, &mut line, &mut line_no, path)? {
                    None => {
                        done = true;
                        break;
                    }
                    Some(l) => {
                        let t = l.trim();
                        if !t.is_empty() && !is_comment(t) {
                            bytes += t.len();
                            pending.push_back((line_no, t.to_string()));
                        }
                    }
                }
            }
        }
        Ok(XyzReader {
            info,
            reader,
            line,
            line_no,
            delim,
            cols,
            names,
            pending,
            color16,
            next_id: 0,
            pts_intensity: is_pts,
            done,
            scan,
        })
    }

    /// One data line (or, after a count line, the next scan's count line) onto `buf`.
    fn take_line(&mut self, buf: &mut Cloud, text: &str, line_no: u64) -> Result<(), IoError> {
        let err = |msg: String| IoError::Parse {
            path: self.info.path.clone(),
            at: Location::Line(line_no),
            msg,
        };
        if let Some(scan) = self.scan.as_mut() {
            if is_count_line(text) {
                // A file of several scans (Leica PTS): each opens with its count line.
                if scan.read != scan.declared {
                    return Err(err(format!(
                        "a count line after {} of the {} points that the count line of line {} declares",
                        scan.read, scan.declared, scan.line
                    )));
                }
                *scan = Scan {
                    line: line_no,
                    declared: count_of(text).map_err(err)?,
                    read: 0,
                };
                return Ok(());
            }
            if scan.read == scan.declared {
                return Err(err(format!(
                    "more points than the {} that the count line of line {} declares",
                    scan.declared, scan.line
                )));
            }
            scan.read += 1;
        }
        self.push_line(buf, text, line_no)?;
        self.next_id += 1;
        Ok(())
    }

    /// At the end of the file: the last scan holds the points its count line declares.
    fn check_end(&self) -> Result<(), IoError> {
        match self.scan {
            Some(scan) if scan.read != scan.declared => Err(IoError::Parse {
                path: self.info.path.clone(),
                at: Location::Line(self.line_no),
                msg: format!(
                    "the file ends after {} of the {} points that the count line of line {} \
                     declares (truncated?)",
                    scan.read, scan.declared, scan.line
                ),
            }),
            _ => Ok(()),
        }
    }

    /// Parses one data line onto `buf`.
    fn push_line(&self, buf: &mut Cloud, text: &str, line_no: u64) -> Result<(), IoError> {
        let path = &self.info.path;
        let err = |msg: String| IoError::Parse {
            path: path.clone(),
            at: Location::Line(line_no),
            msg,
        };
        let mut xyz = [0.0f64; 3];
        let mut rgb = [0u8; 3];
        let mut nrm = [0f32; 3];
        let mut id = None;
        let n_cols = self.cols.len();
        let mut k = 0usize;
        self.delim
            .for_each(text, |tok| {
                let Some(col) = self.cols.get(k).copied() else {
                    k += 1;
                    return Ok(());
                };
                let at = k;
                k += 1;
                if col == Col::Skip {
                    return Ok(());
                }
                let v = parse_num(tok, self.delim).ok_or_else(|| {
                    err(format!(
                        "column {} ({:?}): cannot parse {:?} as a number",
                        at + 1,
                        self.names[at],
                        shorten(tok)
                    ))
                })?;
                let range = |lo: f64, hi: f64, what: &str| {
                    if !v.is_finite() {
                        Err(err(format!(
                            "column {} ({:?}): {what} {v} is not a finite number",
                            at + 1,
                            self.names[at]
                        )))
                    } else if v >= lo && v <= hi {
                        Ok(v)
                    } else {
                        Err(err(format!(
                            "column {} ({:?}): {what} {v} out of range {lo}..{hi}",
                            at + 1,
                            self.names[at]
                        )))
                    }
                };
                match col {
                    Col::X | Col::Y | Col::Z => {
                        if !v.is_finite() {
                            return Err(err(format!(
                                "column {} ({:?}): non-finite coordinate {v}",
                                at + 1,
                                self.names[at]
                            )));
                        }
                        xyz[match col {
                            Col::X => 0,
                            Col::Y => 1,
                            _ => 2,
                        }] = v;
                    }
                    Col::R | Col::G | Col::B => {
                        let v = range(0.0, 65535.0, "colour")?.round();
                        let c = if self.color16 {
                            (v as u16 >> 8) as u8
                        } else {
                            v.min(255.0) as u8
                        };
                        rgb[match col {
                            Col::R => 0,
                            Col::G => 1,
                            _ => 2,
                        }] = c;
                    }
                    Col::Nx | Col::Ny | Col::Nz => {
                        nrm[match col {
                            Col::Nx => 0,
                            Col::Ny => 1,
                            _ => 2,
                        }] = range(f64::MIN, f64::MAX, "normal")? as f32;
                    }
                    Col::Intensity => {
                        let val = if self.pts_intensity {
                            ((range(-2048.0, 2047.0, "PTS intensity")? + 2048.0) * 16.0).round()
                                as u16
                        } else {
                            range(0.0, 65535.0, "intensity")?.round() as u16
                        };
                        if let Some(c) = buf.intensity.as_mut() {
                            c.push(val);
                        }
                    }
                    Col::Classification => {
                        let c = range(0.0, 255.0, "classification")?.round() as u8;
                        if let Some(col) = buf.classification.as_mut() {
                            col.push(c);
                        }
                    }
                    Col::TrackLen => {
                        let t = range(0.0, f64::from(u32::MAX), "track length")?.round() as u32;
                        if let Some(col) = buf.track_len.as_mut() {
                            col.push(t);
                        }
                    }
                    Col::PointId => {
                        let p = range(0.0, 9_007_199_254_740_992.0, "point id")?;
                        if p.fract() != 0.0 {
                            return Err(err(format!(
                                "column {} ({:?}): point id {v} is not an integer",
                                at + 1,
                                self.names[at]
                            )));
                        }
                        id = Some(p as u64);
                    }
                    Col::GpsTime => {
                        let g = range(f64::MIN, f64::MAX, "GPS time")?;
                        if let Some(col) = buf.gps_time.as_mut() {
                            col.push(g);
                        }
                    }
                    Col::Extra(e) => buf.extra[e].values.push(v),
                    Col::Skip => {}
                }
                Ok(())
            })
            .inspect_err(|_| Self::rollback(buf))?;
        if k != n_cols {
            Self::rollback(buf);
            return Err(err(format!("expected {n_cols} fields, found {k}")));
        }
        buf.xyz.push(xyz);
        buf.point_id.push(id.unwrap_or(self.next_id));
        if let Some(c) = buf.color.as_mut() {
            c.push(rgb);
        }
        if let Some(c) = buf.normal.as_mut() {
            c.push(nrm);
        }
        Ok(())
    }

    /// Drops the partial values of a failed line, so that `buf` stays consistent.
    fn rollback(buf: &mut Cloud) {
        let n = buf.xyz.len();
        fn cut<T>(c: &mut Option<Vec<T>>, n: usize) {
            if let Some(v) = c {
                v.truncate(n);
            }
        }
        cut(&mut buf.intensity, n);
        cut(&mut buf.classification, n);
        cut(&mut buf.track_len, n);
        cut(&mut buf.gps_time, n);
        for f in &mut buf.extra {
            f.values.truncate(n);
        }
    }
}

/// The point count of a count line (digits only).
fn count_of(t: &str) -> Result<u64, String> {
    t.parse::<u64>()
        .map_err(|_| format!("count line {} is not a point count", shorten(t)))
}

/// Parses a number; unless `,` is the delimiter, a decimal comma is accepted too.
fn parse_num(tok: &str, delim: Delim) -> Option<f64> {
    match tok.parse::<f64>() {
        Ok(v) => Some(v),
        Err(_) if delim != Delim::Comma && tok.contains(',') => tok.replace(',', ".").parse().ok(),
        Err(_) => None,
    }
}

impl PointReader for XyzReader {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        buf.reset_to(&self.info.schema);
        if max_points == 0 {
            return Ok(0);
        }
        while buf.len() < max_points {
            let Some((no, text)) = self.pending.pop_front() else {
                break;
            };
            self.take_line(buf, &text, no)?;
        }
        while buf.len() < max_points && !self.done {
            let mut line = std::mem::take(&mut self.line);
            let got = next_line(
                &mut self.reader,
                &mut line,
                &mut self.line_no,
                &self.info.path,
            );
            let result = match got {
                Ok(None) => {
                    self.done = true;
                    Ok(())
                }
                Ok(Some(l)) => {
                    let t = l.trim();
                    if t.is_empty() || is_comment(t) {
                        Ok(())
                    } else {
                        self.take_line(buf, t, self.line_no)
                    }
                }
                Err(e) => Err(e),
            };
            self.line = line;
            result?;
        }
        if self.done && self.pending.is_empty() {
            self.check_end()?;
        }
        Ok(buf.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delimiters_are_detected() {
        assert_eq!(Delim::detect("1;2;3"), Delim::Semicolon);
        assert_eq!(Delim::detect("1, 2, 3"), Delim::Comma);
        assert_eq!(Delim::detect("1\t2\t3"), Delim::Tab);
        assert_eq!(Delim::detect("1  2 3"), Delim::Space);
        assert_eq!(Delim::Space.split(" 1  2\t3 "), vec!["1", "2", "3"]);
        assert_eq!(Delim::Comma.split("1, 2 ,3"), vec!["1", "2", "3"]);
        assert_eq!(parse_num("1,5", Delim::Semicolon), Some(1.5));
        assert_eq!(parse_num("1,5", Delim::Comma), None);
        // Decimal commas inside whitespace-separated numbers.
        assert_eq!(Delim::detect("1,5 2,5 -3,25"), Delim::Space);
        assert_eq!(Delim::detect("1,5\t2,5\t3"), Delim::Tab);
        assert_eq!(parse_num("-3,25", Delim::Space), Some(-3.25));
        // Commas that separate fields, with or without spaces after them.
        assert_eq!(Delim::detect("1, 2, 3"), Delim::Comma);
        assert_eq!(Delim::detect("1,2,3 label"), Delim::Comma);
        assert_eq!(Delim::detect("1,2,3"), Delim::Comma);
    }

    #[test]
    fn names_map_to_columns() {
        assert_eq!(known_column("X"), Some(Col::X));
        assert_eq!(known_column("Red"), Some(Col::R));
        assert_eq!(known_column("normal_z"), Some(Col::Nz));
        assert_eq!(known_column("track_len"), Some(Col::TrackLen));
        assert_eq!(known_column("m3c2_distance"), None);
        assert_eq!(clean_name("//X"), "X");
        assert_eq!(clean_name(" \"Intensity\" "), "Intensity");
        assert_eq!(default_columns(5), vec!["x", "y", "z", "col4", "col5"]);
    }
}
