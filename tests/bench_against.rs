//! `scripts/bench.sh --against`: two builds run alternately and judged per figure. An A/A run
//! passes; `MDNP_BENCH_SLOWDOWN=1.5` reaches the candidate only, so its learner figures are
//! worse in every round and the script exits 1 naming them. The CI test gives the script the
//! test's own binaries as the baseline (`--against-bin`); the `#[ignore]`d one builds HEAD in
//! a worktree, as a user runs it (target/bench-against, kept between runs: the first run is a
//! whole release build).

mod support;

use std::path::PathBuf;
use std::process::{Command, Output};
use support::{bin, fails, ok, repo, s, WorkDir};

fn bench_against(dir: &WorkDir, extra: &[&str], slowdown: Option<&str>) -> Output {
    let bin_dir: PathBuf = bin("learner").parent().unwrap().to_path_buf();
    let mut cmd = Command::new(repo().join("scripts/bench.sh"));
    cmd.args(["--against", "HEAD", "--quick", "--kinds", "learner", "--rounds", "3"])
        .args(extra)
        .env("MDNP_BIN", &bin_dir)
        .env("TMPDIR", dir.path());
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

fn check(extra: &[&str]) {
    let dir = WorkDir::new("bench-against");
    let same = bench_against(&dir, extra, None);
    let table = ok(&same);
    let v = verdicts(&table);
    assert_eq!(v.len(), 2, "updates_per_s and updates_per_cpu_s:\n{table}");
    assert!(v.iter().all(|(_, x)| x == "ok"), "{table}");

    let slow = bench_against(&dir, extra, Some("1.5"));
    let err = fails(&slow);
    let v = verdicts(&String::from_utf8_lossy(&slow.stdout));
    let worse: Vec<&str> = v
        .iter()
        .filter(|(_, x)| x == "WORSE")
        .map(|(f, _)| f.as_str())
        .collect();
    assert!(!worse.is_empty(), "{v:?}");
    for f in worse {
        assert!(err.contains(&format!("learner {f}")), "{f} not named:\n{err}");
    }
}

#[test]
fn an_aa_run_passes_and_a_slowdown_of_the_candidate_fails_naming_the_figure() {
    let given = bin("learner").parent().unwrap().to_path_buf();
    check(&["--against-bin", s(&given)]);
}

#[test]
#[ignore = "builds HEAD in a worktree (a whole release build): run it with --ignored"]
fn against_head_built_in_a_worktree() {
    check(&[]);
}

#[test]
fn bad_flags_are_one_line_each() {
    let dir = WorkDir::new("bench-against-flags");
    let out = bench_against(&dir, &["--rounds", "2"], None);
    assert!(fails(&out).contains("--rounds must be a whole number of at least 3"));
    let out = Command::new(repo().join("scripts/bench.sh"))
        .args(["--against", "no-such-rev-xyz", "--kinds", "learner"])
        .env("MDNP_BIN", bin("learner").parent().unwrap())
        .output()
        .unwrap();
    assert!(fails(&out).contains("--against no-such-rev-xyz is not a commit"));
}
