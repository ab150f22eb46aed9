//! Readers and writers for every input and output format: the first stage of the data flow.
//!
//! Every reader implements [`PointReader`]: it describes the file up front ([`CloudInfo`]:
//! format, point count, bounds, CRS, columns) and then fills a caller-owned [`Cloud`] chunk by
//! chunk, so that memory stays flat whatever the file size (las-rs `fill_points` style).
//! [`open`] picks the reader from the path (a file, a COLMAP model folder, a folder or glob of
//! tiles read as one cloud) and wraps it so that no non-finite coordinate gets past it.
//!
//! | format | read | write | module |
//! |---|---|---|---|
//! | COLMAP sparse model, binary and text | yes | yes | [`colmap`] |
//! | PLY ascii / binary LE / binary BE | yes | binary LE | [`ply`] |
//! | LAS 1.0–1.4, LAZ | yes | yes (extra bytes) | [`las`] |
//! | PCD ascii / binary / binary_compressed | yes | no | [`pcd`] |
//! | XYZ / CSV / TXT / PTS text | yes | no | [`xyz`] |
//!
//! Writers write to a temporary file beside the target and rename it into place, so an output
//! is either complete or absent ([`write_atomic`]).
//!
//! ```no_run
//! use citydiff::{cloud::Cloud, io};
//! let mut reader = io::open(std::path::Path::new("model/sparse/0"), &io::ReadOptions::default())?;
//! let mut chunk = Cloud::default();
//! let mut n = 0;
//! while reader.read_chunk(&mut chunk, io::DEFAULT_CHUNK_POINTS)? > 0 {
//!     n += chunk.len();
//! }
//! println!("{n} points in {:?}", reader.info().format);
//! # Ok::<(), io::IoError>(())
//! ```

pub mod colmap;
pub mod las;
pub mod pcd;
pub mod ply;
pub mod temp;
pub mod trajectory;
pub mod xyz;

use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::cloud::{Aabb, Cloud, Schema};
use crate::crs::Crs;

/// Points per chunk when a caller has no better idea (about 5 MB of positions).
pub const DEFAULT_CHUNK_POINTS: usize = 1 << 18;

/// Where in a file an error was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// Byte offset from the start of the file.
    Byte(u64),
    /// 1-based line number of a text file.
    Line(u64),
    /// A named header field or property.
    Field(String),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Byte(b) => write!(f, "byte {b}"),
            Location::Line(l) => write!(f, "line {l}"),
            Location::Field(s) => write!(f, "field {s:?}"),
        }
    }
}

/// Errors of reading and writing files. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IoError {
    #[error("cannot open {path}: {source}")]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("read error at {at} of {path}: {source}")]
    Read {
        path: PathBuf,
        at: Location,
        source: std::io::Error,
    },
    #[error("truncated file: {what} at {at} of {path}")]
    Truncated {
        path: PathBuf,
        at: Location,
        what: String,
    },
    #[error("not a {format} file (bad magic at byte 0): {path}")]
    BadMagic { path: PathBuf, format: &'static str },
    #[error("{msg} at {at} of {path}")]
    Parse {
        path: PathBuf,
        at: Location,
        msg: String,
    },
    #[error("non-finite coordinate ({value}) at point {index} of {path}")]
    NonFinite {
        path: PathBuf,
        index: u64,
        value: String,
    },
    #[error("unsupported {what}: {path}")]
    Unsupported { path: PathBuf, what: String },
    #[error("empty file, no points: {path}")]
    Empty { path: PathBuf },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "unknown point cloud format (expected a COLMAP model folder, .ply, .las, .laz, .pcd, .xyz, .pts, .txt or .csv): {path}"
    )]
    UnknownFormat { path: PathBuf },
    #[error("no files match {pattern}")]
    NoMatch { pattern: String },
    #[error("las: {msg}: {path}")]
    Las { path: PathBuf, msg: String },
    #[error("{source}")]
    Crs {
        #[from]
        source: crate::crs::CrsError,
    },
    #[error("input has no CRS, so it cannot be reprojected to {to} (give its CRS with --crs EPSG:NNNN): {path}")]
    NoCrs { path: PathBuf, to: String },
    #[error("files of one cloud differ: {msg} ({path})")]
    Mismatch { path: PathBuf, msg: String },
}

