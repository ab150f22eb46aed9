//! The baselines the method must clear (issue 3): plain cloud-to-cloud (C2C) distance.
//!
//! Where it sits: `citydiff eval --baseline` ([`super::run_baseline`]): after the truth is
//! read ([`super::truth`]) it computes a change set from the synthetic city's own models,
//! which is written as `changes.ply` ([`super::changes`]) and scored like a result.
//!
//! `c2c`: every point of the before cloud whose nearest neighbour in the after cloud is
//! farther than τ_cd is disappeared, and every after point farther than τ_cd from the before
//! cloud is appeared. Full clouds, no registration, no ground removal. `oracle`: the same with
//! the after cloud at its true positions (the truth's `true_*`), i.e. with the drift undone
//! perfectly; its appeared points are written at those positions.
//!
//! The kd-trees (kiddo's immutable tree) hold positions relative to a local origin (the
//! minimum corner of the before cloud), so that UTM-sized coordinates cost no precision in the
//! tree's arithmetic; the queries run in parallel with rayon and keep input order.

use std::path::Path;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::Serialize;

use super::changes::{ChangeKind, ChangePoint, ChangeSet, Epoch};
use super::truth::EpochTruth;
use super::EvalError;
use crate::cloud::Cloud;

/// Which baseline to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    /// Cloud-to-cloud distance, no registration.
    C2c,
    /// Cloud-to-cloud distance after undoing the true drift.
    Oracle,
}

impl Baseline {
    /// Lowercase name ("c2c", "oracle").
    pub fn name(self) -> &'static str {
        match self {
            Baseline::C2c => "c2c",
            Baseline::Oracle => "oracle",
        }
    }
}

/// The before and after clouds (positions and point ids) a baseline compares.
pub(crate) fn read_models(root: &Path) -> Result<(Cloud, Cloud), EvalError> {
    let read = |name: &str| -> Result<Cloud, EvalError> {
        let dir = root.join(name);
        if !dir.is_dir() {
            return Err(EvalError::Missing {
                path: dir,
                what: "SfM model of the synthetic city",
            });
        }
        Ok(crate::io::read_all(&dir, &crate::io::ReadOptions::default())?.1)
    };
    Ok((read("before")?, read("after")?))
}

/// Replaces the positions of `after` by their true positions from `truth`.
pub(crate) fn undo_drift(
    after: &mut Cloud,
    truth: &EpochTruth,
    model: &Path,
) -> Result<(), EvalError> {
    for (p, &id) in after.xyz.iter_mut().zip(&after.point_id) {
        let i = truth.index_of(id).ok_or_else(|| EvalError::Inconsistent {
            path: truth.path.clone(),
            msg: format!(
                "point {id} of the model {} has no truth row",
                model.display()
            ),
        })?;
        *p = truth.true_xyz[i];
    }
    Ok(())
}

/// Distance from each of `queries` to its nearest neighbour in `reference`, metres;
/// infinite when `reference` is empty. Positions are taken relative to `origin`.
pub fn nearest_distances(
    queries: &[[f64; 3]],
    reference: &[[f64; 3]],
    origin: [f64; 3],
) -> Vec<f64> {
    if reference.is_empty() {
        return vec![f64::INFINITY; queries.len()];
    }
    let rel = |p: &[f64; 3]| [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
    let pts: Vec<[f64; 3]> = reference.iter().map(rel).collect();
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts);
    queries
        .par_iter()
        .map(|q| {
            tree.nearest_one::<SquaredEuclidean>(&rel(q))
                .distance
                .sqrt()
        })
        .collect()
}

/// C2C changes between `before` and `after` (both in the before frame) at threshold
/// `tau_cd_m`: a point is changed when its distance to the other cloud exceeds it.
pub fn c2c_changes(before: &Cloud, after: &Cloud, tau_cd_m: f64) -> ChangeSet {
    let origin = before
        .bounds()
        .or_else(|| after.bounds())
        .map_or([0.0; 3], |b| b.min);
    let d_before = nearest_distances(&before.xyz, &after.xyz, origin);
    let d_after = nearest_distances(&after.xyz, &before.xyz, origin);
    let mut set = ChangeSet::default();
    for (epoch, cloud, dist) in [
        (Epoch::Before, before, &d_before),
        (Epoch::After, after, &d_after),
    ] {
        let change: ChangeKind = epoch.expected_change();
        for ((p, &id), &d) in cloud.xyz.iter().zip(&cloud.point_id).zip(dist) {
            if d > tau_cd_m {
                set.points.push(ChangePoint {
                    xyz: *p,
                    epoch,
                    point_id: id,
                    change,
                    response_m: d as f32,
                    region: -1,
                });
            }
        }
    }
    set
}
