//! Whole-task trajectories → `[T, B]` tensors for the learner, with the
//! model inputs rebuilt exactly as the sampler fed them (previous action and
//! reward, episode and task starts, latent noise) and the targets the losses
//! need (next observations including terminal ones, validity masks).
//!
//! A batch's columns are lanes, and a lane may hold several tasks one after
//! another ([`Layout::packed`]): the model resets every recurrent state and
//! both memories at a task start, as an actor's env slot does between
//! tasks, so a task packed behind another computes what it would alone. The
//! recurrent loops cost about their `[T, B]` cells here, and as an agent
//! learns its tasks shorten and spread (late in a run 178 tasks of 20-320
//! steps per update), so one task per lane padded to the longest spends most
//! of the work on padding. Everything that reads a batch per task goes
//! through [`Layout::cell`].

use common::model::{SequenceInputs, OBS_DIM};
use common::rollout::TaskTrajectory;
use minigrid::IMAGE_LEN;
use tch::{Device, Kind, Tensor};

/// Where each task of a batch sits: its lane (batch column) and the step of
/// the lane at which it starts. Lanes are `t_len` steps, the longest task.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Lanes (the batch's `B`).
    pub lanes: usize,
    /// Steps per lane (`T`).
    pub t_len: usize,
    /// Per task: its lane.
    pub lane: Vec<usize>,
    /// Per task: its first step in the lane.
    pub start: Vec<usize>,
    /// Per task: its length.
    pub lengths: Vec<usize>,
}

impl Layout {
    /// One task per lane, each padded to the longest.
    pub fn padded(lengths: &[usize]) -> Layout {
        Layout {
            lanes: lengths.len(),
            t_len: lengths.iter().copied().max().unwrap_or(0),
            lane: (0..lengths.len()).collect(),
            start: vec![0; lengths.len()],
            lengths: lengths.to_vec(),
        }
    }

    /// Tasks packed into as few lanes of the longest task's length as
    /// first-fit decreasing finds (longest first, ties in task order, each
    /// into the first lane it fits behind the tasks already there).
    /// Deterministic in the lengths.
    pub fn packed(lengths: &[usize]) -> Layout {
        let t_len = lengths.iter().copied().max().unwrap_or(0);
        let mut order: Vec<usize> = (0..lengths.len()).collect();
        order.sort_by_key(|&j| std::cmp::Reverse(lengths[j]));
        let mut used: Vec<usize> = Vec::new();
        let (mut lane, mut start) = (vec![0; lengths.len()], vec![0; lengths.len()]);
        for j in order {
            let len = lengths[j];
            let l = match used.iter().position(|&u| u + len <= t_len) {
                Some(l) => l,
                None => {
                    used.push(0);
                    used.len() - 1
                }
            };
            lane[j] = l;
            start[j] = used[l];
            used[l] += len;
        }
        Layout {
            lanes: used.len().max(usize::from(!lengths.is_empty())),
            t_len,
            lane,
            start,
            lengths: lengths.to_vec(),
        }
    }

    /// Tasks.
    pub fn tasks(&self) -> usize {
        self.lengths.len()
    }

    /// Cells of the `[T, B]` grid (time-major).
    pub fn cells(&self) -> usize {
        self.t_len * self.lanes
    }

    /// The time-major cell of `task`'s step `t`.
    pub fn cell(&self, task: usize, t: usize) -> usize {
        (self.start[task] + t) * self.lanes + self.lane[task]
    }

    /// Real steps over cells.
    pub fn fill(&self) -> f64 {
        self.lengths.iter().sum::<usize>() as f64 / self.cells().max(1) as f64
    }
}

/// A batch of tasks in `B` lanes of `T` steps (see [`Layout`]).
#[derive(Debug)]
pub struct TaskBatch {
    /// Steps (longest task).
    pub t_len: i64,
    /// Lanes.
    pub b: i64,
    /// Where each task sits (and its length).
    pub layout: Layout,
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
    /// `tasks` (all with `latent`-sized noise) on `device`, one per lane.
    pub fn new(tasks: &[&TaskTrajectory], latent: i64, device: Device) -> TaskBatch {
        let lengths: Vec<usize> = tasks.iter().map(|t| t.len()).collect();
        TaskBatch::with_layout(tasks, Layout::padded(&lengths), latent, device)
    }

