//! Reliability end-to-end tests: real signals (`fleet.sh kill NAME COMP --signal KILL|TERM`) on
//! the real `prior`, `learner` and `actor` processes of a running fleet, then
//! `fleet.sh restart`; the run must finish with every episode exactly once (actors keep every
//! message until a learner checkpoint holds it, and a restarted actor numbers its episodes
//! after its predecessor's), and no sequence gap. Synchronisation is by polling files (episode
//! rows, the components' stats files) with deadlines, never by fixed sleeps. Every fleet has a
//! unique name and is taken down by its guard.

mod support;

use support::{
    check_each_episode_once, episodes, fails, ok, short_domain, summary, tiny_prior_for,
    wait_until, Fleet, FleetSpec, WorkDir,
};

/// Generous: the tests share 2 loaded cores with each other.
const SECS: u64 = 240;
/// Episodes of the runs that are killed mid-run (long enough that the kills land mid-run).
const N: usize = 120;

fn wait_finished(fleet: &Fleet) {
    ok(&fleet.run("wait", &["--timeout", &SECS.to_string()]));
}

/// The run finished with exactly `n` episode rows, `n` distinct (actor, episode) pairs, each
/// actor's in order without a hole, and no sequence gap.
fn check_run(
    fleet: &Fleet,
    n: usize,
    restarts: &[(u32, usize)],
) -> (
    serde_json::Value,
    std::collections::BTreeMap<u32, (usize, u64)>,
) {
    let rows = episodes(&fleet.dir().join("episodes.csv"));
    let s = summary(&fleet.dir());
    assert_eq!(rows.len(), n, "episodes.csv rows");
    assert_eq!(s["episodes"].as_u64().unwrap(), n as u64);
    let pairs: std::collections::BTreeSet<(u32, u64)> =
        rows.iter().map(|r| (r.actor, r.episode)).collect();
    assert_eq!(pairs.len(), n, "distinct (actor, episode) pairs");
    let per_actor = check_each_episode_once(&rows, restarts);
    let missing: u64 = per_actor.values().map(|(_, m)| m).sum();
    assert_eq!(missing, 0, "episode numbers missing: {per_actor:?}");
    assert_eq!(s["sequence_gaps"], 0, "{s}");
    (s, per_actor)
}

/// `kill -9` of `comp`, which the watcher sees die of SIGKILL.
fn kill_9(fleet: &Fleet, comp: &str) {
    fleet.kill(comp, "KILL");
    assert_eq!(fleet.exit_code(comp, SECS), 128 + 9, "{comp}");
}

/// The learner's checkpoints saved so far by its current process.
fn checkpoints_saved(fleet: &Fleet) -> u64 {
    fleet.stats("learner")["checkpoints_saved"]
        .as_u64()
        .unwrap_or(0)
}

/// A DDPG fleet on `domain` whose learner is the bottleneck (4 updates per step, then `flags`),
/// so the run outlasts the start of every actor and a kill lands mid-run.
fn slow_ddpg_fleet_on(
    dir: &WorkDir,
    domain: &str,
    label: &str,
    actors: u32,
    episodes: u64,
    seed: u64,
    flags: &[&str],
) -> Fleet {
    let learner: Vec<&str> = ["--updates-per-step", "4"]
        .into_iter()
        .chain(flags.iter().copied())
        .collect();
    Fleet::start(
        dir,
        label,
        &FleetSpec {
            domain,
            method: "ddpg",
            actors,
            episodes,
            seed,
            learner: &learner,
            ..FleetSpec::default()
        },
    )
}

/// [`slow_ddpg_fleet_on`] cross cut to 30 steps, seed 5, a checkpoint every 300 updates.
fn slow_ddpg_fleet(dir: &WorkDir, label: &str, actors: u32, episodes: u64) -> Fleet {
    let domain = short_domain(dir, "cross", 30);
    let flags = ["--checkpoint-every", "300"];
    slow_ddpg_fleet_on(dir, &domain, label, actors, episodes, 5, &flags)
}

