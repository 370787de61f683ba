//! Evaluation on held-out task seeds (disjoint from every training seed):
//! per-episode extrinsic return, success rate and length for episodes 1..N,
//! with greedy and with sampled actions. Episode N (4) is the headline number.

use common::model::Model;
use common::sampler::{SampleError, Sampler, SeedStream, TaskSummary};
use minigrid::EnvSpec;
use tch::Device;

/// Per-episode means over the evaluated tasks.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    /// Mean extrinsic return of episode k (0-based index).
    pub returns: Vec<f64>,
    /// Success rate of episode k.
    pub success: Vec<f64>,
    /// Mean length (steps) of episode k.
    pub lengths: Vec<f64>,
    /// Tasks evaluated.
    pub tasks: usize,
}

/// Plays `n_tasks` held-out tasks (seeds from `EVAL_SEED_BASE + offset`).
pub fn evaluate(
    model: &Model,
    spec: EnvSpec,
    episodes: usize,
    n_tasks: usize,
    greedy: bool,
    offset: u64,
    device: Device,
) -> Result<EvalResult, SampleError> {
    let slots = n_tasks.clamp(1, 64);
    let mut sampler = Sampler::new(
        model,
        spec,
        episodes,
        slots,
        SeedStream::evaluation(offset),
        device,
    );
    sampler.greedy = greedy;
    let mut returns = vec![0.0; episodes];
    let mut success = vec![0.0; episodes];
    let mut lengths = vec![0.0; episodes];
    let mut done = 0;
    while done < n_tasks {
        let round = (n_tasks - done).min(slots);
        sampler.run_round(model, 0, round, |traj| {
            let s = TaskSummary::of(&traj);
            for k in 0..episodes.min(s.returns.len()) {
                returns[k] += s.returns[k];
                success[k] += f64::from(u8::from(s.successes[k]));
            }
            let mut episode = 0;
            for (t, &start) in traj.episode_start.iter().enumerate() {
                if start && t > 0 {
                    episode += 1;
                }
                if let Some(l) = lengths.get_mut(episode) {
                    *l += 1.0;
                }
            }
        })?;
        done += round;
    }
    let n = n_tasks.max(1) as f64;
    let mean = |v: Vec<f64>| v.iter().map(|x| x / n).collect();
    Ok(EvalResult {
        returns: mean(returns),
        success: mean(success),
        lengths: mean(lengths),
        tasks: n_tasks,
    })
}

/// Greedy and sampled-action evaluations of the same held-out tasks (a
/// degenerate argmax cannot hide a policy that works, nor the reverse).
#[derive(Clone, Debug, PartialEq)]
pub struct EvalPair {
    /// Argmax actions.
    pub greedy: EvalResult,
    /// Actions sampled from the policy.
    pub sampled: EvalResult,
}

/// [`evaluate`] twice on the same seeds: greedy, then sampled.
pub fn evaluate_pair(
    model: &Model,
    spec: EnvSpec,
    episodes: usize,
    n_tasks: usize,
    offset: u64,
    device: Device,
) -> Result<EvalPair, SampleError> {
    Ok(EvalPair {
        greedy: evaluate(model, spec, episodes, n_tasks, true, offset, device)?,
        sampled: evaluate(model, spec, episodes, n_tasks, false, offset, device)?,
    })
}

/// The header of an evaluation CSV (`eval.csv` during training,
/// `final_eval.csv` at the end): one row per evaluation and action mode.
pub fn eval_csv_header(episodes: usize) -> String {
    let mut cols = vec![
        "frames".to_owned(),
        "updates".to_owned(),
        "mode".to_owned(),
        "tasks".to_owned(),
    ];
    for what in ["return", "success", "length"] {
        cols.extend((1..=episodes).map(|k| format!("{what}_ep{k}")));
    }
    cols.join(",")
}

/// One evaluation CSV row.
pub fn eval_csv_row(frames: u64, updates: u64, mode: &str, e: &EvalResult) -> String {
    let mut row = format!("{frames},{updates},{mode},{}", e.tasks);
    for v in e.returns.iter().chain(&e.success).chain(&e.lengths) {
        row.push_str(&format!(",{v:.5}"));
    }
    row
}

/// One row of an evaluation CSV: what [`eval_csv_row`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRow {
    /// Frames at the evaluation.
    pub frames: u64,
    /// Updates at the evaluation.
    pub updates: u64,
    /// `greedy` or `sampled`.
    pub mode: String,
    /// Tasks evaluated.
    pub tasks: usize,
    /// Mean return per episode.
    pub returns: Vec<f64>,
    /// Success rate per episode.
    pub success: Vec<f64>,
    /// Mean length per episode.
    pub lengths: Vec<f64>,
}

impl EvalRow {
    /// Parses one data row of a CSV of `episodes` episodes (`None` when
    /// malformed, e.g. a line torn by a crash).
    pub fn parse(line: &str, episodes: usize) -> Option<EvalRow> {
        let f: Vec<&str> = line.split(',').collect();
        let nums = |from: usize| -> Option<Vec<f64>> {
            f.get(from..from + episodes)?
                .iter()
                .map(|x| x.parse().ok())
                .collect()
        };
        Some(EvalRow {
            frames: f.first()?.parse().ok()?,
            updates: f.get(1)?.parse().ok()?,
            mode: (*f.get(2)?).to_owned(),
            tasks: f.get(3)?.parse().ok()?,
            returns: nums(4)?,
            success: nums(4 + episodes)?,
            lengths: nums(4 + 2 * episodes)?,
        })
    }

    /// The evaluation it records.
    pub fn result(&self) -> EvalResult {
        EvalResult {
            returns: self.returns.clone(),
            success: self.success.clone(),
            lengths: self.lengths.clone(),
            tasks: self.tasks,
        }
    }
}
