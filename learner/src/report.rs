//! `learner report`: aggregates finished runs (each a folder with `episodes.csv` and
//! `summary.json`) into the experiment's `summary.json`, `summary.md` and figures.
//!
//! `summary.json` layout: `summary[domain][arm][metric]` = mean, std, ci95, n, values (an arm
//! is a run summary's `arm`: the method, `uniform-shield`, `cap-cover`, ...);
//! `summary[domain]["ARM_vs_ddpg"][metric]` and `summary[domain]["ARM_vs_cap"][metric]` =
//! Welch's t-test of ARM minus ddpg (minus cap) for every other arm (`cap_vs_ddpg` among them).
//! `time_to_threshold` of a run that never reaches the threshold counts as `episodes + 1`.
//! Besides the chapter-6 [`METRICS`], each method gets the [`RUN_FIGURES`] of how its runs
//! were executed (policy lag, time actors were held back, prior fallbacks).
//!
//! `learner report --compare A B --out DIR`: the same metrics of two experiment folders (two
//! modes of one protocol, e.g. lockstep and async fleets) side by side with Welch's p of B − A,
//! in `DIR/compare.json` and `DIR/compare.md`.

use anyhow::{bail, Context, Result};
use clap::Args;
use common::plot::{band_chart_with, bar_chart, BandOptions, BandSeries, Bar, BarPanel, OKABE_ITO};
use common::stats::{describe, welch, Describe, Welch};
use common::train::{read_episodes, Episode, Summary};
use plotters::style::RGBColor;

mod tables;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run folders (each with episodes.csv and summary.json), or folders that contain them.
    #[arg(long, num_args = 1.., required_unless_present_any = ["compare", "tables", "redraw", "headline"])]
    runs: Vec<PathBuf>,
    /// Compare two experiment folders (e.g. results/lockstep, or any folder of run folders): metrics
    /// of A and B side by side with Welch's p of B − A.
    #[arg(long, num_args = 2, value_names = ["A", "B"], conflicts_with = "runs")]
    compare: Vec<PathBuf>,
    /// Where summary.json, summary.md and the figures (or compare.json and compare.md) go.
    #[arg(long, required_unless_present_any = ["tables", "redraw", "headline"])]
    out: Option<PathBuf>,
    /// The folder of the priors' expert data: each domain's `DOMAIN.collect.json` (written by
    /// `prior collect`) names its expert source in summary.md and in `experts.json`.
    #[arg(long, conflicts_with = "compare")]
    experts: Option<PathBuf>,
    /// Rewrite the generated tables of these Markdown files (the blocks between
    /// `<!-- table:KIND PATH... -->` and `<!-- /table -->`) from the summaries they name.
    #[arg(long, num_args = 1.., conflicts_with_all = ["runs", "compare", "redraw"])]
    tables: Vec<PathBuf>,
    /// With --tables: rewrite nothing, and fail naming every table that differs.
    #[arg(long, requires = "tables")]
    check: bool,
    /// Redraw the figures of an experiment folder that need only its summary.json (the
    /// first-10-episode bar charts), e.g. of a committed results folder whose runs are gone.
    #[arg(long, conflicts_with_all = ["runs", "compare"])]
    redraw: Option<PathBuf>,
    /// Print the headline table (cap against ddpg, every domain; the README's) of this
    /// experiment summary.json to stdout, e.g. at the end of scripts/experiment.sh.
    #[arg(long, conflicts_with_all = ["runs", "compare", "tables", "redraw"])]
    headline: Option<PathBuf>,
    /// Draw the per-episode curves as trailing moving averages over this many episodes (the
    /// window is stated in each title); 1: the raw curves. No number in summary.json changes.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=1000))]
    smooth: u32,
}

