//! The files a run leaves in its output folder (issue 7, README "Outputs"): the change layer
//! as `changes.ply`, `changes.las` and `changes.geojson`, the warp field, the registered
//! after cloud, and `report.json`.
//!
//! Sits at the end of [`super::stitch()`]. Every file is written atomically
//! ([`crate::io::write_atomic`], or the streaming PLY writer's rename), so a folder holds
//! complete files or none. The data files are byte-identical for the same inputs and config;
//! `report.json` differs only in its timings.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::stitch::{ChangeLayer, Region, StitchOptions, StitchReport};
use super::{
    CompareRecord, PipelineError, RegisterRecord, StageCountsRecord, StageSummary, TileState,
};
use crate::cloud::{Cloud, ScalarField, ScalarType};
use crate::config::Config;
use crate::crs::{Crs, Transformer};
use crate::eval::{ChangePoint, ChangeSet};
use crate::io::las::{write_las_chunks, LasLayerInfo};
use crate::io::ply::{default_properties, PlyWriter};
use crate::register::WarpField;
use crate::store::{Epoch, Store, StoreError, UnitScale};
use crate::tiling::TileId;

/// Receives each after tile's warped core points (or the error reading the tile) as
/// `after_registered.ply` is written.
pub type AfterTileSink<'a> = dyn FnMut(TileId, Result<&[[f64; 3]], &StoreError>) + 'a;

/// Writes the change layer and the warp field into `dir`; returns the paths written. The
/// registered after cloud needs no layer: [`write_registered`] writes it, alongside.
pub fn write_layers(
    store: &Store,
    dir: &Path,
    layer: &ChangeLayer,
    field: &WarpField,
) -> Result<Vec<PathBuf>, PipelineError> {
    let mut out = Vec::new();
    // Both point files stream the layer tile by tile, in the CRS's units.
    let units = store.units();
    let ply = dir.join("changes.ply");
    crate::eval::write_changes_ply_with(&ply, layer.points, store.crs(), |sink| {
        layer.for_each_tile(|_, set| {
            for p in &set.points {
                sink(&ChangePoint {
                    xyz: units.to_crs(p.xyz),
                    ..*p
                })?;
            }
            Ok(())
        })
    })?;
    out.push(ply);

    let las = dir.join("changes.las");
    let info = LasLayerInfo {
        bounds: layer.bounds,
        point_ids_sequential: layer.point_ids_sequential,
    };
    let template = changes_cloud(&ChangeSet::default(), units);
    write_las_chunks(
        &las,
        &template,
        info,
        store.crs(),
        &Default::default(),
        |sink| layer.for_each_tile(|_, set| Ok(sink(&changes_cloud(set, units))?)),
    )?;
    out.push(las);

    let geojson = dir.join("changes.geojson");
    let doc = GeoJson::new(&layer.regions, store.crs()).map_err(|msg| PipelineError::Result {
        path: geojson.clone(),
        msg,
    })?;
    super::write_json(&geojson, &doc)?;
    out.push(geojson);

    let warp = dir.join("warp_field.json");
    let text = serde_json::to_vec(field).map_err(|e| PipelineError::Result {
        path: warp.clone(),
        msg: e.to_string(),
    })?;
    crate::io::write_atomic(&warp, |w| w.write_all(&text))?;
    out.push(warp);
    Ok(out)
}

/// The change set as a cloud for LAS, in the CRS's units: colour, and extra bytes epoch,
/// change, response, region and point_id.
fn changes_cloud(set: &ChangeSet, units: UnitScale) -> Cloud {
    let n = set.len();
    let mut c = Cloud::default();
    let mut color = Vec::with_capacity(n);
    let field = |name: &str, ty| ScalarField {
        name: name.into(),
        ty,
        values: Vec::with_capacity(n),
    };
    let mut fields = [
        field("epoch", ScalarType::U8),
        field("change", ScalarType::U8),
        field("response", ScalarType::F32),
        field("region", ScalarType::I32),
    ];
    for p in &set.points {
        c.push_xyz(units.to_crs(p.xyz), p.point_id);
        color.push(p.change.color());
        fields[0].values.push(p.epoch as u8 as f64);
        fields[1].values.push(p.change.code() as f64);
        fields[2].values.push(p.response_m as f64);
        fields[3].values.push(p.region as f64);
    }
    c.color = Some(color);
    c.extra = fields.into();
    c
}

