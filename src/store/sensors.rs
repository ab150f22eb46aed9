//! The sensor position each LiDAR return was captured from: ingest's step between reading
//! an epoch that has a trajectory ([`crate::io::trajectory`]) and placing its points in
//! tiles. Each return gets a one-view track, the virtual view of its position that it lies
//! in (the cube face whose axis is nearest the direction to it; its frustum meets the
//! return's tile, so the tile's cameras hold it: [`crate::io::trajectory::sensor_image_id`]),
//! kept in the tiles' `track_images` column
//! like a COLMAP point's track sample. The comparison then treats LiDAR as it treats SfM:
//! the free-space check walks the other epoch's sensor-to-return rays through a change's
//! place (issue 6, item 7: "for LiDAR, sensor positions to returns"), and the facing test
//! turns a change's normal towards the sensors that saw it.
//!
//! Two ways to match ([`MatchBy`]):
//! - **GPS time**, where the trajectory has a `time` column and the points carry GPS time:
//!   the kept position whose span of time holds the return's (the lines skipped after a
//!   kept position lie within a metre of it, so this is exact to the thinning). A return
//!   more than [`TIME_SLACK_S`] outside the trajectory's times, or without a finite GPS time
//!   (LAS, PLY and PCD files carry a NaN as it is), has no sensor (no ray); ingest counts
//!   both apart ([`SensorRays`]) and warns.
//! - **Nearest position** otherwise: the kept position nearest the return in 3-D. That is
//!   where a profiler (a scanner sweeping a plane across the direction of travel, the usual
//!   mobile-mapping head) stood; a spinning scanner that also sees ahead and behind saw those
//!   returns from a little earlier or later, so its rays are approximated.
//!
//! Positions, faces and returns are compared in the store's frame (metres, the store's CRS):
//! the caller converts the views as ingest stores them.

use std::sync::Mutex;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, NO_IMAGE, TRACK_SAMPLE};
use crate::io::trajectory::{sensor_image_id, Trajectory, VIEWS_PER_POSE};
use crate::knn::LocalTree;
use crate::sfm::ImagePose;

/// How far outside the trajectory's times a return's time may be and still take its first
/// or last position, seconds: an INS log that starts or stops a moment after the scanner.
pub const TIME_SLACK_S: f64 = 0.1;

/// How returns are matched to positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatchBy {
    /// The return's GPS time within the position's span of time.
    GpsTime,
    /// The nearest position.
    NearestPosition,
}

impl MatchBy {
    /// How a report names it.
    pub fn describe(self) -> &'static str {
        match self {
            MatchBy::GpsTime => "by GPS time",
            MatchBy::NearestPosition => "to the nearest position",
        }
    }
}

/// What the matching found over an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorRays {
    pub matched_by: MatchBy,
    /// Returns given a sensor position.
    pub matched: u64,
    /// Returns without one (by GPS time: outside the trajectory's times, or without a
    /// finite GPS time).
    pub unmatched: u64,
    /// Of those, the returns without a finite GPS time (by GPS time; not written when 0, and
    /// 0 in the manifests of stores ingested before it was counted).
    #[serde(default, skip_serializing_if = "super::is_zero")]
    pub without_time: u64,
    /// The least and greatest GPS time of the returns (by GPS time; `None` otherwise or
    /// without returns).
    pub return_times_s: Option<[f64; 2]>,
}

/// Matches returns to the kept positions of a trajectory.
pub struct Sensors {
    by: MatchBy,
    /// Per kept position, its first time (by GPS time).
    times_s: Vec<f64>,
    /// The trajectory's last time (by GPS time).
    end_time_s: f64,
    /// Per kept position, its centre and the viewing axes of its faces (store frame).
    centres: Vec<[f64; 3]>,
    axes: Vec<[[f32; 3]; VIEWS_PER_POSE]>,
    /// Over the positions in the store's frame (nearest position).
    tree: Option<LocalTree>,
    trajectory_has_times: bool,
    found: Mutex<SensorRays>,
}

