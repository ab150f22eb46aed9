//! Camera intrinsics: COLMAP's camera models, with projection and unprojection.
//!
//! Used by the COLMAP readers and writers ([`crate::io::colmap`]), the synthetic city, the
//! field-of-view check and the image-based evaluation. Parameter order, model ids and the
//! distortion formulas follow COLMAP (`src/colmap/sensor/models.h`; 3.8's
//! `src/base/camera_models.h`).
//!
//! # Conventions
//!
//! A point `p_cam` in the camera frame (x right, y down, z forward; see [`crate::sfm`]) maps to
//! the normalised image plane as `(u, v) = (x / z, y / z)`, is distorted there by the model,
//! and reaches pixels as `(fx * u' + cx, fy * v' + cy)`. Pixels use COLMAP's convention: the
//! principal point `cx, cy` is in pixels, the image spans `[0, width] x [0, height]`, and the
//! centre of the top-left pixel is `(0.5, 0.5)`. [`Camera::unproject`] undoes the distortion by
//! Newton's method (as COLMAP's `IterativeUndistortion`), except for `FOV`, whose inverse is in
//! closed form.
//!
//! ```
//! use citydiff::camera::{Camera, CameraModel};
//! let cam = Camera {
//!     id: 1,
//!     model: CameraModel::SimpleRadial,
//!     width: 1024,
//!     height: 768,
//!     params: vec![970.0, 512.0, 384.0, 0.1],
//! };
//! cam.validate()?;
//! let px = cam.project([0.5, -0.25, 4.0]).unwrap();
//! let ray = cam.unproject(px).unwrap();
//! assert!((ray[0] / ray[2] - 0.125).abs() < 1e-12);
//! assert!(cam.in_image(px));
//! assert_eq!(cam.project([0.0, 0.0, -1.0]), None); // behind the camera
//! # Ok::<(), String>(())
//! ```

/// COLMAP camera models, with their numeric ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum CameraModel {
    /// f, cx, cy
    SimplePinhole,
    /// fx, fy, cx, cy
    Pinhole,
    /// f, cx, cy, k
    SimpleRadial,
    /// f, cx, cy, k1, k2
    Radial,
    /// fx, fy, cx, cy, k1, k2, p1, p2
    OpenCv,
    /// fx, fy, cx, cy, k1, k2, k3, k4
    OpenCvFisheye,
    /// fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6
    FullOpenCv,
    /// fx, fy, cx, cy, omega
    Fov,
    /// f, cx, cy, k
    SimpleRadialFisheye,
    /// f, cx, cy, k1, k2
    RadialFisheye,
    /// fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1
    ThinPrismFisheye,
}

impl CameraModel {
    /// Every model, in COLMAP's id order (`ALL[id]`).
    pub const ALL: [CameraModel; 11] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::OpenCv,
        CameraModel::OpenCvFisheye,
        CameraModel::FullOpenCv,
        CameraModel::Fov,
        CameraModel::SimpleRadialFisheye,
        CameraModel::RadialFisheye,
        CameraModel::ThinPrismFisheye,
    ];

    /// COLMAP's numeric model id.
    pub fn id(self) -> i32 {
        Self::ALL.iter().position(|m| *m == self).unwrap() as i32
    }

    /// The model with COLMAP's numeric id `id`, `None` for ids citydiff does not know.
    pub fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
    }

    /// COLMAP's model name (`"SIMPLE_RADIAL"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::OpenCv => "OPENCV",
            CameraModel::OpenCvFisheye => "OPENCV_FISHEYE",
            CameraModel::FullOpenCv => "FULL_OPENCV",
            CameraModel::Fov => "FOV",
            CameraModel::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            CameraModel::RadialFisheye => "RADIAL_FISHEYE",
            CameraModel::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
        }
    }

    /// The model called `name` in COLMAP (`"OPENCV"`), `None` for unknown names.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|m| m.name() == name)
    }

    /// Number of parameters the model takes.
    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole => 4,
            CameraModel::SimpleRadial | CameraModel::SimpleRadialFisheye => 4,
            CameraModel::Radial | CameraModel::RadialFisheye => 5,
            CameraModel::OpenCv | CameraModel::OpenCvFisheye => 8,
            CameraModel::FullOpenCv | CameraModel::ThinPrismFisheye => 12,
            CameraModel::Fov => 5,
        }
    }
}

