//! `learner watch`: the progress of an experiment's runs, from the files they write: episodes
//! in every run's `episodes.csv` against runs × episodes, with an estimate of the time left.
//! A progress bar where stderr is a terminal, otherwise a line per tenth of the episodes.

use anyhow::{ensure, Context, Result};
use clap::Args;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Args, Debug)]
pub struct WatchArgs {
    /// The folder of the run folders (experiment.sh's MDNP_RUNS).
    #[arg(long)]
    runs: PathBuf,
    /// Runs the experiment starts.
    #[arg(long)]
    total: u64,
    /// Episodes per run.
    #[arg(long)]
    episodes: u64,
    /// Seconds between looks at the files.
    #[arg(long, default_value_t = 1.0)]
    every: f64,
}

/// Finished runs (a `summary.json`) and episodes written (capped per run) under `runs`.
fn scan(runs: &Path, episodes: u64) -> Result<(u64, u64)> {
    let (mut finished, mut written) = (0, 0);
    let Ok(dirs) = std::fs::read_dir(runs) else {
        // experiment.sh creates the folder with its first fleet
        return Ok((0, 0));
    };
    for dir in dirs {
        let dir = dir
            .with_context(|| format!("listing {}", runs.display()))?
            .path();
        if dir.join("summary.json").exists() {
            finished += 1;
            written += episodes;
            continue;
        }
        if let Ok(text) = std::fs::read_to_string(dir.join("episodes.csv")) {
            // a header line, then one line per episode (the last may be half written)
            let lines = text.matches('\n').count() as u64;
            written += lines.saturating_sub(1).min(episodes);
        }
    }
    Ok((finished, written))
}

/// A progress bar of `len` steps drawn with `template` on stderr, hidden unless stderr is a
/// terminal.
pub fn progress_bar(len: u64, template: &str) -> indicatif::ProgressBar {
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(indicatif::ProgressStyle::with_template(template).expect("valid template"));
    bar
}

pub fn run(args: &WatchArgs) -> Result<()> {
    ensure!(
        args.total > 0 && args.episodes > 0,
        "--total and --episodes must be positive"
    );
    ensure!(
        args.every > 0.0 && args.every.is_finite(),
        "--every {} must be a positive number of seconds",
        args.every
    );
    ensure!(
        !args.runs.exists() || args.runs.is_dir(),
        "--runs {} is not a folder: give the folder of the run folders (experiment.sh's MDNP_RUNS)",
        args.runs.display()
    );
    let all = args.total * args.episodes;
    let bar = progress_bar(
        all,
        "runs [{elapsed_precise}] {bar:40} {pos}/{len} episodes (about {eta} left) {msg}",
    );
    let start = Instant::now();
    let mut tenth = 0;
    loop {
        let (finished, written) = scan(&args.runs, args.episodes)?;
        bar.set_position(written);
        bar.set_message(format!("{finished}/{} runs finished", args.total));
        let now_tenth = written * 10 / all;
        if bar.is_hidden() && now_tenth > tenth && written > 0 {
            tenth = now_tenth;
            let s = start.elapsed().as_secs_f64();
            let left = s / written as f64 * (all - written.min(all)) as f64;
            eprintln!(
                "[runs] {written}/{all} episodes, {finished}/{} runs finished, {s:.0} s, about {left:.0} s left",
                args.total
            );
        }
        if finished >= args.total {
            break;
        }
        std::thread::sleep(Duration::from_secs_f64(args.every));
    }
    bar.finish_and_clear();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Finished runs count whole; a running one counts the episode lines after the header
    /// (capped at the run's episodes); a folder without files counts nothing.
    #[test]
    fn scan_counts_finished_runs_and_written_episodes() {
        let dir = std::env::temp_dir().join(format!("mdnp-watch-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(scan(&dir, 10).unwrap(), (0, 0), "no folder yet");
        for (name, lines, done) in [("a", 3, true), ("b", 4, false), ("c", 30, false)] {
            let run = dir.join(name);
            std::fs::create_dir_all(&run).unwrap();
            let csv: String = std::iter::once("header\n".to_string())
                .chain((0..lines).map(|i| format!("{i}\n")))
                .collect();
            std::fs::write(run.join("episodes.csv"), csv).unwrap();
            if done {
                std::fs::write(run.join("summary.json"), "{}").unwrap();
            }
        }
        std::fs::create_dir_all(dir.join("d")).unwrap();
        assert_eq!(scan(&dir, 10).unwrap(), (1, 10 + 4 + 10));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
