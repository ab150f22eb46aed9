//! Visibility stages: the paper's field-of-view check and, beyond the paper, evidence of
//! absence by free-space ray traversal.
//!
//! Where it sits: stage 7 of [`super::compare_clouds`] (after the threshold and the
//! isolated-point test of [`super::detect`], before repopulation) and the visibility gate of
//! stage 8's fill. The other traversal's cameras come warped by the registration
//! ([`super::warp_views`]), its rays from the COLMAP tracks, or from a LiDAR epoch's sensor
//! positions (`store::sensors`), both in the store's `track_images`.
//!
//! *Field of view* (paper): a changed point of epoch A is kept only if some camera of epoch B
//! has it in front, inside the image and within range. It has no notion of occlusion: a
//! facade seen only from a street that B skipped still falls inside some frustum of a
//! cross-street camera of B.
//!
//! *Free space* (ours): a changed point of A is kept only if B *saw through* its place: some
//! ray from a camera of B to one of B's own reconstructed points (the COLMAP track says which
//! image saw which point) passes through the voxel holding the point, ending at least
//! `margin_m` beyond it. Only the voxels that hold candidate points are counted, so memory is
//! bounded by the candidates of the tile, not by the rays; each ray is walked voxel by voxel
//! (Amanatides & Woo) in parallel with per-worker counters summed at the end (deterministic).

use std::collections::{HashMap, HashSet};
use std::hash::BuildHasherDefault;

use rayon::prelude::*;

use super::keybox::{floor_i64, KeyBox};
use super::knn::{sub, LocalTree};
use super::View;
use crate::camera::Camera;
use crate::sfm::PreparedPose;
use crate::tiling::VoxelHasher;

/// Cameras [`seen_by`] tries before it searches the whole range.
const NEAR_VIEWS_FIRST: usize = 8;
/// How far behind a camera (along its viewing axis) [`seen_by`] refuses a point without
/// projecting it, metres: well above the rounding of either depth, well below any distance
/// that matters.
const BEHIND_M: f64 = 1e-3;

/// What a camera must satisfy to count as seeing a point in [`seen_by`].
#[derive(Debug, Clone, Copy)]
pub struct ViewTest {
    /// Largest camera-to-point distance, metres.
    pub range_m: f64,
    /// Largest angle between the viewing ray and the point's (unoriented) surface normal,
    /// degrees; 90: no test. Points with a degenerate normal are not tested.
    pub max_incidence_deg: f64,
    /// Cameras that must see the point (the paper: 1).
    pub min_views: usize,
    /// Largest angle between the point's outward normal (where [`seen_by`] is given one) and
    /// the direction to the camera, degrees; 180: no test.
    pub max_facing_deg: f64,
}

/// What [`seen_by`] finds for one point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Seen {
    /// Enough cameras see it, whichever side of its surface they stand on.
    pub any: bool,
    /// Enough of them also stand in front of its surface (the same as `any` where `outward`
    /// gives no normal).
    pub front: bool,
}

/// A traversal's views as the field-of-view check reads them, worked out once per
/// comparison direction rather than per check: each camera's centre, projection-ready pose,
/// viewing axis and off-axis bound, and a tree over the centres.
pub struct ViewIndex<'a> {
    views: &'a [View],
    centres: Vec<[f64; 3]>,
    poses: Vec<PreparedPose>,
    axes: Vec<[f64; 3]>,
    /// Per view, the square of its camera's [`Camera::max_off_axis_tan`] (`None`: no bound).
    off_axis_sq: Vec<Option<f64>>,
    tree: LocalTree,
    /// Whether the traversal has cameras, here or elsewhere ([`ViewIndex::with_epoch_views`]).
    epoch_has_views: bool,
}

impl<'a> ViewIndex<'a> {
    /// The index of `views`, its tree relative to `origin`.
    pub fn new(views: &'a [View], origin: [f64; 3]) -> Self {
        let centres: Vec<[f64; 3]> = views.iter().map(|v| v.pose.center()).collect();
        let tree = LocalTree::new(&centres, origin);
        ViewIndex {
            views,
            poses: views.iter().map(|v| v.pose.prepared()).collect(),
            axes: views.iter().map(|v| v.pose.viewing_direction()).collect(),
            off_axis_sq: off_axis_bounds_sq(views),
            epoch_has_views: !views.is_empty(),
            centres,
            tree,
        }
    }

    /// The index, for a traversal that has cameras (`has`) whether or not any of them is
    /// among these views (a tile no camera of it comes near): the field-of-view check then
    /// runs, and finds nothing in view.
    pub fn with_epoch_views(mut self, has: bool) -> Self {
        self.epoch_has_views = has || !self.views.is_empty();
        self
    }

    /// Whether the traversal has cameras, here or elsewhere: whether the field-of-view check
    /// runs against these views.
    pub fn epoch_has_views(&self) -> bool {
        self.epoch_has_views
    }

    /// Whether there are no views.
    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// The views' camera centres, in their order.
    pub fn centres(&self) -> &[[f64; 3]] {
        &self.centres
    }
}

/// Per view, the square of its camera's [`Camera::max_off_axis_tan`], worked out once per
/// distinct camera (views share their camera's id; a model with one camera per image has
/// as many as views).
fn off_axis_bounds_sq(views: &[View]) -> Vec<Option<f64>> {
    let mut known: HashMap<u32, Vec<(&Camera, Option<f64>)>> = HashMap::new();
    views
        .iter()
        .map(|v| {
            let same_id = known.entry(v.camera.id).or_default();
            match same_id.iter().find(|(c, _)| **c == v.camera) {
                Some(&(_, b)) => b,
                None => {
                    let b = v.camera.max_off_axis_tan().map(|t| t * t);
                    same_id.push((&v.camera, b));
                    b
                }
            }
        })
        .collect()
}

/// The occlusion test of [`seen_by`]: the other epoch's voxels, and per point whether the
/// far part applies (`None`: to no point).
#[derive(Clone, Copy)]
pub struct Occlusion<'a> {
    pub grid: &'a Occupancy,
    pub far_tested: Option<&'a [bool]>,
}

