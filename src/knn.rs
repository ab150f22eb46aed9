//! Local kd-trees for the registration and comparison stages: positions are taken relative
//! to a local origin (the tile's corner) so that f64 coordinates of ~10^5-10^6 m keep their
//! sub-millimetre precision in the squared distances, and every query returns neighbours
//! sorted by distance then index, so results are deterministic.
//!
//! A tile's registration asks for the nearest point of every point of each side at every
//! iteration, and its comparison a few million small questions (the 1-16 nearest points,
//! the points within a couple of metres), so the tree is built for them rather than taken
//! from kiddo, which the baselines use: the `k` best are kept in a sorted array on the stack
//! instead of a heap per query (for the single nearest, most searches, one pair instead), a
//! query visits the nearer side first and prunes the farther by its box distance, a search
//! may start from a known bound (an earlier match), and the k-th place is decided by
//! (distance, index), exactly: the answer is the `k` smallest pairs, whatever the tree's
//! shape, so a point's neighbours do not depend on the tile that holds it.
//!
//! Box distances are summed in the same order, from the same differences, as point
//! distances, so a box's bound never rounds above the distance of a point inside it and no
//! tie is pruned away.

/// Most points in a leaf.
const LEAF_MAX: usize = 16;
/// `k` up to which the best candidates live on the stack.
const INLINE_K: usize = 32;
/// `Node::dim` of a leaf.
const LEAF: u8 = 3;

/// A kd-tree over a subset of a cloud's points, in a local frame.
#[derive(Clone)]
pub struct LocalTree {
    origin: [f64; 3],
    /// Positions relative to `origin`, in leaf order.
    rel: Vec<[f64; 3]>,
    /// The index (in the points the tree was built from) of each entry of `rel`.
    ids: Vec<u32>,
    /// Nodes in preorder: an inner node's left child follows it.
    nodes: Vec<Node>,
}

#[derive(Clone, Copy)]
struct Node {
    /// The tight bounding box of the node's points (local frame).
    lo: [f64; 3],
    hi: [f64; 3],
    /// Leaf: first entry; inner: the right child's index.
    a: u32,
    /// Leaf: one past the last entry.
    b: u32,
    /// Whether the node is a leaf ([`LEAF`]) or inner (the split axis).
    dim: u8,
}

impl LocalTree {
    /// Builds a tree over `points` (world coordinates), relative to `origin`. The item of
    /// each point is its index in `points`.
    ///
    /// # Panics
    /// With more than `u32::MAX` points (a tile holds far fewer).
    pub fn new(points: &[[f64; 3]], origin: [f64; 3]) -> Self {
        assert!(
            u32::try_from(points.len()).is_ok(),
            "a local tree holds at most u32::MAX points"
        );
        // The points travel with their ids while the tree is built: the partitions then read
        // their keys in order rather than through an index.
        let mut entries: Vec<Entry> = points
            .iter()
            .enumerate()
            .map(|(i, p)| Entry {
                p: sub(*p, origin),
                id: i as u32,
            })
            .collect();
        let mut nodes = Vec::with_capacity(2 * points.len() / LEAF_MAX + 1);
        if !entries.is_empty() {
            build(&mut entries, 0, &mut nodes);
            refit_inner_boxes(&mut nodes);
        }
        let rel = entries.iter().map(|e| e.p).collect();
        let ids = entries.iter().map(|e| e.id).collect();
        LocalTree {
            origin,
            rel,
            ids,
            nodes,
        }
    }

    /// The tree over the points `keep` accepts (`keep(i)` for point `i` of this tree), each
    /// taking as its item its rank among them: the tree [`new`](Self::new) would build over
    /// those points in their order, up to shape, in one pass over this one rather than a
    /// build. The answers are the same as that tree's (they never depend on the shape); the
    /// leaves keep this tree's splits, with fewer points, and one that loses every point
    /// stays, empty, with an empty box.
    pub fn subset(&self, keep: impl Fn(usize) -> bool) -> LocalTree {
        // The rank of each kept point among the kept ones, by index.
        let mut rank = vec![u32::MAX; self.len()];
        let mut n = 0u32;
        for (i, r) in rank.iter_mut().enumerate() {
            if keep(i) {
                *r = n;
                n += 1;
            }
        }
        if n == 0 {
            return LocalTree::new(&[], self.origin);
        }
        let mut rel = Vec::with_capacity(n as usize);
        let mut ids = Vec::with_capacity(n as usize);
        let mut nodes = self.nodes.clone();
        // Leaves in preorder are leaves in entry order: keep their kept entries, in order.
        for node in nodes.iter_mut().filter(|n| n.dim == LEAF) {
            let start = ids.len();
            for e in node.a as usize..node.b as usize {
                let r = rank[self.ids[e] as usize];
                if r != u32::MAX {
                    rel.push(self.rel[e]);
                    ids.push(r);
                }
            }
            (node.a, node.b) = (start as u32, ids.len() as u32);
        }
        refit_boxes(&mut nodes, &rel);
        LocalTree {
            origin: self.origin,
            rel,
            ids,
            nodes,
        }
    }

