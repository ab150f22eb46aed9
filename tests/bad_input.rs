//! Table-driven bad-input test: every corrupt input given to `citydiff inspect` must give a
//! clear message naming the file, a non-zero exit, and never a panic.

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// `citydiff ingest --before BEFORE --after AFTER --store STORE EXTRA..`.
fn ingest_cmd(before: &Path, after: &Path, store: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .arg("ingest")
        .arg("--before")
        .arg(before)
        .arg("--after")
        .arg(after)
        .arg("--store")
        .arg(store)
        .args(extra)
        .output()
        .unwrap()
}

/// Copies a COLMAP text model into `dir` and applies `edit` to one of its files.
fn colmap_txt_with(dir: &Path, file: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let src = fixture("colmap-maupertuis");
    let model = dir.join(format!("model-{}", file.replace('.', "-")));
    std::fs::create_dir_all(&model).unwrap();
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        let text = std::fs::read_to_string(src.join(f)).unwrap();
        let text = if f == file { edit(text) } else { text };
        std::fs::write(model.join(f), text).unwrap();
    }
    model
}

fn ply_binary(count_in_header: usize, points: &[[f32; 3]]) -> Vec<u8> {
    let mut v = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {count_in_header}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    .into_bytes();
    for p in points {
        for c in p {
            v.extend_from_slice(&c.to_le_bytes());
        }
    }
    v
}

struct Case {
    name: &'static str,
    /// The path given to `inspect` (file or folder).
    path: PathBuf,
    /// A fragment the message must contain besides the file name (lowercase match).
    expect: &'static str,
}

fn cases(dir: &Path) -> Vec<Case> {
    let mut v = Vec::new();
    let file = |name: &'static str, fname: &str, bytes: Vec<u8>, expect: &'static str| {
        let p = dir.join(fname);
        std::fs::write(&p, bytes).unwrap();
        Case {
            name,
            path: p,
            expect,
        }
    };
    let pts: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 2.0, 3.0]).collect();
    v.push(file(
        "truncated ply",
        "truncated.ply",
        ply_binary(10, &pts[..5]),
        "truncat",
    ));
    v.push(file(
        "wrong ply magic",
        "magic.ply",
        b"plx\nformat ascii 1.0\nend_header\n".to_vec(),
        "ply",
    ));
    v.push(file(
        "ply header lies about the count",
        "lies.ply",
        ply_binary(1_000_000_000, &pts),
        "",
    ));
    v.push(file(
        "NaN coordinate",
        "nan.ply",
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\nnan 0 0\n".to_vec(),
        "non-finite",
    ));
    v.push(file(
        "inf coordinate",
        "inf.xyz",
        b"1 2 3\n4 inf 6\n".to_vec(),
        "non-finite",
    ));
    v.push(file("empty ply", "empty.ply", Vec::new(), "empty"));
    v.push(file("empty las", "empty.las", Vec::new(), "empty"));
    v.push(file("empty pcd", "empty.pcd", Vec::new(), "empty"));
    v.push(file("empty xyz", "empty.xyz", Vec::new(), "empty"));
    v.push(file(
        "unknown ply type",
        "type.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n1\n".to_vec(),
        "float128",
    ));
    v.push(file(
        "non-utf8 ply header",
        "utf8.ply",
        b"ply\nformat ascii 1.0\ncomment \xff\xfe\nelement vertex 0\nend_header\n".to_vec(),
        "utf",
    ));
    v.push(file(
        "non-utf8 xyz",
        "utf8.xyz",
        b"1 2 3\n\xff\xfe 2 3\n".to_vec(),
        "utf",
    ));
    // Data past the header's count would be dropped silently: the count is wrong or the
    // file damaged.
    v.push(file(
        "binary ply with more vertices than its header",
        "more.ply",
        ply_binary(5, &pts),
        "60 more bytes follow",
    ));
    v.push(file(
        "ascii ply with more vertices than its header",
        "more-ascii.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n\n4 5 6\n".to_vec(),
        "announces 1 vertex (line 3), but more data follows them (a wrong count or a damaged file) at line 10",
    ));
    v.push(file(
        "ascii pcd with more points than its header",
        "more-ascii.pcd",
        b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n4 5 6\n".to_vec(),
        "announces 1 point (line 8), but more data follows them (a wrong count or a damaged file) at line 11",
    ));
    let mut pcd = b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n".to_vec();
    pcd.extend((0..6).flat_map(|i| (i as f32).to_le_bytes()));
    v.push(file(
        "binary pcd with more points than its header",
        "more.pcd",
        pcd,
        "12 more bytes follow",
    ));
    v.push(file(
        "pcd header lies",
        "lies.pcd",
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000\nDATA binary\n\0\0\0\0".to_vec(),
        "",
    ));

    let las = std::fs::read(fixture("las/1.2-with-color.las")).unwrap();
    let mut absurd = las.clone();
    absurd[131..139].copy_from_slice(&0.0f64.to_le_bytes()); // X scale factor
    v.push(file("las with zero scale", "scale0.las", absurd, "scale"));
    let mut absurd = las.clone();
    absurd[139..147].copy_from_slice(&1e12f64.to_le_bytes()); // Y scale factor
    v.push(file(
        "las with absurd scale",
        "scale-big.las",
        absurd,
        "scale",
    ));
    let mut magic = las.clone();
    magic[0..4].copy_from_slice(b"LASX");
    v.push(file("las wrong magic", "magic.las", magic, ""));
    v.push(file(
        "truncated las",
        "truncated.las",
        las[..las.len() / 2].to_vec(),
        "",
    ));
    let laz = std::fs::read(fixture("las/autzen_trim.laz")).unwrap();
    v.push(file(
        "truncated laz",
        "truncated.laz",
        laz[..laz.len() / 3].to_vec(),
        "",
    ));

    // COLMAP: a track that names an image that does not exist.
    let model = colmap_txt_with(dir, "points3D.txt", |text| {
        let mut out = String::new();
        let mut done = false;
        for line in text.lines() {
            if !done && !line.starts_with('#') && !line.trim().is_empty() {
                let mut f: Vec<&str> = line.split_whitespace().collect();
                f[8] = "999999"; // first track element's IMAGE_ID
                out.push_str(&f.join(" "));
                done = true;
            } else {
                out.push_str(line);
            }
            out.push('\n');
        }
        out
    });
    v.push(Case {
        name: "colmap track names a missing image",
        path: model,
        expect: "999999",
    });
    let model = colmap_txt_with(dir, "cameras.txt", |text| {
        text.replace("SIMPLE_PINHOLE", "NO_SUCH_MODEL")
    });
    v.push(Case {
        name: "colmap unknown camera model",
        path: model,
        expect: "no_such_model",
    });
    // COLMAP binary: points3D.bin truncated in the middle of a track.
    let bin = dir.join("truncated-bin");
    std::fs::create_dir_all(&bin).unwrap();
    for f in ["cameras.bin", "images.bin", "points3D.bin"] {
        let bytes = std::fs::read(fixture("colmap-lund/bin").join(f)).unwrap();
        let bytes = if f == "points3D.bin" {
            bytes[..bytes.len() / 2 + 3].to_vec()
        } else {
            bytes
        };
        std::fs::write(bin.join(f), bytes).unwrap();
    }
    v.push(Case {
        name: "colmap binary truncated",
        path: bin,
        expect: "truncat",
    });
    v
}

