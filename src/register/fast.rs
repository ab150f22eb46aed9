//! The `fast` solver: a rigid translation pre-alignment, then iteratively re-matched linear
//! least squares on the RBF weights, coarse to fine.
//!
//! Where it sits: [`super::register_tile`] calls [`rigid_translation`] to pre-align every tile
//! (for every optimiser but `none`), and [`optimise_fast`] for `optimizer = "fast"`.
//!
//! With the centres and widths fixed, `T(x) = x + Φ(x) W` is linear in W, so for fixed nearest
//! neighbour pairs the clamped Chamfer loss (pairs within the clamp) plus an IRLS linearisation
//! of the regulariser `λ/K Σ ‖w_k‖/σ_k²` is a K x K linear system shared by the three
//! coordinates (Gauss-Newton is exact here). Each outer iteration re-finds the nearest
//! neighbours of the warped points (robust re-matching: pairs beyond the clamp δ_reg drop out)
//! and solves again, until the points settle ([`CONVERGED_RMS_M`]) or
//! [`ITERATIONS_PER_LEVEL`] have run. Coarse to fine: the first level uses widths twice the
//! grid spacing, the last the grid spacing itself; each level starts from a least-squares
//! refit of the previous level's displacement.
//!
//! The translation pre-alignment handles offsets beyond the clamp: a grid search of xy
//! translations within `max_rigid_offset_m` scoring a tight clamped distance, then
//! translation-only ICP in 3-D with a shrinking inlier radius.

use super::direct::HistoryPoint;
use super::loss::{nearest_all_within, ChamferProblem, Matcher};
use super::warp::RbfWarp;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use std::time::Instant;

/// Most outer (re-matching) iterations per coarse-to-fine level.
pub const ITERATIONS_PER_LEVEL: usize = 8;

/// A level stops early once an iteration moved the warped after points by less than this,
/// RMS over the points, metres, and the inlier radius has shrunk to its floor
/// ([`INLIER_MIN_M2`]; at the defaults the coarse level reaches it on its 8th iteration, so
/// it runs at least 7). On the bench district (`tools/detect_bench.sh`, 26 tiles) the fine
/// level's iterations move the points by 35, 14, 8, 5, 4, 4 and 3 mm RMS (medians over the
/// tiles), against the comparison's 2 m threshold: the tiles run 1 to 4 of its 8 (3 in the
/// middle) and 7 or 8 of the coarse level's, the register stage takes 0.74-0.79 of the time,
/// and the registration's error is 0.090 m RMS against 0.092 m for all of them (eval). Over
/// the 24 cities of `tools/cities.sh` (seeds 1-12) the mean mIoU is 0.8729 against 0.8728.
pub const CONVERGED_RMS_M: f64 = 0.01;
/// Width of each level's bases in grid spacings, coarse to fine.
pub const LEVEL_SIGMA_SPACINGS: [f64; 2] = [2.0, 1.0];

/// Ridge on the weights relative to the mean diagonal of the normal matrix: damps bases
/// with little data (tile corners, empty lots) towards no motion.
pub const RIDGE_REL: f64 = 0.1;

/// Per-iteration factor of the inlier radius (squared), from δ_reg down to [`INLIER_MIN_M2`].
pub const INLIER_SHRINK: f64 = 0.7;
/// Smallest squared inlier radius of the re-matching, m².
pub const INLIER_MIN_M2: f64 = 1.0;

/// Points of the after set used by the translation grid search.
const RIGID_SEARCH_POINTS: usize = 3000;
/// Searches of the grid search's score between two looks at the running sum.
const SCORE_CHUNK: usize = 256;

/// A deterministic stride subsample of at most `n` of `pts`.
fn stride(pts: &[[f64; 3]], n: usize) -> Vec<[f64; 3]> {
    let step = pts.len().div_ceil(n.max(1)).max(1);
    pts.iter().step_by(step).copied().collect()
}