    /// This tree's shape over moved points: point `i` now at `points[i]` (world; one per
    /// point of the tree), in place. Every leaf keeps its points and every box is refitted to
    /// their new places, in one pass rather than a build, into the tree's own buffers. The
    /// answers are those of a tree built over `points` (they never depend on the shape); the
    /// searches visit more nodes the farther the points moved apart from their old neighbours.
    ///
    /// # Panics
    /// When `points` has another length than the tree.
    pub fn move_to(&mut self, points: &[[f64; 3]]) {
        assert_eq!(
            points.len(),
            self.len(),
            "one position per point of the tree"
        );
        for (r, &id) in self.rel.iter_mut().zip(&self.ids) {
            *r = sub(points[id as usize], self.origin);
        }
        refit_boxes(&mut self.nodes, &self.rel);
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Whether the tree is empty.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// The indices of the tree's points in leaf order: neighbours in space are mostly
    /// neighbours in this list, so queries taken in this order reuse the cache.
    pub fn leaf_order(&self) -> impl ExactSizeIterator<Item = usize> + '_ {
        self.ids.iter().map(|&i| i as usize)
    }

    /// The `k` nearest points to `q` (world coordinates) as `(index, squared distance)`,
    /// nearest first, ties broken by index.
    pub fn nearest(&self, q: [f64; 3], k: usize) -> Vec<(usize, f64)> {
        self.with_nearest(q, k, <[_]>::to_vec)
    }

    /// `f` of the `k` nearest points to `q`, as [`nearest`](Self::nearest) gives them,
    /// without allocating (for `k` up to 32).
    pub fn with_nearest<R>(
        &self,
        q: [f64; 3],
        k: usize,
        f: impl FnOnce(&[(usize, f64)]) -> R,
    ) -> R {
        self.with_nearest_within(q, k, f64::INFINITY, f)
    }

    /// `f` of the `k` nearest points to `q` whose squared distance is at most `max_dist_sq`
    /// (fewer where fewer are that near), nearest first, ties broken by index: the
    /// beginning of [`nearest`](Self::nearest)'s answer, found without looking farther.
    pub fn with_nearest_within<R>(
        &self,
        q: [f64; 3],
        k: usize,
        max_dist_sq: f64,
        f: impl FnOnce(&[(usize, f64)]) -> R,
    ) -> R {
        self.with_nearest_rel(&sub(q, self.origin), k, max_dist_sq, f)
    }

    /// [`with_nearest_within`](Self::with_nearest_within) for `q` in the local frame.
    fn with_nearest_rel<R>(
        &self,
        q: &[f64; 3],
        k: usize,
        max_dist_sq: f64,
        f: impl FnOnce(&[(usize, f64)]) -> R,
    ) -> R {
        let k = k.min(self.len());
        if k == 0 || !(max_dist_sq >= 0.0) {
            return f(&[]);
        }
        if k == 1 {
            // The single nearest (most searches): the same search keeping one pair, the
            // same answer as the list's first without its insertion.
            let mut one = One {
                id: usize::MAX,
                d_sq: max_dist_sq,
            };
            self.search(q, max_dist_sq, &mut one);
            return if one.id == usize::MAX {
                f(&[])
            } else {
                f(&[(one.id, one.d_sq)])
            };
        }
        let mut inline = [(0usize, 0.0f64); INLINE_K];
        let mut heap = Vec::new();
        let buf = if k <= INLINE_K {
            &mut inline[..k]
        } else {
            heap.resize(k, (0usize, 0.0f64));
            &mut heap[..]
        };
        let mut best = Best {
            buf,
            len: 0,
            bound: max_dist_sq,
        };
        self.search(q, max_dist_sq, &mut best);
        f(&best.buf[..best.len])
    }

    /// Offers `keep` the points within `max_dist_sq` of `q` (local frame) that can be among
    /// the best: the k-nearest search from the root, unless the whole tree lies farther.
    fn search(&self, q: &[f64; 3], max_dist_sq: f64, keep: &mut impl Keep) {
        if self.box_dist_sq(0, q) <= max_dist_sq {
            self.knn(q, keep);
        }
    }

    /// The squared distance from `q` to `p` (world coordinates) as the tree computes it for a
    /// point `p` of its own: a bound for [`with_nearest_within`](Self::with_nearest_within)
    /// that the point itself meets.
    pub fn dist_sq_between(&self, q: [f64; 3], p: [f64; 3]) -> f64 {
        dist_sq(&sub(q, self.origin), &sub(p, self.origin))
    }

    /// The nearest point to `q` as `(index, squared distance)`; of equally near points, the
    /// lowest index.
    pub fn nearest_one(&self, q: [f64; 3]) -> Option<(usize, f64)> {
        self.with_nearest(q, 1, |nb| nb.first().copied())
    }

    /// Whether `pred` holds for some point within `radius_m` of `q`; it stops at the first
    /// point `pred` accepts. The points are tried in no particular order: the answer does
    /// not depend on it when `pred`'s answer for a point does not depend on the calls before.
    pub fn any_within(
        &self,
        q: [f64; 3],
        radius_m: f64,
        mut pred: impl FnMut(usize) -> bool,
    ) -> bool {
        let mut found = false;
        self.visit_within(q, radius_m, &mut |i| {
            found = pred(i);
            found
        });
        found
    }

