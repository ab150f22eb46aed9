//! Trajectory files (issue 6, item 7): the sensor positions, with headings, of a traversal
//! whose input has no cameras (mobile LiDAR, a cloud exported without its images). Ingest
//! reads one per such epoch (`--before-trajectory`, `--after-trajectory`) into virtual views
//! and stores them per tile exactly as a COLMAP model's images (`store::cameras`), so the
//! comparison's field-of-view check, with its occlusion test, runs on LiDAR as on SfM.
//!
//! The file is CSV text with a header naming its columns, in any order: `x`, `y`, `z` (or
//! `easting`, `northing`, `elevation`/`height`/`altitude`), in the epoch's CRS and units;
//! `heading_deg` (or `heading`, `yaw_deg`, `yaw`), the direction of travel in degrees
//! clockwise from the grid's +y (north), optional; `time` (or `gps_time`, `time_s`,
//! `timestamp`), seconds in the time base of the points' GPS time, optional, never
//! decreasing; any other column (`pitch`, ...) is ignored. The header's separator (a comma, else a semicolon, else runs of spaces and
//! tabs) separates every line's fields; an empty field is an error where a column is read;
//! names may be quoted; `#` starts a comment line.
//!
//! The sensor is taken to see in every direction: each kept position gives
//! [`VIEWS_PER_POSE`] square pinhole views of [`VIEW_FOV_DEG`], the faces of a cube (four
//! level ones a quarter turn apart from the heading, one up, one down). A scanner's field is
//! narrower, so the check errs towards keeping changes; what it keeps out is what no
//! position came within `fov_range_m` of, or saw only through the other epoch's points (the
//! occlusion test). Positions closer than [`MIN_SPACING`] units of the file (a metre in a
//! metric CRS, a foot in one in feet) to the last kept one are skipped, so the views grow
//! with the route's length, not with the sampling rate (a 100 Hz INS).
//!
//! A trajectory also gives each return the sensor position it was captured from, its
//! one-view track (`store::sensors`), so the free-space check walks LiDAR's rays from sensor
//! to return as it walks SfM's from camera to point, and the facing test turns normals
//! towards their own sensor: with a `time` column and points that carry GPS time, the kept
//! position whose time span holds the return's time (exact to the thinning); without, the
//! nearest kept position (right for a profiler scanning across the direction of travel, an
//! approximation for others).

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::Path;

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::{IoError, Location};
use crate::camera::{Camera, CameraModel};
use crate::sfm::{ImagePose, Pose};

/// Virtual views per trajectory position: a cube's faces.
pub const VIEWS_PER_POSE: usize = 6;
/// Horizontal and vertical field of each virtual view, degrees (a quarter turn and a degree
/// of overlap on each side).
pub const VIEW_FOV_DEG: f64 = 92.0;
/// Side of a virtual view's image, pixels.
const IMAGE_PX: u64 = 1000;
/// Least distance between two kept positions, in the file's units.
pub const MIN_SPACING: f64 = 1.0;
/// Most positions kept (a 1,000 km route at the spacing): a bound on the views' memory,
/// 64 bytes a view, held by ingest from before the points are read until the epoch's cameras
/// are indexed (under 400 MB), and the sensor matcher's 100 bytes a position.
pub const MAX_POSITIONS: usize = 1_000_000;

/// One kept position of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryPoint {
    /// Sensor position, in the file's CRS and units.
    pub position: [f64; 3],
    /// Direction of travel, degrees clockwise from +y.
    pub heading_deg: f64,
    /// Time of the first line this position stands for, seconds (the lines skipped after it
    /// lie within [`MIN_SPACING`] of it); `None` without a time column.
    pub time_s: Option<f64>,
}

/// A trajectory file's kept positions.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The positions, in the file's order, at least [`MIN_SPACING`] apart in turn.
    pub points: Vec<TrajectoryPoint>,
    /// Time of the file's last line, seconds; `None` without a time column.
    pub end_time_s: Option<f64>,
}

impl Trajectory {
    /// Whether the file gives times.
    pub fn has_times(&self) -> bool {
        self.end_time_s.is_some()
    }
}

