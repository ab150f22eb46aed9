//! Tests of tile registration and the blended field.
//!
//! They exercise [`super::register_tile`], the stage-4 entry the pipeline calls per tile, and
//! the [`super::WarpField`] that compare and stitch evaluate.

use super::*;

/// Deterministic LCG in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }
}

/// A little town over `[x0, x0+size]²`: ground plus box buildings with walls, `n` points.
fn town(x0: [f64; 2], size: f64, n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut r = Lcg(seed);
    let mut boxes = Vec::new();
    let mut g = Lcg(7); // the same buildings for every seed
    for _ in 0..((size / 12.0) as usize).pow(2).max(4) {
        let cx = x0[0] + g.next() * size;
        let cy = x0[1] + g.next() * size;
        boxes.push((
            cx,
            cy,
            3.0 + g.next() * 6.0,
            3.0 + g.next() * 6.0,
            5.0 + g.next() * 20.0,
        ));
    }
    let mut pts = Vec::with_capacity(n);
    while pts.len() < n {
        if r.next() < 0.3 {
            pts.push([
                x0[0] + r.next() * size,
                x0[1] + r.next() * size,
                0.1 * r.next(),
            ]);
        } else {
            let b = boxes[(r.next() * boxes.len() as f64) as usize % boxes.len()];
            let (u, h) = (r.next(), r.next() * b.4);
            let side = (r.next() * 4.0) as usize;
            let p = match side {
                0 => [b.0 - b.2 + 2.0 * b.2 * u, b.1 - b.3, h],
                1 => [b.0 - b.2 + 2.0 * b.2 * u, b.1 + b.3, h],
                2 => [b.0 - b.2, b.1 - b.3 + 2.0 * b.3 * u, h],
                _ => [b.0 + b.2, b.1 - b.3 + 2.0 * b.3 * u, h],
            };
            pts.push(p);
        }
    }
    pts
}

fn cloud(pts: &[[f64; 3]]) -> Cloud {
    let mut c = Cloud::default();
    for (i, p) in pts.iter().enumerate() {
        c.push_xyz(*p, i as u64);
    }
    c
}

/// A known smooth drift: translation plus one Gaussian bump.
fn drift(p: [f64; 3], origin: [f64; 2]) -> [f64; 3] {
    let dx = p[0] - origin[0] - 60.0;
    let dy = p[1] - origin[1] - 50.0;
    let g = (-(dx * dx + dy * dy) / (70.0f64 * 70.0)).exp();
    [1.8 + 0.8 * g, -1.2 + 0.6 * g, 0.3 + 0.2 * g]
}

fn cfg(opt: Optimizer) -> RegisterConfig {
    RegisterConfig {
        optimizer: opt,
        point_budget: 16000,
        ..RegisterConfig::default()
    }
}

