//! SfM-like sparse points of one epoch: feature sampling, visibility, tracks and noise.
//!
//! Third step of `citydiff synth`. A structure-from-motion reconstruction keeps a 3-D point
//! where an image feature was found and matched in at least two images. This module imitates
//! that per epoch, independently (SfM does not find the same points twice):
//!
//! 1. **Candidates** are drawn on the surfaces of the objects of the epoch (and on the ground),
//!    with a density per surface class: many on facades, vehicles, barriers and foliage, few
//!    on roads and plain walls. A patch field thins them; it is the same in both epochs for
//!    textured surfaces and drawn anew per epoch for the ground and plain walls, whose
//!    features are less repeatable.
//! 2. **Views**: the images within range that have the candidate in front, inside the image
//!    and not at a grazing angle, found by arithmetic on the straight drives (no search).
//! 3. **Track**: a feature is matchable over a limited change of viewpoint (a random,
//!    heavy-tailed angular window around a reference view, and a scale window), each view
//!    detects it with a probability falling with distance and obliquity, and a view counts
//!    only if the line of sight is free (ray cast in [`super::grid`]). At least two views
//!    and a triangulation angle of 2 degrees are needed. Track lengths come out many short
//!    and a long tail, longer where images are denser and surfaces closer.
//! 4. **Noise**: the stored point is off the surface by a triangulation error growing with
//!    depth squared over baseline; the 2-D observations are its projections into the stored
//!    poses plus 0.3-1.2 px of noise, so a point reprojects within that noise, as a bundle
//!    adjusted one does.
//!
//! Work is split into items (an object, or a tile of ground), each with its own random
//! stream, so results do not depend on the thread count. Candidates are never held beyond
//! their item.

use super::drift::DriftField;
use super::grid::Grid;
use super::rng::{hash_unit, mix64, Purpose, SynthRng};
use super::scene::{Epoch, Object, ObjectKind, Rect, Scene, Shape, Surface, WorldFrame};
use super::traverse::{Traversal, View, CAMERA_HEIGHT_M};
use super::Style;
use crate::camera::Camera;

/// How features behave on one surface class.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SurfaceParams {
    /// Candidate features per square metre (before the patch field), at density 1.
    pub density_m2: f64,
    /// Detection probability of a frontal view at zero distance.
    pub p_detect: f64,
    /// Median angular window of the feature's descriptor, degrees.
    pub window_deg: f64,
    /// Distance over which the detection probability falls by `1/e`, metres.
    pub falloff_m: f64,
    /// Views farther than this do not see it, metres.
    pub max_range_m: f64,
    /// Whether the patch field is the same in both epochs.
    pub repeatable: bool,
    /// Extra isotropic position noise (foliage), metres.
    pub extra_noise_m: f64,
}

/// The feature model of each surface class.
pub(crate) fn surface_params(s: Surface) -> SurfaceParams {
    let p =
        |density_m2, p_detect, window_deg, falloff_m, max_range_m, repeatable, extra_noise_m| {
            SurfaceParams {
                density_m2,
                p_detect,
                window_deg,
                falloff_m,
                max_range_m,
                repeatable,
                extra_noise_m,
            }
        };
    match s {
        Surface::Building | Surface::Facade => p(1.6, 0.9, 13.0, 40.0, 80.0, true, 0.0),
        Surface::PlainWall => p(0.2, 0.65, 7.0, 30.0, 60.0, false, 0.0),
        Surface::Road => p(0.5, 0.7, 6.0, 18.0, 25.0, false, 0.01),
        Surface::Marking => p(8.0, 0.85, 9.0, 20.0, 30.0, true, 0.0),
        Surface::Pavement => p(1.0, 0.7, 6.0, 18.0, 25.0, false, 0.01),
        Surface::Yard => p(0.6, 0.6, 5.0, 18.0, 30.0, false, 0.02),
        Surface::Vehicle => p(3.0, 0.9, 13.0, 30.0, 50.0, true, 0.0),
        Surface::Foliage => p(3.0, 0.65, 6.0, 25.0, 50.0, false, 0.15),
        Surface::Bark => p(1.0, 0.8, 10.0, 25.0, 40.0, true, 0.0),
        Surface::Barrier => p(2.5, 0.85, 11.0, 25.0, 45.0, true, 0.0),
        Surface::Crane => p(1.5, 0.7, 10.0, 45.0, 100.0, true, 0.0),
    }
}

