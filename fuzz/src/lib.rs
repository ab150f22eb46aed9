//! Shared code of the citydiff fuzz targets (outside the main build; see `fuzz/README.md`).
//!
//! Every citydiff reader takes a path, so each target writes its input to a scratch file under
//! `/dev/shm` (one folder per fuzzer process) and opens that. The helpers here drain a reader
//! through `read_chunk` while checking the chunk contract, build the small COLMAP models the
//! COLMAP targets use as companions and seeds, and write each target's seed corpus when
//! `CITYDIFF_FUZZ_SEEDS` names a folder (see [`init`]; `tools/fuzz.sh` does this).

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use citydiff::cloud::Cloud;
use citydiff::io::colmap;
use citydiff::io::{PointReader, ReadOptions};
use citydiff::sfm::SfmModel;

/// Chunk sizes the drain cycles through, so chunk boundaries fall everywhere.
const CHUNKS: [usize; 4] = [1, 7, 64, 4096];
/// At most this many chunks are read from one input (the inputs are small: more is a hang).
const MAX_CHUNKS: usize = 1 << 20;

/// This process's scratch folder, `/dev/shm/citydiff-fuzz-<pid>` (or the temp dir).
pub fn scratch_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = Path::new("/dev/shm");
        let base = if base.is_dir() {
            base.to_path_buf()
        } else {
            std::env::temp_dir()
        };
        let dir = base.join(format!("citydiff-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch folder");
        dir
    })
}

/// Writes `data` to `scratch_dir()/name` and returns the path.
pub fn scratch_file(name: &str, data: &[u8]) -> PathBuf {
    let p = scratch_dir().join(name);
    std::fs::write(&p, data).expect("write scratch file");
    p
}

/// Reads `reader` to its end (or its first error) through `read_chunk`, checking the chunk
/// contract on every chunk: the count returned is the chunk's length, at most `max_points`,
/// every column as long as `xyz`, and the chunk has the columns of the announced schema.
/// Returns the chunks' points appended, or the error's message (formatted, so `Display`
/// runs too).
pub fn drain(reader: &mut dyn PointReader, seed: u8) -> Result<Cloud, String> {
    let schema = reader.info().schema.clone();
    let _ = format!("{:?}", reader.info());
    let mut all = Cloud::with_schema(&schema, 0);
    let mut buf = Cloud::default();
    for k in 0..MAX_CHUNKS {
        let max = CHUNKS[(k + seed as usize) % CHUNKS.len()];
        match reader.read_chunk(&mut buf, max) {
            Ok(0) => {
                assert!(
                    buf.is_empty(),
                    "read_chunk returned 0 but left {} points",
                    buf.len()
                );
                return Ok(all);
            }
            Ok(n) => {
                assert!(
                    n <= max,
                    "read_chunk returned {n} points for max_points {max}"
                );
                assert_eq!(
                    n,
                    buf.len(),
                    "read_chunk's count differs from the chunk's length"
                );
                assert!(buf.is_consistent(), "chunk columns have different lengths");
                assert_eq!(buf.schema(), schema, "chunk columns differ from the schema");
                all.append(&buf);
            }
            Err(e) => return Err(e.to_string()),
        }
    }
    panic!("reader still returns points after {MAX_CHUNKS} chunks");
}

/// Opens `path` through [`citydiff::io::open`] (format detection, finite check) and drains it.
pub fn drain_open(path: &Path, seed: u8) -> Result<Cloud, String> {
    let mut r = citydiff::io::open(path, &ReadOptions::default()).map_err(|e| e.to_string())?;
    drain(r.as_mut(), seed)
}

/// Reads `path` whole with [`citydiff::io::read_all`] (which sizes its cloud from the
/// header's point count, so a count the reader did not check shows up here).
pub fn whole(path: &Path) -> Result<Cloud, String> {
    citydiff::io::read_all(path, &ReadOptions::default())
        .map(|(_, c)| c)
        .map_err(|e| e.to_string())
}

