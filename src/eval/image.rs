//! Image-level scores: the authors' released protocol (paper section V-B).
//!
//! Where it sits: part of `citydiff eval` ([`super::evaluate`]), after the truth
//! ([`super::truth`]) and the result's `changes.ply` ([`super::changes`]) are read, beside
//! [`super::points`] and [`super::registration`].
//!
//! For each pair of `truth/masks/pairs.json`, with the true poses of `truth/mask_cameras/`:
//! the result's disappeared points are drawn into the before image and its appeared points
//! into the after image. A point is drawn when it lies within
//! [`super::EvalOptions::range_m`] of the camera centre and in front of the camera; it is
//! projected with the camera model and drawn as a filled disc of
//! [`super::EvalOptions::disc_radius_px`], with no occlusion test. One confusion matrix over
//! all pixels of all evaluated images is compared against the ground-truth masks.
//!
//! # Pixel convention
//!
//! COLMAP's: the centre of the top-left pixel is at (0.5, 0.5). Pixel (col, row) belongs to
//! the disc around (u, v) when `(col + 0.5 - u)² + (row + 0.5 - v)² <= r²`. Discs of points
//! projecting outside the image are drawn where they overlap it. A mask pixel is changed when
//! its grey value is at least 128 (the masks are written with 0 and 255).

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use super::changes::{ChangeKind, ChangeSet};
use super::points::{ClassScores, Confusion};
use super::truth::{MaskPair, Truth};
use super::{EvalError, EvalOptions};
use crate::camera::Camera;
use crate::sfm::{Image, SfmModel};

/// The folder of the true poses of the masked images, inside `DIR/truth`.
pub const MASK_CAMERAS_DIR: &str = "mask_cameras";

/// Image-level scores over all evaluated images.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImageReport {
    /// Pairs evaluated.
    pub pairs: u64,
    /// Images evaluated (two per pair).
    pub images: u64,
    /// Pixels in all evaluated images.
    pub pixels: u64,
    /// Changed points whose disc touches the image, summed over images (a point can be drawn
    /// in several).
    pub points_drawn: u64,
    /// One confusion over all pixels.
    pub scores: ClassScores,
}

/// A one-byte-per-pixel change map (0 or 1), row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChangeMap {
    pub width: usize,
    pub height: usize,
    /// `width * height` values, 1 = changed.
    pub pixels: Vec<u8>,
}

impl ChangeMap {
    /// An all-unchanged map.
    pub fn new(width: usize, height: usize) -> Self {
        ChangeMap {
            width,
            height,
            pixels: vec![0; width * height],
        }
    }

    /// Marks the filled disc of radius `radius_px` around (u, v) (see the module docs for
    /// the pixel convention), clipped to the image. Returns whether any pixel of the image
    /// lies in the disc.
    pub fn draw_disc(&mut self, u: f64, v: f64, radius_px: f64) -> bool {
        if !(u.is_finite() && v.is_finite() && radius_px >= 0.0) || self.width == 0 {
            return false;
        }
        let r2 = radius_px * radius_px;
        let row_lo = (v - radius_px - 0.5).ceil().max(0.0);
        let row_hi = (v + radius_px - 0.5).floor().min(self.height as f64 - 1.0);
        if row_lo > row_hi {
            return false;
        }
        let w_max = self.width as f64 - 1.0;
        let mut touched = false;
        for row in row_lo as usize..=row_hi as usize {
            let dy = row as f64 + 0.5 - v;
            let h2 = r2 - dy * dy;
            if h2 < 0.0 {
                continue;
            }
            let half = h2.sqrt();
            let lo = (u - half - 0.5).ceil().max(0.0);
            let hi = (u + half - 0.5).floor().min(w_max);
            if lo > hi {
                continue;
            }
            let start = row * self.width;
            self.pixels[start + lo as usize..=start + hi as usize].fill(1);
            touched = true;
        }
        touched
    }

    /// Number of changed pixels.
    pub fn count(&self) -> u64 {
        self.pixels.iter().map(|&p| u64::from(p)).sum()
    }

