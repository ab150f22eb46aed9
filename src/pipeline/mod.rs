//! The tile pipeline (issue 7): from a tile store to per-tile warps and per-tile changes, then
//! one city-wide change layer.
//!
//! Sits after ingest ([`crate::store`]) and drives the per-tile stages: [`register_store`] runs
//! [`crate::register::register_tile`] on every tile, [`compare_store`] warps each tile's after
//! points by the blended field of the tile's own and its eight neighbours' warps and runs
//! [`crate::compare::compare_clouds`], and [`stitch()`] joins the per-tile results into regions
//! and writes the outputs ([`outputs`], [`html`]). [`detect`] runs all of it.
//!
//! Every stage is a bounded channel pipeline (`run_tiles`): one producer sends the tiles in
//! Morton order with a sequence number into a `crossbeam` channel of `channel_capacity` slots,
//! `threads` workers (fewer when there are fewer tiles, or when the memory budget holds fewer
//! of the largest tile: `budget_workers`) load a tile from the memory-mapped
//! store, work on it (rayon inside, in a pool of the worker's own of `threads / workers`
//! threads) and send the result into a second bounded channel, and the calling thread writes
//! each result atomically and hands it back in sequence order. A full channel blocks its
//! sender, so at most `threads + 2 * channel_capacity` tiles are in flight whatever the city's
//! size.
//! Registration finishes for all tiles (of a shard) before comparison starts, so a tile is
//! only compared once the warps of its neighbours exist. The compare workers share each
//! tile's after core, warped once (`warped`), within what the memory budget leaves.
//!
//! Per-tile results live in `OUT/tiles/` (see [`RunDir`]); a tile whose result file exists is
//! not computed again, which makes a killed run resumable, and `--shard I/N` picks every N-th
//! tile of the Morton order, so N machines sharing a filesystem split a city. Tile results do
//! not depend on the thread count (every parallel sum in the stages uses fixed chunks added in
//! order), so outputs are byte-identical for any `--threads` and any sharding.

pub mod html;
pub mod outputs;
pub mod stitch;
mod warped;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, TRACK_SAMPLE};
use crate::compare::{
    compare_clouds_with, warp_views, EpochStable, Responses, StageCounts, Tracks, Traversal, View,
};
use crate::config::Config;
use crate::eval::ChangeSet;
use crate::io::IoError;
use crate::register::{register_tile, TileSpec, TileWarp, WarpField};
use crate::store::{Epoch, Store, StoreError};
use crate::tiling::TileId;
use warped::WarpedCores;

pub use stitch::{stitch, Region, StitchOptions, StitchReport};

/// Errors of the pipeline. Per-tile failures are not errors: they are recorded in the tile's
/// result and the report, and the run goes on.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{path}: {msg}")]
    Result { path: PathBuf, msg: String },
    #[error("invalid option {name}: {msg}")]
    Option { name: &'static str, msg: String },
    #[error("{stage}: tile {tile} has no {what} result yet ({path}); run `citydiff {what}` on every shard first")]
    Missing {
        stage: &'static str,
        what: &'static str,
        tile: TileId,
        path: PathBuf,
    },
    #[error("a worker thread of the {0} stage stopped unexpectedly")]
    Worker(&'static str),
    #[error("tile {0} is not in the store (`citydiff inspect STORE` lists the tiles)")]
    NoTile(TileId),
    #[error("tile {0} has points in one epoch only: nothing to compare")]
    OneEpoch(TileId),
    #[error("the epochs share no tile: before ({before}) spans {before_span}, after ({after}) spans {after_span}; every point would be a change (check their CRSs: `--crs`, or each input's own)")]
    NoOverlap {
        before: PathBuf,
        after: PathBuf,
        before_span: String,
        after_span: String,
    },
    #[error("the {epoch} epoch ({source_path}) has no points: every point of the other would be a change (an empty or wrong input?)")]
    EmptyEpoch {
        epoch: &'static str,
        source_path: PathBuf,
    },
}

/// Which tiles a process handles: tile `k` of the Morton order belongs to shard `k % count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Every tile.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Parses `I/N` (0 ≤ I < N), the form of Slurm's `$SLURM_ARRAY_TASK_ID/N` and a
    /// Kubernetes Indexed Job's `$JOB_COMPLETION_INDEX/N`.
    pub fn parse(s: &str) -> Result<Shard, PipelineError> {
        let bad = |msg: String| PipelineError::Option {
            name: "--shard",
            msg,
        };
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| bad(format!("{s:?}: expected I/N, e.g. 0/4")))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| bad(format!("{s:?}: {i:?} is not a shard index")))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| bad(format!("{s:?}: {n:?} is not a shard count")))?;
        if count == 0 || index >= count {
            return Err(bad(format!("{s:?}: need 0 <= I < N")));
        }
        Ok(Shard { index, count })
    }

    /// Whether the tile at position `seq` of the Morton order is this shard's.
    pub fn owns(&self, seq: usize) -> bool {
        seq % self.count == self.index
    }
}

/// The layout of a run's output folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> RunDir {
        RunDir { root: root.into() }
    }
    /// The tile store (`OUT/store`).
    pub fn store(&self) -> PathBuf {
        self.root.join("store")
    }
    /// A stage's results, `OUT/tiles/STAGE` (its tile records and shard summaries).
    pub fn stage_dir(&self, stage: Stage) -> PathBuf {
        self.root.join("tiles").join(stage.name())
    }
    /// Per-tile registration results, `OUT/tiles/register/tile_X_Y.json`.
    pub fn warp_path(&self, id: TileId) -> PathBuf {
        self.stage_dir(Stage::Register)
            .join(format!("tile_{}_{}.json", id.ix, id.iy))
    }
    /// Per-tile comparison status, `OUT/tiles/compare/tile_X_Y.json`.
    pub fn compare_path(&self, id: TileId) -> PathBuf {
        self.stage_dir(Stage::Compare)
            .join(format!("tile_{}_{}.json", id.ix, id.iy))
    }
    /// Removes what killed writers left in the run's folders: temporaries of tile results
    /// and outputs (see [`crate::io::temp`]). Each stage calls it when it starts.
    pub fn remove_leftovers(&self) {
        for dir in [
            self.root.clone(),
            self.stage_dir(Stage::Register),
            self.stage_dir(Stage::Compare),
        ] {
            for p in crate::io::temp::remove_leftovers(&dir) {
                tracing::info!("removed {}, left by a killed writer", p.display());
            }
        }
    }
    /// A stage subcommand's summary of its shard, `OUT/tiles/STAGE/shard_I_of_N.json`.
    pub fn shard_summary_path(&self, stage: Stage, shard: Shard) -> PathBuf {
        self.stage_dir(stage)
            .join(format!("shard_{}_of_{}.json", shard.index, shard.count))
    }
    /// Per-tile changed points (the `changes.ply` format, region -1),
    /// `OUT/tiles/compare/tile_X_Y.ply`.
    pub fn changes_path(&self, id: TileId) -> PathBuf {
        self.stage_dir(Stage::Compare)
            .join(format!("tile_{}_{}.ply", id.ix, id.iy))
    }
}

/// How a tile fared in a stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TileState {
    /// Computed.
    Ok,
    /// Nothing to do (an epoch has no points there); not an error.
    Skipped,
    /// Failed; the message says why. The rest of the run goes on.
    Failed,
}

/// A tile's registration result as stored in `OUT/tiles/register/`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RegisterRecord {
    pub tile: TileId,
    /// What the result was computed from ([`stage_key`]); a record under another key is
    /// recomputed, never reused.
    #[serde(default)]
    pub key: String,
    pub state: TileState,
    pub message: Option<String>,
    /// The warp (its `elapsed_s` zeroed so that the file is reproducible).
    pub warp: Option<TileWarp>,
    /// Wall time, seconds (informative).
    pub elapsed_s: f64,
}

/// A tile's comparison result as stored in `OUT/tiles/compare/` (the points are in the
/// `.ply` beside it).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CompareRecord {
    pub tile: TileId,
    /// What the result was computed from ([`stage_key`]).
    #[serde(default)]
    pub key: String,
    pub state: TileState,
    pub message: Option<String>,
    pub disappeared: usize,
    pub appeared: usize,
    pub before_counts: Option<StageCountsRecord>,
    pub after_counts: Option<StageCountsRecord>,
    /// Neighbour warps the field of this tile was blended from.
    pub warps_used: usize,
    /// Digest of the registration results of the tile and its neighbours it was compared
    /// with (`Registrations::key_of`): a result is reused only over the same ones, so a tile
    /// registered again (a failed one, once its cause is fixed) has its neighbourhood compared
    /// again. Empty in records written before it was recorded (recomputed).
    #[serde(default)]
    pub warps: String,
    pub warnings: Vec<String>,
    pub elapsed_s: f64,
}

/// [`StageCounts`] as stored.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageCountsRecord {
    pub points: usize,
    pub ground: usize,
    pub stable: usize,
    pub above_threshold: usize,
    pub after_isolated: usize,
    pub after_fov: usize,
    pub after_free_space: usize,
    pub labelled: usize,
}

impl From<&StageCounts> for StageCountsRecord {
    fn from(c: &StageCounts) -> Self {
        StageCountsRecord {
            points: c.points,
            ground: c.ground,
            stable: c.stable,
            above_threshold: c.above_threshold,
            after_isolated: c.after_isolated,
            after_fov: c.after_fov,
            after_free_space: c.after_free_space,
            labelled: c.labelled,
        }
    }
}

/// What a stage did in this process.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageSummary {
    pub stage: String,
    /// The shard (`I/N`) of a stage subcommand's summary, read back by `stitch` from
    /// [`RunDir::shard_summary_path`]; none in `detect`'s, which runs every tile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<String>,
    /// Tiles of this shard.
    pub tiles: usize,
    /// Tiles computed now.
    pub computed: usize,
    /// Tiles whose result existed (a resumed run).
    pub reused: usize,
    pub ok: usize,
    pub skipped: usize,
    pub failed: usize,
    /// `tile: message` of each failed tile.
    pub failures: Vec<String>,
    /// What the stage warned about (a memory budget its largest tile does not fit in).
    pub warnings: Vec<String>,
    pub elapsed_s: f64,
}

/// Progress of a stage, for a bar.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    pub stage: &'a str,
    pub done: usize,
    pub total: usize,
}

/// Knobs of the per-tile stages.
#[derive(Debug, Clone)]
pub struct StageOptions {
    pub shard: Shard,
    /// Worker threads (0 = all cores); also the size of the rayon pool the work runs in.
    pub threads: usize,
    pool: Option<std::sync::Arc<rayon::ThreadPool>>,
}

impl Default for StageOptions {
    fn default() -> Self {
        StageOptions {
            shard: Shard::ALL,
            threads: 0,
            pool: None,
        }
    }
}

impl StageOptions {
    /// Options for `threads` workers (0 = all cores) on `shard`.
    pub fn new(shard: Shard, threads: usize) -> Result<Self, PipelineError> {
        if threads > MAX_THREADS {
            return Err(PipelineError::Option {
                name: "--threads",
                msg: format!(
                    "{threads} is more than {MAX_THREADS}; give 0 (every core) or a number up to \
                     the cores of the machine (more do not make a run faster)"
                ),
            });
        }
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        if threads > 2 * cores {
            tracing::warn!(
                "--threads {threads} on {cores} cores: threads beyond the cores only cost their \
                 start-up and memory (a thousand made a four-tile run 20 times slower); give 0 \
                 for every core"
            );
        }
        let mut o = StageOptions {
            shard,
            threads,
            ..Default::default()
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(o.workers())
            .thread_name(|i| format!("citydiff-{i}"))
            .build()
            .map_err(|e| PipelineError::Option {
                name: "--threads",
                msg: format!("cannot start {} threads: {e}", o.workers()),
            })?;
        o.pool = Some(std::sync::Arc::new(pool));
        Ok(o)
    }

    fn workers(&self) -> usize {
        if self.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            self.threads
        }
    }

    /// The workers a stage of `tiles` tiles runs, at most `max_workers` (the budget's,
    /// [`budget_workers`]): one per thread, at most one per tile, at least one.
    fn stage_workers(&self, tiles: usize, max_workers: usize) -> usize {
        self.workers().min(tiles.max(1)).min(max_workers.max(1))
    }

