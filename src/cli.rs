//! The command line: argument parsing (clap derive) and dispatch to the library's stages.
//!
//! This is the only module of the library that uses `anyhow`: library errors are typed and
//! are turned into messages here. Exit codes: 0 all good, 1 finished with failures (some tiles
//! failed), 2 fatal (bad arguments, input or config).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};

use crate::config::Config;

/// `eprintln!` that ignores a failed write: with stderr closed (`2>&-`, or a pipe whose reader
/// quit), a message cannot be shown, and the command goes on to its own exit code rather than
/// panicking in the middle of a run.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

/// `eprint!` that ignores a failed write (see [`say!`]).
macro_rules! say_inline {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stderr(), $($arg)*);
    }};
}

/// Exit code of a run that finished but with failures.
pub const EXIT_PARTIAL: u8 = 1;
/// Exit code of a fatal error.
pub const EXIT_FATAL: u8 = 2;

/// City-scale scene change detection from two point clouds (Yew & Lee, ICRA 2021).
///
/// citydiff warps the "after" cloud onto the "before" cloud with a non-rigid Gaussian-RBF
/// registration, compares them, and writes the points that disappeared (blue) and appeared
/// (red), with the changed regions, as PLY, LAS and GeoJSON.
#[derive(Debug, Parser)]
#[command(name = "citydiff", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,

    /// A TOML configuration file layered over the defaults (see `citydiff dump-config`).
    #[arg(long, global = true, value_name = "FILE")]
    pub config: Option<PathBuf>,

    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Show what a point cloud file, a COLMAP model or a tile store holds.
    Inspect(InspectArgs),
    /// Print the effective configuration (defaults < --config file) as commented TOML.
    DumpConfig,
    /// Generate a synthetic city: two COLMAP traversals with ground truth.
    Synth(SynthArgs),
    /// Score a change result (or a baseline) against synthetic ground truth.
    Eval(EvalArgs),
    /// Run COLMAP on a drive's images and GNSS poses: a geo-registered sparse model.
    Reconstruct(Box<ReconstructArgs>),
    /// Cut both epochs into overlapping geo tiles in a memory-mapped store.
    Ingest(IngestArgs),
    /// Convert a point cloud (any readable format) to PLY, LAS or LAZ, keeping its CRS.
    Convert(ConvertArgs),
    /// Register the after epoch onto the before epoch, tile by tile (a shard of the tiles).
    Register(StageArgs),
    /// Compare the registered epochs tile by tile (a shard of the tiles).
    Compare(CompareArgs),
    /// Stitch per-tile results into one city-wide change layer and write the outputs.
    Stitch(StitchArgs),
    /// Run the whole job: ingest, register, compare, stitch, write outputs.
    Detect(DetectArgs),
    /// Generate a small synthetic city, detect its changes and score them.
    Demo(DemoArgs),
}

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// The before epoch: a COLMAP model folder (text or binary), LAS/LAZ, PLY, PCD, XYZ, a
    /// folder or a glob of tiles.
    #[arg(long)]
    pub before: PathBuf,
    /// The after epoch (reprojected into the before epoch's CRS when they differ).
    #[arg(long)]
    pub after: PathBuf,
    /// Output folder: the change layer, the reports, the store and per-tile results. Run
    /// again on the same folder to resume an interrupted run.
    #[arg(long)]
    pub out: PathBuf,
    /// CRS of inputs that carry none, e.g. EPSG:32648.
    #[arg(long)]
    pub crs: Option<String>,
    #[command(flatten)]
    pub input: InputArgs,
    #[command(flatten)]
    pub tiling: TilingArgs,
    /// Worker threads (default: config pipeline.threads; 0 = all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Peak memory to stay under, e.g. 2GiB, 512MiB (default: config).
    #[arg(long)]
    pub memory_budget: Option<String>,
}

#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// The input: a COLMAP model folder, LAS/LAZ, PLY, PCD, XYZ, a folder or a glob.
    pub input: PathBuf,
    /// The output file: .ply (binary, streamed), .las or .laz (LAS 1.4).
    pub output: PathBuf,
    /// CRS of an input that carries none, e.g. EPSG:32648.
    #[arg(long)]
    pub crs: Option<String>,
    /// Column names for header-less XYZ text, e.g. x,y,z,red,green,blue.
    #[arg(long, value_delimiter = ',')]
    pub columns: Option<Vec<String>>,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct StageArgs {
    /// The run folder (as for `detect --out`); its store is RUN/store unless --store says.
    #[arg(long)]
    pub out: PathBuf,
    /// The tile store (default OUT/store, from `citydiff ingest --store OUT/store`).
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Process shard I of N (0-based): every N-th tile of the Morton order, from the I-th.
    #[arg(long, default_value = "0/1", allow_hyphen_values = true)]
    pub shard: String,
    /// Worker threads (default: config pipeline.threads; 0 = all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Peak memory to stay under, e.g. 2GiB, 512MiB (default: config
    /// pipeline.memory_budget_bytes): as many tiles at once as it holds.
    #[arg(long)]
    pub memory_budget: Option<String>,
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    #[command(flatten)]
    pub stage: StageArgs,
    /// Export tile IX_IY stage by stage to OUT/debug/ (every point with its flags, stage,
    /// response and label) instead of running the shard.
    #[arg(long, value_name = "IX_IY")]
    pub debug_tile: Option<String>,
}

#[derive(Debug, Args)]
pub struct StitchArgs {
    /// The run folder whose tiles every shard has registered and compared.
    #[arg(long)]
    pub out: PathBuf,
    /// The tile store (default OUT/store).
    #[arg(long)]
    pub store: Option<PathBuf>,
}

/// How `ingest` and `detect` read their inputs, beyond the files.
#[derive(Debug, Default, Args)]
pub struct InputArgs {
    /// Column names for header-less XYZ text inputs, e.g. x,y,z,intensity (default: guessed
    /// from the number of columns).
    #[arg(long, value_delimiter = ',')]
    pub columns: Option<Vec<String>>,
    /// The before epoch's sensor trajectory, for an input without cameras (LiDAR): CSV with
    /// a header naming x, y, z and, optionally, heading_deg and time (the points' GPS time
    /// base), in the input's CRS; the field-of-view check then runs for it, and the
    /// free-space check on its rays from sensor to return.
    #[arg(long)]
    pub before_trajectory: Option<PathBuf>,
    /// The after epoch's sensor trajectory (as --before-trajectory).
    #[arg(long)]
    pub after_trajectory: Option<PathBuf>,
}

impl InputArgs {
    /// These flags into ingest's options.
    fn apply(&self, opts: &mut crate::store::IngestOptions) {
        opts.xyz_columns.clone_from(&self.columns);
        opts.trajectories = [
            self.before_trajectory.clone(),
            self.after_trajectory.clone(),
        ];
    }
}

