//! One fleet name, one fleet, machine-wide. Fleets are told apart by name only (the iceoryx2
//! prefix, see the module docs of common/ipc/src/lib.rs), whatever folder they run from, so a
//! second fleet of a name already running would talk to the first one's processes. The fleet's
//! learner (and `fleet.sh up` before it launches anything, through `learner claim`) *claims*
//! the name: it is refused while a fleet of that name from another run folder lives, and the
//! claim writes an owner record where every process of the site can read it,
//! `<root><prefix>owner` (removed with the fleet's other files by [`purge_fleet`]).
//!
//! A claim also fixes the fleet's *instance*, a random 64-bit id kept in the run folder's
//! `instance` file, so a restarted learner or component rejoins the same instance. Every
//! message carries the sender's instance ([`MsgHeader::instance`]) and every receiver drops
//! and counts one of another instance (common/ipc/src/admit.rs). A process learns its instance
//! from `MDNP_INSTANCE` (fleet.sh sets it for every component), else from its site's owner
//! record; one that finds neither (a process started before any learner, or in another site
//! beyond a Zenoh tunnel) has instance 0 and accepts and is accepted by every instance.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use iceoryx2::node::{Node, NodeState};
use iceoryx2::prelude::CallbackProgression;
use serde::{Deserialize, Serialize};

use super::*;

/// Environment variable holding the fleet instance (16 hex digits) of a process.
pub const INSTANCE_ENV: &str = "MDNP_INSTANCE";
/// The run folder's file holding its fleet's instance (16 hex digits and a newline).
pub const INSTANCE_FILE: &str = "instance";

/// Who runs a fleet: the site-wide owner record.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FleetOwner {
    /// The fleet instance, 16 hex digits.
    pub instance: String,
    /// The fleet's run folder (absolute).
    pub run_dir: PathBuf,
    /// The claiming process: the learner, or `fleet.sh up` until the learner has claimed.
    pub pid: u32,
    /// That process's start time (clock ticks after boot, `/proc/<pid>/stat` field 22), so a
    /// later process that reuses the pid is not taken for the owner (absent in older records,
    /// which are judged by the pid alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pid_start: Option<u64>,
}

fn owner_path(fleet: &str) -> Result<PathBuf> {
    let paths = FleetPaths::of(fleet)?;
    Ok(paths.root.join(format!("{}owner", paths.prefix)))
}

/// The owner record of `fleet` in this site, if there is a readable one.
pub fn read_owner(fleet: &str) -> Result<Option<FleetOwner>> {
    let path = owner_path(fleet)?;
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    match serde_json::from_str(&text) {
        Ok(owner) => Ok(Some(owner)),
        Err(e) => {
            // A torn or foreign file claims nothing; the next claim rewrites it.
            tracing::warn!(
                "ignoring the unreadable fleet owner record {}: {e}",
                path.display()
            );
            Ok(None)
        }
    }
}

/// `id` as written in files and `MDNP_INSTANCE`.
pub fn format_instance(id: u64) -> String {
    format!("{id:016x}")
}

/// An instance id of [`format_instance`]'s form; `what` names its origin in the error.
pub fn parse_instance(text: &str, what: &str) -> Result<u64> {
    let t = text.trim();
    match u64::from_str_radix(t, 16) {
        Ok(id) if t.len() == 16 && id != 0 => Ok(id),
        _ => bail!("{what}: {t:?} is not a fleet instance (16 hex digits, not all zero): remove it to get a new one"),
    }
}

/// `MDNP_INSTANCE`, if set (and not empty).
pub fn instance_from_env() -> Result<Option<u64>> {
    match std::env::var(INSTANCE_ENV) {
        Ok(v) if v.is_empty() => Ok(None),
        Ok(v) => parse_instance(&v, INSTANCE_ENV).map(Some),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => bail!("{INSTANCE_ENV} is not valid UTF-8"),
    }
}

/// This process's instance for fleet `fleet` when it has none yet: `MDNP_INSTANCE`, else the
/// owner record's, else 0 (see the module docs). [`open_node`] calls it.
pub(crate) fn adopt_instance(fleet: &str) -> Result<()> {
    if instance() != 0 {
        return Ok(());
    }
    let id = match instance_from_env()? {
        Some(id) => id,
        None => match read_owner(fleet)? {
            Some(owner) => parse_instance(&owner.instance, "the fleet owner record")?,
            None => 0,
        },
    };
    adopt_instance_if_unset(id);
    Ok(())
}

fn pid_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0
        && (unsafe { libc::kill(pid, 0) } == 0
            || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM))
}

/// The start time of process `pid` (field 22 of `/proc/<pid>/stat`), if it can be read.
fn pid_start_time(pid: u32) -> Option<u64> {
    start_time_in_stat(&std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?)
}

/// Field 22 of a `/proc/<pid>/stat` line.
fn start_time_in_stat(stat: &str) -> Option<u64> {
    // The command name (field 2) is in parentheses and may hold spaces or ')': the fields
    // after the last ')' start at field 3.
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(22 - 3)?.parse().ok()
}

/// Whether the process that wrote `owner` still runs: its pid lives and, when the record
/// has one, with the same start time (not a new process that got the recycled pid).
fn owner_alive(owner: &FleetOwner) -> bool {
    pid_alive(owner.pid)
        && match (owner.pid_start, pid_start_time(owner.pid)) {
            (Some(recorded), Some(now)) => recorded == now,
            _ => true,
        }
}

