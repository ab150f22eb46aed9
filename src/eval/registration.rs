//! Registration scores: how far the result's warped after cloud (`after_registered.ply`)
//! is from the true positions, over the after cloud's non-ground points, beside the same
//! figure before registration (the stored after model against the truth) for reference.
//!
//! Where it sits: part of `citydiff eval` ([`super::evaluate`]), after the truth is read
//! ([`super::truth`]), beside [`super::points`] and [`super::image`]; it reads the result
//! folder's `after_registered.ply` (from `detect`'s stitch, or a baseline's).
//!
//! The error of a point is `|registered - true|` (metres), `true` being the truth CSV's
//! `true_x, true_y, true_z`: the stored position with the misalignment removed.

use std::path::Path;

use serde::Serialize;

use super::truth::EpochTruth;
use super::EvalError;
use crate::cloud::Cloud;
use crate::io::{self, ReadOptions};

/// File name of the warped after cloud inside a result folder.
pub const REGISTERED_FILE: &str = "after_registered.ply";

/// Position error statistics over a set of points, metres.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ErrorStats {
    /// Non-ground points scored.
    pub points: u64,
    /// Root mean square of the error, metres (`None` without points).
    pub rms_m: Option<f64>,
    /// Largest error, metres.
    pub max_m: Option<f64>,
    /// Points of the file whose id is not in the truth.
    pub unknown_ids: u64,
    /// Non-ground truth points the file does not hold.
    pub missing: u64,
    /// Median error over every point whose id the truth has, ground included, metres
    /// (`None` without such points); tells a cloud of another city.
    #[serde(skip)]
    pub median_m: Option<f64>,
    /// Points whose id the truth has, ground included (what `median_m` is taken over).
    #[serde(skip)]
    pub matched: u64,
}

/// Registration error after and before registration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RegistrationReport {
    /// `after_registered.ply` against the truth.
    pub registered: ErrorStats,
    /// The stored after model against the truth (`None` when `DIR/after` is absent).
    pub unregistered: Option<ErrorStats>,
}

/// Streams the cloud at `path` and scores its positions against `truth` by point id.
pub fn position_errors(path: &Path, truth: &EpochTruth) -> Result<ErrorStats, EvalError> {
    let mut reader = io::open(path, &ReadOptions::default())?;
    let mut seen = vec![false; truth.len()];
    let mut chunk = Cloud::default();
    let (mut sum_sq, mut max, mut points, mut unknown) = (0.0f64, 0.0f64, 0u64, 0u64);
    let mut errors_m: Vec<f32> = Vec::new();
    while reader.read_chunk(&mut chunk, io::DEFAULT_CHUNK_POINTS)? > 0 {
        for (p, &id) in chunk.xyz.iter().zip(&chunk.point_id) {
            let Some(i) = truth.index_of(id) else {
                unknown += 1;
                continue;
            };
            let t = truth.true_xyz[i];
            let d2 = (p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2);
            // Ground included: a cloud of another model whose ids all fall on the truth's
            // ground (COLMAP numbers its points from 1, as the synthetic city does) is still
            // told by its distances.
            errors_m.push(d2.sqrt() as f32);
            if truth.ground[i] || seen[i] {
                continue;
            }
            seen[i] = true;
            sum_sq += d2;
            max = max.max(d2.sqrt());
            points += 1;
        }
    }
    let non_ground = truth.ground.iter().filter(|&&g| !g).count() as u64;
    let mid = errors_m.len() / 2;
    let median_m = (!errors_m.is_empty())
        .then(|| f64::from(*errors_m.select_nth_unstable_by(mid, f32::total_cmp).1));
    Ok(ErrorStats {
        median_m,
        matched: errors_m.len() as u64,
        points,
        rms_m: (points > 0).then(|| (sum_sq / points as f64).sqrt()),
        max_m: (points > 0).then_some(max),
        unknown_ids: unknown,
        missing: non_ground - points,
    })
}