/// The tile grid of `ingest` and `detect`, over the configuration's `[tiling]`.
#[derive(Debug, Default, Args)]
pub struct TilingArgs {
    /// Side of a tile's core, metres (default: config tiling.tile_size_m).
    #[arg(long, allow_hyphen_values = true)]
    pub tile_size_m: Option<f64>,
    /// Buffer around each core, metres (default: config tiling.buffer_m).
    #[arg(long, allow_hyphen_values = true)]
    pub buffer_m: Option<f64>,
}

impl TilingArgs {
    /// These flags over `cfg`'s `[tiling]`.
    fn apply(&self, cfg: &mut Config) {
        if let Some(t) = self.tile_size_m {
            cfg.tiling.tile_size_m = t;
        }
        if let Some(b) = self.buffer_m {
            cfg.tiling.buffer_m = b;
        }
    }
}

#[derive(Debug, Args)]
pub struct IngestArgs {
    /// The before epoch: a COLMAP model folder, LAS/LAZ, PLY, PCD, XYZ, a folder or a glob.
    #[arg(long)]
    pub before: PathBuf,
    /// The after epoch (reprojected into the before epoch's CRS when they differ).
    #[arg(long)]
    pub after: PathBuf,
    /// The store folder to create.
    #[arg(long)]
    pub store: PathBuf,
    #[command(flatten)]
    pub tiling: TilingArgs,
    /// CRS of inputs that carry none, e.g. EPSG:32648.
    #[arg(long)]
    pub crs: Option<String>,
    #[command(flatten)]
    pub input: InputArgs,
    /// Peak memory to stay under, e.g. 2GiB, 512MiB.
    #[arg(long)]
    pub memory_budget: Option<String>,
    /// Replace an existing store (only once the new one is complete).
    #[arg(long)]
    pub force: bool,
    /// Also write a top-down density map PNG of the store.
    #[arg(long)]
    pub density_png: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct ReconstructArgs {
    /// Folder of the images of one traversal (JPEG, PNG, TIFF or BMP; not searched recursively).
    #[arg(long)]
    pub images: PathBuf,
    /// Pose CSV: image name, time, latitude/longitude/height or easting/northing/height,
    /// optional roll/pitch/yaw. Without it, the photos' EXIF GPS is used.
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// CRS of easting/northing in the pose file (default: the working CRS).
    #[arg(long)]
    pub poses_crs: Option<String>,
    /// Output folder: OUT/model (COLMAP, projected metres, with crs.txt) and the report.
    #[arg(long)]
    pub out: PathBuf,
    /// Working projected CRS (default: the WGS 84 / UTM zone of the mean longitude).
    #[arg(long)]
    pub crs: Option<String>,
    /// COLMAP camera model.
    #[arg(long, default_value = "SIMPLE_RADIAL")]
    pub camera_model: String,
    /// Focal length in pixels for every image (overrides EXIF).
    #[arg(long)]
    pub focal_length_px: Option<f64>,
    /// Sensor width (long side), millimetres, to turn EXIF FocalLength into pixels.
    #[arg(long)]
    pub sensor_width_mm: Option<f64>,
    /// Refine the focal length in bundle adjustment even when it is known.
    #[arg(long)]
    pub refine_focal: bool,
    /// Which image pairs are matched.
    #[arg(long, value_enum, default_value = "spatial")]
    pub matching: MatchingArg,
    /// Only images this close (horizontal, metres) are matched (the paper: 20).
    #[arg(long, default_value_t = 20.0)]
    pub max_match_distance_m: f64,
    /// At most this many nearest neighbours per image (spatial matching).
    #[arg(long, default_value_t = 50)]
    pub max_neighbors: usize,
    /// Window of sequential matching.
    #[arg(long, default_value_t = 10)]
    pub sequential_overlap: usize,
    /// COLMAP SiftExtraction.max_image_size, pixels.
    #[arg(long, default_value_t = 3200)]
    pub max_image_size: u32,
    /// COLMAP SiftExtraction.max_num_features.
    #[arg(long, default_value_t = 8192)]
    pub max_num_features: u32,
    /// Threads for COLMAP (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// SIFT on the GPU.
    #[arg(long, value_enum, default_value = "auto")]
    pub gpu: GpuArg,
    /// The COLMAP binary (default: $CITYDIFF_COLMAP or `colmap` on PATH).
    #[arg(long)]
    pub colmap: Option<PathBuf>,
    /// Mapper.init_min_tri_angle, degrees (relaxed for forward-moving drives).
    #[arg(long, default_value_t = 4.0)]
    pub init_min_tri_angle_deg: f64,
    /// Mapper.init_min_num_inliers.
    #[arg(long, default_value_t = 50)]
    pub init_min_num_inliers: u32,
    /// Mapper.abs_pose_min_num_inliers.
    #[arg(long, default_value_t = 15)]
    pub abs_pose_min_num_inliers: u32,
    /// Times the mapper may run (new random seed each time) while fewer than
    /// --min-inlier-fraction of the positioned images are registered and fit their positions
    /// (a bent model); the attempt with most such images is kept.
    #[arg(long, default_value_t = 5)]
    pub mapping_attempts: u32,
    /// See --mapping-attempts.
    #[arg(long, default_value_t = 0.8)]
    pub min_inlier_fraction: f64,
    /// An attempt whose agreeing images lie farther than this from their positions on
    /// average is also taken for bent and mapped again (metres).
    #[arg(long, default_value_t = 8.0)]
    pub max_fit_residual_m: f64,
    /// How the model is geo-registered to the GNSS positions.
    #[arg(long, value_enum, default_value = "auto")]
    pub georef: GeorefArg,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum MatchingArg {
    Spatial,
    Sequential,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum GpuArg {
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum GeorefArg {
    Auto,
    Positions,
    CameraUp,
}

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder. An existing folder is replaced only if an earlier demo made it.
    #[arg(long, default_value = "citydiff-demo")]
    pub out: PathBuf,
    /// Random seed of the synthetic city.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Registration optimiser [default: the config file's `register.optimizer` when it sets
    /// one, else fast]. The demo uses the fast solver so that it runs in seconds; the paper's
    /// PointNet (the `detect` default) takes about half a minute per tile.
    #[arg(long, value_enum)]
    pub optimizer: Option<OptimizerArg>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum OptimizerArg {
    Pointnet,
    Direct,
    Fast,
    None,
}

impl OptimizerArg {
    fn optimizer(self) -> crate::config::Optimizer {
        use crate::config::Optimizer as O;
        match self {
            OptimizerArg::Pointnet => O::Pointnet,
            OptimizerArg::Direct => O::Direct,
            OptimizerArg::Fast => O::Fast,
            OptimizerArg::None => O::None,
        }
    }
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// A point cloud file (PLY, LAS, LAZ, PCD, XYZ/CSV), a COLMAP model folder, a folder or a
    /// glob of tiles.
    pub path: PathBuf,
    /// CRS to assume when the input carries none, e.g. EPSG:32648.
    #[arg(long)]
    pub crs: Option<String>,
    /// Column names for header-less XYZ text, e.g. x,y,z,red,green,blue.
    #[arg(long, value_delimiter = ',')]
    pub columns: Option<Vec<String>>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// For a tile store: where to write the density map PNG (default STORE/density.png).
    #[arg(long)]
    pub density_png: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Random seed; the same seed gives identical files.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// City size in street blocks (x, y).
    #[arg(long, num_args = 2, value_names = ["NX", "NY"], conflicts_with = "area_km2")]
    pub blocks: Option<Vec<u32>>,
    /// City size as an area, square kilometres.
    #[arg(long)]
    pub area_km2: Option<f64>,
    /// District style.
    #[arg(long, value_enum, default_value = "business")]
    pub style: SynthStyle,
    /// Feature density factor (1 = default).
    #[arg(long)]
    pub density: Option<f64>,
    /// Drift scale factor (0 = no misalignment, 1 = default magnitudes).
    #[arg(long)]
    pub drift: Option<f64>,
    /// Distance between images along a drive, metres (paper: 0.6).
    #[arg(long)]
    pub image_spacing_m: Option<f64>,
    /// Write COLMAP text models instead of binary.
    #[arg(long)]
    pub text: bool,
    /// Also write each epoch as a LiDAR-like input in OUT/lidar: its points without tracks,
    /// with GPS times (before.ply, after.ply), and its drive's trajectory with times
    /// (before_trajectory.csv, after_trajectory.csv), for `detect --before-trajectory ...`.
    #[arg(long)]
    pub lidar_copy: bool,
    /// Also scan the city with a mobile LiDAR profiler on the same drives, into
    /// OUT/lidar_scan: before.ply, after.ply (with GPS times), their trajectories with times,
    /// and its own truth/ (`eval --truth OUT/lidar_scan`).
    #[arg(long)]
    pub lidar_scan: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SynthStyle {
    Business,
    Residential,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The synthetic city folder (from `citydiff synth`).
    #[arg(long)]
    pub truth: PathBuf,
    /// The result folder holding changes.ply (from `citydiff detect`).
    #[arg(
        long,
        required_unless_present = "baseline",
        conflicts_with = "baseline"
    )]
    pub result: Option<PathBuf>,
    /// Score a baseline instead of a result: plain C2C, or C2C after undoing the true drift.
    #[arg(long, value_enum)]
    pub baseline: Option<BaselineKind>,
    /// Where eval.json goes (default: the --result folder), and for a baseline also its
    /// changes.ply and after_registered.ply (default: TRUTH/baseline-KIND).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum BaselineKind {
    C2c,
    Oracle,
}

impl BaselineKind {
    fn baseline(self) -> crate::eval::Baseline {
        match self {
            BaselineKind::C2c => crate::eval::Baseline::C2c,
            BaselineKind::Oracle => crate::eval::Baseline::Oracle,
        }
    }

    fn name(self) -> &'static str {
        match self {
            BaselineKind::C2c => "c2c",
            BaselineKind::Oracle => "oracle",
        }
    }

    fn description(self) -> &'static str {
        match self {
            BaselineKind::C2c => "plain cloud-to-cloud distance, no registration",
            BaselineKind::Oracle => "cloud-to-cloud after undoing the true drift",
        }
    }
}

/// A baseline writes into a new or empty folder, or over an earlier baseline's (its
/// `eval.json` says `"method": "baseline ..."`), never into a run or an input folder.
fn check_baseline_dir(dir: &std::path::Path) -> anyhow::Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    if !dir.is_dir() {
        anyhow::bail!("{} exists and is not a folder", dir.display());
    }
    let empty = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .next()
        .is_none();
    if empty {
        return Ok(());
    }
    let method = std::fs::read(dir.join(crate::eval::REPORT_FILE))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v.get("method")?.as_str().map(str::to_owned));
    if !method.is_some_and(|m| m.starts_with("baseline ")) {
        anyhow::bail!(
            "{} is not empty and holds no earlier baseline: refusing to write a baseline into it; \
             give --out a new or empty folder",
            dir.display()
        );
    }
    Ok(())
}

