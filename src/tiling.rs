//! The shared tile grid: which tile owns a point, which neighbours hold a copy of it, and the
//! order tiles are visited in.
//!
//! Ingest ([`crate::store::ingest()`]) cuts both epochs on one [`Grid`]; every later stage
//! (registration, comparison, stitching) works on one tile at a time and keeps only the results
//! for the tile's *core* points. This follows the PDAL splitter (core bounds and buffered bounds
//! kept apart, a buffer of half a tile or more rejected) and the lidR catalog (every point tagged
//! core or buffer, results cropped to the core before merging).
//!
//! # Geometry
//!
//! The grid is anchored at `origin` in the projected CRS. Tile `(ix, iy)` has the half-open
//! core `[ox + ix·s, ox + (ix+1)·s) × [oy + iy·s, oy + (iy+1)·s)` (`s` = tile size) and the
//! buffered bounds, the core grown by `buffer` on every side. Membership is decided in grid
//! units, `u = (x − ox) / s`, so that it is exact and consistent:
//!
//! * the owner of a point is `(floor(u), floor(v))`: every point has exactly one;
//! * tile `i` holds a point in its buffered bounds iff `i − b ≤ u < (i + 1) + b` (same in `v`),
//!   with `b = buffer / s < 1/2`, so a point is copied into at most three neighbours.
//!
//! A copy carries a [`Membership`] tag: `Core` in its owner, `Buffer` with the owner's
//! direction in each neighbour, so a tile knows where each of its buffer points belongs.
//!
//! # Units
//!
//! All lengths of a [`Grid`] are in the unit of the positions it cuts; [`Grid::unit_m`] is the
//! number of metres per unit and the constructors take metres. The store's positions are in
//! metres whatever the CRS's unit ([`crate::store::UnitScale`]), so a store's grid has
//! `unit_m` 1 (a store of an older citydiff with another is refused). The neighbourhood radii
//! of the later stages are in metres ([`neighbourhood_radii`]).
//!
//! # Order
//!
//! [`morton_order`] sorts tiles along a Z-order curve over their indices, so that tiles next
//! to each other in the order are next to each other on the ground (their files and their
//! cameras are read together).
//!
//! ```
//! use citydiff::tiling::{Grid, Membership, TileId};
//! let grid = Grid::new([0.0, 0.0], 100.0, 10.0, 1.0)?;
//! let p = grid.place(250.0, 95.0)?; // near the top edge of tile (2, 0)
//! assert_eq!(p.owner, TileId::new(2, 0));
//! assert_eq!(p.neighbours(), &[TileId::new(2, 1)]);
//! let m = Membership::Buffer { owner_dx: 0, owner_dy: -1 };
//! assert_eq!(m.owner_of(TileId::new(2, 1)), TileId::new(2, 0));
//! # Ok::<(), citydiff::tiling::TilingError>(())
//! ```

use std::fmt;
use std::hash::Hasher;

use serde::{Deserialize, Serialize};

use crate::cloud::Aabb;
use crate::config::Config;

/// Largest extent of a buffered tile, in CRS units, that keeps `f32` tile-local positions at
/// 0.25 mm resolution or better (2^12 units; see [`crate::store`] for the bound).
pub const MAX_BUFFERED_EXTENT: f64 = 4096.0;

/// Errors of building a grid or placing a point on it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TilingError {
    #[error("tile size {tile_size_m} m must be a positive, finite number of metres")]
    TileSize { tile_size_m: f64 },
    #[error(
        "buffer {buffer_m} m must be at least 0 and below half a tile ({half_m} m): lower tiling.buffer_m or raise tiling.tile_size_m (ingest and detect: --buffer-m, --tile-size-m)"
    )]
    BufferTooLarge { buffer_m: f64, half_m: f64 },
    #[error(
        "buffer {buffer_m} m is below {name} = {radius_m} m, the largest neighbourhood radius of the later stages: \
         raise tiling.buffer_m to at least {radius_m} (and tiling.tile_size_m above twice that) \
         or lower {name} (ingest and detect: --buffer-m, --tile-size-m)"
    )]
    BufferTooSmall {
        buffer_m: f64,
        radius_m: f64,
        name: String,
    },
    #[error(
        "tile size {tile_size_m} m is below {need_m:.1} m, the larger of twice {name} = {reach_m:.1} m \
         and that plus the buffer {buffer_m} m: the far occlusion test reads the points that far \
         from a tile's core from its eight neighbours, whose warps must be every warp that weighs \
         on them; raise tiling.tile_size_m to at least {need_m:.1} m (ingest the inputs again: \
         --tile-size-m) or lower compare.fov_occlusion_far_reach_m or fov_occlusion_far_gap_m"
    )]
    TileTooSmall {
        tile_size_m: f64,
        buffer_m: f64,
        reach_m: f64,
        need_m: f64,
        name: String,
    },
    #[error(
        "a buffered tile of {extent} m is too large for millimetre positions in 32-bit floats \
         (at most {MAX_BUFFERED_EXTENT}): lower tiling.tile_size_m (ingest: --tile-size-m)"
    )]
    TooLarge { extent: f64 },
    #[error("grid origin {origin:?} and unit {unit_m} m must be finite (unit positive)")]
    Origin { origin: [f64; 2], unit_m: f64 },
    #[error("point ({x}, {y}) is too far from the grid origin for a 32-bit tile index")]
    OutOfRange { x: f64, y: f64 },
}

