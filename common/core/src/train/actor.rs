//! The actor core: N environment copies stepped together with the method's exploration. How an
//! action is chosen (greedy, the baseline's uniform noise or a prior sample, eps by the
//! fleet-wide episode count) is decided here and only here: `learner --solo`, the `actor`
//! binary and `actor bench` all drive [`ActorCore`], and the lockstep == solo tests
//! (tests/fleet.rs) check that a fleet changes nothing but speed.

use super::{Episode, Transition};
use crate::domain::{Action, Domain, Env, Point, Step, ACTION_DIM};
use crate::explore::{
    fallback_action, prior_candidate_seed, shielded, stream, Choice, Explorer, Method, Purpose,
    Source, SHIELD_REDRAWS,
};
use crate::final_policy::greedy_action;
use crate::nn::Mlp;
use crate::prior_model::PriorModel;
use crate::record::TrajectoryWriter;
use anyhow::{bail, Result};
use std::path::Path;

use super::{blank_episode, episode_eps};

/// Where exploratory actions of method `cap` come from.
pub trait PriorSource {
    /// Writes one action in the action box per `(states[i], seeds[i])` into `out[i]` (a
    /// pure function of model, state and seed); returns false when no answer came in time,
    /// and the caller then uses the baseline's action for these steps.
    fn sample_into(&mut self, states: &[Point], seeds: &[u64], out: &mut [Action]) -> Result<bool>;

    /// [`PriorSource::sample_into`], running `meanwhile` while the answer is computed: a prior
    /// in another process works on the request while this one does (the default, for a prior
    /// in this process, runs `meanwhile` first).
    fn sample_overlapped(
        &mut self,
        states: &[Point],
        seeds: &[u64],
        out: &mut [Action],
        meanwhile: &mut dyn FnMut(),
    ) -> Result<bool> {
        meanwhile();
        self.sample_into(states, seeds, out)
    }

    /// `PriorModel::version` of the model that gave the last answer (0: unknown).
    fn answered_version(&self) -> u64 {
        0
    }

    /// The same prior, able to hold two requests at once (a prior in another process): an
    /// actor with [`SPLIT_COPIES`] copies or more then keeps two in flight (see
    /// [`ActorCore::act`]). None (the default): one request per step.
    fn in_flight(&mut self) -> Option<&mut dyn InFlightPrior> {
        None
    }
}

/// A prior that answers requests while its caller works: [`InFlightPrior::send`] now,
/// [`InFlightPrior::receive`] later, with another request sent in between.
pub trait InFlightPrior {
    /// Sends one action request per `(states[i], seeds[i])`; returns its ticket, or `None`
    /// when no prior is connected (its steps fall back).
    fn send(&mut self, states: &[Point], seeds: &[u64]) -> Result<Option<u64>>;

    /// Waits for the answer to `ticket` and writes it into `out` (as
    /// [`PriorSource::sample_into`] does); returns the answering model's version, or `None`
    /// when no answer came in time. A ticket this prior does not hold is an error.
    fn receive(&mut self, ticket: u64, out: &mut [Action]) -> Result<Option<u64>>;
}

/// Copies from which an actor keeps two prior requests in flight (two of the kernels' 16-row
/// blocks, common/nn/src/products.rs's `FAST_ROWS`); fewer ask once per step.
pub const SPLIT_COPIES: usize = 32;

/// The prior in this process (its own domain scaling and clip; a goal-conditioned model asked
/// toward its [`PriorModel::goal`]).
impl PriorSource for &PriorModel {
    fn sample_into(&mut self, states: &[Point], seeds: &[u64], out: &mut [Action]) -> Result<bool> {
        out.copy_from_slice(&self.sample_batch(states, seeds));
        Ok(true)
    }

    fn answered_version(&self) -> u64 {
        self.version
    }
}

/// A function `(raw state, seed) -> action in the box` (tests, and callers with a prior of their
/// own).
impl<F: FnMut(Point, u64) -> Action> PriorSource for F {
    fn sample_into(&mut self, states: &[Point], seeds: &[u64], out: &mut [Action]) -> Result<bool> {
        for ((s, &seed), a) in states.iter().zip(seeds).zip(out.iter_mut()) {
            *a = self(*s, seed);
        }
        Ok(true)
    }
}

