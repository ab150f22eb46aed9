//! `report.html` (issue 7): one self-contained page (PNG maps embedded as base64) with
//! top-down maps of the before cloud, the registered after cloud, the changes (blue
//! disappeared, red appeared, over the before cloud in grey) and the warp field as arrows,
//! the table of regions and the timings.
//!
//! Sits at the end of [`super::stitch()`]. The maps are rasterised tile by tile from the store
//! into fixed-size images, so memory does not grow with the city; the after map's counts come
//! from `after_registered.ply`'s pass over the warped tiles when that file is written
//! ([`PixelCounts`]), so the warp field is evaluated once per after point.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use super::outputs::RunReport;
use super::stitch::{ChangeLayer, Region};
use super::PipelineError;
use crate::cloud::Aabb;
use crate::eval::ChangeKind;
use crate::register::WarpField;
use crate::store::{Epoch, Store, StoreError};
use crate::tiling::TileId;

/// Longest side of a map, pixels.
pub const MAP_PX: u32 = 900;
/// Regions listed in the page (the largest first); report.json has all.
pub const MAX_REGION_ROWS: usize = 300;

/// The rendered maps, PNG bytes.
pub struct Maps {
    pub before: Vec<u8>,
    pub after: Vec<u8>,
    pub changes: Vec<u8>,
    pub warp: Vec<u8>,
    /// World bounds of the maps, CRS units (as the region table's), and metres per pixel.
    pub bounds: Aabb,
    pub m_per_px: f64,
    /// Mean displacement of the field over the tiles, metres (x, y, z).
    pub mean_displacement_m: [f64; 3],
    /// Largest displacement of the field after the mean is taken off, metres, and the
    /// arrows' exaggeration.
    pub max_displacement_m: f64,
    pub arrow_scale: f64,
}

/// An RGB canvas over a world rectangle (y up).
struct Canvas {
    w: u32,
    h: u32,
    x0: f64,
    y1: f64,
    m_per_px: f64,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(b: &Aabb) -> Canvas {
        let ex = (b.max[0] - b.min[0]).max(1e-6);
        let ey = (b.max[1] - b.min[1]).max(1e-6);
        let m_per_px = ex.max(ey) / f64::from(MAP_PX);
        let w = ((ex / m_per_px).ceil() as u32).clamp(1, MAP_PX);
        let h = ((ey / m_per_px).ceil() as u32).clamp(1, MAP_PX);
        Canvas {
            w,
            h,
            x0: b.min[0],
            y1: b.max[1],
            m_per_px,
            rgb: vec![255; (w * h * 3) as usize],
        }
    }

    fn pixel(&self, x: f64, y: f64) -> Option<(u32, u32)> {
        let px = ((x - self.x0) / self.m_per_px).floor();
        let py = ((self.y1 - y) / self.m_per_px).floor();
        (px >= 0.0 && py >= 0.0 && px < f64::from(self.w) && py < f64::from(self.h))
            .then_some((px as u32, py as u32))
    }

    fn set(&mut self, px: u32, py: u32, c: [u8; 3]) {
        let i = ((py * self.w + px) * 3) as usize;
        self.rgb[i..i + 3].copy_from_slice(&c);
    }

    /// Grey by point count per pixel (log scale).
    fn density(&mut self, counts: &[u32]) {
        let max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
        for (i, &c) in counts.iter().enumerate() {
            if c > 0 {
                let t = ((c as f64).ln_1p() / max.ln_1p()).clamp(0.0, 1.0);
                let g = (200.0 - 170.0 * t) as u8;
                self.rgb[i * 3..i * 3 + 3].copy_from_slice(&[g, g, g]);
            }
        }
    }

    fn line(&mut self, a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
        let steps = ((b[0] - a[0]).hypot(b[1] - a[1]) / self.m_per_px)
            .ceil()
            .max(1.0) as usize;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            if let Some((px, py)) = self.pixel(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])) {
                self.set(px, py, c);
            }
        }
    }

    fn png(&self) -> Result<Vec<u8>, String> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.w, self.h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(|e| e.to_string())?;
            w.write_image_data(&self.rgb).map_err(|e| e.to_string())?;
        }
        Ok(out)
    }
}

/// The warning for a tile a map could not read.
fn map_lacks(epoch: Epoch, id: TileId, err: &StoreError) -> String {
    format!("the {epoch} map lacks tile {id}: {err}")
}

