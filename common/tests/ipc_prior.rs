//! Real shared-memory tests of `common::ipc` (each test uses its own fleet): `F/prior`: batched round trips between threads and processes, timeouts.
//! Ports are not `Send`: every thread opens its own node and ports.

mod support;

use common::ipc::*;
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};
use support::*;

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
            served += server.respond_all(&node, 0, |_, req, out| {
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

/// The wake-up notifications either side skips while the other promised to keep polling
/// (`polls_until_ns`), and sends once the promise has passed (a skipped one that was needed
/// would leave the sleeping side waiting for its timeout).
#[test]
fn prior_notifications_are_skipped_only_while_the_peer_promised_to_poll() {
    let fleet = TestFleet::new("promise");
    let (ready_tx, ready_rx) = mpsc::channel();
    let server_fleet = fleet.0.clone();
    let server = thread::spawn(move || -> anyhow::Result<()> {
        let node = open_node(&server_fleet, 1, "prior")?;
        let mut server = PriorServer::new(&node, &server_fleet, 0)?;
        let waker = Waker::new(Duration::ZERO)?;
        let answer = |server: &mut PriorServer, promise: u64| {
            server.respond_all(&node, promise, |_, req, out| {
                out[0] = [req.seeds[0] as f32, 0.0];
            })
        };
        ready_tx.send(()).unwrap();
        // 1: the client notifies (no promise of this server yet); answered with a promise
        // to poll for the next 60 s
        match waker.wait(&[server.listener()], Duration::from_secs(10))? {
            Wake::Notified(_) => {}
            other => anyhow::bail!("request 1 came without a notification: {other:?}"),
        }
        anyhow::ensure!(server.drain()? == 1);
        answer(&mut server, monotonic_ns() + 60_000_000_000)?;
        // 2: inside that promise the client must not notify: poll the port, then the listener
        while server.drain()? == 0 {
            std::hint::spin_loop();
        }
        let notified = server
            .listener()
            .try_wait(|_| {})
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        anyhow::ensure!(
            notified == 0,
            "request 2 was notified although the server promised to poll"
        );
        answer(&mut server, 0)?;
        // 3: no promise: the client notifies, the server can sleep on its listener
        match waker.wait(&[server.listener()], Duration::from_secs(10))? {
            Wake::Notified(_) => {}
            other => anyhow::bail!("request 3 came without a notification: {other:?}"),
        }
        anyhow::ensure!(server.drain()? == 1);
        // ... and is answered only after the client's own promise has passed (it sleeps by
        // then): the server must notify it, or the client times out
        let promise = server.requests().next().unwrap().polls_until_ns;
        anyhow::ensure!(promise > 0, "the client made no promise");
        while monotonic_ns() < promise + 2_000_000 {
            std::hint::spin_loop();
        }
        let before = server.notifications_sent();
        answer(&mut server, 0)?;
        anyhow::ensure!(
            server.notifications_sent() == before + 1,
            "request 3 was answered after the client's promise without a notification"
        );
        Ok(())
    });
    ready_rx.recv().unwrap();
    let node = open_node(&fleet, 1, "actor-0").unwrap();
    let mut client = PriorClient::new(&node, &fleet, 0).unwrap();
    for seed in 1..=3u64 {
        let a = client
            .request(&[[0.0, 0.0]], &[seed], Duration::from_secs(10))
            .unwrap()
            .unwrap_or_else(|| panic!("request {seed} was not answered within 10 s"));
        assert_eq!(a[0][0], seed as f32);
    }
    server.join().unwrap().unwrap();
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
    server.respond_all(&prior_node, 0, |_, _, _| {}).unwrap();
    assert_eq!(server.drain().unwrap(), 0);

    assert!(client.request(&[], &[], Duration::ZERO).is_err());
    let too_many = vec![[0.0f64; 2]; MAX_PRIOR_BATCH + 1];
    assert!(client
        .request(&too_many, &vec![0; MAX_PRIOR_BATCH + 1], Duration::ZERO)
        .is_err());
}

#[test]
fn prior_round_trip_across_processes() {
    let fleet = TestFleet::new("xproc");
    let (mut child, mut lines) = spawn_ready_peer("prior-server", &fleet);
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
