//! The command line as a user meets it: help, exit codes, dump-config, inspect.

use std::path::Path;
use std::process::{Command, Output};

fn citydiff(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .args(args)
        .output()
        .unwrap()
}

/// `citydiff detect --before BEFORE --after AFTER --out OUT`.
fn detect(before: &str, after: &str, out: &Path) -> Output {
    citydiff(&[
        "detect",
        "--before",
        before,
        "--after",
        after,
        "--out",
        out.to_str().unwrap(),
    ])
}

/// `citydiff detect --before SRC --after SRC --out OUT --threads N`.
fn detect_threads(src: &str, out: &Path, threads: &str) -> Output {
    citydiff(&[
        "detect",
        "--before",
        src,
        "--after",
        src,
        "--out",
        out.to_str().unwrap(),
        "--threads",
        threads,
    ])
}

/// The stdout of a run that must succeed (its stderr in the failure).
fn stdout_of(out: Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A grid of 900 points 2 m apart near (500000, 5000000), metres of UTM zone 31N, as XYZ
/// text: `header` first (may be empty), then `x y z` and `suffix` on each line.
fn write_grid_xyz(path: &Path, header: &str, suffix: &str) {
    let mut text = String::from(header);
    for i in 0..900 {
        let (u, v) = (f64::from(i % 30), f64::from(i / 30));
        let (x, y, z) = (500_000.0 + 2.0 * u, 5_000_000.0 + 2.0 * v, 0.1 * u);
        text.push_str(&format!("{x} {y} {z}{suffix}\n"));
    }
    std::fs::write(path, text).unwrap();
}

/// `citydiff ingest` or `detect` (`verb`, `place` its --store or --out) of `xyz` as both
/// epochs in EPSG:32631, with `extra` arguments; detect with the fast registration (the
/// paper's PointNet takes seconds even here), from a config written beside `xyz`.
fn run_xyz(verb: &str, xyz: &str, place: &str, extra: &[&str]) -> Output {
    let fast = format!("{xyz}.fast.toml");
    std::fs::write(&fast, "[register]\noptimizer = \"fast\"\n").unwrap();
    let flag = if verb == "ingest" { "--store" } else { "--out" };
    let mut args = vec![
        "--config", &fast, verb, "--before", xyz, "--after", xyz, flag, place,
    ];
    args.extend_from_slice(&["--crs", "EPSG:32631"]);
    args.extend_from_slice(extra);
    citydiff(&args)
}

fn fixture(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
        .to_string_lossy()
        .into_owned()
}

#[test]
fn clap_definition_is_consistent() {
    use clap::CommandFactory;
    citydiff::cli::Cli::command().debug_assert();
}

#[test]
fn help_lists_every_subcommand() {
    let out = citydiff(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for sub in [
        "inspect",
        "dump-config",
        "synth",
        "eval",
        "ingest",
        "register",
        "compare",
        "stitch",
        "detect",
        "demo",
    ] {
        assert!(text.contains(sub), "--help lacks {sub}:\n{text}");
    }
}

#[test]
fn pipeline_subcommands_refuse_bad_arguments_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    // Without their required arguments: clap's usage error.
    for sub in ["register", "compare", "stitch", "detect"] {
        let out = citydiff(&[sub]);
        assert_eq!(out.status.code(), Some(2), "{sub}");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--"), "{sub}");
    }
    // A run folder without a store names the missing manifest.
    for sub in ["register", "compare", "stitch"] {
        let out = citydiff(&[sub, "--out", d]);
        assert_eq!(out.status.code(), Some(2), "{sub}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("store") && !err.contains("panicked"),
            "{sub}: {err}"
        );
    }
    // --debug-tile is compare's alone.
    let out = citydiff(&["register", "--out", d, "--debug-tile", "1_1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--debug-tile"));
    let help = String::from_utf8_lossy(&citydiff(&["register", "--help"]).stdout).into_owned();
    assert!(!help.contains("--debug-tile"), "{help}");
    // A bad shard.
    let store = fixture("montpellier-lidarhd");
    // A bad budget: named, whichever stage subcommand takes it.
    for (sub, budget) in [("register", "abc"), ("compare", "0")] {
        let out = citydiff(&[
            sub,
            "--out",
            d,
            "--store",
            &store,
            "--memory-budget",
            budget,
        ]);
        assert_eq!(out.status.code(), Some(2), "{sub} {budget}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("memory") && err.contains("budget"), "{err}");
    }
    for shard in ["3/3", "-1/4"] {
        let out = citydiff(&["register", "--out", d, "--store", &store, "--shard", shard]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        // (A negative index is the shard's message, not clap's "unexpected argument".)
        assert!(err.contains("--shard") && err.contains(shard), "{err}");
    }
    // A missing input, and a foreign output folder that detect must not touch.
    let out = citydiff(&[
        "detect",
        "--before",
        "/nonexistent.ply",
        "--after",
        "/nonexistent.ply",
        "--out",
        d,
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.ply"));
    // Too many threads: refused before anything is written.
    let las = fixture("montpellier-lidarhd/test_data_77050_627760_LA93_IGN69.laz");
    let run = dir.path().join("threads");
    let out = detect_threads(&las, &run, "5000");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("at most 1024"));
    assert!(!run.exists());
    let foreign = dir.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("keep.txt"), "mine").unwrap();
    let out = detect(&las, &las, &foreign);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a citydiff run folder"));
    assert_eq!(
        std::fs::read_to_string(foreign.join("keep.txt")).unwrap(),
        "mine"
    );
    // A run folder of the stage subcommands (stitch's outputs beside tiles/): refused, saying
    // which it is.
    let staged = dir.path().join("staged");
    std::fs::create_dir_all(staged.join("tiles")).unwrap();
    std::fs::write(staged.join("report.json"), "{}").unwrap();
    let out = detect(&las, &las, &staged);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("stage subcommands"), "{err}");
    assert!(staged.join("report.json").is_file());
    assert_eq!(std::fs::read_dir(&foreign).unwrap().count(), 1);
}

#[test]
fn dump_config_is_config_default_toml() {
    let out = citydiff(&["dump-config"]);
    assert!(out.status.success());
    let on_disk =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"))
            .unwrap();
    assert_eq!(String::from_utf8_lossy(&out.stdout), on_disk);
}

#[test]
fn a_config_file_layers_over_the_defaults_and_bad_keys_are_fatal() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.toml");
    std::fs::write(&good, "[compare]\ntau_cd_m = 1.25\n").unwrap();
    let out = citydiff(&["--config", good.to_str().unwrap(), "dump-config"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("tau_cd_m = 1.25"), "{text}");
    assert!(text.contains("tau_ss = 7"), "{text}");

    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[compare]\ntau_cd = 1.25\n").unwrap();
    let out = citydiff(&["--config", bad.to_str().unwrap(), "dump-config"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && err.contains("tau_cd"), "{err}");
}

#[test]
fn new_pipeline_keys_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    for (name, text, field) in [
        (
            "step.toml",
            "[tiling]\nposition_step = 0.3\n",
            "tiling.position_step",
        ),
        (
            "link.toml",
            "[pipeline]\nregion_link_m = -1.0\n",
            "pipeline.region_link_m",
        ),
        (
            "variation.toml",
            "[compare]\nnormal_max_variation = 0.0\n",
            "compare.normal_max_variation",
        ),
        (
            "fallback.toml",
            "[compare]\nnormal_gate_fallback = \"sideways\"\n",
            "normal_gate_fallback",
        ),
        (
            "spacing.toml",
            "[compare]\nisolated_spacing_factor = -1.0\n",
            "compare.isolated_spacing_factor",
        ),
        (
            "margin.toml",
            "[compare]\nnormal_gate_margin_m = -0.5\n",
            "compare.normal_gate_margin_m",
        ),
        (
            "margin_nan.toml",
            "[compare]\nnormal_gate_margin_lidar_m = nan\n",
            "compare.normal_gate_margin_lidar_m",
        ),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        let out = citydiff(&["--config", p.to_str().unwrap(), "dump-config"]);
        assert_eq!(out.status.code(), Some(2), "{name}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(name) && err.contains(field), "{err}");
    }
}

/// `inspect` on a file says what its bounds are measured in: the CRS's units (feet for
/// PDAL's autzen_trim, Oregon's Lambert in international feet), the input's own without one.
#[test]
fn inspect_names_the_units_of_the_bounds() {
    for (file, want) in [
        (
            "las/autzen_trim.laz",
            "units       x, y in feet (0.3048 m); z in feet (0.3048 m)",
        ),
        (
            "montpellier-lidarhd/test_data_77050_627760_LA93_IGN69.laz",
            "units       x, y in metres; z in metres",
        ),
        ("colmap-lund/bin", "units       the input's own (no CRS)"),
    ] {
        let out = citydiff(&["inspect", &fixture(file)]);
        assert!(out.status.success(), "{file}: {out:?}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains(want), "{file}: {text}");
    }
}

#[test]
fn convert_writes_ply_and_las_and_refuses_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    let laz = fixture("montpellier-lidarhd/test_data_77050_627760_LA93_IGN69.laz");
    for out in ["a.ply", "a.las"] {
        let res = citydiff(&["convert", &laz, &d(out)]);
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
        let back = citydiff(&["inspect", &d(out)]);
        let text = String::from_utf8_lossy(&back.stdout);
        assert!(
            text.contains("7005") && text.contains("2154"),
            "{out}: {text}"
        );
    }
    // --crs is for inputs without one: the LAZ's own EPSG:2154 is kept, and the user told.
    let res = citydiff(&["convert", &laz, &d("own.ply"), "--crs", "EPSG:32633"]);
    assert!(res.status.success(), "{res:?}");
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("--crs (input.crs) EPSG:32633") && err.contains("was not used"),
        "{err}"
    );
    let back = citydiff(&["inspect", &d("own.ply")]);
    assert!(String::from_utf8_lossy(&back.stdout).contains("2154"));
    // So does inspect, which reports the CRS the file carries, on stderr and in its JSON.
    let back = citydiff(&["inspect", &d("own.ply"), "--crs", "EPSG:32633"]);
    let err = String::from_utf8_lossy(&back.stderr);
    assert!(
        back.status.success() && err.contains("EPSG:32633") && err.contains("was not used"),
        "{err}"
    );
    assert!(String::from_utf8_lossy(&back.stdout).contains("2154"));
    let back = citydiff(&["inspect", &d("own.ply"), "--crs", "EPSG:32633", "--json"]);
    let json: serde_json::Value = serde_json::from_slice(&back.stdout).unwrap();
    assert!(
        json["warnings"][0].as_str().unwrap().contains("own.ply"),
        "{json}"
    );
    let back = citydiff(&["inspect", &d("own.ply"), "--crs", "EPSG:2154", "--json"]);
    assert!(String::from_utf8_lossy(&back.stderr).is_empty());
    let json: serde_json::Value = serde_json::from_slice(&back.stdout).unwrap();
    assert_eq!(json["warnings"], serde_json::json!([]));
    // A projected cloud tagged as degrees is refused, by its first point, and nothing written.
    std::fs::write(d("proj.xyz"), "x y z\n10.5 45.2 3\n500000 4500000 3\n").unwrap();
    for out in ["deg.las", "deg.ply"] {
        let res = citydiff(&["convert", &d("proj.xyz"), &d(out), "--crs", "EPSG:4326"]);
        assert_eq!(res.status.code(), Some(2), "{res:?}");
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(
            err.contains("point 1 of") && err.contains("not a longitude and latitude"),
            "{err}"
        );
        assert!(!dir.path().join(out).exists());
    }
    let ok = citydiff(&[
        "convert",
        &d("proj.xyz"),
        &d("utm.las"),
        "--crs",
        "EPSG:32633",
    ]);
    assert!(ok.status.success(), "{ok:?}");
    let fail = |args: &[&str], needle: &str| {
        let res = citydiff(args);
        assert_eq!(res.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(err.contains(needle) && !err.contains("panicked"), "{err}");
    };
    // An existing output is kept unless --force; a missing input is named; a bad extension.
    let before = std::fs::read(d("a.ply")).unwrap();
    fail(&["convert", &laz, &d("a.ply")], "--force");
    assert_eq!(std::fs::read(d("a.ply")).unwrap(), before);
    fail(
        &["convert", "/nonexistent/x.ply", &d("b.ply")],
        "/nonexistent/x.ply",
    );
    fail(&["convert", &laz, &d("b.txt")], ".ply, .las or .laz");
    fail(
        &["convert", &d("a.ply"), &d("a.ply"), "--force"],
        "same file",
    );
    // A glob (or folder) that takes in the output is refused, the output kept.
    fail(
        &["convert", &d("*.ply"), &d("a.ply"), "--force"],
        "one of the input's files",
    );
    assert_eq!(std::fs::read(d("a.ply")).unwrap(), before);
    assert!(!dir.path().join("b.ply").exists());
}

/// The issue's check: the binary and text Lund models inspect to the same model.
#[test]
fn inspect_lund_bin_and_txt_agree() {
    let strip = |out: Output| -> Vec<String> {
        stdout_of(out)
            .lines()
            // Paths and the encoding name differ; everything else must not.
            .filter(|l| !l.contains("fixtures/colmap-lund") && !l.starts_with("format"))
            .map(str::to_string)
            .collect()
    };
    let bin = strip(citydiff(&["inspect", &fixture("colmap-lund/bin")]));
    let txt = strip(citydiff(&["inspect", &fixture("colmap-lund/txt")]));
    assert_eq!(bin, txt);
    let text = bin.join("\n");
    assert!(text.contains("points      1655"), "{text}");
    assert!(text.contains("29 images"), "{text}");

    let out = citydiff(&["inspect", "--json", &fixture("colmap-lund/bin")]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["point_count"], 1655);
    assert_eq!(v["model"]["images"], 29);
}

#[test]
fn inspect_names_a_missing_path() {
    let out = citydiff(&["inspect", "/no/such/cloud.ply"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/cloud.ply"));
}

#[test]
fn ingest_and_demo_refuse_bad_arguments_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let lund = fixture("colmap-lund/bin");
    // (A negative size gets the size's refusal, not clap's "unexpected argument".)
    for (flag, value, want) in [
        ("--memory-budget", "lots", "--memory-budget lots"),
        ("--buffer-m", "500", "buffer_m"),
        ("--tile-size-m", "-5", "tiling.tile_size_m = -5"),
    ] {
        let out = citydiff(&[
            "ingest",
            "--before",
            &lund,
            "--after",
            &lund,
            "--store",
            store.to_str().unwrap(),
            flag,
            value,
        ]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{flag} {value}: {err}");
        assert!(!store.exists());
    }

    // A folder the demo did not make is never replaced.
    let foreign = dir.path().join("mine");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("keep.txt"), "user data").unwrap();
    let out = citydiff(&["demo", "--out", foreign.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not made by `citydiff demo`"));
    assert_eq!(
        std::fs::read_to_string(foreign.join("keep.txt")).unwrap(),
        "user data"
    );

    // Nor is an earlier demo's folder that also holds files a user put there: the demo
    // replaces only its own entries, and refuses rather than delete anything else.
    let earlier = dir.path().join("earlier-demo");
    std::fs::create_dir_all(earlier.join("city")).unwrap();
    std::fs::write(earlier.join("city/synth.json"), "{}").unwrap();
    std::fs::write(earlier.join("thesis.tex"), "user data").unwrap();
    let out = citydiff(&["demo", "--out", earlier.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("thesis.tex") && err.contains("did not write"),
        "{err}"
    );
    assert!(earlier.join("city/synth.json").is_file());
    assert_eq!(
        std::fs::read_to_string(earlier.join("thesis.tex")).unwrap(),
        "user data"
    );
}

/// Side outputs never replace what a user gave: a density map over a file that is not an
/// earlier density map (a photo, an input; checked before the store is made), a baseline into a folder that holds no earlier
/// baseline; an earlier density map or baseline is replaced.
#[test]
fn side_outputs_never_replace_user_files() {
    let dir = tempfile::tempdir().unwrap();
    let lund_src = Path::new(&fixture("colmap-lund/bin")).to_path_buf();
    let lund = dir.path().join("lund");
    std::fs::create_dir_all(&lund).unwrap();
    for f in ["cameras.bin", "images.bin", "points3D.bin"] {
        std::fs::copy(lund_src.join(f), lund.join(f)).unwrap();
    }
    let points = lund.join("points3D.bin");
    let original = std::fs::read(&points).unwrap();
    let lund_s = lund.to_str().unwrap();
    let ingest = |store: &Path, png: &Path| {
        citydiff(&[
            "ingest",
            "--before",
            lund_s,
            "--after",
            lund_s,
            "--store",
            store.to_str().unwrap(),
            "--density-png",
            png.to_str().unwrap(),
        ])
    };
    let store = dir.path().join("store");
    let out = ingest(&store, &points);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not a density map"));
    assert_eq!(std::fs::read(&points).unwrap(), original);
    assert!(!store.exists());
    // Nor over a PNG of the user's (a photo), by ingest or by inspect.
    let photo = dir.path().join("photo.png");
    let photo_bytes =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/demo-changes.png")).unwrap();
    std::fs::write(&photo, &photo_bytes).unwrap();
    let out = ingest(&store, &photo);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not a density map"));
    assert!(!store.exists());
    let png = dir.path().join("density.png");
    assert!(ingest(&store, &png).status.success());
    let inspect = citydiff(&[
        "inspect",
        store.to_str().unwrap(),
        "--density-png",
        png.to_str().unwrap(),
    ]);
    assert!(inspect.status.success(), "{inspect:?}");
    let out = citydiff(&[
        "inspect",
        store.to_str().unwrap(),
        "--density-png",
        points.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert_eq!(std::fs::read(&points).unwrap(), original);
    let out = citydiff(&[
        "inspect",
        store.to_str().unwrap(),
        "--density-png",
        photo.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert_eq!(std::fs::read(&photo).unwrap(), photo_bytes);
    // With --json the map named is written too, and the JSON stays alone on stdout; of a
    // file (not a store) the map is refused, not silently skipped.
    let json_png = dir.path().join("json-density.png");
    let out = citydiff(&[
        "inspect",
        store.to_str().unwrap(),
        "--json",
        "--density-png",
        json_png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{out:?}");
    serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap();
    assert!(citydiff::store::is_density_png(&json_png));
    let file_png = dir.path().join("file-density.png");
    let out = citydiff(&[
        "inspect",
        lund_s,
        "--density-png",
        file_png.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is drawn of a store"));
    assert!(!file_png.exists());
    // The store's own density.png, made by inspect with no --density-png, is replaced.
    for _ in 0..2 {
        let out = citydiff(&["inspect", store.to_str().unwrap()]);
        assert!(out.status.success(), "{out:?}");
    }
    assert!(citydiff::store::is_density_png(&store.join("density.png")));

    let city = dir.path().join("city");
    let synth = citydiff(&[
        "synth",
        "--out",
        city.to_str().unwrap(),
        "--area-km2",
        "0.02",
        "--seed",
        "1",
    ]);
    assert!(synth.status.success(), "{synth:?}");
    let mine = dir.path().join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("changes.ply"), "user data").unwrap();
    let baseline = |out: &Path| {
        citydiff(&[
            "eval",
            "--truth",
            city.to_str().unwrap(),
            "--baseline",
            "c2c",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let out = baseline(&mine);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds no earlier baseline"));
    assert_eq!(
        std::fs::read_to_string(mine.join("changes.ply")).unwrap(),
        "user data"
    );
    let out = baseline(&city.join("before"));
    assert_eq!(out.status.code(), Some(2));
    let b = dir.path().join("b");
    assert!(baseline(&b).status.success());
    assert!(
        baseline(&b).status.success(),
        "an earlier baseline is replaced"
    );
    // Scoring a result into --out replaces an earlier evaluation's eval.json only.
    let score = |out: &Path| {
        citydiff(&[
            "eval",
            "--truth",
            city.to_str().unwrap(),
            "--result",
            b.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
    };
    std::fs::write(mine.join("eval.json"), "mine").unwrap();
    let out = score(&mine);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not an earlier evaluation"));
    assert_eq!(
        std::fs::read_to_string(mine.join("eval.json")).unwrap(),
        "mine"
    );
    let scores = dir.path().join("scores");
    std::fs::create_dir_all(&scores).unwrap();
    assert!(score(&scores).status.success());
    assert!(
        score(&scores).status.success(),
        "an earlier evaluation is replaced"
    );
    // A new folder, however deep, is made.
    let deep = dir.path().join("new/deep/scores");
    assert!(score(&deep).status.success());
    assert!(deep.join("eval.json").is_file());
}

/// `--config` before and after the subcommand is refused (clap kept the last one silently).
#[test]
fn two_configuration_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.toml");
    let b = dir.path().join("b.toml");
    std::fs::write(&a, "[compare]\ntau_cd_m = 3.0\n").unwrap();
    std::fs::write(&b, "[compare]\ntau_cd_m = 4.0\n").unwrap();
    let (a, b) = (a.to_str().unwrap(), b.to_str().unwrap());
    let b_eq = format!("--config={b}");
    for args in [
        vec!["--config", a, "dump-config", "--config", b],
        vec!["--config", a, "dump-config", &b_eq],
    ] {
        let out = citydiff(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("--config is given 2 times") && err.contains(a) && err.contains(b),
            "{err}"
        );
        assert!(out.stdout.is_empty());
    }
    // One, on either side of the subcommand, is fine.
    for args in [
        vec!["--config", b, "dump-config"],
        vec!["dump-config", "--config", b],
    ] {
        let out = citydiff(&args);
        assert!(out.status.success(), "{args:?}");
        assert!(String::from_utf8_lossy(&out.stdout).contains("tau_cd_m = 4.0"));
    }
}

/// A stdout that cannot be written is an error with exit 2 (a full disk), not an internal
/// error; a closed pipe ends the command quietly.
#[test]
#[cfg(target_os = "linux")]
fn an_unwritable_stdout_is_a_clear_error() {
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .arg("dump-config")
        .stdout(full)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("cannot write to stdout"), "{err}");
    assert!(!err.contains("internal error"), "{err}");
    let mut child = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .arg("dump-config")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    assert!(out.stderr.is_empty(), "{out:?}");
}

/// With stderr closed (its reader gone: `2>&1 | head -1`, say), the messages and logs are
/// lost but the run is not: it finishes, writes its outputs and exits with its own code,
/// rather than panicking at the first warning.
#[test]
fn a_closed_stderr_does_not_stop_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("fast.toml");
    std::fs::write(&config, "[register]\noptimizer = \"fast\"\n").unwrap();
    let laz = fixture("montpellier-lidarhd/test_data_77050_627760_LA93_IGN69.laz");
    let out = dir.path().join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .args(["-v", "--config", config.to_str().unwrap(), "detect"])
        .args([
            "--before",
            &laz,
            "--after",
            &laz,
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stderr.take());
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "{status:?}");
    assert!(out.join("changes.ply").is_file() && out.join("report.json").is_file());
}

#[test]
fn reconstruct_refuses_bad_mapping_options_before_colmap_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let images = fixture("lund-images");
    for (flag, value, key) in [
        ("--mapping-attempts", "0", "mapping_attempts"),
        ("--min-inlier-fraction", "2", "min_inlier_fraction"),
    ] {
        let o = citydiff(&[
            "reconstruct",
            "--images",
            &images,
            "--out",
            out.to_str().unwrap(),
            flag,
            value,
        ]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(key), "{err}");
        assert!(!out.exists(), "nothing written for a refused option");
    }
}

#[test]
fn detect_refuses_epochs_that_share_no_tile() {
    // Two small clouds 100 km apart in the same CRS (a CRS mix-up, say): comparing them would
    // call every point a change, so the pipeline refuses, naming both inputs and their spans.
    let dir = tempfile::tempdir().unwrap();
    let ply = |name: &str, x0: f64| {
        let mut text = String::from(
            "ply\nformat ascii 1.0\ncomment crs EPSG:32631\nelement vertex 400\nproperty double x\nproperty double y\nproperty double z\nend_header\n",
        );
        for i in 0..400 {
            let (u, v) = (f64::from(i % 20), f64::from(i / 20));
            text.push_str(&format!(
                "{} {} {}\n",
                x0 + 2.0 * u,
                5_000_000.0 + 2.0 * v,
                u * 0.1
            ));
        }
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path.to_string_lossy().into_owned()
    };
    let (b, a) = (ply("b.ply", 500_000.0), ply("a.ply", 600_000.0));
    let out_dir = dir.path().join("run");
    let out = detect(&b, &a, &out_dir);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("share no tile") && err.contains("b.ply") && err.contains("a.ply"),
        "{err}"
    );
    assert!(err.contains("x 500000.0..500038.0"), "{err}");
    // The refused run leaves nothing behind (its store, marker and folder are removed), so
    // the corrected command may take the same --out.
    assert!(!out_dir.exists(), "the refused run's folder is removed");
    // An empty epoch likewise: refused, naming the epoch and its file.
    let empty = dir.path().join("empty.ply");
    std::fs::write(
        &empty,
        "ply\nformat ascii 1.0\ncomment crs EPSG:32631\nelement vertex 0\nproperty double x\nproperty double y\nproperty double z\nend_header\n",
    )
    .unwrap();
    let out_dir = dir.path().join("run-empty");
    let out = detect(&b, empty.to_str().unwrap(), &out_dir);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("after epoch") && err.contains("empty.ply") && err.contains("no points"),
        "{err}"
    );
    assert!(!out_dir.exists(), "the refused run's folder is removed");
    // A folder the user made stays (empty, as it was), and the same command may run again in it.
    std::fs::create_dir(&out_dir).unwrap();
    let again = detect(&b, empty.to_str().unwrap(), &out_dir);
    assert_eq!(again.status.code(), Some(2));
    assert!(out_dir.is_dir(), "the user's folder stays");
    assert_eq!(
        std::fs::read_dir(&out_dir).unwrap().count(),
        0,
        "and holds nothing of the run"
    );
}

#[test]
fn an_error_names_its_cause_once() {
    // The library's messages name their source themselves; the chain adds it only where not.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nan.ply");
    std::fs::write(
        &path,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nend_header\n1 2 3\nnan 2 3\n",
    )
    .unwrap();
    let p = path.to_str().unwrap();
    let out_dir = dir.path().join("run");
    let out = detect(p, p, &out_dir);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("non-finite coordinate").count(), 1, "{err}");
    assert!(err.contains("nan.ply") && err.contains("point 1"), "{err}");
}

/// The Slurm script of docs/cluster.md, run with stand-ins for `srun` and `sbatch` that log
/// their arguments: the driver ingests and submits register, compare and stitch from the
/// original script; each step runs its command; the driver without BEFORE stops with a
/// message. (Its stitch job, having no array id, used to take the driver's branch again.)
#[test]
#[cfg(unix)]
fn the_slurm_script_of_the_cluster_docs_runs_every_step() {
    use std::os::unix::fs::PermissionsExt;
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/cluster.md"))
            .unwrap();
    let start = doc.find("```sh\n#!/bin/bash\n# citydiff.sbatch").unwrap() + "```sh\n".len();
    let script = &doc[start..start + doc[start..].find("```").unwrap()];
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("citydiff.sbatch"), script).unwrap();
    let bin = d.join("bin");
    std::fs::create_dir(&bin).unwrap();
    let log = d.join("log");
    for (name, reply) in [("srun", ""), ("sbatch", "echo 7")] {
        let p = bin.join(name);
        std::fs::write(
            &p,
            format!(
                "#!/bin/bash\necho \"{name} $*\" >> {}\n{reply}\n",
                log.display()
            ),
        )
        .unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let run = d.join("run");
    std::fs::create_dir(&run).unwrap();
    std::fs::write(run.join("citydiff.toml"), "").unwrap();
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let sbatch = |env: &[(&str, &str)]| {
        let mut c = Command::new("bash");
        c.arg(d.join("citydiff.sbatch"))
            .env("PATH", &path)
            .env("SLURM_SUBMIT_DIR", d)
            .env("RUN", &run)
            .env_remove("STEP")
            .env_remove("BEFORE")
            .env_remove("AFTER");
        for (k, v) in env {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    assert!(sbatch(&[("BEFORE", "b"), ("AFTER", "a")]).status.success());
    let out = sbatch(&[
        ("STEP", "compare"),
        ("SLURM_ARRAY_TASK_ID", "3"),
        ("SLURM_CPUS_PER_TASK", "8"),
    ]);
    assert!(out.status.success());
    assert!(sbatch(&[("STEP", "stitch")]).status.success());
    let logged = std::fs::read_to_string(&log).unwrap();
    let run_s = run.display().to_string();
    let script_s = d.join("citydiff.sbatch").display().to_string();
    for want in [
        format!("srun citydiff --config {run_s}/citydiff.toml ingest --before b --after a --store {run_s}/store"),
        format!("--export=ALL,STEP=register {script_s}"),
        format!("--dependency=afterok:7 --export=ALL,STEP=compare {script_s}"),
        format!("--dependency=afterok:7 --export=ALL,STEP=stitch {script_s}"),
        format!("compare --out {run_s} --shard 3/32 --threads 8"),
        format!("srun citydiff --config {run_s}/citydiff.toml stitch --out {run_s}"),
    ] {
        assert!(logged.contains(&want), "{want:?} not in\n{logged}");
    }
    let out = sbatch(&[]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("set BEFORE"));
}

/// The stage subcommands write `tiles/` and the outputs into `--out`: a folder that exists
/// and is not a run folder (a user's, an input's) is refused before anything is written.
#[test]
fn stage_subcommands_refuse_a_folder_that_is_not_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let user = dir.path().join("userdir");
    std::fs::create_dir_all(&user).unwrap();
    std::fs::write(user.join("report.html"), "my precious report").unwrap();
    let store = dir.path().join("elsewhere/store");
    for stage in ["register", "compare", "stitch"] {
        let out = citydiff(&[
            stage,
            "--out",
            user.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(2), "{stage}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("userdir") && err.contains("not a citydiff run folder"),
            "{stage}: {err}"
        );
    }
    let entries: Vec<_> = std::fs::read_dir(&user).unwrap().flatten().collect();
    assert_eq!(entries.len(), 1);
    assert_eq!(
        std::fs::read_to_string(user.join("report.html")).unwrap(),
        "my precious report"
    );
    // A folder that holds the store the command is given, right inside it, is a run folder.
    let run = dir.path().join("run");
    let store2 = run.join("store2");
    let lund = fixture("colmap-lund/bin");
    let ingest = citydiff(&[
        "ingest",
        "--before",
        &lund,
        "--after",
        &lund,
        "--store",
        store2.to_str().unwrap(),
    ]);
    assert!(ingest.status.success(), "{ingest:?}");
    let fast = dir.path().join("fast.toml");
    std::fs::write(&fast, "[register]\noptimizer = \"none\"\n").unwrap();
    // Not a folder that holds it deeper down (a home folder), nor the store folder itself.
    std::fs::write(dir.path().join("notes.txt"), "mine").unwrap();
    for out in [dir.path(), store2.as_path()] {
        let refused = citydiff(&[
            "--config",
            fast.to_str().unwrap(),
            "register",
            "--out",
            out.to_str().unwrap(),
            "--store",
            store2.to_str().unwrap(),
        ]);
        assert_eq!(refused.status.code(), Some(2), "{}", out.display());
        let err = String::from_utf8_lossy(&refused.stderr);
        assert!(err.contains("not a citydiff run folder"), "{err}");
    }
    let out = citydiff(&[
        "--config",
        fast.to_str().unwrap(),
        "register",
        "--out",
        run.to_str().unwrap(),
        "--store",
        store2.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    assert!(run.join("tiles").is_dir());
}

/// A new run whose inputs cannot be read leaves no run folder behind, so the corrected
/// command is not refused as "a run of other inputs".
#[test]
fn a_failed_first_detect_leaves_no_run_marker() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let lund = fixture("colmap-lund/bin");
    let missing = dir.path().join("nomatch/*.ply");
    let out_s = out.to_str().unwrap();
    let first = citydiff(&[
        "detect",
        "--before",
        missing.to_str().unwrap(),
        "--after",
        &lund,
        "--out",
        out_s,
    ]);
    assert_eq!(first.status.code(), Some(2));
    assert!(!out.exists(), "the failed run left {}", out.display());
    // The corrected inputs (here: another missing one) are judged on their own.
    let other = dir.path().join("other.ply");
    let second = citydiff(&[
        "detect",
        "--before",
        other.to_str().unwrap(),
        "--after",
        &lund,
        "--out",
        out_s,
    ]);
    assert_eq!(second.status.code(), Some(2));
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("other.ply") && !err.contains("other inputs"),
        "{err}"
    );
}

/// A path that is not UTF-8 is refused before any work by the commands that record their
/// paths as text (it failed when report.json was written, after the whole run).
#[cfg(unix)]
#[test]
fn paths_that_are_not_utf8_are_refused_up_front() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join(std::ffi::OsStr::from_bytes(b"run\xff"));
    let lund = fixture("colmap-lund/bin");
    for args in [
        vec!["detect", "--before", &lund, "--after", &lund, "--out"],
        vec!["ingest", "--before", &lund, "--after", &lund, "--store"],
        vec!["stitch", "--out"],
        vec!["demo", "--out"],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_citydiff"))
            .args(&args)
            .arg(&bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("not valid UTF-8"), "{args:?}: {err}");
        assert!(!bad.exists(), "{args:?} made the folder");
    }
}

/// `synth --out` must name a new or empty folder; a file, a dangling link and a folder with
/// files are refused before anything is generated, each with its own reason.
#[test]
fn synth_refuses_an_out_that_is_not_a_new_folder() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("notes.txt");
    std::fs::write(&file, "mine").unwrap();
    let full = dir.path().join("full");
    std::fs::create_dir_all(&full).unwrap();
    std::fs::write(full.join("a.txt"), "mine").unwrap();
    let mut cases = vec![(file.clone(), "is a file"), (full.clone(), "is not empty")];
    #[cfg(unix)]
    {
        let link = dir.path().join("dangling");
        std::os::unix::fs::symlink(dir.path().join("nowhere"), &link).unwrap();
        cases.push((link, "dangling"));
    }
    for (out, why) in cases {
        let res = citydiff(&["synth", "--out", out.to_str().unwrap()]);
        assert_eq!(res.status.code(), Some(2), "{}", out.display());
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(err.contains(why), "{}: {err}", out.display());
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "mine");
    assert_eq!(std::fs::read_dir(&full).unwrap().count(), 1);
    // An area below one block, and a density that leaves (almost) no points, are told.
    let tiny = dir.path().join("tiny");
    let res = citydiff(&[
        "synth",
        "--out",
        tiny.to_str().unwrap(),
        "--area-km2",
        "0.0001",
        "--density",
        "0.0001",
    ]);
    assert!(res.status.success(), "{res:?}");
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("--area-km2 0.0001 is less than the smallest city")
            && err.contains("the after epoch has only"),
        "{err}"
    );
}

/// The fix of a damaged store names the inputs as ingest was given them; relative ones that do
/// not resolve from the folder the message is read in are said to be relative to ingest's.
#[test]
fn the_fix_of_a_damaged_store_says_where_relative_inputs_are() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    std::fs::create_dir(&inputs).unwrap();
    for (name, file) in [
        ("b.laz", "test_data_77050_627760_LA93_IGN69.laz"),
        ("a.laz", "test_data_77055_627760_LA93_IGN69.laz"),
    ] {
        std::fs::copy(
            fixture(&format!("montpellier-lidarhd/{file}")),
            inputs.join(name),
        )
        .unwrap();
    }
    let run_in = |cwd: &Path, args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_citydiff"))
            .args(args)
            .current_dir(cwd)
            .output()
            .unwrap()
    };
    let out = run_in(
        &inputs,
        &[
            "ingest", "--before", "b.laz", "--after", "a.laz", "--store", "s",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A manifest damaged in a value that only its reading checks.
    let manifest = inputs.join("s/manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["metres_per_unit"] = serde_json::json!([-1.0, 1.0]);
    std::fs::write(&manifest, serde_json::to_vec_pretty(&json).unwrap()).unwrap();
    let note = "relative to the folder it ran in";
    for (cwd, store, noted) in [(dir.path(), "in/s", true), (inputs.as_path(), "s", false)] {
        let out = run_in(cwd, &["inspect", store]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("--before b.laz --after a.laz") && err.contains("metres_per_unit"),
            "{err}"
        );
        assert_eq!(err.contains(note), noted, "from {}: {err}", cwd.display());
    }
}

/// More threads than twice the cores are warned about (they only cost their start-up); the
/// run goes on (here to its refusal of inputs that do not exist).
#[test]
fn threads_far_beyond_the_cores_are_warned_about() {
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    for (threads, warned) in [(2 * cores + 1, true), (1, false)] {
        let res = citydiff(&[
            "detect",
            "--before",
            "/nonexistent/b.ply",
            "--after",
            "/nonexistent/a.ply",
            "--out",
            out.to_str().unwrap(),
            "--threads",
            &threads.to_string(),
        ]);
        assert_eq!(res.status.code(), Some(2));
        let err = String::from_utf8_lossy(&res.stderr);
        assert_eq!(
            err.contains("threads beyond the cores"),
            warned,
            "{threads}: {err}"
        );
        assert!(err.contains("/nonexistent/b.ply"), "{err}");
    }
}

/// A CRS that LAS cannot hold (a PROJ string whose WKT1 form would read back as another CRS)
/// is said to be left out of the LAS file, not written as another CRS or dropped silently.
#[test]
fn a_crs_las_cannot_hold_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let xyz = dir.path().join("a.xyz");
    std::fs::write(&xyz, "x y z\n700000 6600000 10\n700010 6600010 11\n").unwrap();
    let las = dir.path().join("a.las");
    let def = "+proj=lcc +lat_1=44 +lat_2=46 +lat_0=45 +lon_0=3 +k_0=0.99 +x_0=700000 \
               +y_0=6600000 +ellps=GRS80 +units=m";
    let out = citydiff(&[
        "convert",
        xyz.to_str().unwrap(),
        las.to_str().unwrap(),
        "--crs",
        def,
    ]);
    assert!(out.status.success(), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("written without a CRS") && err.contains("a.las"),
        "{err}"
    );
    let back = citydiff(&["inspect", las.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&back.stdout).contains("crs         none"));
}

#[test]
fn ingest_and_detect_take_the_columns_of_headerless_text_and_the_tiling() {
    // A header-less x y z nx ny nz file (Open3D's layout): six columns, which without
    // --columns read as x y z r g b, its normals taken for a colour.
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    let xyz = d("a.xyz");
    write_grid_xyz(Path::new(&xyz), "", " 0.0 0.0 1.0");
    let store_line = |store: &str, what: &str| {
        stdout_of(citydiff(&["inspect", store]))
            .lines()
            .find(|l| l.starts_with(what))
            .unwrap_or_default()
            .to_string()
    };
    stdout_of(run_xyz("ingest", &xyz, &d("guessed"), &[]));
    assert!(store_line(&d("guessed"), "before").contains("color"));
    stdout_of(run_xyz(
        "ingest",
        &xyz,
        &d("named"),
        &["--columns", "x,y,z,nx,ny,nz"],
    ));
    let named = store_line(&d("named"), "before");
    assert!(
        !named.contains("color") && named.contains("not stored: normal"),
        "{named}"
    );

    // detect takes the columns and the tiling too, and a resume with other ones is refused.
    let run = d("run");
    let detect_with = |columns: &str, tile_m: &str| {
        run_xyz(
            "detect",
            &xyz,
            &run,
            &[
                "--columns",
                columns,
                "--tile-size-m",
                tile_m,
                "--buffer-m",
                "35",
            ],
        )
    };
    let first = detect_with("x,y,z,nx,ny,nz", "200");
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let store = format!("{run}/store");
    assert!(
        store_line(&store, "grid").starts_with("grid       200 m tiles, 35 m buffer"),
        "{}",
        store_line(&store, "grid")
    );
    assert!(store_line(&store, "before").contains("not stored: normal"));
    let again = detect_with("x,y,z,nx,ny,nz", "200");
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let other = detect_with("x,y,z,_,_,_", "200");
    assert_eq!(other.status.code(), Some(2));
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(
        err.contains("--columns was x,y,z,nx,ny,nz, now x,y,z,_,_,_"),
        "{err}"
    );
    let retiled = detect_with("x,y,z,nx,ny,nz", "250");
    assert_eq!(retiled.status.code(), Some(2));
    let err = String::from_utf8_lossy(&retiled.stderr);
    assert!(
        err.contains("tiling.tile_size_m was 200.0, now 250.0"),
        "{err}"
    );
}

/// A trajectory gives each return its sensor (`store::sensors`): by GPS time where both have
/// times, else the nearest position; ingest says which and how many, refuses times in
/// another base, and warns about returns outside the trajectory's times or without one.
#[test]
fn a_trajectory_gives_each_return_its_sensor() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    // 900 points, GPS times 100 to 108.99 s.
    let mut text = String::from("x y z gps_time\n");
    for i in 0..900 {
        let (u, v) = (f64::from(i % 30), f64::from(i / 30));
        let t = 100.0 + 0.01 * f64::from(i);
        text.push_str(&format!(
            "{} {} 0 {t}\n",
            500_000.0 + 2.0 * u,
            5_000_000.0 + 2.0 * v
        ));
    }
    std::fs::write(d("timed.xyz"), text).unwrap();
    write_grid_xyz(&dir.path().join("plain.xyz"), "x y z\n", "");
    let trajectory = |name: &str, times: [f64; 2]| {
        let mut t = String::from("time,x,y,z\n");
        for k in 0..=10 {
            let time = times[0] + (times[1] - times[0]) * f64::from(k) / 10.0;
            t.push_str(&format!(
                "{time},{},5000030,2\n",
                500_000.0 + 6.0 * f64::from(k)
            ));
        }
        std::fs::write(d(name), t).unwrap();
        d(name)
    };
    let whole = trajectory("whole.csv", [99.0, 110.0]);
    let half = trajectory("half.csv", [100.0, 103.955]);
    let elsewhen = trajectory("elsewhen.csv", [1.0e9, 1.0e9 + 10.0]);
    std::fs::write(
        d("untimed.csv"),
        "x,y,z\n500000,5000030,2\n500030,5000030,2\n",
    )
    .unwrap();
    let ingest = |xyz: &str, store: &str, t: &str| {
        run_xyz("ingest", &d(xyz), &d(store), &["--before-trajectory", t])
    };
    let out = stdout_of(ingest("timed.xyz", "s1", &whole));
    assert!(
        out.contains("rays to 900 returns matched by GPS time"),
        "{out}"
    );
    let out = stdout_of(ingest("timed.xyz", "s2", &d("untimed.csv")));
    assert!(
        out.contains("rays to 900 returns matched to the nearest position"),
        "{out}"
    );
    let out = stdout_of(ingest("plain.xyz", "s3", &whole));
    assert!(
        out.contains("rays to 900 returns matched to the nearest position")
            && out.contains("has times, but the before epoch")
            && out.contains("has no GPS time"),
        "{out}"
    );
    // Times 100 to 103.955 s: the 494 returns after 104.055 s (the slack) have no sensor.
    let out = stdout_of(ingest("timed.xyz", "s4", &half));
    assert!(
        out.contains("rays to 406 returns matched by GPS time (494 without a sensor)")
            && out.contains("494 of the 900 returns of the before epoch"),
        "{out}"
    );
    // Returns without a finite GPS time (a PLY, LAS or PCD file carries them as they are)
    // have no sensor either, and are counted apart: every 100th here.
    let mut ply = String::from(
        "ply\nformat ascii 1.0\nelement vertex 900\nproperty double x\nproperty double y\n\
         property double z\nproperty double gps_time\nend_header\n",
    );
    let timed = std::fs::read_to_string(d("timed.xyz")).unwrap();
    for (i, line) in timed.lines().skip(1).enumerate() {
        let f: Vec<&str> = line.split(' ').collect();
        let t = if i % 100 == 0 { "nan" } else { f[3] };
        ply.push_str(&format!("{} {} {} {t}\n", f[0], f[1], f[2]));
    }
    std::fs::write(d("some_nan.ply"), ply).unwrap();
    let out = stdout_of(ingest("some_nan.ply", "s6", &half));
    assert!(
        out.contains("rays to 401 returns matched by GPS time (499 without a sensor)")
            && out.contains("499 of the 900 returns of the before epoch")
            && out.contains("490 have GPS times outside the trajectory")
            && out.contains("9 have no finite GPS time"),
        "{out}"
    );
    // None with a finite time: refused, saying so rather than asking about the time base.
    let all_nan: String = std::fs::read_to_string(d("some_nan.ply"))
        .unwrap()
        .lines()
        .map(|l| match l.rsplit_once(' ') {
            Some((head, _)) if !l.contains("property") && l.starts_with('5') => {
                format!("{head} nan\n")
            }
            _ => format!("{l}\n"),
        })
        .collect();
    std::fs::write(d("all_nan.ply"), all_nan).unwrap();
    let out = ingest("all_nan.ply", "s7", &whole);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("has a finite GPS time (all 900 are NaN or infinite)"),
        "{err}"
    );
    let manifest = std::fs::read_to_string(dir.path().join("s4/manifest.json")).unwrap();
    assert!(
        manifest.contains("\"matched_by\": \"gps_time\""),
        "{manifest}"
    );
    // Times in another base: refused, the trajectory named.
    let out = ingest("timed.xyz", "s5", &elsewhen);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("elsewhen.csv") && err.contains("no return of") && err.contains("time base"),
        "{err}"
    );
    assert!(!dir.path().join("s5").exists(), "no store is left");
}

#[test]
fn a_trajectory_is_checked_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    write_grid_xyz(&dir.path().join("a.xyz"), "x y z\n", "");
    std::fs::write(
        d("bad.csv"),
        "x,y,z,heading_deg\n500000,5000000,2,0\n500010,five,2,0\n",
    )
    .unwrap();
    std::fs::write(
        d("t.csv"),
        "x,y,z,heading_deg\n500020,5000020,2,0\n500030,5000020,2,0\n",
    )
    .unwrap();
    std::fs::write(d("t2.csv"), "x,y,z\n500020,5000030,2\n").unwrap();
    let (xyz, store) = (d("a.xyz"), d("store"));
    let ingest = |extra: &[&str]| run_xyz("ingest", &xyz, &store, extra);
    let out = ingest(&["--before-trajectory", &d("bad.csv")]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("before epoch") && err.contains("bad.csv") && err.contains("line 3"),
        "{err}"
    );
    assert!(!Path::new(&store).exists(), "no store is left");
    // A COLMAP model's images are its cameras.
    let lund = fixture("colmap-lund/txt");
    let out = citydiff(&[
        "ingest",
        "--before",
        &lund,
        "--after",
        &lund,
        "--store",
        &store,
        "--after-trajectory",
        &d("t.csv"),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("whose images are its cameras"), "{err}");
    // A store with views from the trajectory (four a kept position).
    let out = stdout_of(ingest(&["--after-trajectory", &d("t.csv")]));
    assert!(
        out.contains(&format!("12 views from the trajectory {}", d("t.csv"))),
        "{out}"
    );

    // A store ingested by hand without the trajectory detect is given is refused.
    let hand = d("hand");
    stdout_of(run_xyz("ingest", &xyz, &format!("{hand}/store"), &[]));
    let out = run_xyz("detect", &xyz, &hand, &["--before-trajectory", &d("t.csv")]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("ingested without a trajectory, not with the trajectory"),
        "{err}"
    );
    // ingest --force refuses to replace a store that holds the trajectory.
    std::fs::copy(d("t.csv"), format!("{store}/t.csv")).unwrap();
    let inside = format!("{store}/t.csv");
    let out = ingest(&["--force", "--before-trajectory", &inside]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        Path::new(&inside).is_file(),
        "the trajectory is still there"
    );

    // detect records the trajectories: another one, or the same file changed, is refused.
    let run = d("run");
    let detect_with =
        |trajectory: &str| run_xyz("detect", &xyz, &run, &["--before-trajectory", trajectory]);
    stdout_of(detect_with(&d("t.csv")));
    stdout_of(detect_with(&d("t.csv")));
    let other = detect_with(&d("t2.csv"));
    assert_eq!(other.status.code(), Some(2));
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(
        err.contains("--before-trajectory was") && err.contains("t2.csv"),
        "{err}"
    );
    std::fs::write(d("t.csv"), "x,y,z\n500020,5000020,2\n").unwrap();
    let changed = detect_with(&d("t.csv"));
    assert_eq!(changed.status.code(), Some(2));
    let err = String::from_utf8_lossy(&changed.stderr);
    assert!(
        err.contains("the inputs changed") && err.contains("t.csv"),
        "{err}"
    );
}

/// A store whose trajectories were not matched to the returns (ingested with a configuration
/// that reads no tracks, or by an earlier version) warns in every compared tile's record when
/// a comparison that reads tracks runs over it, both ways: no rays of the other epoch for the
/// free-space check, no tracks of the changes' own for the facing test. A store with the rays
/// does not.
#[test]
fn a_store_without_sensor_rays_warns_the_comparison() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    write_grid_xyz(&dir.path().join("a.xyz"), "x y z\n", "");
    std::fs::write(d("t.csv"), "x,y,z\n500020,5000030,2\n500040,5000030,2\n").unwrap();
    let plain = d("plain.toml");
    std::fs::write(&plain, "[register]\noptimizer = \"none\"\n").unwrap();
    let no_tracks = d("no_tracks.toml");
    std::fs::write(
        &no_tracks,
        "[register]\noptimizer = \"none\"\n[compare]\nfree_space_check = false\nfov_max_facing_deg = 180.0\n",
    )
    .unwrap();
    let warned = |ingest_cfg: &str, run: &str| -> Vec<String> {
        let (xyz, t, store) = (d("a.xyz"), d("t.csv"), format!("{}/store", d(run)));
        stdout_of(citydiff(&[
            "--config",
            ingest_cfg,
            "ingest",
            "--before",
            &xyz,
            "--after",
            &xyz,
            "--store",
            &store,
            "--crs",
            "EPSG:32631",
            "--before-trajectory",
            &t,
            "--after-trajectory",
            &t,
        ]));
        for stage in ["register", "compare"] {
            stdout_of(citydiff(&["--config", &plain, stage, "--out", &d(run)]));
        }
        let mut found = Vec::new();
        for e in std::fs::read_dir(dir.path().join(run).join("tiles/compare")).unwrap() {
            let path = e.unwrap().path();
            if path.extension().is_some_and(|x| x == "json") {
                let text = std::fs::read_to_string(&path).unwrap();
                found.extend(
                    text.split('"')
                        .filter(|s| s.contains("check skipped"))
                        .map(String::from),
                );
            }
        }
        found
    };
    let without = warned(&no_tracks, "run_without");
    for (kind, check) in [
        ("disappeared", "free-space check skipped"),
        ("appeared", "free-space check skipped"),
        (
            "disappeared",
            "facing test of the field-of-view check skipped",
        ),
        ("appeared", "facing test of the field-of-view check skipped"),
    ] {
        assert!(
            without.iter().any(|w| w.starts_with(kind)
                && w.ends_with(check)
                && w.contains("before it matched")),
            "{kind}, {check}: {without:?}"
        );
    }
    assert!(warned(&plain, "run_with").is_empty());
}
