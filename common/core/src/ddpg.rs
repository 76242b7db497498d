//! DDPG (Lillicrap et al.; the method's Algorithms 5/7) on the hand-written [`Mlp`]:
//! an actor `mu(s)` with a tanh output (the action box is `[-1, 1]^2`, so no rescaling), a
//! critic `Q(s, a)` on the concatenated input, target copies of both, Polyak averaging with
//! `tau`, the TD target `r + gamma (1 - d) Q'(s', mu'(s'))` where `d` is 1 only on termination,
//! a mean-squared critic loss and actor ascent on `Q(s, mu(s))`.

use crate::nn::{Activation, Adam, AdamConfig, BackpropWs, InferWs, Mlp, MlpTape};
use crate::replay::Batch;
use nalgebra::DMatrix;
use rand::Rng;
use serde::{Deserialize, Serialize};

pub use crate::domain::{ACTION_DIM, STATE_DIM};

/// DDPG hyper-parameters; defaults as OpenAI baselines' DDPG (the method's implementation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DdpgConfig {
    /// Hidden layer widths of both actor and critic. Default `[64, 64]`.
    pub hidden: Vec<usize>,
    /// Actor learning rate. Default 1e-4.
    pub actor_lr: f64,
    /// Critic learning rate. Default 1e-3.
    pub critic_lr: f64,
    /// Discount. Default 0.99.
    pub gamma: f64,
    /// Polyak rate of the target networks. Default 0.01.
    pub tau: f64,
    /// Minibatch size. Default 64.
    pub batch_size: usize,
    /// Replay capacity. Default 1,000,000.
    pub replay_capacity: usize,
    /// Rewards are multiplied by this before the TD target. Default 1.0.
    pub reward_scale: f64,
    /// L2 penalty on the critic's hidden weights (baselines: 1e-2). Default 0: the method's
    /// rewards are large and unnormalised, where the penalty drags Q toward 0.
    pub critic_l2: f64,
    /// Bound of the uniform initialisation of both final layers. Default 3e-3.
    pub final_init: f64,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        DdpgConfig {
            hidden: vec![64, 64],
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            gamma: 0.99,
            tau: 0.01,
            batch_size: 64,
            replay_capacity: 1_000_000,
            reward_scale: 1.0,
            critic_l2: 0.0,
            final_init: 3e-3,
        }
    }
}

/// Losses of one update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateLosses {
    pub critic_loss: f64,
    pub actor_loss: f64,
}

/// Reused buffers so an update allocates (almost) nothing.
#[derive(Clone, Debug, Default)]
struct Scratch {
    critic_in: DMatrix<f32>,
    target_in: DMatrix<f32>,
    actor_tape: MlpTape<f32>,
    critic_tape: MlpTape<f32>,
    /// mu'(s') and Q'(s', mu'(s')), `(2, batch)` and `(1, batch)`: the targets are never
    /// backpropagated, so they run without a tape.
    target_action: DMatrix<f32>,
    target_q: DMatrix<f32>,
    /// Q(s, mu(s)), `(1, batch)`.
    q_pi: DMatrix<f32>,
    infer_ws: InferWs<f32>,
    critic_grads: Vec<f32>,
    actor_grads: Vec<f32>,
    /// dL/dQ of the critic loss, then dL/dQ of the actor loss, `(1, batch)`.
    grad_q: DMatrix<f32>,
    /// dQ/da for the actor, `(ACTION_DIM, batch)`.
    grad_action: DMatrix<f32>,
    /// One backpropagation workspace per network: its top buffer takes the output's shape
    /// (`(1, batch)` for the critic, `(2, batch)` for the actor), so a shared one would be
    /// reallocated twice per update.
    critic_ws: BackpropWs<f32>,
    actor_ws: BackpropWs<f32>,
}

/// Actor, critic, their targets and optimisers. Serialisable for checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Ddpg {
    pub config: DdpgConfig,
    /// `[2] -> hidden -> [2]`, ReLU hidden, tanh output.
    pub actor: Mlp<f32>,
    /// `[2 + 2] -> hidden -> [1]`, ReLU hidden, identity output.
    pub critic: Mlp<f32>,
    pub target_actor: Mlp<f32>,
    pub target_critic: Mlp<f32>,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    /// Gradient updates done.
    pub updates: u64,
    #[serde(skip)]
    scratch: Scratch,
}

