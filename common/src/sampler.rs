//! Batched acting: `N` env slots, each playing meta-RL tasks, stepped
//! together through one `Model::act` call per step; finished tasks come out
//! as whole-task trajectories. Actors and the learner's in-process trainer
//! both use it, so both produce exactly the same data.
//!
//! Weights change only between rounds (`run_round`): inside a round no slot
//! starts a task it cannot finish with the weights it started with, so every
//! trajectory is acted by one policy version from start to end.

use std::sync::atomic::{AtomicBool, Ordering};

use tch::{Device, Kind, Tensor};

use crate::model::{ActError, Model, RecurrentState, SequenceInputs, OBS_DIM};
use crate::rollout::{PolicyVersion, TaskTrajectory};
use minigrid::{Action, EnvSpec, MetaTask, IMAGE_LEN};

/// Where task seeds come from: `start, start + stride, …` (training and
/// evaluation streams are disjoint by construction of their starts).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeedStream {
    /// Next seed.
    pub next: u64,
    /// Increment.
    pub stride: u64,
}

impl SeedStream {
    /// Training seeds of process `rank` among `ranks`: every seed below
    /// [`EVAL_SEED_BASE`] that is `rank` mod `ranks`.
    pub fn training(rank: u64, ranks: u64) -> SeedStream {
        SeedStream {
            next: rank,
            stride: ranks.max(1),
        }
    }

    /// Held-out evaluation seeds starting at `EVAL_SEED_BASE + offset`.
    pub fn evaluation(offset: u64) -> SeedStream {
        SeedStream {
            next: EVAL_SEED_BASE + offset,
            stride: 1,
        }
    }

    fn take(&mut self) -> u64 {
        let s = self.next;
        self.next = self.next.wrapping_add(self.stride);
        s
    }
}

/// Seeds at or above this are never used for training.
pub const EVAL_SEED_BASE: u64 = 1 << 48;

/// How much a round (or an update's collection) takes. Every task a round
/// starts is played to its end, so its tasks are a prefix of the seed
/// stream whatever their lengths: a budget never favours short tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoundBudget {
    /// Exactly this many tasks.
    Tasks(usize),
    /// About this many frames. A round starts a task while the frames its
    /// started tasks are expected to hold, plus the new one's, stay within
    /// it: a finished task counts its length, one in flight what it has
    /// played or, if more, the mean length of the round's finished tasks
    /// (the horizon H+ before any has finished), as does the new one. So
    /// the slots stay busy until the end, and where every task runs to its
    /// horizon a budget of k·H+ is exactly k tasks; with shorter tasks the
    /// round ends within a task or so of the budget, and it never has fewer
    /// than budget / H+ tasks.
    Frames(usize),
}

impl From<usize> for RoundBudget {
    fn from(n_tasks: usize) -> RoundBudget {
        RoundBudget::Tasks(n_tasks)
    }
}

impl RoundBudget {
    /// Whether `tasks` whole tasks of `frames` frames in all meet it (a
    /// learner collecting finished tasks: it stops at the first task that
    /// reaches the budget).
    pub fn met_by(self, tasks: usize, frames: usize) -> bool {
        match self {
            RoundBudget::Tasks(n) => tasks >= n,
            RoundBudget::Frames(f) => frames >= f,
        }
    }
}

/// What a round has done so far, for its start decisions.
#[derive(Clone, Copy, Debug, Default)]
struct RoundTally {
    started: usize,
    finished: usize,
    finished_frames: usize,
}

/// A task being recorded in one slot.
#[derive(Debug)]
struct Recording {
    traj: TaskTrajectory,
    prev_action: i64,
    prev_reward: f32,
    episode_start: bool,
    task_start: bool,
}

/// Per-episode extrinsic returns and successes of one finished task.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskSummary {
    /// Return of each episode.
    pub returns: Vec<f64>,
    /// Whether each episode reached its goal.
    pub successes: Vec<bool>,
}

impl TaskSummary {
    /// Summary of a recorded trajectory.
    pub fn of(traj: &TaskTrajectory) -> TaskSummary {
        let mut returns = Vec::new();
        let mut successes = Vec::new();
        for (t, &r) in traj.rewards.iter().enumerate() {
            if traj.episode_start[t] {
                returns.push(0.0);
                successes.push(false);
            }
            if let (Some(ret), Some(ok)) = (returns.last_mut(), successes.last_mut()) {
                *ret += f64::from(r);
                *ok |= r > 0.0;
            }
        }
        TaskSummary { returns, successes }
    }
}

