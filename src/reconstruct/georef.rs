//! Geo-registration: the similarity that takes an SfM model into the working CRS.
//!
//! COLMAP's model comes out in an arbitrary frame and scale. [`fit_similarity`] finds
//! `world_from_model` (scale, rotation, translation) from pairs of (camera centre in the
//! model, GNSS position in the projected working CRS), and [`Similarity::apply_to_model`]
//! moves the model's points and poses with it. This is the last step of
//! [`crate::reconstruct::reconstruct`], done in citydiff rather than by COLMAP's
//! `model_aligner` so that the fit is robust, deterministic and reported.
//!
//! # Method
//!
//! 1. **Least median of squares** over minimal samples (triples, all of them for up to 24
//!    cameras, else 600 drawn with a fixed seed), each fitted by Umeyama's closed form
//!    (Umeyama 1991, "Least-squares estimation of transformation parameters between two point
//!    patterns"). No threshold is needed, and up to half the GNSS fixes may be wrong.
//! 2. **Re-fit** by least squares on the inliers, those within `inlier_sigmas` robust
//!    standard deviations (`1.4826 (1 + 5 / (n - 3)) sqrt(median r²)`, Rousseeuw's scale), until
//!    the inlier set stops changing.
//! 3. **Roll about a straight track.** Camera centres along one street are nearly collinear,
//!    so the rotation about the track's axis is fixed by GNSS noise only (phone heights are
//!    off by metres). When the track is nearly straight (second over first principal standard
//!    deviation below `collinear_ratio`) that one angle is taken from the cameras instead: the
//!    model's mean camera "up" (image `-y`) is turned, about the track axis only, to the
//!    vertical. A forward-looking camera's pitch does not disturb this (it tilts "up" along the
//!    axis); a sideways camera's pitch does. [`GeorefMethod`] can force either behaviour.
//!
//! ```
//! use citydiff::reconstruct::georef::{fit_similarity, GeorefOptions, Similarity};
//! let truth = Similarity::from_parts(2.0, nalgebra::Rotation3::from_euler_angles(0.1, 0.2, 0.3), [100.0, 200.0, 5.0]);
//! let model: Vec<[f64; 3]> = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]];
//! let world: Vec<[f64; 3]> = model.iter().map(|p| truth.apply(*p)).collect();
//! let fit = fit_similarity(&model, &world, None, &GeorefOptions::default()).unwrap();
//! assert!((fit.transform.scale - 2.0).abs() < 1e-9);
//! ```

use nalgebra::{Matrix3, Rotation3, SymmetricEigen, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::sfm::{Pose, SfmModel};

/// Fewest camera/GNSS pairs a fit accepts.
pub const MIN_PAIRS: usize = 3;
/// Minimal samples drawn (when there are too many triples to try them all).
const LMEDS_SAMPLES: usize = 600;
/// Up to this many cameras every triple is tried.
const LMEDS_ALL_TRIPLES_UP_TO: usize = 24;
/// Re-fit rounds at most.
const MAX_REFITS: usize = 20;

/// A similarity transform `world = scale * rotation * model + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Similarity {
    /// World units (metres in a metric CRS) per model unit.
    pub scale: f64,
    /// Rotation `world_from_model`, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation, world units.
    pub translation: [f64; 3],
}

impl Similarity {
    /// The identity.
    pub fn identity() -> Self {
        Self::from_parts(1.0, Rotation3::identity(), [0.0; 3])
    }

