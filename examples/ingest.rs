//! A small driver of the tile store ingest for the bounded-memory run (the library's ingest
//! under the system allocator; `citydiff ingest` runs the same ingest under mimalloc):
//! `tools/ingest_bench.sh` generates its inputs with it and runs it, or with `CITYDIFF_BIN`
//! the command line, under `/usr/bin/time -v`.
//!
//! ```text
//! cargo run --release --example ingest -- gen ply OUT.ply N [SEED] [SHIFT_M]
//! cargo run --release --example ingest -- gen colmap OUT_DIR N [SEED] [SHIFT_M]
//! cargo run --release --example ingest -- run BEFORE AFTER STORE [--budget 256MiB] [--force]
//! ```

#[path = "../benches/support/ingest_gen.rs"]
mod ingest_gen;

use std::path::Path;

use citydiff::store::{ingest, inspect_store, parse_bytes, IngestOptions};

/// Side of the generated area, metres (2 km: about 200 tiles of 150 m).
const EXTENT_M: f64 = 2000.0;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    match a.as_slice() {
        ["gen", kind, out, n, rest @ ..] => {
            let n: usize = n.parse().expect("N");
            let seed: u64 = rest.first().map_or(1, |s| s.parse().expect("SEED"));
            let shift: f64 = rest.get(1).map_or(0.0, |s| s.parse().expect("SHIFT_M"));
            let shift = [shift, -shift / 2.0, 0.0];
            match *kind {
                "ply" => ingest_gen::write_ply(Path::new(out), n, seed, EXTENT_M, shift),
                "colmap" => ingest_gen::write_colmap(Path::new(out), n, seed, EXTENT_M, shift),
                k => panic!("unknown input kind {k}"),
            }
        }
        ["run", before, after, store, rest @ ..] => {
            let mut o = IngestOptions::new(Path::new(store));
            let mut it = rest.iter();
            while let Some(flag) = it.next() {
                match *flag {
                    "--budget" => {
                        o.memory_budget_bytes = parse_bytes(it.next().expect("size")).unwrap()
                    }
                    "--force" => o.force = true,
                    "--chunk-points" => {
                        o.chunk_points = it.next().expect("points").parse().expect("a number")
                    }
                    f => panic!("unknown flag {f}"),
                }
            }
            let t0 = std::time::Instant::now();
            let last = std::sync::Mutex::new(String::new());
            let timing = std::env::var_os("INGEST_TIMING").is_some();
            let progress = |p: &citydiff::store::IngestProgress| {
                if !timing {
                    return;
                }
                let phase = match p {
                    citydiff::store::IngestProgress::Reading { epoch, .. } => {
                        format!("reading {epoch}")
                    }
                    _ => "finalising".to_string(),
                };
                let mut l = last.lock().unwrap();
                if *l != phase {
                    eprintln!("{:8.3} s  {phase}", t0.elapsed().as_secs_f64());
                    *l = phase;
                }
            };
            match ingest(Path::new(before), Path::new(after), &o, &progress) {
                Ok(r) => {
                    if timing {
                        eprintln!("{:8.3} s  done", t0.elapsed().as_secs_f64());
                    }
                    print!("{r}");
                    let s = inspect_store(Path::new(store)).unwrap();
                    println!(
                        "verified {} tiles, {:.0} MiB",
                        s.tiles.len(),
                        s.store_bytes as f64 / 1048576.0
                    );
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    std::process::exit(2);
                }
            }
        }
        _ => {
            eprintln!("usage: ingest gen ply|colmap OUT N [SEED] [SHIFT_M] | run BEFORE AFTER STORE [--budget SIZE] [--chunk-points N] [--force]");
            std::process::exit(2);
        }
    }
}
