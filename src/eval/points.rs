//! Point-level scores: the result's `(epoch, point_id)` flags against the truth CSVs, on
//! non-ground points only, and the changed objects found.
//!
//! Where it sits: part of `citydiff eval` ([`super::evaluate`]), after the truth
//! ([`super::truth`]) and the result's `changes.ply` ([`super::changes`]) are read, beside
//! [`super::image`] and [`super::registration`].
//!
//! A truth point is *changed* when its `changed` column is 1; it is *predicted* changed when
//! `changes.ply` holds its `(epoch, point_id)`. Per epoch this gives one confusion matrix of
//! the changed class. An object counts as *found* when at least
//! [`super::EvalOptions::object_found_fraction`] of its (non-ground) points in the epoch it
//! exists in are flagged. One pass over the predictions and one over the truth: linear.

use std::collections::HashSet;

use serde::Serialize;

use super::changes::{ChangeSet, Epoch};
use super::truth::{ObjectKind, Truth, REPORT_KINDS};

/// A binary confusion matrix; the positive class is "changed".
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Confusion {
    /// Changed and predicted changed.
    pub tp: u64,
    /// Unchanged but predicted changed.
    pub fp: u64,
    /// Changed but not predicted.
    #[serde(rename = "fn")]
    pub fn_: u64,
    /// Unchanged and not predicted.
    pub tn: u64,
}

fn ratio(num: u64, den: u64) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// The mean of the defined values; `None` if none is.
pub fn mean_defined(vals: &[Option<f64>]) -> Option<f64> {
    let v: Vec<f64> = vals.iter().flatten().copied().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

impl Confusion {
    /// Counts one sample.
    pub fn add(&mut self, truth_changed: bool, predicted_changed: bool) {
        match (truth_changed, predicted_changed) {
            (true, true) => self.tp += 1,
            (false, true) => self.fp += 1,
            (true, false) => self.fn_ += 1,
            (false, false) => self.tn += 1,
        }
    }

    /// Element-wise sum.
    pub fn merged(&self, o: &Confusion) -> Confusion {
        Confusion {
            tp: self.tp + o.tp,
            fp: self.fp + o.fp,
            fn_: self.fn_ + o.fn_,
            tn: self.tn + o.tn,
        }
    }

    /// Number of samples.
    pub fn total(&self) -> u64 {
        self.tp + self.fp + self.fn_ + self.tn
    }

    /// IoU of the changed class, tp / (tp + fp + fn); `None` when the union is empty.
    pub fn iou_change(&self) -> Option<f64> {
        ratio(self.tp, self.tp + self.fp + self.fn_)
    }

    /// IoU of the unchanged class, tn / (tn + fp + fn).
    pub fn iou_no_change(&self) -> Option<f64> {
        ratio(self.tn, self.tn + self.fp + self.fn_)
    }

    /// Mean of the two IoUs (of those defined).
    pub fn miou(&self) -> Option<f64> {
        mean_defined(&[self.iou_change(), self.iou_no_change()])
    }

    /// tp / (tp + fp).
    pub fn precision(&self) -> Option<f64> {
        ratio(self.tp, self.tp + self.fp)
    }

    /// tp / (tp + fn).
    pub fn recall(&self) -> Option<f64> {
        ratio(self.tp, self.tp + self.fn_)
    }

    /// F1 of the changed class, 2tp / (2tp + fp + fn).
    pub fn f1(&self) -> Option<f64> {
        ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }

    /// The confusion with all derived scores, for the report.
    pub fn scores(&self) -> ClassScores {
        ClassScores {
            confusion: *self,
            iou_change: self.iou_change(),
            iou_no_change: self.iou_no_change(),
            miou: self.miou(),
            precision: self.precision(),
            recall: self.recall(),
            f1: self.f1(),
        }
    }
}

/// A confusion matrix and its scores. A score is `None` (JSON `null`) where its denominator
/// is zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClassScores {
    pub confusion: Confusion,
    pub iou_change: Option<f64>,
    pub iou_no_change: Option<f64>,
    /// Mean of `iou_change` and `iou_no_change`.
    pub miou: Option<f64>,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub f1: Option<f64>,
}

