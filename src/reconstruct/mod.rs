//! From street images and GNSS/INS poses to a geo-registered sparse model: the first stage of
//! the paper's pipeline (section III), done by driving COLMAP.
//!
//! ```text
//! images/ + poses.csv (or EXIF GPS)
//!   -> poses       positions in the projected working CRS (UTM of the data unless --crs)
//!   -> COLMAP      feature_extractor (fixed EXIF focal length when known)
//!                  matches_importer on the image pairs within max_match_distance_m (20 m)
//!                  mapper (relaxed initialisation for forward-moving sequences)
//!   -> georef      robust similarity of camera centres to GNSS, applied to points and poses
//!   -> OUT/model/  COLMAP model in metres of the working CRS, with crs.txt
//!      OUT/reconstruct_report.json, OUT/colmap/ (database, pairs, raw models, colmap.log)
//! ```
//!
//! The paper matched "only images that are within 20 m" and used the GNSS/INS readings to
//! initialise the poses; COLMAP 3.8 (Debian's package) has no pose priors in its mapper, so
//! here the GNSS positions choose the pairs to match and geo-register the result
//! ([`georef`]). citydiff writes the pair list itself ([`spatial_pairs`]), so the distance
//! limit is exact and the positions never need to go into COLMAP's database.
//!
//! The model in `OUT/model` is what `citydiff inspect`, `ingest` and `detect` read: its
//! coordinates are eastings, northings and heights, and `crs.txt` names the CRS.
//!
//! ```no_run
//! use citydiff::reconstruct::{reconstruct, ReconstructOptions};
//! let opts = ReconstructOptions::new("images".into(), "out".into());
//! let report = reconstruct(&opts, &mut |msg| eprintln!("{msg}"))?;
//! println!("{report}");
//! # Ok::<(), citydiff::reconstruct::ReconstructError>(())
//! ```

pub mod colmap_runner;
pub mod georef;
pub mod poses;
pub mod report;

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::camera::CameraModel;
use crate::crs::{Crs, CrsError, CrsKind};
use crate::io::{self, colmap, IoError};
use crate::sfm::SfmModel;

use colmap_runner::{Colmap, ColmapLog, MAPPER_ADVICE};
use georef::{GeorefError, GeorefOptions};
use poses::{ExifInfo, PositionKind};
use report::{
    CameraReport, ColmapReport, GeorefReport, ImageResidual, MatchingReport, ReconstructReport,
    Timings,
};

/// Image file extensions picked up from the image folder (case-insensitive).
pub const IMAGE_EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "tif", "tiff", "bmp"];
/// File name of the report in the output folder.
pub const REPORT_FILE: &str = "reconstruct_report.json";

/// How image pairs are chosen for matching.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MatchingMode {
    /// Every pair within `max_match_distance_m` (horizontal), at most `max_neighbors` nearest
    /// per image.
    #[default]
    Spatial,
    /// Each image with the next `sequential_overlap` images in capture order (time, else
    /// name), dropping pairs farther apart than `max_match_distance_m` where both have a
    /// position.
    Sequential,
}

/// Everything [`reconstruct`] needs. [`ReconstructOptions::new`] gives the defaults.
#[derive(Debug, Clone)]
pub struct ReconstructOptions {
    /// Folder of the images (not searched recursively).
    pub images_dir: PathBuf,
    /// Pose CSV (see [`poses`]); `None`: EXIF GPS of the photos.
    pub poses: Option<PathBuf>,
    /// CRS of easting/northing in the pose file; `None`: the working CRS.
    pub poses_crs: Option<Crs>,
    /// Output folder (created).
    pub out_dir: PathBuf,
    /// Working (projected, metric) CRS; `None`: the WGS 84 / UTM zone of the mean longitude.
    pub crs: Option<Crs>,
    /// Camera model for COLMAP (default `SIMPLE_RADIAL`).
    pub camera_model: CameraModel,
    /// Focal length in pixels for every image; overrides EXIF.
    pub focal_length_px: Option<f64>,
    /// Sensor width (long side), millimetres, to turn EXIF `FocalLength` into pixels.
    pub sensor_width_mm: Option<f64>,
    /// Refine the focal length in bundle adjustment even when it is known.
    pub refine_focal_length: bool,
    pub matching: MatchingMode,
    /// Only images this close (horizontal distance of their positions, metres) are matched.
    pub max_match_distance_m: f64,
    /// At most this many nearest neighbours per image (spatial matching).
    pub max_neighbors: usize,
    /// Sequential window; also how images without a position are matched.
    pub sequential_overlap: usize,
    /// COLMAP's `SiftExtraction.max_image_size`, pixels.
    pub max_image_size_px: u32,
    /// COLMAP's `SiftExtraction.max_num_features`.
    pub max_num_features: u32,
    /// COLMAP's `SiftExtraction.first_octave` (-1 upsamples the image: more features, slower).
    pub sift_first_octave: i32,
    /// Threads for COLMAP (`None`: all cores).
    pub num_threads: Option<usize>,
    /// SIFT on the GPU; `None`: when COLMAP has CUDA and an NVIDIA device is present.
    pub use_gpu: Option<bool>,
    /// The COLMAP binary; `None`: `$CITYDIFF_COLMAP` or `colmap` on `PATH`.
    pub colmap_bin: Option<PathBuf>,
    /// `Mapper.init_min_tri_angle`, degrees (COLMAP's default 16; relaxed to 4 for
    /// forward-moving street sequences).
    pub init_min_tri_angle_deg: f64,
    /// `Mapper.init_min_num_inliers` (COLMAP 100; relaxed 50).
    pub init_min_num_inliers: u32,
    /// `Mapper.abs_pose_min_num_inliers` (COLMAP 30; relaxed 15).
    pub abs_pose_min_num_inliers: u32,
    /// Fewer registered images than this fraction is an error (the model is still written).
    pub min_registered_fraction: f64,
    /// Times the mapper may run (random seeds 0, 1, ...) while fewer than
    /// `min_inlier_fraction` of the images with a position are registered and agree with the
    /// geo-registration (a bent model); the attempt with most agreeing images is kept.
    pub mapping_attempts: u32,
    /// See `mapping_attempts`.
    pub min_inlier_fraction: f64,
    /// An attempt whose fit leaves its agreeing images farther than this from their
    /// positions on average (metres) is also taken for bent and mapped again: a model bent
    /// smoothly along the whole drive fits every position loosely, so no image stands out as
    /// an outlier. Consumer GNSS is good to a few metres.
    pub max_fit_residual_m: f64,
    pub georef: GeorefOptions,
}

