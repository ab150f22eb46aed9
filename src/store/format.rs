//! The tile file layout: a fixed 320-byte header, then one column after another.
//!
//! Written by [`mod@crate::store::ingest`] (finalise pass), read by [`crate::store::TileView`]
//! through a read-only memory map. Everything is little-endian; columns start at multiples of
//! 8 bytes, so a mapped column can be viewed as `&[u64]`, `&[[f32; 3]]`, ... without copying.
//!
//! | bytes | field |
//! |---|---|
//! | 0..8 | magic `CDIFTILE` |
//! | 8..12 | format version, `u32` ([`FORMAT_VERSION`]) |
//! | 12..16 | header length, `u32` (320) |
//! | 16 | epoch, 0 before, 1 after |
//! | 17 | optional columns present, bit 0 colour, 1 track length, 2 intensity, 3 class, 4 track images |
//! | 18..20 | reserved, 0 |
//! | 20..28 | tile index `ix`, `iy`, `i32` each |
//! | 28..32 | reserved, 0 |
//! | 32..40 | point count `n`, `u64` |
//! | 40..48 | core point count, `u64` (core points come first, then buffer points) |
//! | 48..72 | origin x, y, z, `f64` each (positions are `f32` offsets from it) |
//! | 72..200 | eight column slots, (offset `u64`, byte length `u64`), in the order below |
//! | 200..264 | eight column digests, `u64` each (see below) |
//! | 264..312 | reserved, 0 |
//! | 312..320 | header checksum: XXH3-64 of bytes 0..312 |
//!
//! Columns, in file order: positions `[f32; 3]` (12 bytes a point), point id `u64`,
//! membership `u8` ([`crate::tiling::Membership::code`]), colour `[u8; 3]`, track length `u32`,
//! intensity `u16`, classification `u8`, track images `[u32; 4]` (up to four `IMAGE_ID`s of
//! the point's COLMAP track, spread over it, [`crate::cloud::NO_IMAGE`] in the unused places:
//! see [`crate::cloud::track_sample`]). An absent optional column has length 0 and digest 0.
//! The file ends at the end of the last column.
//!
//! A column's digest is the XXH3-64 of the 16 bytes `xxh3(core part) ‖ xxh3(buffer part)`
//! (each little-endian), so that the writer can hash both parts while streaming them to their
//! places. The header checksum covers the digests, so it stands for the whole file: it is the
//! checksum the manifest records.

use xxhash_rust::xxh3::xxh3_64;

#[cfg(not(target_endian = "little"))]
compile_error!(
    "the tile store maps little-endian columns directly; big-endian targets are not supported"
);

/// Magic bytes at the start of every tile file.
pub const MAGIC: &[u8; 8] = b"CDIFTILE";
/// Version of the tile file layout and of the manifest.
pub const FORMAT_VERSION: u32 = 3;
/// Bytes of the header.
pub const HEADER_LEN: usize = 320;
/// Number of column slots.
pub const COLUMNS: usize = 8;
/// Where the column digests start in the header.
const DIGESTS_AT: usize = 72 + 16 * COLUMNS;
/// Where the header checksum sits (the last 8 bytes).
const CHECKSUM_AT: usize = HEADER_LEN - 8;
/// Alignment of every column's start, bytes.
pub const COLUMN_ALIGN: u64 = 8;

/// The columns of a tile file, in file order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Column {
    Position = 0,
    PointId = 1,
    Membership = 2,
    Color = 3,
    TrackLen = 4,
    Intensity = 5,
    Classification = 6,
    TrackImages = 7,
}

impl Column {
    pub const ALL: [Column; COLUMNS] = [
        Column::Position,
        Column::PointId,
        Column::Membership,
        Column::Color,
        Column::TrackLen,
        Column::Intensity,
        Column::Classification,
        Column::TrackImages,
    ];

