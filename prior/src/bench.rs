//! `prior bench --model M`: the cost of one prior sample in-process (`PriorModel::sample`) and
//! through a live `prior serve` over iceoryx2 (`PriorClient::request`, the way an actor asks):
//! one-state round trips, and batched throughput at `--batch` states per request and at the
//! actor's request sizes with 1, 8 and 64 environment copies, in-process
//! (`PriorModel::sample_batch`, the server's work alone, timed on the server's core) against IPC
//! in the same rounds, and the in-process timing repeated after the IPC one (how far the
//! machine alone moves the ratio: `inprocess_repeat`). The server is this binary, spawned as `prior serve` on a fleet of its
//! own, stopped with SIGTERM and purged at the end. The last stdout line is one JSON object of the figures
//! ([`common::bench::PriorFigures`]). `MDNP_BENCH_SLOWDOWN=F` stretches every timed section F
//! times (tests of `learner bench --compare`).

use anyhow::{bail, Context, Result};
use clap::Args;
use common::bench::{self, BatchFigures, PriorFigures, PRIOR_BATCH_SIZES};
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
    /// Timed batched requests of `--batch` states (each request size gets as many samples).
    #[arg(long, default_value_t = 2_000)]
    batches: usize,
    /// Rounds of interleaved in-process and IPC batched timings (medians are reported).
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// States per batched request (at most 256).
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Fleet name of the benchmark's server (default: `pbench<pid>`); purged at the end.
    #[arg(long)]
    fleet: Option<String>,
}

/// The `q`-quantile (0..=1) of `v` in microseconds (sorts `v`).
fn quantile_us(v: &mut [Duration], q: f64) -> f64 {
    common::stats::percentile(v, q).map_or(f64::NAN, |d| d.as_secs_f64() * 1e6)
}

pub fn run(args: &BenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.samples > 0 && args.roundtrips > 0 && args.batches > 0 && args.rounds > 0,
        "--samples, --roundtrips, --batches and --rounds must be positive"
    );
    anyhow::ensure!(
        (1..=ipc::MAX_PRIOR_BATCH).contains(&args.batch),
        "--batch must be in 1..={}",
        ipc::MAX_PRIOR_BATCH
    );
    let slow = bench::slowdown()?;
    let model = PriorModel::load(&args.model)?;
    let pool = bench::prior_state_pool(&model.domain, 4096);

    // In-process: one state per call, as the solo trainer asks.
    for (i, s) in pool.iter().enumerate().take(1000) {
        std::hint::black_box(model.sample(*s, i as u64));
    }
    let mut times = Vec::with_capacity(args.samples);
    for i in 0..args.samples {
        let s = pool[i % pool.len()];
        let t = Instant::now();
        std::hint::black_box(model.sample(s, derive_seed(1, i as u64, 0)));
        bench::stretch(t, slow);
        times.push(t.elapsed());
    }
    let inproc_p50 = quantile_us(&mut times, 0.5);
    let inproc_p99 = quantile_us(&mut times, 0.99);

    // Through a live server.
    let fleet = args
        .fleet
        .clone()
        .unwrap_or_else(|| format!("pbench{}", std::process::id()));
    let result = {
        let mut server = common::bench::PriorServeChild::spawn(
            &std::env::current_exe().context("locating this binary")?,
            &args.model,
            &fleet,
        )?;
        let node = ipc::open_node(&fleet, 0, "prior-bench")?;
        let measured = measure_ipc(&node, &fleet, server.pid(), &model, &pool, args, slow);
        server.stop();
        drop(node);
        measured
    };
    let removed = ipc::purge_fleet(&fleet)?;
    tracing::debug!("fleet {fleet}: purged {removed} files");
    let (mut rt, sizes) = result?;
    let ipc_p50 = quantile_us(&mut rt, 0.5);
    let ipc_p99 = quantile_us(&mut rt, 0.99);
    let goal_p50 = common::bench::prior_ipc_p50_goal_us(inproc_p50);
    let head = sizes
        .iter()
        .find(|f| f.batch == args.batch)
        .expect("--batch is measured")
        .clone();
    let mut fig = PriorFigures {
        inprocess_sample_us_p50: inproc_p50,
        inprocess_sample_us_p99: Some(inproc_p99),
        inprocess_batched_samples_per_s: head.inprocess_samples_per_s,
        ipc_roundtrip_us_p50: ipc_p50,
        ipc_roundtrip_us_p99: Some(ipc_p99),
        ipc_batched_samples_per_s: head.ipc_samples_per_s,
        ipc_over_inprocess_batched: Some(head.ipc_over_inprocess),
        inprocess_repeat_batched: Some(head.inprocess_repeat),
        batch: args.batch as f64,
        components: Some(model.mdn.components as f64),
        ipc_over_inprocess_p50: Some(ipc_p50 / inproc_p50),
        ipc_p50_goal_us: Some(goal_p50),
        ipc_p50_meets_goal: Some(ipc_p50 <= goal_p50),
        batched_meets_goal: Some(
            head.ipc_samples_per_s >= common::bench::PRIOR_IPC_BATCHED_GOAL_SAMPLES_PER_S,
        ),
        ..Default::default()
    };
    for f in &sizes {
        fig.sizes.set(f);
    }
    let per_size: Vec<String> = sizes
        .iter()
        .map(|f| {
            format!(
                "{} states/request: {:.0} samples/s over IPC, {:.0} in-process ({:.2}x; in-process again {:.2}x)",
                f.batch,
                f.ipc_samples_per_s,
                f.inprocess_samples_per_s,
                f.ipc_over_inprocess,
                f.inprocess_repeat
            )
        })
        .collect();
    eprintln!(
        "in-process sample p50 {inproc_p50:.2} us (p99 {inproc_p99:.2}); IPC round trip p50 {ipc_p50:.2} us, p99 {ipc_p99:.2} us ({:.1}x in-process; goal p50 <= {goal_p50:.1} us); batched (medians of {} rounds): {}",
        ipc_p50 / inproc_p50,
        args.rounds,
        per_size.join("; ")
    );
    println!("{}", serde_json::to_string(&fig)?);
    Ok(())
}

