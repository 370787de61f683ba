//! What a training run leaves in its run dir, for both trainers (in-process
//! and distributed): `metrics.csv` (one row per update), `eval.csv` (one row
//! per held-out evaluation and action mode), periodic checkpoints, and at the
//! end of the budget the final evaluation (`final_eval.csv`, the same
//! held-out tasks for every run, so runs compare task for task), the final
//! weights and the learning-curve PNG; and the same scalars as TensorBoard
//! event files (`events.out.tfevents.*`). A resumed run appends to its CSVs,
//! rebuilds its curve from `eval.csv` and starts a new event file.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use minigrid::{lookup, EnvSpec};
use tch::Device;

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::csv_table::CsvTable;
use crate::eval::{eval_csv_header, eval_csv_row, evaluate_pair, EvalPair, EvalResult, EvalRow};
use crate::tensorboard::EventWriter;
use crate::trainer::{csv_header, write_csv_row, CurvePoint};
use crate::update::{Learner, UpdateStats};

/// Offset (from `EVAL_SEED_BASE`) of the final evaluation's task seeds: far
/// from the periodic evaluations' `updates × 1000`, and the same for every
/// run, method and seed.
pub const FINAL_EVAL_OFFSET: u64 = 1 << 40;

/// The file whose presence marks a run as finished.
pub const FINAL_EVAL_FILE: &str = "final_eval.csv";

/// One row per process that trained the run: where it started (frames,
/// updates), the commit its binary was built from and when, so that a run
/// resumed by another build says which update each build trained.
pub const BUILDS_FILE: &str = "builds.csv";

/// The commit this binary was built from (`-dirty` when its code differed
/// from it; `unknown` outside a git checkout). Set by `build.rs`.
pub const BUILD_COMMIT: &str = env!("BIMRL_BUILD_COMMIT");

const BUILDS_HEADER: &str = "frames,updates,commit,started_unix";

/// Checkpointing of a run.
#[derive(Clone, Debug)]
pub struct CheckpointPolicy {
    /// Every this many updates (0 = only when training stops).
    pub every: u64,
    /// Newest checkpoints kept (≥ 1).
    pub keep: usize,
}

/// The bookkeeping of one run (see the module doc).
pub struct RunRecorder {
    cfg: TrainConfig,
    run_dir: PathBuf,
    device: Device,
    spec: EnvSpec,
    run_id: String,
    checkpoints: CheckpointPolicy,
    csv: File,
    eval_csv: File,
    events: EventWriter,
    curve: Vec<CurvePoint>,
    last_eval: Option<EvalPair>,
    last_checkpoint: u64,
    /// Wall-clock seconds of the run before this process started (restored
    /// from the last `metrics.csv` row on resume).
    wall_before: f64,
    started: std::time::Instant,
    frames_at_start: u64,
    checkpoint_failures: u64,
}

impl RunRecorder {
    /// Opens the run dir for `learner` (fresh, or resumed when it has done
    /// updates): writes `config.toml`, creates or appends to the CSVs.
    pub fn open(
        cfg: &TrainConfig,
        run_dir: &Path,
        device: Device,
        learner: &Learner,
        run_id: &str,
        checkpoints: CheckpointPolicy,
    ) -> Result<RunRecorder> {
        std::fs::create_dir_all(run_dir)
            .with_context(|| format!("creating run dir {}", run_dir.display()))?;
        std::fs::write(run_dir.join("config.toml"), cfg.to_toml())
            .context("writing the resolved config")?;
        let resumed = learner.updates > 0;
        let episodes = cfg.run.episodes_per_task;
        let metrics_path = run_dir.join("metrics.csv");
        let eval_path = run_dir.join("eval.csv");
        let (wall_before, curve) = if resumed {
            (
                wall_clock_at(&read_wall_clock(&metrics_path), learner.updates).unwrap_or(0.0),
                read_curve(&eval_path, learner.updates, episodes),
            )
        } else {
            (0.0, Vec::new())
        };
        let csv = open_csv(&metrics_path, resumed, &csv_header(), learner.updates)?;
        let eval_csv = open_csv(
            &eval_path,
            resumed,
            &eval_csv_header(episodes),
            learner.updates,
        )?;
        let events = EventWriter::create(run_dir, resumed.then_some(learner.frames))?;
        let mut builds = open_csv(
            &run_dir.join(BUILDS_FILE),
            resumed,
            BUILDS_HEADER,
            learner.updates,
        )?;
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        writeln!(
            builds,
            "{},{},{BUILD_COMMIT},{now}",
            learner.frames, learner.updates
        )
        .context("writing builds.csv")?;
        Ok(RunRecorder {
            spec: lookup(&cfg.run.env_id)?,
            cfg: cfg.clone(),
            run_dir: run_dir.to_owned(),
            device,
            run_id: run_id.to_owned(),
            checkpoints,
            csv,
            eval_csv,
            events,
            last_eval: curve.last().map(|p| EvalPair {
                greedy: p.eval.clone(),
                sampled: p.sampled.clone(),
            }),
            curve,
            last_checkpoint: learner.updates,
            wall_before,
            started: std::time::Instant::now(),
            frames_at_start: learner.frames,
            checkpoint_failures: 0,
        })
    }