/// Asserts two reads of one input gave the same points (coordinates compared bit for bit).
pub fn assert_same_points(a: &Cloud, b: &Cloud, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: point counts differ");
    let bits = |c: &Cloud| -> Vec<[u64; 3]> {
        c.xyz
            .iter()
            .map(|p| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])
            .collect()
    };
    assert!(bits(a) == bits(b), "{what}: coordinates differ");
    assert_eq!(a.point_id, b.point_id, "{what}: point ids differ");
    assert_eq!(a.color, b.color, "{what}: colours differ");
    assert_eq!(a.track_len, b.track_len, "{what}: track lengths differ");
}

// ---------------------------------------------------------------------------------------
// Seeds

/// Start-up of every target, called from its `init` block.
///
/// Lets the panics that citydiff itself catches on purpose pass quietly: readers run
/// third-party decoders that panic on corrupt input (the `laz` crate) inside
/// `io::catch_quiet`, which turns the panic into an input error. libFuzzer's hook would
/// abort on them; every other panic still aborts (and is a finding).
///
/// Then, when `CITYDIFF_FUZZ_SEEDS` is set, writes `seeds()` into that folder and exits, so
/// `tools/fuzz.sh` builds the seed corpus with the target binary itself
/// (`CITYDIFF_FUZZ_SEEDS=dir fuzz/target/<host>/release/T -runs=0`).
pub fn init(seeds: impl FnOnce() -> Vec<(String, Vec<u8>)>) {
    let abort_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !citydiff::io::panic_is_expected() {
            abort_hook(info);
        }
    }));
    let Some(dir) = std::env::var_os("CITYDIFF_FUZZ_SEEDS") else {
        return;
    };
    let dir = PathBuf::from(dir);
    std::fs::create_dir_all(&dir).expect("seed folder");
    let seeds = seeds();
    for (name, bytes) in &seeds {
        std::fs::write(dir.join(name), bytes).expect("write seed");
    }
    eprintln!("wrote {} seeds to {}", seeds.len(), dir.display());
    std::process::exit(0);
}

/// The three files of a COLMAP model, in the order the targets' selector byte picks them.
pub const COLMAP_BIN: [&str; 3] = ["cameras.bin", "images.bin", "points3D.bin"];
pub const COLMAP_TXT: [&str; 3] = ["cameras.txt", "images.txt", "points3D.txt"];

const LUND_BIN: [&[u8]; 3] = [
    include_bytes!("../../tests/fixtures/colmap-lund/bin/cameras.bin"),
    include_bytes!("../../tests/fixtures/colmap-lund/bin/images.bin"),
    include_bytes!("../../tests/fixtures/colmap-lund/bin/points3D.bin"),
];
const MAUPERTUIS_TXT: [&[u8]; 3] = [
    include_bytes!("../../tests/fixtures/colmap-maupertuis/cameras.txt"),
    include_bytes!("../../tests/fixtures/colmap-maupertuis/images.txt"),
    include_bytes!("../../tests/fixtures/colmap-maupertuis/points3D.txt"),
];

/// Cuts `model` to its first `images` images, each with its keypoints up to the
/// `triangulated`-th one that has a 3-D point, and the points seen in them (tracks cut to
/// match): a small model that is still consistent, so fuzzed inputs get past the cross-file
/// checks.
pub fn cut_model(model: &SfmModel, images: usize, triangulated: usize) -> SfmModel {
    let mut out = SfmModel::default();
    for img in model.images.values().take(images) {
        let mut img = img.clone();
        let end = img
            .points2d
            .iter()
            .enumerate()
            .filter(|(_, o)| o.point3d_id.is_some())
            .nth(triangulated.saturating_sub(1))
            .map_or(img.points2d.len(), |(k, _)| k + 1);
        img.points2d.truncate(end);
        if let Some(c) = model.cameras.get(&img.camera_id) {
            out.cameras.insert(c.id, c.clone());
        }
        out.images.insert(img.id, img);
    }
    for p in &model.points {
        let mut p = p.clone();
        p.track.retain(|t| {
            out.images.get(&t.image_id).is_some_and(|i| {
                i.points2d
                    .get(t.point2d_idx as usize)
                    .is_some_and(|o| o.point3d_id == Some(p.id))
            })
        });
        if !p.track.is_empty() {
            out.points.push(p);
        }
    }
    // Keypoints whose point was dropped name no point.
    let kept: std::collections::HashSet<u64> = out.points.iter().map(|p| p.id).collect();
    for img in out.images.values_mut() {
        for o in &mut img.points2d {
            if o.point3d_id.is_some_and(|id| !kept.contains(&id)) {
                o.point3d_id = None;
            }
        }
    }
    out
}