/// The largest patch multiplier; candidates are drawn at this times the density and thinned.
const PATCH_MAX: f64 = 2.4;
/// Side of a texture patch, metres.
const PATCH_CELL_M: f64 = 3.0;
/// Side of a ground tile (one work item), metres.
pub(crate) const GROUND_TILE_M: f64 = 24.0;
/// Views at a more grazing angle than this (from the surface normal) do not see a feature.
const MAX_INCIDENCE_DEG: f64 = 85.0;
/// Half-range of azimuths around a camera's yaw that can fall in its image, degrees (the
/// image spans about +-50; the slack covers pitch and distortion).
const AZIMUTH_SLACK_DEG: f64 = 68.0;
/// Elevation above or below the camera's pitch that can fall in its image, degrees.
const ELEVATION_SLACK_DEG: f64 = 52.0;
/// Points seen under a smaller angle than this are not triangulated, degrees.
const MIN_TRIANGULATION_DEG: f64 = 2.0;
/// Distance at which a feature's angular window has its nominal median, metres.
const WINDOW_REF_M: f64 = 25.0;
/// Pixels a projection must keep from the image border.
const BORDER_PX: f64 = 2.0;

/// One reconstructed point, before ids are given.
#[derive(Debug, Clone)]
pub(crate) struct PointRec {
    /// Index of the object in [`Scene::objects`].
    pub object: u32,
    /// Position with the reconstruction noise, without the drift: the truth file's `true_*`.
    pub xyz_true: [f64; 3],
    /// Position as stored in the epoch's model.
    pub xyz_stored: [f64; 3],
    pub rgb: [u8; 3],
    /// Mean reprojection error, pixels.
    pub error_px: f64,
    /// `(view index, pixel)` in increasing view order.
    pub obs: Vec<(u32, [f64; 2])>,
}

/// A unit of sampling work.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Item {
    Object(u32),
    Ground { object: u32, rect: Rect, key: u64 },
}

/// Everything the sampler reads, shared by all workers.
pub(crate) struct Sampler<'a> {
    pub scene: &'a Scene,
    pub grid: &'a Grid,
    pub trav: &'a Traversal,
    pub cameras: &'a [Camera; 2],
    pub drift: &'a DriftField,
    pub world: &'a WorldFrame,
    pub seed: u64,
    pub density: f64,
}

/// One image that can see a candidate.
#[derive(Debug, Clone, Copy)]
struct CandView {
    view: u32,
    dist: f64,
    /// Unit vector from the point to the camera.
    dir: [f64; 3],
    cos_inc: f64,
}

/// A straight drive near an item, with its path's end points.
#[derive(Debug, Clone, Copy)]
struct NearSeq {
    seq: u32,
    ends: [[f64; 3]; 2],
}

/// Per-worker scratch buffers.
#[derive(Default)]
pub(crate) struct Scratch {
    views: Vec<CandView>,
    kept: Vec<CandView>,
    near: Vec<NearSeq>,
}

impl<'a> Sampler<'a> {
    /// The work items of the epoch: each object present in it, and the ground in tiles.
    pub(crate) fn items(&self) -> Vec<Item> {
        let mut items = Vec::new();
        for (i, o) in self.scene.objects.iter().enumerate() {
            if !o.presence.in_epoch(self.trav.epoch) {
                continue;
            }
            if o.kind == ObjectKind::Ground {
                let mut tile = 0u64;
                for r in &o.ground {
                    let nx = ((r.x1 - r.x0) / GROUND_TILE_M).ceil().max(1.0) as usize;
                    let ny = ((r.y1 - r.y0) / GROUND_TILE_M).ceil().max(1.0) as usize;
                    for iy in 0..ny {
                        for ix in 0..nx {
                            let rect = Rect {
                                x0: r.x0 + ix as f64 * GROUND_TILE_M,
                                y0: r.y0 + iy as f64 * GROUND_TILE_M,
                                x1: (r.x0 + (ix + 1) as f64 * GROUND_TILE_M).min(r.x1),
                                y1: (r.y0 + (iy + 1) as f64 * GROUND_TILE_M).min(r.y1),
                            };
                            items.push(Item::Ground {
                                object: i as u32,
                                rect,
                                key: ((o.id as u64) << 24) | tile,
                            });
                            tile += 1;
                        }
                    }
                }
            } else {
                items.push(Item::Object(i as u32));
            }
        }
        items
    }

