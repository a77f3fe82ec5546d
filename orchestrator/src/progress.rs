//! A sweep's bookkeeping: which stations are done, every attempt at a station with the
//! estimates the supervisor received for it, the next frame number, and the estimator's
//! restart point. Kept in `progress.json` in the run directory at every station's start and
//! end, so a supervisor that dies leaves what `run --resume` needs; and checked against
//! run.csv at the end, so no row is lost or written twice without the run saying so.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use testbed_estimator::record::RunRow;
use testbed_ipc_types::PoseEstimate;
use testbed_pipeline::checkpoint::Checkpoint;

pub const FILE: &str = "progress.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Being measured (in the file: the supervisor that wrote it died during the attempt).
    InProgress,
    Complete,
    /// Given up for a redo, and why (a daemon died and was restarted).
    Abandoned(String),
    /// Its supervisor died during it: the rows the logger wrote are kept, their count
    /// unverified (what the supervisor had received died with it).
    Interrupted,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    pub station: u32,
    pub attempt: u32,
    /// Estimates the supervisor received for it.
    pub estimates: u64,
    pub outcome: Outcome,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Progress {
    /// The run's clock origin (CLOCK_MONOTONIC ns): run.csv's `t_s` counts from it.
    pub t0_ns: u64,
    /// The number the next requested frame gets.
    pub next_seq: u64,
    pub attempts: Vec<Attempt>,
    /// The last estimate received when this was written: where a restarted or resumed
    /// estimator goes on from.
    pub checkpoint: Option<Checkpoint>,
    /// Daemon restarts so far (bounded by `run.max_restarts`).
    pub restarts: u32,
    /// Why the attempts marked `Interrupted` were: the failure the last invocation recorded,
    /// or none (its supervisor died).
    #[serde(default)]
    pub interrupted_by: Option<String>,
    /// This invocation's copy of every estimate of an attempt not yet complete: what a logger
    /// that dies takes with it is written from here (`rows_missing`).
    #[serde(skip)]
    kept: BTreeMap<(u32, u32), Vec<PoseEstimate>>,
}

impl Progress {
    pub fn new(t0_ns: u64) -> Self {
        Progress { t0_ns, ..Progress::default() }
    }

    pub fn is_done(&self, station: u32) -> bool {
        self.attempts.iter().any(|a| a.station == station && a.outcome == Outcome::Complete)
    }

    /// Begin the next attempt at `station` (1 for the first) and return its number.
    pub fn begin(&mut self, station: u32) -> u32 {
        let attempt = 1 + self
            .attempts
            .iter()
            .filter(|a| a.station == station)
            .map(|a| a.attempt)
            .max()
            .unwrap_or(0);
        self.attempts.push(Attempt {
            station,
            attempt,
            estimates: 0,
            outcome: Outcome::InProgress,
        });
        attempt
    }

    /// Frame numbers for `frames` frames, from the next unused one.
    pub fn take_seqs(&mut self, frames: u32) -> u64 {
        let first = self.next_seq;
        self.next_seq += frames as u64;
        first
    }

    /// Count an estimate under its station and attempt, and keep it as the restart point.
    /// One outside any attempt (a tool's frame on a live pipeline) is kept as neither.
    pub fn receive(&mut self, e: &PoseEstimate) {
        let h = &e.header;
        if let Some(a) =
            self.attempts.iter_mut().find(|a| a.station == h.station && a.attempt == h.attempt)
        {
            a.estimates += 1;
            self.checkpoint = Some(Checkpoint::of(e));
            if a.outcome != Outcome::Complete {
                self.kept.entry((h.station, h.attempt)).or_default().push(*e);
            }
        }
    }

    /// The estimates this invocation received whose rows are not among `rows` (a logger that
    /// died with them), in the order received.
    pub fn rows_missing(&self, rows: &[RunRow]) -> Vec<PoseEstimate> {
        let written: std::collections::BTreeSet<u64> = rows.iter().map(|r| r.frame_seq).collect();
        self.kept.values().flatten().filter(|e| !written.contains(&e.header.seq)).copied().collect()
    }