pub fn actor_sizes(config: &DdpgConfig) -> Vec<usize> {
    let mut s = vec![STATE_DIM];
    s.extend(&config.hidden);
    s.push(ACTION_DIM);
    s
}

/// An actor network of the configured architecture (zero weights), for loading published weights.
pub fn new_actor(config: &DdpgConfig) -> Mlp<f32> {
    Mlp::new(&actor_sizes(config), Activation::Relu, Activation::Tanh)
}

impl Ddpg {
    pub fn new(config: DdpgConfig, rng: &mut impl Rng) -> Self {
        let mut actor = new_actor(&config);
        actor.init_ddpg(config.final_init, rng);
        let mut critic_sizes = vec![STATE_DIM + ACTION_DIM];
        critic_sizes.extend(&config.hidden);
        critic_sizes.push(1);
        let mut critic = Mlp::new(&critic_sizes, Activation::Relu, Activation::Identity);
        critic.init_ddpg(config.final_init, rng);
        let actor_opt = Adam::new(actor.num_params(), AdamConfig::with_lr(config.actor_lr));
        let critic_opt = Adam::new(critic.num_params(), AdamConfig::with_lr(config.critic_lr));
        Ddpg {
            target_actor: actor.clone(),
            target_critic: critic.clone(),
            actor,
            critic,
            actor_opt,
            critic_opt,
            config,
            updates: 0,
            scratch: Scratch::default(),
        }
    }

    /// The greedy action `mu(s)` for one scaled state (tanh keeps it inside the box).
    pub fn act(&self, scaled_state: [f32; 2]) -> [f32; 2] {
        act_with(&self.actor, scaled_state)
    }

