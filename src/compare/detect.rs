//! The per-point stages of the paper's change detection (section IV-B), each a small function
//! over positions in one local frame: the response with the normal gate, the kNN mean
//! filter, the threshold with isolated-point removal, and repopulation.

use rayon::prelude::*;

use super::knn::LocalTree;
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

/// Candidates [`response`] looks at before it asks for all of them.
const FEW_CANDIDATES: usize = 4;

/// C(x) = min(δ_cd, distance to the nearest point of `reference` whose normal is within the
/// angle of x's normal), metres. The search looks at the `candidates` nearest reference
/// points and takes the first compatible one; none compatible gives the distance of the
/// nearest candidate when `fallback_nearest` (the mismatch is taken for normal noise), else
/// of the farthest (the nearest compatible point is at least that far). δ_cd would make a
/// full-strength change of every point with scattered normals around it, foliage or a noisy
/// facade edge, however close the other epoch's points are. `normals = None` switches the
/// gate off (plain nearest neighbour).
pub fn response(
    queries: &[[f64; 3]],
    query_normals: Option<&[[f32; 3]]>,
    reference: &Reference<'_>,
    delta_cd_m: f64,
    normal_angle_deg: f64,
    candidates: usize,
    fallback_nearest: bool,
) -> Vec<f32> {
    let cos_max = normal_angle_deg.to_radians().cos() as f32;
    let delta_sq = delta_cd_m * delta_cd_m;
    let tree = reference.tree;
    // Every search stops at δ_cd: a point farther than that is a match (the response is δ_cd
    // whatever its normal), so a list cut short by the bound ends in a match.
    let all = candidates.max(1).min(tree.len());
    queries
        .par_iter()
        .enumerate()
        .map(|(i, &q)| {
            // Most points match their nearest neighbour: one cheap query settles them (its
            // distance is the least there is, whichever of equally near points it names).
            let Some((j, d_sq)) =
                tree.with_nearest_within(q, 1, delta_sq, |nb| nb.first().copied())
            else {
                return delta_cd_m as f32;
            };
            let qn = match query_normals {
                Some(qn) if !compatible(qn[i], reference.normal(j), cos_max) => qn[i],
                _ => return d_sq.sqrt().min(delta_cd_m) as f32,
            };
            // Then a few candidates, then all of them: the first match of a short list is
            // the first match of the long one (every point nearer than the short list's last
            // is in it; ties give the same distance).
            let first_match = |nb: &[(usize, f64)], k: usize| {
                nb.iter()
                    .find(|&&(j, _)| compatible(qn, reference.normal(j), cos_max))
                    .map(|&(_, d_sq)| d_sq.sqrt())
                    .or((nb.len() < k).then_some(delta_cd_m))
            };
            let few = FEW_CANDIDATES.min(all);
            if few > 1 && few < all {
                if let Some(d) =
                    tree.with_nearest_within(q, few, delta_sq, |nb| first_match(nb, few))
                {
                    return d.min(delta_cd_m) as f32;
                }
            }
            let d = tree.with_nearest_within(q, all, delta_sq, |nb| {
                first_match(nb, all).unwrap_or_else(|| {
                    // None compatible: the bound the search proves (see the doc).
                    let fallback = if fallback_nearest {
                        nb.first()
                    } else {
                        nb.last()
                    };
                    fallback.map_or(delta_cd_m, |&(_, d_sq)| d_sq.sqrt())
                })
            });
            d.min(delta_cd_m) as f32
        })
        .collect()
}

/// kNN mean filter: each value replaced by the mean over its point and its `k` nearest
/// neighbours (`tree` over `xyz`, the same points the values belong to).
pub fn mean_filter(xyz: &[[f64; 3]], tree: &LocalTree, values: &[f32], k: usize) -> Vec<f32> {
    xyz.par_iter()
        .map(|&p| {
            tree.with_nearest(p, k + 1, |nb| {
                if nb.is_empty() {
                    return 0.0;
                }
                let sum: f64 = nb.iter().map(|&(j, _)| values[j] as f64).sum();
                (sum / nb.len() as f64) as f32
            })
        })
        .collect()
}

/// The radius of [`remove_isolated`]'s test for each point.
pub struct IsolatedRadius<'a> {
    /// The radius where points are dense, metres (the paper's fixed radius).
    pub min_m: f64,
    /// Where the stable points are sparser, the radius grows to this many times the distance
    /// of a point's `min_neighbors`-th nearest stable point (0: the fixed `min_m`).
    pub spacing_factor: f64,
    /// Tree over all the points the flags belong to (needed when `spacing_factor > 0`).
    pub stable_tree: Option<&'a LocalTree>,
}

