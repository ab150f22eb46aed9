//! XYZ/CSV/TXT/PTS reading: layouts, headers, column specs and bad inputs.

use std::path::{Path, PathBuf};

use citydiff::cloud::{Cloud, ScalarType};
use citydiff::io::xyz::XyzReader;
use citydiff::io::{CloudInfo, IoError, Location, PointReader};

fn write(dir: &Path, name: &str, text: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn read(path: &Path, cols: Option<&[&str]>, chunk: usize) -> Result<(CloudInfo, Cloud), IoError> {
    let cols: Option<Vec<String>> = cols.map(|c| c.iter().map(|s| s.to_string()).collect());
    let mut r = XyzReader::open(path, cols.as_deref())?;
    let info = r.info().clone();
    let mut all = Cloud::with_schema(&info.schema, 0);
    let mut buf = Cloud::default();
    while r.read_chunk(&mut buf, chunk)? > 0 {
        assert!(buf.is_consistent());
        assert!(buf.len() <= chunk);
        all.append(&buf);
    }
    Ok((info, all))
}

#[test]
fn csv_with_header_maps_names_and_keeps_extras() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "a.csv",
        "X,Y,Z,Red,Green,Blue,Intensity,Classification,m3c2_distance\n\
         500000.125,4000000.5,12.25,255,0,10,300,6,-0.5\n\
         500001.0,4000001.0,13.0,1,2,3,0,2,0.25\n",
    );
    let (info, c) = read(&p, None, 100).unwrap();
    assert_eq!(c.len(), 2);
    assert_eq!(c.xyz[0], [500000.125, 4000000.5, 12.25]);
    assert_eq!(c.color.as_ref().unwrap()[0], [255, 0, 10]);
    assert_eq!(c.intensity.as_ref().unwrap(), &vec![300, 0]);
    assert_eq!(c.classification.as_ref().unwrap(), &vec![6, 2]);
    let e = c.extra_field("m3c2_distance").unwrap();
    assert_eq!(e.ty, ScalarType::F64);
    assert_eq!(e.values, vec![-0.5, 0.25]);
    assert_eq!(c.point_id, vec![0, 1]);
    assert!(info.encoding.contains("comma-separated") && info.encoding.contains("header"));
    assert_eq!(info.point_count, None);
}

#[test]
fn defaults_by_column_count() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "3.xyz", "1 2 3\n4   5\t6\n");
    let (_, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert!(c.color.is_none());

    let p = write(dir.path(), "6.xyz", "1 2 3 10 20 30\n");
    let (_, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.color.unwrap(), vec![[10, 20, 30]]);

    let p = write(dir.path(), "9.txt", "1\t2\t3\t10\t20\t30\t0\t0\t1\n");
    let (_, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.normal.unwrap(), vec![[0.0, 0.0, 1.0]]);

    let p = write(dir.path(), "5.txt", "1 2 3 7 8\n");
    let (_, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.extra_field("col5").unwrap().values, vec![8.0]);
}

#[test]
fn semicolons_with_decimal_commas_tabs_comments_and_crlf() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "eu.csv",
        "x;y;z\r\n1,5;2,25;3\r\n# note\r\n\r\n4;5;6,125\r\n",
    );
    let (info, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.xyz, vec![[1.5, 2.25, 3.0], [4.0, 5.0, 6.125]]);
    assert!(info.encoding.contains("semicolon"));

    let p = write(
        dir.path(),
        "cc.txt",
        "// exported by CloudCompare\n//X,Y,Z,R,G,B,Nx,Ny,Nz\n1,2,3,4,5,6,1,0,0\n",
    );
    let (info, c) = read(&p, None, 10).unwrap();
    assert!(
        info.encoding.contains("comment header"),
        "{}",
        info.encoding
    );
    assert_eq!(c.color.unwrap(), vec![[4, 5, 6]]);
    assert_eq!(c.normal.unwrap(), vec![[1.0, 0.0, 0.0]]);
}

