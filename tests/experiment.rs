//! Tiny end-to-end runs of the main job, `scripts/experiment.sh`: both domains, one seed per
//! method, a few episodes, small data; every output file must exist and be well-formed, and the
//! default (lockstep) mode must give the same numbers however loaded the machine is.

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use support::{domain_file, WorkDir};

/// The small held-out pothole layout the experiment tests target.
const ONE_POTHOLE: &str = "potholes = [[20.0, 30.0, 6.0]]\n";

/// Runs `scripts/experiment.sh --quick --seeds 1 --pairs 600 --epochs 2 --tag TAG --out OUT`
/// plus `extra`, panics unless it succeeds, and returns its stdout.
fn experiment(out: &Path, tag: &str, extra: &[&str]) -> String {
    let bin_dir = support::bin("learner").parent().unwrap().to_path_buf();
    let status =
        Command::new(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts/experiment.sh"))
            .args([
                "--quick", "--seeds", "1", "--pairs", "600", "--epochs", "2", "--tag", tag,
            ])
            .args(extra)
            .arg("--out")
            .arg(out)
            .env("MDNP_BIN", &bin_dir)
            .output()
            .expect("running scripts/experiment.sh");
    assert!(
        status.status.success(),
        "experiment.sh failed:\n{}\n{}",
        String::from_utf8_lossy(&status.stdout),
        String::from_utf8_lossy(&status.stderr)
    );
    String::from_utf8_lossy(&status.stdout).into_owned()
}

/// An experiment's `summary.json` in `dir` without `actor_held_s`, a wall time: the one figure
/// machine load may change.
fn summary_without_wall_time(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for arms in v.as_object_mut().unwrap().values_mut() {
        for figures in arms.as_object_mut().unwrap().values_mut() {
            figures.as_object_mut().unwrap().remove("actor_held_s");
        }
    }
    v
}

#[test]
fn tiny_experiment_produces_every_output() {
    let dir = WorkDir::new("experiment");
    let root = dir.join("results");
    let tag = format!("e{}", std::process::id());
    let stdout = experiment(&root, &tag, &["--episodes", "4"]);
    let out = root.join("lockstep");
    // The plan and an ETA first, the headline table of the summary last.
    let plan = stdout.find("[plan] stages:").expect("the plan");
    assert!(stdout.contains("[plan] ETA about"), "{stdout}");
    let headline = support::ok(&support::run(
        "learner",
        [
            "report",
            "--headline",
            support::s(&out.join("summary.json")),
        ],
    ));
    assert!(headline.contains("jumpstart"), "{headline}");
    let at = stdout.find(&headline).expect("the headline table");
    assert!(plan < stdout.find("[runs]").unwrap() && at > stdout.find("[report]").unwrap());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for domain in ["cross", "pothole"] {
        for method in ["ddpg", "cap"] {
            for metric in [
                "jumpstart",
                "asymptotic",
                "total_safety",
                "safety_first10",
                "safety_first50",
                "explore_safety_rate",
                "time_to_threshold",
                "goal_frac_last20",
                "explore_unsafe_prior",
                "explore_unsafe_uniform",
                "explore_safety_first10",
                "greedy_safety_first10",
                "policy_lag_updates_p99",
                "actor_held_s",
                "prior_fallbacks",
            ] {
                let m = &summary[domain][method][metric];
                assert!(m["mean"].is_number(), "{domain}/{method}/{metric}: {m}");
                assert_eq!(m["values"].as_array().unwrap().len(), 1);
                assert!(m["ci95"].is_array());
            }
            let run = out.join("runs").join(format!("{tag}-{domain}-{method}-s1"));
            assert!(
                run.join("episodes.csv").is_file() && run.join("summary.json").is_file(),
                "{}",
                run.display()
            );
        }
        assert!(summary[domain]["cap_vs_ddpg"]["jumpstart"]["diff"].is_number());
        for fig in [
            "return",
            "safety",
            "explore_safety",
            "expert_data",
            "prior_samples",
            "prior_density",
        ] {
            let png = out.join(format!("{domain}_{fig}.png"));
            let bytes = std::fs::read(&png).unwrap_or_else(|_| panic!("missing {}", png.display()));
            assert_eq!(
                &bytes[..8],
                b"\x89PNG\r\n\x1a\n",
                "{} is not a PNG",
                png.display()
            );
        }
        assert!(root.join("priors").join(format!("{domain}.bin")).is_file());
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(
        md.contains("## cross") && md.contains("## pothole") && md.contains("explore_safety_rate")
    );
    // Each domain's expert source is named, from what `prior collect` recorded.
    let experts: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("experts.json")).unwrap()).unwrap();
    assert_eq!(experts["cross"]["source"], "scripted", "{experts}");
    assert_eq!(experts["pothole"]["source"], "planner", "{experts}");
    assert_eq!(experts["cross"]["pairs"], 600, "{experts}");
    assert!(
        md.contains("Expert data: the scripted expert, 600 pairs")
            && md.contains("Expert data: the planner experts"),
        "{md}"
    );
    // The stages' wall times, for BENCHMARKS.md.
    let stages: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("stages.json")).unwrap()).unwrap();
    assert_eq!(stages["runs"], 4, "{stages}");
    for key in [
        "total_s",
        "runs_s",
        "collect-pothole_s",
        "train-cross_s",
        "report_s",
    ] {
        assert!(stages[key].is_u64(), "{key}: {stages}");
    }
    // Nothing of the experiment's fleets is left in shared memory.
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with(&format!("mdnp_{tag}-")))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// Every arm on pothole and on a domain file: one entry per arm with every metric, each arm
/// tested against ddpg and cap, its prior trained, the file's report in its own folder; the
/// shield's exploration is safer than uniform exploration.
#[test]
fn tiny_experiment_runs_every_arm_and_a_domain_file() {
    let dir = WorkDir::new("experiment-arms");
    let root = dir.join("results");
    let tag = format!("a{}", std::process::id());
    let file = domain_file(&dir, "mini.toml", "pothole", ONE_POTHOLE);
    let arms = "ddpg cap uniform-shield cap-shield cap-cover cap-dagger cap-goal";
    let domains = format!("pothole {}", file.display());
    experiment(
        &root,
        &tag,
        &["--episodes", "4", "--arms", arms, "--domains", &domains],
    );
    let out = root.join("lockstep");
    let read = |p: PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
    };
    for (summary, domain) in [
        (read(out.join("summary.json")), "pothole"),
        (read(out.join("mini").join("summary.json")), "pothole"),
    ] {
        for arm in arms.split(' ') {
            for metric in [
                "jumpstart",
                "explore_safety_rate",
                "explore_unsafe_prior",
                "safety_first10",
            ] {
                assert!(
                    summary[domain][arm][metric]["mean"].is_number(),
                    "{arm}/{metric}: {summary}"
                );
            }
            if arm != "ddpg" {
                assert!(summary[domain][format!("{arm}_vs_ddpg")]["jumpstart"]["diff"].is_number());
            }
            if arm != "ddpg" && arm != "cap" {
                assert!(
                    summary[domain][format!("{arm}_vs_cap")]["safety_first10"]["p_value"]
                        .is_number()
                        || summary[domain][format!("{arm}_vs_cap")]["safety_first10"]["diff"]
                            .is_number()
                );
            }
        }
        let rate = |arm: &str| {
            summary[domain][arm]["explore_safety_rate"]["mean"]
                .as_f64()
                .unwrap()
        };
        assert!(
            rate("uniform-shield") < 0.5 * rate("ddpg"),
            "{} vs {}",
            rate("uniform-shield"),
            rate("ddpg")
        );
    }
    for stem in [
        "pothole",
        "pothole-cover",
        "pothole-dagger",
        "mini",
        "mini-cover",
        "mini-dagger",
    ] {
        assert!(
            root.join("priors").join(format!("{stem}.bin")).is_file(),
            "{stem}"
        );
    }
    assert!(out.join("mini").join("pothole_return.png").is_file());
    let dagger = std::fs::read_to_string(root.join("priors").join("pothole-dagger.csv")).unwrap();
    let base = std::fs::read_to_string(root.join("priors").join("pothole.csv")).unwrap();
    assert!(
        dagger.starts_with(&base[..base.len() - 1]),
        "DAgger data begins with the expert data"
    );
    assert!(dagger.lines().count() > base.lines().count());
}

