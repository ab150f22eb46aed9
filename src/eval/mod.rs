//! Evaluation of a change result against the synthetic city's truth (`citydiff eval`,
//! issue 3); the last stage of the data flow, outside the pipeline proper.
//!
//! Inputs: a synthetic city folder `DIR` (from `citydiff synth`: `DIR/before`, `DIR/after`,
//! `DIR/truth/`) and a result folder `OUT_DIR` holding [`CHANGES_FILE`] in the public change
//! format ([`changes`]) and optionally [`REGISTERED_FILE`]. Output: an [`EvalReport`], which
//! serialises to `eval.json` ([`EvalReport::write_json`], [`REPORT_FILE`]) and prints as a
//! table ([`std::fmt::Display`]).
//!
//! Three groups of scores, each in its own module:
//! - [`points`]: per epoch, the confusion of changed/unchanged over non-ground points, IoU,
//!   precision, recall, F1; mIoU over both epochs; F1 of disappeared and appeared; changed
//!   objects found per kind.
//! - [`image`]: the authors' image-based protocol (paper section V-B): changed points within
//!   100 m projected into the masked images as 20 px discs, one confusion over all pixels.
//! - [`registration`]: RMS and maximum of `|registered - true|` over the after cloud.
//!
//! [`run_baseline`] computes a floor to compare against ([`baseline`]: C2C distance with and
//! without the true drift), writes its `changes.ply` and evaluates it.
//!
//! ```no_run
//! use citydiff::eval::{evaluate, EvalOptions, REPORT_FILE};
//! use std::path::Path;
//! let report = evaluate(Path::new("city"), Path::new("result"), &EvalOptions::default())?;
//! println!("{report}");
//! report.write_json(&Path::new("result").join(REPORT_FILE))?;
//! # Ok::<(), citydiff::eval::EvalError>(())
//! ```

pub mod baseline;
pub mod changes;
pub mod image;
pub mod points;
pub mod registration;
pub mod truth;

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use baseline::Baseline;
pub use changes::{
    read_changes_ply, write_changes_ply, write_changes_ply_with, ChangeKind, ChangePoint,
    ChangeSet, Epoch, CHANGES_FILE,
};
pub use image::ImageReport;
pub use points::{ClassScores, Confusion, PointReport, PredictionStats};
pub use registration::{RegistrationReport, REGISTERED_FILE};
pub use truth::{ObjectKind, Truth};

use crate::cloud::ScalarType;
use crate::io::ply::{PlyProperty, PlySource};
use crate::io::IoError;

/// File name of the report inside a result folder.
pub const REPORT_FILE: &str = "eval.json";

/// Parameters of the evaluation. Defaults are the paper's (section V-B and Table I).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalOptions {
    /// Changed points farther than this from a camera centre are not projected, metres.
    pub range_m: f64,
    /// Radius of the disc drawn for each projected point, pixels.
    pub disc_radius_px: f64,
    /// Change threshold τ_cd of the C2C baselines, metres (default: the comparison's).
    pub tau_cd_m: f64,
    /// Fraction of an object's points that must be flagged for it to count as found.
    pub object_found_fraction: f64,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            range_m: 100.0,
            disc_radius_px: 20.0,
            tau_cd_m: crate::config::CompareConfig::default().tau_cd_m,
            object_found_fraction: 0.3,
        }
    }
}

impl EvalOptions {
    /// The options of a configuration (`[eval]` and `compare.tau_cd_m`).
    pub fn from_config(cfg: &crate::config::Config) -> Self {
        EvalOptions {
            range_m: cfg.eval.range_m,
            disc_radius_px: cfg.eval.disc_radius_px,
            tau_cd_m: cfg.compare.tau_cd_m,
            object_found_fraction: cfg.eval.object_found_fraction,
        }
    }