/// A tile's column and row on the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TileId {
    pub ix: i32,
    pub iy: i32,
}

impl TileId {
    pub const fn new(ix: i32, iy: i32) -> Self {
        TileId { ix, iy }
    }

    /// The tile `dx` columns and `dy` rows away (saturating at the index range).
    pub fn offset(self, dx: i32, dy: i32) -> TileId {
        TileId::new(self.ix.saturating_add(dx), self.iy.saturating_add(dy))
    }
}

impl fmt::Display for TileId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}_{}", self.ix, self.iy)
    }
}

/// Where a copy of a point sits in a tile: in its owner's core, or in the buffer of a
/// neighbour (with the owner's direction from that neighbour, each -1, 0 or 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Membership {
    Core,
    Buffer { owner_dx: i8, owner_dy: i8 },
}

impl Membership {
    /// The code of a core point in the store's membership column.
    pub const CORE_CODE: u8 = 0;

    /// The store's one-byte code: 0 for `Core`, 1..=8 for the eight owner directions.
    pub fn code(self) -> u8 {
        match self {
            Membership::Core => 0,
            Membership::Buffer { owner_dx, owner_dy } => {
                let k = ((owner_dy.clamp(-1, 1) + 1) * 3 + (owner_dx.clamp(-1, 1) + 1)) as u8;
                if k < 4 {
                    k + 1
                } else {
                    k
                }
            }
        }
    }

    /// The membership of a code, `None` for codes above 8.
    pub fn from_code(code: u8) -> Option<Self> {
        let k = match code {
            0 => return Some(Membership::Core),
            1..=4 => code - 1,
            5..=8 => code,
            _ => return None,
        } as i8;
        Some(Membership::Buffer {
            owner_dx: k % 3 - 1,
            owner_dy: k / 3 - 1,
        })
    }

    pub fn is_core(self) -> bool {
        self == Membership::Core
    }

    /// The tile that owns a point with this membership in `tile`.
    pub fn owner_of(self, tile: TileId) -> TileId {
        match self {
            Membership::Core => tile,
            Membership::Buffer { owner_dx, owner_dy } => {
                tile.offset(i32::from(owner_dx), i32::from(owner_dy))
            }
        }
    }
}

/// Where one point goes: its owner and the (at most three) neighbours whose buffer holds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub owner: TileId,
    neighbours: [TileId; 3],
    count: u8,
}

impl Placement {
    /// Tiles other than the owner whose buffered bounds contain the point, row by row.
    pub fn neighbours(&self) -> &[TileId] {
        &self.neighbours[..self.count as usize]
    }
}

/// A [`Placement`] in five bytes: the owner, and bit 0 / 1 / 2 / 3 set when the neighbour at
/// x − 1 / x + 1 / y − 1 / y + 1 holds the point in its buffer (the diagonal one then too).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlacementCode {
    pub owner: TileId,
    pub sides: u8,
}

impl PlacementCode {
    /// The owner and the neighbours, row by row.
    #[inline]
    pub fn expand(self) -> Placement {
        let owner = self.owner;
        let mut p = Placement {
            owner,
            neighbours: [owner; 3],
            count: 0,
        };
        if self.sides == 0 {
            return p;
        }
        let s = self.sides;
        let xs = (-i32::from(s & 1), i32::from(s >> 1 & 1));
        let ys = (-i32::from(s >> 2 & 1), i32::from(s >> 3 & 1));
        // At most one side per axis holds the point (b < 1/2, and rounding is monotonic), so
        // at most three neighbours.
        for dy in ys.0..=ys.1 {
            for dx in xs.0..=xs.1 {
                if (dx == 0 && dy == 0) || p.count as usize == p.neighbours.len() {
                    continue;
                }
                p.neighbours[p.count as usize] = owner.offset(dx, dy);
                p.count += 1;
            }
        }
        p
    }
}

