//! CRS parsing and transforms against known values.
//!
//! Reference coordinates were computed with pyproj 3.7.2 (PROJ 9.5.1), installed with
//! `pip install pyproj` in a scratch venv outside the repository, using
//! `Transformer.from_crs(src, dst, always_xy=True).transform(x, y, z)`; the values are
//! hard-coded below exactly as pyproj printed them. Tolerances: 1 mm for projected
//! coordinates, 1e-8 degrees for geographic ones.

use citydiff::crs::{reproject_to_common, Crs, CrsError, CrsKind, Transformer, US_SURVEY_FOOT_M};

const MM: f64 = 1e-3;
const DEG: f64 = 1e-8;

fn check(from: &str, to: &str, input: [f64; 3], want: [f64; 3], tol_xy: f64) {
    let t = Transformer::new(&Crs::parse(from).unwrap(), &Crs::parse(to).unwrap()).unwrap();
    let got = t.transform_point(input).unwrap();
    for k in 0..2 {
        assert!(
            (got[k] - want[k]).abs() < tol_xy,
            "{from} -> {to}: axis {k} got {:.12} want {:.12} (diff {:e})",
            got[k],
            want[k],
            (got[k] - want[k]).abs()
        );
    }
    assert!(
        (got[2] - want[2]).abs() < MM,
        "{from} -> {to}: z {} vs {}",
        got[2],
        want[2]
    );
}

// pyproj: EPSG:32648 -> EPSG:4326, (370000, 143000, 10) -> (103.83150850651822, 1.293492891001687, 10)
#[test]
fn utm48n_to_wgs84_singapore() {
    check(
        "EPSG:32648",
        "EPSG:4326",
        [370000.0, 143000.0, 10.0],
        [103.83150850651822, 1.293492891001687, 10.0],
        DEG,
    );
    // pyproj: (372345.678, 145678.901) -> (103.85257853703989, 1.317734410973626)
    check(
        "EPSG:32648",
        "EPSG:4326",
        [372345.678, 145678.901, 0.0],
        [103.85257853703989, 1.317734410973626, 0.0],
        DEG,
    );
}

// pyproj: EPSG:4326 -> EPSG:32648, (103.85, 1.29) -> (372057.3682255435, 142612.91053501843)
#[test]
fn wgs84_to_utm48n_singapore() {
    check(
        "epsg:4326",
        "EPSG:32648",
        [103.85, 1.29, 0.0],
        [372057.3682255435, 142612.91053501843, 0.0],
        MM,
    );
}

// pyproj: EPSG:2154 -> EPSG:4326, (770500, 6277550, 30) -> (3.8727772177479087, 43.593499829280304, 30)
// pyproj: EPSG:4326 -> EPSG:2154, (3.8737, 43.5935) -> (770574.5359877506, 6277550.843295265)
#[test]
fn lambert93_montpellier_both_ways() {
    check(
        "EPSG:2154",
        "EPSG:4326",
        [770500.0, 6277550.0, 30.0],
        [3.8727772177479087, 43.593499829280304, 30.0],
        DEG,
    );
    check(
        "EPSG:4326",
        "EPSG:2154",
        [3.8737, 43.5935, 0.0],
        [770574.5359877506, 6277550.843295265, 0.0],
        MM,
    );
}

// pyproj: EPSG:2154 -> EPSG:32631, (770500, 6277550) -> (570450.2501834474, 4827095.38013067)
#[test]
fn lambert93_to_utm31n_projected_to_projected() {
    check(
        "EPSG:2154",
        "EPSG:32631",
        [770500.0, 6277550.0, 0.0],
        [570450.2501834474, 4827095.38013067, 0.0],
        MM,
    );
}

