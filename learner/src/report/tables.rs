//! `learner report --tables FILE... [--check]`: the results tables of the README and docs/,
//! written from committed summaries so that no number in them is typed by hand.
//!
//! A Markdown file holds a table as a block between two markers:
//!
//! ```text
//! <!-- table:KIND PATH [PATH...] -->
//! (generated: replaced on every refresh)
//! <!-- /table -->
//! ```
//!
//! PATHs are relative to the Markdown file's folder, like its links. Kinds:
//! - `headline SUMMARY`: every domain's chapter-6 metrics of `cap` and `ddpg` and their
//!   difference with Welch's p (an experiment's `summary.json`);
//! - `arms SUMMARY [SUMMARY...]`: one row per (domain, arm): the safety and return metrics as
//!   ratios of and differences from `ddpg`, p against `ddpg`; later summaries add the arms the
//!   earlier ones lack (a second run of the same protocol with other arms);
//! - `compare COMPARE [COMPARE...]`: the jumpstart and policy lag of `learner report
//!   --compare`'s `compare.json` files, one row per (domain, method, file);
//! - `stages STAGES`: the wall time of each stage of an experiment (its `stages.json`);
//! - `experts EXPERTS`: each domain's expert data (an experiment's `experts.json`), one line
//!   per domain as `summary.md` names it;
//! - `safety MAP [MAP...]`: safety maps (`prior evaluate --safety-map`'s JSON) of one layout,
//!   the mean one-step unsafe probability of each prior over the cells of each (kind,
//!   distance), one column per file (named by its stem), then uniform's exact value.
//!
//! A `provenance.json` beside a summary (`date`, `commit`, `machine`, `command`) is cited
//! above its table. `--check` rewrites nothing and fails naming every table that differs.

use anyhow::{bail, Context, Result};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{arm_order, expert_line, fmt};

const OPEN: &str = "<!-- table:";
const CLOSE: &str = "<!-- /table -->";

/// The chapter-6 metrics of the headline table, with their row labels.
const HEADLINE: [(&str, &str); 10] = [
    ("jumpstart", "jumpstart (mean return, first 10 episodes)"),
    ("asymptotic", "asymptotic (mean return, last 20 episodes)"),
    ("total_safety", "safety count over training"),
    ("safety_first10", "safety count, first 10 episodes"),
    ("explore_safety_first10", "… of it in exploratory steps"),
    ("greedy_safety_first10", "… of it in greedy steps"),
    ("safety_first50", "safety count, first 50 episodes"),
    ("explore_safety_rate", "safety count per exploratory step"),
    ("time_to_threshold", "time to threshold (episodes)"),
    ("goal_frac_last20", "goal reached, last 20 episodes"),
];

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "cannot read {}: the table names a missing file",
            path.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))
}

fn p_text(w: &Value) -> String {
    match w["p_value"].as_f64() {
        None => "p n/a".into(),
        Some(p) if p < 0.001 => "p < 0.001".into(),
        Some(p) => format!("p = {p:.3}"),
    }
}

fn signed(v: f64) -> String {
    let s = fmt(v);
    if v > 0.0 && v.is_finite() {
        format!("+{s}")
    } else {
        s
    }
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// The provenance line of the summary at `path`, if a `provenance.json` lies beside it.
fn provenance(path: &Path) -> Result<Option<String>> {
    let p = path.with_file_name("provenance.json");
    if !p.is_file() {
        return Ok(None);
    }
    let v = read_json(&p)?;
    let field = |k: &str| -> Result<String> {
        v[k].as_str().map(str::to_string).with_context(|| {
            format!(
                "{} has no text field `{k}` (date, commit, machine, command)",
                p.display()
            )
        })
    };
    Ok(Some(format!(
        "`{}`: {}, commit {}, {}.",
        field("command")?,
        field("date")?,
        field("commit")?,
        field("machine")?
    )))
}

/// A domain's object of a summary, or an error naming what the table needs.
fn arm<'a>(summary: &'a Value, domain: &str, arm: &str, path: &Path) -> Result<&'a Value> {
    let v = &summary[domain][arm];
    if v.is_null() {
        bail!(
            "{} has no `{arm}` in domain {domain}: a table of this kind needs it (is it an experiment's summary.json?)",
            path.display()
        );
    }
    Ok(v)
}

