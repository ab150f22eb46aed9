//! COLMAP sparse models, binary and text: the SfM input of the data flow.
//!
//! A COLMAP model folder (`sparse/0`) holds `cameras`, `images` and `points3D`, each as
//! `.bin` (little-endian) or `.txt`. This module reads a whole folder into an
//! [`SfmModel`] ([`read_model`]), writes one back in either encoding ([`write_model_binary`],
//! [`write_model_text`]; the text is byte-for-byte COLMAP 3.8's own spelling, so COLMAP reads
//! it), summarises it for `citydiff inspect` ([`summarize`]), and streams the 3-D points as a
//! point cloud in chunks ([`ColmapPointReader`], used by [`crate::io::open`] for a model
//! folder): positions, colour, track length, `point_id` = `POINT3D_ID` and the reprojection
//! error as the extra field `"error"` (pixels).
//!
//! The layouts follow COLMAP's `src/colmap/scene/reconstruction_io_{binary,text}.cc`, in
//! the pre-rig form (3.8 and earlier; later versions read it unchanged):
//!
//! | file | binary record (after a `u64` count) |
//! |---|---|
//! | cameras | `u32` id, `i32` model id, `u64` width, `u64` height, `f64` params (as many as the model takes) |
//! | images | `u32` id, `f64` qw qx qy qz tx ty tz, `u32` camera id, name NUL-terminated, `u64` n, n × (`f64` x, `f64` y, `u64` point id, `u64::MAX` for none) |
//! | points3D | `u64` id, `f64` x y z, `u8` r g b, `f64` error, `u64` n, n × (`u32` image id, `u32` keypoint index) |
//!
//! # Validation
//!
//! Every error names the file and the byte offset (binary) or the 1-based line (text):
//! truncated files, counts the file cannot hold, trailing bytes after the announced records,
//! unknown camera models, parameter counts that do not match the model, non-finite
//! coordinates, poses or parameters, duplicate ids, an image naming a missing camera, a track
//! naming an image that is not in `images` or a keypoint index past that image's keypoints,
//! non-UTF-8 text and malformed lines. A 2-D observation naming a 3-D point that is not in
//! `points3D` is *not* an error (COLMAP accepts it, and filtered exports produce it): it is
//! counted in [`ModelSummary::dangling_observations`]. A text file holding fewer records than
//! its header's `# Number of ...: N` comment is truncated and refused as such (not blamed on
//! the file naming what it lost): a `points3D.txt` cut short by a full disk or an interrupted
//! copy would otherwise be read as a smaller cloud, whose missing points come out as
//! disappeared. A model filtered on purpose states its new count, as COLMAP's own writers
//! (and its `read_write_model.py`) do; one that does not is refused with that advice. A
//! `points3D.txt` whose last line has no newline (COLMAP ends every line with one) is checked
//! for a cut inside that line that still parses: against the header's mean track length and,
//! for the last point's track, against `images.txt`.
//!
//! [`ColmapPointReader`] checks the same things for the points it streams (with the image ids
//! and keypoint counts gathered from `images` when it opens, without keeping the keypoints),
//! so a streamed model is validated as thoroughly as a loaded one.
//!
//! # Speed
//!
//! Binary points are decoded from one 1 MiB buffer, record after record, without per-point
//! allocation; track elements are checked in place and not kept. Measured on this project's
//! 2-core machine: 50M points/s (5M points with track length 5, track checks on, release
//! build, warm page cache; `cargo test --release --test colmap stream_speed -- --ignored
//! --nocapture` prints it and fails below the 20M points/s target).
//!
//! ```no_run
//! use citydiff::io::colmap;
//! let model = colmap::read_model(std::path::Path::new("sparse/0"))?;
//! let summary = colmap::summarize(&model);
//! println!("{} images, {} points, mean track {:.2}", summary.images, summary.points, summary.mean_track_len);
//! colmap::write_model_text(&model, std::path::Path::new("sparse/0-text"))?;
//! # Ok::<(), citydiff::io::IoError>(())
//! ```

use std::collections::{BTreeMap, HashSet};
use std::fmt::{self, Write as _};
use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{write_atomic, CloudInfo, Format, IoError, Location, PointReader};
use crate::camera::{Camera, CameraModel};
use crate::cloud::{track_sample, Aabb, Cloud, ScalarField, ScalarType, Schema};
use crate::sfm::{Image, ImagePose, Observation, Point3D, Pose, SfmModel, TrackElement};

// File names of a model, binary then text.
const CAMERAS_BIN: &str = "cameras.bin";
const IMAGES_BIN: &str = "images.bin";
const POINTS_BIN: &str = "points3D.bin";
const CAMERAS_TXT: &str = "cameras.txt";
const IMAGES_TXT: &str = "images.txt";
const POINTS_TXT: &str = "points3D.txt";

/// Bytes read from a file at a time.
const READ_BUF_BYTES: usize = 1 << 20;
/// Fixed part of a binary camera record (id, model, width, height).
const CAMERA_HEAD: usize = 4 + 4 + 8 + 8;
/// Fixed part of a binary image record before the name (id, pose, camera id).
const IMAGE_HEAD: usize = 4 + 7 * 8 + 4;
/// Smallest binary image record: head, an empty name's NUL, the keypoint count.
const IMAGE_MIN: usize = IMAGE_HEAD + 1 + 8;
/// One binary keypoint (x, y, point id).
const KEYPOINT: usize = 24;
/// Fixed part of a binary point record (id, xyz, rgb, error, track length).
const POINT_HEAD: usize = 8 + 24 + 3 + 8 + 8;
/// One binary track element (image id, keypoint index).
const TRACK_EL: usize = 8;
/// Image names longer than this are refused (a missing NUL terminator, most likely).
const MAX_NAME_BYTES: usize = 1 << 16;
/// Binary `POINT3D_ID` of a keypoint without a 3-D point.
const NO_POINT3D: u64 = u64::MAX;

/// Whether `dir` holds a COLMAP sparse model (`points3D.bin` or `points3D.txt`).
pub fn is_model_dir(dir: &Path) -> bool {
    dir.join(POINTS_BIN).is_file() || dir.join(POINTS_TXT).is_file()
}

/// Whether `dir` holds any file of a COLMAP model (`cameras`, `images` or `points3D`, `.bin`
/// or `.txt`): a folder [`crate::io::open`] reads as a model, refusing one whose points are
/// missing, never as a folder of text tiles.
pub fn has_model_files(dir: &Path) -> bool {
    [
        CAMERAS_BIN,
        IMAGES_BIN,
        POINTS_BIN,
        CAMERAS_TXT,
        IMAGES_TXT,
        POINTS_TXT,
    ]
    .iter()
    .any(|n| dir.join(n).is_file())
}

/// Refuses a model folder whose points are of one encoding while its cameras or images are
/// only of the other (`points3D.txt` beside `cameras.bin` and `images.bin`): COLMAP writes a
/// model in one encoding, and reading the points of one with the poses of the other would
/// leave the tracks unchecked against the images. Points in `.bin` are the model's where both
/// exist.
pub fn check_one_encoding(dir: &Path) -> Result<(), IoError> {
    let has = |n: &str| dir.join(n).is_file();
    let (points, own, other) = if has(POINTS_BIN) {
        (
            POINTS_BIN,
            [CAMERAS_BIN, IMAGES_BIN],
            [CAMERAS_TXT, IMAGES_TXT],
        )
    } else if has(POINTS_TXT) {
        (
            POINTS_TXT,
            [CAMERAS_TXT, IMAGES_TXT],
            [CAMERAS_BIN, IMAGES_BIN],
        )
    } else {
        return Ok(());
    };
    let foreign: Vec<&str> = (0..2)
        .filter(|&k| !has(own[k]) && has(other[k]))
        .map(|k| other[k])
        .collect();
    if foreign.is_empty() {
        return Ok(());
    }
    Err(IoError::Unsupported {
        path: dir.to_path_buf(),
        what: format!(
            "COLMAP model that mixes encodings ({points} with {}): a model is all .bin or all \
             .txt (`colmap model_converter` writes either)",
            foreign.join(" and ")
        ),
    })
}

/// Reads the model in `dir`: binary if `cameras.bin`, `images.bin` and `points3D.bin` all
/// exist, otherwise text. Everything is validated (see the module docs).
///
/// Points keep their file order, which is COLMAP's hash-map order and may differ between the
/// binary and text exports of one model; sort by id to compare two models.
pub fn read_model(dir: &Path) -> Result<SfmModel, IoError> {
    let all = |names: [&str; 3]| names.iter().all(|n| dir.join(n).is_file());
    if all([CAMERAS_BIN, IMAGES_BIN, POINTS_BIN]) {
        read_model_binary(dir)
    } else if all([CAMERAS_TXT, IMAGES_TXT, POINTS_TXT]) {
        read_model_text(dir)
    } else {
        // Name the first missing file of the encoding the folder seems to use.
        let names = if dir.join(POINTS_BIN).is_file() || dir.join(IMAGES_BIN).is_file() {
            [CAMERAS_BIN, IMAGES_BIN, POINTS_BIN]
        } else {
            [CAMERAS_TXT, IMAGES_TXT, POINTS_TXT]
        };
        let missing = names.iter().map(|n| dir.join(n)).find(|p| !p.is_file());
        Err(IoError::Open {
            path: missing.unwrap_or_else(|| dir.to_path_buf()),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "a COLMAP model needs cameras, images and points3D (.bin or .txt)",
            ),
        })
    }
}

/// Reads `cameras.bin`, `images.bin` and `points3D.bin` from `dir`.
pub fn read_model_binary(dir: &Path) -> Result<SfmModel, IoError> {
    let cameras = read_cameras_binary(&dir.join(CAMERAS_BIN))?;
    let images = read_images(&dir.join(IMAGES_BIN), &cameras, true)?;
    let table = ImageTable::from_images(&images);
    let points = read_points_binary(&dir.join(POINTS_BIN), &table)?;
    Ok(SfmModel {
        cameras,
        images,
        points,
    })
}

/// Reads `cameras.txt`, `images.txt` and `points3D.txt` from `dir`.
pub fn read_model_text(dir: &Path) -> Result<SfmModel, IoError> {
    let cameras = read_cameras_text(&dir.join(CAMERAS_TXT))?;
    let images = read_images(&dir.join(IMAGES_TXT), &cameras, false)?;
    let table = ImageTable::from_images(&images);
    let points = read_points_text(&dir.join(POINTS_TXT), &table)?;
    Ok(SfmModel {
        cameras,
        images,
        points,
    })
}

