//! Runs that cannot collide or destroy (issue 29): `scripts/experiment.sh` checks every
//! argument before any work, never replaces a results folder without `--force`, leaves an
//! earlier one byte-identical when it fails or is interrupted, and two experiments at once give
//! a lone run's numbers; SIGINT/SIGTERM of experiment.sh, fleet.sh up/wait, continual.sh,
//! soak.sh and scaling.sh ends every process of the run with one line and leaves none of its
//! files in /dev/shm or /tmp/iceoryx2. Other fleets run on the machine at the same time, so
//! the checks count only files and processes that carry this test's own fleet names or folder.

mod support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use support::{fleet_name, s, wait_until, Fleet, FleetSpec, WorkDir};

fn script(name: &str) -> Command {
    let mut cmd = Command::new(support::repo().join("scripts").join(name));
    let bin_dir = support::bin("learner").parent().unwrap().to_path_buf();
    cmd.env("MDNP_BIN", bin_dir);
    cmd
}

/// Every file under `dir` (relative path -> bytes): what "byte-identical" compares.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// An earlier run's results folder: a few files, one nested.
fn previous_results(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    support::write_files(
        dir,
        &[
            ("summary.md", "# an earlier summary\n"),
            ("summary.json", "{\"cross\": {}}\n"),
            ("runs/exp-cross-cap-s1/episodes.csv", "actor,episode\n"),
        ],
    );
    snapshot(dir)
}

/// Files in /dev/shm and below /tmp/iceoryx2 whose names contain `needle`.
fn ipc_files(needle: &str) -> Vec<String> {
    fn walk(dir: &Path, needle: &str, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.contains(needle) {
                out.push(e.path().display().to_string());
            }
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&e.path(), needle, out);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), needle, &mut out);
    walk(Path::new("/tmp/iceoryx2"), needle, &mut out);
    out
}

/// Live processes whose command line mentions `needle` (this test's folder): none may outlive
/// an interrupted script. Zombies have an empty command line.
fn processes_mentioning(needle: &str) -> Vec<String> {
    let me = std::process::id().to_string();
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .bytes()
                .all(|b| b.is_ascii_digit())
        })
        .filter(|e| e.file_name().to_string_lossy() != me)
        .filter_map(|e| {
            let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            cmd.contains(needle)
                .then(|| format!("{}: {cmd}", e.file_name().to_string_lossy()))
        })
        .collect()
}

/// Whether process `pid` has a handler for SIGTERM (bash has one once its `trap` is set).
fn catches_term(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|t| {
            let line = t.lines().find(|l| l.starts_with("SigCgt:"))?.to_string();
            u64::from_str_radix(line["SigCgt:".len()..].trim(), 16).ok()
        })
        .is_some_and(|mask| mask & (1 << (15 - 1)) != 0)
}

