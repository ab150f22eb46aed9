//! The registration loss (paper section IV-A, Table I): clamped bidirectional squared Chamfer
//! distance between the before points and the warped after points, plus the warp regulariser.
//!
//! Where it sits: [`super::register_tile`] builds one [`ChamferProblem`] per tile from the
//! budgeted points of both epochs; the rigid search and every optimiser
//! ([`super::fast`], [`super::direct`], [`super::pointnet`]) evaluate it.
//!
//! `L = mean_j min(‖T(a_j) - NN_B(T(a_j))‖², δ) + mean_i min(‖b_i - NN_T(b_i)‖², δ)
//!      + λ (1/K) Σ_k ‖w_k‖ / σ_k²`
//!
//! Nearest neighbours come from [`crate::knn::LocalTree`]s: the before tree is built once per
//! [`ChamferProblem`], the warped-after tree at every evaluation (the warp moves the points), or,
//! for an optimiser's sequence of iterates, refitted from the last one's by a `Matcher`,
//! which also starts each search from the last iterate's match (the same pairs, to the bit).
//! A pair farther apart than the clamp contributes the clamp whichever point it is, so every
//! search stops at the clamp's distance (or nearer, where a bound is known).
//! Gradients are exact for fixed matches: a pair whose squared distance is clamped contributes
//! nothing, every other pair contributes `2 (y - b)` to its warped after point, which is
//! back-propagated through the warp. Everything is in tile-local metres.

use super::warp::{RbfWarp, WarpGrad};
use crate::knn::LocalTree;
use rayon::prelude::*;

/// One tile's two point sets, with the before tree built once.
pub struct ChamferProblem {
    /// Before points, tile-local metres.
    pub before: Vec<[f64; 3]>,
    /// After points (unwarped), tile-local metres.
    pub after: Vec<[f64; 3]>,
    before_tree: LocalTree,
    /// Clamp δ_reg of each squared distance, m².
    pub delta_m2: f64,
    /// Regulariser weight λ_reg.
    pub lambda: f64,
}

/// The loss split into its parts.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossParts {
    /// Mean clamped squared distance after → before, m².
    pub after_to_before: f64,
    /// Mean clamped squared distance before → after, m².
    pub before_to_after: f64,
    /// λ (1/K) Σ ‖w_k‖ / σ_k².
    pub regulariser: f64,
}

impl LossParts {
    /// The total loss.
    pub fn total(&self) -> f64 {
        self.after_to_before + self.before_to_after + self.regulariser
    }
}

/// The nearest point of `tree` to every query, `(index, squared distance)`, among those at
/// most `bound_sq(j)` from query `j` (the lowest index of equally near ones); `(0, ∞)` where
/// none is that near. The tree is in the queries' frame (tile-local metres, origin zero), so
/// the distances are those of the coordinates as they are.
pub(crate) fn nearest_all_within(
    tree: &LocalTree,
    queries: &[[f64; 3]],
    bound_sq: impl Fn(usize) -> f64 + Sync,
) -> Vec<(usize, f64)> {
    queries
        .par_iter()
        .enumerate()
        .map(|(j, &q)| {
            tree.with_nearest_within(q, 1, bound_sq(j), |nb| nb.first().copied())
                .unwrap_or((0, f64::INFINITY))
        })
        .collect()
}

/// A tree over tile-local points.
pub(crate) fn local_tree(points: &[[f64; 3]]) -> LocalTree {
    LocalTree::new(points, [0.0; 3])
}

impl ChamferProblem {
    /// Builds the before tree. Both sets must be non-empty (checked by the caller).
    pub fn new(before: Vec<[f64; 3]>, after: Vec<[f64; 3]>, delta_m2: f64, lambda: f64) -> Self {
        let before_tree = local_tree(&before);
        ChamferProblem {
            before,
            after,
            before_tree,
            delta_m2,
            lambda,
        }
    }

    /// The same problem with the after points replaced by `after` (the before points and
    /// their tree kept).
    pub fn with_after(self, after: Vec<[f64; 3]>) -> Self {
        ChamferProblem { after, ..self }
    }

    /// The before tree (tile-local).
    pub fn before_tree(&self) -> &LocalTree {
        &self.before_tree
    }

    /// The after points moved by `warp`.
    pub fn warped_after(&self, warp: &RbfWarp) -> Vec<[f64; 3]> {
        self.after.par_iter().map(|&a| warp.apply(a)).collect()
    }