/// Writes `model` to `dir` (created if missing) as `cameras.bin`, `images.bin` and
/// `points3D.bin`, each atomically. Cameras and images go in id order, points in model order.
pub fn write_model_binary(model: &SfmModel, dir: &Path) -> Result<(), IoError> {
    create_dir(dir)?;
    check_writable(model, dir, false)?;
    write_atomic(&dir.join(CAMERAS_BIN), |w| write_cameras_binary(model, w))?;
    write_atomic(&dir.join(IMAGES_BIN), |w| write_images_binary(model, w))?;
    write_atomic(&dir.join(POINTS_BIN), |w| write_points_binary(model, w))
}

/// Writes `model` to `dir` (created if missing) as `cameras.txt`, `images.txt` and
/// `points3D.txt` in COLMAP's text format (3.8), header comments included. Numbers are
/// spelled as COLMAP spells them (`%.17g`), so they round-trip exactly.
///
/// Image names with whitespace are refused: COLMAP reads the name as one token.
pub fn write_model_text(model: &SfmModel, dir: &Path) -> Result<(), IoError> {
    create_dir(dir)?;
    check_writable(model, dir, true)?;
    write_atomic(&dir.join(CAMERAS_TXT), |w| write_cameras_text(model, w))?;
    write_atomic(&dir.join(IMAGES_TXT), |w| write_images_text(model, w))?;
    write_atomic(&dir.join(POINTS_TXT), |w| write_points_text(model, w))
}

/// Reads the cameras and the images' poses of the model in `dir` (binary if `cameras.bin` and
/// `images.bin` exist, else text), sorted by image id; `points3D` is not read. Only the poses
/// are kept (64 bytes an image, not the names and keypoints: a 142k-image model's map of
/// images took three times that), binary keypoints are skipped undecoded and text ones parsed
/// one image at a time, so memory is proportional to the number of images. Used by the tile
/// store, which needs the poses of city-sized models.
pub fn read_cameras_and_poses(
    dir: &Path,
) -> Result<(BTreeMap<u32, Camera>, Vec<ImagePose>), IoError> {
    check_one_encoding(dir)?;
    let binary = dir.join(CAMERAS_BIN).is_file() && dir.join(IMAGES_BIN).is_file();
    let cameras = if binary {
        read_cameras_binary(&dir.join(CAMERAS_BIN))?
    } else {
        read_cameras_text(&dir.join(CAMERAS_TXT))?
    };
    let mut poses = Vec::new();
    let mut seen = HashSet::new();
    let mut sink = |image: Image| {
        if !seen.insert(image.id) {
            return Err(format!("duplicate image id {}", image.id));
        }
        poses.push(ImagePose::from(&image));
        Ok(())
    };
    let path = dir.join(if binary { IMAGES_BIN } else { IMAGES_TXT });
    for_each_image(&path, &cameras, binary, false, &mut sink)?;
    poses.sort_unstable_by_key(|p| p.id);
    poses.shrink_to_fit();
    Ok((cameras, poses))
}

// ---------------------------------------------------------------------------------------
// Summary

/// One camera, for [`ModelSummary`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraSummary {
    pub id: u32,
    /// COLMAP's model name (`"SIMPLE_RADIAL"`).
    pub model: String,
    /// Image size, pixels.
    pub width: u64,
    pub height: u64,
    /// Parameters in COLMAP's order for the model (focal lengths and principal point in
    /// pixels).
    pub params: Vec<f64>,
    /// Number of images taken with this camera.
    pub images: usize,
}

/// What a model holds, for `citydiff inspect`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelSummary {
    pub cameras: usize,
    pub camera_models: Vec<CameraSummary>,
    pub images: usize,
    pub points: usize,
    /// 2-D keypoints over all images, with or without a 3-D point.
    pub keypoints: u64,
    /// Track elements over all 3-D points (each is one observation of a point in an image).
    pub observations: u64,
    /// Keypoints with a 3-D point, per image (COLMAP's "mean observations per image").
    pub mean_observations_per_image: f64,
    /// `track_hist[n]` = number of points seen by `n` images.
    pub track_hist: Vec<u64>,
    pub mean_track_len: f64,
    pub max_track_len: usize,
    /// Mean of the points' reprojection errors, pixels (points with a negative or non-finite
    /// error are left out).
    pub mean_reproj_error_px: f64,
    /// Keypoints naming a 3-D point that is not in the model.
    pub dangling_observations: u64,
    /// Track elements whose keypoint does not name the point back.
    pub unmatched_track_elements: u64,
    /// Bounds of the 3-D points, model units.
    pub point_bounds: Option<Aabb>,
    /// Bounds of the camera centres, model units.
    pub center_bounds: Option<Aabb>,
}

/// Summarises a model: counts, track-length histogram, mean reprojection error, consistency.
pub fn summarize(model: &SfmModel) -> ModelSummary {
    let track_hist = model.track_length_histogram();
    let observations: u64 = model.points.iter().map(|p| p.track.len() as u64).sum();
    let keypoints: u64 = model.images.values().map(|i| i.points2d.len() as u64).sum();
    let triangulated: u64 = model
        .images
        .values()
        .flat_map(|i| &i.points2d)
        .filter(|o| o.point3d_id.is_some())
        .count() as u64;
    let ids: HashSet<u64> = model.points.iter().map(|p| p.id).collect();
    let dangling_observations = model
        .images
        .values()
        .flat_map(|i| &i.points2d)
        .filter(|o| o.point3d_id.is_some_and(|id| !ids.contains(&id)))
        .count() as u64;
    let unmatched_track_elements = model
        .points
        .iter()
        .flat_map(|p| p.track.iter().map(move |t| (p.id, t)))
        .filter(|(id, t)| {
            let obs = model
                .images
                .get(&t.image_id)
                .and_then(|i| i.points2d.get(t.point2d_idx as usize));
            obs.is_none_or(|o| o.point3d_id != Some(*id))
        })
        .count() as u64;
    let (err_sum, err_n) = model
        .points
        .iter()
        .filter(|p| p.error.is_finite() && p.error >= 0.0)
        .fold((0.0, 0u64), |(s, n), p| (s + p.error, n + 1));
    let mut point_bounds = Aabb::empty();
    model.points.iter().for_each(|p| point_bounds.extend(p.xyz));
    let mut center_bounds = Aabb::empty();
    model
        .images
        .values()
        .for_each(|i| center_bounds.extend(i.pose.center()));
    let camera_models = model
        .cameras
        .values()
        .map(|c| CameraSummary {
            id: c.id,
            model: c.model.name().to_string(),
            width: c.width,
            height: c.height,
            params: c.params.clone(),
            images: model
                .images
                .values()
                .filter(|i| i.camera_id == c.id)
                .count(),
        })
        .collect();
    let ratio = |a: u64, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    ModelSummary {
        cameras: model.cameras.len(),
        camera_models,
        images: model.images.len(),
        points: model.points.len(),
        keypoints,
        observations,
        mean_observations_per_image: ratio(triangulated, model.images.len()),
        max_track_len: track_hist.len().saturating_sub(1),
        track_hist,
        mean_track_len: ratio(observations, model.points.len()),
        mean_reproj_error_px: if err_n == 0 {
            0.0
        } else {
            err_sum / err_n as f64
        },
        dangling_observations,
        unmatched_track_elements,
        point_bounds: (!point_bounds.is_empty()).then_some(point_bounds),
        center_bounds: (!center_bounds.is_empty()).then_some(center_bounds),
    }
}

