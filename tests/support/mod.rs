//! Shared helpers for end-to-end tests that run the real workspace binaries.
//!
//! Use from a test file with `mod support;` then `support::bin("prior")`,
//! `support::WorkDir::new("label")`, `support::run(...)`.
//!
//! Cargo's `CARGO_BIN_EXE_*` only covers the test's own package (this root package has no
//! binaries), so [`bin`] builds every workspace binary once per test process with the same
//! cargo, profile and target directory as the running test, and returns the named binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The target profile directory of the running test: `target/<profile>/deps/<test>` ->
/// `target/<profile>`.
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("test binary has a folder");
    let dir = if deps.file_name().is_some_and(|n| n == "deps") {
        deps.parent().expect("profile folder")
    } else {
        deps
    };
    dir.to_path_buf()
}

fn build_once() -> &'static Result<PathBuf, String> {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    BUILT.get_or_init(|| {
        let profile_dir = profile_dir();
        let profile = profile_dir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("debug")
            .to_string();
        let target_dir = profile_dir.parent().expect("target folder").to_path_buf();
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml");
        let mut cmd = Command::new(&cargo);
        cmd.arg("build")
            .arg("--workspace")
            .arg("--bins")
            .arg("--manifest-path")
            .arg(&manifest)
            .arg("--target-dir")
            .arg(&target_dir);
        match profile.as_str() {
            "debug" => {}
            "release" => {
                cmd.arg("--release");
            }
            other => {
                cmd.arg("--profile").arg(other);
            }
        }
        let out = cmd
            .output()
            .map_err(|e| format!("cannot run {cargo}: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "`cargo build --workspace --bins` failed:\n{}",
                String::from_utf8_lossy(&out.stderr)
            ));
        }
        Ok(profile_dir)
    })
}

/// The path of the workspace binary `name` (e.g. "prior", "learner", "actor"), built once per
/// test process.
pub fn bin(name: &str) -> PathBuf {
    let dir = match build_once() {
        Ok(dir) => dir,
        Err(e) => panic!("{e}"),
    };
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.exists(),
        "binary {} does not exist after building the workspace",
        path.display()
    );
    path
}

/// A fresh, unique working folder under the system temp dir, removed on drop unless the
/// test panicked or `KEEP_TEST_DIRS` is set (then its path is printed for inspection).
pub struct WorkDir {
    path: PathBuf,
}

impl WorkDir {
    pub fn new(label: &str) -> Self {
        use std::sync::atomic::{AtomicU64, Ordering};
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let label: String = label
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let path = std::env::temp_dir().join(format!(
            "mdnp-{label}-{}-{}-{nanos:x}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&path).expect("creating test work dir");
        WorkDir { path }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `self.path().join(rel)`.
    pub fn join(&self, rel: impl AsRef<Path>) -> PathBuf {
        self.path.join(rel)
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if std::thread::panicking() || std::env::var_os("KEEP_TEST_DIRS").is_some() {
            eprintln!("keeping test dir {}", self.path.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Run a binary with arguments to completion, capturing its output.
pub fn run<I, S>(name: &str, args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(bin(name))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {name}: {e}"))
}

/// Stdout as text; panics with both streams when the run failed.
pub fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "command failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Stderr as text; panics unless the run failed with exit code 1 (a clean error, not a
/// panic's 101 or a signal).
pub fn fails(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(1),
        "expected a clean error (exit 1), got {}:\nstderr:\n{stderr}",
        out.status
    );
    assert!(
        !stderr.contains("panicked"),
        "the binary panicked:\n{stderr}"
    );
    stderr
}

// ---------------------------------------------------------------------------------------------
// Fleets (tests/fleet.rs, tests/reliability.rs)
// ---------------------------------------------------------------------------------------------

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
        // Build the binaries once (support::bin) and point the script at them.
        let bin_dir = bin("learner").parent().unwrap().to_path_buf();
        Command::new(repo().join("scripts/fleet.sh"))
            .args(args)
            .env("MDNP_BIN", bin_dir)
            .env("MDNP_RUNS", runs)
            .output()
            .expect("running scripts/fleet.sh")
    }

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

pub fn episodes(path: &Path) -> Vec<csv::StringRecord> {
    csv::Reader::from_path(path)
        .unwrap()
        .records()
        .map(|r| r.unwrap())
        .collect()
}

pub fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

pub fn short_domain(dir: &WorkDir, base: &str, steps: u32) -> String {
    let path = dir.join(format!("{base}-{steps}.toml"));
    std::fs::write(&path, format!("base = \"{base}\"\nmax_steps = {steps}\n")).unwrap();
    path.to_str().unwrap().to_string()
}

/// A tiny cross prior trained in the test.
pub fn tiny_prior(dir: &WorkDir) -> String {
    tiny_prior_for(dir, "cross")
}

/// A tiny prior trained in the test for `domain` (a cross domain or domain file: a model is
/// only served to a fleet of the domain it was trained for).
pub fn tiny_prior_for(dir: &WorkDir, domain: &str) -> String {
    let data = dir.join("cross.csv");
    let model = dir.join("cross.bin");
    ok(&run(
        "prior",
        [
            "collect",
            "--domain",
            domain,
            "--out",
            data.to_str().unwrap(),
            "--pairs",
            "2000",
            "--seed",
            "1",
        ],
    ));
    ok(&run(
        "prior",
        [
            "train",
            "--data",
            data.to_str().unwrap(),
            "--domain",
            domain,
            "--components",
            "2",
            "--out",
            model.to_str().unwrap(),
            "--epochs",
            "3",
        ],
    ));
    model.to_str().unwrap().to_string()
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

/// The episode indices of each actor, in file order.
pub fn episodes_by_actor(rows: &[csv::StringRecord]) -> std::collections::BTreeMap<u32, Vec<u64>> {
    let mut by: std::collections::BTreeMap<u32, Vec<u64>> = Default::default();
    for r in rows {
        by.entry(r[0].parse().unwrap())
            .or_default()
            .push(r[1].parse().unwrap());
    }
    by
}

/// Checks every actor's episodes appear at most once per incarnation, in order: an actor's
/// indices increase strictly, except where a restarted incarnation starts again (at 1, or later
/// when its first episodes were lost with a learner); such restarts may not outnumber
/// `restarts[actor]`. Returns, per actor, (incarnations seen, episode indices missing inside
/// incarnations).
pub fn check_each_episode_once(
    rows: &[csv::StringRecord],
    restarts: &[(u32, usize)],
) -> std::collections::BTreeMap<u32, (usize, u64)> {
    let mut out = std::collections::BTreeMap::new();
    for (actor, eps) in episodes_by_actor(rows) {
        let allowed = restarts
            .iter()
            .find(|(a, _)| *a == actor)
            .map_or(0, |(_, n)| *n);
        let mut incarnations = 1;
        let mut missing = eps[0] - 1;
        for w in eps.windows(2) {
            if w[1] > w[0] {
                missing += w[1] - w[0] - 1;
            } else {
                incarnations += 1;
                missing += w[1] - 1;
                assert!(
                    incarnations <= allowed + 1,
                    "actor {actor}: episode {} after {} is a duplicate ({allowed} restarts): {eps:?}",
                    w[1],
                    w[0]
                );
            }
        }
        out.insert(actor, (incarnations, missing));
    }
    out
}
