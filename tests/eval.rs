//! Tests of `citydiff::eval` against small hand-computed cases. Every input (COLMAP text
//! models, truth CSVs, objects.json, masks) is built in a temporary folder here.

use std::fs;
use std::path::Path;

use citydiff::eval::{
    evaluate, read_changes_ply, run_baseline, write_changes_ply, Baseline, ChangeKind, ChangePoint,
    ChangeSet, Epoch, EvalOptions, EvalReport, CHANGES_FILE, REGISTERED_FILE,
};
use citydiff::sfm::Pose;
use nalgebra::{Matrix3, Rotation3};

/// UTM-sized origin of every test scene, so that precision at real magnitudes is exercised.
const E0: f64 = 370_000.0;
const N0: f64 = 143_000.0;

/// One truth row: id, object id, kind, ground, changed, true position.
type Row = (u64, i64, &'static str, bool, bool, [f64; 3]);

fn write_truth_csv(path: &Path, rows: &[Row]) {
    let mut s = String::from("point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z\n");
    for (id, obj, kind, ground, changed, p) in rows {
        s += &format!(
            "{id},{obj},{kind},{},{},{},{},{}\n",
            u8::from(*ground),
            u8::from(*changed),
            p[0],
            p[1],
            p[2]
        );
    }
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    fs::write(path, s).unwrap();
}

/// objects.json from (id, kind, epochs, changed).
fn write_objects(truth_dir: &Path, objects: &[(i64, &str, &str, bool)]) {
    let objs: Vec<_> = objects
        .iter()
        .map(|(id, kind, epochs, changed)| {
            serde_json::json!({"id": id, "kind": kind, "epochs": epochs, "changed": changed,
                "change": if *changed { "built" } else { "none" },
                "bbox_min": [0.0, 0.0, 0.0], "bbox_max": [1.0, 1.0, 1.0]})
        })
        .collect();
    fs::create_dir_all(truth_dir).unwrap();
    fs::write(
        truth_dir.join("objects.json"),
        serde_json::to_string_pretty(&serde_json::json!({ "objects": objs })).unwrap(),
    )
    .unwrap();
}

/// `root/truth/`: both epochs' point CSVs and objects.json.
fn write_truth(root: &Path, before: &[Row], after: &[Row], objects: &[(i64, &str, &str, bool)]) {
    let t = root.join("truth");
    write_truth_csv(&t.join("points_before.csv"), before);
    write_truth_csv(&t.join("points_after.csv"), after);
    write_objects(&t, objects);
}

/// A COLMAP text model: one PINHOLE camera, two images at the origin that both observe
/// every point.
fn write_colmap_model(dir: &Path, points: &[(u64, [f64; 3])]) {
    fs::create_dir_all(dir).unwrap();
    fs::write(
        dir.join("cameras.txt"),
        "# Camera list with one line of data per camera:\n1 PINHOLE 100 80 50 50 50 40\n",
    )
    .unwrap();
    let mut images = String::from("# Image list with two lines of data per image:\n");
    for image_id in 1..=2u32 {
        images += &format!(
            "{image_id} 1 0 0 0 0 0 {} 1 img{image_id}.jpg\n",
            image_id as f64
        );
        let obs: Vec<String> = points
            .iter()
            .enumerate()
            .map(|(k, (id, _))| format!("{}.5 {}.5 {id}", 10 + k, 20 + k))
            .collect();
        images += &obs.join(" ");
        images += "\n";
    }
    fs::write(dir.join("images.txt"), images).unwrap();
    let mut pts = String::from("# 3D point list with one line of data per point:\n");
    for (k, (id, p)) in points.iter().enumerate() {
        pts += &format!(
            "{id} {} {} {} 128 128 128 0.5 1 {k} 2 {k}\n",
            p[0], p[1], p[2]
        );
    }
    fs::write(dir.join("points3D.txt"), pts).unwrap();
    fs::write(dir.join("crs.txt"), "EPSG:32648\n").unwrap();
}

fn cp(epoch: Epoch, id: u64, change: ChangeKind, xyz: [f64; 3]) -> ChangePoint {
    ChangePoint {
        xyz,
        epoch,
        point_id: id,
        change,
        response_m: 2.5,
        region: -1,
    }
}

fn approx(a: Option<f64>, b: f64) {
    let a = a.expect("score defined");
    assert!((a - b).abs() < 1e-12, "{a} != {b}");
}

fn flags(set: &ChangeSet) -> Vec<(Epoch, u64, ChangeKind)> {
    let mut v: Vec<_> = set
        .points
        .iter()
        .map(|p| (p.epoch, p.point_id, p.change))
        .collect();
    v.sort_by_key(|&(e, id, _)| (e, id));
    v
}

// ---------------------------------------------------------------------------------------
// Point level

/// The 10-point truth: before ids 1..=10 (1-4 on the demolished building 100, 5-9 on the
/// building 200 that stays, 10 ground); after ids 1..=5 (1-2 on the added vehicle 300, 3-4 on
/// building 200, 5 ground). Object 400, a crane put up, has no points.
fn ten_point_truth(root: &Path) {
    let p = |i: u64| [E0 + i as f64, N0, 5.0];
    let mut before: Vec<Row> = Vec::new();
    for id in 1..=4 {
        before.push((id, 100, "building", false, true, p(id)));
    }
    for id in 5..=9 {
        before.push((id, 200, "building", false, false, p(id)));
    }
    before.push((10, 0, "ground", true, false, p(10)));
    let after: Vec<Row> = vec![
        (1, 300, "vehicle", false, true, p(1)),
        (2, 300, "vehicle", false, true, p(2)),
        (3, 200, "building", false, false, p(3)),
        (4, 200, "building", false, false, p(4)),
        (5, 0, "ground", true, false, p(5)),
    ];
    write_truth(
        root,
        &before,
        &after,
        &[
            (0, "ground", "both", false),
            (100, "building", "before", true),
            (200, "building", "both", false),
            (300, "vehicle", "after", true),
            (400, "crane", "after", true),
        ],
    );
}

fn write_result(dir: &Path, points: Vec<ChangePoint>) {
    fs::create_dir_all(dir).unwrap();
    write_changes_ply(&dir.join(CHANGES_FILE), &ChangeSet { points }).unwrap();
}

#[test]
fn point_metrics_on_ten_point_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    ten_point_truth(&root);
    let result = tmp.path().join("result");
    let z = [E0, N0, 0.0];
    use ChangeKind::*;
    use Epoch::*;
    write_result(
        &result,
        vec![
            cp(Before, 1, Disappeared, z),
            cp(Before, 2, Disappeared, z),
            cp(Before, 3, Disappeared, z),
            cp(Before, 3, Disappeared, z),  // a repeat: counted once
            cp(Before, 5, Appeared, z),     // false positive with the other epoch's code
            cp(Before, 10, Disappeared, z), // ground: left out
            cp(After, 99, Appeared, z),     // not in the truth
        ],
    );
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();

    let s = &r.predictions;
    assert_eq!((s.total, s.per_epoch), (7, [6, 1]));
    assert_eq!(
        (
            s.unknown_ids,
            s.duplicates,
            s.on_ground,
            s.wrong_change_code
        ),
        (1, 1, 1, 1)
    );
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("changes.ply") && w.contains("vertex 6") && w.contains("99")),
        "{:?}",
        r.warnings
    );

    // Before: TP 1,2,3; FP 5; FN 4; TN 6,7,8,9.
    let b = &r.points.epochs[0];
    assert_eq!((b.points, b.changed, b.flagged), (9, 4, 4));
    let c = b.scores.confusion;
    assert_eq!((c.tp, c.fp, c.fn_, c.tn), (3, 1, 1, 4));
    approx(b.scores.iou_change, 0.6);
    approx(b.scores.iou_no_change, 4.0 / 6.0);
    approx(b.scores.precision, 0.75);
    approx(b.scores.recall, 0.75);
    approx(b.scores.f1, 0.75);
    approx(b.scores.miou, (0.6 + 4.0 / 6.0) / 2.0);
    // Disappeared counts only change code 1: point 5 is not a flag then. TP 3, FN 1, FP 0.
    approx(r.points.f1_disappeared, 6.0 / 7.0);

    // After: nothing flagged; TP 0, FN 2 (1, 2), TN 2 (3, 4).
    let a = &r.points.epochs[1];
    let c = a.scores.confusion;
    assert_eq!((c.tp, c.fp, c.fn_, c.tn), (0, 0, 2, 2));
    approx(a.scores.iou_change, 0.0);
    approx(a.scores.iou_no_change, 0.5);
    assert_eq!(a.scores.precision, None);
    approx(a.scores.recall, 0.0);
    approx(a.scores.f1, 0.0);
    approx(r.points.f1_appeared, 0.0);

    approx(r.points.miou, (0.6 + 4.0 / 6.0 + 0.0 + 0.5) / 4.0);
    let o = r.points.overall.confusion;
    assert_eq!((o.tp, o.fp, o.fn_, o.tn), (3, 1, 3, 6));

    // Objects: the building (3 of 4 flagged) found, the vehicle (0 of 2) not, the crane has
    // no points.
    let obj = &r.points.objects;
    assert_eq!(
        (
            obj.overall.changed,
            obj.overall.found,
            obj.overall.without_points
        ),
        (2, 1, 1)
    );
    let kind = |name: &str| {
        obj.per_kind
            .iter()
            .find(|k| k.kind.name() == name)
            .unwrap()
            .counts
    };
    assert_eq!((kind("building").changed, kind("building").found), (1, 1));
    assert_eq!(
        (kind("building").points, kind("building").points_flagged),
        (4, 3)
    );
    assert_eq!((kind("vehicle").changed, kind("vehicle").found), (1, 0));
    assert_eq!(
        (kind("crane").changed, kind("crane").without_points),
        (0, 1)
    );
    assert_eq!(kind("tree"), Default::default());
    assert_eq!(obj.objects.len(), 2);
    assert!(r.image.is_none() && r.registration.is_none());
    assert!(r.warnings.iter().any(|w| w.contains("pairs.json")));
    assert!(
        r.points_observable.is_none(),
        "the truth has no other_seen column"
    );

    // The report serialises and prints.
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["points"]["epochs"][0]["scores"]["confusion"]["fn"], 1);
    assert_eq!(
        json["points"]["epochs"][1]["scores"]["precision"],
        serde_json::Value::Null
    );
    let out = result.join("eval.json");
    r.write_json(&out).unwrap();
    let back: serde_json::Value = serde_json::from_slice(&fs::read(&out).unwrap()).unwrap();
    assert_eq!(back, json);
    let table = r.to_string();
    assert!(
        table.contains("IoU change") && table.contains("0.600") && table.contains("building"),
        "{table}"
    );
}

