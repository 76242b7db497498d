//! `learner bench --compare` on real `prior bench` figures: unchanged figures pass, and a
//! slowdown injected through `MDNP_BENCH_SLOWDOWN` fails the comparison naming the figure.

mod support;

use std::path::Path;
use std::process::Command;
use support::{bin, ok, run, run_line, s, tiny_prior, WorkDir};

/// One `prior bench` on `model` with small budgets; its JSON line.
fn prior_bench(model: &Path, slowdown: Option<&str>) -> String {
    let mut cmd = Command::new(bin("prior"));
    cmd.args([
        "bench",
        "--model",
        s(model),
        "--samples",
        "500",
        "--roundtrips",
        "300",
        "--batches",
        "100",
        "--rounds",
        "3",
    ]);
    match slowdown {
        Some(f) => cmd.env("MDNP_BENCH_SLOWDOWN", f),
        None => cmd.env_remove("MDNP_BENCH_SLOWDOWN"),
    };
    let out = ok(&cmd.output().unwrap());
    out.lines().last().expect("a JSON line").to_string()
}

fn records(dir: &WorkDir, name: &str, json: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!("machine\tload before (uptime)\ttest\nprior\tprior bench --model m.bin\t{json}\n"),
    )
    .unwrap();
    p
}

#[test]
fn compare_passes_unchanged_figures_and_fails_an_injected_slowdown_by_name() {
    let dir = WorkDir::new("bench-compare");
    let model = std::path::PathBuf::from(tiny_prior(&dir));
    // "Committed": one run rendered the way scripts/bench.sh writes BENCHMARKS.md.
    let unchanged = prior_bench(&model, None);
    // Every request size reports the in-process timing repeated after the IPC one, as a ratio
    // of the same work timed twice, and the rendered table shows it.
    let figures: serde_json::Value = serde_json::from_str(&unchanged).unwrap();
    for key in [
        "b1_inprocess_repeat",
        "b8_inprocess_repeat",
        "b64_inprocess_repeat",
        "inprocess_repeat_batched",
    ] {
        let r = figures[key]
            .as_f64()
            .unwrap_or_else(|| panic!("no {key}: {unchanged}"));
        assert!(r.is_finite() && r > 0.0, "{key} = {r}");
    }
    assert_eq!(
        figures["inprocess_repeat_batched"],
        figures["b64_inprocess_repeat"]
    );
    let base = records(&dir, "base.tsv", &unchanged);
    let committed = dir.join("BENCHMARKS.md");
    let json = dir.join("BENCHMARKS.json");
    let md = ok(&run(
        "learner",
        ["bench", "--report", s(&base), "--json", s(&json)],
    ));
    assert!(md.contains("(in-process timed again: "), "{md}");
    assert!(md.contains("[BENCHMARKS.json](BENCHMARKS.json)"), "{md}");
    std::fs::write(&committed, md).unwrap();
    // The records read back: rendering them again gives the same file.
    assert_eq!(
        ok(&run("learner", ["bench", "--report", s(&json)])),
        std::fs::read_to_string(&committed).unwrap()
    );

    // The same figures read back from the Markdown compare equal.
    let same = run_line(
        "learner",
        &format!("bench --compare {} --records {}", s(&committed), s(&base)),
    );
    let table = ok(&same);
    assert!(!table.contains("WORSE"), "{table}");

    // A run made 4x slower: the comparison fails and names the in-process batched figure.
    let slow = records(&dir, "slow.tsv", &prior_bench(&model, Some("4")));
    let out = run_line(
        "learner",
        &format!("bench --compare {} --records {}", s(&committed), s(&slow)),
    );
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let table = String::from_utf8_lossy(&out.stdout);
    let row = table
        .lines()
        .find(|l| l.starts_with("| prior | inprocess_batched_samples_per_s |"))
        .unwrap_or_else(|| panic!("no row for the figure:\n{table}"));
    assert!(row.ends_with("| WORSE |"), "{row}");

    // With --rerun-file the verdict waits for a repeat: the kind to measure again is listed.
    let rerun = dir.join("rerun.txt");
    ok(&run_line(
        "learner",
        &format!(
            "bench --compare {} --records {} --rerun-file {}",
            s(&committed),
            s(&slow),
            s(&rerun)
        ),
    ));
    assert_eq!(std::fs::read_to_string(&rerun).unwrap(), "prior\n");
    // and a bad slowdown value is refused
    let mut cmd = Command::new(bin("prior"));
    cmd.args(["bench", "--model", s(&model)])
        .env("MDNP_BENCH_SLOWDOWN", "fast");
    assert_eq!(cmd.output().unwrap().status.code(), Some(1));
}
