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
    let facts: Vec<_> = p
        .domains
        .iter()
        .map(|d| (&*d.name, d.components, d.source, d.seeds))
        .collect();
    assert_eq!(
        facts,
        [("cross", 2, "scripted", 5), ("pothole", 4, "ddpg", 2)]
    );
    assert_eq!(
        runs(&p),
        bash_runs(&[("cross", 5), ("pothole", 2)], &["ddpg", "cap"])
    );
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
    let facts: Vec<_> = p
        .domains
        .iter()
        .map(|d| (&*d.name, d.components, d.source, d.seeds))
        .collect();
    assert_eq!(
        facts,
        [("cross", 2, "scripted", 3), ("pothole", 4, "planner", 3)]
    );
    assert_eq!(
        runs(&p),
        bash_runs(&[("cross", 3), ("pothole", 3)], &["ddpg", "cap"])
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
    assert_eq!(lines(&p), want);
}
