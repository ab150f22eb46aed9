//! The whole pipeline through the binary on a synthetic city: determinism across thread
//! counts, sharding, resuming a killed run, the tiled layer against the one-tile layer, and a
//! corrupt tile failing alone.
//!
//! One 2 x 2 block city (seed 5, about 0.13 km², 11 tiles of 150 m, with its LiDAR-like
//! copy and its LiDAR scan) is generated once per test binary; registration uses the `fast` optimiser (the PointNet takes about half a minute per tile).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The outputs that must be byte-identical between runs (the reports carry timings).
const DATA_FILES: &[&str] = &[
    "changes.ply",
    "changes.las",
    "changes.geojson",
    "warp_field.json",
    "after_registered.ply",
];

fn citydiff(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(out: Output, what: &str) -> Output {
    assert!(
        out.status.success(),
        "{what}: exit {:?}\n{}\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `citydiff eval --truth TRUTH --result RESULT`, which must succeed.
fn eval(truth: &Path, result: &Path) -> Output {
    ok(
        citydiff(&[
            "eval",
            "--truth",
            truth.to_str().unwrap(),
            "--result",
            result.to_str().unwrap(),
        ]),
        "eval",
    )
}

struct City {
    _dir: tempfile::TempDir,
    root: PathBuf,
    config: PathBuf,
    /// A reference `detect --threads 2` run.
    reference: PathBuf,
}

fn city() -> &'static City {
    static CITY: OnceLock<City> = OnceLock::new();
    CITY.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("city");
        ok(
            citydiff(&[
                "synth",
                "--out",
                root.to_str().unwrap(),
                "--seed",
                "5",
                "--lidar-copy",
                "--lidar-scan",
            ]),
            "synth",
        );
        let config = dir.path().join("fast.toml");
        std::fs::write(&config, "[register]\noptimizer = \"fast\"\n").unwrap();
        let reference = dir.path().join("reference");
        let c = City {
            root,
            config,
            reference: reference.clone(),
            _dir: dir,
        };
        ok(
            detect(&c, &reference, &["--threads", "2"]),
            "reference detect",
        );
        c
    })
}