impl fmt::Display for ModelSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "SfM model   {} cameras, {} images, {} points",
            self.cameras, self.images, self.points
        )?;
        for c in &self.camera_models {
            let params: Vec<String> = c.params.iter().map(|p| format!("{p}")).collect();
            writeln!(
                f,
                "  camera {:>4}  {} {}x{}  [{}]  ({} images)",
                c.id,
                c.model,
                c.width,
                c.height,
                params.join(", "),
                c.images
            )?;
        }
        writeln!(
            f,
            "  keypoints {} ({:.0} per image), {} observations ({:.1} per image)",
            self.keypoints,
            if self.images == 0 {
                0.0
            } else {
                self.keypoints as f64 / self.images as f64
            },
            self.observations,
            self.mean_observations_per_image
        )?;
        writeln!(
            f,
            "  track length mean {:.2}, max {}; mean reprojection error {:.3} px",
            self.mean_track_len, self.max_track_len, self.mean_reproj_error_px
        )?;
        let hist: Vec<String> = self
            .track_hist
            .iter()
            .enumerate()
            .filter(|(_, c)| **c > 0)
            .map(|(n, c)| format!("{n}:{c}"))
            .collect();
        writeln!(f, "  track histogram (length:points) {}", hist.join(" "))?;
        if let Some(b) = &self.center_bounds {
            writeln!(
                f,
                "  camera centres min {:.3} {:.3} {:.3}, max {:.3} {:.3} {:.3}",
                b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]
            )?;
        }
        if self.dangling_observations > 0 || self.unmatched_track_elements > 0 {
            writeln!(
                f,
                "  warning: {} keypoints name a missing 3-D point, {} track elements are not named back by their keypoint",
                self.dangling_observations, self.unmatched_track_elements
            )?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// Streaming point reader

/// Streams a model's 3-D points (`points3D.bin`, else `points3D.txt`) as a point cloud.
///
/// Columns: `xyz` (model units), `color`, `track_len`, `point_id` = `POINT3D_ID` and the
/// extra field `"error"` ([`ScalarType::F64`], mean reprojection error in pixels). The CRS is
/// `None`: a COLMAP model has none, the caller supplies it. The point count is the binary
/// header's (checked against the file size) or, for text, counted with a quick scan.
pub struct ColmapPointReader {
    info: CloudInfo,
    source: PointSource,
    images: ImageTable,
    /// Index of the next point.
    index: u64,
    /// The point ids read so far, for the duplicate check the whole-model read makes.
    seen: IdSet,
}

/// A bit per point id below [`IdSet::MAX_ID`] (32 MiB at most; COLMAP numbers its points
/// from 1, so a model's ids lie below a few times its point count): a duplicate id is an
/// error, as in [`read_model`]. Ids above are not checked (no COLMAP model has them).
#[derive(Default)]
struct IdSet {
    words: Vec<u64>,
}

impl IdSet {
    const MAX_ID: u64 = 1 << 28;

    /// Adds `id`; false if it was there already.
    fn insert(&mut self, id: u64) -> bool {
        if id >= Self::MAX_ID {
            return true;
        }
        let (word, bit) = ((id / 64) as usize, id % 64);
        if word >= self.words.len() {
            self.words.resize((word + 1).next_power_of_two(), 0);
        }
        let had = self.words[word] >> bit & 1 == 1;
        self.words[word] |= 1 << bit;
        !had
    }
}

enum PointSource {
    Binary {
        src: BinSource,
        left: u64,
    },
    Text {
        lines: TextLines,
        track: Vec<TrackElement>,
        tally: PointsTally,
        images_txt: PathBuf,
    },
}

impl ColmapPointReader {
    /// Opens the model folder `dir` (see [`is_model_dir`]; a folder of [`has_model_files`]
    /// without points is an error naming the missing file).
    pub fn open(dir: &Path) -> Result<Self, IoError> {
        check_one_encoding(dir)?;
        let schema = point_schema();
        let existing = |names: [&str; 3]| -> Vec<PathBuf> {
            names
                .iter()
                .map(|n| dir.join(n))
                .filter(|p| p.is_file())
                .collect()
        };
        let bin = dir.join(POINTS_BIN);
        if bin.is_file() {
            let images_path = dir.join(IMAGES_BIN);
            let images = if images_path.is_file() {
                ImageTable::scan_binary(&images_path)?
            } else {
                ImageTable::Unchecked
            };
            let mut src = BinSource::open(&bin)?;
            let count = src.u64("point count")?;
            src.check_count(count, POINT_HEAD, "points")?;
            let info = CloudInfo {
                path: dir.to_path_buf(),
                format: Format::ColmapBinary,
                encoding: "points3D.bin, little-endian".into(),
                point_count: Some(count),
                bounds: None,
                crs: None,
                schema,
                files: existing([CAMERAS_BIN, IMAGES_BIN, POINTS_BIN]),
            };
            return Ok(ColmapPointReader {
                info,
                source: PointSource::Binary { src, left: count },
                images,
                index: 0,
                seen: IdSet::default(),
            });
        }
        let txt = dir.join(POINTS_TXT);
        if !txt.is_file() {
            let binary = dir.join(CAMERAS_BIN).is_file() || dir.join(IMAGES_BIN).is_file();
            return Err(IoError::Open {
                path: if binary { bin } else { txt },
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "this COLMAP model folder has no points3D.bin or points3D.txt (the 3-D \
                     points are what citydiff reads)",
                ),
            });
        }
        let images_path = dir.join(IMAGES_TXT);
        let images = if images_path.is_file() {
            ImageTable::scan_text(&images_path)?
        } else {
            ImageTable::Unchecked
        };
        let count = count_data_lines(&txt)?;
        let info = CloudInfo {
            path: dir.to_path_buf(),
            format: Format::ColmapText,
            encoding: "points3D.txt".into(),
            point_count: Some(count),
            bounds: None,
            crs: None,
            schema,
            files: existing([CAMERAS_TXT, IMAGES_TXT, POINTS_TXT]),
        };
        Ok(ColmapPointReader {
            info,
            source: PointSource::Text {
                lines: TextLines::open(&txt)?,
                track: Vec::new(),
                tally: PointsTally::default(),
                images_txt: images_path,
            },
            images,
            index: 0,
            seen: IdSet::default(),
        })
    }
}

fn point_schema() -> Schema {
    Schema {
        color: true,
        track_len: true,
        track_images: true,
        extra: vec![("error".into(), ScalarType::F64)],
        ..Default::default()
    }
}

impl PointReader for ColmapPointReader {
    fn info(&self) -> &CloudInfo {
        &self.info
    }

    fn ids_from_file(&self) -> bool {
        true
    }

    fn read_chunk(&mut self, buf: &mut Cloud, max_points: usize) -> Result<usize, IoError> {
        buf.reset_to(&self.info.schema);
        if buf.extra.is_empty() {
            // `reset_to` gives the schema's columns; this only guards the invariant.
            buf.extra.push(ScalarField {
                name: "error".into(),
                ty: ScalarType::F64,
                values: Vec::new(),
            });
        }
        let n = match &mut self.source {
            PointSource::Binary { src, left } => {
                let n =
                    read_points_chunk_binary(src, left, &self.images, self.index, buf, max_points)?;
                if *left == 0 {
                    src.expect_end("the last point")?;
                }
                n
            }
            PointSource::Text {
                lines,
                track,
                tally,
                images_txt,
            } => read_points_chunk_text(
                lines,
                track,
                tally,
                images_txt,
                &self.images,
                self.index,
                buf,
                max_points,
            )?,
        };
        for (i, &id) in buf.point_id.iter().enumerate() {
            if !self.seen.insert(id) {
                // The points file is the last of the model's files.
                let file = self.info.files.last().unwrap_or(&self.info.path);
                return Err(IoError::Parse {
                    path: file.clone(),
                    at: Location::Field(format!("point {}", self.index + i as u64)),
                    msg: format!("point id {id} appears twice (the model is damaged)"),
                });
            }
        }
        self.index += n as u64;
        Ok(n)
    }
}

/// Decodes up to `max_points` binary points into `buf`, straight from the read buffer.
fn read_points_chunk_binary(
    src: &mut BinSource,
    left: &mut u64,
    images: &ImageTable,
    first_index: u64,
    buf: &mut Cloud,
    max_points: usize,
) -> Result<usize, IoError> {
    let want = usize::try_from(*left).unwrap_or(usize::MAX).min(max_points);
    let mut scratch = Vec::new();
    let images_of = buf.track_images.get_or_insert_with(Vec::new);
    images_of.reserve(want);
    buf.xyz.reserve(want);
    buf.point_id.reserve(want);
    let color = buf.color.get_or_insert_with(Vec::new);
    let track_len = buf.track_len.get_or_insert_with(Vec::new);
    let error = match buf.extra.first_mut() {
        Some(f) => &mut f.values,
        None => return Ok(0),
    };
    color.reserve(want);
    track_len.reserve(want);
    error.reserve(want);
    let mut n = 0usize;
    while n < want {
        let avail = src.avail();
        let mut p = 0usize;
        while n < want {
            // Record boundaries are checked here; the decoders below index within them.
            let Some(head) = avail.get(p..p + POINT_HEAD) else {
                break;
            };
            let tl = le_u64(head, 43);
            let Some(rec) = track_bytes(tl).and_then(|t| t.checked_add(POINT_HEAD)) else {
                break;
            };
            let Some(record) = avail.get(p..p + rec) else {
                break;
            };
            let index = first_index + n as u64;
            let xyz = [le_f64(head, 8), le_f64(head, 16), le_f64(head, 24)];
            if !(xyz[0].is_finite() && xyz[1].is_finite() && xyz[2].is_finite()) {
                return Err(IoError::NonFinite {
                    path: src.path.clone(),
                    index,
                    value: format!("{xyz:?} at byte {}", src.offset() + p as u64 + 8),
                });
            }
            if !images.is_unchecked() {
                let track = &record[POINT_HEAD..];
                for (k, el) in track.chunks_exact(TRACK_EL).enumerate() {
                    let image_id = le_u32(el, 0);
                    let idx = le_u32(el, 4);
                    if !images.contains(image_id, idx) {
                        let at = src.offset() + (p + POINT_HEAD + k * TRACK_EL) as u64;
                        return Err(track_error(
                            &src.path,
                            Location::Byte(at),
                            le_u64(head, 0),
                            image_id,
                            idx,
                            images,
                        ));
                    }
                }
            }
            let track = &record[POINT_HEAD..];
            images_of.push(track_sample(
                track.chunks_exact(TRACK_EL).map(|el| le_u32(el, 0)),
                &mut scratch,
            ));
            buf.xyz.push(xyz);
            buf.point_id.push(le_u64(head, 0));
            color.push([head[32], head[33], head[34]]);
            error.push(le_f64(head, 35));
            track_len.push(u32::try_from(tl).unwrap_or(u32::MAX));
            p += rec;
            n += 1;
        }
        src.consume(p);
        if n < want {
            // The next record is not wholly in the buffer: make it so.
            let head = src.need(POINT_HEAD, "3-D point")?;
            let (id, tl) = (le_u64(head, 0), le_u64(head, 43));
            let room = src.remaining() - POINT_HEAD as u64;
            let Some(tb) = track_bytes(tl).filter(|t| (*t as u64) <= room) else {
                return Err(IoError::Truncated {
                    path: src.path.clone(),
                    at: Location::Byte(src.offset() + 43),
                    what: format!(
                        "point {id} announces a track of {tl} elements but only {room} bytes remain"
                    ),
                });
            };
            if u32::try_from(tl).is_err() {
                return Err(
                    src.parse_err(src.offset() + 43, format!("track length {tl} is absurd"))
                );
            }
            src.need(POINT_HEAD + tb, "3-D point track")?;
        }
    }
    *left -= n as u64;
    Ok(n)
}

/// Bytes of a binary track of `len` elements, `None` if that overflows.
fn track_bytes(len: u64) -> Option<usize> {
    len.checked_mul(TRACK_EL as u64)
        .and_then(|b| usize::try_from(b).ok())
}

/// Parses up to `max_points` text points into `buf`.
#[allow(clippy::too_many_arguments)]
fn read_points_chunk_text(
    lines: &mut TextLines,
    track: &mut Vec<TrackElement>,
    tally: &mut PointsTally,
    images_txt: &Path,
    images: &ImageTable,
    first_index: u64,
    buf: &mut Cloud,
    max_points: usize,
) -> Result<usize, IoError> {
    let mut n = 0;
    let mut scratch = Vec::new();
    while n < max_points {
        let Some(line) = lines.next_data_line()? else {
            lines.check_declared(first_index + n as u64, "points")?;
            check_points_end(lines, tally, track, images_txt)?;
            break;
        };
        let (id, xyz, rgb, error) = parse_point_line(line.text, track).map_err(|m| line.err(m))?;
        tally.add(id, track.len());
        if !xyz.iter().all(|v| v.is_finite()) {
            return Err(IoError::NonFinite {
                path: line.path.to_path_buf(),
                index: first_index + n as u64,
                value: format!("{xyz:?} at line {}", line.no),
            });
        }
        for t in track.iter() {
            if !images.contains(t.image_id, t.point2d_idx) {
                return Err(track_error(
                    line.path,
                    Location::Line(line.no),
                    id,
                    t.image_id,
                    t.point2d_idx,
                    images,
                ));
            }
        }
        buf.track_images
            .get_or_insert_with(Vec::new)
            .push(track_sample(track.iter().map(|t| t.image_id), &mut scratch));
        buf.xyz.push(xyz);
        buf.point_id.push(id);
        buf.color.get_or_insert_with(Vec::new).push(rgb);
        buf.track_len
            .get_or_insert_with(Vec::new)
            .push(u32::try_from(track.len()).unwrap_or(u32::MAX));
        if let Some(f) = buf.extra.first_mut() {
            f.values.push(error);
        }
        n += 1;
    }
    Ok(n)
}

