//! Ground classification (issue 6, item 1): ground points take no part in the comparison.
//!
//! Where it sits: stage 1 of [`super::compare_clouds`], on each epoch first: the points it
//! keeps go on to the normals and the response. Its fitted surface also gives each kept
//! point its height above the ground, which the crown threshold, the tall changes' range
//! and the fill's crown range read.
//!
//! Street-level SfM and mobile LiDAR see the ground around every object, so the ground is the
//! lower envelope of the cloud once objects narrower than a window are taken out. The
//! classifier:
//!
//! 1. bins the points into square cells of `cell_m` and keeps each cell's lowest z;
//! 2. applies a grey-scale *opening* to that grid of minima (erosion then dilation over a
//!    `(2r+1)^2`-cell window, empty cells ignored): anything narrower than the window
//!    (vehicles, barriers, poles, people) vanishes from the surface, while a planar slope is
//!    kept exactly (erosion lowers a ramp by the same amount that dilation raises it again);
//! 3. limits the opened surface's slope: each cell takes at most the height of any opened
//!    cell within `slope_reach_m`, plus `max_slope` times their distance (a grey-scale
//!    erosion by a cone). Terrain no steeper than `max_slope` is kept exactly; a flat roof
//!    wider than the window whose surroundings hold no lower point (a data gap, a demolished
//!    neighbour, an airborne scan's roofs beside a street) would otherwise pass the opening
//!    as ground, and is lowered to the ground it stands on;
//! 4. smooths that surface by a least-squares plane over the `3x3` cell neighbourhood,
//!    evaluated at the point (so the surface is continuous across cell edges);
//! 5. labels a point ground when it lies at most `height_m` above that surface.
//!
//! The height threshold (0.25 m by default) lies below the sills of vehicles (~0.3 m) and
//! the feet of barriers sit on the ground only over their first centimetres, so their lower
//! parts are kept; SfM noise on the road (a few cm) stays well inside it. Objects wider than
//! the window (buildings) keep their own floor in the surface, which is right: a facade's
//! lowest points are at ground level anyway.

use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::BuildHasherDefault;

use super::keybox::{floor_i64, KeyBox};
use crate::tiling::VoxelHasher;

/// Parameters of [`classify_ground`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundParams {
    /// Side of a grid cell, metres.
    pub cell_m: f64,
    /// Half-width of the opening window, metres (objects narrower than twice this vanish).
    pub window_m: f64,
    /// Largest height above the fitted surface of a ground point, metres.
    pub height_m: f64,
    /// Steepest rise of the ground, metres per metre (infinite: no limit).
    pub max_slope: f64,
    /// How far the slope limit looks for lower ground, metres (0: no limit).
    pub slope_reach_m: f64,
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams {
            cell_m: 1.0,
            window_m: 5.0,
            height_m: 0.25,
            max_slope: 50f64.to_radians().tan(),
            slope_reach_m: 10.0,
        }
    }
}

/// Ground flags of `points` (world coordinates; x, y in metres of a projected CRS).
pub fn classify_ground(points: &[[f64; 3]], params: &GroundParams) -> Vec<bool> {
    classify_ground_heights(points, params).0
}

/// [`classify_ground`]'s flags with each point's height above the fitted surface (NaN where
/// the surface has no value).
pub fn classify_ground_heights(
    points: &[[f64; 3]],
    params: &GroundParams,
) -> (Vec<bool>, Vec<f32>) {
    let surface = GroundSurface::fit(points, params);
    surface
        .heights(points)
        .into_iter()
        .zip(points)
        .map(|(g, p)| match g {
            Some(g) => (p[2] - g <= params.height_m, (p[2] - g) as f32),
            None => (false, f32::NAN),
        })
        .unzip()
}

