//! The `citydiff` binary: a thin shell over [`citydiff::cli`].

/// mimalloc instead of the system allocator: the stages allocate many short-lived neighbour
/// lists from several threads, where glibc's per-thread arenas kept freed memory resident (a
/// 3 km² detect peaked 1.5x above the sum of its stages) and spent more time.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    citydiff::cli::run()
}
