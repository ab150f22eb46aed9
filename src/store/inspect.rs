//! `citydiff inspect STORE`: the grid, per-tile counts of both epochs, warnings, and a
//! top-down density map.
//!
//! [`inspect_store`] opens the store and every tile (so it also verifies every checksum), and
//! [`density_png`] draws the core points of both epochs from above: before in cyan, after in
//! red, both in white, tile cores outlined in grey.

use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{Epoch, Store, StoreError};
use crate::tiling::{Grid, TileId};

/// Counts of one tile, both epochs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TileSummary {
    pub id: TileId,
    /// Core and buffer points, before.
    pub before: [u64; 2],
    /// Core and buffer points, after.
    pub after: [u64; 2],
}

/// Totals of one epoch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochSummary {
    pub epoch: Epoch,
    pub source: PathBuf,
    pub format: String,
    pub input_count: u64,
    /// Input points flagged withheld (LAS), left out of the store.
    pub withheld_points: u64,
    pub core_points: u64,
    pub buffer_points: u64,
    pub tiles_with_points: usize,
    pub cameras: usize,
    pub images: usize,
    /// The trajectory file the epoch's views come from (an input without cameras).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<PathBuf>,
    /// How the trajectory's positions were matched to the returns, where they were.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor_rays: Option<super::sensors::SensorRays>,
    pub columns: Vec<String>,
    pub dropped_attributes: Vec<String>,
}

/// What `inspect` shows of a store.
#[derive(Debug, Clone, Serialize)]
pub struct StoreSummary {
    pub dir: PathBuf,
    pub format_version: u32,
    pub created_by: String,
    pub crs: Option<String>,
    /// Metres per CRS unit (horizontal, vertical) by which the positions were converted to
    /// metres; `None` for a metric CRS or none ([`super::UnitScale`]).
    pub metres_per_unit: Option<[f64; 2]>,
    pub grid: Grid,
    pub epochs: Vec<EpochSummary>,
    /// Every tile, Morton order.
    pub tiles: Vec<TileSummary>,
    /// Bytes of the tile files.
    pub store_bytes: u64,
    /// The ingest's warnings, then what inspect noticed.
    pub warnings: Vec<String>,
}

/// Opens the store in `dir`, verifies every tile, and summarises it.
pub fn inspect_store(dir: &Path) -> Result<StoreSummary, StoreError> {
    let store = Store::open(dir)?;
    let m = store.manifest();
    let mut tiles = Vec::with_capacity(store.tiles().len());
    let mut store_bytes = 0;
    for &id in store.tiles() {
        let mut counts = [[0u64; 2]; 2];
        for e in Epoch::ALL {
            let view = store.tile(e, id)?;
            counts[e.index()] = [
                view.core_len() as u64,
                (view.len() - view.core_len()) as u64,
            ];
            store_bytes += store.tile_entry(e, id).map_or(0, |t| t.byte_size);
        }
        tiles.push(TileSummary {
            id,
            before: counts[0],
            after: counts[1],
        });
    }
    let mut epochs = Vec::new();
    for e in Epoch::ALL {
        let em = &m.epochs[e.index()];
        let c = em.columns;
        let mut columns = vec![
            "position".to_string(),
            "point_id".into(),
            "membership".into(),
        ];
        for (on, name) in [
            (c.color, "color"),
            (c.track_len, "track_len"),
            (c.intensity, "intensity"),
            (c.classification, "classification"),
            (c.track_images, "track_images"),
        ] {
            if on {
                columns.push(name.into());
            }
        }
        let (n_cameras, n_images) = store.camera_counts(e);
        epochs.push(EpochSummary {
            epoch: e,
            source: em.source.clone(),
            format: em.format.clone(),
            input_count: em.input_count,
            withheld_points: em.withheld_points,
            core_points: em.tiles.iter().map(|t| t.core_count).sum(),
            buffer_points: em.tiles.iter().map(|t| t.buffer_count).sum(),
            tiles_with_points: em.tiles.iter().filter(|t| t.core_count > 0).count(),
            cameras: n_cameras,
            images: n_images,
            trajectory: em.cameras.as_ref().and_then(|c| c.trajectory.clone()),
            sensor_rays: em.cameras.as_ref().and_then(|c| c.sensor_rays),
            columns,
            dropped_attributes: em.dropped_attributes.clone(),
        });
    }
    let mut warnings = m.warnings.clone();
    for es in &epochs {
        if es.core_points + es.withheld_points != es.input_count {
            warnings.push(format!(
                "the {} epoch's core points ({}) and withheld points ({}) differ from its input count ({})",
                es.epoch, es.core_points, es.withheld_points, es.input_count
            ));
        }
    }
    Ok(StoreSummary {
        dir: dir.to_path_buf(),
        format_version: m.format_version,
        created_by: m.created_by.clone(),
        crs: m.crs_name.clone(),
        metres_per_unit: m.metres_per_unit.filter(|u| *u != [1.0, 1.0]),
        grid: *store.grid(),
        epochs,
        tiles,
        store_bytes,
        warnings,
    })
}

