//! Writers of the synthetic city's truth files: CSV, JSON and PNG, each written atomically.
//!
//! The layout is the contract between `citydiff synth` and `citydiff eval` (see the module
//! docs of [`crate::synth`]). Numbers are written the same way on every run (fixed decimals
//! in CSV, shortest round-trip in JSON), so that a seed gives identical bytes.

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use super::SynthError;
use crate::io::write_atomic;

/// One row of `truth/points_{before,after}.csv`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TruthRow {
    pub point3d_id: u64,
    pub object_id: u32,
    pub kind: &'static str,
    pub ground: bool,
    pub changed: bool,
    pub true_xyz: [f64; 3],
    /// Index of the object in the scene (not written).
    pub object_index: u32,
    /// For a changed point: whether the other traversal looked at its place (see
    /// [`super::observe`]); true for the others.
    pub other_seen: bool,
}

impl TruthRow {
    /// The row of point `id` on object `object_index` of `scene`, at `true_xyz` (world);
    /// observed by the other drive until [`super::observe`] says otherwise.
    pub(crate) fn of(
        id: u64,
        scene: &super::scene::Scene,
        object_index: u32,
        true_xyz: [f64; 3],
    ) -> Self {
        let obj = &scene.objects[object_index as usize];
        TruthRow {
            point3d_id: id,
            object_id: obj.id,
            kind: obj.kind.name(),
            ground: obj.kind == super::scene::ObjectKind::Ground,
            changed: obj.changed(),
            true_xyz,
            object_index,
            other_seen: true,
        }
    }
}

/// Header of the truth CSV files.
pub(crate) const TRUTH_HEADER: &str =
    "point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen";

/// Writes a truth CSV (rows must already be sorted by `point3d_id`).
pub(crate) fn write_truth_csv(path: &Path, rows: &[TruthRow]) -> Result<(), SynthError> {
    write_atomic(path, |w| {
        writeln!(w, "{TRUTH_HEADER}")?;
        for r in rows {
            writeln!(
                w,
                "{},{},{},{},{},{:.4},{:.4},{:.4},{}",
                r.point3d_id,
                r.object_id,
                r.kind,
                u8::from(r.ground),
                u8::from(r.changed),
                r.true_xyz[0],
                r.true_xyz[1],
                r.true_xyz[2],
                u8::from(r.other_seen)
            )?;
        }
        Ok(())
    })?;
    Ok(())
}

/// Writes a value as pretty JSON with a final newline.
pub(crate) fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), SynthError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| SynthError::Json {
        path: path.into(),
        source,
    })?;
    write_atomic(path, |w| {
        w.write_all(text.as_bytes())?;
        w.write_all(b"\n")
    })?;
    Ok(())
}

/// Writes a text file.
pub(crate) fn write_text(path: &Path, text: &str) -> Result<(), SynthError> {
    write_atomic(path, |w| w.write_all(text.as_bytes()))?;
    Ok(())
}

/// Encodes an 8-bit grey image as PNG.
pub(crate) fn encode_grey_png(width: usize, height: usize, data: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    {
        let w = u32::try_from(width).map_err(|_| "image too wide".to_string())?;
        let h = u32::try_from(height).map_err(|_| "image too tall".to_string())?;
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut writer = enc.write_header().map_err(|e| e.to_string())?;
        writer.write_image_data(data).map_err(|e| e.to_string())?;
        writer.finish().map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// Writes bytes to a file.
pub(crate) fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    write_atomic(path, |w| w.write_all(bytes))?;
    Ok(())
}

/// Rounds to millimetres for the JSON files.
pub(crate) fn mm(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_csv_layout() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        let rows = [
            TruthRow {
                point3d_id: 1,
                object_id: 7,
                kind: "building",
                ground: false,
                changed: true,
                true_xyz: [370_000.123_45, 143_000.5, 20.0],
                object_index: 3,
                other_seen: false,
            },
            TruthRow {
                point3d_id: 2,
                object_id: 1,
                kind: "ground",
                ground: true,
                changed: false,
                true_xyz: [1.0, 2.0, 3.0],
                object_index: 0,
                other_seen: true,
            },
        ];
        write_truth_csv(&p, &rows).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(
            text,
            "point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen\n\
             1,7,building,0,1,370000.1235,143000.5000,20.0000,0\n\
             2,1,ground,1,0,1.0000,2.0000,3.0000,1\n"
        );
    }

    #[test]
    fn png_round_trip() {
        let data: Vec<u8> = (0..12 * 5)
            .map(|i| if i % 7 == 0 { 255 } else { 0 })
            .collect();
        let bytes = encode_grey_png(12, 5, &data).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = dec.read_info().unwrap();
        let mut buf = vec![0u8; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (12, 5));
        assert_eq!(info.color_type, png::ColorType::Grayscale);
        assert_eq!(&buf[..info.buffer_size()], &data[..]);
    }
}