/// Translation `t` (metres) that moves the after points onto the before points: grid search
/// on xy within `max_offset_m`, then translation ICP. Returns `[0;3]` when nothing matches.
pub fn rigid_translation(prob: &ChamferProblem, max_offset_m: f64, delta_m2: f64) -> [f64; 3] {
    let tree = prob.before_tree();
    let sample = stride(&prob.after, RIGID_SEARCH_POINTS);
    if sample.is_empty() || prob.before.is_empty() {
        return [0.0; 3];
    }
    // Median z offset of xy-near pairs is unknown before xy is; score in 3-D with a clamp wide
    // enough for the z drift (the synthetic and real z drifts are well under 2 m).
    // The sum runs over the sample in order, a chunk of searches at a time; it stops once it
    // exceeds `stop_above` (the best score so far: the terms are not negative, so such an
    // offset cannot win). The offsets that run to the end get the sum an unbroken one gives.
    let score = |t: [f64; 3], clamp: f64, stop_above: f64| -> f64 {
        let mut s = 0.0;
        for chunk in sample.chunks(SCORE_CHUNK) {
            let q: Vec<[f64; 3]> = chunk
                .iter()
                .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
                .collect();
            for &(_, d2) in &nearest_all_within(tree, &q, |_| clamp) {
                s += d2.min(clamp);
            }
            if s > stop_above {
                break;
            }
        }
        s
    };
    let mut best = ([0.0; 3], score([0.0; 3], 1.0, f64::INFINITY));
    let step_m = 1.0;
    let n = (max_offset_m / step_m).floor() as i64;
    for iy in -n..=n {
        for ix in -n..=n {
            let t = [ix as f64 * step_m, iy as f64 * step_m, 0.0];
            if t[0].hypot(t[1]) > max_offset_m + 1e-9 {
                continue;
            }
            let s = score(t, 1.0, best.1);
            if s < best.1 {
                best = (t, s);
            }
        }
    }
    // Translation ICP (after → before pairs), the inlier radius shrinking to 1 m.
    let mut t = best.0;
    let mut radius2 = delta_m2.max(1.0);
    for _ in 0..15 {
        let q: Vec<[f64; 3]> = sample
            .iter()
            .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
            .collect();
        let nn = nearest_all_within(tree, &q, |_| radius2);
        let mut sum = [0.0; 3];
        let mut cnt = 0usize;
        for (qi, &(i, d2)) in q.iter().zip(&nn) {
            if d2 < radius2 {
                let b = prob.before[i];
                for d in 0..3 {
                    sum[d] += b[d] - qi[d];
                }
                cnt += 1;
            }
        }
        if cnt < 10 {
            break;
        }
        let mut moved = 0.0;
        for d in 0..3 {
            let s = sum[d] / cnt as f64;
            t[d] += s;
            moved += s * s;
        }
        radius2 = (radius2 * 0.6).max(1.0);
        if moved < 1e-8 && radius2 <= 1.0 {
            break;
        }
    }
    if t[0].hypot(t[1]) > max_offset_m {
        let s = max_offset_m / t[0].hypot(t[1]);
        t[0] *= s;
        t[1] *= s;
    }
    t
}

/// The bases' values at a set of points for one level of the solver: within a level the
/// centres and widths are fixed and the points (the pre-aligned after points) do not move,
/// so each point's `φ_k(x)` are the same at every iteration. Kept as one row of `K` values per
/// point (zero beyond the cut-off; the rows are dense at the solver's widths, where every
/// basis of a tile reaches every point), whose non-zero terms, in increasing `k`, are those
/// [`RbfWarp::displacement`] sums in its order, so the warped points are the same to the bit.
/// Computed once per level instead of twice per iteration, or as needed when the table would
/// exceed [`MAX_TABLE_BYTES`] (a very fine grid).
struct Bases<'a> {
    /// The level's centres and widths (its weights unused).
    shape: RbfWarp,
    pts: &'a [[f64; 3]],
    /// `pts.len()` rows of `shape.len()` values; `None`: too large, computed as needed.
    table: Option<Vec<f64>>,
}

/// Largest [`Bases`] table, bytes: the default 20 000-point budget with 36 bases takes 5.8 MB.
const MAX_TABLE_BYTES: usize = 128 << 20;

