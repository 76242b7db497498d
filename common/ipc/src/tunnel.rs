//! Files and arguments for iceoryx2's Zenoh tunnel (`iox2-link-tunnel-zenoh`, installed by
//! `scripts/fleet.sh install-tunnel`), which mirrors a fleet's publish-subscribe and event
//! services between sites (hosts). See `docs/multihost.md`.
//!
//! The tunnel is a separate process: it reads its iceoryx2 config from
//! `<dir>/config/iceoryx2.toml` (iceoryx2's project-local config file, relative to its working
//! directory), which must equal the fleet's [`fleet_config`] exactly (root, prefix, limits), and
//! its Zenoh config from `<dir>/zenoh.json5`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::*;
use iceoryx2::service::messaging_pattern::MessagingPattern;

use crate::{fleet_config, termination_requested, Ipc, Services};

/// The services that cross between sites, with their messaging pattern. The prior
/// (request-response, which the tunnel does not carry) stays local: every site runs a replica,
/// and its wake events stay local too.
pub fn bridged_services(fleet: &str) -> Result<Vec<(String, MessagingPattern)>> {
    let s = Services::new(fleet)?;
    Ok(vec![
        (s.experience(), MessagingPattern::PublishSubscribe),
        (s.learner_wake(), MessagingPattern::Event),
        (s.policy(), MessagingPattern::PublishSubscribe),
        (s.control(), MessagingPattern::PublishSubscribe),
        (s.broadcast_wake(), MessagingPattern::Event),
        (s.acks(), MessagingPattern::PublishSubscribe),
        (s.credit(), MessagingPattern::PublishSubscribe),
    ])
}

/// How the tunnel's Zenoh session reaches the other sites.
#[derive(Debug, Clone, Default)]
pub struct ZenohEndpoints {
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints of other sites' tunnels to connect to, e.g. `tcp/learner-host:7447`.
    pub connect: Vec<String>,
}

/// Refuses an endpoint that is not `proto/address:port` (Zenoh's locator syntax).
fn validate_endpoint(endpoint: &str) -> Result<()> {
    let Some((proto, addr)) = endpoint.split_once('/') else {
        bail!("zenoh endpoint {endpoint:?} has no protocol: write it like tcp/127.0.0.1:7447");
    };
    if proto.is_empty() || !proto.bytes().all(|b| b.is_ascii_alphanumeric()) {
        bail!(
            "zenoh endpoint {endpoint:?}: protocol {proto:?} is not a word like tcp, udp or quic"
        );
    }
    let Some((host, port)) = addr.rsplit_once(':') else {
        bail!("zenoh endpoint {endpoint:?} has no port: write it like tcp/127.0.0.1:7447");
    };
    if host.is_empty() || port.parse::<u16>().is_err() {
        bail!(
            "zenoh endpoint {endpoint:?}: host or port is invalid (want host:port, port 0-65535)"
        );
    }
    Ok(())
}

/// The Zenoh config (JSON, which is valid JSON5): peer mode, no multicast scouting (sites find
/// each other only through the given endpoints, so a test on loopback never meets a stranger).
pub fn zenoh_config(endpoints: &ZenohEndpoints) -> Result<String> {
    if endpoints.listen.is_empty() && endpoints.connect.is_empty() {
        bail!(
            "the tunnel needs --listen or --connect (or both): otherwise it reaches no other site"
        );
    }
    for e in endpoints.listen.iter().chain(&endpoints.connect) {
        validate_endpoint(e)?;
    }
    let config = serde_json::json!({
        "mode": "peer",
        "listen": { "endpoints": endpoints.listen },
        // Keep retrying a peer that is down (a restarted tunnel on the other site) instead of
        // giving up at start-up.
        "connect": { "endpoints": endpoints.connect, "exit_on_failure": false, "timeout_ms": -1 },
        "scouting": { "multicast": { "enabled": false } },
    });
    Ok(serde_json::to_string_pretty(&config)?)
}

/// What [`write_tunnel_files`] wrote.
#[derive(Debug, Clone)]
pub struct TunnelFiles {
    /// The folder to start the tunnel in (iceoryx2 reads `config/iceoryx2.toml` below it).
    pub dir: PathBuf,
    /// The iceoryx2 config.
    pub iceoryx2_config: PathBuf,
    /// The Zenoh config.
    pub zenoh_config: PathBuf,
}

