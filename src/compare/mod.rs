//! Change detection (paper section IV-B, issue 6): compares the before cloud with the
//! registered (warped) after cloud and labels the points that disappeared (before only) and
//! appeared (after only).
//!
//! Sits after registration in the data flow: its inputs are both epochs in the *before*
//! frame (the after cloud and the after cameras already moved by the warp, see
//! [`warp_views`]); its output, [`CompareResult`], is written as the public
//! `changes.ply` by [`CompareResult::to_change_set`] and [`crate::eval::write_changes_ply`].
//! The unit of work is one tile with its buffer (or a whole small city): every stage works on
//! positions relative to one local origin, in kd-trees ([`knn::LocalTree`]), with rayon
//! inside the stages; results do not depend on the thread count.
//!
//! The stages, each switchable in [`CompareConfig`] for ablations:
//!
//! 1. ground removal ([`ground`]): ground points take no part;
//! 2. PCA normals ([`normals`]) of the remaining points;
//! 3. dual thresholding: appeared points are searched among the *stable subset* of the after
//!    cloud (track length at least τ_ss; fixed or a percentile of the track lengths; for clouds
//!    without tracks, the points whose neighbour count within `stable_density_radius_m` is at
//!    least the `stable_density_quantile` of the cloud's counts) against the *full* before
//!    cloud, and disappeared points the other way round;
//! 4. the response C(x) = min(δ_cd, distance to the nearest normal-compatible point of the
//!    other cloud) ([`detect::ResponseSearch::at`]; when none of the `normal_candidates` nearest is
//!    compatible, `normal_gate_fallback` picks the nearest candidate's distance for SfM
//!    clouds, the farthest, the bound the search proves, for LiDAR; a mismatch raises the
//!    response at most `normal_gate_margin_m` (SfM, 1 m) above the nearest point's
//!    distance, `normal_gate_margin_lidar_m` (no bound) for LiDAR);
//! 5. the kNN mean filter, 6. the threshold τ_cd (beyond the paper, `tau_cd_vegetation_m`,
//!    4 m, for a vegetation-coloured point of an SfM cloud at least
//!    `tau_cd_vegetation_min_height_m` above the fitted ground: a crown, whose features SfM
//!    does not find twice) and isolated-point removal: a changed point
//!    needs `isolated_min_neighbors` (3) other changed points within `isolated_radius_m`
//!    (2 m), or, where the stable points are sparser than that, within
//!    `isolated_spacing_factor` (1) times the distance of its `isolated_min_neighbors`-th
//!    nearest stable point: a point is isolated when its changed neighbours are rarer than its
//!    neighbours are. A changed vehicle's stable subset holds tens of points within 2 m of each
//!    other, while SfM's outliers and the fringe of a response bump come in ones and twos; a
//!    sparsely seen vehicle, crane lattice or far facade has its few points metres apart,
//!    and a fixed 2 m would call every one of them isolated. The company is any non-ground
//!    point of the same cloud whose own (unfiltered) response exceeds τ_cd
//!    (`isolated_company = "all"`), not only a changed stable point (`"stable"`): an
//!    outlier is alone among all the points, a small changed object is not;
//! 7. the field-of-view check ([`visibility::seen_by`]) and, beyond the paper, the
//!    free-space check ([`visibility::free_space_hits`]): a change needs a ray of the other
//!    traversal through its place, unless nothing of that traversal lies within
//!    `free_space_keep_response_m`; then a camera of it must see the change from the front of
//!    its surface (the facing test, `fov_max_facing_deg`) and, where the change stands 1 m
//!    or more above that camera, along a line of sight that crosses no point of the other
//!    traversal from `fov_occlusion_reach_m` (11 m) to `fov_occlusion_far_reach_m` (40 m)
//!    before it, ground included, with the holes of up to `fov_occlusion_far_gap_m` (6 m)
//!    between its voxels closed (the occlusion test's near part, the last 11 m, looks
//!    through the non-ground points): an upper facade behind a tower's near face, or an SfM
//!    point left inside it, lies deeper than 11 m behind the surface the other drive saw,
//!    and with nothing of that drive near it the facing test alone kept it; a facade seen
//!    from afar is reconstructed in points metres apart, and a line through the gaps passed
//!    it; an SfM cloud's change of vegetation colour
//!    ([`visibility::is_vegetation_colour`]) needs its camera within
//!    `fov_vegetation_range_m` (40 m), and one of those with nothing of the other traversal
//!    near that stands `fov_tall_min_height_m` (35 m) above the ground may have its camera as
//!    far as `fov_tall_range_m` (80 m): a crane's jib is reconstructed from afar;
//! 8. repopulation: the full cloud's points within `repopulate_radius_m` of a kept point take
//!    its label (the paper's single pass, `repopulate_gated = false`), or by default a gated
//!    flood fill: from the kept points through the full non-ground points whose *own*
//!    response exceeds τ_cd and that a camera of the other traversal sees (the field-of-view
//!    check with occlusion, within `repopulate_fov_range_m`, or `repopulate_crown_range_m` for
//!    an SfM point of vegetation colour `tau_cd_vegetation_min_height_m` up, whose holes in an
//!    unchanged crown pass the response gate; no ray or facing test: they cost
//!    cranes and demolished facades, whose middles no ray crosses), in hops
//!    of `repopulate_radius_m`. 1.5 m is a few times the spacing of the full SfM cloud at
//!    street range, so the hops cross the holes the stable subset (about a third of the
//!    points at τ_ss = 7) leaves; the gate stops the fill at the unchanged surfaces an object
//!    touches, and the visibility test stops it at the edge of what the other traversal saw
//!    (without it, a seed at that edge floods the facades the other traversal never
//!    reconstructed). Ground points are not grown into unless `repopulate_ground` (the
//!    paper's literal reading) is set.
//!
//! Tiles: `core` masks say which points a tile owns; all points serve as context, only owned
//! points are labelled, and only the stable points whose labels can reach an owned point
//! (within [`CompareConfig::labels_reach_m`] of the owned points' box, the fill's reach) are
//! candidates: their filtered responses, and the ones their mean filter and isolated-point
//! test read, are computed as asked for ([`detect::Filtered`]), so a buffer's far side costs
//! its ground classification and trees only. For SfM clouds (a finite normal gate margin)
//! most points are decided without their exact response: the nearest point of the other
//! epoch bounds a response (at least its distance, at most that plus the margin), and a
//! point whose mean of upper bounds is at or below τ_cd is unchanged without the normals the
//! gate would compare (LiDAR's margin is unbounded: there the bounds settle only points
//! above τ_cd)
//! ([`detect::Filtered::with_bounds`]; [`Responses::All`] computes every response, for the
//! debug export). Most of those are settled in groups, without a search of their own: the
//! points of a small subtree whose mean filter can only reach points with upper bounds at
//! or below τ_cd ([`crate::knn::LocalTree::clear_in_group`]; whether an upper bound is, is
//! one search for any point near enough, [`detect::ResponseSearch::upper_at_most`]). A
//! tiled run equals the one-tile run for points farther than the buffer from the data's
//! edge when τ_ss is fixed (a percentile τ_ss, and the density threshold of clouds without
//! tracks, are computed per call, so a tiled run computes them once over the whole epoch
//! and passes them as [`Traversal::stable`]).
//!
//! ```no_run
//! use citydiff::compare::{compare_clouds, Traversal};
//! # let (before, after) = (citydiff::cloud::Cloud::default(), citydiff::cloud::Cloud::default());
//! let cfg = citydiff::config::CompareConfig::default();
//! let t = |cloud| Traversal {
//!     cloud,
//!     views: &[],
//!     tracks: None,
//!     core: None,
//!     far_occluders: None,
//!     stable: Default::default(),
//! };
//! let (b, a) = (t(&before), t(&after));
//! let result = compare_clouds(&b, &a, &cfg)?;
//! let changes = result.to_change_set(&before, &after);
//! # Ok::<(), citydiff::compare::CompareError>(())
//! ```

pub mod detect;
pub mod ground;
mod keybox;
pub use crate::knn;
pub mod normals;
pub mod visibility;

use std::sync::OnceLock;

use rayon::prelude::*;
use serde::Serialize;

use crate::camera::Camera;
use crate::cloud::{Aabb, Cloud};
use crate::config::{CompareConfig, GateFallback, IsolatedCompany, TauSsMode};
use crate::eval::{ChangeKind, ChangePoint, ChangeSet, Epoch};
use crate::sfm::Pose;

use detect::Reference;
use knn::LocalTree;
use normals::NormalCache;

/// Errors of the comparison.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CompareError {
    #[error("compare: {epoch} cloud is inconsistent: {msg}")]
    Input { epoch: &'static str, msg: String },
    #[error("compare: invalid parameter {field} = {value}: {msg}")]
    Config {
        field: &'static str,
        value: String,
        msg: String,
    },
}

/// One image of a traversal: its camera and pose, in the before frame.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub camera: Camera,
    pub pose: Pose,
}

/// One epoch as the comparison sees it.
#[derive(Debug, Clone, Copy)]
pub struct Traversal<'a> {
    /// The points, in the before frame (the after cloud warped).
    pub cloud: &'a Cloud,
    /// The images of the traversal, in the before frame; empty for inputs without cameras
    /// (the field-of-view and free-space checks are then skipped with a warning, unless
    /// [`EpochStable::has_views`] says the epoch has cameras elsewhere).
    pub views: &'a [View],
    /// Per point of `cloud`, the indices into `views` of the images that saw it (COLMAP
    /// tracks); `None` when unknown (the free-space check and the facing test are then
    /// skipped).
    pub tracks: Option<&'a Tracks>,
    /// Per point, whether this call owns (labels) it; `None` = owns every point.
    pub core: Option<&'a [bool]>,
    /// Points of the traversal beyond `cloud`, ground included, in its frame (the after
    /// epoch warped), that the far part of the occlusion test looks for as well as `cloud`'s
    /// own ([`CompareConfig::fov_occlusion_far_reach_m`]). For the labels not to depend on
    /// the tiling, the two must hold every point within
    /// [`CompareConfig::far_occluders_reach_m`] of the owned points; the pipeline reads
    /// those beyond the tile buffer from the neighbouring tiles. `None`: `cloud`'s only.
    pub far_occluders: Option<&'a [[f64; 3]]>,
    /// Thresholds of the stable subset fixed by the caller, taken over the whole epoch so
    /// that they do not depend on the tiling; the default takes them from this call's points.
    pub stable: EpochStable,
}

/// Per point, the views that saw it (a COLMAP track, as indices into a traversal's views,
/// sorted, without repeats), all in one flat list: a tile of a million points holds its
/// tracks in two vectors rather than a million.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    /// Where each point's views start in `views`; one more entry than points.
    starts: Vec<u64>,
    views: Vec<u32>,
}

impl Default for Tracks {
    fn default() -> Self {
        Tracks {
            starts: vec![0],
            views: Vec::new(),
        }
    }
}

impl Tracks {
    /// Empty, with room for `points` points and `views` views in all.
    pub fn with_capacity(points: usize, views: usize) -> Self {
        let mut starts = Vec::with_capacity(points + 1);
        starts.push(0);
        Tracks {
            starts,
            views: Vec::with_capacity(views),
        }
    }

    /// Appends the next point's track (sorted and deduplicated here).
    pub fn push(&mut self, views: impl IntoIterator<Item = u32>) {
        let at = self.views.len();
        self.views.extend(views);
        self.views[at..].sort_unstable();
        let mut w = at;
        for r in at..self.views.len() {
            if w == at || self.views[r] != self.views[w - 1] {
                self.views[w] = self.views[r];
                w += 1;
            }
        }
        self.views.truncate(w);
        self.starts.push(w as u64);
    }

    /// The tracks of a list of points, one list of views each.
    pub fn from_lists<I: IntoIterator<Item = u32>>(lists: impl IntoIterator<Item = I>) -> Self {
        let mut t = Tracks::default();
        for l in lists {
            t.push(l);
        }
        t
    }