    /// A similarity from its parts.
    pub fn from_parts(scale: f64, rotation: Rotation3<f64>, translation: [f64; 3]) -> Self {
        let m = rotation.matrix();
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = m[(i, j)];
            }
        }
        Similarity {
            scale,
            rotation: r,
            translation,
        }
    }

    /// The rotation as a nalgebra rotation.
    pub fn rotation3(&self) -> Rotation3<f64> {
        let r = &self.rotation;
        Rotation3::from_matrix_unchecked(Matrix3::new(
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        ))
    }

    /// Maps a model point into the world.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let v = self.rotation3() * Vector3::from(p) * self.scale + Vector3::from(self.translation);
        [v.x, v.y, v.z]
    }

    /// Maps a model direction into the world (rotation only).
    pub fn apply_direction(&self, d: [f64; 3]) -> [f64; 3] {
        let v = self.rotation3() * Vector3::from(d);
        [v.x, v.y, v.z]
    }

    /// Moves a camera pose: its centre by the similarity, its orientation by the rotation.
    pub fn apply_to_pose(&self, pose: &Pose) -> Pose {
        let world_from_cam = pose.rotation().inverse().to_rotation_matrix();
        let centre = self.apply(pose.center());
        Pose::from_center_and_rotation(centre, self.rotation3() * world_from_cam)
    }

    /// Moves a whole model (3-D points and camera poses) into the world. Cameras
    /// (intrinsics), tracks and reprojection errors are unchanged: a similarity leaves
    /// the images the model predicts as they are.
    pub fn apply_to_model(&self, model: &mut SfmModel) {
        for p in &mut model.points {
            p.xyz = self.apply(p.xyz);
        }
        for img in model.images.values_mut() {
            img.pose = self.apply_to_pose(&img.pose);
        }
    }
}

/// How the rotation about a straight track is chosen (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeorefMethod {
    /// From the cameras' "up" when the track is nearly straight, else from the positions.
    #[default]
    Auto,
    /// Always from the positions (a plain 3-D similarity fit).
    Positions,
    /// Always from the cameras' "up" (upright cameras, e.g. a vehicle's or a walker's).
    CameraUp,
}

/// Options of [`fit_similarity`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeorefOptions {
    pub method: GeorefMethod,
    /// A track whose second principal standard deviation is below this fraction of its first
    /// counts as straight (for [`GeorefMethod::Auto`]).
    pub collinear_ratio: f64,
    /// Inliers lie within this many robust standard deviations of the fit.
    pub inlier_sigmas: f64,
    /// Residuals up to this many metres (world units) always count as inliers, so a
    /// near-perfect fit does not reject cameras over millimetres.
    pub min_inlier_threshold_m: f64,
}

impl Default for GeorefOptions {
    fn default() -> Self {
        GeorefOptions {
            method: GeorefMethod::Auto,
            collinear_ratio: 0.2,
            inlier_sigmas: 2.5,
            min_inlier_threshold_m: 0.05,
        }
    }
}

/// Why a fit failed.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum GeorefError {
    #[error("geo-registration needs at least {need} registered images with a GNSS position, found {found}")]
    TooFewPairs { found: usize, need: usize },
    #[error("geo-registration: {what}")]
    Degenerate { what: String },
    #[error("geo-registration: non-finite coordinate in pair {index}")]
    NonFinite { index: usize },
}

/// The result of [`fit_similarity`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GeorefFit {
    /// `world_from_model`.
    pub transform: Similarity,
    /// Per pair: whether it was used in the final fit.
    pub inliers: Vec<bool>,
    /// Per pair: distance between the transformed model centre and the world position,
    /// world units.
    pub residuals_m: Vec<f64>,
    /// Whether the rotation about the track axis came from the cameras' "up".
    pub camera_up_used: bool,
    /// Second over first principal standard deviation of the inlier world positions
    /// (0 for a straight line, 1 for a round cloud).
    pub track_ratio: f64,
    /// Angle between the cameras' mean "up" (after the fit) and the world's vertical,
    /// degrees; `None` without camera "up".
    pub camera_up_tilt_deg: Option<f64>,
    /// Angle by which the camera "up" turned the fit about the track axis, degrees.
    pub roll_correction_deg: f64,
}

impl GeorefFit {
    /// The mean residual of the pairs used in the fit, world units.
    pub fn inlier_residual_mean_m(&self) -> f64 {
        let (sum, n) = self
            .residuals_m
            .iter()
            .zip(&self.inliers)
            .filter(|(_, i)| **i)
            .fold((0.0, 0usize), |(s, n), (r, _)| (s + r, n + 1));
        sum / n.max(1) as f64
    }
}

/// Mean "up" direction of a model's cameras: the image `-y` axis in model coordinates,
/// averaged and normalised; `None` for no poses, or when they point every which way
/// (mean length under 0.3).
pub fn camera_up(poses: &[Pose]) -> Option<[f64; 3]> {
    let mut sum = Vector3::zeros();
    for p in poses {
        sum += p.rotation().inverse() * Vector3::new(0.0, -1.0, 0.0);
    }
    if poses.is_empty() || !(sum.norm() / poses.len() as f64 >= 0.3) {
        return None;
    }
    let u = sum.normalize();
    Some([u.x, u.y, u.z])
}

