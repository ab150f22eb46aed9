//! Change detection on real airborne LiDAR without tracks or cameras (issue 6, item 9): the
//! six Montpellier LiDAR HD tiles (thinned, see `tests/fixtures/montpellier-lidarhd/
//! PROVENANCE.md`) split into two epochs, with changes planted on the real geometry, run
//! through `citydiff detect` as LAZ files.
//!
//! - The two epochs are two samplings of the same surfaces: the even-numbered points of the
//!   fixture are the before epoch, the odd-numbered ones the after epoch (as two passes of a
//!   scanner sample a surface at different places).
//! - A building is demolished: the after epoch loses the points of one roof (a connected set
//!   of class-6 cells) and gains ground points over its footprint.
//! - A block is built on open ground (a 10 m x 10 m x 8 m box: roof and walls), and three
//!   vehicles are parked (4.5 m x 1.8 m x 1.5 m boxes).
//!
//! Without track lengths the stable subset comes from local density, and without cameras the
//! field-of-view check is skipped with a warning in the report.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use citydiff::cloud::Cloud;
use citydiff::crs::Crs;
use citydiff::eval::{read_changes_ply, ChangeKind, Epoch};
use citydiff::io::{self, las};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/montpellier-lidarhd")
}

/// Cells of `CELL_M` on the xy plane.
const CELL_M: f64 = 2.0;

fn cell(p: [f64; 3]) -> (i64, i64) {
    (
        (p[0] / CELL_M).floor() as i64,
        (p[1] / CELL_M).floor() as i64,
    )
}

/// The 8-connected components of a set of cells, largest first (ties by first cell).
fn components(cells: &BTreeSet<(i64, i64)>) -> Vec<BTreeSet<(i64, i64)>> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for &c in cells {
        if !seen.insert(c) {
            continue;
        }
        let mut comp = BTreeSet::from([c]);
        let mut stack = vec![c];
        while let Some((x, y)) = stack.pop() {
            for dx in -1..=1 {
                for dy in -1..=1 {
                    let n = (x + dx, y + dy);
                    if cells.contains(&n) && seen.insert(n) {
                        comp.insert(n);
                        stack.push(n);
                    }
                }
            }
        }
        out.push(comp);
    }
    out.sort_by_key(|c| std::cmp::Reverse(c.len()));
    out
}

/// Points on the surface of a box (roof and walls; no floor), at `spacing_m`.
fn box_points(min: [f64; 3], size: [f64; 3], spacing_m: f64) -> Vec<[f64; 3]> {
    let steps = |len: f64| (len / spacing_m).round().max(1.0) as usize;
    let (nx, ny, nz) = (steps(size[0]), steps(size[1]), steps(size[2]));
    let at = |i: usize, n: usize, len: f64| (i as f64 + 0.5) / n as f64 * len;
    let mut pts = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            pts.push([
                min[0] + at(i, nx, size[0]),
                min[1] + at(j, ny, size[1]),
                min[2] + size[2],
            ]);
        }
    }
    for k in 0..nz {
        let z = min[2] + at(k, nz, size[2]);
        for i in 0..nx {
            let x = min[0] + at(i, nx, size[0]);
            pts.push([x, min[1], z]);
            pts.push([x, min[1] + size[1], z]);
        }
        for j in 0..ny {
            let y = min[1] + at(j, ny, size[1]);
            pts.push([min[0], y, z]);
            pts.push([min[0] + size[0], y, z]);
        }
    }
    pts
}

/// Appends `pts` to `cloud` with the given class (colour and intensity zero, ids continuing).
fn push_planted(cloud: &mut Cloud, pts: &[[f64; 3]], class: u8) -> std::ops::Range<usize> {
    let start = cloud.len();
    for &p in pts {
        let id = cloud.len() as u64;
        cloud.xyz.push(p);
        cloud.point_id.push(id);
        if let Some(c) = &mut cloud.color {
            c.push([128, 128, 128]);
        }
        if let Some(c) = &mut cloud.normal {
            c.push([0.0, 0.0, 1.0]);
        }
        if let Some(c) = &mut cloud.intensity {
            c.push(0);
        }
        if let Some(c) = &mut cloud.classification {
            c.push(class);
        }
        if let Some(c) = &mut cloud.gps_time {
            c.push(0.0);
        }
        for f in &mut cloud.extra {
            f.values.push(0.0);
        }
    }
    assert!(cloud.is_consistent());
    start..cloud.len()
}

