//! The two drives of the synthetic city: the vehicle, its cameras and every image pose.
//!
//! Second step of `citydiff synth`, after the layout ([`super::scene`]). Like the paper's
//! capture (section III-A), a vehicle with a left and a right wide-angle camera
//! (2464 x 2056 px, COLMAP `OPENCV` model, about 100 degrees across) takes an image pair every
//! `image_spacing_m` of distance. Each traversal drives every street once, in its own lane and
//! direction and from its own start point; with coverage differences on, a few streets are
//! driven in one traversal only and the cameras are tilted differently, so that some of the
//! city is seen by one traversal alone. A [`View`] holds an image's pose three ways: in the
//! local frame for visibility, and in the world frame as true and as stored (the after epoch
//! is stored drifted, with the cameras moved and turned with the field).

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::drift::DriftField;
use super::rng::{Purpose, SynthRng};
use super::scene::{Axis, Epoch, Scene, WorldFrame};
use super::SynthParams;
use crate::camera::{Camera, CameraModel};
use crate::sfm::Pose;

/// Image size of the rig's cameras, pixels (the paper's cameras).
pub(crate) const IMAGE_WIDTH_PX: u64 = 2464;
pub(crate) const IMAGE_HEIGHT_PX: u64 = 2056;
/// Height of the cameras above the road, metres.
pub(crate) const CAMERA_HEIGHT_M: f64 = 2.3;
/// Lateral distance of each camera from the vehicle's centre line, metres.
const CAMERA_LATERAL_M: f64 = 0.55;
/// Distance kept from the ends of a street, metres.
const STREET_END_M: f64 = 3.0;

/// The rig's two cameras: id 1 looks left, id 2 right.
pub(crate) fn rig_cameras() -> [Camera; 2] {
    let cam = |id: u32, dcx: f64, dcy: f64, k1: f64| Camera {
        id,
        model: CameraModel::OpenCv,
        width: IMAGE_WIDTH_PX,
        height: IMAGE_HEIGHT_PX,
        // fx, fy, cx, cy, k1, k2, p1, p2: about 99 degrees across with the barrel distortion.
        params: vec![
            1130.0,
            1130.6,
            0.5 * IMAGE_WIDTH_PX as f64 + dcx,
            0.5 * IMAGE_HEIGHT_PX as f64 + dcy,
            k1,
            0.0046,
            2.0e-4,
            -1.5e-4,
        ],
    };
    [cam(1, 3.1, -2.4, -0.048), cam(2, -1.7, 1.9, -0.051)]
}

/// One drive along one street.
#[derive(Debug, Clone)]
pub(crate) struct Sequence {
    pub street: u32,
    pub axis: Axis,
    /// +1 when driving towards increasing along-coordinate.
    pub dir: f64,
    /// Across-coordinate of the lane centre.
    pub lateral: f64,
    /// Along-coordinate of frame 0; frame `k` is at `s0 + dir * k * spacing` (up to jitter).
    pub s0: f64,
    pub spacing: f64,
    pub n_frames: u32,
    /// Index in [`Traversal::views`] of frame 0's left image; frame `k`, camera `c` is at
    /// `first_view + 2 k + c`.
    pub first_view: u32,
    /// Across-component of the vehicle's right-hand vector (+1 or -1).
    pub right_sign: f64,
}

impl Sequence {
    /// Along-coordinate range the frames cover.
    pub(crate) fn along_range(&self) -> (f64, f64) {
        let end = self.s0 + self.dir * (self.n_frames.saturating_sub(1)) as f64 * self.spacing;
        (self.s0.min(end), self.s0.max(end))
    }
}

/// One image: where it was taken, in the local frame and in the world.
#[derive(Debug, Clone)]
pub(crate) struct View {
    pub seq: u32,
    pub frame: u32,
    /// 0 left, 1 right.
    pub cam: u8,
    /// Rows of `cam_from_local`.
    pub r: [[f64; 3]; 3],
    /// Centre, local frame.
    pub c: [f64; 3],
    /// True pose, world frame.
    pub pose_true: Pose,
    /// Pose as stored in this epoch's model (the after epoch is drifted).
    pub pose_stored: Pose,
}