/// `citydiff --config CONFIG SUBCOMMAND --before CITY/before --after CITY/after OUT_FLAG OUT
/// EXTRA..` (`detect --out DIR` or `ingest --store DIR`).
fn city_args(
    c: &City,
    config: &Path,
    sub: &str,
    out_flag: &str,
    out: &Path,
    extra: &[&str],
) -> Vec<String> {
    let mut args = vec![
        "--config".to_string(),
        config.to_string_lossy().into_owned(),
        sub.into(),
        "--before".into(),
        c.root.join("before").to_string_lossy().into_owned(),
        "--after".into(),
        c.root.join("after").to_string_lossy().into_owned(),
        out_flag.into(),
        out.to_string_lossy().into_owned(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn run_args(args: &[String]) -> Output {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    citydiff(&refs)
}

/// `detect` with the city's configuration.
fn detect_args(c: &City, out: &Path, extra: &[&str]) -> Vec<String> {
    city_args(c, &c.config, "detect", "--out", out, extra)
}

fn detect(c: &City, out: &Path, extra: &[&str]) -> Output {
    run_args(&detect_args(c, out, extra))
}

/// `detect` with another configuration file.
fn detect_with(c: &City, config: &Path, out: &Path) -> Output {
    run_args(&city_args(c, config, "detect", "--out", out, &[]))
}

/// `ingest` into `store` with the city's configuration.
fn ingest(c: &City, store: &Path) -> Output {
    run_args(&city_args(c, &c.config, "ingest", "--store", store, &[]))
}

fn assert_same_outputs(a: &Path, b: &Path) {
    for f in DATA_FILES {
        let x = std::fs::read(a.join(f)).unwrap_or_else(|e| panic!("{}: {e}", a.join(f).display()));
        let y = std::fs::read(b.join(f)).unwrap_or_else(|e| panic!("{}: {e}", b.join(f).display()));
        assert!(
            x == y,
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

#[test]
fn detect_writes_every_output_and_finds_changes() {
    let c = city();
    let r = &c.reference;
    for f in DATA_FILES.iter().chain(&["report.json", "report.html"]) {
        assert!(r.join(f).is_file(), "{f} missing");
    }
    // Every point output names the CRS (the PLYs in a `comment crs` line).
    let crs_of = |f: &str| {
        let reader = citydiff::io::open(&r.join(f), &Default::default()).unwrap();
        reader.info().crs.clone().and_then(|c| c.epsg)
    };
    let las_crs = crs_of("changes.las");
    assert!(las_crs.is_some());
    assert_eq!(crs_of("changes.ply"), las_crs);
    assert_eq!(crs_of("after_registered.ply"), las_crs);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(r.join("report.json")).unwrap()).unwrap();
    let s = &report["summary"];
    assert_eq!(report["units"], "x, y in metres; z in metres");
    let html = std::fs::read_to_string(r.join("report.html")).unwrap();
    assert!(html.contains("in the CRS's units (x, y in metres; z in metres)"));
    assert_eq!(s["tiles_failed"], 0);
    assert!(s["tiles_ok"].as_u64().unwrap() >= 4, "{s}");
    assert!(s["disappeared_points"].as_u64().unwrap() > 500, "{s}");
    assert!(s["appeared_points"].as_u64().unwrap() > 500, "{s}");
    // The GeoJSON has one feature per region, each a closed ring.
    let gj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(r.join("changes.geojson")).unwrap()).unwrap();
    let features = gj["features"].as_array().unwrap();
    assert_eq!(features.len() as u64, s["regions"].as_u64().unwrap());
    for f in features {
        let ring = f["geometry"]["coordinates"][0].as_array().unwrap();
        assert!(ring.len() >= 4 && ring.first() == ring.last());
        assert!(f["properties"]["area_m2"].as_f64().unwrap() > 0.0);
    }
    // changes.las holds the same points as changes.ply.
    let ply = citydiff::eval::read_changes_ply(&r.join("changes.ply")).unwrap();
    let las = citydiff::io::read_all(&r.join("changes.las"), &Default::default()).unwrap();
    assert_eq!(las.1.len(), ply.len());
    let html = std::fs::read_to_string(r.join("report.html")).unwrap();
    assert_eq!(html.matches("data:image/png;base64,").count(), 4);
    // And eval scores it well above the plain cloud-to-cloud baseline.
    let out = eval(&c.root, r);
    let text = String::from_utf8_lossy(&out.stdout);
    let miou: f64 = text
        .lines()
        .find(|l| l.contains("mIoU over both epochs"))
        .and_then(|l| l.split_whitespace().last())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{text}"));
    assert!(miou > 0.6, "mIoU {miou}\n{text}");
}

#[test]
fn one_and_two_threads_give_identical_outputs() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let one = dir.path().join("one");
    ok(detect(c, &one, &["--threads", "1"]), "detect --threads 1");
    assert_same_outputs(&one, &c.reference);
}

#[test]
fn three_shards_and_stitch_equal_one_detect() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let cfg = c.config.to_str().unwrap();
    ok(ingest(c, &run.join("store")), "ingest");
    // Compare before every shard registered is a usage error naming the missing tile.
    ok(
        citydiff(&[
            "--config", cfg, "register", "--out", run_s, "--shard", "0/3",
        ]),
        "register 0/3",
    );
    let early = citydiff(&["--config", cfg, "compare", "--out", run_s, "--shard", "0/3"]);
    assert_eq!(early.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&early.stderr).contains("no register result"));
    for stage in ["register", "compare"] {
        for shard in ["0/3", "1/3", "2/3"] {
            ok(
                citydiff(&[
                    "--config",
                    cfg,
                    stage,
                    "--out",
                    run_s,
                    "--shard",
                    shard,
                    "--threads",
                    "1",
                ]),
                stage,
            );
        }
    }
    ok(
        citydiff(&["--config", cfg, "stitch", "--out", run_s]),
        "stitch",
    );
    assert_same_outputs(&run, &c.reference);
    // The report holds what each shard's process did, as detect's holds its stages.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let tiles = report["summary"]["tiles"].as_u64().unwrap();
    let stages = report["stages"].as_array().unwrap();
    let shards: Vec<String> = stages
        .iter()
        .map(|s| {
            format!(
                "{} {}",
                s["stage"].as_str().unwrap(),
                s["shard"].as_str().unwrap()
            )
        })
        .collect();
    assert_eq!(
        shards,
        [
            "register 0/3",
            "register 1/3",
            "register 2/3",
            "compare 0/3",
            "compare 1/3",
            "compare 2/3"
        ]
    );
    for stage in ["register", "compare"] {
        let of_stage = || stages.iter().filter(|s| s["stage"] == stage);
        let sum = |field: &str| of_stage().map(|s| s[field].as_u64().unwrap()).sum::<u64>();
        assert_eq!(sum("tiles"), tiles, "{stage}: {stages:?}");
        assert_eq!(sum("ok") + sum("skipped") + sum("failed"), tiles, "{stage}");
    }
}

/// The stage subcommands reuse a tile's result only if it was computed over the same store
/// with the same configuration: compare recomputes under another `[compare]`, stitch and
/// compare refuse results of another configuration (exit 2, naming the stage to run again),
/// and the recomputed run equals a fresh `detect` with the new configuration.
#[test]
fn stage_commands_recompute_under_another_configuration() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    copy_dir(&c.reference, &run);
    let run_s = run.to_str().unwrap();
    let tau3 = dir.path().join("tau3.toml");
    std::fs::write(
        &tau3,
        "[register]\noptimizer = \"fast\"\n[compare]\ntau_cd_m = 3.0\n",
    )
    .unwrap();
    let tau3_s = tau3.to_str().unwrap();
    let refused = citydiff(&["--config", tau3_s, "stitch", "--out", run_s]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("run `citydiff compare`"));
    let out = ok(
        citydiff(&["--config", tau3_s, "compare", "--out", run_s]),
        "compare, tau 3",
    );
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(text.contains(" 0 reused"), "{text}");
    ok(
        citydiff(&["--config", tau3_s, "stitch", "--out", run_s]),
        "stitch, tau 3",
    );
    let fresh = dir.path().join("fresh");
    ok(detect_with(c, &tau3, &fresh), "detect, tau 3");
    assert_same_outputs(&run, &fresh);
    let changed = |f: &str| {
        std::fs::read(run.join(f)).unwrap() != std::fs::read(c.reference.join(f)).unwrap()
    };
    assert!(changed("changes.ply"));
    // Warps of another [register]: compare refuses them.
    let other_reg = dir.path().join("reg.toml");
    std::fs::write(
        &other_reg,
        "[register]\noptimizer = \"fast\"\nlambda_reg = 0.5\n",
    )
    .unwrap();
    let refused = citydiff(&[
        "--config",
        other_reg.to_str().unwrap(),
        "compare",
        "--out",
        run_s,
    ]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("run `citydiff register`"));
    // A stitch under a configuration of another [tiling] reports the store's, which it used.
    let tiling = dir.path().join("tiling.toml");
    std::fs::write(
        &tiling,
        std::fs::read_to_string(&tau3).unwrap()
            + "[tiling]\ntile_size_m = 100.0\nbuffer_m = 20.0\n",
    )
    .unwrap();
    stitch(&tiling, &run, &run.join("store"), "stitch, another tiling");
    assert_same_outputs(&run, &fresh);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let t = &report["parameters"]["tiling"];
    assert_eq!(
        (t["tile_size_m"].as_f64(), t["buffer_m"].as_f64()),
        (Some(150.0), Some(30.0))
    );
}

