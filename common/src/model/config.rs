//! `ModelConfig`: every size and switch of the BIMRL agent and its baselines,
//! serialisable as TOML and JSON (it travels in the actor handshake and in
//! every checkpoint). Defaults are the authors' full model
//! (`args_base2final_exploration_full_model.py`; bimrl-spec.md §1, §9 and D2);
//! the baselines and ablations are named presets of the same code.

use serde::{Deserialize, Serialize};

/// Observation size fed to every embedder: 147 image codes + the done flag.
pub const OBS_DIM: i64 = 148;
/// Number of MiniGrid actions.
pub const NUM_ACTIONS: i64 = 7;

/// What the actor-critic reads as the task representation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyInput {
    /// The VAE posterior `[μ, log σ²]` (VariBAD, BIMRL).
    Belief,
    /// The recurrent encoder's hidden state itself (RL²: no VAE).
    RecurrentHidden,
}

/// Exploration bonus the learner adds to the extrinsic reward.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExplorationBonus {
    /// None (RL², VariBAD).
    None,
    /// BIMRL's memory-based curiosity × newness.
    MemoryCuriosity,
    /// BeBold: RND novelty difference with an episodic first-visit gate.
    BeBold,
    /// HyperX: RND on the hyper-state plus the VAE reconstruction error.
    HyperX,
}

/// Task-inference encoder (`VAERNNEncoder`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// GRU hidden size.
    pub hidden: i64,
    /// Latent size (μ and log σ² each).
    pub latent: i64,
    /// Conv state embedding size (SimpleVision output incl. done flag).
    pub state_embed: i64,
    /// Previous-action embedding size.
    pub action_embed: i64,
    /// Reward embedding size.
    pub reward_embed: i64,
}

/// The three BRIM levels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrimConfig {
    /// Units per level.
    pub units: i64,
    /// Hidden size per unit.
    pub unit_hidden: i64,
    /// Active units per step (top-k through input attention).
    pub top_k: i64,
    /// Per-level SimpleVision size.
    pub state_embed: i64,
    /// Per-level action embedding size.
    pub action_embed: i64,
    /// Per-level reward embedding size.
    pub reward_embed: i64,
    /// Size after the per-level ReLU → Linear on (s, a, r) embeddings.
    pub input_embed: i64,
    /// Input-attention key size.
    pub input_key: i64,
    /// Input-attention value size (the unit GRU input).
    pub input_value: i64,
    /// Communication attention heads.
    pub comm_heads: i64,
    /// Communication query/key/value size per head.
    pub comm_dim: i64,
    /// Level 1 (`world_model`) on.
    pub world_model: bool,
    /// Level 2 (`value_predictor`) on.
    pub value_predictor: bool,
    /// Detached top-down links (L1 → L2 → L3).
    pub top_down: bool,
    /// Output size of the world model (`o1`).
    pub world_model_out: i64,
    /// Output size of the value predictor (`o2`).
    pub value_predictor_out: i64,
    /// Output size of the controller (`o3`, also the memory value).
    pub controller_out: i64,
    /// Squash each active unit's new state (GRU update + communication
    /// residual) with tanh. With GRU units the residual accumulates in the
    /// carried state (LSTM-RIMs carry the cell state, which never sees it),
    /// and unbounded it diverged to inf within one 320-step task after ~1.1M
    /// frames on MultiRoom-N4-S5. `false` is the authors' unbounded residual.
    pub bounded_state: bool,
}

/// Episodic + Hebbian memory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryConfig {
    /// Linear(148 → this) state encoding inside keys and queries.
    pub state_key: i64,
    /// Episodic read heads.
    pub read_heads: i64,
    /// Heads of the attention combining both readouts.
    pub combine_heads: i64,
    /// Hidden width of the linear key/value/query stacks.
    pub stack_hidden: i64,
    /// Episodic slots (one per step): the env's max_steps.
    pub capacity: i64,
    /// Fraction of an episode's slots consolidated into the Hebbian memory.
    pub consolidate_fraction: f64,
    /// Hebbian memory on.
    pub hebbian: bool,
    /// Fixed weight bound of the Hebbian rule.
    pub w_max: f64,
    /// Hebbian step size η.
    pub hebb_lr: f64,
    /// Inner Hebbian iterations per consolidation.
    pub hebb_steps: i64,
}

/// Actor-critic heads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Policy SimpleVision size.
    pub state_embed: i64,
    /// Size of tanh(Linear(task representation)).
    pub task_embed: i64,
    /// Hidden width of the actor and of the critic.
    pub hidden: i64,
}

