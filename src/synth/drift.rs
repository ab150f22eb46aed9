//! The true misalignment of the after traversal: a [`DriftField`].
//!
//! SfM from GNSS/INS-initialised poses leaves a second reconstruction offset and smoothly
//! deformed against the first (the paper's section IV-A). The generator moves the after epoch,
//! points and cameras together, by a field of that shape, and writes it to
//! `truth/drift.json`; `eval` reads it back with [`DriftField::load`] to score a registration
//! against it. The field is a global offset, a sum of Gaussian bumps in the xy plane (the
//! kernel of the paper's RBF warp, `g(t) = exp(-t^2 / sigma^2)`) and a planar z tilt:
//!
//! `after = true + offset + sum_k a_k exp(-|xy - c_k|^2 / sigma_k^2) + (0, 0, g . (xy - o))`
//!
//! All positions are world coordinates (the output CRS, metres).
//!
//! ```
//! use citydiff::synth::{DriftBump, DriftField};
//! let field = DriftField {
//!     offset_m: [1.0, 0.0, 0.0],
//!     bumps: vec![DriftBump { center: [100.0, 0.0], sigma_m: 50.0, amplitude_m: [0.0, 2.0, 0.0] }],
//!     z_tilt: [0.0, 0.0],
//!     z_tilt_origin: [0.0, 0.0],
//! };
//! let d = field.displacement([100.0, 0.0, 5.0]);
//! assert_eq!(d, [1.0, 2.0, 0.0]);
//! let back = field.undo([101.0, 2.0, 5.0]);
//! assert!((back[0] - 100.0).abs() < 1e-6 && back[1].abs() < 1e-6);
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::rng::{Purpose, SynthRng};
use super::{SynthError, SynthParams};

/// One Gaussian bump of a [`DriftField`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftBump {
    /// Centre in world xy, metres.
    pub center: [f64; 2],
    /// Width `sigma` of `exp(-t^2 / sigma^2)`, metres (the bump spans about `2 sigma`).
    pub sigma_m: f64,
    /// Displacement at the centre, metres.
    pub amplitude_m: [f64; 3],
}

/// The displacement of the after epoch: `after = true + displacement(true)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftField {
    /// Global (GNSS) offset, metres.
    pub offset_m: [f64; 3],
    /// Smooth non-rigid part.
    pub bumps: Vec<DriftBump>,
    /// z drift gradient `[dz/dx, dz/dy]`, metres per metre, about [`DriftField::z_tilt_origin`].
    #[serde(default)]
    pub z_tilt: [f64; 2],
    /// World xy where the z tilt is zero, metres.
    #[serde(default)]
    pub z_tilt_origin: [f64; 2],
}

/// Fixed-point iterations of [`DriftField::undo`]; the field's gradient is a few percent,
/// so each iteration gains about two digits.
const UNDO_ITERATIONS: usize = 30;

impl DriftField {
    /// No misalignment at all.
    pub fn zero() -> Self {
        DriftField {
            offset_m: [0.0; 3],
            bumps: Vec::new(),
            z_tilt: [0.0; 2],
            z_tilt_origin: [0.0; 2],
        }
    }

    /// The displacement at a true world position, metres.
    pub fn displacement(&self, true_xyz: [f64; 3]) -> [f64; 3] {
        let [x, y, _] = true_xyz;
        let mut d = self.offset_m;
        for b in &self.bumps {
            let w = bump_weight(b, x, y);
            for (dk, ak) in d.iter_mut().zip(b.amplitude_m) {
                *dk += w * ak;
            }
        }
        d[2] += self.z_tilt[0] * (x - self.z_tilt_origin[0])
            + self.z_tilt[1] * (y - self.z_tilt_origin[1]);
        d
    }

    /// The after-epoch position of a true world position: `p + displacement(p)`.
    pub fn apply(&self, true_xyz: [f64; 3]) -> [f64; 3] {
        let d = self.displacement(true_xyz);
        [true_xyz[0] + d[0], true_xyz[1] + d[1], true_xyz[2] + d[2]]
    }

    /// The true position of an after-epoch position: the inverse of [`apply`](Self::apply),
    /// by fixed-point iteration.
    pub fn undo(&self, after_xyz: [f64; 3]) -> [f64; 3] {
        let mut p = after_xyz;
        for _ in 0..UNDO_ITERATIONS {
            let d = self.displacement(p);
            p = [
                after_xyz[0] - d[0],
                after_xyz[1] - d[1],
                after_xyz[2] - d[2],
            ];
        }
        p
    }

