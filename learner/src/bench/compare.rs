//! `learner bench --compare BENCHMARKS.md --records NEW.tsv`: the committed figures against a
//! new run of every benchmark, figure by figure.
//!
//! The committed figures are read back typed: each record of the BENCHMARKS.json beside the
//! BENCHMARKS.md (or, in a file written before the records moved there, each `### kind`
//! section's `| key | value |` rows) is a JSON object, deserialised into that kind's figure struct
//! ([`common::bench::Figures`]), which names the figures that must not get worse and their
//! direction. The new run is scripts/bench.sh's records file (a kind measured more than once
//! counts with its best value per figure: a repeat is how a figure that only looked worse
//! because of a busy machine gets a second chance). A guarded figure more than `tolerance`
//! worse than the committed one fails the comparison; with `--rerun-file` the kinds holding such
//! figures are written there instead, for the script to repeat them before the final verdict.

#[cfg(test)]
use super::report::records_json;
use super::report::{fmt, read_records, table, Record};
use anyhow::{bail, Context, Result};
use common::bench::{
    ActorFigures, Better, Figures, FleetFigures, Guarded, LearnerFigures, PriorFigures,
};
use serde_json::{Map, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One `### kind` section of a BENCHMARKS.md.
#[derive(Debug)]
pub(super) struct Section {
    pub kind: String,
    pub json: Value,
}

/// A table cell back to JSON: numbers, booleans, null / n/a, else text.
fn cell(v: &str) -> Value {
    let v = v.trim();
    match v {
        "true" => Value::Bool(true),
        "false" => Value::Bool(false),
        "null" | "n/a" => Value::Null,
        _ => match v.parse::<f64>() {
            Ok(x) if x.is_finite() => serde_json::json!(x),
            _ => Value::String(v.to_string()),
        },
    }
}

/// The machine facts and the figure sections of a rendered BENCHMARKS.md.
pub(super) fn read_markdown(text: &str) -> (Vec<(String, String)>, Vec<Section>) {
    let mut machine = Vec::new();
    let mut sections: Vec<Section> = Vec::new();
    let mut in_machine = false;
    let mut in_code = false;
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with("```") {
            in_code = !in_code;
            continue;
        }
        if in_code {
            continue;
        }
        if let Some(kind) = t.strip_prefix("### ") {
            sections.push(Section {
                kind: kind.trim().to_string(),
                json: Value::Object(Map::new()),
            });
            in_machine = false;
            continue;
        }
        if t.starts_with("## ") {
            in_machine = false;
            continue;
        }
        if t == "| machine | |" {
            in_machine = true;
            continue;
        }
        let Some(inner) = t.strip_prefix('|').and_then(|r| r.strip_suffix('|')) else {
            continue;
        };
        let cols: Vec<&str> = inner.split('|').map(str::trim).collect();
        if cols.len() != 2 || cols[0].starts_with("---") || cols[0] == "key" {
            continue;
        }
        if in_machine {
            machine.push((cols[0].to_string(), cols[1].to_string()));
        } else if let Some(Section {
            json: Value::Object(map),
            ..
        }) = sections.last_mut()
        {
            // `*derived*` rows are recomputed from the figures, not read back
            if !cols[0].starts_with('*') {
                map.insert(cols[0].to_string(), cell(cols[1]));
            }
        }
    }
    (machine, sections)
}

fn typed<F: Figures>(kind: &str, json: &Value, what: &str) -> Result<Vec<Guarded>> {
    let f: F = serde_json::from_value(json.clone())
        .with_context(|| format!("{what}: the `{kind}` figures do not read back"))?;
    Ok(f.guarded())
}

/// The guarded figures of one kind's JSON (none for kinds without guarded figures).
pub(super) fn guarded(kind: &str, json: &Value, what: &str) -> Result<Vec<Guarded>> {
    match kind {
        "learner" => typed::<LearnerFigures>(kind, json, what),
        "prior" => typed::<PriorFigures>(kind, json, what),
        "actor" => typed::<ActorFigures>(kind, json, what),
        k if k.starts_with("fleet:") => typed::<FleetFigures>(kind, json, what),
        _ => Ok(Vec::new()),
    }
}

/// A kind committed once per round (the fleets bench.sh runs alternately) as one JSON: each
/// number the median of its rounds, the other values its first round's.
pub(super) fn merge_rounds(rounds: &[&Value]) -> Value {
    let mut json = rounds.first().map_or(Value::Null, |j| (*j).clone());
    if let Value::Object(map) = &mut json {
        for (k, v) in map.iter_mut() {
            let mut xs: Vec<f64> = rounds.iter().filter_map(|j| j.get(k)?.as_f64()).collect();
            if xs.len() == rounds.len() {
                *v = serde_json::json!(super::ab::median(&mut xs));
            }
        }
    }
    json
}