/// `N` env slots stepped together.
pub struct Sampler {
    spec: EnvSpec,
    tasks: Vec<MetaTask>,
    recordings: Vec<Option<Recording>>,
    state: RecurrentState,
    seeds: SeedStream,
    device: Device,
    /// Nearest-key rank of the newness measure α.
    pub newness_k: i64,
    /// Take argmax actions instead of sampling.
    pub greedy: bool,
    latent: i64,
}

impl Sampler {
    /// `num_envs` slots of `spec` tasks of `episodes` episodes, seeds from `seeds`.
    pub fn new(
        model: &Model,
        spec: EnvSpec,
        episodes: usize,
        num_envs: usize,
        seeds: SeedStream,
        device: Device,
    ) -> Sampler {
        Sampler {
            spec,
            tasks: (0..num_envs)
                .map(|_| MetaTask::new(spec, episodes))
                .collect(),
            recordings: (0..num_envs).map(|_| None).collect(),
            state: model.initial_state(num_envs as i64, device),
            seeds,
            device,
            newness_k: 1,
            greedy: false,
            latent: model.config().encoder.latent,
        }
    }

    /// Slots.
    pub fn num_envs(&self) -> usize {
        self.tasks.len()
    }

    /// The seed stream's position (for checkpoints).
    pub fn seeds(&self) -> SeedStream {
        self.seeds
    }

    /// Restores the seed stream's position.
    pub fn set_seeds(&mut self, seeds: SeedStream) {
        self.seeds = seeds;
    }

    /// Drops every task in progress (e.g. after a disconnect); the next round
    /// starts fresh tasks.
    pub fn abandon(&mut self) {
        self.recordings.iter_mut().for_each(|r| *r = None);
    }

    /// Whether a round at `tally` under `budget` starts another task.
    fn may_start(&self, budget: RoundBudget, tally: RoundTally) -> bool {
        match budget {
            RoundBudget::Tasks(n) => tally.started < n,
            RoundBudget::Frames(_) if tally.started == 0 => true,
            RoundBudget::Frames(f) => {
                let mean = if tally.finished == 0 {
                    self.tasks
                        .first()
                        .map_or(0, |t| t.episodes_per_task() * self.spec.max_steps as usize)
                } else {
                    tally.finished_frames.div_ceil(tally.finished)
                };
                let in_flight: usize = self
                    .recordings
                    .iter()
                    .flatten()
                    .map(|rec| rec.traj.len().max(mean))
                    .sum();
                tally.finished_frames + in_flight + mean <= f
            }
        }
    }

    fn start_task(&mut self, slot: usize, version: PolicyVersion) {
        let seed = self.seeds.take();
        self.tasks[slot].reset_task(seed);
        let episodes = self.tasks[slot].episodes_per_task() as u32;
        self.recordings[slot] = Some(Recording {
            traj: TaskTrajectory {
                env_id: self.spec.id.to_owned(),
                seed,
                episodes,
                images: Vec::new(),
                actions: Vec::new(),
                rewards: Vec::new(),
                episode_start: Vec::new(),
                terminal_images: Vec::new(),
                behaviour_log_probs: Vec::new(),
                behaviour_values: Vec::new(),
                latent_noise: Vec::new(),
                newness: Vec::new(),
                policy_version: version,
            },
            prev_action: 0,
            prev_reward: 0.0,
            episode_start: true,
            task_start: true,
        });
    }

    /// Plays a round with `model` (version `version`), handing each task to
    /// `on_task` as it finishes. Slots start new tasks while `budget` allows
    /// (a task count: exactly that many), and the round ends when every
    /// started task has finished. Returns the frames played; a step whose
    /// logits are non-finite ends the round with an error (its unfinished
    /// tasks are dropped).
    pub fn run_round(
        &mut self,
        model: &Model,
        version: PolicyVersion,
        budget: impl Into<RoundBudget>,
        on_task: impl FnMut(TaskTrajectory),
    ) -> Result<usize, SampleError> {
        self.run_round_until(model, version, budget, on_task, &AtomicBool::new(false))
    }