/// The regions as a GeoJSON FeatureCollection: EPSG:4326 longitude/latitude (RFC 7946) when
/// the CRS is known, with the projected CRS named in `crs_projected` (and the coordinates'
/// system in `coordinate_system`: a FeatureCollection must not have a `coordinates` member,
/// RFC 7946 section 7.1); the inputs' own
/// coordinates (with a warning) when it is not. It serialises feature by feature, each built
/// as it is written, so memory holds one feature's text at a time, not the collection's (a
/// 3 km² city has 16k regions: the whole document as a JSON tree took 140 MB). Its keys are
/// in the order a JSON object of them prints in.
struct GeoJson<'a> {
    regions: &'a [Region],
    to_geo: Option<Transformer>,
    crs_name: Option<String>,
}

impl<'a> GeoJson<'a> {
    fn new(regions: &'a [Region], crs: Option<&Crs>) -> Result<Self, String> {
        let to_geo = match crs {
            Some(c) if !c.is_geographic() => Some(
                Transformer::new(c, &Crs::from_epsg(4326))
                    .map_err(|e| format!("cannot transform {c} to EPSG:4326: {e}"))?,
            ),
            _ => None,
        };
        Ok(GeoJson {
            regions,
            to_geo,
            crs_name: crs.map(|c| c.to_string()),
        })
    }
}

impl Serialize for GeoJson<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let coordinates = if self.to_geo.is_some() {
            "EPSG:4326 longitude, latitude"
        } else {
            "input coordinates"
        };
        let mut m = s.serialize_map(Some(5))?;
        m.serialize_entry("coordinate_system", coordinates)?;
        m.serialize_entry("crs_projected", &self.crs_name)?;
        m.serialize_entry("features", &Features(self))?;
        m.serialize_entry("name", "citydiff changes")?;
        m.serialize_entry("type", "FeatureCollection")?;
        m.end()
    }
}

/// The features of a [`GeoJson`].
struct Features<'a>(&'a GeoJson<'a>);

impl Serialize for Features<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::{Error, SerializeSeq};
        let mut seq = s.serialize_seq(Some(self.0.regions.len()))?;
        for r in self.0.regions {
            seq.serialize_element(&feature(r, self.0.to_geo.as_ref()).map_err(S::Error::custom)?)?;
        }
        seq.end()
    }
}

/// One region as a GeoJSON Feature.
fn feature(r: &Region, to_geo: Option<&Transformer>) -> Result<serde_json::Value, String> {
    let tr = |p: [f64; 3]| -> Result<[f64; 3], String> {
        match to_geo {
            Some(t) => t.transform_point(p).map_err(|e| format!("{p:?}: {e}")),
            None => Ok(p),
        }
    };
    let z = 0.5 * (r.z_min + r.z_max);
    let ring: Vec<serde_json::Value> = r
        .footprint
        .iter()
        .map(|q| tr([q[0], q[1], z]).map(|g| serde_json::json!([g[0], g[1]])))
        .collect::<Result<_, String>>()?;
    let c = tr(r.centroid)?;
    Ok(serde_json::json!({
        "type": "Feature",
        "id": r.id,
        "properties": {
            "id": r.id,
            "change": r.change.name(),
            "points": r.points,
            "area_m2": r.area_m2,
            "z_min": r.z_min,
            "z_max": r.z_max,
            "centroid_x": r.centroid[0],
            "centroid_y": r.centroid[1],
            "centroid_z": r.centroid[2],
            "centroid_lon": to_geo.map(|_| c[0]),
            "centroid_lat": to_geo.map(|_| c[1]),
            "tiles": r.tiles.iter().map(|t| t.to_string()).collect::<Vec<_>>(),
        },
        "geometry": {"type": "Polygon", "coordinates": [ring]},
    }))
}

/// Streams every after tile's core points, moved by `field`, into one PLY at `path`
/// (`after_registered.ply`), passing each tile's warped points (or its read error) to
/// `on_tile`, in the store's tile order.
pub fn write_registered(
    store: &Store,
    field: &WarpField,
    path: &Path,
    warnings: &mut Vec<String>,
    on_tile: &mut AfterTileSink<'_>,
) -> Result<(), PipelineError> {
    let mut writer: Option<PlyWriter> = None;
    for &id in store.tiles() {
        if store.tile_entry(Epoch::After, id).is_none() {
            continue;
        }
        let view = match store.tile(Epoch::After, id) {
            Ok(v) => v,
            Err(e) => {
                warnings.push(format!("after_registered.ply lacks tile {id}: {e}"));
                on_tile(id, Err(&e));
                continue;
            }
        };
        let mut cloud = view.to_cloud_range(view.core_range());
        field.apply_all(&mut cloud.xyz);
        on_tile(id, Ok(&cloud.xyz));
        store.units().all_to_crs(&mut cloud.xyz);
        if writer.is_none() {
            let mut comments =
                vec!["citydiff: the after epoch warped onto the before epoch".into()];
            comments.extend(store.crs().and_then(crate::io::ply::crs_comment));
            writer = Some(PlyWriter::create(
                path,
                &default_properties(&cloud.schema()),
                &comments,
            )?);
        }
        if let Some(w) = writer.as_mut() {
            w.write_chunk(&cloud)?;
        }
    }
    match writer {
        Some(w) => {
            w.finish()?;
        }
        None => {
            let empty = Cloud::default();
            crate::io::ply::write_ply(path, &empty, &default_properties(&empty.schema()), &[])?;
        }
    }
    Ok(())
}

