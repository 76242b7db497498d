//! Real shared-memory tests of `common::ipc` (each test uses its own fleet).
//! Ports are not `Send`: every thread opens its own node and ports.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use common::ipc::*;
use iceoryx2::node::{Node, NodeState};
use iceoryx2::prelude::CallbackProgression;

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A fleet name unique to this process and call; its resources are purged when dropped.
struct TestFleet(String);

impl TestFleet {
    fn new(tag: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let name = format!("t{}-{}-{}", std::process::id(), n, tag);
        assert!(name.len() <= MAX_FLEET_NAME, "{name}");
        Self(name)
    }
}

impl std::ops::Deref for TestFleet {
    type Target = str;
    fn deref(&self) -> &str {
        &self.0
    }
}

impl Drop for TestFleet {
    fn drop(&mut self) {
        let _ = purge_fleet(&self.0);
    }
}

fn transition(i: u64) -> Transition {
    Transition {
        state: [i as f32, 1.0],
        action: [0.5, -0.5],
        reward: -(i as f32),
        next_state: [i as f32 + 1.0, 1.0],
        terminated: 0,
        truncated: 0,
        explored: (i % 2) as u8,
        safety: 0,
        policy_updates: i as u32,
    }
}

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
fn header_mismatch_is_named() {
    MsgHeader::current().check("x").unwrap();
    let mut h = MsgHeader::current();
    h.schema = SCHEMA_VERSION + 1;
    let err = h.check("experience").unwrap_err().to_string();
    let expected = format!(
        "peer speaks schema {}, this build speaks {SCHEMA_VERSION}: rebuild all components from the same commit",
        SCHEMA_VERSION + 1
    );
    assert!(err.contains(&expected), "{err}");
    let mut h = MsgHeader::current();
    h.state_dim = 3;
    let err = h.check("policy").unwrap_err().to_string();
    assert!(
        err.contains("state_dim 3") && err.contains("policy"),
        "{err}"
    );
}

#[test]
fn received_message_with_other_schema_is_refused() {
    let fleet = TestFleet::new("schema");
    let node = open_node(&fleet, 2, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&node, &fleet).unwrap();
    // a "peer built from another commit": raw iceoryx2 publisher on the same service
    let service = experience_service(&node, &fleet).unwrap();
    let raw = service.publisher_builder().create().unwrap();
    let mut sample = raw.loan_uninit().unwrap();
    // SAFETY: all-zero is a valid Experience
    let msg = unsafe {
        std::ptr::write_bytes(sample.payload_mut().as_mut_ptr(), 0, 1);
        sample.payload_mut().assume_init_mut()
    };
    msg.header = MsgHeader::current();
    msg.header.schema = SCHEMA_VERSION + 1;
    msg.actor = 7;
    let sample = unsafe { sample.assume_init() };
    assert_eq!(sample.send().unwrap(), 1);
    let err = match sub.receive() {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a message of another schema was accepted"),
    };
    assert!(
        err.contains(&format!("peer speaks schema {}", SCHEMA_VERSION + 1))
            && err.contains("actor 7"),
        "{err}"
    );

    // and a wrong action dimension on control
    let control = control_service(&node, &fleet).unwrap();
    let mut csub = ControlSubscriber::new(&node, &fleet).unwrap();
    let cpub = control.publisher_builder().create().unwrap();
    let mut c = Control {
        header: MsgHeader::current(),
        stop: 1,
        _pad: 0,
    };
    c.header.action_dim = 3;
    cpub.send_copy(c).unwrap();
    let err = csub.stop_requested().unwrap_err().to_string();
    assert!(err.contains("action_dim 3"), "{err}");
}

