//! The city of the synthetic generator: street grid, objects and their epochs.
//!
//! First step of `citydiff synth`: [`Scene::build`] lays out a street grid (blocks of
//! 80-120 m, streets with lanes, parking strips and pavements), fills the blocks with lots and
//! buildings set back from the streets (business: podiums and towers; residential: low houses),
//! plants street and yard trees, parks vehicles, puts up road barriers and tower cranes, and
//! decides for every object whether it exists before, after or in both epochs (the changes).
//! Everything is in a *local* frame (x east along the grid, y north, z up, metres, ground at
//! z = 0); [`WorldFrame`] maps it to the output CRS. Objects are unions of convex primitives
//! ([`Shape`]: boxes, spheres, vertical cylinders), which the ray caster in
//! [`super::grid`] and the samplers in [`super::sfm`] use directly; the ground is a set of
//! rectangles with a surface class per position (road, marking, pavement, yard).

use nalgebra::Rotation3;
use serde::Serialize;

use super::rng::{Purpose, SynthRng};
use super::{Style, SynthParams};
use crate::cloud::Aabb;

/// The two epochs (traversals) of a synthetic city.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Epoch {
    Before,
    After,
}

impl Epoch {
    pub(crate) const BOTH: [Epoch; 2] = [Epoch::Before, Epoch::After];

    pub(crate) fn index(self) -> usize {
        match self {
            Epoch::Before => 0,
            Epoch::After => 1,
        }
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            Epoch::Before => "before",
            Epoch::After => "after",
        }
    }
}

/// What an object is; the `kind` column of the truth files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ObjectKind {
    Ground,
    Building,
    Tree,
    Vehicle,
    Barrier,
    Crane,
}

impl ObjectKind {
    /// Every kind, in the order of the truth files' statistics.
    pub const ALL: [ObjectKind; 6] = [
        ObjectKind::Ground,
        ObjectKind::Building,
        ObjectKind::Tree,
        ObjectKind::Vehicle,
        ObjectKind::Barrier,
        ObjectKind::Crane,
    ];

    /// The lowercase name used in the truth files.
    pub fn name(self) -> &'static str {
        match self {
            ObjectKind::Ground => "ground",
            ObjectKind::Building => "building",
            ObjectKind::Tree => "tree",
            ObjectKind::Vehicle => "vehicle",
            ObjectKind::Barrier => "barrier",
            ObjectKind::Crane => "crane",
        }
    }

    /// The kind of a truth-file name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|k| k.name() == name)
    }
}

/// In which epochs an object exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Presence {
    Both,
    Before,
    After,
}

impl Presence {
    pub(crate) fn in_epoch(self, e: Epoch) -> bool {
        match self {
            Presence::Both => true,
            Presence::Before => e == Epoch::Before,
            Presence::After => e == Epoch::After,
        }
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            Presence::Both => "both",
            Presence::Before => "before",
            Presence::After => "after",
        }
    }
}

/// How an object changed between the epochs (`"none"` when it did not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Change {
    None,
    Demolished,
    Built,
    Removed,
    Added,
    MovedFrom,
    MovedTo,
    Planted,
    Cut,
    Placed,
    PutUp,
    TakenDown,
}

impl Change {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Change::None => "none",
            Change::Demolished => "demolished",
            Change::Built => "built",
            Change::Removed => "removed",
            Change::Added => "added",
            Change::MovedFrom => "moved_from",
            Change::MovedTo => "moved_to",
            Change::Planted => "planted",
            Change::Cut => "cut",
            Change::Placed => "placed",
            Change::PutUp => "put_up",
            Change::TakenDown => "taken_down",
        }
    }
}

/// Surface classes: how many image features a surface yields and how repeatable they are
/// (see [`super::sfm::surface_params`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Surface {
    /// A building wall; each face is drawn as [`Surface::Facade`] or [`Surface::PlainWall`].
    Building,
    Facade,
    PlainWall,
    Road,
    Marking,
    Pavement,
    Yard,
    Vehicle,
    Foliage,
    Bark,
    Barrier,
    Crane,
}

/// Convex solid primitives, local frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Shape {
    Box {
        min: [f64; 3],
        max: [f64; 3],
    },
    Sphere {
        center: [f64; 3],
        radius: f64,
    },
    /// A vertical cylinder.
    Cylinder {
        center: [f64; 2],
        radius: f64,
        z_min: f64,
        z_max: f64,
    },
}

impl Shape {
    pub(crate) fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        match *self {
            Shape::Box { min, max } => (min, max),
            Shape::Sphere {
                center: c,
                radius: r,
            } => (
                [c[0] - r, c[1] - r, c[2] - r],
                [c[0] + r, c[1] + r, c[2] + r],
            ),
            Shape::Cylinder {
                center: c,
                radius: r,
                z_min,
                z_max,
            } => ([c[0] - r, c[1] - r, z_min], [c[0] + r, c[1] + r, z_max]),
        }
    }
}

/// One primitive of an object.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Prim {
    pub shape: Shape,
    /// Index of the owning object in [`Scene::objects`].
    pub object: u32,
    pub surface: Surface,
    /// Whether it blocks lines of sight for feature visibility (crane lattices do not).
    pub occluder: bool,
}

/// An axis-aligned rectangle of ground, local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Rect {
    pub(crate) fn area(&self) -> f64 {
        (self.x1 - self.x0).max(0.0) * (self.y1 - self.y0).max(0.0)
    }
}

/// One object of the city.
#[derive(Debug, Clone)]
pub(crate) struct Object {
    /// Unique across epochs; an object present in both keeps it.
    pub id: u32,
    pub kind: ObjectKind,
    pub presence: Presence,
    pub change: Change,
    /// Its primitives, a range of [`Scene::prims`].
    pub prims: std::ops::Range<usize>,
    /// Ground objects: their rectangles (no primitives).
    pub ground: Vec<Rect>,
    /// Base colour of its points.
    pub rgb: [u8; 3],
    /// Local bounds.
    pub bounds: Aabb,
}

impl Object {
    /// Whether the object exists in one epoch only.
    pub(crate) fn changed(&self) -> bool {
        self.presence != Presence::Both
    }
}

