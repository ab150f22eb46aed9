//! The `citydiff` binary: a thin shell over [`citydiff::cli`].

fn main() -> std::process::ExitCode {
    citydiff::cli::run()
}
