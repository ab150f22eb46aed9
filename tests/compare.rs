//! End-to-end tests of `citydiff::compare` on a tiny generated city (1 x 1 block) with the
//! oracle registration: accuracy well above chance, and tiling independence.

use std::collections::HashMap;
use std::path::Path;

use citydiff::cloud::{Cloud, Schema};
use citydiff::compare::{
    compare_clouds, compare_clouds_with, warp_views, EpochStable, Responses, Tracks, Traversal,
    View,
};
use citydiff::config::CompareConfig;
use citydiff::eval::truth::EpochTruth;
use citydiff::sfm::SfmModel;
use citydiff::synth::drift::DriftField;
use citydiff::synth::{generate, SynthParams};

struct Epoch {
    cloud: Cloud,
    views: Vec<View>,
    tracks: Tracks,
    truth: EpochTruth,
}

fn load(model: &SfmModel, truth: EpochTruth) -> Epoch {
    let mut index: HashMap<u32, u32> = HashMap::new();
    let mut views = Vec::new();
    for (id, img) in &model.images {
        let cam = model.cameras.get(&img.camera_id).expect("camera of image");
        index.insert(*id, views.len() as u32);
        views.push(View {
            camera: cam.clone(),
            pose: img.pose,
        });
    }
    let mut cloud = Cloud::with_schema(
        &Schema {
            track_len: true,
            ..Schema::default()
        },
        model.points.len(),
    );
    let mut tracks = Tracks::default();
    for p in &model.points {
        cloud.push_xyz(p.xyz, p.id);
        cloud.track_len.as_mut().unwrap().push(p.track.len() as u32);
        tracks.push(p.track.iter().map(|e| index[&e.image_id]));
    }
    Epoch {
        cloud,
        views,
        tracks,
        truth,
    }
}

/// Generates the city once per test binary run and loads it with the oracle registration.
fn city() -> (Epoch, Epoch) {
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        seed: 5,
        blocks_x: 1,
        blocks_y: 1,
        mask_pairs: 0,
        ..SynthParams::default()
    };
    generate(&params, dir.path(), &mut |_| {}).unwrap();
    let root = dir.path();
    let read = |e: &str| citydiff::io::colmap::read_model(&root.join(e)).unwrap();
    let tb = EpochTruth::read_csv(&root.join("truth/points_before.csv")).unwrap();
    let ta = EpochTruth::read_csv(&root.join("truth/points_after.csv")).unwrap();
    let before = load(&read("before"), tb);
    let mut after = load(&read("after"), ta);
    for (p, id) in after.cloud.xyz.iter_mut().zip(&after.cloud.point_id) {
        *p = after.truth.true_xyz[after.truth.index_of(*id).unwrap()];
    }
    let drift = DriftField::load(&root.join("truth/drift.json")).unwrap();
    after.views = warp_views(&after.views, &|c| drift.undo(c));
    let _ = Path::new("");
    (before, after)
}

fn traversal<'a>(e: &'a Epoch, core: Option<&'a [bool]>) -> Traversal<'a> {
    Traversal {
        cloud: &e.cloud,
        views: &e.views,
        tracks: Some(&e.tracks),
        core,
        far_occluders: None,
        stable: Default::default(),
    }
}

/// Point-level IoU of the changed class over non-ground points.
fn iou(e: &Epoch, labels: &[Option<citydiff::eval::ChangeKind>]) -> f64 {
    let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
    for (i, id) in e.cloud.point_id.iter().enumerate() {
        let t = e.truth.index_of(*id).unwrap();
        if e.truth.ground[t] {
            continue;
        }
        match (e.truth.changed[t], labels[i].is_some()) {
            (true, true) => tp += 1,
            (false, true) => fp += 1,
            (true, false) => fn_ += 1,
            _ => {}
        }
    }
    tp as f64 / (tp + fp + fn_).max(1) as f64
}

