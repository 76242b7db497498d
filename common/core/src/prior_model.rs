//! The exploration prior as a file, and the expert data it is trained on.
//!
//! - [`ExpertData`]: the expert CSV `task,sx,sy,ax,ay` of docs/design.md (raw coordinates), read with
//!   every row checked (missing column, non-number, NaN/inf, action outside `[-1, 1]^2`); the
//!   optional columns `gx,gy` record each pair's goal (what a goal-conditioned prior is trained on).
//! - `PriorModel` (below): a trained mixture density network together with the domain it was
//!   trained for, shared by `prior` (train / sample / serve) and the learner (`--method cap`).

use crate::domain::{Domain, Point};
use crate::mdn::{Mdn, MdnConfig, SampleWorkspace};
use anyhow::{bail, Context, Result};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The expert-data header (`docs/design.md`).
pub const EXPERT_HEADER: [&str; 5] = ["task", "sx", "sy", "ax", "ay"];

/// The optional goal columns of the expert CSV (both or neither).
pub const GOAL_COLUMNS: [&str; 2] = ["gx", "gy"];

/// One row of the expert CSV (the fields are [`EXPERT_HEADER`], then the optional
/// [`GOAL_COLUMNS`]; data without goals is written without them, as before).
#[derive(Debug, Serialize, Deserialize)]
struct ExpertRow {
    task: u32,
    sx: f64,
    sy: f64,
    ax: f64,
    ay: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gx: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gy: Option<f64>,
}

/// A CSV file of `kind` (for errors: "expert data", "states") with a header line that has every
/// column of `need` (by name, any order, others ignored), and that header; a missing column is
/// refused naming the file and `header_hint`.
pub fn csv_with_columns(
    path: &Path,
    kind: &str,
    need: &[&str],
    header_hint: &str,
) -> Result<(csv::Reader<std::fs::File>, csv::StringRecord)> {
    let what = path.display();
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("cannot read {kind} {what}"))?;
    let headers = reader
        .headers()
        .with_context(|| format!("{what}: cannot read the header line"))?
        .clone();
    if let Some(name) = need.iter().find(|n| !headers.iter().any(|h| h == **n)) {
        bail!("{what}: missing column `{name}` ({header_hint})");
    }
    Ok((reader, headers))
}

/// A CSV row that does not deserialise, as one line naming the file, the line and, where the
/// reader tells it, the column and what it must be.
pub fn csv_row_error(
    what: &dyn std::fmt::Display,
    line: usize,
    headers: &csv::StringRecord,
    e: csv::Error,
) -> anyhow::Error {
    match e.kind() {
        csv::ErrorKind::Deserialize { err, .. } => {
            let column = err
                .field()
                .and_then(|i| headers.get(i as usize))
                .unwrap_or("a value");
            let must = match err.kind() {
                csv::DeserializeErrorKind::ParseInt(_) => "a non-negative integer",
                csv::DeserializeErrorKind::ParseFloat(_) => "a number",
                _ => "a value of its column's type",
            };
            anyhow::anyhow!("{what}: line {line}: `{column}` is not {must} ({err})")
        }
        csv::ErrorKind::UnequalLengths {
            len, expected_len, ..
        } => anyhow::anyhow!("{what}: line {line} has {len} fields, the header {expected_len}"),
        _ => anyhow::anyhow!("{what}: line {line} is not valid CSV: {e}"),
    }
}

/// Expert state-action pairs in raw coordinates; `task[i]` identifies the trajectory / task the
/// pair came from (0 for the scripted cross expert, which has no tasks). `goals` is empty, or
/// holds each pair's goal (raw coordinates; the CSV's `gx,gy`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExpertData {
    pub task: Vec<u32>,
    pub states: Vec<[f64; 2]>,
    pub actions: Vec<[f64; 2]>,
    pub goals: Vec<[f64; 2]>,
}

