//! COLMAP sparse models: the two encodings of one real model agree, writers round-trip and
//! spell numbers as COLMAP does, the streaming reader gives the loaded model's points, and
//! bad input fails with an error that names the file and where.
//!
//! Fixtures (see each folder's PROVENANCE.md): `colmap-lund` (COLMAP 3.8, binary and text,
//! cut to the triangulated keypoints) and `colmap-maupertuis` (kapture's text writer).

use std::path::{Path, PathBuf};

use citydiff::camera::{Camera, CameraModel};
use citydiff::cloud::{Cloud, ScalarType};
use citydiff::io::colmap::{self, ColmapPointReader};
use citydiff::io::{self, Format, IoError, PointReader};
use citydiff::sfm::{Image, Observation, Point3D, Pose, SfmModel, TrackElement};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

fn lund_bin() -> PathBuf {
    fixture("colmap-lund/bin")
}

/// The model with its points in id order. COLMAP writes points in its hash map's order,
/// which differs between the binary and the text export of one model (`points3D.bin` starts
/// with point 1979, `points3D.txt` with 1270); `read_model` keeps file order.
fn by_id(mut m: SfmModel) -> SfmModel {
    m.points.sort_by_key(|p| p.id);
    m
}

fn lund_txt() -> PathBuf {
    fixture("colmap-lund/txt")
}

fn maupertuis() -> PathBuf {
    fixture("colmap-maupertuis")
}

/// Copies a fixture model into a fresh temporary folder, to corrupt it there.
fn copy_model(src: &Path) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
    }
    dir
}

/// Streams every point of a model folder, in chunks of `chunk` points.
fn stream_all(dir: &Path, chunk: usize) -> Result<(io::CloudInfo, Cloud), IoError> {
    let mut r = ColmapPointReader::open(dir)?;
    let info = r.info().clone();
    let mut all = Cloud::with_schema(&info.schema, 0);
    let mut buf = Cloud::default();
    loop {
        let n = r.read_chunk(&mut buf, chunk)?;
        if n == 0 {
            break;
        }
        assert!(n <= chunk && buf.len() == n && buf.is_consistent());
        all.append(&buf);
    }
    Ok((info, all))
}

fn assert_stream_matches(model: &SfmModel, cloud: &Cloud) {
    assert_eq!(cloud.len(), model.points.len());
    let colors = cloud.color.as_ref().unwrap();
    let tracks = cloud.track_len.as_ref().unwrap();
    let error = cloud.extra_field("error").unwrap();
    assert_eq!(error.ty, ScalarType::F64);
    for (i, p) in model.points.iter().enumerate() {
        assert_eq!(cloud.point_id[i], p.id);
        assert_eq!(cloud.xyz[i], p.xyz);
        assert_eq!(colors[i], p.rgb);
        assert_eq!(tracks[i] as usize, p.track.len());
        assert_eq!(error.values[i].to_bits(), p.error.to_bits());
    }
}

// ---------------------------------------------------------------------------------------
// The real models

#[test]
fn lund_binary_and_text_give_the_same_model() {
    let bin = colmap::read_model(&lund_bin()).unwrap();
    let txt = colmap::read_model(&lund_txt()).unwrap();
    assert_eq!(bin.cameras.len(), 1);
    assert_eq!(bin.images.len(), 29);
    assert_eq!(bin.points.len(), 1655);
    let cam = &bin.cameras[&1];
    assert_eq!(cam.model, CameraModel::SimpleRadial);
    assert_eq!((cam.width, cam.height), (1024, 768));
    assert_eq!(cam.params, vec![970.0, 512.0, 384.0, 0.14678366603945395]);
    // COLMAP writes text with 17 significant digits, so no tolerance is needed: the two
    // encodings decode to bit-identical numbers. Only the order of the points differs.
    assert_ne!(bin.points[0].id, txt.points[0].id);
    let (bin, txt) = (by_id(bin), by_id(txt));
    assert_eq!(bin, txt);
    let hist = bin.track_length_histogram();
    assert_eq!(hist, txt.track_length_histogram());
    assert_eq!(hist.iter().sum::<u64>(), 1655);
    assert_eq!(hist.len(), 31, "longest track is 30 images (SOURCE.md)");
    assert_eq!(
        hist[0] + hist[1],
        0,
        "COLMAP keeps no point seen by fewer than 2 images"
    );
    let observations: usize = bin.points.iter().map(|p| p.track.len()).sum();
    assert_eq!(observations, 6362);
    assert_eq!(bin.images[&29].name, "29.jpg");
}

#[test]
#[allow(clippy::excessive_precision)] // COLMAP's header spelling
fn lund_summary() {
    let model = colmap::read_model(&lund_bin()).unwrap();
    let s = colmap::summarize(&model);
    assert_eq!((s.cameras, s.images, s.points), (1, 29, 1655));
    assert_eq!(s.observations, 6362);
    assert_eq!(
        s.keypoints, 6362,
        "the fixture keeps only triangulated keypoints"
    );
    assert!((s.mean_track_len - 3.8441087613293052).abs() < 1e-12);
    assert!((s.mean_observations_per_image - 219.37931034482759).abs() < 1e-9);
    assert_eq!(s.max_track_len, 30);
    assert_eq!(s.track_hist, model.track_length_histogram());
    assert!(
        (s.mean_reproj_error_px - 0.65).abs() < 0.01,
        "{}",
        s.mean_reproj_error_px
    );
    assert_eq!(
        (s.dangling_observations, s.unmatched_track_elements),
        (0, 0)
    );
    assert_eq!(s.camera_models[0].model, "SIMPLE_RADIAL");
    assert_eq!(s.camera_models[0].images, 29);
    let text = s.to_string();
    assert!(text.contains("1 cameras, 29 images, 1655 points"), "{text}");
    let json = serde_json::to_string(&s).unwrap();
    assert!(json.contains("\"track_hist\""));
    // The text model summarises the same (in the same point order, so that sums agree to
    // the last bit).
    let txt = colmap::summarize(&by_id(colmap::read_model(&lund_txt()).unwrap()));
    assert_eq!(txt, colmap::summarize(&by_id(model)));
}

