//! PLY: the input is a `.ply` file, read by `PlyReader` chunk by chunk, through
//! `io::open` and through `io::read_all`; the three must agree.
#![no_main]

use citydiff::io::ply::{self, PlyReader};
use citydiff_fuzz::{assert_same_points, drain, drain_open, scratch_file, whole};
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: { citydiff_fuzz::init(citydiff_fuzz::ply_seeds); },
    |data: &[u8]| {
        let path = scratch_file("input.ply", data);
        let seed = data.len() as u8;
        let direct = PlyReader::open(&path)
            .map_err(|e| e.to_string())
            .and_then(|mut r| {
                let _ = (r.has_point_id(), r.comments().len(), r.obj_info().len());
                drain(&mut r, seed)
            });
        let _ = ply::has_point_id(&path);
        let opened = drain_open(&path, seed.wrapping_add(1));
        let all = whole(&path);
        citydiff_fuzz::report("direct", &direct);
        citydiff_fuzz::report("io::open", &opened);
        if let (Ok(a), Ok(b)) = (&direct, &opened) {
            assert_same_points(a, b, "PlyReader vs io::open");
        }
        if let (Ok(b), Ok(c)) = (&opened, &all) {
            assert_same_points(b, c, "io::open vs io::read_all");
        }
    }
);