/// The opened surface with its slope limited ([`GroundParams::max_slope`] over
/// [`GroundParams::slope_reach_m`]): each occupied cell takes the least, over the opened cells
/// within the reach (itself included), of their height plus the slope times their distance
/// (centre to centre). Where the terrain is no steeper than the slope the surface is
/// unchanged, bit for bit.
fn limit_slope(opened: Cells, cells: &[[i64; 2]], params: &GroundParams) -> Cells {
    let reach = (params.slope_reach_m / params.cell_m.max(1e-3)).floor();
    if !(params.max_slope.is_finite() && params.max_slope >= 0.0 && reach >= 1.0) {
        return opened;
    }
    let r = reach.min(1024.0) as i64;
    let rise_per_cell = params.max_slope * params.cell_m;
    // The disc's offsets, nearest first, with what the slope allows over each.
    let mut offsets: Vec<(i64, i64, f64)> = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let d_sq = dx * dx + dy * dy;
            if d_sq > 0 && d_sq <= r * r {
                offsets.push((dx, dy, rise_per_cell * (d_sq as f64).sqrt()));
            }
        }
    }
    offsets.sort_by(|a, b| a.2.total_cmp(&b.2).then((a.1, a.0).cmp(&(b.1, b.0))));
    // No cell is lower than this: once the rise alone lifts it to a cell's value, no
    // farther offset can lower that cell (a flat tile stops after a few cells).
    let lowest = cells
        .iter()
        .filter_map(|&c| opened.get(c))
        .fold(f64::INFINITY, f64::min);
    let values: Vec<f64> = cells
        .par_iter()
        .map(|&[cx, cy]| {
            let mut v = opened.get([cx, cy]).unwrap_or(f64::INFINITY);
            for &(dx, dy, rise) in &offsets {
                if lowest + rise >= v {
                    break;
                }
                let (Some(x), Some(y)) = (cx.checked_add(dx), cy.checked_add(dy)) else {
                    continue;
                };
                if let Some(z) = opened.get([x, y]) {
                    // (A non-finite height never lowers the surface.)
                    if z + rise < v {
                        v = z + rise;
                    }
                }
            }
            v
        })
        .collect();
    opened.like(cells, values)
}

/// Second test of the ground candidates: a candidate stays ground only if its PCA normal
/// over its `k` nearest neighbours (in all of `points`) is within `max_tilt_deg` of
/// vertical, or its neighbourhood is degenerate. This takes the foot of facades, walls and
/// vehicle sides (vertical surfaces that reach into the height band) out of the ground.
/// `tree` is a tree over `points`.
pub fn refine_by_normals(
    points: &[[f64; 3]],
    tree: &super::knn::LocalTree,
    flags: &mut [bool],
    k: usize,
    max_tilt_deg: f64,
) {
    let cos_min = max_tilt_deg.to_radians().cos();
    // In the tree's leaf order: neighbouring queries share their tree paths in the cache.
    let cand: Vec<usize> = tree.leaf_order().filter(|&i| flags[i]).collect();
    let verdict: Vec<bool> = cand
        .par_iter()
        .map(|&i| {
            super::normals::neighbourhood_normal(points, tree, points[i], k, 1.0)
                .is_none_or(|n| n[2].abs() >= cos_min)
        })
        .collect();
    for (&i, v) in cand.iter().zip(verdict) {
        flags[i] = v;
    }
}

/// The fitted ground surface: opened cell minima on a grid, and the plane of each occupied
/// cell fitted over them.
pub struct GroundSurface {
    cell_m: f64,
    origin: [f64; 2],
    opened: Cells,
    planes: Cells<Plane>,
}

/// One value per occupied grid cell: a dense array over the occupied cells' bounding box
/// where that box is small against the number of points (a tile), else a hash map
/// (scattered clouds, whose box would be mostly empty), so memory stays within a few times
/// the points' own either way (a dense box holds at most two cells per point plus 65,536:
/// 16 bytes per point of heights, 64 of planes, against a point's 24).
enum Cells<T: Slot = f64> {
    /// Over the box; [`Slot::EMPTY`] marks a cell without a value.
    Dense(KeyBox<2>, Vec<T>),
    Sparse(HashMap<[i64; 2], T, BuildHasherDefault<VoxelHasher>>),
}

/// A value a dense [`Cells`] holds, with the one that marks an empty cell.
trait Slot: Copy {
    const EMPTY: Self;
    fn is_empty(&self) -> bool;
}

impl Slot for f64 {
    const EMPTY: f64 = f64::NAN;
    fn is_empty(&self) -> bool {
        self.is_nan()
    }
}

