//! `citydiff::reconstruct` end to end on the 29 Lund street photos (tests/fixtures/lund-images):
//! COLMAP features, spatial matching, mapping with the fixed EXIF focal length, and
//! geo-registration to the photos' EXIF GPS.
//!
//! Needs the `colmap` binary (tools/install-colmap.sh installs Debian's 3.8; CI runs it).
//! Without it the COLMAP test prints `SKIPPED: colmap not installed` and returns; set
//! `CITYDIFF_REQUIRE_COLMAP=1` to make that a failure instead.

use std::path::{Path, PathBuf};
use std::time::Instant;

use citydiff::crs::{Crs, Transformer};
use citydiff::io::{self, colmap};
use citydiff::reconstruct::colmap_runner::Colmap;
use citydiff::reconstruct::{poses, reconstruct, ReconstructError, ReconstructOptions};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lund-images")
}

/// COLMAP, or `None` after saying loudly that the test is skipped.
fn colmap_or_skip(test: &str) -> Option<Colmap> {
    match Colmap::locate(None) {
        Ok(c) => Some(c),
        Err(e) => {
            if std::env::var_os("CITYDIFF_REQUIRE_COLMAP").is_some_and(|v| v != "0") {
                panic!("{test}: COLMAP required (CITYDIFF_REQUIRE_COLMAP) but: {e}");
            }
            eprintln!("SKIPPED: colmap not installed ({test}): {e}");
            None
        }
    }
}

