//! LAS/LAZ reading against the `las` crate as an oracle, CRS from headers, round trips of the
//! writer, and bad inputs made by patching copies of the fixtures.

use std::path::{Path, PathBuf};

use citydiff::cloud::{Cloud, ScalarType, Schema};
use citydiff::crs::{Crs, CrsKind, US_SURVEY_FOOT_M};
use citydiff::io::las::{write_las, LasReader, LasWriteOptions};
use citydiff::io::{Format, IoError, PointReader};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/las")
        .join(name)
}

const FIXTURES: [(&str, u64); 5] = [
    ("1.2-with-color.las", 1065),
    ("autzen_trim.laz", 110_000),
    ("autzen-bmx-2010.las", 829),
    ("autzen-bmx-2023.las", 687),
    ("test_data_77050_627760_LA93_IGN69.laz", 56_035),
];

fn read_all(path: &Path, chunk: usize) -> Result<(citydiff::io::CloudInfo, Cloud), IoError> {
    let mut r = LasReader::open(path)?;
    let info = r.info().clone();
    let mut all = Cloud::with_schema(&info.schema, 0);
    let mut buf = Cloud::default();
    loop {
        let n = r.read_chunk(&mut buf, chunk)?;
        if n == 0 {
            break;
        }
        assert_eq!(n, buf.len());
        assert!(buf.is_consistent());
        all.append(&buf);
    }
    Ok((info, all))
}

#[test]
fn every_fixture_matches_the_las_crate() {
    for (name, count) in FIXTURES {
        let path = fixture(name);
        let (info, cloud) = read_all(&path, 10_000).unwrap();
        assert_eq!(info.point_count, Some(count), "{name}");
        assert_eq!(cloud.len() as u64, count, "{name}");
        assert_eq!(
            info.format,
            if name.ends_with(".laz") {
                Format::Laz
            } else {
                Format::Las
            }
        );

        let mut oracle = las::Reader::from_path(&path).unwrap();
        assert_eq!(oracle.header().number_of_points(), count, "{name}");
        let pd = oracle.read_all().unwrap();
        let pts: Vec<las::Point> = pd.points().map(|p| p.unwrap()).collect();
        assert_eq!(pts.len() as u64, count);
        let any_16bit = pts
            .iter()
            .take(citydiff::io::las::RAW_CHUNK_POINTS)
            .filter_map(|p| p.color)
            .any(|c| c.red > 255 || c.green > 255 || c.blue > 255);
        let ret = cloud.extra_field("return_number").unwrap();
        let nret = cloud.extra_field("number_of_returns").unwrap();
        let psid = cloud.extra_field("point_source_id").unwrap();
        let flag = |n: &str| {
            cloud
                .extra_field(n)
                .unwrap_or_else(|| panic!("{name}: no {n}"))
        };
        let (class_flags, channel, scan_dir, edge, scan_angle, user_data) = (
            flag("classification_flags"),
            flag("scanner_channel"),
            flag("scan_direction"),
            flag("edge_of_flight_line"),
            flag("scan_angle"),
            flag("user_data"),
        );
        let extended = oracle.header().point_format().is_extended;
        for (i, p) in pts.iter().enumerate() {
            // The flags and scan fields, as the las crate decodes them (the overlap bit only in
            // formats 6-10, which have it).
            let bits = u8::from(p.is_synthetic)
                | u8::from(p.is_key_point) << 1
                | u8::from(p.is_withheld) << 2
                | u8::from(p.is_overlap && extended) << 3;
            assert_eq!(class_flags.values[i], f64::from(bits), "{name} point {i}");
            assert_eq!(
                channel.values[i],
                f64::from(p.scanner_channel),
                "{name} point {i}"
            );
            let left_to_right = p.scan_direction == las::point::ScanDirection::LeftToRight;
            assert_eq!(
                scan_dir.values[i],
                f64::from(u8::from(left_to_right)),
                "{name}"
            );
            assert_eq!(
                edge.values[i],
                f64::from(u8::from(p.is_edge_of_flight_line))
            );
            assert!(
                (scan_angle.values[i] - f64::from(p.scan_angle)).abs() < 1e-3,
                "{name} point {i}: scan angle {} vs {}",
                scan_angle.values[i],
                p.scan_angle
            );
            assert_eq!(
                user_data.values[i],
                f64::from(p.user_data),
                "{name} point {i}"
            );
            assert_eq!(cloud.xyz[i], [p.x, p.y, p.z], "{name} point {i}");
            assert_eq!(cloud.point_id[i], i as u64);
            assert_eq!(cloud.intensity.as_ref().unwrap()[i], p.intensity);
            assert_eq!(
                cloud.classification.as_ref().unwrap()[i],
                u8::from(p.classification),
                "{name} point {i}"
            );
            assert_eq!(cloud.gps_time.as_ref().map(|g| g[i]), p.gps_time);
            assert_eq!(ret.values[i], f64::from(p.return_number));
            assert_eq!(nret.values[i], f64::from(p.number_of_returns));
            assert_eq!(psid.values[i], f64::from(p.point_source_id));
            if let Some(c) = p.color {
                let conv = |v: u16| {
                    if any_16bit {
                        (v >> 8) as u8
                    } else {
                        v.min(255) as u8
                    }
                };
                assert_eq!(
                    cloud.color.as_ref().unwrap()[i],
                    [conv(c.red), conv(c.green), conv(c.blue)]
                );
            } else {
                assert!(cloud.color.is_none());
            }
        }
        // Header bounds contain every point.
        let b = info.bounds.unwrap();
        let eps = 1e-6;
        for p in &cloud.xyz {
            for (k, v) in p.iter().enumerate() {
                assert!(*v >= b.min[k] - eps && *v <= b.max[k] + eps, "{name}");
            }
        }
    }
}

