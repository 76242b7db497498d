//! Real shared-memory tests of `common::ipc` (each test uses its own fleet): Fleet isolation, names, sites, files and their cleanup; signals.
//! Ports are not `Send`: every thread opens its own node and ports.

mod support;

use common::ipc::*;
use iceoryx2::node::Node;
use iceoryx2::prelude::CallbackProgression;
use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use support::*;

#[test]
fn fleet_names_are_validated() {
    for bad in ["", "a.b", "a/b", "space here", "ü", &"x".repeat(33)] {
        let err = fleet_config(bad, 4).unwrap_err().to_string();
        assert!(err.contains("fleet name"), "{bad:?}: {err}");
    }
    for good in ["a", "fleet_1", "Fleet-2", &"x".repeat(32)] {
        fleet_config(good, 4).unwrap();
    }
    assert!(fleet_config("ok", MAX_ACTORS + 1).is_err());
    let p = FleetPaths::of("abc").unwrap();
    assert_eq!(p.prefix, "mdnp_abc.");
    assert_eq!(p.root.to_str().unwrap(), "/tmp/iceoryx2/mdnp/");
    let s = Services::new("abc").unwrap();
    for name in [
        s.prior(),
        s.prior_wake(),
        s.actor_wake(3),
        s.experience(),
        s.learner_wake(),
        s.policy(),
        s.control(),
        s.broadcast_wake(),
    ] {
        assert!(name.starts_with("abc/"), "{name}");
    }
}

#[test]
fn two_fleets_do_not_see_each_other() {
    let a = TestFleet::new("iso");
    let b = TestFleet::new("iso");
    let na = open_node(&a, 1, "x").unwrap();
    let nb = open_node(&b, 1, "x").unwrap();
    let mut sub_a = ExperienceSubscriber::new(&na, &a).unwrap();
    let mut sub_b = ExperienceSubscriber::new(&nb, &b).unwrap();
    let mut pub_a = ExperiencePublisher::new(&na, &a, 1, 1, Duration::from_secs(1)).unwrap();
    assert_eq!(send_one(&mut pub_a, 5), Delivery::Delivered);
    assert!(sub_b.receive().unwrap().is_none());
    let got = sub_a.receive().unwrap().unwrap();
    assert_eq!(got.transitions()[0], transition(5));
    drop(got);
    // and b's publisher reaches only b
    let mut pub_b = ExperiencePublisher::new(&nb, &b, 2, 1, Duration::from_secs(1)).unwrap();
    assert_eq!(send_one(&mut pub_b, 6), Delivery::Delivered);
    assert!(sub_a.receive().unwrap().is_none());
    assert_eq!(sub_b.receive().unwrap().unwrap().actor, 2);
    // the nodes are listed per fleet
    let mut count = 0;
    Node::<Ipc>::list(&fleet_config(&a, 1).unwrap(), |_| {
        count += 1;
        CallbackProgression::Continue
    })
    .unwrap();
    assert_eq!(count, 1);
}

#[test]
fn fleet_files_carry_its_prefix_and_purge_removes_only_them() {
    let fleet = TestFleet::new("files");
    let other = TestFleet::new("files");
    let paths = FleetPaths::of(&fleet).unwrap();
    let other_node = open_node(&other, 1, "bystander").unwrap();
    let _other_sub = ExperienceSubscriber::new(&other_node, &other).unwrap();
    let mine = |paths: &FleetPaths| -> Vec<String> {
        let mut v: Vec<String> = walk(&paths.root)
            .into_iter()
            .chain(walk(std::path::Path::new("/dev/shm")))
            .map(|p| p.to_string_lossy().into_owned())
            .filter(|p| p.contains(&paths.prefix))
            .collect();
        v.sort();
        v
    };
    let other_before = mine(&FleetPaths::of(&other).unwrap());
    {
        let (node, _sub) = learner_subscriber(&fleet, 1);
        let _pol = PolicyPublisher::new(&node, &fleet, 10).unwrap();
        let _srv = PriorServer::new(&node, &fleet, 0).unwrap();
        let _cli = PriorClient::new(&node, &fleet, 0).unwrap();
        let files = mine(&paths);
        assert!(
            files.iter().any(|f| f.starts_with("/dev/shm/")),
            "{files:?}"
        );
        assert!(files.iter().any(|f| f.ends_with(".event")), "{files:?}");
        // nothing of this fleet without its prefix: every file name containing the fleet
        // name starts with the prefix
        for f in walk(&paths.root)
            .into_iter()
            .chain(walk(std::path::Path::new("/dev/shm")))
        {
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            if name.contains(&fleet.0) {
                assert!(name.starts_with(&paths.prefix), "{name}");
            }
        }
        // simulate kill -9 of the whole fleet: forget the node without cleanup
        std::mem::forget((_sub, _pol, _srv, _cli, node));
    }
    assert!(purge_fleet(&fleet).unwrap() > 0);
    assert_eq!(mine(&paths), Vec::<String>::new());
    assert_eq!(
        mine(&FleetPaths::of(&other).unwrap()),
        other_before,
        "purge touched another fleet"
    );
    // and the purged fleet starts again from scratch
    let (_node, _sub) = learner_subscriber(&fleet, 1);
}