#[test]
fn maupertuis_reads_and_round_trips() {
    let model = colmap::read_model(&maupertuis()).unwrap();
    assert_eq!(model.cameras.len(), 1);
    assert_eq!(model.cameras[&1].model, CameraModel::SimplePinhole);
    assert_eq!(model.cameras[&1].params, vec![1847.53, 959.5, 539.5]);
    assert_eq!(model.images.len(), 4);
    assert_eq!(model.points.len(), 1039);
    let s = colmap::summarize(&model);
    assert_eq!(
        s.max_track_len, 6,
        "SOURCE.md: max 6 (kapture repeats images in tracks)"
    );
    assert!(
        (s.mean_track_len - 3.22907).abs() < 1e-5,
        "{}",
        s.mean_track_len
    );
    assert_eq!(s.keypoints, 24010);
    assert!(
        (s.mean_reproj_error_px - 0.34).abs() < 0.01,
        "{}",
        s.mean_reproj_error_px
    );
    assert!((s.mean_observations_per_image - 838.75).abs() < 1e-12);
    assert_eq!(s.dangling_observations, 0);

    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_binary(&model, dir.path()).unwrap();
    assert_eq!(colmap::read_model_binary(dir.path()).unwrap(), model);
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_text(&model, dir.path()).unwrap();
    assert_eq!(colmap::read_model_text(dir.path()).unwrap(), model);
}

// ---------------------------------------------------------------------------------------
// Round trips and COLMAP's spelling