impl ExpertData {
    pub fn len(&self) -> usize {
        self.states.len()
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// Appends a pair without a goal (data whose pairs all have none).
    pub fn push(&mut self, task: u32, state: [f64; 2], action: [f64; 2]) {
        debug_assert!(
            self.goals.is_empty(),
            "a pair without a goal in goal-labelled data"
        );
        self.task.push(task);
        self.states.push(state);
        self.actions.push(action);
    }

    /// Appends a pair with the goal its expert was heading for (data whose pairs all have one).
    pub fn push_toward(&mut self, task: u32, state: [f64; 2], action: [f64; 2], goal: [f64; 2]) {
        debug_assert_eq!(
            self.goals.len(),
            self.len(),
            "a goal-labelled pair in data without goals"
        );
        self.task.push(task);
        self.states.push(state);
        self.actions.push(action);
        self.goals.push(goal);
    }

    /// Whether every pair records its goal (the CSV has `gx,gy`).
    pub fn has_goals(&self) -> bool {
        !self.is_empty() && self.goals.len() == self.len()
    }

    /// A stable hash of the data's numbers (models record it): FNV-1a over the little-endian
    /// bytes of every (task, sx, sy, ax, ay) in order, then every (gx, gy) when there are goals
    /// (data without goals hashes as before they existed).
    pub fn hash(&self) -> u64 {
        let mut bytes = Vec::with_capacity(self.len() * 52);
        for i in 0..self.len() {
            bytes.extend_from_slice(&self.task[i].to_le_bytes());
            for v in self.states[i].iter().chain(&self.actions[i]) {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        for v in self.goals.iter().flatten() {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        crate::files::fnv1a(&bytes)
    }

    /// Write the expert CSV (`docs/design.md`, header `task,sx,sy,ax,ay`, then `gx,gy` when
    /// the pairs have goals) crash-consistently.
    pub fn write_csv(&self, path: &Path) -> Result<()> {
        let mut out = csv::Writer::from_writer(Vec::with_capacity(self.len() * 56 + 32));
        let goals = self.has_goals();
        for i in 0..self.len() {
            let ([sx, sy], [ax, ay]) = (self.states[i], self.actions[i]);
            let task = self.task[i];
            let (gx, gy) = match goals {
                true => (Some(self.goals[i][0]), Some(self.goals[i][1])),
                false => (None, None),
            };
            out.serialize(ExpertRow {
                task,
                sx,
                sy,
                ax,
                ay,
                gx,
                gy,
            })?;
        }
        let bytes = out.into_inner().context("writing expert data")?;
        crate::files::write_atomic(path, &bytes)
            .with_context(|| format!("writing expert data {}", path.display()))
    }

    /// Read the expert CSV. Columns are found by name (any order, extra columns ignored);
    /// a missing column, an unparsable or non-finite number, or an action outside `[-1, 1]^2`
    /// is refused with the file and the line number. `gx,gy` are optional: both or neither,
    /// and with them every row has a goal.
    pub fn read_csv(path: &Path) -> Result<Self> {
        let what = path.display();
        let hint = format!("the header must be {}", EXPERT_HEADER.join(","));
        let (mut reader, headers) = csv_with_columns(path, "expert data", &EXPERT_HEADER, &hint)?;
        let has = |n: &str| headers.iter().any(|h| h == n);
        let goals = match (has(GOAL_COLUMNS[0]), has(GOAL_COLUMNS[1])) {
            (true, true) => true,
            (false, false) => false,
            _ => bail!("{what}: the goal columns `gx,gy` come together: give both or neither"),
        };
        let mut data = ExpertData::default();
        for (row, record) in reader.deserialize::<ExpertRow>().enumerate() {
            let line = row + 2;
            let r = record.map_err(|e| csv_row_error(&what, line, &headers, e))?;
            for (name, x) in [("sx", r.sx), ("sy", r.sy), ("ax", r.ax), ("ay", r.ay)] {
                if !x.is_finite() {
                    bail!("{what}: line {line}: `{name}` is {x}, values must be finite");
                }
            }
            for (name, x) in [("ax", r.ax), ("ay", r.ay)] {
                if !(-1.0..=1.0).contains(&x) {
                    bail!("{what}: line {line}: action `{name}` = {x} is outside the action box [-1, 1]");
                }
            }
            if !goals {
                data.push(r.task, [r.sx, r.sy], [r.ax, r.ay]);
                continue;
            }
            let (Some(gx), Some(gy)) = (r.gx, r.gy) else {
                bail!("{what}: line {line}: the goal `gx,gy` is empty; a file with goal columns gives every pair its goal");
            };
            if !(gx.is_finite() && gy.is_finite()) {
                bail!("{what}: line {line}: the goal ({gx}, {gy}) must be finite");
            }
            data.push_toward(r.task, [r.sx, r.sy], [r.ax, r.ay], [gx, gy]);
        }
        if data.is_empty() {
            bail!("{what} holds no expert pairs (only a header)");
        }
        Ok(data)
    }
}

/// `read_expert_csv(path)`: [`ExpertData::read_csv`].
pub fn read_expert_csv(path: &Path) -> Result<ExpertData> {
    ExpertData::read_csv(path)
}

/// The framed file's kind tag and format version (see [`crate::files`]).
pub const PRIOR_KIND: &str = "mdnprior";
/// Version 2 added the model's own version and the data files it was trained on, version 3
/// the input features and the gate (docs/portable.md); an older file is refused with one line
/// saying to retrain it.
pub const PRIOR_VERSION: u32 = 3;

/// What the network takes besides an optional goal: the scaled position (the method's), or
/// the perception features of the state in the layout it runs on (a portable prior).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub enum Features {
    #[default]
    Position,
    Perception(crate::perception::Spec),
}

/// One expert CSV a model was trained on: its name, pair count and [`ExpertData::hash`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DataSource {
    /// The file's name (no folder: the fingerprint, not the location, identifies the data).
    pub name: String,
    pub pairs: usize,
    pub hash: u64,
}

/// How the prior was trained (recorded in the model file, printed by `prior train`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainInfo {
    /// Architecture and optimiser settings (K, hidden layers and width, Adam, batch, epochs, patience).
    pub config: MdnConfig,
    /// Seed of the split, the initialisation and the minibatch order.
    pub seed: u64,
    /// Fraction of the pairs held out as the test set.
    pub test_fraction: f64,
    pub train_pairs: usize,
    pub test_pairs: usize,
    pub epochs_run: usize,
    /// The epoch whose weights were kept (best test NLL).
    pub best_epoch: usize,
    /// Mean NLL of the kept weights on the train and the test split.
    pub train_nll: f64,
    pub test_nll: f64,
    pub wall_s: f64,
}

/// A trained prior: the MDN and the domain whose state scaling it was trained with.
///
/// The network sees `domain.scale_state(raw_state)`; [`PriorModel::sample`] does the scaling
/// and clips the sampled action to the action box `[-1, 1]^2` (a Gaussian mixture has
/// unbounded support; the environment would clip it anyway, and the clip makes the returned
/// action exactly what is executed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PriorModel {
    pub domain: Domain,
    pub mdn: Mdn,
    /// State and action dimensions (2 and 2 for both domains).
    pub state_dim: usize,
    pub action_dim: usize,
    /// [`ExpertData::hash`] of the training data, and its number of pairs.
    pub data_hash: u64,
    pub data_pairs: usize,
    /// `mdn.body.arch_hash()` at save time.
    pub arch_hash: u64,
    pub train: TrainInfo,
    /// The goal a goal-conditioned model (network input `2 * state_dim`: the scaled state,
    /// then the scaled goal) is asked toward; not in the file: a loaded conditioned model is
    /// asked toward its domain's target goal until [`PriorModel::toward`] sets the run's.
    #[serde(skip)]
    pub goal: Option<Point>,
    /// The model's version: 1 when trained from scratch, one more than its `--init` model's
    /// when training continued from one. Prior answers carry it; episodes record it.
    pub version: u64,
    /// The expert files of the training data, in order (their concatenation has `data_hash`).
    pub data_sources: Vec<DataSource>,
    /// `data_hash` of the `--init` model this one continued from (None: from scratch).
    pub init_data_hash: Option<u64>,
    /// The network's input features. A perception model's `domain` is the layout it is run
    /// on: the first source when saved, the run's domain once loaded for it
    /// ([`PriorModel::load_for`], [`PriorModel::adopt`]).
    pub features: Features,
    /// `cap-gated`'s gate over the training inputs (`prior train --gate`; None: ungated).
    pub gate: Option<crate::gate::Gate>,
}