/// Point scores of one epoch (non-ground points).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochScores {
    pub epoch: Epoch,
    /// Non-ground truth points.
    pub points: u64,
    /// Of those, changed in the truth.
    pub changed: u64,
    /// Of those, flagged by the result.
    pub flagged: u64,
    /// The changed class, any change code.
    pub scores: ClassScores,
    /// F1 of the epoch's own change (disappeared for before, appeared for after), counting
    /// only flags with that change code.
    pub f1_own_change: Option<f64>,
    /// The false positives by the kind of each point's truth row (not `objects.json`, which
    /// the object scores read), in the order ground, building, tree, vehicle, barrier, crane.
    /// The ground entry counts only points of ground kind not flagged as ground (none in
    /// `synth`'s truth): ground points take no part in the scores.
    pub false_alarms: Vec<FalseAlarms>,
}

/// The unchanged non-ground points of one kind that a result flags: where its false
/// positives come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct FalseAlarms {
    pub kind: ObjectKind,
    /// Unchanged non-ground truth points of the kind.
    pub points: u64,
    /// Of those, flagged.
    pub flagged: u64,
    /// Of the flagged, those on an object of which the other epoch has no point at all: an
    /// unchanged object that one drive did not reconstruct, which no comparison of the two
    /// clouds can tell from a new (or a removed) one.
    pub flagged_other_epoch_empty: u64,
}

/// Counts of changed objects of one kind (or all kinds).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ObjectCounts {
    /// Changed objects with at least one non-ground truth point.
    pub changed: u64,
    /// Of those, found (enough of their points flagged).
    pub found: u64,
    /// Changed objects in `objects.json` with no truth point at all: no point-cloud method
    /// can find them, so they are not in `changed`.
    pub without_points: u64,
    /// Truth points on the changed objects, and how many of them are flagged.
    pub points: u64,
    pub points_flagged: u64,
}

impl ObjectCounts {
    /// found / changed.
    pub fn found_rate(&self) -> Option<f64> {
        ratio(self.found, self.changed)
    }

    fn add(&mut self, o: &ObjectCounts) {
        self.changed += o.changed;
        self.found += o.found;
        self.without_points += o.without_points;
        self.points += o.points;
        self.points_flagged += o.points_flagged;
    }
}

/// The counts of one object kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct KindCounts {
    pub kind: ObjectKind,
    #[serde(flatten)]
    pub counts: ObjectCounts,
}

/// One changed object's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ObjectOutcome {
    pub id: i64,
    pub kind: ObjectKind,
    pub epoch: Epoch,
    pub points: u64,
    pub flagged: u64,
    pub found: bool,
}

/// Changed objects found, overall and per kind.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectReport {
    /// The fraction of an object's points that must be flagged.
    pub found_fraction: f64,
    pub overall: ObjectCounts,
    /// In the order building, crane, vehicle, barrier, tree.
    pub per_kind: Vec<KindCounts>,
    /// Every changed object with points, by epoch then id.
    pub objects: Vec<ObjectOutcome>,
}

/// Point-level scores of a result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointReport {
    /// Indexed by epoch: before, after.
    pub epochs: [EpochScores; 2],
    /// Mean of the four IoUs (change and no change, both epochs), of those defined.
    pub miou: Option<f64>,
    /// The confusion of both epochs together.
    pub overall: ClassScores,
    /// F1 of disappeared (before points flagged with change 1).
    pub f1_disappeared: Option<f64>,
    /// F1 of appeared (after points flagged with change 2).
    pub f1_appeared: Option<f64>,
    pub objects: ObjectReport,
}

