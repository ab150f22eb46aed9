//! Reading the synthetic city's ground truth (`DIR/truth/`): the per-epoch point truth CSVs,
//! `objects.json` and the mask pairs `masks/pairs.json`.
//!
//! The layout is the contract between `citydiff synth` and `citydiff eval` (see the README):
//! `points_{before,after}.csv` with the header
//! `point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen` (`other_seen`
//! optional: 1 where absent), one row per `POINT3D_ID` of that epoch's model, sorted by id. Columns are found by name, so extra columns or
//! another order are accepted; every error names the file and the 1-based line.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{Epoch, EvalError};

/// The truth sub-folder of a synthetic city.
pub const TRUTH_DIR: &str = "truth";

pub use crate::synth::ObjectKind;

/// The kinds whose changed objects are counted, in report order.
pub const REPORT_KINDS: [ObjectKind; 5] = [
    ObjectKind::Building,
    ObjectKind::Crane,
    ObjectKind::Vehicle,
    ObjectKind::Barrier,
    ObjectKind::Tree,
];

fn kind_from_name<'de, D: serde::Deserializer<'de>>(d: D) -> Result<ObjectKind, D::Error> {
    let name = String::deserialize(d)?;
    ObjectKind::from_name(&name)
        .ok_or_else(|| serde::de::Error::custom(format!("unknown object kind {name:?}")))
}

/// The truth of one epoch's points, as columns sorted by strictly increasing id.
#[derive(Debug, Clone, Default)]
pub struct EpochTruth {
    /// The CSV this came from.
    pub path: PathBuf,
    /// `POINT3D_ID`s, strictly increasing.
    pub ids: Vec<u64>,
    /// Object id of each point (as written; ground may use any value).
    pub object_id: Vec<i64>,
    pub kind: Vec<ObjectKind>,
    /// Ground flag (ground points are left out of every point metric).
    pub ground: Vec<bool>,
    /// The point lies on an object that exists in this epoch only.
    pub changed: Vec<bool>,
    /// Position without the misalignment, world metres.
    pub true_xyz: Vec<[f64; 3]>,
    /// For a changed point, whether the other traversal looked at its place (the optional
    /// `other_seen` column; all true without it).
    pub other_seen: Vec<bool>,
    /// Whether the file has the `other_seen` column.
    pub has_other_seen: bool,
}

impl EpochTruth {
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Row index of point `id`, if the truth has it.
    pub fn index_of(&self, id: u64) -> Option<usize> {
        self.ids.binary_search(&id).ok()
    }