/// `--solo` runs every (domain, arm, seed) in one process: the same numbers as the lockstep
/// fleets, shielded arm included.
#[test]
fn solo_mode_gives_the_lockstep_numbers() {
    let dir = WorkDir::new("experiment-solo");
    let tag = format!("s{}", std::process::id());
    let args = [
        "--domains",
        "cross",
        "--episodes",
        "4",
        "--arms",
        "cap uniform-shield",
    ];
    experiment(&dir.join("r"), &tag, &args);
    let mut solo = args.to_vec();
    solo.extend(["--solo", "--priors"]);
    let priors = dir.join("r").join("priors");
    solo.push(priors.to_str().unwrap());
    experiment(&dir.join("r"), &tag, &solo);
    let read = |mode: &str| summary_without_wall_time(&dir.join("r").join(mode));
    let (lockstep, solo) = (read("lockstep"), read("solo"));
    assert!(
        lockstep["cross"]["uniform-shield"]["jumpstart"]["mean"].is_number(),
        "{lockstep}"
    );
    assert_eq!(lockstep, solo);
}

/// The same command twice, the second time beside two threads that keep both cores busy: the
/// experiment's summary is identical except for its wall-time figures.
#[test]
fn lockstep_experiment_gives_the_same_numbers_beside_a_cpu_hog() {
    let dir = WorkDir::new("experiment-repro");
    let tag = format!("r{}", std::process::id());
    let args = ["--domains", "cross", "--episodes", "6"];
    experiment(&dir.join("a"), &tag, &args);
    let stop = AtomicBool::new(false);
    // Stops the hogs however the run ends: a failed run panics, and the scope would otherwise
    // wait for the hogs forever.
    struct Stop<'a>(&'a AtomicBool);
    impl Drop for Stop<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Relaxed);
        }
    }
    std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| {
                let mut x = 1u64;
                while !stop.load(Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            });
        }
        let _stop = Stop(&stop);
        experiment(&dir.join("b"), &tag, &args);
    });
    let read = |run: &str| summary_without_wall_time(&dir.join(run).join("lockstep"));
    let (a, b) = (read("a"), read("b"));
    assert!(a["cross"]["cap"]["jumpstart"]["mean"].is_number(), "{a}");
    assert_eq!(a, b, "the lockstep experiment differs between two runs");
}