/// The maps' PNGs in a report page, in order.
fn report_maps(run: &Path) -> Vec<String> {
    let html = std::fs::read_to_string(run.join("report.html")).unwrap();
    html.split("data:image/png;base64,")
        .skip(1)
        .map(|s| s.split('"').next().unwrap().to_string())
        .collect()
}

#[test]
fn the_after_map_is_the_same_with_or_without_the_registered_cloud() {
    // With after_registered.ply written, stitch counts the after map in that pass (the field
    // evaluated once per point); without it, the map counts its own warped points.
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    copy_dir(&c.reference.join("tiles"), &run.join("tiles"));
    let cfg = dir.path().join("no_registered.toml");
    std::fs::write(
        &cfg,
        "[register]\noptimizer = \"fast\"\n[pipeline]\nwrite_registered = false\n",
    )
    .unwrap();
    let store = c.reference.join("store");
    // An earlier stitch's registered cloud (of another configuration) does not stay behind.
    std::fs::copy(
        c.reference.join("after_registered.ply"),
        run.join("after_registered.ply"),
    )
    .unwrap();
    stitch(&cfg, &run, &store, "stitch without after_registered.ply");
    assert!(!run.join("after_registered.ply").exists());
    let (own, shared) = (report_maps(&run), report_maps(&c.reference));
    assert_eq!(own.len(), 4);
    assert!(own == shared, "the maps differ");
    for f in DATA_FILES.iter().filter(|&&f| f != "after_registered.ply") {
        assert!(
            std::fs::read(run.join(f)).unwrap() == std::fs::read(c.reference.join(f)).unwrap(),
            "{f} differs"
        );
    }

    // An after tile that cannot be read: both ways warn that the after map lacks it, in the
    // same place among the warnings; with the file on, after_registered.ply's own warning too.
    let bad_store = dir.path().join("store");
    copy_dir(&store, &bad_store);
    corrupt_middle_tile(&bad_store.join("after"));
    let warnings_of = |config: &Path, name: &str| -> Vec<String> {
        let out = dir.path().join(name);
        copy_dir(&run.join("tiles"), &out.join("tiles"));
        stitch(config, &out, &bad_store, name);
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
        report["summary"]["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .map(|w| w.as_str().unwrap().to_string())
            .collect()
    };
    let with_file = warnings_of(&c.config, "bad_with_file");
    let without = warnings_of(&cfg, "bad_without_file");
    let lacks = |w: &[String], what: &str| w.iter().filter(|w| w.starts_with(what)).count();
    assert_eq!(
        lacks(&with_file, "the after map lacks tile"),
        1,
        "{with_file:?}"
    );
    assert_eq!(
        lacks(&with_file, "after_registered.ply lacks tile"),
        1,
        "{with_file:?}"
    );
    assert_eq!(
        lacks(&without, "after_registered.ply lacks tile"),
        0,
        "{without:?}"
    );
    let others: Vec<String> = with_file
        .into_iter()
        .filter(|w| !w.starts_with("after_registered.ply lacks tile"))
        .collect();
    assert_eq!(others, without);
}

/// `citydiff --config CONFIG stitch --out OUT --store STORE`, which must succeed.
fn stitch(config: &Path, out: &Path, store: &Path, what: &str) {
    ok(
        citydiff(&[
            "--config",
            config.to_str().unwrap(),
            "stitch",
            "--out",
            out.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
        ]),
        what,
    );
}

/// Flips bytes in the middle of the middle tile file of a store's epoch folder (its checksums
/// no longer match); returns its path.
fn corrupt_middle_tile(epoch_dir: &Path) -> PathBuf {
    let mut tiles: Vec<PathBuf> = std::fs::read_dir(epoch_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".cdt"))
        .collect();
    tiles.sort();
    let victim = tiles[tiles.len() / 2].clone();
    let mut bytes = std::fs::read(&victim).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5a;
    }
    std::fs::write(&victim, bytes).unwrap();
    victim
}