#[test]
fn binary_round_trip_is_exact_and_keeps_colmaps_bytes() {
    let model = colmap::read_model(&lund_bin()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_binary(&model, dir.path()).unwrap();
    assert_eq!(colmap::read_model_binary(dir.path()).unwrap(), model);
    // Cameras and points (kept in file order) come out byte for byte as COLMAP wrote them;
    // images come out in id order where COLMAP used its hash order.
    for name in ["cameras.bin", "points3D.bin"] {
        let ours = std::fs::read(dir.path().join(name)).unwrap();
        let theirs = std::fs::read(lund_bin().join(name)).unwrap();
        assert!(ours == theirs, "{name} differs from COLMAP's");
    }
    let ours = std::fs::metadata(dir.path().join("images.bin"))
        .unwrap()
        .len();
    let theirs = std::fs::metadata(lund_bin().join("images.bin"))
        .unwrap()
        .len();
    assert_eq!(ours, theirs);
}

/// Splits an images.txt into its header and its two-line image blocks, sorted.
fn image_blocks(text: &str) -> (Vec<&str>, Vec<(&str, &str)>) {
    let lines: Vec<&str> = text.lines().collect();
    let header: Vec<&str> = lines
        .iter()
        .take_while(|l| l.starts_with('#'))
        .copied()
        .collect();
    let mut blocks: Vec<(&str, &str)> = lines[header.len()..]
        .chunks(2)
        .map(|c| (c[0], c.get(1).copied().unwrap_or("")))
        .collect();
    blocks.sort();
    (header, blocks)
}

#[test]
fn text_round_trip_is_exact_and_spelled_as_colmap() {
    let model = colmap::read_model(&lund_txt()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_text(&model, dir.path()).unwrap();
    assert_eq!(colmap::read_model_text(dir.path()).unwrap(), model);
    let read = |d: &Path, n: &str| std::fs::read_to_string(d.join(n)).unwrap();
    // Header comments and every number as COLMAP 3.8 wrote them.
    assert_eq!(
        read(dir.path(), "cameras.txt"),
        read(&lund_txt(), "cameras.txt")
    );
    assert_eq!(
        read(dir.path(), "points3D.txt"),
        read(&lund_txt(), "points3D.txt")
    );
    let ours = read(dir.path(), "images.txt");
    let theirs = read(&lund_txt(), "images.txt");
    assert_eq!(image_blocks(&ours), image_blocks(&theirs));
    // Binary -> text gives COLMAP's text export of the model, up to the order of points.
    let bin = colmap::read_model(&lund_bin()).unwrap();
    let dir2 = tempfile::tempdir().unwrap();
    colmap::write_model_text(&bin, dir2.path()).unwrap();
    let sorted = |s: String| {
        let mut v: Vec<String> = s.lines().map(String::from).collect();
        v.sort();
        v
    };
    assert_eq!(
        sorted(read(dir2.path(), "points3D.txt")),
        sorted(read(&lund_txt(), "points3D.txt"))
    );
    assert_eq!(
        read(dir2.path(), "cameras.txt"),
        read(&lund_txt(), "cameras.txt")
    );
    assert_eq!(
        image_blocks(&read(dir2.path(), "images.txt")),
        image_blocks(&theirs)
    );
}

#[test]
fn edge_cases_round_trip() {
    // An image without keypoints, a point without a track, ids with gaps, every model.
    let mut model = SfmModel::default();
    for (k, m) in CameraModel::ALL.iter().enumerate() {
        let id = 10 + 3 * k as u32;
        let mut params: Vec<f64> = (0..m.num_params())
            .map(|i| 0.001 * i as f64 - 1e-7)
            .collect();
        params[0] = 1000.5;
        if m.num_params() > 4 {
            params[1] = 999.25;
        }
        model.cameras.insert(
            id,
            Camera {
                id,
                model: *m,
                width: 640,
                height: 480,
                params,
            },
        );
    }
    model.images.insert(
        7,
        Image {
            id: 7,
            pose: Pose::identity(),
            camera_id: 10,
            name: "dir/a.jpg".into(),
            points2d: vec![],
        },
    );
    model.images.insert(
        4_000_000_000,
        Image {
            id: 4_000_000_000,
            pose: Pose {
                qvec: [0.5, -0.5, 0.5, 0.5],
                tvec: [1e-9, -3e20, 0.1],
            },
            camera_id: 13,
            name: "b.png".into(),
            points2d: vec![
                Observation {
                    xy: [0.5, 0.5],
                    point3d_id: Some(u64::MAX - 1),
                },
                Observation {
                    xy: [1e-300, 639.9999999],
                    point3d_id: None,
                },
            ],
        },
    );
    model.points.push(Point3D {
        id: u64::MAX - 1,
        xyz: [-0.0, 1e17, -123.456],
        rgb: [0, 128, 255],
        error: -1.0,
        track: vec![TrackElement {
            image_id: 4_000_000_000,
            point2d_idx: 0,
        }],
    });
    model.points.push(Point3D {
        id: 3,
        xyz: [1.0, 2.0, 3.0],
        rgb: [1, 2, 3],
        error: 0.0,
        track: vec![],
    });
    for text in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let back = if text {
            colmap::write_model_text(&model, dir.path()).unwrap();
            colmap::read_model_text(dir.path()).unwrap()
        } else {
            colmap::write_model_binary(&model, dir.path()).unwrap();
            colmap::read_model_binary(dir.path()).unwrap()
        };
        assert_eq!(back, model, "text: {text}");
        let (_, cloud) = stream_all(dir.path(), 1).unwrap();
        assert_stream_matches(&model, &cloud);
    }
    // The empty model round-trips too.
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_text(&SfmModel::default(), dir.path()).unwrap();
    assert_eq!(colmap::read_model(dir.path()).unwrap(), SfmModel::default());
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_binary(&SfmModel::default(), dir.path()).unwrap();
    assert_eq!(colmap::read_model(dir.path()).unwrap(), SfmModel::default());
}

#[test]
fn writers_refuse_what_colmap_cannot_read() {
    let mut model = colmap::read_model(&maupertuis()).unwrap();
    model.images.get_mut(&1).unwrap().name = "with space.jpg".into();
    let dir = tempfile::tempdir().unwrap();
    let e = colmap::write_model_text(&model, dir.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains("images.txt") && e.contains("whitespace"), "{e}");
    // Binary names may hold spaces.
    colmap::write_model_binary(&model, dir.path()).unwrap();
    assert_eq!(
        colmap::read_model_binary(dir.path()).unwrap().images[&1].name,
        "with space.jpg"
    );
    model.cameras.get_mut(&1).unwrap().params.pop();
    let e = colmap::write_model_binary(&model, dir.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cameras.bin") && e.contains("takes 3 parameters, got 2"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------
// Streaming

#[test]
fn streaming_gives_the_models_points() {
    for (dir, format) in [
        (lund_bin(), Format::ColmapBinary),
        (lund_txt(), Format::ColmapText),
        (maupertuis(), Format::ColmapText),
    ] {
        let model = colmap::read_model(&dir).unwrap();
        for chunk in [1, 7, 1000, 1 << 20] {
            let (info, cloud) = stream_all(&dir, chunk).unwrap();
            assert_eq!(info.format, format);
            assert_eq!(info.point_count, Some(model.points.len() as u64));
            assert!(info.crs.is_none());
            assert_eq!(info.files.len(), 3);
            assert!(info.schema.color && info.schema.track_len);
            assert_stream_matches(&model, &cloud);
        }
    }
    // And through `io::open`, as every stage reads it.
    let (info, cloud) = io::read_all(&lund_bin(), &io::ReadOptions::default()).unwrap();
    assert_eq!(info.format, Format::ColmapBinary);
    assert_eq!(cloud.len(), 1655);
}

/// A synthetic model whose points3D.bin is several read buffers long, with one track longer
/// than a whole buffer.
fn big_model(points: usize) -> SfmModel {
    let mut model = SfmModel::default();
    model.cameras.insert(
        1,
        Camera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 100,
            height: 100,
            params: vec![50.0, 50.0, 50.0, 50.0],
        },
    );
    for id in 1..=20u32 {
        let points2d = (0..64)
            .map(|k| Observation {
                xy: [k as f64, 1.0],
                point3d_id: None,
            })
            .collect();
        model.images.insert(
            id,
            Image {
                id,
                pose: Pose::identity(),
                camera_id: 1,
                name: format!("{id}.jpg"),
                points2d,
            },
        );
    }
    for i in 0..points {
        let len = if i == points / 2 { 200_000 } else { 2 + i % 9 };
        let track = (0..len)
            .map(|k| TrackElement {
                image_id: 1 + ((i + k) % 20) as u32,
                point2d_idx: ((i * 7 + k) % 64) as u32,
            })
            .collect();
        model.points.push(Point3D {
            id: 10 * i as u64 + 1,
            xyz: [i as f64 * 0.5, -(i as f64), 1e6 + i as f64 / 3.0],
            rgb: [(i % 256) as u8, 7, 200],
            error: i as f64 / 1000.0,
            track,
        });
    }
    model
}

#[test]
fn streaming_across_buffer_boundaries() {
    let model = big_model(40_000);
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_binary(&model, dir.path()).unwrap();
    assert!(
        std::fs::metadata(dir.path().join("points3D.bin"))
            .unwrap()
            .len()
            > 4 << 20
    );
    assert_eq!(colmap::read_model(dir.path()).unwrap(), model);
    for chunk in [999, 1 << 18] {
        let (_, cloud) = stream_all(dir.path(), chunk).unwrap();
        assert_stream_matches(&model, &cloud);
    }
    let dir = tempfile::tempdir().unwrap();
    colmap::write_model_text(&model, dir.path()).unwrap();
    let (info, cloud) = stream_all(dir.path(), 5000).unwrap();
    assert_eq!(info.point_count, Some(40_000));
    assert_stream_matches(&model, &cloud);
}

// ---------------------------------------------------------------------------------------
// Bad input

/// Reads `dir` both ways (whole model and streamed); both must fail, naming `file` and the
/// place, with `what` in the message.
fn assert_fails(dir: &Path, file: &str, place: &str, what: &str) {
    let whole = colmap::read_model(dir).map(|_| ()).unwrap_err().to_string();
    let streamed = stream_all(dir, 100).map(|_| ()).unwrap_err().to_string();
    for e in [&whole, &streamed] {
        assert!(e.contains(file), "error should name {file}: {e}");
        assert!(e.contains(place), "error should say {place:?}: {e}");
        assert!(e.contains(what), "error should say {what:?}: {e}");
    }
}

/// Only the whole-model reader reads this file; it must fail naming `file` and the place.
fn assert_model_fails(dir: &Path, file: &str, place: &str, what: &str) {
    let e = colmap::read_model(dir).map(|_| ()).unwrap_err().to_string();
    assert!(
        e.contains(file) && e.contains(place) && e.contains(what),
        "want {file}, {place:?}, {what:?} in: {e}"
    );
}

fn edit(path: &Path, f: impl FnOnce(&mut Vec<u8>)) {
    let mut b = std::fs::read(path).unwrap();
    f(&mut b);
    std::fs::write(path, b).unwrap();
}

/// Byte offset of the first point's track in the lund points3D.bin.
const FIRST_TRACK: usize = 8 + 51;

#[test]
fn bad_binary_points() {
    // Truncated in the middle of a track.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| b.truncate(b.len() - 5));
    assert_fails(d.path(), "points3D.bin", "byte", "truncated");
    // Empty file.
    let d = copy_model(&lund_bin());
    std::fs::write(d.path().join("points3D.bin"), b"").unwrap();
    assert_fails(d.path(), "points3D.bin", "byte 0", "point count");
    // A count the file cannot hold.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| {
        b[0..8].copy_from_slice(&1_000_000_000_000u64.to_le_bytes())
    });
    assert_fails(
        d.path(),
        "points3D.bin",
        "byte 0",
        "announces 1000000000000 points",
    );
    // A count smaller than the file's records.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| {
        b[0..8].copy_from_slice(&1654u64.to_le_bytes())
    });
    assert_fails(
        d.path(),
        "points3D.bin",
        "byte",
        "unexpected bytes after the last point",
    );
    // A track length past the end of the file.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| {
        b[8 + 43..8 + 51].copy_from_slice(&u64::MAX.to_le_bytes())
    });
    assert_fails(
        d.path(),
        "points3D.bin",
        "byte",
        "track of 18446744073709551615 elements",
    );
    // A track naming an image that is not in images.bin.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| {
        b[FIRST_TRACK..FIRST_TRACK + 4].copy_from_slice(&999u32.to_le_bytes())
    });
    assert_fails(
        d.path(),
        "points3D.bin",
        &format!("byte {FIRST_TRACK}"),
        "names image 999, which is not in",
    );
    // A track naming a keypoint past its image's.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| {
        b[FIRST_TRACK + 4..FIRST_TRACK + 8].copy_from_slice(&100_000u32.to_le_bytes())
    });
    assert_fails(d.path(), "points3D.bin", "byte", "keypoint 100000 of image");
    // A NaN coordinate.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("points3D.bin"), |b| {
        b[16..24].copy_from_slice(&f64::NAN.to_le_bytes())
    });
    assert_fails(d.path(), "points3D.bin", "point 0", "non-finite");
}

