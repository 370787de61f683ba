//! Whole-task trajectories → padded `[T, B]` tensors for the learner, with the
//! model inputs rebuilt exactly as the sampler fed them (previous action and
//! reward, episode and task starts, latent noise) and the targets the losses
//! need (next observations including terminal ones, validity masks).

use common::model::{SequenceInputs, OBS_DIM};
use common::rollout::TaskTrajectory;
use minigrid::IMAGE_LEN;
use tch::{Device, Kind, Tensor};

/// A batch of `B` tasks padded to the longest, `T` steps.
#[derive(Debug)]
pub struct TaskBatch {
    /// Steps (longest task).
    pub t_len: i64,
    /// Tasks.
    pub b: i64,
    /// Per-task lengths.
    pub lengths: Vec<usize>,
    /// Model inputs.
    pub inputs: SequenceInputs,
    /// `[T, B]` int64 actions taken.
    pub actions: Tensor,
    /// `[T, B]` extrinsic rewards.
    pub rewards: Tensor,
    /// `[T, B]` 1 on real (not padded) steps.
    pub valid: Tensor,
    /// `[T, B, 148]` the observation after each step (the terminal one at
    /// episode ends), done flag 0.
    pub next_obs: Tensor,
    /// `[T, B, 148]` the observation each step acted on (with its done flag).
    pub obs: Tensor,
    /// `[T, B]` behaviour log-probabilities.
    pub behaviour_log_probs: Tensor,
    /// `[T, B]` behaviour values.
    pub behaviour_values: Tensor,
    /// `[T, B]` newness α.
    pub newness: Tensor,
    /// `[T, B]` 1 where a step ends an episode.
    pub episode_end: Tensor,
    /// Host copies: per task, rewards and episode ids per step.
    pub host_rewards: Vec<Vec<f32>>,
    /// Host copies of episode indices per step.
    pub host_episode: Vec<Vec<u32>>,
}