/// What the result's points looked like against the truth.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct PredictionStats {
    /// Points in `changes.ply`.
    pub total: u64,
    /// Per epoch.
    pub per_epoch: [u64; 2],
    /// Points whose `(epoch, point_id)` is not in the truth (a corrupt or foreign result).
    pub unknown_ids: u64,
    /// Points repeating an `(epoch, point_id)` already seen (counted once).
    pub duplicates: u64,
    /// Points flagged on ground truth points (left out of the scores).
    pub on_ground: u64,
    /// Points whose change code is not their epoch's (appeared in before, disappeared in after).
    pub wrong_change_code: u64,
}

const FLAGGED: u8 = 1;
const OWN_CODE: u8 = 2;

/// Scores `changes` against `truth`; returns the report, the report of the observable changes
/// only (when the truth marks them, see [`super::truth::EpochTruth::other_seen`]), the prediction
/// statistics and warnings (naming `result_name` and the first offending vertex).
pub(crate) fn score_points(
    truth: &Truth,
    changes: &ChangeSet,
    found_fraction: f64,
    result_name: &str,
) -> (
    PointReport,
    Option<PointReport>,
    PredictionStats,
    Vec<String>,
) {
    let mut stats = PredictionStats {
        total: changes.len() as u64,
        ..Default::default()
    };
    let mut warnings = Vec::new();
    let mut flags: [Vec<u8>; 2] = [
        vec![0; truth.epochs[0].len()],
        vec![0; truth.epochs[1].len()],
    ];
    let mut first_unknown = None;
    let mut first_wrong = None;
    for (vertex, p) in changes.points.iter().enumerate() {
        let e = p.epoch.index();
        stats.per_epoch[e] += 1;
        let own = p.change == p.epoch.expected_change();
        if !own {
            stats.wrong_change_code += 1;
            first_wrong.get_or_insert((vertex, p.epoch, p.point_id));
        }
        let t = &truth.epochs[e];
        let Some(i) = t.index_of(p.point_id) else {
            stats.unknown_ids += 1;
            first_unknown.get_or_insert((vertex, p.epoch, p.point_id));
            continue;
        };
        if flags[e][i] & FLAGGED != 0 {
            stats.duplicates += 1;
        }
        flags[e][i] |= FLAGGED | if own { OWN_CODE } else { 0 };
    }
    if let Some((v, e, id)) = first_unknown {
        warnings.push(format!(
            "{} points of {result_name} have ids not in the truth (first: vertex {v}, {} point_id {id}); is it a result of this city?",
            stats.unknown_ids,
            e.name()
        ));
    }
    if let Some((v, e, id)) = first_wrong {
        warnings.push(format!(
            "{} points of {result_name} have the other epoch's change code (first: vertex {v}, {} point_id {id})",
            stats.wrong_change_code,
            e.name()
        ));
    }
    if stats.duplicates > 0 {
        warnings.push(format!(
            "{} points of {result_name} repeat an (epoch, point_id) (counted once)",
            stats.duplicates
        ));
    }

    for (t, f) in truth.epochs.iter().zip(&flags) {
        stats.on_ground += (0..t.len())
            .filter(|&i| t.ground[i] && f[i] & FLAGGED != 0)
            .count() as u64;
    }
    // The object ids with at least one point, per epoch.
    let objects_of: [HashSet<i64>; 2] =
        [0, 1].map(|e| truth.epochs[e].object_id.iter().copied().collect());
    let all = report_from_flags(truth, &flags, &objects_of, found_fraction, false);
    let observable = truth
        .epochs
        .iter()
        .all(|e| e.has_other_seen)
        .then(|| report_from_flags(truth, &flags, &objects_of, found_fraction, true));
    (all, observable, stats, warnings)
}

