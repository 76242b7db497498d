//! Benchmark figures shared by the bench commands (`learner bench`, `prior bench`, `actor bench`)
//! and by `learner bench --report / --compare`: typed, so that the committed BENCHMARKS.md can
//! be read back and compared figure by figure.
//!
//! - Every figure struct is what its command prints as its last stdout line (JSON) and what a
//!   BENCHMARKS.md section `### kind` lists as `| key | value |` rows.
//! - [`Figures::guarded`] names the figures that must not get worse, with their direction.
//! - `MDNP_BENCH_SLOWDOWN=F` (F ≥ 1) makes the timed sections of `prior bench` take F times as
//!   long (a spin inside the timed region): the tests use it to check that `--compare` catches a
//!   regression.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Environment variable of a deliberate slowdown factor (tests of the comparison).
pub const SLOWDOWN_VAR: &str = "MDNP_BENCH_SLOWDOWN";

/// The slowdown factor of [`SLOWDOWN_VAR`] (1 when unset); a value that is not a finite number
/// ≥ 1 is an error.
pub fn slowdown() -> Result<f64> {
    match std::env::var(SLOWDOWN_VAR) {
        Err(_) => Ok(1.0),
        Ok(v) => {
            let f: f64 = v
                .trim()
                .parse()
                .with_context(|| format!("{SLOWDOWN_VAR}={v:?} is not a number"))?;
            if !(f.is_finite() && f >= 1.0) {
                bail!("{SLOWDOWN_VAR}={v:?} must be a factor >= 1");
            }
            Ok(f)
        }
    }
}

/// Spins until `factor` times the time since `start` has passed (no-op for factor 1): what a
/// timed section `factor` times slower would have measured.
pub fn stretch(start: Instant, factor: f64) {
    if factor > 1.0 {
        let until = start.elapsed().mul_f64(factor);
        while start.elapsed() < until {
            std::hint::spin_loop();
        }
    }
}

/// Whether a larger or a smaller value of a figure is better.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Better {
    Higher,
    Lower,
}

/// One guarded figure: its key, its value (NaN when absent) and its direction.
pub type Guarded = (String, f64, Better);

/// Typed figures of one bench kind.
pub trait Figures: Serialize + for<'de> Deserialize<'de> {
    /// The figures that should not get worse.
    fn guarded(&self) -> Vec<Guarded>;
}

fn g(key: &str, v: f64, b: Better) -> Guarded {
    (key.to_string(), v, b)
}

fn opt(v: Option<f64>) -> f64 {
    v.unwrap_or(f64::NAN)
}

/// `learner bench`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerFigures {
    pub updates_per_s: f64,
    #[serde(default)]
    pub updates_per_s_best_chunk: Option<f64>,
    #[serde(default)]
    pub updates_per_cpu_s: Option<f64>,
    #[serde(default)]
    pub batch: Option<f64>,
    #[serde(default)]
    pub gflops: Option<f64>,
    #[serde(default)]
    pub matmul_peak_gflops_512: Option<f64>,
}

impl Figures for LearnerFigures {
    fn guarded(&self) -> Vec<Guarded> {
        vec![
            g("updates_per_s", self.updates_per_s, Better::Higher),
            g(
                "updates_per_cpu_s",
                opt(self.updates_per_cpu_s),
                Better::Higher,
            ),
        ]
    }
}

/// The batch sizes `prior bench` reports batched figures for: the actor's request sizes with
/// 1, 8 and 64 environment copies.
pub const PRIOR_BATCH_SIZES: [usize; 3] = [1, 8, 64];

/// Batched figures at one request size.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BatchFigures {
    pub batch: usize,
    pub inprocess_samples_per_s: f64,
    pub ipc_samples_per_s: f64,
    /// Median over the rounds of (IPC / in-process) of the same round.
    pub ipc_over_inprocess: f64,
    /// Median over the rounds of (a second in-process timing after the IPC one / the first) of
    /// the same round: the same work timed twice, so how far this machine moves the ratio
    /// above at that moment (1.0 on a steady machine).
    pub inprocess_repeat: f64,
}