/// The formats citydiff reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    ColmapBinary,
    ColmapText,
    Ply,
    Las,
    Laz,
    Pcd,
    Xyz,
    /// Several files read as one cloud.
    Multi,
}

impl Format {
    /// Whether this is a COLMAP model folder (binary or text).
    pub fn is_colmap(self) -> bool {
        matches!(self, Format::ColmapBinary | Format::ColmapText)
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            Format::ColmapBinary => "COLMAP binary model",
            Format::ColmapText => "COLMAP text model",
            Format::Ply => "PLY",
            Format::Las => "LAS",
            Format::Laz => "LAZ",
            Format::Pcd => "PCD",
            Format::Xyz => "XYZ text",
            Format::Multi => "multiple files",
        };
        f.write_str(s)
    }
}

/// What a reader knows about its input before reading points.
#[derive(Debug, Clone, Serialize)]
pub struct CloudInfo {
    pub path: PathBuf,
    pub format: Format,
    /// Free-form detail of the encoding ("binary_little_endian 1.0", "LAS 1.4 point format 6").
    pub encoding: String,
    /// Number of points the header announces (`None` for formats without a count).
    pub point_count: Option<u64>,
    /// Bounds from the header, where the format has them.
    pub bounds: Option<Aabb>,
    pub crs: Option<Crs>,
    /// The columns every chunk will have.
    pub schema: Schema,
    /// The files behind this cloud (one, or several for a folder or glob).
    pub files: Vec<PathBuf>,
}

impl CloudInfo {
    /// A warning where `opts` named a CRS (`--crs`, `input.crs`) that this input does not use
    /// because it carries another of its own; `None` where it is used or none was named.
    pub fn crs_not_used(&self, opts: &ReadOptions) -> Option<String> {
        let (given, own) = (opts.crs.as_ref()?, self.crs.as_ref()?);
        (!own.same_as(given)).then(|| {
            format!(
                "--crs (input.crs) {given} was not used: {} carries its own CRS, {own}",
                self.path.display()
            )
        })
    }
}

/// Options that change how inputs are read.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// Column names for XYZ/CSV text without a header, e.g. `["x","y","z","red","green","blue"]`.
    pub xyz_columns: Option<Vec<String>>,
    /// CRS to assume when the file has none (a CRS in the file wins unless `force_crs`).
    pub crs: Option<Crs>,
    /// Override the CRS found in the file.
    pub force_crs: bool,
    /// Reproject points into this CRS while reading (refused when the input's CRS is unknown).
    pub target_crs: Option<Crs>,
}

/// A streaming point reader.
pub trait PointReader: Send {
    /// The header-level description of the input.
    fn info(&self) -> &CloudInfo;

    /// Clears `buf`, sets its columns to [`CloudInfo::schema`] and reads up to `max_points`
    /// points into it. Returns the number read; 0 means the end of the input.
    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError>;

    /// Whether point ids come from the file (a COLMAP `POINT3D_ID`, a PLY `point_id`
    /// property) rather than being the 0-based index of the point. [`MultiReader`] continues
    /// index ids across files and keeps ids from the file as they are.
    fn ids_from_file(&self) -> bool {
        false
    }
}

