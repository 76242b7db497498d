//! End-to-end tests of `prior serve`: it answers raw states exactly as solo sampling
//! (`PriorModel::sample`) does, and refuses a model trained for another domain than the fleet's.

mod support;

use common::bench::PriorServeChild;
use common::domain::Domain;
use common::ipc::{self, PriorClient};
use common::prior_model::{derive_seed, PriorModel};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use support::{bin, fails, fleet_name, run_line, s, tiny_prior, WorkDir};

/// A small cross prior (the numbers matter, not its quality).
fn small_model(dir: &WorkDir) -> PathBuf {
    PathBuf::from(tiny_prior(dir))
}

#[test]
fn served_samples_equal_prior_model_sample_bit_for_bit() {
    let dir = WorkDir::new("serve-bits");
    let path = small_model(&dir);
    let model = PriorModel::load(&path).unwrap();
    let fleet = fleet_name("bits");
    let mut server = PriorServeChild::spawn(&bin("prior"), &path, &fleet).unwrap();
    let node = ipc::open_node(&fleet, 0, "actor-0").unwrap();
    let mut client = PriorClient::new(&node, &fleet, 0).unwrap();
    client.expect_domain(model.domain.environment_fingerprint());
    let timeout = Duration::from_secs(5);
    // Raw states with more digits than f32 holds (scaling them in f32 first would round
    // differently), the box's edges and a little outside it.
    let (lo, hi) = (model.domain.lo, model.domain.hi);
    let states: Vec<[f64; 2]> = (0..256)
        .map(|i| {
            let u = (i as f64 * 0.618_033_988_749_895).fract();
            let v = (i as f64 * 0.754_877_666_246_693).fract();
            match i {
                0 => [lo, lo],
                1 => [hi, hi],
                2 => [lo - 0.5, hi + 0.25],
                _ => [lo + (hi - lo) * u, lo + (hi - lo) * v],
            }
        })
        .collect();
    let seeds: Vec<u64> = (0..256).map(|i| derive_seed(9, i, 3)).collect();
    // The ready file is written before the client's connection is seen: the first requests
    // may find no server yet (answered `None` at once).
    let deadline = Instant::now() + Duration::from_secs(20);
    while client
        .request(&states[..1], &seeds[..1], timeout)
        .unwrap()
        .is_none()
    {
        assert!(Instant::now() < deadline, "prior serve does not answer");
        std::thread::yield_now();
    }
    let mut inside = 0;
    for (start, n) in [(0usize, 1usize), (3, 7), (10, 64), (0, 256)] {
        let answer = client
            .request(&states[start..start + n], &seeds[start..start + n], timeout)
            .unwrap()
            .expect("prior serve answered in time")
            .to_vec();
        for k in 0..n {
            let want = model.sample(states[start + k], seeds[start + k]);
            let got = [answer[k][0] as f64, answer[k][1] as f64];
            assert_eq!(
                got.map(f64::to_bits),
                want.map(f64::to_bits),
                "state {:?} seed {}",
                states[start + k],
                seeds[start + k]
            );
            inside += got.iter().filter(|a| a.abs() < 1.0).count();
        }
    }
    // not a comparison of clipped corners only
    assert!(
        inside > 100,
        "only {inside} action components inside the box"
    );

    // an actor of another domain refuses the answers
    client.expect_domain(Domain::pothole().environment_fingerprint());
    assert!(client.request(&states[..1], &seeds[..1], timeout).is_err());
    server.stop();
    drop(client);
    drop(node);
    ipc::purge_fleet(&fleet).unwrap();
}

#[test]
fn serve_refuses_a_model_of_another_domain() {
    let dir = WorkDir::new("serve-domain");
    let path = small_model(&dir);
    let ready = dir.join("prior.ready");
    let fleet = fleet_name("dom");
    let out = run_line(
        "prior",
        &format!(
            "serve --model {} --fleet {} --domain pothole --ready-file {}",
            s(&path),
            &fleet,
            s(&ready)
        ),
    );
    let stderr = fails(&out);
    assert_eq!(
        stderr.lines().filter(|l| l.starts_with("error:")).count(),
        1,
        "{stderr}"
    );
    assert!(!ready.exists(), "a refused server must never be ready");
    ipc::purge_fleet(&fleet).unwrap();
}
