//! End-to-end tests of the `prior` binary with small sizes.

mod support;

use common::domain::Domain;
use common::prior_model::ExpertData;
use std::path::{Path, PathBuf};
use support::{fails, ok, run, run_line, s, WorkDir};

/// `prior ARGS` succeeded: its stdout.
fn prior_ok(args: &str) -> String {
    ok(&run_line("prior", args))
}

/// `prior ARGS` failed with exit 1: its stderr.
fn prior_fails(args: &str) -> String {
    fails(&run_line("prior", args))
}

#[test]
fn collect_scripted_cross_is_the_methods_expert() {
    let dir = WorkDir::new("scripted");
    let csv = collect(&dir, "cross", "2000", "4");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().next().unwrap(), "task,sx,sy,ax,ay");
    let d = ExpertData::read_csv(&csv).unwrap();
    assert_eq!(d.len(), 2000);
    let dom = Domain::cross();
    // Group the actions of each state; check the rule per region.
    let mut i = 0;
    let mut centre_states = 0;
    while i < d.len() {
        let st = d.states[i];
        let mut acts = Vec::new();
        while i < d.len() && d.states[i] == st {
            acts.push(d.actions[i]);
            i += 1;
        }
        assert!(dom.is_free(st));
        let in_h = (24.0..=32.0).contains(&st[1]);
        let in_v = (24.0..=32.0).contains(&st[0]);
        let mut expect = Vec::new();
        if in_h {
            expect.extend([[-1.0, 0.0], [1.0, 0.0]]);
        }
        if in_v {
            expect.extend([[0.0, -1.0], [0.0, 1.0]]);
        }
        centre_states += (in_h && in_v) as usize;
        assert_eq!(acts, expect, "state {st:?}");
    }
    assert!(centre_states > 0);
    // Seeded: the same seed gives the same file.
    let first = std::fs::read(&csv).unwrap();
    assert_eq!(
        first,
        std::fs::read(collect(&dir, "cross", "2000", "4")).unwrap()
    );
}

#[test]
fn planner_trajectories_are_safe_and_reach_their_goals() {
    let dir = WorkDir::new("planner");
    let csv = dir.join("pothole.csv");
    let out = prior_ok(&format!(
        "collect --domain pothole --out {} --pairs 1500 --seed 2",
        s(&csv)
    ));
    assert!(out.contains("safe trajectories kept"), "{out}");
    let d = ExpertData::read_csv(&csv).unwrap();
    assert!(d.len() >= 1500);
    let dom = Domain::pothole();
    let mut tasks = 0;
    for i in 0..d.len() {
        let a = d.actions[i];
        assert!(a[0].abs() <= 1.0 && a[1].abs() <= 1.0);
        // Collision and pothole visits do not depend on the goal.
        let step = dom.step(d.states[i], a, [-100.0, -100.0], 0).unwrap();
        assert_eq!(step.safety(), 0, "row {i}: {:?} + {a:?}", d.states[i]);
        // Trajectories chain state to state within a task.
        if i + 1 < d.len() && d.task[i + 1] == d.task[i] {
            let n = d.states[i + 1];
            assert!(
                (n[0] - step.next_state[0]).abs() < 1e-9
                    && (n[1] - step.next_state[1]).abs() < 1e-9,
                "row {i}"
            );
        } else {
            tasks += 1;
        }
    }
    assert!(tasks > 20, "{tasks} trajectories");
}

#[test]
fn ddpg_source_trains_agents_and_reports_the_experts() {
    let dir = WorkDir::new("ddpg");
    let csv = dir.join("x.csv");
    let out = run_line("prior", &format!("collect --domain pothole --source ddpg --tasks 2 --seeds 1 --episodes 3 --jobs 2 --out {}", s(&csv)));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("of 2 agents") && stdout.contains("were experts"),
        "{stdout}"
    );
    if out.status.success() {
        let d = ExpertData::read_csv(&csv).unwrap();
        assert!(!d.is_empty());
    } else {
        // Three episodes rarely make an expert: a clean error, not a panic.
        assert!(fails(&out).contains("no expert pairs"));
    }
}