impl ReconstructOptions {
    /// The defaults for `images_dir` -> `out_dir`.
    pub fn new(images_dir: PathBuf, out_dir: PathBuf) -> Self {
        ReconstructOptions {
            images_dir,
            poses: None,
            poses_crs: None,
            out_dir,
            crs: None,
            camera_model: CameraModel::SimpleRadial,
            focal_length_px: None,
            sensor_width_mm: None,
            refine_focal_length: false,
            matching: MatchingMode::Spatial,
            max_match_distance_m: 20.0,
            max_neighbors: 50,
            sequential_overlap: 10,
            max_image_size_px: 3200,
            max_num_features: 8192,
            sift_first_octave: -1,
            num_threads: None,
            use_gpu: None,
            colmap_bin: None,
            init_min_tri_angle_deg: 4.0,
            init_min_num_inliers: 50,
            abs_pose_min_num_inliers: 15,
            min_registered_fraction: 0.5,
            mapping_attempts: 5,
            min_inlier_fraction: 0.8,
            max_fit_residual_m: 8.0,
            georef: GeorefOptions::default(),
        }
    }
}

/// Why a reconstruction failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReconstructError {
    #[error("colmap not found ({searched}); {hint}")]
    ColmapMissing {
        searched: String,
        hint: &'static str,
    },
    #[error("{path} does not work as COLMAP: {msg}")]
    ColmapUnusable { path: PathBuf, msg: String },
    #[error("cannot run {path}: {source}")]
    Spawn {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("colmap {step} failed ({status}): {reason}; {advice} (log: {log})")]
    ColmapFailed {
        step: String,
        status: String,
        reason: String,
        advice: String,
        log: PathBuf,
    },
    #[error("colmap mapper found no good initial image pair among {images} images and {pairs} matched pairs; {advice} (log: {log})")]
    NoInitialPair {
        images: usize,
        pairs: usize,
        advice: &'static str,
        log: PathBuf,
    },
    #[error("only {registered} of {total} images registered (at least {min} wanted); {advice}; see {see}")]
    TooFewRegistered {
        registered: usize,
        total: usize,
        min: usize,
        advice: &'static str,
        see: PathBuf,
    },
    #[error("no images ({}) in {dir}", IMAGE_EXTENSIONS.join(", "))]
    NoImages { dir: PathBuf },
    #[error("image name {name:?} has whitespace, which COLMAP's pair list cannot hold; rename it")]
    BadImageName { name: String },
    #[error("no image has a position ({source_desc}); give a pose CSV with --poses")]
    NoPositions { source_desc: String },
    #[error("no image pairs to match: no two images within {max_distance_m} m; raise --max-match-distance-m")]
    NoPairs { max_distance_m: f64 },
    #[error("working CRS {crs} is not projected; give a metric CRS with --crs (e.g. a UTM zone)")]
    NotProjected { crs: String },
    #[error("pose file has easting/northing but no CRS is known for them: give --crs (and --poses-crs if they differ)")]
    NoPoseCrs,
    #[error("invalid option {name}: {msg}")]
    BadOption { name: &'static str, msg: String },
    #[error(transparent)]
    Io(#[from] IoError),
    #[error(transparent)]
    Crs(#[from] CrsError),
    #[error(transparent)]
    Georef(#[from] GeorefError),
}

/// One input image.
struct InputImage {
    name: String,
    path: PathBuf,
    size_px: Option<(u32, u32)>,
    exif: Option<ExifInfo>,
    /// Position in the working CRS.
    position: Option<[f64; 3]>,
    time_s: Option<f64>,
}

/// Runs the whole stage (see the module docs); `progress` gets one line per step and per
/// COLMAP progress line.
pub fn reconstruct(
    opts: &ReconstructOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<ReconstructReport, ReconstructError> {
    let t_start = Instant::now();
    check_options(opts)?;
    let colmap_bin = Colmap::locate(opts.colmap_bin.as_deref())?;
    let gpu = opts
        .use_gpu
        .unwrap_or_else(|| colmap_bin.cuda && nvidia_present());
    let mut warnings = Vec::new();
    if colmap_bin
        .version_number()
        .is_some_and(|v| !((3, 6)..(3, 12)).contains(&v))
    {
        warnings.push(format!(
            "COLMAP {} is untested (citydiff is tested with 3.8)",
            colmap_bin.version
        ));
    }
    progress(&format!(
        "colmap: {} (COLMAP {}, {})",
        colmap_bin.path.display(),
        colmap_bin.version,
        if gpu { "GPU" } else { "CPU" }
    ));

    // Inputs.
    let mut images = list_images(&opts.images_dir)?;
    for img in &mut images {
        img.size_px = poses::image_size_px(&img.path)?;
        img.exif = match poses::read_exif(&img.path) {
            Ok(e) => e,
            Err(e) => {
                warnings.push(format!("EXIF of {} ignored: {e}", img.name));
                None
            }
        };
        img.time_s = img.exif.as_ref().and_then(|e| e.time_s);
    }
    let (crs, position_source) = assign_positions(opts, &mut images, &mut warnings)?;
    let with_pos = images.iter().filter(|i| i.position.is_some()).count();
    progress(&format!(
        "poses: {with_pos} of {} images have a position ({position_source}), working CRS {}",
        images.len(),
        crs_label(&crs)
    ));

    // Output layout.
    let work = opts.out_dir.join("colmap");
    create_dir(&work)?;
    let db = work.join("database.db");
    for stale in [
        db.clone(),
        work.join("database.db-shm"),
        work.join("database.db-wal"),
    ] {
        remove_file_if_exists(&stale)?;
    }
    let mut log = ColmapLog::create(&work.join("colmap.log"))?;
    let threads = opts.num_threads.map_or(-1, |n| n as i64).to_string();
    let gpu_flag = if gpu { "1" } else { "0" }.to_string();

    // 1. Features.
    let camera = camera_setup(opts, &images);
    let list_path = work.join("image_list.txt");
    write_lines(&list_path, images.iter().map(|i| i.name.clone()))?;
    let mut args = vec![
        arg("--database_path", &db),
        arg("--image_path", &opts.images_dir),
        arg("--image_list_path", &list_path),
        format!("--ImageReader.camera_model={}", opts.camera_model.name()),
        format!("--SiftExtraction.use_gpu={gpu_flag}"),
        format!("--SiftExtraction.num_threads={threads}"),
        format!("--SiftExtraction.max_image_size={}", opts.max_image_size_px),
        format!(
            "--SiftExtraction.max_num_features={}",
            opts.max_num_features
        ),
        format!("--SiftExtraction.first_octave={}", opts.sift_first_octave),
    ];
    if camera.single {
        args.push("--ImageReader.single_camera=1".into());
    }
    if let Some(p) = &camera.params {
        args.push(format!("--ImageReader.camera_params={p}"));
    }
    progress(&format!(
        "features: extracting from {} images",
        images.len()
    ));
    let t = Instant::now();
    colmap_bin.run("feature_extractor", &args, &mut log, progress)?;
    let t_features = t.elapsed().as_secs_f64();

    // 2. Matching.
    let positions: Vec<Option<[f64; 3]>> = images.iter().map(|i| i.position).collect();
    let order = capture_order(&images);
    let pairs = match opts.matching {
        MatchingMode::Spatial => spatial_pairs(
            &positions,
            opts.max_match_distance_m,
            opts.max_neighbors,
            opts.sequential_overlap,
            &order,
        ),
        MatchingMode::Sequential => sequential_pairs(
            &positions,
            opts.max_match_distance_m,
            opts.sequential_overlap,
            &order,
        ),
    };
    if pairs.is_empty() {
        return Err(ReconstructError::NoPairs {
            max_distance_m: opts.max_match_distance_m,
        });
    }
    let mut in_pair = vec![false; images.len()];
    for &(a, b) in &pairs {
        in_pair[a] = true;
        in_pair[b] = true;
    }
    let images_without_pairs: Vec<String> = images
        .iter()
        .zip(&in_pair)
        .filter(|(_, p)| !**p)
        .map(|(i, _)| i.name.clone())
        .collect();
    if !images_without_pairs.is_empty() {
        warnings.push(format!(
            "{} image(s) have no neighbour within {} m and cannot register: {}",
            images_without_pairs.len(),
            opts.max_match_distance_m,
            images_without_pairs.join(", ")
        ));
    }
    let pairs_path = work.join("match_pairs.txt");
    write_lines(
        &pairs_path,
        pairs
            .iter()
            .map(|&(a, b)| format!("{} {}", images[a].name, images[b].name)),
    )?;
    progress(&format!(
        "matching: {} pairs within {} m",
        pairs.len(),
        opts.max_match_distance_m
    ));
    let t = Instant::now();
    colmap_bin.run(
        "matches_importer",
        &[
            arg("--database_path", &db),
            arg("--match_list_path", &pairs_path),
            "--match_type=pairs".into(),
            format!("--SiftMatching.use_gpu={gpu_flag}"),
            format!("--SiftMatching.num_threads={threads}"),
        ],
        &mut log,
        progress,
    )?;
    let t_matching = t.elapsed().as_secs_f64();

    // 3. Mapping, and 4. geo-registration of each attempt. For some random seeds COLMAP's
    // mapper bends a forward-moving sequence: a stretch of the walk that no similarity puts
    // on its GNSS fixes (on one Lund database seeds 1, 3 and 8 of 0-8 did; each seed gives
    // the same model every time, while the threaded matching varies from run to run). Such a
    // model is mapped again with the next seed, up to `mapping_attempts` times, and the
    // attempt whose fit agrees with most fixes is kept. Folders of an earlier run's extra
    // attempts are removed first.
    let focal_fixed = camera.params.is_some() && !opts.refine_focal_length;
    let by_name: HashMap<&str, usize> = images
        .iter()
        .enumerate()
        .map(|(i, im)| (im.name.as_str(), i))
        .collect();
    let report_path = opts.out_dir.join(REPORT_FILE);
    let min_registered =
        ((opts.min_registered_fraction * images.len() as f64).ceil() as usize).max(MIN_IMAGES);
    let (mut t_mapping, mut t_georef) = (0.0, 0.0);
    let mut best: Option<MappedModel> = None;
    let mut last_failure: Option<ReconstructError> = None;
    let mut attempts = 0;
    for stale in std::fs::read_dir(&work).into_iter().flatten().flatten() {
        let name = stale.file_name();
        if name.to_str().is_some_and(|n| n.starts_with("sparse_")) && stale.path().is_dir() {
            std::fs::remove_dir_all(stale.path()).map_err(|source| IoError::Write {
                path: stale.path(),
                source,
            })?;
        }
    }
    for attempt in 0..opts.mapping_attempts {
        attempts = attempt + 1;
        let sparse = work.join(if attempt == 0 {
            "sparse".to_string()
        } else {
            format!("sparse_{attempt}")
        });
        fresh_dir(&sparse)?;
        let t = Instant::now();
        progress(&format!(
            "mapping: incremental mapper (attempt {} of {})",
            attempt + 1,
            opts.mapping_attempts
        ));
        let mapped = colmap_bin.run(
            "mapper",
            &[
                arg("--database_path", &db),
                arg("--image_path", &opts.images_dir),
                arg("--output_path", &sparse),
                format!("--random_seed={attempt}"),
                format!("--Mapper.num_threads={threads}"),
                format!(
                    "--Mapper.init_min_tri_angle={}",
                    opts.init_min_tri_angle_deg
                ),
                format!(
                    "--Mapper.init_min_num_inliers={}",
                    opts.init_min_num_inliers
                ),
                format!(
                    "--Mapper.abs_pose_min_num_inliers={}",
                    opts.abs_pose_min_num_inliers
                ),
                format!(
                    "--Mapper.ba_refine_focal_length={}",
                    if focal_fixed { 0 } else { 1 }
                ),
                "--Mapper.ba_refine_principal_point=0".into(),
            ],
            &mut log,
            progress,
        )?;
        t_mapping += t.elapsed().as_secs_f64();
        let (models_found, model) = largest_model(&sparse)?;
        let Some(model) = model else {
            last_failure = Some(if mapped.no_initial_pair_seen && !mapped.initialised {
                ReconstructError::NoInitialPair {
                    images: images.len(),
                    pairs: pairs.len(),
                    advice: MAPPER_ADVICE,
                    log: log.path.clone(),
                }
            } else {
                ReconstructError::TooFewRegistered {
                    registered: mapped.max_registered,
                    total: images.len(),
                    min: min_registered,
                    advice: MAPPER_ADVICE,
                    see: log.path.clone(),
                }
            });
            if attempt + 1 < opts.mapping_attempts {
                progress("mapping: no model; mapping again");
            }
            continue;
        };
        progress(&format!(
            "mapping: {} of {} images registered, {} points",
            model.images.len(),
            images.len(),
            model.points.len()
        ));
        let t = Instant::now();
        let fitted = MappedModel::fit(model, models_found, &by_name, &images, &opts.georef);
        t_georef += t.elapsed().as_secs_f64();
        let candidate = match fitted {
            Ok(c) => c,
            Err(e) => {
                if attempt + 1 < opts.mapping_attempts {
                    progress(&format!("georef: {e}; mapping again"));
                }
                last_failure = Some(e.into());
                continue;
            }
        };
        let agreeing = candidate.inliers();
        let enough = agreeing as f64 >= opts.min_inlier_fraction * with_pos as f64;
        let residual_m = candidate.inlier_residual_mean_m();
        let close = residual_m <= opts.max_fit_residual_m;
        if best
            .as_ref()
            .is_none_or(|b| candidate.better_than(b, opts.max_fit_residual_m))
        {
            best = Some(candidate);
        }
        if enough && close {
            break;
        }
        if attempt + 1 < opts.mapping_attempts {
            progress(&if enough {
                format!(
                    "georef: the images fit their positions to {residual_m:.1} m on average \
                     (over {:.1} m: a bent model); mapping again",
                    opts.max_fit_residual_m
                )
            } else {
                format!(
                    "georef: only {agreeing} of {with_pos} positioned images registered and fit \
                     their positions (under {:.0}%: a bent model); mapping again",
                    100.0 * opts.min_inlier_fraction
                )
            });
        }
    }
    let Some(MappedModel {
        mut model,
        models_found,
        names,
        src,
        dst,
        fit,
    }) = best
    else {
        return Err(last_failure.unwrap_or(ReconstructError::BadOption {
            name: "mapping_attempts",
            msg: "must be at least 1".into(),
        }));
    };
    let agreeing = fit.inliers.iter().filter(|b| **b).count();
    if (agreeing as f64) < opts.min_inlier_fraction * with_pos as f64 {
        warnings.push(format!(
            "only {agreeing} of {with_pos} images with a position are registered and fit it \
             after {attempts} mapping attempt(s): the model is likely bent; check \
             georef.per_image and the positions, or raise --mapping-attempts"
        ));
    }
    let residual_m = fit.inlier_residual_mean_m();
    if residual_m > opts.max_fit_residual_m {
        warnings.push(format!(
            "the images fit their positions to {residual_m:.1} m on average after {attempts} \
             mapping attempt(s) (over {:.1} m): the model is likely bent; check \
             georef.per_image and the positions, or raise --mapping-attempts",
            opts.max_fit_residual_m
        ));
    }
    let t = Instant::now();
    fit.transform.apply_to_model(&mut model);
    let per_image: Vec<ImageResidual> = names
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let c = fit.transform.apply(src[k]);
            let d = [c[0] - dst[k][0], c[1] - dst[k][1], c[2] - dst[k][2]];
            ImageResidual {
                name: name.clone(),
                residual_m: fit.residuals_m[k],
                horizontal_m: d[0].hypot(d[1]),
                vertical_m: d[2],
                inlier: fit.inliers[k],
            }
        })
        .collect();
    let [mean, median, rms, max, hmean, vmean, inl_mean] = GeorefReport::stats(&per_image);
    let georef_report = GeorefReport {
        transform: fit.transform,
        rotation_quaternion: georef::rotation_quaternion(&fit.transform),
        pairs: names.len(),
        inliers: fit.inliers.iter().filter(|b| **b).count(),
        outlier_images: per_image
            .iter()
            .filter(|r| !r.inlier)
            .map(|r| r.name.clone())
            .collect(),
        camera_up_used: fit.camera_up_used,
        track_ratio: fit.track_ratio,
        camera_up_tilt_deg: fit.camera_up_tilt_deg,
        residual_mean_m: mean,
        residual_median_m: median,
        residual_rms_m: rms,
        residual_max_m: max,
        horizontal_mean_m: hmean,
        vertical_mean_m: vmean,
        inlier_residual_mean_m: inl_mean,
        per_image,
    };
    t_georef += t.elapsed().as_secs_f64();

    // 5. Output.
    let model_dir = opts.out_dir.join("model");
    colmap::write_model_binary(&model, &model_dir)?;
    let crs_line = crs_label(&crs);
    io::write_atomic(&model_dir.join(io::CRS_SIDECAR), |w| {
        writeln!(w, "{crs_line}")
    })?;
    let summary = colmap::summarize(&model);
    let registered: std::collections::HashSet<&str> =
        model.images.values().map(|i| i.name.as_str()).collect();
    let first_cam = model.cameras.values().next();
    let report = ReconstructReport {
        model_dir: model_dir.clone(),
        log_path: log.path.clone(),
        colmap: ColmapReport {
            path: colmap_bin.path.clone(),
            version: colmap_bin.version.clone(),
            cuda: colmap_bin.cuda,
            gpu_used: gpu,
        },
        crs: crs_line,
        position_source: position_source.to_string(),
        images_total: images.len(),
        images_with_position: with_pos,
        images_registered: model.images.len(),
        unregistered_images: images
            .iter()
            .filter(|i| !registered.contains(i.name.as_str()))
            .map(|i| i.name.clone())
            .collect(),
        mapping_attempts: attempts,
        models_found,
        points: summary.points,
        observations: summary.observations,
        track_length_hist: summary.track_hist.clone(),
        mean_track_length: summary.mean_track_len,
        mean_reproj_error_px: summary.mean_reproj_error_px,
        camera: CameraReport {
            model: first_cam.map_or(String::new(), |c| c.model.name().to_string()),
            cameras: model.cameras.len(),
            params: first_cam.map_or(Vec::new(), |c| c.params.clone()),
            prior_focal_length_px: camera.focal_px,
            focal_source: camera.source.clone(),
            focal_fixed,
        },
        matching: MatchingReport {
            mode: match opts.matching {
                MatchingMode::Spatial => "spatial",
                MatchingMode::Sequential => "sequential",
            }
            .into(),
            max_distance_m: opts.max_match_distance_m,
            pairs: pairs.len(),
            images_without_pairs,
        },
        georef: georef_report,
        timings_s: Timings {
            features: t_features,
            matching: t_matching,
            mapping: t_mapping,
            georef: t_georef,
            total: t_start.elapsed().as_secs_f64(),
        },
        warnings,
    };
    io::write_atomic(&report_path, |w| {
        serde_json::to_writer_pretty(&mut *w, &report).map_err(std::io::Error::other)?;
        writeln!(w)
    })?;
    progress(&format!(
        "georef: residual mean {:.2} m over {} cameras; model in {}",
        report.georef.residual_mean_m,
        report.georef.pairs,
        model_dir.display()
    ));
    if report.images_registered < min_registered {
        return Err(ReconstructError::TooFewRegistered {
            registered: report.images_registered,
            total: images.len(),
            min: min_registered,
            advice: MAPPER_ADVICE,
            see: report_path,
        });
    }
    Ok(report)
}

/// Fewest registered images a usable model has (COLMAP's default `min_model_size` is 10).
const MIN_IMAGES: usize = 3;

fn check_options(o: &ReconstructOptions) -> Result<(), ReconstructError> {
    let bad = |name, msg: &str| {
        Err(ReconstructError::BadOption {
            name,
            msg: msg.into(),
        })
    };
    if !(o.max_match_distance_m.is_finite() && o.max_match_distance_m > 0.0) {
        return bad(
            "max_match_distance_m",
            "must be a positive number of metres",
        );
    }
    if let Some(f) = o.focal_length_px {
        if !(f.is_finite() && f > 0.0) {
            return bad("focal_length_px", "must be positive");
        }
    }
    if let Some(s) = o.sensor_width_mm {
        if !(s.is_finite() && s > 0.0) {
            return bad("sensor_width_mm", "must be positive");
        }
    }
    if o.max_image_size_px < 64 {
        return bad("max_image_size_px", "must be at least 64");
    }
    if o.max_neighbors == 0 {
        return bad("max_neighbors", "must be at least 1");
    }
    if !(0.0..=1.0).contains(&o.min_registered_fraction) {
        return bad("min_registered_fraction", "must be in [0, 1]");
    }
    if !(o.init_min_tri_angle_deg.is_finite() && o.init_min_tri_angle_deg > 0.0) {
        return bad("init_min_tri_angle_deg", "must be positive");
    }
    if o.mapping_attempts == 0 {
        return bad("mapping_attempts", "must be at least 1");
    }
    if !(0.0..=1.0).contains(&o.min_inlier_fraction) {
        return bad("min_inlier_fraction", "must be in [0, 1]");
    }
    if !(o.max_fit_residual_m > 0.0) {
        return bad("max_fit_residual_m", "must be a positive number of metres");
    }
    if !o.images_dir.is_dir() {
        return Err(IoError::Open {
            path: o.images_dir.clone(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "not a folder"),
        }
        .into());
    }
    Ok(())
}

fn list_images(dir: &Path) -> Result<Vec<InputImage>, ReconstructError> {
    let rd = std::fs::read_dir(dir).map_err(|source| IoError::Open {
        path: dir.into(),
        source,
    })?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|source| IoError::Open {
            path: dir.into(),
            source,
        })?;
        let path = entry.path();
        let ext_ok = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
        if !ext_ok || !path.is_file() {
            continue;
        }
        let Some(name) = entry.file_name().to_str().map(str::to_string) else {
            return Err(IoError::Unsupported {
                path,
                what: "image file name that is not UTF-8".into(),
            }
            .into());
        };
        if name.chars().any(char::is_whitespace) {
            return Err(ReconstructError::BadImageName { name });
        }
        out.push(InputImage {
            name,
            path,
            size_px: None,
            exif: None,
            position: None,
            time_s: None,
        });
    }
    if out.is_empty() {
        return Err(ReconstructError::NoImages { dir: dir.into() });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Gives each image its position in the working CRS; returns the CRS and the source.
fn assign_positions(
    opts: &ReconstructOptions,
    images: &mut [InputImage],
    warnings: &mut Vec<String>,
) -> Result<(Crs, &'static str), ReconstructError> {
    let wgs84 = Crs::from_epsg_checked(4326)?;
    // (image index, position in its source CRS)
    let mut found: Vec<(usize, [f64; 3])> = Vec::new();
    let (kind, source) = if let Some(p) = &opts.poses {
        let table = poses::read_pose_csv(p)?;
        let idx = table.index();
        let mut used = 0;
        for (i, img) in images.iter_mut().enumerate() {
            if let Some(r) = table.lookup(&idx, &img.name) {
                found.push((i, r.position));
                if r.time_s.is_some() {
                    img.time_s = r.time_s;
                }
                used += 1;
            }
        }
        if used < table.records.len() {
            warnings.push(format!(
                "{} pose record(s) name no image in {}",
                table.records.len() - used,
                opts.images_dir.display()
            ));
        }
        (table.kind, "pose_csv")
    } else {
        for (i, img) in images.iter().enumerate() {
            if let Some(g) = img.exif.as_ref().and_then(|e| e.gps) {
                found.push((i, g));
            }
        }
        (PositionKind::Geographic, "exif")
    };
    if found.is_empty() {
        return Err(ReconstructError::NoPositions {
            source_desc: match source {
                "pose_csv" => "no pose record names an image".into(),
                _ => "no photo has EXIF GPS tags".into(),
            },
        });
    }
    let missing = images.len() - found.len();
    if missing > 0 {
        warnings.push(format!(
            "{missing} image(s) have no position; they are matched by capture order and left out of the geo-registration"
        ));
    }
    let crs = match (&opts.crs, kind) {
        (Some(c), _) => c.clone(),
        (None, PositionKind::Geographic) => {
            let n = found.len() as f64;
            // Mean of unit vectors, so a set straddling the antimeridian is not averaged to 0°.
            let (s, c) = found.iter().fold((0.0, 0.0), |(s, c), (_, p)| {
                let l = p[0].to_radians();
                (s + l.sin(), c + l.cos())
            });
            let lon = s.atan2(c).to_degrees();
            let lat = found.iter().map(|(_, p)| p[1]).sum::<f64>() / n;
            poses::utm_zone_crs(lon, lat)?
        }
        (None, PositionKind::Projected) => match &opts.poses_crs {
            Some(c) => c.clone(),
            None => return Err(ReconstructError::NoPoseCrs),
        },
    };
    if crs.kind != CrsKind::Projected {
        return Err(ReconstructError::NotProjected {
            crs: crs_label(&crs),
        });
    }
    let from = match kind {
        PositionKind::Geographic => wgs84,
        PositionKind::Projected => opts.poses_crs.clone().unwrap_or_else(|| crs.clone()),
    };
    let mut pts: Vec<[f64; 3]> = found.iter().map(|(_, p)| *p).collect();
    poses::to_working_crs(&mut pts, &from, &crs)?;
    for ((i, _), p) in found.iter().zip(pts) {
        images[*i].position = Some(p);
    }
    Ok((crs, source))
}

/// What the feature extractor is told about the camera.
struct CameraSetup {
    single: bool,
    /// `--ImageReader.camera_params`, when the focal length is known.
    params: Option<String>,
    focal_px: Option<f64>,
    source: String,
}

/// One camera with a fixed focal length when every image has the same size and the same
/// known focal length (explicit, or from EXIF); otherwise COLMAP's own guess per image.
fn camera_setup(opts: &ReconstructOptions, images: &[InputImage]) -> CameraSetup {
    let sizes: Vec<Option<(u32, u32)>> = images.iter().map(|i| i.size_px).collect();
    let same_size = sizes
        .first()
        .copied()
        .flatten()
        .filter(|s| sizes.iter().all(|t| *t == Some(*s)));
    let none = |why: &str| CameraSetup {
        single: false,
        params: None,
        focal_px: None,
        source: why.into(),
    };
    let Some((w, h)) = same_size else {
        return none("COLMAP's estimate per image (image sizes differ or are unknown)");
    };
    let (focal, source) = if let Some(f) = opts.focal_length_px {
        (f, "given".to_string())
    } else {
        let mut focals = images.iter().map(|i| {
            i.exif
                .as_ref()
                .and_then(|e| e.focal_length_px(w, h, opts.sensor_width_mm))
        });
        let Some(Some((f0, src))) = focals.next() else {
            return none("COLMAP's estimate (no focal length in EXIF)");
        };
        if !focals.all(|f| f.is_some_and(|(f, _)| (f - f0).abs() <= 1e-6 * f0)) {
            return none("COLMAP's estimate per image (EXIF focal lengths differ)");
        }
        (f0, src.to_string())
    };
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    let m = opts.camera_model;
    let single_focal = matches!(
        m,
        CameraModel::SimplePinhole
            | CameraModel::SimpleRadial
            | CameraModel::Radial
            | CameraModel::SimpleRadialFisheye
            | CameraModel::RadialFisheye
    );
    let mut params = if single_focal {
        vec![focal, cx, cy]
    } else {
        vec![focal, focal, cx, cy]
    };
    params.resize(m.num_params(), 0.0);
    CameraSetup {
        single: true,
        params: Some(
            params
                .iter()
                .map(|p| format!("{p}"))
                .collect::<Vec<_>>()
                .join(","),
        ),
        focal_px: Some(focal),
        source,
    }
}

/// Image indices in capture order: by time where every image has one, else by name.
fn capture_order(images: &[InputImage]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..images.len()).collect();
    if images.iter().all(|i| i.time_s.is_some()) {
        order.sort_by(|&a, &b| {
            let (ta, tb) = (
                images[a].time_s.unwrap_or(0.0),
                images[b].time_s.unwrap_or(0.0),
            );
            ta.total_cmp(&tb).then(images[a].name.cmp(&images[b].name))
        });
    }
    order
}

/// Pairs `(a, b)`, `a < b`, of images to match: those with positions within
/// `max_dist_m` horizontally (at most `max_neighbors` nearest per image, found on a grid of
/// `max_dist_m` cells), plus, for images without a position, their `overlap` neighbours in
/// capture `order`. Sorted and without duplicates.
pub fn spatial_pairs(
    positions: &[Option<[f64; 3]>],
    max_dist_m: f64,
    max_neighbors: usize,
    overlap: usize,
    order: &[usize],
) -> Vec<(usize, usize)> {
    let cell = |p: &[f64; 3]| {
        (
            (p[0] / max_dist_m).floor() as i64,
            (p[1] / max_dist_m).floor() as i64,
        )
    };
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, p) in positions.iter().enumerate() {
        if let Some(p) = p {
            grid.entry(cell(p)).or_default().push(i);
        }
    }
    let mut out = std::collections::BTreeSet::new();
    let max_sq = max_dist_m * max_dist_m;
    for (i, p) in positions.iter().enumerate() {
        let Some(p) = p else { continue };
        let (cx, cy) = cell(p);
        let mut near: Vec<(f64, usize)> = Vec::new();
        for dx in -1..=1 {
            for dy in -1..=1 {
                for &j in grid
                    .get(&(cx + dx, cy + dy))
                    .map_or(&[][..], |v| v.as_slice())
                {
                    if j == i {
                        continue;
                    }
                    let Some(q) = positions[j] else { continue };
                    let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
                    if d2 <= max_sq {
                        near.push((d2, j));
                    }
                }
            }
        }
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for &(_, j) in near.iter().take(max_neighbors) {
            out.insert((i.min(j), i.max(j)));
        }
    }
    // Images without a position: their neighbours in capture order.
    for (k, &i) in order.iter().enumerate() {
        if positions[i].is_some() {
            continue;
        }
        let lo = k.saturating_sub(overlap);
        let hi = (k + overlap).min(order.len().saturating_sub(1));
        for &j in &order[lo..=hi] {
            if j != i {
                out.insert((i.min(j), i.max(j)));
            }
        }
    }
    out.into_iter().collect()
}

