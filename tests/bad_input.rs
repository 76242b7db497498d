//! Bad input to the binaries, end to end: each case is refused with exit 1 and exactly one
//! `error: ...` line naming the flag or file and what to give instead (no panic, no endless
//! loop, no allocation abort, no empty or wrong output accepted in silence).

mod support;

use std::process::Output;
use support::{fails, ok, run_line, s, WorkDir};

/// The one stderr line of a run refused cleanly (exit 1, no panic); it must hold every
/// `needle`.
fn one_error(out: &Output, needles: &[&str]) -> String {
    let err = fails(out);
    let lines: Vec<&str> = err.trim().lines().collect();
    assert_eq!(lines.len(), 1, "expected one error line:\n{err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    for n in needles {
        assert!(lines[0].contains(n), "no {n:?} in: {err}");
    }
    lines[0].to_string()
}

/// `program args` fails with [`one_error`].
fn refused(program: &str, args: &str, needles: &[&str]) -> String {
    one_error(&run_line(program, args), needles)
}

/// `prior collect` of `pairs` cross pairs into `dir/cross.csv`.
fn cross_data(dir: &WorkDir, pairs: usize) -> String {
    let csv = dir.join("cross.csv");
    ok(&run_line(
        "prior",
        &format!(
            "collect --domain cross --out {} --pairs {pairs} --seed 1",
            s(&csv)
        ),
    ));
    s(&csv).to_string()
}

#[test]
fn a_missing_required_flag_and_a_negative_value_are_named() {
    let dir = WorkDir::new("badflags");
    let csv = cross_data(&dir, 200);
    // Was "the following required arguments were not provided: (see --help)", names dropped.
    refused(
        "prior",
        &format!("train --data {csv}"),
        &[
            "--domain <DOMAIN>",
            "--components <COMPONENTS>",
            "--out <OUT>",
        ],
    );
    refused("actor", "--id 1", &["--fleet <FLEET>"]);
    // Was "unexpected argument '-1' found", the flag unnamed.
    let out = s(&dir.join("m.bin")).to_string();
    refused(
        "prior",
        &format!("train --data {csv} --domain cross --components 2 --out {out} --lr -1"),
        &["--lr -1 must be positive"],
    );
    refused(
        "prior",
        &format!("train --data {csv} --domain cross --components -1 --out {out}"),
        &["'-1'", "--components"],
    );
}

#[test]
fn training_refuses_a_nan_or_negative_min_lr_and_a_negative_init_sd() {
    let dir = WorkDir::new("badtrainflags");
    let csv = cross_data(&dir, 400);
    let model = dir.join("m.bin");
    for (flag, needle) in [
        // Were accepted: NaN never stops, -1 is no rate.
        ("--min-lr nan", "--min-lr NaN"),
        ("--min-lr=-1", "--min-lr -1"),
        // Was taken as 0 (as drawn) in silence.
        ("--init-sd=-1", "--init-sd -1"),
    ] {
        refused(
            "prior",
            &format!(
                "train --data {csv} --domain cross --components 2 --epochs 1 --out {} {flag}",
                s(&model)
            ),
            &[needle],
        );
    }
    assert!(!model.exists());
}

#[test]
fn planner_flags_that_cannot_plan_are_refused_before_planning() {
    let dir = WorkDir::new("badplanner");
    let out = s(&dir.join("x.csv")).to_string();
    let collect = |flags: &str| {
        run_line(
            "prior",
            &format!("collect --domain pothole --out {out} {flags}"),
        )
    };
    let cases: &[(&str, &[&str])] = &[
        // Was a panic in the escape point's clamp.
        (
            "--source cover --margin 1000 --pairs 10",
            &["--margin 1000", "less than 25"],
        ),
        // Were accepted by cover (only the planner source checked them).
        (
            "--source cover --resolution 0 --pairs 10",
            &["--resolution 0", "positive"],
        ),
        (
            "--source cover --resolution nan --pairs 10",
            &["--resolution NaN"],
        ),
        (
            "--source cover --margin -5 --pairs 10",
            &["--margin -5", "non-negative"],
        ),
        // Was an allocation abort (a grid of 5e7 x 5e7 nodes).
        (
            "--resolution 1e-6 --pairs 10",
            &["--resolution", "at least 0.0125"],
        ),
        // Was an endless loop: no clear node, every task refused.
        (
            "--margin 20 --pairs 10",
            &["--margin 20", "no point", "lower --margin"],
        ),
        // Some clear nodes, but no task can be planned: was an endless loop too.
        (
            "--margin 8 --pairs 10",
            &["refused each of the first 1000", "lower --margin"],
        ),
        // Zero counts: were "no expert pairs were collected" or silently 1.
        ("--pairs 0", &["--pairs must be at least 1"]),
        (
            "--max-tasks 0 --pairs 10",
            &["--max-tasks must be at least 1"],
        ),
        (
            "--source ddpg --tasks 1 --seeds 1 --episodes 2 --jobs 0 --pairs 10",
            &["--jobs"],
        ),
    ];
    for &(flags, needles) in cases {
        one_error(&collect(flags), needles);
    }
    assert!(!dir.join("x.csv").exists());
}