    /// One rayon pool per tile worker, `threads / workers` threads each (at least one): a
    /// worker's tile runs in its own pool. In one shared pool a thread that waits for a
    /// parallel loop of its tile takes up another tile's job meanwhile, so a tile's wall time
    /// holds another's, more tiles than workers are in memory at once, and a serial part of a
    /// tile (a tree build) leaves a core idle; with as many tiles as threads each tile runs on
    /// one thread, the bench district's comparison stage in 23.1-24.0 s against 25.6-27.7 s
    /// (same outputs).
    fn worker_pools(&self, workers: usize) -> Result<Vec<rayon::ThreadPool>, PipelineError> {
        let per_worker = (self.workers() / workers.max(1)).max(1);
        (0..workers)
            .map(|w| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(per_worker)
                    .thread_name(move |i| format!("citydiff-{w}-{i}"))
                    .build()
                    .map_err(|e| PipelineError::Option {
                        name: "--threads",
                        msg: format!("cannot start {per_worker} threads for worker {w}: {e}"),
                    })
            })
            .collect()
    }

    /// Runs `f` in this run's rayon pool (or the global one).
    pub(crate) fn install<T: Send>(&self, f: impl FnOnce() -> T + Send) -> T {
        match &self.pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }
}

/// The most worker threads a run takes (`--threads`, `pipeline.threads`): beyond the cores,
/// threads only cost their start-up (a thousand made a four-tile run 20 times slower).
pub const MAX_THREADS: usize = 1024;

/// The grid's tile as the registration sees it.
pub fn tile_spec(store: &Store, id: TileId) -> TileSpec {
    let b = store.grid().core_bounds(id);
    TileSpec {
        core_min: [b.min[0], b.min[1]],
        core_max: [b.max[0], b.max[1]],
        buffer_m: store.grid().buffer,
    }
}