/// Reads a model embedded as three files, in binary or text.
fn embedded_model(files: [&[u8]; 3], binary: bool, tag: &str) -> SfmModel {
    let dir = scratch_dir().join(format!("fixture-{tag}"));
    std::fs::create_dir_all(&dir).expect("fixture folder");
    let names = if binary { COLMAP_BIN } else { COLMAP_TXT };
    for (name, bytes) in names.iter().zip(files) {
        std::fs::write(dir.join(name), bytes).expect("write fixture");
    }
    let model = if binary {
        colmap::read_model_binary(&dir)
    } else {
        colmap::read_model_text(&dir)
    };
    model.expect("embedded fixture reads")
}

/// The files of a small model cut from an embedded fixture, in the requested encoding.
fn small_model_files(model: &SfmModel, binary: bool, tag: &str) -> [Vec<u8>; 3] {
    let dir = scratch_dir().join(format!("small-{tag}"));
    if binary {
        colmap::write_model_binary(model, &dir).expect("write small model");
    } else {
        colmap::write_model_text(model, &dir).expect("write small model");
    }
    let names = if binary { COLMAP_BIN } else { COLMAP_TXT };
    names.map(|n| std::fs::read(dir.join(n)).expect("read small model"))
}

/// The companion files of the `colmap_bin` target: the Lund fixture cut to 3 images with 8
/// triangulated keypoints each.
pub fn lund_small_bin() -> &'static [Vec<u8>; 3] {
    static FILES: OnceLock<[Vec<u8>; 3]> = OnceLock::new();
    FILES.get_or_init(|| {
        let full = embedded_model(LUND_BIN, true, "lund");
        small_model_files(&cut_model(&full, 3, 8), true, "lund")
    })
}

/// The companion files of the `colmap_txt` target: the Maupertuis fixture cut to 3 images
/// with 8 triangulated keypoints each.
pub fn maupertuis_small_txt() -> &'static [Vec<u8>; 3] {
    static FILES: OnceLock<[Vec<u8>; 3]> = OnceLock::new();
    FILES.get_or_init(|| {
        let full = embedded_model(MAUPERTUIS_TXT, false, "maupertuis");
        small_model_files(&cut_model(&full, 3, 8), false, "maupertuis")
    })
}

/// Seeds of a COLMAP target: for each file, the selector byte and that file of the small
/// model, plus variants cut from other fixtures and encodings.
pub fn colmap_seeds(binary: bool) -> Vec<(String, Vec<u8>)> {
    let mut seeds = Vec::new();
    let mut add = |tag: &str, files: &[Vec<u8>; 3]| {
        for (k, f) in files.iter().enumerate() {
            let mut s = vec![k as u8];
            s.extend_from_slice(f);
            seeds.push((format!("{tag}-{k}"), s));
        }
    };
    let (lund, maup) = (
        embedded_model(LUND_BIN, true, "lund"),
        embedded_model(MAUPERTUIS_TXT, false, "maupertuis"),
    );
    if binary {
        add("lund", lund_small_bin());
        add(
            "lund-1img",
            &small_model_files(&cut_model(&lund, 1, 3), true, "s1"),
        );
        add(
            "maup",
            &small_model_files(&cut_model(&maup, 2, 5), true, "s2"),
        );
    } else {
        add("maup", maupertuis_small_txt());
        add(
            "maup-1img",
            &small_model_files(&cut_model(&maup, 1, 3), false, "s1"),
        );
        add(
            "lund",
            &small_model_files(&cut_model(&lund, 2, 5), false, "s2"),
        );
    }
    seeds
}