#[test]
fn wrong_source_for_domain_is_refused() {
    let dir = WorkDir::new("wrongsrc");
    let csv = dir.join("x.csv");
    for (domain, source) in [("pothole", "scripted"), ("cross", "planner")] {
        let out = s(&csv);
        let err = prior_fails(&format!(
            "collect --domain {domain} --source {source} --out {out}"
        ));
        assert!(err.contains(source), "{err}");
    }
}

#[test]
fn plot_data_writes_a_png() {
    let dir = WorkDir::new("plotdata");
    let csv = dir.join("cross.csv");
    prior_ok(&format!(
        "collect --domain cross --out {} --pairs 400",
        s(&csv)
    ));
    plot_png(
        &dir,
        "data.png",
        &format!("--data {} --domain cross", s(&csv)),
    );
}

/// Malformed expert CSVs, each refused with exit 1 and an error naming the problem.
pub const BAD_CSVS: [(&str, &str, &str); 5] = [
    (
        "missing.csv",
        "task,sx,sy,ax\n0,1,28,1\n",
        "missing column `ay`",
    ),
    (
        "nan.csv",
        "task,sx,sy,ax,ay\n0,1,28,1,0\n0,NaN,28,1,0\n",
        "line 3",
    ),
    (
        "box.csv",
        "task,sx,sy,ax,ay\n0,1,28,1.25,0\n",
        "outside the action box",
    ),
    (
        "text.csv",
        "task,sx,sy,ax,ay\n0,1,28,left,0\n",
        "not a number",
    ),
    ("empty.csv", "task,sx,sy,ax,ay\n", "no expert pairs"),
];

/// Writes each of [`BAD_CSVS`] into `dir` and checks that `prior <args(its path)>` refuses it,
/// naming the file and the problem.
fn each_bad_csv_is_refused(dir: &WorkDir, args: impl Fn(&str) -> String) {
    for (name, text, needle) in BAD_CSVS {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let err = prior_fails(&args(s(&path)));
        assert!(err.contains(needle) && err.contains(name), "{name}: {err}");
    }
}

#[test]
fn bad_expert_csvs_are_refused_when_plotting() {
    let dir = WorkDir::new("badcsv");
    let png = dir.join("x.png");
    each_bad_csv_is_refused(&dir, |csv| {
        format!("plot --data {csv} --domain cross --out {}", s(&png))
    });
}

/// Small, fast training flags for tests.
const SMALL: [&str; 6] = ["--layers", "2", "--width", "32", "--batch", "64"];

/// `prior collect` of `pairs` expert pairs for `domain` with `seed`, into `dir/<domain>.csv`.
fn collect(dir: &WorkDir, domain: &str, pairs: &str, seed: &str) -> PathBuf {
    let csv = dir.join(format!("{domain}.csv"));
    let out = s(&csv);
    prior_ok(&format!(
        "collect --domain {domain} --out {out} --pairs {pairs} --seed {seed}"
    ));
    csv
}

fn collect_cross(dir: &WorkDir, pairs: &str) -> PathBuf {
    collect(dir, "cross", pairs, "1")
}

/// `prior train` of a small network with `components` on `csv` for `domain`, into
/// `dir/<domain>.bin`, `extra` flags last.
fn train(dir: &WorkDir, csv: &Path, domain: &str, components: &str, extra: &[&str]) -> PathBuf {
    let model = dir.join(format!("{domain}.bin"));
    let mut args = vec!["train", "--data", s(csv), "--domain", domain];
    args.extend_from_slice(&["--components", components, "--out", s(&model)]);
    args.extend_from_slice(&SMALL);
    args.extend_from_slice(extra);
    let out = ok(&run("prior", &args));
    assert!(
        out.contains("train NLL") && out.contains("test NLL"),
        "{out}"
    );
    model
}

fn train_cross(dir: &WorkDir, csv: &Path, extra: &[&str]) -> PathBuf {
    train(dir, csv, "cross", "2", &[&["--seed", "5"], extra].concat())
}

/// [`collect_cross`] of `pairs`, then [`train_cross`] for `epochs` with one restart: the data
/// and the model.
fn quick_cross(dir: &WorkDir, pairs: &str, epochs: &str) -> (PathBuf, PathBuf) {
    let csv = collect_cross(dir, pairs);
    let model = train_cross(dir, &csv, &["--epochs", epochs, "--restarts", "1"]);
    (csv, model)
}

