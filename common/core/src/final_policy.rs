//! `DIR/policy.bin`: a finished run's final actor network with the domain and task it was
//! trained on, written by `learner --solo` and by a fleet's learner when the run ends, read by
//! `learner export-expert` (the greedy trajectory that may become expert data).

use crate::domain::{clip_action, Domain, Env, Point};
use crate::nn::Mlp;
use crate::prior_model::ExpertData;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The framed file's kind tag and format version (see [`crate::files`]).
pub const POLICY_KIND: &str = "policy";
pub const POLICY_FILE_VERSION: u32 = 1;

/// The policy file's name in a run folder.
pub const POLICY_FILE: &str = "policy.bin";

/// A run's final greedy policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FinalPolicy {
    /// The run's domain; its `task` is the task the policy learned.
    pub domain: Domain,
    /// The DDPG actor network `mu(scaled state)`.
    pub actor: Mlp<f32>,
    pub method: String,
    pub seed: u64,
    /// Gradient updates behind the network.
    pub updates: u64,
}

/// The greedy trajectory of a policy from its task's start, as the environment executed it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GreedyTrajectory {
    pub states: Vec<Point>,
    /// The actions as executed (clipped to the action box).
    pub actions: Vec<[f64; 2]>,
    pub reached_goal: bool,
    /// Collisions plus pothole visits over the trajectory.
    pub safety: u32,
}

impl GreedyTrajectory {
    /// The method's expert criterion: the goal reached with safety count 0.
    pub fn is_expert(&self) -> bool {
        self.reached_goal && self.safety == 0
    }

    /// The pairs as expert data, every pair of task `task`.
    pub fn expert_data(&self, task: u32) -> ExpertData {
        let mut d = ExpertData::default();
        for (s, a) in self.states.iter().zip(&self.actions) {
            d.push(task, *s, *a);
        }
        d
    }
}

impl FinalPolicy {
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::files::save(path, POLICY_KIND, POLICY_FILE_VERSION, self)
            .with_context(|| format!("saving the final policy {}", path.display()))
    }

    /// Read a policy file; a truncated, corrupted or foreign file is refused naming it.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| {
            format!(
                "cannot read {} (a run folder holds policy.bin once its run has finished)",
                path.display()
            )
        })?;
        crate::files::decode(
            &bytes,
            POLICY_KIND,
            POLICY_FILE_VERSION,
            &path.display().to_string(),
        )
    }

    /// The greedy policy (no noise) from the task's start until the goal or the step limit.
    pub fn greedy_trajectory(&self) -> Result<GreedyTrajectory> {
        // The domain's step cost is the speed of a measurement, not of this replay.
        let mut domain = self.domain.clone();
        domain.step_cost = crate::step_cost::StepCost::NONE;
        greedy_rollout(&self.actor, &domain, &mut Env::target(&domain))
    }
}

/// `actor`'s greedy policy (no noise) in `env` from its reset until the goal or the step
/// limit; `domain` scales the states as in training. The one greedy rollout: the finished
/// policy's trajectory and `prior collect`'s DDPG experts (prior/src/collect.rs) both use it.
pub fn greedy_rollout(
    actor: &Mlp<f32>,
    domain: &Domain,
    env: &mut Env,
) -> Result<GreedyTrajectory> {
    let mut t = GreedyTrajectory::default();
    let mut s = env.reset();
    loop {
        let a = greedy_action(actor, domain.scale_state(s), [0.0, 0.0]);
        let step = env.step(a)?;
        t.states.push(step.state);
        t.actions.push(step.action);
        t.safety += step.safety();
        s = step.next_state;
        if step.done() {
            t.reached_goal = step.terminated;
            return Ok(t);
        }
    }
}

/// The greedy action `clip(mu(s) + noise)` of an actor network.
pub fn greedy_action(actor: &Mlp<f32>, scaled_state: [f32; 2], noise: [f64; 2]) -> [f64; 2] {
    let a = crate::ddpg::act_with(actor, scaled_state);
    clip_action([a[0] as f64 + noise[0], a[1] as f64 + noise[1]])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(domain: Domain) -> FinalPolicy {
        let cfg = crate::ddpg::DdpgConfig::default();
        FinalPolicy {
            domain,
            actor: crate::ddpg::new_actor(&cfg),
            method: "ddpg".into(),
            seed: 3,
            updates: 0,
        }
    }

    #[test]
    fn round_trip_and_the_greedy_trajectory_replays_through_the_environment() {
        let dir = tempfile::tempdir().unwrap();
        let p = policy(Domain::pothole());
        let path = dir.path().join(POLICY_FILE);
        p.save(&path).unwrap();
        assert_eq!(FinalPolicy::load(&path).unwrap(), p);
        let t = p.greedy_trajectory().unwrap();
        // Replayed step by step from the start, every pair is what the environment did.
        let mut env = Env::target(&p.domain);
        let mut safety = 0;
        for (s, a) in t.states.iter().zip(&t.actions) {
            assert_eq!(env.state, *s);
            safety += env.step(*a).unwrap().safety();
        }
        assert_eq!(safety, t.safety);
        assert!(t.states.len() <= p.domain.max_steps as usize);
        assert_eq!(t.is_expert(), t.reached_goal && t.safety == 0);
        let d = t.expert_data(7);
        assert_eq!(d.len(), t.states.len());
        assert!(d.task.iter().all(|&k| k == 7));
        // A truncated file is refused with its name.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let e = format!("{:#}", FinalPolicy::load(&path).unwrap_err());
        assert!(e.contains("policy.bin") && e.contains("truncated"), "{e}");
    }
}