    /// [`Sampler::run_round`] that also ends, within one step, once `cancel`
    /// is set: the unfinished tasks are dropped (a process shutting down
    /// must not leave a thread inside libtorch while its globals are torn
    /// down).
    pub fn run_round_until(
        &mut self,
        model: &Model,
        version: PolicyVersion,
        budget: impl Into<RoundBudget>,
        mut on_task: impl FnMut(TaskTrajectory),
        cancel: &AtomicBool,
    ) -> Result<usize, SampleError> {
        let budget = budget.into();
        let n = self.num_envs();
        let mut tally = RoundTally::default();
        let mut frames = 0;
        for slot in 0..n {
            if self.may_start(budget, tally) {
                self.start_task(slot, version);
                tally.started += 1;
            }
        }
        let opts = (Kind::Float, self.device);
        let mut images = vec![0f32; n * IMAGE_LEN];
        let mut prev_actions = vec![0i64; n];
        let mut rewards = vec![0f32; n];
        let mut episode_start = vec![0f32; n];
        let mut task_start = vec![0f32; n];
        let mut next_obs = vec![0f32; n * OBS_DIM as usize];
        // The weights stay fixed for the round: derive the fused ones once.
        let prepared = tch::no_grad(|| model.prepare(n as i64, self.device));
        // A slot whose task ends starts the next at once if the budget
        // allows, so no task in flight means the budget is spent.
        while tally.finished < tally.started {
            if cancel.load(Ordering::Relaxed) {
                self.abandon();
                break;
            }
            for (slot, rec) in self.recordings.iter().enumerate() {
                let obs = &agent_view(&self.tasks[slot], rec.as_ref()).image;
                for (dst, &src) in images[slot * IMAGE_LEN..(slot + 1) * IMAGE_LEN]
                    .iter_mut()
                    .zip(obs.iter())
                {
                    *dst = f32::from(src);
                }
                let (a, r, e, s) = rec.as_ref().map_or((0, 0.0, 1.0, 1.0), |rec| {
                    (
                        rec.prev_action,
                        rec.prev_reward,
                        f32::from(u8::from(rec.episode_start)),
                        f32::from(u8::from(rec.task_start)),
                    )
                });
                prev_actions[slot] = a;
                rewards[slot] = r;
                episode_start[slot] = e;
                task_start[slot] = s;
            }
            let noise = Tensor::randn([1, n as i64, self.latent], opts);
            let inputs = SequenceInputs {
                images: Tensor::from_slice(&images)
                    .reshape([1, n as i64, IMAGE_LEN as i64])
                    .to_device(self.device),
                prev_actions: Tensor::from_slice(&prev_actions)
                    .reshape([1, n as i64])
                    .to_device(self.device),
                rewards: Tensor::from_slice(&rewards)
                    .reshape([1, n as i64])
                    .to_device(self.device),
                episode_start: Tensor::from_slice(&episode_start)
                    .reshape([1, n as i64])
                    .to_device(self.device),
                task_start: Tensor::from_slice(&task_start)
                    .reshape([1, n as i64])
                    .to_device(self.device),
                latent_noise: noise.shallow_clone(),
            };
            let out = model
                .act_prepared(&prepared, &mut self.state, &inputs, self.greedy)
                .map_err(|source| {
                    // The round is lost: no half-recorded task may survive it.
                    self.abandon();
                    SampleError {
                        env_id: self.spec.id,
                        version,
                        source,
                    }
                })?;
            let actions =
                Vec::<i64>::try_from(out.actions.to_device(Device::Cpu)).expect("actions");
            let log_probs =
                Vec::<f32>::try_from(out.log_probs.to_device(Device::Cpu)).expect("log-probs");
            let values = Vec::<f32>::try_from(out.values.to_device(Device::Cpu)).expect("values");
            let noise =
                Vec::<f32>::try_from(noise.reshape([-1]).to_device(Device::Cpu)).expect("noise");
            let mut ended = vec![false; n];
            for slot in 0..n {
                let Some(rec) = self.recordings[slot].as_mut() else {
                    continue;
                };
                let action =
                    Action::from_index(actions[slot] as usize).expect("policy samples 0..7");
                let seen = agent_view(&self.tasks[slot], Some(rec)).image;
                let traj = &mut rec.traj;
                traj.images.extend_from_slice(&seen);
                traj.actions.push(action as u8);
                traj.episode_start.push(rec.episode_start);
                traj.behaviour_log_probs.push(log_probs[slot]);
                traj.behaviour_values.push(values[slot]);
                let lat = self.latent as usize;
                traj.latent_noise
                    .extend_from_slice(&noise[slot * lat..(slot + 1) * lat]);
                let step = self.tasks[slot].step(action);
                frames += 1;
                traj.rewards.push(step.reward as f32);
                let next = if step.episode_end {
                    traj.terminal_images
                        .extend_from_slice(&self.tasks[slot].terminal_observation().image);
                    self.tasks[slot].terminal_observation().image
                } else {
                    self.tasks[slot].observation().image
                };
                let dst = &mut next_obs[slot * OBS_DIM as usize..(slot + 1) * OBS_DIM as usize];
                for (d, &s) in dst.iter_mut().zip(next.iter()) {
                    *d = f32::from(s);
                }
                dst[IMAGE_LEN] = 0.0;
                rec.prev_action = action as i64;
                rec.prev_reward = step.reward as f32;
                rec.episode_start = step.episode_end;
                rec.task_start = false;
                ended[slot] = step.task_end;
            }
            // Newness of the next observation against the memory as it is now.
            if let Some(latent) = out.output.latent_mean.as_ref() {
                let belief = Tensor::cat(
                    &[
                        latent.get(0),
                        out.output.latent_logvar.as_ref().expect("logvar").get(0),
                    ],
                    1,
                );
                let next = Tensor::from_slice(&next_obs)
                    .reshape([n as i64, OBS_DIM])
                    .to_device(self.device);
                let alpha = Vec::<f32>::try_from(
                    model
                        .newness(&self.state, &next, &belief, self.newness_k)
                        .to_device(Device::Cpu),
                )
                .expect("newness");
                for (slot, rec) in self.recordings.iter_mut().enumerate() {
                    if let Some(rec) = rec.as_mut() {
                        rec.traj.newness.push(alpha[slot]);
                    }
                }
            } else {
                for rec in self.recordings.iter_mut().flatten() {
                    rec.traj.newness.push(0.0);
                }
            }
            // Every task that ended counts before any slot decides to start.
            for (slot, &task_ended) in ended.iter().enumerate() {
                if task_ended {
                    if let Some(rec) = self.recordings[slot].take() {
                        tally.finished += 1;
                        tally.finished_frames += rec.traj.len();
                        on_task(rec.traj);
                    }
                }
            }
            for (slot, &task_ended) in ended.iter().enumerate() {
                if task_ended && self.may_start(budget, tally) {
                    self.start_task(slot, version);
                    tally.started += 1;
                }
            }
        }
        Ok(frames)
    }
}