/// Copies folder `from` (files and folders) to `to`.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

#[test]
fn a_killed_run_resumes_to_identical_outputs() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("killed");
    let args = detect_args(c, &out, &["--threads", "1"]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .args(&args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it (SIGKILL) once the first tile's registration is on disk.
    let start = Instant::now();
    let reg = out.join("tiles/register");
    let mut killed_mid_run = false;
    while start.elapsed() < Duration::from_secs(120) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if std::fs::read_dir(&reg).is_ok_and(|d| d.count() >= 1) {
            child.kill().unwrap();
            killed_mid_run = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let dead_pid = child.id();
    let _ = child.wait();
    if killed_mid_run {
        assert!(!out.join("changes.ply").exists(), "killed before the end");
    }
    // Temporaries as a killed writer leaves them: one of the killed process (this machine,
    // its process gone) is removed by the resumed run; a fresh one of another machine (a
    // shard that may still be writing on a shared filesystem) is kept.
    let host = citydiff::io::temp::host_tag();
    std::fs::create_dir_all(out.join("tiles/compare")).unwrap();
    std::fs::create_dir_all(out.join("tiles/register")).unwrap();
    let dead = out.join(format!(
        "tiles/register/.tile_0_0.json.tmp.{host}.{dead_pid}.0"
    ));
    let foreign = out.join("tiles/compare/.tile_0_0.ply.tmp.other-node.77.0");
    std::fs::write(&dead, "{").unwrap();
    std::fs::write(&foreign, "ply").unwrap();
    let again = ok(detect(c, &out, &["--threads", "1"]), "resumed detect");
    let _ = again;
    assert_same_outputs(&out, &c.reference);
    if cfg!(target_os = "linux") {
        assert!(!dead.exists(), "the killed writer's temporary is removed");
    }
    assert!(
        foreign.exists(),
        "another machine's fresh temporary is kept"
    );
    std::fs::remove_file(&foreign).unwrap();
    // A third run reuses every tile.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["summary"]["tiles_failed"], 0);
    ok(detect(c, &out, &[]), "third detect");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    for st in report["stages"].as_array().unwrap() {
        assert_eq!(st["computed"], 0, "{st}");
    }
    assert_same_outputs(&out, &c.reference);
    // Another configuration on the same folder is refused, naming what differs, the folder
    // kept.
    let other = dir.path().join("other.toml");
    std::fs::write(&other, "[register]\noptimizer = \"none\"\n").unwrap();
    let refused = detect_with(c, &other, &out);
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("another configuration"), "{err}");
    assert!(
        err.contains("register.optimizer was \"fast\", now \"none\""),
        "{err}"
    );
    assert_same_outputs(&out, &c.reference);
    // A damaged marker is named as one, not as a tile result.
    std::fs::write(out.join("citydiff-run.json"), "{").unwrap();
    let refused = detect(c, &out, &[]);
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("unreadable run marker"), "{err}");
    assert_same_outputs(&out, &c.reference);
}