/// Point counts per pixel of one epoch's map, gathered tile by tile, with a warning for each
/// tile that could not be read. [`MapCounts::new`] counts the before epoch and the after
/// epoch too unless it is handed the counts another pass over the warped after tiles made
/// (the one that writes `after_registered.ply`, so the field is evaluated once per point).
pub struct PixelCounts {
    epoch: Epoch,
    canvas: Canvas,
    counts: Vec<u32>,
    warnings: Vec<String>,
}

impl PixelCounts {
    /// Nothing counted yet, on the canvas [`render_maps`] draws the maps of `store` on.
    pub fn new(store: &Store, epoch: Epoch) -> Self {
        let canvas = Canvas::new(&map_bounds(store));
        let counts = vec![0u32; (canvas.w * canvas.h) as usize];
        PixelCounts {
            epoch,
            canvas,
            counts,
            warnings: Vec::new(),
        }
    }

    /// Tile `id`'s core points, as they are drawn (the after epoch warped), or why the tile
    /// could not be read.
    pub fn add(&mut self, id: TileId, xyz: Result<&[[f64; 3]], &StoreError>) {
        match xyz {
            Ok(xyz) => {
                for (px, py) in xyz.iter().filter_map(|p| self.canvas.pixel(p[0], p[1])) {
                    let k = (py * self.canvas.w + px) as usize;
                    self.counts[k] = self.counts[k].saturating_add(1);
                }
            }
            Err(e) => self.warnings.push(map_lacks(self.epoch, id, e)),
        }
    }

    /// Every tile of `epoch`, its core points moved by `field` where given.
    fn of_epoch(store: &Store, epoch: Epoch, field: Option<&WarpField>) -> Self {
        let mut c = PixelCounts::new(store, epoch);
        for &id in store.tiles() {
            if store.tile_entry(epoch, id).is_none() {
                continue;
            }
            match store.tile(epoch, id) {
                Ok(view) => {
                    // The warp is most of the cost: the tile's points warped in parallel.
                    let mut xyz: Vec<[f64; 3]> =
                        view.core_range().map(|i| view.position(i)).collect();
                    if let Some(f) = field {
                        f.apply_all(&mut xyz);
                    }
                    c.add(id, Ok(&xyz));
                }
                Err(e) => c.add(id, Err(&e)),
            }
        }
        c
    }
}

/// The world rectangle the maps cover: the tiles' cores.
fn map_bounds(store: &Store) -> Aabb {
    let mut bounds = Aabb::empty();
    for &id in store.tiles() {
        let b = store.grid().core_bounds(id);
        bounds.extend(b.min);
        bounds.extend(b.max);
    }
    if bounds.is_empty() {
        bounds = Aabb {
            min: [0.0; 3],
            max: [1.0; 3],
        };
    }
    bounds
}

/// The point counts of the before and after maps. They need no change layer, so stitch
/// counts them while it builds the layer.
pub struct MapCounts {
    before: PixelCounts,
    after: PixelCounts,
}

impl MapCounts {
    /// Counts the before epoch of `store`, and the after epoch moved by `field` unless
    /// `after` holds its counts from another pass (made with [`PixelCounts::new`] for this
    /// store).
    pub fn new(store: &Store, field: &WarpField, after: Option<PixelCounts>) -> Self {
        MapCounts {
            before: PixelCounts::of_epoch(store, Epoch::Before, None),
            after: after.unwrap_or_else(|| PixelCounts::of_epoch(store, Epoch::After, Some(field))),
        }
    }
}

