//! `learner bench --count PATH`: one CPU-bound path that does not wait, run a fixed number of
//! times inside [`counted`], for `valgrind --tool=callgrind --toggle-collect=*counted*` to
//! count its instructions (tests/instruction_counts.rs, the CI gate; committed counts in
//! docs/instruction-counts.json). Setup (filling a replay, building the networks) runs outside
//! `counted`, so only the path itself is counted. Everything is seeded: the same build counts
//! the same instructions on any load.

use anyhow::{bail, Result};
use common::ddpg::{new_actor, DdpgConfig};
use common::domain::Domain;
use common::explore::{stream, Method, Purpose};
use common::mdn::{Mdn, MdnConfig};
use common::nn::{Adam, MlpTape};
use common::replay::Transition;
use common::train::{ActorCore, ActorRun, Learner, NoPrior, TrainConfig};
use nalgebra::DMatrix;
use rand::Rng;

/// The paths, each with how many times it runs inside [`counted`].
pub const PATHS: [(&str, u32); 5] = [
    ("ddpg-update", 10),
    ("mdn-train-step", 10),
    ("mdn-samples-64", 10),
    ("env-steps-64", 10),
    ("actor-step-64", 10),
];

/// What callgrind counts: `f` run `reps` times (never inlined, so its name stays a symbol).
#[inline(never)]
pub fn counted<F: FnMut()>(reps: u32, mut f: F) {
    for _ in 0..reps {
        f();
    }
}

pub fn run(path: &str) -> Result<()> {
    let Some(&(_, reps)) = PATHS.iter().find(|(p, _)| *p == path) else {
        let names: Vec<&str> = PATHS.iter().map(|(p, _)| *p).collect();
        bail!("--count {path}: no such path (one of {})", names.join(", "));
    };
    let mut rng = stream(0, Purpose::Actor, 0);
    match path {
        "ddpg-update" => ddpg_update(reps, &mut rng)?,
        "mdn-train-step" => mdn_train_step(reps, &mut rng),
        "mdn-samples-64" => {
            let mdn = Mdn::new(2, 2, &MdnConfig::default(), &mut rng);
            let xs = DMatrix::<f32>::from_fn(2, 64, |_, _| rng.random_range(-1.0..1.0));
            let seeds: Vec<u64> = (0..64).collect();
            counted(reps, || {
                std::hint::black_box(mdn.sample_batch(&xs, &seeds));
            });
        }
        "env-steps-64" => {
            let d = Domain::cross();
            let tasks: Vec<_> = (0..64).map(|_| d.sample_task(&mut rng)).collect();
            let actions: Vec<[f64; 2]> = (0..64)
                .map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
                .collect();
            counted(reps, || {
                for (t, a) in tasks.iter().zip(&actions) {
                    let _ = std::hint::black_box(d.step(t.start, *a, t.goal, 0));
                }
            });
        }
        _ => actor_step(reps)?,
    }
    println!("{}", serde_json::json!({"path": path, "reps": reps}));
    Ok(())
}

/// The learner process's update ([`Learner::train_one`]) on a filled replay.
fn ddpg_update(reps: u32, rng: &mut impl Rng) -> Result<()> {
    let mut config = TrainConfig::new(Domain::cross(), Method::Ddpg, 1, 0);
    config.ddpg.replay_capacity = 4096;
    let mut learner = Learner::new(&config);
    for _ in 0..4096 {
        let s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        learner.replay.push(&Transition {
            state: s,
            action: [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)],
            reward: -rng.random_range(0.0..50.0f32),
            next_state: s,
            terminated: false,
        });
    }
    learner.train_one()?;
    let mut result = Ok(());
    counted(reps, || {
        if let Err(e) = learner.train_one() {
            result = Err(e);
        }
    });
    result.map(|_| ())
}

/// One minibatch step of the MDN's training: NLL and gradients, then Adam (mdn/fit.rs's loop).
fn mdn_train_step(reps: u32, rng: &mut impl Rng) {
    let cfg = MdnConfig::default();
    let mut mdn = Mdn::new(2, 2, &cfg, rng);
    let b = cfg.fit_config().batch_size;
    let xb = DMatrix::<f32>::from_fn(2, b, |_, _| rng.random_range(-1.0..1.0));
    let yb = DMatrix::<f32>::from_fn(2, b, |_, _| rng.random_range(-1.0..1.0));
    let mut adam = Adam::new(mdn.num_params(), cfg.adam);
    let mut grads = vec![0.0f32; mdn.num_params()];
    let mut tape = MlpTape::new();
    counted(reps, || {
        mdn.nll_and_grad_masked_into(&xb, &yb, &mut tape, &mut grads, false);
        adam.step_mlp(&mut mdn.body, &grads);
    });
}

/// One round of the actor's loop with 64 copies (choose, greedy actions, apply), exploring
/// uniformly at eps 0.6, as actors/src/bench.rs times it.
fn actor_step(reps: u32) -> Result<()> {
    let domain = Domain::cross();
    let policy = new_actor(&DdpgConfig::default());
    let run = ActorRun {
        domain: &domain,
        method: Method::Ddpg,
        seed: 7,
        episodes: u64::MAX,
        eps_start: 0.6,
        action_noise: 0.0,
        shield: false,
    };
    let mut core = ActorCore::new(0, 64, &run);
    let mut acted = Vec::with_capacity(64);
    let mut result = Ok(());
    counted(reps, || {
        acted.clear();
        let r = core.act(&policy, 0, 0, 0, &mut NoPrior, &mut acted);
        if let Err(e) = r {
            result = Err(e);
        }
    });
    result
}