#[test]
fn headers_give_encoding_and_crs() {
    let info = |n: &str| LasReader::open(&fixture(n)).unwrap().info().clone();

    let mtp = info("test_data_77050_627760_LA93_IGN69.laz");
    assert_eq!(mtp.encoding, "LAS 1.4 point format 8 (LAZ)");
    let crs = mtp.crs.unwrap();
    assert_eq!(crs.epsg, Some(2154));
    assert_eq!(crs.horizontal_unit_m, 1.0);
    assert!(mtp
        .schema
        .extra
        .iter()
        .any(|(n, t)| n == "nir" && *t == ScalarType::U16));

    let autzen = info("autzen_trim.laz");
    assert_eq!(autzen.encoding, "LAS 1.2 point format 3 (LAZ)");
    let crs = autzen.crs.unwrap();
    assert_eq!(crs.epsg, Some(2994), "{crs}");
    assert!(crs.epsg_identified);
    assert_eq!(crs.kind, CrsKind::Projected);
    assert_eq!(crs.horizontal_unit_m, 0.3048);
    assert_eq!(crs.vertical_unit_m, 0.3048);

    for n in ["autzen-bmx-2010.las", "autzen-bmx-2023.las"] {
        let i = info(n);
        assert_eq!(i.encoding, "LAS 1.4 point format 7");
        let crs = i.crs.unwrap();
        assert_eq!(
            (crs.epsg, crs.vertical_epsg),
            (Some(2991), Some(6360)),
            "{n}"
        );
        assert_eq!(crs.horizontal_unit_m, 1.0);
        assert!((crs.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-12);
    }
    let a = info("autzen-bmx-2010.las").crs.unwrap();
    let b = info("autzen-bmx-2023.las").crs.unwrap();
    assert!(a.same_as(&b), "both epochs are in one CRS");

    let c = info("1.2-with-color.las");
    assert_eq!(c.encoding, "LAS 1.2 point format 3");
    assert!(c.crs.is_none());
    assert!(c.schema.color && c.schema.gps_time && c.schema.intensity);
}

#[test]
fn chunk_size_does_not_change_the_data() {
    let path = fixture("autzen_trim.laz");
    let (_, a) = read_all(&path, 1 << 20).unwrap();
    let (_, b) = read_all(&path, 777).unwrap();
    assert_eq!(a, b);
    let mut r = LasReader::open(&path).unwrap();
    let mut buf = Cloud::default();
    assert_eq!(r.read_chunk(&mut buf, 3).unwrap(), 3);
    assert_eq!(buf.point_id, vec![0, 1, 2]);
    assert_eq!(r.read_chunk(&mut buf, 2).unwrap(), 2);
    assert_eq!(buf.point_id, vec![3, 4]);
}

fn sample_cloud(n: usize) -> Cloud {
    let schema = Schema {
        color: true,
        normal: true,
        track_len: true,
        track_images: false,
        intensity: true,
        classification: true,
        gps_time: true,
        extra: vec![
            ("return_number".into(), ScalarType::U8),
            ("number_of_returns".into(), ScalarType::U8),
            ("point_source_id".into(), ScalarType::U16),
            ("m3c2_distance".into(), ScalarType::F64),
            ("error".into(), ScalarType::F32),
            ("label".into(), ScalarType::I16),
            ("count".into(), ScalarType::U32),
        ],
    };
    let mut c = Cloud::with_schema(&schema, n);
    for i in 0..n {
        let f = i as f64;
        c.xyz.push([
            770_500.0 + f * 0.123_456_7,
            6_277_550.0 - f * 0.071,
            20.0 + (f * 0.37).sin(),
        ]);
        c.point_id.push(1000 + 3 * i as u64);
        c.color
            .as_mut()
            .unwrap()
            .push([(i % 256) as u8, (i * 7 % 256) as u8, 255]);
        c.normal
            .as_mut()
            .unwrap()
            .push([0.6, -0.8, (f * 0.01).cos() as f32]);
        c.track_len.as_mut().unwrap().push(2 + (i % 40) as u32);
        c.intensity.as_mut().unwrap().push((i * 97 % 65536) as u16);
        c.classification.as_mut().unwrap().push((i % 20) as u8);
        c.gps_time.as_mut().unwrap().push(3.0e8 + f * 1e-5);
        let vals = [
            (1 + i % 3) as f64,
            3.0,
            (i % 7) as f64,
            f * 1e-3 - 0.25,
            (f * 0.5) as f32 as f64,
            -((i % 300) as f64),
            (i * 1000) as f64,
        ];
        for (k, v) in vals.iter().enumerate() {
            c.extra[k].values.push(*v);
        }
    }
    c
}

fn assert_round_trip(orig: &Cloud, back: &Cloud, scale: f64) {
    assert_eq!(orig.len(), back.len());
    for (a, b) in orig.xyz.iter().zip(&back.xyz) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= scale / 2.0 + 1e-9, "{a:?} vs {b:?}");
        }
    }
    assert_eq!(orig.point_id, back.point_id);
    assert_eq!(orig.color, back.color);
    assert_eq!(orig.normal, back.normal);
    assert_eq!(orig.track_len, back.track_len);
    assert_eq!(orig.intensity, back.intensity);
    assert_eq!(orig.classification, back.classification);
    assert_eq!(orig.gps_time, back.gps_time);
    for f in &orig.extra {
        let g = back
            .extra_field(&f.name)
            .unwrap_or_else(|| panic!("extra {} lost", f.name));
        assert_eq!(g.ty, f.ty, "{}", f.name);
        if f.name == "scan_angle" {
            // Formats 6-10 keep it in steps of 0.006°: a format 0-5 file's whole degrees
            // (-17°) come back to the nearest step (-16.998°).
            for (a, b) in f.values.iter().zip(&g.values) {
                assert!((a - b).abs() <= 0.003 + 1e-6, "scan angle {a} vs {b}");
            }
        } else {
            assert_eq!(g.values, f.values, "{}", f.name);
        }
    }
}

