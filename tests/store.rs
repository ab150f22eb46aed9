//! The tile store and streaming ingest, end to end: properties of the tiling on ingested
//! stores, round trips, corrupt stores, `--force`, determinism across thread counts, CRS
//! handling, cameras, inspect, and the real Montpellier LiDAR HD tiles.
//!
//! Synthetic two-epoch inputs are generated here (two clouds with an offset), written as PLY.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use citydiff::cloud::{Cloud, Schema};
use citydiff::crs::{Crs, Transformer};
use citydiff::io::{self, ply};
use citydiff::store::format::FORMAT_VERSION;
use citydiff::store::{
    density_png, ingest, inspect_store, parse_bytes, Epoch, IngestOptions, IngestReport, Store,
    StoreError,
};
use citydiff::tiling::{Grid, Membership, TileId};
use proptest::prelude::*;

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// A deterministic generator (xorshift).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `n` points with every stored attribute, spread over `extent_m` square from `min`.
fn synth_cloud(n: usize, seed: u64, min: [f64; 3], extent_m: f64) -> Cloud {
    let schema = Schema {
        color: true,
        track_len: true,
        intensity: true,
        classification: true,
        ..Default::default()
    };
    let mut c = Cloud::with_schema(&schema, n);
    let mut r = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    for i in 0..n {
        let p = [
            min[0] + r.unit() * extent_m,
            min[1] + r.unit() * extent_m,
            min[2] + r.unit() * 30.0,
        ];
        c.xyz.push(p);
        c.point_id.push(i as u64);
        let v = r.next();
        c.color
            .as_mut()
            .unwrap()
            .push([v as u8, (v >> 8) as u8, (v >> 16) as u8]);
        c.track_len
            .as_mut()
            .unwrap()
            .push(2 + (v >> 24) as u32 % 20);
        c.intensity.as_mut().unwrap().push((v >> 32) as u16);
        c.classification
            .as_mut()
            .unwrap()
            .push((v >> 48) as u8 % 20);
    }
    c
}

fn shifted(c: &Cloud, d: [f64; 3]) -> Cloud {
    let mut o = c.clone();
    for p in &mut o.xyz {
        for k in 0..3 {
            p[k] += d[k];
        }
    }
    o
}

fn write_ply(path: &Path, c: &Cloud, crs: Option<&str>) {
    let comments: Vec<String> = crs
        .map(|s| ply::crs_comment(&Crs::parse(s).unwrap()).unwrap())
        .into_iter()
        .collect();
    ply::write_ply(path, c, &ply::default_properties(&c.schema()), &comments).unwrap();
}

/// Options for small test stores: 50 m tiles, 10 m buffers, no stage radii to cover.
fn opts(store: &Path) -> IngestOptions {
    let mut o = IngestOptions::new(store);
    o.tile_size_m = 50.0;
    o.buffer_m = 10.0;
    o.radii = Vec::new();
    o.tile_reach_m = 0.0;
    o.memory_budget_bytes = 64 << 20;
    o
}

/// [`opts`] for the Lund COLMAP fixture, whose model units span a few dozen: 5-unit tiles,
/// 1-unit buffers.
fn lund_opts(store: &Path) -> IngestOptions {
    let mut o = opts(store);
    o.tile_size_m = 5.0;
    o.buffer_m = 1.0;
    o
}

/// `b` and `a` as PLY files `b.ply` and `a.ply` in `dir`, both in UTM 31N.
fn write_pair(dir: &Path, b: &Cloud, a: &Cloud) -> (PathBuf, PathBuf) {
    let (pb, pa) = (dir.join("b.ply"), dir.join("a.ply"));
    write_ply(&pb, b, Some("EPSG:32631"));
    write_ply(&pa, a, Some("EPSG:32631"));
    (pb, pa)
}

fn run(before: &Path, after: &Path, o: &IngestOptions) -> Result<IngestReport, StoreError> {
    ingest(before, after, o, &|_| {})
}

/// Two epochs 4 m apart over 120 m (3 x 3 tiles of 50 m), as PLY in `dir`.
fn two_epochs(dir: &Path, n: usize) -> (PathBuf, PathBuf, Cloud, Cloud) {
    let b = synth_cloud(n, 1, [500_010.0, 4_000_010.0, 40.0], 120.0);
    let a = shifted(
        &synth_cloud(n, 2, [500_010.0, 4_000_010.0, 40.0], 120.0),
        [4.0, -3.0, 0.5],
    );
    let (pb, pa) = (dir.join("before.ply"), dir.join("after.ply"));
    write_ply(&pb, &b, Some("EPSG:32631"));
    write_ply(&pa, &a, Some("EPSG:32631"));
    (pb, pa, b, a)
}

/// Every point of an epoch as (tile, membership, id, world position, attributes).
struct Copy {
    tile: TileId,
    membership: Membership,
    id: u64,
    pos: [f64; 3],
    attrs: ([u8; 3], u32, u16, u8),
}

fn copies(store: &Store, epoch: Epoch) -> Vec<Copy> {
    let mut v = Vec::new();
    for &t in store.tiles() {
        let view = store.tile(epoch, t).unwrap();
        for i in 0..view.len() {
            v.push(Copy {
                tile: t,
                membership: view.membership_of(i),
                id: view.point_id()[i],
                pos: view.position(i),
                attrs: (
                    view.color().map_or([0; 3], |c| c[i]),
                    view.track_len().map_or(0, |c| c[i]),
                    view.intensity().map_or(0, |c| c[i]),
                    view.classification().map_or(0, |c| c[i]),
                ),
            });
        }
    }
    v
}