impl<'a> Bases<'a> {
    fn new(warp: &RbfWarp, pts: &'a [[f64; 3]]) -> Self {
        let shape = RbfWarp::zero(warp.centers.clone(), warp.sigmas.clone());
        let k = shape.len();
        let bytes = pts.len().saturating_mul(k).saturating_mul(8);
        let table = (k > 0 && bytes <= MAX_TABLE_BYTES).then(|| {
            let mut t = vec![0.0; pts.len() * k];
            t.par_chunks_mut(k)
                .zip(pts.par_iter())
                .with_min_len(256)
                .for_each(|(row, &x)| {
                    for (kk, v) in row.iter_mut().enumerate() {
                        *v = shape.phi(kk, x);
                    }
                });
            t
        });
        Bases { shape, pts, table }
    }

    /// Calls `f(k, φ_k)` for each non-zero basis value at point `j`, in increasing `k`.
    #[inline]
    fn each(&self, j: usize, mut f: impl FnMut(usize, f64)) {
        match &self.table {
            Some(t) => {
                let k = self.shape.len();
                for (kk, &p) in t[j * k..(j + 1) * k].iter().enumerate() {
                    if p != 0.0 {
                        f(kk, p);
                    }
                }
            }
            None => {
                let x = self.pts[j];
                for k in 0..self.shape.len() {
                    let p = self.shape.phi(k, x);
                    if p != 0.0 {
                        f(k, p);
                    }
                }
            }
        }
    }

    /// The displacement of point `j` by the weights `w`: `RbfWarp::displacement` of these
    /// centres and widths.
    fn displacement(&self, j: usize, w: &[[f64; 3]]) -> [f64; 3] {
        let mut d = [0.0; 3];
        self.each(j, |k, p| {
            for (dd, w) in d.iter_mut().zip(w[k]) {
                *dd += p * w;
            }
        });
        d
    }

    /// Point `j` moved by the weights `w`: `RbfWarp::apply`.
    fn warped(&self, j: usize, w: &[[f64; 3]]) -> [f64; 3] {
        let (x, d) = (self.pts[j], self.displacement(j, w));
        [x[0] + d[0], x[1] + d[1], x[2] + d[2]]
    }

    /// Every point moved by the weights `w`.
    fn warped_all(&self, w: &[[f64; 3]]) -> Vec<[f64; 3]> {
        (0..self.pts.len())
            .into_par_iter()
            .map(|j| self.warped(j, w))
            .collect()
    }
}

/// The RMS distance between the points of `a` and `b` (the same points at two iterates),
/// metres, summed in order (the same bits for any thread count); 0 for none.
fn rms_moved_m(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    if a.is_empty() {
        return 0.0;
    }
    let sum_sq: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
        .sum();
    (sum_sq / a.len() as f64).sqrt()
}

/// The matched pairs of one iteration gathered per after point: the pairs of a point share
/// its basis values, so it adds its `φ φᵀ` to the normal equations once, with its total
/// weight, and its weighted residuals `Σ w (b - x)` (summed in the pairs' order).
struct Matches {
    weight: Vec<f64>,
    wres: Vec<[f64; 3]>,
}

impl Matches {
    fn new(points: usize) -> Self {
        Matches {
            weight: vec![0.0; points],
            wres: vec![[0.0; 3]; points],
        }
    }

    /// A pair of after point `j` at `x` and a before point at `b`, of weight `w`.
    fn add(&mut self, j: usize, x: [f64; 3], b: [f64; 3], w: f64) {
        self.weight[j] += w;
        for d in 0..3 {
            self.wres[j][d] += w * (b[d] - x[d]);
        }
    }
}

/// The sums `Σ w φ φᵀ` of a level's last iterate (before the mirroring) and the point weights
/// they were summed from: the next iterate's normal matrix adds only the points whose weight
/// changed (a few percent once the matching settles: 17% to 8% of a bench tile's points an
/// iteration in the coarse level, 6% to 1% in the fine one), instead of every point again.
struct NormalSums {
    weight: Vec<f64>,
    a: DMatrix<f64>,
}

