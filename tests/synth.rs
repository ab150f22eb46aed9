//! Invariants of the synthetic city (`citydiff::synth`): tracks, observations, truth files,
//! masks, determinism and the drift field, on small cities generated into the target folder.
//!
//! `figures` (ignored) generates a city of any size and prints its figures:
//! `SYNTH_BLOCKS="2 2"` or `SYNTH_AREA_KM2=1`, optional `SYNTH_OUT=DIR`, `SYNTH_STYLE`,
//! `cargo test --release --test synth figures -- --ignored --nocapture`.

#![allow(clippy::needless_range_loop)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use citydiff::io::colmap;
use citydiff::sfm::SfmModel;
use citydiff::synth::{generate, DriftField, ModelFormat, Style, SynthParams, SynthSummary};

/// A small city: one block, residential, few mask pairs (seconds in a debug build).
fn small_params(seed: u64) -> SynthParams {
    SynthParams {
        seed,
        blocks_x: 1,
        blocks_y: 1,
        style: Style::Residential,
        mask_pairs: 2,
        density: 0.5,
        ..SynthParams::default()
    }
}

fn out_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("synth-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The shared small city of the read-only tests.
fn city() -> &'static (PathBuf, SynthSummary) {
    static CITY: OnceLock<(PathBuf, SynthSummary)> = OnceLock::new();
    CITY.get_or_init(|| {
        let dir = out_dir("shared");
        let s = generate(&small_params(7), &dir, &mut |_| {}).expect("generate");
        (dir, s)
    })
}

struct TruthRow {
    id: u64,
    object: u32,
    kind: String,
    ground: bool,
    changed: bool,
    xyz: [f64; 3],
    other_seen: bool,
}

fn read_truth(path: &Path) -> Vec<TruthRow> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen"
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 9, "{l}");
            TruthRow {
                id: f[0].parse().unwrap(),
                object: f[1].parse().unwrap(),
                kind: f[2].to_string(),
                ground: f[3] == "1",
                changed: f[4] == "1",
                xyz: [
                    f[5].parse().unwrap(),
                    f[6].parse().unwrap(),
                    f[7].parse().unwrap(),
                ],
                other_seen: match f[8] {
                    "0" => false,
                    "1" => true,
                    v => panic!("other_seen {v:?} in {l}"),
                },
            }
        })
        .collect()
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn models(dir: &Path) -> [SfmModel; 2] {
    [
        colmap::read_model(&dir.join("before")).unwrap(),
        colmap::read_model(&dir.join("after")).unwrap(),
    ]
}

#[test]
fn tracks_see_their_points_and_reproject_within_noise() {
    let (dir, summary) = city();
    for (e, model) in models(dir).iter().enumerate() {
        assert!(
            model.points.len() > 1000,
            "epoch {e}: {} points",
            model.points.len()
        );
        assert_eq!(model.points.len(), summary.epochs[e].points);
        let mut worst: f64 = 0.0;
        for p in &model.points {
            assert!(p.track.len() >= 2);
            let mut err_sum = 0.0;
            for t in &p.track {
                let img = model.images.get(&t.image_id).expect("track names an image");
                let obs = img.points2d[t.point2d_idx as usize];
                assert_eq!(obs.point3d_id, Some(p.id));
                let cam = &model.cameras[&img.camera_id];
                let pc = img.pose.cam_from_world(p.xyz);
                assert!(pc[2] > 0.3, "point {} behind image {}", p.id, img.name);
                let px = cam.project(pc).unwrap();
                assert!(cam.in_image(obs.xy), "observation outside the image");
                assert!(
                    cam.in_image(px) || (px[0] - obs.xy[0]).abs() < 6.0,
                    "projection far outside"
                );
                let err = (px[0] - obs.xy[0]).hypot(px[1] - obs.xy[1]);
                // Pixel noise is at most 3 sigma per axis with sigma <= 1.2 px.
                assert!(
                    err <= 3.0 * 1.2 * 2f64.sqrt() + 1e-6,
                    "reprojection error {err} px"
                );
                worst = worst.max(err);
                err_sum += err;
            }
            let mean = err_sum / p.track.len() as f64;
            assert!(
                (mean - p.error).abs() < 1e-6,
                "stored error {} vs {}",
                p.error,
                mean
            );
        }
        assert!(worst > 0.5, "no pixel noise at all?");
        // Nearer surfaces get longer tracks (compared on one kind of surface).
        let rows = read_truth(&dir.join(format!("truth/points_{}.csv", ["before", "after"][e])));
        let kind: BTreeMap<u64, &str> = rows.iter().map(|r| (r.id, r.kind.as_str())).collect();
        let (mut near, mut far) = ((0usize, 0usize), (0usize, 0usize));
        for p in model.points.iter().filter(|p| kind[&p.id] == "building") {
            let d = p
                .track
                .iter()
                .map(|t| {
                    let c = model.images[&t.image_id].pose.center();
                    ((c[0] - p.xyz[0]).powi(2)
                        + (c[1] - p.xyz[1]).powi(2)
                        + (c[2] - p.xyz[2]).powi(2))
                    .sqrt()
                })
                .fold(f64::INFINITY, f64::min);
            if d < 18.0 {
                near = (near.0 + p.track.len(), near.1 + 1);
            } else if d > 30.0 {
                far = (far.0 + p.track.len(), far.1 + 1);
            }
        }
        let (mean_near, mean_far) = (near.0 as f64 / near.1 as f64, far.0 as f64 / far.1 as f64);
        eprintln!(
            "epoch {e}: mean track near {mean_near:.2} ({} points) vs far {mean_far:.2} ({})",
            near.1, far.1
        );
        assert!(
            mean_near > mean_far,
            "mean track near {mean_near:.2} vs far {mean_far:.2}"
        );
        // Many short tracks and a long tail.
        let h = model.track_length_histogram();
        let short: u64 = h.iter().take(5).sum();
        let long: u64 = h.iter().skip(8).sum();
        assert!(short > long, "{h:?}");
        assert!(long > 0 && h.len() > 15, "{h:?}");
    }
}