    /// Points.
    pub fn len(&self) -> usize {
        self.starts.len() - 1
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The views that saw point `i`.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn of(&self, i: usize) -> &[u32] {
        &self.views[self.starts[i] as usize..self.starts[i + 1] as usize]
    }
}

/// What the tile pipeline decides over a whole epoch ([`crate::pipeline::epoch_stable`]):
/// the thresholds that make a point stable (dual thresholding), where its ground comes from,
/// whether it has cameras. `None`: from this call's points, which depends on the tile.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EpochStable {
    /// τ_ss for a cloud with track lengths (overrides `tau_ss_mode`).
    pub tau_ss: Option<u32>,
    /// For a cloud without track lengths, the neighbour count (within
    /// `stable_density_radius_m`) a point needs (see [`add_density_histogram`]).
    pub min_neighbors: Option<u32>,
    /// Whether the epoch's ground is its ASPRS ground class (`ground_from_class`, a
    /// classified epoch with class 2 in it); `None`: decided from the cloud at hand.
    pub ground_class: Option<bool>,
    /// Whether the epoch has cameras (a COLMAP model's images, a trajectory's views), near
    /// this call's points or not: where it has, a change of the other epoch that none of
    /// them sees fails the field-of-view check rather than skipping it. `None`: whether
    /// [`Traversal::views`] holds any.
    pub has_views: Option<bool>,
}

/// ASPRS class code of ground points.
pub const ASPRS_GROUND: u8 = 2;

/// Whether `cloud`'s ground is taken from its classification under `cfg`: it has one, and
/// ground (class 2) is in it.
pub fn has_ground_class(cloud: &Cloud, cfg: &CompareConfig) -> bool {
    cfg.ground_from_class
        && cloud
            .classification
            .as_ref()
            .is_some_and(|c| c.contains(&ASPRS_GROUND))
}

/// Points counted after each stage, for one epoch's changes: of the points the call owns
/// (a tile's core), so that tiles add up to the city.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageCounts {
    pub points: usize,
    pub ground: usize,
    pub stable: usize,
    pub tau_ss: Option<u32>,
    pub above_threshold: usize,
    pub after_isolated: usize,
    pub after_fov: usize,
    /// Candidates left after every visibility test: the free-space check and the facing test.
    pub after_free_space: usize,
    pub labelled: usize,
}

/// The result for one epoch.
#[derive(Debug, Clone, Default)]
pub struct EpochResult {
    /// Per point: the change (disappeared for before, appeared for after), `None` for
    /// unchanged or not owned.
    pub label: Vec<Option<ChangeKind>>,
    /// Per point: the filtered response, metres; NaN where not computed (not stable, a
    /// buffer point farther from the core than the labels' reach,
    /// [`CompareConfig::labels_reach_m`], or, with [`Responses::Decisive`], an unlabelled
    /// point whose bounds decided its stages: below τ_cd, or above it and on one side of
    /// `free_space_keep_response_m`), except that a point the gated fill labels carries its
    /// own response. Every labelled point has its response.
    pub response_m: Vec<f32>,
    /// Per point: classified as ground.
    pub ground: Vec<bool>,
    /// Per point: member of the stable subset.
    pub stable: Vec<bool>,
    /// Per point: the last stage a stable point passed, for debugging and ablations:
    /// 0 not stable or not compared (see `response_m`), 1 responded (at or below its
    /// threshold, τ_cd or a crown's; its response may have been settled by bounds, NaN in
    /// `response_m`), 2 above it, 3 not isolated (also a point under τ_cd but at
    /// `free_space_low_tau_m` or more, which skips 2), 4 in view, 5 kept by the free-space
    /// check and the facing test (when either runs).
    pub stage: Vec<u8>,
    pub counts: StageCounts,
}

/// The result of [`compare_clouds`].
#[derive(Debug, Clone, Default)]
pub struct CompareResult {
    pub before: EpochResult,
    pub after: EpochResult,
    /// Skipped checks and other notes for the report.
    pub warnings: Vec<String>,
}

impl CompareResult {
    /// The labelled points as the public change set (after points at their warped position).
    pub fn to_change_set(&self, before: &Cloud, after: &Cloud) -> ChangeSet {
        let mut set = ChangeSet::default();
        for (epoch, res, cloud) in [
            (Epoch::Before, &self.before, before),
            (Epoch::After, &self.after, after),
        ] {
            for (i, l) in res.label.iter().enumerate() {
                if let (Some(change), Some(&xyz), Some(&id)) =
                    (l, cloud.xyz.get(i), cloud.point_id.get(i))
                {
                    set.points.push(ChangePoint {
                        xyz,
                        epoch,
                        point_id: id,
                        change: *change,
                        response_m: res.response_m[i],
                        region: -1,
                    });
                }
            }
        }
        set
    }
}

/// The views moved by a warp: each camera centre c goes to `warp(c)`, orientation kept.
pub fn warp_views(views: &[View], warp: &dyn Fn([f64; 3]) -> [f64; 3]) -> Vec<View> {
    views
        .iter()
        .map(|v| {
            let c = v.pose.center();
            let w = warp(c);
            View {
                camera: v.camera.clone(),
                pose: v.pose.translated([w[0] - c[0], w[1] - c[1], w[2] - c[2]]),
            }
        })
        .collect()
}

/// Per-epoch preparation shared by both directions.
struct Prepared {
    ground: Vec<bool>,
    /// Non-ground indices (the comparison's points).
    kept: Vec<usize>,
    kept_xyz: Vec<[f64; 3]>,
    tree: LocalTree,
    /// Heights of `kept_xyz` above the fitted ground (NaN where unknown).
    height_m: Vec<f32>,
    /// Normals of `kept_xyz` (computed as they are read).
    normals: NormalCache,
    /// Indices into `kept` of the stable subset.
    stable: Vec<usize>,
    tau_ss: Option<u32>,
    /// The voxels of `kept_xyz`, for the other epoch's occlusion test (and of every point
    /// with [`Traversal::far_occluders`], for its far part).
    occupancy: Option<visibility::Occupancy>,
}

impl Prepared {
    /// This epoch as the other one's reference.
    fn reference(&self) -> Reference<'_> {
        Reference {
            xyz: &self.kept_xyz,
            tree: &self.tree,
            normals: &self.normals,
        }
    }

    /// The normal of kept point `j`.
    fn normal(&self, j: usize) -> [f32; 3] {
        self.normals.get(&self.kept_xyz, &self.tree, j)
    }
}

/// Which responses a comparison computes. The labels are the same either way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Responses {
    /// Those of the labelled points, and those a stage needed: a point whose bounds decided
    /// its stages gets none unless labelled (NaN in [`EpochResult::response_m`]).
    #[default]
    Decisive,
    /// The response of every stable point within the labels' reach (as the debug export
    /// gives them).
    All,
}

/// Compares `before` with `after` (both in the before frame). See the module doc.
pub fn compare_clouds(
    before: &Traversal<'_>,
    after: &Traversal<'_>,
    cfg: &CompareConfig,
) -> Result<CompareResult, CompareError> {
    compare_clouds_with(before, after, cfg, Responses::Decisive)
}

/// [`compare_clouds`], computing the `responses` asked for.
pub fn compare_clouds_with(
    before: &Traversal<'_>,
    after: &Traversal<'_>,
    cfg: &CompareConfig,
    responses: Responses,
) -> Result<CompareResult, CompareError> {
    check_config(cfg)?;
    check_input("before", before)?;
    check_input("after", after)?;
    let origin = local_origin(before.cloud)
        .or_else(|| local_origin(after.cloud))
        .unwrap_or([0.0; 3]);
    // The two epochs side by side: their tree builds and ground fits are partly sequential.
    let ((pb, mut warnings), (pa, wa)) = rayon::join(
        || prepare(before, cfg, origin, "before"),
        || prepare(after, cfg, origin, "after"),
    );
    warnings.extend(wa);
    // The two directions side by side too (each is partly sequential); they share the
    // epochs' lazily computed normals, which do not depend on who asks first.
    let run = |q, pq, r, pr, kind| {
        let mut w = Vec::new();
        let res = direction(q, pq, r, pr, cfg, origin, kind, responses, &mut w);
        (res, w)
    };
    let ((res_before, wb), (res_after, wa)) = rayon::join(
        || run(before, &pb, after, &pa, ChangeKind::Disappeared),
        || run(after, &pa, before, &pb, ChangeKind::Appeared),
    );
    warnings.extend(wb);
    warnings.extend(wa);
    Ok(CompareResult {
        before: res_before,
        after: res_after,
        warnings,
    })
}