    /// Every point within `radius_m` of `q`, as indices, sorted.
    pub fn within(&self, q: [f64; 3], radius_m: f64) -> Vec<usize> {
        let mut out = self.within_unsorted(q, radius_m);
        out.sort_unstable();
        out
    }

    /// Every point within `radius_m` of `q`, as indices, in no particular order.
    pub fn within_unsorted(&self, q: [f64; 3], radius_m: f64) -> Vec<usize> {
        let mut out = Vec::new();
        self.visit_within(q, radius_m, &mut |i| {
            out.push(i);
            false
        });
        out
    }

    /// Number of points within `radius_m` of `q`.
    pub fn count_within(&self, q: [f64; 3], radius_m: f64) -> usize {
        let mut n = 0;
        self.visit_within(q, radius_m, &mut |_| {
            n += 1;
            false
        });
        n
    }

    /// Calls `visit` with each point within `radius_m` of `q` (squared distance at most
    /// `radius_m²`) until it returns true.
    fn visit_within(&self, q: [f64; 3], radius_m: f64, visit: &mut impl FnMut(usize) -> bool) {
        if self.is_empty() || !(radius_m >= 0.0) {
            return;
        }
        let q = sub(q, self.origin);
        let r_sq = radius_m * radius_m;
        if self.box_dist_sq(0, &q) <= r_sq {
            self.radius_search(&q, r_sq, visit);
        }
    }

    /// The tree's points in groups of neighbours: the largest subtrees of at most
    /// `max_points` points (a leaf of more, all coincident, is one group too). Each group is
    /// a run of [`leaf_order`](Self::leaf_order) with the tight box of its points.
    pub fn groups(&self, max_points: usize) -> Groups {
        let mut of_point = vec![0u32; self.len()];
        let mut place = vec![0u8; self.len()];
        let mut ranges = Vec::new();
        if self.is_empty() {
            return Groups {
                of_point,
                place,
                ranges,
            };
        }
        // The entry range of every node, children first (they follow their parent).
        let mut span = vec![(0u32, 0u32); self.nodes.len()];
        for i in (0..self.nodes.len()).rev() {
            let n = &self.nodes[i];
            span[i] = if n.dim == LEAF {
                (n.a, n.b)
            } else {
                (span[i + 1].0, span[n.a as usize].1)
            };
        }
        let mut stack = vec![0usize];
        while let Some(i) = stack.pop() {
            let n = &self.nodes[i];
            let (a, b) = span[i];
            if n.dim == LEAF || (b - a) as usize <= max_points {
                if b > a {
                    for (t, &id) in self.ids[a as usize..b as usize].iter().enumerate() {
                        of_point[id as usize] = ranges.len() as u32;
                        place[id as usize] = t.min(u8::MAX as usize) as u8;
                    }
                    ranges.push(GroupSpan {
                        a,
                        b,
                        lo: n.lo,
                        hi: n.hi,
                    });
                }
            } else {
                // Right pushed first: the left one is taken first, so groups are in
                // leaf order.
                stack.push(n.a as usize);
                stack.push(i + 1);
            }
        }
        Groups {
            of_point,
            place,
            ranges,
        }
    }

    /// Which points of group `g` of `groups` (from [`groups`](Self::groups) of this tree)
    /// have none of the points `flagged` marks among their `k` nearest
    /// ([`with_nearest`](Self::with_nearest) asked at their own position): a bitmask over
    /// the group's points in leaf order. Each point's `k` nearest lie within its `k`-th
    /// nearest point of the group, so the search asks `flagged` of the points within the
    /// largest such distance of the group's box, and clears a point that no flagged one
    /// is as near as that. Empty (0) when the group has fewer than `k` points or more than
    /// 64, or when more than `max_flagged` of those points are flagged (it stops there).
    ///
    /// Distances are computed as the searches compute them and a box's distance never
    /// rounds above the distance of a point inside it, so no neighbour is missed, ties
    /// included.
    pub fn clear_in_group(
        &self,
        groups: &Groups,
        g: usize,
        k: usize,
        max_flagged: usize,
        mut flagged: impl FnMut(usize) -> bool,
    ) -> u64 {
        let span = &groups.ranges[g];
        let (a, b) = (span.a as usize, span.b as usize);
        let n = b - a;
        if k == 0 || n < k || n > 64 {
            return 0;
        }
        let pts = &self.rel[a..b];
        // Per point, the squared distance of its k-th nearest point of the group: the k
        // least distances kept sorted, each new one inserted where it belongs. (Distances
        // only: `Best`, which also orders ties by index, costs 1.5% more instructions on a
        // bench tile's comparison.)
        let mut reach_sq = [0.0f64; 64];
        let mut least = [0.0f64; 64];
        for (p, r) in pts.iter().zip(&mut reach_sq) {
            let mut len = 0;
            for q in pts {
                let d = dist_sq(p, q);
                if len == k && d >= least[k - 1] {
                    continue;
                }
                let mut at = len.min(k - 1);
                while at > 0 && least[at - 1] > d {
                    least[at] = least[at - 1];
                    at -= 1;
                }
                least[at] = d;
                len = (len + 1).min(k);
            }
            *r = least[k - 1];
        }
        let reach_max = reach_sq[..n].iter().copied().fold(0.0, f64::max);
        let mut hits: Vec<[f64; 3]> = Vec::new();
        let over = self.near_box(&span.lo, &span.hi, reach_max, &mut |e| {
            if flagged(self.ids[e] as usize) {
                hits.push(self.rel[e]);
            }
            hits.len() > max_flagged
        });
        if over {
            return 0;
        }
        let mut clear = 0u64;
        for (t, (p, &r)) in pts.iter().zip(&reach_sq[..n]).enumerate() {
            if hits.iter().all(|h| dist_sq(p, h) > r) {
                clear |= 1 << t;
            }
        }
        clear
    }

