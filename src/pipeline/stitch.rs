//! Stitching (issue 7): the per-tile results into one city-wide change layer.
//!
//! Sits at the end of the pipeline, after [`super::compare_store`]. Each changed point was
//! emitted once, by the tile that owns it (its core holds the point's input position), so
//! the layer is the concatenation of the tiles' points in Morton order. Regions are the
//! connected components, per change type, of the changed points that lie within
//! `pipeline.region_link_m` of each other, so a region that crosses a seam is one region.
//! Region ids follow the order of each region's first point in the layer, which makes them
//! reproducible.
//!
//! # Streaming
//!
//! [`ChangeLayer::build`] never holds more than one tile's changed points plus seam strips:
//! it finds each tile's components on its own (a hash grid and union-find), then joins
//! components across seams using only the points of a tile that lie within `region_link_m`
//! of a neighbouring tile's points (its strip, kept until the last neighbour after it in
//! Morton order has been read), in a union-find over the tiles' components. A second pass
//! folds each region's summary (count, z range, centroid, tiles, and the convex hull merged
//! from the tiles' partial hulls) in layer order, so the sums are those of one pass over
//! the whole layer. The writers then stream the layer tile by tile
//! ([`ChangeLayer::for_each_tile`]).
//!
//! Memory: one tile's changed points, the strips of the tiles whose neighbours are still to
//! come, one `u32` per tile component, and the regions' summaries; the full clouds are never
//! loaded (the maps and `after_registered.ply` stream tile by tile too).
//!
//! [`stitch`] runs the layer's pass (build, then the change files) beside a pass that needs
//! no layer (`after_registered.ply` and the maps' point counts): the first is mostly
//! sequential and the second mostly the warp, which is parallel, so the two fill the cores
//! (the bench district's stitch on 2 cores: 5.3-5.9 s -> 4.0-4.3 s, the same bytes). That
//! holds one more tile: an after tile beside the layer's.

use std::collections::{BTreeMap, HashMap};
use std::hash::BuildHasherDefault;

use crate::tiling::VoxelHasher;
use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;

use super::{
    check_key, html, outputs, read_required, stage_key, CompareRecord, PipelineError,
    RegisterRecord, RunDir, Stage, StageSummary, TileState,
};
use crate::cloud::Aabb;
use crate::config::Config;
use crate::eval::{ChangeKind, ChangePoint, ChangeSet};
use crate::register::WarpField;
use crate::store::{Epoch, Store};
use crate::tiling::TileId;

/// Half the side of the square each point adds to a region's footprint, metres.
pub const FOOTPRINT_HALF_M: f64 = 0.25;

/// One changed region.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Region {
    pub id: u32,
    pub change: ChangeKind,
    pub points: usize,
    /// Convex hull of the points' footprints (each point a square of side
    /// 2 × [`FOOTPRINT_HALF_M`]), counter-clockwise, closed (first = last): metres as
    /// [`ChangeLayer::build`] gives it, CRS units after [`ChangeLayer::to_crs_units`] (as
    /// the outputs give it).
    pub footprint: Vec<[f64; 2]>,
    /// Area of the footprint, m².
    pub area_m2: f64,
    pub z_min: f64,
    pub z_max: f64,
    pub centroid: [f64; 3],
    /// Tiles the region's points belong to (more than one: it crosses a seam).
    pub tiles: Vec<TileId>,
}

/// What stitch is asked for beyond the config.
#[derive(Debug, Clone, Default)]
pub struct StitchOptions {
    /// Per-stage wall times of this process (detect), for the report.
    pub timings: Vec<(String, f64)>,
    /// Stage summaries of this process, for the report.
    pub stages: Vec<StageSummary>,
    /// Inputs as given, for the report.
    pub inputs: Vec<(String, PathBuf)>,
}

/// What stitch produced.
#[derive(Debug, Clone, Serialize)]
pub struct StitchReport {
    pub tiles: usize,
    pub tiles_ok: usize,
    pub tiles_skipped: usize,
    pub tiles_failed: usize,
    pub failures: Vec<String>,
    pub disappeared_points: usize,
    pub appeared_points: usize,
    pub regions: usize,
    pub outputs: Vec<PathBuf>,
    pub warnings: Vec<String>,
    /// The stitch's own time (the other stages' are in the report's timings); named
    /// `stitch_elapsed_s` in `report.json`, whose summary this is.
    #[serde(rename = "stitch_elapsed_s")]
    pub elapsed_s: f64,
}

/// Union-find with the smaller index as root (deterministic).
struct Dsu(Vec<u32>);