/// Writes the tunnel's two config files for fleet `fleet` in this process's site.
pub fn write_tunnel_files(
    fleet: &str,
    dir: &Path,
    endpoints: &ZenohEndpoints,
) -> Result<TunnelFiles> {
    let config = fleet_config(fleet, 0)?;
    let toml = toml::to_string(&config).context("serialising the fleet's iceoryx2 config")?;
    let zenoh = zenoh_config(endpoints)?;
    let config_dir = dir.join("config");
    std::fs::create_dir_all(&config_dir)
        .with_context(|| format!("creating {}", config_dir.display()))?;
    let iceoryx2_config = config_dir.join("iceoryx2.toml");
    crate::files::write_atomic(&iceoryx2_config, toml.as_bytes())?;
    let zenoh_config = dir.join("zenoh.json5");
    crate::files::write_atomic(&zenoh_config, zenoh.as_bytes())?;
    Ok(TunnelFiles {
        dir: dir.to_path_buf(),
        iceoryx2_config,
        zenoh_config,
    })
}

/// The tunnel's command-line arguments (after the program name): bridge only
/// [`bridged_services`], wake on Zenoh arrivals and on the fleet's two local wake events, and
/// poll every `poll_ms` as a safety net.
pub fn tunnel_args(fleet: &str, files: &TunnelFiles, poll_ms: u64) -> Result<Vec<String>> {
    let s = Services::new(fleet)?;
    let mut args = vec![
        "--zenoh-config".to_string(),
        files.zenoh_config.to_string_lossy().into_owned(),
        "--reactive".to_string(),
        "--poll".to_string(),
        poll_ms.to_string(),
    ];
    // Local senders notify these after every send, so the tunnel forwards at once.
    for wake in [s.learner_wake(), s.broadcast_wake()] {
        args.push("--listener".to_string());
        args.push(wake);
    }
    for (name, _) in bridged_services(fleet)? {
        args.push("--allow".to_string());
        args.push(name);
    }
    Ok(args)
}