/// One-state round trips (each timed), then for each request size `rounds` rounds of an
/// in-process batched timing followed by the same requests over IPC and the in-process timing
/// again: the figures of a round share the machine's load at that moment, and the medians over
/// rounds are reported.
fn measure_ipc(
    node: &iceoryx2::node::Node<ipc::Ipc>,
    fleet: &str,
    server_pid: u32,
    model: &PriorModel,
    pool: &[[f64; 2]],
    args: &BenchArgs,
    slow: f64,
) -> Result<(Vec<Duration>, Vec<BatchFigures>)> {
    let mut client = PriorClient::new(node, fleet, 0)?;
    client.expect_domain(model.domain.environment_fingerprint());
    let timeout = Duration::from_secs(2);
    // Connect: the first requests may find no server connection yet.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if client.request(&pool[..1], &[0], timeout)?.is_some() {
            break;
        }
        if Instant::now() > deadline {
            bail!("the spawned `prior serve` on fleet {fleet} does not answer");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut unanswered = 0usize;
    for i in 0..500u64 {
        let k = i as usize % pool.len();
        if client.request(&pool[k..=k], &[i], timeout)?.is_none() {
            unanswered += 1;
        }
    }
    let mut rt = Vec::with_capacity(args.roundtrips);
    for i in 0..args.roundtrips {
        let k = i % pool.len();
        let seed = [derive_seed(3, i as u64, 0)];
        let t = Instant::now();
        let answer = client.request(&pool[k..=k], &seed, timeout)?;
        bench::stretch(t, slow);
        rt.push(t.elapsed());
        match answer {
            None => unanswered += 1,
            // what the server answers is what solo sampling gives (also a test)
            Some(a) if i < 100 => {
                let want = model.sample(pool[k], seed[0]);
                if [a[0][0] as f64, a[0][1] as f64] != want {
                    bail!("the server answered {:?} for state {:?}, PriorModel::sample gives {want:?}", a[0], pool[k]);
                }
            }
            Some(_) => {}
        }
    }
    // The server and this client get a core each, and every round times the in-process
    // reference on the server's core. Measured on the 2-core VM: in-process at 64 states per
    // request ran at 750k to 1,490k samples/s from one run to the next (steady within a run),
    // and the server independently so, which put single rounds' ratios anywhere from 0.47x to
    // 1.50x while the reference ran on the client's core.
    let cpus = bench::allowed_cpus()?;
    let placement = (cpus.len() >= 2).then(|| (cpus[0], cpus[1]));
    if let Some((_, server_cpu)) = placement {
        bench::pin_to_cpu(server_pid, server_cpu)?;
    }
    let measured = measure_batched(&mut client, model, pool, args, slow, placement);
    bench::unpin(0, &cpus)?;
    let (out, batched_unanswered) = measured?;
    unanswered += batched_unanswered;
    if unanswered > 0 {
        bail!("{unanswered} prior requests went unanswered within {timeout:?}: the figures would be wrong");
    }
    Ok((rt, out))
}