#[test]
fn prior_round_trip_between_threads() {
    let fleet = TestFleet::new("prior");
    const ROUNDS_1: usize = 2000;
    const ROUNDS_256: usize = 200;
    const WARMUP: usize = 100;
    let total = WARMUP + ROUNDS_1 + ROUNDS_256 + 2;
    let (ready_tx, ready_rx) = mpsc::channel();
    let server_fleet = fleet.0.clone();
    let server = thread::spawn(move || -> anyhow::Result<usize> {
        let node = open_node(&server_fleet, 2, "prior")?;
        let mut server = PriorServer::new(&node, &server_fleet, 77)?;
        let waker = Waker::new(DEFAULT_SPIN)?;
        ready_tx.send(()).unwrap();
        let mut served = 0;
        while served < total {
            if server.drain()? == 0 {
                match waker.wait(&[server.listener()], Duration::from_secs(5))? {
                    Wake::Timeout => anyhow::bail!("server: no request for 5 s"),
                    Wake::Terminate => anyhow::bail!("server: terminated"),
                    Wake::Notified(_) => continue,
                }
            }
            // "model": action = -state + seed
            served += server.respond_all(&node, |_, req, out| {
                for (k, a) in out.iter_mut().enumerate() {
                    let s = req.states[k];
                    *a = [(-s[0]) as f32 + req.seeds[k] as f32, (-s[1]) as f32];
                }
            })?;
        }
        Ok(served)
    });
    ready_rx.recv().unwrap();

    let node = open_node(&fleet, 2, "actor-0").unwrap();
    let mut client = PriorClient::new(&node, &fleet, 0).unwrap();
    let timeout = Duration::from_secs(2);
    let mut round = |n: usize, i: usize| {
        let states: Vec<[f64; 2]> = (0..n).map(|k| [k as f64 * 0.01, i as f64]).collect();
        let seeds: Vec<u64> = (0..n as u64).map(|k| k + i as u64).collect();
        let actions = client
            .request(&states, &seeds, timeout)
            .unwrap()
            .expect("prior timed out");
        assert_eq!(actions.len(), n);
        for k in 0..n {
            assert_eq!(
                actions[k],
                [
                    (-states[k][0]) as f32 + seeds[k] as f32,
                    (-states[k][1]) as f32
                ]
            );
        }
    };
    for i in 0..WARMUP {
        round(1, i);
    }
    let t = Instant::now();
    for i in 0..ROUNDS_1 {
        round(1, i);
    }
    let rt1 = t.elapsed() / ROUNDS_1 as u32;
    let t = Instant::now();
    for i in 0..ROUNDS_256 {
        round(256, i);
    }
    let rt256 = t.elapsed() / ROUNDS_256 as u32;
    // the server's model is for domain fingerprint 77: a client of another domain refuses it
    client.expect_domain(78);
    let e = format!(
        "{:#}",
        client
            .request(&[[0.0, 0.0]], &[1], timeout)
            .expect_err("an answer from another domain's model must be refused")
    );
    assert!(e.contains("another domain"), "{e}");
    client.expect_domain(77);
    assert!(client
        .request(&[[0.0, 0.0]], &[1], timeout)
        .unwrap()
        .is_some());
    println!(
        "PriorClient round trip (two threads, events + {:?} spin): {:.1} us for 1 state, {:.1} us for 256 states",
        DEFAULT_SPIN,
        rt1.as_secs_f64() * 1e6,
        rt256.as_secs_f64() * 1e6
    );
    assert_eq!(server.join().unwrap().unwrap(), total);
}

#[test]
fn prior_request_without_server_or_answer_returns_none() {
    let fleet = TestFleet::new("noprior");
    let node = open_node(&fleet, 1, "actor-0").unwrap();
    let mut client = PriorClient::new(&node, &fleet, 0).unwrap();
    let t = Instant::now();
    assert!(client
        .request(&[[0.0, 0.0]], &[1], Duration::from_secs(5))
        .unwrap()
        .is_none());
    assert!(
        t.elapsed() < Duration::from_secs(1),
        "no server: must not wait"
    );

    // a server that never answers: the client times out
    let prior_node = open_node(&fleet, 1, "prior").unwrap();
    let mut server = PriorServer::new(&prior_node, &fleet, 0).unwrap();
    let t = Instant::now();
    let r = client
        .request(&[[0.0, 0.0]], &[1], Duration::from_millis(100))
        .unwrap();
    assert!(r.is_none());
    let e = t.elapsed();
    assert!(
        e >= Duration::from_millis(100) && e < Duration::from_secs(2),
        "{e:?}"
    );
    // a stuck prior: many timed-out requests pile up on its side, the client keeps working
    for _ in 0..20 {
        assert!(client
            .request(&[[0.0, 0.0]], &[1], Duration::from_millis(2))
            .unwrap()
            .is_none());
    }
    let held = server.drain().unwrap();
    assert!(held >= 1, "{held}");
    // answering requests whose client gave up is harmless
    server.respond_all(&prior_node, |_, _, _| {}).unwrap();
    assert_eq!(server.drain().unwrap(), 0);

    assert!(client.request(&[], &[], Duration::ZERO).is_err());
    let too_many = vec![[0.0f64; 2]; MAX_PRIOR_BATCH + 1];
    assert!(client
        .request(&too_many, &vec![0; MAX_PRIOR_BATCH + 1], Duration::ZERO)
        .is_err());
}

