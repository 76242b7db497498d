//! Fleet names, sites, iceoryx2 configuration, nodes, stale-node cleanup and termination.

use std::fmt::Debug;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeState};
use iceoryx2::prelude::{CallbackProgression, FileName, NodeName, Path, SemanticString};

use super::*;

// ---------------------------------------------------------------------------------------------
// Fleet config, nodes, stale cleanup
// ---------------------------------------------------------------------------------------------

/// Longest accepted fleet name.
pub const MAX_FLEET_NAME: usize = 32;
/// Actor slots every service is sized for when the caller knows fewer (or passes 0): processes
/// that do not know the actor count (an `actor`) then size services exactly like the learner.
pub const DEFAULT_ACTOR_CAPACITY: usize = 64;
/// Hard upper bound on the actor count.
pub const MAX_ACTORS: usize = 1024;
/// Ports beyond the actor slots: learner, prior, tools, and restarted processes whose dead
/// predecessor is not cleaned up yet.
pub(crate) const PORT_HEADROOM: usize = 8;
/// Per-connection queue (messages) from one actor (or one Zenoh tunnel) to the learner before
/// backpressure. A tunnel is one connection for all the actors beyond it: with (remote actors x
/// ack window) <= this, it never blocks on a learner that is not draining.
pub const EXPERIENCE_BUFFER: usize = 32;
/// Largest subscriber queue `F/experience` allows. A Zenoh tunnel subscribes with it and also
/// receives its own publications (it skips them when it reads): a queue no larger than what it
/// publishes in one round (up to its 64-frame inbox) would fill with them and block it for good.
pub(crate) const EXPERIENCE_MAX_BUFFER: usize = 128;
/// Experience subscribers (the learner, a Zenoh tunnel, a restarted learner and tools).
pub(crate) const EXPERIENCE_SUBSCRIBERS: usize = 4;
/// Acks one actor's queue holds (every actor reads every actor's acks).
pub(crate) const ACK_BUFFER: usize = 256;
/// Default most messages an acked actor has in flight. The learner queues [`EXPERIENCE_BUFFER`]
/// messages from a Zenoh tunnel (then the tunnel blocks, and its 64-frame inbox overflows), so
/// (remote actors x window) must stay <= 32.
pub const DEFAULT_ACK_WINDOW: usize = 8;
/// Default wait for an ack before an acked actor resends what is unacknowledged.
pub const DEFAULT_RESEND_AFTER: Duration = Duration::from_secs(2);
/// Default bound on a blocked experience send.
pub const DEFAULT_BACKPRESSURE_TIMEOUT: Duration = Duration::from_secs(5);
/// Default busy-wait before sleeping in a wait.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(20);
/// How many times a polling loop re-reads one port (shared memory, no system call) with a
/// spin hint between two yields of its core. A yield is a system call: yielding on every look
/// put about a microsecond between a message's arrival and its pick-up on each side of a prior
/// round trip; a few reads in between cost the core's other tasks at most about as long.
pub const POLLS_PER_YIELD: usize = 8;

/// `CLOCK_MONOTONIC` in nanoseconds: one clock for every process of a host, so a peer's
/// "I poll until" promise (`PriorRequest::polls_until_ns`, `PriorResponse::polls_until_ns`)
/// can be compared with this process's now. Prior requests never leave their host.
pub fn monotonic_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// How long before a peer's promised last poll a message must be sent to skip its wake-up
/// notification: far more than a store takes to become visible to another core.
pub const SKIP_NOTIFY_MARGIN_NS: u64 = 5_000;

/// Whether a message sent now reaches a peer that promised to poll at or after
/// `polls_until_ns` without a notification (a notification is a system call on both sides;
/// the prior's whole response step, its notification included, measured 2.1 us here).
pub fn peer_still_polls(polls_until_ns: u64) -> bool {
    monotonic_ns().saturating_add(SKIP_NOTIFY_MARGIN_NS) < polls_until_ns
}

/// Root of all fleets' iceoryx2 directories.
pub const FLEET_ROOT: &str = "/tmp/iceoryx2/mdnp";

/// Refuses a fleet name outside `[A-Za-z0-9_-]{1,32}`.
pub fn validate_fleet_name(fleet: &str) -> Result<()> {
    if fleet.is_empty() {
        bail!("fleet name is empty: use 1 to {MAX_FLEET_NAME} characters of [A-Za-z0-9_-]");
    }
    if fleet.len() > MAX_FLEET_NAME {
        bail!(
            "fleet name {fleet:?} has {} characters, at most {MAX_FLEET_NAME} are allowed",
            fleet.len()
        );
    }
    if let Some(c) = fleet
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        bail!("fleet name {fleet:?} contains {c:?}: only [A-Za-z0-9_-] are allowed");
    }
    Ok(())
}

