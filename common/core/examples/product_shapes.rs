//! Where a DDPG update's product time goes, shape by shape: runs `Ddpg::update` on random
//! minibatches with the kernels' per-call timing (common/kernels/src/profile.rs) and prints,
//! per product, transpose and row-sum shape, the calls per update, the time per call inside
//! the update and alone in a loop, and its GFLOP/s. Pin it to one core:
//! `taskset -c 1 cargo run --release -p mdnp-core --features profile --example product_shapes`.

use mdnp_core::ddpg::{Ddpg, DdpgConfig};
use mdnp_core::replay::{Batch, ReplayBuffer, Transition};
use mdnp_kernels::gemm::{self, Epilogue, Operands, Rhs};
use mdnp_kernels::profile::{self, Key};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Duration;

const UPDATES: usize = 20_000;

fn main() {
    let mut rng = StdRng::seed_from_u64(9);
    let mut replay = ReplayBuffer::new(100_000);
    for _ in 0..100_000 {
        let mut u = || rng.random_range(-1.0f32..1.0);
        let (s, a) = ([u(), u()], [u(), u()]);
        replay.push(&Transition {
            state: s,
            action: a,
            reward: -(s[0] * s[0] + s[1] * s[1]),
            next_state: [s[0] + 0.1 * a[0], s[1] + 0.1 * a[1]],
            terminated: false,
        });
    }
    let config = DdpgConfig::default();
    let batches: Vec<Batch> = (0..256)
        .map(|_| replay.sample(config.batch_size, &mut rng))
        .collect();
    let mut ddpg = Ddpg::new(config, &mut rng);
    for b in batches.iter().cycle().take(2_000) {
        ddpg.update(b);
    }
    profile::reset();
    let t0 = cpu_ns();
    for b in batches.iter().cycle().take(UPDATES) {
        ddpg.update(b);
    }
    let update_ns = (cpu_ns() - t0) / UPDATES as f64;
    let stats = profile::take();
    let tpn = profile::ticks_per_ns(Duration::from_millis(200));
    println!(
        "kernel {:?}; {UPDATES} updates, {update_ns:.0} CPU ns per update, {:.1} GFLOP/s",
        gemm::current(),
        ddpg.flops_per_update() / update_ns
    );
    println!("| op | m x n x p | rhs | epilogue | calls/update | ns/call in update | ns/call alone | GFLOP/s in update | share of update |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut rows: Vec<_> = stats.iter().collect();
    rows.sort_by_key(|r| std::cmp::Reverse(r.1.ticks));
    let mut total = 0.0;
    let preempted: u64 = rows.iter().map(|(_, s)| s.preempted).sum();
    for (k, s) in rows {
        let per_update = (s.calls + s.preempted) as f64 / UPDATES as f64;
        let ns = s.ticks as f64 / tpn / s.calls as f64;
        total += ns * per_update;
        let flops = 2.0 * (k.m * k.n * k.p) as f64;
        let alone = alone_ns(k);
        println!(
            "| {} | {}x{}x{} | {} | {} | {per_update:.0} | {ns:.0} | {} | {} | {:.1}% |",
            k.op,
            k.m,
            k.n,
            k.p,
            k.rhs,
            k.ep,
            alone.map_or("-".into(), |a| format!("{a:.0}")),
            if flops > 0.0 {
                format!("{:.1}", flops / ns)
            } else {
                "-".into()
            },
            100.0 * ns * per_update / update_ns
        );
    }
    println!(
        "timed calls: {total:.0} ns per update ({:.1}% of it); {preempted} preempted calls left out",
        100.0 * total / update_ns
    );
}

/// This thread's CPU time in nanoseconds (the machine is shared: wall time counts the others).
fn cpu_ns() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e9 + ts.tv_nsec as f64
}

/// A product of `k`'s shape, layout and epilogue on random operands, alone in a loop (warm
/// caches): CPU nanoseconds per call, the best of 5 runs of 2,000 calls.
fn alone_ns(k: &Key) -> Option<f64> {
    if k.op != "gemm" {
        return None;
    }
    let mut rng = StdRng::seed_from_u64(1);
    let mut r =
        |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let (m, n, p) = (k.m, k.n, k.p);
    let (a, b, bias, gate) = (r(m * p), r(p * n), r(m.max(n)), r(m * n));
    let rhs = match k.rhs {
        "col" => Rhs::colmajor(&b, p),
        "tr" => Rhs::transposed(&b, n),
        _ => return None,
    };
    let ep = match k.ep {
        "bias-relu" => Epilogue::BiasRelu(&bias[..m]),
        "relu-gate" => Epilogue::ReluGate(&gate),
        "col-bias-relu" => Epilogue::ColumnBiasRelu(&bias[..n]),
        _ => Epilogue::None,
    };
    let mut out = vec![0.0f32; m * n];
    let reps = 2_000;
    let best = (0..5)
        .map(|_| {
            let t0 = cpu_ns();
            for _ in 0..reps {
                let ops = Operands::new(m, n, p, std::hint::black_box(&a), rhs);
                gemm::gemm_with_ep(gemm::current(), ops, &mut out, ep);
                std::hint::black_box(&mut out);
            }
            (cpu_ns() - t0) / reps as f64
        })
        .fold(f64::INFINITY, f64::min);
    Some(best)
}