    /// Reads `points_before.csv` or `points_after.csv`.
    pub fn read_csv(path: &Path) -> Result<EpochTruth, EvalError> {
        let f = File::open(path).map_err(|source| EvalError::Open {
            path: path.into(),
            source,
        })?;
        let mut r = BufReader::with_capacity(1 << 20, f);
        let csv = |line: u64, msg: String| EvalError::Csv {
            path: path.into(),
            line,
            msg,
        };
        let mut buf = Vec::with_capacity(256);
        let mut line_no = 0u64;
        let read_line = |r: &mut BufReader<File>, buf: &mut Vec<u8>, line_no: u64| {
            buf.clear();
            r.read_until(b'\n', buf).map_err(|source| EvalError::Read {
                path: path.into(),
                line: line_no,
                source,
            })
        };

        // Header: find the columns by name.
        line_no += 1;
        if read_line(&mut r, &mut buf, line_no)? == 0 {
            return Err(csv(1, "empty file, expected a header".into()));
        }
        let header = std::str::from_utf8(trim_eol(&buf))
            .map_err(|_| csv(1, "header is not UTF-8".into()))?
            .trim_start_matches('\u{feff}');
        let names: Vec<&str> = header.split(',').map(str::trim).collect();
        const COLS: [&str; 8] = [
            "point3d_id",
            "object_id",
            "kind",
            "ground",
            "changed",
            "true_x",
            "true_y",
            "true_z",
        ];
        let mut col = [0usize; 8];
        let mut missing = Vec::new();
        for (k, want) in COLS.iter().enumerate() {
            match names.iter().position(|n| n == want) {
                Some(c) => col[k] = c,
                None => missing.push(*want),
            }
        }
        if !missing.is_empty() {
            return Err(csv(
                1,
                format!(
                    "header lacks the columns {} (found {header:?})",
                    missing.join(", ")
                ),
            ));
        }
        // The optional column, in the slot after `COLS`; "1" where the file lacks it.
        const SEEN: usize = COLS.len();
        let seen_col = names.iter().position(|n| *n == "other_seen");
        let ncols = names.len();
        // For each column of the file, the slot of `COLS` it fills, if any.
        let mut slot_of: Vec<Option<usize>> = vec![None; ncols];
        for (k, &c) in col.iter().chain(&seen_col).enumerate() {
            slot_of[c] = Some(k);
        }

        let mut t = EpochTruth {
            path: path.into(),
            has_other_seen: seen_col.is_some(),
            ..Default::default()
        };
        loop {
            line_no += 1;
            if read_line(&mut r, &mut buf, line_no)? == 0 {
                break;
            }
            let bytes = trim_eol(&buf);
            if bytes.iter().all(|b| b.is_ascii_whitespace()) {
                continue;
            }
            let text = std::str::from_utf8(bytes).map_err(|e| {
                csv(
                    line_no,
                    format!("not UTF-8 at byte {} of the line", e.valid_up_to()),
                )
            })?;
            let mut fields = [""; SEEN + 1];
            fields[SEEN] = "1";
            let mut n = 0usize;
            for s in text.split(',') {
                if let Some(Some(k)) = slot_of.get(n) {
                    fields[*k] = s.trim();
                }
                n += 1;
            }
            if n != ncols {
                return Err(csv(line_no, format!("{n} fields, the header has {ncols}")));
            }
            let get = |k: usize| fields[k];
            let id: u64 = get(0).parse().map_err(|_| {
                csv(
                    line_no,
                    format!("point3d_id {:?} is not an unsigned integer", get(0)),
                )
            })?;
            let object_id: i64 = get(1)
                .parse()
                .map_err(|_| csv(line_no, format!("object_id {:?} is not an integer", get(1))))?;
            let kind = ObjectKind::from_name(get(2))
                .ok_or_else(|| csv(line_no, format!("unknown kind {:?}", get(2))))?;
            let flag = |k: usize, name: &str| match get(k) {
                "0" => Ok(false),
                "1" => Ok(true),
                v => Err(csv(line_no, format!("{name} {v:?} is neither 0 nor 1"))),
            };
            let ground = flag(3, "ground")?;
            let changed = flag(4, "changed")?;
            let other_seen = flag(SEEN, "other_seen")?;
            let mut xyz = [0.0f64; 3];
            for (j, v) in xyz.iter_mut().enumerate() {
                let s = get(5 + j);
                *v = s
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        csv(
                            line_no,
                            format!("{} {s:?} is not a finite number", COLS[5 + j]),
                        )
                    })?;
            }
            if let Some(&last) = t.ids.last() {
                if id <= last {
                    return Err(csv(
                        line_no,
                        format!("point3d_id {id} is not greater than the previous {last} (rows must be sorted by id, without repeats)"),
                    ));
                }
            }
            t.ids.push(id);
            t.object_id.push(object_id);
            t.kind.push(kind);
            t.ground.push(ground);
            t.changed.push(changed);
            t.true_xyz.push(xyz);
            t.other_seen.push(other_seen);
        }
        Ok(t)
    }
}

fn trim_eol(b: &[u8]) -> &[u8] {
    let b = b.strip_suffix(b"\n").unwrap_or(b);
    b.strip_suffix(b"\r").unwrap_or(b)
}

/// In which epochs an object exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectEpochs {
    Both,
    Before,
    After,
}

/// One object of `objects.json` (fields eval does not use are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectRecord {
    pub id: i64,
    #[serde(deserialize_with = "kind_from_name")]
    pub kind: ObjectKind,
    pub epochs: ObjectEpochs,
    pub changed: bool,
    /// "demolished", "built", "moved_from", ...
    #[serde(default)]
    pub change: Option<String>,
}