    /// Calls `visit` with the entry of each point whose squared distance to the box
    /// `lo..=hi` is at most `r_sq`, until it returns true; returns true once it has. The
    /// subtrees are visited left before right, in a loop over a stack of the right children
    /// still to visit ([`Pending`]) rather than by recursion.
    fn near_box(
        &self,
        lo: &[f64; 3],
        hi: &[f64; 3],
        r_sq: f64,
        visit: &mut impl FnMut(usize) -> bool,
    ) -> bool {
        let mut pending = Pending::new();
        let mut node = 0;
        loop {
            let n = &self.nodes[node];
            // From the same differences as a point's distance to the box: never above it.
            let gap = |d: usize| larger(larger(lo[d] - n.hi[d], n.lo[d] - hi[d]), 0.0);
            let (gx, gy, gz) = (gap(0), gap(1), gap(2));
            if gx * gx + gy * gy + gz * gz <= r_sq {
                if n.dim != LEAF {
                    pending.push(n.a, ());
                    node += 1;
                    continue;
                }
                for e in n.a as usize..n.b as usize {
                    if point_box_dist_sq(lo, hi, &self.rel[e]) <= r_sq && visit(e) {
                        return true;
                    }
                }
            }
            match pending.pop() {
                Some((next, ())) => node = next as usize,
                None => return false,
            }
        }
    }

    /// The k-nearest search from the root: the nearer child first, then the farther one if
    /// its box can still hold a point `best` keeps, in a loop over a stack of the farther
    /// children still to try ([`Pending`], with their box distances) rather than by
    /// recursion; the same nodes in the same order, so the same offers.
    fn knn(&self, q: &[f64; 3], best: &mut impl Keep) {
        let mut pending = Pending::new();
        let mut node = 0;
        loop {
            let n = &self.nodes[node];
            if n.dim == LEAF {
                let (a, b) = (n.a as usize, n.b as usize);
                let mut worst = best.worst();
                for (p, &id) in self.rel[a..b].iter().zip(&self.ids[a..b]) {
                    let d_sq = dist_sq(q, p);
                    if d_sq <= worst {
                        best.offer(id as usize, d_sq);
                        worst = best.worst();
                    }
                }
            } else {
                let (l, r) = (node + 1, n.a as usize);
                let (dl, dr) = (self.box_dist_sq(l, q), self.box_dist_sq(r, q));
                let ((near, d_near), (far, d_far)) = if dr < dl {
                    ((r, dr), (l, dl))
                } else {
                    ((l, dl), (r, dr))
                };
                if d_near <= best.worst() {
                    pending.push(far as u32, d_far);
                    node = near;
                    continue;
                }
            }
            // The deepest farther child whose box can still hold a kept point.
            loop {
                match pending.pop() {
                    Some((far, d_far)) if d_far <= best.worst() => {
                        node = far as usize;
                        break;
                    }
                    Some(_) => {}
                    None => return,
                }
            }
        }
    }

    /// Squared distance from `q` to the box of `node`, summed x, y, z from the same
    /// differences as [`dist_sq`], so it never rounds above a contained point's distance.
    #[inline]
    fn box_dist_sq(&self, node: usize, q: &[f64; 3]) -> f64 {
        let n = &self.nodes[node];
        point_box_dist_sq(&n.lo, &n.hi, q)
    }

    /// The radius search from the root (whose box the caller has checked); returns true once
    /// `visit` has. Left subtrees before right ones, in a loop over a stack of the right
    /// children still to visit ([`Pending`]) rather than by recursion.
    fn radius_search(
        &self,
        q: &[f64; 3],
        r_sq: f64,
        visit: &mut impl FnMut(usize) -> bool,
    ) -> bool {
        let mut pending = Pending::new();
        let mut node = 0;
        loop {
            let n = &self.nodes[node];
            if n.dim == LEAF {
                for e in n.a as usize..n.b as usize {
                    if dist_sq(q, &self.rel[e]) <= r_sq && visit(self.ids[e] as usize) {
                        return true;
                    }
                }
            } else {
                let (l, r) = (node + 1, n.a as usize);
                let go_left = self.box_dist_sq(l, q) <= r_sq;
                if self.box_dist_sq(r, q) <= r_sq {
                    if !go_left {
                        node = r;
                        continue;
                    }
                    pending.push(r as u32, ());
                }
                if go_left {
                    node = l;
                    continue;
                }
            }
            match pending.pop() {
                Some((next, ())) => node = next as usize,
                None => return false,
            }
        }
    }
}

