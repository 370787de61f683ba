//! The meta-RL task: one layout (env id + seed) played for a fixed number of
//! episodes (4 by default), reseeded before every episode so each episode
//! starts from the same layout and pose, as the BIMRL reference does.
//!
//! It reports episode ends and the task end separately: the agent resets its
//! episodic memory at every episode end and its task state (Hebbian memory,
//! task inference, BRIM states) only at the task end.

use super::action::Action;
use super::env::MiniGridEnv;
use super::registry::EnvSpec;
use super::view::Observation;

/// Episodes per task in the paper.
pub const DEFAULT_EPISODES_PER_TASK: usize = 4;

/// What one step of a task reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskStep {
    /// The env's reward for this step (extrinsic).
    pub reward: f64,
    /// The episode ended by success or lava.
    pub terminated: bool,
    /// The episode hit max_steps.
    pub truncated: bool,
    /// The episode this step belonged to ended.
    pub episode_end: bool,
    /// It was the task's last episode: the task is over.
    pub task_end: bool,
    /// Index (0-based) of the episode this step belonged to.
    pub episode: usize,
}

/// A task being played. After an episode end that is not the task end the
/// env is already reset to the same seed, so `observation()` is the next
/// episode's first observation; the terminal one stays readable through
/// `terminal_observation()`. After the task end nothing moves until
/// `reset_task`.
#[derive(Clone, Debug)]
pub struct MetaTask {
    env: MiniGridEnv,
    episodes_per_task: usize,
    seed: u64,
    episode: usize,
    task_step: usize,
    finished: bool,
    terminal_obs: Observation,
}

impl MetaTask {
    /// A task runner for `spec` with `episodes_per_task` (≥ 1) episodes.
    pub fn new(spec: EnvSpec, episodes_per_task: usize) -> MetaTask {
        assert!(episodes_per_task >= 1, "a task needs at least one episode");
        MetaTask {
            env: MiniGridEnv::new(spec),
            episodes_per_task,
            seed: 0,
            episode: 0,
            task_step: 0,
            finished: true,
            terminal_obs: Observation::default(),
        }
    }

    /// H+ = episodes × max_steps: the longest a task can last.
    pub fn horizon(&self) -> usize {
        self.episodes_per_task * self.env.spec().max_steps as usize
    }

    /// Episodes per task.
    pub fn episodes_per_task(&self) -> usize {
        self.episodes_per_task
    }

    /// Starts a new task on `seed`'s layout.
    pub fn reset_task(&mut self, seed: u64) -> &Observation {
        self.seed = seed;
        self.episode = 0;
        self.task_step = 0;
        self.finished = false;
        self.env.reset(Some(seed))
    }

    /// One step. Stepping a finished task is a caller bug and panics.
    pub fn step(&mut self, action: Action) -> TaskStep {
        assert!(
            !self.finished,
            "step on a finished task: call reset_task first"
        );
        let step = self.env.step(action);
        self.task_step += 1;
        let episode = self.episode;
        let episode_end = step.done();
        let mut task_end = false;
        if episode_end {
            self.terminal_obs = *self.env.observation();
            self.episode += 1;
            if self.episode == self.episodes_per_task {
                task_end = true;
                self.finished = true;
            } else {
                self.env.reset(Some(self.seed));
            }
        }
        TaskStep {
            reward: step.reward,
            terminated: step.terminated,
            truncated: step.truncated,
            episode_end,
            task_end,
            episode,
        }
    }

    /// The observation the agent acts on next.
    pub fn observation(&self) -> &Observation {
        self.env.observation()
    }

    /// The last episode's terminal observation.
    pub fn terminal_observation(&self) -> &Observation {
        &self.terminal_obs
    }

    /// The task's seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The current episode index (0-based).
    pub fn episode(&self) -> usize {
        self.episode
    }

    /// Steps taken in this task so far.
    pub fn task_step(&self) -> usize {
        self.task_step
    }

    /// Whether the task is over.
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// The underlying env.
    pub fn env(&self) -> &MiniGridEnv {
        &self.env
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registry::lookup;

    #[test]
    fn four_episodes_share_the_layout_and_pose() {
        let spec = lookup("MiniGrid-MultiRoom-N4-S5-v1").expect("registered");
        let mut task = MetaTask::new(spec, 4);
        assert_eq!(task.horizon(), 320);
        let first = *task.reset_task(11);
        let grid0 = task.env().grid().clone();
        let pose0 = (task.env().agent_pos(), task.env().agent_dir());
        let mut episode_starts = vec![first];
        let mut ends = 0;
        loop {
            let s = task.step(Action::Left);
            if s.episode_end {
                ends += 1;
                assert!(s.truncated);
                if s.task_end {
                    break;
                }
                episode_starts.push(*task.observation());
                assert_eq!(task.env().grid(), &grid0);
                assert_eq!((task.env().agent_pos(), task.env().agent_dir()), pose0);
            }
        }
        assert_eq!(ends, 4);
        assert_eq!(task.task_step(), 320);
        assert!(episode_starts.iter().all(|o| *o == first));
        assert!(task.is_finished());
    }
}
