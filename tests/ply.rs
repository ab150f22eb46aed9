//! PLY reader and writer: hand-written files in all three encodings, round trips through the
//! writer, the change-result layout byte for byte, and bad inputs.

use std::path::{Path, PathBuf};

use citydiff::cloud::{Cloud, ScalarField, ScalarType, Schema};
use citydiff::crs::Crs;
use citydiff::io::ply::{
    crs_comment, default_properties, write_ply, PlyProperty, PlyReader, PlySource, PlyWriter,
};
use citydiff::io::{self, IoError, Location, PointReader, ReadOptions};

// ---------------------------------------------------------------------------------------
// A tiny test-only PLY encoder: header text by hand, values from f64 rows.
// ---------------------------------------------------------------------------------------

#[derive(Clone, Copy, PartialEq)]
enum Enc {
    Ascii,
    Le,
    Be,
}

impl Enc {
    fn name(self) -> &'static str {
        match self {
            Enc::Ascii => "ascii",
            Enc::Le => "binary_little_endian",
            Enc::Be => "binary_big_endian",
        }
    }
}

/// Encodes `v` as PLY type `ty` (any spelling) in `enc`.
fn put(out: &mut Vec<u8>, ty: &str, v: f64, enc: Enc) {
    if enc == Enc::Ascii {
        if !out.is_empty() && *out.last().unwrap() != b'\n' {
            out.push(b' ');
        }
        let s = match ty {
            "float" | "float32" => format!("{}", v as f32),
            "double" | "float64" => format!("{v}"),
            _ => format!("{}", v as i64),
        };
        out.extend_from_slice(s.as_bytes());
        return;
    }
    macro_rules! b {
        ($t:ty) => {{
            let x = v as $t;
            if enc == Enc::Le {
                out.extend_from_slice(&x.to_le_bytes())
            } else {
                out.extend_from_slice(&x.to_be_bytes())
            }
        }};
    }
    match ty {
        "char" | "int8" => b!(i8),
        "uchar" | "uint8" => b!(u8),
        "short" | "int16" => b!(i16),
        "ushort" | "uint16" => b!(u16),
        "int" | "int32" => b!(i32),
        "uint" | "uint32" => b!(u32),
        "float" | "float32" => b!(f32),
        "double" | "float64" => b!(f64),
        other => panic!("test encoder: type {other}"),
    }
}

/// A face element: `n` triangles with `list uchar int vertex_indices`.
fn faces(out: &mut Vec<u8>, n: usize, enc: Enc) {
    for i in 0..n {
        put(out, "uchar", 3.0, enc);
        for k in 0..3 {
            put(out, "int", (i + k) as f64, enc);
        }
        if enc == Enc::Ascii {
            out.push(b'\n');
        }
    }
}

/// Builds a PLY file: `props` (type, name) of the vertex element, `rows` of values, and
/// optional face elements before and after the vertices.
fn ply(
    enc: Enc,
    props: &[(&str, &str)],
    rows: &[Vec<f64>],
    faces_before: usize,
    faces_after: usize,
) -> Vec<u8> {
    let mut h = format!(
        "ply\nformat {} 1.0\ncomment written by the test\nobj_info test 1\n",
        enc.name()
    );
    let face_decl =
        |n: usize| format!("element face {n}\nproperty list uchar int vertex_indices\n");
    if faces_before > 0 {
        h.push_str(&face_decl(faces_before));
    }
    h.push_str(&format!("element vertex {}\n", rows.len()));
    for (ty, name) in props {
        h.push_str(&format!("property {ty} {name}\n"));
    }
    if faces_after > 0 {
        h.push_str(&face_decl(faces_after));
    }
    h.push_str("end_header\n");
    let mut out = h.into_bytes();
    let mut body = Vec::new();
    faces(&mut body, faces_before, enc);
    for r in rows {
        assert_eq!(r.len(), props.len());
        for ((ty, _), v) in props.iter().zip(r) {
            put(&mut body, ty, *v, enc);
        }
        if enc == Enc::Ascii {
            body.push(b'\n');
        }
    }
    faces(&mut body, faces_after, enc);
    out.extend_from_slice(&body);
    out
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn read_direct(path: &Path) -> (io::CloudInfo, Cloud) {
    let mut r = PlyReader::open(path).unwrap_or_else(|e| panic!("{e}"));
    let info = r.info().clone();
    let mut all = Cloud::with_schema(&info.schema, 0);
    let mut chunk = Cloud::default();
    // A small chunk size exercises the chunking.
    while r
        .read_chunk(&mut chunk, 7)
        .unwrap_or_else(|e| panic!("{e}"))
        > 0
    {
        assert!(chunk.is_consistent());
        all.append(&chunk);
    }
    (info, all)
}

fn open_err(path: &Path) -> IoError {
    match io::read_all(path, &ReadOptions::default()) {
        Ok(_) => panic!("{} should fail", path.display()),
        Err(e) => e,
    }
}

const BASIC: &[(&str, &str)] = &[
    ("float", "x"),
    ("float", "y"),
    ("float", "z"),
    ("uchar", "red"),
    ("uchar", "green"),
    ("uchar", "blue"),
    ("float", "nx"),
    ("float", "ny"),
    ("float", "nz"),
    ("uint", "track_len"),
    ("float", "error"),
];

fn basic_rows(n: usize) -> Vec<Vec<f64>> {
    (0..n)
        .map(|i| {
            let f = i as f64;
            vec![
                f * 0.5,
                -f * 0.25,
                100.0 + f,
                (i % 256) as f64,
                ((i * 7) % 256) as f64,
                ((i * 13) % 256) as f64,
                0.0,
                0.6,
                0.8,
                (i % 9) as f64 + 2.0,
                f * 0.125,
            ]
        })
        .collect()
}

fn check_basic(c: &Cloud, n: usize) {
    assert_eq!(c.len(), n);
    let s = c.schema();
    assert!(s.color && s.normal && s.track_len && !s.intensity);
    assert_eq!(s.extra, vec![("error".to_string(), ScalarType::F32)]);
    for i in 0..n {
        let f = i as f64;
        assert_eq!(c.xyz[i], [f * 0.5, -f * 0.25, 100.0 + f], "point {i}");
        assert_eq!(c.point_id[i], i as u64);
        assert_eq!(
            c.color.as_ref().unwrap()[i],
            [
                (i % 256) as u8,
                ((i * 7) % 256) as u8,
                ((i * 13) % 256) as u8
            ]
        );
        assert_eq!(c.normal.as_ref().unwrap()[i], [0.0, 0.6, 0.8]);
        assert_eq!(c.track_len.as_ref().unwrap()[i], (i % 9) as u32 + 2);
        assert_eq!(c.extra[0].values[i], f * 0.125);
    }
}

#[test]
fn all_three_encodings_with_faces_give_the_same_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let rows = basic_rows(300);
    let mut clouds = Vec::new();
    for enc in [Enc::Ascii, Enc::Le, Enc::Be] {
        for (before, after) in [(0, 0), (5, 0), (0, 4), (3, 2)] {
            let p = write(dir.path(), "a.ply", &ply(enc, BASIC, &rows, before, after));
            let (info, c) = read_direct(&p);
            assert_eq!(info.point_count, Some(300));
            assert_eq!(info.encoding, format!("{} 1.0", enc.name()));
            check_basic(&c, 300);
            clouds.push(c);
        }
    }
    assert!(clouds.windows(2).all(|w| w[0] == w[1]));
}