/// Fits `world ≈ scale * R * model + t` robustly; `model[i]` and `world[i]` are one camera's
/// centre in the model and its GNSS position. `camera_up_model` is [`camera_up`] of the
/// model's cameras, for the roll about a straight track.
pub fn fit_similarity(
    model: &[[f64; 3]],
    world: &[[f64; 3]],
    camera_up_model: Option<[f64; 3]>,
    opts: &GeorefOptions,
) -> Result<GeorefFit, GeorefError> {
    let n = model.len().min(world.len());
    if n < MIN_PAIRS {
        return Err(GeorefError::TooFewPairs {
            found: n,
            need: MIN_PAIRS,
        });
    }
    for i in 0..n {
        if !model[i].iter().chain(&world[i]).all(|v| v.is_finite()) {
            return Err(GeorefError::NonFinite { index: i });
        }
    }
    let src: Vec<Vector3<f64>> = model[..n].iter().map(|p| Vector3::from(*p)).collect();
    let dst: Vec<Vector3<f64>> = world[..n].iter().map(|p| Vector3::from(*p)).collect();
    let all: Vec<usize> = (0..n).collect();

    // 1. Least median of squares over triples.
    let mut best: Option<(f64, Similarity)> = None;
    for t in sample_triples(n) {
        let Some(s) = umeyama(&src, &dst, &t) else {
            continue;
        };
        let mut r2: Vec<f64> = all
            .iter()
            .map(|&i| residual_sq(&s, &src[i], &dst[i]))
            .collect();
        let med = median(&mut r2);
        if best.as_ref().is_none_or(|(m, _)| med < *m) {
            best = Some((med, s));
        }
    }
    let Some((med_sq, mut fit)) = best else {
        return Err(GeorefError::Degenerate {
            what: "the camera centres are all at one point (or GNSS positions are)".into(),
        });
    };

    // 2. Re-fit on inliers until the set is stable.
    let dof = (n as f64 - 3.0).max(1.0);
    let sigma0 = 1.4826 * (1.0 + 5.0 / dof) * med_sq.sqrt();
    let mut inliers = select_inliers(&fit, &src, &dst, sigma0, opts);
    for _ in 0..MAX_REFITS {
        let idx: Vec<usize> = (0..n).filter(|&i| inliers[i]).collect();
        let Some(s) = umeyama(&src, &dst, &idx) else {
            break;
        };
        fit = s;
        let mut r2: Vec<f64> = (0..n)
            .map(|i| residual_sq(&fit, &src[i], &dst[i]))
            .collect();
        let sigma = 1.4826 * (1.0 + 5.0 / dof) * median(&mut r2).sqrt();
        let next = select_inliers(&fit, &src, &dst, sigma, opts);
        if next == inliers {
            break;
        }
        inliers = next;
    }

    // 3. Roll about a straight track.
    let idx: Vec<usize> = (0..n).filter(|&i| inliers[i]).collect();
    let (axis, track_ratio) = principal_axis(&dst, &idx);
    let use_up = match opts.method {
        GeorefMethod::Positions => false,
        GeorefMethod::CameraUp => true,
        GeorefMethod::Auto => track_ratio < opts.collinear_ratio,
    } && camera_up_model.is_some();
    let mut roll_correction_deg = 0.0;
    let mut camera_up_used = false;
    if use_up {
        if let (Some(up), Some(axis)) = (camera_up_model, axis) {
            let up_w = fit.rotation3() * Vector3::from(up);
            if let Some(angle) = roll_to_vertical(&up_w, &axis) {
                let turn = Rotation3::from_axis_angle(&axis, angle);
                let rot = turn * fit.rotation3();
                // Keep the inliers' centroid where the fit put it.
                let (ms, md) = centroids(&src, &dst, &idx);
                let t = md - rot * ms * fit.scale;
                fit = Similarity::from_parts(fit.scale, rot, [t.x, t.y, t.z]);
                roll_correction_deg = angle.to_degrees();
                camera_up_used = true;
            }
        }
    }
    let residuals_m = (0..n)
        .map(|i| residual_sq(&fit, &src[i], &dst[i]).sqrt())
        .collect();
    let camera_up_tilt_deg = camera_up_model.map(|up| {
        let u = fit.rotation3() * Vector3::from(up);
        u.z.clamp(-1.0, 1.0).acos().to_degrees()
    });
    Ok(GeorefFit {
        transform: fit,
        inliers,
        residuals_m,
        camera_up_used,
        track_ratio,
        camera_up_tilt_deg,
        roll_correction_deg,
    })
}

