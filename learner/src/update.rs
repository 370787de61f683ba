//! One learner update on a batch of whole tasks: the rewards the policy is
//! trained on (extrinsic × c_ext + the variant's bonus), GAE over each task,
//! then epochs × minibatches of whole tasks, each recomputed from the task's
//! start through the current weights (full BPTT, or truncated BPTT), with
//! PPO + ELBO + level-2 value prediction + memory losses in one backward pass
//! and three optimiser groups.
//!
//! Gradient separation (bimrl-spec.md D13) comes from the model's detaches:
//! the encoder only gets ELBO gradients, the world model ELBO gradients
//! through the decoders, the value predictor its own loss, and the
//! controller, memory, Hebbian meta-parameters and actor-critic PPO's.

use std::collections::BTreeMap;

use common::model::decoders::Decoders;
use common::model::layers::RunningNorm;
use common::model::{
    action_log_probs, Agent, ExplorationBonus, SequenceOutput, GROUP_HEBB_META, GROUP_MODEL,
    GROUP_POLICY, OBS_DIM,
};
use common::rollout::TaskTrajectory;
use minigrid::splitmix::SplitMix64;
use tch::{nn, Device, Kind, Tensor};

use crate::batch::{per_task_to_tensor, tensor_to_per_task, Layout, TaskBatch};
use crate::buffer::TaskBuffer;
use crate::config::{TrainConfig, ValueTarget};
use crate::exploration::{bebold_bonus, first_visit, hyperx_weight, Rnd};
use crate::losses::gae::{gae, k_step_returns};
use crate::losses::masked_mean;
use crate::optim::{linear_anneal, step_lr, Adam};
use crate::profile::Sections;

mod lanes;
mod terms;
use lanes::LaneSplit;
use terms::{Minibatch, WeightedSum};

/// Losses and diagnostics of one update (means over its minibatches).
pub type UpdateStats = BTreeMap<&'static str, f64>;

/// The learner's trainable state: the agent, its training-only heads, the
/// optimisers and the counters.
pub struct Learner {
    /// The resolved config.
    pub cfg: TrainConfig,
    /// Model and weights (what actors receive).
    pub agent: Agent,
    /// Decoder weights (never sent).
    pub decoders_vs: nn::VarStore,
    /// Decoders (absent for RL²).
    pub decoders: Option<Decoders>,
    /// RND networks (BeBold, HyperX).
    pub rnd: Option<Rnd>,
    /// Optimiser over the agent (groups: policy, model, Hebbian meta).
    pub opt: Adam,
    /// Optimiser over decoders and the RND predictor.
    pub opt_heads: Adam,
    /// Updates done.
    pub updates: u64,
    /// Frames consumed.
    pub frames: u64,
    /// Tasks consumed (the in-process trainer's training seeds go on from
    /// here after a resume).
    pub tasks: u64,
    /// Recent complete tasks for VAE batches.
    pub buffer: TaskBuffer,
    /// Subsampling and shuffling stream.
    pub rng: SplitMix64,
    /// Optimiser steps skipped for a non-finite loss or gradient, by reason
    /// (`loss`, `gradient`; `module gradient`: steps some modules sat out
    /// while the others stepped).
    pub skipped: BTreeMap<&'static str, u64>,
    /// Optimiser steps skipped in a row (0 after every applied step).
    pub skipped_in_row: u64,
    /// Test and drill hook: the next optimiser step's gradients become NaN
    /// in one module or in all (then the hook clears).
    pub poison_next_grad: GradPoison,
    /// The module the hook last poisoned.
    pub poisoned: Option<String>,
    /// Running variance of the discounted task return of c_ext·r_ext, for
    /// `reward.normalize_for_policy` (also in `decoders_vs`).
    return_norm: RunningNorm,
    /// Per-section time and op counts of updates, when profiling (the
    /// profile bench sets it; `None` costs nothing).
    pub profile: Option<Sections>,
    /// Pack short tasks behind each other in a batch's lanes (the default;
    /// the same update as one task per lane, in fewer cells). Off only to
    /// compare the two (the packing test, the profile bench).
    pub pack_tasks: bool,
    /// One copy of the agent per extra thread of a split update
    /// (`run.update_threads` − 1; `update::lanes`).
    replicas: Vec<Agent>,
    device: Device,
}

/// Why the learner refuses to go on.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// Too many non-finite optimiser steps in a row.
    #[error("{count} optimiser steps in a row had a non-finite loss or gradient (limit guard.max_consecutive_skips = {limit}); see the log for the offending terms")]
    NonFinite {
        /// Steps skipped in a row.
        count: u64,
        /// The configured limit.
        limit: u64,
    },
    /// The weights themselves became non-finite (never published).
    #[error("the weights hold a non-finite value ({0}); they are not published")]
    NonFiniteWeights(String),
}

/// A module's gradient norm this many times `ppo.max_grad_norm` is logged
/// as a spike. In the authors'-rate study the GRU baselines' norms never
/// passed 5.7 and the BRIM variants' passed 500 in under 1% of their updates,
/// until `bimrl-no-memory` N4-S5 seed 2's grew to 1e18 and overflowed.
const SPIKE_FACTOR: f64 = 1e3;

/// Every reason `Learner::skipped` counts under (a checkpoint restores
/// only these).
pub const SKIP_REASONS: [&str; 3] = [LOSS_SKIP, GRADIENT_SKIP, MODULE_SKIP];

/// Steps skipped for a non-finite loss.
const LOSS_SKIP: &str = "loss";

/// Steps skipped because every module's gradient was non-finite.
const GRADIENT_SKIP: &str = "gradient";

/// Steps some modules sat out while the others stepped.
const MODULE_SKIP: &str = "module gradient";

/// Which gradients `Learner::poison_next_grad` turns into NaN.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub enum GradPoison {
    /// None.
    #[default]
    Off,
    /// Those of the optimiser's first module with a gradient.
    OneModule,
    /// Every gradient.
    Every,
}

/// Per policy-lag bucket (0, 1, 2, 3, 4 or more versions): clipped steps
/// and all steps, summed over minibatches.
const LAG_CLIPPED: [&str; 5] = [
    "lagclip/clipped/0",
    "lagclip/clipped/1",
    "lagclip/clipped/2",
    "lagclip/clipped/3",
    "lagclip/clipped/4+",
];
const LAG_STEPS: [&str; 5] = [
    "lagclip/steps/0",
    "lagclip/steps/1",
    "lagclip/steps/2",
    "lagclip/steps/3",
    "lagclip/steps/4+",
];
/// The clip fraction of tasks acted 0, 1, 2, 3 and 4 or more versions ago.
pub const CLIPFRAC_BY_LAG: [&str; 5] = [
    "clipfrac_lag/0",
    "clipfrac_lag/1",
    "clipfrac_lag/2",
    "clipfrac_lag/3",
    "clipfrac_lag/4+",
];
/// Profile sections of each epoch's recompute (the last takes later epochs).
const RECOMPUTE_LAPS: [&str; 4] = [
    "recompute, epoch 1",
    "recompute, epoch 2",
    "recompute, epoch 3",
    "recompute, epoch 4+",
];

/// Belief KL to the task's final posterior, by episode (1-based; the last
/// entry also takes any later episode).
pub const BELIEF_KL: [&str; 4] = [
    "belief/kl_ep1",
    "belief/kl_ep2",
    "belief/kl_ep3",
    "belief/kl_ep4",
];