    /// Periodic checkpoints that could not be written (since this process
    /// started).
    pub fn checkpoint_failures(&self) -> u64 {
        self.checkpoint_failures
    }

    /// Frames per second of this process's training so far.
    pub fn fps(&self, learner: &Learner) -> f64 {
        (learner.frames - self.frames_at_start) as f64
            / self.started.elapsed().as_secs_f64().max(1e-9)
    }

    /// The latest held-out evaluation (greedy and sampled).
    pub fn last_eval(&self) -> Option<&EvalPair> {
        self.last_eval.as_ref()
    }

    /// The headline evaluation of the progress line and `metrics.csv`
    /// (greedy or sampled, as `eval.greedy` says).
    pub fn headline(&self) -> Option<&EvalResult> {
        self.last_eval.as_ref().map(|e| {
            if self.cfg.eval.greedy {
                &e.greedy
            } else {
                &e.sampled
            }
        })
    }

    /// The evaluations so far.
    pub fn curve(&self) -> &[CurvePoint] {
        &self.curve
    }

    /// After each update: evaluates when due (every `eval.every_updates`
    /// updates and at the end of the budget), writes the `metrics.csv` row,
    /// checkpoints when due. Returns the evaluation when one ran.
    pub fn record(
        &mut self,
        learner: &Learner,
        train_returns: &[f64],
        stats: &UpdateStats,
    ) -> Result<Option<EvalPair>> {
        let e = &self.cfg.eval;
        let due = (e.every_updates > 0 && learner.updates % e.every_updates as u64 == 0)
            || learner.frames >= self.cfg.run.total_frames;
        let ran = if due {
            let pair = evaluate_pair(
                &learner.agent.model,
                self.spec,
                self.cfg.run.episodes_per_task,
                e.tasks,
                learner.updates * 1000,
                self.device,
            )?;
            for (mode, r) in [("greedy", &pair.greedy), ("sampled", &pair.sampled)] {
                writeln!(
                    self.eval_csv,
                    "{}",
                    eval_csv_row(learner.frames, learner.updates, mode, r)
                )?;
            }
            self.eval_csv.flush()?;
            self.curve.push(CurvePoint {
                frames: learner.frames,
                updates: learner.updates,
                eval: pair.greedy.clone(),
                sampled: pair.sampled.clone(),
            });
            self.last_eval = Some(pair.clone());
            Some(pair)
        } else {
            None
        };
        let fps = self.fps(learner);
        let wall = self.wall_before + self.started.elapsed().as_secs_f64();
        let headline = self.headline().cloned();
        write_csv_row(
            &mut self.csv,
            learner.frames,
            learner.updates,
            fps,
            wall,
            train_returns,
            headline.as_ref(),
            stats,
        )?;
        self.csv.flush()?;
        self.write_events(learner.frames, fps, train_returns, ran.as_ref(), stats)?;
        if self.checkpoints.every > 0 && learner.updates % self.checkpoints.every == 0 {
            // A failed write (disk full, I/O error) leaves the older
            // checkpoints as they were; training goes on.
            if let Err(err) = self.checkpoint(learner) {
                self.checkpoint_failures += 1;
                tracing::warn!(error = %format!("{err:#}"), failures = self.checkpoint_failures, "checkpoint not written; training goes on");
            }
        }
        Ok(ran)
    }

