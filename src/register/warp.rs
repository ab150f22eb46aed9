//! The paper's non-rigid warp (section IV-A): a sum of K Gaussian radial basis functions on the
//! xy plane, each carrying a 3-D displacement.
//!
//! `T(x) = x + Σ_k φ_k(x) w_k` with `φ_k(x) = exp(-‖xy(x) - c_k‖² / σ_k²)`. Registration
//! ([`super::register_tile`]) estimates one warp per tile and [`super::WarpField`] blends them.
//!
//! # Units and frame
//!
//! Everything is in **tile-local** metres: the caller subtracts the tile's `f64` origin before
//! evaluating (so sums of squares never lose precision at UTM magnitudes). Centres `c_k` and
//! widths `σ_k` are metres, weights `w_k` are metres of displacement.
//!
//! ```
//! use citydiff::register::warp::RbfWarp;
//! let w = RbfWarp { centers: vec![[0.0, 0.0]], sigmas: vec![10.0], weights: vec![[1.0, 0.0, 0.5]] };
//! assert_eq!(w.displacement([0.0, 0.0, 3.0]), [1.0, 0.0, 0.5]);
//! ```

use serde::{Deserialize, Serialize};

/// Gaussian RBF warp in tile-local coordinates (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RbfWarp {
    /// Basis centres `c_k`, tile-local metres (xy).
    pub centers: Vec<[f64; 2]>,
    /// Basis widths `σ_k`, metres (positive).
    pub sigmas: Vec<f64>,
    /// Basis weights `w_k`, metres of displacement.
    pub weights: Vec<[f64; 3]>,
}

/// Gradient of a scalar with respect to the warp parameters, laid out like [`RbfWarp`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct WarpGrad {
    pub centers: Vec<[f64; 2]>,
    pub sigmas: Vec<f64>,
    pub weights: Vec<[f64; 3]>,
}

impl WarpGrad {
    /// A zero gradient for `k` basis points.
    pub fn zeros(k: usize) -> Self {
        WarpGrad {
            centers: vec![[0.0; 2]; k],
            sigmas: vec![0.0; k],
            weights: vec![[0.0; 3]; k],
        }
    }

    /// Adds `other` into `self` (same K).
    pub fn add(&mut self, other: &WarpGrad) {
        for (a, b) in self.centers.iter_mut().zip(&other.centers) {
            a[0] += b[0];
            a[1] += b[1];
        }
        for (a, b) in self.sigmas.iter_mut().zip(&other.sigmas) {
            *a += b;
        }
        for (a, b) in self.weights.iter_mut().zip(&other.weights) {
            for d in 0..3 {
                a[d] += b[d];
            }
        }
    }
}

/// Basis values below this are skipped (exp(-30) ≈ 1e-13 of a weight: far below a millimetre).
const PHI_CUTOFF_T: f64 = 30.0;

/// Most distinct centre lines along x (or y) of a [`GridFactors`].
const MAX_GRID_LINES: usize = 32;

/// A warp's bases factored along x and y, for warps whose centres share a few x and y lines
/// and one width (the fast solver's grids): `exp(-(dx² + dy²)/σ²) = exp(-dx²/σ²)
/// exp(-dy²/σ²)`, so a 6 x 6 grid costs 12 exponentials per point instead of 36. The
/// displacement agrees with [`RbfWarp::displacement`] to rounding, not bit for bit; the
/// field ([`super::WarpField`]) evaluates every tile through it alike, so a point's warp
/// still does not depend on who asks. Where the lines along an axis are evenly spaced (a
/// grid's), that axis's factors take two exponentials instead of one per line
/// (`GridFactors::axis_factors`).
#[derive(Debug, Clone, PartialEq)]
pub struct GridFactors {
    xs: Vec<f64>,
    ys: Vec<f64>,
    /// Per axis, the spacing of its lines and `exp(-2 h²/σ²)` where they are evenly spaced in
    /// increasing order ([`even_step`]).
    steps: [Option<(f64, f64)>; 2],
    /// Per basis, its x and y line.
    at: Vec<(u8, u8)>,
    sigma_sq: f64,
}