/// How one figure compares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Verdict {
    /// Not a guarded figure: shown only.
    Info,
    Ok,
    Better,
    /// More than the tolerance worse than the committed figure.
    Worse,
    /// Not in the committed file.
    New,
    /// Committed, but the new run did not measure it.
    Missing,
}

impl Verdict {
    fn label(self) -> &'static str {
        match self {
            Verdict::Info => "",
            Verdict::Ok => "ok",
            Verdict::Better => "better",
            Verdict::Worse => "WORSE",
            Verdict::New => "new",
            Verdict::Missing => "MISSING",
        }
    }
}

#[derive(Debug)]
pub(super) struct Row {
    pub kind: String,
    pub figure: String,
    pub old: f64,
    pub new: f64,
    pub verdict: Verdict,
}

/// `goodness` > 1 is better: new / old for higher-is-better, old / new for lower-is-better.
fn judge(old: f64, new: f64, better: Better, tolerance: f64) -> Verdict {
    if old.is_nan() {
        return if new.is_nan() {
            Verdict::Info
        } else {
            Verdict::New
        };
    }
    if new.is_nan() {
        return Verdict::Missing;
    }
    let goodness = match better {
        Better::Higher => new / old,
        Better::Lower => old / new,
    };
    if goodness < 1.0 - tolerance {
        Verdict::Worse
    } else if goodness > 1.0 + tolerance {
        Verdict::Better
    } else {
        Verdict::Ok
    }
}

/// Every figure of the committed sections against the new records.
pub(super) fn compare_figures(
    old: &[Section],
    new: &[Record],
    tolerance: f64,
    old_what: &str,
    new_what: &str,
) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let mut kinds: Vec<&str> = Vec::new();
    for sec in old {
        if !kinds.contains(&sec.kind.as_str()) {
            kinds.push(&sec.kind);
        }
    }
    for kind in kinds {
        // a kind committed once per round counts with its rounds' medians (as BENCHMARKS.md
        // shows them), its guarded figures each the median of the rounds' figures
        let rounds: Vec<&Value> = old
            .iter()
            .filter(|s| s.kind == kind)
            .map(|s| &s.json)
            .collect();
        let sec = Section {
            kind: kind.to_string(),
            json: merge_rounds(&rounds),
        };
        let mut old_guarded = guarded(kind, rounds[0], old_what)?;
        for (i, (_, v, _)) in old_guarded.iter_mut().enumerate() {
            let mut xs = Vec::new();
            for j in &rounds {
                xs.push(guarded(kind, j, old_what)?[i].1);
            }
            *v = super::ab::median(&mut xs);
        }
        let runs: Vec<&Record> = new.iter().filter(|r| r.kind == sec.kind).collect();
        // per guarded figure: the best of the new runs
        let mut best: BTreeMap<String, f64> = BTreeMap::new();
        for r in &runs {
            for (k, v, b) in guarded(&sec.kind, &r.json, new_what)? {
                let e = best.entry(k).or_insert(f64::NAN);
                if e.is_nan() {
                    *e = v;
                } else if !v.is_nan() {
                    *e = match b {
                        Better::Higher => e.max(v),
                        Better::Lower => e.min(v),
                    };
                }
            }
        }
        let mut seen = Vec::new();
        for (k, v, b) in &old_guarded {
            let n = best.get(k).copied().unwrap_or(f64::NAN);
            rows.push(Row {
                kind: sec.kind.clone(),
                figure: k.clone(),
                old: *v,
                new: n,
                verdict: judge(*v, n, *b, tolerance),
            });
            seen.push(k.clone());
        }
        // the other numbers, shown for reference (the last new run's)
        let num = |j: &Value, k: &str| j.get(k).and_then(Value::as_f64).unwrap_or(f64::NAN);
        let last = runs.last().map(|r| &r.json);
        let mut keys: Vec<String> = sec
            .json
            .as_object()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default();
        if let Some(Value::Object(m)) = last {
            for k in m.keys() {
                if !keys.contains(k) {
                    keys.push(k.clone());
                }
            }
        }
        for k in keys {
            if seen.contains(&k) {
                continue;
            }
            let (o, n) = (num(&sec.json, &k), last.map_or(f64::NAN, |j| num(j, &k)));
            if o.is_nan() && n.is_nan() {
                continue;
            }
            rows.push(Row {
                kind: sec.kind.clone(),
                figure: k,
                old: o,
                new: n,
                verdict: Verdict::Info,
            });
        }
    }
    Ok(rows)
}

