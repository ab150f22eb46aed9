//! XYZ/CSV text: the input is a `.xyz` file, read by `XyzReader` (header detection, no
//! column spec) chunk by chunk, through `io::open` and through `io::read_all`; the three
//! must agree.
#![no_main]

use citydiff::io::xyz::XyzReader;
use citydiff_fuzz::{assert_same_points, drain, drain_open, scratch_file, whole};
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: { citydiff_fuzz::init(citydiff_fuzz::xyz_seeds); },
    |data: &[u8]| {
        let path = scratch_file("input.xyz", data);
        let seed = data.len() as u8;
        let direct = XyzReader::open(&path, None)
            .map_err(|e| e.to_string())
            .and_then(|mut r| drain(&mut r, seed));
        let opened = drain_open(&path, seed.wrapping_add(1));
        let all = whole(&path);
        citydiff_fuzz::report("direct", &direct);
        citydiff_fuzz::report("io::open", &opened);
        if let (Ok(a), Ok(b)) = (&direct, &opened) {
            assert_same_points(a, b, "XyzReader vs io::open");
        }
        if let (Ok(b), Ok(c)) = (&opened, &all) {
            assert_same_points(b, c, "io::open vs io::read_all");
        }
    }
);
