//! `prior serve --model M --fleet F [--domain D]`: answers the fleet's sampling requests the way
//! solo sampling does. Requests carry raw states (f64); each wake-up drains every pending request
//! and answers all their states with one `PriorModel::sample_batch` (the model's own domain
//! scaling, one batched forward pass, the clip to the action box). A sample is a pure function
//! of (model, state, seed), so answers do not depend on how requests interleave, and equal
//! `PriorModel::sample` (what `learner --solo` calls) bit for bit. A goal-conditioned model
//! answers each request toward the goal it carries; every response says whether the model is
//! conditioned, and an actor that asked the other kind refuses it.
//!
//! Hot swap (`prior swap`, `scripts/fleet.sh swap-prior`): a request on `F/prior/swap` names a
//! new model file. A helper thread loads and checks it while this loop keeps answering with the
//! old model; the loop switches between two batches, so every batch is answered by one model
//! and no request waits for the file. A refused file is answered with its one-line reason and
//! the old model keeps serving. Every response carries the serving model's version.

use anyhow::{bail, Result};
use common::domain::Domain;
use common::ipc::{
    self, ControlSubscriber, PendingSwap, PriorServer, PriorSwapServer, SwapOutcome, Wake, Waker,
};
use common::prior_model::PriorModel;
use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

/// Refuses a model trained for another environment than the fleet's
/// (`Domain::environment_fingerprint`: any task of the model's environment is served); a
/// portable (perception) model serves any layout: it takes the fleet's.
pub fn check_domain(
    model: &mut PriorModel,
    model_path: &Path,
    fleet_domain: &Domain,
) -> Result<()> {
    if model.adopt(fleet_domain) {
        return Ok(());
    }
    let (have, want) = (
        model.domain.environment_fingerprint(),
        fleet_domain.environment_fingerprint(),
    );
    if have != want {
        bail!(
            "{} was trained for domain `{}` (environment fingerprint {have:016x}) but the fleet runs domain `{}` (environment fingerprint {want:016x}): train a prior for the fleet's domain (`prior train --domain ...`) or start the fleet with the model's domain",
            model_path.display(),
            model.domain.name(),
            fleet_domain.name()
        );
    }
    Ok(())
}

/// Loads and checks a replacement: a valid model file of this build (magic, kind, format
/// version, checksum, dimensions, architecture, finite weights: `PriorModel::load`) for the
/// serving model's environment (`serving`) and of its kind (`serving_conditioned`: whether it
/// is goal-conditioned). A replacement of the other kind is refused: the running actors ask the
/// kind they were started for, and would refuse every answer of the other.
fn load_replacement(
    path: &Path,
    serving: &Domain,
    serving_conditioned: bool,
) -> Result<PriorModel> {
    let mut m = PriorModel::load(path)?;
    check_domain(&mut m, path, serving)?;
    let kind = |conditioned: bool| match conditioned {
        true => "goal-conditioned",
        false => "not goal-conditioned",
    };
    if m.goal_conditioned() != serving_conditioned {
        bail!(
            "{} is {} and the serving model is {}: the fleet's actors ask for the serving kind; swap in a model trained {} --goal-conditioned",
            path.display(),
            kind(m.goal_conditioned()),
            kind(serving_conditioned),
            if serving_conditioned { "with" } else { "without" }
        );
    }
    Ok(m)
}

/// A swap in progress: the request, waiting for its helper thread's result.
struct Loading {
    request: PendingSwap,
    result: mpsc::Receiver<Result<PriorModel>>,
}

/// Serves until termination, or until the learner ends the run unless `keep_serving`; then
/// writes `stats_file` (JSON: `samples_served`), if given.
pub fn run(
    model: PriorModel,
    fleet: &str,
    ready_file: Option<&Path>,
    keep_serving: bool,
    stats_file: Option<&Path>,
) -> Result<()> {
    let served = serve(model, fleet, ready_file, keep_serving)?;
    if let Some(path) = stats_file {
        let stats = serde_json::json!({
            "samples_served": served,
            "dropped_messages": ipc::dropped_messages(),
        });
        common::files::write_atomic(path, serde_json::to_string_pretty(&stats)?.as_bytes())?;
    }
    Ok(())
}

