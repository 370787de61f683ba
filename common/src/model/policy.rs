//! The actor-critic heads: policy SimpleVision of the normalised observation,
//! tanh(Linear) of the normalised task representation, the normalised
//! controller output; separate tanh MLPs for the actor (categorical over the
//! 7 actions) and the critic.

use tch::nn::{self, Module};
use tch::Tensor;

use super::config::{ModelConfig, NUM_ACTIONS, OBS_DIM};
use super::layers::{linear, RunningNorm, SimpleVision};

/// The heads.
#[derive(Debug)]
pub struct ActorCritic {
    vision: SimpleVision,
    task: nn::Linear,
    actor_hidden: nn::Linear,
    actor_out: nn::Linear,
    critic_hidden: nn::Linear,
    critic_out: nn::Linear,
    /// Running statistics of the observation.
    pub obs_norm: RunningNorm,
    /// Running statistics of the task representation.
    pub task_norm: RunningNorm,
    /// Running statistics of the controller output (BRIM models only).
    pub controller_norm: Option<RunningNorm>,
}

impl ActorCritic {
    /// Built from the model config.
    pub fn new(path: nn::Path, cfg: &ModelConfig) -> ActorCritic {
        let p = &cfg.policy;
        let controller = cfg.brim.as_ref().map(|b| b.controller_out);
        let inputs = p.state_embed + p.task_embed + controller.unwrap_or(0);
        let tanh_gain = 5.0 / 3.0;
        ActorCritic {
            vision: SimpleVision::new(&path / "vision", p.state_embed),
            task: linear(
                &path / "task",
                cfg.task_repr_size(),
                p.task_embed,
                tanh_gain,
            ),
            actor_hidden: linear(&path / "actor_hidden", inputs, p.hidden, tanh_gain),
            actor_out: linear(&path / "actor_out", p.hidden, NUM_ACTIONS, 0.01),
            critic_hidden: linear(&path / "critic_hidden", inputs, p.hidden, tanh_gain),
            critic_out: linear(&path / "critic_out", p.hidden, 1, 1.0),
            obs_norm: RunningNorm::new(&path / "obs_norm", OBS_DIM),
            task_norm: RunningNorm::new(&path / "task_norm", cfg.task_repr_size()),
            controller_norm: controller.map(|c| RunningNorm::new(&path / "controller_norm", c)),
        }
    }

    /// The policy input `[M, in]` from `obs [M, 148]`, the task representation
    /// (detached by the caller) and the controller output.
    pub fn features(&self, obs: &Tensor, task: &Tensor, controller: Option<&Tensor>) -> Tensor {
        let mut parts = vec![
            self.vision.forward(&self.obs_norm.forward(obs)),
            self.task.forward(&self.task_norm.forward(task)).tanh(),
        ];
        if let (Some(o3), Some(norm)) = (controller, &self.controller_norm) {
            parts.push(norm.forward(o3));
        }
        Tensor::cat(&parts, 1)
    }

    /// `(logits [M, 7], value [M])`.
    pub fn forward(&self, features: &Tensor) -> (Tensor, Tensor) {
        let logits = self
            .actor_out
            .forward(&self.actor_hidden.forward(features).tanh());
        let value = self
            .critic_out
            .forward(&self.critic_hidden.forward(features).tanh())
            .squeeze_dim(1);
        (logits, value)
    }
}
