//! `TrainConfig`: every training hyperparameter, documented with its meaning
//! and units. Defaults come from the checked-in `configs/bimrl.toml` (compiled
//! in), presets per variant override a few fields, a user TOML overrides any
//! field, and `validate()` checks everything once. The resolved config is
//! saved with each run and in every checkpoint.

use common::model::{ExplorationBonus, ModelConfig};
use serde::{Deserialize, Serialize};

/// The checked-in defaults.
pub const DEFAULT_TOML: &str = include_str!("../../configs/bimrl.toml");

/// Run-level settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// MiniGrid env id of the tasks.
    pub env_id: String,
    /// Model preset (`bimrl`, `rl2`, …; see `common::model::PRESETS`).
    pub variant: String,
    /// Seed of weight initialisation, sampling and subsampling.
    pub seed: i64,
    /// Training budget in env frames (steps).
    pub total_frames: u64,
    /// Episodes per task (the same layout each episode).
    pub episodes_per_task: usize,
    /// libtorch intra-op threads of this process.
    pub threads: i32,
    /// Threads an update's model passes split the batch's lanes over (1:
    /// no split). Each thread runs the recurrent loop, forward and backward,
    /// over its share of the lanes; the update equals the serial one up to
    /// the order of float sums. Absent in configs written before it existed
    /// (1).
    #[serde(default = "one_thread")]
    pub update_threads: usize,
}

fn one_thread() -> usize {
    1
}

/// Data collection and batching.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    /// Env slots stepped in one batched forward (in-process trainer).
    pub num_envs: usize,
    /// Complete tasks per PPO update (with `update_budget = "frames"`: the
    /// update's size in tasks of the full horizon H+).
    pub tasks_per_update: usize,
    /// What fixes an update's size (absent in configs written before it
    /// existed: those runs counted tasks).
    #[serde(default)]
    pub update_budget: UpdateBudget,
    /// k of the k-th nearest memory key in the newness measure α.
    pub newness_k: i64,
}

/// What fixes the size of an update.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpdateBudget {
    /// Exactly `tasks_per_update` complete tasks. As an agent learns its
    /// tasks get shorter, so its updates hold fewer frames and a frame
    /// budget takes more (op-bound: about as costly) updates. The value a
    /// config written before the field existed reads as (those runs
    /// counted tasks); `configs/bimrl.toml` sets `frames`.
    #[default]
    Tasks,
    /// Complete tasks of about `tasks_per_update` × H+ frames in all (the
    /// in-process round's start rule: `common::sampler::RoundBudget`;
    /// distributed: tasks as they arrive until they hold that many), never
    /// fewer than `tasks_per_update`. The authors' rollouts are a fixed
    /// number of frames (16 processes × H+); when every task runs to its
    /// horizon this is exactly `tasks_per_update` tasks.
    Frames,
}

/// PPO over whole tasks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Ratio clip ε.
    pub clip: f64,
    /// Value clip (around the behaviour value).
    pub value_clip: f64,
    /// Value-loss coefficient.
    pub value_coef: f64,
    /// Entropy-bonus coefficient.
    pub entropy_coef: f64,
    /// Passes over each batch.
    pub epochs: usize,
    /// Minibatches of whole tasks per epoch.
    pub minibatches: usize,
    /// Gradient-norm clip (L2 norm over all parameters of an optimiser).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch.
    pub normalize_advantages: bool,
    /// Truncated BPTT length in steps (0 = full BPTT over the whole task).
    pub tbptt: usize,
    /// Decoupled PPO for tasks acted by older weights (a distributed
    /// learner's policy lag): their ratio is clipped against the current
    /// weights' policy, and their advantage weighted by π_current /
    /// π_behaviour, truncated at `behaviour_weight_cap`. Tasks acted by the
    /// current weights train exactly as with plain PPO. Absent in configs
    /// written before it existed, which trained against the behaviour
    /// policy: they get `false`.
    #[serde(default)]
    pub decoupled: bool,
    /// Truncation ρ̄ of the behaviour importance weight (IMPALA's 1.0).
    #[serde(default = "default_behaviour_weight_cap")]
    pub behaviour_weight_cap: f64,
}

fn default_behaviour_weight_cap() -> f64 {
    1.0
}