#[test]
fn tiny_city_end_to_end_and_tiling() {
    let (before, after) = city();
    let cfg = CompareConfig::default();
    let res = compare_clouds(&traversal(&before, None), &traversal(&after, None), &cfg).unwrap();
    let (ib, ia) = (
        iou(&before, &res.before.label),
        iou(&after, &res.after.label),
    );
    // Plain C2C at 2 m scores an IoU of the changed class of about 0.1-0.2 on such cities.
    assert!(
        ib > 0.3 && ia > 0.3,
        "IoU change before {ib:.3} after {ia:.3}"
    );
    // Every response computed gives the same labels and stages, and the same response where
    // the bounds left one; the bounds decide most points without theirs (measured: 83% of
    // the stable before points asked about, 87% of the after ones), among them unlabelled
    // points above tau_cd (60% and 42% of those: their free-space test read the bounds).
    let all = compare_clouds_with(
        &traversal(&before, None),
        &traversal(&after, None),
        &cfg,
        Responses::All,
    )
    .unwrap();
    for (d, a) in [(&res.before, &all.before), (&res.after, &all.after)] {
        assert_eq!(d.label, a.label);
        assert_eq!(d.stage, a.stage);
        let (mut skipped, mut skipped_above) = (0, 0);
        for i in 0..d.stage.len() {
            if d.response_m[i].is_nan() {
                // Only for unlabelled points, and only where the response was asked for.
                skipped += usize::from(d.stage[i] > 0);
                skipped_above += usize::from(d.stage[i] >= 2);
                assert!(d.label[i].is_none(), "point {i}");
            } else {
                assert_eq!(d.response_m[i], a.response_m[i], "point {i}");
            }
        }
        let asked = d.stage.iter().filter(|&&s| s > 0).count();
        let above = d.stage.iter().filter(|&&s| s >= 2).count();
        assert!(
            skipped * 2 > asked && skipped_above * 4 > above,
            "{skipped} of {asked} responses skipped, {skipped_above} of the {above} above tau_cd"
        );
        assert_eq!(
            a.response_m.iter().filter(|r| r.is_finite()).count(),
            a.stage.iter().filter(|&&s| s > 0).count()
                + a.label
                    .iter()
                    .zip(&a.stage)
                    .filter(|(l, &s)| l.is_some() && s == 0)
                    .count()
        );
    }
    // Ground against truth (measured on the 2 x 2 cities: precision 0.96-0.98, recall 0.91-0.95).
    let (mut tp, mut fp, mut fn_) = (0usize, 0usize, 0usize);
    for (e, r) in [(&before, &res.before), (&after, &res.after)] {
        for (i, id) in e.cloud.point_id.iter().enumerate() {
            let t = e.truth.index_of(*id).unwrap();
            match (e.truth.ground[t], r.ground[i]) {
                (true, true) => tp += 1,
                (false, true) => fp += 1,
                (true, false) => fn_ += 1,
                _ => {}
            }
        }
    }
    let precision = tp as f64 / (tp + fp).max(1) as f64;
    let recall = tp as f64 / (tp + fn_).max(1) as f64;
    assert!(
        precision > 0.95 && recall > 0.9,
        "ground precision {precision:.3} recall {recall:.3}"
    );

    // Tiling: two tiles split at the lower quartile of x, each with a 30 m buffer as context, labelling
    // its core only. The free-space check is on: a tile's rays come from its own points only,
    // and only their last free_space_reach_m counts, which the buffer holds.
    let cfg = CompareConfig::default();
    assert!(cfg.free_space_check);
    tiling_matches_whole(&before, &after, &cfg);
    // A voxel side that does not divide the tiles' whole-metre origins: the free-space grid
    // is still one grid.
    let odd_voxel = CompareConfig {
        free_space_voxel_m: 0.75,
        ..cfg.clone()
    };
    tiling_matches_whole(&before, &after, &odd_voxel);
    // The same clouds without track lengths (as LiDAR comes): the stable subset by local
    // density, its threshold taken over the epoch from the tiles' core points.
    let strip = |e: &Epoch| Epoch {
        cloud: {
            let mut c = e.cloud.clone();
            c.track_len = None;
            c
        },
        views: e.views.clone(),
        tracks: e.tracks.clone(),
        truth: e.truth.clone(),
    };
    // A radius at which the counts vary over the city (at 0.5 m nearly every count is 1-3).
    let cfg = CompareConfig {
        stable_density_radius_m: 2.5,
        ..cfg
    };
    tiling_matches_whole(&strip(&before), &strip(&after), &cfg);
}