/// The paper's field-of-view check, with a viewing-angle test and a number of views beyond
/// it: for each point, whether at least `test.min_views` views have it in front of the
/// camera, inside the image, within `test.range_m` of the camera centre (or the point's own
/// range, where `ranges_m` gives one per point) and, where
/// `normals` gives the point's surface normal, at most `test.max_incidence_deg` from it. A
/// surface seen only at a grazing angle, or by a single image, is one SfM does not
/// reconstruct, so its absence from the other epoch is no evidence of a change.
///
/// Where `outward` gives a point's normal turned towards the cameras that reconstructed it
/// (zero: unknown), a camera behind that surface, farther than `test.max_facing_deg` from the
/// normal, does not count either: it would look at the back of a facade, through the
/// building.
///
/// Where `occlusion` is given, a camera counts only if its line of sight to the point
/// crosses none of its grid's voxels near the point ([`Occupancy::blocked`]), and, where its
/// `far_tested` says so for the point, none of the far voxels farther back
/// ([`Occupancy::with_far`]).
///
/// A camera's field of view ends at the rays of its image's border (with
/// [`Camera::max_off_axis_tan`]'s margin): a ray beyond them is refused before the
/// projection, which would also refuse it, except past the fold of a strong distortion,
/// where it would map a ray no pixel sees back into the image.
///
/// Returns, per point, whether enough cameras see it at all ([`Seen::any`]) and whether
/// enough of them also pass the facing test ([`Seen::front`]), in one pass over the cameras.
pub fn seen_by(
    points: &[[f64; 3]],
    normals: Option<&[[f32; 3]]>,
    outward: Option<&[[f32; 3]]>,
    index: &ViewIndex<'_>,
    test: &ViewTest,
    occlusion: Option<Occlusion<'_>>,
    ranges_m: Option<&[f64]>,
) -> Vec<Seen> {
    let ViewIndex {
        views,
        centres,
        poses,
        axes,
        off_axis_sq,
        tree,
        ..
    } = index;
    let cos_min = test.max_incidence_deg.to_radians().cos();
    let incidence = test.max_incidence_deg < 90.0;
    let cos_facing = test.max_facing_deg.to_radians().cos();
    let need = test.min_views.max(1);
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let p = points[i];
            let range_m = ranges_m.map_or(test.range_m, |r| r[i]);
            let far_test = occlusion.is_some_and(|o| o.far_tested.is_some_and(|f| f[i]));
            let range_sq = range_m * range_m;
            let n = normals.map(|n| n[i]).filter(|n| *n != [0.0; 3]);
            let out = outward
                .map(|o| o[i])
                .filter(|o| *o != [0.0; 3] && test.max_facing_deg < 180.0);
            let cos_to = |d: [f64; 3], n: [f32; 3]| {
                let len = length(d);
                let dot = d[0] * n[0] as f64 + d[1] * n[1] as f64 + d[2] * n[2] as f64;
                (len > 0.0).then(|| dot / len)
            };
            // Whether camera `c` stands in front of the point's surface (true where there is
            // no facing test for it).
            let faces = |c: usize| {
                out.is_none_or(|o| cos_to(sub(centres[c], p), o).is_some_and(|c| c >= cos_facing))
            };
            // Whether camera `c` sees the point, whichever side of its surface it stands on.
            let sees = |c: usize| {
                let v = &views[c];
                let d = sub(centres[c], p);
                // A point clearly behind the camera (its depth along the viewing axis below
                // -1 mm; the projection's own depth differs from this one by rounding, far
                // below that) is refused here, before the projection would refuse it.
                let a = axes[c];
                let along = d[0] * a[0] + d[1] * a[1] + d[2] * a[2];
                if along > BEHIND_M {
                    return false;
                }
                // Nor is a point farther off the axis than any ray of the image (the bound
                // has room for the rounding of this lateral distance): most cameras in range
                // look elsewhere, and this costs less than the projection.
                if off_axis_sq[c].is_some_and(|t_sq| {
                    let lateral_sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - along * along;
                    lateral_sq > t_sq * along * along
                }) {
                    return false;
                }
                let grazing_ok = !incidence
                    || n.is_none_or(|n| cos_to(d, n).is_some_and(|c| c.abs() >= cos_min));
                grazing_ok
                    && v.camera
                        .project(poses[c].cam_from_world(p))
                        .is_some_and(|px| v.camera.in_image(px))
                    && occlusion.is_none_or(|o| !o.grid.blocked(centres[c], p, far_test))
            };
            // Counts of cameras that see it, and that see it from the front; true once both
            // are enough.
            let add = |count: &mut (usize, usize), c: usize| {
                let f = faces(c);
                // A camera behind the surface adds to the first count only: once that has
                // enough, it is not projected, nor its line of sight walked (a facade's
                // candidates that the cameras across the street see all have enough there).
                if count.0 >= need && !f {
                    return false;
                }
                let s = sees(c);
                count.0 += usize::from(s);
                count.1 += usize::from(s && f);
                count.0 >= need && count.1 >= need
            };
            // The nearest cameras first (they see most points); then every camera in range,
            // unsorted: the counts do not depend on the order. (Skipping the nearest ones in
            // the second pass saves nothing measurable: most points stop in the first.)
            let mut count = (0, 0);
            let all_tried = tree.with_nearest(p, NEAR_VIEWS_FIRST, |near| {
                for &(c, d_sq) in near {
                    if d_sq <= range_sq && add(&mut count, c) {
                        break;
                    }
                }
                near.len() < NEAR_VIEWS_FIRST || near.last().is_some_and(|&(_, d)| d > range_sq)
            });
            let done = count.0 >= need && count.1 >= need;
            if !done && !all_tried {
                count = (0, 0);
                tree.any_within(p, range_m, |c| add(&mut count, c));
            }
            Seen {
                any: count.0 >= need,
                front: count.1 >= need,
            }
        })
        .collect()
}

/// Whether an RGB colour is vegetation's: its excess green minus excess red index (Meyer &
/// Neto 2008, on chromatic coordinates: `3g - 2.4r - b > 0`) is positive. Foliage is; so are
/// green cars, hoardings and yellow-greens; crane yellows, grey, brown and black are not.
pub fn is_vegetation_colour(c: [u8; 3]) -> bool {
    let [r, g, b] = c.map(f64::from);
    3.0 * g - 2.4 * r - b > 0.0
}

type VoxelMap = HashMap<[i64; 3], usize, BuildHasherDefault<VoxelHasher>>;
type VoxelSet = HashSet<[i64; 3], BuildHasherDefault<VoxelHasher>>;

/// Voxel sides per side of the coarse cells a ray is walked through first: only a ray that
/// crosses a coarse cell holding a candidate voxel is walked voxel by voxel.
const COARSE_FACTOR: i64 = 4;

/// The candidate voxels of [`free_space_hits`]: each voxel's slot, the same voxels as a set
/// (a bit test before the slot's lookup: most voxels a ray crosses hold no candidate), and
/// the coarse cells (`COARSE_FACTOR` voxels a side, on the same grid) that hold them.
struct Targets {
    voxel_m: f64,
    slots: VoxelMap,
    voxels: VoxelBits,
    coarse: VoxelBits,
}

/// The camera-to-point rays of a traversal, not materialised: from the centre of each view
/// in a point's track to the point.
#[derive(Debug, Clone, Copy)]
pub struct RaySet<'a> {
    /// Camera centres, per view.
    pub centres: &'a [[f64; 3]],
    /// The reconstructed points.
    pub points: &'a [[f64; 3]],
    /// Per point, the views that saw it.
    pub tracks: &'a super::Tracks,
}

