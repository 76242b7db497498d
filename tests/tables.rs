//! The results tables of README.md and docs/ are generated (`learner report --tables`) from the
//! committed summaries they name: a committed table that differs from what its summary gives
//! fails here. And the figures: every committed results folder has its first-10-episode bar
//! charts, and drawing figures changes no number of a summary.

mod support;

use std::path::{Path, PathBuf};
use support::{fails, ok, run, s, short_domain, WorkDir};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The Markdown files whose tables are generated.
const GENERATED: [&str; 4] = [
    "README.md",
    "docs/results.md",
    "docs/arms.md",
    "docs/portable.md",
];

#[test]
fn every_committed_table_equals_what_its_summary_gives() {
    let files: Vec<PathBuf> = GENERATED.iter().map(|f| repo().join(f)).collect();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        assert!(
            text.contains("<!-- table:"),
            "{} has no generated table",
            f.display()
        );
    }
    let mut args = vec!["report".to_string(), "--check".into(), "--tables".into()];
    args.extend(files.iter().map(|f| s(f).to_string()));
    ok(&run("learner", &args));
}

/// A file in `dir` with one headline table of `summary`, generated.
fn generated_file(dir: &WorkDir, summary: &Path) -> PathBuf {
    let md = dir.join("t.md");
    std::fs::write(
        &md,
        format!(
            "# t\n\n<!-- table:headline {} -->\n<!-- /table -->\n\nafter\n",
            s(summary)
        ),
    )
    .unwrap();
    ok(&run("learner", ["report", "--tables", s(&md)]));
    md
}

fn check(md: &Path) -> std::process::Output {
    run("learner", ["report", "--check", "--tables", s(md)])
}

#[test]
fn a_table_edited_by_hand_or_a_changed_summary_fails_the_check_by_name() {
    let dir = WorkDir::new("tables");
    let summary = dir.join("summary.json");
    std::fs::copy(repo().join("docs/results-full/summary.json"), &summary).unwrap();
    let md = generated_file(&dir, &summary);
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(
        text.contains("| pothole | jumpstart (mean return, first 10 episodes) |"),
        "{text}"
    );
    assert!(text.ends_with("<!-- /table -->\n\nafter\n"), "{text}");
    ok(&check(&md));
    // --headline prints the same table (what scripts/experiment.sh can show at its end).
    let printed = ok(&run("learner", ["report", "--headline", s(&summary)]));
    assert!(text.contains(&printed), "{printed}");

    // A number typed over: the check fails naming the file and the table's line.
    std::fs::write(
        &md,
        text.replacen("-423 (p = 0.013)", "-451 (p = 0.020)", 1),
    )
    .unwrap();
    let err = fails(&check(&md));
    assert!(err.contains("t.md line 3: headline"), "{err}");
    // Rewriting restores what the summary gives.
    ok(&run("learner", ["report", "--tables", s(&md)]));
    assert_eq!(std::fs::read_to_string(&md).unwrap(), text);

    // The summary changes: the committed table is stale.
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    v["cross"]["cap"]["jumpstart"]["mean"] = serde_json::json!(-5000.0);
    std::fs::write(&summary, v.to_string()).unwrap();
    let err = fails(&check(&md));
    assert!(err.contains("t.md line 3"), "{err}");
}

#[test]
fn a_bad_table_marker_is_one_error_line() {
    let dir = WorkDir::new("tables-bad");
    let cases = [
        (
            "<!-- table:nosuch x.json -->\n<!-- /table -->\n",
            "unknown table kind `nosuch`",
        ),
        ("<!-- table:headline x.json -->\nno end\n", "has no closing"),
        (
            "<!-- table:headline missing.json -->\n<!-- /table -->\n",
            "missing.json",
        ),
        ("no marker at all\n", "holds no table marker"),
    ];
    for (text, want) in cases {
        let md = dir.join("bad.md");
        std::fs::write(&md, text).unwrap();
        let err = fails(&run("learner", ["report", "--tables", s(&md)]));
        assert!(err.contains(want), "{text:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        // nothing was rewritten
        assert_eq!(std::fs::read_to_string(&md).unwrap(), text);
    }
}

/// Every committed folder with a summary.json has a first-10-episode bar chart per domain.
#[test]
fn every_committed_results_folder_has_its_bar_charts() {
    fn walk(dir: &Path, found: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, found);
            } else if p.file_name().is_some_and(|n| n == "summary.json") {
                found.push(p);
            }
        }
    }
    let mut summaries = Vec::new();
    walk(&repo().join("docs"), &mut summaries);
    assert!(summaries.len() >= 3, "{summaries:?}");
    for summary in summaries {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
        for domain in v.as_object().unwrap().keys() {
            let png = summary.with_file_name(format!("{domain}_first10.png"));
            assert!(
                png.is_file(),
                "no {} (learner report --redraw {})",
                png.display(),
                summary.parent().unwrap().display()
            );
        }
    }
}