    /// One DDPG update on a minibatch of scaled states.
    pub fn update(&mut self, batch: &Batch) -> UpdateLosses {
        let b = batch.len();
        let cfg = &self.config;
        let (gamma, reward_scale) = (cfg.gamma as f32, cfg.reward_scale as f32);
        let s = &mut self.scratch;

        // Critic target: y = r + gamma (1 - d) Q'(s', mu'(s')).
        self.target_actor
            .infer_into(&batch.next_states, &mut s.target_action, &mut s.infer_ws);
        stack_into(&mut s.target_in, &batch.next_states, &s.target_action);
        self.target_critic
            .infer_into(&s.target_in, &mut s.target_q, &mut s.infer_ws);
        let q_next = s.target_q.as_slice();

        // Critic: minimise mean (Q(s, a) - y)^2.
        stack_into(&mut s.critic_in, &batch.states, &batch.actions);
        self.critic.forward_into(&s.critic_in, &mut s.critic_tape);
        let q = s.critic_tape.output().as_slice();
        if s.grad_q.shape() != (1, b) {
            s.grad_q = DMatrix::zeros(1, b);
        }
        // the errors, their squares summed in order in f64, then dL/dQ = 2 err / b: three
        // loops over slices, so that the element-wise two are vectorised (the in-order sum
        // kept the single loop scalar, a division per sample)
        let errs = s.grad_q.as_mut_slice();
        let (r, d) = (&batch.rewards[..b], &batch.terminated[..b]);
        let inputs = r.iter().zip(d).zip(&q_next[..b]).zip(&q[..b]);
        for (e, (((&r, &d), &q_next), &q)) in errs.iter_mut().zip(inputs) {
            let target = reward_scale * r + gamma * (1.0 - d) * q_next;
            *e = q - target;
        }
        let sq_sum = errs
            .iter()
            .fold(0.0f64, |l, &e| l + (e as f64) * (e as f64));
        let critic_loss = sq_sum / b as f64;
        for g in errs.iter_mut() {
            *g = 2.0 * *g / b as f32;
        }
        s.critic_grads.resize(self.critic.num_params(), 0.0);
        self.critic.param_grad_ws(
            &s.critic_tape,
            &s.grad_q,
            &mut s.critic_grads,
            &mut s.critic_ws,
        );
        if cfg.critic_l2 > 0.0 {
            add_l2_hidden(&self.critic, cfg.critic_l2 as f32, &mut s.critic_grads);
        }
        // the target critic's soft update rides on the step's pass (nothing reads it again in
        // this update)
        self.critic_opt.step_mlp_polyak(
            &mut self.critic,
            &s.critic_grads,
            &mut self.target_critic,
            cfg.tau,
        );

        // Actor: maximise mean Q(s, mu(s)) through the updated critic (dQ/da only, so the
        // critic runs without a tape).
        self.actor.forward_into(&batch.states, &mut s.actor_tape);
        stack_into(&mut s.critic_in, &batch.states, s.actor_tape.output());
        // over the slice: nalgebra's `fill` walks a strided iterator, two elements a step
        s.grad_q.as_mut_slice().fill(-1.0 / b as f32);
        let grad_in =
            self.critic
                .infer_input_grad(&s.critic_in, &s.grad_q, &mut s.q_pi, &mut s.infer_ws);
        let actor_loss = -s.q_pi.as_slice().iter().map(|&v| v as f64).sum::<f64>() / b as f64;
        if s.grad_action.shape() != (ACTION_DIM, b) {
            s.grad_action = DMatrix::zeros(ACTION_DIM, b);
        }
        assert_eq!(grad_in.shape(), (STATE_DIM + ACTION_DIM, b));
        // dQ/da: the action rows of each column (fixed lengths: no per-column memcpy call, no
        // strided view)
        let cols = s.grad_action.as_mut_slice().chunks_exact_mut(ACTION_DIM);
        for (dst, col) in cols.zip(grad_in.as_slice().chunks_exact(STATE_DIM + ACTION_DIM)) {
            let src: &[f32; ACTION_DIM] = col[STATE_DIM..].try_into().expect("action rows");
            <&mut [f32; ACTION_DIM]>::try_from(dst)
                .expect("action rows")
                .copy_from_slice(src);
        }
        s.actor_grads.resize(self.actor.num_params(), 0.0);
        self.actor.param_grad_ws(
            &s.actor_tape,
            &s.grad_action,
            &mut s.actor_grads,
            &mut s.actor_ws,
        );
        self.actor_opt.step_mlp_polyak(
            &mut self.actor,
            &s.actor_grads,
            &mut self.target_actor,
            cfg.tau,
        );
        self.updates += 1;
        UpdateLosses {
            critic_loss,
            actor_loss,
        }
    }

    /// Whether every parameter of the trained networks is finite.
    pub fn is_finite(&self) -> bool {
        [&self.actor, &self.critic].iter().all(|m| {
            m.layers
                .iter()
                .all(|l| l.w.iter().chain(l.b.iter()).all(|v| v.is_finite()))
        })
    }

    /// Floating-point operations of one update (2 per multiply-add), for benchmarks.
    pub fn flops_per_update(&self) -> f64 {
        let macs = |m: &Mlp<f32>| {
            m.layers
                .iter()
                .map(|l| (l.w.nrows() * l.w.ncols()) as f64)
                .sum::<f64>()
        };
        let (a, c) = (macs(&self.actor), macs(&self.critic));
        let b = self.config.batch_size as f64;
        // Target: actor' + critic' forward. Critic: forward + backward (weights and inputs).
        // Actor: actor forward + critic forward + critic input grad + actor backward.
        let per_sample = (a + c) + 3.0 * c + (a + c + c + 2.0 * a);
        2.0 * b * per_sample
    }
}

/// The greedy action of an actor network for one scaled state.
pub fn act_with(actor: &Mlp<f32>, scaled_state: [f32; 2]) -> [f32; 2] {
    let x = DMatrix::from_column_slice(STATE_DIM, 1, &scaled_state);
    let y = actor.predict(&x);
    [y[(0, 0)], y[(1, 0)]]
}

