//! Ray casting against one epoch of the synthetic city: a uniform 2-D grid of primitives.
//!
//! Used by the feature sampler ([`super::sfm`]: is the line from a camera to a candidate
//! feature blocked?) and the mask renderer ([`super::masks`]: what does the ray through a
//! pixel hit first?). The city's primitives are few (thousands to a few hundred thousand) and
//! mostly short, so a uniform xy grid with 8 m cells, walked with a 2-D DDA
//! (Amanatides-Woo) and pruned by the tallest primitive of each cell, bounds the cost of a ray
//! by its length. The ground (z = 0) is not a primitive: rays never pass below it on their
//! way to a point on or above it, and the renderer clips rays at it.

use super::scene::{Epoch, Prim, Rect, Scene, Shape};

/// Cell size of the grid, metres.
const CELL_M: f64 = 8.0;

/// The primitives of one epoch, bucketed by xy cell.
pub(crate) struct Grid {
    x0: f64,
    y0: f64,
    nx: usize,
    ny: usize,
    /// `items[start[c]..start[c + 1]]` are the primitive indices of cell `c`.
    start: Vec<u32>,
    items: Vec<u32>,
    /// Highest z of any primitive in the cell.
    top: Vec<f64>,
}

/// One intersection: the ray parameter and the primitive hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Hit {
    pub t: f64,
    pub prim: u32,
}

impl Grid {
    /// The grid of every primitive of `scene` whose object exists in `epoch`.
    pub(crate) fn build(scene: &Scene, epoch: Epoch) -> Grid {
        let e: Rect = scene.extent;
        let margin = 2.0 * CELL_M;
        let x0 = e.x0 - margin;
        let y0 = e.y0 - margin;
        let nx = (((e.x1 + margin) - x0) / CELL_M).ceil().max(1.0) as usize;
        let ny = (((e.y1 + margin) - y0) / CELL_M).ceil().max(1.0) as usize;
        let mut grid = Grid {
            x0,
            y0,
            nx,
            ny,
            start: Vec::new(),
            items: Vec::new(),
            top: vec![f64::NEG_INFINITY; nx * ny],
        };
        let present: Vec<usize> = (0..scene.prims.len())
            .filter(|&i| {
                scene.objects[scene.prims[i].object as usize]
                    .presence
                    .in_epoch(epoch)
            })
            .collect();
        // Two passes (count, then fill) into one flat array.
        let mut counts = vec![0u32; nx * ny];
        for &i in &present {
            let (lo, hi) = scene.prims[i].shape.bounds();
            grid.for_cells(lo, hi, |c| counts[c] += 1);
        }
        let mut start = Vec::with_capacity(nx * ny + 1);
        let mut acc = 0u32;
        start.push(0);
        for c in &counts {
            acc += c;
            start.push(acc);
        }
        let mut fill = start.clone();
        let mut items = vec![0u32; acc as usize];
        let mut top = vec![f64::NEG_INFINITY; nx * ny];
        for &i in &present {
            let (lo, hi) = scene.prims[i].shape.bounds();
            grid.for_cells(lo, hi, |c| {
                items[fill[c] as usize] = i as u32;
                fill[c] += 1;
                top[c] = top[c].max(hi[2]);
            });
        }
        grid.start = start;
        grid.items = items;
        grid.top = top;
        grid
    }

    fn cell_of(&self, x: f64, y: f64) -> (isize, isize) {
        (
            ((x - self.x0) / CELL_M).floor() as isize,
            ((y - self.y0) / CELL_M).floor() as isize,
        )
    }

    fn for_cells(&self, lo: [f64; 3], hi: [f64; 3], mut f: impl FnMut(usize)) {
        let (ax, ay) = self.cell_of(lo[0], lo[1]);
        let (bx, by) = self.cell_of(hi[0], hi[1]);
        let cx = |v: isize| v.clamp(0, self.nx as isize - 1) as usize;
        let cy = |v: isize| v.clamp(0, self.ny as isize - 1) as usize;
        for iy in cy(ay)..=cy(by) {
            for ix in cx(ax)..=cx(bx) {
                f(iy * self.nx + ix);
            }
        }
    }

    fn cell_items(&self, c: usize) -> &[u32] {
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }

