use super::*;

/// scripts/experiment.sh's mapping before the plan moved here (commit f8f4923), per arm: the
/// method (`run_one`: ddpg for ddpg and uniform-shield), the run flags (`*-shield` adds
/// --shield, cap-goal --prior-goal), the training flags (`train_prior` calls) and the prior
/// stem for domain D (`prior_stem`).
const BASH: &[(&str, &str, &str, &str, &str)] = &[
    ("ddpg", "ddpg", "", "", "D"),
    ("cap", "cap", "", "", "D"),
    ("uniform-shield", "ddpg", "--shield", "", "D"),
    ("cap-shield", "cap", "--shield", "", "D"),
    ("cap-cover", "cap", "", "", "D-cover"),
    ("cap-dagger", "cap", "", "", "D-dagger"),
    (
        "cap-goal",
        "cap",
        "--prior-goal",
        "--goal-conditioned",
        "D-goal",
    ),
    ("cap-portable", "cap", "", "", "portable"),
    ("cap-portable-dagger", "cap", "", "", "portable-dagger"),
    ("cap-gated", "cap", "", "--gate", "D-gated"),
];

fn args(extra: &[&str]) -> PlanArgs {
    use clap::Parser;
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        plan: PlanArgs,
    }
    let argv = std::iter::once("plan").chain(extra.iter().copied());
    Cli::try_parse_from(argv).unwrap().plan
}

fn repo(path: &str) -> String {
    format!("{}/../{path}", env!("CARGO_MANIFEST_DIR"))
}

/// Runs as the bash listed them: domain-major, arm, seed 1..=n; the prior stem by `BASH`.
fn bash_runs(domains: &[(&str, u32)], arms: &[&str]) -> Vec<(String, String, u32, String)> {
    let mut out = Vec::new();
    for &(d, n) in domains {
        for &a in arms {
            let stem = BASH.iter().find(|r| r.0 == a).unwrap().4.replace('D', d);
            for s in 1..=n {
                out.push((d.to_string(), a.to_string(), s, stem.clone()));
            }
        }
    }
    out
}

fn runs(p: &Plan) -> Vec<(String, String, u32, String)> {
    let r = p.runs.iter();
    r.map(|r| (r.domain.clone(), r.arm.to_string(), r.seed, r.prior.clone()))
        .collect()
}

/// Per domain: its name, K, expert source and seed count.
fn facts(p: &Plan) -> Vec<(&str, u32, &str, u32)> {
    let d = p.domains.iter();
    d.map(|d| (&*d.name, d.components, d.source, d.seeds))
        .collect()
}

/// The method's two arms on the domains `want` lists (name, K, expert source, seeds), the runs
/// as the bash listed them.
fn the_method(p: &Plan, want: [(&str, u32, &str, u32); 2]) {
    assert_eq!(facts(p), want);
    let seeds: Vec<(&str, u32)> = want.iter().map(|w| (w.0, w.3)).collect();
    assert_eq!(runs(p), bash_runs(&seeds, &["ddpg", "cap"]));
}

#[test]
fn every_arm_maps_as_the_bash_did() {
    let all: Vec<&str> = BASH.iter().map(|r| r.0).collect();
    let p = plan(&args(&["--arms", &all.join(" ")])).unwrap();
    assert_eq!(p.arms.len(), BASH.len());
    for (arm, (name, method, run, train, stem)) in p.arms.iter().zip(BASH) {
        assert_eq!(arm.name, *name);
        assert_eq!(arm.method, *method, "{name}");
        assert_eq!(arm.run_flags.join(" "), *run, "{name}");
        assert_eq!(arm.train_flags.join(" "), *train, "{name}");
        assert_eq!(arm.prior_stem("D"), *stem, "{name}");
    }
    assert_eq!(
        p.sources.len(),
        2,
        "portable arms train on both built-in layouts"
    );
}

#[test]
fn the_default_plan_is_the_bash_protocol() {
    let p = plan(&args(&[])).unwrap();
    assert_eq!(p.mode, "lockstep");
    assert_eq!(p.episodes, 200);
    the_method(&p, [("cross", 2, "scripted", 5), ("pothole", 4, "ddpg", 2)]);
    assert_eq!(p.stems, ["cross", "pothole"]);
    assert!(p.sources.is_empty());
    // --seeds sets both domains' count (the full protocol: docs/results-full/provenance.json)
    let p = plan(&args(&["--seeds", "10"])).unwrap();
    assert_eq!(
        runs(&p),
        bash_runs(&[("cross", 10), ("pothole", 10)], &["ddpg", "cap"])
    );
}