pub use crate::seed::derive_seed;

/// A network sample in the action box.
fn clip(a: [f32; 2]) -> [f64; 2] {
    crate::domain::clip_action([a[0] as f64, a[1] as f64])
}

impl PriorModel {
    /// Write the model crash-consistently (framed bincode: magic, kind, version, CRC).
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::files::save(path, PRIOR_KIND, PRIOR_VERSION, self)
            .with_context(|| format!("saving prior model {}", path.display()))
    }

    /// Read a model; a truncated, corrupted, foreign or inconsistent file is refused with an
    /// error naming it.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::decode(&bytes, &path.display().to_string())
    }

    /// [`PriorModel::load`] from bytes; `what` names the source in errors. Never panics, whatever
    /// the bytes.
    pub fn decode(bytes: &[u8], what: &str) -> Result<Self> {
        if let Some(found) = crate::files::format_version(bytes, PRIOR_KIND) {
            if found < PRIOR_VERSION {
                bail!("{what} is a prior of format version {found} (before model versions, data fingerprints and input features); retrain it with this build's `prior train`");
            }
        }
        let mut m: PriorModel = crate::files::decode(bytes, PRIOR_KIND, PRIOR_VERSION, what)?;
        m.check_features(what)?;
        // The network sees the state, or the state and the goal (a goal-conditioned prior),
        // or the perception features.
        let position = m.features == Features::Position
            && (m.mdn.input_dim == m.state_dim || m.mdn.input_dim == 2 * m.state_dim);
        let perception = m.perception() && m.mdn.input_dim == crate::perception::DIM;
        if m.state_dim != 2
            || m.action_dim != 2
            || !(position || perception)
            || m.mdn.action_dim != m.action_dim
        {
            bail!(
                "{what}: the prior is built for state dim {} / action dim {} (network {} -> {}), this build uses 2 (or 2 + a goal of 2, or 18 perception features) -> 2",
                m.state_dim,
                m.action_dim,
                m.mdn.input_dim,
                m.mdn.action_dim
            );
        }
        if m.mdn.components != m.train.config.components {
            bail!(
                "{what} is inconsistent: network has {} components, its record says {}",
                m.mdn.components,
                m.train.config.components
            );
        }
        if m.mdn.body.arch_hash() != m.arch_hash {
            bail!("{what} is inconsistent: the network's architecture hash differs from the recorded one");
        }
        m.goal = m.goal_conditioned().then_some(m.domain.task.goal);
        Ok(m)
    }

    /// Whether the network takes a goal (`p(a | s, g)`, trained with `prior train
    /// --goal-conditioned`): the model file's network input is the state and the goal.
    pub fn goal_conditioned(&self) -> bool {
        self.features == Features::Position && self.mdn.input_dim == 2 * self.state_dim
    }

    /// Whether the network takes perception features (a portable prior, `prior train
    /// --perception`).
    pub fn perception(&self) -> bool {
        matches!(self.features, Features::Perception(_))
    }

    /// Refuses perception features other than this build's, and a gate of another input size.
    fn check_features(&self, what: &str) -> Result<()> {
        if let Features::Perception(spec) = self.features {
            let build = crate::perception::Spec::BUILD;
            if spec != build {
                bail!(
                    "{what} takes perception features of {} rays to range {}, this build computes {} rays to range {}: retrain it with this build's `prior train --perception`",
                    spec.rays, spec.range, build.rays, build.range
                );
            }
        }
        if let Some(g) = &self.gate {
            if g.dim != self.mdn.input_dim || g.inputs.len() % g.dim.max(1) != 0 || g.full == 0 {
                bail!("{what} is inconsistent: its gate's inputs do not match the network's input size");
            }
        }
        Ok(())
    }

    /// A perception model runs on `domain` (its features are computed there); returns whether
    /// it was one. A position model is left as it is.
    pub fn adopt(&mut self, domain: &Domain) -> bool {
        if self.perception() {
            self.domain = domain.clone();
        }
        self.perception()
    }

    /// This model asked toward `goal` (the run's target goal, or `None` for a run that gives
    /// none): a goal-conditioned model without a goal, or a goal for a model without one, is
    /// refused naming `what` (the model's file) and the fix.
    pub fn toward(mut self, goal: Option<Point>, what: &str) -> Result<Self> {
        match (self.goal_conditioned(), goal) {
            (true, None) => bail!(
                "{what} is a goal-conditioned prior p(a | s, g): give the run the target task's goal (`--prior-goal`, arm cap-goal), or use a prior trained without --goal-conditioned"
            ),
            (false, Some(_)) => bail!(
                "{what} is not goal-conditioned: `--prior-goal` needs a prior trained with `prior train --goal-conditioned` on goal-labelled data"
            ),
            _ => {}
        }
        self.goal = goal;
        Ok(self)
    }

    /// [`PriorModel::load`], refusing a model trained for another domain than `domain` unless
    /// `allow_mismatch` (then a warning is logged and the model keeps using the state scaling
    /// of the domain it was trained for).
    pub fn load_for(path: &Path, domain: &Domain, allow_mismatch: bool) -> Result<Self> {
        let mut m = Self::load(path)?;
        // A portable prior senses the run's layout: any domain is its own.
        if m.adopt(domain) {
            return Ok(m);
        }
        // Another task of the same environment is the same domain to a prior.
        if !m.domain.same_environment(domain) {
            let what = describe_difference(&m.domain, domain);
            if !allow_mismatch {
                bail!(
                    "{} was trained for another domain ({what}); give the matching --domain, or pass --allow-domain-mismatch to use it anyway",
                    path.display()
                );
            }
            tracing::warn!(
                "{} was trained for another domain ({what}); used anyway (--allow-domain-mismatch)",
                path.display()
            );
        }
        Ok(m)
    }

    /// The network's input for a raw state: the scaled state, and for a goal-conditioned model
    /// the scaled [`PriorModel::goal`] (the state's scaling).
    pub fn input(&self, raw_state: Point) -> Vec<f32> {
        let mut x = Vec::with_capacity(self.mdn.input_dim);
        self.input_into(raw_state, self.goal, &mut x);
        x
    }

    /// Appends the network's input for `raw_state` toward `goal` to `xs` (the prior server
    /// gives each request's own goal); a conditioned model without a goal is asked toward its
    /// domain's target goal, a goal for an unconditioned model is ignored (callers check the
    /// match first: [`PriorModel::toward`]).
    pub fn input_into(&self, raw_state: Point, goal: Option<Point>, xs: &mut Vec<f32>) {
        if self.perception() {
            crate::perception::push_features(&self.domain, raw_state, xs);
            return;
        }
        xs.extend(self.domain.scale_state(raw_state));
        if self.goal_conditioned() {
            xs.extend(
                self.domain
                    .scale_state(goal.unwrap_or(self.domain.task.goal)),
            );
        }
    }

    /// One exploratory action at a raw state: a pure function of (model, goal, state, seed);
    /// the sample is clipped to `[-1, 1]^2`.
    pub fn sample(&self, raw_state: Point, seed: u64) -> [f64; 2] {
        let x = self.input(raw_state);
        let a = self.mdn.sample(&x, seed);
        self.gated(&x, seed, clip([a[0], a[1]]))
    }

    /// The answer of a gated model (`cap-gated`, `crate::gate`) for input `x`: the prior's
    /// `sample` with probability `w(x)`, else a uniform action; an ungated model's is `sample`.
    fn gated(&self, x: &[f32], seed: u64, sample: [f64; 2]) -> [f64; 2] {
        match &self.gate {
            None => sample,
            Some(g) => crate::gate::Gate::choose(g.weight(x), seed, sample),
        }
    }

    /// The gate's weight `w(s)` at a raw state (1 for an ungated model).
    pub fn gate_weight(&self, raw_state: Point) -> f64 {
        self.gate
            .as_ref()
            .map_or(1.0, |g| g.weight(&self.input(raw_state)))
    }

    /// One action per state (`seeds[i]` for `raw_states[i]`) from one batched forward pass;
    /// identical to [`PriorModel::sample`] per state.
    pub fn sample_batch(&self, raw_states: &[Point], seeds: &[u64]) -> Vec<[f64; 2]> {
        assert_eq!(raw_states.len(), seeds.len(), "one seed per state");
        let mut xs = Vec::with_capacity(self.mdn.input_dim * raw_states.len());
        for s in raw_states {
            self.input_into(*s, self.goal, &mut xs);
        }
        self.sample_inputs(&xs, seeds)
    }

    /// One action per network input (`xs` holds `seeds.len()` inputs of
    /// [`PriorModel::input_into`]) from one batched forward pass, clipped to the action box.
    pub fn sample_inputs(&self, xs: &[f32], seeds: &[u64]) -> Vec<[f64; 2]> {
        let mut out = vec![0f32; 2 * seeds.len()];
        self.mdn
            .sample_batch_into(xs, seeds, &mut out, &mut SampleWorkspace::default());
        let d = self.mdn.input_dim;
        // A batch often repeats one state (safety maps): its gate weight is counted once.
        let mut last: Option<(&[f32], f64)> = None;
        out.chunks_exact(2)
            .zip(xs.chunks_exact(d))
            .zip(seeds)
            .map(|((c, x), &seed)| {
                let a = clip([c[0], c[1]]);
                let Some(g) = &self.gate else { return a };
                let w = match last {
                    Some((px, w)) if px == x => w,
                    _ => g.weight(x),
                };
                last = Some((x, w));
                crate::gate::Gate::choose(w, seed, a)
            })
            .collect()
    }

    /// `log p(action | raw_state)` of the (unclipped) mixture.
    pub fn log_density(&self, raw_state: Point, action: [f64; 2]) -> f64 {
        self.log_density_toward(raw_state, self.goal, action)
    }

    /// [`PriorModel::log_density`] toward `goal` (a goal-conditioned model; `None`: its domain's
    /// target goal; ignored by a model without one, see [`PriorModel::input_into`]).
    pub fn log_density_toward(
        &self,
        raw_state: Point,
        goal: Option<Point>,
        action: [f64; 2],
    ) -> f64 {
        let mut x = Vec::with_capacity(self.mdn.input_dim);
        self.input_into(raw_state, goal, &mut x);
        self.mdn
            .log_density(&x, &[action[0] as f32, action[1] as f32])
    }

    /// The mixture at a raw state: `(weights, means, covariances)`.
    pub fn mixture(&self, raw_state: Point) -> (Vec<f64>, Vec<Vec<f64>>, Vec<DMatrix<f64>>) {
        self.mixture_toward(raw_state, self.goal)
    }

    /// [`PriorModel::mixture`] toward `goal` (as [`PriorModel::log_density_toward`]).
    pub fn mixture_toward(
        &self,
        raw_state: Point,
        goal: Option<Point>,
    ) -> (Vec<f64>, Vec<Vec<f64>>, Vec<DMatrix<f64>>) {
        let mut x = Vec::with_capacity(self.mdn.input_dim);
        self.input_into(raw_state, goal, &mut x);
        self.mdn.mixture(&x)
    }

    /// The model file's bytes: what [`PriorModel::save`] writes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        crate::files::encode(PRIOR_KIND, PRIOR_VERSION, self)
    }
}