/// No prior (method `ddpg` never asks; a `cap` actor without one falls back to uniform).
pub struct NoPrior;

impl PriorSource for NoPrior {
    fn sample_into(&mut self, _: &[Point], _: &[u64], _: &mut [Action]) -> Result<bool> {
        Ok(false)
    }
}

/// One executed step of one copy: the transition as the learner stores it (raw coordinates
/// rounded to f32, the precision of the fleet's wire, so solo and fleet store the same bits)
/// and, when it ended an episode, that episode.
#[derive(Clone, Copy, Debug)]
pub struct Acted {
    pub transition: Transition,
    pub episode: Option<Episode>,
}

/// `N` environment copies of one actor on the domain's target task.
pub struct ActorCore {
    envs: Vec<ActorEnv>,
    /// The eps schedule: episodes of the run and eps of the first.
    episodes: u64,
    eps_start: f64,
    episodes_begun: u64,
    /// Episode numbers start after it ([`ActorCore::set_episode_base`]).
    episode_base: u64,
    prior_fallbacks: u64,
    /// Who chose each copy's selected action.
    sources: Vec<Source>,
    actions: Vec<[f64; ACTION_DIM]>,
    /// The prior request of this step's exploratory copies chosen in this call.
    asked: Asked,
    /// The greedy copies of this step and their noise, acted on while the prior answers.
    greedy: Vec<(usize, [f64; 2])>,
    /// Prior samples per exploratory step (1, or 1 + the shield's redraws).
    prior_candidates: usize,
    /// The model version of the prior's last answer (0 before one): the `prior_version` of an
    /// episode without prior samples.
    last_prior_version: u64,
    /// Two in flight: the next step's choice of the first half's copies, made at the end of
    /// the last call ...
    chosen: Vec<Option<Choice>>,
    /// ... and their prior request, sent then (`Some(None)`: no prior was connected).
    early: Asked,
    early_ticket: Option<Option<u64>>,
    /// Copies whose action waits for this call's prior answer.
    waiting: Vec<bool>,
    /// Steps taken so far in this call, by copy (handed out in copy order).
    stepped: Vec<Option<Acted>>,
}

/// One prior request: the states and seeds (a copy's candidates in a row), the copies that
/// asked, and the answers.
#[derive(Default)]
struct Asked {
    states: Vec<Point>,
    seeds: Vec<u64>,
    slots: Vec<usize>,
    answers: Vec<Action>,
}

impl Asked {
    fn clear(&mut self) {
        self.states.clear();
        self.seeds.clear();
        self.slots.clear();
    }

    /// Copy `copy` asks for its step's `candidates` samples at `state`.
    fn push(&mut self, copy: usize, state: Point, seed: u64, candidates: usize) {
        for k in 0..candidates {
            self.states.push(state);
            self.seeds.push(prior_candidate_seed(seed, k));
        }
        self.slots.push(copy);
    }

    /// Makes room for the answer: one action per state.
    fn size_answers(&mut self) {
        self.answers.clear();
        self.answers.resize(self.states.len(), [0.0; ACTION_DIM]);
    }
}

/// What every actor of a run shares: the run's identity and exploration parameters.
#[derive(Clone, Debug)]
pub struct ActorRun<'a> {
    pub domain: &'a Domain,
    pub method: Method,
    pub seed: u64,
    /// Episodes of the run (the eps schedule decays over them).
    pub episodes: u64,
    pub eps_start: f64,
    pub action_noise: f64,
    /// Shield the exploratory actions ([`crate::explore::shielded`]; a reference beyond the
    /// method): a shielded `cap` copy asks the prior for all its candidates at once.
    pub shield: bool,
}

impl ActorRun<'_> {
    /// Prior samples one exploratory step asks for: 1, or every shield candidate.
    pub fn prior_candidates(&self) -> usize {
        if self.shield {
            1 + SHIELD_REDRAWS
        } else {
            1
        }
    }
}

