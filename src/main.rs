//! The `citydiff` binary: a thin shell over [`citydiff::cli`].

/// mimalloc instead of the system allocator: the stages allocate many short-lived neighbour
/// lists from several threads, where glibc's per-thread arenas kept freed memory resident (a
/// 3 km² detect peaked 1.5x above the sum of its stages) and spent more time. Built without
/// transparent huge pages (the crate's `no_thp` feature): every fresh 2 MiB page was zeroed on
/// first touch, a quarter of ingest's time (2 x 10M points: 2.19 -> 1.72 s; the bench detect's
/// ingest stage 2.5 -> 0.6 s, the whole run 39.4 -> 36.8 s, same outputs).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc 3's `mi_option_e` (include/mimalloc.h of the
/// libmimalloc-sys the lock file pins; the crate names no constant for it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
/// mimalloc 3's default purge delay, milliseconds (its src/options.c; the comment in its
/// mimalloc.h still says 10, v2's value): the option is only changed when it reads back as
/// this, so that a renumbered enum or another major version keeps its own defaults.
const MI_DEFAULT_PURGE_DELAY_MS: std::os::raw::c_long = 1000;

/// Freed memory goes back to the OS at once instead of after mimalloc's delay. With the
/// delay, pages freed by one stage's workers stayed resident into the next stage, so that
/// `detect`'s peak was the compare stage's retained pages plus stitch's working set and grew
/// with the city (synthetic cities, `--memory-budget 1GiB`, 2 threads: 0.35 km² 92-105 MiB,
/// 2.9 km² 124-132 MiB); purging at once: 56 and 64 MiB (49-54 and 58-61 with the smaller pose
/// and hull buffers of the same change), same outputs, for about 5% more time
/// (the bench district: 44-45 s -> 47-49 s, runs alternated; a 10 ms delay kept 70 MiB of the
/// large city). It makes churn dear: a loop that frees and takes back megabytes every
/// iteration has the kernel fault each page in again (the PointNet's training step spent 0.4 of
/// its time so until it reused its buffers). The environment still wins: mimalloc reads `MIMALLOC_PURGE_DELAY` (or its
/// old name `MIMALLOC_RESET_DELAY`, in any case) when the process loads.
fn purge_freed_memory_at_once() {
    let named = |k: &std::ffi::OsStr| {
        k.to_str().is_some_and(|k| {
            k.eq_ignore_ascii_case("MIMALLOC_PURGE_DELAY")
                || k.eq_ignore_ascii_case("MIMALLOC_RESET_DELAY")
        })
    };
    if std::env::vars_os().any(|(k, _)| named(&k)) {
        return;
    }
    // SAFETY: mi_option_get and mi_option_set touch only mimalloc's static option table, 15 is
    // inside mimalloc 3's option range (47 options), and they are called here before
    // `cli::run` starts any thread.
    unsafe {
        if libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) == MI_DEFAULT_PURGE_DELAY_MS {
            libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, 0);
        }
    }
}

fn main() -> std::process::ExitCode {
    purge_freed_memory_at_once();
    citydiff::cli::run()
}