impl View {
    /// A local point in this camera's frame.
    pub(crate) fn to_cam(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [p[0] - self.c[0], p[1] - self.c[1], p[2] - self.c[2]];
        let row = |r: &[f64; 3]| r[0] * d[0] + r[1] * d[1] + r[2] * d[2];
        [row(&self.r[0]), row(&self.r[1]), row(&self.r[2])]
    }

    /// A camera-frame direction in the local frame.
    pub(crate) fn dir_to_local(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.r;
        [
            r[0][0] * v[0] + r[1][0] * v[1] + r[2][0] * v[2],
            r[0][1] * v[0] + r[1][1] * v[1] + r[2][1] * v[2],
            r[0][2] * v[0] + r[1][2] * v[1] + r[2][2] * v[2],
        ]
    }
}

/// Every image of one epoch.
#[derive(Debug, Clone)]
pub(crate) struct Traversal {
    pub epoch: Epoch,
    pub sequences: Vec<Sequence>,
    pub views: Vec<View>,
    /// Camera pitch above the horizon, radians.
    pub pitch_rad: f64,
    /// Camera yaw forward of the perpendicular to the driving direction, radians.
    pub yaw_fwd_rad: f64,
}

/// How the two traversals drive a street: direction and lane index, or not at all.
type Drive = Option<(f64, u32)>;

impl Traversal {
    /// Both traversals of the city.
    pub(crate) fn build_both(
        scene: &Scene,
        params: &SynthParams,
        world: &WorldFrame,
        drift: &DriftField,
    ) -> [Traversal; 2] {
        let mut rng = SynthRng::new(params.seed, Purpose::Traverse, 0);
        let n = scene.streets.len();
        let lanes = scene.profile.lanes_per_dir;
        let options: Vec<(f64, u32)> = [1.0, -1.0]
            .iter()
            .flat_map(|&d| (0..lanes).map(move |l| (d, l)))
            .collect();
        let mut drives: Vec<[Drive; 2]> = Vec::with_capacity(n);
        for _ in 0..n {
            let a = rng.below(options.len() as u64) as usize;
            let mut b = rng.below(options.len() as u64 - 1) as usize;
            if b >= a {
                b += 1;
            }
            drives.push([Some(options[a]), Some(options[b])]);
        }
        if params.coverage_differences && n >= 4 {
            // A few streets are driven once: some only before, as many others only after.
            let once = ((n as f64 * 0.08).round() as usize).max(1);
            let mut order: Vec<usize> = (0..n).collect();
            rng.shuffle(&mut order);
            for &s in &order[..once] {
                drives[s][1] = None;
            }
            for &s in &order[once..2 * once] {
                drives[s][0] = None;
            }
        }
        let (pitch, yaw) = if params.coverage_differences {
            ([9.0f64, 3.0], [10.0f64, 5.0])
        } else {
            ([6.0, 6.0], [8.0, 8.0])
        };
        Epoch::BOTH.map(|epoch| {
            let e = epoch.index();
            let mut t = Traversal {
                epoch,
                sequences: Vec::new(),
                views: Vec::new(),
                pitch_rad: pitch[e].to_radians(),
                yaw_fwd_rad: yaw[e].to_radians(),
            };
            for (si, street) in scene.streets.iter().enumerate() {
                let Some((dir, lane)) = drives[si][e] else {
                    continue;
                };
                let mut srng = SynthRng::new(
                    params.seed,
                    Purpose::Traverse,
                    1 + (si as u64) * 2 + e as u64,
                );
                let right_sign = match street.axis {
                    Axis::X => -dir,
                    Axis::Y => dir,
                };
                let lateral =
                    street.centre + right_sign * (lane as f64 + 0.5) * scene.profile.lane_w;
                let len = street.to - street.from - 2.0 * STREET_END_M;
                let start_gap = srng.range(0.0, 4.0);
                let end_gap = srng.range(0.0, 4.0);
                let spacing = params.image_spacing_m;
                let n_frames = (((len - start_gap - end_gap) / spacing).floor().max(0.0)) as u32;
                if n_frames < 2 {
                    continue;
                }
                let s0 = if dir > 0.0 {
                    street.from + STREET_END_M + start_gap
                } else {
                    street.to - STREET_END_M - start_gap
                };
                let seq = Sequence {
                    street: si as u32,
                    axis: street.axis,
                    dir,
                    lateral,
                    s0,
                    spacing,
                    n_frames,
                    first_view: t.views.len() as u32,
                    right_sign,
                };
                let seq_idx = t.sequences.len() as u32;
                let wander_amp = srng.range(0.05, 0.25);
                let wander_len = srng.range(30.0, 90.0);
                let wander_phase = srng.range(0.0, std::f64::consts::TAU);
                for k in 0..n_frames {
                    let s = s0 + dir * k as f64 * spacing + srng.normal_clipped(0.02);
                    let arg = std::f64::consts::TAU * s / wander_len + wander_phase;
                    let w = wander_amp * arg.sin();
                    let dw = wander_amp * std::f64::consts::TAU / wander_len * arg.cos();
                    let across = lateral + right_sign * w;
                    let [vx, vy] = street.axis.join(s, across);
                    // Heading: along the street, turned by the wander's slope.
                    let [hx, hy] = street.axis.join(dir, dir * right_sign * dw);
                    let hn = (hx * hx + hy * hy).sqrt();
                    let h = [hx / hn, hy / hn, 0.0];
                    let left = [-h[1], h[0], 0.0];
                    let pitch_k = t.pitch_rad + srng.normal_clipped(0.25f64.to_radians());
                    let roll_k = srng.normal_clipped(0.25f64.to_radians());
                    for cam in 0..2u8 {
                        let side = if cam == 0 { 1.0 } else { -1.0 };
                        let c = [
                            vx + side * CAMERA_LATERAL_M * left[0],
                            vy + side * CAMERA_LATERAL_M * left[1],
                            CAMERA_HEIGHT_M,
                        ];
                        let (sy, cy) = t.yaw_fwd_rad.sin_cos();
                        let hd = [
                            cy * side * left[0] + sy * h[0],
                            cy * side * left[1] + sy * h[1],
                            0.0,
                        ];
                        let (sp, cp) = pitch_k.sin_cos();
                        let v = [cp * hd[0], cp * hd[1], sp];
                        let r = camera_rows(v, roll_k);
                        let m = Matrix3::new(
                            r[0][0], r[1][0], r[2][0], //
                            r[0][1], r[1][1], r[2][1], //
                            r[0][2], r[1][2], r[2][2],
                        );
                        let world_from_cam = world.rotation() * Rotation3::from_matrix_unchecked(m);
                        let cw = world.local_to_world(c);
                        let pose_true = Pose::from_center_and_rotation(cw, world_from_cam);
                        let pose_stored = if epoch == Epoch::After {
                            drifted_pose(drift, cw, world_from_cam)
                        } else {
                            pose_true
                        };
                        t.views.push(View {
                            seq: seq_idx,
                            frame: k,
                            cam,
                            r,
                            c,
                            pose_true,
                            pose_stored,
                        });
                    }
                }
                t.sequences.push(seq);
            }
            t
        })
    }