/// A truth whose CSV holds other than the points `synth.json` records (cut at a line end,
/// rows removed) is refused, naming the file; it scored a result against part of the city.
#[test]
fn a_truth_of_other_than_the_recorded_points_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    ten_point_truth(&root);
    // No synth.json (a hand-made truth): nothing to check against.
    assert!(citydiff::eval::Truth::read(&root).is_ok());
    let manifest = |before: u64, after: u64| {
        let doc = serde_json::json!({"generator": "citydiff synth", "stats": {"epochs": [
            {"epoch": "before", "points": before}, {"epoch": "after", "points": after}]}});
        fs::write(root.join("synth.json"), doc.to_string()).unwrap();
    };
    manifest(10, 5);
    assert!(citydiff::eval::Truth::read(&root).is_ok());
    manifest(10, 6);
    let msg = citydiff::eval::Truth::read(&root).unwrap_err().to_string();
    assert!(
        msg.contains("points_after.csv")
            && msg.contains("holds 5 points")
            && msg.contains("records 6"),
        "{msg}"
    );
    manifest(11, 5);
    let msg = citydiff::eval::Truth::read(&root).unwrap_err().to_string();
    assert!(msg.contains("points_before.csv"), "{msg}");
}

/// False alarms are counted by the truth's kind, and apart those on an unchanged object of
/// which the other epoch has no point (tree 500 here: unchanged, but only the before drive
/// reconstructed it). Changed and ground points are not false alarms.
#[test]
fn false_alarms_by_kind_and_on_objects_the_other_epoch_lacks() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    let p = |i: u64| [E0 + i as f64, N0, 5.0];
    let before: Vec<Row> = vec![
        (1, 500, "tree", false, false, p(1)),
        (2, 500, "tree", false, false, p(2)),
        (3, 500, "tree", false, false, p(3)),
        (4, 200, "building", false, false, p(4)),
        (5, 200, "building", false, false, p(5)),
        (6, 100, "vehicle", false, true, p(6)),
        (7, 0, "ground", true, false, p(7)),
    ];
    let after: Vec<Row> = vec![
        (1, 200, "building", false, false, p(1)),
        (2, 200, "building", false, false, p(2)),
    ];
    write_truth(
        &root,
        &before,
        &after,
        &[
            (0, "ground", "both", false),
            (100, "vehicle", "before", true),
            (200, "building", "both", false),
            (500, "tree", "both", false),
        ],
    );
    let result = tmp.path().join("result");
    let z = [E0, N0, 0.0];
    use ChangeKind::*;
    use Epoch::*;
    write_result(
        &result,
        vec![
            cp(Before, 1, Disappeared, z),
            cp(Before, 2, Disappeared, z),
            cp(Before, 4, Disappeared, z),
            cp(Before, 6, Disappeared, z), // a true change
            cp(Before, 7, Disappeared, z), // ground: left out
            cp(After, 2, Appeared, z),
        ],
    );
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    let alarms = |e: usize, kind: &str| {
        let a = r.points.epochs[e]
            .false_alarms
            .iter()
            .find(|a| a.kind.name() == kind)
            .unwrap();
        (a.points, a.flagged, a.flagged_other_epoch_empty)
    };
    assert_eq!(alarms(0, "tree"), (3, 2, 2));
    assert_eq!(alarms(0, "building"), (2, 1, 0));
    assert_eq!(alarms(0, "vehicle"), (0, 0, 0));
    assert_eq!(alarms(0, "ground"), (0, 0, 0));
    assert_eq!(alarms(1, "building"), (2, 1, 0));
    assert_eq!(alarms(1, "tree"), (0, 0, 0));
    // The same counts as the confusion's false positives.
    let fp: u64 = r.points.epochs[0]
        .false_alarms
        .iter()
        .map(|a| a.flagged)
        .sum();
    assert_eq!(fp, r.points.epochs[0].scores.confusion.fp);
    let json = serde_json::to_value(&r).unwrap();
    let tree = json["points"]["epochs"][0]["false_alarms"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["kind"] == "tree")
        .unwrap()
        .clone();
    assert_eq!(tree["flagged_other_epoch_empty"], 2);
    let table = r.to_string();
    let alarm_lines: Vec<&str> = table
        .lines()
        .skip_while(|l| !l.starts_with("false alarms"))
        .skip(2)
        .take_while(|l| !l.is_empty())
        .collect();
    let line = alarm_lines
        .iter()
        .find(|l| l.trim_start().starts_with("tree "))
        .unwrap_or_else(|| panic!("{table}"));
    let fields: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(fields, ["tree", "2", "3", "2", "0", "0", "0"], "{table}");
    // Building, tree: kinds without unchanged points are not listed.
    assert_eq!(alarm_lines.len(), 2, "{table}");
}