/// Renders the four maps from the epochs' `counts`, the layer and the warp field.
pub fn render_maps(
    store: &Store,
    layer: &ChangeLayer,
    field: &WarpField,
    counts: MapCounts,
    warnings: &mut Vec<String>,
) -> Result<Maps, PipelineError> {
    let bounds = map_bounds(store);
    let err = |msg: String| PipelineError::Result {
        path: "report.html".into(),
        msg,
    };
    let MapCounts {
        before: before_counts,
        after: after_counts,
    } = counts;
    warnings.extend(before_counts.warnings);
    warnings.extend(after_counts.warnings);
    let cb = before_counts.counts;
    let mut before = before_counts.canvas;
    before.density(&cb);
    let mut after_map = after_counts.canvas;
    after_map.density(&after_counts.counts);
    let mut changes = Canvas::new(&bounds);
    changes.density(&cb);
    // Each point a 2x2 pixel dot, appeared on top of disappeared: marks per pixel, streamed
    // tile by tile, then painted.
    let mut marks = vec![0u8; (changes.w * changes.h) as usize];
    layer.for_each_tile(|_, set| {
        for p in &set.points {
            let bit = match p.change {
                ChangeKind::Disappeared => 1,
                ChangeKind::Appeared => 2,
            };
            if let Some((px, py)) = changes.pixel(p.xyz[0], p.xyz[1]) {
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    if px + dx < changes.w && py + dy < changes.h {
                        marks[((py + dy) * changes.w + px + dx) as usize] |= bit;
                    }
                }
            }
        }
        Ok(())
    })?;
    for (i, &m) in marks.iter().enumerate() {
        let kind = match m {
            0 => continue,
            1 => ChangeKind::Disappeared,
            _ => ChangeKind::Appeared,
        };
        let (px, py) = (i as u32 % changes.w, i as u32 / changes.w);
        changes.set(px, py, kind.color());
    }
    // The warp field sampled on a grid of 8 per tile side, drawn exaggerated so that the
    // longest arrow is 4 % of the map's side.
    let mut warp = Canvas::new(&bounds);
    warp.density(&cb);
    let step = store.grid().tile_size / 8.0;
    let mut samples = Vec::new();
    for &id in store.tiles() {
        let b = store.grid().core_bounds(id);
        for j in 0..8 {
            for i in 0..8 {
                let p = [
                    b.min[0] + (i as f64 + 0.5) * step,
                    b.min[1] + (j as f64 + 0.5) * step,
                    0.0,
                ];
                samples.push((p, field.displacement(p)));
            }
        }
    }
    // The mean displacement (mostly the GNSS offset) is stated, the arrows show what is left:
    // the non-rigid part, which a uniform offset would otherwise hide.
    let k = samples.len().max(1) as f64;
    let mean = samples.iter().fold([0.0; 3], |a, (_, d)| {
        [a[0] + d[0] / k, a[1] + d[1] / k, a[2] + d[2] / k]
    });
    for (_, d) in &mut samples {
        for i in 0..3 {
            d[i] -= mean[i];
        }
    }
    let max_d = samples
        .iter()
        .map(|(_, d)| d[0].hypot(d[1]))
        .fold(0.0, f64::max);
    let side = (bounds.max[0] - bounds.min[0]).max(bounds.max[1] - bounds.min[1]);
    let scale = if max_d > 1e-9 {
        0.04 * side / max_d
    } else {
        1.0
    };
    for (p, d) in &samples {
        let tip = [p[0] + scale * d[0], p[1] + scale * d[1]];
        warp.line([p[0], p[1]], tip, [200, 60, 0]);
        if let Some((px, py)) = warp.pixel(p[0], p[1]) {
            warp.set(px, py, [0, 0, 0]);
        }
    }
    Ok(Maps {
        before: before.png().map_err(err)?,
        after: after_map.png().map_err(err)?,
        changes: changes.png().map_err(err)?,
        warp: warp.png().map_err(err)?,
        m_per_px: before.m_per_px,
        bounds: store.units().box_to_crs(&bounds),
        max_displacement_m: max_d,
        mean_displacement_m: mean,
        arrow_scale: scale,
    })
}

