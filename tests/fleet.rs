//! End-to-end tests of the fleet: the real `prior`, `learner` and `actor` binaries launched by
//! `scripts/fleet.sh`, each test with its own fleet name and run folder; every fleet is taken
//! down (all children stopped, shared memory removed) when its guard drops.

mod support;

use support::{
    episodes, episodes_but_wall_time, fails, ok, s, short_domain, summary, tiny_goal_prior,
    tiny_prior, Fleet, FleetSpec, WorkDir,
};

#[test]
fn cap_fleet_with_two_actors_finishes_without_gaps_and_leaves_no_shared_memory() {
    let dir = WorkDir::new("fleet-cap");
    let prior = tiny_prior(&dir);
    let fleet = Fleet::start(
        &dir,
        "cap",
        &FleetSpec {
            actors: 2,
            seed: 4,
            // A tiny step cost: the fleet passes it to every actor, which pays and records it.
            step_cost: Some("wait:1us"),
            ..FleetSpec::cap(&prior)
        },
    );
    ok(&fleet.run("wait", &[]));
    for actor in 0..2 {
        let stats: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(fleet.dir().join(format!("actor-{actor}.stats.json")))
                .unwrap(),
        )
        .unwrap();
        assert_eq!(stats["step_cost"], "wait:1us", "actor {actor}");
    }
    assert!(std::fs::read_to_string(fleet.dir().join("fleet.conf"))
        .unwrap()
        .contains("step_cost=wait:1us"));
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    assert!(rows.len() >= 40, "{} episodes", rows.len());
    for actor in [0, 1] {
        let mine: Vec<u64> = rows
            .iter()
            .filter(|r| r.actor == actor)
            .map(|r| r.episode)
            .collect();
        assert!(!mine.is_empty(), "no episode from actor {actor}");
        // Every episode of an actor exactly once, in order.
        assert_eq!(
            mine,
            (1..=mine.len() as u64).collect::<Vec<_>>(),
            "actor {actor}"
        );
    }
    // One incarnation per actor (none restarted), named on each of its rows.
    for actor in [0, 1] {
        let mut incarnations: Vec<u32> = rows
            .iter()
            .filter(|r| r.actor == actor)
            .map(|r| r.incarnation)
            .collect();
        incarnations.dedup();
        assert_eq!(incarnations.len(), 1, "actor {actor}: {incarnations:?}");
        assert_ne!(incarnations[0], 0, "actor {actor}");
    }
    let s = summary(&fleet.dir());
    assert_eq!(s["sequence_gaps"], 0);
    // The learner's training interval: every update of the run, within its wall time.
    let learner = fleet.stats("learner");
    assert_eq!(learner["training_updates"], s["updates"]);
    let (training_s, wall_s) = (
        learner["training_s"].as_f64().unwrap(),
        s["wall_s"].as_f64().unwrap(),
    );
    assert!(
        training_s > 0.0 && training_s < wall_s,
        "{training_s} of {wall_s}"
    );
    assert_eq!(s["method"], "cap");
    assert_eq!(s["step_cost"], "wait:1us");
    let steps: u64 = rows.iter().map(|r| r.length as u64).sum();
    assert!(s["transitions"].as_u64().unwrap() >= steps);
    // Exploratory steps happened and were answered by the prior (no fallbacks in a healthy fleet).
    assert!(rows.iter().map(|r| r.explore_steps as u64).sum::<u64>() > 0);
    assert_eq!(s["prior_fallbacks"], 0);
    let status = String::from_utf8(fleet.run("status", &[]).stdout).unwrap();
    assert!(
        status.contains("learner") && status.contains("actor-1") && status.contains("prior"),
        "{status}"
    );
    fleet.down_leaving_no_shared_memory();
}

#[test]
fn lockstep_fleet_reproduces_the_solo_run_bit_for_bit() {
    let dir = WorkDir::new("fleet-lockstep");
    let domain = short_domain(&dir, "pothole", 50);
    let solo = dir.join("solo");
    ok(&support::run_line("learner", &format!("--solo --domain {} --method ddpg --episodes 5 --seed 9 --warmup 64 --action-noise 0.2 --out {}", &domain, s(&solo))));
    let fleet = Fleet::start(
        &dir,
        "lock",
        &FleetSpec {
            domain: &domain,
            episodes: 5,
            seed: 9,
            lockstep: true,
            learner: &["--warmup", "64", "--action-noise", "0.2"],
            ..FleetSpec::default()
        },
    );
    ok(&fleet.run("wait", &[]));
    let a = episodes_but_wall_time(&solo.join("episodes.csv"));
    let b = episodes_but_wall_time(&fleet.dir().join("episodes.csv"));
    assert_eq!(a.len(), 5);
    assert_eq!(a, b, "lockstep fleet differs from solo");
    let (sa, sb) = (summary(&solo), summary(&fleet.dir()));
    for key in [
        "transitions",
        "updates",
        "jumpstart",
        "asymptotic",
        "total_safety",
        "explore_safety_rate",
        "policy_lag_updates_max",
    ] {
        assert_eq!(sa[key], sb[key], "{key}");
    }
    assert_eq!(sb["policy_lag_updates_max"], 0);
}