/// Optimisers and schedules.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Adam learning rate of the actor-critic.
    pub lr_policy: f64,
    /// Adam learning rate of encoder, BRIM levels, memory and decoders.
    pub lr_model: f64,
    /// Adam learning rate of the Hebbian meta-parameters A, B.
    pub lr_hebb: f64,
    /// Adam ε (libtorch's default is 1e-8; spelled out).
    pub adam_eps: f64,
    /// Adam β₁.
    pub adam_beta1: f64,
    /// Adam β₂.
    pub adam_beta2: f64,
    /// Anneal policy and model learning rates linearly to 0 over the frame
    /// budget (by frames consumed, never by updates).
    pub anneal_lr: bool,
    /// StepLR period of the Hebbian learning rate, in updates.
    pub hebb_lr_step: usize,
    /// StepLR factor.
    pub hebb_lr_gamma: f64,
}

/// The ELBO of the task-inference VAE.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ElboConfig {
    /// Weight of the ELBO in the joint loss.
    pub coef: f64,
    /// Weight of the KL term.
    pub kl_weight: f64,
    /// KL to N(0, I) instead of to the previous posterior.
    pub kl_to_prior: bool,
    /// Latent (ELBO) times sampled per task.
    pub elbo_times: usize,
    /// Decode times per latent time, drawn from the whole task (H+).
    pub decode_times: usize,
    /// Weight of horizon i+1 relative to horizon i (n-step predictions).
    pub horizon_discount: f64,
    /// Weights of the state, reward and action terms.
    pub state_coef: f64,
    /// Reward (success) term weight.
    pub reward_coef: f64,
    /// Action (inverse dynamics) term weight.
    pub action_coef: f64,
    /// Complete tasks kept for VAE batches.
    pub buffer_tasks: usize,
    /// Buffer tasks added to each minibatch's ELBO (0 = the minibatch only).
    pub buffer_tasks_per_minibatch: usize,
    /// Decode pairs differentiated at a time (a memory bound: the loss and
    /// its gradients do not depend on it beyond float rounding). Absent in
    /// configs written before it existed, which get the default.
    #[serde(default = "default_chunk_pairs")]
    pub chunk_pairs: usize,
}

/// 8,192 pairs: the decoders' activations of a chunk stay near 100 MB,
/// while a minibatch of ~40 tasks (23k pairs) takes three chunks.
fn default_chunk_pairs() -> usize {
    8192
}

/// Level-2 n-step value prediction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ValueTarget {
    /// k-step TD return with the current critic (the paper).
    KStepTd,
    /// GAE-λ returns (the authors' code).
    Gae,
}

/// The value-prediction loss.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValuePredictionConfig {
    /// Weight in the joint loss.
    pub coef: f64,
    /// k of the k-step TD target.
    pub k: usize,
    /// Target kind.
    pub target: ValueTarget,
    /// Regress on targets z-scored with each update's own mean and
    /// deviation instead of raw returns: the targets are returns of ×c_ext
    /// rewards and grow with success, which let this loss swamp every other
    /// term (and cumulative running statistics lag behind that drift).
    pub normalize_targets: bool,
    /// Source times sampled per task.
    pub times: usize,
    /// Prediction times per source time.
    pub decode_times: usize,
}

/// Rewards the policy is trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// Extrinsic reward multiplier c_ext.
    pub extrinsic_scale: f64,
    /// β of the memory-curiosity bonus β·α·(λ_s e_s + λ_a e_a + λ_r e_r).
    pub curiosity_beta: f64,
    /// λ_s (state prediction error).
    pub lambda_state: f64,
    /// λ_a (action prediction error).
    pub lambda_action: f64,
    /// λ_r (reward prediction error).
    pub lambda_reward: f64,
    /// BeBold bonus scale.
    pub bebold_scale: f64,
    /// HyperX: initial weight of the hyper-state RND bonus.
    pub hyperx_rnd_weight: f64,
    /// HyperX: initial weight of the VAE reconstruction-error bonus
    /// (`weight_exploration_bonus_vae_error`, 1.0 in HyperX's rooms and
    /// treasure-hunt configs).
    pub hyperx_vae_weight: f64,
    /// HyperX: weight of the reward-decoder error inside the VAE bonus
    /// (`rew_loss_coeff`, 1.0 in HyperX's rooms config).
    pub hyperx_vae_reward_coef: f64,
    /// HyperX: weight of the state-decoder error inside the VAE bonus
    /// (`state_loss_coeff`, 1.0 in HyperX's treasure-hunt config, the one
    /// that decodes states).
    pub hyperx_vae_state_coef: f64,
    /// Divide the policy's rewards by the running standard deviation of the
    /// discounted task return and clip to ±10 (VariBAD's
    /// `norm_rew_for_policy`, its `VecNormalize`); the encoder and the
    /// decoders keep the raw extrinsic reward.
    pub normalize_for_policy: bool,
    /// HyperX: fraction of the budget over which both weights anneal to 0.
    pub hyperx_anneal_fraction: f64,
}