/// The serving loop; returns the number of samples served.
fn serve(
    model: PriorModel,
    fleet: &str,
    ready_file: Option<&Path>,
    keep_serving: bool,
) -> Result<u64> {
    let mut model = model;
    let node = ipc::open_node(fleet, 0, "prior")?;
    let mut server = PriorServer::new(&node, fleet, model.domain.environment_fingerprint())?;
    describe_model(&mut server, &model);
    let mut swaps = PriorSwapServer::new(&node, fleet)?;
    let mut control = ControlSubscriber::new(&node, fleet)?;
    // No spin inside the waker: the loop below spins on the request port itself.
    let waker = Waker::new(Duration::ZERO)?;
    common::cli::write_ready_file(ready_file)?;
    tracing::info!(
        fleet,
        components = model.mdn.components,
        domain = model.domain.name(),
        version = model.version,
        "prior serving"
    );
    let mut served = 0u64;
    let mut batch = Batch::default();
    let mut loading: Option<Loading> = None;
    // This server's promise to the actors: it polls its request port until then before it
    // sleeps, so a request sent well before needs no wake-up notification.
    let mut polls_until_ns = 0u64;
    let mut backoff = ipc::SpinBackoff::default();
    loop {
        // A busy prior may never wait: look for a termination request every round too.
        if ipc::termination_requested() {
            tracing::info!("termination requested: {served} samples served");
            return Ok(served);
        }
        // Between two batches: finish a swap whose file is loaded, or start the next one.
        if let Some(l) = loading.take() {
            loading = finish_swap(l, &mut model, &mut server, served)?;
        }
        if loading.is_none() {
            loading = start_swap(&mut swaps, &model)?;
        }
        // read before the drain, so that the drain before a sleep comes after the promise
        let polling = ipc::monotonic_ns() < polls_until_ns;
        let mut held = server.drain()?;
        if held == 0 && polling {
            // Look at the request port alone a few times before the round below yields the
            // core (see `ipc::POLLS_PER_YIELD`); a request found here is answered at once.
            for _ in 0..ipc::POLLS_PER_YIELD {
                std::hint::spin_loop();
                held = server.drain()?;
                if held > 0 {
                    break;
                }
            }
        }
        if held > 0 {
            let actions = batch.sample(&server, &model);
            // on a contended core, promise no polling: the actors notify, the wake-up preempts
            let spin = if backoff.may_spin() {
                ipc::DEFAULT_SPIN
            } else {
                Duration::ZERO
            };
            polls_until_ns = ipc::monotonic_ns() + spin.as_nanos() as u64;
            // By the request's index, not a running offset: respond_all skips the requests
            // whose client has gone (a timed-out request), and a running offset then gave the
            // next request the gone one's actions (python/tests/test_client.py, a stopped prior).
            server.respond_all(&node, polls_until_ns, |i, _, out| {
                for (slot, a) in out.iter_mut().zip(&actions[batch.starts[i]..]) {
                    // exact: a clipped f32 sample (see PriorResponse::actions)
                    *slot = [a[0] as f32, a[1] as f32];
                }
            })?;
            served += batch.seeds.len() as u64;
            continue;
        }
        // (read even when kept serving, so no old stop piles up)
        if control.stop_requested()? && !keep_serving {
            tracing::info!("the learner ended the run: {served} samples served");
            return Ok(served);
        }
        // For a while after an answer, poll the request port (shared memory) instead of the
        // wake-up listener: an actor's next request often follows within microseconds, and each
        // listener poll is a system call (one-state round trips here, back-to-back runs: p50
        // 13.7 us polling the listener, 6.0-6.4 us polling the port).
        if polling {
            backoff.yield_now();
            continue;
        }
        // While a file loads, look back soon (the loader thread does not notify).
        let wait = if loading.is_some() {
            Duration::from_millis(1)
        } else {
            Duration::from_secs(1)
        };
        match waker.wait(&[server.listener(), control.listener()], wait)? {
            Wake::Terminate => {
                tracing::info!("termination requested: {served} samples served");
                return Ok(served);
            }
            Wake::Notified(_) => {}
            Wake::Timeout => {}
        }
    }
}

