//! The study runner (`learner study SPEC.toml`): a grid of training runs —
//! tasks × variants × seeds, in groups — each an in-process training child
//! process with one libtorch thread, `jobs` at a time, one run dir per
//! (task, variant, seed). It survives interruption: started again it skips
//! finished runs (those with a `final_eval.csv`) and resumes unfinished ones
//! from their newest checkpoint. While it runs it shows a table of the runs.
//! A bad spec is refused before anything starts, naming the field. A group
//! with `actors = N` trains through the distributed path instead: a learner
//! child serving gRPC on a local port and N actor children (`procs`).

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::future::Future;
use std::io::{IsTerminal, Write as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use crate::config::TrainConfig;
use crate::csv_table::CsvTable;
use crate::recorder::FINAL_EVAL_FILE;

mod procs;

pub use procs::Binaries;
use procs::RunProcs;

/// One group of the grid: every task × variant × seed.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyGroup {
    /// MiniGrid env ids.
    pub tasks: Vec<String>,
    /// Variants (`common::model::PRESETS`).
    pub variants: Vec<String>,
    /// Seeds (the config's `run.seed`).
    pub seeds: Vec<i64>,
    /// Frame budget of this group's runs (default: the study's).
    pub frames: Option<u64>,
    /// Train through the distributed path: a learner serving gRPC on a
    /// local port and this many actor processes (default: in-process).
    pub actors: Option<usize>,
    /// A distributed group's learner `--max-policy-lag` (default: the
    /// learner's). 0 trains only on tasks acted by the current weights, as
    /// in-process runs do; the run's method gains `-lagK`.
    pub max_policy_lag: Option<u64>,
    /// The name of a treatment arm: this group's runs train under
    /// `overrides` (merged over the study's) and are their own method,
    /// `VARIANT+ARM`, with their own run dirs, beside the plain variant's
    /// runs in the same figures and tables.
    pub arm: Option<String>,
    /// The arm's training-config TOML table (needs `arm`: runs under other
    /// settings must not share a run dir with the plain variant's).
    pub overrides: Option<toml::Table>,
}

/// A study spec (TOML).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudySpec {
    /// Name, used in the report.
    pub name: String,
    /// Where the run dirs go, relative to the spec file's directory.
    pub out_dir: PathBuf,
    /// Frame budget per run.
    pub frames: u64,
    /// Runs at a time (default: the machine's cores).
    pub jobs: Option<usize>,
    /// Held-out tasks per evaluation during training.
    pub eval_tasks: Option<usize>,
    /// Held-out tasks of each run's final evaluation.
    pub final_tasks: Option<usize>,
    /// Evaluate every this many updates.
    pub eval_every_updates: Option<usize>,
    /// Checkpoint every this many updates.
    pub checkpoint_every: Option<u64>,
    /// The grid.
    pub group: Vec<StudyGroup>,
    /// A training-config TOML table merged into every run's config (any
    /// subset of `configs/bimrl.toml`'s fields).
    pub overrides: Option<toml::Table>,
}

/// One run of the grid.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct StudyRun {
    /// Env id.
    pub task: String,
    /// Variant.
    pub variant: String,
    /// Seed.
    pub seed: i64,
    /// Frame budget.
    pub frames: u64,
    /// Actor processes feeding a gRPC learner; 0 = in-process.
    pub actors: usize,
    /// The distributed learner's `--max-policy-lag`, when the group sets it.
    pub max_policy_lag: Option<u64>,
    /// The group's treatment arm (`StudyGroup::arm`).
    pub arm: Option<String>,
}

impl StudyRun {
    /// The in-process method this run is a variant of: the variant, or
    /// `VARIANT+ARM` for an arm's run.
    pub fn in_process_method(&self) -> String {
        match &self.arm {
            Some(arm) => format!("{}+{arm}", self.variant),
            None => self.variant.clone(),
        }
    }

    /// What the report and the `--variants` filter call it: the in-process
    /// method, or for a distributed run `METHOD-grpc-Nactor(s)`, `-lagK`
    /// added when the group sets the policy-lag window.
    pub fn method(&self) -> String {
        let method = self.in_process_method();
        let base = match self.actors {
            0 => return method,
            1 => format!("{method}-grpc-1actor"),
            n => format!("{method}-grpc-{n}actors"),
        };
        match self.max_policy_lag {
            Some(lag) => format!("{base}-lag{lag}"),
            None => base,
        }
    }