    /// The local rotation of the field at a true position, as a small rotation vector
    /// (radians): half its curl. The generator turns the after cameras by it, so that a camera
    /// and the points around it move nearly rigidly, as in a drifted reconstruction.
    pub fn rotation_at(&self, true_xyz: [f64; 3]) -> [f64; 3] {
        let [x, y, _] = true_xyz;
        // Partial derivatives of (dx, dy, dz) along x and y; the field does not vary with z.
        let mut ddx = [0.0f64; 3];
        let mut ddy = [0.0f64; 3];
        for b in &self.bumps {
            let w = bump_weight(b, x, y);
            let s2 = b.sigma_m * b.sigma_m;
            let gx = -2.0 * (x - b.center[0]) / s2 * w;
            let gy = -2.0 * (y - b.center[1]) / s2 * w;
            for k in 0..3 {
                ddx[k] += gx * b.amplitude_m[k];
                ddy[k] += gy * b.amplitude_m[k];
            }
        }
        ddx[2] += self.z_tilt[0];
        ddy[2] += self.z_tilt[1];
        // curl = (d dz/dy, -d dz/dx, d dy/dx - d dx/dy)
        [0.5 * ddy[2], -0.5 * ddx[2], 0.5 * (ddx[1] - ddy[0])]
    }

    /// The largest displacement length over the given positions, metres.
    pub fn max_displacement_m(&self, positions: impl IntoIterator<Item = [f64; 3]>) -> f64 {
        positions
            .into_iter()
            .map(|p| {
                let d = self.displacement(p);
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
            })
            .fold(0.0, f64::max)
    }