/// Tiles listed one by one in the text summary; the rest are counted.
const LISTED_TILES: usize = 60;

impl fmt::Display for StoreSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "store      {} (format {}, {})",
            self.dir.display(),
            self.format_version,
            self.created_by
        )?;
        writeln!(f, "crs        {}", self.crs.as_deref().unwrap_or("none"))?;
        if let Some([h, v]) = self.metres_per_unit {
            writeln!(
                f,
                "units      positions in metres: x and y times {h} m, z times {v} m per CRS unit"
            )?;
        }
        writeln!(
            f,
            "grid       {} m tiles, {} m buffer, origin ({}, {}), {} tiles, {:.1} MiB",
            self.grid.tile_size_m(),
            self.grid.buffer_m(),
            self.grid.origin[0],
            self.grid.origin[1],
            self.tiles.len(),
            self.store_bytes as f64 / 1048576.0
        )?;
        for e in &self.epochs {
            writeln!(
                f,
                "{:<10} {} points ({} core in {} tiles, {} buffer copies) from {} ({}); columns {}{}{}",
                e.epoch.to_string(),
                e.input_count,
                e.core_points,
                e.tiles_with_points,
                e.buffer_points,
                e.source.display(),
                e.format,
                e.columns.join(", "),
                if e.images > 0 {
                    format!("; {}", super::views_text(e.cameras, e.images, e.trajectory.as_deref(), e.sensor_rays.as_ref()))
                } else {
                    String::new()
                },
                if e.dropped_attributes.is_empty() {
                    String::new()
                } else {
                    format!("; not stored: {}", e.dropped_attributes.join(", "))
                }
            )?;
        }
        writeln!(
            f,
            "{:>14} {:>12} {:>10} {:>12} {:>10}",
            "tile", "before core", "buffer", "after core", "buffer"
        )?;
        for t in self.tiles.iter().take(LISTED_TILES) {
            let flag = match (t.before[0] > 0, t.after[0] > 0) {
                (true, false) => "  before only",
                (false, true) => "  after only",
                _ => "",
            };
            writeln!(
                f,
                "{:>14} {:>12} {:>10} {:>12} {:>10}{flag}",
                t.id.to_string(),
                t.before[0],
                t.before[1],
                t.after[0],
                t.after[1]
            )?;
        }
        if self.tiles.len() > LISTED_TILES {
            writeln!(
                f,
                "{:>14} ({} more; --json lists all)",
                "...",
                self.tiles.len() - LISTED_TILES
            )?;
        }
        for w in &self.warnings {
            writeln!(f, "warning    {w}")?;
        }
        Ok(())
    }
}

/// The `Software` text of every PNG [`density_png`] writes: a file that has it is a density
/// map, which a later `--density-png` may replace; any other file is the user's.
pub const DENSITY_PNG_SOFTWARE: &str = "citydiff density map";

/// Whether the file at `path` is a PNG that [`density_png`] wrote (its `tEXt` chunk, which
/// comes before the image data, within the first kilobyte).
pub fn is_density_png(path: &Path) -> bool {
    use std::io::Read;
    let mut head = Vec::with_capacity(1024);
    let read = std::fs::File::open(path).and_then(|f| f.take(1024).read_to_end(&mut head));
    let mark = format!("tEXtSoftware\0{DENSITY_PNG_SOFTWARE}");
    read.is_ok()
        && head.starts_with(b"\x89PNG\r\n\x1a\n")
        && head.windows(mark.len()).any(|w| w == mark.as_bytes())
}