/// A street centre line (the axis it runs along, its constant coordinate, its extent).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Street {
    /// `Axis::X`: runs along x at `y = centre`.
    pub axis: Axis,
    pub centre: f64,
    pub from: f64,
    pub to: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Axis {
    X,
    Y,
}

impl Axis {
    /// (along, across) coordinates of a local point for a line along this axis.
    pub(crate) fn split(self, p: [f64; 3]) -> (f64, f64) {
        match self {
            Axis::X => (p[0], p[1]),
            Axis::Y => (p[1], p[0]),
        }
    }

    /// The local xy of (along, across).
    pub(crate) fn join(self, along: f64, across: f64) -> [f64; 2] {
        match self {
            Axis::X => [along, across],
            Axis::Y => [across, along],
        }
    }
}

/// The cross-section of every street (one profile per city).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StreetProfile {
    pub lanes_per_dir: u32,
    pub lane_w: f64,
    pub park_w: f64,
    pub pavement_w: f64,
}

impl StreetProfile {
    /// Half width of the carriageway (driving lanes), metres.
    pub(crate) fn road_half(&self) -> f64 {
        self.lanes_per_dir as f64 * self.lane_w
    }
    /// Half width to the kerb (lanes and parking strip).
    pub(crate) fn kerb_half(&self) -> f64 {
        self.road_half() + self.park_w
    }
    /// Half width of the street between the building lots.
    pub(crate) fn half_width(&self) -> f64 {
        self.kerb_half() + self.pavement_w
    }
}

/// The local-to-world map of the output: a rotation about z, then a translation into the CRS.
#[derive(Debug, Clone, Copy)]
pub(crate) struct WorldFrame {
    pub origin: [f64; 3],
    pub bearing_rad: f64,
}

impl WorldFrame {
    pub(crate) fn local_to_world(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.bearing_rad.sin_cos();
        [
            self.origin[0] + c * p[0] - s * p[1],
            self.origin[1] + s * p[0] + c * p[1],
            self.origin[2] + p[2],
        ]
    }

    /// The inverse of [`Self::local_to_world`].
    pub(crate) fn world_to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.bearing_rad.sin_cos();
        let (dx, dy) = (p[0] - self.origin[0], p[1] - self.origin[1]);
        [c * dx + s * dy, -s * dx + c * dy, p[2] - self.origin[2]]
    }

    /// `world_from_local` rotation.
    pub(crate) fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), self.bearing_rad)
    }

    /// World axis-aligned bounds of a local box.
    pub(crate) fn bounds_to_world(&self, b: &Aabb) -> Aabb {
        let mut w = Aabb::empty();
        for i in 0..8 {
            let p = [
                if i & 1 == 0 { b.min[0] } else { b.max[0] },
                if i & 2 == 0 { b.min[1] } else { b.max[1] },
                if i & 4 == 0 { b.min[2] } else { b.max[2] },
            ];
            w.extend(self.local_to_world(p));
        }
        w
    }
}

/// Depth of the ring of lots outside the perimeter streets, metres.
const RING_DEPTH_M: f64 = 32.0;
/// Length of one parking slot, metres.
const SLOT_M: f64 = 6.0;
/// Mean block side used to turn an area into a block count, metres.
const MEAN_BLOCK_M: f64 = 100.0;

/// The whole city, both epochs.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    pub style: Style,
    pub profile: StreetProfile,
    /// Centres of the streets along y (constant x), west to east.
    pub xs: Vec<f64>,
    /// Centres of the streets along x (constant y), south to north.
    pub ys: Vec<f64>,
    pub streets: Vec<Street>,
    pub extent: Rect,
    pub objects: Vec<Object>,
    pub prims: Vec<Prim>,
}

/// A row of lots along one side of a block, all facing the same street.
struct Row {
    along: Axis,
    a0: f64,
    a1: f64,
    d0: f64,
    d1: f64,
    /// The street is on the `d0` side (else on the `d1` side).
    front_at_d0: bool,
    /// Whether the row's ends face cross streets (corner lots get side setbacks).
    end_streets: bool,
}

/// What happens on a lot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LotState {
    Building,
    Demolished,
    Built,
    /// A construction site in both epochs.
    Site,
    Empty,
}

struct Lot {
    along: Axis,
    /// Lot extent along the row and the building footprint (local, along/depth coordinates).
    l0: f64,
    l1: f64,
    /// Front line of the lot (at the street) and the direction into the lot (+1/-1).
    front: f64,
    inward: f64,
    foot: [f64; 4], // along0, along1, depth0, depth1
    height: f64,
    state: LotState,
    crane: bool,
    yard_tree: bool,
}

impl Scene {
    /// Number of blocks along x and y for the parameters.
    pub(crate) fn block_counts(params: &SynthParams) -> (u32, u32) {
        match params.area_km2 {
            Some(a) => {
                let profile = profile_for(params.style);
                let pitch = MEAN_BLOCK_M + 2.0 * profile.half_width();
                let side = (a * 1e6).sqrt() - 2.0 * RING_DEPTH_M;
                let n = (side / pitch).round().max(1.0) as u32;
                (n, n)
            }
            None => (params.blocks_x, params.blocks_y),
        }
    }