/// The headline table of the summary at `path` (also `learner report --headline`).
pub(super) fn headline(path: &Path) -> Result<String> {
    let s = read_json(path)?;
    let Value::Object(domains) = &s else {
        bail!("{} is not an experiment's summary.json", path.display());
    };
    let mut md = String::new();
    if let Some(line) = provenance(path)? {
        writeln!(md, "{line}\n")?;
    }
    let n = arm(&s, domains.keys().next().map_or("", |d| d), "cap", path)?["jumpstart"]["n"]
        .as_u64()
        .unwrap_or(0);
    writeln!(
        md,
        "| domain | metric | DDPG-CAP | DDPG | CAP − DDPG (Welch) |\n|---|---|---|---|---|"
    )?;
    for domain in domains.keys() {
        let (cap, ddpg) = (
            arm(&s, domain, "cap", path)?,
            arm(&s, domain, "ddpg", path)?,
        );
        let test = arm(&s, domain, "cap_vs_ddpg", path)?;
        for (metric, label) in HEADLINE {
            let ms = |v: &Value| {
                format!(
                    "{} ± {}",
                    fmt(num(&v[metric]["mean"])),
                    fmt(num(&v[metric]["std"]))
                )
            };
            writeln!(
                md,
                "| {domain} | {label} | {} | {} | {} ({}) |",
                ms(cap),
                ms(ddpg),
                signed(num(&test[metric]["diff"])),
                p_text(&test[metric])
            )?;
        }
    }
    writeln!(
        md,
        "\nMean ± standard deviation over {n} seeds per method and domain; time to threshold: the first episode after which the goal was reached in 8 of the last 10 (a run that never gets there counts as episodes + 1)."
    )?;
    Ok(md)
}

/// `summaries` merged: the first's arms, then each later one's arms the earlier lack, with
/// their tests against the baselines.
fn merged(paths: &[PathBuf]) -> Result<serde_json::Map<String, Value>> {
    let mut out = serde_json::Map::new();
    for p in paths {
        let Value::Object(domains) = read_json(p)? else {
            bail!("{} is not an experiment's summary.json", p.display());
        };
        for (domain, arms) in domains {
            let Value::Object(arms) = arms else {
                bail!("{} domain {domain} is not an object of arms", p.display());
            };
            let into = out
                .entry(domain)
                .or_insert_with(|| Value::Object(Default::default()))
                .as_object_mut()
                .expect("inserted as an object");
            for (k, v) in arms {
                into.entry(k).or_insert(v);
            }
        }
    }
    Ok(out)
}

fn arms(paths: &[PathBuf]) -> Result<String> {
    let s = merged(paths)?;
    let first = &paths[0];
    let mut md = String::new();
    if let Some(line) = provenance(first)? {
        writeln!(md, "{line}\n")?;
    }
    writeln!(
        md,
        "| domain | arm | explore_safety_rate (x DDPG) | safety_first10 (x DDPG) | jumpstart | asymptotic | goal, last 20 | paired: prior / uniform unsafe | gap closed: rate, first10 |\n|---|---|---|---|---|---|---|---|---|"
    )?;
    let value = Value::Object(s.clone());
    for (domain, d) in &s {
        let names: Vec<String> = d
            .as_object()
            .map(|m| m.keys().filter(|k| !k.contains("_vs_")).cloned().collect())
            .unwrap_or_default();
        let ddpg = arm(&value, domain, "ddpg", first)?;
        for a in arm_order(names.iter()) {
            let v = &d[a];
            let test = &d[format!("{a}_vs_ddpg")];
            let mean = |v: &Value, m: &str| num(&v[m]["mean"]);
            let p = |m: &str| {
                if a == "ddpg" {
                    String::new()
                } else {
                    format!(" ({})", p_text(&test[m]))
                }
            };
            let ratio = |m: &str| {
                format!(
                    "{} ({:.2}x){}",
                    fmt(mean(v, m)),
                    mean(v, m) / mean(ddpg, m),
                    p(m)
                )
            };
            // (cap − arm) / (cap − uniform-shield): 0 is the method's prior, 1 the shield
            let gap = |m: &str| -> String {
                match (d.get("cap"), d.get("uniform-shield")) {
                    (Some(cap), Some(shield)) => {
                        format!(
                            "{:.2}",
                            (mean(cap, m) - mean(v, m)) / (mean(cap, m) - mean(shield, m))
                        )
                    }
                    _ => "n/a".into(),
                }
            };
            writeln!(
                md,
                "| {domain} | {a} | {} | {} | {}{} | {}{} | {} | {} / {} | {}, {} |",
                ratio("explore_safety_rate"),
                ratio("safety_first10"),
                fmt(mean(v, "jumpstart")),
                p("jumpstart"),
                fmt(mean(v, "asymptotic")),
                p("asymptotic"),
                fmt(mean(v, "goal_frac_last20")),
                fmt(mean(v, "explore_unsafe_prior")),
                fmt(mean(v, "explore_unsafe_uniform")),
                gap("explore_safety_rate"),
                gap("safety_first10"),
            )?;
        }
    }
    let n = s
        .values()
        .next()
        .map_or(0, |d| d["ddpg"]["jumpstart"]["n"].as_u64().unwrap_or(0));
    writeln!(
        md,
        "\nMean over {n} seeds; `x DDPG` the ratio of means; p: Welch's t-test against `ddpg`; paired: the one-step unsafe probability of the prior's samples (for `ddpg` and the shields the method's prior, unshielded) and of uniform actions at the same exploratory states; gap closed: `(cap − arm) / (cap − uniform-shield)`, 0 the method's prior, 1 the shielded uniform explorer."
    )?;
    Ok(md)
}

