//! PCD reader: generated clouds round-tripped through a test-only PCD encoder in all three
//! encodings (ascii, binary, binary_compressed with LZF), PCL's packed colours, organized
//! clouds with NaN points, and bad inputs.

use std::path::{Path, PathBuf};

use citydiff::cloud::{Cloud, ScalarType};
use citydiff::io::pcd::PcdReader;
use citydiff::io::{self, IoError, Location, PointReader, ReadOptions};

// ---------------------------------------------------------------------------------------
// A test-only PCD encoder.
// ---------------------------------------------------------------------------------------

#[derive(Clone, Copy, PartialEq, Debug)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

/// One PCD field: name, SIZE, TYPE, COUNT.
#[derive(Clone, Copy)]
struct F(&'static str, usize, char, usize);

struct Pcd {
    fields: Vec<F>,
    /// One value per field element per point; packed colours as their `u32` bits.
    rows: Vec<Vec<f64>>,
    width: usize,
    height: usize,
    viewpoint: &'static str,
    /// Write ascii `rgb` floats as float text (old PCL) instead of integers.
    rgb_as_float_text: bool,
}

impl Pcd {
    fn new(fields: Vec<F>, rows: Vec<Vec<f64>>) -> Self {
        let n = rows.len();
        Pcd {
            fields,
            rows,
            width: n,
            height: 1,
            viewpoint: "0 0 0 1 0 0 0",
            rgb_as_float_text: false,
        }
    }

    fn values_per_point(&self) -> usize {
        self.fields.iter().map(|f| f.3).sum()
    }

    fn header(&self, data: Data) -> String {
        let join =
            |f: &dyn Fn(&F) -> String| self.fields.iter().map(f).collect::<Vec<_>>().join(" ");
        format!(
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {}\nHEIGHT {}\nVIEWPOINT {}\nPOINTS {}\nDATA {}\n",
            join(&|f| f.0.to_string()),
            join(&|f| f.1.to_string()),
            join(&|f| f.2.to_string()),
            join(&|f| f.3.to_string()),
            self.width,
            self.height,
            self.viewpoint,
            self.rows.len(),
            match data {
                Data::Ascii => "ascii",
                Data::Binary => "binary",
                Data::Compressed => "binary_compressed",
            }
        )
    }

    fn packed(f: &F) -> bool {
        (f.0 == "rgb" || f.0 == "rgba") && f.2 == 'F'
    }

    fn bytes_of(f: &F, v: f64) -> Vec<u8> {
        if Self::packed(f) {
            return f32::from_bits(v as u32).to_le_bytes().to_vec();
        }
        match (f.2, f.1) {
            ('F', 4) => (v as f32).to_le_bytes().to_vec(),
            ('F', 8) => v.to_le_bytes().to_vec(),
            ('U', 1) => (v as u8).to_le_bytes().to_vec(),
            ('U', 2) => (v as u16).to_le_bytes().to_vec(),
            ('U', 4) => (v as u32).to_le_bytes().to_vec(),
            ('U', 8) => (v as u64).to_le_bytes().to_vec(),
            ('I', 1) => (v as i8).to_le_bytes().to_vec(),
            ('I', 2) => (v as i16).to_le_bytes().to_vec(),
            ('I', 4) => (v as i32).to_le_bytes().to_vec(),
            ('I', 8) => (v as i64).to_le_bytes().to_vec(),
            other => panic!("test encoder: {other:?}"),
        }
    }

    fn text_of(&self, f: &F, v: f64) -> String {
        if Self::packed(f) {
            return if self.rgb_as_float_text {
                format!("{:e}", f32::from_bits(v as u32))
            } else {
                format!("{}", v as u32)
            };
        }
        match f.2 {
            'F' if f.1 == 4 => format!("{}", v as f32),
            'F' => format!("{v}"),
            _ => format!("{}", v as i64),
        }
    }

    /// The element index ranges of each field within a row.
    fn spans(&self) -> Vec<(F, usize)> {
        let mut at = 0;
        self.fields
            .iter()
            .map(|f| {
                let s = (*f, at);
                at += f.3;
                s
            })
            .collect()
    }

    fn encode(&self, data: Data) -> Vec<u8> {
        let mut out = self.header(data).into_bytes();
        let vpp = self.values_per_point();
        match data {
            Data::Ascii => {
                for r in &self.rows {
                    assert_eq!(r.len(), vpp);
                    let mut toks = Vec::new();
                    for (f, at) in self.spans() {
                        for k in 0..f.3 {
                            toks.push(self.text_of(&f, r[at + k]));
                        }
                    }
                    out.extend_from_slice(toks.join(" ").as_bytes());
                    out.push(b'\n');
                }
            }
            Data::Binary => {
                for r in &self.rows {
                    for (f, at) in self.spans() {
                        for k in 0..f.3 {
                            out.extend(Self::bytes_of(&f, r[at + k]));
                        }
                    }
                }
            }
            Data::Compressed => {
                // Column-major: all values of field 0, then field 1, ...
                let mut raw = Vec::new();
                for (f, at) in self.spans() {
                    for r in &self.rows {
                        for k in 0..f.3 {
                            raw.extend(Self::bytes_of(&f, r[at + k]));
                        }
                    }
                }
                let comp = if raw.is_empty() {
                    Vec::new()
                } else {
                    lzf::compress(&raw).expect("compressible test data")
                };
                out.extend((comp.len() as u32).to_le_bytes());
                out.extend((raw.len() as u32).to_le_bytes());
                out.extend(comp);
            }
        }
        out
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn read_direct(path: &Path, chunk_points: usize) -> (PcdReader, Cloud) {
    let mut r = PcdReader::open(path).unwrap_or_else(|e| panic!("{e}"));
    let mut all = Cloud::with_schema(&r.info().schema, 0);
    let mut chunk = Cloud::default();
    loop {
        let k = r
            .read_chunk(&mut chunk, chunk_points)
            .unwrap_or_else(|e| panic!("{e}"));
        if k == 0 {
            break;
        }
        assert_eq!(k, chunk.len());
        assert!(chunk.is_consistent());
        all.append(&chunk);
    }
    (r, all)
}

fn read_err(path: &Path) -> IoError {
    match io::read_all(path, &ReadOptions::default()) {
        Ok(_) => panic!("{} should fail", path.display()),
        Err(e) => e,
    }
}

fn rgb_bits(r: u8, g: u8, b: u8, a: u8) -> f64 {
    (((a as u32) << 24) | ((r as u32) << 16) | ((g as u32) << 8) | b as u32) as f64
}

/// A PointXYZRGBNormal-like cloud with extras: intensity, curvature, a label, a COUNT 3 field.
fn rich(n: usize) -> Pcd {
    let fields = vec![
        F("x", 4, 'F', 1),
        F("y", 4, 'F', 1),
        F("z", 4, 'F', 1),
        F("rgb", 4, 'F', 1),
        F("normal_x", 4, 'F', 1),
        F("normal_y", 4, 'F', 1),
        F("normal_z", 4, 'F', 1),
        F("intensity", 4, 'F', 1),
        F("curvature", 4, 'F', 1),
        F("label", 4, 'U', 1),
        F("hist", 2, 'I', 3),
        F("t", 8, 'F', 1),
    ];
    let rows = (0..n)
        .map(|i| {
            let f = i as f64;
            vec![
                (i % 100) as f64 * 0.5,
                (i / 100) as f64 * 0.25,
                2.0,
                // PCL writes alpha 255 into `rgb`: the float is then a NaN pattern.
                rgb_bits((i % 256) as u8, 10, 200, 255),
                0.0,
                0.0,
                1.0,
                (i % 50) as f64 + 0.4,
                0.125,
                (i % 7) as f64,
                -(i as f64 % 5.0),
                3.0,
                (i % 3) as f64,
                1e9 + f,
            ]
        })
        .collect();
    Pcd::new(fields, rows)
}

fn check_rich(c: &Cloud, n: usize) {
    assert_eq!(c.len(), n);
    let s = c.schema();
    assert!(s.color && s.normal && s.intensity && !s.track_len && !s.classification);
    let extra: Vec<(&str, ScalarType)> = s.extra.iter().map(|(n, t)| (n.as_str(), *t)).collect();
    assert_eq!(
        extra,
        vec![
            ("curvature", ScalarType::F32),
            ("label", ScalarType::U32),
            ("hist_0", ScalarType::I16),
            ("hist_1", ScalarType::I16),
            ("hist_2", ScalarType::I16),
            ("t", ScalarType::F64),
        ]
    );
    for i in 0..n {
        assert_eq!(
            c.xyz[i],
            [(i % 100) as f64 * 0.5, (i / 100) as f64 * 0.25, 2.0],
            "point {i}"
        );
        assert_eq!(c.point_id[i], i as u64);
        assert_eq!(c.color.as_ref().unwrap()[i], [(i % 256) as u8, 10, 200]);
        assert_eq!(c.normal.as_ref().unwrap()[i], [0.0, 0.0, 1.0]);
        assert_eq!(c.intensity.as_ref().unwrap()[i], (i % 50) as u16);
        assert_eq!(c.extra[0].values[i], 0.125);
        assert_eq!(c.extra[1].values[i], (i % 7) as f64);
        assert_eq!(c.extra[2].values[i], -(i as f64 % 5.0));
        assert_eq!(c.extra[3].values[i], 3.0);
        assert_eq!(c.extra[4].values[i], (i % 3) as f64);
        assert_eq!(c.extra[5].values[i], 1e9 + i as f64);
    }
}

#[test]
fn all_three_encodings_give_the_same_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let pcd = rich(2500);
    let mut clouds = Vec::new();
    for data in [Data::Ascii, Data::Binary, Data::Compressed] {
        let p = write(dir.path(), "r.pcd", &pcd.encode(data));
        for chunk in [1, 333, 100_000] {
            let (r, c) = read_direct(&p, chunk);
            assert_eq!(r.info().point_count, Some(2500));
            assert_eq!(r.dropped_points(), 0);
            check_rich(&c, 2500);
            clouds.push(c);
        }
        // Through io::open (and its finite check) too.
        let (info, c) = io::read_all(&p, &ReadOptions::default()).unwrap();
        assert_eq!(info.format, io::Format::Pcd);
        check_rich(&c, 2500);
    }
    assert!(clouds.windows(2).all(|w| w[0] == w[1]));
}

#[test]
fn packed_colour_variants() {
    let dir = tempfile::tempdir().unwrap();
    let xyz = |i: usize| vec![i as f64, 0.0, 0.0];
    let colours = [(255u8, 0u8, 0u8), (0, 255, 0), (1, 2, 3), (255, 255, 255)];
    for (field, alpha, float_text) in [
        (F("rgb", 4, 'F', 1), 0u8, false),
        (F("rgb", 4, 'F', 1), 0, true),
        (F("rgb", 4, 'F', 1), 255, false),
        (F("rgba", 4, 'U', 1), 255, false),
        (F("rgba", 4, 'F', 1), 128, false),
        (F("rgb", 4, 'I', 1), 0, false),
    ] {
        let rows = colours
            .iter()
            .enumerate()
            .map(|(i, &(r, g, b))| {
                let mut row = xyz(i);
                row.push(rgb_bits(r, g, b, alpha));
                row
            })
            .collect();
        let mut pcd = Pcd::new(
            vec![
                F("x", 4, 'F', 1),
                F("y", 4, 'F', 1),
                F("z", 4, 'F', 1),
                field,
            ],
            rows,
        );
        pcd.rgb_as_float_text = float_text;
        for data in [Data::Ascii, Data::Binary] {
            let p = write(dir.path(), "c.pcd", &pcd.encode(data));
            let (_, c) = read_direct(&p, 10);
            let got: Vec<(u8, u8, u8)> = c
                .color
                .unwrap()
                .iter()
                .map(|c| (c[0], c[1], c[2]))
                .collect();
            assert_eq!(
                got, colours,
                "{} {} alpha {alpha} {data:?}",
                field.0, field.2
            );
        }
    }
}

#[test]
fn organized_cloud_drops_nan_points() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (40usize, 30usize);
    let mut rows = Vec::new();
    let mut kept = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let invalid = (u * 7 + v * 3) % 5 == 0;
            let z = if invalid {
                f64::NAN
            } else {
                1.0 + (u + v) as f64 * 0.01
            };
            // Invalid pixels have all three coordinates NaN, as PCL writes them.
            let p = if invalid {
                [f64::NAN; 3]
            } else {
                [u as f64 * 0.1, v as f64 * 0.1, z]
            };
            rows.push(vec![p[0], p[1], p[2], rgb_bits(u as u8, v as u8, 0, 255)]);
            if !invalid {
                kept.push((p, [u as u8, v as u8, 0]));
            }
        }
    }
    let dropped = w * h - kept.len();
    assert!(dropped > 100);
    let mut pcd = Pcd::new(
        vec![
            F("x", 4, 'F', 1),
            F("y", 4, 'F', 1),
            F("z", 4, 'F', 1),
            F("rgb", 4, 'F', 1),
        ],
        rows,
    );
    pcd.width = w;
    pcd.height = h;
    for data in [Data::Ascii, Data::Binary, Data::Compressed] {
        let p = write(dir.path(), "o.pcd", &pcd.encode(data));
        // Chunks are filled to the requested size although NaN points are skipped.
        let mut r = PcdReader::open(&p).unwrap();
        assert!(
            r.info().encoding.contains("organized 40x30"),
            "{}",
            r.info().encoding
        );
        assert_eq!(r.dimensions(), (40, 30));
        let mut chunk = Cloud::default();
        assert_eq!(r.read_chunk(&mut chunk, 100).unwrap(), 100);
        let (r, c) = read_direct(&p, 64);
        assert_eq!(r.dropped_points(), dropped as u64);
        assert_eq!(c.len(), kept.len());
        for (i, (p, col)) in kept.iter().enumerate() {
            assert_eq!(c.xyz[i], p.map(|v| v as f32 as f64));
            assert_eq!(c.color.as_ref().unwrap()[i], *col);
            assert_eq!(c.point_id[i], i as u64);
        }
        // io::open's finite check does not see them.
        let (_, c) = io::read_all(&p, &ReadOptions::default()).unwrap();
        assert_eq!(c.len(), kept.len());
    }
}