/// A square tile grid shared by both epochs. See the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Corner of tile (0, 0), CRS units.
    pub origin: [f64; 2],
    /// Side of a tile's core, CRS units.
    pub tile_size: f64,
    /// Buffer around each core, CRS units.
    pub buffer: f64,
    /// Metres per CRS unit (1 for metric CRSs).
    pub unit_m: f64,
}

impl Grid {
    /// A grid from metres, for a CRS whose unit is `unit_m` metres. Checks that the buffer is
    /// below half a tile and that a buffered tile keeps `f32` positions precise.
    pub fn new(
        origin_m: [f64; 2],
        tile_size_m: f64,
        buffer_m: f64,
        unit_m: f64,
    ) -> Result<Grid, TilingError> {
        if !(unit_m.is_finite() && unit_m > 0.0 && origin_m.iter().all(|v| v.is_finite())) {
            return Err(TilingError::Origin {
                origin: origin_m,
                unit_m,
            });
        }
        if !(tile_size_m.is_finite() && tile_size_m > 0.0) {
            return Err(TilingError::TileSize { tile_size_m });
        }
        if !(buffer_m.is_finite() && buffer_m >= 0.0 && buffer_m < tile_size_m / 2.0) {
            return Err(TilingError::BufferTooLarge {
                buffer_m,
                half_m: tile_size_m / 2.0,
            });
        }
        let grid = Grid {
            origin: [origin_m[0] / unit_m, origin_m[1] / unit_m],
            tile_size: tile_size_m / unit_m,
            buffer: buffer_m / unit_m,
            unit_m,
        };
        grid.check()?;
        Ok(grid)
    }

    /// The grid of a configuration's `[tiling]` section, for a CRS unit of `unit_m` metres,
    /// with the buffer checked against every neighbourhood radius of the configuration.
    pub fn from_config(cfg: &Config, unit_m: f64) -> Result<Grid, TilingError> {
        let t = &cfg.tiling;
        let grid = Grid::new(t.origin_m, t.tile_size_m, t.buffer_m, unit_m)?;
        grid.validate_reaches(&neighbourhood_radii(cfg), cfg.neighbour_reach_m())?;
        Ok(grid)
    }

    /// Checks the invariants of a grid read back from a manifest.
    pub fn check(&self) -> Result<(), TilingError> {
        if !(self.unit_m.is_finite()
            && self.unit_m > 0.0
            && self.origin.iter().all(|v| v.is_finite()))
        {
            return Err(TilingError::Origin {
                origin: self.origin,
                unit_m: self.unit_m,
            });
        }
        if !(self.tile_size.is_finite() && self.tile_size > 0.0) {
            return Err(TilingError::TileSize {
                tile_size_m: self.tile_size * self.unit_m,
            });
        }
        if !(self.buffer.is_finite() && self.buffer >= 0.0 && self.buffer < self.tile_size / 2.0) {
            return Err(TilingError::BufferTooLarge {
                buffer_m: self.buffer * self.unit_m,
                half_m: self.tile_size * self.unit_m / 2.0,
            });
        }
        let extent = self.tile_size + 2.0 * self.buffer;
        if extent > MAX_BUFFERED_EXTENT {
            return Err(TilingError::TooLarge { extent });
        }
        Ok(())
    }

    /// The store's position grid: the largest power of two `s` with `s × (tile + 2 buffer)`
    /// at most 2^24, so that every x, y offset in a buffered tile, rounded to a multiple of
    /// `1 / s` units, is exact in `f32` (150 m tiles with 30 m buffers: 2^16 steps, 15 µm; the
    /// rounding error is at most half a step). z offsets from the tile's whole-unit floor are
    /// exact too while the tile's z extent stays below 2^24 / `s` (256 m for those tiles); above,
    /// `f32` rounds them (within the store's 0.25 mm bound) and only those points may differ by
    /// a rounding between tiles.
    pub fn position_steps_per_unit(&self) -> f64 {
        let extent = (self.tile_size + 2.0 * self.buffer).max(1e-9);
        let k = ((1u64 << 24) as f64 / extent)
            .log2()
            .floor()
            .clamp(0.0, 40.0);
        2f64.powi(k as i32)
    }

    /// Tile size in metres.
    pub fn tile_size_m(&self) -> f64 {
        self.tile_size * self.unit_m
    }