/// A resumed `detect` never reports another data set's changes as its inputs': a store
/// re-ingested by hand from other inputs is refused, and so are inputs whose files changed
/// since the run read them (same paths, other bytes), each naming what differs.
#[test]
fn a_resume_refuses_inputs_that_changed() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("inputs");
    for e in ["before", "after"] {
        copy_dir(&c.root.join(e), &inputs.join(e));
    }
    let (before, after) = (inputs.join("before"), inputs.join("after"));
    let out = dir.path().join("run");
    let args = |out: &Path| {
        vec![
            "--config".to_string(),
            c.config.to_string_lossy().into_owned(),
            "detect".into(),
            "--before".into(),
            before.to_string_lossy().into_owned(),
            "--after".into(),
            after.to_string_lossy().into_owned(),
            "--out".into(),
            out.to_string_lossy().into_owned(),
        ]
    };
    ok(run_args(&args(&out)), "detect on the copied inputs");
    // The store swapped for one of the city's own inputs (other paths).
    let swapped = dir.path().join("swapped");
    copy_dir(&out, &swapped);
    ok(
        run_args(&city_args(
            c,
            &c.config,
            "ingest",
            "--store",
            &swapped.join("store"),
            &["--force"],
        )),
        "ingest over the copy's store",
    );
    let refused = run_args(&args(&swapped));
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("was ingested from"), "{err}");
    // A new run over a store ingested by hand from other inputs is refused the same way, and
    // leaves no marker that would refuse the corrected command.
    let by_hand = dir.path().join("by-hand");
    ok(ingest(c, &by_hand.join("store")), "ingest by hand");
    let refused = run_args(&args(&by_hand));
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("was ingested from"), "{err}");
    assert!(!by_hand.join("citydiff-run.json").exists());
    // The same bytes with another modification time (a file replaced by a copy of the same
    // size), then the time put back: the run resumes again.
    let before_points = before.join("points3D.bin");
    let file = std::fs::File::options()
        .write(true)
        .open(&before_points)
        .unwrap();
    let modified = file.metadata().unwrap().modified().unwrap();
    file.set_modified(modified + std::time::Duration::from_secs(3600))
        .unwrap();
    let refused = run_args(&args(&out));
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("inputs changed") && err.contains("before/points3D.bin"),
        "{err}"
    );
    file.set_modified(modified).unwrap();
    ok(run_args(&args(&out)), "the resume with the time put back");
    // The same paths with other bytes.
    let points = after.join("points3D.bin");
    let mut bytes = std::fs::read(&points).unwrap();
    bytes.push(0);
    std::fs::write(&points, bytes).unwrap();
    let refused = run_args(&args(&out));
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("inputs changed") && err.contains("points3D.bin"),
        "{err}"
    );
    assert_same_outputs(&out, &c.reference);
}

/// A change layer's points as (epoch, point id, change), and its regions as sets of
/// (epoch, point id).
type LayerSets = (
    std::collections::BTreeSet<(u8, u64, u8)>,
    std::collections::BTreeSet<Vec<(u8, u64)>>,
);

/// Reads changes.ply as (epoch, point id, change) -> region, and the regions as sets.
fn layer(dir: &Path) -> LayerSets {
    let set = citydiff::eval::read_changes_ply(&dir.join("changes.ply")).unwrap();
    let mut points = std::collections::BTreeSet::new();
    let mut regions: std::collections::BTreeMap<i32, Vec<(u8, u64)>> = Default::default();
    for p in &set.points {
        points.insert((p.epoch as u8, p.point_id, p.change.code()));
        regions
            .entry(p.region)
            .or_default()
            .push((p.epoch as u8, p.point_id));
    }
    let regions = regions
        .into_values()
        .map(|mut v| {
            v.sort();
            v
        })
        .collect();
    (points, regions)
}

/// Runs `detect` on the city with 150 m tiles and with one tile holding it, both without
/// registration (the tiles' warps differ from one city-wide warp by design) and with the TOML
/// `compare` for `[compare]` (and `tiled` for the tiled run's `[tiling]`), and checks that the
/// changed points and the regions are the same; returns the tiled run's report.
fn assert_tiled_equals_one_tile(dir: &Path, compare: &str, tiled: &str) -> serde_json::Value {
    let c = city();
    // Both stores on one position grid (2^-12 m, the finest exact in f32 for the big tile):
    // stores with different grids hold positions that differ by rounding.
    let common = format!(
        "[register]\noptimizer = \"none\"\n[compare]\n{compare}[tiling]\nposition_step = 0.000244140625\n"
    );
    let tiled_cfg = dir.join("tiled.toml");
    std::fs::write(&tiled_cfg, format!("{common}{tiled}")).unwrap();
    let one_cfg = dir.join("one.toml");
    std::fs::write(&one_cfg, format!("{common}tile_size_m = 4000.0\n")).unwrap();
    let mut runs = Vec::new();
    for (name, cfg) in [("tiled", &tiled_cfg), ("one", &one_cfg)] {
        let out = dir.join(name);
        ok(detect_with(c, cfg, &out), name);
        runs.push(out);
    }
    let tiles: serde_json::Value =
        serde_json::from_slice(&std::fs::read(runs[1].join("report.json")).unwrap()).unwrap();
    assert_eq!(tiles["summary"]["tiles"], 1, "one tile holds the city");
    let (pa, ra) = layer(&runs[0]);
    let (pb, rb) = layer(&runs[1]);
    assert!(pa.len() > 1000);
    assert!(
        pa == pb,
        "changed points: {} tiled, {} one tile, {} only tiled, {} only one tile",
        pa.len(),
        pb.len(),
        pa.difference(&pb).count(),
        pb.difference(&pa).count()
    );
    assert!(
        ra == rb,
        "regions: {} tiled, {} one tile",
        ra.len(),
        rb.len()
    );
    serde_json::from_slice(&std::fs::read(runs[0].join("report.json")).unwrap()).unwrap()
}