#[test]
fn comments_and_obj_info_are_kept() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "a.ply",
        &ply(Enc::Le, BASIC, &basic_rows(2), 0, 0),
    );
    let r = PlyReader::open(&p).unwrap();
    assert_eq!(r.comments(), ["written by the test"]);
    assert_eq!(r.obj_info(), ["test 1"]);
    assert!(r.info().crs.is_none());
}

#[test]
fn property_order_does_not_matter() {
    let dir = tempfile::tempdir().unwrap();
    let rows = basic_rows(50);
    let reference = read_direct(&write(
        dir.path(),
        "r.ply",
        &ply(Enc::Le, BASIC, &rows, 0, 0),
    ))
    .1;
    // Deterministic shuffles of the property order (rotations and reversals).
    let n = BASIC.len();
    for s in 1..n {
        for rev in [false, true] {
            // n = 11 is prime, so i -> (i * s + 3) mod n is a permutation for every s.
            let mut order: Vec<usize> = (0..n).map(|i| (i * s + 3) % n).collect();
            let mut sorted = order.clone();
            sorted.sort_unstable();
            assert_eq!(sorted, (0..n).collect::<Vec<_>>());
            if rev {
                order.reverse();
            }
            let props: Vec<(&str, &str)> = order.iter().map(|&i| BASIC[i]).collect();
            let shuffled: Vec<Vec<f64>> = rows
                .iter()
                .map(|r| order.iter().map(|&i| r[i]).collect())
                .collect();
            for enc in [Enc::Ascii, Enc::Be, Enc::Le] {
                let c = read_direct(&write(
                    dir.path(),
                    "s.ply",
                    &ply(enc, &props, &shuffled, 0, 0),
                ))
                .1;
                assert_eq!(c, reference, "order {order:?}");
            }
        }
    }
}

#[test]
fn every_scalar_type_is_read_and_extras_keep_their_type() {
    let dir = tempfile::tempdir().unwrap();
    let types = [
        ("char", ScalarType::I8, -100.0),
        ("uchar", ScalarType::U8, 250.0),
        ("short", ScalarType::I16, -30000.0),
        ("ushort", ScalarType::U16, 65000.0),
        ("int", ScalarType::I32, -2_000_000_000.0),
        ("uint", ScalarType::U32, 4_000_000_000.0),
        ("float", ScalarType::F32, 0.25),
        ("double", ScalarType::F64, 1e-300),
        ("int8", ScalarType::I8, -1.0),
        ("uint8", ScalarType::U8, 1.0),
        ("int16", ScalarType::I16, -2.0),
        ("uint16", ScalarType::U16, 2.0),
        ("int32", ScalarType::I32, -3.0),
        ("uint32", ScalarType::U32, 3.0),
        ("float32", ScalarType::F32, -0.5),
        ("float64", ScalarType::F64, 123456789.125),
    ];
    let names: Vec<String> = (0..types.len())
        .map(|i| format!("s{i}_{}", types[i].0))
        .collect();
    let mut props: Vec<(&str, &str)> = vec![("double", "x"), ("float64", "y"), ("float32", "z")];
    props.extend(types.iter().zip(&names).map(|(t, n)| (t.0, n.as_str())));
    let mut row = vec![1.5, 2.5, 3.5];
    row.extend(types.iter().map(|t| t.2));
    for enc in [Enc::Ascii, Enc::Le, Enc::Be] {
        let p = write(
            dir.path(),
            "t.ply",
            &ply(enc, &props, &[row.clone(), row.clone()], 0, 0),
        );
        let (info, c) = read_direct(&p);
        let expect: Vec<(String, ScalarType)> = names
            .iter()
            .cloned()
            .zip(types.iter().map(|t| t.1))
            .collect();
        assert_eq!(info.schema.extra, expect);
        assert_eq!(c.xyz[1], [1.5, 2.5, 3.5]);
        for (f, t) in c.extra.iter().zip(&types) {
            let want = if t.1 == ScalarType::F32 {
                t.2 as f32 as f64
            } else {
                t.2
            };
            // ascii doubles go through Rust's shortest round-trip formatting: exact.
            assert_eq!(f.values, vec![want, want], "{}", f.name);
        }
    }
}