    /// Bytes per point.
    pub fn width(self) -> u64 {
        match self {
            Column::Position => 12,
            Column::PointId => 8,
            Column::Membership => 1,
            Column::Color => 3,
            Column::TrackLen => 4,
            Column::Intensity => 2,
            Column::Classification => 1,
            Column::TrackImages => 4 * crate::cloud::TRACK_SAMPLE as u64,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Column::Position => "positions",
            Column::PointId => "point_id",
            Column::Membership => "membership",
            Column::Color => "color",
            Column::TrackLen => "track_len",
            Column::Intensity => "intensity",
            Column::Classification => "classification",
            Column::TrackImages => "track_images",
        }
    }

    /// The flag bit of an optional column (`None` for the three columns always present).
    fn flag(self) -> Option<u8> {
        match self {
            Column::Color => Some(1),
            Column::TrackLen => Some(2),
            Column::Intensity => Some(4),
            Column::Classification => Some(8),
            Column::TrackImages => Some(16),
            _ => None,
        }
    }
}

/// Which optional columns a tile (an epoch) carries.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Columns {
    pub color: bool,
    pub track_len: bool,
    pub intensity: bool,
    pub classification: bool,
    /// Image ids of each point's track (COLMAP inputs ingested for the free-space check).
    #[serde(default)]
    pub track_images: bool,
}

impl Columns {
    /// The columns of `s`; `tracks` says whether the epoch keeps its track images.
    pub fn from_schema(s: &crate::cloud::Schema, tracks: bool) -> Self {
        Columns {
            color: s.color,
            track_len: s.track_len,
            intensity: s.intensity,
            classification: s.classification,
            track_images: tracks && s.track_images,
        }
    }

    fn bits(self) -> u8 {
        u8::from(self.color)
            | u8::from(self.track_len) << 1
            | u8::from(self.intensity) << 2
            | u8::from(self.classification) << 3
            | u8::from(self.track_images) << 4
    }

    fn from_bits(b: u8) -> Option<Self> {
        (b & !0x1f == 0).then_some(Columns {
            color: b & 1 != 0,
            track_len: b & 2 != 0,
            intensity: b & 4 != 0,
            classification: b & 8 != 0,
            track_images: b & 16 != 0,
        })
    }

    /// Whether `col` is present.
    pub fn has(self, col: Column) -> bool {
        col.flag().is_none_or(|f| self.bits() & f != 0)
    }
}

/// The parsed header of a tile file.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    pub version: u32,
    pub epoch: u8,
    pub columns: Columns,
    pub ix: i32,
    pub iy: i32,
    pub points: u64,
    pub core_points: u64,
    pub origin: [f64; 3],
    /// (offset, byte length) of each column, in [`Column::ALL`] order.
    pub slots: [(u64, u64); COLUMNS],
    pub digests: [u64; COLUMNS],
}

/// The byte ranges of a tile with `points` points and `columns`: each column's
/// (offset, length), and the file length.
pub fn layout(points: u64, columns: Columns) -> Option<([(u64, u64); COLUMNS], u64)> {
    let mut slots = [(0u64, 0u64); COLUMNS];
    let mut at = HEADER_LEN as u64;
    for col in Column::ALL {
        at = at.checked_add(COLUMN_ALIGN - 1)? / COLUMN_ALIGN * COLUMN_ALIGN;
        let len = if columns.has(col) {
            points.checked_mul(col.width())?
        } else {
            0
        };
        slots[col as usize] = (at, len);
        at = at.checked_add(len)?;
    }
    let end = slots
        .iter()
        .filter(|s| s.1 > 0)
        .map(|s| s.0 + s.1)
        .max()
        .unwrap_or(HEADER_LEN as u64);
    Some((slots, end))
}

/// A column digest from the digests of its core and buffer parts.
pub fn column_digest(core: u64, buffer: u64) -> u64 {
    let mut b = [0u8; 16];
    b[..8].copy_from_slice(&core.to_le_bytes());
    b[8..].copy_from_slice(&buffer.to_le_bytes());
    xxh3_64(&b)
}