    /// Its run dir under `out`: `OUT/TASK/METHOD/seed-S`.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join(&self.task)
            .join(self.method())
            .join(format!("seed-{}", self.seed))
    }

    fn label(&self) -> String {
        format!(
            "{} {} s{}",
            short_task(&self.task),
            self.method(),
            self.seed
        )
    }
}

/// `MiniGrid-MultiRoom-N4-S5-v1` → `MultiRoom-N4-S5-v1`.
pub fn short_task(id: &str) -> &str {
    id.strip_prefix("MiniGrid-").unwrap_or(id)
}

impl StudySpec {
    /// Parses and validates a spec; every error names the field.
    pub fn parse(text: &str) -> Result<StudySpec> {
        let spec: StudySpec = toml::from_str(text).context("parsing the study spec")?;
        spec.validate()?;
        Ok(spec)
    }

    /// Reads and validates `path`.
    pub fn load(path: &Path) -> Result<StudySpec> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        StudySpec::parse(&text).with_context(|| format!("in {}", path.display()))
    }

    /// Checks every field and that every run's config resolves.
    pub fn validate(&self) -> Result<()> {
        if self.frames == 0 {
            bail!("frames = 0: each run needs a positive frame budget");
        }
        if self.jobs == Some(0) {
            bail!("jobs = 0: at least one run must run at a time");
        }
        if self.group.is_empty() {
            bail!("no [[group]]: the study has no runs");
        }
        for (g, group) in self.group.iter().enumerate() {
            for (field, len) in [
                ("tasks", group.tasks.len()),
                ("variants", group.variants.len()),
                ("seeds", group.seeds.len()),
            ] {
                if len == 0 {
                    bail!("group[{g}].{field} is empty: a group needs at least one");
                }
            }
            if group.frames == Some(0) {
                bail!("group[{g}].frames = 0: a positive frame budget is needed");
            }
            if group.actors == Some(0) {
                bail!(
                    "group[{g}].actors = 0: a distributed run needs at least one actor \
                     (leave `actors` out to train in-process)"
                );
            }
            if group.max_policy_lag.is_some() && group.actors.is_none() {
                bail!(
                    "group[{g}].max_policy_lag is set but the group trains in-process \
                     (it applies to a distributed group: set `actors`)"
                );
            }
            for (i, task) in group.tasks.iter().enumerate() {
                minigrid::lookup(task)
                    .map_err(|e| anyhow::anyhow!("group[{g}].tasks[{i}]: {e}"))?;
            }
            for (i, variant) in group.variants.iter().enumerate() {
                if !common::model::PRESETS.contains(&variant.as_str()) {
                    bail!(
                        "group[{g}].variants[{i}]: unknown variant {variant:?}; known: {}",
                        common::model::PRESETS.join(", ")
                    );
                }
            }
            match (&group.arm, &group.overrides) {
                (None, Some(_)) => bail!(
                    "group[{g}].overrides is set without an `arm`: runs under other settings \
                     need a name of their own (their method and run dirs are VARIANT+ARM)"
                ),
                (Some(arm), _) => {
                    let ok = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
                    if arm.is_empty() || !arm.chars().all(ok) {
                        bail!(
                            "group[{g}].arm = {arm:?}: an arm is named with letters, digits, \
                             '-' and '_' (it becomes part of run-dir names)"
                        );
                    }
                    let first = self.group.iter().position(|o| o.arm.as_ref() == Some(arm));
                    if let Some(f) = first.filter(|&f| f != g) {
                        if self.group[f].overrides != group.overrides {
                            bail!(
                                "group[{g}].arm = {arm:?} has other overrides than \
                                 group[{f}] of the same arm: one arm, one config"
                            );
                        }
                    }
                }
                (None, None) => {}
            }
        }
        // Every run's full config must resolve (overrides included).
        for run in self.runs() {
            TrainConfig::resolve(&run.variant, Some(&self.run_config(&run)))
                .with_context(|| format!("the config of run {}", run.label()))?;
        }
        Ok(())
    }

    /// Every run, each once, in a stable order (groups may overlap).
    pub fn runs(&self) -> Vec<StudyRun> {
        let mut set = BTreeSet::new();
        let mut out = Vec::new();
        for group in &self.group {
            for task in &group.tasks {
                for variant in &group.variants {
                    for &seed in &group.seeds {
                        let actors = group.actors.unwrap_or(0);
                        let lag = group.max_policy_lag;
                        let arm = group.arm.clone();
                        let key = (
                            task.clone(),
                            variant.clone(),
                            seed,
                            actors,
                            lag,
                            arm.clone(),
                        );
                        if set.insert(key) {
                            out.push(StudyRun {
                                task: task.clone(),
                                variant: variant.clone(),
                                seed,
                                frames: group.frames.unwrap_or(self.frames),
                                actors,
                                max_policy_lag: lag,
                                arm,
                            });
                        }
                    }
                }
            }
        }
        out
    }

    /// The `--config` TOML of one run: the study's overrides, its arm's
    /// over them, then its env, seed, budget and evaluation settings.
    pub fn run_config(&self, run: &StudyRun) -> String {
        let mut table = self.overrides.clone().unwrap_or_default();
        let arm_overrides = run.arm.as_ref().and_then(|arm| {
            self.group
                .iter()
                .find(|g| g.arm.as_ref() == Some(arm))
                .and_then(|g| g.overrides.as_ref())
        });
        if let Some(over) = arm_overrides {
            crate::config::merge_tables(&mut table, over.clone());
        }
        let section = |table: &mut toml::Table, name: &str| -> toml::Table {
            table
                .remove(name)
                .and_then(|v| v.as_table().cloned())
                .unwrap_or_default()
        };
        let mut r = section(&mut table, "run");
        r.insert("env_id".into(), run.task.clone().into());
        r.insert("variant".into(), run.variant.clone().into());
        r.insert("seed".into(), run.seed.into());
        r.insert("total_frames".into(), (run.frames as i64).into());
        r.insert("threads".into(), 1.into());
        table.insert("run".into(), r.into());
        let mut e = section(&mut table, "eval");
        if let Some(t) = self.eval_tasks {
            e.insert("tasks".into(), (t as i64).into());
        }
        if let Some(t) = self.final_tasks {
            e.insert("final_tasks".into(), (t as i64).into());
        }
        if let Some(t) = self.eval_every_updates {
            e.insert("every_updates".into(), (t as i64).into());
        }
        table.insert("eval".into(), e.into());
        toml::to_string(&table).expect("a TOML table serialises")
    }
}