    /// Buffer in metres.
    pub fn buffer_m(&self) -> f64 {
        self.buffer * self.unit_m
    }

    /// Checks that the buffer covers every radius of `radii` (metres); the error names the
    /// largest radius it misses.
    pub fn validate_buffer(&self, radii: &[Radius]) -> Result<(), TilingError> {
        let buffer_m = self.buffer_m();
        let worst = radii
            .iter()
            .filter(|r| r.radius_m.is_nan() || r.radius_m > buffer_m)
            .max_by(|a, b| a.radius_m.total_cmp(&b.radius_m));
        match worst {
            Some(r) => Err(TilingError::BufferTooSmall {
                buffer_m,
                radius_m: r.radius_m,
                name: r.name.clone(),
            }),
            None => Ok(()),
        }
    }

    /// Checks that points `reach_m` (metres, [`crate::config::Config::neighbour_reach_m`])
    /// past a tile's core lie in the cores of its eight neighbours, and that the warps of
    /// those nine tiles are every warp that weighs on them: `reach_m` plus the buffer at most
    /// a tile, and `reach_m` at most half a tile (where no warp weighs on a point, the field
    /// takes the nearest tile's, which must be among the nine). [`TilingError::TileTooSmall`]
    /// names the keys the reach adds up. A reach of 0 needs nothing.
    pub fn validate_tile_reach(&self, reach_m: f64) -> Result<(), TilingError> {
        let need_m = (reach_m + self.buffer_m()).max(2.0 * reach_m);
        if reach_m > 0.0 && !(need_m <= self.tile_size_m()) {
            return Err(TilingError::TileTooSmall {
                tile_size_m: self.tile_size_m(),
                buffer_m: self.buffer_m(),
                reach_m,
                need_m,
                name: FAR_OCCLUDERS_REACH.into(),
            });
        }
        Ok(())
    }

    /// Both checks of what the later stages read around a tile: the buffer covers `radii`
    /// ([`Grid::validate_buffer`]) and the tiles hold `tile_reach_m`
    /// ([`Grid::validate_tile_reach`]).
    pub fn validate_reaches(&self, radii: &[Radius], tile_reach_m: f64) -> Result<(), TilingError> {
        self.validate_buffer(radii)?;
        self.validate_tile_reach(tile_reach_m)
    }

    /// `(x − ox) / s`, `(y − oy) / s`: a position in grid units.
    #[inline]
    fn grid_units(&self, x: f64, y: f64) -> (f64, f64) {
        (
            (x - self.origin[0]) / self.tile_size,
            (y - self.origin[1]) / self.tile_size,
        )
    }

    #[inline]
    fn buffer_fraction(&self) -> f64 {
        self.buffer / self.tile_size
    }

    /// The tile whose core holds `(x, y)`.
    #[inline]
    pub fn tile_of(&self, x: f64, y: f64) -> Result<TileId, TilingError> {
        let (u, v) = self.grid_units(x, y);
        match (index(u), index(v)) {
            (Some(ix), Some(iy)) => Ok(TileId::new(ix, iy)),
            _ => Err(TilingError::OutOfRange { x, y }),
        }
    }

    /// Whether `(x, y)` lies in the core of `tile` (the owner test).
    pub fn core_contains(&self, tile: TileId, x: f64, y: f64) -> bool {
        self.tile_of(x, y) == Ok(tile)
    }

    /// Whether `(x, y)` lies in the buffered bounds of `tile` (core included).
    #[inline]
    pub fn buffered_contains(&self, tile: TileId, x: f64, y: f64) -> bool {
        let (u, v) = self.grid_units(x, y);
        let b = self.buffer_fraction();
        in_range(u, tile.ix, b) && in_range(v, tile.iy, b)
    }

    /// The owner of `(x, y)` and the neighbours whose buffer holds it.
    #[inline]
    pub fn place(&self, x: f64, y: f64) -> Result<Placement, TilingError> {
        self.place_code(x, y).map(PlacementCode::expand)
    }

    /// [`Grid::place`] in compact form: the owner and which sides' neighbours hold the point.
    #[inline]
    pub fn place_code(&self, x: f64, y: f64) -> Result<PlacementCode, TilingError> {
        let (u, v) = self.grid_units(x, y);
        let (Some(ix), Some(iy)) = (index(u), index(v)) else {
            return Err(TilingError::OutOfRange { x, y });
        };
        let b = self.buffer_fraction();
        let xs = side_range(u, ix, b);
        let ys = side_range(v, iy, b);
        let sides = u8::from(xs.0 < 0)
            | u8::from(xs.1 > 0) << 1
            | u8::from(ys.0 < 0) << 2
            | u8::from(ys.1 > 0) << 3;
        Ok(PlacementCode {
            owner: TileId::new(ix, iy),
            sides,
        })
    }