// The CRS of pdal-samples/autzen_trim.laz: NAD83(HARN) / Oregon GIC Lambert in international
// feet (EPSG:2994). pyproj: EPSG:2994 -> EPSG:4152 (its own geographic CRS, no datum change):
// (636500, 849200) -> (-123.0715180026359, 44.0506697931114)
// (637000, 849400) -> (-123.06964058245114, 44.0512612257946)
// and back: EPSG:4152 -> EPSG:2994 of the first gives (636499.9999999995, 849200.0000000069).
#[test]
fn oregon_lambert_international_feet() {
    check(
        "EPSG:2994",
        "EPSG:4152",
        [636500.0, 849200.0, 0.0],
        [-123.0715180026359, 44.0506697931114, 0.0],
        DEG,
    );
    check(
        "EPSG:2994",
        "EPSG:4152",
        [637000.0, 849400.0, 0.0],
        [-123.06964058245114, 44.0512612257946, 0.0],
        DEG,
    );
    check(
        "EPSG:4152",
        "EPSG:2994",
        [-123.0715180026359, 44.0506697931114, 0.0],
        [636500.0, 849200.0, 0.0],
        MM,
    );
    let c = Crs::parse("EPSG:2994").unwrap();
    assert_eq!(c.horizontal_unit_m, 0.3048);
    assert_eq!(
        c.vertical_unit_m, 0.3048,
        "z follows the horizontal unit without a vertical CRS"
    );
}

// NAD83(HARN) -> WGS 84: pyproj applies a ~1 m transformation and gives
// (636500, 849200) -> (-123.07153219827921, 44.05067518522308); the pure-Rust engine applies the
// table's null +towgs84 shift and agrees with the EPSG:4152 values instead (documented).
#[test]
fn oregon_to_wgs84_datum_behaviour() {
    let t = Transformer::new(
        &Crs::parse("EPSG:2994").unwrap(),
        &Crs::parse("EPSG:4326").unwrap(),
    )
    .unwrap();
    let p = t.transform_point([636500.0, 849200.0, 0.0]).unwrap();
    #[cfg(not(feature = "proj"))]
    {
        assert!((p[0] - -123.0715180026359).abs() < DEG, "{p:?}");
        assert!((p[1] - 44.0506697931114).abs() < DEG, "{p:?}");
    }
    #[cfg(feature = "proj")]
    {
        assert!((p[0] - -123.07153219827921).abs() < 1e-7, "{p:?}");
        assert!((p[1] - 44.05067518522308).abs() < 1e-7, "{p:?}");
    }
}

/// The OGC WKT of autzen_trim.laz (no EPSG code anywhere at the top level).
const AUTZEN_WKT: &str = r#"PROJCS["NAD_1983_HARN_Lambert_Conformal_Conic",GEOGCS["GCS_North_American_1983_HARN",DATUM["NAD83_High_Accuracy_Regional_Network",SPHEROID["GRS_1980",6378137,298.257222101,AUTHORITY["EPSG","7019"]],AUTHORITY["EPSG","6152"]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["standard_parallel_1",43],PARAMETER["standard_parallel_2",45.5],PARAMETER["latitude_of_origin",41.75],PARAMETER["central_meridian",-120.5],PARAMETER["false_easting",1312335.958005249],PARAMETER["false_northing",0],UNIT["foot",0.3048,AUTHORITY["EPSG","9002"]]]"#;

#[test]
fn wkt_without_code_is_identified_and_transforms() {
    let c = Crs::from_wkt(AUTZEN_WKT).unwrap();
    assert_eq!(c.epsg, Some(2994));
    assert!(c.epsg_identified);
    assert_eq!(c.kind, CrsKind::Projected);
    assert_eq!(c.horizontal_unit_m, 0.3048);
    assert_eq!(
        c.name.as_deref(),
        Some("NAD_1983_HARN_Lambert_Conformal_Conic")
    );
    let t = Transformer::new(&c, &Crs::parse("EPSG:4152").unwrap()).unwrap();
    let p = t.transform_point([636500.0, 849200.0, 0.0]).unwrap();
    assert!((p[0] - -123.0715180026359).abs() < DEG && (p[1] - 44.0506697931114).abs() < DEG);
}

#[test]
fn wkt_parameters_give_a_pure_rust_definition_when_nothing_matches() {
    // Same Lambert, but a false easting no EPSG entry has: no code, still transformable.
    let wkt = AUTZEN_WKT.replace("1312335.958005249", "1000000");
    let c = Crs::from_wkt(&wkt).unwrap();
    assert_eq!(c.epsg, None);
    let def = c.proj4.as_deref().unwrap();
    assert!(
        def.contains("+proj=lcc") && def.contains("+to_meter=0.3048"),
        "{def}"
    );
    let t = Transformer::new(&c, &Crs::parse("EPSG:4152").unwrap()).unwrap();
    // Shifting the false easting by (1312335.958005249 - 1e6) ft moves x by the same amount.
    let p = t
        .transform_point([636500.0 - (1312335.958005249 - 1e6), 849200.0, 0.0])
        .unwrap();
    assert!((p[0] - -123.0715180026359).abs() < DEG && (p[1] - 44.0506697931114).abs() < DEG);
}