/// A column named like one of the record's fields but of another type (an F64
/// `scan_direction` from another format) is kept as extra bytes under another name, not
/// squeezed into the record's bit; a U8 one goes into the record.
#[test]
fn a_column_named_like_a_record_field_keeps_its_values() {
    let dir = tempfile::tempdir().unwrap();
    let mut cloud = Cloud::default();
    let mut values = Vec::new();
    for i in 0..20 {
        cloud.push_xyz([1000.0 + i as f64, 2000.0, 10.0], i);
        values.push(0.25 * i as f64);
    }
    cloud.extra.push(citydiff::cloud::ScalarField {
        name: "scan_direction".into(),
        ty: ScalarType::F64,
        values: values.clone(),
    });
    cloud.extra.push(citydiff::cloud::ScalarField {
        name: "user_data".into(),
        ty: ScalarType::U8,
        values: (0..20).map(|i| f64::from(200 + i)).collect(),
    });
    let path = dir.path().join("a.las");
    write_las(&path, &cloud, None, &LasWriteOptions::default()).unwrap();
    let (_, back) = read_all(&path, 1000).unwrap();
    assert_eq!(back.extra_field("scan_direction_2").unwrap().values, values);
    assert!(back
        .extra_field("scan_direction")
        .unwrap()
        .values
        .iter()
        .all(|&v| v == 0.0));
    let user = back.extra_field("user_data").unwrap();
    assert_eq!(
        user.values,
        (0..20).map(|i| f64::from(200 + i)).collect::<Vec<_>>()
    );
    assert!(back.extra_field("user_data_2").is_none());
}

