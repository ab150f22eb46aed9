//! Ingest throughput, points per second (both epochs), from binary PLY and from COLMAP binary
//! models, with a memory budget smaller than the staged data so that spilling is measured too.
//!
//! Size: `CITYDIFF_BENCH_POINTS` points per epoch (default 1,000,000; the issue's figures use
//! 10,000,000 or more, see `tools/ingest_bench.sh` for the peak-RSS run):
//!
//! ```text
//! CITYDIFF_BENCH_POINTS=10000000 cargo bench --bench ingest
//! ```

#[path = "support/ingest_gen.rs"]
mod ingest_gen;

use citydiff::store::{ingest, IngestOptions};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn n_points() -> usize {
    std::env::var("CITYDIFF_BENCH_POINTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000)
}

fn bench_ingest(c: &mut Criterion) {
    let n = n_points();
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name);
    ingest_gen::write_ply(&p("before.ply"), n, 1, 2000.0, [0.0; 3]);
    ingest_gen::write_ply(&p("after.ply"), n, 2, 2000.0, [1.0, -0.5, 0.0]);
    ingest_gen::write_colmap(&p("before-colmap"), n, 1, 2000.0, [0.0; 3]);
    ingest_gen::write_colmap(&p("after-colmap"), n, 2, 2000.0, [1.0, -0.5, 0.0]);
    let mut g = c.benchmark_group("ingest");
    g.sample_size(10);
    g.throughput(Throughput::Elements(2 * n as u64));
    for (name, b, a) in [
        ("ply_binary", "before.ply", "after.ply"),
        ("colmap_binary", "before-colmap", "after-colmap"),
    ] {
        let store = p(&format!("{name}.store"));
        let mut o = IngestOptions::new(&store);
        o.memory_budget_bytes = 256 << 20;
        o.force = true;
        // A pool a quarter of the staged bytes at the default size, so that spilling is on.
        o.staging_limit_bytes = Some((n as u64 * 2 * 36 / 4).clamp(1 << 20, 160 << 20));
        let (b, a) = (p(b), p(a));
        let r = ingest(&b, &a, &o, &|_| {}).unwrap();
        assert_eq!(r.epochs[0].core_points, n as u64);
        assert!(r.spilled_bytes > 0);
        g.bench_function(name, |bench| {
            bench.iter(|| ingest(&b, &a, &o, &|_| {}).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench_ingest);
criterion_main!(benches);