/// The bounded pipeline every stage runs on; see the module docs. `work` runs on the worker
/// threads; `write` on the calling thread, once per computed tile, in any order: it stores the
/// tile's result and keeps only what the summary needs (`R`), so that a stage never holds
/// more than the tiles in flight. `skip(id)` gives that summary for a tile whose result
/// exists already. The summaries come back in sequence (Morton) order, with whether each
/// tile was reused.
#[allow(clippy::too_many_arguments)]
fn run_tiles<T: Send, R: Send>(
    stage: &'static str,
    tiles: &[TileId],
    opts: &StageOptions,
    max_workers: usize,
    capacity: usize,
    skip: &(dyn Fn(TileId) -> Option<R> + Sync),
    work: &(dyn Fn(TileId) -> T + Sync),
    write: &mut dyn FnMut(TileId, T) -> Result<R, PipelineError>,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<Vec<(TileId, R, bool)>, PipelineError> {
    enum Done<T, R> {
        Computed(T),
        Reused(R),
    }
    let capacity = capacity.max(1);
    let total = tiles.len();
    let (job_tx, job_rx) = crossbeam::channel::bounded::<(usize, TileId)>(capacity);
    let (res_tx, res_rx) = crossbeam::channel::bounded::<(usize, TileId, Done<T, R>)>(capacity);
    let stop = AtomicBool::new(false);
    let mut out: Vec<Option<(TileId, R, bool)>> = (0..total).map(|_| None).collect();
    let workers = opts.stage_workers(total, max_workers);
    let pools = opts.worker_pools(workers)?;
    tracing::info!(stage, tiles = total, workers, capacity, "stage started");
    let mut failure: Option<PipelineError> = None;
    std::thread::scope(|s| {
        let stop = &stop;
        s.spawn(move || {
            for (seq, &id) in tiles.iter().enumerate() {
                if stop.load(Ordering::Relaxed) || job_tx.send((seq, id)).is_err() {
                    break;
                }
            }
        });
        for pool in &pools {
            let (job_rx, res_tx) = (job_rx.clone(), res_tx.clone());
            s.spawn(move || {
                for (seq, id) in job_rx.iter() {
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let done = match skip(id) {
                        Some(r) => Done::Reused(r),
                        None => Done::Computed(pool.install(|| work(id))),
                    };
                    if res_tx.send((seq, id, done)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(res_tx);
        drop(job_rx);
        let mut done = 0;
        for (seq, id, result) in res_rx.iter() {
            if failure.is_some() {
                continue;
            }
            let kept = match result {
                Done::Reused(r) => {
                    tracing::trace!(stage, tile = %id, seq, "result exists, reused");
                    Ok((r, true))
                }
                Done::Computed(t) => write(id, t).map(|r| (r, false)),
            };
            match kept {
                Ok((r, reused)) => out[seq] = Some((id, r, reused)),
                Err(e) => {
                    failure = Some(e);
                    stop.store(true, Ordering::Relaxed);
                }
            }
            done += 1;
            progress(Progress { stage, done, total });
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    let collected: Option<Vec<_>> = out.into_iter().collect();
    collected.ok_or(PipelineError::Worker(stage))
}

fn summarise<T>(
    stage: &str,
    results: &[(TileId, T, bool)],
    state: impl Fn(&T) -> (TileState, Option<String>),
    start: Instant,
) -> StageSummary {
    let mut s = StageSummary {
        stage: stage.into(),
        tiles: results.len(),
        ..Default::default()
    };
    for (id, r, reused) in results {
        if *reused {
            s.reused += 1;
        } else {
            s.computed += 1;
        }
        match state(r) {
            (TileState::Ok, _) => s.ok += 1,
            (TileState::Skipped, _) => s.skipped += 1,
            (TileState::Failed, msg) => {
                s.failed += 1;
                s.failures
                    .push(format!("tile {id}: {}", msg.unwrap_or_default()));
            }
        }
    }
    s.elapsed_s = start.elapsed().as_secs_f64();
    s
}

/// The tiles of `shard`, in Morton order.
pub fn shard_tiles(store: &Store, shard: Shard) -> Vec<TileId> {
    store
        .tiles()
        .iter()
        .enumerate()
        .filter(|(k, _)| shard.owns(*k))
        .map(|(_, &t)| t)
        .collect()
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), PipelineError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| IoError::Write {
            path: dir.into(),
            source,
        })?;
    }
    // Streamed into the file: report.json and changes.geojson list every region (report.json:
    // 19 MB for a 3 km² city).
    let mut failed: Option<String> = None;
    crate::io::write_atomic(path, |w| {
        serde_json::to_writer_pretty(w, value).map_err(|e| {
            if !e.is_io() {
                failed = Some(e.to_string());
            }
            std::io::Error::from(e)
        })
    })
    .map_err(|e| match failed.take() {
        Some(msg) => PipelineError::Result {
            path: path.into(),
            msg,
        },
        None => PipelineError::Io(e),
    })
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, PipelineError> {
    read_json_or(path, |e| {
        format!("unreadable tile result ({e}); delete it to recompute the tile")
    })
}

/// [`read_json`] with `damaged` saying what an unparsable file is and what to do.
fn read_json_or<T: for<'de> Deserialize<'de>>(
    path: &Path,
    damaged: impl FnOnce(serde_json::Error) -> String,
) -> Result<T, PipelineError> {
    let bytes = std::fs::read(path).map_err(|source| IoError::Read {
        path: path.into(),
        at: crate::io::Location::Byte(0),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|e| PipelineError::Result {
        path: path.into(),
        msg: damaged(e),
    })
}

/// A stage whose per-tile results are stored in the run folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Register,
    Compare,
}

impl Stage {
    /// Its subcommand, and the folder of its results under `OUT/tiles`.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Register => "register",
            Stage::Compare => "compare",
        }
    }
}

/// A shard's summary as a stage subcommand leaves it: the summary, and the key
/// ([`stage_key`]) of the results it summarises.
#[derive(Debug, Serialize, Deserialize)]
struct ShardSummaryFile {
    key: String,
    summary: StageSummary,
}

/// Saves what a stage subcommand did on `shard` (its counts, failures, warnings and time) for
/// the report that `stitch` writes in another process ([`shard_summaries`] picks the latest
/// spread; summaries of another shard count are left in place, not removed, since a process of
/// another spread may be writing them at the same time).
pub fn save_shard_summary(
    store: &Store,
    run: &RunDir,
    cfg: &Config,
    stage: Stage,
    shard: Shard,
    summary: &StageSummary,
) -> Result<(), PipelineError> {
    let path = run.shard_summary_path(stage, shard);
    let file = ShardSummaryFile {
        key: stage_key(store, cfg, stage),
        summary: StageSummary {
            shard: Some(format!("{}/{}", shard.index, shard.count)),
            ..summary.clone()
        },
    };
    write_json(&path, &file)
}

/// The summary files of `stage` in `run`, with their shards, in shard order.
fn shard_summary_files(run: &RunDir, stage: Stage) -> Vec<(PathBuf, Shard)> {
    let dir = run.stage_dir(stage);
    let mut files: Vec<(PathBuf, Shard)> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let (i, n) = name
                .strip_prefix("shard_")?
                .strip_suffix(".json")?
                .split_once("_of_")?;
            let shard = Shard {
                index: i.parse().ok()?,
                count: n.parse().ok()?,
            };
            Some((e.path(), shard))
        })
        .collect();
    files.sort_by_key(|(path, s)| (s.count, s.index, path.clone()));
    files
}

/// The shard summaries the stage subcommands saved in `run` ([`save_shard_summary`]), register's
/// then compare's, each in shard order: those of the results `stitch` reads (the same store,
/// configuration and version; others, and unreadable ones, are left out with a log line), of the stage's
/// latest spread (the shard count of the most recently written summary: a stage spread again
/// over another count leaves the old spread's files). A shard of that spread without a
/// summary (its process did not finish) is named in a warning of the stage's last summary.
pub fn shard_summaries(store: &Store, run: &RunDir, cfg: &Config) -> Vec<StageSummary> {
    let mut out = Vec::new();
    for stage in [Stage::Register, Stage::Compare] {
        let key = stage_key(store, cfg, stage);
        let mut found: Vec<(Shard, std::time::SystemTime, StageSummary)> = Vec::new();
        for (path, shard) in shard_summary_files(run, stage) {
            match read_json_or::<ShardSummaryFile>(&path, |e| e.to_string()) {
                Ok(f) if f.key == key => {
                    let written = std::fs::metadata(&path)
                        .and_then(|m| m.modified())
                        .unwrap_or(std::time::UNIX_EPOCH);
                    found.push((shard, written, f.summary));
                }
                Ok(_) => tracing::info!(
                    "{}: a summary of another store, configuration or citydiff version, left out of the report",
                    path.display()
                ),
                Err(e) => tracing::warn!("{e}: left out of the report"),
            }
        }
        let Some(count) = found
            .iter()
            .max_by_key(|(s, t, _)| (*t, s.count))
            .map(|(s, _, _)| s.count)
        else {
            continue;
        };
        let mut listed: Vec<StageSummary> = Vec::new();
        let mut missing = Vec::new();
        for index in 0..count {
            match found
                .iter()
                .position(|(s, _, _)| s.count == count && s.index == index)
            {
                Some(k) => listed.push(found.swap_remove(k).2),
                None => missing.push(format!("{index}/{count}")),
            }
        }
        if let (Some(last), false) = (listed.last_mut(), missing.is_empty()) {
            last.warnings.push(format!(
                "{}: no summary of shard {} (its process did not finish, or has not run): the \
                 stage's counts here leave its tiles out",
                stage.name(),
                missing.join(", ")
            ));
        }
        out.extend(listed);
    }
    out
}

/// What a stage's per-tile results are computed from besides the tile, as a hex XXH3-64
/// digest: the version of citydiff that computes them ([`RESULTS_BY`]), the store's manifest
/// (its inputs, tiling and per-tile checksums) and the configuration sections of the stage
/// and of the stages before it (`[register]`; for compare `[compare]` too). A stored result
/// is reused only under the same key, so a run folder resumed with another configuration,
/// over a re-ingested store or by another version of citydiff (whose stages may compute
/// other results from the same inputs) recomputes its tiles instead of keeping another job's
/// results; a stage that reads an earlier stage's results refuses them under another key.
pub fn stage_key(store: &Store, cfg: &Config, stage: Stage) -> String {
    stage_key_by(RESULTS_BY, store, cfg, stage)
}

/// [`stage_key`] of results computed by `by`.
fn stage_key_by(by: &str, store: &Store, cfg: &Config, stage: Stage) -> String {
    // (Per tile, cheap: the manifest's digest is computed once, when the store is opened.)
    let mut bytes = by.as_bytes().to_vec();
    bytes.extend(store.manifest_digest().to_le_bytes());
    bytes.extend(serde_json::to_vec(&cfg.register).unwrap_or_default());
    if stage == Stage::Compare {
        bytes.extend(serde_json::to_vec(&cfg.compare).unwrap_or_default());
    }
    format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&bytes))
}

/// The version whose per-tile results [`stage_key`] keys: a store stays readable across
/// versions (its format has its own version), the tile results of one are not reused by
/// another. It is the crate's version, so it tells releases apart, not two builds of one
/// version: a change to what a stage computes is released under a new version.
pub const RESULTS_BY: &str = concat!("citydiff ", env!("CARGO_PKG_VERSION"));

/// The stored result at `path`, read by a later stage, if it was computed under `key`; an
/// error naming the stage to run again otherwise.
fn check_key(path: &Path, found: &str, key: &str, stage: &str) -> Result<(), PipelineError> {
    if found == key {
        return Ok(());
    }
    Err(PipelineError::Result {
        path: path.into(),
        msg: format!(
            "computed over another store, with another configuration or by another citydiff version; run `citydiff {stage}` \
             on this run folder with this configuration first"
        ),
    })
}

/// A stored result that can be read, or `None` (absent or unreadable: recomputed).
fn existing<T: for<'de> Deserialize<'de>>(path: &Path) -> Option<T> {
    if path.is_file() {
        read_json(path).ok()
    } else {
        None
    }
}

fn tile_points(
    store: &Store,
    epoch: Epoch,
    id: TileId,
) -> Result<Option<(Cloud, Vec<bool>)>, StoreError> {
    if store.tile_entry(epoch, id).is_none() {
        return Ok(None);
    }
    let view = store.tile(epoch, id)?;
    let core = (0..view.len())
        .map(|i| view.membership_of(i).is_core())
        .collect();
    Ok(Some((view.to_cloud(), core)))
}

fn register_one(store: &Store, id: TileId, cfg: &Config) -> RegisterRecord {
    let start = Instant::now();
    let mut rec = RegisterRecord {
        tile: id,
        key: stage_key(store, cfg, Stage::Register),
        state: TileState::Ok,
        message: None,
        warp: None,
        elapsed_s: 0.0,
    };
    let loaded = (|| -> Result<Option<(Cloud, Cloud)>, StoreError> {
        let b = tile_points(store, Epoch::Before, id)?;
        let a = tile_points(store, Epoch::After, id)?;
        Ok(b.zip(a).map(|(b, a)| (b.0, a.0)))
    })();
    match loaded {
        Err(e) => {
            rec.state = TileState::Failed;
            rec.message = Some(e.to_string());
        }
        Ok(None) => {
            rec.state = TileState::Skipped;
            rec.message = Some("only one epoch has points here".into());
        }
        Ok(Some((before, after))) => {
            let lidar = before.track_len.is_none() && after.track_len.is_none();
            let (before, after) = if lidar && cfg.compare.remove_ground {
                (
                    crate::compare::without_ground(&before, &cfg.compare),
                    crate::compare::without_ground(&after, &cfg.compare),
                )
            } else {
                (before, after)
            };
            match register_tile(&before, &after, &tile_spec(store, id), &cfg.register) {
                Ok(mut w) => {
                    w.elapsed_s = 0.0;
                    rec.warp = Some(w);
                }
                Err(crate::register::RegisterError::TooFewPoints { epoch, count }) => {
                    rec.state = TileState::Skipped;
                    rec.message = Some(format!("too few {epoch} points ({count}) to register"));
                }
                Err(e) => {
                    rec.state = TileState::Failed;
                    rec.message = Some(e.to_string());
                }
            }
        }
    }
    rec.elapsed_s = start.elapsed().as_secs_f64();
    match (&rec.state, &rec.warp) {
        (TileState::Ok, Some(w)) => tracing::debug!(
            tile = %id,
            loss_initial = w.loss_initial,
            loss_final = w.loss_final,
            elapsed_s = rec.elapsed_s,
            "registered"
        ),
        (TileState::Failed, _) => {
            tracing::warn!(tile = %id, error = rec.message.as_deref().unwrap_or(""), "register failed")
        }
        _ => {
            tracing::debug!(tile = %id, why = rec.message.as_deref().unwrap_or(""), "register skipped")
        }
    }
    rec
}

/// What a tile stage holds per point of a tile it works on (both epochs, buffers included),
/// bytes: the comparison's clouds, trees, normals, responses and flags, the far occlusion
/// test's ring and the mapped tile pages. Measured on the bench district (one worker, its
/// largest tile 842k points: 211 MiB peak, 250 B a point with the process's own) and rounded
/// up; registration holds less.
pub const TILE_BYTES_PER_POINT: u64 = 300;

/// How many tiles a stage works on at once under `pipeline.memory_budget_bytes`: as many as
/// the budget holds of the shard's largest tile by [`TILE_BYTES_PER_POINT`] (at least one;
/// the threads are shared among fewer tiles, so the cores stay busy), and a warning when even
/// that one tile does not fit.
fn budget_workers(store: &Store, tiles: &[TileId], cfg: &Config) -> (usize, Option<String>) {
    let (largest, per_tile) = largest_tile(store, tiles);
    let budget = cfg.pipeline.memory_budget_bytes;
    let fits = usize::try_from(budget / per_tile).unwrap_or(usize::MAX);
    let warning = (fits == 0).then(|| {
        format!(
            "the largest tile ({largest} points over both epochs) needs about {} MiB, more than the memory budget of {} MiB: one tile at a time, over the budget (smaller tiles fit it: --tile-size-m of detect or ingest)",
            per_tile >> 20,
            budget >> 20
        )
    });
    (fits.max(1), warning)
}

/// The points of the largest of `tiles` over both epochs (core and buffer), and the bytes
/// a worker needs for it by [`TILE_BYTES_PER_POINT`] (at least 1).
fn largest_tile(store: &Store, tiles: &[TileId]) -> (u64, u64) {
    let largest = tiles
        .iter()
        .map(|&id| {
            [Epoch::Before, Epoch::After]
                .iter()
                .filter_map(|&e| store.tile_entry(e, id))
                .map(|t| t.core_count + t.buffer_count)
                .sum::<u64>()
        })
        .max()
        .unwrap_or(0);
    (largest, largest.saturating_mul(TILE_BYTES_PER_POINT).max(1))
}

/// Registers every tile of `opts.shard` that has no result yet; see the module docs.
pub fn register_store(
    store: &Store,
    run: &RunDir,
    cfg: &Config,
    opts: &StageOptions,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<(StageSummary, Vec<RegisterRecord>), PipelineError> {
    check_overlap(store)?;
    // Refused here already, not after registering every tile.
    check_tile_reach(store, cfg.neighbour_reach_m())?;
    run.remove_leftovers();
    let start = Instant::now();
    let tiles = shard_tiles(store, opts.shard);
    let key = stage_key(store, cfg, Stage::Register);
    let (max_workers, budget_warning) = budget_workers(store, &tiles, cfg);
    let results = run_tiles(
        "register",
        &tiles,
        opts,
        max_workers,
        cfg.pipeline.channel_capacity,
        &|id| {
            // A failed tile is tried again (its cause, a damaged tile file, say, may be fixed:
            // a store ingested anew over the same inputs has the same key).
            existing::<RegisterRecord>(&run.warp_path(id))
                .filter(|r| r.tile == id && r.key == key && r.state != TileState::Failed)
        },
        &|id| register_one(store, id, cfg),
        &mut |id, rec| write_json(&run.warp_path(id), &rec).map(|_| rec),
        progress,
    )?;
    let mut summary = summarise(
        "register",
        &results,
        |r| (r.state.clone(), r.message.clone()),
        start,
    );
    summary.warnings.extend(budget_warning);
    Ok((summary, results.into_iter().map(|r| r.1).collect()))
}

/// The stored result at `path` of the `what` stage for `tile`, which the `stage` stage needs:
/// an absent file is a usage error (a shard not run yet), not a tile failure.
fn read_required<T: for<'de> Deserialize<'de>>(
    path: PathBuf,
    stage: &'static str,
    what: &'static str,
    tile: TileId,
) -> Result<T, PipelineError> {
    if !path.is_file() {
        return Err(PipelineError::Missing {
            stage,
            what,
            tile,
            path,
        });
    }
    read_json(&path)
}

/// The tiles of the store among `id` and its eight neighbours.
fn neighbourhood(store: &Store, id: TileId) -> impl Iterator<Item = TileId> + '_ {
    (-1..=1)
        .flat_map(move |dy| (-1..=1).map(move |dx| id.offset(dx, dy)))
        .filter(|&n| store.has_tile(n))
}

/// The warps of `id` and its eight neighbours that exist (registration results of every
/// shard must be on disk).
fn neighbour_warps(
    store: &Store,
    run: &RunDir,
    id: TileId,
    key: Option<&str>,
) -> Result<Vec<TileWarp>, PipelineError> {
    let mut warps = Vec::new();
    for n in neighbourhood(store, id) {
        let path = run.warp_path(n);
        let rec: RegisterRecord = read_required(path.clone(), "compare", "register", n)?;
        if let Some(key) = key {
            check_key(&path, &rec.key, key, "register")?;
        }
        warps.extend(rec.warp);
    }
    Ok(warps)
}

/// The warp field `compare` moves tile `id`'s after points and cameras by: the blend of the
/// registered warps of the tile and its neighbours (every one on disk in `run`; none: the
/// identity, no registered neighbour). With `cfg`, each must have been registered over this
/// store with its `[register]` (else an error: run register again); without, the warps are
/// taken as they are (a tool replaying a run whose configuration it does not know).
pub fn tile_warp_field(
    store: &Store,
    run: &RunDir,
    id: TileId,
    cfg: Option<&Config>,
) -> Result<WarpField, PipelineError> {
    let key = cfg.map(|c| stage_key(store, c, Stage::Register));
    Ok(WarpField::new(neighbour_warps(
        store,
        run,
        id,
        key.as_deref(),
    )?))
}

/// The views of `epoch` that may see tile `id` (read from the tile's camera file).
pub fn tile_views(store: &Store, epoch: Epoch, id: TileId) -> Result<Vec<View>, StoreError> {
    Ok(tile_views_with_ids(store, epoch, id)?.0)
}

/// [`tile_views`] with each view's `IMAGE_ID`.
pub fn tile_views_with_ids(
    store: &Store,
    epoch: Epoch,
    id: TileId,
) -> Result<(Vec<View>, Vec<u32>), StoreError> {
    if store.tile_entry(epoch, id).is_none() {
        return Ok((Vec::new(), Vec::new()));
    }
    let seen = store.cameras_seeing(epoch, id)?;
    Ok(seen
        .images
        .iter()
        .filter_map(|img| {
            seen.camera_of(img).map(|c| {
                let view = View {
                    camera: c.clone(),
                    pose: img.pose,
                };
                (view, img.id)
            })
        })
        .unzip())
}

/// Each point's track as indices into a tile's views (`image_ids`, the views' `IMAGE_ID`s in
/// id order, from [`tile_views_with_ids`]): those of its stored track images (up to four, see
/// [`crate::cloud::track_sample`]) that see the tile. `None` for a cloud without track images
/// (an epoch ingested without them).
pub fn tile_tracks(cloud: &Cloud, image_ids: &[u32]) -> Option<Tracks> {
    let images = cloud.track_images.as_deref()?;
    let mut out = Tracks::with_capacity(images.len(), images.len() * TRACK_SAMPLE);
    // COLMAP numbers images from 1 in capture order, so a tile's ids span a short range: a
    // table from id to view index answers in one read; a sparse set of ids is searched.
    debug_assert!(
        image_ids.windows(2).all(|w| w[0] < w[1]),
        "ids in increasing order"
    );
    let table: Option<(u32, Vec<u32>)> = match (image_ids.first(), image_ids.last()) {
        (Some(&first), Some(&last))
            if last >= first && u64::from(last - first) < 16 * image_ids.len() as u64 + 1024 =>
        {
            let mut t = vec![u32::MAX; (last - first) as usize + 1];
            for (v, &im) in image_ids.iter().enumerate() {
                if let Some(slot) = im.checked_sub(first).and_then(|o| t.get_mut(o as usize)) {
                    *slot = v as u32;
                }
            }
            Some((first, t))
        }
        _ => None,
    };
    let view_of = |im: u32| -> Option<u32> {
        match &table {
            Some((first, t)) => im
                .checked_sub(*first)
                .and_then(|o| t.get(o as usize))
                .copied()
                .filter(|&v| v != u32::MAX),
            None => image_ids.binary_search(&im).ok().map(|v| v as u32),
        }
    };
    for ids in images {
        out.push(ids.iter().filter_map(|&im| view_of(im)));
    }
    Some(out)
}

/// What makes a point of each epoch stable, taken over the whole epoch so that it does not
/// depend on the tiling: τ_ss from the core points' track lengths (percentile mode), or, for
/// an epoch without track lengths (LiDAR), the neighbour count from the core non-ground points'
/// densities, counted tile by tile with the buffer as context (stored positions: the after
/// epoch before its warp, which moves points by centimetres relative to each other).
pub fn epoch_stable(store: &Store, cfg: &Config) -> [EpochStable; 2] {
    use crate::compare::{add_density_histogram, add_to_histogram, histogram_percentile};
    use crate::config::TauSsMode;
    let c = &cfg.compare;
    let mut out = [EpochStable::default(); 2];
    for epoch in Epoch::ALL {
        out[epoch.index()].has_views =
            Some(store.manifest().epochs[epoch.index()].cameras.is_some());
    }
    // Ground from the classification for the whole epoch or not at all: the epoch has the
    // column (every tile of it, as ingest keeps it) and some core point is ground. A tile
    // that cannot be read fails in its own comparison (reported there).
    for epoch in Epoch::ALL {
        let classified = c.ground_from_class
            && store.manifest().epochs[epoch.index()]
                .columns
                .classification;
        let any_ground = |id: TileId| {
            store.tile_entry(epoch, id).is_some()
                && store.tile(epoch, id).is_ok_and(|view| {
                    view.classification().is_some_and(|class| {
                        class[view.core_range()].contains(&crate::compare::ASPRS_GROUND)
                    })
                })
        };
        out[epoch.index()].ground_class =
            Some(classified && store.tiles().iter().any(|&id| any_ground(id)));
    }
    if !c.dual_threshold {
        return out;
    }
    let percentile = c.tau_ss_mode == TauSsMode::Percentile;
    for epoch in Epoch::ALL {
        let tiles: Vec<TileId> = store
            .tiles()
            .iter()
            .copied()
            .filter(|&id| store.tile_entry(epoch, id).is_some())
            .collect();
        let mut hist: Vec<u64> = Vec::new();
        let mut all_tracked = true;
        for &id in &tiles {
            // A tile that cannot be read fails in its own comparison (reported there); the
            // percentile is taken over the others.
            let Ok(view) = store.tile(epoch, id) else {
                continue;
            };
            match view.track_len() {
                Some(t) if percentile => {
                    for &v in &t[view.core_range()] {
                        add_to_histogram(&mut hist, v);
                    }
                }
                Some(_) => {}
                None => all_tracked = false,
            }
        }
        let e = epoch.index();
        if all_tracked {
            if !hist.is_empty() {
                out[e].tau_ss = Some(histogram_percentile(&hist, c.tau_ss_percentile));
            }
            continue;
        }
        // Densities, tile by tile (a few tiles at a time, each a buffered cloud in memory);
        // the histograms are summed, so the order does not matter.
        let density = tiles
            .par_iter()
            .map(|&id| {
                let mut h = Vec::new();
                if let Ok(view) = store.tile(epoch, id) {
                    let cloud = view.to_cloud();
                    let core: Vec<bool> = (0..view.len())
                        .map(|i| view.membership_of(i).is_core())
                        .collect();
                    add_density_histogram(&cloud, &core, c, out[e].ground_class, &mut h);
                }
                h
            })
            .reduce(Vec::new, |mut a, b| {
                if b.len() > a.len() {
                    a.resize(b.len(), 0);
                }
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            });
        if density.iter().any(|&n| n > 0) {
            out[e].min_neighbors = Some(histogram_percentile(
                &density,
                100.0 * c.stable_density_quantile,
            ));
        }
    }
    let shown = |s: &EpochStable| match (s.tau_ss, s.min_neighbors) {
        (Some(t), _) => format!("track length >= {t}"),
        (None, Some(n)) => format!(">= {n} neighbours (local density)"),
        (None, None) => "from each tile's own points".to_string(),
    };
    tracing::info!(
        before = %shown(&out[0]),
        after = %shown(&out[1]),
        "stable subsets from the whole epochs"
    );
    out
}

/// The points of `epoch` that tile `id`'s far occlusion test needs beyond its own buffered
/// ones ([`Traversal::far_occluders`]): those of its neighbours' cores within `reach_m`
/// (metres, [`Config::neighbour_reach_m`]) of its core, as stored, moved by `field` where
/// given, ground included. A point within a CRS unit of the buffer's edge may come twice
/// (there and in the tile's own points), which a set of voxels does not mind. The after
/// epoch's points are picked before the warp moves them: `neighbour_reach_m` leaves
/// registration's `reach_m` for that, which is not a strict bound (as for the buffer). The
/// grid must hold the reach and the buffer in a tile
/// ([`crate::tiling::Grid::validate_tile_reach`]): the nine tiles' cores then hold every
/// point there, and `field` (the nine tiles' warps) moves each as its own tile does. That is
/// why a neighbour's core warped by its own field (`shared`, for the after epoch) gives the
/// same points, bit for bit: the tiles whose buffers hold such a point, the only ones that
/// weigh on it while one of them is registered, are in both neighbourhoods, in the same
/// order. So with `shared`, `field` moves only the points of neighbours it does not share
/// (`field` must be tile `id`'s own).
fn far_occluders(
    store: &Store,
    epoch: Epoch,
    id: TileId,
    field: Option<&WarpField>,
    reach_m: f64,
    shared: Option<&SharedCores<'_>>,
) -> Result<Vec<[f64; 3]>, PipelineError> {
    check_tile_reach(store, reach_m)?;
    let grid = store.grid();
    let reach = reach_m / grid.unit_m;
    let (core, buffered) = (grid.core_bounds(id), grid.buffered_bounds(id));
    // Inside the buffer by more than a stored position can differ from the one ingest
    // placed the point by (half the position step, which is at most 1 CRS unit): among the
    // tile's own points.
    let eps = 1.0;
    let wanted = |p: &[f64; 3]| {
        let near = (0..2).all(|k| p[k] >= core.min[k] - reach && p[k] <= core.max[k] + reach);
        let own = (0..2).all(|k| p[k] > buffered.min[k] + eps && p[k] < buffered.max[k] - eps);
        near && !own
    };
    let mut ring = Vec::new();
    for n in neighbourhood(store, id).filter(|&n| n != id) {
        if store.tile_entry(epoch, n).is_none() {
            continue;
        }
        let view = store.tile(epoch, n)?;
        let warped = match (field, shared) {
            (Some(_), Some(s)) => s.core(n, None).filter(|w| w.len() == view.core_len()),
            _ => None,
        };
        let picked = view.core_range().filter(|&i| wanted(&view.position(i)));
        match warped {
            Some(w) => ring.extend(picked.map(|i| w[i])),
            None => {
                let start = ring.len();
                ring.extend(picked.map(|i| view.position(i)));
                if let Some(f) = field {
                    f.apply_all(&mut ring[start..]);
                }
            }
        }
    }
    Ok(ring)
}

/// How many tiles' warped after cores the compare workers share at most
/// ([`SharedCores`]). In Morton order a tile's core is read by tiles up to about half the
/// grid's width later, so the cores still to be read grow with the city (19 at most for a
/// 6 x 5 grid, 39 for 12 x 13, 91 for 30 x 30); a fixed number keeps the peak memory
/// independent of the city. With 16, a 6 x 5 grid warps 1.2 cores a tile, 12 x 13 1.8 and
/// 30 x 30 2.2 (without sharing: its own core and buffer, about 2 cores' points, and about
/// 1.9 in its neighbours' rings).
const SHARED_CORES: u64 = 16;

/// What the compare workers share: the after epoch's cores warped once each
/// ([`warped`]), for the tiles with a registered warp. For a tile without one, a field
/// moves its core points by the nearest tile it holds where no registered buffer holds them,
/// which depends on the field: each asker warps those itself.
struct SharedCores<'a> {
    store: &'a Store,
    run: &'a RunDir,
    cfg: &'a Config,
    registered: std::collections::BTreeSet<TileId>,
    cache: WarpedCores,
}

