"""The JAX peer of `learner bench` (scripts/bench.sh runs it in a venv it makes).

A CleanRL-style DDPG update (cleanrl's ddpg_continuous_action_jax.py: critic loss on the TD
target of the target networks, actor loss -Q(s, actor(s)), Adam, Polyak averaging), jit-compiled,
with this project's networks and hyper-parameters (common/src/ddpg.rs's DdpgConfig defaults):
actor 2-64-64-2 ReLU/tanh, critic 4-64-64-1 ReLU, actor lr 1e-4, critic lr 1e-3, gamma 0.99,
tau 0.01, batch 64, on a replay buffer of random transitions. One thread (XLA's CPU client
set to one thread before jax is imported). Timed two ways: the jitted update called from a
Python loop that samples each minibatch with numpy (as CleanRL's training loop does), and
`--scan` updates inside one `lax.scan` (sampling on device), no Python between updates.
Prints one JSON line: updates per second of each, best of --trials.
"""

import argparse
import json
import os
import time

os.environ.setdefault(
    "XLA_FLAGS",
    "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

GAMMA, TAU, BATCH = 0.99, 0.01, 64


def mlp_init(key, sizes, final_init=3e-3):
    params = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        key, k1, k2 = jax.random.split(key, 3)
        last = i == len(sizes) - 2
        bound = final_init if last else 1.0 / np.sqrt(n_in)
        w = jax.random.uniform(k1, (n_in, n_out), minval=-bound, maxval=bound)
        b = jax.random.uniform(k2, (n_out,), minval=-bound, maxval=bound)
        params.append((w, b))
    return params


def mlp(params, x, out):
    for w, b in params[:-1]:
        x = jax.nn.relu(x @ w + b)
    w, b = params[-1]
    return out(x @ w + b)


def actor(p, s):
    return mlp(p, s, jnp.tanh)


def critic(p, s, a):
    return mlp(p, jnp.concatenate([s, a], axis=-1), lambda x: x)[..., 0]


def make_update(actor_opt, critic_opt):
    def update(state, batch):
        ap, cp, tap, tcp, aos, cos = state
        s, a, r, s2, done = batch
        q_next = critic(tcp, s2, actor(tap, s2))
        target = r + GAMMA * (1.0 - done) * q_next

        def critic_loss(cp):
            return jnp.mean((critic(cp, s, a) - target) ** 2)

        cl, cg = jax.value_and_grad(critic_loss)(cp)
        cu, cos = critic_opt.update(cg, cos)
        cp = optax.apply_updates(cp, cu)

        def actor_loss(ap):
            return -jnp.mean(critic(cp, s, actor(ap, s)))

        al, ag = jax.value_and_grad(actor_loss)(ap)
        au, aos = actor_opt.update(ag, aos)
        ap = optax.apply_updates(ap, au)
        tap = optax.incremental_update(ap, tap, TAU)
        tcp = optax.incremental_update(cp, tcp, TAU)
        return (ap, cp, tap, tcp, aos, cos), (cl, al)

    return update


def main():
    ap_ = argparse.ArgumentParser()
    ap_.add_argument("--updates", type=int, default=5000)
    ap_.add_argument("--scan", type=int, default=1000)
    ap_.add_argument("--replay", type=int, default=100_000)
    ap_.add_argument("--trials", type=int, default=3)
    args = ap_.parse_args()

    rng = np.random.default_rng(0)
    n = args.replay
    s = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    buf = (
        s,
        rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        -rng.uniform(0, 50, n).astype(np.float32),
        s.copy(),
        (rng.uniform(0, 1, n) < 0.01).astype(np.float32),
    )
    key = jax.random.PRNGKey(0)
    k1, k2 = jax.random.split(key)
    ap = mlp_init(k1, [2, 64, 64, 2])
    cp = mlp_init(k2, [4, 64, 64, 1])
    actor_opt, critic_opt = optax.adam(1e-4), optax.adam(1e-3)
    state = (ap, cp, ap, cp, actor_opt.init(ap), critic_opt.init(cp))
    update = make_update(actor_opt, critic_opt)
    step = jax.jit(update)

    def sample():
        idx = rng.integers(0, n, BATCH)
        return tuple(x[idx] for x in buf)

    # the Python loop (CleanRL's): numpy sampling, then the jitted update
    state, out = step(state, sample())
    jax.block_until_ready(out)
    loop_best = 0.0
    for _ in range(args.trials):
        t = time.perf_counter()
        for _ in range(args.updates):
            state, out = step(state, sample())
        jax.block_until_ready(out)
        loop_best = max(loop_best, args.updates / (time.perf_counter() - t))

    # one lax.scan of --scan updates, sampling on device
    dev = tuple(jnp.asarray(x) for x in buf)

    @jax.jit
    def scan(state, key):
        def body(state, k):
            idx = jax.random.randint(k, (BATCH,), 0, n)
            return update(state, tuple(x[idx] for x in dev))

        return jax.lax.scan(body, state, jax.random.split(key, args.scan))

    state, out = scan(state, key)
    jax.block_until_ready(out)
    scan_best = 0.0
    for i in range(args.trials):
        t = time.perf_counter()
        state, out = scan(state, jax.random.PRNGKey(i + 1))
        jax.block_until_ready(out)
        scan_best = max(scan_best, args.scan / (time.perf_counter() - t))
    print(
        json.dumps(
            {
                "python_loop_updates_per_s": loop_best,
                "scan_updates_per_s": scan_best,
                "scan_length": args.scan,
                "batch": BATCH,
                "jax": jax.__version__,
                "threads": 1,
                "how": "the CleanRL-style DDPG update (optax Adam) jit-compiled (jax.jit), "
                "XLA's CPU client on one thread (XLA_FLAGS); timed called from a Python loop "
                f"that samples with numpy, and as {args.scan} updates inside one lax.scan "
                f"(sampling on device); best of {args.trials} trial(s) of each",
            }
        )
    )


if __name__ == "__main__":
    main()
