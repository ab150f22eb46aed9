//! Visibility stages: the paper's field-of-view check and, beyond the paper, evidence of
//! absence by free-space ray traversal.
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

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use rayon::prelude::*;

use super::knn::{sub, LocalTree};
use super::View;

/// Cameras [`in_view`] tries before it searches the whole range.
const NEAR_VIEWS_FIRST: usize = 8;

/// The paper's field-of-view check: for each point, whether some view has it in front of
/// the camera, inside the image, within `range_m` of the camera centre.
pub fn in_view(points: &[[f64; 3]], views: &[View], range_m: f64, origin: [f64; 3]) -> Vec<bool> {
    let centres: Vec<[f64; 3]> = views.iter().map(|v| v.pose.center()).collect();
    let tree = LocalTree::new(&centres, origin);
    points
        .par_iter()
        .map(|&p| {
            let sees = |i: usize| {
                let v = &views[i];
                v.camera
                    .project(v.pose.cam_from_world(p))
                    .is_some_and(|px| v.camera.in_image(px))
            };
            // The nearest cameras first (one of them sees most points); then every camera
            // in range, unsorted: the answer does not depend on the order.
            let near = tree.nearest(p, NEAR_VIEWS_FIRST);
            let range_sq = range_m * range_m;
            if near.iter().any(|&(i, d_sq)| d_sq <= range_sq && sees(i)) {
                return true;
            }
            let all_tried =
                near.len() < NEAR_VIEWS_FIRST || near.last().is_some_and(|&(_, d)| d > range_sq);
            !all_tried && tree.any_within(p, range_m, sees)
        })
        .collect()
}

/// A small, fast, deterministic hasher for voxel keys.
#[derive(Default)]
pub struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(5) ^ b as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_i64(&mut self, v: i64) {
        self.0 = (self.0.rotate_left(5) ^ v as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

type VoxelMap = HashMap<[i64; 3], usize, BuildHasherDefault<VoxelHasher>>;

/// Parameters of [`free_space_hits`].
#[derive(Debug, Clone, Copy)]
pub struct FreeSpaceParams {
    /// Voxel side, metres.
    pub voxel_m: f64,
    /// Length left out at the end of each ray, metres.
    pub margin_m: f64,
    /// Rays longer than this are not walked, metres.
    pub max_range_m: f64,
}

/// For each of `candidates`, the number of rays `(from, to)` that pass through its voxel and
/// end at least `margin_m` beyond it. Rays are given as camera centre and point positions.
pub fn free_space_hits(
    candidates: &[[f64; 3]],
    rays: &[([f64; 3], [f64; 3])],
    params: &FreeSpaceParams,
    origin: [f64; 3],
) -> Vec<u32> {
    let v = params.voxel_m.max(1e-3);
    let key = |p: [f64; 3]| {
        let r = sub(p, origin);
        [
            (r[0] / v).floor() as i64,
            (r[1] / v).floor() as i64,
            (r[2] / v).floor() as i64,
        ]
    };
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
    // Bounding box of the candidate voxels: rays are clipped to it before walking.
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    for k in map.keys() {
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
    let counts = rays
        .par_chunks(4096)
        .fold(
            || vec![0u32; nvox],
            |mut acc, chunk| {
                for &(from, to) in chunk {
                    walk_ray(
                        sub(from, origin),
                        sub(to, origin),
                        v,
                        params,
                        box_lo,
                        box_hi,
                        &map,
                        &mut acc,
                    );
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

/// Walks one ray (local frame) through the voxel grid, counting the voxels present in `map`.
#[allow(clippy::too_many_arguments)]
fn walk_ray(
    from: [f64; 3],
    to: [f64; 3],
    v: f64,
    params: &FreeSpaceParams,
    box_lo: [f64; 3],
    box_hi: [f64; 3],
    map: &VoxelMap,
    acc: &mut [u32],
) {
    let d = sub(to, from);
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if !(len.is_finite() && len > params.margin_m && len <= params.max_range_m) {
        return;
    }
    let dir = [d[0] / len, d[1] / len, d[2] / len];
    // Clip [0, len - margin] to the candidates' box (slab test).
    let (mut t0, mut t1) = (0.0f64, len - params.margin_m);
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
    let start = [
        from[0] + dir[0] * t0,
        from[1] + dir[1] * t0,
        from[2] + dir[2] * t0,
    ];
    let mut cell = [
        (start[0] / v).floor() as i64,
        (start[1] / v).floor() as i64,
        (start[2] / v).floor() as i64,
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
        if let Some(&slot) = map.get(&cell) {
            acc[slot] = acc[slot].saturating_add(1);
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Camera, CameraModel};
    use crate::sfm::Pose;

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
        let seen = in_view(&pts, &[view], 100.0, [0.0; 3]);
        assert_eq!(seen, vec![true, false, false, false]);
    }

    #[test]
    fn rays_count_voxels_they_cross() {
        let cands = [[5.2, 0.2, 0.2], [9.7, 0.2, 0.2], [5.2, 3.0, 0.2]];
        let rays = [
            ([0.2, 0.2, 0.2], [10.2, 0.2, 0.2]),
            ([0.2, 0.2, 0.2], [10.2, 0.25, 0.2]),
        ];
        let p = FreeSpaceParams {
            voxel_m: 0.5,
            margin_m: 1.0,
            max_range_m: 100.0,
        };
        let hits = free_space_hits(&cands, &rays, &p, [0.0; 3]);
        // Both rays cross the first voxel; the second candidate lies inside the margin; the
        // third is off the rays.
        assert_eq!(hits, vec![2, 0, 0]);
    }
}
