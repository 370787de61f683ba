//! The in-process trainer (no network): N env slots step tasks with the
//! current weights, every `tasks_per_update` complete tasks make one update,
//! repeat; with periodic evaluation on held-out seeds, a metrics CSV and a
//! learning-curve PNG in the run dir. The distributed learner runs exactly
//! the same `Learner::update`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use common::minigrid::lookup;
use common::rollout::TaskTrajectory;
use common::sampler::{Sampler, SeedStream, TaskSummary};
use tch::Device;

use crate::config::TrainConfig;
use crate::eval::{evaluate, EvalResult};
use crate::update::{Learner, UpdateStats};

/// One row of the learning curve.
#[derive(Clone, Debug)]
pub struct CurvePoint {
    /// Frames consumed.
    pub frames: u64,
    /// Updates done.
    pub updates: u64,
    /// Held-out evaluation (per-episode returns and success).
    pub eval: EvalResult,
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
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The CSV header of `metrics.csv`.
pub const CSV_HEADER: &str = "frames,updates,fps,train_return_ep1,train_return_ep4,eval_return_ep1,eval_return_ep2,eval_return_ep3,eval_return_ep4,eval_success_ep4,loss_total,loss_policy,loss_value,entropy,elbo_state,elbo_kl,value_prediction,memory_retrieval";

/// Trains `cfg` in this process, writing into `run_dir` (created). `log`
/// receives one progress line per update.
pub fn train_in_process(
    cfg: TrainConfig,
    run_dir: &Path,
    device: Device,
    mut log: impl FnMut(&str),
) -> Result<TrainSummary> {
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("creating run dir {}", run_dir.display()))?;
    std::fs::write(run_dir.join("config.toml"), cfg.to_toml())
        .context("writing the resolved config")?;
    let spec = lookup(&cfg.run.env_id)?;
    let mut learner = Learner::new(cfg.clone(), device)?;
    let mut sampler = Sampler::new(
        &learner.agent.model,
        spec,
        cfg.run.episodes_per_task,
        cfg.sampler.num_envs,
        SeedStream::training(0, 1),
        device,
    );
    sampler.newness_k = cfg.sampler.newness_k;
    let csv_path = run_dir.join("metrics.csv");
    let mut csv = std::fs::File::create(&csv_path)
        .with_context(|| format!("creating {}", csv_path.display()))?;
    writeln!(csv, "{CSV_HEADER}")?;
    let start = Instant::now();
    let mut curve = Vec::new();
    let episodes = cfg.run.episodes_per_task;
    let mut last_eval: Option<EvalResult> = None;
    while learner.frames < cfg.run.total_frames {
        let mut tasks = Vec::with_capacity(cfg.sampler.tasks_per_update);
        let version = learner.version();
        sampler.run_round(
            &learner.agent.model,
            version,
            cfg.sampler.tasks_per_update,
            |t| tasks.push(t),
        );
        let train_returns = train_returns(&tasks, episodes);
        let stats = learner.update(&tasks);
        let secs = start.elapsed().as_secs_f64();
        let fps = learner.frames as f64 / secs.max(1e-9);
        evaluate_if_due(&cfg, &learner, spec, device, &mut curve, &mut last_eval);
        write_csv_row(
            &mut csv,
            learner.frames,
            learner.updates,
            fps,
            &train_returns,
            last_eval.as_ref(),
            &stats,
        )?;
        let s = |k: &str| stats.get(k).copied().unwrap_or(f64::NAN);
        let er = |k: usize| {
            last_eval
                .as_ref()
                .and_then(|e| e.returns.get(k).copied())
                .unwrap_or(f64::NAN)
        };
        csv.flush()?;
        log(&format!(
            "update {:>5}  frames {:>9}  {:>7.0} fps  train ep1 {:.3} ep{} {:.3}  eval ep{} {:.3}  loss {:.4}",
            learner.updates,
            learner.frames,
            fps,
            train_returns.first().copied().unwrap_or(0.0),
            episodes,
            train_returns.last().copied().unwrap_or(0.0),
            episodes,
            er(episodes - 1),
            s("losses/total"),
        ));
    }
    learner
        .agent
        .save(&run_dir.join("final"))
        .context("saving final weights")?;
    crate::plot::learning_curve(&curve, &cfg, &run_dir.join("learning_curve.png"))
        .context("drawing the learning curve")?;
    Ok(TrainSummary {
        frames: learner.frames,
        updates: learner.updates,
        curve,
        seconds: start.elapsed().as_secs_f64(),
    })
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

/// Writes one `metrics.csv` row (columns of [`CSV_HEADER`]); evaluation
/// columns are NaN before the first evaluation.
pub fn write_csv_row(
    csv: &mut impl Write,
    frames: u64,
    updates: u64,
    fps: f64,
    train_returns: &[f64],
    eval: Option<&EvalResult>,
    stats: &UpdateStats,
) -> std::io::Result<()> {
    let s = |k: &str| stats.get(k).copied().unwrap_or(f64::NAN);
    let er = |k: usize| {
        eval.and_then(|e| e.returns.get(k).copied())
            .unwrap_or(f64::NAN)
    };
    let last = train_returns.len().max(1) - 1;
    writeln!(
        csv,
        "{},{},{:.1},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}",
        frames,
        updates,
        fps,
        train_returns.first().copied().unwrap_or(0.0),
        train_returns.last().copied().unwrap_or(0.0),
        er(0),
        er(1),
        er(2),
        er(last),
        eval.and_then(|e| e.success.last().copied()).unwrap_or(f64::NAN),
        s("losses/total"),
        s("losses/policy"),
        s("losses/value"),
        s("losses/entropy"),
        s("losses/elbo_state"),
        s("losses/elbo_kl"),
        s("losses/value_prediction"),
        s("losses/memory_retrieval"),
    )
}

/// Evaluates on held-out seeds when the schedule says so (every
/// `eval.every_updates` updates, and at the end of the budget), recording the
/// result in `curve` and `last_eval`; returns it when one ran.
pub fn evaluate_if_due(
    cfg: &TrainConfig,
    learner: &Learner,
    spec: common::minigrid::EnvSpec,
    device: Device,
    curve: &mut Vec<CurvePoint>,
    last_eval: &mut Option<EvalResult>,
) -> Option<EvalResult> {
    let due = (cfg.eval.every_updates > 0 && learner.updates % cfg.eval.every_updates as u64 == 0)
        || learner.frames >= cfg.run.total_frames;
    if !due {
        return None;
    }
    let e = evaluate(
        &learner.agent.model,
        spec,
        cfg.run.episodes_per_task,
        cfg.eval.tasks,
        cfg.eval.greedy,
        learner.updates * 1000,
        device,
    );
    curve.push(CurvePoint {
        frames: learner.frames,
        updates: learner.updates,
        eval: e.clone(),
    });
    *last_eval = Some(e.clone());
    Some(e)
}

/// The default run dir for a variant and env.
pub fn default_run_dir(cfg: &TrainConfig) -> PathBuf {
    PathBuf::from("runs").join(format!("{}-{}", cfg.run.variant, cfg.run.env_id))
}