impl Header {
    /// The header's 320 bytes, checksum included.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut h = [0u8; HEADER_LEN];
        h[0..8].copy_from_slice(MAGIC);
        h[8..12].copy_from_slice(&self.version.to_le_bytes());
        h[12..16].copy_from_slice(&(HEADER_LEN as u32).to_le_bytes());
        h[16] = self.epoch;
        h[17] = self.columns.bits();
        h[20..24].copy_from_slice(&self.ix.to_le_bytes());
        h[24..28].copy_from_slice(&self.iy.to_le_bytes());
        h[32..40].copy_from_slice(&self.points.to_le_bytes());
        h[40..48].copy_from_slice(&self.core_points.to_le_bytes());
        for k in 0..3 {
            h[48 + 8 * k..56 + 8 * k].copy_from_slice(&self.origin[k].to_le_bytes());
        }
        for (k, (off, len)) in self.slots.iter().enumerate() {
            let at = 72 + 16 * k;
            h[at..at + 8].copy_from_slice(&off.to_le_bytes());
            h[at + 8..at + 16].copy_from_slice(&len.to_le_bytes());
        }
        for (k, d) in self.digests.iter().enumerate() {
            let at = DIGESTS_AT + 8 * k;
            h[at..at + 8].copy_from_slice(&d.to_le_bytes());
        }
        let sum = xxh3_64(&h[..CHECKSUM_AT]);
        h[CHECKSUM_AT..HEADER_LEN].copy_from_slice(&sum.to_le_bytes());
        h
    }

    /// The checksum of an encoded header (what the manifest records).
    pub fn checksum(encoded: &[u8; HEADER_LEN]) -> u64 {
        le_u64(encoded, CHECKSUM_AT)
    }

    /// Parses and checks a header: magic, version, length, checksum, flags, and that the
    /// column slots are exactly the layout of its point count. `file_len` is the file's size.
    pub fn decode(bytes: &[u8], file_len: u64) -> Result<Header, String> {
        let Some(h) = bytes.get(..HEADER_LEN) else {
            return Err(format!(
                "file is {} bytes, shorter than the {HEADER_LEN}-byte header (truncated)",
                bytes.len()
            ));
        };
        if &h[0..8] != MAGIC {
            return Err("bad magic (not a citydiff tile file)".into());
        }
        let version = le_u32(h, 8);
        if version != FORMAT_VERSION {
            return Err(format!(
                "tile format version {version}, this citydiff reads version {FORMAT_VERSION}"
            ));
        }
        if le_u32(h, 12) as usize != HEADER_LEN {
            return Err(format!(
                "header length {} is not {HEADER_LEN}",
                le_u32(h, 12)
            ));
        }
        let sum = xxh3_64(&h[..CHECKSUM_AT]);
        if sum != le_u64(h, CHECKSUM_AT) {
            return Err(format!(
                "header checksum mismatch (stored {:016x}, computed {sum:016x})",
                le_u64(h, CHECKSUM_AT)
            ));
        }
        let epoch = h[16];
        let columns = Columns::from_bits(h[17]).ok_or("unknown column flags")?;
        if epoch > 1 {
            return Err(format!("epoch {epoch} is neither 0 (before) nor 1 (after)"));
        }
        let mut slots = [(0u64, 0u64); COLUMNS];
        let mut digests = [0u64; COLUMNS];
        for k in 0..COLUMNS {
            slots[k] = (le_u64(h, 72 + 16 * k), le_u64(h, 80 + 16 * k));
            digests[k] = le_u64(h, DIGESTS_AT + 8 * k);
        }
        let points = le_u64(h, 32);
        let core_points = le_u64(h, 40);
        if core_points > points {
            return Err(format!(
                "core count {core_points} exceeds point count {points}"
            ));
        }
        let (want, end) = layout(points, columns).ok_or("point count overflows the layout")?;
        if slots != want {
            return Err(format!(
                "column layout does not match the point count {points} (header damaged)"
            ));
        }
        if end != file_len {
            return Err(format!(
                "file is {file_len} bytes but its header announces {end} (truncated or padded)"
            ));
        }
        let mut origin = [0.0; 3];
        for (k, o) in origin.iter_mut().enumerate() {
            *o = f64::from_le_bytes(h[48 + 8 * k..56 + 8 * k].try_into().unwrap_or([0; 8]));
        }
        if !origin.iter().all(|v| v.is_finite()) {
            return Err(format!("origin {origin:?} is not finite"));
        }
        Ok(Header {
            version,
            epoch,
            columns,
            ix: le_i32(h, 20),
            iy: le_i32(h, 24),
            points,
            core_points,
            origin,
            slots,
            digests,
        })
    }
}

