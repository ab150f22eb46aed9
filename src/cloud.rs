//! The in-memory point cloud: columns of one chunk of points.
//!
//! Every reader in [`crate::io`] fills a [`Cloud`] chunk by chunk, every later stage (tiling,
//! registration, comparison) works on `Cloud`s, and the writers take one. A `Cloud` is
//! columnar ("struct of arrays"): positions are always present, every other attribute is an
//! optional column of the same length.
//!
//! # Positions and units
//!
//! Positions are `f64` world coordinates in the cloud's CRS (metres for projected CRSs).
//! At UTM-sized coordinates (easting 10^5–10^6 m, northing up to 10^7 m) an `f64` keeps a
//! resolution of about 2 nm, so millimetre precision is never at risk. The alternative, `f32`
//! offsets from an `f64` origin, halves the memory of this column (12 instead of 24 bytes per
//! point) but has a resolution of only 0.06 mm at 1 km from the origin and 0.5 mm at 4 km,
//! so it is only safe per tile: the tile store ([`crate::store`]) uses it there, with each
//! tile's origin at its corner, and keeps this `f64` model everywhere else.
//!
//! # Point ids
//!
//! `point_id` is stable: the COLMAP `POINT3D_ID` for SfM models, otherwise the 0-based index of
//! the point in its input (for a directory or glob of tiles, the index in the concatenation of
//! the files in sorted path order).
//!
//! ```
//! use citydiff::cloud::Cloud;
//! let mut c = Cloud::default();
//! c.push_xyz([500_000.001, 4_000_000.002, 12.0], 0);
//! assert_eq!(c.len(), 1);
//! assert!(c.bounds().unwrap().contains_xy(500_000.001, 4_000_000.002));
//! ```

use serde::{Deserialize, Serialize};

/// Axis-aligned bounding box in world units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Aabb {
    /// An empty box that any point extends.
    pub fn empty() -> Self {
        Aabb {
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
        }
    }

    pub fn is_empty(&self) -> bool {
        self.min[0] > self.max[0]
    }

    pub fn extend(&mut self, p: [f64; 3]) {
        for (k, v) in p.into_iter().enumerate() {
            self.min[k] = self.min[k].min(v);
            self.max[k] = self.max[k].max(v);
        }
    }

    pub fn union(&self, o: &Aabb) -> Aabb {
        let mut b = *self;
        if !o.is_empty() {
            b.extend(o.min);
            b.extend(o.max);
        }
        b
    }

    pub fn contains_xy(&self, x: f64, y: f64) -> bool {
        x >= self.min[0] && x <= self.max[0] && y >= self.min[1] && y <= self.max[1]
    }

    /// Whether `p` lies in the box (bounds included).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] && p[k] <= self.max[k])
    }

    /// Whether two boxes overlap (touching counts).
    pub fn intersects(&self, o: &Aabb) -> bool {
        (0..3).all(|k| self.min[k] <= o.max[k] && o.min[k] <= self.max[k])
    }

    /// The squared Euclidean distance from `p` to the box (0 inside; infinite for an empty
    /// box).
    pub fn dist_sq(&self, p: [f64; 3]) -> f64 {
        (0..3)
            .map(|k| {
                (self.min[k] - p[k])
                    .max(p[k] - self.max[k])
                    .max(0.0)
                    .powi(2)
            })
            .sum()
    }

    /// The box grown by `d` on every side.
    pub fn grown(&self, d: f64) -> Aabb {
        Aabb {
            min: [self.min[0] - d, self.min[1] - d, self.min[2] - d],
            max: [self.max[0] + d, self.max[1] + d, self.max[2] + d],
        }
    }

    /// Whether the xy footprints of two boxes overlap.
    pub fn intersects_xy(&self, o: &Aabb) -> bool {
        self.min[0] <= o.max[0]
            && o.min[0] <= self.max[0]
            && self.min[1] <= o.max[1]
            && o.min[1] <= self.max[1]
    }

    /// Footprint area in square world units.
    pub fn area_xy(&self) -> f64 {
        if self.is_empty() {
            0.0
        } else {
            (self.max[0] - self.min[0]) * (self.max[1] - self.min[1])
        }
    }
}

/// The storage type a scalar field had in its file, kept so that writers reproduce it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl ScalarType {
    /// Size of one value in bytes.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::I64 | ScalarType::U64 | ScalarType::F64 => 8,
        }
    }
}