impl ActorCore {
    /// Actor `actor`'s `copies` environment copies. Copy `c`'s exploration stream is
    /// `(seed, Actor, c << 20 | actor)`, so copy 0 of actor 0 draws exactly what a solo run
    /// draws.
    pub fn new(actor: u32, copies: u32, run: &ActorRun) -> Self {
        let n = copies as usize;
        ActorCore {
            envs: (0..copies)
                .map(|copy| ActorEnv::new(actor, copy, run))
                .collect(),
            episodes: run.episodes,
            eps_start: run.eps_start,
            episodes_begun: 0,
            episode_base: 0,
            prior_fallbacks: 0,
            sources: Vec::with_capacity(n),
            actions: Vec::with_capacity(n),
            asked: Asked::default(),
            greedy: Vec::with_capacity(n),
            prior_candidates: run.prior_candidates(),
            last_prior_version: 0,
            chosen: vec![None; n],
            early: Asked::default(),
            early_ticket: None,
            waiting: Vec::with_capacity(n),
            stepped: Vec::with_capacity(n),
        }
    }

    /// Record every step of copy 0 in a trajectory CSV.
    pub fn record_to(&mut self, path: &Path) -> Result<()> {
        self.envs[0].recorder = Some(TrajectoryWriter::create(path)?);
        Ok(())
    }

    pub fn copies(&self) -> usize {
        self.envs.len()
    }

    /// Number this actor's episodes after `base` (the highest a predecessor of its id had
    /// delivered, so a restarted actor's (actor, episode) pairs stay unique). Before the first
    /// episode only; later calls are ignored.
    pub fn set_episode_base(&mut self, base: u64) {
        if self.episodes_begun == 0 {
            self.episode_base = base;
        }
    }

    /// Episodes this actor has begun.
    pub fn episodes_begun(&self) -> u64 {
        self.episodes_begun
    }

    /// Exploratory steps whose prior did not answer (they took the baseline's action).
    pub fn prior_fallbacks(&self) -> u64 {
        self.prior_fallbacks
    }

    /// Time the actor waited for rate-limiter credit, shared by the copies' current episodes.
    pub fn add_held(&mut self, seconds: f64) {
        let share = seconds / self.envs.len() as f64;
        for env in &mut self.envs {
            env.current.held_s += share;
        }
    }

    /// One step of every copy with `policy` (`policy_version` is recorded with the episodes
    /// it starts, `policy_updates` with the transitions): copies at an episode's start begin it
    /// with eps of the fleet-wide count of begun episodes (`begun_elsewhere` by other actors,
    /// as the learner's credit table tells it; 0 alone); the exploratory copies of method `cap`
    /// get their actions from `prior`. Appends one [`Acted`] per copy, in copy order, to
    /// `out`; returns how many exploratory steps fell back to the baseline's action.
    ///
    /// With [`SPLIT_COPIES`] copies or more and a prior that can hold two requests
    /// ([`PriorSource::in_flight`]), the first half's next choices are drawn and asked for as
    /// soon as those copies have stepped, so the prior samples them while this actor waits
    /// for, and steps, the rest, and while its caller works between two calls. Every copy
    /// draws from its own stream and a copy chosen early is one in mid-episode (its eps is
    /// fixed), so the choices, the episodes' numbers and every step are the same either way.
    pub fn act(
        &mut self,
        policy: &Mlp<f32>,
        policy_version: u64,
        begun_elsewhere: u64,
        policy_updates: u64,
        prior: &mut dyn PriorSource,
        out: &mut Vec<Acted>,
    ) -> Result<usize> {
        let split = self.envs.len() >= SPLIT_COPIES && prior.in_flight().is_some();
        if !split && self.early_ticket.is_some() {
            bail!("this actor was given another prior while a request to its first was in flight");
        }
        self.choose(policy_version, begun_elsewhere);
        if !split {
            let fell_back = self.ask_once(policy, prior)?;
            for i in 0..self.envs.len() {
                let acted = self.apply(i, policy_updates)?;
                out.push(acted);
            }
            return Ok(fell_back);
        }
        let prior = prior.in_flight().expect("checked above");
        self.act_split(policy, policy_updates, prior, out)
    }

