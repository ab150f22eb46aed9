//! The synthetic city: two SfM traversals of a city months apart, with known changes and a
//! known misalignment, for testing every later stage (`citydiff synth`).
//!
//! The paper's own datasets are not available, so [`generate`] imitates them (sections III
//! and V of Yew & Lee): a street-grid city (`scene`), two drives of a vehicle with a left
//! and a right wide-angle camera taking an image every 0.6 m (`traverse`), SfM-like sparse
//! points with tracks, occlusion, depth-dependent noise and independent sampling per epoch
//! (`sfm`, ray cast against `grid`), changes at the paper's scales (buildings demolished
//! and built, cranes put up and taken down, vehicles moved, removed and added, barriers
//! placed and removed, trees planted and cut), a smooth misalignment of the after epoch
//! ([`DriftField`], [`drift`]), and ground-truth change masks for a sample of image pairs
//! (`masks`). Every random choice comes from per-item seeded streams (`rng`), so a seed
//! gives identical bytes whatever the thread count.
//!
//! # Output (`DIR`), the contract with `citydiff eval`
//!
//! - `before/`, `after/`: COLMAP sparse models (`.bin`, or `.txt` with
//!   [`ModelFormat::Text`]) and `crs.txt` (`EPSG:32648`, UTM 48N; coordinates around
//!   easting 370 000 m, northing 143 000 m). The after model is drifted, points and cameras
//!   together.
//! - `truth/points_before.csv`, `truth/points_after.csv`:
//!   `point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen`, one row per
//!   `POINT3D_ID`, sorted. `changed` is 1 for points on an object of that epoch only;
//!   `true_*` is the stored position with the drift removed (noise kept); `other_seen` is 0
//!   for a changed point whose place the other traversal never looked at (module `observe`).
//! - `truth/objects.json`: every object with id, kind, epochs (`both`/`before`/`after`),
//!   changed flag, change (`demolished`, `built`, `removed`, `added`, `moved_from`,
//!   `moved_to`, `planted`, `cut`, `placed`, `put_up`, `taken_down`, or `none`) and world
//!   bounds (true frame).
//! - `truth/drift.json`: the [`DriftField`] (`after = true + displacement(true)`).
//! - `truth/masks/pairs.json` and `truth/masks/pair_NNN_{before,after}.png`: 8-bit grey change
//!   masks (255 changed) at camera resolution, rendered from the true poses (mask paths in
//!   `pairs.json` are relative to `truth/`); `truth/mask_cameras/`: the true poses of the
//!   masked images as a COLMAP text model.
//! - `synth.json`: the parameters, the CRS and the statistics ([`SynthSummary`]).
//!
//! ```no_run
//! use citydiff::synth::{generate, SynthParams};
//! let params = SynthParams { seed: 1, blocks_x: 2, blocks_y: 2, ..SynthParams::default() };
//! let summary = generate(&params, std::path::Path::new("city"), &mut |msg| eprintln!("{msg}"))?;
//! println!("{} points before, {} after", summary.epochs[0].points, summary.epochs[1].points);
//! # Ok::<(), citydiff::synth::SynthError>(())
//! ```

pub mod drift;
pub(crate) mod grid;
pub mod lidar;
pub(crate) mod masks;
pub(crate) mod observe;
pub(crate) mod rng;
pub(crate) mod scene;
pub(crate) mod sfm;
pub(crate) mod traverse;
pub(crate) mod write;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use drift::{DriftBump, DriftField};
pub use scene::ObjectKind;

use crate::io::IoError;
use crate::sfm::{Image, Observation, Point3D, SfmModel, TrackElement};
use grid::Grid;
use scene::{Epoch, Scene, WorldFrame};
use sfm::{Sampler, Scratch};
use traverse::{rig_cameras, Traversal};
use write::TruthRow;

/// The CRS of the output (UTM zone 48N).
pub const CRS: &str = "EPSG:32648";