/// The error for a track element naming a missing image or a keypoint past its image's.
fn track_error(
    path: &Path,
    at: Location,
    point_id: u64,
    image_id: u32,
    idx: u32,
    images: &ImageTable,
) -> IoError {
    let msg = match images.keypoints(image_id) {
        None => format!("point {point_id}: track names image {image_id}, which is not in the model's images"),
        Some(n) => format!(
            "point {point_id}: track names keypoint {idx} of image {image_id}, which has only {n} keypoints"
        ),
    };
    IoError::Parse {
        path: path.to_path_buf(),
        at,
        msg,
    }
}

/// Image ids and keypoint counts, to check tracks against.
enum ImageTable {
    /// `dense[id]` = keypoints + 1, 0 for an absent image.
    Dense(Vec<u64>),
    /// `(id, keypoints)` sorted by id, for sparse ids.
    Sparse(Vec<(u32, u64)>),
    /// No images file: tracks are not checked.
    Unchecked,
}

impl ImageTable {
    fn from_pairs(mut pairs: Vec<(u32, u64)>) -> Self {
        pairs.sort_unstable();
        let max_id = pairs.last().map_or(0, |p| p.0 as usize);
        // Dense lookups are the fast path; keep their memory bounded (at most 32 MiB, and
        // not much more than the sparse table would take).
        if max_id < (1 << 22) && (max_id < (1 << 16) || max_id <= 16 * pairs.len()) {
            let mut dense = vec![0u64; max_id + 1];
            for (id, n) in pairs {
                dense[id as usize] = n.saturating_add(1);
            }
            ImageTable::Dense(dense)
        } else {
            ImageTable::Sparse(pairs)
        }
    }

    fn from_images(images: &BTreeMap<u32, Image>) -> Self {
        Self::from_pairs(
            images
                .values()
                .map(|i| (i.id, i.points2d.len() as u64))
                .collect(),
        )
    }

    /// Reads image ids and keypoint counts from `images.bin`, seeking over the keypoints.
    fn scan_binary(path: &Path) -> Result<Self, IoError> {
        let mut src = BinSource::open(path)?;
        let count = src.u64("image count")?;
        src.check_count(count, IMAGE_MIN, "images")?;
        let mut pairs = Vec::with_capacity(count as usize);
        let mut seen = HashSet::with_capacity(count as usize);
        for i in 0..count {
            let head = read_image_head(&mut src, i)?;
            if !seen.insert(head.id) {
                return Err(src.parse_err(head.at, format!("duplicate image id {}", head.id)));
            }
            src.skip(head.keypoints * KEYPOINT as u64, "keypoints")?;
            pairs.push((head.id, head.keypoints));
        }
        src.expect_end("the last image")?;
        Ok(Self::from_pairs(pairs))
    }

    /// Reads image ids and keypoint counts from `images.txt` (keypoints are counted, not
    /// parsed).
    fn scan_text(path: &Path) -> Result<Self, IoError> {
        let mut lines = TextLines::open(path)?;
        let mut pairs = Vec::new();
        let mut seen = HashSet::new();
        while let Some(line) = lines.next_data_line()? {
            let first = line.text.split_ascii_whitespace().next().unwrap_or("");
            let id: u32 = first
                .parse()
                .map_err(|_| line.err(format!("expected IMAGE_ID, got {first:?}")))?;
            if !seen.insert(id) {
                return Err(line.err(format!("duplicate image id {id}")));
            }
            let n = match lines.next_line()? {
                None => 0,
                Some(pts) => {
                    let tokens = pts.text.split_ascii_whitespace().count();
                    if tokens % 3 != 0 {
                        return Err(pts.err(format!(
                            "POINTS2D of image {id} has {tokens} fields, not a multiple of 3 (X, Y, POINT3D_ID)"
                        )));
                    }
                    (tokens / 3) as u64
                }
            };
            pairs.push((id, n));
        }
        lines.check_declared(pairs.len() as u64, "images")?;
        Ok(Self::from_pairs(pairs))
    }

    fn is_unchecked(&self) -> bool {
        matches!(self, ImageTable::Unchecked)
    }

    /// Whether image `id` exists and has a keypoint `idx`.
    #[inline]
    fn contains(&self, id: u32, idx: u32) -> bool {
        match self {
            // n1 = keypoints + 1 (0: absent), so idx < keypoints <=> idx + 1 < n1.
            ImageTable::Dense(d) => d.get(id as usize).is_some_and(|&n1| (idx as u64) + 1 < n1),
            ImageTable::Sparse(_) => self.keypoints(id).is_some_and(|n| (idx as u64) < n),
            ImageTable::Unchecked => true,
        }
    }

    /// Keypoints of image `id`, `None` if it is absent.
    fn keypoints(&self, id: u32) -> Option<u64> {
        match self {
            ImageTable::Dense(d) => d.get(id as usize).and_then(|&n1| n1.checked_sub(1)),
            ImageTable::Sparse(s) => s.binary_search_by_key(&id, |p| p.0).ok().map(|i| s[i].1),
            ImageTable::Unchecked => None,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Binary reading

/// A binary file read through one large buffer, handing out contiguous byte slices.
struct BinSource {
    file: File,
    path: PathBuf,
    /// File length, bytes.
    len: u64,
    buf: Vec<u8>,
    /// Valid bytes are `buf[start..end]`; `buf[0]` is at file offset `buf_offset`.
    start: usize,
    end: usize,
    buf_offset: u64,
    /// Set once [`Self::skip`] has sought past the buffer (a scan over records whose bulk is
    /// skipped, such as the keypoints of `images.bin`): refills then read only
    /// [`SPARSE_READ_BYTES`] (or what is needed), not a whole buffer of bytes that the next
    /// skip would throw away.
    sparse: bool,
}

/// Bytes a refill reads in sparse mode (see [`BinSource::sparse`]).
const SPARSE_READ_BYTES: usize = 4096;

impl BinSource {
    fn open(path: &Path) -> Result<Self, IoError> {
        let file = File::open(path).map_err(|source| IoError::Open {
            path: path.into(),
            source,
        })?;
        let len = file
            .metadata()
            .map_err(|source| IoError::Open {
                path: path.into(),
                source,
            })?
            .len();
        Ok(BinSource {
            file,
            path: path.into(),
            len,
            buf: vec![0; READ_BUF_BYTES],
            start: 0,
            end: 0,
            buf_offset: 0,
            sparse: false,
        })
    }

    /// File offset of the next unread byte.
    fn offset(&self) -> u64 {
        self.buf_offset + self.start as u64
    }

    /// Bytes left in the file after [`Self::offset`].
    fn remaining(&self) -> u64 {
        self.len.saturating_sub(self.offset())
    }

    /// The buffered, unread bytes.
    fn avail(&self) -> &[u8] {
        &self.buf[self.start..self.end]
    }

    fn consume(&mut self, n: usize) {
        self.start = (self.start + n).min(self.end);
    }

    /// Makes at least `n` bytes available and returns the first `n` (not consumed). The
    /// caller bounds `n` by [`Self::remaining`] or a constant, so the buffer never grows
    /// beyond what the file holds.
    fn need(&mut self, n: usize, what: &str) -> Result<&[u8], IoError> {
        if self.end - self.start < n {
            if n as u64 > self.remaining() {
                return Err(IoError::Truncated {
                    path: self.path.clone(),
                    at: Location::Byte(self.offset()),
                    what: format!("{what} needs {n} bytes, {} left", self.remaining()),
                });
            }
            self.buf.copy_within(self.start..self.end, 0);
            self.buf_offset += self.start as u64;
            self.end -= self.start;
            self.start = 0;
            if self.buf.len() < n {
                self.buf.resize(n, 0);
            }
            let limit = if self.sparse {
                n.max(SPARSE_READ_BYTES).min(self.buf.len())
            } else {
                self.buf.len()
            };
            while self.end < n {
                let got = loop {
                    match self.file.read(&mut self.buf[self.end..limit]) {
                        Ok(k) => break k,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(source) => {
                            return Err(IoError::Read {
                                path: self.path.clone(),
                                at: Location::Byte(self.buf_offset + self.end as u64),
                                source,
                            })
                        }
                    }
                };
                if got == 0 {
                    // The file shrank under us.
                    return Err(IoError::Truncated {
                        path: self.path.clone(),
                        at: Location::Byte(self.buf_offset + self.end as u64),
                        what: format!("{what}: unexpected end of file"),
                    });
                }
                self.end += got;
            }
        }
        Ok(&self.buf[self.start..self.start + n])
    }

    /// Reads `N` bytes.
    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], IoError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.need(N, what)?);
        self.consume(N);
        Ok(a)
    }

    fn u64(&mut self, what: &str) -> Result<u64, IoError> {
        self.array::<8>(what).map(u64::from_le_bytes)
    }

    /// Skips `n` bytes, seeking when they are not buffered.
    fn skip(&mut self, n: u64, what: &str) -> Result<(), IoError> {
        if n > self.remaining() {
            return Err(IoError::Truncated {
                path: self.path.clone(),
                at: Location::Byte(self.offset()),
                what: format!("{what} need {n} bytes, {} left", self.remaining()),
            });
        }
        let buffered = (self.end - self.start) as u64;
        if n <= buffered {
            self.start += n as usize;
            return Ok(());
        }
        let target = self.offset() + n;
        self.file
            .seek(SeekFrom::Start(target))
            .map_err(|source| IoError::Read {
                path: self.path.clone(),
                at: Location::Byte(target),
                source,
            })?;
        self.buf_offset = target;
        self.start = 0;
        self.end = 0;
        self.sparse = true;
        Ok(())
    }