impl SharedCores<'_> {
    /// Tile `n`'s after core, warped by `n`'s own field (`own`, where the caller is `n`'s
    /// comparison; else read from the run), in core order; `None` where `n` has no registered
    /// warp, where its core or field cannot be read (the caller then warps the points itself,
    /// to the same bits, or meets the error itself), or, for another tile's caller, where the
    /// cache would not keep it (that caller warps only the few points it needs).
    fn core(&self, n: TileId, own: Option<&WarpField>) -> Option<std::sync::Arc<Vec<[f64; 3]>>> {
        let entry = self.store.tile_entry(Epoch::After, n)?;
        if !self.registered.contains(&n)
            || (own.is_none() && !self.cache.keeps(n, entry.core_count))
        {
            return None;
        }
        self.cache
            .get_or_compute(n, || -> Result<_, PipelineError> {
                let read;
                let field = match own {
                    Some(f) => f,
                    None => {
                        read = tile_warp_field(self.store, self.run, n, Some(self.cfg))?;
                        &read
                    }
                };
                let view = self.store.tile(Epoch::After, n)?;
                let mut xyz: Vec<[f64; 3]> = view.core_range().map(|i| view.position(i)).collect();
                field.apply_all(&mut xyz);
                Ok(xyz)
            })
            .ok()
    }
}

/// One tile compared: its buffered clouds (the after one warped), core flags and the result.
struct TileComparison {
    before: Cloud,
    core_before: Vec<bool>,
    after: Cloud,
    core_after: Vec<bool>,
    warps_used: usize,
    result: crate::compare::CompareResult,
}

/// Loads tile `id` of both epochs, warps the after points and cameras by the blended field of
/// the registered neighbourhood, and compares; `None` when an epoch has no points there.
fn compare_tile(
    store: &Store,
    run: &RunDir,
    id: TileId,
    cfg: &Config,
    stable: [EpochStable; 2],
    responses: Responses,
    shared: Option<&SharedCores<'_>>,
) -> Result<Option<TileComparison>, PipelineError> {
    let b = tile_points(store, Epoch::Before, id)?;
    let a = tile_points(store, Epoch::After, id)?;
    let (Some((mut before, core_before)), Some((mut after, core_after))) = (b, a) else {
        return Ok(None);
    };
    let field = tile_warp_field(store, run, id, Some(cfg))?;
    let warps_used = field.tiles.len();
    let far_reach_m = cfg.neighbour_reach_m();
    // The core (stored first) as the shared cores hold it, the buffer copies by this field.
    let core_len = core_after.iter().take_while(|&&c| c).count();
    match shared.and_then(|s| s.core(id, Some(&field))) {
        Some(w) if w.len() == core_len && !core_after[core_len..].contains(&true) => {
            after.xyz[..core_len].copy_from_slice(&w);
            field.apply_all(&mut after.xyz[core_len..]);
        }
        _ => field.apply_all(&mut after.xyz),
    }
    let (views_b, ids_b) = tile_views_with_ids(store, Epoch::Before, id)?;
    let (views_a, ids_a) = tile_views_with_ids(store, Epoch::After, id)?;
    let views_a = warp_views(&views_a, &|c| field.apply(c));
    // The far occlusion test's points beyond the tile (each epoch's occlude the other's
    // changes).
    let (occ_b, occ_a) = if far_reach_m > 0.0 {
        (
            Some(far_occluders(
                store,
                Epoch::Before,
                id,
                None,
                far_reach_m,
                None,
            )?),
            Some(far_occluders(
                store,
                Epoch::After,
                id,
                Some(&field),
                far_reach_m,
                shared,
            )?),
        )
    } else {
        (None, None)
    };
    // The tracks as view indices; the clouds need not keep their copy of the image ids.
    let (tracks_b, tracks_a) = if cfg.compare.needs_tracks() {
        (tile_tracks(&before, &ids_b), tile_tracks(&after, &ids_a))
    } else {
        (None, None)
    };
    before.track_images = None;
    after.track_images = None;
    let tb = Traversal {
        cloud: &before,
        views: &views_b,
        tracks: tracks_b.as_ref(),
        core: Some(&core_before),
        far_occluders: occ_b.as_deref(),
        stable: stable[0],
    };
    let ta = Traversal {
        cloud: &after,
        views: &views_a,
        tracks: tracks_a.as_ref(),
        core: Some(&core_after),
        far_occluders: occ_a.as_deref(),
        stable: stable[1],
    };
    let result = compare_clouds_with(&tb, &ta, &cfg.compare, responses).map_err(|e| {
        PipelineError::Result {
            path: run.changes_path(id),
            msg: e.to_string(),
        }
    })?;
    Ok(Some(TileComparison {
        before,
        core_before,
        after,
        core_after,
        warps_used,
        result,
    }))
}