/// With the `other_seen` column, the observable scores leave out the changed points whose
/// place the other drive never looked at: here the after vehicle (points 1, 2) and one point
/// of the before building (4, the one missed).
#[test]
fn observable_scores_leave_out_unseen_places() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    ten_point_truth(&root);
    let t = root.join("truth");
    for (name, unseen) in [
        ("points_before.csv", &[4u64][..]),
        ("points_after.csv", &[1, 2]),
    ] {
        let path = t.join(name);
        let text = fs::read_to_string(&path).unwrap();
        let mut out = String::new();
        for (i, line) in text.lines().enumerate() {
            let seen = if i == 0 {
                "other_seen".to_string()
            } else {
                let id: u64 = line.split(',').next().unwrap().parse().unwrap();
                u8::from(!unseen.contains(&id)).to_string()
            };
            out += &format!("{line},{seen}\n");
        }
        fs::write(&path, out).unwrap();
    }
    let result = tmp.path().join("result");
    let z = [E0, N0, 0.0];
    use ChangeKind::*;
    use Epoch::*;
    write_result(
        &result,
        vec![
            cp(Before, 1, Disappeared, z),
            cp(Before, 2, Disappeared, z),
            cp(Before, 3, Disappeared, z),
            cp(Before, 5, Disappeared, z),
        ],
    );
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    // All points: before TP 3, FP 1, FN 1; after FN 2.
    assert_eq!(r.points.epochs[0].scores.confusion.fn_, 1);
    assert_eq!(r.points.epochs[1].changed, 2);
    let q = r.points_observable.as_ref().expect("observable scores");
    let b = q.epochs[0].scores.confusion;
    assert_eq!((b.tp, b.fp, b.fn_, b.tn), (3, 1, 0, 4), "point 4 left out");
    assert_eq!(q.epochs[0].points, 8);
    let a = q.epochs[1].scores.confusion;
    assert_eq!(
        (a.tp, a.fp, a.fn_, a.tn),
        (0, 0, 0, 2),
        "the vehicle left out"
    );
    approx(q.f1_disappeared, 6.0 / 7.0);
    // Objects: the building (3 of its 3 seen points) found; the vehicle unseen, left out
    // (not counted "without points"); the crane still has no points.
    let o = &q.objects.overall;
    assert_eq!((o.changed, o.found, o.without_points), (1, 1, 1));
    let table = r.to_string();
    assert!(
        table.contains("observable changes only")
            && table.contains("1 and 2 changed points left out"),
        "{table}"
    );
}

/// Objects of 10 points with 3 and 2 flagged: 30 % is found, 20 % is not; with the
/// fraction at 0.2 both are.
#[test]
fn object_found_threshold_edges() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    let mut before: Vec<Row> = Vec::new();
    for id in 1..=10 {
        before.push((id, 1, "crane", false, true, [E0, N0, id as f64]));
    }
    for id in 11..=20 {
        before.push((id, 2, "barrier", false, true, [E0, N0, id as f64]));
    }
    write_truth(
        &root,
        &before,
        &[],
        &[(1, "crane", "before", true), (2, "barrier", "before", true)],
    );
    let result = tmp.path().join("result");
    let z = [E0, N0, 0.0];
    let flagged = [1, 2, 3, 11, 12];
    write_result(
        &result,
        flagged
            .iter()
            .map(|&id| cp(Epoch::Before, id, ChangeKind::Disappeared, z))
            .collect(),
    );
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    let found: Vec<(i64, bool)> = r
        .points
        .objects
        .objects
        .iter()
        .map(|o| (o.id, o.found))
        .collect();
    assert_eq!(found, vec![(1, true), (2, false)]);
    let opts = EvalOptions {
        object_found_fraction: 0.2,
        ..Default::default()
    };
    let r = evaluate(&root, &result, &opts).unwrap();
    assert_eq!(r.points.objects.overall.found, 2);
    // An empty epoch gives undefined scores, not a crash.
    assert_eq!(r.points.epochs[1].scores.miou, None);
    let bad = EvalOptions {
        object_found_fraction: 0.0,
        ..Default::default()
    };
    let msg = evaluate(&root, &result, &bad).unwrap_err().to_string();
    assert!(msg.contains("object_found_fraction"), "{msg}");
}