    /// The confusion of this map (prediction) against `truth` (same size).
    pub fn confusion(&self, truth: &ChangeMap) -> Confusion {
        let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
        for (&p, &t) in self.pixels.iter().zip(&truth.pixels) {
            tp += u64::from(p & t);
            fp += u64::from(p & !t & 1);
            fn_ += u64::from(!p & t & 1);
        }
        let total = self.pixels.len().min(truth.pixels.len()) as u64;
        Confusion {
            tp,
            fp,
            fn_,
            tn: total - tp - fp - fn_,
        }
    }
}

/// Reads a ground-truth mask PNG (8- or 16-bit grey, with or without alpha, or palette) as
/// a change map, refusing one whose size is not `width` x `height` before decoding it.
pub fn read_mask_png(path: &Path, width: u64, height: u64) -> Result<ChangeMap, EvalError> {
    let bad = |msg: String| EvalError::Mask {
        path: path.into(),
        msg,
    };
    let f = File::open(path).map_err(|source| EvalError::Open {
        path: path.into(),
        source,
    })?;
    let mut decoder = png::Decoder::new(BufReader::new(f));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder
        .read_info()
        .map_err(|e| bad(format!("not a readable PNG: {e}")))?;
    let (w, h) = {
        let info = reader.info();
        (u64::from(info.width), u64::from(info.height))
    };
    if (w, h) != (width, height) {
        return Err(bad(format!(
            "mask is {w} x {h} px but its camera is {width} x {height} px"
        )));
    }
    let (color, _) = reader.output_color_type();
    let channels = match color {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        other => return Err(bad(format!("mask must be a grey image, found {other:?}"))),
    };
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(format!("corrupt PNG data: {e}")))?;
    let (w, h) = (w as usize, h as usize);
    let line = frame.line_size;
    if line < w * channels || buf.len() < line * h {
        return Err(bad("PNG frame smaller than its header says".into()));
    }
    let mut map = ChangeMap::new(w, h);
    for row in 0..h {
        let src = &buf[row * line..row * line + w * channels];
        let dst = &mut map.pixels[row * w..(row + 1) * w];
        for (d, px) in dst.iter_mut().zip(src.chunks_exact(channels)) {
            *d = u8::from(px[0] >= 128);
        }
    }
    Ok(map)
}

/// Draws the points of `changes` with change `kind` into a map of `camera`'s size, as seen
/// from `image` (see the module docs). Returns the map and the number of points whose disc
/// touches the image.
pub fn render_changes(
    changes: &ChangeSet,
    kind: ChangeKind,
    image: &Image,
    camera: &Camera,
    opts: &EvalOptions,
) -> (ChangeMap, u64) {
    let mut map = ChangeMap::new(camera.width as usize, camera.height as usize);
    let c = image.pose.center();
    let range2 = opts.range_m * opts.range_m;
    let mut drawn = 0;
    let pose = image.pose.prepared();
    for p in changes.points.iter().filter(|p| p.change == kind) {
        let d = [p.xyz[0] - c[0], p.xyz[1] - c[1], p.xyz[2] - c[2]];
        if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > range2 {
            continue;
        }
        let pc = pose.cam_from_world(p.xyz);
        if pc[2] <= 0.0 {
            continue;
        }
        if let Some([u, v]) = camera.project(pc) {
            drawn += u64::from(map.draw_disc(u, v, opts.disc_radius_px));
        }
    }
    (map, drawn)
}

/// One image to evaluate.
struct Job<'a> {
    image: &'a Image,
    camera: &'a Camera,
    mask: PathBuf,
    kind: ChangeKind,
}