/// The city's character: the paper's Business District or Research Town.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    /// Wide streets, podiums and towers up to 160 m.
    #[default]
    Business,
    /// Narrower streets, low houses with front yards, more trees and parked cars.
    Residential,
}

impl std::str::FromStr for Style {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "business" => Ok(Style::Business),
            "residential" => Ok(Style::Residential),
            _ => Err(format!(
                "unknown city style {s:?} (expected business or residential)"
            )),
        }
    }
}

/// How the COLMAP models are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ModelFormat {
    #[default]
    Binary,
    Text,
}

/// Everything the generator takes. `Default` is the one source of defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthParams {
    /// Seed of every random choice.
    pub seed: u64,
    /// Blocks along x and y (ignored when `area_km2` is set).
    pub blocks_x: u32,
    pub blocks_y: u32,
    /// A square city of about this area, square kilometres, ring of outer lots included.
    pub area_km2: Option<f64>,
    pub style: Style,
    /// Distance driven between two images, metres (the paper: 0.6).
    pub image_spacing_m: f64,
    /// Factor on every surface's feature density (1 gives about 110 observations per image
    /// in a business city, 45 in a residential one).
    pub density: f64,
    /// Factor on the whole drift; 0 gives no misalignment at all.
    pub drift_scale: f64,
    /// Range of the global GNSS offset's horizontal length, metres.
    pub offset_m: [f64; 2],
    /// Range of each bump's horizontal amplitude, metres.
    pub bump_amplitude_m: [f64; 2],
    /// Range of each bump's sigma, metres (a bump spans about two sigmas).
    pub bump_sigma_m: [f64; 2],
    /// Number of bumps; `None`: 10 per square kilometre, at least 3.
    pub bump_count: Option<u32>,
    /// Largest z drift, metres: the z offset, half of it per bump, and a tilt reaching it
    /// over one kilometre.
    pub z_drift_m: f64,
    pub model_format: ModelFormat,
    /// Image pairs with ground-truth change masks.
    pub mask_pairs: u32,
    /// Streets driven only once and cameras tilted differently in the two traversals.
    pub coverage_differences: bool,
    /// World position of the local origin (UTM 48N easting, northing, height), metres.
    pub origin_m: [f64; 3],
    /// Bearing of the street grid (counter-clockwise from east), degrees.
    pub grid_bearing_deg: f64,
    /// Also write each epoch as a LiDAR-like input ([`LIDAR_DIR`]): its points without
    /// tracks, with a GPS time, and its drive's trajectory with times (see
    /// `write_lidar_copy`). Not written in `synth.json` when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub lidar_copy: bool,
    /// Also scan the city with a mobile LiDAR on the same drives, with its own truth
    /// ([`lidar`], in [`lidar::SCAN_DIR`]). Not written in `synth.json` when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub lidar_scan: bool,
}

impl Default for SynthParams {
    fn default() -> Self {
        SynthParams {
            seed: 1,
            blocks_x: 2,
            blocks_y: 2,
            area_km2: None,
            style: Style::Business,
            image_spacing_m: 0.6,
            density: 1.0,
            drift_scale: 1.0,
            offset_m: [0.5, 2.0],
            bump_amplitude_m: [1.0, 3.0],
            bump_sigma_m: [50.0, 150.0],
            bump_count: None,
            z_drift_m: 0.3,
            model_format: ModelFormat::Binary,
            mask_pairs: 20,
            coverage_differences: true,
            origin_m: [370_000.0, 143_000.0, 15.0],
            grid_bearing_deg: 23.0,
            lidar_copy: false,
            lidar_scan: false,
        }
    }
}

/// Largest blocks per side, blocks in all and area accepted: a bound on memory (about
/// 600 MB per square kilometre at density 1) and time.
const MAX_BLOCKS: u32 = 40;
const MAX_BLOCKS_TOTAL: u32 = 500;
const MAX_AREA_KM2: f64 = 10.0;

