//! Which changes a two-drive method can know of: for each point of an object that exists in
//! one epoch only, whether the *other* traversal looked at its place.
//!
//! Step of `citydiff synth` after both epochs are sampled, before the truth files are written
//! (the `other_seen` column of `truth/points_*.csv`). A building put up on a street the before
//! drive skipped was never seen absent: nothing in the before data says it is new, and no
//! comparison of the two clouds can find it. `citydiff eval` scores such points apart.
//!
//! A place counts as seen when some image of the other traversal has it in front of the
//! camera, inside the image, within the range at which that drive would have reconstructed
//! the object's surfaces, with a clear line of sight through the other epoch's scene (in
//! which the object does not exist; whatever stands there instead blocks the view and is
//! itself evidence of the change only if the ray reaches the place).

use rayon::prelude::*;

use super::grid::Grid;
use super::scene::{Scene, WorldFrame};
use super::sfm::{inside, surface_params};
use super::traverse::Traversal;
use super::write::TruthRow;
use crate::camera::Camera;
use crate::compare::knn::LocalTree;

/// Pixels a projection must keep from the image border.
const BORDER_PX: f64 = 2.0;
/// The nearest a camera may be to the place, metres.
const MIN_RANGE_M: f64 = 0.5;
/// Length left clear before the place (the point's own noise), metres.
const END_MARGIN_M: f64 = 0.05;

/// Sets `other_seen` of the changed, non-ground `rows` of one epoch: whether the traversal
/// `other` (with the grid of its own epoch's scene) looked at each point's true position.
pub(crate) fn mark_other_seen(
    rows: &mut [TruthRow],
    scene: &Scene,
    world: &WorldFrame,
    other: &Traversal,
    other_grid: &Grid,
    cameras: &[Camera; 2],
) {
    let centres: Vec<[f64; 3]> = other.views.iter().map(|v| v.c).collect();
    let tree = LocalTree::new(&centres, [0.0; 3]);
    // The range of each object: the farthest any of its surfaces is reconstructed from.
    let range_m: Vec<f64> = scene
        .objects
        .iter()
        .map(|o| {
            scene.prims[o.prims.clone()]
                .iter()
                .map(|p| surface_params(p.surface).max_range_m)
                .fold(0.0, f64::max)
        })
        .collect();
    rows.par_iter_mut()
        .filter(|r| r.changed && !r.ground)
        .for_each(|r| {
            let p = world.world_to_local(r.true_xyz);
            let range = range_m.get(r.object_index as usize).copied().unwrap_or(0.0);
            r.other_seen = tree.any_within(p, range, |i| {
                let v = &other.views[i];
                let pc = v.to_cam(p);
                if pc[2] < MIN_RANGE_M {
                    return false;
                }
                let cam = &cameras[v.cam as usize];
                let in_image = cam.project(pc).is_some_and(|px| inside(cam, px, BORDER_PX));
                in_image && !other_grid.occluded(&scene.prims, v.c, p, END_MARGIN_M, true)
            });
        });
}
