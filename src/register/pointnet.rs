//! The paper's registration network (section IV-A): a PointNet reads the after tile's points and
//! outputs the warp parameters θ (6K numbers, see [`super::direct::WarpParams`]); its weights
//! are trained per tile with Adam (lr 5e-4) on the registration loss.
//!
//! Where it sits: [`super::register_tile`] runs [`optimise_pointnet`] for
//! `optimizer = "pointnet"` (the default), after the rigid pre-alignment ([`super::fast`]).
//!
//! Architecture (defaults, [`PointNetSizes::paper`]): a shared per-point MLP 3-64-128-512 with
//! ReLU after every layer, a max-pool over the points, then fully connected 512-256-6K (ReLU on
//! the hidden layer, none on the output). The output is added to the zero-warp θ, and the last
//! layer starts at zero, so training starts from the identity warp. The input is
//! [`INPUT_POINTS`] after points (a fixed stride subsample), centred on the tile and divided
//! by half its width. Forward and backward passes are written by hand on nalgebra's gemm (which
//! runs matrixmultiply's dgemm kernels; f64, so finite-difference checks are tight); the loss gradient ∂L/∂θ comes from
//! [`super::loss`].

use super::adam::Adam;
use super::direct::{HistoryPoint, WarpParams};
use super::loss::{ChamferProblem, Matcher};
use super::warp::WarpGrad;
use std::time::Instant;

/// Points the network reads per tile.
pub const INPUT_POINTS: usize = 1024;

/// Layer widths.
#[derive(Debug, Clone, PartialEq)]
pub struct PointNetSizes {
    /// Per-point MLP widths, starting with the input (3).
    pub point: Vec<usize>,
    /// Fully connected widths after the max-pool (the first equals `point`'s last), ending with
    /// the output (6K).
    pub fc: Vec<usize>,
}

impl PointNetSizes {
    /// 3-64-128-512, max-pool, 512-256-6K.
    pub fn paper(k: usize) -> Self {
        PointNetSizes {
            point: vec![3, 64, 128, 512],
            fc: vec![512, 256, 6 * k],
        }
    }
}

/// One dense layer `Y = X W + b` (W is `inp x out`, row major).
#[derive(Debug, Clone)]
struct Linear {
    inp: usize,
    out: usize,
    /// `inp * out` weights then `out` biases.
    offset: usize,
}

/// `C (m x n) = A (m x k) · B (k x n)` (+ C when `acc`), all row major; `ta`/`tb`: the slice
/// holds the operand transposed. Runs on nalgebra's gemm (matrixmultiply's kernels for large
/// sizes, without `unsafe` here): a row-major `r x c` slice is the column-major `c x r`
/// transpose, so `Cᵀ = Bᵀ Aᵀ` is computed in nalgebra's layout. A transposed operand is
/// copied into `tmp` (column major), whose buffers a training step reuses.
#[allow(clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f64],
    ta: bool,
    b: &[f64],
    tb: bool,
    c: &mut [f64],
    acc: bool,
    tmp: &mut [Vec<f64>; 2],
) {
    use nalgebra::{DMatrixView, DMatrixViewMut};
    let beta = if acc { 1.0 } else { 0.0 };
    let mut cv = DMatrixViewMut::from_slice(&mut c[..m * n], n, m);
    let [tl, tr] = tmp;
    // Bᵀ (n x k) and Aᵀ (k x m) in column-major: the slice itself, or its transpose.
    let l = operand(&b[..k * n], n, k, tb, tl);
    let r = operand(&a[..m * k], k, m, ta, tr);
    cv.gemm(
        1.0,
        &DMatrixView::from_slice(l, n, k),
        &DMatrixView::from_slice(r, k, m),
        beta,
    );
}

/// The column-major `rows x cols` operand of a row-major slice: the slice itself (a row-major
/// `cols x rows` matrix is that operand), or, with `held` (the slice holds the operand row
/// major), the operand copied column by column into `buf`.
fn operand<'a>(
    s: &'a [f64],
    rows: usize,
    cols: usize,
    held: bool,
    buf: &'a mut Vec<f64>,
) -> &'a [f64] {
    if !held {
        return s;
    }
    buf.clear();
    buf.extend((0..cols).flat_map(|j| (0..rows).map(move |i| s[i * cols + j])));
    buf
}

