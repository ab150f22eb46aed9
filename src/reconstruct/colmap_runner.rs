//! Driving the `colmap` binary: finding it, running its subcommands headless, and reading
//! what it prints.
//!
//! Where it sits: the COLMAP step of [`super::reconstruct`], between the pose reading
//! ([`super::poses`], whose positions choose the image pairs) and the geo-registration of
//! the model COLMAP maps ([`super::georef`]).
//!
//! [`Colmap::locate`] finds the binary (an explicit path, `$CITYDIFF_COLMAP`, or `colmap` on
//! `PATH`) and checks that it runs, reading its version and whether it was built with CUDA.
//! [`Colmap::run`] runs one subcommand (`feature_extractor`, `matches_importer`, `mapper`)
//! with `QT_QPA_PLATFORM=offscreen`, so no display is needed; every line COLMAP prints goes
//! to the run's log ([`ColmapLog`]) and the lines that say how far it got become progress
//! messages ([`progress_message`]). A failing step becomes a [`ReconstructError`] with the
//! advice that fixes the common cases ([`diagnose`]).

use std::collections::VecDeque;
use std::ffi::OsString;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use super::ReconstructError;

/// How to get COLMAP, for messages.
pub const INSTALL_HINT: &str =
    "install the `colmap` package (Debian/Ubuntu: `apt-get install colmap`, \
as tools/install-colmap.sh does), or give the binary with --colmap or $CITYDIFF_COLMAP";
/// Environment variable naming the COLMAP binary.
pub const COLMAP_ENV: &str = "CITYDIFF_COLMAP";
/// Lines of COLMAP output kept for error messages.
const TAIL_LINES: usize = 40;
/// Longer output lines are cut (COLMAP's are short; this bounds memory).
const MAX_LINE_BYTES: usize = 4096;
/// The version check may take this long.
const VERSION_TIMEOUT: Duration = Duration::from_secs(60);

/// A COLMAP binary that was found and runs.
#[derive(Debug, Clone, PartialEq)]
pub struct Colmap {
    pub path: PathBuf,
    /// `"3.8"`, as COLMAP prints it.
    pub version: String,
    /// Whether this build has CUDA (SIFT on the GPU).
    pub cuda: bool,
}

impl Colmap {
    /// Finds COLMAP: `explicit`, else `$CITYDIFF_COLMAP`, else `colmap` on `PATH`; then runs
    /// `colmap help` to check it and read its version.
    pub fn locate(explicit: Option<&Path>) -> Result<Colmap, ReconstructError> {
        let (path, searched) = if let Some(p) = explicit {
            (
                Some(p.to_path_buf()).filter(|p| is_executable(p)),
                p.display().to_string(),
            )
        } else if let Some(p) = std::env::var_os(COLMAP_ENV).filter(|p| !p.is_empty()) {
            let p = PathBuf::from(p);
            (
                Some(p.clone()).filter(|p| is_executable(p)),
                format!("${COLMAP_ENV}={}", p.display()),
            )
        } else {
            (find_on_path("colmap"), "colmap on PATH".to_string())
        };
        let Some(path) = path else {
            return Err(ReconstructError::ColmapMissing {
                searched,
                hint: INSTALL_HINT,
            });
        };
        let out = run_captured(&path, &["help".into()], VERSION_TIMEOUT).map_err(|msg| {
            ReconstructError::ColmapUnusable {
                path: path.clone(),
                msg,
            }
        })?;
        let (version, cuda) =
            parse_version(&out).ok_or_else(|| ReconstructError::ColmapUnusable {
                path: path.clone(),
                msg: format!(
                    "`colmap help` did not print a COLMAP version (first line: {:?})",
                    out.lines().next().unwrap_or("")
                ),
            })?;
        Ok(Colmap {
            path,
            version,
            cuda,
        })
    }

    /// `(major, minor)` of the version, when it parses.
    pub fn version_number(&self) -> Option<(u32, u32)> {
        let mut it = self.version.split('.');
        let major = it.next()?.parse().ok()?;
        let minor = it.next().and_then(|s| s.parse().ok()).unwrap_or(0);
        Some((major, minor))
    }