/// Training-only decoders (never sent to actors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderConfig {
    /// Linear(148 → this) state embedding in every decoder.
    pub state_embed: i64,
    /// Action embedding.
    pub action_embed: i64,
    /// Width of the two hidden layers of each decoder MLP.
    pub hidden: i64,
    /// Extra steps the ELBO decoders predict ahead (0 = VariBAD's one-step
    /// factorisation).
    pub n_step: i64,
    /// Extra steps the level-2 value decoder predicts ahead (the authors'
    /// `n_prediction = 2`; independent of `n_step`, so the no-n-step ablation
    /// changes only the ELBO: bimrl-spec.md D19).
    pub value_n_step: i64,
    /// GRU size of the n-step extension.
    pub n_step_hidden: i64,
    /// State decoder on.
    pub state: bool,
    /// Reward (success) decoder on.
    pub reward: bool,
    /// Inverse-dynamics action decoder on.
    pub action: bool,
}

/// The whole agent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Preset this config started from (informational).
    pub preset: String,
    /// Task-inference encoder (always present: RL² uses it as its recurrent core).
    pub encoder: EncoderConfig,
    /// Whether the encoder is a VAE (latent heads, KL, decoders) or plain RL² memory.
    pub policy_input: PolicyInput,
    /// BRIM levels; `None` for VariBAD and RL².
    pub brim: Option<BrimConfig>,
    /// Memory; `None` without memory. Requires `brim`.
    pub memory: Option<MemoryConfig>,
    /// Actor-critic.
    pub policy: PolicyConfig,
    /// Decoders; `None` for RL².
    pub decoders: Option<DecoderConfig>,
    /// Exploration bonus.
    pub exploration: ExplorationBonus,
}

/// A config that cannot be built, naming the field.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A field has a value outside its range.
    #[error("invalid model config: {field} = {value}: {why}")]
    Invalid {
        /// Dotted field name.
        field: &'static str,
        /// The offending value.
        value: String,
        /// What is allowed.
        why: &'static str,
    },
    /// An unknown preset name.
    #[error("unknown model preset {0:?}; known presets: {known}", known = PRESETS.join(", "))]
    UnknownPreset(String),
    /// The text does not parse.
    #[error("cannot parse model config: {0}")]
    Parse(String),
}

/// The preset names.
pub const PRESETS: [&str; 9] = [
    "bimrl",
    "bimrl-no-memory",
    "bimrl-no-hebbian",
    "bimrl-no-value-pred",
    "bimrl-no-nstep",
    "varibad",
    "rl2",
    "varibad-bebold",
    "hyperx",
];

impl ModelConfig {
    /// The full BIMRL model with memory capacity for `max_steps` per episode.
    pub fn bimrl(max_steps: i64) -> ModelConfig {
        ModelConfig {
            preset: "bimrl".into(),
            encoder: EncoderConfig {
                hidden: 64,
                latent: 8,
                state_embed: 32,
                action_embed: 8,
                reward_embed: 16,
            },
            policy_input: PolicyInput::Belief,
            brim: Some(BrimConfig {
                units: 4,
                unit_hidden: 8,
                top_k: 3,
                state_embed: 32,
                action_embed: 8,
                reward_embed: 16,
                input_embed: 16,
                input_key: 16,
                input_value: 32,
                comm_heads: 4,
                comm_dim: 8,
                world_model: true,
                value_predictor: true,
                top_down: true,
                world_model_out: 8,
                value_predictor_out: 16,
                controller_out: 16,
                bounded_state: true,
            }),
            memory: Some(MemoryConfig {
                state_key: 32,
                read_heads: 4,
                combine_heads: 2,
                stack_hidden: 32,
                capacity: max_steps,
                consolidate_fraction: 0.5,
                hebbian: true,
                w_max: 0.1,
                hebb_lr: 1e-4,
                hebb_steps: 4,
            }),
            policy: PolicyConfig {
                state_embed: 16,
                task_embed: 16,
                hidden: 32,
            },
            decoders: Some(DecoderConfig {
                state_embed: 32,
                action_embed: 8,
                hidden: 32,
                n_step: 2,
                value_n_step: 2,
                n_step_hidden: 16,
                state: true,
                reward: true,
                action: true,
            }),
            exploration: ExplorationBonus::MemoryCuriosity,
        }
    }