/// Checks the comparison's parameters; [`crate::config::Config::validate`] runs it when a
/// configuration is loaded, so a bad value is refused before any tile is compared.
pub fn check_config(cfg: &CompareConfig) -> Result<(), CompareError> {
    let bad = |field: &'static str, value: String, msg: &str| {
        Err(CompareError::Config {
            field,
            value,
            msg: msg.into(),
        })
    };
    if !(cfg.delta_cd_m > 0.0 && cfg.delta_cd_m.is_finite()) {
        return bad("delta_cd_m", cfg.delta_cd_m.to_string(), "must be positive");
    }
    if !(cfg.tau_cd_m > 0.0) {
        return bad("tau_cd_m", cfg.tau_cd_m.to_string(), "must be positive");
    }
    if cfg.normal_k < 3 {
        return bad("normal_k", cfg.normal_k.to_string(), "must be at least 3");
    }
    if !(0.0..=100.0).contains(&cfg.tau_ss_percentile) {
        return bad(
            "tau_ss_percentile",
            cfg.tau_ss_percentile.to_string(),
            "must be in [0, 100]",
        );
    }
    if !(cfg.normal_max_variation > 0.0 && cfg.normal_max_variation <= 1.0) {
        return bad(
            "normal_max_variation",
            cfg.normal_max_variation.to_string(),
            "must be in (0, 1]",
        );
    }
    if !(0.0..=1.0).contains(&cfg.stable_density_quantile) {
        return bad(
            "stable_density_quantile",
            cfg.stable_density_quantile.to_string(),
            "must be in [0, 1]",
        );
    }
    for (field, v) in [
        ("ground_cell_m", cfg.ground_cell_m),
        ("free_space_voxel_m", cfg.free_space_voxel_m),
        ("fov_occlusion_voxel_m", cfg.fov_occlusion_voxel_m),
        ("isolated_radius_m", cfg.isolated_radius_m),
        ("repopulate_radius_m", cfg.repopulate_radius_m),
        ("stable_density_radius_m", cfg.stable_density_radius_m),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return bad(field, v.to_string(), "must be a positive number of metres");
        }
    }
    if !(cfg.isolated_spacing_factor >= 0.0 && cfg.isolated_spacing_factor.is_finite()) {
        return bad(
            "isolated_spacing_factor",
            cfg.isolated_spacing_factor.to_string(),
            "must be a finite number >= 0 (0: the fixed isolated_radius_m)",
        );
    }
    for (field, v) in [
        ("fov_range_m", cfg.fov_range_m),
        ("repopulate_fov_range_m", cfg.repopulate_fov_range_m),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return bad(
                field,
                v.to_string(),
                "must be a finite number of metres > 0",
            );
        }
    }
    if !(cfg.tau_cd_vegetation_m >= 0.0 && cfg.tau_cd_vegetation_m.is_finite()) {
        return bad(
            "tau_cd_vegetation_m",
            cfg.tau_cd_vegetation_m.to_string(),
            "must be a finite number of metres >= 0 (tau_cd_m or less: no test)",
        );
    }
    if !cfg.tau_cd_vegetation_min_height_m.is_finite() {
        return bad(
            "tau_cd_vegetation_min_height_m",
            cfg.tau_cd_vegetation_min_height_m.to_string(),
            "must be a finite number of metres",
        );
    }
    // The vegetation ranges: at least the range they shorten, or infinite, is no test.
    for (field, v, shortened) in [
        (
            "fov_vegetation_range_m",
            cfg.fov_vegetation_range_m,
            "fov_range_m",
        ),
        (
            "repopulate_crown_range_m",
            cfg.repopulate_crown_range_m,
            "repopulate_fov_range_m",
        ),
    ] {
        if !(v > 0.0) {
            return bad(
                field,
                v.to_string(),
                &format!("must be a number of metres > 0 ({shortened} or more, or inf: no test)"),
            );
        }
    }
    if !cfg.fov_tall_min_height_m.is_finite() {
        return bad(
            "fov_tall_min_height_m",
            cfg.fov_tall_min_height_m.to_string(),
            "must be a finite number of metres",
        );
    }
    if !(cfg.fov_tall_range_m > 0.0 && cfg.fov_tall_range_m.is_finite()) {
        return bad(
            "fov_tall_range_m",
            cfg.fov_tall_range_m.to_string(),
            "must be a finite number of metres > 0 (fov_range_m or less: no test)",
        );
    }
    for (field, v) in [
        ("fov_occlusion_reach_m", cfg.fov_occlusion_reach_m),
        ("fov_occlusion_far_reach_m", cfg.fov_occlusion_far_reach_m),
        ("fov_occlusion_far_gap_m", cfg.fov_occlusion_far_gap_m),
        ("fov_occlusion_margin_m", cfg.fov_occlusion_margin_m),
        ("free_space_margin_m", cfg.free_space_margin_m),
        ("free_space_reach_m", cfg.free_space_reach_m),
        ("free_space_keep_response_m", cfg.free_space_keep_response_m),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
            return bad(
                field,
                v.to_string(),
                "must be a finite number of metres >= 0",
            );
        }
    }
    if !(cfg.fov_max_incidence_deg > 0.0 && cfg.fov_max_incidence_deg <= 90.0) {
        return bad(
            "fov_max_incidence_deg",
            cfg.fov_max_incidence_deg.to_string(),
            "must be in (0, 90] degrees (90: no angle test)",
        );
    }
    if !(cfg.ground_max_tilt_deg > 0.0 && cfg.ground_max_tilt_deg <= 90.0) {
        return bad(
            "ground_max_tilt_deg",
            cfg.ground_max_tilt_deg.to_string(),
            "must be in (0, 90] degrees (90: no tilt test)",
        );
    }
    if !(cfg.fov_max_facing_deg > 0.0 && cfg.fov_max_facing_deg <= 180.0) {
        return bad(
            "fov_max_facing_deg",
            cfg.fov_max_facing_deg.to_string(),
            "must be in (0, 180] degrees (180: no test)",
        );
    }
    if !(cfg.free_space_low_tau_m >= 0.0 && cfg.free_space_low_tau_m.is_finite()) {
        return bad(
            "free_space_low_tau_m",
            cfg.free_space_low_tau_m.to_string(),
            "must be a finite number of metres >= 0 (tau_cd_m or more: no such change)",
        );
    }
    if cfg.free_space_low_min_rays == 0 {
        return bad(
            "free_space_low_min_rays",
            "0".to_string(),
            "must be at least 1 (free_space_low_tau_m = tau_cd_m turns the test off)",
        );
    }
    if cfg.free_space_min_rays == 0 {
        return bad(
            "free_space_min_rays",
            "0".into(),
            "must be at least 1 (free_space_check = false turns the check off)",
        );
    }
    if cfg.fov_min_views == 0 || cfg.fov_min_views > 1024 {
        return bad(
            "fov_min_views",
            cfg.fov_min_views.to_string(),
            "must be in 1..=1024",
        );
    }
    for (field, v) in [
        ("normal_gate_margin_m", cfg.normal_gate_margin_m),
        ("normal_gate_margin_lidar_m", cfg.normal_gate_margin_lidar_m),
    ] {
        if !(v >= 0.0) {
            return bad(
                field,
                v.to_string(),
                "must be 0 or more metres (delta_cd_m or more, or inf: no bound)",
            );
        }
    }
    if cfg.normal_candidates == 0 || cfg.normal_candidates > 1024 {
        return bad(
            "normal_candidates",
            cfg.normal_candidates.to_string(),
            "must be in 1..=1024",
        );
    }
    // Every point searches this many neighbours (more than a few dozen is no longer a local
    // plane or a local mean, and 10^8 would run for days).
    if cfg.normal_k > MAX_NEIGHBOURS_K {
        return bad(
            "normal_k",
            cfg.normal_k.to_string(),
            &format!("must be in 3..={MAX_NEIGHBOURS_K}"),
        );
    }
    if cfg.mean_filter_k > MAX_NEIGHBOURS_K {
        return bad(
            "mean_filter_k",
            cfg.mean_filter_k.to_string(),
            &format!("must be in 0..={MAX_NEIGHBOURS_K} (0: no filter)"),
        );
    }
    // The ground grid is a dense box of cells over a tile (a 180 m tile at 5 cm: 13M cells),
    // and its opening walks `ground_window_m / ground_cell_m` cells per cell and pass.
    if cfg.ground_cell_m < MIN_GROUND_CELL_M {
        return bad(
            "ground_cell_m",
            cfg.ground_cell_m.to_string(),
            &format!("must be at least {MIN_GROUND_CELL_M} m"),
        );
    }
    if !(cfg.ground_window_m >= 0.0
        && cfg.ground_window_m / cfg.ground_cell_m <= MAX_GROUND_WINDOW_CELLS)
    {
        return bad(
            "ground_window_m",
            cfg.ground_window_m.to_string(),
            &format!(
                "must be at least 0 and at most {MAX_GROUND_WINDOW_CELLS} cells of ground_cell_m ({} m)",
                MAX_GROUND_WINDOW_CELLS * cfg.ground_cell_m
            ),
        );
    }
    Ok(())
}

/// Most neighbours of a normal (`normal_k`) or of the mean filter (`mean_filter_k`).
pub const MAX_NEIGHBOURS_K: usize = 256;
/// Finest cell of the ground classifier's grid, metres.
pub const MIN_GROUND_CELL_M: f64 = 0.05;
/// Widest half-width of the ground opening, in cells.
pub const MAX_GROUND_WINDOW_CELLS: f64 = 200.0;

fn check_input(epoch: &'static str, t: &Traversal<'_>) -> Result<(), CompareError> {
    let bad = |msg: String| Err(CompareError::Input { epoch, msg });
    let n = t.cloud.len();
    if !t.cloud.is_consistent() {
        return bad("columns of different lengths".into());
    }
    if let Some(i) = t.cloud.first_non_finite() {
        return bad(format!("point {i} has a non-finite coordinate"));
    }
    if let Some(tr) = t.tracks {
        if tr.len() != n {
            return bad(format!("{} tracks for {n} points", tr.len()));
        }
        if let Some(i) = (0..n).find(|&i| tr.of(i).iter().any(|&v| v as usize >= t.views.len())) {
            return bad(format!(
                "track of point {i} names a view beyond the {} views",
                t.views.len()
            ));
        }
    }
    if let Some(c) = t.core {
        if c.len() != n {
            return bad(format!("core mask of {} entries for {n} points", c.len()));
        }
    }
    Ok(())
}

/// One epoch's side of the comparison, and the warnings it gives.
fn prepare(
    t: &Traversal<'_>,
    cfg: &CompareConfig,
    origin: [f64; 3],
    name: &str,
) -> (Prepared, Vec<String>) {
    let mut warnings = Vec::new();
    let NonGround {
        ground,
        kept,
        kept_xyz,
        tree,
        height_m,
        by_class,
    } = non_ground(t.cloud, cfg, origin, t.stable.ground_class);
    if by_class {
        warnings.push(format!(
            "{name}: ground from the input's classification (ASPRS class 2; compare.ground_from_class)"
        ));
    } else if cfg.ground_from_class && cfg.remove_ground {
        warnings.push(format!(
            "{name}: compare.ground_from_class is set, but the input has {}: ground by the geometric classifier",
            if t.cloud.classification.is_some() {
                "no ground point (ASPRS class 2) in its classification"
            } else {
                "no classification"
            }
        ));
    }
    let normals = NormalCache::new(kept.len(), cfg.normal_k, cfg.normal_max_variation);
    let (stable, tau_ss) = if !cfg.dual_threshold {
        ((0..kept.len()).collect(), None)
    } else if let Some(track) = &t.cloud.track_len {
        let tau = match (t.stable.tau_ss, cfg.tau_ss_mode) {
            (Some(tau), _) => tau,
            (None, TauSsMode::Fixed) => cfg.tau_ss,
            (None, TauSsMode::Percentile) => percentile_u32(track, cfg.tau_ss_percentile),
        };
        (
            (0..kept.len()).filter(|&j| track[kept[j]] >= tau).collect(),
            Some(tau),
        )
    } else {
        warnings.push(format!(
            "{name}: no track lengths; stable subset by local density (radius {} m, quantile {})",
            cfg.stable_density_radius_m, cfg.stable_density_quantile
        ));
        let counts = density_counts(&kept_xyz, &tree, cfg.stable_density_radius_m);
        let thr = t
            .stable
            .min_neighbors
            .unwrap_or_else(|| percentile_u32(&counts, 100.0 * cfg.stable_density_quantile));
        (
            (0..kept.len()).filter(|&j| counts[j] >= thr).collect(),
            None,
        )
    };
    if cfg.fov_check && cfg.fov_occlusion && !cfg.remove_ground {
        warnings.push(format!(
            "{name}: the occlusion test of the field-of-view check needs ground removal (the ground would block every low line of sight); skipped"
        ));
    }
    let occupancy = cfg.occlusion_on().then(|| {
        let near = visibility::Occupancy::new(
            &kept_xyz,
            cfg.fov_occlusion_voxel_m,
            cfg.fov_occlusion_margin_m,
            cfg.fov_occlusion_reach_m,
        );
        match cfg.far_occlusion_reach_m() {
            Some(far_m) => near.with_far(
                t.cloud.xyz.iter().chain(t.far_occluders.unwrap_or(&[])),
                far_m,
                cfg.far_gap_m(),
            ),
            None => near,
        }
    });
    let prepared = Prepared {
        ground,
        kept,
        kept_xyz,
        tree,
        height_m,
        normals,
        stable,
        tau_ss,
        occupancy,
    };
    (prepared, warnings)
}

/// A whole-number origin near the cloud (the floor of its bounds' minimum): positions minus it
/// are exact in f64 (both are multiples of the positions' ulp), so distances, and their ties,
/// do not depend on which tile computes them. `None` for an empty cloud.
fn local_origin(cloud: &Cloud) -> Option<[f64; 3]> {
    cloud
        .bounds()
        .map(|b| [b.min[0].floor(), b.min[1].floor(), b.min[2].floor()])
}

/// A cloud with its ground split off: the points the comparison works on.
struct NonGround {
    /// Per point of the cloud.
    ground: Vec<bool>,
    /// Indices of the non-ground points, their positions and a tree over them.
    kept: Vec<usize>,
    kept_xyz: Vec<[f64; 3]>,
    tree: LocalTree,
    /// Per kept point, its height above the fitted ground, metres (NaN where unknown or
    /// ground removal is off).
    height_m: Vec<f32>,
    /// Whether the ground is the cloud's ASPRS ground class.
    by_class: bool,
}

/// Ground removal (all points kept when it is off): the grid classifier, then the normal
/// refinement.
/// The points that take part: all but the ground. The ground is the classifier's
/// ([`ground`]), or, for an epoch whose ground comes from its classification (`ground_class`,
/// else [`has_ground_class`] of `cloud`), its class-2 points; the classifier's surface still
/// gives every point its height above the ground.
fn non_ground(
    cloud: &Cloud,
    cfg: &CompareConfig,
    origin: [f64; 3],
    ground_class: Option<bool>,
) -> NonGround {
    let xyz = &cloud.xyz[..];
    // The classes that give the ground, where they do.
    let classes = cloud.classification.as_deref().filter(|_| {
        cfg.remove_ground && ground_class.unwrap_or_else(|| has_ground_class(cloud, cfg))
    });
    let mut ground = vec![false; xyz.len()];
    let mut heights = Vec::new();
    // The normal refinement's tree over every point; the tree over the kept ones is cut from
    // it (or built, when there is none).
    let mut all_tree = None;
    if cfg.remove_ground {
        (ground, heights) = ground::classify_ground_heights(
            xyz,
            &ground::GroundParams {
                cell_m: cfg.ground_cell_m,
                window_m: cfg.ground_window_m,
                height_m: cfg.ground_height_m,
                max_slope: cfg.ground_max_slope(),
                slope_reach_m: 2.0 * cfg.ground_window_m,
            },
        );
        if let Some(class) = classes {
            ground = class.iter().map(|&c| c == ASPRS_GROUND).collect();
        } else if cfg.ground_max_tilt_deg < 90.0 {
            let tree = all_tree.insert(LocalTree::new(xyz, origin));
            ground::refine_by_normals(
                xyz,
                tree,
                &mut ground,
                cfg.normal_k,
                cfg.ground_max_tilt_deg,
            );
        }
    }
    let kept: Vec<usize> = (0..xyz.len()).filter(|&i| !ground[i]).collect();
    let kept_xyz: Vec<[f64; 3]> = kept.iter().map(|&i| xyz[i]).collect();
    let tree = match all_tree {
        Some(all) => all.subset(|i| !ground[i]),
        None => LocalTree::new(&kept_xyz, origin),
    };
    let height_m = kept
        .iter()
        .map(|&i| heights.get(i).copied().unwrap_or(f32::NAN))
        .collect();
    NonGround {
        ground,
        kept,
        kept_xyz,
        tree,
        height_m,
        by_class: classes.is_some(),
    }
}

