//! One fleet name, one fleet, machine-wide (issue 29): a second fleet of a running fleet's
//! name, from another run folder, is refused before it launches anything, and the first one
//! trains on its own actors' data only.

mod support;

use std::collections::BTreeSet;
use support::*;

fn signal(pid: &str, sig: &str) {
    let status = std::process::Command::new("kill")
        .args([sig, pid.trim()])
        .status()
        .expect("running kill");
    assert!(status.success(), "kill {sig} {pid}");
}

#[test]
fn a_second_fleet_of_a_running_name_is_refused_and_the_first_keeps_its_own_data() {
    let dir = WorkDir::new("twin");
    let spec = FleetSpec {
        episodes: 100,
        ..FleetSpec::default()
    };
    let a = Fleet::start(&dir, "twin", &spec);
    // Hold A's actor: A's learner waits for it, so A surely runs while B tries.
    let actor_pid = std::fs::read_to_string(a.dir().join("actor-0.pid")).unwrap();
    signal(&actor_pid, "-STOP");
    let b_runs = dir.join("runs-b");
    let args: Vec<String> = spec.args();
    let mut up = vec!["up", a.name.as_str()];
    up.extend(args.iter().map(String::as_str));
    let refused = Fleet::script(&b_runs, &up);
    signal(&actor_pid, "-CONT");
    // Was exit 0, and B's actors fed A's learner.
    let err = fails(&refused);
    let lines: Vec<&str> = err.trim().lines().collect();
    assert_eq!(lines.len(), 1, "expected one line:\n{err}");
    let a_dir = a.dir().canonicalize().unwrap();
    assert!(
        lines[0].contains(&format!("already running from {}", a_dir.display()))
            && lines[0].contains("pid "),
        "{err}"
    );
    assert!(
        !b_runs.join(&a.name).exists(),
        "the refused up made its folder"
    );

    ok(&a.run("wait", &["--timeout", "300"]));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.dir().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["episodes"], 100);
    assert_eq!(summary["sequence_gaps"], 0);
    // Every episode is of A's one actor incarnation; nothing was dropped.
    let actor = a.stats("actor-0");
    let rows = episodes(&a.dir().join("episodes.csv"));
    assert_eq!(rows.len(), 100);
    let incarnations: BTreeSet<u64> = rows.iter().map(|e| e.incarnation as u64).collect();
    assert_eq!(
        incarnations,
        BTreeSet::from([actor["incarnation"].as_u64().unwrap()])
    );
    let learner = a.stats("learner");
    for reason in ["other_instance", "invalid"] {
        assert_eq!(
            learner["dropped_messages"][reason]["experience"], 0,
            "{learner}"
        );
    }
    let instance = std::fs::read_to_string(a.dir().join("instance")).unwrap();
    assert_eq!(instance.trim().len(), 16, "{instance:?}");

    // Once A is down its name is free again, from any folder.
    a.down_leaving_no_shared_memory();
    let b = Fleet {
        name: a.name.clone(),
        runs: b_runs,
    };
    let tiny: Vec<String> = FleetSpec {
        episodes: 3,
        ..FleetSpec::default()
    }
    .args();
    let mut up = vec!["up", b.name.as_str()];
    up.extend(tiny.iter().map(String::as_str));
    ok(&Fleet::script(&b.runs, &up));
    ok(&b.run("wait", &["--timeout", "300"]));
    let b_instance = std::fs::read_to_string(b.dir().join("instance")).unwrap();
    assert_ne!(b_instance, instance, "a new fleet got the old instance");
}
