//! Each epoch's cameras in the store, with a spatial index: which cameras can see a tile.
//!
//! Ingest copies the cameras and image poses of a COLMAP input (no keypoints, no points) into
//! the store as a small COLMAP binary model (`<epoch>/cameras/`), reprojected like the points
//! when the epoch is reprojected. [`crate::store::Store::open`] reads them back and builds the
//! index; the field-of-view check of the comparison asks
//! [`crate::store::Store::cameras_seeing`] which cameras of the other traversal see a tile.
//!
//! # Visibility test
//!
//! An image's view is the pyramid of its camera's field of view (the image border unprojected
//! through the camera model, distortion included, and bounded by the extreme rays), cut at
//! `range_m` along the viewing axis. A tile is seen when that pyramid meets the tile's buffered
//! box (xy of the buffered bounds, z of the points of both epochs). The box test is the usual
//! conservative frustum-culling test (a box is rejected only when all its corners lie outside
//! one face), so an image that sees a tile is never left out; one that just misses it near a
//! corner may be listed. Cameras whose field of view cannot be bounded by a pyramid (wider than
//! 180°) are tested by range alone.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::camera::Camera;
use crate::cloud::Aabb;
use crate::crs::{Crs, CrsError, Transformer};
use crate::sfm::{Image, Pose};
use crate::tiling::{Grid, TileId};

/// Samples per image edge when bounding the field of view.
const EDGE_SAMPLES: usize = 8;

/// One epoch's cameras and image poses, with the tile index.
#[derive(Debug, Clone, Default)]
pub struct EpochCameras {
    /// Intrinsics by `CAMERA_ID`.
    pub cameras: BTreeMap<u32, Camera>,
    /// Registered images in id order, keypoints dropped (`points2d` is empty).
    pub images: Vec<Image>,
    /// Range of the index, metres along the viewing axis.
    pub range_m: f64,
    /// Tile -> indices into `images`, ascending.
    index: BTreeMap<TileId, Vec<u32>>,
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
        Frustum {
            pose: *pose,
            fov: field_of_view(camera),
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

impl EpochCameras {
    /// Builds the index of `images` over `tiles` (each with its buffered box).
    pub fn build(
        cameras: BTreeMap<u32, Camera>,
        images: Vec<Image>,
        grid: &Grid,
        tiles: &BTreeMap<TileId, Aabb>,
        range_m: f64,
    ) -> Self {
        let mut index: BTreeMap<TileId, Vec<u32>> = BTreeMap::new();
        let range = range_m / grid.unit_m;
        for (i, image) in images.iter().enumerate() {
            let Some(camera) = cameras.get(&image.camera_id) else {
                continue;
            };
            let f = Frustum::new(camera, &image.pose, range);
            for t in grid.tiles_overlapping(&f.bounds()) {
                if let Some(b) = tiles.get(&t) {
                    if f.meets(b) {
                        index.entry(t).or_default().push(i as u32);
                    }
                }
            }
        }
        EpochCameras {
            cameras,
            images,
            range_m,
            index,
        }
    }

    /// Whether the epoch has no images (inputs other than COLMAP models).
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    /// The images whose view (up to [`EpochCameras::range_m`]) may meet `tile`, in id order.
    pub fn seeing(&self, tile: TileId) -> Vec<&Image> {
        self.index
            .get(&tile)
            .map(|v| {
                v.iter()
                    .filter_map(|&i| self.images.get(i as usize))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// The camera of `image`.
    pub fn camera_of(&self, image: &Image) -> Option<&Camera> {
        self.cameras.get(&image.camera_id)
    }
}

/// Moves image poses from CRS `from` to `to`: the centre is transformed, and the orientation
/// is rebuilt from the transformed right and forward axes (one CRS unit long), so that grid
/// convergence between the two projections is accounted for.
pub fn reproject_images(
    images: &mut BTreeMap<u32, Image>,
    from: &Crs,
    to: &Crs,
) -> Result<(), CrsError> {
    let t = Transformer::new(from, to)?;
    for image in images.values_mut() {
        let pose = image.pose;
        let c = pose.center();
        let right = pose.world_from_cam([1.0, 0.0, 0.0]);
        let ahead = pose.world_from_cam([0.0, 0.0, 1.0]);
        let mut pts = [c, right, ahead];
        t.transform(&mut pts)?;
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
        let images = vec![Image {
            id: 7,
            pose: looking_east([10.0, 10.0, 2.0]),
            camera_id: 1,
            name: "a.jpg".into(),
            points2d: vec![],
        }];
        let ec = EpochCameras::build(cams, images, &grid, &tiles, 100.0);
        assert_eq!(ec.seeing(TileId::new(1, 0)).len(), 1);
        assert_eq!(
            ec.seeing(TileId::new(0, 0)).len(),
            1,
            "the camera's own tile"
        );
        assert!(ec.seeing(TileId::new(-2, 0)).is_empty(), "behind");
        assert!(ec.seeing(TileId::new(3, -2)).is_empty(), "outside the view");
    }
}