/// What [`density_png`] drew.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DensityMap {
    pub path: PathBuf,
    pub width_px: u32,
    pub height_px: u32,
    /// Ground size of a pixel, metres.
    pub pixel_size: f64,
    /// The most core points of one epoch in one pixel.
    pub max_count: u32,
}

/// Longest side of the density map, pixels.
const MAX_SIDE_PX: f64 = 2048.0;

/// Writes a top-down density map of both epochs' core points to `path` (PNG, RGB):
/// before in cyan, after in red, both in white (log scale); tile cores outlined in grey.
pub fn density_png(store: &Store, path: &Path) -> Result<DensityMap, StoreError> {
    let grid = *store.grid();
    let tiles = store.tiles();
    let png_err = |msg: String| StoreError::Png {
        path: path.to_path_buf(),
        msg,
    };
    let (mut x0, mut y0, mut x1, mut y1) = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for &id in tiles {
        let b = grid.core_bounds(id);
        x0 = x0.min(b.min[0]);
        y0 = y0.min(b.min[1]);
        x1 = x1.max(b.max[0]);
        y1 = y1.max(b.max[1]);
    }
    if tiles.is_empty() {
        (x0, y0, x1, y1) = (0.0, 0.0, grid.tile_size, grid.tile_size);
    }
    let extent = (x1 - x0).max(y1 - y0);
    // Whole pixels per tile, so that the outlines fall on pixel rows.
    let px_per_tile = (MAX_SIDE_PX * grid.tile_size / extent)
        .floor()
        .clamp(1.0, 512.0);
    let pixel = grid.tile_size / px_per_tile;
    let w = ((x1 - x0) / pixel).round().max(1.0) as usize;
    let h = ((y1 - y0) / pixel).round().max(1.0) as usize;
    let mut counts = vec![[0u32; 2]; w * h];
    for &id in tiles {
        for e in Epoch::ALL {
            let view = store.tile(e, id)?;
            let o = view.origin();
            for p in &view.positions_local()[view.core_range()] {
                let col = ((o[0] - x0 + f64::from(p[0])) / pixel).floor();
                let row = ((y1 - o[1] - f64::from(p[1])) / pixel).floor();
                if col >= 0.0 && row >= 0.0 && (col as usize) < w && (row as usize) < h {
                    let c = &mut counts[row as usize * w + col as usize][e.index()];
                    *c = c.saturating_add(1);
                }
            }
        }
    }
    let max_count = counts
        .iter()
        .flat_map(|c| c.iter())
        .copied()
        .max()
        .unwrap_or(0);
    let scale = f64::from(max_count.max(1)).ln_1p();
    let level = |c: u32| -> u8 {
        if c == 0 {
            0
        } else {
            (64.0 + 191.0 * f64::from(c).ln_1p() / scale).min(255.0) as u8
        }
    };
    let step = px_per_tile as usize;
    let mut rgb = vec![0u8; w * h * 3];
    for row in 0..h {
        for col in 0..w {
            let [b, a] = counts[row * w + col];
            let (lb, la) = (level(b), level(a));
            let mut px = [la, lb, lb];
            if b == 0 && a == 0 {
                // Tile outlines: the last pixel row and column of each core, measured from the
                // grid-aligned corner (x0, y1).
                let edge = (col + 1) % step == 0 || row % step == 0;
                let g = if edge { 70 } else { 0 };
                px = [g, g, g];
            }
            rgb[(row * w + col) * 3..(row * w + col) * 3 + 3].copy_from_slice(&px);
        }
    }
    let (wu, hu) = (
        u32::try_from(w).unwrap_or(u32::MAX),
        u32::try_from(h).unwrap_or(u32::MAX),
    );
    let mut encoded = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut encoded, wu, hu);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // The mark by which a later run knows the file as a density map it may replace.
        enc.add_text_chunk("Software".into(), DENSITY_PNG_SOFTWARE.into())
            .map_err(|e| png_err(e.to_string()))?;
        let mut writer = enc.write_header().map_err(|e| png_err(e.to_string()))?;
        writer
            .write_image_data(&rgb)
            .map_err(|e| png_err(e.to_string()))?;
    }
    crate::io::write_atomic(path, |f| f.write_all(&encoded)).map_err(|e| png_err(e.to_string()))?;
    Ok(DensityMap {
        path: path.to_path_buf(),
        width_px: wu,
        height_px: hu,
        pixel_size: pixel,
        max_count,
    })
}
