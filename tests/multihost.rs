//! A fleet over two "hosts" on one machine: two iceoryx2 sites (own roots and prefixes, as two
//! hosts would have) bridged by two `iox2-link-tunnel-zenoh` processes over Zenoh on 127.0.0.1.
//! The learner runs in the default site, every actor in site `b`.
//!
//! Needs iceoryx2's Zenoh tunnel, whose build takes minutes, so these tests are ignored by
//! default (CI does not build it). Run them with
//!
//! ```text
//! scripts/fleet.sh install-tunnel
//! cargo test --test multihost -- --ignored
//! ```

mod support;

use std::path::PathBuf;
use support::{check_each_episode_once, episodes, ok, repo, summary, wait_until, Fleet, WorkDir};

const SECS: u64 = 240;

fn tunnel_installed() -> PathBuf {
    let tools = std::env::var_os("MDNP_TOOLS")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("target/tools"));
    let tunnel = tools.join("bin/iox2-link-tunnel-zenoh");
    assert!(
        tunnel.is_file(),
        "no tunnel at {}: run scripts/fleet.sh install-tunnel first",
        tunnel.display()
    );
    tunnel
}

/// A TCP port nobody listens on right now, for the learner site's tunnel.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The learner's fleet (default site, no actors, its tunnel listening on `endpoint`) and the
/// handle of its site `b` (not joined yet). Drop order: the site first, then the learner's fleet.
fn learner_and_site(
    dir: &WorkDir,
    label: &str,
    episodes: &str,
    seed: &str,
    endpoint: &str,
) -> (Fleet, Fleet) {
    let learner = Fleet::up(
        dir,
        label,
        &[
            "--domain",
            "cross",
            "--method",
            "ddpg",
            "--actors",
            "0",
            "--episodes",
            episodes,
            "--seed",
            seed,
            "--listen",
            endpoint,
        ],
    );
    let site = site_b(&learner);
    (learner, site)
}

/// The handle of `learner`'s fleet in site `b`.
fn site_b(learner: &Fleet) -> Fleet {
    Fleet {
        name: format!("{}@b", learner.name),
        runs: learner.runs.clone(),
    }
}

/// `fleet.sh join` of `site` to the learner's tunnel at `endpoint` with `actors` cross actors
/// (ids from 0).
fn join(site: &Fleet, endpoint: &str, actors: &str) -> std::process::Output {
    site.run(
        "join",
        &[
            "--connect",
            endpoint,
            "--domain",
            "cross",
            "--actors",
            actors,
            "--first-id",
            "0",
        ],
    )
}

/// [`learner_and_site`] on loopback, with site `b` joined by `actors` actors (ids 0..actors).
fn two_sites(dir: &WorkDir, label: &str, episodes: &str, actors: &str) -> (Fleet, Fleet) {
    tunnel_installed();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (learner, site) = learner_and_site(dir, label, episodes, "3", &endpoint);
    ok(&join(&site, &endpoint, actors));
    (learner, site)
}

/// Shared-memory files of `fleet` in site `b`.
fn site_shm_files(fleet: &str) -> Vec<String> {
    let prefix = format!("mdnp-b_{fleet}.");
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect()
}

