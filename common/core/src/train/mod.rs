//! The training algorithm, in parts that `learner --solo` (one process) and the fleet (actor
//! and learner processes) wire together, so that the fleet changes nothing but speed:
//! - [`ActorCore`] (actor.rs): environment copies stepped with the method's exploration, the
//!   one place where an action is chosen; [`PriorSource`] is where prior samples come from;
//! - [`LearnerCore`] (learner.rs): the replay buffer, DDPG, the updates-per-step rate, the
//!   episodes and the summary;
//! - [`EpisodesWriter`] (episode.rs) and [`Summary`] (summary.rs): the output files of
//!   `docs/design.md`;
//! - [`run_solo`]: the whole algorithm in one process, top to bottom.

mod actor;
mod episode;
mod learner;
mod records;
mod summary;

pub use actor::{Acted, ActorCore, ActorRun, InFlightPrior, NoPrior, PriorSource, SPLIT_COPIES};
pub use episode::{blank_episode, read_episodes, EpisodesWriter};
pub use learner::{replay_transition, Learner, LearnerCore, LossMeans};
pub use summary::{paired_exploration, time_to_threshold, Summary, PAIRED_PRIOR_SAMPLES};

pub use crate::final_policy::greedy_action;
pub use records::{Episode, Transition};

use crate::ddpg::DdpgConfig;
use crate::domain::Domain;
use crate::explore::{eps_for_episode, Method};
use crate::prior_model::PriorModel;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Everything a training run needs besides the prior. Defaults are the method's.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    pub domain: Domain,
    pub method: Method,
    /// Episodes of the run (the eps schedule decays over them). Default 200.
    pub episodes: u64,
    pub seed: u64,
    /// eps of the first episode. Default 0.6.
    pub eps_start: f64,
    /// Transitions stored before the first update (at least one batch). Default 256.
    pub warmup: u64,
    /// Gradient updates per environment step. Default 1.0 (the sequential algorithm's).
    pub updates_per_step: f64,
    /// Std of Gaussian noise added to greedy actions (0: off, the method's). Default 0.
    pub action_noise: f64,
    /// The shield ([`crate::explore::shielded`]): exploratory actions are redrawn while their
    /// one-step look-ahead is unsafe. Off by default (the method has none).
    pub shield: bool,
    /// The experiment arm this run belongs to (`learner report` groups by it); `None`: the
    /// method's name, with `-shield` when shielded.
    pub arm: Option<String>,
    /// Ask the prior toward the target task's goal (a goal-conditioned prior, beyond the
    /// method, whose prior is task-agnostic). Off by default.
    pub prior_goal: bool,
    pub ddpg: DdpgConfig,
}

impl TrainConfig {
    pub fn new(domain: Domain, method: Method, episodes: u64, seed: u64) -> Self {
        TrainConfig {
            domain,
            method,
            episodes,
            seed,
            eps_start: 0.6,
            warmup: 256,
            updates_per_step: 1.0,
            action_noise: 0.0,
            shield: false,
            arm: None,
            prior_goal: false,
            ddpg: DdpgConfig::default(),
        }
    }

    /// The arm label of the run's summary.
    pub fn arm_name(&self) -> String {
        match (&self.arm, self.shield, self.method) {
            (Some(a), _, _) => a.clone(),
            (None, false, m) => m.name().into(),
            (None, true, Method::Ddpg) => "uniform-shield".into(),
            (None, true, Method::Cap) => "cap-shield".into(),
        }
    }

    /// The goal the run's prior is asked toward: the target task's with `prior_goal`.
    pub fn prior_goal_point(&self) -> Option<crate::domain::Point> {
        self.prior_goal.then_some(self.domain.task.goal)
    }

    pub fn eps(&self, episode: u64) -> f64 {
        episode_eps(episode, self.episodes, self.eps_start)
    }