// ---------------------------------------------------------------------------------------
// Image level

/// A camera at (E0, N0, 10) looking north (+y), image x east, image y down.
fn north_pose(center: [f64; 3]) -> Pose {
    let world_from_cam = Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, //
        0.0, 0.0, 1.0, //
        0.0, -1.0, 0.0,
    ));
    Pose::from_center_and_rotation(center, world_from_cam)
}

fn write_mask(path: &Path, w: u32, h: u32, changed: impl Fn(u32, u32) -> bool) {
    let mut data = vec![0u8; (w * h) as usize];
    for row in 0..h {
        for col in 0..w {
            if changed(col, row) {
                data[(row * w + col) as usize] = 255;
            }
        }
    }
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    let f = fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w, h);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(&data).unwrap();
}

fn mask_truth(root: &Path, before_mask_height: u32) -> [f64; 3] {
    write_truth(
        root,
        &[(1, 100, "building", false, true, [E0, N0 + 10.0, 10.0])],
        &[],
        &[(100, "building", "before", true)],
    );
    let t = root.join("truth");
    let c = [E0, N0, 10.0];
    let pose = north_pose(c);
    let cams = t.join("mask_cameras");
    fs::create_dir_all(&cams).unwrap();
    fs::write(cams.join("cameras.txt"), "1 PINHOLE 100 80 50 50 50 40\n").unwrap();
    let line = |id: u32, name: &str| {
        let [qw, qx, qy, qz] = pose.qvec;
        let [tx, ty, tz] = pose.tvec;
        format!("{id} {qw:.17} {qx:.17} {qy:.17} {qz:.17} {tx:.17} {ty:.17} {tz:.17} 1 {name}\n\n")
    };
    fs::write(
        cams.join("images.txt"),
        line(1, "b0.jpg") + &line(2, "a0.jpg"),
    )
    .unwrap();
    fs::write(cams.join("points3D.txt"), "").unwrap();
    // Before: changed in columns 50..60, rows 30..50; after: nothing changed.
    write_mask(
        &t.join("masks/p0_before.png"),
        100,
        before_mask_height,
        |col, row| (50..60).contains(&col) && (30..50).contains(&row),
    );
    write_mask(&t.join("masks/p0_after.png"), 100, 80, |_, _| false);
    fs::write(
        t.join("masks/pairs.json"),
        r#"{"pairs":[{"before_image":"b0.jpg","after_image":"a0.jpg",
            "before_mask":"masks/p0_before.png","after_mask":"masks/p0_after.png"}]}"#,
    )
    .unwrap();
    c
}

/// One disappeared point 10 m straight ahead projects to (50, 40), a pixel corner; its
/// radius-3 disc covers 32 pixels, 16 of them in the changed rectangle (200 px). Points past
/// the range, behind the camera, or of the wrong kind for the image are not drawn.
#[test]
fn image_protocol_disc_overlap() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    let c = mask_truth(&root, 80);
    let ahead = |d: f64| [c[0], c[1] + d, c[2]];
    use ChangeKind::*;
    use Epoch::*;
    let result = tmp.path().join("result");
    write_result(
        &result,
        vec![
            cp(Before, 1, Disappeared, ahead(10.0)),
            cp(Before, 1, Disappeared, ahead(100.5)), // beyond 100 m
            cp(After, 7, Appeared, ahead(150.0)),     // beyond 100 m
            cp(After, 8, Appeared, ahead(-10.0)),     // behind the camera
        ],
    );
    let opts = EvalOptions {
        disc_radius_px: 3.0,
        ..Default::default()
    };
    let r = evaluate(&root, &result, &opts).unwrap();
    let im = r.image.expect("image scores");
    assert_eq!(
        (im.pairs, im.images, im.pixels, im.points_drawn),
        (1, 2, 16_000, 1)
    );
    let k = im.scores.confusion;
    assert_eq!((k.tp, k.fp, k.fn_, k.tn), (16, 16, 184, 7784 + 8000));
    approx(im.scores.iou_change, 16.0 / 216.0);
    approx(im.scores.iou_no_change, 15_784.0 / 15_984.0);
    approx(im.scores.f1, 32.0 / 232.0);
    approx(im.scores.miou, (16.0 / 216.0 + 15_784.0 / 15_984.0) / 2.0);

    // Default radius 20 at the same point: the disc (1264 px) covers the rectangle's part
    // within 20 px of (50, 40); the rest of the scores follow from the counts.
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    let k = r.image.unwrap().scores.confusion;
    assert_eq!(k.tp + k.fn_, 200);
    assert_eq!(k.tp + k.fp, 1264);
    assert_eq!(k.total(), 16_000);
}

#[test]
fn mask_of_the_wrong_size_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    mask_truth(&root, 79);
    let result = tmp.path().join("result");
    write_result(&result, vec![]);
    let msg = evaluate(&root, &result, &EvalOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("p0_before.png") && msg.contains("100 x 79"),
        "{msg}"
    );
}

// ---------------------------------------------------------------------------------------
// changes.ply

const EXPECTED_HEADER: &str = "ply\nformat binary_little_endian 1.0\nelement vertex 3\n\
property double x\nproperty double y\nproperty double z\nproperty uchar epoch\n\
property uint point_id\nproperty uchar change\nproperty float response\nproperty int region\n\
property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";

fn sample_set() -> ChangeSet {
    ChangeSet {
        points: vec![
            ChangePoint {
                xyz: [E0 + 0.001, N0 + 0.002, -3.25],
                epoch: Epoch::Before,
                point_id: 4_000_000_000,
                change: ChangeKind::Disappeared,
                response_m: 7.125,
                region: 12,
            },
            ChangePoint {
                xyz: [E0 + 123.456789, N0 - 0.5, 40.0],
                epoch: Epoch::After,
                point_id: 0,
                change: ChangeKind::Appeared,
                response_m: 2.0000002,
                region: -1,
            },
            ChangePoint {
                xyz: [1e-300, -0.0, 1e300],
                epoch: Epoch::After,
                point_id: 17,
                change: ChangeKind::Appeared,
                response_m: f32::NAN,
                region: i32::MIN,
            },
        ],
    }
}