/// Memory losses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryLossConfig {
    /// Memory-retrieval loss coefficient (0 = off).
    pub retrieval_coef: f64,
    /// Events read back per task.
    pub retrieval_events: usize,
    /// L2 penalty on the Hebbian meta-parameters: coef·(‖A‖ + ‖B‖).
    pub hebb_l2: f64,
}

/// What the learner does with non-finite losses or gradients.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GuardConfig {
    /// Optimiser steps skipped in a row (non-finite loss or gradient) after
    /// which the learner writes its last good checkpoint and stops.
    pub max_consecutive_skips: u64,
}

/// Evaluation on held-out seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Evaluate every this many updates (0 = never during training).
    pub every_updates: usize,
    /// Tasks per evaluation during training (each evaluated greedy and
    /// sampled).
    pub tasks: usize,
    /// Tasks of the final evaluation at the end of the budget (the same
    /// held-out tasks for every run).
    pub final_tasks: usize,
    /// Which evaluation the progress line and `metrics.csv`'s `eval_*`
    /// columns show: argmax actions (otherwise sampled); `eval.csv` and
    /// `final_eval.csv` always hold both.
    pub greedy: bool,
}

/// Everything.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Run.
    pub run: RunConfig,
    /// Sampler.
    pub sampler: SamplerConfig,
    /// PPO.
    pub ppo: PpoConfig,
    /// Optimisers.
    pub optim: OptimConfig,
    /// ELBO.
    pub elbo: ElboConfig,
    /// Level-2 value prediction.
    pub value_prediction: ValuePredictionConfig,
    /// Rewards.
    pub reward: RewardConfig,
    /// Memory losses.
    pub memory_loss: MemoryLossConfig,
    /// Non-finite guard.
    pub guard: GuardConfig,
    /// Evaluation.
    pub eval: EvalConfig,
}

/// A config that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TrainConfigError {
    /// Bad TOML.
    #[error("cannot parse training config: {0}")]
    Parse(String),
    /// A field out of range.
    #[error("invalid training config: {field} = {value}: {why}")]
    Invalid {
        /// Dotted field name.
        field: &'static str,
        /// Its value.
        value: String,
        /// What is allowed.
        why: &'static str,
    },
    /// The env id is unknown.
    #[error(transparent)]
    Env(#[from] minigrid::UnknownEnv),
    /// The model preset is bad.
    #[error(transparent)]
    Model(#[from] common::model::ConfigError),
}

fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => merge_tables(b, o),
        (b, o) => *b = o,
    }
}

/// Merges `over` into `base`: tables key by key, any other value replaced.
pub(crate) fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match base.get_mut(&k) {
            Some(existing) => merge(existing, v),
            None => {
                base.insert(k, v);
            }
        }
    }
}

impl TrainConfig {
    /// The checked-in defaults for `variant` (with its preset overrides).
    pub fn for_variant(variant: &str) -> Result<TrainConfig, TrainConfigError> {
        TrainConfig::resolve(variant, None)
    }