struct Planted {
    /// Before-epoch ids of the demolished building's points.
    demolished: BTreeSet<u64>,
    /// After-epoch ids of the new block's points.
    block: BTreeSet<u64>,
    /// After-epoch ids of each vehicle's points.
    vehicles: Vec<BTreeSet<u64>>,
    /// Cells near a change (changed cells and their neighbours within 2 cells), where labels
    /// of unchanged points are not counted as errors.
    near_change: BTreeSet<(i64, i64)>,
}

/// Writes `before.laz` and `after.laz` into `dir` and says what was planted.
fn make_epochs(dir: &Path) -> Planted {
    let (info, all) = io::read_all(&fixture(), &io::ReadOptions::default()).unwrap();
    let crs: Crs = info.crs.clone().expect("the fixture has a CRS");
    let class = all.classification.clone().expect("classified");
    let pick = |parity: usize| {
        let mut c = Cloud::with_schema(&all.schema(), all.len() / 2 + 1);
        let mut idx = Vec::new();
        for i in (parity..all.len()).step_by(2) {
            c.push_from(&all, i);
            idx.push(i);
        }
        for (k, id) in c.point_id.iter_mut().enumerate() {
            *id = k as u64;
        }
        (c, idx)
    };
    let (before, before_idx) = pick(0);
    let (after_full, after_idx) = pick(1);

    // Occupancy of the whole fixture by class.
    let mut building_cells = BTreeSet::new();
    let mut other_cells = BTreeSet::new();
    let mut ground_z: BTreeMap<(i64, i64), Vec<f64>> = BTreeMap::new();
    for (i, &p) in all.xyz.iter().enumerate() {
        match class[i] {
            6 => {
                building_cells.insert(cell(p));
            }
            2 => ground_z.entry(cell(p)).or_default().push(p[2]),
            // Unclassified and other codes (1, 64): scattered points, street furniture.
            1 | 64 => {}
            _ => {
                other_cells.insert(cell(p));
            }
        }
    }
    let bounds = all.bounds().unwrap();
    let inner = |c: (i64, i64), margin_m: f64| {
        let (x, y) = (c.0 as f64 * CELL_M, c.1 as f64 * CELL_M);
        x > bounds.min[0] + margin_m
            && x < bounds.max[0] - margin_m
            && y > bounds.min[1] + margin_m
            && y < bounds.max[1] - margin_m
    };
    // The demolished building: the largest roof of 40 to 200 cells (160-800 m²; the centre of
    // Montpellier is built in blocks, most of which reach the edge of the six tiles).
    let roofs = components(&building_cells);
    let roof = roofs
        .iter()
        .find(|c| (40..=200).contains(&c.len()))
        .expect("a roof of the wanted size")
        .clone();
    // Open ground: cells with ground points and nothing else within 2 cells.
    let open = |c: (i64, i64)| {
        (-1..=1).all(|dx| {
            (-1..=1).all(|dy| {
                let n = (c.0 + dx, c.1 + dy);
                !building_cells.contains(&n) && !other_cells.contains(&n)
            })
        }) && ground_z.contains_key(&c)
            && inner(c, 12.0)
    };
    let open_cells: Vec<(i64, i64)> = ground_z.keys().copied().filter(|&c| open(c)).collect();
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let ground_at = |c: (i64, i64)| -> f64 {
        let near: Vec<f64> = (-3..=3)
            .flat_map(|dx| (-3..=3).map(move |dy| (c.0 + dx, c.1 + dy)))
            .filter_map(|n| ground_z.get(&n))
            .flatten()
            .copied()
            .collect();
        median(&near)
    };
    // Sites: the block needs a 5 x 5 cell (10 m) square of open cells, vehicles a 3 x 2.
    let mut used: BTreeSet<(i64, i64)> = roof.clone();
    let mut site = |w: i64, h: i64| -> (i64, i64) {
        let set: BTreeSet<(i64, i64)> = open_cells.iter().copied().collect();
        let c = *open_cells
            .iter()
            .find(|&&(x, y)| {
                (0..w).all(|dx| (0..h).all(|dy| set.contains(&(x + dx, y + dy))))
                    && (-3..w + 3).all(|dx| (-3..h + 3).all(|dy| !used.contains(&(x + dx, y + dy))))
            })
            .expect("an open site");
        for dx in 0..w {
            for dy in 0..h {
                used.insert((c.0 + dx, c.1 + dy));
            }
        }
        c
    };
    let block_site = site(5, 5);
    let vehicle_sites: Vec<(i64, i64)> = (0..3).map(|_| site(3, 2)).collect();

    // The after epoch: without the roof's points, with ground over its footprint.
    let mut after = Cloud::with_schema(&after_full.schema(), after_full.len());
    for (k, &i) in after_idx.iter().enumerate() {
        if !(class[i] == 6 && roof.contains(&cell(all.xyz[i]))) {
            after.push_from(&after_full, k);
        }
    }
    for (k, id) in after.point_id.iter_mut().enumerate() {
        *id = k as u64;
    }
    let ground: Vec<[f64; 3]> = roof
        .iter()
        .flat_map(|&c| {
            let z = ground_at(c);
            [(0.5, 0.5), (1.5, 1.5)]
                .map(|(u, v)| [c.0 as f64 * CELL_M + u, c.1 as f64 * CELL_M + v, z])
        })
        .collect();
    push_planted(&mut after, &ground, 2);
    let corner = |c: (i64, i64)| [c.0 as f64 * CELL_M, c.1 as f64 * CELL_M, ground_at(c)];
    let b = corner(block_site);
    let block = push_planted(&mut after, &box_points(b, [10.0, 10.0, 8.0], 0.8), 6);
    let vehicles: Vec<std::ops::Range<usize>> = vehicle_sites
        .iter()
        .map(|&s| push_planted(&mut after, &box_points(corner(s), [4.5, 1.8, 1.5], 0.35), 1))
        .collect();

    let demolished: BTreeSet<u64> = before_idx
        .iter()
        .enumerate()
        .filter(|&(_, &i)| class[i] == 6 && roof.contains(&cell(all.xyz[i])))
        .map(|(k, _)| k as u64)
        .collect();
    let mut near_change = BTreeSet::new();
    for &c in &used {
        for dx in -2..=2 {
            for dy in -2..=2 {
                near_change.insert((c.0 + dx, c.1 + dy));
            }
        }
    }
    let opts = las::LasWriteOptions::default();
    las::write_las(&dir.join("before.laz"), &before, Some(&crs), &opts).unwrap();
    las::write_las(&dir.join("after.laz"), &after, Some(&crs), &opts).unwrap();
    let ids = |r: std::ops::Range<usize>| r.map(|i| i as u64).collect::<BTreeSet<u64>>();
    Planted {
        demolished,
        block: ids(block),
        vehicles: vehicles.into_iter().map(ids).collect(),
        near_change,
    }
}

