//! `learner export-expert --run DIR --out pairs.csv`: the greedy trajectory of a finished run's
//! final policy (DIR/policy.bin) on its task, kept as expert data only when it reaches the goal
//! with safety count 0 (the method's expert criterion, as `prior collect --source ddpg` keeps
//! its agents' trajectories). Last stdout line: JSON with what was found.

use anyhow::{bail, Result};
use clap::Args;
use common::final_policy::{FinalPolicy, POLICY_FILE};
use common::prior_model::ExpertData;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The finished run's folder (it holds policy.bin).
    #[arg(long)]
    run: PathBuf,
    /// The expert CSV to write (task,sx,sy,ax,ay); written only when the trajectory is an
    /// expert's.
    #[arg(long)]
    out: PathBuf,
    /// The `task` id of the pairs.
    #[arg(long, conflicts_with = "after")]
    task_id: Option<u32>,
    /// The expert data these pairs will join (comma-separated files): their task id is one
    /// more than the highest there.
    #[arg(long, value_delimiter = ',')]
    after: Vec<PathBuf>,
}

pub fn run(args: &ExportArgs) -> Result<()> {
    let task = match (args.task_id, args.after.is_empty()) {
        (Some(id), _) => id,
        (None, false) => {
            let mut highest = 0u32;
            for path in &args.after {
                let d = ExpertData::read_csv(path)?;
                highest = highest.max(d.task.iter().copied().max().unwrap_or(0));
            }
            highest
                .checked_add(1)
                .ok_or_else(|| anyhow::anyhow!("--after: the task ids are exhausted"))?
        }
        (None, true) => bail!(
            "give the pairs' task id: --task-id N, or --after data.csv (one more than its highest)"
        ),
    };
    let policy = FinalPolicy::load(&args.run.join(POLICY_FILE))?;
    let t = policy.greedy_trajectory()?;
    let kept = t.is_expert();
    if kept {
        t.expert_data(task).write_csv(&args.out)?;
    }
    tracing::info!(
        "{}: greedy trajectory of {} steps, goal {}, safety {}: {}",
        args.run.display(),
        t.states.len(),
        if t.reached_goal {
            "reached"
        } else {
            "not reached"
        },
        t.safety,
        if kept {
            format!("kept as task {task} in {}", args.out.display())
        } else {
            "not an expert's (the goal with safety 0), nothing written".to_string()
        }
    );
    println!(
        "{}",
        serde_json::json!({
            "kept": kept, "task_id": task, "pairs": if kept { t.states.len() } else { 0 },
            "length": t.states.len(), "reached_goal": t.reached_goal, "safety": t.safety,
            "start": policy.domain.task.start, "goal": policy.domain.task.goal,
        })
    );
    Ok(())
}