/// Opens any supported input: a file, a COLMAP model folder, a folder of tiles or a glob.
///
/// The returned reader checks every coordinate and fails with [`IoError::NonFinite`] on a NaN
/// or infinity, naming the point's index.
pub fn open(path: &Path, opts: &ReadOptions) -> Result<Box<dyn PointReader>, IoError> {
    let s = path.to_string_lossy();
    let inner: Box<dyn PointReader> = if !path.exists() && s.contains(['*', '?', '[']) {
        let files = glob_files(&s)?;
        open_many(files, path.to_path_buf(), opts)?
    } else if path.is_dir() {
        if colmap::has_model_files(path) {
            Box::new(colmap::ColmapPointReader::open(path)?)
        } else {
            let files = dir_files(path)?;
            open_many(files, path.to_path_buf(), opts)?
        }
    } else {
        open_file(path, opts)?
    };
    let mut info = inner.info().clone();
    if info.crs.is_none() && info.format.is_colmap() {
        info.crs = read_crs_sidecar(path)?;
    }
    apply_crs_options(&mut info, opts);
    let reproject = match (&opts.target_crs, &info.crs) {
        (None, _) => None,
        (Some(to), Some(from)) if from.same_as(to) => None,
        (Some(to), Some(from)) => {
            // Fail now, not at the first chunk, when no transform exists.
            crate::crs::Transformer::new(from, to)?;
            let r = Some((from.clone(), to.clone()));
            info.crs = Some(to.clone());
            r
        }
        (Some(to), None) => {
            return Err(IoError::NoCrs {
                path: path.into(),
                to: to.to_string(),
            })
        }
    };
    Ok(Box::new(FiniteCheck {
        inner,
        info,
        next_index: 0,
        reproject,
    }))
}

/// Reads a whole input into one cloud.
pub fn read_all(path: &Path, opts: &ReadOptions) -> Result<(CloudInfo, Cloud), IoError> {
    let mut r = open(path, opts)?;
    let info = r.info().clone();
    // The header's count is a hint, capped so that a lying header cannot reserve memory.
    let hint = info.point_count.unwrap_or(0).min(1 << 24) as usize;
    let mut all = Cloud::with_schema(&info.schema, hint);
    let mut chunk = Cloud::default();
    while r.read_chunk(&mut chunk, DEFAULT_CHUNK_POINTS)? > 0 {
        all.append(&chunk);
    }
    Ok((r.info().clone(), all))
}

/// Detects the format of one file from its extension, and its magic where the extension is
/// ambiguous.
pub fn detect_format(path: &Path) -> Result<Format, IoError> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    Ok(match ext.as_str() {
        "ply" => Format::Ply,
        "las" => Format::Las,
        "laz" => Format::Laz,
        "pcd" => Format::Pcd,
        "xyz" | "csv" | "txt" | "pts" => Format::Xyz,
        _ => return Err(IoError::UnknownFormat { path: path.into() }),
    })
}

fn open_file(path: &Path, opts: &ReadOptions) -> Result<Box<dyn PointReader>, IoError> {
    let format = detect_format(path)?;
    let meta = std::fs::metadata(path).map_err(|source| IoError::Open {
        path: path.into(),
        source,
    })?;
    if meta.len() == 0 {
        return Err(IoError::Empty { path: path.into() });
    }
    Ok(match format {
        Format::Ply => Box::new(ply::PlyReader::open(path)?),
        Format::Las | Format::Laz => Box::new(las::LasReader::open(path)?),
        Format::Pcd => Box::new(pcd::PcdReader::open(path)?),
        Format::Xyz => Box::new(xyz::XyzReader::open(path, opts.xyz_columns.as_deref())?),
        _ => return Err(IoError::UnknownFormat { path: path.into() }),
    })
}

fn glob_files(pattern: &str) -> Result<Vec<PathBuf>, IoError> {
    // As a shell does, `*` does not match a leading dot: `._tile.las` (macOS metadata) and
    // editors' hidden files are not tiles.
    let options = glob::MatchOptions {
        require_literal_leading_dot: true,
        ..glob::MatchOptions::new()
    };
    let paths = glob::glob_with(pattern, options).map_err(|e| IoError::Parse {
        path: pattern.into(),
        at: Location::Byte(e.pos as u64),
        msg: format!("bad glob pattern: {}", e.msg),
    })?;
    let mut files: Vec<PathBuf> = paths
        .filter_map(Result::ok)
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(IoError::NoMatch {
            pattern: pattern.into(),
        });
    }
    Ok(files)
}

/// The point cloud files of `dir`, by extension, sorted; hidden files (a leading dot, such as
/// macOS's `._tile.las`) are skipped.
fn dir_files(dir: &Path) -> Result<Vec<PathBuf>, IoError> {
    let rd = std::fs::read_dir(dir).map_err(|source| IoError::Open {
        path: dir.into(),
        source,
    })?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| e.path())
        .filter(|p| p.is_file() && detect_format(p).is_ok())
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(IoError::NoMatch {
            pattern: format!("{}/*.{{ply,las,laz,pcd,xyz,pts,csv,txt}}", dir.display()),
        });
    }
    Ok(files)
}

