//! The per-point stages of the paper's change detection (section IV-B), each a small function
//! over positions in one local frame: the response with the normal gate, the kNN mean
//! filter, the threshold with isolated-point removal, and repopulation.
//!
//! Where it sits: stages 4 to 6 and 8 of [`super::compare_clouds`]. It takes the non-ground
//! points (after [`super::ground`]) and their normals ([`super::normals`]); the changes it
//! keeps go through the visibility checks ([`super::visibility`], stage 7), and repopulation
//! grows the survivors back.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::knn::{Groups, LocalTree};
use super::normals::{compatible, NormalCache};

/// The reference side of the response: the other epoch's points, their tree and normals.
pub struct Reference<'a> {
    /// Positions (world).
    pub xyz: &'a [[f64; 3]],
    /// Tree over `xyz`.
    pub tree: &'a LocalTree,
    /// Unoriented normals of `xyz`, zero where degenerate, computed as the gate asks.
    pub normals: &'a NormalCache,
}

impl Reference<'_> {
    /// The normal of reference point `j`.
    pub fn normal(&self, j: usize) -> [f32; 3] {
        self.normals.get(self.xyz, self.tree, j)
    }
}

/// Candidates [`ResponseSearch::at`] looks at before it asks for all of them.
const FEW_CANDIDATES: usize = 4;

/// The normal gate of the response.
#[derive(Debug, Clone, Copy)]
pub struct Gate {
    /// Largest angle between matched normals, degrees.
    pub angle_deg: f64,
    /// Nearest reference points searched for a compatible one.
    pub candidates: usize,
    /// With no compatible candidate, the nearest candidate's distance (else the farthest's).
    pub fallback_nearest: bool,
    /// The most the gate may raise a response above the nearest point's distance, metres
    /// (δ_cd or more: no bound).
    pub margin_m: f64,
}

/// C(x) = min(δ_cd, distance to the nearest point of the reference whose normal is within
/// the angle of x's normal), metres, for one point x at a time. The search looks at the
/// gate's `candidates` nearest reference points and takes the first compatible one; none
/// compatible gives the distance of the nearest candidate when `fallback_nearest` (the
/// mismatch is taken for normal noise), else of the farthest (the nearest compatible point is
/// at least that far). δ_cd would make a full-strength change of every point with scattered
/// normals around it, foliage or a noisy facade edge, however close the other epoch's points
/// are. Whatever the gate finds, the response is at most the nearest point's distance plus
/// the gate's `margin_m`: a mismatch of normals with a point that near is evidence of a
/// change only up to that margin.
pub struct ResponseSearch<'a> {
    reference: &'a Reference<'a>,
    delta_cd_m: f64,
    delta_sq: f64,
    cos_max: f32,
    /// Candidates searched, at most the reference's size.
    all: usize,
    fallback_nearest: bool,
    margin_m: f64,
}

impl<'a> ResponseSearch<'a> {
    /// `gate.margin_m` must be 0 or more (the configuration checks it; NaN would mean no
    /// bound).
    pub fn new(reference: &'a Reference<'a>, delta_cd_m: f64, gate: Gate) -> Self {
        debug_assert!(gate.margin_m >= 0.0, "normal gate margin {}", gate.margin_m);
        ResponseSearch {
            reference,
            delta_cd_m,
            delta_sq: delta_cd_m * delta_cd_m,
            cos_max: gate.angle_deg.to_radians().cos() as f32,
            all: gate.candidates.max(1).min(reference.tree.len()),
            fallback_nearest: gate.fallback_nearest,
            margin_m: gate.margin_m,
        }
    }

    /// Bounds of [`at`](Self::at)`(q, normal)` for any normal, from the nearest reference
    /// point alone (one cheap query, no normals): at least that point's distance (every
    /// candidate the gate may take is as far or farther), at most that distance plus the
    /// gate's margin (`gated`; without the gate the response is the lower bound), both
    /// capped at δ_cd. Each is the value [`at`](Self::at) would round to f32 at the bound, so
    /// `lo <= at(q, normal) <= hi` holds exactly.
    pub fn bounds(&self, q: [f64; 3], gated: bool) -> (f32, f32) {
        let nearest = self
            .reference
            .tree
            .with_nearest_within(q, 1, self.delta_sq, |nb| nb.first().copied());
        match nearest {
            None => (self.delta_cd_m as f32, self.delta_cd_m as f32),
            Some((_, d_sq)) => self.bounds_at(d_sq, gated),
        }
    }

    /// The bounds when the nearest reference point lies `d_sq` (squared, within δ_cd) away;
    /// each grows with `d_sq`.
    fn bounds_at(&self, d_sq: f64, gated: bool) -> (f32, f32) {
        let d = d_sq.sqrt();
        let lo = d.min(self.delta_cd_m) as f32;
        let hi = if gated {
            // `at`'s answer is min(some candidate's distance or the cap, cap) with the cap
            // min(δ_cd, d + margin): never above the cap.
            self.delta_cd_m.min(d + self.margin_m) as f32
        } else {
            lo
        };
        (lo, hi)
    }

    /// Whether the upper bound of [`bounds`](Self::bounds)`(q, gated)` is at or below
    /// `tau_m`: the same answer from a cheaper search, which stops at the first reference
    /// point near enough to give it. The bound grows with the nearest point's distance, so
    /// it is at or below `tau_m` exactly when some point within δ_cd gives a bound that is;
    /// those lie within `tau_m` (less the margin, when gated) of `q`, and each found is
    /// judged by the bound's own formula.
    pub fn upper_at_most(&self, q: [f64; 3], gated: bool, tau_m: f64) -> bool {
        self.upper_at_most_from(q, gated, tau_m, &mut None)
    }