/// The spacing `h` of `lines` and `exp(-2 h²/σ²)`, where they are at least three, increasing
/// and evenly spaced to rounding (64 units in the last place of the largest line), and that
/// factor is a normal number.
fn even_step(lines: &[f64], sigma_sq: f64) -> Option<(f64, f64)> {
    let (first, last) = (*lines.first()?, *lines.last()?);
    let h = (last - first) / (lines.len().checked_sub(1)?) as f64;
    let slack = 64.0 * f64::EPSILON * first.abs().max(last.abs()).max(h);
    let even = lines.len() >= 3
        && h > 0.0
        && h.is_finite()
        && lines.windows(2).all(|w| ((w[1] - w[0]) - h).abs() <= slack);
    let q = (-2.0 * h * h / sigma_sq).exp();
    // Lines many widths apart would make q vanish (0 / 0 in the downward ratio).
    (even && q >= f64::MIN_POSITIVE).then_some((h, q))
}

impl GridFactors {
    /// The factors of `warp`; `None` when its widths differ or are not positive, when it has
    /// more than 32 distinct centre lines along x or y, when its centres share too few lines
    /// for factoring to save work, or when it has not one weight and width per centre.
    pub fn of(warp: &RbfWarp) -> Option<Self> {
        if warp.weights.len() != warp.len() || warp.sigmas.len() != warp.len() {
            return None;
        }
        let s = *warp.sigmas.first()?;
        if warp.sigmas.iter().any(|v| v.to_bits() != s.to_bits()) || !(s > 0.0) {
            return None;
        }
        let line = |lines: &mut Vec<f64>, v: f64| -> Option<u8> {
            match lines.iter().position(|l| l.to_bits() == v.to_bits()) {
                Some(i) => Some(i as u8),
                None if lines.len() < MAX_GRID_LINES => {
                    lines.push(v);
                    Some((lines.len() - 1) as u8)
                }
                None => None,
            }
        };
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        let at = warp
            .centers
            .iter()
            .map(|c| Some((line(&mut xs, c[0])?, line(&mut ys, c[1])?)))
            .collect::<Option<Vec<_>>>()?;
        let sigma_sq = s * s;
        (xs.len() + ys.len() < warp.len()).then(|| GridFactors {
            steps: [even_step(&xs, sigma_sq), even_step(&ys, sigma_sq)],
            xs,
            ys,
            at,
            sigma_sq,
        })
    }

    /// Per line of an axis (`lines`, `step` from [`even_step`]) at coordinate `v`: `t =
    /// (v - c)²/σ²` and `exp(-t)`, zero where `t` is beyond the cut-off. With evenly spaced
    /// lines the exponentials come from the nearest line's, `exp(-t₀)`, times ratios: from
    /// line i to i+1 `exp(-(t_{i+1} - t_i))`, whose exponent grows by `2h²/σ²` a line, so
    /// each ratio is the last one times `q = exp(-2h²/σ²)`, outwards both ways (the two first
    /// ratios multiply to `q`). Within the grid (half a spacing around it) the ratios lie in
    /// [q, 1]; beyond it the ratios that are used fall below q (the first one the other way may
    /// overflow, and is not used). Every factor is at most 1, and agrees with the direct one to
    /// rounding: the error grows with the square of the lines passed, about 10⁻¹⁵ of the factor
    /// over a tile's six lines.
    ///
    /// Writes the first `lines.len()` entries of `t` and `e` (the callers' stack arrays,
    /// filled in place: returning them by value copied half a kilobyte per call, a tenth of
    /// the field's time).
    fn axis_factors(
        &self,
        lines: &[f64],
        step: Option<(f64, f64)>,
        v: f64,
        t: &mut [f64; MAX_GRID_LINES],
        e: &mut [f64; MAX_GRID_LINES],
    ) {
        let n = lines.len();
        for (i, &c) in lines.iter().enumerate() {
            let d = v - c;
            t[i] = d * d / self.sigma_sq;
            e[i] = 0.0;
        }
        match step {
            Some((h, q)) => {
                let i0 = (0..n).min_by(|&a, &b| t[a].total_cmp(&t[b])).unwrap_or(0);
                let mut f = f64::exp(-t[i0]);
                let up0 = f64::exp(-h * (2.0 * (lines[i0] - v) + h) / self.sigma_sq);
                e[i0] = f;
                let mut r = up0;
                for ei in e[i0 + 1..n].iter_mut() {
                    f *= r;
                    *ei = f;
                    r *= q;
                }
                (f, r) = (e[i0], q / up0);
                for ei in e[..i0].iter_mut().rev() {
                    f *= r;
                    *ei = f;
                    r *= q;
                }
                for i in 0..n {
                    if t[i] > PHI_CUTOFF_T {
                        e[i] = 0.0;
                    }
                }
            }
            None => {
                for i in 0..n {
                    if t[i] <= PHI_CUTOFF_T {
                        e[i] = (-t[i]).exp();
                    }
                }
            }
        }
    }