#[test]
fn dagger_refuses_base_data_of_another_domain() {
    let dir = WorkDir::new("baddagger");
    let cross = cross_data(&dir, 200);
    // (in a folder of its own: the helper writes its data as cross.csv)
    let prior_dir = WorkDir::new("baddagger-prior");
    let pothole = support::tiny_prior_for(&prior_dir, "pothole");
    let out = dir.join("dagger.csv");
    // Was accepted: cross states appended to pothole data without a word.
    refused("prior", &format!(
                "collect --domain pothole --source dagger --prior {pothole} --base {cross} --out {} --pairs 10 --dagger-tasks 1 --episodes 1",
                s(&out)
            ), &["cross.csv", "outside the pothole domain"]);
    assert!(!out.exists());
}

#[test]
fn zero_counts_and_states_outside_the_domain_are_refused_by_sample_evaluate_and_plot() {
    let dir = WorkDir::new("badquery");
    let model = support::tiny_prior(&dir);
    let png = s(&dir.join("x.png")).to_string();
    let states = dir.join("far.csv");
    std::fs::write(&states, "sx,sy\n10,28\n1000,1000\n").unwrap();
    let far = s(&states).to_string();
    let cases: &[(String, &[&str])] = &[
        // Were exit 0 with nothing but a header (sample), empty rollouts (evaluate), an empty
        // figure (plot) or --grid 0 silently taken as 1.
        (
            format!("sample --model {model} --state 10,28 --n 0"),
            &["--n"],
        ),
        (
            format!("evaluate --model {model} --episodes 0"),
            &["--episodes"],
        ),
        (
            format!("evaluate --model {model} --episodes 1 --n 0"),
            &["--n"],
        ),
        (
            format!("plot --model {model} --what samples --n 0 --out {png}"),
            &["--n"],
        ),
        (
            format!("plot --model {model} --what samples --grid 0 --out {png}"),
            &["--grid"],
        ),
        // Were answered from outside the free region (the network extrapolating).
        (
            format!("sample --model {model} --state 1000,1000"),
            &["--state", "(1000, 1000)", "outside the cross domain"],
        ),
        (
            format!("sample --model {model} --states {far}"),
            &["far.csv", "(1000, 1000)"],
        ),
        (
            format!("sample --model {model} --state 10,10"),
            &["(10, 10)", "free region"],
        ),
        (
            format!("evaluate --model {model} --episodes 1 --n 10 --state 1000,1000"),
            &["--state", "(1000, 1000)"],
        ),
        (
            format!("plot --model {model} --what density --state 1000,1000 --out {png}"),
            &["--state", "(1000, 1000)"],
        ),
    ];
    for (args, needles) in cases {
        refused("prior", args, needles);
    }
    assert!(!dir.join("x.png").exists());
}

#[test]
fn plotting_data_refuses_no_arrows_and_data_of_another_domain() {
    let dir = WorkDir::new("badplotdata");
    let csv = cross_data(&dir, 400);
    let png = dir.join("x.png");
    refused(
        "prior",
        &format!(
            "plot --data {csv} --domain cross --max-arrows 0 --out {}",
            s(&png)
        ),
        &["--max-arrows"],
    );
    // Was drawn: cross's arms over pothole's box, without a word.
    refused(
        "prior",
        &format!("plot --data {csv} --domain pothole --out {}", s(&png)),
        &["cross.csv", "outside the pothole domain"],
    );
    assert!(!png.exists());
}