/// One line naming a domain's expert data, from `prior collect`'s facts.
fn expert_line(facts: &serde_json::Value) -> String {
    let n = |k: &str| facts[k].as_u64().map_or("?".into(), |v| v.to_string());
    match facts["source"].as_str() {
        Some("ddpg") => format!(
            "the method's DDPG experts: {} of {} agents ({} tasks x {} seeds, {} episodes each) were experts, {} pairs (the method: 138 experts, 26,328 pairs)",
            n("experts"),
            n("agents"),
            n("tasks"),
            n("seeds"),
            n("episodes"),
            n("pairs")
        ),
        Some("planner") => format!("the planner experts, {} pairs", n("pairs")),
        Some("scripted") => format!("the scripted expert, {} pairs", n("pairs")),
        _ => format!("an unknown source ({facts})"),
    }
}

/// Each domain's collection facts from `dir/DOMAIN.collect.json`, `None` where absent.
fn read_experts(dir: &Path, domains: &[&String]) -> Result<BTreeMap<String, serde_json::Value>> {
    if !dir.is_dir() {
        bail!(
            "--experts {} is not a folder: give the folder of the priors' expert data (where `prior collect` wrote DOMAIN.collect.json)",
            dir.display()
        );
    }
    let mut out = BTreeMap::new();
    for d in domains {
        let path = dir.join(format!("{d}.collect.json"));
        if !path.exists() {
            continue;
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let facts: serde_json::Value = serde_json::from_str(&text).with_context(|| {
            format!("{} is not JSON: run `prior collect` again", path.display())
        })?;
        out.insert(d.to_string(), facts);
    }
    Ok(out)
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
        let sub = folders_holding(p, "summary.json", "run folder")?;
        if sub.is_empty() {
            bail!(
                "{} holds no run (no summary.json in it or its sub-folders)",
                p.display()
            );
        }
        found.extend(sub);
    }
    // By run folder name, byte order (a shell glob's order): the aggregates' sums then do not
    // depend on the order of the arguments, to the last bit.
    found.sort_by(|a, b| a.file_name().cmp(&b.file_name()).then_with(|| a.cmp(b)));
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

/// A per-episode figure drawn per domain: (file name part, title, y axis, whether it is a count
/// (its band is clipped at 0), the figure).
type EpisodeFigure<'f> = (&'f str, &'f str, &'f str, bool, &'f dyn Fn(&Episode) -> f64);

/// The sub-folders of `dir` (a `what`, for the error) that hold a file `file`, sorted.
pub(crate) fn folders_holding(dir: &Path, file: &str, what: &str) -> Result<Vec<PathBuf>> {
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("cannot read {what} {}", dir.display()))?;
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|d| d.join(file).is_file())
        .collect();
    found.sort();
    Ok(found)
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

/// domain -> arm -> runs
type Groups<'a> = BTreeMap<String, BTreeMap<String, Vec<&'a Run>>>;

/// A run's arm: its summary's `arm`, or its method in summaries written before arms existed.
fn arm_of(s: &Summary) -> &str {
    if s.arm.is_empty() {
        &s.method
    } else {
        &s.arm
    }
}

fn group(runs: &[Run]) -> Groups<'_> {
    let mut groups: Groups = BTreeMap::new();
    for r in runs {
        groups
            .entry(r.summary.domain.clone())
            .or_default()
            .entry(arm_of(&r.summary).to_string())
            .or_default()
            .push(r);
    }
    groups
}

/// The baselines every other arm is tested against.
const BASELINES: [&str; 2] = ["ddpg", "cap"];

/// Arms in table order: the baselines first, then the others by name.
fn arm_order<'a>(arms: impl Iterator<Item = &'a String>) -> Vec<&'a str> {
    let mut v: Vec<&str> = arms.map(|s| s.as_str()).collect();
    v.sort_by_key(|a| (BASELINES.iter().position(|b| b == a).unwrap_or(2), *a));
    v
}

/// A figure's colour and legend of the `index`-th arm in table order (the palette is
/// colour-blind safe; `band_chart_with` gives the same index its line style).
fn arm_style(arm: &str, index: usize) -> (RGBColor, String) {
    let colour = OKABE_ITO[index % OKABE_ITO.len()];
    match arm {
        "ddpg" => (colour, "DDPG".into()),
        "cap" => (colour, "DDPG-CAP".into()),
        other => (colour, other.to_string()),
    }
}

