//! End-to-end tests of `prior serve`: it answers raw states exactly as solo sampling
//! (`PriorModel::sample`) does, and refuses a model trained for another domain than the fleet's.

mod support;

use common::bench::PriorServeChild;
use common::domain::Domain;
use common::ipc::{self, PriorClient};
use common::prior_model::{derive_seed, PriorModel};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use support::{bin, fails, fleet_name, run_line, s, tiny_goal_prior, tiny_prior, WorkDir};

/// A small cross prior (the numbers matter, not its quality).
fn small_model(dir: &WorkDir) -> PathBuf {
    PathBuf::from(tiny_prior(dir))
}

/// `prior serve` of the model at `path` on a fresh fleet (`fleet_name(tag)`) and actor 0's
/// client of it (the node's type is iceoryx2's, which these tests do not name).
struct Served<N> {
    client: PriorClient,
    node: N,
    server: PriorServeChild,
    fleet: String,
}

fn serve(path: &Path, tag: &str) -> Served<impl Sized> {
    let fleet = fleet_name(tag);
    let server = PriorServeChild::spawn(&bin("prior"), path, &fleet).unwrap();
    let node = ipc::open_node(&fleet, 0, "actor-0").unwrap();
    let client = PriorClient::new(&node, &fleet, 0).unwrap();
    Served {
        client,
        node,
        server,
        fleet,
    }
}

/// [`serve`] of the small cross prior, in a fresh work folder, its model loaded here, and the
/// client expecting its domain.
fn serve_small(label: &str, tag: &str) -> (WorkDir, PriorModel, Served<impl Sized>) {
    let dir = WorkDir::new(label);
    let path = small_model(&dir);
    let model = PriorModel::load(&path).unwrap();
    let mut served = serve(&path, tag);
    served
        .client
        .expect_domain(model.domain.environment_fingerprint());
    (dir, model, served)
}

impl<N> Served<N> {
    /// The server ends, the client's ports and node close, and the fleet's shared memory goes.
    fn stop(self) {
        let Served {
            client,
            node,
            mut server,
            fleet,
        } = self;
        server.stop();
        drop(client);
        drop(node);
        ipc::purge_fleet(&fleet).unwrap();
    }
}

#[test]
fn served_samples_equal_prior_model_sample_bit_for_bit() {
    let (_dir, model, mut served) = serve_small("serve-bits", "bits");
    let client = &mut served.client;
    let timeout = Duration::from_secs(5);
    // Raw states with more digits than f32 holds (scaling them in f32 first would round
    // differently) and the box's edges. (A state outside the box is dropped at the door:
    // below.)
    let (lo, hi) = (model.domain.lo, model.domain.hi);
    let states: Vec<[f64; 2]> = (0..256)
        .map(|i| {
            let u = (i as f64 * 0.618_033_988_749_895).fract();
            let v = (i as f64 * 0.754_877_666_246_693).fract();
            match i {
                0 => [lo, lo],
                1 => [hi, hi],
                2 => [lo, hi],
                _ => [lo + (hi - lo) * u, lo + (hi - lo) * v],
            }
        })
        .collect();
    let seeds: Vec<u64> = (0..256).map(|i| derive_seed(9, i, 3)).collect();
    first_answer(client, states[0]).unwrap();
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

    // a request with a state outside the domain's box is dropped unanswered (a fallback)
    assert!(client
        .request(&[[lo - 0.5, hi + 0.25]], &seeds[..1], timeout)
        .unwrap()
        .is_none());
    assert!(client
        .request(&states[..1], &seeds[..1], timeout)
        .unwrap()
        .is_some());

    // an actor of another domain refuses the answers
    client.expect_domain(Domain::pothole().environment_fingerprint());
    assert!(client.request(&states[..1], &seeds[..1], timeout).is_err());
    served.stop();
}

/// Asks `client` until the prior answers (its ready file comes before it sees the client).
/// A refused answer is its error's one line.
fn first_answer(client: &mut PriorClient, state: [f64; 2]) -> Result<Vec<[f32; 2]>, String> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let answer = client
            .request(&[state], &[1], Duration::from_secs(5))
            .map_err(|e| format!("{e:#}"))?;
        if let Some(a) = answer {
            return Ok(a.to_vec());
        }
        assert!(Instant::now() < deadline, "prior serve does not answer");
        std::thread::yield_now();
    }
}