/// For each request size, `rounds` rounds of an in-process batched timing (on the server's
/// CPU, when `placement` = (client CPU, server CPU) is given), then as many requests over IPC
/// (from the client's CPU), then the first timing's work once more in-process: the IPC ratio
/// compares the first two, and the third over the first says how far the machine alone moves
/// such a ratio at that moment. Returns the figures and how many requests went unanswered.
fn measure_batched(
    client: &mut PriorClient,
    model: &PriorModel,
    pool: &[[f64; 2]],
    args: &BenchArgs,
    slow: f64,
    placement: Option<(usize, usize)>,
) -> Result<(Vec<BatchFigures>, usize)> {
    let timeout = Duration::from_secs(2);
    let mut unanswered = 0usize;
    let mut sizes: Vec<usize> = PRIOR_BATCH_SIZES.to_vec();
    if !sizes.contains(&args.batch) {
        sizes.push(args.batch);
    }
    let total = args.batches * args.batch;
    let mut out = Vec::new();
    for &b in &sizes {
        // as many samples per size, at least 200 requests
        let reps = (total / b / args.rounds).max(200 / args.rounds).max(1);
        let mut seeds = vec![0u64; b];
        let (mut inproc, mut over_ipc, mut ratio, mut repeat) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        // The round's in-process timing (on the server's CPU): `model.sample_batch` on the
        // requests of seed stream 2, in samples per second.
        let inprocess = |round: usize, seeds: &mut [u64]| -> Result<f64> {
            if let Some((_, server_cpu)) = placement {
                bench::pin_to_cpu(0, server_cpu)?;
            }
            Ok(bench::time_inprocess_batched(
                model, pool, b, reps, round, seeds, slow,
            ))
        };
        for round in 0..args.rounds {
            let a = inprocess(round, &mut seeds)?;
            if let Some((client_cpu, _)) = placement {
                bench::pin_to_cpu(0, client_cpu)?;
            }
            let t = Instant::now();
            for r in 0..reps {
                let states =
                    bench::prior_request(pool, b, r, 4, (round * reps + r) as u64, &mut seeds);
                if client.request(states, &seeds, timeout)?.is_none() {
                    unanswered += 1;
                }
            }
            bench::stretch(t, slow);
            let c = (reps * b) as f64 / t.elapsed().as_secs_f64();
            // the same in-process work again: the ratio's noise at this moment
            let again = inprocess(round, &mut seeds)?;
            inproc.push(a);
            over_ipc.push(c);
            ratio.push(c / a);
            repeat.push(again / a);
        }
        out.push(BatchFigures {
            batch: b,
            inprocess_samples_per_s: bench::median(&inproc),
            ipc_samples_per_s: bench::median(&over_ipc),
            ipc_over_inprocess: bench::median(&ratio),
            inprocess_repeat: bench::median(&repeat),
        });
    }
    Ok((out, unanswered))
}