/// Pairs of each image with the next `overlap` in capture `order`, without those farther
/// apart than `max_dist_m` where both have a position.
pub fn sequential_pairs(
    positions: &[Option<[f64; 3]>],
    max_dist_m: f64,
    overlap: usize,
    order: &[usize],
) -> Vec<(usize, usize)> {
    let mut out = std::collections::BTreeSet::new();
    for (k, &i) in order.iter().enumerate() {
        for &j in order.iter().skip(k + 1).take(overlap) {
            let far = match (positions[i], positions[j]) {
                (Some(p), Some(q)) => (p[0] - q[0]).hypot(p[1] - q[1]) > max_dist_m,
                _ => false,
            };
            if !far {
                out.insert((i.min(j), i.max(j)));
            }
        }
    }
    out.into_iter().collect()
}

/// One mapping attempt's model with its geo-registration fit (still in model units).
struct MappedModel {
    model: SfmModel,
    models_found: usize,
    /// Registered images with a position, and per image its model centre and world position.
    names: Vec<String>,
    src: Vec<[f64; 3]>,
    dst: Vec<[f64; 3]>,
    fit: georef::GeorefFit,
}

impl MappedModel {
    /// Fits the similarity from the registered cameras to their positions.
    fn fit(
        model: SfmModel,
        models_found: usize,
        by_name: &HashMap<&str, usize>,
        images: &[InputImage],
        opts: &GeorefOptions,
    ) -> Result<Self, GeorefError> {
        let mut names = Vec::new();
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for img in model.images.values() {
            if let Some(p) = by_name
                .get(img.name.as_str())
                .and_then(|&i| images[i].position)
            {
                names.push(img.name.clone());
                src.push(img.pose.center());
                dst.push(p);
            }
        }
        let poses: Vec<_> = model.images.values().map(|i| i.pose).collect();
        let up = georef::camera_up(&poses);
        let fit = georef::fit_similarity(&src, &dst, up, opts)?;
        Ok(MappedModel {
            model,
            models_found,
            names,
            src,
            dst,
            fit,
        })
    }