/// Small LAS and LAZ files: the first points of each LAS/LAZ fixture, written back both
/// uncompressed and compressed with the `las` crate (header, VLRs and point format kept).
pub fn las_seeds() -> Vec<(String, Vec<u8>)> {
    const FIXTURES: [(&str, &[u8]); 5] = [
        (
            "color12",
            include_bytes!("../../tests/fixtures/las/1.2-with-color.las"),
        ),
        (
            "autzen2010",
            include_bytes!("../../tests/fixtures/las/autzen-bmx-2010.las"),
        ),
        (
            "autzen2023",
            include_bytes!("../../tests/fixtures/las/autzen-bmx-2023.las"),
        ),
        (
            "autzen-trim",
            include_bytes!("../../tests/fixtures/las/autzen_trim.laz"),
        ),
        (
            "ign",
            include_bytes!("../../tests/fixtures/las/test_data_77050_627760_LA93_IGN69.laz"),
        ),
    ];
    let mut seeds = Vec::new();
    for (tag, bytes) in FIXTURES {
        let Ok(mut reader) = las::Reader::new(Cursor::new(bytes.to_vec())) else {
            eprintln!("seed {tag}: las crate cannot read it; skipped");
            continue;
        };
        let header = reader.header().clone();
        let Ok(points) = reader.read_points(12) else {
            continue;
        };
        for compress in [false, true] {
            let mut b = las::Builder::from(header.clone());
            b.point_format.is_compressed = compress;
            let built = b.into_header();
            let written = built.and_then(|h| {
                let mut w = las::Writer::new(Cursor::new(Vec::new()), h)?;
                w.write_points(&points)?;
                w.into_inner()
            });
            match written {
                Ok(c) => {
                    let ext = if compress { "laz" } else { "las" };
                    seeds.push((format!("{tag}.{ext}"), c.into_inner()));
                }
                Err(e) => eprintln!("seed {tag} (compress {compress}): {e}"),
            }
        }
    }
    seeds
}

/// Hand-written PLY files: ascii, binary little- and big-endian, common and extra
/// properties, a face list, a CRS comment.
pub fn ply_seeds() -> Vec<(String, Vec<u8>)> {
    let mut seeds = vec![
        (
            "ascii-rgb".to_string(),
            b"ply\nformat ascii 1.0\ncomment crs EPSG:32648\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n0 0 0 255 0 0\n1.5 2.5 -3 0 255 0\n1e3 2e-3 7 0 0 255\n"
                .to_vec(),
        ),
        (
            "ascii-face".to_string(),
            b"ply\nformat ascii 1.0\nobj_info made by hand\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty int track_length\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n1 2 3 0 0 1 4\n4 5 6 0 1 0 2\n3 0 1 1\n"
                .to_vec(),
        ),
    ];
    // binary_little_endian: float x y z, uchar r g b, float intensity, ushort extra; and a face.
    let mut le = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar r\nproperty uchar g\nproperty uchar b\nproperty float intensity\nproperty ushort quality\nelement face 1\nproperty list uchar uint vertex_indices\nend_header\n".to_vec();
    for i in 0..3u8 {
        for v in [f32::from(i), 2.0 * f32::from(i), -1.25] {
            le.extend_from_slice(&v.to_le_bytes());
        }
        le.extend_from_slice(&[i, 100, 200]);
        le.extend_from_slice(&(0.5f32 * f32::from(i)).to_le_bytes());
        le.extend_from_slice(&(1000u16 + u16::from(i)).to_le_bytes());
    }
    le.push(3);
    for i in 0..3u32 {
        le.extend_from_slice(&i.to_le_bytes());
    }
    seeds.push(("binary-le".into(), le));
    // binary_big_endian: double x y z, int point_id-like extra, char classification.
    let mut be = b"ply\nformat binary_big_endian 1.0\ncomment big endian seed\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uint64 point_id\nproperty uint8 classification\nproperty int16 weird\nend_header\n".to_vec();
    for i in 0..2u32 {
        for v in [500_000.25 + f64::from(i), 4_000_000.5, 12.0] {
            be.extend_from_slice(&v.to_be_bytes());
        }
        be.extend_from_slice(&u64::from(i + 10).to_be_bytes());
        be.push(6);
        be.extend_from_slice(&(-3i16).to_be_bytes());
    }
    seeds.push(("binary-be".into(), be));
    seeds
}