/// A two-actor CAP fleet whose learner is the bottleneck (4 updates per step), once it has
/// written `rows` episodes.
fn slow_cap_fleet(dir: &WorkDir, label: &str, seed: u64, rows: usize) -> Fleet {
    let domain = short_domain(dir, "cross", 30);
    let prior = tiny_prior_for(dir, &domain);
    let fleet = Fleet::start(
        dir,
        label,
        &FleetSpec {
            domain: &domain,
            method: "cap",
            prior: Some(&prior),
            actors: 2,
            episodes: N as u64,
            seed,
            learner: &["--updates-per-step", "4"],
            ..FleetSpec::default()
        },
    );
    wait_until(SECS, &format!("{rows} episodes"), || {
        fleet.episode_rows() >= rows
    });
    fleet
}

/// Prints what the run of a `what` (which kill) came to, then `fleet.sh down`: after a kill -9
/// too, nothing of the fleet is left in /dev/shm (no stale resources).
fn report_then_down(
    fleet: &Fleet,
    what: &str,
    s: &serde_json::Value,
    per_actor: &std::collections::BTreeMap<u32, (usize, u64)>,
) {
    eprintln!(
        "{what}: sequence_gaps {}, per actor (incarnations, missing) {per_actor:?}",
        s["sequence_gaps"]
    );
    fleet.down_leaving_no_shared_memory();
}

#[test]
fn learner_killed_mid_run_resumes_from_its_checkpoint_and_the_run_finishes() {
    let dir = WorkDir::new("rel-learner-kill");
    let fleet = slow_ddpg_fleet(&dir, "lkill", 2, N as u64);
    wait_until(SECS, "a checkpoint and 10 episodes", || {
        checkpoints_saved(&fleet) >= 1 && fleet.episode_rows() >= 10
    });
    kill_9(&fleet, "learner");
    // The actors keep running (their outboxes hold the experience) while the learner is gone.
    let status = String::from_utf8(fleet.run("status", &[]).stdout).unwrap();
    assert!(
        status
            .lines()
            .any(|l| l.starts_with("actor-0") && l.contains("alive")),
        "{status}"
    );
    ok(&fleet.run("restart", &["learner"]));
    assert!(
        fleet.stats("learner")["resumed_from"].is_object(),
        "{}",
        fleet.stats("learner")
    );
    wait_finished(&fleet);
    let (s, per_actor) = check_run(&fleet, N, &[]);
    // No actor restarted: one incarnation each, both contributed.
    assert_eq!(per_actor.len(), 2, "{per_actor:?}");
    assert!(
        per_actor.values().all(|(inc, _)| *inc == 1),
        "{per_actor:?}"
    );
    report_then_down(&fleet, "learner kill -9", &s, &per_actor);
}

#[test]
fn sigterm_stops_each_component_with_exit_0_and_each_restarts() {
    let dir = WorkDir::new("rel-sigterm");
    let fleet = slow_cap_fleet(&dir, "term", 6, 5);
    for comp in ["actor-1", "prior"] {
        fleet.kill(comp, "TERM");
        assert_eq!(
            fleet.exit_code(comp, SECS),
            0,
            "{comp}:\n{}",
            fleet.log(comp)
        );
        ok(&fleet.run("restart", &[comp]));
    }
    // The learner saves a checkpoint, exits 0 and does not claim the run finished.
    fleet.kill("learner", "TERM");
    assert_eq!(
        fleet.exit_code("learner", SECS),
        0,
        "{}",
        fleet.log("learner")
    );
    assert!(fleet.dir().join("learner.ckpt").exists());
    assert!(!fleet.dir().join("summary.json").exists());
    let err = fails(&fleet.run("wait", &[]));
    assert!(err.contains("stopped before the run finished"), "{err}");
    let saved = fleet.stats("learner")["last_checkpoint"]["actor_fnv"].clone();
    assert!(saved.is_string(), "{}", fleet.stats("learner"));
    ok(&fleet.run("restart", &["learner"]));
    // The restarted learner's first policy is the checkpoint's actor network.
    let resumed = fleet.stats("learner")["resumed_from"]["actor_fnv"].clone();
    assert_eq!(resumed, saved);
    wait_finished(&fleet);
    let (_, per_actor) = check_run(&fleet, N, &[(1, 1)]);
    assert!(per_actor[&0].0 == 1, "{per_actor:?}");
}

