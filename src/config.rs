//! Configuration: the parameters of ingest to stitch and of eval, with their units and
//! defaults (reconstruct, synth and demo take theirs as command-line flags).
//!
//! Where it sits: [`crate::cli`] loads it before any stage runs, and the stages read their
//! sections: ingest ([`crate::store`]) `[input]` and `[tiling]` (and, from the later sections,
//! the reaches the tiles must hold and the camera index's range), the tile pipeline
//! ([`crate::pipeline`]) `[register]`, `[compare]` and `[pipeline]`, and `citydiff eval`
//! `[eval]`.
//!
//! Layers, lowest first: the defaults here (`Default` is their one source, taken from the
//! paper's Table I where it gives a value), a TOML file (`--config F`), then command-line
//! flags. `citydiff dump-config` prints the effective configuration as TOML, and a test keeps
//! `config/default.toml` equal to the dump of the defaults, comments included.
//!
//! Every struct denies unknown fields, so a misspelt key is an error naming the key and the
//! line instead of a silently ignored setting.
//!
//! ```
//! let cfg = citydiff::config::Config::from_toml_str("[compare]\ntau_cd_m = 1.5\n", "inline").unwrap();
//! assert_eq!(cfg.compare.tau_cd_m, 1.5);
//! assert_eq!(cfg.register.basis_points, 36);
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Errors of loading or checking a configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config {path}: {msg}")]
    Parse { path: PathBuf, msg: String },
    #[error("config {origin}: {field} = {value}: {msg}")]
    Invalid {
        origin: String,
        field: String,
        value: String,
        msg: String,
    },
}

/// The whole configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub input: InputConfig,
    pub tiling: TilingConfig,
    pub register: RegisterConfig,
    pub compare: CompareConfig,
    pub eval: EvalConfig,
    pub pipeline: PipelineConfig,
}

/// How inputs are read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InputConfig {
    /// CRS of inputs that carry none, e.g. "EPSG:32648"; empty = none.
    pub crs: String,
    /// Points per read chunk.
    pub chunk_points: usize,
}

/// An `[x, y]` pair given as a TOML array of exactly two numbers (serde alone would take
/// the first two of a longer one).
fn two_numbers<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
    let v: Vec<f64> = serde::Deserialize::deserialize(d)?;
    <[f64; 2]>::try_from(v.as_slice())
        .map_err(|_| serde::de::Error::invalid_length(v.len(), &"an array of two numbers, [x, y]"))
}

/// The shared tile grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TilingConfig {
    /// Side of a square tile's core, metres.
    pub tile_size_m: f64,
    /// Buffer around each tile's core, metres; below half a tile and at least the largest
    /// neighbourhood radius of the later stages.
    pub buffer_m: f64,
    /// Grid origin (x, y) in the projected CRS, metres.
    #[serde(deserialize_with = "two_numbers")]
    pub origin_m: [f64; 2],
    /// Step of the store's position grid, metres: a power of two at most 1 (2^-16 =
    /// 0.0000152587890625); 0 = the finest step whose offsets are exact in `f32` for the
    /// buffered tile size. Two stores agree point for point only when they share it.
    pub position_step: f64,
}

/// The optimiser of the non-rigid registration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Optimizer {
    /// The paper: a PointNet predicts the warp, its weights trained with Adam.
    Pointnet,
    /// The paper's baseline: the warp parameters optimised directly with Adam.
    Direct,
    /// Gauss-Newton / Levenberg-Marquardt on the warp parameters.
    Fast,
    /// No registration (the identity warp): the ablation "compare without registering", and
    /// inputs that are already aligned.
    None,
}

impl Optimizer {
    /// The name a configuration file gives it.
    pub fn name(self) -> &'static str {
        match self {
            Optimizer::Pointnet => "pointnet",
            Optimizer::Direct => "direct",
            Optimizer::Fast => "fast",
            Optimizer::None => "none",
        }
    }
}

/// Non-rigid RBF registration (paper section IV-A).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegisterConfig {
    /// Number of Gaussian RBF basis points per tile, K (a square number: a √K x √K grid).
    pub basis_points: usize,
    /// Clamp of the squared Chamfer distance, δ_reg, square metres.
    pub delta_reg_m2: f64,
    /// Weight of the regulariser, λ_reg.
    pub lambda_reg: f64,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Optimisation steps per tile.
    pub steps: usize,
    /// Which optimiser.
    pub optimizer: Optimizer,
    /// Points per epoch per tile given to the optimiser (a deterministic subsample).
    pub point_budget: usize,
    /// Largest rigid offset the pre-alignment searches, metres.
    pub max_rigid_offset_m: f64,
}