/// The comparison of one tile, stage by stage, for debugging: every point of the buffered
/// tile of each epoch (after points warped) with its core flag, ground and stable flags, the
/// last stage it passed (see [`crate::compare::EpochResult::stage`]), its response and its
/// label, written to `RUN/debug/tile_IX_IY_{before,after}.ply`. The core points carry every
/// stage, and so do the buffer points within the labels' reach of the core (the fill's);
/// the buffer beyond carries nothing. Needs the registration of the tile's neighbourhood;
/// writes no tile result.
pub fn compare_debug(
    store: &Store,
    run: &RunDir,
    id: TileId,
    cfg: &Config,
) -> Result<Vec<PathBuf>, PipelineError> {
    use crate::cloud::{ScalarField, ScalarType};
    use crate::io::ply::{write_ply, PlyProperty, PlySource};
    if !store.has_tile(id) {
        return Err(PipelineError::NoTile(id));
    }
    let stable = epoch_stable(store, cfg);
    let t = compare_tile(store, run, id, cfg, stable, Responses::All, None)?
        .ok_or(PipelineError::OneEpoch(id))?;
    let dir = run.root.join("debug");
    std::fs::create_dir_all(&dir).map_err(|source| IoError::Write {
        path: dir.clone(),
        source,
    })?;
    let mut written = Vec::new();
    for (name, cloud, core, res) in [
        ("before", &t.before, &t.core_before, &t.result.before),
        ("after", &t.after, &t.core_after, &t.result.after),
    ] {
        let mut c = Cloud::default();
        // In the CRS's units, as the CRS comment says (the stages work in metres).
        c.xyz.clone_from(&cloud.xyz);
        store.units().all_to_crs(&mut c.xyz);
        c.point_id.clone_from(&cloud.point_id);
        let field = |name: &str, ty: ScalarType, values: Vec<f64>| ScalarField {
            name: name.into(),
            ty,
            values,
        };
        let flag = |v: &[bool]| v.iter().map(|&b| f64::from(u8::from(b))).collect();
        c.extra = vec![
            field("core", ScalarType::U8, flag(core)),
            field("ground", ScalarType::U8, flag(&res.ground)),
            field("stable", ScalarType::U8, flag(&res.stable)),
            field(
                "stage",
                ScalarType::U8,
                res.stage.iter().map(|&s| f64::from(s)).collect(),
            ),
            field(
                "response",
                ScalarType::F32,
                res.response_m.iter().map(|&r| f64::from(r)).collect(),
            ),
            field(
                "change",
                ScalarType::U8,
                res.label
                    .iter()
                    .map(|l| match l {
                        None => 0.0,
                        Some(k) => f64::from(k.code()),
                    })
                    .collect(),
            ),
        ];
        let mut props = vec![
            PlyProperty::new("x", ScalarType::F64, PlySource::X),
            PlyProperty::new("y", ScalarType::F64, PlySource::Y),
            PlyProperty::new("z", ScalarType::F64, PlySource::Z),
            PlyProperty::new("point_id", ScalarType::U32, PlySource::PointId),
        ];
        for f in &c.extra {
            props.push(PlyProperty::new(
                &f.name,
                f.ty,
                PlySource::Extra(f.name.clone()),
            ));
        }
        let path = dir.join(format!("tile_{}_{}_{name}.ply", id.ix, id.iy));
        let mut comments = vec![format!(
            "citydiff compare --debug-tile {id}: stage 0 not stable, 1 responded, 2 above tau_cd, \
             3 not isolated (also from under tau_cd, above free_space_low_tau_m), 4 in view, \
             5 free space or facing kept; change 1 disappeared, 2 appeared"
        )];
        comments.extend(store.crs().and_then(crate::io::ply::crs_comment));
        write_ply(&path, &c, &props, &comments)?;
        written.push(path);
    }
    Ok(written)
}

/// One tile compared: its record and its owned changed points.
struct Compared {
    rec: CompareRecord,
    changes: ChangeSet,
}

fn compare_one(
    store: &Store,
    run: &RunDir,
    id: TileId,
    cfg: &Config,
    stable: [EpochStable; 2],
    regs: &Registrations,
    shared: Option<&SharedCores<'_>>,
) -> Compared {
    let start = Instant::now();
    let mut rec = CompareRecord {
        tile: id,
        key: stage_key(store, cfg, Stage::Compare),
        state: TileState::Ok,
        message: None,
        disappeared: 0,
        appeared: 0,
        before_counts: None,
        after_counts: None,
        warps_used: 0,
        warps: regs.key_of(store, id),
        warnings: Vec::new(),
        elapsed_s: 0.0,
    };
    let mut changes = ChangeSet::default();
    // A tile whose own registration failed is not compared: its after points would be moved
    // by its neighbours' warps alone, and the result would look like any other.
    if let Some(msg) = regs.failed.get(&id) {
        rec.state = TileState::Failed;
        rec.message = Some(format!(
            "its registration failed ({msg}); run `citydiff register` again once that is fixed"
        ));
        rec.elapsed_s = start.elapsed().as_secs_f64();
        tracing::warn!(tile = %id, "compare failed: the tile's registration failed");
        return Compared { rec, changes };
    }
    for n in neighbourhood(store, id).filter(|&n| n != id) {
        if regs.failed.contains_key(&n) {
            rec.warnings.push(format!(
                "the registration of neighbour tile {n} failed: its warp is missing from the blend"
            ));
        }
    }
    let result = (|| -> Result<bool, PipelineError> {
        let Some(t) = compare_tile(store, run, id, cfg, stable, Responses::Decisive, shared)?
        else {
            return Ok(false);
        };
        rec.warps_used = t.warps_used;
        if t.warps_used == 0 {
            rec.warnings
                .push("no registered neighbour: compared without registration".into());
        }
        changes = t.result.to_change_set(&t.before, &t.after);
        rec.before_counts = Some((&t.result.before.counts).into());
        rec.after_counts = Some((&t.result.after.counts).into());
        rec.warnings.extend(t.result.warnings);
        let (indexed_m, needed_m) = (
            store.manifest().camera_range_m,
            cfg.compare.camera_range_m(),
        );
        if cfg.compare.fov_check && indexed_m < needed_m {
            rec.warnings.push(format!(
                "the store indexes cameras within {indexed_m} m of a tile, the field-of-view check looks {needed_m} m far: farther cameras are not tried (ingest again with this configuration to use them)"
            ));
        }
        let (pad_m, reach_m) = (store.manifest().after_camera_pad_m, cfg.register.reach_m());
        if cfg.compare.fov_check
            && cfg.register.optimizer != crate::config::Optimizer::None
            && pad_m < reach_m
        {
            rec.warnings.push(format!(
                "the store's after camera index looks {pad_m} m past each tile, the registration may move a camera {reach_m} m: cameras it brings within range from farther are not tried (ingest again with this configuration to use them)"
            ));
        }
        Ok(true)
    })();
    match result {
        Ok(true) => {}
        Ok(false) => {
            rec.state = TileState::Skipped;
            rec.message = Some("only one epoch has points here".into());
        }
        Err(e) => {
            rec.state = TileState::Failed;
            rec.message = Some(e.to_string());
        }
    }
    for p in &changes.points {
        match p.epoch {
            crate::eval::Epoch::Before => rec.disappeared += 1,
            crate::eval::Epoch::After => rec.appeared += 1,
        }
    }
    rec.elapsed_s = start.elapsed().as_secs_f64();
    match rec.state {
        TileState::Ok => tracing::debug!(
            tile = %id,
            disappeared = rec.disappeared,
            appeared = rec.appeared,
            warps = rec.warps_used,
            elapsed_s = rec.elapsed_s,
            "compared"
        ),
        TileState::Failed => {
            tracing::warn!(tile = %id, error = rec.message.as_deref().unwrap_or(""), "compare failed")
        }
        TileState::Skipped => {
            tracing::debug!(tile = %id, why = rec.message.as_deref().unwrap_or(""), "compare skipped")
        }
    }
    Compared { rec, changes }
}

/// Refuses a store whose tiles are too small for the neighbouring tiles' points read
/// `reach_m` past a core ([`Config::neighbour_reach_m`], for the far occlusion test;
/// [`crate::tiling::Grid::validate_tile_reach`]): a usage error, not a failure of every tile.
fn check_tile_reach(store: &Store, reach_m: f64) -> Result<(), PipelineError> {
    store
        .grid()
        .validate_tile_reach(reach_m)
        .map_err(|e| PipelineError::Store(StoreError::from(e)))
}

/// Refuses a store with an empty epoch, or whose epochs share no tile's core: no place both
/// drives saw, so a comparison would call every point a change (mostly a CRS mix-up).
pub fn check_overlap(store: &Store) -> Result<(), PipelineError> {
    let m = store.manifest();
    let (b, a) = (&m.epochs[0], &m.epochs[1]);
    let points = |e: &crate::store::EpochManifest| e.tiles.iter().any(|t| t.core_count > 0);
    let owned_before: std::collections::BTreeSet<TileId> = b
        .tiles
        .iter()
        .filter(|t| t.core_count > 0)
        .map(|t| t.id)
        .collect();
    let shared = a
        .tiles
        .iter()
        .any(|t| t.core_count > 0 && owned_before.contains(&t.id));
    for (e, name) in [(b, "before"), (a, "after")] {
        if !points(e) {
            return Err(PipelineError::EmptyEpoch {
                epoch: name,
                source_path: e.source.clone(),
            });
        }
    }
    if shared {
        return Ok(());
    }
    let span = |e: &crate::store::EpochManifest| {
        let bounds = e
            .tiles
            .iter()
            .filter_map(|t| t.point_bounds)
            .fold(crate::cloud::Aabb::empty(), |acc, x| acc.union(&x));
        // In the CRS's units, as the inputs give them (the store holds metres).
        let bounds = store.units().box_to_crs(&bounds);
        format!(
            "x {:.1}..{:.1}, y {:.1}..{:.1}",
            bounds.min[0], bounds.max[0], bounds.min[1], bounds.max[1]
        )
    };
    Err(PipelineError::NoOverlap {
        before: b.source.clone(),
        after: a.source.clone(),
        before_span: span(b),
        after_span: span(a),
    })
}

/// The registration results a shard's comparisons read: a digest of each (its state and
/// warp) and the message of each failed one.
#[derive(Default)]
struct Registrations {
    digest: std::collections::BTreeMap<TileId, u64>,
    failed: std::collections::BTreeMap<TileId, String>,
}

impl Registrations {
    fn add(&mut self, rec: &RegisterRecord) {
        let bytes = serde_json::to_vec(&(&rec.state, &rec.warp)).unwrap_or_default();
        self.digest
            .insert(rec.tile, xxhash_rust::xxh3::xxh3_64(&bytes));
        if rec.state == TileState::Failed {
            self.failed
                .insert(rec.tile, rec.message.clone().unwrap_or_default());
        }
    }