/// Live iceoryx2 nodes of `fleet` in this site (dead ones are cleaned on the way).
fn live_nodes(fleet: &str) -> Result<usize> {
    let config = fleet_config(fleet, 0)?;
    let mut alive = 0;
    Node::<Ipc>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => alive += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("listing the nodes of fleet {fleet} failed: {e:?}"))?;
    Ok(alive)
}

fn absolute(dir: &Path) -> Result<PathBuf> {
    let abs = std::path::absolute(dir).with_context(|| format!("the path {}", dir.display()))?;
    // The same folder however it is named (a symlink, `..`), once it exists.
    Ok(abs.canonicalize().unwrap_or(abs))
}

/// Refuses when a fleet named `fleet` runs in this site from another run folder than
/// `run_dir`: its owner process lives, or any of its iceoryx2 nodes does. Returns the owner
/// record when it is `run_dir`'s own (a restart of the same fleet).
pub fn check_fleet_free(fleet: &str, run_dir: &Path) -> Result<Option<FleetOwner>> {
    let run_dir = absolute(run_dir)?;
    let owner = read_owner(fleet)?;
    match owner {
        Some(o) if o.run_dir == run_dir => Ok(Some(o)),
        Some(o) => {
            let nodes = live_nodes(fleet)?;
            if owner_alive(&o) || nodes > 0 {
                bail!(
                    "fleet {fleet} is already running from {} (pid {}, {nodes} live processes): give this fleet another name, or stop that one first (MDNP_RUNS={} scripts/fleet.sh down {fleet})",
                    o.run_dir.display(),
                    o.pid,
                    o.run_dir.parent().unwrap_or(Path::new("/")).display(),
                );
            }
            // A dead fleet of another folder: its name is free again.
            Ok(None)
        }
        None => Ok(None),
    }
}

/// Claims fleet `fleet` for the run folder `run_dir` (created if missing) as process `pid`
/// and returns its instance, which this process now uses: refused as [`check_fleet_free`];
/// the instance is `MDNP_INSTANCE` when set, else (unless `fresh`) the one of the folder's
/// owner record or `instance` file, else a new random one. Writes the folder's `instance` file
/// and the owner record.
pub fn claim_fleet(fleet: &str, run_dir: &Path, pid: u32, fresh: bool) -> Result<u64> {
    let own = check_fleet_free(fleet, run_dir)?;
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let file = run_dir.join(INSTANCE_FILE);
    let id = match instance_from_env()? {
        Some(id) => id,
        None if fresh => new_instance(),
        None => match own {
            Some(o) => parse_instance(&o.instance, "the fleet owner record")?,
            None => match std::fs::read_to_string(&file) {
                Ok(text) => parse_instance(&text, &file.display().to_string())?,
                Err(_) => new_instance(),
            },
        },
    };
    let text = format!("{}\n", format_instance(id));
    crate::files::write_atomic(&file, text.as_bytes())?;
    let owner = FleetOwner {
        instance: format_instance(id),
        run_dir: absolute(run_dir)?,
        pid,
        pid_start: pid_start_time(pid),
    };
    let record = owner_path(fleet)?;
    if let Some(root) = record.parent() {
        std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
    }
    crate::files::write_atomic(&record, serde_json::to_string(&owner)?.as_bytes())?;
    set_instance(id);
    Ok(id)
}

fn new_instance() -> u64 {
    loop {
        let id: u64 = rand::random();
        if id != 0 {
            return id;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn owner_record(fleet: &str, pid_start: Option<u64>) -> FleetOwner {
        let owner = FleetOwner {
            instance: format_instance(7),
            run_dir: PathBuf::from("/nonexistent/another-run"),
            pid: std::process::id(),
            pid_start,
        };
        let record = owner_path(fleet).unwrap();
        std::fs::create_dir_all(record.parent().unwrap()).unwrap();
        crate::files::write_atomic(&record, serde_json::to_string(&owner).unwrap().as_bytes())
            .unwrap();
        owner
    }

    #[test]
    fn a_live_pid_with_another_start_time_is_a_recycled_pid_and_frees_the_name() {
        let fleet = format!("claimpid{}", std::process::id());
        let here = std::env::temp_dir().join(format!("{fleet}-here"));
        let start = pid_start_time(std::process::id()).expect("this process's start time");
        // The owner record names this (live) process, started when it was: refused.
        owner_record(&fleet, Some(start));
        let refused = check_fleet_free(&fleet, &here).unwrap_err().to_string();
        assert!(refused.contains("already running"), "{refused}");
        // A record without a start time (an older one) is judged by the pid: refused too.
        owner_record(&fleet, None);
        assert!(check_fleet_free(&fleet, &here).is_err());
        // The same pid with another start time is another process: the name is free.
        owner_record(&fleet, Some(start + 1));
        assert_eq!(check_fleet_free(&fleet, &here).unwrap(), None);
        purge_fleet(&fleet).unwrap();
    }

    #[test]
    fn the_start_time_is_read_past_a_command_name_with_spaces_and_parentheses() {
        let fields: Vec<String> = (3..=30).map(|f| (f * 10).to_string()).collect();
        let line = format!("4242 (a b) (c)) {}", fields.join(" "));
        assert_eq!(start_time_in_stat(&line), Some(220));
        assert_eq!(start_time_in_stat("4242 (cut"), None);
        assert_eq!(pid_start_time(u32::MAX), None);
    }
}