#[inline]
pub(crate) fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

#[inline]
pub(crate) fn le_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

#[inline]
fn le_i32(b: &[u8], at: usize) -> i32 {
    le_u32(b, at) as i32
}

/// `xxh3:` and 16 hex digits: how the manifest spells a checksum.
pub fn checksum_text(sum: u64) -> String {
    format!("xxh3:{sum:016x}")
}

/// Parses [`checksum_text`].
pub fn parse_checksum(s: &str) -> Option<u64> {
    let hex = s.strip_prefix("xxh3:")?;
    (hex.len() == 16).then(|| u64::from_str_radix(hex, 16).ok())?
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(points: u64) -> Header {
        let columns = Columns {
            color: true,
            track_len: false,
            intensity: true,
            classification: true,
            track_images: true,
        };
        let (slots, _) = layout(points, columns).unwrap();
        Header {
            version: FORMAT_VERSION,
            epoch: 1,
            columns,
            ix: -3,
            iy: 7,
            points,
            core_points: points / 2,
            origin: [500_000.0, 4_000_000.0, 12.0],
            slots,
            digests: [1, 2, 3, 4, 0, 6, 7, 8],
        }
    }

    #[test]
    fn header_round_trip_and_alignment() {
        let h = header(1001);
        let (_, end) = layout(1001, h.columns).unwrap();
        let enc = h.encode();
        assert_eq!(Header::decode(&enc, end).unwrap(), h);
        for (k, (off, len)) in h.slots.iter().enumerate() {
            assert_eq!(off % COLUMN_ALIGN, 0, "column {k}");
            if Column::ALL[k] == Column::TrackLen {
                assert_eq!(*len, 0);
            }
        }
        assert_eq!(h.slots[0], (320, 12 * 1001));
        assert_eq!(h.slots[7].1, 16 * 1001);
    }

    #[test]
    fn damaged_headers_are_refused() {
        let h = header(10);
        let (_, end) = layout(10, h.columns).unwrap();
        let enc = h.encode();
        let mut bad = enc;
        bad[33] ^= 1;
        assert!(Header::decode(&bad, end).unwrap_err().contains("checksum"));
        let mut v2 = h.clone();
        v2.version = FORMAT_VERSION + 1;
        assert!(Header::decode(&v2.encode(), end)
            .unwrap_err()
            .contains(&format!("version {}", FORMAT_VERSION + 1)));
        assert!(Header::decode(&enc, end - 1)
            .unwrap_err()
            .contains("truncated"));
        assert!(Header::decode(&enc[..100], end)
            .unwrap_err()
            .contains("truncated"));
        let mut m = enc;
        m[0] = b'X';
        assert!(Header::decode(&m, end).unwrap_err().contains("magic"));
    }

    #[test]
    fn checksum_text_round_trip() {
        assert_eq!(
            parse_checksum(&checksum_text(0xdead_beef)),
            Some(0xdead_beef)
        );
        assert_eq!(parse_checksum("xxh3:zz"), None);
        assert_eq!(parse_checksum("md5:0000000000000000"), None);
    }
}