/// The point ids of `epoch` that the run in `out` labels `kind`.
fn flagged(out: &Path, epoch: Epoch, kind: ChangeKind) -> BTreeSet<u64> {
    read_changes_ply(&out.join("changes.ply"))
        .unwrap()
        .points
        .iter()
        .filter(|p| p.epoch == epoch && p.change == kind)
        .map(|p| p.point_id)
        .collect()
}

/// The share of `truth` in `got`.
fn recall(truth: &BTreeSet<u64>, got: &BTreeSet<u64>) -> f64 {
    truth.intersection(got).count() as f64 / truth.len().max(1) as f64
}

#[test]
fn planted_changes_on_real_lidar_are_found() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let planted = make_epochs(dir);
    assert!(
        planted.demolished.len() > 100,
        "{}",
        planted.demolished.len()
    );
    // The geometric ground classifier (the default), and the input's own ASPRS classes.
    for (tag, extra) in [
        ("run", ""),
        ("run-class", "[compare]\nground_from_class = true\n"),
    ] {
        let out = dir.join(tag);
        detect_fast_with(&dir.join("before.laz"), &dir.join("after.laz"), &out, extra);
        let report = std::fs::read_to_string(out.join("report.json")).unwrap();
        assert_eq!(
            report.contains("ground from the input's classification"),
            !extra.is_empty(),
            "{tag}: the report says where the ground came from"
        );
        let report = std::fs::read_to_string(out.join("report.json")).unwrap();
        assert!(
            report.contains("no cameras"),
            "the report warns of the skipped FOV check"
        );
        assert!(
            report.contains("local density"),
            "the report names the stable subset used"
        );
        // The outputs carry the input's own CRS definition and name, not the built-in table's
        // ("RGF93 v1 / Lambert-93" against the table's older "RGF93 / Lambert-93").
        let crs_of = |p: &Path| {
            io::open(p, &io::ReadOptions::default())
                .unwrap()
                .info()
                .crs
                .clone()
        };
        let input_crs = crs_of(&dir.join("before.laz")).expect("the input has a CRS");
        let las_crs = crs_of(&out.join("changes.las")).expect("changes.las has a CRS");
        assert!(input_crs.wkt.is_some(), "the fixture's CRS is a WKT");
        assert_eq!(
            las_crs.wkt, input_crs.wkt,
            "changes.las carries the input's WKT"
        );
        let json = |name: &str| -> serde_json::Value {
            serde_json::from_str(&std::fs::read_to_string(out.join(name)).unwrap()).unwrap()
        };
        assert_eq!(
            json("changes.geojson")["crs_projected"],
            json("report.json")["crs_name"],
            "the GeoJSON and the report name the CRS alike"
        );

        let changes = read_changes_ply(&out.join("changes.ply")).unwrap();
        let gone = flagged(&out, Epoch::Before, ChangeKind::Disappeared);
        let new = flagged(&out, Epoch::After, ChangeKind::Appeared);
        let r_building = recall(&planted.demolished, &gone);
        let r_block = recall(&planted.block, &new);
        let r_vehicles: Vec<f64> = planted.vehicles.iter().map(|v| recall(v, &new)).collect();
        // Unchanged points flagged anywhere away from the planted changes.
        let mut false_pos = 0usize;
        for p in &changes.points {
            let planted_here = match p.epoch {
                Epoch::Before => planted.demolished.contains(&p.point_id),
                Epoch::After => {
                    planted.block.contains(&p.point_id)
                        || planted.vehicles.iter().any(|v| v.contains(&p.point_id))
                }
            };
            if !planted_here && !planted.near_change.contains(&cell(p.xyz)) {
                false_pos += 1;
            }
        }
        let total: usize = changes.points.len();
        eprintln!(
            "{tag}: demolished {} pts recall {r_building:.3}; block {} pts recall {r_block:.3}; vehicles {:?}; \
             flagged {total}, false away from changes {false_pos}",
            planted.demolished.len(),
            planted.block.len(),
            r_vehicles
        );
        // Measured (2026-12-18, fast registration on the non-ground points): geometric ground:
        // building 0.958, block 0.939, vehicles 0.80 / 0.75 / 0.89, 145 of 2495 flagged points
        // false (in sparse canopies and clutter); the input's ground class: 0.955, 0.954,
        // 0.99 / 0.94 / 1.0, 103 of 2544.
        assert!(
            r_building >= 0.8,
            "demolished building recall {r_building:.3}"
        );
        assert!(r_block >= 0.8, "new block recall {r_block:.3}");
        for (k, r) in r_vehicles.iter().enumerate() {
            assert!(*r >= 0.5, "vehicle {k} recall {r:.3}");
        }
        assert!(
            false_pos * 10 <= total,
            "{false_pos} of {total} flagged points are false"
        );
    }
}

