//! A mobile LiDAR scan of the synthetic city (`synth --lidar-scan`), with its own ground
//! truth: the measuring stick of the comparison's path for clouds without tracks (the
//! density stable subset, ground removal on dense ground, the trajectory's field-of-view and
//! free-space checks) on a city where every changed point is known.
//!
//! Where it sits: beside the SfM sampler (`synth::sfm`), on the same scene, drives and
//! drift. The vehicle of each drive carries a profiler at its cameras' height, between them:
//! every [`FRAMES_PER_PROFILE`] frames it sweeps the plane across the direction of travel, a
//! ray every [`STEP_DEG`], each to the first primitive or the ground within [`RANGE_M`]
//! (`synth::grid::Grid::first_hit`), with [`RANGE_NOISE_M`] of range noise. The after
//! epoch's returns and positions are drifted as its SfM points and cameras are. Each return
//! carries the GPS time of its profile, and the trajectory the profiles' positions and times,
//! so ingest matches returns to positions by time (`store::sensors`).
//!
//! Layout, under `OUT/lidar_scan/`: `before.ply`, `after.ply` (`x y z`, `gps_time`,
//! `point_id`), `before_trajectory.csv`, `after_trajectory.csv` (`time,x,y,z`), and
//! `truth/` (`points_before.csv`, `points_after.csv`, `objects.json`, `drift.json`), so that
//! `citydiff eval --truth OUT/lidar_scan --result RUN` scores a run on it.

use std::collections::HashMap;

use super::drift::DriftField;
use super::grid::Grid;
use super::rng::{Purpose, SynthRng};
use super::scene::{Epoch, ObjectKind, Scene, WorldFrame};
use super::traverse::{normalize, Traversal};
use super::write::TruthRow;
use super::SynthError;
use crate::cloud::Cloud;

/// The scan's folder inside the synth output.
pub const SCAN_DIR: &str = "lidar_scan";
/// Frames (images) of a drive between two profiles: 1.2 m at the default image spacing.
pub const FRAMES_PER_PROFILE: u32 = 2;
/// Angle between two rays of a profile, degrees.
pub const STEP_DEG: f64 = 1.0;
/// Longest return, metres.
pub const RANGE_M: f64 = 60.0;
/// Standard deviation of the range, metres.
pub const RANGE_NOISE_M: f64 = 0.01;
/// GPS time of a drive set's first profile, and per frame, seconds (0.6 m at 10 m/s).
const T0_S: f64 = 1000.0;
const FRAME_DT_S: f64 = 0.06;
/// Side of the cells that index the ground rectangles, metres.
const GROUND_CELL_M: f64 = 16.0;

/// One epoch's scan.
pub(crate) struct Scan {
    /// Stored positions (the after epoch drifted), GPS times and point ids (from 1).
    pub cloud: Cloud,
    /// Per point, in id order.
    pub rows: Vec<TruthRow>,
    /// Per profile: its GPS time and the scanner's stored position.
    pub trajectory: Vec<(f64, [f64; 3])>,
}

/// Writes one epoch as a LiDAR-like input into `dir`: `EPOCH.ply` (every column of `cloud`,
/// with the city's CRS) and `EPOCH_trajectory.csv` (`time,x,y,z`, one line per position of
/// `trajectory`, GPS time and stored position).
pub(crate) fn write_input(
    dir: &std::path::Path,
    epoch: Epoch,
    cloud: &Cloud,
    trajectory: impl IntoIterator<Item = (f64, [f64; 3])>,
) -> Result<(), SynthError> {
    std::fs::create_dir_all(dir).map_err(|source| SynthError::CreateDir {
        path: dir.to_path_buf(),
        source,
    })?;
    crate::io::ply::write_ply(
        &dir.join(format!("{}.ply", epoch.name())),
        cloud,
        &crate::io::ply::default_properties(&cloud.schema()),
        &[format!("crs {}", super::CRS)],
    )?;
    let mut text = String::from("time,x,y,z\n");
    for (t, c) in trajectory {
        text.push_str(&format!("{t},{},{},{}\n", c[0], c[1], c[2]));
    }
    super::write::write_text(&dir.join(format!("{}_trajectory.csv", epoch.name())), &text)
}