/// The longest fleet name must work end to end (event sockets live under the root path, and
/// unix socket paths are limited to 108 bytes).
#[test]
fn longest_fleet_name_works_end_to_end() {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let mut name = format!("L{}-{}-", std::process::id(), n);
    while name.len() < MAX_FLEET_NAME {
        name.push('x');
    }
    let fleet = TestFleet(name);
    let (node, mut sub) = learner_subscriber(&fleet, 64);
    let mut publ = ExperiencePublisher::new(&node, &fleet, 63, 1, Duration::from_secs(1)).unwrap();
    let _srv = PriorServer::new(&node, &fleet, 0).unwrap();
    let _cli = PriorClient::new(&node, &fleet, 63).unwrap();
    let _pol = PolicyPublisher::new(&node, &fleet, 10).unwrap();
    let _psub = PolicySubscriber::new(&node, &fleet).unwrap();
    assert_eq!(send_one(&mut publ, 1), Delivery::Delivered);
    let waker = Waker::new(Duration::ZERO).unwrap();
    assert!(notified(&waker, sub.listener(), Duration::from_secs(1)));
    assert!(sub.receive().unwrap().is_some());
    let prefix = FleetPaths::of(&fleet).unwrap().prefix;
    let mut longest = 0;
    for e in walk(&FleetPaths::of(&fleet).unwrap().root) {
        let name = e.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with(&prefix) && name.ends_with(".event") {
            longest = longest.max(e.to_string_lossy().len());
        }
    }
    println!("longest event socket path of a {MAX_FLEET_NAME}-char fleet: {longest} bytes");
    assert!(longest > 0 && longest < 108, "{longest}");
}

#[test]
fn sites_have_their_own_root_and_a_prefix_no_other_site_or_fleet_shares() {
    let default = FleetPaths::at("f1", None).unwrap();
    assert_eq!(default.prefix, "mdnp_f1.");
    assert_eq!(
        default.root,
        std::path::PathBuf::from("/tmp/iceoryx2/mdnp/")
    );
    let b = FleetPaths::at("f1", Some("b")).unwrap();
    assert_eq!(b.prefix, "mdnp-b_f1.");
    assert_eq!(b.root, std::path::PathBuf::from("/tmp/iceoryx2/mdnp-b/"));
    // purging one (site, fleet) removes `<prefix>*` in /dev/shm: no other pair may match it
    let pairs = [
        (None, "f1"),
        (None, "f1_b"),
        (Some("b"), "f1"),
        (Some("b"), "f1_x"),
        (Some("bb"), "f1"),
    ];
    for (i, (s1, f1)) in pairs.iter().enumerate() {
        for (j, (s2, f2)) in pairs.iter().enumerate() {
            let p1 = FleetPaths::at(f1, *s1).unwrap().prefix;
            let p2 = FleetPaths::at(f2, *s2).unwrap().prefix;
            assert_eq!(i == j, p2.starts_with(&p1), "{p1} vs {p2}");
        }
    }
    for bad in ["", "B", "a_b", "a-b", "123456789"] {
        let err = FleetPaths::at("f1", Some(bad)).unwrap_err().to_string();
        assert!(err.contains("site name"), "{bad:?}: {err}");
    }
    // the longest fleet name fits the default site; a long site name needs a shorter fleet
    FleetPaths::at(&"x".repeat(MAX_FLEET_NAME), None).unwrap();
    let err = FleetPaths::at(&"x".repeat(MAX_FLEET_NAME), Some("abcdefgh"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("shorten the fleet name by 13"), "{err}");
}

#[test]
fn tunnel_config_files_reproduce_the_fleet_config() {
    let fleet = TestFleet::new("tunnelcfg");
    let dir = std::env::temp_dir().join(format!("mdnp-tunnelcfg-{}", &*fleet));
    let endpoints = common::tunnel::ZenohEndpoints {
        listen: vec!["tcp/127.0.0.1:7447".into()],
        connect: vec![],
    };
    let files = common::tunnel::write_tunnel_files(&fleet, &dir, &endpoints).unwrap();
    use iceoryx2::prelude::SemanticString;
    let path = iceoryx2::prelude::FilePath::new(files.iceoryx2_config.to_str().unwrap().as_bytes())
        .unwrap();
    let read = iceoryx2::config::Config::from_file(&path).unwrap();
    assert_eq!(read, fleet_config(&fleet, 0).unwrap());
    let zenoh: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&files.zenoh_config).unwrap()).unwrap();
    assert_eq!(zenoh["listen"]["endpoints"][0], "tcp/127.0.0.1:7447");
    assert_eq!(zenoh["scouting"]["multicast"]["enabled"], false);
    let args = common::tunnel::tunnel_args(&fleet, &files, 100).unwrap();
    let allowed: Vec<&String> = args
        .iter()
        .zip(args.iter().skip(1))
        .filter(|(flag, _)| *flag == "--allow")
        .map(|(_, v)| v)
        .collect();
    assert_eq!(allowed.len(), 7);
    assert!(allowed
        .iter()
        .all(|s| s.starts_with(&format!("{}/", &*fleet))));
    assert!(
        !allowed.iter().any(|s| s.contains("prior")),
        "the prior stays on its site"
    );
    std::fs::remove_dir_all(&dir).unwrap();

    for (listen, connect, want) in [
        (vec![], vec![], "needs --listen or --connect"),
        (vec!["127.0.0.1:7447".to_string()], vec![], "no protocol"),
        (vec![], vec!["tcp/host".to_string()], "no port"),
        (vec![], vec!["tcp/host:99999".to_string()], "port"),
    ] {
        let err = common::tunnel::zenoh_config(&common::tunnel::ZenohEndpoints { listen, connect })
            .unwrap_err()
            .to_string();
        assert!(err.contains(want), "{err}");
    }
}