/// `prior bench`'s goal for the IPC round trip's p50 (us, one state): at most 3 times the
/// in-process sample's p50 plus 10 us ([`PriorFigures::ipc_p50_goal_us`]).
pub fn prior_ipc_p50_goal_us(inprocess_p50_us: f64) -> f64 {
    3.0 * inprocess_p50_us + 10.0
}

/// `prior bench`'s goal for batched samples per second over IPC
/// ([`PriorFigures::batched_meets_goal`]).
pub const PRIOR_IPC_BATCHED_GOAL_SAMPLES_PER_S: f64 = 200_000.0;

/// `prior bench`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PriorFigures {
    pub inprocess_sample_us_p50: f64,
    #[serde(default)]
    pub inprocess_sample_us_p99: Option<f64>,
    pub inprocess_batched_samples_per_s: f64,
    pub ipc_roundtrip_us_p50: f64,
    #[serde(default)]
    pub ipc_roundtrip_us_p99: Option<f64>,
    pub ipc_batched_samples_per_s: f64,
    #[serde(default)]
    pub ipc_over_inprocess_batched: Option<f64>,
    pub batch: f64,
    #[serde(default)]
    pub components: Option<f64>,
    #[serde(default)]
    pub ipc_over_inprocess_p50: Option<f64>,
    #[serde(default)]
    pub ipc_p50_goal_us: Option<f64>,
    #[serde(default)]
    pub ipc_p50_meets_goal: Option<bool>,
    #[serde(default)]
    pub batched_meets_goal: Option<bool>,
    /// [`BatchFigures::inprocess_repeat`] at `batch`: `ipc_over_inprocess_batched` is not a
    /// difference unless it lies further from 1 than this does.
    #[serde(default)]
    pub inprocess_repeat_batched: Option<f64>,
    /// Per request size ([`PRIOR_BATCH_SIZES`]), flattened as `b{N}_...` keys.
    #[serde(default, flatten)]
    pub sizes: SizeFigures,
}

/// The figures of [`PRIOR_BATCH_SIZES`] as flat keys (BENCHMARKS.md lists one key per row).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SizeFigures {
    #[serde(default)]
    pub b1_inprocess_samples_per_s: Option<f64>,
    #[serde(default)]
    pub b1_ipc_samples_per_s: Option<f64>,
    #[serde(default)]
    pub b1_ipc_over_inprocess: Option<f64>,
    #[serde(default)]
    pub b1_inprocess_repeat: Option<f64>,
    #[serde(default)]
    pub b8_inprocess_samples_per_s: Option<f64>,
    #[serde(default)]
    pub b8_ipc_samples_per_s: Option<f64>,
    #[serde(default)]
    pub b8_ipc_over_inprocess: Option<f64>,
    #[serde(default)]
    pub b8_inprocess_repeat: Option<f64>,
    #[serde(default)]
    pub b64_inprocess_samples_per_s: Option<f64>,
    #[serde(default)]
    pub b64_ipc_samples_per_s: Option<f64>,
    #[serde(default)]
    pub b64_ipc_over_inprocess: Option<f64>,
    #[serde(default)]
    pub b64_inprocess_repeat: Option<f64>,
}

impl SizeFigures {
    /// Sets the figures of one size of [`PRIOR_BATCH_SIZES`] (others are ignored).
    pub fn set(&mut self, f: &BatchFigures) {
        let (a, b, c, d) = match f.batch {
            1 => (
                &mut self.b1_inprocess_samples_per_s,
                &mut self.b1_ipc_samples_per_s,
                &mut self.b1_ipc_over_inprocess,
                &mut self.b1_inprocess_repeat,
            ),
            8 => (
                &mut self.b8_inprocess_samples_per_s,
                &mut self.b8_ipc_samples_per_s,
                &mut self.b8_ipc_over_inprocess,
                &mut self.b8_inprocess_repeat,
            ),
            64 => (
                &mut self.b64_inprocess_samples_per_s,
                &mut self.b64_ipc_samples_per_s,
                &mut self.b64_ipc_over_inprocess,
                &mut self.b64_inprocess_repeat,
            ),
            _ => return,
        };
        *a = Some(f.inprocess_samples_per_s);
        *b = Some(f.ipc_samples_per_s);
        *c = Some(f.ipc_over_inprocess);
        *d = Some(f.inprocess_repeat);
    }
}

