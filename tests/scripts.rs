//! The scripts stay clean under shellcheck (scripts/test.sh, the README's test command,
//! installs it).

mod support;

use std::path::PathBuf;
use std::process::Command;
use support::WorkDir;

#[test]
fn scripts_pass_shellcheck() {
    let scripts: Vec<PathBuf> =
        std::fs::read_dir(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts"))
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "sh"))
            .collect();
    assert!(scripts.len() >= 2, "scripts/*.sh not found");
    let out = Command::new("shellcheck")
        .args(&scripts)
        .output()
        .unwrap_or_else(|e| {
            panic!("shellcheck cannot run ({e}): run the tests with scripts/test.sh, which installs it")
        });
    assert!(
        out.status.success(),
        "shellcheck:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

/// scripts/structure.py's `cycles` on `root`: (exit code, stdout).
fn structure_cycles(root: &std::path::Path) -> (Option<i32>, String) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts/structure.py");
    let out = Command::new("python3")
        .arg(script)
        .arg("cycles")
        .arg(root)
        .output()
        .unwrap_or_else(|e| panic!("python3 cannot run ({e}); scripts/test.sh needs it too"));
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

/// No crate's top-level modules name each other in a circle (docs/architecture.md): the
/// `crate::` graph of every crate of the repository has no cycle.
#[test]
fn no_module_cycle_in_any_crate() {
    let (code, out) = structure_cycles(std::path::Path::new(env!("CARGO_MANIFEST_DIR")));
    assert_eq!(code, Some(0), "scripts/structure.py cycles:\n{out}");
    assert!(out.contains("no cycle"), "{out}");
}

/// The check finds a cycle when there is one: `a` names `b` through `crate::`, `b` names `a`
/// through `super::` (a top-level file's `super` is the crate root); a test's use is no edge.
#[test]
fn the_module_cycle_check_finds_a_cycle() {
    let work = WorkDir::new("structure-cycle");
    let dir = work.path();
    let src = dir.join("demo/src");
    support::write_files(
        dir,
        &[
            ("demo/Cargo.toml", "[package]\nname = \"demo\"\n"),
            ("demo/src/lib.rs", "mod a;\nmod b;\nmod c;\n"),
            (
                "demo/src/a.rs",
                "use crate::b::B;\n// crate::c in a comment\n",
            ),
            (
                "demo/src/c.rs",
                "pub struct C;\n#[cfg(test)]\nmod t { use crate::a; }\n",
            ),
            ("demo/src/b.rs", "pub struct B;\nfn f() { super::c::C; }\n"),
        ],
    );
    let (code, out) = structure_cycles(dir);
    assert_eq!(code, Some(0), "a -> b -> c is no cycle:\n{out}");
    std::fs::write(
        src.join("b.rs"),
        "pub struct B;\nfn f() { super::a::g(); }\n",
    )
    .unwrap();
    let (code, out) = structure_cycles(dir);
    assert_eq!(code, Some(1), "{out}");
    assert!(
        out.contains("cycle in demo: a, b (a -> b; b -> a)"),
        "{out}"
    );
}
