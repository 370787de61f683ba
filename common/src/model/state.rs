//! The recurrent state of a batch of env slots, as one explicit value: the
//! encoder's hidden state, each BRIM level's unit states, and the memory.
//! Actors carry it between steps; the learner rebuilds it from a task's start.
//!
//! Resets are per env, by mask: `reset_episode` empties the episodic memory
//! and its reference times, `reset_task` empties everything, so no state
//! survives a task end.

use tch::{Device, Kind, Tensor};

use super::config::ModelConfig;
use super::memory::MemoryState;

/// State of `N` env slots.
#[derive(Debug)]
pub struct RecurrentState {
    /// `[N, H]` task-inference GRU state.
    pub encoder: Tensor,
    /// `[U, N, h]` world-model (level 1) unit states.
    pub world_model: Option<Tensor>,
    /// `[U, N, h]` value-predictor (level 2) unit states.
    pub value_predictor: Option<Tensor>,
    /// `[U, N, h]` controller (level 3) unit states.
    pub controller: Option<Tensor>,
    /// Episodic + Hebbian memory.
    pub memory: Option<MemoryState>,
}

fn mask_f(mask: &[bool], device: Device) -> Tensor {
    let keep: Vec<f32> = mask.iter().map(|&m| if m { 0.0 } else { 1.0 }).collect();
    Tensor::from_slice(&keep).to_device(device)
}

impl RecurrentState {
    /// The all-zero state of a fresh task for `n` env slots.
    pub fn zeros(cfg: &ModelConfig, n: i64, device: Device) -> RecurrentState {
        let opts = (Kind::Float, device);
        let level = |on: bool| {
            cfg.brim
                .as_ref()
                .filter(|_| on)
                .map(|b| Tensor::zeros([b.units, n, b.unit_hidden], opts))
        };
        let brim = cfg.brim.as_ref();
        RecurrentState {
            encoder: Tensor::zeros([n, cfg.encoder.hidden], opts),
            world_model: level(brim.is_some_and(|b| b.world_model)),
            value_predictor: level(brim.is_some_and(|b| b.value_predictor)),
            controller: level(brim.is_some()),
            memory: cfg
                .memory
                .as_ref()
                .map(|_| MemoryState::zeros(cfg, n, device)),
        }
    }

    /// Number of env slots.
    pub fn batch_size(&self) -> i64 {
        self.encoder.size()[0]
    }

    /// Empties the episodic memory and reference times of envs where `mask` is
    /// true (`keep` is the complement as floats `[N]`).
    pub fn reset_episode_keep(&mut self, keep: &Tensor) {
        if let Some(m) = self.memory.as_mut() {
            m.reset_episode(keep);
        }
    }

    /// Empties everything of envs whose `keep [N]` is 0.
    pub fn reset_task_keep(&mut self, keep: &Tensor) {
        self.encoder = &self.encoder * keep.unsqueeze(1);
        let level_keep = keep.reshape([1, -1, 1]);
        for level in [
            &mut self.world_model,
            &mut self.value_predictor,
            &mut self.controller,
        ]
        .into_iter()
        .flatten()
        {
            *level = &*level * &level_keep;
        }
        if let Some(m) = self.memory.as_mut() {
            m.reset_task(keep);
        }
    }

    /// `reset_episode(mask)`: envs with `mask[i]` lose their episodic memory.
    pub fn reset_episode(&mut self, mask: &[bool]) {
        let keep = mask_f(mask, self.encoder.device());
        self.reset_episode_keep(&keep);
    }

    /// `reset_task(mask)`: envs with `mask[i]` start from zero.
    pub fn reset_task(&mut self, mask: &[bool]) {
        let keep = mask_f(mask, self.encoder.device());
        self.reset_task_keep(&keep);
    }

    /// A copy cut off from the autograd graph (truncated BPTT, actors).
    pub fn detach(&self) -> RecurrentState {
        RecurrentState {
            encoder: self.encoder.detach(),
            world_model: self.world_model.as_ref().map(Tensor::detach),
            value_predictor: self.value_predictor.as_ref().map(Tensor::detach),
            controller: self.controller.as_ref().map(Tensor::detach),
            memory: self.memory.as_ref().map(MemoryState::detach),
        }
    }

    /// Every tensor of the state, for checks and transfers.
    pub fn tensors(&self) -> Vec<&Tensor> {
        let mut out = vec![&self.encoder];
        out.extend(
            [&self.world_model, &self.value_predictor, &self.controller]
                .into_iter()
                .flatten(),
        );
        if let Some(m) = &self.memory {
            out.extend([
                &m.epi_keys,
                &m.epi_values,
                &m.hebb_keys,
                &m.hebb_values,
                &m.refs,
                &m.len,
                &m.hebb,
                &m.hebb_written,
            ]);
        }
        out
    }
}
