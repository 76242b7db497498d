//! `learner bench --baseline A.tsv --candidate B.tsv`: two builds measured alternately on one
//! machine (`scripts/bench.sh --against REV`), judged figure by figure.
//!
//! Each file is scripts/bench.sh's records (`kind<TAB>command<TAB>json`), one record per kind
//! and round, rounds in order; the script runs the baseline's and the candidate's round of a
//! kind back to back, so the i-th records of a kind in both files are a pair measured under the
//! same load. Per guarded figure ([`super::compare::guarded`]) the per-round ratio
//! candidate/baseline is taken; the table shows its median and its interval, the lowest and the
//! highest round's ratio. A figure is worse *with confidence* when every round's ratio lies
//! beyond the tolerance on the bad side (the whole interval past the threshold): one slow round
//! that the machine's load caused does not fail the run, a build that is slower in every
//! alternating round does.

use super::report::{fmt, read_records, table, Record};
use anyhow::{bail, Result};
use common::bench::Better;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// The fewest rounds a verdict rests on.
pub const MIN_ROUNDS: usize = 3;

/// Per-round ratios put as every same-machine comparison of the benchmarks puts them: their
/// median with the lowest and the highest round's (`--baseline/--candidate`, and
/// BENCHMARKS.md's fleet and hog comparisons, learner/src/bench/report.rs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Spread {
    pub median: f64,
    pub lo: f64,
    pub hi: f64,
    pub rounds: usize,
}

impl Spread {
    pub fn of(ratios: &[f64]) -> Spread {
        let mut r = ratios.to_vec();
        Spread {
            lo: r.iter().copied().fold(f64::INFINITY, f64::min),
            hi: r.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            median: median(&mut r),
            rounds: r.len(),
        }
    }

    /// `median [lowest, highest]` with `digits` decimals.
    pub fn cell(&self, digits: usize) -> String {
        format!(
            "{:.d$} [{:.d$}, {:.d$}]",
            self.median,
            self.lo,
            self.hi,
            d = digits
        )
    }
}

/// One guarded figure over the rounds.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct AbRow {
    pub kind: String,
    pub figure: String,
    pub better: Better,
    pub baseline: Vec<f64>,
    pub candidate: Vec<f64>,
}

pub(super) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

impl AbRow {
    /// candidate/baseline of every round where both measured the figure.
    pub fn ratios(&self) -> Vec<f64> {
        self.baseline
            .iter()
            .zip(&self.candidate)
            .map(|(b, c)| c / b)
            .filter(|r| r.is_finite())
            .collect()
    }

    /// The spread of [`AbRow::ratios`].
    pub fn interval(&self) -> Spread {
        Spread::of(&self.ratios())
    }

    /// Worse with confidence: at least [`MIN_ROUNDS`] paired rounds, each past the tolerance
    /// on the figure's bad side.
    pub fn worse(&self, tolerance: f64) -> bool {
        let r = self.ratios();
        r.len() >= MIN_ROUNDS
            && r.iter().all(|&x| match self.better {
                Better::Higher => x < 1.0 - tolerance,
                Better::Lower => x > 1.0 / (1.0 - tolerance),
            })
    }
}

/// Per (kind, figure): its direction and its values, in round order.
type Rounds = BTreeMap<(String, String), (Better, Vec<f64>)>;

/// The guarded figures of `records`, per (kind, figure), in round order.
fn rounds(records: &[Record], what: &str) -> Result<Rounds> {
    let mut out = Rounds::new();
    for r in records {
        for (figure, v, better) in super::compare::guarded(&r.kind, &r.json, what)? {
            out.entry((r.kind.clone(), figure))
                .or_insert((better, Vec::new()))
                .1
                .push(v);
        }
    }
    Ok(out)
}

/// Pairs the rounds of both files; a kind measured a different number of times in the two
/// files is an error (the script pairs every baseline run with a candidate run).
pub(super) fn pair(baseline: &[Record], candidate: &[Record]) -> Result<Vec<AbRow>> {
    let a = rounds(baseline, "the baseline's records")?;
    let b = rounds(candidate, "the candidate's records")?;
    let mut rows = Vec::new();
    for ((kind, figure), (better, base)) in a {
        let Some((_, cand)) = b.get(&(kind.clone(), figure.clone())) else {
            bail!("the candidate's records lack {kind} {figure}, which the baseline measured");
        };
        if base.len() != cand.len() {
            bail!(
                "{kind} {figure}: {} baseline rounds but {} candidate rounds (every round runs both builds)",
                base.len(),
                cand.len()
            );
        }
        rows.push(AbRow {
            kind,
            figure,
            better,
            baseline: base,
            candidate: cand.clone(),
        });
    }
    Ok(rows)
}

/// The records of kind `candidate` against those of kind `baseline` of one run, paired round
/// by round as two builds are ([`pair`]): how BENCHMARKS.md compares two configurations
/// measured alternately (learner/src/bench/report.rs). None measured: no rows.
pub(super) fn versus(records: &[Record], baseline: &str, candidate: &str) -> Result<Vec<AbRow>> {
    let side = |kind: &str| -> Vec<Record> {
        records
            .iter()
            .filter(|r| r.kind == kind)
            .map(|r| Record {
                kind: format!("{candidate} / {baseline}"),
                command: r.command.clone(),
                json: r.json.clone(),
            })
            .collect()
    };
    let (a, b) = (side(baseline), side(candidate));
    if a.is_empty() || b.is_empty() {
        return Ok(Vec::new());
    }
    pair(&a, &b)
}