impl Dsu {
    fn find(&mut self, mut i: u32) -> u32 {
        while self.0[i as usize] != i {
            let p = self.0[i as usize];
            self.0[i as usize] = self.0[p as usize];
            i = p;
        }
        i
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            self.0[hi as usize] = lo;
        }
    }
}

/// A point's cell in the hash grid of side `link_m`.
fn cell(p: [f64; 3], link_m: f64) -> (i64, i64, i64) {
    (
        (p[0] / link_m).floor() as i64,
        (p[1] / link_m).floor() as i64,
        (p[2] / link_m).floor() as i64,
    )
}

/// Whether two changed points are linked: the same change type within `link_m`.
fn linked(p: &ChangePoint, q: &ChangePoint, r2: f64) -> bool {
    q.change == p.change && (0..3).map(|k| (p.xyz[k] - q.xyz[k]).powi(2)).sum::<f64>() <= r2
}

/// Changed points (indices into a slice) by cell of side `link_m`, with a fast deterministic
/// hasher (the default SipHash was an eighth of stitch's time).
type CellGrid = HashMap<(i64, i64, i64), Vec<u32>, BuildHasherDefault<VoxelHasher>>;

fn hash_grid(points: &[ChangePoint], link_m: f64) -> CellGrid {
    let mut grid = CellGrid::default();
    for (i, p) in points.iter().enumerate() {
        grid.entry(cell(p.xyz, link_m)).or_default().push(i as u32);
    }
    grid
}

/// Calls `f` with every point of `grid` in the 27 cells around `p`.
fn near(grid: &CellGrid, p: [f64; 3], link_m: f64, mut f: impl FnMut(u32)) {
    let c = cell(p, link_m);
    for dx in -1..=1 {
        for dy in -1..=1 {
            for dz in -1..=1 {
                if let Some(list) = grid.get(&(c.0 + dx, c.1 + dy, c.2 + dz)) {
                    list.iter().for_each(|&j| f(j));
                }
            }
        }
    }
}

/// The connected components of `points` (same change type, within `link_m`): each point's
/// component, numbered in order of each component's first point, and their count.
///
/// On a grid of cells of side `link_m / √3` (with a hair of margin), two points of one type
/// in the same cell are always linked, so a cell is joined at once; cells up to two apart
/// are then joined by the first linked pair found, and not searched at all once they are in
/// one component. The components are those of the link graph, whatever the search order.
pub fn components(points: &[ChangePoint], link_m: f64) -> (Vec<u32>, usize) {
    let n = points.len();
    let side = link_m / 3f64.sqrt() * (1.0 - 1e-9);
    let key = |p: &ChangePoint| {
        let c = cell(p.xyz, side);
        (p.change.code(), c.0, c.1, c.2)
    };
    let mut cells: HashMap<(u8, i64, i64, i64), Vec<u32>, BuildHasherDefault<VoxelHasher>> =
        HashMap::default();
    let mut order: Vec<(u8, i64, i64, i64)> = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let k = key(p);
        let list = cells.entry(k).or_default();
        if list.is_empty() {
            order.push(k);
        }
        list.push(i as u32);
    }
    let mut dsu = Dsu((0..n as u32).collect());
    let r2 = link_m * link_m;
    for k in &order {
        let list = &cells[k];
        for &j in &list[1..] {
            dsu.union(list[0], j);
        }
    }
    for k in &order {
        let a = &cells[k];
        for dx in -2i64..=2 {
            for dy in -2i64..=2 {
                for dz in -2i64..=2 {
                    // Each pair of cells once, and only those whose boxes come within link_m.
                    if (dx, dy, dz) <= (0, 0, 0) {
                        continue;
                    }
                    let gap = |d: i64| (side * (d.abs() - 1).max(0) as f64).powi(2);
                    if gap(dx) + gap(dy) + gap(dz) > r2 {
                        continue;
                    }
                    let Some(b) = cells.get(&(k.0, k.1 + dx, k.2 + dy, k.3 + dz)) else {
                        continue;
                    };
                    if dsu.find(a[0]) == dsu.find(b[0]) {
                        continue;
                    }
                    'pairs: for &i in a {
                        for &j in b {
                            if linked(&points[i as usize], &points[j as usize], r2) {
                                dsu.union(i, j);
                                break 'pairs;
                            }
                        }
                    }
                }
            }
        }
    }
    numbered(&mut dsu, n)
}