    /// What the run's actors share.
    pub fn actor_run(&self) -> ActorRun<'_> {
        ActorRun {
            domain: &self.domain,
            method: self.method,
            seed: self.seed,
            episodes: self.episodes,
            eps_start: self.eps_start,
            action_noise: self.action_noise,
            shield: self.shield,
        }
    }
}

/// eps of the `k`-th episode to begin (1-based, counted over the whole run, fleet-wide), as every
/// actor uses it: rounded through f32 as it once crossed the wire, so old runs stay comparable.
pub fn episode_eps(k: u64, episodes: u64, eps_start: f64) -> f64 {
    eps_for_episode(k, episodes, eps_start) as f32 as f64
}

/// Where a solo run writes.
pub struct SoloOutput<'a> {
    pub dir: &'a Path,
    pub record: Option<&'a Path>,
    /// The prior whose exploration the summary's paired metric measures (any method).
    pub measure: Option<&'a PriorModel>,
    /// Called after each episode (the caller's progress bar; the library draws none).
    pub progress: Option<&'a dyn Fn()>,
}

/// The whole algorithm in one process, no IPC: act, step, store, train, soft-update, log.
/// Writes `episodes.csv` and `summary.json` in `out.dir`; returns the summary.
pub fn run_solo(
    config: &TrainConfig,
    prior: Option<&mut dyn PriorSource>,
    out: &SoloOutput,
) -> Result<Summary> {
    std::fs::create_dir_all(out.dir).with_context(|| format!("creating {}", out.dir.display()))?;
    let mut episodes_csv = EpisodesWriter::create(&out.dir.join("episodes.csv"))?;
    let run = train_solo(config, prior, out.record, |e| {
        if let Some(tick) = out.progress {
            tick();
        }
        episodes_csv.write(e)
    })?;
    let mut summary = run.core.summary(config, out.measure)?;
    summary.wall_s = run.wall_s;
    summary.write(&out.dir.join("summary.json"))?;
    run.core
        .final_policy(config)
        .save(&out.dir.join(crate::final_policy::POLICY_FILE))?;
    Ok(summary)
}

/// What a solo run leaves: the learner core (trained networks, every episode) and its time.
pub struct SoloRun {
    pub core: LearnerCore,
    pub wall_s: f64,
}

