//! What runs leave: episodes.csv rows (typed, through serde), summary.json, and the small
//! domains and priors tests train for themselves.

use super::{ok, run_line, s, WorkDir};
pub use common::train::Episode;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The rows of an episodes.csv with `wall_s` and `incarnation` (a process's identity, 0 in a
/// solo run) zeroed: what must be equal between two runs of one algorithm (lockstep and solo,
/// or twice the same seed).
pub fn episodes_but_wall_time(path: &Path) -> Vec<Episode> {
    episodes(path)
        .into_iter()
        .map(|e| Episode {
            wall_s: 0.0,
            incarnation: 0,
            ..e
        })
        .collect()
}

/// The rows of an episodes.csv.
pub fn episodes(path: &Path) -> Vec<Episode> {
    common::train::read_episodes(path).unwrap()
}

pub fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// A `learner --solo` run with `flags` into `dir/run` (it must succeed); returns that folder.
pub fn solo_run(dir: &WorkDir, flags: &str) -> PathBuf {
    let run = dir.join("run");
    ok(&run_line(
        "learner",
        &format!("--solo {flags} --out {}", s(&run)),
    ));
    run
}

/// Writes each `(path below dir, text)`, creating the folders on the way.
pub fn write_files(dir: &Path, files: &[(&str, &str)]) {
    for (path, text) in files {
        let path = dir.join(path);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }
}

/// A domain file `name` in `dir`: environment `base` (cross, pothole) with the TOML lines `keys`.
pub fn domain_file(dir: &WorkDir, name: &str, base: &str, keys: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, format!("base = \"{base}\"\n{keys}")).unwrap();
    path
}

pub fn short_domain(dir: &WorkDir, base: &str, steps: u32) -> String {
    let name = format!("{base}-{steps}.toml");
    let path = domain_file(dir, &name, base, &format!("max_steps = {steps}\n"));
    path.to_str().unwrap().to_string()
}

/// A tiny cross prior trained in the test.
pub fn tiny_prior(dir: &WorkDir) -> String {
    tiny_prior_for(dir, "cross")
}

/// A tiny prior trained in the test for `domain` (a cross domain or domain file: a model is
/// only served to a fleet of the domain it was trained for).
pub fn tiny_prior_for(dir: &WorkDir, domain: &str) -> String {
    tiny_trained(dir, "cross", &format!("--domain {domain}"), domain, "")
}

/// A tiny goal-conditioned cross prior p(a | s, g) trained in the test on the goal-labelled
/// scripted expert (`prior train --goal-conditioned`).
pub fn tiny_goal_prior(dir: &WorkDir) -> String {
    tiny_trained(
        dir,
        "cross-goal",
        "--domain cross --source scripted-goal",
        "cross",
        "--goal-conditioned",
    )
}

/// `prior collect COLLECT` of 2000 pairs into `NAME.csv`, then a K=2 prior of `domain` trained
/// on them for 3 epochs (`prior train ... TRAIN`) into `NAME.bin`; returns the model's path.
fn tiny_trained(dir: &WorkDir, name: &str, collect: &str, domain: &str, train: &str) -> String {
    let data = dir.join(format!("{name}.csv"));
    let model = dir.join(format!("{name}.bin"));
    ok(&run_line(
        "prior",
        &format!("collect {collect} --out {} --pairs 2000 --seed 1", s(&data)),
    ));
    ok(&run_line(
        "prior",
        &format!(
            "train --data {} --domain {domain} --components 2 --out {} --epochs 3 {train}",
            s(&data),
            s(&model)
        ),
    ));
    s(&model).to_string()
}

/// The episode indices of each actor, in file order.
pub fn episodes_by_actor(rows: &[Episode]) -> BTreeMap<u32, Vec<u64>> {
    let mut by: BTreeMap<u32, Vec<u64>> = Default::default();
    for r in rows {
        by.entry(r.actor).or_default().push(r.episode);
    }
    by
}

/// Checks every actor's episodes appear at most once, in order: an actor's indices increase
/// strictly through the file, across restarts too (a restarted actor numbers its episodes
/// after its predecessor's), and it ran in at most `restarts[actor] + 1` incarnations. Returns,
/// per actor, (incarnations seen, episode indices missing).
pub fn check_each_episode_once(
    rows: &[Episode],
    restarts: &[(u32, usize)],
) -> BTreeMap<u32, (usize, u64)> {
    let mut out = BTreeMap::new();
    for (actor, eps) in episodes_by_actor(rows) {
        let allowed = restarts
            .iter()
            .find(|(a, _)| *a == actor)
            .map_or(0, |(_, n)| *n);
        let mut missing = eps[0] - 1;
        for w in eps.windows(2) {
            assert!(
                w[1] > w[0],
                "actor {actor}: episode {} after {} is a duplicate or out of order: {eps:?}",
                w[1],
                w[0]
            );
            missing += w[1] - w[0] - 1;
        }
        let incarnations: std::collections::BTreeSet<u32> = rows
            .iter()
            .filter(|r| r.actor == actor)
            .map(|r| r.incarnation)
            .collect();
        assert!(
            incarnations.len() <= allowed + 1,
            "actor {actor}: {} incarnations, {allowed} restarts",
            incarnations.len()
        );
        out.insert(actor, (incarnations.len(), missing));
    }
    out
}
