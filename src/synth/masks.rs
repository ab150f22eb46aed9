//! Ground-truth change masks for a sample of image pairs, rendered with first-hit visibility.
//!
//! Last step of `citydiff synth`; `eval` scores detected changes against these masks the way
//! the paper scores against its 30 hand-annotated pairs. A pair is a before image and an
//! after image taken at about the same place looking the same way, chosen around a changed
//! object. Each image is rendered from its *true* pose against its own epoch's scene: a pixel
//! is 255 when the first surface its ray meets belongs to an object of this epoch only
//! (disappeared objects in before images, appeared ones in after images), else 0. This is a
//! z-buffer's nearest-surface rule computed per pixel by ray casting ([`super::grid`]), with
//! an adaptive refinement (8 px blocks whose corners agree are filled without casting the
//! pixels inside), so an image costs about 100 000 rays rather than 5 million.

use super::grid::Grid;
use super::rng::{Purpose, SynthRng};
use super::scene::{Epoch, ObjectKind, Scene};
use super::traverse::{Traversal, View};
use crate::camera::Camera;

/// Rays are not followed beyond this, metres (eval scores changes within 100 m).
const RENDER_RANGE_M: f64 = 150.0;
/// Side of the blocks whose corners are cast first, pixels (a power of two).
const BLOCK_PX: usize = 8;
/// A pair is kept only if its changed image has at least this share of changed pixels.
const MIN_CHANGED_SHARE: f64 = 0.002;
/// Horizontal distance range from the camera to a pair's changed object, metres.
const PAIR_DIST_M: (f64, f64) = (6.0, 35.0);
/// Largest distance between the two cameras of a pair, metres.
const PAIR_BASELINE_M: f64 = 12.0;

/// A before/after pair of views (indices into each traversal's views).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PairChoice {
    pub before: usize,
    pub after: usize,
}

/// A rendered mask.
pub(crate) struct Mask {
    pub width: usize,
    pub height: usize,
    /// Row-major, 255 changed, 0 not.
    pub data: Vec<u8>,
    pub changed_px: u64,
}

/// Candidate pairs, in a seeded order, around changed objects: at most `limit`, each image
/// used once.
pub(crate) fn candidate_pairs(
    scene: &Scene,
    trav: &[Traversal; 2],
    grids: &[Grid; 2],
    cameras: &[Camera; 2],
    seed: u64,
    limit: usize,
) -> Vec<PairChoice> {
    let mut rng = SynthRng::new(seed, Purpose::Masks, 0);
    let mut changed: Vec<usize> = (0..scene.objects.len())
        .filter(|&i| scene.objects[i].changed() && scene.objects[i].kind != ObjectKind::Ground)
        .collect();
    rng.shuffle(&mut changed);
    // Round-robin over kinds so that small cities still get a mix.
    let mut by_kind: Vec<Vec<usize>> = ObjectKind::ALL
        .iter()
        .map(|&k| {
            changed
                .iter()
                .copied()
                .filter(|&i| scene.objects[i].kind == k)
                .collect()
        })
        .collect();
    let mut order = Vec::with_capacity(changed.len());
    while by_kind.iter().any(|v| !v.is_empty()) {
        for v in by_kind.iter_mut() {
            if !v.is_empty() {
                order.push(v.remove(0));
            }
        }
    }
    let mut used = [Vec::new(), Vec::new()];
    let mut out = Vec::new();
    for oi in order {
        if out.len() >= limit {
            break;
        }
        let obj = &scene.objects[oi];
        let e = if obj.presence.in_epoch(Epoch::Before) {
            Epoch::Before
        } else {
            Epoch::After
        };
        let other = if e == Epoch::Before {
            Epoch::After
        } else {
            Epoch::Before
        };
        let b = obj.bounds;
        let target = [
            0.5 * (b.min[0] + b.max[0]),
            0.5 * (b.min[1] + b.max[1]),
            (0.5 * (b.min[2] + b.max[2])).clamp(0.8, 12.0),
        ];
        let Some(vi) = best_view(
            scene,
            &trav[e.index()],
            &grids[e.index()],
            cameras,
            oi,
            target,
            &used[e.index()],
        ) else {
            continue;
        };
        let Some(vo) = matching_view(
            &trav[e.index()].views[vi],
            &trav[other.index()],
            &used[other.index()],
        ) else {
            continue;
        };
        used[e.index()].push(vi);
        used[other.index()].push(vo);
        out.push(if e == Epoch::Before {
            PairChoice {
                before: vi,
                after: vo,
            }
        } else {
            PairChoice {
                before: vo,
                after: vi,
            }
        });
    }
    out
}