#[test]
fn lund_photos_register_and_fit_exif_gps() {
    let Some(found) = colmap_or_skip("lund_photos_register_and_fit_exif_gps") else {
        return;
    };
    eprintln!("using COLMAP {} at {}", found.version, found.path.display());
    let tmp = tempfile::tempdir().unwrap();
    // CITYDIFF_KEEP_TEST_OUT=DIR keeps the output for a look.
    let out_dir =
        std::env::var_os("CITYDIFF_KEEP_TEST_OUT").map_or(tmp.path().to_path_buf(), PathBuf::from);
    let mut opts = ReconstructOptions::new(fixtures(), out_dir.clone());
    // The reference model's settings (shared/data/colmap-lund/SOURCE.md): EXIF FocalLength
    // 4.3 mm on the iPhone 4S's 4.54 mm sensor = 970 px, fixed.
    opts.sensor_width_mm = Some(4.54);
    // Phone GPS (10 m accuracy) and 2-16 m between photos of a forward walk: pairs within
    // 20 m (the paper's vehicle shot every 0.6 m) chain into a bent model; the whole 180 m
    // street (all 406 pairs, as the reference model) keeps its scale.
    opts.max_match_distance_m = 250.0;
    opts.max_image_size_px = 1024;
    opts.num_threads = Some(2);
    let start = Instant::now();
    let report =
        reconstruct(&opts, &mut |msg| eprintln!("  {msg}")).unwrap_or_else(|e| panic!("{e}"));
    let wall_s = start.elapsed().as_secs_f64();
    eprintln!("{report}");
    eprintln!("wall time {wall_s:.1} s");

    // Most images registered, a real point cloud.
    assert_eq!(report.images_total, 29);
    assert_eq!(report.images_with_position, 29);
    assert!(
        report.images_registered >= 25,
        "only {} of 29 registered",
        report.images_registered
    );
    assert!(report.points >= 500, "only {} points", report.points);
    assert!(report.mean_reproj_error_px > 0.0 && report.mean_reproj_error_px < 2.0);
    assert!(report.track_length_hist.len() > 3);
    assert_eq!(report.crs, "EPSG:32633");
    assert_eq!(
        report.camera.prior_focal_length_px.map(|f| f.round()),
        Some(970.0)
    );
    assert!(report.camera.focal_fixed);
    // Phone-GPS accuracy (the reference model fits with a mean of about 4 m). COLMAP's
    // matching is not deterministic with threads, and the mapper, given one database, bends
    // the walk for some random seeds: 18-25.jpg off in a CI run (8 of 29, scale 20.9 m/unit
    // instead of 15.9); on one kept database seeds 1, 3 and 8 of 0-8 left 22-25.jpg out.
    // reconstruct maps again (seeds 0, 1, ...) while under 80% of the images fit, up to 5
    // times; the robust fit names the remaining outliers; at most a quarter of the images may
    // be, and the accuracy must hold for the rest.
    assert!((1..=5).contains(&report.mapping_attempts));
    let g = &report.georef;
    eprintln!("outliers {:?}", g.outlier_images);
    let outliers = g.pairs - g.inliers;
    assert!(
        outliers <= (report.images_registered / 4).max(3) && g.inliers >= 20,
        "{outliers} outliers, {} inliers",
        g.inliers
    );
    assert!(
        g.inlier_residual_mean_m < 8.0,
        "inlier mean residual {} m",
        g.inlier_residual_mean_m
    );
    assert!(
        g.residual_median_m < 8.0,
        "median residual {} m",
        g.residual_median_m
    );
    assert!(
        (5.0..40.0).contains(&g.transform.scale),
        "scale {}",
        g.transform.scale
    );

    // The written model: COLMAP binary in UTM 33N metres, with crs.txt, as inspect reads it.
    let model_dir = out_dir.join("model");
    let model = colmap::read_model(&model_dir).unwrap();
    assert_eq!(model.images.len(), report.images_registered);
    assert_eq!(model.points.len(), report.points);
    let crs = io::read_crs_sidecar(&model_dir).unwrap().unwrap();
    assert_eq!(crs.epsg, Some(32633));
    let inspected =
        citydiff::inspect::inspect_path(&model_dir, &Default::default(), 65_536).unwrap();
    assert_eq!(inspected.point_count as usize, report.points);
    assert!(
        inspected
            .crs
            .as_deref()
            .is_some_and(|c| c.contains("32633")),
        "{:?}",
        inspected.crs
    );

    // Independent check of the fit: each camera centre against its photo's EXIF GPS,
    // projected here rather than by the code under test.
    let to_utm = Transformer::new(&Crs::parse("EPSG:4326").unwrap(), &crs).unwrap();
    let inlier: std::collections::HashMap<&str, bool> = g
        .per_image
        .iter()
        .map(|r| (r.name.as_str(), r.inlier))
        .collect();
    let (mut all, mut good) = (Vec::new(), Vec::new());
    for img in model.images.values() {
        let exif = poses::read_exif(&fixtures().join(&img.name))
            .unwrap()
            .unwrap();
        let gps = to_utm.transform_point(exif.gps.unwrap()).unwrap();
        let c = img.pose.center();
        let d =
            ((c[0] - gps[0]).powi(2) + (c[1] - gps[1]).powi(2) + (c[2] - gps[2]).powi(2)).sqrt();
        all.push(d);
        if inlier[img.name.as_str()] {
            good.push(d);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        (mean(&all) - g.residual_mean_m).abs() < 1e-6,
        "{} vs {}",
        mean(&all),
        g.residual_mean_m
    );
    assert!((mean(&good) - g.inlier_residual_mean_m).abs() < 1e-6);
    assert!(mean(&good) < 8.0);
    // The points lie around the street, not scattered by a wrong scale.
    let b = inspected.bounds.unwrap();
    let centre = to_utm.transform_point([13.1949, 55.6989, 35.0]).unwrap();
    for (k, &c) in centre.iter().enumerate().take(2) {
        assert!(
            b.min[k] > c - 2000.0 && b.max[k] < c + 2000.0,
            "bounds {b:?}"
        );
    }

    // The report on disk is the one returned.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("reconstruct_report.json")).unwrap())
            .unwrap();
    assert_eq!(
        json["images_registered"].as_u64(),
        Some(report.images_registered as u64)
    );
    assert_eq!(
        json["georef"]["per_image"].as_array().map(|a| a.len()),
        Some(g.pairs)
    );
    assert!(out_dir.join("colmap/colmap.log").is_file());
}

#[test]
fn missing_colmap_is_a_clear_error() {
    let out = tempfile::tempdir().unwrap();
    let mut opts = ReconstructOptions::new(fixtures(), out.path().to_path_buf());
    opts.colmap_bin = Some(PathBuf::from("/nonexistent/bin/colmap"));
    let e = reconstruct(&opts, &mut |_| {}).unwrap_err();
    assert!(matches!(e, ReconstructError::ColmapMissing { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("apt-get install colmap") && msg.contains("/nonexistent/bin/colmap"),
        "{msg}"
    );
}

#[test]
fn bad_options_and_inputs_are_refused_before_colmap_runs() {
    let out = tempfile::tempdir().unwrap();
    let mut opts = ReconstructOptions::new(fixtures(), out.path().to_path_buf());
    opts.max_match_distance_m = -1.0;
    let e = reconstruct(&opts, &mut |_| {}).unwrap_err();
    assert!(
        matches!(
            e,
            ReconstructError::BadOption {
                name: "max_match_distance_m",
                ..
            }
        ),
        "{e}"
    );
    for (attempts, fraction, residual_m, field) in [
        (0, 0.8, 8.0, "mapping_attempts"),
        (3, 1.5, 8.0, "min_inlier_fraction"),
        (3, 0.8, 0.0, "max_fit_residual_m"),
        (3, 0.8, f64::NAN, "max_fit_residual_m"),
    ] {
        let mut opts = ReconstructOptions::new(fixtures(), out.path().to_path_buf());
        opts.mapping_attempts = attempts;
        opts.min_inlier_fraction = fraction;
        opts.max_fit_residual_m = residual_m;
        let e = reconstruct(&opts, &mut |_| {}).unwrap_err();
        assert!(
            matches!(e, ReconstructError::BadOption { name, .. } if name == field),
            "{e}"
        );
    }
    let opts = ReconstructOptions::new(out.path().join("no-such-dir"), out.path().to_path_buf());
    let e = reconstruct(&opts, &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("no-such-dir"), "{e}");
}

/// A stand-in for COLMAP (a shell script): `help` prints a 3.8 banner, features and matching
/// do nothing, and `mapper --random_seed=S` copies `models/seed_S` (if there is one) to
/// `OUTPUT/0`, so each mapping attempt's outcome is fixed by the test.
fn fake_colmap(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let models = dir.join("models");
    let script = format!(
        r#"#!/bin/sh
cmd="$1"; shift
case "$cmd" in
  help) echo "COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo"
        echo "              (Commit Unknown on Unknown without CUDA)" ;;
  mapper)
    out=""; seed=0
    for a in "$@"; do
      case "$a" in
        --output_path=*) out="${{a#--output_path=}}" ;;
        --random_seed=*) seed="${{a#--random_seed=}}" ;;
      esac
    done
    echo "Finding good initial image pair"
    if [ -d "{models}/seed_$seed" ]; then cp -r "{models}/seed_$seed" "$out/0"; fi ;;
  *) ;;