    /// The min corner of `tile`'s core, CRS units: the tile's position origin in the store.
    #[inline]
    pub fn core_min(&self, tile: TileId) -> [f64; 2] {
        [
            self.origin[0] + f64::from(tile.ix) * self.tile_size,
            self.origin[1] + f64::from(tile.iy) * self.tile_size,
        ]
    }

    /// The core of `tile` as a box (z unbounded), CRS units.
    pub fn core_bounds(&self, tile: TileId) -> Aabb {
        let [x0, y0] = self.core_min(tile);
        let x1 = self.origin[0] + (f64::from(tile.ix) + 1.0) * self.tile_size;
        let y1 = self.origin[1] + (f64::from(tile.iy) + 1.0) * self.tile_size;
        Aabb {
            min: [x0, y0, f64::NEG_INFINITY],
            max: [x1, y1, f64::INFINITY],
        }
    }

    /// The buffered bounds of `tile` as a box (z unbounded), CRS units.
    pub fn buffered_bounds(&self, tile: TileId) -> Aabb {
        let mut b = self.core_bounds(tile);
        for k in 0..2 {
            b.min[k] -= self.buffer;
            b.max[k] += self.buffer;
        }
        b
    }

    /// Every tile whose buffered bounds meet the xy footprint of `b` (CRS units).
    pub fn tiles_overlapping(&self, b: &Aabb) -> Vec<TileId> {
        let lo = self.grid_units(b.min[0] - self.buffer, b.min[1] - self.buffer);
        let hi = self.grid_units(b.max[0] + self.buffer, b.max[1] + self.buffer);
        let clamp = |v: f64| v.floor().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        let (x0, y0, x1, y1) = (clamp(lo.0), clamp(lo.1), clamp(hi.0), clamp(hi.1));
        let mut out = Vec::new();
        if b.is_empty()
            || i64::from(x1) - i64::from(x0) > 4096
            || i64::from(y1) - i64::from(y0) > 4096
        {
            return out;
        }
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                out.push(TileId::new(ix, iy));
            }
        }
        out
    }
}

/// `floor(u)` as a tile index, `None` outside the `i32` range (or for NaN).
#[inline]
fn index(u: f64) -> Option<i32> {
    // floor(u) is in the i32 range exactly when u is in [i32::MIN, i32::MAX + 1); NaN is not.
    // Truncation and a correction instead of `floor`, which is a call into libm on the
    // baseline x86-64 target (ingest places every point).
    if u.is_nan() || u < f64::from(i32::MIN) || u >= f64::from(i32::MAX) + 1.0 {
        return None;
    }
    let t = u as i64;
    Some((t - i64::from((t as f64) > u)) as i32)
}

/// Whether grid coordinate `u` lies in the buffered range of index `i`:
/// `i − b ≤ u < (i + 1) + b`.
#[inline]
fn in_range(u: f64, i: i32, b: f64) -> bool {
    u >= f64::from(i) - b && u < (f64::from(i) + 1.0) + b
}

/// Which neighbours along one axis hold a point owned by index `i`: `(-1 or 0, 0 or 1)`,
/// never both, since `b < 1/2`. Uses exactly the test of [`in_range`], so placement and
/// containment agree.
#[inline]
fn side_range(u: f64, i: i32, b: f64) -> (i32, i32) {
    let lo = if i > i32::MIN && in_range(u, i - 1, b) {
        -1
    } else {
        0
    };
    let hi = if i < i32::MAX && in_range(u, i + 1, b) {
        1
    } else {
        0
    };
    (lo, hi)
}

/// What [`crate::config::Config::neighbour_reach_m`] adds up, for messages.
const FAR_OCCLUDERS_REACH: &str = "compare.repopulate_radius_m x repopulate_max_hops + fov_occlusion_far_reach_m + fov_occlusion_voxel_m x sqrt(3) + fov_occlusion_far_gap_m + register.max_rigid_offset_m + sqrt(register.delta_reg_m2) (the gated fill's reach, the voxels of its points' far occlusion test and the holes it closes, and how far registration may move a point)";

/// A neighbourhood radius of a later stage, metres, with the configuration key(s) it comes from.
#[derive(Debug, Clone, PartialEq)]
pub struct Radius {
    pub name: String,
    pub radius_m: f64,
}