/// A round that could not be played.
#[derive(Debug, Clone, thiserror::Error)]
#[error("acting on {env_id} with policy version {version}: {source}")]
pub struct SampleError {
    /// The env id of the tasks.
    pub env_id: &'static str,
    /// The weights' version.
    pub version: PolicyVersion,
    /// Why.
    #[source]
    pub source: ActError,
}

/// One task per slot stepped in lockstep by the caller's actions, without
/// recording: the model inputs of every step exactly as [`Sampler`] builds
/// them (the terminal observation after an episode end), for tests and
/// diagnostics that look at the model's state between steps. A finished
/// slot idles as an empty fresh task (task start once, then blank steps).
#[derive(Debug)]
pub struct Lockstep {
    tasks: Vec<MetaTask>,
    /// Per slot: previous action, reward, episode start, task start.
    prev: Vec<(i64, f32, bool, bool)>,
    views: Vec<[u8; IMAGE_LEN]>,
}

impl Lockstep {
    /// Slot i plays `seeds[i]`'s layout for `episodes` episodes.
    pub fn new(spec: EnvSpec, episodes: usize, seeds: &[u64]) -> Lockstep {
        let tasks: Vec<MetaTask> = seeds
            .iter()
            .map(|&s| {
                let mut t = MetaTask::new(spec, episodes);
                t.reset_task(s);
                t
            })
            .collect();
        Lockstep {
            views: tasks.iter().map(|t| t.observation().image).collect(),
            prev: vec![(0, 0.0, true, true); seeds.len()],
            tasks,
        }
    }