    /// Begins the episodes of the copies at an episode's start, in copy order, and draws every
    /// copy's choice not drawn early; the exploratory `cap` copies among them go into
    /// `self.asked`.
    fn choose(&mut self, policy_version: u64, begun_elsewhere: u64) {
        for env in self.envs.iter_mut().filter(|e| e.env.steps == 0) {
            let k = begun_elsewhere + self.episodes_begun + 1;
            env.begin_episode(
                self.episode_base + self.episodes_begun + 1,
                episode_eps(k, self.episodes, self.eps_start),
                policy_version,
            );
            self.episodes_begun += 1;
        }
        self.sources.clear();
        self.actions.clear();
        self.asked.clear();
        self.greedy.clear();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let early = self.chosen[i].take();
            let choice = early.unwrap_or_else(|| env.choose());
            let action = match choice {
                // (computed while the prior answers: a pure function of state and noise)
                Choice::Greedy { noise } => {
                    self.greedy.push((i, noise));
                    [0.0; ACTION_DIM]
                }
                Choice::Uniform(a) => a,
                Choice::Prior { seed } => {
                    // (an early choice's request is in `self.early`)
                    if early.is_none() {
                        self.asked
                            .push(i, env.env.state, seed, self.prior_candidates);
                    }
                    fallback_action(seed)
                }
            };
            self.sources.push(choice.source());
            self.actions.push(action);
        }
    }

    /// The greedy copies' actions.
    fn act_greedy(&mut self, policy: &Mlp<f32>) {
        for &(i, noise) in &self.greedy {
            self.actions[i] = greedy_action(policy, self.envs[i].scaled_state(), noise);
        }
    }

    /// One request for every exploratory copy, the greedy actions computed while it is
    /// answered; returns the fallbacks.
    fn ask_once(&mut self, policy: &Mlp<f32>, prior: &mut dyn PriorSource) -> Result<usize> {
        if self.asked.slots.is_empty() {
            self.act_greedy(policy);
            return Ok(0);
        }
        let mut asked = std::mem::take(&mut self.asked);
        let (envs, actions, greedy) = (&self.envs, &mut self.actions, &self.greedy);
        let mut act_greedy = || {
            for &(i, noise) in greedy {
                actions[i] = greedy_action(policy, envs[i].scaled_state(), noise);
            }
        };
        asked.size_answers();
        let answered = prior.sample_overlapped(
            &asked.states,
            &asked.seeds,
            &mut asked.answers,
            &mut act_greedy,
        )?;
        let version = answered.then(|| prior.answered_version());
        let fell_back = self.settle(&asked, version);
        self.asked = asked;
        fell_back
    }

    /// Two requests in flight (see [`ActorCore::act`]).
    fn act_split(
        &mut self,
        policy: &Mlp<f32>,
        policy_updates: u64,
        prior: &mut dyn InFlightPrior,
        out: &mut Vec<Acted>,
    ) -> Result<usize> {
        let n = self.envs.len();
        let late_ticket = match self.asked.slots.is_empty() {
            true => None,
            false => Some(prior.send(&self.asked.states, &self.asked.seeds)?),
        };
        self.act_greedy(policy);
        let mut fell_back = 0;
        if let Some(ticket) = self.early_ticket.take() {
            fell_back += self.receive_and_settle(prior, ticket, |core| &mut core.early)?;
        }
        self.waiting.clear();
        self.waiting.resize(n, false);
        for &i in &self.asked.slots {
            self.waiting[i] = true;
        }
        self.stepped.clear();
        self.stepped.resize(n, None);
        for i in 0..n {
            if !self.waiting[i] {
                self.stepped[i] = Some(self.apply(i, policy_updates)?);
            }
        }
        // The first half's next step, asked for now: the prior samples it while the rest
        // waits and steps.
        self.early.clear();
        for i in (0..n / 2).filter(|&i| !self.waiting[i]) {
            let env = &mut self.envs[i];
            if env.env.steps == 0 {
                // (an episode's first choice waits for the call that begins it)
                continue;
            }
            let choice = env.choose();
            if let Choice::Prior { seed } = choice {
                self.early
                    .push(i, env.env.state, seed, self.prior_candidates);
            }
            self.chosen[i] = Some(choice);
        }
        if !self.early.slots.is_empty() {
            self.early_ticket = Some(prior.send(&self.early.states, &self.early.seeds)?);
        }
        if let Some(ticket) = late_ticket {
            fell_back += self.receive_and_settle(prior, ticket, |core| &mut core.asked)?;
        }
        for k in 0..self.asked.slots.len() {
            let i = self.asked.slots[k];
            self.stepped[i] = Some(self.apply(i, policy_updates)?);
        }
        out.extend(self.stepped.iter().flatten());
        Ok(fell_back)
    }

    /// [`receive`]s the answer to `ticket` into the request `which` picks (`self.early` or
    /// `self.asked`) and [`ActorCore::settle`]s it; returns how many of its steps fell back.
    fn receive_and_settle(
        &mut self,
        prior: &mut dyn InFlightPrior,
        ticket: Option<u64>,
        which: fn(&mut ActorCore) -> &mut Asked,
    ) -> Result<usize> {
        // (out of `self` while `settle` borrows it)
        let mut asked = std::mem::take(which(self));
        let fell_back =
            receive(prior, ticket, &mut asked).and_then(|version| self.settle(&asked, version));
        *which(self) = asked;
        fell_back
    }

    /// Takes the answer (`version`: the answering model's; `None`: no answer in time) to
    /// request `asked`; returns how many of its steps fell back.
    fn settle(&mut self, asked: &Asked, version: Option<u64>) -> Result<usize> {
        let Some(version) = version else {
            // No answer in time: these steps keep the baseline's action (drawn with the choice).
            for &i in &asked.slots {
                self.envs[i].current.prior_fallbacks += 1;
                self.sources[i] = Source::Fallback;
            }
            self.prior_fallbacks += asked.slots.len() as u64;
            return Ok(asked.slots.len());
        };
        if let Some(a) = asked
            .answers
            .iter()
            .find(|a| !a.iter().all(|x| x.is_finite()))
        {
            bail!("the prior answered a non-finite action {a:?}: its model is broken");
        }
        let c = self.prior_candidates;
        self.last_prior_version = version;
        for (k, &i) in asked.slots.iter().enumerate() {
            self.envs[i].prior_versions.count(version);
            let env = &self.envs[i];
            let mine = &asked.answers[k * c..(k + 1) * c];
            let shield = env.shield.then_some((&env.env.domain, env.env.state));
            self.actions[i] = shielded(shield, |j| mine[j]);
        }
        Ok(0)
    }

    /// Executes copy `i`'s selected action (chosen with the policy after `policy_updates`
    /// updates).
    fn apply(&mut self, i: usize, policy_updates: u64) -> Result<Acted> {
        let mut acted = self.envs[i].apply(self.actions[i], self.sources[i], policy_updates)?;
        if let Some(e) = acted.episode.as_mut().filter(|e| e.prior_version == 0) {
            e.prior_version = self.last_prior_version;
        }
        Ok(acted)
    }
}