#[test]
fn colour_names_and_scalings() {
    let dir = tempfile::tempdir().unwrap();
    type Case<'a> = (Vec<(&'a str, &'a str)>, Vec<f64>, [u8; 3]);
    let cases: Vec<Case> = vec![
        (
            vec![("uchar", "r"), ("uchar", "g"), ("uchar", "b")],
            vec![1.0, 2.0, 3.0],
            [1, 2, 3],
        ),
        (
            vec![("ushort", "red"), ("ushort", "green"), ("ushort", "blue")],
            vec![65535.0, 256.0, 255.0],
            [255, 1, 0],
        ),
        (
            vec![
                ("float", "diffuse_red"),
                ("float", "diffuse_green"),
                ("float", "diffuse_blue"),
            ],
            vec![1.0, 0.5, 0.0],
            [255, 128, 0],
        ),
    ];
    for (cprops, vals, want) in cases {
        let mut props = vec![("float", "x"), ("float", "y"), ("float", "z")];
        props.extend(cprops);
        let mut row = vec![0.0, 0.0, 0.0];
        row.extend(vals);
        for enc in [Enc::Ascii, Enc::Le] {
            let c = read_direct(&write(
                dir.path(),
                "c.ply",
                &ply(enc, &props, &[row.clone()], 0, 0),
            ))
            .1;
            assert_eq!(c.color.as_ref().unwrap()[0], want);
            assert!(c.extra.is_empty());
        }
    }
}

#[test]
fn named_columns_and_point_ids() {
    let dir = tempfile::tempdir().unwrap();
    let props = [
        ("double", "x"),
        ("double", "y"),
        ("double", "z"),
        ("float", "scalar_intensity"),
        ("ushort", "num_observations"),
        ("uchar", "class"),
        ("double", "gps_time"),
        ("uint", "point_id"),
        ("float", "normal_x"),
        ("float", "normal_y"),
        ("float", "normal_z"),
    ];
    let row = |i: f64| {
        vec![
            i,
            i,
            i,
            1000.4,
            3.0,
            6.0,
            1e9 + i,
            1000.0 + i,
            1.0,
            0.0,
            0.0,
        ]
    };
    let p = write(
        dir.path(),
        "n.ply",
        &ply(Enc::Le, &props, &[row(0.0), row(1.0)], 0, 0),
    );
    let c = read_direct(&p).1;
    assert_eq!(c.intensity.as_deref(), Some(&[1000u16, 1000][..]));
    assert_eq!(c.track_len.as_deref(), Some(&[3u32, 3][..]));
    assert_eq!(c.classification.as_deref(), Some(&[6u8, 6][..]));
    assert_eq!(c.gps_time.as_deref(), Some(&[1e9, 1e9 + 1.0][..]));
    assert_eq!(c.point_id, vec![1000, 1001]);
    assert_eq!(c.normal.as_ref().unwrap()[1], [1.0, 0.0, 0.0]);
    assert!(c.extra.is_empty());
    assert!(citydiff::io::ply::has_point_id(&p).unwrap());
    // A float point_id is an extra, and ids are vertex indices.
    let props = [
        ("float", "x"),
        ("float", "y"),
        ("float", "z"),
        ("float", "point_id"),
    ];
    let p = write(
        dir.path(),
        "f.ply",
        &ply(Enc::Le, &props, &[vec![0.0, 0.0, 0.0, 9.0]], 0, 0),
    );
    let c = read_direct(&p).1;
    assert_eq!(c.point_id, vec![0]);
    assert_eq!(c.extra_field("point_id").unwrap().values, vec![9.0]);
    assert!(!citydiff::io::ply::has_point_id(&p).unwrap());
}

/// A compound CRS keeps its vertical component through the writer's comment and the reader
/// (its z unit may be another than x and y's), and an unknown plain code is kept as a code.
#[test]
fn compound_crs_comments_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let crs = citydiff::crs::Crs::parse("EPSG:2991+6360").unwrap();
    let comment = citydiff::io::ply::crs_comment(&crs).unwrap();
    assert_eq!(comment, "crs EPSG:2991+6360");
    let props = [("float", "x"), ("float", "y"), ("float", "z")];
    let body = ply(Enc::Ascii, &props, &[vec![1.0, 2.0, 3.0]], 0, 0);
    let text = String::from_utf8(body).unwrap();
    for (line, vertical) in [("EPSG:2991+6360", Some(6360)), ("EPSG:2991", None)] {
        let with = text.replacen("end_header", &format!("comment crs {line}\nend_header"), 1);
        let p = write(dir.path(), "c.ply", with.as_bytes());
        let got = read_direct(&p).0.crs.unwrap();
        assert_eq!(got.epsg, Some(2991), "{line}");
        assert_eq!(got.vertical_epsg, vertical, "{line}");
        if vertical.is_some() {
            assert!(
                (got.vertical_unit_m - 1200.0 / 3937.0).abs() < 1e-12,
                "{line}"
            );
        }
    }
    // A vertical code the EPSG table lacks: the writer records the horizontal code only, and
    // a comment naming one still reads, as its horizontal code (as before the compound form).
    let mut partly_known = crs.clone();
    partly_known.vertical_epsg = Some(99_999);
    assert_eq!(
        citydiff::io::ply::crs_comment(&partly_known).unwrap(),
        "crs EPSG:2991"
    );
    let with = text.replacen("end_header", "comment crs EPSG:2991+99999\nend_header", 1);
    let p = write(dir.path(), "u.ply", with.as_bytes());
    let got = read_direct(&p).0.crs.unwrap();
    assert_eq!((got.epsg, got.vertical_epsg), (Some(2991), None));
}