    /// [`upper_at_most`](Self::upper_at_most), trying the reference point `hint` first
    /// (the one that answered a query nearby), and leaving in it the point that answers this
    /// one: a run of queries along a surface mostly shares it, and skips the search. The
    /// answer does not depend on the hint.
    pub fn upper_at_most_from(
        &self,
        q: [f64; 3],
        gated: bool,
        tau_m: f64,
        hint: &mut Option<usize>,
    ) -> bool {
        let delta_cd_m = self.delta_cd_m;
        // No bound exceeds δ_cd (as f32), nor the answer for no point within it.
        if f64::from(delta_cd_m as f32) <= tau_m {
            return true;
        }
        let margin_m = if gated { self.margin_m } else { 0.0 };
        let tree = self.reference.tree;
        let gives = |j: usize| {
            let d_sq = tree.dist_sq_between(q, self.reference.xyz[j]);
            d_sq <= self.delta_sq && f64::from(self.bounds_at(d_sq, gated).1) <= tau_m
        };
        if hint.is_some_and(gives) {
            return true;
        }
        // Generous for rounding: the formula decides each point found.
        let reach_m = ((tau_m - margin_m).max(0.0) * (1.0 + 1e-6) + 1e-6).min(delta_cd_m);
        tree.any_within(q, reach_m, |j| {
            let yes = gives(j);
            if yes {
                *hint = Some(j);
            }
            yes
        })
    }

    /// The response of the point `q` with the unoriented normal `normal` (zero: degenerate;
    /// `None` switches the gate off: plain nearest neighbour).
    pub fn at(&self, q: [f64; 3], normal: Option<[f32; 3]>) -> f32 {
        let (tree, delta_cd_m, delta_sq) = (self.reference.tree, self.delta_cd_m, self.delta_sq);
        let compatible_with = |qn, j| compatible(qn, self.reference.normal(j), self.cos_max);
        // Every search stops at δ_cd: a point farther than that is a match (the response is
        // δ_cd, or the cap below, whatever its normal), so a list cut short by the search
        // radius ends in a match. Most points match their nearest neighbour: one cheap query
        // settles them (its distance is the least there is, whichever of equally near points
        // it names).
        let Some((j, d_sq)) = tree.with_nearest_within(q, 1, delta_sq, |nb| nb.first().copied())
        else {
            return delta_cd_m as f32;
        };
        let qn = match normal {
            Some(qn) if !compatible_with(qn, j) => qn,
            _ => return d_sq.sqrt().min(delta_cd_m) as f32,
        };
        // The gate's answer: at most δ_cd, and at most the nearest distance plus the margin.
        // The searches below still reach δ_cd (the nearest-candidate fallback needs them to).
        let cap_m = delta_cd_m.min(d_sq.sqrt() + self.margin_m);
        // Then a few candidates, then all of them: the first match of a short list is the
        // first match of the long one (every point nearer than the short list's last is in
        // it; ties give the same distance).
        let first_match = |nb: &[(usize, f64)], k: usize| {
            nb.iter()
                .find(|&&(j, _)| compatible_with(qn, j))
                .map(|&(_, d_sq)| d_sq.sqrt())
                .or((nb.len() < k).then_some(cap_m))
        };
        let all = self.all;
        let few = FEW_CANDIDATES.min(all);
        if few > 1 && few < all {
            if let Some(d) = tree.with_nearest_within(q, few, delta_sq, |nb| first_match(nb, few)) {
                return d.min(cap_m) as f32;
            }
        }
        let d = tree.with_nearest_within(q, all, delta_sq, |nb| {
            first_match(nb, all).unwrap_or_else(|| {
                // None compatible: the bound the search proves (see the type's doc).
                let fallback = if self.fallback_nearest {
                    nb.first()
                } else {
                    nb.last()
                };
                fallback.map_or(cap_m, |&(_, d_sq)| d_sq.sqrt())
            })
        });
        d.min(cap_m) as f32
    }
}

/// The filtered response of a point set (the stable subset of one epoch): the kNN mean filter
/// over each point and its `k` nearest neighbours of the raw response, or the raw response
/// when the filter is off. Every value is computed once, when first asked for (from any
/// thread): a tile's labels depend on the points near its core only, so the buffer's far side
/// is never computed. Each value is a function of the point set alone, so it is the same
/// whichever points are asked about, in whatever order.
pub struct Filtered<'a> {
    xyz: &'a [[f64; 3]],
    /// Tree over `xyz`.
    tree: &'a LocalTree,
    /// Neighbours of the mean filter; `None`: no filter.
    mean_filter_k: Option<usize>,
    raw_of: &'a (dyn Fn(usize) -> f32 + Sync),
    raw: Vec<OnceLock<f32>>,
    /// Empty when there is no filter.
    filtered: Vec<OnceLock<f32>>,
    /// Cheap bounds of the raw responses (see [`Filtered::with_bounds`]); `None`: none.
    bounds_of: Option<&'a dyn RawBounds>,
    bounds: Vec<OnceLock<(f32, f32)>>,
    /// With the filter: whether each upper bound is at or below the threshold (the groups'
    /// question).
    upper_low: Vec<OnceLock<bool>>,
    /// Whether the filtered response is above the threshold asked of [`Filtered::above`].
    above: Vec<OnceLock<bool>>,
    /// With the filter: the means of the bounds over each point's neighbours, where asked.
    mean_bounds: Vec<OnceLock<(f32, f32)>>,
    /// With bounds and the filter: the tree's points in groups of neighbours, and per group
    /// the points whose filters average only upper bounds at or below the threshold (a
    /// bitmask, see [`Filtered::above`]).
    groups: Option<Groups>,
    group_low: Vec<OnceLock<u64>>,
}

/// Upper bounds above the threshold near a group beyond which [`Filtered::above`] leaves
/// its points to their own searches.
const FILTER_GROUP_HIGH_MAX: usize = 16;

/// Points of a group whose filters [`Filtered::above`] settles at once.
const FILTER_GROUP_POINTS: usize = 32;

/// Cheap bounds of the raw responses of a point set, for [`Filtered::with_bounds`]; any
/// `Fn(usize) -> (f32, f32)` gives them.
pub trait RawBounds: Sync {
    /// `(lo, hi)` with `lo <= raw(i) <= hi` exactly (as f32).
    fn bounds(&self, i: usize) -> (f32, f32);

    /// Whether `hi` of [`bounds`](Self::bounds)`(i)` is at or below `tau_m`: the same
    /// answer, from a cheaper search where there is one. `hint` carries what one call may
    /// tell the next about a nearby point (the answer must not depend on it).
    fn upper_at_most(&self, i: usize, tau_m: f64, hint: &mut Option<usize>) -> bool {
        let _ = hint;
        f64::from(self.bounds(i).1) <= tau_m
    }
}