#[test]
fn the_tiled_layer_equals_the_one_tile_layer() {
    let dir = tempfile::tempdir().unwrap();
    let report = assert_tiled_equals_one_tile(dir.path(), "", "");
    // And regions do cross seams.
    let crossing = report["regions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["tiles"].as_array().unwrap().len() > 1)
        .count();
    assert!(crossing > 0, "no region crosses a seam");
}

#[test]
fn the_far_occlusion_test_reads_the_neighbouring_tiles() {
    // Without repopulation a 15 m buffer covers every other radius, so most of the far
    // occlusion test's lines of sight (11 to 40 m before a change) run past the buffer into
    // the neighbouring tiles, whose points `compare` reads for it. Measured when this test
    // was written: with those points left out the tiled run flags 3 points more.
    let dir = tempfile::tempdir().unwrap();
    assert_tiled_equals_one_tile(dir.path(), "repopulate = false\n", "buffer_m = 15.0\n");
}

#[test]
fn a_corrupt_tile_fails_alone_with_exit_1() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    ok(ingest(c, &out.join("store")), "ingest");
    let victim = corrupt_middle_tile(&out.join("store/after"));
    let res = detect(c, &out, &[]);
    assert_eq!(
        res.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let err = String::from_utf8_lossy(&res.stderr);
    let name = victim.file_name().unwrap().to_string_lossy();
    assert!(
        err.contains("failed") && err.contains(name.as_ref()),
        "{err}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let summary = &report["summary"];
    assert!(summary["tiles_failed"].as_u64().unwrap() >= 1);
    assert!(summary["tiles_ok"].as_u64().unwrap() >= 3);
    assert!(out.join("changes.ply").is_file());
    // The victim's registration failed, so its comparison is a failure too (not a tile
    // compared with its neighbours' warps alone), and the counts agree with the list.
    let failures: Vec<&str> = summary["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    let compare_failures = failures.iter().filter(|f| f.contains(" compare: ")).count();
    assert_eq!(
        summary["tiles_failed"].as_u64().unwrap() as usize,
        compare_failures,
        "{failures:?}"
    );
    assert!(
        failures
            .iter()
            .any(|f| f.contains(" compare: its registration failed")),
        "{failures:?}"
    );

    // Repaired as the message says (the store ingested again), the same command resumes:
    // the failed tiles are computed again, not reused, and the outputs are the reference's.
    let force = city_args(
        c,
        &c.config,
        "ingest",
        "--store",
        &out.join("store"),
        &["--force"],
    );
    ok(run_args(&force), "ingest --force");
    ok(detect(c, &out, &[]), "resumed detect");
    assert_same_outputs(&out, &c.reference);

    // A truncated tile file fails the tiles that read it too, not the whole run (exit 1,
    // not 2), and the repair resumes to the same outputs.
    let victim = out.join("store/before").join(victim.file_name().unwrap());
    let len = std::fs::metadata(&victim).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&victim)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    for stage in ["register", "compare"] {
        let tiles = out.join("tiles").join(stage);
        std::fs::remove_dir_all(&tiles).unwrap();
    }
    let res = detect(c, &out, &[]);
    let err = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(1), "{err}");
    assert!(err.contains("truncated"), "{err}");
    ok(run_args(&force), "ingest --force");
    ok(detect(c, &out, &[]), "resumed detect");
    assert_same_outputs(&out, &c.reference);
}

/// Without the far occlusion test a tile reads no neighbour's file, so the neighbours of a
/// tile whose registration failed are compared, with a warning, from the warps there are.
/// Once that tile is registered again (its file repaired), they are compared again rather
/// than reused: the outputs are those of a run that never failed.
#[test]
fn a_tile_registered_again_has_its_neighbours_compared_again() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("no-occlusion.toml");
    std::fs::write(
        &config,
        "[register]\noptimizer = \"fast\"\n[compare]\nfov_occlusion = false\n",
    )
    .unwrap();
    let reference = dir.path().join("reference");
    ok(detect_with(c, &config, &reference), "reference detect");
    let out = dir.path().join("run");
    let ingest = |extra: &[&str]| {
        let args = city_args(c, &config, "ingest", "--store", &out.join("store"), extra);
        ok(run_args(&args), "ingest");
    };
    ingest(&[]);
    corrupt_middle_tile(&out.join("store/after"));
    let res = detect_with(c, &config, &out);
    assert_eq!(
        res.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let warned = std::fs::read_dir(out.join("tiles/compare"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .filter(|p| {
            std::fs::read_to_string(p)
                .unwrap()
                .contains("its warp is missing from the blend")
        })
        .count();
    assert!(
        warned >= 1,
        "a neighbour compared without the failed warp says so"
    );
    ingest(&["--force"]);
    ok(detect_with(c, &config, &out), "resumed detect");
    assert_same_outputs(&out, &reference);
}

/// Inputs without a CRS run in their own coordinates: the GeoJSON says so and the report
/// warns. (A real LiDAR tile against itself: no changes, no failures.)
#[test]
fn inputs_without_a_crs_run_in_their_own_coordinates() {
    let dir = tempfile::tempdir().unwrap();
    let laz = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/montpellier-lidarhd/test_data_77050_627760_LA93_IGN69.laz");
    let ply = dir.path().join("tile.ply");
    ok(
        citydiff(&["convert", laz.to_str().unwrap(), ply.to_str().unwrap()]),
        "convert",
    );
    // Blank the CRS comment (same length, so the binary body stays in place).
    let mut bytes = std::fs::read(&ply).unwrap();
    let at = bytes
        .windows(11)
        .position(|w| w == b"comment crs")
        .expect("a crs comment");
    bytes[at + 8..at + 11].copy_from_slice(b"xyz");
    std::fs::write(&ply, bytes).unwrap();
    let cfg = dir.path().join("none.toml");
    std::fs::write(&cfg, "[register]\noptimizer = \"none\"\n").unwrap();
    let out = dir.path().join("run");
    let p = ply.to_str().unwrap();
    let res = ok(
        citydiff(&[
            "--config",
            cfg.to_str().unwrap(),
            "detect",
            "--before",
            p,
            "--after",
            p,
            "--out",
            out.to_str().unwrap(),
        ]),
        "detect",
    );
    assert!(String::from_utf8_lossy(&res.stderr).contains("no CRS known"));
    let gj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("changes.geojson")).unwrap()).unwrap();
    assert_eq!(gj["coordinate_system"], "input coordinates");
    assert!(
        gj.get("coordinates").is_none(),
        "RFC 7946 7.1: no coordinates member on a FeatureCollection"
    );
    assert!(gj["crs_projected"].is_null());
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(report["crs"].is_null());
    assert_eq!(report["summary"]["tiles_failed"], 0);
    assert!(report["summary"]["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .any(|w| w.as_str().unwrap().contains("no CRS known")));
}

/// `compare --debug-tile` exports one tile stage by stage; its labelled core points are the
/// tile's result.
#[test]
fn the_debug_export_of_a_tile_matches_its_result() {
    let c = city();
    let r = &c.reference;
    // The tile with the most appeared points.
    let mut best: Option<(u64, String, u64)> = None;
    for e in std::fs::read_dir(r.join("tiles/compare")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
            let (app, dis) = (
                v["appeared"].as_u64().unwrap(),
                v["disappeared"].as_u64().unwrap(),
            );
            let name = p
                .file_stem()
                .unwrap()
                .to_string_lossy()
                .replace("tile_", "");
            if best.as_ref().is_none_or(|b| app > b.0) {
                best = Some((app, name, dis));
            }
        }
    }
    let (appeared, tile, disappeared) = best.unwrap();
    assert!(appeared > 0);
    let out = ok(
        citydiff(&[
            "--config",
            c.config.to_str().unwrap(),
            "compare",
            "--out",
            r.to_str().unwrap(),
            "--debug-tile",
            &tile,
        ]),
        "compare --debug-tile",
    );
    let listed = String::from_utf8_lossy(&out.stdout).into_owned();
    for (epoch, want_code, want) in [("before", 1.0, disappeared), ("after", 2.0, appeared)] {
        let path = r.join(format!("debug/tile_{tile}_{epoch}.ply"));
        assert!(listed.contains(&*path.to_string_lossy()), "{listed}");
        let (_, cloud) = citydiff::io::read_all(&path, &Default::default()).unwrap();
        let col = |n: &str| &cloud.extra_field(n).unwrap().values;
        let (core, change, stage) = (col("core"), col("change"), col("stage"));
        let labelled = (0..cloud.len())
            .filter(|&i| core[i] == 1.0 && change[i] == want_code)
            .count() as u64;
        assert_eq!(
            labelled, want,
            "{epoch}: labelled core points of tile {tile}"
        );
        assert!(stage.iter().all(|&s| s <= 5.0));
        assert!((0..cloud.len()).all(|i| core[i] == 1.0 || change[i] == 0.0));
    }
    // A tile that is not in the store is a clear error.
    let bad = citydiff(&[
        "compare",
        "--out",
        r.to_str().unwrap(),
        "--debug-tile",
        "1_1",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not in the store"));
    let bad = citydiff(&[
        "compare",
        "--out",
        r.to_str().unwrap(),
        "--debug-tile",
        "foo",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected IX_IY"));
}

/// `detect` with `config` on the LiDAR-like input in `inputs` (`before.ply`, `after.ply`
/// and, with `trajectories`, their `*_trajectory.csv`, as `synth --lidar-copy` and
/// `--lidar-scan` write them) into `out`, then `eval` against `truth`; its `eval.json` and
/// `report.json`.
fn detect_lidar(
    inputs: &Path,
    config: &Path,
    out: &Path,
    trajectories: bool,
    truth: &Path,
) -> (serde_json::Value, String) {
    let p = |name: &str| inputs.join(name).to_string_lossy().into_owned();
    let (before, after) = (p("before.ply"), p("after.ply"));
    let (tb, ta) = (p("before_trajectory.csv"), p("after_trajectory.csv"));
    let mut args = vec![
        "--config",
        config.to_str().unwrap(),
        "detect",
        "--before",
        &before,
        "--after",
        &after,
        "--out",
        out.to_str().unwrap(),
    ];
    if trajectories {
        args.extend(["--before-trajectory", &tb, "--after-trajectory", &ta]);
    }
    ok(citydiff(&args), "detect");
    eval(truth, out);
    let eval = serde_json::from_slice(&std::fs::read(out.join("eval.json")).unwrap()).unwrap();
    (
        eval,
        std::fs::read_to_string(out.join("report.json")).unwrap(),
    )
}

/// The city's LiDAR-like copy (points without tracks, with GPS times, and the drives'
/// trajectories, from `synth --lidar-copy`): the trajectories' views give the field-of-view
/// check, and their rays to the returns, matched by GPS time, the free-space check
/// (`store::sensors`). Each step lifts the scores, as on the SfM input.
#[test]
fn lidar_gets_the_free_space_check_from_its_trajectory() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let fov_only = dir.path().join("fov_only.toml");
    std::fs::write(
        &fov_only,
        "[register]\noptimizer = \"fast\"\n[compare]\nfree_space_check = false\n",
    )
    .unwrap();
    let run = |tag: &str, config: &Path, trajectories: bool| {
        let out = dir.path().join(tag);
        let (eval, report) =
            detect_lidar(&c.root.join("lidar"), config, &out, trajectories, &c.root);
        let miou = eval["points"]["miou"]
            .as_f64()
            .unwrap_or_else(|| panic!("no mIoU in {}", out.join("eval.json").display()));
        eprintln!("{tag}: mIoU {miou:.3}");
        (miou, report)
    };
    let (none, report) = run("none", &c.config, false);
    assert!(report.contains("the other traversal has no cameras; field-of-view check skipped"));
    let (fov, report) = run("fov_only", &fov_only, true);
    assert!(!report.contains("field-of-view check skipped"), "{report}");
    let (rays, report) = run("rays", &c.config, true);
    assert!(
        !report.contains("free-space check skipped") && !report.contains("facing test"),
        "the free-space check and the facing test ran: {report}"
    );
    assert!(
        fov > none,
        "field-of-view check: {fov:.3} against {none:.3}"
    );
    assert!(
        rays > fov + 0.03,
        "free-space check: {rays:.3} against {fov:.3}"
    );
    let store = std::fs::read_to_string(dir.path().join("rays/store/manifest.json")).unwrap();
    assert_eq!(
        store.matches("\"matched_by\": \"gps_time\"").count(),
        2,
        "{store}"
    );
}

/// The city scanned by a mobile LiDAR profiler (`synth --lidar-scan`, its own truth). Two
/// defects this guards against: the ground refinement took the road under the scanner out of
/// the ground (its neighbourhoods are lines, `compare::normals::LINEAR_RATIO`), and the
/// registration, matching that dense ground's scan lines, moved the after scan farther from
/// the truth than no registration at all (`compare::without_ground`).
#[test]
fn a_lidar_scan_keeps_its_ground_and_is_registered_closer() {
    let c = city();
    let dir = tempfile::tempdir().unwrap();
    let scan = c.root.join("lidar_scan");
    let none = dir.path().join("none.toml");
    std::fs::write(&none, "[register]\noptimizer = \"none\"\n").unwrap();
    let run = |tag: &str, config: &Path| {
        let (eval, report) = detect_lidar(&scan, config, &dir.path().join(tag), true, &scan);
        let report: serde_json::Value = serde_json::from_str(&report).unwrap();
        let reg = &eval["registration"]["registered"];
        assert_eq!(reg["unknown_ids"], 0, "every return has its truth row");
        assert_eq!(reg["missing"], 0);
        let ground: u64 = report["tiles"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|t| t["before_counts"]["ground"].as_u64())
            .sum();
        let rms_m = reg["rms_m"].as_f64().unwrap();
        eprintln!("{tag}: registration RMS {rms_m:.3} m, {ground} before ground points");
        (rms_m, ground)
    };
    let truth_ground = std::fs::read_to_string(scan.join("truth/points_before.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(3) == Some("1"))
        .count() as u64;
    let (drift_m, _) = run("none", &none);
    let (rms_m, ground) = run("fast", &c.config);
    assert!(
        ground as f64 >= 0.95 * truth_ground as f64,
        "{ground} of {truth_ground} ground returns classified ground"
    );
    assert!(
        rms_m < 0.75 * drift_m,
        "registered RMS {rms_m:.3} m against {drift_m:.3} m unregistered"
    );
}