/// The answer to `ticket` (`None`: no prior was connected) into `asked`'s answers.
fn receive(
    prior: &mut dyn InFlightPrior,
    ticket: Option<u64>,
    asked: &mut Asked,
) -> Result<Option<u64>> {
    match ticket {
        Some(t) => {
            asked.size_answers();
            prior.receive(t, &mut asked.answers)
        }
        None => Ok(None),
    }
}
/// One environment copy with its exploration stream and its current episode's counters.
struct ActorEnv {
    actor: u32,
    env: Env,
    explorer: Explorer,
    /// Shield the exploratory actions (the run's `shield`).
    shield: bool,
    eps: f64,
    /// Episodes finished by this copy.
    episodes_done: u64,
    current: Episode,
    /// Prior answers of the current episode by model version.
    prior_versions: VersionCounts,
    recorder: Option<TrajectoryWriter>,
}

/// How many prior answers each model version gave (versions only change by a swap, so a few).
#[derive(Debug, Default)]
struct VersionCounts(Vec<(u64, u32)>);

impl VersionCounts {
    fn count(&mut self, version: u64) {
        match self.0.iter_mut().find(|(v, _)| *v == version) {
            Some((_, n)) => *n += 1,
            None => self.0.push((version, 1)),
        }
    }

    /// The version of most answers, the newer on a tie; 0 without answers.
    fn most(&self) -> u64 {
        self.0
            .iter()
            .max_by_key(|(v, n)| (*n, *v))
            .map_or(0, |(v, _)| *v)
    }
}

