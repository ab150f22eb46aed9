//! The tile store: both epochs cut into overlapping geo tiles, in memory-mapped columnar files.
//!
//! Data flow: `citydiff ingest` streams the two inputs through [`crate::io::open`] into the
//! store ([`ingest::ingest`]); registration, comparison and stitching then open it
//! ([`Store::open`]) and work one tile at a time on zero-copy views ([`Store::tile`]), so a
//! city never has to fit in memory. `citydiff inspect STORE` summarises it
//! ([`inspect_store`], [`density_png`]).
//!
//! # Layout on disk
//!
//! ```text
//! STORE/manifest.json          format version, CRS, grid, per epoch: sources, counts, tiles
//! STORE/before/tile_IX_IY.cdt  one columnar file per tile (see [`format`])
//! STORE/before/cameras/tile_IX_IY.cdc  per tile, the cameras and poses of the images that
//!                              may see it (COLMAP inputs only; see [`cameras`])
//! STORE/after/...
//! ```
//!
//! The manifest is written last; ingest builds everything in `STORE.tmp-<host>-<pid>` beside
//! the store and renames it into place on success, so a store is complete or absent. Every tile
//! file of both epochs exists for every tile of the store (an epoch without points there has
//! an empty file), and [`Store::tiles`] lists them in Morton order ([`crate::tiling`]).
//!
//! # Points in a tile
//!
//! A tile holds its core points first (in input order), then the buffer points copied from
//! its neighbours (in input order), each tagged with its [`Membership`]. Positions are `f32`
//! offsets from the tile's [`TileView::origin`]: the min corner of its core in x and y, and
//! the floor of its lowest point in z. A buffered tile spans at most
//! [`crate::tiling::MAX_BUFFERED_EXTENT`] = 4096 units, so an offset is below 4096 and its
//! rounding error below 2⁻²⁴·4096 m = 0.24 mm; for the default 150 m tiles with 30 m buffers it
//! is below 2⁻²⁴·210 m = 0.013 mm, at any UTM or Lambert-93 magnitude (the `f64` origin
//! carries the magnitude exactly). z offsets keep the same bound while a tile's z extent is
//! under 4096 units (ingest warns otherwise).
//!
//! # Verification
//!
//! [`Store::open`] checks the manifest (format version, grid, CRS, the tiles it lists). The
//! files are checked when they are read, so that a damaged or truncated one fails only the
//! tiles that read it and the rest of a run goes on: [`Store::tile`] checks the tile's
//! header, its size and every column's checksum against the header and the manifest before it hands out a view (the header at
//! every map; the columns, and their membership codes, until a map of that open store passes
//! them, and again after any failed check);
//! [`Store::cameras_seeing`] checks a tile's camera file against its recorded size and
//! checksum before it decodes it. Opening a store reads only the manifest, so its memory does
//! not grow with the number of points or images.
//! Every error says what is wrong, names the file and says how to fix it.
//!
//! ```no_run
//! use citydiff::store::{Epoch, Store};
//! let store = Store::open(std::path::Path::new("city.store"))?;
//! for &id in store.tiles() {
//!     let before = store.tile(Epoch::Before, id)?;
//!     let core = &before.positions_local()[before.core_range()];
//!     let seen_by = store.cameras_seeing(Epoch::After, id)?;
//!     println!("tile {id}: {} core points, {} after-images see it", core.len(), seen_by.images.len());
//! }
//! # Ok::<(), citydiff::store::StoreError>(())
//! ```
#![deny(unsafe_code)]

pub mod cameras;
pub mod format;
pub mod ingest;
pub mod inspect;
mod mmap;
pub mod sensors;

use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use xxhash_rust::xxh3::xxh3_64;

pub use cameras::{ImagePose, TileCameras};
pub use format::Columns;
pub use ingest::{ingest, IngestOptions, IngestProgress, IngestReport};
pub use inspect::{
    density_png, inspect_store, is_density_png, DensityMap, StoreSummary, DENSITY_PNG_SOFTWARE,
};

use crate::cloud::{Aabb, Cloud, Schema, TRACK_SAMPLE};
use crate::crs::Crs;
use crate::io::IoError;
use crate::tiling::{morton_order, Grid, Membership, TileId, TilingError};
use format::{Column, Header, FORMAT_VERSION, HEADER_LEN};

/// Name of the manifest file.
pub const MANIFEST: &str = "manifest.json";
/// Extension of tile files.
pub const TILE_EXT: &str = "cdt";

/// The two epochs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Epoch {
    Before,
    After,
}

impl Epoch {
    pub const ALL: [Epoch; 2] = [Epoch::Before, Epoch::After];

    /// 0 for before, 1 for after (the tile header's code, and the index of per-epoch arrays).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The folder of the epoch in a store.
    pub fn dir_name(self) -> &'static str {
        match self {
            Epoch::Before => "before",
            Epoch::After => "after",
        }
    }
}

impl fmt::Display for Epoch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.dir_name())
    }
}