/// The view of `trav` that sees `target` on object `oi` unoccluded, near the image centre,
/// at a distance closest to 15 m.
fn best_view(
    scene: &Scene,
    trav: &Traversal,
    grid: &Grid,
    cameras: &[Camera; 2],
    oi: usize,
    target: [f64; 3],
    used: &[usize],
) -> Option<usize> {
    let mut best: Option<(f64, usize)> = None;
    for (i, v) in trav.views.iter().enumerate() {
        let h = (v.c[0] - target[0]).hypot(v.c[1] - target[1]);
        if h < PAIR_DIST_M.0 || h > PAIR_DIST_M.1 || used.contains(&i) {
            continue;
        }
        let score = (h - 15.0).abs();
        if best.is_some_and(|b| b.0 <= score) {
            continue;
        }
        let pc = v.to_cam(target);
        let cam = &cameras[v.cam as usize];
        let Some(px) = cam.project(pc) else { continue };
        let (w, hh) = (cam.width as f64, cam.height as f64);
        if px[0] < 0.2 * w || px[0] > 0.8 * w || px[1] < 0.15 * hh || px[1] > 0.85 * hh {
            continue;
        }
        let d = [target[0] - v.c[0], target[1] - v.c[1], target[2] - v.c[2]];
        let Some(hit) = grid.first_hit(&scene.prims, v.c, d, 1.0) else {
            continue;
        };
        if scene.prims[hit.prim as usize].object as usize != oi {
            continue;
        }
        best = Some((score, i));
    }
    best.map(|b| b.1)
}

/// The view of `other` closest to `v` looking about the same way.
fn matching_view(v: &View, other: &Traversal, used: &[usize]) -> Option<usize> {
    let mut best: Option<(f64, usize)> = None;
    let cos_max = 30f64.to_radians().cos();
    for (i, w) in other.views.iter().enumerate() {
        let d = (w.c[0] - v.c[0]).hypot(w.c[1] - v.c[1]);
        if d > PAIR_BASELINE_M || used.contains(&i) {
            continue;
        }
        let dot = v.r[2][0] * w.r[2][0] + v.r[2][1] * w.r[2][1] + v.r[2][2] * w.r[2][2];
        if dot < cos_max {
            continue;
        }
        match best {
            Some(b) if b.0 <= d => {}
            _ => best = Some((d, i)),
        }
    }
    best.map(|b| b.1)
}