impl Figures for PriorFigures {
    fn guarded(&self) -> Vec<Guarded> {
        let s = &self.sizes;
        vec![
            g(
                "inprocess_sample_us_p50",
                self.inprocess_sample_us_p50,
                Better::Lower,
            ),
            g(
                "inprocess_batched_samples_per_s",
                self.inprocess_batched_samples_per_s,
                Better::Higher,
            ),
            g(
                "ipc_roundtrip_us_p50",
                self.ipc_roundtrip_us_p50,
                Better::Lower,
            ),
            g(
                "ipc_batched_samples_per_s",
                self.ipc_batched_samples_per_s,
                Better::Higher,
            ),
            g(
                "b1_inprocess_samples_per_s",
                opt(s.b1_inprocess_samples_per_s),
                Better::Higher,
            ),
            g(
                "b1_ipc_samples_per_s",
                opt(s.b1_ipc_samples_per_s),
                Better::Higher,
            ),
            g(
                "b8_inprocess_samples_per_s",
                opt(s.b8_inprocess_samples_per_s),
                Better::Higher,
            ),
            g(
                "b8_ipc_samples_per_s",
                opt(s.b8_ipc_samples_per_s),
                Better::Higher,
            ),
            g(
                "b64_inprocess_samples_per_s",
                opt(s.b64_inprocess_samples_per_s),
                Better::Higher,
            ),
            g(
                "b64_ipc_samples_per_s",
                opt(s.b64_ipc_samples_per_s),
                Better::Higher,
            ),
        ]
    }
}

/// `actor bench`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorFigures {
    pub policy_envs1_steps_per_s: f64,
    pub policy_envs64_steps_per_s: f64,
    pub prior_inprocess_envs1_steps_per_s: f64,
    pub prior_inprocess_envs64_steps_per_s: f64,
    pub prior_ipc_envs1_steps_per_s: f64,
    pub prior_ipc_envs64_steps_per_s: f64,
    #[serde(default)]
    pub ipc_over_inprocess_envs1: f64,
    #[serde(default)]
    pub ipc_over_inprocess_envs64: f64,
    #[serde(default)]
    pub policy_envs64_over_envs1: f64,
    /// The exploration probability of the prior configurations.
    #[serde(default)]
    pub eps: f64,
    /// The prior model's domain.
    #[serde(default)]
    pub domain: String,
}

impl Figures for ActorFigures {
    fn guarded(&self) -> Vec<Guarded> {
        vec![
            g(
                "policy_envs1_steps_per_s",
                self.policy_envs1_steps_per_s,
                Better::Higher,
            ),
            g(
                "policy_envs64_steps_per_s",
                self.policy_envs64_steps_per_s,
                Better::Higher,
            ),
            g(
                "prior_inprocess_envs1_steps_per_s",
                self.prior_inprocess_envs1_steps_per_s,
                Better::Higher,
            ),
            g(
                "prior_inprocess_envs64_steps_per_s",
                self.prior_inprocess_envs64_steps_per_s,
                Better::Higher,
            ),
            g(
                "prior_ipc_envs1_steps_per_s",
                self.prior_ipc_envs1_steps_per_s,
                Better::Higher,
            ),
            g(
                "prior_ipc_envs64_steps_per_s",
                self.prior_ipc_envs64_steps_per_s,
                Better::Higher,
            ),
        ]
    }
}

