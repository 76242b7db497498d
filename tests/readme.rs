//! The README's by-hand commands run as written on a fresh clone: the `sh` block under
//! "## By hand" is run line by line by bash, with the binaries on PATH (the README puts
//! `target/release` there; the test puts the binaries it built), the solo run's 200 episodes
//! cut to 20, the fleet's name made unique, and `scripts/` found in the repository.

mod support;

use std::path::PathBuf;
use std::process::Command;
use support::{fleet_name, summary, Fleet, WorkDir};

/// The first ```sh block after the line `## By hand` of README.md.
fn by_hand_block() -> String {
    let readme = std::fs::read_to_string(support::repo().join("README.md")).unwrap();
    let section = readme
        .split_once("\n## By hand\n")
        .expect("README.md has a `## By hand` section")
        .1;
    let block = section
        .split_once("```sh\n")
        .expect("a ```sh block in `## By hand`")
        .1;
    block
        .split_once("```")
        .expect("the block ends")
        .0
        .to_string()
}

#[test]
fn the_readmes_by_hand_commands_run_as_written() {
    let block = by_hand_block();
    // What the block must show (so that an emptied block cannot pass).
    for step in [
        "prior collect ",
        "prior train ",
        "learner --solo ",
        "scripts/fleet.sh up demo ",
        "scripts/fleet.sh status demo",
        "scripts/fleet.sh scale demo 3",
        "scripts/fleet.sh kill demo actor-1",
        "scripts/fleet.sh down demo",
    ] {
        assert!(
            block.contains(step),
            "the README's block lacks `{step}`:\n{block}"
        );
    }
    let dir = WorkDir::new("readme");
    let name = fleet_name("readme");
    let scripts = support::repo().join("scripts");
    let script: String = block
        .lines()
        .map(|l| {
            let l = if l.starts_with("learner --solo") {
                l.replace("--episodes 200", "--episodes 20")
            } else {
                l.to_string()
            };
            l.replace(
                "scripts/fleet.sh",
                &format!("{}/fleet.sh", scripts.display()),
            )
            .replace(" demo", &format!(" {name}"))
        })
        .collect::<Vec<_>>()
        .join("\n");
    assert!(script.contains("--episodes 20 "), "{script}");
    let bin_dir: PathBuf = support::bin("learner").parent().unwrap().to_path_buf();
    let runs = dir.join("runs");
    // fleet.sh down on drop, whatever happens below
    let fleet = Fleet {
        name: name.clone(),
        runs: runs.clone(),
    };
    let out = Command::new("bash")
        .args(["-euo", "pipefail", "-c", &script])
        .current_dir(dir.path())
        .env(
            "PATH",
            format!(
                "{}:{}",
                bin_dir.display(),
                std::env::var("PATH").unwrap_or_default()
            ),
        )
        .env("MDNP_BIN", &bin_dir)
        .env("MDNP_RUNS", &runs)
        .output()
        .unwrap();
    support::ok_what(&out, &format!("the README's block\n{script}\n"));
    // The expert data and the prior.
    let csv = std::fs::read_to_string(dir.join("cross.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        20_001,
        "header + 20,000 scripted pairs"
    );
    assert!(dir.join("cross.bin").is_file());
    // The solo run.
    let solo = summary(&dir.join("solo"));
    assert_eq!(solo["episodes"], 20);
    assert_eq!(solo["method"], "cap");
    // The fleet: scaled to three actors, actor 1 killed and restarted, taken down by SIGTERM.
    let fdir = runs.join(&name);
    for comp in ["prior", "learner", "actor-0", "actor-1", "actor-2"] {
        assert!(fdir.join(format!("{comp}.pid")).is_file(), "no {comp}");
    }
    let exit = |c: &str| std::fs::read_to_string(fdir.join(format!("{c}.exit"))).unwrap();
    assert_eq!(exit("learner").trim(), "0", "the learner's exit after down");
    assert!(fdir.join("episodes.csv").is_file());
    assert!(fleet.shm_files().is_empty(), "{:?}", fleet.shm_files());
}