#[test]
fn changes_ply_header_bytes_and_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join(CHANGES_FILE);
    let set = sample_set();
    write_changes_ply(&path, &set).unwrap();
    let bytes = fs::read(&path).unwrap();
    assert!(bytes.starts_with(EXPECTED_HEADER.as_bytes()));
    assert_eq!(bytes.len(), EXPECTED_HEADER.len() + 3 * 41);
    let rec = &bytes[EXPECTED_HEADER.len()..EXPECTED_HEADER.len() + 41];
    assert_eq!(
        f64::from_le_bytes(rec[0..8].try_into().unwrap()),
        E0 + 0.001
    );
    assert_eq!(f64::from_le_bytes(rec[16..24].try_into().unwrap()), -3.25);
    assert_eq!(rec[24], 0);
    assert_eq!(
        u32::from_le_bytes(rec[25..29].try_into().unwrap()),
        4_000_000_000
    );
    assert_eq!(rec[29], 1);
    assert_eq!(f32::from_le_bytes(rec[30..34].try_into().unwrap()), 7.125);
    assert_eq!(i32::from_le_bytes(rec[34..38].try_into().unwrap()), 12);
    assert_eq!(&rec[38..41], &[0, 0, 255]);
    let rec2 = &bytes[EXPECTED_HEADER.len() + 41..EXPECTED_HEADER.len() + 82];
    assert_eq!(
        (rec2[24], rec2[29], &rec2[38..41]),
        (1, 2, &[255u8, 0, 0][..])
    );

    let back = read_changes_ply(&path).unwrap();
    assert_eq!(back.len(), 3);
    for (a, b) in back.points.iter().zip(&set.points) {
        assert_eq!(
            (a.xyz, a.epoch, a.point_id, a.change, a.region),
            (b.xyz, b.epoch, b.point_id, b.change, b.region)
        );
        assert_eq!(a.response_m.to_bits(), b.response_m.to_bits());
    }
    // An empty result is a valid file.
    write_changes_ply(&path, &ChangeSet::default()).unwrap();
    assert!(read_changes_ply(&path).unwrap().is_empty());
}

#[test]
fn changes_ply_refuses_bad_points() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join(CHANGES_FILE);
    let mut set = sample_set();
    set.points[1].point_id = 1 << 32;
    let msg = write_changes_ply(&path, &set).unwrap_err().to_string();
    assert!(
        msg.contains("point_id") && msg.contains("changes.ply"),
        "{msg}"
    );
    assert!(!path.exists());
    let mut set = sample_set();
    set.points[2].xyz[1] = f64::NAN;
    assert!(write_changes_ply(&path, &set).is_err());
}

#[test]
fn changes_ply_reader_checks_properties_and_values() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join(CHANGES_FILE);
    let head = |props: &str, n: usize| {
        format!("ply\nformat ascii 1.0\nelement vertex {n}\nproperty double x\nproperty double y\nproperty double z\n{props}end_header\n")
    };
    // ascii, another property order, no response/region: accepted.
    let full = "property uchar change\nproperty int point_id\nproperty uchar epoch\n";
    fs::write(&path, head(full, 2) + "1 2 3 1 5 0\n4 5 6 2 6 1\n").unwrap();
    let set = read_changes_ply(&path).unwrap();
    assert_eq!(
        flags(&set),
        vec![
            (Epoch::Before, 5, ChangeKind::Disappeared),
            (Epoch::After, 6, ChangeKind::Appeared)
        ]
    );
    assert_eq!(set.points[0].region, -1);
    assert!(set.points[0].response_m.is_nan());
    // Bad values name the vertex.
    fs::write(&path, head(full, 2) + "1 2 3 1 5 0\n4 5 6 2 6 3\n").unwrap();
    let msg = read_changes_ply(&path).unwrap_err().to_string();
    assert!(
        msg.contains("epoch") && msg.contains("vertex 1") && msg.contains("changes.ply"),
        "{msg}"
    );
    fs::write(&path, head(full, 1) + "1 2 3 0 5 0\n").unwrap();
    let msg = read_changes_ply(&path).unwrap_err().to_string();
    assert!(msg.contains("change") && msg.contains("vertex 0"), "{msg}");
    // Missing properties.
    fs::write(
        &path,
        head("property uchar change\nproperty uchar epoch\n", 1) + "1 2 3 1 0\n",
    )
    .unwrap();
    let msg = read_changes_ply(&path).unwrap_err().to_string();
    assert!(msg.contains("point_id"), "{msg}");
    fs::write(
        &path,
        head("property uint point_id\nproperty uchar epoch\n", 1) + "1 2 3 1 0\n",
    )
    .unwrap();
    let msg = read_changes_ply(&path).unwrap_err().to_string();
    assert!(msg.contains("\"change\""), "{msg}");
}

// ---------------------------------------------------------------------------------------
// Baselines and registration

/// Before: U0..U4 at x = 0..4 (building 1), D1, D2 at x = 20 (building 2, demolished),
/// G ground at (10, 10). After (drifted by +3 m in x): U at x = 3..7, A (vehicle 3, added)
/// stored at (3, 20), true (0, 20), G at (13, 10).
fn drift_city(root: &Path) {
    let at = |x: f64, y: f64| [E0 + x, N0 + y, 0.0];
    let before: Vec<(u64, [f64; 3])> = vec![
        (10, at(0.0, 0.0)),
        (11, at(1.0, 0.0)),
        (12, at(2.0, 0.0)),
        (13, at(3.0, 0.0)),
        (14, at(4.0, 0.0)),
        (20, at(20.0, 0.0)),
        (21, at(20.0, 1.0)),
        (30, at(10.0, 10.0)),
    ];
    // After ids differ from before ids: the models are independent.
    let after_true: Vec<(u64, [f64; 3])> = vec![
        (1, at(0.0, 0.0)),
        (2, at(1.0, 0.0)),
        (3, at(2.0, 0.0)),
        (4, at(3.0, 0.0)),
        (5, at(4.0, 0.0)),
        (6, at(0.0, 20.0)),
        (7, at(10.0, 10.0)),
    ];
    let drift = |p: [f64; 3]| [p[0] + 3.0, p[1], p[2]];
    let after_stored: Vec<(u64, [f64; 3])> =
        after_true.iter().map(|&(id, p)| (id, drift(p))).collect();
    write_colmap_model(&root.join("before"), &before);
    write_colmap_model(&root.join("after"), &after_stored);
    let row = |&(id, p): &(u64, [f64; 3])| -> Row {
        match id {
            10..=14 | 1..=5 => (id, 1, "building", false, false, p),
            20 | 21 => (id, 2, "building", false, true, p),
            6 => (id, 3, "vehicle", false, true, p),
            _ => (id, 0, "ground", true, false, p),
        }
    };
    write_truth(
        root,
        &before.iter().map(row).collect::<Vec<_>>(),
        &after_true.iter().map(row).collect::<Vec<_>>(),
        &[
            (0, "ground", "both", false),
            (1, "building", "both", false),
            (2, "building", "before", true),
            (3, "vehicle", "after", true),
        ],
    );
}