/// A fleet run's summary.json, as far as the benchmark uses it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FleetFigures {
    pub transitions: f64,
    pub updates: f64,
    pub wall_s: f64,
}

impl Figures for FleetFigures {
    fn guarded(&self) -> Vec<Guarded> {
        vec![g(
            "env_steps_per_s",
            self.transitions / self.wall_s,
            Better::Higher,
        )]
    }
}

/// States spread over the domain's box (raw coordinates), deterministic: `prior bench`'s pool.
pub fn prior_state_pool(domain: &crate::domain::Domain, n: usize) -> Vec<[f64; 2]> {
    let (lo, hi) = (domain.lo, domain.hi);
    (0..n)
        .map(|i| {
            let u = (i as f64 * 0.618_033_988_75).fract();
            let v = (i as f64 * 0.754_877_666_25).fract();
            [lo + (hi - lo) * u, lo + (hi - lo) * v]
        })
        .collect()
}

/// The `r`-th batch of `b` states from `pool`, its seeds (from seed stream `stream`, request
/// `id`) written into `seeds`: the same for the in-process and the IPC timings.
pub fn prior_request<'p>(
    pool: &'p [[f64; 2]],
    b: usize,
    r: usize,
    stream: u64,
    id: u64,
    seeds: &mut [u64],
) -> &'p [[f64; 2]] {
    for (j, s) in seeds.iter_mut().enumerate() {
        *s = crate::prior_model::derive_seed(stream, id, j as u64);
    }
    let k = (r * b) % (pool.len() - b);
    &pool[k..k + b]
}

/// `prior bench`'s in-process batched timing, and `mdn_priors.bench`'s reference in the same
/// process: `reps` calls of [`PriorModel::sample_batch`] on the requests of `b` states of seed
/// stream 2 (round `round`) from `pool`, in samples per second (`seeds` holds `b` seeds;
/// `slow`: [`slowdown`]).
pub fn time_inprocess_batched(
    model: &crate::prior_model::PriorModel,
    pool: &[[f64; 2]],
    b: usize,
    reps: usize,
    round: usize,
    seeds: &mut [u64],
    slow: f64,
) -> f64 {
    let t = Instant::now();
    for r in 0..reps {
        let states = prior_request(pool, b, r, 2, (round * reps + r) as u64, seeds);
        std::hint::black_box(model.sample_batch(states, seeds));
    }
    stretch(t, slow);
    (reps * b) as f64 / t.elapsed().as_secs_f64()
}

/// The median of `v` (NaN when empty).
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    }
}

// ---------------------------------------------------------------------------------------------
// A prior server child (benchmarks and tests: it knows the prior binary's arguments)
// ---------------------------------------------------------------------------------------------

/// A `prior serve` child process on its own fleet, for benchmarks: stopped (SIGTERM, SIGKILL after 5 s) on
/// [`PriorServeChild::stop`]; killed if dropped before.
pub struct PriorServeChild {
    child: std::process::Child,
}