#[test]
fn experience_is_lossless_and_ordered_with_a_slow_subscriber() {
    let fleet = TestFleet::new("exp");
    const MESSAGES: u64 = 3000;
    let (ready_tx, ready_rx) = mpsc::channel();
    let sub_fleet = fleet.0.clone();
    let learner = thread::spawn(move || -> anyhow::Result<(u64, SeqTracker)> {
        let node = open_node(&sub_fleet, 2, "learner")?;
        let mut sub = ExperienceSubscriber::new(&node, &sub_fleet)?;
        let waker = Waker::new(Duration::ZERO)?;
        ready_tx.send(()).unwrap();
        let mut tracker = SeqTracker::new();
        let mut transitions = 0u64;
        let mut episodes = 0u64;
        while tracker.received < MESSAGES + 1 {
            let mut got = 0;
            while let Some(msg) = sub.receive()? {
                got += 1;
                assert_eq!(msg.actor, 3);
                assert_eq!(
                    tracker.observe(msg.actor, msg.incarnation, msg.seq),
                    SeqStatus::InOrder
                );
                for t in msg.transitions() {
                    assert_eq!(*t, transition(transitions));
                    transitions += 1;
                }
                if let Some(ep) = msg.episode() {
                    assert_eq!(ep.episode, 0);
                    episodes += 1;
                }
                // slow consumer: ~20 us of work per message
                let t = Instant::now();
                while t.elapsed() < Duration::from_micros(20) {
                    std::hint::spin_loop();
                }
            }
            if got == 0 && waker.wait(&[sub.listener()], Duration::from_secs(10))? == Wake::Timeout
            {
                anyhow::bail!("learner: no experience for 10 s");
            }
        }
        assert_eq!(episodes, 1);
        Ok((transitions, tracker))
    });
    ready_rx.recv().unwrap();

    let node = open_node(&fleet, 2, "actor-3").unwrap();
    let mut publ = ExperiencePublisher::new(&node, &fleet, 3, 11, Duration::from_secs(10)).unwrap();
    let mut next = 0u64;
    let t = Instant::now();
    for m in 0..MESSAGES {
        let n = 1 + (m % MAX_TRANSITIONS_PER_MSG as u64);
        let batch: Vec<Transition> = (next..next + n).map(transition).collect();
        next += n;
        assert_eq!(
            publ.send_transitions(&batch, Progress::default()).unwrap(),
            Delivery::Delivered
        );
    }
    let ep = Episode {
        episode: 0,
        ret: -1.5,
        length: 200,
        ..Default::default()
    };
    assert_eq!(
        publ.send_episode(&ep, Progress::default()).unwrap(),
        Delivery::Delivered
    );
    let sent_in = t.elapsed();
    assert_eq!(publ.next_seq(), MESSAGES + 1);
    let (transitions, tracker) = learner.join().unwrap().unwrap();
    assert_eq!(transitions, next);
    assert_eq!(tracker.gaps, 0);
    assert_eq!(tracker.duplicates, 0);
    // the subscriber needs >= 3000 * 20 us = 60 ms; the publisher was held back by it
    assert!(sent_in >= Duration::from_millis(50), "{sent_in:?}");
    println!("experience: {MESSAGES} messages in {sent_in:?} against a 20 us/message subscriber");
    let too_many = vec![transition(0); MAX_TRANSITIONS_PER_MSG + 1];
    assert!(publ
        .send_transitions(&too_many, Progress::default())
        .is_err());
}