/// Refuses a state the agent of `domain` can never be in (outside its free region): the
/// prior's answer there is an extrapolation, not what it learned. `what` names where the
/// states came from (`--state`, a states file).
pub fn check_states_in(domain: &Domain, states: &[Point], what: &str) -> Result<()> {
    if let Some(s) = states.iter().find(|s| !domain.is_free(**s)) {
        bail!(
            "{what}: state ({}, {}) is outside the {} domain's free region (box {}..{}); give a state the agent can be in",
            s[0],
            s[1],
            domain.name(),
            domain.lo,
            domain.hi
        );
    }
    Ok(())
}

/// A short description of how two domains differ (for mismatch errors).
fn describe_difference(trained: &Domain, given: &Domain) -> String {
    if trained.kind != given.kind {
        return format!("trained for `{}`, given `{}`", trained.name(), given.name());
    }
    let mut diffs = Vec::new();
    if (trained.lo, trained.hi) != (given.lo, given.hi) {
        diffs.push(format!(
            "box [{}, {}] vs [{}, {}]",
            trained.lo, trained.hi, given.lo, given.hi
        ));
    }
    if (trained.corridor_lo, trained.corridor_hi) != (given.corridor_lo, given.corridor_hi) {
        diffs.push("corridors differ".to_string());
    }
    if trained.potholes != given.potholes {
        diffs.push("potholes differ".to_string());
    }
    if diffs.is_empty() {
        diffs.push("penalty, goal radius or step limit differ".to_string());
    }
    format!("both `{}`, but {}", trained.name(), diffs.join(", "))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// Writes `d` to `name` in `dir`, checks the file's header line is `header` and reads it back.
    fn written_and_read(dir: &Path, name: &str, d: &ExpertData, header: &str) -> ExpertData {
        let p = dir.join(name);
        d.write_csv(&p).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap().lines().next().unwrap(),
            header
        );
        read_expert_csv(&p).unwrap()
    }

    /// The error (with its causes) of reading `text` as the expert CSV `name` in `dir`.
    fn read_error(dir: &Path, name: &str, text: &str) -> String {
        format!(
            "{:#}",
            read_expert_csv(&write(dir, name, text)).unwrap_err()
        )
    }

    #[test]
    fn expert_csv_round_trip_and_refusals() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = ExpertData::default();
        d.push(0, [1.5, 28.0], [-1.0, 0.0]);
        d.push(3, [28.0, 1.25], [0.0, 1.0]);
        let back = written_and_read(dir.path(), "a.csv", &d, "task,sx,sy,ax,ay");
        assert_eq!(back, d);
        assert_eq!(back.hash(), d.hash());

        // Columns by name, any order.
        let p = write(dir.path(), "b.csv", "sx,sy,ax,ay,task\n1,2,0.5,-0.5,7\n");
        let b = read_expert_csv(&p).unwrap();
        assert_eq!(b.task, vec![7]);
        assert_eq!(b.actions, vec![[0.5, -0.5]]);

        let err = |name: &str, text: &str| read_error(dir.path(), name, text);
        let e = err("c.csv", "task,sx,sy,ax\n0,1,2,0\n");
        assert!(
            e.contains("missing column `ay`") && e.contains("c.csv"),
            "{e}"
        );
        let e = err("d.csv", "task,sx,sy,ax,ay\n0,1,2,0,0\n0,1,NaN,0,0\n");
        assert!(e.contains("line 3") && e.contains("sy"), "{e}");
        let e = err("e.csv", "task,sx,sy,ax,ay\n0,1,2,1.5,0\n");
        assert!(e.contains("line 2") && e.contains("outside"), "{e}");
        let e = err("f.csv", "task,sx,sy,ax,ay\n0,1,2,abc,0\n");
        assert!(e.contains("not a number"), "{e}");
        let e = err("g.csv", "task,sx,sy,ax,ay\n");
        assert!(e.contains("no expert pairs"), "{e}");
        let e = err("h.csv", "task,sx,sy,ax,ay\n0,1,2,0\n");
        assert!(e.contains("line 2"), "{e}");
        let e = err("i.csv", "task,sx,sy,ax,ay\n-1,1,2,0,0\n");
        assert!(e.contains("task"), "{e}");
    }

    #[test]
    fn expert_csv_goal_columns_are_optional_and_complete() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = ExpertData::default();
        d.push_toward(0, [1.5, 28.0], [1.0, 0.0], [28.0, 55.0]);
        d.push_toward(1, [28.0, 1.25], [0.0, 1.0], [0.5, 28.0]);
        let back = written_and_read(dir.path(), "g.csv", &d, "task,sx,sy,ax,ay,gx,gy");
        assert!(back.has_goals());
        assert_eq!(back, d);
        // The goals are part of the data's hash; data without goals hashes as it always did.
        let mut other = d.clone();
        other.goals[1] = [55.5, 28.0];
        assert_ne!(other.hash(), d.hash());
        let mut plain = ExpertData::default();
        plain.push(0, [1.5, 28.0], [1.0, 0.0]);
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&0u32.to_le_bytes());
        for v in [1.5f64, 28.0, 1.0, 0.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(plain.hash(), crate::files::fnv1a(&bytes));
        let err = |name: &str, text: &str| read_error(dir.path(), name, text);
        let e = err("a.csv", "task,sx,sy,ax,ay,gx\n0,1,2,0,0,3\n");
        assert!(e.contains("gx,gy") && e.contains("both or neither"), "{e}");
        let e = err(
            "b.csv",
            "task,sx,sy,ax,ay,gx,gy\n0,1,2,0,0,3,4\n0,1,2,0,0,,\n",
        );
        assert!(e.contains("line 3") && e.contains("goal"), "{e}");
        let e = err("c.csv", "task,sx,sy,ax,ay,gx,gy\n0,1,2,0,0,inf,4\n");
        assert!(e.contains("line 2") && e.contains("finite"), "{e}");
    }

    #[test]
    fn a_perception_model_runs_on_any_layout_and_refuses_features_of_another_build() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("portable.bin");
        let mut m = tiny_model_with_input(Domain::pothole(), crate::perception::DIM);
        m.features = Features::Perception(crate::perception::Spec::BUILD);
        m.save(&p).unwrap();
        assert!(PriorModel::load(&p).unwrap().perception());
        // Loaded for a layout of the other environment: no refusal, the layout becomes its own
        // and its input is the features there.
        let target = Domain::from_toml("base = \"cross\"\ncorridors = [20.0, 36.0]").unwrap();
        let back = PriorModel::load_for(&p, &target, false).unwrap();
        assert_eq!(back.domain, target);
        let s = [10.0, 30.0];
        let want: Vec<f32> = crate::perception::features(&target, s)
            .iter()
            .map(|&v| v as f32)
            .collect();
        assert_eq!(back.input(s), want);
        assert!(!back.goal_conditioned());
        // Features of another spec, or a network that does not take them, are refused.
        let mut other = m.clone();
        other.features = Features::Perception(crate::perception::Spec {
            rays: 8,
            range: 8.0,
        });
        let bytes = crate::files::encode(PRIOR_KIND, PRIOR_VERSION, &other).unwrap();
        let e = format!("{:#}", PriorModel::decode(&bytes, "p8.bin").unwrap_err());
        assert!(
            e.contains("p8.bin") && e.contains("8 rays") && e.contains("--perception"),
            "{e}"
        );
        assert!(!e.contains('\n'));
        let mut flat = tiny_model(Domain::pothole());
        flat.features = Features::Perception(crate::perception::Spec::BUILD);
        let bytes = crate::files::encode(PRIOR_KIND, PRIOR_VERSION, &flat).unwrap();
        let e = format!("{:#}", PriorModel::decode(&bytes, "flat.bin").unwrap_err());
        assert!(e.contains("network 2 -> 2"), "{e}");
    }

    #[test]
    fn a_gated_model_answers_the_prior_where_its_data_is_and_uniform_where_not() {
        let domain = Domain::pothole();
        let plain = tiny_model(domain.clone());
        let (known, unknown) = ([10.0, 10.0], [40.0, 40.0]);
        // Ten training inputs at `known`, none near `unknown`.
        let inputs: Vec<f32> = (0..10).flat_map(|_| domain.scale_state(known)).collect();
        let mut gated = plain.clone();
        gated.gate = Some(crate::gate::Gate::new(2, inputs));
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gated.bin");
        gated.save(&p).unwrap();
        let gated = PriorModel::load(&p).unwrap();
        assert_eq!(
            (gated.gate_weight(known), gated.gate_weight(unknown)),
            (1.0, 0.0)
        );
        assert_eq!(plain.gate_weight(unknown), 1.0);
        let seeds: Vec<u64> = (0..50).collect();
        for &seed in &seeds {
            assert_eq!(gated.sample(known, seed), plain.sample(known, seed));
            let a = gated.sample(unknown, seed);
            assert_ne!(a, plain.sample(unknown, seed));
            assert_eq!(a, crate::gate::Gate::choose(0.0, seed, [9.0, 9.0]));
        }
        // The batch (prior serve, the paired metric) answers as one state at a time.
        let states: Vec<Point> = seeds
            .iter()
            .map(|&s| if s % 3 == 0 { known } else { unknown })
            .collect();
        let batch = gated.sample_batch(&states, &seeds);
        for (i, &seed) in seeds.iter().enumerate() {
            assert_eq!(batch[i], gated.sample(states[i], seed));
        }
        // A gate of another input size is refused.
        let mut bad = gated.clone();
        bad.gate.as_mut().unwrap().dim = 3;
        let bytes = crate::files::encode(PRIOR_KIND, PRIOR_VERSION, &bad).unwrap();
        let e = format!("{:#}", PriorModel::decode(&bytes, "bad.bin").unwrap_err());
        assert!(e.contains("bad.bin") && e.contains("gate"), "{e}");
    }

    #[test]
    fn a_goal_conditioned_model_takes_the_goal_and_refuses_a_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("g.bin");
        let cross = Domain::cross();
        let m = tiny_model_with_input(cross.clone(), 4);
        assert!(m.goal_conditioned() && !tiny_model(cross.clone()).goal_conditioned());
        m.save(&p).unwrap();
        // The file says it is conditioned; loaded, it is asked toward its domain's target goal.
        let back = PriorModel::load(&p).unwrap();
        assert!(back.goal_conditioned());
        assert_eq!(back.goal, Some(cross.task.goal));
        let (top, left) = (cross.arm_end("top"), cross.arm_end("left"));
        let to_top = back.clone().toward(Some(top), "g.bin").unwrap();
        let to_left = back.clone().toward(Some(left), "g.bin").unwrap();
        let states = [[10.0, 28.0], [28.0, 28.0], [28.0, 50.0]];
        let seeds = [1u64, 2, 3];
        // The goal is the network's input beside the scaled state (scaled as a state).
        assert_eq!(
            to_left.input(states[0]),
            [cross.scale_state(states[0]), cross.scale_state(left)].concat()
        );
        let (a, b) = (
            to_top.sample_batch(&states, &seeds),
            to_left.sample_batch(&states, &seeds),
        );
        assert_ne!(a, b);
        for i in 0..3 {
            assert_eq!(a[i], to_top.sample(states[i], seeds[i]));
        }
        let e = format!("{:#}", back.clone().toward(None, "g.bin").unwrap_err());
        assert!(
            e.contains("g.bin is a goal-conditioned") && e.contains("--prior-goal"),
            "{e}"
        );
        let e = format!(
            "{:#}",
            tiny_model(cross).toward(Some(top), "p.bin").unwrap_err()
        );
        assert!(e.contains("p.bin is not goal-conditioned"), "{e}");
        // Any other input size is refused.
        let q = dir.path().join("odd.bin");
        tiny_model_with_input(Domain::cross(), 3).save(&q).unwrap();
        let e = format!("{:#}", PriorModel::load(&q).unwrap_err());
        assert!(e.contains("network 3 -> 2"), "{e}");
    }

    /// An untrained model of a small architecture (its samples are arbitrary but well-defined).
    pub(crate) fn tiny_model(domain: Domain) -> PriorModel {
        tiny_model_with_input(domain, 2)
    }

    /// [`tiny_model`] with a network input of `input_dim` (4: a goal-conditioned model).
    fn tiny_model_with_input(domain: Domain, input_dim: usize) -> PriorModel {
        use rand::SeedableRng;
        let cfg = MdnConfig {
            components: 2,
            hidden_layers: 2,
            hidden_width: 8,
            ..Default::default()
        };
        let mdn = Mdn::new(
            input_dim,
            2,
            &cfg,
            &mut rand::rngs::StdRng::seed_from_u64(1),
        );
        let arch_hash = mdn.body.arch_hash();
        PriorModel {
            domain,
            mdn,
            state_dim: 2,
            action_dim: 2,
            data_hash: 7,
            data_pairs: 10,
            arch_hash,
            train: TrainInfo {
                config: cfg,
                seed: 0,
                test_fraction: 0.1,
                train_pairs: 9,
                test_pairs: 1,
                epochs_run: 0,
                best_epoch: 0,
                train_nll: 0.0,
                test_nll: 0.0,
                wall_s: 0.0,
            },
            goal: None,
            version: 1,
            data_sources: vec![DataSource {
                name: "tiny.csv".into(),
                pairs: 10,
                hash: 7,
            }],
            init_data_hash: None,
            features: Features::Position,
            gate: None,
        }
    }

    #[test]
    fn model_round_trip_domain_check_and_sampling() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.bin");
        let m = tiny_model(Domain::cross());
        m.save(&p).unwrap();
        let back = PriorModel::load(&p).unwrap();
        assert_eq!(back, m);
        assert!(PriorModel::load_for(&p, &Domain::cross(), false).is_ok());
        // A step cost makes the environment slower, not different: the model still serves it.
        let mut slow = Domain::cross();
        slow.step_cost = "wait:1ms".parse().unwrap();
        assert!(PriorModel::load_for(&p, &slow, false).is_ok());
        let e = format!(
            "{:#}",
            PriorModel::load_for(&p, &Domain::pothole(), false).unwrap_err()
        );
        assert!(
            e.contains("m.bin") && e.contains("--allow-domain-mismatch") && e.contains("pothole"),
            "{e}"
        );
        assert!(PriorModel::load_for(&p, &Domain::pothole(), true).is_ok());
        // Another task of the model's environment: served (a prior is trained on many tasks).
        let mut other_task = Domain::cross();
        other_task.task.goal = other_task.arm_end("right");
        assert!(PriorModel::load_for(&p, &other_task, false).is_ok());
        // Sampling: deterministic, clipped, batch equals single.
        let states = [[10.0, 28.0], [28.0, 28.0], [28.0, 50.0]];
        let seeds = [1u64, 2, 3];
        let batch = m.sample_batch(&states, &seeds);
        for i in 0..3 {
            let a = m.sample(states[i], seeds[i]);
            assert_eq!(a, batch[i]);
            assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
        }
        assert_ne!(derive_seed(0, 1, 2), derive_seed(0, 2, 1));
        // The file's bytes are to_bytes'.
        assert_eq!(std::fs::read(&p).unwrap(), m.to_bytes().unwrap());
    }

    #[test]
    fn density_and_mixture_toward_a_goal_are_the_network_at_the_state_and_the_goal() {
        let cross = Domain::cross();
        let m = tiny_model_with_input(cross.clone(), 4);
        let m = m.toward(Some(cross.task.goal), "g.bin").unwrap();
        let (s, a, left) = ([10.0, 28.0], [0.25, -0.5], cross.arm_end("left"));
        // None: the model's own goal; another goal: another density.
        assert_eq!(m.log_density(s, a), m.log_density_toward(s, None, a));
        assert_ne!(m.log_density(s, a), m.log_density_toward(s, Some(left), a));
        let x = [cross.scale_state(s), cross.scale_state(left)].concat();
        assert_eq!(m.mixture_toward(s, Some(left)), m.mdn.mixture(&x));
        assert_eq!(
            m.log_density_toward(s, Some(left), a),
            m.mdn.log_density(&x, &[0.25, -0.5])
        );
        // A model without a goal ignores one.
        let plain = tiny_model(cross.clone());
        assert_eq!(plain.mixture_toward(s, Some(left)), plain.mixture(s));
    }

    #[test]
    fn old_format_and_non_finite_weights_are_refused_with_one_line() {
        let m = tiny_model(Domain::cross());
        let old = crate::files::encode(PRIOR_KIND, 1, &m).unwrap();
        let e = format!("{:#}", PriorModel::decode(&old, "old.bin").unwrap_err());
        assert!(
            e.contains("old.bin") && e.contains("version 1") && e.contains("retrain"),
            "{e}"
        );
        assert!(!e.contains('\n'), "{e}");
        let mut broken = m.clone();
        broken.mdn.body.layers[1].w[(0, 0)] = f32::NAN;
        let bytes = crate::files::encode(PRIOR_KIND, PRIOR_VERSION, &broken).unwrap();
        let e = format!("{:#}", PriorModel::decode(&bytes, "nan.bin").unwrap_err());
        // (the network's deserialiser checks every weight: common/nn/src/lib.rs)
        assert!(e.contains("nan.bin") && e.contains("not finite"), "{e}");
        let good = crate::files::encode(PRIOR_KIND, PRIOR_VERSION, &m).unwrap();
        assert_eq!(PriorModel::decode(&good, "good.bin").unwrap().version, 1);
    }

    /// Re-frame `payload` with a valid header and CRC, so the decoder gets past the checksum
    /// and must cope with the mutated payload itself.
    fn reframe(payload: &[u8]) -> Vec<u8> {
        crate::files::fuzz::reframe(PRIOR_KIND, PRIOR_VERSION, payload)
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]
        #[test]
        fn decoding_arbitrary_or_mutated_bytes_never_panics(
            (junk, flips, cut) in crate::files::fuzz::mutations(),
        ) {
            let _ = PriorModel::decode(&junk, "fuzz");
            let framed = crate::files::encode(PRIOR_KIND, PRIOR_VERSION, &tiny_model(Domain::cross())).unwrap();
            let payload = &framed[32..];
            let mutated = crate::files::fuzz::flipped(payload, &flips);
            let _ = PriorModel::decode(&reframe(&mutated), "fuzz");
            let _ = PriorModel::decode(&reframe(&payload[..cut % payload.len()]), "fuzz");
            let _ = PriorModel::decode(&reframe(&junk), "fuzz");
        }
    }
}