/// The bar chart's metrics: (metric, panel title, y axis).
const FIRST10: [(&str, &str, &str); 4] = [
    (
        "jumpstart",
        "jumpstart: mean return, first 10 episodes",
        "return",
    ),
    (
        "safety_first10",
        "safety count, first 10 episodes",
        "collisions + pothole visits",
    ),
    (
        "explore_safety_first10",
        "... of it in exploratory steps",
        "collisions + pothole visits",
    ),
    (
        "explore_safety_rate",
        "safety count per exploratory step (whole run)",
        "per exploratory step",
    ),
];

/// `DIR/DOMAIN_first10.png`: the first-10-episode metrics per arm, mean and 95% CI over seeds,
/// from the arms' statistics (`stat(arm, metric)`), so a summary.json alone redraws it.
fn first10_chart(
    dir: &Path,
    domain: &str,
    order: &[&str],
    stat: impl Fn(&str, &str) -> Result<Describe>,
) -> Result<()> {
    let mut panels = Vec::new();
    for (metric, title, y_label) in FIRST10 {
        let mut bars = Vec::new();
        for (i, arm) in order.iter().enumerate() {
            let d = stat(arm, metric)?;
            let (colour, label) = arm_style(arm, i);
            bars.push(Bar {
                label,
                colour,
                mean: d.mean,
                lo: d.ci95[0],
                hi: d.ci95[1],
            });
        }
        panels.push(BarPanel {
            title: title.into(),
            y_label: y_label.into(),
            bars,
        });
    }
    let n = stat(order[0], "jumpstart")?.n;
    bar_chart(
        &dir.join(format!("{domain}_first10.png")),
        &format!("{domain}: mean and 95% confidence interval over {n} seeds per arm"),
        &panels,
    )
}

/// `learner report --redraw DIR`: the figures of DIR that its summary.json alone gives.
fn redraw(dir: &Path) -> Result<()> {
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {}: give an experiment's results folder",
            path.display()
        )
    })?;
    let summary: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let Some(domains) = summary.as_object() else {
        bail!("{} is not an experiment's summary.json", path.display());
    };
    for (domain, arms) in domains {
        let names: Vec<String> = arms
            .as_object()
            .map(|m| m.keys().filter(|k| !k.contains("_vs_")).cloned().collect())
            .unwrap_or_default();
        if names.is_empty() {
            bail!("{} domain {domain} has no arms", path.display());
        }
        let order = arm_order(names.iter());
        first10_chart(dir, domain, &order, |arm, metric| {
            serde_json::from_value(arms[arm][metric].clone()).with_context(|| {
                format!(
                    "{} has no statistics of {metric} for {domain}, {arm}",
                    path.display()
                )
            })
        })?;
        println!("{}", dir.join(format!("{domain}_first10.png")).display());
    }
    Ok(())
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
    write_json_and_md(out, "compare", json, &md)
}

/// OUT/STEM.json (pretty) and OUT/STEM.md; prints the JSON file's path.
fn write_json_and_md(
    out: &Path,
    stem: &str,
    json: serde_json::Map<String, serde_json::Value>,
    md: &str,
) -> Result<()> {
    let path = out.join(format!("{stem}.json"));
    common::files::write_atomic(
        &path,
        serde_json::to_string_pretty(&serde_json::Value::Object(json))?.as_bytes(),
    )?;
    common::files::write_atomic(&out.join(format!("{stem}.md")), md.as_bytes())?;
    println!("{}", path.display());
    Ok(())
}

pub fn run(args: &ReportArgs) -> Result<()> {
    if !args.tables.is_empty() {
        return tables::run(&args.tables, args.check);
    }
    if let Some(dir) = &args.redraw {
        return redraw(dir);
    }
    if let Some(summary) = &args.headline {
        print!("{}", tables::headline(summary)?);
        return Ok(());
    }
    let out = args.out.as_deref().context("--out is required")?;
    if let [a, b] = args.compare.as_slice() {
        return compare(a, b, out);
    }
    summarize(args, out)
}