    /// Checks the ranges the types cannot express.
    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |name: &'static str, value: f64, msg: &'static str| {
            Err(EvalError::Options {
                name,
                value: value.to_string(),
                msg,
            })
        };
        if !(self.range_m.is_finite() && self.range_m > 0.0) {
            return bad(
                "range_m",
                self.range_m,
                "must be a positive number of metres",
            );
        }
        if !(self.disc_radius_px.is_finite()
            && self.disc_radius_px >= 0.0
            && self.disc_radius_px <= 1e4)
        {
            return bad(
                "disc_radius_px",
                self.disc_radius_px,
                "must be in [0, 10000] pixels",
            );
        }
        if !(self.tau_cd_m.is_finite() && self.tau_cd_m > 0.0) {
            return bad(
                "tau_cd_m",
                self.tau_cd_m,
                "must be a positive number of metres",
            );
        }
        if !(self.object_found_fraction > 0.0 && self.object_found_fraction <= 1.0) {
            return bad(
                "object_found_fraction",
                self.object_found_fraction,
                "must be in (0, 1]",
            );
        }
        Ok(())
    }
}

/// Errors of the evaluation. Every variant names the file (and line where there is one).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("cannot open {path}: {source}")]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("read error at line {line} of {path}: {source}")]
    Read {
        path: PathBuf,
        line: u64,
        source: std::io::Error,
    },
    #[error("{msg} at line {line} of {path}")]
    Csv {
        path: PathBuf,
        line: u64,
        msg: String,
    },
    #[error("{msg} in {path}")]
    Json { path: PathBuf, msg: String },
    #[error("mask {path}: {msg}")]
    Mask { path: PathBuf, msg: String },
    #[error("missing {what}: {path}")]
    Missing { path: PathBuf, what: &'static str },
    #[error("{msg} ({path})")]
    Inconsistent { path: PathBuf, msg: String },
    #[error("eval option {name} = {value} {msg}")]
    Options {
        name: &'static str,
        value: String,
        msg: &'static str,
    },
}

/// The scores of one result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// The synthetic city folder.
    pub truth: String,
    /// The result folder.
    pub result: String,
    /// What was scored: "result", or "baseline c2c" / "baseline oracle".
    pub method: String,
    pub options: EvalOptions,
    pub predictions: PredictionStats,
    pub points: PointReport,
    /// The same scores with the changed points whose place the other traversal never
    /// looked at left out (no two-drive method can know of them); `None` when the truth
    /// does not say (`other_seen` column absent).
    pub points_observable: Option<PointReport>,
    /// `None` when the truth has no masks.
    pub image: Option<ImageReport>,
    /// `None` when the result has no `after_registered.ply`.
    pub registration: Option<RegistrationReport>,
    /// Things the reader of the scores should know (corrupt ids, skipped parts).
    pub warnings: Vec<String>,
}

impl EvalReport {
    /// Writes the report as pretty JSON at `path`, atomically.
    pub fn write_json(&self, path: &Path) -> Result<(), IoError> {
        crate::io::write_atomic(path, |w| {
            serde_json::to_writer_pretty(&mut *w, self).map_err(std::io::Error::other)?;
            std::io::Write::write_all(w, b"\n")
        })
    }
}

/// Scores the result in `result_dir` against the synthetic city `truth_root`.
///
/// Reads `truth_root/truth/`, `result_dir/changes.ply`, the masks and their poses, and, when
/// present, `result_dir/after_registered.ply` with the after model `truth_root/after` for the
/// unregistered reference. Writes nothing.
pub fn evaluate(
    truth_root: &Path,
    result_dir: &Path,
    opts: &EvalOptions,
) -> Result<EvalReport, EvalError> {
    opts.validate()?;
    let truth = Truth::read(truth_root)?;
    let changes_path = result_dir.join(CHANGES_FILE);
    if !changes_path.is_file() {
        return Err(EvalError::Missing {
            path: changes_path,
            what: "change result",
        });
    }
    let changes = read_changes_ply(&changes_path)?;
    evaluate_changes(&truth, truth_root, result_dir, &changes, "result", opts)
}

