//! Streaming ingest: two inputs in, one tile store out, in bounded memory.
//!
//! The first stage after the readers. Each epoch is read chunk by chunk through
//! [`crate::io::open`] on a reader thread and handed to one placer per core (at most four;
//! the calling thread is the first). Every placer sees every chunk, places each point on the
//! grid ([`Grid::place`]) and keeps the copies bound for its own tiles (a checkerboard of the
//! grid): the owner's core copy and a buffer copy for each neighbour whose buffer holds the
//! point. It groups a sub-chunk's copies by tile (a counting sort of 4-byte keys) and then
//! writes each tile's fixed-size records in one sequential run, so that memory is written in
//! streams rather than scattered. Records go into 256 KiB blocks from a pool whose size is
//! fixed by the memory budget; when a placer's pool is used up, the tiles holding the most
//! blocks are spilled (appended to per-tile spill files) and their blocks reused. A finalise
//! pass (rayon over tiles) streams each tile's spilled records (through read-only
//! memory-mapped windows) and in-memory records into its columnar file, writing each column's
//! core and buffer parts at their places and hashing them on the way. It runs once the first
//! epoch is read, for the tiles that epoch owns points in (they are in the store whatever the
//! second epoch brings), and hands their emptied blocks back to the pool for the second epoch;
//! then once more for the rest (the second epoch's tiles, and the first epoch's buffer-only
//! tiles, which are kept only where the second epoch owns points).
//!
//! A placer gathers the points it has copies of from the chunk's columns in input order,
//! snapped to the store's position grid (`Proto`), before it writes records tile by tile:
//! the tile-by-tile gather then reads its own cache instead of the reader thread's lines.
//!
//! # Memory
//!
//! What ingest allocates is bounded by the budget whatever the input size: the block pool
//! (60 % of a 256 MiB budget, 73 % of 2 GiB; one epoch's records at a time, since the first
//! epoch's blocks are reused for the second), at most five chunks in flight between the reader
//! and the placers (an eighth of the budget), and about 8 MiB per finalise thread (a mapped
//! spill window and the column buffers). The rest is headroom for the readers' own buffers,
//! the camera poses and the program. Spilled bytes live in the page cache, which the kernel
//! can drop, not in the process.
//!
//! # Safety of data
//!
//! Everything is built in `STORE.tmp-<host>-<pid>` beside the store; the manifest is written
//! last (atomically), then the folder is renamed into place. An existing store is refused unless
//! `force` (and a folder that is not a store is refused even then), and then replaced only
//! once the new one is complete. Inputs are only read, and an input inside the store folder
//! is refused. Tile files are not `fsync`ed one by one (that would cost the throughput); a
//! store cut short by a power loss fails its checksums on open and says to re-run the ingest.
//!
//! # Determinism
//!
//! Each tile is staged by one placer, in input order, and its file depends only on its own
//! records, so the store's bytes do not depend on the number of threads (nor on when spills
//! happen).

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;
use xxhash_rust::xxh3::{xxh3_64, Xxh3};

use super::cameras::{index_images, move_images, reproject_images, tile_cameras, CAMERAS_EXT};
use super::format::{self, column_digest, layout, Column, Columns, Header, FORMAT_VERSION};
use super::sensors::{MatchBy, SensorRays, Sensors};
use super::{
    tile_file_name, CamerasEntry, Epoch, EpochManifest, FileEntry, Manifest, StoreError, TileEntry,
    UnitScale, MANIFEST,
};
use crate::camera::Camera;
use crate::cloud::{Aabb, Cloud, Schema, NO_IMAGE, TRACK_SAMPLE};
use crate::config::Config;
use crate::crs::{Crs, CrsKind};
use crate::io::trajectory::Trajectory;
use crate::io::{self, CloudInfo, PointReader, ReadOptions};
use crate::sfm::ImagePose;
use crate::tiling::{
    morton_order, neighbourhood_radii, Grid, Membership, PlacementCode, Radius, TileId,
};

/// The smallest memory budget ingest accepts.
pub const MIN_BUDGET_BYTES: u64 = 64 << 20;
/// Bytes of one staged point record.
const REC: usize = 52;
/// Records per staging block (about 256 KiB).
const BLOCK_RECORDS: usize = 5041;
const BLOCK_BYTES: usize = REC * BLOCK_RECORDS;
/// Memory set aside for the program, the readers' buffers and the camera poses.
const BASE_BYTES: u64 = 24 << 20;
/// Scratch of one finalise thread: a mapped spill window and the column buffers.
const FINALISE_FLUSH_BYTES: usize = 128 << 10;
const FINALISE_THREAD_BYTES: u64 =
    SPILL_WINDOW_BYTES + 2 * format::COLUMNS as u64 * 2 * FINALISE_FLUSH_BYTES as u64;
/// Chunks alive at once between the reader and the placers.
const CHUNKS_IN_FLIGHT: u64 = 5;
/// Most placer threads (each stages the tiles of one class of a checkerboard).
const MAX_PLACERS: usize = 4;
/// Bytes of spill file mapped at once in the finalise pass: a whole number of records and of
/// 64 KiB pages (the largest page granularity of common platforms).
const SPILL_WINDOW_BYTES: u64 = (REC as u64) * 65536 * 2;
/// `v` rounded to a multiple of `1 / steps_per_unit` (see [`Grid::position_steps_per_unit`]):
/// offsets of such positions from a tile origin on the same grid are exact in `f32`, so a point
/// reads back at the same world position from every tile that holds it (its owner and the
/// neighbours whose buffer it is in), and tiled results agree with untiled ones to the bit.
#[inline]
pub fn quantise(v: f64, steps_per_unit: f64) -> f64 {
    round_half_away(v * steps_per_unit) / steps_per_unit
}

/// `t.round()` (half away from zero, sign of zero kept) without the call into libm that the
/// baseline x86-64 target makes for it: ingest rounds three coordinates of every record.
#[inline]
fn round_half_away(t: f64) -> f64 {
    // From 2^52 on every f64 is an integer (and NaN / infinities go this way too).
    if t.is_nan() || t.abs() >= 4_503_599_627_370_496.0 {
        return t.round();
    }
    let i = t as i64;
    // Exact: t and i have the same sign and differ by less than one.
    let f = t - i as f64;
    let r = i + i64::from(f >= 0.5) - i64::from(f <= -0.5);
    (r as f64).copysign(t)
}

/// [`quantise`] for one `steps_per_unit`, multiplying by the inverse when that is a power of
/// two (the grid's own steps are): dividing by a power of two is multiplying by its inverse,
/// to the bit, and a multiplication is several times cheaper.
#[derive(Clone, Copy)]
struct Snap {
    steps_per_unit: f64,
    inverse: Option<f64>,
}

impl Snap {
    fn new(steps_per_unit: f64) -> Self {
        let power_of_two = steps_per_unit.is_normal()
            && steps_per_unit.to_bits() & ((1u64 << 52) - 1) == 0
            && (1.0 / steps_per_unit).is_normal();
        Snap {
            steps_per_unit,
            inverse: power_of_two.then(|| 1.0 / steps_per_unit),
        }
    }

    #[inline]
    fn apply(self, v: f64) -> f64 {
        match self.inverse {
            Some(inv) => round_half_away(v * self.steps_per_unit) * inv,
            None => quantise(v, self.steps_per_unit),
        }
    }
}

/// z extent of a tile above which `f32` offsets lose the 0.25 mm bound.
const MAX_Z_EXTENT: f64 = 4096.0;
/// Largest |z| ingest takes, metres (10,000 km).
const MAX_ABS_Z: f64 = 1e7;

/// What ingest is asked to do.
#[derive(Debug, Clone)]
pub struct IngestOptions {
    /// The store folder to create.
    pub store: PathBuf,
    /// Tile size, metres.
    pub tile_size_m: f64,
    /// Buffer, metres.
    pub buffer_m: f64,
    /// Grid origin (x, y), metres.
    pub origin_m: [f64; 2],
    /// Neighbourhood radii the buffer must cover ([`neighbourhood_radii`]).
    pub radii: Vec<Radius>,
    /// How far past a tile's core the later stages read the neighbouring tiles' points,
    /// metres (`Config::neighbour_reach_m`; 0: not at all): with the buffer it
    /// must fit in a tile ([`Grid::validate_tile_reach`]).
    pub tile_reach_m: f64,
    /// CRS for inputs that carry none (`--crs`).
    pub crs: Option<Crs>,
    /// Column names for header-less XYZ text.
    pub xyz_columns: Option<Vec<String>>,
    /// Per epoch (before, after), a trajectory file giving the cameras of an input that has
    /// none (`io::trajectory`).
    pub trajectories: [Option<PathBuf>; 2],
    /// Peak memory to stay under, bytes.
    pub memory_budget_bytes: u64,
    /// Replace an existing store.
    pub force: bool,
    /// Largest chunk read at once, points (made smaller for small budgets).
    pub chunk_points: usize,
    /// Range of the camera index, metres (the field-of-view check's longest range,
    /// [`CompareConfig::camera_range_m`](crate::config::CompareConfig::camera_range_m)).
    pub camera_range_m: f64,
    /// How far past each tile's box the after epoch's camera index looks, metres: the
    /// comparison moves the after cameras by the registration's warp, so a camera the warp
    /// brings within range of a tile is listed (the registration's margin,
    /// [`RegisterConfig::reach_m`](crate::config::RegisterConfig::reach_m)).
    pub after_camera_pad_m: f64,
    /// Step of the position grid, metres (`tiling.position_step`); 0 = automatic
    /// ([`Grid::position_steps_per_unit`]).
    pub position_step: f64,
    /// Caps the block pool below what the budget gives, bytes (to leave room for other work,
    /// or to exercise spilling in tests). `None`: what the budget gives.
    pub staging_limit_bytes: Option<u64>,
    /// Keep up to four image ids of each COLMAP point's track (the tiles' `track_images`
    /// column): what the free-space check and the facing test need
    /// ([`CompareConfig::needs_tracks`](crate::config::CompareConfig::needs_tracks)).
    pub keep_tracks: bool,
}

impl IngestOptions {
    /// Options from a configuration: `[tiling]`, the radii of `[compare]` and `[register]`,
    /// `input.crs`, `input.chunk_points`, `pipeline.memory_budget_bytes`, the camera range
    /// (`CompareConfig::camera_range_m`), the after cameras' pad (`RegisterConfig::reach_m`)
    /// and whether tracks are kept
    /// (`CompareConfig::needs_tracks`). The grid and buffer are checked here (in metres) and
    /// again once the CRS unit is known.
    pub fn from_config(cfg: &Config, store: &Path) -> Result<Self, StoreError> {
        let t = &cfg.tiling;
        let radii = neighbourhood_radii(cfg);
        let tile_reach_m = cfg.neighbour_reach_m();
        Grid::new(t.origin_m, t.tile_size_m, t.buffer_m, 1.0)?
            .validate_reaches(&radii, tile_reach_m)?;
        let crs = if cfg.input.crs.is_empty() {
            None
        } else {
            Some(Crs::parse(&cfg.input.crs).map_err(|e| StoreError::Crs {
                msg: format!("input.crs: {e}"),
            })?)
        };
        Ok(IngestOptions {
            store: store.to_path_buf(),
            tile_size_m: t.tile_size_m,
            buffer_m: t.buffer_m,
            origin_m: t.origin_m,
            position_step: t.position_step,
            radii,
            tile_reach_m,
            crs,
            xyz_columns: None,
            trajectories: [None, None],
            memory_budget_bytes: cfg.pipeline.memory_budget_bytes,
            force: false,
            chunk_points: cfg.input.chunk_points,
            camera_range_m: cfg.compare.camera_range_m(),
            after_camera_pad_m: cfg.register.reach_m(),
            staging_limit_bytes: None,
            keep_tracks: cfg.compare.needs_tracks(),
        })
    }

