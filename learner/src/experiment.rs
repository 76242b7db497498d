//! `learner experiment plan|stages`: the chapter-6 protocol's decisions (scripts/experiment.sh
//! executes the plan's steps, launches its runs and schedules them).
//!
//! - `plan`: checks the protocol's arguments (one line each); the mode, per domain its kind,
//!   the prior's components K, the expert source and the seed count; per arm its method, the
//!   flags of its runs and of its prior's training and the prior file stem it takes; the prior
//!   stems the runs take, the ordered steps that make every prior (commands and copies, with the
//!   stems each needs first) and every (domain, arm, seed) run. As JSON (`--json`) or as
//!   tab-separated lines for the script (one record a line, `-` for none).
//! - `stages`: the stages' wall times (`NAME=SECONDS`) as `stages.json`, for BENCHMARKS.md
//!   (scripts/bench.sh --experiment, learner/src/report/tables.rs `stages`).

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use common::domain::{Domain, Kind};
use common::step_cost::StepCost;
use serde::Serialize;
use std::path::Path;

#[derive(Args, Debug)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    command: ExperimentCommand,
}

#[derive(Subcommand, Debug)]
enum ExperimentCommand {
    /// The protocol's plan: domains, arms, priors and runs (scripts/experiment.sh's flags).
    Plan(PlanArgs),
    /// Write the stages' wall times as stages.json.
    Stages(StagesArgs),
}

#[derive(Args, Debug, Clone, Default)]
pub(crate) struct PlanArgs {
    /// Planner experts for pothole and 3 seeds (the newcomer's first run).
    #[arg(long)]
    quick: bool,
    /// Seeds of every domain (default: 3 with --quick, else 5 cross and 2 pothole).
    #[arg(long)]
    seeds: Option<u32>,
    /// Space-separated: cross, pothole or domain files (each named by its file name).
    #[arg(long, default_value = "cross pothole")]
    domains: String,
    /// Space-separated arms (see scripts/experiment.sh --help).
    #[arg(long, default_value = "ddpg cap")]
    arms: String,
    #[arg(long, default_value_t = 200)]
    episodes: u32,
    /// One process per run (`learner --solo`).
    #[arg(long)]
    solo: bool,
    /// Free-running fleets of --actors actors.
    #[arg(long = "async")]
    free: bool,
    #[arg(long)]
    actors: Option<u32>,
    /// Expert pairs per collection (`prior collect --pairs`; default: its own).
    #[arg(long)]
    pairs: Option<u32>,
    /// Training epochs per prior (`prior train --epochs`; default: its own).
    #[arg(long)]
    epochs: Option<u32>,
    /// The runs' and fleets' name prefix (checked here: iceoryx2's paths limit its length).
    #[arg(long, default_value = "exp")]
    tag: String,
    /// Take the trained priors in DIR (an absolute path) instead of collecting and training.
    #[arg(long, value_name = "DIR")]
    priors: Option<String>,
    /// With --priors: DIR is the experiment's own priors folder, read in place (no copies).
    #[arg(long, requires = "priors")]
    priors_in_place: bool,
    /// JSON instead of the script's lines.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct StagesArgs {
    #[arg(long)]
    total: u64,
    /// Runs launched.
    #[arg(long)]
    runs: u64,
    #[arg(long)]
    parallel: u64,
    /// `uptime`'s line after the run (the load it ran under).
    #[arg(long)]
    uptime: String,
    /// Where to write stages.json.
    #[arg(long)]
    out: std::path::PathBuf,
    /// Each stage's wall time, `NAME=SECONDS`.
    stage: Vec<String>,
}

/// What one arm does: its learner method, the flags of its runs, the prior it takes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub(crate) struct Arm {
    pub name: &'static str,
    pub method: &'static str,
    /// Flags added to its runs (after the fleet's `--`, or to `learner --solo`).
    pub run_flags: &'static [&'static str],
    /// Flags added to its prior's `prior train`.
    pub train_flags: &'static [&'static str],
    /// Its prior's file stem: the domain's name followed by this, or (`shared`) this alone,
    /// one prior for every domain. DDPG arms take the method's prior: their learner measures
    /// the paired exploration metric with it.
    pub stem: &'static str,
    pub shared: bool,
}