#[test]
fn bad_binary_cameras_and_images() {
    // Unknown camera model id.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("cameras.bin"), |b| {
        b[12..16].copy_from_slice(&99i32.to_le_bytes())
    });
    assert_model_fails(
        d.path(),
        "cameras.bin",
        "byte 12",
        "unknown camera model id 99",
    );
    // A model id with more parameters than the file holds.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("cameras.bin"), |b| {
        b[12..16].copy_from_slice(&6i32.to_le_bytes())
    });
    assert_model_fails(d.path(), "cameras.bin", "byte", "camera parameters");
    // A non-positive focal length.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("cameras.bin"), |b| {
        b[32..40].copy_from_slice(&(-1.0f64).to_le_bytes())
    });
    assert_model_fails(
        d.path(),
        "cameras.bin",
        "byte 8",
        "focal length must be positive",
    );
    // An image naming a camera that does not exist.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("images.bin"), |b| {
        b[8 + 60..8 + 64].copy_from_slice(&5u32.to_le_bytes())
    });
    assert_model_fails(d.path(), "images.bin", "byte 68", "names camera 5");
    // Truncated images: the streaming reader checks images.bin when it opens.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("images.bin"), |b| b.truncate(b.len() - 1));
    assert_fails(d.path(), "images.bin", "byte", "truncated");
    // A keypoint count the file cannot hold.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("images.bin"), |b| {
        let nul = 8 + 64 + b[8 + 64..].iter().position(|&c| c == 0).unwrap();
        b[nul + 1..nul + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
    });
    assert_fails(
        d.path(),
        "images.bin",
        "byte",
        "announces 1099511627776 keypoints",
    );
    // A duplicate image id, named by the streaming reader too (it used to report a track
    // of points3D.bin naming a missing image).
    let d = copy_model(&lund_bin());
    edit(&d.path().join("images.bin"), |b| {
        let nul = 8 + 64 + b[8 + 64..].iter().position(|&c| c == 0).unwrap();
        let n = u64::from_le_bytes(b[nul + 1..nul + 9].try_into().unwrap()) as usize;
        let second = nul + 9 + 24 * n;
        let first_id: [u8; 4] = b[8..12].try_into().unwrap();
        b[second..second + 4].copy_from_slice(&first_id);
    });
    assert_fails(d.path(), "images.bin", "byte 2343", "duplicate image id 1");
    // A name that is not UTF-8.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("images.bin"), |b| b[8 + 64] = 0xff);
    assert_model_fails(d.path(), "images.bin", "byte 72", "not UTF-8");
    // A NaN in a pose.
    let d = copy_model(&lund_bin());
    edit(&d.path().join("images.bin"), |b| {
        b[12..20].copy_from_slice(&f64::NAN.to_le_bytes())
    });
    assert_model_fails(d.path(), "images.bin", "byte", "pose is not finite");
    // A missing file.
    let d = copy_model(&lund_bin());
    std::fs::remove_file(d.path().join("cameras.bin")).unwrap();
    assert_model_fails(d.path(), "cameras.bin", "", "cannot open");
}

