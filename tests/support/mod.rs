//! Shared helpers for end-to-end tests that run the real workspace binaries.
//!
//! Use from a test file with `mod support;` then `support::bin("prior")`,
//! `support::WorkDir::new("label")`, `support::run(...)`. By role: this file runs the
//! binaries and owns the work folders; `fleet.rs` is the fleet harness ([`Fleet::start`] from
//! a typed [`FleetSpec`]); `files.rs` reads what runs leave.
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
        // `--tests` resolves features as `cargo test --workspace` does (dev-dependencies
        // included), so the binaries link the units the tests were built from instead of a
        // second build of the workspace under other features (scripts/test.sh builds the same).
        cmd.arg("build")
            .arg("--workspace")
            .arg("--bins")
            .arg("--tests")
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
                "`cargo build --workspace --bins --tests` failed:\n{}",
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

/// [`run`] with the arguments of one command line split at white space (the tests' paths have
/// none): `run_line("prior", &format!("collect --domain cross --out {}", s(&csv)))`.
pub fn run_line(name: &str, line: &str) -> Output {
    run(name, line.split_whitespace())
}

/// A path as the text of an argument.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("test paths are UTF-8")
}

/// Stdout as text; panics with both streams when the run failed.
pub fn ok(out: &Output) -> String {
    ok_what(out, "command")
}

/// [`ok`], its panic naming `what` failed.
pub fn ok_what(out: &Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed ({}):\nstdout:\n{}\nstderr:\n{}",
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

mod files;
mod fleet;

#[allow(unused_imports)]
pub use files::*;
#[allow(unused_imports)]
pub use fleet::*;