#[test]
fn c2c_baseline_flags_drift_and_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    drift_city(&root);
    let out = tmp.path().join("c2c");
    // The city's distances are laid out around a threshold of 2 m (Table I's τ_cd).
    let opts = EvalOptions {
        tau_cd_m: 2.0,
        ..EvalOptions::default()
    };
    let r = run_baseline(&root, Baseline::C2c, &out, &opts).unwrap();
    let set = read_changes_ply(&out.join(CHANGES_FILE)).unwrap();
    use ChangeKind::*;
    use Epoch::*;
    // U0 (3 m from the after cloud), D1, D2, G (3 m); U1 is exactly 2 m away: not "more
    // than tau". After: x = 7 (3 m), A (20 m), G (3 m); x = 6 is exactly 2 m away.
    assert_eq!(
        flags(&set),
        vec![
            (Before, 10, Disappeared),
            (Before, 20, Disappeared),
            (Before, 21, Disappeared),
            (Before, 30, Disappeared),
            (After, 5, Appeared),
            (After, 6, Appeared),
            (After, 7, Appeared),
        ]
    );
    let u0 = set
        .points
        .iter()
        .find(|p| p.epoch == Before && p.point_id == 10)
        .unwrap();
    assert_eq!((u0.response_m, u0.xyz), (3.0, [E0, N0, 0.0]));
    // c2c writes the after points where it compared them: drifted.
    let a = set
        .points
        .iter()
        .find(|p| p.epoch == After && p.point_id == 6)
        .unwrap();
    assert_eq!(a.xyz, [E0 + 3.0, N0 + 20.0, 0.0]);
    assert_eq!(r.method, "baseline c2c");
    assert_eq!(r.predictions.on_ground, 2);
    let c = r.points.epochs[0].scores.confusion;
    assert_eq!((c.tp, c.fp, c.fn_, c.tn), (2, 1, 0, 4));
    let c = r.points.epochs[1].scores.confusion;
    assert_eq!((c.tp, c.fp, c.fn_, c.tn), (1, 1, 0, 4));
    assert_eq!(r.points.objects.overall.found, 2);
    // No registration: the after cloud is off by the 3 m drift everywhere.
    let reg = r.registration.unwrap();
    assert_eq!(reg.registered.points, 6);
    approx(reg.registered.rms_m, 3.0);
    approx(reg.registered.max_m, 3.0);
    approx(reg.unregistered.unwrap().rms_m, 3.0);
}

#[test]
fn oracle_baseline_sees_only_real_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    drift_city(&root);
    let out = tmp.path().join("oracle");
    let r = run_baseline(&root, Baseline::Oracle, &out, &EvalOptions::default()).unwrap();
    let set = read_changes_ply(&out.join(CHANGES_FILE)).unwrap();
    use ChangeKind::*;
    use Epoch::*;
    assert_eq!(
        flags(&set),
        vec![
            (Before, 20, Disappeared),
            (Before, 21, Disappeared),
            (After, 6, Appeared)
        ]
    );
    // The appeared point is written at its true position (the before frame).
    let a = set.points.iter().find(|p| p.epoch == After).unwrap();
    assert_eq!(a.xyz, [E0, N0 + 20.0, 0.0]);
    assert_eq!(r.predictions.on_ground, 0);
    approx(r.points.miou, 1.0);
    approx(r.points.f1_disappeared, 1.0);
    approx(r.points.f1_appeared, 1.0);
    let reg = r.registration.unwrap();
    approx(reg.registered.rms_m, 0.0);
    approx(reg.unregistered.unwrap().max_m, 3.0);
    // The files the baseline wrote are what evaluate reads back.
    let again = evaluate(&root, &out, &EvalOptions::default()).unwrap();
    assert_eq!(again.points, r.points);
    assert_eq!(again.registration, r.registration);
}

#[test]
fn registration_errors_by_hand() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    drift_city(&root);
    let result = tmp.path().join("result");
    write_result(&result, vec![]);
    // Errors 0, 3 and 4 m on non-ground points 1, 2, 6; the ground point 7 and the unknown
    // id 99 do not count; points 3, 4, 5 are missing.
    let ply = format!(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty double x\nproperty double y\nproperty double z\n\
         property uint point_id\nend_header\n{} {} 0 1\n{} {} 0 2\n{} {} 4 6\n{} {} 0 7\n0 0 0 99\n",
        E0,
        N0,
        E0 + 1.0,
        N0 + 3.0,
        E0,
        N0 + 20.0,
        E0 + 50.0,
        N0,
    );
    fs::write(result.join(REGISTERED_FILE), ply).unwrap();
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    let reg = r.registration.unwrap().registered;
    assert_eq!((reg.points, reg.unknown_ids, reg.missing), (3, 1, 3));
    approx(reg.rms_m, (25.0f64 / 3.0).sqrt());
    approx(reg.max_m, 4.0);
    assert!(
        r.warnings.iter().any(|w| w.contains(REGISTERED_FILE)),
        "{:?}",
        r.warnings
    );
}