/// Errors of ingesting, opening and reading a store. Corruption errors name the file and say
/// how to rebuild the store.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    #[error("reading the {epoch} epoch: {source}")]
    Input {
        epoch: Epoch,
        #[source]
        source: IoError,
    },
    #[error("{0}")]
    Tiling(#[from] TilingError),
    #[error("{msg}")]
    Crs { msg: String },
    #[error("store {path} already exists: pass --force to replace it (or choose another --store)")]
    Exists { path: PathBuf },
    #[error(
        "{path} exists and is not a citydiff store (no {MANIFEST}): refusing to replace it, even with --force; \
         choose another --store or delete it yourself"
    )]
    NotAStore { path: PathBuf },
    #[error("input {input} lies inside the store {store}, which ingest would replace: choose another --store")]
    InputInStore { input: PathBuf, store: PathBuf },
    #[error("memory budget of {budget_bytes} bytes is below the minimum of {min_bytes} bytes: raise --memory-budget (e.g. 256MiB)")]
    Budget { budget_bytes: u64, min_bytes: u64 },
    #[error("cannot {what} {path}: {source}")]
    Io {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("no store at {path}{hint}")]
    NotFound { path: PathBuf, hint: String },
    #[error("{path} has no {MANIFEST} ({why}): {fix}")]
    MissingManifest {
        path: PathBuf,
        why: String,
        fix: String,
    },
    #[error("corrupt store manifest {path}: {msg}: {fix}")]
    Manifest {
        path: PathBuf,
        msg: String,
        fix: String,
    },
    #[error(
        "store {path} has format version {found}, this citydiff reads version {expected}: {fix}"
    )]
    FormatVersion {
        path: PathBuf,
        found: u64,
        expected: u32,
        fix: String,
    },
    #[error("corrupt tile file {path}: {msg}: {fix}")]
    CorruptTile {
        path: PathBuf,
        msg: String,
        fix: String,
    },
    #[error("corrupt camera file {path}: {msg}: {fix}")]
    CorruptCameras {
        path: PathBuf,
        msg: String,
        fix: String,
    },
    #[error("no tile {tile} in the {epoch} epoch of the store {store}")]
    NoSuchTile {
        store: PathBuf,
        epoch: Epoch,
        tile: TileId,
    },
    #[error("cannot write density map {path}: {msg}")]
    Png { path: PathBuf, msg: String },
}

impl StoreError {
    pub(crate) fn io(what: &'static str, path: &Path, source: std::io::Error) -> Self {
        StoreError::Io {
            what,
            path: path.to_path_buf(),
            source,
        }
    }
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// How to rebuild a store, for error messages. The inputs are named as ingest was given them;
/// relative ones that do not resolve from the current folder are said to be relative to the
/// folder ingest ran in.
fn fix_text(dir: &Path, manifest: Option<&Manifest>) -> String {
    let sources: Vec<Option<&Path>> = Epoch::ALL
        .iter()
        .map(|e| {
            manifest
                .and_then(|m| m.epochs.get(e.index()))
                .map(|s| s.source.as_path())
        })
        .collect();
    let src = |k: usize| sources[k].map_or_else(|| "SRC".into(), |p| p.display().to_string());
    let elsewhere = sources
        .iter()
        .flatten()
        .any(|p| p.is_relative() && !p.exists());
    format!(
        "re-run `citydiff ingest --before {} --after {} --store {} --force` to rebuild it{}",
        src(0),
        src(1),
        dir.display(),
        if elsewhere {
            " (the inputs' paths as ingest was given them: relative to the folder it ran in)"
        } else {
            ""
        }
    )
}

/// An epoch's cameras as ingest and inspect show them: `C cameras, I images`, or for a
/// trajectory's `I views from the trajectory PATH`, with its rays to the returns where they
/// were matched ([`sensors`]).
fn views_text(
    cameras: usize,
    images: usize,
    trajectory: Option<&Path>,
    rays: Option<&sensors::SensorRays>,
) -> String {
    let rays = rays.map_or(String::new(), |r| {
        format!(
            ", rays to {} returns matched {}{}",
            r.matched,
            r.matched_by.describe(),
            if r.unmatched > 0 {
                format!(" ({} without a sensor)", r.unmatched)
            } else {
                String::new()
            }
        )
    });
    match trajectory {
        Some(t) => format!("{images} views from the trajectory {}{rays}", t.display()),
        None => format!("{cameras} cameras, {images} images"),
    }
}

/// The store's manifest (`manifest.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`format::FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// `citydiff <version>`.
    pub created_by: String,
    /// The CRS of every position, as [`Crs::parse`] reads it (`EPSG:2154`, a WKT or a
    /// `+proj=` string); `None` when the inputs have none.
    pub crs: Option<String>,
    /// The CRS as people read it ([`Crs`]'s `Display`).
    pub crs_name: Option<String>,
    /// The WKT the inputs gave, where `crs` is an EPSG code read from one: the outputs'
    /// headers (`changes.las`) carry it and its name, as the inputs did, not the built-in
    /// table's. Absent in stores written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crs_wkt: Option<String>,
    pub grid: Grid,
    /// Range of the camera index, metres.
    pub camera_range_m: f64,
    /// How far past each tile's box the after epoch's camera index looks, metres (for the
    /// registration's warp of the cameras; 0 in stores written before it was recorded).
    #[serde(default)]
    pub after_camera_pad_m: f64,
    /// Before, then after.
    pub epochs: Vec<EpochManifest>,
    /// What ingest warned about (also in its report).
    pub warnings: Vec<String>,
    /// Metres per CRS unit of the horizontal and the vertical axes, by which ingest scaled
    /// the positions ([`UnitScale`]); absent in stores of citydiff before it converted them,
    /// which kept CRS units (those are opened only where their CRS is metric).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metres_per_unit: Option<[f64; 2]>,
}

