//! Every kind of bad run.csv gets an error naming the file, line and column, or, for a
//! truncated last row, a warning with the rest analysed.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use testbed_analysis::read::{columns, read_run_csv, ReadError};
use testbed_estimator::record::{RunRow, RunWriter};

fn good_csv(dir: &tempfile::TempDir, rows: usize) -> PathBuf {
    let path = dir.path().join("run.csv");
    let mut w = RunWriter::create(&path).unwrap();
    for k in 0..rows {
        w.write(&RunRow { frame_seq: k as u64, true_qw: 1.0, est_qw: 1.0, ..RunRow::default() })
            .unwrap();
    }
    path
}

fn rewrite(path: &PathBuf, f: impl FnOnce(String) -> String) {
    let text = std::fs::read_to_string(path).unwrap();
    std::fs::write(path, f(text)).unwrap();
}

#[test]
fn a_good_file_reads_back_every_row() {
    let dir = tempfile::tempdir().unwrap();
    let data = read_run_csv(&good_csv(&dir, 5)).unwrap();
    assert_eq!(data.rows.len(), 5);
    assert!(data.warnings.is_empty());
    assert_eq!(data.rows[4].frame_seq, 4);
}

#[test]
fn an_empty_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.csv");
    std::fs::write(&path, "").unwrap();
    let e = read_run_csv(&path).unwrap_err();
    assert!(matches!(e, ReadError::Empty { .. }), "{e}");
    assert!(e.to_string().contains("run.csv: empty file"));
}

#[test]
fn a_header_without_rows() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_csv(&dir, 0);
    std::fs::write(&path, columns().join(",") + "\n").unwrap();
    assert!(matches!(read_run_csv(&path).unwrap_err(), ReadError::NoRows { .. }));
}

#[test]
fn missing_columns_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_csv(&dir, 3);
    rewrite(&path, |t| t.replacen("nis,", "nsi,", 1).replacen("est_qw", "est_w", 1));
    let e = read_run_csv(&path).unwrap_err().to_string();
    assert!(e.contains("missing columns: est_qw, nis"), "{e}");
}

#[test]
fn a_non_numeric_value_names_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_csv(&dir, 3);
    // Line 3 is the second data row; its nis field becomes text.
    let nis = columns().iter().position(|c| c == "nis").unwrap();
    rewrite(&path, |t| {
        let mut lines: Vec<String> = t.lines().map(str::to_owned).collect();
        let mut f: Vec<String> = lines[2].split(',').map(str::to_owned).collect();
        f[nis] = "oops".into();
        lines[2] = f.join(",");
        lines.join("\n") + "\n"
    });
    let e = read_run_csv(&path).unwrap_err().to_string();
    assert!(e.contains("line 3") && e.contains("column nis"), "{e}");
}

#[test]
fn a_truncated_last_row_is_reported_and_the_rest_analysed() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_csv(&dir, 4);
    // A run killed mid-write: the last line stops after a few fields.
    rewrite(&path, |t| {
        let cut = t.trim_end().rfind('\n').unwrap() + 12;
        t[..cut].to_string()
    });
    let data = read_run_csv(&path).unwrap();
    assert_eq!(data.rows.len(), 3);
    assert_eq!(data.warnings.len(), 1);
    assert!(data.warnings[0].contains("line 5: truncated row"), "{}", data.warnings[0]);
}

#[test]
fn a_short_row_in_the_middle_is_an_error_not_a_skip() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_csv(&dir, 4);
    rewrite(&path, |t| {
        let mut lines: Vec<String> = t.lines().map(str::to_owned).collect();
        lines[2].truncate(10);
        lines.join("\n") + "\n"
    });
    let e = read_run_csv(&path).unwrap_err().to_string();
    assert!(e.contains("line 3"), "{e}");
}

#[test]
fn the_writer_never_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_csv(&dir, 1);
    assert!(RunWriter::create(&path).is_err());
    assert_eq!(read_run_csv(&path).unwrap().rows.len(), 1);
}