#[test]
fn the_quick_plan_is_the_bash_protocol() {
    let p = plan(&args(&["--quick", "--solo"])).unwrap();
    assert_eq!(p.mode, "solo");
    the_method(
        &p,
        [("cross", 2, "scripted", 3), ("pothole", 4, "planner", 3)],
    );
    let p = plan(&args(&["--async", "--actors", "3"])).unwrap();
    assert_eq!((&*p.mode, p.actors), ("async-3", 3));
}

/// docs/portable.md's command (the held-out and portable layouts, six arms, 10 seeds).
#[test]
fn the_portable_plan_is_the_bash_protocol() {
    let names = [
        "heldout/ho-p1",
        "heldout/ho-p2",
        "heldout/ho-p3",
        "heldout/ho-c1",
    ];
    let names = [
        &names[..],
        &["heldout/ho-c2", "portable/pt-c1", "portable/pt-p1"],
    ]
    .concat();
    let files: Vec<String> = names
        .iter()
        .map(|n| repo(&format!("domains/{n}.toml")))
        .collect();
    let arms = [
        "ddpg",
        "cap",
        "cap-portable",
        "cap-portable-dagger",
        "cap-gated",
        "uniform-shield",
    ];
    let (domains, arms_s) = (files.join(" "), arms.join(" "));
    let a = [
        "--quick",
        "--solo",
        "--seeds",
        "10",
        "--domains",
        &domains,
        "--arms",
        &arms_s,
    ];
    let p = plan(&args(&a)).unwrap();
    let short: Vec<&str> = names
        .iter()
        .map(|n| n.rsplit('/').next().unwrap())
        .collect();
    let kinds: Vec<_> = p
        .domains
        .iter()
        .map(|d| (&*d.name, d.kind.name(), d.components))
        .collect();
    // the kind is each file's `base`
    let want: Vec<_> = short
        .iter()
        .map(|n| {
            if n.contains("-p") {
                (*n, "pothole", 4)
            } else {
                (*n, "cross", 2)
            }
        })
        .collect();
    assert_eq!(kinds, want);
    assert!(p.domains.iter().zip(&files).all(|(d, f)| d.arg == *f));
    let with_seeds: Vec<(&str, u32)> = short.iter().map(|n| (*n, 10)).collect();
    assert_eq!(runs(&p), bash_runs(&with_seeds, &arms));
    let src: Vec<_> = p
        .sources
        .iter()
        .map(|d| (&*d.name, &*d.arg, d.components, d.source))
        .collect();
    assert_eq!(
        src,
        [
            ("src-pothole", "pothole", 4, "planner"),
            ("src-cross", "cross", 2, "scripted")
        ]
    );
    assert_eq!(
        &p.stems[..4],
        ["ho-p1", "portable", "portable-dagger", "ho-p1-gated"]
    );
}

#[test]
fn unknown_or_repeated_arms_and_domains_are_one_clear_error() {
    let err = |a: &[&str]| format!("{:#}", plan(&args(a)).unwrap_err());
    assert!(err(&["--arms", "ddpg bogus"]).starts_with("--arms: unknown arm 'bogus' (ddpg cap"));
    assert_eq!(err(&["--arms", "cap cap"]), "--arms names 'cap' twice");
    assert!(err(&["--domains", "nowhere"]).starts_with("--domains: unknown domain 'nowhere'"));
    assert!(err(&["--domains", "cross cross"]).starts_with("--domains names 'cross' twice"));
    assert!(err(&["--solo", "--async"]).contains("--solo and --async"));
}

#[test]
fn lines_carry_the_plan_with_a_dash_for_no_flags() {
    let p = plan(&args(&[
        "--arms",
        "ddpg cap-goal",
        "--domains",
        "cross",
        "--seeds",
        "1",
    ]))
    .unwrap();
    let want = "mode\tlockstep\n\
                domain\tcross\tcross\tcross\t2\tscripted\t1\n\
                arm\tddpg\tddpg\t-\t-\n\
                arm\tcap-goal\tcap\t--prior-goal\t--goal-conditioned\n\
                stem\tcross\nstem\tcross-goal\n\
                run\tcross\tddpg\t1\tcross\nrun\tcross\tcap-goal\t1\tcross-goal\n";
    let text = lines(&p);
    let steps = ["make", "stage", "quiet", "last-line", "copy", "say"];
    let (plan_lines, step_lines): (Vec<&str>, Vec<&str>) = text
        .lines()
        .partition(|l| !steps.contains(&l.split('\t').next().unwrap()));
    assert_eq!(plan_lines.join("\n") + "\n", want);
    assert_eq!(step_lines.len(), 2 * 9, "{text}");
    assert_eq!(step_lines[0], "make\tcross\t-");
    assert_eq!(
        step_lines[7],
        "last-line\t{priors}/cross.safety.json\tprior\tevaluate\t--model\t{priors}/cross.bin\t--safety-map\t--episodes\t0"
    );
    assert_eq!(step_lines[8], "say\t[plot-cross] {figures}/cross_*.png");
}

