//! COLMAP binary model: the input is one of `cameras.bin`, `images.bin`, `points3D.bin`
//! (picked by its first byte), the other two come from a small model cut from the Lund
//! fixture. Reads it whole, streamed and through `io::open`, and round-trips what reads.
#![no_main]

use citydiff_fuzz::{check_colmap, lund_small_bin, scratch_dir, COLMAP_BIN};
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        citydiff_fuzz::init(|| citydiff_fuzz::colmap_seeds(true));
        lund_small_bin();
    },
    |data: &[u8]| {
        let Some((&sel, body)) = data.split_first() else {
            return;
        };
        let which = sel as usize % 3;
        let dir = scratch_dir().join("model-bin");
        std::fs::create_dir_all(&dir).expect("model folder");
        for (k, name) in COLMAP_BIN.iter().enumerate() {
            let bytes: &[u8] = if k == which { body } else { &lund_small_bin()[k] };
            std::fs::write(dir.join(name), bytes).expect("write model file");
        }
        check_colmap(&dir, true, sel);
    }
);