/// Scores `changes` on every pair, in parallel over images (integer sums: deterministic).
pub(crate) fn score_images(
    truth: &Truth,
    pairs: &[MaskPair],
    changes: &ChangeSet,
    opts: &EvalOptions,
) -> Result<ImageReport, EvalError> {
    let cams_dir = truth.dir.join(MASK_CAMERAS_DIR);
    if !cams_dir.is_dir() {
        return Err(EvalError::Missing {
            path: cams_dir,
            what: "true poses of the masked images (a COLMAP text model)",
        });
    }
    let model: SfmModel = crate::io::colmap::read_model(&cams_dir)?;
    let by_name: std::collections::HashMap<&str, &Image> = model
        .images
        .values()
        .map(|i| (i.name.as_str(), i))
        .collect();
    let pairs_path = truth.pairs_path();
    let mut jobs = Vec::with_capacity(pairs.len() * 2);
    for (n, pair) in pairs.iter().enumerate() {
        for (name, mask, kind) in [
            (
                &pair.before_image,
                &pair.before_mask,
                ChangeKind::Disappeared,
            ),
            (&pair.after_image, &pair.after_mask, ChangeKind::Appeared),
        ] {
            let image = by_name
                .get(name.as_str())
                .copied()
                .ok_or_else(|| EvalError::Json {
                    path: pairs_path.clone(),
                    msg: format!(
                        "pair {n} names the image {name:?}, which {} does not hold",
                        cams_dir.display()
                    ),
                })?;
            let camera =
                model
                    .cameras
                    .get(&image.camera_id)
                    .ok_or_else(|| EvalError::Inconsistent {
                        path: cams_dir.clone(),
                        msg: format!(
                            "image {name:?} names the missing camera {}",
                            image.camera_id
                        ),
                    })?;
            jobs.push(Job {
                image,
                camera,
                mask: truth.dir.join(mask),
                kind,
            });
        }
    }
    let per_image: Vec<Result<(Confusion, u64, u64), EvalError>> = jobs
        .par_iter()
        .map(|job| {
            let gt = read_mask_png(&job.mask, job.camera.width, job.camera.height)?;
            let (pred, drawn) = render_changes(changes, job.kind, job.image, job.camera, opts);
            Ok((pred.confusion(&gt), drawn, gt.pixels.len() as u64))
        })
        .collect();
    let mut conf = Confusion::default();
    let (mut drawn, mut pixels) = (0u64, 0u64);
    for r in per_image {
        let (c, d, p) = r?;
        conf = conf.merged(&c);
        drawn += d;
        pixels += p;
    }
    Ok(ImageReport {
        pairs: pairs.len() as u64,
        images: jobs.len() as u64,
        pixels,
        points_drawn: drawn,
        scores: conf.scores(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disc_pixel_counts_match_hand_counts() {
        // Centred on a pixel centre: the lattice points of a radius-3 circle, 29.
        let mut m = ChangeMap::new(20, 20);
        m.draw_disc(10.5, 10.5, 3.0);
        assert_eq!(m.count(), 29);
        // Centred on a pixel corner: offsets ±0.5, ±1.5, ±2.5; 8 per quadrant.
        let mut m = ChangeMap::new(20, 20);
        m.draw_disc(10.0, 10.0, 3.0);
        assert_eq!(m.count(), 32);
        // Clipped at the image corner: one quadrant.
        let mut m = ChangeMap::new(20, 20);
        m.draw_disc(0.0, 0.0, 3.0);
        assert_eq!(m.count(), 8);
        // Entirely outside, radius zero on a centre, non-finite: 0, 1, 0.
        let mut m = ChangeMap::new(20, 20);
        assert!(!m.draw_disc(-10.0, 5.0, 3.0));
        assert_eq!(m.count(), 0);
        // Just outside: the nearest pixel centre (0.5, 5.5) is 3.01 px away.
        assert!(!m.draw_disc(-2.51, 5.5, 3.0));
        assert!(m.draw_disc(-2.49, 5.5, 3.0));
        assert_eq!(m.count(), 1);
        assert!(m.draw_disc(4.5, 4.5, 0.0));
        assert_eq!(m.count(), 2);
        assert_eq!(m.pixels[4 * 20 + 4], 1);
        assert!(!m.draw_disc(f64::NAN, 4.0, 3.0));
        assert_eq!(m.count(), 2);
    }

    #[test]
    fn confusion_of_maps() {
        let mut pred = ChangeMap::new(4, 2);
        let mut gt = ChangeMap::new(4, 2);
        pred.pixels.copy_from_slice(&[1, 1, 0, 0, 1, 0, 0, 0]);
        gt.pixels.copy_from_slice(&[1, 0, 1, 0, 1, 0, 0, 1]);
        let c = pred.confusion(&gt);
        assert_eq!((c.tp, c.fp, c.fn_, c.tn), (2, 1, 2, 3));
    }

    #[test]
    fn overlapping_discs_count_once() {
        let mut m = ChangeMap::new(30, 30);
        m.draw_disc(10.5, 10.5, 3.0);
        m.draw_disc(10.5, 10.5, 3.0);
        m.draw_disc(11.5, 10.5, 3.0);
        // The second disc, one pixel to the right, adds one column of 7 pixels.
        assert_eq!(m.count(), 29 + 7);
    }
}