/// `out = [top; bottom]` (rows stacked), reusing `out`'s buffer.
fn stack_into(out: &mut DMatrix<f32>, top: &DMatrix<f32>, bottom: &DMatrix<f32>) {
    let (rt, rb, b) = (top.nrows(), bottom.nrows(), top.ncols());
    assert_eq!(bottom.ncols(), b);
    if out.shape() != (rt + rb, b) {
        *out = DMatrix::zeros(rt + rb, b);
    }
    let (t, bo) = (top.as_slice(), bottom.as_slice());
    // DDPG's 2 + 2 rows with lengths known at compile time: a `copy_from_slice` of a length
    // known only at run time is a call to memcpy per column
    if (rt, rb) == (STATE_DIM, ACTION_DIM) {
        stack_fixed::<STATE_DIM, ACTION_DIM>(out.as_mut_slice(), t, bo);
        return;
    }
    for (j, col) in out.as_mut_slice().chunks_exact_mut(rt + rb).enumerate() {
        col[..rt].copy_from_slice(&t[j * rt..(j + 1) * rt]);
        col[rt..].copy_from_slice(&bo[j * rb..(j + 1) * rb]);
    }
}

/// [`stack_into`]'s loop for `T` top and `B` bottom rows.
fn stack_fixed<const T: usize, const B: usize>(out: &mut [f32], top: &[f32], bottom: &[f32]) {
    let cols = out
        .chunks_exact_mut(T + B)
        .zip(top.chunks_exact(T))
        .zip(bottom.chunks_exact(B));
    for ((col, t), b) in cols {
        let (ct, cb) = col.split_at_mut(T);
        <&mut [f32; T]>::try_from(ct)
            .expect("T rows")
            .copy_from_slice(t);
        <&mut [f32; B]>::try_from(cb)
            .expect("B rows")
            .copy_from_slice(b);
    }
}

