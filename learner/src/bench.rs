//! `learner bench`: the learner's DDPG updates (`Learner::train_one`) per second on one thread
//! with a full replay buffer, the GFLOP/s they achieve, and, measured in the same process, what
//! they are put against: the project's own 64^3 product kernel, an FMA peak probe
//! ([`peak`]), nalgebra's 64^3 and 512^3 products (the older matmul-bound limit).

use anyhow::Result;
use clap::Args;
use common::ddpg::DdpgConfig;
use common::domain::Domain;
use common::explore::{stream, Method, Purpose};
use common::replay::Transition;
use common::train::{Learner, TrainConfig};
use nalgebra::DMatrix;
use rand::Rng;
use std::time::Instant;

mod ab;
mod compare;
mod counts;
mod peak;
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
    /// Instead of benchmarking, run one CPU-bound path a fixed number of times for callgrind
    /// to count its instructions (tests/instruction_counts.rs): ddpg-update, mdn-train-step,
    /// mdn-samples-64, env-steps-64 or actor-step-64.
    #[arg(long)]
    count: Option<String>,
    /// With --compare: only check that the committed figures were measured on this CPU model
    /// (the --records file's `machine cpu` line), before any benchmark runs.
    #[arg(long, requires = "compare")]
    cpu_only: bool,
    /// With --compare or --baseline: how much worse a guarded figure may be (0.15 = 15%).
    #[arg(long, default_value_t = 0.15)]
    tolerance: f64,
    /// Instead of benchmarking, judge two builds measured alternately on this machine: the
    /// baseline's records (scripts/bench.sh --against REV; one record per kind and round)...
    #[arg(long, requires = "candidate")]
    baseline: Option<std::path::PathBuf>,
    /// ...against the candidate's records of the same rounds.
    #[arg(long, requires = "baseline")]
    candidate: Option<std::path::PathBuf>,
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
            args.cpu_only,
        );
    }
    if let Some(path) = &args.count {
        return counts::run(path);
    }
    if let (Some(a), Some(b)) = (&args.baseline, &args.candidate) {
        return ab::run(a, b, args.tolerance);
    }
    anyhow::ensure!(
        args.batch > 0 && args.updates > 0 && args.replay > 0,
        "--batch, --updates and --replay must be positive"
    );
    let slow = common::bench::slowdown()?;
    let mut learner = filled_learner(args);
    let t = time_updates(&mut learner, args.updates, slow)?;
    let lim = Limits::measure();
    print_figures(args, &learner, &t, &lim);
    Ok(())
}

/// A learner as `learner --solo` makes it, its replay filled with `args.replay` random
/// transitions, after 200 warm-up updates.
fn filled_learner(args: &BenchArgs) -> Learner {
    let mut config = TrainConfig::new(Domain::cross(), Method::Ddpg, 1, 0);
    config.ddpg = DdpgConfig {
        batch_size: args.batch,
        replay_capacity: args.replay,
        ..DdpgConfig::default()
    };
    let mut learner = Learner::new(&config);
    let mut rng = stream(0, Purpose::Actor, 0);
    for _ in 0..args.replay {
        let s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        learner.replay.push(&Transition {
            state: s,
            action: a,
            reward: -rng.random_range(0.0..50.0f32),
            next_state: s,
            terminated: rng.random_bool(0.01),
        });
    }
    for _ in 0..200 {
        // random transitions: the losses stay finite
        let _ = learner.train_one();
    }
    learner
}

/// The timed updates: their wall and on-CPU seconds and the fastest of 5 chunks.
struct Timing {
    updates: u64,
    secs: f64,
    cpu_secs: f64,
    best_chunk: f64,
}

/// `updates` calls of [`Learner::train_one`] (the learner process's update) in 5 chunks: the
/// total gives updates_per_s, the fastest chunk the rate least disturbed by other processes on
/// a shared machine. `slow` > 1 stretches every chunk ([`stretch_cpu`]).
fn time_updates(learner: &mut Learner, updates: u64, slow: f64) -> Result<Timing> {
    const CHUNKS: u64 = 5;
    let per_chunk = updates.div_ceil(CHUNKS);
    let mut best_chunk = 0.0f64;
    let mut done = 0u64;
    let t = Instant::now();
    let cpu0 = thread_cpu_secs();
    while done < updates {
        let n = per_chunk.min(updates - done);
        let tc = Instant::now();
        let cc = thread_cpu_secs();
        for _ in 0..n {
            learner.train_one()?;
        }
        stretch_cpu(cc, slow);
        best_chunk = best_chunk.max(n as f64 / tc.elapsed().as_secs_f64());
        done += n;
    }
    Ok(Timing {
        updates,
        secs: t.elapsed().as_secs_f64(),
        cpu_secs: thread_cpu_secs() - cpu0,
        best_chunk,
    })
}