/// A track length decides the stable subset, so one that no `u32` holds (negative, too large,
/// NaN) is refused with the vertex and its place, in every encoding, instead of clamped.
#[test]
fn track_lengths_out_of_range_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let props = [
        ("float", "x"),
        ("float", "y"),
        ("float", "z"),
        ("int", "track_length"),
    ];
    for enc in [Enc::Ascii, Enc::Le, Enc::Be] {
        let rows = [vec![1.0, 2.0, 3.0, 5.0], vec![4.0, 5.0, 6.0, -7.0]];
        let p = write(dir.path(), "t.ply", &ply(enc, &props, &rows, 0, 0));
        let e = open_err(&p).to_string();
        assert!(
            e.contains("track length -7 out of range") && e.contains("vertex 1"),
            "{}: {e}",
            enc.name()
        );
        assert!(e.contains("t.ply"), "{e}");
        let place = if enc == Enc::Ascii { "line" } else { "byte" };
        assert!(e.contains(place), "{}: {e}", enc.name());
    }
    let props = [
        ("float", "x"),
        ("float", "y"),
        ("float", "z"),
        ("double", "track_len"),
    ];
    for (bad, shown) in [
        (1e10, "10000000000 "),
        (f64::NAN, "NaN "),
        (1e300, "1e300 "),
    ] {
        let rows = [vec![1.0, 2.0, 3.0, bad]];
        let p = write(dir.path(), "f.ply", &ply(Enc::Le, &props, &rows, 0, 0));
        let e = open_err(&p).to_string();
        assert!(e.contains("out of range 0..=4294967295"), "{bad}: {e}");
        // A huge value is shown in exponent form, not as 301 digits.
        assert!(e.contains(&format!("track length {shown}")), "{bad}: {e}");
    }
    // Whole numbers as floats are rounded, as before.
    let p = write(
        dir.path(),
        "ok.ply",
        &ply(Enc::Le, &props, &[vec![1.0, 2.0, 3.0, 6.6]], 0, 0),
    );
    assert_eq!(read_direct(&p).1.track_len.as_deref(), Some(&[7u32][..]));
}

#[test]
fn crs_comments_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = ply(Enc::Le, BASIC, &basic_rows(1), 0, 0);
    let text = String::from_utf8_lossy(&bytes[..60]).to_string();
    assert!(text.starts_with("ply\nformat binary_little_endian 1.0\n"));
    let at = "ply\nformat binary_little_endian 1.0\n".len();
    let mut with_epsg = bytes.clone();
    with_epsg.splice(at..at, b"comment crs EPSG:32633\n".iter().copied());
    let p = write(dir.path(), "e.ply", &with_epsg);
    assert_eq!(
        PlyReader::open(&p)
            .unwrap()
            .info()
            .crs
            .as_ref()
            .unwrap()
            .epsg,
        Some(32633)
    );
    let wkt = "PROJCS[\"RGF93 / Lambert-93\",GEOGCS[\"RGF93\"]]";
    bytes.splice(at..at, format!("comment crs {wkt}\n").bytes());
    let p = write(dir.path(), "w.ply", &bytes);
    let crs = PlyReader::open(&p).unwrap().info().crs.clone().unwrap();
    assert_eq!((crs.epsg, crs.wkt.as_deref()), (None, Some(wkt)));
}

// ---------------------------------------------------------------------------------------
// Writer.
// ---------------------------------------------------------------------------------------

fn full_cloud(n: usize) -> Cloud {
    let schema = Schema {
        color: true,
        normal: true,
        track_len: true,
        track_images: false,
        intensity: true,
        classification: true,
        gps_time: true,
        extra: vec![
            ("error".into(), ScalarType::F32),
            ("region".into(), ScalarType::I32),
            ("flag".into(), ScalarType::U8),
            ("t".into(), ScalarType::F64),
        ],
    };
    let mut c = Cloud::with_schema(&schema, n);
    for i in 0..n {
        let f = i as f64;
        c.xyz
            .push([500_000.0 + f * 0.001, 4_000_000.0 - f * 0.003, 12.345 + f]);
        c.point_id.push(10 * i as u64 + 7);
        c.color
            .as_mut()
            .unwrap()
            .push([i as u8, (i * 3) as u8, 255 - i as u8]);
        c.normal.as_mut().unwrap().push([0.6, 0.0, -0.8]);
        c.track_len.as_mut().unwrap().push(i as u32 % 17);
        c.intensity.as_mut().unwrap().push((i * 251) as u16);
        c.classification.as_mut().unwrap().push((i % 20) as u8);
        c.gps_time.as_mut().unwrap().push(3e8 + f / 7.0);
        c.extra[0].values.push((f / 3.0) as f32 as f64);
        c.extra[1].values.push(-(i as f64) * 1000.0);
        c.extra[2].values.push((i % 2) as f64);
        c.extra[3].values.push(f.sqrt());
    }
    c
}

#[test]
fn writer_round_trip_keeps_every_column() {
    let dir = tempfile::tempdir().unwrap();
    let c = full_cloud(1000);
    let p = dir.path().join("w.ply");
    let crs = Crs::from_epsg(2154);
    let comments = vec!["citydiff test".to_string(), crs_comment(&crs).unwrap()];
    write_ply(&p, &c, &default_properties(&c.schema()), &comments).unwrap();
    let (info, back) = read_direct(&p);
    assert_eq!(info.crs.unwrap().epsg, Some(2154));
    assert_eq!(back, c);
    // Through io::open as well.
    let (_, back) = io::read_all(&p, &ReadOptions::default()).unwrap();
    assert_eq!(back, c);
    // No temporary file is left behind.
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(left.len(), 1);
}

