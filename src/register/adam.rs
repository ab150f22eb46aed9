//! Adam (Kingma & Ba) on a flat parameter vector: the optimiser of the paper's `pointnet` and
//! `direct` registration (Table I: learning rate 5e-4, default betas).
//!
//! Where it sits: inside [`super::register_tile`], [`super::direct::optimise_direct`] steps θ
//! with it and [`super::pointnet::optimise_pointnet`] the network's weights.

/// Adam state for `n` parameters.
#[derive(Debug, Clone)]
pub struct Adam {
    /// Learning rate (step size in parameter units).
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    /// Adam with the usual betas (0.9, 0.999) and eps 1e-8.
    pub fn new(n: usize, lr: f64) -> Self {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// One step: `theta -= lr · m̂ / (√v̂ + eps)`.
    pub fn step(&mut self, theta: &mut [f64], grad: &[f64]) {
        self.t += 1;
        let b1t = 1.0 - self.beta1.powi(self.t);
        let b2t = 1.0 - self.beta2.powi(self.t);
        for i in 0..theta.len().min(grad.len()).min(self.m.len()) {
            let g = grad[i];
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * g;
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * g * g;
            let mh = self.m[i] / b1t;
            let vh = self.v[i] / b2t;
            theta[i] -= self.lr * mh / (vh.sqrt() + self.eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimises_a_quadratic() {
        let mut th = vec![3.0, -2.0];
        let mut a = Adam::new(2, 0.05);
        for _ in 0..2000 {
            let g = vec![2.0 * (th[0] - 1.0), 20.0 * (th[1] + 0.5)];
            a.step(&mut th, &g);
        }
        assert!(
            (th[0] - 1.0).abs() < 1e-3 && (th[1] + 0.5).abs() < 1e-3,
            "{th:?}"
        );
    }

    #[test]
    fn first_step_moves_by_the_learning_rate() {
        let mut th = vec![0.0];
        let mut a = Adam::new(1, 5e-4);
        a.step(&mut th, &[123.0]);
        assert!((th[0] + 5e-4).abs() < 1e-9);
    }
}
