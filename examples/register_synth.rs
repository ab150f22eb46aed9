//! Registers a synthetic city's after model onto its before model, tile by tile, and writes
//! `OUT/after_registered.ply` for `citydiff eval --truth DIR --result OUT`.
//!
//! ```text
//! cargo run --release --example register_synth -- DIR OUT [--optimizer fast|direct|pointnet]
//!     [--steps N] [--budget N] [--tile-m 150] [--buffer-m 30] [--history OUT/fig8.csv] [--only IX,IY]
//! ```
//! Tiling is done here with plain loops (square tiles over the union of both clouds' bounds).
//! Prints one line per tile (points, losses, rigid offset, seconds) and the total time.

use anyhow::{bail, Context, Result};
use citydiff::cloud::{Cloud, ScalarType};
use citydiff::config::{Optimizer, RegisterConfig};
use citydiff::io::ply::{write_ply, PlyProperty, PlySource};
use citydiff::io::{read_all, ReadOptions};
use citydiff::register::{register_tile, TileSpec, WarpField};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        bail!("usage: register_synth DIR OUT [--optimizer fast|direct|pointnet] [--steps N] [--budget N] [--tile-m M] [--buffer-m M] [--history CSV]");
    }
    let dir = PathBuf::from(&args[0]);
    let out = PathBuf::from(&args[1]);
    let mut cfg = RegisterConfig {
        optimizer: Optimizer::Fast,
        ..RegisterConfig::default()
    };
    let (mut tile_m, mut buffer_m) = (150.0f64, 30.0f64);
    let mut history: Option<PathBuf> = None;
    let mut only: Option<(usize, usize)> = None;
    let mut i = 2;
    while i + 1 < args.len() + 1 && i < args.len() {
        let v = args.get(i + 1).cloned().unwrap_or_default();
        match args[i].as_str() {
            "--optimizer" => {
                cfg.optimizer = match v.as_str() {
                    "fast" => Optimizer::Fast,
                    "direct" => Optimizer::Direct,
                    "pointnet" => Optimizer::Pointnet,
                    o => bail!("unknown optimizer {o}"),
                }
            }
            "--steps" => cfg.steps = v.parse()?,
            "--budget" => cfg.point_budget = v.parse()?,
            "--tile-m" => tile_m = v.parse()?,
            "--buffer-m" => buffer_m = v.parse()?,
            "--history" => history = Some(PathBuf::from(v)),
            "--only" => {
                let (a, b) = v.split_once(',').context("--only IX,IY")?;
                only = Some((a.parse()?, b.parse()?));
            }
            o => bail!("unknown option {o}"),
        }
        i += 2;
    }
    std::fs::create_dir_all(&out)?;
    let opts = ReadOptions::default();
    let (_, before) = read_all(&dir.join("before"), &opts).context("reading before")?;
    let (_, after) = read_all(&dir.join("after"), &opts).context("reading after")?;
    let bb = before
        .bounds()
        .context("empty before")?
        .union(&after.bounds().context("empty after")?);
    let nx = ((bb.max[0] - bb.min[0]) / tile_m).ceil().max(1.0) as usize;
    let ny = ((bb.max[1] - bb.min[1]) / tile_m).ceil().max(1.0) as usize;
    let start = Instant::now();
    let mut tiles = Vec::new();
    let mut hist_rows = Vec::new();
    for iy in 0..ny {
        for ix in 0..nx {
            if only.is_some_and(|o| o != (ix, iy)) {
                continue;
            }
            let core_min = [
                bb.min[0] + ix as f64 * tile_m,
                bb.min[1] + iy as f64 * tile_m,
            ];
            let spec = TileSpec {
                core_min,
                core_max: [core_min[0] + tile_m, core_min[1] + tile_m],
                buffer_m,
            };
            match register_tile(&before, &after, &spec, &cfg) {
                Ok(tw) => {
                    println!(
                        "tile {ix},{iy}: before {} after {} loss {:.3} -> rigid {:.3} -> {:.3} rigid [{:.2},{:.2},{:.2}] {:.2} s",
                        tw.before_points, tw.after_points, tw.loss_initial, tw.loss_rigid, tw.loss_final,
                        tw.rigid_offset_m[0], tw.rigid_offset_m[1], tw.rigid_offset_m[2], tw.elapsed_s
                    );
                    for h in &tw.history {
                        hist_rows.push(format!(
                            "{ix},{iy},{},{:.6},{:.6}",
                            h.step, h.wall_s, h.loss
                        ));
                    }
                    tiles.push(tw);
                }
                Err(e) => println!("tile {ix},{iy}: skipped: {e:#}"),
            }
        }
    }
    let reg_s = start.elapsed().as_secs_f64();
    let field = WarpField::new(tiles);
    let mut moved = Cloud::default();
    for (p, id) in after.xyz.iter().zip(&after.point_id) {
        moved.push_xyz(field.apply(*p), *id);
    }
    let props = [
        PlyProperty::new("x", ScalarType::F64, PlySource::X),
        PlyProperty::new("y", ScalarType::F64, PlySource::Y),
        PlyProperty::new("z", ScalarType::F64, PlySource::Z),
        PlyProperty::new("point_id", ScalarType::U32, PlySource::PointId),
    ];
    write_ply(
        &out.join(citydiff::eval::REGISTERED_FILE),
        &moved,
        &props,
        &[],
    )?;
    std::fs::write(out.join("warp_field.json"), serde_json::to_vec(&field)?)?;
    if let Some(h) = history {
        let mut f = std::fs::File::create(&h)?;
        writeln!(f, "tile_x,tile_y,step,wall_s,loss")?;
        for r in hist_rows {
            writeln!(f, "{r}")?;
        }
    }
    let truth_csv = dir.join("truth").join("points_after.csv");
    if truth_csv.exists() {
        let truth = citydiff::eval::truth::EpochTruth::read_csv(&truth_csv)?;
        let reg = citydiff::eval::registration::position_errors(
            &out.join(citydiff::eval::REGISTERED_FILE),
            &truth,
        )?;
        let unreg = citydiff::eval::registration::position_errors(&dir.join("after"), &truth)?;
        // Per tile (core, non-ground) and near changed objects (changed points themselves).
        let mut worst_tile = (0.0f64, String::new());
        let (mut ch_se, mut ch_n) = (0.0f64, 0usize);
        for t in &field.tiles {
            let (mut se, mut n) = (0.0f64, 0usize);
            for (p, id) in after.xyz.iter().zip(&after.point_id) {
                let c = &t.tile;
                if p[0] < c.core_min[0]
                    || p[1] < c.core_min[1]
                    || p[0] >= c.core_max[0]
                    || p[1] >= c.core_max[1]
                {
                    continue;
                }
                let Some(i) = truth.index_of(*id) else {
                    continue;
                };
                if truth.ground[i] {
                    continue;
                }
                let q = field.apply(*p);
                let tr = truth.true_xyz[i];
                let e2 = (0..3).map(|d| (q[d] - tr[d]).powi(2)).sum::<f64>();
                se += e2;
                n += 1;
                if truth.changed[i] {
                    ch_se += e2;
                    ch_n += 1;
                }
            }
            let rms = (se / n.max(1) as f64).sqrt();
            if rms > worst_tile.0 {
                worst_tile = (
                    rms,
                    format!(
                        "core at {:.0},{:.0} ({n} points)",
                        t.tile.core_min[0], t.tile.core_min[1]
                    ),
                );
            }
        }
        println!(
            "worst tile RMS {:.3} m ({}); changed-object points RMS {:.3} m ({ch_n})",
            worst_tile.0,
            worst_tile.1,
            (ch_se / ch_n.max(1) as f64).sqrt()
        );
        println!(
            "non-ground after points {}: registered RMS {:.3} m max {:.3} m; unregistered RMS {:.3} m max {:.3} m",
            reg.points,
            reg.rms_m.unwrap_or(f64::NAN),
            reg.max_m.unwrap_or(f64::NAN),
            unreg.rms_m.unwrap_or(f64::NAN),
            unreg.max_m.unwrap_or(f64::NAN)
        );
    }
    println!(
        "{} tiles, {:?}, registration {:.2} s ({:.2} s per tile), total {:.2} s",
        field.tiles.len(),
        cfg.optimizer,
        reg_s,
        reg_s / field.tiles.len().max(1) as f64,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