/// Reads a trajectory file: its positions, thinned to [`MIN_SPACING`]. Errors name the file
/// and the line: no header, a missing x, y or z column, a field that is not a finite
/// number, a short line, a time earlier than the line before, no position at all.
pub fn read_trajectory(path: &Path) -> Result<Trajectory, IoError> {
    let file = std::fs::File::open(path).map_err(|source| IoError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let parse_err = |line: u64, msg: String| IoError::Parse {
        path: path.to_path_buf(),
        at: Location::Line(line),
        msg,
    };
    let mut columns: Option<Columns> = None;
    let mut out: Vec<TrajectoryPoint> = Vec::new();
    let mut last_time_s: Option<f64> = None;
    let reader = std::io::BufReader::new(file);
    for (i, line) in reader.split(b'\n').enumerate() {
        let no = i as u64 + 1;
        let bytes = line.map_err(|source| IoError::Read {
            path: path.to_path_buf(),
            at: Location::Line(no),
            source,
        })?;
        let text = std::str::from_utf8(&bytes)
            .map_err(|_| parse_err(no, "not UTF-8 text".into()))?
            .trim_start_matches('\u{feff}')
            .trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let Some(cols) = &columns else {
            let sep = Separator::of_header(text);
            let names: Vec<&str> = sep.split(text).into_iter().map(unquote).collect();
            columns = Some(Columns::from_header(&names, sep).map_err(|m| parse_err(no, m))?);
            continue;
        };
        let fields = cols.separator.split(text);
        if fields.len() < cols.needed {
            return Err(parse_err(
                no,
                format!(
                    "{} fields, but the header names {} columns",
                    fields.len(),
                    cols.needed
                ),
            ));
        }
        let number = |k: usize, name: &str| -> Result<f64, IoError> {
            let f = fields[k].trim();
            match f.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(parse_err(
                    no,
                    format!("{name} is {f:?}, not a finite number"),
                )),
            }
        };
        let position = [
            number(cols.xyz[0], "x")?,
            number(cols.xyz[1], "y")?,
            number(cols.xyz[2], "z")?,
        ];
        let heading_deg = match cols.heading {
            Some(k) => number(k, "heading_deg")?,
            None => 0.0,
        };
        let time_s = cols.time.map(|k| number(k, "time")).transpose()?;
        if let (Some(t), Some(before)) = (time_s, last_time_s) {
            if t < before {
                return Err(parse_err(
                    no,
                    format!("time {t} is earlier than the line before's ({before}): a trajectory's times do not decrease"),
                ));
            }
        }
        last_time_s = time_s;
        let far_enough = out.last().is_none_or(|last| {
            let d: f64 = (0..3)
                .map(|a| (position[a] - last.position[a]).powi(2))
                .sum();
            d >= MIN_SPACING * MIN_SPACING
        });
        if far_enough {
            if out.len() == MAX_POSITIONS {
                return Err(parse_err(
                    no,
                    format!("more than {MAX_POSITIONS} positions {MIN_SPACING} apart"),
                ));
            }
            out.push(TrajectoryPoint {
                position,
                heading_deg,
                time_s,
            });
        }
    }
    if columns.is_none() {
        return Err(IoError::Parse {
            path: path.to_path_buf(),
            at: Location::Line(1),
            msg: "no header line (a trajectory names its columns: x,y,z,heading_deg)".into(),
        });
    }
    if out.is_empty() {
        return Err(IoError::Parse {
            path: path.to_path_buf(),
            at: Location::Line(1),
            msg: "no position after the header".into(),
        });
    }
    Ok(Trajectory {
        points: out,
        end_time_s: last_time_s,
    })
}

/// How a trajectory's fields are separated: by its header's separator.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Separator {
    Char(char),
    /// Runs of spaces or tabs.
    Blanks,
}

impl Separator {
    /// A comma, else a semicolon, where the header has one; else blanks.
    fn of_header(header: &str) -> Self {
        [',', ';']
            .into_iter()
            .find(|&c| header.contains(c))
            .map_or(Separator::Blanks, Separator::Char)
    }

    /// The fields of `line`; with a separator character, empty ones too.
    fn split(self, line: &str) -> Vec<&str> {
        match self {
            Separator::Char(c) => line.split(c).collect(),
            Separator::Blanks => line.split([' ', '\t']).filter(|f| !f.is_empty()).collect(),
        }
    }
}

/// A header name without its blanks and double quotes.
fn unquote(name: &str) -> &str {
    let name = name.trim();
    name.strip_prefix('"')
        .and_then(|n| n.strip_suffix('"'))
        .unwrap_or(name)
}

/// Where a trajectory's columns are.
struct Columns {
    xyz: [usize; 3],
    heading: Option<usize>,
    time: Option<usize>,
    /// Fields a data line must have: one past the last column read.
    needed: usize,
    separator: Separator,
}