    /// Lays out the city for `params` (deterministic for the seed).
    pub(crate) fn build(params: &SynthParams) -> Scene {
        let mut rng = SynthRng::new(params.seed, Purpose::Layout, 0);
        let style = params.style;
        let profile = profile_for(style);
        let hw = profile.half_width();
        let (nbx, nby) = Self::block_counts(params);
        let line = |n: u32, rng: &mut SynthRng| {
            let mut v = vec![0.0f64];
            for _ in 0..n {
                let block = rng.range(80.0, 120.0);
                let last = *v.last().unwrap_or(&0.0);
                v.push(last + 2.0 * hw + block);
            }
            v
        };
        let xs = line(nbx, &mut rng);
        let ys = line(nby, &mut rng);
        let (xn, yn) = (xs[xs.len() - 1], ys[ys.len() - 1]);
        let extent = Rect {
            x0: -hw - RING_DEPTH_M,
            y0: -hw - RING_DEPTH_M,
            x1: xn + hw + RING_DEPTH_M,
            y1: yn + hw + RING_DEPTH_M,
        };
        let mut streets = Vec::new();
        for &y in &ys {
            streets.push(Street {
                axis: Axis::X,
                centre: y,
                from: -hw,
                to: xn + hw,
            });
        }
        for &x in &xs {
            streets.push(Street {
                axis: Axis::Y,
                centre: x,
                from: -hw,
                to: yn + hw,
            });
        }
        let mut scene = Scene {
            style,
            profile,
            xs,
            ys,
            streets,
            extent,
            objects: Vec::new(),
            prims: Vec::new(),
        };
        scene.add_ground();
        let rows = scene.rows(&mut rng);
        let mut lots = scene.lots(&rows, &mut rng);
        plan_lot_changes(&mut lots, style, &mut rng);
        for lot in &lots {
            scene.emit_lot(lot, &mut rng);
        }
        scene.add_street_trees(&mut rng);
        scene.add_parking_and_roadworks(&mut rng);
        scene.ensure_planted_tree(&mut rng);
        for i in 0..scene.objects.len() {
            let r = scene.objects[i].prims.clone();
            let mut b = Aabb::empty();
            for p in &scene.prims[r] {
                let (lo, hi) = p.shape.bounds();
                b.extend(lo);
                b.extend(hi);
            }
            for g in &scene.objects[i].ground {
                b.extend([g.x0, g.y0, 0.0]);
                b.extend([g.x1, g.y1, 0.0]);
            }
            scene.objects[i].bounds = b;
        }
        scene
    }

    /// Area of the city's extent, square kilometres.
    pub(crate) fn area_km2(&self) -> f64 {
        self.extent.area() / 1e6
    }

    fn new_object(
        &mut self,
        kind: ObjectKind,
        presence: Presence,
        change: Change,
        rgb: [u8; 3],
    ) -> u32 {
        let idx = self.objects.len();
        let n = self.prims.len();
        self.objects.push(Object {
            id: idx as u32 + 1,
            kind,
            presence,
            change,
            prims: n..n,
            ground: Vec::new(),
            rgb,
            bounds: Aabb::empty(),
        });
        idx as u32
    }

    /// Adds a primitive to the object created last.
    fn push_prim(&mut self, obj: u32, shape: Shape, surface: Surface, occluder: bool) {
        debug_assert_eq!(obj as usize + 1, self.objects.len());
        self.prims.push(Prim {
            shape,
            object: obj,
            surface,
            occluder,
        });
        self.objects[obj as usize].prims.end = self.prims.len();
    }

    fn push_box(
        &mut self,
        obj: u32,
        min: [f64; 3],
        max: [f64; 3],
        surface: Surface,
        occluder: bool,
    ) {
        self.push_prim(obj, Shape::Box { min, max }, surface, occluder);
    }

    /// Ground objects: one per street (its road, parking strips and pavements), one per block,
    /// one per ring strip and corner.
    fn add_ground(&mut self) {
        let hw = self.profile.half_width();
        let (x_first, x_last) = (self.xs[0], self.xs[self.xs.len() - 1]);
        let (y_first, y_last) = (self.ys[0], self.ys[self.ys.len() - 1]);
        let road_rgb = [92, 94, 98];
        let yard_rgb = [104, 118, 80];
        for j in 0..self.ys.len() {
            let y = self.ys[j];
            let o = self.new_object(ObjectKind::Ground, Presence::Both, Change::None, road_rgb);
            self.objects[o as usize].ground.push(Rect {
                x0: x_first - hw,
                y0: y - hw,
                x1: x_last + hw,
                y1: y + hw,
            });
        }
        for i in 0..self.xs.len() {
            let x = self.xs[i];
            let o = self.new_object(ObjectKind::Ground, Presence::Both, Change::None, road_rgb);
            for j in 0..self.ys.len() - 1 {
                self.objects[o as usize].ground.push(Rect {
                    x0: x - hw,
                    y0: self.ys[j] + hw,
                    x1: x + hw,
                    y1: self.ys[j + 1] - hw,
                });
            }
        }
        for j in 0..self.ys.len() - 1 {
            for i in 0..self.xs.len() - 1 {
                let o = self.new_object(ObjectKind::Ground, Presence::Both, Change::None, yard_rgb);
                self.objects[o as usize].ground.push(Rect {
                    x0: self.xs[i] + hw,
                    y0: self.ys[j] + hw,
                    x1: self.xs[i + 1] - hw,
                    y1: self.ys[j + 1] - hw,
                });
            }
        }
        let e = self.extent;
        let ring = [
            Rect {
                x0: x_first - hw,
                y0: e.y0,
                x1: x_last + hw,
                y1: y_first - hw,
            },
            Rect {
                x0: x_first - hw,
                y0: y_last + hw,
                x1: x_last + hw,
                y1: e.y1,
            },
            Rect {
                x0: e.x0,
                y0: y_first - hw,
                x1: x_first - hw,
                y1: y_last + hw,
            },
            Rect {
                x0: x_last + hw,
                y0: y_first - hw,
                x1: e.x1,
                y1: y_last + hw,
            },
            Rect {
                x0: e.x0,
                y0: e.y0,
                x1: x_first - hw,
                y1: y_first - hw,
            },
            Rect {
                x0: x_last + hw,
                y0: e.y0,
                x1: e.x1,
                y1: y_first - hw,
            },
            Rect {
                x0: e.x0,
                y0: y_last + hw,
                x1: x_first - hw,
                y1: e.y1,
            },
            Rect {
                x0: x_last + hw,
                y0: y_last + hw,
                x1: e.x1,
                y1: e.y1,
            },
        ];
        for r in ring {
            let o = self.new_object(ObjectKind::Ground, Presence::Both, Change::None, yard_rgb);
            self.objects[o as usize].ground.push(r);
        }
    }