/// Umeyama's least-squares similarity over the pairs `idx`; `None` when the model points
/// coincide or the sample is too small.
fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], idx: &[usize]) -> Option<Similarity> {
    if idx.len() < 2 {
        return None;
    }
    let (ms, md) = centroids(src, dst, idx);
    let k = idx.len() as f64;
    let mut cov = Matrix3::zeros();
    let mut var_src = 0.0;
    for &i in idx {
        let a = src[i] - ms;
        let b = dst[i] - md;
        cov += b * a.transpose();
        var_src += a.norm_squared();
    }
    cov /= k;
    var_src /= k;
    let spread = src
        .iter()
        .map(|p| p.norm())
        .fold(0.0_f64, f64::max)
        .max(1.0);
    if !(var_src > (1e-12 * spread).powi(2)) {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = Matrix3::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * v_t;
    let d = svd.singular_values;
    let scale = (d[0] * s[(0, 0)] + d[1] * s[(1, 1)] + d[2] * s[(2, 2)]) / var_src;
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let rot = Rotation3::from_matrix_unchecked(r);
    let t = md - rot * ms * scale;
    Some(Similarity::from_parts(scale, rot, [t.x, t.y, t.z]))
}

fn centroids(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    idx: &[usize],
) -> (Vector3<f64>, Vector3<f64>) {
    let k = idx.len().max(1) as f64;
    let ms = idx.iter().map(|&i| src[i]).sum::<Vector3<f64>>() / k;
    let md = idx.iter().map(|&i| dst[i]).sum::<Vector3<f64>>() / k;
    (ms, md)
}

fn residual_sq(s: &Similarity, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let p = s.apply([a.x, a.y, a.z]);
    (Vector3::from(p) - b).norm_squared()
}

fn select_inliers(
    s: &Similarity,
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    sigma: f64,
    opts: &GeorefOptions,
) -> Vec<bool> {
    let thr = (opts.inlier_sigmas * sigma).max(opts.min_inlier_threshold_m);
    let mut inl: Vec<bool> = (0..src.len())
        .map(|i| residual_sq(s, &src[i], &dst[i]).sqrt() <= thr)
        .collect();
    if inl.iter().filter(|b| **b).count() < MIN_PAIRS {
        // Keep a fit possible: fall back to every pair.
        inl.iter_mut().for_each(|b| *b = true);
    }
    inl
}

/// Median of a non-empty slice (reorders it).
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m
}

/// Triples to try: all of them for few cameras, else a fixed-seed draw.
fn sample_triples(n: usize) -> Vec<[usize; 3]> {
    if n <= LMEDS_ALL_TRIPLES_UP_TO {
        let mut out = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    out.push([a, b, c]);
                }
            }
        }
        return out;
    }
    // xorshift64*, fixed seed: the same pairs give the same fit.
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = |m: usize| {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as usize % m
    };
    let mut out = Vec::with_capacity(LMEDS_SAMPLES);
    while out.len() < LMEDS_SAMPLES {
        let (a, b, c) = (next(n), next(n), next(n));
        if a != b && b != c && a != c {
            out.push([a, b, c]);
        }
    }
    out
}

/// Principal axis of the points `idx` and the ratio of the second to the first principal
/// standard deviation.
fn principal_axis(pts: &[Vector3<f64>], idx: &[usize]) -> (Option<Unit<Vector3<f64>>>, f64) {
    let k = idx.len().max(1) as f64;
    let m = idx.iter().map(|&i| pts[i]).sum::<Vector3<f64>>() / k;
    let mut cov = Matrix3::zeros();
    for &i in idx {
        let d = pts[i] - m;
        cov += d * d.transpose();
    }
    cov /= k;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let l1 = eig.eigenvalues[order[0]].max(0.0);
    let l2 = eig.eigenvalues[order[1]].max(0.0);
    if !(l1 > 0.0) {
        return (None, 0.0);
    }
    let axis = eig.eigenvectors.column(order[0]).into_owned();
    (Unit::try_new(axis, 1e-12), (l2 / l1).sqrt())
}

