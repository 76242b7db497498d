//! The scripts stay clean under shellcheck (scripts/test.sh, the README's test command,
//! installs it).

use std::path::PathBuf;
use std::process::Command;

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
