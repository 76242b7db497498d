//! `ipc_test_peer ROLE FLEET`: the other process of common/tests/ipc_*.rs cross-process tests
//! (not a user command). It prints `READY` once its ports are open, then plays its role:
//! - `dead-learner`: takes one experience message, then stops consuming until killed;
//! - `prior-server`: answers prior requests with `[state y, seed]` until the control stop
//!   (prints `STOPPED`) or SIGTERM;
//! - `sigterm`: busy until SIGTERM arrives, then checks that the next wait reports it
//!   (prints `TERMINATED`).

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use common::ipc::{
    open_node, termination_requested, ControlSubscriber, ExperienceSubscriber, PriorServer, Wake,
    Waker, DEFAULT_SPIN,
};
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Role {
    DeadLearner,
    PriorServer,
    Sigterm,
}

#[derive(Parser, Debug)]
#[command(
    name = "ipc_test_peer",
    about = "The peer process of common/tests/ipc_*.rs"
)]
struct Args {
    role: Role,
    fleet: String,
}

fn main() -> ExitCode {
    common::cli::run(|| {
        let args = common::cli::parse::<Args>();
        match args.role {
            Role::DeadLearner => dead_learner(&args.fleet),
            Role::PriorServer => prior_server(&args.fleet),
            Role::Sigterm => sigterm(&args.fleet),
        }
    })
}

fn ready() {
    println!("READY");
}

fn dead_learner(fleet: &str) -> Result<()> {
    let node = open_node(fleet, 1, "learner")?;
    let mut sub = ExperienceSubscriber::new(&node, fleet)?;
    ready();
    let waker = Waker::new(Duration::ZERO)?;
    while sub.receive()?.is_none() {
        if waker.wait(&[sub.listener()], Duration::from_secs(10))? != Wake::Notified(1) {
            bail!("no message within 10 s");
        }
    }
    println!("GOT1");
    while waker.wait(&[sub.listener()], Duration::from_secs(1))? != Wake::Terminate {}
    Ok(())
}

fn prior_server(fleet: &str) -> Result<()> {
    let node = open_node(fleet, 2, "prior")?;
    let mut server = PriorServer::new(&node, fleet, 0)?;
    let mut control = ControlSubscriber::new(&node, fleet)?;
    let waker = Waker::new(DEFAULT_SPIN)?;
    ready();
    loop {
        if control.stop_requested()? {
            println!("STOPPED");
            return Ok(());
        }
        if server.drain()? > 0 {
            server.respond_all(&node, 0, |_, req, out| {
                for (k, a) in out.iter_mut().enumerate() {
                    *a = [req.states[k][1] as f32, req.seeds[k] as f32];
                }
            })?;
            continue;
        }
        match waker.wait(
            &[server.listener(), control.listener()],
            Duration::from_secs(10),
        )? {
            Wake::Notified(_) => {}
            Wake::Timeout => bail!("idle for 10 s"),
            Wake::Terminate => {
                println!("TERMINATED");
                return Ok(());
            }
        }
    }
}

fn sigterm(fleet: &str) -> Result<()> {
    let node = open_node(fleet, 1, "actor-0")?;
    let sub = ExperienceSubscriber::new(&node, fleet)?;
    ready();
    // Busy, no wait yet, until the parent's signal has arrived.
    let t = Instant::now();
    while !termination_requested() {
        if t.elapsed() > Duration::from_secs(10) {
            bail!("no SIGTERM within 10 s");
        }
        std::hint::spin_loop();
    }
    let waker = Waker::new(Duration::ZERO)?;
    match waker
        .wait(&[sub.listener()], Duration::from_secs(10))
        .context("waiting after SIGTERM")?
    {
        Wake::Terminate => {
            println!("TERMINATED");
            Ok(())
        }
        other => bail!("the wait after SIGTERM returned {other:?}"),
    }
}