fn edit_text(path: &Path, f: impl FnOnce(String) -> String) {
    let s = std::fs::read_to_string(path).unwrap();
    std::fs::write(path, f(s)).unwrap();
}

#[test]
fn bad_text() {
    // The first point is on line 4 of points3D.txt:
    // "1270 0.73037150808873263 0.65414838474334891 4.8715979851576501 39 45 21 2.9416... 8 308 15 128"
    let first = "1270 0.73037150808873263";
    // Malformed number.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("points3D.txt"), |s| {
        s.replacen(first, "1270 0.73x", 1)
    });
    assert_fails(d.path(), "points3D.txt", "line 4", "bad X");
    // NaN coordinate.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("points3D.txt"), |s| {
        s.replacen(first, "1270 nan", 1)
    });
    assert_fails(d.path(), "points3D.txt", "point 0", "non-finite");
    // A track naming a missing image.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("points3D.txt"), |s| {
        s.replacen(" 8 308 15 128\n", " 8 308 99 128\n", 1)
    });
    assert_fails(
        d.path(),
        "points3D.txt",
        "line 4",
        "names image 99, which is not in",
    );
    // An odd track.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("points3D.txt"), |s| {
        s.replacen(" 8 308 15 128\n", " 8 308 15\n", 1)
    });
    assert_fails(d.path(), "points3D.txt", "line 4", "POINT2D_IDX");
    // Not UTF-8.
    let d = copy_model(&lund_txt());
    edit(&d.path().join("points3D.txt"), |b| {
        let at = b.iter().position(|&c| c == b'\n').unwrap() + 1;
        b.insert(at, 0xC3);
    });
    assert_fails(d.path(), "points3D.txt", "line 2", "not UTF-8");
    // Colour out of range.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("points3D.txt"), |s| {
        s.replacen(" 39 45 21 ", " 39 456 21 ", 1)
    });
    assert_fails(d.path(), "points3D.txt", "line 4", "bad G");

    // Cameras: parameter count and unknown model.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("cameras.txt"), |s| {
        s.replace(" 0.14678366603945395", "")
    });
    assert_model_fails(
        d.path(),
        "cameras.txt",
        "line 4",
        "takes 4 parameters, got 3",
    );
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("cameras.txt"), |s| {
        s.replace("SIMPLE_RADIAL", "SIMPLE_DIVISION")
    });
    assert_model_fails(
        d.path(),
        "cameras.txt",
        "line 4",
        "unknown camera model \"SIMPLE_DIVISION\"",
    );

    // Images: a keypoint line that is not triples, a non-UTF-8 name, a missing camera.
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("images.txt"), |s| {
        let mut lines: Vec<String> = s.split('\n').map(String::from).collect();
        lines[5].push_str(" 1.5");
        lines.join("\n")
    });
    assert_fails(d.path(), "images.txt", "line 6", "");
    let d = copy_model(&lund_txt());
    edit(&d.path().join("images.txt"), |b| {
        let at = b.windows(6).position(|w| w == b"29.jpg").unwrap();
        b[at] = 0xff;
    });
    assert_model_fails(d.path(), "images.txt", "line 5", "not UTF-8");
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("images.txt"), |s| {
        s.replacen(" 1 29.jpg", " 2 29.jpg", 1)
    });
    assert_model_fails(d.path(), "images.txt", "line 5", "names camera 2");
    let d = copy_model(&lund_txt());
    edit_text(&d.path().join("images.txt"), |s| {
        s.replacen(" 1 29.jpg", " 1", 1)
    });
    assert_model_fails(d.path(), "images.txt", "line 5", "missing NAME");
}

