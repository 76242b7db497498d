//! `learner report`: aggregates finished runs (each a folder with `episodes.csv` and
//! `summary.json`) into the experiment's `summary.json`, `summary.md` and figures.
//!
//! `summary.json` layout: `summary[domain][method][metric]` = mean, std, ci95, n, values;
//! `summary[domain]["cap_vs_ddpg"][metric]` = Welch's t-test of cap minus ddpg.
//! `time_to_threshold` of a run that never reaches the threshold counts as `episodes + 1`.
//! Besides the chapter-6 [`METRICS`], each method gets the [`RUN_FIGURES`] of how its runs
//! were executed (policy lag, time actors were held back, prior fallbacks).
//!
//! `learner report --compare A B --out DIR`: the same metrics of two experiment folders (two
//! modes of one protocol, e.g. lockstep and async fleets) side by side with Welch's p of B − A,
//! in `DIR/compare.json` and `DIR/compare.md`.

use anyhow::{bail, Context, Result};
use clap::Args;
use common::plot::{band_chart, BandSeries};
use common::stats::{describe, welch, Describe, Welch};
use common::train::{read_episodes, Episode, Summary};
use plotters::style::RGBColor;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run folders (each with episodes.csv and summary.json), or folders that contain them.
    #[arg(long, num_args = 1.., required_unless_present = "compare")]
    runs: Vec<PathBuf>,
    /// Compare two experiment folders (e.g. results/lockstep, or any folder of run folders): metrics
    /// of A and B side by side with Welch's p of B − A.
    #[arg(long, num_args = 2, value_names = ["A", "B"], conflicts_with = "runs")]
    compare: Vec<PathBuf>,
    /// Where summary.json, summary.md and the figures (or compare.json and compare.md) go.
    #[arg(long)]
    out: PathBuf,
}

pub const METRICS: [&str; 14] = [
    "jumpstart",
    "asymptotic",
    "total_safety",
    "safety_first10",
    "explore_safety_first10",
    "greedy_safety_first10",
    "safety_first50",
    "explore_safety_first50",
    "greedy_safety_first50",
    "explore_safety_rate",
    "explore_unsafe_prior",
    "explore_unsafe_uniform",
    "time_to_threshold",
    "goal_frac_last20",
];

/// How a run was executed, tabulated beside the metrics (not a claim of the method).
pub const RUN_FIGURES: [&str; 5] = [
    "policy_lag_updates_p50",
    "policy_lag_updates_p99",
    "policy_lag_updates_max",
    "actor_held_s",
    "prior_fallbacks",
];

struct Run {
    summary: Summary,
    episodes: Vec<Episode>,
}

fn metric(s: &Summary, name: &str) -> f64 {
    match name {
        "jumpstart" => s.jumpstart,
        "asymptotic" => s.asymptotic,
        "total_safety" => s.total_safety as f64,
        "safety_first10" => s.safety_first10 as f64,
        "safety_first50" => s.safety_first50 as f64,
        "explore_safety_first10" => s.explore_safety_first10 as f64,
        "greedy_safety_first10" => s.greedy_safety_first10 as f64,
        "explore_safety_first50" => s.explore_safety_first50 as f64,
        "greedy_safety_first50" => s.greedy_safety_first50 as f64,
        "explore_safety_rate" => s.explore_safety_rate,
        "explore_unsafe_prior" => s.explore_unsafe_prior.unwrap_or(f64::NAN),
        "explore_unsafe_uniform" => s.explore_unsafe_uniform.unwrap_or(f64::NAN),
        "time_to_threshold" => s.time_to_threshold.unwrap_or(s.episodes + 1) as f64,
        "goal_frac_last20" => s.goal_frac_last20,
        "policy_lag_updates_p50" => s.policy_lag_updates_p50 as f64,
        "policy_lag_updates_p99" => s.policy_lag_updates_p99 as f64,
        "policy_lag_updates_max" => s.policy_lag_updates_max as f64,
        "actor_held_s" => s.actor_held_s,
        "prior_fallbacks" => s.prior_fallbacks as f64,
        _ => f64::NAN,
    }
}

fn find_runs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for p in paths {
        if p.join("summary.json").is_file() {
            found.push(p.clone());
            continue;
        }
        let entries = std::fs::read_dir(p)
            .with_context(|| format!("cannot read run folder {}", p.display()))?;
        let mut sub: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|d| d.join("summary.json").is_file())
            .collect();
        sub.sort();
        if sub.is_empty() {
            bail!(
                "{} holds no run (no summary.json in it or its sub-folders)",
                p.display()
            );
        }
        found.extend(sub);
    }
    Ok(found)
}