/// Parameters of [`free_space_hits`].
#[derive(Debug, Clone, Copy)]
pub struct FreeSpaceParams {
    /// Voxel side, metres.
    pub voxel_m: f64,
    /// Length left out at the end of each ray, metres.
    pub margin_m: f64,
    /// Rays longer than this are not walked, metres.
    pub max_range_m: f64,
    /// Only the last `reach_m` of each ray (before its margin) is walked, metres: a tile then
    /// needs the rays of points within that distance of its core only, so the check does
    /// not depend on the tiling.
    pub reach_m: f64,
}

/// For each of `candidates`, the number of rays of `rays` that pass through its voxel and
/// end at least `margin_m` beyond it. Only the rays of points within `reach_m` and a voxel
/// diagonal of some candidate can do so; the others are not walked (a grid of the cells near
/// the candidates says which), so the cost follows the points near the candidates.
pub fn free_space_hits(
    candidates: &[[f64; 3]],
    rays: &RaySet<'_>,
    params: &FreeSpaceParams,
    origin: [f64; 3],
) -> Vec<u32> {
    let v = params.voxel_m.max(1e-3);
    // The voxels are counted from a multiple of the voxel side, so that every tile walks the
    // same world grid whatever its own origin (the occupancy grid is world-aligned too).
    let origin = origin.map(|o| (o / v).floor() * v);
    let key = |p: [f64; 3]| voxel_key(sub(p, origin), v);
    let mut map = VoxelMap::default();
    let mut voxel_of = Vec::with_capacity(candidates.len());
    for &c in candidates {
        let n = map.len();
        let slot = *map.entry(key(c)).or_insert(n);
        voxel_of.push(slot);
    }
    let nvox = map.len();
    if nvox == 0 {
        return vec![0; candidates.len()];
    }
    let targets = Targets {
        voxel_m: v,
        coarse: VoxelBits::new(map.keys().map(|k| k.map(|c| c.div_euclid(COARSE_FACTOR)))),
        voxels: VoxelBits::new(map.keys().copied()),
        slots: map,
    };
    // Bounding box of the candidate voxels: rays are clipped to it before walking.
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    for k in targets.slots.keys() {
        for a in 0..3 {
            lo[a] = lo[a].min(k[a]);
            hi[a] = hi[a].max(k[a]);
        }
    }
    let box_lo = [lo[0] as f64 * v, lo[1] as f64 * v, lo[2] as f64 * v];
    let box_hi = [
        (hi[0] + 1) as f64 * v,
        (hi[1] + 1) as f64 * v,
        (hi[2] + 1) as f64 * v,
    ];
    // A point's rays can reach a candidate only if the point lies within the walked part's
    // length (plus a voxel diagonal) of it. Cells a third of that wide: a point is near when
    // its cell comes within that distance of a candidate's cell, the cells within a ball of
    // offsets around each candidate's (a fraction of the volume of the 27 cells of that
    // width around it, which the test used before). The set holds those cells, so that each
    // point asks once.
    let reach_m = params.reach_m.min(params.max_range_m) + v * 3f64.sqrt();
    let near_m = (reach_m / NEAR_CELLS_PER_REACH as f64).max(v);
    let near_key = |p: [f64; 3]| voxel_key(sub(p, origin), near_m);
    let candidate_cells: VoxelSet = candidates.iter().map(|&c| near_key(c)).collect();
    // (An unbounded reach, which the configuration refuses, makes every point near.)
    let bounded = near_m.is_finite();
    let offsets = if bounded {
        ball_offsets(near_m, reach_m)
    } else {
        Vec::new()
    };
    // (A neighbour beyond the keys' range is no cell any point has.)
    let near_cells = VoxelBits::new(candidate_cells.iter().flat_map(|k| {
        offsets.iter().filter_map(move |o| {
            Some([
                k[0].checked_add(o[0])?,
                k[1].checked_add(o[1])?,
                k[2].checked_add(o[2])?,
            ])
        })
    }));
    let near = |p: [f64; 3]| !bounded || near_cells.contains(&near_key(p));
    let n = rays.points.len().min(rays.tracks.len());
    let counts = (0..n)
        .into_par_iter()
        .with_min_len(4096)
        .fold(
            || vec![0u32; nvox],
            |mut acc, i| {
                let to = rays.points[i];
                if near(to) {
                    for &view in rays.tracks.of(i) {
                        let Some(&from) = rays.centres.get(view as usize) else {
                            continue;
                        };
                        walk_ray(
                            sub(from, origin),
                            sub(to, origin),
                            params,
                            (box_lo, box_hi),
                            &targets,
                            &mut acc,
                        );
                    }
                }
                acc
            },
        )
        .reduce(
            || vec![0u32; nvox],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x = x.saturating_add(y);
                }
                a
            },
        );
    voxel_of.iter().map(|&s| counts[s]).collect()
}

/// Cells of [`free_space_hits`]' near test per walked length: a third.
const NEAR_CELLS_PER_REACH: i64 = 3;

/// The offsets (in cells of side `cell_m`) of the cells whose box comes within `reach_m` of
/// the box of cell (0, 0, 0): those holding a point within `reach_m` of a point of it. The
/// bound has a micrometre to spare for the rounding of the cell keys.
fn ball_offsets(cell_m: f64, reach_m: f64) -> Vec<[i64; 3]> {
    let span = (reach_m / cell_m).ceil() as i64 + 1;
    let limit_sq = (reach_m + 1e-6) * (reach_m + 1e-6);
    let gap = |o: i64| ((o.abs() - 1).max(0) as f64) * cell_m;
    let mut out = Vec::new();
    for x in -span..=span {
        for y in -span..=span {
            for z in -span..=span {
                let (gx, gy, gz) = (gap(x), gap(y), gap(z));
                if gx * gx + gy * gy + gz * gz <= limit_sq {
                    out.push([x, y, z]);
                }
            }
        }
    }
    out
}

