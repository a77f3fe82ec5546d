//! Reading `run.csv` with errors a person can act on: which file, which line, which column.
//! A truncated last row (a run killed mid-write) is reported and skipped; the rest is analysed.

use std::path::Path;

use testbed_estimator::record::RunRow;

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{file}: cannot read: {err}")]
    Io { file: String, err: std::io::Error },
    #[error("{file}: empty file (no header)")]
    Empty { file: String },
    #[error("{file}: no data rows after the header")]
    NoRows { file: String },
    #[error("{file}: missing columns: {}", columns.join(", "))]
    MissingColumns { file: String, columns: Vec<String> },
    #[error("{file}: line {line}: {message}")]
    Row { file: String, line: u64, message: String },
}

#[derive(Debug, Clone, Default)]
pub struct RunData {
    pub rows: Vec<RunRow>,
    /// Problems that did not stop the analysis (a truncated last row).
    pub warnings: Vec<String>,
}

/// The rows of each station's last attempt, in file order: what a run with redone stations
/// (a daemon restarted, a resumed run) measured as it completed. Earlier attempts' rows stay
/// in run.csv for the record; the summary leaves them out.
pub fn final_attempts(rows: &[RunRow]) -> Vec<RunRow> {
    let mut last = std::collections::BTreeMap::new();
    for r in rows {
        let a = last.entry(r.station).or_insert(r.attempt);
        *a = (*a).max(r.attempt);
    }
    rows.iter().filter(|r| last.get(&r.station) == Some(&r.attempt)).cloned().collect()
}

/// The columns a `RunRow` needs, in order.
/// Columns added after run.csv files were first written: an older file lacks them, and reads
/// their defaults (`residual_rms_sigma` NaN, `attempt` 1).
const OPTIONAL: &[&str] = &["residual_rms_sigma", "attempt"];

pub fn columns() -> Vec<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    // A default row serializes to the header plus one record; keep the header.
    let _ = w.serialize(RunRow::default());
    let bytes = w.into_inner().unwrap_or_default();
    let text = String::from_utf8_lossy(&bytes);
    text.lines().next().unwrap_or("").split(',').map(str::to_owned).collect()
}

pub fn read_run_csv(path: &Path) -> Result<RunData, ReadError> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|err| ReadError::Io { file: file.clone(), err })?;
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Err(ReadError::Empty { file });
    }
    let mut r = csv::ReaderBuilder::new().flexible(true).from_reader(bytes.as_slice());
    let headers = r
        .headers()
        .map_err(|e| ReadError::Row { file: file.clone(), line: 1, message: e.to_string() })?
        .clone();
    let missing: Vec<String> = columns()
        .into_iter()
        .filter(|c| !OPTIONAL.contains(&c.as_str()) && !headers.iter().any(|h| h == c))
        .collect();
    if !missing.is_empty() {
        return Err(ReadError::MissingColumns { file, columns: missing });
    }
    let records: Vec<_> = r.records().collect();
    let mut data = RunData::default();
    let last = records.len().saturating_sub(1);
    for (k, rec) in records.into_iter().enumerate() {
        let line = k as u64 + 2;
        let rec =
            rec.map_err(|e| ReadError::Row { file: file.clone(), line, message: e.to_string() })?;
        if rec.len() < headers.len() && k == last {
            data.warnings.push(format!(
                "{file}: line {line}: truncated row ({} of {} fields), skipped",
                rec.len(),
                headers.len()
            ));
            continue;
        }
        let row: RunRow = rec.deserialize(Some(&headers)).map_err(|e| ReadError::Row {
            file: file.clone(),
            line,
            message: describe(&e, &headers),
        })?;
        data.rows.push(row);
    }
    if data.rows.is_empty() {
        return Err(ReadError::NoRows { file });
    }
    Ok(data)
}

/// A csv deserialize error with the column named instead of its index.
fn describe(e: &csv::Error, headers: &csv::StringRecord) -> String {
    if let csv::ErrorKind::Deserialize { err, .. } = e.kind() {
        if let Some(field) = err.field() {
            let name = headers.get(field as usize).unwrap_or("?");
            return format!("column {name}: {}", err.kind());
        }
        return err.kind().to_string();
    }
    e.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_csv_written_before_a_column_existed_reads_it_as_nan() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run.csv");
        let mut w = csv::Writer::from_path(&path).unwrap();
        w.serialize(RunRow { n_accepted: 10, nis_dof: 20, ..RunRow::default() }).unwrap();
        w.flush().unwrap();
        drop(w);
        // Remove the newer column from header and row alike.
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<Vec<&str>> = text.lines().map(|l| l.split(',').collect()).collect();
        let k = lines[0].iter().position(|h| *h == "residual_rms_sigma").unwrap();
        let old: Vec<String> = lines
            .iter()
            .map(|f| {
                f.iter()
                    .enumerate()
                    .filter(|(i, _)| *i != k)
                    .map(|(_, x)| *x)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect();
        std::fs::write(&path, old.join("\n") + "\n").unwrap();
        let data = read_run_csv(&path).unwrap();
        assert!(data.rows[0].residual_rms_sigma.is_nan() && data.rows[0].n_accepted == 10);
    }
}