fn open_many(
    files: Vec<PathBuf>,
    path: PathBuf,
    opts: &ReadOptions,
) -> Result<Box<dyn PointReader>, IoError> {
    if files.len() == 1 {
        return open_file(&files[0], opts);
    }
    Ok(Box::new(MultiReader::open(files, path, opts)?))
}

/// Name of the sidecar file that gives a COLMAP model folder its CRS (one line, e.g.
/// `EPSG:32648` or a WKT). COLMAP itself has no notion of a CRS.
pub const CRS_SIDECAR: &str = "crs.txt";

/// Reads `dir/crs.txt` when present.
pub fn read_crs_sidecar(dir: &Path) -> Result<Option<Crs>, IoError> {
    let p = dir.join(CRS_SIDECAR);
    if !p.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&p).map_err(|source| IoError::Open {
        path: p.clone(),
        source,
    })?;
    let text = String::from_utf8(bytes).map_err(|e| IoError::Parse {
        path: p.clone(),
        at: Location::Byte(e.utf8_error().valid_up_to() as u64),
        msg: "not UTF-8".into(),
    })?;
    let crs = Crs::parse(text.trim()).map_err(|e| IoError::Parse {
        path: p.clone(),
        at: Location::Line(1),
        msg: e.to_string(),
    })?;
    Ok(Some(crs))
}

fn apply_crs_options(info: &mut CloudInfo, opts: &ReadOptions) {
    if let Some(crs) = &opts.crs {
        if opts.force_crs || info.crs.is_none() {
            info.crs = Some(crs.clone());
        }
    }
}

/// Several files read one after the other as one cloud. All files must have the same
/// columns and the same CRS; point ids without a COLMAP id continue across files.
pub struct MultiReader {
    info: CloudInfo,
    files: Vec<PathBuf>,
    opts: ReadOptions,
    current: Option<Box<dyn PointReader>>,
    next_file: usize,
    id_base: u64,
    id_in_file: u64,
    offset_ids: bool,
}