/// Refuses to write `eval.json` over a file that is not an earlier evaluation's (a report
/// of `eval` names its `method`): `--out` may name any folder.
fn check_eval_target(path: &std::path::Path) -> anyhow::Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let ours = std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .is_some_and(|v| {
            v.get("method").is_some_and(|m| m.is_string()) && v.get("points").is_some()
        });
    anyhow::ensure!(
        ours,
        "{} exists and is not an earlier evaluation's report: refusing to replace it; give \
         --out another folder",
        path.display()
    );
    Ok(())
}

/// Refuses to write a density map over an existing file that is not an earlier density map
/// (a user's picture or an input given by mistake), or over a folder. `in_store` is the
/// default path inside the store, which holds only what citydiff wrote: there any PNG is
/// replaced (maps written before they carried their mark included).
fn check_png_target(path: &std::path::Path, in_store: bool) -> anyhow::Result<()> {
    use std::io::Read;
    if path.is_dir() {
        anyhow::bail!(
            "{} is a folder; give a file name for the PNG",
            path.display()
        );
    }
    if path.exists() {
        let mut head = [0u8; 8];
        let is_png = std::fs::File::open(path)
            .and_then(|mut f| f.read_exact(&mut head))
            .is_ok()
            && head == *b"\x89PNG\r\n\x1a\n";
        let ours = crate::store::is_density_png(path) || (in_store && is_png);
        if !ours {
            anyhow::bail!(
                "{} exists and is not a density map citydiff wrote: refusing to replace it; \
                 choose another path",
                path.display()
            );
        }
    }
    Ok(())
}

/// Runs a baseline on the synthetic city `truth` into `dir` (created), scores it and writes
/// `dir/eval.json`.
fn run_baseline_into(
    truth: &std::path::Path,
    kind: BaselineKind,
    dir: &std::path::Path,
    opts: &crate::eval::EvalOptions,
) -> anyhow::Result<crate::eval::EvalReport> {
    check_baseline_dir(dir)?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let report = crate::eval::run_baseline(truth, kind.baseline(), dir, opts)?;
    report.write_json(&dir.join(crate::eval::REPORT_FILE))?;
    Ok(report)
}

/// Parses the command line, runs it, and maps the outcome to an exit code.
pub fn run() -> ExitCode {
    install_panic_hook();
    let cli = Cli::parse();
    if let Some(msg) = repeated_config(std::env::args_os()) {
        say!("citydiff: error: {msg}");
        return ExitCode::from(EXIT_FATAL);
    }
    init_logging(cli.verbose);
    match dispatch(&cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            say!("citydiff: error: {}", error_text(&e));
            ExitCode::from(EXIT_FATAL)
        }
    }
}