    /// Runs `colmap <sub> <args>` headless, logging every line and reporting progress.
    /// A non-zero exit becomes [`ReconstructError::ColmapFailed`] (see [`diagnose`]);
    /// the caller inspects [`StepOutput`] for failures COLMAP exits 0 on.
    pub fn run(
        &self,
        sub: &str,
        args: &[String],
        log: &mut ColmapLog,
        progress: &mut dyn FnMut(&str),
    ) -> Result<StepOutput, ReconstructError> {
        let start = Instant::now();
        log.line(&format!(
            "$ {} {sub} {}",
            self.path.display(),
            args.join(" ")
        ));
        let mut child = Command::new(&self.path)
            .arg(sub)
            .args(args)
            .env("QT_QPA_PLATFORM", "offscreen")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| ReconstructError::Spawn {
                path: self.path.clone(),
                source,
            })?;
        let (tx, rx) = mpsc::sync_channel::<String>(1024);
        let mut readers = Vec::new();
        if let Some(out) = child.stdout.take() {
            readers.push(spawn_reader(out, tx.clone()));
        }
        if let Some(err) = child.stderr.take() {
            readers.push(spawn_reader(err, tx.clone()));
        }
        drop(tx);
        let mut out = StepOutput::default();
        for line in rx {
            log.line(&line);
            if let Some(msg) = progress_message(&line) {
                progress(&msg);
            }
            out.observe(&line);
        }
        for r in readers {
            let _ = r.join();
        }
        let status = child.wait().map_err(|source| ReconstructError::Spawn {
            path: self.path.clone(),
            source,
        })?;
        log.flush();
        out.elapsed_s = start.elapsed().as_secs_f64();
        out.status = Some(status);
        if !(status.success() || (sub == "mapper" && out.mapper_made_nothing())) {
            let (reason, advice) = diagnose(sub, &out.tail);
            return Err(ReconstructError::ColmapFailed {
                step: sub.to_string(),
                status: describe_status(status),
                reason,
                advice,
                log: log.path.clone(),
            });
        }
        Ok(out)
    }
}

/// What a COLMAP step printed that citydiff acts on.
#[derive(Debug, Clone, Default)]
pub struct StepOutput {
    /// The last lines printed.
    pub tail: VecDeque<String>,
    /// The mapper said "No good initial image pair found" at least once.
    pub no_initial_pair_seen: bool,
    /// The mapper initialised a model at least once.
    pub initialised: bool,
    /// Most images the mapper had registered in one model (from "Registering image #i (k)").
    pub max_registered: usize,
    /// The mapper said "failed to create sparse model".
    pub failed_to_create_model: bool,
    pub elapsed_s: f64,
    pub status: Option<ExitStatus>,
}

impl StepOutput {
    fn observe(&mut self, line: &str) {
        if self.tail.len() == TAIL_LINES {
            self.tail.pop_front();
        }
        self.tail.push_back(line.to_string());
        let t = line.trim();
        if t.contains("No good initial image pair found") {
            self.no_initial_pair_seen = true;
        }
        if t.starts_with("Initializing with image pair") {
            self.initialised = true;
        }
        if t.contains("failed to create sparse model") {
            self.failed_to_create_model = true;
        }
        if let Some((_, k)) = parse_registering(t) {
            self.max_registered = self.max_registered.max(k.saturating_sub(1));
        }
    }

    /// The mapper ran but kept no model (COLMAP 3.8 exits 1 for this).
    fn mapper_made_nothing(&self) -> bool {
        self.failed_to_create_model
    }
}

/// The log of all COLMAP output of one reconstruction (`colmap.log`).
pub struct ColmapLog {
    pub path: PathBuf,
    file: Option<BufWriter<File>>,
}

impl ColmapLog {
    /// Creates (truncates) the log file.
    pub fn create(path: &Path) -> Result<Self, crate::io::IoError> {
        let f = File::create(path).map_err(|source| crate::io::IoError::Write {
            path: path.into(),
            source,
        })?;
        Ok(ColmapLog {
            path: path.into(),
            file: Some(BufWriter::new(f)),
        })
    }

    /// Appends a line. A failing log write disables the log rather than the run.
    pub fn line(&mut self, s: &str) {
        if let Some(f) = &mut self.file {
            if writeln!(f, "{s}").is_err() {
                self.file = None;
            }
        }
    }

    fn flush(&mut self) {
        if let Some(f) = &mut self.file {
            let _ = f.flush();
        }
    }
}

impl Drop for ColmapLog {
    fn drop(&mut self) {
        self.flush();
    }
}

fn spawn_reader<R: Read + Send + 'static>(
    r: R,
    tx: mpsc::SyncSender<String>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let mut r = BufReader::new(r);
        let mut buf = Vec::new();
        loop {
            buf.clear();
            match r.read_until(b'\n', &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {
                    while buf.last().is_some_and(|b| *b == b'\n' || *b == b'\r') {
                        buf.pop();
                    }
                    buf.truncate(MAX_LINE_BYTES);
                    if tx.send(String::from_utf8_lossy(&buf).into_owned()).is_err() {
                        break;
                    }
                }
            }
        }
    })
}

