//! Each epoch's cameras in the store, one small file per tile: the images that can see it.
//!
//! Ingest reads the cameras and image poses of a COLMAP input (no keypoints, no points),
//! reprojects them like the points when the epoch is reprojected, and writes for every tile
//! the intrinsics and poses of the images whose view may meet it
//! (`<epoch>/cameras/tile_IX_IY.cdc`, [`TileCameras::encode`]). The field-of-view check of the
//! comparison asks [`crate::store::Store::cameras_seeing`] for one tile's file, so no stage
//! holds the cameras of the whole city: memory follows the images that see one tile.
//!
//! # File layout (little endian)
//!
//! | bytes | field |
//! |---|---|
//! | 0..8 | magic `CDIFCAMS` |
//! | 8..12 | format version, `u32` ([`super::format::FORMAT_VERSION`]) |
//! | 12..16 | camera count, `u32` |
//! | 16..20 | image count, `u32` |
//! | 20..24 | zero |
//! | then per camera | id `u32`, COLMAP model id `i32`, width `u64`, height `u64`, parameter count `u32`, parameters `f64` |
//! | then per image, 64 bytes | id `u32`, camera id `u32`, `qvec` 4 × `f64`, `tvec` 3 × `f64` (COLMAP `cam_from_world`) |
//!
//! Cameras and images are in id order. The manifest records each file's size and XXH3-64
//! checksum, checked before it is decoded.
//!
//! # Visibility test
//!
//! An image's view is the pyramid of its camera's field of view (the image border unprojected
//! through the camera model, distortion included, and bounded by the extreme rays), cut at
//! `range_m` along the viewing axis. A tile is seen when that pyramid meets the tile's buffered
//! box (xy of the buffered bounds, z of the points of both epochs; for the after epoch, whose
//! cameras the registration's warp moves later, the box grown by the ingest's
//! `after_camera_pad_m` on every side). The box test is the usual
//! conservative frustum-culling test (a box is rejected only when all its corners lie outside
//! one face), so an image that sees a tile is never left out; one that just misses it near a
//! corner may be listed. Cameras whose field of view cannot be bounded by a pyramid (wider than
//! 180°) are tested by range alone.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::camera::{Camera, CameraModel};
use crate::cloud::Aabb;
use crate::crs::{Crs, CrsError, Transformer};
pub use crate::sfm::ImagePose;
use crate::sfm::Pose;
use crate::tiling::{Grid, TileId};

use super::format::FORMAT_VERSION;

/// Magic bytes at the start of every tile camera file.
pub const CAMERAS_MAGIC: &[u8; 8] = b"CDIFCAMS";
/// Extension of tile camera files.
pub const CAMERAS_EXT: &str = "cdc";
/// Bytes of the file header.
const HEAD_LEN: usize = 24;
/// Bytes of one image record.
const IMAGE_LEN: usize = 64;

/// Samples per image edge when bounding the field of view.
const EDGE_SAMPLES: usize = 8;

/// The images of one epoch that may see one tile, with their cameras.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TileCameras {
    /// Intrinsics by `CAMERA_ID`: those the images use.
    pub cameras: BTreeMap<u32, Camera>,
    /// The images, in id order.
    pub images: Vec<ImagePose>,
}

impl TileCameras {
    /// Whether no image sees the tile (or the epoch has no cameras).
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    /// The camera of `image`.
    pub fn camera_of(&self, image: &ImagePose) -> Option<&Camera> {
        self.cameras.get(&image.camera_id)
    }

