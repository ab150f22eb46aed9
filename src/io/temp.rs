//! Temporary files beside outputs, and the removal of those a killed process left behind.
//!
//! Where it sits: every writer ([`super::write_atomic`], the streaming
//! [`super::ply::PlyWriter`]) fills `.NAME.tmp.HOST.PID.SEQ` beside its target and renames it
//! into place, so an output is complete or absent. A process killed mid-write (`kill -9`, the
//! OOM killer, a lost node) leaves its temporary behind; the run stages and ingest call
//! [`remove_leftovers`] on the folders they write when they start.
//!
//! A temporary is a leftover when
//! - this machine wrote it and its process is gone (Linux: no `/proc/PID`), or
//! - it has not been modified for [`LEFTOVER_AGE`]. Shards on other machines may share the
//!   folder, and their processes cannot be asked; a live writer modifies its temporary
//!   continuously, so only a dead one's grows that old.
//!
//! Two containers given the same host name and sharing a folder would defeat the first rule
//! (one could take the other's live temporary for a leftover); the other's rename then fails
//! with an error naming the file, nothing is written half.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, SystemTime};

/// How long a temporary of another machine (or of an unknown writer) must have gone
/// unmodified before it is taken for a leftover.
pub const LEFTOVER_AGE: Duration = Duration::from_secs(3600);

static SEQ: AtomicU64 = AtomicU64::new(0);

/// This machine's name as temporaries carry it: ASCII letters, digits, `-` and `_`, at most 64.
pub fn host_tag() -> &'static str {
    static HOST: OnceLock<String> = OnceLock::new();
    HOST.get_or_init(|| {
        let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .or_else(|| std::env::var("HOSTNAME").ok())
            .or_else(|| std::env::var("COMPUTERNAME").ok())
            .unwrap_or_default();
        let tag: String = raw
            .trim()
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .take(64)
            .collect();
        if tag.is_empty() {
            "host".into()
        } else {
            tag
        }
    })
}

/// A fresh temporary path beside `path`, for one write.
pub(crate) fn temp_path(path: &Path) -> PathBuf {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let seq = SEQ.fetch_add(1, Ordering::Relaxed);
    dir.join(format!(
        ".{name}.tmp.{}.{}.{seq}",
        host_tag(),
        std::process::id()
    ))
}

/// The writer of a temporary, from its name: `(Some(host), pid)`, or `(None, pid)` for the
/// older `.NAME.tmp.PID.SEQ`; `None` for a file that is not a temporary.
fn writer_of(file_name: &str) -> Option<(Option<&str>, u32)> {
    if !file_name.starts_with('.') {
        return None;
    }
    let mut parts = file_name.rsplitn(4, '.');
    let seq = parts.next()?;
    let pid = parts.next()?;
    let host = parts.next()?;
    let rest = parts.next()?;
    seq.parse::<u64>().ok()?;
    let pid: u32 = pid.parse().ok()?;
    if host == "tmp" && rest.len() > 1 {
        return Some((None, pid));
    }
    (rest.ends_with(".tmp") && rest.len() > ".tmp".len() + 1).then_some((Some(host), pid))
}

/// Whether process `pid` of this machine is gone; `None` where that cannot be known. A
/// zombie (killed, but not yet reaped by a parent, as in a container whose PID 1 does not
/// reap) writes nothing more, so it counts as gone: `/proc/PID/stat`'s state after the
/// command's closing parenthesis is `Z` (or `X`, dead).
pub(crate) fn process_gone(pid: u32) -> Option<bool> {
    if !Path::new("/proc/self").exists() {
        return None;
    }
    let dir = Path::new("/proc").join(pid.to_string());
    if !dir.exists() {
        return Some(true);
    }
    let stat = match std::fs::read(dir.join("stat")) {
        Ok(stat) => stat,
        // Reaped between the two looks.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Some(true),
        Err(_) => return Some(false),
    };
    let state = stat
        .iter()
        .rposition(|&b| b == b')')
        .and_then(|close| stat.get(close + 2));
    Some(matches!(state, Some(b'Z' | b'X')))
}

