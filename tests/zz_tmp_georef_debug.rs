use citydiff::crs::{Crs, Transformer};
use citydiff::reconstruct::{georef::*, poses};
#[test]
fn dbg() {
    let m = citydiff::io::colmap::read_model(std::path::Path::new(&std::env::var("M").unwrap())).unwrap();
    let utm = Crs::parse("EPSG:32633").unwrap();
    let t = Transformer::new(&Crs::parse("EPSG:4326").unwrap(), &utm).unwrap();
    let (mut src, mut dst) = (vec![], vec![]);
    for img in m.images.values() {
        let e = poses::read_exif(&std::path::Path::new("/work/shared/data/lund-images/images").join(&img.name)).unwrap().unwrap();
        src.push(img.pose.center()); dst.push(t.transform_point(e.gps.unwrap()).unwrap());
    }
    let poses: Vec<_> = m.images.values().map(|i| i.pose).collect();
    let up = camera_up(&poses);
    for method in [GeorefMethod::Positions, GeorefMethod::CameraUp] {
        let f = fit_similarity(&src, &dst, up, &GeorefOptions { method, ..Default::default() }).unwrap();
        let mean = f.residuals_m.iter().sum::<f64>() / f.residuals_m.len() as f64;
        println!("{method:?}: scale {:.3} mean {mean:.2} inl {} ratio {:.3} tilt {:?} roll {:.2} res {:?}", f.transform.scale, f.inliers.iter().filter(|b| **b).count(), f.track_ratio, f.camera_up_tilt_deg, f.roll_correction_deg, f.residuals_m.iter().map(|r| r.round()).collect::<Vec<_>>());
    }
}