    /// `warp`'s displacement at tile-local `x` (`warp` must be the one these factors are of);
    /// a non-finite `x` goes through the direct sum, which gives what it gives there.
    pub fn displacement(&self, warp: &RbfWarp, x: [f64; 3]) -> [f64; 3] {
        if !(x[0].is_finite() && x[1].is_finite()) {
            return warp.displacement(x);
        }
        let (mut tx, mut ex) = ([0.0; MAX_GRID_LINES], [0.0; MAX_GRID_LINES]);
        let (mut ty, mut ey) = ([0.0; MAX_GRID_LINES], [0.0; MAX_GRID_LINES]);
        self.axis_factors(&self.xs, self.steps[0], x[0], &mut tx, &mut ex);
        self.axis_factors(&self.ys, self.steps[1], x[1], &mut ty, &mut ey);
        let mut d = [0.0; 3];
        for (&(i, j), w) in self.at.iter().zip(&warp.weights) {
            let (i, j) = (i as usize, j as usize);
            if tx[i] + ty[j] > PHI_CUTOFF_T {
                continue;
            }
            let p = ex[i] * ey[j];
            if p != 0.0 {
                for (dd, w) in d.iter_mut().zip(w) {
                    *dd += p * w;
                }
            }
        }
        d
    }
}

impl RbfWarp {
    /// The zero warp with the given centres and widths.
    pub fn zero(centers: Vec<[f64; 2]>, sigmas: Vec<f64>) -> Self {
        let k = centers.len();
        RbfWarp {
            centers,
            sigmas,
            weights: vec![[0.0; 3]; k],
        }
    }

    /// Number of basis points K.
    pub fn len(&self) -> usize {
        self.centers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.centers.is_empty()
    }

    /// `φ_k(x)` for basis `k` at tile-local `x`.
    #[inline]
    pub fn phi(&self, k: usize, x: [f64; 3]) -> f64 {
        let dx = x[0] - self.centers[k][0];
        let dy = x[1] - self.centers[k][1];
        let t = (dx * dx + dy * dy) / (self.sigmas[k] * self.sigmas[k]);
        if t > PHI_CUTOFF_T {
            0.0
        } else {
            (-t).exp()
        }
    }

    /// Displacement `Σ_k φ_k(x) w_k` at tile-local `x`, metres.
    pub fn displacement(&self, x: [f64; 3]) -> [f64; 3] {
        let mut d = [0.0; 3];
        for k in 0..self.len() {
            let p = self.phi(k, x);
            if p != 0.0 {
                for (dd, w) in d.iter_mut().zip(self.weights[k]) {
                    *dd += p * w;
                }
            }
        }
        d
    }

    /// The warped point `T(x)`.
    pub fn apply(&self, x: [f64; 3]) -> [f64; 3] {
        let d = self.displacement(x);
        [x[0] + d[0], x[1] + d[1], x[2] + d[2]]
    }

    /// Jacobian `∂T/∂x` (3x3, row = output coordinate). Only the x and y columns differ from
    /// the identity since φ depends on xy only.
    pub fn jacobian_x(&self, x: [f64; 3]) -> [[f64; 3]; 3] {
        let mut j = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        for k in 0..self.len() {
            let p = self.phi(k, x);
            if p == 0.0 {
                continue;
            }
            let s2 = self.sigmas[k] * self.sigmas[k];
            let gx = -2.0 * p * (x[0] - self.centers[k][0]) / s2;
            let gy = -2.0 * p * (x[1] - self.centers[k][1]) / s2;
            for (r, row) in j.iter_mut().enumerate() {
                row[0] += self.weights[k][r] * gx;
                row[1] += self.weights[k][r] * gy;
            }
        }
        j
    }

