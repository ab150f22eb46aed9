//! The public change-result format, `OUT_DIR/changes.ply`: what detection writes and
//! [`crate::eval`] reads.
//!
//! Binary little-endian PLY, one vertex per changed point, with exactly these properties in
//! this order (41 bytes a vertex):
//!
//! | property | type | meaning |
//! |---|---|---|
//! | `x, y, z` | double | world position in the *before* frame (after points are warped), in the CRS's units (`changes.ply`; a tile's `tiles/compare/*.ply` in the store's metres) |
//! | `epoch` | uchar | 0 before, 1 after |
//! | `point_id` | uint | COLMAP `POINT3D_ID`, otherwise the 0-based index of the point in its input |
//! | `change` | uchar | 1 disappeared, 2 appeared |
//! | `response` | float | the change response, metres |
//! | `region` | int | the changed region the point belongs to, -1 if none |
//! | `red, green, blue` | uchar | blue (0,0,255) disappeared, red (255,0,0) appeared, as in the paper |
//!
//! The header is exactly [`changes_header`]`(n, crs)`: `\n` line ends, and no comment but
//! `comment crs EPSG:NNNN` (or `comment crs WKT`) when the CRS is known. The reader is
//! more tolerant: it takes any PLY the [`crate::io::ply`] reader understands (ascii or either
//! endianness, any property types and order) as long as `point_id`, `epoch` and `change`
//! are present; `response` and `region` default to NaN and -1.
//!
//! ```no_run
//! use citydiff::eval::{ChangeKind, ChangePoint, ChangeSet, Epoch, write_changes_ply};
//! let mut set = ChangeSet::default();
//! set.points.push(ChangePoint {
//!     xyz: [370_000.5, 143_000.25, 12.0],
//!     epoch: Epoch::Before,
//!     point_id: 17,
//!     change: ChangeKind::Disappeared,
//!     response_m: 3.2,
//!     region: -1,
//! });
//! write_changes_ply(std::path::Path::new("out/changes.ply"), &set)?;
//! # Ok::<(), citydiff::io::IoError>(())
//! ```

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use crate::cloud::Cloud;
use crate::io::{self, IoError, Location};

/// File name of the change result inside a result folder.
pub const CHANGES_FILE: &str = "changes.ply";

/// Bytes of one vertex of the written format.
pub const CHANGES_VERTEX_BYTES: usize = 3 * 8 + 1 + 4 + 1 + 4 + 4 + 3;

/// Which traversal a point belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Epoch {
    /// The first traversal, t0 (the reference frame).
    Before = 0,
    /// The second traversal, t1.
    After = 1,
}

impl Epoch {
    /// Both epochs, in order.
    pub const BOTH: [Epoch; 2] = [Epoch::Before, Epoch::After];

    /// 0 for before, 1 for after (the value stored in the file).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The epoch stored as `v`, if valid.
    pub fn from_code(v: u8) -> Option<Epoch> {
        match v {
            0 => Some(Epoch::Before),
            1 => Some(Epoch::After),
            _ => None,
        }
    }

    /// Lowercase name ("before", "after").
    pub fn name(self) -> &'static str {
        match self {
            Epoch::Before => "before",
            Epoch::After => "after",
        }
    }

    /// The change a flagged point of this epoch denotes: disappeared for before points,
    /// appeared for after points.
    pub fn expected_change(self) -> ChangeKind {
        match self {
            Epoch::Before => ChangeKind::Disappeared,
            Epoch::After => ChangeKind::Appeared,
        }
    }
}

/// The kind of a change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ChangeKind {
    /// Present before, gone after (drawn blue).
    Disappeared = 1,
    /// Absent before, present after (drawn red).
    Appeared = 2,
}

impl ChangeKind {
    /// The value stored in the file.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The change stored as `v`, if valid.
    pub fn from_code(v: u8) -> Option<ChangeKind> {
        match v {
            1 => Some(ChangeKind::Disappeared),
            2 => Some(ChangeKind::Appeared),
            _ => None,
        }
    }

    /// The name used in reports and GeoJSON.
    pub fn name(self) -> &'static str {
        match self {
            ChangeKind::Disappeared => "disappeared",
            ChangeKind::Appeared => "appeared",
        }
    }

    /// The paper's colour: blue for disappeared, red for appeared.
    pub fn color(self) -> [u8; 3] {
        match self {
            ChangeKind::Disappeared => [0, 0, 255],
            ChangeKind::Appeared => [255, 0, 0],
        }
    }
}