    /// The surface class of the ground at a local xy.
    pub(crate) fn ground_surface(&self, x: f64, y: f64) -> Surface {
        let p = &self.profile;
        let hw = p.half_width();
        let near = |v: &[f64], q: f64| {
            v.iter()
                .map(|c| (q - c).abs())
                .fold(f64::INFINITY, f64::min)
        };
        let (x_first, x_last) = (self.xs[0], self.xs[self.xs.len() - 1]);
        let (y_first, y_last) = (self.ys[0], self.ys[self.ys.len() - 1]);
        let oy = near(&self.ys, y);
        let ox = near(&self.xs, x);
        let in_h = oy <= hw && x >= x_first - hw && x <= x_last + hw;
        let in_v = ox <= hw && y >= y_first - hw && y <= y_last + hw;
        match (in_h, in_v) {
            (true, true) => {
                if oy <= p.kerb_half() || ox <= p.kerb_half() {
                    Surface::Road
                } else {
                    Surface::Pavement
                }
            }
            (true, false) => self.street_surface(oy, x),
            (false, true) => self.street_surface(ox, y),
            (false, false) => Surface::Yard,
        }
    }

    /// Surface at distance `o` from a street's centre line, `s` along it.
    fn street_surface(&self, o: f64, s: f64) -> Surface {
        let p = &self.profile;
        const HALF_LINE_M: f64 = 0.08;
        if (o - p.kerb_half()).abs() < 0.12 {
            return Surface::Marking; // kerb stones
        }
        if o <= p.road_half() + HALF_LINE_M {
            for k in 0..=p.lanes_per_dir {
                let line = k as f64 * p.lane_w;
                // The centre and edge lines are solid, lane lines dashed (3 m of every 9 m).
                let solid = k == 0 || k == p.lanes_per_dir;
                if (o - line).abs() < HALF_LINE_M && (solid || s.rem_euclid(9.0) < 3.0) {
                    return Surface::Marking;
                }
            }
            return Surface::Road;
        }
        if o <= p.kerb_half() {
            Surface::Road
        } else {
            Surface::Pavement
        }
    }

    fn rows(&self, rng: &mut SynthRng) -> Vec<Row> {
        let hw = self.profile.half_width();
        let mut rows = Vec::new();
        for j in 0..self.ys.len() - 1 {
            for i in 0..self.xs.len() - 1 {
                let (x0, x1) = (self.xs[i] + hw, self.xs[i + 1] - hw);
                let (y0, y1) = (self.ys[j] + hw, self.ys[j + 1] - hw);
                let mid = 0.5 * (y0 + y1) + rng.range(-6.0, 6.0);
                rows.push(Row {
                    along: Axis::X,
                    a0: x0,
                    a1: x1,
                    d0: y0,
                    d1: mid,
                    front_at_d0: true,
                    end_streets: true,
                });
                rows.push(Row {
                    along: Axis::X,
                    a0: x0,
                    a1: x1,
                    d0: mid,
                    d1: y1,
                    front_at_d0: false,
                    end_streets: true,
                });
            }
        }
        let e = self.extent;
        let (x_first, x_last) = (self.xs[0] - hw, self.xs[self.xs.len() - 1] + hw);
        let (y_first, y_last) = (self.ys[0] - hw, self.ys[self.ys.len() - 1] + hw);
        rows.push(Row {
            along: Axis::X,
            a0: x_first,
            a1: x_last,
            d0: e.y0,
            d1: y_first,
            front_at_d0: false,
            end_streets: false,
        });
        rows.push(Row {
            along: Axis::X,
            a0: x_first,
            a1: x_last,
            d0: y_last,
            d1: e.y1,
            front_at_d0: true,
            end_streets: false,
        });
        rows.push(Row {
            along: Axis::Y,
            a0: y_first,
            a1: y_last,
            d0: e.x0,
            d1: x_first,
            front_at_d0: false,
            end_streets: false,
        });
        rows.push(Row {
            along: Axis::Y,
            a0: y_first,
            a1: y_last,
            d0: x_last,
            d1: e.x1,
            front_at_d0: true,
            end_streets: false,
        });
        rows
    }

    fn lots(&self, rows: &[Row], rng: &mut SynthRng) -> Vec<Lot> {
        let business = self.style == Style::Business;
        let (w_min, w_max) = if business { (24.0, 50.0) } else { (12.0, 22.0) };
        let mut lots = Vec::new();
        for row in rows {
            // Split the row into lot widths; a short remainder joins the last lot.
            let mut cuts = vec![row.a0];
            loop {
                let last = *cuts.last().unwrap_or(&row.a0);
                let w = rng.range(w_min, w_max);
                if row.a1 - (last + w) < w_min {
                    cuts.push(row.a1);
                    break;
                }
                cuts.push(last + w);
            }
            let n = cuts.len() - 1;
            let row_depth = row.d1 - row.d0;
            for k in 0..n {
                let (l0, l1) = (cuts[k], cuts[k + 1]);
                let end0 = k == 0 && row.end_streets;
                let end1 = k + 1 == n && row.end_streets;
                let side = |end: bool, rng: &mut SynthRng| {
                    if end {
                        rng.range(2.0, 5.0)
                    } else if business {
                        rng.range(0.5, 4.0)
                    } else {
                        rng.range(1.0, 3.0)
                    }
                };
                let g0 = side(end0, rng);
                let g1 = side(end1, rng);
                let setback = if business {
                    rng.range(2.0, 8.0)
                } else {
                    rng.range(3.0, 7.0)
                };
                let rear = rng.range(1.5, 4.0);
                let want = if business {
                    rng.range(14.0, 35.0)
                } else {
                    rng.range(9.0, 16.0)
                };
                let depth = want.min(row_depth - setback - rear);
                let (front, inward) = if row.front_at_d0 {
                    (row.d0, 1.0)
                } else {
                    (row.d1, -1.0)
                };
                let da = front + inward * setback;
                let db = front + inward * (setback + depth.max(0.0));
                let foot = [l0 + g0, l1 - g1, da.min(db), da.max(db)];
                let height = if business {
                    rng.lognormal(32.0, 0.55).clamp(9.0, 160.0)
                } else if rng.chance(0.12) {
                    rng.range(14.0, 26.0)
                } else {
                    rng.range(5.5, 10.5)
                };
                let usable = depth >= 6.0 && foot[1] - foot[0] >= 6.0;
                let empty = !usable || (!business && rng.chance(0.03));
                let yard_tree = !business && setback >= 4.5 && rng.chance(0.45);
                lots.push(Lot {
                    along: row.along,
                    l0,
                    l1,
                    front,
                    inward,
                    foot,
                    height,
                    state: if empty {
                        LotState::Empty
                    } else {
                        LotState::Building
                    },
                    crane: false,
                    yard_tree,
                });
            }
        }
        lots
    }