/// A free-running one-actor fleet under a small tolerance: the actor is held back instead of
/// running ahead, so no transition's policy is older than the tolerance plus the publication
/// period, and every episode's eps is the schedule's for its place in the run.
#[test]
fn async_fleet_is_held_to_the_rate_limit() {
    let dir = WorkDir::new("fleet-limit");
    let domain = short_domain(&dir, "pothole", 20);
    let (tolerance, publish_every) = (24u64, 8u64);
    let fleet = Fleet::start(
        &dir,
        "limit",
        &FleetSpec {
            domain: &domain,
            episodes: 40,
            seed: 3,
            learner: &[
                "--warmup",
                "64",
                "--rate-tolerance",
                &tolerance.to_string(),
                "--publish-every",
                &publish_every.to_string(),
            ],
            ..FleetSpec::default()
        },
    );
    ok(&fleet.run("wait", &[]));
    let s = summary(&fleet.dir());
    let lag_max = s["policy_lag_updates_max"].as_u64().unwrap();
    assert!(
        lag_max <= tolerance + publish_every,
        "policy lag {lag_max} > tolerance {tolerance} + publication period {publish_every}: {s}"
    );
    assert!(s["policy_lag_updates_p99"].as_u64().unwrap() <= lag_max);
    assert!(s["actor_held_s"].as_f64().unwrap() > 0.0, "{s}");
    // 800 steps at one update per step after the warmup of 64.
    assert_eq!(s["transitions"], 800);
    assert_eq!(s["updates"], 800 - 64 + 1);
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    assert_eq!(rows.len(), 40);
    for (i, r) in rows.iter().enumerate() {
        let k = i as f64; // eps_k for k = i + 1: 0.6 * (1 - (k - 1) / 39)
        let want = (0.6 * (1.0 - k / 39.0)) as f32 as f64;
        assert_eq!(r.eps, want, "eps of episode {}", i + 1);
    }
    // Within 24 + 8 updates of its learner, the actor starts a later episode on a newer policy.
    let versions: Vec<u64> = rows.iter().map(|r| r.policy_version).collect();
    for w in versions.windows(3).skip(4) {
        assert!(w[2] > w[0], "policy versions {versions:?}");
    }
}

/// A one-actor lockstep CAP fleet with `prior` and the learner flags `flags` (after `--warmup
/// 64`) gives `learner --solo` with the same flags episode for episode; returns the fleet's
/// folder.
fn lockstep_cap_equals_solo(
    dir: &WorkDir,
    label: &str,
    prior: &str,
    flags: &[&str],
) -> std::path::PathBuf {
    let solo = dir.join("solo");
    ok(&support::run_line(
        "learner",
        &format!(
            "--solo {} --domain cross --method cap --prior {} --episodes 3 --seed 2 --warmup 64 --out {}",
            flags.join(" "),
            prior,
            s(&solo)
        ),
    ));
    let learner: Vec<&str> = ["--warmup", "64"]
        .into_iter()
        .chain(flags.iter().copied())
        .collect();
    let fleet = Fleet::start(
        dir,
        label,
        &FleetSpec {
            episodes: 3,
            seed: 2,
            lockstep: true,
            learner: &learner,
            ..FleetSpec::cap(prior)
        },
    );
    ok(&fleet.run("wait", &[]));
    let a = episodes_but_wall_time(&solo.join("episodes.csv"));
    assert_eq!(a.len(), 3);
    assert_eq!(a, episodes_but_wall_time(&fleet.dir().join("episodes.csv")));
    // The guard takes the fleet down; its files stay in the work folder.
    fleet.dir()
}

#[test]
fn lockstep_fleet_with_the_prior_reproduces_solo_cap() {
    let dir = WorkDir::new("fleet-lockstep-cap");
    let prior = tiny_prior(&dir);
    lockstep_cap_equals_solo(&dir, "lockcap", &prior, &[]);
}

#[test]
fn lockstep_fleet_with_a_shielded_prior_reproduces_solo_cap_shield() {
    let dir = WorkDir::new("fleet-lockstep-shield");
    let prior = tiny_prior(&dir);
    let fleet_dir = lockstep_cap_equals_solo(&dir, "lockshield", &prior, &["--shield"]);
    assert_eq!(summary(&fleet_dir)["arm"], "cap-shield");
}

