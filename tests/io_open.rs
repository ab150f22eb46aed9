//! `io::open` across formats: folders and globs read as one cloud, point ids continuing
//! across files, CRS options, reprojection while reading, and atomic writes.

use std::path::Path;

use citydiff::cloud::Cloud;
use citydiff::crs::{Crs, Transformer};
use citydiff::io::{self, ply, IoError, ReadOptions};

fn tile(x0: f64, n: usize) -> Cloud {
    let mut c = Cloud::default();
    for i in 0..n {
        c.push_xyz(
            [
                x0 + i as f64 * 0.5,
                143_000.0 + i as f64,
                10.0 + 0.001 * i as f64,
            ],
            i as u64,
        );
    }
    c
}

fn write_tile(dir: &Path, name: &str, c: &Cloud, crs: Option<&Crs>) {
    let props = vec![
        ply::PlyProperty::new("x", citydiff::cloud::ScalarType::F64, ply::PlySource::X),
        ply::PlyProperty::new("y", citydiff::cloud::ScalarType::F64, ply::PlySource::Y),
        ply::PlyProperty::new("z", citydiff::cloud::ScalarType::F64, ply::PlySource::Z),
    ];
    let comments: Vec<String> = crs.and_then(ply::crs_comment).into_iter().collect();
    ply::write_ply(&dir.join(name), c, &props, &comments).unwrap();
}

#[test]
fn folder_and_glob_read_as_one_cloud_with_continuing_ids() {
    let dir = tempfile::tempdir().unwrap();
    let crs = Crs::from_epsg(32648);
    write_tile(dir.path(), "b.ply", &tile(370_100.0, 7), Some(&crs));
    write_tile(dir.path(), "a.ply", &tile(370_000.0, 5), Some(&crs));
    std::fs::write(dir.path().join("notes.md"), "not a cloud").unwrap();
    // Hidden files (macOS's AppleDouble `._` twins, editors' swap files) are not tiles.
    std::fs::write(dir.path().join("._a.ply"), b"\x00\x05\x16\x07 Mac OS X").unwrap();
    std::fs::write(dir.path().join(".b.ply.swp"), b"b0VIM").unwrap();

    let (info, all) = io::read_all(dir.path(), &ReadOptions::default()).unwrap();
    assert_eq!(info.format, io::Format::Multi);
    assert_eq!(info.files.len(), 2);
    assert_eq!(info.point_count, Some(12));
    assert_eq!(all.len(), 12);
    // Sorted path order: a.ply first, then b.ply; ids continue across files.
    assert_eq!(all.xyz[0][0], 370_000.0);
    assert_eq!(all.xyz[5][0], 370_100.0);
    assert_eq!(all.point_id, (0..12).collect::<Vec<u64>>());
    assert_eq!(info.crs.as_ref().map(|c| c.epsg), Some(Some(32648)));

    let pattern = dir.path().join("*.ply");
    let (ginfo, gall) = io::read_all(&pattern, &ReadOptions::default()).unwrap();
    assert_eq!(ginfo.files, info.files);
    assert_eq!(gall, all);

    let none = dir.path().join("*.las");
    match io::open(&none, &ReadOptions::default()) {
        Err(IoError::NoMatch { .. }) => {}
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("an empty glob must fail"),
    }
}

#[test]
fn files_in_different_crs_are_refused_in_one_cloud() {
    let dir = tempfile::tempdir().unwrap();
    write_tile(
        dir.path(),
        "a.ply",
        &tile(370_000.0, 3),
        Some(&Crs::from_epsg(32648)),
    );
    write_tile(
        dir.path(),
        "b.ply",
        &tile(370_000.0, 3),
        Some(&Crs::from_epsg(32647)),
    );
    let err = io::open(dir.path(), &ReadOptions::default())
        .err()
        .expect("must fail");
    let msg = err.to_string();
    assert!(msg.contains("b.ply") && msg.contains("CRS"), "{msg}");
}