/// Between two batches: a loaded replacement becomes the model (or is refused, the model
/// serving on); a swap still loading is handed back.
fn finish_swap(
    l: Loading,
    model: &mut PriorModel,
    server: &mut PriorServer,
    served: u64,
) -> Result<Option<Loading>> {
    match l.result.try_recv() {
        Ok(Ok(new)) => {
            tracing::info!(
                "swapped the model: version {} -> {} ({}), after {served} samples",
                model.version,
                new.version,
                l.request.path
            );
            *model = new;
            describe_model(server, model);
            l.request.reply(&SwapOutcome::Accepted {
                version: model.version,
            })?;
        }
        Ok(Err(e)) => {
            let reason = format!("{e:#}");
            tracing::warn!(
                "swap refused, version {} keeps serving: {reason}",
                model.version
            );
            l.request.reply(&SwapOutcome::Refused {
                reason,
                serving_version: model.version,
            })?;
        }
        Err(mpsc::TryRecvError::Empty) => return Ok(Some(l)),
        Err(mpsc::TryRecvError::Disconnected) => bail!("the model loader thread died"),
    }
    Ok(None)
}

/// The next swap request, if any, its file loading on a thread of its own.
fn start_swap(swaps: &mut PriorSwapServer, model: &PriorModel) -> Result<Option<Loading>> {
    let Some(request) = swaps.next(model.version)? else {
        return Ok(None);
    };
    let (tx, rx) = mpsc::channel();
    let path = std::path::PathBuf::from(&request.path);
    // (the domain and the kind, not a copy of the whole model)
    let (serving, conditioned) = (model.domain.clone(), model.goal_conditioned());
    std::thread::spawn(move || {
        let _ = tx.send(load_replacement(&path, &serving, conditioned));
    });
    Ok(Some(Loading {
        request,
        result: rx,
    }))
}

/// The states of every held request as one batch (buffers kept across rounds).
struct Batch {
    inputs: Vec<f32>,
    seeds: Vec<u64>,
    /// Where each held request's actions start in the batch.
    starts: Vec<usize>,
}

impl Default for Batch {
    fn default() -> Self {
        Batch {
            inputs: Vec::with_capacity(4 * ipc::MAX_PRIOR_BATCH),
            seeds: Vec::with_capacity(ipc::MAX_PRIOR_BATCH),
            starts: Vec::new(),
        }
    }
}

impl Batch {
    /// One batched pass over every state of every held request.
    fn sample(&mut self, server: &PriorServer, model: &PriorModel) -> Vec<[f64; 2]> {
        self.inputs.clear();
        self.seeds.clear();
        self.starts.clear();
        for r in server.requests() {
            self.starts.push(self.seeds.len());
            let n = r.count as usize;
            let goal = (r.has_goal != 0).then_some(r.goal);
            for s in &r.states[..n] {
                model.input_into(*s, goal, &mut self.inputs);
            }
            self.seeds.extend_from_slice(&r.seeds[..n]);
        }
        model.sample_inputs(&self.inputs, &self.seeds)
    }
}

/// The server's record of the model it serves: version, kind and state box.
fn describe_model(server: &mut PriorServer, model: &PriorModel) {
    server.set_model_version(model.version);
    server.set_goal_conditioned(model.goal_conditioned());
    server.set_state_box(ipc::StateBox::of(&model.domain));
}
