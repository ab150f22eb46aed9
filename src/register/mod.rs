//! Non-rigid registration of the after traversal onto the before traversal (paper section
//! IV-A): per tile, a rigid translation then a Gaussian RBF warp ([`warp::RbfWarp`]) fitted on
//! the clamped Chamfer loss ([`loss`]), blended over the tiles into one city field
//! ([`WarpField`]).
//!
//! Data flow: the tiling hands each tile's buffered before and after points (world metres) to
//! [`register_tile`], which takes a deterministic point budget, moves both into tile-local
//! coordinates (origin at the core's min corner), pre-aligns by translation and runs the
//! configured optimiser (`fast`, `direct` or `pointnet`). The [`TileWarp`]s go into a
//! [`WarpField`], whose [`WarpField::displacement`] moves any after point (or camera centre)
//! into the before frame, continuous across tile seams.
//!
//! ```
//! use citydiff::register::{TileSpec, WarpField};
//! let f = WarpField::new(vec![]);
//! assert_eq!(f.displacement([1.0, 2.0, 3.0]), [0.0; 3]);
//! let t = TileSpec { core_min: [0.0, 0.0], core_max: [150.0, 150.0], buffer_m: 30.0 };
//! assert!(t.buffered_contains([-10.0, 5.0, 0.0]));
//! ```

// Index loops over the three coordinates read like the maths they implement.
#![allow(clippy::needless_range_loop)]

pub mod adam;
pub mod direct;
pub mod fast;
pub mod loss;
pub mod pointnet;
pub mod warp;

use crate::cloud::Cloud;
use crate::config::{Optimizer, RegisterConfig};
use direct::{HistoryPoint, WarpParams};
use loss::ChamferProblem;
use serde::{Deserialize, Serialize};
use std::time::Instant;
use warp::{GridFactors, RbfWarp};

/// Version of the serialised [`WarpField`] / [`TileWarp`] layout.
pub const WARP_FORMAT_VERSION: u32 = 1;

/// Fewest points per epoch a tile needs to be registered.
pub const MIN_TILE_POINTS: usize = 16;

/// Errors of registration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RegisterError {
    #[error("register: too few {epoch} points in tile ({count}, need {MIN_TILE_POINTS})")]
    TooFewPoints { epoch: &'static str, count: usize },
    #[error("register: bad tile extent {0:?}")]
    BadTile(TileSpec),
    /// The optimiser left a parameter or the loss non-finite (a learning rate far too large,
    /// for instance); the tile fails rather than writing a warp nothing can apply.
    #[error("register: the {optimizer} optimiser diverged ({what} is not finite){hint}")]
    Diverged {
        optimizer: &'static str,
        what: &'static str,
        /// What to change, with its leading separator; empty where no setting is to blame.
        hint: String,
    },
}

/// A tile's core bounds and buffer, world metres (xy).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TileSpec {
    pub core_min: [f64; 2],
    pub core_max: [f64; 2],
    /// Buffer around the core, metres.
    pub buffer_m: f64,
}

impl TileSpec {
    /// Buffered extent (min, max).
    pub fn buffered(&self) -> ([f64; 2], [f64; 2]) {
        let b = self.buffer_m;
        (
            [self.core_min[0] - b, self.core_min[1] - b],
            [self.core_max[0] + b, self.core_max[1] + b],
        )
    }

    /// Whether `p` lies in the buffered extent (half-open on the max side).
    pub fn buffered_contains(&self, p: [f64; 3]) -> bool {
        let (lo, hi) = self.buffered();
        p[0] >= lo[0] && p[0] < hi[0] && p[1] >= lo[1] && p[1] < hi[1]
    }

    /// Partition-of-unity weight of this tile at `p`: a smoothstep of the distance into the
    /// buffered extent over the buffer width, 1 from one buffer inside the buffered edge (the
    /// core edge) inwards, 0 on and outside the buffered edge (and for a NaN `p`): those
    /// return before the smoothstep. Continuous everywhere.
    pub fn blend_weight(&self, p: [f64; 3]) -> f64 {
        let (lo, hi) = self.buffered();
        if !(p[0] > lo[0] && p[0] < hi[0] && p[1] > lo[1] && p[1] < hi[1]) {
            return 0.0;
        }
        let ramp = self.buffer_m.max(1e-6);
        let mut w = 1.0;
        for d in 0..2 {
            let dist = (p[d] - lo[d]).min(hi[d] - p[d]);
            let t = (dist / ramp).clamp(0.0, 1.0);
            w *= t * t * (3.0 - 2.0 * t);
        }
        w
    }