/// Renders the change mask of `view` against the scene of `epoch`.
pub(crate) fn render(scene: &Scene, grid: &Grid, view: &View, cam: &Camera, epoch: Epoch) -> Mask {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let changed_obj: Vec<bool> = scene
        .objects
        .iter()
        .map(|o| o.presence.in_epoch(epoch) && o.changed())
        .collect();
    let value = |x: usize, y: usize| -> u8 {
        let Some(ray) = cam.unproject([x as f64 + 0.5, y as f64 + 0.5]) else {
            return 0;
        };
        let d = view.dir_to_local(ray);
        let t_ground = if d[2] < 0.0 {
            -view.c[2] / d[2]
        } else {
            f64::INFINITY
        };
        let t_max = RENDER_RANGE_M.min(t_ground);
        match grid.first_hit(&scene.prims, view.c, d, t_max) {
            Some(hit) if changed_obj[scene.prims[hit.prim as usize].object as usize] => 255,
            _ => 0,
        }
    };
    let mut data = vec![0u8; w * h];
    // Corner samples of the coarse blocks.
    let nbx = w.div_ceil(BLOCK_PX);
    let nby = h.div_ceil(BLOCK_PX);
    let node = |i: usize, j: usize| ((i * BLOCK_PX).min(w - 1), (j * BLOCK_PX).min(h - 1));
    let mut coarse = vec![0u8; (nbx + 1) * (nby + 1)];
    for j in 0..=nby {
        for i in 0..=nbx {
            let (x, y) = node(i, j);
            coarse[j * (nbx + 1) + i] = value(x, y);
        }
    }
    let mut filler = Filler {
        w,
        h,
        data: &mut data,
        value: &value,
    };
    for j in 0..nby {
        for i in 0..nbx {
            let c = [
                coarse[j * (nbx + 1) + i],
                coarse[j * (nbx + 1) + i + 1],
                coarse[(j + 1) * (nbx + 1) + i],
                coarse[(j + 1) * (nbx + 1) + i + 1],
            ];
            filler.block(i * BLOCK_PX, j * BLOCK_PX, BLOCK_PX, c);
        }
    }
    let changed_px = data.iter().filter(|&&v| v != 0).count() as u64;
    Mask {
        width: w,
        height: h,
        data,
        changed_px,
    }
}

struct Filler<'a, F: Fn(usize, usize) -> u8> {
    w: usize,
    h: usize,
    data: &'a mut [u8],
    value: &'a F,
}

impl<F: Fn(usize, usize) -> u8> Filler<'_, F> {
    fn sample(&self, x: usize, y: usize) -> u8 {
        (self.value)(x.min(self.w - 1), y.min(self.h - 1))
    }

    /// Fills the block at `(x0, y0)` of side `size` whose corner values are `c` (top-left,
    /// top-right, bottom-left, bottom-right; the right and bottom corners lie just outside).
    fn block(&mut self, x0: usize, y0: usize, size: usize, c: [u8; 4]) {
        if x0 >= self.w || y0 >= self.h {
            return;
        }
        if size == 1 {
            self.data[y0 * self.w + x0] = c[0];
            return;
        }
        if c.iter().all(|&v| v == c[0]) {
            if c[0] != 0 {
                for y in y0..(y0 + size).min(self.h) {
                    let row = y * self.w;
                    self.data[row + x0..row + (x0 + size).min(self.w)].fill(c[0]);
                }
            }
            return;
        }
        let s = size / 2;
        let top = self.sample(x0 + s, y0);
        let left = self.sample(x0, y0 + s);
        let mid = self.sample(x0 + s, y0 + s);
        let right = self.sample(x0 + size, y0 + s);
        let bottom = self.sample(x0 + s, y0 + size);
        self.block(x0, y0, s, [c[0], top, left, mid]);
        self.block(x0 + s, y0, s, [top, c[1], mid, right]);
        self.block(x0, y0 + s, s, [left, mid, c[2], bottom]);
        self.block(x0 + s, y0 + s, s, [mid, right, bottom, c[3]]);
    }
}

/// Whether a mask is worth keeping as ground truth.
pub(crate) fn informative(m: &Mask) -> bool {
    m.changed_px as f64 >= MIN_CHANGED_SHARE * (m.width * m.height) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adaptive_fill_matches_per_pixel_values() {
        // A disc and a thin bar as the "scene".
        let (w, h) = (61usize, 45usize);
        let value = |x: usize, y: usize| -> u8 {
            let (dx, dy) = (x as f64 - 20.0, y as f64 - 20.0);
            if dx * dx + dy * dy < 100.0 || (40..49).contains(&x) {
                255
            } else {
                0
            }
        };
        let mut data = vec![0u8; w * h];
        let nbx = w.div_ceil(BLOCK_PX);
        let nby = h.div_ceil(BLOCK_PX);
        let mut f = Filler {
            w,
            h,
            data: &mut data,
            value: &value,
        };
        for j in 0..nby {
            for i in 0..nbx {
                let s = |a: usize, b: usize| f.sample(a, b);
                let c = [
                    s(i * BLOCK_PX, j * BLOCK_PX),
                    s((i + 1) * BLOCK_PX, j * BLOCK_PX),
                    s(i * BLOCK_PX, (j + 1) * BLOCK_PX),
                    s((i + 1) * BLOCK_PX, (j + 1) * BLOCK_PX),
                ];
                f.block(i * BLOCK_PX, j * BLOCK_PX, BLOCK_PX, c);
            }
        }
        let mut wrong = 0;
        for y in 0..h {
            for x in 0..w {
                if data[y * w + x] != value(x, y) {
                    wrong += 1;
                }
            }
        }
        assert_eq!(wrong, 0);
    }
}