/// Computes the baseline `kind` on the synthetic city `truth_root`, writes its
/// `changes.ply` and `after_registered.ply` (the after cloud as the baseline compared it:
/// stored positions for c2c, true ones for oracle) into `out_dir` (created if needed), and
/// evaluates them.
pub fn run_baseline(
    truth_root: &Path,
    kind: Baseline,
    out_dir: &Path,
    opts: &EvalOptions,
) -> Result<EvalReport, EvalError> {
    opts.validate()?;
    let truth = Truth::read(truth_root)?;
    let (before, mut after) = baseline::read_models(truth_root)?;
    if kind == Baseline::Oracle {
        baseline::undo_drift(
            &mut after,
            truth.epoch(Epoch::After),
            &truth_root.join("after"),
        )?;
    }
    let changes = baseline::c2c_changes(&before, &after, opts.tau_cd_m);
    std::fs::create_dir_all(out_dir).map_err(|source| IoError::Write {
        path: out_dir.into(),
        source,
    })?;
    write_changes_ply(&out_dir.join(CHANGES_FILE), &changes)?;
    // The baseline's "registration": none for c2c, the true positions for oracle; scored
    // like a method's warp so that the report shows the drift the baseline leaves.
    let props = [
        PlyProperty::new("x", ScalarType::F64, PlySource::X),
        PlyProperty::new("y", ScalarType::F64, PlySource::Y),
        PlyProperty::new("z", ScalarType::F64, PlySource::Z),
        PlyProperty::new("point_id", ScalarType::U32, PlySource::PointId),
    ];
    crate::io::ply::write_ply(&out_dir.join(REGISTERED_FILE), &after, &props, &[])?;
    let method = format!("baseline {}", kind.name());
    evaluate_changes(&truth, truth_root, out_dir, &changes, &method, opts)
}

/// Median distance, metres, from a result's changed points to the truth's points of the same
/// ids above which the result is taken for another city's: the misalignment the synthetic
/// drift leaves is a few metres, another city's point of the same id lies anywhere.
const OTHER_CITY_MEDIAN_M: f64 = 25.0;

/// Refuses a result that is not of this truth's city: most of its ids unknown to the truth,
/// or its points far from the truth's points of the same ids (two synthetic cities share id
/// ranges and coordinates, so the ids alone do not tell).
fn check_same_city(truth: &Truth, changes: &ChangeSet, path: &Path) -> Result<(), EvalError> {
    let mut unknown = 0usize;
    let mut dist_m = Vec::new();
    for p in &changes.points {
        let t = &truth.epochs[p.epoch.index()];
        match t.index_of(p.point_id) {
            Some(i) => {
                let q = t.true_xyz[i];
                let d_sq: f64 = (0..3).map(|a| (p.xyz[a] - q[a]).powi(2)).sum();
                dist_m.push(d_sq.sqrt());
            }
            None => unknown += 1,
        }
    }
    let n = changes.points.len();
    if n > 0 && unknown * 2 > n {
        return Err(EvalError::Inconsistent {
            path: path.into(),
            msg: format!(
                "{unknown} of its {n} points have ids the truth does not have: a result of another city?"
            ),
        });
    }
    if dist_m.len() >= 20 {
        let mid = dist_m.len() / 2;
        let (_, median, _) = dist_m.select_nth_unstable_by(mid, f64::total_cmp);
        if *median > OTHER_CITY_MEDIAN_M {
            return Err(EvalError::Inconsistent {
                path: path.into(),
                msg: format!(
                    "its points lie a median {:.1} m from the truth's points of the same ids \
                     (a few metres are the drift): a result of another city?",
                    *median
                ),
            });
        }
    }
    Ok(())
}