#[test]
fn write_then_read_gives_the_same_cloud_las_and_laz() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(70_000); // more than one raw chunk
    let crs = Crs::parse("EPSG:2154").unwrap();
    for name in ["out.las", "out.laz"] {
        let path = dir.path().join(name);
        write_las(&path, &cloud, Some(&crs), &LasWriteOptions::default()).unwrap();
        let (info, back) = read_all(&path, 50_000).unwrap();
        assert_eq!(
            info.format,
            if name.ends_with(".laz") {
                Format::Laz
            } else {
                Format::Las
            }
        );
        assert_eq!(
            info.encoding
                .split(" (")
                .next()
                .unwrap()
                .split(',')
                .next()
                .unwrap(),
            "LAS 1.4 point format 7"
        );
        assert_eq!(info.crs.as_ref().unwrap().epsg, Some(2154));
        assert!(info.crs.as_ref().unwrap().same_as(&crs));
        let r = LasReader::open(&path).unwrap();
        let (scale, offset) = r.scale_offset();
        assert_eq!(scale, [1e-4; 3]);
        assert_eq!(
            offset,
            [770_500.0, 6_277_550.0 - 69_999.0 * 0.071, 19.0].map(f64::floor)
        );
        assert_round_trip(&cloud, &back, 1e-4);
        // The las crate reads our files too, with the same positions.
        let mut oracle = las::Reader::from_path(&path).unwrap();
        let pd = oracle.read_points(10).unwrap();
        for (i, p) in pd.points().enumerate() {
            let p = p.unwrap();
            assert!((p.x - cloud.xyz[i][0]).abs() <= 5e-5);
            assert_eq!(p.color.unwrap().blue, 65535);
        }
        assert_eq!(oracle.header().number_of_points(), 70_000);
        // LAS 1.4 (R15, 2.4): no legacy counts in a file of point format 6-10; the 64-bit
        // count (byte 247) and the 15 counts by return (from byte 255) hold them.
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[107..131], &[0u8; 24], "legacy point counts");
        let u64_at = |at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
        assert_eq!(u64_at(247), 70_000);
        assert_eq!((0..15).map(|r| u64_at(255 + 8 * r)).sum::<u64>(), 70_000);
    }
}

/// A layer without points (a nightly run that found no change) is a readable LAS and LAZ:
/// the las crate left the bounds it starts from, [inf, -inf], which readers refuse.
#[test]
fn a_cloud_without_points_writes_a_readable_file() {
    let dir = tempfile::tempdir().unwrap();
    let crs = Crs::from_epsg(32633);
    for name in ["empty.las", "empty.laz"] {
        let path = dir.path().join(name);
        write_las(
            &path,
            &Cloud::default(),
            Some(&crs),
            &LasWriteOptions::default(),
        )
        .unwrap();
        let (info, back) = read_all(&path, 16).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(back.len(), 0, "{name}");
        assert_eq!(info.point_count, Some(0), "{name}");
        assert_eq!(info.crs.and_then(|c| c.epsg), Some(32633), "{name}");
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes[179..227].iter().all(|b| *b == 0), "{name}: bounds");
        // The las crate reads it too.
        let oracle = las::Reader::from_path(&path).unwrap();
        assert_eq!(oracle.header().number_of_points(), 0, "{name}");
    }
}

#[test]
fn minimal_cloud_round_trips_with_format_6_and_no_crs() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = Cloud::default();
    for i in 0..10 {
        c.push_xyz([i as f64, -(i as f64) * 2.5, 1e-4 * i as f64], i);
    }
    let path = dir.path().join("min.las");
    write_las(&path, &c, None, &LasWriteOptions::default()).unwrap();
    let (info, back) = read_all(&path, 4).unwrap();
    assert_eq!(info.encoding, "LAS 1.4 point format 6");
    assert!(info.crs.is_none());
    assert!(back.color.is_none() && back.normal.is_none());
    assert_eq!(back.point_id, c.point_id);
    for (a, b) in c.xyz.iter().zip(&back.xyz) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= 5e-5);
        }
    }
}