/// Each point's component in the order of each component's first point, and their count.
fn numbered(dsu: &mut Dsu, n: usize) -> (Vec<u32>, usize) {
    let mut number = vec![u32::MAX; n];
    let mut count = 0u32;
    let comp = (0..n as u32)
        .map(|i| {
            let root = dsu.find(i) as usize;
            if number[root] == u32::MAX {
                number[root] = count;
                count += 1;
            }
            number[root]
        })
        .collect();
    (comp, count as usize)
}

/// The same components by the plain search (every pair of points in neighbouring cells of
/// side `link_m`), for the test of [`components`].
#[cfg(test)]
fn components_plain(points: &[ChangePoint], link_m: f64) -> (Vec<u32>, usize) {
    let n = points.len();
    let grid = hash_grid(points, link_m);
    let mut dsu = Dsu((0..n as u32).collect());
    let r2 = link_m * link_m;
    for (i, p) in points.iter().enumerate() {
        near(&grid, p.xyz, link_m, |j| {
            if (j as usize) > i && linked(p, &points[j as usize], r2) {
                dsu.union(i as u32, j);
            }
        });
    }
    numbered(&mut dsu, n)
}

/// A region's summary while the layer is read, in layer order.
struct RegionAcc {
    change: ChangeKind,
    points: usize,
    sum: [f64; 3],
    z_min: f64,
    z_max: f64,
    /// Hull vertices so far (open ring).
    hull: Vec<[f64; 2]>,
    tiles: Vec<TileId>,
}

impl RegionAcc {
    fn finish(mut self, id: u32) -> Region {
        let k = self.points as f64;
        self.tiles.sort_by_key(|t| (t.iy, t.ix));
        self.tiles.dedup();
        let hull = close_ring(self.hull);
        Region {
            id,
            change: self.change,
            points: self.points,
            area_m2: polygon_area(&hull),
            footprint: hull,
            z_min: self.z_min,
            z_max: self.z_max,
            centroid: [self.sum[0] / k, self.sum[1] / k, self.sum[2] / k],
            tiles: self.tiles,
        }
    }
}

/// The footprint corners of a point (a square of side 2 × [`FOOTPRINT_HALF_M`]).
fn corners(p: [f64; 3]) -> [[f64; 2]; 4] {
    let h = FOOTPRINT_HALF_M;
    [(-h, -h), (h, -h), (h, h), (-h, h)].map(|(sx, sy)| [p[0] + sx, p[1] + sy])
}

/// Assigns `region` to every point of `set` (connected components per change type within
/// `link_m`) and returns the regions, all in memory: the one-tile form of
/// [`ChangeLayer::build`], with the same result. `tile_of[i]` is the owner tile of point `i`.
pub fn label_regions(set: &mut ChangeSet, tile_of: &[TileId], link_m: f64) -> Vec<Region> {
    let (comp, count) = components(&set.points, link_m);
    let mut accs: Vec<Option<RegionAcc>> = (0..count).map(|_| None).collect();
    let mut corners_of: Vec<Vec<[f64; 2]>> = vec![Vec::new(); count];
    for (i, p) in set.points.iter_mut().enumerate() {
        p.region = comp[i] as i32;
        let r = comp[i] as usize;
        accumulate(&mut accs[r], p, tile_of[i]);
        corners_of[r].extend(corners(p.xyz));
    }
    accs.into_iter()
        .zip(corners_of)
        .enumerate()
        .filter_map(|(id, (acc, c))| {
            let mut acc = acc?;
            acc.hull = convex_hull_open(&c);
            Some(acc.finish(id as u32))
        })
        .collect()
}

/// The tiles' comparison warnings, each once with the number of tiles that gave it, in the
/// order they first appear.
fn tile_warnings<'a>(tiles: impl Iterator<Item = &'a [String]>) -> Vec<String> {
    let mut order: Vec<&str> = Vec::new();
    let mut count: HashMap<&str, usize> = HashMap::new();
    let mut n = 0usize;
    for ws in tiles {
        n += 1;
        for w in ws {
            let c = count.entry(w.as_str()).or_insert(0);
            if *c == 0 {
                order.push(w);
            }
            *c += 1;
        }
    }
    order
        .into_iter()
        .map(|w| format!("{w} ({} of {n} tiles)", count[w]))
        .collect()
}

/// Adds point `p` of tile `tile` to a region's summary (the hull apart).
fn accumulate(acc: &mut Option<RegionAcc>, p: &ChangePoint, tile: TileId) {
    let a = acc.get_or_insert_with(|| RegionAcc {
        change: p.change,
        points: 0,
        sum: [0.0; 3],
        z_min: f64::INFINITY,
        z_max: f64::NEG_INFINITY,
        hull: Vec::new(),
        tiles: Vec::new(),
    });
    a.points += 1;
    for k in 0..3 {
        a.sum[k] += p.xyz[k];
    }
    a.z_min = a.z_min.min(p.xyz[2]);
    a.z_max = a.z_max.max(p.xyz[2]);
    if a.tiles.last() != Some(&tile) {
        a.tiles.push(tile);
    }
}