/// Where a run stands.
#[derive(Clone, Debug, PartialEq)]
pub enum RunState {
    /// Has a final evaluation.
    Done,
    /// Not started in this study process (maybe partly trained before).
    Pending,
    /// A child is training it.
    Running,
    /// Its child failed (exit status, last log line).
    Failed(String),
    /// Another process (an earlier study's orphan) holds its lock.
    Busy(u32),
}

/// The latest `metrics.csv` row of a run: frames, fps, held-out ep-4 return.
#[derive(Clone, Debug)]
pub struct Progress {
    /// Frames trained.
    pub frames: u64,
    /// Frames per second of the last training process.
    pub fps: f64,
    /// Latest held-out episode-4 return (the run's headline mode).
    pub eval_ep4: f64,
    /// Wall-clock seconds of training so far.
    pub wall_s: f64,
}

impl Default for Progress {
    fn default() -> Self {
        Progress {
            frames: 0,
            fps: 0.0,
            eval_ep4: f64::NAN,
            wall_s: 0.0,
        }
    }
}

/// Reads a run's progress (zeros, and no return, before its first update).
pub fn progress(dir: &Path) -> Progress {
    let Ok(table) = CsvTable::read(&dir.join("metrics.csv")) else {
        return Progress::default();
    };
    let Some(last) = table.rows().next_back() else {
        return Progress::default();
    };
    let get =
        |name: &str| -> Option<&str> { table.column(name).and_then(|i| last.get(i).copied()) };
    Progress {
        frames: get("frames").and_then(|v| v.parse().ok()).unwrap_or(0),
        fps: get("fps").and_then(|v| v.parse().ok()).unwrap_or(0.0),
        eval_ep4: get("eval_return_ep4")
            .and_then(|v| v.parse().ok())
            .unwrap_or(f64::NAN),
        wall_s: get("wall_s").and_then(|v| v.parse().ok()).unwrap_or(0.0),
    }
}