/// The points of `cloud` that ground removal keeps (positions and ids only; all of them when
/// it is off): what registration matches for a cloud without track lengths (LiDAR), whose
/// dense ground, a plane sampled in the scanner's pattern (lines across the road), gives the
/// Chamfer loss nothing to align in x and y but that pattern, and outweighs the facades that
/// do.
pub fn without_ground(cloud: &Cloud, cfg: &CompareConfig) -> Cloud {
    let origin = local_origin(cloud).unwrap_or([0.0; 3]);
    let ng = non_ground(cloud, cfg, origin, None);
    let mut out = Cloud::default();
    for (&i, &p) in ng.kept.iter().zip(&ng.kept_xyz) {
        out.push_xyz(p, cloud.point_id[i]);
    }
    out
}

/// Per point of `xyz`, how many points of `tree` (over `xyz`, itself included) lie within
/// `radius_m`: the local density that stands in for track lengths.
fn density_counts(xyz: &[[f64; 3]], tree: &LocalTree, radius_m: f64) -> Vec<u32> {
    xyz.par_iter()
        .map(|&p| tree.count_within(p, radius_m).min(u32::MAX as usize) as u32)
        .collect()
}

/// The local densities (see `stable_density_radius_m`) of the non-ground points of `cloud`
/// that `core` marks, counted into `hist` (`hist[c]` = points with `c` neighbours): what
/// [`EpochStable::min_neighbors`] is taken from over a whole epoch, tile by tile. With
/// a buffer at least the ground window and the density radius, a point's count does not
/// depend on the tile it is counted in.
pub fn add_density_histogram(
    cloud: &Cloud,
    core: &[bool],
    cfg: &CompareConfig,
    ground_class: Option<bool>,
    hist: &mut Vec<u64>,
) {
    let Some(origin) = local_origin(cloud) else {
        return;
    };
    let NonGround {
        kept,
        kept_xyz,
        tree,
        ..
    } = non_ground(cloud, cfg, origin, ground_class);
    let core_kept: Vec<[f64; 3]> = kept
        .iter()
        .zip(&kept_xyz)
        .filter(|(&i, _)| core.get(i).copied().unwrap_or(true))
        .map(|(_, &p)| p)
        .collect();
    for c in density_counts(&core_kept, &tree, cfg.stable_density_radius_m) {
        add_to_histogram(hist, c);
    }
}

/// The `p`-th percentile (0-100, nearest rank) of `values`; 0 when empty.
pub fn percentile_u32(values: &[u32], p: f64) -> u32 {
    let mut hist: Vec<u64> = Vec::new();
    for &v in values {
        add_to_histogram(&mut hist, v);
    }
    histogram_percentile(&hist, p)
}

/// Counts `v` in `hist` (`hist[v]` = how many values equal `v`).
pub fn add_to_histogram(hist: &mut Vec<u64>, v: u32) {
    let v = v as usize;
    if v >= hist.len() {
        hist.resize(v + 1, 0);
    }
    hist[v] += 1;
}

/// The `p`-th percentile (0-100, nearest rank) of the values counted in `hist`; 0 when empty.
pub fn histogram_percentile(hist: &[u64], p: f64) -> u32 {
    let n: u64 = hist.iter().sum();
    if n == 0 {
        return 0;
    }
    let rank = ((p / 100.0) * n as f64).ceil().max(1.0) as u64;
    let mut acc = 0;
    for (v, &c) in hist.iter().enumerate() {
        acc += c;
        if acc >= rank {
            return v as u32;
        }
    }
    (hist.len() - 1) as u32
}

/// The normal gate for a query cloud with or without track lengths: SfM clouds (with them)
/// have noisy normals, LiDAR clouds (without) reliable ones, which sets the fallback
/// (`normal_gate_fallback = "auto"`) and how far a mismatch may raise a response.
fn gate_for(cfg: &CompareConfig, sfm: bool) -> detect::Gate {
    detect::Gate {
        angle_deg: cfg.normal_angle_deg,
        candidates: cfg.normal_candidates,
        fallback_nearest: match cfg.normal_gate_fallback {
            GateFallback::Auto => sfm,
            GateFallback::Nearest => true,
            GateFallback::Farthest => false,
        },
        margin_m: if sfm {
            cfg.normal_gate_margin_m
        } else {
            cfg.normal_gate_margin_lidar_m
        },
    }
}

