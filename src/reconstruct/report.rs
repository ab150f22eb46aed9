//! The report of one reconstruction: what COLMAP made of the images and how well the model
//! fits the GNSS positions.
//!
//! [`ReconstructReport`] is written as `reconstruct_report.json` beside the model by
//! [`crate::reconstruct::reconstruct`] and printed (its [`std::fmt::Display`]) by
//! `citydiff reconstruct`. Distances are in metres of the working CRS, reprojection errors
//! in pixels, times in seconds.

use std::fmt;
use std::path::PathBuf;

use serde::Serialize;

use super::georef::Similarity;

/// Everything `citydiff reconstruct` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReconstructReport {
    /// The geo-registered model folder (`OUT/model`), with `crs.txt`.
    pub model_dir: PathBuf,
    /// COLMAP's whole output.
    pub log_path: PathBuf,
    pub colmap: ColmapReport,
    /// The working CRS (`EPSG:32633`, ...).
    pub crs: String,
    /// `"pose_csv"` or `"exif"`.
    pub position_source: String,
    pub images_total: usize,
    pub images_with_position: usize,
    pub images_registered: usize,
    /// Images COLMAP did not register, by name.
    pub unregistered_images: Vec<String>,
    /// Times the mapper ran (a bent model is mapped again, see `mapping_attempts`).
    pub mapping_attempts: u32,
    /// Models the kept mapper run made; the largest is kept.
    pub models_found: usize,
    pub points: usize,
    /// Track elements over all points.
    pub observations: u64,
    /// `track_length_hist[n]` = number of points seen by `n` images.
    pub track_length_hist: Vec<u64>,
    pub mean_track_length: f64,
    /// Mean reprojection error of the points, pixels.
    pub mean_reproj_error_px: f64,
    pub camera: CameraReport,
    pub matching: MatchingReport,
    pub georef: GeorefReport,
    pub timings_s: Timings,
    /// Things worth knowing that did not stop the run.
    pub warnings: Vec<String>,
}

/// Which COLMAP ran and how.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ColmapReport {
    pub path: PathBuf,
    pub version: String,
    pub cuda: bool,
    pub gpu_used: bool,
}

/// The camera intrinsics of the kept model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraReport {
    /// COLMAP model name of the first camera.
    pub model: String,
    /// Cameras in the model.
    pub cameras: usize,
    /// Parameters of the first camera after mapping (focal length and principal point in
    /// pixels).
    pub params: Vec<f64>,
    /// The focal length given to COLMAP, pixels, when one was known.
    pub prior_focal_length_px: Option<f64>,
    /// Where that focal length came from.
    pub focal_source: String,
    /// Whether bundle adjustment kept the focal length fixed.
    pub focal_fixed: bool,
}

/// How image pairs were chosen.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MatchingReport {
    /// `"spatial"` or `"sequential"`.
    pub mode: String,
    pub max_distance_m: f64,
    pub pairs: usize,
    /// Verified pairs are in COLMAP's database; this many images were in no pair at all.
    pub images_without_pairs: Vec<String>,
}

/// How well the model fits the GNSS positions after geo-registration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GeorefReport {
    /// `world_from_model`.
    pub transform: Similarity,
    /// `world_from_model` rotation as a unit quaternion `(w, x, y, z)`.
    pub rotation_quaternion: [f64; 4],
    /// Registered images with a position (the pairs of the fit).
    pub pairs: usize,
    pub inliers: usize,
    /// Images whose GNSS position the fit rejected.
    pub outlier_images: Vec<String>,
    /// Whether the roll about a straight track came from the cameras' "up".
    pub camera_up_used: bool,
    pub track_ratio: f64,
    pub camera_up_tilt_deg: Option<f64>,
    /// Residuals of camera centres against GNSS over all pairs, metres.
    pub residual_mean_m: f64,
    pub residual_median_m: f64,
    pub residual_rms_m: f64,
    pub residual_max_m: f64,
    /// The same, horizontal and vertical parts (means of absolute values), metres.
    pub horizontal_mean_m: f64,
    pub vertical_mean_m: f64,
    /// Mean residual over the inliers only, metres.
    pub inlier_residual_mean_m: f64,
    pub per_image: Vec<ImageResidual>,
}

/// One camera's residual against its GNSS position.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImageResidual {
    pub name: String,
    pub residual_m: f64,
    pub horizontal_m: f64,
    pub vertical_m: f64,
    pub inlier: bool,
}

/// Wall time of each stage, seconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timings {
    pub features: f64,
    pub matching: f64,
    pub mapping: f64,
    pub georef: f64,
    pub total: f64,
}