    /// Squared xy distance from `p` to the core (0 inside).
    fn core_dist2(&self, p: [f64; 3]) -> f64 {
        let mut s = 0.0;
        for d in 0..2 {
            let e = (self.core_min[d] - p[d])
                .max(p[d] - self.core_max[d])
                .max(0.0);
            s += e * e;
        }
        s
    }
}

/// One tile's estimated warp: `after_world → after_world + displacement(after_world)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TileWarp {
    pub version: u32,
    pub tile: TileSpec,
    /// Tile-local origin, world metres (the core's min corner, z 0).
    pub origin: [f64; 3],
    /// Rigid translation applied before the RBF warp, metres.
    pub rigid_offset_m: [f64; 3],
    /// RBF warp in tile-local coordinates, evaluated at the translated point.
    pub warp: RbfWarp,
    /// Loss of the identity, of the translation only and of the final warp.
    pub loss_initial: f64,
    pub loss_rigid: f64,
    pub loss_final: f64,
    /// Points used per epoch (after the budget).
    pub before_points: usize,
    pub after_points: usize,
    /// Wall time of the registration, seconds.
    pub elapsed_s: f64,
    /// Loss history of the optimiser (not serialised).
    #[serde(skip)]
    pub history: Vec<HistoryPoint>,
}

impl TileWarp {
    /// A registered `tile` with the given rigid offset and warp, its origin the core's min
    /// corner, and no losses, counts or history (tests that need a warp, not a fit).
    #[cfg(test)]
    pub(crate) fn unfitted(tile: TileSpec, rigid_offset_m: [f64; 3], warp: RbfWarp) -> Self {
        TileWarp {
            version: WARP_FORMAT_VERSION,
            origin: [tile.core_min[0], tile.core_min[1], 0.0],
            tile,
            rigid_offset_m,
            warp,
            loss_initial: 0.0,
            loss_rigid: 0.0,
            loss_final: 0.0,
            before_points: 0,
            after_points: 0,
            elapsed_s: 0.0,
            history: vec![],
        }
    }

    /// This tile's displacement at world `p`, metres, by the direct sum over its bases
    /// ([`RbfWarp::displacement`]). [`WarpField`] evaluates a grid warp through its
    /// [`GridFactors`] instead, which agree with this to rounding, not bit for bit.
    pub fn displacement(&self, p: [f64; 3]) -> [f64; 3] {
        self.displacement_with(None, p)
    }

    /// [`displacement`](Self::displacement), through `grid` (this warp's factors) if given.
    fn displacement_with(&self, grid: Option<&GridFactors>, p: [f64; 3]) -> [f64; 3] {
        let t = self.rigid_offset_m;
        let local = [
            p[0] - self.origin[0] + t[0],
            p[1] - self.origin[1] + t[1],
            p[2] - self.origin[2] + t[2],
        ];
        let d = match grid {
            Some(g) => g.displacement(&self.warp, local),
            None => self.warp.displacement(local),
        };
        [t[0] + d[0], t[1] + d[1], t[2] + d[2]]
    }
}

/// The city's warp: the tiles' warps blended with partition-of-unity weights, so a point's
/// displacement does not depend on which tile saw it and is continuous across seams.
/// Build it with [`WarpField::new`] (or deserialise it) and do not change `tiles` afterwards:
/// the lookup index is built from them on first use.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WarpField {
    pub version: u32,
    pub tiles: Vec<TileWarp>,
    /// Which tiles' buffered extents meet each cell of a coarse grid, built on first use: a
    /// point looks only at the few tiles that can weigh on it, not at every tile of the city.
    #[serde(skip)]
    index: std::sync::OnceLock<FieldIndex>,
}

/// Tiles by coarse grid cell (the cell half as large as the largest buffered tile, so a tile
/// meets at most nine cells, and a cell the extents of about four tiles of a grid rather than
/// nine, each of which a point there would weigh); tile indices ascending, so sums run in the
/// same order as over all tiles and give the same bits.
#[derive(Debug, Clone, Default, PartialEq)]
struct FieldIndex {
    cell_m: f64,
    cells: std::collections::HashMap<
        (i64, i64),
        Vec<u32>,
        std::hash::BuildHasherDefault<crate::tiling::VoxelHasher>,
    >,
    /// Per tile, its warp's factors where it has a grid's (see [`GridFactors`]).
    grids: Vec<Option<GridFactors>>,
}