/// Walks one ray (local frame) through the voxel grid, counting the candidate voxels it
/// crosses; first through the coarse cells, and voxel by voxel only if it crosses one that
/// holds a candidate. `bounds` is the candidates' box.
fn walk_ray(
    from: [f64; 3],
    to: [f64; 3],
    params: &FreeSpaceParams,
    (box_lo, box_hi): ([f64; 3], [f64; 3]),
    targets: &Targets,
    acc: &mut [u32],
) {
    let v = targets.voxel_m;
    let Some((dir, len, mut t0, mut t1)) = tail(from, to, params.reach_m, params.margin_m) else {
        return;
    };
    if len > params.max_range_m {
        return;
    }
    // Clip the tail to the candidates' box (slab test).
    for a in 0..3 {
        if dir[a].abs() < 1e-12 {
            if from[a] < box_lo[a] || from[a] > box_hi[a] {
                return;
            }
        } else {
            let ta = (box_lo[a] - from[a]) / dir[a];
            let tb = (box_hi[a] - from[a]) / dir[a];
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    if t0 > t1 {
        return;
    }
    let coarse_m = v * COARSE_FACTOR as f64;
    if !walk_voxels(from, dir, t0, t1, coarse_m, |cell| {
        targets.coarse.contains(&cell)
    }) {
        return;
    }
    walk_voxels(from, dir, t0, t1, v, |cell| {
        if targets.voxels.contains(&cell) {
            if let Some(&slot) = targets.slots.get(&cell) {
                acc[slot] = acc[slot].saturating_add(1);
            }
        }
        false
    });
}

/// Visits the voxels (side `v`, in the frame of `from`) that the segment `from + t dir`, `t0 <= t <=
/// t1`, passes through, in order (Amanatides & Woo), until `visit` returns true; returns
/// whether it did. `dir` is a unit vector. The voxel at `t0` is always visited, even when
/// `t0 > t1`: callers clip first.
fn walk_voxels(
    from: [f64; 3],
    dir: [f64; 3],
    t0: f64,
    t1: f64,
    v: f64,
    mut visit: impl FnMut([i64; 3]) -> bool,
) -> bool {
    let start = [
        from[0] + dir[0] * t0,
        from[1] + dir[1] * t0,
        from[2] + dir[2] * t0,
    ];
    let mut cell = [
        floor_i64(start[0] / v),
        floor_i64(start[1] / v),
        floor_i64(start[2] / v),
    ];
    let mut step = [0i64; 3];
    let mut t_max = [f64::INFINITY; 3];
    let mut t_delta = [f64::INFINITY; 3];
    for a in 0..3 {
        if dir[a] > 0.0 {
            step[a] = 1;
            t_max[a] = t0 + ((cell[a] + 1) as f64 * v - start[a]) / dir[a];
            t_delta[a] = v / dir[a];
        } else if dir[a] < 0.0 {
            step[a] = -1;
            t_max[a] = t0 + (cell[a] as f64 * v - start[a]) / dir[a];
            t_delta[a] = -v / dir[a];
        }
    }
    let max_steps = ((t1 - t0) / v * 3.0) as usize + 3;
    for _ in 0..max_steps {
        if visit(cell) {
            return true;
        }
        let a = if t_max[0] < t_max[1] {
            if t_max[0] < t_max[2] {
                0
            } else {
                2
            }
        } else if t_max[1] < t_max[2] {
            1
        } else {
            2
        };
        if t_max[a] > t1 {
            break;
        }
        cell[a] += step[a];
        t_max[a] += t_delta[a];
    }
    false
}

/// The voxels that hold the other epoch's non-ground points: what a camera's line of sight
/// to a place must not cross, near the place, for that camera to count as seeing it. A facade on the
/// far side of a building, or behind another, lies inside the frustum of a camera on the
/// near side, yet that camera never saw it; without this the field-of-view check keeps the
/// facade's points as changes wherever the other drive passed only on the near side.
pub struct Occupancy {
    voxel_m: f64,
    margin_m: f64,
    reach_m: f64,
    cells: VoxelBits,
    /// The far part of a rising line of sight ([`Occupancy::with_far`]).
    far: Option<FarOccupancy>,
}

/// The voxels of every point of the other epoch near a tile, ground included, with their
/// short holes closed ([`VoxelBits::close_gaps`]), and how far before the place a rising line
/// of sight is tested against them.
struct FarOccupancy {
    reach_m: f64,
    cells: VoxelBits,
}

/// How much higher than the camera a place must stand for its line of sight to be tested
/// over the far reach, metres: such a line climbs away from the street, where parked
/// vehicles, hedges and the ground's noise would block a long level one.
pub const FAR_MIN_RISE_M: f64 = 1.0;

/// A set of voxels: a bitset over the voxels' bounding box where that box is small (a
/// tile's: a few hundred thousand voxels, tens of kilobytes; at most 64 bits per key plus
/// 1 MiB, see [`KeyBox`]), else a hash set (scattered clouds, whose box would be mostly empty).
enum VoxelBits {
    Dense(KeyBox<3>, Vec<u64>),
    Sparse(VoxelSet),
}

impl VoxelBits {
    /// The set of `keys` (walked twice: once for their box, once to fill it).
    fn new(keys: impl Iterator<Item = [i64; 3]> + Clone) -> Self {
        const BITS_PER_KEY: u128 = 64;
        const BITS_FLOOR: u128 = 1 << 23;
        match KeyBox::fitting(keys.clone(), BITS_PER_KEY, BITS_FLOOR) {
            Some(b) => {
                let mut bits = vec![0u64; b.len().div_ceil(64)];
                for k in keys {
                    let i = b.index(&k).expect("inside the box");
                    bits[i / 64] |= 1 << (i % 64);
                }
                VoxelBits::Dense(b, bits)
            }
            None => VoxelBits::Sparse(keys.collect()),
        }
    }

    #[inline]
    fn contains(&self, c: &[i64; 3]) -> bool {
        match self {
            VoxelBits::Dense(b, bits) => b
                .index(c)
                .is_some_and(|i| bits[i / 64] >> (i % 64) & 1 == 1),
            VoxelBits::Sparse(set) => set.contains(c),
        }
    }

    /// Every voxel of the set (in no fixed order).
    fn members(&self) -> Vec<[i64; 3]> {
        match self {
            VoxelBits::Dense(b, bits) => {
                let mut out = Vec::new();
                for (w, &word) in bits.iter().enumerate() {
                    let mut rest = word;
                    while rest != 0 {
                        let bit = rest.trailing_zeros() as usize;
                        rest &= rest - 1;
                        out.push(b.key(w * 64 + bit));
                    }
                }
                out
            }
            VoxelBits::Sparse(set) => set.iter().copied().collect(),
        }
    }

    /// Fills every run of empty voxels between two of the set's along a grid axis, or a
    /// horizontal diagonal, that is at most `gap_m` long (a run of `n` voxels along a step of
    /// length `s` is `n s` long; at most [`MAX_GAP_VOXELS`]); a `gap_m` under a step fills
    /// nothing along it. A filled voxel lies on a line between two members, so inside their
    /// box: a surface does not grow past its edges, but its holes and inside corners close.
    fn close_gaps(&mut self, voxel_m: f64, gap_m: f64) {
        let members = self.members();
        let mut fills = Vec::new();
        for axis in GAP_AXES {
            let step_m = voxel_m * ((axis[0].abs() + axis[1].abs() + axis[2].abs()) as f64).sqrt();
            // The longest run this axis fills (the epsilon keeps a gap that is a whole number
            // of steps, 0.6 m / 0.2 m, from rounding down); none for a NaN gap.
            let steps = gap_m / step_m + 1e-9;
            if !(steps >= 1.0) {
                continue;
            }
            let most = steps.floor().min(MAX_GAP_VOXELS as f64) as i64;
            // Keys far out (a coordinate near i64's range) have no neighbours to fill.
            let at = |k: &[i64; 3], t: i64| -> Option<[i64; 3]> {
                Some([
                    k[0].checked_add(t * axis[0])?,
                    k[1].checked_add(t * axis[1])?,
                    k[2].checked_add(t * axis[2])?,
                ])
            };
            for k in &members {
                // The next member along the axis, within the run's length past one voxel.
                let next = (1..=most + 1).find(|&m| at(k, m).is_some_and(|c| self.contains(&c)));
                if let Some(m) = next {
                    fills.extend((1..m).filter_map(|t| at(k, t)));
                }
            }
        }
        match self {
            VoxelBits::Dense(b, bits) => {
                for k in &fills {
                    let i = b.index(k).expect("between two members, inside their box");
                    bits[i / 64] |= 1 << (i % 64);
                }
            }
            VoxelBits::Sparse(set) => set.extend(fills),
        }
    }
}

/// The directions along which [`VoxelBits::close_gaps`] closes holes: the three grid axes
/// and the two horizontal diagonals (a wall that does not run along a grid axis leaves its
/// holes along its own line).
const GAP_AXES: [[i64; 3]; 5] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0]];