/// An `after_registered.ply` of another city (a result folder put together from two runs)
/// is refused, as a `changes.ply` of another city is: it reported a registration error of
/// 100 m.
#[test]
fn a_registered_cloud_of_another_city_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    let p = |i: u64| [E0 + i as f64, N0, 5.0];
    let rows: Vec<Row> = (1..=30)
        .map(|id| (id, 200, "building", false, false, p(id)))
        .collect();
    write_truth(
        &root,
        &rows,
        &rows,
        &[
            (0, "ground", "both", false),
            (200, "building", "both", false),
        ],
    );
    let result = tmp.path().join("result");
    write_result(&result, vec![]);
    let registered = |offset_m: f64| {
        let mut ply = String::from(
            "ply\nformat ascii 1.0\nelement vertex 30\nproperty double x\nproperty double y\n\
             property double z\nproperty uint point_id\nend_header\n",
        );
        for id in 1..=30 {
            let q = p(id);
            ply.push_str(&format!("{} {} {} {id}\n", q[0] + offset_m, q[1], q[2]));
        }
        fs::write(result.join(REGISTERED_FILE), ply).unwrap();
    };
    registered(0.5);
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    approx(r.registration.unwrap().registered.rms_m, 0.5);
    registered(100.0);
    let msg = eval_err(&root, &result);
    assert!(
        msg.contains(REGISTERED_FILE) && msg.contains("another city") && msg.contains("100.0 m"),
        "{msg}"
    );
    // Also where every id it shares is a ground point of the truth (which the registration
    // error leaves out): a COLMAP model of another place, numbered from 1, whose run found
    // no change, was scored.
    let ground: Vec<Row> = (1..=30)
        .map(|id| (id, 0, "ground", true, false, p(id)))
        .collect();
    write_truth(&root, &ground, &ground, &[(0, "ground", "both", false)]);
    let msg = eval_err(&root, &result);
    assert!(
        msg.contains(REGISTERED_FILE)
            && msg.contains("another city")
            && msg.contains("the 30 it shares"),
        "{msg}"
    );
    registered(0.5);
    assert!(evaluate(&root, &result, &EvalOptions::default()).is_ok());
}

// ---------------------------------------------------------------------------------------
// Bad inputs

fn eval_err(root: &Path, result: &Path) -> String {
    format!(
        "{}",
        evaluate(root, result, &EvalOptions::default()).unwrap_err()
    )
}

#[test]
fn bad_inputs_name_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    ten_point_truth(&root);
    let result = tmp.path().join("result");
    // No changes.ply yet.
    fs::create_dir_all(&result).unwrap();
    let msg = eval_err(&root, &result);
    assert!(msg.contains("changes.ply"), "{msg}");
    write_result(&result, vec![]);

    // Not a synthetic city.
    let msg = eval_err(&tmp.path().join("nowhere"), &result);
    assert!(msg.contains("truth"), "{msg}");

    // A corrupt CSV line.
    let csv = root.join("truth/points_after.csv");
    let good = fs::read_to_string(&csv).unwrap();
    let bad = good.replacen("vehicle", "vehicle,extra", 1);
    fs::write(&csv, &bad).unwrap();
    let msg = eval_err(&root, &result);
    assert!(
        msg.contains("points_after.csv") && msg.contains("line 2"),
        "{msg}"
    );
    fs::write(&csv, &good).unwrap();

    // A missing truth file.
    fs::remove_file(&csv).unwrap();
    let msg = eval_err(&root, &result);
    assert!(msg.contains("points_after.csv"), "{msg}");
    fs::write(&csv, &good).unwrap();

    // A corrupt objects.json.
    let objects = root.join("truth/objects.json");
    fs::write(
        &objects,
        "{\"objects\": [ {\"id\": 1, \"kind\": \"spaceship\"",
    )
    .unwrap();
    let msg = eval_err(&root, &result);
    assert!(
        msg.contains("objects.json") && msg.contains("line 1"),
        "{msg}"
    );

    // A truncated changes.ply.
    ten_point_truth(&root);
    let changes = result.join(CHANGES_FILE);
    write_changes_ply(&changes, &sample_set()).unwrap();
    let bytes = fs::read(&changes).unwrap();
    fs::write(&changes, &bytes[..bytes.len() - 10]).unwrap();
    let msg = eval_err(&root, &result);
    assert!(msg.contains("changes.ply"), "{msg}");

    // Only ids the truth does not have: another city's result, refused.
    write_changes_ply(&changes, &sample_set()).unwrap();
    let msg = eval_err(&root, &result);
    assert!(
        msg.contains("changes.ply") && msg.contains("another city"),
        "{msg}"
    );
    // A few ids not in the truth among known ones: scored, with a warning naming the file
    // and the vertex.
    let known = |shift_m: f64| {
        (1..=4u64).map(move |id| ChangePoint {
            xyz: [E0 + id as f64 + shift_m, N0, 5.0],
            epoch: Epoch::Before,
            point_id: id,
            change: ChangeKind::Disappeared,
            response_m: 3.0,
            region: -1,
        })
    };
    let mut mixed = sample_set();
    mixed.points.extend(known(0.5));
    write_changes_ply(&changes, &mixed).unwrap();
    let r: EvalReport = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    assert_eq!(r.predictions.unknown_ids, 3);
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("changes.ply") && w.contains("vertex 0")),
        "{:?}",
        r.warnings
    );
    // Known ids far from the truth's points of those ids (at least 20 of them): refused.
    let far = ChangeSet {
        points: (0..5).flat_map(|_| known(300.0)).collect(),
    };
    write_changes_ply(&changes, &far).unwrap();
    let msg = eval_err(&root, &result);
    assert!(
        msg.contains("median 300.0 m") && msg.contains("another city"),
        "{msg}"
    );
}