/// Every neighbourhood radius the later stages use, metres: the buffer must cover the
/// largest, so that a tile's core points see all their neighbours within their tile.
///
/// * `compare.delta_cd_m`: the comparison's nearest-neighbour clamp;
/// * `compare.isolated_radius_m`: the isolated-point filter;
/// * `compare.repopulate_radius_m`: growing changes back with the full cloud;
/// * the gated fill's reach (`repopulate_radius_m x repopulate_max_hops`) plus `delta_cd_m`
///   for the response of the points it reaches, and plus the occlusion test's reach and a
///   voxel diagonal for their field-of-view check;
/// * `sqrt(register.delta_reg_m2)`: the registration's Chamfer clamp;
/// * the registration context, `register.max_rigid_offset_m + sqrt(register.delta_reg_m2)`:
///   a point may move by the largest rigid offset and still needs its clamp neighbourhood.
pub fn neighbourhood_radii(cfg: &Config) -> Vec<Radius> {
    let c = &cfg.compare;
    let r = &cfg.register;
    let reg = r.delta_reg_m2.max(0.0).sqrt();
    let fill_m = c.fill_reach_m();
    vec![
        Radius {
            name: "compare.delta_cd_m".into(),
            radius_m: c.delta_cd_m,
        },
        Radius {
            name: "compare.isolated_radius_m".into(),
            radius_m: c.isolated_radius_m,
        },
        Radius {
            name: "compare.repopulate_radius_m".into(),
            radius_m: c.repopulate_radius_m,
        },
        Radius {
            name: "compare.repopulate_radius_m x repopulate_max_hops + delta_cd_m (the gated fill's reach and its seeds' context)".into(),
            radius_m: fill_m + c.delta_cd_m,
        },
        Radius {
            name: "compare.repopulate_radius_m x repopulate_max_hops + fov_occlusion_reach_m + fov_occlusion_voxel_m x sqrt(3) (the gated fill's reach and the voxels of its points' occlusion test)".into(),
            radius_m: if c.occlusion_on() {
                fill_m + c.fov_occlusion_reach_m + c.fov_occlusion_voxel_m * 3f64.sqrt()
            } else {
                0.0
            },
        },
        Radius {
            name: "compare.repopulate_radius_m x repopulate_max_hops + free_space_reach_m + free_space_voxel_m x sqrt(3) (the gated fill's reach and the rays of its seeds' free-space check)".into(),
            radius_m: if c.free_space_check {
                fill_m + c.free_space_reach_m + c.free_space_voxel_m * 3f64.sqrt()
            } else {
                0.0
            },
        },
        Radius {
            name: "sqrt(register.delta_reg_m2)".into(),
            radius_m: reg,
        },
        Radius {
            name: "register.max_rigid_offset_m + sqrt(register.delta_reg_m2) (the registration context)".into(),
            radius_m: r.reach_m(),
        },
    ]
}

/// Interleaves the bits of `x` (even bits) and `y` (odd bits): the Z-order key.
pub fn morton_key(x: u32, y: u32) -> u64 {
    fn spread(v: u32) -> u64 {
        let mut v = u64::from(v);
        v = (v | (v << 16)) & 0x0000_ffff_0000_ffff;
        v = (v | (v << 8)) & 0x00ff_00ff_00ff_00ff;
        v = (v | (v << 4)) & 0x0f0f_0f0f_0f0f_0f0f;
        v = (v | (v << 2)) & 0x3333_3333_3333_3333;
        v = (v | (v << 1)) & 0x5555_5555_5555_5555;
        v
    }
    spread(x) | (spread(y) << 1)
}

/// Sorts tiles along the Z-order curve of their indices relative to the smallest ones (so
/// that negative indices do not jump across the curve), ties broken by id. Deterministic.
pub fn morton_order(tiles: &mut [TileId]) {
    let Some(min_x) = tiles.iter().map(|t| t.ix).min() else {
        return;
    };
    let min_y = tiles.iter().map(|t| t.iy).min().unwrap_or(0);
    let key = |t: &TileId| {
        let dx = (i64::from(t.ix) - i64::from(min_x)) as u32;
        let dy = (i64::from(t.iy) - i64::from(min_y)) as u32;
        (morton_key(dx, dy), *t)
    };
    tiles.sort_by_key(key);
}

