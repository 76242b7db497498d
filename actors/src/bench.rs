//! `actor bench`: environment steps per second of one actor's loop, without a learner: the
//! policy only (eps 0), and at eps 0.6 with the prior in-process (`PriorModel::sample_batch`)
//! or through a live `prior serve` over iceoryx2 (`PriorClient::request`, one batched request
//! per step as the actor sends it), each with `--envs` 1 and 64. The step loop is the actor's
//! (choose, one prior request for the exploratory copies, greedy actions, apply, batch the
//! wire transitions); only the experience publishing is left out. The prior server is the
//! `prior` binary beside this one, on a fleet of its own, stopped and purged at the end.
//! The last stdout line is one JSON object of the figures.

use anyhow::{bail, Context, Result};
use common::bench::ActorFigures;
use common::ddpg::{new_actor, DdpgConfig};
use common::domain::Domain;
use common::explore::Method;
use common::ipc::{self, PriorClient, Transition};
use common::nn::Mlp;
use common::prior_model::PriorModel;
use common::train::{ActorCore, ActorRun, NoPrior, PriorSource};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// The trained prior (its domain is the benchmark's domain).
    #[arg(long)]
    model: PathBuf,
    /// Seconds each configuration runs (after a short warm-up).
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    /// Exploration probability of the prior configurations.
    #[arg(long, default_value_t = 0.6)]
    eps: f64,
    /// The `prior` binary to serve the IPC configurations (default: beside this binary).
    #[arg(long)]
    prior_bin: Option<PathBuf>,
    /// Fleet name of the benchmark's server (default: `abench<pid>`); purged at the end.
    #[arg(long)]
    fleet: Option<String>,
}

/// Steps `envs` copies with the actor core for about `seconds` and returns steps per second.
fn steps_per_s(
    domain: &Domain,
    policy: &Mlp<f32>,
    envs: u32,
    eps: f64,
    prior: &mut dyn PriorSource,
    seconds: f64,
) -> Result<f64> {
    // eps_start = eps over an endless schedule: every episode explores with `eps`.
    let run = ActorRun {
        domain,
        method: Method::Cap,
        seed: 7,
        episodes: u64::MAX,
        eps_start: eps,
        action_noise: 0.0,
        shield: false,
    };
    let mut core = ActorCore::new(0, envs, &run);
    let mut acted = Vec::with_capacity(envs as usize);
    let mut pending: Vec<Transition> = Vec::with_capacity(ipc::MAX_TRANSITIONS_PER_MSG);
    let warmup = Duration::from_secs_f64((seconds * 0.1).min(0.5));
    let mut steps = 0u64;
    let start = Instant::now();
    let mut timed_from: Option<(Instant, u64)> = None;
    loop {
        let now = Instant::now();
        match timed_from {
            None if now - start >= warmup => timed_from = Some((now, steps)),
            Some((t0, s0)) if (now - t0).as_secs_f64() >= seconds => {
                if core.prior_fallbacks() > 0 {
                    bail!(
                        "{} prior requests went unanswered: the figure would be wrong",
                        core.prior_fallbacks()
                    );
                }
                return Ok((steps - s0) as f64 / (now - t0).as_secs_f64());
            }
            _ => {}
        }
        // The actor's round without the learner: act, step, batch the transitions.
        acted.clear();
        core.act(policy, 0, 0, 0, prior, &mut acted)?;
        for a in &acted {
            steps += 1;
            pending.push(a.transition);
            if pending.len() >= ipc::MAX_TRANSITIONS_PER_MSG || a.episode.is_some() {
                std::hint::black_box(&pending);
                pending.clear();
            }
        }
    }
}

pub fn run(args: &BenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.seconds > 0.0 && (0.0..=1.0).contains(&args.eps),
        "--seconds must be positive and --eps in [0, 1]"
    );
    let model = PriorModel::load(&args.model)?;
    let domain = model.domain.clone();
    let policy = new_actor(&DdpgConfig::default());
    let mut fig = ActorFigures {
        eps: args.eps,
        domain: domain.name().to_string(),
        ..ActorFigures::default()
    };
    let s = args.seconds;
    fig.policy_envs1_steps_per_s = steps_per_s(&domain, &policy, 1, 0.0, &mut NoPrior, s)?;
    fig.policy_envs64_steps_per_s = steps_per_s(&domain, &policy, 64, 0.0, &mut NoPrior, s)?;
    fig.prior_inprocess_envs1_steps_per_s =
        steps_per_s(&domain, &policy, 1, args.eps, &mut &model, s)?;
    fig.prior_inprocess_envs64_steps_per_s =
        steps_per_s(&domain, &policy, 64, args.eps, &mut &model, s)?;

    let bin = match &args.prior_bin {
        Some(b) => b.clone(),
        None => std::env::current_exe()
            .context("locating this binary")?
            .with_file_name("prior"),
    };
    let fleet = args
        .fleet
        .clone()
        .unwrap_or_else(|| format!("abench{}", std::process::id()));
    let measured = (|| -> Result<[f64; 2]> {
        let mut server = common::bench::PriorServeChild::spawn(&bin, &args.model, &fleet)?;
        let node = ipc::open_node(&fleet, 0, "actor-bench")?;
        let result = (|| {
            let mut client = PriorClient::new(&node, &fleet, 0)?;
            client.set_timeout(Duration::from_secs(2));
            // Wait until the server's connection is seen.
            let deadline = Instant::now() + Duration::from_secs(10);
            while client
                .request(&[[0.0, 0.0]], &[0], Duration::from_secs(1))?
                .is_none()
            {
                if Instant::now() > deadline {
                    bail!("the spawned `prior serve` on fleet {fleet} does not answer");
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            Ok([
                steps_per_s(&domain, &policy, 1, args.eps, &mut client, args.seconds)?,
                steps_per_s(&domain, &policy, 64, args.eps, &mut client, args.seconds)?,
            ])
        })();
        server.stop();
        result
    })();
    let removed = ipc::purge_fleet(&fleet)?;
    tracing::debug!("fleet {fleet}: purged {removed} files");
    let [ipc1, ipc64] = measured?;
    fig.prior_ipc_envs1_steps_per_s = ipc1;
    fig.prior_ipc_envs64_steps_per_s = ipc64;
    fig.ipc_over_inprocess_envs1 = ipc1 / fig.prior_inprocess_envs1_steps_per_s;
    fig.ipc_over_inprocess_envs64 = ipc64 / fig.prior_inprocess_envs64_steps_per_s;
    fig.policy_envs64_over_envs1 = fig.policy_envs64_steps_per_s / fig.policy_envs1_steps_per_s;
    eprintln!(
        "steps/s: policy {:.0} (1 env) / {:.0} (64); prior in-process {:.0} / {:.0}; prior IPC {:.0} / {:.0} (eps {})",
        fig.policy_envs1_steps_per_s,
        fig.policy_envs64_steps_per_s,
        fig.prior_inprocess_envs1_steps_per_s,
        fig.prior_inprocess_envs64_steps_per_s,
        ipc1,
        ipc64,
        args.eps
    );
    println!("{}", serde_json::to_string(&fig)?);
    Ok(())
}
