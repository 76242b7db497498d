//! The scripts stay clean under shellcheck (installed by .ci/run on CI machines).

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
    let out = match Command::new("shellcheck").args(&scripts).output() {
        Ok(out) => out,
        Err(_) if std::env::var_os("CI").is_none() => {
            eprintln!(
                "shellcheck is not installed: skipped here (CI installs it and runs this check)"
            );
            return;
        }
        Err(e) => panic!("shellcheck is required on CI: {e}"),
    };
    assert!(
        out.status.success(),
        "shellcheck:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
}