impl GeorefReport {
    /// Residual statistics from per-image residuals.
    pub fn stats(per_image: &[ImageResidual]) -> [f64; 7] {
        let n = per_image.len().max(1) as f64;
        let mean = per_image.iter().map(|r| r.residual_m).sum::<f64>() / n;
        let rms = (per_image.iter().map(|r| r.residual_m.powi(2)).sum::<f64>() / n).sqrt();
        let max = per_image.iter().map(|r| r.residual_m).fold(0.0, f64::max);
        let mut sorted: Vec<f64> = per_image.iter().map(|r| r.residual_m).collect();
        sorted.sort_by(f64::total_cmp);
        let median = match sorted.len() {
            0 => 0.0,
            k if k % 2 == 1 => sorted[k / 2],
            k => 0.5 * (sorted[k / 2 - 1] + sorted[k / 2]),
        };
        let h = per_image.iter().map(|r| r.horizontal_m).sum::<f64>() / n;
        let v = per_image.iter().map(|r| r.vertical_m.abs()).sum::<f64>() / n;
        let inl: Vec<f64> = per_image
            .iter()
            .filter(|r| r.inlier)
            .map(|r| r.residual_m)
            .collect();
        let inl_mean = inl.iter().sum::<f64>() / inl.len().max(1) as f64;
        [mean, median, rms, max, h, v, inl_mean]
    }
}

impl fmt::Display for ReconstructReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "model:       {} ({})",
            self.model_dir.display(),
            self.crs
        )?;
        writeln!(
            f,
            "colmap:      {} {} ({}), log {}",
            self.colmap.path.display(),
            self.colmap.version,
            if self.colmap.gpu_used { "GPU" } else { "CPU" },
            self.log_path.display()
        )?;
        writeln!(
            f,
            "images:      {} registered of {} ({} with a position from {}), {} model(s), \
             mapping attempt(s) {}",
            self.images_registered,
            self.images_total,
            self.images_with_position,
            self.position_source,
            self.models_found,
            self.mapping_attempts
        )?;
        if !self.unregistered_images.is_empty() {
            writeln!(f, "unregistered: {}", self.unregistered_images.join(", "))?;
        }
        writeln!(
            f,
            "points:      {} ({} observations, mean track {:.2}, mean reprojection error {:.3} px)",
            self.points, self.observations, self.mean_track_length, self.mean_reproj_error_px
        )?;
        let hist: Vec<String> = self
            .track_length_hist
            .iter()
            .enumerate()
            .filter(|(_, c)| **c > 0)
            .map(|(n, c)| format!("{n}:{c}"))
            .collect();
        writeln!(f, "tracks:      {}", hist.join(" "))?;
        let c = &self.camera;
        writeln!(
            f,
            "camera:      {} x{} params {:?}, prior focal {} ({}, {})",
            c.model,
            c.cameras,
            c.params
                .iter()
                .map(|p| (p * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            c.prior_focal_length_px
                .map_or("none".into(), |v| format!("{v:.1} px")),
            c.focal_source,
            if c.focal_fixed { "fixed" } else { "refined" }
        )?;
        writeln!(
            f,
            "matching:    {} pairs ({}, within {} m)",
            self.matching.pairs, self.matching.mode, self.matching.max_distance_m
        )?;
        let g = &self.georef;
        writeln!(
            f,
            "georef:      scale {:.4} m/unit, {} of {} GNSS fixes inliers{}",
            g.transform.scale,
            g.inliers,
            g.pairs,
            if g.camera_up_used {
                ", roll from camera up (straight track)"
            } else {
                ""
            }
        )?;
        writeln!(
            f,
            "residuals:   mean {:.2} m, median {:.2} m, rms {:.2} m, max {:.2} m (horizontal {:.2} m, vertical {:.2} m)",
            g.residual_mean_m,
            g.residual_median_m,
            g.residual_rms_m,
            g.residual_max_m,
            g.horizontal_mean_m,
            g.vertical_mean_m
        )?;
        let t = &self.timings_s;
        write!(
            f,
            "time:        {:.1} s (features {:.1}, matching {:.1}, mapping {:.1}, georef {:.2})",
            t.total, t.features, t.matching, t.mapping, t.georef
        )?;
        for w in &self.warnings {
            write!(f, "\nwarning:     {w}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn residual_stats() {
        let r = |v: f64, h: f64, inlier| ImageResidual {
            name: "a".into(),
            residual_m: v,
            horizontal_m: h,
            vertical_m: -(v * v - h * h).sqrt(),
            inlier,
        };
        let s = GeorefReport::stats(&[r(5.0, 3.0, true), r(1.0, 1.0, true), r(3.0, 3.0, false)]);
        assert!((s[0] - 3.0).abs() < 1e-12); // mean
        assert!((s[1] - 3.0).abs() < 1e-12); // median
        assert!((s[3] - 5.0).abs() < 1e-12); // max
        assert!((s[5] - 4.0 / 3.0).abs() < 1e-12); // vertical mean |dz|
        assert!((s[6] - 3.0).abs() < 1e-12); // inlier mean
    }
}
