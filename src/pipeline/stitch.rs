//! Stitching (issue 7): the per-tile results into one city-wide change layer.
//!
//! Sits at the end of the pipeline, after [`super::compare_store`]. Each changed point was
//! emitted once, by the tile that owns it (its core holds the point's input position), so
//! the layer is the concatenation of the tiles' points in Morton order. Regions are then the
//! connected components, per change type, of the changed points that lie within
//! `pipeline.region_link_m` of each other, found over the whole layer at once (a hash grid
//! and union-find), so a region that crosses a seam is one region. Region ids follow the
//! order of each region's first point, which makes them reproducible.
//!
//! Memory: the changed points (a small fraction of the city) and the region index; the
//! full clouds are never loaded (the maps and `after_registered.ply` stream tile by tile).

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;

use super::{
    html, outputs, read_required, CompareRecord, PipelineError, RegisterRecord, RunDir,
    StageSummary, TileState,
};
use crate::config::Config;
use crate::eval::{ChangeKind, ChangeSet};
use crate::register::WarpField;
use crate::store::Store;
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
    /// 2 × [`FOOTPRINT_HALF_M`]), counter-clockwise, closed (first = last), CRS units.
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

/// Assigns `region` to every point of `set` (connected components per change type within
/// `link_m`) and returns the regions. `tile_of[i]` is the owner tile of point `i`.
pub fn label_regions(set: &mut ChangeSet, tile_of: &[TileId], link_m: f64) -> Vec<Region> {
    let n = set.points.len();
    let cell = |p: [f64; 3]| -> (i64, i64, i64) {
        (
            (p[0] / link_m).floor() as i64,
            (p[1] / link_m).floor() as i64,
            (p[2] / link_m).floor() as i64,
        )
    };
    let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
    for (i, p) in set.points.iter().enumerate() {
        grid.entry(cell(p.xyz)).or_default().push(i as u32);
    }
    let mut dsu = Dsu((0..n as u32).collect());
    let r2 = link_m * link_m;
    for (i, p) in set.points.iter().enumerate() {
        let c = cell(p.xyz);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(list) = grid.get(&(c.0 + dx, c.1 + dy, c.2 + dz)) else {
                        continue;
                    };
                    for &j in list {
                        if (j as usize) <= i {
                            continue;
                        }
                        let q = &set.points[j as usize];
                        if q.change != p.change {
                            continue;
                        }
                        let d2: f64 = (0..3).map(|k| (p.xyz[k] - q.xyz[k]).powi(2)).sum();
                        if d2 <= r2 {
                            dsu.union(i as u32, j);
                        }
                    }
                }
            }
        }
    }
    // Region ids in order of each component's first point.
    let mut id_of_root: HashMap<u32, u32> = HashMap::new();
    let mut members: Vec<Vec<u32>> = Vec::new();
    for i in 0..n as u32 {
        let root = dsu.find(i);
        let id = *id_of_root.entry(root).or_insert_with(|| {
            members.push(Vec::new());
            (members.len() - 1) as u32
        });
        members[id as usize].push(i);
        set.points[i as usize].region = id as i32;
    }
    members
        .iter()
        .enumerate()
        .map(|(id, m)| {
            let pts: Vec<[f64; 3]> = m.iter().map(|&i| set.points[i as usize].xyz).collect();
            let mut corners: Vec<[f64; 2]> = Vec::with_capacity(pts.len() * 4);
            let h = FOOTPRINT_HALF_M;
            for p in &pts {
                for (sx, sy) in [(-h, -h), (h, -h), (h, h), (-h, h)] {
                    corners.push([p[0] + sx, p[1] + sy]);
                }
            }
            let hull = convex_hull(&corners);
            let mut c = [0.0; 3];
            let (mut z_min, mut z_max) = (f64::INFINITY, f64::NEG_INFINITY);
            for p in &pts {
                for k in 0..3 {
                    c[k] += p[k];
                }
                z_min = z_min.min(p[2]);
                z_max = z_max.max(p[2]);
            }
            let k = pts.len() as f64;
            let mut tiles: Vec<TileId> = m.iter().map(|&i| tile_of[i as usize]).collect();
            tiles.sort_by_key(|t| (t.iy, t.ix));
            tiles.dedup();
            Region {
                id: id as u32,
                change: set.points[m[0] as usize].change,
                points: pts.len(),
                area_m2: polygon_area(&hull),
                footprint: hull,
                z_min,
                z_max,
                centroid: [c[0] / k, c[1] / k, c[2] / k],
                tiles,
            }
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

/// Convex hull (geo's quickhull), counter-clockwise and closed.
pub fn convex_hull(pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
    use geo::ConvexHull;
    let mp: geo::MultiPoint<f64> = pts.iter().map(|p| geo::Point::new(p[0], p[1])).collect();
    let hull = mp.convex_hull();
    hull.exterior().coords().map(|c| [c.x, c.y]).collect()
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
    let start = Instant::now();
    let mut set = ChangeSet::default();
    let mut tile_of: Vec<TileId> = Vec::new();
    let mut records: Vec<CompareRecord> = Vec::new();
    let mut reg_records: Vec<RegisterRecord> = Vec::new();
    for &id in store.tiles() {
        let rec: CompareRecord = read_required(run.compare_path(id), "stitch", "compare", id)?;
        if rec.state == TileState::Ok {
            let tile_set = crate::eval::read_changes_ply(&run.changes_path(id))?;
            tile_of.extend(std::iter::repeat_n(id, tile_set.len()));
            set.points.extend(tile_set.points);
        }
        records.push(rec);
        reg_records.push(read_required(run.warp_path(id), "stitch", "register", id)?);
    }
    let regions = label_regions(&mut set, &tile_of, cfg.pipeline.region_link_m);
    let field = WarpField::new(reg_records.iter().filter_map(|r| r.warp.clone()).collect());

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
        disappeared_points: 0,
        appeared_points: 0,
        regions: regions.len(),
        outputs: Vec::new(),
        warnings,
        elapsed_s: 0.0,
    };
    for p in &set.points {
        match p.change {
            ChangeKind::Disappeared => report.disappeared_points += 1,
            ChangeKind::Appeared => report.appeared_points += 1,
        }
    }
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
    report
        .warnings
        .extend(tile_warnings(records.iter().map(|r| &r.warnings[..])));

    let root = &run.root;
    let written = outputs::write_layers(
        store,
        root,
        &set,
        &regions,
        &field,
        cfg,
        &mut report.warnings,
    )?;
    report.outputs.extend(written);
    let maps = html::render_maps(store, &set, &field, &mut report.warnings)?;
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
        &regions,
    );
    super::write_json(&json_path, &json)?;
    html::write_report(&html_path, &json, &maps, &regions)?;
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