    /// Defaults, then the variant's preset, then `user_toml` on top.
    pub fn resolve(
        variant: &str,
        user_toml: Option<&str>,
    ) -> Result<TrainConfig, TrainConfigError> {
        let mut value: toml::Value =
            toml::from_str(DEFAULT_TOML).map_err(|e| TrainConfigError::Parse(e.to_string()))?;
        merge(&mut value, variant_overrides(variant)?);
        if let Some(text) = user_toml {
            merge(
                &mut value,
                toml::from_str(text).map_err(|e| TrainConfigError::Parse(e.to_string()))?,
            );
        }
        let cfg: TrainConfig = value
            .try_into()
            .map_err(|e: toml::de::Error| TrainConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// As TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("TrainConfig serialises")
    }

    /// The model config this run trains.
    pub fn model_config(&self) -> Result<ModelConfig, TrainConfigError> {
        let spec = minigrid::lookup(&self.run.env_id)?;
        Ok(ModelConfig::preset(
            &self.run.variant,
            i64::from(spec.max_steps),
        )?)
    }

    /// Checks every field once.
    pub fn validate(&self) -> Result<(), TrainConfigError> {
        fn bad(field: &'static str, value: impl ToString, why: &'static str) -> TrainConfigError {
            TrainConfigError::Invalid {
                field,
                value: value.to_string(),
                why,
            }
        }
        minigrid::lookup(&self.run.env_id)?;
        self.model_config()?;
        if self.run.episodes_per_task == 0 {
            return Err(bad("run.episodes_per_task", 0, "must be at least 1"));
        }
        if self.run.threads < 1 {
            return Err(bad("run.threads", self.run.threads, "must be at least 1"));
        }
        if self.run.update_threads == 0 {
            return Err(bad("run.update_threads", 0, "must be at least 1"));
        }
        if self.sampler.num_envs == 0 {
            return Err(bad("sampler.num_envs", 0, "must be at least 1"));
        }
        if self.sampler.tasks_per_update == 0 {
            return Err(bad("sampler.tasks_per_update", 0, "must be at least 1"));
        }
        if self.ppo.epochs == 0 {
            return Err(bad("ppo.epochs", 0, "must be at least 1"));
        }
        if self.ppo.minibatches == 0 || self.ppo.minibatches > self.sampler.tasks_per_update {
            return Err(bad(
                "ppo.minibatches",
                self.ppo.minibatches,
                "must be in 1..=sampler.tasks_per_update",
            ));
        }
        for (field, v) in [
            ("ppo.gamma", self.ppo.gamma),
            ("ppo.gae_lambda", self.ppo.gae_lambda),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(field, v, "must be in [0, 1]"));
            }
        }
        for (field, v) in [
            ("ppo.clip", self.ppo.clip),
            ("ppo.max_grad_norm", self.ppo.max_grad_norm),
            ("ppo.behaviour_weight_cap", self.ppo.behaviour_weight_cap),
            ("optim.lr_policy", self.optim.lr_policy),
            ("optim.lr_model", self.optim.lr_model),
            ("optim.lr_hebb", self.optim.lr_hebb),
            ("optim.adam_eps", self.optim.adam_eps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(field, v, "must be positive"));
            }
        }
        if self.elbo.chunk_pairs == 0 {
            return Err(bad("elbo.chunk_pairs", 0, "must be at least 1"));
        }
        if self.value_prediction.k == 0 {
            return Err(bad("value_prediction.k", 0, "must be at least 1"));
        }
        if self.optim.hebb_lr_step == 0 {
            return Err(bad("optim.hebb_lr_step", 0, "must be at least 1"));
        }
        if self.guard.max_consecutive_skips == 0 {
            return Err(bad("guard.max_consecutive_skips", 0, "must be at least 1"));
        }
        Ok(())
    }

    /// When an update's round (in-process) or collection (distributed)
    /// stops taking tasks.
    pub fn round_budget(&self) -> common::sampler::RoundBudget {
        use common::sampler::RoundBudget;
        match self.sampler.update_budget {
            UpdateBudget::Tasks => RoundBudget::Tasks(self.sampler.tasks_per_update),
            UpdateBudget::Frames => {
                RoundBudget::Frames(self.sampler.tasks_per_update * self.horizon())
            }
        }
    }

    /// An update's size in words, for progress output.
    pub fn update_size(&self) -> String {
        use common::sampler::RoundBudget;
        match self.round_budget() {
            RoundBudget::Tasks(n) => format!("{n} tasks"),
            RoundBudget::Frames(f) => format!(
                "tasks of about {f} frames ({} x H+ {})",
                self.sampler.tasks_per_update,
                self.horizon()
            ),
        }
    }

    /// Task horizon H+ of this run.
    pub fn horizon(&self) -> usize {
        let spec = minigrid::lookup(&self.run.env_id).expect("validated env id");
        self.run.episodes_per_task * spec.max_steps as usize
    }

    /// The exploration bonus of this run's model.
    pub fn exploration(&self) -> ExplorationBonus {
        self.model_config()
            .map_or(ExplorationBonus::None, |m| m.exploration)
    }
}