/// How the store's positions relate to the CRS's coordinates. Every distance, radius and
/// threshold of the configuration is in metres, so ingest converts positions to metres
/// (x and y times the CRS's horizontal unit, z times its vertical unit: a State Plane CRS in
/// feet, or NAVD88 heights in US survey feet over a metric grid) and every stage works in
/// metres; the outputs convert back to the CRS's units ([`UnitScale::to_crs`]). For a metric
/// CRS, or none, both are the identity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitScale {
    /// Metres per CRS unit along x, y and z.
    pub metres_per_unit: [f64; 3],
}

impl UnitScale {
    /// Positions already in metres.
    pub const METRES: UnitScale = UnitScale {
        metres_per_unit: [1.0; 3],
    };

    /// The scale of positions in `crs` (metres where there is none).
    pub fn of_crs(crs: Option<&Crs>) -> UnitScale {
        crs.map_or(Self::METRES, |c| {
            Self::from_units(c.horizontal_unit_m, c.vertical_unit_m)
        })
    }

    /// Metres per horizontal and per vertical unit.
    pub fn from_units(horizontal_m: f64, vertical_m: f64) -> UnitScale {
        UnitScale {
            metres_per_unit: [horizontal_m, horizontal_m, vertical_m],
        }
    }

    /// Whether positions are in metres already (nothing to convert).
    pub fn is_metres(&self) -> bool {
        self.metres_per_unit == [1.0; 3]
    }

    /// A position in CRS units, in metres.
    pub fn to_metres(&self, p: [f64; 3]) -> [f64; 3] {
        let m = self.metres_per_unit;
        [p[0] * m[0], p[1] * m[1], p[2] * m[2]]
    }

    /// A position in metres (the store's), in CRS units.
    pub fn to_crs(&self, p: [f64; 3]) -> [f64; 3] {
        let m = self.metres_per_unit;
        [p[0] / m[0], p[1] / m[1], p[2] / m[2]]
    }

    /// Every position of `xyz`, in CRS units, converted to metres in place.
    pub fn all_to_metres(&self, xyz: &mut [[f64; 3]]) {
        if !self.is_metres() {
            xyz.iter_mut().for_each(|p| *p = self.to_metres(*p));
        }
    }

    /// Every position of `xyz`, in metres, converted to CRS units in place.
    pub fn all_to_crs(&self, xyz: &mut [[f64; 3]]) {
        if !self.is_metres() {
            xyz.iter_mut().for_each(|p| *p = self.to_crs(*p));
        }
    }

    /// A box in metres, in CRS units (the scale is positive: corners stay corners).
    pub fn box_to_crs(&self, b: &Aabb) -> Aabb {
        Aabb {
            min: self.to_crs(b.min),
            max: self.to_crs(b.max),
        }
    }
}

/// One epoch of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpochManifest {
    pub epoch: Epoch,
    /// The input as given.
    pub source: PathBuf,
    /// The files behind it.
    pub files: Vec<PathBuf>,
    /// Format of the input ([`crate::io::Format`]'s `Display`).
    pub format: String,
    /// CRS of the input where it differed from the store's (it was reprojected).
    pub reprojected_from: Option<String>,
    /// Points read from the input.
    pub input_count: u64,
    /// Of them, the points the input flags as withheld (LAS), which the store leaves out.
    /// Not written when 0, so that the manifest of a store without any (every store of an
    /// earlier citydiff) keeps its bytes, and its digest the stage keys of its runs.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub withheld_points: u64,
    /// Optional columns present in the tiles.
    pub columns: Columns,
    /// Input attributes the store does not carry (normals, GPS time, extra fields).
    pub dropped_attributes: Vec<String>,
    /// The epoch's cameras, for COLMAP inputs.
    pub cameras: Option<CamerasEntry>,
    /// Every tile of the store, in Morton order.
    pub tiles: Vec<TileEntry>,
}

/// One tile of one epoch in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TileEntry {
    pub id: TileId,
    /// Points this tile owns.
    pub core_count: u64,
    /// Points copied from neighbours.
    pub buffer_count: u64,
    /// The core rectangle in x, y (metres); z spans this epoch's points in the tile.
    pub core_bounds: Aabb,
    /// The buffered rectangle in x, y; z as `core_bounds`.
    pub buffered_bounds: Aabb,
    /// The extent of this epoch's points in the tile (core and buffer), `None` when empty.
    pub point_bounds: Option<Aabb>,
    /// File name inside the epoch's folder.
    pub file: String,
    pub byte_size: u64,
    /// The header checksum, `xxh3:` and 16 hex digits (see [`mod@format`]).
    pub checksum: String,
    /// The camera file of the tile (inside the epoch's [`CamerasEntry::dir`]), for epochs
    /// with cameras.
    pub cameras: Option<FileEntry>,
}