    /// Regulariser value, adding its gradient into `grad` when given.
    pub fn regulariser(&self, warp: &RbfWarp, grad: Option<&mut WarpGrad>) -> f64 {
        let k = warp.len().max(1) as f64;
        let c = self.lambda / k;
        let mut r = 0.0;
        let mut g = grad;
        for i in 0..warp.len() {
            let w = warp.weights[i];
            let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            let s2 = warp.sigmas[i] * warp.sigmas[i];
            r += c * n / s2;
            if let Some(g) = g.as_deref_mut() {
                if n > 0.0 {
                    for d in 0..3 {
                        g.weights[i][d] += c * w[d] / (n * s2);
                    }
                }
                g.sigmas[i] += -2.0 * c * n / (s2 * warp.sigmas[i]);
            }
        }
        r
    }

    /// The loss of `warp`, adding its exact gradient into `grad` when given.
    pub fn evaluate(&self, warp: &RbfWarp, grad: Option<&mut WarpGrad>) -> LossParts {
        self.evaluate_matched(warp, grad, &mut Matcher::default())
    }

    /// [`evaluate`](Self::evaluate) with the searches started from `matcher`'s last match
    /// and its tree refitted ([`Matcher::rematch`]): the same loss and gradient, to the bit,
    /// in fewer visits, for an optimiser whose iterates move the points a little at a time.
    /// `matcher` then holds this iterate's match.
    pub(crate) fn evaluate_matched(
        &self,
        warp: &RbfWarp,
        grad: Option<&mut WarpGrad>,
        matcher: &mut Matcher,
    ) -> LossParts {
        self.evaluate_warped(warp, &self.warped_after(warp), grad, matcher)
    }

    /// [`evaluate_matched`](Self::evaluate_matched) of `warp` whose after points the caller
    /// has already moved (`warped`, to the bit what [`warped_after`](Self::warped_after) gives).
    pub(crate) fn evaluate_warped(
        &self,
        warp: &RbfWarp,
        warped: &[[f64; 3]],
        grad: Option<&mut WarpGrad>,
        matcher: &mut Matcher,
    ) -> LossParts {
        matcher.rematch(self, warped);
        let (a2b, b2a) = (&matcher.a2b, &matcher.b2a);
        let na = warped.len().max(1) as f64;
        let nb = self.before.len().max(1) as f64;
        let delta = self.delta_m2;
        // ∂L/∂y_j for every warped after point.
        let mut dy = vec![[0.0f64; 3]; warped.len()];
        let mut after_to_before = 0.0;
        for (j, &(i, d2)) in a2b.iter().enumerate() {
            if d2 < delta {
                after_to_before += d2;
                let b = self.before[i];
                for d in 0..3 {
                    dy[j][d] += 2.0 * (warped[j][d] - b[d]) / na;
                }
            } else {
                after_to_before += delta;
            }
        }
        let mut before_to_after = 0.0;
        for (i, &(j, d2)) in b2a.iter().enumerate() {
            if d2 < delta {
                before_to_after += d2;
                let b = self.before[i];
                for d in 0..3 {
                    dy[j][d] += 2.0 * (warped[j][d] - b[d]) / nb;
                }
            } else {
                before_to_after += delta;
            }
        }
        let mut parts = LossParts {
            after_to_before: after_to_before / na,
            before_to_after: before_to_after / nb,
            regulariser: 0.0,
        };
        match grad {
            Some(grad) => {
                let k = warp.len();
                // Fixed chunks summed in order: the same gradient whatever the thread count.
                let chunk = 1024;
                let chunk_grads: Vec<WarpGrad> = self
                    .after
                    .par_chunks(chunk)
                    .zip(dy.par_chunks(chunk))
                    .map(|(a, g)| {
                        let mut acc = WarpGrad::zeros(k);
                        for (x, gy) in a.iter().zip(g) {
                            if gy != &[0.0; 3] {
                                warp.accumulate_grad(*x, *gy, &mut acc);
                            }
                        }
                        acc
                    })
                    .collect();
                for g in &chunk_grads {
                    grad.add(g);
                }
                parts.regulariser = self.regulariser(warp, Some(grad));
            }
            None => parts.regulariser = self.regulariser(warp, None),
        }
        parts
    }
}

/// The bound a search for the nearest point of `tree` (over `points`) to `q` may start from:
/// the clamp `delta_m2`, or the distance to `last` (the point matched at the last iterate,
/// now wherever `points` has it) where that is nearer. The point is in the tree, so the
/// search meets the bound and finds what an unbounded one finds wherever it is nearer than
/// the clamp (ties go to the lower index either way).
fn warm_bound(
    tree: &LocalTree,
    q: [f64; 3],
    last: Option<&(usize, f64)>,
    points: &[[f64; 3]],
    delta_m2: f64,
) -> f64 {
    match last {
        Some(&(i, d2)) if d2.is_finite() => tree.dist_sq_between(q, points[i]).min(delta_m2),
        _ => delta_m2,
    }
}