/// The point and object scores of `flags`; with `observable_only`, the changed points whose
/// place the other traversal never looked at are left out.
fn report_from_flags(
    truth: &Truth,
    flags: &[Vec<u8>; 2],
    objects_of: &[HashSet<i64>; 2],
    found_fraction: f64,
    observable_only: bool,
) -> PointReport {
    let score_epoch = |epoch: Epoch| {
        let e = epoch.index();
        let t = &truth.epochs[e];
        let other = &objects_of[1 - e];
        let mut conf = Confusion::default();
        let mut own_conf = Confusion::default();
        let (mut points, mut changed, mut flagged) = (0u64, 0u64, 0u64);
        let mut false_alarms: Vec<FalseAlarms> = ObjectKind::ALL
            .iter()
            .map(|&kind| FalseAlarms {
                kind,
                points: 0,
                flagged: 0,
                flagged_other_epoch_empty: 0,
            })
            .collect();
        for (i, &f) in flags[e].iter().enumerate() {
            if t.ground[i] || (observable_only && t.changed[i] && !t.other_seen[i]) {
                continue;
            }
            points += 1;
            changed += u64::from(t.changed[i]);
            flagged += u64::from(f & FLAGGED != 0);
            conf.add(t.changed[i], f & FLAGGED != 0);
            own_conf.add(t.changed[i], f & OWN_CODE != 0);
            if !t.changed[i] {
                // Six kinds: a scan is as quick as an index.
                if let Some(a) = false_alarms.iter_mut().find(|a| a.kind == t.kind[i]) {
                    a.points += 1;
                    if f & FLAGGED != 0 {
                        a.flagged += 1;
                        a.flagged_other_epoch_empty += u64::from(!other.contains(&t.object_id[i]));
                    }
                }
            }
        }
        EpochScores {
            epoch,
            points,
            changed,
            flagged,
            scores: conf.scores(),
            f1_own_change: own_conf.f1(),
            false_alarms,
        }
    };
    let before = score_epoch(Epoch::Before);
    let after = score_epoch(Epoch::After);
    let miou = mean_defined(&[
        before.scores.iou_change,
        before.scores.iou_no_change,
        after.scores.iou_change,
        after.scores.iou_no_change,
    ]);
    let overall = before
        .scores
        .confusion
        .merged(&after.scores.confusion)
        .scores();
    let objects = score_objects(truth, flags, found_fraction, observable_only);
    PointReport {
        f1_disappeared: before.f1_own_change,
        f1_appeared: after.f1_own_change,
        epochs: [before, after],
        miou,
        overall,
        objects,
    }
}

/// Whether `flagged` of `points` reaches `fraction` (with a tolerance for the rounding of
/// `fraction * points`, so that 3 of 10 reach 0.3).
pub fn reaches_fraction(flagged: u64, points: u64, fraction: f64) -> bool {
    points > 0 && flagged as f64 >= fraction * points as f64 * (1.0 - 1e-12)
}