/// One direction: the changes of `q` (query epoch) against `r` (reference epoch).
#[allow(clippy::too_many_arguments)]
fn direction(
    q: &Traversal<'_>,
    pq: &Prepared,
    r: &Traversal<'_>,
    pr: &Prepared,
    cfg: &CompareConfig,
    origin: [f64; 3],
    kind: ChangeKind,
    responses: Responses,
    warnings: &mut Vec<String>,
) -> EpochResult {
    let n = q.cloud.len();
    // The points this call labels, and how far from them a point can still change a label.
    let owned = Owned::new(q.cloud, q.core);
    let labels_reach_m = cfg.labels_reach_m();
    // Stable subset of the query epoch (indices into kept).
    let s_xyz: Vec<[f64; 3]> = pq.stable.iter().map(|&j| pq.kept_xyz[j]).collect();
    let reference = pr.reference();
    let search = detect::ResponseSearch::new(
        &reference,
        cfg.delta_cd_m,
        gate_for(cfg, q.cloud.track_len.is_some()),
    );
    let raw_of = |j: usize| search.at(s_xyz[j], cfg.normal_check.then(|| pq.normal(pq.stable[j])));
    let use_mean_filter = cfg.mean_filter && cfg.mean_filter_k > 0;
    // Cut from the kept points' tree (the stable points are a subset, in order): the mean
    // filter and the isolated-point test search it, and its leaf order orders the queries.
    let mut is_stable = vec![false; pq.kept_xyz.len()];
    for &j in &pq.stable {
        is_stable[j] = true;
    }
    let s_tree = pq.tree.subset(|j| is_stable[j]);
    // The filtered responses, computed as the stages below ask for them: a seed of the fill
    // (a candidate within the fill's reach of the core), its isolated-point test and its mean
    // filter need the stable points within a few metres of it, not the buffer's far side.
    let filtered = detect::Filtered::new(
        &s_xyz,
        &s_tree,
        use_mean_filter.then_some(cfg.mean_filter_k),
        &raw_of,
    );
    let bounds_of = StableBounds {
        search: &search,
        xyz: &s_xyz,
        gated: cfg.normal_check,
    };
    let filtered = match responses {
        Responses::Decisive => filtered.with_bounds(&bounds_of),
        Responses::All => filtered,
    };
    let above = |j: usize| filtered.above(j, cfg.tau_cd_m);
    // Asked in the tree's leaf order, and so is the isolated-point test: neighbouring queries
    // share their tree paths in the cache. The candidates are then put back in index order.
    let near: Vec<usize> = s_tree
        .leaf_order()
        .filter(|&j| owned.within(s_xyz[j], labels_reach_m))
        .collect();
    // Beyond the paper: an SfM crown's features are not repeatable (fine, moving texture), so
    // each drive reconstructs other parts of it and its holes give responses of a few metres;
    // a vegetation-coloured stable point of an SfM cloud at least
    // `tau_cd_vegetation_min_height_m` above the ground (a crown, not a green car or barrier)
    // needs a filtered response of `tau_cd_vegetation_m`. The rest of the stages (the
    // isolated-point company, the fill's gate) keep τ_cd.
    let crown = |j: usize| {
        let k = pq.stable[j];
        q.cloud.track_len.is_some()
            && pq.height_m[k] >= cfg.tau_cd_vegetation_min_height_m as f32
            && q.cloud
                .color
                .as_ref()
                .is_some_and(|c| visibility::is_vegetation_colour(c[pq.kept[k]]))
    };
    let changed = |j: usize| {
        above(j)
            && (cfg.tau_cd_vegetation_m <= cfg.tau_cd_m
                || !crown(j)
                || filtered.at_least(j, cfg.tau_cd_vegetation_m))
    };
    let flagged: Vec<usize> = near.par_iter().copied().filter(|&j| changed(j)).collect();
    // A kept point's own response: unfiltered, over the other epoch's full non-ground cloud,
    // NaN where its bounds put it at τ_cd or below. Computed the first time the isolated-point
    // test or the fill asks (once, whichever thread asks), for the few points near changes.
    let own_responses: Vec<OnceLock<f32>> =
        (0..pq.kept_xyz.len()).map(|_| OnceLock::new()).collect();
    let own_response = |j: usize| {
        *own_responses[j].get_or_init(|| {
            let p = pq.kept_xyz[j];
            if search.upper_at_most(p, cfg.normal_check, cfg.tau_cd_m) {
                f32::NAN
            } else {
                search.at(p, cfg.normal_check.then(|| pq.normal(j)))
            }
        })
    };
    let own_above = |j: usize| f64::from(own_response(j)) > cfg.tau_cd_m;
    let mut cand: Vec<usize> = if cfg.isolated_removal {
        let radius = detect::IsolatedRadius {
            min_m: cfg.isolated_radius_m,
            spacing_factor: cfg.isolated_spacing_factor,
            stable_tree: &s_tree,
        };
        match cfg.isolated_company {
            IsolatedCompany::Stable => flagged
                .into_par_iter()
                .filter(|&j| radius.has_company(s_xyz[j], above, cfg.isolated_min_neighbors))
                .collect(),
            IsolatedCompany::All => flagged
                .into_par_iter()
                .filter(|&j| {
                    let me = pq.stable[j];
                    radius.has_company_among(
                        s_xyz[j],
                        &pq.tree,
                        |k| k != me && own_above(k),
                        cfg.isolated_min_neighbors,
                    )
                })
                .collect(),
        }
    } else {
        flagged
    };
    cand.sort_unstable();
    let r_has_views = r.stable.has_views.unwrap_or(!r.views.is_empty());
    if cfg.fov_check && !r_has_views {
        warnings.push(format!(
            "{}: the other traversal has no cameras; field-of-view check skipped",
            kind_name(kind)
        ));
    }
    if cfg.facing_on() && (q.tracks.is_none() || q.views.is_empty()) && r_has_views {
        warnings.push(format!(
            "{}: no tracks for the changed points' own traversal (neither a COLMAP model nor LiDAR with a trajectory, or a store ingested without them: with compare.free_space_check off and fov_max_facing_deg = 180, or LiDAR by a citydiff before it matched returns to their sensors); facing test of the field-of-view check skipped",
            kind_name(kind)
        ));
    }
    // The other traversal's cameras, for every field-of-view check of this direction.
    let r_views = visibility::ViewIndex::new(r.views, origin).with_epoch_views(r_has_views);
    let rays: Option<visibility::RaySet<'_>> = match r.tracks {
        Some(tracks) if cfg.free_space_check && r_has_views => Some(visibility::RaySet {
            centres: r_views.centres(),
            points: &r.cloud.xyz,
            tracks,
        }),
        _ => {
            if cfg.free_space_check {
                warnings.push(format!(
                    "{}: no camera-to-point rays for the other traversal (it has no tracks: neither a COLMAP model nor LiDAR with a trajectory, or a store ingested with compare.free_space_check off and fov_max_facing_deg = 180, or LiDAR by a citydiff before it matched returns to their sensors); free-space check skipped",
                    kind_name(kind)
                ));
            }
            None
        }
    };
    let cand_kept: Vec<usize> = cand.iter().map(|&i| pq.stable[i]).collect();
    // Which candidates have nothing of the other epoch near (mostly decided by the bounds
    // their threshold test found; exact responses are computed only for the labelled).
    let cand_far: Vec<bool> = cand
        .par_iter()
        .map(|&j| filtered.at_least(j, cfg.free_space_keep_response_m))
        .collect();
    let (mut fov_seen, mut keep) = check_visibility(
        &cand_kept,
        q,
        pq,
        &r_views,
        pr,
        rays.as_ref(),
        Some(&cand_far),
        FovRanges::changes(cfg),
        cfg,
        origin,
    );
    // Beyond the paper: a point under τ_cd but above `free_space_low_tau_m` (a car parked
    // between others, whose points lie 1 to 2 m from its neighbours) is a change where the
    // other traversal saw through its place, by `free_space_low_min_rays` rays at least.
    if cfg.free_space_low_tau_m < cfg.tau_cd_m && rays.is_some() && cfg.fov_check {
        let low_tau_m = cfg.free_space_low_tau_m;
        let above_low = |j: usize| filtered.at_least(j, low_tau_m);
        let radius = detect::IsolatedRadius {
            min_m: cfg.isolated_radius_m,
            spacing_factor: cfg.isolated_spacing_factor,
            stable_tree: &s_tree,
        };
        let mut low: Vec<usize> = near
            .par_iter()
            .copied()
            .filter(|&j| !changed(j) && !crown(j) && above_low(j))
            .filter(|&j| {
                !cfg.isolated_removal
                    || radius.has_company(s_xyz[j], above_low, cfg.isolated_min_neighbors)
            })
            .collect();
        low.sort_unstable();
        let low_kept: Vec<usize> = low.iter().map(|&i| pq.stable[i]).collect();
        let low_cfg = CompareConfig {
            free_space_min_rays: cfg.free_space_low_min_rays,
            ..cfg.clone()
        };
        let (low_fov, low_keep) = check_visibility(
            &low_kept,
            q,
            pq,
            &r_views,
            pr,
            rays.as_ref(),
            Some(&vec![false; low.len()]),
            FovRanges::changes(cfg),
            &low_cfg,
            origin,
        );
        if let (Some(f), Some(lf)) = (fov_seen.as_mut(), low_fov) {
            f.extend(lf);
        }
        keep.extend(low_keep);
        cand.extend(low);
    }
    // Labels: the kept stable points, then repopulation from the full cloud.
    let mut label: Vec<Option<ChangeKind>> = vec![None; n];
    let mut response_m = vec![f32::NAN; n];
    let mut stage = vec![0u8; n];
    let seeds: Vec<usize> = (0..cand.len())
        .filter(|&i| keep[i])
        .map(|i| cand[i])
        .collect();
    for &sj in &seeds {
        label[pq.kept[pq.stable[sj]]] = Some(kind);
    }
    // The responses of the points asked about (within the labels' reach of the core), and
    // only those: which of the others a filter or an isolated-point test read depends on the
    // order a tree visits them in. A labelled one (a seed) has it computed; any other has
    // one where the stages computed it, that is where its bounds did not decide its
    // threshold or free-space tests (every point without bounds).
    for &j in &near {
        let i = pq.kept[pq.stable[j]];
        response_m[i] = if label[i].is_some() {
            filtered.get(j)
        } else {
            filtered.computed(j).unwrap_or(f32::NAN)
        };
        stage[i] = 1 + u8::from(changed(j));
    }
    for &j in &cand {
        stage[pq.kept[pq.stable[j]]] = 3;
    }
    if let Some(fov) = &fov_seen {
        for (&j, &s) in cand.iter().zip(fov) {
            if s {
                stage[pq.kept[pq.stable[j]]] = 4;
            }
        }
    }
    if cfg.free_space_check || cfg.facing_on() {
        for &j in &seeds {
            stage[pq.kept[pq.stable[j]]] = 5;
        }
    }
    if cfg.repopulate && cfg.repopulate_gated && !seeds.is_empty() {
        // A point the fill reaches must itself be far from the other epoch (its own response
        // over the full non-ground cloud, no filter) and, like the seeds, be in view of the
        // other traversal (the field-of-view check, farther: it touches a confirmed change), or
        // the fill runs from a seed at the edge of the other traversal's view into
        // the surfaces that traversal never saw. Both are computed only for reached points.
        // A crown point (vegetation colour, `tau_cd_vegetation_min_height_m` up) needs its
        // camera within `repopulate_crown_range_m`: the holes of an unchanged crown pass the
        // response gate, and SfM reconstructs no foliage from afar, so from one seed on a
        // tree the fill would run through the whole crown of a tree the other drive saw only
        // from a distance.
        let eligible = |idx: &[usize]| -> Vec<bool> {
            let far: Vec<usize> = idx
                .par_iter()
                .enumerate()
                .filter(|&(_, &j)| own_above(j))
                .map(|(k, _)| k)
                .collect();
            let far_kept: Vec<usize> = far.iter().map(|&k| idx[k]).collect();
            let (_, seen) = check_visibility(
                &far_kept,
                q,
                pq,
                &r_views,
                pr,
                None,
                None,
                FovRanges::fill(cfg),
                cfg,
                origin,
            );
            let mut ok = vec![false; idx.len()];
            for (&k, s) in far.iter().zip(seen) {
                ok[k] = s;
            }
            ok
        };
        let seed_kept: Vec<usize> = seeds.iter().map(|&sj| pq.stable[sj]).collect();
        // A point first reached at hop h matters only if the core is within the hops left.
        let useful = |j: usize, h: u32| {
            let left = cfg.repopulate_max_hops.saturating_sub(h);
            owned.within(pq.kept_xyz[j], f64::from(left) * cfg.repopulate_radius_m)
        };
        let on = detect::grow_gated(
            &pq.kept_xyz,
            &pq.tree,
            &seed_kept,
            &eligible,
            &useful,
            cfg.repopulate_radius_m,
            cfg.repopulate_max_hops,
        );
        let grown: Vec<usize> = (0..on.len())
            .filter(|&j| on[j] && label[pq.kept[j]].is_none())
            .collect();
        // Every grown point was asked about by the fill (seeds are labelled already); its
        // response is the one computed then.
        for &j in &grown {
            debug_assert!(own_responses[j].get().is_some_and(|c| !c.is_nan()));
            label[pq.kept[j]] = Some(kind);
            response_m[pq.kept[j]] = own_response(j);
        }
    } else if cfg.repopulate && !seeds.is_empty() {
        let seed_xyz: Vec<[f64; 3]> = seeds.iter().map(|&sj| s_xyz[sj]).collect();
        let pool: Vec<usize> = if cfg.repopulate_ground {
            (0..n).collect()
        } else {
            pq.kept.clone()
        };
        let pool_xyz: Vec<[f64; 3]> = pool.iter().map(|&i| q.cloud.xyz[i]).collect();
        let nearest = detect::repopulate(&pool_xyz, &seed_xyz, cfg.repopulate_radius_m, origin);
        for (&i, s) in pool.iter().zip(nearest) {
            if let Some(s) = s {
                if label[i].is_none() {
                    label[i] = Some(kind);
                    response_m[i] = filtered.get(seeds[s]);
                }
            }
        }
    }
    if let Some(core) = q.core {
        for (l, &c) in label.iter_mut().zip(core) {
            if !c {
                *l = None;
            }
        }
    }
    let mut stable = vec![false; n];
    for &j in &pq.stable {
        stable[pq.kept[j]] = true;
    }
    // The counts, of the owned points only (a tile's buffer belongs to its neighbours).
    let owned_cand = |pass: &dyn Fn(usize) -> bool| {
        (0..cand.len())
            .filter(|&c| owned.owns(pq.kept[pq.stable[cand[c]]]) && pass(c))
            .count()
    };
    let counts = StageCounts {
        points: (0..n).filter(|&i| owned.owns(i)).count(),
        ground: (0..n).filter(|&i| owned.owns(i) && pq.ground[i]).count(),
        stable: (0..n).filter(|&i| owned.owns(i) && stable[i]).count(),
        tau_ss: pq.tau_ss,
        above_threshold: (0..n).filter(|&i| owned.owns(i) && stage[i] >= 2).count(),
        after_isolated: owned_cand(&|_| true),
        after_fov: owned_cand(&|c| fov_seen.as_ref().is_none_or(|f| f[c])),
        after_free_space: owned_cand(&|c| keep[c]),
        labelled: label.iter().filter(|l| l.is_some()).count(),
    };
    EpochResult {
        label,
        response_m,
        ground: pq.ground.clone(),
        stable,
        stage,
        counts,
    }
}

/// The bounds of the stable points' responses, from the other epoch's nearest point.
struct StableBounds<'a> {
    search: &'a detect::ResponseSearch<'a>,
    xyz: &'a [[f64; 3]],
    gated: bool,
}

impl detect::RawBounds for StableBounds<'_> {
    fn bounds(&self, i: usize) -> (f32, f32) {
        self.search.bounds(self.xyz[i], self.gated)
    }

    fn upper_at_most(&self, i: usize, tau_m: f64, hint: &mut Option<usize>) -> bool {
        self.search
            .upper_at_most_from(self.xyz[i], self.gated, tau_m, hint)
    }
}

/// The points a call labels (its tile's core) and the box around them: a point farther from
/// the box than a stage's reach cannot change an owned label, so the stages skip it.
struct Owned<'a> {
    core: Option<&'a [bool]>,
    /// The bounds of the owned points (empty when it owns none).
    bounds: Aabb,
}

impl<'a> Owned<'a> {
    fn new(cloud: &Cloud, core: Option<&'a [bool]>) -> Self {
        let mut bounds = Aabb::empty();
        for (i, &p) in cloud.xyz.iter().enumerate() {
            if core.is_none_or(|c| c[i]) {
                bounds.extend(p);
            }
        }
        Owned { core, bounds }
    }

    /// Whether point `i` is owned.
    fn owns(&self, i: usize) -> bool {
        self.core.is_none_or(|c| c[i])
    }

    /// Whether `p` lies within `reach_m` of the owned points' box (always, when every point is
    /// owned; never, when none is). A millimetre of slack keeps rounding on the safe side.
    fn within(&self, p: [f64; 3], reach_m: f64) -> bool {
        let r = reach_m + 1e-3;
        self.core.is_none() || self.bounds.dist_sq(p) <= r * r
    }
}

/// The camera distances a field-of-view check counts, per kind of point (an SfM cloud's
/// colour and the height above the fitted ground decide the kind).
#[derive(Debug, Clone, Copy)]
struct FovRanges {
    /// For every point not named below.
    base_m: f64,
    /// For a point of vegetation colour (at least `vegetation_min_height_m` above the fitted
    /// ground, where given) (`base_m` or more: no such range).
    vegetation_m: f64,
    vegetation_min_height_m: Option<f32>,
    /// For an exempt (`far`) point at least `tall_min_height_m` above the fitted ground, not
    /// of vegetation colour (`base_m` or less: no such range).
    tall_m: f64,
    tall_min_height_m: f32,
}

impl FovRanges {
    /// The changes' check: `fov_range_m`, any vegetation-coloured point
    /// `fov_vegetation_range_m`, the tall ones `fov_tall_range_m`.
    fn changes(cfg: &CompareConfig) -> Self {
        FovRanges {
            base_m: cfg.fov_range_m,
            vegetation_m: cfg.fov_vegetation_range_m,
            vegetation_min_height_m: None,
            tall_m: cfg.fov_tall_range_m,
            tall_min_height_m: cfg.fov_tall_min_height_m as f32,
        }
    }

    /// The gated fill's check: `repopulate_fov_range_m`, a crown point (vegetation colour,
    /// `tau_cd_vegetation_min_height_m` up) `repopulate_crown_range_m`; no tall range.
    fn fill(cfg: &CompareConfig) -> Self {
        FovRanges {
            base_m: cfg.repopulate_fov_range_m,
            vegetation_m: cfg.repopulate_crown_range_m,
            vegetation_min_height_m: Some(cfg.tau_cd_vegetation_min_height_m as f32),
            tall_m: 0.0,
            tall_min_height_m: f32::INFINITY,
        }
    }
}