impl<F: Fn(usize) -> (f32, f32) + Sync> RawBounds for F {
    fn bounds(&self, i: usize) -> (f32, f32) {
        self(i)
    }
}

impl<'a> Filtered<'a> {
    /// Nothing computed yet; `raw_of(i)` is the raw response of `xyz[i]`.
    pub fn new(
        xyz: &'a [[f64; 3]],
        tree: &'a LocalTree,
        mean_filter_k: Option<usize>,
        raw_of: &'a (dyn Fn(usize) -> f32 + Sync),
    ) -> Self {
        let cells = |n: usize| (0..n).map(|_| OnceLock::new()).collect();
        Filtered {
            xyz,
            tree,
            mean_filter_k,
            raw_of,
            raw: cells(xyz.len()),
            filtered: cells(if mean_filter_k.is_some() {
                xyz.len()
            } else {
                0
            }),
            bounds_of: None,
            bounds: Vec::new(),
            upper_low: Vec::new(),
            above: Vec::new(),
            mean_bounds: Vec::new(),
            groups: None,
            group_low: Vec::new(),
        }
    }

    /// Gives [`above`](Self::above) cheap bounds of each raw response: `bounds_of(i)` is
    /// `(lo, hi)` with `lo <= raw_of(i) <= hi` exactly (as f32). A point whose filtered
    /// response the bounds alone place on one side of the threshold is decided without its
    /// raw responses (most points of a tile: the costly part of a raw response is the
    /// normals its gate compares, and the nearest point's distance bounds it).
    pub fn with_bounds(mut self, bounds_of: &'a dyn RawBounds) -> Self {
        let n = self.xyz.len();
        self.bounds_of = Some(bounds_of);
        self.bounds = (0..n).map(|_| OnceLock::new()).collect();
        self.above = (0..n).map(|_| OnceLock::new()).collect();
        if self.mean_filter_k.is_some() {
            self.upper_low = (0..n).map(|_| OnceLock::new()).collect();
            self.mean_bounds = (0..n).map(|_| OnceLock::new()).collect();
            let groups = self.tree.groups(FILTER_GROUP_POINTS);
            self.group_low = (0..groups.len()).map(|_| OnceLock::new()).collect();
            self.groups = Some(groups);
        }
        self
    }

    /// Whether the filtered response of `i` is above `tau_m` (the same `tau_m` at every
    /// call). With bounds, decided from them where they suffice, else from the filtered
    /// response itself (computed then, as [`get`](Self::get) would). The bounds' means are
    /// taken by the same `mean` as the raw responses', over the same neighbours, and it is
    /// monotone, so each lies on its side of the filtered response and a decision is the one
    /// [`get`](Self::get) gives. Only the bounds are read (never a raw response another call
    /// may have computed first), so whether the filtered response of `i` is computed, and
    /// what [`computed`](Self::computed) then says, does not depend on the order of the
    /// calls.
    pub fn above(&self, i: usize, tau_m: f64) -> bool {
        let Some(bounds_of) = self.bounds_of else {
            return f64::from(self.get(i)) > tau_m;
        };
        *self.above[i].get_or_init(|| match self.mean_filter_k {
            None => {
                let (lo, hi) = self.bound(i, bounds_of);
                side(f64::from(lo), f64::from(hi), tau_m)
                    .unwrap_or_else(|| f64::from(self.raw(i)) > tau_m)
            }
            // A group whose filters average upper bounds at or below tau_m only: each
            // mean of them is at most their largest, so at or below tau_m too.
            Some(_) if self.group_low(i, tau_m, bounds_of) => false,
            // Undecided: the exact mean, over the neighbours just found.
            Some(k) => self.tree.with_nearest(self.xyz[i], k + 1, |nb| {
                let (lo, hi) =
                    *self.mean_bounds[i].get_or_init(|| self.means_of_bounds(nb, bounds_of));
                side(f64::from(lo), f64::from(hi), tau_m).unwrap_or_else(|| {
                    let v = *self.filtered[i].get_or_init(|| mean(nb, |j| self.raw(j)));
                    f64::from(v) > tau_m
                })
            }),
        })
    }

    /// Whether the filtered response of `i` is `v_m` or more: from the means of its bounds
    /// where they tell (those [`above`](Self::above) took, when it asked about `i`), else
    /// from the filtered response itself (computed then). Like `above`, it reads only bounds
    /// to decide, so what it computes does not depend on the order of the calls.
    pub fn at_least(&self, i: usize, v_m: f64) -> bool {
        let Some(bounds_of) = self.bounds_of else {
            return f64::from(self.get(i)) >= v_m;
        };
        let (lo, hi) = match self.mean_filter_k {
            None => self.bound(i, bounds_of),
            Some(k) => *self.mean_bounds[i].get_or_init(|| {
                self.tree
                    .with_nearest(self.xyz[i], k + 1, |nb| self.means_of_bounds(nb, bounds_of))
            }),
        };
        if f64::from(lo) >= v_m {
            true
        } else if f64::from(hi) < v_m {
            false
        } else {
            f64::from(self.get(i)) >= v_m
        }
    }

    /// Whether every point the mean filter may take for `i` has an upper bound at or below
    /// `tau_m`, as its group's search finds (see [`LocalTree::clear_in_group`]).
    fn group_low(&self, i: usize, tau_m: f64, bounds_of: &dyn RawBounds) -> bool {
        let (Some(groups), Some(k)) = (&self.groups, self.mean_filter_k) else {
            return false;
        };
        let g = groups.of(i);
        let clear = *self.group_low[g].get_or_init(|| {
            // The points around a group are asked in leaf order: neighbours, mostly near
            // the same point of the other epoch.
            let mut hint = None;
            self.tree
                .clear_in_group(groups, g, k + 1, FILTER_GROUP_HIGH_MAX, |j| {
                    !*self.upper_low[j].get_or_init(|| bounds_of.upper_at_most(j, tau_m, &mut hint))
                })
        });
        let t = groups.place(i);
        t < 64 && clear >> t & 1 == 1
    }

    /// The bounds of point `i`'s raw response.
    fn bound(&self, i: usize, bounds_of: &dyn RawBounds) -> (f32, f32) {
        *self.bounds[i].get_or_init(|| bounds_of.bounds(i))
    }