/// The lock file of a run dir: the pid of the training process.
const LOCK_FILE: &str = "train.lock";

/// The pid in `dir`'s lock when that process is still alive.
fn live_lock(dir: &Path) -> Option<u32> {
    let pid: u32 = std::fs::read_to_string(dir.join(LOCK_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    Path::new(&format!("/proc/{pid}")).exists().then_some(pid)
}

/// A run's state as its dir shows it: finished, locked by a live process,
/// or to be (re)started.
fn state_on_disk(dir: &Path) -> RunState {
    if dir.join(FINAL_EVAL_FILE).is_file() {
        RunState::Done
    } else if let Some(pid) = live_lock(dir) {
        RunState::Busy(pid)
    } else {
        RunState::Pending
    }
}

/// Options of `learner study`.
#[derive(Clone, Debug)]
pub struct StudyOptions {
    /// Runs at a time (overrides the spec's).
    pub jobs: Option<usize>,
    /// Only these of the spec's runs (empty lists select all).
    pub only: RunFilter,
    /// The binaries the runs start.
    pub binaries: Binaries,
    /// Seconds between table redraws when stdout is not a terminal.
    pub table_every: Duration,
    /// Only list the runs and their state.
    pub dry_run: bool,
}

/// A subset of a study's runs: those whose task, variant and seed are each
/// in its list (an empty list takes every value).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunFilter {
    /// Env ids.
    pub tasks: Vec<String>,
    /// Methods: variants, or a distributed run's `VARIANT-grpc-…` name.
    pub variants: Vec<String>,
    /// Seeds.
    pub seeds: Vec<i64>,
}

impl RunFilter {
    /// The runs of `runs` it selects, in the spec's order; a value that no
    /// run of the spec has is an error naming it (a typo must not silently
    /// select nothing).
    pub fn select(&self, runs: Vec<StudyRun>) -> Result<Vec<StudyRun>> {
        fn check<T: PartialEq + std::fmt::Display>(
            flag: &str,
            wanted: &[T],
            have: Vec<&T>,
        ) -> Result<()> {
            for w in wanted {
                if !have.contains(&w) {
                    let mut known: Vec<String> = have.iter().map(|h| h.to_string()).collect();
                    known.sort_unstable();
                    known.dedup();
                    bail!(
                        "{flag} {w}: no run of the study has it (the spec's: {})",
                        known.join(", ")
                    );
                }
            }
            Ok(())
        }
        check(
            "--tasks",
            &self.tasks,
            runs.iter().map(|r| &r.task).collect(),
        )?;
        let methods: Vec<String> = runs.iter().map(StudyRun::method).collect();
        check("--variants", &self.variants, methods.iter().collect())?;
        check(
            "--seeds",
            &self.seeds,
            runs.iter().map(|r| &r.seed).collect(),
        )?;
        fn takes<T: PartialEq>(list: &[T], v: &T) -> bool {
            list.is_empty() || list.contains(v)
        }
        Ok(runs
            .into_iter()
            .filter(|r| {
                takes(&self.tasks, &r.task)
                    && takes(&self.variants, &r.method())
                    && takes(&self.seeds, &r.seed)
            })
            .collect())
    }
}

/// Runs the study in `spec_path`; returns once every run is done or failed
/// (an error if any failed), or on SIGINT/SIGTERM (children are stopped;
/// they resume from their checkpoints next time).
pub fn run_study(spec_path: &Path, opts: &StudyOptions) -> Result<()> {
    let spec = StudySpec::load(spec_path)?;
    let base = spec_path.parent().unwrap_or(Path::new("."));
    let out = base.join(&spec.out_dir);
    let runs = opts.only.select(spec.runs())?;
    let jobs = opts
        .jobs
        .or(spec.jobs)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let mut states: Vec<RunState> = runs.iter().map(|r| state_on_disk(&r.dir(&out))).collect();
    common::outln!(
        "study {:?}: {} runs ({} done), {} at a time, run dirs under {}",
        spec.name,
        runs.len(),
        states.iter().filter(|s| **s == RunState::Done).count(),
        jobs,
        out.display()
    );
    if opts.dry_run {
        common::out!("{}", table(&runs, &states, &out, None));
        return Ok(());
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    runtime.block_on(supervise(&spec, &runs, &mut states, &out, jobs, opts))?;
    common::out!("{}", table(&runs, &states, &out, None));
    let failed: Vec<String> = runs
        .iter()
        .zip(&states)
        .filter_map(|(r, s)| match s {
            RunState::Failed(why) => Some(format!("{}: {why}", r.label())),
            _ => None,
        })
        .collect();
    if !failed.is_empty() {
        bail!("{} runs failed:\n{}", failed.len(), failed.join("\n"));
    }
    Ok(())
}

/// Starts, watches and replaces children until nothing is left to run.
async fn supervise(
    spec: &StudySpec,
    runs: &[StudyRun],
    states: &mut [RunState],
    out: &Path,
    jobs: usize,
    opts: &StudyOptions,
) -> Result<()> {
    let mut children: Vec<(usize, RunProcs)> = Vec::new();
    let tty = std::io::stdout().is_terminal();
    let started = Instant::now();
    let mut last_table = Instant::now() - opts.table_every;
    #[cfg(unix)]
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("listening for SIGTERM")?;
    loop {
        while children.len() < jobs {
            let Some(i) = states.iter().position(|s| *s == RunState::Pending) else {
                break;
            };
            let run = &runs[i];
            // Another study may have started or finished it since this one
            // looked (two studies over overlapping runs must not share a dir).
            let seen = state_on_disk(&run.dir(out));
            if seen != RunState::Pending {
                states[i] = seen;
                continue;
            }
            let child = procs::spawn(spec, run, out, &opts.binaries)
                .with_context(|| format!("starting run {}", run.label()))?;
            states[i] = RunState::Running;
            children.push((i, child));
        }
        if children.is_empty() {
            return Ok(());
        }
        #[cfg(unix)]
        let stop = tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(1)) => false,
            _ = tokio::signal::ctrl_c() => true,
            _ = term.recv() => true,
        };
        #[cfg(not(unix))]
        let stop = tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(1)) => false,
            _ = tokio::signal::ctrl_c() => true,
        };
        if stop {
            common::outln!(
                "\nstopping: each run checkpoints after its update in progress (up to {} s; \
                 a second signal kills them now) and resumes from there next time",
                STOP_GRACE.as_secs()
            );
            #[cfg(unix)]
            stop_children(&mut children, async {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            })
            .await;
            #[cfg(not(unix))]
            stop_children(&mut children, async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await;
            for (i, _) in children.drain(..) {
                states[i] = RunState::Pending;
                let _ = std::fs::remove_file(runs[i].dir(out).join(LOCK_FILE));
            }
            bail!("study interrupted");
        }
        let mut k = 0;
        while k < children.len() {
            let (i, child) = &mut children[k];
            match child.poll().await? {
                Some((status, failure)) => {
                    let dir = runs[*i].dir(out);
                    let _ = std::fs::remove_file(dir.join(LOCK_FILE));
                    states[*i] = match failure {
                        Some(why) => RunState::Failed(why),
                        None if dir.join(FINAL_EVAL_FILE).is_file() => RunState::Done,
                        None => RunState::Failed(format!(
                            "{status}; {}",
                            last_line(&dir.join("train.log"))
                        )),
                    };
                    children.swap_remove(k);
                }
                None => k += 1,
            }
        }
        if last_table.elapsed() >= opts.table_every || (tty && last_table.elapsed().as_secs() >= 2)
        {
            let text = table(runs, states, out, Some(started.elapsed()));
            if tty {
                common::out!("\x1b[H\x1b[2J{text}");
            } else {
                common::out!("{text}");
            }
            let _ = std::io::stdout().flush();
            last_table = Instant::now();
        }
    }
}