/// Turns a line of COLMAP output into a progress message, for the lines that say how far a
/// step got: `Processed file [i/n]` (features), `Matching block [i/n]` / `Matching image
/// [i/n]` (matching), `Initializing with image pair`, `Registering image #id (k)` and
/// `No good initial image pair found` (mapping).
pub fn progress_message(line: &str) -> Option<String> {
    let t = line.trim();
    if let Some(rest) = t.strip_prefix("Processed file [") {
        let frac = rest.split(']').next()?;
        return Some(format!("features: image {frac}"));
    }
    for prefix in ["Matching block [", "Matching image ["] {
        if let Some(rest) = t.strip_prefix(prefix) {
            let frac = rest.split(']').next()?;
            return Some(format!("matching: block {frac}"));
        }
    }
    if let Some(rest) = t.strip_prefix("Initializing with image pair ") {
        return Some(format!("mapping: initial pair {rest}"));
    }
    if let Some((id, k)) = parse_registering(t) {
        return Some(format!(
            "mapping: registering image #{id} ({} registered so far)",
            k.saturating_sub(1)
        ));
    }
    if t.contains("No good initial image pair found") {
        return Some("mapping: no good initial image pair yet, relaxing".into());
    }
    None
}

/// `Registering image #id (k)` -> `(id, k)`.
fn parse_registering(t: &str) -> Option<(u32, usize)> {
    let rest = t.strip_prefix("Registering image #")?;
    let (id, rest) = rest.split_once(' ')?;
    let k = rest.trim().strip_prefix('(')?.strip_suffix(')')?;
    Some((id.parse().ok()?, k.parse().ok()?))
}

/// Why a step failed and what to do about it, from its last lines of output.
pub fn diagnose(step: &str, tail: &VecDeque<String>) -> (String, String) {
    let has = |pat: &str| tail.iter().any(|l| l.contains(pat));
    let last_error = tail
        .iter()
        .rev()
        .find(|l| {
            let t = l.trim_start();
            t.starts_with("ERROR")
                || t.starts_with('F') && t.contains("Check failed")
                || t.contains("error")
        })
        .or_else(|| tail.back())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "no output".into());
    let advice = if has("unrecognised option") || has("unrecognized option") {
        "this COLMAP does not know an option citydiff passes (citydiff is tested with COLMAP 3.8; \
         install that version, e.g. Debian's `colmap` package)"
    } else if has("qt.qpa") || has("could not connect to display") || has("xcb") {
        "COLMAP needs a Qt platform; citydiff sets QT_QPA_PLATFORM=offscreen, check that the \
         Qt offscreen plugin is installed (Debian: libqt5gui5)"
    } else if has("SiftGPU") || has("OpenGL") || has("CUDA") || has("cuda") {
        "GPU SIFT failed: run on the CPU (gpu off)"
    } else if has("bad_alloc") || has("Killed") || has("out of memory") {
        "COLMAP ran out of memory: lower max_image_size_px or max_num_features, or use fewer threads"
    } else if has("database is locked") {
        "another process holds the COLMAP database; wait for it or use another --out folder"
    } else if has("Failed to read image") || has("BITMAP_ERROR") || has("Failed to read") {
        "an image could not be read; check the image files (JPEG, PNG or TIFF)"
    } else if step == "mapper" {
        MAPPER_ADVICE
    } else {
        "see the COLMAP log for details"
    };
    (last_error, advice.to_string())
}

/// The advice for a mapper that found no initial pair or registered few images.
pub const MAPPER_ADVICE: &str =
    "fix the focal length (EXIF FocalLength with --sensor-width-mm, or \
--focal-length-px) so it is not refined; relax the initialisation (--init-min-tri-angle-deg 2, \
--init-min-num-inliers 30); match more pairs (raise --max-match-distance-m); a forward-moving \
street sequence that registers is the test fixture tests/fixtures/lund-images (PROVENANCE.md)";

fn describe_status(s: ExitStatus) -> String {
    match s.code() {
        Some(c) => format!("exit status {c}"),
        None => {
            #[cfg(unix)]
            {
                use std::os::unix::process::ExitStatusExt;
                if let Some(sig) = s.signal() {
                    return format!("killed by signal {sig}");
                }
            }
            "killed".into()
        }
    }
}