fn named_group(
    vs: &nn::VarStore,
    group_of: impl Fn(&str) -> usize,
) -> Vec<(String, Tensor, usize)> {
    let mut v: Vec<(String, Tensor, usize)> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .map(|(name, t)| {
            let g = group_of(&name);
            (name, t, g)
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn model_group(name: &str) -> usize {
    if name.starts_with("policy.") {
        GROUP_POLICY
    } else if name.ends_with("meta_a") || name.ends_with("meta_b") {
        GROUP_HEBB_META
    } else {
        GROUP_MODEL
    }
}

impl Learner {
    /// A learner with freshly initialised weights.
    pub fn new(
        cfg: TrainConfig,
        device: Device,
    ) -> Result<Learner, crate::config::TrainConfigError> {
        let model_cfg = cfg.model_config()?;
        tch::set_num_threads(cfg.run.threads);
        let agent = Agent::new(&model_cfg, device, cfg.run.seed);
        // Built from the same seed, a replica draws what the agent drew and
        // leaves libtorch's generator where the agent left it.
        let replicas = (1..cfg.run.update_threads)
            .map(|_| Agent::new(&model_cfg, device, cfg.run.seed))
            .collect();
        let decoders_vs = nn::VarStore::new(device);
        let decoders = Decoders::new(decoders_vs.root() / "decoders", &model_cfg);
        let rnd = match model_cfg.exploration {
            ExplorationBonus::BeBold => Some(Rnd::new(OBS_DIM, device, cfg.run.seed + 1)),
            ExplorationBonus::HyperX => Some(Rnd::new(
                OBS_DIM + 2 * model_cfg.encoder.latent,
                device,
                cfg.run.seed + 1,
            )),
            _ => None,
        };
        let o = &cfg.optim;
        let opt = Adam::new(
            named_group(&agent.vs, model_group),
            o.adam_beta1,
            o.adam_beta2,
            o.adam_eps,
        );
        let mut heads = named_group(&decoders_vs, |_| 0);
        if let Some(r) = &rnd {
            heads.extend(
                named_group(&r.predictor_vs, |_| 0)
                    .into_iter()
                    .map(|(n, t, g)| (format!("rnd.{n}"), t, g)),
            );
        }
        let opt_heads = Adam::new(heads, o.adam_beta1, o.adam_beta2, o.adam_eps);
        let buffer = TaskBuffer::new(cfg.elbo.buffer_tasks);
        let rng = SplitMix64::for_seed(cfg.run.seed as u64);
        let stats = decoders_vs.root() / "learner_stats";
        let return_norm = RunningNorm::new(&stats / "policy_return", 1);
        let mut learner = Learner {
            cfg,
            agent,
            decoders_vs,
            decoders,
            rnd,
            opt,
            opt_heads,
            updates: 0,
            frames: 0,
            tasks: 0,
            buffer,
            rng,
            skipped: BTreeMap::new(),
            skipped_in_row: 0,
            poison_next_grad: GradPoison::Off,
            poisoned: None,
            return_norm,
            profile: None,
            pack_tasks: true,
            replicas,
            device,
        };
        learner.apply_schedules();
        Ok(learner)
    }

    /// `tasks` as a batch: packed into lanes, or one per lane.
    fn batch(&self, tasks: &[&TaskTrajectory]) -> TaskBatch {
        let lengths: Vec<usize> = tasks.iter().map(|t| t.len()).collect();
        let layout = if self.pack_tasks {
            Layout::packed(&lengths)
        } else {
            Layout::padded(&lengths)
        };
        let latent = self.agent.config().encoder.latent;
        TaskBatch::with_layout(tasks, layout, latent, self.device)
    }

    /// Charges the time since the previous lap to profile section `name`.
    fn lap(&mut self, name: &'static str) {
        if let Some(p) = &mut self.profile {
            p.lap(name);
        }
    }

    /// The policy version actors should tag data with (= updates done).
    pub fn version(&self) -> u64 {
        self.updates
    }

    /// Whether training may go on: an error once `guard.max_consecutive_skips`
    /// optimiser steps in a row were skipped, or when a weight is non-finite.
    /// Callers check it after every update, before publishing.
    pub fn health(&self) -> Result<(), LearnerError> {
        let limit = self.cfg.guard.max_consecutive_skips;
        if self.skipped_in_row >= limit {
            return Err(LearnerError::NonFinite {
                count: self.skipped_in_row,
                limit,
            });
        }
        if let Some(name) = first_nonfinite(&self.agent.vs) {
            return Err(LearnerError::NonFiniteWeights(name));
        }
        Ok(())
    }

    /// Optimiser steps skipped so far (all reasons).
    pub fn skipped_total(&self) -> u64 {
        self.skipped.values().sum()
    }

    /// Sets every learning rate for the frames consumed (the linear anneal:
    /// tasks end early once episodes succeed, so counting updates would
    /// reach 0 before the budget, bimrl-spec.md D18) and the updates done
    /// (the Hebbian StepLR). Call after restoring a checkpoint.
    pub fn apply_schedules(&mut self) {
        let o = &self.cfg.optim;
        let frac = if o.anneal_lr {
            linear_anneal(self.frames, self.cfg.run.total_frames)
        } else {
            1.0
        };
        self.opt.set_lr(GROUP_POLICY, o.lr_policy * frac);
        self.opt.set_lr(GROUP_MODEL, o.lr_model * frac);
        self.opt.set_lr(
            GROUP_HEBB_META,
            o.lr_hebb * step_lr(self.updates, o.hebb_lr_step, o.hebb_lr_gamma),
        );
        self.opt_heads.set_lr(0, o.lr_model * frac);
    }

    /// The model's outputs over a batch's lanes from fresh states, in one
    /// pass (tests compare against it).
    #[cfg(test)]
    fn forward(&self, inputs: &common::model::SequenceInputs, n: i64) -> SequenceOutput {
        let tbptt = self.cfg.ppo.tbptt as i64;
        lanes::sequence_forward(&self.agent.model, inputs, n, tbptt, self.device)
    }

    /// How the update's passes split their lanes over threads.
    fn lanes(&mut self) -> LaneSplit<'_> {
        LaneSplit {
            agent: &self.agent,
            replicas: &mut self.replicas,
            tbptt: self.cfg.ppo.tbptt as i64,
            device: self.device,
        }
    }

    /// Per-step prediction errors of the one-step decoders `[T·B]` each
    /// (state MSE, action NLL, reward BCE) for the batch's transitions.
    fn prediction_errors(
        &self,
        out: &SequenceOutput,
        batch: &TaskBatch,
    ) -> Option<(Tensor, Tensor, Tensor)> {
        let dec = self.decoders.as_ref()?;
        let m = decoder_latent(out)?;
        let rows = batch.t_len * batch.b;
        let obs = batch.obs.reshape([rows, OBS_DIM]);
        let next = batch.next_obs.reshape([rows, OBS_DIM]);
        let actions = batch.actions.reshape([rows]);
        let rewards = batch.rewards.reshape([rows]);
        let zeros = Tensor::zeros([rows], (Kind::Float, self.device));
        Some(tch::no_grad(|| {
            let (states, success, action_logits) = dec.one_step_predictions(
                &m,
                &dec.embed_states(&obs),
                &dec.embed_states(&next),
                &dec.embed_actions(&actions),
            );
            let e_s = states
                .map(|p| (p - &next).square().mean_dim(1, false, Kind::Float))
                .unwrap_or_else(|| zeros.shallow_clone());
            let e_a = action_logits
                .map(|l| {
                    -l.log_softmax(-1, Kind::Float)
                        .gather(1, &actions.unsqueeze(1), false)
                        .squeeze_dim(1)
                })
                .unwrap_or_else(|| zeros.shallow_clone());
            let e_r = success
                .map(|l| {
                    l.binary_cross_entropy_with_logits::<Tensor>(
                        &rewards.gt(0.0).to_kind(Kind::Float),
                        None,
                        None,
                        tch::Reduction::None,
                    )
                })
                .unwrap_or_else(|| zeros.shallow_clone());
            (e_s, e_a, e_r)
        }))
    }

    /// The rewards PPO is trained on, per task, and bonus diagnostics.
    // Tensor sums stay out of place: `+=` would modify graph tensors in place.
    #[allow(clippy::assign_op_pattern)]
    fn shaped_rewards(
        &mut self,
        tasks: &[&TaskTrajectory],
        batch: &TaskBatch,
        out: &SequenceOutput,
        stats: &mut UpdateStats,
    ) -> Vec<Vec<f32>> {
        let r = self.cfg.reward.clone();
        let r = &r;
        let rows = batch.t_len * batch.b;
        let mut bonus = Tensor::zeros([rows], (Kind::Float, self.device));
        match self.agent.config().exploration {
            ExplorationBonus::MemoryCuriosity if r.curiosity_beta > 0.0 => {
                if let Some((e_s, e_a, e_r)) = self.prediction_errors(out, batch) {
                    let curiosity =
                        e_s * r.lambda_state + e_a * r.lambda_action + e_r * r.lambda_reward;
                    bonus = curiosity * batch.newness.reshape([rows]) * r.curiosity_beta;
                }
            }
            ExplorationBonus::BeBold => {
                if let Some(rnd) = &self.rnd {
                    let first = Tensor::from_slice(&first_visit(tasks, &batch.layout))
                        .to_device(self.device);
                    bonus = bebold_bonus(
                        rnd,
                        &batch.obs.reshape([rows, OBS_DIM]),
                        &batch.next_obs.reshape([rows, OBS_DIM]),
                        &first,
                        r.bebold_scale,
                    );
                }
            }
            ExplorationBonus::HyperX => {
                let total = self.cfg.run.total_frames;
                let frac = self.cfg.reward.hyperx_anneal_fraction;
                let w_rnd = hyperx_weight(r.hyperx_rnd_weight, self.frames, total, frac);
                let w_vae = hyperx_weight(r.hyperx_vae_weight, self.frames, total, frac);
                if let (Some(rnd), Some(hyper)) = (&self.rnd, hyper_state(out, &batch.next_obs)) {
                    bonus = rnd.novelty(&hyper) * w_rnd;
                }
                if let Some((e_s, _, e_r)) = self.prediction_errors(out, batch) {
                    let vae = e_s * r.hyperx_vae_state_coef + e_r * r.hyperx_vae_reward_coef;
                    bonus = bonus + vae * w_vae;
                }
            }
            _ => {}
        }
        let valid = batch.valid.reshape([rows]);
        stats.insert(
            "reward/bonus_mean",
            masked_mean(&bonus, &valid).double_value(&[]),
        );
        let bonus = tensor_to_per_task(&bonus.reshape([batch.t_len, batch.b]), &batch.layout);
        let extrinsic: Vec<Vec<f32>> = tasks
            .iter()
            .map(|t| {
                t.rewards
                    .iter()
                    .map(|&x| x * r.extrinsic_scale as f32)
                    .collect()
            })
            .collect();
        let extrinsic = if r.normalize_for_policy {
            self.normalize_policy_rewards(extrinsic)
        } else {
            extrinsic
        };
        let shaped: Vec<Vec<f32>> = extrinsic
            .iter()
            .zip(&bonus)
            .map(|(e, b)| e.iter().zip(b).map(|(e, b)| e + b).collect())
            .collect();
        let total_bonus: f64 = bonus.iter().flatten().map(|&b| f64::from(b).abs()).sum();
        let total: f64 = shaped.iter().flatten().map(|&x| f64::from(x).abs()).sum();
        // Unmeasured (absent, NaN in metrics.csv) when the batch holds no
        // reward at all: a bonus-free variant's batch of failed tasks.
        if total > 0.0 {
            stats.insert("reward/bonus_share", total_bonus / total);
        }
        shaped
    }

    /// VariBAD's `VecNormalize` of the policy's rewards: the discounted
    /// return of each task's rewards (reset at the task start) is folded into
    /// the running variance, then every reward is divided by its deviation
    /// and clipped to ±10 (no mean shift).
    fn normalize_policy_rewards(&mut self, rewards: Vec<Vec<f32>>) -> Vec<Vec<f32>> {
        let gamma = self.cfg.ppo.gamma as f32;
        let returns: Vec<f32> = rewards
            .iter()
            .flat_map(|task| {
                task.iter().scan(0f32, move |ret, &r| {
                    *ret = *ret * gamma + r;
                    Some(*ret)
                })
            })
            .collect();
        if returns.is_empty() {
            return rewards;
        }
        self.return_norm
            .update(&Tensor::from_slice(&returns).reshape([-1, 1]));
        rewards
            .into_iter()
            .map(|task| {
                let t = Tensor::from_slice(&task).reshape([-1, 1]);
                Vec::<f32>::try_from(self.return_norm.scale(&t).reshape([-1]))
                    .expect("normalised rewards")
            })
            .collect()
    }

    /// One update on `tasks` (complete, validated). Returns its statistics.
    pub fn update(&mut self, tasks: &[TaskTrajectory]) -> UpdateStats {
        let refs: Vec<&TaskTrajectory> = tasks.iter().collect();
        if let Some(p) = &mut self.profile {
            p.restart();
        }
        let batch = self.batch(&refs);
        let mut stats = UpdateStats::new();
        self.lap("batch");
        // Current-weights pass: critic values, latents for the bonuses.
        let out0 = self.lanes().forward_no_grad(&batch.inputs, batch.b);
        self.lap("current-weights pass");
        let values0 = tensor_to_per_task(&out0.values, &batch.layout);
        let (prox_log_probs, behaviour_weights) =
            self.proximal_policy(tasks, &batch, &out0, &mut stats);
        let shaped = self.shaped_rewards(&refs, &batch, &out0, &mut stats);
        let (gamma, lambda) = (self.cfg.ppo.gamma, self.cfg.ppo.gae_lambda);
        let mut advantages = Vec::with_capacity(tasks.len());
        let mut returns = Vec::with_capacity(tasks.len());
        let mut vp_targets: Vec<Vec<f32>> = Vec::with_capacity(tasks.len());
        for (r, v) in shaped.iter().zip(&values0) {
            let (adv, ret) = gae(r, v, gamma, lambda);
            vp_targets.push(match self.cfg.value_prediction.target {
                ValueTarget::KStepTd => k_step_returns(r, v, gamma, self.cfg.value_prediction.k),
                ValueTarget::Gae => ret.clone(),
            });
            advantages.push(adv);
            returns.push(ret);
        }
        stats.insert(
            "reward/shaped_mean",
            shaped.iter().flatten().map(|&x| f64::from(x)).sum::<f64>()
                / batch.frames().max(1) as f64,
        );
        if self.cfg.value_prediction.normalize_targets {
            vp_targets = standardize(vp_targets);
        }
        self.lap("bonuses, GAE, targets");
        self.diagnostics(tasks, &batch, &out0, &mut stats);
        self.lap("diagnostics");

        let n_tasks = tasks.len();
        let minibatches = self.cfg.ppo.minibatches.min(n_tasks).max(1);
        let mut sums: BTreeMap<&'static str, f64> = BTreeMap::new();
        let mut count = 0.0;
        for epoch in 0..self.cfg.ppo.epochs {
            let mut order: Vec<usize> = (0..n_tasks).collect();
            for i in (1..order.len()).rev() {
                order.swap(i, (self.rng.next_u64() % (i as u64 + 1)) as usize);
            }
            for mb in 0..minibatches {
                let chosen: Vec<usize> = order
                    .iter()
                    .copied()
                    .skip(mb)
                    .step_by(minibatches)
                    .collect();
                let extra = self
                    .buffer
                    .sample(self.cfg.elbo.buffer_tasks_per_minibatch, &mut self.rng);
                let mb_stats = self.minibatch_step(
                    tasks,
                    &chosen,
                    &extra,
                    &advantages,
                    &returns,
                    &values0,
                    &vp_targets,
                    (&prox_log_probs, &behaviour_weights),
                    epoch,
                );
                for (k, v) in mb_stats {
                    *sums.entry(k).or_insert(0.0) += v;
                }
                count += 1.0;
            }
        }
        for (k, v) in &sums {
            stats.insert(k, v / count);
        }
        for i in 0..CLIPFRAC_BY_LAG.len() {
            let steps = sums.get(LAG_STEPS[i]).copied().unwrap_or(0.0);
            let clipped = sums.get(LAG_CLIPPED[i]).copied().unwrap_or(0.0);
            stats.remove(LAG_STEPS[i]);
            stats.remove(LAG_CLIPPED[i]);
            if steps > 0.0 {
                stats.insert(CLIPFRAC_BY_LAG[i], clipped / steps);
            }
        }
        stats.insert("optim/lr_policy", self.opt.lr(GROUP_POLICY));
        stats.insert("optim/lr_model", self.opt.lr(GROUP_MODEL));
        if let Some(mem) = self
            .agent
            .model
            .memory
            .as_ref()
            .filter(|m| m.hebbian_enabled())
        {
            // The Hebbian write is A- and B-scaled: when they shrink, the
            // matrix stays empty whatever the events (the penalty and the
            // StepLR on this group are the suspects, docs/results-authors-rate.md).
            let (a, b) = (&mem.hebbian.a, &mem.hebbian.b);
            stats.insert("memory/hebb_meta_a_norm", a.norm().double_value(&[]));
            stats.insert("memory/hebb_meta_b_norm", b.norm().double_value(&[]));
            stats.insert("optim/lr_hebb", self.opt.lr(GROUP_HEBB_META));
        }
        stats.insert("guard/skipped_total", self.skipped_total() as f64);
        stats.insert("batch/tasks", tasks.len() as f64);
        stats.insert("batch/fill", batch.layout.fill());
        // Running statistics move only here, between updates (the model's
        // invariant: acting and recomputing never change them).
        self.update_normalizers(&batch, &out0);
        for t in tasks {
            self.buffer.push(t.clone());
        }
        self.updates += 1;
        self.frames += batch.frames() as u64;
        self.tasks += tasks.len() as u64;
        self.apply_schedules();
        self.lap("normalisers, buffer");
        stats
    }

    #[allow(clippy::too_many_arguments)]
    fn minibatch_step(
        &mut self,
        tasks: &[TaskTrajectory],
        chosen: &[usize],
        extra: &[TaskTrajectory],
        advantages: &[Vec<f32>],
        returns: &[Vec<f32>],
        values0: &[Vec<f32>],
        vp_targets: &[Vec<f32>],
        (prox_log_probs, behaviour_weights): (&[Vec<f32>], &[Vec<f32>]),
        epoch: usize,
    ) -> BTreeMap<&'static str, f64> {
        let mut refs: Vec<&TaskTrajectory> = chosen.iter().map(|&i| &tasks[i]).collect();
        let n_current = refs.len();
        refs.extend(extra.iter());
        let batch = self.batch(&refs);
        let b = batch.b;
        // PPO and value losses only on the current batch's tasks' steps.
        let current: Vec<Vec<f32>> = refs
            .iter()
            .enumerate()
            .map(|(j, t)| vec![if j < n_current { 1.0 } else { 0.0 }; t.len()])
            .collect();
        let policy_mask = per_task_to_tensor(&current, &batch.layout, self.device);
        let pad = |per_task: &[Vec<f32>]| {
            let mut v: Vec<Vec<f32>> = chosen.iter().map(|&i| per_task[i].clone()).collect();
            v.extend(extra.iter().map(|t| vec![0.0; t.len()]));
            per_task_to_tensor(&v, &batch.layout, self.device)
        };
        let (advantages, returns) = (pad(advantages), pad(returns));
        let (old_values, vp_targets) = (pad(values0), pad(vp_targets));
        let (prox_log_probs, behaviour_weights) = (pad(prox_log_probs), pad(behaviour_weights));
        self.lap("minibatch assembly");

        // Before any term: the ELBO's reconstruction takes its gradients as
        // it is computed (in chunks, to bound its memory).
        self.opt.zero_grad();
        self.opt_heads.zero_grad();
        let (out, lane_graphs) = self.lanes().forward(&batch.inputs, b);
        self.lap(RECOMPUTE_LAPS[epoch.min(RECOMPUTE_LAPS.len() - 1)]);
        let mb = Minibatch {
            batch,
            out,
            tasks,
            chosen,
            policy_mask,
            advantages,
            returns,
            old_values,
            vp_targets,
            prox_log_probs,
            behaviour_weights,
        };
        let mut stats = BTreeMap::new();
        let ppo = self.ppo_terms(&mb, &mut stats);
        self.lap("PPO terms");
        let elbo = self.elbo_terms(&mb, &mut stats);
        self.lap("ELBO terms");
        let value_prediction = self.value_prediction_terms(&mb, &mut stats);
        self.lap("value-prediction terms");
        let memory = self.memory_terms(&mb, &mut stats);
        self.lap("memory terms");
        let rnd = self.rnd_terms(&mb, &mut stats);
        self.lap("RND terms");

        // The loss: PPO's three terms, then every auxiliary loss the variant
        // has, each with its coefficient.
        let (p, ml) = (&self.cfg.ppo, &self.cfg.memory_loss);
        let mut sum = WeightedSum::default();
        sum.add("policy", Some(&ppo.policy), 1.0);
        sum.add("value", Some(&ppo.value), p.value_coef);
        sum.add("entropy", Some(&ppo.entropy), -p.entropy_coef);
        sum.add("elbo", elbo.as_ref().map(|e| &e.value), self.cfg.elbo.coef);
        sum.add(
            "value_prediction",
            value_prediction.as_ref(),
            self.cfg.value_prediction.coef,
        );
        sum.add(
            "memory_retrieval",
            memory.retrieval.as_ref(),
            ml.retrieval_coef,
        );
        sum.add("hebb_l2", memory.hebb_l2.as_ref(), 1.0);
        sum.add("rnd", rnd.as_ref(), 1.0);
        let (loss, terms) = (sum.total(), sum.terms);
        let total = loss.double_value(&[]);
        stats.insert("losses/total", total);
        let values: Vec<(&'static str, f64)> = terms
            .iter()
            .map(|(n, t)| (*n, t.double_value(&[])))
            .collect();
        let abs_sum: f64 = values.iter().map(|(_, v)| v.abs()).sum();
        if abs_sum.is_finite() && abs_sum > 0.0 {
            for (name, v) in &values {
                stats.insert(share_key(name), v.abs() / abs_sum);
            }
        }
        self.lap("loss read-out");
        if !total.is_finite() {
            let bad: Vec<&str> = values
                .iter()
                .filter(|(_, v)| !v.is_finite())
                .map(|(n, _)| *n)
                .collect();
            tracing::warn!(terms = ?bad, update = self.updates, "non-finite loss: optimiser step skipped");
            self.opt.zero_grad();
            self.opt_heads.zero_grad();
            self.skip_step(LOSS_SKIP);
            return stats;
        }
        match elbo.and_then(|e| e.encoder_grad) {
            Some(encoder_grad) => (loss + encoder_grad).backward(),
            None => loss.backward(),
        }
        if let Some(graphs) = lane_graphs {
            graphs.backward(&self.agent);
        }
        self.lap("backward");
        match std::mem::take(&mut self.poison_next_grad) {
            GradPoison::Off => {}
            GradPoison::OneModule => self.poisoned = self.opt.poison_grads(false),
            GradPoison::Every => {
                self.poisoned = self.opt.poison_grads(true);
                self.opt_heads.poison_grads(true);
            }
        }
        let max = self.cfg.ppo.max_grad_norm;
        // Per module: the encoder's ELBO gradients must not shrink PPO's.
        let norms = self.opt.clip_grad_norm_per_module(max);
        let heads = self.opt_heads.clip_grad_norm_per_module(max);
        let (bad_model, bad_heads) = (norms.non_finite(), heads.non_finite());
        let bad: Vec<&str> = bad_model.iter().chain(&bad_heads).copied().collect();
        if !bad.is_empty() {
            let param = self
                .opt
                .first_nonfinite_grad()
                .or_else(|| self.opt_heads.first_nonfinite_grad())
                .unwrap_or("none found")
                .to_owned();
            if bad.len() == norms.0.len() + heads.0.len() {
                tracing::warn!(%param, modules = ?bad, update = self.updates, "non-finite gradient: optimiser step skipped");
                self.opt.zero_grad();
                self.opt_heads.zero_grad();
                self.skip_step(GRADIENT_SKIP);
                return stats;
            }
            // Each module's gradient comes from its own losses (the
            // hand-offs between modules are detached), so one that
            // overflowed (level 2's BPTT through a whole task can) leaves
            // the others' sound: only it sits this step out.
            tracing::warn!(%param, modules = ?bad, update = self.updates, "non-finite gradient: these modules skip this optimiser step, the others step");
            *self.skipped.entry(MODULE_SKIP).or_insert(0) += 1;
        }
        // A clipped step this far above the limit is an exploding gradient
        // the norm's overflow would otherwise be the first sign of.
        let limit = SPIKE_FACTOR * max;
        let mut spikes = norms.above(limit);
        spikes.extend(heads.above(limit));
        spikes.retain(|(_, n)| n.is_finite());
        if !spikes.is_empty() {
            tracing::warn!(?spikes, update = self.updates, "gradient spike: clipped");
        }
        stats.insert("losses/grad_norm", norms.finite_max());
        // Each optimiser by its own modules' names: the two may share one.
        self.opt.step_except(&bad_model);
        self.opt_heads.step_except(&bad_heads);
        self.skipped_in_row = 0;
        self.lap("clip, optimiser step");
        stats
    }

    /// The policy PPO's ratio is taken against, per task, and the weight of
    /// each step's advantage. A task acted by the current weights gets its
    /// behaviour log-probabilities and weight 1: plain PPO, bit for bit. A
    /// task acted by older weights (policy lag, `ppo.decoupled`) gets the
    /// current-weights pass as its proximal policy and the importance
    /// weight min(π_current / π_behaviour, ρ̄) — decoupled PPO (Hilton et
    /// al. 2022, arXiv:2110.00641) with IMPALA's truncation — so the clip
    /// bounds each update's step from the current policy instead of
    /// anchoring the policy to the one that acted, versions ago.
    fn proximal_policy(
        &self,
        tasks: &[TaskTrajectory],
        batch: &TaskBatch,
        out0: &SequenceOutput,
        stats: &mut UpdateStats,
    ) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let fresh = |t: &TaskTrajectory| t.policy_version >= self.updates;
        let plain = |t: &TaskTrajectory| (t.behaviour_log_probs.clone(), vec![1.0; t.len()]);
        if !self.cfg.ppo.decoupled || tasks.iter().all(fresh) {
            return tasks.iter().map(plain).unzip();
        }
        let current = tch::no_grad(|| action_log_probs(&out0.logits, &batch.actions));
        let current = tensor_to_per_task(&current, &batch.layout);
        let cap = self.cfg.ppo.behaviour_weight_cap as f32;
        let (mut sum, mut truncated, mut steps) = (0.0f64, 0usize, 0usize);
        let pairs = tasks
            .iter()
            .zip(current)
            .map(|(t, cur)| {
                if fresh(t) {
                    return plain(t);
                }
                let w: Vec<f32> = cur
                    .iter()
                    .zip(&t.behaviour_log_probs)
                    .map(|(p, b)| {
                        let rho = (p - b).exp();
                        sum += f64::from(rho);
                        truncated += usize::from(rho > cap);
                        rho.min(cap)
                    })
                    .collect();
                steps += w.len();
                (cur, w)
            })
            .unzip();
        if steps > 0 {
            stats.insert("ppo/behaviour_weight_mean", sum / steps as f64);
            stats.insert(
                "ppo/behaviour_weight_truncated",
                truncated as f64 / steps as f64,
            );
        }
        pairs
    }

    fn skip_step(&mut self, reason: &'static str) {
        *self.skipped.entry(reason).or_insert(0) += 1;
        self.skipped_in_row += 1;
    }

    /// The diagnostics the paper's claims need, from the current-weights
    /// pass: max |W| and ‖W‖ after consolidation, the combining attention on
    /// the Hebbian token (episodes 2+, where it holds something), the
    /// belief's KL to each task's final posterior by episode, and the policy
    /// lag of the batch.
    fn diagnostics(
        &self,
        tasks: &[TaskTrajectory],
        batch: &TaskBatch,
        out: &SequenceOutput,
        stats: &mut UpdateStats,
    ) {
        tch::no_grad(|| {
            if let Some(c) = &out.hebbian_consolidations {
                let gate = c.select(1, 2);
                if gate.sum(Kind::Float).double_value(&[]) > 0.0 {
                    let max_abs = (c.select(1, 0) * &gate).max().double_value(&[]);
                    let norm = masked_mean(&c.select(1, 1), &gate).double_value(&[]);
                    stats.insert("memory/hebb_w_max_abs", max_abs);
                    stats.insert("memory/hebb_w_norm", norm);
                }
            }
            let episode = episode_index(batch, self.device);
            if let Some(att) = &out.hebbian_attention {
                let later = &batch.valid * episode.ge(1).to_kind(Kind::Float);
                if later.sum(Kind::Float).double_value(&[]) > 0.0 {
                    stats.insert(
                        "memory/hebb_attention",
                        masked_mean(att, &later).double_value(&[]),
                    );
                }
            }
            if let (Some(mu), Some(lv)) = (&out.latent_mean, &out.latent_logvar) {
                // The final posterior of each step's task: its last real
                // step (padding reads its own cell; it is masked).
                let layout = &batch.layout;
                let mut last: Vec<i64> = (0..layout.cells() as i64).collect();
                for (j, &len) in layout.lengths.iter().enumerate() {
                    let end = layout.cell(j, len.max(1) - 1) as i64;
                    for t in 0..len {
                        last[layout.cell(j, t)] = end;
                    }
                }
                let idx = Tensor::from_slice(&last).to_device(self.device);
                let size = mu.size();
                let at_end = |x: &Tensor| {
                    x.reshape([size[0] * size[1], size[2]])
                        .index_select(0, &idx)
                        .reshape([size[0], size[1], size[2]])
                };
                let (mu_f, lv_f) = (at_end(mu), at_end(lv));
                let kl = ((&lv_f - lv) + (lv.exp() + (mu - &mu_f).square()) / lv_f.exp() - 1.0)
                    .sum_dim_intlist(2, false, Kind::Float)
                    * 0.5;
                for (k, key) in BELIEF_KL.iter().enumerate() {
                    let in_episode = if k + 1 == BELIEF_KL.len() {
                        episode.ge(k as i64)
                    } else {
                        episode.eq(k as i64)
                    };
                    let mask = &batch.valid * in_episode.to_kind(Kind::Float);
                    if mask.sum(Kind::Float).double_value(&[]) > 0.0 {
                        stats.insert(key, masked_mean(&kl, &mask).double_value(&[]));
                    }
                }
            }
        });
        let lags: Vec<u64> = tasks
            .iter()
            .map(|t| self.updates.saturating_sub(t.policy_version))
            .collect();
        if let (Some(min), Some(max)) = (lags.iter().min(), lags.iter().max()) {
            stats.insert("lag/min", *min as f64);
            stats.insert("lag/max", *max as f64);
            stats.insert(
                "lag/mean",
                lags.iter().sum::<u64>() as f64 / lags.len() as f64,
            );
        }
    }

    fn update_normalizers(&mut self, batch: &TaskBatch, out: &SequenceOutput) {
        let rows = batch.t_len * batch.b;
        let valid_rows = batch.valid.reshape([rows]).nonzero().squeeze_dim(1);
        let pick = |x: &Tensor| x.reshape([rows, -1]).index_select(0, &valid_rows);
        let policy = &mut self.agent.model.policy;
        policy.obs_norm.update(&pick(&batch.obs));
        let task = match (&out.latent_mean, &out.latent_logvar) {
            (Some(mu), Some(lv)) => Tensor::cat(&[mu, lv], 2),
            _ => out.encoder_hidden.shallow_clone(),
        };
        policy.task_norm.update(&pick(&task));
        if let (Some(norm), Some(o3)) = (policy.controller_norm.as_mut(), &out.controller_out) {
            norm.update(&pick(o3));
        }
        if let (Some(mem), Some(o3), Some(mu), Some(lv)) = (
            self.agent.model.memory.as_mut(),
            &out.controller_out,
            &out.latent_mean,
            &out.latent_logvar,
        ) {
            if mem.hebbian_enabled() {
                let belief = Tensor::cat(&[mu, lv], 2);
                let (keys, values) = tch::no_grad(|| {
                    mem.hebbian_keys_values(&pick(&batch.obs), &pick(&belief), &pick(o3))
                });
                mem.update_hebbian_norms(&keys, &values);
            }
        }
    }
}

/// Targets z-scored with this batch's own mean and deviation: the level-2
/// targets are returns of ×c_ext rewards whose distribution moves with
/// success (all zeros, then bimodal around tens), which cumulative running
/// statistics follow too slowly (they normalised late returns to the ±10
/// clip and the term swamped the total); per batch, as PPO's advantages.
fn standardize(targets: Vec<Vec<f32>>) -> Vec<Vec<f32>> {
    let all: Vec<f64> = targets.iter().flatten().map(|&x| f64::from(x)).collect();
    if all.is_empty() {
        return targets;
    }
    let mean = all.iter().sum::<f64>() / all.len() as f64;
    let var = all.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / all.len() as f64;
    let scale = 1.0 / (var.sqrt() + 1e-8);
    targets
        .into_iter()
        .map(|v| {
            v.into_iter()
                .map(|x| ((f64::from(x) - mean) * scale) as f32)
                .collect()
        })
        .collect()
}

/// The stats key of a loss term's share of the total.
fn share_key(term: &str) -> &'static str {
    match term {
        "policy" => "share/policy",
        "value" => "share/value",
        "entropy" => "share/entropy",
        "elbo" => "share/elbo",
        "value_prediction" => "share/value_prediction",
        "memory_retrieval" => "share/memory_retrieval",
        "hebb_l2" => "share/hebb_l2",
        "rnd" => "share/rnd",
        _ => "share/other",
    }
}