    /// Samples one item's points.
    pub(crate) fn sample(&self, item: &Item, scr: &mut Scratch) -> Vec<PointRec> {
        let purpose = match self.trav.epoch {
            Epoch::Before => Purpose::SampleBefore,
            Epoch::After => Purpose::SampleAfter,
        };
        match *item {
            Item::Object(oi) => {
                let obj = &self.scene.objects[oi as usize];
                let mut rng = SynthRng::new(self.seed, purpose, obj.id as u64);
                self.sample_object(oi, obj, &mut rng, scr)
            }
            Item::Ground { object, rect, key } => {
                let mut rng = SynthRng::new(self.seed, purpose, key);
                self.sample_ground(object, &rect, &mut rng, scr)
            }
        }
    }

    /// Drives that pass within `range_m` of a local box.
    fn near_sequences(&self, lo: [f64; 3], hi: [f64; 3], range_m: f64, out: &mut Vec<NearSeq>) {
        out.clear();
        for (i, s) in self.trav.sequences.iter().enumerate() {
            let (a0, a1) = s.along_range();
            let (b0, b1, c0, c1) = match s.axis {
                super::scene::Axis::X => (lo[0], hi[0], lo[1], hi[1]),
                super::scene::Axis::Y => (lo[1], hi[1], lo[0], hi[0]),
            };
            let gap_along = (b0 - a1).max(a0 - b1).max(0.0);
            let gap_across = (c0 - s.lateral).max(s.lateral - c1).max(0.0);
            if gap_along.hypot(gap_across) <= range_m {
                let e0 = s.axis.join(a0, s.lateral);
                let e1 = s.axis.join(a1, s.lateral);
                out.push(NearSeq {
                    seq: i as u32,
                    ends: [
                        [e0[0], e0[1], CAMERA_HEIGHT_M],
                        [e1[0], e1[1], CAMERA_HEIGHT_M],
                    ],
                });
            }
        }
    }

    fn patch_key(&self, obj: &Object, sp: &SurfaceParams) -> u64 {
        let base = mix64(self.seed ^ mix64(obj.id as u64));
        if sp.repeatable {
            base
        } else {
            mix64(base ^ (self.trav.epoch.index() as u64 + 1).wrapping_mul(0xA24B_AED4_963E_E407))
        }
    }

    /// Acceptance probability of a candidate at `p` under the patch field.
    fn patch_accept(key: u64, p: [f64; 3]) -> f64 {
        let cell = |v: f64| (v / PATCH_CELL_M).floor() as i64;
        let u = hash_unit(key, cell(p[0]), cell(p[1]), cell(p[2]));
        let m = if u < 0.3 {
            0.0
        } else if u < 0.55 {
            0.6
        } else if u < 0.85 {
            1.3
        } else {
            PATCH_MAX
        };
        m / PATCH_MAX
    }