fn signal(child: &Child, sig: &str) {
    let status = Command::new("kill")
        .args([&format!("-{sig}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "kill -{sig} {}", child.id());
}

/// The child's exit code and stderr, once it ended (bounded: it must end by itself).
fn finish(child: Child) -> (Option<i32>, String) {
    let out: Output = child.wait_with_output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// After an interrupt: the exit code of the signal, one line on stderr that starts with `what`
/// and names `partial`, no process of the run, no iceoryx2 file of `needle`.
fn assert_clean_interrupt(
    code: Option<i32>,
    stderr: &str,
    sig: &str,
    what: &str,
    partial: &str,
    folder: &Path,
    needle: &str,
) {
    let want = if sig == "INT" { 130 } else { 143 };
    assert_eq!(
        code,
        Some(want),
        "exit code after SIG{sig}; stderr:\n{stderr}"
    );
    let line = format!("{what}: interrupted (SIG{sig})");
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("interrupted"))
        .collect();
    assert_eq!(lines.len(), 1, "one line about the interrupt:\n{stderr}");
    assert!(
        lines[0].starts_with(&line) && lines[0].contains(partial),
        "want `{line} ... {partial}`:\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    let left = processes_mentioning(s(folder));
    assert!(left.is_empty(), "processes left: {left:?}");
    let files = ipc_files(needle);
    assert!(files.is_empty(), "iceoryx2 files left: {files:?}");
}

/// Sends `sig` to `child`, waits for it to end and checks that it ended cleanly
/// ([`assert_clean_interrupt`]).
fn interrupt_cleanly(
    child: Child,
    sig: &str,
    what: &str,
    partial: &str,
    folder: &Path,
    needle: &str,
) {
    signal(&child, sig);
    let (code, stderr) = finish(child);
    assert_clean_interrupt(code, &stderr, sig, what, partial, folder, needle);
}

/// Every bad value is one line naming its flag, exit 1, and nothing made: not the --out folder,
/// not a build. The script's own checks (values, flags, folders) come before it needs the
/// binaries (MDNP_BIN points nowhere, so a check that came too late would fail differently);
/// the protocol's (arms, domains, modes, the tag) are `learner experiment plan`'s, run before
/// anything is made.
#[test]
fn experiment_checks_every_argument_before_any_work() {
    let dir = WorkDir::new("exp-args");
    let out = dir.join("out");
    let cases: &[(&[&str], &str)] = &[
        (&["--seeds", "0"], "--seeds"),
        (&["--seeds", "zero"], "--seeds"),
        (&["--seeds"], "--seeds"),
        (&["--episodes", "-3"], "--episodes"),
        (&["--pairs", "0"], "--pairs"),
        (&["--epochs", "1.5"], "--epochs"),
        (&["--parallel", "two"], "--parallel"),
        (&["--async", "--actors", "0"], "--actors"),
        (&["--priors", "/nonexistent/priors"], "--priors"),
        (&["--bogus"], "--bogus"),
    ];
    let plans: &[(&[&str], &str)] = &[
        (&["--actors", "2"], "--actors"),
        (&["--solo", "--async"], "--solo"),
        (&["--arms", "ddpg bogus"], "bogus"),
        (&["--arms", "cap cap"], "--arms"),
        (&["--arms", " "], "--arms"),
        (&["--domains", "nowhere"], "nowhere"),
        (&["--domains", "cross cross"], "--domains"),
        (&["--tag", "a/b"], "--tag"),
        (&["--tag", "a-tag-that-is-far-too-long"], "--tag"),
    ];
    let nowhere = dir.join("no-binaries");
    let with_bins = |args: &[&str]| {
        script("experiment.sh")
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
    };
    let without = |args: &[&str]| {
        Command::new(support::repo().join("scripts/experiment.sh"))
            .args(args)
            .arg("--out")
            .arg(&out)
            .env("MDNP_BIN", &nowhere)
            .output()
    };
    let runs = cases.iter().map(|(a, f)| (*a, *f, without(a)));
    let runs = runs.chain(plans.iter().map(|(a, f)| (*a, *f, with_bins(a))));
    for (args, flag, run) in runs {
        let run = run.unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(1), "{args:?}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{args:?}: one line:\n{stderr}");
        assert!(
            stderr.starts_with("experiment.sh: ") && stderr.contains(flag),
            "{args:?}: names {flag}:\n{stderr}"
        );
        assert!(
            !out.exists(),
            "{args:?}: nothing is made before the refusal"
        );
    }
}

/// An existing results folder (or priors folder, when the run would train new ones) is refused
/// in one line without --force, and stays byte-identical.
#[test]
fn experiment_refuses_to_replace_results_without_force() {
    let dir = WorkDir::new("exp-exists");
    let out = dir.join("out");
    let before = previous_results(&out.join("lockstep"));
    let refuse = |extra: &[&str]| {
        let run = script("experiment.sh")
            .args(["--domains", "cross", "--episodes", "4"])
            .args(extra)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
        assert_eq!(run.status.code(), Some(1), "{stderr}");
        stderr
    };
    let stderr = refuse(&[]);
    assert_eq!(
        stderr,
        format!(
            "experiment.sh: {} exists; --force to replace it or --out another\n",
            out.join("lockstep").display()
        )
    );
    assert_eq!(snapshot(&out.join("lockstep")), before);
    // Another mode's results folder does not exist, but the priors folder does.
    std::fs::create_dir_all(out.join("priors")).unwrap();
    std::fs::write(out.join("priors/cross.bin"), b"an earlier prior").unwrap();
    let stderr = refuse(&["--solo"]);
    assert!(
        stderr.contains(&format!("{} exists", out.join("priors").display()))
            && stderr.contains("--force")
            && stderr.lines().count() == 1,
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(out.join("priors/cross.bin")).unwrap(),
        b"an earlier prior"
    );
    assert!(!out.join("solo").exists());
}

/// With --force, a run that fails (a corrupt prior: its fleets cannot start) leaves the earlier
/// results byte-identical and says where its partial output is.
#[test]
fn failed_experiment_leaves_the_previous_results_byte_identical() {
    let dir = WorkDir::new("exp-fails");
    let out = dir.join("out");
    let before = previous_results(&out.join("lockstep"));
    std::fs::create_dir_all(out.join("priors")).unwrap();
    std::fs::write(out.join("priors/cross.bin"), b"not a prior").unwrap();
    std::fs::write(out.join("priors/cross.csv"), b"task,sx,sy,ax,ay\n").unwrap();
    let tag = format!("f{}", std::process::id());
    let run = script("experiment.sh")
        .args([
            "--domains",
            "cross",
            "--arms",
            "cap",
            "--seeds",
            "1",
            "--episodes",
            "4",
        ])
        .args(["--tag", &tag, "--force", "--priors"])
        .arg(out.join("priors"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("FAILED"), "{stderr}");
    let last = stderr.lines().last().unwrap();
    let partial = last
        .split("partial output in ")
        .nth(1)
        .and_then(|rest| rest.split(';').next())
        .unwrap_or_else(|| panic!("no partial folder named:\n{stderr}"));
    assert!(Path::new(partial).is_dir(), "{last}");
    assert!(last.contains("is as it was"), "{last}");
    assert_eq!(snapshot(&out.join("lockstep")), before);
    assert!(ipc_files(&format!("mdnp_{tag}-")).is_empty());
}

/// The same command (one --tag) three times, twice at once from two --out folders: every
/// summary equals the lone run's (but the wall-time figure actor_held_s), and nothing of their
/// fleets is left in shared memory.
#[test]
fn two_experiments_at_once_give_a_lone_runs_numbers() {
    let dir = WorkDir::new("exp-twice");
    let tag = format!("c{}", std::process::id());
    let start = |name: &str| {
        script("experiment.sh")
            .args(["--domains", "cross", "--seeds", "2", "--episodes", "6"])
            .args(["--pairs", "600", "--epochs", "2", "--tag", &tag, "--out"])
            .arg(dir.join(name))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let lone = finish(start("lone"));
    assert_eq!(lone.0, Some(0), "{}", lone.1);
    let (a, b) = (start("a"), start("b"));
    for (name, (code, stderr)) in [("a", finish(a)), ("b", finish(b))] {
        assert_eq!(code, Some(0), "{name}: {stderr}");
    }
    let summary = |name: &str| {
        let text = std::fs::read_to_string(dir.join(name).join("lockstep/summary.json")).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        for arms in v.as_object_mut().unwrap().values_mut() {
            for figures in arms.as_object_mut().unwrap().values_mut() {
                figures.as_object_mut().unwrap().remove("actor_held_s");
            }
        }
        v
    };
    let lone = summary("lone");
    assert!(
        lone["cross"]["cap"]["jumpstart"]["mean"].is_number(),
        "{lone}"
    );
    assert_eq!(summary("a"), lone);
    assert_eq!(summary("b"), lone);
    assert!(ipc_files(&format!("mdnp_{tag}-")).is_empty());
}

/// SIGINT in the middle of the runs (with --force over an earlier folder): exit 130, one line
/// naming the partial folder, every process and fleet ended, the earlier folder untouched.
#[test]
fn interrupted_experiment_stops_everything_and_keeps_the_previous_results() {
    let dir = WorkDir::new("exp-interrupt");
    let out = dir.join("out");
    let before = previous_results(&out.join("lockstep"));
    let tag = format!("i{}", std::process::id());
    let child = script("experiment.sh")
        .args(["--domains", "cross", "--seeds", "2", "--episodes", "2000"])
        .args([
            "--pairs", "600", "--epochs", "2", "--tag", &tag, "--force", "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let partial = || -> Option<PathBuf> {
        std::fs::read_dir(&out)
            .ok()?
            .flatten()
            .map(|e| e.path())
            .find(|p| p.to_string_lossy().contains("lockstep.partial."))
    };
    let runs_started = || {
        partial().is_some_and(|p| {
            std::fs::read_dir(p.join("results/runs"))
                .is_ok_and(|d| d.flatten().any(|e| e.path().join("episodes.csv").is_file()))
        })
    };
    wait_until(180, "a run's episodes.csv", runs_started);
    let needle = format!("mdnp_{tag}-");
    assert!(
        !ipc_files(&needle).is_empty(),
        "the running fleets' files are seen"
    );
    signal(&child, "INT");
    let (code, stderr) = finish(child);
    let partial = partial().expect("the partial folder stays");
    assert_clean_interrupt(
        code,
        &stderr,
        "INT",
        "experiment.sh",
        s(&partial),
        dir.path(),
        &needle,
    );
    assert!(stderr.contains("is as it was"), "{stderr}");
    assert_eq!(snapshot(&out.join("lockstep")), before);
}

/// SIGTERM of `fleet.sh wait`: the fleet goes down (every component ended, its shared memory
/// removed), one line names its folder.
#[test]
fn interrupted_fleet_wait_takes_the_fleet_down() {
    let dir = WorkDir::new("wait-interrupt");
    let spec = FleetSpec {
        episodes: 1_000_000,
        lockstep: true,
        ..FleetSpec::default()
    };
    let fleet = Fleet::start(&dir, "wint", &spec);
    let pids: Vec<String> = ["learner", "actor-0"]
        .iter()
        .map(|c| std::fs::read_to_string(fleet.dir().join(format!("{c}.pid"))).unwrap())
        .collect();
    let child = script("fleet.sh")
        .args(["wait", &fleet.name])
        .env("MDNP_RUNS", &fleet.runs)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_until(30, "fleet.sh wait's trap", || catches_term(child.id()));
    let needle = format!("mdnp_{}.", fleet.name);
    let folder = fleet.dir();
    interrupt_cleanly(child, "TERM", "fleet.sh", s(&folder), dir.path(), &needle);
    for pid in pids {
        assert!(
            !Path::new(&format!("/proc/{}", pid.trim())).exists(),
            "{pid} alive"
        );
    }
}

/// SIGTERM of `fleet.sh up` while it starts the fleet: what it started is stopped and removed.
#[test]
fn interrupted_fleet_up_stops_what_it_started() {
    let dir = WorkDir::new("up-interrupt");
    let name = fleet_name("uint");
    let runs = dir.join("runs");
    let spec = FleetSpec {
        actors: 3,
        episodes: 1_000_000,
        lockstep: false,
        ..FleetSpec::default()
    };
    let child = script("fleet.sh")
        .arg("up")
        .arg(&name)
        .args(spec.args())
        .env("MDNP_RUNS", &runs)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The trap is set before the first component starts; the learner's pid file appears
    // when it has started, well before it and then three actors are ready.
    let learner_pid = runs.join(&name).join("learner.pid");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while !(catches_term(child.id()) && learner_pid.metadata().is_ok_and(|m| m.len() > 0)) {
        assert!(
            std::time::Instant::now() < deadline,
            "fleet.sh up never started its learner"
        );
        std::thread::yield_now();
    }
    let needle = format!("mdnp_{name}.");
    let folder = runs.join(&name);
    interrupt_cleanly(child, "TERM", "fleet.sh", s(&folder), dir.path(), &needle);
    let pid = std::fs::read_to_string(&learner_pid).unwrap();
    assert!(
        !Path::new(&format!("/proc/{}", pid.trim())).exists(),
        "the learner {pid} is alive"
    );
}

/// soak.sh, continual.sh and scaling.sh, each interrupted once its first fleet runs.
/// `partial` is the folder (below the work folder) whose partial results must be kept.
fn interrupt_once_a_fleet_runs(
    what: &str,
    args: &[&str],
    fleet_prefix: impl Fn(u32) -> String,
    partial: &str,
) {
    let dir = WorkDir::new(&format!("{}-interrupt", what.trim_end_matches(".sh")));
    let runs = dir.join("runs");
    let child = script(what)
        .args(args.iter().map(|a| a.replace("DIR", s(dir.path()))))
        .env("MDNP_RUNS", &runs)
        .env("TMPDIR", dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let prefix = fleet_prefix(child.id());
    let needle = format!("mdnp_{prefix}");
    wait_until(300, "the first fleet's shared memory", || {
        !ipc_files(&needle).is_empty()
    });
    let partial = dir.join(partial);
    interrupt_cleanly(child, "TERM", what, s(&partial), dir.path(), &needle);
}

#[test]
fn interrupted_soak_stops_everything() {
    let name = fleet_name("soak");
    interrupt_once_a_fleet_runs(
        "soak.sh",
        &[&name, "5", "100000"],
        |_| format!("{name}-"),
        "runs",
    );
}

#[test]
fn interrupted_continual_stops_everything() {
    interrupt_once_a_fleet_runs(
        "continual.sh",
        &[
            "--domain",
            "cross",
            "--tasks",
            "2",
            "--seeds",
            "1",
            "--episodes",
            "5000",
            "--parallel",
            "1",
            "--out",
            "DIR/continual",
        ],
        |pid| format!("ct{pid}-"),
        "continual",
    );
}

#[test]
fn interrupted_scaling_stops_everything() {
    interrupt_once_a_fleet_runs(
        "scaling.sh",
        &["--quick", "--seconds", "30", "--out", "DIR/scaling"],
        |pid| format!("sc{pid}-"),
        "scaling/cells",
    );
}

/// ddpg_learns.sh interrupted while a solo run is in progress: the run ends at once and the
/// script's one line reaches stderr although the run's own output goes to /dev/null (a trap
/// runs inside the interrupted call, with its redirections: scripts/lib.sh's `mdnp_run --log`).
#[test]
fn interrupted_ddpg_learns_stops_its_run_and_says_so() {
    let dir = WorkDir::new("ddpg-learns-interrupt");
    let out = dir.join("out");
    let child = script("ddpg_learns.sh")
        .arg("5")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_until(120, "the first solo run's folder", || {
        out.join("cross-ddpg-s1").exists()
    });
    let needle = dir
        .path()
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    interrupt_cleanly(
        child,
        "TERM",
        "ddpg_learns.sh",
        s(&out),
        dir.path(),
        &needle,
    );
}