#[test]
fn infinite_coordinates_are_refused_by_open() {
    let dir = tempfile::tempdir().unwrap();
    let rows = vec![vec![0.0, 0.0, 0.0], vec![f64::INFINITY, 0.0, 0.0]];
    let pcd = Pcd::new(
        vec![F("x", 4, 'F', 1), F("y", 4, 'F', 1), F("z", 4, 'F', 1)],
        rows,
    );
    let p = write(dir.path(), "inf.pcd", &pcd.encode(Data::Binary));
    let e = read_err(&p);
    assert!(matches!(e, IoError::NonFinite { index: 1, .. }), "{e}");
}

/// NaN marks an invalid pixel of an organized cloud only: in an unorganized one (`HEIGHT 1`)
/// a point with one NaN coordinate is refused by its index, not dropped.
#[test]
fn nan_coordinates_of_an_unorganized_cloud_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rows = vec![
        vec![1.0, 2.0, 3.0],
        vec![4.0, f64::NAN, 6.0],
        vec![7.0, 8.0, 9.0],
    ];
    let pcd = Pcd::new(
        vec![F("x", 4, 'F', 1), F("y", 4, 'F', 1), F("z", 4, 'F', 1)],
        rows,
    );
    for data in [Data::Ascii, Data::Binary, Data::Compressed] {
        let p = write(dir.path(), "nan.pcd", &pcd.encode(data));
        let e = read_err(&p);
        assert!(
            matches!(e, IoError::NonFinite { index: 1, .. }),
            "{data:?}: {e}"
        );
        assert!(e.to_string().contains("nan.pcd"), "{e}");
    }
}