/// Waits until every bridged service exists in this site (created by the local learner or
/// actors). The tunnel must start after them: a service it mirrors from another site first is
/// created with the config's defaults, which do not match every service's settings.
pub fn wait_for_services(fleet: &str, timeout: Duration) -> Result<()> {
    let config = fleet_config(fleet, 0)?;
    let deadline = Instant::now() + timeout;
    for (name, pattern) in bridged_services(fleet)? {
        let service_name =
            ServiceName::new(&name).map_err(|e| anyhow!("service name {name:?}: {e:?}"))?;
        loop {
            let exists = Ipc::does_exist(&service_name, &config, pattern)
                .map_err(|e| anyhow!("looking up service {name:?} failed: {e:?}"))?;
            if exists {
                break;
            }
            if Instant::now() >= deadline {
                bail!(
                    "service {name:?} of fleet {fleet} does not exist in this site after {timeout:?}: start the site's learner or actors before its tunnel"
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    Ok(())
}

/// How [`supervise`] runs and restarts the tunnel.
#[derive(Debug, Clone)]
pub struct Supervision {
    /// The tunnel executable and its arguments.
    pub command: Vec<String>,
    /// Its working directory ([`TunnelFiles::dir`]).
    pub dir: PathBuf,
    /// Written once the tunnel is started (scripts wait for it).
    pub ready_file: Option<PathBuf>,
    /// Restart the tunnel when acked actors of this site have had messages unacknowledged for
    /// this long without any ack progress; `None`: never (the learner's site, whose own actors
    /// are not acked: a watcher subscribed to their experience would count as a receiver while
    /// the learner is down, and their outbox guarantee would be lost).
    pub stall: Option<Duration>,
}

/// Runs the tunnel of an actor site and restarts it when the bridge stalls, until SIGINT/SIGTERM
/// (then it stops the tunnel and returns).
///
/// Why: the 0.10 tunnel is a prototype, and one of its races loses bridges. A peer's offer is
/// described by a Zenoh query sent when the offer's liveliness token arrives; when the reply
/// does not come (the query raced the queryable's declaration; seen in about one start in four
/// on loopback) the offer stays pending for good and that service is not bridged. A restarted
/// tunnel on either side re-declares or re-queries every offer. The actor site sees a stall end
/// to end: its acked actors send (`F/experience` here) and no [`Ack`](crate::ipc::Ack) comes.
pub fn supervise(fleet: &str, sup: &Supervision) -> Result<()> {
    use crate::{self as ipc, Wake, Waker, FLAG_ACKED};
    use std::collections::HashMap;

    let Some(stall) = sup.stall else {
        return run_unwatched(fleet, sup);
    };
    let node = ipc::open_node(fleet, 0, "tunnel-watch")?;
    let services = Services::new(fleet)?;
    let mut experience = ipc::ExperienceSubscriber::new(&node, fleet)?;
    let acks = ipc::acks_service(&node, fleet)?
        .subscriber_builder()
        .create()
        .map_err(ipc::port_error("subscriber", &services.acks()))?;
    // The learner -> actors direction: a policy must arrive within `stall` of every start.
    let mut policy = ipc::PolicySubscriber::new(&node, fleet)?;
    let waker = Waker::new(Duration::ZERO)?;
    let mut child = spawn_tunnel(sup)?;
    crate::files::write_ready_file(sup.ready_file.as_deref())?;
    let mut started = Instant::now();
    let mut policy_seen = false;
    let mut restarts = 0u64;
    // Per actor: (incarnation, highest seq sent + 1, next seq acknowledged).
    let mut actors: HashMap<u32, (u32, u64, u64)> = HashMap::new();
    let mut waiting_since: Option<Instant> = None;
    loop {
        let mut progressed = false;
        experience.drain(|m| {
            if m.flags & FLAG_ACKED == 0 {
                return;
            }
            let entry = actors
                .entry(m.actor)
                .or_insert((m.incarnation, 0, m.resend_from));
            if entry.0 != m.incarnation {
                *entry = (m.incarnation, 0, m.resend_from);
            }
            entry.1 = entry.1.max(m.seq + 1);
        })?;
        while let Some(sample) = acks
            .receive()
            .map_err(|e| anyhow!("receiving acks failed: {e:?}"))?
        {
            let ack = sample.payload();
            if let Some(entry) = actors.get_mut(&ack.actor) {
                if entry.0 == ack.incarnation && ack.next_seq > entry.2 {
                    entry.2 = ack.next_seq;
                    progressed = true;
                }
            }
        }
        if policy.latest()?.is_some() {
            policy_seen = true;
        }
        let outstanding = actors.values().any(|&(_, sent, acked)| sent > acked);
        waiting_since = match (outstanding, progressed, waiting_since) {
            (false, _, _) => None,
            (true, true, _) | (true, false, None) => Some(Instant::now()),
            (true, false, since) => since,
        };
        let no_acks = waiting_since.is_some_and(|t| t.elapsed() >= stall);
        let no_policy = !policy_seen && started.elapsed() >= stall;
        if no_acks || no_policy {
            restarts += 1;
            let what = if no_acks {
                "ack"
            } else {
                "policy from the learner"
            };
            tracing::warn!(
                "fleet {fleet}: no {what} for {stall:?}: restarting the tunnel (restart {restarts})"
            );
            stop_child(&mut child);
            child = spawn_tunnel(sup)?;
            started = Instant::now();
            policy_seen = false;
            waiting_since = outstanding.then(Instant::now);
        }
        if let Some(status) = child.try_wait().context("checking the tunnel process")? {
            bail!("the tunnel exited by itself ({status}): see its log above");
        }
        let listeners = [experience.listener(), policy.listener()];
        if waker.wait(&listeners, Duration::from_millis(500))? == Wake::Terminate {
            stop_child(&mut child);
            tracing::info!("fleet {fleet}: tunnel stopped ({restarts} restarts after stalls)");
            return Ok(());
        }
    }
}

/// The tunnel as a child, stopped with this process.
fn run_unwatched(fleet: &str, sup: &Supervision) -> Result<()> {
    let _ = termination_requested(); // install the SIGTERM handler now
    let mut child = spawn_tunnel(sup)?;
    crate::files::write_ready_file(sup.ready_file.as_deref())?;
    // Nothing to wait on but a signal and the child: check both a few times a second.
    loop {
        if let Some(status) = child.try_wait().context("checking the tunnel process")? {
            bail!("the tunnel exited by itself ({status}): see its log above");
        }
        if termination_requested() {
            stop_child(&mut child);
            tracing::info!("fleet {fleet}: tunnel stopped");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn spawn_tunnel(sup: &Supervision) -> Result<std::process::Child> {
    use std::os::unix::process::CommandExt;
    let (program, args) = sup
        .command
        .split_first()
        .ok_or_else(|| anyhow!("no tunnel command given"))?;
    let mut command = std::process::Command::new(program);
    command.args(args).current_dir(&sup.dir);
    // SAFETY: prctl is async-signal-safe; it only asks the kernel to SIGKILL the tunnel when
    // this supervisor dies (even by SIGKILL), so no tunnel outlives it.
    unsafe {
        command.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    command.spawn().with_context(|| {
        format!("starting the tunnel {program}: install it with scripts/fleet.sh install-tunnel")
    })
}

fn stop_child(child: &mut std::process::Child) {
    // SIGTERM first: the tunnel removes its iceoryx2 node on a clean stop.
    let pid = child.id() as libc::pid_t;
    // SAFETY: signalling our own child process.
    unsafe {
        libc::kill(pid, libc::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        if matches!(child.try_wait(), Ok(Some(_))) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}