fn evaluate_changes(
    truth: &Truth,
    truth_root: &Path,
    result_dir: &Path,
    changes: &ChangeSet,
    method: &str,
    opts: &EvalOptions,
) -> Result<EvalReport, EvalError> {
    let changes_path = result_dir.join(CHANGES_FILE);
    check_same_city(truth, changes, &changes_path)?;
    let (points, points_observable, predictions, mut warnings) = points::score_points(
        truth,
        changes,
        opts.object_found_fraction,
        &changes_path.display().to_string(),
    );
    let image = match truth.read_pairs()? {
        Some(pairs) => Some(image::score_images(truth, &pairs, changes, opts)?),
        None => {
            warnings.push(format!(
                "no image-level scores: {} is absent",
                truth.pairs_path().display()
            ));
            None
        }
    };
    let registered = result_dir.join(REGISTERED_FILE);
    let registration = if registered.is_file() {
        let after_truth = truth.epoch(Epoch::After);
        let reg = registration::position_errors(&registered, after_truth)?;
        // As for changes.ply: a registered cloud of another city (a folder put together
        // from two runs) would give a registration error of tens of metres.
        let foreign = reg.unknown_ids > reg.matched
            || (reg.matched >= 20 && reg.median_m.is_some_and(|m| m > OTHER_CITY_MEDIAN_M));
        if foreign {
            return Err(EvalError::Inconsistent {
                path: registered,
                msg: format!(
                    "{} of its points have ids the truth lacks and the {} it shares lie a median \
                     {:.1} m from the truth's (a few metres are the drift): a registered cloud \
                     of another city?",
                    reg.unknown_ids,
                    reg.matched,
                    reg.median_m.unwrap_or(f64::NAN)
                ),
            });
        }
        if reg.unknown_ids > 0 || reg.missing > 0 {
            warnings.push(format!(
                "{}: {} points with ids not in the truth, {} non-ground after points absent",
                registered.display(),
                reg.unknown_ids,
                reg.missing
            ));
        }
        let model = truth_root.join("after");
        let unregistered = if crate::io::colmap::is_model_dir(&model) {
            Some(registration::position_errors(&model, after_truth)?)
        } else {
            warnings.push(format!(
                "no unregistered reference: {} is not a COLMAP model",
                model.display()
            ));
            None
        };
        Some(RegistrationReport {
            registered: reg,
            unregistered,
        })
    } else {
        None
    };
    Ok(EvalReport {
        truth: truth_root.display().to_string(),
        result: result_dir.display().to_string(),
        method: method.into(),
        options: *opts,
        predictions,
        points,
        points_observable,
        image,
        registration,
        warnings,
    })
}

/// A score with three decimals, `-` where undefined.
struct S(Option<f64>);

impl fmt::Display for S {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let w = f.width().unwrap_or(0);
        match self.0 {
            Some(v) => write!(f, "{:>w$}", format!("{v:.3}")),
            None => write!(f, "{:>w$}", "-"),
        }
    }
}