#[test]
fn seq_tracker_counts_gaps_and_drops_duplicates() {
    let mut t = SeqTracker::new();
    assert_eq!(t.observe(1, 7, 0), SeqStatus::InOrder);
    assert_eq!(t.observe(1, 7, 1), SeqStatus::InOrder);
    assert_eq!(t.observe(1, 7, 4), SeqStatus::Gap(2));
    assert_eq!(t.observe(1, 7, 4), SeqStatus::Duplicate);
    assert_eq!(t.observe(2, 1, 3), SeqStatus::Gap(3)); // a fresh learner expects 0
    assert_eq!(t.observe(1, 8, 0), SeqStatus::InOrder); // restarted actor
    assert_eq!((t.gaps, t.duplicates, t.received), (5, 1, 6));
    let mut r = SeqTracker::resumed();
    assert_eq!(r.observe(1, 7, 500), SeqStatus::InOrder);
    assert_eq!(r.observe(1, 7, 502), SeqStatus::Gap(1));
    assert_eq!(r.observe(1, 8, 2), SeqStatus::Gap(2));
}

#[test]
fn experience_without_learner_is_reported_not_lost() {
    let fleet = TestFleet::new("nolearner");
    let node = open_node(&fleet, 1, "actor-0").unwrap();
    let mut publ = ExperiencePublisher::new(&node, &fleet, 0, 1, Duration::from_secs(1)).unwrap();
    assert_eq!(
        publ.send_transitions(&[transition(0)], Progress::default())
            .unwrap(),
        Delivery::NoSubscriber
    );
    assert_eq!(
        publ.next_seq(),
        0,
        "an undelivered message must not use a sequence number"
    );
}

#[test]
fn policy_history_reaches_a_late_subscriber() {
    let fleet = TestFleet::new("policy");
    let lnode = open_node(&fleet, 2, "learner").unwrap();
    let params: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5).collect();
    let mut publ = PolicyPublisher::new(&lnode, &fleet, params.len()).unwrap();
    for v in 1..=3u64 {
        let mut p = params.clone();
        p[0] = v as f32;
        let h = PolicyHeader {
            version: v,
            eps: 0.6,
            arch_hash: 42,
            ..Default::default()
        };
        publ.publish(h, &p).unwrap();
    }
    // an actor joins after three publications
    let anode = open_node(&fleet, 2, "actor-0").unwrap();
    let mut sub = PolicySubscriber::new(&anode, &fleet).unwrap();
    let waker = Waker::new(Duration::ZERO).unwrap();
    publ.maintain().unwrap(); // the learner loop does this every iteration
    assert!(matches!(
        waker
            .wait(&[sub.listener()], Duration::from_secs(2))
            .unwrap(),
        Wake::Notified(_)
    ));
    let got = sub
        .latest()
        .unwrap()
        .expect("late subscriber got no policy");
    assert_eq!(got.header().version, 3);
    assert_eq!(got.header().param_count, 1000);
    assert_eq!(got.header().arch_hash, 42);
    assert_eq!(got.params()[0], 3.0);
    assert_eq!(&got.params()[1..], &params[1..]);
    drop(got);
    assert!(sub.latest().unwrap().is_none());

    // two more publications: only the newest is returned
    for v in 4..=5u64 {
        publ.publish(
            PolicyHeader {
                version: v,
                ..Default::default()
            },
            &params,
        )
        .unwrap();
    }
    assert_eq!(sub.latest().unwrap().unwrap().header().version, 5);
    assert!(publ
        .publish(PolicyHeader::default(), &params[..10])
        .is_err());
}

#[test]
fn credit_reaches_a_late_actor_and_only_its_own_incarnation_counts() {
    let fleet = TestFleet::new("credit");
    let lnode = open_node(&fleet, 2, "learner").unwrap();
    let mut publ = CreditPublisher::new(&lnode, &fleet).unwrap();
    let line = |actor, incarnation, granted_steps| Credit {
        actor,
        incarnation,
        granted_steps,
        episodes_begun_elsewhere: 3,
    };
    publ.publish(1, 10, &[line(0, 5, 64), line(1, 9, 32)])
        .unwrap();
    let anode = open_node(&fleet, 2, "actor-1").unwrap();
    let mut mine = CreditSubscriber::new(&anode, &fleet, 1, 9).unwrap();
    let mut other_incarnation = CreditSubscriber::new(&anode, &fleet, 1, 8).unwrap();
    publ.maintain().unwrap();
    assert_eq!(mine.refresh().unwrap(), Some(line(1, 9, 32)));
    assert_eq!(other_incarnation.refresh().unwrap(), None);
    // Newer tables replace older ones; one without this actor (a new learner) clears it.
    publ.publish(1, 11, &[line(1, 9, 40)]).unwrap();
    publ.publish(1, 12, &[line(1, 9, 48)]).unwrap();
    assert_eq!(mine.refresh().unwrap().unwrap().granted_steps, 48);
    assert_eq!(mine.refresh().unwrap().unwrap().granted_steps, 48);
    publ.publish(2, 0, &[]).unwrap();
    assert_eq!(mine.refresh().unwrap(), None);
}