    fn sample_object(
        &self,
        oi: u32,
        obj: &Object,
        rng: &mut SynthRng,
        scr: &mut Scratch,
    ) -> Vec<PointRec> {
        let mut out = Vec::new();
        let range = obj
            .prims
            .clone()
            .map(|i| surface_params(self.scene.prims[i].surface).max_range_m)
            .fold(0.0, f64::max);
        let mut near = std::mem::take(&mut scr.near);
        self.near_sequences(obj.bounds.min, obj.bounds.max, range, &mut near);
        if near.is_empty() {
            scr.near = near;
            return out;
        }
        let textured_p = match self.scene.style {
            Style::Business => 0.8,
            Style::Residential => 0.5,
        };
        for pi in obj.prims.clone() {
            let prim = self.scene.prims[pi];
            match prim.shape {
                Shape::Box { min, max } => {
                    for face in 0..6usize {
                        if face == 4 {
                            continue; // the underside
                        }
                        let axis = face / 2;
                        let positive = face % 2 == 1;
                        let mut normal = [0.0; 3];
                        normal[axis] = if positive { 1.0 } else { -1.0 };
                        let plane = if positive { max[axis] } else { min[axis] };
                        // Skip faces that no drive can see (behind them, or roofs above the cameras).
                        let facing = near.iter().any(|s| {
                            s.ends
                                .iter()
                                .any(|e| (e[axis] - plane) * normal[axis] > 0.5)
                        });
                        if !facing {
                            continue;
                        }
                        let surface = if prim.surface == Surface::Building {
                            let u = hash_unit(
                                mix64(self.seed ^ 0x5EED),
                                obj.id as i64,
                                pi as i64,
                                face as i64,
                            );
                            if u < textured_p {
                                Surface::Facade
                            } else {
                                Surface::PlainWall
                            }
                        } else {
                            prim.surface
                        };
                        let sp = surface_params(surface);
                        let (ua, ub) = ((axis + 1) % 3, (axis + 2) % 3);
                        let area = (max[ua] - min[ua]) * (max[ub] - min[ub]);
                        let key = self.patch_key(obj, &sp);
                        let n = self.draw_count(area * sp.density_m2, rng);
                        for _ in 0..n {
                            let mut p = [0.0; 3];
                            p[axis] = plane;
                            p[ua] = rng.range(min[ua], max[ua]);
                            p[ub] = rng.range(min[ub], max[ub]);
                            if !rng.chance(Self::patch_accept(key, p)) {
                                continue;
                            }
                            if let Some(rec) =
                                self.try_point(oi, obj, p, normal, &sp, surface, &near, rng, scr)
                            {
                                out.push(rec);
                            }
                        }
                    }
                }
                Shape::Sphere { center, radius } => {
                    let sp = surface_params(prim.surface);
                    let key = self.patch_key(obj, &sp);
                    let area = 4.0 * std::f64::consts::PI * radius * radius;
                    let n = self.draw_count(area * sp.density_m2, rng);
                    for _ in 0..n {
                        let u = rng.unit_vector();
                        let p = [
                            center[0] + radius * u[0],
                            center[1] + radius * u[1],
                            center[2] + radius * u[2],
                        ];
                        if !rng.chance(Self::patch_accept(key, p)) {
                            continue;
                        }
                        if let Some(rec) =
                            self.try_point(oi, obj, p, u, &sp, prim.surface, &near, rng, scr)
                        {
                            out.push(rec);
                        }
                    }
                }
                Shape::Cylinder {
                    center,
                    radius,
                    z_min,
                    z_max,
                } => {
                    let sp = surface_params(prim.surface);
                    let key = self.patch_key(obj, &sp);
                    let area = std::f64::consts::TAU * radius * (z_max - z_min);
                    let n = self.draw_count(area * sp.density_m2, rng);
                    for _ in 0..n {
                        let a = rng.range(0.0, std::f64::consts::TAU);
                        let (s, c) = a.sin_cos();
                        let p = [
                            center[0] + radius * c,
                            center[1] + radius * s,
                            rng.range(z_min, z_max),
                        ];
                        if !rng.chance(Self::patch_accept(key, p)) {
                            continue;
                        }
                        if let Some(rec) = self.try_point(
                            oi,
                            obj,
                            p,
                            [c, s, 0.0],
                            &sp,
                            prim.surface,
                            &near,
                            rng,
                            scr,
                        ) {
                            out.push(rec);
                        }
                    }
                }
            }
        }
        scr.near = near;
        out
    }

