//! Reader throughput, points per second, for every input format.
//!
//! Each format is written once to a temporary folder from the same generated cloud, then read
//! back through the public path (`citydiff::io::open` and `read_chunk` with the default chunk
//! size). The LAZ reader is set against the `las` crate's own decoding loop on the same file,
//! in the same run, so that the ratio is meaningful on a noisy machine.
//!
//! Size: `CITYDIFF_BENCH_POINTS` (default 1,000,000; the issue's figures use 5,000,000):
//!
//! ```text
//! CITYDIFF_BENCH_POINTS=5000000 cargo bench --bench readers
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use citydiff::cloud::{Cloud, Schema};
use citydiff::io::{self, las as clas, ply, ReadOptions};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn n_points() -> usize {
    std::env::var("CITYDIFF_BENCH_POINTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000)
}

/// A street-scene-like cloud at UTM 48N magnitudes with colour and track lengths.
fn make_cloud(n: usize) -> Cloud {
    let schema = Schema {
        color: true,
        track_len: true,
        intensity: true,
        ..Default::default()
    };
    let mut c = Cloud::with_schema(&schema, n);
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    for i in 0..n {
        let r = next();
        let x = 370_000.0 + (r & 0xffff) as f64 * 0.01;
        let y = 143_000.0 + ((r >> 16) & 0xffff) as f64 * 0.01;
        let z = 5.0 + ((r >> 32) & 0x3fff) as f64 * 0.002;
        c.xyz.push([x, y, z]);
        c.point_id.push(i as u64);
        c.color
            .as_mut()
            .unwrap()
            .push([(r >> 40) as u8, (r >> 48) as u8, (r >> 56) as u8]);
        c.track_len.as_mut().unwrap().push(2 + (r % 11) as u32);
        c.intensity.as_mut().unwrap().push((r >> 20) as u16);
    }
    c
}

/// COLMAP points3D.bin written by hand from the documented layout (track length 5, no
/// images file, so tracks are not cross-checked: a model with millions of points would need an
/// images.bin of hundreds of megabytes).
fn write_colmap_points(dir: &Path, c: &Cloud) {
    std::fs::create_dir_all(dir).unwrap();
    let f = std::fs::File::create(dir.join("points3D.bin")).unwrap();
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    w.write_all(&(c.len() as u64).to_le_bytes()).unwrap();
    for i in 0..c.len() {
        w.write_all(&(i as u64 + 1).to_le_bytes()).unwrap();
        for v in c.xyz[i] {
            w.write_all(&v.to_le_bytes()).unwrap();
        }
        w.write_all(&c.color.as_ref().unwrap()[i]).unwrap();
        w.write_all(&0.5f64.to_le_bytes()).unwrap();
        w.write_all(&5u64.to_le_bytes()).unwrap();
        for k in 0..5u32 {
            w.write_all(&(1 + (i as u32 + k) % 1000).to_le_bytes())
                .unwrap();
            w.write_all(&(i as u32).to_le_bytes()).unwrap();
        }
    }
    w.flush().unwrap();
}

/// PCD binary with x y z (float) and rgb (packed float), written by hand.
fn write_pcd_binary(path: &Path, c: &Cloud) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    write!(
        w,
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n",
        n = c.len()
    )
    .unwrap();
    for i in 0..c.len() {
        // PCD files hold local coordinates as f32.
        for k in 0..3 {
            w.write_all(&((c.xyz[i][k] - [370_000.0, 143_000.0, 0.0][k]) as f32).to_le_bytes())
                .unwrap();
        }
        let [r, g, b] = c.color.as_ref().unwrap()[i];
        let packed = ((r as u32) << 16) | ((g as u32) << 8) | b as u32;
        w.write_all(&packed.to_le_bytes()).unwrap();
    }
    w.flush().unwrap();
}

fn write_xyz(path: &Path, c: &Cloud) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    writeln!(w, "x,y,z,red,green,blue").unwrap();
    for i in 0..c.len() {
        let p = c.xyz[i];
        let [r, g, b] = c.color.as_ref().unwrap()[i];
        writeln!(w, "{:.3},{:.3},{:.3},{r},{g},{b}", p[0], p[1], p[2]).unwrap();
    }
    w.flush().unwrap();
}

fn read_count(path: &Path) -> usize {
    let mut r = io::open(path, &ReadOptions::default()).unwrap();
    let mut buf = Cloud::default();
    let mut n = 0;
    loop {
        let k = r.read_chunk(&mut buf, io::DEFAULT_CHUNK_POINTS).unwrap();
        if k == 0 {
            return n;
        }
        n += k;
    }
}

/// The `las` crate's own decoding loop, the baseline for our LAS/LAZ reader.
fn las_crate_count(path: &Path) -> usize {
    let mut r = las::Reader::from_path(path).unwrap();
    let mut pd = las::PointDataBuilder::new().for_header(r.header()).build();
    let mut n = 0;
    loop {
        let k = r
            .fill_points(io::DEFAULT_CHUNK_POINTS as u64, &mut pd)
            .unwrap();
        if k == 0 {
            return n;
        }
        // Decode every point as the crate's users do (scaled coordinates and attributes).
        for p in pd.points() {
            std::hint::black_box(&p);
            n += 1;
        }
    }
}

fn bench_readers(c: &mut Criterion) {
    let n = n_points();
    let dir = tempfile::tempdir().unwrap();
    let cloud = make_cloud(n);
    let p = |name: &str| -> PathBuf { dir.path().join(name) };

    ply::write_ply(
        &p("cloud.ply"),
        &cloud,
        &ply::default_properties(&cloud.schema()),
        &[],
    )
    .unwrap();
    write_colmap_points(&p("colmap"), &cloud);
    clas::write_las(
        &p("cloud.las"),
        &cloud,
        None,
        &clas::LasWriteOptions::default(),
    )
    .unwrap();
    clas::write_las(
        &p("cloud.laz"),
        &cloud,
        None,
        &clas::LasWriteOptions::default(),
    )
    .unwrap();
    write_pcd_binary(&p("cloud.pcd"), &cloud);
    let n_text = (n / 10).max(1000);
    let mut small = Cloud::with_schema(&cloud.schema(), n_text);
    for i in 0..n_text {
        small.push_from(&cloud, i);
    }
    write_xyz(&p("cloud.csv"), &small);

    let mut g = c.benchmark_group("read");
    g.sample_size(10);
    g.throughput(Throughput::Elements(n as u64));
    for (name, file) in [
        ("ply_binary", "cloud.ply"),
        ("colmap_binary", "colmap"),
        ("las", "cloud.las"),
        ("laz", "cloud.laz"),
        ("pcd_binary", "cloud.pcd"),
    ] {
        let path = p(file);
        assert_eq!(read_count(&path), n, "{name}");
        g.bench_function(name, |b| b.iter(|| read_count(&path)));
    }
    for (name, file) in [
        ("las_crate_las", "cloud.las"),
        ("las_crate_laz", "cloud.laz"),
    ] {
        let path = p(file);
        g.bench_function(name, |b| b.iter(|| las_crate_count(&path)));
    }
    g.throughput(Throughput::Elements(n_text as u64));
    let path = p("cloud.csv");
    g.bench_function("xyz_csv", |b| b.iter(|| read_count(&path)));
    g.finish();
}

criterion_group!(benches, bench_readers);
criterion_main!(benches);
