//! Unoriented PCA normals (paper section IV-B: the normal gate of the response).
//!
//! Where it sits: stage 2 of [`super::compare_clouds`], computed lazily per non-ground point
//! as later stages ask: the response's normal gate (stage 4, [`super::detect`]) and the
//! field-of-view check's incidence and facing tests (stage 7, [`super::visibility`]). The
//! ground's normal refinement ([`super::ground`], stage 1) uses [`neighbourhood_normal`].
//!
//! Unit of work: one point and its `k` nearest neighbours (itself included) in the same
//! cloud. The normal is the eigenvector of the smallest eigenvalue of the neighbourhood's
//! covariance; its sign is arbitrary (the gate compares `|n1 · n2|`). A neighbourhood is
//! *degenerate* when it has fewer than 3 points, or when its points are (nearly) collinear
//! or coincident: then no plane is defined, the normal is `[0, 0, 0]` and the gate lets the
//! point match any neighbour (a missing normal must not manufacture a change). So is a
//! *scattered* neighbourhood, whose surface variation λ_min / (λ_0 + λ_1 + λ_2) exceeds a
//! bound (0 on a plane, 1/3 for points spread evenly in a ball): foliage, and sparse clutter
//! in airborne LiDAR, where a fitted plane's normal is noise and gating on it would turn
//! every sparse canopy into a change.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::knn::LocalTree;

/// Ratio of the middle to the largest eigenvalue below which a neighbourhood counts as a line
/// (its second axis under 14% of its first). A mobile LiDAR profiler samples the road in lines
/// across it, 4 cm apart under the scanner and a metre or more between profiles, so the k
/// nearest neighbours of a return near the vehicle lie on one line, with the range noise as
/// their only second axis (a ratio of about 0.007 at 1 cm of noise): taken for a plane, its
/// normal is the scan plane's, level, and the ground refinement took half the road out of the
/// ground (99,655 of 190,154 ground returns kept on the scanned synthetic city business 1,
/// against 188,384 at this ratio; 1e-3 before). On the 24 SfM cities (seeds 1-12) the mean
/// mIoU is 0.8728 against 0.8730 at 1e-3, the same cities meeting the targets.
pub const LINEAR_RATIO: f64 = 0.02;

/// Normals of `points`, each from its `k` nearest neighbours in `tree` (a tree over the same
/// `points`), degenerate above the surface variation `max_variation` (1/3 or more: never).
/// Returns the unit normals (zero where degenerate) and the degenerate flags.
pub fn pca_normals(
    points: &[[f64; 3]],
    tree: &LocalTree,
    k: usize,
    max_variation: f64,
) -> (Vec<[f32; 3]>, Vec<bool>) {
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let n = normal_at(points, tree, i, k, max_variation);
            (n, n == [0.0; 3])
        })
        .unzip()
}

/// The normal of `points[i]` from its `k` nearest neighbours in `tree`, zero where degenerate.
fn normal_at(
    points: &[[f64; 3]],
    tree: &LocalTree,
    i: usize,
    k: usize,
    max_variation: f64,
) -> [f32; 3] {
    neighbourhood_normal(points, tree, points[i], k, max_variation)
        .map_or([0.0; 3], |n| [n[0] as f32, n[1] as f32, n[2] as f32])
}

/// The PCA normal ([`plane_normal_within`]) of the `k` (at least 3) nearest points of `tree`
/// (a tree over `points`) to `q`.
pub fn neighbourhood_normal(
    points: &[[f64; 3]],
    tree: &LocalTree,
    q: [f64; 3],
    k: usize,
    max_variation: f64,
) -> Option<[f64; 3]> {
    const ON_STACK: usize = 32;
    tree.with_nearest(q, k.max(3), |nb| {
        let mut stack = [[0.0; 3]; ON_STACK];
        let mut heap = Vec::new();
        let pts = if nb.len() <= ON_STACK {
            &mut stack[..nb.len()]
        } else {
            heap.resize(nb.len(), [0.0; 3]);
            &mut heap[..]
        };
        for (p, &(j, _)) in pts.iter_mut().zip(nb) {
            *p = points[j];
        }
        plane_normal_within(pts, max_variation)
    })
}

