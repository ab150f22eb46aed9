//! Read-only memory maps of tile files and of ingest's spill files: the only `unsafe` code of
//! the library (the binary's `main` has one more, an allocator option; see ARCHITECTURE.md).
//!
//! [`crate::store::Store::tile`] maps a tile file here, then checks its header, size and
//! checksums before any column is viewed. Columns are viewed through `bytemuck`'s checked
//! casts, so no other code needs `unsafe`. Ingest's finalise pass maps windows of its spill
//! files here too ([`map_window`]); those carry no checksums.
#![allow(unsafe_code)]

use std::fs::File;
use std::path::Path;

use memmap2::Mmap;

/// Maps `file` (opened read-only from `path`) into memory, read-only.
///
/// # Contract
///
/// A mapped file that another process truncates or rewrites while the map lives can change
/// the mapped bytes under safe code, or end the process with `SIGBUS`. The store's files are
/// written once, into a temporary directory that is renamed into place, and never modified in
/// place by citydiff (a re-ingest with `--force` builds a new directory and replaces the old
/// one, whose files stay intact while mapped). Users must not edit store files by hand while
/// citydiff runs; this is the same contract as ripgrep's `--mmap`.
pub(crate) fn map_read_only(file: &File, path: &Path) -> std::io::Result<Mmap> {
    let len = file.metadata()?.len();
    if len == 0 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!("{} is empty", path.display()),
        ));
    }
    // SAFETY: the map is read-only (`Mmap`, not `MmapMut`), so citydiff never writes through
    // it, and store files are never modified in place (see the contract above): the bytes
    // stay valid and unchanged for the map's lifetime. The file is not empty (mapping zero
    // bytes is an error on some platforms). Every read of the bytes is bounds-checked by
    // slice indexing, and the header and checksums are verified before columns are viewed.
    unsafe { Mmap::map(file) }
}

/// Maps `len` bytes of `file` from `offset` (a multiple of the page size) read-only, with
/// the pages read in up front. Used by ingest's finalise pass to read spill files in windows
/// without copying them (the window's pages leave the process when the map is dropped, so
/// memory stays bounded by the window size).
///
/// # Contract
///
/// Spill files live in the temporary folder of one ingest, are written only by that ingest's
/// placer threads, and are complete (closed, no writer left) before the finalise pass maps
/// them; nothing truncates them while a window is mapped (each is deleted only after its
/// tile is written).
pub(crate) fn map_window(
    file: &File,
    path: &Path,
    offset: u64,
    len: usize,
) -> std::io::Result<Mmap> {
    if len == 0 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("empty window of {}", path.display()),
        ));
    }
    let end = offset.saturating_add(len as u64);
    if end > file.metadata()?.len() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!("{} is shorter than {end} bytes", path.display()),
        ));
    }
    // SAFETY: read-only map of a spill file that no one writes or truncates while it is mapped
    // (see the contract above); the window lies within the file (checked just above), so no
    // access can fault past its end. The bytes are only read through bounds-checked slices.
    unsafe {
        memmap2::MmapOptions::new()
            .offset(offset)
            .len(len)
            .populate()
            .map(file)
    }
}