impl FieldIndex {
    fn build(tiles: &[TileWarp]) -> Self {
        let cell_m = tiles
            .iter()
            .map(|t| {
                let (lo, hi) = t.tile.buffered();
                (hi[0] - lo[0]).max(hi[1] - lo[1])
            })
            .fold(0.0f64, f64::max)
            / 2.0;
        let mut index = FieldIndex {
            cell_m,
            cells: Default::default(),
            grids: tiles.iter().map(|t| GridFactors::of(&t.warp)).collect(),
        };
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return index;
        }
        for (i, t) in tiles.iter().enumerate() {
            let (lo, hi) = t.tile.buffered();
            let (x0, y0) = index.cell([lo[0], lo[1], 0.0]);
            let (x1, y1) = index.cell([hi[0], hi[1], 0.0]);
            for cx in x0..=x1 {
                for cy in y0..=y1 {
                    index.cells.entry((cx, cy)).or_default().push(i as u32);
                }
            }
        }
        index
    }

    fn cell(&self, p: [f64; 3]) -> (i64, i64) {
        (
            (p[0] / self.cell_m).floor() as i64,
            (p[1] / self.cell_m).floor() as i64,
        )
    }
}

impl PartialEq for WarpField {
    /// The warps; the lookup index is a cache.
    fn eq(&self, other: &Self) -> bool {
        self.version == other.version && self.tiles == other.tiles
    }
}

impl WarpField {
    pub fn new(tiles: Vec<TileWarp>) -> Self {
        WarpField {
            version: WARP_FORMAT_VERSION,
            tiles,
            index: std::sync::OnceLock::new(),
        }
    }

    /// Blended displacement at world `p`, metres. Outside every buffered extent the nearest
    /// tile's warp is used; with no tiles the displacement is zero.
    pub fn displacement(&self, p: [f64; 3]) -> [f64; 3] {
        let mut acc = [0.0; 3];
        let mut wsum = 0.0;
        let index = self.index.get_or_init(|| FieldIndex::build(&self.tiles));
        let near: &[u32] = if index.cell_m > 0.0 {
            index
                .cells
                .get(&index.cell(p))
                .map_or(&[], |v| v.as_slice())
        } else {
            &[]
        };
        // A tile weighs on p only strictly inside its buffered extent, which lies in the
        // cells the index lists it under.
        for &i in near {
            let (t, grid) = (&self.tiles[i as usize], index.grids[i as usize].as_ref());
            let w = t.tile.blend_weight(p);
            if w > 0.0 {
                let d = t.displacement_with(grid, p);
                for k in 0..3 {
                    acc[k] += w * d[k];
                }
                wsum += w;
            }
        }
        if wsum > 0.0 {
            return [acc[0] / wsum, acc[1] / wsum, acc[2] / wsum];
        }
        self.tiles
            .iter()
            .zip(&index.grids)
            .min_by(|a, b| a.0.tile.core_dist2(p).total_cmp(&b.0.tile.core_dist2(p)))
            .map(|(t, grid)| t.displacement_with(grid.as_ref(), p))
            .unwrap_or([0.0; 3])
    }

    /// `p` moved by the field.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let d = self.displacement(p);
        [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
    }

    /// Every point of `xyz` moved by the field, in parallel (each point on its own: the same
    /// bits in any order).
    pub fn apply_all(&self, xyz: &mut [[f64; 3]]) {
        use rayon::prelude::*;
        xyz.par_iter_mut().for_each(|p| *p = self.apply(*p));
    }
}

/// Deterministic budget subsample: the `budget` points of smallest hash of their point id
/// (independent of input order), tile-local, sorted by id.
fn budget_points(cloud: &Cloud, tile: &TileSpec, origin: [f64; 3], budget: usize) -> Vec<[f64; 3]> {
    let mut v: Vec<(u64, u64, [f64; 3])> = cloud
        .xyz
        .iter()
        .zip(&cloud.point_id)
        .filter(|(p, _)| tile.buffered_contains(**p))
        .map(|(p, &id)| {
            let h = xxhash_rust::xxh3::xxh3_64(&id.to_le_bytes());
            (
                h,
                id,
                [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]],
            )
        })
        .collect();
    if v.len() > budget && budget > 0 {
        v.select_nth_unstable_by(budget - 1, |a, b| (a.0, a.1).cmp(&(b.0, b.1)));
        v.truncate(budget);
    }
    v.sort_by_key(|e| e.1);
    v.into_iter().map(|e| e.2).collect()
}

