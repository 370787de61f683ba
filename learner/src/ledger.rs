//! `tasks.csv` in a distributed run's dir: one row per task an update
//! trained on — which update, which actor incarnation sent it under which
//! sequence number, its seed, length and acting policy version.
//!
//! It makes the frame accounting auditable from outside: the lengths of the
//! rows sum to `bimrl_frames_total` and to `metrics.csv`'s frames, and no
//! (actor, incarnation, sequence) appears twice — across actor churn and
//! learner restarts too (the soak drill checks both). Rows are written after
//! the update and before its checkpoint; a resumed run drops the rows of
//! updates its checkpoint does not hold, as the other CSVs do.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::recorder::open_csv_keeping;
use crate::service::Submitted;

/// Where a trained task came from, and its size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TaskOrigin {
    /// The sending actor's id.
    pub actor_id: String,
    /// Its incarnation.
    pub incarnation: u64,
    /// The message's sequence number in that incarnation's stream.
    pub sequence: u64,
    /// Layout seed.
    pub seed: u64,
    /// Steps.
    pub frames: usize,
    /// Version of the weights that acted.
    pub policy_version: u64,
}

impl TaskOrigin {
    /// The origin of a queued task.
    pub fn of(s: &Submitted) -> TaskOrigin {
        TaskOrigin {
            actor_id: s.actor_id.clone(),
            incarnation: s.incarnation,
            sequence: s.sequence,
            seed: s.trajectory.seed,
            frames: s.trajectory.len(),
            policy_version: s.trajectory.policy_version,
        }
    }
}

/// The file's name in the run dir.
pub const LEDGER_FILE: &str = "tasks.csv";

const HEADER: &str = "updates,actor_id,incarnation,sequence,seed,frames,policy_version";

/// An open `tasks.csv`.
pub struct TaskLedger {
    out: BufWriter<File>,
    path: PathBuf,
}

impl TaskLedger {
    /// Opens the ledger of `run_dir`: fresh (`updates == 0`), or keeping the
    /// rows of updates up to `updates` (a resumed run).
    pub fn open(run_dir: &Path, updates: u64) -> Result<TaskLedger> {
        let path = run_dir.join(LEDGER_FILE);
        // A torn last line (a crash mid-write) has no valid update number
        // or too few fields: dropped.
        let keep = |line: &str| {
            line.split(',').count() == 7
                && line
                    .split(',')
                    .next()
                    .and_then(|u| u.parse::<u64>().ok())
                    .is_some_and(|u| u <= updates)
        };
        let file = open_csv_keeping(&path, HEADER, (updates > 0).then_some(&keep))?;
        Ok(TaskLedger {
            out: BufWriter::new(file),
            path,
        })
    }

    /// The rows of update `updates`, flushed.
    pub fn append(&mut self, updates: u64, tasks: &[TaskOrigin]) -> Result<()> {
        for s in tasks {
            // Actor ids are free text from the network: keep the CSV's
            // shape whatever they hold.
            let id: String = s
                .actor_id
                .chars()
                .map(|c| if c == ',' || c.is_control() { '_' } else { c })
                .collect();
            writeln!(
                self.out,
                "{updates},{id},{},{},{},{},{}",
                s.incarnation, s.sequence, s.seed, s.frames, s.policy_version
            )
            .with_context(|| format!("writing {}", self.path.display()))?;
        }
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::rollout::TaskTrajectory;

    fn task(seed: u64, steps: usize) -> TaskTrajectory {
        TaskTrajectory {
            env_id: "MiniGrid-Empty-5x5-v0".into(),
            seed,
            episodes: 4,
            images: vec![0; steps * minigrid::IMAGE_LEN],
            actions: vec![0; steps],
            rewards: vec![0.0; steps],
            episode_start: vec![false; steps],
            terminal_images: Vec::new(),
            behaviour_log_probs: vec![0.0; steps],
            behaviour_values: vec![0.0; steps],
            latent_noise: Vec::new(),
            newness: vec![0.0; steps],
            policy_version: 3,
        }
    }

    fn submitted(id: &str, seq: u64, steps: usize) -> TaskOrigin {
        TaskOrigin::of(&Submitted {
            actor_id: id.into(),
            incarnation: 9,
            sequence: seq,
            trajectory: task(100 + seq, steps),
        })
    }

    #[test]
    fn rows_past_the_resumed_update_and_torn_lines_are_dropped() {
        let dir = std::env::temp_dir().join(format!("bimrl-ledger-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let mut l = TaskLedger::open(&dir, 0).expect("open");
        l.append(1, &[submitted("a", 0, 5), submitted("b,\nx", 1, 7)])
            .expect("append");
        l.append(2, &[submitted("a", 2, 3)]).expect("append");
        drop(l);
        let path = dir.join(LEDGER_FILE);
        let mut text = std::fs::read_to_string(&path).expect("read");
        assert_eq!(text.lines().count(), 4, "{text}");
        assert!(text.contains("1,b__x,9,1,101,7,3"), "{text}");
        text.push_str("2,a,9,3,1");
        std::fs::write(&path, &text).expect("torn line");
        let mut l = TaskLedger::open(&dir, 1).expect("resume at 1");
        l.append(2, &[submitted("a", 4, 2)]).expect("append");
        drop(l);
        let rows: Vec<String> = std::fs::read_to_string(&path)
            .expect("read")
            .lines()
            .skip(1)
            .map(str::to_owned)
            .collect();
        assert_eq!(
            rows,
            ["1,a,9,0,100,5,3", "1,b__x,9,1,101,7,3", "2,a,9,4,104,2,3"]
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