/// Decimal commas inside space- or tab-separated numbers, and a byte-order mark before the
/// header or the first row (both gave "no x column" before).
#[test]
fn decimal_commas_without_semicolons_and_a_byte_order_mark() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "eu.xyz", "1,5 2,25 3\n4 5 -6,125\n");
    let (info, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.xyz, vec![[1.5, 2.25, 3.0], [4.0, 5.0, -6.125]]);
    assert!(
        info.encoding.contains("space-separated"),
        "{}",
        info.encoding
    );
    let p = write(dir.path(), "eu.txt", "x\ty\tz\n1,5\t2,5\t3,5\n");
    let (info, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.xyz, vec![[1.5, 2.5, 3.5]]);
    assert!(info.encoding.contains("tab-separated"), "{}", info.encoding);
    // Commas that separate fields stay separators.
    let p = write(dir.path(), "us.csv", "1, 2, 3\n4,5,6\n");
    assert_eq!(
        read(&p, None, 10).unwrap().1.xyz,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );

    let p = write(dir.path(), "bom.csv", b"\xef\xbb\xbfx,y,z\n1,2,3\n");
    let (info, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0]]);
    assert!(info.encoding.contains("header"), "{}", info.encoding);
    let p = write(dir.path(), "bom.xyz", b"\xef\xbb\xbf1 2 3\n4 5 6\n");
    assert_eq!(
        read(&p, None, 10).unwrap().1.xyz,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );
}

#[test]
fn sixteen_bit_colour_is_detected_on_the_first_lines() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "c16.txt",
        "x y z r g b\n1 2 3 100 200 65535\n4 5 6 41728 256 0\n",
    );
    let (_, c) = read(&p, None, 1).unwrap();
    assert_eq!(c.color.unwrap(), vec![[0, 0, 255], [163, 1, 0]]);
    let p = write(dir.path(), "c8.txt", "x y z r g b\n1 2 3 100 200 255\n");
    let (_, c) = read(&p, None, 1).unwrap();
    assert_eq!(c.color.unwrap(), vec![[100, 200, 255]]);
}

#[test]
fn pts_count_line_and_intensity() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "scan.pts",
        "2\n1 2 3 -2048 10 20 30\n4 5 6 2047 1 2 3\n",
    );
    let (_, c) = read(&p, None, 10).unwrap();
    assert_eq!(c.len(), 2);
    assert_eq!(c.intensity.unwrap(), vec![0, 65520]);
    assert_eq!(c.color.unwrap()[1], [1, 2, 3]);
}

/// A PTS count line is checked: a file of fewer or more points than it declares is refused
/// (truncated or corrupt), and a file of several scans, each after its own count line, reads.
#[test]
fn pts_counts_are_checked_and_scans_follow_each_other() {
    let dir = tempfile::tempdir().unwrap();
    let scans = "2\n1 2 3 0 10 20 30\n4 5 6 1 1 2 3\n\n1\n7 8 9 2 4 5 6\n";
    let p = write(dir.path(), "scans.pts", scans);
    for chunk in [1, 2, 10] {
        let (_, c) = read(&p, None, chunk).unwrap();
        assert_eq!(
            c.xyz,
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
        );
        assert_eq!(c.point_id, vec![0, 1, 2]);
    }
    let message = |text: &str| {
        let p = write(dir.path(), "bad.pts", text);
        match read(&p, None, 1) {
            Err(IoError::Parse { path, at, msg }) => {
                assert!(path.ends_with("bad.pts"));
                (at, msg)
            }
            other => panic!("{text:?}: {other:?}"),
        }
    };
    let (at, msg) = message("3\n1 2 3 0 10 20 30\n4 5 6 1 1 2 3\n");
    assert_eq!(at, Location::Line(3));
    assert!(
        msg.contains("ends after 2 of the 3 points") && msg.contains("line 1"),
        "{msg}"
    );
    let (at, msg) = message("1\n1 2 3 0 10 20 30\n4 5 6 1 1 2 3\n");
    assert_eq!(at, Location::Line(3));
    assert!(msg.contains("more points than the 1"), "{msg}");
    let (at, msg) = message("2\n1 2 3 0 10 20 30\n1\n4 5 6 1 1 2 3\n");
    assert_eq!(at, Location::Line(3));
    assert!(msg.contains("after 1 of the 2 points"), "{msg}");
    let (at, msg) = message(&format!("{}\n1 2 3 0 10 20 30\n", "9".repeat(300)));
    assert_eq!(at, Location::Line(1));
    assert!(msg.contains("is not a point count"), "{msg}");
}

#[test]
fn column_spec_with_skips_ids_and_track_lengths() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "p.txt", "17 1 2 3 0.5 4\n99 4 5 6 0.1 9\n");
    let (_, c) = read(&p, Some(&["point_id", "x", "y", "z", "_", "track_len"]), 10).unwrap();
    assert_eq!(c.point_id, vec![17, 99]);
    assert_eq!(c.track_len.unwrap(), vec![4, 9]);
    assert!(c.extra.is_empty());
    // A spec overrides a header line.
    let p = write(dir.path(), "h.csv", "a,b,c\n1,2,3\n");
    let (_, c) = read(&p, Some(&["y", "x", "z"]), 10).unwrap();
    assert_eq!(c.xyz, vec![[2.0, 1.0, 3.0]]);
}

