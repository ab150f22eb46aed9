use citydiff::crs::{Crs, Transformer};
#[test]
fn probe() {
    let seeds = [
        r#"PROJCS["NAD_1983_HARN_Lambert_Conformal_Conic",GEOGCS["GCS_North_American_1983_HARN",DATUM["NAD83_High_Accuracy_Regional_Network",SPHEROID["GRS_1980",6378137,298.257222101,AUTHORITY["EPSG","7019"]],AUTHORITY["EPSG","6152"]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["standard_parallel_1",43],PARAMETER["standard_parallel_2",45.5],PARAMETER["latitude_of_origin",41.75],PARAMETER["central_meridian",-120.5],PARAMETER["false_easting",1312335.958005249],PARAMETER["false_northing",0],UNIT["foot",0.3048,AUTHORITY["EPSG","9002"]]]"#,
        "+proj=utm +zone=48 +datum=WGS84 +units=m +no_defs",
        "+proj=lcc +lat_1=49 +lat_2=44 +lat_0=46.5 +lon_0=3 +x_0=700000 +y_0=6600000 +ellps=GRS80 +towgs84=0,0,0,0,0,0,0 +units=m",
        "EPSG:2154+5720",
        r#"PROJCS["x",GEOGCS["g",DATUM["d",SPHEROID["s",6378137,0]],PRIMEM["G",0]],PROJECTION["Polar_Stereographic"],PARAMETER["latitude_of_origin",-71],PARAMETER["central_meridian",0],UNIT["metre",1]]"#,
    ];
    let wgs = Crs::from_epsg(4326);
    let mut s: u64 = 1;
    let mut rnd = || { s ^= s << 13; s ^= s >> 7; s ^= s << 17; s };
    let alphabet = b"[](),\"0123456789.-+=e EPSGABCDprojutmzonelcc_";
    let mut n_ok = 0;
    for it in 0..3000 {
        let mut b = seeds[it % seeds.len()].as_bytes().to_vec();
        for _ in 0..(1 + rnd() % 4) {
            let i = (rnd() as usize) % (b.len() + 1);
            match rnd() % 3 {
                0 if i < b.len() => { b.remove(i); }
                1 => b.insert(i, alphabet[(rnd() as usize) % alphabet.len()]),
                _ if i < b.len() => b[i] = alphabet[(rnd() as usize) % alphabet.len()],
                _ => {}
            }
        }
        let t = String::from_utf8_lossy(&b).into_owned();
        for r in [Crs::parse(&t), Crs::from_wkt(&t), Crs::from_proj4(&t)] {
            if let Ok(c) = r {
                n_ok += 1;
                let _ = c.to_string(); let _ = c.to_wkt();
                if let Ok(tr) = Transformer::new(&c, &wgs) { let _ = tr.transform_point([1000.0, 2000.0, 3.0]); }
                if let Ok(tr) = Transformer::new(&wgs, &c) { let _ = tr.transform_point([3.0, 45.0, 3.0]); }
            }
        }
    }
    println!("ok parses {n_ok}");
}