/// An attribute the data model has no column for (a PLY property, a LAS extra byte, a PCD
/// field), kept by name. Values are held as `f64`, which is exact for every type up to 32 bits
/// and for 64-bit integers below 2^53.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScalarField {
    pub name: String,
    pub ty: ScalarType,
    pub values: Vec<f64>,
}

/// Image ids of a track kept per point ([`Cloud::track_images`]). Two spread over the track
/// already give the free-space check the same scores on the synthetic cities as the whole
/// track (mIoU 0.798 and 0.751 against 0.798 and 0.749); four leave room.
pub const TRACK_SAMPLE: usize = 4;
/// The id that fills the unused places of a [`Cloud::track_images`] entry.
pub const NO_IMAGE: u32 = u32::MAX;

/// Up to [`TRACK_SAMPLE`] of the distinct `images`, spread evenly over them in id order
/// (COLMAP numbers images in capture order, so these are spread along the drive), then
/// [`NO_IMAGE`]. `scratch` is reused between calls.
pub fn track_sample(
    images: impl IntoIterator<Item = u32>,
    scratch: &mut Vec<u32>,
) -> [u32; TRACK_SAMPLE] {
    scratch.clear();
    scratch.extend(images.into_iter().filter(|&i| i != NO_IMAGE));
    scratch.sort_unstable();
    scratch.dedup();
    let mut out = [NO_IMAGE; TRACK_SAMPLE];
    let n = scratch.len();
    if n <= TRACK_SAMPLE {
        out[..n].copy_from_slice(scratch);
    } else {
        for (j, o) in out.iter_mut().enumerate() {
            *o = scratch[j * (n - 1) / (TRACK_SAMPLE - 1)];
        }
    }
    out
}

/// Which optional columns a cloud (or a file) carries.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Schema {
    pub color: bool,
    pub normal: bool,
    pub track_len: bool,
    /// Up to [`TRACK_SAMPLE`] image ids of each point's track ([`Cloud::track_images`]).
    #[serde(default)]
    pub track_images: bool,
    pub intensity: bool,
    pub classification: bool,
    pub gps_time: bool,
    /// Names and types of the extra fields, in file order.
    pub extra: Vec<(String, ScalarType)>,
}

impl Schema {
    /// Human-readable attribute names, for `inspect`.
    pub fn attribute_names(&self) -> Vec<String> {
        let mut v = vec!["x".to_string(), "y".into(), "z".into()];
        for (on, name) in [
            (self.color, "color"),
            (self.normal, "normal"),
            (self.track_len, "track_len"),
            (self.track_images, "track_images"),
            (self.intensity, "intensity"),
            (self.classification, "classification"),
            (self.gps_time, "gps_time"),
        ] {
            if on {
                v.push(name.into());
            }
        }
        v.extend(self.extra.iter().map(|(n, _)| n.clone()));
        v
    }
}

/// A chunk of points as columns. See the module docs for units and ids.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Cloud {
    /// World positions, metres in a projected CRS.
    pub xyz: Vec<[f64; 3]>,
    /// Stable per-point id (see module docs).
    pub point_id: Vec<u64>,
    /// 8-bit RGB colour.
    pub color: Option<Vec<[u8; 3]>>,
    /// Unit normals (unoriented unless a stage says otherwise).
    pub normal: Option<Vec<[f32; 3]>>,
    /// SfM track length: the number of images that observe the point.
    pub track_len: Option<Vec<u32>>,
    /// Up to [`TRACK_SAMPLE`] `IMAGE_ID`s of the point's track, spread over it
    /// ([`track_sample`]), [`NO_IMAGE`] in the unused places: the images whose rays give the
    /// free-space check its evidence.
    pub track_images: Option<Vec<[u32; TRACK_SAMPLE]>>,
    /// LiDAR return intensity.
    pub intensity: Option<Vec<u16>>,
    /// ASPRS classification code.
    pub classification: Option<Vec<u8>>,
    /// GPS time of the return, seconds.
    pub gps_time: Option<Vec<f64>>,
    /// Attributes without a column of their own, kept by name.
    pub extra: Vec<ScalarField>,
}