#[test]
fn lockstep_fleet_with_a_goal_conditioned_prior_reproduces_solo_and_a_mismatch_is_refused() {
    let dir = WorkDir::new("fleet-lockstep-goal");
    let goal_prior = tiny_goal_prior(&dir);
    let flags = ["--prior-goal", "--arm", "cap-goal"];
    let fleet_dir = lockstep_cap_equals_solo(&dir, "lockgoal", &goal_prior, &flags);
    assert_eq!(summary(&fleet_dir)["arm"], "cap-goal");
    let plain = tiny_prior(&dir);
    let solo = |prior: &str, flags: &str, out: &str| {
        support::run_line(
            "learner",
            &format!(
                "--solo --domain cross --method cap --prior {prior} {flags} --episodes 3 --seed 2 --warmup 64 --out {}",
                s(&dir.join(out))
            ),
        )
    };
    // A conditioned prior without the goal, and the goal for a prior without one: one line each.
    let e = fails(&solo(&goal_prior, "", "no-goal"));
    assert!(
        e.contains("goal-conditioned") && e.contains("--prior-goal"),
        "{e}"
    );
    assert_eq!(
        e.lines().filter(|l| l.starts_with("error:")).count(),
        1,
        "{e}"
    );
    let e = fails(&solo(&plain, "--prior-goal", "goal-for-plain"));
    assert!(e.contains("not goal-conditioned"), "{e}");
    assert_eq!(
        e.lines().filter(|l| l.starts_with("error:")).count(),
        1,
        "{e}"
    );
    // Training a conditioned prior on data without goals is refused too.
    let e = fails(&support::run_line(
        "prior",
        &format!(
            "train --data {} --domain cross --components 2 --out {} --epochs 1 --goal-conditioned",
            s(&dir.join("cross.csv")),
            s(&dir.join("never.bin"))
        ),
    ));
    assert!(e.contains("gx,gy"), "{e}");
}

/// A default fleet `label` ([`FleetSpec::default`]) of `episodes` episodes on cross cut to 20
/// steps, and that domain's file.
fn short_cross_fleet(dir: &WorkDir, label: &str, episodes: u64) -> (Fleet, String) {
    let domain = short_domain(dir, "cross", 20);
    let fleet = Fleet::start(
        dir,
        label,
        &FleetSpec {
            domain: &domain,
            episodes,
            ..FleetSpec::default()
        },
    );
    (fleet, domain)
}

#[test]
fn scaling_from_one_to_three_actors_mid_run_adds_their_episodes() {
    let dir = WorkDir::new("fleet-scale");
    let (fleet, _) = short_cross_fleet(&dir, "scale", 400);
    ok(&fleet.run("scale", &["3"]));
    ok(&fleet.run("wait", &[]));
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    for actor in [1, 2] {
        assert!(
            rows.iter().any(|r| r.actor == actor),
            "no episode from the added actor {actor}"
        );
    }
    assert_eq!(summary(&fleet.dir())["sequence_gaps"], 0);
}

#[test]
fn an_actor_on_another_domain_or_without_the_cap_fleets_prior_is_refused() {
    let dir = WorkDir::new("fleet-mismatch");
    let prior = tiny_prior(&dir);
    let fleet = Fleet::start(
        &dir,
        "mis",
        &FleetSpec {
            episodes: 100000,
            ..FleetSpec::cap(&prior)
        },
    );
    let out = support::run_line(
        "actor",
        &format!(
            "--fleet {} --id 7 --domain pothole --learner-timeout-s 20",
            &fleet.name
        ),
    );
    let err = support::fails(&out);
    assert!(err.contains("domain"), "{err}");
    // What `fleet.sh join` starts on a site without --prior: refused at its first policy, in
    // one error line, instead of exploring uniformly for the whole run.
    let out = support::run_line(
        "actor",
        &format!(
            "--fleet {} --id 8 --domain cross --no-prior --learner-timeout-s 20",
            &fleet.name
        ),
    );
    let err = support::fails(&out);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("--prior"), "{err}");
}

#[test]
fn an_actor_started_after_the_run_ended_exits_0_at_once() {
    let dir = WorkDir::new("fleet-late");
    let (fleet, domain) = short_cross_fleet(&dir, "late", 10);
    ok(&fleet.run("wait", &[]));
    // Restarting an actor of a finished run is not a failure: it exits 0 (it would wait
    // --learner-timeout-s for a learner, then exit 1, if it did not know the run is over).
    ok(&fleet.run("restart", &["actor-0"]));
    assert_eq!(
        fleet.exit_code("actor-0", 120),
        0,
        "{}",
        fleet.log("actor-0")
    );
    let out = support::run_line(
        "actor",
        &format!("--fleet {} --id 3 --domain {domain}", &fleet.name),
    );
    assert!(out.status.success(), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    // `fleet.sh down` removes the mark with the fleet's files: a new run of the name starts clean.
    fleet.down_leaving_no_shared_memory();
    assert!(!ipc_marker_exists(&fleet.name));
}

fn ipc_marker_exists(fleet: &str) -> bool {
    common::ipc::RunOverMarker::of(fleet).unwrap().is_set()
}