#[test]
fn sample_streams_its_rows_in_batches_with_the_same_samples() {
    let dir = WorkDir::new("samplechunks");
    let model = support::tiny_prior(&dir);
    let rows = |n: usize| {
        ok(&run_line(
            "prior",
            &format!("sample --model {model} --state 10,28 --state 28,40 --n {n} --seed 3"),
        ))
    };
    let (big, small) = (rows(5000), rows(4096));
    let big: Vec<&str> = big.lines().collect();
    assert_eq!(big.len(), 1 + 2 * 5000);
    // The first state's first 4096 samples are one batch either way.
    let small: Vec<&str> = small.lines().collect();
    assert_eq!(big[..1 + 4096], small[..1 + 4096]);
    assert!(big[1 + 5000].starts_with("28,40,"), "{}", big[1 + 5000]);
}

#[test]
fn a_minibatch_larger_than_the_replay_buffer_is_refused() {
    let dir = WorkDir::new("badbatch");
    // Was exit 0 with 0 updates: the buffer never holds a minibatch.
    solo_refused(
        &dir,
        "--batch 64 --replay-capacity 10",
        &["--batch 64", "--replay-capacity 10"],
    );
}

/// `learner --solo --episodes 2 FLAGS --out DIR/run` fails with [`one_error`] before it makes
/// the run folder.
fn solo_refused(dir: &WorkDir, flags: &str, needles: &[&str]) {
    let run = dir.join("run");
    refused(
        "learner",
        &format!("--solo --episodes 2 {flags} --out {}", s(&run)),
        needles,
    );
    assert!(!run.exists());
}

#[test]
fn an_arm_name_of_other_characters_and_a_figure_that_is_no_png_file_are_refused() {
    let dir = WorkDir::new("badarmplot");
    // Was accepted (an empty name too): the report's tables and legends name the arm.
    solo_refused(&dir, "--arm a|b", &["--arm", "a|b", "[A-Za-z0-9._-]"]);
    // Were plotters' own error, BackendError(DrawingError(...)), naming neither the path nor a fix.
    let model = support::tiny_prior(&dir);
    let folder = dir.join("figures");
    std::fs::create_dir_all(&folder).unwrap();
    let txt = dir.join("density.txt");
    for (out, needles) in [
        (&folder, &["figures is a folder", ".png"]),
        (&txt, &["density.txt", ".png"]),
    ] {
        let line = format!("plot --model {model} --what density --out {}", s(out));
        refused("prior", &line, needles);
    }
    assert!(!txt.exists());
}