/// The cameras of one epoch: one file per tile ([`TileEntry::cameras`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CamerasEntry {
    /// Folder inside the store, e.g. `before/cameras`.
    pub dir: String,
    /// Cameras and registered images of the input (of a trajectory: one camera, six
    /// virtual views a kept position).
    pub cameras: usize,
    pub images: usize,
    /// The trajectory file the views come from, for an input without cameras. Not written
    /// when `None`, so an earlier store keeps its manifest's bytes and digest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<PathBuf>,
    /// How the trajectory's positions were matched to the returns, which then carry them
    /// as their tracks ([`sensors`]); `None` (not written) where they were not (an earlier
    /// store, or a comparison that reads no tracks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_rays: Option<sensors::SensorRays>,
}

/// A file with its size and checksum (XXH3-64 of the whole file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    pub name: String,
    pub byte_size: u64,
    pub checksum: String,
}

/// An open store. See the module docs.
#[derive(Debug)]
pub struct Store {
    dir: PathBuf,
    manifest: Manifest,
    crs: Option<Crs>,
    /// How positions (metres) relate to the CRS's units.
    units: UnitScale,
    /// Union of both epochs' tiles, Morton order.
    tiles: Vec<TileId>,
    /// Per epoch: tile -> index into the epoch's `tiles`.
    entries: [BTreeMap<TileId, usize>; 2],
    /// XXH3-64 of the manifest as JSON, computed once: what the per-tile results of a run
    /// record of their store.
    manifest_digest: u64,
    /// Per epoch, per manifest entry: whether [`Store::tile`] has checked that tile's columns
    /// (digests and membership codes) since the store was opened. Later opens check the
    /// header, its checksum and its agreement with the manifest again, not the columns: the
    /// comparison opens each tile up to eighteen times (itself and as a neighbour of eight,
    /// in both epochs), and hashing every column each time read the colours and tracks the
    /// neighbours' positions do not need.
    verified: [Vec<std::sync::atomic::AtomicBool>; 2],
}