/// Most inner nodes on a path from the root to a leaf, and so most subtrees a search has
/// pending at once: a split halves its node's points (the median), and a node of at most
/// [`LEAF_MAX`] points is a leaf, so a tree of at most `u32::MAX` points is at most 28 inner
/// nodes deep ([`LocalTree::subset`] and [`LocalTree::moved`] keep the shape).
const MAX_DEPTH: usize = 32;

/// The subtrees a search has still to visit, the deepest last, each with what the search
/// knows of it (`T`): a fixed array on the stack, one entry per level at most.
struct Pending<T> {
    items: [(u32, T); MAX_DEPTH],
    len: usize,
}

impl<T: Copy + Default> Pending<T> {
    #[inline]
    fn new() -> Self {
        Pending {
            items: [(0, T::default()); MAX_DEPTH],
            len: 0,
        }
    }

    /// # Panics
    /// Past [`MAX_DEPTH`] entries, which a tree's shape rules out.
    #[inline]
    fn push(&mut self, node: u32, what: T) {
        self.items[self.len] = (node, what);
        self.len += 1;
    }

    #[inline]
    fn pop(&mut self) -> Option<(u32, T)> {
        self.len = self.len.checked_sub(1)?;
        Some(self.items[self.len])
    }
}

/// A tree's points in groups of neighbours ([`LocalTree::groups`]).
pub struct Groups {
    /// The group of each point (by index), and its place in the group (saturated at 255).
    of_point: Vec<u32>,
    place: Vec<u8>,
    ranges: Vec<GroupSpan>,
}

/// A group: its run of entries and the tight box of their points (local frame).
struct GroupSpan {
    a: u32,
    b: u32,
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Groups {
    /// The group of point `i`.
    pub fn of(&self, i: usize) -> usize {
        self.of_point[i] as usize
    }

    /// The place of point `i` in its group (leaf order; saturated at 255).
    pub fn place(&self, i: usize) -> usize {
        self.place[i] as usize
    }

    /// Number of groups.
    pub fn len(&self) -> usize {
        self.ranges.len()
    }

    /// Whether there is none (an empty tree).
    pub fn is_empty(&self) -> bool {
        self.ranges.is_empty()
    }
}

/// What a k-nearest search keeps of the points it is offered.
trait Keep {
    /// The distance a candidate must not exceed to be kept.
    fn worst(&self) -> f64;
    /// Offers point `i` at squared distance `d_sq` (at most [`worst`](Self::worst)).
    fn offer(&mut self, i: usize, d_sq: f64);
}

/// The best `(index, squared distance)` so far of a single-nearest search (none yet: id
/// `usize::MAX`, its distance the bound), taken as [`Best`] takes it for `k` = 1: nearer, or
/// as near with a lower index, without its sorted array.
struct One {
    id: usize,
    d_sq: f64,
}

impl Keep for One {
    #[inline]
    fn worst(&self) -> f64 {
        self.d_sq
    }

    #[inline]
    fn offer(&mut self, i: usize, d_sq: f64) {
        if d_sq < self.d_sq || (d_sq == self.d_sq && i < self.id) {
            (self.id, self.d_sq) = (i, d_sq);
        }
    }
}

/// The `k` best `(index, squared distance)` so far, sorted by (distance, index).
struct Best<'a> {
    buf: &'a mut [(usize, f64)],
    len: usize,
    /// The largest squared distance taken at all.
    bound: f64,
}

impl Keep for Best<'_> {
    /// The bound until full, then the k-th best distance.
    #[inline]
    fn worst(&self) -> f64 {
        if self.len < self.buf.len() {
            self.bound
        } else {
            self.buf[self.len - 1].1
        }
    }

    #[inline]
    fn offer(&mut self, i: usize, d_sq: f64) {
        let before = |a: &(usize, f64)| d_sq < a.1 || (d_sq == a.1 && i < a.0);
        let k = self.buf.len();
        if d_sq > self.bound || (self.len == k && !before(&self.buf[k - 1])) {
            return;
        }
        let mut pos = self.len.min(k - 1);
        while pos > 0 && before(&self.buf[pos - 1]) {
            self.buf[pos] = self.buf[pos - 1];
            pos -= 1;
        }
        self.buf[pos] = (i, d_sq);
        self.len = (self.len + 1).min(k);
    }
}

/// A point (local frame) and its index, as the build moves them.
#[derive(Clone, Copy)]
struct Entry {
    p: [f64; 3],
    id: u32,
}