impl ActorEnv {
    fn new(actor: u32, copy: u32, run: &ActorRun) -> Self {
        let index = ((copy as u64) << 20) | actor as u64;
        let explorer = Explorer::new(
            run.method,
            run.action_noise,
            stream(run.seed, Purpose::Actor, index),
        );
        let mut env = Env::target(run.domain);
        env.reset();
        ActorEnv {
            actor,
            env,
            explorer,
            shield: run.shield,
            eps: 0.0,
            episodes_done: 0,
            current: blank_episode(actor, 1),
            prior_versions: VersionCounts::default(),
            recorder: None,
        }
    }

    fn begin_episode(&mut self, number: u64, eps: f64, policy_version: u64) {
        self.eps = eps;
        self.current = blank_episode(self.actor, number);
        self.current.eps = eps;
        self.current.policy_version = policy_version;
        self.prior_versions = VersionCounts::default();
    }

    /// The next step's choice.
    fn choose(&mut self) -> Choice {
        // The shield looks ahead with the domain's own step from the current state.
        let shield = self.shield.then_some((&self.env.domain, self.env.state));
        self.explorer.choose(self.eps, shield)
    }

    fn scaled_state(&self) -> [f32; 2] {
        self.env.domain.scale_state(self.env.state)
    }

    /// Executes `action`; when the episode ends, returns it and resets the environment.
    fn apply(&mut self, action: [f64; 2], source: Source, policy_updates: u64) -> Result<Acted> {
        let step_index = self.env.steps;
        let step = self
            .env
            .step(action)
            .map_err(|e| anyhow::anyhow!("actor {}: {e}", self.actor))?;
        if let Some(rec) = &mut self.recorder {
            rec.write(self.episodes_done + 1, step_index, &step, source)?;
        }
        let explored = source.explored();
        self.tally(&step, explored);
        let transition = transition(&step, explored, policy_updates);
        if !step.done() {
            return Ok(Acted {
                transition,
                episode: None,
            });
        }
        self.episodes_done += 1;
        self.current.reached_goal = step.terminated as u32;
        self.current.prior_version = self.prior_versions.most();
        self.env.reset();
        Ok(Acted {
            transition,
            episode: Some(self.current),
        })
    }

    fn tally(&mut self, step: &Step, explored: bool) {
        let e = &mut self.current;
        e.ret += step.reward;
        e.length += 1;
        e.collisions += step.collision as u32;
        e.pothole_visits += step.pothole_visit as u32;
        e.safety += step.safety();
        if explored {
            e.explore_steps += 1;
            e.explore_safety += step.safety();
        }
    }
}

/// A step in the learner's precision (raw coordinates in f32).
fn transition(step: &Step, explored: bool, policy_updates: u64) -> Transition {
    let f = |p: Point| [p[0] as f32, p[1] as f32];
    Transition {
        state: f(step.state),
        action: f(step.action),
        reward: step.reward as f32,
        next_state: f(step.next_state),
        terminated: step.terminated as u8,
        truncated: step.truncated as u8,
        explored: explored as u8,
        safety: step.safety() as u8,
        policy_updates: policy_updates.min(u32::MAX as u64) as u32,
    }
}

#[cfg(test)]
mod tests {
    use super::VersionCounts;

    #[test]
    fn the_version_of_most_answers_wins_and_a_tie_goes_to_the_newer() {
        let mut c = VersionCounts::default();
        assert_eq!(c.most(), 0);
        for v in [1, 1, 2] {
            c.count(v);
        }
        assert_eq!(c.most(), 1);
        c.count(2);
        assert_eq!(c.most(), 2);
        c.count(1);
        assert_eq!(c.most(), 1);
    }
}