impl SynthParams {
    /// Checks every parameter's range.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |field: &'static str, msg: String| Err(SynthError::InvalidParams { field, msg });
        if let Some(a) = self.area_km2 {
            if !(a.is_finite() && a > 0.0 && a <= MAX_AREA_KM2) {
                return bad(
                    "area_km2",
                    format!("must be in (0, {MAX_AREA_KM2}], got {a}"),
                );
            }
        } else {
            for (field, v) in [("blocks_x", self.blocks_x), ("blocks_y", self.blocks_y)] {
                if v == 0 || v > MAX_BLOCKS {
                    return bad(field, format!("must be in 1..={MAX_BLOCKS}, got {v}"));
                }
            }
        }
        let (nbx, nby) = Scene::block_counts(self);
        if nbx.saturating_mul(nby) > MAX_BLOCKS_TOTAL {
            let field = if self.area_km2.is_some() {
                "area_km2"
            } else {
                "blocks_x"
            };
            return bad(
                field,
                format!("{nbx} x {nby} blocks is more than {MAX_BLOCKS_TOTAL}"),
            );
        }
        let in_range = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !in_range(self.image_spacing_m, 0.2, 10.0) {
            return bad(
                "image_spacing_m",
                format!("must be in [0.2, 10] m, got {}", self.image_spacing_m),
            );
        }
        if !(in_range(self.density, 0.0, 20.0) && self.density > 0.0) {
            return bad(
                "density",
                format!("must be in (0, 20], got {}", self.density),
            );
        }
        if !in_range(self.drift_scale, 0.0, 20.0) {
            return bad(
                "drift_scale",
                format!("must be in [0, 20], got {}", self.drift_scale),
            );
        }
        for (field, r, lo, hi) in [
            ("offset_m", self.offset_m, 0.0, 100.0),
            ("bump_amplitude_m", self.bump_amplitude_m, 0.0, 100.0),
            ("bump_sigma_m", self.bump_sigma_m, 1.0, 10_000.0),
        ] {
            if !(in_range(r[0], lo, hi) && in_range(r[1], lo, hi) && r[0] <= r[1]) {
                return bad(
                    field,
                    format!("must be a range [min, max] within [{lo}, {hi}], got {r:?}"),
                );
            }
        }
        if self.bump_count.is_some_and(|n| n > 1000) {
            return bad(
                "bump_count",
                format!("at most 1000, got {:?}", self.bump_count),
            );
        }
        if !in_range(self.z_drift_m, 0.0, 100.0) {
            return bad(
                "z_drift_m",
                format!("must be in [0, 100] m, got {}", self.z_drift_m),
            );
        }
        if self.mask_pairs > 500 {
            return bad(
                "mask_pairs",
                format!("at most 500, got {}", self.mask_pairs),
            );
        }
        if !self.origin_m.iter().all(|v| v.is_finite() && v.abs() < 1e8) {
            return bad(
                "origin_m",
                format!("must be finite, got {:?}", self.origin_m),
            );
        }
        if !self.grid_bearing_deg.is_finite() {
            return bad("grid_bearing_deg", "must be finite".into());
        }
        Ok(())
    }
}

/// Errors of the generator. Every variant that concerns a file names it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SynthError {
    #[error("synth: invalid parameter {field}: {msg}")]
    InvalidParams { field: &'static str, msg: String },
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("cannot create folder {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot remove stale output {path}: {source}")]
    Remove {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid JSON ({source}): {path}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{msg}: {path}")]
    BadFile { path: PathBuf, msg: String },
    #[error("cannot encode PNG ({msg}): {path}")]
    Png { path: PathBuf, msg: String },
}

/// Figures of one epoch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochSummary {
    pub epoch: String,
    pub images: usize,
    pub points: usize,
    /// Track elements over all points.
    pub observations: u64,
    /// `track_length_histogram[n]`: points seen by `n` images.
    pub track_length_histogram: Vec<u64>,
    pub mean_track_length: f64,
    /// Points per object kind.
    pub points_by_kind: BTreeMap<String, u64>,
    /// Changed points (on objects of this epoch only) per kind.
    pub changed_points_by_kind: BTreeMap<String, u64>,
}