#[test]
fn dangling_observations_are_counted_not_refused() {
    let d = copy_model(&maupertuis());
    // Drop the first point: keypoints that named it now dangle, as in a filtered export
    // (which states its new count, as COLMAP's writers do).
    edit_text(&d.path().join("points3D.txt"), |s| {
        let mut lines: Vec<&str> = s.split('\n').collect();
        lines.remove(3);
        lines
            .join("\n")
            .replace("# Number of points: 1039,", "# Number of points: 1038,")
    });
    let model = colmap::read_model(d.path()).unwrap();
    assert_eq!(model.points.len(), 1038);
    let s = colmap::summarize(&model);
    assert_eq!(s.dangling_observations, 4, "point 708 had a track of 4");
    assert!(s
        .to_string()
        .contains("warning: 4 keypoints name a missing 3-D point"));
}

// ---------------------------------------------------------------------------------------
// Speed (release build): `cargo test --release --test colmap -- --ignored --nocapture`

/// Writes a points3D.bin of `n` points with track length 5 directly (a 5M-point model
/// would not fit comfortably in memory as an `SfmModel`), plus images.bin with 100 images.
fn write_speed_model(dir: &Path, n: u64) {
    let mut model = big_model(0);
    model.images.retain(|_, _| false);
    for id in 1..=100u32 {
        let points2d = vec![
            Observation {
                xy: [1.0, 1.0],
                point3d_id: None
            };
            1000
        ];
        model.images.insert(
            id,
            Image {
                id,
                pose: Pose::identity(),
                camera_id: 1,
                name: format!("{id}.jpg"),
                points2d,
            },
        );
    }
    colmap::write_model_binary(&model, dir).unwrap();
    let mut out = Vec::with_capacity(8 + n as usize * 91);
    out.extend_from_slice(&n.to_le_bytes());
    for i in 0..n {
        out.extend_from_slice(&i.to_le_bytes());
        for v in [i as f64, 2.0 * i as f64, 0.5] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&[1, 2, 3]);
        out.extend_from_slice(&0.5f64.to_le_bytes());
        out.extend_from_slice(&5u64.to_le_bytes());
        for k in 0..5u32 {
            out.extend_from_slice(&(1 + (i as u32 + k) % 100).to_le_bytes());
            out.extend_from_slice(&((i as u32 * 3 + k) % 1000).to_le_bytes());
        }
    }
    std::fs::write(dir.join("points3D.bin"), out).unwrap();
}

#[test]
#[ignore = "speed check; run in release with --ignored --nocapture"]
fn stream_speed() {
    let n = 5_000_000u64;
    let dir = tempfile::tempdir().unwrap();
    write_speed_model(dir.path(), n);
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let mut r = ColmapPointReader::open(dir.path()).unwrap();
        let mut buf = Cloud::default();
        let mut count = 0u64;
        while r.read_chunk(&mut buf, io::DEFAULT_CHUNK_POINTS).unwrap() > 0 {
            count += buf.len() as u64;
        }
        assert_eq!(count, n);
        best = best.min(t.elapsed().as_secs_f64());
    }
    let rate = n as f64 / best / 1e6;
    println!(
        "points3D.bin streaming: {n} points (track length 5) in {best:.3} s = {rate:.1}M points/s"
    );
    if !cfg!(debug_assertions) {
        assert!(
            rate >= 20.0,
            "{rate:.1}M points/s is below the 20M points/s target"
        );
    }
}

/// The uncut lund model, where a copy of the shared data is at hand:
/// `CITYDIFF_COLMAP_LUND_FULL=/path/to/colmap-lund cargo test --test colmap -- --ignored`.
#[test]
#[ignore = "needs CITYDIFF_COLMAP_LUND_FULL"]
fn full_lund_binary_and_text_agree() {
    let Ok(root) = std::env::var("CITYDIFF_COLMAP_LUND_FULL") else {
        eprintln!("CITYDIFF_COLMAP_LUND_FULL not set; skipped");
        return;
    };
    let root = PathBuf::from(root);
    let bin = colmap::read_model(&root.join("bin")).unwrap();
    let txt = colmap::read_model(&root.join("txt")).unwrap();
    assert_eq!((bin.images.len(), bin.points.len()), (29, 1655));
    assert_eq!(by_id(bin.clone()), by_id(txt));
    let s = colmap::summarize(&bin);
    println!("{s}");
    let cut = colmap::read_model(&lund_bin()).unwrap();
    assert_eq!(s.track_hist, cut.track_length_histogram());
}

