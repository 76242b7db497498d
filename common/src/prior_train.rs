//! Training the mixture density prior on expert data: what `prior train` runs
//! (prior/src/train.rs reads the files and writes the results) and what the Python package's
//! `train_prior` runs on arrays (python/src/train.rs), so both give the same model.
//!
//! Seeded train/test split by task ([`split_groups`]: whole trajectories on one side),
//! an output layer initialised to a nearly state-independent mixture ([`init_output_layer`]),
//! minibatch Adam with a reduce-on-plateau learning rate and early stopping on the test NLL
//! ([`crate::mdn::Fitter`]), restarts screened for a few epochs before the best is trained to
//! convergence; the model with its domain, dimensions, architecture and a hash of the data.

use crate::domain::Domain;
use crate::mdn::{FitReport, Fitter, Mdn, MdnConfig};
use crate::nn::AdamConfig;
use crate::prior_model::{DataSource, ExpertData, Features, PriorModel, TrainInfo};
use anyhow::{bail, Context, Result};
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::time::Instant;

/// How to train (the flags of `prior train` besides its files, and `train_prior`'s keyword
/// arguments in Python; the defaults are [`TrainOptions::DEFAULT`]).
#[derive(clap::Args, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainOptions {
    /// Mixture components K (the method: 2 for cross, 4 for pothole).
    #[arg(long)]
    pub components: usize,
    /// Maximum number of epochs.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.epochs)]
    pub epochs: usize,
    /// Early stopping: epochs without a better test NLL before stopping.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.patience)]
    pub patience: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.batch)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.lr)]
    pub lr: f64,
    /// Hidden ReLU layers.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.layers)]
    pub layers: usize,
    /// Width of each hidden layer.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.width)]
    pub width: usize,
    /// Fraction of the pairs held out as the test set.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.test_fraction)]
    pub test_fraction: f64,
    /// Seed of the split, the initialisation and the minibatch order.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.seed)]
    pub seed: u64,
    /// Independent trainings (own initialisation and minibatch order, same split); the
    /// one with the best test NLL is kept. Guards against the mixture's local optima
    /// (e.g. one component covering both modes of a corridor).
    #[arg(long, default_value_t = TrainOptions::DEFAULT.restarts)]
    pub restarts: usize,
    /// Screen restarts: train each for this many epochs, then continue only the one with
    /// the best test NLL (0: train every restart to the end).
    #[arg(long, default_value_t = TrainOptions::DEFAULT.screen_epochs)]
    pub screen_epochs: usize,
    /// Learning-rate schedule: multiply the rate by --lr-factor after this many epochs
    /// without progress of the test NLL (0: constant rate).
    #[arg(long, default_value_t = TrainOptions::DEFAULT.lr_patience)]
    pub lr_patience: usize,
    /// Factor of each learning-rate reduction.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.lr_factor)]
    pub lr_factor: f64,
    /// Stop (converged) when a reduction would take the rate below this (0: never).
    #[arg(long, default_value_t = TrainOptions::DEFAULT.min_lr)]
    pub min_lr: f64,
    /// Progress (for --patience and --lr-patience) = the test NLL beats its best by more
    /// than this.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.min_delta)]
    pub min_delta: f64,
    /// Initialisation: the output layer's weights are multiplied by this (1: the fan-in
    /// initialisation), so the initial mixture barely depends on the state.
    #[arg(long, default_value_t = TrainOptions::DEFAULT.init_shrink)]
    pub init_shrink: f64,
    /// Initialisation: every component's initial standard deviation along each axis (0:
    /// as drawn, about 1).
    #[arg(long, default_value_t = TrainOptions::DEFAULT.init_sd)]
    pub init_sd: f64,
    /// Mean warm-up: the first this many epochs train only the means (weights and
    /// covariances stay at their initial values).
    #[arg(long, default_value_t = TrainOptions::DEFAULT.warmup_epochs)]
    pub warmup_epochs: usize,
    /// Train a goal-conditioned prior p(a | s, g) (beyond the method, whose prior is
    /// task-agnostic): the network's input is the scaled state and the scaled goal, from the
    /// data's `gx,gy` columns.
    #[arg(long)]
    pub goal_conditioned: bool,
    /// Train a portable prior (beyond the method, docs/portable.md): the network's input is
    /// the perception features of the state in its own layout (`common::perception`), not
    /// the position.
    #[arg(long)]
    pub perception: bool,
    /// Record the gate of `cap-gated` in the model (docs/portable.md): the training inputs,
    /// over which `w(s)` counts; the network is trained as without it.
    #[arg(long)]
    pub gate: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl TrainOptions {
    /// `prior train`'s defaults (K has none: `components` 0 is refused until given).
    pub const DEFAULT: TrainOptions = TrainOptions {
        components: 0,
        epochs: 400,
        patience: 20,
        batch: 128,
        lr: 1e-3,
        layers: 6,
        width: 64,
        test_fraction: 0.1,
        seed: 0,
        restarts: 3,
        screen_epochs: 10,
        lr_patience: 5,
        lr_factor: 0.5,
        min_lr: 2e-5,
        min_delta: 0.01,
        init_shrink: 0.1,
        init_sd: 0.3,
        warmup_epochs: 5,
        goal_conditioned: false,
        perception: false,
        gate: false,
    };
}