/// Reads `COLMAP 3.8 -- ... (Commit ... without CUDA)` -> `("3.8", false)`.
pub fn parse_version(help: &str) -> Option<(String, bool)> {
    let line = help
        .lines()
        .find(|l| l.trim_start().starts_with("COLMAP "))?;
    let v = line
        .trim_start()
        .strip_prefix("COLMAP ")?
        .split_whitespace()
        .next()?;
    if !v.starts_with(|c: char| c.is_ascii_digit()) {
        return None;
    }
    let cuda = help.contains("with CUDA") && !help.contains("without CUDA");
    Some((v.to_string(), cuda))
}

/// Runs a command and returns its stdout and stderr, or why it did not run.
fn run_captured(path: &Path, args: &[OsString], timeout: Duration) -> Result<String, String> {
    let mut child = Command::new(path)
        .args(args)
        .env("QT_QPA_PLATFORM", "offscreen")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot run it: {e}"))?;
    let (tx, rx) = mpsc::sync_channel::<String>(1024);
    let mut readers = Vec::new();
    if let Some(o) = child.stdout.take() {
        readers.push(spawn_reader(o, tx.clone()));
    }
    if let Some(e) = child.stderr.take() {
        readers.push(spawn_reader(e, tx.clone()));
    }
    drop(tx);
    let start = Instant::now();
    let mut text = String::new();
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(l) => {
                if text.len() < 1 << 20 {
                    text.push_str(&l);
                    text.push('\n');
                }
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("no answer within {} s", timeout.as_secs()));
        }
    }
    for r in readers {
        let _ = r.join();
    }
    let _ = child.wait();
    Ok(text)
}

fn find_on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| is_executable(p))
}

fn is_executable(p: &Path) -> bool {
    let Ok(meta) = std::fs::metadata(p) else {
        return false;
    };
    if !meta.is_file() {
        return false;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        meta.permissions().mode() & 0o111 != 0
    }
    #[cfg(not(unix))]
    {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_colmap_names_the_package() {
        let e = Colmap::locate(Some(Path::new("/nonexistent/colmap"))).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, ReconstructError::ColmapMissing { .. }));
        assert!(msg.contains("apt-get install colmap"), "{msg}");
        assert!(msg.contains("/nonexistent/colmap"), "{msg}");
    }

    #[test]
    fn a_binary_that_is_not_colmap_is_unusable() {
        // `true` runs and prints nothing.
        let Some(t) = find_on_path("true") else {
            return;
        };
        let e = Colmap::locate(Some(&t)).unwrap_err();
        assert!(matches!(e, ReconstructError::ColmapUnusable { .. }), "{e}");
    }

    #[test]
    fn version_lines() {
        let h = "COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo\n              (Commit Unknown on Unknown without CUDA)\n";
        assert_eq!(parse_version(h), Some(("3.8".into(), false)));
        let h = "COLMAP 3.9.1 -- Structure-from-Motion\n(Commit 0d9 on 2024-01-11 with CUDA)\n";
        assert_eq!(parse_version(h), Some(("3.9.1".into(), true)));
        assert_eq!(parse_version("usage: foo\n"), None);
    }

    #[test]
    fn progress_lines() {
        assert_eq!(
            progress_message("Processed file [3/29]").as_deref(),
            Some("features: image 3/29")
        );
        assert_eq!(
            progress_message("Matching block [1/2] in 5.1s").as_deref(),
            Some("matching: block 1/2")
        );
        assert_eq!(
            progress_message("Registering image #21 (3)").as_deref(),
            Some("mapping: registering image #21 (2 registered so far)")
        );
        assert_eq!(
            progress_message("Initializing with image pair #20 and #22").as_deref(),
            Some("mapping: initial pair #20 and #22")
        );
        assert!(progress_message("  => No good initial image pair found.").is_some());
        assert_eq!(progress_message("Bundle adjustment report"), None);
        let mut o = StepOutput::default();
        for l in [
            "  => No good initial image pair found.",
            "Registering image #4 (7)",
            "Registering image #5 (3)",
        ] {
            o.observe(l);
        }
        assert!(o.no_initial_pair_seen && !o.initialised);
        assert_eq!(o.max_registered, 6);
    }

    #[test]
    fn failures_get_advice() {
        let tail: VecDeque<String> = ["Loading database", "ERROR: unrecognised option '--Foo.bar'"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let (reason, advice) = diagnose("mapper", &tail);
        assert!(reason.contains("unrecognised option"));
        assert!(advice.contains("3.8"));
        let tail: VecDeque<String> = ["ERROR: failed to create sparse model"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let (_, advice) = diagnose("mapper", &tail);
        assert!(advice.contains("focal length") && advice.contains("init-min-tri-angle"));
    }
}