    /// The means of the bounds of the raw responses of `nb`: bounds of their mean.
    fn means_of_bounds(&self, nb: &[(usize, f64)], bounds_of: &dyn RawBounds) -> (f32, f32) {
        (
            mean(nb, |j| self.bound(j, bounds_of).0),
            mean(nb, |j| self.bound(j, bounds_of).1),
        )
    }

    fn raw(&self, i: usize) -> f32 {
        *self.raw[i].get_or_init(|| (self.raw_of)(i))
    }

    /// The filtered response of point `i`.
    pub fn get(&self, i: usize) -> f32 {
        let Some(k) = self.mean_filter_k else {
            return self.raw(i);
        };
        *self.filtered[i].get_or_init(|| {
            self.tree
                .with_nearest(self.xyz[i], k + 1, |nb| mean(nb, |j| self.raw(j)))
        })
    }

    /// The filtered response of point `i` if it has been asked for.
    pub fn computed(&self, i: usize) -> Option<f32> {
        match self.mean_filter_k {
            Some(_) => self.filtered[i].get().copied(),
            None => self.raw[i].get().copied(),
        }
    }
}

/// The mean filter: the mean of `value` over the neighbours `nb` (0 for none), summed in f64
/// in their order and rounded to f32. Monotone in every value, so the means of bounds are
/// bounds of the mean.
fn mean(nb: &[(usize, f64)], value: impl Fn(usize) -> f32) -> f32 {
    if nb.is_empty() {
        return 0.0;
    }
    let sum: f64 = nb.iter().map(|&(j, _)| f64::from(value(j))).sum();
    (sum / nb.len() as f64) as f32
}

/// Which side of `tau_m` a value in `lo..=hi` lies on, where the bounds tell.
fn side(lo: f64, hi: f64, tau_m: f64) -> Option<bool> {
    if hi <= tau_m {
        Some(false)
    } else if lo > tau_m {
        Some(true)
    } else {
        None
    }
}

/// The radius of the isolated-point test for each point.
pub struct IsolatedRadius<'a> {
    /// The radius where points are dense, metres (the paper's fixed radius).
    pub min_m: f64,
    /// Where the stable points are sparser, the radius grows to this many times the distance
    /// of a point's `min_neighbors`-th nearest other stable point (0: the fixed `min_m`).
    pub spacing_factor: f64,
    /// Tree over all the points the flags belong to.
    pub stable_tree: &'a LocalTree,
}

impl IsolatedRadius<'_> {
    /// The radius of the test at `p`, a point of the tree, metres.
    pub fn at(&self, p: [f64; 3], min_neighbors: usize) -> f64 {
        if self.spacing_factor > 0.0 {
            self.stable_tree
                .with_nearest(p, min_neighbors + 1, |nb| nb.last().copied())
                .map_or(self.min_m, |(_, d_sq)| {
                    (self.spacing_factor * d_sq.sqrt()).max(self.min_m)
                })
        } else {
            self.min_m
        }
    }

    /// The isolated-point test of the flagged point `p` of the tree: whether at least
    /// `min_neighbors` other points of the tree that `flagged` accepts lie within its radius.
    /// It stops as soon as it has found them (the answer does not depend on the order).
    pub fn has_company(
        &self,
        p: [f64; 3],
        flagged: impl Fn(usize) -> bool,
        min_neighbors: usize,
    ) -> bool {
        // `p` is flagged and within its own radius: it counts itself.
        let radius_m = self.at(p, min_neighbors);
        at_least_within(self.stable_tree, p, radius_m, flagged, min_neighbors + 1)
    }

    /// The same test with the company sought among the points of `tree` (the flagged point's
    /// whole cloud, say) at the radius the stable points give: whether at least
    /// `min_neighbors` points of `tree` that `company` accepts (it must refuse `p` itself)
    /// lie within it. It stops as soon as it has found them.
    pub fn has_company_among(
        &self,
        p: [f64; 3],
        tree: &LocalTree,
        company: impl Fn(usize) -> bool,
        min_neighbors: usize,
    ) -> bool {
        min_neighbors == 0
            || at_least_within(tree, p, self.at(p, min_neighbors), company, min_neighbors)
    }
}

/// Whether at least `needed` points of `tree` within `radius_m` of `p` are accepted by `pred`;
/// it stops as soon as it has found them.
fn at_least_within(
    tree: &LocalTree,
    p: [f64; 3],
    radius_m: f64,
    pred: impl Fn(usize) -> bool,
    needed: usize,
) -> bool {
    let mut count = 0;
    tree.any_within(p, radius_m, |j| {
        count += usize::from(pred(j));
        count >= needed
    })
}

/// Repopulation: every point of `full` within `radius_m` of a seed takes the value of its
/// nearest seed. Returns, per point of `full`, the index of that seed (None if none).
pub fn repopulate(
    full: &[[f64; 3]],
    seeds: &[[f64; 3]],
    radius_m: f64,
    origin: [f64; 3],
) -> Vec<Option<usize>> {
    let tree = LocalTree::new(seeds, origin);
    let r_sq = radius_m * radius_m;
    full.par_iter()
        .map(|&p| {
            tree.nearest(p, 1)
                .first()
                .and_then(|&(j, d_sq)| (d_sq <= r_sq).then_some(j))
        })
        .collect()
}