/// One camera (intrinsics shared by images).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// COLMAP's `CAMERA_ID`.
    pub id: u32,
    pub model: CameraModel,
    /// Image width, pixels.
    pub width: u64,
    /// Image height, pixels.
    pub height: u64,
    /// Parameters in COLMAP's order for `model`.
    pub params: Vec<f64>,
}

/// Focal lengths, principal point and distortion parameters of a camera, in a common layout.
struct Intrinsics<'a> {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// The model's distortion parameters (after focal length and principal point).
    extra: &'a [f64],
}

/// Newton iterations of [`undistort_newton`]; converges in a handful for real lenses.
const NEWTON_MAX_ITERATIONS: usize = 100;
/// A Newton step is clipped to `max(NEWTON_RADIUS, NEWTON_REL_RADIUS * |x|)` (trust region,
/// as COLMAP), so that a bad start cannot throw the iterate far away.
const NEWTON_RADIUS: f64 = 0.1;
const NEWTON_REL_RADIUS: f64 = 0.1;
/// Converged when the residual is below this, relative to `1 + |x0|` (normalised image
/// plane; about 1e-10 px for a 1000 px focal length).
const NEWTON_TOL: f64 = 1e-13;
/// The last iterate is still accepted when the residual is below this (relative).
const NEWTON_ACCEPT: f64 = 1e-10;