/// A PointNet with its weights in one flat vector (for Adam).
#[derive(Debug, Clone)]
pub struct PointNet {
    pub sizes: PointNetSizes,
    point: Vec<Linear>,
    fc: Vec<Linear>,
    /// All weights and biases.
    pub params: Vec<f64>,
}

/// Activations kept by the forward pass for the backward pass. Every training step refills the
/// same tape ([`PointNet::forward_into`]), so a tile's steps allocate its buffers once.
#[derive(Default)]
struct Tape {
    /// Per-point activations, layer by layer (`n x width`, after ReLU), starting with the input.
    point_acts: Vec<Vec<f64>>,
    /// Argmax row of each pooled channel.
    argmax: Vec<usize>,
    /// FC activations, starting with the pooled vector (the last is the output).
    fc_acts: Vec<Vec<f64>>,
}

/// The backward pass's buffers, reused by every step of a tile ([`PointNet::backward_into`]):
/// allocating and freeing megabytes per step took about 0.4 of a step's time, most of it the
/// kernel's, as the binary's allocator hands freed pages back at once (see `main.rs`).
#[derive(Default)]
struct Scratch {
    /// Two gradients swapped layer by layer: a layer's output's and its input's (in the
    /// fully connected part `dy` holds the output's, in the per-point part `dx`).
    dy: Vec<f64>,
    dx: Vec<f64>,
    /// The argmax rows (sorted, distinct) and their activations, gathered per layer.
    rows: Vec<usize>,
    x: Vec<f64>,
    y: Vec<f64>,
    /// [`gemm`]'s transposed operands.
    transposed: [Vec<f64>; 2],
}