impl Store {
    /// Opens the store in `dir` and verifies its manifest: format version, grid, CRS, that
    /// every tile and camera file exists with its recorded size. Contents are verified when
    /// a tile is mapped ([`Store::tile`]: its header every time, its columns until they
    /// pass) and when its cameras are read ([`Store::cameras_seeing`], every time).
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
        if !dir.is_dir() {
            return Err(StoreError::NotFound {
                path: dir.to_path_buf(),
                hint: match ingest::stale_temp_dirs(dir).first() {
                    Some(t) => format!(
                        " (but {} is left from an interrupted ingest: delete it and re-run `citydiff ingest`)",
                        t.display()
                    ),
                    None => format!(
                        " (create one with `citydiff ingest --before SRC --after SRC --store {}`)",
                        dir.display()
                    ),
                },
            });
        }
        let path = dir.join(MANIFEST);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let name = dir
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let why = if name.contains(".tmp-") {
                    "an ingest building this folder was interrupted".to_string()
                } else {
                    "not a citydiff store, or an ingest that did not finish".to_string()
                };
                return Err(StoreError::MissingManifest {
                    path: dir.to_path_buf(),
                    why,
                    fix: format!(
                        "delete it and re-run `citydiff ingest --before SRC --after SRC --store {} --force`",
                        dir.display()
                    ),
                });
            }
            Err(e) => return Err(StoreError::io("read", &path, e)),
        };
        let corrupt = |msg: String| StoreError::Manifest {
            path: path.clone(),
            msg,
            fix: fix_text(dir, None),
        };
        // The version first, so that a future layout says so instead of failing to parse.
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| corrupt(format!("not valid JSON ({e})")))?;
        let version = value.get("format_version").and_then(|v| v.as_u64());
        match version {
            Some(v) if v == u64::from(FORMAT_VERSION) => {}
            Some(found) => {
                return Err(StoreError::FormatVersion {
                    path: path.clone(),
                    found,
                    expected: FORMAT_VERSION,
                    fix: fix_text(dir, None),
                })
            }
            None => return Err(corrupt("no format_version".into())),
        }
        let manifest: Manifest =
            serde_json::from_value(value).map_err(|e| corrupt(e.to_string()))?;
        let corrupt = |msg: String| StoreError::Manifest {
            path: path.clone(),
            msg,
            fix: fix_text(dir, Some(&manifest)),
        };
        manifest
            .grid
            .check()
            .map_err(|e| corrupt(format!("grid: {e}")))?;
        let crs = match &manifest.crs {
            None => None,
            Some(s) => {
                let c = Crs::parse(s).map_err(|e| corrupt(format!("crs: {e}")))?;
                Some(match &manifest.crs_wkt {
                    Some(w) => c.with_source_wkt(w),
                    None => c,
                })
            }
        };
        let units = match manifest.metres_per_unit {
            Some([h, v]) if [h, v].iter().all(|u| u.is_finite() && *u > 0.0) => {
                UnitScale::from_units(h, v)
            }
            Some(u) => return Err(corrupt(format!("metres_per_unit {u:?} is not positive"))),
            None => UnitScale::METRES,
        };
        // Before positions were converted to metres, ingest kept them in CRS units (and
        // scaled the grid instead), so that thresholds in metres were applied to feet. The
        // record says what ingest used (the CRS's text may not carry a vertical unit that a
        // file's GeoTIFF keys gave); without it only a metric store opens.
        let stale = manifest.grid.unit_m != 1.0
            || (manifest.metres_per_unit.is_none() && !UnitScale::of_crs(crs.as_ref()).is_metres());
        if stale {
            return Err(StoreError::Manifest {
                path: path.clone(),
                msg: "its positions are in the CRS's units, not metres (a store of an older \
                      citydiff, which compared feet against thresholds in metres)"
                    .into(),
                fix: fix_text(dir, Some(&manifest)),
            });
        }
        if manifest.epochs.len() != 2
            || manifest.epochs[0].epoch != Epoch::Before
            || manifest.epochs[1].epoch != Epoch::After
        {
            return Err(corrupt(
                "expected the epochs before and after, in that order".into(),
            ));
        }
        let mut entries: [BTreeMap<TileId, usize>; 2] = [BTreeMap::new(), BTreeMap::new()];
        for e in &manifest.epochs {
            for (i, t) in e.tiles.iter().enumerate() {
                if t.file != tile_file_name(t.id) {
                    return Err(corrupt(format!(
                        "tile {} of the {} epoch names file {:?}, expected {:?}",
                        t.id,
                        e.epoch,
                        t.file,
                        tile_file_name(t.id)
                    )));
                }
                if entries[e.epoch.index()].insert(t.id, i).is_some() {
                    return Err(corrupt(format!(
                        "tile {} listed twice in the {} epoch",
                        t.id, e.epoch
                    )));
                }
                // The files' sizes and checksums are checked when a tile is read
                // ([`Store::tile`], [`Store::cameras_seeing`]): a damaged or truncated file
                // fails the tiles that read it, and the rest of a run goes on.
                if t.cameras.is_some() != e.cameras.is_some() {
                    return Err(corrupt(format!(
                        "tile {} of the {} epoch {} a camera file, the epoch {}",
                        t.id,
                        e.epoch,
                        if t.cameras.is_some() { "has" } else { "lacks" },
                        if e.cameras.is_some() {
                            "has cameras"
                        } else {
                            "has none"
                        }
                    )));
                }
            }
        }
        if entries[0].keys().ne(entries[1].keys()) {
            return Err(corrupt("the epochs list different tiles".into()));
        }
        let mut tiles: Vec<TileId> = entries[0].keys().copied().collect();
        morton_order(&mut tiles);
        let manifest_digest =
            xxhash_rust::xxh3::xxh3_64(&serde_json::to_vec(&manifest).unwrap_or_default());
        let verified = [0, 1].map(|e| {
            (0..manifest.epochs[e].tiles.len())
                .map(|_| std::sync::atomic::AtomicBool::new(false))
                .collect()
        });
        Ok(Store {
            dir: dir.to_path_buf(),
            manifest,
            crs,
            units,
            tiles,
            entries,
            manifest_digest,
            verified,
        })
    }

    fn fix(&self) -> String {
        fix_text(&self.dir, Some(&self.manifest))
    }

    /// The store's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// XXH3-64 of the manifest (its inputs, tiling and per-tile checksums) as JSON.
    pub fn manifest_digest(&self) -> u64 {
        self.manifest_digest
    }

    pub fn grid(&self) -> &Grid {
        &self.manifest.grid
    }

    /// The CRS of every position, `None` when the inputs had none.
    pub fn crs(&self) -> Option<&Crs> {
        self.crs.as_ref()
    }

    /// How the store's positions, in metres, convert to the CRS's units (for the outputs).
    pub fn units(&self) -> UnitScale {
        self.units
    }

    /// Every tile of the store (both epochs have all of them), in Morton order.
    pub fn tiles(&self) -> &[TileId] {
        &self.tiles
    }

    /// Whether `id` is a tile of the store (a map lookup, unlike searching [`Store::tiles`]).
    pub fn has_tile(&self, id: TileId) -> bool {
        self.entries.iter().any(|e| e.contains_key(&id))
    }

    /// The manifest entry of a tile.
    pub fn tile_entry(&self, epoch: Epoch, id: TileId) -> Option<&TileEntry> {
        self.entry_slot(epoch, id).map(|(_, e)| e)
    }

    /// A tile's index among its epoch's manifest entries, and the entry.
    fn entry_slot(&self, epoch: Epoch, id: TileId) -> Option<(usize, &TileEntry)> {
        let i = *self.entries[epoch.index()].get(&id)?;
        Some((i, self.manifest.epochs[epoch.index()].tiles.get(i)?))
    }

    /// The path of a tile's file.
    pub fn tile_path(&self, epoch: Epoch, id: TileId) -> PathBuf {
        self.dir.join(epoch.dir_name()).join(tile_file_name(id))
    }

    /// Maps a tile read-only, after checking its header, size and checksums against the
    /// manifest: the header at every map, the columns' digests and membership codes until
    /// a map passes them, and again after any failed check.
    pub fn tile(&self, epoch: Epoch, id: TileId) -> Result<TileView, StoreError> {
        use std::sync::atomic::Ordering;
        let (slot, entry) = self
            .entry_slot(epoch, id)
            .ok_or_else(|| StoreError::NoSuchTile {
                store: self.dir.clone(),
                epoch,
                tile: id,
            })?;
        let verified = &self.verified[epoch.index()][slot];
        let path = self.tile_path(epoch, id);
        // Any failed check (the header's too: the file may have been replaced) has the
        // columns checked again at the next map.
        let corrupt = |msg: String| {
            verified.store(false, Ordering::Relaxed);
            StoreError::CorruptTile {
                path: path.clone(),
                msg,
                fix: self.fix(),
            }
        };
        let file = File::open(&path).map_err(|e| corrupt(format!("cannot open it ({e})")))?;
        let len = file
            .metadata()
            .map_err(|e| corrupt(format!("cannot stat it ({e})")))?
            .len();
        if len != entry.byte_size {
            return Err(corrupt(format!(
                "{len} bytes, the manifest records {} (truncated or overwritten)",
                entry.byte_size
            )));
        }
        let map = mmap::map_read_only(&file, &path)
            .map_err(|e| corrupt(format!("cannot map it ({e})")))?;
        let header = Header::decode(&map, len).map_err(corrupt)?;
        let want_sum = format::parse_checksum(&entry.checksum).ok_or_else(|| {
            corrupt(format!(
                "the manifest's checksum {:?} is malformed",
                entry.checksum
            ))
        })?;
        let mut head = [0u8; HEADER_LEN];
        head.copy_from_slice(&map[..HEADER_LEN]);
        if Header::checksum(&head) != want_sum {
            return Err(corrupt(format!(
                "checksum {}, the manifest records {}",
                format::checksum_text(Header::checksum(&head)),
                entry.checksum
            )));
        }
        if header.epoch as usize != epoch.index()
            || header.ix != id.ix
            || header.iy != id.iy
            || header.core_points != entry.core_count
            || header.points != entry.core_count + entry.buffer_count
        {
            return Err(corrupt(format!(
                "header says epoch {} tile {}_{} with {} points ({} core), the manifest {epoch} tile {id} with {} ({} core)",
                header.epoch, header.ix, header.iy, header.points, header.core_points,
                entry.core_count + entry.buffer_count, entry.core_count
            )));
        }
        let check_columns = !verified.load(Ordering::Relaxed);
        if check_columns {
            column_digests(&map, &header).map_err(corrupt)?;
        }
        let view = TileView {
            map,
            epoch,
            id,
            header,
        };
        // Alignment and sizes were fixed by the layout check; make sure the casts agree.
        let ok = bytemuck::try_cast_slice::<u8, [f32; 3]>(view.column(Column::Position)).is_ok()
            && bytemuck::try_cast_slice::<u8, u64>(view.column(Column::PointId)).is_ok()
            && bytemuck::try_cast_slice::<u8, u32>(view.column(Column::TrackLen)).is_ok()
            && bytemuck::try_cast_slice::<u8, u16>(view.column(Column::Intensity)).is_ok()
            && bytemuck::try_cast_slice::<u8, [u32; TRACK_SAMPLE]>(
                view.column(Column::TrackImages),
            )
            .is_ok()
            && view.header.columns.has(Column::Position);
        if !ok {
            return Err(corrupt("columns are misaligned".into()));
        }
        if check_columns {
            let invalid = |m: &u8| Membership::from_code(*m).is_none();
            if let Some(bad) = view.membership().iter().position(invalid) {
                return Err(corrupt(format!("point {bad}: invalid membership code")));
            }
        }
        verified.store(true, Ordering::Relaxed);
        Ok(view)
    }

    /// The number of cameras and images of an epoch (zero for inputs other than COLMAP
    /// models).
    pub fn camera_counts(&self, epoch: Epoch) -> (usize, usize) {
        self.manifest.epochs[epoch.index()]
            .cameras
            .as_ref()
            .map_or((0, 0), |c| (c.cameras, c.images))
    }

    /// The images of `epoch` whose view (within the manifest's `camera_range_m`) may meet
    /// the buffered box of `tile` (for the after epoch, the box grown by the manifest's
    /// `after_camera_pad_m`) (see [`cameras`] for the test), with their cameras: read
    /// from the tile's camera file after checking its size and checksum. Empty for epochs
    /// without cameras.
    pub fn cameras_seeing(&self, epoch: Epoch, tile: TileId) -> Result<TileCameras, StoreError> {
        let entry = self
            .tile_entry(epoch, tile)
            .ok_or_else(|| StoreError::NoSuchTile {
                store: self.dir.clone(),
                epoch,
                tile,
            })?;
        let (Some(dir), Some(f)) = (&self.manifest.epochs[epoch.index()].cameras, &entry.cameras)
        else {
            return Ok(TileCameras::default());
        };
        let path = self.dir.join(&dir.dir).join(&f.name);
        let bad = |msg: String| StoreError::CorruptCameras {
            path: path.clone(),
            msg,
            fix: self.fix(),
        };
        let bytes = std::fs::read(&path).map_err(|e| bad(format!("cannot read it ({e})")))?;
        if bytes.len() as u64 != f.byte_size {
            return Err(bad(format!(
                "{} bytes, the manifest records {}",
                bytes.len(),
                f.byte_size
            )));
        }
        let sum = format::checksum_text(xxh3_64(&bytes));
        if sum != f.checksum {
            return Err(bad(format!(
                "checksum {sum}, the manifest records {}",
                f.checksum
            )));
        }
        TileCameras::decode(&bytes).map_err(bad)
    }
}

