//! End-to-end tests of `learner --solo`, `learner report` and the learner's input checks.

mod support;

use support::{fails, ok, run, run_line, s, WorkDir};

#[test]
fn solo_run_writes_episodes_summary_and_trajectory() {
    let dir = WorkDir::new("solo");
    let out = dir.join("run");
    let traj = dir.join("traj.csv");
    let domain = dir.join("short.toml");
    std::fs::write(&domain, "base = \"cross\"\nmax_steps = 30\n").unwrap();
    let stdout = ok(&run_line("learner", &format!("--solo --domain {} --method ddpg --episodes 4 --seed 3 --warmup 64 --out {} --record {}", s(&domain), s(&out), s(&traj))));
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["episodes"], 4);
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary, file);
    let mut episodes = csv::Reader::from_path(out.join("episodes.csv")).unwrap();
    let lengths: Vec<u64> = episodes
        .records()
        .map(|r| r.unwrap()[3].parse().unwrap())
        .collect();
    assert_eq!(lengths.len(), 4);
    // The trajectory has one row per step of every episode.
    let rows = csv::Reader::from_path(&traj).unwrap().records().count() as u64;
    assert_eq!(rows, lengths.iter().sum::<u64>());
    assert_eq!(file["transitions"].as_u64().unwrap(), rows);

    // The same seed reproduces the run's episodes (all but wall time).
    let out2 = dir.join("run2");
    ok(&run_line(
        "learner",
        &format!(
            "--solo --domain {} --method ddpg --episodes 4 --seed 3 --warmup 64 --out {}",
            s(&domain),
            s(&out2)
        ),
    ));
    assert_eq!(
        support::episodes_but_wall_time(&out.join("episodes.csv")),
        support::episodes_but_wall_time(&out2.join("episodes.csv"))
    );

    // report aggregates it.
    let report = dir.join("report");
    ok(&run_line(
        "learner",
        &format!(
            "report --runs {} {} --out {}",
            s(&out),
            s(&out2),
            s(&report)
        ),
    ));
    let agg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(agg["cross"]["ddpg"]["jumpstart"]["n"], 2);
    assert!(report.join("cross_return.png").is_file());
    assert!(std::fs::read_to_string(report.join("summary.md"))
        .unwrap()
        .contains("explore_safety_rate"));
}

#[test]
fn bad_learner_input_is_refused_cleanly() {
    let dir = WorkDir::new("learner-bad");
    let out = s(&dir.join("o")).to_string();
    // cap without a prior.
    let err = fails(&run_line(
        "learner",
        &format!("--solo --method cap --episodes 1 --out {}", &out),
    ));
    assert!(err.contains("--prior"), "{err}");
    // A prior file that is not a model.
    let junk = dir.join("junk.bin");
    std::fs::write(&junk, b"not a model at all").unwrap();
    let err = fails(&run_line(
        "learner",
        &format!(
            "--solo --method cap --prior {} --episodes 1 --out {}",
            s(&junk),
            &out
        ),
    ));
    assert!(err.contains("junk.bin"), "{err}");
    // Invalid numbers.
    let err = fails(&run_line(
        "learner",
        &format!("--solo --episodes 0 --out {}", &out),
    ));
    assert!(err.contains("--episodes"), "{err}");
    let err = fails(&run_line(
        "learner",
        &format!("--solo --reward-scale NaN --out {}", &out),
    ));
    assert!(err.contains("--reward-scale"), "{err}");
    // A domain file with an unknown key (clap reports it: exit 2, not a panic).
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "base = \"cross\"\nwidth = 3\n").unwrap();
    let o = run_line(
        "learner",
        &format!("--solo --domain {} --out {}", s(&bad), &out),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && o.status.code() != Some(101), "{err}");
    assert!(err.contains("width"), "{err}");
    let o = run("learner", ["--solo", "--method", "sarsa"]);
    assert!(!o.status.success() && o.status.code() != Some(101));
    assert!(String::from_utf8_lossy(&o.stderr).contains("sarsa"));
}

#[test]
fn step_cost_is_recorded_overridable_and_refused_by_report() {
    let dir = WorkDir::new("step-cost");
    let domain = dir.join("slow.toml");
    // A 1 µs cost keeps the test fast; what matters is that it is parsed and recorded.
    std::fs::write(
        &domain,
        "base = \"cross\"\nmax_steps = 20\nstep_cost = \"wait:1us\"\n",
    )
    .unwrap();
    let solo = |out: &std::path::Path, extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "--solo",
            "--domain",
            s(&domain),
            "--method",
            "ddpg",
            "--episodes",
            "2",
            "--warmup",
            "64",
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        ok(&run("learner", args));
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
    };
    let from_file = dir.join("file");
    assert_eq!(solo(&from_file, &[])["step_cost"], "wait:1us");
    let from_flag = dir.join("flag");
    assert_eq!(
        solo(&from_flag, &["--step-cost", "busy:2us"])["step_cost"],
        "busy:2us"
    );
    let free = dir.join("free");
    assert_eq!(solo(&free, &["--step-cost", "none"])["step_cost"], "none");

    // A chapter-6 report refuses a run whose steps cost something, naming it.
    let err = fails(&run(
        "learner",
        [
            "report",
            "--runs",
            s(&free),
            s(&from_flag),
            "--out",
            s(&dir.join("report")),
        ],
    ));
    assert!(
        err.contains("busy:2us") && err.contains("flag") && err.lines().count() == 1,
        "{err}"
    );
    ok(&run(
        "learner",
        [
            "report",
            "--runs",
            s(&free),
            "--out",
            s(&dir.join("report")),
        ],
    ));

    // A malformed cost is one clear line, from the flag and from the file.
    let err = fails(&run(
        "learner",
        [
            "--solo",
            "--step-cost",
            "wait:5s",
            "--out",
            s(&dir.join("x")),
        ],
    ));
    assert!(err.contains("--step-cost") && err.contains("unit"), "{err}");
    std::fs::write(&domain, "base = \"cross\"\nstep_cost = \"spin:1us\"\n").unwrap();
    let err = fails(&run(
        "learner",
        ["--solo", "--domain", s(&domain), "--out", s(&dir.join("x"))],
    ));
    assert!(err.contains("step_cost") && err.contains("spin"), "{err}");
}