/// The visibility checks of the other traversal `r` (prepared as `pr`) for the points `kept`
/// (indices into `pq.kept_xyz` of the query traversal `q`): the field-of-view flags (`None`
/// when the check is off or impossible) and the final keep flags.
///
/// Where `far` says, per point, whether its response reaches `free_space_keep_response_m`
/// (nothing of `r` near), such a point must also be in view of a camera in front of its
/// surface (`fov_max_facing_deg`) whose line of sight passes the occlusion test's far part
/// (`fov_occlusion_far_reach_m`), and where `rays` are given, a point below that response
/// must have a ray of `r` through its place (the free-space check, which stands for both:
/// a ray through the place reached it).
#[allow(clippy::too_many_arguments)]
fn check_visibility(
    kept: &[usize],
    q: &Traversal<'_>,
    pq: &Prepared,
    r_views: &visibility::ViewIndex<'_>,
    pr: &Prepared,
    rays: Option<&visibility::RaySet<'_>>,
    far: Option<&[bool]>,
    ranges: FovRanges,
    cfg: &CompareConfig,
    origin: [f64; 3],
) -> (Option<Vec<bool>>, Vec<bool>) {
    let range_m = ranges.base_m;
    let points: Vec<[f64; 3]> = kept.iter().map(|&j| pq.kept_xyz[j]).collect();
    let mut keep = vec![true; points.len()];
    let mut fov = None;
    let view_check = cfg.fov_check && r_views.epoch_has_views();
    let test = visibility::ViewTest {
        range_m,
        max_incidence_deg: cfg.fov_max_incidence_deg,
        min_views: cfg.fov_min_views,
        max_facing_deg: cfg.fov_max_facing_deg,
    };
    let exempt = |i: usize| far.is_some_and(|f| f[i]);
    if view_check {
        let normals: Option<Vec<[f32; 3]>> = (cfg.fov_max_incidence_deg < 90.0)
            .then(|| kept.iter().map(|&j| pq.normal(j)).collect());
        // The facing test, for the exempt points only (zero: no test), in the same pass.
        let outward = match q.tracks {
            Some(tracks) if cfg.facing_on() && far.is_some() => {
                let exempt_at: Vec<usize> = (0..points.len()).filter(|&i| exempt(i)).collect();
                let exempt_kept: Vec<usize> = exempt_at.iter().map(|&i| kept[i]).collect();
                let mut outward = vec![[0.0f32; 3]; points.len()];
                let sides = outward_normals(&exempt_kept, q, tracks, pq, cfg.camera_range_m());
                for (&i, o) in exempt_at.iter().zip(sides) {
                    outward[i] = o;
                }
                Some(outward)
            }
            _ => None,
        };
        // Beyond the paper: SfM does not reconstruct foliage from afar (its fine, moving,
        // repetitive texture does not match), so a vegetation-coloured change of an SfM cloud
        // needs a camera of the other traversal within `fov_vegetation_range_m`: a whole
        // unchanged tree the other drive passed 45 m away has no point of that drive near it,
        // and a crown that drive saw from there has holes where it matched no feature.
        let vegetation_colour = match &q.cloud.color {
            Some(color) if q.cloud.track_len.is_some() && ranges.vegetation_m < range_m => {
                Some(color)
            }
            _ => None,
        };
        // Beyond the paper, the other way: a change with nothing of the other traversal near
        // it, high above the ground (a crane's jib, a roof line against the sky), is one SfM
        // reconstructs from afar, so the other traversal's cameras count to
        // `fov_tall_range_m`.
        let tall = far.filter(|_| ranges.tall_m > range_m);
        let per_point_m: Option<Vec<f64>> =
            (vegetation_colour.is_some() || tall.is_some()).then(|| {
                kept.iter()
                    .enumerate()
                    .map(|(i, &j)| {
                        if vegetation_colour.is_some_and(|c| {
                            ranges
                                .vegetation_min_height_m
                                .is_none_or(|h| pq.height_m[j] >= h)
                                && visibility::is_vegetation_colour(c[pq.kept[j]])
                        }) {
                            ranges.vegetation_m
                        } else if tall.is_some_and(|f| f[i])
                            && pq.height_m[j] >= ranges.tall_min_height_m
                        {
                            ranges.tall_m
                        } else {
                            range_m
                        }
                    })
                    .collect()
            });
        let seen = visibility::seen_by(
            &points,
            normals.as_deref(),
            outward.as_deref(),
            r_views,
            &test,
            pr.occupancy.as_ref().map(|grid| visibility::Occlusion {
                grid,
                far_tested: far,
            }),
            per_point_m.as_deref(),
        );
        keep = seen.iter().map(|s| s.front).collect();
        fov = Some(seen.iter().map(|s| s.any).collect());
    }
    if let (Some(rays), Some(_)) = (rays, far) {
        let live: Vec<usize> = (0..points.len())
            .filter(|&i| keep[i] && !exempt(i))
            .collect();
        let live_xyz: Vec<[f64; 3]> = live.iter().map(|&i| points[i]).collect();
        let hits = visibility::free_space_hits(
            &live_xyz,
            rays,
            &visibility::FreeSpaceParams {
                voxel_m: cfg.free_space_voxel_m,
                margin_m: cfg.free_space_margin_m,
                max_range_m: cfg.fov_range_m,
                reach_m: cfg.free_space_reach_m,
            },
            origin,
        );
        for (&i, h) in live.iter().zip(hits) {
            keep[i] = h >= cfg.free_space_min_rays;
        }
    }
    (fov, keep)
}