    /// The defaults of [`Config::default`] for the store `store`.
    pub fn new(store: &Path) -> Self {
        let cfg = Config::default();
        let t = &cfg.tiling;
        IngestOptions {
            store: store.to_path_buf(),
            tile_size_m: t.tile_size_m,
            buffer_m: t.buffer_m,
            origin_m: t.origin_m,
            position_step: t.position_step,
            radii: neighbourhood_radii(&cfg),
            tile_reach_m: cfg.neighbour_reach_m(),
            crs: None,
            xyz_columns: None,
            trajectories: [None, None],
            memory_budget_bytes: cfg.pipeline.memory_budget_bytes,
            force: false,
            chunk_points: cfg.input.chunk_points,
            camera_range_m: cfg.compare.camera_range_m(),
            after_camera_pad_m: cfg.register.reach_m(),
            staging_limit_bytes: None,
            keep_tracks: cfg.compare.needs_tracks(),
        }
    }
}

/// Progress events, for a progress bar. Called from the calling thread while reading and
/// from rayon workers while finalising.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum IngestProgress {
    /// Points of an epoch read so far, and the total where the header gives it.
    Reading {
        epoch: Epoch,
        points: u64,
        total: Option<u64>,
    },
    /// One more tile file written.
    Finalised { done: usize, total: usize },
}

/// What one epoch brought.
#[derive(Debug, Clone, Serialize)]
pub struct EpochReport {
    pub epoch: Epoch,
    pub source: PathBuf,
    pub format: String,
    pub input_count: u64,
    pub core_points: u64,
    pub buffer_points: u64,
    /// Tiles with at least one core point of this epoch.
    pub tiles_with_points: usize,
    /// The input's CRS, where it was reprojected into the store's.
    pub reprojected_from: Option<String>,
    pub cameras: usize,
    pub images: usize,
    /// The trajectory file the epoch's views come from (an input without cameras).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<PathBuf>,
    /// How the trajectory's positions were matched to the returns ([`super::sensors`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor_rays: Option<SensorRays>,
    pub dropped_attributes: Vec<String>,
    /// Extent of the input, CRS units, `None` when empty.
    pub bounds: Option<Aabb>,
    /// Points at exactly the position of another point of the epoch (each copy beyond the
    /// first), as overlapping input files give; warned about from
    /// [`REPEATED_WARN_FRACTION`] of the points.
    pub repeated_points: u64,
    /// Points the input flags as withheld (LAS), left out of the store.
    pub withheld_points: u64,
}

/// The share of an epoch's points repeating another's position from which ingest warns about a
/// point file (LAS/LAZ, PLY, PCD, XYZ): overlapping input files repeat whole strips, while the
/// real LiDAR here repeats none (the six Montpellier LiDAR HD tiles, 406k points; Autzen 2010
/// and 2023; PDAL's autzen_trim, 110k). A COLMAP model is not warned about: COLMAP repeats
/// points where SIFT gave one keypoint several orientations (the same position, colour and
/// error, on neighbouring keypoints of the same images: 70 of the Lund model's 1,655 points, 48
/// of Maupertuis's 1,039), and the comparison's parameters are set on such clouds.
pub const REPEATED_WARN_FRACTION: f64 = 1e-3;

/// What ingest did.
#[derive(Debug, Clone, Serialize)]
pub struct IngestReport {
    pub store: PathBuf,
    pub crs: Option<String>,
    pub grid: Grid,
    pub epochs: Vec<EpochReport>,
    /// Tiles in the store.
    pub tiles: usize,
    /// Tiles with core points in the before epoch only, in the after epoch only.
    pub tiles_before_only: usize,
    pub tiles_after_only: usize,
    /// Tiles that would have held buffer points only (no core point in either epoch); they
    /// own nothing and are not stored.
    pub buffer_only_tiles_dropped: usize,
    /// Bytes and times spilled to disk.
    pub spilled_bytes: u64,
    pub spill_events: u64,
    /// The block pool's size and its peak use, bytes.
    pub staging_budget_bytes: u64,
    pub peak_staged_bytes: u64,
    /// Bytes of the tile files.
    pub store_bytes: u64,
    pub elapsed_s: f64,
    /// Input points (both epochs) per second of wall time.
    pub points_per_s: f64,
    pub warnings: Vec<String>,
}

impl fmt::Display for IngestReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "store      {}", self.store.display())?;
        writeln!(f, "crs        {}", self.crs.as_deref().unwrap_or("none"))?;
        writeln!(
            f,
            "grid       {} m tiles, {} m buffer, origin ({}, {})",
            self.grid.tile_size_m(),
            self.grid.buffer_m(),
            self.grid.origin[0],
            self.grid.origin[1]
        )?;
        for e in &self.epochs {
            writeln!(
                f,
                "{:<10} {} points from {} ({}), {} tiles with points, {} buffer copies{}{}",
                e.epoch.to_string(),
                e.input_count,
                e.source.display(),
                e.format,
                e.tiles_with_points,
                e.buffer_points,
                e.reprojected_from
                    .as_ref()
                    .map(|c| format!(", reprojected from {c}"))
                    .unwrap_or_default(),
                if e.images > 0 {
                    format!(
                        ", {}",
                        super::views_text(
                            e.cameras,
                            e.images,
                            e.trajectory.as_deref(),
                            e.sensor_rays.as_ref()
                        )
                    )
                } else {
                    String::new()
                }
            )?;
        }
        writeln!(
            f,
            "tiles      {} ({} before only, {} after only, {} buffer-only dropped)",
            self.tiles,
            self.tiles_before_only,
            self.tiles_after_only,
            self.buffer_only_tiles_dropped
        )?;
        writeln!(
            f,
            "memory     staging {:.0} MiB of which {:.0} MiB used at peak, {:.0} MiB spilled in {} events",
            self.staging_budget_bytes as f64 / 1048576.0,
            self.peak_staged_bytes as f64 / 1048576.0,
            self.spilled_bytes as f64 / 1048576.0,
            self.spill_events
        )?;
        writeln!(
            f,
            "speed      {:.2} s, {:.1} M points/s, {:.0} MiB written",
            self.elapsed_s,
            self.points_per_s / 1e6,
            self.store_bytes as f64 / 1048576.0
        )?;
        for w in &self.warnings {
            writeln!(f, "warning    {w}")?;
        }
        Ok(())
    }
}

