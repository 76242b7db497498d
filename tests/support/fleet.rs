//! The fleet harness: a fleet started by `scripts/fleet.sh up` from a typed [`FleetSpec`],
//! taken down when its guard drops, and what tests read from it.

use super::{bin, ok, WorkDir};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// What `fleet.sh up` starts. Tests set what they need and take the rest from
/// [`FleetSpec::default`] (cross, ddpg, one actor, 40 episodes, seed 1, free-running).
#[derive(Clone, Debug)]
pub struct FleetSpec<'a> {
    /// `cross`, `pothole` or a domain file's path.
    pub domain: &'a str,
    /// `ddpg` or `cap`.
    pub method: &'a str,
    /// The prior model (needed by `cap`).
    pub prior: Option<&'a str>,
    pub actors: u32,
    pub episodes: u64,
    pub seed: u64,
    pub lockstep: bool,
    /// `--step-cost` (none when absent).
    pub step_cost: Option<&'a str>,
    /// The learner's own flags (after `--`).
    pub learner: &'a [&'a str],
}

impl Default for FleetSpec<'_> {
    fn default() -> Self {
        FleetSpec {
            domain: "cross",
            method: "ddpg",
            prior: None,
            actors: 1,
            episodes: 40,
            seed: 1,
            lockstep: false,
            step_cost: None,
            learner: &[],
        }
    }
}

impl<'a> FleetSpec<'a> {
    /// A `cap` fleet on cross asking `prior`, the rest as [`FleetSpec::default`].
    pub fn cap(prior: &'a str) -> Self {
        FleetSpec {
            method: "cap",
            prior: Some(prior),
            ..FleetSpec::default()
        }
    }

    /// The arguments of `fleet.sh up NAME ...`.
    pub fn args(&self) -> Vec<String> {
        let mut a: Vec<String> = ["--domain", self.domain, "--method", self.method]
            .iter()
            .map(|s| s.to_string())
            .collect();
        if let Some(p) = self.prior {
            a.extend(["--prior".into(), p.into()]);
        }
        a.extend([
            "--actors".into(),
            self.actors.to_string(),
            "--episodes".into(),
            self.episodes.to_string(),
            "--seed".into(),
            self.seed.to_string(),
        ]);
        if self.lockstep {
            a.push("--lockstep".into());
        }
        if let Some(c) = self.step_cost {
            a.extend(["--step-cost".into(), c.into()]);
        }
        if !self.learner.is_empty() {
            a.push("--".into());
            a.extend(self.learner.iter().map(|s| s.to_string()));
        }
        a
    }
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A unique fleet name (fleet names are at most 32 of [A-Za-z0-9_-]).
pub fn fleet_name(label: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{}-{label}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A fleet started by `fleet.sh up`; `fleet.sh down` on drop.
pub struct Fleet {
    pub name: String,
    pub runs: PathBuf,
}

impl Fleet {
    pub fn script(runs: &Path, args: &[&str]) -> Output {
        Fleet::script_env(runs, args, &[])
    }

    /// [`Fleet::script`] with `env` set for the script and what it starts (test hooks).
    pub fn script_env(runs: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
        // Build the binaries once (support::bin) and point the script at them.
        let bin_dir = bin("learner").parent().unwrap().to_path_buf();
        Command::new(repo().join("scripts/fleet.sh"))
            .args(args)
            .env("MDNP_BIN", bin_dir)
            .env("MDNP_RUNS", runs)
            .envs(env.iter().copied())
            .output()
            .expect("running scripts/fleet.sh")
    }

    /// `fleet.sh VERB NAME REST...` with `env` set (test hooks).
    pub fn run_env(&self, verb: &str, rest: &[&str], env: &[(&str, &str)]) -> Output {
        let mut all = vec![verb, self.name.as_str()];
        all.extend_from_slice(rest);
        Fleet::script_env(&self.runs, &all, env)
    }

    /// `fleet.sh up` of `spec`.
    pub fn start(dir: &WorkDir, label: &str, spec: &FleetSpec) -> Fleet {
        let args = spec.args();
        Fleet::up(
            dir,
            label,
            &args.iter().map(String::as_str).collect::<Vec<_>>(),
        )
    }

    /// `fleet.sh up` with raw arguments (for what a [`FleetSpec`] does not say).
    pub fn up(dir: &WorkDir, label: &str, args: &[&str]) -> Fleet {
        let fleet = Fleet {
            name: fleet_name(label),
            runs: dir.join("runs"),
        };
        ok(&fleet.run("up", args));
        fleet
    }

    pub fn run(&self, verb: &str, rest: &[&str]) -> Output {
        let mut all = vec![verb, self.name.as_str()];
        all.extend_from_slice(rest);
        Fleet::script(&self.runs, &all)
    }

    pub fn dir(&self) -> PathBuf {
        self.runs.join(&self.name)
    }

    /// `fleet.sh down`, then no file of the fleet is left in /dev/shm.
    pub fn down_leaving_no_shared_memory(&self) {
        ok(&self.run("down", &[]));
        assert!(
            self.shm_files().is_empty(),
            "left in /dev/shm: {:?}",
            self.shm_files()
        );
    }

    pub fn shm_files(&self) -> Vec<String> {
        let prefix = format!("mdnp_{}.", self.name);
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(&prefix))
                    .collect()
            })
            .unwrap_or_default()
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        let _ = self.run("down", &[]);
    }
}

/// Poll `cond` every 20 ms until it holds; panic with `what` after `secs` seconds.
pub fn wait_until(secs: u64, what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(secs);
    while !cond() {
        assert!(
            std::time::Instant::now() < deadline,
            "timed out after {secs}s waiting for {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

impl Fleet {
    /// Rows of episodes.csv so far (0 while it does not exist).
    pub fn episode_rows(&self) -> usize {
        std::fs::read_to_string(self.dir().join("episodes.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0)
    }

    /// The counters `COMP` writes to `COMP.stats.json` (`learner`: at start and after every
    /// checkpoint; `prior`, `actor-N`: at exit); `Null` while there is none.
    pub fn stats(&self, comp: &str) -> serde_json::Value {
        std::fs::read_to_string(self.dir().join(format!("{comp}.stats.json")))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(serde_json::Value::Null)
    }

    /// The text of `COMP.log` ("" while it does not exist).
    pub fn log(&self, comp: &str) -> String {
        std::fs::read_to_string(self.dir().join(format!("{comp}.log"))).unwrap_or_default()
    }

    /// The exit code fleet.sh's watcher writes to `COMP.exit`, polled for up to `secs` seconds.
    pub fn exit_code(&self, comp: &str, secs: u64) -> i32 {
        let path = self.dir().join(format!("{comp}.exit"));
        let mut code = None;
        wait_until(secs, &format!("{}", path.display()), || {
            code = std::fs::read_to_string(&path)
                .ok()
                .and_then(|t| t.trim().parse().ok());
            code.is_some()
        });
        code.unwrap()
    }

    /// `fleet.sh kill NAME COMP --signal SIG`, asserting it worked.
    pub fn kill(&self, comp: &str, signal: &str) {
        ok(&self.run("kill", &[comp, "--signal", signal]));
    }
}
