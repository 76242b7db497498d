//! `prior bench --model M`: the cost of one prior sample in-process (`PriorModel::sample`) and
//! through a live `prior serve` over iceoryx2 (`PriorClient::request`, the way an actor asks),
//! one state per request and 64 states per request. The server is this binary, spawned as
//! `prior serve` on a fleet of its own, stopped with SIGTERM and purged
//! at the end. The last stdout line is one JSON object of the figures.

use anyhow::{bail, Context, Result};
use clap::Args;
use common::ipc::{self, PriorClient};
use common::prior_model::{derive_seed, PriorModel};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// The trained prior.
    #[arg(long)]
    model: PathBuf,
    /// Timed in-process single-state samples.
    #[arg(long, default_value_t = 20_000)]
    samples: usize,
    /// Timed one-state IPC round trips (after 500 warm-up round trips).
    #[arg(long, default_value_t = 5_000)]
    roundtrips: usize,
    /// Timed batched requests.
    #[arg(long, default_value_t = 2_000)]
    batches: usize,
    /// States per batched request (at most 256).
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Fleet name of the benchmark's server (default: `pbench<pid>`); purged at the end.
    #[arg(long)]
    fleet: Option<String>,
}

/// The `q`-quantile (0..=1) of `v` in microseconds (sorts `v`).
fn quantile_us(v: &mut [Duration], q: f64) -> f64 {
    v.sort_unstable();
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i].as_secs_f64() * 1e6
}

/// States spread over the domain's box (raw coordinates), deterministic.
fn states(model: &PriorModel, n: usize) -> Vec<[f64; 2]> {
    let (lo, hi) = (model.domain.lo, model.domain.hi);
    (0..n)
        .map(|i| {
            let u = (i as f64 * 0.618_033_988_75).fract();
            let v = (i as f64 * 0.754_877_666_25).fract();
            [lo + (hi - lo) * u, lo + (hi - lo) * v]
        })
        .collect()
}

pub fn run(args: &BenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.samples > 0 && args.roundtrips > 0 && args.batches > 0,
        "--samples, --roundtrips and --batches must be positive"
    );
    anyhow::ensure!(
        (1..=ipc::MAX_PRIOR_BATCH).contains(&args.batch),
        "--batch must be in 1..={}",
        ipc::MAX_PRIOR_BATCH
    );
    let model = PriorModel::load(&args.model)?;
    let pool = states(&model, 4096);

    // In-process: one state per call, as the solo trainer asks.
    for (i, s) in pool.iter().enumerate().take(1000) {
        std::hint::black_box(model.sample(*s, i as u64));
    }
    let mut times = Vec::with_capacity(args.samples);
    for i in 0..args.samples {
        let s = pool[i % pool.len()];
        let t = Instant::now();
        std::hint::black_box(model.sample(s, derive_seed(1, i as u64, 0)));
        times.push(t.elapsed());
    }
    let inproc_p50 = quantile_us(&mut times, 0.5);
    let inproc_p99 = quantile_us(&mut times, 0.99);
    // In-process, batched: the server's forward pass alone.
    let batch_states: Vec<[f64; 2]> = pool[..args.batch].to_vec();
    let t = Instant::now();
    let reps = args.batches;
    for r in 0..reps {
        let seeds: Vec<u64> = (0..args.batch as u64)
            .map(|k| derive_seed(2, r as u64, k))
            .collect();
        std::hint::black_box(model.sample_batch(&batch_states, &seeds));
    }
    let inproc_batched = (reps * args.batch) as f64 / t.elapsed().as_secs_f64();

    // Through a live server.
    let fleet = args
        .fleet
        .clone()
        .unwrap_or_else(|| format!("pbench{}", std::process::id()));
    let result = {
        let mut server = common::ipc::PriorServeChild::spawn(
            &std::env::current_exe().context("locating this binary")?,
            &args.model,
            &fleet,
        )?;
        let node = ipc::open_node(&fleet, 0, "prior-bench")?;
        let measured = measure_ipc(&node, &fleet, &model, &pool, args);
        server.stop();
        drop(node);
        measured
    };
    let removed = ipc::purge_fleet(&fleet)?;
    tracing::debug!("fleet {fleet}: purged {removed} files");
    let (mut rt, batched) = result?;
    let ipc_p50 = quantile_us(&mut rt, 0.5);
    let ipc_p99 = quantile_us(&mut rt, 0.99);
    let goal_p50 = 3.0 * inproc_p50 + 10.0;
    eprintln!(
        "in-process sample p50 {inproc_p50:.2} us (p99 {inproc_p99:.2}); IPC round trip p50 {ipc_p50:.2} us, p99 {ipc_p99:.2} us ({:.1}x in-process; goal p50 <= {goal_p50:.1} us); batched {} states/request: {batched:.0} samples/s over IPC, {inproc_batched:.0} in-process (goal >= 200000)",
        ipc_p50 / inproc_p50,
        args.batch
    );
    let json = serde_json::json!({
        "inprocess_sample_us_p50": inproc_p50,
        "inprocess_sample_us_p99": inproc_p99,
        "inprocess_batched_samples_per_s": inproc_batched,
        "ipc_roundtrip_us_p50": ipc_p50,
        "ipc_roundtrip_us_p99": ipc_p99,
        "ipc_batched_samples_per_s": batched,
        "batch": args.batch,
        "components": model.mdn.components,
        "ipc_over_inprocess_p50": ipc_p50 / inproc_p50,
        "ipc_p50_goal_us": goal_p50,
        "ipc_p50_meets_goal": ipc_p50 <= goal_p50,
        "batched_meets_goal": batched >= 200_000.0,
    });
    println!("{json}");
    Ok(())
}

