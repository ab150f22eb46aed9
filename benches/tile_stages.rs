//! Per-tile stage speed: registration (each optimiser but the PointNet, whose half a minute per tile
//! are measured by `examples/register_synth.rs`), the registered warp moving the after points
//! (`warp_field_apply`, in after points per second) and comparison of the
//! most populated tile of a synthetic city, points per second (both epochs, buffer included).
//!
//! The city: `citydiff synth` defaults (2 x 2 blocks, seed 1) times `CITYDIFF_BENCH_DENSITY`
//! (default 1; 10 gives the end-to-end benchmark's density), ingested into 150 m tiles.
//!
//! ```text
//! CITYDIFF_BENCH_DENSITY=10 cargo bench --bench tile_stages
//! ```

use citydiff::compare::{compare_clouds, Traversal};
use citydiff::config::{Config, Optimizer};
use citydiff::pipeline::{tile_spec, tile_tracks, tile_views_with_ids};
use citydiff::register::{register_tile, WarpField};
use citydiff::store::{ingest, Epoch, IngestOptions, Store};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn bench_tiles(c: &mut Criterion) {
    let density: f64 = std::env::var("CITYDIFF_BENCH_DENSITY")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    let dir = tempfile::tempdir().unwrap();
    let city = dir.path().join("city");
    let params = citydiff::synth::SynthParams {
        density,
        ..Default::default()
    };
    citydiff::synth::generate(&params, &city, &mut |_| {}).unwrap();
    let store_dir = dir.path().join("store");
    let opts = IngestOptions::new(&store_dir);
    ingest(&city.join("before"), &city.join("after"), &opts, &|_| {}).unwrap();
    let store = Store::open(&store_dir).unwrap();
    let id = *store
        .tiles()
        .iter()
        .filter(|&&t| store.tile_entry(Epoch::After, t).is_some())
        .max_by_key(|&&t| store.tile(Epoch::Before, t).map(|v| v.len()).unwrap_or(0))
        .unwrap();
    let before = store.tile(Epoch::Before, id).unwrap().to_cloud();
    let after = store.tile(Epoch::After, id).unwrap().to_cloud();
    let n = (before.len() + after.len()) as u64;
    let spec = tile_spec(&store, id);

    let mut g = c.benchmark_group("tile");
    g.sample_size(10);
    g.throughput(Throughput::Elements(n));
    let cfg = Config::default();
    for (name, opt) in [
        ("register_fast", Optimizer::Fast),
        ("register_none", Optimizer::None),
    ] {
        let mut rc = cfg.register.clone();
        rc.optimizer = opt;
        g.bench_function(name, |b| {
            b.iter(|| register_tile(&before, &after, &spec, &rc).unwrap())
        });
    }
    let mut rc = cfg.register.clone();
    rc.optimizer = Optimizer::Direct;
    rc.steps = 100;
    g.bench_function("register_direct_100_steps", |b| {
        b.iter(|| register_tile(&before, &after, &spec, &rc).unwrap())
    });
    // The tile's warp (fast solver) as a field, over the after points: the per-point cost
    // of moving a cloud (compare's after tile and ring, stitch's after_registered.ply).
    let mut fc = cfg.register.clone();
    fc.optimizer = Optimizer::Fast;
    let field = WarpField::new(vec![register_tile(&before, &after, &spec, &fc).unwrap()]);
    g.throughput(Throughput::Elements(after.len() as u64));
    g.bench_function("warp_field_apply", |b| {
        b.iter(|| {
            let mut xyz = after.xyz.clone();
            field.apply_all(&mut xyz);
            xyz
        })
    });
    g.throughput(Throughput::Elements(n));
    let core_b: Vec<bool> = {
        let v = store.tile(Epoch::Before, id).unwrap();
        (0..v.len()).map(|i| v.membership_of(i).is_core()).collect()
    };
    let core_a: Vec<bool> = {
        let v = store.tile(Epoch::After, id).unwrap();
        (0..v.len()).map(|i| v.membership_of(i).is_core()).collect()
    };
    // Cameras and tracks as detect gives them (the after cameras unmoved: the bench has no
    // warp), so the free-space check runs as in detect.
    let (vb, ids_b) = tile_views_with_ids(&store, Epoch::Before, id).unwrap();
    let (va, ids_a) = tile_views_with_ids(&store, Epoch::After, id).unwrap();
    let tracks_b = tile_tracks(&before, &ids_b);
    let tracks_a = tile_tracks(&after, &ids_a);
    g.bench_function("compare", |b| {
        b.iter(|| {
            let tb = Traversal {
                cloud: &before,
                views: &vb,
                tracks: tracks_b.as_ref(),
                core: Some(&core_b),
                far_occluders: None,
                stable: Default::default(),
            };
            let ta = Traversal {
                cloud: &after,
                views: &va,
                tracks: tracks_a.as_ref(),
                core: Some(&core_a),
                far_occluders: None,
                stable: Default::default(),
            };
            compare_clouds(&tb, &ta, &cfg.compare).unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench_tiles);
criterion_main!(benches);