/// Isolated-point removal: of the flagged points, keeps those with at least `min_neighbors`
/// other flagged points within their radius (see [`IsolatedRadius`]). Returns the new flags.
pub fn remove_isolated(
    xyz: &[[f64; 3]],
    flags: &[bool],
    radius: &IsolatedRadius<'_>,
    min_neighbors: usize,
    origin: [f64; 3],
) -> Vec<bool> {
    let idx: Vec<usize> = (0..xyz.len()).filter(|&i| flags[i]).collect();
    let pts: Vec<[f64; 3]> = idx.iter().map(|&i| xyz[i]).collect();
    let tree = LocalTree::new(&pts, origin);
    let keep: Vec<bool> = pts
        .par_iter()
        .map(|&p| {
            let r_m = match radius.stable_tree {
                Some(all) if radius.spacing_factor > 0.0 => all
                    .nearest(p, min_neighbors + 1)
                    .last()
                    .map_or(radius.min_m, |&(_, d_sq)| {
                        (radius.spacing_factor * d_sq.sqrt()).max(radius.min_m)
                    }),
                _ => radius.min_m,
            };
            tree.count_within(p, r_m).saturating_sub(1) >= min_neighbors
        })
        .collect();
    let mut out = vec![false; xyz.len()];
    for (&i, &k) in idx.iter().zip(&keep) {
        out[i] = k;
    }
    out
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
/// visibility check, is the costly part, and changes touch a small part of a cloud). Returns
/// the labelled flags, seeds included.
pub fn grow_gated(
    full: &[[f64; 3]],
    tree: &LocalTree,
    seeds: &[usize],
    eligible: &(dyn Fn(&[usize]) -> Vec<bool> + Sync),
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
        let found: Vec<Vec<usize>> = frontier
            .par_iter()
            .map(|&i| tree.within_unsorted(full[i], radius_m))
            .collect();
        // Sorted and deduplicated here, so the order of each search does not matter.
        let mut cand: Vec<usize> = found
            .into_iter()
            .flatten()
            .filter(|&j| state[j] == UNKNOWN)
            .collect();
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
        let c = response(&q, Some(&qn), &reference, 10.0, 40.0, 16, false);
        assert!((c[0] - 0.5).abs() < 1e-6, "{c:?}");
        assert!((c[1] - 9.25f32.sqrt()).abs() < 1e-4, "{c:?}");
        // No gate: the nearest point.
        let c = response(&q, None, &reference, 10.0, 40.0, 16, false);
        assert!((c[1] - 0.5).abs() < 1e-6);
        // Clamp at δ_cd.
        let far = response(
            &[[100.0, 0.0, 0.0]],
            None,
            &reference,
            10.0,
            40.0,
            16,
            false,
        );
        assert_eq!(far[0], 10.0);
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
        let gate = |nearest: bool| {
            response(
                &[[0.0; 3]],
                Some(&[[0.0, 0.0, 1.0]]),
                &reference,
                10.0,
                40.0,
                4,
                nearest,
            )[0]
        };
        // The 4th nearest is at hypot(0.15, 0.2) = 0.25 m: a lower bound, far below τ_cd.
        assert!((gate(false) - 0.25).abs() < 1e-6);
        // The nearest fallback: hypot(0.05, 0.2).
        assert!((gate(true) - 0.0425f32.sqrt()).abs() < 1e-6);
    }

    #[test]
    fn mean_filter_and_isolated_removal() {
        let pts: Vec<[f64; 3]> = (0..20).map(|i| [i as f64, 0.0, 0.0]).collect();
        let tree = LocalTree::new(&pts, [0.0; 3]);
        let mut v = vec![0.0f32; 20];
        v[10] = 8.0;
        let f = mean_filter(&pts, &tree, &v, 7);
        // The spike is averaged over itself and 7 neighbours.
        assert!((f[10] - 1.0).abs() < 1e-6, "{f:?}");
        assert_eq!(f[0], 0.0);
        let mut flags = vec![false; 20];
        for i in [2, 3, 4, 5, 15] {
            flags[i] = true;
        }
        let fixed = IsolatedRadius {
            min_m: 2.0,
            spacing_factor: 0.0,
            stable_tree: None,
        };
        let kept = remove_isolated(&pts, &flags, &fixed, 2, [0.0; 3]);
        assert_eq!(
            (0..20).filter(|&i| kept[i]).collect::<Vec<_>>(),
            vec![2, 3, 4, 5],
            "15 is alone"
        );
        let seeds = vec![[3.0, 0.0, 0.0]];
        let rep = repopulate(&pts, &seeds, 1.5, [0.0; 3]);
        assert_eq!(rep.iter().filter(|s| s.is_some()).count(), 3);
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
                stable_tree: Some(&tree),
            };
            let kept = remove_isolated(&pts, &flags, &radius, 2, [0.0; 3]);
            (0..30).filter(|&i| kept[i]).collect::<Vec<_>>()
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
}