#[test]
fn control_stop_reaches_late_subscriber() {
    let fleet = TestFleet::new("control");
    let lnode = open_node(&fleet, 1, "learner").unwrap();
    let mut cpub = ControlPublisher::new(&lnode, &fleet).unwrap();
    let pnode = open_node(&fleet, 1, "prior").unwrap();
    let mut early = ControlSubscriber::new(&pnode, &fleet).unwrap();
    assert!(!early.stop_requested().unwrap());
    cpub.send(true).unwrap();
    let waker = Waker::new(Duration::ZERO).unwrap();
    assert!(matches!(
        waker
            .wait(&[early.listener()], Duration::from_secs(2))
            .unwrap(),
        Wake::Notified(_)
    ));
    assert!(early.stop_requested().unwrap());
    let mut late = ControlSubscriber::new(&pnode, &fleet).unwrap();
    cpub.maintain().unwrap();
    assert!(late.stop_requested().unwrap());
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
    assert_eq!(
        pub_a
            .send_transitions(&[transition(5)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    assert!(sub_b.receive().unwrap().is_none());
    let got = sub_a.receive().unwrap().unwrap();
    assert_eq!(got.transitions()[0], transition(5));
    drop(got);
    // and b's publisher reaches only b
    let mut pub_b = ExperiencePublisher::new(&nb, &b, 2, 1, Duration::from_secs(1)).unwrap();
    assert_eq!(
        pub_b
            .send_transitions(&[transition(6)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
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
        let node = open_node(&fleet, 1, "learner").unwrap();
        let _sub = ExperienceSubscriber::new(&node, &fleet).unwrap();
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
    let node = open_node(&fleet, 1, "learner").unwrap();
    let _sub = ExperienceSubscriber::new(&node, &fleet).unwrap();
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
    let node = open_node(&fleet, 64, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&node, &fleet).unwrap();
    let mut publ = ExperiencePublisher::new(&node, &fleet, 63, 1, Duration::from_secs(1)).unwrap();
    let _srv = PriorServer::new(&node, &fleet, 0).unwrap();
    let _cli = PriorClient::new(&node, &fleet, 63).unwrap();
    let _pol = PolicyPublisher::new(&node, &fleet, 10).unwrap();
    let _psub = PolicySubscriber::new(&node, &fleet).unwrap();
    assert_eq!(
        publ.send_transitions(&[transition(1)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    let waker = Waker::new(Duration::ZERO).unwrap();
    assert!(matches!(
        waker
            .wait(&[sub.listener()], Duration::from_secs(1))
            .unwrap(),
        Wake::Notified(_)
    ));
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

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    // tolerant: tests running in parallel create and remove entries meanwhile
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        }
        out.push(p);
    }
    out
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

fn wait_for_line(lines: &mut impl Iterator<Item = std::io::Result<String>>, what: &str) {
    loop {
        let line = lines.next().expect("child exited early").unwrap();
        if line.trim_end() == what {
            return;
        }
    }
}

#[test]
fn sigkilled_learner_is_cleaned_up_and_backpressure_is_bounded() {
    let fleet = TestFleet::new("kill9");
    let (mut child, mut lines) = spawn_peer("dead-learner", &fleet);
    wait_for_line(&mut lines, "READY");
    let node = open_node(&fleet, 1, "actor-0").unwrap();
    let timeout = Duration::from_millis(300);
    let mut publ = ExperiencePublisher::new(&node, &fleet, 0, 1, timeout).unwrap();
    assert_eq!(
        publ.send_transitions(&[transition(0)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    wait_for_line(&mut lines, "GOT1");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    // the dead learner still looks subscribed and connected: fill its queue
    for i in 1..=EXPERIENCE_BUFFER as u64 {
        assert_eq!(
            publ.send_transitions(&[transition(i)], Progress::default())
                .unwrap(),
            Delivery::Delivered
        );
    }
    assert_eq!(
        count_dead(&fleet),
        1,
        "the killed child should be listed as a dead node"
    );
    // the next send blocks on the full queue, but only for the timeout, then cleans up
    let t = Instant::now();
    assert_eq!(
        publ.send_transitions(&[transition(99)], Progress::default())
            .unwrap(),
        Delivery::TimedOut
    );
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
    assert_eq!(
        publ.send_transitions(&[transition(99)], Progress::default())
            .unwrap(),
        Delivery::NoSubscriber
    );
    assert!(t.elapsed() < timeout);
    // a restarted learner works without manual cleaning
    let lnode = open_node(&fleet, 1, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&lnode, &fleet).unwrap();
    assert_eq!(
        publ.send_transitions(&[transition(100)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    let msg = sub.receive().unwrap().unwrap();
    assert_eq!(msg.seq, delivered);
    drop(msg);
    assert_eq!(cleanup_stale(&fleet, 1).unwrap().alive, 2);
}

/// A subscriber that has not connected yet (it connects at its first receive) while the queue
/// fills: the publisher must wait for it, not drop (iceoryx2 itself drops in that case).
#[test]
fn experience_waits_for_a_subscriber_that_has_not_connected_yet() {
    let fleet = TestFleet::new("lazy");
    let lnode = open_node(&fleet, 1, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&lnode, &fleet).unwrap();
    let anode = open_node(&fleet, 1, "actor-0").unwrap();
    let timeout = Duration::from_millis(200);
    let mut publ = ExperiencePublisher::new(&anode, &fleet, 0, 1, timeout).unwrap();
    for i in 0..EXPERIENCE_BUFFER as u64 {
        assert_eq!(
            publ.send_transitions(&[transition(i)], Progress::default())
                .unwrap(),
            Delivery::Delivered
        );
    }
    // same thread: nobody can consume, so this must time out (not report NoSubscriber)
    assert_eq!(
        publ.send_transitions(&[transition(99)], Progress::default())
            .unwrap(),
        Delivery::TimedOut
    );
    let mut n = 0;
    sub.drain(|m| {
        assert_eq!(m.seq, n);
        n += 1;
    })
    .unwrap();
    assert_eq!(n, EXPERIENCE_BUFFER as u64);
    assert_eq!(
        publ.send_transitions(&[transition(99)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    assert_eq!(sub.receive().unwrap().unwrap().seq, n);
}

/// The peer process (common/src/bin/ipc_test_peer.rs) in `role` on `fleet`, with its stdout
/// lines.
fn spawn_peer(
    role: &str,
    fleet: &str,
) -> (
    std::process::Child,
    impl Iterator<Item = std::io::Result<String>>,
) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_ipc_test_peer"))
        .args([role, fleet])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lines = BufReader::new(child.stdout.take().unwrap()).lines();
    (child, lines)
}

#[test]
fn prior_round_trip_across_processes() {
    let fleet = TestFleet::new("xproc");
    let (mut child, mut lines) = spawn_peer("prior-server", &fleet);
    wait_for_line(&mut lines, "READY");
    let node = open_node(&fleet, 2, "actor-1").unwrap();
    let mut client = PriorClient::new(&node, &fleet, 1).unwrap();
    let mut control = ControlPublisher::new(&node, &fleet).unwrap();
    let timeout = Duration::from_secs(2);
    let mut measure = |n: usize, rounds: usize| -> Duration {
        let states: Vec<[f64; 2]> = (0..n).map(|k| [0.0, k as f64]).collect();
        let seeds: Vec<u64> = (0..n as u64).map(|k| 7 * k).collect();
        for _ in 0..50 {
            client.request(&states, &seeds, timeout).unwrap().unwrap();
        }
        let t = Instant::now();
        for _ in 0..rounds {
            let a = client
                .request(&states, &seeds, timeout)
                .unwrap()
                .expect("prior timed out");
            assert_eq!(a[n - 1], [(n - 1) as f32, (7 * (n - 1)) as f32]);
        }
        t.elapsed() / rounds as u32
    };
    let one = measure(1, 2000);
    let batch = measure(MAX_PRIOR_BATCH, 500);
    println!(
        "PriorClient round trip across processes: {:.1} us for 1 state, {:.1} us for {} states",
        one.as_secs_f64() * 1e6,
        batch.as_secs_f64() * 1e6,
        MAX_PRIOR_BATCH
    );
    control.send(true).unwrap();
    wait_for_line(&mut lines, "STOPPED");
    assert!(child.wait().unwrap().success());
}

#[test]
fn sigterm_ends_a_waiting_loop() {
    let fleet = TestFleet::new("term");
    let (mut child, mut lines) = spawn_peer("sigterm", &fleet);
    wait_for_line(&mut lines, "READY");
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

fn count_dead(fleet: &str) -> usize {
    let mut dead = 0;
    Node::<Ipc>::list(&fleet_config(fleet, 1).unwrap(), |s| {
        if matches!(s, NodeState::Dead(_)) {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    dead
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
fn acked_sequences_are_taken_in_order_and_count_what_can_never_come() {
    let mut t = SeqTracker::new();
    assert_eq!(t.observe_acked(1, 7, 0, 0), SeqStatus::InOrder);
    assert_eq!(t.observe_acked(1, 7, 2, 1), SeqStatus::Early); // seq 1 lost on the way
    assert_eq!(t.observe_acked(1, 7, 0, 0), SeqStatus::Duplicate);
    assert_eq!(t.expected(1), Some((7, 1)));
    assert_eq!(t.observe_acked(1, 7, 1, 1), SeqStatus::InOrder); // resent
    assert_eq!(t.observe_acked(1, 7, 2, 1), SeqStatus::InOrder);
    assert_eq!(t.gaps, 0);
    // an earlier learner acknowledged up to 10: 3..10 can never come, counted once
    assert_eq!(t.observe_acked(1, 7, 10, 10), SeqStatus::Gap(7));
    assert_eq!(t.observe_acked(1, 7, 11, 10), SeqStatus::InOrder);
    assert_eq!(t.gaps, 7);
    // a restarted actor starts again at 0
    assert_eq!(t.observe_acked(1, 9, 0, 0), SeqStatus::InOrder);
    // a resumed learner takes a known actor from its resend point
    let mut r = SeqTracker::resumed();
    assert_eq!(r.observe_acked(2, 3, 41, 40), SeqStatus::Early);
    assert_eq!(r.observe_acked(2, 3, 40, 40), SeqStatus::InOrder);
    assert_eq!(r.gaps, 0);
    assert_eq!(t.duplicates, 1);
}

/// Receives every pending experience message into `(seq, resend_from)` pairs.
fn drain_seqs(sub: &mut ExperienceSubscriber) -> Vec<(u64, u64, u32)> {
    let mut got = Vec::new();
    sub.drain(|m| got.push((m.seq, m.resend_from, m.flags)))
        .unwrap();
    got
}

#[test]
fn acked_delivery_holds_a_window_and_resends_what_was_lost() {
    let fleet = TestFleet::new("acked");
    let lnode = open_node(&fleet, 1, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&lnode, &fleet).unwrap();
    let mut acks = AckPublisher::new(&lnode, &fleet).unwrap();
    let anode = open_node(&fleet, 1, "actor-0").unwrap();
    let mut publ = ExperiencePublisher::new(&anode, &fleet, 0, 5, Duration::from_secs(1)).unwrap();
    let resend_after = Duration::from_millis(30);
    publ.enable_acks(&anode, &fleet, 3, resend_after).unwrap();

    for i in 0..3 {
        assert_eq!(
            publ.send_transitions(&[transition(i)], Progress::default())
                .unwrap(),
            Delivery::Delivered
        );
    }
    assert_eq!(
        publ.send_transitions(&[transition(3)], Progress::default())
            .unwrap(),
        Delivery::WindowFull,
        "a fourth message exceeds the window of 3"
    );
    assert_eq!(
        publ.next_seq(),
        3,
        "a refused message must not use a sequence number"
    );
    assert_eq!(
        drain_seqs(&mut sub),
        vec![(0, 0, FLAG_ACKED), (1, 0, FLAG_ACKED), (2, 0, FLAG_ACKED)]
    );

    // The learner takes 0, "loses" 1 (as a tunnel would), sees 2 early, and acks 1.
    let mut tracker = SeqTracker::new();
    assert_eq!(tracker.observe_acked(0, 5, 0, 0), SeqStatus::InOrder);
    assert_eq!(tracker.observe_acked(0, 5, 2, 0), SeqStatus::Early);
    acks.send(&[(0, 5, tracker.expected(0).unwrap().1)])
        .unwrap();
    publ.service_acks().unwrap();
    assert_eq!(publ.unacked(), 2, "the ack covers seq 0 only");
    assert_eq!(
        publ.send_transitions(&[transition(3)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    assert_eq!(drain_seqs(&mut sub), vec![(3, 1, FLAG_ACKED)]);
    assert_eq!(tracker.observe_acked(0, 5, 3, 1), SeqStatus::Early);

    // No progress for `resend_after`: everything unacknowledged goes again, in order.
    let deadline = Instant::now() + Duration::from_secs(10);
    while publ.resent() == 0 {
        assert!(Instant::now() < deadline, "nothing was resent");
        publ.service_acks().unwrap();
        thread::yield_now();
    }
    assert_eq!(publ.resent(), 3);
    let resent = drain_seqs(&mut sub);
    assert_eq!(
        resent,
        vec![(1, 1, FLAG_ACKED), (2, 1, FLAG_ACKED), (3, 1, FLAG_ACKED)]
    );
    for (seq, from, _) in resent {
        assert_eq!(tracker.observe_acked(0, 5, seq, from), SeqStatus::InOrder);
    }
    assert_eq!(tracker.gaps, 0);
    acks.send(&[(0, 5, 4)]).unwrap();
    // acks of another actor or an earlier incarnation are ignored
    acks.send(&[(1, 5, 100), (0, 4, 100)]).unwrap();
    publ.service_acks().unwrap();
    assert_eq!(publ.unacked(), 0);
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
fn resends_after_a_stall_go_a_few_at_a_time_and_hold_new_messages_back() {
    let fleet = TestFleet::new("paced");
    let lnode = open_node(&fleet, 1, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&lnode, &fleet).unwrap();
    let mut acks = AckPublisher::new(&lnode, &fleet).unwrap();
    let anode = open_node(&fleet, 1, "actor-0").unwrap();
    let mut publ = ExperiencePublisher::new(&anode, &fleet, 0, 5, Duration::from_secs(1)).unwrap();
    publ.enable_acks(&anode, &fleet, 6, Duration::from_millis(30))
        .unwrap();
    for i in 0..6 {
        assert_eq!(
            publ.send_transitions(&[transition(i)], Progress::default())
                .unwrap(),
            Delivery::Delivered
        );
    }
    assert_eq!(drain_seqs(&mut sub).len(), 6); // all lost on the way, say
    let deadline = Instant::now() + Duration::from_secs(10);
    while publ.resent() == 0 {
        assert!(Instant::now() < deadline, "nothing was resent");
        publ.service_acks().unwrap();
        thread::yield_now();
    }
    let first: Vec<u64> = drain_seqs(&mut sub).iter().map(|m| m.0).collect();
    assert_eq!(first, vec![0, 1, 2, 3], "the first chunk only");
    assert_eq!(
        publ.send_transitions(&[transition(6)], Progress::default())
            .unwrap(),
        Delivery::WindowFull,
        "no new message while resends are pending"
    );
    // The learner takes the chunk and acks it: the rest follows at once, then new messages.
    acks.send(&[(0, 5, 4)]).unwrap();
    publ.service_acks().unwrap();
    let rest: Vec<u64> = drain_seqs(&mut sub).iter().map(|m| m.0).collect();
    assert_eq!(rest, vec![4, 5]);
    assert_eq!(publ.resent(), 6);
    acks.send(&[(0, 5, 6)]).unwrap();
    assert_eq!(
        publ.send_transitions(&[transition(6)], Progress::default())
            .unwrap(),
        Delivery::Delivered
    );
    assert_eq!(drain_seqs(&mut sub), vec![(6, 6, FLAG_ACKED)]);
}