/// Points of the after set in one chunk of the normal equations.
const CHUNK: usize = 1024;

/// Normal equations `Σ w φ φᵀ`, `Σ φ (w r)` of `m`: the after points taken in fixed chunks
/// (in parallel) and the chunks' sums added in order, the same sums whatever the thread count.
/// A chunk's sums are matrix products ([`chunk_normal`], [`chunk_rhs`]), read in place from
/// the level's table, where an unmatched point has weight 0 and adds exact zeros. Without a
/// table (a very fine grid) the chunks gather their matched points' values. Both take every
/// basis value the warp's cut-off leaves (the same equations, to rounding). With `last` (the
/// same level's last iterate, and a table) the normal matrix is `last`'s plus the changes of
/// the points whose weight changed, gathered in chunks in point order; the right-hand side is
/// always summed whole. The upper triangle is mirrored. Returns the sums for the next iterate
/// too.
fn normal_equations(
    bases: &Bases<'_>,
    m: &Matches,
    last: Option<NormalSums>,
) -> (DMatrix<f64>, [DVector<f64>; 3], NormalSums) {
    let k = bases.shape.len();
    let (weight, wres) = (&m.weight, &m.wres);
    let n = weight.len().min(bases.pts.len());
    let zeros = |cols| DMatrix::<f64>::zeros(k, cols);
    let add_in_order =
        |parts: Vec<DMatrix<f64>>, from: DMatrix<f64>| parts.into_iter().fold(from, |a, b| a + b);
    let (a, r) = match &bases.table {
        _ if k == 0 => (zeros(0), zeros(3)),
        Some(t) => {
            let rows = || t[..n * k].par_chunks(CHUNK * k).enumerate();
            let span = |c: usize, rows: &[f64]| c * CHUNK..c * CHUNK + rows.len() / k;
            let a = match last.filter(|l| l.weight.len() == n) {
                Some(last) => {
                    let changed: Vec<usize> =
                        (0..n).filter(|&j| weight[j] != last.weight[j]).collect();
                    let parts = changed
                        .par_chunks(CHUNK)
                        .map(|js| {
                            let dw: Vec<f64> =
                                js.iter().map(|&j| weight[j] - last.weight[j]).collect();
                            chunk_normal(&gather(bases, js), k, &dw)
                        })
                        .collect();
                    add_in_order(parts, last.a)
                }
                None => {
                    let parts = rows()
                        .map(|(c, rows)| chunk_normal(rows, k, &weight[span(c, rows)]))
                        .collect();
                    add_in_order(parts, zeros(k))
                }
            };
            let r = rows()
                .map(|(c, rows)| chunk_rhs(rows, k, &wres[span(c, rows)]))
                .collect();
            (a, add_in_order(r, zeros(3)))
        }
        None => {
            let matched: Vec<usize> = (0..n).filter(|&j| weight[j] != 0.0).collect();
            let parts: Vec<(DMatrix<f64>, DMatrix<f64>)> = matched
                .par_chunks(CHUNK)
                .map(|js| {
                    let phi = gather(bases, js);
                    let w: Vec<f64> = js.iter().map(|&j| weight[j]).collect();
                    let r: Vec<[f64; 3]> = js.iter().map(|&j| wres[j]).collect();
                    (chunk_normal(&phi, k, &w), chunk_rhs(&phi, k, &r))
                })
                .collect();
            let (a, r): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
            (add_in_order(a, zeros(k)), add_in_order(r, zeros(3)))
        }
    };
    let mirrored = DMatrix::from_fn(k, k, |i, j| if j >= i { a[(i, j)] } else { a[(j, i)] });
    let rhs = [0, 1, 2].map(|d| DVector::from_fn(k, |i, _| r[(i, d)]));
    let sums = NormalSums {
        weight: weight[..n].to_vec(),
        a,
    };
    (mirrored, rhs, sums)
}

