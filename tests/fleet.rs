//! End-to-end tests of the fleet: the real `prior`, `learner` and `actor` binaries launched by
//! `scripts/fleet.sh`, each test with its own fleet name and run folder; every fleet is taken
//! down (all children stopped, shared memory removed) when its guard drops.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use support::{ok, WorkDir};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A unique fleet name (fleet names are at most 32 of [A-Za-z0-9_-]).
fn fleet_name(label: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{}-{label}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A fleet started by `fleet.sh up`; `fleet.sh down` on drop.
struct Fleet {
    name: String,
    runs: PathBuf,
}

impl Fleet {
    fn script(runs: &Path, args: &[&str]) -> Output {
        // Build the binaries once (support::bin) and point the script at them.
        let bin_dir = support::bin("learner").parent().unwrap().to_path_buf();
        Command::new(repo().join("scripts/fleet.sh"))
            .args(args)
            .env("MDNP_BIN", bin_dir)
            .env("MDNP_RUNS", runs)
            .output()
            .expect("running scripts/fleet.sh")
    }

    fn up(dir: &WorkDir, label: &str, args: &[&str]) -> Fleet {
        let fleet = Fleet {
            name: fleet_name(label),
            runs: dir.join("runs"),
        };
        ok(&fleet.run("up", args));
        fleet
    }

    fn run(&self, verb: &str, rest: &[&str]) -> Output {
        let mut all = vec![verb, self.name.as_str()];
        all.extend_from_slice(rest);
        Fleet::script(&self.runs, &all)
    }

    fn dir(&self) -> PathBuf {
        self.runs.join(&self.name)
    }

    fn shm_files(&self) -> Vec<String> {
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

fn episodes(path: &Path) -> Vec<csv::StringRecord> {
    csv::Reader::from_path(path)
        .unwrap()
        .records()
        .map(|r| r.unwrap())
        .collect()
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

fn short_domain(dir: &WorkDir, base: &str, steps: u32) -> String {
    let path = dir.join(format!("{base}-{steps}.toml"));
    std::fs::write(&path, format!("base = \"{base}\"\nmax_steps = {steps}\n")).unwrap();
    path.to_str().unwrap().to_string()
}

/// A tiny cross prior trained in the test.
fn tiny_prior(dir: &WorkDir) -> String {
    let data = dir.join("cross.csv");
    let model = dir.join("cross.bin");
    ok(&support::run(
        "prior",
        [
            "collect",
            "--domain",
            "cross",
            "--out",
            data.to_str().unwrap(),
            "--pairs",
            "2000",
            "--seed",
            "1",
        ],
    ));
    ok(&support::run(
        "prior",
        [
            "train",
            "--data",
            data.to_str().unwrap(),
            "--domain",
            "cross",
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

#[test]
fn cap_fleet_with_two_actors_finishes_without_gaps_and_leaves_no_shared_memory() {
    let dir = WorkDir::new("fleet-cap");
    let prior = tiny_prior(&dir);
    let fleet = Fleet::up(
        &dir,
        "cap",
        &[
            "--domain",
            "cross",
            "--method",
            "cap",
            "--prior",
            &prior,
            "--actors",
            "2",
            "--episodes",
            "12",
            "--seed",
            "4",
        ],
    );
    ok(&fleet.run("wait", &[]));
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    assert!(rows.len() >= 12, "{} episodes", rows.len());
    for actor in ["0", "1"] {
        let mine: Vec<u64> = rows
            .iter()
            .filter(|r| &r[0] == actor)
            .map(|r| r[1].parse().unwrap())
            .collect();
        assert!(!mine.is_empty(), "no episode from actor {actor}");
        // Every episode of an actor exactly once, in order.
        assert_eq!(
            mine,
            (1..=mine.len() as u64).collect::<Vec<_>>(),
            "actor {actor}"
        );
    }
    let s = summary(&fleet.dir());
    assert_eq!(s["sequence_gaps"], 0);
    assert_eq!(s["method"], "cap");
    let steps: u64 = rows.iter().map(|r| r[3].parse::<u64>().unwrap()).sum();
    assert!(s["transitions"].as_u64().unwrap() >= steps);
    // Exploratory steps happened and were answered by the prior (no fallbacks in a healthy fleet).
    assert!(
        rows.iter()
            .map(|r| r[7].parse::<u64>().unwrap())
            .sum::<u64>()
            > 0
    );
    assert_eq!(s["prior_fallbacks"], 0);
    let status = String::from_utf8(fleet.run("status", &[]).stdout).unwrap();
    assert!(
        status.contains("learner") && status.contains("actor-1") && status.contains("prior"),
        "{status}"
    );
    ok(&fleet.run("down", &[]));
    assert!(
        fleet.shm_files().is_empty(),
        "left in /dev/shm: {:?}",
        fleet.shm_files()
    );
}

#[test]
fn lockstep_fleet_reproduces_the_solo_run_bit_for_bit() {
    let dir = WorkDir::new("fleet-lockstep");
    let domain = short_domain(&dir, "pothole", 50);
    let solo = dir.join("solo");
    ok(&support::run(
        "learner",
        [
            "--solo",
            "--domain",
            &domain,
            "--method",
            "ddpg",
            "--episodes",
            "5",
            "--seed",
            "9",
            "--warmup",
            "64",
            "--out",
            solo.to_str().unwrap(),
        ],
    ));
    let fleet = Fleet::up(
        &dir,
        "lock",
        &[
            "--domain",
            &domain,
            "--method",
            "ddpg",
            "--actors",
            "1",
            "--episodes",
            "5",
            "--seed",
            "9",
            "--lockstep",
            "--",
            "--warmup",
            "64",
        ],
    );
    ok(&fleet.run("wait", &[]));
    // All columns but wall_s (the last).
    let strip = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    let a = strip(&solo.join("episodes.csv"));
    let b = strip(&fleet.dir().join("episodes.csv"));
    assert_eq!(a.len(), 6);
    assert_eq!(a, b, "lockstep fleet differs from solo");
    let (sa, sb) = (summary(&solo), summary(&fleet.dir()));
    for key in [
        "transitions",
        "updates",
        "jumpstart",
        "asymptotic",
        "total_safety",
        "explore_safety_rate",
    ] {
        assert_eq!(sa[key], sb[key], "{key}");
    }
}

#[test]
fn lockstep_fleet_with_the_prior_reproduces_solo_cap() {
    let dir = WorkDir::new("fleet-lockstep-cap");
    let prior = tiny_prior(&dir);
    let solo = dir.join("solo");
    ok(&support::run(
        "learner",
        [
            "--solo",
            "--domain",
            "cross",
            "--method",
            "cap",
            "--prior",
            &prior,
            "--episodes",
            "3",
            "--seed",
            "2",
            "--warmup",
            "64",
            "--out",
            solo.to_str().unwrap(),
        ],
    ));
    let fleet = Fleet::up(
        &dir,
        "lockcap",
        &[
            "--domain",
            "cross",
            "--method",
            "cap",
            "--prior",
            &prior,
            "--actors",
            "1",
            "--episodes",
            "3",
            "--seed",
            "2",
            "--lockstep",
            "--",
            "--warmup",
            "64",
        ],
    );
    ok(&fleet.run("wait", &[]));
    let strip = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    assert_eq!(
        strip(&solo.join("episodes.csv")),
        strip(&fleet.dir().join("episodes.csv"))
    );
}

#[test]
fn scaling_from_one_to_three_actors_mid_run_adds_their_episodes() {
    let dir = WorkDir::new("fleet-scale");
    let domain = short_domain(&dir, "cross", 20);
    let fleet = Fleet::up(
        &dir,
        "scale",
        &[
            "--domain",
            &domain,
            "--method",
            "ddpg",
            "--actors",
            "1",
            "--episodes",
            "400",
            "--seed",
            "1",
        ],
    );
    ok(&fleet.run("scale", &["3"]));
    ok(&fleet.run("wait", &[]));
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    for actor in ["1", "2"] {
        assert!(
            rows.iter().any(|r| &r[0] == actor),
            "no episode from the added actor {actor}"
        );
    }
    assert_eq!(summary(&fleet.dir())["sequence_gaps"], 0);
}

#[test]
fn an_actor_on_another_domain_is_refused() {
    let dir = WorkDir::new("fleet-mismatch");
    let fleet = Fleet::up(
        &dir,
        "mis",
        &[
            "--domain",
            "cross",
            "--method",
            "ddpg",
            "--actors",
            "1",
            "--episodes",
            "100000",
            "--seed",
            "1",
        ],
    );
    let out = support::run(
        "actor",
        [
            "--fleet",
            &fleet.name,
            "--id",
            "7",
            "--domain",
            "pothole",
            "--learner-timeout-s",
            "20",
        ],
    );
    let err = support::fails(&out);
    assert!(err.contains("domain"), "{err}");
}