impl<T: Slot> Cells<T> {
    /// Room for `cells` (one per finite point, repeats allowed), no value set yet: dense
    /// when their box holds at most twice as many cells as there are points (plus 65,536),
    /// so it never takes more than a few times the points' own memory.
    fn for_cells(cells: impl IntoIterator<Item = [i64; 2]>) -> Self {
        match KeyBox::fitting(cells, 2, 1 << 16) {
            Some(b) => Cells::Dense(b, vec![T::EMPTY; b.len()]),
            None => Cells::Sparse(HashMap::default()),
        }
    }

    /// The cells that hold a value, sorted.
    fn occupied(&self) -> Vec<[i64; 2]> {
        let mut cells: Vec<[i64; 2]> = match self {
            Cells::Dense(b, values) => (0..b.len())
                .filter(|&i| !values[i].is_empty())
                .map(|i| b.key(i))
                .collect(),
            Cells::Sparse(m) => m.keys().copied().collect(),
        };
        cells.sort_unstable();
        cells
    }

    /// `values[i]` for `cells[i]`, in a grid of the same shape as `self`.
    fn like<U: Slot>(&self, cells: &[[i64; 2]], values: Vec<U>) -> Cells<U> {
        let mut out = match self {
            Cells::Dense(b, _) => Cells::Dense(*b, vec![U::EMPTY; b.len()]),
            Cells::Sparse(m) => Cells::Sparse(HashMap::with_capacity_and_hasher(
                m.len(),
                Default::default(),
            )),
        };
        for (&c, v) in cells.iter().zip(values) {
            out.set(c, v);
        }
        out
    }

    #[inline]
    fn get(&self, c: [i64; 2]) -> Option<T> {
        match self {
            Cells::Dense(b, values) => b.index(&c).map(|i| values[i]).filter(|v| !v.is_empty()),
            Cells::Sparse(m) => m.get(&c).copied(),
        }
    }

    /// Sets the value of `c`, which must lie in the grid's box when dense.
    fn set(&mut self, c: [i64; 2], v: T) {
        match self {
            Cells::Dense(b, values) => {
                values[b.index(&c).expect("a cell of the grid's box")] = v;
            }
            Cells::Sparse(m) => {
                m.insert(c, v);
            }
        }
    }
}

impl Cells {
    /// The plane (see [`Plane`]) fitted over the values of the 3x3 cells around `cell` (the
    /// opened minima, in a [`GroundSurface`]); `None` when none of them holds one. Fewer
    /// than four cells give their mean (up to three centres of a 3x3 block may lie on a
    /// line; four never do).
    fn plane(&self, [cx, cy]: [i64; 2]) -> Option<Plane> {
        // The normal equations in integer cell offsets: their matrix is exact, and so is
        // the determinant (never zero from four cells on; tested all the same).
        let mut s = [[0i64; 3]; 3];
        let mut t = [0.0f64; 3];
        for dy in -1..=1i64 {
            for dx in -1..=1i64 {
                let (Some(nx), Some(ny)) = (cx.checked_add(dx), cy.checked_add(dy)) else {
                    continue;
                };
                if let Some(z) = self.get([nx, ny]) {
                    let row = [1, dx, dy];
                    for a in 0..3 {
                        for b in 0..3 {
                            s[a][b] += row[a] * row[b];
                        }
                        t[a] += row[a] as f64 * z;
                    }
                }
            }
        }
        let n = s[0][0];
        if n == 0 {
            return None;
        }
        let mean = t[0] / n as f64;
        let flat = Plane {
            a: mean,
            b: 0.0,
            c: 0.0,
            mean,
        };
        // The adjugate (integer) over the determinant solves the symmetric system.
        let cof = |r: [usize; 2], c: [usize; 2]| {
            s[r[0]][c[0]] * s[r[1]][c[1]] - s[r[0]][c[1]] * s[r[1]][c[0]]
        };
        let adj = [
            [
                cof([1, 2], [1, 2]),
                -cof([0, 2], [1, 2]),
                cof([0, 1], [1, 2]),
            ],
            [
                -cof([1, 2], [0, 2]),
                cof([0, 2], [0, 2]),
                -cof([0, 1], [0, 2]),
            ],
            [
                cof([1, 2], [0, 1]),
                -cof([0, 2], [0, 1]),
                cof([0, 1], [0, 1]),
            ],
        ];
        let det = s[0][0] * adj[0][0] + s[0][1] * adj[1][0] + s[0][2] * adj[2][0];
        if n < 4 || det == 0 {
            return Some(flat);
        }
        let sol: [f64; 3] = std::array::from_fn(|r| {
            (adj[r][0] as f64 * t[0] + adj[r][1] as f64 * t[1] + adj[r][2] as f64 * t[2])
                / det as f64
        });
        if !sol.iter().all(|v| v.is_finite()) {
            return Some(flat);
        }
        Some(Plane {
            a: sol[0],
            b: sol[1],
            c: sol[2],
            mean,
        })
    }
}