const fn arm(name: &'static str, method: &'static str, stem: &'static str) -> Arm {
    Arm {
        name,
        method,
        run_flags: &[],
        train_flags: &[],
        stem,
        shared: false,
    }
}

/// Every arm of the protocol (docs/design.md; scripts/experiment.sh --help says what each is).
pub(crate) const ARMS: &[Arm] = &[
    arm("ddpg", "ddpg", ""),
    arm("cap", "cap", ""),
    Arm {
        run_flags: &["--shield"],
        ..arm("uniform-shield", "ddpg", "")
    },
    Arm {
        run_flags: &["--shield"],
        ..arm("cap-shield", "cap", "")
    },
    arm("cap-cover", "cap", "-cover"),
    arm("cap-dagger", "cap", "-dagger"),
    Arm {
        run_flags: &["--prior-goal"],
        train_flags: &["--goal-conditioned"],
        ..arm("cap-goal", "cap", "-goal")
    },
    Arm {
        shared: true,
        ..arm("cap-portable", "cap", "portable")
    },
    Arm {
        shared: true,
        ..arm("cap-portable-dagger", "cap", "portable-dagger")
    },
    Arm {
        train_flags: &["--gate"],
        ..arm("cap-gated", "cap", "-gated")
    },
];

fn all_arms() -> String {
    let all: Vec<_> = ARMS.iter().map(|a| a.name).collect();
    all.join(" ")
}

impl Arm {
    fn by_name(name: &str) -> Result<Arm> {
        ARMS.iter()
            .copied()
            .find(|a| a.name == name)
            .with_context(|| format!("--arms: unknown arm '{name}' ({})", all_arms()))
    }
    pub fn prior_stem(&self, domain: &str) -> String {
        if self.shared {
            self.stem.to_string()
        } else {
            format!("{domain}{}", self.stem)
        }
    }
}

/// One domain of the plan (or a portable prior's source layout).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub(crate) struct DomainPlan {
    pub name: String,
    /// What `--domain` takes: the name, or the file's path as given.
    pub arg: String,
    pub kind: Kind,
    /// The prior's mixture components.
    pub components: u32,
    /// The expert of `prior collect --source`.
    pub source: &'static str,
    pub seeds: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub(crate) struct RunPlan {
    pub domain: String,
    pub arm: &'static str,
    pub seed: u32,
    pub prior: String,
}

#[derive(Debug, Serialize)]
pub(crate) struct Plan {
    /// `lockstep`, `solo` or `async-N`: the results folder's name.
    pub mode: String,
    pub actors: u32,
    pub episodes: u32,
    pub domains: Vec<DomainPlan>,
    /// The portable priors' source layouts (built-in pothole and cross), when an arm takes one.
    pub sources: Vec<DomainPlan>,
    pub arms: Vec<Arm>,
    /// The prior files (stems in DIR/priors) the runs take, in first-use order.
    pub stems: Vec<String>,
    /// What makes each prior (and each portable prior's safety map per domain), in the order
    /// the script executes them.
    pub priors: Vec<Make>,
    /// Domain-major, then arm, then seed: the order the runs are launched in.
    pub runs: Vec<RunPlan>,
}

/// Where the steps' paths point: the script puts its priors and figures folders in place of
/// these (they are temporary until the run completes).
pub(crate) const PRIORS: &str = "{priors}";
pub(crate) const FIGURES: &str = "{figures}";

/// The steps that make one stem's files in the priors folder, after the stems it `needs`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub(crate) struct Make {
    pub stem: String,
    pub needs: Vec<String>,
    pub steps: Vec<Step>,
}

/// One step: a binary of the workspace (`bin`) with its arguments, or a copy, or a line to show.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "do", rename_all = "kebab-case")]
pub(crate) enum Step {
    /// A timed stage (its name, its wall time in stages.json), its output shown.
    Stage {
        name: String,
        bin: &'static str,
        args: Vec<String>,
    },
    /// Its output dropped, or its last stdout line written to `last_line` (a file).
    Quiet {
        bin: &'static str,
        args: Vec<String>,
        last_line: Option<String>,
    },
    Copy {
        from: String,
        to: String,
    },
    Say {
        text: String,
    },
}