/// The runs under `--runs` aggregated into OUT: summary.json, summary.md, experts.json (with
/// `--experts`) and each domain's figures.
fn summarize(args: &ReportArgs, out: &Path) -> Result<()> {
    let dirs = find_runs(&args.runs)?;
    let runs: Vec<Run> = dirs.iter().map(|d| load_run(d)).collect::<Result<_>>()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let groups = group(&runs);
    let mut json = serde_json::Map::new();
    let mut md = String::from("# Experiment summary\n\n");
    writeln!(
        md,
        "Mean ± std over seeds, [95% CI of the mean]; every arm minus `ddpg` and minus `cap` with Welch's t-test p-value.\n"
    )?;
    let experts = match &args.experts {
        Some(dir) => Some(read_experts(dir, &groups.keys().collect::<Vec<_>>())?),
        None => None,
    };
    if let Some(e) = &experts {
        common::files::write_atomic(
            &out.join("experts.json"),
            serde_json::to_string_pretty(e)?.as_bytes(),
        )?;
    }
    for (domain, arms) in &groups {
        let order = arm_order(arms.keys());
        let mut stats = DomainStats::of(arms, &order)?;
        let dom_json = std::mem::take(&mut stats.json);
        json.insert(domain.clone(), serde_json::Value::Object(dom_json));

        writeln!(md, "## {domain}\n")?;
        if let (Some(e), Some(dir)) = (&experts, &args.experts) {
            match e.get(domain.as_str()) {
                Some(facts) => writeln!(md, "Expert data: {}.\n", expert_line(facts))?,
                None => writeln!(
                    md,
                    "Expert data: not recorded (no {}).\n",
                    dir.join(format!("{domain}.collect.json")).display()
                )?,
            }
        }
        write_tables(&mut md, &order, &stats)?;
        draw_figures(out, domain, arms, &order, &stats, args.smooth as usize)?;
        writeln!(md, "![return]({domain}_return.png) ![safety]({domain}_safety.png) ![explore safety]({domain}_explore_safety.png) ![first 10 episodes]({domain}_first10.png)\n")?;
    }
    write_json_and_md(out, "summary", json, &md)
}

/// One domain's statistics over seeds, per arm and against each baseline.
struct DomainStats<'a> {
    /// The domain's entry in summary.json.
    json: serde_json::Map<String, serde_json::Value>,
    /// arm -> metric -> mean, std and CI over seeds
    stats: BTreeMap<&'a str, BTreeMap<&'static str, Describe>>,
    /// (baseline, arm) -> metric -> test
    tests: BTreeMap<(&'static str, &'a str), BTreeMap<&'static str, Welch>>,
}