/// The smoothed surface over one cell: `z = a + b u + c v` at offsets `(u, v)` from the
/// cell's centre, in cells, bounded to `mean ± 2` cells (the mean of the neighbourhood's
/// minima) so that an ill-conditioned fit cannot run away. A neighbourhood too small for a
/// plane has `b = c = 0` and `a = mean`: the mean itself.
#[derive(Debug, Clone, Copy)]
struct Plane {
    a: f64,
    b: f64,
    c: f64,
    mean: f64,
}

impl Slot for Plane {
    const EMPTY: Plane = Plane {
        a: f64::NAN,
        b: 0.0,
        c: 0.0,
        mean: f64::NAN,
    };
    fn is_empty(&self) -> bool {
        self.mean.is_nan()
    }
}

impl Plane {
    /// The height at `(u, v)`; `reach_m` is the bound's half-width (two cells, metres).
    #[inline]
    fn at(&self, u: f64, v: f64, reach_m: f64) -> f64 {
        (self.a + self.b * u + self.c * v).clamp(self.mean - reach_m, self.mean + reach_m)
    }
}

impl GroundSurface {
    /// Fits the surface to `points`.
    pub fn fit(points: &[[f64; 3]], params: &GroundParams) -> Self {
        let cell_m = params.cell_m.max(1e-3);
        // Cells at world multiples of cell_m, so that overlapping tiles bin alike.
        let origin = [0.0; 2];
        let key = |p: &[f64; 3]| {
            [
                floor_i64((p[0] - origin[0]) / cell_m),
                floor_i64((p[1] - origin[1]) / cell_m),
            ]
        };
        let finite = |p: &&[f64; 3]| p.iter().all(|c| c.is_finite());
        // The occupied cells' box first, then each cell's lowest z, in the points' order.
        let mut minima = Cells::for_cells(points.iter().filter(finite).map(key));
        for p in points.iter().filter(finite) {
            let c = key(p);
            let m = minima.get(c).unwrap_or(f64::INFINITY);
            minima.set(c, m.min(p[2]));
        }
        let cells = minima.occupied();
        let r = (params.window_m / cell_m).round().max(0.0) as i64;
        let filter = |src: &Cells, take_min: bool| -> Cells {
            // Separable: rows then columns (exact for min/max over a square window).
            let pass = |src: &Cells, dx: i64, dy: i64| {
                let values: Vec<f64> = cells
                    .par_iter()
                    .map(|&[cx, cy]| {
                        let mut v = if take_min {
                            f64::INFINITY
                        } else {
                            f64::NEG_INFINITY
                        };
                        for t in -r..=r {
                            let at = cx.checked_add(t * dx).zip(cy.checked_add(t * dy));
                            if let Some(z) = at.and_then(|(x, y)| src.get([x, y])) {
                                if z.is_finite() {
                                    v = if take_min { v.min(z) } else { v.max(z) };
                                }
                            }
                        }
                        v
                    })
                    .collect();
                src.like(&cells, values)
            };
            let rows = pass(src, 1, 0);
            pass(&rows, 0, 1)
        };
        let eroded = filter(&minima, true);
        let mut opened = filter(&eroded, false);
        // The opening never rises above the data: clamp to each cell's own minimum.
        for &c in &cells {
            if let (Some(v), Some(m)) = (opened.get(c), minima.get(c)) {
                opened.set(c, v.min(m));
            }
        }
        let opened = limit_slope(opened, &cells, params);
        // Each occupied cell's plane, fitted once for all the points in it.
        let planes: Vec<Plane> = cells
            .par_iter()
            .map(|&c| opened.plane(c).expect("an occupied cell has a plane"))
            .collect();
        GroundSurface {
            cell_m,
            origin,
            planes: opened.like(&cells, planes),
            opened,
        }
    }