/// Waits for both sites to finish, then checks that the learner counted `episodes` episodes and
/// no sequence gap, and that every episode came from the other site's actors 0 and 1 (the
/// learner's site has none), each once, none lost; returns the summary and the episodes.
fn finished_without_loss(
    learner: &Fleet,
    site: &Fleet,
    episodes_run: u64,
) -> (serde_json::Value, Vec<common::train::Episode>) {
    ok(&learner.run("wait", &["--timeout", &SECS.to_string()]));
    ok(&site.run("wait", &["--timeout", "60"]));
    let s = summary(&learner.dir());
    assert_eq!(s["episodes"], episodes_run);
    assert_eq!(s["sequence_gaps"], 0);
    let rows = episodes(&learner.dir().join("episodes.csv"));
    let by_actor = check_each_episode_once(&rows, &[]);
    assert_eq!(by_actor.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
    for (actor, (incarnations, missing)) in &by_actor {
        assert_eq!(
            (*incarnations, *missing),
            (1, 0),
            "actor {actor}: an episode was lost"
        );
    }
    (s, rows)
}

#[test]
#[ignore = "needs the Zenoh tunnel: scripts/fleet.sh install-tunnel, then --ignored"]
fn actors_in_another_site_feed_the_learner_through_the_tunnel_without_gaps() {
    let dir = WorkDir::new("multihost");
    let (learner, site) = two_sites(&dir, "mh", "60", "2");
    let (s, rows) = finished_without_loss(&learner, &site, 60);
    assert!(rows.len() >= 60, "{} episodes", rows.len());
    let steps: u64 = rows.iter().map(|r| r.length as u64).sum();
    assert!(s["transitions"].as_u64().unwrap() >= steps);

    ok(&site.run("down", &[]));
    ok(&learner.run("down", &[]));
    assert!(
        site_shm_files(&learner.name).is_empty(),
        "{:?}",
        site_shm_files(&learner.name)
    );
    assert!(learner.shm_files().is_empty(), "{:?}", learner.shm_files());
}

#[test]
#[ignore = "needs the Zenoh tunnel: scripts/fleet.sh install-tunnel, then --ignored"]
fn killing_either_tunnel_mid_run_loses_nothing() {
    let dir = WorkDir::new("multihost-kill");
    let (learner, site) = two_sites(&dir, "mhkill", "600", "2");

    wait_until(SECS, "40 episodes", || learner.episode_rows() >= 40);
    ok(&site.run("kill", &["tunnel", "--signal", "KILL"]));
    ok(&site.run("restart", &["tunnel"]));
    let resumed_at = learner.episode_rows();
    wait_until(
        SECS,
        "episodes through the restarted actor-site tunnel",
        || learner.episode_rows() >= resumed_at + 40,
    );
    ok(&learner.run("kill", &["tunnel", "--signal", "KILL"]));
    ok(&learner.run("restart", &["tunnel"]));

    // What the killed tunnels held was resent by the actors (acknowledged delivery).
    finished_without_loss(&learner, &site, 600);
}

/// A network namespace with a veth pair to the root namespace (`ip netns del` on drop): an
/// actor host with its own network stack, reached over a real interface.
struct NetNs {
    name: String,
}

impl NetNs {
    /// Needs root and iproute2; returns the namespace and (root side, namespace side) addresses.
    fn new() -> (NetNs, String, String) {
        let id = std::process::id() % 250 + 1;
        let ns = NetNs {
            name: format!("mdnp{}", std::process::id()),
        };
        let (root_if, ns_if) = (format!("mv{id}a"), format!("mv{id}b"));
        let (root_ip, ns_ip) = (format!("10.78.{id}.1"), format!("10.78.{id}.2"));
        let ip = |args: &[&str]| {
            let out = std::process::Command::new("ip")
                .args(args)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "ip {args:?}: {} (needs root and iproute2)",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        ip(&["netns", "add", &ns.name]);
        ip(&[
            "link", "add", &root_if, "type", "veth", "peer", "name", &ns_if,
        ]);
        ip(&["link", "set", &ns_if, "netns", &ns.name]);
        ip(&["addr", "add", &format!("{root_ip}/24"), "dev", &root_if]);
        ip(&["link", "set", &root_if, "up"]);
        let inside = |args: &[&str]| {
            let mut all = vec!["netns", "exec", ns.name.as_str(), "ip"];
            all.extend_from_slice(args);
            ip(&all);
        };
        inside(&["addr", "add", &format!("{ns_ip}/24"), "dev", &ns_if]);
        inside(&["link", "set", &ns_if, "up"]);
        inside(&["link", "set", "lo", "up"]);
        (ns, root_ip, ns_ip)
    }
}

impl Drop for NetNs {
    fn drop(&mut self) {
        // (Deleting the namespace deletes its end of the veth, and with it the pair.)
        let _ = std::process::Command::new("ip")
            .args(["netns", "del", &self.name])
            .output();
    }
}

#[test]
#[ignore = "needs the Zenoh tunnel (scripts/fleet.sh install-tunnel) and root for ip netns, then --ignored"]
fn actors_in_their_own_network_namespace_reach_the_learner_over_a_veth() {
    tunnel_installed();
    let dir = WorkDir::new("multihost-netns");
    let (ns, root_ip, _) = NetNs::new();
    let endpoint = format!("tcp/{root_ip}:{}", free_port());
    let (learner, site) = learner_and_site(&dir, "mhns", "100", "5", &endpoint);
    // The whole actor site runs inside the namespace: its tunnel connects over the veth.
    let bin_dir = support::bin("learner").parent().unwrap().to_path_buf();
    let join = std::process::Command::new("ip")
        .args(["netns", "exec", &ns.name])
        .arg(repo().join("scripts/fleet.sh"))
        .args([
            "join",
            &site.name,
            "--connect",
            &endpoint,
            "--domain",
            "cross",
        ])
        .args(["--actors", "2", "--first-id", "0"])
        .env("MDNP_BIN", bin_dir)
        .env("MDNP_RUNS", &site.runs)
        .output()
        .unwrap();
    ok(&join);
    ok(&learner.run("wait", &["--timeout", &SECS.to_string()]));
    ok(&site.run("wait", &["--timeout", "60"]));
    let s = summary(&learner.dir());
    assert_eq!(s["episodes"], 100);
    assert_eq!(s["sequence_gaps"], 0);
    let by_actor = check_each_episode_once(&episodes(&learner.dir().join("episodes.csv")), &[]);
    assert_eq!(by_actor.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
    ok(&site.run("down", &[]));
    ok(&learner.run("down", &[]));
    drop(ns);
}

#[test]
#[ignore = "needs the Zenoh tunnel: scripts/fleet.sh install-tunnel, then --ignored"]
fn joining_a_cap_learner_without_a_prior_is_refused_and_leaves_nothing_running() {
    tunnel_installed();
    let dir = WorkDir::new("multihost-noprior");
    let prior = support::tiny_prior(&dir);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let learner = Fleet::up(
        &dir,
        "mhnp",
        &[
            "--domain",
            "cross",
            "--method",
            "cap",
            "--prior",
            &prior,
            "--actors",
            "0",
            "--episodes",
            "1000",
            "--listen",
            &endpoint,
        ],
    );
    let site = site_b(&learner);
    let err = support::fails(&join(&site, &endpoint, "1"));
    assert!(err.contains("--prior"), "{err}");
    let status = String::from_utf8(site.run("status", &[]).stdout).unwrap();
    assert!(!status.contains(" alive"), "{status}");
}