/// The tiling properties on a store built from `input`: each point is the core point of
/// exactly one tile (its owner), buffer membership is symmetric, core counts add up, and
/// core points round-trip (positions within 0.1 mm, attributes exact).
fn check_store_against(store: &Store, epoch: Epoch, input: &Cloud) {
    let grid = store.grid();
    let all = copies(store, epoch);
    let by_id: HashMap<u64, usize> = input
        .point_id
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    let mut core_seen = vec![0u32; input.len()];
    let mut buffer_set: std::collections::HashSet<(TileId, u64)> = Default::default();
    for c in &all {
        let i = by_id[&c.id];
        let p = input.xyz[i];
        let owner = grid.tile_of(p[0], p[1]).unwrap();
        assert!(
            grid.buffered_contains(c.tile, p[0], p[1]),
            "point {} outside tile {}",
            c.id,
            c.tile
        );
        match c.membership {
            Membership::Core => {
                core_seen[i] += 1;
                assert_eq!(
                    c.tile, owner,
                    "point {} is core in {} but owned by {owner}",
                    c.id, c.tile
                );
                for (k, (a, b)) in c.pos.iter().zip(p).enumerate() {
                    assert!((a - b).abs() < 1e-4, "point {} axis {k}: {a} vs {b}", c.id);
                }
                let want = (
                    input.color.as_ref().map_or([0; 3], |v| v[i]),
                    input.track_len.as_ref().map_or(0, |v| v[i]),
                    input.intensity.as_ref().map_or(0, |v| v[i]),
                    input.classification.as_ref().map_or(0, |v| v[i]),
                );
                assert_eq!(c.attrs, want, "point {}", c.id);
            }
            m => {
                assert_ne!(c.tile, owner, "a buffer copy in its own owner");
                assert_eq!(
                    m.owner_of(c.tile),
                    owner,
                    "point {} in {}: wrong owner tag",
                    c.id,
                    c.tile
                );
                buffer_set.insert((c.tile, c.id));
            }
        }
    }
    assert!(
        core_seen.iter().all(|&n| n == 1),
        "a point is core in {} tiles",
        core_seen.iter().max().unwrap()
    );
    // Symmetry, the other way: every tile of the store whose buffer holds a point has it.
    let tiles: std::collections::HashSet<TileId> = store.tiles().iter().copied().collect();
    for (i, p) in input.xyz.iter().enumerate() {
        let owner = grid.tile_of(p[0], p[1]).unwrap();
        for dy in -1..=1 {
            for dx in -1..=1 {
                let t = owner.offset(dx, dy);
                if t != owner && tiles.contains(&t) && grid.buffered_contains(t, p[0], p[1]) {
                    assert!(
                        buffer_set.contains(&(t, input.point_id[i])),
                        "point {i} missing from the buffer of {t}"
                    );
                }
            }
        }
    }
    let core_total: u64 = store
        .tiles()
        .iter()
        .map(|&t| store.tile_entry(epoch, t).unwrap().core_count)
        .sum();
    assert_eq!(core_total, input.len() as u64);
    assert_eq!(
        store.manifest().epochs[epoch.index()].input_count,
        input.len() as u64
    );
}

#[test]
fn round_trip_and_tiling_properties() {
    let dir = tempfile::tempdir().unwrap();
    let (pb, pa, b, a) = two_epochs(dir.path(), 20_000);
    let store_dir = dir.path().join("city.store");
    let report = run(&pb, &pa, &opts(&store_dir)).unwrap();
    assert_eq!(report.epochs[0].input_count, 20_000);
    assert!(
        report.warnings.iter().all(|w| !w.contains("overlap")),
        "{:?}",
        report.warnings
    );
    let store = Store::open(&store_dir).unwrap();
    assert_eq!(store.crs().unwrap().epsg, Some(32631));
    assert!(store.tiles().len() >= 9);
    check_store_against(&store, Epoch::Before, &b);
    check_store_against(&store, Epoch::After, &a);
    // Points in a tile keep input order within core and within buffer.
    let view = store.tile(Epoch::Before, store.tiles()[0]).unwrap();
    let ids = view.point_id();
    assert!(ids[view.core_range()].windows(2).all(|w| w[0] < w[1]));
    assert!(ids[view.buffer_range()].windows(2).all(|w| w[0] < w[1]));
    // to_cloud gives the same points as the views.
    let cloud = view.to_cloud();
    assert_eq!(cloud.len(), view.len());
    assert_eq!(cloud.xyz[0], view.position(0));
    assert_eq!(
        cloud.classification.as_ref().unwrap()[..],
        view.classification().unwrap()[..]
    );
    // Origins are the core corners.
    let o = view.origin();
    let c = store.grid().core_min(view.id());
    assert_eq!([o[0], o[1]], c);
}

#[test]
fn precision_at_utm_magnitudes() {
    // UTM south northings reach 10^7 m: a global f32 would be 1 m coarse there.
    let dir = tempfile::tempdir().unwrap();
    let mut c = synth_cloud(5_000, 3, [699_800.0, 9_999_800.0, 2_000.0], 190.0);
    c.xyz.push([699_999.999_9, 9_999_999.999_9, 2_029.999_9]);
    c.point_id.push(5_000);
    c.color.as_mut().unwrap().push([1, 2, 3]);
    c.track_len.as_mut().unwrap().push(3);
    c.intensity.as_mut().unwrap().push(4);
    c.classification.as_mut().unwrap().push(5);
    let p = dir.path().join("utm.ply");
    write_ply(&p, &c, Some("EPSG:32731"));
    let mut o = opts(&dir.path().join("s"));
    o.tile_size_m = 150.0;
    o.buffer_m = 30.0;
    run(&p, &p, &o).unwrap();
    let store = Store::open(&dir.path().join("s")).unwrap();
    let mut worst: f64 = 0.0;
    let by_id: HashMap<u64, [f64; 3]> = c
        .point_id
        .iter()
        .copied()
        .zip(c.xyz.iter().copied())
        .collect();
    for cp in copies(&store, Epoch::Before) {
        let want = by_id[&cp.id];
        for (a, b) in cp.pos.iter().zip(want) {
            worst = worst.max((a - b).abs());
        }
    }
    // The documented bound for 150 m tiles with 30 m buffers: 2^-24 * 210 m = 0.013 mm.
    assert!(worst < 1.3e-5, "worst error {worst} m");
}

#[test]
fn one_thread_and_two_give_identical_bytes_with_spilling() {
    let dir = tempfile::tempdir().unwrap();
    let (pb, pa, _, _) = two_epochs(dir.path(), 60_000);
    let mut reports = Vec::new();
    for threads in [1, 2] {
        let store = dir.path().join(format!("s{threads}"));
        let mut o = opts(&store);
        o.staging_limit_bytes = Some(1 << 20); // four blocks: spill often
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        reports.push(pool.install(|| run(&pb, &pa, &o)).unwrap());
    }
    assert!(
        reports[0].spill_events > 10 && reports[0].spilled_bytes > 0,
        "{}",
        reports[0]
    );
    let files = |root: &Path| -> BTreeMap<PathBuf, Vec<u8>> {
        let mut m = BTreeMap::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    m.insert(
                        p.strip_prefix(root).unwrap().to_path_buf(),
                        std::fs::read(&p).unwrap(),
                    );
                }
            }
        }
        m
    };
    let (f1, f2) = (files(&dir.path().join("s1")), files(&dir.path().join("s2")));
    assert!(f1.len() > 10);
    assert_eq!(f1.keys().collect::<Vec<_>>(), f2.keys().collect::<Vec<_>>());
    for (k, v) in &f1 {
        assert!(
            v == &f2[k],
            "{} differs between 1 and 2 threads",
            k.display()
        );
    }
    assert!(
        !f1.keys().any(|k| k.to_string_lossy().contains("spill")),
        "spill files left"
    );
    // A store built with spilling is the store built without, to the byte (the first epoch's
    // tiles are written before the second is read, from blocks and spill files alike).
    let unlimited = dir.path().join("s0");
    let mut o0 = opts(&unlimited);
    o0.memory_budget_bytes = 256 << 20; // and larger chunks
    let r0 = run(&pb, &pa, &o0).unwrap();
    assert_eq!(r0.spill_events, 0, "{r0}");
    let f0 = files(&unlimited);
    assert_eq!(f0.keys().collect::<Vec<_>>(), f1.keys().collect::<Vec<_>>());
    for (k, v) in &f0 {
        assert!(v == &f1[k], "{} differs with spilling", k.display());
    }
    // And it holds the same points as the input.
    let store = Store::open(&dir.path().join("s1")).unwrap();
    let b = io::read_all(&pb, &Default::default()).unwrap().1;
    check_store_against(&store, Epoch::Before, &b);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]
    #[test]
    fn ingested_tiling_properties(
        pts in prop::collection::vec((0.0f64..160.0, 0.0f64..160.0, 0u8..4), 1..300),
        tile in 20.0f64..60.0,
        bfrac in 0.0f64..0.45,
        ox in -30.0f64..30.0,
    ) {
        let dir = tempfile::tempdir().unwrap();
        let mut c = Cloud::default();
        for (i, (x, y, snap)) in pts.iter().enumerate() {
            // Some points exactly on core edges and buffer edges.
            let x = match snap {
                0 => ox + (x / tile).round() * tile,
                1 => ox + (x / tile).round() * tile - tile * bfrac,
                _ => *x,
            };
            c.push_xyz([300_000.0 + x, 5_000_000.0 + y, 1.0], i as u64);
        }
        let p = dir.path().join("p.ply");
        write_ply(&p, &c, None);
        let mut o = opts(&dir.path().join("s"));
        o.tile_size_m = tile;
        o.buffer_m = tile * bfrac;
        o.origin_m = [300_000.0 + ox, 0.0];
        run(&p, &p, &o).unwrap();
        let store = Store::open(&dir.path().join("s")).unwrap();
        check_store_against(&store, Epoch::Before, &c);
        check_store_against(&store, Epoch::After, &c);
    }
}