/// clap refuses `--config` twice at one level, but a global option given before and after
/// the subcommand silently keeps the last one: refuse that too (the user meant one of them).
fn repeated_config(args: impl Iterator<Item = std::ffi::OsString>) -> Option<String> {
    let mut given = Vec::new();
    let mut args = args.skip(1);
    while let Some(a) = args.next() {
        let Some(a) = a.to_str() else { continue };
        if a == "--" {
            break;
        }
        if a == "--config" {
            given.push(
                args.next()
                    .map_or_else(String::new, |v| v.to_string_lossy().into()),
            );
        } else if let Some(v) = a.strip_prefix("--config=") {
            given.push(v.to_string());
        }
    }
    (given.len() > 1).then(|| {
        format!(
            "--config is given {} times ({}); give one configuration file",
            given.len(),
            given.join(", ")
        )
    })
}

/// An error and its causes, joined by `: `, leaving out a cause the text already holds (the
/// library's messages mostly name their source themselves).
fn error_text(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out
}

/// `tracing` events to stderr: warnings and errors always, then info, debug and trace with
/// `-v`, `-vv`, `-vvv` (stage starts and progress are info, per-tile events debug). Plain
/// text without colour codes, so the logs of batch runs stay readable.
fn init_logging(verbose: u8) {
    let level = match verbose {
        0 => tracing::Level::WARN,
        1 => tracing::Level::INFO,
        2 => tracing::Level::DEBUG,
        _ => tracing::Level::TRACE,
    };
    let _ = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(false)
        // (Its own report of a failed write goes to stderr too, and would panic there.)
        .log_internal_errors(false)
        .try_init();
}

/// A panic is a bug in citydiff, never a user's fault: say so briefly and ask for a report.
/// Panics that a decoder raises on corrupt input are caught by the readers
/// ([`crate::io::panic_is_expected`]) and reported as input errors instead.
fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        if crate::io::panic_is_expected() {
            return;
        }
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        // `print!` panics when stdout cannot be written: a closed pipe (`| head`) ends the
        // command quietly, as it would any Unix tool; another error (a full disk) is one.
        if let Some(why) = msg.strip_prefix("failed printing to stdout: ") {
            if why.contains("Broken pipe") {
                std::process::exit(0);
            }
            say!("citydiff: error: cannot write to stdout: {why}");
            std::process::exit(2);
        }
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        say!("citydiff: internal error{at}: {msg}\nplease report this with the command line that caused it");
    }));
}

fn load_config(cli: &Cli) -> anyhow::Result<Config> {
    match &cli.config {
        Some(p) => Ok(Config::load(p)?),
        None => Ok(Config::default()),
    }
}

/// The paths a command records as text (in `citydiff-run.json`, the store's manifest,
/// `report.json`), by flag: a path that is not UTF-8 is refused before any work, not when
/// the report is written at the end.
fn recorded_paths(c: &Command) -> Vec<(&'static str, &Path)> {
    fn stage<'a>(out: &'a Path, store: &'a Option<PathBuf>) -> Vec<(&'static str, &'a Path)> {
        let mut v = vec![("--out", out)];
        v.extend(store.as_deref().map(|s| ("--store", s)));
        v
    }
    match c {
        Command::Detect(a) => vec![
            ("--before", a.before.as_path()),
            ("--after", a.after.as_path()),
            ("--out", a.out.as_path()),
        ],
        Command::Ingest(a) => vec![
            ("--before", a.before.as_path()),
            ("--after", a.after.as_path()),
            ("--store", a.store.as_path()),
        ],
        Command::Register(a) => stage(&a.out, &a.store),
        Command::Compare(a) => stage(&a.stage.out, &a.stage.store),
        Command::Stitch(a) => stage(&a.out, &a.store),
        Command::Demo(a) => vec![("--out", a.out.as_path())],
        _ => Vec::new(),
    }
}

fn dispatch(cli: &Cli) -> anyhow::Result<u8> {
    for (flag, path) in recorded_paths(&cli.command) {
        if path.to_str().is_none() {
            anyhow::bail!(
                "{flag} {}: the path is not valid UTF-8, and the run records its paths as text; \
                 rename it",
                path.display()
            );
        }
    }
    let config = load_config(cli)?;
    match &cli.command {
        Command::DumpConfig => {
            print!("{}", config.to_commented_toml());
            Ok(0)
        }
        Command::Inspect(a) => inspect(a, &config),
        Command::Synth(a) => synth(a, cli.verbose),
        Command::Eval(a) => eval(a, &config),
        Command::Reconstruct(a) => reconstruct(a, cli.verbose),
        Command::Ingest(a) => ingest(a, &config),
        Command::Convert(a) => convert(a, &config),
        Command::Register(a) => stage(a, &config, cli.verbose, true, None),
        Command::Compare(a) => stage(
            &a.stage,
            &config,
            cli.verbose,
            false,
            a.debug_tile.as_deref(),
        ),
        Command::Stitch(a) => stitch(a, &config),
        Command::Detect(a) => detect(a, &config, cli.verbose).map(|(code, _)| code),
        Command::Demo(a) => demo(a, &config, cli.config.as_deref(), cli.verbose),
    }
}