/// The basis values of the points `js` of `bases`, `k` per point, point after point.
fn gather(bases: &Bases<'_>, js: &[usize]) -> Vec<f64> {
    let k = bases.shape.len();
    let mut phi = vec![0.0; k * js.len()];
    for (c, &j) in js.iter().enumerate() {
        bases.each(j, |kk, p| phi[c * k + kk] = p);
    }
    phi
}

/// One chunk's `(Φ W) Φᵀ` (k x k) by nalgebra's gemm, on matrixmultiply's kernels (several
/// times sooner than a rank-one update per point). matrixmultiply picks its kernel for the
/// CPU at run time, so machines with other vector units may differ at rounding level (README,
/// "Outputs of `detect`"). `phi` holds `k` basis values per point, point after point (the
/// column-major `Φ`, and the row-major `Φᵀ`); `weight` holds the points' total weights.
fn chunk_normal(phi: &[f64], k: usize, weight: &[f64]) -> DMatrix<f64> {
    use nalgebra::DMatrixView;
    let len = weight.len();
    let phi_t = DMatrixView::from_slice_with_strides(&phi[..k * len], len, k, k, 1);
    let mut scaled = Vec::with_capacity(k * len);
    for (col, &w) in phi.chunks_exact(k).zip(weight) {
        scaled.extend(col.iter().map(|&p| w * p));
    }
    let wphi = DMatrixView::from_slice(&scaled, k, len);
    let mut a = DMatrix::<f64>::zeros(k, k);
    a.gemm(1.0, &wphi, &phi_t, 0.0);
    a
}

/// One chunk's `Φ (W R)` (k x 3), three columns wide, by nalgebra's own loops; `phi` as for
/// [`chunk_normal`], `wres` the points' weighted residuals.
fn chunk_rhs(phi: &[f64], k: usize, wres: &[[f64; 3]]) -> DMatrix<f64> {
    use nalgebra::DMatrixView;
    let len = wres.len();
    let phi_m = DMatrixView::from_slice(&phi[..k * len], k, len);
    let wr = DMatrixView::from_slice_with_strides(wres.as_flattened(), len, 3, 3, 1);
    let mut r = DMatrix::<f64>::zeros(k, 3);
    r.gemm(1.0, &phi_m, &wr, 0.0);
    r
}

/// Solves `(A + diag ρ + ridge) W_d = rhs_d`; keeps `warp.weights` on failure.
fn solve(warp: &mut RbfWarp, mut a: DMatrix<f64>, rhs: [DVector<f64>; 3], rho: &[f64]) {
    let k = warp.len();
    let tr = (0..k).map(|i| a[(i, i)]).sum::<f64>() / k.max(1) as f64;
    for i in 0..k {
        a[(i, i)] += rho[i] + RIDGE_REL * tr + 1e-12;
    }
    if let Some(ch) = a.cholesky() {
        for d in 0..3 {
            let x = ch.solve(&rhs[d]);
            for i in 0..k {
                warp.weights[i][d] = x[i];
            }
        }
    }
}

/// Least-squares weights of `warp` (whose centres and widths `bases` holds) reproducing
/// displacements `disp` at the points of `bases`.
fn refit(warp: &mut RbfWarp, bases: &Bases<'_>, disp: &[[f64; 3]]) {
    let k = warp.len();
    let matches = Matches {
        weight: vec![1.0; disp.len()],
        wres: disp.to_vec(),
    };
    let (a, rhs, _) = normal_equations(bases, &matches, None);
    solve(warp, a, rhs, &vec![0.0; k]);
}