/// The file name of a tile.
pub fn tile_file_name(id: TileId) -> String {
    format!("tile_{}_{}.{TILE_EXT}", id.ix, id.iy)
}

/// Checks every column of a mapped tile against its digest in the header (the layout was
/// checked by [`Header::decode`]); the message names the column that differs.
fn column_digests(map: &[u8], header: &Header) -> Result<(), String> {
    for col in Column::ALL {
        let (off, clen) = header.slots[col as usize];
        let (off, clen) = (off as usize, clen as usize);
        let digest = if !header.columns.has(col) {
            0
        } else {
            let bytes = map
                .get(off..off + clen)
                .ok_or_else(|| format!("column {} out of bounds", col.name()))?;
            let split = (header.core_points * col.width()) as usize;
            format::column_digest(xxh3_64(&bytes[..split]), xxh3_64(&bytes[split..]))
        };
        if digest != header.digests[col as usize] {
            return Err(format!(
                "checksum mismatch in column {} (bytes {off}..{})",
                col.name(),
                off + clen
            ));
        }
    }
    Ok(())
}

/// A verified, read-only, zero-copy view of one tile of one epoch.
pub struct TileView {
    map: memmap2::Mmap,
    epoch: Epoch,
    id: TileId,
    header: Header,
}

impl fmt::Debug for TileView {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TileView")
            .field("epoch", &self.epoch)
            .field("id", &self.id)
            .field("points", &self.header.points)
            .field("core_points", &self.header.core_points)
            .field("origin", &self.header.origin)
            .finish()
    }
}