/// Environment variable naming the iceoryx2 *site* a process belongs to (see [`FleetPaths`]).
pub const SITE_ENV: &str = "MDNP_SITE";
/// Longest accepted site name.
pub const MAX_SITE_NAME: usize = 8;
/// Longest unix socket path (`sun_path` holds 108 bytes with the terminating zero).
pub(crate) const MAX_SOCKET_PATH: usize = 107;
/// Longest file name iceoryx2 appends to root + prefix: a listener id (a u128, up to 39 digits)
/// and `.event`.
pub(crate) const LONGEST_SUFFIX: usize = 39 + ".event".len();

/// Refuses a site name outside `[a-z0-9]{1,8}` (no `_`: the site ends at the first `_` of the
/// prefix `mdnp-<site>_<fleet>.`, so two (site, fleet) pairs never share a prefix).
pub fn validate_site_name(site: &str) -> Result<()> {
    if site.is_empty()
        || site.len() > MAX_SITE_NAME
        || !site
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit())
    {
        bail!("site name {site:?} (from {SITE_ENV}) is invalid: use 1 to {MAX_SITE_NAME} characters of [a-z0-9]");
    }
    Ok(())
}

/// The site of this process: `$MDNP_SITE` (validated), or `None` (the default site) when unset
/// or empty.
pub fn site_from_env() -> Result<Option<String>> {
    match std::env::var(SITE_ENV) {
        Ok(site) if site.is_empty() => Ok(None),
        Ok(site) => validate_site_name(&site).map(|()| Some(site)),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => {
            bail!("{SITE_ENV} is not valid UTF-8: use 1 to {MAX_SITE_NAME} characters of [a-z0-9]")
        }
    }
}

/// Where one fleet's iceoryx2 resources live (for `fleet.sh down`; see the module docs).
///
/// A *site* is one iceoryx2 system: everything that shares its root and prefix sees each other,
/// nothing else does. A host normally is one site (the default). Several sites on one host stand
/// in for several hosts (a loopback test of the Zenoh tunnel): the default site of fleet `F` is
/// root `/tmp/iceoryx2/mdnp/`, prefix `mdnp_F.`; site `S` is root `/tmp/iceoryx2/mdnp-S/`,
/// prefix `mdnp-S_F.`. A process joins site `S` when `MDNP_SITE=S` is set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetPaths {
    /// iceoryx2 `global.root_path`: [`FLEET_ROOT`]`/` (or [`FLEET_ROOT`]`-<site>/`), shared by
    /// all fleets of the site; the fleet's files there are `<prefix>*` (anywhere below) and the
    /// node detail directories `nodes/<node id>/` of its nodes (ids from
    /// `nodes/<prefix><id>.node_monitor`).
    pub root: PathBuf,
    /// iceoryx2 `global.prefix`: `mdnp_<fleet>.` (or `mdnp-<site>_<fleet>.`); shared memory is
    /// `/dev/shm/<prefix>*`.
    pub prefix: String,
}

impl FleetPaths {
    /// The paths of `fleet` (validated) in this process's site ([`site_from_env`]).
    pub fn of(fleet: &str) -> Result<Self> {
        Self::at(fleet, site_from_env()?.as_deref())
    }

    /// The paths of `fleet` in site `site` (`None`: the default site).
    pub fn at(fleet: &str, site: Option<&str>) -> Result<Self> {
        validate_fleet_name(fleet)?;
        let paths = match site {
            None => Self {
                root: PathBuf::from(format!("{FLEET_ROOT}/")),
                prefix: format!("mdnp_{fleet}."),
            },
            Some(site) => {
                validate_site_name(site)?;
                Self {
                    root: PathBuf::from(format!("{FLEET_ROOT}-{site}/")),
                    prefix: format!("mdnp-{site}_{fleet}."),
                }
            }
        };
        let longest = paths.root.as_os_str().len() + paths.prefix.len() + LONGEST_SUFFIX;
        if longest > MAX_SOCKET_PATH {
            bail!(
                "fleet {fleet:?} in site {:?}: iceoryx2's event socket paths would reach {longest} bytes, unix sockets allow {MAX_SOCKET_PATH}: shorten the fleet name by {} characters",
                site.unwrap_or("default"),
                longest - MAX_SOCKET_PATH
            );
        }
        Ok(paths)
    }
}