#[derive(Debug, Deserialize)]
struct ObjectsFile {
    objects: Vec<ObjectRecord>,
}

/// One image pair with ground-truth masks (`masks/pairs.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaskPair {
    /// Image names as in `truth/mask_cameras/images.txt`.
    pub before_image: String,
    pub after_image: String,
    /// Mask paths relative to `DIR/truth/`.
    pub before_mask: String,
    pub after_mask: String,
}

#[derive(Debug, Deserialize)]
struct PairsFile {
    pairs: Vec<MaskPair>,
}

/// The whole truth of a synthetic city, less the masks themselves.
#[derive(Debug, Clone)]
pub struct Truth {
    /// `DIR/truth`.
    pub dir: PathBuf,
    /// Point truth per epoch, indexed by [`Epoch::index`].
    pub epochs: [EpochTruth; 2],
    /// Objects sorted by id.
    pub objects: Vec<ObjectRecord>,
}

impl Truth {
    /// Reads `root/truth/{points_before.csv, points_after.csv, objects.json}`; `root` is the
    /// folder `citydiff synth --out` wrote.
    pub fn read(root: &Path) -> Result<Truth, EvalError> {
        let dir = root.join(TRUTH_DIR);
        if !dir.is_dir() {
            return Err(EvalError::Missing {
                path: dir,
                what: "truth folder (expected the output folder of `citydiff synth`)",
            });
        }
        let before = EpochTruth::read_csv(&dir.join("points_before.csv"))?;
        let after = EpochTruth::read_csv(&dir.join("points_after.csv"))?;
        check_counts(root, &dir, [&before, &after])?;
        let objects_path = dir.join("objects.json");
        let file: ObjectsFile = read_json(&objects_path)?;
        let mut objects = file.objects;
        objects.sort_by_key(|o| o.id);
        if let Some(w) = objects.windows(2).find(|w| w[0].id == w[1].id) {
            return Err(EvalError::Json {
                path: objects_path,
                msg: format!("object id {} appears twice", w[0].id),
            });
        }
        Ok(Truth {
            dir,
            epochs: [before, after],
            objects,
        })
    }

    /// The point truth of `epoch`.
    pub fn epoch(&self, epoch: Epoch) -> &EpochTruth {
        &self.epochs[epoch.index()]
    }

    /// The object with `id`, if listed.
    pub fn object(&self, id: i64) -> Option<&ObjectRecord> {
        self.objects
            .binary_search_by_key(&id, |o| o.id)
            .ok()
            .map(|i| &self.objects[i])
    }

    /// Path of the mask pairs file.
    pub fn pairs_path(&self) -> PathBuf {
        self.dir.join("masks").join("pairs.json")
    }

    /// Reads `masks/pairs.json`; `None` if the truth has no masks.
    pub fn read_pairs(&self) -> Result<Option<Vec<MaskPair>>, EvalError> {
        let path = self.pairs_path();
        if !path.exists() {
            return Ok(None);
        }
        let file: PairsFile = read_json(&path)?;
        Ok(Some(file.pairs))
    }
}

/// Reads and parses a JSON file; errors name the file (and serde's line and column).
/// The truth's point counts against those `synth.json` records (`stats.epochs[i].points`),
/// where it records them: a CSV cut at a line end, or rows removed, would score a result
/// against part of the city without a word.
fn check_counts(root: &Path, dir: &Path, epochs: [&EpochTruth; 2]) -> Result<(), EvalError> {
    let manifest = root.join("synth.json");
    if !manifest.is_file() {
        return Ok(());
    }
    let doc: serde_json::Value = read_json(&manifest)?;
    for (i, (truth, name)) in epochs
        .into_iter()
        .zip(["points_before.csv", "points_after.csv"])
        .enumerate()
    {
        let Some(recorded) = doc["stats"]["epochs"][i]["points"].as_u64() else {
            continue;
        };
        if truth.len() as u64 != recorded {
            return Err(EvalError::Inconsistent {
                path: dir.join(name),
                msg: format!(
                    "the truth holds {} points where {} records {recorded} (a file cut short \
                     or edited; run `citydiff synth` again)",
                    truth.len(),
                    manifest.display()
                ),
            });
        }
    }
    Ok(())
}

pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, EvalError> {
    let f = File::open(path).map_err(|source| EvalError::Open {
        path: path.into(),
        source,
    })?;
    serde_json::from_reader(BufReader::new(f)).map_err(|e| EvalError::Json {
        path: path.into(),
        msg: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z\n";

    fn parse(body: &[u8]) -> Result<EpochTruth, EvalError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("points_before.csv");
        std::fs::write(&path, body).unwrap();
        EpochTruth::read_csv(&path)
    }

    fn err_text(body: &[u8]) -> String {
        parse(body).unwrap_err().to_string()
    }

    #[test]
    fn reads_rows_and_tolerates_crlf_and_column_order() {
        let t = parse(
            format!("{HEADER}1,7,building,0,1,370000.5,143000.25,12\r\n3,0,ground,1,0,1,2,3\n\n")
                .as_bytes(),
        )
        .unwrap();
        assert_eq!(t.ids, vec![1, 3]);
        assert_eq!(t.kind, vec![ObjectKind::Building, ObjectKind::Ground]);
        assert_eq!(t.ground, vec![false, true]);
        assert_eq!(t.changed, vec![true, false]);
        assert_eq!(t.true_xyz[0], [370000.5, 143000.25, 12.0]);
        assert_eq!(t.index_of(3), Some(1));
        assert_eq!(t.index_of(2), None);
        assert!(!t.has_other_seen);
        assert_eq!(
            t.other_seen,
            vec![true, true],
            "without the column every place is seen"
        );
        let t = parse(b"point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen\n1,7,building,0,1,1,2,3,0\n2,8,tree,0,1,1,2,3,1\n").unwrap();
        assert!(t.has_other_seen);
        assert_eq!(t.other_seen, vec![false, true]);
        let msg = err_text(b"point3d_id,object_id,kind,ground,changed,true_x,true_y,true_z,other_seen\n1,7,building,0,1,1,2,3,x\n");
        assert!(
            msg.contains("line 2") && msg.contains("other_seen"),
            "{msg}"
        );
        let t = parse(b"true_z,true_y,true_x,changed,ground,kind,object_id,point3d_id,extra\n3,2,1,0,0,tree,5,9,x\n")
            .unwrap();
        assert_eq!(
            (t.ids[0], t.object_id[0], t.true_xyz[0]),
            (9, 5, [1.0, 2.0, 3.0])
        );
    }

    #[test]
    fn bad_rows_name_file_and_line() {
        let cases: [(Vec<u8>, &str); 9] = [
            (b"".to_vec(), "line 1"),
            (b"point3d_id,object_id\n".to_vec(), "true_x"),
            (
                format!("{HEADER}1,7,building,0,1,1,2,3\n2,7,building,0,1,abc,2,3\n").into_bytes(),
                "line 3",
            ),
            (
                format!("{HEADER}1,7,building,0,1,1,2\n").into_bytes(),
                "7 fields",
            ),
            (
                format!("{HEADER}1,7,house,0,1,1,2,3\n").into_bytes(),
                "unknown kind",
            ),
            (
                format!("{HEADER}1,7,building,2,1,1,2,3\n").into_bytes(),
                "ground",
            ),
            (
                format!("{HEADER}2,7,building,0,1,1,2,3\n2,7,building,0,1,1,2,3\n").into_bytes(),
                "sorted",
            ),
            (
                format!("{HEADER}1,7,building,0,1,nan,2,3\n").into_bytes(),
                "finite",
            ),
            (
                [HEADER.as_bytes(), b"1,7,build\xffing,0,1,1,2,3\n"].concat(),
                "UTF-8",
            ),
        ];
        for (body, want) in cases {
            let msg = err_text(&body);
            assert!(msg.contains(want), "{msg:?} lacks {want:?}");
            assert!(msg.contains("points_before.csv"), "{msg:?} lacks the file");
        }
        let msg = err_text(
            format!("{HEADER}1,7,building,0,1,1,2,3\n2,7,building,0,1,abc,2,3\n").as_bytes(),
        );
        assert!(msg.contains("line 3") && msg.contains("true_x"), "{msg}");
    }
}