#[test]
fn corrupt_stores_are_refused_with_the_file_and_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let (pb, pa, _, _) = two_epochs(dir.path(), 3_000);
    let make = |name: &str| {
        let s = dir.path().join(name);
        run(&pb, &pa, &opts(&s)).unwrap();
        let store = Store::open(&s).unwrap();
        let t = *store
            .tiles()
            .iter()
            .max_by_key(|&&t| store.tile_entry(Epoch::Before, t).unwrap().core_count)
            .unwrap();
        (s.clone(), store.tile_path(Epoch::Before, t), t)
    };
    let says = |e: StoreError, file: &Path, what: &str| {
        let msg = e.to_string();
        assert!(
            msg.contains(&file.display().to_string()),
            "no file in: {msg}"
        );
        assert!(
            msg.contains("--force") || msg.contains("re-run"),
            "no fix in: {msg}"
        );
        assert!(msg.contains(what), "expected {what:?} in: {msg}");
    };

    // Truncated tile: refused by tile() (size against the manifest), in a store opened before
    // or after the cut; the store itself still opens, so that a run fails only the tiles that
    // read the file.
    let (s, f, t) = make("trunc");
    let opened = Store::open(&s).unwrap();
    let len = std::fs::metadata(&f).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&f)
        .unwrap()
        .set_len(len - 7)
        .unwrap();
    says(opened.tile(Epoch::Before, t).unwrap_err(), &f, "truncated");
    let reopened = Store::open(&s).unwrap();
    says(
        reopened.tile(Epoch::Before, t).unwrap_err(),
        &f,
        "truncated",
    );

    // A flipped byte in a column: the column checksum, at every open of the store (a failed
    // check does not count as done: the columns are checked until they pass once); in the
    // header: the header checksum.
    let (s, f, t) = make("flip");
    let mut bytes = std::fs::read(&f).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x10;
    std::fs::write(&f, &bytes).unwrap();
    let opened = Store::open(&s).unwrap();
    for _ in 0..2 {
        says(
            opened.tile(Epoch::Before, t).unwrap_err(),
            &f,
            "checksum mismatch in column",
        );
    }
    // Once the file is whole again, it opens, and its columns count as checked for this
    // store: a column byte flipped after that goes unseen by it (the price of not hashing a
    // tile at each of its eighteen maps in a comparison) ...
    bytes[last] ^= 0x10;
    std::fs::write(&f, &bytes).unwrap();
    opened.tile(Epoch::Before, t).unwrap();
    bytes[last] ^= 0x10;
    std::fs::write(&f, &bytes).unwrap();
    opened.tile(Epoch::Before, t).unwrap();
    // ... until any check fails (the header's here): then the columns are checked again.
    bytes[40] ^= 1;
    std::fs::write(&f, &bytes).unwrap();
    says(
        opened.tile(Epoch::Before, t).unwrap_err(),
        &f,
        "header checksum",
    );
    bytes[40] ^= 1;
    std::fs::write(&f, &bytes).unwrap();
    says(
        opened.tile(Epoch::Before, t).unwrap_err(),
        &f,
        "checksum mismatch in column",
    );
    says(
        Store::open(&s).unwrap().tile(Epoch::Before, t).unwrap_err(),
        &f,
        "checksum mismatch in column",
    );
    bytes[last] ^= 0x10;
    bytes[40] ^= 1; // the core count
    std::fs::write(&f, &bytes).unwrap();
    says(
        Store::open(&s).unwrap().tile(Epoch::Before, t).unwrap_err(),
        &f,
        "header checksum",
    );

    // Another format version in the manifest.
    let (s, _, _) = make("version");
    let m = s.join("manifest.json");
    let text = std::fs::read_to_string(&m).unwrap().replacen(
        &format!("\"format_version\": {FORMAT_VERSION}"),
        "\"format_version\": 99",
        1,
    );
    std::fs::write(&m, text).unwrap();
    says(Store::open(&s).unwrap_err(), &m, "format version 99");

    // A garbled manifest.
    let (s, _, _) = make("garbled");
    let m = s.join("manifest.json");
    std::fs::write(
        &m,
        format!("{{\"format_version\": {FORMAT_VERSION}, \"grid\": 3}}"),
    )
    .unwrap();
    says(Store::open(&s).unwrap_err(), &m, "corrupt store manifest");

    // Missing manifest.
    let (s, _, _) = make("nomanifest");
    std::fs::remove_file(s.join("manifest.json")).unwrap();
    says(Store::open(&s).unwrap_err(), &s, "no manifest.json");

    // A missing tile file: refused when the tile is read.
    let (s, f, t) = make("missing");
    std::fs::remove_file(&f).unwrap();
    says(
        Store::open(&s).unwrap().tile(Epoch::Before, t).unwrap_err(),
        &f,
        "cannot open",
    );

    // An incomplete temporary folder of an interrupted ingest.
    let gone = dir.path().join("gone.store");
    let tmp = dir.path().join("gone.store.tmp-4242");
    std::fs::create_dir_all(tmp.join("before")).unwrap();
    std::fs::write(tmp.join("before/tile_0_0.cdt"), b"partial").unwrap();
    let e = Store::open(&gone).unwrap_err().to_string();
    assert!(
        e.contains("gone.store.tmp-4242") && e.contains("interrupted"),
        "{e}"
    );
    says(Store::open(&tmp).unwrap_err(), &tmp, "interrupted");
}

