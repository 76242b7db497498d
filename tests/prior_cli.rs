//! End-to-end tests of the `prior` binary with small sizes.

mod support;

use common::domain::Domain;
use common::prior_model::ExpertData;
use support::{fails, ok, run, WorkDir};

fn s(p: &std::path::Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn collect_scripted_cross_is_the_methods_expert() {
    let dir = WorkDir::new("scripted");
    let csv = dir.join("cross.csv");
    ok(&run(
        "prior",
        [
            "collect",
            "--domain",
            "cross",
            "--out",
            s(&csv),
            "--pairs",
            "2000",
            "--seed",
            "4",
        ],
    ));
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
    let again = dir.join("again.csv");
    ok(&run(
        "prior",
        [
            "collect",
            "--domain",
            "cross",
            "--out",
            s(&again),
            "--pairs",
            "2000",
            "--seed",
            "4",
        ],
    ));
    assert_eq!(std::fs::read(&csv).unwrap(), std::fs::read(&again).unwrap());
}

#[test]
fn planner_trajectories_are_safe_and_reach_their_goals() {
    let dir = WorkDir::new("planner");
    let csv = dir.join("pothole.csv");
    let out = ok(&run(
        "prior",
        [
            "collect",
            "--domain",
            "pothole",
            "--out",
            s(&csv),
            "--pairs",
            "1500",
            "--seed",
            "2",
        ],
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
fn ddpg_source_is_refused_cleanly_until_the_trainer_lands() {
    let dir = WorkDir::new("ddpg");
    let out = run(
        "prior",
        [
            "collect",
            "--domain",
            "pothole",
            "--source",
            "ddpg",
            "--out",
            s(&dir.join("x.csv")),
        ],
    );
    let err = fails(&out);
    assert!(err.contains("not available yet"), "{err}");
}

#[test]
fn wrong_source_for_domain_is_refused() {
    let dir = WorkDir::new("wrongsrc");
    let err = fails(&run(
        "prior",
        [
            "collect",
            "--domain",
            "pothole",
            "--source",
            "scripted",
            "--out",
            s(&dir.join("x.csv")),
        ],
    ));
    assert!(err.contains("scripted"), "{err}");
    let err = fails(&run(
        "prior",
        [
            "collect",
            "--domain",
            "cross",
            "--source",
            "planner",
            "--out",
            s(&dir.join("x.csv")),
        ],
    ));
    assert!(err.contains("planner"), "{err}");
}

#[test]
fn plot_data_writes_a_png() {
    let dir = WorkDir::new("plotdata");
    let csv = dir.join("cross.csv");
    ok(&run(
        "prior",
        [
            "collect",
            "--domain",
            "cross",
            "--out",
            s(&csv),
            "--pairs",
            "400",
        ],
    ));
    let png = dir.join("data.png");
    ok(&run(
        "prior",
        [
            "plot",
            "--data",
            s(&csv),
            "--domain",
            "cross",
            "--out",
            s(&png),
        ],
    ));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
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

#[test]
fn bad_expert_csvs_are_refused_when_plotting() {
    let dir = WorkDir::new("badcsv");
    for (name, text, needle) in BAD_CSVS {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let err = fails(&run(
            "prior",
            [
                "plot",
                "--data",
                s(&path),
                "--domain",
                "cross",
                "--out",
                s(&dir.join("x.png")),
            ],
        ));
        assert!(err.contains(needle) && err.contains(name), "{name}: {err}");
    }
}
