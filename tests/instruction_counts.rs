//! The CI gate on instruction counts: each CPU-bound path of `learner bench --count` runs under
//! `valgrind --tool=callgrind`, counting only inside its `counted` region, and fails when its
//! count grows more than 2% over the one committed in docs/instruction-counts.json. Counts do
//! not move with the machine's load, only with the code, the compiler and the build profile,
//! which the file records. Valgrind does not run AVX-512, so the AVX2 kernels are forced
//! (MDNP_GEMM_KERNEL=avx2; under Valgrind the CPU also reports no AVX-512).
//! `MDNP_WRITE_COUNTS=1 cargo test --test instruction_counts` writes the file anew.

mod support;

use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::process::Command;
use support::{bin, repo, s, WorkDir};

const PATHS: [&str; 5] = [
    "ddpg-update",
    "mdn-train-step",
    "mdn-samples-64",
    "env-steps-64",
    "actor-step-64",
];
const GROWTH: f64 = 0.02;

/// Instructions callgrind counted inside `counted` for one path.
fn count(dir: &WorkDir, path: &str) -> u64 {
    let out_file = dir.join(format!("{path}.callgrind"));
    let out = Command::new("valgrind")
        .args([
            "--tool=callgrind",
            "--collect-atstart=no",
            "--toggle-collect=*bench::counts::counted*",
            &format!("--callgrind-out-file={}", s(&out_file)),
        ])
        .arg(bin("learner"))
        .args(["bench", "--count", path])
        .env("MDNP_GEMM_KERNEL", "avx2")
        .output()
        .unwrap_or_else(|e| panic!("valgrind cannot run ({e}): install it (apt-get install valgrind; scripts/test.sh does)"));
    assert!(
        out.status.success(),
        "valgrind learner bench --count {path}:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&out_file).unwrap();
    let total = text
        .lines()
        .find_map(|l| {
            l.strip_prefix("summary: ")
                .or_else(|| l.strip_prefix("totals: "))
        })
        .unwrap_or_else(|| panic!("{}: no summary line", out_file.display()));
    let n: u64 = total.split_whitespace().next().unwrap().parse().unwrap();
    assert!(
        n > 0,
        "{path}: nothing counted: the toggle did not match `counted`"
    );
    n
}

fn rustc_version() -> String {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let out = Command::new(rustc).arg("--version").output().unwrap();
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn instruction_counts_do_not_grow() {
    let dir = WorkDir::new("instruction-counts");
    let file = repo().join("docs/instruction-counts.json");
    let profile = support::profile_dir()
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    let counts: BTreeMap<&str, u64> = PATHS.iter().map(|p| (*p, count(&dir, p))).collect();
    if std::env::var_os("MDNP_WRITE_COUNTS").is_some() {
        let mut all: Value = std::fs::read_to_string(&file)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_else(|| json!({}));
        all[&profile] = json!({"rustc": rustc_version(), "kernel": "avx2", "counts": counts});
        std::fs::write(&file, serde_json::to_string_pretty(&all).unwrap() + "\n").unwrap();
        return;
    }
    let all: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    let committed = &all[&profile];
    assert!(
        committed.is_object(),
        "{} has no counts for the {profile} profile: write them with MDNP_WRITE_COUNTS=1",
        file.display()
    );
    assert_eq!(
        committed["rustc"].as_str(),
        Some(rustc_version().as_str()),
        "the committed counts come from another compiler: write them anew with MDNP_WRITE_COUNTS=1"
    );
    let mut grown = Vec::new();
    for (path, n) in &counts {
        let old = committed["counts"][path]
            .as_u64()
            .unwrap_or_else(|| panic!("{}: no count for {path}", file.display()));
        let ratio = *n as f64 / old as f64;
        eprintln!("{path}: {n} instructions, {ratio:.4}x the committed {old}");
        if ratio > 1.0 + GROWTH {
            grown.push(format!("{path} {n} ({ratio:.3}x of {old})"));
        }
    }
    assert!(
        grown.is_empty(),
        "instruction counts grew more than {:.0}%: {} (if intended, write them anew with MDNP_WRITE_COUNTS=1)",
        GROWTH * 100.0,
        grown.join(", ")
    );
}