/// Ingests `before` and `after` (any input [`crate::io::open`] reads) into the store
/// `opts.store`. See the module docs.
///
/// The after epoch is reprojected into the before epoch's CRS when their CRSs differ; an input
/// without a CRS takes `opts.crs`; ingest refuses when only one epoch has a CRS. Tiles with
/// points in one epoch only, and inputs that do not overlap, are reported in the warnings.
pub fn ingest(
    before: &Path,
    after: &Path,
    opts: &IngestOptions,
    progress: &(dyn Fn(&IngestProgress) + Sync),
) -> Result<IngestReport, StoreError> {
    let t0 = Instant::now();
    if opts.memory_budget_bytes < MIN_BUDGET_BYTES {
        return Err(StoreError::Budget {
            budget_bytes: opts.memory_budget_bytes,
            min_bytes: MIN_BUDGET_BYTES,
        });
    }
    Grid::new(opts.origin_m, opts.tile_size_m, opts.buffer_m, 1.0)?
        .validate_reaches(&opts.radii, opts.tile_reach_m)?;
    let store = opts.store.clone();
    if store.exists() {
        if !opts.force {
            return Err(StoreError::Exists { path: store });
        }
        let empty_dir = std::fs::read_dir(&store).is_ok_and(|mut d| d.next().is_none());
        if !(store.join(MANIFEST).is_file() || empty_dir) {
            return Err(StoreError::NotAStore { path: store });
        }
    }
    tracing::info!(
        stage = "ingest",
        before = %before.display(),
        after = %after.display(),
        store = %store.display(),
        "stage started"
    );
    let inputs = open_inputs(before, after, opts)?;
    // Positions are converted to metres as they are read (see [`UnitScale`]): the grid is
    // in metres whatever the CRS's unit.
    let grid = Grid::new(opts.origin_m, opts.tile_size_m, opts.buffer_m, 1.0)?;
    grid.validate_reaches(&opts.radii, opts.tile_reach_m)?;
    refuse_inputs_in_store(&inputs.readers, &opts.trajectories, &store)?;

    let tmp = temp_dir_for(&store)?;
    let result = (|| -> Result<(IngestReport, u64), StoreError> {
        let built = build(&tmp, inputs, &grid, opts, progress)?;
        move_into_place(&tmp, &store)?;
        Ok(built)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    let (mut report, points) = result?;
    report.elapsed_s = t0.elapsed().as_secs_f64();
    report.points_per_s = points as f64 / report.elapsed_s.max(1e-9);
    Ok(report)
}

/// Both inputs, opened by [`open_inputs`].
struct Opened {
    /// Before, then after, with their paths.
    readers: [(PathBuf, Box<dyn PointReader>); 2],
    /// The store's CRS (the before epoch's).
    crs: Option<Crs>,
    /// Per epoch, the CRS it is reprojected from.
    reprojected: [Option<Crs>; 2],
    /// Warnings for the store (a `--crs` that an input's own CRS overrides).
    notes: Vec<String>,
    /// Per epoch, its trajectory's positions where one was given.
    trajectories: [Option<Trajectory>; 2],
}

/// Opens both inputs with the CRS rules of [`ingest`].
fn open_inputs(before: &Path, after: &Path, opts: &IngestOptions) -> Result<Opened, StoreError> {
    let read = ReadOptions {
        xyz_columns: opts.xyz_columns.clone(),
        crs: opts.crs.clone(),
        ..Default::default()
    };
    let input = |epoch: Epoch| move |source: io::IoError| StoreError::Input { epoch, source };
    let rb = io::open(before, &read).map_err(input(Epoch::Before))?;
    let ra = io::open(after, &read).map_err(input(Epoch::After))?;
    let (cb, ca) = (rb.info().crs.clone(), ra.info().crs.clone());
    // `--crs` (input.crs) is for inputs without a CRS: one whose file names another is read
    // in its own, and the user told so.
    let mut notes = Vec::new();
    if let Some(given) = &opts.crs {
        for (epoch, path, c) in [(Epoch::Before, before, &cb), (Epoch::After, after, &ca)] {
            if let Some(c) = c.as_ref().filter(|c| !c.same_as(given)) {
                notes.push(format!(
                    "--crs (input.crs) {given} was not used for the {epoch} epoch: {} carries \
                     its own CRS, {c}",
                    path.display()
                ));
            }
        }
    }
    // The store records its CRS as text that `Store::open` parses again, and the other
    // epoch is reprojected from its own: a CRS that text cannot give back (a WKT this crate
    // cannot read, an unknown code, a vertical CRS alone) would leave a store no command
    // opens, or points moved by a guess. Refused here, naming the input.
    for (epoch, path, c) in [(Epoch::Before, before, &cb), (Epoch::After, after, &ca)] {
        let Some(c) = c else { continue };
        // `--crs` fills in a CRS for inputs without one: name it where it is the one given.
        let source = match &opts.crs {
            Some(given) if c.same_as(given) => {
                format!("given by --crs (input.crs) for {}", path.display())
            }
            _ => format!("read from {}", path.display()),
        };
        let refuse = |why: String| StoreError::Crs {
            msg: format!("the {epoch} epoch's CRS ({c}, {source}) {why}"),
        };
        if c.kind == CrsKind::Vertical {
            return Err(refuse(
                "is a vertical CRS only: give the horizontal CRS, or both as EPSG:H+V".into(),
            ));
        }
        // The after epoch's CRS is only reprojected from: its WKT, where it reads, will do
        // (parsed only when the code form does not).
        let wkt_reads =
            || epoch == Epoch::After && c.wkt.as_deref().is_some_and(|w| Crs::parse(w).is_ok());
        match Crs::parse(&crs_text(c)) {
            Err(_) if wkt_reads() => {}
            Err(e) => {
                return Err(refuse(format!(
                    "cannot be used ({e}); fix or remove the file's CRS record (--crs gives a CRS \
                     to inputs without one)"
                )))
            }
            Ok(_) => {}
        }
    }
    let (ra, crs, from) = match (&cb, &ca) {
        (None, None) => (ra, None, None),
        (Some(b), Some(a)) if b.same_as(a) => (ra, cb.clone(), None),
        (Some(b), Some(a)) => {
            drop(ra);
            let r = io::open(
                after,
                &ReadOptions {
                    target_crs: Some(b.clone()),
                    ..read.clone()
                },
            )
            .map_err(input(Epoch::After))?;
            (r, cb.clone(), Some(a.clone()))
        }
        (Some(c), None) | (None, Some(c)) => {
            let (has, lacks) = if cb.is_some() {
                (Epoch::Before, Epoch::After)
            } else {
                (Epoch::After, Epoch::Before)
            };
            return Err(StoreError::Crs {
                msg: format!(
                    "the {has} epoch is in {c} but the {lacks} epoch has no CRS: give the {lacks} epoch's CRS with \
                     --crs EPSG:NNNN (it applies to inputs without one), or add a crs.txt to a COLMAP model folder"
                ),
            });
        }
    };
    if let Some(c) = &crs {
        if matches!(c.kind, CrsKind::Geographic | CrsKind::Geocentric) {
            return Err(StoreError::Crs {
                msg: format!(
                    "the inputs are in {c}, which is not a projected CRS: tiles need planar coordinates \
                     (metres or feet); reproject the inputs first (e.g. to their UTM zone)"
                ),
            });
        }
    }
    let readers = [(before.to_path_buf(), rb), (after.to_path_buf(), ra)];
    let trajectories = read_trajectories(&readers, &opts.trajectories)?;
    Ok(Opened {
        readers,
        crs,
        reprojected: [None, from],
        notes,
        trajectories,
    })
}

/// Whether the COLMAP model folder `dir` has its cameras and images files.
fn model_has_poses(dir: &Path) -> bool {
    ["bin", "txt"].iter().any(|e| {
        dir.join(format!("cameras.{e}")).is_file() && dir.join(format!("images.{e}")).is_file()
    })
}

/// The trajectories given for the epochs, read (before any point is), for inputs that are
/// not COLMAP models with cameras: a model's images are its cameras.
fn read_trajectories(
    readers: &[(PathBuf, Box<dyn PointReader>); 2],
    paths: &[Option<PathBuf>; 2],
) -> Result<[Option<Trajectory>; 2], StoreError> {
    let mut out = [None, None];
    for (k, epoch) in Epoch::ALL.into_iter().enumerate() {
        let Some(path) = &paths[k] else { continue };
        let input = |source| StoreError::Input { epoch, source };
        let (source, reader) = &readers[k];
        let info = reader.info();
        if info.format.is_colmap() && model_has_poses(&info.path) {
            return Err(input(io::IoError::Unsupported {
                path: path.clone(),
                what: format!(
                    "trajectory for the COLMAP model {}, whose images are its cameras",
                    source.display()
                ),
            }));
        }
        out[k] = Some(io::trajectory::read_trajectory(path).map_err(input)?);
    }
    Ok(out)
}

/// An epoch's cameras and poses, in the store's frame.
type Views = (BTreeMap<u32, Camera>, Vec<ImagePose>);
/// Per epoch, its trajectory's views and its sensor matcher ([`trajectory_views`]).
type TrajectoryViews = ([Option<Views>; 2], [Option<Sensors>; 2]);

/// Per epoch with a trajectory, its virtual views converted into the store's frame as its
/// points are (reprojected, then to metres), and, with `sensors`, the matcher of its returns
/// to the views' positions. The views are held until the epoch's cameras are stored (at most
/// [`io::trajectory::MAX_POSITIONS`] positions).
fn trajectory_views(
    trajectories: [Option<Trajectory>; 2],
    readers: &[(PathBuf, Box<dyn PointReader>); 2],
    (reprojected, crs): (&[Option<Crs>; 2], Option<&Crs>),
    units: UnitScale,
    sensors: bool,
) -> Result<TrajectoryViews, StoreError> {
    let (mut views, mut matchers) = ([None, None], [None, None]);
    for (k, t) in trajectories.into_iter().enumerate() {
        let Some(t) = t else { continue };
        let (cameras, mut poses) = io::trajectory::trajectory_views(&t.points);
        convert_poses(
            &mut poses,
            Epoch::ALL[k],
            (reprojected[k].as_ref(), crs),
            units,
        )?;
        if sensors {
            let points_have_time = readers[k].1.info().schema.gps_time;
            matchers[k] = Some(Sensors::new(&t, &poses, points_have_time));
        }
        views[k] = Some((cameras, poses));
    }
    Ok((views, matchers))
}

/// After an epoch's `count` returns were matched to its trajectory: an error where matching
/// by GPS time found no return within the trajectory's times (another time base, or another
/// drive's file), a warning where some returns found none, or where the trajectory's times
/// could not be used.
fn check_sensor_rays(
    s: &Sensors,
    epoch: Epoch,
    trajectory: &Path,
    source: &Path,
    count: u64,
    warnings: &mut Vec<String>,
) -> Result<(), StoreError> {
    let found = s.found();
    let span = |r: Option<[f64; 2]>| r.map_or("none".to_string(), |[a, b]| format!("{a} to {b} s"));
    match found.matched_by {
        MatchBy::GpsTime if found.matched == 0 && count > 0 => {
            return Err(StoreError::Input {
                epoch,
                source: io::IoError::Mismatch {
                    path: trajectory.to_path_buf(),
                    msg: if found.without_time == count {
                        format!(
                            "no return of {} has a finite GPS time (all {count} are NaN or infinite): the trajectory's times ({}) match none of them",
                            source.display(),
                            span(s.time_span_s())
                        )
                    } else {
                        format!(
                            "no return of {} has a GPS time within the trajectory's times ({}; the returns': {}): are both in one time base (GPS week seconds, or adjusted standard GPS time)?",
                            source.display(),
                            span(s.time_span_s()),
                            span(found.return_times_s)
                        )
                    },
                },
            });
        }
        MatchBy::GpsTime if found.unmatched > 0 => {
            let outside = found.unmatched.saturating_sub(found.without_time);
            let mut why = Vec::new();
            if outside > 0 {
                why.push(format!(
                    "{outside} have GPS times outside the trajectory {}'s ({})",
                    trajectory.display(),
                    span(s.time_span_s())
                ));
            }
            if found.without_time > 0 {
                why.push(format!(
                    "{} have no finite GPS time (NaN or infinite)",
                    found.without_time
                ));
            }
            warnings.push(format!(
                "{} of the {count} returns of the {epoch} epoch ({}) have no sensor, and give the free-space check no ray: {}",
                found.unmatched,
                source.display(),
                why.join("; ")
            ))
        }
        MatchBy::NearestPosition if s.trajectory_has_times() => warnings.push(format!(
            "the trajectory {} has times, but the {epoch} epoch ({}) has no GPS time: each return's sensor is its nearest position",
            trajectory.display(),
            source.display()
        )),
        _ => {}
    }
    Ok(())
}

/// Refuses a store folder that holds one of the inputs' files (a `--force` would delete it).
fn refuse_inputs_in_store(
    readers: &[(PathBuf, Box<dyn PointReader>); 2],
    trajectories: &[Option<PathBuf>; 2],
    store: &Path,
) -> Result<(), StoreError> {
    let Ok(store_c) = store.canonicalize() else {
        return Ok(()); // the store does not exist yet: nothing of it can be replaced
    };
    for ((source, r), trajectory) in readers.iter().zip(trajectories) {
        let mut paths = r.info().files.clone();
        paths.push(source.clone());
        paths.extend(trajectory.clone());
        for p in paths {
            if let Ok(c) = p.canonicalize() {
                if c.starts_with(&store_c) {
                    return Err(StoreError::InputInStore {
                        input: p,
                        store: store.to_path_buf(),
                    });
                }
            }
        }
    }
    Ok(())
}

/// Name prefix of the temporary folders of a store.
fn temp_prefix(store: &Path) -> String {
    let name = store
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "store".into());
    format!("{name}.tmp-")
}

/// Temporary folders left beside `store` by interrupted ingests.
pub(crate) fn stale_temp_dirs(store: &Path) -> Vec<PathBuf> {
    let parent = match store.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let prefix = temp_prefix(store);
    let mut v: Vec<PathBuf> = std::fs::read_dir(&parent)
        .map(|rd| {
            rd.filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Removes the temporary folders beside `store` that ingests of this machine left when they
/// were killed (their process is gone). Folders of other machines are kept: a live ingest
/// does not touch its folder's own time, so age tells nothing.
fn remove_dead_temp_dirs(store: &Path) {
    for dir in stale_temp_dirs(store) {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some(writer) = name.strip_prefix(&temp_prefix(store)) else {
            continue;
        };
        let Some((h, pid)) = writer.rsplit_once('-') else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        if crate::io::temp::dead_writer_here(h, pid) {
            tracing::info!("removing {}, left by a killed ingest", dir.display());
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}

/// Creates `STORE.tmp-<host>-<pid>` (replacing a leftover of the same pid), after removing
/// the folders of killed ingests of this machine.
fn temp_dir_for(store: &Path) -> Result<PathBuf, StoreError> {
    if store.file_name().is_none() {
        return Err(StoreError::io(
            "create the store",
            store,
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "the store path needs a folder name",
            ),
        ));
    }
    let parent = match store.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent)
        .map_err(|e| StoreError::io("create the folder", &parent, e))?;
    remove_dead_temp_dirs(store);
    let tmp = parent.join(format!(
        "{}{}-{}",
        temp_prefix(store),
        crate::io::temp::host_tag(),
        std::process::id()
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)
            .map_err(|e| StoreError::io("remove the stale folder", &tmp, e))?;
    }
    for d in [
        tmp.clone(),
        tmp.join("spill"),
        tmp.join("before"),
        tmp.join("after"),
    ] {
        std::fs::create_dir(&d).map_err(|e| StoreError::io("create the folder", &d, e))?;
    }
    Ok(tmp)
}

/// Renames the finished `tmp` to `store`, replacing an existing store only now.
fn move_into_place(tmp: &Path, store: &Path) -> Result<(), StoreError> {
    if !store.exists() {
        return std::fs::rename(tmp, store)
            .map_err(|e| StoreError::io("rename the new store to", store, e));
    }
    let name = store
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let old = store.with_file_name(format!("{name}.old-{}", std::process::id()));
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| StoreError::io("remove", &old, e))?;
    }
    std::fs::rename(store, &old)
        .map_err(|e| StoreError::io("move the old store aside to", &old, e))?;
    if let Err(e) = std::fs::rename(tmp, store) {
        let _ = std::fs::rename(&old, store);
        return Err(StoreError::io("rename the new store to", store, e));
    }
    let removed = if old.is_dir() {
        std::fs::remove_dir_all(&old)
    } else {
        std::fs::remove_file(&old)
    };
    removed.map_err(|e| StoreError::io("remove the replaced store", &old, e))
}

/// Bytes of one point of a chunk with `schema` (the reader's columns).
fn chunk_bytes_per_point(s: &Schema) -> u64 {
    24 + 8
        + 3 * u64::from(s.color)
        + 12 * u64::from(s.normal)
        + 4 * u64::from(s.track_len)
        + 4 * TRACK_SAMPLE as u64 * u64::from(s.track_images)
        + 2 * u64::from(s.intensity)
        + u64::from(s.classification)
        + 8 * u64::from(s.gps_time)
        + 8 * s.extra.len() as u64
}

/// Builds the whole store in `tmp`; returns the report and the number of input points.
fn build(
    tmp: &Path,
    inputs: Opened,
    grid: &Grid,
    opts: &IngestOptions,
    progress: &(dyn Fn(&IngestProgress) + Sync),
) -> Result<(IngestReport, u64), StoreError> {
    let Opened {
        readers,
        crs,
        reprojected,
        mut notes,
        trajectories,
    } = inputs;
    let crs = crs.as_ref();
    let units = UnitScale::of_crs(crs);
    // Each return's sensor position, for an epoch with a trajectory, where the comparison
    // reads tracks: the chunks then carry tracks too.
    let (mut traj_views, sensors) = trajectory_views(
        trajectories,
        &readers,
        (&reprojected, crs),
        units,
        opts.keep_tracks,
    )?;
    let schemas: [Schema; 2] = std::array::from_fn(|k| {
        let mut schema = readers[k].1.info().schema.clone();
        schema.track_images |= sensors[k].is_some();
        schema
    });
    let threads = rayon::current_num_threads().max(1) as u64;
    let budget = opts.memory_budget_bytes;
    let bpp = schemas
        .iter()
        .map(chunk_bytes_per_point)
        .max()
        .unwrap_or(64);
    let chunk_points = (budget / 8 / CHUNKS_IN_FLIGHT / bpp)
        .clamp(4096, opts.chunk_points.max(4096) as u64) as usize;
    let reserved = BASE_BYTES
        + CHUNKS_IN_FLIGHT * chunk_points as u64 * bpp
        + threads * FINALISE_THREAD_BYTES
        + budget / 8;
    let staging = budget
        .saturating_sub(reserved)
        .min(opts.staging_limit_bytes.unwrap_or(u64::MAX))
        .max(4 * BLOCK_BYTES as u64);
    let placers = (threads as usize).clamp(1, MAX_PLACERS);
    let steps_per_unit = if opts.position_step > 0.0 {
        1.0 / opts.position_step
    } else {
        grid.position_steps_per_unit()
    };
    let mut stagers: Vec<Stager> = (0..placers)
        .map(|_| Stager::new(staging / placers as u64, tmp.join("spill"), steps_per_unit))
        .collect();

    let mut infos: Vec<(PathBuf, CloudInfo, u64)> = Vec::new();
    let mut keep_tracks = [false; 2];
    // The first epoch's tiles that own points, finalised before the second epoch is read.
    let mut early: BTreeMap<TileId, TileEntry> = BTreeMap::new();
    // Per epoch, core points that repeat another's position exactly, and withheld points
    // (left out).
    let mut repeated = [0u64; 2];
    let mut withheld = [0u64; 2];
    let epochs_in = readers.len();
    for (k, (source, reader)) in readers.into_iter().enumerate() {
        let epoch = Epoch::ALL[k];
        let mut info = reader.info().clone();
        info.schema = schemas[k].clone();
        let keep = opts.keep_tracks && info.schema.track_images;
        let (count, withheld_here) = stream_epoch(
            reader,
            epoch,
            (grid, units),
            (&info.schema, sensors[k].as_ref()),
            &mut stagers,
            chunk_points,
            progress,
        )?;
        if let (Some(s), Some(path)) = (&sensors[k], &opts.trajectories[k]) {
            check_sensor_rays(s, epoch, path, &source, count, &mut notes)?;
        }
        keep_tracks[k] = keep;
        withheld[k] = withheld_here;
        if k + 1 < epochs_in {
            // A tile that owns points of this epoch is in the store whatever the next epoch
            // brings, and its file depends only on its own records: write it now and hand its
            // blocks to the next epoch, which then reuses memory already mapped (and a budget
            // holds one epoch at a time). Buffer-only tiles wait: they are dropped unless the
            // next epoch owns points there.
            let columns = Columns::from_schema(&info.schema, keep);
            let mut jobs = Vec::new();
            for (home, stager) in stagers.iter_mut().enumerate() {
                let (now, later): (Vec<TileStage>, Vec<TileStage>) =
                    stager.tiles.drain(..).partition(|t| t.core > 0);
                stager.tiles = later;
                jobs.extend(now.into_iter().map(|t| {
                    let job = Job {
                        epoch,
                        id: t.id,
                        stage: Some(t),
                    };
                    (home, job)
                }));
            }
            jobs.sort_by_key(|(_, j)| (j.id.iy, j.id.ix));
            let written = finalise_all(tmp, grid, |_| columns, jobs, progress)?;
            for (home, _, f) in written {
                stagers[home].free.extend(f.blocks);
                repeated[0] += f.repeated;
                early.insert(f.entry.id, f.entry);
            }
        }
        infos.push((source, info, count));
    }
    let spilled_bytes = stagers.iter().map(|s| s.spilled_bytes).sum();
    let spill_events = stagers.iter().map(|s| s.spill_events).sum();
    let peak = stagers.iter().map(|s| s.peak_blocks as u64).sum::<u64>() * BLOCK_BYTES as u64;
    let staging_budget =
        stagers.iter().map(|s| s.blocks_max as u64).sum::<u64>() * BLOCK_BYTES as u64;

    // Group the staged tiles; drop those that own nothing in either epoch.
    let mut by_tile: BTreeMap<TileId, [Option<TileStage>; 2]> = BTreeMap::new();
    for id in early.keys() {
        by_tile.insert(*id, [None, None]);
    }
    for stager in &mut stagers {
        for t in stager.tiles.drain(..) {
            let (e, id) = (t.epoch.index(), t.id);
            by_tile.entry(id).or_insert([None, None])[e] = Some(t);
        }
        stager.free.clear();
    }
    drop(stagers);
    let before_n = by_tile.len();
    by_tile.retain(|id, s| early.contains_key(id) || s.iter().flatten().any(|t| t.core > 0));
    let dropped = before_n - by_tile.len();
    let mut order: Vec<TileId> = by_tile.keys().copied().collect();
    morton_order(&mut order);
    let columns: [Columns; 2] = [
        Columns::from_schema(&infos[0].1.schema, keep_tracks[0]),
        Columns::from_schema(&infos[1].1.schema, keep_tracks[1]),
    ];
    // Every (tile, epoch) not written yet, with its place in the per-epoch lists.
    let mut jobs: Vec<(usize, Job)> = Vec::with_capacity(order.len() * 2);
    for (i, id) in order.iter().enumerate() {
        let Some(stages) = by_tile.remove(id) else {
            continue;
        };
        for (e, s) in stages.into_iter().enumerate() {
            if e == 0 && early.contains_key(id) {
                continue;
            }
            jobs.push((
                i,
                Job {
                    epoch: Epoch::ALL[e],
                    id: *id,
                    stage: s,
                },
            ));
        }
    }
    let entries = finalise_all(tmp, grid, |e| columns[e.index()], jobs, progress)?;
    let _ = std::fs::remove_dir_all(tmp.join("spill"));

    // Per-epoch manifests and reports: each epoch's entries in tile order.
    let mut epochs = Vec::new();
    let mut reports = Vec::new();
    let mut warnings = notes;
    let mut per_epoch: [Vec<Option<TileEntry>>; 2] =
        [vec![None; order.len()], vec![None; order.len()]];
    for (i, id) in order.iter().enumerate() {
        per_epoch[0][i] = early.remove(id);
    }
    // The blocks are not needed any more: they go back to the allocator here.
    for (i, epoch, f) in entries {
        repeated[epoch.index()] += f.repeated;
        per_epoch[epoch.index()][i] = Some(f.entry);
    }
    let mut per_epoch: [Vec<TileEntry>; 2] = per_epoch.map(|list| {
        list.into_iter()
            .map(|e| e.expect("one entry per tile"))
            .collect()
    });
    let store_bytes: u64 = per_epoch.iter().flatten().map(|t| t.byte_size).sum();
    // Each tile's box for the camera index: its buffered rectangle, z over both epochs' points.
    let mut boxes = BTreeMap::new();
    for (i, &id) in order.iter().enumerate() {
        let mut z = Aabb::empty();
        for list in &per_epoch {
            if let Some(pb) = list.get(i).and_then(|t| t.point_bounds) {
                z = z.union(&pb);
            }
        }
        if !z.is_empty() {
            let mut b = grid.buffered_bounds(id);
            b.min[2] = z.min[2];
            b.max[2] = z.max[2];
            boxes.insert(id, b);
        }
    }
    let mut total_points = 0;
    for (k, (source, info, count)) in infos.into_iter().enumerate() {
        let epoch = Epoch::ALL[k];
        total_points += count;
        let mut tiles = std::mem::take(&mut per_epoch[k]);
        let bounds = tiles
            .iter()
            .filter_map(|t| t.point_bounds)
            .fold(Aabb::empty(), |a, b| a.union(&b));
        let is_model = info.format.is_colmap();
        let has_poses = model_has_poses(&info.path);
        if is_model && !has_poses {
            warnings.push(format!(
                "the {epoch} model {} has no cameras and images files: the store has no cameras for it",
                info.path.display()
            ));
        }
        // The after cameras move with the warp: their index looks beyond each box by as far.
        let after_boxes: BTreeMap<TileId, Aabb>;
        let epoch_boxes = if epoch == Epoch::After && opts.after_camera_pad_m > 0.0 {
            let pad = opts.after_camera_pad_m / grid.unit_m;
            after_boxes = boxes.iter().map(|(&id, b)| (id, b.grown(pad))).collect();
            &after_boxes
        } else {
            &boxes
        };
        // The epoch's cameras: a trajectory's views, or a COLMAP model's images.
        let views = match traj_views[k].take() {
            Some((cameras, poses)) => Some((cameras, poses, opts.trajectories[k].clone())),
            None if is_model && has_poses => {
                let (cameras, mut poses) = io::colmap::read_cameras_and_poses(&info.path)
                    .map_err(|source| StoreError::Input { epoch, source })?;
                convert_poses(&mut poses, epoch, (reprojected[k].as_ref(), crs), units)?;
                Some((cameras, poses, None))
            }
            None => None,
        };
        let cameras = views
            .map(|v| {
                store_cameras(
                    tmp,
                    epoch,
                    v,
                    grid,
                    epoch_boxes,
                    opts.camera_range_m,
                    &mut tiles,
                )
            })
            .transpose()?
            .map(|c| CamerasEntry {
                sensor_rays: sensors[k].as_ref().map(Sensors::found),
                ..c
            });
        let s = &info.schema;
        let mut dropped_attrs: Vec<String> = Vec::new();
        if s.normal {
            dropped_attrs.push("normal".into());
        }
        if s.gps_time {
            dropped_attrs.push("gps_time".into());
        }
        dropped_attrs.extend(s.extra.iter().map(|(n, _)| n.clone()));
        if count == 0 {
            warnings.push(format!(
                "the {epoch} epoch ({}) has no points",
                source.display()
            ));
        }
        for t in &tiles {
            if let Some(b) = t.point_bounds {
                if b.max[2] - b.min[2] > MAX_Z_EXTENT {
                    warnings.push(format!(
                        "tile {} of the {epoch} epoch spans {:.0} m in z: positions there are coarser than 0.25 mm",
                        t.id,
                        b.max[2] - b.min[2]
                    ));
                }
            }
        }
        let rep = repeated[k];
        if withheld[k] > 0 {
            warnings.push(format!(
                "the {epoch} epoch ({}) has {} withheld points (LAS flag: to be taken as deleted); they are left out{}",
                source.display(),
                withheld[k],
                if withheld[k] == count { ", and no point is left" } else { "" }
            ));
        }
        let kept = count - withheld[k];
        if !is_model && kept > 0 && rep as f64 >= REPEATED_WARN_FRACTION * kept as f64 {
            warnings.push(format!(
                "the {epoch} epoch ({}) repeats {rep} points at exactly the position of another ({:.2}% of its points{}): every copy counts in the comparison (local densities, the stable subset, the mean filter and the fill), so the changes may differ from those of the points taken once; remove the repeats from the input",
                source.display(),
                100.0 * rep as f64 / kept as f64,
                if info.files.len() > 1 { "; input files that overlap do this" } else { "" }
            ));
        }
        reports.push(EpochReport {
            epoch,
            source: source.clone(),
            format: info.format.to_string(),
            input_count: count,
            core_points: tiles.iter().map(|t| t.core_count).sum(),
            buffer_points: tiles.iter().map(|t| t.buffer_count).sum(),
            tiles_with_points: tiles.iter().filter(|t| t.core_count > 0).count(),
            reprojected_from: reprojected[k].as_ref().map(|c| c.to_string()),
            cameras: cameras.as_ref().map_or(0, |c| c.cameras),
            images: cameras.as_ref().map_or(0, |c| c.images),
            trajectory: cameras.as_ref().and_then(|c| c.trajectory.clone()),
            sensor_rays: cameras.as_ref().and_then(|c| c.sensor_rays),
            dropped_attributes: dropped_attrs.clone(),
            bounds: (!bounds.is_empty()).then(|| units.box_to_crs(&bounds)),
            repeated_points: rep,
            withheld_points: withheld[k],
        });
        epochs.push(EpochManifest {
            epoch,
            source,
            files: info.files.clone(),
            format: info.format.to_string(),
            reprojected_from: reprojected[k].as_ref().map(crs_text),
            input_count: count,
            withheld_points: withheld[k],
            columns: columns[k],
            dropped_attributes: dropped_attrs,
            cameras,
            tiles,
        });
    }
    let core = |e: usize, i: usize| epochs[e].tiles[i].core_count;
    let n = order.len();
    let before_only: Vec<TileId> = (0..n)
        .filter(|&i| core(0, i) > 0 && core(1, i) == 0)
        .map(|i| order[i])
        .collect();
    let after_only: Vec<TileId> = (0..n)
        .filter(|&i| core(0, i) == 0 && core(1, i) > 0)
        .map(|i| order[i])
        .collect();
    for (list, which) in [(&before_only, "before"), (&after_only, "after")] {
        if !list.is_empty() {
            let shown: Vec<String> = list.iter().take(8).map(|t| t.to_string()).collect();
            warnings.push(format!(
                "{} tiles have core points in the {which} epoch only: {}{}",
                list.len(),
                shown.join(", "),
                if list.len() > 8 { ", ..." } else { "" }
            ));
        }
    }
    if let (Some(b), Some(a)) = (&reports[0].bounds, &reports[1].bounds) {
        if !b.intersects_xy(a) {
            warnings.push(format!(
                "the epochs do not overlap: before spans x {:.1}..{:.1}, y {:.1}..{:.1}; after spans x {:.1}..{:.1}, \
                 y {:.1}..{:.1} (check their CRSs)",
                b.min[0], b.max[0], b.min[1], b.max[1], a.min[0], a.max[0], a.min[1], a.max[1]
            ));
        }
    }
    if crs.is_none() {
        warnings.push("the inputs have no CRS: the store's coordinates are the inputs' own".into());
    }
    if !units.is_metres() {
        let [h, _, v] = units.metres_per_unit;
        tracing::info!(
            horizontal_m = h,
            vertical_m = v,
            "positions converted to metres for the comparison (the outputs are in the CRS's units)"
        );
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        created_by: format!("citydiff {}", env!("CARGO_PKG_VERSION")),
        crs: crs.map(crs_text),
        crs_name: crs.map(|c| c.to_string()),
        crs_wkt: crs.and_then(source_wkt),
        grid: *grid,
        camera_range_m: opts.camera_range_m,
        after_camera_pad_m: opts.after_camera_pad_m,
        epochs,
        warnings: warnings.clone(),
        metres_per_unit: Some([units.metres_per_unit[0], units.metres_per_unit[2]]),
    };
    let json = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| StoreError::io("serialise the manifest for", tmp, std::io::Error::other(e)))?;
    let mpath = tmp.join(MANIFEST);
    io::write_atomic(&mpath, |w| w.write_all(&json)).map_err(|e| match e {
        io::IoError::Write { path, source } => StoreError::io("write", &path, source),
        other => StoreError::io("write", &mpath, std::io::Error::other(other.to_string())),
    })?;
    let report = IngestReport {
        store: opts.store.clone(),
        crs: crs.map(|c| c.to_string()),
        grid: *grid,
        epochs: reports,
        tiles: n,
        tiles_before_only: before_only.len(),
        tiles_after_only: after_only.len(),
        buffer_only_tiles_dropped: dropped,
        spilled_bytes,
        spill_events,
        staging_budget_bytes: staging_budget,
        peak_staged_bytes: peak,
        store_bytes,
        elapsed_s: 0.0,
        points_per_s: 0.0,
        warnings,
    };
    Ok((report, total_points))
}

/// A CRS as [`Crs::parse`] reads it back: the EPSG code(s) where known, else the WKT, else
/// the PROJ.4 string.
/// The WKT a CRS was read from, where the manifest's `crs` ([`crs_text`]) is its EPSG code
/// and so does not hold it.
fn source_wkt(c: &Crs) -> Option<String> {
    c.epsg.and(c.wkt.clone())
}

pub(crate) fn crs_text(c: &Crs) -> String {
    match (c.epsg, c.vertical_epsg) {
        (Some(h), Some(v)) => format!("EPSG:{h}+{v}"),
        (Some(h), None) => format!("EPSG:{h}"),
        _ => c
            .wkt
            .clone()
            .or_else(|| c.proj4.clone())
            .unwrap_or_else(|| c.to_string()),
    }
}

/// Writes the cameras and poses of an epoch (a COLMAP input's, or a trajectory's virtual
/// views with the trajectory's path), in the store's frame ([`convert_poses`]), for each of `tiles`
/// the images that may see it (`boxes`: each tile's box, see [`super::cameras`]) into the
/// store, recording each file in its tile entry. Holds the compact poses of the epoch (64
/// bytes an image) and four bytes per (image, tile) pair.
#[allow(clippy::too_many_arguments)]
fn store_cameras(
    tmp: &Path,
    epoch: Epoch,
    (cameras, poses, trajectory): (BTreeMap<u32, Camera>, Vec<ImagePose>, Option<PathBuf>),
    grid: &Grid,
    boxes: &BTreeMap<TileId, Aabb>,
    range_m: f64,
    tiles: &mut [TileEntry],
) -> Result<CamerasEntry, StoreError> {
    let ni = poses.len();
    let index = index_images(&cameras, &poses, grid, boxes, range_m);
    let rel = format!("{}/cameras", epoch.dir_name());
    let dir = tmp.join(&rel);
    std::fs::create_dir_all(&dir).map_err(|e| StoreError::io("create", &dir, e))?;
    for t in tiles.iter_mut() {
        let which = index.get(&t.id).map_or(&[][..], |v| v.as_slice());
        let bytes = tile_cameras(&cameras, &poses, which).encode();
        let name = format!("tile_{}_{}.{CAMERAS_EXT}", t.id.ix, t.id.iy);
        let path = dir.join(&name);
        std::fs::write(&path, &bytes).map_err(|e| StoreError::io("write", &path, e))?;
        t.cameras = Some(FileEntry {
            name,
            byte_size: bytes.len() as u64,
            checksum: format::checksum_text(xxh3_64(&bytes)),
        });
    }
    Ok(CamerasEntry {
        dir: rel,
        cameras: cameras.len(),
        images: ni,
        trajectory,
        sensor_rays: None,
    })
}

/// An epoch's poses from its input's frame into the store's: reprojected (`from` -> `to`,
/// where both are given), then to metres, as its points are.
fn convert_poses(
    poses: &mut [ImagePose],
    epoch: Epoch,
    (from, to): (Option<&Crs>, Option<&Crs>),
    units: UnitScale,
) -> Result<(), StoreError> {
    if let (Some(from), Some(to)) = (from, to) {
        reproject_images(poses, from, to).map_err(|e| StoreError::Input {
            epoch,
            source: e.into(),
        })?;
    }
    if !units.is_metres() {
        move_images(poses, |pts| {
            units.all_to_metres(pts);
            Ok::<(), std::convert::Infallible>(())
        })
        .unwrap_or_else(|never| match never {});
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Placing points

/// Reads one epoch on a reader thread and stages its points with one placer per stager
/// (this thread runs the first); returns the count. Every placer sees every chunk and stages
/// the copies that go to its own tiles ([`part_of`]), so each tile gets its records in input
/// order from one thread. Positions are converted to metres (`units`) before they are placed,
/// and, with `sensors`, given their tracks; `schema` is the chunks' columns then.
fn stream_epoch(
    reader: Box<dyn PointReader>,
    epoch: Epoch,
    (grid, units): (&Grid, UnitScale),
    (schema, sensors): (&Schema, Option<&Sensors>),
    stagers: &mut [Stager],
    chunk_points: usize,
    progress: &(dyn Fn(&IngestProgress) + Sync),
) -> Result<(u64, u64), StoreError> {
    let total = reader.info().point_count;
    // A COLMAP model without camera files has its own track column (whose ids name no
    // view): the sensors' tracks replace it in place.
    let reader_has_tracks = reader.info().schema.track_images;
    // LAS or LAZ, or a folder or glob of them (files of one cloud share their columns).
    let is_las = |f: io::Format| matches!(f, io::Format::Las | io::Format::Laz);
    let las_flags = match reader.info().format {
        io::Format::Multi => reader
            .info()
            .files
            .iter()
            .all(|f| io::detect_format(f).is_ok_and(is_las)),
        f => is_las(f),
    };
    let path = reader.info().path.clone();
    let parts = stagers.len();
    std::thread::scope(|s| -> Result<(u64, u64), StoreError> {
        // Bounded both ways: each placer's queue holds one chunk, and chunks are recycled.
        type Msg = Result<Arc<Chunk>, StoreError>;
        let (txs, rxs): (Vec<_>, Vec<_>) = (0..parts)
            .map(|_| crossbeam::channel::bounded::<Msg>(1))
            .unzip();
        // Chunks come back for reuse from whichever placer lets go of them last (so their
        // buffers, several MiB each, are not freed and faulted in again for every chunk).
        let (back_tx, back_rx) = crossbeam::channel::bounded::<Chunk>(2 * parts + 2);
        let (schema_r, path_r) = (schema, &path);
        s.spawn(move || {
            let mut reader = reader;
            let mut first_index = 0u64;
            loop {
                // A recycled chunk, once every placer has let go of it.
                let mut buf: Chunk = back_rx.try_recv().unwrap_or_default();
                // The sensors' tracks are not the reader's column: kept aside for reuse.
                let spare = match sensors {
                    Some(_) if !reader_has_tracks => buf.cloud.track_images.take(),
                    _ => None,
                };
                let read = reader
                    .read_chunk(&mut buf.cloud, chunk_points)
                    .map_err(|source| StoreError::Input { epoch, source })
                    .and_then(|n| {
                        units.all_to_metres(&mut buf.cloud.xyz);
                        if let Some(s) = sensors {
                            s.tag(&mut buf.cloud, spare.unwrap_or_default());
                        }
                        buf.place(grid, epoch, schema_r, path_r, first_index, las_flags)?;
                        Ok(n)
                    });
                match read {
                    Ok(0) => break,
                    Ok(n) => {
                        first_index += n as u64;
                        let chunk = Arc::new(buf);
                        if txs.iter().any(|tx| tx.send(Ok(chunk.clone())).is_err()) {
                            break;
                        }
                    }
                    Err(e) => {
                        if let Some(tx) = txs.first() {
                            let _ = tx.send(Err(e));
                        }
                        break;
                    }
                }
            }
        });
        let mut rxs = rxs.into_iter();
        let rx0 = rxs.next();
        let (first, rest) = stagers.split_at_mut(1);
        let mut handles = Vec::new();
        for (k, (stager, rx)) in rest.iter_mut().zip(rxs).enumerate() {
            let back = back_tx.clone();
            handles.push(s.spawn(move || -> Result<(), StoreError> {
                let mut placer = Placer::new(epoch, grid, k + 1, parts);
                for msg in rx.iter() {
                    let Ok(chunk) = msg else { break };
                    placer.place_chunk(&chunk, stager)?;
                    if let Some(c) = Arc::into_inner(chunk) {
                        let _ = back.try_send(c);
                    }
                }
                Ok(())
            }));
        }
        let mut placer = Placer::new(epoch, grid, 0, parts);
        let mut count = 0u64;
        let mut withheld = 0u64;
        let mut result = Ok(());
        if let (Some(stager), Some(rx)) = (first.first_mut(), rx0) {
            for msg in rx.iter() {
                let chunk = match msg {
                    Ok(c) => c,
                    Err(e) => {
                        result = Err(e);
                        break;
                    }
                };
                if let Err(e) = placer.place_chunk(&chunk, stager) {
                    result = Err(e);
                    break;
                }
                count += chunk.cloud.len() as u64;
                withheld += chunk.withheld.iter().filter(|&&w| w).count() as u64;
                progress(&IngestProgress::Reading {
                    epoch,
                    points: count,
                    total,
                });
                if let Some(c) = Arc::into_inner(chunk) {
                    let _ = back_tx.try_send(c);
                }
            }
        }
        // Closing this placer's queue stops the reader, which closes the others'.
        drop(placer);
        for h in handles {
            let r = h.join().unwrap_or_else(|_| {
                Err(StoreError::io(
                    "stage",
                    &path,
                    std::io::Error::other("a placer thread panicked"),
                ))
            });
            if result.is_ok() {
                result = r;
            }
        }
        result.map(|()| (count, withheld))
    })
}

/// A chunk of points with their placements, computed once on the reader thread.
#[derive(Default)]
struct Chunk {
    cloud: Cloud,
    codes: Vec<PlacementCode>,
    /// Per point, whether it is withheld (a LAS flag: to be taken as deleted) and left out;
    /// empty when the input has no such flag.
    withheld: Vec<bool>,
}

impl Chunk {
    /// Checks the chunk's columns and places its points.
    #[allow(clippy::too_many_arguments)]
    fn place(
        &mut self,
        grid: &Grid,
        epoch: Epoch,
        schema: &Schema,
        path: &Path,
        first_index: u64,
        las_flags: bool,
    ) -> Result<(), StoreError> {
        let bad = |msg: String| StoreError::Input {
            epoch,
            source: io::IoError::Mismatch {
                path: path.to_path_buf(),
                msg,
            },
        };
        let c = &self.cloud;
        if c.schema() != *schema || !c.is_consistent() {
            return Err(bad("a chunk's columns differ from the header's".into()));
        }
        if c.len() >= 1 << 28 {
            return Err(bad(format!("a chunk of {} points is too large", c.len())));
        }
        self.codes.clear();
        self.codes.reserve(c.len());
        self.withheld.clear();
        // The LAS reader's flags only: a column of another format may share the name.
        if let Some(f) = c
            .extra_field(crate::io::las::FLAG_FIELDS[0].0)
            .filter(|_| las_flags)
        {
            self.withheld.extend(
                f.values
                    .iter()
                    .map(|&v| v as u8 & crate::io::las::WITHHELD_FLAG != 0),
            );
        }
        for (i, (p, &id)) in c.xyz.iter().zip(&c.point_id).enumerate() {
            let refuse = |msg: String| StoreError::Input {
                epoch,
                source: io::IoError::Parse {
                    path: path.to_path_buf(),
                    at: io::Location::Field(format!("point {}", first_index + i as u64)),
                    msg,
                },
            };
            let code = grid
                .place_code(p[0], p[1])
                .map_err(|e| refuse(e.to_string()))?;
            // x and y are bounded by the grid's index; z by this (a corrupt value, where
            // the store's 32-bit offsets would turn it into infinity).
            if !(p[2].abs() <= MAX_ABS_Z) {
                return Err(refuse(format!(
                    "z {:.3e} lies beyond ±{MAX_ABS_Z:e} m: no point of a city does",
                    p[2]
                )));
            }
            // The outputs carry 32-bit point ids (changes.ply's public layout, the registered
            // cloud): a larger one (COLMAP's ids are 64-bit) is refused here, not at stitch.
            if id > u64::from(u32::MAX) {
                return Err(refuse(format!(
                    "point id {id} is beyond the 32-bit point ids (at most {}) of citydiff's \
                     outputs",
                    u32::MAX
                )));
            }
            self.codes.push(code);
        }
        Ok(())
    }
}

/// Which placer stages tile `t`: a checkerboard for two placers.
#[inline]
fn part_of(t: TileId, parts: usize) -> usize {
    let k = i64::from(t.ix) + 7 * i64::from(t.iy);
    if parts.is_power_of_two() {
        // The same as rem_euclid, without a division per copy.
        (k & (parts as i64 - 1)) as usize
    } else {
        k.rem_euclid(parts as i64) as usize
    }
}

/// Points placed at once: their columns (about 40 bytes a point) stay in the L2 cache while
/// their records are gathered tile by tile.
const SUB_CHUNK: usize = 16 << 10;
/// A point of a sub-chunk with a copy for this placer, gathered from the chunk's columns in
/// input order (a sequential read the hardware prefetches) with its position already on the
/// store's position grid, so that the tile-by-tile gather of pass 3 reads this core's cache
/// rather than the lines the reader thread wrote, and buffer copies are not snapped again.
#[derive(Clone, Copy, Default)]
struct Proto {
    xyz: [f64; 3],
    point_id: u64,
    track_images: [u32; TRACK_SAMPLE],
    track: u32,
    intensity: u16,
    color: [u8; 3],
    class: u8,
}

/// Side of a lookup block, tiles (a power of two).
const LOOKUP_SIDE: i32 = 64;
const NO_SLOT: u32 = u32::MAX;

/// Tile -> stager slot for one epoch: dense 64 x 64 blocks of slots, found through a small
/// direct-mapped cache in front of a map, so that a lookup is two indexings in the common
/// case whatever the input order.
struct Lookup {
    blocks: Vec<Box<[u32]>>,
    index: HashMap<(i32, i32), usize>,
    cache: [((i32, i32), usize); LOOKUP_CACHE],
}

/// Entries of the block cache of [`Lookup`] (a power of two).
const LOOKUP_CACHE: usize = 16;

impl Lookup {
    fn new() -> Self {
        Lookup {
            blocks: Vec::new(),
            index: HashMap::new(),
            cache: [((i32::MIN, i32::MIN), usize::MAX); LOOKUP_CACHE],
        }
    }

    /// The slot of tile `id`: two indexings when its block is in the cache and the tile has
    /// a slot already, [`Lookup::slot_slow`] otherwise.
    #[inline(always)]
    fn slot(&mut self, id: TileId, epoch: Epoch, grid: &Grid, stager: &mut Stager) -> u32 {
        let key = (id.ix >> 6, id.iy >> 6);
        let c = Self::cache_line(key);
        if self.cache[c].0 == key {
            let s = self.blocks[self.cache[c].1][Self::at(id)];
            if s != NO_SLOT {
                return s;
            }
        }
        self.slot_slow(id, epoch, grid, stager)
    }

    #[inline(always)]
    fn cache_line(key: (i32, i32)) -> usize {
        (key.0 as usize ^ (key.1 as usize).wrapping_mul(5)) & (LOOKUP_CACHE - 1)
    }

    #[inline(always)]
    fn at(id: TileId) -> usize {
        ((id.iy & (LOOKUP_SIDE - 1)) * LOOKUP_SIDE + (id.ix & (LOOKUP_SIDE - 1))) as usize
    }

    #[cold]
    #[inline(never)]
    fn slot_slow(&mut self, id: TileId, epoch: Epoch, grid: &Grid, stager: &mut Stager) -> u32 {
        let key = (id.ix >> 6, id.iy >> 6);
        let c = Self::cache_line(key);
        let b = if self.cache[c].0 == key {
            self.cache[c].1
        } else {
            let n = self.blocks.len();
            let b = *self.index.entry(key).or_insert(n);
            if b == n {
                self.blocks
                    .push(vec![NO_SLOT; (LOOKUP_SIDE * LOOKUP_SIDE) as usize].into_boxed_slice());
            }
            self.cache[c] = (key, b);
            b
        };
        let at = Self::at(id);
        let s = self.blocks[b][at];
        if s != NO_SLOT {
            return s;
        }
        let s = stager.new_slot(epoch, id, grid);
        self.blocks[b][at] = s;
        s
    }
}

/// Places the points of one epoch.
struct Placer<'a> {
    epoch: Epoch,
    grid: &'a Grid,
    lookup: Lookup,
    /// This placer stages the tiles with `part_of(tile, parts) == part`.
    part: usize,
    parts: usize,
    /// Per copy of the chunk: its tile slot, and `point index << 4 | membership code`.
    copy_slot: Vec<u32>,
    copy_key: Vec<u32>,
    /// Copies per slot in this chunk (indexed by slot; zero between chunks).
    counts: Vec<u32>,
    /// Slots with copies in this chunk, and where their run starts in `sorted`.
    touched: Vec<(u32, u32)>,
    /// The chunk's copy keys grouped by slot, input order within a slot.
    sorted: Vec<u32>,
    /// The sub-chunk's points with a copy here; copy keys index this.
    protos: Vec<Proto>,
}

impl<'a> Placer<'a> {
    fn new(epoch: Epoch, grid: &'a Grid, part: usize, parts: usize) -> Self {
        Placer {
            epoch,
            grid,
            lookup: Lookup::new(),
            part,
            parts,
            copy_slot: Vec::new(),
            copy_key: Vec::new(),
            counts: Vec::new(),
            touched: Vec::new(),
            sorted: Vec::new(),
            protos: Vec::new(),
        }
    }

    fn place_chunk(&mut self, chunk: &Chunk, stager: &mut Stager) -> Result<(), StoreError> {
        // In sub-chunks whose columns stay in the cache while pass 3 gathers from them.
        let n = chunk.cloud.len().min(chunk.codes.len());
        let mut lo = 0;
        while lo < n {
            let hi = (lo + SUB_CHUNK).min(n);
            self.place_range(chunk, lo..hi, stager)?;
            lo = hi;
        }
        Ok(())
    }

    fn place_range(
        &mut self,
        chunk: &Chunk,
        range: std::ops::Range<usize>,
        stager: &mut Stager,
    ) -> Result<(), StoreError> {
        // Pass 1: where each point goes (this placer's tiles only), and the points that go
        // somewhere here, snapped ([`Proto`]).
        self.copy_slot.clear();
        self.copy_key.clear();
        self.protos.clear();
        let cloud = &chunk.cloud;
        let (color, track) = (cloud.color.as_deref(), cloud.track_len.as_deref());
        let images = cloud.track_images.as_deref();
        let (intensity, class) = (cloud.intensity.as_deref(), cloud.classification.as_deref());
        let snap = Snap::new(stager.steps_per_unit);
        for i in range {
            if chunk.withheld.get(i) == Some(&true) {
                continue;
            }
            let placement = chunk.codes[i].expand();
            let owner = placement.owner;
            let key = (self.protos.len() as u32) << 4;
            let copies = self.copy_key.len();
            if part_of(owner, self.parts) == self.part {
                self.copy_slot
                    .push(self.lookup.slot(owner, self.epoch, self.grid, stager));
                self.copy_key.push(key | u32::from(Membership::CORE_CODE));
            }
            for &n in placement.neighbours() {
                if part_of(n, self.parts) != self.part {
                    continue;
                }
                let code = Membership::Buffer {
                    owner_dx: (owner.ix - n.ix) as i8,
                    owner_dy: (owner.iy - n.iy) as i8,
                }
                .code();
                self.copy_slot
                    .push(self.lookup.slot(n, self.epoch, self.grid, stager));
                self.copy_key.push(key | u32::from(code));
            }
            if self.copy_key.len() > copies {
                let p = cloud.xyz[i];
                self.protos.push(Proto {
                    xyz: [snap.apply(p[0]), snap.apply(p[1]), snap.apply(p[2])],
                    point_id: cloud.point_id[i],
                    track_images: images.map_or([NO_IMAGE; TRACK_SAMPLE], |v| v[i]),
                    track: track.map_or(0, |v| v[i]),
                    intensity: intensity.map_or(0, |v| v[i]),
                    color: color.map_or([0; 3], |v| v[i]),
                    class: class.map_or(0, |v| v[i]),
                });
            }
        }
        // Pass 2: group the copies by tile (a counting sort of small keys), so that pass 3
        // writes each tile's records sequentially instead of scattering them.
        if self.counts.len() < stager.tiles.len() {
            self.counts.resize(stager.tiles.len(), 0);
        }
        self.touched.clear();
        for &slot in &self.copy_slot {
            let c = &mut self.counts[slot as usize];
            if *c == 0 {
                self.touched.push((slot, 0));
            }
            *c += 1;
        }
        let mut at = 0u32;
        for t in self.touched.iter_mut() {
            t.1 = at;
            at += std::mem::replace(&mut self.counts[t.0 as usize], at);
        }
        self.sorted.clear();
        self.sorted.resize(self.copy_key.len(), 0);
        for (&slot, &key) in self.copy_slot.iter().zip(&self.copy_key) {
            let c = &mut self.counts[slot as usize];
            self.sorted[*c as usize] = key;
            *c += 1;
        }
        // Pass 3: each tile's records, built from the chunk's columns.
        for &(slot, start) in &self.touched {
            let end = self.counts[slot as usize];
            self.counts[slot as usize] = 0;
            stager.push_run(
                slot,
                &self.sorted[start as usize..end as usize],
                &self.protos,
            )?;
        }
        Ok(())
    }
}

/// The staged records of one tile of one epoch.
struct TileStage {
    epoch: Epoch,
    id: TileId,
    /// The core's min corner, the x, y origin of local positions.
    origin: [f64; 2],
    /// The block being filled.
    cur: Vec<u8>,
    /// Full blocks, oldest first.
    blocks: Vec<Vec<u8>>,
    /// Bytes already in the spill file.
    spilled: u64,
    core: u64,
    buffer: u64,
    /// Lowest z, the z origin of local positions.
    zmin: f64,
}

impl TileStage {
    fn spill_path(&self, dir: &Path) -> PathBuf {
        dir.join(format!(
            "{}_{}_{}.spill",
            self.epoch.dir_name(),
            self.id.ix,
            self.id.iy
        ))
    }
}

/// The block pool and every tile's staged records.
struct Stager {
    /// The position grid of every tile ([`quantise`]).
    steps_per_unit: f64,
    tiles: Vec<TileStage>,
    free: Vec<Vec<u8>>,
    blocks_live: usize,
    blocks_max: usize,
    peak_blocks: usize,
    spill_dir: PathBuf,
    spilled_bytes: u64,
    spill_events: u64,
}

impl Stager {
    fn new(staging_bytes: u64, spill_dir: PathBuf, steps_per_unit: f64) -> Self {
        Stager {
            steps_per_unit,
            tiles: Vec::new(),
            free: Vec::new(),
            blocks_live: 0,
            blocks_max: (staging_bytes / BLOCK_BYTES as u64).max(4) as usize,
            peak_blocks: 0,
            spill_dir,
            spilled_bytes: 0,
            spill_events: 0,
        }
    }

    fn new_slot(&mut self, epoch: Epoch, id: TileId, grid: &Grid) -> u32 {
        let s = self.tiles.len() as u32;
        self.tiles.push(TileStage {
            epoch,
            id,
            origin: grid.core_min(id).map(|v| quantise(v, self.steps_per_unit)),
            cur: Vec::new(),
            blocks: Vec::new(),
            spilled: 0,
            core: 0,
            buffer: 0,
            zmin: f64::INFINITY,
        });
        s
    }

    /// Appends the records of the points `keys` (`index << 4 | membership code`) of `protos`
    /// to tile `slot`.
    fn push_run(&mut self, slot: u32, keys: &[u32], protos: &[Proto]) -> Result<(), StoreError> {
        let mut keys = keys;
        while !keys.is_empty() {
            let t = &mut self.tiles[slot as usize];
            let room = (t.cur.capacity() - t.cur.len()) / REC;
            if room == 0 {
                let block = self.take_block()?;
                let t = &mut self.tiles[slot as usize];
                let full = std::mem::replace(&mut t.cur, block);
                if full.capacity() > 0 {
                    t.blocks.push(full);
                }
                continue;
            }
            let k = room.min(keys.len());
            let (run, rest) = keys.split_at(k);
            keys = rest;
            let [ox, oy] = t.origin;
            let mut zmin = t.zmin;
            let mut core = 0u64;
            for &key in run {
                let p = &protos[(key >> 4) as usize];
                let code = (key & 15) as u8;
                // Built on the stack and appended whole (the block has room for it).
                let mut r = [0u8; REC];
                r[0..4].copy_from_slice(&((p.xyz[0] - ox) as f32).to_le_bytes());
                r[4..8].copy_from_slice(&((p.xyz[1] - oy) as f32).to_le_bytes());
                r[8..16].copy_from_slice(&p.xyz[2].to_le_bytes());
                r[16..24].copy_from_slice(&p.point_id.to_le_bytes());
                r[24..28].copy_from_slice(&p.track.to_le_bytes());
                r[28..30].copy_from_slice(&p.intensity.to_le_bytes());
                r[30..33].copy_from_slice(&p.color);
                r[33] = p.class;
                r[34] = code;
                for (k, id) in p.track_images.iter().enumerate() {
                    r[36 + 4 * k..40 + 4 * k].copy_from_slice(&id.to_le_bytes());
                }
                t.cur.extend_from_slice(&r);
                zmin = zmin.min(p.xyz[2]);
                core += u64::from(code == Membership::CORE_CODE);
            }
            t.zmin = zmin;
            t.core += core;
            t.buffer += k as u64 - core;
        }
        Ok(())
    }

    fn take_block(&mut self) -> Result<Vec<u8>, StoreError> {
        if let Some(b) = self.free.pop() {
            return Ok(b);
        }
        if self.blocks_live < self.blocks_max {
            self.blocks_live += 1;
            self.peak_blocks = self.peak_blocks.max(self.blocks_live);
            return Ok(Vec::with_capacity(BLOCK_BYTES));
        }
        self.spill()?;
        self.free.pop().ok_or_else(|| {
            StoreError::io(
                "spill into",
                &self.spill_dir,
                std::io::Error::other("no staging block could be freed"),
            )
        })
    }

    /// Appends the blocks of the tiles holding the most blocks to their spill files until a
    /// quarter of the pool is free.
    fn spill(&mut self) -> Result<(), StoreError> {
        self.spill_events += 1;
        let held = |t: &TileStage| t.blocks.len() + usize::from(t.cur.capacity() > 0);
        let mut order: Vec<usize> = (0..self.tiles.len())
            .filter(|&i| held(&self.tiles[i]) > 0)
            .collect();
        order.sort_by_key(|&i| (std::cmp::Reverse(held(&self.tiles[i])), i));
        let want = (self.blocks_max / 4).max(1);
        for i in order {
            if self.free.len() >= want {
                break;
            }
            let t = &mut self.tiles[i];
            let path = t.spill_path(&self.spill_dir);
            let mut f = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(|e| StoreError::io("open the spill file", &path, e))?;
            let cur = std::mem::take(&mut t.cur);
            for mut b in t.blocks.drain(..).chain(std::iter::once(cur)) {
                if b.capacity() == 0 {
                    continue;
                }
                f.write_all(&b)
                    .map_err(|e| StoreError::io("write the spill file", &path, e))?;
                t.spilled += b.len() as u64;
                self.spilled_bytes += b.len() as u64;
                b.clear();
                self.free.push(b);
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// Finalising tiles

/// One tile file to write; `stage` is `None` for an epoch without points there.
struct Job {
    epoch: Epoch,
    id: TileId,
    stage: Option<TileStage>,
}

/// Per-thread buffers of the finalise pass.
struct Scratch {
    /// Per column, core part then buffer part: bytes waiting to be written.
    out: Vec<Vec<u8>>,
    /// A hash of each core point's position (8 bytes a point of the tile), for
    /// [`repeated_positions`].
    positions: Vec<u64>,
}

impl Scratch {
    fn new() -> Self {
        Scratch {
            out: (0..2 * format::COLUMNS)
                .map(|_| Vec::with_capacity(FINALISE_FLUSH_BYTES + 16))
                .collect(),
            positions: Vec::new(),
        }
    }
}

/// How many of the points whose position hashes are `hashes` repeat an earlier one: the
/// copies beyond the first of each position (a 64-bit hash: a collision among a tile's
/// points is about as likely as one in 10^7 tiles of a million points).
fn repeated_positions(hashes: &mut [u64]) -> u64 {
    hashes.sort_unstable();
    hashes.windows(2).filter(|w| w[0] == w[1]).count() as u64
}

/// A column part being written: where the next bytes go, and the hash so far.
struct Part {
    at: u64,
    hash: Xxh3,
}

fn write_at(file: &File, buf: &[u8], at: u64) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        std::os::unix::fs::FileExt::write_all_at(file, buf, at)
    }
    #[cfg(not(unix))]
    {
        use std::io::Seek;
        let mut f = file;
        f.seek(std::io::SeekFrom::Start(at))?;
        f.write_all(buf)
    }
}

/// Finalises `jobs` on the rayon pool (each tagged with a `T` that comes back with its
/// entry, its epoch and its emptied blocks), reporting each one done; `columns` gives an
/// epoch's columns.
#[allow(clippy::type_complexity)]
fn finalise_all<T: Send>(
    tmp: &Path,
    grid: &Grid,
    columns: impl Fn(Epoch) -> Columns + Sync,
    jobs: Vec<(T, Job)>,
    progress: &(dyn Fn(&IngestProgress) + Sync),
) -> Result<Vec<(T, Epoch, Finalised)>, StoreError> {
    let total = jobs.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    jobs.into_par_iter()
        .map_init(Scratch::new, |scratch, (tag, job)| {
            let epoch = job.epoch;
            let f = finalise_tile(tmp, grid, columns(epoch), job, scratch)?;
            let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(&IngestProgress::Finalised { done: d, total });
            Ok((tag, epoch, f))
        })
        .collect()
}

/// A tile file written.
struct Finalised {
    entry: TileEntry,
    /// The tile's staging blocks, emptied, for the caller to reuse or drop.
    blocks: Vec<Vec<u8>>,
    /// Core points at exactly the position of another core point of the tile.
    repeated: u64,
}

fn finalise_tile(
    tmp: &Path,
    grid: &Grid,
    columns: Columns,
    job: Job,
    scratch: &mut Scratch,
) -> Result<Finalised, StoreError> {
    let Job { epoch, id, stage } = job;
    let (core, buffer, zmin) = stage
        .as_ref()
        .map_or((0, 0, 0.0), |s| (s.core, s.buffer, s.zmin));
    let n = core + buffer;
    let z0 = if n > 0 { zmin.floor() } else { 0.0 };
    let [ox, oy] = grid.core_min(id);
    let name = tile_file_name(id);
    let path = tmp.join(epoch.dir_name()).join(&name);
    let werr = |e| StoreError::io("write the tile file", &path, e);
    let (slots, file_len) = layout(n, columns).ok_or_else(|| {
        werr(std::io::Error::other(format!(
            "{n} points overflow the tile layout"
        )))
    })?;
    let file = File::create(&path).map_err(werr)?;
    file.set_len(file_len).map_err(werr)?;
    let mut parts: Vec<Part> = Vec::with_capacity(2 * format::COLUMNS);
    for col in Column::ALL {
        let (off, _) = slots[col as usize];
        parts.push(Part {
            at: off,
            hash: Xxh3::new(),
        });
        parts.push(Part {
            at: off + core * col.width(),
            hash: Xxh3::new(),
        });
    }
    for o in scratch.out.iter_mut() {
        o.clear();
    }
    let positions = &mut scratch.positions;
    positions.clear();
    let present: [bool; format::COLUMNS] = Column::ALL.map(|c| columns.has(c));
    let flush = |k: usize, out: &mut Vec<u8>, parts: &mut [Part]| -> std::io::Result<()> {
        if !out.is_empty() {
            write_at(&file, out, parts[k].at)?;
            parts[k].hash.update(out);
            parts[k].at += out.len() as u64;
            out.clear();
        }
        Ok(())
    };
    // Local x, y min/max and z min/max of the tile's points.
    let mut lo = [f32::INFINITY, f32::INFINITY];
    let mut hi = [f32::NEG_INFINITY, f32::NEG_INFINITY];
    let mut zr = [f64::INFINITY, f64::NEG_INFINITY];
    let mut emit = |recs: &[u8], out: &mut [Vec<u8>], parts: &mut [Part]| -> std::io::Result<()> {
        for r in recs.chunks_exact(REC) {
            let k = usize::from(r[34] != Membership::CORE_CODE);
            if k == 0 {
                // The tile-local x and y and the z: equal for points at the same position.
                positions.push(xxhash_rust::xxh3::xxh3_64(&r[0..16]));
            }
            let x = f32::from_le_bytes([r[0], r[1], r[2], r[3]]);
            let y = f32::from_le_bytes([r[4], r[5], r[6], r[7]]);
            let z = f64::from_le_bytes([r[8], r[9], r[10], r[11], r[12], r[13], r[14], r[15]]);
            lo = [lo[0].min(x), lo[1].min(y)];
            hi = [hi[0].max(x), hi[1].max(y)];
            zr = [zr[0].min(z), zr[1].max(z)];
            let pos = &mut out[k];
            pos.extend_from_slice(&r[0..8]);
            pos.extend_from_slice(&((z - z0) as f32).to_le_bytes());
            out[2 + k].extend_from_slice(&r[16..24]);
            out[4 + k].push(r[34]);
            if present[3] {
                out[6 + k].extend_from_slice(&r[30..33]);
            }
            if present[4] {
                out[8 + k].extend_from_slice(&r[24..28]);
            }
            if present[5] {
                out[10 + k].extend_from_slice(&r[28..30]);
            }
            if present[6] {
                out[12 + k].push(r[33]);
            }
            if present[7] {
                out[14 + k].extend_from_slice(&r[36..52]);
            }
        }
        for (k, o) in out.iter_mut().enumerate() {
            if o.len() >= FINALISE_FLUSH_BYTES {
                flush(k, o, parts)?;
            }
        }
        Ok(())
    };
    if let Some(stage) = &stage {
        if stage.spilled > 0 {
            let sp = stage.spill_path(&tmp.join("spill"));
            let f = File::open(&sp).map_err(|e| StoreError::io("read the spill file", &sp, e))?;
            // Windows of whole records and whole pages, mapped rather than copied.
            let mut at = 0u64;
            while at < stage.spilled {
                let len = (stage.spilled - at).min(SPILL_WINDOW_BYTES) as usize;
                let window = super::mmap::map_window(&f, &sp, at, len)
                    .map_err(|e| StoreError::io("map the spill file", &sp, e))?;
                emit(&window, &mut scratch.out, &mut parts).map_err(werr)?;
                at += len as u64;
            }
            drop(f);
            let _ = std::fs::remove_file(&sp);
        }
        for b in stage.blocks.iter().chain(std::iter::once(&stage.cur)) {
            emit(b, &mut scratch.out, &mut parts).map_err(werr)?;
        }
    }
    // The tile's blocks, emptied, for the caller to reuse or drop.
    let blocks: Vec<Vec<u8>> = stage
        .map(|s| {
            s.blocks
                .into_iter()
                .chain(std::iter::once(s.cur))
                .filter(|b| b.capacity() > 0)
                .map(|mut b| {
                    b.clear();
                    b
                })
                .collect()
        })
        .unwrap_or_default();
    for (k, out) in scratch.out.iter_mut().enumerate() {
        flush(k, out, &mut parts).map_err(werr)?;
    }
    let mut digests = [0u64; format::COLUMNS];
    for (c, d) in digests.iter_mut().enumerate() {
        if present[c] {
            *d = column_digest(parts[2 * c].hash.digest(), parts[2 * c + 1].hash.digest());
        }
    }
    let header = Header {
        version: FORMAT_VERSION,
        epoch: epoch.index() as u8,
        columns,
        ix: id.ix,
        iy: id.iy,
        points: n,
        core_points: core,
        origin: [ox, oy, z0],
        slots,
        digests,
    };
    let head = header.encode();
    write_at(&file, &head, 0).map_err(werr)?;
    let bounds = Aabb {
        min: [ox + f64::from(lo[0]), oy + f64::from(lo[1]), zr[0]],
        max: [ox + f64::from(hi[0]), oy + f64::from(hi[1]), zr[1]],
    };
    let (zmin, zmax) = if n > 0 { (zr[0], zr[1]) } else { (0.0, 0.0) };
    let with_z = |mut b: Aabb| {
        b.min[2] = zmin;
        b.max[2] = zmax;
        b
    };
    let entry = TileEntry {
        id,
        core_count: core,
        buffer_count: buffer,
        core_bounds: with_z(grid.core_bounds(id)),
        buffered_bounds: with_z(grid.buffered_bounds(id)),
        point_bounds: (n > 0).then_some(bounds),
        file: name,
        byte_size: file_len,
        checksum: format::checksum_text(Header::checksum(&head)),
        cameras: None,
    };
    let repeated = repeated_positions(positions);
    Ok(Finalised {
        entry,
        blocks,
        repeated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Values where rounding is easy to get wrong: halves, the largest double below a half,
    /// signed zeros, the 2^52 / 2^53 boundaries, NaN and infinities.
    #[test]
    fn round_half_away_is_round() {
        let half_below = 0.5 - f64::EPSILON / 4.0;
        let mut vals = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            half_below,
            -half_below,
            1.0 - f64::EPSILON / 2.0,
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            4_503_599_627_370_496.0,
            9_007_199_254_740_993.0,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
        ];
        for k in -2000..2000 {
            vals.push(f64::from(k) / 8.0);
            vals.push(f64::from(k) * 0.1 + 1e-9);
        }
        for v in vals {
            assert_eq!(round_half_away(v).to_bits(), v.round().to_bits(), "{v:e}");
        }
        assert!(round_half_away(f64::NAN).is_nan());
    }

    proptest! {
        #[test]
        fn round_half_away_matches_std(bits in any::<u64>()) {
            let v = f64::from_bits(bits);
            prop_assume!(!v.is_nan());
            prop_assert_eq!(round_half_away(v).to_bits(), v.round().to_bits());
        }

        #[test]
        fn round_half_away_matches_std_at_utm_scale(v in -1e8f64..1e8, q in 1.0f64..200_000.0) {
            let t = v * q;
            prop_assert_eq!(round_half_away(t).to_bits(), t.round().to_bits());
        }

        #[test]
        fn part_of_is_rem_euclid(ix in -100_000i32..100_000, iy in -100_000i32..100_000, parts in 1usize..=4) {
            let t = TileId::new(ix, iy);
            let want = (i64::from(ix) + 7 * i64::from(iy)).rem_euclid(parts as i64) as usize;
            prop_assert_eq!(part_of(t, parts), want);
        }
    }
}