impl Sensors {
    /// The matcher of `trajectory`, whose virtual views are `views` in the store's frame
    /// ([`crate::io::trajectory::trajectory_views`]'s, converted as ingest stores them); by
    /// GPS time when the trajectory has times and `points_have_time`.
    ///
    /// # Panics
    /// If `views` is not [`VIEWS_PER_POSE`] a position.
    pub fn new(trajectory: &Trajectory, views: &[ImagePose], points_have_time: bool) -> Self {
        assert_eq!(
            views.len(),
            VIEWS_PER_POSE * trajectory.points.len(),
            "six views a position"
        );
        let centres: Vec<[f64; 3]> = views
            .chunks(VIEWS_PER_POSE)
            .map(|faces| faces[0].pose.center())
            .collect();
        let axes = views
            .chunks(VIEWS_PER_POSE)
            .map(|faces| {
                std::array::from_fn(|f| faces[f].pose.viewing_direction().map(|v| v as f32))
            })
            .collect();
        let by_time = points_have_time && trajectory.has_times();
        let by = if by_time {
            MatchBy::GpsTime
        } else {
            MatchBy::NearestPosition
        };
        let times_s = if by_time {
            trajectory
                .points
                .iter()
                .map(|p| p.time_s.unwrap_or(f64::NAN))
                .collect()
        } else {
            Vec::new()
        };
        let tree = (!by_time).then(|| {
            let origin = centres.first().map_or([0.0; 3], |c| c.map(f64::floor));
            LocalTree::new(&centres, origin)
        });
        Sensors {
            by,
            times_s,
            end_time_s: trajectory.end_time_s.unwrap_or(f64::NAN),
            centres,
            axes,
            tree,
            trajectory_has_times: trajectory.has_times(),
            found: Mutex::new(SensorRays {
                matched_by: by,
                matched: 0,
                unmatched: 0,
                without_time: 0,
                return_times_s: None,
            }),
        }
    }

    /// How this matcher matches.
    pub fn matched_by(&self) -> MatchBy {
        self.by
    }

    /// Whether the trajectory gave times (used or not).
    pub fn trajectory_has_times(&self) -> bool {
        self.trajectory_has_times
    }

    /// The kept position a return at `xyz` (store frame) with GPS time `time_s` was captured
    /// from, if any.
    pub fn position_of(&self, xyz: [f64; 3], time_s: Option<f64>) -> Option<usize> {
        match self.by {
            MatchBy::GpsTime => {
                let t = time_s.filter(|t| t.is_finite())?;
                let first = *self.times_s.first()?;
                if t < first - TIME_SLACK_S || t > self.end_time_s + TIME_SLACK_S {
                    return None;
                }
                Some(self.times_s.partition_point(|&s| s <= t).saturating_sub(1))
            }
            MatchBy::NearestPosition => self.tree.as_ref()?.nearest_one(xyz).map(|(i, _)| i),
        }
    }

    /// Gives every point of `cloud` (positions in the store's frame) its track: its sensor's
    /// view, or none. `spare` is a buffer to reuse (its contents are replaced).
    pub fn tag(&self, cloud: &mut Cloud, mut spare: Vec<[u32; TRACK_SAMPLE]>) {
        let times = cloud.gps_time.as_deref();
        cloud
            .xyz
            .par_iter()
            .enumerate()
            .map(|(i, &p)| {
                let mut track = [NO_IMAGE; TRACK_SAMPLE];
                if let Some(k) = self.position_of(p, times.map(|t| t[i])) {
                    track[0] = sensor_image_id(k, self.face_of(k, p));
                }
                track
            })
            .collect_into_vec(&mut spare);
        let matched = spare.iter().filter(|t| t[0] != NO_IMAGE).count() as u64;
        let without_time = match (self.by, times) {
            (MatchBy::GpsTime, Some(t)) => t.iter().filter(|v| !v.is_finite()).count() as u64,
            (MatchBy::GpsTime, None) => spare.len() as u64,
            _ => 0,
        };
        let range = match (self.by, times) {
            (MatchBy::GpsTime, Some(t)) => t
                .iter()
                .filter(|v| v.is_finite())
                .fold(None, |r: Option<[f64; 2]>, &v| {
                    Some(r.map_or([v, v], |[lo, hi]| [lo.min(v), hi.max(v)]))
                }),
            _ => None,
        };
        let mut found = self.found.lock().unwrap_or_else(|e| e.into_inner());
        found.matched += matched;
        found.unmatched += spare.len() as u64 - matched;
        found.without_time += without_time;
        if let Some([lo, hi]) = range {
            found.return_times_s = Some(
                found
                    .return_times_s
                    .map_or([lo, hi], |[a, b]| [a.min(lo), b.max(hi)]),
            );
        }
        cloud.track_images = Some(spare);
    }

    /// The face of position `k` that `p` lies in: the one whose axis is nearest the
    /// direction to it (the first of equals).
    pub fn face_of(&self, k: usize, p: [f64; 3]) -> usize {
        let c = self.centres[k];
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        let dot =
            |a: &[f32; 3]| d[0] * f64::from(a[0]) + d[1] * f64::from(a[1]) + d[2] * f64::from(a[2]);
        let mut best = 0;
        for f in 1..VIEWS_PER_POSE {
            if dot(&self.axes[k][f]) > dot(&self.axes[k][best]) {
                best = f;
            }
        }
        best
    }