#[test]
fn crs_option_fills_in_and_reprojection_matches_the_transformer() {
    let dir = tempfile::tempdir().unwrap();
    let c = tile(370_000.0, 4);
    write_tile(dir.path(), "a.ply", &c, None);
    let path = dir.path().join("a.ply");

    // No CRS in the file: the option fills it in.
    let opts = ReadOptions {
        crs: Some(Crs::from_epsg(32648)),
        ..Default::default()
    };
    let (info, _) = io::read_all(&path, &opts).unwrap();
    assert_eq!(info.crs.unwrap().epsg, Some(32648));

    // Reprojection needs a source CRS.
    let to = Crs::from_epsg(4326);
    let opts = ReadOptions {
        target_crs: Some(to.clone()),
        ..Default::default()
    };
    let err = io::open(&path, &opts).err().expect("no source CRS");
    assert!(err.to_string().contains("a.ply"), "{err}");

    let opts = ReadOptions {
        crs: Some(Crs::from_epsg(32648)),
        target_crs: Some(to.clone()),
        ..Default::default()
    };
    let (info, got) = io::read_all(&path, &opts).unwrap();
    assert_eq!(info.crs.unwrap().epsg, Some(4326));
    let t = Transformer::new(&Crs::from_epsg(32648), &to).unwrap();
    for (p, q) in c.xyz.iter().zip(&got.xyz) {
        let want = t.transform_point(*p).unwrap();
        assert_eq!(want, *q);
        // Singapore: about 103.8 E, 1.29 N.
        assert!(
            (q[0] - 103.8).abs() < 0.1 && (q[1] - 1.29).abs() < 0.1,
            "{q:?}"
        );
    }
}

#[test]
fn failed_atomic_write_leaves_nothing_and_keeps_the_old_file() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out.bin");
    std::fs::write(&target, b"old").unwrap();
    let err = io::write_atomic(&target, |w| {
        use std::io::Write;
        w.write_all(b"partial")?;
        Err(std::io::Error::other("disk on fire"))
    });
    assert!(err.is_err());
    assert_eq!(std::fs::read(&target).unwrap(), b"old");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(leftovers.len(), 1, "temporary file left behind");
    io::write_atomic(&target, |w| {
        use std::io::Write;
        w.write_all(b"new")
    })
    .unwrap();
    assert_eq!(std::fs::read(&target).unwrap(), b"new");
}

#[test]
fn colmap_folder_takes_its_crs_from_the_sidecar() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/colmap-lund/txt");
    let dir = tempfile::tempdir().unwrap();
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        std::fs::copy(src.join(f), dir.path().join(f)).unwrap();
    }
    let r = io::open(dir.path(), &ReadOptions::default()).unwrap();
    assert!(r.info().crs.is_none());
    std::fs::write(dir.path().join(io::CRS_SIDECAR), "EPSG:32648\n").unwrap();
    let r = io::open(dir.path(), &ReadOptions::default()).unwrap();
    assert_eq!(r.info().crs.as_ref().unwrap().epsg, Some(32648));
    std::fs::write(dir.path().join(io::CRS_SIDECAR), "EPSG:banana\n").unwrap();
    let err = io::open(dir.path(), &ReadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("crs.txt") && err.contains("line 1"), "{err}");
}

#[test]
fn files_with_their_own_point_ids_keep_them_in_a_folder() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = tile(370_000.0, 3);
    a.point_id = vec![100, 101, 102];
    let mut b = tile(370_100.0, 2);
    b.point_id = vec![7, 8];
    for (name, c) in [("a.ply", &a), ("b.ply", &b)] {
        ply::write_ply(
            &dir.path().join(name),
            c,
            &ply::default_properties(&c.schema()),
            &[],
        )
        .unwrap();
    }
    let (_, all) = io::read_all(dir.path(), &ReadOptions::default()).unwrap();
    assert_eq!(all.point_id, vec![100, 101, 102, 7, 8]);
}
