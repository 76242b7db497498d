//! `learner bench`: DDPG updates per second on one thread with a full replay buffer, the
//! GFLOP/s they achieve, a large f32 matrix product's GFLOP/s as the practical peak, and the
//! matmul-bound limit (an update's flops at nalgebra's 64^3 rate) with the fraction reached.

use anyhow::Result;
use clap::Args;
use common::ddpg::{Ddpg, DdpgConfig};
use common::explore::{stream, Purpose};
use common::replay::{ReplayBuffer, Transition};
use nalgebra::DMatrix;
use rand::Rng;
use std::time::Instant;

mod compare;
mod report;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Minibatch size.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Timed updates (after 200 warm-up updates).
    #[arg(long, default_value_t = 5000)]
    updates: u64,
    /// Replay buffer size (filled completely before timing).
    #[arg(long, default_value_t = 1_000_000)]
    replay: usize,
    /// Instead of benchmarking, render BENCHMARKS.md (stdout) from this file of
    /// `kind<TAB>command<TAB>json` lines that scripts/bench.sh collects, or from a
    /// BENCHMARKS.json.
    #[arg(long)]
    report: Option<std::path::PathBuf>,
    /// With --report: also write the records as JSON here (BENCHMARKS.json beside
    /// BENCHMARKS.md, which --compare reads back).
    #[arg(long, requires = "report")]
    json: Option<std::path::PathBuf>,
    /// With --report: add the criteria of this `scripts/scaling.sh` JSON (docs/scaling.json).
    #[arg(long, requires = "report")]
    scaling: Option<std::path::PathBuf>,
    /// Instead of benchmarking, compare the committed figures (a BENCHMARKS.json, or the
    /// BENCHMARKS.json beside this BENCHMARKS.md) with the new run in --records
    /// (scripts/bench.sh --compare); fails when a guarded figure is more than --tolerance worse.
    #[arg(long, requires = "records")]
    compare: Option<std::path::PathBuf>,
    /// The new run's `kind<TAB>command<TAB>json` records (with --compare).
    #[arg(long)]
    records: Option<std::path::PathBuf>,
    /// With --compare: write the kinds that hold a worse figure to this file (one per line,
    /// empty when none) and succeed, so that the script repeats them before the verdict.
    #[arg(long)]
    rerun_file: Option<std::path::PathBuf>,
    /// With --compare: how much worse a guarded figure may be (0.15 = 15%).
    #[arg(long, default_value_t = 0.15)]
    tolerance: f64,
}

