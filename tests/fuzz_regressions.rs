//! One test per fuzzer finding: each input must fail with an error naming the file.

use std::path::Path;

#[test]
fn fuzz_findings_fail_cleanly() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz-regressions");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            continue;
        }
        seen += 1;
        let result =
            std::panic::catch_unwind(|| citydiff::io::read_all(&path, &Default::default()));
        match result {
            Err(_) => panic!("{}: panicked", path.display()),
            Ok(Ok(_)) => panic!("{}: read without error", path.display()),
            Ok(Err(e)) => {
                let msg = e.to_string();
                let name = path.file_name().unwrap().to_string_lossy();
                assert!(msg.contains(name.as_ref()), "{msg}");
            }
        }
    }
    assert!(seen >= 2, "fixtures missing");
}
