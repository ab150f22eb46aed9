//! CRS strings: `Crs::parse` (EPSG code, PROJ string or WKT), `Crs::from_wkt` and
//! `Crs::from_proj4` on the input as text; what parses is printed, turned back into WKT,
//! compared with itself and set up as a transform to EPSG:4326 that moves one point.
#![no_main]

use citydiff::crs::{Crs, Transformer};
use libfuzzer_sys::fuzz_target;

fn exercise(crs: &Crs) {
    let _ = (
        crs.to_string(),
        crs.short_name(),
        crs.is_geographic(),
        crs.to_wkt(),
    );
    assert!(crs.same_as(crs), "a CRS is not the same as itself: {crs:?}");
    let wgs84 = Crs::from_epsg(4326);
    if let Ok(t) = Transformer::new(crs, &wgs84) {
        let _ = t.transform_point([500_000.0, 4_000_000.0, 10.0]);
        let _ = t.transform_point([0.0, 0.0, 0.0]);
    }
}

fuzz_target!(
    init: { citydiff_fuzz::init(citydiff_fuzz::crs_seeds); },
    |data: &[u8]| {
        let text = String::from_utf8_lossy(data);
        for parsed in [Crs::parse(&text), Crs::from_wkt(&text), Crs::from_proj4(&text)] {
            match parsed {
                Ok(crs) => exercise(&crs),
                Err(e) => {
                    let _ = e.to_string();
                }
            }
        }
    }
);