pub(super) fn render(rows: &[AbRow], tolerance: f64, loads: &[String]) -> String {
    let mut s = String::new();
    for l in loads {
        let _ = writeln!(s, "{l}");
    }
    let _ = writeln!(
        s,
        "a figure fails when every alternating round is more than {:.0}% worse\n",
        tolerance * 100.0
    );
    let cells = rows.iter().map(|r| {
        let verdict = if r.worse(tolerance) {
            "WORSE"
        } else if r.ratios().len() < MIN_ROUNDS {
            "too few rounds"
        } else {
            "ok"
        };
        vec![
            r.kind.clone(),
            r.figure.clone(),
            if r.better == Better::Higher {
                "higher"
            } else {
                "lower"
            }
            .to_string(),
            r.ratios().len().to_string(),
            fmt(median(&mut r.baseline.clone())),
            fmt(median(&mut r.candidate.clone())),
            r.interval().cell(3),
            verdict.to_string(),
        ]
    });
    table(
        &mut s,
        &[
            "kind",
            "figure",
            "better",
            "rounds",
            "baseline median",
            "candidate median",
            "candidate / baseline: median [lowest, highest round]",
            "verdict",
        ],
        cells,
    );
    s
}

fn load_lines(machine: &[(String, String)], who: &str) -> Vec<String> {
    machine
        .iter()
        .filter(|(k, _)| k.starts_with("load") || k == "cpu" || k == "commit")
        .map(|(k, v)| format!("{who} {k}: {v}"))
        .collect()
}

/// The command: prints the table and fails naming every figure worse with confidence, or
/// when no figure had [`MIN_ROUNDS`] rounds.
pub fn run(baseline: &Path, candidate: &Path, tolerance: f64) -> Result<()> {
    if !(0.0..1.0).contains(&tolerance) {
        bail!("--tolerance must be in [0, 1), got {tolerance}");
    }
    let (ma, a) = read_records(baseline)?;
    let (mb, b) = read_records(candidate)?;
    let rows = pair(&a, &b)?;
    let mut loads = load_lines(&ma, "baseline");
    loads.extend(load_lines(&mb, "candidate"));
    print!("{}", render(&rows, tolerance, &loads));
    if let Some(r) = rows.iter().find(|r| r.ratios().len() < MIN_ROUNDS) {
        bail!(
            "{} {}: {} paired round(s), a verdict needs at least {MIN_ROUNDS} (scripts/bench.sh --rounds)",
            r.kind,
            r.figure,
            r.ratios().len()
        );
    }
    let bad: Vec<String> = rows
        .iter()
        .filter(|r| r.worse(tolerance))
        .map(|r| format!("{} {} ({}x)", r.kind, r.figure, r.interval().cell(2)))
        .collect();
    if !bad.is_empty() {
        bail!(
            "{} figure(s) of the candidate ({}) worse than the baseline ({}) in every round by more than {:.0}%: {}",
            bad.len(),
            candidate.display(),
            baseline.display(),
            tolerance * 100.0,
            bad.join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn learner(v: f64) -> Record {
        Record {
            kind: "learner".into(),
            command: "learner bench".into(),
            json: json!({"updates_per_s": v, "updates_per_cpu_s": v}),
        }
    }

    fn row(better: Better, base: &[f64], cand: &[f64]) -> AbRow {
        AbRow {
            kind: "k".into(),
            figure: "f".into(),
            better,
            baseline: base.to_vec(),
            candidate: cand.to_vec(),
        }
    }

    #[test]
    fn a_build_slower_in_every_round_is_worse_and_noise_is_not() {
        // 1.5x slower every round, with the machine's load moving both builds
        let slow = row(Better::Higher, &[100.0, 80.0, 120.0], &[66.0, 54.0, 79.0]);
        assert!(slow.worse(0.15));
        // one bad round among three (a busy moment) does not fail
        let noisy = row(Better::Higher, &[100.0, 100.0, 100.0], &[60.0, 101.0, 97.0]);
        assert!(!noisy.worse(0.15));
        let sp = noisy.interval();
        assert_eq!((sp.median, sp.lo, sp.hi, sp.rounds), (0.97, 0.6, 1.01, 3));
        assert_eq!(sp.cell(2), "0.97 [0.60, 1.01]");
        // lower-is-better figures fail when larger
        assert!(row(Better::Lower, &[1.0; 3], &[1.3; 3]).worse(0.15));
        assert!(!row(Better::Lower, &[1.0; 3], &[0.5; 3]).worse(0.15));
        // faster is never worse
        assert!(!row(Better::Higher, &[1.0; 3], &[2.0; 3]).worse(0.15));
        // two rounds are not enough for a verdict
        assert!(!row(Better::Higher, &[1.0; 2], &[0.1; 2]).worse(0.15));
    }

    #[test]
    fn pairing_takes_the_rounds_in_order_and_refuses_unequal_counts() {
        let a = [learner(100.0), learner(200.0), learner(300.0)];
        let b = [learner(50.0), learner(100.0), learner(150.0)];
        let rows = pair(&a, &b).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].ratios(), vec![0.5, 0.5, 0.5]);
        assert!(rows.iter().all(|r| r.worse(0.15)));
        let e = pair(&a, &b[..2]).unwrap_err().to_string();
        assert!(
            e.contains("3 baseline rounds but 2 candidate rounds"),
            "{e}"
        );
        let e = pair(&a, &[]).unwrap_err().to_string();
        assert!(e.contains("the candidate's records lack learner"), "{e}");
    }
}