    /// Whether every task is over.
    pub fn finished(&self) -> bool {
        self.tasks.iter().all(MetaTask::is_finished)
    }

    /// Slots whose next step starts an episode inside a task (the model
    /// consolidates their ending episode on it).
    pub fn episode_boundaries(&self) -> Vec<bool> {
        self.prev.iter().map(|p| p.2 && !p.3).collect()
    }

    /// The next step's inputs (T = 1), with zero latent noise of `latent` dims.
    pub fn inputs(&self, latent: i64, device: Device) -> SequenceInputs {
        let n = self.tasks.len() as i64;
        let images: Vec<f32> = self.views.iter().flatten().map(|&v| f32::from(v)).collect();
        let row = |v: Vec<f32>| Tensor::from_slice(&v).reshape([1, n]).to_device(device);
        let flag = |b: bool| f32::from(u8::from(b));
        SequenceInputs {
            images: Tensor::from_slice(&images)
                .reshape([1, n, IMAGE_LEN as i64])
                .to_device(device),
            prev_actions: Tensor::from_slice(&self.prev.iter().map(|p| p.0).collect::<Vec<i64>>())
                .reshape([1, n])
                .to_device(device),
            rewards: row(self.prev.iter().map(|p| p.1).collect()),
            episode_start: row(self.prev.iter().map(|p| flag(p.2)).collect()),
            task_start: row(self.prev.iter().map(|p| flag(p.3)).collect()),
            latent_noise: Tensor::zeros([1, n, latent], (Kind::Float, device)),
        }
    }

    /// Applies one action per slot (ignored for finished tasks).
    pub fn step(&mut self, actions: &[Action]) {
        for (i, task) in self.tasks.iter_mut().enumerate() {
            if task.is_finished() {
                self.prev[i] = (0, 0.0, false, false);
                continue;
            }
            let s = task.step(actions[i]);
            self.views[i] = if s.episode_end {
                task.terminal_observation().image
            } else {
                task.observation().image
            };
            self.prev[i] = if s.task_end {
                (0, 0.0, true, true)
            } else {
                (actions[i] as i64, s.reward as f32, s.episode_end, false)
            };
        }
    }
}