#[test]
fn real_laz_round_trips_and_geographic_gets_a_fine_scale() {
    let dir = tempfile::tempdir().unwrap();
    let (info, cloud) = read_all(&fixture("autzen_trim.laz"), 1 << 20).unwrap();
    let out = dir.path().join("autzen.laz");
    write_las(&out, &cloud, info.crs.as_ref(), &LasWriteOptions::default()).unwrap();
    let (info2, back) = read_all(&out, 1 << 20).unwrap();
    assert_round_trip(&cloud, &back, 1e-4);
    let crs2 = info2.crs.unwrap();
    assert_eq!(crs2.epsg, Some(2994));
    assert_eq!(crs2.horizontal_unit_m, 0.3048);

    let mut geo = Cloud::default();
    geo.push_xyz([103.831_508_506_5, 1.293_492_891, 10.0], 0);
    geo.push_xyz([103.852_578_537, 1.317_734_41, 12.5], 1);
    let p = dir.path().join("geo.las");
    write_las(
        &p,
        &geo,
        Some(&Crs::parse("EPSG:4326").unwrap()),
        &LasWriteOptions::default(),
    )
    .unwrap();
    let r = LasReader::open(&p).unwrap();
    assert_eq!(r.scale_offset().0, [1e-9, 1e-9, 1e-4]);
    let (_, back) = read_all(&p, 10).unwrap();
    assert!((back.xyz[0][0] - geo.xyz[0][0]).abs() <= 5e-10);
}

#[test]
fn writer_refuses_bad_clouds_and_keeps_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.las");
    let mut c = Cloud::default();
    c.push_xyz([0.0, 0.0, 0.0], 0);
    c.push_xyz([f64::NAN, 0.0, 0.0], 1);
    let e = write_las(&path, &c, None, &LasWriteOptions::default()).unwrap_err();
    assert!(matches!(e, IoError::NonFinite { index: 1, .. }), "{e}");
    let mut c = Cloud::default();
    c.push_xyz([0.0, 0.0, 0.0], 0);
    c.push_xyz([1e6, 0.0, 0.0], 1);
    let opts = LasWriteOptions {
        scale: Some([1e-4; 3]),
        ..Default::default()
    };
    let e = write_las(&path, &c, None, &opts).unwrap_err();
    assert!(e.to_string().contains("does not fit"), "{e}");
    assert!(
        std::fs::read_dir(dir.path()).unwrap().next().is_none(),
        "no file left behind"
    );
}

// ----------------------------------------------------------------------------------------------
// Bad inputs
// ----------------------------------------------------------------------------------------------

fn patched(dir: &Path, name: &str, out: &str, patch: impl FnOnce(&mut Vec<u8>)) -> PathBuf {
    let mut b = std::fs::read(fixture(name)).unwrap();
    patch(&mut b);
    let p = dir.join(out);
    std::fs::write(&p, b).unwrap();
    p
}

fn open_and_read(path: &Path) -> Result<u64, IoError> {
    let mut r = LasReader::open(path)?;
    let mut buf = Cloud::default();
    let mut n = 0;
    loop {
        let k = r.read_chunk(&mut buf, 10_000)?;
        if k == 0 {
            return Ok(n);
        }
        n += k as u64;
    }
}

fn expect_err(path: &Path, needles: &[&str]) -> IoError {
    let e = open_and_read(path).expect_err("should fail");
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "message names the file: {msg}"
    );
    for n in needles {
        assert!(msg.contains(n), "{msg:?} should contain {n:?}");
    }
    e
}

#[test]
fn wrong_magic_and_empty_and_short_files() {
    let dir = tempfile::tempdir().unwrap();
    let p = patched(dir.path(), "1.2-with-color.las", "magic.las", |b| {
        b[..4].copy_from_slice(b"LASX")
    });
    assert!(matches!(
        expect_err(&p, &["not a LAS"]),
        IoError::BadMagic { .. }
    ));
    let p = patched(dir.path(), "1.2-with-color.las", "empty.las", |b| b.clear());
    assert!(matches!(
        expect_err(&p, &["truncated"]),
        IoError::Truncated { .. }
    ));
    let p = patched(dir.path(), "1.2-with-color.las", "short.las", |b| {
        b.truncate(100)
    });
    expect_err(&p, &["truncated", "227"]);
    let p = patched(dir.path(), "1.2-with-color.las", "ply.las", |b| {
        b.clear();
        b.extend_from_slice(b"ply\nformat ascii 1.0\n");
    });
    assert!(matches!(expect_err(&p, &[]), IoError::BadMagic { .. }));
}