#[test]
fn prior_killed_mid_run_falls_back_then_serves_again_after_restart() {
    let dir = WorkDir::new("rel-prior-kill");
    let fleet = slow_cap_fleet(&dir, "pkill", 7, 3);
    kill_9(&fleet, "prior");
    // Episodes finish without the prior (exploratory steps fall back to uniform).
    let before = fleet.episode_rows();
    wait_until(SECS, "2 episodes without the prior", || {
        fleet.episode_rows() >= before + 2
    });
    ok(&fleet.run("restart", &["prior"]));
    wait_finished(&fleet);
    let (s, _) = check_run(&fleet, N, &[]);
    assert!(s["prior_fallbacks"].as_u64().unwrap() > 0, "{s}");
    // The restarted prior answered requests again: it writes how many samples it served when
    // the learner ends the run (the killed one wrote nothing).
    assert_eq!(fleet.exit_code("prior", SECS), 0);
    let stats = fleet.stats("prior");
    assert!(
        stats["samples_served"].as_u64().is_some_and(|n| n > 0),
        "{stats}"
    );
}

#[test]
fn restarted_actor_rejoins_as_a_new_incarnation() {
    let dir = WorkDir::new("rel-actor-kill");
    let fleet = slow_ddpg_fleet(&dir, "akill", 2, N as u64);
    wait_until(SECS, "2 episodes of actor 1", || {
        std::fs::read_to_string(fleet.dir().join("episodes.csv"))
            .map(|t| t.lines().filter(|l| l.starts_with("1,")).count() >= 2)
            .unwrap_or(false)
    });
    kill_9(&fleet, "actor-1");
    ok(&fleet.run("restart", &["actor-1"]));
    wait_finished(&fleet);
    let (s, per_actor) = check_run(&fleet, N, &[(1, 1)]);
    assert_eq!(per_actor[&0].0, 1, "{per_actor:?}");
    assert_eq!(per_actor[&1].0, 2, "{per_actor:?}");
    report_then_down(&fleet, "actor kill -9", &s, &per_actor);
}

/// The sequence at a test's size: a two-actor CAP fleet, `kill -9` of an actor, the
/// prior and the learner in turn, each restarted once the previous one took part again.
#[test]
fn kill_9_of_an_actor_the_prior_and_the_learner_in_turn_loses_nothing() {
    let dir = WorkDir::new("rel-kill-seq");
    let fleet = slow_cap_fleet(&dir, "kseq", 8, 5);
    kill_9(&fleet, "actor-1");
    ok(&fleet.run("restart", &["actor-1"]));
    // The new incarnation of actor 1 delivered an episode.
    let first = episodes(&fleet.dir().join("episodes.csv"))
        .iter()
        .find(|r| r.actor == 1)
        .map(|r| r.incarnation);
    wait_until(SECS, "an episode of the restarted actor 1", || {
        episodes(&fleet.dir().join("episodes.csv"))
            .iter()
            .any(|r| r.actor == 1 && Some(r.incarnation) != first)
    });
    kill_9(&fleet, "prior");
    ok(&fleet.run("restart", &["prior"]));
    let before = fleet.episode_rows();
    wait_until(SECS, "3 episodes after the prior's restart", || {
        fleet.episode_rows() >= before + 3
    });
    // The learner dies with episodes it took since its last checkpoint.
    let saved = checkpoints_saved(&fleet);
    wait_until(SECS, "a checkpoint, then 3 episodes", || {
        checkpoints_saved(&fleet) > saved && fleet.episode_rows() >= before + 6
    });
    kill_9(&fleet, "learner");
    let rows_at_kill = fleet.episode_rows();
    ok(&fleet.run("restart", &["learner"]));
    let resumed = fleet.stats("learner")["resumed_from"]["episodes"]
        .as_u64()
        .unwrap();
    wait_finished(&fleet);
    let (s, per_actor) = check_run(&fleet, N, &[(1, 1)]);
    assert_eq!(per_actor[&1].0, 2, "{per_actor:?}");
    eprintln!(
        "kill sequence: {rows_at_kill} rows when the learner was killed, its checkpoint held {resumed}; sequence_gaps {}, prior_fallbacks {}, {per_actor:?}",
        s["sequence_gaps"], s["prior_fallbacks"]
    );
}