/// Hand-written PCD files: ascii, binary and binary_compressed, with packed rgb, intensity,
/// normals, a multi-count field and an organised (width x height) cloud.
pub fn pcd_seeds() -> Vec<(String, Vec<u8>)> {
    let head = |fields: &str, size: &str, ty: &str, count: &str, w: u32, h: u32, data: &str| {
        format!(
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {ty}\nCOUNT {count}\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {}\nDATA {data}\n",
            w * h
        )
        .into_bytes()
    };
    let mut seeds = Vec::new();
    let mut a = head(
        "x y z rgb intensity",
        "4 4 4 4 4",
        "F F F F F",
        "1 1 1 1 1",
        3,
        1,
        "ascii",
    );
    a.extend_from_slice(b"0 0 0 4.2108e+06 1\n1.5 -2 3 4.2108e+06 0.5\nnan nan nan 0 0\n");
    seeds.push(("ascii".to_string(), a));
    let mut b = head(
        "x y z normal_x normal_y normal_z label hist",
        "8 8 8 4 4 4 4 1",
        "F F F F F F U U",
        "1 1 1 1 1 1 1 3",
        2,
        2,
        "binary",
    );
    for i in 0..4u32 {
        for v in [f64::from(i), 10.0, -5.5] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        for v in [0.0f32, 0.0, 1.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&i.to_le_bytes());
        b.extend_from_slice(&[1, 2, 3]);
    }
    seeds.push(("binary".into(), b));
    // binary_compressed: field-major (SoA) data, LZF-compressed, behind two u32 sizes.
    let mut c = head(
        "x y z rgb",
        "4 4 4 4",
        "F F F U",
        "1 1 1 1",
        4,
        1,
        "binary_compressed",
    );
    let mut soa = Vec::new();
    for f in 0..3 {
        for i in 0..4u32 {
            soa.extend_from_slice(&((i * 3 + f) as f32).to_le_bytes());
        }
    }
    for i in 0..4u32 {
        soa.extend_from_slice(&(0x00ff_0000u32 >> (i * 4)).to_le_bytes());
    }
    let packed = lzf::compress(&soa).unwrap_or_else(|_| soa.clone());
    c.extend_from_slice(&(packed.len() as u32).to_le_bytes());
    c.extend_from_slice(&(soa.len() as u32).to_le_bytes());
    c.extend_from_slice(&packed);
    seeds.push(("binary-compressed".into(), c));
    seeds
}

/// Hand-written XYZ/CSV files: header or none, spaces, commas, colour, comments.
pub fn xyz_seeds() -> Vec<(String, Vec<u8>)> {
    [
        ("plain", "1 2 3\n4 5 6\n7.5 8.25 -9\n"),
        ("header", "x y z intensity\n1 2 3 10\n4 5 6 20\n"),
        (
            "csv-rgb",
            "X,Y,Z,Red,Green,Blue\n500000.1,4000000.2,10,255,128,0\n500001,4000001,11,0,0,0\n",
        ),
        ("comment", "# exported\n//X Y Z\n1\t2\t3\n\n4\t5\t6\n"),
        ("pts", "2\n1 2 3 -100 255 255 255\n4 5 6 12 0 0 0\n"),
    ]
    .into_iter()
    .map(|(n, t)| (n.to_string(), t.as_bytes().to_vec()))
    .collect()
}