/// One tile's part of a [`ChangeLayer`].
struct LayerTile {
    id: TileId,
    /// Changed points (0 for tiles that were not compared).
    points: usize,
    /// Bounds of the points, `None` when there are none.
    bounds: Option<Aabb>,
    /// Tile component -> region id.
    region_of: Vec<u32>,
}

/// The city's change layer, streamed from the per-tile results: which tiles hold changed
/// points, how their components join into regions, and the regions. See the module docs.
pub struct ChangeLayer {
    changes: Vec<PathBuf>,
    tiles: Vec<LayerTile>,
    link_m: f64,
    /// Regions in id order.
    pub regions: Vec<Region>,
    /// Changed points of the layer.
    pub points: usize,
    pub disappeared: usize,
    pub appeared: usize,
    /// Bounds of every changed point, `None` when there are none.
    pub bounds: Option<Aabb>,
    /// Whether the point ids are 0, 1, 2, ... in layer order (as LAS writing asks).
    pub point_ids_sequential: bool,
}

/// A tile's seam strip: its points that may link to a later tile's, with their components.
struct Strip {
    points: Vec<ChangePoint>,
    node: Vec<u32>,
    grid: CellGrid,
    /// Partners after this tile in Morton order that are still to be read.
    left: usize,
}

impl ChangeLayer {
    /// Reads the changed points of the tiles of `store` whose comparison succeeded
    /// (`compared`, Morton order) and finds the regions; see the module docs.
    pub fn build(
        store: &Store,
        run: &RunDir,
        compared: &[TileId],
        link_m: f64,
    ) -> Result<ChangeLayer, PipelineError> {
        let changes: Vec<PathBuf> = compared.iter().map(|&id| run.changes_path(id)).collect();
        let mut layer = ChangeLayer {
            changes,
            tiles: Vec::with_capacity(compared.len()),
            link_m,
            regions: Vec::new(),
            points: 0,
            disappeared: 0,
            appeared: 0,
            bounds: None,
            point_ids_sequential: true,
        };
        // Pass 0: counts and bounds.
        let mut all = Aabb::empty();
        for (k, &id) in compared.iter().enumerate() {
            let set = crate::eval::read_changes_ply(&layer.changes[k])?;
            let mut b = Aabb::empty();
            for p in &set.points {
                b.extend(p.xyz);
                layer.point_ids_sequential &= p.point_id == layer.points as u64;
                layer.points += 1;
                match p.change {
                    ChangeKind::Disappeared => layer.disappeared += 1,
                    ChangeKind::Appeared => layer.appeared += 1,
                }
            }
            all = all.union(&b);
            layer.tiles.push(LayerTile {
                id,
                points: set.len(),
                bounds: (!b.is_empty()).then_some(b),
                region_of: Vec::new(),
            });
        }
        layer.bounds = (!all.is_empty()).then_some(all);
        let partners = layer.partners(store);
        // Pass 1: components per tile, joined across seams.
        let r2 = link_m * link_m;
        let mut dsu = Dsu(Vec::new());
        let mut base = vec![0u32; layer.tiles.len()];
        let mut strips: Vec<Option<Strip>> = (0..layer.tiles.len()).map(|_| None).collect();
        for a in 0..layer.tiles.len() {
            if layer.tiles[a].bounds.is_none() {
                continue;
            }
            let set = crate::eval::read_changes_ply(&layer.changes[a])?;
            let (comp, count) = components(&set.points, link_m);
            base[a] = dsu.0.len() as u32;
            dsu.0.extend(base[a]..base[a] + count as u32);
            for &b in partners[a].iter().filter(|&&b| b < a) {
                let Some(strip) = strips[b].as_mut() else {
                    continue;
                };
                let zone = layer.tiles[b].bounds.map(|bb| bb.grown(link_m));
                for (i, p) in set.points.iter().enumerate() {
                    if !zone.is_some_and(|z| z.contains(p.xyz)) {
                        continue;
                    }
                    near(&strip.grid, p.xyz, link_m, |j| {
                        if linked(p, &strip.points[j as usize], r2) {
                            dsu.union(base[a] + comp[i], strip.node[j as usize]);
                        }
                    });
                }
                strip.left -= 1;
                if strip.left == 0 {
                    strips[b] = None;
                }
            }
            let later: Vec<Aabb> = partners[a]
                .iter()
                .filter(|&&c| c > a)
                .filter_map(|&c| layer.tiles[c].bounds.map(|bc| bc.grown(link_m)))
                .collect();
            if !later.is_empty() {
                let mut strip = Strip {
                    points: Vec::new(),
                    node: Vec::new(),
                    grid: CellGrid::default(),
                    left: later.len(),
                };
                for (i, p) in set.points.iter().enumerate() {
                    if later.iter().any(|z| z.contains(p.xyz)) {
                        strip.points.push(*p);
                        strip.node.push(base[a] + comp[i]);
                    }
                }
                strip.grid = hash_grid(&strip.points, link_m);
                strips[a] = Some(strip);
            }
            layer.tiles[a].region_of = vec![0; count];
        }
        // Region ids in order of each region's first point: tiles in Morton order, a tile's
        // components in order of their first point.
        let mut id_of_root = vec![u32::MAX; dsu.0.len()];
        let mut n_regions = 0u32;
        for (tile, &first) in layer.tiles.iter_mut().zip(&base) {
            for (c, region) in tile.region_of.iter_mut().enumerate() {
                let root = dsu.find(first + c as u32) as usize;
                if id_of_root[root] == u32::MAX {
                    id_of_root[root] = n_regions;
                    n_regions += 1;
                }
                *region = id_of_root[root];
            }
        }
        drop(dsu);
        drop(id_of_root);
        // Pass 2: the regions' summaries, in layer order.
        let mut accs: Vec<Option<RegionAcc>> = (0..n_regions).map(|_| None).collect();
        layer.for_each_tile(|id, set| {
            let mut corners_of: BTreeMap<i32, Vec<[f64; 2]>> = BTreeMap::new();
            for p in &set.points {
                accumulate(&mut accs[p.region as usize], p, id);
                corners_of
                    .entry(p.region)
                    .or_default()
                    .extend(corners(p.xyz));
            }
            for (r, mut c) in corners_of {
                if let Some(acc) = accs[r as usize].as_mut() {
                    c.extend_from_slice(&acc.hull);
                    acc.hull = convex_hull_open(&c);
                }
            }
            Ok(())
        })?;
        layer.regions = accs
            .into_iter()
            .enumerate()
            .filter_map(|(id, acc)| acc.map(|a| a.finish(id as u32)))
            .collect();
        Ok(layer)
    }

