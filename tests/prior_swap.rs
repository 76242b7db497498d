//! End-to-end test of the prior's hot swap: `scripts/fleet.sh swap-prior` during a running
//! cap fleet. A truncated, a wrong-domain and a goal-conditioned model are refused with one
//! line while the old model keeps serving; the good one is served from one request on: no
//! request unanswered (a free-running actor counts an unanswered or late request as a prior
//! fallback), the run completes, and episodes.csv's `prior_version` changes exactly once, from
//! 1 to 2.

mod support;

use std::path::PathBuf;
use support::{
    domain_file, episodes, episodes_but_wall_time, fails, ok, run_line, s, summary,
    tiny_goal_prior, tiny_prior, tiny_prior_for, Fleet, FleetSpec, WorkDir,
};

/// Version 2 of `dir`'s tiny prior `v1` of `domain` ([`tiny_prior_for`]): 2 more epochs on its
/// data, training continued from `v1`.
fn continued(dir: &WorkDir, domain: &str, v1: &str) -> PathBuf {
    let v2 = dir.join("v2.bin");
    ok(&run_line(
        "prior",
        &format!(
            "train --data {} --domain {domain} --components 2 --init {v1} --out {} --epochs 2",
            s(&dir.join("cross.csv")),
            s(&v2)
        ),
    ));
    v2
}