#[test]
fn truncated_files() {
    let dir = tempfile::tempdir().unwrap();
    // LAS cut in the middle of the points: the header count no longer fits the file.
    let p = patched(dir.path(), "1.2-with-color.las", "cut.las", |b| {
        b.truncate(20_000)
    });
    expect_err(&p, &["truncated", "1065 points", "byte 20000"]);
    // LAZ cut in half: the chunk table is gone.
    let p = patched(dir.path(), "autzen_trim.laz", "cut.laz", |b| {
        let n = b.len() / 2;
        b.truncate(n)
    });
    expect_err(&p, &[]);
    // LAZ with garbage inside the compressed chunks: an error, never a crash.
    let p = patched(dir.path(), "autzen_trim.laz", "garbage.laz", |b| {
        let n = b.len();
        b[5000..n - 2000].fill(0x5a);
    });
    let r = open_and_read(&p);
    assert!(r.is_err() || r.unwrap() == 110_000);
    // LAS 1.4 cut inside the VLRs.
    let p = patched(dir.path(), "autzen-bmx-2010.las", "cut14.las", |b| {
        b.truncate(600)
    });
    expect_err(&p, &[]);
}

#[test]
fn absurd_scales_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(usize, f64, &str); 6] = [
        (131, 0.0, "x scale factor"),
        (139, -0.01, "y scale factor"),
        (147, f64::NAN, "z scale factor"),
        (131, f64::INFINITY, "x scale factor"),
        (139, 1e6, "y scale factor"),
        // Header bounds ~849,000 ft with offset 0 overflow i32 at a 1e-5 scale.
        (139, 1e-5, "y scale factor"),
    ];
    for (i, (at, v, field)) in cases.iter().enumerate() {
        for name in ["1.2-with-color.las", "autzen_trim.laz"] {
            let p = patched(dir.path(), name, &format!("scale{i}_{name}"), |b| {
                b[*at..*at + 8].copy_from_slice(&v.to_le_bytes())
            });
            let e = expect_err(&p, &[field]);
            assert!(matches!(e, IoError::Parse { .. }), "{e}");
        }
    }
}