    /// Back-propagates `g = ∂L/∂T(x)` at tile-local `x` into `grad` (∂L/∂c, ∂L/∂σ, ∂L/∂W).
    pub fn accumulate_grad(&self, x: [f64; 3], g: [f64; 3], grad: &mut WarpGrad) {
        for k in 0..self.len() {
            let p = self.phi(k, x);
            if p == 0.0 {
                continue;
            }
            let w = self.weights[k];
            let dl_dphi = g[0] * w[0] + g[1] * w[1] + g[2] * w[2];
            for d in 0..3 {
                grad.weights[k][d] += p * g[d];
            }
            let s = self.sigmas[k];
            let dx = x[0] - self.centers[k][0];
            let dy = x[1] - self.centers[k][1];
            let s2 = s * s;
            // dφ/dc = φ 2 (xy - c) / σ², dφ/dσ = φ 2 r² / σ³.
            grad.centers[k][0] += dl_dphi * p * 2.0 * dx / s2;
            grad.centers[k][1] += dl_dphi * p * 2.0 * dy / s2;
            grad.sigmas[k] += dl_dphi * p * 2.0 * (dx * dx + dy * dy) / (s2 * s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn warp() -> RbfWarp {
        RbfWarp {
            centers: vec![[1.0, 2.0], [-3.0, 0.5], [4.0, -1.0]],
            sigmas: vec![3.0, 5.0, 2.5],
            weights: vec![[0.5, -1.0, 0.2], [1.5, 0.3, -0.4], [-0.7, 0.9, 1.1]],
        }
    }

    #[test]
    fn displacement_matches_formula() {
        let w = warp();
        let x = [0.3, -0.2, 7.0];
        let d = w.displacement(x);
        let mut e = [0.0; 3];
        for k in 0..3 {
            let r2 = (x[0] - w.centers[k][0]).powi(2) + (x[1] - w.centers[k][1]).powi(2);
            let p = (-r2 / w.sigmas[k].powi(2)).exp();
            for i in 0..3 {
                e[i] += p * w.weights[k][i];
            }
        }
        for i in 0..3 {
            assert!((d[i] - e[i]).abs() < 1e-15);
        }
        // z does not enter φ.
        assert_eq!(w.displacement([0.3, -0.2, -50.0]), d);
    }

    #[test]
    fn parameter_gradient_matches_finite_differences() {
        let w = warp();
        let x = [0.7, 0.4, 1.0];
        let g = [0.3, -1.2, 0.8];
        let f = |w: &RbfWarp| {
            let t = w.apply(x);
            g[0] * t[0] + g[1] * t[1] + g[2] * t[2]
        };
        let mut grad = WarpGrad::zeros(3);
        w.accumulate_grad(x, g, &mut grad);
        let h = 1e-6;
        for k in 0..3 {
            for d in 0..2 {
                let mut a = w.clone();
                a.centers[k][d] += h;
                let mut b = w.clone();
                b.centers[k][d] -= h;
                let fd = (f(&a) - f(&b)) / (2.0 * h);
                assert!(
                    (fd - grad.centers[k][d]).abs() < 1e-7,
                    "c {k} {d}: {fd} vs {}",
                    grad.centers[k][d]
                );
            }
            let mut a = w.clone();
            a.sigmas[k] += h;
            let mut b = w.clone();
            b.sigmas[k] -= h;
            let fd = (f(&a) - f(&b)) / (2.0 * h);
            assert!((fd - grad.sigmas[k]).abs() < 1e-7, "sigma {k}");
            for d in 0..3 {
                let mut a = w.clone();
                a.weights[k][d] += h;
                let mut b = w.clone();
                b.weights[k][d] -= h;
                let fd = (f(&a) - f(&b)) / (2.0 * h);
                assert!((fd - grad.weights[k][d]).abs() < 1e-7, "w {k} {d}");
            }
        }
    }

    #[test]
    fn position_jacobian_matches_finite_differences() {
        let w = warp();
        let x = [0.7, 0.4, 1.0];
        let j = w.jacobian_x(x);
        let h = 1e-6;
        for c in 0..3 {
            let mut a = x;
            a[c] += h;
            let mut b = x;
            b[c] -= h;
            let (ta, tb) = (w.apply(a), w.apply(b));
            for r in 0..3 {
                let fd = (ta[r] - tb[r]) / (2.0 * h);
                assert!(
                    (fd - j[r][c]).abs() < 1e-7,
                    "J[{r}][{c}]: {fd} vs {}",
                    j[r][c]
                );
            }
        }
    }

    /// The factored evaluation of a grid warp agrees with the direct one to rounding; a warp
    /// of free centres and widths is not factored.
    #[test]
    fn grid_factors_match_the_direct_sum() {
        let mut centers = Vec::new();
        for j in 0..6 {
            for i in 0..6 {
                centers.push([12.5 + 25.0 * i as f64, 12.5 + 25.0 * j as f64]);
            }
        }
        let k = centers.len();
        let mut w = RbfWarp::zero(centers, vec![31.0; k]);
        for (n, wk) in w.weights.iter_mut().enumerate() {
            *wk = [
                (n as f64 * 0.37).sin(),
                (n as f64 * 0.11).cos(),
                0.01 * n as f64 - 0.2,
            ];
        }
        let g = GridFactors::of(&w).expect("a 6 x 6 grid is factored");
        assert!(g.steps.iter().all(|s| s.is_some()), "evenly spaced lines");
        // The fast solver's grid over a default buffered tile (tile-local, 150 m + 2 x 30 m)
        // takes the ratios on both axes.
        let params = crate::register::direct::WarpParams::grid([-30.0, -30.0], [180.0, 180.0], 6);
        let fast = RbfWarp::zero(params.grid.clone(), vec![params.spacing_m; params.len()]);
        let gf = GridFactors::of(&fast).expect("a grid");
        assert!(gf.steps.iter().all(|s| s.is_some()), "{:?}", gf.steps);
        // The same grid with its y lines unevenly spaced: the direct exponentials on y.
        let mut uneven = w.clone();
        for c in uneven.centers.iter_mut() {
            c[1] = c[1] * c[1] / 150.0;
        }
        let gu = GridFactors::of(&uneven).expect("still factored");
        assert!(gu.steps[0].is_some() && gu.steps[1].is_none());
        // Lines 30 widths apart: no ratios (their factor vanishes), the direct exponentials.
        let mut narrow = w.clone();
        narrow.sigmas = vec![25.0 / 30.0; k];
        let gn = GridFactors::of(&narrow).expect("factored");
        assert_eq!(gn.steps, [None, None]);
        let on_line = [12.5 + 50.0, 12.5 + 75.0, 0.0];
        assert_eq!(
            gn.displacement(&narrow, on_line),
            narrow.displacement(on_line)
        );
        // Inside, outside (where a line's factor is at the cut-off) and far outside the grid.
        for a in 0..60 {
            let x = [-40.0 + 6.1 * a as f64, 180.0 - 5.3 * a as f64, 2.0];
            let far = [x[0] * 3.0 - 100.0, 400.0 - x[1], 2.0];
            for (warp, f) in [(&w, &g), (&uneven, &gu)] {
                for p in [x, far] {
                    let (d, e) = (warp.displacement(p), f.displacement(warp, p));
                    for c in 0..3 {
                        assert!((d[c] - e[c]).abs() <= 1e-12, "{p:?}: {d:?} vs {e:?}");
                    }
                }
            }
        }
        let mut free = w.clone();
        free.sigmas[3] = 30.0;
        assert_eq!(GridFactors::of(&free), None);
        free = w.clone();
        for (n, c) in free.centers.iter_mut().enumerate() {
            c[0] += 0.001 * n as f64;
        }
        assert_eq!(GridFactors::of(&free), None);
        let nan = [f64::NAN, 10.0, 0.0];
        assert!(g.displacement(&w, nan).iter().all(|v| v.is_nan()));
        assert!(w.displacement(nan).iter().all(|v| v.is_nan()));
        free = w.clone();
        free.weights.pop();
        assert_eq!(GridFactors::of(&free), None);
    }
}