fn synth(a: &SynthArgs, verbose: u8) -> anyhow::Result<u8> {
    use crate::synth::{ModelFormat, Style, SynthParams};
    let mut p = SynthParams {
        seed: a.seed,
        style: match a.style {
            SynthStyle::Business => Style::Business,
            SynthStyle::Residential => Style::Residential,
        },
        area_km2: a.area_km2,
        lidar_copy: a.lidar_copy,
        lidar_scan: a.lidar_scan,
        model_format: if a.text {
            ModelFormat::Text
        } else {
            ModelFormat::Binary
        },
        ..SynthParams::default()
    };
    if let Some(b) = &a.blocks {
        p.blocks_x = b[0];
        p.blocks_y = b[1];
    }
    if let Some(d) = a.density {
        p.density = d;
    }
    if let Some(d) = a.drift {
        p.drift_scale = d;
    }
    if let Some(s) = a.image_spacing_m {
        p.image_spacing_m = s;
    }
    if a.out.is_symlink() && !a.out.exists() {
        anyhow::bail!(
            "--out {} is a link to nothing (a dangling symbolic link); choose another --out",
            a.out.display()
        );
    }
    if a.out.exists() && !a.out.is_dir() {
        anyhow::bail!(
            "--out {} is a file, not a folder; choose another --out",
            a.out.display()
        );
    }
    if a.out.exists()
        && std::fs::read_dir(&a.out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        anyhow::bail!(
            "output folder {} exists and is not empty; choose another --out or remove it",
            a.out.display()
        );
    }
    let t0 = std::time::Instant::now();
    let mut progress = |line: &str| {
        if verbose > 0 {
            say!("synth: {line}");
        }
    };
    let summary = crate::synth::generate(&p, &a.out, &mut progress)?;
    for e in &summary.epochs {
        let changed: u64 = e.changed_points_by_kind.values().sum();
        say!(
            "synth: {}: {} images, {} points (mean track length {:.2}), {} changed points {:?}",
            e.epoch,
            e.images,
            e.points,
            e.mean_track_length,
            changed,
            e.changed_points_by_kind
        );
    }
    // Too few points to compare (a density far below 1): the city is of no use to detect.
    for e in summary.epochs.iter().filter(|e| e.points < 100) {
        say!(
            "citydiff: warning: the {} epoch has only {} points (--density {}): too few for \
             detect to compare",
            e.epoch,
            e.points,
            p.density
        );
    }
    if let Some(asked) = a.area_km2 {
        if summary.area_km2 > 1.5 * asked {
            say!(
                "citydiff: warning: --area-km2 {asked} is less than the smallest city (one \
                 block): the city is {:.3} km2",
                summary.area_km2
            );
        }
    }
    say!(
        "synth: {:.2} km2 city ({} x {} blocks) written to {} in {:.1} s",
        summary.area_km2,
        summary.blocks[0],
        summary.blocks[1],
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(0)
}

fn eval(a: &EvalArgs, config: &Config) -> anyhow::Result<u8> {
    use crate::eval::{self, EvalOptions};
    let opts = EvalOptions::from_config(config);
    let (report, out_dir) = match (a.baseline, &a.result) {
        (Some(kind), _) => {
            let out = a
                .out
                .clone()
                .unwrap_or_else(|| a.truth.join(format!("baseline-{}", kind.name())));
            (run_baseline_into(&a.truth, kind, &out, &opts)?, out)
        }
        (None, Some(result)) => {
            let out = a.out.clone().unwrap_or_else(|| result.clone());
            check_eval_target(&out.join(eval::REPORT_FILE))?;
            let report = eval::evaluate(&a.truth, result, &opts)?;
            // A new --out folder is made, as for a baseline.
            std::fs::create_dir_all(&out)
                .with_context(|| format!("cannot create {}", out.display()))?;
            report.write_json(&out.join(eval::REPORT_FILE))?;
            (report, out)
        }
        (None, None) => anyhow::bail!("give --result OUT_DIR or --baseline c2c|oracle"),
    };
    let json = out_dir.join(eval::REPORT_FILE);
    print!("{report}");
    say!("eval: scores written to {}", json.display());
    Ok(0)
}

/// Whether the configuration file at `path` sets `[register] optimizer` itself.
fn file_sets_optimizer(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .is_some_and(|t| {
            t.get("register")
                .and_then(|r| r.as_table())
                .is_some_and(|r| r.contains_key("optimizer"))
        })
}

/// What `citydiff demo` writes into its `--out` folder: the city, the result and the
/// baseline, and a marker that says the folder is the demo's.
const DEMO_ENTRIES: [&str; 3] = ["city", "result", "baseline-c2c"];
const DEMO_MARKER: &str = ".citydiff-demo";

/// Makes `out` ready for a new demo: creates it, or empties an earlier demo's folder of the
/// demo's own entries. A folder is the demo's when it holds the marker (written before
/// anything else, so a demo killed while it replaced an older one still counts) or an
/// earlier demo's `city/synth.json`, and nothing but the demo's entries: a file or folder
/// anyone else put there makes it refused, never deleted.
fn clear_demo_folder(out: &Path) -> anyhow::Result<()> {
    if out.exists() {
        let entries: Vec<std::ffi::OsString> = std::fs::read_dir(out)
            .with_context(|| format!("cannot read {}", out.display()))?
            .map(|e| e.map(|e| e.file_name()))
            .collect::<Result<_, _>>()
            .with_context(|| format!("cannot read {}", out.display()))?;
        let ours = out.join(DEMO_MARKER).is_file() || out.join("city/synth.json").is_file();
        let foreign: Vec<String> = entries
            .iter()
            .filter(|n| {
                !DEMO_ENTRIES
                    .iter()
                    .chain([&DEMO_MARKER])
                    .any(|d| n.as_os_str() == std::ffi::OsStr::new(d))
            })
            .map(|n| n.to_string_lossy().into_owned())
            .collect();
        anyhow::ensure!(
            entries.is_empty() || ours,
            "{} exists and was not made by `citydiff demo`; choose another --out",
            out.display()
        );
        anyhow::ensure!(
            foreign.is_empty(),
            "{} was made by `citydiff demo` but also holds {}, which the demo did not write; \
             move them or choose another --out (the demo replaces only {})",
            out.display(),
            foreign.join(", "),
            DEMO_ENTRIES.join(", ")
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::io::write_atomic(&out.join(DEMO_MARKER), |w| {
        std::io::Write::write_all(
            w,
            b"made by `citydiff demo`: it replaces city, result and baseline-c2c here\n",
        )
    })?;
    // The city last: while it stands, so does the older marker of ownership.
    for name in DEMO_ENTRIES.iter().rev() {
        let p = out.join(name);
        if p.exists() {
            std::fs::remove_dir_all(&p)
                .with_context(|| format!("cannot replace {}", p.display()))?;
        }
    }
    Ok(())
}

/// The README's first command: a small synthetic city, `detect` on it, and `eval`'s scores,
/// beside the plain cloud-to-cloud baseline.
fn demo(
    a: &DemoArgs,
    config: &Config,
    config_path: Option<&Path>,
    verbose: u8,
) -> anyhow::Result<u8> {
    use crate::eval::EvalOptions;
    let out = &a.out;
    clear_demo_folder(out)?;
    let city = out.join("city");
    let t0 = std::time::Instant::now();
    let params = crate::synth::SynthParams {
        seed: a.seed,
        ..crate::synth::SynthParams::default()
    };
    say!(
        "demo: generating a {}x{} block synthetic city (seed {}) in {}",
        params.blocks_x,
        params.blocks_y,
        a.seed,
        city.display()
    );
    let summary = crate::synth::generate(&params, &city, &mut |_| {})?;
    for e in &summary.epochs {
        say!(
            "demo:   {}: {} images, {} points",
            e.epoch,
            e.images,
            e.points
        );
    }
    let mut cfg = config.clone();
    cfg.register.optimizer = match a.optimizer {
        Some(o) => o.optimizer(),
        None if config_path.is_some_and(file_sets_optimizer) => config.register.optimizer,
        None => crate::config::Optimizer::Fast,
    };
    let result = out.join("result");
    say!(
        "demo: detect with the {} registration into {}",
        cfg.register.optimizer.name(),
        result.display()
    );
    let args = DetectArgs {
        before: city.join("before"),
        after: city.join("after"),
        out: result.clone(),
        crs: None,
        input: InputArgs::default(),
        tiling: TilingArgs::default(),
        threads: None,
        memory_budget: None,
    };
    let (code, _) = detect(&args, &cfg, verbose)?;
    let opts = EvalOptions::from_config(config);
    let report = crate::eval::evaluate(&city, &result, &opts)?;
    report.write_json(&result.join(crate::eval::REPORT_FILE))?;
    println!("== detect (the paper's method)\n{report}");
    let c2c_dir = out.join("baseline-c2c");
    let c2c = run_baseline_into(&city, BaselineKind::C2c, &c2c_dir, &opts)?;
    let line = |r: &crate::eval::EvalReport| {
        let o = &r.points.objects;
        format!(
            "mIoU {:.3}, F1 disappeared {:.3}, F1 appeared {:.3}, objects found {}/{}",
            r.points.miou.unwrap_or(f64::NAN),
            r.points.f1_disappeared.unwrap_or(f64::NAN),
            r.points.f1_appeared.unwrap_or(f64::NAN),
            o.overall.found,
            o.overall.changed
        )
    };
    println!("demo: detect        {}", line(&report));
    println!(
        "demo: plain C2C     {} ({})",
        line(&c2c),
        BaselineKind::C2c.description()
    );
    println!(
        "demo: finished in {:.1} s; open {}",
        t0.elapsed().as_secs_f64(),
        result.join("report.html").display()
    );
    Ok(code)
}

fn reconstruct(a: &ReconstructArgs, verbose: u8) -> anyhow::Result<u8> {
    use crate::reconstruct::{
        georef::GeorefMethod, MatchingMode, ReconstructError, ReconstructOptions,
    };
    let parse_crs = |s: &Option<String>, flag: &str| -> anyhow::Result<Option<crate::crs::Crs>> {
        s.as_deref()
            .map(|t| crate::crs::Crs::parse(t).with_context(|| format!("{flag} {t}")))
            .transpose()
    };
    let mut o = ReconstructOptions::new(a.images.clone(), a.out.clone());
    o.poses = a.poses.clone();
    o.poses_crs = parse_crs(&a.poses_crs, "--poses-crs")?;
    o.crs = parse_crs(&a.crs, "--crs")?;
    o.camera_model = crate::camera::CameraModel::from_name(&a.camera_model.to_ascii_uppercase())
        .with_context(|| {
            format!(
                "--camera-model {}: not a COLMAP camera model",
                a.camera_model
            )
        })?;
    o.focal_length_px = a.focal_length_px;
    o.sensor_width_mm = a.sensor_width_mm;
    o.refine_focal_length = a.refine_focal;
    o.matching = match a.matching {
        MatchingArg::Spatial => MatchingMode::Spatial,
        MatchingArg::Sequential => MatchingMode::Sequential,
    };
    o.max_match_distance_m = a.max_match_distance_m;
    o.max_neighbors = a.max_neighbors;
    o.sequential_overlap = a.sequential_overlap;
    o.max_image_size_px = a.max_image_size;
    o.max_num_features = a.max_num_features;
    o.num_threads = a.threads;
    o.use_gpu = match a.gpu {
        GpuArg::Auto => None,
        GpuArg::On => Some(true),
        GpuArg::Off => Some(false),
    };
    o.colmap_bin = a.colmap.clone();
    o.init_min_tri_angle_deg = a.init_min_tri_angle_deg;
    o.init_min_num_inliers = a.init_min_num_inliers;
    o.abs_pose_min_num_inliers = a.abs_pose_min_num_inliers;
    o.mapping_attempts = a.mapping_attempts;
    o.min_inlier_fraction = a.min_inlier_fraction;
    o.max_fit_residual_m = a.max_fit_residual_m;
    o.georef.method = match a.georef {
        GeorefArg::Auto => GeorefMethod::Auto,
        GeorefArg::Positions => GeorefMethod::Positions,
        GeorefArg::CameraUp => GeorefMethod::CameraUp,
    };
    let mut progress = |line: &str| {
        if verbose > 0 || std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            say!("reconstruct: {line}");
        }
    };
    match crate::reconstruct::reconstruct(&o, &mut progress) {
        Ok(report) => {
            print!("{report}");
            Ok(0)
        }
        // A model of some of the images was written, with its report: a partial result.
        // None registered leaves nothing: fatal.
        Err(e @ ReconstructError::TooFewRegistered { registered, .. }) if registered > 0 => {
            say!("citydiff: {e}");
            Ok(EXIT_PARTIAL)
        }
        Err(e) => Err(e.into()),
    }
}

fn ingest(a: &IngestArgs, config: &Config) -> anyhow::Result<u8> {
    use crate::store::{self, IngestOptions};
    let mut cfg = config.clone();
    a.tiling.apply(&mut cfg);
    if let Some(c) = &a.crs {
        cfg.input.crs = c.clone();
    }
    cfg.validate("command line")?;
    let mut opts = IngestOptions::from_config(&cfg, &a.store)?;
    if let Some(b) = &a.memory_budget {
        opts.memory_budget_bytes = memory_budget(b)?;
    }
    a.input.apply(&mut opts);
    opts.force = a.force;
    if let Some(png) = &a.density_png {
        check_png_target(png, false)?;
    }
    let progress = ingest_progress;
    let report = store::ingest(&a.before, &a.after, &opts, &progress)?;
    print!("{report}");
    if let Some(png) = &a.density_png {
        let s = store::Store::open(&a.store)?;
        store::density_png(&s, png)?;
        say!("ingest: density map written to {}", png.display());
    }
    Ok(0)
}

/// A progress reporter for the tile stages: an indicatif bar per stage on a terminal, a log
/// line every tenth of the tiles with `-v`, nothing otherwise.
fn stage_progress(verbose: u8) -> impl FnMut(crate::pipeline::Progress<'_>) {
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut bar: Option<(String, indicatif::ProgressBar)> = None;
    move |p: crate::pipeline::Progress<'_>| {
        if tty {
            if bar.as_ref().is_none_or(|(s, _)| s != p.stage) {
                if let Some((_, b)) = bar.take() {
                    b.finish();
                }
                let b = indicatif::ProgressBar::new(p.total as u64);
                b.set_style(
                    indicatif::ProgressStyle::with_template(
                        "{prefix:>9} [{bar:40}] {pos}/{len} tiles {elapsed} (eta {eta})",
                    )
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                    .progress_chars("=> "),
                );
                b.set_prefix(p.stage.to_string());
                bar = Some((p.stage.to_string(), b));
            }
            if let Some((_, b)) = &bar {
                b.set_position(p.done as u64);
                if p.done == p.total {
                    b.finish();
                }
            }
        } else if verbose > 0 && (p.done == p.total || p.done % (p.total / 10).max(1) == 0) {
            tracing::info!(stage = p.stage, done = p.done, total = p.total, "progress");
        }
    }
}

fn ingest_progress(p: &crate::store::IngestProgress) {
    use crate::store::IngestProgress;
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return;
    }
    match p {
        IngestProgress::Reading {
            epoch,
            points,
            total,
        } => match total {
            Some(t) => say_inline!("\r   ingest reading {epoch}: {points}/{t} points   "),
            None => say_inline!("\r   ingest reading {epoch}: {points} points   "),
        },
        IngestProgress::Finalised { done, total } => {
            say_inline!("\r   ingest tiles {done}/{total}                 ");
            if done == total {
                say!("");
            }
        }
    }
}