#[test]
fn truth_is_consistent_with_objects_and_epochs() {
    let (dir, summary) = city();
    let objects = read_json(&dir.join("truth/objects.json"));
    let mut by_id = BTreeMap::new();
    for o in objects["objects"].as_array().unwrap() {
        by_id.insert(o["id"].as_u64().unwrap() as u32, o.clone());
    }
    let ids: Vec<u32> = by_id.keys().copied().collect();
    let mut sorted = ids.clone();
    sorted.sort();
    assert_eq!(ids, sorted);
    let ms = models(dir);
    for (e, epoch) in ["before", "after"].iter().enumerate() {
        let rows = read_truth(&dir.join(format!("truth/points_{epoch}.csv")));
        assert_eq!(rows.len(), ms[e].points.len());
        let mut changed_by_kind: BTreeMap<String, u64> = BTreeMap::new();
        let mut model_ids: Vec<u64> = ms[e].points.iter().map(|p| p.id).collect();
        model_ids.sort();
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(
                r.id, model_ids[i],
                "rows sorted by point3d_id, one per point"
            );
            let o = &by_id[&r.object];
            assert_eq!(o["kind"].as_str().unwrap(), r.kind);
            assert_eq!(r.ground, r.kind == "ground");
            let epochs = o["epochs"].as_str().unwrap();
            assert!(
                epochs == "both" || epochs == *epoch,
                "point of a {epochs} object in {epoch}"
            );
            assert_eq!(r.changed, epochs != "both");
            assert_eq!(o["changed"].as_bool().unwrap(), r.changed);
            // The true position lies on the object, up to the reconstruction noise.
            let (lo, hi) = (&o["bbox_min"], &o["bbox_max"]);
            for k in 0..3 {
                let (a, b) = (lo[k].as_f64().unwrap(), hi[k].as_f64().unwrap());
                assert!(
                    r.xyz[k] > a - 2.5 && r.xyz[k] < b + 2.5,
                    "point {} off its object {}",
                    r.id,
                    r.object
                );
            }
            if r.changed {
                *changed_by_kind.entry(r.kind.clone()).or_default() += 1;
            } else {
                assert!(r.other_seen, "unchanged point {} marked unseen", r.id);
            }
        }
        let total_changed: u64 = changed_by_kind.values().sum();
        assert!(total_changed > 0, "{epoch}: no changed points");
        // The other drive looked at most changed places, not at all (the traversals differ
        // in coverage and camera tilt).
        let unseen = rows.iter().filter(|r| r.changed && !r.other_seen).count() as u64;
        assert!(
            unseen > 0 && unseen * 2 < total_changed,
            "{epoch}: {unseen} of {total_changed} changed points unseen by the other drive"
        );
        for (k, n) in &changed_by_kind {
            assert_eq!(summary.epochs[e].changed_points_by_kind[k], *n);
        }
    }
}

