//! The SfM data model: images with poses and 2-D observations, 3-D points with tracks.
//!
//! This mirrors COLMAP's sparse model (`cameras`, `images`, `points3D`), which the readers in
//! [`crate::io::colmap`] fill and the writers there emit. Cameras (intrinsics and distortion)
//! are in [`crate::camera`]. Later stages use the poses for the field-of-view check and the
//! tracks for the evidence-of-absence test.
//!
//! # Conventions
//!
//! COLMAP stores `cam_from_world`: a point `p_world` maps to `p_cam = R * p_world + t`, with
//! `R` given as a unit quaternion `(w, x, y, z)`. The camera looks along its +z axis, x to the
//! right, y down. The centre in world coordinates is `-Rᵀ t`.
//!
//! ```
//! use citydiff::sfm::Pose;
//! let pose = Pose::from_center_and_rotation([10.0, 0.0, 0.0], nalgebra::Rotation3::identity());
//! let c = pose.center();
//! assert!((c[0] - 10.0).abs() < 1e-12);
//! assert_eq!(pose.viewing_direction(), [0.0, 0.0, 1.0]);
//! ```

use std::collections::BTreeMap;

use nalgebra::{Quaternion, Rotation3, UnitQuaternion, Vector3};

use crate::camera::Camera;

/// A camera pose as COLMAP stores it: `cam_from_world`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation `cam_from_world` as a unit quaternion `(w, x, y, z)`.
    pub qvec: [f64; 4],
    /// Translation `cam_from_world`, world units.
    pub tvec: [f64; 3],
}

/// A [`Pose`] ready to map many points: [`PreparedPose::cam_from_world`] gives what
/// [`Pose::cam_from_world`] gives, bit for bit, without normalising the quaternion per point.
#[derive(Debug, Clone, Copy)]
pub struct PreparedPose {
    rotation: UnitQuaternion<f64>,
    tvec: Vector3<f64>,
}

impl PreparedPose {
    /// Maps a world point into the camera frame.
    #[inline]
    pub fn cam_from_world(&self, p: [f64; 3]) -> [f64; 3] {
        let v = self.rotation * Vector3::from(p) + self.tvec;
        [v.x, v.y, v.z]
    }
}

impl Pose {
    /// The identity pose (camera at the origin looking along +z).
    pub fn identity() -> Self {
        Pose {
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
        }
    }

    /// A pose from the camera centre in world coordinates and the rotation `world_from_cam`.
    pub fn from_center_and_rotation(center: [f64; 3], world_from_cam: Rotation3<f64>) -> Self {
        let cam_from_world = world_from_cam.inverse();
        let q = UnitQuaternion::from_rotation_matrix(&cam_from_world);
        let t = -(cam_from_world * Vector3::from(center));
        Pose {
            qvec: [q.w, q.i, q.j, q.k],
            tvec: [t.x, t.y, t.z],
        }
    }

    /// Rotation `cam_from_world`, normalised.
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        let [w, x, y, z] = self.qvec;
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
    }

    /// Maps a world point into the camera frame.
    pub fn cam_from_world(&self, p: [f64; 3]) -> [f64; 3] {
        self.prepared().cam_from_world(p)
    }

    /// The pose with its rotation normalised once, for mapping many points.
    pub fn prepared(&self) -> PreparedPose {
        PreparedPose {
            rotation: self.rotation(),
            tvec: Vector3::from(self.tvec),
        }
    }

    /// Maps a camera-frame point into the world.
    pub fn world_from_cam(&self, p: [f64; 3]) -> [f64; 3] {
        let r = self.rotation();
        let v = r.inverse() * (Vector3::from(p) - Vector3::from(self.tvec));
        [v.x, v.y, v.z]
    }

    /// Camera centre in world coordinates.
    pub fn center(&self) -> [f64; 3] {
        self.world_from_cam([0.0; 3])
    }

    /// Unit viewing direction (the camera's +z axis) in world coordinates.
    pub fn viewing_direction(&self) -> [f64; 3] {
        let v = self.rotation().inverse() * Vector3::new(0.0, 0.0, 1.0);
        [v.x, v.y, v.z]
    }

    /// The same pose with its centre moved by `delta` (world units), orientation kept.
    /// Used to move after-traversal cameras by the registration warp.
    pub fn translated(&self, delta: [f64; 3]) -> Pose {
        let c = self.center();
        let r = self.rotation();
        let new_c = Vector3::new(c[0] + delta[0], c[1] + delta[1], c[2] + delta[2]);
        let t = -(r * new_c);
        Pose {
            qvec: self.qvec,
            tvec: [t.x, t.y, t.z],
        }
    }
}

/// One 2-D keypoint of an image, with the 3-D point it triangulates (if any).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Pixel coordinates, COLMAP convention (the centre of the top-left pixel is (0.5, 0.5)).
    pub xy: [f64; 2],
    /// `POINT3D_ID`, `None` where COLMAP writes -1.
    pub point3d_id: Option<u64>,
}

/// A registered image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub id: u32,
    pub pose: Pose,
    pub camera_id: u32,
    pub name: String,
    pub points2d: Vec<Observation>,
}

/// An image without its name and keypoints: what the tile store keeps (64 bytes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImagePose {
    /// COLMAP's `IMAGE_ID`.
    pub id: u32,
    /// COLMAP's `CAMERA_ID`.
    pub camera_id: u32,
    pub pose: Pose,
}

impl From<&Image> for ImagePose {
    fn from(i: &Image) -> Self {
        ImagePose {
            id: i.id,
            camera_id: i.camera_id,
            pose: i.pose,
        }
    }
}

/// One element of a 3-D point's track: the image and the index of its 2-D keypoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackElement {
    pub image_id: u32,
    pub point2d_idx: u32,
}

/// A triangulated 3-D point.
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    /// Mean reprojection error, pixels.
    pub error: f64,
    pub track: Vec<TrackElement>,
}

/// A whole sparse model. Maps are ordered by id so that iteration (and every output built
/// from it) is deterministic.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SfmModel {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, Image>,
    /// Points in file order.
    pub points: Vec<Point3D>,
}

impl SfmModel {
    /// Histogram of track lengths: `hist[n]` is the number of points seen by `n` images.
    pub fn track_length_histogram(&self) -> Vec<u64> {
        let mut hist = Vec::new();
        for p in &self.points {
            let n = p.track.len();
            if hist.len() <= n {
                hist.resize(n + 1, 0);
            }
            hist[n] += 1;
        }
        hist
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_round_trip_and_center() {
        let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let pose = Pose::from_center_and_rotation([100.0, -5.0, 2.5], r);
        let c = pose.center();
        assert!((c[0] - 100.0).abs() < 1e-9 && (c[1] + 5.0).abs() < 1e-9);
        let p = [3.0, 4.0, 5.0];
        let q = pose.world_from_cam(pose.cam_from_world(p));
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 1e-9);
        }
        // The viewing direction is where a point straight ahead lies.
        let ahead = pose.world_from_cam([0.0, 0.0, 1.0]);
        let d = pose.viewing_direction();
        for k in 0..3 {
            assert!((ahead[k] - c[k] - d[k]).abs() < 1e-9);
        }
        let moved = pose.translated([1.0, 2.0, 3.0]);
        let mc = moved.center();
        assert!((mc[0] - 101.0).abs() < 1e-9 && (mc[2] - 5.5).abs() < 1e-9);
        assert_eq!(moved.viewing_direction(), pose.viewing_direction());
    }
}