    /// Emits the objects of one lot: its building, and the fence and crane of a site.
    fn emit_lot(&mut self, lot: &Lot, rng: &mut SynthRng) {
        let business = self.style == Style::Business;
        let (presence, change) = match lot.state {
            LotState::Building => (Some(Presence::Both), Change::None),
            LotState::Demolished => (Some(Presence::Before), Change::Demolished),
            LotState::Built => (Some(Presence::After), Change::Built),
            LotState::Site | LotState::Empty => (None, Change::None),
        };
        let to_box = |along: Axis, a0: f64, a1: f64, d0: f64, d1: f64, z0: f64, z1: f64| {
            let [x0, y0] = along.join(a0, d0);
            let [x1, y1] = along.join(a1, d1);
            ([x0.min(x1), y0.min(y1), z0], [x0.max(x1), y0.max(y1), z1])
        };
        let [f0, f1, g0, g1] = lot.foot;
        if let Some(presence) = presence {
            let shade = rng.range(0.0, 1.0);
            let rgb = if business {
                let v = (120.0 + 90.0 * shade) as u8;
                [v, v.saturating_add(6), v.saturating_add(14)]
            } else {
                [
                    (170.0 + 60.0 * shade) as u8,
                    (150.0 + 50.0 * shade) as u8,
                    (120.0 + 40.0 * shade) as u8,
                ]
            };
            let o = self.new_object(ObjectKind::Building, presence, change, rgb);
            let tall = business && lot.height > 45.0 && f1 - f0 > 20.0 && g1 - g0 > 20.0;
            if tall {
                let podium = rng.range(9.0, 15.0);
                let (lo, hi) = to_box(lot.along, f0, f1, g0, g1, 0.0, podium);
                self.push_box(o, lo, hi, Surface::Building, true);
                let inset = [
                    rng.range(2.0, 6.0),
                    rng.range(2.0, 6.0),
                    rng.range(2.0, 6.0),
                    rng.range(2.0, 6.0),
                ];
                let (lo, hi) = to_box(
                    lot.along,
                    f0 + inset[0],
                    f1 - inset[1],
                    g0 + inset[2],
                    g1 - inset[3],
                    podium,
                    lot.height,
                );
                self.push_box(o, lo, hi, Surface::Building, true);
            } else {
                let (lo, hi) = to_box(lot.along, f0, f1, g0, g1, 0.0, lot.height);
                self.push_box(o, lo, hi, Surface::Building, true);
            }
        }
        // A construction site in the epoch(s) without the building: a hoarding along the
        // front and perhaps a tower crane.
        let site = match lot.state {
            LotState::Demolished => Some((Presence::After, Change::Placed, Change::PutUp)),
            LotState::Built => Some((Presence::Before, Change::Removed, Change::TakenDown)),
            LotState::Site => Some((Presence::Both, Change::None, Change::None)),
            _ => None,
        };
        if let Some((presence, fence_change, crane_change)) = site {
            let o = self.new_object(ObjectKind::Barrier, presence, fence_change, [210, 200, 60]);
            let d_in = lot.front + lot.inward * 0.4;
            let d_out = lot.front + lot.inward * 0.7;
            let (lo, hi) = to_box(
                lot.along,
                lot.l0 + 0.5,
                lot.l1 - 0.5,
                d_in.min(d_out),
                d_in.max(d_out),
                0.0,
                2.2,
            );
            self.push_box(o, lo, hi, Surface::Barrier, true);
            if lot.crane {
                self.emit_crane(lot, presence, crane_change, rng);
            }
        }
        if lot.yard_tree {
            let d = lot.front + lot.inward * 2.2;
            let a = rng.range(lot.l0 + 3.0, (lot.l1 - 3.0).max(lot.l0 + 3.0));
            let [x, y] = lot.along.join(a, d);
            let (presence, change, young) = tree_fate(rng, 0.9);
            self.emit_tree([x, y], presence, change, young, rng);
        }
    }

    fn emit_crane(&mut self, lot: &Lot, presence: Presence, change: Change, rng: &mut SynthRng) {
        let business = self.style == Style::Business;
        let [f0, f1, g0, g1] = lot.foot;
        let a = 0.5 * (f0 + f1) + rng.range(-0.2, 0.2) * (f1 - f0);
        let d = 0.5 * (g0 + g1);
        let [cx, cy] = lot.along.join(a, d);
        let h = if business {
            rng.range(55.0, 85.0)
        } else {
            rng.range(28.0, 42.0)
        };
        let jib = if business {
            rng.range(40.0, 60.0)
        } else {
            rng.range(25.0, 40.0)
        };
        let counter = rng.range(11.0, 16.0);
        let o = self.new_object(ObjectKind::Crane, presence, change, [230, 190, 30]);
        let m = 1.0;
        self.push_box(
            o,
            [cx - m, cy - m, 0.0],
            [cx + m, cy + m, h],
            Surface::Crane,
            false,
        );
        self.push_box(
            o,
            [cx - 0.6, cy - 0.6, h + 1.8],
            [cx + 0.6, cy + 0.6, h + 8.0],
            Surface::Crane,
            false,
        );
        let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
        let (jz0, jz1) = (h, h + 1.8);
        let along_x = rng.chance(0.5);
        let span = |from: f64, to: f64| (from.min(to), from.max(to));
        if along_x {
            let (a0, a1) = span(cx - sign * counter, cx + sign * jib);
            self.push_box(
                o,
                [a0, cy - 0.8, jz0],
                [a1, cy + 0.8, jz1],
                Surface::Crane,
                false,
            );
            let w = cx - sign * (counter - 2.0);
            self.push_box(
                o,
                [w - 1.5, cy - 1.5, h - 2.5],
                [w + 1.5, cy + 1.5, h],
                Surface::Crane,
                false,
            );
        } else {
            let (a0, a1) = span(cy - sign * counter, cy + sign * jib);
            self.push_box(
                o,
                [cx - 0.8, a0, jz0],
                [cx + 0.8, a1, jz1],
                Surface::Crane,
                false,
            );
            let w = cy - sign * (counter - 2.0);
            self.push_box(
                o,
                [cx - 1.5, w - 1.5, h - 2.5],
                [cx + 1.5, w + 1.5, h],
                Surface::Crane,
                false,
            );
        }
    }

