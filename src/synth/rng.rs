//! Seeded random streams of the synthetic city.
//!
//! Where it sits: under every generator of [`crate::synth`] (scene, traversals, drift, SfM
//! sampling, masks), so it fixes the synthetic city that `citydiff eval` later scores
//! against; outside `synth` only tests use it.
//!
//! Every random choice of [`crate::synth`] draws from a [`SynthRng`] made from the run's seed,
//! a *purpose* tag (layout, traversal, drift, sampling of one epoch, masks) and an item index
//! (an object, a ground tile, a street). Each item has its own stream, so work can be split
//! over threads in any way and merged in a fixed order without changing a single output byte.
//! The generator is ChaCha8 (`rand_chacha`), whose stream is portable and value-stable; the
//! conversions to floats and the distributions below are written out here for the same reason.

use rand_chacha::rand_core::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What a stream is used for; part of its key, so that streams of different purposes are
/// independent even for the same item index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub(crate) enum Purpose {
    Layout = 1,
    Traverse = 2,
    Drift = 3,
    SampleBefore = 4,
    SampleAfter = 5,
    Masks = 6,
}

/// SplitMix64 finaliser: a bijective 64-bit mix.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A deterministic hash of a few integers to `[0, 1)`: cheap per-position noise (texture
/// patches) that needs no stream state.
pub(crate) fn hash_unit(key: u64, a: i64, b: i64, c: i64) -> f64 {
    let mut h = mix64(key);
    h = mix64(h ^ (a as u64));
    h = mix64(h ^ (b as u64).rotate_left(21));
    h = mix64(h ^ (c as u64).rotate_left(42));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// One random stream.
pub(crate) struct SynthRng(ChaCha8Rng);

impl SynthRng {
    /// The stream of `item` for `purpose` under `seed`.
    pub(crate) fn new(seed: u64, purpose: Purpose, item: u64) -> Self {
        let mut key = [0u8; 32];
        let mut h = mix64(seed ^ mix64(purpose as u64));
        for chunk in key.chunks_exact_mut(8) {
            h = mix64(h);
            chunk.copy_from_slice(&h.to_le_bytes());
        }
        let mut rng = ChaCha8Rng::from_seed(key);
        rng.set_stream(item);
        SynthRng(rng)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in `[0, 1)`, 53 bits.
    pub(crate) fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)` (`lo` when the range is empty).
    pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
        if hi > lo {
            lo + (hi - lo) * self.unit()
        } else {
            lo
        }
    }

    /// Uniform integer in `0..n` (0 when `n` is 0), without modulo bias.
    pub(crate) fn below(&mut self, n: u64) -> u64 {
        if n <= 1 {
            return 0;
        }
        let zone = u64::MAX - (u64::MAX % n);
        loop {
            let v = self.next_u64();
            if v < zone {
                return v % n;
            }
        }
    }

    /// True with probability `p`.
    pub(crate) fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    /// Standard normal (Box-Muller, one value per call).
    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.unit(); // (0, 1]
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Normal with standard deviation `sigma`, clipped to three sigmas so that every
    /// perturbation has a known bound.
    pub(crate) fn normal_clipped(&mut self, sigma: f64) -> f64 {
        sigma * self.normal().clamp(-3.0, 3.0)
    }

    /// Log-normal with the given median and log-space standard deviation.
    pub(crate) fn lognormal(&mut self, median: f64, sigma_log: f64) -> f64 {
        median * (sigma_log * self.normal()).exp()
    }

    /// A uniformly random unit vector on the sphere.
    pub(crate) fn unit_vector(&mut self) -> [f64; 3] {
        let z = self.range(-1.0, 1.0);
        let phi = self.range(0.0, std::f64::consts::TAU);
        let r = (1.0 - z * z).max(0.0).sqrt();
        [r * phi.cos(), r * phi.sin(), z]
    }

    /// Shuffles `v` in place (Fisher-Yates).
    pub(crate) fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i as u64 + 1) as usize;
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = {
            let mut r = SynthRng::new(7, Purpose::Layout, 3);
            (0..4).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = SynthRng::new(7, Purpose::Layout, 3);
            (0..4).map(|_| r.next_u64()).collect()
        };
        let c: Vec<u64> = {
            let mut r = SynthRng::new(7, Purpose::Layout, 4);
            (0..4).map(|_| r.next_u64()).collect()
        };
        let d: Vec<u64> = {
            let mut r = SynthRng::new(7, Purpose::Drift, 3);
            (0..4).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }

    #[test]
    fn distributions_have_the_right_moments() {
        let mut r = SynthRng::new(1, Purpose::Masks, 0);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
        let mut counts = [0u32; 5];
        for _ in 0..10_000 {
            counts[r.below(5) as usize] += 1;
        }
        assert!(
            counts.iter().all(|&c| (1800..2200).contains(&c)),
            "{counts:?}"
        );
        let u = r.unit_vector();
        assert!(((u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) - 1.0).abs() < 1e-12);
        assert!((0..1000).all(|_| r.normal_clipped(2.0).abs() <= 6.0));
    }
}
