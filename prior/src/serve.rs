//! `prior serve --model M --fleet F`: answers the fleet's sampling requests. Each wake-up
//! drains every pending request and runs one batched forward pass over all their states; a
//! sample is a pure function of (model, state, seed), so answers do not depend on how
//! requests interleave, and equal `prior sample` / `PriorModel::sample` for the same seed.

use anyhow::Result;
use common::ipc::{self, ControlSubscriber, PriorServer, Wake, Waker};
use common::prior_model::PriorModel;
use nalgebra::DMatrix;
use std::path::Path;
use std::time::Duration;

pub fn run(model: &PriorModel, fleet: &str, ready_file: Option<&Path>) -> Result<()> {
    let node = ipc::open_node(fleet, 0, "prior")?;
    let mut server = PriorServer::new(&node, fleet)?;
    let mut control = ControlSubscriber::new(&node, fleet)?;
    let waker = Waker::new(ipc::DEFAULT_SPIN)?;
    common::cli::write_ready_file(ready_file)?;
    tracing::info!(
        fleet,
        components = model.mdn.components,
        domain = model.domain.name(),
        "prior serving"
    );
    let mut served = 0u64;
    loop {
        // A busy prior may never wait: look for a termination request every round too.
        if ipc::termination_requested() {
            tracing::info!("termination requested: {served} samples served");
            return Ok(());
        }
        let held = server.drain()?;
        if held > 0 {
            // One batched forward pass over every state of every held request.
            let (states, seeds): (Vec<[f32; 2]>, Vec<u64>) = server
                .requests()
                .flat_map(|r| (0..r.count as usize).map(move |i| (r.states[i], r.seeds[i])))
                .unzip();
            let xs = DMatrix::from_fn(2, states.len(), |r, c| states[c][r]);
            let actions = model.mdn.sample_batch(&xs, &seeds);
            let mut offset = 0;
            server.respond_all(&node, |_, req, out| {
                for (k, slot) in out.iter_mut().enumerate() {
                    let col = actions.column(offset + k);
                    *slot = [col[0].clamp(-1.0, 1.0), col[1].clamp(-1.0, 1.0)];
                }
                offset += req.count as usize;
            })?;
            served += states.len() as u64;
            continue;
        }
        if control.stop_requested()? {
            tracing::info!("the learner ended the run: {served} samples served");
            return Ok(());
        }
        match waker.wait(
            &[server.listener(), control.listener()],
            Duration::from_secs(1),
        )? {
            Wake::Terminate => {
                tracing::info!("termination requested: {served} samples served");
                return Ok(());
            }
            Wake::Notified(_) | Wake::Timeout => {}
        }
    }
}
