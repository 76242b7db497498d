//! Real shared-memory tests of `common::ipc` (each test uses its own fleet): Message headers and the learner-to-everyone ports: policy, control, credit.
//! Ports are not `Send`: every thread opens its own node and ports.

mod support;

use common::ipc::*;
use std::time::Duration;
use support::*;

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

/// Held by the tests that read the process-wide drop counters or set the instance: they run
/// on parallel threads of one process, and one's drop must not land between another's two
/// readings.
static PROCESS_GLOBALS: std::sync::Mutex<()> = std::sync::Mutex::new(());

type RawPublisher = iceoryx2::port::publisher::Publisher<Ipc, Experience, ()>;

/// A raw iceoryx2 publisher on the experience service (its samples are readable only while it
/// lives).
fn raw_publisher(node: &iceoryx2::node::Node<Ipc>, fleet: &str) -> RawPublisher {
    let service = experience_service(node, fleet).unwrap();
    service.publisher_builder().create().unwrap()
}

/// Sends an all-zero experience message with `header` and `actor` on `raw`.
fn send_raw_experience(raw: &RawPublisher, header: MsgHeader, actor: u32) {
    let mut sample = raw.loan_uninit().unwrap();
    // SAFETY: all-zero is a valid Experience
    let msg = unsafe {
        std::ptr::write_bytes(sample.payload_mut().as_mut_ptr(), 0, 1);
        sample.payload_mut().assume_init_mut()
    };
    msg.header = header;
    msg.actor = actor;
    let sample = unsafe { sample.assume_init() };
    assert_eq!(sample.send().unwrap(), 1);
}

/// Sends an experience message with `header` on `raw`, checks that `sub` drops it (it never
/// reaches the caller), and returns the drop counters after.
fn send_dropped(
    raw: &RawPublisher,
    sub: &mut ExperienceSubscriber,
    header: MsgHeader,
    actor: u32,
) -> DroppedMessages {
    send_raw_experience(raw, header, actor);
    assert!(sub.receive().unwrap().is_none());
    dropped_messages()
}

#[test]
fn received_message_with_other_schema_is_dropped_and_counted() {
    let _globals = PROCESS_GLOBALS.lock().unwrap_or_else(|e| e.into_inner());
    let fleet = TestFleet::new("schema");
    let (node, mut sub) = learner_subscriber(&fleet, 2);
    let before = dropped_messages();
    // a "peer built from another commit": raw iceoryx2 publisher on the same service
    let raw = raw_publisher(&node, &fleet);
    let mut h = MsgHeader::current();
    h.schema = SCHEMA_VERSION + 1;
    // Was an error that ended the learner; now dropped (never used) and counted.
    let after = send_dropped(&raw, &mut sub, h, 7);
    assert_eq!(
        after.invalid["experience"],
        before.invalid["experience"] + 1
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
    assert!(
        !csub.stop_requested().unwrap(),
        "a malformed stop was obeyed"
    );
    assert_eq!(
        dropped_messages().invalid["control"],
        before.invalid["control"] + 1
    );
    // a valid one still is
    c.header = MsgHeader::current();
    cpub.send_copy(c).unwrap();
    assert!(csub.stop_requested().unwrap());
}

#[test]
fn a_message_of_another_fleet_instance_is_dropped_and_counted() {
    let _globals = PROCESS_GLOBALS.lock().unwrap_or_else(|e| e.into_inner());
    let fleet = TestFleet::new("instance");
    // (The instance is this process's: every other test here sends and receives with it too.)
    set_instance(0x1111_2222_3333_4444);
    let (node, mut sub) = learner_subscriber(&fleet, 2);
    let before = dropped_messages();
    let raw = raw_publisher(&node, &fleet);
    let mut theirs = MsgHeader::current();
    theirs.instance = 0x5555_6666_7777_8888;
    let after = send_dropped(&raw, &mut sub, theirs, 3);
    assert_eq!(
        after.other_instance["experience"],
        before.other_instance["experience"] + 1
    );
    assert_eq!(after.invalid["experience"], before.invalid["experience"]);
    // its own instance, and a sender that knows none (0), are taken
    send_raw_experience(&raw, MsgHeader::current(), 3);
    assert_eq!(sub.receive().unwrap().unwrap().actor, 3);
    let mut unknown = MsgHeader::current();
    unknown.instance = 0;
    send_raw_experience(&raw, unknown, 4);
    assert_eq!(sub.receive().unwrap().unwrap().actor, 4);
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
            updates: v,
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
    assert!(notified(&waker, sub.listener(), Duration::from_secs(2)));
    let got = sub
        .latest()
        .unwrap()
        .expect("late subscriber got no policy");
    assert_eq!(got.header().updates, 3);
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
                updates: v,
                ..Default::default()
            },
            &params,
        )
        .unwrap();
    }
    assert_eq!(sub.latest().unwrap().unwrap().header().updates, 5);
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
        episode_base: 17,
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
    assert!(notified(&waker, early.listener(), Duration::from_secs(2)));
    assert!(early.stop_requested().unwrap());
    let mut late = ControlSubscriber::new(&pnode, &fleet).unwrap();
    cpub.maintain().unwrap();
    assert!(late.stop_requested().unwrap());
}