/// Objects of one kind by epochs.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ObjectCounts {
    pub both: u64,
    pub before_only: u64,
    pub after_only: u64,
}

/// What [`generate`] made (also written to `synth.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SynthSummary {
    pub crs: String,
    pub blocks: [u32; 2],
    /// Area of the city's extent, square kilometres.
    pub area_km2: f64,
    /// Before, then after.
    pub epochs: Vec<EpochSummary>,
    pub objects_by_kind: BTreeMap<String, ObjectCounts>,
    /// Objects per change (`"demolished"`, ...), changed objects only.
    pub changes: BTreeMap<String, u64>,
    /// Largest drift displacement over the after cameras, metres.
    pub max_drift_m: f64,
    pub mask_pairs: usize,
}

/// Generates the synthetic city into `out` (created if missing; files of an earlier run
/// with the same names are replaced). `progress` gets a line per stage.
pub fn generate(
    params: &SynthParams,
    out: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<SynthSummary, SynthError> {
    params.validate()?;
    let scene = Scene::build(params);
    let (nbx, nby) = Scene::block_counts(params);
    progress(&format!(
        "layout: {nbx} x {nby} blocks, {:.3} km2, {} objects",
        scene.area_km2(),
        scene.objects.len()
    ));
    let world = WorldFrame {
        origin: params.origin_m,
        bearing_rad: params.grid_bearing_deg.to_radians(),
    };
    let e = scene.extent;
    let wb = world.bounds_to_world(&crate::cloud::Aabb {
        min: [e.x0, e.y0, 0.0],
        max: [e.x1, e.y1, 0.0],
    });
    let drift = DriftField::sample(params, [wb.min[0], wb.min[1]], [wb.max[0], wb.max[1]]);
    let travs = Traversal::build_both(&scene, params, &world, &drift);
    let cameras = rig_cameras();
    progress(&format!(
        "traversals: {} and {} images",
        travs[0].views.len(),
        travs[1].views.len()
    ));
    let dirs = OutDirs::prepare(out)?;

    let mut epochs = Vec::new();
    let mut epoch_rows: Vec<Vec<TruthRow>> = Vec::new();
    let grids = Epoch::BOTH.map(|epoch| Grid::build(&scene, epoch));
    for epoch in Epoch::BOTH {
        let trav = &travs[epoch.index()];
        let sampler = Sampler {
            scene: &scene,
            grid: &grids[epoch.index()],
            trav,
            cameras: &cameras,
            drift: &drift,
            world: &world,
            seed: params.seed,
            density: params.density,
        };
        let items = sampler.items();
        let mut asm = Assembler::new(trav);
        // Items in chunks, so that only one chunk's points wait for assembly at a time.
        for chunk in items.chunks(ITEMS_PER_CHUNK) {
            let recs: Vec<Vec<sfm::PointRec>> = chunk
                .par_iter()
                .map_init(Scratch::default, |scr, item| sampler.sample(item, scr))
                .collect();
            asm.add(&scene, recs);
        }
        let (model, rows) = asm.finish(&cameras);
        let summary = epoch_summary(epoch, &model, &rows);
        progress(&format!(
            "{}: {} points, {} images, mean track {:.2}",
            epoch.name(),
            summary.points,
            summary.images,
            summary.mean_track_length
        ));
        let dir = &dirs.model[epoch.index()];
        match params.model_format {
            ModelFormat::Binary => crate::io::colmap::write_model_binary(&model, dir)?,
            ModelFormat::Text => crate::io::colmap::write_model_text(&model, dir)?,
        }
        write::write_text(&dir.join("crs.txt"), &format!("{CRS}\n"))?;
        if params.lidar_copy {
            write_lidar_copy(&model, epoch, &out.join(LIDAR_DIR))?;
        }
        epoch_rows.push(rows);
        epochs.push(summary);
    }
    // Whether the other drive looked at each changed point's place; then the truth files.
    for epoch in Epoch::BOTH {
        let other = 1 - epoch.index();
        let rows = &mut epoch_rows[epoch.index()];
        observe::mark_other_seen(rows, &scene, &world, &travs[other], &grids[other], &cameras);
        write::write_truth_csv(
            &dirs.truth.join(format!("points_{}.csv", epoch.name())),
            rows,
        )?;
    }

    if params.lidar_scan {
        write_lidar_scan(
            &scene, &grids, &travs, &world, &drift, params, out, progress,
        )?;
    }
    let pairs = write_masks(&scene, &travs, &cameras, params, &dirs, progress)?;
    write_objects(&scene, &world, &dirs.truth.join("objects.json"))?;
    write::write_json(&dirs.truth.join("drift.json"), &drift)?;

    let mut objects_by_kind: BTreeMap<String, ObjectCounts> = BTreeMap::new();
    let mut changes: BTreeMap<String, u64> = BTreeMap::new();
    for o in &scene.objects {
        let c = objects_by_kind
            .entry(o.kind.name().to_string())
            .or_default();
        match o.presence {
            scene::Presence::Both => c.both += 1,
            scene::Presence::Before => c.before_only += 1,
            scene::Presence::After => c.after_only += 1,
        }
        if o.changed() {
            *changes.entry(o.change.name().to_string()).or_default() += 1;
        }
    }
    let max_drift_m = drift.max_displacement_m(travs[1].views.iter().map(|v| v.pose_true.center()));
    let summary = SynthSummary {
        crs: CRS.to_string(),
        blocks: [nbx, nby],
        area_km2: write::mm(scene.area_km2()),
        epochs,
        objects_by_kind,
        changes,
        max_drift_m: write::mm(max_drift_m),
        mask_pairs: pairs,
    };
    #[derive(Serialize)]
    struct SynthFile<'a> {
        generator: &'static str,
        version: &'static str,
        crs: &'static str,
        params: &'a SynthParams,
        stats: &'a SynthSummary,
    }
    write::write_json(
        &out.join("synth.json"),
        &SynthFile {
            generator: "citydiff synth",
            version: env!("CARGO_PKG_VERSION"),
            crs: CRS,
            params,
            stats: &summary,
        },
    )?;
    progress("done");
    Ok(summary)
}