    /// The digest of the registrations of tile `id` and its neighbours, as hex.
    fn key_of(&self, store: &Store, id: TileId) -> String {
        let mut bytes = Vec::new();
        for n in neighbourhood(store, id) {
            bytes.extend(n.ix.to_le_bytes());
            bytes.extend(n.iy.to_le_bytes());
            bytes.extend(self.digest.get(&n).copied().unwrap_or(0).to_le_bytes());
        }
        format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&bytes))
    }
}

/// Compares every tile of `opts.shard` that has no result yet. Needs the registration
/// results of the tile's neighbours (of every shard).
pub fn compare_store(
    store: &Store,
    run: &RunDir,
    cfg: &Config,
    opts: &StageOptions,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<(StageSummary, Vec<CompareRecord>), PipelineError> {
    check_overlap(store)?;
    check_tile_reach(store, cfg.neighbour_reach_m())?;
    run.remove_leftovers();
    let start = Instant::now();
    let tiles = shard_tiles(store, opts.shard);
    // A missing neighbour warp, or one registered with another configuration or over another
    // store, is a usage error (a shard not registered yet, or registered anew), not a tile
    // failure: check before starting (the workers read them again).
    let register_key = stage_key(store, cfg, Stage::Register);
    let mut needed: Vec<TileId> = tiles
        .iter()
        .flat_map(|&id| neighbourhood(store, id))
        .collect();
    needed.sort_unstable();
    needed.dedup();
    let mut regs = Registrations::default();
    let mut registered = std::collections::BTreeSet::new();
    for n in needed {
        let path = run.warp_path(n);
        let rec: RegisterRecord = read_required(path.clone(), "compare", "register", n)?;
        check_key(&path, &rec.key, &register_key, "register")?;
        regs.add(&rec);
        if rec.warp.is_some() {
            registered.insert(n);
        }
    }
    let stable = epoch_stable(store, cfg);
    let key = stage_key(store, cfg, Stage::Compare);
    let (max_workers, budget_warning) = budget_workers(store, &tiles, cfg);
    // The shared warped cores (none without the far test: no tile reads another's core):
    // room for SHARED_CORES of the largest, within what the budget leaves beyond the
    // workers' tiles.
    let workers = opts.stage_workers(tiles.len(), max_workers);
    let largest_core = tiles
        .iter()
        .filter_map(|&id| store.tile_entry(Epoch::After, id))
        .map(|t| t.core_count)
        .max()
        .unwrap_or(0);
    let cache_bytes = cfg
        .pipeline
        .memory_budget_bytes
        .saturating_sub((workers as u64).saturating_mul(largest_tile(store, &tiles).1))
        .min(SHARED_CORES.saturating_mul(largest_core.saturating_mul(warped::BYTES_PER_POINT)));
    let shared = (cfg.neighbour_reach_m() > 0.0).then(|| SharedCores {
        store,
        run,
        cfg,
        registered,
        cache: WarpedCores::new(cache_bytes, &tiles, |t| neighbourhood(store, t)),
    });
    let shared = shared.as_ref();
    let done = |id| {
        if let Some(s) = shared {
            s.cache.done(neighbourhood(store, id));
        }
    };
    let results = run_tiles(
        "compare",
        &tiles,
        opts,
        max_workers,
        cfg.pipeline.channel_capacity,
        &|id| {
            // Not a failed tile (tried again), nor one compared over other registrations.
            let rec = existing::<CompareRecord>(&run.compare_path(id)).filter(|r| {
                r.tile == id
                    && r.key == key
                    && r.state != TileState::Failed
                    && r.warps == regs.key_of(store, id)
            })?;
            let reused =
                (rec.state != TileState::Ok || run.changes_path(id).is_file()).then_some(rec);
            if reused.is_some() {
                done(id);
            }
            reused
        },
        &|id| {
            let c = compare_one(store, run, id, cfg, stable, &regs, shared);
            done(id);
            c
        },
        &mut |id, c| {
            // The points first, then the record that says the tile is done.
            if let Some(dir) = run.changes_path(id).parent() {
                std::fs::create_dir_all(dir).map_err(|source| IoError::Write {
                    path: dir.into(),
                    source,
                })?;
            }
            if c.rec.state == TileState::Ok {
                crate::eval::write_changes_ply(&run.changes_path(id), &c.changes)?;
            }
            write_json(&run.compare_path(id), &c.rec)?;
            Ok(c.rec)
        },
        progress,
    )?;
    if let Some(s) = shared {
        let counts = s.cache.counts();
        tracing::info!(
            warped = counts.computed,
            reused = counts.reused,
            peak_mib = counts.peak_bytes >> 20,
            cap_mib = cache_bytes >> 20,
            "shared warped after cores"
        );
    }
    let mut summary = summarise(
        "compare",
        &results,
        |r| (r.state.clone(), r.message.clone()),
        start,
    );
    summary.warnings.extend(budget_warning);
    Ok((summary, results.into_iter().map(|r| r.1).collect()))
}

/// What `detect` is asked to do.
#[derive(Debug, Clone)]
pub struct DetectOptions {
    pub before: PathBuf,
    pub after: PathBuf,
    /// The output folder (created; a folder a different run made is refused).
    pub out: PathBuf,
    /// Worker threads, 0 = all cores.
    pub threads: usize,
}

/// What `detect` did.
#[derive(Debug, Clone, Serialize)]
pub struct DetectReport {
    pub stages: Vec<StageSummary>,
    pub stitch: StitchReport,
    pub timings: Vec<(String, f64)>,
}

/// The marker a run leaves in its folder: what it was run on, so that a resumed run can
/// check it continues the same job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct RunMarker {
    created_by: String,
    before: PathBuf,
    after: PathBuf,
    /// The effective configuration, as JSON.
    config: String,
    /// The column names given for header-less XYZ inputs (`--columns`), where given: a
    /// resume read with others would mix two readings of the same files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    xyz_columns: Option<Vec<String>>,
    /// The trajectory files given for the epochs (`--before-trajectory`,
    /// `--after-trajectory`), where given.
    #[serde(default, skip_serializing_if = "no_trajectory")]
    trajectories: [Option<PathBuf>; 2],
    /// The files behind the inputs as the run's ingest read them (empty until it has, and in
    /// runs of older versions): a resume whose files changed since is refused.
    #[serde(default)]
    inputs: Vec<InputFile>,
}

/// Whether neither epoch was given a trajectory (the run marker then leaves them out).
fn no_trajectory(t: &[Option<PathBuf>; 2]) -> bool {
    t.iter().all(Option::is_none)
}

/// One file behind an input, as it was when the run read it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct InputFile {
    path: PathBuf,
    bytes: u64,
    /// Last modification, nanoseconds since the Unix epoch (0 where the filesystem keeps none).
    modified_ns: u64,
}

impl InputFile {
    fn stat(path: &Path) -> Result<InputFile, PipelineError> {
        let meta = std::fs::metadata(path).map_err(|source| IoError::Read {
            path: path.into(),
            at: crate::io::Location::Byte(0),
            source,
        })?;
        let modified_ns = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
        Ok(InputFile {
            path: path.into(),
            bytes: meta.len(),
            modified_ns,
        })
    }
}

/// Whether two input paths name the same input: equal as given, or as resolved.
fn same_input(a: &Path, b: &Path) -> bool {
    a == b
        || matches!(
            (std::fs::canonicalize(a), std::fs::canonicalize(b)),
            (Ok(x), Ok(y)) if x == y
        )
}