#[test]
fn report_refuses_a_nan_in_episodes_csv_and_a_missing_experts_folder() {
    let dir = WorkDir::new("badreport");
    let run = support::solo_run(&dir, "--episodes 2");
    let out = s(&dir.join("report")).to_string();
    // Was exit 0: a folder that does not exist given as --experts.
    refused(
        "learner",
        &format!(
            "report --runs {} --out {out} --experts {}",
            s(&run),
            s(&dir.join("nowhere"))
        ),
        &["--experts", "nowhere", "not a folder"],
    );
    // Was exit 0 with the NaN drawn into the return figure.
    let csv = run.join("episodes.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut cells: Vec<&str> = lines[1].split(',').collect();
    cells[2] = "NaN";
    lines[1] = cells.join(",");
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
    refused(
        "learner",
        &format!("report --runs {} --out {out}", s(&run)),
        &["episodes.csv row 2", "`return` is NaN"],
    );
}

#[test]
fn watch_refuses_a_file_for_runs_and_bench_report_an_empty_records_file() {
    let dir = WorkDir::new("badwatch");
    let file = dir.join("records.tsv");
    std::fs::write(&file, "").unwrap();
    let cases: &[(String, &[&str])] = &[
        // Was an endless wait: a file is never a folder of runs.
        (
            format!("watch --runs {} --total 1 --episodes 2", s(&file)),
            &["--runs", "records.tsv", "not a folder"],
        ),
        // Was exit 0 with a BENCHMARKS.md of empty tables.
        (
            format!("bench --report {}", s(&file)),
            &["records.tsv", "no benchmark records"],
        ),
    ];
    for (line, needles) in cases {
        refused("learner", line, needles);
    }
}

#[test]
fn actor_flags_it_cannot_use_are_refused_before_it_waits_for_a_learner() {
    let dir = WorkDir::new("badactor");
    let folder = dir.join("traj");
    std::fs::create_dir_all(&folder).unwrap();
    // Were taken (an outbox of 0 as 1) or found only once a learner's first policy came; with
    // no learner at all the actor waited for --learner-timeout-s first.
    let cases: &[(String, &[&str])] = &[
        ("--outbox 0".to_string(), &["--outbox"]),
        ("--prior-timeout-ms 0".to_string(), &["--prior-timeout-ms"]),
        (format!("--record {}", s(&folder)), &["traj is a folder"]),
    ];
    for (flags, needles) in cases {
        let line = format!("--fleet badactor{} --id 0 {flags}", std::process::id());
        refused("actor", &line, needles);
    }
}

#[test]
fn conflicting_flags_are_refused_with_one_line_each() {
    let dir = WorkDir::new("conflicts");
    let out = s(&dir.join("run")).to_string();
    let cases: &[(&str, &str, &[&str])] = &[
        // Was a solo run in silence.
        (
            "learner",
            "--solo --fleet x",
            &["'--solo'", "'--fleet <FLEET>'"],
        ),
        // Fleet-only flags without a fleet (or with --solo) were ignored.
        ("learner", "--lockstep", &["--fleet <FLEET>"]),
        ("learner", "--resume", &["--fleet <FLEET>"]),
        (
            "learner",
            "--solo --lockstep",
            &["'--solo'", "'--lockstep'"],
        ),
        ("learner", "--solo --resume", &["'--solo'", "'--resume'"]),
        (
            "learner",
            "--solo --checkpoint-every 5",
            &["'--solo'", "--checkpoint-every"],
        ),
        (
            "learner",
            "--solo --publish-every 5",
            &["'--solo'", "--publish-every"],
        ),
        (
            "learner",
            "--solo --rate-tolerance 5",
            &["'--solo'", "--rate-tolerance"],
        ),
        (
            "learner",
            "--solo --ready-file r",
            &["'--solo'", "--ready-file"],
        ),
        (
            "learner",
            "--fleet x --lockstep --resume",
            &["'--lockstep'", "'--resume'"],
        ),
        (
            "learner",
            "--fleet x --lockstep --checkpoint-every 5",
            &["'--lockstep'", "--checkpoint-every"],
        ),
        // A fleet learner records nothing itself (its actors do, `actor --record`).
        (
            "learner",
            "--fleet x --record r.csv",
            &["'--record <RECORD>'", "'--fleet <FLEET>'"],
        ),
        // Flags about a prior without one.
        ("learner", "--solo --prior-goal", &["--prior <PRIOR>"]),
        (
            "learner",
            "--solo --allow-domain-mismatch",
            &["--prior <PRIOR>"],
        ),
        // Neither mode.
        ("learner", "--episodes 1", &["--solo", "--fleet NAME"]),
    ];
    for &(program, args, needles) in cases {
        refused(program, &format!("{args} --out {out}"), needles);
    }
    assert!(
        !dir.join("run").exists(),
        "a refused command wrote its folder"
    );
}

#[test]
fn every_binary_has_a_version_and_logs_without_colour_into_a_file() {
    for program in ["learner", "actor", "prior"] {
        let version = ok(&run_line(program, "--version"));
        assert_eq!(
            version.trim(),
            format!("{program} {}", env!("CARGO_PKG_VERSION"))
        );
    }
    // stderr is a pipe here, as a log file is: no ANSI escape in it (there were, on every line).
    let dir = WorkDir::new("nocolour");
    let out = run_line(
        "learner",
        &format!("--solo --episodes 1 --out {}", s(&dir.join("run"))),
    );
    ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("INFO"), "{stderr}");
    assert!(
        !stderr.contains('\u{1b}'),
        "colour codes in a log: {stderr:?}"
    );
}

#[test]
fn domain_files_give_the_line_and_column_and_refuse_endpoints_in_hazards() {
    let dir = WorkDir::new("baddomainfile");
    let cases: &[(&str, &str, &[&str])] = &[
        // Was "invalid array (see --help)": no file, line or column.
        (
            "syntax.toml",
            "base = \"pothole\"\npotholes = [[1.0, 2.0, 3.0]\n",
            &["syntax.toml:3:1:", "invalid array"],
        ),
        (
            "value.toml",
            "base = \"cross\"\nmax_steps = -3\n",
            &["value.toml:2:13:", "max_steps"],
        ),
        // Were accepted.
        (
            "start.toml",
            "base = \"pothole\"\nstart = [25.0, 26.0]\n",
            &["key `start`", "(25, 26)", "inside pothole 4"],
        ),
        (
            "goal.toml",
            "base = \"cross\"\ngoal = [50.0, 50.0]\n",
            &["key `goal`", "(50, 50)", "inside a wall"],
        ),
    ];
    for &(name, text, needles) in cases {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let run = s(&dir.join("run")).to_string();
        refused(
            "learner",
            &format!("--solo --episodes 1 --domain {} --out {run}", s(&path)),
            needles,
        );
    }
}