    /// Reads `drift.json` as written by `citydiff synth`.
    pub fn load(path: &Path) -> Result<Self, SynthError> {
        const MAX_BYTES: u64 = 64 << 20;
        let len = std::fs::metadata(path)
            .map_err(|source| SynthError::Read {
                path: path.into(),
                source,
            })?
            .len();
        if len > MAX_BYTES {
            return Err(SynthError::BadFile {
                path: path.into(),
                msg: format!("drift field of {len} bytes is larger than {MAX_BYTES}"),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| SynthError::Read {
            path: path.into(),
            source,
        })?;
        let field: DriftField = serde_json::from_str(&text).map_err(|source| SynthError::Json {
            path: path.into(),
            source,
        })?;
        field.validate().map_err(|msg| SynthError::BadFile {
            path: path.into(),
            msg,
        })?;
        Ok(field)
    }

    /// Checks that every number is finite and every sigma positive.
    fn validate(&self) -> Result<(), String> {
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !finite(&self.offset_m) || !finite(&self.z_tilt) || !finite(&self.z_tilt_origin) {
            return Err("non-finite offset or z tilt".into());
        }
        for (i, b) in self.bumps.iter().enumerate() {
            if !finite(&b.center) || !finite(&b.amplitude_m) {
                return Err(format!("bump {i}: non-finite centre or amplitude"));
            }
            if !(b.sigma_m.is_finite() && b.sigma_m > 0.0) {
                return Err(format!(
                    "bump {i}: sigma_m must be positive, got {}",
                    b.sigma_m
                ));
            }
        }
        Ok(())
    }

    /// Draws the field for a city spanning `extent_min..extent_max` (world xy) under `params`.
    pub(crate) fn sample(params: &SynthParams, extent_min: [f64; 2], extent_max: [f64; 2]) -> Self {
        let scale = params.drift_scale;
        let center = [
            0.5 * (extent_min[0] + extent_max[0]),
            0.5 * (extent_min[1] + extent_max[1]),
        ];
        let mut rng = SynthRng::new(params.seed, Purpose::Drift, 0);
        // Draw everything whatever the scale, so that the scale only scales.
        let off_len = rng.range(params.offset_m[0], params.offset_m[1]);
        let off_dir = rng.range(0.0, std::f64::consts::TAU);
        let off_z = rng.range(-1.0, 1.0) * params.z_drift_m;
        let area_km2 = (extent_max[0] - extent_min[0]) * (extent_max[1] - extent_min[1]) / 1e6;
        let count = params
            .bump_count
            .unwrap_or_else(|| (area_km2 * BUMPS_PER_KM2).round().max(MIN_BUMPS) as u32);
        let mut bumps = Vec::with_capacity(count as usize);
        for _ in 0..count {
            let cx = rng.range(extent_min[0], extent_max[0]);
            let cy = rng.range(extent_min[1], extent_max[1]);
            let sigma = rng.range(params.bump_sigma_m[0], params.bump_sigma_m[1]);
            let amp = rng.range(params.bump_amplitude_m[0], params.bump_amplitude_m[1]);
            let dir = rng.range(0.0, std::f64::consts::TAU);
            let az = rng.range(-1.0, 1.0) * params.z_drift_m * 0.5;
            bumps.push(DriftBump {
                center: [cx, cy],
                sigma_m: sigma,
                amplitude_m: [scale * amp * dir.cos(), scale * amp * dir.sin(), scale * az],
            });
        }
        // A tilt that reaches about `z_drift_m` over one kilometre.
        let tilt_dir = rng.range(0.0, std::f64::consts::TAU);
        let tilt = rng.range(0.0, 1.0) * params.z_drift_m / 1000.0;
        if scale == 0.0 {
            return DriftField {
                z_tilt_origin: center,
                ..DriftField::zero()
            };
        }
        DriftField {
            offset_m: [
                scale * off_len * off_dir.cos(),
                scale * off_len * off_dir.sin(),
                scale * off_z,
            ],
            bumps,
            z_tilt: [scale * tilt * tilt_dir.cos(), scale * tilt * tilt_dir.sin()],
            z_tilt_origin: center,
        }
    }
}

/// Bumps per square kilometre when [`SynthParams::bump_count`] is not given.
const BUMPS_PER_KM2: f64 = 10.0;
/// At least this many bumps when the count is automatic.
const MIN_BUMPS: f64 = 3.0;

fn bump_weight(b: &DriftBump, x: f64, y: f64) -> f64 {
    let dx = x - b.center[0];
    let dy = y - b.center[1];
    (-(dx * dx + dy * dy) / (b.sigma_m * b.sigma_m)).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field() -> DriftField {
        DriftField {
            offset_m: [0.8, -0.5, 0.1],
            bumps: vec![
                DriftBump {
                    center: [370_100.0, 143_050.0],
                    sigma_m: 80.0,
                    amplitude_m: [1.5, -2.0, 0.2],
                },
                DriftBump {
                    center: [370_300.0, 143_200.0],
                    sigma_m: 120.0,
                    amplitude_m: [-1.0, 0.5, 0.0],
                },
            ],
            z_tilt: [3e-4, -2e-4],
            z_tilt_origin: [370_200.0, 143_100.0],
        }
    }

    #[test]
    fn displacement_is_offset_plus_bumps_plus_tilt() {
        let f = field();
        let p = [370_100.0, 143_050.0, 20.0];
        let d = f.displacement(p);
        let w2 = (-((200.0f64).powi(2) + 150.0f64.powi(2)) / 120.0f64.powi(2)).exp();
        assert!((d[0] - (0.8 + 1.5 - w2)).abs() < 1e-12);
        assert!((d[1] - (-0.5 - 2.0 + 0.5 * w2)).abs() < 1e-12);
        let tilt = 3e-4 * -100.0 + -2e-4 * -50.0;
        assert!((d[2] - (0.1 + 0.2 + tilt)).abs() < 1e-12);
    }

    #[test]
    fn undo_inverts_the_displacement() {
        let f = field();
        for p in [[370_000.0, 143_000.0, 5.0], [370_150.0, 143_120.0, 60.0]] {
            let d = f.displacement(p);
            let a = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
            let back = f.undo(a);
            for k in 0..3 {
                assert!((back[k] - p[k]).abs() < 1e-9, "{back:?} vs {p:?}");
            }
        }
    }

    #[test]
    fn rotation_matches_finite_differences() {
        let f = field();
        let p = [370_140.0, 143_020.0, 0.0];
        let h = 0.01;
        let dd = |dx: f64, dy: f64| f.displacement([p[0] + dx, p[1] + dy, 0.0]);
        let (xp, xm, yp, ym) = (dd(h, 0.0), dd(-h, 0.0), dd(0.0, h), dd(0.0, -h));
        let dx_dy = (yp[0] - ym[0]) / (2.0 * h);
        let dy_dx = (xp[1] - xm[1]) / (2.0 * h);
        let dz_dx = (xp[2] - xm[2]) / (2.0 * h);
        let dz_dy = (yp[2] - ym[2]) / (2.0 * h);
        let w = f.rotation_at(p);
        assert!((w[0] - 0.5 * dz_dy).abs() < 1e-8);
        assert!((w[1] + 0.5 * dz_dx).abs() < 1e-8);
        assert!((w[2] - 0.5 * (dy_dx - dx_dy)).abs() < 1e-8);
    }

    #[test]
    fn load_round_trip_and_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drift.json");
        let f = field();
        std::fs::write(&path, serde_json::to_string_pretty(&f).unwrap()).unwrap();
        assert_eq!(DriftField::load(&path).unwrap(), f);

        std::fs::write(&path, "{\"offset_m\":[1,2]}").unwrap();
        let e = DriftField::load(&path).unwrap_err().to_string();
        assert!(e.contains("drift.json"), "{e}");

        std::fs::write(
            &path,
            "{\"offset_m\":[0,0,0],\"bumps\":[{\"center\":[0,0],\"sigma_m\":0,\"amplitude_m\":[1,0,0]}]}",
        )
        .unwrap();
        let e = DriftField::load(&path).unwrap_err().to_string();
        assert!(e.contains("sigma_m") && e.contains("drift.json"), "{e}");

        let e = DriftField::load(&dir.path().join("missing.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.json"), "{e}");
    }

    #[test]
    fn zero_scale_gives_zero_field() {
        let params = SynthParams {
            drift_scale: 0.0,
            ..SynthParams::default()
        };
        let f = DriftField::sample(&params, [0.0, 0.0], [500.0, 500.0]);
        assert_eq!(f.displacement([123.0, 456.0, 7.0]), [0.0; 3]);
        let g = DriftField::sample(&SynthParams::default(), [0.0, 0.0], [500.0, 500.0]);
        let off = (g.offset_m[0].powi(2) + g.offset_m[1].powi(2)).sqrt();
        assert!((0.5..=2.0).contains(&off), "offset {off}");
        assert!(g.bumps.len() >= 3);
        for b in &g.bumps {
            let a = (b.amplitude_m[0].powi(2) + b.amplitude_m[1].powi(2)).sqrt();
            assert!((1.0..=3.0).contains(&a), "amplitude {a}");
        }
    }
}