#[test]
fn two_fleets_with_the_same_component_names_stay_apart() {
    let dir = WorkDir::new("rel-isolation");
    let domain = short_domain(&dir, "cross", 30);
    let a = slow_ddpg_fleet_on(&dir, &domain, "isoa", 1, 40, 1, &[]);
    let b = slow_ddpg_fleet_on(&dir, &domain, "isob", 2, 60, 2, &[]);
    wait_finished(&a);
    wait_finished(&b);
    let (sa, pa) = check_run(&a, 40, &[]);
    let (sb, pb) = check_run(&b, 60, &[]);
    assert_eq!(
        (sa["seed"].as_u64(), sb["seed"].as_u64()),
        (Some(1), Some(2))
    );
    // Fleet a has one actor: nothing of fleet b's actor 1 reached its learner.
    assert_eq!(pa.keys().copied().collect::<Vec<_>>(), vec![0]);
    assert!(pb.keys().all(|k| *k < 2));
    assert_eq!(sa["sequence_gaps"], 0);
    assert_eq!(sb["sequence_gaps"], 0);
}

#[test]
fn bad_checkpoints_are_refused_with_one_clear_error() {
    let dir = WorkDir::new("rel-bad-ckpt");
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let ckpt = out.join("learner.ckpt");
    let resume = |fleet: &str| {
        support::run_line(
            "learner",
            &format!(
                "--fleet {} --domain cross --episodes 4 --seed 1 --resume --out {}",
                fleet,
                out.to_str().unwrap()
            ),
        )
    };
    let name = support::fleet_name("badckpt");
    // Missing.
    let err = fails(&resume(&name));
    assert!(err.contains("learner.ckpt"), "{err}");
    // A real checkpoint: SIGTERM a learner that has no actors.
    let mut child = std::process::Command::new(support::bin("learner"))
        .args([
            "--fleet",
            &name,
            "--domain",
            "cross",
            "--episodes",
            "4",
            "--seed",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--ready-file",
        ])
        .arg(out.join("ready"))
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_until(SECS, "the learner's ready file", || {
        out.join("ready").exists()
    });
    let pid = child.id().to_string();
    assert!(std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    assert!(child.wait().unwrap().success());
    let good = std::fs::read(&ckpt).unwrap();
    let _ = std::process::Command::new(support::bin("learner"))
        .args(["purge", "--fleet", &name])
        .output();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("truncated", good[..good.len() / 2].to_vec(), "truncated"),
        (
            "flipped",
            {
                let mut b = good.clone();
                let i = b.len() - 7;
                b[i] ^= 0x40;
                b
            },
            "corrupted",
        ),
        (
            "foreign",
            b"#!/bin/sh\necho not a checkpoint\n".to_vec(),
            "not an mdn-priors file",
        ),
        (
            "wrong kind",
            {
                let mut b = good.clone();
                b[8..16].copy_from_slice(b"mdnprior");
                b
            },
            "expected \"ckpt\"",
        ),
        (
            "wrong version",
            {
                let mut b = good.clone();
                b[16..20].copy_from_slice(&99u32.to_le_bytes());
                b
            },
            "version 99",
        ),
    ];
    for (label, bytes, want) in cases {
        std::fs::write(&ckpt, &bytes).unwrap();
        let err = fails(&resume(&name));
        assert!(
            err.contains(want) && err.contains("learner.ckpt"),
            "{label}: {err}"
        );
        assert_eq!(
            err.trim().lines().count(),
            1,
            "{label}: one error line, got:\n{err}"
        );
    }
    // Another run's checkpoint (other seed).
    std::fs::write(&ckpt, &good).unwrap();
    let o = support::run_line(
        "learner",
        &format!(
            "--fleet {} --domain cross --episodes 4 --seed 2 --resume --out {}",
            &name,
            out.to_str().unwrap()
        ),
    );
    assert!(fails(&o).contains("another run"));
}

#[test]
fn malformed_flags_are_one_error_line_with_exit_1() {
    for (bin, args) in [
        (
            "prior",
            &["sample", "--model", "m.bin", "--state", "10", "--n", "1"][..],
        ),
        ("learner", &["--solo", "--episodes", "many"][..]),
        ("actor", &["--fleet", "f", "--id", "-3"][..]),
        ("learner", &["--no-such-flag"][..]),
    ] {
        let err = fails(&support::run(bin, args));
        assert_eq!(err.trim().lines().count(), 1, "{bin} {args:?}:\n{err}");
        assert!(err.starts_with("error:"), "{bin} {args:?}:\n{err}");
    }
    // --help still prints the help and succeeds.
    assert!(ok(&support::run("learner", ["--help"])).contains("--checkpoint-every"));
}