    /// Checks that `count` records of at least `min_record` bytes fit in the rest of the file.
    fn check_count(&self, count: u64, min_record: usize, what: &str) -> Result<(), IoError> {
        let room = self.remaining() / min_record as u64;
        if count > room {
            return Err(self.parse_err(
                self.offset() - 8,
                format!(
                    "header announces {count} {what} but the file can hold at most {room} ({} bytes each at least)",
                    min_record
                ),
            ));
        }
        Ok(())
    }

    /// Fails if bytes are left after the last announced record.
    fn expect_end(&self, after: &str) -> Result<(), IoError> {
        let left = self.remaining();
        if left > 0 {
            return Err(self.parse_err(
                self.offset(),
                format!("{left} unexpected bytes after {after} (does the header's count lie?)"),
            ));
        }
        Ok(())
    }

    fn parse_err(&self, at: u64, msg: String) -> IoError {
        IoError::Parse {
            path: self.path.clone(),
            at: Location::Byte(at),
            msg,
        }
    }
}

// Little-endian decoders on a slice whose length the caller has checked.
#[inline(always)]
fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

#[inline(always)]
fn le_f64(b: &[u8], at: usize) -> f64 {
    f64::from_bits(le_u64(b, at))
}

#[inline(always)]
fn le_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn read_cameras_binary(path: &Path) -> Result<BTreeMap<u32, Camera>, IoError> {
    let mut src = BinSource::open(path)?;
    let count = src.u64("camera count")?;
    // The smallest model takes 3 parameters.
    src.check_count(count, CAMERA_HEAD + 3 * 8, "cameras")?;
    let mut cameras = BTreeMap::new();
    for i in 0..count {
        let at = src.offset();
        let head = src.need(CAMERA_HEAD, "camera")?;
        let id = le_u32(head, 0);
        let model_id = le_u32(head, 4) as i32;
        let width = le_u64(head, 8);
        let height = le_u64(head, 16);
        src.consume(CAMERA_HEAD);
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            src.parse_err(
                at + 4,
                format!("camera {id} (record {i}): unknown camera model id {model_id} (citydiff knows 0-10)"),
            )
        })?;
        let n = model.num_params();
        let raw = src.need(8 * n, "camera parameters")?;
        let params: Vec<f64> = (0..n).map(|k| le_f64(raw, 8 * k)).collect();
        src.consume(8 * n);
        let camera = Camera {
            id,
            model,
            width,
            height,
            params,
        };
        camera.validate().map_err(|m| src.parse_err(at, m))?;
        if cameras.insert(id, camera).is_some() {
            return Err(src.parse_err(at, format!("duplicate camera id {id}")));
        }
    }
    src.expect_end("the last camera")?;
    Ok(cameras)
}

/// The fixed part of a binary image record, name and keypoint count.
struct ImageHead {
    id: u32,
    pose: Pose,
    camera_id: u32,
    name: String,
    keypoints: u64,
    /// File offset of the record.
    at: u64,
}

fn read_image_head(src: &mut BinSource, record: u64) -> Result<ImageHead, IoError> {
    let at = src.offset();
    let head = src.need(IMAGE_HEAD, "image")?;
    let id = le_u32(head, 0);
    let mut v = [0.0f64; 7];
    for (k, x) in v.iter_mut().enumerate() {
        *x = le_f64(head, 4 + 8 * k);
    }
    let camera_id = le_u32(head, 60);
    src.consume(IMAGE_HEAD);
    let pose = Pose {
        qvec: [v[0], v[1], v[2], v[3]],
        tvec: [v[4], v[5], v[6]],
    };
    check_pose(&pose)
        .map_err(|m| src.parse_err(at + 4, format!("image {id} (record {record}): {m}")))?;
    // The name runs to a NUL.
    let name_at = src.offset();
    let name_len = loop {
        if let Some(k) = src.avail().iter().position(|&b| b == 0) {
            break k;
        }
        let have = src.avail().len();
        if have >= MAX_NAME_BYTES {
            return Err(src.parse_err(
                name_at,
                format!("image {id}: name longer than {MAX_NAME_BYTES} bytes (no NUL)"),
            ));
        }
        if have as u64 >= src.remaining() {
            return Err(IoError::Truncated {
                path: src.path.clone(),
                at: Location::Byte(name_at),
                what: format!("image {id}: name has no NUL terminator"),
            });
        }
        src.need(have + 1, "image name")?;
    };
    let name = std::str::from_utf8(&src.avail()[..name_len])
        .map_err(|e| {
            src.parse_err(
                name_at + e.valid_up_to() as u64,
                format!("image {id}: name is not UTF-8"),
            )
        })?
        .to_string();
    src.consume(name_len + 1);
    let keypoints = src.u64("keypoint count")?;
    if keypoints > src.remaining() / KEYPOINT as u64 {
        return Err(IoError::Truncated {
            path: src.path.clone(),
            at: Location::Byte(src.offset() - 8),
            what: format!(
                "image {id} announces {keypoints} keypoints but only {} bytes remain",
                src.remaining()
            ),
        });
    }
    Ok(ImageHead {
        id,
        pose,
        camera_id,
        name,
        keypoints,
        at,
    })
}

fn check_pose(pose: &Pose) -> Result<(), String> {
    if !pose.qvec.iter().chain(&pose.tvec).all(|v| v.is_finite()) {
        return Err(format!(
            "pose is not finite (q {:?}, t {:?})",
            pose.qvec, pose.tvec
        ));
    }
    if pose.qvec.iter().map(|v| v * v).sum::<f64>() == 0.0 {
        return Err("rotation quaternion is zero".into());
    }
    Ok(())
}

/// Reads `images.bin`; without `keep_keypoints` the keypoints are skipped unread (the tile
/// store needs only the poses of city-sized models).
fn read_images_binary(
    path: &Path,
    cameras: &BTreeMap<u32, Camera>,
    keep_keypoints: bool,
    sink: &mut ImageSink<'_>,
) -> Result<(), IoError> {
    let mut src = BinSource::open(path)?;
    let count = src.u64("image count")?;
    src.check_count(count, IMAGE_MIN, "images")?;
    for i in 0..count {
        let head = read_image_head(&mut src, i)?;
        if !cameras.contains_key(&head.camera_id) {
            return Err(src.parse_err(
                head.at + 60,
                format!(
                    "image {} names camera {}, which is not in {CAMERAS_BIN}",
                    head.id, head.camera_id
                ),
            ));
        }
        let keypoints = if keep_keypoints {
            head.keypoints
        } else {
            src.skip(head.keypoints * KEYPOINT as u64, "keypoints")?;
            0
        };
        // Bounded by the file size (checked in `read_image_head`).
        let mut points2d = Vec::with_capacity(keypoints as usize);
        let mut left = keypoints as usize;
        while left > 0 {
            let k = left.min(READ_BUF_BYTES / KEYPOINT);
            let at = src.offset();
            let raw = src.need(k * KEYPOINT, "keypoints")?;
            for (j, kp) in raw.chunks_exact(KEYPOINT).enumerate() {
                let xy = [le_f64(kp, 0), le_f64(kp, 8)];
                if !(xy[0].is_finite() && xy[1].is_finite()) {
                    return Err(IoError::Parse {
                        path: src.path.clone(),
                        at: Location::Byte(at + (j * KEYPOINT) as u64),
                        msg: format!(
                            "image {}: keypoint {} is not finite ({xy:?})",
                            head.id,
                            points2d.len()
                        ),
                    });
                }
                let id = le_u64(kp, 16);
                points2d.push(Observation {
                    xy,
                    point3d_id: (id != NO_POINT3D).then_some(id),
                });
            }
            src.consume(k * KEYPOINT);
            left -= k;
        }
        let image = Image {
            id: head.id,
            pose: head.pose,
            camera_id: head.camera_id,
            name: head.name,
            points2d,
        };
        sink(image).map_err(|msg| src.parse_err(head.at, msg))?;
    }
    src.expect_end("the last image")
}

fn read_points_binary(path: &Path, images: &ImageTable) -> Result<Vec<Point3D>, IoError> {
    let mut src = BinSource::open(path)?;
    let count = src.u64("point count")?;
    src.check_count(count, POINT_HEAD, "points")?;
    let mut points = Vec::with_capacity(count as usize);
    let mut ids = HashSet::with_capacity(count as usize);
    for index in 0..count {
        let at = src.offset();
        let head = src.need(POINT_HEAD, "3-D point")?;
        let id = le_u64(head, 0);
        let xyz = [le_f64(head, 8), le_f64(head, 16), le_f64(head, 24)];
        let rgb = [head[32], head[33], head[34]];
        let error = le_f64(head, 35);
        let tl = le_u64(head, 43);
        src.consume(POINT_HEAD);
        if !xyz.iter().all(|v| v.is_finite()) {
            return Err(IoError::NonFinite {
                path: src.path.clone(),
                index,
                value: format!("{xyz:?} at byte {}", at + 8),
            });
        }
        if id == NO_POINT3D || !ids.insert(id) {
            return Err(src.parse_err(at, format!("point id {id} is a duplicate or invalid")));
        }
        if tl > src.remaining() / TRACK_EL as u64 {
            return Err(IoError::Truncated {
                path: src.path.clone(),
                at: Location::Byte(at + 43),
                what: format!(
                    "point {id} announces a track of {tl} elements but only {} bytes remain",
                    src.remaining()
                ),
            });
        }
        let mut track = Vec::with_capacity(tl as usize);
        let mut left = tl as usize;
        while left > 0 {
            let k = left.min(READ_BUF_BYTES / TRACK_EL);
            let el_at = src.offset();
            let raw = src.need(k * TRACK_EL, "track")?;
            for (j, el) in raw.chunks_exact(TRACK_EL).enumerate() {
                let t = TrackElement {
                    image_id: le_u32(el, 0),
                    point2d_idx: le_u32(el, 4),
                };
                if !images.contains(t.image_id, t.point2d_idx) {
                    let loc = Location::Byte(el_at + (j * TRACK_EL) as u64);
                    return Err(track_error(
                        &src.path,
                        loc,
                        id,
                        t.image_id,
                        t.point2d_idx,
                        images,
                    ));
                }
                track.push(t);
            }
            src.consume(k * TRACK_EL);
            left -= k;
        }
        points.push(Point3D {
            id,
            xyz,
            rgb,
            error,
            track,
        });
    }
    src.expect_end("the last point")?;
    Ok(points)
}

// ---------------------------------------------------------------------------------------
// Text reading

