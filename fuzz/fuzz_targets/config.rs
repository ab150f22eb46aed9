//! Config files: `Config::from_toml_str` on the input as text; what parses is written back
//! with `to_commented_toml`, which must parse again to the same configuration.
#![no_main]

use citydiff::config::Config;
use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: { citydiff_fuzz::init(citydiff_fuzz::config_seeds); },
    |data: &[u8]| {
        let Ok(text) = std::str::from_utf8(data) else {
            return;
        };
        match Config::from_toml_str(text, "fuzz") {
            Ok(cfg) => {
                let dumped = cfg.to_commented_toml();
                let again = Config::from_toml_str(&dumped, "fuzz (dumped)")
                    .unwrap_or_else(|e| panic!("a parsed config does not parse after dumping: {e}\n{dumped}"));
                assert!(again == cfg, "config changed in a dump round trip:\n{dumped}");
            }
            Err(e) => {
                let _ = e.to_string();
            }
        }
    }
);