/// Add `lambda * w` to the gradients of every weight matrix but the output layer's.
fn add_l2_hidden(net: &Mlp<f32>, lambda: f32, grads: &mut [f32]) {
    let mut o = 0;
    let last = net.layers.len() - 1;
    for (l, layer) in net.layers.iter().enumerate() {
        let n = layer.w.len();
        if l != last {
            for (g, &w) in grads[o..o + n].iter_mut().zip(layer.w.as_slice()) {
                *g += lambda * w;
            }
        }
        o += n + layer.b.len();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::{ReplayBuffer, Transition};
    use rand::SeedableRng;

    fn filled_buffer(n: usize, rng: &mut impl Rng) -> ReplayBuffer {
        let mut buf = ReplayBuffer::new(1000);
        for _ in 0..n {
            let s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            buf.push(&Transition {
                state: s,
                action: a,
                reward: -(s[0] * s[0] + s[1] * s[1]) + a[0],
                next_state: [s[0] + 0.1 * a[0], s[1] + 0.1 * a[1]],
                terminated: rng.random_bool(0.1),
            });
        }
        buf
    }

    /// The critic's gradient w.r.t. its input, in f64, matches central differences; this is
    /// the dQ/da the actor update uses.
    #[test]
    fn critic_input_gradient_matches_finite_differences() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let ddpg = Ddpg::new(
            DdpgConfig {
                final_init: 0.5,
                ..Default::default()
            },
            &mut rng,
        );
        let critic = ddpg.critic.cast::<f64>();
        let x = DMatrix::from_fn(4, 5, |_, _| rng.random_range(-1.0..1.0));
        let tape = critic.forward(&x);
        let gin = critic.input_grad(&tape, &DMatrix::from_element(1, 5, 1.0));
        let h = 1e-6;
        for j in 0..5 {
            for i in 0..4 {
                let mut xp = x.clone();
                xp[(i, j)] += h;
                let mut xm = x.clone();
                xm[(i, j)] -= h;
                let num = (critic.predict(&xp)[(0, j)] - critic.predict(&xm)[(0, j)]) / (2.0 * h);
                let err = (num - gin[(i, j)]).abs() / num.abs().max(gin[(i, j)].abs()).max(1e-3);
                assert!(
                    err < 1e-6,
                    "dQ/dx[{i},{j}]: analytic {} numeric {num}",
                    gin[(i, j)]
                );
            }
        }
    }

    #[test]
    fn critic_regresses_to_td_targets_and_actor_ascends_q() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let buf = filled_buffer(500, &mut rng);
        let mut ddpg = Ddpg::new(
            DdpgConfig {
                gamma: 0.0,
                ..Default::default()
            },
            &mut rng,
        );
        // gamma 0: the critic regresses on the reward itself; its loss must fall.
        let first = ddpg.update(&buf.sample(64, &mut rng)).critic_loss;
        let mut last = first;
        for _ in 0..2000 {
            last = ddpg.update(&buf.sample(64, &mut rng)).critic_loss;
        }
        assert!(last < 0.2 * first, "critic loss {first} -> {last}");
        // The reward grows with a[0]: the actor learns to push a[0] toward +1.
        let a = ddpg.act([0.2, -0.3]);
        assert!(a[0] > 0.5, "actor did not ascend Q: {a:?}");
        assert!(ddpg.is_finite());
        assert_eq!(ddpg.updates, 2001);
    }

    /// A training step gives the same bits on every product kernel this CPU has (the
    /// portable fallback included), so runs reproduce across x86_64 machines.
    #[test]
    fn updates_are_bitwise_the_same_on_every_kernel() {
        let run = |kernel| {
            crate::gemm::with_kernel(kernel, || {
                let mut rng = rand::rngs::StdRng::seed_from_u64(8);
                let buf = filled_buffer(300, &mut rng);
                let mut ddpg = Ddpg::new(DdpgConfig::default(), &mut rng);
                let losses: Vec<_> = (0..30)
                    .map(|_| ddpg.update(&buf.sample(64, &mut rng)))
                    .map(|l| (l.critic_loss.to_bits(), l.actor_loss.to_bits()))
                    .collect();
                let params: Vec<u32> = [&ddpg.actor, &ddpg.critic, &ddpg.target_critic]
                    .iter()
                    .flat_map(|m| m.flat_params())
                    .map(f32::to_bits)
                    .collect();
                (losses, params)
            })
        };
        let reference = run(crate::gemm::Kernel::Portable);
        for &k in crate::gemm::available() {
            assert!(
                run(k) == reference,
                "{k:?} differs from the portable kernel"
            );
        }
    }

    #[test]
    fn terminated_transitions_do_not_bootstrap() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut ddpg = Ddpg::new(
            DdpgConfig {
                final_init: 0.5,
                ..Default::default()
            },
            &mut rng,
        );
        // Make the target critic predict a large constant so bootstrapping is visible.
        let last = ddpg.target_critic.layers.len() - 1;
        ddpg.target_critic.layers[last].b[0] = 100.0;
        let mut buf = ReplayBuffer::new(10);
        let t = |terminated| Transition {
            state: [0.1, 0.1],
            action: [0.0, 0.0],
            reward: 1.0,
            next_state: [0.2, 0.2],
            terminated,
        };
        buf.push(&t(true));
        let terminal = buf.sample(1, &mut rng);
        let mut fresh = ddpg.clone();
        let q0 = fresh
            .critic
            .predict(&DMatrix::from_column_slice(4, 1, &[0.1, 0.1, 0.0, 0.0]))[(0, 0)]
            as f64;
        let loss_terminal = fresh.update(&terminal).critic_loss;
        assert!((loss_terminal - (q0 - 1.0).powi(2)).abs() < 1e-3 * loss_terminal.max(1.0));
        let mut buf2 = ReplayBuffer::new(10);
        buf2.push(&t(false));
        let loss_boot = ddpg.update(&buf2.sample(1, &mut rng)).critic_loss;
        assert!(
            loss_boot > 50.0 * loss_terminal.max(1.0),
            "bootstrapped target should include ~99: {loss_boot}"
        );
    }

    #[test]
    fn flops_count_is_positive_and_scales_with_batch() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let a = Ddpg::new(DdpgConfig::default(), &mut rng).flops_per_update();
        let b = Ddpg::new(
            DdpgConfig {
                batch_size: 128,
                ..Default::default()
            },
            &mut rng,
        )
        .flops_per_update();
        assert!((b / a - 2.0).abs() < 1e-12);
    }
}