    /// `tasks` on `device` in lanes as `layout` (built from their lengths)
    /// places them.
    pub fn with_layout(
        tasks: &[&TaskTrajectory],
        layout: Layout,
        latent: i64,
        device: Device,
    ) -> TaskBatch {
        assert_eq!(layout.tasks(), tasks.len(), "a layout for other tasks");
        let (b, t_len) = (layout.lanes, layout.t_len);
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
            debug_assert_eq!(layout.lengths[j], len);
            for t in 0..len {
                let c = layout.cell(j, t);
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
            host_rewards.push(task.rewards.clone());
            host_episode.push(episode_ids);
        }
        // Padding: each padded step starts a fresh (empty) task so it never
        // touches real steps; all its losses are masked.
        for c in 0..cells {
            if valid[c] == 0.0 {
                task_start[c] = 1.0;
                episode_start[c] = 1.0;
            }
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
            layout,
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
        self.layout.lengths.iter().sum()
    }
}

/// Per-task host values → a `[T, B]` device tensor laid out as `layout`
/// (0 on padding).
pub fn per_task_to_tensor(values: &[Vec<f32>], layout: &Layout, device: Device) -> Tensor {
    Tensor::from_slice(&per_task_to_cells(values, layout))
        .reshape([layout.t_len as i64, layout.lanes as i64])
        .to_device(device)
}

/// Per-task host values → the time-major cells of `layout` (0 on padding).
fn per_task_to_cells(values: &[Vec<f32>], layout: &Layout) -> Vec<f32> {
    let mut flat = vec![0f32; layout.cells()];
    for (j, v) in values.iter().enumerate() {
        for (t, &x) in v.iter().enumerate() {
            flat[layout.cell(j, t)] = x;
        }
    }
    flat
}

/// A `[T, B]` tensor laid out as `layout` → per-task host vectors.
pub fn tensor_to_per_task(x: &Tensor, layout: &Layout) -> Vec<Vec<f32>> {
    let flat = Vec::<f32>::try_from(x.to_kind(Kind::Float).to_device(Device::Cpu).reshape([-1]))
        .expect("floats");
    layout
        .lengths
        .iter()
        .enumerate()
        .map(|(j, &len)| (0..len).map(|t| flat[layout.cell(j, t)]).collect())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every step of every task has its own cell inside the grid, and a
    /// task's steps are consecutive in its lane.
    fn assert_cells_disjoint(layout: &Layout) {
        let mut seen = vec![false; layout.cells()];
        for j in 0..layout.tasks() {
            for t in 0..layout.lengths[j] {
                let c = layout.cell(j, t);
                assert!(c < layout.cells(), "task {j} step {t} outside the grid");
                assert!(!seen[c], "task {j} step {t} shares cell {c}");
                seen[c] = true;
                assert_eq!(c % layout.lanes, layout.lane[j]);
                assert_eq!(c / layout.lanes, layout.start[j] + t);
            }
        }
    }

    #[test]
    fn packing_puts_short_tasks_behind_each_other_without_overlap() {
        let lengths = [320, 100, 200, 120, 320, 80, 60, 40, 0, 300];
        let packed = Layout::packed(&lengths);
        assert_eq!(packed.t_len, 320);
        assert_cells_disjoint(&packed);
        // First fit decreasing: 320 | 320 | 300 | 200+120 | 100+80+60+40, the
        // empty task behind the first 320.
        assert_eq!(packed.lanes, 5);
        assert_eq!(packed.lane[3], packed.lane[2]);
        assert_eq!(packed.start[3], 200);
        assert!(packed.fill() > 0.95, "{}", packed.fill());
        // The same lengths always give the same layout.
        assert_eq!(Layout::packed(&lengths), packed);

        let padded = Layout::padded(&lengths);
        assert_cells_disjoint(&padded);
        assert_eq!(padded.lanes, lengths.len());
        assert!(padded.start.iter().all(|&s| s == 0));
        assert_eq!(
            Layout::packed(&[320; 4]),
            Layout::padded(&[320; 4]),
            "tasks that all run to the horizon keep a lane each"
        );
        assert_eq!(Layout::packed(&[]).lanes, 0);
    }

    #[test]
    fn per_task_values_round_trip_through_a_packed_grid() {
        let layout = Layout::packed(&[3, 1, 2, 4]);
        let values: Vec<Vec<f32>> = layout
            .lengths
            .iter()
            .enumerate()
            .map(|(j, &len)| (0..len).map(|t| (10 * j + t) as f32).collect())
            .collect();
        let grid = per_task_to_tensor(&values, &layout, Device::Cpu);
        assert_eq!(grid.size(), [4, layout.lanes as i64]);
        assert_eq!(tensor_to_per_task(&grid, &layout), values);
        let cells = per_task_to_cells(&values, &layout);
        assert_eq!(cells.iter().filter(|&&x| x != 0.0).count(), 9);
    }
}