/// Labels of two tiles (split at the lower quartile of x, 30 m buffers, each labelling its core) equal
/// the labels of one comparison of everything, for every point farther than the buffer from
/// the data's edge.
fn tiling_matches_whole(before: &Epoch, after: &Epoch, cfg: &CompareConfig) {
    use citydiff::compare::{add_density_histogram, histogram_percentile};
    let density = before.cloud.track_len.is_none();
    let min_neighbors = |hist: &[u64]| {
        density.then(|| histogram_percentile(hist, 100.0 * cfg.stable_density_quantile))
    };
    let whole_min: [Option<u32>; 2] = [before, after].map(|e| {
        let mut h = Vec::new();
        add_density_histogram(&e.cloud, &vec![true; e.cloud.len()], cfg, None, &mut h);
        min_neighbors(&h)
    });
    let whole = compare_clouds(
        &Traversal {
            stable: EpochStable {
                tau_ss: None,
                min_neighbors: whole_min[0],
                ground_class: None,
                has_views: None,
            },
            ..traversal(before, None)
        },
        &Traversal {
            stable: EpochStable {
                tau_ss: None,
                min_neighbors: whole_min[1],
                ground_class: None,
                has_views: None,
            },
            ..traversal(after, None)
        },
        cfg,
    )
    .unwrap();
    let mut xs: Vec<f64> = before.cloud.xyz.iter().map(|p| p[0]).collect();
    xs.sort_by(f64::total_cmp);
    let cut = xs[xs.len() / 4];
    let buffer_m = 30.0;
    let mut merged: [Vec<Option<citydiff::eval::ChangeKind>>; 2] = [
        vec![None; before.cloud.len()],
        vec![None; after.cloud.len()],
    ];
    struct Tile {
        idx: Vec<usize>,
        cloud: Cloud,
        tracks: Tracks,
        core: Vec<bool>,
    }
    let tiles: Vec<[Tile; 2]> = [0, 1]
        .map(|side| {
            let in_core = |x: f64| if side == 0 { x < cut } else { x >= cut };
            let in_buf = |x: f64| {
                if side == 0 {
                    x < cut + buffer_m
                } else {
                    x >= cut - buffer_m
                }
            };
            [before, after].map(|e| {
                let idx: Vec<usize> = (0..e.cloud.len())
                    .filter(|&i| in_buf(e.cloud.xyz[i][0]))
                    .collect();
                let mut c = Cloud::with_schema(&e.cloud.schema(), idx.len());
                for &i in &idx {
                    c.push_from(&e.cloud, i);
                }
                let tracks = Tracks::from_lists(idx.iter().map(|&i| e.tracks.of(i).to_vec()));
                let core: Vec<bool> = idx.iter().map(|&i| in_core(e.cloud.xyz[i][0])).collect();
                Tile {
                    idx,
                    cloud: c,
                    tracks,
                    core,
                }
            })
        })
        .into();
    // The epoch's density threshold from the tiles, as the pipeline takes it.
    let tiled_min: [Option<u32>; 2] = [0, 1].map(|e| {
        let mut h = Vec::new();
        for t in &tiles {
            add_density_histogram(&t[e].cloud, &t[e].core, cfg, None, &mut h);
        }
        min_neighbors(&h)
    });
    assert_eq!(tiled_min, whole_min, "density thresholds");
    if density {
        // The test must be able to fail: some tile's own quantile differs from the epoch's.
        let differs = tiles.iter().any(|t| {
            (0..2).any(|k| {
                let mut h = Vec::new();
                add_density_histogram(
                    &t[k].cloud,
                    &vec![true; t[k].cloud.len()],
                    cfg,
                    None,
                    &mut h,
                );
                min_neighbors(&h) != tiled_min[k]
            })
        });
        assert!(
            differs,
            "every tile's own density quantile equals the epoch's"
        );
    }
    for t in &tiles {
        let [tb, ta] = [(0, before), (1, after)].map(|(k, e)| Traversal {
            cloud: &t[k].cloud,
            views: &e.views,
            tracks: Some(&t[k].tracks),
            core: Some(&t[k].core),
            // Beyond the tile, what the pipeline reads from the neighbouring tiles.
            far_occluders: Some(&e.cloud.xyz),
            stable: EpochStable {
                tau_ss: None,
                min_neighbors: tiled_min[k],
                ground_class: None,
                has_views: None,
            },
        });
        let r = compare_clouds(&tb, &ta, cfg).unwrap();
        for (k, labels) in [&r.before.label, &r.after.label].into_iter().enumerate() {
            for (j, &i) in t[k].idx.iter().enumerate() {
                if t[k].core[j] {
                    merged[k][i] = labels[j];
                }
            }
        }
    }
    // Compare points farther than the buffer from the data's edge.
    let all: Vec<[f64; 3]> = before
        .cloud
        .xyz
        .iter()
        .chain(&after.cloud.xyz)
        .copied()
        .collect();
    let (lo, hi) = all
        .iter()
        .fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        });
    let interior = |p: [f64; 3]| {
        p[0] > lo[0] + buffer_m
            && p[0] < hi[0] - buffer_m
            && p[1] > lo[1] + buffer_m
            && p[1] < hi[1] - buffer_m
    };
    let mut checked = 0;
    for (e, w, m) in [
        (before, &whole.before.label, &merged[0]),
        (after, &whole.after.label, &merged[1]),
    ] {
        for i in 0..e.cloud.len() {
            if interior(e.cloud.xyz[i]) {
                checked += 1;
                assert_eq!(
                    w[i], m[i],
                    "point {} at {:?}",
                    e.cloud.point_id[i], e.cloud.xyz[i]
                );
            }
        }
    }
    assert!(checked > 1000, "{checked} interior points");
}