/// The nearest-neighbour pairs of the last iterate, both ways, and the tree over its warped
/// after points: each iterate's searches start from them ([`warm_bound`]) and its tree is
/// theirs refitted. A new one (`default`) has none: its first match is a cold one. One
/// matcher serves one [`ChamferProblem`] (its pairs and tree index that problem's points).
#[derive(Default)]
pub(crate) struct Matcher {
    /// Per after point: the nearest before point and the squared distance (`(0, ∞)` beyond
    /// the clamp).
    pub(crate) a2b: Vec<(usize, f64)>,
    /// Per before point: the nearest warped after point and the squared distance.
    pub(crate) b2a: Vec<(usize, f64)>,
    wtree: Option<LocalTree>,
}

impl Matcher {
    /// Matches the after points of `prob` at `warped` (moved by the current iterate) both
    /// ways, within the clamp.
    pub(crate) fn rematch(&mut self, prob: &ChamferProblem, warped: &[[f64; 3]]) {
        // The last iterate's tree over the after points, moved with them (a refit, not a
        // build: the warp moves neighbours together).
        let wtree = match self.wtree.take() {
            Some(mut t) => {
                t.move_to(warped);
                t
            }
            None => local_tree(warped),
        };
        // Each search starts from the clamp, or from the distance to the point matched at the
        // last iterate where that is nearer (the warp moved the points a little): the same
        // nearest point, found with fewer visits.
        let delta = prob.delta_m2;
        let a2b = nearest_all_within(prob.before_tree(), warped, |j| {
            warm_bound(
                prob.before_tree(),
                warped[j],
                self.a2b.get(j),
                &prob.before,
                delta,
            )
        });
        let b2a = nearest_all_within(&wtree, &prob.before, |i| {
            warm_bound(&wtree, prob.before[i], self.b2a.get(i), warped, delta)
        });
        (self.a2b, self.b2a, self.wtree) = (a2b, b2a, Some(wtree));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic point set: a bumpy surface plus a few walls.
    pub(crate) fn surface(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        (0..n)
            .map(|_| {
                let x = next() * 40.0 - 20.0;
                let y = next() * 40.0 - 20.0;
                let z = (x * 0.3).sin() * 2.0 + (y * 0.2).cos() * 1.5 + next() * 3.0;
                [x, y, z]
            })
            .collect()
    }

    /// One matcher over a run of iterates (small steps, a jump past the clamp and back, a
    /// repeat) gives, at every one, the loss parts and the gradient of a cold evaluation to
    /// the bit, with or without the gradient asked for.
    #[test]
    fn a_matcher_gives_the_cold_loss_and_gradient_at_every_iterate() {
        let before = surface(500, 3);
        let after: Vec<[f64; 3]> = surface(450, 4)
            .iter()
            .map(|p| [p[0] + 0.6, p[1] - 0.4, p[2] + 0.3])
            .collect();
        let prob = ChamferProblem::new(before, after, 2.0, 0.5);
        let warp_at = |t: f64| RbfWarp {
            centers: vec![[-5.0 + t, -5.0], [6.0, 4.0 - t], [0.0, 8.0]],
            sigmas: vec![12.0, 9.0 + t, 15.0],
            weights: vec![
                [-0.6 * t, 0.4 * t, -0.3 * t],
                [0.1 * t, -0.2, 0.3 * t],
                [0.25, 0.05 * t, -0.1],
            ],
        };
        let mut matcher = Matcher::default();
        let mut changed = 0;
        let mut last = None;
        for (step, t) in [0.0, 0.1, 0.25, 0.5, 4.0, 0.6, 0.6, 1.0]
            .into_iter()
            .enumerate()
        {
            let warp = warp_at(t);
            let (mut cold_g, mut warm_g) = (WarpGrad::zeros(3), WarpGrad::zeros(3));
            let cold = prob.evaluate(&warp, Some(&mut cold_g));
            let warm = if step % 3 == 2 {
                prob.evaluate_matched(&warp, None, &mut matcher)
            } else {
                prob.evaluate_matched(&warp, Some(&mut warm_g), &mut matcher)
            };
            let bits = |p: LossParts| {
                [p.after_to_before, p.before_to_after, p.regulariser].map(f64::to_bits)
            };
            assert_eq!(bits(warm), bits(cold), "loss at t = {t}");
            if step % 3 != 2 {
                assert_eq!(warm_g, cold_g, "gradient at t = {t}");
            }
            changed += usize::from(last.is_some_and(|l: LossParts| l != cold));
            last = Some(cold);
        }
        assert!(
            changed >= 5,
            "the iterates moved the loss only {changed} times"
        );
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let before = surface(400, 1);
        let after: Vec<[f64; 3]> = surface(300, 2)
            .iter()
            .map(|p| [p[0] + 0.4, p[1] - 0.3, p[2] + 0.2])
            .collect();
        let prob = ChamferProblem::new(before, after, 2.0, 0.5);
        let warp = RbfWarp {
            centers: vec![[-5.0, -5.0], [6.0, 4.0], [0.0, 8.0]],
            sigmas: vec![12.0, 9.0, 15.0],
            weights: vec![[-0.3, 0.2, 0.1], [0.1, -0.2, 0.3], [0.25, 0.05, -0.1]],
        };
        let mut grad = WarpGrad::zeros(3);
        let l0 = prob.evaluate(&warp, Some(&mut grad)).total();
        assert!(l0 > 0.0);
        // Small steps keep the matches fixed, where the loss is smooth.
        let h = 1e-7;
        let f = |w: &RbfWarp| prob.evaluate(w, None).total();
        let check = |fd: f64, an: f64, what: &str| {
            assert!(
                (fd - an).abs() < 1e-5 * (1.0 + an.abs()),
                "{what}: fd {fd} analytic {an}"
            );
        };
        for k in 0..3 {
            for d in 0..3 {
                let (mut a, mut b) = (warp.clone(), warp.clone());
                a.weights[k][d] += h;
                b.weights[k][d] -= h;
                check((f(&a) - f(&b)) / (2.0 * h), grad.weights[k][d], "w");
            }
            for d in 0..2 {
                let (mut a, mut b) = (warp.clone(), warp.clone());
                a.centers[k][d] += h;
                b.centers[k][d] -= h;
                check((f(&a) - f(&b)) / (2.0 * h), grad.centers[k][d], "c");
            }
            let (mut a, mut b) = (warp.clone(), warp.clone());
            a.sigmas[k] += h;
            b.sigmas[k] -= h;
            check((f(&a) - f(&b)) / (2.0 * h), grad.sigmas[k], "sigma");
        }
    }

    #[test]
    fn clamped_pairs_give_the_clamp_and_no_gradient() {
        let before = vec![[0.0, 0.0, 0.0]];
        let after = vec![[10.0, 0.0, 0.0]];
        let prob = ChamferProblem::new(before, after, 4.0, 0.0);
        let warp = RbfWarp {
            centers: vec![[10.0, 0.0]],
            sigmas: vec![5.0],
            weights: vec![[0.5, 0.0, 0.0]],
        };
        let mut g = WarpGrad::zeros(1);
        let p = prob.evaluate(&warp, Some(&mut g));
        assert_eq!(p.after_to_before, 4.0);
        assert_eq!(p.before_to_after, 4.0);
        assert_eq!(g.weights[0], [0.0; 3]);
    }

    #[test]
    fn identical_clouds_have_zero_chamfer() {
        let pts = surface(200, 3);
        let prob = ChamferProblem::new(pts.clone(), pts, 10.0, 0.01);
        let warp = RbfWarp::zero(vec![[0.0, 0.0]], vec![10.0]);
        let p = prob.evaluate(&warp, None);
        assert_eq!(p.total(), 0.0);
    }

    /// A search from the last iterate's match finds what an unbounded one finds, for every
    /// point whose nearest point is nearer than the clamp; from no match, the clamp.
    #[test]
    fn warm_bounds_give_the_unbounded_matches() {
        let grid = |dx: f64, dz: f64| -> Vec<[f64; 3]> {
            (0..900)
                .map(|i| {
                    let t = i as f64;
                    [
                        (i % 30) as f64 * 0.5 + dx,
                        (i / 30) as f64 * 0.5,
                        (t * 0.37) % 1.5 + dz,
                    ]
                })
                .collect()
        };
        let before = grid(0.0, 0.0);
        let tree = local_tree(&before);
        let delta = 4.0;
        // Matches of one iterate, then the points moved by a second one (and far ones).
        let first = grid(0.13, 0.05);
        let last = nearest_all_within(&tree, &first, |_| delta);
        let mut moved = grid(0.31, -0.12);
        moved[7] = [500.0, 500.0, 500.0];
        let warm = nearest_all_within(&tree, &moved, |j| {
            warm_bound(&tree, moved[j], last.get(j), &before, delta)
        });
        let cold = nearest_all_within(&tree, &moved, |_| f64::INFINITY);
        for j in 0..moved.len() {
            if cold[j].1 <= delta {
                assert_eq!(warm[j], cold[j], "point {j}");
            } else {
                assert_eq!(warm[j], (0, f64::INFINITY), "point {j}");
            }
        }
        assert_eq!(warm[7], (0, f64::INFINITY));
        assert_eq!(warm_bound(&tree, moved[0], None, &before, delta), delta);
        assert_eq!(
            warm_bound(&tree, moved[0], Some(&(0, f64::INFINITY)), &before, delta),
            delta
        );
    }
}