impl Cloud {
    /// An empty cloud with the columns `schema` names, with room for `capacity` points.
    pub fn with_schema(schema: &Schema, capacity: usize) -> Self {
        fn col<T>(on: bool, cap: usize) -> Option<Vec<T>> {
            on.then(|| Vec::with_capacity(cap))
        }
        Cloud {
            xyz: Vec::with_capacity(capacity),
            point_id: Vec::with_capacity(capacity),
            color: col(schema.color, capacity),
            normal: col(schema.normal, capacity),
            track_len: col(schema.track_len, capacity),
            track_images: col(schema.track_images, capacity),
            intensity: col(schema.intensity, capacity),
            classification: col(schema.classification, capacity),
            gps_time: col(schema.gps_time, capacity),
            extra: schema
                .extra
                .iter()
                .map(|(name, ty)| ScalarField {
                    name: name.clone(),
                    ty: *ty,
                    values: Vec::with_capacity(capacity),
                })
                .collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// The schema of this cloud's columns.
    pub fn schema(&self) -> Schema {
        Schema {
            color: self.color.is_some(),
            normal: self.normal.is_some(),
            track_len: self.track_len.is_some(),
            track_images: self.track_images.is_some(),
            intensity: self.intensity.is_some(),
            classification: self.classification.is_some(),
            gps_time: self.gps_time.is_some(),
            extra: self.extra.iter().map(|f| (f.name.clone(), f.ty)).collect(),
        }
    }

    /// Empties every column but keeps the allocations (the reused chunk buffer).
    pub fn clear(&mut self) {
        self.xyz.clear();
        self.point_id.clear();
        if let Some(c) = &mut self.color {
            c.clear()
        }
        if let Some(c) = &mut self.normal {
            c.clear()
        }
        if let Some(c) = &mut self.track_len {
            c.clear()
        }
        if let Some(c) = &mut self.track_images {
            c.clear()
        }
        if let Some(c) = &mut self.intensity {
            c.clear()
        }
        if let Some(c) = &mut self.classification {
            c.clear()
        }
        if let Some(c) = &mut self.gps_time {
            c.clear()
        }
        for f in &mut self.extra {
            f.values.clear();
        }
    }

    /// Makes this cloud's columns match `schema` (adding or dropping columns) and clears it.
    pub fn reset_to(&mut self, schema: &Schema) {
        if self.schema() != *schema {
            *self = Cloud::with_schema(schema, self.xyz.capacity());
        } else {
            self.clear();
        }
    }

    /// Pushes a position and id only; valid for a cloud without optional columns.
    pub fn push_xyz(&mut self, p: [f64; 3], id: u64) {
        self.xyz.push(p);
        self.point_id.push(id);
    }

    /// Appends all points of `other`, which must have the same schema.
    ///
    /// # Panics
    /// If the schemas differ (a programming error, not an input error).
    pub fn append(&mut self, other: &Cloud) {
        assert_eq!(self.schema(), other.schema(), "append: schemas differ");
        self.xyz.extend_from_slice(&other.xyz);
        self.point_id.extend_from_slice(&other.point_id);
        fn ext<T: Clone>(a: &mut Option<Vec<T>>, b: &Option<Vec<T>>) {
            if let (Some(a), Some(b)) = (a, b) {
                a.extend_from_slice(b)
            }
        }
        ext(&mut self.color, &other.color);
        ext(&mut self.normal, &other.normal);
        ext(&mut self.track_len, &other.track_len);
        ext(&mut self.track_images, &other.track_images);
        ext(&mut self.intensity, &other.intensity);
        ext(&mut self.classification, &other.classification);
        ext(&mut self.gps_time, &other.gps_time);
        for (a, b) in self.extra.iter_mut().zip(&other.extra) {
            a.values.extend_from_slice(&b.values);
        }
    }

    /// Appends point `i` of `other` (same schema) to this cloud.
    pub fn push_from(&mut self, other: &Cloud, i: usize) {
        self.xyz.push(other.xyz[i]);
        self.point_id.push(other.point_id[i]);
        fn one<T: Clone>(a: &mut Option<Vec<T>>, b: &Option<Vec<T>>, i: usize) {
            if let (Some(a), Some(b)) = (a, b) {
                a.push(b[i].clone())
            }
        }
        one(&mut self.color, &other.color, i);
        one(&mut self.normal, &other.normal, i);
        one(&mut self.track_len, &other.track_len, i);
        one(&mut self.track_images, &other.track_images, i);
        one(&mut self.intensity, &other.intensity, i);
        one(&mut self.classification, &other.classification, i);
        one(&mut self.gps_time, &other.gps_time, i);
        for (a, b) in self.extra.iter_mut().zip(&other.extra) {
            a.values.push(b.values[i]);
        }
    }

    /// Bounding box of the positions, `None` when empty.
    pub fn bounds(&self) -> Option<Aabb> {
        if self.xyz.is_empty() {
            return None;
        }
        let mut b = Aabb::empty();
        for p in &self.xyz {
            b.extend(*p);
        }
        Some(b)
    }

    /// Index of the first point with a non-finite coordinate, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        self.xyz
            .iter()
            .position(|p| !p.iter().all(|v| v.is_finite()))
    }

    /// Checks that every column has the same length as `xyz`.
    pub fn is_consistent(&self) -> bool {
        let n = self.xyz.len();
        self.point_id.len() == n
            && self.color.as_ref().is_none_or(|c| c.len() == n)
            && self.normal.as_ref().is_none_or(|c| c.len() == n)
            && self.track_len.as_ref().is_none_or(|c| c.len() == n)
            && self.track_images.as_ref().is_none_or(|c| c.len() == n)
            && self.intensity.as_ref().is_none_or(|c| c.len() == n)
            && self.classification.as_ref().is_none_or(|c| c.len() == n)
            && self.gps_time.as_ref().is_none_or(|c| c.len() == n)
            && self.extra.iter().all(|f| f.values.len() == n)
    }

    /// The extra field called `name`, if present.
    pub fn extra_field(&self, name: &str) -> Option<&ScalarField> {
        self.extra.iter().find(|f| f.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn track_samples_spread_over_the_track() {
        let mut scratch = Vec::new();
        assert_eq!(
            track_sample([7, 3, 7], &mut scratch),
            [3, 7, NO_IMAGE, NO_IMAGE]
        );
        assert_eq!(track_sample([], &mut scratch), [NO_IMAGE; 4]);
        // Ten images: the first, the last and two spread between.
        assert_eq!(track_sample((10..20).rev(), &mut scratch), [10, 13, 16, 19]);
    }

    #[test]
    fn append_and_clear_keep_columns_consistent() {
        let schema = Schema {
            color: true,
            track_len: true,
            extra: vec![("error".into(), ScalarType::F32)],
            ..Default::default()
        };
        let mut a = Cloud::with_schema(&schema, 4);
        a.xyz.push([1.0, 2.0, 3.0]);
        a.point_id.push(7);
        a.color.as_mut().unwrap().push([1, 2, 3]);
        a.track_len.as_mut().unwrap().push(5);
        a.extra[0].values.push(0.5);
        let mut b = Cloud::with_schema(&schema, 0);
        b.append(&a);
        b.push_from(&a, 0);
        assert_eq!(b.len(), 2);
        assert!(b.is_consistent());
        assert_eq!(b.track_len.as_ref().unwrap(), &vec![5, 5]);
        b.clear();
        assert!(b.is_empty() && b.is_consistent());
        assert_eq!(b.schema(), schema);
    }

    #[test]
    fn distance_to_a_box() {
        let b = Aabb {
            min: [0.0, 0.0, 0.0],
            max: [2.0, 1.0, 1.0],
        };
        assert_eq!(b.dist_sq([1.0, 0.5, 0.5]), 0.0);
        assert_eq!(b.dist_sq([5.0, 0.5, 0.5]), 9.0);
        assert_eq!(b.dist_sq([-3.0, 5.0, 1.0]), 25.0);
        assert_eq!(Aabb::empty().dist_sq([0.0; 3]), f64::INFINITY);
    }

    #[test]
    fn bounds_and_non_finite() {
        let mut c = Cloud::default();
        assert!(c.bounds().is_none());
        c.push_xyz([1.0, 5.0, -1.0], 0);
        c.push_xyz([3.0, 2.0, 4.0], 1);
        let b = c.bounds().unwrap();
        assert_eq!(b.min, [1.0, 2.0, -1.0]);
        assert_eq!(b.max, [3.0, 5.0, 4.0]);
        assert_eq!(b.area_xy(), 6.0);
        assert_eq!(c.first_non_finite(), None);
        c.push_xyz([f64::NAN, 0.0, 0.0], 2);
        assert_eq!(c.first_non_finite(), Some(2));
    }
}