    fn sample_ground(
        &self,
        oi: u32,
        rect: &Rect,
        rng: &mut SynthRng,
        scr: &mut Scratch,
    ) -> Vec<PointRec> {
        let mut out = Vec::new();
        let obj = &self.scene.objects[oi as usize];
        let max_range = surface_params(Surface::Yard)
            .max_range_m
            .max(surface_params(Surface::Marking).max_range_m);
        let mut near = std::mem::take(&mut scr.near);
        self.near_sequences(
            [rect.x0, rect.y0, 0.0],
            [rect.x1, rect.y1, 0.0],
            max_range,
            &mut near,
        );
        if near.is_empty() {
            scr.near = near;
            return out;
        }
        let classes = [
            Surface::Road,
            Surface::Marking,
            Surface::Pavement,
            Surface::Yard,
        ];
        let rho_max = classes
            .iter()
            .map(|&s| surface_params(s).density_m2)
            .fold(0.0, f64::max);
        let n = self.draw_count(rect.area() * rho_max, rng);
        let up = [0.0, 0.0, 1.0];
        for _ in 0..n {
            let p = [
                rng.range(rect.x0, rect.x1),
                rng.range(rect.y0, rect.y1),
                0.0,
            ];
            let surface = self.scene.ground_surface(p[0], p[1]);
            let sp = surface_params(surface);
            let key = self.patch_key(obj, &sp) ^ surface as u64;
            if !rng.chance(sp.density_m2 / rho_max * Self::patch_accept(key, p)) {
                continue;
            }
            if self.grid.inside_any(&self.scene.prims, p) {
                continue;
            }
            if let Some(rec) = self.try_point(oi, obj, p, up, &sp, surface, &near, rng, scr) {
                out.push(rec);
            }
        }
        scr.near = near;
        out
    }

    /// How many candidates to draw for an expected count (density factor and patch maximum
    /// included): the integer part plus one with the fractional part's probability.
    fn draw_count(&self, expected_at_unit_density: f64, rng: &mut SynthRng) -> usize {
        let e = expected_at_unit_density * self.density * PATCH_MAX;
        let base = e.floor();
        base as usize + usize::from(rng.chance(e - base))
    }

    /// Every image that can see local point `p` with normal `n` (ignoring occlusion).
    fn gather_views(
        &self,
        p: [f64; 3],
        n: [f64; 3],
        sp: &SurfaceParams,
        near: &[NearSeq],
        out: &mut Vec<CandView>,
    ) {
        out.clear();
        let t = self.trav;
        let r2 = sp.max_range_m * sp.max_range_m;
        let cos_inc_min = MAX_INCIDENCE_DEG.to_radians().cos();
        let yaw = t.yaw_fwd_rad;
        let az = AZIMUTH_SLACK_DEG.to_radians();
        let (tan_lo, tan_hi) = ((yaw - az).tan(), (yaw + az).tan());
        let dz = p[2] - CAMERA_HEIGHT_M;
        // Elevation limit: horizontal distance at least |dz| / tan(limit).
        let elev = if dz > 0.0 {
            t.pitch_rad + ELEVATION_SLACK_DEG.to_radians()
        } else {
            ELEVATION_SLACK_DEG.to_radians() - t.pitch_rad
        };
        let h_min = if elev < std::f64::consts::FRAC_PI_2 {
            dz.abs() / elev.tan()
        } else {
            0.0
        };
        let h_min2 = h_min * h_min;
        for ns in near {
            let seq = &t.sequences[ns.seq as usize];
            let (a, q) = seq.axis.split(p);
            let dq = q - seq.lateral;
            let d_lat = dq.abs();
            if dq * dq + dz * dz > r2 {
                continue;
            }
            // Points on the right of the vehicle are seen by camera 1, on the left by camera 0.
            let cam: u32 = if dq * seq.right_sign > 0.0 { 1 } else { 0 };
            let ra = (r2 - dq * dq).max(0.0).sqrt();
            let lo = (d_lat * tan_lo - 1.0).max(-ra);
            let hi = (d_lat * tan_hi + 1.0).min(ra);
            if lo > hi {
                continue;
            }
            let base = (a - seq.s0) * seq.dir;
            let k0 = ((base - hi) / seq.spacing).floor().max(0.0);
            let k1 = ((base - lo) / seq.spacing)
                .ceil()
                .min(seq.n_frames as f64 - 1.0);
            if k0 > k1 {
                continue;
            }
            for k in k0 as u32..=k1 as u32 {
                let delta = base - k as f64 * seq.spacing;
                if delta * delta + dq * dq < h_min2 {
                    continue;
                }
                let vi = seq.first_view + 2 * k + cam;
                let v: &View = &t.views[vi as usize];
                let d = [v.c[0] - p[0], v.c[1] - p[1], v.c[2] - p[2]];
                let dist2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                if dist2 > r2 || dist2 < 0.25 {
                    continue;
                }
                let dist = dist2.sqrt();
                let dir = [d[0] / dist, d[1] / dist, d[2] / dist];
                let cos_inc = dir[0] * n[0] + dir[1] * n[1] + dir[2] * n[2];
                if cos_inc < cos_inc_min {
                    continue;
                }
                let pc = v.to_cam(p);
                if pc[2] < 0.5 {
                    continue;
                }
                let cam_model = &self.cameras[v.cam as usize];
                let Some(px) = cam_model.project(pc) else {
                    continue;
                };
                if !inside(cam_model, px, BORDER_PX) {
                    continue;
                }
                out.push(CandView {
                    view: vi,
                    dist,
                    dir,
                    cos_inc,
                });
            }
        }
    }

