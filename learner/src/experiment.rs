//! `learner experiment plan|stages`: the chapter-6 protocol's decisions (scripts/experiment.sh
//! checks the arguments, launches what the plan says and schedules the jobs).
//!
//! - `plan`: the mode, per domain its kind, the prior's components K, the expert source and the
//!   seed count; per arm its method, the flags of its runs and of its prior's training and the
//!   prior file stem it takes; the prior stems to train and every (domain, arm, seed) run. As
//!   JSON (`--json`) or as tab-separated lines for the script (one record a line, `-` for none).
//! - `stages`: the stages' wall times (`NAME=SECONDS`) as `stages.json`, for BENCHMARKS.md
//!   (scripts/bench.sh --experiment, learner/src/report/tables.rs `stages`).

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use common::domain::{Domain, Kind};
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

impl Arm {
    fn by_name(name: &str) -> Result<Arm> {
        ARMS.iter()
            .copied()
            .find(|a| a.name == name)
            .with_context(|| {
                let all: Vec<_> = ARMS.iter().map(|a| a.name).collect();
                format!("--arms: unknown arm '{name}' ({})", all.join(" "))
            })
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
    /// Domain-major, then arm, then seed: the order the runs are launched in.
    pub runs: Vec<RunPlan>,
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
            (name, Domain::from_arg(path).context("--domains")?.kind)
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
    let mode = match (a.solo, a.free, a.actors) {
        (true, true, _) => bail!("--solo and --async are two different modes: give one"),
        (_, false, Some(_)) => bail!("--actors N needs --async"),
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
        bail!("--arms needs at least one arm");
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
    Ok(Plan {
        mode,
        actors: a.actors.unwrap_or(1),
        episodes: a.episodes,
        domains,
        sources,
        arms,
        stems,
        runs,
    })
}

/// The script's lines: `domain|source NAME ARG KIND K SOURCE SEEDS`, `arm NAME METHOD
/// RUN_FLAGS TRAIN_FLAGS`, `stem STEM`, `run DOMAIN ARM SEED STEM`, tab-separated, flags
/// space-separated (`-` for none: bash's `read` joins empty tab fields).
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
    for r in &p.runs {
        out += &format!("run\t{}\t{}\t{}\t{}\n", r.domain, r.arm, r.seed, r.prior);
    }
    out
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