/// The ground rectangles of the epoch's ground objects, by cell.
struct GroundIndex {
    rects: Vec<(super::scene::Rect, u32)>,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

impl GroundIndex {
    fn new(scene: &Scene, epoch: Epoch) -> Self {
        let mut rects = Vec::new();
        let mut cells: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, o) in scene.objects.iter().enumerate() {
            if o.kind != ObjectKind::Ground || !o.presence.in_epoch(epoch) {
                continue;
            }
            for r in &o.ground {
                let k = rects.len() as u32;
                rects.push((*r, i as u32));
                let cell = |v: f64| (v / GROUND_CELL_M).floor() as i64;
                for cx in cell(r.x0)..=cell(r.x1) {
                    for cy in cell(r.y0)..=cell(r.y1) {
                        cells.entry((cx, cy)).or_default().push(k);
                    }
                }
            }
        }
        GroundIndex { rects, cells }
    }

    /// The ground object under a local position, the first rectangle holding it.
    fn object_at(&self, x: f64, y: f64) -> Option<u32> {
        let key = (
            (x / GROUND_CELL_M).floor() as i64,
            (y / GROUND_CELL_M).floor() as i64,
        );
        self.cells.get(&key)?.iter().find_map(|&k| {
            let (r, o) = &self.rects[k as usize];
            (x >= r.x0 && x <= r.x1 && y >= r.y0 && y <= r.y1).then_some(*o)
        })
    }
}

/// Scans one epoch: every drive of `trav`, a profile every [`FRAMES_PER_PROFILE`] frames.
pub(crate) fn scan(
    scene: &Scene,
    grid: &Grid,
    trav: &Traversal,
    world: &WorldFrame,
    drift: &DriftField,
    seed: u64,
) -> Scan {
    let ground = GroundIndex::new(scene, trav.epoch);
    let purpose = match trav.epoch {
        Epoch::Before => Purpose::SampleBefore,
        Epoch::After => Purpose::SampleAfter,
    };
    let stored = |p: [f64; 3]| match trav.epoch {
        Epoch::After => drift.apply(p),
        Epoch::Before => p,
    };
    let mut out = Scan {
        cloud: Cloud {
            gps_time: Some(Vec::new()),
            ..Cloud::default()
        },
        rows: Vec::new(),
        trajectory: Vec::new(),
    };
    let mut frame_clock = 0u64;
    let rays = (360.0 / STEP_DEG).round() as usize;
    for seq in &trav.sequences {
        for k in (0..seq.n_frames).step_by(FRAMES_PER_PROFILE as usize) {
            let time_s = T0_S + (frame_clock + u64::from(k)) as f64 * FRAME_DT_S;
            let first = (seq.first_view + 2 * k) as usize;
            let (Some(l), Some(r)) = (trav.views.get(first), trav.views.get(first + 1)) else {
                continue;
            };
            let o = [
                0.5 * (l.c[0] + r.c[0]),
                0.5 * (l.c[1] + r.c[1]),
                0.5 * (l.c[2] + r.c[2]),
            ];
            let left = normalize([l.c[0] - r.c[0], l.c[1] - r.c[1], 0.0]);
            let profile = out.trajectory.len() as u64;
            out.trajectory
                .push((time_s, stored(world.local_to_world(o))));
            let mut rng = SynthRng::new(seed, purpose, (1u64 << 40) | profile);
            for i in 0..rays {
                let (s, c) = (i as f64 * STEP_DEG).to_radians().sin_cos();
                let d = [c * left[0], c * left[1], s];
                let prim_hit = grid.first_hit(&scene.prims, o, d, RANGE_M);
                let ground_t = (d[2] < -1e-9)
                    .then(|| -o[2] / d[2])
                    .filter(|&t| t <= RANGE_M);
                // The nearer of the primitive and the ground (the primitive on a tie).
                let hit = match (prim_hit, ground_t) {
                    (Some(h), g) if g.is_none_or(|g| g >= h.t) => {
                        Some((h.t, scene.prims[h.prim as usize].object))
                    }
                    (_, Some(g)) => ground
                        .object_at(o[0] + g * d[0], o[1] + g * d[1])
                        .map(|obj| (g, obj)),
                    _ => None, // nothing within range
                };
                let Some((t, object)) = hit else { continue };
                let t = t + rng.normal_clipped(RANGE_NOISE_M);
                let local = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                let xyz_true = world.local_to_world(local);
                let id = out.rows.len() as u64 + 1;
                out.rows.push(TruthRow::of(id, scene, object, xyz_true));
                out.cloud.push_xyz(stored(xyz_true), id);
                if let Some(g) = out.cloud.gps_time.as_mut() {
                    g.push(time_s);
                }
            }
        }
        frame_clock += u64::from(seq.n_frames) + 100;
    }
    out
}