/// A step as a command line, `{priors}` and `{figures}` kept.
fn show(step: &Step) -> String {
    match step {
        Step::Stage { name, bin, args } => format!("[{name}] {bin} {}", args.join(" ")),
        Step::Quiet {
            bin,
            args,
            last_line,
        } => {
            let tail = last_line.as_ref().map(|f| format!(" | tail -n 1 >{f}"));
            format!("{bin} {}{}", args.join(" "), tail.unwrap_or_default())
        }
        Step::Copy { from, to } => format!("cp {from} {to}"),
        Step::Say { text } => format!("echo {text}"),
    }
}

fn steps_of(p: &Plan, stem: &str) -> Vec<String> {
    let m = p.priors.iter().find(|m| m.stem == stem).unwrap();
    m.steps.iter().map(show).collect()
}

/// scripts/experiment.sh at main's `train_prior pothole pothole-gated --gate` after its two
/// copies, with --pairs 600 --epochs 2 (the full sequence against main's script:
/// scripts/experiment-compare.sh).
#[test]
fn a_gated_prior_is_the_methods_data_trained_with_the_gate() {
    let a = [
        "--domains",
        "pothole",
        "--arms",
        "cap cap-gated",
        "--pairs",
        "600",
    ];
    let p = plan(&args(&[&a[..], &["--epochs", "2"]].concat())).unwrap();
    let (pri, fig) = ("{priors}", "{figures}");
    let collect = format!("[collect-pothole] prior collect --domain pothole --source ddpg --out {pri}/pothole.csv --seed 1 --pairs 600");
    assert_eq!(steps_of(&p, "pothole")[0], collect);
    let want = [
        format!("cp {pri}/pothole.csv {pri}/pothole-gated.csv"),
        format!("cp {pri}/pothole.collect.json {pri}/pothole-gated.collect.json"),
        format!("[train-pothole-gated] prior train --data {pri}/pothole-gated.csv --domain pothole --components 4 --out {pri}/pothole-gated.bin --seed 1 --gate --epochs 2"),
        format!("prior plot --what data --data {pri}/pothole-gated.csv --domain pothole --out {fig}/pothole-gated_expert_data.png"),
        format!("prior plot --what samples --model {pri}/pothole-gated.bin --out {fig}/pothole-gated_prior_samples.png"),
        format!("prior plot --what density --model {pri}/pothole-gated.bin --out {fig}/pothole-gated_prior_density.png"),
        format!("prior plot --what safety-map --model {pri}/pothole-gated.bin --out {fig}/pothole-gated_prior_safety_map.png"),
        format!("prior evaluate --model {pri}/pothole-gated.bin --safety-map --episodes 0 | tail -n 1 >{pri}/pothole-gated.safety.json"),
        format!("echo [plot-pothole-gated] {fig}/pothole-gated_*.png"),
    ];
    assert_eq!(steps_of(&p, "pothole-gated"), want);
    let order: Vec<(&str, Vec<String>)> = p
        .priors
        .iter()
        .map(|m| (&*m.stem, m.needs.clone()))
        .collect();
    assert_eq!(
        order,
        [
            ("pothole", vec![]),
            ("pothole-gated", vec!["pothole".into()])
        ]
    );
}

/// Every arm on two domains: every stem the runs take is made, each after the stems it needs;
/// the portable priors' sources first, their safety maps last.
#[test]
fn every_prior_is_made_after_what_it_needs() {
    let all: Vec<&str> = ARMS.iter().map(|a| a.name).collect();
    let p = plan(&args(&["--arms", &all.join(" ")])).unwrap();
    let made: Vec<&str> = p.priors.iter().map(|m| &*m.stem).collect();
    for (i, m) in p.priors.iter().enumerate() {
        for need in &m.needs {
            assert!(
                made[..i].contains(&need.as_str()),
                "{} needs {need}",
                m.stem
            );
        }
    }
    for stem in &p.stems {
        assert!(made.contains(&stem.as_str()), "{stem} is not made");
    }
    assert_eq!(
        &made[..4],
        ["src-pothole", "src-cross", "portable", "portable-dagger"]
    );
    let last = &made[made.len() - 4..];
    assert_eq!(
        last,
        [
            "cross-portable",
            "pothole-portable",
            "cross-portable-dagger",
            "pothole-portable-dagger"
        ]
    );
    // cross's goal-conditioned prior has its own expert, pothole's takes the method's data
    let first = |stem: &str| steps_of(&p, stem)[0].clone();
    assert!(first("cross-goal").contains("--source scripted-goal"));
    assert!(first("pothole-goal").starts_with("cp {priors}/pothole.csv"));
    assert!(first("pothole-dagger").contains("--source dagger --prior {priors}/pothole.bin --base {priors}/pothole.csv --out {priors}/pothole-dagger.csv --seed 1 --episodes 50"));
}