impl TrainOptions {
    /// Refuses options that cannot train, naming the option (as its `prior train` flag).
    pub fn check(&self) -> Result<()> {
        let a = self;
        if a.components == 0 {
            bail!("--components must be at least 1");
        }
        if !(0.0..1.0).contains(&a.test_fraction) {
            bail!("--test-fraction {} must be in [0, 1)", a.test_fraction);
        }
        if a.restarts == 0 {
            bail!("--restarts must be at least 1");
        }
        if a.batch == 0 || a.epochs == 0 || a.layers == 0 || a.width == 0 {
            bail!("--batch, --epochs, --layers and --width must be at least 1");
        }
        if !(a.lr > 0.0 && a.lr.is_finite()) {
            bail!("--lr {} must be positive", a.lr);
        }
        if !(a.lr_factor > 0.0 && a.lr_factor <= 1.0) {
            bail!("--lr-factor {} must be in (0, 1]", a.lr_factor);
        }
        if !(a.min_delta >= 0.0 && a.min_delta.is_finite()) {
            bail!("--min-delta {} must be a non-negative number", a.min_delta);
        }
        if !(a.min_lr >= 0.0 && a.min_lr.is_finite()) {
            bail!(
                "--min-lr {} must be a non-negative number (0: never stop on the rate)",
                a.min_lr
            );
        }
        if !(a.init_shrink >= 0.0 && a.init_shrink.is_finite() && a.init_sd.is_finite()) {
            bail!(
                "--init-shrink {} must be non-negative and --init-sd {} finite",
                a.init_shrink,
                a.init_sd
            );
        }
        if a.init_sd < 0.0 {
            bail!(
                "--init-sd {} must be non-negative (a standard deviation; 0: as drawn)",
                a.init_sd
            );
        }
        Ok(())
    }
}

/// Appends `rep`'s per-epoch rows `epoch,train_nll,test_nll,lr` (epochs from 1) to `log`, each
/// row after `prefix`.
fn push_nll_rows(log: &mut String, prefix: &str, rep: &FitReport) {
    for (e, ((tr, te), lr)) in rep
        .train_nll
        .iter()
        .zip(&rep.test_nll)
        .zip(&rep.lr)
        .enumerate()
    {
        log.push_str(&format!("{prefix}{},{tr},{te},{lr}\n", e + 1));
    }
}

/// Every pair's network input, column after column: the scaled state (then with
/// `goal_conditioned` the scaled goal, scaled as the state), or with `perception` the
/// perception features of the state in its own layout (`domains[i]`); and the input size.
fn all_inputs(data: &ExpertData, domains: &[&Domain], a: &TrainOptions) -> (usize, Vec<f32>) {
    let dim = if a.perception {
        crate::perception::DIM
    } else if a.goal_conditioned {
        4
    } else {
        2
    };
    let mut xs = Vec::with_capacity(dim * data.len());
    for (i, d) in domains.iter().enumerate() {
        if a.perception {
            crate::perception::push_features(d, data.states[i], &mut xs);
        } else {
            xs.extend(d.scale_state(data.states[i]));
            if a.goal_conditioned {
                xs.extend(d.scale_state(data.goals[i]));
            }
        }
    }
    (dim, xs)
}

/// The inputs (of [`all_inputs`]) and the actions of the pairs `idx`, one column per pair.
fn matrices(
    data: &ExpertData,
    inputs: &[f32],
    dim: usize,
    idx: &[usize],
) -> (DMatrix<f32>, DMatrix<f32>) {
    let mut x = DMatrix::<f32>::zeros(dim, idx.len());
    let mut y = DMatrix::<f32>::zeros(2, idx.len());
    for (j, &i) in idx.iter().enumerate() {
        x.column_mut(j)
            .copy_from_slice(&inputs[i * dim..(i + 1) * dim]);
        y[(0, j)] = data.actions[i][0] as f32;
        y[(1, j)] = data.actions[i][1] as f32;
    }
    (x, y)
}