/// The longest run of empty voxels `VoxelBits::close_gaps` fills along one direction.
pub const MAX_GAP_VOXELS: u32 = 64;

impl Occupancy {
    /// The voxels (side `voxel_m`) of `points`; a line of sight is tested over its part
    /// between `reach_m` and `margin_m` before the place (none when the reach is shorter
    /// than the margin). The margin spares the place's own surroundings, where registration
    /// leaves the other epoch's surface; it is measured along the line, and the voxel where
    /// the tested part ends may reach up to a voxel diagonal nearer the place. The voxels
    /// tested hold points up to `reach_m` plus a voxel diagonal from the place, which the
    /// tile buffer must cover for the answer not to depend on the tiling
    /// (`tiling::neighbourhood_radii`); the grid is one grid in world coordinates, whatever
    /// the tile, for the same reason.
    pub fn new(points: &[[f64; 3]], voxel_m: f64, margin_m: f64, reach_m: f64) -> Self {
        let voxel_m = voxel_m.max(1e-3);
        let cells = VoxelBits::new(points.iter().map(|&p| voxel_key(p, voxel_m)));
        Occupancy {
            voxel_m,
            margin_m,
            reach_m,
            cells,
            far: None,
        }
    }

    /// Also tests a line of sight to a place at least [`FAR_MIN_RISE_M`] above the camera
    /// (where [`seen_by`] asks for it) between `far_reach_m` and this grid's reach before
    /// the place, against the voxels of `points` (every point of the other epoch there,
    /// ground included: such a line climbs away from the street). An upper facade behind a
    /// tower's near face, or an SfM point left inside the tower, lies more than the near
    /// reach behind the surface the other drive saw; without this a camera looking at the
    /// near facade counts as seeing it. The voxels tested hold points up to `far_reach_m`
    /// plus a voxel diagonal from the place, which `points` must hold wherever the answer is
    /// to be the same from tile to tile. No far test where `far_reach_m` is not beyond the
    /// near reach.
    ///
    /// The far voxels also fill every hole of up to `gap_m` between two of them along a grid
    /// axis or a horizontal diagonal (`VoxelBits::close_gaps`): SfM reconstructs a facade
    /// seen from 50 m in points metres apart, and a line of sight through the gaps between
    /// their voxels would pass the facade. The filled voxels depend on voxels up to `gap_m`
    /// farther, which `points` must hold as well.
    pub fn with_far<'p>(
        mut self,
        points: impl Iterator<Item = &'p [f64; 3]> + Clone,
        far_reach_m: f64,
        gap_m: f64,
    ) -> Self {
        let v = self.voxel_m;
        self.far = (far_reach_m > self.reach_m).then(|| {
            let mut cells = VoxelBits::new(points.map(|&p| voxel_key(p, v)));
            cells.close_gaps(v, gap_m);
            FarOccupancy {
                reach_m: far_reach_m,
                cells,
            }
        });
        self
    }

    /// Whether the segment from `eye` to `place` (world), within its last `reach_m` but
    /// not its last `margin_m`, passes through an occupied voxel; or, with `far_test` and a
    /// place at least [`FAR_MIN_RISE_M`] above the eye, within its last far reach but not
    /// its last `reach_m`, through a voxel of the far grid ([`Occupancy::with_far`]).
    pub fn blocked(&self, eye: [f64; 3], place: [f64; 3], far_test: bool) -> bool {
        let walk = |cells: &VoxelBits, reach_m: f64, margin_m: f64| {
            tail(eye, place, reach_m, margin_m).is_some_and(|(dir, _, t0, t1)| {
                walk_voxels(eye, dir, t0, t1, self.voxel_m, |cell| cells.contains(&cell))
            })
        };
        walk(&self.cells, self.reach_m, self.margin_m)
            || self.far.as_ref().is_some_and(|far| {
                far_test
                    && place[2] - eye[2] >= FAR_MIN_RISE_M
                    && walk(&far.cells, far.reach_m, self.reach_m.max(self.margin_m))
            })
    }
}

/// The part of the segment `from` -> `to` that the visibility tests walk: its last `reach_m`
/// but not its last `margin_m`, as the unit direction, the segment's length and the distances
/// `t0 <= t1` from `from`; `None` when that part is empty (the reach shorter than the margin,
/// or the segment not longer than the margin).
fn tail(
    from: [f64; 3],
    to: [f64; 3],
    reach_m: f64,
    margin_m: f64,
) -> Option<([f64; 3], f64, f64, f64)> {
    let d = sub(to, from);
    let len = length(d);
    if !(len.is_finite() && len > margin_m) {
        return None;
    }
    let (t0, t1) = ((len - reach_m).max(0.0), len - margin_m);
    (t0 <= t1).then(|| ([d[0] / len, d[1] / len, d[2] / len], len, t0, t1))
}