impl MultiReader {
    pub fn open(files: Vec<PathBuf>, path: PathBuf, opts: &ReadOptions) -> Result<Self, IoError> {
        let mut schema: Option<Schema> = None;
        let mut crs: Option<Crs> = None;
        let mut count = Some(0u64);
        let mut bounds: Option<Aabb> = None;
        let mut formats = Vec::new();
        for f in &files {
            let r = open_file(f, opts)?;
            let i = r.info();
            match &schema {
                None => schema = Some(i.schema.clone()),
                Some(s) if *s != i.schema => {
                    return Err(IoError::Mismatch {
                        path: f.clone(),
                        msg: format!(
                            "attributes {:?} differ from the first file's {:?}",
                            i.schema.attribute_names(),
                            s.attribute_names()
                        ),
                    })
                }
                _ => {}
            }
            match (&crs, &i.crs) {
                (None, Some(c)) if f == &files[0] => crs = Some(c.clone()),
                (Some(a), Some(b)) if !a.same_as(b) => {
                    return Err(IoError::Mismatch {
                        path: f.clone(),
                        msg: format!("CRS {} differs from the first file's {}", b, a),
                    })
                }
                _ => {}
            }
            count = count.zip(i.point_count).map(|(a, b)| a + b);
            bounds = match (bounds, i.bounds) {
                (Some(a), Some(b)) => Some(a.union(&b)),
                (None, b) if f == &files[0] => b,
                _ => None,
            };
            formats.push(i.format);
        }
        formats.dedup();
        let info = CloudInfo {
            path,
            format: Format::Multi,
            encoding: format!(
                "{} files ({})",
                files.len(),
                formats
                    .iter()
                    .map(|f| f.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            point_count: count,
            bounds,
            crs,
            schema: schema.unwrap_or_default(),
            files: files.clone(),
        };
        Ok(MultiReader {
            info,
            files,
            opts: opts.clone(),
            current: None,
            next_file: 0,
            id_base: 0,
            id_in_file: 0,
            offset_ids: true,
        })
    }
}

impl PointReader for MultiReader {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        loop {
            if self.current.is_none() {
                if self.next_file == self.files.len() {
                    buf.reset_to(&self.info.schema);
                    return Ok(0);
                }
                let file = &self.files[self.next_file];
                let reader = open_file(file, &self.opts)?;
                // A file that stores its own point ids keeps them.
                self.offset_ids = !reader.ids_from_file();
                self.current = Some(reader);
                self.next_file += 1;
                self.id_base += self.id_in_file;
                self.id_in_file = 0;
            }
            let r = self.current.as_mut().unwrap();
            let n = r.read_chunk(buf, max_points)?;
            if n == 0 {
                self.current = None;
                continue;
            }
            // Readers number points 0.. within their file; continue the count across files.
            if self.offset_ids {
                for id in &mut buf.point_id {
                    *id += self.id_base;
                }
            }
            self.id_in_file += n as u64;
            return Ok(n);
        }
    }
}

/// Wraps a reader, refuses non-finite coordinates, carries the info with the CRS options
/// applied, and reprojects chunks when a target CRS was asked for.
struct FiniteCheck {
    inner: Box<dyn PointReader>,
    info: CloudInfo,
    next_index: u64,
    /// (from, to). The transformer is built per chunk: PROJ handles are not `Send`, and
    /// building one costs far less than transforming a chunk.
    reproject: Option<(Crs, Crs)>,
}

impl PointReader for FiniteCheck {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn ids_from_file(&self) -> bool {
        self.inner.ids_from_file()
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        let n = self.inner.read_chunk(buf, max_points)?;
        if let Some(i) = buf.first_non_finite() {
            return Err(IoError::NonFinite {
                path: self.info.path.clone(),
                index: self.next_index + i as u64,
                value: format!("{:?}", buf.xyz[i]),
            });
        }
        if let Some((from, to)) = &self.reproject {
            crate::crs::Transformer::new(from, to)?
                .transform(&mut buf.xyz)
                .map_err(|e| IoError::Parse {
                    path: self.info.path.clone(),
                    at: Location::Field(format!("point {}", self.next_index)),
                    msg: e.to_string(),
                })?;
        }
        self.next_index += n as u64;
        Ok(n)
    }
}

thread_local! {
    static PANIC_EXPECTED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f`, turning a panic inside it into `Err` without the panic hook printing anything.
///
/// For third-party decoders that panic on corrupt input (the `laz` crate does); their panic is
/// an input error, reported as such by the caller. Panics elsewhere still reach the hook.
pub(crate) fn catch_quiet<R>(f: impl FnOnce() -> R) -> std::thread::Result<R> {
    PANIC_EXPECTED.with(|p| p.set(true));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    PANIC_EXPECTED.with(|p| p.set(false));
    r
}

/// Whether the current thread is inside `catch_quiet` (for the CLI's panic hook).
pub fn panic_is_expected() -> bool {
    PANIC_EXPECTED.with(|p| p.get())
}

/// Writes `path` atomically: `write` fills a temporary file beside it, which is flushed,
/// synced and renamed over `path` only if `write` succeeds.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<(), IoError>
where
    F: FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
{
    let werr = |source| IoError::Write {
        path: path.into(),
        source,
    };
    let tmp = temp::temp_path(path);
    let result = (|| {
        let f = File::create(&tmp)?;
        let mut w = BufWriter::with_capacity(1 << 20, f);
        write(&mut w)?;
        w.flush()?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(werr)
}

/// `s` cut to 40 bytes (at a character boundary) with `...`, for a message quoting input.
pub(crate) fn shorten(s: &str) -> String {
    if s.len() <= 40 {
        return s.to_string();
    }
    let mut end = 37;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &s[..end])
}

/// A value from the input as a message shows it: plain below 1e15 (`-7`, `2.5`), in
/// exponent form above (`1e300`, where `{}` would print 301 digits).
pub(crate) fn show_value(v: f64) -> String {
    if v.is_finite() && v.abs() >= 1e15 {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}
