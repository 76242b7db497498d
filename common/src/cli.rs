//! Conventions every binary follows: `tracing` logs to stderr, results to files or stdout,
//! errors printed once as `error: {err:#}` with a non-zero exit.

use std::process::ExitCode;

/// Logs go to stderr; `RUST_LOG` overrides the default `info` level.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

/// Run a binary's body: print an error once with its whole context chain, exit 1.
pub fn run(body: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    init_tracing();
    match body() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

/// Parse the command line like `T::parse()`, but a malformed one is one `error: ...` line and
/// exit code 1 (clap's own is several lines and exit 2); `--help` and `--version` as usual.
pub fn parse<T: clap::Parser>() -> T {
    match T::try_parse() {
        Ok(t) => t,
        Err(e) => match e.kind() {
            clap::error::ErrorKind::DisplayHelp
            | clap::error::ErrorKind::DisplayVersion
            | clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => e.exit(),
            _ => {
                let text = e.render().to_string();
                let line = text
                    .lines()
                    .find(|l| !l.trim().is_empty())
                    .unwrap_or("error: invalid arguments");
                eprintln!("{line} (see --help)");
                std::process::exit(1);
            }
        },
    }
}

/// clap value parser for `--domain`: `cross`, `pothole` or a TOML file's path.
pub fn parse_domain(arg: &str) -> Result<crate::domain::Domain, String> {
    crate::domain::Domain::from_arg(arg).map_err(|e| format!("{e:#}"))
}

/// clap value parser for a point `X,Y` (e.g. `--state 10,28`).
pub fn parse_point(arg: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = arg.split(',').collect();
    if parts.len() != 2 {
        return Err(format!(
            "{arg:?} is not a point: write it as X,Y (e.g. 10,28)"
        ));
    }
    let mut p = [0.0; 2];
    for (slot, part) in p.iter_mut().zip(&parts) {
        let v: f64 = part
            .trim()
            .parse()
            .map_err(|_| format!("{part:?} in {arg:?} is not a number: write X,Y"))?;
        if !v.is_finite() {
            return Err(format!("{arg:?} has a non-finite coordinate"));
        }
        *slot = v;
    }
    Ok(p)
}

/// Writes this process's pid to `path`, if given: the "ready file" every fleet component
/// writes once it can do its work (`scripts/fleet.sh` waits for it).
pub fn write_ready_file(path: Option<&std::path::Path>) -> anyhow::Result<()> {
    use anyhow::Context;
    if let Some(p) = path {
        std::fs::write(p, std::process::id().to_string())
            .with_context(|| format!("writing ready file {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_parse_and_refuse_malformed() {
        assert_eq!(parse_point("10,28.5").unwrap(), [10.0, 28.5]);
        assert!(parse_point("10").unwrap_err().contains("X,Y"));
        assert!(parse_point("a,1").is_err());
        assert!(parse_point("NaN,1").is_err());
        assert!(parse_point("1,2,3").is_err());
    }
}