/// A cloud's normals, each computed the first time it is asked for (once, whichever thread
/// asks) and then kept: a comparison reads the normals of its stable points and of the other
/// epoch's points near them, often a fraction of the cloud. Every normal is the one
/// [`pca_normals`] gives.
pub struct NormalCache {
    cache: Vec<OnceLock<[f32; 3]>>,
    k: usize,
    max_variation: f64,
}

impl NormalCache {
    /// Nothing computed yet, for a cloud of `len` points.
    pub fn new(len: usize, k: usize, max_variation: f64) -> Self {
        NormalCache {
            cache: (0..len).map(|_| OnceLock::new()).collect(),
            k,
            max_variation,
        }
    }

    /// Normals given outright (tests, or normals that come with the data).
    pub fn from_values(values: &[[f32; 3]]) -> Self {
        NormalCache {
            cache: values.iter().map(|&v| OnceLock::from(v)).collect(),
            k: 0,
            max_variation: 1.0,
        }
    }

    /// The normal of `points[i]` (zero where degenerate); `points` and `tree` must be the
    /// cloud and tree the cache was made for.
    pub fn get(&self, points: &[[f64; 3]], tree: &LocalTree, i: usize) -> [f32; 3] {
        *self.cache[i].get_or_init(|| normal_at(points, tree, i, self.k, self.max_variation))
    }
}

/// The PCA normal of a point set, `None` when degenerate (fewer than 3 points, collinear or
/// coincident points, non-finite values).
pub fn plane_normal(pts: &[[f64; 3]]) -> Option<[f64; 3]> {
    plane_normal_within(pts, 1.0)
}

/// [`plane_normal`], also `None` when the surface variation exceeds `max_variation`.
pub fn plane_normal_within(pts: &[[f64; 3]], max_variation: f64) -> Option<[f64; 3]> {
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let mut c = [0.0; 3];
    for p in pts {
        for a in 0..3 {
            c[a] += p[a] / n;
        }
    }
    let mut m = [[0.0f64; 3]; 3];
    for p in pts {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for a in 0..3 {
            for b in a..3 {
                m[a][b] += d[a] * d[b];
            }
        }
    }
    m[1][0] = m[0][1];
    m[2][0] = m[0][2];
    m[2][1] = m[1][2];
    let [l_min, l_mid, l_max] = sym3_eigenvalues(&m);
    let l_min = l_min.max(0.0);
    if !(l_max.is_finite() && l_max > 1e-12) || l_mid < LINEAR_RATIO * l_max {
        return None;
    }
    if l_min > max_variation * (l_min + l_mid + l_max) {
        return None;
    }
    let v = null_vector(&m, l_min)?;
    Some(v)
}

/// Eigenvalues of a symmetric 3 x 3 matrix, ascending, in closed form (the trigonometric
/// solution of the characteristic cubic, O. K. Smith 1961): no iteration, about a tenth of
/// the time of a general symmetric eigensolver, and the same on every machine.
pub fn sym3_eigenvalues(m: &[[f64; 3]; 3]) -> [f64; 3] {
    let p1 = m[0][1] * m[0][1] + m[0][2] * m[0][2] + m[1][2] * m[1][2];
    let q = (m[0][0] + m[1][1] + m[2][2]) / 3.0;
    let d = [m[0][0] - q, m[1][1] - q, m[2][2] - q];
    let p2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 2.0 * p1;
    if p2 <= 0.0 || !p2.is_finite() {
        // A multiple of the identity (or non-finite): the diagonal.
        let mut e = [m[0][0], m[1][1], m[2][2]];
        e.sort_by(f64::total_cmp);
        return e;
    }
    let p = (p2 / 6.0).sqrt();
    // B = (A - qI) / p; r = det(B) / 2, in [-1, 1] up to rounding.
    let b = |i: usize, j: usize| (m[i][j] - if i == j { q } else { 0.0 }) / p;
    let det = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1))
        - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
        + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
    let phi = (det / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
    let e_max = q + 2.0 * p * phi.cos();
    let e_min = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let e_mid = 3.0 * q - e_max - e_min;
    [e_min, e_mid.clamp(e_min, e_max), e_max]
}

