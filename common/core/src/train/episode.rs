//! `episodes.csv`: one [`Episode`] per row, written and read through serde (the columns of
//! `docs/design.md` are the type's fields, in order).

use super::Episode;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// A new episode's counters (all zero) for actor `actor`'s `episode`-th episode (1-based).
pub fn blank_episode(actor: u32, episode: u64) -> Episode {
    Episode {
        actor,
        episode,
        ..Episode::default()
    }
}

/// Streams `episodes.csv` (header first, one row per finished episode, flushed per row).
pub struct EpisodesWriter {
    out: csv::Writer<std::fs::File>,
    path: PathBuf,
}

impl EpisodesWriter {
    /// A new file; the header is written with the first row (or by [`EpisodesWriter::rewrite`]).
    pub fn create(path: &Path) -> Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        Ok(EpisodesWriter {
            out: csv::Writer::from_writer(file),
            path: path.to_path_buf(),
        })
    }

    /// Replace `path` by exactly `episodes` (a temporary file, synced, then renamed), and
    /// continue it: a resumed learner's file holds its checkpoint's episodes and nothing else.
    pub fn rewrite(path: &Path, episodes: &[Episode]) -> Result<Self> {
        let tmp = path.with_extension("csv.resume-tmp");
        {
            let mut w = csv::Writer::from_path(&tmp)
                .with_context(|| format!("cannot create {}", tmp.display()))?;
            if episodes.is_empty() {
                // The header alone (serde writes it with the first row).
                w.write_record(Self::columns())?;
            }
            for e in episodes {
                w.serialize(e)
                    .with_context(|| format!("writing {}", tmp.display()))?;
            }
            w.flush()
                .with_context(|| format!("writing {}", tmp.display()))?;
        }
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("syncing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("cannot append to {}", path.display()))?;
        Ok(EpisodesWriter {
            out: csv::WriterBuilder::new()
                .has_headers(false)
                .from_writer(file),
            path: path.to_path_buf(),
        })
    }

    /// The CSV columns, as serde names them.
    pub fn columns() -> Vec<String> {
        let mut w = csv::Writer::from_writer(Vec::new());
        // An in-memory write of a plain struct cannot fail.
        let _ = w.serialize(Episode::default());
        let bytes = w.into_inner().unwrap_or_default();
        let text = String::from_utf8_lossy(&bytes);
        text.lines()
            .next()
            .unwrap_or_default()
            .split(',')
            .map(str::to_string)
            .collect()
    }

    pub fn write(&mut self, e: &Episode) -> Result<()> {
        self.out
            .serialize(e)
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// The rows of an episodes.csv; a row that does not parse, or a non-finite number in it (a run
/// never writes one), is refused with its line.
pub fn read_episodes(path: &Path) -> Result<Vec<Episode>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    reader
        .deserialize()
        .enumerate()
        .map(|(i, r)| {
            let e: Episode = r.with_context(|| format!("{} row {}", path.display(), i + 2))?;
            for (name, v) in [("return", e.ret), ("eps", e.eps), ("wall_s", e.wall_s)] {
                anyhow::ensure!(
                    v.is_finite(),
                    "{} row {}: `{name}` is {v}; an episodes.csv holds finite numbers (is the file damaged? rerun the run)",
                    path.display(),
                    i + 2
                );
            }
            Ok(e)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_number_in_episodes_csv_is_refused_with_its_row() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.csv");
        let mut a = blank_episode(0, 1);
        a.ret = -3.0;
        let mut b = blank_episode(0, 2);
        b.ret = f64::NAN;
        EpisodesWriter::rewrite(&path, &[a, b]).unwrap();
        let err = format!("{:#}", read_episodes(&path).unwrap_err());
        assert!(
            err.contains("row 3") && err.contains("`return` is NaN"),
            "{err}"
        );
        EpisodesWriter::rewrite(&path, &[a]).unwrap();
        assert_eq!(read_episodes(&path).unwrap(), vec![a]);
    }

    #[test]
    fn episodes_round_trip_through_the_csv_with_the_documented_columns() {
        assert_eq!(
            EpisodesWriter::columns().join(","),
            "actor,episode,return,length,collisions,pothole_visits,safety,explore_steps,explore_safety,reached_goal,eps,policy_version,wall_s,prior_version,incarnation"
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.csv");
        let mut a = blank_episode(3, 7);
        a.ret = -12.5;
        a.safety = 2;
        a.eps = 0.25;
        a.prior_fallbacks = 4; // not a column: read back as 0
        a.incarnation = 41;
        let b = blank_episode(3, 8);
        EpisodesWriter::rewrite(&path, &[a])
            .unwrap()
            .write(&b)
            .unwrap();
        let back = read_episodes(&path).unwrap();
        a.prior_fallbacks = 0;
        assert_eq!(back, vec![a, b]);
        // An empty rewrite still has the header, and appending continues it.
        EpisodesWriter::rewrite(&path, &[])
            .unwrap()
            .write(&b)
            .unwrap();
        assert_eq!(read_episodes(&path).unwrap(), vec![b]);
        // A file from before the incarnation column reads with incarnation 0.
        let old = "actor,episode,return,length,collisions,pothole_visits,safety,explore_steps,explore_safety,reached_goal,eps,policy_version,wall_s\n3,8,0,0,0,0,0,0,0,0,0,0,0\n";
        std::fs::write(&path, old).unwrap();
        assert_eq!(read_episodes(&path).unwrap(), vec![b]);
    }
}