pub(super) fn render(rows: &[Row], old_load: &str, new_load: &str, tolerance: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "committed load: {old_load}\nnew load:       {new_load}\nguarded figures fail when more than {:.0}% worse\n",
        tolerance * 100.0
    );
    let cells = rows.iter().map(|r| {
        let ratio = if r.old.is_nan() || r.new.is_nan() {
            "".to_string()
        } else {
            format!("{:.2}", r.new / r.old)
        };
        vec![
            r.kind.clone(),
            r.figure.clone(),
            fmt(r.old),
            fmt(r.new),
            ratio,
            r.verdict.label().to_string(),
        ]
    });
    table(
        &mut s,
        &[
            "kind",
            "figure",
            "committed",
            "new",
            "new / committed",
            "verdict",
        ],
        cells,
    );
    s
}

fn load_of(machine: &[(String, String)]) -> String {
    machine
        .iter()
        .find(|(k, _)| k.starts_with("load before"))
        .map_or_else(|| "unknown".to_string(), |(_, v)| v.clone())
}

/// The `cpu` fact of the `machine` lines of a records file (or a BENCHMARKS.json).
fn cpu_of_records(path: &Path) -> Result<Option<String>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if text.trim_start().starts_with('{') {
        return Ok(read_records(path)?
            .0
            .into_iter()
            .find(|(k, _)| k == "cpu")
            .map(|(_, v)| v));
    }
    Ok(text.lines().find_map(|l| {
        l.strip_prefix("machine\tcpu\t")
            .map(|v| v.trim().to_string())
    }))
}

/// Absolute figures do not compare across CPU models: an error when the committed file names
/// another CPU than the new records (a file that names none is compared, as before).
fn same_cpu(old_machine: &[(String, String)], records: &Path, committed: &Path) -> Result<()> {
    let old = old_machine.iter().find(|(k, _)| k == "cpu").map(|(_, v)| v);
    if let (Some(old), Some(new)) = (old, cpu_of_records(records)?) {
        if *old != new {
            bail!(
                "not judged: {} was measured on a {old}, this machine is a {new}; absolute figures do not compare across CPUs (run scripts/bench.sh --against REV, which measures both builds here, or write a new BENCHMARKS.md on this machine)",
                committed.display()
            );
        }
    }
    Ok(())
}

