//! Times the comparison of the most populated tile of a tile store and prints a digest of
//! its outputs, for speed work: run it before and after a change (alternately, on a quiet
//! machine) and the digest says whether the labels, responses and stages stayed the same.
//!
//! The tile's after points are compared as stored (unwarped) with the default configuration
//! (with the tracks, where the store has them, for the free-space check), as
//! `benches/tile_stages.rs` does; the store is any `RUN/store` (e.g. from
//! `tools/detect_bench.sh`, `target/bench-detect/run/store`). With `--run RUN` (a run whose
//! `register` stage has finished over STORE, e.g. `target/bench-detect/run`), the after
//! points and cameras are first moved by the run's warp field and the stable subsets take
//! their thresholds over the whole epochs, as `compare` does (still with the default
//! configuration: the same comparison as the run's when that run used the defaults), with
//! far fewer changes than unwarped. Both are done before the clock starts, and the digest
//! then differs from the unwarped one.
//!
//! `--all-responses` computes every response ([`Responses::All`], as the debug export does)
//! instead of the ones that decide a label: the same labels and stages, a digest of every
//! response (the one the default run gave before the bounds skipped most of them).
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release --example compare_tile -- STORE [REPEATS] [--run RUN] [--all-responses]
//! ```

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{anyhow, Context};
use citydiff::compare::{compare_clouds_with, warp_views, EpochStable, Responses, Traversal};
use citydiff::config::Config;
use citydiff::pipeline::{epoch_stable, tile_tracks, tile_views_with_ids, tile_warp_field, RunDir};
use citydiff::store::{Epoch, Store};
use xxhash_rust::xxh3::Xxh3;

fn main() -> anyhow::Result<()> {
    let usage = "usage: compare_tile STORE [REPEATS] [--run RUN] [--all-responses]";
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let responses = match args.iter().position(|a| a == "--all-responses") {
        Some(i) => {
            args.remove(i);
            Responses::All
        }
        None => Responses::Decisive,
    };
    let run = match args.iter().position(|a| a == "--run") {
        Some(i) => {
            let path = args.get(i + 1).context(usage)?.clone();
            args.drain(i..i + 2);
            Some(RunDir::new(&PathBuf::from(path)))
        }
        None => None,
    };
    let mut args = args.into_iter();
    let dir = PathBuf::from(args.next().context(usage)?);
    let repeats: usize = args
        .next()
        .map_or(Ok(3), |s| s.parse())
        .context("REPEATS")?;
    let store = Store::open(&dir)?;
    let id = *store
        .tiles()
        .iter()
        .filter(|&&t| store.tile_entry(Epoch::After, t).is_some())
        .max_by_key(|&&t| store.tile(Epoch::Before, t).map_or(0, |v| v.len()))
        .ok_or_else(|| anyhow!("{}: no tile has both epochs", dir.display()))?;
    let load = |epoch| -> anyhow::Result<_> {
        let view = store.tile(epoch, id)?;
        let core: Vec<bool> = (0..view.len())
            .map(|i| view.membership_of(i).is_core())
            .collect();
        let (views, ids) = tile_views_with_ids(&store, epoch, id)?;
        let cloud = view.to_cloud();
        let tracks = tile_tracks(&cloud, &ids);
        Ok((cloud, core, views, tracks))
    };
    let (before, core_b, views_b, tracks_b) = load(Epoch::Before)?;
    let (mut after, core_a, mut views_a, tracks_a) = load(Epoch::After)?;
    let cfg = Config::default();
    let mut stable = [EpochStable::default(); 2];
    if let Some(run) = &run {
        if std::fs::canonicalize(run.store()).ok() != std::fs::canonicalize(&dir).ok() {
            eprintln!(
                "note: {} is not the store of {}: its warps are applied to this one",
                dir.display(),
                run.root.display()
            );
        }
        // (The run's own configuration is not known here: its warps as they are.)
        let field = tile_warp_field(&store, run, id, None)?;
        field.apply_all(&mut after.xyz);
        views_a = warp_views(&views_a, &|c| field.apply(c));
        stable = epoch_stable(&store, &cfg);
        println!(
            "after points and cameras warped by {} registered warps",
            field.tiles.len()
        );
    }
    let n = before.len() + after.len();
    println!("tile {id:?}: {} + {} points", before.len(), after.len());
    for _ in 0..repeats {
        let t = |cloud, views, tracks, core, stable| Traversal {
            cloud,
            views,
            tracks,
            core: Some(core),
            // The tile's own points (the pipeline adds its neighbours'): timing, not labels.
            far_occluders: None,
            stable,
        };
        let start = Instant::now();
        let r = compare_clouds_with(
            &t(&before, &views_b, tracks_b.as_ref(), &core_b, stable[0]),
            &t(&after, &views_a, tracks_a.as_ref(), &core_a, stable[1]),
            &cfg.compare,
            responses,
        )?;
        let s = start.elapsed().as_secs_f64();
        // The tile's own points only: the comparison skips the buffer points no core label
        // depends on.
        let mut h = Xxh3::new();
        for (e, core) in [(&r.before, &core_b), (&r.after, &core_a)] {
            for i in (0..core.len()).filter(|&i| core[i]) {
                h.update(&[e.label[i].map_or(0, |k| k as u8 + 1), e.stage[i]]);
                h.update(&e.response_m[i].to_bits().to_le_bytes());
            }
        }
        println!(
            "{s:.2} s, {:.3} M points/s, {} labelled, digest {:016x}",
            n as f64 / s / 1e6,
            r.before.counts.labelled + r.after.counts.labelled,
            h.digest()
        );
    }
    Ok(())
}