#[test]
fn every_bad_input_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for case in cases(dir.path()) {
        let out = Command::new(env!("CARGO_BIN_EXE_citydiff"))
            .arg("inspect")
            .arg(&case.path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        let name = case.path.file_name().unwrap().to_string_lossy().to_string();
        let lower = stderr.to_lowercase();
        if out.status.success() {
            failures.push(format!("{}: exited 0", case.name));
        } else if out.status.code() != Some(2) {
            failures.push(format!(
                "{}: exit code {:?}, want 2: {stderr}",
                case.name,
                out.status.code()
            ));
        } else if lower.contains("panicked") {
            failures.push(format!("{}: panicked: {stderr}", case.name));
        } else if !stderr.contains(&name) {
            failures.push(format!(
                "{}: message does not name {name}: {stderr}",
                case.name
            ));
        } else if !lower.contains(case.expect) {
            failures.push(format!(
                "{}: message lacks {:?}: {stderr}",
                case.name, case.expect
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "bad-input failures:\n{}",
        failures.join("\n")
    );
}

#[test]
fn good_inputs_still_pass() {
    for rel in [
        "las/1.2-with-color.las",
        "colmap-lund/bin",
        "colmap-lund/txt",
        "colmap-maupertuis",
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_citydiff"))
            .arg("inspect")
            .arg(fixture(rel))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{rel}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// A CRS the store could not give back (a WKT this crate cannot read, a vertical CRS alone)
/// is refused by ingest, naming the input, instead of a store no command can open.
#[test]
fn ingest_refuses_a_crs_the_store_cannot_record() {
    let dir = tempfile::tempdir().unwrap();
    let ply = |name: &str, crs: &str| {
        let p = dir.path().join(name);
        std::fs::write(
            &p,
            format!(
                "ply\nformat ascii 1.0\ncomment crs {crs}\nelement vertex 2\nproperty float x\n\
                 property float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n"
            ),
        )
        .unwrap();
        p
    };
    let good = ply("good.ply", "EPSG:2154");
    let junk = ply("junk.ply", "blah");
    let mut bare = std::fs::read_to_string(&good).unwrap();
    bare = bare.replace("comment crs EPSG:2154\n", "");
    let no_crs = dir.path().join("bare.ply");
    std::fs::write(&no_crs, bare).unwrap();
    let ingest = |before: &Path, after: &Path, extra: &[&str]| {
        let store = dir.path().join("store");
        let out = ingest_cmd(before, after, &store, extra);
        assert!(!store.exists(), "no store is left");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = ingest(&junk, &good, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("junk.ply") && err.contains("cannot be used"),
        "{err}"
    );
    let (code, err) = ingest(&no_crs, &no_crs, &["--crs", "EPSG:5773"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("bare.ply")
            && err.contains("given by --crs")
            && err.contains("vertical CRS only"),
        "{err}"
    );
    // A finite but absurd z (beyond what the store's offsets hold) is refused at ingest,
    // by its point, as an absurd x or y is, not later by a tile stage.
    let far = dir.path().join("far.ply");
    let text = std::fs::read_to_string(&good).unwrap();
    std::fs::write(&far, text.replace("4 5 6\n", "4 5 1e30\n")).unwrap();
    let (code, err) = ingest(&good, &far, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("far.ply") && err.contains("point 1") && err.contains("z 1.000e30"),
        "{err}"
    );
    // A point id beyond the outputs' 32 bits (COLMAP's are 64-bit) is refused at ingest; it
    // failed at stitch, after changes.ply and changes.las were written.
    let ids = dir.path().join("ids.ply");
    std::fs::write(
        &ids,
        "ply\nformat ascii 1.0\ncomment crs EPSG:2154\nelement vertex 2\nproperty float x\n\
         property float y\nproperty float z\nproperty uint64 point_id\nend_header\n\
         1 2 3 4294967295\n4 5 6 4294967297\n",
    )
    .unwrap();
    let (code, err) = ingest(&good, &ids, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("ids.ply") && err.contains("point 1") && err.contains("point id 4294967297"),
        "{err}"
    );
}

/// `--crs` is for inputs without a CRS: where an input names its own, ingest reads it in that
/// one and says so (in its output and the store's warnings) rather than dropping the flag
/// silently.
#[test]
fn a_crs_flag_an_input_overrides_is_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let ply = |name: &str, header: &str| {
        let p = dir.path().join(name);
        let pts: String = (0..50)
            .map(|i| format!("{} {} {}\n", i as f64 * 0.5, (i % 7) as f64, 1.0))
            .collect();
        std::fs::write(
            &p,
            format!(
                "ply\nformat ascii 1.0\n{header}element vertex 50\nproperty float x\n\
                 property float y\nproperty float z\nend_header\n{pts}"
            ),
        )
        .unwrap();
        p
    };
    let own = ply("own.ply", "comment crs EPSG:2154\n");
    let bare = ply("bare.ply", "");
    let ingest = |before: &Path, after: &Path, store: &str, crs: &str| {
        let store = dir.path().join(store);
        let out = ingest_cmd(before, after, &store, &["--crs", crs]);
        assert_eq!(out.status.code(), Some(0), "{out:?}");
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        let manifest = std::fs::read_to_string(store.join("manifest.json")).unwrap();
        (text, manifest)
    };
    // The same CRS as the flag: nothing to say.
    let (text, manifest) = ingest(&own, &bare, "same", "EPSG:2154");
    assert!(
        !text.contains("was not used") && !manifest.contains("was not used"),
        "{text}"
    );
    // A flag of another CRS than the after file's (the before file has none and takes it).
    let oregon = ply("oregon.ply", "");
    let (text, manifest) = ingest(&oregon, &own, "other", "EPSG:2992");
    assert!(
        text.contains("was not used for the after epoch") && text.contains("own.ply"),
        "{text}"
    );
    assert!(
        !text.contains("was not used for the before epoch"),
        "{text}"
    );
    assert!(
        manifest.contains("was not used for the after epoch"),
        "{manifest}"
    );
}

/// The far occlusion test reads a tile's neighbours: tiles too small for it are refused, at
/// ingest and when `compare` runs over a store cut without the test, naming the key.
#[test]
fn tiles_too_small_for_the_far_occlusion_test_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let las = fixture("las/1.2-with-color.las");
    let key = "compare.fov_occlusion_far_reach_m";
    let refused = ingest_cmd(&las, &las, &dir.path().join("s0"), &["--tile-size-m", "80"]);
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains(key) && err.contains("tiling.tile_size_m"),
        "{err}"
    );
    // Without the far test the same tiles are fine; comparing with it is refused up front.
    let off = dir.path().join("off.toml");
    std::fs::write(&off, "[compare]\nfov_occlusion_far_reach_m = 11.0\n").unwrap();
    let run = dir.path().join("run");
    let ingested = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .arg("--config")
        .arg(&off)
        .args(["ingest", "--tile-size-m", "80", "--before"])
        .arg(&las)
        .arg("--after")
        .arg(&las)
        .arg("--store")
        .arg(run.join("store"))
        .output()
        .unwrap();
    assert!(
        ingested.status.success(),
        "{}",
        String::from_utf8_lossy(&ingested.stderr)
    );
    let compared = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .arg("compare")
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert_eq!(compared.status.code(), Some(2));
    let err = String::from_utf8_lossy(&compared.stderr);
    assert!(
        err.contains(key) && !err.contains("no register result"),
        "{err}"
    );
}