/// K per domain kind (also scripts/continual.sh's, through `components`).
pub(crate) fn components(kind: Kind) -> u32 {
    match kind {
        Kind::Cross => 2,
        Kind::Pothole => 4,
    }
}

/// The method's expert per kind: cross's scripted expert; pothole's DDPG experts, or with
/// --quick the planner (minutes less).
fn expert_source(kind: Kind, quick: bool) -> &'static str {
    match (kind, quick) {
        (Kind::Cross, _) => "scripted",
        (Kind::Pothole, true) => "planner",
        (Kind::Pothole, false) => "ddpg",
    }
}

fn domain_plan(entry: &str, a: &PlanArgs) -> Result<DomainPlan> {
    let (name, kind) = match entry {
        "cross" => (entry.to_string(), Kind::Cross),
        "pothole" => (entry.to_string(), Kind::Pothole),
        path => {
            if !Path::new(path).is_file() {
                bail!("--domains: unknown domain '{entry}' (cross, pothole or a domain file)");
            }
            let file = Path::new(path)
                .file_name()
                .unwrap_or_default()
                .to_string_lossy();
            let name = file.strip_suffix(".toml").unwrap_or(&file).to_string();
            let d = Domain::from_arg(path).context("--domains")?;
            if d.step_cost != StepCost::NONE {
                // (common/core/src/step_cost.rs)
                bail!("{path} sets step_cost: chapter-6 runs take environments whose steps cost nothing (the cost is for scripts/scaling.sh); remove the key");
            }
            (name, d.kind)
        }
    };
    let seeds = a.seeds.unwrap_or(match (a.quick, kind) {
        (true, _) => 3,
        (false, Kind::Cross) => 5,
        (false, Kind::Pothole) => 2,
    });
    Ok(DomainPlan {
        name,
        arg: entry.to_string(),
        kind,
        components: components(kind),
        source: expert_source(kind, a.quick),
        seeds,
    })
}