/// The Euclidean length of `d`.
fn length(d: [f64; 3]) -> f64 {
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// The voxel (side `v`) of a position.
fn voxel_key(r: [f64; 3], v: f64) -> [i64; 3] {
    [
        floor_i64(r[0] / v),
        floor_i64(r[1] / v),
        floor_i64(r[2] / v),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Camera, CameraModel};
    use crate::sfm::Pose;

    /// Per point, whether [`seen_by`] counts it seen with the facing test.
    fn front_of(seen: Vec<Seen>) -> Vec<bool> {
        seen.into_iter().map(|s| s.front).collect()
    }

    #[test]
    fn fov_check_with_a_pinhole() {
        // Camera at the origin looking along +z, 640x480, f = 500.
        let view = View {
            camera: Camera {
                id: 1,
                model: CameraModel::Pinhole,
                width: 640,
                height: 480,
                params: vec![500.0, 500.0, 320.0, 240.0],
            },
            pose: Pose::identity(),
        };
        let pts = [
            [0.0, 0.0, 10.0],  // ahead: seen
            [0.0, 0.0, -10.0], // behind
            [30.0, 0.0, 10.0], // outside the image (u = 1820)
            [0.0, 0.0, 150.0], // beyond range
        ];
        let paper = ViewTest {
            range_m: 100.0,
            max_incidence_deg: 90.0,
            min_views: 1,
            max_facing_deg: 180.0,
        };
        let seen = front_of(seen_by(
            &pts,
            None,
            None,
            &ViewIndex::new(std::slice::from_ref(&view), [0.0; 3]),
            &paper,
            None,
            None,
        ));
        assert_eq!(seen, vec![true, false, false, false]);
        // The viewing angle: a wall facing the camera is seen, one seen edge-on (its normal
        // across the ray) is not; a degenerate normal is not tested.
        let ahead = [[0.0, 0.0, 10.0]; 3];
        let normals = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0; 3]];
        let angle = ViewTest {
            max_incidence_deg: 75.0,
            ..paper
        };
        let seen = front_of(seen_by(
            &ahead,
            Some(&normals),
            None,
            &ViewIndex::new(std::slice::from_ref(&view), [0.0; 3]),
            &angle,
            None,
            None,
        ));
        assert_eq!(seen, vec![true, false, true]);
        // The number of views: one camera does not make two.
        let two = ViewTest {
            min_views: 2,
            ..paper
        };
        assert_eq!(
            front_of(seen_by(
                &ahead,
                None,
                None,
                &ViewIndex::new(std::slice::from_ref(&view), [0.0; 3]),
                &two,
                None,
                None,
            )),
            vec![false; 3]
        );
        let beside = View {
            pose: Pose {
                tvec: [-1.0, 0.0, 0.0],
                ..Pose::identity()
            },
            ..view.clone()
        };
        assert_eq!(
            front_of(seen_by(
                &ahead,
                None,
                None,
                &ViewIndex::new(&[view.clone(), beside], [0.0; 3]),
                &two,
                None,
                None,
            )),
            vec![true; 3]
        );
        // The facing test: a surface whose own cameras saw it from +z (outward normal +z)
        // lies with its back to this camera at the origin; one seen from -z faces it, one
        // tilted 80 degrees away still has the camera in front of its plane, and an unknown
        // side (zero) is not tested.
        let tilted = [0.0, (80f32).to_radians().sin(), -(80f32).to_radians().cos()];
        let sides = [[0.0; 3], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], tilted];
        let ahead = [[0.0, 0.0, 10.0]; 4];
        let front = ViewTest {
            max_facing_deg: 90.0,
            ..paper
        };
        let one = [view.clone()];
        let seen = |test: &ViewTest| {
            front_of(seen_by(
                &ahead,
                None,
                Some(&sides),
                &ViewIndex::new(&one, [0.0; 3]),
                test,
                None,
                None,
            ))
        };
        assert_eq!(seen(&front), vec![true, true, false, true]);
        assert_eq!(
            seen(&ViewTest {
                max_facing_deg: 60.0,
                ..paper
            }),
            vec![true, true, false, false]
        );
        assert_eq!(seen(&paper), vec![true; 4]);
    }

    /// A strong barrel distortion folds rays far off the axis back into the image; the
    /// check refuses them (no pixel sees them) and keeps the rays of the image.
    #[test]
    fn rays_past_the_fold_are_not_seen() {
        let view = View {
            camera: Camera {
                id: 1,
                model: CameraModel::SimpleRadial,
                width: 640,
                height: 480,
                params: vec![500.0, 320.0, 240.0, -0.1],
            },
            pose: Pose::identity(),
        };
        // tan 3 off the axis: r (1 - 0.1 r^2) = 0.3, well inside the image once folded.
        let folded = [30.0, 0.0, 10.0];
        let px = view.camera.project(folded).unwrap();
        assert!(
            view.camera.in_image(px),
            "the projection alone lets it in: {px:?}"
        );
        let pts = [folded, [5.0, 0.0, 10.0], [0.0, 0.0, 10.0]];
        let test = ViewTest {
            range_m: 100.0,
            max_incidence_deg: 90.0,
            min_views: 1,
            max_facing_deg: 180.0,
        };
        let index = ViewIndex::new(std::slice::from_ref(&view), [0.0; 3]);
        let seen = front_of(seen_by(&pts, None, None, &index, &test, None, None));
        assert_eq!(seen, vec![false, true, true]);
    }

    /// Two points within the reach lie in cells whose offset the ball holds, and the ball
    /// holds well under the cube of offsets around it.
    #[test]
    fn ball_offsets_hold_every_pair_within_reach() {
        use crate::synth::rng::hash_unit;
        let (cell_m, reach_m) = (13.73 / 3.0, 13.73);
        let offsets: HashSet<[i64; 3]> = ball_offsets(cell_m, reach_m).into_iter().collect();
        assert!(
            offsets.len() < 9 * 9 * 9 * 6 / 10,
            "{} offsets",
            offsets.len()
        );
        for i in 0..20_000 {
            let u = |a| hash_unit(41, i, a, 0);
            let p = [u(0) * 300.0 - 150.0, u(1) * 300.0 - 150.0, u(2) * 40.0];
            // A direction and a length up to the reach (the last quarter at it exactly).
            let d = [u(3) - 0.5, u(4) - 0.5, u(5) - 0.5];
            let len = length(d);
            let r = if i % 4 == 0 { reach_m } else { u(6) * reach_m };
            let q = [0, 1, 2].map(|a| p[a] + d[a] / len * r);
            if length(sub(q, p)) > reach_m {
                continue;
            }
            let (kp, kq) = (voxel_key(p, cell_m), voxel_key(q, cell_m));
            let o = [kq[0] - kp[0], kq[1] - kp[1], kq[2] - kp[2]];
            assert!(
                offsets.contains(&o),
                "{p:?} and {q:?}: offset {o:?} missing"
            );
        }
    }

    /// The bitset of a small box and the hash set of a scattered one hold the same voxels.
    #[test]
    fn voxel_bits_dense_and_sparse_agree() {
        let keys: Vec<[i64; 3]> = (0..500i64)
            .map(|i| [i % 17 - 8, (i * 7) % 23 - 3, (i * 13) % 5])
            .collect();
        let dense = VoxelBits::new(keys.iter().copied());
        assert!(matches!(dense, VoxelBits::Dense(..)));
        let mut far = keys.clone();
        far.push([i64::MAX, 0, i64::MIN]);
        let sparse = VoxelBits::new(far.iter().copied());
        assert!(matches!(sparse, VoxelBits::Sparse(_)));
        let set: HashSet<[i64; 3]> = keys.iter().copied().collect();
        for x in -10..10 {
            for y in -5..22 {
                for z in -1..7 {
                    let c = [x, y, z];
                    assert_eq!(dense.contains(&c), set.contains(&c), "{c:?}");
                    assert_eq!(sparse.contains(&c), set.contains(&c), "{c:?}");
                }
            }
        }
        assert!(!dense.contains(&[i64::MAX, 0, i64::MIN]));
        assert!(sparse.contains(&[i64::MAX, 0, i64::MIN]));
        assert!(!VoxelBits::new(std::iter::empty()).contains(&[0, 0, 0]));
    }

    #[test]
    fn lines_of_sight_through_occupied_voxels_are_blocked() {
        // A wall at x = 10 (y, z in 0..4); the eye at x = 0.
        let wall: Vec<[f64; 3]> = (0..40)
            .flat_map(|i| (0..40).map(move |j| [10.0, i as f64 * 0.1, j as f64 * 0.1]))
            .collect();
        let occ = Occupancy::new(&wall, 0.5, 1.0, 100.0);
        let eye = [0.0, 2.0, 2.0];
        assert!(occ.blocked(eye, [15.0, 2.0, 2.0], true), "behind the wall");
        let near = Occupancy::new(&wall, 0.5, 1.0, 4.0);
        assert!(
            near.blocked(eye, [13.0, 2.0, 2.0], true),
            "the wall within reach"
        );
        assert!(
            !near.blocked(eye, [15.0, 2.0, 2.0], true),
            "the wall beyond reach"
        );
        // A reach shorter than the margin tests nothing, not even the place's own voxel.
        let none = Occupancy::new(&wall, 0.5, 1.0, 0.5);
        assert!(!none.blocked(eye, [10.1, 2.0, 2.0], true));
        assert!(!none.blocked(eye, [15.0, 2.0, 2.0], true));
        assert!(
            !occ.blocked(eye, [8.0, 2.0, 2.0], true),
            "in front of the wall"
        );
        assert!(
            !occ.blocked(eye, [10.5, 2.0, 2.0], true),
            "the wall's own place (margin)"
        );
        assert!(!occ.blocked(eye, [15.0, 9.0, 2.0], true), "beside the wall");
        assert!(
            !occ.blocked(eye, [0.5, 2.0, 2.0], true),
            "nearer than the margin"
        );
    }

    #[test]
    fn closing_gaps_fills_short_holes_along_axes_and_diagonals_and_grows_no_outline() {
        // Voxels of 2 m; a 6 m gap fills runs of up to 3 voxels along an axis (6 m) and 2
        // along a horizontal diagonal (5.66 m; 3 would be 8.49 m).
        let rows: Vec<[i64; 3]> = vec![
            // Along x at y = 0: a run of 3 empty voxels (filled), then one of 4 (not).
            [0, 0, 0],
            [4, 0, 0],
            [9, 0, 0],
            // Along z at x = 20: a run of 1.
            [20, 0, 0],
            [20, 0, 2],
            // Along the diagonal from (30, 0): runs of 2 (filled) and 3 (not).
            [30, 0, 0],
            [33, 3, 0],
            [37, 7, 0],
        ];
        let want_filled: Vec<[i64; 3]> = vec![
            [1, 0, 0],
            [2, 0, 0],
            [3, 0, 0],
            [20, 0, 1],
            [31, 1, 0],
            [32, 2, 0],
        ];
        let dense = VoxelBits::new(rows.iter().copied());
        assert!(matches!(dense, VoxelBits::Dense(..)));
        let sparse = VoxelBits::Sparse(rows.iter().copied().collect());
        for mut set in [dense, sparse] {
            set.close_gaps(2.0, 6.0);
            let mut got = set.members();
            got.sort_unstable();
            let mut want: Vec<[i64; 3]> = rows.iter().chain(&want_filled).copied().collect();
            want.sort_unstable();
            assert_eq!(
                got, want,
                "only the short runs between two members are filled"
            );
        }
        // Under a voxel, nothing is filled.
        let mut none = VoxelBits::new(rows.iter().copied());
        none.close_gaps(2.0, 1.9);
        assert_eq!(none.members().len(), rows.len());
    }

    #[test]
    fn a_closed_hole_needs_the_occluders_a_gap_beyond_the_far_reach() {
        // Voxels of 2 m, far reach 20 m, holes up to 6 m (2 diagonal steps). The line of
        // sight runs along +y at x = -19 and crosses voxel F = (-10, 0, 3) within the far
        // reach; F is filled as the middle of a diagonal run between A = F - 2(1, 1) and
        // B = F + (1, 1), neither of which the line crosses. A's point lies 23.9 m from the
        // place (Chebyshev, horizontally): past the far reach plus a voxel diagonal (23.46 m),
        // within that plus the gap, which is why `far_occluders_reach_m` adds the gap.
        let (eye, place) = ([-19.0, -40.0, 2.0], [-19.0, 20.0, 10.0]);
        let points = [[-23.0, -3.9, 7.0], [-17.0, 3.0, 7.0]];
        let blocked = |pts: &[[f64; 3]], gap_m: f64| {
            Occupancy::new(&[], 2.0, 1.0, 4.0)
                .with_far(pts.iter(), 20.0, gap_m)
                .blocked(eye, place, true)
        };
        assert!(blocked(&points, 6.0), "F is closed");
        assert!(!blocked(&points, 0.0), "the line passes between A and B");
        let within = |reach_m: f64| -> Vec<[f64; 3]> {
            points
                .iter()
                .filter(|p| (p[0] - place[0]).abs().max((p[1] - place[1]).abs()) <= reach_m)
                .copied()
                .collect()
        };
        let base_m = 20.0 + 2.0 * 3f64.sqrt();
        assert!(
            blocked(&within(base_m + 6.0), 6.0),
            "the reach with the gap holds A"
        );
        assert!(
            !blocked(&within(base_m), 6.0),
            "without the gap A is missed"
        );
    }

    #[test]
    fn the_far_part_sees_no_line_through_a_short_hole_in_a_wall() {
        // A wall in the plane x = 10.5 (y 0..20, z 0..30), its points 0.5 m apart, with a
        // hole over y in 6..10 (two 2 m voxels) or 6..16 (five); an eye at x = 0 looks
        // through the hole's middle at a place 19.5 m behind the wall, 18 m higher.
        let wall = |hole: std::ops::Range<f64>| -> Vec<[f64; 3]> {
            (0..40)
                .flat_map(|i| (0..60).map(move |j| [10.5, i as f64 * 0.5, j as f64 * 0.5]))
                .filter(|p| !hole.contains(&p[1]))
                .collect()
        };
        let (eye, place) = ([0.0, 8.0, 2.0], [30.0, 8.0, 20.0]);
        let occ = |points: &[[f64; 3]], gap_m: f64| {
            Occupancy::new(&[], 2.0, 1.0, 4.0).with_far(points.iter(), 40.0, gap_m)
        };
        let small = wall(6.0..10.0);
        assert!(
            !occ(&small, 0.0).blocked(eye, place, true),
            "the line passes the hole"
        );
        assert!(
            occ(&small, 6.0).blocked(eye, place, true),
            "a 4 m hole is closed"
        );
        let wide = wall(6.0..16.0);
        let (eye_w, place_w) = ([0.0, 11.0, 2.0], [30.0, 11.0, 20.0]);
        assert!(
            !occ(&wide, 6.0).blocked(eye_w, place_w, true),
            "a 10 m opening is no hole"
        );
        // Past the wall's end the line passes: closing does not grow the outline.
        let (eye_e, place_e) = ([0.0, 21.0, 2.0], [30.0, 21.0, 20.0]);
        assert!(
            !occ(&small, 6.0).blocked(eye_e, place_e, true),
            "beside the wall's end"
        );
        assert!(occ(&small, 6.0).blocked([0.0, 19.0, 2.0], [30.0, 19.0, 20.0], true));
    }

    #[test]
    fn the_far_part_blocks_rising_lines_of_the_points_asked_for() {
        // A tall wall at x = 10 (y in 0..4, z in 0..30), seen by an eye at x = 0, z = 2; the
        // near part looks back 4 m through no point, the far part 30 m through the wall.
        let wall: Vec<[f64; 3]> = (0..40)
            .flat_map(|i| (0..300).map(move |j| [10.0, i as f64 * 0.1, j as f64 * 0.1]))
            .collect();
        let eye = [0.0, 2.0, 2.0];
        let high = [25.0, 2.0, 12.0]; // 15 m behind the wall, 10 m above the eye
        let level = [25.0, 2.0, 2.5]; // as far behind, 0.5 m above the eye
        let near = Occupancy::new(&[], 0.5, 1.0, 4.0);
        assert!(!near.blocked(eye, high, true), "no near occluder");
        let far = Occupancy::new(&[], 0.5, 1.0, 4.0).with_far(wall.iter(), 30.0, 0.0);
        assert!(
            far.blocked(eye, high, true),
            "the wall is within the far reach"
        );
        assert!(
            !far.blocked(eye, high, false),
            "the far part is asked for per point"
        );
        assert!(
            !far.blocked(eye, level, true),
            "a line that does not climb FAR_MIN_RISE_M is tested near only"
        );
        // Beyond the far reach, or with a far reach within the near one, nothing blocks.
        let short = Occupancy::new(&[], 0.5, 1.0, 4.0).with_far(wall.iter(), 10.0, 0.0);
        assert!(
            !short.blocked(eye, high, true),
            "the wall beyond the far reach"
        );
        let off = Occupancy::new(&[], 0.5, 1.0, 4.0).with_far(wall.iter(), 4.0, 0.0);
        assert!(!off.blocked(eye, high, true), "no far test");
        // seen_by applies it only to the points `far_tested` marks.
        // Looking along +x: the camera's z is the world's x, its y (down) the world's -z.
        let world_from_cam = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        let view = View {
            camera: Camera {
                id: 1,
                model: CameraModel::Pinhole,
                width: 1000,
                height: 1000,
                params: vec![500.0, 500.0, 500.0, 500.0],
            },
            pose: Pose::from_center_and_rotation(eye, world_from_cam),
        };
        let index = ViewIndex::new(std::slice::from_ref(&view), [0.0; 3]);
        let test = ViewTest {
            range_m: 55.0,
            max_incidence_deg: 90.0,
            min_views: 1,
            max_facing_deg: 180.0,
        };
        let pts = [high, high];
        let seen = seen_by(
            &pts,
            None,
            None,
            &index,
            &test,
            Some(Occlusion {
                grid: &far,
                far_tested: Some(&[true, false]),
            }),
            None,
        );
        assert_eq!(front_of(seen), vec![false, true]);
    }

    #[test]
    fn rays_count_voxels_they_cross() {
        let cands = [[5.2, 0.2, 0.2], [9.7, 0.2, 0.2], [5.2, 3.0, 0.2]];
        let tracks = super::super::Tracks::from_lists([vec![0u32], vec![0], vec![]]);
        let rays = RaySet {
            centres: &[[0.2, 0.2, 0.2]],
            points: &[[10.2, 0.2, 0.2], [10.2, 0.25, 0.2], [3.0, 3.0, 3.0]],
            tracks: &tracks,
        };
        let p = FreeSpaceParams {
            voxel_m: 0.5,
            margin_m: 1.0,
            max_range_m: 100.0,
            reach_m: 100.0,
        };
        let hits = free_space_hits(&cands, &rays, &p, [0.0; 3]);
        // Both rays cross the first voxel; the second candidate lies inside the margin; the
        // third is off the rays.
        assert_eq!(hits, vec![2, 0, 0]);
        // Only the last `reach_m` of a ray counts: the first candidate is 5 m before the ends.
        let short = FreeSpaceParams { reach_m: 4.0, ..p };
        assert_eq!(
            free_space_hits(&cands, &rays, &short, [0.0; 3]),
            vec![0, 0, 0]
        );
        let enough = FreeSpaceParams { reach_m: 5.5, ..p };
        assert_eq!(
            free_space_hits(&cands, &rays, &enough, [0.0; 3]),
            vec![2, 0, 0]
        );
        // An unbounded reach and range (refused by the configuration) walk every ray whole.
        let unbounded = FreeSpaceParams {
            reach_m: f64::INFINITY,
            max_range_m: f64::INFINITY,
            ..p
        };
        assert_eq!(
            free_space_hits(&cands, &rays, &unbounded, [0.0; 3]),
            vec![2, 0, 0]
        );
        // A reach shorter than the margin walks nothing.
        let none = FreeSpaceParams { reach_m: 0.5, ..p };
        assert_eq!(
            free_space_hits(&cands, &rays, &none, [0.0; 3]),
            vec![0, 0, 0]
        );
    }

    #[test]
    fn vegetation_colours() {
        // Foliage tones, a green car, a yellow-green: vegetation.
        for c in [
            [70, 125, 50],
            [50, 100, 40],
            [90, 150, 60],
            [20, 120, 30],
            [230, 200, 40],
        ] {
            assert!(is_vegetation_colour(c), "{c:?}");
        }
        // Crane yellows (excess green alone would call them vegetation), grey, white, black,
        // bark, brick, sky.
        for c in [
            [229, 158, 0],
            [255, 200, 0],
            [128, 128, 128],
            [255; 3],
            [0; 3],
            [95, 70, 50],
            [150, 60, 40],
            [120, 160, 230],
        ] {
            assert!(!is_vegetation_colour(c), "{c:?}");
        }
    }
}