    /// What the matching found so far.
    pub fn found(&self) -> SensorRays {
        *self.found.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The trajectory's times (by GPS time).
    pub fn time_span_s(&self) -> Option<[f64; 2]> {
        if self.by != MatchBy::GpsTime {
            return None;
        }
        Some([*self.times_s.first()?, self.end_time_s])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::trajectory::{trajectory_views, TrajectoryPoint};

    fn trajectory(times: bool) -> Trajectory {
        let points = (0..4)
            .map(|i| TrajectoryPoint {
                position: [10.0 * i as f64, 0.0, 2.0],
                heading_deg: 90.0,
                time_s: times.then_some(100.0 + i as f64),
            })
            .collect();
        Trajectory {
            points,
            end_time_s: times.then_some(103.5),
        }
    }

    #[test]
    fn returns_take_the_position_of_their_time_or_the_nearest() {
        let t = trajectory(true);
        let views = trajectory_views(&t.points).1;
        let s = Sensors::new(&t, &views, true);
        assert_eq!(s.matched_by(), MatchBy::GpsTime);
        // The time decides, not the place.
        let at = |time: f64| s.position_of([0.0, 0.0, 0.0], Some(time));
        assert_eq!(at(100.0), Some(0));
        assert_eq!(at(101.99), Some(1));
        assert_eq!(at(102.0), Some(2));
        assert_eq!(at(103.5), Some(3));
        assert_eq!(at(99.95), Some(0), "within the slack");
        assert_eq!(at(99.5), None);
        assert_eq!(at(103.7), None);
        assert_eq!(s.position_of([0.0; 3], None), None);
        assert_eq!(s.position_of([0.0; 3], Some(f64::NAN)), None);
        assert_eq!(s.time_span_s(), Some([100.0, 103.5]));
        // Without GPS time in the points, or times in the file: the nearest position.
        for s in [
            Sensors::new(&t, &views, false),
            Sensors::new(&trajectory(false), &views, true),
        ] {
            assert_eq!(s.matched_by(), MatchBy::NearestPosition);
            assert_eq!(s.position_of([14.0, 30.0, 0.0], Some(100.0)), Some(1));
            assert_eq!(s.position_of([26.0, -5.0, 9.0], None), Some(3));
            assert_eq!(s.time_span_s(), None);
        }
    }

    #[test]
    fn a_return_takes_the_face_it_lies_in() {
        let t = trajectory(false);
        let (cameras, views) = trajectory_views(&t.points);
        let s = Sensors::new(&t, &views, false);
        let cam = &cameras[&1];
        for deg in (0..360).step_by(7) {
            for dz in [-30.0, -3.0, 0.0, 4.0, 30.0] {
                let a = f64::from(deg).to_radians();
                let p = [20.0 + 12.0 * a.sin(), 12.0 * a.cos(), 2.0 + dz];
                let f = s.face_of(2, p);
                let v = &views[(sensor_image_id(2, f) - 1) as usize];
                let c = v.pose.cam_from_world(p);
                assert!(
                    c[2] > 0.0 && cam.project(c).is_some_and(|px| cam.in_image(px)),
                    "{deg}° {dz}: face {f}"
                );
            }
        }
    }

    #[test]
    fn tagging_gives_one_view_tracks_and_counts_them() {
        let t = trajectory(true);
        let views = trajectory_views(&t.points).1;
        let s = Sensors::new(&t, &views, true);
        let mut cloud = Cloud::default();
        for i in 0..3 {
            cloud.push_xyz([i as f64, 0.0, 0.0], i as u64);
        }
        cloud.gps_time = Some(vec![100.5, 102.5, 50.0]);
        s.tag(&mut cloud, Vec::new());
        let tracks = cloud.track_images.as_ref().unwrap();
        assert_eq!(
            tracks[0],
            [sensor_image_id(0, 5), NO_IMAGE, NO_IMAGE, NO_IMAGE]
        );
        assert_eq!(tracks[1][0], sensor_image_id(2, 2));
        assert_eq!(tracks[2], [NO_IMAGE; TRACK_SAMPLE]);
        let found = s.found();
        assert_eq!((found.matched, found.unmatched), (2, 1));
        assert_eq!(found.return_times_s, Some([50.0, 102.5]));
    }
}
