//! Each epoch's COLMAP tracks in the store: which images saw each point.
//!
//! Sits beside the tile files. Ingest writes, for a COLMAP epoch when the comparison's
//! free-space check is on, `<epoch>/tracks.cdk`: every point's track image ids
//! (`IMAGE_ID`s, one per track element), point after point in input order. A tile point
//! finds its own through two columns of its tile: `track_offset` (where its ids start, in
//! ids) and `track_len` (how many). The comparison turns them into camera-to-point rays of
//! the other traversal, its evidence of free space
//! ([`crate::compare::visibility::free_space_hits`]).
//!
//! The file is written by a second streaming pass over the model's `points3D` after the
//! points were placed ([`write_tracks`]); the pass checks that it met the same points in the
//! same order (count, ids and track lengths, through a running digest), so offsets and ids
//! cannot drift apart. Memory: one chunk of ids at a time when writing, a read-only map when
//! reading.
//!
//! # File layout (little endian)
//!
//! | bytes | field |
//! |---|---|
//! | 0..8 | magic `CDIFTRKS` |
//! | 8..12 | format version, `u32` ([`super::format::FORMAT_VERSION`]) |
//! | 12..16 | zero |
//! | 16..24 | id count `n`, `u64` |
//! | 24.. | `n` image ids, `u32` each |
//!
//! The manifest records the file's size and XXH3-64 checksum ([`super::FileEntry`]); the
//! checksum is verified the first time a store reads the file.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use memmap2::Mmap;
use xxhash_rust::xxh3::Xxh3;

use super::format::{self, FORMAT_VERSION};
use super::StoreError;
use crate::cloud::Cloud;
use crate::io::colmap::ColmapPointReader;
use crate::io::PointReader;

/// Magic bytes at the start of a track file.
pub const TRACKS_MAGIC: &[u8; 8] = b"CDIFTRKS";
/// Name of an epoch's track file inside its folder.
pub const TRACKS_FILE: &str = "tracks.cdk";
/// Bytes of the header.
const HEAD_LEN: usize = 24;

/// What the point pass saw, to be met again by the track pass: points, track elements and a
/// digest of every point's id and track length, in order.
#[derive(Debug, Clone, Default)]
pub struct TrackTally {
    pub points: u64,
    pub ids: u64,
    digest: Xxh3Digest,
}

#[derive(Clone, Default)]
struct Xxh3Digest(Xxh3);

impl std::fmt::Debug for Xxh3Digest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:016x}", self.0.digest())
    }
}

impl TrackTally {
    /// Adds a chunk's points (`point_id` and `track_len` columns), writing each point's
    /// offset (in ids) into `offsets`.
    pub fn add(&mut self, point_id: &[u64], track_len: &[u32], offsets: &mut Vec<u64>) {
        offsets.clear();
        offsets.reserve(point_id.len());
        for (&id, &len) in point_id.iter().zip(track_len) {
            offsets.push(self.ids);
            self.ids += u64::from(len);
            let mut rec = [0u8; 12];
            rec[..8].copy_from_slice(&id.to_le_bytes());
            rec[8..].copy_from_slice(&len.to_le_bytes());
            self.digest.0.update(&rec);
        }
        self.points += point_id.len() as u64;
    }

    fn same_as(&self, other: &TrackTally) -> bool {
        self.points == other.points
            && self.ids == other.ids
            && self.digest.0.digest() == other.digest.0.digest()
    }
}