/// Builds the subtree over `entries` (entries `start..` of the final order) into `nodes`.
/// A leaf gets its tight box here; an inner node's box is left empty for
/// [`refit_inner_boxes`] to join from its children once the whole tree stands.
fn build(entries: &mut [Entry], start: usize, nodes: &mut Vec<Node>) {
    let leaf = |nodes: &mut Vec<Node>, entries: &[Entry]| {
        let (lo, hi) = tight_box(entries.iter().map(|e| &e.p));
        nodes.push(Node {
            lo,
            hi,
            a: start as u32,
            b: (start + entries.len()) as u32,
            dim: LEAF,
        });
    };
    if entries.len() <= LEAF_MAX {
        return leaf(nodes, entries);
    }
    // The split axis is the widest of a strided sample of the points: their spread picks
    // the axis as well as all of them do, in a fraction of the reads. Only when the sample
    // has no spread at all do all the points decide (a leaf when they coincide, however
    // many).
    let stride = (entries.len() / SPLIT_SAMPLE).max(1);
    let widest = |(lo, hi): ([f64; 3], [f64; 3])| {
        (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])).then(b.cmp(&a)))
            .filter(|&d| hi[d] > lo[d])
    };
    let dim = match widest(tight_box(entries.iter().step_by(stride).map(|e| &e.p))) {
        Some(d) => d,
        None => match widest(tight_box(entries.iter().map(|e| &e.p))) {
            Some(d) => d,
            None => return leaf(nodes, entries),
        },
    };
    let mid = entries.len() / 2;
    entries.select_nth_unstable_by(mid, |a, b| {
        a.p[dim].total_cmp(&b.p[dim]).then(a.id.cmp(&b.id))
    });
    let me = nodes.len();
    nodes.push(Node {
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
        a: 0,
        b: 0,
        dim: dim as u8,
    });
    let (left, right) = entries.split_at_mut(mid);
    if left.len() + right.len() >= PARALLEL_BUILD_MIN {
        // The two halves on two threads, each into its own list, then joined in preorder:
        // the same nodes as one thread builds (the partitions do not depend on the thread).
        let (l, r) = rayon::join(
            || {
                let mut l = Vec::new();
                build(left, start, &mut l);
                l
            },
            || {
                let mut r = Vec::new();
                build(right, start + mid, &mut r);
                r
            },
        );
        append_subtree(nodes, l);
        nodes[me].a = nodes.len() as u32;
        append_subtree(nodes, r);
    } else {
        build(left, start, nodes);
        nodes[me].a = nodes.len() as u32;
        build(right, start + mid, nodes);
    }
}

/// Points sampled (at most, about) to pick a node's split axis.
const SPLIT_SAMPLE: usize = 64;

/// Sets every inner node's box of `nodes` (in preorder) to the union of its children's.
fn refit_inner_boxes(nodes: &mut [Node]) {
    // Children first: they follow their parent.
    for i in (0..nodes.len()).rev() {
        if nodes[i].dim != LEAF {
            let (l, r) = (nodes[i + 1], nodes[nodes[i].a as usize]);
            nodes[i].lo = std::array::from_fn(|d| smaller(l.lo[d], r.lo[d]));
            nodes[i].hi = std::array::from_fn(|d| larger(l.hi[d], r.hi[d]));
        }
    }
}

/// Points from which a subtree's halves are built in parallel.
const PARALLEL_BUILD_MIN: usize = 1 << 15;

/// Appends the nodes of a subtree built into a list of its own: its inner nodes' child
/// indices move by where it starts (a leaf's entry range is already absolute).
fn append_subtree(nodes: &mut Vec<Node>, sub: Vec<Node>) {
    let offset = nodes.len() as u32;
    nodes.extend(sub.into_iter().map(|mut n| {
        if n.dim != LEAF {
            n.a += offset;
        }
        n
    }));
}

/// Sets every box of `nodes` (a tree's, in preorder, its leaves over entry ranges of `rel`)
/// to the tight box of its points; a leaf without points gets an empty box (infinite bounds:
/// every distance to it is +inf).
fn refit_boxes(nodes: &mut [Node], rel: &[[f64; 3]]) {
    for n in nodes.iter_mut().filter(|n| n.dim == LEAF) {
        (n.lo, n.hi) = tight_box(&rel[n.a as usize..n.b as usize]);
    }
    refit_inner_boxes(nodes);
}

/// The tight box `(lo, hi)` of `points`; of none, the empty box (infinite bounds).
fn tight_box<'a>(points: impl IntoIterator<Item = &'a [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for d in 0..3 {
            // (The box second: a NaN coordinate leaves it as it was, as `f64::min` did.)
            lo[d] = smaller(p[d], lo[d]);
            hi[d] = larger(p[d], hi[d]);
        }
    }
    (lo, hi)
}

/// Squared distance from `q` to the box `lo..=hi`, summed x, y, z from the same differences
/// as [`dist_sq`], so it never rounds above the distance of a point inside the box.
#[inline]
fn point_box_dist_sq(lo: &[f64; 3], hi: &[f64; 3], q: &[f64; 3]) -> f64 {
    // Branch-free: at most one of the two differences is positive.
    let axis = |d: usize| larger(larger(lo[d] - q[d], q[d] - hi[d]), 0.0);
    let (dx, dy, dz) = (axis(0), axis(1), axis(2));
    dx * dx + dy * dy + dz * dz
}