impl Columns {
    fn from_header(fields: &[&str], separator: Separator) -> Result<Self, String> {
        // The column a role takes; two columns for one role are refused.
        let find = |names: &[&str]| -> Result<Option<usize>, String> {
            let mut at = fields
                .iter()
                .enumerate()
                .filter(|(_, f)| names.iter().any(|n| f.eq_ignore_ascii_case(n)));
            match (at.next(), at.next()) {
                (Some((i, _)), None) => Ok(Some(i)),
                (None, _) => Ok(None),
                (Some((_, a)), Some((_, b))) => Err(format!(
                    "the header ({}) names two columns for one role: {a} and {b}",
                    fields.join(",")
                )),
            }
        };
        let axis = |names: &[&str], what: &str| {
            find(names)?.ok_or_else(|| {
                format!(
                    "the header ({}) has no {what} column (a trajectory names its columns: x,y,z,heading_deg)",
                    fields.join(",")
                )
            })
        };
        let xyz = [
            axis(&["x", "easting", "east"], "x")?,
            axis(&["y", "northing", "north"], "y")?,
            axis(&["z", "elevation", "height", "altitude"], "z")?,
        ];
        let heading = find(&["heading_deg", "heading", "yaw_deg", "yaw"])?;
        let time = find(&["time", "gps_time", "time_s", "timestamp"])?;
        let needed = xyz
            .iter()
            .chain(heading.as_ref())
            .chain(time.as_ref())
            .max()
            .map_or(0, |m| m + 1);
        Ok(Columns {
            xyz,
            heading,
            time,
            needed,
            separator,
        })
    }
}

/// The `IMAGE_ID` of view `face` (0 to 5, in [`trajectory_views`]'s order) of kept position
/// `i`: a return captured from there has for its track the face it lies in, whose frustum
/// meets the return's tile, so the tile's cameras hold it.
pub fn sensor_image_id(i: usize, face: usize) -> u32 {
    debug_assert!(i < MAX_POSITIONS && face < VIEWS_PER_POSE);
    (i * VIEWS_PER_POSE + face + 1) as u32
}