#[test]
fn experiment_refuses_a_domain_whose_steps_cost_something() {
    let dir = WorkDir::new("exp-step-cost");
    let domain = domain_file(&dir, "slow.toml", "cross", "step_cost = \"busy:100us\"\n");
    let out = dir.join("out");
    let bin_dir = support::bin("learner").parent().unwrap().to_path_buf();
    let run = Command::new(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts/experiment.sh"))
        .args(["--quick", "--domains"])
        .arg(&domain)
        .arg("--out")
        .arg(&out)
        .env("MDNP_BIN", bin_dir)
        .output()
        .expect("running scripts/experiment.sh");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("slow.toml") && stderr.contains("step_cost") && stderr.lines().count() == 1,
        "{stderr}"
    );
    assert!(!out.exists(), "nothing is made before the refusal");
}

/// The portable arms (docs/portable.md): one perception prior, trained on the built-in
/// layouts' data only (the files any experiment collects for them, whatever its targets),
/// serves every target's lockstep runs unchanged; `cap-gated`'s prior is the method's network
/// with the gate.
#[test]
fn portable_priors_never_collect_or_train_on_the_target() {
    use common::prior_model::PriorModel;
    let dir = WorkDir::new("experiment-portable");
    let tag = format!("p{}", std::process::id());
    let pothole = domain_file(&dir, "tp.toml", "pothole", ONE_POTHOLE);
    let cross = domain_file(&dir, "tc.toml", "cross", "corridors = [20.0, 36.0]\n");
    let arms = "ddpg cap-portable cap-portable-dagger cap-gated";
    let both = format!("{} {}", pothole.display(), cross.display());
    experiment(
        &dir.join("a"),
        &tag,
        &["--episodes", "4", "--arms", arms, "--domains", &both],
    );
    let priors = |run: &str| dir.join(run).join("priors");
    let load = |path: PathBuf| {
        let mut m = PriorModel::load(&path).unwrap();
        m.train.wall_s = 0.0;
        m
    };
    let names =
        |m: &PriorModel| -> Vec<String> { m.data_sources.iter().map(|s| s.name.clone()).collect() };
    let portable = load(priors("a").join("portable.bin"));
    assert!(portable.perception());
    assert_eq!(names(&portable), ["src-pothole.csv", "src-cross.csv"]);
    let dagger = load(priors("a").join("portable-dagger.bin"));
    assert_eq!(
        names(&dagger),
        ["src-pothole-dagger.csv", "src-cross-dagger.csv"]
    );
    // Its data are the built-in layouts' experts as `prior collect` writes them for any
    // experiment (whatever its targets): the same fingerprints.
    for (source, domain, file) in [
        (&portable.data_sources[0], "pothole", "planner"),
        (&portable.data_sources[1], "cross", "scripted"),
    ] {
        let fresh = dir.join(format!("{domain}.csv"));
        support::ok(&support::run_line(
            "prior",
            &format!(
                "collect --domain {domain} --source {file} --pairs 600 --seed 1 --out {}",
                support::s(&fresh)
            ),
        ));
        let data = common::prior_model::ExpertData::read_csv(&fresh).unwrap();
        assert_eq!((source.pairs, source.hash), (data.len(), data.hash()));
    }
    for target in ["tp", "tc"] {
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("a/lockstep").join(target).join("summary.json"))
                .unwrap(),
        )
        .unwrap();
        let kind = if target == "tp" { "pothole" } else { "cross" };
        for arm in arms.split(' ') {
            assert!(
                summary[kind][arm]["explore_safety_rate"]["mean"].is_number(),
                "{target}/{arm}: {summary}"
            );
        }
        // Its safety map on the target; nothing portable trained on the target's data.
        assert!(priors("a")
            .join(format!("{target}-portable.safety.json"))
            .is_file());
        let method = load(priors("a").join(format!("{target}.bin")));
        let gated = load(priors("a").join(format!("{target}-gated.bin")));
        assert_eq!(gated.mdn, method.mdn);
        assert!(gated.gate.is_some() && method.gate.is_none());
    }
}