/// The file a fleet's learner leaves in its site's root when its run has ended
/// (`<root><prefix>run_over`), so an actor started afterwards exits at once instead of waiting
/// for a learner that will not come. A fresh learner removes it; [`purge_fleet`] removes it with
/// the fleet's other files.
pub struct RunOverMarker(PathBuf);

impl RunOverMarker {
    /// The marker of `fleet` in this process's site.
    pub fn of(fleet: &str) -> Result<Self> {
        let paths = FleetPaths::of(fleet)?;
        Ok(Self(paths.root.join(format!("{}run_over", paths.prefix))))
    }

    /// Whether the fleet's run has ended.
    pub fn is_set(&self) -> bool {
        self.0.exists()
    }

    /// Marks the run ended.
    pub fn set(&self) -> Result<()> {
        if let Some(dir) = self.0.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        std::fs::write(&self.0, b"the run is over\n")
            .with_context(|| format!("writing {}", self.0.display()))
    }

    /// A new run starts: removes a previous run's marker.
    pub fn clear(&self) -> Result<()> {
        match std::fs::remove_file(&self.0) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(e).with_context(|| format!("removing {}", self.0.display()))
            }
            _ => Ok(()),
        }
    }
}

pub(crate) fn capacity(actors: usize) -> Result<usize> {
    if actors > MAX_ACTORS {
        bail!("{actors} actors requested, at most {MAX_ACTORS} are supported");
    }
    Ok(actors.max(DEFAULT_ACTOR_CAPACITY))
}

/// The iceoryx2 config of fleet `fleet`: own `prefix` (complete isolation from other fleets and
/// from default iceoryx2 users) and limits sized for `actors` actors (at least
/// [`DEFAULT_ACTOR_CAPACITY`], so pass 0 when unknown). The first process to open a service fixes
/// its limits: for more than 64 actors, pass the same count to every process of the fleet.
pub fn fleet_config(fleet: &str, actors: usize) -> Result<Config> {
    let paths = FleetPaths::of(fleet)?;
    let cap = capacity(actors)?;
    let ports = cap + PORT_HEADROOM;
    let nodes = ports + PORT_HEADROOM;

    let mut config = Config::default();
    let root = paths.root.to_string_lossy().into_owned();
    let root = Path::new(root.as_bytes())
        .map_err(|e| anyhow!("fleet {fleet}: root path {root:?} rejected by iceoryx2: {e:?}"))?;
    config.global.set_root_path(&root);
    config.global.prefix = FileName::new(paths.prefix.as_bytes()).map_err(|e| {
        anyhow!(
            "fleet {fleet}: prefix {:?} rejected by iceoryx2: {e:?}",
            paths.prefix
        )
    })?;

    let ps = &mut config.defaults.publish_subscribe;
    ps.max_publishers = ports;
    ps.max_subscribers = ports;
    ps.max_nodes = nodes;
    ps.subscriber_max_buffer_size = EXPERIENCE_BUFFER;
    ps.subscriber_max_borrowed_samples = 4;
    ps.publisher_max_loaned_samples = 2;

    let ev = &mut config.defaults.event;
    ev.max_listeners = ports;
    ev.max_notifiers = ports;
    ev.max_nodes = nodes;

    let rr = &mut config.defaults.request_response;
    rr.max_clients = ports;
    rr.max_servers = 4;
    rr.max_nodes = nodes;
    rr.max_active_requests_per_client = 4;
    rr.max_response_buffer_size = 2;
    rr.max_loaned_requests = 2;
    rr.max_borrowed_responses_per_pending_response = 2;
    Ok(config)
}

/// Result of a stale-resource sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Nodes of live processes.
    pub alive: usize,
    /// Dead nodes whose resources were removed now.
    pub removed: usize,
    /// Dead nodes that could not be removed (permissions, another process cleaning them).
    pub failed: usize,
}