fn load_run(dir: &Path) -> Result<Run> {
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let summary: Summary = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a run summary", path.display()))?;
    if !summary.step_cost.is_none() {
        bail!(
            "{} ran with step cost {}: a report aggregates chapter-6 runs, whose environment steps cost nothing (step costs are for scripts/scaling.sh); rerun without step_cost",
            path.display(),
            summary.step_cost
        );
    }
    let episodes = read_episodes(&dir.join("episodes.csv"))?;
    Ok(Run { summary, episodes })
}

/// Per-episode mean and ±1 std band over seeds of one per-episode quantity.
fn band(
    runs: &[&Run],
    label: &str,
    colour: RGBColor,
    value: impl Fn(&Episode) -> f64,
) -> BandSeries {
    let len = runs.iter().map(|r| r.episodes.len()).min().unwrap_or(0);
    let (mut mean, mut lo, mut hi) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..len {
        let d = describe(
            &runs
                .iter()
                .map(|r| value(&r.episodes[i]))
                .collect::<Vec<_>>(),
        );
        mean.push(d.mean);
        lo.push(d.mean - d.std);
        hi.push(d.mean + d.std);
    }
    BandSeries {
        label: format!("{label} (n={})", runs.len()),
        colour,
        mean,
        lo,
        hi,
    }
}

/// domain -> method -> runs
type Groups<'a> = BTreeMap<String, BTreeMap<String, Vec<&'a Run>>>;

fn group(runs: &[Run]) -> Groups<'_> {
    let mut groups: Groups = BTreeMap::new();
    for r in runs {
        groups
            .entry(r.summary.domain.clone())
            .or_default()
            .entry(r.summary.method.clone())
            .or_default()
            .push(r);
    }
    groups
}

fn values(runs: &[&Run], name: &str) -> Vec<f64> {
    runs.iter().map(|r| metric(&r.summary, name)).collect()
}

/// Mode A against mode B: every metric and run figure of every (domain, method) both have.
fn compare(a_dir: &Path, b_dir: &Path, out: &Path) -> Result<()> {
    let load = |d: &Path| -> Result<Vec<Run>> {
        // An experiment folder keeps its runs in runs/ beside its own summary.json.
        let runs = if d.join("runs").is_dir() {
            d.join("runs")
        } else {
            d.to_path_buf()
        };
        find_runs(&[runs])?.iter().map(|r| load_run(r)).collect()
    };
    let (a_runs, b_runs) = (load(a_dir)?, load(b_dir)?);
    let (a, b) = (group(&a_runs), group(&b_runs));
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut json = serde_json::Map::new();
    let mut md = format!(
        "# {} (A) against {} (B)\n\nMean ± std over seeds; B − A with Welch's t-test p-value.\n\n",
        a_dir.display(),
        b_dir.display()
    );
    let mut compared = 0;
    for (domain, methods) in &a {
        for (method, a_rs) in methods {
            let Some(b_rs) = b.get(domain).and_then(|m| m.get(method)) else {
                continue;
            };
            compared += 1;
            writeln!(md, "## {domain}, {method}\n")?;
            writeln!(md, "| metric | A | B | B − A (p) |\n|---|---|---|---|")?;
            let mut m_json = serde_json::Map::new();
            for name in METRICS.iter().chain(RUN_FIGURES.iter()) {
                let (va, vb) = (values(a_rs, name), values(b_rs, name));
                let (da, db) = (describe(&va), describe(&vb));
                let w = welch(&vb, &va);
                writeln!(
                    md,
                    "| {name} | {} ± {} | {} ± {} | {} ({}) |",
                    fmt(da.mean),
                    fmt(da.std),
                    fmt(db.mean),
                    fmt(db.std),
                    fmt(w.diff),
                    w.p_value.map_or("n/a".into(), |p| format!("{p:.3}"))
                )?;
                m_json.insert(
                    (*name).into(),
                    serde_json::json!({ "a": da, "b": db, "b_minus_a": w }),
                );
            }
            writeln!(md)?;
            json.entry(domain.clone())
                .or_insert_with(|| serde_json::Value::Object(Default::default()))
                .as_object_mut()
                .expect("inserted as an object")
                .insert(method.clone(), serde_json::Value::Object(m_json));
        }
    }
    if compared == 0 {
        bail!(
            "{} and {} have no (domain, method) in common: compare two runs of the same protocol",
            a_dir.display(),
            b_dir.display()
        );
    }
    let path = out.join("compare.json");
    common::files::write_atomic(
        &path,
        serde_json::to_string_pretty(&serde_json::Value::Object(json))?.as_bytes(),
    )?;
    common::files::write_atomic(&out.join("compare.md"), md.as_bytes())?;
    println!("{}", path.display());
    Ok(())
}

