//! `scripts/bench.sh --against`: two builds run alternately and judged per figure. An A/A run
//! passes; `MDNP_BENCH_SLOWDOWN` reaches the candidate only, so its learner figures are worse
//! in every round and the script exits 1 naming them. The CI test injects 3x: a round's own
//! noise on a loaded 2-core machine reached 1.5x (learner bench's figures from 6,812 to 11,361
//! updates/s in one run), which once let a 1.5x candidate beat its baseline in one round; the
//! `#[ignore]`d test injects the 1.5x. The CI test gives the script the
//! test's own binaries as the baseline (`--against-bin`); the `#[ignore]`d one builds HEAD in
//! a worktree, as a user runs it (target/bench-against, kept between runs: the first run is a
//! whole release build).

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use support::{bin, fails, ok, repo, s, WorkDir};

/// `scripts/bench.sh --against HEAD` on the learner: with `given` (the test's binaries) as both
/// builds, or (None) as a user runs it, the candidate this tree's release build and the
/// baseline HEAD's, built in the worktree (release builds both: a debug-profile candidate
/// against a release baseline is not an A/A run).
fn bench_against(
    dir: &WorkDir,
    given: Option<&Path>,
    extra: &[&str],
    slowdown: Option<&str>,
) -> Output {
    let mut cmd = Command::new(repo().join("scripts/bench.sh"));
    cmd.args([
        "--against",
        "HEAD",
        "--quick",
        "--kinds",
        "learner",
        "--rounds",
        "3",
    ])
    .args(extra)
    .env("TMPDIR", dir.path());
    match given {
        Some(b) => cmd.env("MDNP_BIN", b).args(["--against-bin", s(b)]),
        None => cmd.env_remove("MDNP_BIN"),
    };
    match slowdown {
        Some(f) => cmd.env("MDNP_BENCH_SLOWDOWN", f),
        None => cmd.env_remove("MDNP_BENCH_SLOWDOWN"),
    };
    cmd.output().expect("running scripts/bench.sh")
}

/// The learner rows of the verdict table: (figure, verdict).
fn verdicts(stdout: &str) -> Vec<(String, String)> {
    stdout
        .lines()
        .filter(|l| l.starts_with("| learner |"))
        .map(|l| {
            let c: Vec<&str> = l.split('|').map(str::trim).collect();
            (c[2].to_string(), c[c.len() - 2].to_string())
        })
        .collect()
}

fn check(given: Option<&Path>, factor: &str) {
    let dir = WorkDir::new("bench-against");
    let same = bench_against(&dir, given, &[], None);
    let table = ok(&same);
    let v = verdicts(&table);
    assert_eq!(v.len(), 2, "updates_per_s and updates_per_cpu_s:\n{table}");
    assert!(v.iter().all(|(_, x)| x == "ok"), "{table}");

    let slow = bench_against(&dir, given, &[], Some(factor));
    let err = fails(&slow);
    let v = verdicts(&String::from_utf8_lossy(&slow.stdout));
    let worse: Vec<&str> = v
        .iter()
        .filter(|(_, x)| x == "WORSE")
        .map(|(f, _)| f.as_str())
        .collect();
    assert!(!worse.is_empty(), "{v:?}");
    for f in worse {
        assert!(
            err.contains(&format!("learner {f}")),
            "{f} not named:\n{err}"
        );
    }
}

#[test]
fn an_aa_run_passes_and_a_slowdown_of_the_candidate_fails_naming_the_figure() {
    let given: PathBuf = bin("learner").parent().unwrap().to_path_buf();
    check(Some(&given), "3");
}

#[test]
#[ignore = "builds HEAD in a worktree (a whole release build): run it with --ignored"]
fn against_head_built_in_a_worktree() {
    check(None, "1.5");
}

#[test]
fn bad_flags_are_one_line_each() {
    let dir = WorkDir::new("bench-against-flags");
    let given: PathBuf = bin("learner").parent().unwrap().to_path_buf();
    let out = bench_against(&dir, Some(&given), &["--rounds", "2"], None);
    assert!(fails(&out).contains("--rounds must be a whole number of at least 3"));
    let out = Command::new(repo().join("scripts/bench.sh"))
        .args(["--against", "no-such-rev-xyz", "--kinds", "learner"])
        .env("MDNP_BIN", bin("learner").parent().unwrap())
        .output()
        .unwrap();
    assert!(fails(&out).contains("--against no-such-rev-xyz is not a commit"));
}