#[test]
fn after_epoch_is_drifted_by_the_stored_field() {
    let (dir, _) = city();
    let drift = DriftField::load(&dir.join("truth/drift.json")).unwrap();
    let [before, after] = models(dir);
    let rows_b = read_truth(&dir.join("truth/points_before.csv"));
    let rows_a = read_truth(&dir.join("truth/points_after.csv"));
    let by_id = |m: &SfmModel| {
        m.points
            .iter()
            .map(|p| (p.id, p.xyz))
            .collect::<BTreeMap<_, _>>()
    };
    let (pb, pa) = (by_id(&before), by_id(&after));
    for r in &rows_b {
        for k in 0..3 {
            assert!((pb[&r.id][k] - r.xyz[k]).abs() < 1e-4);
        }
    }
    let mut moved = 0.0f64;
    for r in &rows_a {
        let d = drift.displacement(r.xyz);
        for k in 0..3 {
            assert!(
                (pa[&r.id][k] - (r.xyz[k] + d[k])).abs() < 2e-3,
                "after point {} not drifted by the field",
                r.id
            );
        }
        moved = moved.max(d[0].hypot(d[1]));
    }
    assert!(moved > 0.5, "default drift moves points ({moved} m)");
    // Coordinates are UTM 48N sized; the CRS sidecar says so.
    let p = before.points[0].xyz;
    assert!(p[0] > 360_000.0 && p[0] < 380_000.0 && p[1] > 135_000.0 && p[1] < 151_000.0);
    for e in ["before", "after"] {
        assert_eq!(
            std::fs::read_to_string(dir.join(e).join("crs.txt"))
                .unwrap()
                .trim(),
            "EPSG:32648"
        );
    }
}

#[test]
fn masks_show_changes_from_true_poses() {
    let (dir, summary) = city();
    let pairs = read_json(&dir.join("truth/masks/pairs.json"));
    let pairs = pairs["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), summary.mask_pairs);
    assert!(!pairs.is_empty());
    let cams = colmap::read_model(&dir.join("truth/mask_cameras")).unwrap();
    assert_eq!(cams.images.len(), 2 * pairs.len());
    assert!(cams.points.is_empty());
    let [before, _] = models(dir);
    for pair in pairs {
        let mut changed_px = 0;
        for side in ["before", "after"] {
            let f = std::fs::File::open(
                dir.join("truth")
                    .join(pair[format!("{side}_mask")].as_str().unwrap()),
            )
            .unwrap();
            let mut reader = png::Decoder::new(std::io::BufReader::new(f))
                .read_info()
                .unwrap();
            let mut buf = vec![0u8; reader.output_buffer_size()];
            let info = reader.next_frame(&mut buf).unwrap();
            assert_eq!((info.width, info.height), (2464, 2056));
            assert_eq!(info.color_type, png::ColorType::Grayscale);
            assert!(buf.iter().all(|&v| v == 0 || v == 255));
            changed_px += buf.iter().filter(|&&v| v == 255).count();
            let name = pair[format!("{side}_image")].as_str().unwrap();
            assert!(
                cams.images.values().any(|i| i.name == name),
                "{name} not in mask_cameras"
            );
        }
        assert!(changed_px > 5000, "pair without change: {pair}");
        // Before images are stored undrifted: their mask pose is their model pose.
        let name = pair["before_image"].as_str().unwrap();
        let a = cams.images.values().find(|i| i.name == name).unwrap();
        let b = before.images.values().find(|i| i.name == name).unwrap();
        for k in 0..3 {
            assert!((a.pose.center()[k] - b.pose.center()[k]).abs() < 1e-6);
        }
    }
}

/// Every file under `dir`, relative path to bytes.
fn all_files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_identical_bytes_whatever_the_threads() {
    let params = small_params(11);
    let run = |name: &str, threads: usize| {
        let dir = out_dir(name);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| generate(&params, &dir, &mut |_| {}))
            .unwrap();
        dir
    };
    let a = all_files(&run("det-1", 1));
    let b = all_files(&run("det-3", 3));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(a.len() >= 15, "{:?}", a.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(v == &b[k], "{} differs between thread counts", k.display());
    }
    let other = SynthParams {
        seed: 12,
        ..params.clone()
    };
    let dir = out_dir("det-other");
    generate(&other, &dir, &mut |_| {}).unwrap();
    let c = all_files(&dir);
    assert_ne!(
        a[Path::new("before/points3D.bin")],
        c[Path::new("before/points3D.bin")]
    );
}