/// The first variable of `vs` (by name) holding a NaN or an infinity.
pub fn first_nonfinite(vs: &nn::VarStore) -> Option<String> {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter()
        .find(|(_, t)| !bool::try_from(t.isfinite().all()).unwrap_or(false))
        .map(|(name, _)| name)
}

/// The decoder latent z ‖ o1 (or z alone) flattened to `[T·B, d]`.
fn decoder_latent(out: &SequenceOutput) -> Option<Tensor> {
    let z = out.latent_sample.as_ref()?;
    let size = z.size();
    let rows = size[0] * size[1];
    Some(match &out.world_model_out {
        Some(o1) => Tensor::cat(&[z.reshape([rows, -1]), o1.reshape([rows, -1])], 1),
        None => z.reshape([rows, -1]),
    })
}

/// HyperX's hyper-state of the next step: next observation ‖ belief.
fn hyper_state(out: &SequenceOutput, next_obs: &Tensor) -> Option<Tensor> {
    let mu = out.latent_mean.as_ref()?;
    let lv = out.latent_logvar.as_ref()?;
    let size = mu.size();
    let rows = size[0] * size[1];
    Some(Tensor::cat(
        &[
            next_obs.reshape([rows, OBS_DIM]),
            mu.reshape([rows, -1]).detach(),
            lv.reshape([rows, -1]).detach(),
        ],
        1,
    ))
}

