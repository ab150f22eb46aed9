//! Measures the change detection on a synthetic city with the ORACLE registration.
//!
//! Loads `DIR/before` and `DIR/after` (COLMAP models written by `citydiff synth`), warps the
//! after points to their `true_*` positions from `DIR/truth/points_after.csv` and the after
//! cameras by the inverse of `DIR/truth/drift.json`, runs [`compare_clouds`] on the whole
//! city, writes `OUT/changes.ply` for `citydiff eval --truth DIR --result OUT`, and prints
//! the stage counts, the ground precision and recall against truth and the timings.
//!
//! ```text
//! cargo run --release --example compare_synth -- DIR OUT [compare.KEY=VALUE ...]
//! ```

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use citydiff::cloud::{Cloud, Schema};
use citydiff::compare::{compare_clouds, warp_views, CompareResult, Tracks, Traversal, View};
use citydiff::config::Config;
use citydiff::eval::truth::EpochTruth;
use citydiff::sfm::SfmModel;
use citydiff::synth::drift::DriftField;

/// A model as the comparison's inputs: points, views and tracks (indices into the views).
fn to_traversal_parts(model: &SfmModel) -> (Cloud, Vec<View>, Tracks) {
    let mut index: HashMap<u32, u32> = HashMap::new();
    let mut views = Vec::with_capacity(model.images.len());
    for (id, img) in &model.images {
        if let Some(cam) = model.cameras.get(&img.camera_id) {
            index.insert(*id, views.len() as u32);
            views.push(View {
                camera: cam.clone(),
                pose: img.pose,
            });
        }
    }
    let schema = Schema {
        track_len: true,
        ..Schema::default()
    };
    let mut cloud = Cloud::with_schema(&schema, model.points.len());
    let mut tracks = Tracks::default();
    for p in &model.points {
        cloud.push_xyz(p.xyz, p.id);
        if let Some(tl) = cloud.track_len.as_mut() {
            tl.push(p.track.len() as u32);
        }
        tracks.push(
            p.track
                .iter()
                .filter_map(|e| index.get(&e.image_id).copied()),
        );
    }
    (cloud, views, tracks)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: compare_synth SYNTH_DIR OUT_DIR [compare.KEY=VALUE ...]");
        std::process::exit(2);
    }
    let dir = PathBuf::from(&args[0]);
    let out = PathBuf::from(&args[1]);
    let mut toml = String::from("[compare]\n");
    for kv in &args[2..] {
        let kv = kv.strip_prefix("compare.").unwrap_or(kv);
        toml.push_str(kv);
        toml.push('\n');
    }
    let cfg = Config::from_toml_str(&toml, "command line")?.compare;

    let t0 = Instant::now();
    let before_model = citydiff::io::colmap::read_model(&dir.join("before"))?;
    let after_model = citydiff::io::colmap::read_model(&dir.join("after"))?;
    let (before, views_b, tracks_b) = to_traversal_parts(&before_model);
    let (mut after, views_a, tracks_a) = to_traversal_parts(&after_model);
    let truth_b = EpochTruth::read_csv(&dir.join("truth/points_before.csv"))?;
    let truth_a = EpochTruth::read_csv(&dir.join("truth/points_after.csv"))?;
    for (p, id) in after.xyz.iter_mut().zip(&after.point_id) {
        let i = truth_a
            .index_of(*id)
            .ok_or("after point without a truth row")?;
        *p = truth_a.true_xyz[i];
    }
    let drift = DriftField::load(&dir.join("truth/drift.json"))?;
    let views_a = warp_views(&views_a, &|c| drift.undo(c));
    let t_load = t0.elapsed().as_secs_f64();

    let t1 = Instant::now();
    let b = Traversal {
        cloud: &before,
        views: &views_b,
        tracks: Some(&tracks_b),
        core: None,
        far_occluders: None,
        stable: Default::default(),
    };
    let a = Traversal {
        cloud: &after,
        views: &views_a,
        tracks: Some(&tracks_a),
        core: None,
        far_occluders: None,
        stable: Default::default(),
    };
    let res = compare_clouds(&b, &a, &cfg)?;
    let t_cmp = t1.elapsed().as_secs_f64();
    let n = before.len() + after.len();
    std::fs::create_dir_all(&out)?;
    let set = res.to_change_set(&before, &after);
    citydiff::eval::write_changes_ply(&out.join("changes.ply"), &set)?;
    println!(
        "loaded in {t_load:.2} s; compared {n} points in {t_cmp:.2} s ({:.2} M points/s, {} threads)",
        n as f64 / t_cmp / 1e6,
        rayon::current_num_threads()
    );
    report(&res, &before, &after, &truth_b, &truth_a);
    for w in &res.warnings {
        println!("warning: {w}");
    }
    Ok(())
}

fn report(res: &CompareResult, before: &Cloud, after: &Cloud, tb: &EpochTruth, ta: &EpochTruth) {
    let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
    for (r, cloud, t) in [(&res.before, before, tb), (&res.after, after, ta)] {
        println!("{:?}", r.counts);
        for (g, id) in r.ground.iter().zip(&cloud.point_id) {
            let truth = t.index_of(*id).is_some_and(|i| t.ground[i]);
            match (truth, *g) {
                (true, true) => tp += 1,
                (false, true) => fp += 1,
                (true, false) => fn_ += 1,
                _ => {}
            }
        }
    }
    for (name, r, cloud, t) in [
        ("before", &res.before, before, tb),
        ("after", &res.after, after, ta),
    ] {
        let mut by: std::collections::BTreeMap<String, [u64; 12]> = Default::default();
        for i in 0..cloud.len() {
            let Some(ti) = t.index_of(cloud.point_id[i]) else {
                continue;
            };
            let e = by.entry(format!("{:?}", t.kind[ti])).or_default();
            e[0] += 1;
            e[1] += u64::from(t.changed[ti]);
            e[2] += u64::from(r.ground[i]);
            e[3] += u64::from(r.stable[i]);
            e[4] += u64::from(r.label[i].is_some());
            e[5] += u64::from(r.label[i].is_some() && t.changed[ti]);
            if t.changed[ti] {
                e[6 + r.stage[i].min(5) as usize] += 1;
            }
        }
        for (k, v) in by {
            println!("{name} {k:10} points {:6} changed {:6} ground {:6} stable {:6} labelled {:6} correct {:6} changed-by-stage {:?}", v[0], v[1], v[2], v[3], v[4], v[5], &v[6..]);
        }
    }
    println!(
        "ground: precision {:.4} recall {:.4}",
        tp as f64 / (tp + fp).max(1) as f64,
        tp as f64 / (tp + fn_).max(1) as f64
    );
}