/// The learner's checkpoint figures of `key` (`last_checkpoint`, `resumed_from`): its updates.
fn checkpoint_updates(fleet: &Fleet, key: &str) -> Option<u64> {
    fleet.stats("learner")[key]["updates"].as_u64()
}

/// The learner resumed from the checkpoint file named `file` in the fleet's folder.
fn assert_resumed_file(fleet: &Fleet, file: &str) {
    let stats = fleet.stats("learner");
    let resumed = stats["resumed_file"].as_str().unwrap_or_default();
    assert!(resumed.ends_with(&format!("/{file}")), "{stats}");
}

#[test]
fn a_learner_killed_inside_a_checkpoint_write_resumes_from_the_last_complete_one_and_a_failing_disk_does_not_stop_training(
) {
    let dir = WorkDir::new("rel-ckpt-crash");
    let domain = short_domain(&dir, "cross", 30);
    let label = "ckcrash";
    let fleet = Fleet {
        name: support::fleet_name(label),
        runs: dir.join("runs"),
    };
    let spec = FleetSpec {
        domain: &domain,
        actors: 2,
        episodes: N as u64,
        seed: 5,
        learner: &["--updates-per-step", "4", "--checkpoint-every", "300"],
        ..FleetSpec::default()
    };
    let args = spec.args();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    // The learner aborts in the middle of writing its second checkpoint.
    ok(&fleet.run_env("up", &args, &[("MDNP_TEST_CRASH_IN_CHECKPOINT", "2")]));
    assert_eq!(fleet.exit_code("learner", SECS), 128 + 6, "SIGABRT");
    let complete = checkpoint_updates(&fleet, "last_checkpoint").expect("the first checkpoint");
    // Resumed from the first one (the second never replaced it); every later save of this
    // process fails as on a full disk, and training goes on to the end of the run.
    ok(&fleet.run_env(
        "restart",
        &["learner"],
        &[("MDNP_TEST_CHECKPOINT_WRITE_FAILS", "1")],
    ));
    assert_eq!(checkpoint_updates(&fleet, "resumed_from"), Some(complete));
    assert_resumed_file(&fleet, "learner.ckpt");
    wait_finished(&fleet);
    let (s, per_actor) = check_run(&fleet, N, &[]);
    let stats = fleet.stats("learner");
    assert!(
        stats["checkpoint_failures"].as_u64().unwrap() >= 1,
        "{stats}"
    );
    assert_eq!(stats["checkpoints_saved"], 0, "{stats}");
    report_then_down(
        &fleet,
        "learner aborted inside a checkpoint",
        &s,
        &per_actor,
    );
}

#[test]
fn a_checkpoint_with_a_flipped_byte_is_refused_and_the_previous_one_resumed() {
    let dir = WorkDir::new("rel-ckpt-flip");
    let fleet = slow_ddpg_fleet(&dir, "ckflip", 1, 60);
    wait_until(SECS, "two checkpoints", || checkpoints_saved(&fleet) >= 2);
    kill_9(&fleet, "learner");
    let ckpt = fleet.dir().join("learner.ckpt");
    let prev = fleet.dir().join("learner.prev.ckpt");
    assert!(prev.exists(), "no previous checkpoint kept");
    let mut bytes = std::fs::read(&ckpt).unwrap();
    let i = bytes.len() / 2;
    bytes[i] ^= 0x10;
    // A new file, not a write in place: killed inside a save, between keeping the previous
    // checkpoint (a hard link to the newest) and renaming the new one in, both names are one
    // file, and a write in place would damage both (common/core/src/checkpoint/mod.rs).
    std::fs::remove_file(&ckpt).unwrap();
    std::fs::write(&ckpt, &bytes).unwrap();
    ok(&fleet.run("restart", &["learner"]));
    assert_resumed_file(&fleet, "learner.prev.ckpt");
    // The damaged file is kept aside, and a newest checkpoint exists again.
    assert!(fleet.dir().join("learner.damaged.ckpt").exists());
    assert!(ckpt.exists());
    wait_finished(&fleet);
    // (What only the damaged checkpoint held is lost: the actors had forgotten it. The summary
    // counts it in sequence_gaps.)
    let s = summary(&fleet.dir());
    assert_eq!(s["episodes"], 60, "{s}");
    eprintln!(
        "flipped byte: resumed from the previous checkpoint, sequence_gaps {}",
        s["sequence_gaps"]
    );
    fleet.down_leaving_no_shared_memory();
}