/// --priors DIR: the stems are copied from DIR (nothing collected or trained), or read in
/// place; a stem missing there is one clear error.
#[test]
fn taken_priors_are_copied_or_read_in_place() {
    let dir = std::env::temp_dir().join(format!("mdnp-plan-priors-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for f in [
        "cross.bin",
        "cross.csv",
        "cross.collect.json",
        "cross-cover.bin",
        "cross-cover.csv",
    ] {
        std::fs::write(dir.join(f), b"x").unwrap();
    }
    let from = dir.to_str().unwrap().to_string();
    let a = [
        "--domains",
        "cross",
        "--arms",
        "cap cap-cover",
        "--priors",
        &from,
    ];
    let p = plan(&args(&a)).unwrap();
    let all: Vec<String> = p
        .priors
        .iter()
        .flat_map(|m| m.steps.iter().map(show))
        .collect();
    let want = [
        format!("cp {from}/cross.bin {{priors}}/"),
        format!("cp {from}/cross.csv {{priors}}/"),
        format!("cp {from}/cross.collect.json {{priors}}/"),
        format!("echo [priors] cross: {from}/cross.bin"),
        format!("cp {from}/cross-cover.bin {{priors}}/"),
        format!("cp {from}/cross-cover.csv {{priors}}/"),
        format!("echo [priors] cross: {from}/cross-cover.bin"),
    ];
    assert_eq!(all, want);
    let p = plan(&args(&[&a[..], &["--priors-in-place"]].concat())).unwrap();
    let all: Vec<String> = p
        .priors
        .iter()
        .flat_map(|m| m.steps.iter().map(show))
        .collect();
    assert_eq!(all, [want[3].clone(), want[6].clone()]);
    let a = [
        "--domains",
        "cross",
        "--arms",
        "cap-dagger",
        "--priors",
        &from,
    ];
    let err = format!("{:#}", plan(&args(&a)).unwrap_err());
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(
        err,
        format!("--priors: no {from}/cross-dagger.bin: train the priors first (drop --priors)")
    );
}

/// The checks that were scripts/experiment.sh's, with its messages.
#[test]
fn the_scripts_argument_checks_are_the_plans() {
    let err = |a: &[&str]| format!("{:#}", plan(&args(a)).unwrap_err());
    assert_eq!(
        err(&["--tag", "a/b"]),
        "--tag must be 1 to 16 characters of [A-Za-z0-9_-], not 'a/b'"
    );
    assert!(err(&["--tag", "a-tag-that-is-far-too-long"]).starts_with("--tag must be"));
    assert!(plan(&args(&["--tag", "Ab_9-x"])).is_ok());
    assert_eq!(
        err(&["--solo", "--actors", "2"]),
        "--actors N needs --async"
    );
    assert_eq!(
        err(&["--actors", "2"]),
        "--actors N needs --async (the default lockstep mode has one actor per fleet)"
    );
    assert!(
        err(&["--arms", " "]).starts_with("--arms needs at least one arm (ddpg cap uniform-shield")
    );
    assert!(err(&["--domains", " "]).starts_with("--domains needs at least one domain"));
    let dir = std::env::temp_dir().join(format!("mdnp-plan-checks-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (slow, nobase) = (dir.join("slow.toml"), dir.join("nobase.toml"));
    std::fs::write(&slow, "base = \"cross\"\nstep_cost = \"busy:100us\"\n").unwrap();
    std::fs::write(&nobase, "max_steps = 10\n").unwrap();
    let (slow_s, nobase_s) = (slow.to_str().unwrap(), nobase.to_str().unwrap());
    let (e_slow, e_base) = (err(&["--domains", slow_s]), err(&["--domains", nobase_s]));
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(e_slow, format!("{slow_s} sets step_cost: chapter-6 runs take environments whose steps cost nothing (the cost is for scripts/scaling.sh); remove the key"));
    assert!(
        e_base.starts_with("--domains: ") && e_base.contains("base"),
        "{e_base}"
    );
}