/// Spins until this thread has been on a core `factor` times as long as since `cpu0`: what
/// code `factor` times slower would have cost. (On CPU time, not wall time: a wall-time spin
/// on a contended core is descheduled part of the time and costs less than the factor.)
fn stretch_cpu(cpu0: f64, factor: f64) {
    if factor > 1.0 {
        let until = cpu0 + (thread_cpu_secs() - cpu0) * factor;
        while thread_cpu_secs() < until {
            std::hint::spin_loop();
        }
    }
}

/// What the update is put against, measured in this process after the updates.
struct Limits {
    peak_large: f64,
    peak_64: f64,
    peak_64_cpu: f64,
    kernel_64: f64,
    fma_peak: f64,
}

impl Limits {
    fn measure() -> Self {
        let (peak_large, _) = matmul_gflops(512, 10, 5);
        let (peak_64, peak_64_cpu) = matmul_gflops(64, 5_000, 5);
        let (kernel_64, _) = kernel_gflops(64, 5_000, 5);
        Limits {
            peak_large,
            peak_64,
            peak_64_cpu,
            kernel_64,
            fma_peak: peak::fma_peak_gflops(20_000_000, 5),
        }
    }
}

fn print_figures(args: &BenchArgs, learner: &Learner, t: &Timing, l: &Limits) {
    let flops = learner.ddpg.flops_per_update();
    let updates_per_s = t.updates as f64 / t.secs;
    let updates_per_cpu_s = t.updates as f64 / t.cpu_secs;
    let gflops = flops * updates_per_s / 1e9;
    let gflops_best = flops * t.best_chunk / 1e9;
    // The matmul-bound limit: every flop of an update at nalgebra's 64^3 rate. That rate and
    // the best chunk are the least disturbed of several timings, so they compare; so do the
    // two rates per on-CPU second, which other processes on the cores disturb least.
    let limit = l.peak_64 * 1e9 / flops;
    let limit_cpu = l.peak_64_cpu * 1e9 / flops;
    // every flop at the project's own 64^3 kernel's rate, and at the FMA peak
    let kernel_fraction = gflops / l.kernel_64;
    let fma_fraction = gflops / l.fma_peak;
    let peer = 450.0;
    eprintln!(
        "batch {}: {:.0} updates/s (best chunk {:.0}, per on-CPU second {:.0}; {:.1}x the SB3 peer's ~{peer}/s), {:.2} GFLOP/s = {:.1}% of the {:?} 64^3 kernel's {:.1} GFLOP/s and {:.1}% of the {} FMA peak {:.1} GFLOP/s (over all updates); 512^3 nalgebra {:.1}, 64^3 nalgebra {:.1} GFLOP/s",
        args.batch,
        updates_per_s,
        t.best_chunk,
        updates_per_cpu_s,
        updates_per_s / peer,
        gflops,
        100.0 * kernel_fraction,
        common::gemm::detected(),
        l.kernel_64,
        100.0 * fma_fraction,
        peak::unit().0,
        l.fma_peak,
        l.peak_large,
        l.peak_64
    );
    let json = serde_json::json!({
        "updates_per_s": updates_per_s,
        "updates_per_s_best_chunk": t.best_chunk,
        "updates_per_cpu_s": updates_per_cpu_s,
        "gflops_per_cpu_s": flops * updates_per_cpu_s / 1e9,
        "batch": args.batch,
        "gflops": gflops,
        "gflops_best_chunk": gflops_best,
        "flops_per_update": flops,
        "matmul_peak_gflops_512": l.peak_large,
        "matmul_gflops_64": l.peak_64,
        "kernel_gflops_64": l.kernel_64,
        "kernel": format!("{:?}", common::gemm::detected()),
        "kernel_fraction_all_updates": kernel_fraction,
        "fma_peak_gflops": l.fma_peak,
        "fma_peak_unit": peak::unit().0,
        "fma_peak_fraction_all_updates": fma_fraction,
        "matmul_limit_updates_per_s": limit,
        "matmul_limit_fraction": t.best_chunk / limit,
        "matmul_limit_fraction_all_updates": updates_per_s / limit,
        "matmul_gflops_64_per_cpu_s": l.peak_64_cpu,
        "matmul_limit_fraction_per_cpu_s": updates_per_cpu_s / limit_cpu,
        "peak_fraction": gflops / l.peak_large,
        "peak_fraction_best_chunk": gflops_best / l.peak_large,
        "speedup_vs_sb3_peer": updates_per_s / peer,
        "slowdown": common::bench::slowdown().unwrap_or(1.0),
    });
    println!("{json}");
}
