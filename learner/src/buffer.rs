//! A ring of recent complete tasks, sampled uniformly for the VAE batches
//! (tasks enter only once they are complete).

use std::collections::VecDeque;

use common::rollout::TaskTrajectory;
use minigrid::splitmix::SplitMix64;

/// The task buffer.
#[derive(Debug)]
pub struct TaskBuffer {
    tasks: VecDeque<TaskTrajectory>,
    capacity: usize,
}

impl TaskBuffer {
    /// Keeps at most `capacity` tasks (0 keeps none).
    pub fn new(capacity: usize) -> TaskBuffer {
        TaskBuffer {
            tasks: VecDeque::with_capacity(capacity.min(4096)),
            capacity,
        }
    }

    /// Adds a finished task, dropping the oldest when full.
    pub fn push(&mut self, task: TaskTrajectory) {
        if self.capacity == 0 {
            return;
        }
        if self.tasks.len() == self.capacity {
            self.tasks.pop_front();
        }
        self.tasks.push_back(task);
    }

    /// Up to `n` tasks drawn uniformly with replacement.
    pub fn sample(&self, n: usize, rng: &mut SplitMix64) -> Vec<TaskTrajectory> {
        if self.tasks.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| self.tasks[(rng.next_u64() % self.tasks.len() as u64) as usize].clone())
            .collect()
    }

    /// The tasks held, oldest first (for checkpoints).
    pub fn iter(&self) -> impl Iterator<Item = &TaskTrajectory> {
        self.tasks.iter()
    }

    /// Drops every task (before a checkpoint's tasks are pushed back).
    pub fn clear(&mut self) {
        self.tasks.clear();
    }

    /// Tasks held.
    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }
}