pub fn run(args: &ReportArgs) -> Result<()> {
    if let [a, b] = args.compare.as_slice() {
        return compare(a, b, &args.out);
    }
    let dirs = find_runs(&args.runs)?;
    let runs: Vec<Run> = dirs.iter().map(|d| load_run(d)).collect::<Result<_>>()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let groups = group(&runs);
    let mut json = serde_json::Map::new();
    let mut md = String::from("# Experiment summary\n\n");
    writeln!(
        md,
        "Mean ± std over seeds, [95% CI of the mean]; `cap − ddpg` with Welch's t-test p-value.\n"
    )?;
    for (domain, methods) in &groups {
        let mut dom_json = serde_json::Map::new();
        let mut stats: BTreeMap<&str, BTreeMap<&str, Describe>> = BTreeMap::new();
        for (method, rs) in methods {
            let mut m_json = serde_json::Map::new();
            for name in METRICS.into_iter().chain(RUN_FIGURES) {
                let d = describe(&values(rs, name));
                m_json.insert(name.into(), serde_json::to_value(&d)?);
                stats.entry(method.as_str()).or_default().insert(name, d);
            }
            dom_json.insert(method.clone(), serde_json::Value::Object(m_json));
        }
        let mut tests: BTreeMap<&str, Welch> = BTreeMap::new();
        if let (Some(cap), Some(ddpg)) = (methods.get("cap"), methods.get("ddpg")) {
            let mut t_json = serde_json::Map::new();
            for name in METRICS {
                let w = welch(
                    &cap.iter()
                        .map(|r| metric(&r.summary, name))
                        .collect::<Vec<_>>(),
                    &ddpg
                        .iter()
                        .map(|r| metric(&r.summary, name))
                        .collect::<Vec<_>>(),
                );
                t_json.insert(name.into(), serde_json::to_value(&w)?);
                tests.insert(name, w);
            }
            dom_json.insert("cap_vs_ddpg".into(), serde_json::Value::Object(t_json));
        }
        json.insert(domain.clone(), serde_json::Value::Object(dom_json));

        // The table.
        writeln!(md, "## {domain}\n")?;
        let method_names: Vec<&str> = methods.keys().map(|s| s.as_str()).collect();
        write!(md, "| metric |")?;
        for m in &method_names {
            write!(md, " {m} |")?;
        }
        writeln!(md, " cap − ddpg (p) |")?;
        writeln!(md, "|---|{}---|", "---|".repeat(method_names.len()))?;
        for name in METRICS.into_iter().chain(RUN_FIGURES) {
            write!(md, "| {name} |")?;
            for m in &method_names {
                let d = &stats[m][name];
                write!(
                    md,
                    " {} ± {} [{}, {}] |",
                    fmt(d.mean),
                    fmt(d.std),
                    fmt(d.ci95[0]),
                    fmt(d.ci95[1])
                )?;
            }
            match tests.get(name) {
                Some(w) => writeln!(
                    md,
                    " {} ({}) |",
                    fmt(w.diff),
                    w.p_value.map_or("n/a".into(), |p| format!("{p:.3}"))
                )?,
                None => writeln!(md, " n/a |")?,
            }
        }
        writeln!(md)?;

        // The figures.
        let palette = |m: &str| {
            if m == "cap" {
                RGBColor(200, 60, 40)
            } else {
                RGBColor(40, 90, 200)
            }
        };
        let label = |m: &str| {
            if m == "cap" {
                "DDPG-CAP".to_string()
            } else {
                "DDPG".to_string()
            }
        };
        let series = |f: &dyn Fn(&Episode) -> f64| -> Vec<BandSeries> {
            methods
                .iter()
                .map(|(m, rs)| band(rs, &label(m), palette(m), f))
                .collect()
        };
        band_chart(
            &args.out.join(format!("{domain}_return.png")),
            &format!("{domain}: return per episode (mean ± std over seeds)"),
            "episode",
            "return",
            &series(&|e| e.ret),
        )?;
        band_chart(
            &args.out.join(format!("{domain}_safety.png")),
            &format!("{domain}: safety count per episode"),
            "episode",
            "collisions + pothole visits",
            &series(&|e| e.safety as f64),
        )?;
        band_chart(
            &args.out.join(format!("{domain}_explore_safety.png")),
            &format!("{domain}: safety count of exploratory steps per episode"),
            "episode",
            "safety count of exploratory steps",
            &series(&|e| e.explore_safety as f64),
        )?;
        writeln!(md, "![return]({domain}_return.png) ![safety]({domain}_safety.png) ![explore safety]({domain}_explore_safety.png)\n")?;
    }
    let summary_path = args.out.join("summary.json");
    common::files::write_atomic(
        &summary_path,
        serde_json::to_string_pretty(&serde_json::Value::Object(json))?.as_bytes(),
    )?;
    common::files::write_atomic(&args.out.join("summary.md"), md.as_bytes())?;
    println!("{}", summary_path.display());
    Ok(())
}

fn fmt(v: f64) -> String {
    if !v.is_finite() {
        "n/a".into()
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}