/// Runs `citydiff detect` with the fast registration on two inputs into `out`.
fn detect_fast(before: &Path, after: &Path, out: &Path) {
    detect_fast_with(before, after, out, "");
}

/// [`detect_fast`] with more configuration (`extra`, TOML after the `[register]` section).
fn detect_fast_with(before: &Path, after: &Path, out: &Path, extra: &str) {
    detect_fast_full(before, after, out, extra, &[]);
}

/// [`detect_fast_with`], with more command-line arguments (`args`) as well.
fn detect_fast_full(before: &Path, after: &Path, out: &Path, extra: &str, args: &[String]) {
    let config = out.with_extension("toml");
    std::fs::write(
        &config,
        format!("[register]\noptimizer = \"fast\"\n{extra}"),
    )
    .unwrap();
    let res = Command::new(env!("CARGO_BIN_EXE_citydiff"))
        .arg("--config")
        .arg(&config)
        .arg("detect")
        .arg("--before")
        .arg(before)
        .arg("--after")
        .arg(after)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "detect: {:?}\n{}",
        res.status.code(),
        String::from_utf8_lossy(&res.stderr)
    );
}

/// Every distance and threshold is in metres whatever the CRS's unit: ingest converts the
/// positions to metres and the outputs convert them back. The Autzen BMX pair (two real
/// airborne epochs; x and y in metres, z in US survey feet) gives the changes the same pair
/// gives with z in metres, and the pair in a CRS in international feet those of the pair in
/// metres: the same points, labels, responses and regions (the region areas in m²), at the
/// same places in each run's own units. (The metre twins hold the products ingest forms, so
/// both runs compare the same bits.) Before the conversion, the z-in-feet run flagged 267
/// points in 27 regions, the z-in-metres run 85 in 7.
#[test]
fn the_crs_unit_does_not_change_the_changes() {
    use citydiff::crs::US_SURVEY_FOOT_M;
    use citydiff::io::ply;
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/las");
    let read = |name: &str| io::read_all(&fx.join(name), &io::ReadOptions::default()).unwrap();
    let (info, _) = read("autzen-bmx-2010.las");
    let crs = info.crs.expect("the fixture has a CRS");
    assert!(
        (crs.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-15,
        "{crs:?}"
    );
    let epochs = [read("autzen-bmx-2010.las").1, read("autzen-bmx-2023.las").1];
    let scaled = |c: &Cloud, s: [f64; 3], divide: bool| {
        let mut c = c.clone();
        for p in &mut c.xyz {
            for k in 0..3 {
                p[k] = if divide { p[k] / s[k] } else { p[k] * s[k] };
            }
        }
        c
    };
    let ft = 0.3048;
    let z_ft = [1.0, 1.0, US_SURVEY_FOOT_M];
    // Metres, from the file's own heights in feet.
    let metres: Vec<Cloud> = epochs.iter().map(|c| scaled(c, z_ft, false)).collect();
    let in_feet: Vec<Cloud> = metres.iter().map(|c| scaled(c, [ft; 3], true)).collect();
    let cases: [(&str, &[Cloud], [f64; 3], &str); 2] = [
        ("EPSG:2991+6360", &epochs, z_ft, "EPSG:2991+5703"),
        ("EPSG:2994", &in_feet, [ft; 3], "EPSG:2993"),
    ];
    let tmp = tempfile::tempdir().unwrap();
    for (k, (crs_units, clouds, unit_m, crs_metres)) in cases.into_iter().enumerate() {
        let write = |name: &str, c: &Cloud, crs: &str| {
            let path = tmp.path().join(format!("{k}-{name}.ply"));
            let props = ply::default_properties(&c.schema());
            ply::write_ply(&path, c, &props, &[format!("crs {crs}")]).unwrap();
            path
        };
        let mut runs = Vec::new();
        for (tag, crs, clouds) in [
            ("units", crs_units, clouds.to_vec()),
            (
                "metres",
                crs_metres,
                clouds.iter().map(|c| scaled(c, unit_m, false)).collect(),
            ),
        ] {
            let (b, a) = (
                write(&format!("{tag}-before"), &clouds[0], crs),
                write(&format!("{tag}-after"), &clouds[1], crs),
            );
            let out = tmp.path().join(format!("{k}-{tag}"));
            detect_fast(&b, &a, &out);
            let changes = read_changes_ply(&out.join("changes.ply")).unwrap();
            let report: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
            runs.push((changes, report));
        }
        let ((u, ru), (m, rm)) = (&runs[0], &runs[1]);
        eprintln!(
            "case {crs_units}: {} and {} changed points, {} regions",
            u.points.len(),
            m.points.len(),
            ru["regions"].as_array().unwrap().len()
        );
        assert!(
            m.points.len() > 20,
            "case {k}: {} changed points",
            m.points.len()
        );
        assert_eq!(u.points.len(), m.points.len(), "case {crs_units}");
        for (p, q) in u.points.iter().zip(&m.points) {
            assert_eq!(
                (
                    p.epoch,
                    p.point_id,
                    p.change,
                    p.region,
                    p.response_m.to_bits()
                ),
                (
                    q.epoch,
                    q.point_id,
                    q.change,
                    q.region,
                    q.response_m.to_bits()
                ),
                "case {crs_units}"
            );
            for ((got, m), unit) in p.xyz.iter().zip(q.xyz).zip(unit_m) {
                let want = m / unit;
                assert!(
                    (got - want).abs() <= 1e-9 * want.abs().max(1.0),
                    "{p:?} {q:?}"
                );
            }
        }
        // `got` in units is `metres` converted, to within `tol` (relative, at least 1).
        let close = |got: f64, metres: f64, unit: f64, tol: f64| {
            let want = metres / unit;
            assert!(
                (got - want).abs() <= tol * want.abs().max(1.0),
                "case {crs_units}: {got} for {metres} m at {unit} m a unit"
            );
        };
        let regions = |r: &serde_json::Value| r["regions"].as_array().unwrap().clone();
        let (gu, gm) = (regions(ru), regions(rm));
        assert_eq!(gu.len(), gm.len());
        let num = |v: &serde_json::Value| v.as_f64().unwrap();
        for (a, b) in gu.iter().zip(&gm) {
            assert_eq!(
                a["area_m2"], b["area_m2"],
                "case {crs_units}: areas in m² either way"
            );
            for key in ["z_min", "z_max"] {
                close(num(&a[key]), num(&b[key]), unit_m[2], 1e-9);
            }
            for (d, unit) in unit_m.iter().enumerate() {
                close(num(&a["centroid"][d]), num(&b["centroid"][d]), *unit, 1e-9);
            }
            let (fa, fb) = (
                a["footprint"].as_array().unwrap(),
                b["footprint"].as_array().unwrap(),
            );
            assert_eq!(fa.len(), fb.len());
            for (qa, qb) in fa.iter().zip(fb) {
                for d in 0..2 {
                    close(num(&qa[d]), num(&qb[d]), unit_m[d], 1e-9);
                }
            }
        }
        // The LAS points (on the LAS grid of each run's units) and the registered cloud.
        for (file, tol) in [("changes.las", 1e-6), ("after_registered.ply", 1e-12)] {
            let read = |tag: &str| {
                let path = tmp.path().join(format!("{k}-{tag}")).join(file);
                io::read_all(&path, &io::ReadOptions::default()).unwrap().1
            };
            let (cu, cm) = (read("units"), read("metres"));
            assert!(
                cm.len() > 20 && cu.len() == cm.len(),
                "{file}: {} {}",
                cu.len(),
                cm.len()
            );
            for (p, q) in cu.xyz.iter().zip(&cm.xyz) {
                for d in 0..3 {
                    close(p[d], q[d], unit_m[d], tol);
                }
            }
        }
    }
}

/// The field-of-view check on LiDAR through trajectory files (issue 6, item 7: inputs without
/// cameras take a trajectory of sensor positions): with each epoch's sensor passing near the
/// other epoch's changes the planted changes are found (a little less than without the check:
/// the trajectories have no times, so each return's ray starts at its nearest made-up sensor,
/// not where the aircraft was, and the free-space check drops what those rays miss); with the before
/// sensor a kilometre away, nothing it could have seen appeared, so the block and the
/// vehicles are not flagged, while the demolished building, near the after sensor, still is.
#[test]
fn a_trajectory_gives_lidar_the_field_of_view_check() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let planted = make_epochs(dir);
    let read = |name: &str| {
        io::read_all(&dir.join(name), &io::ReadOptions::default())
            .unwrap()
            .1
    };
    let (before, after) = (read("before.laz"), read("after.laz"));
    let centre = |cloud: &Cloud, ids: &BTreeSet<u64>| {
        let pts: Vec<[f64; 3]> = (0..cloud.len())
            .filter(|&i| ids.contains(&cloud.point_id[i]))
            .map(|i| cloud.xyz[i])
            .collect();
        assert!(!pts.is_empty());
        let n = pts.len() as f64;
        let mut c = [0.0; 3];
        for p in &pts {
            for k in 0..3 {
                c[k] += p[k] / n;
            }
        }
        c
    };
    // Sensor positions on a circle around a place: 25 m out and 12 m up, looking across it.
    let ring = |c: [f64; 3], dx: f64| -> Vec<[f64; 3]> {
        (0..16)
            .map(|k| {
                let a = f64::from(k) * std::f64::consts::TAU / 16.0;
                [
                    c[0] + dx + 25.0 * a.cos(),
                    c[1] + 25.0 * a.sin(),
                    c[2] + 12.0,
                ]
            })
            .collect()
    };
    let write = |name: &str, rings: Vec<Vec<[f64; 3]>>| {
        let mut text = String::from("x,y,z,heading_deg\n");
        for (k, p) in rings.iter().flatten().enumerate() {
            text.push_str(&format!("{},{},{},{}\n", p[0], p[1], p[2], 10 * k));
        }
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let roof = centre(&before, &planted.demolished);
    let sites: Vec<[f64; 3]> = std::iter::once(&planted.block)
        .chain(&planted.vehicles)
        .map(|ids| centre(&after, ids))
        .collect();
    let after_near = write("after_sensor.csv", vec![ring(roof, 0.0)]);
    let before_near = write(
        "before_sensor.csv",
        sites.iter().map(|&c| ring(c, 0.0)).collect(),
    );
    let before_far = write(
        "before_far.csv",
        sites.iter().map(|&c| ring(c, 1000.0)).collect(),
    );
    // 60 to 110 m from each site: within the store's camera index (80 m), beyond the
    // check's range (fov_range_m, 55 m).
    let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
    let beside: Vec<[f64; 3]> = sites
        .iter()
        .flat_map(|&c| ring(c, 85.0))
        .filter(|&p| sites.iter().all(|&s| dist(p, s) > 60.0))
        .collect();
    assert!(beside.len() >= 16, "{} positions", beside.len());
    let before_beside = write("before_beside.csv", vec![beside]);
    let recalls = |out: &Path| {
        let (gone, new) = (
            flagged(out, Epoch::Before, ChangeKind::Disappeared),
            flagged(out, Epoch::After, ChangeKind::Appeared),
        );
        let report = std::fs::read_to_string(out.join("report.json")).unwrap();
        assert!(
            !report.contains("the other traversal has no cameras"),
            "the field-of-view check ran both ways"
        );
        (
            recall(&planted.demolished, &gone),
            recall(&planted.block, &new),
            planted
                .vehicles
                .iter()
                .map(|v| recall(v, &new))
                .collect::<Vec<f64>>(),
            new.len(),
        )
    };
    let run = |tag: &str, before_t: &Path| {
        let out = dir.join(tag);
        let traj = [
            format!("--before-trajectory={}", before_t.display()),
            format!("--after-trajectory={}", after_near.display()),
        ];
        detect_fast_full(
            &dir.join("before.laz"),
            &dir.join("after.laz"),
            &out,
            "",
            &traj,
        );
        let r = recalls(&out);
        eprintln!(
            "{tag}: demolished {:.3}, block {:.3}, vehicles {:?}, appeared {}",
            r.0, r.1, r.2, r.3
        );
        r
    };
    let (building, block, vehicles, _) = run("near", &before_near);
    assert!(building >= 0.8, "demolished building recall {building:.3}");
    assert!(block >= 0.8, "new block recall {block:.3}");
    for (k, r) in vehicles.iter().enumerate() {
        assert!(*r >= 0.5, "vehicle {k} recall {r:.3}");
    }
    let (building, block, vehicles, _) = run("beside", &before_beside);
    assert!(building >= 0.8, "demolished building recall {building:.3}");
    assert_eq!(
        block, 0.0,
        "every before sensor is beyond the check's range of the block"
    );
    assert!(vehicles.iter().all(|&r| r == 0.0), "{vehicles:?}");
    let (building, block, vehicles, appeared) = run("far", &before_far);
    assert!(building >= 0.8, "demolished building recall {building:.3}");
    assert_eq!(block, 0.0, "no before sensor saw the block's place");
    assert!(vehicles.iter().all(|&r| r == 0.0), "{vehicles:?}");
    assert_eq!(appeared, 0, "nothing the before sensor could see appeared");
    // The store names the trajectories it took its views from.
    let manifest = std::fs::read_to_string(dir.join("far/store/manifest.json")).unwrap();
    assert!(manifest.contains("before_far.csv") && manifest.contains("after_sensor.csv"));
}