/// Change detection (paper section IV-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CompareConfig {
    /// Subsampling track length τ_ss: the stable subset keeps points seen by at least this
    /// many images.
    pub tau_ss: u32,
    /// Clamp of the change response, δ_cd, metres.
    pub delta_cd_m: f64,
    /// Neighbours of the kNN mean filter, k (0: no filter, as `mean_filter = false`).
    pub mean_filter_k: usize,
    /// Minimum filtered response for a change, τ_cd, metres: 1.75, not Table I's 2.0. Vehicles
    /// parked bumper to bumper leave a removed one's points 1 to 2 m from its neighbours, so at
    /// 2.0 m whole cars fall below the threshold; registration residuals (0.1 m RMS on the
    /// synthetic cities) stay far under it. On the eight synthetic cities (seeds 1 to 4, with
    /// `tau_cd_vegetation_m` 4) mean mIoU 0.8699 -> 0.8749 and 1,094 -> 1,120 objects found
    /// (vehicles of residential seeds 2 and 3: 78% and 79% -> 82%); on seeds 5 to 7 0.8520 ->
    /// 0.8552, 756 -> 767. 1.5 m: 0.8754 / 0.8537; 1.25 m: 0.8641 on seeds 1 to 4.
    pub tau_cd_m: f64,
    /// Beyond the paper: the minimum filtered response, metres, of a vegetation-coloured
    /// stable point of an SfM cloud (excess green minus excess red above 0) at least
    /// `tau_cd_vegetation_min_height_m` above the fitted ground: a crown. SfM does not find
    /// a crown's features twice (fine, moving texture), so each drive reconstructs other
    /// parts of it, and the holes give responses of 2 to 4 m; a removed tree gives far more.
    /// At or below `tau_cd_m`: no test. Clouds without colour, LiDAR and runs without ground
    /// removal skip it. On the eight synthetic cities (seeds 1 to 4, τ_cd 2.0) mean mIoU
    /// 0.8580 -> 0.8681 at 3 m with 1,102 -> 1,098 objects found (no vehicle, building or crane
    /// lost), 0.8699 at 4 m; on seeds 5 to 7 0.8382 -> 0.8468 at 3 m, 0.8520 at 4 m. With
    /// τ_cd 1.75: 3.5 / 4 / 4.5 m give 0.8742 / 0.8749 / 0.8739 (seeds 1 to 4) and 0.8527 /
    /// 0.8552 / 0.8557 (seeds 5 to 7).
    pub tau_cd_vegetation_m: f64,
    /// Height above the fitted ground, metres, from which `tau_cd_vegetation_m` applies:
    /// above a van's roof (2.3 m), so green cars and barriers keep τ_cd. 3 m scores as 2.5;
    /// without the height (0), 0.8622 with 1,071 objects, under 80% of the vehicles in three
    /// residential cities.
    pub tau_cd_vegetation_min_height_m: f64,
    /// Largest angle between the normals of matched points, degrees: 60, not Table I's 40
    /// (SfM normals of street-level captures are noisy; over eight synthetic cities 60 gives
    /// the higher mean mIoU, 0.851 against 0.848 with `normal_gate_margin_m` 1, for as many
    /// objects found).
    pub normal_angle_deg: f64,
    /// Neighbours for PCA normals.
    pub normal_k: usize,
    /// Surface variation λ_min / Σλ above which a neighbourhood has no normal (the gate then
    /// accepts any neighbour); 1/3 or more: never.
    pub normal_max_variation: f64,
    /// Remove ground points before comparing.
    pub remove_ground: bool,
    /// Where an epoch's points carry an ASPRS classification with ground (class 2) in it
    /// (classified LiDAR), its ground is that class instead of the geometric classifier's.
    /// Off by default: a classification calls earthworks (the Autzen BMX track's mounds)
    /// ground, which the geometric classifier leaves to be compared.
    pub ground_from_class: bool,
    /// Radius of the isolated-point test, metres.
    pub isolated_radius_m: f64,
    /// Changed neighbours needed within `isolated_radius_m` to keep a changed point.
    pub isolated_min_neighbors: usize,
    /// Where the stable points are sparse, the isolated test's radius grows to this many
    /// times the distance of a point's `isolated_min_neighbors`-th nearest stable point
    /// (0: always `isolated_radius_m`, as the paper).
    pub isolated_spacing_factor: f64,
    /// The points that keep a changed point company in the isolated-point test: `all`, every
    /// non-ground point of its cloud whose own response (unfiltered) is above `tau_cd_m`, or
    /// `stable`, only the changed points of the stable subset. The stable subset chooses the
    /// points a change is found at; an SfM outlier is alone among all the points, not only
    /// among the stable ones, while a small changed object (a car seen from afar) may have
    /// one or two stable points among a few shorter-tracked ones. On the eight synthetic
    /// cities (seeds 1 to 4) `all` finds 1,106 changed objects against 1,089, mean mIoU
    /// 0.8520 against 0.8514; on seeds 5 to 7, 761 against 748, 0.8213 against 0.8210.
    pub isolated_company: IsolatedCompany,
    /// Keep a changed point only if a camera of the other traversal sees its place.
    pub fov_check: bool,
    /// Largest camera-to-point distance of the field-of-view check, metres. About the depth to
    /// which street-level SfM still triangulates surfaces: beyond it, a place inside some
    /// frustum of the other traversal was still not reconstructable there, so its absence is
    /// no evidence of a change (100 m flagged far facades of streets driven once). On the
    /// synthetic cities business 1, 2 and residential 1, 2: mean mIoU 0.821 / 0.822 / 0.819 /
    /// 0.805 at 45 / 50 / 55 / 60 m, changed objects found 501 / 517 / 528 / 537; 55 m is the
    /// first range that finds every crane.
    pub fov_range_m: f64,
    /// For a change of an SfM cloud whose colour is vegetation's (excess green minus excess
    /// red above 0): the largest distance of a camera of the other traversal that counts in
    /// the field-of-view check, metres (at least `fov_range_m`: no test). Street-level SfM
    /// reconstructs foliage only from near, so a whole tree the other drive passed 45 m away
    /// has no point of it without having changed, and a crown seen from there has holes. On
    /// the eight synthetic cities (seeds 1 to 4) mean mIoU 0.8520 -> 0.8580 (residential seed
    /// 2 0.791 -> 0.815), 1,106 -> 1,102 changed objects found (green cars seen from afar); on
    /// seeds 5 to 7, 0.8213 -> 0.8382, 761 -> 759. Applied only to the changes no ray has to
    /// confirm (nothing of the other traversal within `free_space_keep_response_m`): 0.8564
    /// and 0.8355; 20 and 30 m scored as 40 there, 50 m 0.8554 / 0.8320. Clouds without
    /// colour, and LiDAR, skip it.
    pub fov_vegetation_range_m: f64,
    /// For a change with nothing of the other traversal near it (a response of
    /// `free_space_keep_response_m` or more, which no ray has to confirm) at least this high
    /// above the fitted ground, metres: the field-of-view check reaches `fov_tall_range_m`.
    /// A crane's jib or a roof line stands against the sky, and SfM reconstructs it from
    /// farther than the street (the synthetic city's truth counts a crane as seen up to
    /// 100 m, a building up to 80 m), so at `fov_range_m` a crane the other drive passed
    /// 60-70 m away was never a change. On the eight synthetic cities (seeds 1 to 4) mean
    /// mIoU 0.8749 -> 0.8781 with no city lower and b3's crane found (5 of 8 cities meet
    /// issue 6's targets, against 4); seeds 5 to 7 0.8552 -> 0.8555, r7's second crane found
    /// (3 of 6, against 2), b5 0.911 -> 0.901 (a tower's top). At 25 m: 0.8755, b1 0.871 ->
    /// 0.859 (upper facades the other drive saw from afar and did not reconstruct); at 10 m
    /// 0.8681.
    pub fov_tall_min_height_m: f64,
    /// The field-of-view check's range for the changes `fov_tall_min_height_m` describes,
    /// metres (not of vegetation colour, which keeps `fov_vegetation_range_m`); `fov_range_m`
    /// or less = no test.
    pub fov_tall_range_m: f64,
    /// Largest angle between a camera's viewing ray and the point's surface normal for the
    /// field-of-view check to count that camera, degrees; 90 = no angle test (the paper).
    pub fov_max_incidence_deg: f64,
    /// Cameras of the other traversal that must see a changed point's place (the paper: 1).
    pub fov_min_views: usize,
    /// For a change with nothing of the other traversal near it (a response of
    /// `free_space_keep_response_m` or more, which no ray has to confirm): the largest angle
    /// between its outward normal (its PCA normal turned towards the cameras of its own track)
    /// and the direction to a camera of the other traversal for the field-of-view check to
    /// count that camera, degrees; 180 = no test (the paper). A camera behind the surface
    /// looks at the back of a facade, through the building: it never saw the facade, whatever
    /// its frustum holds, and an unreconstructed facade has nothing of the other epoch near
    /// it either. 90: the camera must be in front of the surface's plane. On the synthetic
    /// cities business 1, 2 and residential 1, 2: mean mIoU 0.795 -> 0.814, objects found
    /// unchanged (510). Runs with or without `free_space_check`. Needs tracks (COLMAP inputs, or LiDAR with a trajectory);
    /// skipped with a warning without them. A point's side comes from its track's cameras
    /// within [`camera_range_m`](Self::camera_range_m) (which every tile holding the point
    /// lists; 55 m instead of 80 m lowered the mean mIoU to 0.814).
    pub fov_max_facing_deg: f64,
    /// Count a camera only if its line of sight to the place crosses none of the other
    /// epoch's (non-ground) points: the far side of a building, or a facade behind a tree,
    /// is inside the frustum of a camera on the near side, yet that camera never saw it
    /// (beyond the paper; on the synthetic cities business 1, 2 and residential 1, 2 mean
    /// mIoU 0.731 -> 0.755, changed objects found 531 -> 528). Needs `remove_ground` (the
    /// ground would block every low line of sight); skipped with a warning without it.
    pub fov_occlusion: bool,
    /// Voxel side of the occlusion test, metres. Street-level SfM leaves gaps of a metre or
    /// more in a facade, which a finer grid lets lines of sight slip through: on the
    /// synthetic cities business 1, 2 and residential 1, 2 (an unlimited reach), mean mIoU
    /// 0.743 / 0.757 / 0.767 at 1 / 1.5 / 2 m, changed objects found 530 / 525 / 523 (531
    /// without the test); 3 m lost 3 and 9 more objects on business 2 and residential 2.
    pub fov_occlusion_voxel_m: f64,
    /// Length at the end of a line of sight the occlusion test ignores, metres (the place's
    /// own surroundings, where registration leaves the other epoch's surface).
    pub fov_occlusion_margin_m: f64,
    /// Length before the place over which the occlusion test looks for occluders, metres.
    /// Its reach plus the gated fill's plus a voxel diagonal must fit in the tile buffer, for
    /// the labels not to depend on the tiling (15 + 11 + 3.5 m in the default 30 m buffer;
    /// on the four cities a 15 m reach gave mean mIoU 0.757, an unlimited one 0.767, against
    /// 0.755 at 11 m, but both need a wider buffer).
    pub fov_occlusion_reach_m: f64,
    /// For a change with nothing of the other epoch within `free_space_keep_response_m` (no
    /// ray test), standing at least 1 m above a camera: the length before it over which that
    /// camera's line of sight must also cross no point of the other epoch, metres, ground
    /// included (such a line climbs away from the street), which `compare` reads from the
    /// neighbouring tiles beyond the buffer. An upper facade behind a tower's near face, or
    /// an SfM point left inside the tower, lies deeper than `fov_occlusion_reach_m` behind
    /// the facade the other drive saw. `fov_occlusion_reach_m` or less: no far test. The
    /// reach plus the gated fill's, a voxel diagonal, `fov_occlusion_far_gap_m`,
    /// `register.max_rigid_offset_m + sqrt(register.delta_reg_m2)` (72.6 m) and
    /// `tiling.buffer_m` must fit in a tile, and the 72.6 m in half a tile (the default tiles
    /// are 150 m), for the labels not to depend on the tiling. On the eight synthetic cities
    /// mean mIoU 0.8799 -> 0.8828 with no city lower (seeds 5-7: 0.8575 -> 0.8605); 25 m and
    /// 30 m gave less. Testing every point the comparison checks, the fill's included, gave
    /// 0.8846 but lost two cranes the other drive never saw (README).
    pub fov_occlusion_far_reach_m: f64,
    /// Holes the far part of the occlusion test closes, metres: a run of empty voxels at
    /// most this long between two occupied ones, along a grid axis or a horizontal diagonal,
    /// counts as occupied (0, or less than `fov_occlusion_voxel_m`: none). SfM reconstructs a
    /// facade the other drive saw from 50 m in points metres apart, and a line of sight
    /// through the gaps between their 2 m voxels passed the facade: a tower's upper north
    /// face, which the other drive saw only through the tower from the south street, stayed
    /// a change (business seed 7: towers 43 and 41 kept 116 and 406 wrong points; none now).
    /// A filled voxel lies on a line between two occupied ones, so a surface does not grow
    /// past its edges (a line past a building's corner still passes), but inside corners and
    /// the space up to 6 m between the ground and what stands over it (a crown, an awning)
    /// are filled too. At most 64 voxels per direction. The filled voxels depend on voxels
    /// this much farther, which the neighbouring tiles' points must cover: the reach grows by
    /// it (8.5 m, 3 voxels along the diagonals too, would not fit twice in 150 m tiles). On
    /// the eight synthetic cities mean mIoU 0.8828 -> 0.8860 with every object still found
    /// (seeds 5-7: 0.8605 -> 0.8673, b7 0.825 -> 0.847, but b6 loses a crane the other
    /// drive never saw, 0 of its 153 points). With tall points and vegetation-coloured
    /// occluders left out, runs of 1 and 2 voxels along every direction gave 0.8842 and
    /// 0.8846; for every point, 3 (the diagonals' 8.5 m too, which the default tiles cannot
    /// hold) 0.8864, 4 0.8861, 3 along the grid axes only 0.8852, and without the vertical
    /// axis 0.8845 (seeds 5-7 0.8612: b7 back to 0.825, b6 keeps its crane). A 2 m dilation
    /// of every voxel instead gave 0.8839 but lost four cranes (lines past a site's trees and
    /// buildings).
    pub fov_occlusion_far_gap_m: f64,
    /// Radius for growing changed points back with the full cloud, metres (1.5 m: a few
    /// times the full SfM cloud's spacing at street range, so the hops cross the holes the
    /// stable subset leaves on a vehicle or a facade).
    pub repopulate_radius_m: f64,
    /// Side of a cell of the ground classifier's grid of minima, metres.
    pub ground_cell_m: f64,
    /// Half-width of the ground classifier's opening window, metres.
    pub ground_window_m: f64,
    /// Largest height of a ground point above the fitted ground surface, metres.
    pub ground_height_m: f64,
    /// Largest tilt of a ground point's normal from vertical, degrees; 90 = no normal test.
    pub ground_max_tilt_deg: f64,
    /// How the stable subset's track length is chosen. Default: the `tau_ss_percentile`-th
    /// percentile of the epoch's track lengths, not Table I's fixed 7, which suits only the
    /// paper's 0.6 m image spacing
    /// (`tools/ablation.sh spacing`: at 1.2 and 2.4 m spacing a fixed 7 leaves almost no
    /// stable points, mIoU 0.66 and 0.51 against 0.75 and 0.73 for the median).
    pub tau_ss_mode: TauSsMode,
    /// Percentile of the track-length histogram used as τ_ss when `tau_ss_mode = "percentile"`
    /// (35: over five synthetic cities 84% of the changed vehicles are found against 77% at
    /// the median, for 0.01 of mIoU; `tools/ablation.sh spacing` shows the trade at every
    /// image spacing).
    pub tau_ss_percentile: f64,
    /// Radius of the local-density test that replaces track lengths for LiDAR, metres.
    pub stable_density_radius_m: f64,
    /// Quantile of the neighbour counts a point needs to be stable without track lengths.
    pub stable_density_quantile: f64,
    /// Dual thresholding (stable subset against full cloud); off compares full against full.
    pub dual_threshold: bool,
    /// Gate the response by the normal angle; off takes the plain nearest neighbour.
    pub normal_check: bool,
    /// Nearest neighbours searched for a normal-compatible match, bounded.
    pub normal_candidates: usize,
    /// The gate's answer when no candidate is compatible (`tools/ablation.sh`: on the
    /// synthetic SfM cities `nearest` scores mIoU 0.771 / 0.703 business / residential against
    /// 0.761 / 0.677 for `farthest`; on the LiDAR test `farthest` keeps the planted vehicles,
    /// recall 0.66-0.86 against 0.44-0.48).
    pub normal_gate_fallback: GateFallback,
    /// For clouds with track lengths (SfM): the most a normal mismatch may raise a response
    /// above the distance of the point's nearest neighbour, metres; `delta_cd_m` or more
    /// (or `inf`): no bound (the paper's gate). SfM normals are noisy: a point 0.3 m from
    /// the other epoch whose normals disagree is mostly noise, not a change 5 m away.
    /// Eight synthetic cities (`tools/cities.sh`, seeds 1-4): mean mIoU 0.851 against 0.840
    /// unbounded, 1,089 against 1,097 objects found; seeds 5-7: 0.821 against 0.808 (0.5 m:
    /// 0.852, 1,078 objects; 1.5 m: 0.847).
    pub normal_gate_margin_m: f64,
    /// The same bound for clouds without track lengths (LiDAR, whose normals are reliable):
    /// `inf`, none, by default (`null` in JSON reports); in one run of `tests/lidar.rs` 1 m
    /// lowered the planted-vehicle recall from 0.66-0.81 to 0.55-0.62.
    pub normal_gate_margin_lidar_m: f64,
    /// Apply the kNN mean filter to the response.
    pub mean_filter: bool,
    /// Remove isolated changed points.
    pub isolated_removal: bool,
    /// Grow changed points back with the full cloud.
    pub repopulate: bool,
    /// Repopulation also takes ground points (the paper's reading); off keeps ground unchanged.
    pub repopulate_ground: bool,
    /// Gated repopulation: grow from the kept points through full-cloud points whose own
    /// response exceeds τ_cd (a flood fill in hops of `repopulate_radius_m`); off = the paper's
    /// single pass.
    pub repopulate_gated: bool,
    /// Most hops of the gated flood fill (its reach is this times `repopulate_radius_m`; the
    /// tile buffer must cover it for tiles to agree).
    pub repopulate_max_hops: u32,
    /// Largest camera-to-point distance of the field-of-view check for the points the gated
    /// fill reaches, metres (`fov_range_m` holds for the changes it grows from). A reached
    /// point touches a confirmed change, so a farther view of its place is enough: on the
    /// synthetic cities business 1, 2 and residential 1, 2, mean mIoU 0.814 / 0.820 / 0.822 /
    /// 0.820 at 50 / 65 / 80 / 120 m, changed objects found 510 / 516 / 517 / 517.
    pub repopulate_fov_range_m: f64,
    /// The same for a reached point of vegetation colour at least
    /// `tau_cd_vegetation_min_height_m` above the fitted ground (a crown; SfM clouds only),
    /// metres; `repopulate_fov_range_m` or more (or inf) = no test. The holes of an unchanged
    /// crown pass the fill's response gate, so from one seed on the tree (a point not of
    /// vegetation colour, which `fov_vegetation_range_m` does not hold back) the fill ran
    /// through its whole crown where the other drive saw it only from 50 to 80 m, and
    /// street-level SfM reconstructs no foliage from there. Green cars and hedges stand lower
    /// and keep `repopulate_fov_range_m`; without ground removal (no fitted ground) no point
    /// counts as a crown. On the eight synthetic cities (seeds 1 to 4) mean mIoU
    /// 0.8781 -> 0.8799 with no city lower (residential 2 0.845 -> 0.856: 6 of 8 cities meet
    /// issue 6's targets, against 5); on seeds 5 to 7 0.8555 -> 0.8575 (residential 5 0.842
    /// -> 0.855: 4 of 6, against 3; business 7 0.820 -> 0.816, a felled tree's crown 40 to
    /// 60 m from the other drive). At 40 m (`fov_vegetation_range_m`) 0.8808 and 0.8563
    /// (business 7 0.808), at 45 m 0.8800 and 0.8562.
    pub repopulate_crown_range_m: f64,
    /// Keep a change only where the other traversal gives evidence of absence: a ray from one
    /// of its cameras to a point it reconstructed (the COLMAP track says which cameras saw
    /// which point) passes through the change's place. Changes whose response reaches
    /// `free_space_keep_response_m` need no such ray. Needs the tracks in the store: ingest
    /// keeps them when this is on. For LiDAR the rays run from the sensor positions of its
    /// trajectory to the returns (`store::sensors`); inputs without tracks or a trajectory
    /// skip it with a warning.
    pub free_space_check: bool,
    /// Voxel side of the free-space ray traversal, metres.
    pub free_space_voxel_m: f64,
    /// Length of each ray left out before its reconstructed point, metres.
    pub free_space_margin_m: f64,
    /// Rays through a point's voxel needed as evidence of absence.
    pub free_space_min_rays: u32,
    /// A change whose filtered response reaches this many metres is kept without free-space
    /// evidence: nothing of the other traversal lies near it, so it is no gap in a surface
    /// the other drive reconstructed partly (a demolished building, a crane, with nothing
    /// behind them for a ray to reach). Above `delta_cd_m`, every change needs the evidence.
    /// Such a change must instead be in view of a camera in front of its surface
    /// (`fov_max_facing_deg`).
    pub free_space_keep_response_m: f64,
    /// Only the last this many metres of each ray (before its margin) count; bounded so that
    /// the tile buffer holds every ray that can reach a tile's core.
    pub free_space_reach_m: f64,
    /// Beyond the paper: a stable point whose filtered response reaches this but not τ_cd is
    /// a change too where the other traversal saw through its place, by at least
    /// `free_space_low_min_rays` rays (in view, not isolated at this threshold, not a crown).
    /// A car parked between others keeps its points 1 to 2 m from its neighbours, yet the
    /// other drive looked through its place at the kerb and the house behind it. On the eight
    /// synthetic cities (seeds 1 to 4) mean mIoU 0.8749 -> 0.8776 and 1,120 -> 1,135 objects
    /// found; on seeds 5 to 7 0.8552 -> 0.8568, 767 -> 775; no city lower. 1 m with 3 rays:
    /// 0.8741 (cars next to parked ones); 1.5 m with 5: 0.8768; 1.25 m with 12: 0.8768. Off
    /// by default (10 m; at τ_cd or above: no such change): at 1.25 m the response bounds
    /// settle far fewer points (22% of those asked in `tests/compare.rs`'s tiny city instead
    /// of over half), and the compare stage takes about 1.2x as long.
    pub free_space_low_tau_m: f64,
    /// Rays through its voxel a change under τ_cd needs (see `free_space_low_tau_m`).
    pub free_space_low_min_rays: u32,
}