/// The larger of `a` and `b`, `b` when either is NaN: one `maxsd`, where `f64::max`'s NaN
/// rule (the other operand) costs a compare and a blend more. The same as `f64::max` for
/// numbers; the box distances' `larger(.., 0.0)` keeps its answer for a NaN query (0).
/// About 5-8% of the instructions of a search.
#[inline]
fn larger(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

/// The smaller of `a` and `b` (`b` when either is NaN; see [`larger`]).
#[inline]
fn smaller(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

/// Squared distance, summed x, y, z (as [`point_box_dist_sq`]).
#[inline]
fn dist_sq(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// `a - b`.
pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic cloud with many exact ties (points on a 0.25 m lattice, some twice).
    fn lattice_cloud(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as f64 / (1u64 << 31) as f64
        };
        let mut pts: Vec<[f64; 3]> = (0..n)
            .map(|_| {
                [
                    1000.0 + (next() * 80.0).floor() * 0.25,
                    2000.0 + (next() * 40.0).floor() * 0.25,
                    (next() * 20.0).floor() * 0.25,
                ]
            })
            .collect();
        let dup: Vec<[f64; 3]> = pts.iter().step_by(7).copied().collect();
        pts.extend(dup);
        pts
    }

    fn brute_nearest(pts: &[[f64; 3]], o: [f64; 3], q: [f64; 3], k: usize) -> Vec<(usize, f64)> {
        let q = sub(q, o);
        let mut all: Vec<(usize, f64)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (i, dist_sq(&q, &sub(*p, o))))
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }

    #[test]
    fn nearest_is_the_k_smallest_distance_index_pairs() {
        let pts = lattice_cloud(3000, 7);
        let o = [1000.0, 2000.0, 0.0];
        let tree = LocalTree::new(&pts, o);
        assert_eq!(tree.len(), pts.len());
        for (t, &q) in pts.iter().step_by(37).enumerate() {
            // Queries on points (many ties) and off the lattice.
            let q = if t % 2 == 0 {
                q
            } else {
                [q[0] + 0.1, q[1] - 0.05, q[2] + 0.125]
            };
            for k in [1, 4, 8, 16, 40] {
                assert_eq!(tree.nearest(q, k), brute_nearest(&pts, o, q, k), "k {k}");
            }
            assert_eq!(
                tree.nearest_one(q),
                brute_nearest(&pts, o, q, 1).first().copied()
            );
        }
    }

    #[test]
    fn groups_are_runs_of_the_leaf_order() {
        let pts = lattice_cloud(3000, 11);
        let tree = LocalTree::new(&pts, [1000.0, 2000.0, 0.0]).subset(|i| i % 3 != 0);
        let groups = tree.groups(32);
        let order: Vec<usize> = tree.leaf_order().collect();
        // Every point in one group, groups in leaf order, places counting up from 0.
        let mut last = (0, 0);
        for (t, &i) in order.iter().enumerate() {
            let (g, p) = (groups.of(i), groups.place(i));
            if t > 0 {
                assert!(
                    (g == last.0 && p == last.1 + 1) || (g == last.0 + 1 && p == 0),
                    "point {i}: group {g} place {p} after {last:?}"
                );
            }
            last = (g, p);
        }
        assert_eq!(last.0 + 1, groups.len());
        assert!(groups.len() * 32 >= tree.len() && groups.len() < tree.len() / 4);
    }

    #[test]
    fn a_cleared_point_has_no_flagged_neighbour() {
        let pts = lattice_cloud(4000, 13);
        let o = [1000.0, 2000.0, 0.0];
        let tree = LocalTree::new(&pts, o);
        let groups = tree.groups(32);
        // Flagged: the points within 1.5 m of a few spots, and a sprinkle (ties with
        // unflagged copies of the same place among them).
        let spots = [
            [1005.0, 2003.0, 2.0],
            [1012.0, 2008.0, 4.0],
            [1018.5, 2001.0, 1.0],
        ];
        let flagged: Vec<bool> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                i % 11 == 0
                    || spots.iter().any(|s| {
                        let d = sub(*p, *s);
                        d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= 2.25
                    })
            })
            .collect();
        for k in [1, 8, 12] {
            let (mut cleared, mut clear_truly) = (0, 0);
            for g in 0..groups.len() {
                let clear = tree.clear_in_group(&groups, g, k, 64, |i| flagged[i]);
                for (i, &p) in pts.iter().enumerate().filter(|&(i, _)| groups.of(i) == g) {
                    let truly = brute_nearest(&pts, o, p, k)
                        .iter()
                        .all(|&(j, _)| !flagged[j]);
                    clear_truly += usize::from(truly);
                    if clear >> groups.place(i) & 1 == 1 {
                        cleared += 1;
                        assert!(truly, "point {i} (k {k}) cleared with a flagged neighbour");
                    }
                }
            }
            // The group's bound of each point's reach is loose at the group's edges, the
            // more so the larger k and the more scattered the cloud, but for the mean
            // filter's 8 a good part of the points with no flagged neighbour are found.
            assert!(
                cleared > 0 && (k != 8 || 3 * cleared > clear_truly),
                "{cleared} of {clear_truly} points clear, k {k}"
            );
        }
        // A cap on the flagged points found gives up rather than guess.
        let g = groups.of(0);
        assert_eq!(tree.clear_in_group(&groups, g, 8, 0, |_| true), 0);
        assert_ne!(tree.clear_in_group(&groups, g, 8, 0, |_| false), 0);
    }

    #[test]
    fn radius_queries_match_brute_force() {
        let pts = lattice_cloud(2000, 11);
        let o = [1000.0, 2000.0, 0.0];
        let tree = LocalTree::new(&pts, o);
        for &q in pts.iter().step_by(53) {
            for r in [0.0, 0.25, 0.5, 1.3] {
                let want: Vec<usize> = (0..pts.len())
                    .filter(|&i| dist_sq(&sub(q, o), &sub(pts[i], o)) <= r * r)
                    .collect();
                assert_eq!(tree.within(q, r), want);
                assert_eq!(tree.count_within(q, r), want.len());
                let last = want.last().copied();
                assert_eq!(tree.any_within(q, r, |i| Some(i) == last), last.is_some());
            }
        }
    }

    #[test]
    fn a_subset_answers_as_a_tree_built_over_it() {
        let pts = lattice_cloud(3000, 5);
        let o = [1000.0, 2000.0, 0.0];
        let tree = LocalTree::new(&pts, o);
        // Every third point, a block of them (whole leaves emptied), none, all.
        let picks: [&dyn Fn(usize) -> bool; 4] = [
            &|i| i % 3 != 1,
            &|i| pts[i][0] > 1010.0,
            &|_| false,
            &|_| true,
        ];
        for keep in picks {
            let sub_pts: Vec<[f64; 3]> = (0..pts.len())
                .filter(|&i| keep(i))
                .map(|i| pts[i])
                .collect();
            let sub = tree.subset(keep);
            assert_eq!(sub.len(), sub_pts.len());
            let built = LocalTree::new(&sub_pts, o);
            for (t, &q) in pts.iter().step_by(29).enumerate() {
                let q = if t % 2 == 0 {
                    q
                } else {
                    [q[0] - 0.1, q[1] + 0.05, q[2] + 0.125]
                };
                for k in [1, 8, 10] {
                    let want = brute_nearest(&sub_pts, o, q, k);
                    assert_eq!(sub.nearest(q, k), want, "k {k}");
                    assert_eq!(built.nearest(q, k), want, "k {k}");
                }
                for r in [0.25, 1.3] {
                    assert_eq!(sub.within(q, r), built.within(q, r));
                }
            }
        }
    }

    #[test]
    fn a_search_bounded_by_a_known_point_finds_the_nearest() {
        let pts = lattice_cloud(2000, 3);
        let o = [1000.0, 2000.0, 0.0];
        let tree = LocalTree::new(&pts, o);
        for (t, &q) in pts.iter().step_by(17).enumerate() {
            let q = [q[0] + 0.07, q[1] - 0.03 * (t % 3) as f64, q[2] + 0.125];
            let want = tree.nearest_one(q);
            // The bound of any point of the tree, near or far, the nearest itself included.
            for hint in [t * 7 % pts.len(), want.map_or(0, |w| w.0)] {
                let bound = tree.dist_sq_between(q, pts[hint]);
                let got = tree.with_nearest_within(q, 1, bound, |nb| nb.first().copied());
                assert_eq!(got, want, "hint {hint}");
            }
            // Below the nearest point's distance there is none, for one neighbour as for
            // more (the single-nearest search has a path of its own).
            let (_, d_sq) = want.unwrap();
            let below = d_sq * (1.0 - 1e-12);
            for k in [1, 2] {
                let n = tree.with_nearest_within(q, k, below, |nb| nb.len());
                assert_eq!(n, 0, "k {k}");
            }
        }
    }

    #[test]
    fn a_moved_tree_answers_as_a_tree_built_over_the_new_places() {
        let pts = lattice_cloud(2500, 9);
        let o = [1000.0, 2000.0, 0.0];
        let tree = LocalTree::new(&pts, o);
        // A smooth warp, then points scattered far from their old neighbours.
        let bent: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| {
                [
                    p[0] + 0.3 * (p[1] * 0.1).sin(),
                    p[1] - 0.2,
                    p[2] + 0.01 * (p[0] % 1.0),
                ]
            })
            .collect();
        let scattered: Vec<[f64; 3]> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if i % 5 == 0 {
                    [p[0] + 7.0, p[1], p[2] - 3.0]
                } else {
                    *p
                }
            })
            .collect();
        for new_pts in [&bent, &scattered] {
            let mut moved = tree.clone();
            moved.move_to(new_pts);
            let built = LocalTree::new(new_pts, o);
            for &q in new_pts.iter().step_by(31) {
                for k in [1, 10] {
                    assert_eq!(moved.nearest(q, k), brute_nearest(new_pts, o, q, k));
                    assert_eq!(moved.nearest(q, k), built.nearest(q, k));
                }
                assert_eq!(moved.within(q, 0.6), built.within(q, 0.6));
            }
            // Moved back, it answers as the first tree.
            let mut back = moved;
            back.move_to(&pts);
            assert_eq!(back.nearest(pts[3], 4), tree.nearest(pts[3], 4));
        }
    }

    #[test]
    fn empty_and_coincident_clouds() {
        let empty = LocalTree::new(&[], [0.0; 3]);
        assert!(empty.is_empty());
        assert!(empty.nearest([1.0; 3], 3).is_empty());
        assert_eq!(empty.nearest_one([1.0; 3]), None);
        assert_eq!(empty.count_within([0.0; 3], 5.0), 0);
        let same = vec![[5.0, 5.0, 5.0]; 100];
        let tree = LocalTree::new(&same, [0.0; 3]);
        assert_eq!(
            tree.nearest([5.0, 5.0, 6.0], 3),
            vec![(0, 1.0), (1, 1.0), (2, 1.0)]
        );
        assert_eq!(tree.count_within([5.0; 3], 0.0), 100);
        assert_eq!(tree.count_within([5.0; 3], f64::NAN), 0);
    }
}
