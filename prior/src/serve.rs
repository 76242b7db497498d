//! `prior serve --model M --fleet F [--domain D]`: answers the fleet's sampling requests the way
//! solo sampling does. Requests carry raw states (f64); each wake-up drains every pending request
//! and answers all their states with one `PriorModel::sample_batch` (the model's own domain
//! scaling, one batched forward pass, the clip to the action box). A sample is a pure function
//! of (model, state, seed), so answers do not depend on how requests interleave, and equal
//! `PriorModel::sample` (what `learner --solo` calls) bit for bit.

use anyhow::{bail, Result};
use common::domain::Domain;
use common::ipc::{self, ControlSubscriber, PriorServer, Wake, Waker};
use common::prior_model::PriorModel;
use std::path::Path;
use std::time::Duration;

/// Refuses a model trained for another domain than the fleet's (`Domain::fingerprint`).
pub fn check_domain(model: &PriorModel, model_path: &Path, fleet_domain: &Domain) -> Result<()> {
    let (have, want) = (model.domain.fingerprint(), fleet_domain.fingerprint());
    if have != want {
        bail!(
            "{} was trained for domain `{}` (fingerprint {have:016x}) but the fleet runs domain `{}` (fingerprint {want:016x}): train a prior for the fleet's domain (`prior train --domain ...`) or start the fleet with the model's domain",
            model_path.display(),
            model.domain.name(),
            fleet_domain.name()
        );
    }
    Ok(())
}

/// Serves until the run ends or a termination request; then writes `stats_file` (JSON:
/// `samples_served`), if given.
pub fn run(
    model: &PriorModel,
    fleet: &str,
    ready_file: Option<&Path>,
    stats_file: Option<&Path>,
) -> Result<()> {
    let served = serve(model, fleet, ready_file)?;
    if let Some(path) = stats_file {
        let stats = serde_json::json!({ "samples_served": served });
        common::files::write_atomic(path, serde_json::to_string_pretty(&stats)?.as_bytes())?;
    }
    Ok(())
}

/// The serving loop; returns the number of samples served.
fn serve(model: &PriorModel, fleet: &str, ready_file: Option<&Path>) -> Result<u64> {
    let node = ipc::open_node(fleet, 0, "prior")?;
    let mut server = PriorServer::new(&node, fleet, model.domain.fingerprint())?;
    let mut control = ControlSubscriber::new(&node, fleet)?;
    // No spin inside the waker: the loop below spins on the request port itself.
    let waker = Waker::new(Duration::ZERO)?;
    common::cli::write_ready_file(ready_file)?;
    tracing::info!(
        fleet,
        components = model.mdn.components,
        domain = model.domain.name(),
        "prior serving"
    );
    let mut served = 0u64;
    let mut states: Vec<[f64; 2]> = Vec::with_capacity(ipc::MAX_PRIOR_BATCH);
    let mut seeds: Vec<u64> = Vec::with_capacity(ipc::MAX_PRIOR_BATCH);
    // This server's promise to the actors: it polls its request port until then before it
    // sleeps, so a request sent well before needs no wake-up notification.
    let mut polls_until_ns = 0u64;
    loop {
        // A busy prior may never wait: look for a termination request every round too.
        if ipc::termination_requested() {
            tracing::info!("termination requested: {served} samples served");
            return Ok(served);
        }
        // read before the drain, so that the drain before a sleep comes after the promise
        let polling = ipc::monotonic_ns() < polls_until_ns;
        let held = server.drain()?;
        if held > 0 {
            // One batched pass over every state of every held request.
            states.clear();
            seeds.clear();
            for r in server.requests() {
                let n = r.count as usize;
                states.extend_from_slice(&r.states[..n]);
                seeds.extend_from_slice(&r.seeds[..n]);
            }
            let actions = model.sample_batch(&states, &seeds);
            let mut offset = 0;
            polls_until_ns = ipc::monotonic_ns() + ipc::DEFAULT_SPIN.as_nanos() as u64;
            server.respond_all(&node, polls_until_ns, |_, req, out| {
                for (slot, a) in out.iter_mut().zip(&actions[offset..]) {
                    // exact: a clipped f32 sample (see PriorResponse::actions)
                    *slot = [a[0] as f32, a[1] as f32];
                }
                offset += req.count as usize;
            })?;
            served += states.len() as u64;
            continue;
        }
        if control.stop_requested()? {
            tracing::info!("the learner ended the run: {served} samples served");
            return Ok(served);
        }
        // For a while after an answer, poll the request port (shared memory) instead of the
        // wake-up listener: an actor's next request often follows within microseconds, and each
        // listener poll is a system call (one-state round trips here, back-to-back runs: p50
        // 13.7 us polling the listener, 6.0-6.4 us polling the port).
        if polling {
            std::thread::yield_now();
            continue;
        }
        match waker.wait(
            &[server.listener(), control.listener()],
            Duration::from_secs(1),
        )? {
            Wake::Terminate => {
                tracing::info!("termination requested: {served} samples served");
                return Ok(served);
            }
            Wake::Notified(_) => {}
            Wake::Timeout => {}
        }
    }
}