/// The folder of [`SynthParams::lidar_copy`]'s files, inside the output folder.
pub const LIDAR_DIR: &str = "lidar";

/// GPS time of image 1 of a LiDAR copy, seconds, and the time from one image to the next.
const LIDAR_T0_S: f64 = 1000.0;
const LIDAR_IMAGE_DT_S: f64 = 0.05;

/// Writes an epoch's model as a LiDAR-like input, to test the comparison's path for clouds
/// without tracks on a city with ground truth: `EPOCH.ply` (the points as the model has them,
/// colour and `point_id` kept, so `eval` scores it, but no track length and no track) and
/// `EPOCH_trajectory.csv` (`time,x,y,z`: each image's centre, images in id order
/// [`LIDAR_IMAGE_DT_S`] apart from [`LIDAR_T0_S`]). Each point's `gps_time` is the time of
/// the first image of its track, so ingest matches it by time to the position it was first
/// seen from (`store::sensors`). The points are SfM's, not a scanner's: sparser and noisier
/// than LiDAR, on the surfaces the cameras saw.
fn write_lidar_copy(model: &SfmModel, epoch: Epoch, dir: &Path) -> Result<(), SynthError> {
    let time_of =
        |image_id: u32| LIDAR_T0_S + f64::from(image_id.saturating_sub(1)) * LIDAR_IMAGE_DT_S;
    let (mut color, mut gps_time) = (Vec::new(), Vec::new());
    let mut cloud = crate::cloud::Cloud::default();
    for p in &model.points {
        let Some(first) = p.track.iter().map(|t| t.image_id).min() else {
            continue;
        };
        cloud.push_xyz(p.xyz, p.id);
        color.push(p.rgb);
        gps_time.push(time_of(first));
    }
    cloud.color = Some(color);
    cloud.gps_time = Some(gps_time);
    // No heading: a trajectory's views see all around whatever it is.
    let trajectory = model
        .images
        .values()
        .map(|im| (time_of(im.id), im.pose.center()));
    lidar::write_input(dir, epoch, &cloud, trajectory)
}

