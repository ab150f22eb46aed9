//! Generated ingest inputs for the ingest benchmark (`benches/ingest.rs`) and the bounded-memory
//! run (`examples/ingest.rs`, `tools/ingest_bench.sh`): a city-district-like cloud at UTM 48N
//! magnitudes in spatially random order (the worst case for the tile staging), with colour,
//! intensity and track lengths, written as binary PLY or as a COLMAP binary model with cameras.
//! Written in chunks, so that generating 30M points takes little memory.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use citydiff::cloud::{Cloud, Schema};
use citydiff::crs::Crs;
use citydiff::io::ply;
use citydiff::sfm::Pose;
use nalgebra::{Matrix3, Rotation3, Vector3};

/// Lower-left corner of the generated area, EPSG:32648 metres.
pub const ORIGIN: [f64; 3] = [370_000.0, 143_000.0, 5.0];
/// Points written per chunk.
const CHUNK: usize = 1 << 20;
/// Images of a generated COLMAP model, and keypoints per image.
const IMAGES: u32 = 1000;
const KEYPOINTS: u32 = 100;
/// Track length of every generated COLMAP point.
const TRACK: u32 = 5;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

/// Points `first..first + n` of the cloud with `seed` over `extent_m` square, shifted by
/// `shift` (the second epoch's drift).
fn chunk(first: usize, n: usize, seed: u64, extent_m: f64, shift: [f64; 3]) -> Cloud {
    let schema = Schema {
        color: true,
        track_len: true,
        intensity: true,
        ..Default::default()
    };
    let mut c = Cloud::with_schema(&schema, n);
    let mut r = Rng((seed ^ first as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let scale = extent_m / f64::from(1u32 << 24);
    for i in first..first + n {
        let v = r.next();
        let x = ORIGIN[0] + shift[0] + (v & 0xff_ffff) as f64 * scale;
        let y = ORIGIN[1] + shift[1] + ((v >> 24) & 0xff_ffff) as f64 * scale;
        let z = ORIGIN[2] + shift[2] + ((v >> 48) & 0x3fff) as f64 * 0.002;
        c.xyz.push([x, y, z]);
        c.point_id.push(i as u64);
        let w = r.next();
        c.color
            .as_mut()
            .unwrap()
            .push([w as u8, (w >> 8) as u8, (w >> 16) as u8]);
        c.track_len.as_mut().unwrap().push(TRACK);
        c.intensity.as_mut().unwrap().push((w >> 24) as u16);
    }
    c
}

/// Writes `n` points as binary little-endian PLY with a `crs EPSG:32648` comment.
pub fn write_ply(path: &Path, n: usize, seed: u64, extent_m: f64, shift: [f64; 3]) {
    let first = chunk(0, 0, seed, extent_m, shift);
    let comment = ply::crs_comment(&Crs::from_epsg(32648)).unwrap();
    let mut w = ply::PlyWriter::create(path, &ply::default_properties(&first.schema()), &[comment])
        .unwrap();
    let mut done = 0;
    while done < n {
        let k = CHUNK.min(n - done);
        w.write_chunk(&chunk(done, k, seed, extent_m, shift))
            .unwrap();
        done += k;
    }
    w.finish().unwrap();
}

/// Writes a COLMAP binary model: one SIMPLE_RADIAL camera, 1000 images on a grid over the area
/// looking east with 100 keypoints each, and `n` points with tracks of 5 (valid against the
/// images), plus `crs.txt` = EPSG:32648.
pub fn write_colmap(dir: &Path, n: usize, seed: u64, extent_m: f64, shift: [f64; 3]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("crs.txt"), "EPSG:32648\n").unwrap();
    let mut w = BufWriter::new(File::create(dir.join("cameras.bin")).unwrap());
    w.write_all(&1u64.to_le_bytes()).unwrap();
    w.write_all(&1u32.to_le_bytes()).unwrap();
    w.write_all(&2i32.to_le_bytes()).unwrap(); // SIMPLE_RADIAL
    w.write_all(&1600u64.to_le_bytes()).unwrap();
    w.write_all(&1200u64.to_le_bytes()).unwrap();
    for p in [1400.0f64, 800.0, 600.0, 0.02] {
        w.write_all(&p.to_le_bytes()).unwrap();
    }
    w.flush().unwrap();
    let east = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        Vector3::new(0.0, -1.0, 0.0),
        Vector3::new(0.0, 0.0, -1.0),
        Vector3::new(1.0, 0.0, 0.0),
    ]));
    let mut w = BufWriter::new(File::create(dir.join("images.bin")).unwrap());
    w.write_all(&u64::from(IMAGES).to_le_bytes()).unwrap();
    let side = (IMAGES as f64).sqrt().ceil() as u32;
    for id in 1..=IMAGES {
        let (gx, gy) = ((id - 1) % side, (id - 1) / side);
        let c = [
            ORIGIN[0] + shift[0] + (f64::from(gx) + 0.5) * extent_m / f64::from(side),
            ORIGIN[1] + shift[1] + (f64::from(gy) + 0.5) * extent_m / f64::from(side),
            ORIGIN[2] + 2.0,
        ];
        let pose = Pose::from_center_and_rotation(c, east);
        w.write_all(&id.to_le_bytes()).unwrap();
        for v in pose.qvec.iter().chain(&pose.tvec) {
            w.write_all(&v.to_le_bytes()).unwrap();
        }
        w.write_all(&1u32.to_le_bytes()).unwrap();
        w.write_all(format!("img{id:05}.jpg\0").as_bytes()).unwrap();
        w.write_all(&u64::from(KEYPOINTS).to_le_bytes()).unwrap();
        for k in 0..KEYPOINTS {
            w.write_all(&(f64::from(k) * 10.0).to_le_bytes()).unwrap();
            w.write_all(&(f64::from(k) * 7.0).to_le_bytes()).unwrap();
            w.write_all(&u64::MAX.to_le_bytes()).unwrap();
        }
    }
    w.flush().unwrap();
    let mut w = BufWriter::with_capacity(1 << 20, File::create(dir.join("points3D.bin")).unwrap());
    w.write_all(&(n as u64).to_le_bytes()).unwrap();
    let mut done = 0;
    while done < n {
        let k = CHUNK.min(n - done);
        let c = chunk(done, k, seed, extent_m, shift);
        for i in 0..k {
            let id = (done + i) as u64 + 1;
            w.write_all(&id.to_le_bytes()).unwrap();
            for v in c.xyz[i] {
                w.write_all(&v.to_le_bytes()).unwrap();
            }
            w.write_all(&c.color.as_ref().unwrap()[i]).unwrap();
            w.write_all(&0.5f64.to_le_bytes()).unwrap();
            w.write_all(&u64::from(TRACK).to_le_bytes()).unwrap();
            for t in 0..TRACK {
                let image = 1 + (id as u32 + t) % IMAGES;
                w.write_all(&image.to_le_bytes()).unwrap();
                w.write_all(&(id as u32 % KEYPOINTS).to_le_bytes()).unwrap();
            }
        }
        done += k;
    }
    w.flush().unwrap();
}