impl PointNet {
    /// He-initialised weights from a fixed seed; the output layer starts at zero.
    pub fn new(sizes: PointNetSizes, seed: u64) -> Self {
        let mut off = 0;
        let mut mk = |w: &[usize]| {
            w.windows(2)
                .map(|p| {
                    let l = Linear {
                        inp: p[0],
                        out: p[1],
                        offset: off,
                    };
                    off += p[0] * p[1] + p[1];
                    l
                })
                .collect::<Vec<_>>()
        };
        let point = mk(&sizes.point);
        let fc = mk(&sizes.fc);
        let mut params = vec![0.0; off];
        let mut s = seed ^ 0x9E37_79B9_7F4A_7C15;
        let mut uni = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
        };
        let last = fc.len().saturating_sub(1);
        for (i, l) in point.iter().chain(fc.iter()).enumerate() {
            let is_out = i == point.len() + last;
            let scale = if is_out {
                0.0
            } else {
                (6.0 / l.inp as f64).sqrt()
            };
            for v in &mut params[l.offset..l.offset + l.inp * l.out] {
                *v = uni() * scale;
            }
        }
        PointNet {
            sizes,
            point,
            fc,
            params,
        }
    }

    /// `y = x W + b` of layer `l` over `rows` rows (then ReLU), into `y`.
    fn dense_into(&self, l: &Linear, x: &[f64], rows: usize, relu: bool, y: &mut Vec<f64>) {
        let w = &self.params[l.offset..l.offset + l.inp * l.out];
        let b = &self.params[l.offset + l.inp * l.out..l.offset + l.inp * l.out + l.out];
        y.clear();
        for _ in 0..rows {
            y.extend_from_slice(b);
        }
        let mut none = Default::default();
        gemm(rows, l.inp, l.out, x, false, w, false, y, true, &mut none);
        if relu {
            for v in y.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }

    /// The forward pass over `input`, into a new tape.
    fn forward_tape(&self, input: &[[f64; 3]]) -> Tape {
        let mut tape = Tape::default();
        self.forward_into(input, &mut tape);
        tape
    }

    /// The forward pass over `input`, its activations written into `tape`.
    fn forward_into(&self, input: &[[f64; 3]], tape: &mut Tape) {
        let n = input.len();
        let Tape {
            point_acts: acts,
            argmax,
            fc_acts,
        } = tape;
        acts.resize_with(self.point.len() + 1, Vec::new);
        acts[0].clear();
        acts[0].extend(input.iter().flat_map(|p| p.iter().copied()));
        for (i, l) in self.point.iter().enumerate() {
            let (done, next) = acts.split_at_mut(i + 1);
            self.dense_into(l, &done[i], n, true, &mut next[0]);
        }
        let c = self.sizes.point.last().copied().unwrap_or(0);
        let h = acts.last().map(Vec::as_slice).unwrap_or(&[]);
        fc_acts.resize_with(self.fc.len() + 1, Vec::new);
        let pooled = &mut fc_acts[0];
        pooled.clear();
        pooled.resize(c, f64::NEG_INFINITY);
        argmax.clear();
        argmax.resize(c, 0);
        for r in 0..n {
            for j in 0..c {
                if h[r * c + j] > pooled[j] {
                    pooled[j] = h[r * c + j];
                    argmax[j] = r;
                }
            }
        }
        let last = self.fc.len().saturating_sub(1);
        for (i, l) in self.fc.iter().enumerate() {
            let (done, next) = fc_acts.split_at_mut(i + 1);
            self.dense_into(l, &done[i], 1, i != last, &mut next[0]);
        }
    }

    /// The network output for `input` (normalised points).
    pub fn forward(&self, input: &[[f64; 3]]) -> Vec<f64> {
        self.forward_tape(input).fc_acts.pop().unwrap_or_default()
    }

    #[cfg(test)]
    fn backward(&self, tape: &Tape, dout: &[f64]) -> Vec<f64> {
        let mut grad = Vec::new();
        self.backward_into(tape, dout, &mut grad, &mut Scratch::default());
        grad
    }

    /// ∂L/∂params into `grad` given ∂L/∂output, by back-propagation through the tape.
    fn backward_into(&self, tape: &Tape, dout: &[f64], grad: &mut Vec<f64>, s: &mut Scratch) {
        let Scratch {
            dy,
            dx,
            rows,
            x: xs,
            y: ys,
            transposed: tmp,
        } = s;
        grad.clear();
        grad.resize(self.params.len(), 0.0);
        let n = tape.point_acts[0].len() / 3;
        dy.clear();
        dy.extend_from_slice(dout);
        for i in (0..self.fc.len()).rev() {
            let l = &self.fc[i];
            let x = &tape.fc_acts[i];
            // dW = xᵀ dy, db = dy, dx = dy Wᵀ (then the previous ReLU's mask).
            gemm(
                l.inp,
                1,
                l.out,
                x,
                true,
                dy,
                false,
                &mut grad[l.offset..l.offset + l.inp * l.out],
                false,
                tmp,
            );
            grad[l.offset + l.inp * l.out..l.offset + l.inp * l.out + l.out].copy_from_slice(dy);
            let w = &self.params[l.offset..l.offset + l.inp * l.out];
            dx.clear();
            dx.resize(l.inp, 0.0);
            gemm(1, l.out, l.inp, dy, false, w, true, dx, false, tmp);
            if i > 0 {
                for (d, a) in dx.iter_mut().zip(x) {
                    if *a <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
            std::mem::swap(dy, dx);
        }
        // Max-pool: the pooled gradient goes to the argmax row of each channel (pooled values
        // are ReLU outputs), so only those rows carry a gradient through the per-point MLP:
        // the backward pass runs on them alone (exact; a few hundred rows instead of n).
        let c = self.sizes.point.last().copied().unwrap_or(0);
        rows.clear();
        rows.extend_from_slice(&tape.argmax);
        rows.sort_unstable();
        rows.dedup();
        let m = rows.len();
        let compact = |r: usize| rows.binary_search(&r).unwrap_or(0);
        // From here on `dx` is the gradient of the current layer's output (dh), `dy` its input's.
        let dh = dx;
        dh.clear();
        dh.resize(m * c, 0.0);
        for j in 0..c {
            dh[compact(tape.argmax[j]) * c + j] += dy[j];
        }
        let gather = |acts: &[f64], width: usize, out: &mut Vec<f64>| {
            out.clear();
            for &r in rows.iter() {
                out.extend_from_slice(&acts[r * width..(r + 1) * width]);
            }
        };
        debug_assert!(rows.last().is_none_or(|&r| r < n));
        for i in (0..self.point.len()).rev() {
            let l = &self.point[i];
            gather(&tape.point_acts[i + 1], l.out, ys);
            for (d, a) in dh.iter_mut().zip(ys.iter()) {
                if *a <= 0.0 {
                    *d = 0.0;
                }
            }
            gather(&tape.point_acts[i], l.inp, xs);
            gemm(
                l.inp,
                m,
                l.out,
                xs,
                true,
                dh,
                false,
                &mut grad[l.offset..l.offset + l.inp * l.out],
                false,
                tmp,
            );
            let gb = &mut grad[l.offset + l.inp * l.out..l.offset + l.inp * l.out + l.out];
            for r in 0..m {
                for j in 0..l.out {
                    gb[j] += dh[r * l.out + j];
                }
            }
            if i > 0 {
                let w = &self.params[l.offset..l.offset + l.inp * l.out];
                dy.clear();
                dy.resize(m * l.inp, 0.0);
                gemm(m, l.out, l.inp, dh, false, w, true, dy, false, tmp);
                std::mem::swap(dh, dy);
            }
        }
    }
}

/// Normalised network input: a stride subsample of the after points, centred on the tile
/// centre (z on the mean) and divided by half the tile width.
pub fn network_input(after: &[[f64; 3]], center: [f64; 2], half_width_m: f64) -> Vec<[f64; 3]> {
    let step = after.len().div_ceil(INPUT_POINTS).max(1);
    let zm = after.iter().map(|p| p[2]).sum::<f64>() / after.len().max(1) as f64;
    let s = 1.0 / half_width_m.max(1e-6);
    after
        .iter()
        .step_by(step)
        .map(|p| {
            [
                (p[0] - center[0]) * s,
                (p[1] - center[1]) * s,
                (p[2] - zm) * s,
            ]
        })
        .collect()
}

/// Trains a fresh network on one tile for `steps` Adam steps; returns the warp of the last
/// step and the loss history.
pub fn optimise_pointnet(
    prob: &ChamferProblem,
    params: &WarpParams,
    steps: usize,
    lr: f64,
    center: [f64; 2],
    half_width_m: f64,
) -> (super::warp::RbfWarp, Vec<HistoryPoint>) {
    let start = Instant::now();
    let input = network_input(&prob.after, center, half_width_m);
    let mut net = PointNet::new(PointNetSizes::paper(params.len()), 1);
    let theta0 = params.zero_theta();
    let mut adam = Adam::new(net.params.len(), lr);
    let mut hist = Vec::with_capacity(steps + 1);
    let theta_of =
        |out: &[f64]| -> Vec<f64> { theta0.iter().zip(out).map(|(a, b)| a + b).collect() };
    let (mut tape, mut scratch, mut gw) = (Tape::default(), Scratch::default(), Vec::new());
    // Each step's searches start from the last step's match (the same loss, in fewer visits).
    let mut matcher = Matcher::default();
    for step in 0..steps {
        net.forward_into(&input, &mut tape);
        let theta = theta_of(tape.fc_acts.last().map(|v| v.as_slice()).unwrap_or(&[]));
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
        let dtheta = params.grad_to_theta(&theta, &g);
        net.backward_into(&tape, &dtheta, &mut gw, &mut scratch);
        adam.step(&mut net.params, &gw);
    }
    let warp = params.to_warp(&theta_of(&net.forward(&input)));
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
    fn backward_matches_finite_differences() {
        let sizes = PointNetSizes {
            point: vec![3, 5, 4],
            fc: vec![4, 6, 3],
        };
        let mut net = PointNet::new(sizes, 3);
        // Non-zero output layer so every path carries gradient.
        let n = net.params.len();
        for (i, p) in net.params.iter_mut().enumerate() {
            *p += 0.1 * ((i as f64) * 0.77).sin();
        }
        let input: Vec<[f64; 3]> = (0..7)
            .map(|i| {
                let t = i as f64;
                [(t * 1.3).sin(), (t * 0.7).cos(), 0.3 * t - 1.0]
            })
            .collect();
        let gout = [0.7, -1.1, 0.4];
        let f = |net: &PointNet| {
            net.forward(&input)
                .iter()
                .zip(&gout)
                .map(|(a, b)| a * b)
                .sum::<f64>()
        };
        let tape = net.forward_tape(&input);
        let g = net.backward(&tape, &gout);
        let h = 1e-6;
        let mut checked = 0;
        for i in 0..n {
            let mut a = net.clone();
            a.params[i] += h;
            let mut b = net.clone();
            b.params[i] -= h;
            let fd = (f(&a) - f(&b)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "param {i}: fd {fd} analytic {}",
                g[i]
            );
            checked += (g[i] != 0.0) as usize;
        }
        assert!(
            checked > n / 3,
            "too few non-zero gradients: {checked} of {n}"
        );
    }

    /// Every transposition `gemm` is asked for gives the plain product, and with `acc` adds it.
    #[test]
    fn gemm_gives_the_product_for_every_transposition() {
        let mut tmp = Default::default();
        for (m, k, n) in [(1, 4, 6), (7, 3, 5), (8, 9, 10), (1, 40, 20), (30, 12, 16)] {
            for (ta, tb, acc) in [
                (false, false, false),
                (true, false, true),
                (false, true, false),
            ] {
                let a: Vec<f64> = (0..m * k).map(|i| (i as f64 * 0.37).sin()).collect();
                let b: Vec<f64> = (0..k * n).map(|i| (i as f64 * 0.91).cos()).collect();
                let mut c = vec![0.5; m * n];
                gemm(m, k, n, &a, ta, &b, tb, &mut c, acc, &mut tmp);
                for i in 0..m {
                    for j in 0..n {
                        let dot: f64 = (0..k)
                            .map(|q| {
                                let av = if ta { a[q * m + i] } else { a[i * k + q] };
                                let bv = if tb { b[j * k + q] } else { b[q * n + j] };
                                av * bv
                            })
                            .sum();
                        let want = dot + if acc { 0.5 } else { 0.0 };
                        let got = c[i * n + j];
                        assert!(
                            (got - want).abs() < 1e-12,
                            "{m}x{k}x{n} {ta} {tb}: {got} {want}"
                        );
                    }
                }
            }
        }
    }

    /// A tape and scratch refilled by a second pass (other weights, another input size) give
    /// the bits of a fresh pass.
    #[test]
    fn a_refilled_tape_and_scratch_give_a_fresh_pass() {
        let sizes = PointNetSizes {
            point: vec![3, 6, 5],
            fc: vec![5, 4, 3],
        };
        let input = |n: usize, s: f64| -> Vec<[f64; 3]> {
            (0..n)
                .map(|i| {
                    let t = i as f64 * s;
                    [t.sin(), (0.7 * t).cos(), 0.2 * t - 1.0]
                })
                .collect()
        };
        let mut net = PointNet::new(sizes, 5);
        for (i, p) in net.params.iter_mut().enumerate() {
            *p += 0.1 * ((i as f64) * 0.53).cos();
        }
        let (mut tape, mut scratch, mut grad) = (Tape::default(), Scratch::default(), Vec::new());
        net.forward_into(&input(9, 1.3), &mut tape);
        net.backward_into(&tape, &[0.7, -1.1, 0.4], &mut grad, &mut scratch);
        for p in net.params.iter_mut() {
            *p *= -0.8;
        }
        let second = input(5, 0.9);
        let dout = [-0.3, 0.5, 1.2];
        net.forward_into(&second, &mut tape);
        net.backward_into(&tape, &dout, &mut grad, &mut scratch);
        let fresh = net.forward_tape(&second);
        assert_eq!(tape.fc_acts, fresh.fc_acts);
        assert_eq!(tape.point_acts, fresh.point_acts);
        assert_eq!(tape.argmax, fresh.argmax);
        assert_eq!(grad, net.backward(&fresh, &dout));
        assert!(grad.iter().any(|g| *g != 0.0));
    }

    #[test]
    fn output_starts_at_zero() {
        let net = PointNet::new(PointNetSizes::paper(4), 1);
        let out = net.forward(&[[0.1, 0.2, 0.3], [-0.5, 0.4, 0.0]]);
        assert_eq!(out.len(), 24);
        assert!(out.iter().all(|v| *v == 0.0));
    }
}
