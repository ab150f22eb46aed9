//! COLMAP text model: the input is one of `cameras.txt`, `images.txt`, `points3D.txt`
//! (picked by its first byte), the other two come from a small model cut from the Maupertuis
//! fixture. Reads it whole, streamed and through `io::open`, and round-trips what reads.
#![no_main]

use citydiff_fuzz::{check_colmap, maupertuis_small_txt, scratch_dir, COLMAP_TXT};
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        citydiff_fuzz::init(|| citydiff_fuzz::colmap_seeds(false));
        maupertuis_small_txt();
    },
    |data: &[u8]| {
        let Some((&sel, body)) = data.split_first() else {
            return;
        };
        let which = sel as usize % 3;
        let dir = scratch_dir().join("model-txt");
        std::fs::create_dir_all(&dir).expect("model folder");
        for (k, name) in COLMAP_TXT.iter().enumerate() {
            let bytes: &[u8] = if k == which { body } else { &maupertuis_small_txt()[k] };
            std::fs::write(dir.join(name), bytes).expect("write model file");
        }
        check_colmap(&dir, false, sel);
    }
);