#[test]
fn header_counts_that_lie() {
    let dir = tempfile::tempdir().unwrap();
    // LAS 1.2 legacy count doubled.
    let p = patched(dir.path(), "1.2-with-color.las", "count.las", |b| {
        b[107..111].copy_from_slice(&2130u32.to_le_bytes())
    });
    expect_err(&p, &["2130 points", "holds only 1065"]);
    // LAS 1.4 64-bit count (legacy field is 0 in these files).
    let p = patched(dir.path(), "autzen-bmx-2010.las", "count14.las", |b| {
        b[247..255].copy_from_slice(&(u64::MAX / 2).to_le_bytes())
    });
    expect_err(&p, &["announces"]);
    // LAZ 1.4 count beyond what the chunk table holds.
    let p = patched(
        dir.path(),
        "test_data_77050_627760_LA93_IGN69.laz",
        "count.laz",
        |b| b[247..255].copy_from_slice(&560_350u64.to_le_bytes()),
    );
    expect_err(&p, &["560350 points", "chunk table"]);
    // LAZ 1.2 legacy count a little too high (inside the last fixed-size chunk): an error while
    // decoding, never a panic or silent garbage past the data.
    let p = patched(dir.path(), "autzen_trim.laz", "count_small.laz", |b| {
        b[107..111].copy_from_slice(&110_100u32.to_le_bytes())
    });
    let r = open_and_read(&p);
    assert!(r.is_err() || r.unwrap() == 110_100);
    // Counts smaller than the data: the points past them would be dropped silently.
    let p = patched(dir.path(), "1.2-with-color.las", "count_less.las", |b| {
        b[107..111].copy_from_slice(&1000u32.to_le_bytes())
    });
    expect_err(
        &p,
        &["announces 1000 points", "holds 1065", "65 would be ignored"],
    );
    let p = patched(dir.path(), "autzen-bmx-2010.las", "count14_less.las", |b| {
        b[247..255].copy_from_slice(&800u64.to_le_bytes())
    });
    expect_err(&p, &["announces 800 points", "holds 829"]);
    // LAS 1.4 legacy and 64-bit counts that disagree.
    let p = patched(dir.path(), "autzen-bmx-2010.las", "count14_both.las", |b| {
        b[107..111].copy_from_slice(&829u32.to_le_bytes());
        b[247..255].copy_from_slice(&100u64.to_le_bytes())
    });
    expect_err(
        &p,
        &[
            "legacy point count 829",
            "64-bit count 100",
            "number of point records",
        ],
    );
    // The same counts agreeing are fine.
    let p = patched(dir.path(), "autzen-bmx-2010.las", "count14_same.las", |b| {
        b[107..111].copy_from_slice(&829u32.to_le_bytes())
    });
    assert_eq!(open_and_read(&p).unwrap(), 829);
    // A LASzip VLR whose chunk size is 0 (its u32 at byte 12 of the VLR's data, which follows
    // the 54-byte VLR header of user "laszip encoded"): read as variable-size chunks, the
    // table of fixed-size entries does not fit, and the message says why.
    let p = patched(dir.path(), "autzen_trim.laz", "chunk0.laz", |b| {
        let user = b.windows(14).position(|w| w == b"laszip encoded").unwrap();
        let at = user - 2 + 54 + 12;
        assert_eq!(
            u32::from_le_bytes(b[at..at + 4].try_into().unwrap()),
            50_000
        );
        b[at..at + 4].copy_from_slice(&0u32.to_le_bytes());
    });
    expect_err(&p, &["is cut short", "chunk size is 0", "variable-size"]);
    // LAZ count that leaves a whole fixed-size chunk of 50,000 out (autzen_trim: 3 chunks).
    let p = patched(dir.path(), "autzen_trim.laz", "count_less.laz", |b| {
        b[107..111].copy_from_slice(&90_000u32.to_le_bytes())
    });
    expect_err(
        &p,
        &["announces 90000 points", "3 chunks hold at least 100001"],
    );
    // A damaged byte inside a chunk whose size the chunk table gives is corruption, not a
    // cut-short file (the file is whole: its chunk table at the end was read).
    let p = patched(dir.path(), "autzen_trim.laz", "damaged.laz", |b| {
        b[51_031] = 0o126
    });
    let e = expect_err(
        &p,
        &["corrupt LAZ data in points 0..", "not a cut-short file"],
    );
    assert!(!matches!(e, IoError::Truncated { .. }), "{e}");
    // VLR count beyond the VLR area.
    let p = patched(dir.path(), "autzen_trim.laz", "vlrs.laz", |b| {
        b[100..104].copy_from_slice(&1000u32.to_le_bytes())
    });
    expect_err(&p, &["number of VLRs"]);
    // EVLR claiming 2^60 bytes.
    let p = patched(dir.path(), "autzen-bmx-2010.las", "evlr.las", |b| {
        let end = b.len() as u64;
        b[235..243].copy_from_slice(&end.to_le_bytes());
        b[243..247].copy_from_slice(&1u32.to_le_bytes());
        let mut e = vec![0u8; 60];
        e[2..17].copy_from_slice(b"LASF_Projection");
        e[18..20].copy_from_slice(&2112u16.to_le_bytes());
        e[20..28].copy_from_slice(&(1u64 << 60).to_le_bytes());
        b.extend_from_slice(&e);
    });
    expect_err(&p, &["EVLR"]);
}

#[test]
fn unsupported_versions_and_formats() {
    let dir = tempfile::tempdir().unwrap();
    let p = patched(dir.path(), "1.2-with-color.las", "v2.las", |b| b[24] = 2);
    expect_err(&p, &["LAS version 2.2"]);
    let p = patched(dir.path(), "1.2-with-color.las", "fmt.las", |b| b[104] = 42);
    expect_err(&p, &["point data format 42"]);
    // The byte as stored, not its low six bits (99 is 35 with a compression bit).
    let p = patched(dir.path(), "1.2-with-color.las", "fmt99.las", |b| {
        b[104] = 99
    });
    expect_err(&p, &["point data format byte 99", "compression bits 0x40"]);
    let p = patched(dir.path(), "1.2-with-color.las", "reclen.las", |b| {
        b[105..107].copy_from_slice(&20u16.to_le_bytes())
    });
    expect_err(&p, &["record length 20"]);
}