#[test]
fn force_semantics_and_inputs_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let (pb, pa, _, _) = two_epochs(dir.path(), 2_000);
    let input_bytes = (std::fs::read(&pb).unwrap(), std::fs::read(&pa).unwrap());
    let s = dir.path().join("s");
    run(&pb, &pa, &opts(&s)).unwrap();
    let first = std::fs::read(s.join("manifest.json")).unwrap();
    // Without --force an existing store is refused and left as it was.
    let e = run(&pb, &pb, &opts(&s)).unwrap_err();
    assert!(
        matches!(e, StoreError::Exists { .. }) && e.to_string().contains("--force"),
        "{e}"
    );
    assert_eq!(std::fs::read(s.join("manifest.json")).unwrap(), first);
    // With --force it is replaced by the new one, and nothing is left beside it.
    let mut o = opts(&s);
    o.force = true;
    run(&pb, &pb, &o).unwrap();
    let store = Store::open(&s).unwrap();
    assert_eq!(store.manifest().epochs[1].source, pb);
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        names
            .iter()
            .all(|n| !n.contains(".tmp-") && !n.contains(".old-")),
        "{names:?}"
    );
    // The folder of a killed ingest of this machine (its process gone) is removed by the next
    // ingest; one of another machine, which may still be building, is kept.
    let host = citydiff::io::temp::host_tag();
    let killed = dir.path().join(format!("s.tmp-{host}-{}", u32::MAX - 7));
    let foreign = dir.path().join("s.tmp-other-node-77");
    for d in [&killed, &foreign] {
        std::fs::create_dir_all(d.join("before")).unwrap();
        std::fs::write(d.join("before/t.cdt"), b"x").unwrap();
    }
    run(&pb, &pb, &o).unwrap();
    if cfg!(target_os = "linux") {
        assert!(!killed.exists(), "the killed ingest's folder is removed");
    }
    assert!(foreign.is_dir(), "another machine's folder is kept");
    std::fs::remove_dir_all(&foreign).unwrap();
    // A failed ingest with --force (NaN input) keeps the old store.
    let nan = dir.path().join("nan.ply");
    let mut c = synth_cloud(10, 5, [500_000.0, 4_000_000.0, 0.0], 10.0);
    c.xyz[7][1] = f64::NAN;
    write_ply(&nan, &c, Some("EPSG:32631"));
    let e = run(&pb, &nan, &o).unwrap_err().to_string();
    assert!(e.contains("nan.ply") && e.contains("after"), "{e}");
    assert!(Store::open(&s).is_ok());
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains(".tmp-")), "{names:?}");
    // --force never replaces a folder that is not a store, nor one that holds an input.
    let other = dir.path().join("photos");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("keep.jpg"), b"x").unwrap();
    let e = run(
        &pb,
        &pa,
        &IngestOptions {
            store: other.clone(),
            ..o.clone()
        },
    )
    .unwrap_err();
    assert!(matches!(e, StoreError::NotAStore { .. }), "{e}");
    assert!(other.join("keep.jpg").is_file());
    let inside = s.join("before.ply");
    std::fs::copy(&pb, &inside).unwrap();
    let e = run(&inside, &pa, &o).unwrap_err();
    assert!(matches!(e, StoreError::InputInStore { .. }), "{e}");
    assert!(inside.is_file());
    assert_eq!(
        (std::fs::read(&pb).unwrap(), std::fs::read(&pa).unwrap()),
        input_bytes
    );
}

#[test]
fn crs_rules() {
    let dir = tempfile::tempdir().unwrap();
    let b = synth_cloud(3_000, 7, [770_500.0, 6_277_550.0, 40.0], 140.0);
    let pb = dir.path().join("b.ply");
    write_ply(&pb, &b, Some("EPSG:2154"));
    let bare = dir.path().join("bare.ply");
    write_ply(&bare, &b, None);
    // Only one side has a CRS: refused, saying how to fix it.
    let e = run(&pb, &bare, &opts(&dir.path().join("s1")))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--crs") && e.contains("after epoch has no CRS"),
        "{e}"
    );
    // --crs fills the missing one.
    let mut o = opts(&dir.path().join("s2"));
    o.crs = Some(Crs::parse("EPSG:2154").unwrap());
    run(&pb, &bare, &o).unwrap();
    // Different CRSs: the after epoch is reprojected into the before epoch's.
    let t = Transformer::new(
        &Crs::parse("EPSG:2154").unwrap(),
        &Crs::parse("EPSG:4326").unwrap(),
    )
    .unwrap();
    let mut a = b.clone();
    t.transform(&mut a.xyz).unwrap();
    let pa = dir.path().join("a_wgs84.ply");
    write_ply(&pa, &a, Some("EPSG:4326"));
    let s3 = dir.path().join("s3");
    let r = run(&pb, &pa, &opts(&s3)).unwrap();
    assert!(
        r.epochs[1]
            .reprojected_from
            .as_deref()
            .unwrap_or("")
            .contains("4326"),
        "{r}"
    );
    let store = Store::open(&s3).unwrap();
    assert_eq!(store.manifest().crs.as_deref(), Some("EPSG:2154"));
    let after: HashMap<u64, [f64; 3]> = copies(&store, Epoch::After)
        .into_iter()
        .filter(|c| c.membership.is_core())
        .map(|c| (c.id, c.pos))
        .collect();
    for (i, p) in b.xyz.iter().enumerate() {
        let q = after[&(i as u64)];
        assert!(
            (p[0] - q[0]).abs() < 1e-3 && (p[1] - q[1]).abs() < 1e-3,
            "{p:?} vs {q:?}"
        );
    }
    // A geographic CRS on both sides cannot be tiled.
    let e = run(&pa, &pa, &opts(&dir.path().join("s4")))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a projected CRS"), "{e}");
}