    /// Converts the regions and the bounds from the store's metres to the CRS's units
    /// ([`crate::store::UnitScale`]), as the outputs give them; areas stay in m². The points
    /// [`for_each_tile`](Self::for_each_tile) gives stay in metres (the writers convert them).
    pub fn to_crs_units(&mut self, units: crate::store::UnitScale) {
        if units.is_metres() {
            return;
        }
        let [h, _, v] = units.metres_per_unit;
        for r in &mut self.regions {
            for q in &mut r.footprint {
                *q = [q[0] / h, q[1] / h];
            }
            r.z_min /= v;
            r.z_max /= v;
            r.centroid = units.to_crs(r.centroid);
        }
        self.bounds = self.bounds.map(|b| units.box_to_crs(&b));
    }

    /// For each tile, the tiles whose points may link to its own (their bounds grown by the
    /// link distance meet), ascending.
    fn partners(&self, store: &Store) -> Vec<Vec<usize>> {
        let grid = store.grid();
        let zone = |t: &LayerTile| t.bounds.map(|b| b.grown(self.link_m));
        let mut cells: BTreeMap<TileId, Vec<usize>> = BTreeMap::new();
        for (k, t) in self.tiles.iter().enumerate() {
            if let Some(z) = zone(t) {
                for c in grid.tiles_overlapping(&z) {
                    cells.entry(c).or_default().push(k);
                }
            }
        }
        self.tiles
            .iter()
            .enumerate()
            .map(|(k, t)| {
                let Some(z) = zone(t) else {
                    return Vec::new();
                };
                let mut out: Vec<usize> = grid
                    .tiles_overlapping(&z)
                    .iter()
                    .filter_map(|c| cells.get(c))
                    .flatten()
                    .copied()
                    .filter(|&o| o != k && self.tiles[o].bounds.is_some_and(|b| z.intersects(&b)))
                    .collect();
                out.sort_unstable();
                out.dedup();
                out
            })
            .collect()
    }