/// Registers one tile: `before` and `after` in world metres (points outside the buffered
/// extent are ignored). See the module docs.
pub fn register_tile(
    before: &Cloud,
    after: &Cloud,
    tile: &TileSpec,
    cfg: &RegisterConfig,
) -> Result<TileWarp, RegisterError> {
    let start = Instant::now();
    let ok = |v: f64| v.is_finite();
    if !(tile.core_max[0] > tile.core_min[0]
        && tile.core_max[1] > tile.core_min[1]
        && tile.buffer_m >= 0.0
        && tile.core_min.iter().chain(&tile.core_max).all(|v| ok(*v)))
    {
        return Err(RegisterError::BadTile(*tile));
    }
    let origin = [tile.core_min[0], tile.core_min[1], 0.0];
    let b = budget_points(before, tile, origin, cfg.point_budget);
    let a = budget_points(after, tile, origin, cfg.point_budget);
    if b.len() < MIN_TILE_POINTS {
        return Err(RegisterError::TooFewPoints {
            epoch: "before",
            count: b.len(),
        });
    }
    if a.len() < MIN_TILE_POINTS {
        return Err(RegisterError::TooFewPoints {
            epoch: "after",
            count: a.len(),
        });
    }
    let (nb, na) = (b.len(), a.len());
    let (lo, hi) = tile.buffered();
    let lo_l = [lo[0] - origin[0], lo[1] - origin[1]];
    let hi_l = [hi[0] - origin[0], hi[1] - origin[1]];
    let side = (cfg.basis_points as f64).sqrt().round().max(1.0) as usize;
    let params = WarpParams::grid(lo_l, hi_l, side);

    let prob0 = ChamferProblem::new(b, a, cfg.delta_reg_m2, cfg.lambda_reg);
    let zero = RbfWarp::zero(params.grid.clone(), vec![params.spacing_m; params.len()]);
    let loss_initial = prob0.evaluate(&zero, None).total();
    let t = if cfg.optimizer == Optimizer::None {
        [0.0; 3]
    } else {
        fast::rigid_translation(&prob0, cfg.max_rigid_offset_m, cfg.delta_reg_m2)
    };
    let moved: Vec<[f64; 3]> = prob0
        .after
        .iter()
        .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
        .collect();
    let prob = prob0.with_after(moved);
    let (warp, history) = match cfg.optimizer {
        Optimizer::None => (zero.clone(), Vec::new()),
        Optimizer::Fast => fast::optimise_fast(&prob, &params.grid, params.spacing_m),
        Optimizer::Direct => direct::optimise_direct(&prob, &params, cfg.steps, cfg.learning_rate),
        Optimizer::Pointnet => {
            let center = [0.5 * (lo_l[0] + hi_l[0]), 0.5 * (lo_l[1] + hi_l[1])];
            let half = 0.5 * (hi_l[0] - lo_l[0]).max(hi_l[1] - lo_l[1]);
            pointnet::optimise_pointnet(&prob, &params, cfg.steps, cfg.learning_rate, center, half)
        }
    };
    // The loss after the translation. The fast solver's first iterate is the zero warp, and
    // its loss is this one, from the same searches; no translation leaves the first loss.
    let loss_rigid = match (cfg.optimizer, history.first()) {
        (Optimizer::Fast, Some(first)) => first.loss,
        _ if t == [0.0; 3] => loss_initial,
        _ => prob.evaluate(&zero, None).total(),
    };
    let loss_final = history.last().map(|h| h.loss).unwrap_or(loss_rigid);
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let non_finite = if !finite(&[loss_rigid, loss_final]) {
        Some("the loss")
    } else if !(finite(&warp.sigmas)
        && warp.centers.iter().all(|c| finite(c))
        && warp.weights.iter().all(|w| finite(w)))
    {
        Some("a warp parameter")
    } else {
        None
    };
    if let Some(what) = non_finite {
        let hint = match cfg.optimizer {
            Optimizer::Direct | Optimizer::Pointnet => format!(
                "; lower register.learning_rate (now {:e})",
                cfg.learning_rate
            ),
            Optimizer::Fast | Optimizer::None => String::new(),
        };
        return Err(RegisterError::Diverged {
            optimizer: cfg.optimizer.name(),
            what,
            hint,
        });
    }
    Ok(TileWarp {
        version: WARP_FORMAT_VERSION,
        tile: *tile,
        origin,
        rigid_offset_m: t,
        warp,
        loss_initial,
        loss_rigid,
        loss_final,
        before_points: nb,
        after_points: na,
        elapsed_s: start.elapsed().as_secs_f64(),
        history,
    })
}

#[cfg(test)]
mod tests;