#[test]
fn viewpoint_is_reported_not_applied_and_padding_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let rows = vec![
        vec![1.0, 2.0, 3.0, 99.0, 7.0],
        vec![4.0, 5.0, 6.0, 99.0, 8.0],
    ];
    let mut pcd = Pcd::new(
        vec![
            F("x", 8, 'F', 1),
            F("y", 8, 'F', 1),
            F("z", 8, 'F', 1),
            F("_", 4, 'F', 1),
            F("classification", 1, 'U', 1),
        ],
        rows,
    );
    pcd.viewpoint = "10 20 30 0.5 0 0 0.5";
    let p = write(dir.path(), "v.pcd", &pcd.encode(Data::Binary));
    let (r, c) = read_direct(&p, 10);
    assert_eq!(r.viewpoint(), [10.0, 20.0, 30.0, 0.5, 0.0, 0.0, 0.5]);
    assert!(
        r.info().encoding.contains("not applied"),
        "{}",
        r.info().encoding
    );
    assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(c.classification.as_deref(), Some(&[7u8, 8][..]));
    assert!(c.extra.is_empty());
}

#[test]
fn empty_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let pcd = Pcd::new(
        vec![F("x", 4, 'F', 1), F("y", 4, 'F', 1), F("z", 4, 'F', 1)],
        vec![],
    );
    for data in [Data::Ascii, Data::Binary, Data::Compressed] {
        let p = write(dir.path(), "e.pcd", &pcd.encode(data));
        let (r, c) = read_direct(&p, 10);
        assert_eq!(r.info().point_count, Some(0));
        assert!(c.is_empty());
    }
}

