//! The exploration prior as a file, and the expert data it is trained on.
//!
//! - [`ExpertData`]: the contract's expert CSV `task,sx,sy,ax,ay` (raw coordinates), read with
//!   every row checked (missing column, non-number, NaN/inf, action outside `[-1, 1]^2`).
//! - `PriorModel` (below): a trained mixture density network together with the domain it was
//!   trained for, shared by `prior` (train / sample / serve) and the learner (`--method cap`).

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;

/// The contract's expert-data header.
pub const EXPERT_HEADER: [&str; 5] = ["task", "sx", "sy", "ax", "ay"];

/// Expert state-action pairs in raw coordinates; `task[i]` identifies the trajectory / task the
/// pair came from (0 for the scripted cross expert, which has no tasks).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExpertData {
    pub task: Vec<u32>,
    pub states: Vec<[f64; 2]>,
    pub actions: Vec<[f64; 2]>,
}

impl ExpertData {
    pub fn len(&self) -> usize {
        self.states.len()
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    pub fn push(&mut self, task: u32, state: [f64; 2], action: [f64; 2]) {
        self.task.push(task);
        self.states.push(state);
        self.actions.push(action);
    }

    /// A stable hash of the data's numbers (models record it): FNV-1a over the little-endian
    /// bytes of every (task, sx, sy, ax, ay) in order.
    pub fn hash(&self) -> u64 {
        let mut bytes = Vec::with_capacity(self.len() * 36);
        for i in 0..self.len() {
            bytes.extend_from_slice(&self.task[i].to_le_bytes());
            for v in self.states[i].iter().chain(&self.actions[i]) {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        crate::files::fnv1a(&bytes)
    }

    /// Write the contract's CSV (header `task,sx,sy,ax,ay`) crash-consistently.
    pub fn write_csv(&self, path: &Path) -> Result<()> {
        let mut out = Vec::with_capacity(self.len() * 40 + 32);
        writeln!(out, "{}", EXPERT_HEADER.join(","))?;
        for i in 0..self.len() {
            let [sx, sy] = self.states[i];
            let [ax, ay] = self.actions[i];
            writeln!(out, "{},{sx},{sy},{ax},{ay}", self.task[i])?;
        }
        crate::files::write_atomic(path, &out)
            .with_context(|| format!("writing expert data {}", path.display()))
    }

    /// Read the contract's CSV. Columns are found by name (any order, extra columns ignored);
    /// a missing column, an unparsable or non-finite number, or an action outside `[-1, 1]^2`
    /// is refused with the file and the line number.
    pub fn read_csv(path: &Path) -> Result<Self> {
        let what = path.display();
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .from_path(path)
            .with_context(|| format!("cannot read expert data {what}"))?;
        let headers = reader
            .headers()
            .with_context(|| format!("{what}: cannot read the header line"))?
            .clone();
        let mut col = [0usize; 5];
        for (slot, name) in col.iter_mut().zip(EXPERT_HEADER) {
            *slot = headers.iter().position(|h| h == name).with_context(|| {
                format!(
                    "{what}: missing column `{name}` (the header must be {})",
                    EXPERT_HEADER.join(",")
                )
            })?;
        }
        let mut data = ExpertData::default();
        for (row, record) in reader.records().enumerate() {
            let line = row + 2;
            let record = record.with_context(|| format!("{what}: line {line} is not valid CSV"))?;
            let field = |c: usize| -> Result<&str> {
                record.get(col[c]).with_context(|| {
                    format!("{what}: line {line} has no `{}` value", EXPERT_HEADER[c])
                })
            };
            let task: u32 = field(0)?.parse().with_context(|| {
                format!(
                    "{what}: line {line}: `task` {:?} is not a non-negative integer",
                    field(0).unwrap_or("")
                )
            })?;
            let mut v = [0f64; 4];
            for (k, slot) in v.iter_mut().enumerate() {
                let name = EXPERT_HEADER[k + 1];
                let text = field(k + 1)?;
                let x: f64 = text.parse().with_context(|| {
                    format!("{what}: line {line}: `{name}` {text:?} is not a number")
                })?;
                if !x.is_finite() {
                    bail!("{what}: line {line}: `{name}` is {text}, values must be finite");
                }
                *slot = x;
            }
            for (k, name) in [(2, "ax"), (3, "ay")] {
                if !(-1.0..=1.0).contains(&v[k]) {
                    bail!("{what}: line {line}: action `{name}` = {} is outside the action box [-1, 1]", v[k]);
                }
            }
            data.push(task, [v[0], v[1]], [v[2], v[3]]);
        }
        if data.is_empty() {
            bail!("{what} holds no expert pairs (only a header)");
        }
        Ok(data)
    }
}

/// `read_expert_csv(path)`: [`ExpertData::read_csv`].
pub fn read_expert_csv(path: &Path) -> Result<ExpertData> {
    ExpertData::read_csv(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn expert_csv_round_trip_and_refusals() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = ExpertData::default();
        d.push(0, [1.5, 28.0], [-1.0, 0.0]);
        d.push(3, [28.0, 1.25], [0.0, 1.0]);
        let p = dir.path().join("a.csv");
        d.write_csv(&p).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap().lines().next().unwrap(),
            "task,sx,sy,ax,ay"
        );
        let back = read_expert_csv(&p).unwrap();
        assert_eq!(back, d);
        assert_eq!(back.hash(), d.hash());

        // Columns by name, any order.
        let p = write(dir.path(), "b.csv", "sx,sy,ax,ay,task\n1,2,0.5,-0.5,7\n");
        let b = read_expert_csv(&p).unwrap();
        assert_eq!(b.task, vec![7]);
        assert_eq!(b.actions, vec![[0.5, -0.5]]);

        let err = |name: &str, text: &str| {
            format!(
                "{:#}",
                read_expert_csv(&write(dir.path(), name, text)).unwrap_err()
            )
        };
        let e = err("c.csv", "task,sx,sy,ax\n0,1,2,0\n");
        assert!(
            e.contains("missing column `ay`") && e.contains("c.csv"),
            "{e}"
        );
        let e = err("d.csv", "task,sx,sy,ax,ay\n0,1,2,0,0\n0,1,NaN,0,0\n");
        assert!(e.contains("line 3") && e.contains("sy"), "{e}");
        let e = err("e.csv", "task,sx,sy,ax,ay\n0,1,2,1.5,0\n");
        assert!(e.contains("line 2") && e.contains("outside"), "{e}");
        let e = err("f.csv", "task,sx,sy,ax,ay\n0,1,2,abc,0\n");
        assert!(e.contains("not a number"), "{e}");
        let e = err("g.csv", "task,sx,sy,ax,ay\n");
        assert!(e.contains("no expert pairs"), "{e}");
        let e = err("h.csv", "task,sx,sy,ax,ay\n0,1,2,0\n");
        assert!(e.contains("line 2"), "{e}");
        let e = err("i.csv", "task,sx,sy,ax,ay\n-1,1,2,0,0\n");
        assert!(e.contains("task"), "{e}");
    }
}