    /// Ground height under (x, y): a least-squares plane through the opened minima of the
    /// 3x3 cells around the point's cell, evaluated at the point; `None` far from any data
    /// or at a non-finite position.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let (cell, [u, v]) = self.cell_of(x, y)?;
        // A place off the occupied cells (no point of the fit in it) finds its plane the
        // long way.
        let plane = self.planes.get(cell).or_else(|| self.opened.plane(cell))?;
        Some(plane.at(u, v, 2.0 * self.cell_m))
    }

    /// The cell under (x, y) and the offset of the point from its centre, in cells.
    #[inline]
    fn cell_of(&self, x: f64, y: f64) -> Option<([i64; 2], [f64; 2])> {
        let fx = (x - self.origin[0]) / self.cell_m;
        let fy = (y - self.origin[1]) / self.cell_m;
        if !(fx.is_finite() && fy.is_finite()) {
            return None;
        }
        let (cx, cy) = (fx.floor(), fy.floor());
        Some(([cx as i64, cy as i64], [fx - cx - 0.5, fy - cy - 0.5]))
    }

    /// [`height_at`](Self::height_at) of every point.
    fn heights(&self, points: &[[f64; 3]]) -> Vec<Option<f64>> {
        points
            .par_iter()
            .map(|p| self.height_at(p[0], p[1]))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sloping street (3 % grade) sampled every 0.25 m with a car (box 4.5 x 1.8 x 1.5 m,
    /// sills at 0.3 m) and a 1 m barrier on it.
    #[test]
    fn street_with_a_car_and_a_barrier() {
        let mut pts = Vec::new();
        let mut truth = Vec::new();
        let g = |x: f64, _y: f64| 15.0 + 0.03 * x;
        let mut h = 12345u64;
        let mut noise = || {
            h = h
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((h >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.04
        };
        for i in 0..160 {
            for j in 0..60 {
                let (x, y) = (370_000.0 + i as f64 * 0.25, 143_000.0 + j as f64 * 0.25);
                let in_car = (x - 370_018.0).abs() < 2.25 && (y - 143_007.0).abs() < 0.9;
                if !in_car {
                    pts.push([x, y, g(x - 370_000.0, y) + noise()]);
                    truth.push(true);
                }
            }
        }
        // Car sides and top.
        for i in 0..=18 {
            for k in 0..=6 {
                let x = 370_015.75 + i as f64 * 0.25;
                let z = g(x - 370_000.0, 0.0) + 0.3 + k as f64 * 0.2;
                for y in [143_006.1, 143_007.9] {
                    pts.push([x, y, z]);
                    truth.push(false);
                }
            }
        }
        // Barrier along y = 143 012 from x = 10..30 m, 0.05 m above the road to 1 m.
        for i in 0..80 {
            for k in 0..8 {
                let x = 370_010.0 + i as f64 * 0.25;
                pts.push([x, 143_012.0, g(x - 370_000.0, 0.0) + 0.05 + k as f64 * 0.13]);
                truth.push(false);
            }
        }
        let flags = classify_ground(&pts, &GroundParams::default());
        let (mut tp, mut fp, mut fn_) = (0, 0, 0);
        let mut car_kept = 0;
        let mut car = 0;
        for (i, (&f, &t)) in flags.iter().zip(&truth).enumerate() {
            match (t, f) {
                (true, true) => tp += 1,
                (false, true) => fp += 1,
                (true, false) => fn_ += 1,
                _ => {}
            }
            let p = pts[i];
            if !t && (p[1] - 143_007.0).abs() < 1.0 {
                car += 1;
                car_kept += usize::from(!f);
            }
        }
        let precision = tp as f64 / (tp + fp) as f64;
        let recall = tp as f64 / (tp + fn_) as f64;
        assert!(recall > 0.99, "recall {recall}");
        assert!(precision > 0.98, "precision {precision} ({fp} false)");
        assert_eq!(car_kept, car, "every car point, sills included, is kept");
    }

    /// A sloping plane is its own surface, whatever the point's place in its cell, and the
    /// per-cell planes of `heights` give exactly what `height_at` gives; a strip one cell
    /// wide (collinear centres) takes the mean of its cells.
    #[test]
    fn planes_reproduce_a_slope_and_match_height_at() {
        let g = |x: f64, y: f64| 12.0 + 0.04 * (x - 600_000.0) - 0.03 * (y - 5_000_000.0);
        let mut pts = Vec::new();
        for i in 0..120 {
            for j in 0..120 {
                let (x, y) = (600_000.0 + i as f64 * 0.25, 5_000_000.0 + j as f64 * 0.25);
                pts.push([x, y, g(x, y)]);
            }
        }
        let params = GroundParams {
            window_m: 0.0,
            ..GroundParams::default()
        };
        let surface = GroundSurface::fit(&pts, &params);
        let heights = surface.heights(&pts);
        for (p, h) in pts.iter().zip(&heights) {
            let at = surface.height_at(p[0], p[1]);
            assert_eq!(h.map(f64::to_bits), at.map(f64::to_bits), "at {p:?}");
            // The cached plane is the one fitted on the spot.
            let (cell, [u, v]) = surface.cell_of(p[0], p[1]).unwrap();
            let direct = surface
                .opened
                .plane(cell)
                .map(|pl| pl.at(u, v, 2.0 * surface.cell_m));
            assert_eq!(direct.map(f64::to_bits), at.map(f64::to_bits), "at {p:?}");
            // Each cell's minimum is its lowest corner's sample, a fixed offset below the
            // plane through the centres: the fit recovers the slope itself exactly.
            let inner = (600_001.0..600_029.0).contains(&p[0])
                && (5_000_001.0..5_000_029.0).contains(&p[1]);
            if inner {
                let lowest = g(p[0].floor(), p[1].floor() + 0.75);
                let centre = g(p[0].floor() + 0.5, p[1].floor() + 0.5);
                let expect = g(p[0], p[1]) - (centre - lowest);
                assert!(
                    (at.unwrap() - expect).abs() < 1e-9,
                    "at {p:?}: {at:?} vs {expect}"
                );
            }
        }
        // One row of cells: the centres are collinear, the height is the mean of three.
        let strip: Vec<[f64; 3]> = (0..40)
            .map(|i| [700_000.0 + i as f64 * 0.25, 10.5, (i / 4) as f64])
            .collect();
        let surface = GroundSurface::fit(&strip, &params);
        assert_eq!(surface.height_at(700_004.5, 10.5), Some(4.0));
        assert_eq!(surface.heights(&strip)[18], Some(4.0));
    }

    /// The dense grid of a tile and the hash map of a scattered cloud give the same surface:
    /// one far outlier sends the same points down the hash-map path.
    #[test]
    fn dense_and_sparse_cells_fit_the_same_surface() {
        use crate::synth::rng::hash_unit;
        let mut pts = Vec::new();
        for i in 0..4000 {
            let u = |axis| hash_unit(99, i, axis, 0);
            let (x, y) = (500_000.0 + u(0) * 60.0, 4_000_000.0 + u(1) * 40.0);
            // A bumpy ground with a few raised blocks.
            let block = if (x as i64 / 7) % 3 == 0 { 1.5 } else { 0.0 };
            pts.push([x, y, 20.0 + 0.02 * (x - 500_000.0) + block * u(2)]);
        }
        let params = GroundParams::default();
        let dense = GroundSurface::fit(&pts, &params);
        assert!(matches!(dense.opened, Cells::Dense(..)));
        let mut scattered = pts.clone();
        scattered.push([9_000_000.0, -3_000_000.0, 5.0]);
        let sparse = GroundSurface::fit(&scattered, &params);
        assert!(matches!(sparse.opened, Cells::Sparse(_)));
        for p in &pts {
            let (a, b) = (dense.height_at(p[0], p[1]), sparse.height_at(p[0], p[1]));
            assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits), "at {p:?}");
            assert!(a.is_some());
        }
        assert_eq!(dense.height_at(0.0, 0.0), None);
        // Far and non-finite queries find no cell (and do not overflow the cell arithmetic).
        for q in [1e300, -1e300, f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
            for s in [&dense, &sparse] {
                assert_eq!(s.height_at(q, 4_000_010.0), None);
                assert_eq!(s.height_at(500_010.0, q), None);
            }
        }
        let local: Vec<[f64; 3]> = pts.iter().map(|p| [p[0] - 500_030.0, p[1], p[2]]).collect();
        let flags = classify_ground(
            &[
                local.as_slice(),
                &[[f64::INFINITY, 4_000_010.0, 0.0], [1e300, 4e6, 1.0]],
            ]
            .concat(),
            &params,
        );
        let local_dense = GroundSurface::fit(&local, &params);
        assert!(matches!(local_dense.opened, Cells::Dense(..)));
        for q in [1e300, -1e300, f64::INFINITY, f64::NAN] {
            assert_eq!(local_dense.height_at(q, 4_000_010.0), None);
        }
        // The infinite point has no ground under it; the lone far one is its own ground.
        assert_eq!(flags[local.len()..], [false, true]);
        assert_eq!(
            sparse
                .height_at(9_000_000.5, -2_999_999.5)
                .map(f64::to_bits),
            Some(5.0f64.to_bits())
        );
    }

    /// A strip of flat roof 12 m up and 4 m from a street, with a data gap around it (what
    /// an airborne scan leaves of a block demolished with nothing scanned in its place):
    /// the opening alone takes the roof, whose window holds no lower point, for ground; the
    /// slope limit lowers the surface there to the street's plus the slope over the
    /// distance, so the roof is not ground. The street stays ground, a ramp keeps its surface
    /// bit for bit, and without the limit the roof is ground. (A roof
    /// farther from lower ground than its height over the slope, 10 m here, stays ground:
    /// the limit cannot tell it from a plateau.)
    #[test]
    fn a_roof_beside_a_data_gap_is_not_ground() {
        let mut pts = Vec::new();
        let (mut roof, mut street) = (Vec::new(), Vec::new());
        for i in 0..120 {
            for j in 0..120 {
                let (x, y) = (370_000.0 + i as f64 * 0.5, 143_000.0 + j as f64 * 0.5);
                let (u, v) = (x - 370_000.0, y - 143_000.0);
                if u < 20.0 {
                    // The street, z 15.
                    street.push(pts.len());
                    pts.push([x, y, 15.0]);
                } else if u < 24.0 {
                    // Nothing scanned between the street and the roof.
                } else if u < 28.0 && v < 40.0 {
                    // A 4 x 40 m roof, 12 m up; beyond it nothing.
                    roof.push(pts.len());
                    pts.push([x, y, 27.0]);
                }
            }
        }
        let limited = classify_ground(&pts, &GroundParams::default());
        let plain = classify_ground(
            &pts,
            &GroundParams {
                max_slope: f64::INFINITY,
                ..GroundParams::default()
            },
        );
        let share = |flags: &[bool], of: &[usize]| {
            of.iter().filter(|&&i| flags[i]).count() as f64 / of.len() as f64
        };
        assert!(
            share(&plain, &roof) > 0.9,
            "without the limit the roof is ground"
        );
        assert_eq!(share(&limited, &roof), 0.0, "the roof is not ground");
        assert!(
            share(&limited, &street) > 0.99,
            "{}",
            share(&limited, &street)
        );

        // A 40 x 40 m plane rising at 15 degrees: the same surface, bit for bit, and ground.
        let slope = 15f64.to_radians().tan();
        let ramp: Vec<[f64; 3]> = (0..80 * 80)
            .map(|k| {
                let (u, v) = ((k % 80) as f64 * 0.5, (k / 80) as f64 * 0.5);
                [370_000.0 + u, 143_000.0 + v, 15.0 + slope * u]
            })
            .collect();
        let fit = |max_slope| {
            let params = GroundParams {
                max_slope,
                ..GroundParams::default()
            };
            GroundSurface::fit(&ramp, &params).heights(&ramp)
        };
        let (with, without) = (fit(GroundParams::default().max_slope), fit(f64::INFINITY));
        assert!(with
            .iter()
            .zip(&without)
            .all(|(a, b)| a.map(f64::to_bits) == b.map(f64::to_bits)));
        // (The opening lowers a slope within a window of the data's edge.)
        let flags = classify_ground(&ramp, &GroundParams::default());
        let inner = |p: &[f64; 3]| (6.0..34.0).contains(&(p[0] - 370_000.0));
        let mut inner_ground = ramp.iter().zip(&flags).filter(|(p, _)| inner(p));
        assert!(inner_ground.clone().count() > 3000);
        assert!(inner_ground.all(|(_, &g)| g));
    }
}