fn compare(paths: &[PathBuf]) -> Result<String> {
    let mut md = String::from(
        "| file | domain | method | jumpstart: A / B (B − A, Welch) | policy lag p99 / max: B |\n|---|---|---|---|---|\n",
    );
    for p in paths {
        let Value::Object(domains) = read_json(p)? else {
            bail!(
                "{} is not a compare.json of `learner report --compare`",
                p.display()
            );
        };
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        for (domain, methods) in &domains {
            let Value::Object(methods) = methods else {
                bail!(
                    "{} domain {domain} is not an object of methods",
                    p.display()
                );
            };
            for (method, m) in methods {
                let j = &m["jumpstart"];
                if j.is_null() {
                    bail!("{} has no jumpstart for {domain}, {method}", p.display());
                }
                writeln!(
                    md,
                    "| {name} | {domain} | {method} | {} / {} ({}, {}) | {} / {} |",
                    fmt(num(&j["a"]["mean"])),
                    fmt(num(&j["b"]["mean"])),
                    signed(num(&j["b_minus_a"]["diff"])),
                    p_text(&j["b_minus_a"]),
                    fmt(num(&m["policy_lag_updates_p99"]["b"]["mean"])),
                    fmt(num(&m["policy_lag_updates_max"]["b"]["mean"])),
                )?;
            }
        }
    }
    writeln!(
        md,
        "\nMeans over seeds; lag in gradient updates between the policy that chose an action and the learner that stored it."
    )?;
    Ok(md)
}

fn stages(path: &Path) -> Result<String> {
    let v = read_json(path)?;
    let Value::Object(m) = &v else {
        bail!("{} is not an experiment's stages.json", path.display());
    };
    let mut md = String::from("| stage | wall time |\n|---|---|\n");
    // stages in the order they run: collections, trainings, runs, report; the total last
    let rank = |k: &str| {
        ["collect", "train", "runs", "report", "total"]
            .iter()
            .position(|p| k.starts_with(p))
            .unwrap_or(5)
    };
    let mut keys: Vec<&String> = m.keys().filter(|k| k.ends_with("_s")).collect();
    keys.sort_by_key(|k| (rank(k), k.as_str()));
    for k in keys {
        writeln!(
            md,
            "| {} | {:.0} s |",
            &k[..k.len() - 2],
            num(&m[k.as_str()])
        )?;
    }
    writeln!(
        md,
        "\n{:.0} runs, {:.0} at once; load when it ended: `{}`.",
        num(&m["runs"]),
        num(&m["parallel"]),
        m["uptime_after"].as_str().unwrap_or("?").trim()
    )?;
    Ok(md)
}

fn experts(path: &Path) -> Result<String> {
    let Value::Object(m) = read_json(path)? else {
        bail!("{} is not an experiment's experts.json", path.display());
    };
    let mut md = String::new();
    for (domain, facts) in &m {
        writeln!(md, "- {domain}: {}", expert_line(facts))?;
    }
    Ok(md)
}