#[test]
fn swap_prior_during_a_run_changes_the_version_once_and_drops_nothing() {
    let dir = WorkDir::new("swap");
    let v1 = tiny_prior(&dir);
    // Version 2: training continued from version 1.
    let v2 = continued(&dir, "cross", &v1);
    // Bad files: version 2 cut in half, and a prior of the pothole environment.
    let truncated = dir.join("truncated.bin");
    let bytes = std::fs::read(&v2).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let pothole_dir = WorkDir::new("swap-pothole");
    let pothole = tiny_prior_for(&pothole_dir, "pothole");
    // A goal-conditioned prior of the same domain: the running actors ask without a goal.
    let goal = tiny_goal_prior(&dir);

    let episodes_to_run = 150;
    let fleet = Fleet::start(
        &dir,
        "swap",
        &FleetSpec {
            episodes: episodes_to_run,
            seed: 2,
            ..FleetSpec::cap(&v1)
        },
    );
    support::wait_until(120, "the first episodes", || fleet.episode_rows() >= 3);
    for bad in [s(&truncated), pothole.as_str(), goal.as_str()] {
        let err = fails(&fleet.run("swap-prior", &[bad]));
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(lines.len(), 1, "{err}");
        assert!(lines[0].contains("version 1 keeps serving"), "{err}");
    }
    let err = fails(&fleet.run("swap-prior", &[s(&truncated)]));
    assert!(err.contains("truncated"), "{err}");
    let err = fails(&fleet.run("swap-prior", &[&pothole]));
    assert!(
        err.contains("pothole") && err.contains("fingerprint"),
        "{err}"
    );
    let err = fails(&fleet.run("swap-prior", &[&goal]));
    assert!(
        err.contains("cross-goal.bin is goal-conditioned")
            && err.contains("serving model is not goal-conditioned"),
        "{err}"
    );
    let out = ok(&fleet.run("swap-prior", &[s(&v2)]));
    let answer: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(answer["accepted"], true, "{out}");
    assert_eq!(answer["version"], 2, "{out}");
    let rows_at_swap = fleet.episode_rows();
    // A restarted prior would serve the swapped-in model.
    let conf = std::fs::read_to_string(fleet.dir().join("fleet.conf")).unwrap();
    assert!(conf.contains(&format!("prior_model={}", s(&v2))), "{conf}");

    ok(&fleet.run("wait", &[]));
    let sum = summary(&fleet.dir());
    assert_eq!(sum["episodes"], episodes_to_run);
    assert_eq!(sum["prior_fallbacks"], 0, "requests unanswered in time");
    assert_eq!(sum["sequence_gaps"], 0);
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fleet.dir().join("actor-0.stats.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(stats["prior_fallbacks"], 0);
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    assert!(rows.len() as u64 >= episodes_to_run);
    let versions: Vec<u64> = rows.iter().map(|r| r.prior_version).collect();
    assert!(versions.iter().all(|v| *v == 1 || *v == 2), "{versions:?}");
    assert_eq!(versions[0], 1);
    assert_eq!(*versions.last().unwrap(), 2, "{versions:?}");
    let changes = versions.windows(2).filter(|w| w[0] != w[1]).count();
    assert_eq!(changes, 1, "{versions:?}");
    // The change comes with the swap: not before the episodes written when it was asked for.
    let first_v2 = versions.iter().position(|v| *v == 2).unwrap();
    assert!(
        first_v2 >= 3 && first_v2 <= rows_at_swap + 1,
        "{first_v2} vs {rows_at_swap}"
    );
    fleet.down_leaving_no_shared_memory();
}

#[test]
fn swap_prior_needs_a_running_prior_and_an_existing_file() {
    let dir = WorkDir::new("swap-args");
    let fleet = Fleet::start(
        &dir,
        "swapddpg",
        &FleetSpec {
            episodes: 3,
            ..FleetSpec::default()
        },
    );
    ok(&fleet.run("wait", &[]));
    let err = fails(&fleet.run("swap-prior", &["/nonexistent.bin"]));
    assert!(err.contains("has no prior"), "{err}");
    // No prior serves this fleet: `prior swap` says so.
    let err = fails(&run_line(
        "prior",
        &format!(
            "swap --fleet {} --model /nonexistent.bin --timeout-s 1",
            fleet.name
        ),
    ));
    assert!(err.contains("no prior serves"), "{err}");
}

#[test]
fn a_kept_prior_serves_the_next_run_on_a_new_task_with_the_swapped_model_as_solo_would() {
    let dir = WorkDir::new("rerun");
    let first = domain_file(&dir, "first.toml", "cross", "max_steps = 40\n");
    // Another task of the same environment.
    let second = domain_file(
        &dir,
        "second.toml",
        "cross",
        "max_steps = 40\nstart = [28.0, 2.0]\ngoal = [28.0, 54.0]\n",
    );
    let v1 = tiny_prior_for(&dir, s(&first));
    let v2 = continued(&dir, s(&first), &v1);
    let fleet = Fleet::up(
        &dir,
        "rerun",
        &[
            "--domain",
            s(&first),
            "--method",
            "cap",
            "--prior",
            &v1,
            "--episodes",
            "6",
            "--seed",
            "3",
            "--lockstep",
            "--keep-prior",
        ],
    );
    ok(&fleet.run("wait", &[]));
    let prior_pid = std::fs::read_to_string(fleet.dir().join("prior.pid")).unwrap();
    let first_run = episodes(&fleet.dir().join("episodes.csv"));
    assert!(first_run.iter().all(|e| e.prior_version == 1));
    ok(&fleet.run("swap-prior", &[s(&v2)]));
    ok(&fleet.run("rerun", &["--domain", s(&second), "--seed", "4"]));
    ok(&fleet.run("wait", &[]));
    // The same prior process served both runs.
    assert_eq!(
        std::fs::read_to_string(fleet.dir().join("prior.pid")).unwrap(),
        prior_pid
    );
    assert!(!fleet.dir().join("prior.exit").exists());
    let fleet_run = episodes_but_wall_time(&fleet.dir().join("episodes.csv"));
    assert!(fleet_run.iter().all(|e| e.prior_version == 2));
    // The lockstep run equals a solo run of the new task with the swapped-in model.
    let solo = dir.join("solo");
    ok(&run_line(
        "learner",
        &format!(
            "--solo --domain {} --method cap --prior {} --episodes 6 --seed 4 --out {}",
            s(&second),
            s(&v2),
            s(&solo)
        ),
    ));
    assert_eq!(
        fleet_run,
        episodes_but_wall_time(&solo.join("episodes.csv"))
    );
    fleet.down_leaving_no_shared_memory();
}
