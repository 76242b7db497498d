//! `F/prior/swap`: `prior swap` asks a running `prior serve` to serve another model.
//!
//! The server answers once the new model is loaded and checked (or refused): a refusal carries
//! the one-line reason and the old model keeps serving. The requester notifies `F/prior/wake`
//! after sending, so a waiting server wakes at once.

use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::Node;
use iceoryx2::port::server::Server;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use super::*;

/// Opens or creates `F/prior/swap` (request-response).
pub fn prior_swap_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<ReqResFactory<Ipc, PriorSwap, (), PriorSwapReply, ()>> {
    request_response_service(node, fleet, Services::prior_swap)
}

/// What a swap request got: the version served afterwards, or the refusal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SwapOutcome {
    Accepted {
        version: u64,
    },
    Refused {
        reason: String,
        serving_version: u64,
    },
}

/// A received swap request, answered with [`PendingSwap::reply`].
pub struct PendingSwap {
    active: ActiveRequest<Ipc, PriorSwap, (), PriorSwapReply, ()>,
    /// The model path asked for.
    pub path: String,
}

impl PendingSwap {
    /// Answers the requester (a requester that gave up is not an error).
    pub fn reply(self, outcome: &SwapOutcome) -> Result<()> {
        if !self.active.is_connected() {
            return Ok(());
        }
        let mut response = self
            .active
            .loan_uninit()
            .map_err(|e| anyhow!("loaning a swap reply failed: {e:?}"))?;
        let msg = zero(response.payload_mut());
        msg.header = MsgHeader::current();
        match outcome {
            SwapOutcome::Accepted { version } => {
                msg.accepted = 1;
                msg.serving_version = *version;
            }
            SwapOutcome::Refused {
                reason,
                serving_version,
            } => {
                let mut end = reason.len().min(MAX_SWAP_MESSAGE);
                while !reason.is_char_boundary(end) {
                    end -= 1;
                }
                msg.message[..end].copy_from_slice(&reason.as_bytes()[..end]);
                msg.message_len = end as u32;
                msg.serving_version = *serving_version;
            }
        }
        // SAFETY: zero() initialised the whole payload.
        let response = unsafe { response.assume_init() };
        response
            .send()
            .map_err(|e| anyhow!("sending a swap reply failed: {e:?}"))
    }
}

/// The prior's side of `F/prior/swap`.
pub struct PriorSwapServer {
    server: Server<Ipc, PriorSwap, (), PriorSwapReply, ()>,
}

impl PriorSwapServer {
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let server = prior_swap_service(node, fleet)?
            .server_builder()
            .create()
            .map_err(|e| anyhow!("creating the swap server of fleet {fleet} failed: {e:?}"))?;
        Ok(Self { server })
    }

    /// The next swap request, if any. A request with a mismatching header or an invalid path
    /// is answered with a refusal here and not returned.
    pub fn next(&mut self, serving_version: u64) -> Result<Option<PendingSwap>> {
        loop {
            let Some(active) = self
                .server
                .receive()
                .map_err(|e| anyhow!("receiving swap requests failed: {e:?}"))?
            else {
                return Ok(None);
            };
            let r = active.payload();
            let checked = check_prior_swap(r).map(str::to_string);
            let path = match checked {
                Ok(p) => p,
                Err(e) => {
                    // Counted and logged as every refused message; the requester gets the reason.
                    admit(MsgKind::PriorSwap, Err(e.clone()));
                    let pending = PendingSwap {
                        active,
                        path: String::new(),
                    };
                    pending.reply(&SwapOutcome::Refused {
                        reason: format!("swap request: {e}"),
                        serving_version,
                    })?;
                    continue;
                }
            };
            return Ok(Some(PendingSwap { active, path }));
        }
    }
}

/// Asks fleet `fleet`'s prior to serve the model at `path` (absolute, as the prior opens it)
/// and waits up to `timeout` for its answer. Errors when no prior serves the fleet.
pub fn request_swap(
    node: &Node<Ipc>,
    fleet: &str,
    path: &str,
    timeout: Duration,
) -> Result<SwapOutcome> {
    if path.is_empty() || path.len() > MAX_SWAP_PATH {
        bail!(
            "the model path must have 1 to {MAX_SWAP_PATH} bytes, {path:?} has {}",
            path.len()
        );
    }
    let (client, wake, wake_name) =
        prior_client::<PriorSwap, PriorSwapReply>(node, fleet, Services::prior_swap)?;
    let mut request = client
        .loan_uninit()
        .map_err(|e| anyhow!("loaning a swap request failed: {e:?}"))?;
    let msg = zero(request.payload_mut());
    msg.header = MsgHeader::current();
    msg.path_len = path.len() as u32;
    msg.path[..path.len()].copy_from_slice(path.as_bytes());
    // SAFETY: zero() initialised the whole payload.
    let request = unsafe { request.assume_init() };
    let pending = request
        .send()
        .map_err(|e| anyhow!("sending the swap request failed: {e:?}"))?;
    if pending.number_of_server_connections() == 0 {
        bail!("no prior serves fleet {fleet} (is it up with a prior, `fleet.sh status {fleet}`?)");
    }
    notify(&wake, &wake_name)?;
    let start = Instant::now();
    loop {
        let disconnected = !pending.is_connected();
        if let Some(reply) = pending
            .receive()
            .map_err(|e| anyhow!("receiving the swap reply failed: {e:?}"))?
        {
            let r = reply.payload();
            let message = match check_prior_swap_reply(r) {
                Ok(m) => m,
                Err(e) => {
                    admit(MsgKind::PriorSwapReply, Err(e.clone()));
                    bail!("the prior of fleet {fleet} sent a malformed swap reply: {e}")
                }
            };
            if r.accepted == 1 {
                return Ok(SwapOutcome::Accepted {
                    version: r.serving_version,
                });
            }
            return Ok(SwapOutcome::Refused {
                reason: message.to_string(),
                serving_version: r.serving_version,
            });
        }
        if disconnected {
            bail!("the prior of fleet {fleet} went away before it answered the swap request");
        }
        if start.elapsed() >= timeout || termination_requested() {
            bail!(
                "the prior of fleet {fleet} did not answer the swap request within {} s",
                timeout.as_secs()
            );
        }
        // A swap is rare and the prior loads a file: no need to spin.
        std::thread::sleep(Duration::from_millis(1));
    }
}