/// `[T, B]` int64 episode index of every step within its task (0 on
/// padding).
fn episode_index(batch: &TaskBatch, device: Device) -> Tensor {
    let ids: Vec<Vec<f32>> = batch
        .host_episode
        .iter()
        .map(|v| v.iter().map(|&e| e as f32).collect())
        .collect();
    per_task_to_tensor(&ids, &batch.layout, device).to_kind(Kind::Int64)
}

/// `[T, B]` int64 ids of every step's episode, distinct for every (task,
/// episode) of the batch, so tasks packed in one lane never share one.
fn episode_ids(batch: &TaskBatch, device: Device) -> Tensor {
    let mut base = 0u32;
    let ids: Vec<Vec<f32>> = batch
        .host_episode
        .iter()
        .map(|v| {
            let first = base;
            base += v.last().map_or(0, |&e| e + 1);
            v.iter().map(|&e| (first + e) as f32).collect()
        })
        .collect();
    per_task_to_tensor(&ids, &batch.layout, device).to_kind(Kind::Int64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::losses::regularizers::retrieval_loss;
    use crate::optim::module_of;
    use common::model::action_log_probs;
    use common::sampler::{Sampler, SeedStream};
    use minigrid::lookup;

    fn tiny(variant: &str, env: &str) -> TrainConfig {
        let text = format!(
            "[run]\nenv_id = {env:?}\ntotal_frames = 10000\n[sampler]\nnum_envs = 3\ntasks_per_update = 3\n\
             [ppo]\nminibatches = 1\nepochs = 1\n[elbo]\nelbo_times = 4\ndecode_times = 4\nbuffer_tasks_per_minibatch = 1\n\
             [value_prediction]\ntimes = 4\ndecode_times = 4\n[eval]\ntasks = 2\n"
        );
        TrainConfig::resolve(variant, Some(&text)).expect("config")
    }

    fn collect(learner: &Learner, n: usize) -> Vec<TaskTrajectory> {
        collect_episodes(learner, n, learner.cfg.run.episodes_per_task)
    }

    #[test]
    fn recomputed_log_probs_equal_the_behaviour_ones_with_unchanged_weights() {
        // Short episodes (DoorKey truncates at 250, random play ends some
        // early) so tasks differ in length and cross episode boundaries.
        for variant in ["bimrl", "rl2"] {
            let learner = Learner::new(tiny(variant, "MiniGrid-MultiRoom-N2-S4-v0"), Device::Cpu)
                .expect("learner");
            let tasks = collect(&learner, 3);
            let refs: Vec<&TaskTrajectory> = tasks.iter().collect();
            let batch = TaskBatch::new(&refs, learner.agent.config().encoder.latent, Device::Cpu);
            // With the graph (the learner's recompute path, two-pass memory).
            let out = learner.forward(&batch.inputs, batch.b);
            let logp = action_log_probs(&out.logits, &batch.actions);
            let ratio: Tensor =
                (logp - &batch.behaviour_log_probs).exp() * &batch.valid + (1.0 - &batch.valid);
            let worst = (ratio - 1.0).abs().max().double_value(&[]);
            assert!(worst < 1e-5, "{variant}: ratio off by {worst}");
            let values = (&out.values - &batch.behaviour_values).abs() * &batch.valid;
            assert!(
                values.max().double_value(&[]) < 1e-5,
                "{variant}: values differ"
            );
        }
    }

    #[test]
    fn every_variant_runs_an_update_with_finite_losses() {
        for variant in common::model::PRESETS {
            let mut learner =
                Learner::new(tiny(variant, "MiniGrid-Empty-5x5-v0"), Device::Cpu).expect("learner");
            for _ in 0..2 {
                let tasks = collect(&learner, 3);
                let stats = learner.update(&tasks);
                assert!(stats.contains_key("losses/policy"), "{variant}: {stats:?}");
                for (k, v) in &stats {
                    assert!(v.is_finite(), "{variant}: {k} = {v}");
                }
            }
            assert_eq!(learner.version(), 2);
        }
    }

    #[test]
    fn retrieval_loss_falls_when_trained_alone_on_a_fixed_batch() {
        let learner =
            Learner::new(tiny("bimrl", "MiniGrid-Empty-5x5-v0"), Device::Cpu).expect("learner");
        let tasks = collect(&learner, 2);
        let refs: Vec<&TaskTrajectory> = tasks.iter().collect();
        let batch = TaskBatch::new(&refs, learner.agent.config().encoder.latent, Device::Cpu);
        let mem = learner.agent.model.memory.as_ref().expect("memory");
        let params: Vec<(String, Tensor, usize)> = learner
            .agent
            .vs
            .variables()
            .into_iter()
            .filter(|(n, t)| n.starts_with("memory.episodic") && t.requires_grad())
            .map(|(n, t)| (n, t, 0))
            .collect();
        let mut opt = Adam::new(params, 0.9, 0.999, 1e-8);
        opt.set_lr(0, 3e-3);
        let times = Tensor::from_slice(&[1i64, 5, 9, 13, 2, 6, 10, 14]).reshape([2, 4]);
        let queries = times.ones_like().to_kind(Kind::Float);
        let episode = episode_ids(&batch, Device::Cpu);
        let mut losses = Vec::new();
        for _ in 0..60 {
            let out = learner.forward(&batch.inputs, batch.b);
            let events = out.memory_events.as_ref().expect("events");
            let loss = retrieval_loss(mem, events, &episode, &batch.valid, &times, &queries);
            losses.push(loss.double_value(&[]));
            opt.zero_grad();
            loss.backward();
            opt.step();
        }
        assert!(
            losses[59] < losses[0] * 0.5,
            "retrieval loss {} → {}",
            losses[0],
            losses[59]
        );
    }

    /// `n` tasks of `episodes` episodes acted by the current weights (seeds
    /// move on with every update).
    fn collect_episodes(learner: &Learner, n: usize, episodes: usize) -> Vec<TaskTrajectory> {
        let spec = lookup(&learner.cfg.run.env_id).expect("env");
        let mut sampler = Sampler::new(
            &learner.agent.model,
            spec,
            episodes,
            n,
            SeedStream::training(learner.updates * n as u64, 1),
            Device::Cpu,
        );
        let mut tasks = Vec::new();
        sampler
            .run_round(&learner.agent.model, learner.version(), n, |t| {
                tasks.push(t)
            })
            .expect("round");
        tasks
    }

    /// Tasks of 4, 3, 2 and 1 episodes on MultiRoom-N4-S5, where the
    /// untrained agent times out every episode (80 steps): lengths 320, 240,
    /// 160 and 80, so packing them is the same on every run (320 | 240 + 80
    /// | 160 + 160 ...).
    fn uneven_timeouts(learner: &Learner) -> Vec<TaskTrajectory> {
        let mut tasks = Vec::new();
        for episodes in [4, 3, 2, 1, 2, 1] {
            tasks.extend(collect_episodes(learner, 1, episodes));
        }
        tasks
    }

    fn n4s5(variant: &str) -> TrainConfig {
        let text = "[run]\nenv_id = \"MiniGrid-MultiRoom-N4-S5-v1\"\nseed = 5\n\
                    [sampler]\nnum_envs = 6\ntasks_per_update = 6\n\
                    [ppo]\nminibatches = 2\nepochs = 2\n\
                    [elbo]\nelbo_times = 4\ndecode_times = 4\nbuffer_tasks_per_minibatch = 0\n\
                    [value_prediction]\ntimes = 4\ndecode_times = 4\n[eval]\ntasks = 2\n";
        TrainConfig::resolve(variant, Some(text)).expect("config")
    }

    /// A task packed behind another in its lane recomputes exactly what its
    /// actor computed (every recurrent state and both memories reset at its
    /// start), as one task per lane does.
    #[test]
    fn packed_tasks_recompute_their_acted_log_probs_and_values() {
        let check = |learner: &Learner, tasks: &[TaskTrajectory], what: &str| {
            let refs: Vec<&TaskTrajectory> = tasks.iter().collect();
            let batch = learner.batch(&refs);
            let out = learner.forward(&batch.inputs, batch.b);
            let logp = action_log_probs(&out.logits, &batch.actions);
            let ratio: Tensor =
                (logp - &batch.behaviour_log_probs).exp() * &batch.valid + (1.0 - &batch.valid);
            let worst = (ratio - 1.0).abs().max().double_value(&[]);
            assert!(worst < 1e-5, "{what}: ratio off by {worst}");
            let values = (&out.values - &batch.behaviour_values).abs() * &batch.valid;
            let worst = values.max().double_value(&[]);
            assert!(worst < 1e-5, "{what}: values off by {worst}");
            batch.layout
        };
        for variant in ["bimrl", "varibad", "rl2"] {
            let learner = Learner::new(n4s5(variant), Device::Cpu).expect("learner");
            let layout = check(&learner, &uneven_timeouts(&learner), variant);
            assert!(
                layout.lanes < layout.tasks() && layout.fill() > 0.7,
                "{variant}: {layout:?}"
            );
            // Short, uneven episodes too (random play ends some early).
            let learner =
                Learner::new(tiny(variant, "MiniGrid-Empty-5x5-v0"), Device::Cpu).expect("learner");
            check(&learner, &collect_episodes(&learner, 6, 4), variant);
        }
    }

    /// A second learner with `learner`'s weights (agent, heads, RND).
    fn twin(learner: &Learner, cfg: TrainConfig) -> Learner {
        let mut twin = Learner::new(cfg, Device::Cpu).expect("learner");
        twin.updates = learner.updates;
        tch::no_grad(|| {
            twin.agent.vs.copy(&learner.agent.vs).expect("same agent");
            twin.decoders_vs
                .copy(&learner.decoders_vs)
                .expect("same heads");
            if let (Some(a), Some(b)) = (&mut twin.rnd, &learner.rnd) {
                a.predictor_vs.copy(&b.predictor_vs).expect("same rnd");
                a.target_vs.copy(&b.target_vs).expect("same rnd");
            }
        });
        twin
    }

    /// One update of `a` and of `b` (same weights) on `tasks` changes every
    /// weight of the agent and the heads alike and reports the same losses,
    /// within `tol` relative (of each tensor's change, with a floor of `tol`
    /// of the largest change). Returns both updates' statistics.
    fn assert_same_update(
        what: &str,
        a: &mut Learner,
        b: &mut Learner,
        tasks: &[TaskTrajectory],
        tol: f64,
    ) -> (UpdateStats, UpdateStats) {
        let vars = |l: &Learner| -> BTreeMap<String, Tensor> {
            let mut all: BTreeMap<String, Tensor> = l.agent.vs.variables().into_iter().collect();
            all.extend(
                l.decoders_vs
                    .variables()
                    .into_iter()
                    .map(|(n, t)| (format!("heads.{n}"), t)),
            );
            all
        };
        let before: BTreeMap<String, Tensor> = vars(a)
            .into_iter()
            .map(|(n, t)| (n, t.detach().copy()))
            .collect();
        let (sa, sb) = (a.update(tasks), b.update(tasks));
        for key in [
            "losses/total",
            "losses/policy",
            "losses/value",
            "losses/entropy",
            "losses/elbo_state",
            "losses/elbo_kl",
            "losses/elbo_action",
            "losses/value_prediction",
            "losses/memory_retrieval",
            "reward/bonus_mean",
            "belief/kl_ep4",
            "clipfrac_lag/0",
            "memory/hebb_w_max_abs",
            "memory/hebb_w_norm",
            "memory/hebb_attention",
        ] {
            let (x, y) = (sa.get(key), sb.get(key));
            assert_eq!(x.is_some(), y.is_some(), "{what}: {key}");
            if let (Some(x), Some(y)) = (x, y) {
                assert!(
                    (x - y).abs() <= tol * y.abs().max(1e-3),
                    "{what}: {key} {x} vs {y}"
                );
            }
        }
        let after_b = vars(b);
        let changes: Vec<(String, f64, f64)> = vars(a)
            .into_iter()
            .map(|(name, t)| {
                let d_a = &t - &before[&name];
                let d_b = &after_b[&name] - &before[&name];
                let diff = (&d_a - &d_b).norm().double_value(&[]);
                (name, diff, d_b.norm().double_value(&[]))
            })
            .collect();
        let largest = changes.iter().map(|c| c.2).fold(0.0, f64::max);
        assert!(largest > 0.0, "{what}: nothing moved");
        for (name, diff, norm) in &changes {
            assert!(
                *diff <= tol * norm + tol * largest,
                "{what}: {name} changed by {diff} more (of {norm})"
            );
        }
        (sa, sb)
    }

    /// One update on tasks packed into lanes changes every weight as the
    /// same update with one task per lane does, and reports the same losses:
    /// packing only moves cells (float sums in another order).
    #[test]
    fn a_packed_update_equals_the_update_with_a_lane_per_task() {
        for variant in ["bimrl", "varibad-bebold"] {
            let mut packed = Learner::new(n4s5(variant), Device::Cpu).expect("learner");
            let mut padded = twin(&packed, n4s5(variant));
            padded.pack_tasks = false;
            let tasks = uneven_timeouts(&packed);
            let (a, b) = assert_same_update(variant, &mut packed, &mut padded, &tasks, 1e-4);
            assert!(a["batch/fill"] > 0.7 && b["batch/fill"] < 0.65, "{a:?}");
        }
    }

    /// One update whose passes are split by lanes over two threads
    /// (`run.update_threads = 2`: `update::lanes`) changes every weight as
    /// the serial update does and reports the same losses and memory
    /// diagnostics: the split moves float sums only. Its first minibatch
    /// meets weights without a `.grad`, the later ones add to one.
    #[test]
    fn an_update_split_over_two_threads_equals_the_serial_update() {
        for variant in ["bimrl", "varibad-bebold", "rl2"] {
            let mut serial = Learner::new(n4s5(variant), Device::Cpu).expect("learner");
            let mut cfg = n4s5(variant);
            cfg.run.update_threads = 2;
            let mut split = twin(&serial, cfg);
            let tasks = uneven_timeouts(&serial);
            let (a, _) = assert_same_update(variant, &mut split, &mut serial, &tasks, 1e-4);
            if variant == "bimrl" {
                assert!(a.contains_key("memory/hebb_w_norm"), "{a:?}");
            }
        }
    }

    /// The ELBO's reconstruction differentiated a few pairs at a time (here
    /// 7 of a minibatch's ~48, so the last chunk is short) gives the update
    /// that one chunk gives: chunks bound memory, not the loss.
    #[test]
    fn an_update_with_the_elbo_in_chunks_equals_the_update_in_one() {
        for variant in ["bimrl", "varibad"] {
            let mut whole = Learner::new(n4s5(variant), Device::Cpu).expect("learner");
            let mut cfg = n4s5(variant);
            cfg.elbo.chunk_pairs = 7;
            let mut chunked = twin(&whole, cfg);
            let tasks = uneven_timeouts(&whole);
            assert_same_update(variant, &mut chunked, &mut whole, &tasks, 1e-5);
        }
    }

    /// Decoupled PPO: tasks acted by the current weights train as plain
    /// PPO, bit for bit; tasks acted versions ago are clipped against the
    /// current weights (their first pass has ratio 1, nothing clipped) and
    /// weighted by min(π_current / π_behaviour, ρ̄).
    #[test]
    fn decoupled_ppo_is_plain_ppo_on_fresh_tasks_and_reanchors_stale_ones() {
        let env = "MiniGrid-MultiRoom-N2-S4-v0";
        // A fast policy learning rate, so three updates move the policy
        // past the clip (the twins below train at the default rate).
        let mut warm_up = tiny("bimrl", env);
        warm_up.optim.lr_policy = 0.02;
        let mut learner = Learner::new(warm_up, Device::Cpu).expect("learner");
        assert!(learner.cfg.ppo.decoupled, "the default config decouples");
        let stale = collect(&learner, 3);
        for _ in 0..3 {
            let fresh = collect(&learner, 3);
            learner.update(&fresh);
        }
        let mut plain_cfg = tiny("bimrl", env);
        plain_cfg.ppo.decoupled = false;

        // The proximal policy of stale tasks is the current weights' pass.
        let refs: Vec<&TaskTrajectory> = stale.iter().collect();
        let batch = learner.batch(&refs);
        let out0 = tch::no_grad(|| learner.forward(&batch.inputs, batch.b));
        let mut stats = UpdateStats::new();
        let (prox, w) = learner.proximal_policy(&stale, &batch, &out0, &mut stats);
        let recomputed = tensor_to_per_task(
            &action_log_probs(
                &learner.forward(&batch.inputs, batch.b).logits,
                &batch.actions,
            ),
            &batch.layout,
        );
        let cap = learner.cfg.ppo.behaviour_weight_cap as f32;
        let (mut moved, mut below) = (0, 0);
        for (i, t) in stale.iter().enumerate() {
            for s in 0..t.len() {
                let (p, b) = (prox[i][s], t.behaviour_log_probs[s]);
                assert!((recomputed[i][s] - p).abs() < 1e-5, "task {i} step {s}");
                moved += usize::from((p - b).abs() > 1e-3);
                let rho = (p - b).exp().min(cap);
                assert!(
                    (w[i][s] - rho).abs() <= 1e-6 * rho,
                    "weight {} vs {rho}",
                    w[i][s]
                );
                below += usize::from(w[i][s] < cap - 1e-3);
            }
        }
        assert!(
            moved > 0 && below > 0,
            "moved {moved}, below the cap {below}"
        );
        assert!(stats["ppo/behaviour_weight_mean"] > 0.0);
        let plain = twin(&learner, plain_cfg.clone());
        let (prox, w) = plain.proximal_policy(&stale, &batch, &out0, &mut stats);
        for (i, t) in stale.iter().enumerate() {
            assert_eq!(prox[i], t.behaviour_log_probs);
            assert!(w[i].iter().all(|&x| x == 1.0));
        }

        // One update on the stale tasks (1 epoch, 1 minibatch): decoupled,
        // nothing is clipped; plain PPO clips against the old policy.
        let mut decoupled = twin(&learner, tiny("bimrl", env));
        let mut plain = twin(&learner, plain_cfg.clone());
        let (d, p) = (decoupled.update(&stale), plain.update(&stale));
        assert_eq!(d["clipfrac_lag/3"], 0.0, "{d:?}");
        assert!(p["clipfrac_lag/3"] > 0.0, "{p:?}");

        // Fresh tasks: the same update as plain PPO, to the bit.
        let fresh = collect(&learner, 3);
        let mut decoupled = twin(&learner, tiny("bimrl", env));
        let mut plain = twin(&learner, plain_cfg);
        let (a, b) = assert_same_update("fresh", &mut decoupled, &mut plain, &fresh, 0.0);
        assert_eq!(a["losses/policy"], b["losses/policy"]);
    }

    #[test]
    fn learning_rates_anneal_by_frames_not_by_updates() {
        // Tasks of 2 episodes against an H+ of 4: half as long as the
        // horizon, as when agents succeed early. Counting updates would
        // have reached lr 0 by half the budget.
        let mut learner =
            Learner::new(tiny("rl2", "MiniGrid-MultiRoom-N2-S4-v0"), Device::Cpu).expect("learner");
        let total = learner.cfg.run.total_frames;
        let lr0 = learner.cfg.optim.lr_policy;
        let mut per_update = 0;
        while learner.frames < total / 2 {
            let tasks = collect_episodes(&learner, 3, 2);
            per_update = tasks.iter().map(|t| t.len() as u64).sum::<u64>();
            assert!(per_update as usize <= 3 * learner.cfg.horizon() / 2);
            learner.update(&tasks);
        }
        let lr = learner.opt.lr(GROUP_POLICY);
        let want = lr0 * (1.0 - learner.frames as f64 / total as f64);
        assert!((lr - want).abs() < 1e-12, "lr {lr} vs {want}");
        let slack = per_update as f64 / total as f64;
        assert!(
            (lr / lr0 - 0.5).abs() <= slack + 1e-9,
            "lr {lr} at {} of {total} frames",
            learner.frames
        );
        assert!((learner.opt.lr(GROUP_MODEL) / learner.cfg.optim.lr_model - lr / lr0).abs() < 1e-9);
    }

    fn trainable(l: &Learner) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = l
            .agent
            .vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .map(|(n, t)| (n, t.detach().copy()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// A tiny BIMRL learner after one update whose gradients `poison`
    /// turned NaN, with its trainable weights from before the update.
    fn poisoned_update(poison: GradPoison) -> (Learner, Vec<(String, Tensor)>, UpdateStats) {
        let mut learner =
            Learner::new(tiny("bimrl", "MiniGrid-Empty-5x5-v0"), Device::Cpu).expect("learner");
        let tasks = collect(&learner, 3);
        let before = trainable(&learner);
        learner.poison_next_grad = poison;
        let stats = learner.update(&tasks);
        (learner, before, stats)
    }

    #[test]
    fn nan_gradients_everywhere_skip_the_step_and_count_and_leave_the_weights_alone() {
        let (mut learner, before, stats) = poisoned_update(GradPoison::Every);
        assert_eq!(learner.skipped.get("gradient").copied(), Some(1));
        assert_eq!(learner.skipped_total(), 1);
        assert_eq!(stats.get("guard/skipped_total").copied(), Some(1.0));
        for ((name, a), (_, b)) in before.iter().zip(trainable(&learner)) {
            assert!(a.equal(&b), "{name} changed by a skipped step");
        }
        assert!(learner.health().is_ok(), "one skip is below the limit");
        // A clean update steps again and resets the run of skips.
        learner.update(&collect(&learner, 3));
        assert_eq!(learner.skipped_in_row, 0);
        assert_eq!(learner.skipped_total(), 1);
        // Limit reached: the learner refuses to go on, naming the cause.
        learner.skipped_in_row = learner.cfg.guard.max_consecutive_skips;
        let err = learner.health().unwrap_err().to_string();
        assert!(
            err.contains("non-finite") && err.contains("max_consecutive_skips"),
            "{err}"
        );
    }

    #[test]
    fn a_nan_gradient_in_one_module_skips_that_module_and_the_others_step() {
        let (mut learner, before, _) = poisoned_update(GradPoison::OneModule);
        let module = learner.poisoned.clone().expect("a module was poisoned");
        assert_eq!(learner.skipped.get("module gradient").copied(), Some(1));
        assert_eq!(learner.skipped.get("gradient"), None);
        assert_eq!(learner.skipped_in_row, 0, "the step was taken");
        let (mut kept, mut moved) = (0, 0);
        for ((name, a), (_, b)) in before.iter().zip(trainable(&learner)) {
            assert!(
                b.isfinite().all().int64_value(&[]) == 1,
                "{name} is not finite"
            );
            if module_of(name) == module {
                assert!(a.equal(&b), "{name} of the skipped module changed");
                kept += 1;
            } else if !a.equal(&b) {
                moved += 1;
            }
        }
        assert!(kept > 0 && moved > 0, "kept {kept}, moved {moved}");
        // The skipped module steps again on the next clean update.
        let mid = trainable(&learner);
        learner.update(&collect(&learner, 3));
        let changed = mid
            .iter()
            .zip(trainable(&learner))
            .any(|((name, a), (_, b))| module_of(name) == module && !a.equal(&b));
        assert!(changed, "{module} stayed frozen");
    }

    #[test]
    fn varibad_divides_policy_rewards_by_the_return_deviation() {
        let mut learner =
            Learner::new(tiny("varibad", "MiniGrid-Empty-5x5-v0"), Device::Cpu).expect("learner");
        assert!(learner.cfg.reward.normalize_for_policy);
        let gamma = learner.cfg.ppo.gamma;
        let rewards = vec![vec![0.0f32, 0.0, 0.9, 0.0], vec![0.5, 0.0, 0.0]];
        let mut returns = Vec::new();
        for task in &rewards {
            let mut ret = 0.0;
            for &r in task {
                ret = ret * gamma + f64::from(r);
                returns.push(ret);
            }
        }
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / returns.len() as f64;
        let got = learner.normalize_policy_rewards(rewards.clone());
        for (g, r) in got.iter().flatten().zip(rewards.iter().flatten()) {
            let want = (f64::from(*r) / var.sqrt()).clamp(-10.0, 10.0);
            assert!(
                (f64::from(*g) - want).abs() < 1e-3 * want.abs().max(1.0),
                "{g} vs {want}"
            );
        }
    }

    #[test]
    fn hyperx_bonus_includes_the_reward_decoder_error() {
        let bonus_with = |reward_coef: f64| {
            let text = "[reward]\nhyperx_rnd_weight = 0.0\nhyperx_vae_state_coef = 0.0\n";
            let mut cfg = TrainConfig::resolve(
                "hyperx",
                Some(&format!(
                    "{text}hyperx_vae_reward_coef = {reward_coef:?}\n[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\"\n\
                     [sampler]\nnum_envs = 2\ntasks_per_update = 2\n[ppo]\nminibatches = 1\nepochs = 1\n"
                )),
            )
            .expect("config");
            cfg.run.total_frames = 1_000_000;
            let mut learner = Learner::new(cfg, Device::Cpu).expect("learner");
            let tasks = collect(&learner, 2);
            learner.update(&tasks)["reward/bonus_mean"]
        };
        assert_eq!(bonus_with(0.0), 0.0);
        assert!(
            bonus_with(1.0) > 0.0,
            "the reward error must add to the bonus"
        );
    }

    #[test]
    fn losses_stay_bounded_over_many_updates() {
        // The retrieval loss is scale-free and the value-prediction targets
        // normalised: neither can swamp the total as returns and controller
        // outputs grow.
        let mut learner = Learner::new(tiny("bimrl", "MiniGrid-MultiRoom-N2-S4-v0"), Device::Cpu)
            .expect("learner");
        for u in 0..30 {
            let tasks = collect(&learner, 3);
            let stats = learner.update(&tasks);
            for (k, v) in &stats {
                assert!(v.is_finite(), "update {u}: {k} = {v}");
            }
            let retrieval = stats["losses/memory_retrieval"];
            assert!(retrieval < 5.0, "update {u}: retrieval loss {retrieval}");
            let vp = stats["losses/value_prediction"];
            assert!(vp < 50.0, "update {u}: value-prediction loss {vp}");
            let shares: f64 = stats
                .iter()
                .filter(|(k, _)| k.starts_with("share/"))
                .map(|(_, v)| v)
                .sum();
            assert!(
                (shares - 1.0).abs() < 1e-6,
                "update {u}: shares sum to {shares}"
            );
            // The diagnostics the paper's claims need are measured every update.
            for key in [
                "reward/bonus_mean",
                "reward/bonus_share",
                "memory/hebb_w_max_abs",
                "memory/hebb_w_norm",
                "memory/hebb_attention",
                "belief/kl_ep1",
                "belief/kl_ep4",
                "lag/mean",
                "clipfrac_lag/0",
                "optim/lr_policy",
                "optim/lr_model",
                "optim/lr_hebb",
                "memory/hebb_meta_a_norm",
                "memory/hebb_meta_b_norm",
                "guard/skipped_total",
            ] {
                assert!(stats.contains_key(key), "update {u}: no {key}");
            }
            let a = stats["memory/hebb_meta_a_norm"];
            assert!(a.is_finite() && a > 0.0, "update {u}: |A| {a}");
            let w = stats["memory/hebb_w_max_abs"];
            assert!(w <= 1.0, "update {u}: |W| {w}");
            let att = stats["memory/hebb_attention"];
            assert!((0.0..=1.0).contains(&att), "update {u}: attention {att}");
        }
        assert_eq!(learner.skipped_total(), 0);
    }

    #[test]
    fn value_prediction_targets_are_normalised() {
        // Dense rewards in [0, 100) at every step, so every sampled target is
        // large whichever times the loss draws (a reward only at the task's
        // end left the raw loss to the luck of those draws). The tasks are
        // collected once and shared: collection draws from libtorch's global
        // generator, which other tests move. Raw targets make the loss grow
        // with the returns; standardised ones keep it near one per horizon (3).
        let cfg = tiny("bimrl", "MiniGrid-MultiRoom-N2-S4-v0");
        let base = Learner::new(cfg.clone(), Device::Cpu).expect("learner");
        let mut tasks = collect(&base, 3);
        let mut draws = SplitMix64::for_seed(11);
        for t in &mut tasks {
            for r in &mut t.rewards {
                *r = 100.0 * draws.next_f64() as f32;
            }
        }
        let loss = |normalize: bool| {
            let mut cfg = cfg.clone();
            cfg.value_prediction.normalize_targets = normalize;
            let mut learner = Learner::new(cfg, Device::Cpu).expect("learner");
            learner.update(&tasks)["losses/value_prediction"]
        };
        let (raw, normalised) = (loss(false), loss(true));
        assert!(normalised < 5.0, "normalised targets: loss {normalised}");
        assert!(
            raw > 100.0 * normalised,
            "raw {raw} vs normalised {normalised}"
        );
    }
}