    /// The image name of a view, unique over both epochs.
    pub(crate) fn image_name(&self, view: usize) -> String {
        let v = &self.views[view];
        let street = self.sequences[v.seq as usize].street;
        let cam = if v.cam == 0 { "L" } else { "R" };
        format!(
            "{}_s{:03}_{}_{:05}.jpg",
            self.epoch.name(),
            street,
            cam,
            v.frame
        )
    }
}

/// Rows of `cam_from_local` for a camera looking along unit `v` (x right, y down), rolled
/// by `roll` about the viewing axis.
fn camera_rows(v: [f64; 3], roll: f64) -> [[f64; 3]; 3] {
    let up = [0.0, 0.0, 1.0];
    let x = normalize(cross(v, up));
    let y = cross(v, x);
    let (s, c) = roll.sin_cos();
    let xr = [
        c * x[0] + s * y[0],
        c * x[1] + s * y[1],
        c * x[2] + s * y[2],
    ];
    let yr = [
        -s * x[0] + c * y[0],
        -s * x[1] + c * y[1],
        -s * x[2] + c * y[2],
    ];
    [xr, yr, v]
}

/// The pose of a camera moved by the drift field: centre displaced, orientation turned by the
/// field's local rotation.
pub(crate) fn drifted_pose(
    drift: &DriftField,
    center: [f64; 3],
    world_from_cam: Rotation3<f64>,
) -> Pose {
    let w = drift.rotation_at(center);
    let turn = Rotation3::new(Vector3::new(w[0], w[1], w[2]));
    Pose::from_center_and_rotation(drift.apply(center), turn * world_from_cam)
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub(crate) fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(coverage: bool) -> (Scene, [Traversal; 2]) {
        let params = SynthParams {
            blocks_x: 2,
            blocks_y: 2,
            coverage_differences: coverage,
            ..SynthParams::default()
        };
        let scene = Scene::build(&params);
        let world = WorldFrame {
            origin: params.origin_m,
            bearing_rad: params.grid_bearing_deg.to_radians(),
        };
        let trav = Traversal::build_both(&scene, &params, &world, &DriftField::zero());
        (scene, trav)
    }

    #[test]
    fn views_are_spaced_and_look_sideways() {
        let (scene, [before, after]) = setup(true);
        assert!(before.sequences.len() < scene.streets.len());
        assert!(after.sequences.len() < scene.streets.len());
        for t in [&before, &after] {
            for seq in &t.sequences {
                let a = &t.views[seq.first_view as usize];
                let b = &t.views[seq.first_view as usize + 2];
                let d = ((a.c[0] - b.c[0]).powi(2) + (a.c[1] - b.c[1]).powi(2)).sqrt();
                assert!((d - 0.6).abs() < 0.1, "spacing {d}");
                // The left camera looks to the left of the driving direction.
                let h = [b.c[0] - a.c[0], b.c[1] - a.c[1], 0.0];
                let v = a.r[2];
                assert!(cross(h, v)[2] > 0.0);
                let vr = t.views[seq.first_view as usize + 1].r[2];
                assert!(cross(h, vr)[2] < 0.0);
            }
            // The stored pose (no drift here) agrees with the local pose through the world frame.
            let v = &t.views[5];
            let cw = v.pose_true.center();
            let world = WorldFrame {
                origin: SynthParams::default().origin_m,
                bearing_rad: SynthParams::default().grid_bearing_deg.to_radians(),
            };
            let lw = world.local_to_world(v.c);
            for k in 0..3 {
                assert!((cw[k] - lw[k]).abs() < 1e-6);
            }
            let p_local = [
                v.c[0] + 10.0 * v.r[2][0],
                v.c[1] + 10.0 * v.r[2][1],
                v.c[2] + 10.0 * v.r[2][2],
            ];
            let pc = v.pose_true.cam_from_world(world.local_to_world(p_local));
            assert!((pc[2] - 10.0).abs() < 1e-6 && pc[0].abs() < 1e-6 && pc[1].abs() < 1e-6);
        }
        // Different lanes in the two traversals.
        for sb in &before.sequences {
            if let Some(sa) = after.sequences.iter().find(|s| s.street == sb.street) {
                assert!((sa.lateral - sb.lateral).abs() > 1.0);
            }
        }
    }

    #[test]
    fn without_coverage_differences_every_street_is_driven_twice() {
        let (scene, [before, after]) = setup(false);
        assert_eq!(before.sequences.len(), scene.streets.len());
        assert_eq!(after.sequences.len(), scene.streets.len());
        assert_eq!(before.pitch_rad, after.pitch_rad);
    }

    #[test]
    fn drifted_pose_moves_and_turns_with_the_field() {
        let drift = DriftField {
            offset_m: [1.0, -2.0, 0.5],
            bumps: Vec::new(),
            z_tilt: [0.0, 0.0],
            z_tilt_origin: [0.0, 0.0],
        };
        let r = Rotation3::from_euler_angles(0.1, 0.2, 0.3);
        let p = drifted_pose(&drift, [10.0, 20.0, 2.0], r);
        let c = p.center();
        assert!(
            (c[0] - 11.0).abs() < 1e-9 && (c[1] - 18.0).abs() < 1e-9 && (c[2] - 2.5).abs() < 1e-9
        );
        // A pure offset does not turn the camera: a point moved with it projects the same.
        let q = Pose::from_center_and_rotation([10.0, 20.0, 2.0], r);
        let a = q.cam_from_world([15.0, 25.0, 3.0]);
        let b = p.cam_from_world([16.0, 23.0, 3.5]);
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-9);
        }
    }
}