/// The virtual views of `points`: one camera (a square pinhole of [`VIEW_FOV_DEG`]) and
/// [`VIEWS_PER_POSE`] images per position, a cube's faces (four level ones turned a quarter
/// apart from its heading, then up and down); image ids from 1 in file order.
pub fn trajectory_views(points: &[TrajectoryPoint]) -> (BTreeMap<u32, Camera>, Vec<ImagePose>) {
    let half = IMAGE_PX as f64 / 2.0;
    let f = half / (VIEW_FOV_DEG.to_radians() / 2.0).tan();
    let camera = Camera {
        id: 1,
        model: CameraModel::SimplePinhole,
        width: IMAGE_PX,
        height: IMAGE_PX,
        params: vec![f, half, half],
    };
    let mut poses = Vec::with_capacity(points.len() * VIEWS_PER_POSE);
    for p in points {
        let yaw = p.heading_deg.to_radians();
        let ahead = Vector3::new(yaw.sin(), yaw.cos(), 0.0);
        let right = Vector3::new(yaw.cos(), -yaw.sin(), 0.0);
        let up = Vector3::new(0.0, 0.0, 1.0);
        // Camera axes in the world (x right, y down, z ahead: COLMAP's): the level faces
        // ahead, right, behind, left, then up and down (the top of their images behind and
        // ahead). Each is a rotation: z = x × y.
        let faces = [
            [right, -up, ahead],
            [-ahead, -up, right],
            [-right, -up, -ahead],
            [ahead, -up, -right],
            [right, ahead, up],
            [right, -ahead, -up],
        ];
        for axes in faces {
            let world_from_cam = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&axes));
            poses.push(ImagePose {
                id: (poses.len() + 1) as u32,
                camera_id: camera.id,
                pose: Pose::from_center_and_rotation(p.position, world_from_cam),
            });
        }
    }
    (BTreeMap::from([(camera.id, camera)]), poses)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reads_named_columns_in_any_order_and_thins_them() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "t.csv",
            "# an INS export\ntime,heading_deg,x,y,z\n0.00,90,500000,5000000,2\n0.01,90,500000.1,5000000,2\n0.02,91,500001.2,5000000,2\n\n0.03,92,500002.4,5000000,2.1\n",
        );
        let t = read_trajectory(&p).unwrap();
        assert_eq!(t.end_time_s, Some(0.03));
        let t = t.points;
        assert_eq!(t.len(), 3, "the 0.1 m step is skipped: {t:?}");
        assert_eq!(t[1].position, [500001.2, 5000000.0, 2.0]);
        assert_eq!(t[1].heading_deg, 91.0);
        // A kept position's time is its first line's.
        assert_eq!(
            t.iter().map(|p| p.time_s).collect::<Vec<_>>(),
            [Some(0.0), Some(0.02), Some(0.03)]
        );
        // Blanks, other names, no heading.
        let p = write(
            dir.path(),
            "t.txt",
            "Easting  Northing\tHeight\n1 2 3\n4 5 6\n",
        );
        let t = read_trajectory(&p).unwrap();
        assert!(!t.has_times());
        assert_eq!(t.points.len(), 2);
        assert_eq!(t.points[0].heading_deg, 0.0);
        assert_eq!(t.points[0].time_s, None);
        let p = write(dir.path(), "t2.txt", "x;y;z;yaw;GPS_Time\n1;2;3;45;7.5\n");
        let t = read_trajectory(&p).unwrap();
        assert_eq!((t.points[0].heading_deg, t.end_time_s), (45.0, Some(7.5)));
        // The header's separator splits the lines: a label with a space stays one field;
        // quoted names and CRLF line ends are read.
        let p = write(
            dir.path(),
            "t3.csv",
            "\"label\",\"x\",\"y\",\"z\"\r\npass 1,10,20,2\r\n",
        );
        assert_eq!(
            read_trajectory(&p).unwrap().points[0].position,
            [10.0, 20.0, 2.0]
        );
    }

    #[test]
    fn bad_files_name_the_line_and_the_field() {
        let dir = tempfile::tempdir().unwrap();
        for (text, want) in [
            ("", "no header line"),
            ("x,y,heading\n1,2,3\n", "no z column"),
            ("x,y,z\n1,2,3\n4,nan,6\n", "line 3"),
            (
                "x,y,z\n1,2,3\n4,five,6\n",
                "y is \"five\", not a finite number",
            ),
            ("x,y,z,heading\n1,2,3\n", "3 fields, but the header names 4"),
            ("x,y,z\n", "no position after the header"),
            // An empty field is not skipped (the next one would take its place).
            (
                "x,y,z,heading,pitch\n10,10,,45,0\n",
                "z is \"\", not a finite number",
            ),
            ("x,x,y,z\n1,2,3,4\n", "two columns for one role: x and x"),
            (
                "x,y,z,time\n1,2,3,10\n5,2,3,9.5\n",
                "time 9.5 is earlier than the line before's (10): a trajectory's times do not decrease at line 3",
            ),
            ("x,y,z,time\n1,2,3,\n", "time is \"\", not a finite number"),
            ("time,t,x,y,z,gps_time\n", "two columns for one role: time and gps_time"),
            (
                "x,y,z,easting\n1,2,3,4\n",
                "two columns for one role: x and easting",
            ),
        ] {
            let p = write(dir.path(), "bad.csv", text);
            let err = read_trajectory(&p).unwrap_err().to_string();
            assert!(
                err.contains(want) && err.contains("bad.csv"),
                "{text:?}: {err}"
            );
        }
        let err = read_trajectory(&dir.path().join("missing.csv")).unwrap_err();
        assert!(err.to_string().contains("missing.csv"), "{err}");
    }

    #[test]
    fn the_views_are_a_cube_around_the_sensor() {
        let t = [TrajectoryPoint {
            position: [100.0, 200.0, 2.0],
            heading_deg: 30.0,
            time_s: None,
        }];
        let (cameras, poses) = trajectory_views(&t);
        assert_eq!(poses.len(), VIEWS_PER_POSE);
        let cam = &cameras[&1];
        // Each face looks along its axis: ahead (30° from +y), right, behind, left, up, down.
        let (s, c) = (30f64.to_radians().sin(), 30f64.to_radians().cos());
        let want = [
            [s, c, 0.0],
            [c, -s, 0.0],
            [-s, -c, 0.0],
            [-c, s, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
        ];
        for (v, w) in poses.iter().zip(want) {
            let axis = v.pose.viewing_direction();
            assert!(
                (0..3).all(|k| (axis[k] - w[k]).abs() < 1e-12),
                "{axis:?} {w:?}"
            );
            let centre = v.pose.center();
            assert!((0..3).all(|k| (centre[k] - t[0].position[k]).abs() < 1e-9));
            // A right-handed camera frame: the image's x and y axes and the view's axis.
            let x = sub(v.pose.world_from_cam([1.0, 0.0, 0.0]), centre);
            let y = sub(v.pose.world_from_cam([0.0, 1.0, 0.0]), centre);
            let z = [
                x[1] * y[2] - x[2] * y[1],
                x[2] * y[0] - x[0] * y[2],
                x[0] * y[1] - x[1] * y[0],
            ];
            assert!((0..3).all(|k| (z[k] - w[k]).abs() < 1e-9), "{z:?} {w:?}");
        }
        // Every direction is in some view.
        let seen = |p: [f64; 3]| {
            poses.iter().any(|v| {
                let c = v.pose.cam_from_world(p);
                c[2] > 0.0 && cam.project(c).is_some_and(|px| cam.in_image(px))
            })
        };
        for deg in (0..360).step_by(5) {
            let a = f64::from(deg).to_radians();
            for dz in [-40.0, -12.0, -7.0, 0.0, 7.0, 12.0, 40.0] {
                let p = [100.0 + 10.0 * a.sin(), 200.0 + 10.0 * a.cos(), 2.0 + dz];
                assert!(seen(p), "{deg}° {dz}");
            }
        }
        assert!(seen([100.0, 200.0, 50.0]) && seen([100.0, 200.0, -50.0]));
    }

    fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }
}