#[test]
fn fast_recovers_a_known_warp() {
    let o = [370_000.0, 143_000.0];
    let before = town([o[0] - 20.0, o[1] - 20.0], 160.0, 12_000, 1);
    // After: another sample of the same town, moved by the drift.
    let truth = town([o[0] - 20.0, o[1] - 20.0], 160.0, 12_000, 2);
    let after: Vec<[f64; 3]> = truth
        .iter()
        .map(|&p| {
            let d = drift(p, o);
            [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
        })
        .collect();
    let tile = TileSpec {
        core_min: o,
        core_max: [o[0] + 120.0, o[1] + 120.0],
        buffer_m: 20.0,
    };
    let tw_cfg = cfg(Optimizer::Fast);
    let tw = register_tile(&cloud(&before), &cloud(&after), &tile, &tw_cfg).unwrap();
    assert!(
        tw.loss_final < tw.loss_initial,
        "{} vs {}",
        tw.loss_final,
        tw.loss_initial
    );
    // The losses the solver reports come from its own searches (its first iterate, its last
    // matching), and they are `ChamferProblem::evaluate`'s to the bit.
    let origin = [o[0], o[1], 0.0];
    let t = tw.rigid_offset_m;
    let prob = ChamferProblem::new(
        budget_points(&cloud(&before), &tile, origin, tw_cfg.point_budget),
        budget_points(&cloud(&after), &tile, origin, tw_cfg.point_budget)
            .iter()
            .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
            .collect(),
        tw_cfg.delta_reg_m2,
        tw_cfg.lambda_reg,
    );
    let zero = RbfWarp::zero(tw.warp.centers.clone(), tw.warp.sigmas.clone());
    assert_eq!(tw.loss_rigid, prob.evaluate(&zero, None).total());
    assert_eq!(tw.loss_final, prob.evaluate(&tw.warp, None).total());
    assert!(tw.loss_final < tw.loss_rigid && tw.loss_rigid < tw.loss_initial);
    let field = WarpField::new(vec![tw]);
    let mut se = 0.0;
    let mut n = 0;
    for (t, a) in truth.iter().zip(&after) {
        if t[0] < o[0] || t[1] < o[1] || t[0] > o[0] + 120.0 || t[1] > o[1] + 120.0 {
            continue;
        }
        let r = field.apply(*a);
        se += (0..3).map(|d| (r[d] - t[d]).powi(2)).sum::<f64>();
        n += 1;
    }
    let rms = (se / n as f64).sqrt();
    assert!(rms < 0.3, "rms {rms}");
}

#[test]
fn zero_drift_stays_put() {
    let o = [500.0, 800.0];
    let before = town([o[0] - 20.0, o[1] - 20.0], 160.0, 16000, 3);
    let after = town([o[0] - 20.0, o[1] - 20.0], 160.0, 16000, 4);
    let tile = TileSpec {
        core_min: o,
        core_max: [o[0] + 120.0, o[1] + 120.0],
        buffer_m: 20.0,
    };
    let tw = register_tile(
        &cloud(&before),
        &cloud(&after),
        &tile,
        &cfg(Optimizer::Fast),
    )
    .unwrap();
    let f = WarpField::new(vec![tw]);
    // Over the core: RMS and max of the invented motion.
    let (mut worst, mut se, mut n): (f64, f64, usize) = (0.0, 0.0, 0);
    for a in &after {
        if a[0] >= o[0] && a[1] >= o[1] && a[0] < o[0] + 120.0 && a[1] < o[1] + 120.0 {
            let d = f.displacement(*a);
            let m2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            worst = worst.max(m2.sqrt());
            se += m2;
            n += 1;
        }
    }
    let rms = (se / n as f64).sqrt();
    eprintln!("zero drift: rms {rms} max {worst}");
    assert!(rms < 0.1 && worst < 0.25, "rms {rms} max {worst}");
}

#[test]
fn direct_lowers_the_loss() {
    let o = [0.0, 0.0];
    let before = town([-20.0, -20.0], 160.0, 3000, 5);
    let after: Vec<[f64; 3]> = town([-20.0, -20.0], 160.0, 3000, 6)
        .iter()
        .map(|&p| {
            let d = drift(p, o);
            [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
        })
        .collect();
    let tile = TileSpec {
        core_min: o,
        core_max: [120.0, 120.0],
        buffer_m: 20.0,
    };
    let mut c = cfg(Optimizer::Direct);
    c.steps = 60;
    c.learning_rate = 0.01;
    let tw = register_tile(&cloud(&before), &cloud(&after), &tile, &c).unwrap();
    assert_eq!(tw.history.len(), 61);
    assert!(
        tw.loss_final < tw.loss_rigid,
        "{} vs {}",
        tw.loss_final,
        tw.loss_rigid
    );
}

/// A registered 150 m tile (30 m buffer) with its core's min corner at `corner` (the origin)
/// and the given rigid offset and warp.
fn tile_warp(corner: [f64; 2], rigid_offset_m: [f64; 3], warp: RbfWarp) -> TileWarp {
    let tile = TileSpec {
        core_min: corner,
        core_max: [corner[0] + 150.0, corner[1] + 150.0],
        buffer_m: 30.0,
    };
    TileWarp::unfitted(tile, rigid_offset_m, warp)
}

#[test]
fn blended_field_is_continuous_across_a_seam() {
    let mk = |x0: f64, w: [f64; 3]| {
        let warp = RbfWarp {
            centers: vec![[75.0, 75.0], [140.0, 20.0]],
            sigmas: vec![60.0, 40.0],
            weights: vec![w, [-w[1], w[0], 0.2]],
        };
        tile_warp([x0, 0.0], [0.5 * w[0], 0.0, 0.1], warp)
    };
    let f = WarpField::new(vec![
        mk(0.0, [1.0, -2.0, 0.3]),
        mk(150.0, [-1.5, 0.7, -0.4]),
    ]);
    // Walk across the seam (x = 150) and both buffer edges (x = 120, 180) in 1 mm steps.
    let mut worst: f64 = 0.0;
    for y in [10.0, 75.0, 140.0] {
        let mut prev = f.displacement([100.0, y, 5.0]);
        let mut x = 100.0;
        while x < 200.0 {
            x += 0.001;
            let d = f.displacement([x, y, 5.0]);
            let j = (0..3).map(|k| (d[k] - prev[k]).powi(2)).sum::<f64>().sqrt();
            worst = worst.max(j);
            prev = d;
        }
    }
    assert!(worst <= 0.01, "jump {worst} m");
    // Exactly at the seam both tiles weigh the same; far inside a core only that tile counts.
    let a = f.tiles[0].displacement([75.0, 75.0, 0.0]);
    assert_eq!(f.displacement([75.0, 75.0, 0.0]), a);
    // A grid warp (the fast solver's shape) goes through its factors: the same to rounding.
    let mut grid = mk(0.0, [0.0; 3]);
    grid.warp = RbfWarp::zero(
        (0..9)
            .map(|i| [25.0 + 50.0 * (i % 3) as f64, 25.0 + 50.0 * (i / 3) as f64])
            .collect(),
        vec![45.0; 9],
    );
    for (i, w) in grid.warp.weights.iter_mut().enumerate() {
        *w = [0.1 * i as f64, -0.05 * i as f64, 0.3];
    }
    let g = WarpField::new(vec![grid]);
    for p in [[75.0, 75.0, 0.0], [10.0, 140.0, 3.0], [-500.0, 80.0, 1.0]] {
        let (d, e) = (g.displacement(p), g.tiles[0].displacement(p));
        assert!(
            (0..3).all(|k| (d[k] - e[k]).abs() <= 1e-12),
            "{p:?}: {d:?} vs {e:?}"
        );
    }
}

/// The field's index (cells half a buffered tile wide, tiles skipped outside their open
/// extent) changes which tiles a point asks, never the sum: over a 3 x 3 grid of grid warps,
/// at points on the cell lines, on buffered and core edges and in between, the displacement
/// has the bits of the plain sum over every tile, in tile order, of each positive weight.
#[test]
fn the_field_index_gives_the_bits_of_the_sum_over_every_tile() {
    let mk = |ix: i32, iy: i32| {
        let (x0, y0) = (150.0 * ix as f64, 150.0 * iy as f64);
        let mut warp = RbfWarp::zero(
            (0..36)
                .map(|i| {
                    let (a, b) = ((i % 6) as f64, (i / 6) as f64);
                    [-12.5 + 35.0 * a, -12.5 + 35.0 * b]
                })
                .collect(),
            vec![40.0; 36],
        );
        for (i, w) in warp.weights.iter_mut().enumerate() {
            let s = (ix * 7 + iy * 3) as f64;
            *w = [0.01 * i as f64 - s * 0.1, 0.3 - 0.02 * i as f64, 0.05 * s];
        }
        tile_warp([x0, y0], [0.2 * ix as f64, -0.3 * iy as f64, 0.1], warp)
    };
    let tiles: Vec<TileWarp> = (-1..=1)
        .flat_map(|iy| (-1..=1).map(move |ix| (ix, iy)))
        .map(|(ix, iy)| mk(ix, iy))
        .collect();
    let f = WarpField::new(tiles.clone());
    let grids: Vec<Option<GridFactors>> = tiles.iter().map(|t| GridFactors::of(&t.warp)).collect();
    assert!(grids.iter().all(Option::is_some));
    let plain = |p: [f64; 3]| {
        let (mut acc, mut wsum) = ([0.0; 3], 0.0);
        for (t, g) in tiles.iter().zip(&grids) {
            let w = t.tile.blend_weight(p);
            if w > 0.0 {
                let d = t.displacement_with(g.as_ref(), p);
                for k in 0..3 {
                    acc[k] += w * d[k];
                }
                wsum += w;
            }
        }
        assert!(wsum > 0.0, "{p:?} is inside the grid");
        [acc[0] / wsum, acc[1] / wsum, acc[2] / wsum]
    };
    // The index's cells are 105 m wide (half of 210): their lines, the buffered edges
    // (core +- 30 m), the core edges, and points in between, along both axes.
    let mut edges: Vec<f64> = vec![-105.0, 0.0, 105.0, 210.0];
    for e in [-150.0, 0.0, 150.0, 300.0] {
        edges.extend([e - 30.0, e, e + 30.0]);
    }
    let mut xs: Vec<f64> = edges
        .iter()
        .flat_map(|&e| [e - 0.5, e - 0.001, e, e + 0.001, e + 0.5])
        .collect();
    xs.extend((0..40).map(|i| -175.0 + 12.37 * i as f64));
    xs.retain(|&x| x > -180.0 && x < 330.0);
    let mut checked = 0;
    for &x in &xs {
        for &y in &xs {
            let p = [x, y, 7.5];
            let (got, want) = (f.displacement(p), plain(p));
            assert_eq!(got.map(f64::to_bits), want.map(f64::to_bits), "{p:?}");
            checked += 1;
        }
    }
    assert!(checked > 2000);
}

#[test]
fn budget_is_deterministic_and_order_free() {
    let pts = town([0.0, 0.0], 100.0, 5000, 9);
    let c1 = cloud(&pts);
    let mut c2 = Cloud::default();
    for i in (0..pts.len()).rev() {
        c2.push_xyz(pts[i], i as u64);
    }
    let tile = TileSpec {
        core_min: [10.0, 10.0],
        core_max: [90.0, 90.0],
        buffer_m: 10.0,
    };
    let a = budget_points(&c1, &tile, [10.0, 10.0, 0.0], 1000);
    let b = budget_points(&c2, &tile, [10.0, 10.0, 0.0], 1000);
    assert_eq!(a.len(), 1000);
    assert_eq!(a, b);
}

#[test]
fn serde_round_trip_and_bad_tiles() {
    let f = WarpField::new(vec![]);
    let s = serde_json::to_string(&f).unwrap();
    let g: WarpField = serde_json::from_str(&s).unwrap();
    assert_eq!(f, g);
    let c = cloud(&town([0.0, 0.0], 50.0, 100, 1));
    let bad = TileSpec {
        core_min: [10.0, 0.0],
        core_max: [0.0, 10.0],
        buffer_m: 1.0,
    };
    assert!(matches!(
        register_tile(&c, &c, &bad, &cfg(Optimizer::Fast)),
        Err(RegisterError::BadTile(_))
    ));
    let empty = TileSpec {
        core_min: [1e6, 0.0],
        core_max: [1e6 + 10.0, 10.0],
        buffer_m: 1.0,
    };
    assert!(matches!(
        register_tile(&c, &c, &empty, &cfg(Optimizer::Fast)),
        Err(RegisterError::TooFewPoints {
            epoch: "before",
            ..
        })
    ));
}

#[test]
fn a_diverged_optimiser_is_an_error_not_a_warp() {
    let o = [0.0, 0.0];
    let before = town(o, 80.0, 3000, 1);
    let after = town(o, 80.0, 3000, 2);
    let tile = TileSpec {
        core_min: o,
        core_max: [60.0, 60.0],
        buffer_m: 10.0,
    };
    let c = RegisterConfig {
        learning_rate: 1e300,
        steps: 20,
        ..cfg(Optimizer::Direct)
    };
    let err = register_tile(&cloud(&before), &cloud(&after), &tile, &c).unwrap_err();
    assert!(
        matches!(
            err,
            RegisterError::Diverged {
                optimizer: "direct",
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("register.learning_rate (now 1e300)"),
        "{err}"
    );
    // The same tile at the paper's rate registers.
    let c = RegisterConfig {
        steps: 20,
        ..cfg(Optimizer::Direct)
    };
    assert!(register_tile(&cloud(&before), &cloud(&after), &tile, &c).is_ok());
}