/// Per-variant changes to the defaults (the baselines' own hyperparameters,
/// bimrl-spec.md §7 and §9): one TOML file per variant under
/// `configs/variants/`, each citing its sources in the authors' code. What a
/// variant changes in the model (sizes, levels, memory, bonus) is its model
/// preset, in `common::model::config`.
const VARIANT_FILES: [(&str, &str); 9] = [
    ("bimrl", include_str!("../../configs/variants/bimrl.toml")),
    (
        "bimrl-no-value-pred",
        include_str!("../../configs/variants/bimrl-no-value-pred.toml"),
    ),
    (
        "bimrl-no-nstep",
        include_str!("../../configs/variants/bimrl-no-nstep.toml"),
    ),
    (
        "bimrl-no-hebbian",
        include_str!("../../configs/variants/bimrl-no-hebbian.toml"),
    ),
    (
        "bimrl-no-memory",
        include_str!("../../configs/variants/bimrl-no-memory.toml"),
    ),
    (
        "varibad",
        include_str!("../../configs/variants/varibad.toml"),
    ),
    ("hyperx", include_str!("../../configs/variants/hyperx.toml")),
    (
        "varibad-bebold",
        include_str!("../../configs/variants/varibad-bebold.toml"),
    ),
    ("rl2", include_str!("../../configs/variants/rl2.toml")),
];