/// The safety maps' cell groups (kind, distance, in the first map's order), each prior's
/// mean unsafe probability over them, and uniform's exact one.
fn safety(paths: &[PathBuf]) -> Result<String> {
    let maps = paths
        .iter()
        .map(|p| {
            read_json(p)?["cells"]
                .as_array()
                .cloned()
                .with_context(|| format!("{} is not a safety map (no `cells`)", p.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    let key = |c: &Value| {
        format!(
            "{} | {}",
            c["kind"].as_str().unwrap_or("?"),
            fmt(num(&c["d"]))
        )
    };
    let mut groups: Vec<String> = Vec::new();
    for c in &maps[0] {
        if !groups.contains(&key(c)) {
            groups.push(key(c));
        }
    }
    let mean = |cells: &[Value], g: &str, field: &str| {
        let v: Vec<f64> = cells
            .iter()
            .filter(|c| key(c) == g)
            .map(|c| num(&c[field]))
            .collect();
        (v.len(), v.iter().sum::<f64>() / v.len() as f64)
    };
    let stem = |p: &PathBuf| {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        name.trim_end_matches(".safety.json").to_string()
    };
    let mut md = format!(
        "| cells | d | n | {} | uniform (exact) |\n|---|---|---|{}---|\n",
        paths.iter().map(stem).collect::<Vec<_>>().join(" | "),
        "---|".repeat(paths.len())
    );
    for g in &groups {
        let (n, uniform) = mean(&maps[0], g, "uniform_exact");
        let priors: Vec<String> = maps
            .iter()
            .map(|m| format!("{:.3}", mean(m, g, "prior_unsafe").1))
            .collect();
        writeln!(md, "| {g} | {n} | {} | {uniform:.3} |", priors.join(" | "))?;
    }
    Ok(md)
}

/// The generated body of one marker `spec` (`KIND PATH...`) of a file in `dir`.
fn render(spec: &str, dir: &Path) -> Result<String> {
    let mut words = spec.split_whitespace();
    let kind = words.next().unwrap_or("");
    let paths: Vec<PathBuf> = words.map(|w| dir.join(w)).collect();
    if paths.is_empty() {
        bail!("`{spec}` names no file: write `<!-- table:KIND PATH... -->`");
    }
    match kind {
        "headline" if paths.len() == 1 => headline(&paths[0]),
        "headline" => bail!(
            "a headline table is of one summary, `{spec}` names {}",
            paths.len()
        ),
        "arms" => arms(&paths),
        "safety" => safety(&paths),
        "compare" => compare(&paths),
        "stages" if paths.len() == 1 => stages(&paths[0]),
        "experts" if paths.len() == 1 => experts(&paths[0]),
        "stages" | "experts" => bail!(
            "a {kind} table is of one file, `{spec}` names {}",
            paths.len()
        ),
        other => {
            bail!("unknown table kind `{other}` (headline, arms, compare, stages, experts, safety)")
        }
    }
}

/// `text` with every table block regenerated; the specs of the blocks that changed.
fn refresh(text: &str, dir: &Path, file: &Path) -> Result<(String, Vec<String>)> {
    let mut out = String::with_capacity(text.len());
    let mut changed = Vec::new();
    let mut lines = text.split_inclusive('\n').enumerate();
    while let Some((i, line)) = lines.next() {
        out.push_str(line);
        let Some(rest) = line.trim().strip_prefix(OPEN) else {
            continue;
        };
        let spec = rest.strip_suffix("-->").map(str::trim).with_context(|| {
            format!(
                "{} line {}: a table marker ends with `-->`",
                file.display(),
                i + 1
            )
        })?;
        let mut old = String::new();
        loop {
            let Some((_, l)) = lines.next() else {
                bail!(
                    "{} line {}: the table `{spec}` has no closing `{CLOSE}`",
                    file.display(),
                    i + 1
                );
            };
            if l.trim() == CLOSE {
                let new = render(spec, dir)
                    .with_context(|| format!("{} line {}", file.display(), i + 1))?;
                if new != old {
                    changed.push(format!("line {}: {spec}", i + 1));
                }
                out.push_str(&new);
                out.push_str(l);
                break;
            }
            old.push_str(l);
        }
    }
    Ok((out, changed))
}

/// Refreshes (or with `check`, compares) the tables of every file; in check mode fails
/// naming each table that differs from what its summaries give.
pub fn run(files: &[PathBuf], check: bool) -> Result<()> {
    let mut stale = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("cannot read {}", file.display()))?;
        let dir = file.parent().unwrap_or(Path::new("."));
        let (new, changed) = refresh(&text, dir, file)?;
        if !text.contains(OPEN) {
            bail!(
                "{} holds no table marker (`{OPEN}KIND PATH -->`)",
                file.display()
            );
        }
        if check {
            stale.extend(changed.iter().map(|c| format!("{} {c}", file.display())));
        } else if !changed.is_empty() {
            common::files::write_atomic(file, new.as_bytes())?;
            println!("{}: {} table(s) rewritten", file.display(), changed.len());
        }
    }
    if !stale.is_empty() {
        bail!(
            "tables differ from their summaries: {}; run `learner report --tables` on the file(s) to rewrite them",
            stale.join("; ")
        );
    }
    Ok(())
}