/// The first epoch's tiles are written before the second epoch is read, except those where it
/// has buffer points only: they wait for the second epoch, and are kept where it owns points
/// and dropped where it does not.
#[test]
fn first_epoch_buffer_only_tiles_wait_for_the_second() {
    let dir = tempfile::tempdir().unwrap();
    // 50 m tiles with 10 m buffers: the before points lie in tile (10000, 80000), those from
    // x = 500 040 in the buffer of (10001, 80000), those from y = 4 000 040 in the buffers of
    // (10000, 80001) and (10001, 80001). The after points are owned by (10001, 80000) and lie
    // in no buffer.
    let b = synth_cloud(3_000, 3, [500_012.0, 4_000_012.0, 10.0], 37.0);
    let a = synth_cloud(3_000, 4, [500_062.0, 4_000_012.0, 10.0], 26.0);
    let (pb, pa) = write_pair(dir.path(), &b, &a);
    let s = dir.path().join("s");
    let r = run(&pb, &pa, &opts(&s)).unwrap();
    assert_eq!(r.buffer_only_tiles_dropped, 2, "{r}");
    let store = Store::open(&s).unwrap();
    let mut ids: Vec<TileId> = store.tiles().to_vec();
    ids.sort_by_key(|t| (t.iy, t.ix));
    assert_eq!(
        ids,
        vec![TileId::new(10000, 80000), TileId::new(10001, 80000)]
    );
    let kept = store
        .tile(Epoch::Before, TileId::new(10001, 80000))
        .unwrap();
    assert!(
        kept.core_len() == 0 && kept.len() > 100,
        "{} points",
        kept.len()
    );
    assert!(
        store
            .tile(Epoch::After, TileId::new(10001, 80000))
            .unwrap()
            .core_len()
            > 0
    );
    check_store_against(&store, Epoch::Before, &b);
    check_store_against(&store, Epoch::After, &a);
}

/// A folder of point files that overlap repeats the points of the overlap: ingest counts them
/// and warns, naming the epoch; the same points in files that do not overlap give no warning.
#[test]
fn repeated_points_of_overlapping_files_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let b = synth_cloud(3_000, 11, [500_010.0, 4_000_010.0, 40.0], 120.0);
    let part = |keep: &dyn Fn(f64) -> bool| {
        let mut c = b.clone();
        let idx: Vec<usize> = (0..b.len()).filter(|&i| keep(b.xyz[i][0])).collect();
        c.xyz = idx.iter().map(|&i| b.xyz[i]).collect();
        c.point_id = idx.iter().map(|&i| b.point_id[i]).collect();
        c.color = b
            .color
            .as_ref()
            .map(|v| idx.iter().map(|&i| v[i]).collect());
        c.track_len = b
            .track_len
            .as_ref()
            .map(|v| idx.iter().map(|&i| v[i]).collect());
        c.intensity = b
            .intensity
            .as_ref()
            .map(|v| idx.iter().map(|&i| v[i]).collect());
        c.classification = b
            .classification
            .as_ref()
            .map(|v| idx.iter().map(|&i| v[i]).collect());
        c
    };
    let x0 = 500_010.0;
    let overlap = b
        .xyz
        .iter()
        .filter(|p| (x0 + 50.0..x0 + 70.0).contains(&p[0]))
        .count() as u64;
    assert!(overlap > 300, "{overlap}");
    let a = synth_cloud(3_000, 12, [500_010.0, 4_000_010.0, 40.0], 120.0);
    let pa = dir.path().join("a.ply");
    write_ply(&pa, &a, Some("EPSG:32631"));
    for (name, split_m, repeated) in [("overlapping", 20.0, overlap), ("apart", 0.0, 0)] {
        let tiles = dir.path().join(name);
        std::fs::create_dir(&tiles).unwrap();
        write_ply(
            &tiles.join("west.ply"),
            &part(&|x| x < x0 + 50.0 + split_m),
            Some("EPSG:32631"),
        );
        write_ply(
            &tiles.join("east.ply"),
            &part(&|x| x >= x0 + 50.0),
            Some("EPSG:32631"),
        );
        let s = dir.path().join(format!("s_{name}"));
        let r = run(&tiles, &pa, &opts(&s)).unwrap();
        assert_eq!(r.epochs[0].input_count, b.len() as u64 + repeated, "{name}");
        assert_eq!(r.epochs[0].repeated_points, repeated, "{name}");
        assert_eq!(r.epochs[1].repeated_points, 0, "{name}");
        let warned: Vec<&String> = r
            .warnings
            .iter()
            .filter(|w| w.contains("repeats"))
            .collect();
        if repeated > 0 {
            assert_eq!(warned.len(), 1, "{r}");
            assert!(
                warned[0].contains("before epoch")
                    && warned[0].contains(&format!("repeats {repeated} points"))
                    && warned[0].contains("input files that overlap"),
                "{}",
                warned[0]
            );
        } else {
            assert!(warned.is_empty(), "{r}");
        }
    }
}

/// Points a LAS file flags as withheld (to be taken as deleted) are left out of the store,
/// counted and warned about; the rest are stored, and the store's counts add up.
#[test]
fn withheld_las_points_are_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("las/1.2-with-color.las");
    let mut bytes = std::fs::read(&src).unwrap();
    let u32_at = |b: &[u8], at: usize| u32::from_le_bytes(b[at..at + 4].try_into().unwrap());
    let (start, record) = (
        u32_at(&bytes, 96) as usize,
        u16::from_le_bytes([bytes[105], bytes[106]]) as usize,
    );
    let total = u32_at(&bytes, 107) as u64;
    assert!(
        bytes[104] < 6,
        "a legacy point format: the flags are the class byte's top bits"
    );
    // Every third point of the first 300 withheld (bit 7 of the class byte).
    let flagged: Vec<usize> = (0..300).step_by(3).collect();
    for &i in &flagged {
        bytes[start + i * record + 15] |= 0x80;
    }
    let before = dir.path().join("withheld.las");
    std::fs::write(&before, &bytes).unwrap();
    let s = dir.path().join("s");
    let mut o = opts(&s);
    o.tile_size_m = 200.0;
    o.buffer_m = 20.0;
    let r = run(&before, &src, &o).unwrap();
    let n = flagged.len() as u64;
    assert_eq!(r.epochs[0].input_count, total);
    assert_eq!(r.epochs[0].withheld_points, n, "{r}");
    assert_eq!(r.epochs[0].core_points, total - n);
    assert_eq!(
        (r.epochs[1].withheld_points, r.epochs[1].core_points),
        (0, total)
    );
    let warned: Vec<&String> = r
        .warnings
        .iter()
        .filter(|w| w.contains("withheld"))
        .collect();
    assert_eq!(warned.len(), 1, "{r}");
    assert!(warned[0].contains(&format!("{n} withheld points")) && warned[0].contains("before"));
    // None of them is in the store, and its summary adds up without a warning.
    let store = Store::open(&s).unwrap();
    let ids: std::collections::BTreeSet<u64> =
        copies(&store, Epoch::Before).iter().map(|c| c.id).collect();
    assert!(flagged.iter().all(|&i| !ids.contains(&(i as u64))));
    assert_eq!(ids.len() as u64, total - n);
    let summary = inspect_store(&s).unwrap();
    assert!(
        !summary.warnings.iter().any(|w| w.contains("differ")),
        "{:?}",
        summary.warnings
    );
    // The manifest records the count only where there is one: a store without withheld
    // points keeps the manifest (and its digest, the stage keys) of earlier citydiffs.
    let manifest = std::fs::read_to_string(s.join("manifest.json")).unwrap();
    assert_eq!(manifest.matches("withheld_points").count(), 1);
    // A column of that name in another format is not the LAS flag: nothing is left out.
    let ply = dir.path().join("flags.ply");
    let mut text = String::from(
        "ply\nformat ascii 1.0\nelement vertex 50\nproperty double x\nproperty double y\n\
         property double z\nproperty uchar classification_flags\nend_header\n",
    );
    for i in 0..50 {
        text += &format!("{} {} 1.0 4\n", 500_000.0 + i as f64, 4_000_000.0);
    }
    std::fs::write(&ply, text).unwrap();
    let s2 = dir.path().join("s2");
    let r = run(&ply, &ply, &opts(&s2)).unwrap();
    assert_eq!(
        (r.epochs[0].withheld_points, r.epochs[0].core_points),
        (0, 50)
    );
    assert!(!r.warnings.iter().any(|w| w.contains("withheld")), "{r}");
}