/// Writes the track file of `epoch`'s COLMAP model `model` to `path`, streaming its points
/// again; `seen` is the tally of the point pass. Returns the file's size and XXH3-64 checksum.
pub fn write_tracks(
    epoch: super::Epoch,
    model: &Path,
    path: &Path,
    seen: &TrackTally,
    chunk_points: usize,
) -> Result<(u64, u64), StoreError> {
    let werr = |e| StoreError::io("write the track file", path, e);
    let input = |source| StoreError::Input { epoch, source };
    let mut reader = ColmapPointReader::open(model).map_err(input)?;
    let file = File::create(path).map_err(werr)?;
    let mut out = BufWriter::with_capacity(1 << 20, file);
    let mut hash = Xxh3::new();
    let mut head = [0u8; HEAD_LEN];
    head[..8].copy_from_slice(TRACKS_MAGIC);
    head[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    head[16..24].copy_from_slice(&seen.ids.to_le_bytes());
    out.write_all(&head).map_err(werr)?;
    hash.update(&head);
    let mut cloud = Cloud::default();
    let mut ids: Vec<u32> = Vec::new();
    let mut offsets = Vec::new();
    let mut again = TrackTally::default();
    let mut bytes: Vec<u8> = Vec::new();
    loop {
        ids.clear();
        let n = reader
            .read_chunk_with_tracks(&mut cloud, &mut ids, chunk_points.max(1))
            .map_err(input)?;
        if n == 0 {
            break;
        }
        let lens = cloud.track_len.as_deref().unwrap_or(&[]);
        again.add(&cloud.point_id, lens, &mut offsets);
        bytes.clear();
        bytes.extend(ids.iter().flat_map(|v| v.to_le_bytes()));
        out.write_all(&bytes).map_err(werr)?;
        hash.update(&bytes);
    }
    if !again.same_as(seen) {
        return Err(StoreError::io(
            "write the track file",
            path,
            std::io::Error::other(format!(
                "the model {} changed while it was read: {} points with {} track elements, then {} with {}",
                reader.info().path.display(),
                seen.points,
                seen.ids,
                again.points,
                again.ids
            )),
        ));
    }
    out.flush().map_err(werr)?;
    let size = HEAD_LEN as u64 + 4 * seen.ids;
    Ok((size, hash.digest()))
}

/// An epoch's track file, mapped read-only and verified.
#[derive(Debug)]
pub struct TrackFile {
    map: Mmap,
    count: u64,
}

impl TrackFile {
    /// Maps `path` and checks its magic, version, size (`byte_size`) and checksum; the
    /// message says what is wrong.
    pub fn open(path: &Path, byte_size: u64, checksum: &str) -> Result<TrackFile, String> {
        let file = File::open(path).map_err(|e| format!("cannot open it ({e})"))?;
        let map =
            super::mmap::map_read_only(&file, path).map_err(|e| format!("cannot map it ({e})"))?;
        if map.len() as u64 != byte_size {
            return Err(format!(
                "{} bytes, the manifest records {byte_size}",
                map.len()
            ));
        }
        let head = map
            .get(..HEAD_LEN)
            .ok_or("shorter than its header (truncated)")?;
        if &head[..8] != TRACKS_MAGIC {
            return Err("bad magic (not a citydiff track file)".into());
        }
        let version = format::le_u32(head, 8);
        if version != FORMAT_VERSION {
            return Err(format!(
                "track file version {version}, this citydiff reads version {FORMAT_VERSION}"
            ));
        }
        let count = format::le_u64(head, 16);
        if count
            .checked_mul(4)
            .and_then(|b| b.checked_add(HEAD_LEN as u64))
            != Some(byte_size)
        {
            return Err(format!(
                "it announces {count} ids, which do not fill its {byte_size} bytes"
            ));
        }
        let sum = format::checksum_text(xxhash_rust::xxh3::xxh3_64(&map));
        if sum != checksum {
            return Err(format!("checksum {sum}, the manifest records {checksum}"));
        }
        Ok(TrackFile { map, count })
    }

    /// The image ids of a track of `len` elements starting at `offset`; `None` when it
    /// lies outside the file.
    pub fn track(&self, offset: u64, len: u32) -> Option<&[u32]> {
        let end = offset.checked_add(u64::from(len))?;
        if end > self.count {
            return None;
        }
        let all: &[u32] = bytemuck::try_cast_slice(&self.map[HEAD_LEN..]).ok()?;
        all.get(usize::try_from(offset).ok()?..usize::try_from(end).ok()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tally_gives_offsets_and_notices_changes() {
        let mut t = TrackTally::default();
        let mut off = Vec::new();
        t.add(&[5, 9, 2], &[3, 0, 4], &mut off);
        assert_eq!(off, vec![0, 3, 3]);
        t.add(&[7], &[2], &mut off);
        assert_eq!(off, vec![7]);
        assert_eq!((t.points, t.ids), (4, 9));
        let mut u = TrackTally::default();
        u.add(&[5, 9, 2, 7], &[3, 0, 4, 2], &mut off);
        assert!(t.same_as(&u));
        let mut w = TrackTally::default();
        w.add(&[5, 9, 2, 8], &[3, 0, 4, 2], &mut off);
        assert!(!t.same_as(&w), "a different point id");
    }
}