    /// Calls `f` with each tile's changed points, regions set, in layer order (tiles without
    /// changed points are skipped).
    pub fn for_each_tile(
        &self,
        mut f: impl FnMut(TileId, &ChangeSet) -> Result<(), PipelineError>,
    ) -> Result<(), PipelineError> {
        for (k, t) in self.tiles.iter().enumerate() {
            if t.points == 0 {
                continue;
            }
            let mut set = crate::eval::read_changes_ply(&self.changes[k])?;
            let (comp, _) = components(&set.points, self.link_m);
            if set.len() != t.points || comp.iter().any(|&c| c as usize >= t.region_of.len()) {
                return Err(PipelineError::Result {
                    path: self.changes[k].clone(),
                    msg: "changed while stitch was reading it".into(),
                });
            }
            for (p, c) in set.points.iter_mut().zip(comp) {
                p.region = t.region_of[c as usize] as i32;
            }
            f(t.id, &set)?;
        }
        Ok(())
    }
}

/// Convex hull, counter-clockwise and closed, as geo's quickhull orders it (the ring ends at
/// the lexicographically smallest vertex), but canonical: exact orientation tests, collinear
/// points dropped, so the hull of partial hulls is the hull of all the points.
pub fn convex_hull(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    close_ring(convex_hull_open(pts))
}

/// Closes a hull from [`convex_hull_open`]: rotated to end at its first (smallest) vertex,
/// then the ring's first vertex repeated.
fn close_ring(open: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    if open.is_empty() {
        return open;
    }
    let mut ring: Vec<[f64; 2]> = open[1..].to_vec();
    ring.push(open[0]);
    let first = ring[0];
    ring.push(first);
    ring
}

/// The strictly convex hull vertices, counter-clockwise from the lexicographically smallest
/// (Andrew's monotone chain with robust orientation).
fn convex_hull_open(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    use geo::kernels::{Kernel, Orientation, RobustKernel};
    let mut p: Vec<[f64; 2]> = pts.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        p.shrink_to_fit();
        return p;
    }
    let ccw = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        let k = |q: [f64; 2]| geo::coord! { x: q[0], y: q[1] };
        RobustKernel::orient2d(k(a), k(b), k(c)) == Orientation::CounterClockwise
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for &q in &p {
        while hull.len() >= 2 && !ccw(hull[hull.len() - 2], hull[hull.len() - 1], q) {
            hull.pop();
        }
        hull.push(q);
    }
    let lower = hull.len() + 1;
    for &q in p.iter().rev().skip(1) {
        while hull.len() >= lower && !ccw(hull[hull.len() - 2], hull[hull.len() - 1], q) {
            hull.pop();
        }
        hull.push(q);
    }
    hull.pop();
    // Kept per region for the whole city: without this each hull kept twice its input's
    // capacity (39 MB (heaptrack) of a 2.9 km² city's stitch).
    hull.shrink_to_fit();
    hull
}

/// Area of a closed polygon ring, absolute.
pub fn polygon_area(ring: &[[f64; 2]]) -> f64 {
    use geo::Area;
    let ls: geo::LineString<f64> = ring
        .iter()
        .map(|p| geo::coord! { x: p[0], y: p[1] })
        .collect();
    geo::Polygon::new(ls, vec![]).unsigned_area()
}