/// Gated repopulation: grows from `seeds` (indices into `full`) through the points of `full`
/// that `eligible` accepts, hopping at most `radius_m` at a time, for at most `max_hops` hops
/// or until no point is added (a breadth-first flood fill: the result is the set of eligible
/// points within `max_hops` hops of a seed, so it does not depend on the visiting order, and
/// its reach is bounded, so a tile's buffer can hold it). `eligible` is asked, once per point
/// and in sorted batches, only about the points the fill reaches (the test, a response and a
/// visibility check, is the costly part, and changes touch a small part of a cloud).
///
/// `useful(j, h)` says whether point `j`, first reached at hop `h`, can still matter to the
/// caller (a tile's core lies within `(max_hops - h) x radius_m` of it); points it refuses are
/// neither asked about nor grown through. Returns the labelled flags, seeds included; exact
/// for the points `useful` keeps in reach.
pub fn grow_gated(
    full: &[[f64; 3]],
    tree: &LocalTree,
    seeds: &[usize],
    eligible: &(dyn Fn(&[usize]) -> Vec<bool> + Sync),
    useful: &(dyn Fn(usize, u32) -> bool + Sync),
    radius_m: f64,
    max_hops: u32,
) -> Vec<bool> {
    const UNKNOWN: u8 = 0;
    const ON: u8 = 1;
    const REJECTED: u8 = 2;
    let mut state = vec![UNKNOWN; full.len()];
    let mut frontier: Vec<usize> = Vec::new();
    for &s in seeds {
        if state[s] != ON {
            state[s] = ON;
            frontier.push(s);
        }
    }
    let mut hops = 0;
    while !frontier.is_empty() && hops < max_hops {
        hops += 1;
        // Each search keeps only the points not reached yet (most of a dense neighbourhood
        // was reached by the hop before).
        let found: Vec<Vec<usize>> = frontier
            .par_iter()
            .map(|&i| {
                let mut out = Vec::new();
                tree.any_within(full[i], radius_m, |j| {
                    if state[j] == UNKNOWN && useful(j, hops) {
                        out.push(j);
                    }
                    false
                });
                out
            })
            .collect();
        // Sorted and deduplicated here, so the order of each search does not matter.
        let mut cand: Vec<usize> = found.into_iter().flatten().collect();
        cand.sort_unstable();
        cand.dedup();
        let ok = eligible(&cand);
        let mut next = Vec::new();
        for (&j, ok) in cand.iter().zip(ok) {
            if ok {
                state[j] = ON;
                next.push(j);
            } else {
                state[j] = REJECTED;
            }
        }
        frontier = next;
    }
    state.into_iter().map(|s| s == ON).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`ResponseSearch::at`] of every query (`query_normals = None`: no gate).
    fn response(
        queries: &[[f64; 3]],
        query_normals: Option<&[[f32; 3]]>,
        search: &ResponseSearch<'_>,
    ) -> Vec<f32> {
        queries
            .iter()
            .enumerate()
            .map(|(i, &q)| search.at(q, query_normals.map(|n| n[i])))
            .collect()
    }

    fn plane(z: f64, n: usize, step: f64) -> Vec<[f64; 3]> {
        let mut v = Vec::new();
        for i in 0..n {
            for j in 0..n {
                v.push([i as f64 * step, j as f64 * step, z]);
            }
        }
        v
    }

    #[test]
    fn response_respects_the_normal_gate() {
        // Reference: a horizontal plane at z = 0 and a wall x = 10 beside it.
        let mut r = plane(0.0, 10, 1.0);
        let mut rn = vec![[0.0f32, 0.0, 1.0]; r.len()];
        for k in 0..10 {
            r.push([10.0, 5.0, k as f64]);
            rn.push([1.0, 0.0, 0.0]);
        }
        let tree = LocalTree::new(&r, [0.0; 3]);
        let reference = Reference {
            xyz: &r,
            tree: &tree,
            normals: &NormalCache::from_values(&rn),
        };
        // A query 0.5 m in front of the wall with a horizontal normal matches the wall; one
        // with a vertical normal at the same place must find the plane instead (farther).
        let q = [[9.5, 5.0, 3.0], [9.5, 5.0, 3.0]];
        let qn = [[1.0f32, 0.0, 0.0], [0.0, 0.0, 1.0]];
        let gate = |margin_m: f64| Gate {
            angle_deg: 40.0,
            candidates: 16,
            fallback_nearest: false,
            margin_m,
        };
        let search = ResponseSearch::new(&reference, 10.0, gate(10.0));
        let c = response(&q, Some(&qn), &search);
        assert!((c[0] - 0.5).abs() < 1e-6, "{c:?}");
        assert!((c[1] - 9.25f32.sqrt()).abs() < 1e-4, "{c:?}");
        // With a margin, the mismatch raises the response to the nearest distance (the wall,
        // 0.5 m) plus the margin at most; a compatible match is not touched.
        let bounded = ResponseSearch::new(&reference, 10.0, gate(1.0));
        let c = response(&q, Some(&qn), &bounded);
        assert!((c[0] - 0.5).abs() < 1e-6, "{c:?}");
        assert!((c[1] - 1.5).abs() < 1e-6, "{c:?}");
        let wide = ResponseSearch::new(&reference, 10.0, gate(3.0));
        assert!((wide.at(q[1], Some(qn[1])) - 9.25f32.sqrt()).abs() < 1e-4);
        // No gate: the nearest point.
        let c = response(&q, None, &search);
        assert!((c[1] - 0.5).abs() < 1e-6);
        // Clamp at δ_cd.
        assert_eq!(search.at([100.0, 0.0, 0.0], None), 10.0);
    }

    #[test]
    fn the_margin_bounds_a_match_among_the_first_candidates() {
        // Nearest: a point 0.3 m above the query with a normal across its own; then three
        // compatible points 2.5-2.7 m away (found among the first four candidates), then
        // twenty far ones, so that the short list is searched before the long one.
        let mut r = vec![
            [0.0, 0.0, 0.3],
            [2.5, 0.0, 0.0],
            [0.0, 2.6, 0.0],
            [0.0, -2.7, 0.0],
        ];
        let mut rn = vec![
            [1.0f32, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0],
        ];
        for i in 0..20 {
            r.push([8.0 + 0.1 * i as f64, 0.0, 0.0]);
            rn.push([0.0, 0.0, 1.0]);
        }
        let tree = LocalTree::new(&r, [0.0; 3]);
        let reference = Reference {
            xyz: &r,
            tree: &tree,
            normals: &NormalCache::from_values(&rn),
        };
        let at = |margin_m: f64| {
            let gate = Gate {
                angle_deg: 40.0,
                candidates: 16,
                fallback_nearest: true,
                margin_m,
            };
            ResponseSearch::new(&reference, 10.0, gate).at([0.0; 3], Some([0.0, 0.0, 1.0]))
        };
        assert!((at(10.0) - 2.5).abs() < 1e-6);
        assert!((at(1.0) - 1.3).abs() < 1e-6);
        assert!(
            (at(0.0) - 0.3).abs() < 1e-6,
            "margin 0: the gate never raises"
        );
    }

    #[test]
    fn no_compatible_candidate_gives_the_searched_distance_not_delta() {
        // Reference: 8 points within 0.3 m of the query, all with normals across its own.
        let r: Vec<[f64; 3]> = (0..8).map(|i| [0.1 * i as f64 - 0.35, 0.2, 0.0]).collect();
        let rn = vec![[1.0f32, 0.0, 0.0]; r.len()];
        let tree = LocalTree::new(&r, [0.0; 3]);
        let reference = Reference {
            xyz: &r,
            tree: &tree,
            normals: &NormalCache::from_values(&rn),
        };
        let gate = |nearest: bool, margin_m: f64| {
            let gate = Gate {
                angle_deg: 40.0,
                candidates: 4,
                fallback_nearest: nearest,
                margin_m,
            };
            ResponseSearch::new(&reference, 10.0, gate).at([0.0; 3], Some([0.0, 0.0, 1.0]))
        };
        // The 4th nearest is at hypot(0.15, 0.2) = 0.25 m: a lower bound, far below τ_cd.
        assert!((gate(false, 10.0) - 0.25).abs() < 1e-6);
        // The nearest fallback: hypot(0.05, 0.2).
        assert!((gate(true, 10.0) - 0.0425f32.sqrt()).abs() < 1e-6);
        // The margin bounds the farthest fallback too: nearest + 0.01 m.
        assert!((gate(false, 0.01) - (0.0425f32.sqrt() + 0.01)).abs() < 1e-6);
        assert!((gate(true, 0.01) - 0.0425f32.sqrt()).abs() < 1e-6);
    }

    /// The flagged points that pass the isolated-point test.
    fn with_company(
        pts: &[[f64; 3]],
        flags: &[bool],
        radius: &IsolatedRadius<'_>,
        min_neighbors: usize,
    ) -> Vec<usize> {
        (0..pts.len())
            .filter(|&i| flags[i] && radius.has_company(pts[i], |j| flags[j], min_neighbors))
            .collect()
    }

    /// A xorshift stream in [0, 1).
    fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// The bounds of the nearest point hold every response the gate gives, for random
    /// clouds, normals (degenerate ones among them), margins and fallbacks, and equal the
    /// response without the gate.
    #[test]
    fn the_nearest_point_bounds_the_response() {
        let mut rnd = uniform(0x9e37_79b9_7f4a_7c15);
        let unit = |rnd: &mut dyn FnMut() -> f64| -> [f32; 3] {
            if rnd() < 0.1 {
                return [0.0; 3];
            }
            let v = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
            [
                (v[0] / len) as f32,
                (v[1] / len) as f32,
                (v[2] / len) as f32,
            ]
        };
        let r: Vec<[f64; 3]> = (0..400)
            .map(|_| [3.7e5 + 30.0 * rnd(), 1.4e5 + 30.0 * rnd(), 10.0 * rnd()])
            .collect();
        let rn: Vec<[f32; 3]> = (0..r.len()).map(|_| unit(&mut rnd)).collect();
        let tree = LocalTree::new(&r, [3.7e5, 1.4e5, 0.0]);
        let normals = NormalCache::from_values(&rn);
        let reference = Reference {
            xyz: &r,
            tree: &tree,
            normals: &normals,
        };
        let (mut tight, mut cases) = (0, 0);
        let (mut hint, mut hinted) = (None, 0);
        for (margin_m, fallback_nearest) in [(0.0, true), (1.0, true), (1.0, false), (20.0, false)]
        {
            let gate = Gate {
                angle_deg: 40.0,
                candidates: 8,
                fallback_nearest,
                margin_m,
            };
            let search = ResponseSearch::new(&reference, 5.0, gate);
            for _ in 0..500 {
                // Inside the cloud and up to 15 m beyond it (farther than δ_cd from all).
                let q = [
                    3.7e5 - 15.0 + 60.0 * rnd(),
                    1.4e5 + 30.0 * rnd(),
                    10.0 * rnd(),
                ];
                let qn = unit(&mut rnd);
                let (lo, hi) = search.bounds(q, true);
                // The cheaper search answers as the bound, at its value and either side.
                for gated in [true, false] {
                    let hi = search.bounds(q, gated).1;
                    for tau_m in [
                        f64::from(hi),
                        f64::from(hi).next_down(),
                        f64::from(hi).next_up(),
                        2.0,
                        0.5,
                    ] {
                        assert_eq!(
                            search.upper_at_most(q, gated, tau_m),
                            f64::from(hi) <= tau_m,
                            "hi {hi} tau {tau_m} gated {gated} at {q:?}"
                        );
                        // A hint left by an earlier query changes nothing.
                        assert_eq!(
                            search.upper_at_most_from(q, gated, tau_m, &mut hint),
                            f64::from(hi) <= tau_m,
                            "hinted: hi {hi} tau {tau_m} gated {gated} at {q:?}"
                        );
                        hinted += usize::from(hint.is_some());
                    }
                }
                let c = search.at(q, Some(qn));
                assert!(lo <= c && c <= hi, "{lo} <= {c} <= {hi} at {q:?}");
                assert!(hi <= 5.0);
                let (plo, phi) = search.bounds(q, false);
                assert_eq!((plo, phi), (lo, lo));
                assert_eq!(search.at(q, None), lo);
                tight += usize::from(c == lo || c == hi);
                cases += 1;
            }
        }
        // Both ends are reached: the gate's answer is often the nearest distance, or the cap.
        assert!(tight > cases / 2 && tight < cases, "{tight} of {cases}");
        assert!(hinted > cases, "{hinted} hinted");
    }

    /// Decisions from bounds are the decisions of the filtered responses, and the points they
    /// decide have no response computed.
    #[test]
    fn bounds_decide_as_the_filtered_response() {
        let mut rnd = uniform(0x2545_f491_4f6c_dd1d);
        let pts: Vec<[f64; 3]> = (0..600)
            .map(|_| [40.0 * rnd(), 40.0 * rnd(), 5.0 * rnd()])
            .collect();
        let tree = LocalTree::new(&pts, [0.0; 3]);
        // Raw responses around the threshold (a tenth exactly at it), bounds of random
        // widths, some exact (zero width), some with an end exactly at the threshold.
        let raw: Vec<f32> = (0..pts.len())
            .map(|_| {
                if rnd() < 0.1 {
                    2.0
                } else {
                    (4.0 * rnd()) as f32
                }
            })
            .collect();
        let bounds: Vec<(f32, f32)> = raw
            .iter()
            .map(|&v| {
                let w = if rnd() < 0.3 { 0.0 } else { 1.5 * rnd() };
                let (lo, hi) = (
                    (v - w as f32 * rnd() as f32).max(0.0),
                    v + w as f32 * rnd() as f32,
                );
                match (rnd() * 10.0) as u32 {
                    0 if v <= 2.0 => (lo, 2.0),
                    1 if v >= 2.0 => (2.0, hi),
                    _ => (lo, hi),
                }
            })
            .collect();
        assert!(bounds.iter().filter(|b| b.0 == 2.0 || b.1 == 2.0).count() > 50);
        let raw_of = |i: usize| raw[i];
        let bounds_of = |i: usize| bounds[i];
        for k in [None, Some(7)] {
            let exact = Filtered::new(&pts, &tree, k, &raw_of);
            let bounded = Filtered::new(&pts, &tree, k, &raw_of).with_bounds(&bounds_of);
            let mut decided = 0;
            for i in 0..pts.len() {
                assert_eq!(
                    bounded.above(i, 2.0),
                    f64::from(exact.get(i)) > 2.0,
                    "point {i} k {k:?}"
                );
                match bounded.computed(i) {
                    Some(v) => assert_eq!(v, exact.get(i)),
                    None => decided += 1,
                }
            }
            assert!(
                decided > 100 && decided < pts.len(),
                "{decided} decided, k {k:?}"
            );
            // The free-space test's question, at the threshold, off it and at raw values.
            let fresh = Filtered::new(&pts, &tree, k, &raw_of).with_bounds(&bounds_of);
            let mut by_bounds = 0;
            for (i, &v) in raw.iter().enumerate() {
                let up = i % 2 == 0 && bounded.above(i, 2.0);
                for v_m in [2.0, 3.0, f64::from(v)] {
                    let b = if up { &bounded } else { &fresh };
                    assert_eq!(
                        b.at_least(i, v_m),
                        f64::from(exact.get(i)) >= v_m,
                        "point {i} v {v_m} k {k:?}"
                    );
                }
                by_bounds += usize::from(fresh.computed(i).is_none());
            }
            assert!(by_bounds > 50, "{by_bounds} decided by bounds, k {k:?}");
        }
        // Exact bounds decide everything without a raw response.
        let exact_bounds = |i: usize| (raw[i], raw[i]);
        let never = |_: usize| -> f32 { panic!("a raw response was asked for") };
        let f = Filtered::new(&pts, &tree, Some(7), &never).with_bounds(&exact_bounds);
        let reference = Filtered::new(&pts, &tree, Some(7), &raw_of);
        for i in 0..pts.len() {
            assert_eq!(f.above(i, 2.0), f64::from(reference.get(i)) > 2.0);
        }
    }

    /// Bounds that count the points they were asked for, with a cheaper upper test apart.
    struct Counted<'a> {
        bounds: &'a [(f32, f32)],
        asked: std::sync::atomic::AtomicUsize,
    }

    impl RawBounds for Counted<'_> {
        fn bounds(&self, i: usize) -> (f32, f32) {
            self.asked
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            self.bounds[i]
        }

        fn upper_at_most(&self, i: usize, tau_m: f64, _: &mut Option<usize>) -> bool {
            f64::from(self.bounds[i].1) <= tau_m
        }
    }

    /// Where the responses are low but for a few blobs, the groups settle most points
    /// before any bound of theirs is asked for, and decide as the exact filter.
    #[test]
    fn groups_settle_the_low_points_as_the_filter_would() {
        let mut rnd = uniform(0x853c_49e6_748f_ea9b);
        // A facade-like sheet, 0.2 m apart with jitter, and three blobs of change.
        let pts: Vec<[f64; 3]> = (0..120)
            .flat_map(|x| (0..60).map(move |z| (x, z)))
            .map(|(x, z)| {
                [
                    0.2 * x as f64 + 0.05 * rnd(),
                    0.05 * rnd(),
                    0.2 * z as f64 + 0.05 * rnd(),
                ]
            })
            .collect();
        let tree = LocalTree::new(&pts, [0.0; 3]);
        let blobs = [[5.0, 0.0, 4.0], [17.0, 0.0, 9.0], [21.0, 0.0, 2.0]];
        let raw: Vec<f32> = pts
            .iter()
            .map(|p| {
                let near = blobs.iter().any(|b| {
                    let (dx, dz) = (p[0] - b[0], p[2] - b[2]);
                    dx * dx + dz * dz <= 1.0
                });
                if near {
                    3.0 + rnd() as f32
                } else {
                    (0.4 * rnd()) as f32
                }
            })
            .collect();
        // As the nearest point's bounds are: the raw response up to a metre more.
        let bounds: Vec<(f32, f32)> = raw.iter().map(|&v| (v, v + 1.0)).collect();
        let counted = Counted {
            bounds: &bounds,
            asked: 0.into(),
        };
        let raw_of = |i: usize| raw[i];
        let exact = Filtered::new(&pts, &tree, Some(7), &raw_of);
        let bounded = Filtered::new(&pts, &tree, Some(7), &raw_of).with_bounds(&counted);
        let mut above = 0;
        for i in 0..pts.len() {
            let up = bounded.above(i, 2.0);
            assert_eq!(up, f64::from(exact.get(i)) > 2.0, "point {i}");
            above += usize::from(up);
        }
        let asked = counted.asked.into_inner();
        assert!(above > 50, "{above} above");
        assert!(
            asked > above && asked < pts.len() / 3,
            "bounds of {asked} of {} points asked for",
            pts.len()
        );
    }

    #[test]
    fn mean_filter_and_isolated_removal() {
        let pts: Vec<[f64; 3]> = (0..20).map(|i| [i as f64, 0.0, 0.0]).collect();
        let tree = LocalTree::new(&pts, [0.0; 3]);
        let mut v = [0.0f32; 20];
        v[10] = 8.0;
        let raw_of = |i: usize| v[i];
        let f = Filtered::new(&pts, &tree, Some(7), &raw_of);
        // The spike is averaged over itself and 7 neighbours; only what was asked for is
        // computed.
        assert!((f.get(10) - 1.0).abs() < 1e-6);
        assert_eq!(f.computed(10), Some(f.get(10)));
        assert_eq!(f.computed(0), None);
        assert_eq!(f.get(0), 0.0);
        let unfiltered = Filtered::new(&pts, &tree, None, &raw_of);
        assert_eq!(unfiltered.get(10), 8.0);
        let mut flags = vec![false; 20];
        for i in [2, 3, 4, 5, 15] {
            flags[i] = true;
        }
        let fixed = IsolatedRadius {
            min_m: 2.0,
            spacing_factor: 0.0,
            stable_tree: &tree,
        };
        assert_eq!(
            with_company(&pts, &flags, &fixed, 2),
            vec![2, 3, 4, 5],
            "15 is alone"
        );
        let seeds = vec![[3.0, 0.0, 0.0]];
        let rep = repopulate(&pts, &seeds, 1.5, [0.0; 3]);
        assert_eq!(rep.iter().filter(|s| s.is_some()).count(), 3);
    }

    /// The fill grows hop by hop through eligible points only, and `useful` prunes what
    /// cannot reach the caller's points without changing what can.
    #[test]
    fn gated_fill_is_exact_where_it_is_useful() {
        // A row of points 1 m apart; 7 is not eligible (the end of the change).
        let pts: Vec<[f64; 3]> = (0..30).map(|i| [i as f64, 0.0, 0.0]).collect();
        let tree = LocalTree::new(&pts, [0.0; 3]);
        let asked = std::sync::Mutex::new(Vec::new());
        let eligible = |idx: &[usize]| {
            asked.lock().unwrap().extend_from_slice(idx);
            idx.iter().map(|&j| j != 7).collect()
        };
        let on = |useful: &(dyn Fn(usize, u32) -> bool + Sync)| {
            let on = grow_gated(&pts, &tree, &[5], &eligible, useful, 1.0, 4);
            (0..30).filter(|&j| on[j]).collect::<Vec<_>>()
        };
        assert_eq!(on(&|_, _| true), vec![1, 2, 3, 4, 5, 6]);
        let mut all_asked = std::mem::take(&mut *asked.lock().unwrap());
        all_asked.sort_unstable();
        assert_eq!(
            all_asked,
            vec![1, 2, 3, 4, 6, 7],
            "8 lies beyond the rejected 7"
        );
        // Owned points 0..=1: a point reached at hop h matters within 4 - h hops of them.
        let useful = |j: usize, h: u32| j as f64 <= 1.0 + f64::from(4 - h);
        let pruned = on(&useful);
        assert_eq!(
            &pruned[..2],
            &[1, 2],
            "the owned points are labelled as before"
        );
        assert!(!pruned.contains(&6), "6 cannot reach them in the hops left");
        assert!(
            asked.lock().unwrap().iter().all(|&j| j <= 4),
            "nothing beyond reach asked"
        );
    }

    /// A sparsely seen object (points 3 m apart, all changed) is not noise once the radius
    /// follows the spacing; a lone changed point among sparse unchanged ones still is.
    #[test]
    fn isolated_radius_follows_sparse_spacing() {
        // A row of 30 points 3 m apart; 10..16 changed, and 25 alone.
        let pts: Vec<[f64; 3]> = (0..30).map(|i| [3.0 * i as f64, 0.0, 0.0]).collect();
        let flags: Vec<bool> = (0..30).map(|i| (10..16).contains(&i) || i == 25).collect();
        let tree = LocalTree::new(&pts, [0.0; 3]);
        let kept_ids = |factor: f64| {
            let radius = IsolatedRadius {
                min_m: 2.0,
                spacing_factor: factor,
                stable_tree: &tree,
            };
            with_company(&pts, &flags, &radius, 2)
        };
        assert!(
            kept_ids(0.0).is_empty(),
            "a fixed 2 m sees no neighbours 3 m away"
        );
        // Radius 1 x 3 m (the 2nd nearest other point): 11..14 have two changed points
        // within it; the run's ends have one (and one unchanged), 25 none.
        assert_eq!(kept_ids(1.0), vec![11, 12, 13, 14]);
        // Twice the spacing reaches the ends' second changed neighbour, not 25's.
        assert_eq!(kept_ids(2.0), vec![10, 11, 12, 13, 14, 15]);
    }

    /// A small changed object with one stable point among four shorter-tracked ones has
    /// company among all the points but none among the stable ones; a lone changed point has
    /// none either way.
    #[test]
    fn company_among_all_points_keeps_small_objects() {
        // 0..5: the object (within 1 m, all changed, only 0 stable); 5: a lone changed point
        // 40 m away (stable); 6..26: unchanged points in a row 10 m off (every other stable).
        let mut pts: Vec<[f64; 3]> = (0..5).map(|i| [0.2 * i as f64, 0.5, 0.0]).collect();
        pts.push([40.0, 0.0, 0.0]);
        pts.extend((0..20).map(|i| [2.0 * i as f64, 10.0, 0.0]));
        let changed = |j: usize| j <= 5;
        let stable: Vec<usize> = (0..pts.len())
            .filter(|&j| j == 0 || j == 5 || (j >= 6 && j % 2 == 0))
            .collect();
        let full = LocalTree::new(&pts, [0.0; 3]);
        let stable_pts: Vec<[f64; 3]> = stable.iter().map(|&j| pts[j]).collect();
        let stable_tree = LocalTree::new(&stable_pts, [0.0; 3]);
        let radius = IsolatedRadius {
            min_m: 2.0,
            spacing_factor: 0.0,
            stable_tree: &stable_tree,
        };
        for (me, object) in [(0usize, true), (5, false)] {
            assert!(!radius.has_company(pts[me], |k| changed(stable[k]), 3));
            let among =
                |min| radius.has_company_among(pts[me], &full, |k| k != me && changed(k), min);
            assert_eq!(among(3), object, "point {me}");
            // The object has four others: a fifth is not there.
            assert_eq!(among(4), object);
            assert!(!among(5));
            assert!(among(0), "no company needed");
        }
    }
}