/// CRS strings: EPSG codes, PROJ strings and WKT 1 and 2.
pub fn crs_seeds() -> Vec<(String, Vec<u8>)> {
    [
        ("epsg", "EPSG:32648"),
        ("epsg-geo", "epsg:4326"),
        ("proj-utm", "+proj=utm +zone=48 +datum=WGS84 +units=m +no_defs"),
        ("proj-lcc", "+proj=lcc +lat_0=46.5 +lon_0=3 +lat_1=49 +lat_2=44 +x_0=700000 +y_0=6600000 +ellps=GRS80 +towgs84=0,0,0,0,0,0,0 +units=m +no_defs"),
        ("wkt1", r#"PROJCS["WGS 84 / UTM zone 48N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",105],PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],PARAMETER["false_northing",0],UNIT["metre",1],AUTHORITY["EPSG","32648"]]"#),
        ("wkt1-ft", r#"PROJCS["NAD83 / Oregon GIC Lambert (ft)",GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["standard_parallel_1",43],PARAMETER["standard_parallel_2",45.5],PARAMETER["latitude_of_origin",41.75],PARAMETER["central_meridian",-120.5],PARAMETER["false_easting",1312335.958],PARAMETER["false_northing",0],UNIT["foot",0.3048]]"#),
        ("wkt1-compd", r#"COMPD_CS["RGF93 / Lambert-93 + NGF-IGN69 height",PROJCS["RGF93 / Lambert-93",GEOGCS["RGF93",DATUM["Reseau_Geodesique_Francais_1993",SPHEROID["GRS 1980",6378137,298.257222101]]],AUTHORITY["EPSG","2154"]],VERT_CS["NGF-IGN69 height",VERT_DATUM["Nivellement General de la France - IGN69",2005],UNIT["metre",1]]]"#),
        ("wkt2", r#"PROJCRS["WGS 84 / UTM zone 31N",BASEGEOGCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563]]],CONVERSION["UTM zone 31N",METHOD["Transverse Mercator"],PARAMETER["Latitude of natural origin",0],PARAMETER["Longitude of natural origin",3],PARAMETER["Scale factor at natural origin",0.9996],PARAMETER["False easting",500000],PARAMETER["False northing",0]],CS[Cartesian,2],LENGTHUNIT["metre",1],ID["EPSG",32631]]"#),
        ("geogcs", r#"GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]]"#),
    ]
    .into_iter()
    .map(|(n, t)| (n.to_string(), t.as_bytes().to_vec()))
    .collect()
}

/// Config documents: the shipped default and a few partial files.
pub fn config_seeds() -> Vec<(String, Vec<u8>)> {
    [
        ("default", include_str!("../../config/default.toml")),
        (
            "partial",
            "[register]\nbasis_points = 36\nlambda_reg = 0.01\n\n[compare]\n",
        ),
        (
            "input",
            "[input]\ncrs = \"EPSG:32648\"\nchunk_points = 65536\n",
        ),
        ("empty", ""),
    ]
    .into_iter()
    .map(|(n, t)| (n.to_string(), t.as_bytes().to_vec()))
    .collect()
}

// ---------------------------------------------------------------------------------------
// COLMAP checks

/// Reads the model in `dir` every way citydiff can, and checks the ways agree:
///
/// * [`colmap::read_model_binary`] / [`colmap::read_model_text`]; on success the summary is
///   built and printed, and the model is written back (same encoding, and the other one) and
///   read again, which must succeed and give the same bytes when written once more;
/// * [`colmap::ColmapPointReader`] and [`citydiff::io::open`] drained chunk by chunk; when the
///   whole model read succeeded, both must succeed too and give its points.
pub fn check_colmap(dir: &Path, binary: bool, seed: u8) {
    let model = if binary {
        colmap::read_model_binary(dir)
    } else {
        colmap::read_model_text(dir)
    };
    let model = match model {
        Ok(m) => Some(m),
        Err(e) => {
            let _ = e.to_string();
            None
        }
    };
    if let Some(m) = &model {
        let s = colmap::summarize(m);
        let _ = s.to_string();
        round_trip(m, binary);
        round_trip(m, !binary);
    }
    if debug() {
        match &model {
            Some(m) => eprintln!(
                "model: {} cameras, {} images, {} points",
                m.cameras.len(),
                m.images.len(),
                m.points.len()
            ),
            None => eprintln!("model: {:?}", read_err(dir, binary)),
        }
    }
    let streamed = colmap::ColmapPointReader::open(dir)
        .map_err(|e| e.to_string())
        .and_then(|mut r| drain(&mut r, seed));
    let opened = drain_open(dir, seed.wrapping_add(1));
    if debug() {
        eprintln!("stream: {:?}", streamed.as_ref().map(Cloud::len));
        eprintln!("io::open: {:?}", opened.as_ref().map(Cloud::len));
    }
    if let Some(m) = &model {
        let s = streamed
            .as_ref()
            .unwrap_or_else(|e| panic!("the model reads but ColmapPointReader fails: {e}"));
        assert_model_points(m, s);
        let o = opened
            .as_ref()
            .unwrap_or_else(|e| panic!("the model reads but io::open fails: {e}"));
        assert_same_points(s, o, "ColmapPointReader vs io::open");
    }
}

/// Whether `CITYDIFF_FUZZ_DEBUG` is set (targets then print what each input gave).
pub fn debug() -> bool {
    static DEBUG: OnceLock<bool> = OnceLock::new();
    *DEBUG.get_or_init(|| std::env::var_os("CITYDIFF_FUZZ_DEBUG").is_some())
}

fn read_err(dir: &Path, binary: bool) -> String {
    let r = if binary {
        colmap::read_model_binary(dir)
    } else {
        colmap::read_model_text(dir)
    };
    r.err().map(|e| e.to_string()).unwrap_or_default()
}

/// Writes `m` (binary or text) to scratch, reads it back and writes it again: the two
/// writes must be byte-identical. A model the writer refuses (names with whitespace for text)
/// is skipped.
fn round_trip(m: &SfmModel, binary: bool) {
    let write = |m: &SfmModel, tag: &str| -> Option<Vec<Vec<u8>>> {
        let dir = scratch_dir().join(tag);
        let _ = std::fs::remove_dir_all(&dir);
        let ok = if binary {
            colmap::write_model_binary(m, &dir)
        } else {
            colmap::write_model_text(m, &dir)
        };
        ok.ok()?;
        let names = if binary { COLMAP_BIN } else { COLMAP_TXT };
        Some(
            names
                .iter()
                .map(|n| std::fs::read(dir.join(n)).expect("read written file"))
                .collect(),
        )
    };
    let Some(first) = write(m, "rt1") else {
        return;
    };
    let dir = scratch_dir().join("rt1");
    let back = if binary {
        colmap::read_model_binary(&dir)
    } else {
        colmap::read_model_text(&dir)
    };
    let back = back.unwrap_or_else(|e| {
        panic!("a model citydiff wrote (binary {binary}) does not read back: {e}")
    });
    let second = write(&back, "rt2").expect("a model read back writes again");
    for (k, (a, b)) in first.iter().zip(&second).enumerate() {
        assert!(
            a == b,
            "binary {binary}: file {k} differs after write -> read -> write"
        );
    }
}

/// Asserts the streamed cloud holds the model's points, in order.
fn assert_model_points(m: &SfmModel, c: &Cloud) {
    assert_eq!(
        m.points.len(),
        c.len(),
        "streamed point count differs from the model's"
    );
    for (k, p) in m.points.iter().enumerate() {
        let same_xyz = p
            .xyz
            .iter()
            .zip(&c.xyz[k])
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same_xyz, "point {k}: streamed xyz differs");
        assert_eq!(c.point_id[k], p.id, "point {k}: streamed id differs");
        if let Some(col) = &c.color {
            assert_eq!(col[k], p.rgb, "point {k}: streamed colour differs");
        }
        if let Some(tl) = &c.track_len {
            assert_eq!(
                tl[k] as usize,
                p.track.len(),
                "point {k}: streamed track length differs"
            );
        }
    }
}

/// With `CITYDIFF_FUZZ_DEBUG` set, prints what one read gave (point count or error).
pub fn report(what: &str, r: &Result<Cloud, String>) {
    if debug() {
        match r {
            Ok(c) => eprintln!("{what}: {} points", c.len()),
            Err(e) => eprintln!("{what}: error: {e}"),
        }
    }
}