    /// The frame numbers of the estimates this invocation received for an attempt not yet
    /// complete.
    pub fn estimated_seqs(&self, station: u32, attempt: u32) -> std::collections::BTreeSet<u64> {
        self.kept.get(&(station, attempt)).into_iter().flatten().map(|e| e.header.seq).collect()
    }

    /// Estimates received so far for `station`'s `attempt`.
    pub fn received(&self, station: u32, attempt: u32) -> u64 {
        self.find(station, attempt).map_or(0, |a| a.estimates)
    }

    pub fn end(&mut self, station: u32, attempt: u32, outcome: Outcome) {
        if outcome == Outcome::Complete {
            // The logger wrote it as it came, and the end's check counts it.
            self.kept.remove(&(station, attempt));
        }
        if let Some(a) =
            self.attempts.iter_mut().find(|a| a.station == station && a.attempt == attempt)
        {
            a.outcome = outcome;
        }
    }

    fn find(&self, station: u32, attempt: u32) -> Option<&Attempt> {
        self.attempts.iter().find(|a| a.station == station && a.attempt == attempt)
    }

    /// Written whole or not at all.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let (path, tmp) = (dir.join(FILE), dir.join(format!("{FILE}.tmp")));
        std::fs::write(&tmp, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))
    }

    /// The progress of a run to resume, reconciled with what its run.csv holds: attempts its
    /// supervisor died in are `Interrupted`, the frame numbers and attempt numbers go on after
    /// every row in the file (even rows written after the file was last saved). Without a
    /// progress.json (a supervisor that died before its first station, or a file lost) the
    /// attempts come from the rows: one with all `frames` rows is complete, said in a note.
    pub fn for_resume(
        dir: &Path,
        rows: &[RunRow],
        frames: u32,
        now_ns: u64,
    ) -> Result<(Self, Vec<String>)> {
        let path = dir.join(FILE);
        let mut notes = Vec::new();
        let mut p = match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str::<Progress>(&text).with_context(|| {
                format!(
                    "{}: not a run's progress (empty, cut short or edited): the resume is \
                     refused and the run left as it was; delete the file to rebuild the \
                     progress from run.csv",
                    path.display()
                )
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let mut p = Progress::new(now_ns);
                let complete: Vec<(u32, u32)> = by_attempt(rows)
                    .into_iter()
                    .filter(|(_, n)| *n == frames as u64)
                    .map(|(k, _)| k)
                    .collect();
                for &(station, attempt) in &complete {
                    p.attempts.push(Attempt {
                        station,
                        attempt,
                        estimates: frames as u64,
                        outcome: Outcome::Complete,
                    });
                }
                if !rows.is_empty() {
                    notes.push(format!(
                        "{} was missing: the attempts were taken from run.csv ({} complete, \
                         with all {frames} rows; any other is redone)",
                        path.display(),
                        complete.len()
                    ));
                }
                p
            }
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        for a in &mut p.attempts {
            if a.outcome == Outcome::InProgress {
                a.outcome = Outcome::Interrupted;
            }
        }
        for (station, attempt) in by_attempt(rows).into_keys() {
            if p.find(station, attempt).is_none() {
                p.attempts.push(Attempt {
                    station,
                    attempt,
                    estimates: 0,
                    outcome: Outcome::Interrupted,
                });
            }
        }
        if let Some(last) = rows.iter().map(|r| r.frame_seq).max() {
            p.next_seq = p.next_seq.max(last + 1);
        }
        if p.t0_ns > now_ns {
            notes.push(
                "the machine restarted since the run began (its clock is behind the run's \
                 origin): t_s of the resumed rows counts from the resume"
                    .to_string(),
            );
            p.t0_ns = now_ns;
        }
        Ok((p, notes))
    }
}