#[test]
fn streaming_writer_patches_the_count() {
    let dir = tempfile::tempdir().unwrap();
    let c = full_cloud(500);
    let p = dir.path().join("s.ply");
    let props = default_properties(&c.schema());
    let mut w = PlyWriter::create(&p, &props, &["crs EPSG:4326".to_string()]).unwrap();
    let mut chunk = Cloud::default();
    let mut expect = Cloud::with_schema(&c.schema(), 0);
    for start in (0..500).step_by(64) {
        chunk.reset_to(&c.schema());
        for i in start..(start + 64).min(500) {
            chunk.push_from(&c, i);
        }
        w.write_chunk(&chunk).unwrap();
        expect.append(&chunk);
    }
    w.write_chunk(&Cloud::with_schema(&c.schema(), 0)).unwrap();
    assert!(!p.exists(), "the output appears only on finish");
    assert_eq!(w.finish().unwrap(), 500);
    let bytes = std::fs::read(&p).unwrap();
    let head = String::from_utf8_lossy(&bytes[..200]).to_string();
    assert!(
        head.contains("\nelement vertex 00000000000000000500\n"),
        "{head}"
    );
    let (info, back) = read_direct(&p);
    assert_eq!(info.point_count, Some(500));
    assert_eq!(back, expect);
    assert_eq!(back, c);

    // A writer dropped without finish leaves nothing behind.
    let q = dir.path().join("dropped.ply");
    let mut w = PlyWriter::create(&q, &props, &[]).unwrap();
    w.write_chunk(&c).unwrap();
    drop(w);
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["s.ply".to_string()]);
}

/// The public change-result format, exactly.
fn change_props() -> Vec<PlyProperty> {
    use PlySource as S;
    use ScalarType as T;
    vec![
        PlyProperty::new("x", T::F64, S::X),
        PlyProperty::new("y", T::F64, S::Y),
        PlyProperty::new("z", T::F64, S::Z),
        PlyProperty::new("epoch", T::U8, S::Extra("epoch".into())),
        PlyProperty::new("point_id", T::U32, S::PointId),
        PlyProperty::new("change", T::U8, S::Extra("change".into())),
        PlyProperty::new("response", T::F32, S::Extra("response".into())),
        PlyProperty::new("region", T::I32, S::Extra("region".into())),
        PlyProperty::new("red", T::U8, S::Red),
        PlyProperty::new("green", T::U8, S::Green),
        PlyProperty::new("blue", T::U8, S::Blue),
    ]
}

fn change_cloud() -> Cloud {
    let schema = Schema {
        color: true,
        extra: vec![
            ("epoch".into(), ScalarType::U8),
            ("change".into(), ScalarType::U8),
            ("response".into(), ScalarType::F32),
            ("region".into(), ScalarType::I32),
        ],
        ..Default::default()
    };
    let mut c = Cloud::with_schema(&schema, 2);
    c.xyz = vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
    c.point_id = vec![17, 4_000_000_000];
    c.color = Some(vec![[255, 0, 0], [0, 0, 255]]);
    c.extra[0].values = vec![0.0, 1.0];
    c.extra[1].values = vec![1.0, 2.0];
    c.extra[2].values = vec![2.5, -0.75];
    c.extra[3].values = vec![-1.0, 42.0];
    c
}

#[test]
fn change_result_layout_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("changes.ply");
    let c = change_cloud();
    write_ply(&p, &c, &change_props(), &["crs EPSG:32633".into()]).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let header = "ply\n\
format binary_little_endian 1.0\n\
comment crs EPSG:32633\n\
element vertex 2\n\
property double x\n\
property double y\n\
property double z\n\
property uchar epoch\n\
property uint point_id\n\
property uchar change\n\
property float response\n\
property int region\n\
property uchar red\n\
property uchar green\n\
property uchar blue\n\
end_header\n";
    assert_eq!(&bytes[..header.len()], header.as_bytes());
    let rs = 3 * 8 + 1 + 4 + 1 + 4 + 4 + 3;
    assert_eq!(bytes.len(), header.len() + 2 * rs);
    // The second record, byte for byte.
    let mut rec = Vec::new();
    for v in [4.0f64, 5.0, 6.0] {
        rec.extend_from_slice(&v.to_le_bytes());
    }
    rec.push(1);
    rec.extend_from_slice(&4_000_000_000u32.to_le_bytes());
    rec.push(2);
    rec.extend_from_slice(&(-0.75f32).to_le_bytes());
    rec.extend_from_slice(&42i32.to_le_bytes());
    rec.extend_from_slice(&[0, 0, 255]);
    assert_eq!(&bytes[header.len() + rs..], &rec[..]);
    // And it reads back: the extras with their types, the ids into point_id.
    let (info, back) = read_direct(&p);
    assert_eq!(info.schema.extra, c.schema().extra);
    assert_eq!(back, c);
}

#[test]
fn writer_refuses_missing_columns_and_values_out_of_range() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.ply");
    let mut c = Cloud::default();
    c.push_xyz([0.0; 3], 1 << 40);
    let e = write_ply(&p, &c, &default_properties(&c.schema()), &[]).unwrap_err();
    assert!(e.to_string().contains("point_id"), "{e}");
    let props = vec![PlyProperty::new("red", ScalarType::U8, PlySource::Red)];
    let e = write_ply(&p, &c, &props, &[]).unwrap_err();
    assert!(e.to_string().contains("no column"), "{e}");
    c.point_id[0] = 0;
    c.extra.push(ScalarField {
        name: "v".into(),
        ty: ScalarType::U8,
        values: vec![300.0],
    });
    let e = write_ply(&p, &c, &default_properties(&c.schema()), &[]).unwrap_err();
    assert!(e.to_string().contains("300"), "{e}");
    let mut props = default_properties(&c.schema());
    props.push(props[0].clone());
    assert!(write_ply(&p, &c, &props, &[]).is_err());
    assert!(!p.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn wkt_crs_round_trips_through_the_writer() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("wkt.ply");
    let mut crs = Crs::from_epsg(0);
    crs.epsg = None;
    crs.wkt = Some("LOCAL_CS[\"site grid\",\n  UNIT[\"metre\",1]]".into());
    let mut c = Cloud::default();
    c.push_xyz([1.0, 2.0, 3.0], 0);
    write_ply(
        &p,
        &c,
        &default_properties(&c.schema()),
        &[crs_comment(&crs).unwrap()],
    )
    .unwrap();
    let got = PlyReader::open(&p).unwrap().info().crs.clone().unwrap();
    assert_eq!(
        got.wkt.as_deref(),
        Some("LOCAL_CS[\"site grid\", UNIT[\"metre\",1]]")
    );
}