#[test]
fn non_overlapping_and_one_epoch_tiles_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let b = synth_cloud(2_000, 8, [500_000.0, 4_000_000.0, 0.0], 60.0);
    let a = synth_cloud(2_000, 9, [502_000.0, 4_000_000.0, 0.0], 60.0);
    let (pb, pa) = write_pair(dir.path(), &b, &a);
    let s = dir.path().join("s");
    let r = run(&pb, &pa, &opts(&s)).unwrap();
    assert!(
        r.warnings.iter().any(|w| w.contains("do not overlap")),
        "{r}"
    );
    assert!(r.tiles_before_only > 0 && r.tiles_after_only > 0);
    assert_eq!(r.tiles, r.tiles_before_only + r.tiles_after_only);
    let store = Store::open(&s).unwrap();
    for &t in store.tiles() {
        let (vb, va) = (
            store.tile(Epoch::Before, t).unwrap(),
            store.tile(Epoch::After, t).unwrap(),
        );
        assert!(
            vb.is_empty() != va.is_empty(),
            "tile {t} should hold one epoch"
        );
        assert!(va.to_cloud().len() == va.len());
    }
    let summary = inspect_store(&s).unwrap();
    let text = summary.to_string();
    assert!(
        text.contains("before only") && text.contains("after only"),
        "{text}"
    );
    assert!(serde_json::to_string(&summary)
        .unwrap()
        .contains("\"tiles\""));
}

#[test]
fn inspect_and_density_map() {
    let dir = tempfile::tempdir().unwrap();
    let (pb, pa, _, _) = two_epochs(dir.path(), 5_000);
    let s = dir.path().join("s");
    run(&pb, &pa, &opts(&s)).unwrap();
    let summary = inspect_store(&s).unwrap();
    assert_eq!(summary.epochs[0].core_points, 5_000);
    assert_eq!(summary.tiles.iter().map(|t| t.after[0]).sum::<u64>(), 5_000);
    assert!(summary.warnings.is_empty(), "{:?}", summary.warnings);
    let text = summary.to_string();
    assert!(
        text.contains("50 m tiles, 10 m buffer") && text.contains("EPSG:32631"),
        "{text}"
    );
    let store = Store::open(&s).unwrap();
    let png_path = dir.path().join("density.png");
    let d = density_png(&store, &png_path).unwrap();
    let decoder = png::Decoder::new(std::fs::File::open(&png_path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (d.width_px, d.height_px));
    assert!(d.width_px > 100 && d.max_count > 0);
    let px: Vec<&[u8]> = buf[..info.buffer_size()].chunks(3).collect();
    assert!(px.iter().any(|p| p[0] > 0 && p[1] > 0), "overlap pixels");
    // The epochs are 4 m apart: somewhere only one of them is (cyan or red).
    assert!(px.iter().any(|p| p[0] == 0 && p[1] > 60) && px.iter().any(|p| p[0] > 60 && p[1] == 0));
}

#[test]
fn colmap_inputs_bring_their_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("s");
    let o = lund_opts(&s);
    let r = run(&fixture("colmap-lund/bin"), &fixture("colmap-lund/txt"), &o).unwrap();
    assert_eq!((r.epochs[0].cameras, r.epochs[0].images), (1, 29), "{r}");
    assert_eq!(r.epochs[1].images, 29);
    assert_eq!(r.epochs[0].dropped_attributes, vec!["error".to_string()]);
    assert!(r.warnings.iter().any(|w| w.contains("no CRS")));
    // COLMAP's repeated points (SIFT keypoints with several orientations; 70 in the text
    // model, and one more pair meets in the store's positions) are counted, not warned about.
    assert!(r.epochs.iter().all(|e| e.repeated_points >= 70), "{r:?}");
    assert!(!r.warnings.iter().any(|w| w.contains("repeats")), "{r}");
    let store = Store::open(&s).unwrap();
    assert_eq!(store.camera_counts(Epoch::Before), (1, 29));
    let model = io::colmap::read_model(&fixture("colmap-lund/bin")).unwrap();
    // Every tile with points is seen by some image of the traversal that made the points,
    // and the poses are the model's.
    let mut seen_tiles = 0;
    let mut seen_images = std::collections::BTreeSet::new();
    for &t in store.tiles() {
        let seeing = store.cameras_seeing(Epoch::Before, t).unwrap();
        for im in &seeing.images {
            assert!(seeing.camera_of(im).is_some());
            assert_eq!(im.pose, model.images[&im.id].pose);
            seen_images.insert(im.id);
        }
        let seeing = store.cameras_seeing(Epoch::After, t).unwrap();
        seen_tiles += usize::from(!seeing.is_empty());
        for im in &seeing.images {
            assert!(seeing.camera_of(im).is_some());
        }
    }
    assert!(seen_images.len() > 1, "{seen_images:?}");
    assert!(
        seen_tiles * 2 >= store.tiles().len(),
        "{seen_tiles} of {}",
        store.tiles().len()
    );
    assert!(store
        .cameras_seeing(Epoch::After, TileId::new(1000, 1000))
        .is_err());
    // Track lengths and colours survive.
    check_store_against(
        &store,
        Epoch::Before,
        &io::read_all(&fixture("colmap-lund/bin"), &Default::default())
            .unwrap()
            .1,
    );
    // A damaged or truncated camera file is refused when it is read.
    let t = *store
        .tiles()
        .iter()
        .find(|&&t| !store.cameras_seeing(Epoch::After, t).unwrap().is_empty())
        .unwrap();
    let cam = s.join(format!("after/cameras/tile_{}_{}.cdc", t.ix, t.iy));
    let mut bytes = std::fs::read(&cam).unwrap();
    bytes[20] ^= 1;
    std::fs::write(&cam, &bytes).unwrap();
    let e = Store::open(&s)
        .unwrap()
        .cameras_seeing(Epoch::After, t)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(".cdc") && e.contains("checksum") && e.contains("--force"),
        "{e}"
    );
    std::fs::write(&cam, &bytes[..bytes.len() - 1]).unwrap();
    let e = Store::open(&s)
        .unwrap()
        .cameras_seeing(Epoch::After, t)
        .unwrap_err()
        .to_string();
    assert!(e.contains(".cdc") && e.contains("bytes"), "{e}");
}