/// The tile store's reader of cameras and poses gives the model's images as poses, sorted by
/// id, from both encodings, and refuses what the whole-model reader refuses in images (a
/// duplicate id, a bad keypoint: text keypoints are still parsed), naming the line.
#[test]
fn pose_reader_gives_the_models_images_and_refuses_the_same() {
    use citydiff::sfm::ImagePose;
    for dir in [lund_bin(), lund_txt(), maupertuis()] {
        let m = colmap::read_model(&dir).unwrap();
        let (cameras, poses) = colmap::read_cameras_and_poses(&dir).unwrap();
        assert_eq!(cameras, m.cameras, "{}", dir.display());
        let want: Vec<ImagePose> = m.images.values().map(ImagePose::from).collect();
        assert!(!want.is_empty());
        assert_eq!(poses, want, "{}", dir.display());
    }
    // Data lines of images.txt alternate: an image, then its keypoints.
    let data_lines = |s: &str| -> Vec<usize> {
        s.lines()
            .enumerate()
            .filter(|(_, l)| !l.trim_start().starts_with('#'))
            .map(|(k, _)| k)
            .collect()
    };
    // The second image given the first one's id.
    let d = copy_model(&lund_txt());
    let path = d.path().join("images.txt");
    let text = std::fs::read_to_string(&path).unwrap();
    let rows = data_lines(&text);
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let first_id = lines[rows[0]]
        .split_whitespace()
        .next()
        .unwrap()
        .to_string();
    let second = &mut lines[rows[2]];
    let rest = second.split_once(' ').unwrap().1.to_string();
    *second = format!("{first_id} {rest}");
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    let place = format!("at line {} of", rows[2] + 1);
    let whole = colmap::read_model(d.path())
        .map(|_| ())
        .unwrap_err()
        .to_string();
    let poses = colmap::read_cameras_and_poses(d.path())
        .map(|_| ())
        .unwrap_err()
        .to_string();
    for e in [&whole, &poses] {
        assert!(
            e.contains("images.txt") && e.contains(&place) && e.contains("duplicate image id"),
            "want images.txt, {place}, duplicate image id in: {e}"
        );
    }
    // A keypoint whose X is not a number.
    let d = copy_model(&lund_txt());
    let path = d.path().join("images.txt");
    let text = std::fs::read_to_string(&path).unwrap();
    let rows = data_lines(&text);
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[rows[1]] = format!("1.5x {}", lines[rows[1]].split_once(' ').unwrap().1);
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    let e = colmap::read_cameras_and_poses(d.path())
        .map(|_| ())
        .unwrap_err()
        .to_string();
    let place = format!("at line {} of", rows[1] + 1);
    assert!(
        e.contains("images.txt") && e.contains(&place) && e.contains("bad X of keypoint 0"),
        "want images.txt, {place}, bad X in: {e}"
    );
}

/// A text model cut after whole images is refused as a truncated `images.txt` (its header
/// declares more), by the loader and the streaming reader, not blamed on the track in
/// `points3D.txt` that names a lost image; a model folder without its points is refused by
/// `io::open` as a model, not read as a folder of text tiles.
/// A `points3D.txt` cut short (mid-line, or at a line's end) holds fewer points than its
/// header declares: refused by the loader and the streaming reader, naming the file and both
/// counts, rather than read as a smaller cloud whose lost points would come out as
/// disappeared. The cut mid-line leaves a last line that parses (a point without a track).
#[test]
fn a_truncated_points_file_is_refused() {
    let text = std::fs::read_to_string(lund_txt().join("points3D.txt")).unwrap();
    let mid = text.len() / 2;
    let at_line_end = text[..mid].rfind('\n').unwrap() + 1;
    let mid_line = (at_line_end..text.len())
        .find(|&i| {
            // Just past a point's ERROR field: the cut leaves a line that parses.
            text[at_line_end..i].split_ascii_whitespace().count() == 8 && text.as_bytes()[i] == b' '
        })
        .unwrap();
    let whole_lines = text[..at_line_end]
        .lines()
        .filter(|l| !l.starts_with('#'))
        .count() as u64;
    for (cut, held) in [(at_line_end, whole_lines), (mid_line, whole_lines + 1)] {
        let d = copy_model(&lund_txt());
        std::fs::write(d.path().join("points3D.txt"), &text[..cut]).unwrap();
        let want = format!("{held} points where its header (line 3) declares 1655");
        assert_model_fails(d.path(), "points3D.txt", "truncated", &want);
        let e = stream_all(d.path(), 100).unwrap_err().to_string();
        assert!(e.contains("points3D.txt") && e.contains(&want), "{e}");
    }
    // The whole file, and one declaring fewer than it holds, read.
    let d = copy_model(&lund_txt());
    assert_eq!(stream_all(d.path(), 100).unwrap().1.xyz.len(), 1655);
    edit_text(&d.path().join("points3D.txt"), |s| {
        s.replace("# Number of points: 1655,", "# Number of points: 1000,")
    });
    assert_eq!(colmap::read_model(d.path()).unwrap().points.len(), 1655);
}