impl TileView {
    fn column(&self, col: Column) -> &[u8] {
        let (off, len) = self.header.slots[col as usize];
        // An empty slice at the map's (page-aligned) start for absent columns, so that the
        // aligned casts accept it.
        let empty = &self.map[..0];
        if len == 0 {
            return empty;
        }
        self.map
            .get(off as usize..(off + len) as usize)
            .unwrap_or(empty)
    }

    pub fn epoch(&self) -> Epoch {
        self.epoch
    }

    pub fn id(&self) -> TileId {
        self.id
    }

    /// Number of points, core and buffer.
    pub fn len(&self) -> usize {
        self.header.points as usize
    }

    pub fn is_empty(&self) -> bool {
        self.header.points == 0
    }

    /// Number of core points (they come first).
    pub fn core_len(&self) -> usize {
        self.header.core_points as usize
    }

    /// Indices of the core points.
    pub fn core_range(&self) -> Range<usize> {
        0..self.core_len()
    }

    /// Indices of the buffer points.
    pub fn buffer_range(&self) -> Range<usize> {
        self.core_len()..self.len()
    }

    /// The optional columns present.
    pub fn columns(&self) -> Columns {
        self.header.columns
    }

    /// The position origin, metres ([`UnitScale`]): the core's min corner in x, y; the floor of the lowest
    /// point in z.
    pub fn origin(&self) -> [f64; 3] {
        self.header.origin
    }

    /// Positions relative to [`TileView::origin`], metres.
    pub fn positions_local(&self) -> &[[f32; 3]] {
        bytemuck::try_cast_slice(self.column(Column::Position)).unwrap_or(&[])
    }

    /// World position of point `i`, metres (the CRS's coordinates converted, [`UnitScale`]).
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn position(&self, i: usize) -> [f64; 3] {
        let p = self.positions_local()[i];
        let o = self.header.origin;
        [
            o[0] + f64::from(p[0]),
            o[1] + f64::from(p[1]),
            o[2] + f64::from(p[2]),
        ]
    }

    /// Stable point ids ([`crate::cloud`]).
    pub fn point_id(&self) -> &[u64] {
        bytemuck::try_cast_slice(self.column(Column::PointId)).unwrap_or(&[])
    }

    /// Membership codes ([`Membership::code`]): 0 for core points.
    pub fn membership(&self) -> &[u8] {
        self.column(Column::Membership)
    }