/// `--memory-budget`'s value in bytes (`2GiB`, `512MiB`, ...).
fn memory_budget(b: &str) -> anyhow::Result<u64> {
    crate::store::parse_bytes(b).map_err(|e| anyhow::anyhow!("--memory-budget {b}: {e}"))
}

/// Prints failures and maps them to the exit code.
fn failures_exit(failures: &[String]) -> u8 {
    for f in failures {
        say!("citydiff: failed: {f}");
    }
    if failures.is_empty() {
        0
    } else {
        EXIT_PARTIAL
    }
}

fn detect(
    a: &DetectArgs,
    config: &Config,
    verbose: u8,
) -> anyhow::Result<(u8, crate::pipeline::DetectReport)> {
    use crate::pipeline::{self, DetectOptions};
    let mut cfg = config.clone();
    if let Some(c) = &a.crs {
        cfg.input.crs = c.clone();
    }
    a.tiling.apply(&mut cfg);
    if let Some(t) = a.threads {
        cfg.pipeline.threads = t;
    }
    if let Some(b) = &a.memory_budget {
        cfg.pipeline.memory_budget_bytes = memory_budget(b)?;
    }
    cfg.validate("command line")?;
    let store_dir = pipeline::RunDir::new(&a.out).store();
    let mut ingest_opts = crate::store::IngestOptions::from_config(&cfg, &store_dir)?;
    a.input.apply(&mut ingest_opts);
    let opts = DetectOptions {
        before: a.before.clone(),
        after: a.after.clone(),
        out: a.out.clone(),
        threads: cfg.pipeline.threads,
    };
    let mut progress = stage_progress(verbose);
    let report = pipeline::detect(&opts, &cfg, &ingest_opts, &ingest_progress, &mut progress)?;
    let s = &report.stitch;
    println!(
        "detect: {} tiles ({} ok, {} skipped, {} failed); {} disappeared and {} appeared points in {} regions",
        s.tiles, s.tiles_ok, s.tiles_skipped, s.tiles_failed, s.disappeared_points, s.appeared_points, s.regions
    );
    let times: Vec<String> = report
        .timings
        .iter()
        .map(|(k, v)| format!("{k} {v:.1} s"))
        .collect();
    println!("detect: {}", times.join(", "));
    for w in &s.warnings {
        say!("citydiff: warning: {w}");
    }
    println!("detect: report {}", a.out.join("report.html").display());
    let mut failures: Vec<String> = report
        .stages
        .iter()
        .flat_map(|st| st.failures.clone())
        .collect();
    failures.sort();
    failures.dedup();
    Ok((failures_exit(&failures), report))
}