/// A `points3D.txt` cut inside its last line where what is left still parses and the declared
/// count is met: refused by the loader and the streaming reader, by the header's mean track
/// length (a cut after a whole track element) or by `images.txt` (a cut inside the last
/// number, which names another keypoint). The whole file without its final newline reads, and
/// so does a file that ends with a newline under a stale mean (a model filtered by hand).
#[test]
fn a_points_file_cut_inside_its_last_line_is_refused() {
    let text = std::fs::read_to_string(lund_txt().join("points3D.txt")).unwrap();
    let body = text.trim_end_matches('\n');
    let last_start = body.rfind('\n').unwrap() + 1;
    let last: Vec<&str> = body[last_start..].split(' ').collect();
    assert!(
        last.len() > 10 && last.last().unwrap().len() > 1,
        "{last:?}"
    );
    let after_element = format!(
        "{}{}",
        &body[..last_start],
        last[..last.len() - 2].join(" ")
    );
    let inside_number = body[..body.len() - 1].to_string();
    for (cut, what) in [
        (
            after_element,
            "6361 observations, where the header's mean track length",
        ),
        (inside_number, "is a keypoint that"),
    ] {
        let d = copy_model(&lund_txt());
        std::fs::write(d.path().join("points3D.txt"), &cut).unwrap();
        assert_model_fails(d.path(), "points3D.txt", "line 1658", what);
        let e = stream_all(d.path(), 100).unwrap_err().to_string();
        assert!(
            e.contains("points3D.txt") && e.contains("truncated") && e.contains(what),
            "{e}"
        );
    }
    let d = copy_model(&lund_txt());
    std::fs::write(d.path().join("points3D.txt"), body).unwrap();
    assert_eq!(colmap::read_model(d.path()).unwrap().points.len(), 1655);
    assert_eq!(stream_all(d.path(), 100).unwrap().1.xyz.len(), 1655);
    let stale = text.replace(
        "mean track length: 3.8441087613293052",
        "mean track length: 9.5",
    );
    assert_ne!(stale, text);
    std::fs::write(d.path().join("points3D.txt"), stale).unwrap();
    assert_eq!(stream_all(d.path(), 100).unwrap().1.xyz.len(), 1655);
}

#[test]
fn truncated_images_and_a_model_without_points_are_named() {
    let d = copy_model(&maupertuis());
    let images = d.path().join("images.txt");
    edit_text(&images, |s| {
        // Keep the header and the first image's two lines.
        s.split_inclusive('\n').take(6).collect()
    });
    assert_model_fails(
        d.path(),
        "images.txt",
        "line 6",
        "1 images where its header (line 4) declares 4",
    );
    let e = stream_all(d.path(), 100).unwrap_err().to_string();
    assert!(e.contains("images.txt") && e.contains("truncated"), "{e}");
    let cameras = d.path().join("cameras.txt");
    edit_text(&cameras, |s| {
        s.replace("# Number of cameras: 1", "# Number of cameras: 2")
    });
    assert_model_fails(d.path(), "cameras.txt", "declares 2", "1 cameras");

    let d = copy_model(&maupertuis());
    std::fs::remove_file(d.path().join("points3D.txt")).unwrap();
    let e = match io::open(d.path(), &io::ReadOptions::default()) {
        Ok(_) => panic!("a model without points opened"),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("points3D.txt") && e.contains("no points3D.bin or points3D.txt"),
        "{e}"
    );
}

/// A folder whose points are of one encoding and whose cameras and images are only of the
/// other is refused by every reader, as `inspect`'s whole-model read refused it; ingest read
/// the text points with the binary poses, the tracks unchecked. Both encodings side by side
/// (COLMAP's GUI can export both) read as the binary model.
#[test]
fn a_model_that_mixes_encodings_is_refused_by_every_reader() {
    let d = copy_model(&lund_bin());
    std::fs::remove_file(d.path().join("points3D.bin")).unwrap();
    std::fs::copy(
        lund_txt().join("points3D.txt"),
        d.path().join("points3D.txt"),
    )
    .unwrap();
    let stream = match stream_all(d.path(), 100) {
        Ok(_) => panic!("a mixed model streamed"),
        Err(e) => e.to_string(),
    };
    let poses = colmap::read_cameras_and_poses(d.path())
        .unwrap_err()
        .to_string();
    for e in [&stream, &poses] {
        assert!(
            e.contains("mixes encodings")
                && e.contains("points3D.txt with cameras.bin and images.bin"),
            "{e}"
        );
    }
    assert!(colmap::read_model(d.path()).is_err());
    // Both encodings in one folder: the binary model.
    let both = copy_model(&lund_bin());
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        std::fs::copy(lund_txt().join(f), both.path().join(f)).unwrap();
    }
    let (info, cloud) = stream_all(both.path(), 100).unwrap();
    assert_eq!(info.format, Format::ColmapBinary);
    let (_, bin) = stream_all(&lund_bin(), 100).unwrap();
    assert_eq!(cloud, bin);
    assert!(colmap::read_cameras_and_poses(both.path()).is_ok());
}

/// A duplicate POINT3D_ID is refused by the streaming reader (ingest, convert, detect), as
/// the whole-model read (inspect) refused it; both encodings.
#[test]
fn a_duplicate_point_id_is_refused_when_streaming() {
    let mut model = colmap::read_model(&lund_bin()).unwrap();
    let first = model.points[0].id;
    model.points[5].id = first;
    for binary in [true, false] {
        let d = tempfile::tempdir().unwrap();
        if binary {
            colmap::write_model_binary(&model, d.path()).unwrap();
        } else {
            colmap::write_model_text(&model, d.path()).unwrap();
        }
        let e = stream_all(d.path(), 3).unwrap_err().to_string();
        let file = if binary {
            "points3D.bin"
        } else {
            "points3D.txt"
        };
        assert!(
            e.contains(file)
                && e.contains("point 5")
                && e.contains(&format!("point id {first} appears twice")),
            "{e}"
        );
    }
}