    /// The membership of point `i`.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn membership_of(&self, i: usize) -> Membership {
        Membership::from_code(self.membership()[i]).unwrap_or(Membership::Core)
    }

    pub fn color(&self) -> Option<&[[u8; 3]]> {
        self.header
            .columns
            .color
            .then(|| bytemuck::try_cast_slice(self.column(Column::Color)).unwrap_or(&[]))
    }

    pub fn track_len(&self) -> Option<&[u32]> {
        self.header
            .columns
            .track_len
            .then(|| bytemuck::try_cast_slice(self.column(Column::TrackLen)).unwrap_or(&[]))
    }

    /// Up to four `IMAGE_ID`s of each point's track ([`crate::cloud::track_sample`]);
    /// present for COLMAP epochs ingested for the free-space check.
    pub fn track_images(&self) -> Option<&[[u32; TRACK_SAMPLE]]> {
        self.header
            .columns
            .track_images
            .then(|| bytemuck::try_cast_slice(self.column(Column::TrackImages)).unwrap_or(&[]))
    }

    pub fn intensity(&self) -> Option<&[u16]> {
        self.header
            .columns
            .intensity
            .then(|| bytemuck::try_cast_slice(self.column(Column::Intensity)).unwrap_or(&[]))
    }

    pub fn classification(&self) -> Option<&[u8]> {
        self.header
            .columns
            .classification
            .then(|| self.column(Column::Classification))
    }

    /// The schema of [`TileView::to_cloud`].
    pub fn schema(&self) -> Schema {
        let c = self.header.columns;
        Schema {
            color: c.color,
            track_len: c.track_len,
            intensity: c.intensity,
            classification: c.classification,
            track_images: c.track_images,
            ..Default::default()
        }
    }

    /// An owned copy of all points (core first, then buffer) with world positions.
    pub fn to_cloud(&self) -> Cloud {
        self.to_cloud_range(0..self.len())
    }

    /// An owned copy of the points `range` (e.g. [`TileView::core_range`]).
    ///
    /// # Panics
    /// If the range is out of bounds.
    pub fn to_cloud_range(&self, range: Range<usize>) -> Cloud {
        let mut c = Cloud::with_schema(&self.schema(), range.len());
        c.xyz.extend(range.clone().map(|i| self.position(i)));
        c.point_id
            .extend_from_slice(&self.point_id()[range.clone()]);
        if let (Some(dst), Some(src)) = (&mut c.color, self.color()) {
            dst.extend_from_slice(&src[range.clone()]);
        }
        if let (Some(dst), Some(src)) = (&mut c.track_len, self.track_len()) {
            dst.extend_from_slice(&src[range.clone()]);
        }
        if let (Some(dst), Some(src)) = (&mut c.intensity, self.intensity()) {
            dst.extend_from_slice(&src[range.clone()]);
        }
        if let (Some(dst), Some(src)) = (&mut c.classification, self.classification()) {
            dst.extend_from_slice(&src[range.clone()]);
        }
        if let (Some(dst), Some(src)) = (&mut c.track_images, self.track_images()) {
            dst.extend_from_slice(&src[range]);
        }
        c
    }
}

/// Parses a size such as `2GiB`, `512MiB`, `1.5G`, `800M`, `64k` or `1000000`.
///
/// `K`/`KiB`, `M`/`MiB`, `G`/`GiB`, `T`/`TiB` are powers of 1024 (as `sort -S` and Docker read
/// them); `kB`, `MB`, `GB`, `TB` are powers of 1000. Case does not matter except that `b` and
/// `B` both mean bytes. A fraction is allowed; the result is rounded down to a byte.
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == '_'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let num: String = num.chars().filter(|&c| c != '_').collect();
    let value: f64 = num
        .parse()
        .map_err(|_| format!("{s:?} is not a size (expected e.g. 2GiB, 512MiB, 1.5G)"))?;
    let unit = unit.trim().to_ascii_lowercase();
    let mult: f64 = match unit.as_str() {
        "" | "b" => 1.0,
        "k" | "kib" => 1024.0,
        "m" | "mib" => 1024f64.powi(2),
        "g" | "gib" => 1024f64.powi(3),
        "t" | "tib" => 1024f64.powi(4),
        "kb" => 1e3,
        "mb" => 1e6,
        "gb" => 1e9,
        "tb" => 1e12,
        _ => {
            return Err(format!(
                "{s:?}: unknown unit {unit:?} (use B, KiB, MiB, GiB, TiB, or kB, MB, GB, TB)"
            ))
        }
    };
    let bytes = value * mult;
    if !(bytes.is_finite() && (0.0..1.8e19).contains(&bytes)) {
        return Err(format!("{s:?} is out of range"));
    }
    Ok(bytes as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_bytes("2GiB"), Ok(2 << 30));
        assert_eq!(parse_bytes("512MiB"), Ok(512 << 20));
        assert_eq!(parse_bytes("1.5G"), Ok(3 << 29));
        assert_eq!(parse_bytes("800M"), Ok(800 << 20));
        assert_eq!(parse_bytes("2GB"), Ok(2_000_000_000));
        assert_eq!(parse_bytes(" 64k "), Ok(65536));
        assert_eq!(parse_bytes("1000"), Ok(1000));
        assert_eq!(parse_bytes("1_000b"), Ok(1000));
        assert!(parse_bytes("lots").unwrap_err().contains("not a size"));
        assert!(parse_bytes("3 parsecs")
            .unwrap_err()
            .contains("unknown unit"));
        assert!(parse_bytes("1e30").is_err());
        assert!(parse_bytes("").is_err());
    }

    #[test]
    fn epoch_names() {
        assert_eq!(Epoch::Before.to_string(), "before");
        assert_eq!(Epoch::After.index(), 1);
        assert_eq!(tile_file_name(TileId::new(-3, 12)), "tile_-3_12.cdt");
    }
}