/// What the normal gate answers for a point none of whose candidates has a compatible normal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateFallback {
    /// `nearest` for clouds with track lengths (SfM, whose sparse triangulated points give
    /// noisy normals), `farthest` for the others (LiDAR, whose normals are reliable).
    Auto,
    /// The nearest candidate's distance: an unmatched normal is taken for noise.
    Nearest,
    /// The farthest candidate's distance: the nearest compatible point is at least that far.
    Farthest,
}

/// The company of a changed point in the isolated-point test (`compare.isolated_company`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IsolatedCompany {
    /// Every non-ground point of the cloud whose own (unfiltered) response is above τ_cd.
    All,
    /// The stable points whose filtered response is above τ_cd.
    Stable,
}

/// How τ_ss, the track length of the stable subset, is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TauSsMode {
    /// `compare.tau_ss` as given (Table I: 7).
    Fixed,
    /// The `compare.tau_ss_percentile`-th percentile of the epoch's track lengths.
    Percentile,
}

/// Evaluation against truth (paper section V-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Changed points farther than this from a camera are not projected, metres.
    pub range_m: f64,
    /// Radius of the disc drawn for each projected point, pixels.
    pub disc_radius_px: f64,
    /// Fraction of an object's points that must be flagged for it to count as found.
    pub object_found_fraction: f64,
}