fn by_attempt(rows: &[RunRow]) -> BTreeMap<(u32, u32), u64> {
    let mut n = BTreeMap::new();
    for r in rows {
        *n.entry((r.station, r.attempt)).or_insert(0) += 1;
    }
    n
}

/// Check run.csv's rows against what the supervisor received, attempt by attempt (after the
/// rows a dead logger took with it were written from `rows_missing`). A row written twice, or
/// any attempt with a row missing, fails the run; an attempt whose supervisor died is
/// reported (returned as a note for the manifest): what it received died with it.
pub fn check_rows(rows: &[RunRow], p: &Progress) -> Result<Vec<String>> {
    let mut seqs: Vec<u64> = rows.iter().map(|r| r.frame_seq).collect();
    seqs.sort_unstable();
    if let Some(w) = seqs.windows(2).find(|w| w[0] == w[1]) {
        bail!("run.csv has frame {} twice: a row was duplicated", w[0]);
    }
    let csv = by_attempt(rows);
    let mut notes = Vec::new();
    for a in &p.attempts {
        let written = csv.get(&(a.station, a.attempt)).copied().unwrap_or(0);
        let what = format!("station {} attempt {}", a.station, a.attempt);
        match &a.outcome {
            _ if written > a.estimates && a.outcome != Outcome::Interrupted => bail!(
                "{what}: run.csv has {written} rows but the supervisor received {} estimates",
                a.estimates
            ),
            Outcome::Complete | Outcome::InProgress if written < a.estimates => bail!(
                "{what}: run.csv has {written} rows but the supervisor received {} estimates: \
                 rows were lost",
                a.estimates
            ),
            Outcome::Abandoned(why) if written < a.estimates => bail!(
                "{what} ({why}): run.csv has {written} rows but the supervisor received {} \
                 estimates: rows were lost",
                a.estimates
            ),
            Outcome::Interrupted => notes.push(format!(
                "{what}: {}; its {written} rows in run.csv are kept (not verified) and the \
                 station was redone",
                p.interrupted_by
                    .as_deref()
                    .map_or("its supervisor died during it".to_string(), |w| {
                        format!("the run failed during it ({w})")
                    })
            )),
            _ => {}
        }
    }
    Ok(notes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seq: u64, station: u32, attempt: u32) -> RunRow {
        RunRow { frame_seq: seq, station, attempt, ..RunRow::default() }
    }

    fn estimate(station: u32, attempt: u32) -> PoseEstimate {
        numbered(0, station, attempt)
    }

    fn numbered(seq: u64, station: u32, attempt: u32) -> PoseEstimate {
        let mut e = PoseEstimate::default();
        e.header.seq = seq;
        e.header.station = station;
        e.header.attempt = attempt;
        e
    }

    #[test]
    fn attempts_count_their_own_estimates_and_a_redo_takes_the_next_number() {
        let mut p = Progress::new(0);
        assert_eq!(p.begin(0), 1);
        p.receive(&estimate(0, 1));
        p.receive(&estimate(0, 1));
        // A frame outside every attempt (a tool's) counts nowhere.
        p.receive(&estimate(0, 0));
        p.end(0, 1, Outcome::Abandoned("the detect daemon died".into()));
        assert_eq!(p.begin(0), 2);
        p.receive(&estimate(0, 2));
        p.end(0, 2, Outcome::Complete);
        assert_eq!((p.received(0, 1), p.received(0, 2)), (2, 1));
        assert!(p.is_done(0) && !p.is_done(1));
        assert_eq!((p.take_seqs(20), p.take_seqs(3), p.next_seq), (0, 20, 23));
    }

    #[test]
    fn rows_are_checked_attempt_by_attempt() {
        let mut p = Progress::new(0);
        p.begin(0);
        for seq in 0..3 {
            p.receive(&numbered(seq, 0, 1));
        }
        p.end(0, 1, Outcome::Abandoned("the logger daemon died".into()));
        p.begin(0);
        for seq in 5..7 {
            p.receive(&numbered(seq, 0, 2));
        }
        p.end(0, 2, Outcome::Complete);
        // The logger died with frame 2 of the abandoned attempt: its copy is kept, and until
        // it is written the check fails.
        let rows = vec![row(0, 0, 1), row(1, 0, 1), row(5, 0, 2), row(6, 0, 2)];
        let missing: Vec<u64> = p.rows_missing(&rows).iter().map(|e| e.header.seq).collect();
        assert_eq!(missing, [2]);
        let e = check_rows(&rows, &p).unwrap_err().to_string();
        assert!(e.contains("station 0 attempt 1") && e.contains("lost"), "{e}");
        let mut full = rows.clone();
        full.push(row(2, 0, 1));
        assert!(check_rows(&full, &p).unwrap().is_empty());
        assert!(p.rows_missing(&full).is_empty());
        // A row of the complete attempt missing fails the run.
        let e = check_rows(&full[1..], &p).unwrap_err().to_string();
        assert!(e.contains("station 0 attempt 1") && e.contains("lost"), "{e}");
        let e = check_rows(&[row(0, 0, 1), row(1, 0, 1), row(2, 0, 1), row(5, 0, 2)], &p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("station 0 attempt 2") && e.contains("lost"), "{e}");
        // So does a frame written twice.
        let twice = [row(0, 0, 1), row(5, 0, 2), row(5, 0, 2)];
        assert!(check_rows(&twice, &p).unwrap_err().to_string().contains("frame 5 twice"));
    }

    #[test]
    fn a_resume_goes_on_after_every_row_and_marks_the_attempt_its_supervisor_died_in() {
        let tmp = tempfile::tempdir().unwrap();
        let mut p = Progress::new(1_000);
        p.begin(0);
        p.end(0, 1, Outcome::Complete);
        p.begin(1);
        p.next_seq = 25;
        p.save(tmp.path()).unwrap();
        // Rows written after the save: station 1's first attempt went on to frame 31.
        let rows: Vec<RunRow> = (0..32).map(|s| row(s, (s >= 20) as u32, 1)).collect();
        let (r, notes) = Progress::for_resume(tmp.path(), &rows, 20, 5_000).unwrap();
        assert!(notes.is_empty());
        assert_eq!(r.next_seq, 32);
        assert!(r.is_done(0) && !r.is_done(1));
        assert_eq!(r.attempts[1].outcome, Outcome::Interrupted);
        let mut r = r;
        assert_eq!(r.begin(1), 2);
        // The machine rebooted: the clock is behind the run's origin.
        let (r, notes) = Progress::for_resume(tmp.path(), &rows, 20, 10).unwrap();
        assert_eq!((r.t0_ns, notes.len()), (10, 1));
        // No progress.json: everything from the rows, an attempt with all its rows complete
        // (station 0's 20), the other redone, and a note that says so.
        let empty = tempfile::tempdir().unwrap();
        let (r, notes) = Progress::for_resume(empty.path(), &rows, 20, 7).unwrap();
        assert_eq!((r.next_seq, r.attempts.len(), r.t0_ns), (32, 2, 7));
        assert!(r.is_done(0) && !r.is_done(1), "{:?}", r.attempts);
        assert!(notes[0].contains("1 complete"), "{notes:?}");
        // A progress.json that is not one is refused, naming it.
        for bad in ["", "{\"t0_ns\": 1", "[1, 2]"] {
            std::fs::write(tmp.path().join(FILE), bad).unwrap();
            let e = Progress::for_resume(tmp.path(), &rows, 20, 7).unwrap_err();
            assert!(format!("{e:#}").contains("not a run's progress"), "{e:#}");
        }
    }
}