/// The image ids of `epoch` that `store` lists for each tile.
fn image_ids(store: &Store, epoch: Epoch) -> Vec<std::collections::BTreeSet<u32>> {
    store
        .tiles()
        .iter()
        .map(|&t| {
            let seeing = store.cameras_seeing(epoch, t).unwrap();
            seeing.images.iter().map(|im| im.id).collect()
        })
        .collect()
}

#[test]
fn after_camera_index_looks_past_the_warp() {
    // The same model in both epochs: with no pad the two indexes are equal; with one, the
    // after epoch's lists every image the before epoch's does, and more (a camera the warp
    // may bring within range of a tile).
    let dir = tempfile::tempdir().unwrap();
    let model = fixture("colmap-lund/bin");
    let index = |pad: f64, name: &str| {
        let mut o = lund_opts(&dir.path().join(name));
        o.camera_range_m = 0.5;
        o.after_camera_pad_m = pad;
        run(&model, &model, &o).unwrap();
        let store = Store::open(&dir.path().join(name)).unwrap();
        (
            image_ids(&store, Epoch::Before),
            image_ids(&store, Epoch::After),
        )
    };
    let (before, after) = index(0.0, "none");
    assert_eq!(before, after);
    let (before_p, after_p) = index(20.0, "pad");
    assert_eq!(before_p, before, "the before index does not move");
    assert!(before_p.iter().zip(&after_p).all(|(b, a)| b.is_subset(a)));
    let more: usize = before_p
        .iter()
        .zip(&after_p)
        .map(|(b, a)| a.len() - b.len())
        .sum();
    assert!(more > 0, "{before_p:?} {after_p:?}");
    // The configuration's pad: the pre-alignment's 5 m plus the clamp's sqrt(10 m²), kept
    // in the manifest.
    let cfg = citydiff::config::Config::default();
    let o = IngestOptions::from_config(&cfg, dir.path()).unwrap();
    assert_eq!(o.after_camera_pad_m, 5.0 + 10f64.sqrt());
    let pad = Store::open(&dir.path().join("pad")).unwrap();
    assert_eq!(pad.manifest().after_camera_pad_m, 20.0);
    // A store written before the pad was recorded reads as no pad.
    let path = dir.path().join("pad/manifest.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    json.as_object_mut().unwrap().remove("after_camera_pad_m");
    std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap()).unwrap();
    let old = Store::open(&dir.path().join("pad")).unwrap();
    assert_eq!(old.manifest().after_camera_pad_m, 0.0);
}

#[test]
fn buffer_is_checked_against_the_stage_radii() {
    let dir = tempfile::tempdir().unwrap();
    let (pb, pa, _, _) = two_epochs(dir.path(), 100);
    let mut o = IngestOptions::new(&dir.path().join("s"));
    o.buffer_m = 5.0;
    let e = run(&pb, &pa, &o).unwrap_err().to_string();
    assert!(
        e.contains("repopulate_max_hops") && e.contains("--buffer-m"),
        "{e}"
    );
    o.buffer_m = 80.0;
    let e = run(&pb, &pa, &o).unwrap_err().to_string();
    assert!(e.contains("half a tile"), "{e}");
    o.buffer_m = 30.0;
    o.memory_budget_bytes = 1 << 20;
    let e = run(&pb, &pa, &o).unwrap_err().to_string();
    assert!(e.contains("--memory-budget"), "{e}");
    assert_eq!(parse_bytes("256MiB").unwrap(), 256 << 20);
}

/// The six IGN LiDAR HD tiles of central Montpellier (thinned copies, see the fixture's
/// PROVENANCE.md) read as one cloud, against the one full tile as the other epoch.
#[test]
fn montpellier_lidar_hd_tiles() {
    let six = fixture("montpellier-lidarhd");
    let full = fixture("las/test_data_77050_627760_LA93_IGN69.laz");
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("mtp");
    let r = ingest(&six, &full, &IngestOptions::new(&s), &|_| {}).unwrap();
    let (nb, na) = (r.epochs[0].input_count, r.epochs[1].input_count);
    assert_eq!(na, 56_035);
    assert!(nb > 20_000, "{nb}");
    let store = Store::open(&s).unwrap();
    assert_eq!(store.crs().unwrap().epsg, Some(2154));
    for e in Epoch::ALL {
        let core: u64 = store
            .tiles()
            .iter()
            .map(|&t| store.tile(e, t).unwrap().core_len() as u64)
            .sum();
        assert_eq!(core, [nb, na][e.index()], "{e}");
    }
    // Real coordinates: every core point lies in its tile's core, classes are LiDAR HD's.
    let grid: Grid = *store.grid();
    for &t in store.tiles() {
        let v = store.tile(Epoch::Before, t).unwrap();
        for i in v.core_range().step_by(97) {
            let p = v.position(i);
            assert!(grid.core_contains(t, p[0], p[1]));
        }
        if let Some(c) = v.classification() {
            assert!(c
                .iter()
                .all(|&k| [1, 2, 3, 4, 5, 6, 9, 17, 64, 65, 66, 67].contains(&k) || k < 70));
        }
    }
    check_store_against(
        &store,
        Epoch::After,
        &io::read_all(&full, &Default::default()).unwrap().1,
    );
}

/// The same on the six full tiles from the shared data folder (not run by default: tests do
/// not read the shared folder). `CITYDIFF_MONTPELLIER_DIR=../shared/data/montpellier-lidarhd
/// cargo test --release --test store montpellier_full -- --ignored --nocapture`
#[test]
#[ignore]
fn montpellier_full_tiles() {
    let Ok(src) = std::env::var("CITYDIFF_MONTPELLIER_DIR") else {
        panic!("set CITYDIFF_MONTPELLIER_DIR");
    };
    let src = PathBuf::from(src);
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("mtp");
    let r = ingest(&src, &src, &IngestOptions::new(&s), &|_| {}).unwrap();
    println!("{r}");
    let input = io::read_all(&src, &Default::default()).unwrap().1;
    let store = Store::open(&s).unwrap();
    check_store_against(&store, Epoch::Before, &input);
    for e in Epoch::ALL {
        let core: u64 = store
            .tiles()
            .iter()
            .map(|&t| store.tile(e, t).unwrap().core_len() as u64)
            .sum();
        assert_eq!(core, input.len() as u64);
    }
    println!("{}", inspect_store(&s).unwrap());
}