impl Camera {
    /// Checks the camera: the parameter count matches the model, every parameter is finite,
    /// focal lengths are positive and the image size is not zero.
    pub fn validate(&self) -> Result<(), String> {
        let want = self.model.num_params();
        if self.params.len() != want {
            return Err(format!(
                "camera {}: model {} takes {want} parameters, got {}",
                self.id,
                self.model.name(),
                self.params.len()
            ));
        }
        if let Some(i) = self.params.iter().position(|p| !p.is_finite()) {
            return Err(format!(
                "camera {}: parameter {i} is not finite ({})",
                self.id, self.params[i]
            ));
        }
        let k = self
            .intrinsics()
            .ok_or_else(|| format!("camera {}: bad parameters", self.id))?;
        if !(k.fx > 0.0 && k.fy > 0.0) {
            return Err(format!(
                "camera {}: focal length must be positive (fx {}, fy {})",
                self.id, k.fx, k.fy
            ));
        }
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "camera {}: image size {}x{} is empty",
                self.id, self.width, self.height
            ));
        }
        Ok(())
    }

    /// Focal lengths `[fx, fy]` in pixels (equal for single-focal models); `None` when the
    /// parameter count does not match the model.
    pub fn focal_lengths_px(&self) -> Option<[f64; 2]> {
        self.intrinsics().map(|k| [k.fx, k.fy])
    }

    /// Principal point `[cx, cy]` in pixels; `None` when the parameter count does not match.
    pub fn principal_point_px(&self) -> Option<[f64; 2]> {
        self.intrinsics().map(|k| [k.cx, k.cy])
    }

    /// Projects a point in the camera frame to pixels, with the model's distortion.
    ///
    /// `None` for a point on or behind the camera plane (`z <= 0`), a non-finite input or
    /// result, or a camera whose parameter count does not match its model. The pixel may lie
    /// outside the image; see [`Camera::in_image`].
    pub fn project(&self, p_cam: [f64; 3]) -> Option<[f64; 2]> {
        let [x, y, z] = p_cam;
        if !(x.is_finite() && y.is_finite() && z.is_finite()) || z <= 0.0 {
            return None;
        }
        let k = self.intrinsics()?;
        let [du, dv] = self.distort([x / z, y / z], &k)?;
        let px = [k.fx * du + k.cx, k.fy * dv + k.cy];
        (px[0].is_finite() && px[1].is_finite()).then_some(px)
    }

    /// The unit ray (camera frame, `z > 0`) through pixel `px`, with the distortion undone.
    ///
    /// `None` for a non-finite pixel, a camera whose parameter count does not match its model,
    /// or a pixel the model cannot invert (beyond the fold of a strong radial distortion, or
    /// at or past 90 degrees off-axis for the fisheye and FOV models).
    pub fn unproject(&self, px: [f64; 2]) -> Option<[f64; 3]> {
        if !px[0].is_finite() || !px[1].is_finite() {
            return None;
        }
        let k = self.intrinsics()?;
        let d = [(px[0] - k.cx) / k.fx, (px[1] - k.cy) / k.fy];
        let [u, v] = self.undistort(d, &k)?;
        let norm = (u * u + v * v + 1.0).sqrt();
        let ray = [u / norm, v / norm, 1.0 / norm];
        ray.iter().all(|c| c.is_finite()).then_some(ray)
    }

    /// A bound on how far off the optical axis the camera sees: the tangent of the angle
    /// between the axis and the ray of any pixel of the image, at most. It is the largest
    /// over the rays of the image's border (the farthest ray of the image lies on it),
    /// sampled every 1/16 of each side, with 2% to spare for the rays between samples.
    /// A ray beyond it is outside the image, or reaches the image only past the fold of a
    /// strong distortion, which no real pixel sees.
    ///
    /// `None` when a pixel of the border cannot be unprojected (a fold inside the image, a
    /// fisheye past 90 degrees, a camera whose parameters do not match its model): no bound.
    pub fn max_off_axis_tan(&self) -> Option<f64> {
        const SAMPLES_PER_SIDE: usize = 16;
        let (w, h) = (self.width as f64, self.height as f64);
        let mut max_tan = 0.0f64;
        for i in 0..=SAMPLES_PER_SIDE {
            let t = i as f64 / SAMPLES_PER_SIDE as f64;
            for px in [[t * w, 0.0], [t * w, h], [0.0, t * h], [w, t * h]] {
                let ray = self.unproject(px)?;
                max_tan = max_tan.max(ray[0].hypot(ray[1]) / ray[2]);
            }
        }
        let bound = max_tan * 1.02;
        (bound.is_finite() && bound > 0.0).then_some(bound)
    }

    /// Whether `px` lies in the image, `[0, width] x [0, height]` (COLMAP's convention).
    pub fn in_image(&self, px: [f64; 2]) -> bool {
        px[0] >= 0.0 && px[0] <= self.width as f64 && px[1] >= 0.0 && px[1] <= self.height as f64
    }

    fn intrinsics(&self) -> Option<Intrinsics<'_>> {
        let p = self.params.as_slice();
        if p.len() != self.model.num_params() {
            return None;
        }
        let single_focal = matches!(
            self.model,
            CameraModel::SimplePinhole
                | CameraModel::SimpleRadial
                | CameraModel::Radial
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
        );
        if single_focal {
            let (&[f, cx, cy], extra) = p.split_first_chunk::<3>()?;
            Some(Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
                extra,
            })
        } else {
            let (&[fx, fy, cx, cy], extra) = p.split_first_chunk::<4>()?;
            Some(Intrinsics {
                fx,
                fy,
                cx,
                cy,
                extra,
            })
        }
    }

    /// Normalised undistorted coordinates to normalised distorted ones.
    fn distort(&self, uv: [f64; 2], k: &Intrinsics) -> Option<[f64; 2]> {
        let [u, v] = uv;
        match self.model {
            CameraModel::Fov => Some(fov_distort(*k.extra.first()?, u, v)),
            CameraModel::ThinPrismFisheye => {
                let [uu, vv] = fisheye_angle_plane(u, v);
                let [du, dv] = distortion_delta(self.model, k.extra, uu, vv);
                Some([uu + du, vv + dv])
            }
            _ => {
                let [du, dv] = distortion_delta(self.model, k.extra, u, v);
                Some([u + du, v + dv])
            }
        }
    }

    /// Normalised distorted coordinates to normalised undistorted ones.
    fn undistort(&self, d: [f64; 2], k: &Intrinsics) -> Option<[f64; 2]> {
        match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => Some(d),
            CameraModel::Fov => fov_undistort(*k.extra.first()?, d[0], d[1]),
            CameraModel::ThinPrismFisheye => {
                let [uu, vv] =
                    undistort_newton(d, |u, v| distortion_delta(self.model, k.extra, u, v))?;
                // (uu, vv) is the ray direction scaled to its angle `theta` off the axis.
                let theta = uu.hypot(vv);
                if theta >= std::f64::consts::FRAC_PI_2 {
                    return None;
                }
                let scale = if theta > f64::EPSILON {
                    theta.tan() / theta
                } else {
                    1.0
                };
                Some([uu * scale, vv * scale])
            }
            _ => undistort_newton(d, |u, v| distortion_delta(self.model, k.extra, u, v)),
        }
    }
}