    fn inliers(&self) -> usize {
        self.fit.inliers.iter().filter(|b| **b).count()
    }

    fn inlier_residual_mean_m(&self) -> f64 {
        self.fit.inlier_residual_mean_m()
    }

    /// A fit within `max_residual_m` on average, then more positions agreeing with the fit,
    /// then more registered images, then a closer fit.
    fn better_than(&self, other: &MappedModel, max_residual_m: f64) -> bool {
        let key = |m: &MappedModel| {
            (
                m.inlier_residual_mean_m() <= max_residual_m,
                m.inliers(),
                m.model.images.len(),
            )
        };
        match key(self).cmp(&key(other)) {
            std::cmp::Ordering::Equal => {
                self.inlier_residual_mean_m() < other.inlier_residual_mean_m()
            }
            o => o.is_gt(),
        }
    }
}

/// Reads the models in `sparse/0`, `sparse/1`, ... and keeps the one with most images.
fn largest_model(sparse: &Path) -> Result<(usize, Option<SfmModel>), ReconstructError> {
    let mut dirs: BTreeMap<u32, PathBuf> = BTreeMap::new();
    let rd = std::fs::read_dir(sparse).map_err(|source| IoError::Open {
        path: sparse.into(),
        source,
    })?;
    for e in rd.flatten() {
        if let Some(n) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) {
            if colmap::is_model_dir(&e.path()) {
                dirs.insert(n, e.path());
            }
        }
    }
    let mut best: Option<SfmModel> = None;
    for dir in dirs.values() {
        let m = colmap::read_model(dir)?;
        if best
            .as_ref()
            .is_none_or(|b| m.images.len() > b.images.len())
        {
            best = Some(m);
        }
    }
    Ok((dirs.len(), best))
}