// ---------------------------------------------------------------------------------------
// Bad inputs.
// ---------------------------------------------------------------------------------------

#[test]
fn bad_inputs_give_errors_that_name_the_place() {
    let dir = tempfile::tempdir().unwrap();
    let good = ply(Enc::Le, BASIC, &basic_rows(10), 2, 1);
    let path_of = |name: &str, bytes: &[u8]| write(dir.path(), name, bytes);

    // Empty file.
    let e = open_err(&path_of("empty.ply", b""));
    assert!(matches!(e, IoError::Empty { .. }), "{e}");

    // Wrong magic.
    let e = open_err(&path_of("magic.ply", b"PLY\nformat ascii 1.0\n"));
    assert!(matches!(e, IoError::BadMagic { .. }), "{e}");
    assert!(e.to_string().contains("magic.ply"));

    // Truncated binary data: the count no longer fits the file.
    let e = open_err(&path_of("trunc.ply", &good[..good.len() - 30]));
    assert!(e.to_string().contains("trunc.ply"), "{e}");
    // Cut inside the face list before the vertices.
    let hdr_len = find(&good, b"end_header\n") + 11;
    let e = open_err(&path_of("trunc2.ply", &good[..hdr_len + 10]));
    assert!(e.to_string().contains("trunc2.ply"), "{e}");

    // Truncated ascii: a missing line is reported by line number.
    let ascii = ply(Enc::Ascii, BASIC, &basic_rows(40), 0, 0);
    let cut = ascii.len()
        - 2
        - ascii[..ascii.len() - 1]
            .iter()
            .rev()
            .position(|&b| b == b'\n')
            .unwrap();
    let e = open_err(&path_of("trunc.ascii.ply", &ascii[..cut + 1]));
    match &e {
        IoError::Truncated {
            at: Location::Line(l),
            ..
        } => assert_eq!(*l, 17 + 40),
        other => panic!("{other}"),
    }

    // A count that lies, far beyond the file size: refused before any allocation.
    let liar = String::from_utf8_lossy(&good).replacen(
        "element vertex 10",
        "element vertex 999999999999999",
        1,
    );
    let e = open_err(&path_of("liar.ply", liar.as_bytes()));
    assert!(e.to_string().contains("999999999999999"), "{e}");
    assert!(
        matches!(e, IoError::Truncated { .. }) && e.to_string().contains("(line 7)"),
        "{e:?}"
    );

    // Unknown property type names the type and the line.
    let unk =
        String::from_utf8_lossy(&good).replacen("property float nx", "property float16 nx", 1);
    let e = open_err(&path_of("type.ply", unk.as_bytes()));
    let msg = e.to_string();
    assert!(
        msg.contains("\"float16\"") && msg.contains("line 14"),
        "{msg}"
    );

    // A non-UTF-8 header line.
    let mut nonutf = good.clone();
    let at = find(&nonutf, b"comment") + 8;
    nonutf[at] = 0xff;
    let e = open_err(&path_of("utf.ply", &nonutf));
    assert!(
        matches!(
            e,
            IoError::Parse {
                at: Location::Line(3),
                ..
            }
        ),
        "{e:?}"
    );

    // No end_header.
    let e = open_err(&path_of(
        "noend.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n",
    ));
    assert!(matches!(e, IoError::Truncated { .. }), "{e}");

    // Missing coordinates, list on vertex.
    let e = open_err(&path_of(
        "noz.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
    ));
    assert!(e.to_string().contains("no property z"), "{e}");
    let e = open_err(&path_of(
        "list.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty list uchar float w\nend_header\n1 2 3 0\n",
    ));
    assert!(matches!(e, IoError::Unsupported { .. }), "{e}");

    // Ascii value errors name the line.
    let mut bad_ascii = ply(Enc::Ascii, BASIC, &basic_rows(5), 0, 0);
    let at = find(&bad_ascii, b"end_header\n") + 11;
    bad_ascii.splice(at..at, b"1 2 3 300 0 0 0 0 1 4 0.5\n".iter().copied());
    let e = open_err(&path_of("val.ply", &bad_ascii));
    let msg = e.to_string();
    assert!(msg.contains("line 18") && msg.contains("red"), "{msg}");
    let mut short = ply(Enc::Ascii, BASIC, &basic_rows(5), 0, 0);
    let at = find(&short, b"end_header\n") + 11;
    short.splice(at..at, b"1 2 3\n".iter().copied());
    let e = open_err(&path_of("short.ply", &short));
    assert!(e.to_string().contains("line 18"), "{e}");

    // Negative point_id, binary: the byte offset.
    let props = [
        ("float", "x"),
        ("float", "y"),
        ("float", "z"),
        ("int", "point_id"),
    ];
    let neg = ply(
        Enc::Le,
        &props,
        &[vec![0.0, 0.0, 0.0, 1.0], vec![0.0, 0.0, 0.0, -5.0]],
        0,
        0,
    );
    let hdr = find(&neg, b"end_header\n") + 11;
    let e = open_err(&path_of("neg.ply", &neg));
    match &e {
        IoError::Parse {
            at: Location::Byte(b),
            ..
        } => assert_eq!(*b as usize, hdr + 16 + 12),
        other => panic!("{other:?}"),
    }

    // NaN coordinates are refused by io::open's check, naming the point.
    let mut rows = basic_rows(5);
    rows[3][1] = f64::NAN;
    for enc in [Enc::Le, Enc::Ascii] {
        let e = open_err(&path_of("nan.ply", &ply(enc, BASIC, &rows, 0, 0)));
        assert!(matches!(e, IoError::NonFinite { index: 3, .. }), "{e}");
    }
}

