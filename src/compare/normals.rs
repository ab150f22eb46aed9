//! Unoriented PCA normals (paper section IV-B: the normal gate of the response).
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

use nalgebra::{Matrix3, SymmetricEigen};
use rayon::prelude::*;

use super::knn::LocalTree;

/// Ratio of the middle to the largest eigenvalue below which a neighbourhood counts as a line.
pub const LINEAR_RATIO: f64 = 1e-3;

/// Normals of `points`, each from its `k` nearest neighbours in `tree` (a tree over the same
/// `points`), degenerate above the surface variation `max_variation` (1/3 or more: never).
/// Returns the unit normals (zero where degenerate) and the degenerate flags.
pub fn pca_normals(
    points: &[[f64; 3]],
    tree: &LocalTree,
    k: usize,
    max_variation: f64,
) -> (Vec<[f32; 3]>, Vec<bool>) {
    points
        .par_iter()
        .map(|&p| {
            let nb = tree.nearest(p, k.max(3));
            let pts: Vec<[f64; 3]> = nb.iter().map(|&(i, _)| points[i]).collect();
            match plane_normal_within(&pts, max_variation) {
                Some(n) => ([n[0] as f32, n[1] as f32, n[2] as f32], false),
                None => ([0.0; 3], true),
            }
        })
        .unzip()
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
    let mut m = Matrix3::<f64>::zeros();
    for p in pts {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for a in 0..3 {
            for b in 0..3 {
                m[(a, b)] += d[a] * d[b];
            }
        }
    }
    let eig = SymmetricEigen::new(m);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let l_min = eig.eigenvalues[order[0]].max(0.0);
    let (l_mid, l_max) = (eig.eigenvalues[order[1]], eig.eigenvalues[order[2]]);
    if !(l_max.is_finite() && l_max > 1e-12) || l_mid < LINEAR_RATIO * l_max {
        return None;
    }
    if l_min > max_variation * (l_min + l_mid + l_max) {
        return None;
    }
    let v = eig.eigenvectors.column(order[0]);
    let len = v.norm();
    (len.is_finite() && len > 0.0).then(|| [v[0] / len, v[1] / len, v[2] / len])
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

    #[test]
    fn scattered_sets_are_degenerate_only_below_the_bound() {
        // The 8 corners of a cube and its centre: variation 1/3; a slab 10 x 10 x 1: 0.005.
        let mut cube = vec![[0.5; 3]];
        let mut slab = Vec::new();
        for i in 0..8 {
            let c = [(i & 1) as f64, (i >> 1 & 1) as f64, (i >> 2 & 1) as f64];
            cube.push(c);
            slab.push([10.0 * c[0], 10.0 * c[1], c[2]]);
        }
        assert!(plane_normal(&cube).is_some(), "no bound: some normal");
        assert!(plane_normal_within(&cube, 0.2).is_none());
        let n = plane_normal_within(&slab, 0.2).expect("a slab is a surface");
        assert!(n[2].abs() > 0.999, "{n:?}");
        assert!(plane_normal_within(&slab, 0.004).is_none());
    }
}