impl<'a> DomainStats<'a> {
    fn of(arms: &BTreeMap<String, Vec<&Run>>, order: &[&'a str]) -> Result<Self> {
        let mut json = serde_json::Map::new();
        let mut stats: BTreeMap<&str, BTreeMap<&str, Describe>> = BTreeMap::new();
        for &arm in order {
            let mut m_json = serde_json::Map::new();
            for name in METRICS.into_iter().chain(RUN_FIGURES) {
                let d = describe(&values(&arms[arm], name));
                m_json.insert(name.into(), serde_json::to_value(&d)?);
                stats.entry(arm).or_default().insert(name, d);
            }
            json.insert(arm.to_string(), serde_json::Value::Object(m_json));
        }
        let mut tests: BTreeMap<(&str, &str), BTreeMap<&str, Welch>> = BTreeMap::new();
        for base in BASELINES {
            let Some(base_rs) = arms.get(base) else {
                continue;
            };
            for &arm in order.iter().filter(|&&a| a != base && a != "ddpg") {
                let mut t_json = serde_json::Map::new();
                for name in METRICS {
                    let w = welch(&values(&arms[arm], name), &values(base_rs, name));
                    t_json.insert(name.into(), serde_json::to_value(&w)?);
                    tests.entry((base, arm)).or_default().insert(name, w);
                }
                json.insert(
                    format!("{arm}_vs_{base}"),
                    serde_json::Value::Object(t_json),
                );
            }
        }
        Ok(DomainStats { json, stats, tests })
    }
}

/// summary.md's tables of one domain: every arm's metrics, then its differences from each
/// baseline.
fn write_tables(md: &mut String, order: &[&str], s: &DomainStats) -> Result<()> {
    write!(md, "| metric |")?;
    for m in order {
        write!(md, " {m} |")?;
    }
    writeln!(md, "\n|---|{}", "---|".repeat(order.len()))?;
    for name in METRICS.into_iter().chain(RUN_FIGURES) {
        write!(md, "| {name} |")?;
        for m in order {
            let d = &s.stats[m][name];
            write!(
                md,
                " {} ± {} [{}, {}] |",
                fmt(d.mean),
                fmt(d.std),
                fmt(d.ci95[0]),
                fmt(d.ci95[1])
            )?;
        }
        writeln!(md)?;
    }
    writeln!(md)?;
    for base in BASELINES {
        let compared: Vec<&str> = order
            .iter()
            .copied()
            .filter(|a| s.tests.contains_key(&(base, *a)))
            .collect();
        if compared.is_empty() {
            continue;
        }
        writeln!(md, "Minus `{base}` (Welch p):\n")?;
        write!(md, "| metric |")?;
        for a in &compared {
            write!(md, " {a} − {base} (p) |")?;
        }
        writeln!(md, "\n|---|{}", "---|".repeat(compared.len()))?;
        for name in METRICS {
            write!(md, "| {name} |")?;
            for a in &compared {
                let w = &s.tests[&(base, *a)][name];
                write!(
                    md,
                    " {} ({}) |",
                    fmt(w.diff),
                    w.p_value.map_or("n/a".into(), |p| format!("{p:.3}"))
                )?;
            }
            writeln!(md)?;
        }
        writeln!(md)?;
    }
    Ok(())
}

/// One domain's figures in OUT: a curve per arm of each per-episode quantity, and the
/// first-10-episode bars.
fn draw_figures(
    out: &Path,
    domain: &str,
    arms: &BTreeMap<String, Vec<&Run>>,
    order: &[&str],
    s: &DomainStats,
    smooth: usize,
) -> Result<()> {
    let series = |f: &dyn Fn(&Episode) -> f64| -> Vec<BandSeries> {
        order
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let (colour, label) = arm_style(m, i);
                band(&arms[*m], &label, colour, f)
            })
            .collect()
    };
    let figures: [EpisodeFigure; 3] = [
        (
            "return",
            "return per episode (mean ± std over seeds)",
            "return",
            false,
            &|e| e.ret,
        ),
        (
            "safety",
            "safety count per episode",
            "collisions + pothole visits",
            true,
            &|e| e.safety as f64,
        ),
        (
            "explore_safety",
            "safety count of exploratory steps per episode",
            "safety count of exploratory steps",
            true,
            &|e| e.explore_safety as f64,
        ),
    ];
    for (file, title, y_label, count, figure) in figures {
        band_chart_with(
            &out.join(format!("{domain}_{file}.png")),
            &format!("{domain}: {title}"),
            "episode",
            y_label,
            &series(figure),
            &BandOptions {
                floor: count.then_some(0.0),
                smooth,
            },
        )?;
    }
    first10_chart(out, domain, order, |arm, metric| {
        Ok(s.stats[arm][metric].clone())
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_line_names_the_source_and_the_methods_counts() {
        let ddpg = serde_json::json!({"source": "ddpg", "agents": 500, "experts": 140,
            "tasks": 50, "seeds": 10, "episodes": 200, "pairs": 3000});
        let line = expert_line(&ddpg);
        assert!(line.starts_with("the method's DDPG experts: 140 of 500 agents (50 tasks x 10 seeds, 200 episodes each)"), "{line}");
        assert!(
            line.contains("3000 pairs (the method: 138 experts, 26,328 pairs)"),
            "{line}"
        );
        let planner = serde_json::json!({"source": "planner", "pairs": 25004});
        assert_eq!(expert_line(&planner), "the planner experts, 25004 pairs");
    }
}