    /// The update's scalars (and the evaluation's, when one ran) as one
    /// TensorBoard event at `frames`.
    fn write_events(
        &mut self,
        frames: u64,
        fps: f64,
        train_returns: &[f64],
        eval: Option<&EvalPair>,
        stats: &UpdateStats,
    ) -> Result<()> {
        let mut values: Vec<(String, f64)> = vec![("perf/fps".to_owned(), fps)];
        for (k, r) in train_returns.iter().enumerate() {
            values.push((format!("train/return_ep{}", k + 1), *r));
        }
        if let Some(pair) = eval {
            for (mode, r) in [("greedy", &pair.greedy), ("sampled", &pair.sampled)] {
                for (what, per_episode) in [
                    ("return", &r.returns),
                    ("success", &r.success),
                    ("length", &r.lengths),
                ] {
                    for (k, v) in per_episode.iter().enumerate() {
                        values.push((format!("eval_{mode}/{what}_ep{}", k + 1), *v));
                    }
                }
            }
        }
        values.extend(stats.iter().map(|(k, v)| ((*k).to_owned(), *v)));
        self.events
            .scalars(frames, values.iter().map(|(k, v)| (k.as_str(), *v)))?;
        self.events.flush()
    }

    /// Writes a checkpoint now.
    pub fn checkpoint(&mut self, learner: &Learner) -> Result<PathBuf> {
        let dir = checkpoint::save(learner, &self.run_id, &self.run_dir, self.checkpoints.keep)
            .context("writing a checkpoint")?;
        self.last_checkpoint = learner.updates;
        tracing::info!(checkpoint = %dir.display(), updates = learner.updates, "checkpoint written");
        Ok(dir)
    }

    /// When training stops: a checkpoint unless the newest one is current;
    /// at the end of the budget also the final evaluation on
    /// `eval.final_tasks` held-out tasks (greedy and sampled), written to
    /// `final_eval.csv`, and the final weights. The learning-curve PNG in
    /// any case. Returns the final evaluation when one ran.
    pub fn finish(&mut self, learner: &Learner) -> Result<Option<EvalPair>> {
        if learner.updates != self.last_checkpoint || checkpoint::latest(&self.run_dir).is_none() {
            self.checkpoint(learner)?;
        }
        let mut done = None;
        if learner.frames >= self.cfg.run.total_frames {
            let episodes = self.cfg.run.episodes_per_task;
            let pair = evaluate_pair(
                &learner.agent.model,
                self.spec,
                episodes,
                self.cfg.eval.final_tasks,
                FINAL_EVAL_OFFSET,
                self.device,
            )?;
            learner
                .agent
                .save(&self.run_dir.join("final"))
                .context("saving final weights")?;
            // Written last and atomically: its presence means "finished".
            let mut text = eval_csv_header(episodes);
            for (mode, r) in [("greedy", &pair.greedy), ("sampled", &pair.sampled)] {
                text.push('\n');
                text.push_str(&eval_csv_row(learner.frames, learner.updates, mode, r));
            }
            text.push('\n');
            let tmp = self.run_dir.join("final_eval.tmp");
            std::fs::write(&tmp, text).context("writing the final evaluation")?;
            std::fs::rename(&tmp, self.run_dir.join(FINAL_EVAL_FILE))
                .context("writing the final evaluation")?;
            done = Some(pair);
        }
        if !self.curve.is_empty() {
            crate::plot::learning_curve(
                &self.curve,
                &self.cfg,
                &self.run_dir.join("learning_curve.png"),
            )
            .context("drawing the learning curve")?;
        }
        Ok(done)
    }
}

/// Opens `path` for appending (resumed runs, dropping rows past `updates`:
/// they belong to updates the checkpoint does not hold) or creates it with
/// `header`.
fn open_csv(path: &Path, resumed: bool, header: &str, updates: u64) -> Result<File> {
    let keep = |line: &str| row_updates(line).is_some_and(|u| u <= updates);
    open_csv_keeping(path, header, resumed.then_some(&keep))
}