    /// A named preset (see [`PRESETS`]) for episodes of `max_steps` steps.
    pub fn preset(name: &str, max_steps: i64) -> Result<ModelConfig, ConfigError> {
        let mut cfg = ModelConfig::bimrl(max_steps);
        match name {
            "bimrl" => {}
            "bimrl-no-memory" => {
                cfg.memory = None;
                cfg.exploration = ExplorationBonus::None;
            }
            "bimrl-no-hebbian" => {
                if let Some(m) = cfg.memory.as_mut() {
                    m.hebbian = false;
                }
            }
            "bimrl-no-value-pred" => {
                if let Some(b) = cfg.brim.as_mut() {
                    b.value_predictor = false;
                }
            }
            "bimrl-no-nstep" => {
                if let Some(d) = cfg.decoders.as_mut() {
                    d.n_step = 0;
                }
            }
            "varibad" | "varibad-bebold" | "hyperx" => {
                // VariBAD's gridworld GRU; the BeBold config uses 200.
                cfg.encoder.hidden = if name == "varibad-bebold" { 200 } else { 128 };
                cfg.brim = None;
                cfg.memory = None;
                if let Some(d) = cfg.decoders.as_mut() {
                    d.n_step = 0;
                    d.action = false;
                }
                cfg.exploration = match name {
                    "varibad-bebold" => ExplorationBonus::BeBold,
                    "hyperx" => ExplorationBonus::HyperX,
                    _ => ExplorationBonus::None,
                };
            }
            "rl2" => {
                cfg.encoder.hidden = 128;
                cfg.policy_input = PolicyInput::RecurrentHidden;
                cfg.brim = None;
                cfg.memory = None;
                cfg.decoders = None;
                cfg.exploration = ExplorationBonus::None;
            }
            other => return Err(ConfigError::UnknownPreset(other.to_owned())),
        }
        cfg.preset = name.to_owned();
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses TOML and validates.
    pub fn from_toml(text: &str) -> Result<ModelConfig, ConfigError> {
        let cfg: ModelConfig =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses JSON and validates.
    pub fn from_json(text: &str) -> Result<ModelConfig, ConfigError> {
        let cfg: ModelConfig =
            serde_json::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// As TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("ModelConfig serialises to TOML")
    }

    /// As pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("ModelConfig serialises to JSON")
    }

    /// Checks every size and switch; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn pos(field: &'static str, v: i64) -> Result<(), ConfigError> {
            if v <= 0 {
                return Err(ConfigError::Invalid {
                    field,
                    value: v.to_string(),
                    why: "must be positive",
                });
            }
            Ok(())
        }
        let e = &self.encoder;
        pos("encoder.hidden", e.hidden)?;
        pos("encoder.latent", e.latent)?;
        pos("encoder.state_embed", e.state_embed)?;
        if e.state_embed < 2 {
            return Err(ConfigError::Invalid {
                field: "encoder.state_embed",
                value: e.state_embed.to_string(),
                why: "must be at least 2 (conv features + done flag)",
            });
        }
        pos("encoder.action_embed", e.action_embed)?;
        pos("encoder.reward_embed", e.reward_embed)?;
        pos("policy.state_embed", self.policy.state_embed)?;
        pos("policy.task_embed", self.policy.task_embed)?;
        pos("policy.hidden", self.policy.hidden)?;
        if let Some(b) = &self.brim {
            for (field, v) in [
                ("brim.units", b.units),
                ("brim.unit_hidden", b.unit_hidden),
                ("brim.top_k", b.top_k),
                ("brim.state_embed", b.state_embed),
                ("brim.action_embed", b.action_embed),
                ("brim.reward_embed", b.reward_embed),
                ("brim.input_embed", b.input_embed),
                ("brim.input_key", b.input_key),
                ("brim.input_value", b.input_value),
                ("brim.comm_heads", b.comm_heads),
                ("brim.comm_dim", b.comm_dim),
                ("brim.world_model_out", b.world_model_out),
                ("brim.value_predictor_out", b.value_predictor_out),
                ("brim.controller_out", b.controller_out),
            ] {
                pos(field, v)?;
            }
            if b.top_k > b.units {
                return Err(ConfigError::Invalid {
                    field: "brim.top_k",
                    value: b.top_k.to_string(),
                    why: "cannot exceed brim.units",
                });
            }
            if b.state_embed < 2 {
                return Err(ConfigError::Invalid {
                    field: "brim.state_embed",
                    value: b.state_embed.to_string(),
                    why: "must be at least 2 (conv features + done flag)",
                });
            }
        }
        if let Some(m) = &self.memory {
            if self.brim.is_none() {
                return Err(ConfigError::Invalid {
                    field: "memory",
                    value: "set".into(),
                    why: "the memory stores controller outputs: it needs brim",
                });
            }
            if self.policy_input != PolicyInput::Belief {
                return Err(ConfigError::Invalid {
                    field: "memory",
                    value: "set".into(),
                    why: "memory keys hold the belief: it needs policy_input = belief",
                });
            }
            pos("memory.state_key", m.state_key)?;
            pos("memory.read_heads", m.read_heads)?;
            pos("memory.combine_heads", m.combine_heads)?;
            pos("memory.stack_hidden", m.stack_hidden)?;
            pos("memory.capacity", m.capacity)?;
            pos("memory.hebb_steps", m.hebb_steps)?;
            let value = self.brim.as_ref().map_or(0, |b| b.controller_out);
            if value % m.combine_heads != 0 {
                return Err(ConfigError::Invalid {
                    field: "memory.combine_heads",
                    value: m.combine_heads.to_string(),
                    why: "must divide brim.controller_out",
                });
            }
            if !(m.consolidate_fraction > 0.0 && m.consolidate_fraction <= 1.0) {
                return Err(ConfigError::Invalid {
                    field: "memory.consolidate_fraction",
                    value: m.consolidate_fraction.to_string(),
                    why: "must be in (0, 1]",
                });
            }
            for (field, v) in [("memory.w_max", m.w_max), ("memory.hebb_lr", m.hebb_lr)] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(ConfigError::Invalid {
                        field,
                        value: v.to_string(),
                        why: "must be positive",
                    });
                }
            }
        }
        if let Some(d) = &self.decoders {
            if self.policy_input != PolicyInput::Belief {
                return Err(ConfigError::Invalid {
                    field: "decoders",
                    value: "set".into(),
                    why: "decoders read the VAE latent: they need policy_input = belief",
                });
            }
            pos("decoders.state_embed", d.state_embed)?;
            pos("decoders.action_embed", d.action_embed)?;
            pos("decoders.hidden", d.hidden)?;
            pos("decoders.n_step_hidden", d.n_step_hidden)?;
            for (field, v) in [
                ("decoders.n_step", d.n_step),
                ("decoders.value_n_step", d.value_n_step),
            ] {
                if v < 0 {
                    return Err(ConfigError::Invalid {
                        field,
                        value: v.to_string(),
                        why: "must be 0 (one-step) or more",
                    });
                }
            }
        }
        if self.exploration == ExplorationBonus::MemoryCuriosity && self.memory.is_none() {
            return Err(ConfigError::Invalid {
                field: "exploration",
                value: "memory_curiosity".into(),
                why: "the curiosity bonus measures newness in the episodic memory: it needs memory",
            });
        }
        Ok(())
    }

    /// Memory key size: state key ‖ [μ, log σ²].
    pub fn memory_key_size(&self) -> i64 {
        self.memory
            .as_ref()
            .map_or(0, |m| m.state_key + 2 * self.encoder.latent)
    }

    /// Size of the task representation the policy reads.
    pub fn task_repr_size(&self) -> i64 {
        match self.policy_input {
            PolicyInput::Belief => 2 * self.encoder.latent,
            PolicyInput::RecurrentHidden => self.encoder.hidden,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_valid_and_round_trips() {
        for name in PRESETS {
            let cfg = ModelConfig::preset(name, 80).expect(name);
            assert_eq!(
                ModelConfig::from_toml(&cfg.to_toml()).as_ref(),
                Ok(&cfg),
                "{name} TOML"
            );
            assert_eq!(
                ModelConfig::from_json(&cfg.to_json()).as_ref(),
                Ok(&cfg),
                "{name} JSON"
            );
        }
    }

    #[test]
    fn invalid_configs_name_the_field() {
        let mut cfg = ModelConfig::bimrl(80);
        cfg.brim.as_mut().expect("brim").top_k = 9;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("brim.top_k") && err.contains('9'), "{err}");
        let mut cfg = ModelConfig::bimrl(80);
        cfg.memory.as_mut().expect("memory").consolidate_fraction = 0.0;
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("memory.consolidate_fraction"));
        let err = ModelConfig::preset("bimrl-xl", 80).unwrap_err().to_string();
        assert!(err.contains("bimrl-xl") && err.contains("varibad"), "{err}");
        let text = ModelConfig::bimrl(80)
            .to_toml()
            .replace("hidden = 64", "hidden = -1");
        let err = ModelConfig::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("encoder.hidden"), "{err}");
        let err = ModelConfig::from_json("{\"preset\": 1}")
            .unwrap_err()
            .to_string();
        assert!(err.contains("cannot parse"), "{err}");
    }
}