/// The command: prints the comparison table; with `rerun_file`, writes the kinds that hold a
/// worse figure there (empty when none) and succeeds; without, fails naming every figure that is
/// more than `tolerance` worse or was not measured.
pub fn run(
    committed: &Path,
    records: &Path,
    rerun_file: Option<&Path>,
    tolerance: f64,
    cpu_only: bool,
) -> Result<()> {
    if !(0.0..1.0).contains(&tolerance) {
        bail!("--tolerance must be in [0, 1), got {tolerance}");
    }
    // The committed figures: a BENCHMARKS.json, the one beside a BENCHMARKS.md, or the
    // `### kind` sections of a BENCHMARKS.md written before the records moved to JSON.
    let beside = committed.with_extension("json");
    let (old_machine, old) = if committed.extension().is_some_and(|e| e == "json")
        || beside.is_file()
    {
        let path = if beside.is_file() {
            beside.as_path()
        } else {
            committed
        };
        let (machine, records) = read_records(path)?;
        let sections = records
            .into_iter()
            .map(|r| Section {
                kind: r.kind,
                json: r.json,
            })
            .collect();
        (machine, sections)
    } else {
        let text = std::fs::read_to_string(committed)
            .with_context(|| format!("reading {}", committed.display()))?;
        let (machine, sections) = read_markdown(&text);
        if sections.is_empty() {
            bail!(
                "{} holds no figures: give a BENCHMARKS.md with its BENCHMARKS.json beside it (scripts/bench.sh writes both)",
                committed.display()
            );
        }
        (machine, sections)
    };
    same_cpu(&old_machine, records, committed)?;
    if cpu_only {
        return Ok(());
    }
    let (new_machine, new) = read_records(records)?;
    let rows = compare_figures(
        &old,
        &new,
        tolerance,
        &committed.display().to_string(),
        &records.display().to_string(),
    )?;
    print!(
        "{}",
        render(
            &rows,
            &load_of(&old_machine),
            &load_of(&new_machine),
            tolerance
        )
    );
    let bad: Vec<&Row> = rows
        .iter()
        .filter(|r| matches!(r.verdict, Verdict::Worse | Verdict::Missing))
        .collect();
    if let Some(path) = rerun_file {
        let mut kinds: Vec<&str> = bad.iter().map(|r| r.kind.as_str()).collect();
        kinds.dedup();
        let mut body = kinds.join("\n");
        if !body.is_empty() {
            body.push('\n');
        }
        std::fs::write(path, body).with_context(|| format!("writing {}", path.display()))?;
        return Ok(());
    }
    if !bad.is_empty() {
        let names: Vec<String> = bad
            .iter()
            .map(|r| {
                if r.verdict == Verdict::Missing {
                    format!("{} {} (not measured)", r.kind, r.figure)
                } else {
                    format!(
                        "{} {} ({:.2}x of {})",
                        r.kind,
                        r.figure,
                        r.new / r.old,
                        fmt(r.old)
                    )
                }
            })
            .collect();
        bail!(
            "{} figure(s) more than {:.0}% worse than {} (after repeats): {}",
            bad.len(),
            tolerance * 100.0,
            committed.display(),
            names.join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_kind_committed_once_per_round_counts_with_its_medians() {
        let sec = |kind: &str, wall: f64, transitions: f64, domain: &str| Section {
            kind: kind.into(),
            json: serde_json::json!({"wall_s": wall, "transitions": transitions, "updates": 1.0, "domain": domain}),
        };
        let old = vec![
            sec("fleet:1:train", 10.0, 100.0, "cross"),
            sec("fleet:1:train", 30.0, 300.0, "x"),
            sec("fleet:1:train", 20.0, 900.0, "y"),
        ];
        let merged = merge_rounds(&old.iter().map(|s| &s.json).collect::<Vec<_>>());
        assert_eq!(
            merged,
            serde_json::json!({"wall_s": 20.0, "transitions": 300.0, "updates": 1.0, "domain": "cross"})
        );
        // env steps/s of the rounds 10, 10 and 45: committed 10, one row per figure
        let new = [Record {
            kind: "fleet:1:train".into(),
            command: "c".into(),
            json: serde_json::json!({"wall_s": 1.0, "transitions": 10.0, "updates": 1.0}),
        }];
        let rows = compare_figures(&old, &new, 0.15, "old", "new").unwrap();
        let steps: Vec<&Row> = rows
            .iter()
            .filter(|r| r.figure == "env_steps_per_s")
            .collect();
        assert_eq!(steps.len(), 1);
        assert_eq!(
            (steps[0].old, steps[0].new, steps[0].verdict),
            (10.0, 10.0, Verdict::Ok)
        );
    }

    use super::*;

    const COMMITTED: &str = "# Benchmarks\n\n| machine | |\n|---|---|\n| nproc | 2 |\n| load before (uptime) | load average: 1.00 |\n\n## Every figure and its command\n\n### prior\n\n```sh\nprior bench --model m.bin\n```\n\n| key | value |\n|---|---|\n| batch | 64 |\n| inprocess_batched_samples_per_s | 700000 |\n| inprocess_sample_us_p50 | 2.00 |\n| ipc_batched_samples_per_s | 650000 |\n| ipc_roundtrip_us_p50 | 12.0 |\n| ipc_p50_meets_goal | true |\n\n### fleet:1:train\n\n```sh\nscripts/fleet.sh up x\n```\n\n| key | value |\n|---|---|\n| transitions | 1000 |\n| updates | 900 |\n| wall_s | 1.00 |\n| *env steps/s (transitions / wall_s)* | 1000 |\n";

    fn rec(kind: &str, json: Value) -> Record {
        Record {
            kind: kind.into(),
            command: "c".into(),
            json,
        }
    }

    fn prior(inproc: f64, rt: f64) -> Value {
        serde_json::json!({"batch": 64, "inprocess_batched_samples_per_s": inproc,
            "inprocess_sample_us_p50": 2.0, "ipc_batched_samples_per_s": 650000.0,
            "ipc_roundtrip_us_p50": rt, "b1_ipc_samples_per_s": 90000.0})
    }

    fn fleet(wall: f64) -> Value {
        serde_json::json!({"transitions": 1000, "updates": 900, "wall_s": wall, "domain": "cross"})
    }

    #[test]
    fn markdown_reads_back_typed() {
        let (machine, secs) = read_markdown(COMMITTED);
        assert_eq!(load_of(&machine), "load average: 1.00");
        assert_eq!(secs.len(), 2);
        assert_eq!(secs[0].kind, "prior");
        assert_eq!(secs[0].json["ipc_roundtrip_us_p50"], 12.0);
        assert_eq!(secs[0].json["ipc_p50_meets_goal"], true);
        assert!(secs[1]
            .json
            .get("*env steps/s (transitions / wall_s)*")
            .is_none());
        let g = guarded("fleet:1:train", &secs[1].json, "t").unwrap();
        assert_eq!(g[0].0, "env_steps_per_s");
        assert_eq!(g[0].1, 1000.0);
    }

    #[test]
    fn unchanged_figures_pass_and_a_slower_one_fails_by_name() {
        let (_, old) = read_markdown(COMMITTED);
        let same = [
            rec("prior", prior(700000.0, 12.0)),
            rec("fleet:1:train", fleet(1.0)),
        ];
        let rows = compare_figures(&old, &same, 0.15, "old", "new").unwrap();
        assert!(rows
            .iter()
            .all(|r| !matches!(r.verdict, Verdict::Worse | Verdict::Missing)));
        assert!(rows
            .iter()
            .any(|r| r.figure == "b1_ipc_samples_per_s" && r.verdict == Verdict::New));

        // in-process 20% slower, round trip 20% longer, the fleet 20% slower
        let slow = [
            rec("prior", prior(560000.0, 14.4)),
            rec("fleet:1:train", fleet(1.25)),
        ];
        let rows = compare_figures(&old, &slow, 0.15, "old", "new").unwrap();
        let worse: Vec<&str> = rows
            .iter()
            .filter(|r| r.verdict == Verdict::Worse)
            .map(|r| r.figure.as_str())
            .collect();
        assert_eq!(
            worse,
            [
                "inprocess_batched_samples_per_s",
                "ipc_roundtrip_us_p50",
                "env_steps_per_s"
            ]
        );
        // 10% is within the tolerance
        let near = [
            rec("prior", prior(630000.0, 13.2)),
            rec("fleet:1:train", fleet(1.1)),
        ];
        let rows = compare_figures(&old, &near, 0.15, "old", "new").unwrap();
        assert!(rows.iter().all(|r| r.verdict != Verdict::Worse));
        // a repeat that measures well again counts (the best of the runs)
        let repeated = [
            rec("prior", prior(560000.0, 14.4)),
            rec("prior", prior(690000.0, 12.1)),
            rec("fleet:1:train", fleet(1.0)),
        ];
        let rows = compare_figures(&old, &repeated, 0.15, "old", "new").unwrap();
        assert!(rows.iter().all(|r| r.verdict != Verdict::Worse));
        // a kind the new run did not measure
        let rows = compare_figures(&old, &same[..1], 0.15, "old", "new").unwrap();
        assert!(rows
            .iter()
            .any(|r| r.kind == "fleet:1:train" && r.verdict == Verdict::Missing));
    }

    #[test]
    fn figures_that_do_not_read_back_are_an_error_naming_the_file() {
        let (_, old) = read_markdown(COMMITTED);
        let broken = [rec("prior", serde_json::json!({"batch": 64}))];
        let e = format!(
            "{:#}",
            compare_figures(&old, &broken, 0.15, "old.md", "new.tsv").unwrap_err()
        );
        assert!(e.contains("new.tsv") && e.contains("prior"), "{e}");
    }

    #[test]
    fn figures_of_another_cpu_model_are_not_judged() {
        let dir = std::env::temp_dir().join(format!("mdnp-cpu-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let committed = dir.join("BENCHMARKS.json");
        let line = |cpu: &str| {
            format!("machine\tcpu\t{cpu}\nlearner\tlearner bench\t{{\"updates_per_s\": 100}}\n")
        };
        let old = dir.join("old.tsv");
        std::fs::write(&old, line("AMD EPYC 9R14")).unwrap();
        let (m, r) = read_records(&old).unwrap();
        std::fs::write(&committed, records_json(&m, &r).unwrap()).unwrap();
        let new = dir.join("new.tsv");
        std::fs::write(&new, line("Intel(R) Xeon(R) Processor")).unwrap();
        for cpu_only in [true, false] {
            let e = run(&committed, &new, None, 0.15, cpu_only)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("not judged") && e.contains("AMD EPYC 9R14"),
                "{e}"
            );
        }
        // the same CPU compares (and passes: the same figures)
        std::fs::write(&new, line("AMD EPYC 9R14")).unwrap();
        run(&committed, &new, None, 0.15, false).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