#[test]
fn zero_drift_keeps_the_after_epoch_in_the_true_frame_and_text_matches_binary() {
    let params = SynthParams {
        drift_scale: 0.0,
        mask_pairs: 1,
        ..small_params(5)
    };
    let dir_bin = out_dir("zero-bin");
    generate(&params, &dir_bin, &mut |_| {}).unwrap();
    let drift = DriftField::load(&dir_bin.join("truth/drift.json")).unwrap();
    assert_eq!(drift.displacement([370_100.0, 143_100.0, 20.0]), [0.0; 3]);
    let [_, after] = models(&dir_bin);
    let rows = read_truth(&dir_bin.join("truth/points_after.csv"));
    let xyz: BTreeMap<u64, [f64; 3]> = after.points.iter().map(|p| (p.id, p.xyz)).collect();
    for r in &rows {
        for k in 0..3 {
            assert!((xyz[&r.id][k] - r.xyz[k]).abs() < 1e-4);
        }
    }
    // The after images' stored poses are their true poses.
    let cams = colmap::read_model(&dir_bin.join("truth/mask_cameras")).unwrap();
    let mut checked = 0;
    for img in cams.images.values().filter(|i| i.name.starts_with("after")) {
        let stored = after.images.values().find(|i| i.name == img.name).unwrap();
        for k in 0..3 {
            assert!((stored.pose.center()[k] - img.pose.center()[k]).abs() < 1e-6);
        }
        checked += 1;
    }
    assert!(checked > 0);

    let dir_txt = out_dir("zero-txt");
    generate(
        &SynthParams {
            model_format: ModelFormat::Text,
            ..params
        },
        &dir_txt,
        &mut |_| {},
    )
    .unwrap();
    assert!(
        dir_txt.join("before/points3D.txt").is_file()
            && !dir_txt.join("before/points3D.bin").is_file()
    );
    let (b, t) = (models(&dir_bin), models(&dir_txt));
    assert_eq!(b[0], t[0]);
    assert_eq!(b[1], t[1]);
    assert_eq!(
        std::fs::read(dir_bin.join("truth/points_after.csv")).unwrap(),
        std::fs::read(dir_txt.join("truth/points_after.csv")).unwrap()
    );
}

#[test]
fn bad_parameters_are_refused_by_name() {
    let dir = out_dir("bad");
    for (params, field) in [
        (
            SynthParams {
                blocks_x: 0,
                ..SynthParams::default()
            },
            "blocks_x",
        ),
        (
            SynthParams {
                image_spacing_m: f64::NAN,
                ..SynthParams::default()
            },
            "image_spacing_m",
        ),
        (
            SynthParams {
                density: 0.0,
                ..SynthParams::default()
            },
            "density",
        ),
        (
            SynthParams {
                bump_sigma_m: [100.0, 50.0],
                ..SynthParams::default()
            },
            "bump_sigma_m",
        ),
        (
            SynthParams {
                area_km2: Some(1e6),
                ..SynthParams::default()
            },
            "area_km2",
        ),
        (
            SynthParams {
                blocks_x: 40,
                blocks_y: 40,
                ..SynthParams::default()
            },
            "blocks_x",
        ),
    ] {
        let e = generate(&params, &dir, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains(field), "{e}");
    }
    assert!(!dir.exists(), "nothing written for bad parameters");
    let toml_like: Result<SynthParams, _> = serde_json::from_str("{\"seed\": 3, \"blocks\": 2}");
    assert!(toml_like.is_err(), "unknown fields are refused");
    let p: SynthParams = serde_json::from_str("{\"seed\": 3, \"style\": \"residential\"}").unwrap();
    assert_eq!(
        (p.seed, p.style, p.image_spacing_m),
        (3, Style::Residential, 0.6)
    );
}

/// Generates a city of any size and prints its figures (see the module docs).
#[test]
#[ignore]
fn figures() {
    let mut params = SynthParams {
        seed: 1,
        ..SynthParams::default()
    };
    if let Ok(a) = std::env::var("SYNTH_AREA_KM2") {
        params.area_km2 = Some(a.parse().unwrap());
    }
    if let Ok(b) = std::env::var("SYNTH_BLOCKS") {
        let v: Vec<u32> = b.split_whitespace().map(|s| s.parse().unwrap()).collect();
        params.blocks_x = v[0];
        params.blocks_y = v[1];
    }
    if let Ok(s) = std::env::var("SYNTH_STYLE") {
        params.style = s.parse().unwrap();
    }
    if let Ok(d) = std::env::var("SYNTH_DENSITY") {
        params.density = d.parse().unwrap();
    }
    if let Ok(m) = std::env::var("SYNTH_MASKS") {
        params.mask_pairs = m.parse().unwrap();
    }
    let dir = std::env::var("SYNTH_OUT")
        .map(PathBuf::from)
        .unwrap_or_else(|_| out_dir("figures"));
    let t0 = std::time::Instant::now();
    let summary = generate(&params, &dir, &mut |m| {
        eprintln!("[{:7.2}s] {m}", t0.elapsed().as_secs_f64())
    })
    .unwrap();
    eprintln!("wall {:.2} s", t0.elapsed().as_secs_f64());
    println!("{}", serde_json::to_string_pretty(&summary).unwrap());
}