/// A small, fast, deterministic hasher for integer grid keys: voxels, ground cells, the
/// warp field's and stitching's cells (std's SipHash spends more on them than the lookup).
#[derive(Default)]
pub struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        // Eight bytes at a time: a `[i64; 3]` key arrives here as one 24-byte slice.
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            let mut w = [0u8; 8];
            w.copy_from_slice(c);
            self.write_u64(u64::from_le_bytes(w));
        }
        for &b in chunks.remainder() {
            self.write_u64(u64::from(b));
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The reference for [`index`]: `floor` and the range check on its result.
    fn index_by_floor(u: f64) -> Option<i32> {
        let f = u.floor();
        (f >= f64::from(i32::MIN) && f <= f64::from(i32::MAX)).then_some(f as i32)
    }

    #[test]
    fn index_is_floor_at_the_edges() {
        let max = f64::from(i32::MAX);
        let min = f64::from(i32::MIN);
        for u in [
            0.0,
            -0.0,
            0.5,
            -0.5,
            -1.0,
            1.0 - f64::EPSILON / 2.0,
            -f64::MIN_POSITIVE,
            max,
            max + 0.5,
            max + 1.0,
            min,
            min - 0.5,
            min - 1.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e300,
            -1e300,
        ] {
            assert_eq!(index(u), index_by_floor(u), "{u:e}");
        }
    }

    proptest! {
        #[test]
        fn index_matches_floor(bits in any::<u64>(), v in -3e9f64..3e9) {
            let u = f64::from_bits(bits);
            prop_assert_eq!(index(u), index_by_floor(u));
            prop_assert_eq!(index(v), index_by_floor(v));
        }
    }

    #[test]
    fn membership_codes_round_trip() {
        assert_eq!(Membership::Core.code(), 0);
        let mut seen = std::collections::BTreeSet::new();
        for dy in -1..=1i8 {
            for dx in -1..=1i8 {
                if dx == 0 && dy == 0 {
                    continue;
                }
                let m = Membership::Buffer {
                    owner_dx: dx,
                    owner_dy: dy,
                };
                let c = m.code();
                assert!((1..=8).contains(&c));
                assert!(seen.insert(c));
                assert_eq!(Membership::from_code(c), Some(m));
                assert_eq!(
                    m.owner_of(TileId::new(5, 5)),
                    TileId::new(5 + dx as i32, 5 + dy as i32)
                );
            }
        }
        assert_eq!(Membership::from_code(9), None);
        assert_eq!(Membership::from_code(0), Some(Membership::Core));
    }

    #[test]
    fn buffer_is_validated() {
        assert!(matches!(
            Grid::new([0.0; 2], 100.0, 50.0, 1.0),
            Err(TilingError::BufferTooLarge { .. })
        ));
        assert!(matches!(
            Grid::new([0.0; 2], 0.0, 0.0, 1.0),
            Err(TilingError::TileSize { .. })
        ));
        assert!(matches!(
            Grid::new([0.0; 2], 5000.0, 10.0, 1.0),
            Err(TilingError::TooLarge { .. })
        ));
        let cfg = Config::default();
        let g = Grid::from_config(&cfg, 1.0).unwrap();
        assert_eq!(g.tile_size, 150.0);
        let small = Grid::new([0.0; 2], 150.0, 9.0, 1.0).unwrap();
        let err = small
            .validate_buffer(&neighbourhood_radii(&cfg))
            .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("repopulate_max_hops") && msg.contains("--buffer-m"),
            "{msg}"
        );
        // The occlusion test's reach, with the fill's and a voxel diagonal, must fit too.
        let mut long_reach = cfg.clone();
        long_reach.compare.fov_occlusion_reach_m = 20.0;
        let msg = Grid::from_config(&long_reach, 1.0).unwrap_err().to_string();
        assert!(msg.contains("fov_occlusion_reach_m"), "{msg}");
        long_reach.compare.fov_occlusion = false;
        assert!(Grid::from_config(&long_reach, 1.0).is_ok());
        // The registration context is the largest radius when the rigid offset is large.
        let mut cfg2 = cfg.clone();
        cfg2.register.max_rigid_offset_m = 30.0;
        let err = Grid::new([0.0; 2], 150.0, 15.0, 1.0)
            .unwrap()
            .validate_buffer(&neighbourhood_radii(&cfg2))
            .unwrap_err();
        assert!(err.to_string().contains("registration context"), "{err}");
    }

    #[test]
    fn the_far_occluders_reach_must_fit_in_a_tile() {
        // 15 + 40 + 3.5 + 6 + 8.2 m past the core, plus the 30 m buffer: more than a 90 m tile.
        let mut cfg = Config::default();
        cfg.tiling.tile_size_m = 90.0;
        let e = Grid::from_config(&cfg, 1.0).unwrap_err().to_string();
        assert!(
            e.contains("fov_occlusion_far_reach_m")
                && e.contains("fov_occlusion_far_gap_m")
                && e.contains("= 72.6 m")
                && e.contains("tiling.tile_size_m"),
            "{e}"
        );
        // Twice the reach (145.3 m) is the bound with the defaults: a 145 m tile is refused.
        cfg.tiling.tile_size_m = 145.0;
        Grid::from_config(&cfg, 1.0).unwrap_err();
        // Without the far test (or in the default 150 m tiles) it fits.
        cfg.compare.fov_occlusion_far_reach_m = 11.0;
        Grid::from_config(&cfg, 1.0).unwrap();
        Grid::from_config(&Config::default(), 1.0).unwrap();
    }

    #[test]
    fn feet_grid_is_scaled() {
        let g = Grid::new([0.0; 2], 150.0, 30.0, 0.3048).unwrap();
        assert!((g.tile_size - 492.126).abs() < 1e-3);
        assert!((g.buffer_m() - 30.0).abs() < 1e-9);
    }

    #[test]
    fn placement_at_edges_and_corners() {
        let g = Grid::new([1000.0, -500.0], 100.0, 10.0, 1.0).unwrap();
        // Exactly on a grid line belongs to the upper tile.
        let p = g.place(1100.0, -450.0).unwrap();
        assert_eq!(p.owner, TileId::new(1, 0));
        assert_eq!(p.neighbours(), &[TileId::new(0, 0)]);
        // Near a corner: three neighbours.
        let p = g.place(1195.0, -405.0).unwrap();
        assert_eq!(p.owner, TileId::new(1, 0));
        assert_eq!(
            p.neighbours(),
            &[TileId::new(2, 0), TileId::new(1, 1), TileId::new(2, 1)]
        );
        // In the middle: none.
        assert!(g.place(1150.0, -450.0).unwrap().neighbours().is_empty());
        assert!(g.place(f64::NAN, 0.0).is_err());
        assert!(g.place(1e300, 0.0).is_err());
    }

    #[test]
    fn morton_is_local() {
        let mut t: Vec<TileId> = (-2..2)
            .flat_map(|y| (-2..2).map(move |x| TileId::new(x, y)))
            .collect();
        morton_order(&mut t);
        assert_eq!(
            &t[..4],
            &[
                TileId::new(-2, -2),
                TileId::new(-1, -2),
                TileId::new(-2, -1),
                TileId::new(-1, -1)
            ]
        );
        assert_eq!(morton_key(3, 0), 0b0101);
        assert_eq!(morton_key(0, 1), 0b10);
    }

    proptest! {
        #[test]
        fn owner_is_unique_and_buffer_symmetric(
            x in -1000.0f64..1000.0, y in -1000.0f64..1000.0,
            ox in -50.0f64..50.0, tile in 10.0f64..200.0, bfrac in 0.0f64..0.49,
            snap in 0u8..4,
        ) {
            let g = Grid::new([ox, 0.0], tile, tile * bfrac, 1.0).unwrap();
            // Snap some points exactly onto grid lines, where off-by-one errors live.
            let x = if snap == 0 { ox + (x / tile).round() * tile } else { x };
            let y = if snap == 1 { (y / tile).round() * tile + g.buffer } else { y };
            let p = g.place(x, y).unwrap();
            let owner = p.owner;
            let mut owners = 0;
            for dy in -2..=2 {
                for dx in -2..=2 {
                    let t = owner.offset(dx, dy);
                    if g.core_contains(t, x, y) {
                        owners += 1;
                        prop_assert_eq!(t, owner);
                    }
                    let holds = g.buffered_contains(t, x, y);
                    let listed = t == owner || p.neighbours().contains(&t);
                    prop_assert_eq!(holds, listed, "tile {} point ({}, {})", t, x, y);
                    if listed && t != owner {
                        // The membership tag recorded there leads back to the owner.
                        let m = Membership::Buffer {
                            owner_dx: (owner.ix - t.ix) as i8,
                            owner_dy: (owner.iy - t.iy) as i8,
                        };
                        prop_assert_eq!(Membership::from_code(m.code()).unwrap().owner_of(t), owner);
                    }
                }
            }
            prop_assert_eq!(owners, 1);
            prop_assert!(g.buffered_contains(owner, x, y));
            prop_assert!(p.neighbours().len() <= 3);
        }
    }
}