esac
exit 0
"#,
        models = models.display()
    );
    let path = dir.join("colmap");
    std::fs::write(&path, script).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
    path
}

/// A model of the Lund photos whose cameras sit at their EXIF GPS positions (UTM 33N) in a
/// COLMAP-like frame (scale 1/16, `y` down), the ones in `bent` pushed 60 m sideways.
fn lund_model(bent: &[usize]) -> citydiff::sfm::SfmModel {
    lund_model_with(|i, _| if bent.contains(&(i + 1)) { 60.0 } else { 0.0 })
}

/// `reconstruct` of the Lund photos into `out` with the fake COLMAP `colmap_bin`, allowing
/// `attempts` mapping attempts: the report and the progress lines.
fn run_fake(
    colmap_bin: &Path,
    out: &Path,
    attempts: u32,
) -> (
    citydiff::reconstruct::report::ReconstructReport,
    Vec<String>,
) {
    let mut opts = ReconstructOptions::new(fixtures(), out.to_path_buf());
    opts.colmap_bin = Some(colmap_bin.to_path_buf());
    opts.sensor_width_mm = Some(4.54);
    opts.max_match_distance_m = 250.0;
    opts.mapping_attempts = attempts;
    let mut lines = Vec::new();
    let report =
        reconstruct(&opts, &mut |l| lines.push(l.to_string())).unwrap_or_else(|e| panic!("{e}"));
    (report, lines)
}

/// [`lund_model`] with image `i` of `n` pushed `side_m(i, n)` metres east.
fn lund_model_with(side_m: impl Fn(usize, usize) -> f64) -> citydiff::sfm::SfmModel {
    use citydiff::camera::{Camera, CameraModel};
    use citydiff::sfm::{Image, Observation, Point3D, Pose, SfmModel, TrackElement};
    let to_utm = Transformer::new(
        &Crs::parse("EPSG:4326").unwrap(),
        &Crs::parse("EPSG:32633").unwrap(),
    )
    .unwrap();
    let mut names: Vec<String> = std::fs::read_dir(fixtures())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".jpg"))
        .collect();
    names.sort();
    let world: Vec<[f64; 3]> = names
        .iter()
        .map(|n| {
            let gps = poses::read_exif(&fixtures().join(n)).unwrap().unwrap().gps;
            to_utm.transform_point(gps.unwrap()).unwrap()
        })
        .collect();
    let c = world[0];
    let mut model = SfmModel::default();
    model.cameras.insert(
        1,
        Camera {
            id: 1,
            model: CameraModel::SimpleRadial,
            width: 1024,
            height: 768,
            params: vec![970.0, 512.0, 384.0, 0.0],
        },
    );
    let n = names.len();
    for (i, (name, w)) in names.iter().zip(&world).enumerate() {
        let side_m = side_m(i, n);
        // world (east, north, up) -> model (east, -up, north) / 16: a proper rotation.
        let centre = [
            (w[0] - c[0] + side_m) / 16.0,
            -(w[2] - c[2]) / 16.0,
            (w[1] - c[1]) / 16.0,
        ];
        let mut points2d = Vec::new();
        if i + 1 < n {
            points2d.push(Observation {
                xy: [500.0, 380.0],
                point3d_id: Some(i as u64 + 1),
            });
        }
        if i > 0 {
            points2d.push(Observation {
                xy: [520.0, 390.0],
                point3d_id: Some(i as u64),
            });
        }
        model.images.insert(
            i as u32 + 1,
            Image {
                id: i as u32 + 1,
                pose: Pose::from_center_and_rotation(centre, nalgebra::Rotation3::identity()),
                camera_id: 1,
                name: name.clone(),
                points2d,
            },
        );
    }
    for i in 0..n - 1 {
        let a = &model.images[&(i as u32 + 1)];
        let ca = a.pose.center();
        model.points.push(Point3D {
            id: i as u64 + 1,
            xyz: [ca[0], ca[1], ca[2] + 1.0],
            rgb: [128; 3],
            error: 0.5,
            track: vec![
                TrackElement {
                    image_id: i as u32 + 1,
                    point2d_idx: 0,
                },
                TrackElement {
                    image_id: i as u32 + 2,
                    point2d_idx: u32::from(i + 2 < n),
                },
            ],
        });
    }
    model
}

