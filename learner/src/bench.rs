//! `learner bench`: DDPG updates per second on one thread with a full replay buffer, the
//! GFLOP/s they achieve, and a large f32 matrix product's GFLOP/s as the practical peak.

use anyhow::Result;
use clap::Args;
use common::ddpg::{Ddpg, DdpgConfig};
use common::explore::{stream, Purpose};
use common::replay::{ReplayBuffer, Transition};
use nalgebra::DMatrix;
use rand::Rng;
use std::time::Instant;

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
}

fn matmul_gflops(n: usize, reps: usize) -> f64 {
    let a = DMatrix::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.01);
    let b = DMatrix::<f32>::from_fn(n, n, |i, j| ((i * 5 + j) % 11) as f32 * 0.01);
    let mut c = DMatrix::<f32>::zeros(n, n);
    c.gemm(1.0, &a, &b, 0.0);
    let t = Instant::now();
    for _ in 0..reps {
        c.gemm(1.0, &a, &b, 0.0);
    }
    std::hint::black_box(&c);
    2.0 * (n * n * n) as f64 * reps as f64 / t.elapsed().as_secs_f64() / 1e9
}

pub fn run(args: &BenchArgs) -> Result<()> {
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
    for _ in 0..200 {
        let b = replay.sample(args.batch, &mut rng);
        ddpg.update(&b);
    }
    let t = Instant::now();
    for _ in 0..args.updates {
        let b = replay.sample(args.batch, &mut rng);
        ddpg.update(&b);
    }
    let secs = t.elapsed().as_secs_f64();
    let updates_per_s = args.updates as f64 / secs;
    let gflops = ddpg.flops_per_update() * updates_per_s / 1e9;
    let peak_large = matmul_gflops(512, 20);
    let peak_64 = matmul_gflops(64, 20_000);
    let peer = 450.0;
    eprintln!(
        "batch {}: {:.0} updates/s ({:.1}x the SB3 peer's ~{peer}/s), {:.2} GFLOP/s = {:.1}% of the 512^3 f32 matmul's {:.1} GFLOP/s (64^3: {:.1})",
        args.batch,
        updates_per_s,
        updates_per_s / peer,
        gflops,
        100.0 * gflops / peak_large,
        peak_large,
        peak_64
    );
    let json = serde_json::json!({
        "updates_per_s": updates_per_s,
        "batch": args.batch,
        "gflops": gflops,
        "flops_per_update": ddpg.flops_per_update(),
        "matmul_peak_gflops_512": peak_large,
        "matmul_gflops_64": peak_64,
        "peak_fraction": gflops / peak_large,
        "speedup_vs_sb3_peer": updates_per_s / peer,
    });
    println!("{json}");
    Ok(())
}