/// Speed on a city-sized input (release build):
/// `cargo test --release --test eval -- --ignored eval_speed --nocapture`;
/// `CITYDIFF_EVAL_POINTS` sets the points per epoch (default 2M).
#[test]
#[ignore]
fn eval_speed() {
    use citydiff::camera::{Camera, CameraModel};
    use citydiff::io::colmap;
    use citydiff::sfm::{Image, Observation, Point3D, SfmModel, TrackElement};
    use std::io::Write;
    use std::time::Instant;
    let n: usize = std::env::var("CITYDIFF_EVAL_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000_000);
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    let t = root.join("truth");
    fs::create_dir_all(t.join("masks")).unwrap();
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let t0 = Instant::now();
    let mut changes = Vec::new();
    for (epoch, name) in [(Epoch::Before, "before"), (Epoch::After, "after")] {
        let mut w = std::io::BufWriter::new(
            fs::File::create(t.join(format!("points_{name}.csv"))).unwrap(),
        );
        writeln!(
            w,
            "point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z"
        )
        .unwrap();
        let mut model = SfmModel::default();
        model.cameras.insert(
            1,
            Camera {
                id: 1,
                model: CameraModel::Pinhole,
                width: 2464,
                height: 2056,
                params: vec![1000.0, 1000.0, 1232.0, 1028.0],
            },
        );
        for id in 1..=2u32 {
            model.images.insert(
                id,
                Image {
                    id,
                    pose: Pose::identity(),
                    camera_id: 1,
                    name: format!("{name}{id}.jpg"),
                    points2d: Vec::with_capacity(n),
                },
            );
        }
        for id in 1..=n as u64 {
            let p = [E0 + 1000.0 * rnd(), N0 + 1000.0 * rnd(), 30.0 * rnd()];
            let ground = rnd() < 0.3;
            let changed = !ground && rnd() < 0.1;
            writeln!(
                w,
                "{id},{},building,{},{},{:.3},{:.3},{:.3}",
                id / 100,
                u8::from(ground),
                u8::from(changed),
                p[0],
                p[1],
                p[2]
            )
            .unwrap();
            if changed || rnd() < 0.02 {
                changes.push(cp(epoch, id, epoch.expected_change(), p));
            }
            let k = model.images[&1].points2d.len() as u32;
            for img in 1..=2u32 {
                model
                    .images
                    .get_mut(&img)
                    .unwrap()
                    .points2d
                    .push(Observation {
                        xy: [1.0, 1.0],
                        point3d_id: Some(id),
                    });
            }
            model.points.push(Point3D {
                id,
                xyz: p,
                rgb: [0; 3],
                error: 0.5,
                track: vec![
                    TrackElement {
                        image_id: 1,
                        point2d_idx: k,
                    },
                    TrackElement {
                        image_id: 2,
                        point2d_idx: k,
                    },
                ],
            });
        }
        colmap::write_model_binary(&model, &root.join(name)).unwrap();
    }
    write_objects(&t, &[]);
    // 10 pairs of 2464 x 2056 masks, cameras looking north from the city's south edge.
    let cams = t.join("mask_cameras");
    fs::create_dir_all(&cams).unwrap();
    fs::write(
        cams.join("cameras.txt"),
        "1 SIMPLE_RADIAL 2464 2056 1200 1232 1028 -0.05\n",
    )
    .unwrap();
    let mut images = String::new();
    let mut pairs = Vec::new();
    for k in 0..10u32 {
        let pose = north_pose([E0 + 100.0 * k as f64 + 50.0, N0 + 1.0, 2.0]);
        let [qw, qx, qy, qz] = pose.qvec;
        let [tx, ty, tz] = pose.tvec;
        for (j, name) in [(0, "b"), (1, "a")] {
            images += &format!(
                "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} 1 {name}{k}.jpg\n\n",
                2 * k + j + 1
            );
            write_mask(
                &t.join(format!("masks/{k}_{name}.png")),
                2464,
                2056,
                |c, r| (c / 300 + r / 300) % 3 == 0,
            );
        }
        pairs.push(serde_json::json!({"before_image": format!("b{k}.jpg"), "after_image": format!("a{k}.jpg"),
            "before_mask": format!("masks/{k}_b.png"), "after_mask": format!("masks/{k}_a.png")}));
    }
    fs::write(cams.join("images.txt"), images).unwrap();
    fs::write(cams.join("points3D.txt"), "").unwrap();
    fs::write(
        t.join("masks/pairs.json"),
        serde_json::json!({"pairs": pairs}).to_string(),
    )
    .unwrap();
    let result = tmp.path().join("result");
    let nchanges = changes.len();
    write_result(&result, changes);
    println!(
        "setup: {n} points per epoch, {nchanges} changes, {:.1} s",
        t0.elapsed().as_secs_f64()
    );

    let t1 = Instant::now();
    let r = evaluate(&root, &result, &EvalOptions::default()).unwrap();
    let im = r.image.as_ref().unwrap();
    println!(
        "evaluate: {:.2} s (point mIoU {:.3}; {} images, {} points drawn, image mIoU {:.3})",
        t1.elapsed().as_secs_f64(),
        r.points.miou.unwrap(),
        im.images,
        im.points_drawn,
        im.scores.miou.unwrap()
    );
    let t2 = Instant::now();
    let r = run_baseline(
        &root,
        Baseline::C2c,
        &tmp.path().join("c2c"),
        &EvalOptions::default(),
    )
    .unwrap();
    println!(
        "c2c baseline: {:.2} s ({} changed points)",
        t2.elapsed().as_secs_f64(),
        r.predictions.total
    );
}

/// Both baselines on a city from `citydiff::synth` (the real producer of the truth layout):
/// the oracle, which knows the drift, must beat plain C2C, and every part of the report must
/// be filled. `SYNTH_BLOCKS="NX NY"` sets the size; `--nocapture` prints the tables.
#[test]
fn baselines_on_a_generated_city() {
    use citydiff::synth::{generate, Style, SynthParams};
    let blocks: Vec<u32> = std::env::var("SYNTH_BLOCKS")
        .ok()
        .map(|v| {
            v.split_whitespace()
                .filter_map(|s| s.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    let params = SynthParams {
        seed: 3,
        blocks_x: blocks.first().copied().unwrap_or(1),
        blocks_y: blocks.get(1).copied().unwrap_or(1),
        style: Style::Business,
        mask_pairs: 2,
        density: 0.5,
        ..SynthParams::default()
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("city");
    generate(&params, &root, &mut |_| {}).expect("generate");
    let opts = EvalOptions::default();
    let c2c = run_baseline(&root, Baseline::C2c, &tmp.path().join("c2c"), &opts).unwrap();
    let oracle = run_baseline(&root, Baseline::Oracle, &tmp.path().join("oracle"), &opts).unwrap();
    println!("{c2c}\n{oracle}");
    for r in [&c2c, &oracle] {
        assert_eq!(r.predictions.unknown_ids, 0, "{:?}", r.warnings);
        assert!(r
            .image
            .as_ref()
            .is_some_and(|im| im.images > 0 && im.scores.miou.is_some()));
        assert!(r.points.objects.overall.changed > 0);
    }
    assert!(oracle.points.miou.unwrap() > c2c.points.miou.unwrap());
    let reg = oracle.registration.unwrap();
    assert!(reg.registered.rms_m.unwrap() < 1e-6);
    assert!(reg.unregistered.unwrap().rms_m.unwrap() > 0.1);
}