impl TaskBatch {
    /// Packs `tasks` (all with `latent`-sized noise) onto `device`.
    pub fn new(tasks: &[&TaskTrajectory], latent: i64, device: Device) -> TaskBatch {
        let b = tasks.len();
        let t_len = tasks.iter().map(|t| t.len()).max().unwrap_or(0);
        let lat = latent as usize;
        let cells = t_len * b;
        let mut images = vec![0f32; cells * IMAGE_LEN];
        let mut next = vec![0f32; cells * OBS_DIM as usize];
        let mut prev_actions = vec![0i64; cells];
        let mut actions = vec![0i64; cells];
        let mut prev_rewards = vec![0f32; cells];
        let mut rewards = vec![0f32; cells];
        let mut episode_start = vec![0f32; cells];
        let mut task_start = vec![0f32; cells];
        let mut valid = vec![0f32; cells];
        let mut noise = vec![0f32; cells * lat];
        let mut logp = vec![0f32; cells];
        let mut values = vec![0f32; cells];
        let mut newness = vec![0f32; cells];
        let mut episode_end = vec![0f32; cells];
        let mut host_rewards = Vec::with_capacity(b);
        let mut host_episode = Vec::with_capacity(b);
        for (j, task) in tasks.iter().enumerate() {
            let len = task.len();
            let mut terminal = 0;
            let mut episode_ids = Vec::with_capacity(len);
            let mut episode = 0u32;
            for t in 0..len {
                let c = t * b + j;
                if task.episode_start[t] && t > 0 {
                    episode += 1;
                }
                episode_ids.push(episode);
                for (d, &s) in images[c * IMAGE_LEN..(c + 1) * IMAGE_LEN]
                    .iter_mut()
                    .zip(&task.images[t * IMAGE_LEN..(t + 1) * IMAGE_LEN])
                {
                    *d = f32::from(s);
                }
                let ends = t + 1 == len || task.episode_start[t + 1];
                let src = if ends {
                    let s = &task.terminal_images[terminal * IMAGE_LEN..(terminal + 1) * IMAGE_LEN];
                    terminal += 1;
                    s
                } else {
                    &task.images[(t + 1) * IMAGE_LEN..(t + 2) * IMAGE_LEN]
                };
                let o = OBS_DIM as usize;
                for (d, &s) in next[c * o..c * o + IMAGE_LEN].iter_mut().zip(src) {
                    *d = f32::from(s);
                }
                episode_end[c] = f32::from(u8::from(ends));
                actions[c] = i64::from(task.actions[t]);
                rewards[c] = task.rewards[t];
                if t > 0 {
                    prev_actions[c] = i64::from(task.actions[t - 1]);
                    prev_rewards[c] = task.rewards[t - 1];
                }
                episode_start[c] = f32::from(u8::from(task.episode_start[t]));
                task_start[c] = f32::from(u8::from(t == 0));
                valid[c] = 1.0;
                noise[c * lat..(c + 1) * lat]
                    .copy_from_slice(&task.latent_noise[t * lat..(t + 1) * lat]);
                logp[c] = task.behaviour_log_probs[t];
                values[c] = task.behaviour_values[t];
                newness[c] = task.newness[t];
            }
            // Padding: each padded step starts a fresh (empty) task so it
            // never touches real steps; all its losses are masked.
            for t in len..t_len {
                task_start[t * b + j] = 1.0;
                episode_start[t * b + j] = 1.0;
            }
            host_rewards.push(task.rewards.clone());
            host_episode.push(episode_ids);
        }
        let (t, bb) = (t_len as i64, b as i64);
        let f = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).reshape(shape).to_device(device);
        let i = |v: &[i64], shape: &[i64]| Tensor::from_slice(v).reshape(shape).to_device(device);
        let episode_start = f(&episode_start, &[t, bb]);
        let task_start = f(&task_start, &[t, bb]);
        let images = f(&images, &[t, bb, IMAGE_LEN as i64]);
        let obs = common::model::Model::observation_vector(&images, &episode_start, &task_start);
        TaskBatch {
            t_len: t,
            b: bb,
            lengths: tasks.iter().map(|t| t.len()).collect(),
            inputs: SequenceInputs {
                images,
                prev_actions: i(&prev_actions, &[t, bb]),
                rewards: f(&prev_rewards, &[t, bb]),
                episode_start,
                task_start,
                latent_noise: f(&noise, &[t, bb, latent]),
            },
            actions: i(&actions, &[t, bb]),
            rewards: f(&rewards, &[t, bb]),
            valid: f(&valid, &[t, bb]),
            next_obs: f(&next, &[t, bb, OBS_DIM]),
            obs,
            behaviour_log_probs: f(&logp, &[t, bb]),
            behaviour_values: f(&values, &[t, bb]),
            newness: f(&newness, &[t, bb]),
            episode_end: f(&episode_end, &[t, bb]),
            host_rewards,
            host_episode,
        }
    }

    /// Frames (real steps) in the batch.
    pub fn frames(&self) -> usize {
        self.lengths.iter().sum()
    }
}

/// `[T, B]` host values → a device tensor laid out like a batch.
pub fn per_task_to_tensor(values: &[Vec<f32>], t_len: i64, device: Device) -> Tensor {
    let b = values.len();
    let mut flat = vec![0f32; t_len as usize * b];
    for (j, v) in values.iter().enumerate() {
        for (t, &x) in v.iter().enumerate() {
            flat[t * b + j] = x;
        }
    }
    Tensor::from_slice(&flat)
        .reshape([t_len, b as i64])
        .to_device(device)
}

/// A `[T, B]` tensor → per-task host vectors of the given lengths.
pub fn tensor_to_per_task(x: &Tensor, lengths: &[usize]) -> Vec<Vec<f32>> {
    let b = lengths.len();
    let flat = Vec::<f32>::try_from(x.to_kind(Kind::Float).to_device(Device::Cpu).reshape([-1]))
        .expect("floats");
    lengths
        .iter()
        .enumerate()
        .map(|(j, &len)| (0..len).map(|t| flat[t * b + j]).collect())
        .collect()
}