/// Whether a writer named by `host` and `pid` is a process of this machine that is gone
/// (never this process): its temporaries are leftovers at once. Ingest's temporary folders
/// use the same rule.
pub(crate) fn dead_writer_here(host: &str, pid: u32) -> bool {
    host == host_tag() && pid != std::process::id() && process_gone(pid) == Some(true)
}

/// Whether the file `file_name`, last modified at `modified`, is a temporary left by a
/// killed writer (see the module docs).
pub fn is_leftover(file_name: &str, modified: Option<SystemTime>) -> bool {
    let Some((host, pid)) = writer_of(file_name) else {
        return false;
    };
    if host == Some(host_tag()) && pid == std::process::id() {
        return false;
    }
    if host.is_some_and(|h| dead_writer_here(h, pid)) {
        return true;
    }
    modified
        .and_then(|m| m.elapsed().ok())
        .is_some_and(|age| age >= LEFTOVER_AGE)
}

/// Removes the leftover temporaries directly in `dir` (not in its subfolders); returns the
/// paths removed, sorted. A folder that cannot be read, or a file that cannot be removed, is
/// passed over: the leftovers only take space.
pub fn remove_leftovers(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name();
        // The name first: a folder of tile results is mostly not temporaries, and those
        // need no stat.
        let Some(name) = name.to_str().filter(|n| writer_of(n).is_some()) else {
            continue;
        };
        let Ok(meta) = e.metadata() else { continue };
        if meta.is_file()
            && is_leftover(name, meta.modified().ok())
            && std::fs::remove_file(e.path()).is_ok()
        {
            removed.push(e.path());
        }
    }
    removed.sort();
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_of_temporaries() {
        let p = temp_path(Path::new("out/tiles/tile_1_2.ply"));
        let name = p.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with(".tile_1_2.ply.tmp."), "{name}");
        assert_eq!(
            writer_of(name),
            Some((Some(host_tag()), std::process::id()))
        );
        assert_eq!(
            writer_of(".changes.las.tmp.node-7.4242.3"),
            Some((Some("node-7"), 4242))
        );
        assert_eq!(writer_of(".a.json.tmp.4242.3"), Some((None, 4242)));
        for not in [
            "tile_1_2.ply",
            ".hidden",
            ".a.tmp.x.y",
            ".tmp.h.1.2",
            "a.json.tmp.h.1.2",
        ] {
            assert_eq!(writer_of(not), None, "{not}");
        }
    }

    #[test]
    fn leftovers_are_dead_writers_or_old_files() {
        let now = Some(SystemTime::now());
        let old = SystemTime::now().checked_sub(LEFTOVER_AGE + Duration::from_secs(5));
        let me = std::process::id();
        let host = host_tag();
        // Our own live temporaries never.
        assert!(!is_leftover(&format!(".a.ply.tmp.{host}.{me}.0"), old));
        // Another machine's: only once old.
        assert!(!is_leftover(".a.ply.tmp.other-node.1.0", now));
        assert!(is_leftover(".a.ply.tmp.other-node.1.0", old));
        // Not a temporary at all, however old.
        assert!(!is_leftover("a.ply", old));
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_dead_writer_of_this_machine_is_known_at_once() {
        let now = Some(SystemTime::now());
        let me = std::process::id();
        let host = host_tag();
        if process_gone(me) == Some(false) {
            // A process of this machine that is gone (pids stay below 2^22 on Linux).
            let dead = u32::MAX - 7;
            assert_eq!(process_gone(dead), Some(true));
            assert!(is_leftover(&format!(".a.ply.tmp.{host}.{dead}.0"), now));
            // One that lives (pid 1, or this process's parent).
            let alive = std::os::unix::process::parent_id();
            assert!(!is_leftover(&format!(".a.ply.tmp.{host}.{alive}.0"), now));
            // A zombie: a child that has exited and is not yet reaped.
            let mut child = std::process::Command::new("true").spawn().unwrap();
            let zombie = child.id();
            let start = std::time::Instant::now();
            while process_gone(zombie) != Some(true) && start.elapsed().as_secs() < 20 {
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            assert!(Path::new("/proc").join(zombie.to_string()).exists());
            assert_eq!(process_gone(zombie), Some(true));
            assert!(is_leftover(&format!(".a.ply.tmp.{host}.{zombie}.0"), now));
            child.wait().unwrap();
        }
    }
}