/// The displacement `(du, dv)` a model's distortion adds at normalised point `(u, v)`.
/// `extra` holds exactly the model's distortion parameters; models without distortion (and
/// FOV, which is handled apart) give zero.
fn distortion_delta(model: CameraModel, extra: &[f64], u: f64, v: f64) -> [f64; 2] {
    let u2 = u * u;
    let v2 = v * v;
    let uv = u * v;
    let r2 = u2 + v2;
    match (model, extra) {
        (CameraModel::SimpleRadial, &[k]) => {
            let radial = k * r2;
            [u * radial, v * radial]
        }
        (CameraModel::Radial, &[k1, k2]) => {
            let radial = k1 * r2 + k2 * r2 * r2;
            [u * radial, v * radial]
        }
        (CameraModel::OpenCv, &[k1, k2, p1, p2]) => {
            let radial = k1 * r2 + k2 * r2 * r2;
            [
                u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2),
                v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2),
            ]
        }
        (CameraModel::FullOpenCv, &[k1, k2, p1, p2, k3, k4, k5, k6]) => {
            let r4 = r2 * r2;
            let r6 = r4 * r2;
            let radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6);
            [
                u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2) - u,
                v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2) - v,
            ]
        }
        (CameraModel::ThinPrismFisheye, &[k1, k2, p1, p2, k3, k4, sx1, sy1]) => {
            // Applied to the angle-scaled plane, see `fisheye_angle_plane`.
            let r4 = r2 * r2;
            let r6 = r4 * r2;
            let r8 = r6 * r2;
            let radial = k1 * r2 + k2 * r4 + k3 * r6 + k4 * r8;
            [
                u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2) + sx1 * r2,
                v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2) + sy1 * r2,
            ]
        }
        (CameraModel::OpenCvFisheye, &[k1, k2, k3, k4]) => {
            fisheye_delta(u, v, |t2| 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        }
        (CameraModel::SimpleRadialFisheye, &[k]) => fisheye_delta(u, v, |t2| 1.0 + k * t2),
        (CameraModel::RadialFisheye, &[k1, k2]) => {
            fisheye_delta(u, v, |t2| 1.0 + t2 * (k1 + t2 * k2))
        }
        _ => [0.0, 0.0],
    }
}

/// Equidistant fisheye displacement: the point moves radially to `theta * poly(theta^2)`,
/// `theta = atan(r)`.
fn fisheye_delta(u: f64, v: f64, poly: impl Fn(f64) -> f64) -> [f64; 2] {
    let r = u.hypot(v);
    if r > f64::EPSILON {
        let theta = r.atan();
        let theta_d = theta * poly(theta * theta);
        let s = theta_d / r - 1.0;
        [u * s, v * s]
    } else {
        [0.0, 0.0]
    }
}

/// `(u, v)` scaled so that its length is the angle `atan(r)` off the axis (THIN_PRISM_FISHEYE).
fn fisheye_angle_plane(u: f64, v: f64) -> [f64; 2] {
    let r = u.hypot(v);
    if r > f64::EPSILON {
        let s = r.atan() / r;
        [u * s, v * s]
    } else {
        [u, v]
    }
}