/// How long a stopped study waits for its runs' final checkpoints (an update
/// late in a BIMRL run takes ~30 s on a loaded core) before it kills them.
const STOP_GRACE: Duration = Duration::from_secs(180);

/// SIGTERM to every run's processes (each trainer finishes its update and
/// checkpoints), then waits for them: up to [`STOP_GRACE`], or until
/// another stop signal, after which the rest are killed.
async fn stop_children(children: &mut [(usize, RunProcs)], again: impl Future<Output = ()>) {
    for (_, procs) in children.iter() {
        procs.signal_all();
    }
    let all_exit = async {
        for (_, procs) in children.iter_mut() {
            procs.wait().await;
        }
    };
    tokio::pin!(again);
    let interrupted = tokio::select! {
        _ = all_exit => false,
        _ = tokio::time::sleep(STOP_GRACE) => {
            common::outln!("runs still busy after {} s: killing them", STOP_GRACE.as_secs());
            true
        }
        _ = &mut again => true,
    };
    if interrupted {
        for (_, procs) in children.iter_mut() {
            procs.kill().await;
        }
    }
}

fn last_line(path: &Path) -> String {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .map(str::to_owned)
        })
        .unwrap_or_else(|| "no log".into())
}

/// The runs table: state, frames of budget, fps, latest ep-4 return, ETA.
fn table(runs: &[StudyRun], states: &[RunState], out: &Path, elapsed: Option<Duration>) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<44} {:<8} {:>19} {:>7} {:>8} {:>9}",
        "run", "state", "frames", "fps", "eval ep4", "ETA"
    );
    let (mut left, mut rate) = (0u64, 0.0);
    for (run, state) in runs.iter().zip(states) {
        let p = progress(&run.dir(out));
        let remaining = run.frames.saturating_sub(p.frames);
        let (name, eta) = match state {
            RunState::Done => ("done".to_owned(), "-".to_owned()),
            RunState::Pending => ("pending".to_owned(), "-".to_owned()),
            RunState::Running => {
                rate += p.fps;
                let eta = if p.fps > 0.0 {
                    format_secs(remaining as f64 / p.fps)
                } else {
                    "?".into()
                };
                ("running".to_owned(), eta)
            }
            RunState::Failed(_) => ("FAILED".to_owned(), "-".to_owned()),
            RunState::Busy(pid) => (format!("pid {pid}"), "-".to_owned()),
        };
        if !matches!(state, RunState::Done | RunState::Failed(_)) {
            left += remaining;
        }
        let _ = writeln!(
            s,
            "{:<44} {:<8} {:>9}/{:<9} {:>7.0} {:>8} {:>9}",
            run.label(),
            name,
            p.frames,
            run.frames,
            p.fps,
            if p.eval_ep4.is_nan() {
                "-".to_owned()
            } else {
                format!("{:.3}", p.eval_ep4)
            },
            eta
        );
    }
    let done = states.iter().filter(|s| **s == RunState::Done).count();
    let _ = writeln!(
        s,
        "{done}/{} done, {} frames left{}{}",
        runs.len(),
        left,
        if rate > 0.0 {
            format!(", study ETA {}", format_secs(left as f64 / rate))
        } else {
            String::new()
        },
        elapsed.map_or(String::new(), |e| format!(
            ", elapsed {}",
            format_secs(e.as_secs_f64())
        ))
    );
    s
}

