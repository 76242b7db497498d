//! `learner tunnel-config`: the Zenoh tunnel of this site (docs/multihost.md).

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct TunnelConfigArgs {
    /// The fleet to bridge.
    #[arg(long)]
    fleet: String,
    /// Folder for the tunnel's files (config/iceoryx2.toml, zenoh.json5); start the tunnel in it.
    #[arg(long)]
    dir: PathBuf,
    /// Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of another site's tunnel (repeatable), e.g. tcp/learner-host:7447.
    #[arg(long)]
    connect: Vec<String>,
    /// Seconds to wait for the local learner or actors to create the bridged services.
    #[arg(long, default_value_t = 60)]
    wait_s: u64,
    /// The tunnel's polling period in milliseconds (a safety net: it wakes on every send).
    #[arg(long, default_value_t = 100)]
    poll_ms: u64,
    /// Run the tunnel (this executable) as a child instead of printing its arguments; stop it
    /// on SIGTERM, and never leave it running after this process dies.
    #[arg(long)]
    run: Option<PathBuf>,
    /// With --run, on an actor site: restart the tunnel when this site's acked actors get no
    /// ack for this many seconds (0: never; the learner's site).
    #[arg(long, default_value_t = 0)]
    restart_after_s: u64,
    /// With --run: write this file once the tunnel is started.
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

pub fn run(args: &TunnelConfigArgs) -> Result<()> {
    use common::tunnel;
    let endpoints = tunnel::ZenohEndpoints {
        listen: args.listen.clone(),
        connect: args.connect.clone(),
    };
    let files = tunnel::write_tunnel_files(&args.fleet, &args.dir, &endpoints)?;
    tunnel::wait_for_services(&args.fleet, std::time::Duration::from_secs(args.wait_s))?;
    let tunnel_args = tunnel::tunnel_args(&args.fleet, &files, args.poll_ms)?;
    let Some(program) = &args.run else {
        for arg in tunnel_args {
            println!("{arg}");
        }
        return Ok(());
    };
    let mut command = vec![program.to_string_lossy().into_owned()];
    command.extend(tunnel_args);
    let supervision = tunnel::Supervision {
        command,
        dir: files.dir.clone(),
        ready_file: args.ready_file.clone(),
        stall: (args.restart_after_s > 0)
            .then(|| std::time::Duration::from_secs(args.restart_after_s)),
    };
    tunnel::supervise(&args.fleet, &supervision)
}