/// Removes the resources of every dead node (e.g. a SIGKILLed process) of `config`'s fleet.
pub fn cleanup_stale_config(config: &Config) -> Result<CleanupReport> {
    let mut report = CleanupReport::default();
    Node::<Ipc>::list(config, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => match view.try_remove_stale_resources() {
                Ok(()) => report.removed += 1,
                Err(e) => {
                    tracing::warn!("could not remove a dead iceoryx2 node: {e:?}");
                    report.failed += 1;
                }
            },
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                tracing::warn!("iceoryx2 node {id:?} is inaccessible or undefined");
                report.failed += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing the nodes of the fleet failed: {e:?}"))?;
    if report.removed > 0 {
        tracing::info!("removed the resources of {} dead node(s)", report.removed);
    }
    Ok(report)
}

/// [`cleanup_stale_config`] for fleet `fleet` (callable on demand, e.g. by `fleet.sh`).
pub fn cleanup_stale(fleet: &str, actors: usize) -> Result<CleanupReport> {
    cleanup_stale_config(&fleet_config(fleet, actors)?).with_context(|| format!("fleet {fleet}"))
}

/// Creates this process's node of fleet `fleet` (`name` e.g. "learner", "actor-3", "prior"),
/// after removing the resources of dead nodes so a restart after `kill -9` just works. Also
/// installs iceoryx2's SIGINT/SIGTERM handler now (not at the first wait), so a termination
/// request during start-up is seen by the first wait instead of killing the process.
pub fn open_node(fleet: &str, actors: usize, name: &str) -> Result<Node<Ipc>> {
    let config = fleet_config(fleet, actors)?;
    adopt_instance(fleet)?;
    let _ = termination_requested();
    // Creating a node already cleans dead nodes (cleanup_dead_nodes_on_creation); the explicit
    // sweep first reports what it found.
    let report = cleanup_stale_config(&config).with_context(|| format!("fleet {fleet}"))?;
    if report.failed > 0 {
        tracing::warn!(
            "fleet {fleet}: {} dead node(s) could not be cleaned",
            report.failed
        );
    }
    let node_name = NodeName::new(name)
        .map_err(|e| anyhow!("fleet {fleet}: node name {name:?} rejected: {e:?}"))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .create::<Ipc>()
        .map_err(|e| anyhow!("fleet {fleet}: creating iceoryx2 node {name:?} failed: {e:?}"))
}

/// Removes every file of fleet `fleet`: its node detail directories, its `<prefix>*` files under
/// the root, and `/dev/shm/<prefix>*`. Only for when no process of the fleet is alive
/// (`fleet.sh down` after stopping everything); other fleets are untouched. Returns the number
/// of files and directories removed.
pub fn purge_fleet(fleet: &str) -> Result<usize> {
    fn remove_prefixed(dir: &std::path::Path, prefix: &str, removed: &mut usize) -> Result<()> {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return Ok(());
        };
        for entry in entries.flatten() {
            let path = entry.path();
            let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
            if is_dir {
                remove_prefixed(&path, prefix, removed)?;
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                match std::fs::remove_file(&path) {
                    Ok(()) => *removed += 1,
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        return Err(e).with_context(|| format!("removing {}", path.display()))
                    }
                }
            }
        }
        Ok(())
    }

    let paths = FleetPaths::of(fleet)?;
    let mut removed = 0;
    // node detail directories are named by node id; the fleet's ids are in its monitor files
    let nodes = paths.root.join("nodes");
    if let Ok(entries) = std::fs::read_dir(&nodes) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let Some(rest) = name.strip_prefix(&paths.prefix) else {
                continue;
            };
            let id = rest.split('.').next().unwrap_or("");
            if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
                continue;
            }
            let dir = nodes.join(id);
            if dir.is_dir() {
                std::fs::remove_dir_all(&dir)
                    .with_context(|| format!("removing {}", dir.display()))?;
                removed += 1;
            }
        }
    }
    remove_prefixed(&paths.root, &paths.prefix, &mut removed)?;
    remove_prefixed(
        std::path::Path::new("/dev/shm"),
        &paths.prefix,
        &mut removed,
    )?;
    Ok(removed)
}

pub(crate) static TERMINATION: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// True once SIGINT or SIGTERM was received (installs iceoryx2's handler on the first call).
///
/// Sticky: iceoryx2's own `SignalHandler::termination_requested()` *consumes* the signal (and
/// `WaitSet` and `Node::wait` call it), so a second check would miss it. Use this function (and
/// [`Waker`], which records what its WaitSet reports) instead of iceoryx2's, and avoid
/// `Node::wait`.
pub fn termination_requested() -> bool {
    use std::sync::atomic::Ordering;
    if TERMINATION.load(Ordering::Relaxed) {
        return true;
    }
    if iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
        TERMINATION.store(true, Ordering::Relaxed);
        return true;
    }
    false
}

pub(crate) fn record_termination() {
    TERMINATION.store(true, std::sync::atomic::Ordering::Relaxed);
}