    /// The file bytes (see the module docs).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEAD_LEN + IMAGE_LEN * self.images.len() + 64);
        out.extend_from_slice(CAMERAS_MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(self.cameras.len() as u32).to_le_bytes());
        out.extend_from_slice(&(self.images.len() as u32).to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        for c in self.cameras.values() {
            out.extend_from_slice(&c.id.to_le_bytes());
            out.extend_from_slice(&c.model.id().to_le_bytes());
            out.extend_from_slice(&c.width.to_le_bytes());
            out.extend_from_slice(&c.height.to_le_bytes());
            out.extend_from_slice(&(c.params.len() as u32).to_le_bytes());
            for p in &c.params {
                out.extend_from_slice(&p.to_le_bytes());
            }
        }
        for i in &self.images {
            out.extend_from_slice(&i.id.to_le_bytes());
            out.extend_from_slice(&i.camera_id.to_le_bytes());
            for v in i.pose.qvec.iter().chain(&i.pose.tvec) {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    /// Reads [`TileCameras::encode`]'s bytes; the error names the byte offset.
    pub fn decode(bytes: &[u8]) -> Result<TileCameras, String> {
        let mut r = Cursor { bytes, at: 0 };
        if r.take(8)? != CAMERAS_MAGIC {
            return Err("bad magic at byte 0 (not a citydiff camera file)".into());
        }
        let version = r.u32()?;
        if version != FORMAT_VERSION {
            return Err(format!(
                "camera file version {version} at byte 8, this citydiff reads version {FORMAT_VERSION}"
            ));
        }
        let (n_cameras, n_images) = (r.u32()? as usize, r.u32()? as usize);
        r.u32()?;
        let mut out = TileCameras::default();
        for _ in 0..n_cameras {
            let at = r.at;
            let id = r.u32()?;
            let model_id = r.i32()?;
            let model = CameraModel::from_id(model_id)
                .ok_or_else(|| format!("unknown camera model {model_id} at byte {}", at + 4))?;
            let (width, height) = (r.u64()?, r.u64()?);
            let n = r.u32()? as usize;
            if n != model.num_params() {
                return Err(format!(
                    "camera {id} at byte {at}: {n} parameters, model {} takes {}",
                    model.name(),
                    model.num_params()
                ));
            }
            let params = (0..n).map(|_| r.f64()).collect::<Result<Vec<_>, _>>()?;
            let cam = Camera {
                id,
                model,
                width,
                height,
                params,
            };
            cam.validate()
                .map_err(|e| format!("camera {id} at byte {at}: {e}"))?;
            if out.cameras.insert(id, cam).is_some() {
                return Err(format!("camera {id} listed twice (byte {at})"));
            }
        }
        if r.bytes.len() - r.at != n_images * IMAGE_LEN {
            return Err(format!(
                "{} bytes of images after byte {}, {n_images} images need {}",
                r.bytes.len() - r.at,
                r.at,
                n_images * IMAGE_LEN
            ));
        }
        out.images.reserve_exact(n_images);
        for _ in 0..n_images {
            let at = r.at;
            let id = r.u32()?;
            let camera_id = r.u32()?;
            let mut v = [0.0; 7];
            for x in &mut v {
                *x = r.f64()?;
            }
            if !v.iter().all(|x| x.is_finite()) {
                return Err(format!("image {id} at byte {at}: non-finite pose"));
            }
            if !out.cameras.contains_key(&camera_id) {
                return Err(format!(
                    "image {id} at byte {at}: camera {camera_id} is not in the file"
                ));
            }
            out.images.push(ImagePose {
                id,
                camera_id,
                pose: Pose {
                    qvec: [v[0], v[1], v[2], v[3]],
                    tvec: [v[4], v[5], v[6]],
                },
            });
        }
        Ok(out)
    }
}

/// A little-endian reader over a byte slice that names the offset of a short read.
struct Cursor<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let s = self
            .bytes
            .get(self.at..self.at + n)
            .ok_or_else(|| format!("truncated at byte {} ({} bytes)", self.at, self.bytes.len()))?;
        self.at += n;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u32(&mut self) -> Result<u32, String> {
        self.array().map(u32::from_le_bytes)
    }
    fn i32(&mut self) -> Result<i32, String> {
        self.array().map(i32::from_le_bytes)
    }
    fn u64(&mut self) -> Result<u64, String> {
        self.array().map(u64::from_le_bytes)
    }
    fn f64(&mut self) -> Result<f64, String> {
        self.array().map(f64::from_le_bytes)
    }
}

/// The view pyramid of one image in world coordinates.
#[derive(Debug, Clone)]
pub struct Frustum {
    pose: Pose,
    /// Extreme normalised image coordinates `(u_min, u_max, v_min, v_max)`, `None` when the
    /// field of view is not a pyramid.
    fov: Option<[f64; 4]>,
    /// Range along the viewing axis, CRS units.
    range: f64,
}

impl Frustum {
    /// The view of `pose` through `camera`, cut at `range` (CRS units).
    pub fn new(camera: &Camera, pose: &Pose, range: f64) -> Self {
        Frustum::with_fov(field_of_view(camera), pose, range)
    }

    /// The view of `pose` through a camera whose [`field_of_view`] is `fov` (it depends on
    /// the intrinsics only, so an index over many images computes it once per camera).
    fn with_fov(fov: Option<[f64; 4]>, pose: &Pose, range: f64) -> Self {
        Frustum {
            pose: *pose,
            fov,
            range,
        }
    }

    /// The xy footprint (and z range) of the pyramid, world coordinates.
    pub fn bounds(&self) -> Aabb {
        let c = self.pose.center();
        let mut b = Aabb::empty();
        b.extend(c);
        match self.fov {
            Some([u0, u1, v0, v1]) => {
                for (u, v) in [(u0, v0), (u1, v0), (u1, v1), (u0, v1)] {
                    let r = self.range;
                    b.extend(self.pose.world_from_cam([u * r, v * r, r]));
                }
            }
            None => {
                b.extend([c[0] - self.range, c[1] - self.range, c[2] - self.range]);
                b.extend([c[0] + self.range, c[1] + self.range, c[2] + self.range]);
            }
        }
        b
    }

    /// Whether the pyramid may meet `b` (conservative; see the module docs).
    pub fn meets(&self, b: &Aabb) -> bool {
        let corners: Vec<[f64; 3]> = (0..8)
            .map(|k| {
                [
                    if k & 1 == 0 { b.min[0] } else { b.max[0] },
                    if k & 2 == 0 { b.min[1] } else { b.max[1] },
                    if k & 4 == 0 { b.min[2] } else { b.max[2] },
                ]
            })
            .collect();
        let Some([u0, u1, v0, v1]) = self.fov else {
            // Range only: the distance from the centre to the box.
            let c = self.pose.center();
            let d2: f64 = (0..3)
                .map(|k| (b.min[k] - c[k]).max(0.0).max(c[k] - b.max[k]).powi(2))
                .sum();
            return d2 <= self.range * self.range;
        };
        let cam: Vec<[f64; 3]> = corners
            .iter()
            .map(|p| self.pose.cam_from_world(*p))
            .collect();
        // Inward faces as (normal, offset): n · p + d >= 0 inside.
        let faces: [([f64; 3], f64); 6] = [
            ([1.0, 0.0, -u0], 0.0),
            ([-1.0, 0.0, u1], 0.0),
            ([0.0, 1.0, -v0], 0.0),
            ([0.0, -1.0, v1], 0.0),
            ([0.0, 0.0, 1.0], 0.0),
            ([0.0, 0.0, -1.0], self.range),
        ];
        faces.iter().all(|(n, d)| {
            cam.iter()
                .any(|p| n[0] * p[0] + n[1] * p[1] + n[2] * p[2] + d >= 0.0)
        })
    }
}

/// Bounds of the normalised image coordinates over the image border, `None` when a border
/// point does not unproject in front of the camera.
fn field_of_view(camera: &Camera) -> Option<[f64; 4]> {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut fov = [
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    for k in 0..=EDGE_SAMPLES {
        let t = k as f64 / EDGE_SAMPLES as f64;
        for px in [[t * w, 0.0], [t * w, h], [0.0, t * h], [w, t * h]] {
            let ray = camera.unproject(px)?;
            if !ray.iter().all(|v| v.is_finite()) || ray[2] <= 1e-9 {
                return None;
            }
            let (u, v) = (ray[0] / ray[2], ray[1] / ray[2]);
            fov[0] = fov[0].min(u);
            fov[1] = fov[1].max(u);
            fov[2] = fov[2].min(v);
            fov[3] = fov[3].max(v);
        }
    }
    // A hair of margin against the sampling between border points.
    let mu = 0.01 * (fov[1] - fov[0]);
    let mv = 0.01 * (fov[3] - fov[2]);
    Some([fov[0] - mu, fov[1] + mu, fov[2] - mv, fov[3] + mv])
}

/// Which tiles each image may see: tile -> indices into `images`, ascending. `tiles` gives
/// each tile's box (see the module docs); images without a camera in `cameras` see nothing.
pub fn index_images(
    cameras: &BTreeMap<u32, Camera>,
    images: &[ImagePose],
    grid: &Grid,
    tiles: &BTreeMap<TileId, Aabb>,
    range_m: f64,
) -> BTreeMap<TileId, Vec<u32>> {
    let mut index: BTreeMap<TileId, Vec<u32>> = BTreeMap::new();
    let range = range_m / grid.unit_m;
    // The field of view of each camera, once (its border is unprojected through the camera
    // model, a Newton solve per sample with distortion): not once per image.
    let fovs: BTreeMap<u32, Option<[f64; 4]>> = cameras
        .iter()
        .map(|(&id, c)| (id, field_of_view(c)))
        .collect();
    for (i, image) in images.iter().enumerate() {
        let Some(&fov) = fovs.get(&image.camera_id) else {
            continue;
        };
        let f = Frustum::with_fov(fov, &image.pose, range);
        for t in grid.tiles_overlapping(&f.bounds()) {
            if let Some(b) = tiles.get(&t) {
                if f.meets(b) {
                    index.entry(t).or_default().push(i as u32);
                }
            }
        }
    }
    index
}

/// The [`TileCameras`] of the images `which` (indices into `images`).
pub fn tile_cameras(
    cameras: &BTreeMap<u32, Camera>,
    images: &[ImagePose],
    which: &[u32],
) -> TileCameras {
    let mut out = TileCameras::default();
    for &i in which {
        let Some(im) = images.get(i as usize) else {
            continue;
        };
        if let Some(c) = cameras.get(&im.camera_id) {
            out.cameras.entry(c.id).or_insert_with(|| c.clone());
            out.images.push(*im);
        }
    }
    out
}

/// Moves image poses from CRS `from` to `to`: the centre is transformed, and the orientation
/// is rebuilt from the transformed right and forward axes (one CRS unit long), so that grid
/// convergence between the two projections is accounted for.
pub fn reproject_images(images: &mut [ImagePose], from: &Crs, to: &Crs) -> Result<(), CrsError> {
    let t = Transformer::new(from, to)?;
    move_images(images, |pts| t.transform(pts))
}

/// Each image's pose carried through `map` (a change of coordinates applied to points in
/// place): its centre and the points one unit along its x and z axes are mapped, and the
/// axes taken again from them (z orthogonalised against x). A similarity (a conformal
/// projection over an image's metre, a change of unit) keeps every projection; an axis
/// scaled on its own (heights in feet over a grid in metres) keeps the centre and bends the
/// axes by what it does to their directions.
pub fn move_images<E>(
    images: &mut [ImagePose],
    mut map: impl FnMut(&mut [[f64; 3]]) -> Result<(), E>,
) -> Result<(), E> {
    for image in images.iter_mut() {
        let pose = image.pose;
        let c = pose.center();
        let right = pose.world_from_cam([1.0, 0.0, 0.0]);
        let ahead = pose.world_from_cam([0.0, 0.0, 1.0]);
        let mut pts = [c, right, ahead];
        map(&mut pts)?;
        let c2 = Vector3::from(pts[0]);
        let x = (Vector3::from(pts[1]) - c2).normalize();
        let z0 = Vector3::from(pts[2]) - c2;
        let z = (z0 - x * x.dot(&z0)).normalize();
        let y = z.cross(&x);
        let world_from_cam = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        image.pose = Pose::from_center_and_rotation(pts[0], world_from_cam);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraModel;

    fn camera() -> Camera {
        Camera {
            id: 1,
            model: CameraModel::SimpleRadial,
            width: 1000,
            height: 800,
            params: vec![500.0, 500.0, 400.0, 0.05],
        }
    }

    /// A camera at `c` looking along +x (world), image x to -y, image y down (-z).
    fn looking_east(c: [f64; 3]) -> Pose {
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
            Vector3::new(0.0, -1.0, 0.0),
            Vector3::new(0.0, 0.0, -1.0),
            Vector3::new(1.0, 0.0, 0.0),
        ]));
        Pose::from_center_and_rotation(c, r)
    }

    #[test]
    fn frustum_sees_what_is_ahead_within_range() {
        let f = Frustum::new(&camera(), &looking_east([0.0, 0.0, 2.0]), 100.0);
        let boxed = |x0: f64, y0: f64| Aabb {
            min: [x0, y0, 0.0],
            max: [x0 + 10.0, y0 + 10.0, 10.0],
        };
        assert!(f.meets(&boxed(20.0, -5.0)), "straight ahead");
        assert!(!f.meets(&boxed(-30.0, -5.0)), "behind");
        assert!(!f.meets(&boxed(150.0, -5.0)), "beyond range");
        assert!(!f.meets(&boxed(5.0, 60.0)), "far to the side");
        // Brute force: a box is seen if a point in it projects into the image within range.
        let cam = camera();
        let pose = looking_east([0.0, 0.0, 2.0]);
        for bx in -3..12 {
            for by in -6..6 {
                let b = boxed(bx as f64 * 10.0, by as f64 * 10.0);
                let mut seen = false;
                for i in 0..=10 {
                    for j in 0..=10 {
                        for k in 0..=4 {
                            let p = [
                                b.min[0] + i as f64,
                                b.min[1] + j as f64,
                                b.min[2] + 2.5 * k as f64,
                            ];
                            let pc = pose.cam_from_world(p);
                            if pc[2] > 0.0 && pc[2] <= 100.0 {
                                if let Some(px) = cam.project(pc) {
                                    seen |= cam.in_image(px);
                                }
                            }
                        }
                    }
                }
                if seen {
                    assert!(f.meets(&b), "box at {bx},{by} is seen but not listed");
                }
            }
        }
    }

    #[test]
    fn index_lists_tiles_in_view() {
        let grid = Grid::new([0.0, 0.0], 50.0, 5.0, 1.0).unwrap();
        let mut tiles = BTreeMap::new();
        for ix in -2..4 {
            for iy in -2..2 {
                let t = TileId::new(ix, iy);
                let mut b = grid.buffered_bounds(t);
                b.min[2] = 0.0;
                b.max[2] = 20.0;
                tiles.insert(t, b);
            }
        }
        let mut cams = BTreeMap::new();
        cams.insert(1, camera());
        let images = vec![ImagePose {
            id: 7,
            pose: looking_east([10.0, 10.0, 2.0]),
            camera_id: 1,
        }];
        let index = index_images(&cams, &images, &grid, &tiles, 100.0);
        let seeing = |t: TileId| tile_cameras(&cams, &images, index.get(&t).map_or(&[][..], |v| v));
        assert_eq!(seeing(TileId::new(1, 0)).images.len(), 1);
        assert_eq!(
            seeing(TileId::new(0, 0)).images.len(),
            1,
            "the camera's own tile"
        );
        assert!(seeing(TileId::new(-2, 0)).is_empty(), "behind");
        assert!(seeing(TileId::new(3, -2)).is_empty(), "outside the view");
        // The file round-trips, and damage is named with its offset.
        let tc = seeing(TileId::new(1, 0));
        let bytes = tc.encode();
        assert_eq!(TileCameras::decode(&bytes).unwrap(), tc);
        assert!(TileCameras::decode(&bytes[..bytes.len() - 3])
            .unwrap_err()
            .contains("byte"));
        let mut bad = bytes.clone();
        bad[8] = 99;
        assert!(TileCameras::decode(&bad).unwrap_err().contains("version"));
    }
}