fn find(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len()).position(|w| w == needle).unwrap()
}

#[test]
fn zero_vertices_is_an_empty_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "z.ply", &ply(Enc::Le, BASIC, &[], 0, 3));
    let (info, c) = read_direct(&p);
    assert_eq!(info.point_count, Some(0));
    assert!(c.is_empty());
}

// ---------------------------------------------------------------------------------------
// Speed (run with `cargo test --release --test ply -- --ignored --nocapture`).
// ---------------------------------------------------------------------------------------

#[test]
#[ignore]
fn speed_binary_le() {
    let n = 5_000_000usize;
    let dir = tempfile::tempdir().unwrap();
    for xyz_ty in [ScalarType::F64, ScalarType::F32] {
        let schema = Schema {
            color: true,
            track_len: true,
            ..Default::default()
        };
        let mut c = Cloud::with_schema(&schema, n);
        for i in 0..n {
            let f = i as f64;
            c.xyz.push([f * 0.01, f * 0.02, (i % 1000) as f64]);
            c.point_id.push(i as u64);
            c.color.as_mut().unwrap().push([i as u8, (i >> 8) as u8, 7]);
            c.track_len.as_mut().unwrap().push((i % 30) as u32);
        }
        let mut props = default_properties(&schema);
        props.retain(|p| p.source != PlySource::PointId);
        for p in props.iter_mut().take(3) {
            p.ty = xyz_ty;
        }
        let p = dir.path().join("speed.ply");
        write_ply(&p, &c, &props, &[]).unwrap();
        let mut best = f64::MAX;
        for _ in 0..3 {
            let t = std::time::Instant::now();
            let mut r = PlyReader::open(&p).unwrap();
            let mut chunk = Cloud::default();
            let mut total = 0;
            loop {
                let k = r.read_chunk(&mut chunk, io::DEFAULT_CHUNK_POINTS).unwrap();
                if k == 0 {
                    break;
                }
                total += k;
            }
            assert_eq!(total, n);
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!(
            "binary LE PLY, {xyz_ty:?} xyz + rgb + track: {n} points in {best:.3} s = {:.1} M points/s",
            n as f64 / best / 1e6
        );
    }
}

#[test]
fn ascii_without_final_newline_and_odd_spacing() {
    let dir = tempfile::tempdir().unwrap();
    let text = b"ply\r\nformat ascii 1.0\r\ncomment crs EPSG\xc3\xa9\r\nelement vertex 2\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\nend_header\r\n  1 2\t3 \r\n\r\n4 5 6";
    let p = write(dir.path(), "nl.ply", text);
    let (info, c) = read_direct(&p);
    assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    // A non-ASCII crs comment is kept as WKT text, not a panic.
    assert_eq!(info.crs.unwrap().wkt.as_deref(), Some("EPSG\u{e9}"));
}

/// A tiny deterministic generator for the mutation test.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 33
    }
}

#[test]
fn mutated_files_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Lcg(7);
    let mut seeds = Vec::new();
    for enc in [Enc::Ascii, Enc::Le, Enc::Be] {
        seeds.push(ply(enc, BASIC, &basic_rows(20), 2, 1));
    }
    let mut outcomes = [0usize; 2];
    for i in 0..1500 {
        let mut b = seeds[i % seeds.len()].clone();
        for _ in 0..(1 + rng.next() % 4) {
            let at = (rng.next() as usize) % b.len();
            match rng.next() % 4 {
                0 => b[at] = rng.next() as u8,
                1 => b.truncate(at.max(1)),
                2 => b[at] = b"0123456789 \n-."[(rng.next() % 14) as usize],
                _ => b.insert(at, b"9x\n"[(rng.next() % 3) as usize]),
            }
        }
        let p = write(dir.path(), "m.ply", &b);
        let ok = io::read_all(&p, &ReadOptions::default()).is_ok();
        outcomes[ok as usize] += 1;
    }
    assert!(outcomes[0] > 100 && outcomes[1] > 10, "{outcomes:?}");
}

/// Header lines with words their keyword does not take, malformed text instances of an element
/// stored before the vertices, and a header whose faces alone overrun the file are refused,
/// naming the line and what is wrong.
#[test]
fn header_junk_and_bad_elements_before_the_vertices_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ascii = String::from_utf8(ply(Enc::Ascii, BASIC, &basic_rows(4), 2, 0)).unwrap();
    let path = write(dir.path(), "good.ply", ascii.as_bytes());
    assert_eq!(read_direct(&path).1.len(), 4);
    let err = |name: &str, text: &str| {
        let e = open_err(&write(dir.path(), name, text.as_bytes()));
        let msg = e.to_string();
        assert!(msg.contains(name), "{msg}");
        msg
    };
    for (from, to, line) in [
        ("format ascii 1.0", "format ascii 1.0 extra", 2),
        ("element vertex 4", "element vertex 4 4", 7),
        ("property float x", "property float x y", 8),
        ("end_header", "end_header junk", 19),
    ] {
        let msg = err("junk.ply", &ascii.replacen(from, to, 1));
        assert!(
            msg.contains(&format!("line {line}")) && msg.contains("at the end of the"),
            "{to}: {msg}"
        );
    }
    // The faces stored before the vertices: each line must be a count and that many indices.
    let body_at = ascii.find("end_header\n").unwrap() + "end_header\n".len();
    let (head, body) = ascii.split_at(body_at);
    let first_face = body.lines().next().unwrap().to_string();
    for bad in ["3 0 1", "3 0 1 2 7", "3 0 x 2", "-1"] {
        let text = format!("{head}{}", body.replacen(&first_face, bad, 1));
        let msg = err("faces.ply", &text);
        assert!(
            msg.contains("line 20") && msg.contains("element face (line 5)"),
            "{bad}: {msg}"
        );
    }
    // A face count that overruns the file is blamed on the faces, not on the vertices alone.
    let liar = ascii.replacen("element face 2", "element face 99999999", 1);
    let msg = err("liar.ply", &liar);
    assert!(
        msg.contains("after 99999999 instances of element face (line 5)")
            && msg.contains("announces 4 vertices"),
        "{msg}"
    );
}