/// A text file read line by line, with line numbers and UTF-8 checks.
struct TextLines {
    reader: BufReader<File>,
    path: PathBuf,
    /// 1-based number of the line last read.
    no: u64,
    /// The line last read, untrimmed (its allocation is reused).
    line: String,
    /// The first `# Number of ...: N` comment COLMAP writes in a header: its line and N.
    declared: Option<(u64, u64)>,
    /// The `mean track length: M` of that comment (`points3D.txt`): M as written.
    declared_mean: Option<String>,
    /// Whether the line last read ended with a newline (COLMAP ends every line with one).
    newline: bool,
}

/// One line of a [`TextLines`], trimmed.
struct Line<'a> {
    text: &'a str,
    no: u64,
    path: &'a Path,
}

impl Line<'_> {
    fn err(&self, msg: String) -> IoError {
        IoError::Parse {
            path: self.path.to_path_buf(),
            at: Location::Line(self.no),
            msg,
        }
    }
}

impl TextLines {
    fn open(path: &Path) -> Result<Self, IoError> {
        let file = File::open(path).map_err(|source| IoError::Open {
            path: path.into(),
            source,
        })?;
        Ok(TextLines {
            reader: BufReader::with_capacity(READ_BUF_BYTES, file),
            path: path.into(),
            no: 0,
            line: String::new(),
            declared: None,
            declared_mean: None,
            newline: true,
        })
    }

    /// Refuses a file that holds fewer records (`held`, of `what`: "cameras", "images",
    /// "points") than its header comment declares: COLMAP writes the count, and a file cut
    /// at a line's end would otherwise be read as a smaller model, or blamed on the file
    /// that names what it lost. More than declared is accepted (see the module docs).
    fn check_declared(&self, held: u64, what: &str) -> Result<(), IoError> {
        match self.declared {
            Some((line, n)) if held < n => Err(IoError::Truncated {
                path: self.path.clone(),
                at: Location::Line(self.no),
                what: format!(
                    "{held} {what} where its header (line {line}) declares {n}; if {what} were \
                     removed on purpose, write their new count there"
                ),
            }),
            _ => Ok(()),
        }
    }

    /// Reads the next line into `self.line`; `false` at the end of the file.
    fn advance(&mut self) -> Result<bool, IoError> {
        let mut bytes = std::mem::take(&mut self.line).into_bytes();
        bytes.clear();
        let n = self
            .reader
            .read_until(b'\n', &mut bytes)
            .map_err(|source| IoError::Read {
                path: self.path.clone(),
                at: Location::Line(self.no + 1),
                source,
            })?;
        if n == 0 {
            return Ok(false);
        }
        self.newline = bytes.last() == Some(&b'\n');
        self.no += 1;
        self.line = String::from_utf8(bytes).map_err(|e| IoError::Parse {
            path: self.path.clone(),
            at: Location::Line(self.no),
            msg: format!(
                "not UTF-8 text (invalid byte at column {})",
                e.utf8_error().valid_up_to() + 1
            ),
        })?;
        Ok(true)
    }

    fn current(&self) -> Line<'_> {
        Line {
            text: trim_blank(&self.line),
            no: self.no,
            path: &self.path,
        }
    }

    /// The next line, trimmed; `None` at the end of the file.
    fn next_line(&mut self) -> Result<Option<Line<'_>>, IoError> {
        Ok(if self.advance()? {
            Some(self.current())
        } else {
            None
        })
    }

    /// The next line that is neither blank nor a `#` comment (as COLMAP skips them).
    fn next_data_line(&mut self) -> Result<Option<Line<'_>>, IoError> {
        loop {
            if !self.advance()? {
                return Ok(None);
            }
            let t = trim_blank(&self.line);
            if !(t.is_empty() || t.starts_with('#')) {
                return Ok(Some(self.current()));
            }
            if self.declared.is_none() {
                self.declared = declared_count(t).map(|n| (self.no, n));
                self.declared_mean = t
                    .split_once("mean track length:")
                    .map(|(_, m)| m.trim().to_string());
            }
        }
    }
}

/// Trims the blanks COLMAP's `StringTrim` trims (ASCII whitespace and vertical tab).
fn trim_blank(s: &str) -> &str {
    s.trim_matches(|c: char| c.is_ascii() && is_blank(c as u8))
}

fn is_blank(b: u8) -> bool {
    b.is_ascii_whitespace() || b == 0x0b
}

/// Counts the lines of a text file that are neither blank nor `#` comments, quickly.
/// N of a header comment `# Number of <things>: N[, ...]`, as COLMAP writes it.
fn declared_count(comment: &str) -> Option<u64> {
    let rest = comment
        .strip_prefix('#')?
        .trim_start()
        .strip_prefix("Number of ")?;
    let (_, n) = rest.split_once(':')?;
    n.split(',').next()?.trim().parse().ok()
}

fn count_data_lines(path: &Path) -> Result<u64, IoError> {
    let mut file = File::open(path).map_err(|source| IoError::Open {
        path: path.into(),
        source,
    })?;
    let mut buf = vec![0u8; READ_BUF_BYTES];
    let mut count = 0u64;
    // 0: at line start (in leading blanks), 1: in a data line, 2: in a comment line.
    let mut state = 0u8;
    let mut offset = 0u64;
    loop {
        let n = match file.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(source) => {
                return Err(IoError::Read {
                    path: path.into(),
                    at: Location::Byte(offset),
                    source,
                })
            }
        };
        for &b in &buf[..n] {
            if b == b'\n' {
                state = 0;
            } else if state == 0 && !is_blank(b) {
                if b == b'#' {
                    state = 2;
                } else {
                    state = 1;
                    count += 1;
                }
            }
        }
        offset += n as u64;
    }
    Ok(count)
}

/// Parses the next whitespace-separated field of a line.
fn field<'a, T: std::str::FromStr>(
    tokens: &mut impl Iterator<Item = &'a str>,
    name: &str,
) -> Result<T, String> {
    let tok = tokens.next().ok_or_else(|| format!("missing {name}"))?;
    tok.parse().map_err(|_| format!("bad {name} {tok:?}"))
}

fn finite(v: f64, name: &str) -> Result<f64, String> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{name} is not finite ({v})"))
    }
}

fn read_cameras_text(path: &Path) -> Result<BTreeMap<u32, Camera>, IoError> {
    let mut lines = TextLines::open(path)?;
    let mut cameras = BTreeMap::new();
    while let Some(line) = lines.next_data_line()? {
        let parse = || -> Result<Camera, String> {
            let mut t = line.text.split_ascii_whitespace();
            let id: u32 = field(&mut t, "CAMERA_ID")?;
            let name: &str = t.next().ok_or("missing MODEL")?;
            let model = CameraModel::from_name(name)
                .ok_or_else(|| format!("unknown camera model {name:?}"))?;
            let width: u64 = field(&mut t, "WIDTH")?;
            let height: u64 = field(&mut t, "HEIGHT")?;
            let params = t
                .map(|p| p.parse::<f64>().map_err(|_| format!("bad parameter {p:?}")))
                .collect::<Result<Vec<f64>, String>>()?;
            let camera = Camera {
                id,
                model,
                width,
                height,
                params,
            };
            camera.validate()?;
            Ok(camera)
        };
        let camera = parse().map_err(|m| line.err(m))?;
        let id = camera.id;
        if cameras.insert(id, camera).is_some() {
            return Err(line.err(format!("duplicate camera id {id}")));
        }
    }
    lines.check_declared(cameras.len() as u64, "cameras")?;
    Ok(cameras)
}

/// Reads `images.txt`; without `keep_keypoints` every keypoint line is still parsed and
/// checked, into one reused buffer, but not kept (a city's keypoints outweigh its poses by
/// three orders of magnitude).
fn read_images_text(
    path: &Path,
    cameras: &BTreeMap<u32, Camera>,
    keep_keypoints: bool,
    sink: &mut ImageSink<'_>,
) -> Result<(), IoError> {
    let mut lines = TextLines::open(path)?;
    let mut scratch = Vec::new();
    let mut held = 0u64;
    loop {
        let (mut image, image_line) = {
            let Some(line) = lines.next_data_line()? else {
                break;
            };
            let parse = || -> Result<Image, String> {
                let mut t = line.text.split_ascii_whitespace();
                let id: u32 = field(&mut t, "IMAGE_ID")?;
                let mut v = [0.0f64; 7];
                for (k, name) in ["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"]
                    .iter()
                    .enumerate()
                {
                    v[k] = field(&mut t, name)?;
                }
                let pose = Pose {
                    qvec: [v[0], v[1], v[2], v[3]],
                    tvec: [v[4], v[5], v[6]],
                };
                check_pose(&pose).map_err(|m| format!("image {id}: {m}"))?;
                let camera_id: u32 = field(&mut t, "CAMERA_ID")?;
                // COLMAP reads one token; the rest of the line keeps names other writers
                // made with spaces.
                let name = t.collect::<Vec<_>>().join(" ");
                if name.is_empty() {
                    return Err("missing NAME".into());
                }
                if !cameras.contains_key(&camera_id) {
                    return Err(format!(
                        "image {id} names camera {camera_id}, which is not in {CAMERAS_TXT}"
                    ));
                }
                Ok(Image {
                    id,
                    pose,
                    camera_id,
                    name,
                    points2d: Vec::new(),
                })
            };
            (parse().map_err(|m| line.err(m))?, line.no)
        };
        // The keypoint line follows directly (empty for none); at the end of the file it may
        // be missing, as COLMAP allows.
        if let Some(line) = lines.next_line()? {
            let out = if keep_keypoints {
                &mut image.points2d
            } else {
                scratch.clear();
                &mut scratch
            };
            parse_keypoints(line.text, out)
                .map_err(|m| line.err(format!("image {}: {m}", image.id)))?;
        }
        sink(image).map_err(|msg| IoError::Parse {
            path: path.into(),
            at: Location::Line(image_line),
            msg,
        })?;
        held += 1;
    }
    lines.check_declared(held, "images")?;
    Ok(())
}

/// Where the image readers put each image they parse; `Err(msg)` stops the read with `msg`
/// at that image's position in the file.
type ImageSink<'a> = dyn FnMut(Image) -> Result<(), String> + 'a;