/// The angle about `axis` that brings `up` (projected off the axis) onto the vertical's
/// projection; `None` when either projection vanishes (a vertical track, or "up" along it).
fn roll_to_vertical(up: &Vector3<f64>, axis: &Unit<Vector3<f64>>) -> Option<f64> {
    let a = axis.as_ref();
    let z = Vector3::z();
    let p = up - a * a.dot(up);
    let q = z - a * a.dot(&z);
    if p.norm() < 1e-6 || q.norm() < 1e-6 {
        return None;
    }
    let angle = a.dot(&p.cross(&q)).atan2(p.dot(&q));
    Some(angle)
}

/// A rotation as a unit quaternion `(w, x, y, z)`, for reports.
pub fn rotation_quaternion(s: &Similarity) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(&s.rotation3());
    [q.w, q.i, q.j, q.k]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    fn rot_angle_between(a: &Similarity, b: &Similarity) -> f64 {
        UnitQuaternion::from_rotation_matrix(&(a.rotation3().inverse() * b.rotation3())).angle()
    }

    /// A deterministic scatter of model points (a loop of streets, heights varying).
    fn model_points(n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let t = i as f64 / n as f64 * std::f64::consts::TAU;
                [3.0 * t.cos(), 2.0 * t.sin(), 0.3 * (3.0 * t).sin()]
            })
            .collect()
    }

    #[test]
    fn recovers_known_similarity() {
        let truth = Similarity::from_parts(
            15.9,
            Rotation3::from_euler_angles(0.4, -0.3, 2.0),
            [387_000.0, 6_174_000.0, 36.0],
        );
        let model = model_points(30);
        let world: Vec<[f64; 3]> = model.iter().map(|p| truth.apply(*p)).collect();
        let opts = GeorefOptions {
            method: GeorefMethod::Positions,
            ..Default::default()
        };
        let fit = fit_similarity(&model, &world, None, &opts).unwrap();
        let s = fit.transform;
        assert!(close(s.scale, 15.9, 1e-9), "scale {}", s.scale);
        let angle = rot_angle_between(&s, &truth);
        assert!(angle < 1e-7, "rotation off by {angle} rad");
        for k in 0..3 {
            assert!(close(s.translation[k], truth.translation[k], 1e-6));
        }
        assert!(fit.inliers.iter().all(|b| *b));
        assert!(fit.residuals_m.iter().all(|r| *r < 1e-6));
    }

    #[test]
    fn robust_to_gross_gnss_outliers() {
        let truth = Similarity::from_parts(
            4.0,
            Rotation3::from_euler_angles(0.0, 0.1, -1.0),
            [500.0, -20.0, 10.0],
        );
        let model = model_points(40);
        let mut world: Vec<[f64; 3]> = model.iter().map(|p| truth.apply(*p)).collect();
        // Small noise everywhere, then 8 fixes (20 %) thrown 30 to 80 m off.
        for (i, w) in world.iter_mut().enumerate() {
            let e = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
            w[0] += 0.05 * e;
            w[1] -= 0.05 * e;
        }
        let bad = [3usize, 9, 14, 20, 21, 27, 33, 38];
        for (k, &i) in bad.iter().enumerate() {
            world[i][0] += 30.0 + 7.0 * k as f64;
            world[i][2] -= 20.0;
        }
        let fit = fit_similarity(&model, &world, None, &GeorefOptions::default()).unwrap();
        let s = fit.transform;
        assert!(close(s.scale, 4.0, 0.01), "scale {}", s.scale);
        assert!(rot_angle_between(&s, &truth) < 0.005);
        for (i, inl) in fit.inliers.iter().enumerate() {
            assert_eq!(*inl, !bad.contains(&i), "pair {i}");
        }
        // A plain least-squares fit over all pairs is far off: the robust step matters.
        let all: Vec<usize> = (0..model.len()).collect();
        let src: Vec<_> = model.iter().map(|p| Vector3::from(*p)).collect();
        let dst: Vec<_> = world.iter().map(|p| Vector3::from(*p)).collect();
        let ls = umeyama(&src, &dst, &all).unwrap();
        assert!((ls.scale - 4.0).abs() > 0.05 || rot_angle_between(&ls, &truth) > 0.01);
    }

    #[test]
    fn straight_track_takes_roll_from_camera_up() {
        // Cameras along a straight street (model x axis), looking along it, upright in the
        // model when model "up" is +z. GNSS heights are noisy by metres.
        let truth = Similarity::from_parts(
            10.0,
            Rotation3::from_euler_angles(0.0, 0.0, 0.7),
            [1000.0, 2000.0, 30.0],
        );
        let model: Vec<[f64; 3]> = (0..20).map(|i| [i as f64, 0.0, 0.0]).collect();
        let world: Vec<[f64; 3]> = model
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut w = truth.apply(*p);
                w[2] += if i % 2 == 0 { 2.0 } else { -2.0 } * ((i % 5) as f64 / 4.0);
                w[0] += 0.3 * ((i % 3) as f64 - 1.0);
                w
            })
            .collect();
        let up_model = [0.0, 0.0, 1.0];
        let fit =
            fit_similarity(&model, &world, Some(up_model), &GeorefOptions::default()).unwrap();
        assert!(fit.track_ratio < 0.2, "ratio {}", fit.track_ratio);
        assert!(fit.camera_up_used);
        let tilt = fit.camera_up_tilt_deg.unwrap();
        assert!(tilt < 1.0, "camera up tilted by {tilt} deg");
        assert!(close(fit.transform.scale, 10.0, 0.1));
        // Without the prior the roll is whatever the noise says.
        let pos = GeorefOptions {
            method: GeorefMethod::Positions,
            ..Default::default()
        };
        let fit2 = fit_similarity(&model, &world, Some(up_model), &pos).unwrap();
        assert!(!fit2.camera_up_used);
        assert!(fit2.camera_up_tilt_deg.unwrap() > tilt);
    }

    #[test]
    fn applies_to_poses_and_points() {
        let s = Similarity::from_parts(
            3.0,
            Rotation3::from_euler_angles(0.2, 0.1, -0.4),
            [10.0, 20.0, 30.0],
        );
        let pose = Pose::from_center_and_rotation(
            [1.0, 2.0, 3.0],
            Rotation3::from_euler_angles(-0.3, 0.5, 0.2),
        );
        let moved = s.apply_to_pose(&pose);
        let c = moved.center();
        let want = s.apply([1.0, 2.0, 3.0]);
        for k in 0..3 {
            assert!(close(c[k], want[k], 1e-9));
        }
        // A point in front of the camera stays in front at the same image position.
        let p_model = pose.world_from_cam([0.2, -0.1, 5.0]);
        let p_cam = moved.cam_from_world(s.apply(p_model));
        assert!(close(p_cam[0] / p_cam[2], 0.04, 1e-9) && close(p_cam[1] / p_cam[2], -0.02, 1e-9));
    }

    #[test]
    fn too_few_and_degenerate() {
        let e = fit_similarity(
            &[[0.0; 3]; 2],
            &[[0.0; 3]; 2],
            None,
            &GeorefOptions::default(),
        );
        assert_eq!(
            e.unwrap_err(),
            GeorefError::TooFewPairs { found: 2, need: 3 }
        );
        let e = fit_similarity(
            &[[1.0; 3]; 5],
            &model_points(5),
            None,
            &GeorefOptions::default(),
        );
        assert!(matches!(e, Err(GeorefError::Degenerate { .. })));
        let mut bad = model_points(4);
        bad[2][1] = f64::NAN;
        let e = fit_similarity(&bad, &model_points(4), None, &GeorefOptions::default());
        assert_eq!(e.unwrap_err(), GeorefError::NonFinite { index: 2 });
    }

    #[test]
    fn camera_up_of_upright_cameras() {
        // world_from_cam mapping camera y (down) to world -z.
        let r = Rotation3::from_matrix_unchecked(Matrix3::new(
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0,
        ));
        let poses: Vec<Pose> = (0..3)
            .map(|i| Pose::from_center_and_rotation([i as f64, 0.0, 0.0], r))
            .collect();
        let up = camera_up(&poses).unwrap();
        assert!(close(up[2], 1.0, 1e-9), "{up:?}");
        assert_eq!(camera_up(&[]), None);
    }
}