/// Stitches every tile's results in `run` into the outputs in `run.root`; see the module docs.
/// Fails if a tile of the store has no comparison result (a shard not run yet).
pub fn stitch(
    store: &Store,
    run: &RunDir,
    cfg: &Config,
    opts: &StitchOptions,
) -> Result<StitchReport, PipelineError> {
    run.remove_leftovers();
    tracing::info!(
        stage = "stitch",
        tiles = store.tiles().len(),
        "stage started"
    );
    let start = Instant::now();
    let mut compared: Vec<TileId> = Vec::new();
    let mut records: Vec<CompareRecord> = Vec::new();
    let mut reg_records: Vec<RegisterRecord> = Vec::new();
    let compare_key = stage_key(store, cfg, Stage::Compare);
    let register_key = stage_key(store, cfg, Stage::Register);
    for &id in store.tiles() {
        let path = run.compare_path(id);
        let rec: CompareRecord = read_required(path.clone(), "stitch", "compare", id)?;
        check_key(&path, &rec.key, &compare_key, "compare")?;
        if rec.state == TileState::Ok {
            compared.push(id);
        }
        records.push(rec);
        let path = run.warp_path(id);
        let reg: RegisterRecord = read_required(path.clone(), "stitch", "register", id)?;
        check_key(&path, &reg.key, &register_key, "register")?;
        reg_records.push(reg);
    }
    let field = WarpField::new(reg_records.iter().filter_map(|r| r.warp.clone()).collect());

    let root = &run.root;
    // The layer's pass beside the pass that needs no layer (see the module doc; the after map
    // is counted in the registered cloud's pass where there is one, the field evaluated once
    // per point). Errors and warnings are taken in the order of one pass after the other.
    let (layer, side) = rayon::join(
        || -> Result<_, PipelineError> {
            // (Without a CRS, the report's warning says where changes.geojson lies.)
            let mut layer = ChangeLayer::build(store, run, &compared, cfg.pipeline.region_link_m)?;
            layer.to_crs_units(store.units());
            let written = outputs::write_layers(store, root, &layer, &field)?;
            Ok((layer, written))
        },
        || -> Result<_, PipelineError> {
            let mut warnings = Vec::new();
            let mut written = None;
            let mut after_counts = None;
            if cfg.pipeline.write_registered {
                let path = root.join("after_registered.ply");
                let counts = after_counts.insert(html::PixelCounts::new(store, Epoch::After));
                outputs::write_registered(store, &field, &path, &mut warnings, &mut |id, xyz| {
                    counts.add(id, xyz)
                })?;
                written = Some(path);
            } else {
                // An earlier stitch's, of another warp: no output of this run.
                let stale = root.join("after_registered.ply");
                match std::fs::remove_file(&stale) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                        return Err(crate::io::IoError::Write {
                            path: stale,
                            source: e,
                        }
                        .into())
                    }
                    _ => {}
                }
            }
            let counts = html::MapCounts::new(store, &field, after_counts);
            Ok((written, counts, warnings))
        },
    );
    let (layer, written) = layer?;
    let regions = &layer.regions;

    let mut warnings: Vec<String> = store.manifest().warnings.clone();
    if store.crs().is_none() {
        warnings.push(
            "no CRS known: everything is in the inputs' own coordinates, and changes.geojson \
             is too (not EPSG:4326); pass --crs to name it"
                .into(),
        );
    }
    let mut report = StitchReport {
        tiles: records.len(),
        tiles_ok: 0,
        tiles_skipped: 0,
        tiles_failed: 0,
        failures: Vec::new(),
        disappeared_points: layer.disappeared,
        appeared_points: layer.appeared,
        regions: regions.len(),
        outputs: Vec::new(),
        warnings,
        elapsed_s: 0.0,
    };
    for (rec, reg) in records.iter().zip(&reg_records) {
        match rec.state {
            TileState::Ok => report.tiles_ok += 1,
            TileState::Skipped => report.tiles_skipped += 1,
            TileState::Failed => {
                report.tiles_failed += 1;
                report.failures.push(format!(
                    "tile {} compare: {}",
                    rec.tile,
                    rec.message.clone().unwrap_or_default()
                ));
            }
        }
        if reg.state == TileState::Failed {
            report.failures.push(format!(
                "tile {} register: {}",
                reg.tile,
                reg.message.clone().unwrap_or_default()
            ));
        }
    }
    for w in opts.stages.iter().flat_map(|st| &st.warnings) {
        if !report.warnings.contains(w) {
            report.warnings.push(w.clone());
        }
    }
    report
        .warnings
        .extend(tile_warnings(records.iter().map(|r| &r.warnings[..])));

    report.outputs.extend(written);
    let (registered, counts, side_warnings) = side?;
    report.warnings.extend(side_warnings);
    report.outputs.extend(registered);
    let maps = html::render_maps(store, &layer, &field, counts, &mut report.warnings)?;
    report.elapsed_s = start.elapsed().as_secs_f64();
    let mut timings = opts.timings.clone();
    timings.push(("stitch".into(), report.elapsed_s));
    let json_path = root.join("report.json");
    let html_path = root.join("report.html");
    report.outputs.push(json_path.clone());
    report.outputs.push(html_path.clone());
    let json = outputs::RunReport::new(
        store,
        cfg,
        opts,
        &timings,
        &report,
        &records,
        &reg_records,
        regions,
    );
    super::write_json(&json_path, &json)?;
    html::write_report(&html_path, &json, &maps, regions)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{ChangePoint, Epoch};

    fn pt(x: f64, y: f64, change: ChangeKind) -> ChangePoint {
        ChangePoint {
            xyz: [x, y, 1.0],
            epoch: if change == ChangeKind::Appeared {
                Epoch::After
            } else {
                Epoch::Before
            },
            point_id: (x * 100.0 + y) as u64,
            change,
            response_m: 3.0,
            region: -1,
        }
    }

    #[test]
    fn regions_join_across_a_seam_and_split_by_type_and_gap() {
        let a = TileId { ix: 0, iy: 0 };
        let b = TileId { ix: 1, iy: 0 };
        // A row of points 1 m apart crossing the seam x = 10, one apart 5 m off, and an
        // appeared point on top of the row.
        let mut set = ChangeSet::default();
        let mut tile_of = Vec::new();
        for k in 0..6 {
            let x = 7.5 + k as f64;
            set.points.push(pt(x, 0.0, ChangeKind::Disappeared));
            tile_of.push(if x < 10.0 { a } else { b });
        }
        set.points.push(pt(20.0, 0.0, ChangeKind::Disappeared));
        tile_of.push(b);
        set.points.push(pt(9.0, 0.0, ChangeKind::Appeared));
        tile_of.push(a);
        let regions = label_regions(&mut set, &tile_of, 1.5);
        assert_eq!(regions.len(), 3);
        assert_eq!(regions[0].points, 6);
        assert_eq!(regions[0].tiles, vec![a, b]);
        assert_eq!(regions[1].points, 1);
        assert_eq!(regions[2].change, ChangeKind::Appeared);
        let ids: Vec<i32> = set.points.iter().map(|p| p.region).collect();
        assert_eq!(ids, vec![0, 0, 0, 0, 0, 0, 1, 2]);
        // Footprint of the row: 5 m + 0.5 m long, 0.5 m wide.
        assert!(
            (regions[0].area_m2 - 5.5 * 0.5).abs() < 1e-9,
            "{}",
            regions[0].area_m2
        );
        assert!((regions[1].area_m2 - 0.25).abs() < 1e-9);
        assert_eq!(regions[0].footprint.first(), regions[0].footprint.last());
        assert!((regions[0].centroid[0] - 10.0).abs() < 1e-9);
    }

    #[test]
    fn hulls_merge_and_match_quickhull() {
        use geo::ConvexHull;
        // Footprint corners of random points (many collinear corners): the hull of partial
        // hulls is the hull of all, and where quickhull keeps no collinear vertex it is the
        // same ring.
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..50 {
            let pts: Vec<[f64; 3]> = (0..40)
                .map(|_| [1000.0 + 20.0 * rnd(), 5000.0 + 20.0 * rnd(), 0.0])
                .collect();
            let all: Vec<[f64; 2]> = pts.iter().flat_map(|&p| corners(p)).collect();
            let whole = convex_hull(&all);
            let mut partial = convex_hull_open(&all[..60]);
            partial.extend_from_slice(&all[60..]);
            assert_eq!(close_ring(convex_hull_open(&partial)), whole);
            let mp: geo::MultiPoint<f64> =
                all.iter().map(|p| geo::Point::new(p[0], p[1])).collect();
            let q: Vec<[f64; 2]> = mp
                .convex_hull()
                .exterior()
                .coords()
                .map(|c| [c.x, c.y])
                .collect();
            if q.len() == whole.len() {
                assert_eq!(q, whole);
            }
        }
    }

    #[test]
    fn grid_components_equal_the_plain_search() {
        let mut s = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..6 {
            // Clusters of varying density, two change types, on UTM-sized coordinates.
            let spread = [2.0, 5.0, 20.0, 60.0, 3.0, 150.0][case];
            let pts: Vec<ChangePoint> = (0..3000)
                .map(|i| {
                    let c = (i % 7) as f64 * 9.0;
                    ChangePoint {
                        xyz: [
                            370_000.0 + c + rnd() * spread,
                            143_000.0 + c + rnd() * spread,
                            10.0 + rnd() * spread * 0.2,
                        ],
                        epoch: crate::eval::Epoch::Before,
                        point_id: i,
                        change: if rnd() < 0.5 {
                            ChangeKind::Disappeared
                        } else {
                            ChangeKind::Appeared
                        },
                        response_m: 3.0,
                        region: -1,
                    }
                })
                .collect();
            for link in [0.5, 1.5] {
                let a = components(&pts, link);
                assert_eq!(a, components_plain(&pts, link), "case {case}, link {link}");
                assert!(
                    a.1 > 1 && a.1 < pts.len(),
                    "case {case}: {} components",
                    a.1
                );
            }
        }
    }

    #[test]
    fn hull_of_a_square_with_inner_points() {
        let pts = vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [1.0, 1.0],
            [0.0, 1.0],
            [0.5, 0.5],
            [0.2, 0.8],
        ];
        let h = convex_hull(&pts);
        assert_eq!(h.len(), 5);
        assert!((polygon_area(&h) - 1.0).abs() < 1e-12);
    }
}
