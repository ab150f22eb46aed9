//! The paper's parameterisation of the warp and its `direct` baseline optimiser.
//!
//! Where it sits: [`super::register_tile`] takes every tile's basis grid from
//! [`WarpParams::grid`], whatever the optimiser, and runs [`optimise_direct`] for
//! `optimizer = "direct"`; the `pointnet` optimiser ([`super::pointnet`]) outputs the same θ.
//!
//! The network (and here the direct optimiser) outputs a raw vector θ of 6K numbers per
//! tile: centre offsets `o_k` (2K) from a uniform √K x √K grid over the tile, raw widths `s_k`
//! (K, through softplus) and weights `w_k` (3K, metres, no activation):
//! `c_k = g_k + h o_k`, `σ_k = h · softplus(s_k)`, with `h` the grid spacing in metres, so a
//! zero θ offset is the grid and `s_k = ln(e - 1)` gives `σ_k = h`. `direct` runs Adam on θ.

use super::adam::Adam;
use super::loss::{ChamferProblem, Matcher};
use super::warp::{RbfWarp, WarpGrad};
use std::time::Instant;

/// `softplus(s) = ln(1 + e^s)`, computed without overflow.
pub fn softplus(s: f64) -> f64 {
    if s > 30.0 {
        s
    } else {
        s.exp().ln_1p()
    }
}

fn sigmoid(s: f64) -> f64 {
    1.0 / (1.0 + (-s).exp())
}

/// Raw width that softplus maps to 1 (`ln(e - 1)`).
pub const UNIT_SIGMA_RAW: f64 = 0.541_324_854_612_918_1;

/// The grid and scale that map θ to an [`RbfWarp`].
#[derive(Debug, Clone, PartialEq)]
pub struct WarpParams {
    /// Uniform grid centres `g_k`, tile-local metres.
    pub grid: Vec<[f64; 2]>,
    /// Grid spacing `h`, metres.
    pub spacing_m: f64,
}

/// One point of an optimisation history (Fig. 8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistoryPoint {
    /// Step (or outer iteration) number, from 0.
    pub step: usize,
    /// Wall time since the optimiser started, seconds.
    pub wall_s: f64,
    /// Total loss at this step.
    pub loss: f64,
}

impl WarpParams {
    /// A `side x side` grid of cell centres over `[min, max]` (tile-local metres).
    pub fn grid(min: [f64; 2], max: [f64; 2], side: usize) -> Self {
        let side = side.max(1);
        let hx = (max[0] - min[0]) / side as f64;
        let hy = (max[1] - min[1]) / side as f64;
        let mut grid = Vec::with_capacity(side * side);
        for iy in 0..side {
            for ix in 0..side {
                grid.push([
                    min[0] + (ix as f64 + 0.5) * hx,
                    min[1] + (iy as f64 + 0.5) * hy,
                ]);
            }
        }
        WarpParams {
            grid,
            spacing_m: hx.max(hy).max(1e-3),
        }
    }

    /// K.
    pub fn len(&self) -> usize {
        self.grid.len()
    }

    pub fn is_empty(&self) -> bool {
        self.grid.is_empty()
    }

    /// θ of the zero warp on the grid with `σ = h`.
    pub fn zero_theta(&self) -> Vec<f64> {
        let k = self.len();
        let mut t = vec![0.0; 6 * k];
        for s in &mut t[2 * k..3 * k] {
            *s = UNIT_SIGMA_RAW;
        }
        t
    }

    /// The warp θ describes.
    pub fn to_warp(&self, theta: &[f64]) -> RbfWarp {
        let k = self.len();
        let h = self.spacing_m;
        RbfWarp {
            centers: (0..k)
                .map(|i| {
                    [
                        self.grid[i][0] + h * theta[2 * i],
                        self.grid[i][1] + h * theta[2 * i + 1],
                    ]
                })
                .collect(),
            sigmas: (0..k)
                .map(|i| (h * softplus(theta[2 * k + i])).max(1e-6))
                .collect(),
            weights: (0..k)
                .map(|i| {
                    [
                        theta[3 * k + 3 * i],
                        theta[3 * k + 3 * i + 1],
                        theta[3 * k + 3 * i + 2],
                    ]
                })
                .collect(),
        }
    }

