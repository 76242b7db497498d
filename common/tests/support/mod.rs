//! What the ipc test files share: a unique fleet per test (purged on drop), transitions, and
//! the peer process (common/src/bin/ipc_test_peer.rs).
#![allow(dead_code, unused_imports)]

use common::ipc::*;
use iceoryx2::node::{Node, NodeState};
use iceoryx2::prelude::CallbackProgression;
use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

pub static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A fleet name unique to this process and call; its resources are purged when dropped.
pub struct TestFleet(pub String);

impl TestFleet {
    pub fn new(tag: &str) -> Self {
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

pub fn transition(i: u64) -> Transition {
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

pub fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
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

pub fn wait_for_line(lines: &mut impl Iterator<Item = std::io::Result<String>>, what: &str) {
    loop {
        let line = lines.next().expect("child exited early").unwrap();
        if line.trim_end() == what {
            return;
        }
    }
}

/// The lines a peer process prints.
pub type PeerLines = std::io::Lines<BufReader<ChildStdout>>;

/// The peer process (common/src/bin/ipc_test_peer.rs) in `role` on `fleet`, with its stdout
/// lines.
pub fn spawn_peer(role: &str, fleet: &str) -> (Child, PeerLines) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_ipc_test_peer"))
        .args([role, fleet])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lines = BufReader::new(child.stdout.take().unwrap()).lines();
    (child, lines)
}

/// The peer process in `role` on `fleet` once it printed READY.
pub fn spawn_ready_peer(role: &str, fleet: &str) -> (Child, PeerLines) {
    let (child, mut lines) = spawn_peer(role, fleet);
    wait_for_line(&mut lines, "READY");
    (child, lines)
}

/// The learner's node on `fleet` (sized for `actors`) and its experience subscriber.
pub fn learner_subscriber(fleet: &str, actors: usize) -> (Node<Ipc>, ExperienceSubscriber) {
    let node = open_node(fleet, actors, "learner").unwrap();
    let sub = ExperienceSubscriber::new(&node, fleet).unwrap();
    (node, sub)
}

/// The learner epoch [`acked_link`]'s actor expects (acks of another epoch come from a
/// restarted learner).
pub const LEARNER_EPOCH: u32 = 11;

/// The learner (subscriber and ack publisher) and actor 0 (a publisher of 5 slots that holds a
/// window of `window` unacknowledged messages and resends after `resend_after`) on `fleet`;
/// the two nodes come first (keep them alive).
pub fn acked_link(
    fleet: &str,
    window: usize,
    resend_after: Duration,
) -> (
    [Node<Ipc>; 2],
    ExperienceSubscriber,
    AckPublisher,
    ExperiencePublisher,
) {
    let (lnode, sub) = learner_subscriber(fleet, 1);
    let acks = AckPublisher::new(&lnode, fleet).unwrap();
    let anode = open_node(fleet, 1, "actor-0").unwrap();
    let mut publ = ExperiencePublisher::new(&anode, fleet, 0, 5, Duration::from_secs(1)).unwrap();
    publ.enable_acks(&anode, fleet, window, resend_after, 100)
        .unwrap();
    publ.expect_learner_epoch(LEARNER_EPOCH);
    ([lnode, anode], sub, acks, publ)
}

/// `transition(i)` sent alone: the delivery it got.
pub fn send_one(publ: &mut ExperiencePublisher, i: u64) -> Delivery {
    publ.send_transitions(&[transition(i)], Progress::default())
        .unwrap()
}

/// Whether `waker` sees `listener` notified within `timeout` (not a timeout or a signal).
pub fn notified(
    waker: &Waker,
    listener: &iceoryx2::port::listener::Listener<Ipc>,
    timeout: Duration,
) -> bool {
    matches!(waker.wait(&[listener], timeout).unwrap(), Wake::Notified(_))
}

pub fn count_dead(fleet: &str) -> usize {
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

/// Receives every pending experience message into `(seq, resend_from)` pairs.
pub fn drain_seqs(sub: &mut ExperienceSubscriber) -> Vec<(u64, u64, u32)> {
    let mut got = Vec::new();
    sub.drain(|m| got.push((m.seq, m.resend_from, m.flags)))
        .unwrap();
    got
}