/// A model bent smoothly along the whole walk (seed 0: every image fits loosely, none stands
/// out) is mapped again; the straight one (seed 1) is kept. With one attempt, the bent one is
/// kept with a warning.
#[test]
fn smoothly_bent_models_are_mapped_again() {
    let tmp = tempfile::tempdir().unwrap();
    let colmap_bin = fake_colmap(tmp.path());
    let arch = |i: usize, n: usize| 60.0 * (std::f64::consts::PI * i as f64 / (n - 1) as f64).sin();
    colmap::write_model_binary(&lund_model_with(arch), &tmp.path().join("models/seed_0")).unwrap();
    colmap::write_model_binary(&lund_model(&[]), &tmp.path().join("models/seed_1")).unwrap();
    let run = |attempts: u32, out: &str| run_fake(&colmap_bin, &tmp.path().join(out), attempts);
    let (report, lines) = run(1, "one");
    let g = &report.georef;
    assert!(
        g.inlier_residual_mean_m > 8.0,
        "{}",
        g.inlier_residual_mean_m
    );
    assert!(
        g.inliers as f64 >= 0.8 * 29.0,
        "the arch must not show as outliers: {} inliers",
        g.inliers
    );
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("on average") && w.contains("bent")),
        "{:?} {lines:#?}",
        report.warnings
    );
    let (report, lines) = run(5, "five");
    assert_eq!(report.mapping_attempts, 2, "{lines:#?}");
    assert!(report.georef.residual_max_m < 0.01);
    assert!(report.warnings.iter().all(|w| !w.contains("bent")));
    assert!(lines
        .iter()
        .any(|l| l.contains("on average") && l.contains("mapping again")));
}

/// A bent model (seed 0) and no model (seed 1) are mapped again; the straight one (seed 2) is
/// kept. With two attempts allowed, the better of the two bad ones is kept, with a warning.
#[test]
fn bent_models_are_mapped_again() {
    let tmp = tempfile::tempdir().unwrap();
    let colmap_bin = fake_colmap(tmp.path());
    colmap::write_model_binary(
        &lund_model(&[18, 19, 20, 21, 22, 23, 24, 25]),
        &tmp.path().join("models/seed_0"),
    )
    .unwrap();
    colmap::write_model_binary(&lund_model(&[]), &tmp.path().join("models/seed_2")).unwrap();
    // Both runs write into one folder (the second finds the first one's attempts there).
    let run = |attempts: u32| run_fake(&colmap_bin, &tmp.path().join("out2"), attempts);
    let (report, lines) = run(5);
    assert_eq!(report.mapping_attempts, 3, "{lines:#?}");
    assert_eq!(
        report.georef.inliers, 29,
        "{:?}",
        report.georef.outlier_images
    );
    assert!(
        report.georef.residual_max_m < 0.01,
        "{}",
        report.georef.residual_max_m
    );
    assert!((report.georef.transform.scale - 16.0).abs() < 1e-6);
    assert!(
        report.warnings.iter().all(|w| !w.contains("bent")),
        "{:?}",
        report.warnings
    );
    assert_eq!(
        lines.iter().filter(|l| l.contains("mapping again")).count(),
        2,
        "{lines:#?}"
    );

    let (report, _) = run(2);
    assert_eq!(report.mapping_attempts, 2);
    let mut outliers = report.georef.outlier_images.clone();
    outliers.sort();
    let expected: Vec<String> = (18..=25).map(|i| format!("{i:02}.jpg")).collect();
    assert_eq!(outliers, expected);
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("21 of 29") && w.contains("bent")),
        "{:?}",
        report.warnings
    );
    // The second run went into the first one's folder: its third attempt's folder is gone.
    let work = tmp.path().join("out2/colmap");
    assert!(work.join("sparse_1").is_dir());
    assert!(
        !work.join("sparse_2").exists(),
        "a stale attempt folder is left"
    );
}