/// The solo algorithm in memory (no files but `record`); `on_episode` sees each finished
/// episode. [`run_solo`] and the expert collection both run this loop.
pub fn train_solo(
    config: &TrainConfig,
    prior: Option<&mut dyn PriorSource>,
    record: Option<&Path>,
    mut on_episode: impl FnMut(&Episode) -> Result<()>,
) -> Result<SoloRun> {
    if config.method == Method::Cap && prior.is_none() {
        bail!("method cap needs a prior: pass --prior prior.bin (train one with `prior train`)");
    }
    let mut no_prior = NoPrior;
    let prior = prior.unwrap_or(&mut no_prior);
    let start = Instant::now();
    let mut core = LearnerCore::new(config);
    let mut actor = ActorCore::new(0, 1, &config.actor_run());
    if let Some(path) = record {
        actor.record_to(path)?;
    }
    let mut acted = Vec::with_capacity(1);
    while !core.done() {
        let updates = core.learner.ddpg.updates;
        // Act and step.
        acted.clear();
        actor.act(
            &core.learner.ddpg.actor,
            updates,
            0,
            updates,
            prior,
            &mut acted,
        )?;
        for a in &acted {
            // Store, then train what is due (the targets' soft update is part of each update).
            core.observe(&a.transition);
            core.update(u64::MAX)?;
            // Log.
            if let Some(mut episode) = a.episode {
                episode.wall_s = start.elapsed().as_secs_f64();
                on_episode(core.observe_episode(episode))?;
            }
        }
    }
    Ok(SoloRun {
        core,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::Point;

    /// Output into `dir` only: no trajectory record, no prior to measure, no progress.
    fn quiet(dir: &Path) -> SoloOutput<'_> {
        SoloOutput {
            dir,
            record: None,
            measure: None,
            progress: None,
        }
    }

    fn tiny(domain: Domain, method: Method, episodes: u64, seed: u64) -> TrainConfig {
        let mut c = TrainConfig::new(domain, method, episodes, seed);
        c.domain.max_steps = 40;
        c.warmup = 64;
        c
    }

    #[test]
    fn solo_run_writes_contract_files_and_is_reproducible() {
        let dir = tempfile::tempdir().unwrap();
        let config = tiny(Domain::pothole(), Method::Ddpg, 5, 11);
        let run_in = |sub: &str| run_solo(&config, None, &quiet(&dir.path().join(sub))).unwrap();
        let (s1, s2) = (run_in("a"), run_in("b"));
        let a = read_episodes(&dir.path().join("a/episodes.csv")).unwrap();
        let b = read_episodes(&dir.path().join("b/episodes.csv")).unwrap();
        assert_eq!(a.len(), 5);
        let strip = |v: &[Episode]| {
            v.iter()
                .map(|r| Episode { wall_s: 0.0, ..*r })
                .collect::<Vec<_>>()
        };
        assert_eq!(strip(&a), strip(&b), "same seed, same episodes");
        assert_eq!(
            s1.transitions,
            a.iter().map(|r| r.length as u64).sum::<u64>()
        );
        assert_eq!(s1.updates, s1.transitions - 64 + 1);
        assert_eq!(s1.jumpstart, s2.jumpstart);
        let header = std::fs::read_to_string(dir.path().join("a/episodes.csv")).unwrap();
        assert!(header.starts_with("actor,episode,return,length,collisions,pothole_visits,safety,explore_steps,explore_safety,reached_goal,eps,policy_version,wall_s,prior_version,incarnation\n"));
        // summary.json reads back as a summary (the keys of docs/design.md have no default).
        let written = std::fs::read_to_string(dir.path().join("a/summary.json")).unwrap();
        let back: Summary = serde_json::from_str(&written).unwrap();
        assert_eq!(
            (
                back.method.as_str(),
                back.seed,
                back.episodes,
                back.transitions
            ),
            ("ddpg", 11, 5, s1.transitions)
        );
        assert_eq!(back.jumpstart as f32, s1.jumpstart as f32);
        // eps follows the schedule per episode.
        for r in &a {
            assert_eq!(r.eps, config.eps(r.episode));
        }
        // A different seed gives a different run.
        let c = dir.path().join("c");
        run_solo(
            &tiny(Domain::pothole(), Method::Ddpg, 5, 12),
            None,
            &quiet(&c),
        )
        .unwrap();
        let c = read_episodes(&dir.path().join("c/episodes.csv")).unwrap();
        assert_ne!(strip(&a), strip(&c));
    }

    /// A closure prior (a pure function of state and seed) as a prior in another process
    /// meets the actor: `answer_first` answers and then runs the caller's `meanwhile` (the
    /// default runs it first; a prior in another process answers while it runs); `deferred`
    /// holds its requests in flight, a ticket answered when it is received. Counts the
    /// requests, those mixed with greedy copies (fewer than 8 states), and the most held at once.
    struct TestPrior<P> {
        prior: P,
        deferred: bool,
        requests: u32,
        mixed: u32,
        held: Vec<(u64, Vec<Point>, Vec<u64>)>,
        next_ticket: u64,
        most_held: usize,
    }

    impl<P> TestPrior<P> {
        fn new(prior: P, deferred: bool) -> Self {
            TestPrior {
                prior,
                deferred,
                requests: 0,
                mixed: 0,
                held: Vec::new(),
                next_ticket: 0,
                most_held: 0,
            }
        }
    }

    impl<P: FnMut(Point, u64) -> [f64; 2]> PriorSource for TestPrior<P> {
        fn sample_into(
            &mut self,
            s: &[Point],
            seeds: &[u64],
            out: &mut [[f64; 2]],
        ) -> Result<bool> {
            self.prior.sample_into(s, seeds, out)
        }

        fn sample_overlapped(
            &mut self,
            s: &[Point],
            seeds: &[u64],
            out: &mut [[f64; 2]],
            meanwhile: &mut dyn FnMut(),
        ) -> Result<bool> {
            if self.deferred {
                meanwhile();
            }
            let answered = self.prior.sample_into(s, seeds, out)?;
            self.requests += 1;
            self.mixed += (s.len() < 8) as u32;
            if !self.deferred {
                meanwhile();
            }
            Ok(answered)
        }

        fn in_flight(&mut self) -> Option<&mut dyn InFlightPrior> {
            if self.deferred {
                Some(self)
            } else {
                None
            }
        }
    }

    impl<P: FnMut(Point, u64) -> [f64; 2]> InFlightPrior for TestPrior<P> {
        fn send(&mut self, s: &[Point], seeds: &[u64]) -> Result<Option<u64>> {
            self.next_ticket += 1;
            self.held
                .push((self.next_ticket, s.to_vec(), seeds.to_vec()));
            self.most_held = self.most_held.max(self.held.len());
            Ok(Some(self.next_ticket))
        }

        fn receive(&mut self, ticket: u64, out: &mut [[f64; 2]]) -> Result<Option<u64>> {
            let Some(k) = self.held.iter().position(|h| h.0 == ticket) else {
                anyhow::bail!("ticket {ticket} is not held");
            };
            let (_, s, seeds) = self.held.remove(k);
            self.prior.sample_into(&s, &seeds, out)?;
            // (the version a closure's answers report)
            Ok(Some(0))
        }
    }

    /// An actor network with fan-in initialised weights of `seed` (a freshly made actor
    /// answers 0 everywhere).
    fn seeded_actor(seed: u64) -> crate::nn::Mlp<f32> {
        let mut p = crate::ddpg::new_actor(&crate::ddpg::DdpgConfig::default());
        p.init_fan_in(&mut <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed));
        p
    }

    /// A prior that depends on state and seed.
    fn closure_prior(s: Point, seed: u64) -> [f64; 2] {
        let u = (seed % 1000) as f64 / 500.0 - 1.0;
        [u, (s[0] * 0.01).sin()]
    }

    #[test]
    fn greedy_copies_acted_on_while_the_prior_answers_give_the_same_steps() {
        let mut config = tiny(Domain::cross(), Method::Cap, 50, 5);
        config.eps_start = 0.6;
        // (random weights, so greedy actions differ)
        let policy = seeded_actor(3);
        let prior = closure_prior;
        let run = |source: &mut dyn PriorSource| {
            let mut core = ActorCore::new(0, 8, &config.actor_run());
            let mut acted = Vec::new();
            for step in 0..300 {
                core.act(&policy, step, 0, step, source, &mut acted)
                    .unwrap();
            }
            acted.iter().map(|a| a.transition).collect::<Vec<_>>()
        };
        let mut first = prior;
        let mut answer_first = TestPrior::new(prior, false);
        let a = run(&mut first);
        let b = run(&mut answer_first);
        assert_eq!(a.len(), 8 * 300);
        assert!(a.iter().all(|t| t.action != [0.0, 0.0]));
        assert_eq!(a, b);
        // steps with both prior and greedy copies happened
        assert!(answer_first.mixed > 0 && answer_first.requests > 0);
    }

    #[test]
    fn two_requests_in_flight_give_every_copy_the_same_steps_and_episodes() {
        // (random weights, so greedy actions differ; two policies, alternated by step, so an
        // early greedy action would show)
        let policies: Vec<_> = (3..5).map(seeded_actor).collect();
        let prior = closure_prior;
        for shield in [false, true] {
            let mut config = tiny(Domain::cross(), Method::Cap, 600, 5);
            config.eps_start = 0.8;
            config.action_noise = 0.1;
            config.shield = shield;
            let run = |source: &mut dyn PriorSource| {
                let mut core = ActorCore::new(0, SPLIT_COPIES as u32 * 2, &config.actor_run());
                core.set_episode_base(7);
                let mut acted = Vec::new();
                for step in 0..200u64 {
                    // other actors begin episodes meanwhile: eps and numbers follow the count
                    let policy = &policies[(step % 2) as usize];
                    let fell_back = core
                        .act(policy, step, step / 3, step + 1, source, &mut acted)
                        .unwrap();
                    assert_eq!(fell_back, 0);
                }
                acted
                    .iter()
                    .map(|a| (a.transition, a.episode))
                    .collect::<Vec<_>>()
            };
            let mut once = prior;
            let mut deferred = TestPrior::new(prior, true);
            let (a, b) = (run(&mut once), run(&mut deferred));
            assert_eq!(a.len(), 64 * 200);
            assert_eq!(deferred.most_held, 2, "shield {shield}");
            let episodes = a.iter().filter(|(_, e)| e.is_some()).count();
            let explored = a.iter().filter(|(t, _)| t.explored == 1).count();
            // episodes end and begin throughout, with prior and greedy steps
            assert!(
                episodes > 200 && explored > 3000 && explored < 10_000,
                "{episodes} {explored}"
            );
            for (k, (x, y)) in a.iter().zip(&b).enumerate() {
                assert_eq!(x, y, "step {} copy {} (shield {shield})", k / 64, k % 64);
            }
        }
    }

    #[test]
    fn a_prior_changed_while_a_request_is_in_flight_is_an_error() {
        let config = tiny(Domain::cross(), Method::Cap, 50, 5);
        let policy = crate::ddpg::new_actor(&crate::ddpg::DdpgConfig::default());
        let prior = |_: Point, seed: u64| [(seed % 7) as f64 / 7.0, 0.0];
        let mut deferred = TestPrior::new(prior, true);
        let mut core = ActorCore::new(0, SPLIT_COPIES as u32, &config.actor_run());
        let mut acted = Vec::new();
        for step in 0..3 {
            core.act(&policy, 0, 0, step, &mut deferred, &mut acted)
                .unwrap();
        }
        assert_eq!(deferred.held.len(), 1);
        let mut other = prior;
        let err = core
            .act(&policy, 0, 0, 3, &mut other, &mut acted)
            .unwrap_err();
        assert!(format!("{err:#}").contains("in flight"), "{err:#}");
    }

    #[test]
    fn cap_uses_the_prior_for_exploratory_steps_only() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = tiny(Domain::cross(), Method::Cap, 3, 2);
        config.eps_start = 1.0;
        config.episodes = 2; // eps 1.0 then 0.0
        let calls = std::cell::Cell::new(0u32);
        let mut prior = |_s: Point, _seed: u64| {
            calls.set(calls.get() + 1);
            [1.0, 0.0]
        };
        let traj = dir.path().join("traj.csv");
        let out = SoloOutput {
            record: Some(&traj),
            ..quiet(dir.path())
        };
        run_solo(&config, Some(&mut prior), &out).unwrap();
        let eps = read_episodes(&dir.path().join("episodes.csv")).unwrap();
        assert_eq!(eps[0].explore_steps, eps[0].length);
        assert_eq!(eps[1].explore_steps, 0);
        assert_eq!(calls.get(), eps[0].length);
        // Without a prior, cap is refused with a clear error.
        let err = run_solo(&config, None, &out).unwrap_err();
        assert!(format!("{err:#}").contains("--prior"));
    }

    /// Solo DDPG learns a target task: the goal is reached in most of the last 20 episodes for most
    /// seeds. Three seeds of the cross task here (in parallel); the long measurement (5 seeds,
    /// both domains) is `scripts/ddpg_learns.sh`.
    #[test]
    fn solo_ddpg_learns_the_cross_target_task() {
        let results: Vec<(u64, f64, f64, f64)> = std::thread::scope(|scope| {
            let runs: Vec<_> = (1..=3u64)
                .map(|seed| {
                    scope.spawn(move || {
                        let dir = tempfile::tempdir().unwrap();
                        let config = TrainConfig::new(Domain::cross(), Method::Ddpg, 200, seed);
                        let s = run_solo(&config, None, &quiet(dir.path())).unwrap();
                        (seed, s.goal_frac_last20, s.jumpstart, s.asymptotic)
                    })
                })
                .collect();
            runs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let learned = results
            .iter()
            .filter(|r| r.1 > 0.5 && r.3 > r.2 + 1000.0)
            .count();
        assert!(
            learned >= 2,
            "(seed, goal fraction of the last 20, jumpstart, asymptotic): {results:?}"
        );
    }

    #[test]
    fn metrics_on_known_records() {
        let config = TrainConfig::new(Domain::cross(), Method::Ddpg, 30, 0);
        let records: Vec<Episode> = (0..30)
            .map(|i| Episode {
                ret: i as f64,
                safety: 1 + (i % 2) as u32,
                explore_steps: 4,
                explore_safety: 1,
                reached_goal: (i >= 12 || i == 5) as u32,
                ..blank_episode(0, i + 1)
            })
            .collect();
        let s = Summary::from_records(&config, &records);
        assert_eq!(s.jumpstart, 4.5);
        assert_eq!(s.asymptotic, 19.5);
        assert_eq!(s.total_safety, 45);
        assert_eq!(s.safety_first10, 15);
        assert_eq!(s.safety_first50, 45);
        assert_eq!((s.explore_safety_first10, s.greedy_safety_first10), (10, 5));
        assert_eq!(
            (s.explore_safety_first50, s.greedy_safety_first50),
            (30, 15)
        );
        assert_eq!(s.explore_safety_rate, 0.25);
        assert_eq!(s.goal_frac_last20, 0.9); // indices 10 and 11 of the last 20 miss
                                             // Episodes 13.. reach the goal (index 12 is episode 13); 8 of the 10 ending at 20.
        assert_eq!(s.time_to_threshold, Some(20));
    }

    #[test]
    fn paired_exploration_measures_both_explorers_at_the_same_states() {
        let domain = Domain::cross();
        // At the left end wall half of the uniform square collides; at the centre none does.
        let states = [[0.0f32, 28.0], [28.0, 28.0]];
        assert_eq!(
            paired_exploration(&domain, &[], None, 1).unwrap(),
            (None, None)
        );
        let (p, u) = paired_exploration(&domain, &states, None, 1).unwrap();
        assert_eq!(p, None);
        assert!((u.unwrap() - 0.25).abs() < 1e-9, "{u:?}");
        let model = crate::prior_model::tests::tiny_model(domain.clone());
        let (p1, u1) = paired_exploration(&domain, &states, Some(&model), 1).unwrap();
        let (p2, _) = paired_exploration(&domain, &states, Some(&model), 1).unwrap();
        assert_eq!(u1, u);
        let p1 = p1.unwrap();
        assert!((0.0..=1.0).contains(&p1));
        assert_eq!(Some(p1), p2, "a pure function of the states and the seed");
        // At the centre no action of the box leaves the free region: only the wall state's
        // samples can count, so the mean over the two states is at most 1/2.
        assert!(p1 <= 0.5, "{p1}");
    }

    #[test]
    fn rate_limiter_counts_updates_per_step() {
        let mut config = TrainConfig::new(Domain::cross(), Method::Ddpg, 1, 0);
        config.warmup = 10;
        config.updates_per_step = 0.5;
        let mut l = Learner::new(&config);
        let t = Transition::default();
        for _ in 0..9 {
            l.observe(&t);
        }
        assert_eq!(l.updates_due(), 0);
        for _ in 0..11 {
            l.observe(&t);
        }
        // 20 transitions, warmup 10: floor(0.5 * 11) = 5.
        assert_eq!(l.updates_due(), 5);
        l.train_one().unwrap();
        assert_eq!(l.updates_due(), 4);
    }
}