#[test]
fn chunks_of_one_point_give_the_same_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let mut text = String::from("x y z intensity\n");
    for i in 0..1000 {
        text.push_str(&format!("{} {} {} {}\n", i, i * 2, i % 7, i % 300));
        if i % 100 == 0 {
            text.push_str("# checkpoint\n");
        }
    }
    let p = write(dir.path(), "big.xyz", text);
    let (_, a) = read(&p, None, 1).unwrap();
    let (_, b) = read(&p, None, 1 << 16).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.len(), 1000);
    assert_eq!(a.point_id[999], 999);
}

fn expect_line_err(text: &[u8], name: &str, line: u64, needles: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), name, text);
    let e = read(&p, None, 10).expect_err("should fail");
    let msg = e.to_string();
    assert!(msg.contains(&p.display().to_string()), "{msg}");
    match &e {
        IoError::Parse { at, .. } => assert_eq!(*at, Location::Line(line), "{msg}"),
        other => panic!("expected a parse error, got {other}"),
    }
    for n in needles {
        assert!(msg.contains(n), "{msg:?} should contain {n:?}");
    }
}

#[test]
fn bad_inputs_name_line_and_column() {
    expect_line_err(b"1 2 3\n4 5\n", "a.xyz", 2, &["expected 3 fields, found 2"]);
    expect_line_err(
        b"1 2 3\n4 5 6 7\n",
        "b.xyz",
        2,
        &["expected 3 fields, found 4"],
    );
    expect_line_err(
        b"x,y,z\n1,2,3\n1,abc,3\n",
        "c.csv",
        3,
        &["column 2", "\"y\"", "abc"],
    );
    expect_line_err(
        b"1 2 3 70000 0 0\n",
        "d.xyz",
        1,
        &["colour 70000 out of range"],
    );
    expect_line_err(b"1 2 3\n4 5 6\n7 \xff 9\n", "e.xyz", 3, &["UTF-8"]);
    expect_line_err(b"1 2 nan\n", "f.xyz", 1, &["non-finite"]);
    expect_line_err(
        b"x y z gps_time\n1 2 3 inf\n",
        "n.xyz",
        2,
        &["column 4", "GPS time inf is not a finite number"],
    );
    expect_line_err(b"x,y,elev_wrong\n1,2,3\n", "g.csv", 2, &["no z column"]);
    expect_line_err(b"x,y,z,x\n1,2,3,4\n", "h.csv", 2, &["appears twice"]);
    expect_line_err(b"x,y,z,r\n1,2,3,4\n", "i.csv", 2, &["r, g and b"]);
    expect_line_err(b"1 2\n", "j.xyz", 1, &["x, y and z need 3"]);
    expect_line_err(
        b"x y z\n1 2 3 -1\n",
        "k.xyz",
        1,
        &["header names 3 columns"],
    );
    // CR-only line ends (old Mac) are named, not read as one point of many columns.
    expect_line_err(b"1 2 3\r4 5 6\r7 8 9\r", "m.xyz", 1, &["carriage return"]);
    let mut long = vec![b'1'; citydiff::io::xyz::MAX_LINE_BYTES + 10];
    long.push(b'\n');
    expect_line_err(&long, "l.xyz", 1, &["longer than"]);
}

#[test]
fn empty_and_comment_only_files_are_empty() {
    let dir = tempfile::tempdir().unwrap();
    for (name, text) in [
        ("e.xyz", ""),
        ("c.xyz", "# nothing\n// here\n\n"),
        ("h.csv", "x,y,z\n"),
    ] {
        let p = write(dir.path(), name, text);
        match XyzReader::open(&p, None) {
            Err(IoError::Empty { path }) => assert_eq!(path, p),
            Err(e) => panic!("{name}: expected Empty, got {e}"),
            Ok(_) => panic!("{name}: expected Empty"),
        }
    }
}

/// A line of text that names no x column, and nothing after it, is not point text: the
/// error says so at its line (it used to read as an empty file).
#[test]
fn a_line_of_text_is_not_an_empty_cloud() {
    expect_line_err(b"hello world\n", "README.txt", 1, &["not a row of numbers"]);
}

#[test]
fn through_io_open_by_extension() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "pts.csv", "x,y,z\n1,2,3\n");
    let (info, c) = citydiff::io::read_all(&p, &Default::default()).unwrap();
    assert_eq!(info.format, citydiff::io::Format::Xyz);
    assert_eq!(c.len(), 1);
}