/// Refuses to go on with a store that is not this run's inputs' (re-ingested from others by
/// hand), or whose input files changed since the run read them; records the files at the
/// run's first pass through here. Without it, a resume would report the old inputs' changes
/// as the new ones'.
fn check_run_inputs(
    opts: &DetectOptions,
    store: &Store,
    trajectories: &[Option<PathBuf>; 2],
) -> Result<(), PipelineError> {
    let manifest = store.manifest();
    // A store ingested by hand: the trajectories asked for must be those it took.
    for (e, asked) in manifest.epochs.iter().zip(trajectories) {
        let has = e.cameras.as_ref().and_then(|c| c.trajectory.as_ref());
        if let Some(asked) = asked {
            if !has.is_some_and(|h| same_input(h, asked)) {
                return Err(PipelineError::Result {
                    path: store.dir().join(crate::store::MANIFEST),
                    msg: format!(
                        "the store's {} epoch was ingested {}, not with the trajectory {}; \
                         choose another --out (or ingest again with it)",
                        e.epoch,
                        has.map_or_else(
                            || "without a trajectory".to_string(),
                            |h| format!("with the trajectory {}", h.display())
                        ),
                        asked.display()
                    ),
                });
            }
        }
    }
    for (e, given) in manifest.epochs.iter().zip([&opts.before, &opts.after]) {
        if !same_input(&e.source, given) {
            return Err(PipelineError::Result {
                path: store.dir().join(crate::store::MANIFEST),
                msg: format!(
                    "the store's {} epoch was ingested from {}, not from {}; choose another \
                     --out (or delete the folder to start over)",
                    e.epoch,
                    e.source.display(),
                    given.display()
                ),
            });
        }
    }
    // (A trajectory is an input too.)
    let files = manifest
        .epochs
        .iter()
        .flat_map(|e| {
            e.files
                .iter()
                .chain(e.cameras.as_ref().and_then(|c| c.trajectory.as_ref()))
        })
        .map(|f| {
            InputFile::stat(f).map_err(|e| PipelineError::Result {
                path: f.clone(),
                msg: format!(
                    "this run's input file is gone or unreadable ({e}); a resume checks that its \
                     inputs did not change since ingest read them"
                ),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let path = opts.out.join(RUN_MARKER);
    let mut marker: RunMarker = read_json_or(&path, |e| format!("unreadable run marker ({e})"))?;
    if marker.inputs.is_empty() {
        marker.inputs = files;
        return write_json(&path, &marker);
    }
    let changed: Vec<String> = files
        .iter()
        .filter(|f| !marker.inputs.contains(f))
        .map(|f| f.path.display().to_string())
        .collect();
    if !changed.is_empty() || files.len() != marker.inputs.len() {
        return Err(PipelineError::Result {
            path,
            msg: format!(
                "the inputs changed since this run read them ({}); choose another --out (or \
                 delete the folder to start over)",
                if changed.is_empty() {
                    "other files".to_string()
                } else {
                    changed.join(", ")
                }
            ),
        });
    }
    Ok(())
}

/// What differs between the run a folder holds and the one asked for, for the refusal to
/// resume: the inputs, and the configuration keys (at most eight named, then a count).
fn marker_differences(old: &RunMarker, new: &RunMarker) -> Vec<String> {
    let mut out = Vec::new();
    for (name, a, b) in [
        ("before", &old.before, &new.before),
        ("after", &old.after, &new.after),
    ] {
        if a != b {
            out.push(format!("{name} was {}, now {}", a.display(), b.display()));
        }
    }
    // The flags the marker records beside the configuration, as they were given.
    let given = |v: Option<String>| v.unwrap_or_else(|| "not given".into());
    let path = |t: &Option<PathBuf>| given(t.as_ref().map(|p| p.display().to_string()));
    let columns = |c: &Option<Vec<String>>| given(c.as_ref().map(|c| c.join(",")));
    let flags = [
        (
            "--before-trajectory",
            path(&old.trajectories[0]),
            path(&new.trajectories[0]),
        ),
        (
            "--after-trajectory",
            path(&old.trajectories[1]),
            path(&new.trajectories[1]),
        ),
        (
            "--columns",
            columns(&old.xyz_columns),
            columns(&new.xyz_columns),
        ),
    ];
    for (name, was, now) in flags {
        if was != now {
            out.push(format!("{name} was {was}, now {now}"));
        }
    }
    if old.config != new.config {
        let parse = |s: &str| serde_json::from_str::<serde_json::Value>(s).ok();
        let mut keys = Vec::new();
        match (parse(&old.config), parse(&new.config)) {
            (Some(serde_json::Value::Object(a)), Some(serde_json::Value::Object(b))) => {
                let null = serde_json::Value::Null;
                for (section, bv) in &b {
                    let av = a.get(section).unwrap_or(&null);
                    match (av, bv) {
                        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                            for (k, v) in y {
                                let was = x.get(k).unwrap_or(&null);
                                if was != v {
                                    keys.push(format!("{section}.{k} was {was}, now {v}"));
                                }
                            }
                        }
                        _ if av != bv => keys.push(format!("{section} differs")),
                        _ => {}
                    }
                }
            }
            _ => keys.push("the configuration differs".into()),
        }
        if keys.is_empty() {
            // (Another version's configuration, with keys this one no longer has.)
            keys.push(format!("the configuration of {}", old.created_by));
        }
        let more = keys.len().saturating_sub(8);
        keys.truncate(8);
        if more > 0 {
            keys.push(format!("{more} more keys"));
        }
        out.extend(keys);
    }
    out
}

/// The marker file of a run folder.
pub const RUN_MARKER: &str = "citydiff-run.json";

/// Checks that `opts.out` holds this run or none; writes the marker of a new run. Returns
/// whether it did (a new run).
fn check_run_dir(
    opts: &DetectOptions,
    cfg: &Config,
    ingest: &crate::store::IngestOptions,
) -> Result<bool, PipelineError> {
    // Threads, memory and channel sizes do not change results: a resumed run may differ there.
    let mut same = cfg.clone();
    same.pipeline.threads = 0;
    same.pipeline.memory_budget_bytes = 0;
    same.pipeline.channel_capacity = 0;
    same.input.chunk_points = 0;
    let marker = RunMarker {
        created_by: RESULTS_BY.into(),
        before: opts.before.clone(),
        after: opts.after.clone(),
        config: serde_json::to_string(&same).unwrap_or_default(),
        xyz_columns: ingest.xyz_columns.clone(),
        trajectories: ingest.trajectories.clone(),
        inputs: Vec::new(),
    };
    let path = opts.out.join(RUN_MARKER);
    if path.is_file() {
        let old: RunMarker = read_json_or(&path, |e| {
            format!(
                "unreadable run marker ({e}): damaged, or written by another version; \
                 choose another --out (or delete the folder to start over)"
            )
        })?;
        let differs = marker_differences(&old, &marker);
        if !differs.is_empty() {
            return Err(PipelineError::Result {
                path,
                msg: format!(
                    "this folder holds a run of other inputs or another configuration ({}); \
                     choose another --out (or delete the folder to start over)",
                    differs.join("; ")
                ),
            });
        }
        return Ok(false);
    }
    if opts.out.exists() {
        // Empty, or only what `citydiff ingest --store OUT/store` and the stage subcommands
        // leave: a run folder begun by hand.
        let ours = std::fs::read_dir(&opts.out)
            .map(|d| {
                d.flatten()
                    .all(|e| e.file_name() == "store" || e.file_name() == "tiles")
            })
            .unwrap_or(false);
        if !ours {
            // The stage subcommands' run folder (`stitch` wrote its outputs beside the store and
            // tiles) has no marker: `detect` cannot tell whether it holds these inputs.
            let staged = opts.out.join("tiles").is_dir() || opts.out.join("store").is_dir();
            return Err(PipelineError::Result {
                path: opts.out.clone(),
                msg: if staged {
                    "holds a run of the stage subcommands (ingest, register, compare, stitch), \
                     which detect does not resume; run those again there, or choose another --out"
                        .into()
                } else {
                    "exists and is not a citydiff run folder; choose another --out".into()
                },
            });
        }
    }
    write_json(&path, &marker).map(|()| true)
}

/// Refuses an `--out` of the stage subcommands (`register`, `compare`, `stitch`) that is not
/// a run folder: one that exists and holds neither a run's marker, nor its `tiles` (what an
/// earlier stage subcommand wrote), nor its `store`. They write `tiles/` and the outputs
/// (`report.html`, `changes.ply`, ...) there, and must not do so into a folder of the user's
/// or into an input folder. A new or empty folder is a run folder begun, and so is one that
/// holds the store the command is given right inside it (`--store RUN/store2`).
pub fn check_stage_dir(out: &Path, store: Option<&Path>) -> Result<(), PipelineError> {
    if !out.exists() {
        return Ok(());
    }
    let refuse = |msg: &str| {
        Err(PipelineError::Result {
            path: out.to_path_buf(),
            msg: msg.into(),
        })
    };
    if !out.is_dir() {
        return refuse("is not a folder; --out names a run folder");
    }
    // The store given is a folder right inside `out` (not `out` itself, nor deeper: a home
    // folder holding a project's store somewhere is no run folder).
    let holds_store = |store: &Path| {
        store.join(crate::store::MANIFEST).is_file()
            && match (store.canonicalize(), out.canonicalize()) {
                (Ok(store), Ok(out)) => store.parent() == Some(out.as_path()),
                _ => false,
            }
    };
    let ours = out.join(RUN_MARKER).is_file()
        || out.join("tiles").is_dir()
        || out.join("store").join(crate::store::MANIFEST).is_file()
        || store.is_some_and(holds_store);
    let empty = std::fs::read_dir(out)
        .map(|mut d| d.next().is_none())
        .unwrap_or(false);
    if ours || empty {
        Ok(())
    } else {
        refuse(
            "exists and is not a citydiff run folder (no citydiff-run.json, tiles/, store/ or \
             the --store given); choose another --out",
        )
    }
}

/// The most records `detect`'s ingest stages in memory before it spills, bytes: below what one
/// tile of the later stages needs, so that the run's peak is set by the tile stages and does
/// not grow with the city (a 2.9 km² city's ingest inside detect peaks at 44 MiB, its compare
/// stage at 58; ingest's time is the same as with 64 MiB, 1.4 s, since spilled records stay in
/// the page cache). `citydiff ingest` alone uses what the budget gives, for throughput.
pub const DETECT_STAGING_BYTES: u64 = 16 << 20;
/// The largest chunk `detect`'s ingest reads at once, points: with up to five chunks in
/// flight, 262144-point chunks held 60 MB, as much as the staged records (ingest's throughput
/// is the same from 65536 points up).
pub const DETECT_CHUNK_POINTS: usize = 65536;

/// Ingest (or reuse the store of an earlier, interrupted run), register, compare and stitch;
/// see the module docs. `progress` gets ingest and stage events.
pub fn detect(
    opts: &DetectOptions,
    cfg: &Config,
    ingest_opts: &crate::store::IngestOptions,
    ingest_progress: &(dyn Fn(&crate::store::IngestProgress) + Sync),
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<DetectReport, PipelineError> {
    // The thread pools first: a bad --threads is refused before anything is written.
    let stage_opts = StageOptions::new(Shard::ALL, opts.threads)?;
    let out_existed = opts.out.exists();
    let new_run = check_run_dir(opts, cfg, ingest_opts)?;
    let run = RunDir::new(&opts.out);
    let mut timings = Vec::new();
    let t = Instant::now();
    let store_dir = run.store();
    let ingesting = !store_dir.join(crate::store::MANIFEST).is_file();
    // A new run refused for its inputs (unreadable, empty, sharing no tile, or not those of
    // a store ingested by hand) leaves nothing of its own behind: not its marker, which
    // would refuse the corrected command as "a run of other inputs", nor the store it
    // ingested itself (ingest removes its own folder when it fails), nor the folder it made.
    // A store it did not ingest stays, as does a resumed run.
    let abandon = || {
        if new_run {
            if ingesting {
                let _ = std::fs::remove_dir_all(&store_dir);
            }
            let _ = std::fs::remove_file(opts.out.join(RUN_MARKER));
            if !out_existed {
                let _ = std::fs::remove_dir(&opts.out);
            }
        }
    };
    if ingesting {
        let mut io = ingest_opts.clone();
        io.store = store_dir.clone();
        let cap = io.staging_limit_bytes.unwrap_or(u64::MAX);
        io.staging_limit_bytes = Some(cap.min(DETECT_STAGING_BYTES));
        io.chunk_points = io.chunk_points.min(DETECT_CHUNK_POINTS);
        if let Err(e) = crate::store::ingest(&opts.before, &opts.after, &io, ingest_progress) {
            abandon();
            return Err(e.into());
        }
    }
    let checked = Store::open(&store_dir)
        .map_err(PipelineError::from)
        .and_then(|store| {
            check_run_inputs(opts, &store, &ingest_opts.trajectories)?;
            check_overlap(&store)?;
            Ok(store)
        });
    let store = match checked {
        Ok(store) => store,
        Err(e) => {
            abandon();
            return Err(e);
        }
    };
    timings.push(("ingest".to_string(), t.elapsed().as_secs_f64()));
    let (reg, _) = register_store(&store, &run, cfg, &stage_opts, progress)?;
    timings.push(("register".to_string(), reg.elapsed_s));
    let (cmp, _) = compare_store(&store, &run, cfg, &stage_opts, progress)?;
    timings.push(("compare".to_string(), cmp.elapsed_s));
    let stages = vec![reg, cmp];
    let sopts = StitchOptions {
        timings: timings.clone(),
        stages: stages.clone(),
        inputs: vec![
            ("before".into(), opts.before.clone()),
            ("after".into(), opts.after.clone()),
        ],
    };
    let stitch = stage_opts.install(|| stitch(&store, &run, cfg, &sopts))?;
    timings.push(("stitch".to_string(), stitch.elapsed_s));
    Ok(DetectReport {
        stages,
        stitch,
        timings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A store over a jittered grid of points 0.7 m apart covering 3 x 3 tiles of 50 m (10 m
    /// buffers), the same cloud in both epochs, in `dir/store`.
    fn grid_store(dir: &Path) -> Store {
        grid_store_of(dir, 210)
    }

    /// [`grid_store`] over `side` x `side` points (0.7 m apart; 210: 3 x 3 tiles, 358: 5 x 5).
    fn grid_store_of(dir: &Path, side: usize) -> Store {
        use crate::io::ply;
        let mut cloud = Cloud::default();
        let mut h = 1u64;
        for i in 0..side {
            for j in 0..side {
                h = h
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let dz = (h >> 40) as f64 / (1u64 << 24) as f64;
                let p = [
                    1000.0 + i as f64 * 0.7,
                    2000.0 + j as f64 * 0.7,
                    10.0 + 5.0 * dz,
                ];
                cloud.push_xyz(p, (i * side + j) as u64);
            }
        }
        let path = dir.join("c.ply");
        ply::write_ply(
            &path,
            &cloud,
            &ply::default_properties(&cloud.schema()),
            &[],
        )
        .unwrap();
        let mut opts = crate::store::IngestOptions::new(&dir.join("store"));
        opts.tile_size_m = 50.0;
        opts.buffer_m = 10.0;
        opts.radii = Vec::new();
        opts.tile_reach_m = 0.0;
        crate::store::ingest(&path, &path, &opts, &|_| {}).unwrap();
        Store::open(&dir.join("store")).unwrap()
    }

    /// A stage's key changes with the version that computes its results, the configuration
    /// of the stages it follows and its own (compare: `[compare]`; register: not).
    #[test]
    fn stage_keys_follow_the_version_and_the_configuration() {
        let dir = tempfile::tempdir().unwrap();
        let store = grid_store(dir.path());
        let cfg = Config::default();
        let mut other = cfg.clone();
        other.compare.tau_cd_m += 0.5;
        for stage in [Stage::Register, Stage::Compare] {
            let key = stage_key(&store, &cfg, stage);
            assert_eq!(key, stage_key_by(RESULTS_BY, &store, &cfg, stage));
            assert_ne!(key, stage_key_by("citydiff 0.0.0", &store, &cfg, stage));
            let same_cfg = stage_key(&store, &other, stage) == key;
            assert_eq!(same_cfg, stage == Stage::Register, "{stage:?}");
        }
    }

    /// The tile stages take as many tiles at once as the memory budget holds of the largest,
    /// at least one, and warn when even that one does not fit.
    #[test]
    fn the_memory_budget_bounds_the_tiles_in_flight() {
        let dir = tempfile::tempdir().unwrap();
        let store = grid_store(dir.path());
        let tiles = store.tiles().to_vec();
        let largest: u64 = tiles
            .iter()
            .map(|&id| {
                [Epoch::Before, Epoch::After]
                    .iter()
                    .map(|&e| {
                        let t = store.tile_entry(e, id).unwrap();
                        t.core_count + t.buffer_count
                    })
                    .sum::<u64>()
            })
            .max()
            .unwrap();
        let per_tile = largest * TILE_BYTES_PER_POINT;
        let mut cfg = Config::default();
        for (budget, want) in [(per_tile * 5 / 2, 2), (per_tile, 1), (per_tile * 100, 100)] {
            cfg.pipeline.memory_budget_bytes = budget;
            let (workers, warning) = budget_workers(&store, &tiles, &cfg);
            assert_eq!(workers, want, "budget {budget}, {per_tile} a tile");
            assert!(warning.is_none(), "{warning:?}");
        }
        cfg.pipeline.memory_budget_bytes = per_tile - 1;
        let (workers, warning) = budget_workers(&store, &tiles, &cfg);
        assert_eq!(workers, 1);
        let warning = warning.expect("a warning");
        assert!(
            warning.contains("memory budget") && warning.contains(&largest.to_string()),
            "{warning}"
        );
    }

    /// The shard summaries a stitch reads are those of the last spread of each stage, in shard
    /// order, and only those of the results it reads (the store's, under its configuration).
    #[test]
    fn stitch_reads_the_summaries_of_the_last_spread_and_this_configuration() {
        let dir = tempfile::tempdir().unwrap();
        let store = grid_store(dir.path());
        let run = RunDir::new(&dir.path().join("run"));
        let cfg = Config::default();
        let summary = |stage: &str, tiles: usize| StageSummary {
            stage: stage.into(),
            tiles,
            ..Default::default()
        };
        let shards = |n| (0..n).rev().map(move |index| Shard { index, count: n });
        for shard in shards(3) {
            let s = summary("register", shard.index + 1);
            save_shard_summary(&store, &run, &cfg, Stage::Register, shard, &s).unwrap();
            let s = summary("compare", 10 + shard.index);
            save_shard_summary(&store, &run, &cfg, Stage::Compare, shard, &s).unwrap();
        }
        let listed = || -> Vec<(String, String, usize)> {
            shard_summaries(&store, &run, &cfg)
                .into_iter()
                .map(|s| (s.stage, s.shard.unwrap(), s.tiles))
                .collect()
        };
        let got = listed();
        let want = [
            ("register", "0/3", 1),
            ("register", "1/3", 2),
            ("register", "2/3", 3),
            ("compare", "0/3", 10),
            ("compare", "1/3", 11),
            ("compare", "2/3", 12),
        ];
        let want: Vec<_> = want
            .iter()
            .map(|&(st, sh, n)| (st.to_string(), sh.to_string(), n))
            .collect();
        assert_eq!(got, want);
        // Compare spread again over 2 shards, later: its latest spread is listed, register's
        // stays. (The first spread's files are dated an hour back: file times may be coarse.)
        let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
        for index in 0..3 {
            let path = run.shard_summary_path(Stage::Compare, Shard { index, count: 3 });
            let f = std::fs::File::options().write(true).open(path).unwrap();
            f.set_modified(hour_ago).unwrap();
        }
        for shard in shards(2) {
            let s = summary("compare", 20 + shard.index);
            save_shard_summary(&store, &run, &cfg, Stage::Compare, shard, &s).unwrap();
        }
        let got = listed();
        assert_eq!(got.len(), 5, "{got:?}");
        assert_eq!(got[3], ("compare".into(), "0/2".into(), 20));
        assert_eq!(got[4], ("compare".into(), "1/2".into(), 21));
        // A shard of the latest spread without a summary is named.
        std::fs::remove_file(run.shard_summary_path(Stage::Compare, Shard { index: 0, count: 2 }))
            .unwrap();
        let all = shard_summaries(&store, &run, &cfg);
        assert_eq!(all.len(), 4);
        let last = all.last().unwrap();
        assert_eq!(last.shard.as_deref(), Some("1/2"));
        assert!(
            last.warnings
                .iter()
                .any(|w| w.contains("no summary of shard 0/2")),
            "{:?}",
            last.warnings
        );
        // Under another [compare], compare's summaries are not of the results stitch reads.
        let mut other = cfg.clone();
        other.compare.tau_cd_m += 1.0;
        let got = shard_summaries(&store, &run, &other);
        assert_eq!(got.len(), 3);
        assert!(got.iter().all(|s| s.stage == "register"));
        // A damaged summary is left out, not an error (and its shard is named as missing).
        std::fs::write(
            run.shard_summary_path(Stage::Register, Shard { index: 0, count: 3 }),
            "{",
        )
        .unwrap();
        let got = shard_summaries(&store, &run, &cfg);
        assert_eq!(got.len(), 3);
        assert!(got[1].warnings.iter().any(|w| w.contains("shard 0/3")));
    }

    /// The far occlusion test's points beyond a tile and the tile's own buffered points hold
    /// every point of the epoch within the reach of the tile's core, and only points of the
    /// neighbours' cores outside the buffer come from the neighbours.
    #[test]
    fn far_occluders_and_the_tile_hold_every_point_within_reach() {
        let dir = tempfile::tempdir().unwrap();
        let store = grid_store(dir.path());
        let grid = store.grid();
        let id = grid.tile_of(1075.0, 2075.0).unwrap();
        let reach_m = 25.0;
        let ring = far_occluders(&store, Epoch::Before, id, None, reach_m, None).unwrap();
        let view = store.tile(Epoch::Before, id).unwrap();
        let own: Vec<[f64; 3]> = (0..view.len()).map(|i| view.position(i)).collect();
        let key = |p: &[f64; 3]| p.map(f64::to_bits);
        let got: std::collections::HashSet<_> = own.iter().chain(&ring).map(key).collect();
        let core = grid.core_bounds(id);
        let within = |p: &[f64; 3]| {
            (0..2).all(|k| p[k] >= core.min[k] - reach_m && p[k] <= core.max[k] + reach_m)
        };
        // Every stored point within reach, from whichever tile's core holds it.
        let mut want = 0;
        for &n in store.tiles() {
            let v = store.tile(Epoch::Before, n).unwrap();
            for i in v.core_range() {
                let p = v.position(i);
                if within(&p) {
                    want += 1;
                    assert!(got.contains(&key(&p)), "point {p:?} of tile {n} missing");
                }
            }
        }
        assert!(
            want > own.len() && !ring.is_empty(),
            "{want} points within reach"
        );
        // The ring holds neighbours' core points beyond the buffer (a few at its edge twice).
        let buffered = grid.buffered_bounds(id);
        for p in &ring {
            assert!(within(p), "{p:?} beyond the reach");
            assert!(
                (0..2).any(|k| p[k] <= buffered.min[k] + 1.0 || p[k] >= buffered.max[k] - 1.0),
                "{p:?} inside the buffer"
            );
        }
        // A reach that does not fit in the tiles is refused, naming the key.
        let e = far_occluders(&store, Epoch::Before, id, None, 45.0, None).unwrap_err();
        assert!(e.to_string().contains("fov_occlusion_far_reach_m"), "{e}");
    }

    /// The compare stage's shared warped cores move a neighbour's points of the far ring,
    /// and the tile's own core, to the bits the tile's own field moves them to, on a 5 x 5
    /// grid (the neighbours' fields hold tiles the middle one's does not) with tiles that
    /// have no warp (a neighbour, whose points the asker warps itself, and two beyond); a
    /// second asker reads them from the cache.
    #[test]
    fn shared_warped_cores_give_the_bits_of_the_tiles_own_field() {
        use crate::register::warp::RbfWarp;
        let dir = tempfile::tempdir().unwrap();
        let store = grid_store_of(dir.path(), 358);
        assert_eq!(store.tiles().len(), 25);
        let run = RunDir::new(&dir.path().join("run"));
        let cfg = Config::default();
        let key = stage_key(&store, &cfg, Stage::Register);
        let id = store.grid().tile_of(1125.0, 2125.0).unwrap();
        let unregistered = [id.offset(1, 1), id.offset(-2, 0), id.offset(2, -1)];
        // Another smooth warp per tile, centres on a 3 x 3 grid (the field's factored path).
        for (k, &n) in store.tiles().iter().enumerate() {
            let tile = tile_spec(&store, n);
            let centers: Vec<[f64; 2]> = (0..9)
                .map(|i| [(i % 3) as f64 * 25.0 - 5.0, (i / 3) as f64 * 25.0 - 5.0])
                .collect();
            let s = 0.1 * (k + 1) as f64;
            let weights = (0..9)
                .map(|i| [s * (i as f64 - 4.0), -s, 0.05 * i as f64])
                .collect();
            let warp = TileWarp::unfitted(
                tile,
                [0.3, -0.2, 0.1 * k as f64],
                RbfWarp {
                    centers,
                    sigmas: vec![20.0; 9],
                    weights,
                },
            );
            let rec = RegisterRecord {
                tile: n,
                key: key.clone(),
                state: TileState::Ok,
                message: None,
                warp: (!unregistered.contains(&n)).then_some(warp),
                elapsed_s: 0.0,
            };
            write_json(&run.warp_path(n), &rec).unwrap();
        }
        let field = tile_warp_field(&store, &run, id, Some(&cfg)).unwrap();
        assert_eq!(field.tiles.len(), 8);
        let registered: std::collections::BTreeSet<TileId> = store
            .tiles()
            .iter()
            .copied()
            .filter(|n| !unregistered.contains(n))
            .collect();
        let shared = SharedCores {
            store: &store,
            run: &run,
            cfg: &cfg,
            registered,
            cache: WarpedCores::new(u64::MAX, store.tiles(), |t| neighbourhood(&store, t)),
        };
        let bits =
            |v: &[[f64; 3]]| -> Vec<[u64; 3]> { v.iter().map(|p| p.map(f64::to_bits)).collect() };
        let ring = |field, shared| {
            bits(&far_occluders(&store, Epoch::After, id, field, 25.0, shared).unwrap())
        };
        let plain = ring(Some(&field), None);
        assert!(!plain.is_empty() && plain != ring(None, None));
        assert_eq!(ring(Some(&field), Some(&shared)), plain);
        assert_eq!(shared.cache.counts().computed, 7);
        assert_eq!(ring(Some(&field), Some(&shared)), plain);
        assert_eq!(shared.cache.counts().reused, 7);
        // The tile's own core, and a registered neighbour's as its own field moves it.
        for n in neighbourhood(&store, id).filter(|n| !unregistered.contains(n)) {
            let view = store.tile(Epoch::After, n).unwrap();
            let mut want: Vec<[f64; 3]> = view.core_range().map(|i| view.position(i)).collect();
            tile_warp_field(&store, &run, n, Some(&cfg))
                .unwrap()
                .apply_all(&mut want);
            let own = (n == id).then_some(&field);
            assert_eq!(bits(&shared.core(n, own).unwrap()), bits(&want), "tile {n}");
        }
        // A tile without a registered warp is not shared.
        assert!(shared.core(unregistered[0], None).is_none());
        let none = SharedCores {
            registered: Default::default(),
            cache: WarpedCores::new(u64::MAX, store.tiles(), |t| neighbourhood(&store, t)),
            ..shared
        };
        assert!(none.core(id, Some(&field)).is_none());
    }

    /// A tile's tracks through the id table (ids in a short span) and through the search (a
    /// sparse set) are the tracks of the ids the tile's views hold, as view indices.
    #[test]
    fn tile_tracks_map_image_ids_to_views() {
        use crate::cloud::NO_IMAGE;
        let mut cloud = Cloud::default();
        let tracks = [
            [3, 5, 9, NO_IMAGE],
            [1, 2, 4, 700_000],
            [NO_IMAGE; 4],
            [2, 9, 12, 40],
        ];
        for (i, _) in tracks.iter().enumerate() {
            cloud.push_xyz([i as f64, 0.0, 0.0], i as u64);
        }
        cloud.track_images = Some(tracks.to_vec());
        let want = |ids: &[u32]| -> Vec<Vec<u32>> {
            tracks
                .iter()
                .map(|t| {
                    t.iter()
                        .filter_map(|im| ids.iter().position(|i| i == im).map(|v| v as u32))
                        .collect()
                })
                .collect()
        };
        for ids in [
            vec![2u32, 3, 4, 9, 10],
            vec![2, 9, 40, 700_000, 3_000_000_000],
        ] {
            let got = tile_tracks(&cloud, &ids).unwrap();
            let lists: Vec<Vec<u32>> = (0..got.len()).map(|i| got.of(i).to_vec()).collect();
            assert_eq!(lists, want(&ids), "{ids:?}");
        }
        let none = tile_tracks(&cloud, &[]).unwrap();
        assert!((0..none.len()).all(|i| none.of(i).is_empty()));
    }
}
