//! Trajectory recording (`--record PATH`) in the trajectory CSV of `docs/design.md`:
//! `episode,step,sx,sy,ax,ay,reward,nsx,nsy,collision,pothole,terminated,truncated,source`,
//! `ax,ay` the action as executed (after clipping); `step` counts from 0 within an episode;
//! `source` who chose the action: `greedy`, `prior`, `uniform` or `fallback`.

use crate::domain::Step;
use crate::explore::Source;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// One row of the trajectory CSV (its fields are the columns, in order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryRow {
    pub episode: u64,
    pub step: u32,
    pub sx: f64,
    pub sy: f64,
    pub ax: f64,
    pub ay: f64,
    pub reward: f64,
    pub nsx: f64,
    pub nsy: f64,
    pub collision: u8,
    pub pothole: u8,
    pub terminated: u8,
    pub truncated: u8,
    pub source: String,
}

pub struct TrajectoryWriter {
    out: csv::Writer<BufWriter<File>>,
    path: PathBuf,
}

impl TrajectoryWriter {
    pub fn create(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let file = File::create(path)
            .with_context(|| format!("cannot create trajectory file {}", path.display()))?;
        let out = csv::Writer::from_writer(BufWriter::new(file));
        Ok(TrajectoryWriter {
            out,
            path: path.to_path_buf(),
        })
    }

    pub fn write(
        &mut self,
        episode: u64,
        step_index: u32,
        step: &Step,
        source: Source,
    ) -> Result<()> {
        self.out
            .serialize(TrajectoryRow {
                episode,
                step: step_index,
                sx: step.state[0],
                sy: step.state[1],
                ax: step.action[0],
                ay: step.action[1],
                reward: step.reward,
                nsx: step.next_state[0],
                nsy: step.next_state[1],
                collision: step.collision as u8,
                pothole: step.pothole_visit as u8,
                terminated: step.terminated as u8,
                truncated: step.truncated as u8,
                source: source.name().into(),
            })
            .with_context(|| format!("writing {}", self.path.display()))
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

impl Drop for TrajectoryWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The columns of `docs/design.md`.
    const TRAJECTORY_HEADER: [&str; 14] = [
        "episode",
        "step",
        "sx",
        "sy",
        "ax",
        "ay",
        "reward",
        "nsx",
        "nsy",
        "collision",
        "pothole",
        "terminated",
        "truncated",
        "source",
    ];
    use crate::domain::{Domain, Env};
    use rand::{Rng, SeedableRng};

    #[test]
    fn recorded_rows_chain_and_reset_between_episodes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("traj.csv");
        let mut domain = Domain::cross();
        domain.max_steps = 30;
        let mut env = Env::target(&domain);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        {
            let mut w = TrajectoryWriter::create(&path).unwrap();
            for episode in 0..3u64 {
                env.reset();
                for t in 0.. {
                    let a = [rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5)];
                    let st = env.step(a).unwrap();
                    let source = if t % 2 == 0 {
                        Source::Greedy
                    } else {
                        Source::Uniform
                    };
                    w.write(episode, t, &st, source).unwrap();
                    if st.done() {
                        break;
                    }
                }
            }
        }
        let mut reader = csv::Reader::from_path(&path).unwrap();
        assert_eq!(
            reader.headers().unwrap().iter().collect::<Vec<_>>(),
            TRAJECTORY_HEADER
        );
        let records: Vec<csv::StringRecord> = reader.records().map(|r| r.unwrap()).collect();
        for r in &records {
            let want = if r[1].parse::<u32>().unwrap() % 2 == 0 {
                "greedy"
            } else {
                "uniform"
            };
            assert_eq!(&r[13], want);
        }
        let rows: Vec<Vec<f64>> = records
            .iter()
            .map(|r| {
                r.iter()
                    .take(13)
                    .map(|v| v.parse::<f64>().unwrap())
                    .collect()
            })
            .collect();
        assert_eq!(rows.len(), 90);
        for pair in rows.windows(2) {
            let (a, b) = (&pair[0], &pair[1]);
            if a[0] == b[0] {
                assert_eq!(
                    (a[7], a[8]),
                    (b[2], b[3]),
                    "nsx,nsy of a row is sx,sy of the next"
                );
                assert_eq!(b[1], a[1] + 1.0);
            } else {
                assert_eq!((b[2], b[3]), (domain.task.start[0], domain.task.start[1]));
                assert_eq!(b[1], 0.0);
            }
            assert!(
                a[4].abs() <= 1.0 && a[5].abs() <= 1.0,
                "actions recorded after clipping"
            );
        }
        // The 30th step of each episode is truncated, never terminated.
        assert!(rows
            .iter()
            .filter(|r| r[1] == 29.0)
            .all(|r| r[12] == 1.0 && r[11] == 0.0));
    }
}
