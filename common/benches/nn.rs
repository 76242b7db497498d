//! Micro-benchmarks of a layer's products, one DDPG update and MDN sampling:
//! `cargo bench -p common --bench nn` (add a filter such as
//! `-- ddpg` to run a subset). Numbers only; behaviour is asserted by the unit tests.

use common::ddpg::{Ddpg, DdpgConfig};
use common::mdn::{Mdn, MdnConfig};
use common::nn::Linear;
use common::replay::{ReplayBuffer, Transition};
use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn linear(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(0);
    let mut lin = Linear::<f32>::new(64, 64);
    lin.init_uniform(0.125, &mut rng);
    let x = DMatrix::<f32>::from_fn(64, 64, |_, _| rng.random_range(-1.0..1.0));
    let g = DMatrix::<f32>::from_fn(64, 64, |_, _| rng.random_range(-1.0..1.0));
    let mut out = DMatrix::<f32>::zeros(64, 64);
    let mut grp = c.benchmark_group("linear_64x64_batch64");
    // 2 flops per multiply-add
    grp.throughput(Throughput::Elements(2 * 64 * 64 * 64));
    grp.bench_function("forward", |b| {
        b.iter(|| lin.forward_into(black_box(&x), &mut out))
    });
    grp.throughput(Throughput::Elements(2 * 2 * 64 * 64 * 64));
    grp.bench_function("backward", |b| {
        b.iter(|| black_box(lin.backward(black_box(&x), black_box(&g))))
    });
    grp.finish();
}

fn ddpg_update(c: &mut Criterion) {
    let mut grp = c.benchmark_group("ddpg_update");
    for batch in [64usize, 256] {
        let mut rng = StdRng::seed_from_u64(1);
        let mut ddpg = Ddpg::new(
            DdpgConfig {
                batch_size: batch,
                ..DdpgConfig::default()
            },
            &mut rng,
        );
        let mut replay = ReplayBuffer::new(100_000);
        for _ in 0..100_000 {
            let s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            replay.push(&Transition {
                state: s,
                action: [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)],
                reward: -rng.random_range(0.0..50.0f32),
                next_state: s,
                terminated: rng.random_bool(0.01),
            });
        }
        let mut mb = replay.sample(batch, &mut rng);
        grp.throughput(Throughput::Elements(ddpg.flops_per_update() as u64));
        grp.bench_with_input(BenchmarkId::from_parameter(batch), &batch, |b, &batch| {
            b.iter(|| {
                replay.sample_into(batch, &mut rng, &mut mb);
                black_box(ddpg.update(&mb))
            })
        });
    }
    grp.finish();
}

fn mdn_sample(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(2);
    let mdn = Mdn::new(2, 2, &MdnConfig::default(), &mut rng);
    let mut grp = c.benchmark_group("mdn_sample_batch");
    for batch in [1usize, 64] {
        let xs = DMatrix::<f32>::from_fn(2, batch, |_, _| rng.random_range(-1.0..1.0));
        let seeds: Vec<u64> = (0..batch as u64).collect();
        grp.throughput(Throughput::Elements(batch as u64));
        grp.bench_with_input(BenchmarkId::from_parameter(batch), &batch, |b, _| {
            b.iter(|| black_box(mdn.sample_batch(black_box(&xs), &seeds)))
        });
    }
    grp.finish();
}

criterion_group! {
    name = benches;
    // criterion's plots need a font that plotters (as the workspace configures it) lacks here
    config = Criterion::default().without_plots();
    targets = linear, ddpg_update, mdn_sample
}
criterion_main!(benches);
