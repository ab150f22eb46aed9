//! The `citydiff` binary: a thin shell over [`citydiff::cli`].

/// mimalloc instead of the system allocator: the stages allocate many short-lived neighbour
/// lists from several threads, where glibc's per-thread arenas kept freed memory resident (a
/// 3 km² detect peaked 1.5x above the sum of its stages) and spent more time. Built without
/// transparent huge pages (the crate's `no_thp` feature): every fresh 2 MiB page was zeroed on
/// first touch, a quarter of ingest's time (2 x 10M points: 2.19 -> 1.72 s; the bench detect's
/// ingest stage 2.5 -> 0.6 s, the whole run 39.4 -> 36.8 s, same outputs).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    citydiff::cli::run()
}