    /// Decides whether a candidate becomes a point, and makes it.
    #[allow(clippy::too_many_arguments)]
    fn try_point(
        &self,
        oi: u32,
        obj: &Object,
        p: [f64; 3],
        n: [f64; 3],
        sp: &SurfaceParams,
        surface: Surface,
        near: &[NearSeq],
        rng: &mut SynthRng,
        scr: &mut Scratch,
    ) -> Option<PointRec> {
        let mut views = std::mem::take(&mut scr.views);
        let mut kept = std::mem::take(&mut scr.kept);
        self.gather_views(p, n, sp, near, &mut views);
        let rec = self.track_and_noise(oi, obj, p, sp, surface, &views, &mut kept, rng);
        scr.views = views;
        scr.kept = kept;
        rec
    }

    #[allow(clippy::too_many_arguments)]
    fn track_and_noise(
        &self,
        oi: u32,
        obj: &Object,
        p: [f64; 3],
        sp: &SurfaceParams,
        surface: Surface,
        views: &[CandView],
        kept: &mut Vec<CandView>,
        rng: &mut SynthRng,
    ) -> Option<PointRec> {
        kept.clear();
        if views.len() < 2 {
            return None;
        }
        // The feature's matchable window around a reference view.
        let reference = views[rng.below(views.len() as u64) as usize];
        // Nearer features are matchable over a wider change of viewpoint (they are larger in
        // the images and better resolved), so nearer surfaces get longer tracks.
        let near_gain = (WINDOW_REF_M / reference.dist).clamp(0.4, 3.0);
        let window = (rng.lognormal(sp.window_deg, 0.75) * near_gain)
            .clamp(1.5, 75.0)
            .to_radians();
        let cos_window = window.cos();
        let scale_window = (1.25 + rng.lognormal(0.6, 0.6)).min(6.0);
        for v in views {
            let cos_a = v.dir[0] * reference.dir[0]
                + v.dir[1] * reference.dir[1]
                + v.dir[2] * reference.dir[2];
            if cos_a < cos_window {
                continue;
            }
            let ratio = v.dist / reference.dist;
            if ratio > scale_window || ratio * scale_window < 1.0 {
                continue;
            }
            let p_det = sp.p_detect * (-v.dist / sp.falloff_m).exp() * v.cos_inc.max(0.0).sqrt();
            if !rng.chance(p_det) {
                continue;
            }
            let c = self.trav.views[v.view as usize].c;
            if self.grid.occluded(&self.scene.prims, c, p, 0.02, true) {
                continue;
            }
            kept.push(*v);
        }
        if kept.len() < 2 {
            return None;
        }
        // Triangulation angle (largest angle from either end of the track).
        let (first, last) = (kept[0].dir, kept[kept.len() - 1].dir);
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        let min_cos = kept
            .iter()
            .map(|v| dot(v.dir, first).min(dot(v.dir, last)))
            .fold(1.0, f64::min);
        if min_cos > MIN_TRIANGULATION_DEG.to_radians().cos() {
            return None;
        }
        // Triangulation noise: depth error ~ sigma_px d^2 / (f B), lateral ~ sigma_px d / f.
        let views_all = &self.trav.views;
        let c0 = views_all[kept[0].view as usize].c;
        let c1 = views_all[kept[kept.len() - 1].view as usize].c;
        let mut baseline: f64 = 0.0;
        let mut mean_c = [0.0; 3];
        let mut mean_d = 0.0;
        for v in kept.iter() {
            let c = views_all[v.view as usize].c;
            baseline = baseline.max(dist(c, c0)).max(dist(c, c1));
            for k in 0..3 {
                mean_c[k] += c[k];
            }
            mean_d += v.dist;
        }
        let m = kept.len() as f64;
        let mean_c = [mean_c[0] / m, mean_c[1] / m, mean_c[2] / m];
        let mean_d = mean_d / m;
        let sigma_px = rng.lognormal(0.6, 0.3).clamp(0.3, 1.2);
        let f_px = self.cameras[0].focal_lengths_px().map_or(1130.0, |f| f[0]);
        let sigma_depth =
            (1.5 * sigma_px * mean_d * mean_d / (f_px * baseline.max(0.3))).clamp(0.005, 2.0);
        let sigma_lat = sigma_px * mean_d / f_px + 0.003;
        let u = super::traverse::normalize([p[0] - mean_c[0], p[1] - mean_c[1], p[2] - mean_c[2]]);
        let helper = if u[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let e1 = super::traverse::normalize(super::traverse::cross(u, helper));
        let e2 = super::traverse::cross(u, e1);
        let (nd, n1, n2) = (
            rng.normal_clipped(sigma_depth),
            rng.normal_clipped(sigma_lat),
            rng.normal_clipped(sigma_lat),
        );
        let mut q = [0.0; 3];
        for k in 0..3 {
            q[k] =
                p[k] + nd * u[k] + n1 * e1[k] + n2 * e2[k] + rng.normal_clipped(sp.extra_noise_m);
        }
        let xyz_true = self.world.local_to_world(q);
        let xyz_stored = if self.trav.epoch == Epoch::After {
            self.drift.apply(xyz_true)
        } else {
            xyz_true
        };
        // Observations: the stored point in the stored poses, plus pixel noise.
        let mut obs = Vec::with_capacity(kept.len());
        let mut err_sum = 0.0;
        for v in kept.iter() {
            let view = &views_all[v.view as usize];
            let cam = &self.cameras[view.cam as usize];
            let pc = view.pose_stored.cam_from_world(xyz_stored);
            let Some(px) = cam.project(pc) else { continue };
            let (ex, ey) = (rng.normal_clipped(sigma_px), rng.normal_clipped(sigma_px));
            let xy = [px[0] + ex, px[1] + ey];
            if !cam.in_image(xy) {
                continue;
            }
            err_sum += ex.hypot(ey);
            obs.push((v.view, xy));
        }
        if obs.len() < 2 {
            return None;
        }
        let error_px = err_sum / obs.len() as f64;
        let rgb = point_colour(obj.rgb, surface, rng);
        Some(PointRec {
            object: oi,
            xyz_true,
            xyz_stored,
            rgb,
            error_px,
            obs,
        })
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Whether a pixel lies inside the image with `border` pixels to spare.
pub(crate) fn inside(cam: &Camera, px: [f64; 2], border: f64) -> bool {
    px[0] >= border
        && px[1] >= border
        && px[0] <= cam.width as f64 - border
        && px[1] <= cam.height as f64 - border
}

/// A point's colour: the object's, tinted by the surface class, with some noise.
fn point_colour(base: [u8; 3], surface: Surface, rng: &mut SynthRng) -> [u8; 3] {
    let tint: [f64; 3] = match surface {
        Surface::Marking => [250.0, 250.0, 245.0],
        Surface::Pavement => [165.0, 162.0, 155.0],
        Surface::Bark => [95.0, 70.0, 50.0],
        Surface::PlainWall => [
            base[0] as f64 * 0.9,
            base[1] as f64 * 0.9,
            base[2] as f64 * 0.9,
        ],
        _ => [base[0] as f64, base[1] as f64, base[2] as f64],
    };
    let j = rng.range(-18.0, 18.0);
    tint.map(|c| (c + j).clamp(0.0, 255.0) as u8)
}