fn stage(
    a: &StageArgs,
    config: &Config,
    verbose: u8,
    register: bool,
    debug_tile: Option<&str>,
) -> anyhow::Result<u8> {
    use crate::pipeline::{self, RunDir, Shard, StageOptions};
    let shard = Shard::parse(&a.shard)?;
    let budgeted;
    let config = match &a.memory_budget {
        Some(b) => {
            let mut c = config.clone();
            c.pipeline.memory_budget_bytes = memory_budget(b)?;
            c.validate("command line")?;
            budgeted = c;
            &budgeted
        }
        None => config,
    };
    pipeline::check_stage_dir(&a.out, a.store.as_deref())?;
    let run = RunDir::new(&a.out);
    let store_dir = a.store.clone().unwrap_or_else(|| run.store());
    let store = crate::store::Store::open(&store_dir)?;
    let opts = StageOptions::new(shard, a.threads.unwrap_or(config.pipeline.threads))?;
    if let Some(t) = debug_tile {
        let id = parse_tile_id(t)?;
        for path in opts.install(|| pipeline::compare_debug(&store, &run, id, config))? {
            println!("{}", path.display());
        }
        return Ok(0);
    }
    let mut progress = stage_progress(verbose);
    let (summary, stage) = if register {
        let s = pipeline::register_store(&store, &run, config, &opts, &mut progress)?.0;
        (s, pipeline::Stage::Register)
    } else {
        let s = pipeline::compare_store(&store, &run, config, &opts, &mut progress)?.0;
        (s, pipeline::Stage::Compare)
    };
    // For the report of the `stitch` that runs later, in another process.
    pipeline::save_shard_summary(&store, &run, config, stage, shard, &summary)?;
    println!(
        "{}: shard {}/{}: {} tiles ({} computed, {} reused; {} ok, {} skipped, {} failed) in {:.1} s",
        summary.stage,
        shard.index,
        shard.count,
        summary.tiles,
        summary.computed,
        summary.reused,
        summary.ok,
        summary.skipped,
        summary.failed,
        summary.elapsed_s
    );
    for w in &summary.warnings {
        say!("citydiff: warning: {w}");
    }
    Ok(failures_exit(&summary.failures))
}

/// A tile id as `IX_IY` (the store's file names) or `IX,IY`.
fn parse_tile_id(s: &str) -> anyhow::Result<crate::tiling::TileId> {
    let (x, y) = s
        .split_once(['_', ','])
        .ok_or_else(|| anyhow::anyhow!("--debug-tile {s:?}: expected IX_IY, e.g. 2467_954"))?;
    let num = |v: &str| {
        v.trim()
            .parse::<i32>()
            .map_err(|e| anyhow::anyhow!("--debug-tile {s:?}: {v:?}: {e}"))
    };
    Ok(crate::tiling::TileId {
        ix: num(x)?,
        iy: num(y)?,
    })
}