/// Initialise the output layer so that the mixture starts nearly independent of the state,
/// with every component apart: all of the output layer's weights are multiplied by `shrink`
/// (`1` keeps the fan-in initialisation); component `k`'s mean bias is its own point of a
/// circle of radius 0.5, at angle `pi/4 + 2 pi k / K`; its diagonal log-precision bias is
/// `ln(1 / init_sd)` (every component starts with standard deviation `init_sd` along each
/// axis, and the weights of every row but the means' are 0, so the initial weights and
/// covariances do not depend on the state; `init_sd <= 0` leaves the diagonal as drawn); the
/// logits' and the off-diagonal entries' biases are 0 (equal weights, no correlation).
///
/// Why (measured, docs/prior.md): with the fan-in initialisation the means vary with the
/// state as much as the circle's offsets, and with sd ~1 every component is responsible for
/// every action. On the cross data the two components then split along x in the horizontal
/// corridor first; the network carries those means into the vertical corridor, where
/// `(0, ±1)` are equidistant from `(±1, 0)`, and one component takes both (a single Gaussian
/// with sd ~1 along y, half its samples between the modes) while the other starves. With
/// state-independent means on the diagonal and a small initial sd the responsibilities are
/// decided at the start and the same way in both corridors (one component takes `-x` and
/// `-y`, the other `+x` and `+y`).
pub fn init_output_layer(mdn: &mut Mdn, shrink: f64, init_sd: f64) {
    let (k, n) = (mdn.components, mdn.action_dim);
    let p = crate::mdn::params_per_component(n);
    let last = mdn.body.layers.last_mut().expect("an MDN has layers");
    last.w.iter_mut().for_each(|w| *w *= shrink as f32);
    if init_sd > 0.0 {
        // Logits and precision entries start at exactly their biases (state-independent).
        for r in 0..k * p {
            if !(1..=n).contains(&(r % p)) {
                last.w.row_mut(r).fill(0.0);
            }
        }
    }
    for c in 0..k {
        let angle = std::f64::consts::FRAC_PI_4 + std::f64::consts::TAU * c as f64 / k as f64;
        last.b[c * p] = 0.0;
        for d in 0..n {
            let target = match d {
                0 => 0.5 * angle.cos(),
                1 => 0.5 * angle.sin(),
                _ => 0.0,
            };
            last.b[c * p + 1 + d] = target as f32;
            if init_sd > 0.0 {
                last.b[c * p + 1 + n + d] = (1.0 / init_sd).ln() as f32;
            }
        }
        for o in 1 + 2 * n..p {
            last.b[c * p + o] = 0.0;
        }
    }
}

/// What a split put on each side.
#[derive(Debug)]
pub struct Split {
    pub train: Vec<usize>,
    pub test: Vec<usize>,
    /// Groups in the data and in the test set.
    pub groups: usize,
    pub test_groups: usize,
    /// `"task"` or `"state"`.
    pub by: &'static str,
}

/// Fewer distinct tasks than this and the split falls back to grouping by state.
pub const MIN_TASKS_FOR_TASK_SPLIT: usize = 10;

/// The train/test split by group: whole tasks (the CSV's `task` column: one trajectory, or
/// the trajectories of one task) go to one side, so the test NLL measures states of unseen
/// tasks. Data with fewer than [`MIN_TASKS_FOR_TASK_SPLIT`] tasks (the scripted cross expert
/// writes task 0 for every pair: its states are drawn independently and have no
/// trajectories) is grouped by state instead, so that the 2 or 4 actions of one scripted
/// state sit on one side. Groups are shuffled with `rng` and go to the test set until it
/// holds at least `fraction` of the pairs (at least one group, never all of them).
pub fn split_groups(data: &ExpertData, fraction: f64, rng: &mut impl rand::Rng) -> Split {
    use std::collections::HashMap;
    let n = data.len();
    let tasks: std::collections::HashSet<u32> = data.task.iter().copied().collect();
    let by = if tasks.len() >= MIN_TASKS_FOR_TASK_SPLIT {
        "task"
    } else {
        "state"
    };
    let mut index: HashMap<(u32, u64, u64), usize> = HashMap::new();
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for i in 0..n {
        let key = if by == "task" {
            (data.task[i], 0, 0)
        } else {
            let s = data.states[i];
            (data.task[i], s[0].to_bits(), s[1].to_bits())
        };
        let g = *index.entry(key).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(i);
    }
    let mut order: Vec<usize> = (0..groups.len()).collect();
    order.shuffle(rng);
    let target = ((n as f64) * fraction).round() as usize;
    let mut test = Vec::new();
    let mut test_groups = 0;
    if fraction > 0.0 && groups.len() > 1 {
        for &g in &order[..order.len() - 1] {
            if test.len() >= target.max(1) {
                break;
            }
            test.extend_from_slice(&groups[g]);
            test_groups += 1;
        }
    }
    let in_test: std::collections::HashSet<usize> = test.iter().copied().collect();
    let train = (0..n).filter(|i| !in_test.contains(i)).collect();
    Split {
        train,
        test,
        groups: groups.len(),
        test_groups,
        by,
    }
}

/// A trained prior and its logs: the kept training's per-epoch rows
/// `epoch,train_nll,test_nll,lr`, and with several restarts every restart's rows
/// `restart,epoch,train_nll,test_nll,lr`.
pub struct Trained {
    pub model: PriorModel,
    pub nll_log: String,
    pub restarts_log: Option<String>,
}

/// Refuses data whose states are not in the domain's free region (the wrong domain); `what`
/// names the data (its file) in the error and `row(i)` its `i`-th pair (`line 2` of a CSV).
pub fn check_states(
    data: &ExpertData,
    domain: &Domain,
    what: &str,
    row: &dyn Fn(usize) -> String,
) -> Result<()> {
    check_pairs(data, &vec![domain; data.len()], what, row)
}