impl PriorServeChild {
    pub fn spawn(bin: &std::path::Path, model: &std::path::Path, fleet: &str) -> Result<Self> {
        let ready = std::env::temp_dir().join(format!("{fleet}.prior.ready"));
        let _ = std::fs::remove_file(&ready);
        let child = std::process::Command::new(bin)
            .args(["serve", "--model"])
            .arg(model)
            .args(["--fleet", fleet, "--ready-file"])
            .arg(&ready)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .with_context(|| format!("spawning {} serve", bin.display()))?;
        let mut me = PriorServeChild { child };
        let deadline = Instant::now() + std::time::Duration::from_secs(60);
        while !ready.exists() {
            if let Some(status) = me.child.try_wait()? {
                bail!("`prior serve` exited before it was ready: {status}");
            }
            if Instant::now() > deadline {
                bail!("`prior serve` not ready after 60 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let _ = std::fs::remove_file(&ready);
        Ok(me)
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn stop(&mut self) {
        // SIGTERM: iceoryx2's handler makes the serve loop end cleanly (the control channel
        // would need the learner's late-subscriber handshake).
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + std::time::Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        tracing::warn!("`prior serve` did not stop on the control message: killing it");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for PriorServeChild {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The CPUs this process may run on (`sched_getaffinity`), in increasing order.
pub fn allowed_cpus() -> Result<Vec<usize>> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; the call writes at most its size.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        bail!(
            "sched_getaffinity failed: {}",
            std::io::Error::last_os_error()
        );
    }
    // SAFETY: CPU_ISSET reads the set within its bounds.
    Ok((0..libc::CPU_SETSIZE as usize)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect())
}

/// Moves process (or thread) `pid` (0: the calling thread) onto CPU `cpu` alone.
pub fn pin_to_cpu(pid: u32, cpu: usize) -> Result<()> {
    anyhow::ensure!(
        cpu < libc::CPU_SETSIZE as usize,
        "CPU {cpu} is out of range"
    );
    set_affinity(pid, &[cpu], || {
        format!("pinning process {pid} to CPU {cpu}")
    })
}

/// Gives process (or thread) `pid` back the CPUs in `cpus`.
pub fn unpin(pid: u32, cpus: &[usize]) -> Result<()> {
    set_affinity(pid, cpus, || format!("restoring the CPUs of process {pid}"))
}

/// Lets process (or thread) `pid` run on exactly `cpus` (each below `CPU_SETSIZE`); `what`
/// names the step in the error.
fn set_affinity(pid: u32, cpus: &[usize], what: impl Fn() -> String) -> Result<()> {
    // SAFETY: as in allowed_cpus; CPU_SET writes within the set's bounds (cpu < CPU_SETSIZE).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    let rc = unsafe {
        libc::sched_setaffinity(
            pid as libc::pid_t,
            std::mem::size_of::<libc::cpu_set_t>(),
            &set,
        )
    };
    if rc != 0 {
        bail!("{} failed: {}", what(), std::io::Error::last_os_error());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn prior_figures_round_trip_with_flattened_sizes_and_old_files_still_read() {
        let mut f = PriorFigures {
            inprocess_sample_us_p50: 2.0,
            inprocess_batched_samples_per_s: 700_000.0,
            ipc_roundtrip_us_p50: 12.0,
            ipc_batched_samples_per_s: 650_000.0,
            batch: 64.0,
            ..Default::default()
        };
        f.sizes.set(&BatchFigures {
            batch: 8,
            inprocess_samples_per_s: 1.0,
            ipc_samples_per_s: 2.0,
            ipc_over_inprocess: 2.0,
            inprocess_repeat: 0.98,
        });
        let v = serde_json::to_value(&f).unwrap();
        assert_eq!(v["b8_ipc_samples_per_s"], 2.0);
        assert_eq!(v["b8_inprocess_repeat"], 0.98);
        let back: PriorFigures = serde_json::from_value(v).unwrap();
        assert_eq!(back, f);
        // the figures committed before the per-size keys existed
        let old: PriorFigures = serde_json::from_str(
            r#"{"batch":64,"inprocess_batched_samples_per_s":256144,"inprocess_sample_us_p50":2.92,
                "ipc_batched_samples_per_s":262002,"ipc_roundtrip_us_p50":14.0,"ipc_p50_meets_goal":true}"#,
        )
        .unwrap();
        assert_eq!(old.sizes, SizeFigures::default());
        let gd = old.guarded();
        assert!(gd
            .iter()
            .any(|(k, v, b)| k == "ipc_roundtrip_us_p50" && *v == 14.0 && *b == Better::Lower));
        assert!(gd
            .iter()
            .any(|(k, v, _)| k == "b1_ipc_samples_per_s" && v.is_nan()));
    }

    #[test]
    fn stretch_slows_a_section_down_by_the_factor() {
        let t = Instant::now();
        std::thread::sleep(Duration::from_millis(5));
        stretch(t, 3.0);
        assert!(t.elapsed() >= Duration::from_millis(15));
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
    }
}
