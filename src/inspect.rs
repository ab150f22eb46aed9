//! `citydiff inspect`: what an input holds, read the way every later stage reads it.
//!
//! Streams the input through [`crate::io::open`] (so it also validates the whole file: a
//! truncated or corrupt input fails here with the reader's error) and gathers the format,
//! point count, bounds, CRS, attributes and, for SfM inputs, the track-length histogram and
//! the model's cameras and images.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::cloud::{Aabb, Cloud};
use crate::io::{self, IoError, ReadOptions};

/// What `inspect` found.
#[derive(Debug, Clone, Serialize)]
pub struct InspectReport {
    pub path: PathBuf,
    pub format: String,
    pub encoding: String,
    pub files: Vec<PathBuf>,
    pub point_count: u64,
    /// Count the header announced, where it differs from what was read.
    pub header_point_count: Option<u64>,
    pub bounds: Option<Aabb>,
    pub crs: Option<String>,
    /// The units of `bounds` (the CRS's; the input's own without a CRS).
    pub units: String,
    pub attributes: Vec<String>,
    /// `track_histogram[n]` = points seen by `n` images (SfM inputs only).
    pub track_histogram: Vec<u64>,
    pub mean_track_len: Option<f64>,
    /// Points per ASPRS class, `(class, count)` sorted by class (LiDAR inputs).
    pub classes: Vec<(u8, u64)>,
    /// The SfM model, for COLMAP inputs.
    pub model: Option<crate::io::colmap::ModelSummary>,
    /// What the user should know (a `--crs` the input overrides with its own); also on stderr.
    pub warnings: Vec<String>,
}

/// Inspects a file, a COLMAP model folder, a folder or a glob of tiles.
pub fn inspect_path(
    path: &Path,
    opts: &ReadOptions,
    chunk_points: usize,
) -> Result<InspectReport, IoError> {
    let mut reader = io::open(path, opts)?;
    let info = reader.info().clone();
    let mut chunk = Cloud::default();
    let mut count = 0u64;
    let mut bounds = Aabb::empty();
    let mut hist: Vec<u64> = Vec::new();
    let mut classes = [0u64; 256];
    while reader.read_chunk(&mut chunk, chunk_points)? > 0 {
        count += chunk.len() as u64;
        for p in &chunk.xyz {
            bounds.extend(*p);
        }
        if let Some(t) = &chunk.track_len {
            for &n in t {
                let n = n as usize;
                if hist.len() <= n {
                    hist.resize(n + 1, 0);
                }
                hist[n] += 1;
            }
        }
        if let Some(c) = &chunk.classification {
            for &k in c {
                classes[k as usize] += 1;
            }
        }
    }
    let tracked: u64 = hist.iter().sum();
    let mean_track_len = (tracked > 0).then(|| {
        hist.iter()
            .enumerate()
            .map(|(n, c)| n as f64 * *c as f64)
            .sum::<f64>()
            / tracked as f64
    });
    let model = if crate::io::colmap::is_model_dir(&info.path) {
        Some(crate::io::colmap::summarize(
            &crate::io::colmap::read_model(&info.path)?,
        ))
    } else {
        None
    };
    Ok(InspectReport {
        path: path.to_path_buf(),
        format: info.format.to_string(),
        encoding: info.encoding.clone(),
        files: info.files.clone(),
        point_count: count,
        header_point_count: info.point_count.filter(|&n| n != count),
        bounds: (!bounds.is_empty()).then_some(bounds),
        crs: info.crs.as_ref().map(|c| c.to_string()),
        units: units_text(info.crs.as_ref()),
        attributes: info.schema.attribute_names(),
        track_histogram: hist,
        mean_track_len,
        classes: classes
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(k, n)| (k as u8, *n))
            .collect(),
        model,
        warnings: info.crs_not_used(opts).into_iter().collect(),
    })
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "path        {}", self.path.display())?;
        writeln!(f, "format      {} ({})", self.format, self.encoding)?;
        if self.files.len() > 1 {
            writeln!(f, "files       {}", self.files.len())?;
            for p in &self.files {
                writeln!(f, "            {}", p.display())?;
            }
        }
        write!(f, "points      {}", self.point_count)?;
        if let Some(h) = self.header_point_count {
            write!(f, " (header says {h})")?;
        }
        writeln!(f)?;
        if let Some(b) = &self.bounds {
            writeln!(
                f,
                "bounds min  {:.3} {:.3} {:.3}",
                b.min[0], b.min[1], b.min[2]
            )?;
            writeln!(
                f,
                "bounds max  {:.3} {:.3} {:.3}",
                b.max[0], b.max[1], b.max[2]
            )?;
            writeln!(
                f,
                "extent      {:.3} x {:.3} x {:.3}",
                b.max[0] - b.min[0],
                b.max[1] - b.min[1],
                b.max[2] - b.min[2]
            )?;
        }
        writeln!(
            f,
            "crs         {}",
            self.crs
                .as_deref()
                .unwrap_or("none (give one with --crs EPSG:NNNN)")
        )?;
        writeln!(f, "units       {}", self.units)?;
        writeln!(f, "attributes  {}", self.attributes.join(", "))?;
        if !self.classes.is_empty() {
            let parts: Vec<String> = self
                .classes
                .iter()
                .map(|(k, n)| format!("{k}:{n}"))
                .collect();
            writeln!(f, "classes     {}", parts.join(" "))?;
        }
        if !self.track_histogram.is_empty() {
            writeln!(f, "track length histogram (images per point: points)")?;
            let total: u64 = self.track_histogram.iter().sum();
            let peak = self
                .track_histogram
                .iter()
                .copied()
                .max()
                .unwrap_or(1)
                .max(1);
            for (n, &c) in self.track_histogram.iter().enumerate() {
                if c == 0 {
                    continue;
                }
                let bar = "#".repeat(((c as f64 / peak as f64) * 40.0).ceil() as usize);
                writeln!(
                    f,
                    "  {n:>4}: {c:>9} {:>5.1}% {bar}",
                    100.0 * c as f64 / total as f64
                )?;
            }
            if let Some(m) = self.mean_track_len {
                writeln!(f, "  mean track length {m:.2}")?;
            }
        }
        if let Some(m) = &self.model {
            write!(f, "{m}")?;
        }
        Ok(())
    }
}

/// What the positions of an input in `crs` are measured in, as `inspect` gives its bounds
/// (and the outputs give positions back: `report.json`'s `units`).
pub fn units_text(crs: Option<&crate::crs::Crs>) -> String {
    let Some(c) = crs else {
        return "the input's own (no CRS)".into();
    };
    let name = |m: f64| {
        if m == 1.0 {
            "metres".to_string()
        } else if (m - crate::crs::US_SURVEY_FOOT_M).abs() < 1e-15 {
            format!("US survey feet ({m} m)")
        } else if m == 0.3048 {
            "feet (0.3048 m)".to_string()
        } else {
            format!("units of {m} m")
        }
    };
    let horizontal = if c.kind == crate::crs::CrsKind::Geographic {
        "degrees".to_string()
    } else {
        name(c.horizontal_unit_m)
    };
    format!("x, y in {horizontal}; z in {}", name(c.vertical_unit_m))
}
