//! A tiny end-to-end run of the main job, `scripts/experiment.sh`: both domains, one seed per
//! method, a few episodes, small data; every output file must exist and be well-formed.

mod support;

use std::path::PathBuf;
use std::process::Command;
use support::WorkDir;

#[test]
fn tiny_experiment_produces_every_output() {
    let dir = WorkDir::new("experiment");
    let out = dir.join("results");
    let bin_dir = support::bin("learner").parent().unwrap().to_path_buf();
    let tag = format!("e{}", std::process::id());
    let status =
        Command::new(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts/experiment.sh"))
            .args([
                "--quick",
                "--seeds",
                "1",
                "--episodes",
                "4",
                "--pairs",
                "600",
                "--epochs",
                "2",
                "--tag",
                &tag,
            ])
            .arg("--out")
            .arg(&out)
            .env("MDNP_BIN", &bin_dir)
            .output()
            .expect("running scripts/experiment.sh");
    assert!(
        status.status.success(),
        "experiment.sh failed:\n{}\n{}",
        String::from_utf8_lossy(&status.stdout),
        String::from_utf8_lossy(&status.stderr)
    );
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
        assert!(out.join("priors").join(format!("{domain}.bin")).is_file());
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(
        md.contains("## cross") && md.contains("## pothole") && md.contains("explore_safety_rate")
    );
    // Nothing of the experiment's fleets is left in shared memory.
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with(&format!("mdnp_{tag}-")))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