/// `EPSG:NNNN` where the CRS has a code, else its WKT or PROJ string: what `crs.txt` holds.
fn crs_label(crs: &Crs) -> String {
    if let Some(c) = crs.epsg {
        return format!("EPSG:{c}");
    }
    crs.to_wkt()
        .or_else(|| crs.proj4.clone())
        .unwrap_or_else(|| crs.to_string())
}

fn nvidia_present() -> bool {
    Path::new("/dev/nvidiactl").exists() || Path::new("/dev/nvidia0").exists()
}

fn arg(name: &str, p: &Path) -> String {
    format!("{name}={}", p.display())
}

fn create_dir(p: &Path) -> Result<(), IoError> {
    std::fs::create_dir_all(p).map_err(|source| IoError::Write {
        path: p.into(),
        source,
    })
}

/// `p` as a new empty folder (what an earlier run left there is removed).
fn fresh_dir(p: &Path) -> Result<(), IoError> {
    if p.is_dir() {
        std::fs::remove_dir_all(p).map_err(|source| IoError::Write {
            path: p.into(),
            source,
        })?;
    }
    create_dir(p)
}

fn remove_file_if_exists(p: &Path) -> Result<(), IoError> {
    match std::fs::remove_file(p) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(source) => Err(IoError::Write {
            path: p.into(),
            source,
        }),
    }
}