/// Opens one of a run dir's CSVs for appending. With `keep` (a resumed run)
/// an existing file keeps the rows `keep` accepts — not those of updates past
/// the checkpoint, nor a torn last line. A file written by a build with fewer
/// columns is rewritten under `header` (its cells moved by column name, the
/// new columns `NaN` in its rows), so a diagnostic column can be added without
/// stranding the runs in flight; a file holding a column this build does not
/// write is refused, naming it, and left as it was. Otherwise, or when there
/// is no file, it starts fresh with `header`.
pub(crate) fn open_csv_keeping(
    path: &Path,
    header: &str,
    keep: Option<&dyn Fn(&str) -> bool>,
) -> Result<File> {
    if let Some(keep) = keep.filter(|_| path.is_file()) {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let old_header = text.lines().next().unwrap_or_default();
        let rows = migrate_rows(old_header, header, text.lines().skip(1)).with_context(|| {
            format!(
                "{} was written by another version: move it away or start a new run dir",
                path.display()
            )
        })?;
        let mut body = format!("{header}\n");
        for line in rows.iter().filter(|line| keep(line)) {
            body.push_str(line);
            body.push('\n');
        }
        std::fs::write(path, body).with_context(|| format!("rewriting {}", path.display()))?;
        return OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()));
    }
    let mut f = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    writeln!(f, "{header}")?;
    Ok(f)
}

/// The rows of a CSV with `old` columns rewritten for `new` ones: cells by
/// column name, `NaN` where `old` lacks the column, and a row with another
/// cell count than `old` (a torn last line) dropped; under an unchanged header
/// the rows come back as they are. Refused when `old` has a column `new`
/// lacks (its data would be lost) or names a column twice.
fn migrate_rows<'a>(
    old: &str,
    new: &str,
    rows: impl Iterator<Item = &'a str>,
) -> Result<Vec<String>> {
    if old == new {
        return Ok(rows.map(str::to_owned).collect());
    }
    let old_cols: Vec<&str> = old.split(',').collect();
    let new_cols: Vec<&str> = new.split(',').collect();
    let lost: Vec<&str> = old_cols
        .iter()
        .filter(|c| !new_cols.contains(c))
        .copied()
        .collect();
    if !lost.is_empty() {
        bail!(
            "it has columns this build does not write: {}",
            lost.join(", ")
        );
    }
    if (1..old_cols.len()).any(|i| old_cols[..i].contains(&old_cols[i])) {
        bail!("its header names a column twice: {old}");
    }
    // new column i takes old cell source[i], or NaN.
    let source: Vec<Option<usize>> = new_cols
        .iter()
        .map(|c| old_cols.iter().position(|o| o == c))
        .collect();
    Ok(rows
        .filter_map(|row| {
            let cells: Vec<&str> = row.split(',').collect();
            (cells.len() == old_cols.len()).then(|| {
                source
                    .iter()
                    .map(|s| s.map_or("NaN", |i| cells[i]))
                    .collect::<Vec<_>>()
                    .join(",")
            })
        })
        .collect())
}

/// The `updates` column (the second) of a CSV row.
fn row_updates(line: &str) -> Option<u64> {
    line.split(',').nth(1)?.parse().ok()
}

/// `(updates, wall_s)` per row of a run's `metrics.csv`: the run's wall
/// clock after each update, summed over resumes (none before its first
/// update, or from a file without those columns).
pub fn read_wall_clock(path: &Path) -> Vec<(u64, f64)> {
    let Ok(table) = CsvTable::read(path) else {
        return Vec::new();
    };
    match (table.column("updates"), table.column("wall_s")) {
        (Some(u), Some(w)) => table.pairs(u, w),
        _ => Vec::new(),
    }
}

/// The wall clock of the last row of `rows` (from [`read_wall_clock`]) at
/// or before `updates`.
pub fn wall_clock_at(rows: &[(u64, f64)], updates: u64) -> Option<f64> {
    rows.iter()
        .filter(|(u, _)| *u <= updates)
        .map(|(_, wall)| *wall)
        .next_back()
}