/// The normals of the points `kept` (indices into `pq.kept_xyz`) of the query traversal `q`,
/// each turned towards the cameras of its own track within `max_dist_m` (the side of the
/// surface they saw); zero where the normal is degenerate or the track says nothing (no
/// views, or cameras on both sides in balance).
fn outward_normals(
    kept: &[usize],
    q: &Traversal<'_>,
    tracks: &Tracks,
    pq: &Prepared,
    max_dist_m: f64,
) -> Vec<[f32; 3]> {
    kept.iter()
        .map(|&j| {
            let n = pq.normal(j);
            if n == [0.0; 3] {
                return n;
            }
            let p = pq.kept_xyz[j];
            // Only the track's cameras within `max_dist_m`: every tile whose box holds the
            // point lists those (the store indexes cameras to `camera_range_m`), so the side
            // does not depend on the tile.
            let side: f64 = tracks
                .of(pq.kept[j])
                .iter()
                .filter_map(|&v| q.views.get(v as usize))
                .map(|v| {
                    let d = knn::sub(v.pose.center(), p);
                    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    let dot =
                        d[0] * f64::from(n[0]) + d[1] * f64::from(n[1]) + d[2] * f64::from(n[2]);
                    if len > 0.0 && len <= max_dist_m {
                        dot / len
                    } else {
                        0.0
                    }
                })
                .sum();
            if side > 0.0 {
                n
            } else if side < 0.0 {
                [-n[0], -n[1], -n[2]]
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

fn kind_name(k: ChangeKind) -> &'static str {
    match k {
        ChangeKind::Disappeared => "disappeared",
        ChangeKind::Appeared => "appeared",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sfm_and_lidar_clouds_get_their_own_gate() {
        let cfg = CompareConfig {
            normal_gate_margin_m: 0.5,
            normal_gate_margin_lidar_m: 7.0,
            ..CompareConfig::default()
        };
        let (sfm, lidar) = (gate_for(&cfg, true), gate_for(&cfg, false));
        assert_eq!((sfm.margin_m, sfm.fallback_nearest), (0.5, true));
        assert_eq!((lidar.margin_m, lidar.fallback_nearest), (7.0, false));
        let forced = CompareConfig {
            normal_gate_fallback: GateFallback::Farthest,
            ..cfg.clone()
        };
        assert!(!gate_for(&forced, true).fallback_nearest);
        // The defaults: 1 m for SfM, no bound for LiDAR.
        let d = CompareConfig::default();
        assert_eq!(gate_for(&d, true).margin_m, 1.0);
        assert!(gate_for(&d, false).margin_m >= d.delta_cd_m);
    }

    #[test]
    fn tracks_are_sorted_sets_in_one_list() {
        let t = Tracks::from_lists([vec![5u32, 2, 5, 9], vec![], vec![3, 3]]);
        assert_eq!(t.len(), 3);
        assert_eq!(t.of(0), &[2, 5, 9]);
        assert!(t.of(1).is_empty());
        assert_eq!(t.of(2), &[3]);
        assert!(Tracks::default().is_empty());
    }

    /// Two walls that appeared 9 m from anything of the before epoch (so no ray has to
    /// confirm them), 16 m apart (beyond the fill's reach): the after drive saw the first from
    /// the south and the second from the north. Before cameras north of both walls stand in
    /// front of the second and behind the first, which is dropped (they would look through
    /// the building it belongs to); cameras south of both, the other way round; with the
    /// facing test off both walls are kept.
    /// Two walls that appeared 9 m and more from anything of the before epoch (so no ray has
    /// to confirm them): the first (x 10..18) seen by after views 0, 1 from the south, the
    /// second (x 36..44) by views 2, 3 from the north (or 4, 5 from the south); both on a
    /// street strip (y 0..3) and before a wall (y = 25) that both epochs have.
    struct Walls {
        before: Cloud,
        after: Cloud,
        views_a: Vec<View>,
        tracks_a: Tracks,
        tracks_b: Tracks,
        /// The common points, then each wall's.
        common_n: usize,
        wall_n: usize,
    }

    /// An SfM-like cloud of `pts` (ids in order), every point with track length `track` and
    /// the colour `colour` gives it.
    fn sfm_cloud(pts: &[[f64; 3]], track: u32, colour: &dyn Fn(usize) -> [u8; 3]) -> Cloud {
        use crate::cloud::Schema;
        let mut c = Cloud::with_schema(
            &Schema {
                track_len: true,
                color: true,
                ..Schema::default()
            },
            pts.len(),
        );
        for (i, &p) in pts.iter().enumerate() {
            c.push_xyz(p, i as u64);
            c.track_len.as_mut().unwrap().push(track);
            c.color.as_mut().unwrap().push(colour(i));
        }
        c
    }

    /// A pinhole camera at `c` looking north (+y) or south, image y down.
    fn street_view(c: [f64; 3], north: bool) -> View {
        use crate::camera::CameraModel;
        use nalgebra::{Matrix3, Rotation3};
        let camera = Camera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 640,
            height: 480,
            params: vec![500.0, 500.0, 320.0, 240.0],
        };
        let s = if north { 1.0 } else { -1.0 };
        let r = Rotation3::from_matrix_unchecked(Matrix3::new(
            s, 0.0, 0.0, 0.0, 0.0, s, 0.0, -1.0, 0.0,
        ));
        View {
            camera,
            pose: Pose::from_center_and_rotation(c, r),
        }
    }

    impl Walls {
        /// The scene, the walls coloured `colours` (the rest grey), the second seen from the
        /// south if `second_from_south`.
        fn new(colours: [[u8; 3]; 2], second_from_south: bool) -> Self {
            let mut common = Vec::new();
            for i in 0..100 {
                for j in 0..7 {
                    common.push([i as f64 * 0.5, j as f64 * 0.5, 15.0]);
                }
                for k in 0..12 {
                    common.push([i as f64 * 0.5, 25.0, 15.0 + k as f64 * 0.5]);
                }
            }
            let cloud =
                |pts: &[[f64; 3]], colour: &dyn Fn(usize) -> [u8; 3]| sfm_cloud(pts, 2, colour);
            let grey = [128, 128, 128];
            let before = cloud(&common, &|_| grey);
            let views_a = vec![
                street_view([13.0, 2.0, 16.5], true),
                street_view([17.0, 2.0, 16.5], true),
                street_view([38.0, 22.0, 16.5], false),
                street_view([42.0, 22.0, 16.5], false),
                street_view([38.0, 2.0, 16.5], true),
                street_view([42.0, 2.0, 16.5], true),
            ];
            let mut after_pts = common.clone();
            let mut lists = vec![vec![0u32, 1]; common.len()];
            let common_n = after_pts.len();
            let second = if second_from_south { [4u32, 5] } else { [2, 3] };
            for (x0, seen_by) in [(10.0, [0u32, 1]), (36.0, second)] {
                for i in 0..33 {
                    for k in 0..21 {
                        after_pts.push([x0 + i as f64 * 0.25, 12.0, 15.0 + k as f64 * 0.25]);
                        lists.push(seen_by.to_vec());
                    }
                }
            }
            let wall_n = 33 * 21;
            let after = cloud(&after_pts, &|i| {
                if i < common_n {
                    grey
                } else {
                    colours[(i - common_n) / wall_n]
                }
            });
            Walls {
                tracks_b: Tracks::from_lists((0..before.len()).map(|_| vec![0u32])),
                tracks_a: Tracks::from_lists(lists),
                before,
                after,
                views_a,
                common_n,
                wall_n,
            }
        }

        /// Appeared points of the first and of the second wall, the before epoch seen by
        /// `views_b`.
        fn appeared(&self, views_b: &[View], cfg: &CompareConfig) -> (usize, usize) {
            let flags = self.appeared_flags(views_b, cfg);
            let n = self.wall_n;
            let count = |w: &[bool]| w.iter().filter(|&&f| f).count();
            (count(&flags[..n]), count(&flags[n..]))
        }

        /// Whether each point of the two walls (the first's, then the second's, each in
        /// columns of 21 rows from the ground up) appeared.
        fn appeared_flags(&self, views_b: &[View], cfg: &CompareConfig) -> Vec<bool> {
            let b = Traversal {
                far_occluders: None,
                cloud: &self.before,
                views: views_b,
                tracks: Some(&self.tracks_b),
                core: None,
                stable: EpochStable::default(),
            };
            let a = Traversal {
                far_occluders: None,
                cloud: &self.after,
                views: &self.views_a,
                tracks: Some(&self.tracks_a),
                core: None,
                stable: EpochStable::default(),
            };
            let res = compare_clouds(&b, &a, cfg).unwrap();
            let n0 = self.common_n;
            assert!(res.after.label[..n0].iter().all(|l| l.is_none()));
            res.after.label[n0..]
                .iter()
                .map(|l| *l == Some(ChangeKind::Appeared))
                .collect()
        }
    }

    #[test]
    fn facing_test_needs_a_camera_in_front_of_a_far_change() {
        let walls = Walls::new([[128, 128, 128]; 2], false);
        let cfg = CompareConfig::default();
        let most = walls.wall_n * 8 / 10;
        let from_north = [
            street_view([15.0, 22.0, 16.5], false),
            street_view([40.0, 22.0, 16.5], false),
        ];
        let from_south = [
            street_view([15.0, 0.0, 16.5], true),
            street_view([40.0, 0.0, 16.5], true),
        ];
        let (first, second) = walls.appeared(&from_north, &cfg);
        assert!(first == 0 && second > most, "{first} {second}");
        let (first, second) = walls.appeared(&from_south, &cfg);
        assert!(first > most && second == 0, "{first} {second}");
        let off = CompareConfig {
            fov_max_facing_deg: 180.0,
            ..cfg
        };
        let (first, second) = walls.appeared(&from_north, &off);
        assert!(first > most && second > most, "{first} {second}");
    }

    /// A change counts a camera of the other drive within `fov_range_m`, or within
    /// `fov_vegetation_range_m` where its colour is vegetation's (here changes no ray has to
    /// confirm).
    #[test]
    fn far_vegetation_changes_need_a_near_camera() {
        // The first wall green (foliage's colour), the second grey; both seen from the
        // south, where their faces are.
        let walls = Walls::new([[70, 125, 50], [128, 128, 128]], true);
        let cfg = CompareConfig::default();
        let most = walls.wall_n * 8 / 10;
        let at = |y: f64| {
            [
                street_view([14.0, y, 16.5], true),
                street_view([40.0, y, 16.5], true),
            ]
        };
        // 12 m away: both.
        let (first, second) = walls.appeared(&at(0.0), &cfg);
        assert!(first > most && second > most, "{first} {second}");
        // 45 m away (within fov_range_m, beyond fov_vegetation_range_m): the grey wall only.
        assert!(cfg.fov_vegetation_range_m < 45.0 && cfg.fov_range_m > 45.0);
        let (first, second) = walls.appeared(&at(-33.0), &cfg);
        assert!(first == 0 && second > most, "{first} {second}");
        // Without the test, both again; and a cloud without colour is not tested.
        let off = CompareConfig {
            fov_vegetation_range_m: f64::INFINITY,
            ..cfg
        };
        let (first, second) = walls.appeared(&at(-33.0), &off);
        assert!(first > most && second > most, "{first} {second}");
        let mut colourless = walls;
        colourless.after.color = None;
        let (first, second) = colourless.appeared(&at(-33.0), &cfg);
        assert!(first > most && second > most, "{first} {second}");
    }

    /// A change no ray has to confirm counts a camera of the other drive up to
    /// `fov_tall_range_m` where it stands `fov_tall_min_height_m` or more above the ground,
    /// unless its colour is vegetation's.
    #[test]
    fn tall_changes_count_far_cameras() {
        // The first wall green, the second grey, both faces to the south, 0 to 5 m above the
        // ground; the before drive 57 m south of them (beyond fov_range_m, within the tall
        // range).
        let walls = Walls::new([[70, 125, 50], [128, 128, 128]], true);
        let most = walls.wall_n * 8 / 10;
        let far = [
            street_view([14.0, -45.0, 16.5], true),
            street_view([40.0, -45.0, 16.5], true),
        ];
        let cfg = CompareConfig::default();
        assert!(cfg.fov_range_m < 57.0 && cfg.fov_tall_range_m > 58.0);
        // By default the walls are too low for the tall range.
        assert!(cfg.fov_tall_min_height_m > 6.0);
        assert_eq!(walls.appeared(&far, &cfg), (0, 0));
        // Counted as tall from the ground up: the grey wall is in view, the green one keeps
        // the vegetation range.
        let low = CompareConfig {
            fov_tall_min_height_m: 0.0,
            ..cfg.clone()
        };
        let (first, second) = walls.appeared(&far, &low);
        assert!(first == 0 && second > most, "{first} {second}");
        // A tall range no farther than fov_range_m is no test.
        let off = CompareConfig {
            fov_tall_range_m: cfg.fov_range_m,
            ..low
        };
        assert_eq!(walls.appeared(&far, &off), (0, 0));
    }

    /// The gated fill counts a camera of the other drive up to `repopulate_crown_range_m` for
    /// a point of vegetation colour `tau_cd_vegetation_min_height_m` or more above the ground
    /// (a crown), and up to `repopulate_fov_range_m` for any other.
    #[test]
    fn the_fill_keeps_crowns_to_the_crown_range() {
        // The first wall green but for grey strips of its first and last 4 of 33 columns
        // (x 10..11, 17..18). The before drive, 52.5 m south (within fov_range_m, beyond the
        // vegetation and crown ranges), sees them; the fill grows from the first strip. The
        // last strip's track lengths are under τ_ss, so only the fill can label it.
        let green = [70u8, 125, 50];
        let mut walls = Walls::new([green, [128, 128, 128]], true);
        let rows = 21;
        let last = 29 * rows..33 * rows;
        for p in (0..4 * rows).chain(last.clone()) {
            walls.after.color.as_mut().unwrap()[walls.common_n + p] = [128, 128, 128];
        }
        for p in last {
            walls.after.track_len.as_mut().unwrap()[walls.common_n + p] = 1;
        }
        let far = [
            street_view([14.0, -40.5, 16.5], true),
            street_view([40.0, -40.5, 16.5], true),
        ];
        let cfg = CompareConfig::default();
        assert!(cfg.fov_range_m > 53.0 && cfg.repopulate_fov_range_m > 53.0);
        assert!(cfg.repopulate_crown_range_m < 52.5 && cfg.fov_vegetation_range_m < 52.5);
        // Rows 0.25 m apart from the wall's foot (z 15, the ground's height): rows 10 and up
        // are 2.5 m or more above it.
        let high_row = (cfg.tau_cd_vegetation_min_height_m / 0.25).ceil() as usize;
        assert!((1..rows - 1).contains(&high_row));
        // Flagged points of the first strip, and of the green below and above the crown
        // height; and of the last strip above it.
        let split = |flags: &[bool]| {
            let (mut strip, mut low, mut high, mut grey_high) = (0, 0, 0, 0);
            for (p, &f) in flags[..walls.wall_n].iter().enumerate() {
                let (column, row) = (p / rows, p % rows);
                if !f {
                    continue;
                }
                if column < 4 {
                    strip += 1;
                } else if column >= 29 {
                    grey_high += usize::from(row >= high_row);
                } else if row < high_row {
                    low += 1;
                } else {
                    high += 1;
                }
            }
            (strip, low, high, grey_high)
        };
        let low_n = 25 * high_row;
        let high_n = 25 * (rows - high_row);
        let grey_high_n = 4 * (rows - high_row);
        // The first strip, and the green below the crown height (a hedge, a green car), are
        // grown; the green above it is not, while the grey above it (not vegetation) is.
        let (strip, low, high, grey_high) = split(&walls.appeared_flags(&far, &cfg));
        assert!(strip > 4 * rows * 8 / 10, "{strip}");
        assert!(low > low_n * 8 / 10, "{low} of {low_n}");
        assert_eq!(high, 0);
        assert!(
            grey_high > grey_high_n * 8 / 10,
            "{grey_high} of {grey_high_n}"
        );
        // A crown range of repopulate_fov_range_m or more is no test: the whole wall.
        let off = CompareConfig {
            repopulate_crown_range_m: f64::INFINITY,
            ..cfg.clone()
        };
        let (strip, low, high, _) = split(&walls.appeared_flags(&far, &off));
        assert!(strip > 4 * rows * 8 / 10, "{strip}");
        assert!(
            low > low_n * 8 / 10 && high > high_n * 8 / 10,
            "{low} {high} of {high_n}"
        );
        // Within the crown range (the drive 42.5 m south, beyond the vegetation range, so
        // the green is grown, not seeded): the whole wall too.
        assert!(cfg.fov_vegetation_range_m < 42.5 && cfg.repopulate_crown_range_m > 43.0);
        let near = [
            street_view([14.0, -30.5, 16.5], true),
            street_view([40.0, -30.5, 16.5], true),
        ];
        let (_, low, high, _) = split(&walls.appeared_flags(&near, &cfg));
        assert!(
            low > low_n * 8 / 10 && high > high_n * 8 / 10,
            "{low} {high} of {high_n}"
        );
    }

    /// Ground (x 0..50, y 0..20, z 15) and a backdrop wall at y = 14.6, both epochs' points.
    fn ground_and_backdrop() -> Vec<[f64; 3]> {
        let mut common = Vec::new();
        for i in 0..100 {
            for j in 0..40 {
                common.push([i as f64 * 0.5, j as f64 * 0.5, 15.0]);
            }
            for k in 0..36 {
                common.push([i as f64 * 0.5, 14.6, 15.25 + k as f64 * 0.25]);
            }
        }
        common
    }

    /// Four views from the street at y = 2, looking north at [`ground_and_backdrop`].
    fn four_street_views() -> Vec<View> {
        [6.0, 18.0, 30.0, 42.0]
            .iter()
            .map(|&x| street_view([x, 2.0, 16.5], true))
            .collect()
    }

    /// A vegetation-coloured change of an SfM cloud high above the ground (a crown) needs a
    /// filtered response of `tau_cd_vegetation_m`; lower down (a green car), or grey, τ_cd.
    #[test]
    fn crowns_need_the_vegetation_threshold() {
        // Both epochs: ground, and a backdrop wall at y = 14.6 that the before drive (at
        // y = 2, looking north) saw through the places of the after epoch's patches.
        let common = ground_and_backdrop();
        // The after epoch only: 2 x 2 m patches at y = 12, 2.6 m in front of the backdrop
        // (between τ_cd and tau_cd_vegetation_m): green at 4-6 m, grey at 4-6 m, green at
        // 0.5-2.5 m above the ground.
        let green = [70u8, 125, 50];
        let grey = [128u8, 128, 128];
        let patches = [(8.0, 19.0, green), (20.0, 19.0, grey), (32.0, 15.5, green)];
        let n0 = common.len();
        let per_patch = 9 * 9;
        let mut after_pts = common.clone();
        let mut colours = vec![grey; n0];
        for &(x0, z0, c) in &patches {
            for i in 0..9 {
                for k in 0..9 {
                    after_pts.push([x0 + i as f64 * 0.25, 12.0, z0 + k as f64 * 0.25]);
                    colours.push(c);
                }
            }
        }
        let before = sfm_cloud(&common, 4, &|_| grey);
        let after = sfm_cloud(&after_pts, 4, &|i| colours[i]);
        let views = four_street_views();
        let tracks_b = Tracks::from_lists((0..before.len()).map(|_| vec![0u32, 1, 2, 3]));
        let tracks_a = Tracks::from_lists((0..after.len()).map(|_| vec![0u32, 1, 2, 3]));
        let flagged = |after: &Cloud, cfg: &CompareConfig| -> Vec<usize> {
            let b = Traversal {
                far_occluders: None,
                cloud: &before,
                views: &views,
                tracks: Some(&tracks_b),
                core: None,
                stable: EpochStable::default(),
            };
            let a = Traversal {
                far_occluders: None,
                cloud: after,
                views: &views,
                tracks: Some(&tracks_a),
                core: None,
                stable: EpochStable::default(),
            };
            let res = compare_clouds(&b, &a, cfg).unwrap();
            assert!(res.after.label[..n0].iter().all(|l| l.is_none()));
            (0..patches.len())
                .map(|p| {
                    let r = n0 + p * per_patch..n0 + (p + 1) * per_patch;
                    res.after.label[r]
                        .iter()
                        .filter(|l| **l == Some(ChangeKind::Appeared))
                        .count()
                })
                .collect()
        };
        let cfg = CompareConfig::default();
        assert!(cfg.tau_cd_m < 2.6 && cfg.tau_cd_vegetation_m > 2.6);
        assert!(cfg.tau_cd_vegetation_min_height_m > 2.5 - 1.0);
        assert!(cfg.tau_cd_vegetation_min_height_m < 4.0);
        let most = per_patch * 8 / 10;
        // The high green patch is not a change; the grey one and the low green one are.
        let got = flagged(&after, &cfg);
        assert!(got[0] == 0 && got[1] > most && got[2] > most, "{got:?}");
        // Without the test (tau_cd_vegetation_m at τ_cd), or without colour, all three.
        let off = CompareConfig {
            tau_cd_vegetation_m: cfg.tau_cd_m,
            ..cfg.clone()
        };
        let got = flagged(&after, &off);
        assert!(got.iter().all(|&n| n > most), "{got:?}");
        let mut colourless = after.clone();
        colourless.color = None;
        let got = flagged(&colourless, &cfg);
        assert!(got.iter().all(|&n| n > most), "{got:?}");
        // With the height from 0, the low green patch too is held to the higher threshold.
        let any_height = CompareConfig {
            tau_cd_vegetation_min_height_m: 0.0,
            ..cfg
        };
        let got = flagged(&after, &any_height);
        assert!(got[0] == 0 && got[1] > most && got[2] == 0, "{got:?}");
    }

    /// A place the other drive saw through is a change under τ_cd: a before patch (a car)
    /// with an after patch 1.5 m behind it (its parked neighbour, within τ_cd) and a backdrop
    /// wall both epochs have, which the after cameras' rays reach through the patch's place.
    #[test]
    fn free_space_finds_changes_under_tau_cd() {
        let common = ground_and_backdrop();
        let patch = |y: f64| -> Vec<[f64; 3]> {
            (0..9)
                .flat_map(|i| {
                    (0..6).map(move |k| [20.0 + i as f64 * 0.25, y, 15.5 + k as f64 * 0.25])
                })
                .collect()
        };
        let n0 = common.len();
        let mut before_pts = common.clone();
        before_pts.extend(patch(10.0));
        let mut after_pts = common;
        after_pts.extend(patch(11.5));
        let grey = [128u8, 128, 128];
        let before = sfm_cloud(&before_pts, 4, &|_| grey);
        let after = sfm_cloud(&after_pts, 4, &|_| grey);
        let views = four_street_views();
        let tracks_b = Tracks::from_lists((0..before.len()).map(|_| vec![0u32, 1, 2, 3]));
        let tracks_a = Tracks::from_lists((0..after.len()).map(|_| vec![0u32, 1, 2, 3]));
        let disappeared = |cfg: &CompareConfig| -> usize {
            let b = Traversal {
                far_occluders: None,
                cloud: &before,
                views: &views,
                tracks: Some(&tracks_b),
                core: None,
                stable: EpochStable::default(),
            };
            let a = Traversal {
                far_occluders: None,
                cloud: &after,
                views: &views,
                tracks: Some(&tracks_a),
                core: None,
                stable: EpochStable::default(),
            };
            let res = compare_clouds(&b, &a, cfg).unwrap();
            assert!(res.before.label[..n0].iter().all(|l| l.is_none()));
            res.before.label[n0..]
                .iter()
                .filter(|l| **l == Some(ChangeKind::Disappeared))
                .count()
        };
        let cfg = CompareConfig {
            free_space_low_tau_m: 1.25,
            ..CompareConfig::default()
        };
        assert!(cfg.tau_cd_m > 1.5 && cfg.free_space_low_min_rays == 5);
        let per_patch = 9 * 6;
        let got = disappeared(&cfg);
        assert!(got > per_patch * 8 / 10, "{got}");
        // Without the test, or where too few rays pass, the patch is no change.
        let off = CompareConfig {
            free_space_low_tau_m: cfg.tau_cd_m,
            ..cfg.clone()
        };
        assert_eq!(disappeared(&off), 0);
        let strict = CompareConfig {
            free_space_low_min_rays: 100_000,
            ..cfg
        };
        assert_eq!(disappeared(&strict), 0);
    }

    #[test]
    fn percentile_of_track_lengths() {
        let v = [2, 2, 3, 3, 3, 4, 5, 7, 9, 12];
        assert_eq!(percentile_u32(&v, 50.0), 3);
        assert_eq!(percentile_u32(&v, 70.0), 5);
        assert_eq!(percentile_u32(&v, 100.0), 12);
        assert_eq!(percentile_u32(&[], 50.0), 0);
    }

    /// A LiDAR-like pair without tracks or cameras: a street with a wall, and in the after
    /// epoch a 2 x 2 x 2 m block of points added. The stable subset falls back to local
    /// density, the visibility checks are skipped with warnings.
    #[test]
    fn lidar_pair_with_a_planted_block() {
        let mut before = Cloud::default();
        let mut id = 0;
        let mut push = |c: &mut Cloud, p: [f64; 3]| {
            c.push_xyz(p, id);
            id += 1;
        };
        for i in 0..120 {
            for j in 0..40 {
                let (x, y) = (370_000.0 + i as f64 * 0.25, 143_000.0 + j as f64 * 0.25);
                push(&mut before, [x, y, 15.0]);
            }
            for k in 0..24 {
                push(
                    &mut before,
                    [
                        370_000.0 + i as f64 * 0.25,
                        143_010.0,
                        15.0 + k as f64 * 0.25,
                    ],
                );
            }
        }
        let mut after = before.clone();
        let n0 = after.len();
        for i in 0..9 {
            for j in 0..9 {
                for k in 0..9 {
                    if i % 8 == 0 || j % 8 == 0 || k % 8 == 0 {
                        push(
                            &mut after,
                            [
                                370_014.0 + i as f64 * 0.25,
                                143_004.0 + j as f64 * 0.25,
                                15.3 + k as f64 * 0.25,
                            ],
                        );
                    }
                }
            }
        }
        let b = Traversal {
            far_occluders: None,
            cloud: &before,
            views: &[],
            tracks: None,
            core: None,
            stable: EpochStable::default(),
        };
        let a = Traversal {
            far_occluders: None,
            cloud: &after,
            views: &[],
            tracks: None,
            core: None,
            stable: EpochStable::default(),
        };
        let res = compare_clouds(&b, &a, &CompareConfig::default()).unwrap();
        assert!(
            res.before.label.iter().all(|l| l.is_none()),
            "nothing disappeared"
        );
        let block = res.after.label[n0..]
            .iter()
            .filter(|l| **l == Some(ChangeKind::Appeared))
            .count();
        let block_n = after.len() - n0;
        assert!(
            block as f64 > 0.8 * block_n as f64,
            "{block} of {block_n} block points"
        );
        assert!(
            res.after.label[..n0].iter().all(|l| l.is_none()),
            "street and wall unchanged"
        );
        assert!(res.warnings.iter().any(|w| w.contains("local density")));
        assert!(res
            .warnings
            .iter()
            .any(|w| w.contains("field-of-view check skipped")));
        // A core mask restricts the labels.
        let core: Vec<bool> = (0..after.len()).map(|i| i % 2 == 0).collect();
        let a = Traversal {
            core: Some(&core),
            ..a
        };
        let res2 = compare_clouds(&b, &a, &CompareConfig::default()).unwrap();
        for (i, &c) in core.iter().enumerate() {
            assert_eq!(
                res2.after.label[i],
                if c { res.after.label[i] } else { None }
            );
        }
        // A tile's responses are reported for its stable points within the labels' reach
        // of its core, and only for them, however many others its stages read (all of them
        // with `Responses::All`; by default those the bounds settle are not computed): here
        // the reach's edge (15 m beyond the core's x = 370,000.5) cuts through the block,
        // whose isolated-point tests read neighbours on both sides of it (all of them: the
        // test never finds enough company to stop early).
        let cfg = CompareConfig {
            isolated_min_neighbors: 100_000,
            ..CompareConfig::default()
        };
        let west = |c: &Cloud| -> Vec<bool> { c.xyz.iter().map(|p| p[0] <= 370_000.5).collect() };
        let (core_b, core_a) = (west(&before), west(&after));
        let tiled = |responses| {
            compare_clouds_with(
                &Traversal {
                    core: Some(&core_b),
                    ..b
                },
                &Traversal {
                    core: Some(&core_a),
                    ..a
                },
                &cfg,
                responses,
            )
            .unwrap()
        };
        let (all, decisive) = (tiled(Responses::All), tiled(Responses::Decisive));
        for (cloud, core, r, d) in [
            (&before, &core_b, &all.before, &decisive.before),
            (&after, &core_a, &all.after, &decisive.after),
        ] {
            let owned = Owned::new(cloud, Some(core));
            let mut beyond = 0;
            for i in (0..cloud.len()).filter(|&i| r.stable[i]) {
                let near = owned.within(cloud.xyz[i], cfg.labels_reach_m());
                beyond += usize::from(!near);
                assert_eq!(r.response_m[i].is_finite(), near, "point {i}");
                assert_eq!(r.stage[i] > 0, near, "point {i}");
                assert!(!d.response_m[i].is_finite() || near, "point {i}");
                assert_eq!(d.stage[i], r.stage[i], "point {i}");
            }
            assert!(beyond > 0);
        }
        // Bad input is an error, not a panic.
        let short = vec![true; 3];
        let bad = Traversal {
            core: Some(&short),
            ..a
        };
        assert!(compare_clouds(&b, &bad, &CompareConfig::default()).is_err());
        // Without ground removal the occlusion test is skipped, and says so.
        let no_ground = CompareConfig {
            remove_ground: false,
            ..CompareConfig::default()
        };
        assert!(!no_ground.occlusion_on() && CompareConfig::default().occlusion_on());
        let res3 = compare_clouds(&b, &a, &no_ground).unwrap();
        assert!(res3
            .warnings
            .iter()
            .any(|w| w.contains("occlusion test") && w.contains("ground removal")));
        // Ground from the classification, asked of clouds without one (or without its
        // ground class): the classifier's ground, and a warning naming the setting.
        let by_class = CompareConfig {
            ground_from_class: true,
            ..CompareConfig::default()
        };
        let res4 = compare_clouds(&b, &a, &by_class).unwrap();
        // (`a` has the core mask here, as for `res2`.)
        assert!(
            res4.after.label == res2.after.label,
            "the classifier's ground"
        );
        let warned = |r: &CompareResult, what: &str| {
            r.warnings
                .iter()
                .filter(|w| w.contains("ground_from_class is set") && w.contains(what))
                .count()
        };
        assert_eq!(warned(&res4, "no classification"), 2, "{:?}", res4.warnings);
        assert_eq!(warned(&res, "ground_from_class"), 0);
        let mut unclassed = before.clone();
        unclassed.classification = Some(vec![1; unclassed.len()]);
        let b5 = Traversal {
            cloud: &unclassed,
            ..b
        };
        let res5 = compare_clouds(&b5, &a, &by_class).unwrap();
        assert_eq!(
            warned(&res5, "no ground point (ASPRS class 2)"),
            1,
            "{:?}",
            res5.warnings
        );
    }
}