/// Runs the fast solver on points already moved by the rigid pre-alignment. `centers` are the
/// grid centres, `spacing_m` the grid spacing. Returns the warp and one history point per
/// outer iteration.
pub fn optimise_fast(
    prob: &ChamferProblem,
    centers: &[[f64; 2]],
    spacing_m: f64,
) -> (RbfWarp, Vec<HistoryPoint>) {
    let start = Instant::now();
    let k = centers.len();
    let na = prob.after.len().max(1) as f64;
    let nb = prob.before.len().max(1) as f64;
    let mut hist = Vec::new();
    let mut warp = RbfWarp::zero(
        centers.to_vec(),
        vec![LEVEL_SIGMA_SPACINGS[0] * spacing_m; k],
    );
    let mut step = 0;
    let mut bases = Bases::new(&warp, &prob.after);
    let mut matcher = Matcher::default();
    let floor = INLIER_MIN_M2.min(prob.delta_m2);
    for (level, &sp) in LEVEL_SIGMA_SPACINGS.iter().enumerate() {
        if level > 0 {
            let disp: Vec<[f64; 3]> = (0..prob.after.len())
                .into_par_iter()
                .map(|j| bases.displacement(j, &warp.weights))
                .collect();
            warp.sigmas = vec![sp * spacing_m; k];
            drop(bases);
            bases = Bases::new(&warp, &prob.after);
            refit(&mut warp, &bases, &disp);
        }
        let mut last: Option<Vec<[f64; 3]>> = None;
        let mut sums: Option<NormalSums> = None;
        let level_start = step;
        for _ in 0..ITERATIONS_PER_LEVEL {
            let warped = bases.warped_all(&warp.weights);
            // Robust re-matching: the inlier radius shrinks from the clamp to INLIER_MIN_M2.
            let thr = (prob.delta_m2 * INLIER_SHRINK.powi(step as i32)).max(floor);
            if thr <= floor
                && last
                    .as_ref()
                    .is_some_and(|l| rms_moved_m(l, &warped) < CONVERGED_RMS_M)
            {
                break;
            }
            let loss = prob
                .evaluate_warped(&warp, &warped, None, &mut matcher)
                .total();
            hist.push(HistoryPoint {
                step,
                wall_s: start.elapsed().as_secs_f64(),
                loss,
            });
            step += 1;
            let mut matches = Matches::new(prob.after.len());
            for (j, &(i, d2)) in matcher.a2b.iter().enumerate() {
                if d2 < thr {
                    matches.add(j, prob.after[j], prob.before[i], 1.0 / na);
                }
            }
            for (i, &(j, d2)) in matcher.b2a.iter().enumerate() {
                if d2 < thr {
                    matches.add(j, prob.after[j], prob.before[i], 1.0 / nb);
                }
            }
            let (a, rhs, next) = normal_equations(&bases, &matches, sums.take());
            sums = Some(next);
            // IRLS of λ/K ‖w‖/σ²: ρ_k = λ / (2 K σ_k² max(‖w_k‖, 1 cm)).
            let rho: Vec<f64> = (0..k)
                .map(|i| {
                    let w = warp.weights[i];
                    let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt().max(0.01);
                    prob.lambda / (2.0 * k as f64 * warp.sigmas[i].powi(2) * n)
                })
                .collect();
            solve(&mut warp, a, rhs, &rho);
            last = Some(warped);
        }
        tracing::debug!(
            level,
            iterations = step - level_start,
            "fast solver level done"
        );
    }
    // The final warp's loss, matched as the iterates are: the loss `ChamferProblem::evaluate`
    // gives, without a cold search and a tree build.
    let warped = bases.warped_all(&warp.weights);
    let loss = prob
        .evaluate_warped(&warp, &warped, None, &mut matcher)
        .total();
    hist.push(HistoryPoint {
        step,
        wall_s: start.elapsed().as_secs_f64(),
        loss,
    });
    (warp, hist)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 16 basis centres, 25 m apart from the origin.
    fn grid_4x4() -> Vec<[f64; 2]> {
        (0..16)
            .map(|i| [(i % 4) as f64 * 25.0, (i / 4) as f64 * 25.0])
            .collect()
    }

    /// 3000 points spread over `size` (x, y) from `from`, metres, z in [0, 7).
    fn scattered(size: [f64; 2], from: [f64; 2]) -> Vec<[f64; 3]> {
        (0..3000)
            .map(|i| {
                let t = i as f64;
                [
                    (t * 0.37) % size[0] + from[0],
                    (t * 0.91) % size[1] + from[1],
                    t % 7.0,
                ]
            })
            .collect()
    }

    /// The normal equations from the table (in place, every point) and from gathered values
    /// (no table, matched points only) are the sums of the pairs, to rounding, over several
    /// chunks.
    #[test]
    fn normal_equations_are_the_sums_of_the_pairs() {
        let centers = grid_4x4();
        let warp = RbfWarp::zero(centers, vec![25.0; 16]);
        let pts = scattered([120.0, 110.0], [-20.0, -15.0]);
        // Every third point unmatched, the others with one or two pairs.
        let mut m = Matches::new(pts.len());
        for (j, &x) in pts.iter().enumerate().filter(|(j, _)| j % 3 != 0) {
            let b = [
                x[0] + (j % 5) as f64 - 2.0,
                x[1] + 0.01 * j as f64,
                -((j % 11) as f64),
            ];
            m.add(j, x, b, 0.5 + (j % 7) as f64);
            if j % 2 == 0 {
                m.add(j, x, [b[1], b[0], 1.0], 0.25);
            }
        }
        let table = Bases::new(&warp, &pts);
        let fly = Bases {
            table: None,
            ..Bases::new(&warp, &pts)
        };
        // The sums of the pairs, point by point.
        let k = warp.len();
        let mut want_a = vec![0.0; k * k];
        let mut want_r = vec![0.0; k * 3];
        for (j, &x) in pts.iter().enumerate() {
            let phi: Vec<f64> = (0..k).map(|kk| warp.phi(kk, x)).collect();
            for a in 0..k {
                for b in 0..k {
                    want_a[a * k + b] += m.weight[j] * phi[a] * phi[b];
                }
                for d in 0..3 {
                    want_r[a * 3 + d] += phi[a] * m.wres[j][d];
                }
            }
        }
        let scale = want_a.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        let scale_r = want_r.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        for bases in [&table, &fly] {
            let (a, r, _) = normal_equations(bases, &m, None);
            for i in 0..k {
                for j in 0..k {
                    assert!(
                        (a[(i, j)] - want_a[i * k + j]).abs() <= 1e-12 * scale,
                        "{i} {j}"
                    );
                }
                for d in 0..3 {
                    let w = want_r[i * 3 + d];
                    assert!((r[d][i] - w).abs() <= 1e-12 * scale_r, "{i} {d}");
                }
            }
        }
    }

    /// The next iterate's normal matrix, the last one's plus the points whose weight changed
    /// (some more, some less, some now unmatched, some matched anew), is the full sum to
    /// rounding; the right-hand side is the new one's; a point set of another size, or no
    /// table, sums whole.
    #[test]
    fn the_next_normal_matrix_adds_only_the_changed_weights() {
        let centers = grid_4x4();
        let warp = RbfWarp::zero(centers, vec![25.0; 16]);
        let pts = scattered([120.0, 110.0], [-20.0, -15.0]);
        let matches = |shift: usize| {
            let mut m = Matches::new(pts.len());
            for (j, &x) in pts.iter().enumerate().filter(|(j, _)| (j + shift) % 5 != 0) {
                let b = [
                    x[0] + 0.3,
                    x[1] - 0.1 * (j % 3) as f64,
                    x[2] + 0.01 * j as f64,
                ];
                m.add(j, x, b, 1.0 + ((j * (shift + 1)) % 4) as f64);
            }
            m
        };
        let (first, second) = (matches(0), matches(2));
        let changed = (0..pts.len())
            .filter(|&j| first.weight[j] != second.weight[j])
            .count();
        assert!(changed > 100 && changed < pts.len(), "{changed} changed");
        let table = Bases::new(&warp, &pts);
        let fly = Bases {
            table: None,
            ..Bases::new(&warp, &pts)
        };
        let (_, _, sums) = normal_equations(&table, &first, None);
        let (a, r, next) = normal_equations(&table, &second, Some(sums));
        let (want_a, want_r, _) = normal_equations(&table, &second, None);
        let scale = want_a.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        assert!((&a - &want_a).amax() <= 1e-12 * scale);
        assert_eq!(r, want_r);
        assert_eq!(next.weight, second.weight);
        // Without a table the sums are whole again, whatever `last` holds.
        let (_, _, sums) = normal_equations(&fly, &first, None);
        let (a, _, _) = normal_equations(&fly, &second, Some(sums));
        assert!((&a - &want_a).amax() <= 1e-12 * scale);
        let stale = NormalSums {
            weight: vec![0.0; 3],
            a: DMatrix::from_element(16, 16, 1e9),
        };
        let (a, _, _) = normal_equations(&table, &second, Some(stale));
        assert_eq!(a, want_a);
    }

    /// The level's table gives the warp's own displacements to the bit, and so does the
    /// on-the-fly path a very fine grid takes.
    #[test]
    fn basis_table_matches_the_warp_bit_for_bit() {
        let centers = grid_4x4();
        let mut warp = RbfWarp::zero(centers, vec![30.0; 16]);
        for (k, w) in warp.weights.iter_mut().enumerate() {
            *w = [
                0.1 * k as f64,
                -0.37 + 0.05 * k as f64,
                0.013 * (k * k) as f64,
            ];
        }
        let pts = scattered([160.0, 150.0], [-40.0, -30.0]);
        let table = Bases::new(&warp, &pts);
        assert!(table.table.is_some());
        let fly = Bases {
            table: None,
            ..Bases::new(&warp, &pts)
        };
        let want: Vec<[f64; 3]> = pts.iter().map(|&p| warp.apply(p)).collect();
        assert_eq!(table.warped_all(&warp.weights), want);
        assert_eq!(fly.warped_all(&warp.weights), want);
        for j in (0..pts.len()).step_by(97) {
            assert_eq!(
                table.displacement(j, &warp.weights),
                warp.displacement(pts[j])
            );
        }
        // Far points have no basis within the cut-off: no terms.
        let far = [[1e4, 1e4, 0.0]];
        let t = Bases::new(&warp, &far);
        assert!(t
            .table
            .as_ref()
            .is_some_and(|t| t.iter().all(|&p| p == 0.0)));
        assert_eq!(t.warped(0, &warp.weights), far[0]);
    }

    /// A level stops once an iteration moves the points by less than
    /// [`CONVERGED_RMS_M`], but only where the inlier radius is at its floor: the coarse
    /// level runs until it is, the fine one stops early on a smooth drift, and the warp
    /// found takes the after points back onto the before ones.
    #[test]
    fn the_fine_level_stops_once_the_points_settle() {
        let centers = grid_4x4();
        let before = scattered([100.0, 100.0], [-12.5, -12.5]);
        // A smooth drift of up to 0.5 m.
        let drift = |p: [f64; 3]| [0.3 + 0.002 * p[1], -0.2 + 0.002 * p[0], 0.1];
        let after: Vec<[f64; 3]> = before
            .iter()
            .map(|&p| {
                let d = drift(p);
                [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
            })
            .collect();
        let prob = ChamferProblem::new(before.clone(), after.clone(), 10.0, 0.01);
        let (warp, hist) = optimise_fast(&prob, &centers, 25.0);
        // One entry per iteration run and one for the final warp.
        let iterations = hist.len() - 1;
        assert!(
            iterations > ITERATIONS_PER_LEVEL && iterations < 2 * ITERATIONS_PER_LEVEL,
            "{iterations} iterations"
        );
        assert!(hist.windows(2).all(|w| w[1].step == w[0].step + 1));
        let err = |pts: &[[f64; 3]]| {
            let sum_sq: f64 = pts
                .iter()
                .zip(&before)
                .map(|(p, b)| (0..3).map(|d| (p[d] - b[d]).powi(2)).sum::<f64>())
                .sum();
            (sum_sq / pts.len() as f64).sqrt()
        };
        let warped: Vec<[f64; 3]> = after.iter().map(|&p| warp.apply(p)).collect();
        assert!(err(&after) > 0.4, "{}", err(&after));
        assert!(
            err(&warped) < 0.2 * err(&after),
            "{} -> {}",
            err(&after),
            err(&warped)
        );
        assert_eq!(rms_moved_m(&after, &after), 0.0);
        assert_eq!(rms_moved_m(&[], &[]), 0.0);
    }
}