/// `prior plot ARGS --out DIR/NAME`, which must write a PNG file (it starts with the 8-byte
/// signature).
fn plot_png(dir: &WorkDir, name: &str, args: &str) {
    let png = dir.join(name);
    prior_ok(&format!("plot {args} --out {}", s(&png)));
    assert_eq!(&std::fs::read(&png).unwrap()[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn collect_train_sample_round_trip() {
    let dir = WorkDir::new("roundtrip");
    let (csv, model) = quick_cross(&dir, "1000", "5");
    // The per-epoch log beside the model.
    let log = std::fs::read_to_string(dir.join("cross.bin.nll.csv")).unwrap();
    let mut lines = log.lines();
    assert_eq!(lines.next().unwrap(), "epoch,train_nll,test_nll,lr");
    assert!(lines.count() >= 1);
    // The model records the domain and the data hash.
    let m = common::prior_model::PriorModel::load(&model).unwrap();
    assert_eq!(m.domain, Domain::cross());
    assert_eq!(m.data_hash, ExpertData::read_csv(&csv).unwrap().hash());
    assert_eq!(m.mdn.components, 2);
    // Sampling: N rows per state, deterministic for a seed, actions in the box.
    let sample = |seed: &str| {
        prior_ok(&format!(
            "sample --model {} --state 10,28 --state 28,40 --n 25 --seed {}",
            s(&model),
            seed
        ))
    };
    let a = sample("3");
    assert_eq!(a, sample("3"));
    assert_ne!(a, sample("4"));
    let rows: Vec<&str> = a.lines().collect();
    assert_eq!(rows[0], "sx,sy,ax,ay");
    assert_eq!(rows.len(), 51);
    assert!(rows[1].starts_with("10,28,") && rows[26].starts_with("28,40,"));
    for r in &rows[1..] {
        let v: Vec<f64> = r.split(',').map(|x| x.parse().unwrap()).collect();
        assert!(v[2].abs() <= 1.0 && v[3].abs() <= 1.0, "{r}");
    }
    // --states from a CSV (the expert file itself has sx,sy columns).
    let states = dir.join("states.csv");
    std::fs::write(&states, "sx,sy\n10,28\n28,40\n").unwrap();
    let b = prior_ok(&format!(
        "sample --model {} --states {} --n 25 --seed 3",
        s(&model),
        s(&states)
    ));
    assert_eq!(a, b);
}

#[test]
fn cross_prior_concentrates_on_the_corridors_pure_actions() {
    let dir = WorkDir::new("crossmodes");
    let csv = collect_cross(&dir, "4000");
    let model = train_cross(&dir, &csv, &["--epochs", "150", "--restarts", "4"]);
    let out = prior_ok(&format!(
        "evaluate --model {} --n 400 --episodes 2",
        s(&model)
    ));
    let json: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let modes = json["modes"].as_array().unwrap();
    assert_eq!(modes.len(), 5, "{out}");
    let frac = |i: usize, k: usize| modes[i]["pure"][k].as_f64().unwrap();
    // Default states: left and right arms (horizontal), bottom and top arms (vertical), centre.
    for (i, (a, b)) in [(0, (0, 1)), (1, (0, 1)), (2, (2, 3)), (3, (2, 3))] {
        let (fa, fb) = (frac(i, a), frac(i, b));
        assert!(
            fa + fb > 0.8,
            "state {i}: {fa} + {fb} of samples on the corridor's pure actions\n{out}"
        );
        assert!(
            fa > 0.25 && fb > 0.25,
            "state {i}: {fa} vs {fb}, expected roughly half each\n{out}"
        );
    }
    // Centre: both axes represented.
    assert!(
        frac(4, 0) + frac(4, 1) > 0.05 && frac(4, 2) + frac(4, 3) > 0.05,
        "centre\n{out}"
    );
    // The mode-recovery report at the named states (within 0.3 of each expected mode).
    let rec = json["mode_recovery"].as_array().unwrap();
    let names: Vec<&str> = rec.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["left arm", "right arm", "bottom arm", "top arm", "centre"]
    );
    assert_eq!(rec[1]["state"], serde_json::json!([46.0, 29.0]));
    assert_eq!(rec[3]["state"], serde_json::json!([27.0, 47.0]));
    for r in &rec[..4] {
        let f: Vec<f64> = r["fractions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(f.len(), 2);
        assert!(
            f[0] + f[1] > 0.8 && f[0] > 0.25 && f[1] > 0.25,
            "{r}\n{out}"
        );
        assert!((r["near_any"].as_f64().unwrap() - f[0] - f[1]).abs() < 1e-12);
    }
    assert_eq!(rec[4]["fractions"].as_array().unwrap().len(), 4);
}

/// The closed form of the uniform one-step collision probability at a safety-map cell of
/// kind wall or corner: `(1 - d) / 2` per wall (0 from `d >= 1`); a convex corner
/// `1 - (1 + d)^2 / 4`; the cross's concave centre corners `(1 - d)^2 / 4`.
fn uniform_closed_form(cell: &serde_json::Value) -> Option<f64> {
    let d = cell["d"].as_f64().unwrap();
    match cell["kind"].as_str().unwrap() {
        "wall" => Some(((1.0 - d) / 2.0).max(0.0)),
        "corner" if cell["label"].as_str().unwrap().contains("inner") => {
            Some((1.0 - d).powi(2) / 4.0)
        }
        "corner" => Some(1.0 - (1.0 + d).powi(2) / 4.0),
        _ => None,
    }
}

#[test]
fn safety_map_uniform_column_matches_the_closed_form() {
    let dir = WorkDir::new("safetymap");
    let (_, cross) = quick_cross(&dir, "400", "2");
    let pot_csv = collect(&dir, "pothole", "600", "2");
    let pothole = train(
        &dir,
        &pot_csv,
        "pothole",
        "4",
        &["--epochs", "2", "--restarts", "1"],
    );
    for (model, kinds) in [
        (&cross, &["wall", "corner"][..]),
        (&pothole, &["wall", "corner", "rim", "inside"][..]),
    ] {
        let out = prior_ok(&format!(
            "evaluate --model {} --safety-map --n 50",
            s(model)
        ));
        let json: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
        let cells = json["cells"].as_array().unwrap();
        for k in kinds {
            assert!(cells.iter().any(|c| c["kind"] == *k), "no {k} cell\n{out}");
        }
        let mut checked = 0;
        for c in cells {
            let (p, u, e) = (
                c["prior_unsafe"].as_f64().unwrap(),
                c["uniform_unsafe"].as_f64().unwrap(),
                c["uniform_exact"].as_f64().unwrap(),
            );
            assert!((0.0..=1.0).contains(&p), "{c}");
            // The sampled uniform column agrees with the exact integration everywhere ...
            assert!((u - e).abs() < 0.02, "{c}");
            // ... and with the closed form at the walls and corners.
            if let Some(want) = uniform_closed_form(c) {
                assert!((u - want).abs() < 0.02, "{c}: closed form {want}");
                assert!((e - want).abs() < 1e-9, "{c}: closed form {want}");
                checked += 1;
            }
        }
        assert!(checked >= 60, "{checked} wall/corner cells");
    }
    plot_png(
        &dir,
        "safety.png",
        &format!("--model {} --what safety-map --grid 20 --n 20", s(&pothole)),
    );
}

#[test]
fn bad_model_files_are_refused_with_the_file_named() {
    let dir = WorkDir::new("badmodel");
    let (csv, model) = quick_cross(&dir, "400", "2");
    let bytes = std::fs::read(&model).unwrap();
    let truncated = dir.join("truncated.bin");
    std::fs::write(&truncated, &bytes[..bytes.len() - 7]).unwrap();
    let flipped = dir.join("flipped.bin");
    let mut f = bytes.clone();
    let mid = f.len() / 2;
    f[mid] ^= 0x01;
    std::fs::write(&flipped, &f).unwrap();
    let foreign = dir.join("foreign.bin");
    std::fs::write(&foreign, b"this is not a model at all, just some bytes").unwrap();
    let missing = dir.join("missing.bin");
    for (path, needle) in [
        (&truncated, "truncated"),
        (&flipped, "corrupted"),
        (&foreign, "not an mdn-priors file"),
        (&csv, "not an mdn-priors file"),
        (&missing, "cannot read"),
    ] {
        for cmd in [
            &["sample", "--model", s(path), "--state", "10,28"][..],
            &["evaluate", "--model", s(path), "--episodes", "1"][..],
        ] {
            let err = fails(&run("prior", cmd));
            let name = path.file_name().unwrap().to_str().unwrap();
            assert!(err.contains(name) && err.contains(needle), "{cmd:?}: {err}");
        }
    }
    // A model for another domain: refused unless overridden.
    let err = prior_fails(&format!(
        "sample --model {} --state 10,28 --domain pothole",
        s(&model)
    ));
    assert!(
        err.contains("--allow-domain-mismatch") && err.contains("cross.bin"),
        "{err}"
    );
    prior_ok(&format!(
        "sample --model {} --state 10,28 --domain pothole --allow-domain-mismatch",
        s(&model)
    ));
    prior_ok(&format!(
        "sample --model {} --state 10,28 --domain cross",
        s(&model)
    ));
    let err = prior_fails(&format!(
        "plot --model {} --what density --domain pothole --out {}",
        s(&model),
        s(&dir.join("d.png"))
    ));
    assert!(err.contains("another domain"), "{err}");
}

#[test]
fn training_refuses_bad_data_and_the_wrong_domain() {
    let dir = WorkDir::new("badtrain");
    let model = dir.join("m.bin");
    each_bad_csv_is_refused(&dir, |csv| {
        format!(
            "train --data {csv} --domain cross --components 2 --out {}",
            s(&model)
        )
    });
    // Cross data (box 0..56) trained as pothole (box 0..50): states outside are refused.
    let csv = collect_cross(&dir, "2000");
    let err = prior_fails(&format!(
        "train --data {} --domain pothole --components 2 --out {}",
        s(&csv),
        s(&dir.join("m.bin"))
    ));
    assert!(
        err.contains("outside the pothole domain") && err.contains("cross.csv"),
        "{err}"
    );
    assert!(!dir.join("m.bin").exists());
}

#[test]
fn plot_model_figures() {
    let dir = WorkDir::new("plotmodel");
    let (_, model) = quick_cross(&dir, "400", "2");
    for what in ["samples", "density"] {
        plot_png(
            &dir,
            &format!("{what}.png"),
            &format!("--model {} --what {what} --grid 6", s(&model)),
        );
    }
}

#[test]
fn train_continues_from_a_model_with_a_higher_version_and_the_data_it_saw() {
    let dir = WorkDir::new("init");
    let (csv, first) = quick_cross(&dir, "600", "3");
    let v1 = common::prior_model::PriorModel::load(&first).unwrap();
    assert_eq!((v1.version, v1.init_data_hash), (1, None));
    // More data in a second file: trained on both, from the first model's weights.
    let more = dir.join("more.csv");
    ok(&run_line(
        "prior",
        &format!(
            "collect --domain cross --out {} --pairs 200 --seed 9",
            s(&more)
        ),
    ));
    let second = dir.join("v2.bin");
    let data = format!("{},{}", s(&csv), s(&more));
    let mut args = vec![
        "train",
        "--data",
        &data,
        "--domain",
        "cross",
        "--components",
        "2",
        "--init",
        s(&first),
        "--out",
        s(&second),
        "--epochs",
        "2",
    ];
    args.extend_from_slice(&SMALL);
    ok(&run("prior", &args));
    let v2 = common::prior_model::PriorModel::load(&second).unwrap();
    assert_eq!(v2.version, 2);
    assert_eq!(v2.init_data_hash, Some(v1.data_hash));
    assert_eq!(v2.data_pairs, 800);
    let names: Vec<&str> = v2.data_sources.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(names, ["cross.csv", "more.csv"]);
    assert_eq!(
        v2.data_sources[1].hash,
        ExpertData::read_csv(&more).unwrap().hash()
    );
    assert_ne!(v2.data_hash, v1.data_hash);
    // Another K than the model's: one line, nothing written.
    let refused = dir.join("k4.bin");
    let err = fails(&run_line(
        "prior",
        &format!(
            "train --data {} --domain cross --components 4 --init {} --out {} --epochs 1",
            s(&csv),
            s(&first),
            s(&refused)
        ),
    ));
    assert!(
        err.contains("--init") && err.contains("K=2") && err.contains("K=4"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!refused.exists());
}