    /// ∂L/∂θ from ∂L/∂(c, σ, W).
    pub fn grad_to_theta(&self, theta: &[f64], g: &WarpGrad) -> Vec<f64> {
        let k = self.len();
        let h = self.spacing_m;
        let mut out = vec![0.0; 6 * k];
        for i in 0..k {
            out[2 * i] = h * g.centers[i][0];
            out[2 * i + 1] = h * g.centers[i][1];
            out[2 * k + i] = h * sigmoid(theta[2 * k + i]) * g.sigmas[i];
            for d in 0..3 {
                out[3 * k + 3 * i + d] = g.weights[i][d];
            }
        }
        out
    }
}

/// The `direct` baseline: Adam on θ for `steps` steps from the zero warp. Returns the warp of
/// the last step and the loss history (one point per step, plus the final loss).
pub fn optimise_direct(
    prob: &ChamferProblem,
    params: &WarpParams,
    steps: usize,
    lr: f64,
) -> (RbfWarp, Vec<HistoryPoint>) {
    let start = Instant::now();
    let mut theta = params.zero_theta();
    let mut adam = Adam::new(theta.len(), lr);
    let mut hist = Vec::with_capacity(steps + 1);
    // Each step's searches start from the last step's match (the same loss, in fewer visits).
    let mut matcher = Matcher::default();
    for step in 0..steps {
        let warp = params.to_warp(&theta);
        let mut g = WarpGrad::zeros(params.len());
        let loss = prob
            .evaluate_matched(&warp, Some(&mut g), &mut matcher)
            .total();
        hist.push(HistoryPoint {
            step,
            wall_s: start.elapsed().as_secs_f64(),
            loss,
        });
        let gt = params.grad_to_theta(&theta, &g);
        adam.step(&mut theta, &gt);
    }
    let warp = params.to_warp(&theta);
    hist.push(HistoryPoint {
        step: steps,
        wall_s: start.elapsed().as_secs_f64(),
        loss: prob.evaluate_matched(&warp, None, &mut matcher).total(),
    });
    (warp, hist)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn theta_gradient_matches_finite_differences() {
        let p = WarpParams::grid([-10.0, -10.0], [10.0, 10.0], 2);
        let mut theta = p.zero_theta();
        for (i, t) in theta.iter_mut().enumerate() {
            *t += 0.05 * ((i as f64) * 1.7).sin();
        }
        // A smooth function of the warp: f = Σ_x g · T(x) at a few points.
        let xs = [[1.0, 2.0, 0.0], [-4.0, 3.0, 1.0], [6.0, -7.0, 2.0]];
        let gv = [0.4, -0.3, 0.9];
        let f = |th: &[f64]| {
            let w = p.to_warp(th);
            xs.iter()
                .map(|&x| {
                    let t = w.apply(x);
                    gv[0] * t[0] + gv[1] * t[1] + gv[2] * t[2]
                })
                .sum::<f64>()
        };
        let w = p.to_warp(&theta);
        let mut g = WarpGrad::zeros(4);
        for &x in &xs {
            w.accumulate_grad(x, gv, &mut g);
        }
        let gt = p.grad_to_theta(&theta, &g);
        let h = 1e-6;
        for i in 0..theta.len() {
            let (mut a, mut b) = (theta.clone(), theta.clone());
            a[i] += h;
            b[i] -= h;
            let fd = (f(&a) - f(&b)) / (2.0 * h);
            assert!(
                (fd - gt[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "theta[{i}]: {fd} vs {}",
                gt[i]
            );
        }
    }

    #[test]
    fn zero_theta_is_the_grid_with_unit_sigma() {
        let p = WarpParams::grid([0.0, 0.0], [60.0, 60.0], 3);
        let w = p.to_warp(&p.zero_theta());
        assert_eq!(w.centers[0], [10.0, 10.0]);
        assert!((w.sigmas[4] - 20.0).abs() < 1e-9);
        assert_eq!(w.displacement([5.0, 5.0, 0.0]), [0.0; 3]);
    }
}