/// Standard base64 (RFC 4648) of `data`.
pub fn base64(data: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(data.len().div_ceil(3) * 4);
    for c in data.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= c.len() {
                s.push(T[((n >> (18 - 6 * k)) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Writes the page.
pub fn write_report(
    path: &Path,
    report: &RunReport<'_>,
    maps: &Maps,
    regions: &[Region],
) -> Result<(), PipelineError> {
    let s = report.summary;
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>citydiff report</title>\n\
         <style>body{{font-family:sans-serif;margin:2em;max-width:1900px}}table{{border-collapse:collapse;margin:1em 0}}\
         td,th{{border:1px solid #ccc;padding:2px 8px;text-align:right}}th{{background:#eee}}td.l,th.l{{text-align:left}}\
         figure{{display:inline-block;margin:0 1em 1em 0;vertical-align:top}}img{{border:1px solid #999;max-width:900px}}\
         .warn{{color:#a40}}</style></head><body>\n<h1>citydiff: scene changes</h1>\n"
    );
    let _ = writeln!(h, "<table>");
    let row = |h: &mut String, k: &str, v: String| {
        let _ = writeln!(
            h,
            "<tr><th class=\"l\">{}</th><td class=\"l\">{}</td></tr>",
            esc(k),
            esc(&v)
        );
    };
    for (k, p) in &report.inputs {
        row(&mut h, k, p.display().to_string());
    }
    row(
        &mut h,
        "CRS",
        report
            .crs_name
            .clone()
            .unwrap_or_else(|| "none (input coordinates)".into()),
    );
    for (e, n) in &report.input_points {
        row(&mut h, &format!("{e} points"), n.to_string());
    }
    row(
        &mut h,
        "tiles",
        format!(
            "{} ({} ok, {} skipped, {} failed)",
            s.tiles, s.tiles_ok, s.tiles_skipped, s.tiles_failed
        ),
    );
    row(
        &mut h,
        "disappeared points (blue)",
        s.disappeared_points.to_string(),
    );
    row(
        &mut h,
        "appeared points (red)",
        s.appeared_points.to_string(),
    );
    row(&mut h, "regions", s.regions.to_string());
    row(&mut h, "created by", report.created_by.clone());
    let _ = writeln!(h, "</table>");
    if !s.warnings.is_empty() || !s.failures.is_empty() {
        let _ = writeln!(h, "<h2>Warnings and failures</h2><ul>");
        for w in s.failures.iter().chain(&s.warnings) {
            let _ = writeln!(h, "<li class=\"warn\">{}</li>", esc(w));
        }
        let _ = writeln!(h, "</ul>");
    }
    let _ = writeln!(
        h,
        "<h2>Maps</h2><p>Top-down, north up, {:.2} m per pixel; x {:.1} to {:.1}, y {:.1} to {:.1}.</p>",
        maps.m_per_px, maps.bounds.min[0], maps.bounds.max[0], maps.bounds.min[1], maps.bounds.max[1]
    );
    for (png, caption) in [
        (
            &maps.changes,
            "Changes: disappeared (blue) and appeared (red) over the before cloud".to_string(),
        ),
        (&maps.before, "Before".to_string()),
        (&maps.after, "After, registered".to_string()),
        (
            &maps.warp,
            format!(
                "Warp field minus its mean ({:.2}, {:.2}, {:.2}) m: arrows {:.0}x exaggerated, longest {:.2} m",
                maps.mean_displacement_m[0],
                maps.mean_displacement_m[1],
                maps.mean_displacement_m[2],
                maps.arrow_scale,
                maps.max_displacement_m
            ),
        ),
    ] {
        let _ = writeln!(
            h,
            "<figure><img alt=\"{0}\" src=\"data:image/png;base64,{1}\"><figcaption>{0}</figcaption></figure>",
            esc(&caption),
            base64(png)
        );
    }
    let _ = writeln!(
        h,
        "<h2>Timings</h2><table><tr><th class=\"l\">stage</th><th>seconds</th></tr>"
    );
    for (k, v) in &report.timings {
        let _ = writeln!(h, "<tr><td class=\"l\">{}</td><td>{v:.2}</td></tr>", esc(k));
    }
    let _ = writeln!(h, "</table>");
    let mut order: Vec<&Region> = regions.iter().collect();
    order.sort_by(|a, b| b.points.cmp(&a.points).then(a.id.cmp(&b.id)));
    let _ = writeln!(
        h,
        "<h2>Regions</h2><p>{} regions{}; all are in changes.geojson and report.json. Heights \
         and centroids are in the CRS's units ({}), areas in m².</p>\n\
         <table><tr><th>id</th><th class=\"l\">change</th><th>points</th><th>area m²</th><th>z min</th><th>z max</th>\
         <th>centroid x</th><th>centroid y</th><th class=\"l\">tiles</th></tr>",
        regions.len(),
        if regions.len() > MAX_REGION_ROWS {
            format!(", the {MAX_REGION_ROWS} largest shown")
        } else {
            String::new()
        },
        esc(&report.units)
    );
    for r in order.iter().take(MAX_REGION_ROWS) {
        let tiles: Vec<String> = r.tiles.iter().map(|t| t.to_string()).collect();
        let _ = writeln!(
            h,
            "<tr><td>{}</td><td class=\"l\">{}</td><td>{}</td><td>{:.1}</td><td>{:.2}</td><td>{:.2}</td><td>{:.2}</td><td>{:.2}</td><td class=\"l\">{}</td></tr>",
            r.id,
            r.change.name(),
            r.points,
            r.area_m2,
            r.z_min,
            r.z_max,
            r.centroid[0],
            r.centroid[1],
            esc(&tiles.join(" "))
        );
    }
    let _ = writeln!(h, "</table></body></html>");
    crate::io::write_atomic(path, |w| w.write_all(h.as_bytes()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(super::base64(i.as_bytes()), o);
        }
    }
}