/// FOV model (Devernay and Faugeras): the distorted point, `r_d = atan(2 r tan(omega/2)) / omega`.
fn fov_distort(omega: f64, u: f64, v: f64) -> [f64; 2] {
    // Below this the closed form loses precision; use its Taylor series (as COLMAP).
    const EPS: f64 = 1e-4;
    let r2 = u * u + v * v;
    let omega2 = omega * omega;
    let factor = if omega2 < EPS {
        omega2 * r2 / 3.0 - omega2 / 12.0 + 1.0
    } else if r2 < EPS {
        let t = (omega / 2.0).tan();
        -2.0 * t * (4.0 * r2 * t * t - 3.0) / (3.0 * omega)
    } else {
        let r = r2.sqrt();
        (r * 2.0 * (omega / 2.0).tan()).atan() / (r * omega)
    };
    [u * factor, v * factor]
}

/// Inverse of [`fov_distort`]: `r = tan(r_d omega) / (2 tan(omega/2))`. `None` at or past 90
/// degrees off-axis.
fn fov_undistort(omega: f64, u: f64, v: f64) -> Option<[f64; 2]> {
    const EPS: f64 = 1e-4;
    let r2 = u * u + v * v;
    let omega2 = omega * omega;
    let factor = if omega2 < EPS {
        omega2 * r2 / 3.0 - omega2 / 12.0 + 1.0
    } else if r2 < EPS {
        omega * (omega2 * r2 + 3.0) / (6.0 * (omega / 2.0).tan())
    } else {
        let r = r2.sqrt();
        if (r * omega).abs() >= std::f64::consts::FRAC_PI_2 {
            return None;
        }
        (r * omega).tan() / (r * 2.0 * (omega / 2.0).tan())
    };
    (factor > 0.0 && factor.is_finite()).then_some([u * factor, v * factor])
}

/// Solves `x + delta(x) = x0` for `x` by Newton's method with a central-difference Jacobian
/// and a trust region (COLMAP's `IterativeUndistortion`, with a tighter stop so that
/// reprojection is exact to well below a micro-pixel). `None` when it does not converge or
/// lands where the mapping folds back (Jacobian determinant not positive), i.e. the pixel has
/// no undistorted pre-image on the lens's valid branch.
fn undistort_newton(x0: [f64; 2], delta: impl Fn(f64, f64) -> [f64; 2]) -> Option<[f64; 2]> {
    const REL_STEP: f64 = 1e-6;
    let scale = 1.0 + x0[0].hypot(x0[1]);
    let mut x = x0;
    let mut converged = false;
    for _ in 0..NEWTON_MAX_ITERATIONS {
        let d = delta(x[0], x[1]);
        let r = [x[0] + d[0] - x0[0], x[1] + d[1] - x0[1]];
        if !(r[0].is_finite() && r[1].is_finite()) {
            return None;
        }
        if r[0].hypot(r[1]) <= NEWTON_TOL * scale {
            converged = true;
            break;
        }
        let j = jacobian(&delta, x, REL_STEP);
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if !det.is_finite() || det.abs() <= f64::MIN_POSITIVE {
            return None;
        }
        let mut step = [
            (j[1][1] * r[0] - j[0][1] * r[1]) / det,
            (j[0][0] * r[1] - j[1][0] * r[0]) / det,
        ];
        let radius = NEWTON_RADIUS.max(NEWTON_REL_RADIUS * x[0].hypot(x[1]));
        let len = step[0].hypot(step[1]);
        if len > radius {
            step = [step[0] * radius / len, step[1] * radius / len];
        }
        x = [x[0] - step[0], x[1] - step[1]];
    }
    if !converged {
        let d = delta(x[0], x[1]);
        let r = [x[0] + d[0] - x0[0], x[1] + d[1] - x0[1]];
        let residual = r[0].hypot(r[1]);
        if !residual.is_finite() || residual > NEWTON_ACCEPT * scale {
            return None;
        }
    }
    let j = jacobian(&delta, x, REL_STEP);
    let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
    (det > 0.0 && x[0].is_finite() && x[1].is_finite()).then_some(x)
}