#[test]
fn bad_inputs_give_errors_that_name_the_place() {
    let dir = tempfile::tempdir().unwrap();
    let pcd = rich(500);
    let comp = pcd.encode(Data::Compressed);
    let bin = pcd.encode(Data::Binary);
    let ascii = pcd.encode(Data::Ascii);
    let hdr_len = pcd.header(Data::Compressed).len();
    let path_of = |name: &str, b: &[u8]| write(dir.path(), name, b);

    // Truncated compressed block: refused at open against the file size.
    let e = read_err(&path_of("tc.pcd", &comp[..comp.len() - 100]));
    assert!(
        matches!(e, IoError::Truncated { .. }) && e.to_string().contains("tc.pcd"),
        "{e}"
    );
    // Cut inside the two size words.
    let e = read_err(&path_of("tc2.pcd", &comp[..hdr_len + 5]));
    assert!(
        matches!(
            e,
            IoError::Truncated {
                at: Location::Byte(_),
                ..
            }
        ),
        "{e}"
    );

    // Sizes that lie: the uncompressed size differs from POINTS x point step.
    let mut lie = comp.clone();
    let u = u32::from_le_bytes(lie[hdr_len + 4..hdr_len + 8].try_into().unwrap());
    lie[hdr_len + 4..hdr_len + 8].copy_from_slice(&(u + 4).to_le_bytes());
    let e = read_err(&path_of("lie.pcd", &lie));
    assert!(
        matches!(
            e,
            IoError::Parse {
                at: Location::Byte(_),
                ..
            }
        ),
        "{e}"
    );
    // A tiny compressed size that cannot hold the data.
    let mut lie = comp.clone();
    lie[hdr_len..hdr_len + 4].copy_from_slice(&3u32.to_le_bytes());
    let e = read_err(&path_of("lie2.pcd", &lie));
    assert!(e.to_string().contains("cannot hold"), "{e}");
    // Corrupt LZF data: an error at read, never a panic.
    let mut bad = comp.clone();
    for b in &mut bad[hdr_len + 8..hdr_len + 40] {
        *b = 0xff;
    }
    let e = read_err(&path_of("lzf.pcd", &bad));
    assert!(e.to_string().contains("lzf.pcd"), "{e}");

    // POINTS larger than the binary data.
    let liar = String::from_utf8_lossy(&bin)
        .replacen("POINTS 500", "POINTS 5000000000", 1)
        .replacen("WIDTH 500", "WIDTH 5000000000", 1);
    let e = read_err(&path_of("points.pcd", liar.as_bytes()));
    assert!(
        matches!(e, IoError::Truncated { .. }) && e.to_string().contains("(line 10)"),
        "{e:?}"
    );
    // WIDTH x HEIGHT differs from POINTS.
    let wh = String::from_utf8_lossy(&bin).replacen("HEIGHT 1", "HEIGHT 2", 1);
    let e = read_err(&path_of("wh.pcd", wh.as_bytes()));
    assert!(e.to_string().contains("WIDTH"), "{e}");
    // Truncated binary data.
    let e = read_err(&path_of("tb.pcd", &bin[..bin.len() - 1]));
    assert!(e.to_string().contains("tb.pcd"), "{e}");
    // Truncated ascii data names the line.
    let e = read_err(&path_of("ta.pcd", &ascii[..ascii.len() - 30]));
    assert!(
        matches!(
            e,
            IoError::Parse {
                at: Location::Line(511),
                ..
            }
        ),
        "{e:?}"
    );
    let e = read_err(&path_of("ta2.pcd", &ascii[..ascii.len() - 1000]));
    assert!(
        matches!(e, IoError::Parse { .. } | IoError::Truncated { .. }),
        "{e:?}"
    );

    // Wrong magic, empty file, unknown type, SIZE/TYPE mismatch, non-UTF-8 header.
    let e = read_err(&path_of("m.pcd", b"\x89PNG\r\n\x1a\nrest"));
    assert!(matches!(e, IoError::BadMagic { .. }), "{e}");
    let e = read_err(&path_of("m2.pcd", b"hello world\n"));
    assert!(matches!(e, IoError::BadMagic { .. }), "{e}");
    let e = read_err(&path_of("empty.pcd", b""));
    assert!(matches!(e, IoError::Empty { .. }), "{e}");
    let t = String::from_utf8_lossy(&bin).replacen("TYPE F F F", "TYPE F Q F", 1);
    let e = read_err(&path_of("type.pcd", t.as_bytes()));
    assert!(
        e.to_string().contains("\"Q\"") && e.to_string().contains("line 5"),
        "{e}"
    );
    let t = String::from_utf8_lossy(&bin).replacen("SIZE 4 4 4", "SIZE 4 3 4", 1);
    let e = read_err(&path_of("size.pcd", t.as_bytes()));
    assert!(e.to_string().contains("line 4"), "{e}");
    let mut nonutf = bin.clone();
    let at = bin.windows(6).position(|w| w == b"FIELDS").unwrap() + 8;
    nonutf[at] = 0xfe;
    let e = read_err(&path_of("utf.pcd", &nonutf));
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
    // No DATA line.
    let e = read_err(&path_of(
        "nodata.pcd",
        pcd.header(Data::Binary)
            .replace("DATA binary\n", "")
            .as_bytes(),
    ));
    assert!(matches!(e, IoError::Truncated { .. }), "{e}");
    // Missing z.
    let t = Pcd::new(
        vec![F("x", 4, 'F', 1), F("y", 4, 'F', 1)],
        vec![vec![0.0, 0.0]],
    );
    let e = read_err(&path_of("noz.pcd", &t.encode(Data::Binary)));
    assert!(e.to_string().contains("no field z"), "{e}");
    // Bad ascii value.
    let t = Pcd::new(
        vec![F("x", 4, 'F', 1), F("y", 4, 'F', 1), F("z", 4, 'F', 1)],
        vec![vec![0.0, 0.0, 0.0]],
    );
    let mut text = t.encode(Data::Ascii);
    text.truncate(text.len() - 2);
    text.extend_from_slice(b"zz\n");
    let e = read_err(&path_of("val.pcd", &text));
    assert!(
        matches!(
            e,
            IoError::Parse {
                at: Location::Line(12),
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn separate_colour_fields() {
    let dir = tempfile::tempdir().unwrap();
    let pcd = Pcd::new(
        vec![
            F("x", 4, 'F', 1),
            F("y", 4, 'F', 1),
            F("z", 4, 'F', 1),
            F("r", 1, 'U', 1),
            F("g", 1, 'U', 1),
            F("b", 1, 'U', 1),
        ],
        vec![vec![0.0, 0.0, 0.0, 9.0, 8.0, 7.0]],
    );
    let p = write(dir.path(), "rgb.pcd", &pcd.encode(Data::Binary));
    let (_, c) = read_direct(&p, 10);
    assert_eq!(c.color.unwrap(), vec![[9, 8, 7]]);
    assert!(c.extra.is_empty());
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
    let mut rng = Lcg(11);
    let pcd = rich(30);
    let seeds: Vec<Vec<u8>> = [Data::Ascii, Data::Binary, Data::Compressed]
        .iter()
        .map(|&d| pcd.encode(d))
        .collect();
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
        let p = write(dir.path(), "m.pcd", &b);
        let ok = io::read_all(&p, &ReadOptions::default()).is_ok();
        outcomes[ok as usize] += 1;
    }
    assert!(outcomes[0] > 100 && outcomes[1] > 10, "{outcomes:?}");
}