/// A unit vector of the null space of `m - λI` (the eigenvector of a simple eigenvalue λ):
/// the longest cross product of two of its rows; `None` when every one vanishes (λ is a
/// multiple root, no unique direction).
fn null_vector(m: &[[f64; 3]; 3], lambda: f64) -> Option<[f64; 3]> {
    let r = |i: usize| {
        let mut row = m[i];
        row[i] -= lambda;
        row
    };
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let norm_sq = |v: [f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    let (r0, r1, r2) = (r(0), r(1), r(2));
    let mut best = cross(r0, r1);
    for c in [cross(r0, r2), cross(r1, r2)] {
        if norm_sq(c) > norm_sq(best) {
            best = c;
        }
    }
    let len = norm_sq(best).sqrt();
    let scale = norm_sq(r0).max(norm_sq(r1)).max(norm_sq(r2));
    (len.is_finite() && len > 1e-12 * scale).then(|| [best[0] / len, best[1] / len, best[2] / len])
}

/// Whether two unoriented normals are within the angle whose cosine is `cos_max`; a
/// degenerate (zero) normal is compatible with everything.
#[inline]
pub fn compatible(a: [f32; 3], b: [f32; 3], cos_max: f32) -> bool {
    let za = a == [0.0; 3];
    let zb = b == [0.0; 3];
    za || zb || (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs() >= cos_max
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_of_a_tilted_plane() {
        // z = 0.5 x: normal ∝ (-0.5, 0, 1).
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let (x, y) = (i as f64 * 0.3, j as f64 * 0.3);
                pts.push([370_000.0 + x, 143_000.0 + y, 15.0 + 0.5 * x]);
            }
        }
        let tree = LocalTree::new(&pts, pts[0]);
        let (n, deg) = pca_normals(&pts, &tree, 10, 1.0);
        let want = [-0.5 / 1.25f64.sqrt(), 0.0, 1.0 / 1.25f64.sqrt()];
        for (n, d) in n.iter().zip(&deg) {
            assert!(!d);
            let dot: f64 = (0..3).map(|a| n[a] as f64 * want[a]).sum();
            assert!(dot.abs() > 0.9999, "normal {n:?}");
        }
        // The cache gives the same normals, read in any order, from any thread.
        let mut cloud = pts.clone();
        cloud.extend((0..30).map(|i| [370_010.0, 143_010.0, 15.0 + i as f64 * 0.1]));
        let tree = LocalTree::new(&cloud, cloud[0]);
        let (all, _) = pca_normals(&cloud, &tree, 10, 0.1);
        let cache = NormalCache::new(cloud.len(), 10, 0.1);
        let order: Vec<usize> = (0..cloud.len()).rev().collect();
        let got: Vec<[f32; 3]> = order
            .par_iter()
            .map(|&i| cache.get(&cloud, &tree, i))
            .collect();
        for (&i, g) in order.iter().zip(&got) {
            assert_eq!(*g, all[i], "point {i}");
            assert_eq!(cache.get(&cloud, &tree, i), all[i]);
        }
        assert!(
            all[all.len() - 1] == [0.0; 3],
            "the line's end is degenerate"
        );
    }

    #[test]
    fn line_and_tiny_sets_are_degenerate() {
        let line: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 2.0 * i as f64, 0.0]).collect();
        assert!(plane_normal(&line).is_none());
        assert!(plane_normal(&line[..2]).is_none());
        assert!(plane_normal(&[[1.0; 3]; 5]).is_none());
        assert!(compatible([0.0; 3], [1.0, 0.0, 0.0], 0.9));
        assert!(compatible([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], 0.9));
        assert!(!compatible([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.766));
    }

    /// The closed-form eigen-decomposition against nalgebra's iterative one on random
    /// covariances (and the ill-conditioned ones of planes and lines).
    #[test]
    fn closed_form_eigen_matches_nalgebra() {
        use nalgebra::{Matrix3, SymmetricEigen};
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for case in 0..2000 {
            // Points on a random, more or less flat ellipsoid.
            let flat = [1.0, 1e-1, 1e-3, 0.0][case % 4];
            let pts: Vec<[f64; 3]> = (0..12)
                .map(|_| [10.0 * rnd(), 3.0 * rnd(), flat * rnd()])
                .collect();
            let (a, b) = (rnd() * 3.0, rnd() * 3.0);
            let rot = nalgebra::Rotation3::from_euler_angles(a, b, a - b);
            let pts: Vec<[f64; 3]> = pts
                .iter()
                .map(|p| {
                    let v = rot * nalgebra::Vector3::new(p[0], p[1], p[2]);
                    [v[0] + 3.7e5, v[1] + 1.4e5, v[2] + 20.0]
                })
                .collect();
            let mut m = [[0.0; 3]; 3];
            let mut c = [0.0; 3];
            for p in &pts {
                for k in 0..3 {
                    c[k] += p[k] / pts.len() as f64;
                }
            }
            for p in &pts {
                for i in 0..3 {
                    for j in 0..3 {
                        m[i][j] += (p[i] - c[i]) * (p[j] - c[j]);
                    }
                }
            }
            let e = sym3_eigenvalues(&m);
            let mut want: Vec<f64> = SymmetricEigen::new(Matrix3::from_fn(|i, j| m[i][j]))
                .eigenvalues
                .iter()
                .copied()
                .collect();
            want.sort_by(f64::total_cmp);
            for k in 0..3 {
                assert!(
                    (e[k] - want[k]).abs() <= 1e-9 * want[2].abs().max(1.0),
                    "{e:?} {want:?}"
                );
            }
            let got = plane_normal(&pts);
            // A plane has a normal unless its points happen to lie along a line (twelve
            // random points of a 10 x 3 patch, now and then).
            if (flat == 0.0 || flat == 1e-3) && want[1] >= 1.01 * LINEAR_RATIO * want[2] {
                let n = got.expect("a plane has a normal");
                let axis = rot * nalgebra::Vector3::z();
                let dot = (n[0] * axis[0] + n[1] * axis[1] + n[2] * axis[2]).abs();
                assert!(dot > 0.9999, "case {case}: {n:?} vs {axis:?}");
            }
        }
    }

    #[test]
    fn scattered_sets_are_degenerate_only_below_the_bound() {
        // The corners of a 1.4 x 1.2 x 1 box: variation 1 / 4.4 = 0.23; a slab 10 x 10 x 1:
        // 0.005. (A cube's is 1/3 with a triple eigenvalue: no direction at all, degenerate.)
        let mut cube = Vec::new();
        let mut slab = Vec::new();
        for i in 0..8 {
            let c = [(i & 1) as f64, (i >> 1 & 1) as f64, (i >> 2 & 1) as f64];
            cube.push([1.4 * c[0], 1.2 * c[1], c[2]]);
            slab.push([10.0 * c[0], 10.0 * c[1], c[2]]);
        }
        assert!(plane_normal(&cube).is_some(), "no bound: some normal");
        let cube_and_centre: Vec<[f64; 3]> = (0..9)
            .map(|i| match i {
                8 => [0.5; 3],
                _ => [(i & 1) as f64, (i >> 1 & 1) as f64, (i >> 2 & 1) as f64],
            })
            .collect();
        assert!(
            plane_normal(&cube_and_centre).is_none(),
            "isotropic: no direction"
        );
        assert!(plane_normal_within(&cube, 0.2).is_none());
        let n = plane_normal_within(&slab, 0.2).expect("a slab is a surface");
        assert!(n[2].abs() > 0.999, "{n:?}");
        assert!(plane_normal_within(&slab, 0.004).is_none());
    }
}