/// autzen-bmx-2023.las: compound NAD83 / Oregon LCC (m) + NAVD88 height (ftUS).
const BMX_WKT: &str = r#"COMPD_CS["NAD83 / Oregon LCC (m) + NAVD88 height (ftUS)",PROJCS["NAD83 / Oregon LCC (m)",GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",6378137,298.257222101,AUTHORITY["EPSG","7019"]],AUTHORITY["EPSG","6269"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4269"]],PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["latitude_of_origin",41.75],PARAMETER["central_meridian",-120.5],PARAMETER["standard_parallel_1",43],PARAMETER["standard_parallel_2",45.5],PARAMETER["false_easting",400000],PARAMETER["false_northing",0],UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG","2991"]],VERT_CS["NAVD88 height (ftUS)",VERT_DATUM["North American Vertical Datum 1988",2005,AUTHORITY["EPSG","5103"]],UNIT["US survey foot",0.304800609601219,AUTHORITY["EPSG","9003"]],AXIS["Gravity-related height",UP],AUTHORITY["EPSG","6360"]]]"#;

// pyproj: EPSG:2991 -> EPSG:4269, (194490, 259240) -> (-123.0656274702438, 44.05443985055768)
#[test]
fn compound_wkt_keeps_horizontal_code_and_vertical_feet() {
    let c = Crs::from_wkt(BMX_WKT).unwrap();
    assert_eq!(c.epsg, Some(2991));
    assert_eq!(c.vertical_epsg, Some(6360));
    assert!(!c.epsg_identified);
    assert_eq!(c.horizontal_unit_m, 1.0);
    assert!((c.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-12);
    assert_eq!(
        c.to_string(),
        "EPSG:2991+6360 (NAD83 / Oregon LCC (m) + NAVD88 height (ftUS))"
    );
    let t = Transformer::new(&c, &Crs::parse("EPSG:4269").unwrap()).unwrap();
    let p = t.transform_point([194490.0, 259240.0, 100.0]).unwrap();
    assert!((p[0] - -123.0656274702438).abs() < DEG && (p[1] - 44.05443985055768).abs() < DEG);
    // 100 US survey feet of height are 30.48006096 m in the geographic CRS.
    assert!((p[2] - 100.0 * US_SURVEY_FOOT_M).abs() < 1e-9, "{}", p[2]);
    // "EPSG:2991+6360" is the same system.
    let short = Crs::parse("EPSG:2991+6360").unwrap();
    assert!(short.same_as(&c));
    assert!((short.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-12);
}

#[test]
fn wkt2_with_id_and_axis_units() {
    let wkt2 = r#"PROJCRS["WGS 84 / UTM zone 48N",BASEGEOGCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563,LENGTHUNIT["metre",1]]],PRIMEM["Greenwich",0,ANGLEUNIT["degree",0.0174532925199433]],ID["EPSG",4326]],CONVERSION["UTM zone 48N",METHOD["Transverse Mercator",ID["EPSG",9807]],PARAMETER["Latitude of natural origin",0,ANGLEUNIT["degree",0.0174532925199433],ID["EPSG",8801]],PARAMETER["Longitude of natural origin",105,ANGLEUNIT["degree",0.0174532925199433],ID["EPSG",8802]],PARAMETER["Scale factor at natural origin",0.9996,SCALEUNIT["unity",1],ID["EPSG",8805]],PARAMETER["False easting",500000,LENGTHUNIT["metre",1],ID["EPSG",8806]],PARAMETER["False northing",0,LENGTHUNIT["metre",1],ID["EPSG",8807]]],CS[Cartesian,2],AXIS["(E)",east,ORDER[1],LENGTHUNIT["metre",1]],AXIS["(N)",north,ORDER[2],LENGTHUNIT["metre",1]],ID["EPSG",32648]]"#;
    let c = Crs::parse(wkt2).unwrap();
    assert_eq!(c.epsg, Some(32648));
    assert_eq!(c.kind, CrsKind::Projected);
    // Without the ID, the parameters identify the same code.
    let anon = wkt2.replace(r#",ID["EPSG",32648]]"#, "]");
    let c2 = Crs::parse(&anon).unwrap();
    assert_eq!(c2.epsg, Some(32648));
    assert!(c2.epsg_identified);
    assert!(c.same_as(&c2));
}

#[test]
fn parse_accepts_the_documented_forms() {
    for s in [
        "EPSG:2154",
        "epsg:2154",
        " Epsg:2154 ",
        "urn:ogc:def:crs:EPSG::2154",
        "2154",
    ] {
        let c = Crs::parse(s).unwrap();
        assert_eq!(c.epsg, Some(2154), "{s}");
        assert_eq!(c.name.as_deref(), Some("RGF93 / Lambert-93"), "{s}");
        assert_eq!(c.to_string(), "EPSG:2154 (RGF93 / Lambert-93)");
    }
    let p = Crs::parse("+proj=utm +zone=48 +datum=WGS84 +units=m +no_defs").unwrap();
    assert_eq!(p.epsg, Some(32648));
    assert!(p.same_as(&Crs::parse("EPSG:32648").unwrap()));
    let ft = Crs::parse(
        "+proj=tmerc +lat_0=0 +lon_0=9 +k=1 +x_0=0 +y_0=0 +ellps=intl +units=us-ft +vunits=m",
    )
    .unwrap();
    assert!((ft.horizontal_unit_m - US_SURVEY_FOOT_M).abs() < 1e-15);
    assert_eq!(ft.vertical_unit_m, 1.0);
    let geo = Crs::parse("EPSG:4326").unwrap();
    assert_eq!(geo.kind, CrsKind::Geographic);
    assert!(geo.is_geographic());
}

#[test]
fn parse_errors_are_clear() {
    let e = Crs::parse("EPSG:999999").unwrap_err();
    #[cfg(not(feature = "proj"))]
    {
        let msg = e.to_string();
        assert!(matches!(e, CrsError::UnknownEpsg { code: 999999 }));
        assert!(msg.contains("EPSG:999999") && msg.contains("proj"), "{msg}");
    }
    let _ = e;
    for bad in [
        "",
        "EPSG:",
        "EPSG:abc",
        "NOT_A_CRS",
        "PROJCS[\"x\"",
        "+proj=nonsense",
        "EPSG:2154+2154",
    ] {
        let e = Crs::parse(bad);
        assert!(e.is_err(), "{bad:?} should fail");
        assert!(!e.unwrap_err().to_string().is_empty());
    }
}

#[test]
fn unknown_code_without_definition_cannot_transform() {
    // from_epsg is infallible; the error comes when a transform is asked for.
    let c = Crs::from_epsg(999_999);
    assert_eq!(c.to_string(), "EPSG:999999");
    #[cfg(not(feature = "proj"))]
    {
        let err = Transformer::new(&c, &Crs::from_epsg(4326)).err().unwrap();
        assert!(
            matches!(err, CrsError::UnknownEpsg { code: 999_999 }),
            "{err}"
        );
    }
}

/// GeoTIFF keys of autzen_trim.laz (VLRs 34735/34736/34737, dumped from the file): a
/// user-defined (32767) Lambert conic conformal 2SP in feet (9002) on datum 6152.
#[test]
fn geotiff_user_defined_keys_identify_the_code() {
    let keys: [u16; 92] = [
        1, 1, 0, 21, 1024, 0, 1, 1, 1025, 0, 1, 1, 1026, 34737, 38, 0, 2048, 0, 1, 32767, 2049,
        34737, 60, 38, 2050, 0, 1, 6152, 2054, 0, 1, 9102, 2057, 34736, 1, 7, 2059, 34736, 1, 6,
        2061, 34736, 1, 8, 3059, 0, 1, 1, 3072, 0, 1, 32767, 3074, 0, 1, 32767, 3075, 0, 1, 8,
        3076, 0, 1, 9002, 3078, 34736, 1, 2, 3079, 34736, 1, 3, 3084, 34736, 1, 1, 3085, 34736, 1,
        0, 3086, 34736, 1, 4, 3087, 34736, 1, 5, 0, 0, 0, 0,
    ];
    let doubles = [
        41.75,
        -120.5,
        43.0,
        45.5,
        1312335.958005249,
        0.0,
        298.257222101,
        6378137.0,
        0.0,
    ];
    let ascii = "NAD_1983_HARN_Lambert_Conformal_Conic|GCS Name = GCS_North_American_1983_HARN|Primem = Greenwich||\0";
    let c = Crs::from_geotiff_keys(&keys, &doubles, ascii).unwrap();
    assert_eq!(c.epsg, Some(2994));
    assert!(c.epsg_identified);
    assert_eq!(c.horizontal_unit_m, 0.3048);
    assert_eq!(c.vertical_unit_m, 0.3048);
    // Lies in the directory are errors, not panics.
    assert!(Crs::from_geotiff_keys(&keys[..40], &doubles, ascii).is_err());
    assert!(Crs::from_geotiff_keys(&keys, &doubles[..3], ascii).is_err());
    assert!(Crs::from_geotiff_keys(&[1, 1], &[], "").is_err());
}

#[test]
fn geotiff_epsg_and_vertical_keys() {
    // ProjectedCSType 32648, VerticalCSType 6360, VerticalUnits 9003 (US survey foot).
    let keys = [
        1, 1, 0, 4, 1024, 0, 1, 1, 3072, 0, 1, 32648, 4096, 0, 1, 6360, 4099, 0, 1, 9003,
    ];
    let c = Crs::from_geotiff_keys(&keys, &[], "").unwrap();
    assert_eq!(c.epsg, Some(32648));
    assert_eq!(c.horizontal_unit_m, 1.0);
    assert_eq!(c.vertical_epsg, Some(6360));
    assert!((c.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-15);
    // Geographic model type with GeographicType 4326.
    let keys = [1, 1, 0, 2, 1024, 0, 1, 2, 2048, 0, 1, 4326];
    let g = Crs::from_geotiff_keys(&keys, &[], "").unwrap();
    assert_eq!(g.epsg, Some(4326));
    assert_eq!(g.kind, CrsKind::Geographic);
    // State plane in US survey feet by code: NAD83 / California zone 3 (ftUS), EPSG:2227.
    let keys = [1, 1, 0, 2, 1024, 0, 1, 1, 3072, 0, 1, 2227];
    let s = Crs::from_geotiff_keys(&keys, &[], "").unwrap();
    assert!(
        (s.horizontal_unit_m - US_SURVEY_FOOT_M).abs() < 1e-12,
        "{s:?}"
    );
}

#[test]
fn reproject_to_common_rule() {
    let a = Crs::parse("EPSG:2154").unwrap();
    let b = Crs::parse("EPSG:4326").unwrap();
    assert!(reproject_to_common(None, None).unwrap().is_none());
    assert!(reproject_to_common(Some(&a), Some(&a.clone()))
        .unwrap()
        .is_none());
    let t = reproject_to_common(Some(&a), Some(&b)).unwrap().unwrap();
    // The second input (WGS 84) goes into the first one's CRS (Lambert-93).
    let p = t.transform_point([3.8737, 43.5935, 0.0]).unwrap();
    assert!((p[0] - 770574.5359877506).abs() < MM && (p[1] - 6277550.843295265).abs() < MM);
    let e = reproject_to_common(Some(&a), None).err().unwrap();
    assert!(e.to_string().contains("second input has no CRS"), "{e}");
    assert!(matches!(
        reproject_to_common(None, Some(&b)),
        Err(CrsError::Missing { which: "first" })
    ));
}

#[test]
fn identity_and_unit_only_transforms() {
    let a = Crs::parse("EPSG:2991+6360").unwrap();
    let b = Crs::parse("EPSG:2991+5703").unwrap(); // NAVD88 height in metres
    let t = Transformer::new(&a, &b).unwrap();
    let p = t.transform_point([194490.0, 259240.0, 3937.0]).unwrap();
    assert_eq!([p[0], p[1]], [194490.0, 259240.0]);
    assert!((p[2] - 1200.0).abs() < 1e-9, "{}", p[2]);
    let same = Transformer::new(&a, &a).unwrap();
    assert!(same.is_identity());
}

#[test]
fn out_of_domain_points_fail_with_their_index() {
    let t = Transformer::new(
        &Crs::parse("EPSG:4326").unwrap(),
        &Crs::parse("EPSG:32648").unwrap(),
    )
    .unwrap();
    let mut pts = [[103.0, 1.0, 0.0], [103.0, 95.0, 0.0]];
    match t.transform(&mut pts) {
        Err(CrsError::Transform { index, .. }) => assert_eq!(index, 1),
        #[cfg(feature = "proj")]
        Err(_) => {}
        other => panic!("expected a transform error, got {other:?}"),
    }
}

/// 1M points UTM 48N -> WGS 84, best of 5, sequential (slices below the parallel threshold)
/// and whole (parallel on the rayon pool); run with
/// `cargo test --release --test crs -- --ignored --nocapture transform_speed`.
#[test]
#[ignore]
fn transform_speed() {
    let t = Transformer::new(
        &Crs::parse("EPSG:32648").unwrap(),
        &Crs::parse("EPSG:4326").unwrap(),
    )
    .unwrap();
    let n = 1_000_000;
    let fresh = || -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                [
                    360_000.0 + (i % 1000) as f64 * 20.0,
                    130_000.0 + (i / 1000) as f64 * 20.0,
                    5.0,
                ]
            })
            .collect()
    };
    let best = |whole: bool| {
        (0..5)
            .map(|_| {
                let mut pts = fresh();
                let t0 = std::time::Instant::now();
                if whole {
                    t.transform(&mut pts).unwrap();
                } else {
                    for c in pts.chunks_mut(50_000) {
                        t.transform(c).unwrap();
                    }
                }
                let dt = t0.elapsed().as_secs_f64();
                assert!(pts[0][0] > 103.0 && pts[0][0] < 104.0);
                dt
            })
            .fold(f64::INFINITY, f64::min)
    };
    let (seq, par) = (best(false), best(true));
    println!("1M points EPSG:32648 -> EPSG:4326: sequential {seq:.3} s, parallel {par:.3} s");
}

// Same as compound_wkt_keeps_horizontal_code_and_vertical_feet, with the codes removed and the
// false easting moved by 100 km so that no EPSG entry matches: the definition comes from the
// WKT parameters (pure Rust) or the WKT itself (PROJ).
#[test]
fn compound_wkt_without_codes_transforms() {
    let wkt = BMX_WKT
        .replace(r#",AUTHORITY["EPSG","2991"]"#, "")
        .replace(r#",AUTHORITY["EPSG","6360"]"#, "")
        .replace(
            r#"PARAMETER["false_easting",400000]"#,
            r#"PARAMETER["false_easting",500000]"#,
        );
    let c = Crs::from_wkt(&wkt).unwrap();
    assert_eq!((c.epsg, c.vertical_epsg), (None, None));
    assert!((c.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-12);
    let t = Transformer::new(&c, &Crs::parse("EPSG:4269").unwrap()).unwrap();
    let p = t.transform_point([294490.0, 259240.0, 10.0]).unwrap();
    assert!(
        (p[0] - -123.0656274702438).abs() < DEG && (p[1] - 44.05443985055768).abs() < DEG,
        "{p:?}"
    );
    assert!((p[2] - 10.0 * US_SURVEY_FOOT_M).abs() < 1e-9);
}

#[test]
fn compound_table_entries_split_into_components() {
    // EPSG:5698 is RGF93 / Lambert-93 + NGF-IGN69 height.
    let c = Crs::parse("EPSG:5698").unwrap();
    assert_eq!((c.epsg, c.vertical_epsg), (Some(2154), Some(5720)));
    assert_eq!(c.vertical_unit_m, 1.0);
    assert!(c.same_as(&Crs::parse("EPSG:2154+5720").unwrap()));
    assert!(
        c.same_as(&Crs::parse("EPSG:2154").unwrap()),
        "an unknown vertical is compatible"
    );
}

// pyproj: EPSG:9794 (RGF93 v2b / Lambert-93, not in the built-in table) -> EPSG:4326,
// (770500, 6277550) -> (3.8727772177479087, 43.593499829280304)
#[test]
fn codes_outside_the_table() {
    let r = Crs::parse("EPSG:9794");
    #[cfg(not(feature = "proj"))]
    {
        let e = r.unwrap_err();
        assert!(matches!(e, CrsError::UnknownEpsg { code: 9794 }), "{e}");
        assert!(e.to_string().contains("--features proj"));
    }
    #[cfg(feature = "proj")]
    {
        let c = r.unwrap();
        assert_eq!(c.epsg, Some(9794));
        assert_eq!(c.kind, CrsKind::Projected);
        let t = Transformer::new(&c, &Crs::parse("EPSG:4326").unwrap()).unwrap();
        let p = t.transform_point([770500.0, 6277550.0, 0.0]).unwrap();
        assert!((p[0] - 3.8727772177479087).abs() < DEG && (p[1] - 43.593499829280304).abs() < DEG);
        let v = Crs::parse("EPSG:6647").unwrap();
        assert_eq!((v.kind, v.vertical_epsg), (CrsKind::Vertical, Some(6647)));
    }
}

/// Fuzzer finding (fuzz/regressions/crs/proj4rs-dms-char-boundary.txt): proj4rs panicked on a
/// non-ASCII parameter value.
#[test]
fn non_ascii_proj_string_is_an_error_not_a_panic() {
    let err = citydiff::crs::Crs::parse("+proj=longlat +lon_0=\u{e9}1\"").unwrap_err();
    assert!(err.to_string().contains("ASCII"), "{err}");
}

/// Fuzzer finding (fuzz/regressions/crs/same-as-vertical-only.txt): a vertical-only CRS was not
/// the same as itself.
#[test]
fn every_parsed_crs_is_the_same_as_itself() {
    for text in [
        "6360",
        "EPSG:6360",
        "EPSG:2991+6360",
        "EPSG:32648",
        "+proj=utm +zone=48 +datum=WGS84",
    ] {
        let c = citydiff::crs::Crs::parse(text).unwrap();
        assert!(c.same_as(&c), "{text}: {c:?}");
    }
}

/// A CRS given only as a PROJ string that matches no EPSG code (the US-feet Oregon Lambert of
/// the Autzen data, written out) is kept by the files citydiff writes: LAS as WKT built from
/// it, PLY as the string, and each reads back as the same CRS with its units.
#[test]
fn a_proj_string_crs_survives_las_and_ply() {
    use citydiff::cloud::Cloud;
    use citydiff::io::{self, las, ply};
    let def = "+proj=lcc +lat_0=41.75 +lon_0=-120.5 +lat_1=43 +lat_2=45.5 +x_0=400000 +y_0=0 \
               +ellps=GRS80 +units=us-ft +no_defs";
    let crs = Crs::parse(def).unwrap();
    assert!(crs.epsg.is_none());
    assert!((crs.horizontal_unit_m - US_SURVEY_FOOT_M).abs() < 1e-15);
    let mut cloud = Cloud::default();
    for i in 0..10 {
        cloud.push_xyz([4_240_000.0 + i as f64, 880_000.0, 420.0], i);
    }
    let dir = tempfile::tempdir().unwrap();
    let (las_path, ply_path) = (dir.path().join("a.las"), dir.path().join("a.ply"));
    las::write_las(
        &las_path,
        &cloud,
        Some(&crs),
        &las::LasWriteOptions::default(),
    )
    .unwrap();
    let comments: Vec<String> = ply::crs_comment(&crs).into_iter().collect();
    assert_eq!(comments.len(), 1);
    ply::write_ply(
        &ply_path,
        &cloud,
        &ply::default_properties(&cloud.schema()),
        &comments,
    )
    .unwrap();
    for path in [&las_path, &ply_path] {
        let back = io::open(path, &io::ReadOptions::default())
            .unwrap()
            .info()
            .crs
            .clone()
            .unwrap_or_else(|| panic!("{}: no CRS", path.display()));
        assert!(back.same_as(&crs), "{}: {back:?}", path.display());
        assert!(
            (back.vertical_unit_m - US_SURVEY_FOOT_M).abs() < 1e-15,
            "{back:?}"
        );
    }
}