/// The changed objects found; with `observable_only`, of each object only the points whose
/// place the other traversal looked at count, and an object with none is left out.
fn score_objects(
    truth: &Truth,
    flags: &[Vec<u8>; 2],
    found_fraction: f64,
    observable_only: bool,
) -> ObjectReport {
    use std::collections::BTreeMap;
    // (epoch, object id) -> (kind of its first point, points, flagged)
    let mut per_object: BTreeMap<(Epoch, i64), (ObjectKind, u64, u64)> = BTreeMap::new();
    // Objects with points but none observable (not "without points").
    let mut unobservable: Vec<i64> = Vec::new();
    for epoch in Epoch::BOTH {
        let e = epoch.index();
        let t = &truth.epochs[e];
        for (i, &f) in flags[e].iter().enumerate() {
            if t.ground[i] || !t.changed[i] || t.kind[i] == ObjectKind::Ground {
                continue;
            }
            if observable_only && !t.other_seen[i] {
                unobservable.push(t.object_id[i]);
                continue;
            }
            let entry = per_object
                .entry((epoch, t.object_id[i]))
                .or_insert((t.kind[i], 0, 0));
            entry.1 += 1;
            entry.2 += u64::from(f & FLAGGED != 0);
        }
    }
    let kind_slot = |k: ObjectKind| REPORT_KINDS.iter().position(|&o| o == k);
    let mut per_kind: Vec<KindCounts> = REPORT_KINDS
        .iter()
        .map(|&kind| KindCounts {
            kind,
            counts: ObjectCounts::default(),
        })
        .collect();
    let mut outcomes = Vec::with_capacity(per_object.len());
    let mut seen_ids: Vec<i64> = Vec::with_capacity(per_object.len());
    for (&(epoch, id), &(point_kind, points, flagged)) in &per_object {
        // objects.json is the authority on the kind where it lists the object.
        let kind = truth.object(id).map_or(point_kind, |o| o.kind);
        let found = reaches_fraction(flagged, points, found_fraction);
        if let Some(s) = kind_slot(kind) {
            let c = &mut per_kind[s].counts;
            c.changed += 1;
            c.found += u64::from(found);
            c.points += points;
            c.points_flagged += flagged;
        }
        seen_ids.push(id);
        outcomes.push(ObjectOutcome {
            id,
            kind,
            epoch,
            points,
            flagged,
            found,
        });
    }
    seen_ids.extend(unobservable);
    seen_ids.sort_unstable();
    for o in truth.objects.iter().filter(|o| o.changed) {
        if seen_ids.binary_search(&o.id).is_err() {
            if let Some(s) = kind_slot(o.kind) {
                per_kind[s].counts.without_points += 1;
            }
        }
    }
    let mut overall = ObjectCounts::default();
    for k in &per_kind {
        overall.add(&k.counts);
    }
    ObjectReport {
        found_fraction,
        overall,
        per_kind,
        objects: outcomes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn found_fraction_edges() {
        assert!(reaches_fraction(3, 10, 0.3));
        assert!(!reaches_fraction(2, 10, 0.3));
        assert!(reaches_fraction(1, 3, 0.3));
        assert!(reaches_fraction(3, 7, 0.3)); // 0.3 * 7 = 2.1
        assert!(!reaches_fraction(2, 7, 0.3));
        assert!(reaches_fraction(10, 10, 1.0));
        assert!(!reaches_fraction(9, 10, 1.0));
        assert!(!reaches_fraction(0, 0, 0.3));
        assert!(reaches_fraction(3, 3, 1.0));
        // 0.1 * 3 and 0.7 * 10 round above their exact values in f64.
        assert!(reaches_fraction(7, 10, 0.7));
        assert!(reaches_fraction(1, 10, 0.1));
    }

    #[test]
    fn confusion_scores() {
        let c = Confusion {
            tp: 3,
            fp: 1,
            fn_: 1,
            tn: 4,
        };
        assert_eq!(c.iou_change(), Some(0.6));
        assert!((c.iou_no_change().unwrap() - 4.0 / 6.0).abs() < 1e-15);
        assert_eq!(c.precision(), Some(0.75));
        assert_eq!(c.recall(), Some(0.75));
        assert_eq!(c.f1(), Some(0.75));
        assert!((c.miou().unwrap() - (0.6 + 4.0 / 6.0) / 2.0).abs() < 1e-15);
        let empty = Confusion::default();
        assert_eq!(
            (empty.iou_change(), empty.f1(), empty.miou()),
            (None, None, None)
        );
        // All negatives: IoU(change) undefined, mIoU is IoU(no change).
        let neg = Confusion {
            tn: 5,
            ..Default::default()
        };
        assert_eq!(neg.miou(), Some(1.0));
        assert_eq!(c.merged(&neg).tn, 9);
        assert_eq!(mean_defined(&[Some(1.0), None, Some(0.0)]), Some(0.5));
    }
}