/// [`check_states`] with each pair's own domain (`domains[i]`).
fn check_pairs(
    data: &ExpertData,
    domains: &[&Domain],
    what: &str,
    row: &dyn Fn(usize) -> String,
) -> Result<()> {
    for (i, (s, domain)) in data.states.iter().zip(domains).enumerate() {
        let (q, _) = domain.project(*s);
        if (q[0] - s[0]).hypot(q[1] - s[1]) > 1e-6 {
            bail!(
                "{what}: {}: state ({}, {}) is outside the {} domain's free region; is --domain the data's domain?",
                row(i),
                s[0],
                s[1],
                domain.name()
            );
        }
    }
    Ok(())
}

/// Trains a prior on `data` (from the files `sources`, named `data_name` in errors) for
/// `domain`; with `init`, continues that model (one run from its weights, no restarts or mean
/// warm-up; the caller has checked its architecture and environment). `progress(done, total,
/// restart, train_nll, test_nll)` after every epoch. The model's `train.wall_s` is this call's
/// time: the one field in which two trainings on the same data and seed differ.
pub fn train_prior(
    data: &ExpertData,
    sources: Vec<DataSource>,
    domain: &Domain,
    a: &TrainOptions,
    init: Option<&PriorModel>,
    data_name: &str,
    progress: &mut dyn FnMut(u64, u64, usize, f64, f64),
) -> Result<Trained> {
    train_prior_on(
        data,
        sources,
        std::slice::from_ref(domain),
        a,
        init,
        data_name,
        progress,
    )
}

/// [`train_prior`] on data of several layouts: `domains[k]` is the domain of the pairs of
/// `sources[k]` (one domain: every pair's). Only a perception prior (`a.perception`) takes
/// layouts of different environments; it records the first as its domain.
pub fn train_prior_on(
    data: &ExpertData,
    sources: Vec<DataSource>,
    domains: &[Domain],
    a: &TrainOptions,
    init: Option<&PriorModel>,
    data_name: &str,
    progress: &mut dyn FnMut(u64, u64, usize, f64, f64),
) -> Result<Trained> {
    a.check()?;
    let t0 = Instant::now();
    let prep = prepare(data, &sources, domains, a, data_name)?;
    let cfg = MdnConfig {
        components: a.components,
        hidden_layers: a.layers,
        hidden_width: a.width,
        adam: AdamConfig::with_lr(a.lr),
        batch_size: a.batch,
        epochs: a.epochs,
        patience: a.patience,
    };
    if let Some(old) = init {
        if old.goal_conditioned() != a.goal_conditioned || old.perception() != a.perception {
            bail!(
                "--init: the model is {}goal-conditioned and {}perception-conditioned, this training {}goal-conditioned and {}perception-conditioned: continue a model of the same kind (--goal-conditioned, --perception)",
                if old.goal_conditioned() { "" } else { "not " },
                if old.perception() { "" } else { "not " },
                if a.goal_conditioned { "" } else { "not " },
                if a.perception { "" } else { "not " },
            );
        }
    }
    let (mdn, report, restarts_log) = fit(&prep, &cfg, a, init, progress)?;
    let train_nll = mdn.nll(&prep.train_x, &prep.train_y);
    let test_nll = if prep.split.test.is_empty() {
        f64::NAN
    } else {
        mdn.nll(&prep.test_x, &prep.test_y)
    };
    if !train_nll.is_finite() {
        bail!("training diverged: the train NLL is {train_nll}");
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let arch_hash = mdn.body.arch_hash();
    let domain = &domains[0];
    let model = PriorModel {
        domain: domain.clone(),
        mdn,
        state_dim: 2,
        action_dim: 2,
        data_hash: data.hash(),
        data_pairs: data.len(),
        arch_hash,
        train: TrainInfo {
            config: cfg,
            seed: a.seed,
            test_fraction: a.test_fraction,
            train_pairs: prep.split.train.len(),
            test_pairs: prep.split.test.len(),
            epochs_run: report.epochs_run,
            best_epoch: report.best_epoch,
            train_nll,
            test_nll,
            wall_s,
        },
        goal: None,
        version: init.map_or(1, |m| m.version + 1),
        data_sources: sources,
        init_data_hash: init.map(|m| m.data_hash),
        features: if a.perception {
            Features::Perception(crate::perception::Spec::BUILD)
        } else {
            Features::Position
        },
        gate: a
            .gate
            .then(|| crate::gate::Gate::new(prep.dim, prep.inputs)),
    };
    let model = model.toward(
        a.goal_conditioned.then_some(domain.task.goal),
        "the trained prior",
    )?;
    let mut nll_log = String::from("epoch,train_nll,test_nll,lr\n");
    push_nll_rows(&mut nll_log, "", &report);
    Ok(Trained {
        model,
        nll_log,
        restarts_log,
    })
}

/// The checked data as the network's inputs, split.
struct Prepared {
    dim: usize,
    /// Every pair's input, column after column (the gate's data).
    inputs: Vec<f32>,
    train_x: DMatrix<f32>,
    train_y: DMatrix<f32>,
    test_x: DMatrix<f32>,
    test_y: DMatrix<f32>,
    split: Split,
}

/// Each pair's domain: `domains[k]` for the pairs of `sources[k]`, or the one domain.
fn pair_domains<'a>(
    data: &ExpertData,
    sources: &[DataSource],
    domains: &'a [Domain],
    data_name: &str,
) -> Result<Vec<&'a Domain>> {
    match domains {
        [] => bail!("{data_name}: no domain given for the data"),
        [one] => Ok(vec![one; data.len()]),
        _ => {
            if domains.len() != sources.len()
                || sources.iter().map(|s| s.pairs).sum::<usize>() != data.len()
            {
                bail!(
                    "{data_name}: {} data domains for {} data files: give one domain per file (--data-domains)",
                    domains.len(),
                    sources.len()
                );
            }
            Ok(sources
                .iter()
                .zip(domains)
                .flat_map(|(s, d)| std::iter::repeat_n(d, s.pairs))
                .collect())
        }
    }
}

