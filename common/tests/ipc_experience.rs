//! Real shared-memory tests of `common::ipc` (each test uses its own fleet): `F/experience`: lossless, ordered, backpressure, sequence tracking, acknowledged delivery.
//! Ports are not `Send`: every thread opens its own node and ports.

mod support;

use common::ipc::*;
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};
use support::*;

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
    assert_eq!(send_one(&mut publ, 0), Delivery::NoSubscriber);
    assert_eq!(
        publ.next_seq(),
        0,
        "an undelivered message must not use a sequence number"
    );
}

/// A subscriber that has not connected yet (it connects at its first receive) while the queue
/// fills: the publisher must wait for it, not drop (iceoryx2 itself drops in that case).
#[test]
fn experience_waits_for_a_subscriber_that_has_not_connected_yet() {
    let fleet = TestFleet::new("lazy");
    let (_lnode, mut sub) = learner_subscriber(&fleet, 1);
    let anode = open_node(&fleet, 1, "actor-0").unwrap();
    let timeout = Duration::from_millis(200);
    let mut publ = ExperiencePublisher::new(&anode, &fleet, 0, 1, timeout).unwrap();
    for i in 0..EXPERIENCE_BUFFER as u64 {
        assert_eq!(send_one(&mut publ, i), Delivery::Delivered);
    }
    // same thread: nobody can consume, so this must time out (not report NoSubscriber)
    assert_eq!(send_one(&mut publ, 99), Delivery::TimedOut);
    let mut n = 0;
    sub.drain(|m| {
        assert_eq!(m.seq, n);
        n += 1;
    })
    .unwrap();
    assert_eq!(n, EXPERIENCE_BUFFER as u64);
    assert_eq!(send_one(&mut publ, 99), Delivery::Delivered);
    assert_eq!(sub.receive().unwrap().unwrap().seq, n);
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

/// The epoch of the learner in the acked-delivery tests.
const EPOCH: u32 = LEARNER_EPOCH;

/// An ack saying the learner took everything below `next` and a checkpoint holds it.
fn taken_and_held(actor: u32, incarnation: u32, next: u64) -> AckLine {
    AckLine {
        actor,
        incarnation,
        next_seq: next,
        durable_seq: next,
    }
}

#[test]
fn acked_delivery_holds_a_window_and_resends_what_was_lost() {
    let fleet = TestFleet::new("acked");
    let resend_after = Duration::from_millis(30);
    let (_nodes, mut sub, mut acks, mut publ) = acked_link(&fleet, 3, resend_after);

    for i in 0..3 {
        assert_eq!(send_one(&mut publ, i), Delivery::Delivered);
    }
    assert_eq!(
        send_one(&mut publ, 3),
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
    acks.send(
        EPOCH,
        &[taken_and_held(0, 5, tracker.expected(0).unwrap().1)],
    )
    .unwrap();
    publ.service_acks().unwrap();
    assert_eq!(publ.unacked(), 2, "the ack covers seq 0 only");
    assert_eq!(send_one(&mut publ, 3), Delivery::Delivered);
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
    acks.send(EPOCH, &[taken_and_held(0, 5, 4)]).unwrap();
    // acks of another actor or an earlier incarnation are ignored
    acks.send(
        EPOCH,
        &[taken_and_held(1, 5, 100), taken_and_held(0, 4, 100)],
    )
    .unwrap();
    publ.service_acks().unwrap();
    assert_eq!(publ.unacked(), 0);
}

#[test]
fn resends_after_a_stall_go_a_few_at_a_time_and_hold_new_messages_back() {
    let fleet = TestFleet::new("paced");
    let (_nodes, mut sub, mut acks, mut publ) = acked_link(&fleet, 6, Duration::from_millis(30));
    for i in 0..6 {
        assert_eq!(send_one(&mut publ, i), Delivery::Delivered);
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
        send_one(&mut publ, 6),
        Delivery::WindowFull,
        "no new message while resends are pending"
    );
    // The learner takes the chunk and acks it: the rest follows at once, then new messages.
    acks.send(EPOCH, &[taken_and_held(0, 5, 4)]).unwrap();
    publ.service_acks().unwrap();
    let rest: Vec<u64> = drain_seqs(&mut sub).iter().map(|m| m.0).collect();
    assert_eq!(rest, vec![4, 5]);
    assert_eq!(publ.resent(), 6);
    acks.send(EPOCH, &[taken_and_held(0, 5, 6)]).unwrap();
    assert_eq!(send_one(&mut publ, 6), Delivery::Delivered);
    assert_eq!(drain_seqs(&mut sub), vec![(6, 6, FLAG_ACKED)]);
}

#[test]
fn kept_messages_wait_for_a_checkpoint_and_go_again_to_a_restarted_learner() {
    let fleet = TestFleet::new("durable");
    let lnode = open_node(&fleet, 1, "learner").unwrap();
    let mut sub = ExperienceSubscriber::new(&lnode, &fleet).unwrap();
    let mut acks = AckPublisher::new(&lnode, &fleet).unwrap();
    let anode = open_node(&fleet, 1, "actor-0").unwrap();
    let mut publ = ExperiencePublisher::new(&anode, &fleet, 0, 5, Duration::from_secs(1)).unwrap();
    // Resends after a stall never come in this test (an hour).
    publ.enable_acks(&anode, &fleet, 4, Duration::from_secs(3600), 100)
        .unwrap();
    publ.expect_learner_epoch(EPOCH);
    let send = |publ: &mut ExperiencePublisher, i: u64| {
        assert_eq!(
            publ.send_transitions(&[transition(i)], Progress::default())
                .unwrap(),
            Delivery::Delivered
        );
    };
    for i in 0..4 {
        send(&mut publ, i);
    }
    assert_eq!(drain_seqs(&mut sub).len(), 4);
    // Taken but not yet in a checkpoint: the window frees, the copies stay.
    let taken = |next, durable| AckLine {
        actor: 0,
        incarnation: 5,
        next_seq: next,
        durable_seq: durable,
    };
    acks.send(EPOCH, &[taken(4, 0)]).unwrap();
    publ.service_acks().unwrap();
    assert_eq!((publ.unacked(), publ.kept()), (0, 4));
    for i in 4..7 {
        send(&mut publ, i);
    }
    assert_eq!(drain_seqs(&mut sub).len(), 3);
    // A checkpoint holds 0..3: those are forgotten, and new messages say so.
    acks.send(EPOCH, &[taken(7, 3)]).unwrap();
    publ.service_acks().unwrap();
    assert_eq!((publ.unacked(), publ.kept()), (0, 4));
    send(&mut publ, 7);
    assert_eq!(drain_seqs(&mut sub), vec![(7, 3, FLAG_ACKED)]);
    // The learner is killed; its successor resumed from that checkpoint and takes from 3: its
    // first ack (a new epoch) makes the actor resend 3.. at once, a chunk per ack.
    acks.send(EPOCH + 2, &[taken(3, 3)]).unwrap();
    publ.service_acks().unwrap();
    assert_eq!(
        drain_seqs(&mut sub),
        vec![
            (3, 3, FLAG_ACKED),
            (4, 3, FLAG_ACKED),
            (5, 3, FLAG_ACKED),
            (6, 3, FLAG_ACKED)
        ]
    );
    assert_eq!(
        publ.send_transitions(&[transition(8)], Progress::default())
            .unwrap(),
        Delivery::WindowFull,
        "new messages wait until the resends went"
    );
    acks.send(EPOCH + 2, &[taken(7, 3)]).unwrap();
    publ.service_acks().unwrap();
    assert_eq!(drain_seqs(&mut sub), vec![(7, 3, FLAG_ACKED)]);
    assert_eq!(publ.resent(), 5);
    assert_eq!(publ.kept(), 5);
    acks.send(EPOCH + 2, &[taken(8, 8)]).unwrap();
    publ.service_acks().unwrap();
    assert_eq!((publ.unacked(), publ.kept()), (0, 0));
    send(&mut publ, 8);
    assert_eq!(drain_seqs(&mut sub), vec![(8, 8, FLAG_ACKED)]);
}