    fn emit_tree(
        &mut self,
        xy: [f64; 2],
        presence: Presence,
        change: Change,
        young: bool,
        rng: &mut SynthRng,
    ) {
        let g = rng.range(0.0, 1.0);
        let o = self.new_object(
            ObjectKind::Tree,
            presence,
            change,
            [
                (50.0 + 40.0 * g) as u8,
                (100.0 + 50.0 * g) as u8,
                (40.0 + 20.0 * g) as u8,
            ],
        );
        let (trunk_r, base, crown_r) = if young {
            (0.08, rng.range(1.6, 2.0), rng.range(0.8, 1.4))
        } else {
            (
                rng.range(0.15, 0.3),
                rng.range(3.0, 4.0),
                rng.range(2.0, 3.5),
            )
        };
        let cz = base + 0.9 * crown_r;
        self.push_prim(
            o,
            Shape::Cylinder {
                center: xy,
                radius: trunk_r,
                z_min: 0.0,
                z_max: base + 0.5 * crown_r,
            },
            Surface::Bark,
            true,
        );
        self.push_prim(
            o,
            Shape::Sphere {
                center: [xy[0], xy[1], cz],
                radius: crown_r,
            },
            Surface::Foliage,
            true,
        );
    }

    /// Whether along-coordinate `s` of a street lies within `margin` of a cross street.
    fn near_crossing(&self, street: &Street, s: f64, margin: f64) -> bool {
        let cross = match street.axis {
            Axis::X => &self.xs,
            Axis::Y => &self.ys,
        };
        let hw = self.profile.half_width();
        cross.iter().any(|c| (s - c).abs() < hw + margin)
    }

    /// Street trees along pavements: some streets have rows of them; a few are cut, young ones
    /// are planted in gaps and some bare streets get a whole new row.
    fn add_street_trees(&mut self, rng: &mut SynthRng) {
        let business = self.style == Style::Business;
        let offset = self.profile.kerb_half() + 1.0;
        let streets = self.streets.clone();
        for street in &streets {
            for side in [-1.0, 1.0] {
                let has = rng.chance(if business { 0.45 } else { 0.6 });
                let new_row = !has && rng.chance(0.08);
                if !has && !new_row {
                    continue;
                }
                let mut s = street.from + rng.range(4.0, 10.0);
                while s < street.to - 4.0 {
                    if !self.near_crossing(street, s, 4.0) {
                        let [x, y] = street.axis.join(s, street.centre + side * offset);
                        if new_row {
                            self.emit_tree([x, y], Presence::After, Change::Planted, true, rng);
                        } else if rng.chance(0.86) {
                            let (presence, change, young) = tree_fate(rng, 0.95);
                            self.emit_tree([x, y], presence, change, young, rng);
                        } else if rng.chance(0.3) {
                            self.emit_tree([x, y], Presence::After, Change::Planted, true, rng);
                        }
                    }
                    s += rng.range(9.0, 13.0);
                }
            }
        }
    }

    /// Parking strips: roadwork barriers first, then parked vehicles that stay, leave, move
    /// or arrive between the epochs.
    fn add_parking_and_roadworks(&mut self, rng: &mut SynthRng) {
        let business = self.style == Style::Business;
        let occupancy = if business { 0.4 } else { 0.55 };
        let lane_off = self.profile.road_half() + 0.5 * self.profile.park_w;
        let streets = self.streets.clone();
        for street in &streets {
            for side in [-1.0, 1.0] {
                let across = street.centre + side * lane_off;
                let mut slots: Vec<f64> = Vec::new();
                let mut s = street.from + 2.0;
                while s + SLOT_M < street.to - 2.0 {
                    let c = s + 0.5 * SLOT_M;
                    if !self.near_crossing(street, c, 0.5 * SLOT_M + 1.0) {
                        slots.push(c);
                    }
                    s += SLOT_M;
                }
                // Roadworks: a run of barriers in the strip.
                let mut blocked = vec![false; slots.len()];
                let len_slots = 2 + rng.below(4) as usize;
                let works = slots.len() > 6 && rng.chance(0.22);
                let start = rng.below((slots.len().saturating_sub(len_slots)) as u64) as usize;
                // A run of consecutive slots only (the slot list skips the crossings).
                let contiguous = works
                    && slots[start + len_slots - 1] - slots[start]
                        < (len_slots - 1) as f64 * SLOT_M + 1e-6;
                if contiguous {
                    let (a0, a1) = (
                        slots[start] - 0.5 * SLOT_M + 0.5,
                        slots[start + len_slots - 1] + 0.5 * SLOT_M - 0.5,
                    );
                    let u = rng.unit();
                    let (presence, change) = if u < 0.3 {
                        (Presence::Both, Change::None)
                    } else if u < 0.65 {
                        (Presence::After, Change::Placed)
                    } else {
                        (Presence::Before, Change::Removed)
                    };
                    let o = self.new_object(ObjectKind::Barrier, presence, change, [235, 120, 40]);
                    let [x0, y0] = street.axis.join(a0, across - 0.3);
                    let [x1, y1] = street.axis.join(a1, across + 0.3);
                    self.push_box(
                        o,
                        [x0.min(x1), y0.min(y1), 0.0],
                        [x0.max(x1), y0.max(y1), 0.95],
                        Surface::Barrier,
                        true,
                    );
                    for b in &mut blocked[start..start + len_slots] {
                        *b = true;
                    }
                }
                // Vehicles: per slot, who parks there before and after.
                let n = slots.len();
                let mut before: Vec<Option<VehicleDims>> = vec![None; n];
                let mut after_taken = vec![false; n];
                for k in 0..n {
                    if !blocked[k] && rng.chance(occupancy) {
                        before[k] = Some(VehicleDims::draw(rng));
                    }
                }
                let mut moves: Vec<(usize, usize)> = Vec::new();
                let mut fate: Vec<Presence> = vec![Presence::Both; n];
                for k in 0..n {
                    if before[k].is_none() {
                        continue;
                    }
                    if rng.chance(0.55) {
                        after_taken[k] = true;
                        continue;
                    }
                    fate[k] = Presence::Before;
                    if rng.chance(0.35) {
                        // Move to a free slot within five slots either way.
                        let lo = k.saturating_sub(5);
                        let hi = (k + 6).min(n);
                        let free: Vec<usize> = (lo..hi)
                            .filter(|&j| {
                                j != k && !blocked[j] && before[j].is_none() && !after_taken[j]
                            })
                            .collect();
                        if !free.is_empty() {
                            let j = free[rng.below(free.len() as u64) as usize];
                            after_taken[j] = true;
                            moves.push((k, j));
                        }
                    }
                }
                for k in 0..n {
                    if let Some(dims) = before[k] {
                        let moved_to = moves.iter().find(|m| m.0 == k).map(|m| m.1);
                        let (presence, change) = match (fate[k], moved_to) {
                            (Presence::Both, _) => (Presence::Both, Change::None),
                            (_, Some(_)) => (Presence::Before, Change::MovedFrom),
                            _ => (Presence::Before, Change::Removed),
                        };
                        let jitter = (rng.range(-0.4, 0.4), rng.range(-0.15, 0.15));
                        self.emit_vehicle(
                            street,
                            slots[k] + jitter.0,
                            across + jitter.1,
                            dims,
                            presence,
                            change,
                        );
                        if let Some(j) = moved_to {
                            let jitter = (rng.range(-0.4, 0.4), rng.range(-0.15, 0.15));
                            self.emit_vehicle(
                                street,
                                slots[j] + jitter.0,
                                across + jitter.1,
                                dims,
                                Presence::After,
                                Change::MovedTo,
                            );
                        }
                    } else if !blocked[k] && !after_taken[k] && rng.chance(0.22) {
                        let dims = VehicleDims::draw(rng);
                        let jitter = (rng.range(-0.4, 0.4), rng.range(-0.15, 0.15));
                        self.emit_vehicle(
                            street,
                            slots[k] + jitter.0,
                            across + jitter.1,
                            dims,
                            Presence::After,
                            Change::Added,
                        );
                    }
                }
            }
        }
    }