/// GFLOP/s of an `n³` f32 product through nalgebra (matrixmultiply): the best of `trials`
/// timings of `reps` products each, so that a trial slowed by other processes does not count,
/// and the rate per on-CPU second of all trials.
fn matmul_gflops(n: usize, reps: usize, trials: usize) -> (f64, f64) {
    let a = DMatrix::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.01);
    let b = DMatrix::<f32>::from_fn(n, n, |i, j| ((i * 5 + j) % 11) as f32 * 0.01);
    let mut c = DMatrix::<f32>::zeros(n, n);
    c.gemm(1.0, &a, &b, 0.0);
    let mut best = 0.0f64;
    let cpu0 = thread_cpu_secs();
    for _ in 0..trials {
        let t = Instant::now();
        for _ in 0..reps {
            c.gemm(1.0, &a, &b, 0.0);
        }
        std::hint::black_box(&c);
        best = best.max(2.0 * (n * n * n) as f64 * reps as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    let per_cpu =
        2.0 * (n * n * n) as f64 * (reps * trials) as f64 / (thread_cpu_secs() - cpu0) / 1e9;
    (best, per_cpu)
}

/// GFLOP/s of an `n³` f32 product through this crate's training kernels (`common::gemm`, the
/// detected one), timed as [`matmul_gflops`].
fn kernel_gflops(n: usize, reps: usize, trials: usize) -> (f64, f64) {
    let a: Vec<f32> = (0..n * n).map(|i| (i % 13) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 11) as f32 * 0.01).collect();
    let mut c = vec![0.0f32; n * n];
    let mut best = 0.0f64;
    let cpu0 = thread_cpu_secs();
    for _ in 0..trials {
        let t = Instant::now();
        for _ in 0..reps {
            common::gemm::gemm(n, n, n, &a, common::gemm::Rhs::colmajor(&b, n), &mut c);
        }
        std::hint::black_box(&c);
        best = best.max(2.0 * (n * n * n) as f64 * reps as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    let per_cpu =
        2.0 * (n * n * n) as f64 * (reps * trials) as f64 / (thread_cpu_secs() - cpu0) / 1e9;
    (best, per_cpu)
}

/// On-CPU time of this thread in seconds (Linux `schedstat`), NaN where unavailable: a rate
/// per on-CPU second is robust to other processes taking turns on the cores.
fn thread_cpu_secs() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

pub fn run(args: &BenchArgs) -> Result<()> {
    if let Some(path) = &args.report {
        let json_name = args
            .json
            .as_deref()
            .and_then(|j| j.file_name())
            .map_or("BENCHMARKS.json".into(), |n| {
                n.to_string_lossy().into_owned()
            });
        let md = report::render(path, args.scaling.as_deref(), &json_name)?;
        if let Some(out) = &args.json {
            let (machine, records) = report::read_records(path)?;
            common::files::write_atomic(out, report::records_json(&machine, &records)?.as_bytes())?;
        }
        print!("{md}");
        return Ok(());
    }
    if let Some(committed) = &args.compare {
        let records = args.records.as_deref().expect("clap requires --records");
        return compare::run(
            committed,
            records,
            args.rerun_file.as_deref(),
            args.tolerance,
        );
    }
    anyhow::ensure!(
        args.batch > 0 && args.updates > 0 && args.replay > 0,
        "--batch, --updates and --replay must be positive"
    );
    let mut rng = stream(0, Purpose::Minibatch, 0);
    let config = DdpgConfig {
        batch_size: args.batch,
        replay_capacity: args.replay,
        ..DdpgConfig::default()
    };
    let mut ddpg = Ddpg::new(config, &mut rng);
    let mut replay = ReplayBuffer::new(args.replay);
    for _ in 0..args.replay {
        let s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        replay.push(&Transition {
            state: s,
            action: a,
            reward: -rng.random_range(0.0..50.0f32),
            next_state: s,
            terminated: rng.random_bool(0.01),
        });
    }
    let mut b = replay.sample(args.batch, &mut rng);
    for _ in 0..200 {
        replay.sample_into(args.batch, &mut rng, &mut b);
        ddpg.update(&b);
    }
    // The updates in 5 timed chunks: the total gives updates_per_s, the fastest chunk the rate
    // least disturbed by other processes on a shared machine.
    const CHUNKS: u64 = 5;
    let per_chunk = args.updates.div_ceil(CHUNKS);
    let mut best_chunk = 0.0f64;
    let mut done = 0u64;
    let t = Instant::now();
    let cpu0 = thread_cpu_secs();
    while done < args.updates {
        let n = per_chunk.min(args.updates - done);
        let tc = Instant::now();
        for _ in 0..n {
            replay.sample_into(args.batch, &mut rng, &mut b);
            ddpg.update(&b);
        }
        best_chunk = best_chunk.max(n as f64 / tc.elapsed().as_secs_f64());
        done += n;
    }
    let secs = t.elapsed().as_secs_f64();
    let cpu_secs = thread_cpu_secs() - cpu0;
    let updates_per_s = args.updates as f64 / secs;
    let updates_per_cpu_s = args.updates as f64 / cpu_secs;
    let gflops = ddpg.flops_per_update() * updates_per_s / 1e9;
    let gflops_best = ddpg.flops_per_update() * best_chunk / 1e9;
    let (peak_large, _) = matmul_gflops(512, 10, 5);
    let (peak_64, peak_64_cpu) = matmul_gflops(64, 5_000, 5);
    let (kernel_64, _) = kernel_gflops(64, 5_000, 5);
    // The matmul-bound limit: every flop of an update at nalgebra's 64^3 rate. That rate and
    // the best chunk are the least disturbed of several timings, so they compare; so do the
    // two rates per on-CPU second, which other processes on the cores disturb least.
    let limit = peak_64 * 1e9 / ddpg.flops_per_update();
    let limit_cpu = peak_64_cpu * 1e9 / ddpg.flops_per_update();
    let peer = 450.0;
    eprintln!(
        "batch {}: {:.0} updates/s (best chunk {:.0}, per on-CPU second {:.0}; {:.1}x the SB3 peer's ~{peer}/s), {:.2} GFLOP/s = {:.1}% of the 512^3 f32 matmul's {:.1} GFLOP/s (best chunk {:.1}%; 64^3: {:.1})",
        args.batch,
        updates_per_s,
        best_chunk,
        updates_per_cpu_s,
        updates_per_s / peer,
        gflops,
        100.0 * gflops / peak_large,
        peak_large,
        100.0 * gflops_best / peak_large,
        peak_64
    );
    eprintln!(
        "matmul-bound limit: {:.0} updates/s ({:.0} flops per update at nalgebra's 64^3 {:.1} GFLOP/s); reached {:.1}% (best chunk), {:.1}% (all updates), {:.1}% per on-CPU second (limit {:.0}); the {:?} training kernel does 64^3 at {:.1} GFLOP/s",
        limit,
        ddpg.flops_per_update(),
        peak_64,
        100.0 * best_chunk / limit,
        100.0 * updates_per_s / limit,
        100.0 * updates_per_cpu_s / limit_cpu,
        limit_cpu,
        common::gemm::detected(),
        kernel_64
    );
    let json = serde_json::json!({
        "updates_per_s": updates_per_s,
        "updates_per_s_best_chunk": best_chunk,
        "updates_per_cpu_s": updates_per_cpu_s,
        "gflops_per_cpu_s": ddpg.flops_per_update() * updates_per_cpu_s / 1e9,
        "batch": args.batch,
        "gflops": gflops,
        "gflops_best_chunk": gflops_best,
        "flops_per_update": ddpg.flops_per_update(),
        "matmul_peak_gflops_512": peak_large,
        "matmul_gflops_64": peak_64,
        "kernel_gflops_64": kernel_64,
        "kernel": format!("{:?}", common::gemm::detected()),
        "matmul_limit_updates_per_s": limit,
        "matmul_limit_fraction": best_chunk / limit,
        "matmul_limit_fraction_all_updates": updates_per_s / limit,
        "matmul_gflops_64_per_cpu_s": peak_64_cpu,
        "matmul_limit_fraction_per_cpu_s": updates_per_cpu_s / limit_cpu,
        "peak_fraction": gflops / peak_large,
        "peak_fraction_best_chunk": gflops_best / peak_large,
        "speedup_vs_sb3_peer": updates_per_s / peer,
    });
    println!("{json}");
    Ok(())
}