/// The elements stored after the vertices (a mesh's faces) are checked once the vertices are
/// read: a file cut short in them, a malformed text face, or bytes after the last face are
/// refused, where the points alone would have read as a whole cloud.
#[test]
fn elements_after_the_vertices_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let rows = basic_rows(6);
    for enc in [Enc::Ascii, Enc::Le, Enc::Be] {
        let name = enc.name();
        let good = ply(enc, BASIC, &rows, 0, 3);
        let path = write(dir.path(), &format!("{name}.ply"), &good);
        assert_eq!(read_direct(&path).1.len(), 6, "{name}");

        // Cut inside the last face: the vertices are whole, the faces are not.
        let cut = if enc == Enc::Ascii { 6 } else { 5 };
        let p = write(
            dir.path(),
            &format!("cut-{name}.ply"),
            &good[..good.len() - cut],
        );
        let e = open_err(&p);
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("cut-{name}.ply")) && msg.contains("face"),
            "{name}: {msg}"
        );
        assert!(
            matches!(e, IoError::Truncated { .. } | IoError::Parse { .. }),
            "{e}"
        );

        // More data after the last face.
        let mut long = good.clone();
        long.extend_from_slice(b"3 7 8 9 \n junk junk junk\n");
        let e = open_err(&write(dir.path(), &format!("long-{name}.ply"), &long));
        let msg = e.to_string();
        assert!(
            msg.contains("and 3 instances of element face (line") && msg.contains("more"),
            "{name}: {msg}"
        );
    }
    // A text face with an index missing, after the vertices: named by its line.
    let ascii = String::from_utf8(ply(Enc::Ascii, BASIC, &rows, 0, 3)).unwrap();
    let last_face = ascii.lines().last().unwrap().to_string();
    let bad = ascii.replacen(&last_face, "3 0 1", 1);
    let msg = open_err(&write(dir.path(), "bad-face.ply", bad.as_bytes())).to_string();
    let line = ascii.lines().count();
    assert!(
        msg.contains(&format!("line {line}")) && msg.contains("element face"),
        "{msg}"
    );
}

/// An extra field named like a property the writer gives a standard column (a float
/// `point_id` scalar field, as CloudCompare saves one; a LAS extra-bytes field `x`) is written
/// under a name of its own, so the cloud converts instead of failing with a duplicate property.
#[test]
fn extras_named_like_standard_properties_are_renamed_on_write() {
    let dir = tempfile::tempdir().unwrap();
    let props = [
        ("float", "x"),
        ("float", "y"),
        ("float", "z"),
        ("float", "point_id"),
    ];
    let rows = [vec![1.0, 2.0, 3.0, 7.5], vec![4.0, 5.0, 6.0, 8.5]];
    let p = write(dir.path(), "cc.ply", &ply(Enc::Ascii, &props, &rows, 0, 0));
    let (_, mut cloud) = read_direct(&p);
    let names: Vec<&str> = cloud.extra.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["point_id"]);
    cloud.extra.push(ScalarField {
        name: "x".into(),
        ty: ScalarType::F32,
        values: vec![9.0, 10.0],
    });
    let out = dir.path().join("out.ply");
    let written = default_properties(&cloud.schema());
    let written_names: Vec<&str> = written.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(
        written_names,
        ["x", "y", "z", "point_id", "point_id_extra", "x_extra"]
    );
    write_ply(&out, &cloud, &written, &[]).unwrap();
    let (_, back) = read_direct(&out);
    assert_eq!(back.xyz, cloud.xyz);
    assert_eq!(
        back.extra_field("point_id_extra").map(|f| f.values.clone()),
        Some(vec![7.5, 8.5])
    );
    assert_eq!(
        back.extra_field("x_extra").map(|f| f.values.clone()),
        Some(vec![9.0, 10.0])
    );
    // Extras `red`, `green`, `blue` of a cloud without colour (LAS extra bytes of point
    // format 1) would read back as its colour; alone, `r` reads back as an extra and keeps
    // its name; `track` of -1 would be refused as a track length.
    let mut plain = Cloud::default();
    plain.push_xyz([1.0, 2.0, 3.0], 0);
    for (name, value) in [
        ("red", 300.0),
        ("green", 2.0),
        ("blue", 3.0),
        ("r", 4.0),
        ("track", -1.0),
    ] {
        plain.extra.push(ScalarField {
            name: name.into(),
            ty: ScalarType::I16,
            values: vec![value],
        });
    }
    let written = default_properties(&plain.schema());
    let written_names: Vec<&str> = written.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(
        written_names,
        [
            "x",
            "y",
            "z",
            "point_id",
            "red_extra",
            "green_extra",
            "blue_extra",
            "r",
            "track_extra"
        ]
    );
    let out = dir.path().join("plain.ply");
    write_ply(&out, &plain, &written, &[]).unwrap();
    let (_, back) = read_direct(&out);
    assert!(back.color.is_none() && back.track_len.is_none());
    let extras: Vec<(&str, f64)> = back
        .extra
        .iter()
        .map(|f| (f.name.as_str(), f.values[0]))
        .collect();
    assert_eq!(
        extras,
        [
            ("red_extra", 300.0),
            ("green_extra", 2.0),
            ("blue_extra", 3.0),
            ("r", 4.0),
            ("track_extra", -1.0)
        ]
    );
}