/// The evaluations of `eval.csv` up to `updates`, greedy and sampled rows
/// paired.
fn read_curve(path: &Path, updates: u64, episodes: usize) -> Vec<CurvePoint> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    let mut curve: Vec<CurvePoint> = Vec::new();
    // Torn lines (a crash mid-write) are skipped.
    let rows = text
        .lines()
        .skip(1)
        .filter_map(|l| EvalRow::parse(l, episodes));
    for row in rows.filter(|r| r.updates <= updates) {
        match row.mode.as_str() {
            "greedy" => curve.push(CurvePoint {
                frames: row.frames,
                updates: row.updates,
                eval: row.result(),
                sampled: row.result(),
            }),
            "sampled" => {
                if let Some(p) = curve.last_mut().filter(|p| p.updates == row.updates) {
                    p.sampled = row.result();
                }
            }
            _ => {}
        }
    }
    curve
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trainer::{train_in_process, InProcessOptions};

    fn tiny(frames: u64) -> TrainConfig {
        let text = format!(
            "[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\"\ntotal_frames = {frames}\n[sampler]\nnum_envs = 2\n\
             tasks_per_update = 2\nupdate_budget = \"tasks\"\n[ppo]\nminibatches = 1\nepochs = 1\n[elbo]\nelbo_times = 2\ndecode_times = 2\n\
             buffer_tasks_per_minibatch = 0\n[value_prediction]\ntimes = 2\ndecode_times = 2\n\
             [eval]\nevery_updates = 2\ntasks = 2\nfinal_tasks = 3\n"
        );
        TrainConfig::resolve("bimrl", Some(&text)).expect("config")
    }

    fn column(path: &Path, name: &str) -> Vec<String> {
        let text = std::fs::read_to_string(path).expect("csv");
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().expect("header").split(',').collect();
        let col = header.iter().position(|c| *c == name).expect("column");
        lines
            .map(|l| l.split(',').nth(col).expect("cell").to_owned())
            .collect()
    }

    #[test]
    fn a_checkpoint_that_cannot_be_written_is_counted_and_training_goes_on() {
        let dir = std::env::temp_dir().join(format!("bimrl-ckpt-fail-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // Update 2's checkpoint write fails (as on a full disk), after its
        // temporary dir was made.
        checkpoint::FAIL_SAVE_AT.with(|f| f.set(Some(2)));
        let opts = InProcessOptions {
            resume: false,
            checkpoints: CheckpointPolicy { every: 1, keep: 10 },
            ..Default::default()
        };
        let done = train_in_process(tiny(1500), &dir, Device::Cpu, &opts, |_| {});
        checkpoint::FAIL_SAVE_AT.with(|f| f.set(None));
        let done = done.expect("runs");
        assert!(done.updates >= 3, "{} updates", done.updates);
        let kept: Vec<u64> = checkpoint::list(&dir).iter().map(|(u, _)| *u).collect();
        assert!(
            !kept.contains(&2) && kept.contains(&1) && kept.contains(&3),
            "{kept:?}"
        );
        assert!(dir.join(FINAL_EVAL_FILE).is_file());
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A stop request (the binary's SIGTERM) ends the run at the next
    /// boundary with a checkpoint of the last update even when the schedule
    /// writes none (`every: 0`), and no final evaluation; `--resume` goes on
    /// from that update.
    #[test]
    fn a_stopped_in_process_run_checkpoints_its_last_update_and_resumes_from_it() {
        use std::sync::atomic::Ordering;
        let dir = std::env::temp_dir().join(format!("bimrl-stop-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let opts = InProcessOptions {
            resume: true,
            checkpoints: CheckpointPolicy { every: 0, keep: 10 },
            ..Default::default()
        };
        let stop = opts.stop.clone();
        let mut lines = Vec::new();
        let first = train_in_process(tiny(100_000), &dir, Device::Cpu, &opts, |line| {
            if line.starts_with("update     2 ") {
                stop.store(true, Ordering::SeqCst);
            }
            lines.push(line.to_owned());
        })
        .expect("run");
        assert!(first.stopped, "{lines:?}");
        assert_eq!(first.updates, 2, "stops at the next boundary: {lines:?}");
        assert!(lines
            .last()
            .is_some_and(|l| l.starts_with("stop requested")));
        let kept: Vec<u64> = checkpoint::list(&dir).iter().map(|(u, _)| *u).collect();
        assert_eq!(kept, [2]);
        assert!(!dir.join(FINAL_EVAL_FILE).exists() && first.final_eval.is_none());
        opts.stop.store(false, Ordering::SeqCst);
        let mut resumed = String::new();
        let again = train_in_process(tiny(first.frames + 1), &dir, Device::Cpu, &opts, |line| {
            if resumed.is_empty() {
                resumed = line.to_owned();
            }
        })
        .expect("resumed run");
        assert!(resumed.contains("(update 2, "), "{resumed}");
        assert!(!again.stopped && again.updates > 2);
        assert!(dir.join(FINAL_EVAL_FILE).is_file());
        let updates = column(&dir.join("metrics.csv"), "updates");
        let want: Vec<String> = (1..=again.updates).map(|u| u.to_string()).collect();
        assert_eq!(updates, want);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_resumed_run_migrates_csvs_of_fewer_columns_and_refuses_unknown_ones() {
        let dir = std::env::temp_dir().join(format!("bimrl-csv-cols-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let opts = InProcessOptions {
            resume: true,
            checkpoints: CheckpointPolicy { every: 1, keep: 10 },
            ..Default::default()
        };
        let first = train_in_process(tiny(800), &dir, Device::Cpu, &opts, |_| {}).expect("run");
        let csv = dir.join("metrics.csv");
        let text = std::fs::read_to_string(&csv).expect("csv");
        std::fs::write(&csv, text.replacen("frames,", "frames,old_column,", 1)).expect("edit");
        let err = train_in_process(tiny(first.frames + 1), &dir, Device::Cpu, &opts, |_| {})
            .err()
            .map(|e| format!("{e:#}"))
            .unwrap_or_default();
        assert!(err.contains("does not write: old_column"), "{err}");
        assert!(std::fs::read_to_string(&csv)
            .expect("csv")
            .contains("old_column"));

        // A file from a build without the `fps` column resumes, NaN there.
        let older: String = text
            .lines()
            .map(|l| {
                let mut cells: Vec<&str> = l.split(',').collect();
                cells.remove(2);
                cells.join(",") + "\n"
            })
            .collect();
        assert!(older.starts_with("frames,updates,wall_s,"));
        std::fs::write(&csv, &older).expect("edit");
        let again = train_in_process(tiny(first.frames + 1), &dir, Device::Cpu, &opts, |_| {})
            .expect("a run resumed across a new column");
        assert!(again.updates > first.updates);
        let fps = column(&csv, "fps");
        let kept = first.updates as usize;
        assert!(fps[..kept].iter().all(|c| c == "NaN"), "{fps:?}");
        assert!(fps[kept..].iter().all(|c| c != "NaN"), "{fps:?}");
        assert_eq!(column(&csv, "frames").len(), again.updates as usize);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn an_in_process_run_resumes_from_its_newest_checkpoint_without_duplicate_rows() {
        let dir = std::env::temp_dir().join(format!("bimrl-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let opts = InProcessOptions {
            resume: true,
            checkpoints: CheckpointPolicy { every: 1, keep: 10 },
            ..Default::default()
        };
        // Empty-5x5 tasks are ≤ 400 steps: 3 updates of 2 tasks fit 1500 frames.
        let first = train_in_process(tiny(1500), &dir, Device::Cpu, &opts, |_| {}).expect("run");
        assert!(dir.join(FINAL_EVAL_FILE).is_file() && dir.join("final").is_dir());
        let n = first.updates;
        assert!(n >= 2, "{n} updates");
        // A kill after update n − 1's checkpoint: the newest one and the
        // final evaluation are gone, the CSVs already hold update n.
        std::fs::remove_dir_all(checkpoint::checkpoint_dir(&dir, n)).expect("rm");
        std::fs::remove_file(dir.join(FINAL_EVAL_FILE)).expect("rm");
        let again = train_in_process(tiny(first.frames + 1), &dir, Device::Cpu, &opts, |_| {})
            .expect("resumed run");
        assert!(again.updates >= n);
        let updates: Vec<u64> = column(&dir.join("metrics.csv"), "updates")
            .iter()
            .map(|u| u.parse().expect("int"))
            .collect();
        let want: Vec<u64> = (1..=again.updates).collect();
        assert_eq!(updates, want, "one row per update, in order");
        let wall: Vec<f64> = column(&dir.join("metrics.csv"), "wall_s")
            .iter()
            .map(|w| w.parse().expect("float"))
            .collect();
        assert!(
            wall.windows(2).all(|w| w[1] >= w[0]),
            "wall clock restarts: {wall:?}"
        );
        let modes = column(&dir.join("eval.csv"), "mode");
        assert_eq!(modes.len() % 2, 0);
        assert!(
            modes.chunks(2).all(|c| c == ["greedy", "sampled"]),
            "{modes:?}"
        );
        let final_rows = column(&dir.join(FINAL_EVAL_FILE), "tasks");
        assert_eq!(final_rows, ["3", "3"]);
        // One builds.csv row per process: the fresh start and the resume
        // (from update n − 1's checkpoint), each naming this build.
        let starts = column(&dir.join(BUILDS_FILE), "updates");
        assert_eq!(starts, ["0".to_owned(), (n - 1).to_string()]);
        let commits = column(&dir.join(BUILDS_FILE), "commit");
        assert!(!BUILD_COMMIT.is_empty() && !BUILD_COMMIT.contains(','));
        assert_eq!(commits, [BUILD_COMMIT, BUILD_COMMIT]);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Under `update_budget = "frames"` an update holds about
    /// `tasks_per_update` × H+ frames in at least `tasks_per_update` tasks,
    /// and the task counter that places the training seeds after a resume
    /// goes on from the checkpoint.
    #[test]
    fn an_update_under_a_frame_budget_is_about_its_frames_and_resumes_its_task_count() {
        let dir = std::env::temp_dir().join(format!("bimrl-frame-budget-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let opts = InProcessOptions {
            resume: true,
            checkpoints: CheckpointPolicy { every: 1, keep: 10 },
            ..Default::default()
        };
        let cfg = |frames| {
            let mut cfg = tiny(frames);
            cfg.sampler.update_budget = crate::config::UpdateBudget::Frames;
            cfg
        };
        let horizon = cfg(0).horizon() as u64;
        let budget = 2 * horizon;
        let first =
            train_in_process(cfg(2 * budget), &dir, Device::Cpu, &opts, |_| {}).expect("run");
        let n = first.updates;
        assert!(n >= 2, "{n} updates");
        std::fs::remove_dir_all(checkpoint::checkpoint_dir(&dir, n)).expect("rm");
        std::fs::remove_file(dir.join(FINAL_EVAL_FILE)).expect("rm");
        let again = train_in_process(cfg(first.frames + budget), &dir, Device::Cpu, &opts, |_| {})
            .expect("resumed run");
        let ints = |name| -> Vec<u64> {
            column(&dir.join("metrics.csv"), name)
                .iter()
                .map(|v| v.parse::<f64>().expect("number") as u64)
                .collect()
        };
        let (frames, tasks) = (ints("frames"), ints("tasks"));
        assert_eq!(frames.len() as u64, again.updates);
        let mut before = 0;
        for (f, t) in frames.iter().zip(&tasks) {
            // At most one task in flight per slot (2) past the budget.
            assert!(
                f - before <= budget + 2 * horizon,
                "an update of {} frames",
                f - before
            );
            assert!(*t >= 2, "{t} tasks");
            before = *f;
        }
        let (_, newest) = checkpoint::list(&dir).pop().expect("a checkpoint");
        let meta = checkpoint::read_meta(&newest).expect("meta");
        assert_eq!(meta.updates, again.updates);
        assert_eq!(meta.tasks, Some(tasks.iter().sum()));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_csv_from_a_build_with_fewer_columns_is_migrated_by_name() {
        let dir = std::env::temp_dir().join(format!("bimrl-csv-migrate-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("metrics.csv");
        // Written by an older build: no `b` column, `d` before `c`; the
        // last line was torn by a kill.
        std::fs::write(&path, "frames,updates,d,c\n10,1,4,3\n20,2,8,6\n30,3,1\n").expect("write");
        let keep = |line: &str| row_updates(line).is_some_and(|u| u <= 2);
        let mut f = open_csv_keeping(&path, "frames,updates,b,c,d", Some(&keep)).expect("open");
        writeln!(f, "30,3,0.5,9,12").expect("append");
        drop(f);
        assert_eq!(
            std::fs::read_to_string(&path).expect("read"),
            "frames,updates,b,c,d\n10,1,NaN,3,4\n20,2,NaN,6,8\n30,3,0.5,9,12\n"
        );
        // The same header again: rows kept as they are.
        let again = open_csv_keeping(&path, "frames,updates,b,c,d", Some(&keep)).expect("reopen");
        drop(again);
        assert_eq!(
            std::fs::read_to_string(&path).expect("read"),
            "frames,updates,b,c,d\n10,1,NaN,3,4\n20,2,NaN,6,8\n"
        );

        // A column this build does not write is refused, by name, and the
        // file is left alone.
        let before = std::fs::read_to_string(&path).expect("read");
        let err = format!(
            "{:#}",
            open_csv_keeping(&path, "frames,updates,c,d", Some(&keep)).expect_err("a lost column")
        );
        assert!(err.contains("metrics.csv"), "{err}");
        assert!(err.contains("does not write: b"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).expect("read"), before);
        std::fs::remove_dir_all(&dir).ok();
    }
}