#[test]
fn sigkilled_learner_is_cleaned_up_and_backpressure_is_bounded() {
    let fleet = TestFleet::new("kill9");
    let (mut child, mut lines) = spawn_ready_peer("dead-learner", &fleet);
    let node = open_node(&fleet, 1, "actor-0").unwrap();
    let timeout = Duration::from_millis(300);
    let mut publ = ExperiencePublisher::new(&node, &fleet, 0, 1, timeout).unwrap();
    assert_eq!(send_one(&mut publ, 0), Delivery::Delivered);
    wait_for_line(&mut lines, "GOT1");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    // the dead learner still looks subscribed and connected: fill its queue
    for i in 1..=EXPERIENCE_BUFFER as u64 {
        assert_eq!(send_one(&mut publ, i), Delivery::Delivered);
    }
    assert_eq!(
        count_dead(&fleet),
        1,
        "the killed child should be listed as a dead node"
    );
    // the next send blocks on the full queue, but only for the timeout, then cleans up
    let t = Instant::now();
    assert_eq!(send_one(&mut publ, 99), Delivery::TimedOut);
    let e = t.elapsed();
    assert!(e >= timeout && e < timeout * 10, "{e:?}");
    assert_eq!(
        count_dead(&fleet),
        0,
        "the timed-out send cleans dead nodes"
    );
    let delivered = 1 + EXPERIENCE_BUFFER as u64;
    assert_eq!(publ.next_seq(), delivered);
    let t = Instant::now();
    assert_eq!(send_one(&mut publ, 99), Delivery::NoSubscriber);
    assert!(t.elapsed() < timeout);
    // a restarted learner works without manual cleaning
    let (_lnode, mut sub) = learner_subscriber(&fleet, 1);
    assert_eq!(send_one(&mut publ, 100), Delivery::Delivered);
    let msg = sub.receive().unwrap().unwrap();
    assert_eq!(msg.seq, delivered);
    drop(msg);
    assert_eq!(cleanup_stale(&fleet, 1).unwrap().alive, 2);
}

#[test]
fn sigterm_ends_a_waiting_loop() {
    let fleet = TestFleet::new("term");
    let (mut child, mut lines) = spawn_ready_peer("sigterm", &fleet);
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    wait_for_line(&mut lines, "TERMINATED");
    assert!(
        child.wait().unwrap().success(),
        "the child must exit cleanly"
    );
}

#[test]
fn waker_times_out_and_reports_notifications() {
    let fleet = TestFleet::new("waker");
    let node = open_node(&fleet, 1, "x").unwrap();
    let s = Services::new(&fleet).unwrap();
    let l1 = listener(&node, &s.learner_wake()).unwrap();
    let l2 = listener(&node, &s.prior_wake()).unwrap();
    let waker = Waker::new(DEFAULT_SPIN).unwrap();
    let t = Instant::now();
    assert_eq!(
        waker.wait(&[&l1, &l2], Duration::from_millis(50)).unwrap(),
        Wake::Timeout
    );
    assert!(t.elapsed() >= Duration::from_millis(50));
    let n2 = event_service(&node, &s.prior_wake())
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();
    n2.notify().unwrap();
    assert_eq!(
        waker.wait(&[&l1, &l2], Duration::from_secs(1)).unwrap(),
        Wake::Notified(0b10)
    );
    // consumed: the next wait times out again
    assert_eq!(
        waker.wait(&[&l1, &l2], Duration::from_millis(10)).unwrap(),
        Wake::Timeout
    );
}
