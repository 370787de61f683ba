//! The in-process trainer (no network): N env slots step tasks with the
//! current weights, every `tasks_per_update` complete tasks make one update,
//! repeat; the run dir's bookkeeping (CSVs, evaluations, checkpoints, the
//! final evaluation, the curve) is the [`RunRecorder`]'s, shared with the
//! distributed learner, so in-process runs checkpoint and `--resume` too.
//! The distributed learner runs exactly the same `Learner::update`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use common::rollout::TaskTrajectory;
use common::sampler::{Sampler, SeedStream, TaskSummary};
use minigrid::lookup;
use tch::Device;

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::eval::{EvalPair, EvalResult};
use crate::recorder::{CheckpointPolicy, RunRecorder};
use crate::update::{Learner, UpdateStats};

/// One held-out evaluation of the learning curve.
#[derive(Clone, Debug)]
pub struct CurvePoint {
    /// Frames consumed.
    pub frames: u64,
    /// Updates done.
    pub updates: u64,
    /// Greedy actions (per-episode returns, success, lengths).
    pub eval: EvalResult,
    /// Sampled actions, on the same tasks.
    pub sampled: EvalResult,
}

/// What a finished run reports.
#[derive(Debug)]
pub struct TrainSummary {
    /// Frames consumed.
    pub frames: u64,
    /// Updates done.
    pub updates: u64,
    /// Evaluations, in order.
    pub curve: Vec<CurvePoint>,
    /// The final evaluation (when the budget was reached).
    pub final_eval: Option<EvalPair>,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Stopped by [`InProcessOptions::stop`] before the budget (the newest
    /// checkpoint is current: `--resume` goes on from here).
    pub stopped: bool,
}

/// The `metrics.csv` columns read from an update's statistics: (column,
/// stats key). Tools rely on these names; a column is NaN where the variant
/// has no such part or the update did not measure it.
pub const STAT_COLUMNS: [(&str, &str); 44] = [
    ("loss_total", "losses/total"),
    ("loss_policy", "losses/policy"),
    ("loss_value", "losses/value"),
    ("entropy", "losses/entropy"),
    ("elbo_state", "losses/elbo_state"),
    ("elbo_kl", "losses/elbo_kl"),
    ("value_prediction", "losses/value_prediction"),
    ("memory_retrieval", "losses/memory_retrieval"),
    ("elbo_reward", "losses/elbo_reward"),
    ("elbo_action", "losses/elbo_action"),
    ("hebb_l2", "losses/hebb_l2"),
    ("rnd", "losses/rnd"),
    ("grad_norm", "losses/grad_norm"),
    ("approx_kl", "losses/approx_kl"),
    ("clipfrac", "losses/clipfrac"),
    ("bonus_mean", "reward/bonus_mean"),
    ("bonus_share", "reward/bonus_share"),
    ("hebb_w_max_abs", "memory/hebb_w_max_abs"),
    ("hebb_w_norm", "memory/hebb_w_norm"),
    ("hebb_attention", "memory/hebb_attention"),
    ("belief_kl_ep1", "belief/kl_ep1"),
    ("belief_kl_ep2", "belief/kl_ep2"),
    ("belief_kl_ep3", "belief/kl_ep3"),
    ("belief_kl_ep4", "belief/kl_ep4"),
    ("policy_lag_min", "lag/min"),
    ("policy_lag_mean", "lag/mean"),
    ("policy_lag_max", "lag/max"),
    ("clipfrac_lag0", "clipfrac_lag/0"),
    ("clipfrac_lag1", "clipfrac_lag/1"),
    ("clipfrac_lag2", "clipfrac_lag/2"),
    ("clipfrac_lag3", "clipfrac_lag/3"),
    ("clipfrac_lag4plus", "clipfrac_lag/4+"),
    ("behaviour_weight_mean", "ppo/behaviour_weight_mean"),
    (
        "behaviour_weight_truncated",
        "ppo/behaviour_weight_truncated",
    ),
    ("lr_policy", "optim/lr_policy"),
    ("lr_model", "optim/lr_model"),
    ("updates_skipped", "guard/skipped_total"),
    ("tasks", "batch/tasks"),
    ("share_policy", "share/policy"),
    ("share_value", "share/value"),
    ("share_entropy", "share/entropy"),
    ("share_elbo", "share/elbo"),
    ("share_value_prediction", "share/value_prediction"),
    ("share_memory_retrieval", "share/memory_retrieval"),
];

/// Columns added after [`STAT_COLUMNS`] was fixed (two loss-term shares, the
/// Hebbian meta-parameters' norms and learning rate); appended after it, so
/// a run dir from an older build migrates by adding them as NaN.
const EXTRA_COLUMNS: [(&str, &str); 5] = [
    ("share_hebb_l2", "share/hebb_l2"),
    ("share_rnd", "share/rnd"),
    ("hebb_meta_a_norm", "memory/hebb_meta_a_norm"),
    ("hebb_meta_b_norm", "memory/hebb_meta_b_norm"),
    ("lr_hebb", "optim/lr_hebb"),
];

/// The header of `metrics.csv`: run columns, evaluation columns, then
/// [`STAT_COLUMNS`] and the extra shares.
pub fn csv_header() -> String {
    let mut cols: Vec<&str> = vec![
        "frames",
        "updates",
        "fps",
        "wall_s",
        "train_return_ep1",
        "train_return_ep4",
        "eval_return_ep1",
        "eval_return_ep2",
        "eval_return_ep3",
        "eval_return_ep4",
        "eval_success_ep4",
        "eval_gain_ep4_ep1",
    ];
    cols.extend(STAT_COLUMNS.iter().map(|(c, _)| *c));
    cols.extend(EXTRA_COLUMNS.iter().map(|(c, _)| *c));
    cols.join(",")
}

/// The diagnostics of an update as (column name, value) pairs: the columns
/// of [`STAT_COLUMNS`] that the update measured (what the distributed
/// learner also exports as Prometheus gauges).
pub fn diagnostic_values(stats: &UpdateStats) -> Vec<(&'static str, f64)> {
    STAT_COLUMNS
        .iter()
        .chain(EXTRA_COLUMNS.iter())
        .filter(|(_, key)| !key.starts_with("losses/"))
        .filter_map(|(col, key)| stats.get(*key).map(|v| (*col, *v)))
        .collect()
}

/// How an in-process run starts and checkpoints.
#[derive(Clone, Debug)]
pub struct InProcessOptions {
    /// Continue from the newest checkpoint of the run dir (fresh if none).
    pub resume: bool,
    /// Checkpoint schedule.
    pub checkpoints: CheckpointPolicy,
    /// Set from elsewhere (the binary's signal thread) to stop the run at
    /// the next boundary between rounds and updates, with a checkpoint. A
    /// round in progress is dropped: its task seeds are played again after
    /// `--resume`, as after a crash.
    pub stop: Arc<AtomicBool>,
}

impl Default for InProcessOptions {
    fn default() -> Self {
        InProcessOptions {
            resume: false,
            checkpoints: CheckpointPolicy { every: 10, keep: 3 },
            stop: Arc::default(),
        }
    }
}

/// Trains `cfg` in this process, writing into `run_dir` (created). `log`
/// receives one progress line per update. With `opts.resume` it continues
/// from the newest checkpoint: the training seeds go on where they stopped
/// (after the tasks trained on, one seed each), the CSVs are appended.
pub fn train_in_process(
    cfg: TrainConfig,
    run_dir: &Path,
    device: Device,
    opts: &InProcessOptions,
    mut log: impl FnMut(&str),
) -> Result<TrainSummary> {
    let spec = lookup(&cfg.run.env_id)?;
    let mut learner = Learner::new(cfg.clone(), device)?;
    let mut run_id = format!("{}-{}-in-process", cfg.run.variant, cfg.run.env_id);
    if opts.resume {
        if let Some(dir) = checkpoint::latest_intact(run_dir)? {
            let meta = checkpoint::load(&dir, &mut learner)
                .with_context(|| format!("resuming from {}", dir.display()))?;
            run_id = meta.run_id;
            log(&format!(
                "resumed from {} (update {}, {} frames)",
                dir.display(),
                meta.updates,
                meta.frames
            ));
        }
    }
    let mut recorder = RunRecorder::open(
        &cfg,
        run_dir,
        device,
        &learner,
        &run_id,
        opts.checkpoints.clone(),
    )?;
    let mut sampler = Sampler::new(
        &learner.agent.model,
        spec,
        cfg.run.episodes_per_task,
        cfg.sampler.num_envs,
        SeedStream {
            next: learner.tasks,
            stride: 1,
        },
        device,
    );
    sampler.newness_k = cfg.sampler.newness_k;
    let start = Instant::now();
    let episodes = cfg.run.episodes_per_task;
    let stop_requested = || opts.stop.load(Ordering::SeqCst);
    while learner.frames < cfg.run.total_frames && !stop_requested() {
        let mut tasks = Vec::with_capacity(cfg.sampler.tasks_per_update);
        let version = learner.version();
        let played = sampler.run_round(&learner.agent.model, version, cfg.round_budget(), |t| {
            tasks.push(t)
        });
        if let Err(err) = played {
            return Err(post_mortem(&learner, run_dir, err.into()));
        }
        if stop_requested() {
            break;
        }
        let train_returns = train_returns(&tasks, episodes);
        let stats = learner.update(&tasks);
        if let Err(err) = learner.health() {
            // Skipped steps leave the weights as they were: those are the
            // last good ones (unless the weights themselves went bad).
            if matches!(err, crate::update::LearnerError::NonFinite { .. }) {
                recorder.checkpoint(&learner)?;
            }
            return Err(err).context("training stopped");
        }
        if let Err(err) = recorder.record(&learner, &train_returns, &stats) {
            return Err(post_mortem(&learner, run_dir, err));
        }
        let er = |k: usize| {
            recorder
                .headline()
                .and_then(|e| e.returns.get(k).copied())
                .unwrap_or(f64::NAN)
        };
        log(&format!(
            "update {:>5}  frames {:>9}  {:>7.0} fps  train ep1 {:.3} ep{} {:.3}  eval ep1 {:.3} ep{} {:.3}  loss {:.4}",
            learner.updates,
            learner.frames,
            recorder.fps(&learner),
            train_returns.first().copied().unwrap_or(0.0),
            episodes,
            train_returns.last().copied().unwrap_or(0.0),
            er(0),
            episodes,
            er(episodes - 1),
            stats.get("losses/total").copied().unwrap_or(f64::NAN),
        ));
    }
    // Errors return early, so short of the budget means stopped.
    let stopped = learner.frames < cfg.run.total_frames;
    if stopped {
        log(&format!(
            "stop requested: checkpointing at update {} ({} frames)",
            learner.updates, learner.frames
        ));
    }
    let final_eval = recorder.finish(&learner)?;
    Ok(TrainSummary {
        frames: learner.frames,
        updates: learner.updates,
        curve: recorder.curve().to_vec(),
        final_eval,
        seconds: start.elapsed().as_secs_f64(),
        stopped,
    })
}

/// Keeps the weights that failed to act (`RUN_DIR/failed/`, for a
/// post-mortem: evaluation seeds are deterministic) and returns `err`.
fn post_mortem(learner: &Learner, run_dir: &Path, err: anyhow::Error) -> anyhow::Error {
    let dir = run_dir.join("failed");
    match learner.agent.save(&dir) {
        Ok(()) => err.context(format!(
            "the weights of update {} are kept in {}",
            learner.updates,
            dir.display()
        )),
        Err(e) => err.context(format!("could not keep the failing weights: {e}")),
    }
}

/// Mean extrinsic return of each episode over `tasks` (`episodes` long).
pub fn train_returns(tasks: &[TaskTrajectory], episodes: usize) -> Vec<f64> {
    let mut returns = vec![0.0; episodes];
    for t in tasks {
        for (k, r) in TaskSummary::of(t).returns.iter().enumerate().take(episodes) {
            returns[k] += r / tasks.len() as f64;
        }
    }
    returns
}

/// Writes one `metrics.csv` row (columns of [`csv_header`]); evaluation
/// columns are NaN before the first evaluation.
#[allow(clippy::too_many_arguments)]
pub fn write_csv_row(
    csv: &mut impl Write,
    frames: u64,
    updates: u64,
    fps: f64,
    wall: f64,
    train_returns: &[f64],
    eval: Option<&EvalResult>,
    stats: &UpdateStats,
) -> std::io::Result<()> {
    let er = |k: usize| {
        eval.and_then(|e| e.returns.get(k).copied())
            .unwrap_or(f64::NAN)
    };
    let last = train_returns.len().max(1) - 1;
    let mut row = format!(
        "{},{},{:.1},{:.1},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
        frames,
        updates,
        fps,
        wall,
        train_returns.first().copied().unwrap_or(0.0),
        train_returns.last().copied().unwrap_or(0.0),
        er(0),
        er(1),
        er(2),
        er(last),
        eval.and_then(|e| e.success.last().copied())
            .unwrap_or(f64::NAN),
        er(last) - er(0),
    );
    for (_, key) in STAT_COLUMNS.iter().chain(EXTRA_COLUMNS.iter()) {
        let v = stats.get(*key).copied().unwrap_or(f64::NAN);
        // Six significant digits: losses span 1e-6 .. 1e3, rates 1e-7 .. 1e-3.
        row.push_str(&format!(",{v:.6e}"));
    }
    writeln!(csv, "{row}")
}

/// The default run dir for a variant and env.
pub fn default_run_dir(cfg: &TrainConfig) -> PathBuf {
    PathBuf::from("runs").join(format!("{}-{}", cfg.run.variant, cfg.run.env_id))
}