#[cfg(test)]
mod debug_render {
    use super::*;
    use crate::synth::drift::DriftField;
    use crate::synth::scene::WorldFrame;
    use crate::synth::traverse::rig_cameras;
    use crate::synth::{Style, SynthParams};

    /// Writes false-colour label images of the views named in `SYNTH_NAMES` (image names of the
    /// default 2 x 2 city) to the temp folder, changed objects in magenta: a visual check.
    #[test]
    #[ignore]
    fn render_labels() {
        let style: Style = std::env::var("SYNTH_STYLE")
            .unwrap_or("business".into())
            .parse()
            .unwrap();
        let params = SynthParams {
            blocks_x: 2,
            blocks_y: 2,
            style,
            ..SynthParams::default()
        };
        let scene = Scene::build(&params);
        let world = WorldFrame {
            origin: params.origin_m,
            bearing_rad: 0.0,
        };
        let trav = Traversal::build_both(&scene, &params, &world, &DriftField::zero());
        let cams = rig_cameras();
        let names = std::env::var("SYNTH_NAMES").unwrap_or_default();
        let out_dir = std::env::temp_dir();
        for e in [Epoch::Before, Epoch::After] {
            let grid = Grid::build(&scene, e);
            let t = &trav[e.index()];
            let views: Vec<usize> = (0..t.views.len())
                .filter(|&i| names.split_whitespace().any(|n| n == t.image_name(i)))
                .collect();
            for &vi in &views {
                let v = &trav[e.index()].views[vi];
                let cam = &cams[v.cam as usize];
                let (w, h) = (cam.width as usize / 4, cam.height as usize / 4);
                let mut rgb = vec![0u8; w * h * 3];
                for y in 0..h {
                    for x in 0..w {
                        let ray = cam
                            .unproject([x as f64 * 4.0 + 2.0, y as f64 * 4.0 + 2.0])
                            .unwrap();
                        let d = v.dir_to_local(ray);
                        let tg = if d[2] < 0.0 {
                            -v.c[2] / d[2]
                        } else {
                            f64::INFINITY
                        };
                        let c: [u8; 3] = match grid.first_hit(&scene.prims, v.c, d, 300f64.min(tg))
                        {
                            Some(hit) => {
                                let o =
                                    &scene.objects[scene.prims[hit.prim as usize].object as usize];
                                let shade = (1.0 - (hit.t / 120.0).min(0.7)) as f32;
                                let base = if o.changed() { [255u8, 0, 255] } else { o.rgb };
                                base.map(|b| (b as f32 * shade) as u8)
                            }
                            None if tg.is_finite() => {
                                let p = [v.c[0] + tg * d[0], v.c[1] + tg * d[1]];
                                match scene.ground_surface(p[0], p[1]) {
                                    crate::synth::scene::Surface::Road => [60, 60, 60],
                                    crate::synth::scene::Surface::Marking => [250, 250, 250],
                                    crate::synth::scene::Surface::Pavement => [150, 150, 140],
                                    _ => [70, 110, 50],
                                }
                            }
                            None => [140, 180, 230],
                        };
                        rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
                    }
                }
                let mut out = Vec::new();
                let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
                enc.set_color(png::ColorType::Rgb);
                enc.set_depth(png::BitDepth::Eight);
                enc.write_header().unwrap().write_image_data(&rgb).unwrap();
                std::fs::write(
                    out_dir.join(format!("synth_view_{}.png", t.image_name(vi))),
                    out,
                )
                .unwrap();
            }
        }
    }
}