fn convert(a: &ConvertArgs, config: &Config) -> anyhow::Result<u8> {
    use crate::io::ply::{default_properties, PlyWriter};
    let ext = a
        .output
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    anyhow::ensure!(
        matches!(ext.as_str(), "ply" | "las" | "laz"),
        "{}: the output must end in .ply, .las or .laz",
        a.output.display()
    );
    anyhow::ensure!(
        a.force || !a.output.exists(),
        "{} exists; pass --force to replace it",
        a.output.display()
    );
    let same = match (
        std::fs::canonicalize(&a.input),
        std::fs::canonicalize(&a.output),
    ) {
        (Ok(i), Ok(o)) => i == o,
        _ => false,
    };
    anyhow::ensure!(
        !same,
        "{}: input and output are the same file",
        a.output.display()
    );
    let opts = read_options(a.crs.as_deref(), a.columns.as_deref(), config)?;
    let mut reader = crate::io::open(&a.input, &opts)?;
    let info = reader.info().clone();
    warn_crs_not_used(&opts, &info);
    // A folder or glob may take in the output itself (an earlier conversion beside the tiles).
    if let Ok(out) = std::fs::canonicalize(&a.output) {
        anyhow::ensure!(
            !info
                .files
                .iter()
                .any(|f| std::fs::canonicalize(f).is_ok_and(|f| f == out)),
            "{}: the output is one of the input's files ({}); write it elsewhere",
            a.output.display(),
            a.input.display()
        );
    }
    // A geographic CRS (given with --crs to a file without one, most often) must find
    // degrees: a projected cloud tagged EPSG:4326 would be written as nonsense.
    let geographic = info
        .crs
        .as_ref()
        .filter(|c| c.kind == crate::crs::CrsKind::Geographic);
    let mut first = 0u64;
    let mut check_degrees = |chunk: &crate::cloud::Cloud| -> anyhow::Result<()> {
        if let Some(crs) = geographic {
            if let Some(i) = chunk
                .xyz
                .iter()
                .position(|p| !((-180.0..=360.0).contains(&p[0]) && p[1].abs() <= 90.0))
            {
                let p = chunk.xyz[i];
                anyhow::bail!(
                    "point {} of {} lies at x {}, y {}: not a longitude and latitude in \
                     degrees, as its CRS {crs} would have them (a projected cloud? name its \
                     CRS with --crs)",
                    first + i as u64,
                    a.input.display(),
                    p[0],
                    p[1]
                );
            }
        }
        first += chunk.len() as u64;
        Ok(())
    };
    let mut chunk = crate::cloud::Cloud::default();
    let n = if ext == "ply" {
        // Streamed: one chunk in memory at a time.
        let comments: Vec<String> = info
            .crs
            .as_ref()
            .and_then(crate::io::ply::crs_comment)
            .into_iter()
            .collect();
        let mut w = PlyWriter::create(&a.output, &default_properties(&info.schema), &comments)?;
        while reader.read_chunk(&mut chunk, config.input.chunk_points)? > 0 {
            check_degrees(&chunk)?;
            w.write_chunk(&chunk)?;
        }
        w.finish()?
    } else {
        let mut all = crate::cloud::Cloud::with_schema(&info.schema, 0);
        while reader.read_chunk(&mut chunk, config.input.chunk_points)? > 0 {
            check_degrees(&chunk)?;
            all.append(&chunk);
        }
        crate::io::las::write_las(&a.output, &all, info.crs.as_ref(), &Default::default())?;
        all.len() as u64
    };
    println!(
        "convert: {} points from {} ({}) to {}",
        n,
        a.input.display(),
        info.format,
        a.output.display()
    );
    Ok(0)
}

fn stitch(a: &StitchArgs, config: &Config) -> anyhow::Result<u8> {
    use crate::pipeline::{self, RunDir};
    pipeline::check_stage_dir(&a.out, a.store.as_deref())?;
    let run = RunDir::new(&a.out);
    let store_dir = a.store.clone().unwrap_or_else(|| run.store());
    let store = crate::store::Store::open(&store_dir)?;
    // In a pool of `pipeline.threads`, as the other stages.
    let opts = pipeline::StageOptions::new(pipeline::Shard::ALL, config.pipeline.threads)?;
    // The stage subcommands' summaries of their shards, for the report (each ran in its own
    // process).
    let sopts = pipeline::StitchOptions {
        stages: pipeline::shard_summaries(&store, &run, config),
        ..Default::default()
    };
    let report = opts.install(|| pipeline::stitch(&store, &run, config, &sopts))?;
    println!(
        "stitch: {} tiles; {} disappeared and {} appeared points in {} regions",
        report.tiles, report.disappeared_points, report.appeared_points, report.regions
    );
    for w in &report.warnings {
        say!("citydiff: warning: {w}");
    }
    println!("stitch: report {}", a.out.join("report.html").display());
    Ok(failures_exit(&report.failures))
}

fn read_options(
    crs: Option<&str>,
    columns: Option<&[String]>,
    config: &Config,
) -> anyhow::Result<crate::io::ReadOptions> {
    let crs_text = crs
        .map(str::to_string)
        .or_else(|| (!config.input.crs.is_empty()).then(|| config.input.crs.clone()));
    let crs = match crs_text {
        Some(t) => Some(crate::crs::Crs::parse(&t).with_context(|| format!("--crs {t}"))?),
        None => None,
    };
    Ok(crate::io::ReadOptions {
        xyz_columns: columns.map(|c| c.to_vec()),
        crs,
        force_crs: false,
        target_crs: None,
    })
}

/// `--crs` (input.crs) is for inputs without a CRS; says so on stderr where the input names
/// another, in which it is read (as ingest and detect warn).
fn warn_crs_not_used(opts: &crate::io::ReadOptions, info: &crate::io::CloudInfo) {
    if let Some(w) = info.crs_not_used(opts) {
        say!("citydiff: warning: {w}");
    }
}

fn inspect(a: &InspectArgs, config: &Config) -> anyhow::Result<u8> {
    if a.path.join(crate::store::MANIFEST).is_file() {
        let summary = crate::store::inspect_store(&a.path)?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&summary)?);
            // Asked for by name, the map is written beside the JSON (which stays alone on
            // stdout).
            if let Some(png) = &a.density_png {
                check_png_target(png, false)?;
                let s = crate::store::Store::open(&a.path)?;
                crate::store::density_png(&s, png)?;
            }
        } else {
            print!("{summary}");
            let png = a
                .density_png
                .clone()
                .unwrap_or_else(|| a.path.join("density.png"));
            check_png_target(&png, a.density_png.is_none())?;
            let s = crate::store::Store::open(&a.path)?;
            crate::store::density_png(&s, &png)?;
            println!("density map: {}", png.display());
        }
        return Ok(0);
    }
    if let Some(png) = &a.density_png {
        anyhow::bail!(
            "--density-png {}: the density map is drawn of a store (a folder `citydiff ingest` \
             made), and {} is not one; ingest it first",
            png.display(),
            a.path.display()
        );
    }
    let opts = read_options(a.crs.as_deref(), a.columns.as_deref(), config)?;
    let report = crate::inspect::inspect_path(&a.path, &opts, config.input.chunk_points)?;
    for w in &report.warnings {
        say!("citydiff: warning: {w}");
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{report}");
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_file_sets_the_optimizer_only_when_it_names_it() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        for (text, sets) in [
            ("[register]\noptimizer = \"pointnet\"\n", true),
            ("[register]\nsteps = 10\n", false),
            ("[compare]\noptimizer = 1\n", false),
            ("not toml [", false),
        ] {
            std::fs::write(&p, text).unwrap();
            assert_eq!(file_sets_optimizer(&p), sets, "{text}");
        }
        assert!(!file_sets_optimizer(&dir.path().join("missing.toml")));
    }
}
