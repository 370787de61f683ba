//! The task-inference encoder: a GRU over (s_t, a_{t−1}, r_t) whose state is
//! mapped to the posterior mean and log-variance of the task latent
//! (VariBAD's `VAERNNEncoder`). RL² uses the same GRU as its recurrent core
//! and reads its hidden state directly.

use tch::nn::{self, Module};
use tch::Tensor;

use super::config::{EncoderConfig, PolicyInput};
use super::layers::{linear, GruCell, SarParts, SimpleVision};

/// The encoder.
#[derive(Debug)]
pub struct Encoder {
    vision: SimpleVision,
    action: nn::Linear,
    reward: nn::Linear,
    /// The recurrent core.
    pub gru: GruCell,
    heads: Option<(nn::Linear, nn::Linear)>,
    latent: i64,
}

impl Encoder {
    /// Latent heads exist only when the policy reads the belief.
    pub fn new(path: nn::Path, cfg: &EncoderConfig, policy_input: PolicyInput) -> Encoder {
        let inputs = cfg.state_embed + cfg.action_embed + cfg.reward_embed;
        Encoder {
            vision: SimpleVision::new(&path / "vision", cfg.state_embed),
            action: linear(&path / "action", 1, cfg.action_embed, 1.0),
            reward: linear(&path / "reward", 1, cfg.reward_embed, 1.0),
            gru: GruCell::new(&path / "gru", inputs, cfg.hidden),
            heads: (policy_input == PolicyInput::Belief).then(|| {
                (
                    linear(&path / "mu", cfg.hidden, cfg.latent, 1.0),
                    linear(&path / "logvar", cfg.hidden, cfg.latent, 1.0),
                )
            }),
            latent: cfg.latent,
        }
    }

    /// The (s, a, r) embedding parts (run together with the BRIM levels'
    /// through `layers::SarBank`).
    pub fn sar(&self) -> SarParts<'_> {
        SarParts {
            vision: &self.vision,
            action: &self.action,
            reward: &self.reward,
        }
    }

    /// GRU input gates `[M, 3H]` from the (s, a, r) features `[M, s + a + r]`.
    pub fn input_gates(&self, sar: &Tensor) -> Tensor {
        self.gru.input_gates(sar)
    }

    /// Posterior `(μ, log σ²)` from hidden states `[M, H]`, if this is a VAE.
    pub fn posterior(&self, hidden: &Tensor) -> Option<(Tensor, Tensor)> {
        self.heads
            .as_ref()
            .map(|(mu, logvar)| (mu.forward(hidden), logvar.forward(hidden)))
    }

    /// Latent size.
    pub fn latent(&self) -> i64 {
        self.latent
    }
}