pub(crate) fn plan(a: &PlanArgs) -> Result<Plan> {
    let tag_ok = (1..=16).contains(&a.tag.len())
        && a.tag
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if !tag_ok {
        // The tag starts every fleet name, which iceoryx2's paths limit (docs/design.md).
        bail!(
            "--tag must be 1 to 16 characters of [A-Za-z0-9_-], not '{}'",
            a.tag
        );
    }
    let mode = match (a.solo, a.free, a.actors) {
        (true, true, _) => bail!("--solo and --async are two different modes: give one"),
        (true, false, Some(_)) => bail!("--actors N needs --async"),
        (false, false, Some(_)) => {
            bail!("--actors N needs --async (the default lockstep mode has one actor per fleet)")
        }
        (true, false, None) => "solo".to_string(),
        (false, true, n) => format!("async-{}", n.unwrap_or(1)),
        (false, false, None) => "lockstep".to_string(),
    };
    let mut arms: Vec<Arm> = Vec::new();
    for name in a.arms.split_whitespace() {
        let arm = Arm::by_name(name)?;
        if arms.contains(&arm) {
            bail!("--arms names '{name}' twice");
        }
        arms.push(arm);
    }
    if arms.is_empty() {
        bail!("--arms needs at least one arm ({})", all_arms());
    }
    let mut domains: Vec<DomainPlan> = Vec::new();
    for entry in a.domains.split_whitespace() {
        let d = domain_plan(entry, a)?;
        if domains.iter().any(|o| o.name == d.name) {
            bail!("--domains names '{}' twice (its runs and report would mix): rename the domain file", d.name);
        }
        domains.push(d);
    }
    if domains.is_empty() {
        bail!("--domains needs at least one domain (cross, pothole or a domain file)");
    }
    let (mut stems, mut runs) = (Vec::<String>::new(), Vec::new());
    for d in &domains {
        for arm in &arms {
            let prior = arm.prior_stem(&d.name);
            if !stems.contains(&prior) {
                stems.push(prior.clone());
            }
            for seed in 1..=d.seeds {
                let (domain, arm) = (d.name.clone(), arm.name);
                runs.push(RunPlan {
                    domain,
                    arm,
                    seed,
                    prior: prior.clone(),
                });
            }
        }
    }
    let sources = if arms.iter().any(|a| a.shared) {
        // pothole first: the order the sources are collected in
        let source = |kind: Kind| DomainPlan {
            name: format!("src-{}", kind.name()),
            arg: kind.name().to_string(),
            kind,
            components: components(kind),
            source: expert_source(kind, a.quick),
            seeds: 0,
        };
        vec![source(Kind::Pothole), source(Kind::Cross)]
    } else {
        Vec::new()
    };
    let priors = match &a.priors {
        Some(from) => taken(a, from, &domains, &runs)?,
        None => trained(a, &domains, &sources, &arms),
    };
    Ok(Plan {
        mode,
        actors: a.actors.unwrap_or(1),
        episodes: a.episodes,
        domains,
        sources,
        arms,
        stems,
        priors,
        runs,
    })
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

fn in_priors(file: &str) -> String {
    format!("{PRIORS}/{file}")
}

/// `prior collect` of `stem`.csv on `domain` from `source`, as a stage; `--pairs` when given.
fn collect(a: &PlanArgs, stem: &str, domain: &str, source: &[&str]) -> Step {
    let mut args = strings(&["collect", "--domain", domain, "--source"]);
    args.extend(strings(source));
    args.extend(["--out".into(), in_priors(&format!("{stem}.csv"))]);
    args.extend(strings(&["--seed", "1"]));
    if let Some(n) = a.pairs {
        args.extend(["--pairs".into(), n.to_string()]);
    }
    let name = format!("collect-{stem}");
    Step::Stage {
        name,
        bin: "prior",
        args,
    }
}

/// DAgger data `stem`-dagger.csv: `stem`'s expert data plus the states its prior's runs visit
/// (at most 50 episodes).
fn collect_dagger(a: &PlanArgs, stem: &str, domain: &str) -> Step {
    let (model, base) = (
        in_priors(&format!("{stem}.bin")),
        in_priors(&format!("{stem}.csv")),
    );
    let src = ["dagger", "--prior", &model, "--base", &base];
    let mut step = collect(a, &format!("{stem}-dagger"), domain, &src);
    if let Step::Stage { args, .. } = &mut step {
        args.extend(["--episodes".into(), a.episodes.min(50).to_string()]);
    }
    step
}

/// `prior train` of `stem`.bin on `stem`.csv, then its figures and its safety map.
fn train(a: &PlanArgs, stem: &str, domain: &str, k: u32, flags: &[&str]) -> Vec<Step> {
    let (csv, bin) = (
        in_priors(&format!("{stem}.csv")),
        in_priors(&format!("{stem}.bin")),
    );
    let mut args = strings(&["train", "--data", &csv, "--domain", domain]);
    args.extend([
        "--components".into(),
        k.to_string(),
        "--out".into(),
        bin.clone(),
    ]);
    args.extend(strings(&["--seed", "1"]));
    args.extend(strings(flags));
    if let Some(n) = a.epochs {
        args.extend(["--epochs".into(), n.to_string()]);
    }
    let name = format!("train-{stem}");
    let mut steps = vec![Step::Stage {
        name,
        bin: "prior",
        args,
    }];
    let figure = |what: &str| format!("{FIGURES}/{stem}_{what}.png");
    let plot = |what: &str, input: [&str; 2], file: &str| Step::Quiet {
        bin: "prior",
        args: strings(&["plot", "--what", what, input[0], input[1]])
            .into_iter()
            .chain(if what == "data" {
                strings(&["--domain", domain])
            } else {
                Vec::new()
            })
            .chain(["--out".into(), figure(file)])
            .collect(),
        last_line: None,
    };
    steps.push(plot("data", ["--data", &csv], "expert_data"));
    steps.push(plot("samples", ["--model", &bin], "prior_samples"));
    steps.push(plot("density", ["--model", &bin], "prior_density"));
    steps.push(plot("safety-map", ["--model", &bin], "prior_safety_map"));
    let evaluate = [
        "evaluate",
        "--model",
        &bin,
        "--safety-map",
        "--episodes",
        "0",
    ];
    steps.push(Step::Quiet {
        bin: "prior",
        args: strings(&evaluate),
        last_line: Some(in_priors(&format!("{stem}.safety.json"))),
    });
    let text = format!("[plot-{stem}] {FIGURES}/{stem}_*.png");
    steps.push(Step::Say { text });
    steps
}

/// Copies of `from`'s data and facts to `stem`'s (a prior trained on another's data).
fn copy_data(from: &str, stem: &str) -> Vec<Step> {
    let copy = |ext: &str| Step::Copy {
        from: in_priors(&format!("{from}.{ext}")),
        to: in_priors(&format!("{stem}.{ext}")),
    };
    vec![copy("csv"), copy("collect.json")]
}

fn has(arms: &[Arm], name: &str) -> bool {
    arms.iter().any(|a| a.name == name)
}

/// The steps that collect and train every prior: the portable priors' sources and the
/// portable priors first, then per domain the method's prior and each arm's; last each
/// portable prior's safety map on every domain.
fn trained(
    a: &PlanArgs,
    domains: &[DomainPlan],
    sources: &[DomainPlan],
    arms: &[Arm],
) -> Vec<Make> {
    let portable: Vec<&str> = ["portable", "portable-dagger"]
        .into_iter()
        .filter(|stem| has(arms, &format!("cap-{stem}")))
        .collect();
    let mut out = Vec::new();
    for src in sources {
        out.push(source_prior(a, src, arms));
    }
    for stem in &portable {
        out.push(portable_prior(a, stem, sources));
    }
    for d in domains {
        out.extend(domain_priors(a, d, arms));
    }
    for stem in &portable {
        for d in domains {
            out.push(portable_safety_map(stem, d));
        }
    }
    out
}

fn make(stem: &str, needs: &[&str], steps: Vec<Step>) -> Make {
    Make {
        stem: stem.to_string(),
        needs: strings(needs),
        steps,
    }
}

/// A portable prior's source: its expert data (and, for the DAgger variant, a prior trained
/// on it and the states it labels).
fn source_prior(a: &PlanArgs, src: &DomainPlan, arms: &[Arm]) -> Make {
    let mut steps = vec![collect(a, &src.name, &src.arg, &[src.source])];
    if has(arms, "cap-portable-dagger") {
        steps.extend(train(a, &src.name, &src.arg, src.components, &[]));
        steps.push(collect_dagger(a, &src.name, &src.arg));
    }
    make(&src.name, &[], steps)
}

/// A portable prior: trained once on every source's data, on perception features.
fn portable_prior(a: &PlanArgs, stem: &str, sources: &[DomainPlan]) -> Make {
    let suffix = stem.strip_prefix("portable").unwrap_or_default();
    // one --data list, the files' domains in the same order
    let data: Vec<String> = sources
        .iter()
        .map(|s| in_priors(&format!("{}{suffix}.csv", s.name)))
        .collect();
    let kinds: Vec<&str> = sources.iter().map(|s| s.kind.name()).collect();
    let mut args = strings(&["train", "--perception", "--data", &data.join(",")]);
    args.extend(["--data-domains".into(), kinds.join(",")]);
    let k = components(Kind::Pothole).to_string();
    args.extend(strings(&["--domain", "pothole", "--components", &k]));
    args.extend(["--out".into(), in_priors(&format!("{stem}.bin"))]);
    args.extend(strings(&["--seed", "1"]));
    if let Some(n) = a.epochs {
        args.extend(["--epochs".into(), n.to_string()]);
    }
    let name = format!("train-{stem}");
    let needs: Vec<&str> = sources.iter().map(|s| s.name.as_str()).collect();
    let bin = "prior";
    make(stem, &needs, vec![Step::Stage { name, bin, args }])
}

/// A domain's priors: the method's, then each arm's that has its own.
fn domain_priors(a: &PlanArgs, d: &DomainPlan, arms: &[Arm]) -> Vec<Make> {
    let flags = |arm: &str| {
        ARMS.iter()
            .find(|a| a.name == arm)
            .map_or(&[][..], |a| a.train_flags)
    };
    let (name, arg, k) = (d.name.as_str(), d.arg.as_str(), d.components);
    let stem = |arm: &str| {
        format!(
            "{name}{}",
            ARMS.iter().find(|a| a.name == arm).map_or("", |a| a.stem)
        )
    };
    let mut out = Vec::new();
    let mut steps = vec![collect(a, name, arg, &[d.source])];
    steps.extend(train(a, name, arg, k, &[]));
    out.push(make(name, &[], steps));
    if has(arms, "cap-cover") {
        let s = stem("cap-cover");
        let mut steps = vec![collect(a, &s, arg, &["cover"])];
        steps.extend(train(a, &s, arg, k, &[]));
        out.push(make(&s, &[], steps));
    }
    if has(arms, "cap-dagger") {
        let s = stem("cap-dagger");
        let mut steps = vec![collect_dagger(a, name, arg)];
        steps.extend(train(a, &s, arg, k, &[]));
        out.push(make(&s, &[name], steps));
    }
    if has(arms, "cap-goal") {
        // pothole: the method's expert data, whose pairs record their task's goal; cross:
        // the goal-labelled scripted expert.
        let s = stem("cap-goal");
        let (mut steps, needs) = if d.kind == Kind::Cross {
            (vec![collect(a, &s, arg, &["scripted-goal"])], vec![])
        } else {
            (copy_data(name, &s), vec![name])
        };
        steps.extend(train(a, &s, arg, k, flags("cap-goal")));
        out.push(make(&s, &needs, steps));
    }
    if has(arms, "cap-gated") {
        // the method's data and training (so the method's network), with the gate's data
        let s = stem("cap-gated");
        let mut steps = copy_data(name, &s);
        steps.extend(train(a, &s, arg, k, flags("cap-gated")));
        out.push(make(&s, &[name], steps));
    }
    out
}

/// A portable prior's safety map on one domain (NAME-STEM.safety.json, the figure beside the
/// domain's).
fn portable_safety_map(stem: &str, d: &DomainPlan) -> Make {
    let (name, arg) = (d.name.as_str(), d.arg.as_str());
    let (model, png) = (
        in_priors(&format!("{stem}.bin")),
        format!("{FIGURES}/{name}-{stem}_prior_safety_map.png"),
    );
    let map = ["--model", &model, "--domain", arg];
    let plot = [
        "plot",
        "--what",
        "safety-map",
        map[0],
        map[1],
        map[2],
        map[3],
        "--out",
        &png,
    ];
    let evaluate = [
        "evaluate",
        map[0],
        map[1],
        map[2],
        map[3],
        "--safety-map",
        "--episodes",
        "0",
    ];
    let steps = vec![
        Step::Quiet {
            bin: "prior",
            args: strings(&plot),
            last_line: None,
        },
        Step::Quiet {
            bin: "prior",
            args: strings(&evaluate),
            last_line: Some(in_priors(&format!("{name}-{stem}.safety.json"))),
        },
        Step::Say {
            text: format!("[plot-{name}-{stem}] {png}"),
        },
    ];
    make(&format!("{name}-{stem}"), &[stem], steps)
}

/// Trained priors taken from `from`: every stem the runs take must be there; copied into the
/// priors folder (with its data and, when recorded, where the data came from) unless read in
/// place. A stem belongs to the domain whose runs take it first.
fn taken(a: &PlanArgs, from: &str, domains: &[DomainPlan], runs: &[RunPlan]) -> Result<Vec<Make>> {
    let mut out: Vec<Make> = Vec::new();
    for d in domains {
        for r in runs.iter().filter(|r| r.domain == d.name) {
            let stem = &r.prior;
            if out.iter().any(|m| m.stem == *stem) {
                continue;
            }
            let bin = format!("{from}/{stem}.bin");
            if !Path::new(&bin).is_file() {
                bail!("--priors: no {bin}: train the priors first (drop --priors)");
            }
            let mut steps = Vec::new();
            let copy = |ext: &str| Step::Copy {
                from: format!("{from}/{stem}.{ext}"),
                to: format!("{PRIORS}/"),
            };
            if !a.priors_in_place {
                steps.push(copy("bin"));
                // (a portable prior's data are the sources' files, src-*.csv)
                if !stem.starts_with("portable") {
                    steps.push(copy("csv"));
                }
                // where the data came from (prior collect's facts), for the summary
                if Path::new(&format!("{from}/{stem}.collect.json")).is_file() {
                    steps.push(copy("collect.json"));
                }
            }
            let text = format!("[priors] {}: {bin}", d.name);
            steps.push(Step::Say { text });
            let (stem, needs) = (stem.clone(), Vec::new());
            out.push(Make { stem, needs, steps });
        }
    }
    Ok(out)
}

/// The script's lines: `domain|source NAME ARG KIND K SOURCE SEEDS`, `arm NAME METHOD
/// RUN_FLAGS TRAIN_FLAGS`, `stem STEM`, `make STEM NEEDS` followed by its steps
/// ([`step_line`]), `run DOMAIN ARM SEED STEM`, tab-separated, flags space-separated, needs
/// comma-separated (`-` for none: bash's `read` joins empty tab fields).
pub(crate) fn lines(p: &Plan) -> String {
    let flags = |f: &[&str]| {
        if f.is_empty() {
            "-".to_string()
        } else {
            f.join(" ")
        }
    };
    let mut out = format!("mode\t{}\n", p.mode);
    for (what, list) in [("domain", &p.domains), ("source", &p.sources)] {
        for d in list {
            let kind = d.kind.name();
            let (name, arg, k, src, n) = (&d.name, &d.arg, d.components, d.source, d.seeds);
            out += &format!("{what}\t{name}\t{arg}\t{kind}\t{k}\t{src}\t{n}\n");
        }
    }
    for a in &p.arms {
        let (run, train) = (flags(a.run_flags), flags(a.train_flags));
        out += &format!("arm\t{}\t{}\t{run}\t{train}\n", a.name, a.method);
    }
    for s in &p.stems {
        out += &format!("stem\t{s}\n");
    }
    for m in &p.priors {
        let needs = if m.needs.is_empty() {
            "-".to_string()
        } else {
            m.needs.join(",")
        };
        out += &format!("make\t{}\t{needs}\n", m.stem);
        for step in &m.steps {
            out += &step_line(step);
        }
    }
    for r in &p.runs {
        out += &format!("run\t{}\t{}\t{}\t{}\n", r.domain, r.arm, r.seed, r.prior);
    }
    out
}

/// A step as the script reads it: `stage NAME BIN ARGS...`, `quiet BIN ARGS...`, `last-line
/// FILE BIN ARGS...`, `copy FROM TO`, `say TEXT`, every field tab-separated.
fn step_line(step: &Step) -> String {
    let fields: Vec<&str> = match step {
        Step::Stage { name, bin, args } => [&["stage", name, bin][..], &as_strs(args)].concat(),
        Step::Quiet {
            bin,
            args,
            last_line: None,
        } => [&["quiet", bin][..], &as_strs(args)].concat(),
        Step::Quiet {
            bin,
            args,
            last_line: Some(file),
        } => [&["last-line", file, bin][..], &as_strs(args)].concat(),
        Step::Copy { from, to } => vec!["copy", from, to],
        Step::Say { text } => vec!["say", text],
    };
    fields.join("\t") + "\n"
}

fn as_strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn stages(a: &StagesArgs) -> Result<()> {
    let mut m = serde_json::Map::new();
    m.insert("total_s".into(), a.total.into());
    for s in &a.stage {
        let (name, secs) = s
            .split_once('=')
            .with_context(|| format!("stage '{s}': expected NAME=SECONDS"))?;
        let secs: u64 = secs
            .parse()
            .with_context(|| format!("stage '{s}': SECONDS is not a whole number"))?;
        m.insert(format!("{name}_s"), secs.into());
    }
    m.insert("runs".into(), a.runs.into());
    m.insert("parallel".into(), a.parallel.into());
    m.insert("uptime_after".into(), a.uptime.clone().into());
    let text = serde_json::Value::Object(m).to_string() + "\n";
    std::fs::write(&a.out, text).with_context(|| format!("cannot write {}", a.out.display()))
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    match &args.command {
        ExperimentCommand::Plan(a) => {
            let p = plan(a)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&p)?);
            } else {
                print!("{}", lines(&p));
            }
            Ok(())
        }
        ExperimentCommand::Stages(a) => stages(a),
    }
}

#[cfg(test)]
#[path = "experiment_tests.rs"]
mod tests;