/// The variant's overrides with its name set in `[run]`.
fn variant_overrides(variant: &str) -> Result<toml::Value, TrainConfigError> {
    let Some((_, text)) = VARIANT_FILES.iter().find(|(name, _)| *name == variant) else {
        return Err(TrainConfigError::Model(
            common::model::ConfigError::UnknownPreset(variant.to_owned()),
        ));
    };
    let mut value: toml::Value =
        toml::from_str(text).map_err(|e| TrainConfigError::Parse(format!("{variant}: {e}")))?;
    if let Some(table) = value.as_table_mut() {
        let run = table
            .entry("run")
            .or_insert_with(|| toml::Value::Table(Default::default()));
        if let Some(run) = run.as_table_mut() {
            run.insert("variant".into(), toml::Value::String(variant.to_owned()));
        }
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_resolves() {
        for v in common::model::PRESETS {
            let cfg = TrainConfig::for_variant(v).expect(v);
            assert_eq!(cfg.run.variant, v);
            let back: TrainConfig = toml::from_str(&cfg.to_toml()).expect("round trip");
            assert_eq!(back, cfg);
        }
    }

    #[test]
    fn every_preset_has_one_variant_file_and_every_file_a_preset() {
        let names: Vec<&str> = VARIANT_FILES.iter().map(|(n, _)| *n).collect();
        let mut presets = common::model::PRESETS.to_vec();
        let mut listed = names.clone();
        presets.sort_unstable();
        listed.sort_unstable();
        assert_eq!(listed, presets);
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/variants");
        let mut on_disk: Vec<String> = std::fs::read_dir(&dir)
            .expect("configs/variants")
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_str()?
                    .strip_suffix(".toml")
                    .map(str::to_owned)
            })
            .collect();
        on_disk.sort_unstable();
        assert_eq!(
            on_disk, listed,
            "a file in configs/variants/ that no variant reads"
        );
        assert!(TrainConfig::for_variant("bimrl-typo").is_err());
    }

    #[test]
    fn baselines_carry_their_authors_settings() {
        let bebold = TrainConfig::for_variant("varibad-bebold").expect("bebold");
        assert_eq!(bebold.ppo.entropy_coef, 0.01);
        assert_eq!(bebold.elbo.kl_weight, 0.1);
        assert_eq!(bebold.reward.extrinsic_scale, 100.0);
        assert!(!bebold.reward.normalize_for_policy);
        assert_eq!(bebold.model_config().expect("model").encoder.hidden, 200);
        for v in ["varibad", "hyperx"] {
            let cfg = TrainConfig::for_variant(v).expect(v);
            assert!(cfg.reward.normalize_for_policy, "{v}");
            assert_eq!(cfg.ppo.entropy_coef, 0.1, "{v}");
            assert_eq!(cfg.elbo.kl_weight, 1.0, "{v}");
            assert_eq!(
                cfg.model_config().expect("model").encoder.hidden,
                128,
                "{v}"
            );
        }
        let no_hebb = TrainConfig::for_variant("bimrl-no-hebbian").expect("no-hebbian");
        let m = no_hebb
            .model_config()
            .expect("model")
            .memory
            .expect("memory");
        assert!(!m.hebbian);
        assert!(no_hebb.memory_loss.retrieval_coef > 0.0);
        assert_eq!(no_hebb.memory_loss.hebb_l2, 0.0);
        let no_nstep = TrainConfig::for_variant("bimrl-no-nstep").expect("no-nstep");
        let d = no_nstep
            .model_config()
            .expect("model")
            .decoders
            .expect("decoders");
        assert_eq!((d.n_step, d.value_n_step), (0, 2));
    }

    #[test]
    fn an_update_budget_in_frames_is_tasks_per_update_horizons() {
        use common::sampler::RoundBudget;
        // The default is the authors' fixed-length rollout: 16 x H+ frames
        // (H+ = 4 episodes x 80 steps on MultiRoom-N4-S5).
        let cfg = TrainConfig::for_variant("bimrl").expect("defaults");
        assert_eq!(cfg.sampler.update_budget, UpdateBudget::Frames);
        assert_eq!(cfg.round_budget(), RoundBudget::Frames(16 * 320));
        let frames = TrainConfig::resolve(
            "bimrl",
            Some("[run]\nenv_id = \"MiniGrid-KeyCorridorS3R1-v0\"\n[sampler]\ntasks_per_update = 64\n"),
        )
        .expect("frames");
        // H+ = 4 episodes x 270 steps.
        assert_eq!(frames.round_budget(), RoundBudget::Frames(64 * 1080));
        assert_eq!(
            frames.update_size(),
            "tasks of about 69120 frames (64 x H+ 1080)"
        );
        let tasks = TrainConfig::resolve("bimrl", Some("[sampler]\nupdate_budget = \"tasks\"\n"))
            .expect("tasks");
        assert_eq!(tasks.round_budget(), RoundBudget::Tasks(16));
        let err = TrainConfig::resolve("bimrl", Some("[sampler]\nupdate_budget = \"steps\"\n"))
            .expect_err("unknown budget");
        assert!(err.to_string().contains("update_budget"), "{err}");
        // A config saved before the field existed reads as counting tasks.
        let mut old: toml::Table = toml::from_str(&cfg.to_toml()).expect("toml");
        old["sampler"]
            .as_table_mut()
            .expect("sampler table")
            .remove("update_budget");
        let back: TrainConfig = toml::Value::Table(old).try_into().expect("old config");
        assert_eq!(back.sampler.update_budget, UpdateBudget::Tasks);
        let mut counted = cfg.clone();
        counted.sampler.update_budget = UpdateBudget::Tasks;
        assert_eq!(back, counted);
    }

    #[test]
    fn user_overrides_and_bad_fields() {
        let cfg = TrainConfig::resolve(
            "rl2",
            Some("[ppo]\nepochs = 3\n[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\""),
        )
        .expect("ok");
        assert_eq!(cfg.ppo.epochs, 3);
        assert_eq!(cfg.horizon(), 400);
        let err = TrainConfig::resolve("bimrl", Some("[ppo]\ngamma = 1.5"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("ppo.gamma"), "{err}");
        let err = TrainConfig::resolve("bimrl", Some("[elbo]\nchunk_pairs = 0"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("elbo.chunk_pairs"), "{err}");
        // A checkpoint's config.toml written before the field existed loads.
        let old = TrainConfig::for_variant("bimrl")
            .expect("bimrl")
            .to_toml()
            .replace("chunk_pairs = 8192\n", "");
        assert!(!old.contains("chunk_pairs"));
        let parsed: TrainConfig = toml::from_str(&old).expect("an older config");
        assert_eq!(parsed.elbo.chunk_pairs, 8192);
        // One written before decoupled PPO trained against the behaviour
        // policy, and says so when it loads.
        let old = TrainConfig::for_variant("bimrl")
            .expect("bimrl")
            .to_toml()
            .replace("decoupled = true\n", "")
            .replace("behaviour_weight_cap = 1.0\n", "");
        assert!(!old.contains("decoupled") && !old.contains("behaviour_weight_cap"));
        let parsed: TrainConfig = toml::from_str(&old).expect("an older config");
        assert!(!parsed.ppo.decoupled);
        assert_eq!(parsed.ppo.behaviour_weight_cap, 1.0);
        let err = TrainConfig::resolve("bimrl", Some("[ppo]\nbehaviour_weight_cap = 0"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("ppo.behaviour_weight_cap"), "{err}");
        let err = TrainConfig::resolve("bimrl", Some("[ppo]\nbogus = 1"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("bogus"), "{err}");
        let err = TrainConfig::resolve("bimrl", Some("[run]\nenv_id = \"MiniGrid-X-v0\""))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("MiniGrid-X-v0") && err.contains("known ids"),
            "{err}"
        );
        let err = TrainConfig::for_variant("nope").unwrap_err().to_string();
        assert!(err.contains("nope"), "{err}");
    }
}