/// LAZ decoding speed against the `las` crate's own `read_all` + `points()` loop on the same
/// file. Run with `cargo test --release --test las -- --ignored --nocapture laz_speed`.
#[test]
#[ignore]
fn laz_speed() {
    let dir = tempfile::tempdir().unwrap();
    let n = 2_000_000;
    let mut c = Cloud::with_schema(
        &Schema {
            color: true,
            intensity: true,
            classification: true,
            gps_time: true,
            ..Default::default()
        },
        n,
    );
    let mut s = 12345u64;
    for i in 0..n {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let j = (s >> 33) as f64 / (1u64 << 31) as f64;
        c.xyz.push([
            500_000.0 + (i % 2000) as f64 * 0.05 + j,
            4_000_000.0 + (i / 2000) as f64 * 0.05,
            30.0 + 5.0 * j,
        ]);
        c.point_id.push(i as u64);
        c.color
            .as_mut()
            .unwrap()
            .push([(s >> 8) as u8, (s >> 16) as u8, (s >> 24) as u8]);
        c.intensity.as_mut().unwrap().push((s >> 40) as u16);
        c.classification.as_mut().unwrap().push((i % 7) as u8);
        c.gps_time.as_mut().unwrap().push(1e5 + i as f64 * 1e-5);
    }
    let path = dir.path().join("bench.laz");
    write_las(&path, &c, None, &LasWriteOptions::default()).unwrap();
    drop(c);
    let size = std::fs::metadata(&path).unwrap().len();

    let best = |f: &dyn Fn() -> f64| (0..3).map(|_| f()).fold(f64::INFINITY, f64::min);
    let ours = best(&|| {
        let t = std::time::Instant::now();
        let mut r = LasReader::open(&path).unwrap();
        let mut buf = Cloud::default();
        let mut k = 0;
        while r.read_chunk(&mut buf, 1 << 18).unwrap() > 0 {
            k += buf.len();
        }
        assert_eq!(k, n);
        t.elapsed().as_secs_f64()
    });
    let theirs = best(&|| {
        let t = std::time::Instant::now();
        let mut r = las::Reader::from_path(&path).unwrap();
        let pd = r.read_all().unwrap();
        let mut sum = 0.0;
        for p in pd.points() {
            sum += p.unwrap().x;
        }
        assert!(sum > 0.0);
        t.elapsed().as_secs_f64()
    });
    println!(
        "LAZ {n} points ({:.1} MB): citydiff LasReader {:.3} s ({:.1} Mpts/s), las crate points() {:.3} s ({:.1} Mpts/s), ratio {:.2}",
        size as f64 / 1e6,
        ours,
        n as f64 / ours / 1e6,
        theirs,
        n as f64 / theirs / 1e6,
        ours / theirs
    );
    assert!(
        ours < 1.5 * theirs,
        "LAZ decoding slower than 1.5x the las crate"
    );
}

/// A layer size in a LAS 1.4 chunk that exceeds the chunk (the fuzzer's multi-GB allocation)
/// is refused from the chunk table, before the decoder sizes a buffer from it.
#[test]
fn oversized_laz_layer_is_refused_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let name = "test_data_77050_627760_LA93_IGN69.laz";
    let p = patched(dir.path(), name, "layer.laz", |b| {
        let offset_to_points = u32::from_le_bytes(b[96..100].try_into().unwrap()) as usize;
        let record_len = u16::from_le_bytes(b[105..107].try_into().unwrap()) as usize;
        // chunk table offset (8), first raw point, point count (4), then the Z layer size
        // (the second u32 of Point14's nine).
        let at = offset_to_points + 8 + record_len + 4 + 4;
        b[at..at + 4].copy_from_slice(&0xF000_0000u32.to_le_bytes());
    });
    expect_err(&p, &["LAZ layer sizes", "chunk 0", "layers announce"]);
    // The untouched file reads in full.
    assert_eq!(open_and_read(&fixture(name)).unwrap(), 56_035);
}
