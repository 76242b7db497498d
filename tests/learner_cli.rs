//! End-to-end tests of `learner --solo`, `learner report` and the learner's input checks.

mod support;

use support::{domain_file, fails, ok, run, run_line, s, WorkDir};

#[test]
fn solo_run_writes_episodes_summary_and_trajectory() {
    let dir = WorkDir::new("solo");
    let out = dir.join("run");
    let traj = dir.join("traj.csv");
    let domain = domain_file(&dir, "short.toml", "cross", "max_steps = 30\n");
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
    let bad = domain_file(&dir, "bad.toml", "cross", "width = 3\n");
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
    // A 1 µs cost keeps the test fast; what matters is that it is parsed and recorded.
    let domain = domain_file(
        &dir,
        "slow.toml",
        "cross",
        "max_steps = 20\nstep_cost = \"wait:1us\"\n",
    );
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

/// A policy whose greedy action is `action` everywhere (zero weights, the output's bias at the
/// action's atanh), on `domain`.
fn constant_policy(
    domain: &common::domain::Domain,
    action: [f32; 2],
) -> common::final_policy::FinalPolicy {
    let mut actor = common::ddpg::new_actor(&common::ddpg::DdpgConfig::default());
    for layer in &mut actor.layers {
        layer.w.fill(0.0);
        layer.b.fill(0.0);
    }
    let last = actor.layers.last_mut().unwrap();
    last.b[0] = action[0].atanh();
    last.b[1] = action[1].atanh();
    common::final_policy::FinalPolicy {
        domain: domain.clone(),
        actor,
        method: "ddpg".into(),
        seed: 0,
        updates: 0,
    }
}

#[test]
fn export_expert_keeps_only_a_safe_trajectory_to_the_goal_with_a_new_task_id() {
    let dir = WorkDir::new("export");
    // A run writes its final policy.
    let run_dir = support::solo_run(
        &dir,
        "--domain pothole --method ddpg --episodes 2 --seed 1 --warmup 64",
    );
    assert!(common::final_policy::FinalPolicy::load(&run_dir.join("policy.bin")).is_ok());

    // No potholes, start and goal 10 apart on a line: a policy that heads right is an expert.
    let domain = common::domain::Domain::from_toml(
        "base = \"pothole\"\npotholes = []\nstart = [5.0, 25.0]\ngoal = [15.0, 25.0]\n",
    )
    .unwrap();
    // A run folder `name` with only the final policy of a constant `action`.
    let policy_run = |name: &str, action: [f32; 2]| {
        let run = dir.join(name);
        std::fs::create_dir_all(&run).unwrap();
        constant_policy(&domain, action)
            .save(&run.join("policy.bin"))
            .unwrap();
        run
    };
    // `learner export-expert --run RUN --out OUT REST`.
    let export = |run: &std::path::Path, out: &std::path::Path, rest: &str| {
        run_line(
            "learner",
            &format!("export-expert --run {} --out {} {rest}", s(run), s(out)),
        )
    };
    let existing = dir.join("old.csv");
    std::fs::write(&existing, "task,sx,sy,ax,ay\n4,1,1,0,0\n9,2,2,0,0\n").unwrap();
    let expert_run = policy_run("expert", [0.9, 0.0]);
    let pairs = dir.join("pairs.csv");
    let out = ok(&export(
        &expert_run,
        &pairs,
        &format!("--after {}", s(&existing)),
    ));
    let j: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(j["kept"], true, "{j}");
    assert_eq!(j["task_id"], 10);
    let d = common::prior_model::ExpertData::read_csv(&pairs).unwrap();
    assert_eq!(d.len() as u64, j["pairs"].as_u64().unwrap());
    assert!(d.task.iter().all(|&t| t == 10));
    // The pairs replay from the start to the goal with safety 0.
    let mut env = common::domain::Env::target(&domain);
    let mut last = None;
    for (st, a) in d.states.iter().zip(&d.actions) {
        assert_eq!(env.state, *st);
        let step = env.step(*a).unwrap();
        assert_eq!(step.safety(), 0);
        last = Some(step);
    }
    assert!(last.unwrap().terminated);

    // Heading left into the wall: no expert, nothing written.
    let wall_run = policy_run("wall", [-0.9, 0.0]);
    let none = dir.join("none.csv");
    let out = ok(&export(&wall_run, &none, "--task-id 3"));
    let j: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(
        (j["kept"].as_bool(), j["pairs"].as_u64()),
        (Some(false), Some(0))
    );
    assert!(j["safety"].as_u64().unwrap() > 0, "{j}");
    assert!(!none.exists());

    // A folder without a finished run, and a missing task id: one line each.
    let err = fails(&export(&dir.join("nothing"), &none, "--task-id 1"));
    assert!(
        err.contains("policy.bin") && err.trim().lines().count() == 1,
        "{err}"
    );
    let err = fails(&export(&expert_run, &none, ""));
    assert!(err.contains("--task-id"), "{err}");
}

#[test]
fn continual_plan_is_seeded_and_report_aggregates_the_three_arms() {
    let dir = WorkDir::new("continual");
    let exp = dir.join("exp");
    let plan = |out: &std::path::Path| {
        ok(&run_line(
            "learner",
            &format!(
                "continual plan --domain pothole --tasks 2 --seeds 2 --out {}",
                s(out)
            ),
        ))
    };
    plan(&exp);
    let again = dir.join("again");
    plan(&again);
    let task = |root: &std::path::Path, name: &str| {
        std::fs::read_to_string(root.join("tasks").join(name)).unwrap()
    };
    assert_eq!(task(&exp, "s1-t2.toml"), task(&again, "s1-t2.toml"));
    assert_ne!(task(&exp, "s0-t1.toml"), task(&exp, "s0-t2.toml"));
    assert_ne!(task(&exp, "s0-t1.toml"), task(&exp, "s1-t1.toml"));
    // Every planned task is a valid pothole task.
    let d = common::domain::Domain::from_path(&exp.join("tasks/s1-t1.toml")).unwrap();
    assert!(d.same_environment(&common::domain::Domain::pothole()));
    assert!(d.task_point_ok(d.task.start) && d.task_point_ok(d.task.goal));

    // Tiny runs in every arm's place (the report reads summaries, episodes and exports).
    let mut jumpstarts = std::collections::HashMap::new();
    for (i, arm) in ["continual", "frozen", "ddpg"].iter().enumerate() {
        for seed in 0..2 {
            for k in 1..=2 {
                let run_dir = exp.join(arm).join(format!("s{seed}-t{k}"));
                let out = ok(&run_line("learner", &format!("--solo --domain {} --method ddpg --episodes 2 --warmup 64 --seed {} --out {}", s(&exp.join(format!("tasks/s{seed}-t{k}.toml"))), 10 * i + 3 * seed + k, s(&run_dir))));
                let summary: serde_json::Value =
                    serde_json::from_str(out.lines().last().unwrap()).unwrap();
                jumpstarts.insert(
                    (arm.to_string(), seed, k),
                    summary["jumpstart"].as_f64().unwrap(),
                );
                if *arm == "continual" {
                    let export = ok(&run_line(
                        "learner",
                        &format!(
                            "export-expert --run {} --out {} --task-id 1",
                            s(&run_dir),
                            s(&run_dir.join("pairs.csv"))
                        ),
                    ));
                    std::fs::write(run_dir.join("export.json"), export.lines().last().unwrap())
                        .unwrap();
                }
            }
        }
    }
    let report = dir.join("report");
    let md = ok(&run_line(
        "learner",
        &format!("continual report --dir {} --out {}", s(&exp), s(&report)),
    ));
    assert!(md.contains("| 2 |"), "{md}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("continual.json")).unwrap())
            .unwrap();
    let cells = j["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 3 * 3 * 2);
    let cell = cells
        .iter()
        .find(|c| c["arm"] == "frozen" && c["metric"] == "jumpstart" && c["task"] == 2)
        .unwrap();
    let want = (jumpstarts[&("frozen".to_string(), 0, 2)]
        + jumpstarts[&("frozen".to_string(), 1, 2)])
        / 2.0;
    assert!(
        (cell["stats"]["mean"].as_f64().unwrap() - want).abs() < 1e-9,
        "{cell}"
    );
    // Later tasks: per seed the difference at task 2 (the only later task), then the mean.
    let later = j["later_tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["metric"] == "jumpstart" && l["a"] == "continual" && l["b"] == "frozen")
        .unwrap();
    let d: f64 = (0..2)
        .map(|s| {
            jumpstarts[&("continual".to_string(), s, 2)] - jumpstarts[&("frozen".to_string(), s, 2)]
        })
        .sum::<f64>()
        / 2.0;
    assert!(
        (later["stats"]["mean"].as_f64().unwrap() - d).abs() < 1e-9,
        "{later}"
    );
    for stem in ["jumpstart", "safety_first10", "explore_safety"] {
        assert!(report.join(format!("continual_{stem}.png")).exists());
    }
    // A missing run is named.
    std::fs::remove_file(exp.join("ddpg/s1-t2/summary.json")).unwrap();
    let err = fails(&run_line(
        "learner",
        &format!("continual report --dir {} --out {}", s(&exp), s(&report)),
    ));
    assert!(
        err.contains("s1-t2") && err.contains("summary.json"),
        "{err}"
    );
}