    fn emit_vehicle(
        &mut self,
        street: &Street,
        along: f64,
        across: f64,
        d: VehicleDims,
        presence: Presence,
        change: Change,
    ) {
        let o = self.new_object(ObjectKind::Vehicle, presence, change, d.rgb);
        let bx = |a0: f64, a1: f64, c0: f64, c1: f64, z0: f64, z1: f64| {
            let [x0, y0] = street.axis.join(a0, c0);
            let [x1, y1] = street.axis.join(a1, c1);
            ([x0.min(x1), y0.min(y1), z0], [x0.max(x1), y0.max(y1), z1])
        };
        let (hl, hwid) = (0.5 * d.length, 0.5 * d.width);
        if d.van {
            let (lo, hi) = bx(
                along - hl,
                along + hl,
                across - hwid,
                across + hwid,
                0.3,
                d.height,
            );
            self.push_box(o, lo, hi, Surface::Vehicle, true);
        } else {
            let (lo, hi) = bx(
                along - hl,
                along + hl,
                across - hwid,
                across + hwid,
                0.25,
                0.95,
            );
            self.push_box(o, lo, hi, Surface::Vehicle, true);
            let cab = 0.27 * d.length;
            let shift = -0.05 * d.length;
            let (lo, hi) = bx(
                along + shift - cab,
                along + shift + cab,
                across - hwid + 0.08,
                across + hwid - 0.08,
                0.95,
                d.height,
            );
            self.push_box(o, lo, hi, Surface::Vehicle, true);
        }
    }

    /// Makes sure at least one tree is planted between the epochs (small cities may have none).
    fn ensure_planted_tree(&mut self, rng: &mut SynthRng) {
        if self.objects.iter().any(|o| o.change == Change::Planted) {
            return;
        }
        // Plant one on the first street's pavement, away from crossings.
        let street = self.streets[0];
        let offset = -(self.profile.kerb_half() + 1.0);
        let mut s = street.from + 8.0;
        while self.near_crossing(&street, s, 4.0) && s < street.to {
            s += 1.0;
        }
        let [x, y] = street.axis.join(s, street.centre + offset);
        self.emit_tree([x, y], Presence::After, Change::Planted, true, rng);
    }
}

#[derive(Debug, Clone, Copy)]
struct VehicleDims {
    van: bool,
    length: f64,
    width: f64,
    height: f64,
    rgb: [u8; 3],
}

impl VehicleDims {
    fn draw(rng: &mut SynthRng) -> Self {
        const PAINT: [[u8; 3]; 8] = [
            [200, 200, 205],
            [30, 30, 35],
            [150, 20, 25],
            [20, 50, 130],
            [230, 230, 230],
            [120, 120, 125],
            [60, 90, 60],
            [200, 160, 40],
        ];
        let rgb = PAINT[rng.below(PAINT.len() as u64) as usize];
        if rng.chance(0.2) {
            VehicleDims {
                van: true,
                length: rng.range(4.8, 5.6),
                width: rng.range(1.9, 2.05),
                height: rng.range(1.9, 2.3),
                rgb,
            }
        } else {
            VehicleDims {
                van: false,
                length: rng.range(4.1, 4.9),
                width: rng.range(1.72, 1.9),
                height: rng.range(1.4, 1.55),
                rgb,
            }
        }
    }
}

/// An existing tree's fate: kept (`keep`), else cut; never young.
fn tree_fate(rng: &mut SynthRng, keep: f64) -> (Presence, Change, bool) {
    if rng.chance(keep) {
        (Presence::Both, Change::None, false)
    } else {
        (Presence::Before, Change::Cut, false)
    }
}

fn profile_for(style: Style) -> StreetProfile {
    match style {
        Style::Business => StreetProfile {
            lanes_per_dir: 2,
            lane_w: 3.3,
            park_w: 2.4,
            pavement_w: 5.0,
        },
        Style::Residential => StreetProfile {
            lanes_per_dir: 1,
            lane_w: 3.3,
            park_w: 2.4,
            pavement_w: 3.5,
        },
    }
}

