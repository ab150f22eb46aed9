//! Local kd-trees for the comparison stages: positions are taken relative to a local origin
//! (the tile's corner) so that f64 coordinates of ~10^5-10^6 m keep their sub-millimetre
//! precision in the squared distances, and every query returns neighbours sorted by distance
//! then index, so results are deterministic.

use std::num::NonZeroUsize;

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::{NearestNeighbour, SquaredEuclidean};

/// A kd-tree over a subset of a cloud's points, in a local frame.
pub struct LocalTree {
    tree: Option<ImmutableKdTree<f64, u64, 3, 32>>,
    origin: [f64; 3],
    len: usize,
}

impl LocalTree {
    /// Builds a tree over `points` (world coordinates), relative to `origin`. The item of
    /// each point is its index in `points`.
    pub fn new(points: &[[f64; 3]], origin: [f64; 3]) -> Self {
        let rel: Vec<[f64; 3]> = points.iter().map(|p| sub(*p, origin)).collect();
        LocalTree {
            tree: (!rel.is_empty()).then(|| ImmutableKdTree::new_from_slice(&rel)),
            origin,
            len: points.len(),
        }
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the tree is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `k` nearest points to `q` (world coordinates) as `(index, squared distance)`,
    /// nearest first, ties broken by index.
    pub fn nearest(&self, q: [f64; 3], k: usize) -> Vec<(usize, f64)> {
        let (Some(tree), Some(k)) = (&self.tree, NonZeroUsize::new(k.min(self.len))) else {
            return Vec::new();
        };
        let mut out: Vec<(usize, f64)> = tree
            // Unsorted (a binary heap inside kiddo, far cheaper to fill than its sorted
            // vector): sorted below, with ties broken by index.
            .nearest_n_within::<SquaredEuclidean>(&sub(q, self.origin), f64::INFINITY, k, false)
            .into_iter()
            .map(|n| (n.item as usize, n.distance))
            .collect();
        out.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        out
    }

    /// The nearest point to `q` as `(index, squared distance)`. Among equally near points
    /// it is any one (the tree's choice): callers may rely on the distance only.
    pub fn nearest_one(&self, q: [f64; 3]) -> Option<(usize, f64)> {
        let tree = self.tree.as_ref()?;
        let n = tree.nearest_one::<SquaredEuclidean>(&sub(q, self.origin));
        Some((n.item as usize, n.distance))
    }

    /// Whether `pred` holds for some point within `radius_m` of `q`. The points are tried in
    /// no particular order, which the answer does not depend on.
    pub fn any_within(&self, q: [f64; 3], radius_m: f64, pred: impl Fn(usize) -> bool) -> bool {
        self.within_unsorted(q, radius_m).into_iter().any(pred)
    }

    /// Every point within `radius_m` of `q`, as indices, sorted.
    pub fn within(&self, q: [f64; 3], radius_m: f64) -> Vec<usize> {
        let mut out = self.within_unsorted(q, radius_m);
        out.sort_unstable();
        out
    }

    /// Every point within `radius_m` of `q`, as indices, in no particular order.
    pub fn within_unsorted(&self, q: [f64; 3], radius_m: f64) -> Vec<usize> {
        self.raw_within(q, radius_m)
            .into_iter()
            .map(|n| n.item as usize)
            .collect()
    }

    /// Number of points within `radius_m` of `q`.
    pub fn count_within(&self, q: [f64; 3], radius_m: f64) -> usize {
        self.raw_within(q, radius_m).len()
    }

    /// kiddo's answer for the points within `radius_m` of `q` (unsorted).
    fn raw_within(&self, q: [f64; 3], radius_m: f64) -> Vec<NearestNeighbour<f64, u64>> {
        self.tree.as_ref().map_or_else(Vec::new, |tree| {
            tree.within_unsorted::<SquaredEuclidean>(&sub(q, self.origin), radius_m * radius_m)
        })
    }
}

/// `a - b`.
pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