/// Checks the data and the options against each other, computes the inputs and splits them.
fn prepare(
    data: &ExpertData,
    sources: &[DataSource],
    domains: &[Domain],
    a: &TrainOptions,
    data_name: &str,
) -> Result<Prepared> {
    let per_pair = pair_domains(data, sources, domains, data_name)?;
    if !a.perception && domains.iter().any(|d| !d.same_environment(&domains[0])) {
        bail!("{data_name}: the data files are of different layouts and a position prior knows one: train a portable prior with --perception, or give one --domain");
    }
    if a.perception && a.goal_conditioned {
        bail!("--perception and --goal-conditioned: a perception prior takes no goal; give one of them");
    }
    check_pairs(data, &per_pair, data_name, &|i| {
        format!("pair {i} (from 0)")
    })?;
    if a.goal_conditioned && !data.has_goals() {
        bail!(
            "{data_name}: --goal-conditioned trains p(a | s, g) on each pair's goal, and this data has no `gx,gy` columns in every file (cross: collect it with --source scripted-goal; the pothole experts write them)"
        );
    }
    if data.len() < 2 && a.test_fraction > 0.0 {
        bail!(
            "{data_name}: {} pair(s) cannot be split into a train and a test set",
            data.len()
        );
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    // Files of several layouts are split each on its own (the scripted cross expert has no
    // tasks, a pothole expert's file many: one split by task would hold out all of cross).
    let split = if domains.iter().any(|d| d != &domains[0]) {
        split_per_source(data, sources, a.test_fraction, &mut rng)
    } else {
        split_groups(data, a.test_fraction, &mut rng)
    };
    if a.test_fraction > 0.0 && split.test.is_empty() {
        bail!(
            "{data_name}: one {} only, so no whole {} can be held out as the test set; use --test-fraction 0",
            split.by,
            split.by
        );
    }
    tracing::info!(
        "split by {}: {} of {} groups ({} of {} pairs) in the test set",
        split.by,
        split.test_groups,
        split.groups,
        split.test.len(),
        data.len()
    );
    let (dim, inputs) = all_inputs(data, &per_pair, a);
    let (train_x, train_y) = matrices(data, &inputs, dim, &split.train);
    let (test_x, test_y) = matrices(data, &inputs, dim, &split.test);
    Ok(Prepared {
        dim,
        inputs,
        train_x,
        train_y,
        test_x,
        test_y,
        split,
    })
}

/// [`split_groups`] of each source file's pairs on its own (with one `rng`), merged.
fn split_per_source(
    data: &ExpertData,
    sources: &[DataSource],
    fraction: f64,
    rng: &mut impl rand::Rng,
) -> Split {
    let mut all = Split {
        train: Vec::new(),
        test: Vec::new(),
        groups: 0,
        test_groups: 0,
        by: "file, then task or state",
    };
    let mut start = 0;
    for s in sources {
        let mut part = ExpertData::default();
        for i in start..start + s.pairs {
            part.push(data.task[i], data.states[i], data.actions[i]);
        }
        let p = split_groups(&part, fraction, rng);
        all.train.extend(p.train.iter().map(|i| i + start));
        all.test.extend(p.test.iter().map(|i| i + start));
        all.groups += p.groups;
        all.test_groups += p.test_groups;
        start += s.pairs;
    }
    all
}

/// One restart: its network, fitter and minibatch stream.
struct Candidate {
    mdn: Mdn,
    fitter: Fitter,
    rng: rand::rngs::StdRng,
}

/// The restarts' start (or `init`'s weights, one run, no warm-up).
fn candidates(
    p: &Prepared,
    cfg: &MdnConfig,
    a: &TrainOptions,
    init: Option<&PriorModel>,
) -> Vec<Candidate> {
    // Continuing a model: its weights are the one start (no restarts), and its means are
    // already placed (no mean-only warm-up).
    let restarts = if init.is_some() { 1 } else { a.restarts };
    let warmup_epochs = if init.is_some() { 0 } else { a.warmup_epochs };
    let fit_cfg = crate::mdn::FitConfig {
        lr_patience: a.lr_patience,
        lr_factor: a.lr_factor,
        min_lr: a.min_lr,
        min_delta: a.min_delta,
        warmup_epochs,
        ..cfg.fit_config()
    };
    // Every restart: its own initialisation and minibatch order, the same split.
    (0..restarts)
        .map(|r| {
            let mut rng = rand::rngs::StdRng::seed_from_u64(crate::prior_model::derive_seed(
                a.seed,
                1 + r as u64,
                0,
            ));
            let mdn = match &init {
                Some(old) => old.mdn.clone(),
                None => {
                    let mut mdn = Mdn::new(p.train_x.nrows(), 2, cfg, &mut rng);
                    init_output_layer(&mut mdn, a.init_shrink, a.init_sd);
                    mdn
                }
            };
            let fitter = Fitter::new(&mdn, &p.train_x, &p.train_y, &p.test_x, &p.test_y, &fit_cfg);
            Candidate { mdn, fitter, rng }
        })
        .collect()
}

/// Trains the restarts (screened first when several) and keeps the best: its network (the
/// best epoch's weights), its report and, with several restarts, every restart's log.
fn fit(
    p: &Prepared,
    cfg: &MdnConfig,
    a: &TrainOptions,
    init: Option<&PriorModel>,
    progress: &mut dyn FnMut(u64, u64, usize, f64, f64),
) -> Result<(Mdn, FitReport, Option<String>)> {
    let mut cands = candidates(p, cfg, a, init);
    let restarts = cands.len();
    tracing::info!(
        "training K={} ({}x{} ReLU, {} params) on {} pairs ({} train, {} test), batch {}, lr {} (x{} after {} epochs without a {} better test NLL), up to {} epochs, patience {}, {} restart(s){}",
        a.components,
        a.layers,
        a.width,
        cands[0].mdn.num_params(),
        p.split.train.len() + p.split.test.len(),
        p.split.train.len(),
        p.split.test.len(),
        a.batch,
        a.lr,
        a.lr_factor,
        a.lr_patience,
        a.min_delta,
        a.epochs,
        a.patience,
        restarts,
        if a.screen_epochs > 0 && restarts > 1 {
            format!(", each screened for {} epochs", a.screen_epochs)
        } else {
            String::new()
        }
    );
    let no_test = p.split.test.is_empty();
    // Selection by the best test NLL so far (by the train NLL without a test set).
    let score = |c: &Candidate| {
        let s = if no_test {
            let train = &c.fitter.report().train_nll;
            train.last().copied().unwrap_or(f64::NAN)
        } else {
            c.fitter.best_test_nll()
        };
        if s.is_nan() {
            f64::INFINITY
        } else {
            s
        }
    };
    let screening = a.screen_epochs > 0 && restarts > 1;
    let total = if screening {
        a.screen_epochs * a.restarts + a.epochs
    } else {
        a.epochs * restarts
    };
    let mut done_epochs = 0u64;
    let mut run = |c: &mut Candidate, r: usize, until: usize| {
        while !c.fitter.done() && c.fitter.report().epochs_run < until {
            let (tr, te) = c.fitter.epoch(
                &mut c.mdn, &p.train_x, &p.train_y, &p.test_x, &p.test_y, &mut c.rng,
            );
            done_epochs += 1;
            progress(done_epochs, total as u64, r, tr, te);
            tracing::debug!(
                "restart {r} epoch {}: train NLL {tr:.5}, test NLL {te:.5}, lr {:.2e}",
                c.fitter.report().epochs_run,
                c.fitter.lr()
            );
        }
    };
    let best = |cands: &[Candidate]| {
        (0..cands.len())
            .min_by(|&i, &j| score(&cands[i]).total_cmp(&score(&cands[j])))
            .context("no restart produced a model")
    };
    let kept = if screening {
        for (r, c) in cands.iter_mut().enumerate() {
            run(c, r, a.screen_epochs);
            let (n, s) = (c.fitter.report().epochs_run, score(c));
            tracing::info!(
                "restart {}: screened {n} epochs, selection NLL {s:.4}",
                r + 1
            );
        }
        let b = best(&cands)?;
        run(&mut cands[b], b, usize::MAX);
        b
    } else {
        for (r, c) in cands.iter_mut().enumerate() {
            run(c, r, usize::MAX);
        }
        best(&cands)?
    };
    let all_log = restarts_log(&cands, &score);
    let Candidate {
        mut mdn, fitter, ..
    } = cands.swap_remove(kept);
    let report = fitter.finish(&mut mdn);
    if restarts > 1 {
        tracing::info!("kept restart {} of {}", kept + 1, restarts);
    }
    Ok((mdn, report, (restarts > 1).then_some(all_log)))
}

/// Every restart's rows `restart,epoch,train_nll,test_nll,lr` (and its summary in the log).
fn restarts_log(cands: &[Candidate], score: &dyn Fn(&Candidate) -> f64) -> String {
    let mut all_log = String::from("restart,epoch,train_nll,test_nll,lr\n");
    let mut skipped = 0;
    for (r, c) in cands.iter().enumerate() {
        let rep = c.fitter.report();
        tracing::info!(
            "restart {}: {} epochs, best epoch {}, selection NLL {:.4}, final lr {:.2e}",
            r + 1,
            rep.epochs_run,
            rep.best_epoch,
            score(c),
            c.fitter.lr()
        );
        push_nll_rows(&mut all_log, &format!("{r},"), rep);
        skipped += rep.skipped_steps;
    }
    if skipped > 0 {
        tracing::warn!("{skipped} minibatch steps were skipped (non-finite loss or gradient)");
    }
    all_log
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The error of a training that must be refused.
    fn refused(
        d: &ExpertData,
        sources: Vec<DataSource>,
        domains: &[Domain],
        opts: &TrainOptions,
        data_name: &str,
    ) -> String {
        train_prior_on(
            d,
            sources,
            domains,
            opts,
            None,
            data_name,
            &mut |_, _, _, _, _| {},
        )
        .err()
        .unwrap()
        .to_string()
    }

    fn data(tasks: &[u32]) -> ExpertData {
        let mut d = ExpertData::default();
        for (i, &t) in tasks.iter().enumerate() {
            d.push(t, [i as f64, 1.0], [0.0, 1.0]);
        }
        d
    }

    #[test]
    fn split_keeps_every_task_on_one_side() {
        // 40 tasks of 1..=12 pairs each.
        let tasks: Vec<u32> = (0..40u32)
            .flat_map(|t| std::iter::repeat_n(t, 1 + (t as usize * 7) % 12))
            .collect();
        let d = data(&tasks);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let s = split_groups(&d, 0.1, &mut rng);
        assert_eq!(s.by, "task");
        assert_eq!(s.groups, 40);
        assert_eq!(s.train.len() + s.test.len(), d.len());
        let test_tasks: std::collections::HashSet<u32> =
            s.test.iter().map(|&i| d.task[i]).collect();
        assert!(s.train.iter().all(|&i| !test_tasks.contains(&d.task[i])));
        assert_eq!(test_tasks.len(), s.test_groups);
        // At least the fraction, and less than one more task beyond it.
        let target = (d.len() as f64 * 0.1).round() as usize;
        assert!(
            s.test.len() >= target && s.test.len() < target + 12,
            "{}",
            s.test.len()
        );
        // Seeded.
        let again = split_groups(&d, 0.1, &mut rand::rngs::StdRng::seed_from_u64(1));
        assert_eq!(again.test, s.test);
        let other = split_groups(&d, 0.1, &mut rand::rngs::StdRng::seed_from_u64(2));
        assert_ne!(other.test, s.test);
    }

    #[test]
    fn scripted_data_without_tasks_is_split_by_state() {
        // task 0 everywhere; each state with 2 or 4 actions, as the scripted cross expert.
        let mut d = ExpertData::default();
        for i in 0..300 {
            let s = [i as f64 * 0.1, 28.0];
            for a in 0..(if i % 5 == 0 { 4 } else { 2 }) {
                d.push(0, s, [a as f64 / 4.0, 0.0]);
            }
        }
        let s = split_groups(&d, 0.1, &mut rand::rngs::StdRng::seed_from_u64(3));
        assert_eq!(s.by, "state");
        assert_eq!(s.groups, 300);
        let test_states: std::collections::HashSet<u64> =
            s.test.iter().map(|&i| d.states[i][0].to_bits()).collect();
        assert!(s
            .train
            .iter()
            .all(|&i| !test_states.contains(&d.states[i][0].to_bits())));
        assert!(!s.test.is_empty() && !s.train.is_empty());
        // One group only: nothing can be held out.
        let one = data(&[0]);
        assert!(
            split_groups(&one, 0.1, &mut rand::rngs::StdRng::seed_from_u64(0))
                .test
                .is_empty()
        );
    }

    #[test]
    fn init_makes_the_mixture_state_independent_with_the_chosen_sd() {
        let cfg = MdnConfig {
            components: 4,
            hidden_layers: 2,
            hidden_width: 16,
            ..Default::default()
        };
        let mut mdn = Mdn::new(2, 2, &cfg, &mut rand::rngs::StdRng::seed_from_u64(0));
        init_output_layer(&mut mdn, 0.0, 0.3);
        for x in [[-0.9f32, 0.2], [0.5, 0.5]] {
            let (w, mu, cov) = mdn.mixture(&x);
            for k in 0..4 {
                assert!((w[k] - 0.25).abs() < 1e-9);
                let t = std::f64::consts::FRAC_PI_4 + std::f64::consts::TAU * k as f64 / 4.0;
                assert!((mu[k][0] - 0.5 * t.cos()).abs() < 1e-6, "{mu:?}");
                assert!((mu[k][1] - 0.5 * t.sin()).abs() < 1e-6, "{mu:?}");
                assert!((cov[k][(0, 0)].sqrt() - 0.3).abs() < 1e-6);
                assert!(cov[k][(0, 1)].abs() < 1e-12);
            }
        }
    }

    #[test]
    fn a_perception_prior_trains_on_several_layouts_each_split_on_its_own() {
        let (pothole, cross) = (Domain::pothole(), Domain::cross());
        let mut d = ExpertData::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        // 20 pothole tasks of 10 pairs, then 200 cross pairs of task 0.
        for i in 0..200u32 {
            d.push(i / 10, pothole.sample_free(&mut rng), [1.0, 0.0]);
        }
        for _ in 0..200 {
            d.push(0, cross.sample_free(&mut rng), [0.0, 1.0]);
        }
        let sources = vec![
            DataSource {
                name: "p.csv".into(),
                pairs: 200,
                hash: 1,
            },
            DataSource {
                name: "c.csv".into(),
                pairs: 200,
                hash: 2,
            },
        ];
        let opts = TrainOptions {
            components: 2,
            epochs: 2,
            layers: 1,
            width: 8,
            restarts: 1,
            perception: true,
            gate: true,
            ..TrainOptions::DEFAULT
        };
        let domains = [pothole.clone(), cross.clone()];
        let t = train_prior_on(
            &d,
            sources.clone(),
            &domains,
            &opts,
            None,
            "d",
            &mut |_, _, _, _, _| {},
        )
        .unwrap();
        let m = &t.model;
        assert!(m.perception() && m.mdn.input_dim == crate::perception::DIM);
        assert_eq!(m.domain, pothole);
        // Both files are on both sides of the split (one split by task would hold out cross's
        // one task whole).
        let mut rng = rand::rngs::StdRng::seed_from_u64(opts.seed);
        let split = split_per_source(&d, &sources, opts.test_fraction, &mut rng);
        assert_eq!(m.train.test_pairs, split.test.len());
        for side in [&split.train, &split.test] {
            assert!(side.iter().any(|&i| i < 200) && side.iter().any(|&i| i >= 200));
        }
        // The gate holds every pair's features, each in its own layout.
        let g = m.gate.as_ref().unwrap();
        assert_eq!(g.inputs.len(), crate::perception::DIM * d.len());
        let f = crate::perception::features(&cross, d.states[300]);
        let want: Vec<f32> = f.iter().map(|&v| v as f32).collect();
        assert_eq!(
            g.inputs[300 * crate::perception::DIM..301 * crate::perception::DIM],
            want[..]
        );
        // A position prior knows one layout: several are refused, naming the fix.
        let e = refused(
            &d,
            sources,
            &domains,
            &TrainOptions {
                perception: false,
                ..opts
            },
            "d",
        );
        assert!(e.contains("--perception"), "{e}");
    }

    #[test]
    fn training_is_a_function_of_the_data_and_the_seed_but_for_its_wall_time() {
        let mut d = ExpertData::default();
        let domain = Domain::cross();
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for _ in 0..120 {
            let s = domain.sample_free(&mut rng);
            d.push(0, s, [if s[0] < 28.0 { 1.0 } else { -1.0 }, 0.0]);
        }
        let opts = TrainOptions {
            components: 2,
            epochs: 3,
            layers: 1,
            width: 8,
            restarts: 2,
            screen_epochs: 1,
            ..TrainOptions::DEFAULT
        };
        let sources = vec![DataSource {
            name: "d.csv".into(),
            pairs: d.len(),
            hash: d.hash(),
        }];
        let mut calls = 0;
        let mut train = |o: &TrainOptions| {
            train_prior(
                &d,
                sources.clone(),
                &domain,
                o,
                None,
                "d",
                &mut |_, _, _, _, _| calls += 1,
            )
        };
        let mut a = train(&opts).unwrap();
        let mut b = train(&opts).unwrap();
        a.model.train.wall_s = 0.0;
        b.model.train.wall_s = 0.0;
        assert_eq!(a.model.to_bytes().unwrap(), b.model.to_bytes().unwrap());
        assert_eq!(a.nll_log, b.nll_log);
        assert!(a.restarts_log.is_some());
        let mut c = train(&TrainOptions {
            seed: 1,
            ..opts.clone()
        })
        .unwrap();
        c.model.train.wall_s = 0.0;
        assert_ne!(a.model, c.model);
        assert!(calls >= 3 * 4, "{calls} progress calls");
        // Bad options and data of another domain are refused naming what is wrong.
        let e = refused(
            &d,
            vec![],
            std::slice::from_ref(&domain),
            &TrainOptions::DEFAULT,
            "d",
        );
        assert!(e.contains("--components"), "{e}");
        let e = refused(&d, vec![], &[Domain::pothole()], &opts, "arrays");
        assert!(e.contains("arrays: pair") && e.contains("pothole"), "{e}");
    }
}