    /// Walks the cells the segment `o + t d`, `t` in `[0, t_max]`, passes in xy, in order,
    /// calling `f(cell, t_in, t_out)` until it returns true.
    fn walk(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        t_max: f64,
        mut f: impl FnMut(usize, f64, f64) -> bool,
    ) {
        let gx1 = self.x0 + self.nx as f64 * CELL_M;
        let gy1 = self.y0 + self.ny as f64 * CELL_M;
        // Clip to the grid's xy box.
        let mut t0 = 0.0f64;
        let mut t1 = t_max;
        for (oc, dc, lo, hi) in [(o[0], d[0], self.x0, gx1), (o[1], d[1], self.y0, gy1)] {
            if dc.abs() < 1e-300 {
                if oc < lo || oc > hi {
                    return;
                }
            } else {
                let (a, b) = ((lo - oc) / dc, (hi - oc) / dc);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        if t0 > t1 {
            return;
        }
        let px = o[0] + d[0] * t0;
        let py = o[1] + d[1] * t0;
        let (ix, iy) = self.cell_of(px, py);
        let mut ix = ix.clamp(0, self.nx as isize - 1);
        let mut iy = iy.clamp(0, self.ny as isize - 1);
        let step = |dc: f64| if dc > 0.0 { 1isize } else { -1isize };
        let (sx, sy) = (step(d[0]), step(d[1]));
        let next_boundary = |i: isize, s: isize, origin: f64| {
            origin + (i + if s > 0 { 1 } else { 0 }) as f64 * CELL_M
        };
        let mut tx = if d[0].abs() < 1e-300 {
            f64::INFINITY
        } else {
            (next_boundary(ix, sx, self.x0) - o[0]) / d[0]
        };
        let mut ty = if d[1].abs() < 1e-300 {
            f64::INFINITY
        } else {
            (next_boundary(iy, sy, self.y0) - o[1]) / d[1]
        };
        let dtx = if d[0].abs() < 1e-300 {
            f64::INFINITY
        } else {
            CELL_M / d[0].abs()
        };
        let dty = if d[1].abs() < 1e-300 {
            f64::INFINITY
        } else {
            CELL_M / d[1].abs()
        };
        let mut t = t0;
        loop {
            let t_out = tx.min(ty).min(t1);
            let c = iy as usize * self.nx + ix as usize;
            if f(c, t, t_out) || t_out >= t1 {
                return;
            }
            if tx < ty {
                ix += sx;
                tx += dtx;
            } else {
                iy += sy;
                ty += dty;
            }
            if ix < 0 || iy < 0 || ix >= self.nx as isize || iy >= self.ny as isize {
                return;
            }
            t = t_out;
        }
    }

    /// Whether the cell can hold anything the ray meets between `t_in` and `t_out`.
    fn cell_reachable(&self, c: usize, o: [f64; 3], d: [f64; 3], t_in: f64, t_out: f64) -> bool {
        let z_low = (o[2] + d[2] * t_in).min(o[2] + d[2] * t_out);
        z_low <= self.top[c]
    }

    /// Whether anything blocks the open segment from `from` to `to`, except within
    /// `end_margin_m` of `to` (the surface the target lies on). Crane lattices are skipped
    /// when `skip_non_occluders`.
    pub(crate) fn occluded(
        &self,
        prims: &[Prim],
        from: [f64; 3],
        to: [f64; 3],
        end_margin_m: f64,
        skip_non_occluders: bool,
    ) -> bool {
        let d = [to[0] - from[0], to[1] - from[1], to[2] - from[2]];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if len <= end_margin_m {
            return false;
        }
        let t_max = 1.0 - end_margin_m / len;
        let mut blocked = false;
        self.walk(from, d, t_max, |c, t_in, t_out| {
            if !self.cell_reachable(c, from, d, t_in, t_out) {
                return false;
            }
            for &i in self.cell_items(c) {
                let p = &prims[i as usize];
                if skip_non_occluders && !p.occluder {
                    continue;
                }
                if intersect(&p.shape, from, d, 0.0, t_max).is_some() {
                    blocked = true;
                    return true;
                }
            }
            false
        });
        blocked
    }

    /// The first primitive the ray `o + t d` (`t` in `[0, t_max]`) hits.
    pub(crate) fn first_hit(
        &self,
        prims: &[Prim],
        o: [f64; 3],
        d: [f64; 3],
        t_max: f64,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        self.walk(o, d, t_max, |c, t_in, t_out| {
            if self.cell_reachable(c, o, d, t_in, t_out) {
                let limit = best.map_or(t_max, |b| b.t);
                for &i in self.cell_items(c) {
                    if let Some(t) = intersect(&prims[i as usize].shape, o, d, 0.0, limit) {
                        match best {
                            Some(b) if b.t <= t => {}
                            _ => best = Some(Hit { t, prim: i }),
                        }
                    }
                }
            }
            // A hit before the end of this cell cannot be beaten by a later cell.
            best.is_some_and(|b| b.t <= t_out)
        });
        best
    }

    /// Whether a point lies inside (or on the underside of) a primitive: ground candidates
    /// under buildings and vehicles are dropped with it.
    pub(crate) fn inside_any(&self, prims: &[Prim], p: [f64; 3]) -> bool {
        let (ix, iy) = self.cell_of(p[0], p[1]);
        if ix < 0 || iy < 0 || ix >= self.nx as isize || iy >= self.ny as isize {
            return false;
        }
        let c = iy as usize * self.nx + ix as usize;
        self.cell_items(c)
            .iter()
            .any(|&i| contains(&prims[i as usize].shape, p))
    }
}

/// Whether `p` lies in the closed solid, with a small tolerance below its floor.
fn contains(s: &Shape, p: [f64; 3]) -> bool {
    const TOL: f64 = 0.02;
    match *s {
        Shape::Box { min, max } => {
            p[0] > min[0]
                && p[0] < max[0]
                && p[1] > min[1]
                && p[1] < max[1]
                && p[2] >= min[2] - TOL
                && p[2] <= max[2]
        }
        Shape::Sphere {
            center: c,
            radius: r,
        } => {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < r * r
        }
        Shape::Cylinder {
            center: c,
            radius: r,
            z_min,
            z_max,
        } => {
            let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
            dx * dx + dy * dy < r * r && p[2] >= z_min - TOL && p[2] <= z_max
        }
    }
}

/// The entry parameter of the ray `o + t d` into the solid within `[t0, t1]` (`t0` when the
/// ray starts inside), or `None`.
pub(crate) fn intersect(s: &Shape, o: [f64; 3], d: [f64; 3], t0: f64, t1: f64) -> Option<f64> {
    match *s {
        Shape::Box { min, max } => {
            let mut lo = t0;
            let mut hi = t1;
            for k in 0..3 {
                if d[k].abs() < 1e-300 {
                    if o[k] < min[k] || o[k] > max[k] {
                        return None;
                    }
                } else {
                    let inv = 1.0 / d[k];
                    let (a, b) = ((min[k] - o[k]) * inv, (max[k] - o[k]) * inv);
                    let (a, b) = if a < b { (a, b) } else { (b, a) };
                    lo = lo.max(a);
                    hi = hi.min(b);
                    if lo > hi {
                        return None;
                    }
                }
            }
            Some(lo)
        }
        Shape::Sphere {
            center: c,
            radius: r,
        } => {
            let oc = [o[0] - c[0], o[1] - c[1], o[2] - c[2]];
            let a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            let b = oc[0] * d[0] + oc[1] * d[1] + oc[2] * d[2];
            let cc = oc[0] * oc[0] + oc[1] * oc[1] + oc[2] * oc[2] - r * r;
            let disc = b * b - a * cc;
            if disc < 0.0 || a == 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            let (ta, tb) = ((-b - sq) / a, (-b + sq) / a);
            let lo = ta.max(t0);
            let hi = tb.min(t1);
            (lo <= hi).then_some(lo)
        }
        Shape::Cylinder {
            center: c,
            radius: r,
            z_min,
            z_max,
        } => {
            // Interval inside the infinite cylinder ...
            let (ox, oy) = (o[0] - c[0], o[1] - c[1]);
            let a = d[0] * d[0] + d[1] * d[1];
            let (mut lo, mut hi) = (t0, t1);
            if a < 1e-300 {
                if ox * ox + oy * oy > r * r {
                    return None;
                }
            } else {
                let b = ox * d[0] + oy * d[1];
                let cc = ox * ox + oy * oy - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                lo = lo.max((-b - sq) / a);
                hi = hi.min((-b + sq) / a);
            }
            // ... and between its caps.
            if d[2].abs() < 1e-300 {
                if o[2] < z_min || o[2] > z_max {
                    return None;
                }
            } else {
                let (za, zb) = ((z_min - o[2]) / d[2], (z_max - o[2]) / d[2]);
                lo = lo.max(za.min(zb));
                hi = hi.min(za.max(zb));
            }
            (lo <= hi).then_some(lo)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitive_intersections() {
        let b = Shape::Box {
            min: [0.0, 0.0, 0.0],
            max: [2.0, 2.0, 2.0],
        };
        assert_eq!(
            intersect(&b, [-1.0, 1.0, 1.0], [1.0, 0.0, 0.0], 0.0, 10.0),
            Some(1.0)
        );
        assert_eq!(
            intersect(&b, [-1.0, 3.0, 1.0], [1.0, 0.0, 0.0], 0.0, 10.0),
            None
        );
        assert_eq!(
            intersect(&b, [-1.0, 1.0, 1.0], [1.0, 0.0, 0.0], 0.0, 0.5),
            None
        );
        let s = Shape::Sphere {
            center: [5.0, 0.0, 0.0],
            radius: 1.0,
        };
        let t = intersect(&s, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.0, 10.0).unwrap();
        assert!((t - 4.0).abs() < 1e-12);
        let c = Shape::Cylinder {
            center: [0.0, 5.0],
            radius: 0.5,
            z_min: 0.0,
            z_max: 3.0,
        };
        let t = intersect(&c, [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], 0.0, 10.0).unwrap();
        assert!((t - 4.5).abs() < 1e-12);
        assert_eq!(
            intersect(&c, [0.0, 0.0, 4.0], [0.0, 1.0, 0.0], 0.0, 10.0),
            None
        );
        // From above, through the top cap.
        let t = intersect(&c, [0.0, 5.0, 10.0], [0.0, 0.0, -1.0], 0.0, 20.0).unwrap();
        assert!((t - 7.0).abs() < 1e-12);
    }

    #[test]
    fn grid_queries_agree_with_brute_force() {
        use super::super::{Style, SynthParams};
        let params = SynthParams {
            blocks_x: 2,
            blocks_y: 1,
            style: Style::Business,
            ..SynthParams::default()
        };
        let scene = Scene::build(&params);
        let grid = Grid::build(&scene, Epoch::Before);
        let present: Vec<usize> = (0..scene.prims.len())
            .filter(|&i| {
                scene.objects[scene.prims[i].object as usize]
                    .presence
                    .in_epoch(Epoch::Before)
            })
            .collect();
        let mut rng = super::super::rng::SynthRng::new(3, super::super::rng::Purpose::Masks, 9);
        let e = scene.extent;
        for _ in 0..3000 {
            let o = [
                rng.range(e.x0, e.x1),
                rng.range(e.y0, e.y1),
                rng.range(0.5, 4.0),
            ];
            let d = rng.unit_vector();
            let t_max = 120.0;
            let brute = present
                .iter()
                .filter_map(|&i| intersect(&scene.prims[i].shape, o, d, 0.0, t_max).map(|t| (t, i)))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let fast = grid.first_hit(&scene.prims, o, d, t_max);
            match (brute, fast) {
                (None, None) => {}
                (Some((tb, _)), Some(h)) => assert!((tb - h.t).abs() < 1e-9, "{tb} vs {}", h.t),
                (b, f) => panic!("brute {b:?} vs grid {f:?} for ray {o:?} {d:?}"),
            }
            let to = [o[0] + 40.0 * d[0], o[1] + 40.0 * d[1], o[2] + 40.0 * d[2]];
            let brute_blocked = present.iter().any(|&i| {
                intersect(
                    &scene.prims[i].shape,
                    o,
                    [to[0] - o[0], to[1] - o[1], to[2] - o[2]],
                    0.0,
                    1.0 - 0.02 / 40.0,
                )
                .is_some()
            });
            assert_eq!(
                grid.occluded(&scene.prims, o, to, 0.02, false),
                brute_blocked
            );
        }
    }
}