/// Scans both epochs ([`lidar::scan`]) and writes the scans, their trajectories and their
/// truth into `out/`[`lidar::SCAN_DIR`].
#[allow(clippy::too_many_arguments)]
fn write_lidar_scan(
    scene: &Scene,
    grids: &[Grid; 2],
    travs: &[Traversal; 2],
    world: &WorldFrame,
    drift: &DriftField,
    params: &SynthParams,
    out: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<(), SynthError> {
    let dir = out.join(lidar::SCAN_DIR);
    let truth = dir.join("truth");
    std::fs::create_dir_all(&truth).map_err(|source| SynthError::CreateDir {
        path: truth.clone(),
        source,
    })?;
    let mut scans: Vec<lidar::Scan> = Epoch::BOTH
        .iter()
        .map(|e| {
            lidar::scan(
                scene,
                &grids[e.index()],
                &travs[e.index()],
                world,
                drift,
                params.seed,
            )
        })
        .collect();
    let cameras = rig_cameras();
    for epoch in Epoch::BOTH {
        let other = 1 - epoch.index();
        let scan = &mut scans[epoch.index()];
        observe::mark_other_seen(
            &mut scan.rows,
            scene,
            world,
            &travs[other],
            &grids[other],
            &cameras,
        );
        lidar::write_input(&dir, epoch, &scan.cloud, scan.trajectory.iter().copied())?;
        write::write_truth_csv(
            &truth.join(format!("points_{}.csv", epoch.name())),
            &scan.rows,
        )?;
        progress(&format!(
            "{} LiDAR scan: {} returns, {} profiles",
            epoch.name(),
            scan.cloud.len(),
            scan.trajectory.len()
        ));
    }
    write_objects(scene, world, &truth.join("objects.json"))?;
    write::write_json(&truth.join("drift.json"), drift)?;
    Ok(())
}

/// The output folders, created, with stale generated files removed.
struct OutDirs {
    model: [PathBuf; 2],
    truth: PathBuf,
    masks: PathBuf,
    mask_cameras: PathBuf,
}

impl OutDirs {
    fn prepare(out: &Path) -> Result<Self, SynthError> {
        let d = OutDirs {
            model: [out.join("before"), out.join("after")],
            truth: out.join("truth"),
            masks: out.join("truth").join("masks"),
            mask_cameras: out.join("truth").join("mask_cameras"),
        };
        for dir in [
            &d.model[0],
            &d.model[1],
            &d.truth,
            &d.masks,
            &d.mask_cameras,
        ] {
            std::fs::create_dir_all(dir).map_err(|source| SynthError::CreateDir {
                path: dir.clone(),
                source,
            })?;
        }
        let mut stale = Vec::new();
        for dir in [&d.model[0], &d.model[1], &d.mask_cameras] {
            for name in ["cameras", "images", "points3D"] {
                for ext in ["bin", "txt"] {
                    stale.push(dir.join(format!("{name}.{ext}")));
                }
            }
        }
        let entries = std::fs::read_dir(&d.masks).map_err(|source| SynthError::Read {
            path: d.masks.clone(),
            source,
        })?;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with("pair_") && name.ends_with(".png") || name == "pairs.json" {
                stale.push(entry.path());
            }
        }
        for path in stale {
            match std::fs::remove_file(&path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => return Err(SynthError::Remove { path, source }),
            }
        }
        Ok(d)
    }
}

/// Work items sampled in parallel before their points are assembled.
const ITEMS_PER_CHUNK: usize = 2048;