/// Regenerates `tests/fixtures/montpellier-lidarhd/` from the shared data: every 8th point of
/// each of the six tiles, written by citydiff's LAS writer as LAZ. Not run by default.
/// `CITYDIFF_MONTPELLIER_DIR=../shared/data/montpellier-lidarhd cargo test --test store
/// regenerate_montpellier_fixture -- --ignored`
#[test]
#[ignore]
fn regenerate_montpellier_fixture() {
    let src = PathBuf::from(
        std::env::var("CITYDIFF_MONTPELLIER_DIR").expect("set CITYDIFF_MONTPELLIER_DIR"),
    );
    let out = fixture("montpellier-lidarhd");
    std::fs::create_dir_all(&out).unwrap();
    let mut names: Vec<PathBuf> = std::fs::read_dir(&src)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "laz"))
        .collect();
    names.sort();
    for p in names {
        let (info, c) = io::read_all(&p, &Default::default()).unwrap();
        let mut thin = Cloud::with_schema(&c.schema(), c.len() / 8 + 1);
        for i in (0..c.len()).step_by(8) {
            thin.push_from(&c, i);
        }
        let dst = out.join(p.file_name().unwrap());
        io::las::write_las(&dst, &thin, info.crs.as_ref(), &Default::default()).unwrap();
        println!("{} -> {} points", dst.display(), thin.len());
    }
}

#[test]
fn colmap_tracks_are_kept_for_the_free_space_check() {
    use citydiff::cloud::{track_sample, NO_IMAGE};
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("s");
    let mut o = lund_opts(&s);
    o.keep_tracks = true;
    // Binary before, text after: both readers give the same track images.
    run(&fixture("colmap-lund/bin"), &fixture("colmap-lund/txt"), &o).unwrap();
    let store = Store::open(&s).unwrap();
    let model = io::colmap::read_model(&fixture("colmap-lund/bin")).unwrap();
    let mut scratch = Vec::new();
    let want: HashMap<u64, [u32; 4]> = model
        .points
        .iter()
        .map(|p| {
            let s = track_sample(p.track.iter().map(|t| t.image_id), &mut scratch);
            (p.id, s)
        })
        .collect();
    let (mut checked, mut long) = (0, 0);
    for epoch in Epoch::ALL {
        for &t in store.tiles() {
            let view = store.tile(epoch, t).unwrap();
            let images = view.track_images().expect("a track_images column");
            // The comparison takes them from the tile's cloud.
            assert_eq!(view.to_cloud().track_images.as_deref(), Some(images));
            for (i, id) in view.point_id().iter().enumerate() {
                assert_eq!(images[i], want[id], "point {id}");
                let track = &model.points.iter().find(|p| p.id == *id).unwrap().track;
                for im in images[i].iter().filter(|&&im| im != NO_IMAGE) {
                    assert!(track.iter().any(|t| t.image_id == *im));
                }
                long += usize::from(images[i][3] != NO_IMAGE);
                checked += 1;
            }
        }
    }
    assert!(checked >= 2 * model.points.len(), "{checked}");
    assert!(long > 0, "no track of four images or more");
    // Without the check, the column is not kept.
    let plain = dir.path().join("plain");
    let mut o2 = lund_opts(&plain);
    o2.keep_tracks = false;
    run(
        &fixture("colmap-lund/bin"),
        &fixture("colmap-lund/bin"),
        &o2,
    )
    .unwrap();
    let store2 = Store::open(&plain).unwrap();
    let t = store2.tiles()[0];
    assert!(store2
        .tile(Epoch::After, t)
        .unwrap()
        .track_images()
        .is_none());
    assert!(
        std::fs::metadata(
            plain
                .join("after")
                .join(format!("tile_{}_{}.cdt", t.ix, t.iy))
        )
        .unwrap()
        .len()
            < std::fs::metadata(s.join("after").join(format!("tile_{}_{}.cdt", t.ix, t.iy)))
                .unwrap()
                .len()
    );
}

#[test]
fn colmap_points_without_poses_are_ingested_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("points-only");
    std::fs::create_dir(&model).unwrap();
    std::fs::copy(
        fixture("colmap-lund/bin/points3D.bin"),
        model.join("points3D.bin"),
    )
    .unwrap();
    let s = dir.path().join("s");
    let o = lund_opts(&s);
    let r = run(&model, &fixture("colmap-lund/bin"), &o).unwrap();
    assert_eq!(r.epochs[0].images, 0);
    assert_eq!(r.epochs[1].images, 29);
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("no cameras and images")),
        "{r}"
    );
    let store = Store::open(&s).unwrap();
    assert_eq!(store.camera_counts(Epoch::Before), (0, 0));
    assert!(store
        .cameras_seeing(Epoch::Before, store.tiles()[0])
        .unwrap()
        .is_empty());
    assert_eq!(r.epochs[0].core_points, 1655);
}

/// A store of an input in feet holds metres ([`citydiff::store::UnitScale`]): the Autzen BMX
/// epoch (x and y in metres, z in US survey feet) is stored with z in metres, the manifest
/// records the units, and the input's extent is reported in its own units. A store without
/// that record (written before positions were converted) is refused, naming the file and
/// how to rebuild it.
#[test]
fn a_store_holds_metres_and_refuses_one_in_feet() {
    use citydiff::crs::US_SURVEY_FOOT_M;
    let src = fixture("las").join("autzen-bmx-2010.las");
    let input = io::read_all(&src, &Default::default()).unwrap().1;
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let report = ingest(&src, &src, &IngestOptions::new(&s), &|_| {}).unwrap();
    let store = Store::open(&s).unwrap();
    let units = store.units();
    let [h, _, v] = units.metres_per_unit;
    // (The file's WKT gives the foot to 15 digits.)
    assert!(
        h == 1.0 && (v - US_SURVEY_FOOT_M).abs() < 1e-14,
        "{units:?}"
    );
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &t in store.tiles() {
        let v = store.tile(Epoch::Before, t).unwrap();
        for i in v.core_range() {
            lo = lo.min(v.position(i)[2]);
            hi = hi.max(v.position(i)[2]);
        }
    }
    let (zl, zh) = input
        .xyz
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
            (l.min(p[2]), h.max(p[2]))
        });
    for (got, feet) in [(lo, zl), (hi, zh)] {
        assert!(
            (got - feet * US_SURVEY_FOOT_M).abs() < 1e-3,
            "{got} m for {feet} ftUS"
        );
    }
    let b = report.epochs[0].bounds.unwrap();
    assert!(
        (b.min[2] - zl).abs() < 1e-2 && (b.max[2] - zh).abs() < 1e-2,
        "{b:?}"
    );

    let manifest = s.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    assert!(m["metres_per_unit"].is_array(), "{}", m["metres_per_unit"]);
    // A damaged record is refused, naming the field.
    m["metres_per_unit"] = serde_json::json!([0.0, 1.0]);
    std::fs::write(&manifest, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    let e = Store::open(&s).unwrap_err().to_string();
    assert!(
        e.contains("manifest.json") && e.contains("metres_per_unit") && e.contains("not positive"),
        "{e}"
    );
    m.as_object_mut().unwrap().remove("metres_per_unit");
    std::fs::write(&manifest, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    let e = Store::open(&s).unwrap_err().to_string();
    assert!(
        e.contains("manifest.json") && e.contains("older citydiff") && e.contains("--force"),
        "{e}"
    );
}