/// One tile's line in the report.
#[derive(Debug, Clone, Serialize)]
pub struct TileLine {
    pub tile: TileId,
    pub register: TileState,
    pub register_message: Option<String>,
    pub register_s: f64,
    pub loss_initial: Option<f64>,
    pub loss_final: Option<f64>,
    pub rigid_offset_m: Option<[f64; 3]>,
    pub compare: TileState,
    pub compare_message: Option<String>,
    pub compare_s: f64,
    pub disappeared: usize,
    pub appeared: usize,
    pub before_counts: Option<StageCountsRecord>,
    pub after_counts: Option<StageCountsRecord>,
}

/// `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport<'a> {
    pub created_by: String,
    pub inputs: Vec<(String, PathBuf)>,
    pub store: PathBuf,
    pub crs: Option<String>,
    pub crs_name: Option<String>,
    /// What the outputs' positions, heights and centroids are in (the CRS's units; areas
    /// are in m² whatever they are).
    pub units: String,
    pub input_points: Vec<(Epoch, u64)>,
    /// The configuration, with `[tiling]` the store's grid (the one used, whatever the
    /// configuration given to a later stage says).
    pub parameters: Config,
    /// Wall time per stage of this process, seconds.
    pub timings: Vec<(String, f64)>,
    pub stages: Vec<StageSummary>,
    pub summary: &'a StitchReport,
    pub tiles: Vec<TileLine>,
    pub regions: &'a [Region],
}

impl<'a> RunReport<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &Store,
        cfg: &'a Config,
        opts: &StitchOptions,
        timings: &[(String, f64)],
        summary: &'a StitchReport,
        compare: &[CompareRecord],
        register: &[RegisterRecord],
        regions: &'a [Region],
    ) -> Self {
        let m = store.manifest();
        let tiles = compare
            .iter()
            .zip(register)
            .map(|(c, r)| TileLine {
                tile: c.tile,
                register: r.state.clone(),
                register_message: r.message.clone(),
                register_s: r.elapsed_s,
                loss_initial: r.warp.as_ref().map(|w| w.loss_initial),
                loss_final: r.warp.as_ref().map(|w| w.loss_final),
                rigid_offset_m: r.warp.as_ref().map(|w| w.rigid_offset_m),
                compare: c.state.clone(),
                compare_message: c.message.clone(),
                compare_s: c.elapsed_s,
                disappeared: c.disappeared,
                appeared: c.appeared,
                before_counts: c.before_counts.clone(),
                after_counts: c.after_counts.clone(),
            })
            .collect();
        RunReport {
            created_by: format!("citydiff {}", env!("CARGO_PKG_VERSION")),
            inputs: if opts.inputs.is_empty() {
                m.epochs
                    .iter()
                    .map(|e| (e.epoch.to_string(), e.source.clone()))
                    .collect()
            } else {
                opts.inputs.clone()
            },
            store: store.dir().to_path_buf(),
            crs: m.crs.clone(),
            crs_name: m.crs_name.clone(),
            units: crate::inspect::units_text(store.crs()),
            input_points: m.epochs.iter().map(|e| (e.epoch, e.input_count)).collect(),
            parameters: {
                let mut p = cfg.clone();
                let g = &m.grid;
                // Only where they differ: metres to units and back need not be exact.
                if crate::tiling::Grid::from_config(cfg, g.unit_m)
                    .ok()
                    .as_ref()
                    != Some(g)
                {
                    p.tiling.tile_size_m = g.tile_size * g.unit_m;
                    p.tiling.buffer_m = g.buffer * g.unit_m;
                    p.tiling.origin_m = [g.origin[0] * g.unit_m, g.origin[1] * g.unit_m];
                }
                p
            },
            timings: timings.to_vec(),
            stages: opts.stages.clone(),
            summary,
            tiles,
            regions,
        }
    }
}