/// One changed point of a result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChangePoint {
    /// World position in the before frame: metres inside the pipeline, the CRS's units in
    /// `changes.ply` (see [`crate::store::UnitScale`]).
    pub xyz: [f64; 3],
    pub epoch: Epoch,
    /// COLMAP `POINT3D_ID` or the 0-based input index; must fit in 32 bits to be written.
    pub point_id: u64,
    pub change: ChangeKind,
    /// The change response (distance to the other epoch), metres.
    pub response_m: f32,
    /// Changed region id, -1 if none.
    pub region: i32,
}

/// A change result: the changed points of both epochs, in any order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChangeSet {
    pub points: Vec<ChangePoint>,
}

impl ChangeSet {
    /// Number of changed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The exact header of a `changes.ply` with `n` vertices, naming `crs` in a `comment crs`
/// line (as every PLY citydiff writes; PLY readers skip comments) when it is known.
pub fn changes_header(n: usize, crs: Option<&crate::crs::Crs>) -> String {
    let comment = crs
        .and_then(crate::io::ply::crs_comment)
        .map(|c| format!("comment {c}\n"))
        .unwrap_or_default();
    format!(
        "ply\n\
         format binary_little_endian 1.0\n\
         {comment}\
         element vertex {n}\n\
         property double x\n\
         property double y\n\
         property double z\n\
         property uchar epoch\n\
         property uint point_id\n\
         property uchar change\n\
         property float response\n\
         property int region\n\
         property uchar red\n\
         property uchar green\n\
         property uchar blue\n\
         end_header\n"
    )
}

/// Writes `set` as a `changes.ply` at `path` (atomically: complete or absent).
///
/// Fails with [`IoError::Parse`] naming the point if a `point_id` does not fit in the format's
/// `uint` or a coordinate is not finite; nothing is written then.
pub fn write_changes_ply(path: &Path, set: &ChangeSet) -> Result<(), IoError> {
    write_changes_ply_with(path, set.len(), None, |sink| {
        set.points.iter().try_for_each(sink)
    })
}

/// Writes the `count` points that `fill` hands to its sink, streaming: the bytes are those of
/// [`write_changes_ply`] on the points in that order. An error of `fill` is returned as is;
/// a count other than `count` is an error; nothing is left behind on failure.
pub fn write_changes_ply_with<E: From<IoError>>(
    path: &Path,
    count: usize,
    crs: Option<&crate::crs::Crs>,
    fill: impl FnOnce(&mut dyn FnMut(&ChangePoint) -> Result<(), IoError>) -> Result<(), E>,
) -> Result<(), E> {
    let mut failed: Option<E> = None;
    let written = io::write_atomic(path, |w| {
        w.write_all(changes_header(count, crs).as_bytes())?;
        let mut rec = [0u8; CHANGES_VERTEX_BYTES];
        let mut i = 0usize;
        let mut sink = |p: &ChangePoint| -> Result<(), IoError> {
            if p.point_id > u64::from(u32::MAX) {
                return Err(IoError::Parse {
                    path: path.into(),
                    at: Location::Field(format!("point_id of change {i}")),
                    msg: format!("point_id {} does not fit the format's uint", p.point_id),
                });
            }
            if !p.xyz.iter().all(|v| v.is_finite()) {
                return Err(IoError::NonFinite {
                    path: path.into(),
                    index: i as u64,
                    value: format!("{:?}", p.xyz),
                });
            }
            encode_vertex(p, &mut rec);
            w.write_all(&rec).map_err(|source| IoError::Write {
                path: path.into(),
                source,
            })?;
            i += 1;
            Ok(())
        };
        if let Err(e) = fill(&mut sink) {
            failed = Some(e);
            return Err(std::io::Error::other("stopped"));
        }
        if i != count {
            return Err(std::io::Error::other(format!(
                "{i} points written, the header says {count}"
            )));
        }
        Ok(())
    });
    if let Some(e) = failed {
        return Err(e);
    }
    written.map_err(E::from)
}

fn encode_vertex(p: &ChangePoint, rec: &mut [u8; CHANGES_VERTEX_BYTES]) {
    rec[0..8].copy_from_slice(&p.xyz[0].to_le_bytes());
    rec[8..16].copy_from_slice(&p.xyz[1].to_le_bytes());
    rec[16..24].copy_from_slice(&p.xyz[2].to_le_bytes());
    rec[24] = p.epoch as u8;
    // Checked against u32::MAX by the caller.
    rec[25..29].copy_from_slice(&(p.point_id as u32).to_le_bytes());
    rec[29] = p.change.code();
    rec[30..34].copy_from_slice(&p.response_m.to_le_bytes());
    rec[34..38].copy_from_slice(&p.region.to_le_bytes());
    rec[38..41].copy_from_slice(&p.change.color());
}

/// Reads a change result written by [`write_changes_ply`] (or any PLY with the same
/// properties, see the module docs).
///
/// Errors name the file and, for bad values, the vertex index: a missing property, an epoch
/// other than 0/1, a change other than 1/2, a non-integral or negative id.
pub fn read_changes_ply(path: &Path) -> Result<ChangeSet, IoError> {
    let mut reader = io::open(path, &io::ReadOptions::default())?;
    let info = reader.info().clone();
    let has = |name: &str| info.schema.extra.iter().any(|(n, _)| n == name);
    for name in ["epoch", "change"] {
        if !has(name) {
            return Err(IoError::Parse {
                path: path.into(),
                at: Location::Field(name.into()),
                msg: format!("change result lacks the property {name:?}"),
            });
        }
    }
    if !vertex_has_property(path, "point_id")? {
        return Err(IoError::Parse {
            path: path.into(),
            at: Location::Field("point_id".into()),
            msg: "change result lacks the property \"point_id\"".into(),
        });
    }
    let cap = info.point_count.unwrap_or(0).min(1 << 24) as usize;
    let mut set = ChangeSet {
        points: Vec::with_capacity(cap),
    };
    let mut chunk = Cloud::default();
    let mut base = 0u64;
    while reader.read_chunk(&mut chunk, io::DEFAULT_CHUNK_POINTS)? > 0 {
        decode_chunk(path, &chunk, base, &mut set)?;
        base += chunk.len() as u64;
    }
    Ok(set)
}

/// Whether the PLY header of `path` declares a vertex property `name`. (The PLY reader
/// numbers vertices when `point_id` is absent, so the chunk alone cannot tell.)
fn vertex_has_property(path: &Path, name: &str) -> Result<bool, IoError> {
    use std::io::{BufRead, Read};
    let f = std::fs::File::open(path).map_err(|source| IoError::Open {
        path: path.into(),
        source,
    })?;
    // The reader has accepted this header already; bound the scan all the same.
    let mut r = std::io::BufReader::new(f.take(16 << 20));
    let mut line = Vec::new();
    let mut in_vertex = false;
    loop {
        line.clear();
        let n = r
            .read_until(b'\n', &mut line)
            .map_err(|source| IoError::Read {
                path: path.into(),
                at: Location::Field("header".into()),
                source,
            })?;
        if n == 0 {
            return Ok(false);
        }
        let text = String::from_utf8_lossy(&line);
        let mut words = text.split_ascii_whitespace();
        match words.next() {
            Some("end_header") => return Ok(false),
            Some("element") => in_vertex = words.next() == Some("vertex"),
            Some("property") if in_vertex && text.split_ascii_whitespace().last() == Some(name) => {
                return Ok(true)
            }
            _ => {}
        }
    }
}

fn decode_chunk(path: &Path, c: &Cloud, base: u64, set: &mut ChangeSet) -> Result<(), IoError> {
    let field = |name: &str| c.extra_field(name).map(|f| f.values.as_slice());
    let bad = |i: usize, name: &str, msg: String| IoError::Parse {
        path: path.into(),
        at: Location::Field(format!("{name} of vertex {}", base + i as u64)),
        msg,
    };
    let (Some(epoch), Some(change)) = (field("epoch"), field("change")) else {
        return Err(bad(
            0,
            "epoch",
            "change result lacks epoch or change".into(),
        ));
    };
    let response = field("response");
    let region = field("region");
    for i in 0..c.len() {
        let e = epoch.get(i).copied().unwrap_or(f64::NAN);
        let epoch = small_code(e)
            .and_then(Epoch::from_code)
            .ok_or_else(|| bad(i, "epoch", format!("epoch {e} is neither 0 nor 1")))?;
        let k = change.get(i).copied().unwrap_or(f64::NAN);
        let change = small_code(k)
            .and_then(ChangeKind::from_code)
            .ok_or_else(|| bad(i, "change", format!("change {k} is neither 1 nor 2")))?;
        let region = match region.and_then(|r| r.get(i)) {
            Some(&r) if r.fract() == 0.0 && r >= i32::MIN as f64 && r <= i32::MAX as f64 => {
                r as i32
            }
            Some(&r) => {
                return Err(bad(
                    i,
                    "region",
                    format!("region {r} is not a 32-bit integer"),
                ))
            }
            None => -1,
        };
        let (Some(&xyz), Some(&point_id)) = (c.xyz.get(i), c.point_id.get(i)) else {
            return Err(bad(i, "x", "inconsistent columns".into()));
        };
        set.points.push(ChangePoint {
            xyz,
            epoch,
            point_id,
            change,
            response_m: response
                .and_then(|r| r.get(i))
                .map_or(f32::NAN, |&r| r as f32),
            region,
        });
    }
    Ok(())
}

/// `v` as a small non-negative integer code, if it is one.
fn small_code(v: f64) -> Option<u8> {
    (v.fract() == 0.0 && (0.0..=255.0).contains(&v)).then_some(v as u8)
}