#[test]
fn a_goal_conditioned_prior_answers_toward_each_requests_goal_and_a_mismatch_is_refused() {
    let dir = WorkDir::new("serve-goal");
    let path = PathBuf::from(tiny_goal_prior(&dir));
    let loaded = PriorModel::load(&path).unwrap();
    assert!(loaded.goal_conditioned());
    let mut served = serve(&path, "goal");
    let client = &mut served.client;
    let states: Vec<[f64; 2]> = (0..64)
        .map(|i| [2.0 + 0.8 * i as f64, 24.5 + (i % 7) as f64])
        .collect();
    let seeds: Vec<u64> = (0..64).map(|i| derive_seed(5, i, 1)).collect();
    let d = &loaded.domain;
    let mut answers = Vec::new();
    for goal in [d.arm_end("top"), d.arm_end("left")] {
        client.set_goal(Some(goal));
        first_answer(client, states[0]).unwrap();
        let got = client
            .request(&states, &seeds, Duration::from_secs(5))
            .unwrap()
            .expect("prior serve answered in time")
            .to_vec();
        let model = loaded.clone().toward(Some(goal), "test").unwrap();
        for (k, a) in got.iter().enumerate() {
            let want = model.sample(states[k], seeds[k]);
            assert_eq!([a[0] as f64, a[1] as f64], want, "state {:?}", states[k]);
        }
        answers.push(got);
    }
    // the goal is an input: another goal, other answers
    assert_ne!(answers[0], answers[1]);
    // an actor that gives no goal refuses a conditioned prior's answer
    client.set_goal(None);
    let e = format!("{:#}", first_answer(client, states[0]).unwrap_err());
    assert!(
        e.contains("goal-conditioned") && e.contains("--prior-goal"),
        "{e}"
    );
    served.stop();

    // and an actor that gives a goal refuses a prior without one
    let plain = PathBuf::from(tiny_prior(&dir));
    let mut served = serve(&plain, "plain");
    served.client.set_goal(Some(d.arm_end("top")));
    let e = first_answer(&mut served.client, states[0]).unwrap_err();
    assert!(e.contains("not goal-conditioned"), "{e}");
    served.stop();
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

/// An actor of 64 copies with `prior serve` (two requests in flight: `ActorCore::act`) steps
/// exactly as the same actor with the model in its own process.
#[test]
fn an_actor_with_two_requests_in_flight_steps_as_with_the_prior_in_process() {
    use common::ddpg::{new_actor, DdpgConfig};
    use common::explore::Method;
    use common::train::{ActorCore, ActorRun, PriorSource, SPLIT_COPIES};
    let (_dir, model, mut served) = serve_small("serve-halves", "halves");
    let client = &mut served.client;
    client.set_timeout(Duration::from_secs(30));
    first_answer(client, [0.0, 0.0]).unwrap();
    let mut domain = model.domain.clone();
    domain.max_steps = 30;
    let run = ActorRun {
        domain: &domain,
        method: Method::Cap,
        seed: 3,
        episodes: 400,
        eps_start: 0.9,
        action_noise: 0.2,
        shield: false,
    };
    let policy = new_actor(&DdpgConfig::default());
    let steps = |prior: &mut dyn PriorSource| {
        let mut core = ActorCore::new(1, 2 * SPLIT_COPIES as u32, &run);
        let mut acted = Vec::new();
        for step in 0..150 {
            core.act(&policy, 2, step / 4, step, prior, &mut acted)
                .unwrap();
        }
        assert_eq!(core.prior_fallbacks(), 0);
        acted
            .iter()
            .map(|a| (a.transition, a.episode))
            .collect::<Vec<_>>()
    };
    let over_ipc = steps(client);
    let in_process = steps(&mut &model);
    served.stop();
    assert_eq!(over_ipc.len(), 64 * 150);
    let explored = over_ipc.iter().filter(|(t, _)| t.explored == 1).count();
    assert!(explored > 2000, "{explored} prior steps");
    assert!(over_ipc.iter().filter(|(_, e)| e.is_some()).count() > 100);
    for (k, (a, b)) in over_ipc.iter().zip(&in_process).enumerate() {
        assert_eq!(a, b, "step {} copy {}", k / 64, k % 64);
    }
}