/// Builds an epoch's COLMAP model and truth rows from the sampled points, in item order.
struct Assembler {
    images: Vec<Image>,
    points: Vec<Point3D>,
    rows: Vec<TruthRow>,
}

impl Assembler {
    fn new(trav: &Traversal) -> Self {
        let images = trav
            .views
            .iter()
            .enumerate()
            .map(|(i, v)| Image {
                id: i as u32 + 1,
                pose: v.pose_stored,
                camera_id: v.cam as u32 + 1,
                name: trav.image_name(i),
                points2d: Vec::new(),
            })
            .collect();
        Assembler {
            images,
            points: Vec::new(),
            rows: Vec::new(),
        }
    }

    fn add(&mut self, scene: &Scene, recs: Vec<Vec<sfm::PointRec>>) {
        for item in recs {
            for r in item {
                let id = self.points.len() as u64 + 1;
                let mut track = Vec::with_capacity(r.obs.len());
                for &(view, xy) in &r.obs {
                    let img = &mut self.images[view as usize];
                    track.push(TrackElement {
                        image_id: img.id,
                        point2d_idx: img.points2d.len() as u32,
                    });
                    img.points2d.push(Observation {
                        xy,
                        point3d_id: Some(id),
                    });
                }
                self.rows
                    .push(TruthRow::of(id, scene, r.object, r.xyz_true));
                self.points.push(Point3D {
                    id,
                    xyz: r.xyz_stored,
                    rgb: r.rgb,
                    error: r.error_px,
                    track,
                });
            }
        }
    }

    fn finish(self, cameras: &[crate::camera::Camera; 2]) -> (SfmModel, Vec<TruthRow>) {
        let mut model = SfmModel::default();
        for c in cameras {
            model.cameras.insert(c.id, c.clone());
        }
        for img in self.images {
            model.images.insert(img.id, img);
        }
        model.points = self.points;
        (model, self.rows)
    }
}

fn epoch_summary(epoch: Epoch, model: &SfmModel, rows: &[TruthRow]) -> EpochSummary {
    let hist = model.track_length_histogram();
    let observations: u64 = model.points.iter().map(|p| p.track.len() as u64).sum();
    let mut points_by_kind = BTreeMap::new();
    let mut changed_points_by_kind = BTreeMap::new();
    for k in ObjectKind::ALL {
        points_by_kind.insert(k.name().to_string(), 0u64);
        changed_points_by_kind.insert(k.name().to_string(), 0u64);
    }
    for r in rows {
        *points_by_kind.entry(r.kind.to_string()).or_default() += 1;
        if r.changed {
            *changed_points_by_kind
                .entry(r.kind.to_string())
                .or_default() += 1;
        }
    }
    let n = model.points.len();
    EpochSummary {
        epoch: epoch.name().to_string(),
        images: model.images.len(),
        points: n,
        observations,
        track_length_histogram: hist,
        mean_track_length: if n == 0 {
            0.0
        } else {
            write::mm(observations as f64 / n as f64)
        },
        points_by_kind,
        changed_points_by_kind,
    }
}

/// `truth/objects.json`.
fn write_objects(scene: &Scene, world: &WorldFrame, path: &Path) -> Result<(), SynthError> {
    #[derive(Serialize)]
    struct Entry {
        id: u32,
        kind: &'static str,
        epochs: &'static str,
        changed: bool,
        change: &'static str,
        bbox_min: [f64; 3],
        bbox_max: [f64; 3],
    }
    #[derive(Serialize)]
    struct File {
        objects: Vec<Entry>,
    }
    let objects = scene
        .objects
        .iter()
        .map(|o| {
            let b = world.bounds_to_world(&o.bounds);
            Entry {
                id: o.id,
                kind: o.kind.name(),
                epochs: o.presence.name(),
                changed: o.changed(),
                change: o.change.name(),
                bbox_min: b.min.map(write::mm),
                bbox_max: b.max.map(write::mm),
            }
        })
        .collect();
    write::write_json(path, &File { objects })
}