fn write_lines(path: &Path, lines: impl Iterator<Item = String>) -> Result<(), IoError> {
    io::write_atomic(path, |w| {
        for l in lines {
            writeln!(w, "{l}")?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spatial_pairs_honour_the_distance() {
        // A line of images 6 m apart, one without a position.
        let mut pos: Vec<Option<[f64; 3]>> =
            (0..10).map(|i| Some([6.0 * i as f64, 0.0, 0.0])).collect();
        pos[9] = None;
        let order: Vec<usize> = (0..10).collect();
        let pairs = spatial_pairs(&pos, 20.0, 50, 2, &order);
        for &(a, b) in &pairs {
            assert!(a < b);
            if b != 9 {
                assert!(b - a <= 3, "({a}, {b}) is more than 18 m apart");
            }
        }
        assert!(pairs.contains(&(0, 3)) && !pairs.contains(&(0, 4)));
        assert!(pairs.contains(&(7, 9)) && pairs.contains(&(8, 9)) && !pairs.contains(&(6, 9)));
        // At most one neighbour each: only nearest pairs.
        let pairs = spatial_pairs(&pos, 20.0, 1, 0, &order);
        assert!(pairs.iter().all(|&(a, b)| b - a == 1));
        // Crossing grid cells in every direction and negative coordinates.
        let pos = vec![
            Some([-1.0, -1.0, 0.0]),
            Some([1.0, 1.0, 0.0]),
            Some([-19.5, 0.0, 0.0]),
        ];
        assert_eq!(
            spatial_pairs(&pos, 20.0, 50, 0, &[0, 1, 2]),
            vec![(0, 1), (0, 2)]
        );
    }

    #[test]
    fn sequential_pairs_cut_far_pairs() {
        let pos: Vec<Option<[f64; 3]>> = vec![
            Some([0.0; 3]),
            Some([5.0, 0.0, 0.0]),
            Some([50.0, 0.0, 0.0]),
            None,
        ];
        let pairs = sequential_pairs(&pos, 20.0, 2, &[0, 1, 2, 3]);
        assert_eq!(pairs, vec![(0, 1), (1, 3), (2, 3)]);
    }
}