/// Passes each image of `images.bin` (`binary`) or `images.txt` to `sink`, with its
/// keypoints if `keep_keypoints`.
fn for_each_image(
    path: &Path,
    cameras: &BTreeMap<u32, Camera>,
    binary: bool,
    keep_keypoints: bool,
    sink: &mut ImageSink<'_>,
) -> Result<(), IoError> {
    if binary {
        read_images_binary(path, cameras, keep_keypoints, sink)
    } else {
        read_images_text(path, cameras, keep_keypoints, sink)
    }
}

/// Reads `images.bin` (`binary`) or `images.txt` into a map by id, refusing duplicate ids.
fn read_images(
    path: &Path,
    cameras: &BTreeMap<u32, Camera>,
    binary: bool,
) -> Result<BTreeMap<u32, Image>, IoError> {
    let mut images = BTreeMap::new();
    let mut sink = |image: Image| {
        let id = image.id;
        match images.insert(id, image) {
            Some(_) => Err(format!("duplicate image id {id}")),
            None => Ok(()),
        }
    };
    for_each_image(path, cameras, binary, true, &mut sink)?;
    Ok(images)
}

fn parse_keypoints(text: &str, out: &mut Vec<Observation>) -> Result<(), String> {
    let mut t = text.split_ascii_whitespace();
    while let Some(xs) = t.next() {
        let k = out.len();
        let x = finite(
            xs.parse()
                .map_err(|_| format!("bad X of keypoint {k}: {xs:?}"))?,
            "X",
        )?;
        let y = finite(field(&mut t, "Y")?, "Y")?;
        let id = t
            .next()
            .ok_or_else(|| format!("keypoint {k} has no POINT3D_ID"))?;
        let point3d_id = if id == "-1" {
            None
        } else {
            Some(
                id.parse::<u64>()
                    .map_err(|_| format!("bad POINT3D_ID of keypoint {k}: {id:?}"))?,
            )
        };
        out.push(Observation {
            xy: [x, y],
            point3d_id,
        });
    }
    Ok(())
}

/// Parses a `points3D.txt` line; the track goes to `track` (cleared first).
fn parse_point_line(
    text: &str,
    track: &mut Vec<TrackElement>,
) -> Result<(u64, [f64; 3], [u8; 3], f64), String> {
    let mut t = text.split_ascii_whitespace();
    let id: u64 = field(&mut t, "POINT3D_ID")?;
    let xyz = [
        field(&mut t, "X")?,
        field(&mut t, "Y")?,
        field(&mut t, "Z")?,
    ];
    let rgb = [
        field(&mut t, "R")?,
        field(&mut t, "G")?,
        field(&mut t, "B")?,
    ];
    let error: f64 = field(&mut t, "ERROR")?;
    track.clear();
    while let Some(img) = t.next() {
        let image_id = img
            .parse()
            .map_err(|_| format!("bad IMAGE_ID in track: {img:?}"))?;
        let point2d_idx = field(&mut t, "POINT2D_IDX")
            .map_err(|m| format!("track element {} of point {id}: {m}", track.len()))?;
        track.push(TrackElement {
            image_id,
            point2d_idx,
        });
    }
    Ok((id, xyz, rgb, error))
}

fn read_points_text(path: &Path, images: &ImageTable) -> Result<Vec<Point3D>, IoError> {
    let mut lines = TextLines::open(path)?;
    let mut points = Vec::new();
    let mut ids = HashSet::new();
    let mut track = Vec::new();
    let mut tally = PointsTally::default();
    while let Some(line) = lines.next_data_line()? {
        let (id, xyz, rgb, error) =
            parse_point_line(line.text, &mut track).map_err(|m| line.err(m))?;
        tally.add(id, track.len());
        if !xyz.iter().all(|v| v.is_finite()) {
            return Err(IoError::NonFinite {
                path: path.into(),
                index: points.len() as u64,
                value: format!("{xyz:?} at line {}", line.no),
            });
        }
        if id == NO_POINT3D || !ids.insert(id) {
            return Err(line.err(format!("point id {id} is a duplicate or invalid")));
        }
        for t in &track {
            if !images.contains(t.image_id, t.point2d_idx) {
                return Err(track_error(
                    path,
                    Location::Line(line.no),
                    id,
                    t.image_id,
                    t.point2d_idx,
                    images,
                ));
            }
        }
        points.push(Point3D {
            id,
            xyz,
            rgb,
            error,
            track: track.clone(),
        });
    }
    lines.check_declared(points.len() as u64, "points")?;
    check_points_end(&lines, &tally, &track, &path.with_file_name(IMAGES_TXT))?;
    Ok(points)
}

/// The points of a `points3D.txt` read so far, for [`check_points_end`].
#[derive(Debug, Default)]
struct PointsTally {
    points: u64,
    observations: u64,
    last_id: u64,
}

impl PointsTally {
    fn add(&mut self, id: u64, track_len: usize) {
        self.points += 1;
        self.observations += track_len as u64;
        self.last_id = id;
    }
}

/// A `points3D.txt` whose last line has no newline may have been cut inside that line (COLMAP
/// ends every line with one) where what is left still parses: a track cut after a whole
/// element, or inside a number, with the declared count still met. Such an end is checked
/// against the header's mean track length (where it is written precisely enough to tell one
/// observation) and the last point's track against `images_txt` (each element's keypoint must
/// name that point), and refused as truncated where either disagrees. A file that ends with a
/// newline is not checked: a model filtered by hand may carry a stale mean.
fn check_points_end(
    lines: &TextLines,
    tally: &PointsTally,
    last_track: &[TrackElement],
    images_txt: &Path,
) -> Result<(), IoError> {
    if lines.newline || tally.points == 0 {
        return Ok(());
    }
    let id = tally.last_id;
    let cut = |why: String| IoError::Truncated {
        path: lines.path.clone(),
        at: Location::Line(lines.no),
        what: format!(
            "its last line (point {id}) has no newline and {why}: the file is cut inside that \
             line; if it was edited by hand, end it with a newline"
        ),
    };
    if let Some(text) = &lines.declared_mean {
        if let Some((mean, tol)) = mean_and_tolerance(text) {
            let actual = tally.observations as f64 / tally.points as f64;
            // The mean resolves one observation: a count that differs by one or more differs
            // from it by more than its rounding.
            let resolves = 1.0 / (tally.points as f64) > 2.0 * tol;
            if resolves && (actual - mean).abs() > tol + 1e-12 * mean.abs() {
                return Err(cut(format!(
                    "the tracks hold {} observations, where the header's mean track length \
                     {text} gives {:.0}",
                    tally.observations,
                    mean * tally.points as f64
                )));
            }
        }
    }
    if images_txt.is_file() && !last_track.is_empty() {
        let owners = keypoint_owners(images_txt, last_track)?;
        for (t, owner) in last_track.iter().zip(owners) {
            if owner != Some(id) {
                let names = match owner {
                    Some(other) => format!("point {other}"),
                    None => "no point".into(),
                };
                return Err(cut(format!(
                    "its track element (image {}, keypoint {}) is a keypoint that {} gives to {names}",
                    t.image_id,
                    t.point2d_idx,
                    images_txt.display()
                )));
            }
        }
    }
    Ok(())
}

/// A mean as written (`3.22907`) and half a unit of its last digit; `None` if it does not
/// parse or is in exponent form.
fn mean_and_tolerance(text: &str) -> Option<(f64, f64)> {
    if text.contains(['e', 'E']) {
        return None;
    }
    let mean: f64 = text.parse().ok()?;
    let decimals = text.split_once('.').map_or(0, |(_, f)| f.len()) as i32;
    (mean.is_finite() && mean >= 0.0).then(|| (mean, 0.5 * 10f64.powi(-decimals)))
}

/// For each element of `track`, the 3-D point `images_txt` gives its keypoint (`None` where it
/// gives none: -1, a missing image or a keypoint past the image's).
fn keypoint_owners(images_txt: &Path, track: &[TrackElement]) -> Result<Vec<Option<u64>>, IoError> {
    let wanted: HashSet<u32> = track.iter().map(|t| t.image_id).collect();
    let mut owners: BTreeMap<(u32, u32), u64> = BTreeMap::new();
    let mut lines = TextLines::open(images_txt)?;
    while let Some(line) = lines.next_data_line()? {
        let first = line.text.split_ascii_whitespace().next().unwrap_or("");
        let image: Option<u32> = first.parse().ok();
        let Some(points) = lines.next_line()? else {
            break;
        };
        let Some(image) = image.filter(|i| wanted.contains(i)) else {
            continue;
        };
        let fields: Vec<&str> = points.text.split_ascii_whitespace().collect();
        for t in track.iter().filter(|t| t.image_id == image) {
            let at = 3 * t.point2d_idx as usize + 2;
            if let Some(p) = fields.get(at).and_then(|f| f.parse::<i64>().ok()) {
                if let Ok(p) = u64::try_from(p) {
                    owners.insert((image, t.point2d_idx), p);
                }
            }
        }
    }
    Ok(track
        .iter()
        .map(|t| owners.get(&(t.image_id, t.point2d_idx)).copied())
        .collect())
}

// ---------------------------------------------------------------------------------------
// Writing

fn create_dir(dir: &Path) -> Result<(), IoError> {
    std::fs::create_dir_all(dir).map_err(|source| IoError::Write {
        path: dir.into(),
        source,
    })
}

/// Refuses models COLMAP could not read back.
fn check_writable(model: &SfmModel, dir: &Path, text: bool) -> Result<(), IoError> {
    let refuse = |file: &str, msg: String| IoError::Write {
        path: dir.join(file),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, msg),
    };
    let (cameras, images) = if text {
        (CAMERAS_TXT, IMAGES_TXT)
    } else {
        (CAMERAS_BIN, IMAGES_BIN)
    };
    for (&id, c) in &model.cameras {
        if id != c.id {
            return Err(refuse(
                cameras,
                format!("camera keyed {id} has id {}", c.id),
            ));
        }
        if c.params.len() != c.model.num_params() {
            return Err(refuse(
                cameras,
                format!(
                    "camera {id}: model {} takes {} parameters, got {}",
                    c.model.name(),
                    c.model.num_params(),
                    c.params.len()
                ),
            ));
        }
    }
    for (&id, i) in &model.images {
        if id != i.id {
            return Err(refuse(images, format!("image keyed {id} has id {}", i.id)));
        }
        if text && (i.name.is_empty() || i.name.chars().any(char::is_whitespace)) {
            return Err(refuse(
                images,
                format!("image {id}: name {:?} is empty or has whitespace, which COLMAP's text format cannot hold", i.name),
            ));
        }
        if i.name.contains('\0') {
            return Err(refuse(
                images,
                format!("image {id}: name {:?} contains NUL", i.name),
            ));
        }
    }
    Ok(())
}