/// Jacobian of `x + delta(x)` at `x`, by central differences.
fn jacobian(delta: &impl Fn(f64, f64) -> [f64; 2], x: [f64; 2], rel_step: f64) -> [[f64; 2]; 2] {
    let h0 = (rel_step * x[0].abs()).max(1e-9);
    let h1 = (rel_step * x[1].abs()).max(1e-9);
    let a = delta(x[0] + h0, x[1]);
    let b = delta(x[0] - h0, x[1]);
    let c = delta(x[0], x[1] + h1);
    let d = delta(x[0], x[1] - h1);
    [
        [1.0 + (a[0] - b[0]) / (2.0 * h0), (c[0] - d[0]) / (2.0 * h1)],
        [(a[1] - b[1]) / (2.0 * h0), 1.0 + (c[1] - d[1]) / (2.0 * h1)],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(model: CameraModel, width: u64, height: u64, params: &[f64]) -> Camera {
        Camera {
            id: 1,
            model,
            width,
            height,
            params: params.to_vec(),
        }
    }

    /// Every pixel's ray lies within the off-axis bound; for the synthetic rig's cameras
    /// (whose distortion has no fold) every ray beyond it projects outside the image.
    #[test]
    fn rays_of_the_image_lie_within_the_off_axis_bound() {
        let mut cams = wide_angle_cameras();
        cams.extend(crate::synth::traverse::rig_cameras());
        for c in &cams {
            let bound = c
                .max_off_axis_tan()
                .unwrap_or_else(|| panic!("{:?} has a bound", c.model));
            let mut widest = 0.0f64;
            for i in 0..=40 {
                for j in 0..=40 {
                    let px = [
                        c.width as f64 * i as f64 / 40.0,
                        c.height as f64 * j as f64 / 40.0,
                    ];
                    let ray = c.unproject(px).unwrap();
                    let tan = ray[0].hypot(ray[1]) / ray[2];
                    assert!(
                        tan <= bound,
                        "{:?}: pixel {px:?} at {tan} beyond {bound}",
                        c.model
                    );
                    widest = widest.max(tan);
                }
            }
            // The corners are on the grid: the bound is the corners' ray with its margin.
            assert!(
                bound <= widest * 1.03,
                "{:?}: {bound} against {widest}",
                c.model
            );
        }
        for c in crate::synth::traverse::rig_cameras() {
            let bound = c.max_off_axis_tan().unwrap();
            for k in 0..2000 {
                let angle = k as f64 * 0.0137;
                let tan = bound * (1.0 + (k % 50) as f64 * 0.04);
                let p = [tan * angle.cos(), tan * angle.sin(), 1.0];
                let inside = c.project(p).is_some_and(|px| c.in_image(px));
                assert!(!inside, "ray at {tan} (bound {bound}) lands in the image");
            }
        }
        // No bound where the border cannot be unprojected.
        let broken = cam(CameraModel::SimpleRadial, 100, 100, &[50.0, 50.0]);
        assert_eq!(broken.max_off_axis_tan(), None);
    }

    /// A 2464 x 2056 wide-angle camera with realistic distortion for every model.
    fn wide_angle_cameras() -> Vec<Camera> {
        let (w, h) = (2464, 2056);
        let (cx, cy) = (1232.3, 1027.8);
        use CameraModel::*;
        vec![
            cam(SimplePinhole, w, h, &[1800.0, cx, cy]),
            cam(Pinhole, w, h, &[1800.0, 1790.0, cx, cy]),
            cam(SimpleRadial, w, h, &[1500.0, cx, cy, -0.1]),
            cam(Radial, w, h, &[1500.0, cx, cy, -0.1, 0.01]),
            cam(
                OpenCv,
                w,
                h,
                &[1500.0, 1495.0, cx, cy, -0.1, 0.01, 0.001, -0.0005],
            ),
            cam(
                OpenCvFisheye,
                w,
                h,
                &[1200.0, 1198.0, cx, cy, 0.05, -0.01, 0.002, -0.0005],
            ),
            cam(
                FullOpenCv,
                w,
                h,
                &[
                    1500.0, 1495.0, cx, cy, -0.1, 0.01, 0.001, -0.0005, -0.001, 0.05, 0.0, 0.0,
                ],
            ),
            cam(Fov, w, h, &[1500.0, 1495.0, cx, cy, 0.9]),
            cam(SimpleRadialFisheye, w, h, &[1200.0, cx, cy, 0.05]),
            cam(RadialFisheye, w, h, &[1200.0, cx, cy, 0.05, -0.01]),
            cam(
                ThinPrismFisheye,
                w,
                h,
                &[
                    1200.0, 1195.0, cx, cy, 0.05, -0.01, 0.001, -0.001, 0.002, -0.0005, 0.001,
                    -0.0008,
                ],
            ),
        ]
    }

    #[test]
    fn every_model_has_a_test_camera_that_validates() {
        let cams = wide_angle_cameras();
        assert_eq!(cams.len(), CameraModel::ALL.len());
        for c in &cams {
            c.validate().unwrap();
        }
    }

    #[test]
    fn project_unproject_round_trip_across_the_image() {
        for c in wide_angle_cameras() {
            let mut worst: f64 = 0.0;
            for i in 0..=40 {
                for j in 0..=40 {
                    let px = [
                        c.width as f64 * i as f64 / 40.0,
                        c.height as f64 * j as f64 / 40.0,
                    ];
                    let ray = c
                        .unproject(px)
                        .unwrap_or_else(|| panic!("{}: no ray for {px:?}", c.model.name()));
                    let n = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
                    assert!((n - 1.0).abs() < 1e-12 && ray[2] > 0.0);
                    let back = c.project(ray).unwrap();
                    let err = (back[0] - px[0]).hypot(back[1] - px[1]);
                    worst = worst.max(err);
                }
            }
            assert!(
                worst < 1e-6,
                "{}: worst reprojection {worst} px",
                c.model.name()
            );
        }
    }

    #[test]
    fn unproject_inverts_project_for_points_in_view() {
        for c in wide_angle_cameras() {
            for &p in &[
                [0.3, -0.2, 2.0],
                [-1.0, 0.7, 3.0],
                [0.0, 0.0, 5.0],
                [1e-9, 0.0, 1.0],
            ] {
                let px = c.project(p).unwrap();
                let ray = c.unproject(px).unwrap();
                let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                for k in 0..3 {
                    assert!(
                        (ray[k] - p[k] / n).abs() < 1e-9,
                        "{}: {p:?}",
                        c.model.name()
                    );
                }
            }
        }
    }

    #[test]
    fn pinhole_hand_checked_values() {
        let c = cam(
            CameraModel::SimplePinhole,
            1000,
            800,
            &[1000.0, 500.0, 400.0],
        );
        assert_eq!(c.project([1.0, 2.0, 10.0]), Some([600.0, 600.0]));
        assert_eq!(c.project([0.0, 0.0, 3.0]), Some([500.0, 400.0]));
        let r = c.unproject([500.0, 400.0]).unwrap();
        assert_eq!(r, [0.0, 0.0, 1.0]);
        let r = c.unproject([1500.0, 400.0]).unwrap();
        let s = 0.5f64.sqrt();
        assert!((r[0] - s).abs() < 1e-15 && r[1] == 0.0 && (r[2] - s).abs() < 1e-15);

        let c = cam(
            CameraModel::Pinhole,
            640,
            480,
            &[500.0, 400.0, 320.0, 240.0],
        );
        assert_eq!(c.project([1.0, -1.0, 2.0]), Some([570.0, 40.0]));
        // u = 0.1, v = 0.2, r^2 = 0.05: the radial factor is 1 + 0.1 * 0.05 = 1.005.
        let c = cam(
            CameraModel::SimpleRadial,
            1000,
            800,
            &[1000.0, 500.0, 400.0, 0.1],
        );
        let px = c.project([1.0, 2.0, 10.0]).unwrap();
        assert!((px[0] - 600.5).abs() < 1e-9 && (px[1] - 601.0).abs() < 1e-9);
        // OPENCV with only p1: du = p1 * 2uv, dv = p1 * (r^2 + 2v^2).
        let c = cam(
            CameraModel::OpenCv,
            1000,
            800,
            &[1000.0, 1000.0, 500.0, 400.0, 0.0, 0.0, 0.01, 0.0],
        );
        let px = c.project([1.0, 2.0, 10.0]).unwrap();
        assert!((px[0] - (600.0 + 0.4)).abs() < 1e-9, "{px:?}");
        assert!(
            (px[1] - (600.0 + 1000.0 * 0.01 * (0.05 + 0.08))).abs() < 1e-9,
            "{px:?}"
        );
    }

    #[test]
    fn behind_the_camera_and_bad_inputs() {
        let c = cam(
            CameraModel::SimpleRadial,
            1000,
            800,
            &[1000.0, 500.0, 400.0, 0.1],
        );
        assert_eq!(c.project([0.0, 0.0, 0.0]), None);
        assert_eq!(c.project([1.0, 1.0, -1.0]), None);
        assert_eq!(c.project([f64::NAN, 1.0, 1.0]), None);
        assert_eq!(c.unproject([f64::INFINITY, 1.0]), None);
        assert!(c.in_image([0.0, 0.0]) && c.in_image([1000.0, 800.0]));
        assert!(
            !c.in_image([-0.01, 5.0]) && !c.in_image([5.0, 800.01]) && !c.in_image([f64::NAN, 1.0])
        );

        let short = cam(CameraModel::OpenCv, 1000, 800, &[1000.0, 500.0, 400.0]);
        assert!(short
            .validate()
            .unwrap_err()
            .contains("takes 8 parameters, got 3"));
        assert_eq!(short.project([0.0, 0.0, 1.0]), None);
        assert_eq!(short.unproject([1.0, 1.0]), None);
        let nan = cam(CameraModel::SimplePinhole, 10, 10, &[f64::NAN, 5.0, 5.0]);
        assert!(nan.validate().unwrap_err().contains("not finite"));
        let neg = cam(CameraModel::Pinhole, 10, 10, &[10.0, -1.0, 5.0, 5.0]);
        assert!(neg.validate().unwrap_err().contains("positive"));
        let empty = cam(CameraModel::SimplePinhole, 0, 10, &[10.0, 5.0, 5.0]);
        assert!(empty.validate().unwrap_err().contains("empty"));
    }

    #[test]
    fn beyond_the_fold_has_no_ray() {
        // k = -0.1 folds at r = 1/sqrt(0.3) = 1.826 (r_d = 1.217); a pixel at r_d = 1.5 has
        // no pre-image.
        let c = cam(
            CameraModel::SimpleRadial,
            4000,
            4000,
            &[1000.0, 2000.0, 2000.0, -0.1],
        );
        assert_eq!(c.unproject([3500.0, 2000.0]), None);
        assert!(c.unproject([3200.0, 2000.0]).is_some());
        // A fisheye cannot see 90 degrees off-axis through the pinhole plane.
        let f = cam(
            CameraModel::OpenCvFisheye,
            4000,
            4000,
            &[500.0, 500.0, 2000.0, 2000.0, 0.0, 0.0, 0.0, 0.0],
        );
        assert_eq!(f.unproject([2000.0 + 500.0 * 1.6, 2000.0]), None);
    }

    #[test]
    fn model_ids_and_names_match_colmap() {
        for (id, name) in [
            (0, "SIMPLE_PINHOLE"),
            (2, "SIMPLE_RADIAL"),
            (4, "OPENCV"),
            (10, "THIN_PRISM_FISHEYE"),
        ] {
            let m = CameraModel::from_id(id).unwrap();
            assert_eq!(m.name(), name);
            assert_eq!(m.id(), id);
            assert_eq!(CameraModel::from_name(name), Some(m));
        }
        assert_eq!(CameraModel::from_id(11), None);
        assert_eq!(CameraModel::from_id(-1), None);
    }
}