#[test]
fn figures_change_no_number_of_the_summary_and_redraw_needs_only_the_summary() {
    let dir = WorkDir::new("tables-figures");
    let domain = short_domain(&dir, "cross", 40);
    let prior = support::tiny_prior_for(&dir, &domain);
    for (method, seed) in [("ddpg", 1), ("ddpg", 2), ("cap", 1), ("cap", 2)] {
        let extra: Vec<String> = if method == "cap" {
            vec!["--prior".into(), prior.clone()]
        } else {
            vec![]
        };
        let out = dir.join(format!("runs/{method}-{seed}"));
        let mut args: Vec<String> = [
            "--solo",
            "--domain",
            &domain,
            "--method",
            method,
            "--episodes",
            "12",
            "--seed",
        ]
        .iter()
        .map(|a| a.to_string())
        .collect();
        args.extend([seed.to_string(), "--out".into(), s(&out).into()]);
        args.extend(extra);
        ok(&run("learner", &args));
    }
    let report = |out: &str, smooth: &str| -> PathBuf {
        let out = dir.join(out);
        ok(&run(
            "learner",
            [
                "report",
                "--runs",
                s(&dir.join("runs")),
                "--out",
                s(&out),
                "--smooth",
                smooth,
            ],
        ));
        out
    };
    let (raw, smooth) = (report("raw", "1"), report("smooth", "5"));
    let summary = |d: &Path| std::fs::read_to_string(d.join("summary.json")).unwrap();
    assert_eq!(summary(&raw), summary(&smooth));
    for f in ["return", "safety", "explore_safety", "first10"] {
        assert!(
            raw.join(format!("cross_{f}.png")).is_file(),
            "cross_{f}.png"
        );
    }
    // The curves differ (smoothed), the bar chart does not depend on the window.
    let bytes = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_ne!(
        bytes(&raw, "cross_return.png"),
        bytes(&smooth, "cross_return.png")
    );
    assert_eq!(
        bytes(&raw, "cross_first10.png"),
        bytes(&smooth, "cross_first10.png")
    );

    // --redraw: the bar chart again from summary.json alone, the summary untouched.
    let alone = dir.join("alone");
    std::fs::create_dir_all(&alone).unwrap();
    std::fs::copy(raw.join("summary.json"), alone.join("summary.json")).unwrap();
    ok(&run("learner", ["report", "--redraw", s(&alone)]));
    assert_eq!(
        bytes(&alone, "cross_first10.png"),
        bytes(&raw, "cross_first10.png")
    );
    assert_eq!(summary(&alone), summary(&raw));
    let err = fails(&run(
        "learner",
        ["report", "--redraw", s(&dir.join("nothing"))],
    ));
    assert!(err.contains("summary.json"), "{err}");
}

/// `learner report` aggregates its runs in run folder name order (what a shell glob gives), so
/// summary.json is byte-identical whatever the order of the `--runs` arguments (three seeds:
/// with two, every sum is the same either way).
#[test]
fn report_does_not_depend_on_the_order_of_its_runs() {
    let dir = WorkDir::new("tables-order");
    let domain = short_domain(&dir, "cross", 40);
    let runs: Vec<PathBuf> = [1, 2, 10]
        .iter()
        .map(|seed| {
            let out = dir.join(format!("runs/ddpg-s{seed}"));
            let (seed, episodes) = (seed.to_string(), "12");
            ok(&run(
                "learner",
                [
                    "--solo",
                    "--domain",
                    &domain,
                    "--method",
                    "ddpg",
                    "--episodes",
                    episodes,
                    "--seed",
                    &seed,
                    "--out",
                    s(&out),
                ],
            ));
            out
        })
        .collect();
    let summary = |name: &str, order: &[usize]| -> Vec<u8> {
        let out = dir.join(name);
        let mut args = vec!["report".to_string(), "--runs".into()];
        args.extend(order.iter().map(|&i| s(&runs[i]).to_string()));
        args.extend(["--out".into(), s(&out).into()]);
        ok(&run("learner", &args));
        std::fs::read(out.join("summary.json")).unwrap()
    };
    let (seed_order, reversed) = (summary("a", &[0, 1, 2]), summary("b", &[2, 1, 0]));
    assert!(!seed_order.is_empty());
    assert!(
        seed_order == reversed,
        "summary.json depends on the order of --runs"
    );
    assert_eq!(seed_order, summary("c", &[1, 0, 2]));
}