/// Renders and writes the change masks; returns the number of pairs written.
fn write_masks(
    scene: &Scene,
    travs: &[Traversal; 2],
    cameras: &[crate::camera::Camera; 2],
    params: &SynthParams,
    dirs: &OutDirs,
    progress: &mut dyn FnMut(&str),
) -> Result<usize, SynthError> {
    #[derive(Serialize)]
    struct PairEntry {
        before_image: String,
        after_image: String,
        before_mask: String,
        after_mask: String,
    }
    #[derive(Serialize)]
    struct PairsFile {
        pairs: Vec<PairEntry>,
    }
    let want = params.mask_pairs as usize;
    let grids = [
        Grid::build(scene, Epoch::Before),
        Grid::build(scene, Epoch::After),
    ];
    let candidates = if want == 0 {
        Vec::new()
    } else {
        masks::candidate_pairs(scene, travs, &grids, cameras, params.seed, 3 * want)
    };
    let mut entries = Vec::new();
    let mut mask_model = SfmModel::default();
    for c in cameras {
        mask_model.cameras.insert(c.id, c.clone());
    }
    for batch in candidates.chunks(want.max(1)) {
        if entries.len() >= want {
            break;
        }
        type Encoded = Result<(Vec<u8>, Vec<u8>, bool), String>;
        let rendered: Vec<Encoded> = batch
            .par_iter()
            .map(|pc| {
                let vb = &travs[0].views[pc.before];
                let va = &travs[1].views[pc.after];
                let mb = masks::render(
                    scene,
                    &grids[0],
                    vb,
                    &cameras[vb.cam as usize],
                    Epoch::Before,
                );
                let ma = masks::render(
                    scene,
                    &grids[1],
                    va,
                    &cameras[va.cam as usize],
                    Epoch::After,
                );
                let keep = masks::informative(&mb) || masks::informative(&ma);
                if !keep {
                    return Ok((Vec::new(), Vec::new(), false));
                }
                let pb = write::encode_grey_png(mb.width, mb.height, &mb.data)?;
                let pa = write::encode_grey_png(ma.width, ma.height, &ma.data)?;
                Ok((pb, pa, true))
            })
            .collect();
        for (pc, r) in batch.iter().zip(rendered) {
            if entries.len() >= want {
                break;
            }
            let k = entries.len();
            let (pb, pa, keep) = r.map_err(|msg| SynthError::Png {
                path: dirs.masks.join(format!("pair_{k:03}_before.png")),
                msg,
            })?;
            if !keep {
                continue;
            }
            let before_mask = format!("masks/pair_{k:03}_before.png");
            let after_mask = format!("masks/pair_{k:03}_after.png");
            write::write_bytes(&dirs.truth.join(&before_mask), &pb)?;
            write::write_bytes(&dirs.truth.join(&after_mask), &pa)?;
            let names = [
                travs[0].image_name(pc.before),
                travs[1].image_name(pc.after),
            ];
            for (j, (t, vi)) in [(&travs[0], pc.before), (&travs[1], pc.after)]
                .into_iter()
                .enumerate()
            {
                let v = &t.views[vi];
                let id = 2 * k as u32 + j as u32 + 1;
                mask_model.images.insert(
                    id,
                    Image {
                        id,
                        pose: v.pose_true,
                        camera_id: v.cam as u32 + 1,
                        name: names[j].clone(),
                        points2d: Vec::new(),
                    },
                );
            }
            let [before_image, after_image] = names;
            entries.push(PairEntry {
                before_image,
                after_image,
                before_mask,
                after_mask,
            });
        }
    }
    crate::io::colmap::write_model_text(&mask_model, &dirs.mask_cameras)?;
    let n = entries.len();
    write::write_json(
        &dirs.masks.join("pairs.json"),
        &PairsFile { pairs: entries },
    )?;
    progress(&format!("masks: {n} image pairs"));
    Ok(n)
}