fn write_cameras_binary(model: &SfmModel, w: &mut impl Write) -> std::io::Result<()> {
    w.write_all(&(model.cameras.len() as u64).to_le_bytes())?;
    for c in model.cameras.values() {
        w.write_all(&c.id.to_le_bytes())?;
        w.write_all(&c.model.id().to_le_bytes())?;
        w.write_all(&c.width.to_le_bytes())?;
        w.write_all(&c.height.to_le_bytes())?;
        for p in &c.params {
            w.write_all(&p.to_le_bytes())?;
        }
    }
    Ok(())
}

fn write_images_binary(model: &SfmModel, w: &mut impl Write) -> std::io::Result<()> {
    w.write_all(&(model.images.len() as u64).to_le_bytes())?;
    let mut rec = Vec::new();
    for i in model.images.values() {
        rec.clear();
        rec.extend_from_slice(&i.id.to_le_bytes());
        for v in i.pose.qvec.iter().chain(&i.pose.tvec) {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        rec.extend_from_slice(&i.camera_id.to_le_bytes());
        rec.extend_from_slice(i.name.as_bytes());
        rec.push(0);
        rec.extend_from_slice(&(i.points2d.len() as u64).to_le_bytes());
        for o in &i.points2d {
            rec.extend_from_slice(&o.xy[0].to_le_bytes());
            rec.extend_from_slice(&o.xy[1].to_le_bytes());
            rec.extend_from_slice(&o.point3d_id.unwrap_or(NO_POINT3D).to_le_bytes());
        }
        w.write_all(&rec)?;
    }
    Ok(())
}

fn write_points_binary(model: &SfmModel, w: &mut impl Write) -> std::io::Result<()> {
    w.write_all(&(model.points.len() as u64).to_le_bytes())?;
    let mut rec = Vec::new();
    for p in &model.points {
        rec.clear();
        rec.extend_from_slice(&p.id.to_le_bytes());
        for v in &p.xyz {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        rec.extend_from_slice(&p.rgb);
        rec.extend_from_slice(&p.error.to_le_bytes());
        rec.extend_from_slice(&(p.track.len() as u64).to_le_bytes());
        for t in &p.track {
            rec.extend_from_slice(&t.image_id.to_le_bytes());
            rec.extend_from_slice(&t.point2d_idx.to_le_bytes());
        }
        w.write_all(&rec)?;
    }
    Ok(())
}

/// Appends `v` as C's `%.17g` (COLMAP writes with `precision(17)`): 17 significant digits,
/// trailing zeros dropped, exponent form below 1e-4 and from 1e17.
fn push_g17(out: &mut String, v: f64) {
    if v == 0.0 {
        out.push_str(if v.is_sign_negative() { "-0" } else { "0" });
        return;
    }
    if !v.is_finite() {
        out.push_str(if v.is_nan() {
            "nan"
        } else if v > 0.0 {
            "inf"
        } else {
            "-inf"
        });
        return;
    }
    let start = out.len();
    let _ = write!(out, "{v:.16e}");
    let Some(e_pos) = out[start..].find('e').map(|k| start + k) else {
        return;
    };
    let exp: i32 = out[e_pos + 1..].parse().unwrap_or(0);
    if (-4..17).contains(&exp) {
        out.truncate(start);
        let _ = write!(out, "{v:.*}", (16 - exp) as usize);
        strip_fraction_zeros(out, start);
    } else {
        out.truncate(e_pos);
        strip_fraction_zeros(out, start);
        let _ = write!(
            out,
            "e{}{:02}",
            if exp < 0 { '-' } else { '+' },
            exp.unsigned_abs()
        );
    }
}

/// Drops trailing zeros (and a trailing point) of the number written from `start`.
fn strip_fraction_zeros(out: &mut String, start: usize) {
    if out[start..].contains('.') {
        let keep = out.trim_end_matches('0').trim_end_matches('.').len();
        out.truncate(keep);
    }
}

/// A line buffer for the text writers.
struct LineBuf(String);

impl LineBuf {
    fn num(&mut self, v: f64) -> &mut Self {
        push_g17(&mut self.0, v);
        self.0.push(' ');
        self
    }
    fn int(&mut self, v: impl fmt::Display) -> &mut Self {
        let _ = write!(self.0, "{v} ");
        self
    }
    /// Writes the line without its trailing space (as COLMAP does), then clears it.
    fn flush_to(&mut self, w: &mut impl Write) -> std::io::Result<()> {
        if self.0.ends_with(' ') {
            self.0.pop();
        }
        self.0.push('\n');
        w.write_all(self.0.as_bytes())?;
        self.0.clear();
        Ok(())
    }
}

fn g17(v: f64) -> String {
    let mut s = String::new();
    push_g17(&mut s, v);
    s
}

fn write_cameras_text(model: &SfmModel, w: &mut impl Write) -> std::io::Result<()> {
    writeln!(w, "# Camera list with one line of data per camera:")?;
    writeln!(w, "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]")?;
    writeln!(w, "# Number of cameras: {}", model.cameras.len())?;
    let mut line = LineBuf(String::new());
    for c in model.cameras.values() {
        line.int(c.id)
            .int(c.model.name())
            .int(c.width)
            .int(c.height);
        for &p in &c.params {
            line.num(p);
        }
        line.flush_to(w)?;
    }
    Ok(())
}

/// Keypoints with a 3-D point over all images (COLMAP's `NumObservations`).
fn num_triangulated(model: &SfmModel) -> u64 {
    model
        .images
        .values()
        .map(|i| i.points2d.iter().filter(|o| o.point3d_id.is_some()).count() as u64)
        .sum()
}

fn write_images_text(model: &SfmModel, w: &mut impl Write) -> std::io::Result<()> {
    let n = model.images.len();
    let mean = if n == 0 {
        0.0
    } else {
        num_triangulated(model) as f64 / n as f64
    };
    writeln!(w, "# Image list with two lines of data per image:")?;
    writeln!(
        w,
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"
    )?;
    writeln!(w, "#   POINTS2D[] as (X, Y, POINT3D_ID)")?;
    writeln!(
        w,
        "# Number of images: {n}, mean observations per image: {}",
        g17(mean)
    )?;
    let mut line = LineBuf(String::new());
    for i in model.images.values() {
        line.int(i.id);
        for &v in i.pose.qvec.iter().chain(&i.pose.tvec) {
            line.num(v);
        }
        line.int(i.camera_id).int(&i.name).flush_to(w)?;
        for o in &i.points2d {
            line.num(o.xy[0]).num(o.xy[1]);
            match o.point3d_id {
                Some(id) => line.int(id),
                None => line.int(-1),
            };
        }
        line.flush_to(w)?;
    }
    Ok(())
}

fn write_points_text(model: &SfmModel, w: &mut impl Write) -> std::io::Result<()> {
    let n = model.points.len();
    let mean = if n == 0 {
        0.0
    } else {
        num_triangulated(model) as f64 / n as f64
    };
    writeln!(w, "# 3D point list with one line of data per point:")?;
    writeln!(
        w,
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"
    )?;
    writeln!(
        w,
        "# Number of points: {n}, mean track length: {}",
        g17(mean)
    )?;
    let mut line = LineBuf(String::new());
    for p in &model.points {
        line.int(p.id).num(p.xyz[0]).num(p.xyz[1]).num(p.xyz[2]);
        line.int(p.rgb[0]).int(p.rgb[1]).int(p.rgb[2]).num(p.error);
        if p.track.is_empty() {
            // COLMAP keeps the space after ERROR when the track is empty.
            line.0.push(' ');
        }
        for t in &p.track {
            line.int(t.image_id).int(t.point2d_idx);
        }
        line.flush_to(w)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::excessive_precision)] // the exact digits are the point
    fn g17_matches_c_printf() {
        // Values and the spelling C's printf("%.17g") gives them (checked with glibc).
        let cases: [(f64, &str); 19] = [
            (970.0, "970"),
            (0.14678366603945395, "0.14678366603945395"),
            (368.3380126953125, "368.3380126953125"),
            (0.1, "0.10000000000000001"),
            (-0.013492456782483654, "-0.013492456782483654"),
            (1e-5, "1.0000000000000001e-05"),
            (0.0001, "0.0001"),
            (1.5e-300, "1.5000000000000001e-300"),
            (1e16, "10000000000000000"),
            (1e17, "1e+17"),
            (123456789012345678.0, "1.2345678901234568e+17"),
            (-0.0, "-0"),
            (0.0, "0"),
            (2.5, "2.5"),
            (219.37931034482759, "219.37931034482759"),
            (3.8441087613293052, "3.8441087613293052"),
            // Ties at the 17th digit round to even, as glibc does.
            (1234567890123456.25, "1234567890123456.2"),
            (1234567890123456.75, "1234567890123456.8"),
            (0.00012345678901234567, "0.00012345678901234567"),
        ];
        for (v, want) in cases {
            assert_eq!(g17(v), want, "{v:e}");
            assert_eq!(g17(v).parse::<f64>().unwrap().to_bits(), v.to_bits());
        }
    }

    #[test]
    fn image_table_dense_and_sparse() {
        for pairs in [
            vec![(1u32, 10u64), (3, 0), (2, 5)],
            vec![(7, 10), (4_000_000_000, 5), (9, 0)],
        ] {
            let t = ImageTable::from_pairs(pairs.clone());
            for (id, n) in pairs {
                assert_eq!(t.keypoints(id), Some(n));
                assert!(n == 0 || t.contains(id, (n - 1) as u32));
                assert!(!t.contains(id, n as u32));
            }
            assert!(!t.contains(5, 0));
            assert_eq!(t.keypoints(5), None);
        }
        assert!(matches!(
            ImageTable::from_pairs(vec![(1, 1)]),
            ImageTable::Dense(_)
        ));
        assert!(matches!(
            ImageTable::from_pairs(vec![(1 << 30, 1)]),
            ImageTable::Sparse(_)
        ));
    }

    #[test]
    fn count_data_lines_skips_comments_and_blanks() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("points3D.txt");
        std::fs::write(&p, "# a\n\n  # b\n1 2 3\n   \n2 3 4\n3 4 5").unwrap();
        assert_eq!(count_data_lines(&p).unwrap(), 3);
    }
}
