//! Conventions every binary follows: `tracing` logs to stderr, results to files or stdout,
//! errors printed once as `error: {err:#}` with a non-zero exit.

use std::process::ExitCode;

/// Logs go to stderr; `RUST_LOG` overrides the default `info` level. Colour only when stderr
/// is a terminal and `NO_COLOR` is unset (a log file or a pipe gets plain text).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(colour(std::io::IsTerminal::is_terminal(&std::io::stderr())))
        .with_target(false)
        .try_init();
}

/// Whether output to a stream that `is_terminal` may be coloured: never with `NO_COLOR` set
/// to anything but the empty string (https://no-color.org).
pub fn colour(is_terminal: bool) -> bool {
    is_terminal && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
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
/// A negative number after a flag (`--lr -1`), which clap takes for an unknown flag, is read as
/// that flag's value (`--lr=-1`), so the flag's own check names what is wrong with it.
pub fn parse<T: clap::Parser>() -> T {
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    match parse_from::<T>(&args) {
        Ok(t) => t,
        Err(e) => match e.kind() {
            clap::error::ErrorKind::DisplayHelp
            | clap::error::ErrorKind::DisplayVersion
            | clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => e.exit(),
            _ => {
                eprintln!("{}", one_line(&e));
                std::process::exit(1);
            }
        },
    }
}

/// [`parse`] without the exit: clap's result for `args` (the program name first), retried with
/// every `--flag -NUMBER` written `--flag=-NUMBER` when clap took such a number for a flag.
fn parse_from<T: clap::Parser>(args: &[std::ffi::OsString]) -> Result<T, clap::Error> {
    match T::try_parse_from(args) {
        Err(e) if e.kind() == clap::error::ErrorKind::UnknownArgument => {
            let joined = join_negative_values(args);
            if joined.len() == args.len() {
                return Err(e);
            }
            T::try_parse_from(&joined)
        }
        other => other,
    }
}

/// `args` with every negative number that follows a `--flag` (no `=` in it) joined to it.
fn join_negative_values(args: &[std::ffi::OsString]) -> Vec<std::ffi::OsString> {
    let mut out: Vec<std::ffi::OsString> = Vec::with_capacity(args.len());
    for a in args {
        let negative = a
            .to_str()
            .is_some_and(|s| s.starts_with('-') && s[1..].parse::<f64>().is_ok());
        if let Some(flag) = out.last_mut().filter(|_| negative) {
            let is_flag = flag
                .to_str()
                .is_some_and(|f| f.starts_with("--") && f.len() > 2 && !f.contains('='));
            if is_flag {
                flag.push("=");
                flag.push(a);
                continue;
            }
        }
        out.push(a.clone());
    }
    out
}

/// clap's error as one line: its first line, with the arguments a "required arguments were not
/// provided" error lists on the lines below it.
fn one_line(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let mut lines = text.lines().skip_while(|l| l.trim().is_empty());
    let Some(first) = lines.next() else {
        return "error: invalid arguments (see --help)".into();
    };
    let listed: Vec<&str> = lines
        .take_while(|l| l.starts_with(' ') && !l.trim().is_empty())
        .map(str::trim)
        .collect();
    if e.kind() == clap::error::ErrorKind::MissingRequiredArgument && !listed.is_empty() {
        format!("{first} {} (see --help)", listed.join(", "))
    } else {
        format!("{first} (see --help)")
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

pub use crate::files::write_ready_file;

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser, Debug)]
    struct Flags {
        #[arg(long)]
        lr: f64,
        #[arg(long)]
        out: String,
        #[arg(long)]
        quiet: bool,
    }

    fn args(line: &str) -> Vec<std::ffi::OsString> {
        line.split_whitespace().map(Into::into).collect()
    }

    #[test]
    fn a_missing_required_flag_is_named_on_the_one_line() {
        let e = parse_from::<Flags>(&args("prog --quiet")).unwrap_err();
        let line = one_line(&e);
        assert_eq!(line.lines().count(), 1, "{line}");
        assert!(
            line.starts_with("error: ")
                && line.contains("--lr <LR>")
                && line.contains("--out <OUT>"),
            "{line}"
        );
    }

    #[test]
    fn a_negative_number_after_a_flag_is_its_value() {
        let f = parse_from::<Flags>(&args("prog --lr -1 --out -2")).unwrap();
        assert_eq!((f.lr, f.out.as_str()), (-1.0, "-2"));
        let f = parse_from::<Flags>(&args("prog --lr=-1e-3 --out x")).unwrap();
        assert_eq!(f.lr, -1e-3);
        // Not a number, or after a switch: still clap's error, on one line.
        for line in ["prog --lr -x --out o", "prog --lr 1 --out o --quiet -1"] {
            let e = parse_from::<Flags>(&args(line)).unwrap_err();
            assert_eq!(one_line(&e).lines().count(), 1);
        }
    }

    #[test]
    fn points_parse_and_refuse_malformed() {
        assert_eq!(parse_point("10,28.5").unwrap(), [10.0, 28.5]);
        assert!(parse_point("10").unwrap_err().contains("X,Y"));
        assert!(parse_point("a,1").is_err());
        assert!(parse_point("NaN,1").is_err());
        assert!(parse_point("1,2,3").is_err());
    }
}