/// What the agent observes before its next action. After an episode end
/// inside a task that is the terminal observation (with the done flag set by
/// the model), not the reset episode's first one: as in VariBAD's BAMDP
/// wrapper, the env has already been reset and the action chosen on the
/// terminal observation is the new episode's first (bimrl-spec.md D20).
fn agent_view<'t>(task: &'t MetaTask, rec: Option<&Recording>) -> &'t minigrid::Observation {
    match rec {
        Some(rec) if rec.episode_start && !rec.task_start => task.terminal_observation(),
        _ => task.observation(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Agent, ModelConfig};
    use minigrid::{lookup, MiniGridEnv};

    /// Replays every recorded task on a fresh env: each record's image must be
    /// what the agent really saw (the terminal observation at an episode
    /// start inside a task), and each action must be applied to the env as
    /// it then was (the reset episode after a boundary).
    #[test]
    fn records_show_the_terminal_observation_and_act_on_the_reset_episode() {
        let spec = lookup("MiniGrid-Empty-5x5-v0").expect("env");
        let cfg = ModelConfig::preset("bimrl", i64::from(spec.max_steps)).expect("preset");
        let agent = Agent::new(&cfg, Device::Cpu, 4);
        // Short episodes: random play on a small room truncates at max_steps
        // or reaches the goal, so every task crosses episode boundaries.
        let mut sampler = Sampler::new(
            &agent.model,
            spec,
            3,
            4,
            SeedStream::training(5, 1),
            Device::Cpu,
        );
        let mut tasks = Vec::new();
        sampler
            .run_round(&agent.model, 0, 4, |t| tasks.push(t))
            .expect("round");
        let mut boundaries = 0;
        for task in &tasks {
            let mut env = MiniGridEnv::new(spec);
            let mut want = *env.reset(Some(task.seed));
            let mut terminal = 0;
            for t in 0..task.len() {
                let image = &task.images[t * IMAGE_LEN..(t + 1) * IMAGE_LEN];
                assert_eq!(image, &want.image[..], "seed {} step {t}", task.seed);
                let action = Action::from_index(task.actions[t] as usize).expect("action");
                let step = env.step(action);
                assert_eq!(step.reward as f32, task.rewards[t]);
                want = *env.observation();
                if step.done() {
                    let recorded =
                        &task.terminal_images[terminal * IMAGE_LEN..(terminal + 1) * IMAGE_LEN];
                    assert_eq!(recorded, &want.image[..]);
                    terminal += 1;
                    if t + 1 < task.len() {
                        assert!(task.episode_start[t + 1]);
                        boundaries += 1;
                        // The agent sees `want` (terminal) next, but acts on the reset env.
                        env.reset(Some(task.seed));
                    }
                } else if t + 1 < task.len() {
                    assert!(!task.episode_start[t + 1]);
                }
            }
            assert_eq!(terminal, 3, "seed {}", task.seed);
        }
        assert_eq!(boundaries, 8);
    }

    /// A frame budget finishes every task it starts, and those are the next
    /// seeds of the stream in order, whatever their lengths. With one slot
    /// its rule shows exactly: a task starts while the finished tasks'
    /// frames plus their mean length fit the budget. A budget of k·H+ never
    /// takes fewer than k tasks.
    #[test]
    fn a_frame_budget_finishes_every_task_it_starts() {
        let spec = lookup("MiniGrid-Empty-5x5-v0").expect("env");
        let cfg = ModelConfig::preset("rl2", i64::from(spec.max_steps)).expect("preset");
        let agent = Agent::new(&cfg, Device::Cpu, 3);
        let episodes = 2;
        let horizon = episodes * spec.max_steps as usize;
        let budget = 3 * horizon;
        for num_envs in [1, 4] {
            let mut sampler = Sampler::new(
                &agent.model,
                spec,
                episodes,
                num_envs,
                SeedStream::training(7, 1),
                Device::Cpu,
            );
            let mut tasks = Vec::new();
            let frames = sampler
                .run_round(&agent.model, 0, RoundBudget::Frames(budget), |t| {
                    tasks.push(t)
                })
                .expect("round");
            let lens: Vec<usize> = tasks.iter().map(TaskTrajectory::len).collect();
            assert_eq!(frames, lens.iter().sum::<usize>(), "{num_envs} slots");
            assert!(tasks.len() >= 3, "{lens:?}");
            assert!(frames <= budget + num_envs * horizon, "{lens:?}");
            let mut seeds: Vec<u64> = tasks.iter().map(|t| t.seed).collect();
            seeds.sort_unstable();
            let want: Vec<u64> = (7..7 + tasks.len() as u64).collect();
            assert_eq!(seeds, want, "{num_envs} slots");
            assert_eq!(sampler.seeds().next, 7 + tasks.len() as u64);
            assert!(tasks.iter().all(|t| t.episodes == episodes as u32));
            if num_envs == 1 {
                let fits = |done: &[usize]| {
                    let sum: usize = done.iter().sum();
                    sum + sum.div_ceil(done.len()) <= budget
                };
                for i in 1..lens.len() {
                    assert!(
                        fits(&lens[..i]),
                        "task {i} started past the budget: {lens:?}"
                    );
                }
                assert!(!fits(&lens), "the round stopped early: {lens:?}");
            }
        }
    }

    #[test]
    fn a_task_budget_plays_exactly_that_many_tasks() {
        let spec = lookup("MiniGrid-Empty-5x5-v0").expect("env");
        let cfg = ModelConfig::preset("rl2", i64::from(spec.max_steps)).expect("preset");
        let agent = Agent::new(&cfg, Device::Cpu, 3);
        let mut sampler = Sampler::new(
            &agent.model,
            spec,
            2,
            3,
            SeedStream::training(0, 1),
            Device::Cpu,
        );
        for n in [1, 5] {
            let mut count = 0;
            sampler
                .run_round(&agent.model, 0, n, |_| count += 1)
                .expect("round");
            assert_eq!(count, n);
        }
        assert_eq!(sampler.seeds().next, 6);
        assert!(!RoundBudget::Frames(10).met_by(100, 9));
        assert!(RoundBudget::Frames(10).met_by(1, 10));
        assert!(RoundBudget::Tasks(2).met_by(2, 0) && !RoundBudget::Tasks(2).met_by(1, 99));
    }
}
