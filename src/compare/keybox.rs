//! Dense indices for integer grid keys over their bounding box: the part that the ground
//! classifier's cell grid ([`super::ground`]) and the voxel sets of the visibility checks
//! ([`super::visibility`]) share. Both keep their values in an array over the keys' box
//! where that box is small against the number of keys (a tile's) and fall back to hashing
//! where it would be mostly empty (a scattered cloud), so memory follows the input either
//! way. The arithmetic is checked: keys near `i64::MIN`/`MAX` (saturated from far or
//! infinite positions) fall outside the box, never wrap into it.

/// `x.floor() as i64`, the key of the unit cell that holds `x`, for every `x` (NaN gives 0,
/// values beyond the range saturate), without the library call that x86-64's baseline
/// instruction set (no SSE4.1 rounding) makes of `floor`: a truncation and a compare.
#[inline]
pub(crate) fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    // Truncation rounds a negative non-integer up; below -2^63 it saturates at the minimum.
    if (t as f64) > x {
        t.saturating_sub(1)
    } else {
        t
    }
}

/// The bounding box of some `N`-dimensional integer keys, indexed first axis fastest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct KeyBox<const N: usize> {
    lo: [i64; N],
    dims: [i64; N],
}

impl<const N: usize> KeyBox<N> {
    /// The box of `keys` when it holds at most `per_key` positions per key plus `floor`;
    /// `None` for no keys or a larger box.
    pub(crate) fn fitting(
        keys: impl IntoIterator<Item = [i64; N]>,
        per_key: u128,
        floor: u128,
    ) -> Option<Self> {
        let mut lo = [i64::MAX; N];
        let mut hi = [i64::MIN; N];
        let mut n: u128 = 0;
        for k in keys {
            for a in 0..N {
                lo[a] = lo[a].min(k[a]);
                hi[a] = hi[a].max(k[a]);
            }
            n += 1;
        }
        let dims: [i128; N] = std::array::from_fn(|a| i128::from(hi[a]) - i128::from(lo[a]) + 1);
        let len = dims.iter().try_fold(1u128, |v, &d| {
            u128::try_from(d).ok().and_then(|d| v.checked_mul(d))
        })?;
        (n > 0 && len <= per_key.saturating_mul(n).saturating_add(floor)).then(|| KeyBox {
            lo,
            dims: dims.map(|d| d as i64),
        })
    }

    /// Positions in the box.
    pub(crate) fn len(&self) -> usize {
        self.dims.iter().product::<i64>() as usize
    }

    /// The position of key `k`, `None` outside the box.
    #[inline]
    pub(crate) fn index(&self, k: &[i64; N]) -> Option<usize> {
        let mut i = 0i64;
        for a in (0..N).rev() {
            let d = k[a].checked_sub(self.lo[a])?;
            if !(0..self.dims[a]).contains(&d) {
                return None;
            }
            i = i * self.dims[a] + d;
        }
        Some(i as usize)
    }

    /// The key at position `i` (below [`len`](Self::len)).
    pub(crate) fn key(&self, mut i: usize) -> [i64; N] {
        std::array::from_fn(|a| {
            let d = self.dims[a] as usize;
            let k = self.lo[a] + (i % d) as i64;
            i /= d;
            k
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_i64_is_floor_as_i64() {
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            -1.0 - f64::EPSILON,
            1e-300,
            -1e-300,
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            9_007_199_254_740_993.0,
            -9_007_199_254_740_993.0,
            9.223_372_036_854_775e18,
            -9.223_372_036_854_775e18,
            9.3e18,
            -9.3e18,
            1e300,
            -1e300,
            f64::MAX,
            f64::MIN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        values.extend([i64::MIN as f64, i64::MAX as f64, -(2f64.powi(63)) - 4096.0]);
        let mut h = 7u64;
        for _ in 0..100_000 {
            h = h
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = f64::from_bits(h);
            values.push(x);
            values.push(((h >> 11) as f64 / (1u64 << 40) as f64 - 4096.0) * 3.7);
        }
        for x in values {
            assert_eq!(
                floor_i64(x),
                x.floor() as i64,
                "at {x:e} ({:#x})",
                x.to_bits()
            );
        }
    }

    #[test]
    fn indices_cover_the_box_once_and_refuse_the_rest() {
        let keys = [[-3i64, 7, 2], [4, 9, 2], [0, 8, 5]];
        let b = KeyBox::fitting(keys, 64, 0).expect("a small box");
        assert_eq!(b.len(), 8 * 3 * 4);
        let mut seen = vec![false; b.len()];
        for x in -3..=4 {
            for y in 7..=9 {
                for z in 2..=5 {
                    let i = b.index(&[x, y, z]).expect("inside");
                    assert!(!seen[i]);
                    seen[i] = true;
                    assert_eq!(b.key(i), [x, y, z]);
                }
            }
        }
        for k in [
            [-4, 8, 3],
            [5, 8, 3],
            [0, 6, 3],
            [0, 8, 6],
            [i64::MAX, 8, 3],
            [i64::MIN, 8, 3],
        ] {
            assert_eq!(b.index(&k), None, "{k:?}");
        }
        // First axis fastest.
        assert_eq!(b.index(&[-2, 7, 2]), Some(1));
        assert_eq!(KeyBox::fitting(keys, 1, 0), None);
        assert_eq!(KeyBox::<2>::fitting([], 64, 100), None);
        assert_eq!(
            KeyBox::fitting([[i64::MIN, 0], [i64::MAX, 0]], 64, 1 << 20),
            None
        );
    }
}