fn format_secs(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: &str = r#"
name = "t"
out_dir = "runs"
frames = 1000
[[group]]
tasks = ["MiniGrid-Empty-5x5-v0", "MiniGrid-DoorKey-5x5-v0"]
variants = ["rl2", "bimrl"]
seeds = [1, 2]
[[group]]
tasks = ["MiniGrid-Empty-5x5-v0"]
variants = ["rl2"]
seeds = [2, 3]
frames = 500
[overrides.ppo]
epochs = 1
"#;

    #[test]
    fn groups_make_each_run_once_with_its_own_config() {
        let spec = StudySpec::parse(SPEC).expect("valid");
        let runs = spec.runs();
        assert_eq!(runs.len(), 9, "8 + one new seed");
        let extra = runs.iter().find(|r| r.seed == 3).expect("seed 3");
        assert_eq!(extra.frames, 500);
        let cfg = TrainConfig::resolve(&extra.variant, Some(&spec.run_config(extra))).expect("cfg");
        assert_eq!(
            (cfg.run.seed, cfg.run.total_frames, cfg.ppo.epochs),
            (3, 500, 1)
        );
        assert_eq!(cfg.run.env_id, "MiniGrid-Empty-5x5-v0");
        assert_eq!(
            extra.dir(Path::new("o")),
            Path::new("o/MiniGrid-Empty-5x5-v0/rl2/seed-3")
        );
    }

    #[test]
    fn a_distributed_group_makes_runs_of_its_own_method_and_dir() {
        let text = format!(
            "{SPEC}[[group]]\ntasks = [\"MiniGrid-Empty-5x5-v0\"]\nvariants = [\"rl2\"]\n\
             seeds = [1]\nactors = 1\n[[group]]\ntasks = [\"MiniGrid-Empty-5x5-v0\"]\n\
             variants = [\"rl2\"]\nseeds = [1]\nactors = 3\n[[group]]\n\
             tasks = [\"MiniGrid-Empty-5x5-v0\"]\nvariants = [\"rl2\"]\nseeds = [1]\n\
             actors = 1\nmax_policy_lag = 0\n"
        );
        let spec = StudySpec::parse(&text).expect("valid");
        let runs = spec.runs();
        assert_eq!(
            runs.len(),
            12,
            "9 in-process + 3 distributed beside rl2 seed 1"
        );
        let grpc: Vec<&StudyRun> = runs.iter().filter(|r| r.actors > 0).collect();
        assert_eq!(
            grpc.iter().map(|r| r.method()).collect::<Vec<_>>(),
            [
                "rl2-grpc-1actor",
                "rl2-grpc-3actors",
                "rl2-grpc-1actor-lag0"
            ]
        );
        assert_eq!(grpc[2].max_policy_lag, Some(0));
        assert_eq!(
            grpc[0].dir(Path::new("o")),
            Path::new("o/MiniGrid-Empty-5x5-v0/rl2-grpc-1actor/seed-1")
        );
        // The filter takes methods: the variant alone selects in-process runs.
        let only = |m: &str| RunFilter {
            variants: vec![m.into()],
            ..RunFilter::default()
        };
        let picked = only("rl2-grpc-1actor").select(runs.clone()).expect("grpc");
        assert_eq!(picked.len(), 1);
        assert_eq!(picked[0].actors, 1);
        let rl2 = only("rl2").select(runs).expect("rl2");
        assert!(rl2.iter().all(|r| r.actors == 0), "{rl2:?}");
    }

    #[test]
    fn an_arm_is_its_own_method_and_dir_under_its_overrides_merged_over_the_studys() {
        let text = format!(
            "{SPEC}[[group]]\ntasks = [\"MiniGrid-Empty-5x5-v0\"]\nvariants = [\"bimrl\"]\n\
             seeds = [1, 2]\narm = \"no-hebb-penalty\"\n\
             [group.overrides.memory_loss]\nhebb_l2 = 0.0\n\
             [group.overrides.ppo]\nclip = 0.3\n"
        );
        let spec = StudySpec::parse(&text).expect("valid");
        let runs = spec.runs();
        assert_eq!(runs.len(), 11, "9 + the arm's two seeds beside bimrl's");
        let arm: Vec<&StudyRun> = runs.iter().filter(|r| r.arm.is_some()).collect();
        assert_eq!(arm.len(), 2);
        assert_eq!(arm[0].method(), "bimrl+no-hebb-penalty");
        assert_eq!(
            arm[0].dir(Path::new("o")),
            Path::new("o/MiniGrid-Empty-5x5-v0/bimrl+no-hebb-penalty/seed-1")
        );
        let cfg = TrainConfig::resolve("bimrl", Some(&spec.run_config(arm[0]))).expect("cfg");
        // The arm's keys replace, the study's other keys of a section stay.
        assert_eq!(cfg.memory_loss.hebb_l2, 0.0);
        assert_eq!((cfg.ppo.clip, cfg.ppo.epochs), (0.3, 1));
        let plain = runs
            .iter()
            .find(|r| r.arm.is_none() && r.variant == "bimrl" && r.seed == 1)
            .expect("plain bimrl");
        let cfg = TrainConfig::resolve("bimrl", Some(&spec.run_config(plain))).expect("cfg");
        assert!(
            cfg.memory_loss.hebb_l2 > 0.0,
            "the plain runs keep the default"
        );
        assert_eq!(cfg.ppo.epochs, 1);
        let picked = RunFilter {
            variants: vec!["bimrl+no-hebb-penalty".into()],
            ..RunFilter::default()
        }
        .select(runs)
        .expect("the arm's runs");
        assert_eq!(picked.len(), 2);
    }

    #[test]
    fn an_arm_is_refused_unnamed_misnamed_or_with_two_configs() {
        let group = |extra: &str| {
            format!(
                "{SPEC}[[group]]\ntasks = [\"MiniGrid-Empty-5x5-v0\"]\nvariants = [\"rl2\"]\n\
                 seeds = [1]\n{extra}"
            )
        };
        let err = |text: &str| format!("{:#}", StudySpec::parse(text).unwrap_err());
        let e = err(&group("[group.overrides.ppo]\nepochs = 3\n"));
        assert!(e.contains("group[2].overrides") && e.contains("arm"), "{e}");
        let e = err(&group("arm = \"a/b\"\n"));
        assert!(e.contains("group[2].arm"), "{e}");
        let e = err(&group("arm = \"\"\n"));
        assert!(e.contains("group[2].arm"), "{e}");
        let two = format!(
            "{}[[group]]\ntasks = [\"MiniGrid-DoorKey-5x5-v0\"]\nvariants = [\"rl2\"]\n\
             seeds = [1]\narm = \"x\"\n[group.overrides.ppo]\nepochs = 4\n",
            group("arm = \"x\"\n[group.overrides.ppo]\nepochs = 3\n")
        );
        let e = err(&two);
        assert!(e.contains("group[3].arm") && e.contains("group[2]"), "{e}");
        // A bad key inside an arm's overrides is refused like the study's.
        let e = err(&group("arm = \"y\"\n[group.overrides.ppo]\nepoch = 3\n"));
        assert!(e.contains("rl2+y"), "{e}");
    }

    #[test]
    fn a_filter_selects_a_subset_and_refuses_values_the_spec_lacks() {
        let spec = StudySpec::parse(SPEC).expect("spec");
        let all = spec.runs();
        let only_rl2 = RunFilter {
            variants: vec!["rl2".into()],
            ..RunFilter::default()
        };
        let picked = only_rl2.select(all.clone()).expect("rl2 runs");
        assert!(!picked.is_empty() && picked.len() < all.len());
        assert!(picked.iter().all(|r| r.variant == "rl2"));
        assert_eq!(RunFilter::default().select(all.clone()).expect("all"), all);
        let seed = all[0].seed;
        let by_seed = RunFilter {
            seeds: vec![seed],
            ..RunFilter::default()
        }
        .select(all.clone())
        .expect("seed");
        assert!(by_seed.iter().all(|r| r.seed == seed));
        let typo = RunFilter {
            variants: vec!["rl3".into()],
            ..RunFilter::default()
        };
        let err = format!("{:#}", typo.select(all).unwrap_err());
        assert!(err.contains("--variants rl3"), "{err}");
    }

    #[test]
    fn a_bad_spec_is_refused_naming_the_field() {
        let cases = [
            (
                SPEC.replace("MiniGrid-DoorKey-5x5-v0", "MiniGrid-Nope-v0"),
                "group[0].tasks[1]",
            ),
            (
                SPEC.replace("\"rl2\", \"bimrl\"", "\"rl2\", \"bimrl-x\""),
                "group[0].variants[1]",
            ),
            (
                SPEC.replace("seeds = [2, 3]", "seeds = []"),
                "group[1].seeds",
            ),
            (SPEC.replace("frames = 1000", "frames = 0"), "frames = 0"),
            (
                SPEC.replace("frames = 500", "frames = 500\nactors = 0"),
                "group[1].actors = 0",
            ),
            (
                SPEC.replace("frames = 500", "frames = 500\nmax_policy_lag = 0"),
                "group[1].max_policy_lag",
            ),
            (SPEC.replace("epochs = 1", "epochs = 0"), "ppo.epochs"),
            (
                SPEC.replace("name = \"t\"", "name = \"t\"\nbogus = 1"),
                "bogus",
            ),
        ];
        for (text, field) in cases {
            let err = format!("{:#}", StudySpec::parse(&text).unwrap_err());
            assert!(err.contains(field), "{field}: {err}");
        }
    }
}
