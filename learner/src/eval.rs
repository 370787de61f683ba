//! Evaluation on held-out task seeds (disjoint from every training seed):
//! per-episode extrinsic return and success rate for episodes 1..N, with
//! greedy or sampled actions. Episode N (4) is the headline number.

use common::minigrid::EnvSpec;
use common::model::Model;
use common::sampler::{SampleError, Sampler, SeedStream, TaskSummary};
use tch::Device;

/// Per-episode means over the evaluated tasks.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    /// Mean extrinsic return of episode k (0-based index).
    pub returns: Vec<f64>,
    /// Success rate of episode k.
    pub success: Vec<f64>,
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
    let mut done = 0;
    while done < n_tasks {
        let round = (n_tasks - done).min(slots);
        sampler.run_round(model, 0, round, |traj| {
            let s = TaskSummary::of(&traj);
            for k in 0..episodes.min(s.returns.len()) {
                returns[k] += s.returns[k];
                success[k] += f64::from(u8::from(s.successes[k]));
            }
        })?;
        done += round;
    }
    let n = n_tasks.max(1) as f64;
    Ok(EvalResult {
        returns: returns.iter().map(|r| r / n).collect(),
        success: success.iter().map(|s| s / n).collect(),
        tasks: n_tasks,
    })
}