/// The tile pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Worker threads; 0 = all cores.
    pub threads: usize,
    /// Peak memory the run aims to stay under, bytes.
    pub memory_budget_bytes: u64,
    /// Capacity of each bounded channel between stages, tiles.
    pub channel_capacity: usize,
    /// Changed points of one change type closer than this are one region, metres.
    pub region_link_m: f64,
    /// Also write the warped after cloud (`after_registered.ply`).
    pub write_registered: bool,
}

impl Default for InputConfig {
    fn default() -> Self {
        InputConfig {
            crs: String::new(),
            chunk_points: crate::io::DEFAULT_CHUNK_POINTS,
        }
    }
}

impl Default for TilingConfig {
    fn default() -> Self {
        TilingConfig {
            tile_size_m: 150.0,
            buffer_m: 30.0,
            origin_m: [0.0, 0.0],
            position_step: 0.0,
        }
    }
}

impl Default for RegisterConfig {
    fn default() -> Self {
        RegisterConfig {
            basis_points: 36,
            delta_reg_m2: 10.0,
            lambda_reg: 0.01,
            learning_rate: 5e-4,
            steps: 1500,
            optimizer: Optimizer::Pointnet,
            point_budget: 20_000,
            max_rigid_offset_m: 5.0,
        }
    }
}

impl Default for CompareConfig {
    fn default() -> Self {
        CompareConfig {
            tau_ss: 7,
            delta_cd_m: 10.0,
            mean_filter_k: 7,
            tau_cd_m: 1.75,
            tau_cd_vegetation_m: 4.0,
            tau_cd_vegetation_min_height_m: 2.5,
            normal_angle_deg: 60.0,
            normal_k: 10,
            normal_max_variation: 0.1,
            remove_ground: true,
            ground_from_class: false,
            isolated_radius_m: 2.0,
            isolated_min_neighbors: 3,
            isolated_spacing_factor: 1.0,
            isolated_company: IsolatedCompany::All,
            fov_check: true,
            fov_range_m: 55.0,
            fov_vegetation_range_m: 40.0,
            fov_tall_min_height_m: 35.0,
            fov_tall_range_m: 80.0,
            fov_max_incidence_deg: 90.0,
            fov_min_views: 1,
            fov_max_facing_deg: 90.0,
            fov_occlusion: true,
            fov_occlusion_voxel_m: 2.0,
            fov_occlusion_margin_m: 1.0,
            fov_occlusion_reach_m: 11.0,
            fov_occlusion_far_reach_m: 40.0,
            fov_occlusion_far_gap_m: 6.0,
            repopulate_radius_m: 1.5,
            ground_cell_m: 1.0,
            ground_window_m: 5.0,
            ground_height_m: 0.25,
            ground_max_tilt_deg: 50.0,
            tau_ss_mode: TauSsMode::Percentile,
            tau_ss_percentile: 35.0,
            stable_density_radius_m: 0.5,
            stable_density_quantile: 0.5,
            dual_threshold: true,
            normal_check: true,
            normal_candidates: 16,
            normal_gate_fallback: GateFallback::Auto,
            normal_gate_margin_m: 1.0,
            normal_gate_margin_lidar_m: f64::INFINITY,
            mean_filter: true,
            isolated_removal: true,
            repopulate: true,
            repopulate_ground: false,
            repopulate_gated: true,
            repopulate_max_hops: 10,
            repopulate_fov_range_m: 80.0,
            repopulate_crown_range_m: 50.0,
            free_space_check: true,
            free_space_voxel_m: 1.0,
            free_space_margin_m: 2.0,
            free_space_min_rays: 1,
            free_space_keep_response_m: 8.0,
            free_space_reach_m: 12.0,
            free_space_low_tau_m: 10.0,
            free_space_low_min_rays: 5,
        }
    }
}

impl RegisterConfig {
    /// How far the registration moves a point from where it was matched, metres, as a
    /// margin: the pre-alignment's largest offset plus the distance of the Chamfer clamp
    /// (the warp is fitted to matches within it). Not a strict bound (ICP's vertical offset
    /// and the RBF fit are not capped), but what the tile buffer and the after epoch's
    /// camera index leave room for.
    pub fn reach_m(&self) -> f64 {
        self.max_rigid_offset_m + self.delta_reg_m2.max(0.0).sqrt()
    }
}

impl CompareConfig {
    /// The ground's steepest rise, metres per metre: the tangent of `ground_max_tilt_deg`
    /// (infinite, no limit, at 90 degrees or more). The ground classifier lowers its surface
    /// where it rises faster over twice `ground_window_m` ([`crate::compare::ground`]).
    pub fn ground_max_slope(&self) -> f64 {
        if self.ground_max_tilt_deg < 90.0 {
            self.ground_max_tilt_deg.to_radians().tan()
        } else {
            f64::INFINITY
        }
    }

    /// Whether the field-of-view check runs its occlusion test (it needs ground removal:
    /// the ground would block every low line of sight).
    pub fn occlusion_on(&self) -> bool {
        self.fov_check && self.fov_occlusion && self.remove_ground
    }

    /// The occlusion test's far reach where it has one (`fov_occlusion_far_reach_m` beyond
    /// `fov_occlusion_reach_m`, with the test on).
    pub fn far_occlusion_reach_m(&self) -> Option<f64> {
        (self.occlusion_on() && self.fov_occlusion_far_reach_m > self.fov_occlusion_reach_m)
            .then_some(self.fov_occlusion_far_reach_m)
    }