/// One-state round trips (each timed) and batched throughput through `fleet`'s server.
fn measure_ipc(
    node: &iceoryx2::node::Node<ipc::Ipc>,
    fleet: &str,
    model: &PriorModel,
    pool: &[[f64; 2]],
    args: &BenchArgs,
) -> Result<(Vec<Duration>, f64)> {
    let mut client = PriorClient::new(node, fleet, 0)?;
    let scaled: Vec<[f32; 2]> = pool.iter().map(|s| model.scale(*s)).collect();
    let timeout = Duration::from_secs(2);
    // Connect: the first requests may find no server connection yet.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if client.request(&scaled[..1], &[0], timeout)?.is_some() {
            break;
        }
        if Instant::now() > deadline {
            bail!("the spawned `prior serve` on fleet {fleet} does not answer");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut unanswered = 0usize;
    for i in 0..500u64 {
        let k = i as usize % scaled.len();
        if client.request(&scaled[k..=k], &[i], timeout)?.is_none() {
            unanswered += 1;
        }
    }
    let mut rt = Vec::with_capacity(args.roundtrips);
    for i in 0..args.roundtrips {
        let k = i % scaled.len();
        let seed = [derive_seed(3, i as u64, 0)];
        let t = Instant::now();
        let answer = client.request(&scaled[k..=k], &seed, timeout)?;
        rt.push(t.elapsed());
        if answer.is_none() {
            unanswered += 1;
        }
    }
    let b = args.batch;
    let mut seeds = vec![0u64; b];
    let t = Instant::now();
    for r in 0..args.batches {
        let k = (r * b) % (scaled.len() - b);
        for (j, s) in seeds.iter_mut().enumerate() {
            *s = derive_seed(4, r as u64, j as u64);
        }
        if client
            .request(&scaled[k..k + b], &seeds, timeout)?
            .is_none()
        {
            unanswered += 1;
        }
    }
    let batched = (args.batches * b) as f64 / t.elapsed().as_secs_f64();
    if unanswered > 0 {
        bail!("{unanswered} prior requests went unanswered within {timeout:?}: the figures would be wrong");
    }
    Ok((rt, batched))
}
