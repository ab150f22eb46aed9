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
}