    /// How far from the points a tile labels its far occlusion test reads the other epoch's
    /// points, metres (0 without one): the gated fill's reach, the far reach, a voxel
    /// diagonal and the holes the far grid closes.
    pub fn far_occluders_reach_m(&self) -> f64 {
        self.far_occlusion_reach_m().map_or(0.0, |far| {
            self.fill_reach_m() + far + self.fov_occlusion_voxel_m * 3f64.sqrt() + self.far_gap_m()
        })
    }

    /// The holes the far occlusion test closes, metres (0 when it closes none).
    pub fn far_gap_m(&self) -> f64 {
        if self.fov_occlusion_far_gap_m >= self.fov_occlusion_voxel_m {
            self.fov_occlusion_far_gap_m
                .min(crate::compare::visibility::MAX_GAP_VOXELS as f64 * self.fov_occlusion_voxel_m)
        } else {
            0.0
        }
    }

    /// The largest camera-to-point distance any field-of-view check uses: how far from a
    /// tile the store's camera index must look.
    pub fn camera_range_m(&self) -> f64 {
        let checked = self.fov_range_m.max(self.fov_tall_range_m);
        if self.repopulate && self.repopulate_gated {
            checked.max(self.repopulate_fov_range_m)
        } else {
            checked
        }
    }

    /// How far repopulation carries a change, metres: the gated fill's hops times their
    /// radius, the paper's single pass's radius, or 0 without repopulation. A point farther
    /// than that from a tile's core seeds no label of the core.
    pub fn labels_reach_m(&self) -> f64 {
        if self.repopulate && !self.repopulate_gated {
            self.repopulate_radius_m
        } else {
            self.fill_reach_m()
        }
    }

    /// The gated fill's reach, metres: its hops times their radius (0 when it does not run).
    pub fn fill_reach_m(&self) -> f64 {
        if self.repopulate && self.repopulate_gated {
            self.repopulate_radius_m * f64::from(self.repopulate_max_hops)
        } else {
            0.0
        }
    }

    /// Whether the field-of-view check runs its facing test (`fov_max_facing_deg`).
    pub fn facing_on(&self) -> bool {
        self.fov_check && self.fov_max_facing_deg < 180.0
    }

    /// Whether the comparison reads the COLMAP tracks: the free-space check walks their rays
    /// and the facing test orients normals by them.
    pub fn needs_tracks(&self) -> bool {
        self.free_space_check || self.facing_on()
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            range_m: 100.0,
            disc_radius_px: 20.0,
            object_found_fraction: 0.3,
        }
    }
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            threads: 0,
            memory_budget_bytes: 2 << 30,
            channel_capacity: 4,
            region_link_m: 1.5,
            write_registered: true,
        }
    }
}

/// Unit and meaning of each key, written as comments by [`Config::to_commented_toml`].
/// The `config_doc_covers_every_key` test keeps this list complete.
const KEY_DOCS: &[(&str, &str)] = &[
    ("input.crs", "CRS of inputs that carry none, e.g. \"EPSG:32648\"; empty = none"),
    ("input.chunk_points", "points per read chunk"),
    ("tiling.tile_size_m", "side of a tile's core, metres"),
    (
        "tiling.buffer_m",
        "buffer around each core, metres (< tile_size_m / 2, >= largest neighbourhood radius)",
    ),
    ("tiling.origin_m", "grid origin (x, y) in the projected CRS, metres"),
    (
        "tiling.position_step",
        "store position grid step, metres, a power of two <= 1; 0 = finest exact in f32",
    ),
    ("register.basis_points", "Gaussian RBF basis points per tile, K (Table I: 36)"),
    ("register.delta_reg_m2", "clamp of the squared Chamfer distance, square metres (Table I: 10)"),
    ("register.lambda_reg", "regulariser weight (Table I: 0.01)"),
    ("register.learning_rate", "Adam learning rate (paper: 5e-4)"),
    ("register.steps", "optimisation steps per tile"),
    (
        "register.optimizer",
        "\"pointnet\" (paper), \"direct\" (paper's baseline), \"fast\" or \"none\" (no registration)",
    ),
    ("register.point_budget", "points per epoch per tile given to the optimiser"),
    ("register.max_rigid_offset_m", "largest rigid offset the pre-alignment searches, metres"),
    ("compare.tau_ss", "subsampling track length when tau_ss_mode = \"fixed\" (Table I: 7)"),
    ("compare.delta_cd_m", "clamp of the change response, metres (Table I: 10)"),
    ("compare.mean_filter_k", "neighbours of the kNN mean filter (Table I: 7; 0: no filter, as mean_filter = false)"),
    ("compare.tau_cd_m", "minimum filtered response for a change, metres (Table I: 2.0; 1.75 keeps the cars parked between others)"),
    ("compare.tau_cd_vegetation_m", "minimum filtered response for a change of an SfM cloud whose colour is vegetation's (excess green minus excess red above 0), at least tau_cd_vegetation_min_height_m above the ground (a crown), metres; tau_cd_m or less = no test"),
    ("compare.tau_cd_vegetation_min_height_m", "height above the fitted ground from which tau_cd_vegetation_m applies, metres (lower: green cars and barriers keep tau_cd_m)"),
    ("compare.normal_angle_deg", "largest angle between matched normals, degrees (Table I: 40)"),
    ("compare.normal_k", "neighbours for PCA normals"),
    (
        "compare.normal_max_variation",
        "surface variation above which a point has no normal (foliage, clutter); 0.34 = never",
    ),
    ("compare.remove_ground", "remove ground points before comparing"),
    ("compare.ground_from_class", "where an epoch is classified with ground in it (ASPRS class 2, classified LiDAR), take its ground from that class instead of the geometric classifier (off: earthworks are class 2 too)"),
    ("compare.isolated_radius_m", "radius of the isolated-point test, metres"),
    ("compare.isolated_min_neighbors", "changed neighbours needed within isolated_radius_m"),
    (
        "compare.isolated_spacing_factor",
        "in sparse areas the isolated radius is this many times the distance of the \
         isolated_min_neighbors-th nearest stable point (0 = the fixed radius, as the paper)",
    ),
    (
        "compare.isolated_company",
        "who keeps a changed point company in the isolated test: \"all\" (every non-ground point whose own response is above tau_cd_m) or \"stable\" (the changed stable points)",
    ),
    ("compare.fov_check", "keep a change only where a camera of the other traversal sees it"),
    ("compare.fov_range_m", "largest camera-to-point distance of the field-of-view check for the changes (the points the gated fill reaches: repopulate_fov_range_m), and of a free-space ray, metres"),
    ("compare.fov_vegetation_range_m", "for an SfM change of vegetation colour (excess green minus excess red above 0): the largest camera distance of the field-of-view check, metres; fov_range_m or more = no test"),
    ("compare.fov_tall_min_height_m", "for a change with nothing of the other traversal within free_space_keep_response_m, at least this high above the fitted ground (a crane's jib, a roof line against the sky, which SfM reconstructs from afar), metres: its field-of-view check reaches fov_tall_range_m"),
    ("compare.fov_tall_range_m", "the largest camera distance of the field-of-view check for the changes fov_tall_min_height_m describes (not of vegetation colour), metres; fov_range_m or less = no test"),
    ("compare.fov_max_incidence_deg", "largest angle between a camera's ray and the point's surface normal for the field-of-view check, degrees; 90 = no test (paper)"),
    ("compare.fov_min_views", "cameras of the other traversal that must see a changed point (paper: 1)"),
    ("compare.fov_max_facing_deg", "for a change with nothing of the other traversal within free_space_keep_response_m: largest angle between its outward normal (turned towards its own track's cameras) and the direction to a camera of the other traversal, degrees; 180 = no test (paper)"),
    ("compare.fov_occlusion", "count a camera only if its line of sight to the point crosses none of the other epoch's non-ground points"),
    ("compare.fov_occlusion_voxel_m", "voxel side of the occlusion test, metres"),
    ("compare.fov_occlusion_margin_m", "length at the end of a line of sight the occlusion test ignores, metres"),
    ("compare.fov_occlusion_reach_m", "length before the point over which the occlusion test looks for occluders, metres (with the fill's reach, within tiling.buffer_m)"),
    ("compare.fov_occlusion_far_reach_m", "for a change with nothing of the other traversal within free_space_keep_response_m, at least 1 m above a camera: length before it over which that camera's line of sight must also cross no point of the other epoch (ground included, read from the neighbouring tiles), metres; fov_occlusion_reach_m or less = no far test (with the fill's reach, a voxel diagonal, fov_occlusion_far_gap_m and register's reach, 72.6 m by default: twice that, and that plus tiling.buffer_m, within tiling.tile_size_m)"),
    ("compare.fov_occlusion_far_gap_m", "holes the far part of the occlusion test closes: a run of empty voxels at most this long between two occupied ones, along a grid axis or a horizontal diagonal, counts as occupied (a sparse SfM facade seen from afar), metres; under fov_occlusion_voxel_m = none (adds to the reach that must fit in tiling.tile_size_m)"),
    ("compare.repopulate_radius_m", "radius for growing changes back with the full cloud, metres"),
    ("compare.ground_cell_m", "cell of the ground classifier's grid of minima, metres"),
    ("compare.ground_window_m", "half-width of the ground opening window, metres (wider objects stay)"),
    ("compare.ground_height_m", "largest height of a ground point above the ground surface, metres"),
    ("compare.ground_max_tilt_deg", "largest tilt of a ground point's normal from vertical, and of the ground surface (over twice ground_window_m), degrees; 90 = off"),
    ("compare.tau_ss_mode", "\"percentile\": tau_ss_percentile of the whole epoch's track lengths (default; robust to image spacing) or \"fixed\": tau_ss (the paper)"),
    ("compare.tau_ss_percentile", "percentile of the track-length histogram used as tau_ss, 0-100"),
    ("compare.stable_density_radius_m", "radius of the density test replacing track lengths (LiDAR), metres"),
    ("compare.stable_density_quantile", "quantile of neighbour counts a point needs to be stable (LiDAR), 0-1"),
    ("compare.dual_threshold", "stable subset against the full cloud (paper); false = full against full"),
    ("compare.normal_check", "gate the response by the normal angle (paper)"),
    ("compare.normal_candidates", "nearest neighbours searched for a normal-compatible match"),
    (
        "compare.normal_gate_fallback",
        "no compatible candidate: \"nearest\" or \"farthest\" candidate's distance; \"auto\" = nearest with track lengths (SfM), farthest without (LiDAR)",
    ),
    (
        "compare.normal_gate_margin_m",
        "clouds with track lengths (SfM): most a normal mismatch raises a response above the nearest point's distance, metres; delta_cd_m or more, or inf = no bound (paper)",
    ),
    (
        "compare.normal_gate_margin_lidar_m",
        "the same for clouds without track lengths (LiDAR, reliable normals); inf (default) or delta_cd_m or more = no bound",
    ),
    ("compare.mean_filter", "apply the kNN mean filter (paper)"),
    ("compare.isolated_removal", "remove isolated changed points (paper)"),
    ("compare.repopulate", "grow changes back with the full cloud (paper)"),
    ("compare.repopulate_ground", "repopulation also labels ground points"),
    ("compare.repopulate_gated", "grow through full-cloud points whose own response exceeds tau_cd (flood fill); false = paper"),
    (
        "compare.repopulate_max_hops",
        "most hops of the gated fill (reach = hops x repopulate_radius_m)",
    ),
    (
        "compare.repopulate_fov_range_m",
        "largest camera-to-point distance of the field-of-view check for the points the gated fill reaches, metres",
    ),
    (
        "compare.repopulate_crown_range_m",
        "the same for a reached point of vegetation colour at least tau_cd_vegetation_min_height_m above the fitted ground (a crown, SfM only), metres; repopulate_fov_range_m or more = no test",
    ),
    ("compare.free_space_check", "keep a change only where rays of the other traversal (its cameras to the points their tracks saw) cross its place; ingest keeps the COLMAP tracks when on (or when the facing test is)"),
    ("compare.free_space_voxel_m", "voxel side of the free-space ray traversal, metres"),
    ("compare.free_space_margin_m", "length of each ray left out before its point, metres"),
    ("compare.free_space_min_rays", "rays through a point's voxel needed as evidence of absence"),
    ("compare.free_space_keep_response_m", "a change whose filtered response reaches this needs no ray through it (nothing of the other traversal near) but must pass the facing test, metres"),
    ("compare.free_space_reach_m", "only the last this many metres of each ray count (with the fill's reach, within tiling.buffer_m), metres"),
    ("compare.free_space_low_tau_m", "a filtered response of this or more, under tau_cd_m, is a change where free_space_low_min_rays rays of the other traversal pass through its place (not a crown), metres; tau_cd_m or more = no such change"),
    ("compare.free_space_low_min_rays", "rays through its voxel a change under tau_cd_m needs"),
    ("eval.range_m", "changed points farther than this from the camera are not projected, metres (paper: 100)"),
    ("eval.disc_radius_px", "radius of the disc drawn per projected point, pixels (paper: 20)"),
    ("eval.object_found_fraction", "fraction of an object's points flagged for it to count as found"),
    ("pipeline.threads", "worker threads; 0 = all cores"),
    ("pipeline.memory_budget_bytes", "peak memory the run aims to stay under, bytes"),
    ("pipeline.channel_capacity", "capacity of each bounded channel between stages, tiles"),
    (
        "pipeline.region_link_m",
        "changed points of one type closer than this form one region, metres",
    ),
    (
        "pipeline.write_registered",
        "also write the warped after cloud, after_registered.ply",
    ),
];

