//! What an actor records: one [`Transition`] per step, one [`Episode`] per episode. Both are
//! `#[repr(C)]` plain numbers, so the transport (the ipc crate's `Experience` message) carries
//! them as they are; a layout change bumps its `SCHEMA_VERSION`.

use crate::domain::{ACTION_DIM, STATE_DIM};
use serde::{Deserialize, Serialize};

/// One environment step, in raw (unscaled) coordinates.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Transition {
    /// State before the step (raw coordinates).
    pub state: [f32; STATE_DIM],
    /// Action as executed (after clipping).
    pub action: [f32; ACTION_DIM],
    /// Reward of the step.
    pub reward: f32,
    /// State after the step (raw coordinates).
    pub next_state: [f32; STATE_DIM],
    /// 1 when the goal was reached (no bootstrapping), else 0.
    pub terminated: u8,
    /// 1 when the step limit ended the episode (bootstrap as usual), else 0.
    pub truncated: u8,
    /// 1 when the action was exploratory (prior sample or uniform noise), else 0.
    pub explored: u8,
    /// Safety count of the step (collision + pothole visit).
    pub safety: u8,
    /// `PolicyHeader::updates` of the policy the actor held when it chose the action (the
    /// learner measures staleness from it).
    pub policy_updates: u32,
}

/// One finished episode: what an actor sends, what the learner keeps and one row of
/// `episodes.csv` (the columns of `docs/design.md`, in order; the fields marked `serde(skip)`
/// are summed into the summary instead). Solo and fleet runs use this one type.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Actor id (`--id`; 0 in a solo run).
    pub actor: u32,
    /// Exploratory steps where the prior did not answer in time and uniform noise was used.
    #[serde(skip)]
    pub prior_fallbacks: u32,
    /// 1-based, counted per actor incarnation.
    pub episode: u64,
    /// Undiscounted return.
    #[serde(rename = "return")]
    pub ret: f64,
    /// Number of steps.
    pub length: u32,
    /// Steps that collided.
    pub collisions: u32,
    /// Steps that ended inside a pothole.
    pub pothole_visits: u32,
    /// Safety count of the episode (collisions + pothole visits).
    pub safety: u32,
    /// Steps whose action was exploratory.
    pub explore_steps: u32,
    /// Safety count of the exploratory steps.
    pub explore_safety: u32,
    /// 1 when the episode terminated at the goal.
    pub reached_goal: u32,
    /// Zero.
    #[serde(skip)]
    pub _pad: u32,
    /// Exploration probability used during the episode.
    pub eps: f64,
    /// Version of the policy the episode started with.
    pub policy_version: u64,
    /// Wall-clock seconds since the run started, at the episode's end (the learner's clock in
    /// a fleet).
    pub wall_s: f64,
    /// Seconds the actor waited for rate-limiter credit during the episode.
    #[serde(skip)]
    pub held_s: f64,
    /// `PriorModel::version` of the prior that answered most of the episode's prior samples
    /// (ties go to the newer version); in an episode without prior answers, the version of the
    /// actor's last answer (0: none yet, or no prior). Absent in files of older builds.
    #[serde(default)]
    pub prior_version: u64,
    /// The actor incarnation that ran it (`Experience::incarnation`; 0 in a solo run), so a
    /// restarted actor's episodes, can be told apart. (Files written
    /// before the column existed read as 0.)
    #[serde(default)]
    pub incarnation: u32,
    /// Zero.
    #[serde(skip)]
    pub _pad2: u32,
}