impl fmt::Display for EvalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let p = &self.points;
        let [b, a] = &p.epochs;
        writeln!(
            f,
            "evaluation of {} ({}) against {}",
            self.result, self.method, self.truth
        )?;
        writeln!(
            f,
            "changed points in result: {} ({} before, {} after)",
            self.predictions.total, self.predictions.per_epoch[0], self.predictions.per_epoch[1]
        )?;
        writeln!(f)?;
        writeln!(f, "point level (non-ground points)      before      after")?;
        writeln!(
            f,
            "  points                         {:>10} {:>10}",
            b.points, a.points
        )?;
        writeln!(
            f,
            "  changed in truth               {:>10} {:>10}",
            b.changed, a.changed
        )?;
        writeln!(
            f,
            "  flagged by result              {:>10} {:>10}",
            b.flagged, a.flagged
        )?;
        type Row = (&'static str, fn(&ClassScores) -> Option<f64>);
        let rows: [Row; 6] = [
            ("IoU change", |s| s.iou_change),
            ("IoU no change", |s| s.iou_no_change),
            ("mIoU", |s| s.miou),
            ("precision", |s| s.precision),
            ("recall", |s| s.recall),
            ("F1 change", |s| s.f1),
        ];
        for (name, get) in rows {
            writeln!(
                f,
                "  {name:<30} {:>10} {:>10}",
                S(get(&b.scores)),
                S(get(&a.scores))
            )?;
        }
        writeln!(
            f,
            "  {:<30} {:>10} {:>10}",
            "F1 disappeared / appeared",
            S(p.f1_disappeared),
            S(p.f1_appeared)
        )?;
        writeln!(f, "  mIoU over both epochs          {:>10}", S(p.miou))?;
        writeln!(f)?;
        let o = &p.objects;
        writeln!(
            f,
            "changed objects found (>= {:.0}% of their points flagged)",
            o.found_fraction * 100.0
        )?;
        writeln!(f, "  kind          changed   found    rate   no points")?;
        for k in &o.per_kind {
            let c = &k.counts;
            writeln!(
                f,
                "  {:<12} {:>8} {:>7} {:>7} {:>11}",
                k.kind.name(),
                c.changed,
                c.found,
                S(c.found_rate()),
                c.without_points
            )?;
        }
        let c = &o.overall;
        writeln!(
            f,
            "  {:<12} {:>8} {:>7} {:>7} {:>11}",
            "all",
            c.changed,
            c.found,
            S(c.found_rate()),
            c.without_points
        )?;
        writeln!(f)?;
        writeln!(
            f,
            "false alarms (unchanged points flagged; 'none there': on objects the other epoch has no point of)"
        )?;
        writeln!(
            f,
            "  kind          before  of points  none there      after  of points  none there"
        )?;
        let [b, a] = &p.epochs;
        for (fb, fa) in b.false_alarms.iter().zip(&a.false_alarms) {
            if fb.points + fa.points == 0 {
                continue;
            }
            writeln!(
                f,
                "  {:<12} {:>7} {:>10} {:>11} {:>10} {:>10} {:>11}",
                fb.kind.name(),
                fb.flagged,
                fb.points,
                fb.flagged_other_epoch_empty,
                fa.flagged,
                fa.points,
                fa.flagged_other_epoch_empty
            )?;
        }
        writeln!(f)?;
        if let Some(q) = &self.points_observable {
            writeln!(
                f,
                "observable changes only (the other drive looked at the place; {} and {} changed points left out)",
                p.epochs[0].changed - q.epochs[0].changed,
                p.epochs[1].changed - q.epochs[1].changed
            )?;
            writeln!(
                f,
                "  mIoU {}   F1 disappeared {}   F1 appeared {}",
                S(q.miou),
                S(q.f1_disappeared),
                S(q.f1_appeared)
            )?;
            let found: Vec<String> = q
                .objects
                .per_kind
                .iter()
                .filter(|k| k.counts.changed > 0)
                .map(|k| format!("{} {}/{}", k.kind.name(), k.counts.found, k.counts.changed))
                .collect();
            writeln!(
                f,
                "  objects found {}/{} ({})",
                q.objects.overall.found,
                q.objects.overall.changed,
                found.join(", ")
            )?;
            writeln!(f)?;
        }
        match &self.image {
            Some(im) => {
                writeln!(
                    f,
                    "image level ({} pairs, {} images, {} px; {:.0} m range, {:.0} px discs)",
                    im.pairs,
                    im.images,
                    im.pixels,
                    self.options.range_m,
                    self.options.disc_radius_px
                )?;
                let s = &im.scores;
                writeln!(
                    f,
                    "  IoU change {}   IoU no change {}   mIoU {}   F1 change {}",
                    S(s.iou_change),
                    S(s.iou_no_change),
                    S(s.miou),
                    S(s.f1)
                )?;
            }
            None => writeln!(f, "image level: not evaluated (no masks)")?,
        }
        if let Some(r) = &self.registration {
            writeln!(f)?;
            writeln!(
                f,
                "registration (after cloud, non-ground)   points     RMS m     max m"
            )?;
            let row = |f: &mut fmt::Formatter<'_>, name: &str, e: &registration::ErrorStats| {
                writeln!(
                    f,
                    "  {name:<36} {:>8} {:>9} {:>9}",
                    e.points,
                    S(e.rms_m),
                    S(e.max_m)
                )
            };
            row(f, "registered", &r.registered)?;
            if let Some(u) = &r.unregistered {
                row(f, "before registration", u)?;
            }
        }
        if !self.warnings.is_empty() {
            writeln!(f)?;
            for w in &self.warnings {
                writeln!(f, "warning: {w}")?;
            }
        }
        Ok(())
    }
}