impl Config {
    /// How far past a tile's core `compare` reads the neighbouring tiles' points, metres (0:
    /// not at all): the far occlusion test's reach
    /// ([`CompareConfig::far_occluders_reach_m`]) plus how far registration may move a
    /// point ([`RegisterConfig::reach_m`]), since the after epoch's points are picked before
    /// they are warped. With the buffer it must fit in a tile, and twice over too
    /// ([`crate::tiling::Grid::validate_tile_reach`]).
    pub fn neighbour_reach_m(&self) -> f64 {
        match self.compare.far_occluders_reach_m() {
            r if r > 0.0 => r + self.register.reach_m(),
            _ => 0.0,
        }
    }

    /// Parses a TOML document; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| {
            // "line L, column C: message" on one line (toml's own text draws the line and a
            // caret over several, which a one-line error squashes out of place).
            let at = e
                .span()
                .map(|span| {
                    let before = &text[..span.start.min(text.len())];
                    let line = before.matches('\n').count() + 1;
                    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
                    let shown: String = text
                        .lines()
                        .nth(line - 1)
                        .unwrap_or("")
                        .trim()
                        .chars()
                        .take(80)
                        .collect();
                    format!("line {line} ({shown:?}), column {column}: ")
                })
                .unwrap_or_default();
            ConfigError::Parse {
                path: origin.into(),
                msg: format!("{at}{}", e.message().trim_end().replace('\n', " ")),
            }
        })?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// Loads a TOML file over the defaults.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let bytes = std::fs::read(path).map_err(|source| ConfigError::Read {
            path: path.into(),
            source,
        })?;
        let text = String::from_utf8(bytes).map_err(|e| ConfigError::Parse {
            path: path.into(),
            msg: format!("not UTF-8 at byte {}", e.utf8_error().valid_up_to()),
        })?;
        Config::from_toml_str(&text, &path.display().to_string())
    }

    /// Checks ranges that the types cannot express.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        /// Most optimisation steps per tile (the direct and PointNet optimisers keep one
        /// loss per step).
        const MAX_REGISTER_STEPS: usize = 1_000_000;
        /// Most tiles a channel between stages holds.
        const MAX_CHANNEL_CAPACITY: usize = 1024;
        let bad = |field: &str, value: String, msg: &str| {
            Err(ConfigError::Invalid {
                origin: origin.into(),
                field: field.into(),
                value,
                msg: msg.into(),
            })
        };
        let t = &self.tiling;
        if !(t.tile_size_m.is_finite() && t.tile_size_m > 0.0) {
            return bad(
                "tiling.tile_size_m",
                t.tile_size_m.to_string(),
                "must be a positive number of metres",
            );
        }
        if !(t.buffer_m.is_finite() && t.buffer_m >= 0.0 && t.buffer_m < t.tile_size_m / 2.0) {
            return bad(
                "tiling.buffer_m",
                t.buffer_m.to_string(),
                "must be at least 0 and below half of tiling.tile_size_m",
            );
        }
        let r = &self.register;
        let side = (r.basis_points as f64).sqrt().round() as usize;
        if r.basis_points == 0 || side * side != r.basis_points {
            return bad(
                "register.basis_points",
                r.basis_points.to_string(),
                "must be a square number (a grid), e.g. 36",
            );
        }
        if !(r.delta_reg_m2 > 0.0 && r.delta_reg_m2.is_finite()) {
            return bad(
                "register.delta_reg_m2",
                r.delta_reg_m2.to_string(),
                "must be a positive, finite number of square metres",
            );
        }
        if !(r.max_rigid_offset_m >= 0.0 && r.max_rigid_offset_m.is_finite()) {
            return bad(
                "register.max_rigid_offset_m",
                r.max_rigid_offset_m.to_string(),
                "must be at least 0 and finite",
            );
        }
        if !(r.lambda_reg >= 0.0 && r.lambda_reg.is_finite()) {
            return bad(
                "register.lambda_reg",
                r.lambda_reg.to_string(),
                "must be a finite number at least 0",
            );
        }
        if r.steps > MAX_REGISTER_STEPS {
            return bad(
                "register.steps",
                r.steps.to_string(),
                &format!("must be at most {MAX_REGISTER_STEPS} (Table I's runs use 1500)"),
            );
        }
        if !(r.learning_rate > 0.0 && r.learning_rate.is_finite()) {
            return bad(
                "register.learning_rate",
                r.learning_rate.to_string(),
                "must be positive",
            );
        }
        if r.point_budget < 16 {
            return bad(
                "register.point_budget",
                r.point_budget.to_string(),
                "must be at least 16",
            );
        }
        let c = &self.compare;
        if !(c.delta_cd_m > 0.0) {
            return bad(
                "compare.delta_cd_m",
                c.delta_cd_m.to_string(),
                "must be positive",
            );
        }
        if !(c.tau_cd_m > 0.0 && c.tau_cd_m <= c.delta_cd_m) {
            return bad(
                "compare.tau_cd_m",
                c.tau_cd_m.to_string(),
                "must be positive and at most compare.delta_cd_m",
            );
        }
        if !(c.normal_angle_deg > 0.0 && c.normal_angle_deg <= 90.0) {
            return bad(
                "compare.normal_angle_deg",
                c.normal_angle_deg.to_string(),
                "must be in (0, 90] degrees",
            );
        }
        if c.normal_k < 3 {
            return bad(
                "compare.normal_k",
                c.normal_k.to_string(),
                "must be at least 3 (a plane needs 3 points)",
            );
        }
        // The comparison's own checks of the rest of its section.
        if let Err(crate::compare::CompareError::Config { field, value, msg }) =
            crate::compare::check_config(c)
        {
            return bad(&format!("compare.{field}"), value, &msg);
        }
        if let Err(crate::eval::EvalError::Options { name, value, msg }) =
            crate::eval::EvalOptions::from_config(self).validate()
        {
            // (tau_cd_m is compare's, checked above.)
            return bad(&format!("eval.{name}"), value, msg);
        }
        if !self.tiling.origin_m.iter().all(|v| v.is_finite()) {
            return bad(
                "tiling.origin_m",
                format!("{:?}", self.tiling.origin_m),
                "must be two finite numbers of metres",
            );
        }
        if self.pipeline.threads > crate::pipeline::MAX_THREADS {
            return bad(
                "pipeline.threads",
                self.pipeline.threads.to_string(),
                &format!(
                    "must be 0 (every core) or at most {}",
                    crate::pipeline::MAX_THREADS
                ),
            );
        }
        if self.pipeline.memory_budget_bytes == 0 {
            return bad(
                "pipeline.memory_budget_bytes",
                "0".into(),
                "must be positive, e.g. 2147483648 (2 GiB)",
            );
        }
        if self.input.chunk_points == 0 {
            return bad("input.chunk_points", "0".into(), "must be positive");
        }
        if self.pipeline.channel_capacity == 0
            || self.pipeline.channel_capacity > MAX_CHANNEL_CAPACITY
        {
            return bad(
                "pipeline.channel_capacity",
                self.pipeline.channel_capacity.to_string(),
                &format!(
                    "must be in 1..={MAX_CHANNEL_CAPACITY} tiles (channels are bounded: each \
                     tile waiting in one holds its clouds in memory)"
                ),
            );
        }
        let ps = self.tiling.position_step;
        if !(ps == 0.0 || (ps > 0.0 && ps <= 1.0 && ps.log2().fract() == 0.0)) {
            return bad(
                "tiling.position_step",
                ps.to_string(),
                "must be 0 (automatic) or a power of two at most 1, e.g. 0.000244140625 (2^-12)",
            );
        }
        let r = self.pipeline.region_link_m;
        if !(r > 0.0 && r.is_finite()) {
            return bad(
                "pipeline.region_link_m",
                r.to_string(),
                "must be a positive number of metres",
            );
        }
        let e = &self.eval;
        if !(e.object_found_fraction > 0.0 && e.object_found_fraction <= 1.0) {
            return bad(
                "eval.object_found_fraction",
                e.object_found_fraction.to_string(),
                "must be in (0, 1]",
            );
        }
        if !self.input.crs.is_empty() {
            if let Err(err) = crate::crs::Crs::parse(&self.input.crs) {
                return bad(
                    "input.crs",
                    format!("{:?}", self.input.crs),
                    &err.to_string(),
                );
            }
        }
        Ok(())
    }

    /// The configuration as TOML with a comment line (unit and meaning) above every key.
    pub fn to_commented_toml(&self) -> String {
        let plain = toml::to_string(self).expect("config serialises");
        let mut out = String::from(
            "# citydiff configuration: every parameter with its unit.\n\
             # Defaults from Yew & Lee (ICRA 2021), Table I, where the paper gives one.\n\
             # Layers: these defaults < a file given with --config < command-line flags.\n",
        );
        let mut section = String::new();
        for line in plain.lines() {
            let trimmed = line.trim();
            if let Some(name) = trimmed.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
                section = name.to_string();
                out.push('\n');
                out.push_str(line);
                out.push('\n');
                continue;
            }
            if let Some((key, _)) = trimmed.split_once(" = ") {
                let full = format!("{section}.{key}");
                if let Some((_, doc)) = KEY_DOCS.iter().find(|(k, _)| *k == full) {
                    out.push_str("# ");
                    out.push_str(doc);
                    out.push('\n');
                }
            }
            if !trimmed.is_empty() {
                out.push_str(line);
                out.push('\n');
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_far_reach_counts_the_holes_the_far_grid_closes() {
        let c = CompareConfig::default();
        let base = c.fill_reach_m() + 40.0 + 2.0 * 3f64.sqrt();
        assert!((c.far_occluders_reach_m() - (base + 6.0)).abs() < 1e-9);
        // A gap under a voxel closes nothing and reaches no farther.
        let small = CompareConfig {
            fov_occlusion_far_gap_m: 1.5,
            ..c.clone()
        };
        assert_eq!(small.far_gap_m(), 0.0);
        assert!((small.far_occluders_reach_m() - base).abs() < 1e-9);
        // Without the far test there is nothing to read.
        let off = CompareConfig {
            fov_occlusion_far_reach_m: c.fov_occlusion_reach_m,
            ..c
        };
        assert_eq!(off.far_occluders_reach_m(), 0.0);
        // The default tiles hold it: twice the reach with registration's, and that plus the
        // buffer, within 150 m.
        let cfg = Config::default();
        let reach = cfg.neighbour_reach_m();
        assert!(2.0 * reach <= cfg.tiling.tile_size_m && reach + cfg.tiling.buffer_m <= 150.0);
    }

    #[test]
    fn tracks_and_camera_range_follow_the_checks_that_use_them() {
        let c = CompareConfig::default();
        assert!(c.needs_tracks() && c.facing_on());
        assert_eq!(c.camera_range_m(), 80.0);
        // The facing test alone still needs the tracks; neither test, none.
        let facing_only = CompareConfig {
            free_space_check: false,
            ..c.clone()
        };
        assert!(facing_only.needs_tracks());
        let neither = CompareConfig {
            fov_max_facing_deg: 180.0,
            ..facing_only
        };
        assert!(!neither.needs_tracks() && !neither.facing_on());
        // Without the gated fill the index reaches the changes' ranges only: the tall
        // range, and without it fov_range_m.
        let paper_fill = CompareConfig {
            repopulate_gated: false,
            ..c
        };
        assert_eq!(paper_fill.camera_range_m(), paper_fill.fov_tall_range_m);
        let no_tall = CompareConfig {
            fov_tall_range_m: 30.0,
            ..paper_fill
        };
        assert_eq!(no_tall.camera_range_m(), no_tall.fov_range_m);
    }

    #[test]
    fn default_toml_matches_dump() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml");
        let on_disk = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            on_disk,
            Config::default().to_commented_toml(),
            "config/default.toml is stale: regenerate it with `citydiff dump-config > config/default.toml`"
        );
        assert_eq!(Config::load(&path).unwrap(), Config::default());
    }

    #[test]
    fn config_doc_covers_every_key() {
        let dump = Config::default().to_commented_toml();
        let mut section = String::new();
        let mut prev = "";
        for line in dump.lines() {
            if let Some(s) = line.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
                section = s.into();
            } else if line.starts_with('#') {
                // a comment
            } else if let Some((key, _)) = line.split_once(" = ") {
                assert!(
                    prev.starts_with("# "),
                    "key {section}.{key} has no doc comment"
                );
            }
            prev = line;
        }
    }

    #[test]
    fn table_one_defaults() {
        let c = Config::default();
        assert_eq!(c.register.basis_points, 36);
        assert_eq!(c.register.delta_reg_m2, 10.0);
        assert_eq!(c.register.lambda_reg, 0.01);
        assert_eq!(c.register.learning_rate, 5e-4);
        assert_eq!(c.compare.tau_ss, 7);
        assert_eq!(c.compare.delta_cd_m, 10.0);
        assert_eq!(c.compare.mean_filter_k, 7);
        // Two of the README's exceptions to Table I (2.0 and 40 there).
        assert_eq!(c.compare.tau_cd_m, 1.75);
        assert_eq!(c.compare.normal_angle_deg, 60.0);
        assert_eq!(c.eval.range_m, 100.0);
        assert_eq!(c.eval.disc_radius_px, 20.0);
    }

    #[test]
    fn unknown_key_is_named() {
        let err = Config::from_toml_str("[compare]\ntau_cdd_m = 1.0\n", "x.toml").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("tau_cdd_m") && msg.contains("x.toml"), "{msg}");
        let err = Config::from_toml_str("[nope]\n", "x.toml").unwrap_err();
        assert!(err.to_string().contains("nope"));
    }

    #[test]
    fn optimizer_names_are_the_config_files() {
        for o in [
            Optimizer::Pointnet,
            Optimizer::Direct,
            Optimizer::Fast,
            Optimizer::None,
        ] {
            assert_eq!(serde_json::to_value(o).unwrap(), o.name());
        }
    }

    #[test]
    fn an_origin_takes_exactly_two_numbers() {
        for text in [
            "[tiling]\norigin_m = [1.0, 2.0, 3.0]\n",
            "[tiling]\norigin_m = [1.0]\n",
        ] {
            let err = Config::from_toml_str(text, "x.toml")
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("origin_m") && err.contains("two numbers"),
                "{err}"
            );
        }
        let cfg = Config::from_toml_str("[tiling]\norigin_m = [1.0, 2.0]\n", "x.toml").unwrap();
        assert_eq!(cfg.tiling.origin_m, [1.0, 2.0]);
    }

    #[test]
    fn invalid_values_are_named() {
        for (text, field) in [
            ("[tiling]\nbuffer_m = 80.0\n", "tiling.buffer_m"),
            ("[tiling]\norigin_m = [nan, 0.0]\n", "tiling.origin_m"),
            (
                "[pipeline]\nmemory_budget_bytes = 0\n",
                "pipeline.memory_budget_bytes",
            ),
            ("[eval]\nrange_m = -1.0\n", "eval.range_m"),
            ("[pipeline]\nthreads = 5000\n", "pipeline.threads"),
            // Values that would abort on an allocation or run for days.
            (
                "[pipeline]\nchannel_capacity = 100000000000\n",
                "pipeline.channel_capacity",
            ),
            ("[register]\nsteps = 99999999999999999\n", "register.steps"),
            ("[register]\nlambda_reg = inf\n", "register.lambda_reg"),
            ("[register]\ndelta_reg_m2 = inf\n", "register.delta_reg_m2"),
            ("[compare]\nnormal_k = 100000000\n", "compare.normal_k"),
            (
                "[compare]\nmean_filter_k = 100000000\n",
                "compare.mean_filter_k",
            ),
            ("[compare]\nground_cell_m = 1e-9\n", "compare.ground_cell_m"),
            (
                "[compare]\nfree_space_low_tau_m = nan\n",
                "compare.free_space_low_tau_m",
            ),
            (
                "[compare]\nfree_space_low_min_rays = 0\n",
                "compare.free_space_low_min_rays",
            ),
            (
                "[compare]\nground_cell_m = 0.05\nground_window_m = 50.0\n",
                "compare.ground_window_m",
            ),
            ("[eval]\ndisc_radius_px = nan\n", "eval.disc_radius_px"),
            (
                "[compare]\nfree_space_min_rays = 0\n",
                "compare.free_space_min_rays",
            ),
            ("[register]\nbasis_points = 35\n", "register.basis_points"),
            (
                "[register]\nmax_rigid_offset_m = -1.0\n",
                "register.max_rigid_offset_m",
            ),
            ("[compare]\ntau_cd_m = -1.0\n", "compare.tau_cd_m"),
            (
                "[compare]\nrepopulate_radius_m = -1.0\n",
                "compare.repopulate_radius_m",
            ),
            (
                "[compare]\nrepopulate_radius_m = nan\n",
                "compare.repopulate_radius_m",
            ),
            (
                "[compare]\nnormal_angle_deg = 120.0\n",
                "compare.normal_angle_deg",
            ),
            (
                "[compare]\nfov_occlusion_voxel_m = 0.0\n",
                "compare.fov_occlusion_voxel_m",
            ),
            (
                "[compare]\nfov_occlusion_reach_m = -1.0\n",
                "compare.fov_occlusion_reach_m",
            ),
            (
                "[compare]\nfov_occlusion_margin_m = nan\n",
                "compare.fov_occlusion_margin_m",
            ),
            (
                "[compare]\nfov_occlusion_far_reach_m = nan\n",
                "compare.fov_occlusion_far_reach_m",
            ),
            (
                "[compare]\nfov_occlusion_far_reach_m = inf\n",
                "compare.fov_occlusion_far_reach_m",
            ),
            (
                "[compare]\nfov_occlusion_far_gap_m = nan\n",
                "compare.fov_occlusion_far_gap_m",
            ),
            (
                "[compare]\nfov_occlusion_far_gap_m = -1.0\n",
                "compare.fov_occlusion_far_gap_m",
            ),
            (
                "[compare]\nfov_occlusion_far_gap_m = inf\n",
                "compare.fov_occlusion_far_gap_m",
            ),
            (
                "[compare]\nfov_max_incidence_deg = 95.0\n",
                "compare.fov_max_incidence_deg",
            ),
            (
                "[compare]\nground_max_tilt_deg = -10.0\n",
                "compare.ground_max_tilt_deg",
            ),
            (
                "[compare]\nground_max_tilt_deg = 1000.0\n",
                "compare.ground_max_tilt_deg",
            ),
            ("[compare]\nfov_min_views = 0\n", "compare.fov_min_views"),
            (
                "[compare]\nrepopulate_fov_range_m = 0.0\n",
                "compare.repopulate_fov_range_m",
            ),
            ("[compare]\nfov_range_m = nan\n", "compare.fov_range_m"),
            (
                "[compare]\nfov_vegetation_range_m = 0.0\n",
                "compare.fov_vegetation_range_m",
            ),
            (
                "[compare]\nrepopulate_crown_range_m = 0.0\n",
                "compare.repopulate_crown_range_m",
            ),
            (
                "[compare]\nrepopulate_crown_range_m = nan\n",
                "compare.repopulate_crown_range_m",
            ),
            (
                "[compare]\nfov_vegetation_range_m = nan\n",
                "compare.fov_vegetation_range_m",
            ),
            (
                "[compare]\nfov_tall_min_height_m = nan\n",
                "compare.fov_tall_min_height_m",
            ),
            (
                "[compare]\nfov_tall_range_m = 0.0\n",
                "compare.fov_tall_range_m",
            ),
            (
                "[compare]\nfov_tall_range_m = inf\n",
                "compare.fov_tall_range_m",
            ),
            (
                "[compare]\ntau_cd_vegetation_m = -1.0\n",
                "compare.tau_cd_vegetation_m",
            ),
            (
                "[compare]\ntau_cd_vegetation_m = inf\n",
                "compare.tau_cd_vegetation_m",
            ),
            (
                "[compare]\ntau_cd_vegetation_min_height_m = nan\n",
                "compare.tau_cd_vegetation_min_height_m",
            ),
            (
                "[compare]\nfov_max_facing_deg = 0.0\n",
                "compare.fov_max_facing_deg",
            ),
            (
                "[compare]\nfov_max_facing_deg = 181.0\n",
                "compare.fov_max_facing_deg",
            ),
            (
                "[compare]\nfree_space_reach_m = -2.0\n",
                "compare.free_space_reach_m",
            ),
            (
                "[compare]\nfree_space_margin_m = -1.0\n",
                "compare.free_space_margin_m",
            ),
            (
                "[compare]\nfree_space_keep_response_m = nan\n",
                "compare.free_space_keep_response_m",
            ),
            ("[input]\ncrs = \"EPSG:nonsense\"\n", "input.crs"),
        ] {
            let err = Config::from_toml_str(text, "t.toml")
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{text}: {err}");
        }
        let err = Config::from_toml_str("[compare]\ntau_ss = \"seven\"\n", "t.toml").unwrap_err();
        assert!(err.to_string().contains("tau_ss"), "{err}");
        let err = Config::from_toml_str("[compare]\nisolated_company = \"some\"\n", "t.toml")
            .unwrap_err();
        assert!(err.to_string().contains("isolated_company"), "{err}");
    }
}