/// Decides which lots change: buildings demolished (a site after), built (a site before), and
/// sites in both epochs. At least one of the first two each when the city has lots.
fn plan_lot_changes(lots: &mut [Lot], style: Style, rng: &mut SynthRng) {
    let (p_demolish, p_build, p_site) = match style {
        Style::Business => (0.025, 0.025, 0.015),
        Style::Residential => (0.015, 0.015, 0.01),
    };
    for lot in lots.iter_mut() {
        if lot.state != LotState::Building {
            continue;
        }
        let u = rng.unit();
        lot.state = if u < p_demolish {
            LotState::Demolished
        } else if u < p_demolish + p_build {
            LotState::Built
        } else if u < p_demolish + p_build + p_site {
            LotState::Site
        } else {
            LotState::Building
        };
        lot.crane = match lot.state {
            LotState::Demolished | LotState::Built => rng.chance(0.6),
            LotState::Site => rng.chance(0.5),
            _ => false,
        };
    }
    for want in [LotState::Demolished, LotState::Built] {
        if lots.iter().any(|l| l.state == want) {
            continue;
        }
        let candidates: Vec<usize> = (0..lots.len())
            .filter(|&i| lots[i].state == LotState::Building)
            .collect();
        if candidates.is_empty() {
            continue;
        }
        let i = candidates[rng.below(candidates.len() as u64) as usize];
        lots[i].state = want;
        lots[i].crane = true;
    }
    // A lot that just changed state keeps no yard tree in its way.
    for lot in lots.iter_mut() {
        if lot.state != LotState::Building {
            lot.yard_tree = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(style: Style) -> Scene {
        let params = SynthParams {
            blocks_x: 2,
            blocks_y: 2,
            style,
            ..SynthParams::default()
        };
        Scene::build(&params)
    }

    #[test]
    fn layout_has_every_kind_and_change() {
        for style in [Style::Business, Style::Residential] {
            let s = small(style);
            for kind in ObjectKind::ALL {
                assert!(
                    s.objects.iter().any(|o| o.kind == kind),
                    "{style:?} lacks {kind:?}"
                );
            }
            for change in [
                Change::Demolished,
                Change::Built,
                Change::PutUp,
                Change::TakenDown,
                Change::Planted,
                Change::Placed,
                Change::Removed,
            ] {
                assert!(
                    s.objects.iter().any(|o| o.change == change),
                    "{style:?} lacks {change:?}"
                );
            }
            // Ids are 1.. in order, bounds are set, changed objects are one-epoch objects.
            for (i, o) in s.objects.iter().enumerate() {
                assert_eq!(o.id as usize, i + 1);
                assert!(!o.bounds.is_empty());
                assert_eq!(o.changed(), o.change != Change::None);
            }
        }
    }

    #[test]
    fn buildings_are_set_back_and_do_not_overlap_streets() {
        let s = small(Style::Business);
        let hw = s.profile.half_width();
        for o in s.objects.iter().filter(|o| o.kind == ObjectKind::Building) {
            let b = o.bounds;
            for &x in &s.xs {
                assert!(
                    b.max[0] < x - hw
                        || b.min[0] > x + hw
                        || b.max[1] < s.ys[0] - hw
                        || b.min[1] > s.ys[s.ys.len() - 1] + hw
                );
            }
            for &y in &s.ys {
                assert!(
                    b.max[1] < y - hw
                        || b.min[1] > y + hw
                        || b.max[0] < s.xs[0] - hw
                        || b.min[0] > s.xs[s.xs.len() - 1] + hw
                );
            }
        }
        // No two buildings of the same epoch overlap.
        let bs: Vec<&Object> = s
            .objects
            .iter()
            .filter(|o| o.kind == ObjectKind::Building)
            .collect();
        for (i, a) in bs.iter().enumerate() {
            for b in &bs[i + 1..] {
                let both = Epoch::BOTH
                    .iter()
                    .any(|&e| a.presence.in_epoch(e) && b.presence.in_epoch(e));
                if both {
                    let overlap = a.bounds.min[0] < b.bounds.max[0] - 1e-9
                        && b.bounds.min[0] < a.bounds.max[0] - 1e-9
                        && a.bounds.min[1] < b.bounds.max[1] - 1e-9
                        && b.bounds.min[1] < a.bounds.max[1] - 1e-9;
                    assert!(!overlap, "buildings {} and {} overlap", a.id, b.id);
                }
            }
        }
    }

    #[test]
    fn ground_classes() {
        let s = small(Style::Residential);
        let y = s.ys[1];
        let x = 0.5 * (s.xs[0] + s.xs[1]) + 1.5; // a dashed-line-free spot mid block
        assert_eq!(s.ground_surface(x, y + 1.6), Surface::Road);
        assert_eq!(
            s.ground_surface(x, y + s.profile.kerb_half() + 1.5),
            Surface::Pavement
        );
        assert_eq!(
            s.ground_surface(x, y + s.profile.half_width() + 10.0),
            Surface::Yard
        );
        assert_eq!(s.ground_surface(x, y + 0.02), Surface::Marking);
        assert_eq!(s.ground_surface(s.xs[1] + 0.5, y + 0.5), Surface::Road);
    }

    #[test]
    fn area_gives_about_that_many_blocks() {
        let params = SynthParams {
            area_km2: Some(1.0),
            ..SynthParams::default()
        };
        let s = Scene::build(&params);
        assert!((0.7..1.4).contains(&s.area_km2()), "{}", s.area_km2());
    }

    #[test]
    fn world_frame_rotates_then_translates() {
        let w = WorldFrame {
            origin: [370_000.0, 143_000.0, 15.0],
            bearing_rad: std::f64::consts::FRAC_PI_2,
        };
        let p = w.local_to_world([10.0, 0.0, 1.0]);
        assert!((p[0] - 370_000.0).abs() < 1e-9 && (p[1] - 143_010.0).abs() < 1e-9 && p[2] == 16.0);
        let r = w.rotation() * nalgebra::Vector3::new(10.0, 0.0, 1.0);
        assert!((r.y - 10.0).abs() < 1e-9);
    }
}
