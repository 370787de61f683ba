//! The BIMRL agent in tch: task inference, the three BRIM levels
//! (`world_model`, `value_predictor`, `controller`), episodic + Hebbian
//! memory and the actor-critic, plus the paper's baselines as configurations
//! of the same code (bimrl-spec.md §1–3 and D).
//!
//! One forward function serves both execution paths: the learner runs it over
//! `[T, N]` task trajectories keeping the graph, actors run it with T = 1
//! under no-grad (`act`). Non-recurrent work (every embedding, the encoder's
//! input gates, memory keys and queries, top-down projections, the policy
//! heads) is done for all T steps in one call each; only the recurrent cores
//! loop over time. Per step the order is: resets, encoder, memory read,
//! BRIM levels, memory write. The three levels run fused as one cell
//! (`brim::FusedLevels`): a level's top-down input is the level below's
//! previous state, so all levels can step together in one time loop.
//!
//! Architecture Invariant: the model never updates its running statistics or
//! any other buffer while acting or recomputing; only the learner does, between
//! updates, so an actor and the learner given the same weights and inputs
//! compute the same numbers.

pub mod brim;
pub mod config;
pub mod decoders;
pub mod encoder;
pub mod layers;
pub mod memory;
pub mod policy;
pub mod state;
pub mod weights;

#[cfg(test)]
mod tests;

use tch::nn;
use tch::{Device, Kind, Tensor};

pub use config::{
    ConfigError, ExplorationBonus, ModelConfig, PolicyInput, NUM_ACTIONS, OBS_DIM, PRESETS,
};
pub use state::RecurrentState;
pub use weights::{Agent, WeightsError};

use brim::{BrimLevel, FusedLevels};
use encoder::Encoder;
use layers::SarBank;
use memory::Memory;
use policy::ActorCritic;

/// Optimiser group of the actor-critic heads (trained by PPO).
pub const GROUP_POLICY: usize = 0;
/// Optimiser group of the encoder, BRIM levels and memory networks.
pub const GROUP_MODEL: usize = 1;
/// Optimiser group of the Hebbian meta-parameters A and B.
pub const GROUP_HEBB_META: usize = 2;

/// Inputs of `T` consecutive steps of `N` env slots.
#[derive(Debug)]
pub struct SequenceInputs {
    /// `[T, N, 147]` float image codes in the engine's `[vx][vy][c]` order.
    pub images: Tensor,
    /// `[T, N]` int64 action taken before this step (0 at a task start).
    pub prev_actions: Tensor,
    /// `[T, N]` float extrinsic reward received on arriving here (0 at a task start).
    pub rewards: Tensor,
    /// `[T, N]` float 1 where this observation begins an episode (task starts included).
    pub episode_start: Tensor,
    /// `[T, N]` float 1 where this observation begins a task.
    pub task_start: Tensor,
    /// `[T, N, latent]` standard-normal noise of the reparameterised sample.
    pub latent_noise: Tensor,
}

impl SequenceInputs {
    /// Steps in the sequence.
    pub fn len(&self) -> i64 {
        self.images.size()[0]
    }

    /// Whether there are no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Everything the losses and the actors need from a forward pass. Tensors are
/// `[T, N, ...]`.
#[derive(Debug)]
pub struct SequenceOutput {
    /// `[T, N, 7]` action logits.
    pub logits: Tensor,
    /// `[T, N]` critic values.
    pub values: Tensor,
    /// `[T, N, H]` task-inference GRU states.
    pub encoder_hidden: Tensor,
    /// `[T, N, latent]` posterior means (VAE models; graph to the encoder).
    pub latent_mean: Option<Tensor>,
    /// `[T, N, latent]` posterior log-variances.
    pub latent_logvar: Option<Tensor>,
    /// `[T, N, latent]` reparameterised samples.
    pub latent_sample: Option<Tensor>,
    /// `[T, N, 8]` world-model outputs o1.
    pub world_model_out: Option<Tensor>,
    /// `[T, N, 16]` value-predictor outputs o2.
    pub value_predictor_out: Option<Tensor>,
    /// `[T, N, 16]` controller outputs o3.
    pub controller_out: Option<Tensor>,
    /// `[T, N, 16]` combined memory readouts m_t.
    pub memory_read: Option<Tensor>,
    /// What each step wrote into and would query the episodic memory with
    /// (for the memory-retrieval loss).
    pub memory_events: Option<MemoryEvents>,
    /// `[T, N]` mean weight of the combining attention on the Hebbian token
    /// (only from a live pass outside acting with grad off: diagnostics).
    pub hebbian_attention: Option<Tensor>,
    /// `[E, 3, N]` per consolidation step: max |W|, ‖W‖_F and 1 for the envs
    /// that consolidated (same passes as `hebbian_attention`).
    pub hebbian_consolidations: Option<Tensor>,
}

/// Per-step episodic memory events of a forward pass.
#[derive(Debug)]
pub struct MemoryEvents {
    /// `[T, N, K]` write keys.
    pub keys: Tensor,
    /// `[T, N, heads, K]` read queries.
    pub queries: Tensor,
    /// `[T, N, V]` encoded written values.
    pub values: Tensor,
}

/// What `act` returns for each env slot.
#[derive(Debug)]
pub struct ActOutput {
    /// `[N]` int64 chosen actions.
    pub actions: Tensor,
    /// `[N]` log-probability of the chosen actions.
    pub log_probs: Tensor,
    /// `[N]` policy entropy.
    pub entropy: Tensor,
    /// `[N]` critic values.
    pub values: Tensor,
    /// The full one-step output (T = 1).
    pub output: SequenceOutput,
}

/// Why an action could not be chosen.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ActError {
    /// The policy's logits hold a NaN or an infinity (non-finite weights or
    /// inputs): no probability distribution to sample from.
    #[error("non-finite policy logits for env slots {slots:?}")]
    NonFiniteLogits {
        /// The env slots whose row is bad.
        slots: Vec<usize>,
    },
}

/// The acting network (everything actors need; the training-only decoders
/// live in [`decoders`]).
#[derive(Debug)]
pub struct Model {
    cfg: ModelConfig,
    /// Task-inference encoder.
    pub encoder: Encoder,
    /// Level 1.
    pub world_model: Option<BrimLevel>,
    /// Level 2.
    pub value_predictor: Option<BrimLevel>,
    /// Level 3.
    pub controller: Option<BrimLevel>,
    /// Episodic + Hebbian memory.
    pub memory: Option<Memory>,
    /// Actor-critic heads.
    pub policy: ActorCritic,
}

impl Model {
    /// Builds every module under `path` (weights come from the VarStore's
    /// initialisers: seed libtorch first for a deterministic init).
    pub fn new(root: nn::Path, cfg: &ModelConfig) -> Model {
        let path = root.set_group(GROUP_MODEL);
        let brim = cfg.brim.as_ref();
        let latent2 = 2 * cfg.encoder.latent;
        let mem_out = cfg
            .memory
            .as_ref()
            .and(brim)
            .map_or(0, |b| b.controller_out);
        let world_model = brim.filter(|b| b.world_model).map(|b| {
            BrimLevel::new(
                &path / "world_model",
                b,
                b.input_embed + cfg.encoder.latent,
                false,
                b.world_model_out,
            )
        });
        let value_predictor = brim.filter(|b| b.value_predictor).map(|b| {
            BrimLevel::new(
                &path / "value_predictor",
                b,
                b.input_embed + latent2,
                b.top_down && b.world_model,
                b.value_predictor_out,
            )
        });
        let controller = brim.map(|b| {
            BrimLevel::new(
                &path / "controller",
                b,
                b.input_embed + latent2 + mem_out,
                b.top_down && b.value_predictor,
                b.controller_out,
            )
        });
        Model {
            encoder: Encoder::new(&path / "encoder", &cfg.encoder, cfg.policy_input),
            world_model,
            value_predictor,
            controller,
            memory: cfg
                .memory
                .as_ref()
                .map(|_| Memory::new(&path / "memory", cfg)),
            policy: ActorCritic::new((&root / "policy").set_group(GROUP_POLICY), cfg),
            cfg: cfg.clone(),
        }
    }

    /// The config the model was built from.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Newness α of each env's next observation: the distance of the memory
    /// key of `(next_obs [N, 148], belief [N, 2·latent])` to its `k`-th nearest
    /// key in the env's current episodic memory (0 for an empty memory or a
    /// model without memory). Call after `act`, with the belief it returned.
    pub fn newness(
        &self,
        state: &RecurrentState,
        next_obs: &Tensor,
        belief: &Tensor,
        k: i64,
    ) -> Tensor {
        tch::no_grad(|| match (&self.memory, &state.memory) {
            (Some(mem), Some(ms)) => {
                let (keys, filled) = mem.episodic_keys(ms);
                memory::kth_nearest_distance(&keys, &filled, &mem.episodic_key(next_obs, belief), k)
            }
            _ => Tensor::zeros([next_obs.size()[0]], (Kind::Float, next_obs.device())),
        })
    }

    /// A fresh state for `n` env slots.
    pub fn initial_state(&self, n: i64, device: Device) -> RecurrentState {
        RecurrentState::zeros(&self.cfg, n, device)
    }

    /// Standard-normal latent noise `[T, N, latent]`.
    pub fn sample_noise(&self, t: i64, n: i64, device: Device) -> Tensor {
        Tensor::randn([t, n, self.cfg.encoder.latent], (Kind::Float, device))
    }

    /// The observation vector `[..., 148]`: image codes ‖ done flag (1 when
    /// this observation starts a new episode inside a task).
    pub fn observation_vector(
        images: &Tensor,
        episode_start: &Tensor,
        task_start: &Tensor,
    ) -> Tensor {
        let done = (episode_start - task_start).clamp_min(0.0).unsqueeze(-1);
        Tensor::cat(&[images.to_kind(Kind::Float), done], -1)
    }

    /// Runs `T` steps from `state`; returns the outputs and the state after
    /// the last step. Resets happen at the start of each step: a task start
    /// empties everything, an episode start inside a task first consolidates
    /// the ending episode into the Hebbian memory, then empties the episodic
    /// memory (nothing is consolidated across a task end).
    pub fn forward(
        &self,
        inputs: &SequenceInputs,
        state: &RecurrentState,
    ) -> (SequenceOutput, RecurrentState) {
        self.forward_impl(inputs, state, false, None)
    }

    /// The weight-derived tensors of a forward pass over `n` env slots (the
    /// fused level weights, the stacked embedding weights), for acting
    /// many steps with unchanged weights: build under no-grad, pass to
    /// `act_prepared`, and build anew after the weights change.
    pub fn prepare(&self, n: i64, device: Device) -> Prepared<'_> {
        let levels: Vec<&BrimLevel> = [&self.world_model, &self.value_predictor, &self.controller]
            .into_iter()
            .flatten()
            .collect();
        let mut parts = vec![self.encoder.sar()];
        parts.extend(levels.iter().map(|l| l.embedding.sar()));
        let controller = self.controller.as_ref().map(|controller| {
            let kv_w = controller.cell.kv_weight(); // [kv, base + mem]
            let mem_dim = match (&self.memory, &self.cfg.brim) {
                (Some(_), Some(b)) => b.controller_out,
                _ => 0,
            };
            let base_dim = kv_w.size()[1] - mem_dim;
            let read_w = self.memory.as_ref().map(|_| {
                let w = kv_w.narrow(1, base_dim, mem_dim); // [kv, mem]
                let below = Tensor::zeros(
                    [levels.len() as i64 - 1, w.size()[0], mem_dim],
                    (Kind::Float, device),
                );
                Tensor::cat(&[below, w.unsqueeze(0)], 0) // [L, kv, mem]
            });
            ControllerKv {
                base_w: kv_w.narrow(1, 0, base_dim),
                read_w,
            }
        });
        Prepared {
            n,
            fused: (!levels.is_empty()).then(|| FusedLevels::new(&levels, n, device)),
            sar: SarBank::new(parts),
            controller,
            memory: self.memory.as_ref().map(Memory::maps),
        }
    }

    /// `forward`; with `exclusive`, memory tensors of `state` are updated in
    /// place (only `act` does this: under no-grad, on a state it replaces).
    /// Three phases: task inference, the BRIM levels with the memory, the
    /// policy's outputs.
    fn forward_impl(
        &self,
        inputs: &SequenceInputs,
        state: &RecurrentState,
        exclusive: bool,
        prepared: Option<&Prepared>,
    ) -> (SequenceOutput, RecurrentState) {
        let size = inputs.images.size();
        let (t_len, n) = (size[0], size[1]);
        let owned;
        let prep = match prepared {
            Some(p) if p.n == n => p,
            _ => {
                owned = self.prepare(n, inputs.images.device());
                &owned
            }
        };
        let steps = StepInputs::new(inputs);
        // The encoder's and every level's (s, a, r) embeddings in one go.
        let mut sar = prep
            .sar
            .forward(&steps.obs, &steps.prev_a, &steps.rew)
            .into_iter();
        let inference = self.task_inference(
            &sar.next().expect("encoder features"),
            inputs,
            &steps,
            &state.encoder,
        );
        let levels = self.levels(prep, sar, &inference, inputs, &steps, state, exclusive);
        let features = self.policy.features(
            &steps.obs,
            &inference.task_repr,
            levels.controller_out.as_ref(),
        );
        let (logits, values) = self.policy.forward(&features);
        let seq = |x: Tensor| {
            let last = x.size()[1];
            x.reshape([t_len, n, last])
        };
        let posterior = inference.posterior.as_ref();
        let output = SequenceOutput {
            logits: seq(logits),
            values: values.reshape([t_len, n]),
            encoder_hidden: seq(inference.hidden),
            latent_mean: posterior.map(|(mu, _)| seq(mu.shallow_clone())),
            latent_logvar: posterior.map(|(_, lv)| seq(lv.shallow_clone())),
            latent_sample: inference.sample.map(seq),
            world_model_out: levels.world_model_out.map(seq),
            value_predictor_out: levels.value_predictor_out.map(seq),
            controller_out: levels.controller_out.map(seq),
            memory_read: levels.memory_read.map(seq),
            memory_events: levels.memory_events,
            hebbian_attention: levels.hebbian_attention,
            hebbian_consolidations: levels.hebbian_consolidations,
        };
        let new_state = RecurrentState {
            encoder: inference.last,
            world_model: levels.world_model,
            value_predictor: levels.value_predictor,
            controller: levels.controller,
            memory: levels.memory,
        };
        (output, new_state)
    }

    /// Task inference: the encoder's GRU over the (s, a, r) gates `gi
    /// [T·N, 3H]` from the state `h0`, the posterior, its reparameterised
    /// sample and the detached belief, and what the policy conditions on.
    fn task_inference(
        &self,
        gi_features: &Tensor,
        inputs: &SequenceInputs,
        steps: &StepInputs,
        h0: &Tensor,
    ) -> TaskInference {
        let n = steps.n;
        let m = steps.obs.size()[0];
        let gi = self.encoder.input_gates(gi_features);
        let mut h = h0.shallow_clone();
        let mut hs = Vec::with_capacity(steps.task_flags.len());
        // Per-step views from one `split`: its backward is one concatenation,
        // where per-step `narrow`s would each materialise a full-size gradient.
        let gi_steps = gi.split(n, 0);
        for (t, gi_t) in gi_steps.iter().enumerate() {
            if steps.task_flags[t] {
                h = &h * steps.keep_task.get(t as i64).unsqueeze(1);
            }
            h = self.encoder.gru.step(gi_t, &h);
            hs.push(h.shallow_clone());
        }
        let hidden = Tensor::cat(&hs, 0); // [T·N, H]
        let posterior = self.encoder.posterior(&hidden);
        let sample = posterior.as_ref().map(|(mu, logvar)| {
            mu + (logvar * 0.5).exp() * inputs.latent_noise.reshape([m, self.encoder.latent()])
        });
        let belief = posterior
            .as_ref()
            .map(|(mu, logvar)| Tensor::cat(&[mu.detach(), logvar.detach()], 1));
        let task_repr = match self.cfg.policy_input {
            PolicyInput::Belief => belief
                .as_ref()
                .expect("VAE models have a belief")
                .shallow_clone(),
            // RL²'s recurrent core is trained by the policy loss itself.
            PolicyInput::RecurrentHidden => hidden.shallow_clone(),
        };
        TaskInference {
            hidden,
            last: h,
            posterior,
            sample,
            belief,
            task_repr,
        }
    }

    /// The BRIM levels, all present ones fused into one cell (one set of
    /// batched ops per step for every level), with the memory read and
    /// written inside the loop. Level l's top-down input is level l − 1's
    /// previous state, detached, so the levels can share one time loop; their
    /// bottom-up candidates are projected for all T here. `sar` holds the
    /// levels' (s, a, r) embeddings, in level order.
    #[allow(clippy::too_many_arguments)]
    fn levels(
        &self,
        prep: &Prepared,
        mut sar: impl Iterator<Item = Tensor>,
        inference: &TaskInference,
        inputs: &SequenceInputs,
        steps: &StepInputs,
        state: &RecurrentState,
        exclusive: bool,
    ) -> LevelOutputs {
        let (t_len, n) = (steps.task_flags.len() as i64, steps.n);
        let obs = &steps.obs;
        let (keep_task, task_flags) = (&steps.keep_task, &steps.task_flags);
        let (epi_end, epi_flags) = (&steps.epi_end, &steps.epi_flags);
        let (sample, belief) = (&inference.sample, &inference.belief);
        let (Some(controller), Some(fused), Some(ckv)) =
            (&self.controller, &prep.fused, &prep.controller)
        else {
            return LevelOutputs::default();
        };
        let belief = belief.as_ref().expect("BRIM models are VAEs");
        let mut x_kv = Vec::with_capacity(3);
        if let Some(level) = &self.world_model {
            let z = sample.as_ref().expect("BRIM models are VAEs").detach();
            let emb = level
                .embedding
                .from_sar(&sar.next().expect("level features"));
            let x1 = Tensor::cat(&[emb, z], 1);
            x_kv.push(level.cell.project_kv(&x1));
        }
        if let Some(level) = &self.value_predictor {
            let emb = level
                .embedding
                .from_sar(&sar.next().expect("level features"));
            let x1 = Tensor::cat(&[emb, belief.shallow_clone()], 1);
            x_kv.push(level.cell.project_kv(&x1));
        }
        // The controller's input is base ‖ memory readout; the readout
        // part of its key/value map is applied per step.
        let emb = controller
            .embedding
            .from_sar(&sar.next().expect("controller features"));
        let base = Tensor::cat(&[emb, belief.shallow_clone()], 1); // [T·N, in − mem]
        x_kv.push(base.linear::<Tensor>(&ckv.base_w, None));
        let h_levels: Vec<Tensor> = [
            &state.world_model,
            &state.value_predictor,
            &state.controller,
        ]
        .into_iter()
        .flatten()
        .map(Tensor::shallow_clone)
        .collect();
        let h0 = Tensor::cat(&h_levels, 0);
        let queries = self.memory.as_ref().map(|mem| mem.queries(obs, belief));
        let cx = StepContext {
            fused,
            maps: prep.memory.as_ref(),
            controller,
            x_kv: &Tensor::stack(&x_kv, 0),
            read_w: ckv.read_w.as_ref(),
            keep_task,
            task_flags,
            epi_flags,
            epi_end,
            n,
        };
        let mem_state = state.memory.as_ref().map(memory::MemoryState::shallow);
        // A learner recompute from a task start takes the two-pass route:
        // the memory's contents depend on past controller outputs only
        // through `detach`, so one no-grad pass fixes them and a second
        // pass reads the memory for all steps in a few batched calls.
        let fresh = task_flags.first().copied().unwrap_or(false)
            && inputs.task_start.get(0).min().double_value(&[]) == 1.0;
        let graph = inference.hidden.requires_grad();
        let two_pass = !exclusive && graph && fresh && self.memory.is_some();
        let pass = match (&self.memory, &queries) {
            (Some(mem), Some(q)) if two_pass => {
                // No graph is built in the first pass, so nothing holds the
                // memory's tensors for a backward: its writes go in place,
                // into a copy of the starting state.
                let first = tch::no_grad(|| {
                    let live = LiveMemory {
                        queries: q,
                        state: mem_state.as_ref().map(memory::MemoryState::deep_copy),
                        in_place: true,
                        record: true,
                        diagnose: false,
                    };
                    self.levels_loop(&cx, &h0, LoopMemory::Live(live))
                });
                let maps = prep.memory.as_ref().expect("maps of a model with a memory");
                let tokens =
                    self.memory_tokens((mem, maps), q, &first, &inputs.episode_start, t_len, n);
                let second = self.levels_loop(&cx, &h0, LoopMemory::Tokens(tokens));
                LevelsPass {
                    h: first.h.shallow_clone(),
                    values: first.values.as_ref().map(Tensor::shallow_clone),
                    memory: first.memory.as_ref().map(memory::MemoryState::shallow),
                    ..second
                }
            }
            (Some(_), Some(q)) => {
                // Acting owns its state; any other pass without a graph
                // (the learner's current-weights pass) writes in place
                // into a copy. Memory diagnostics only outside acting:
                // acting and recomputing never pay for them.
                let in_place = exclusive || !graph;
                let state = match (&mem_state, exclusive) {
                    (Some(ms), false) if in_place => Some(ms.deep_copy()),
                    _ => mem_state,
                };
                let live = LiveMemory {
                    queries: q,
                    state,
                    in_place,
                    record: false,
                    diagnose: !exclusive,
                };
                self.levels_loop(&cx, &h0, LoopMemory::Live(live))
            }
            _ => self.levels_loop(&cx, &h0, LoopMemory::None),
        };
        let units = controller.cell.units();
        // Outputs and states come in level order; absent levels have none.
        let mut outs = self.level_outputs(&cx, &pass).into_iter();
        let mut states = pass.h.split(units, 0).into_iter();
        let mut next_level = |present: bool| {
            if present {
                (states.next(), outs.next())
            } else {
                (None, None)
            }
        };
        let (world_model, world_model_out) = next_level(self.world_model.is_some());
        let (value_predictor, value_predictor_out) = next_level(self.value_predictor.is_some());
        let (controller_state, controller_out) = next_level(true);
        let memory_events = queries.as_ref().zip(pass.values).map(|(q, values)| {
            let k = q.epi_key.size()[1];
            MemoryEvents {
                keys: q.epi_key.reshape([t_len, n, k]),
                queries: q.epi_query.reshape([t_len, n, -1, k]),
                values: values.reshape([t_len, n, -1]),
            }
        });
        LevelOutputs {
            world_model_out,
            value_predictor_out,
            controller_out,
            memory_read: (!pass.reads.is_empty()).then(|| Tensor::cat(&pass.reads, 0)),
            memory_events,
            hebbian_attention: pass.hebb_attention,
            hebbian_consolidations: pass.consolidations,
            world_model,
            value_predictor,
            controller: controller_state,
            memory: pass.memory,
        }
    }

    /// Every fused level over all steps. Per step: task resets, then (with
    /// a live memory) the episode-end consolidation and resets and the
    /// memory read with the controller's previous state, or (with
    /// precomputed tokens) the combination of this step's readout tokens,
    /// then the fused cell step, then the live memory's write of o3. With a
    /// live memory and `record`, also returns the Hebbian events (for the
    /// second pass).
    fn levels_loop(&self, cx: &StepContext, h0: &Tensor, memory: LoopMemory) -> LevelsPass {
        let n = cx.n;
        let t_len = cx.task_flags.len();
        let fused = cx.fused;
        let units = cx.controller.cell.units();
        let lv = fused.levels();
        let ctrl = (lv - 1) * units;
        let hd = cx.controller.cell.unit_hidden();
        let kv = cx.x_kv.size()[2];
        // Batch innermost inside the loop (see `FusedLevels`): [L, kv, N]
        // candidates and [L·U, H, N] states per step.
        let x_steps = cx
            .x_kv
            .view([lv, t_len as i64, n, kv])
            .permute([1, 0, 3, 2])
            .contiguous()
            .unbind(0);
        let flat_controller = |h: &Tensor| h.narrow(0, ctrl, units).view([units * hd, n]).tr();
        let mut h = h0.transpose(1, 2).contiguous();
        let mut after = Vec::with_capacity(t_len);
        let mut outs = Vec::new();
        let mut reads = Vec::with_capacity(t_len);
        let mut written = Vec::new();
        let mut events = Vec::new();
        let mut hebb_attention = Vec::new();
        let mut consolidations = Vec::new();
        let mem = self.memory.as_ref().zip(cx.maps);
        let (mem, q_steps, mut mem_state, in_place, record, diagnose, tokens) = match memory {
            LoopMemory::Live(live) => (
                mem,
                Some(live.queries.split_steps(n)),
                live.state,
                live.in_place,
                live.record,
                live.diagnose,
                None,
            ),
            LoopMemory::Tokens(tokens) => (mem, None, None, false, false, false, Some(tokens)),
            LoopMemory::None => (None, None, None, false, false, false, None),
        };
        for ti in 0..t_len {
            let t = ti as i64;
            if cx.task_flags[ti] {
                h = &h * cx.keep_task.get(t).reshape([1, 1, -1]);
            }
            let h3 = flat_controller(&h);
            let read = match (mem, mem_state.as_mut(), q_steps.as_ref(), tokens.as_ref()) {
                (Some((mem, maps)), Some(ms), Some(q), _) => {
                    // One read-back per boundary step serves the consolidation
                    // and the in-place resets: resets only shrink `len`, so the
                    // span before them covers them. Where neither runs, the
                    // capacity stands in unused.
                    let boundary = cx.epi_flags[ti] || cx.task_flags[ti];
                    let needs_span =
                        (cx.epi_flags[ti] && mem.hebbian_enabled()) || (in_place && boundary);
                    let span = if needs_span {
                        mem.span(ms)
                    } else {
                        mem.capacity()
                    };
                    if cx.epi_flags[ti] {
                        let ending = cx.epi_end.get(t);
                        let consolidated = mem.consolidate(ms, &ending, span);
                        if let (true, Some((chosen, gate))) = (record, &consolidated) {
                            events.push(recorded_consolidation(chosen, gate, &ms.len, t, t_len));
                        }
                        if diagnose && consolidated.is_some() {
                            let dims = [1i64, 2];
                            consolidations.push(Tensor::stack(
                                &[
                                    ms.hebb.abs().amax(dims.as_slice(), false),
                                    ms.hebb
                                        .square()
                                        .sum_dim_intlist(dims.as_slice(), false, Kind::Float)
                                        .sqrt(),
                                    ending.shallow_clone(),
                                ],
                                0,
                            ));
                        }
                        let keep = 1.0 - &ending;
                        if in_place {
                            ms.reset_episode_in_place(&keep, span);
                        } else {
                            ms.reset_episode(&keep);
                        }
                    }
                    if cx.task_flags[ti] {
                        if record && t > 0 && mem.hebbian_enabled() {
                            let keep = host_floats(&cx.keep_task.get(t));
                            events.push(memory::HebbianEvent {
                                step: t,
                                chosen_steps: None,
                                gate: vec![0.0; keep.len()],
                                keep: Some(keep),
                            });
                        }
                        if in_place {
                            ms.reset_task_in_place(&cx.keep_task.get(t), span);
                        } else {
                            ms.reset_task(&cx.keep_task.get(t));
                        }
                    }
                    let r = mem.read(maps, ms, &q[ti], &h3, in_place);
                    if diagnose && mem.hebbian_enabled() {
                        // [N, heads, 1, S] → mean weight on the Hebbian token [N].
                        hebb_attention.push(r.token_attention.select(3, 1).mean_dim(
                            [1i64, 2].as_slice(),
                            false,
                            Kind::Float,
                        ));
                    }
                    Some(r.combined)
                }
                (Some((mem, maps)), _, _, Some(tok)) => {
                    Some(mem.combine_readouts_projected(maps, &h3, &tok.keys[ti], &tok.values[ti]))
                }
                _ => None,
            };
            let x_t = match (&read, cx.read_w) {
                (Some(m), Some(w)) => {
                    x_steps[ti].baddbmm(w, &m.tr().unsqueeze(0).expand([lv, -1, n], false), 1, 1)
                }
                _ => x_steps[ti].shallow_clone(),
            };
            if let Some(m) = read {
                reads.push(m);
            }
            h = fused.step(&x_t, &h).hidden;
            if let (Some((mem, maps)), Some(ms), Some(q)) =
                (mem, mem_state.as_mut(), q_steps.as_ref())
            {
                // The write needs this step's o3 now.
                let o3 = cx.controller.output(&flat_controller(&h));
                written.push(mem.write(maps, ms, &q[ti], &o3, in_place));
                outs.push(o3);
            }
            after.push(h.shallow_clone());
        }
        LevelsPass {
            h: h.transpose(1, 2).contiguous(),
            after,
            controller_outs: outs,
            reads,
            values: (!written.is_empty()).then(|| Tensor::cat(&written, 0)),
            memory: mem_state,
            events,
            hebb_attention: (!hebb_attention.is_empty()).then(|| Tensor::stack(&hebb_attention, 0)),
            consolidations: (!consolidations.is_empty()).then(|| Tensor::stack(&consolidations, 0)),
        }
    }

    /// Every level's outputs `[T·N, out]` of a pass, in level order, one call
    /// per level (the controller's come from the pass when a live memory
    /// needed them per step). Only the pass whose outputs are used pays.
    fn level_outputs(&self, cx: &StepContext, pass: &LevelsPass) -> Vec<Tensor> {
        let lv = cx.fused.levels();
        let units = cx.controller.cell.units();
        let hd = cx.controller.cell.unit_hidden();
        let (t_len, n) = (pass.after.len() as i64, cx.n);
        // [T, L·U, H, N] → [L, T·N, U·H].
        let flat = Tensor::stack(&pass.after, 0)
            .view([t_len, lv, units * hd, n])
            .permute([1, 0, 3, 2])
            .reshape([lv, t_len * n, units * hd]);
        let mut outs: Vec<Tensor> = [&self.world_model, &self.value_predictor]
            .into_iter()
            .flatten()
            .enumerate()
            .map(|(i, level)| level.output(&flat.get(i as i64)))
            .collect();
        outs.push(if pass.controller_outs.is_empty() {
            cx.controller.output(&flat.get(lv - 1))
        } else {
            Tensor::cat(&pass.controller_outs, 0)
        });
        outs
    }

    /// The second pass's memory readout tokens of every step, in batched
    /// calls from the first pass's (detached) controller outputs.
    fn memory_tokens(
        &self,
        (mem, maps): (&Memory, &memory::MemoryMaps),
        q: &memory::MemoryQueries,
        first: &LevelsPass,
        episode_start: &Tensor,
        t_len: i64,
        n: i64,
    ) -> ReadoutTokens {
        let o3_fixed = Tensor::cat(&first.controller_outs, 0); // [T·N, V]
        let (epi_values, hebb_values) = mem.encode_values(maps, &o3_fixed);
        let episode = episode_start.cumsum(0, Kind::Float).transpose(0, 1); // [N, T]
        let (ek, ev) = mem.episodic_tokens(maps, q, &epi_values, &episode, t_len, n);
        let (keys, values) = if mem.hebbian_enabled() {
            let (hk, hv) = mem.hebbian_tokens(maps, q, &hebb_values, &first.events, t_len, n);
            let steps = |a: &Tensor, b: &Tensor| {
                Tensor::stack(&[a.reshape([t_len, n, -1]), b.reshape([t_len, n, -1])], 2)
            };
            (steps(&ek, &hk), steps(&ev, &hv))
        } else {
            (ek.reshape([t_len, n, 1, -1]), ev.reshape([t_len, n, 1, -1]))
        };
        // [T, N, heads, S, d]: the tokens come projected by the combining
        // attention's key and value maps (`MemoryMaps`).
        let (keys, values) = (mem.split_heads(&keys), mem.split_heads(&values));
        ReadoutTokens {
            keys: keys.unbind(0),
            values: values.unbind(0),
        }
    }

    /// One step for `N` env slots under no-grad: samples (or, with `greedy`,
    /// takes the argmax of) the policy and advances `state`. `inputs` hold
    /// T = 1 step. Non-finite logits are an error, never a panic.
    pub fn act(
        &self,
        state: &mut RecurrentState,
        inputs: &SequenceInputs,
        greedy: bool,
    ) -> Result<ActOutput, ActError> {
        self.act_impl(state, inputs, greedy, None)
    }

    /// `act` with weight-derived tensors from `prepare` (built after the
    /// last weight change, for this batch size).
    pub fn act_prepared(
        &self,
        prepared: &Prepared,
        state: &mut RecurrentState,
        inputs: &SequenceInputs,
        greedy: bool,
    ) -> Result<ActOutput, ActError> {
        self.act_impl(state, inputs, greedy, Some(prepared))
    }

    fn act_impl(
        &self,
        state: &mut RecurrentState,
        inputs: &SequenceInputs,
        greedy: bool,
        prepared: Option<&Prepared>,
    ) -> Result<ActOutput, ActError> {
        tch::no_grad(|| {
            // The state's memory tensors are updated in place: they belong to
            // `state`, which is replaced by the result right after.
            let (output, new_state) = self.forward_impl(inputs, state, true, prepared);
            *state = new_state;
            let logits = output.logits.get(0); // [N, 7]
            let finite = logits.isfinite().all_dim(1, false);
            if !bool::try_from(finite.all()).unwrap_or(false) {
                let rows = Vec::<bool>::try_from(finite.to_device(Device::Cpu)).unwrap_or_default();
                let slots = rows
                    .iter()
                    .enumerate()
                    .filter(|(_, ok)| !**ok)
                    .map(|(i, _)| i)
                    .collect();
                return Err(ActError::NonFiniteLogits { slots });
            }
            let actions = if greedy {
                logits.argmax(1, false)
            } else {
                logits
                    .softmax(1, Kind::Float)
                    .multinomial(1, true)
                    .squeeze_dim(1)
            };
            let log_probs = action_log_probs(&logits, &actions);
            let entropy = policy_entropy(&logits);
            let values = output.values.get(0);
            Ok(ActOutput {
                actions,
                log_probs,
                entropy,
                values,
                output,
            })
        })
    }
}

/// What a forward pass derives from the weights alone (see
/// [`Model::prepare`]).
#[derive(Debug)]
pub struct Prepared<'m> {
    n: i64,
    sar: SarBank<'m>,
    fused: Option<FusedLevels>,
    controller: Option<ControllerKv>,
    memory: Option<memory::MemoryMaps>,
}

/// The controller's key/value map split into its base-input part and its
/// memory-readout part.
#[derive(Debug)]
struct ControllerKv {
    /// `[kv, base]`.
    base_w: Tensor,
    /// `[L, kv, mem]`, zero for the other levels.
    read_w: Option<Tensor>,
}

/// What the levels loop needs besides the memory.
struct StepContext<'a> {
    fused: &'a FusedLevels,
    /// The memory's composed maps (with a memory).
    maps: Option<&'a memory::MemoryMaps>,
    controller: &'a BrimLevel,
    /// `[L, T·N, key + value]` bottom-up candidates of every level (the
    /// controller's without its memory readout part).
    x_kv: &'a Tensor,
    /// `[L, key + value, mem]` the controller's map of the memory readout
    /// (zero for the other levels).
    read_w: Option<&'a Tensor>,
    keep_task: &'a Tensor,
    task_flags: &'a [bool],
    epi_flags: &'a [bool],
    epi_end: &'a Tensor,
    n: i64,
}

/// A sequence's inputs as the phases of a forward pass read them.
struct StepInputs {
    n: i64,
    /// `[T·N, 148]` observation vectors.
    obs: Tensor,
    /// `[T·N, 1]` previous actions and rewards as floats.
    prev_a: Tensor,
    rew: Tensor,
    /// `[T, N]` 0 where a task starts; per-step flags: any task start.
    keep_task: Tensor,
    task_flags: Vec<bool>,
    /// `[T, N]` 1 where an episode starts inside a task; per-step flags.
    epi_end: Tensor,
    epi_flags: Vec<bool>,
}

impl StepInputs {
    fn new(inputs: &SequenceInputs) -> StepInputs {
        let size = inputs.images.size();
        let (t_len, n) = (size[0], size[1]);
        let m = t_len * n;
        let obs =
            Model::observation_vector(&inputs.images, &inputs.episode_start, &inputs.task_start)
                .reshape([m, OBS_DIM]);
        let keep_task = 1.0 - &inputs.task_start;
        let epi_end = &inputs.episode_start * &keep_task;
        StepInputs {
            n,
            obs,
            prev_a: inputs.prev_actions.to_kind(Kind::Float).reshape([m, 1]),
            rew: inputs.rewards.to_kind(Kind::Float).reshape([m, 1]),
            task_flags: flags(&inputs.task_start),
            epi_flags: flags(&epi_end),
            keep_task,
            epi_end,
        }
    }
}

/// What task inference produces for the levels and the policy.
struct TaskInference {
    /// `[T·N, H]` encoder states after each step, and after the last `[N, H]`.
    hidden: Tensor,
    last: Tensor,
    /// `(μ, log σ²)` `[T·N, latent]` each (VAE models).
    posterior: Option<(Tensor, Tensor)>,
    /// The reparameterised sample (VAE models).
    sample: Option<Tensor>,
    /// The detached `μ ‖ log σ²` (VAE models).
    belief: Option<Tensor>,
    /// What the policy conditions on: the belief, or RL²'s hidden state.
    task_repr: Tensor,
}

/// The levels' outputs `[T·N, out]` and states after the last step (all
/// absent for a model without BRIM levels).
#[derive(Default)]
struct LevelOutputs {
    world_model_out: Option<Tensor>,
    value_predictor_out: Option<Tensor>,
    controller_out: Option<Tensor>,
    memory_read: Option<Tensor>,
    memory_events: Option<MemoryEvents>,
    hebbian_attention: Option<Tensor>,
    hebbian_consolidations: Option<Tensor>,
    world_model: Option<Tensor>,
    value_predictor: Option<Tensor>,
    controller: Option<Tensor>,
    memory: Option<memory::MemoryState>,
}

/// How the levels loop gets the controller's memory readouts.
enum LoopMemory<'a> {
    /// Read and write a live memory.
    Live(LiveMemory<'a>),
    /// Combine precomputed readout tokens (the second pass).
    Tokens(ReadoutTokens),
    /// No memory.
    None,
}

/// A live memory for one levels pass.
struct LiveMemory<'a> {
    queries: &'a memory::MemoryQueries,
    state: Option<memory::MemoryState>,
    /// Writes and reference counts update the state's tensors in place:
    /// only where no graph is built and no one else holds them.
    in_place: bool,
    /// Return the Hebbian consolidations as events (for the second pass).
    record: bool,
    /// Collect the memory diagnostics (Hebbian attention, matrix norms).
    diagnose: bool,
}

/// Per-step readout tokens (episodic, then Hebbian) as the combining
/// attention's per-head keys and values `[N, heads, S, d]`.
struct ReadoutTokens {
    keys: Vec<Tensor>,
    values: Vec<Tensor>,
}

/// What one levels pass produces.
struct LevelsPass {
    /// Fused unit states after the last step `[L·U, N, H]`.
    h: Tensor,
    /// Fused unit states after each step `[L·U, H, N]`.
    after: Vec<Tensor>,
    /// `[N, V]` controller outputs of each step (live memory only: its
    /// writes need them).
    controller_outs: Vec<Tensor>,
    reads: Vec<Tensor>,
    values: Option<Tensor>,
    memory: Option<memory::MemoryState>,
    events: Vec<memory::HebbianEvent>,
    /// `[T, N]` combining attention on the Hebbian token (diagnostic passes).
    hebb_attention: Option<Tensor>,
    /// `[E, 3, N]` max |W|, ‖W‖ and the gate after each consolidation step
    /// (diagnostic passes).
    consolidations: Option<Tensor>,
}

/// A consolidation at step `t` (slots `chosen [N, L]` of the envs with
/// `gate [N]` = 1, episodes `len [N]` long), as a Hebbian event over
/// sequence steps: slot i of an ending episode of length H_e is step
/// t − H_e + i.
fn recorded_consolidation(
    chosen: &Tensor,
    gate: &Tensor,
    len: &Tensor,
    t: i64,
    t_len: usize,
) -> memory::HebbianEvent {
    let cap = chosen.size()[1] as usize;
    let chosen_host = host_floats(&chosen.reshape([-1]));
    let len_host = host_floats(len);
    let gate = host_floats(gate);
    let mut steps = vec![0f32; gate.len() * t_len];
    for (env, &g) in gate.iter().enumerate() {
        if g == 0.0 {
            continue;
        }
        let start = t - len_host[env] as i64;
        for i in 0..cap {
            let step = start + i as i64;
            if chosen_host[env * cap + i] > 0.0 && (0..t_len as i64).contains(&step) {
                steps[env * t_len + step as usize] = 1.0;
            }
        }
    }
    memory::HebbianEvent {
        step: t,
        chosen_steps: Some(steps),
        gate,
        keep: None,
    }
}

/// A float tensor's values on the host.
fn host_floats(x: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(x.to_kind(Kind::Float).to_device(Device::Cpu)).expect("float tensor")
}

/// `log π(a)` from logits `[..., 7]` and int64 actions `[...]`.
pub fn action_log_probs(logits: &Tensor, actions: &Tensor) -> Tensor {
    logits
        .log_softmax(-1, Kind::Float)
        .gather(-1, &actions.unsqueeze(-1), false)
        .squeeze_dim(-1)
}

/// Entropy of the categorical policy from logits `[..., 7]`.
pub fn policy_entropy(logits: &Tensor) -> Tensor {
    let logp = logits.log_softmax(-1, Kind::Float);
    -(logp.exp() * &logp).sum_dim_intlist(-1, false, Kind::Float)
}

/// A `[T, N]` 0/1 tensor as per-step "any env set" flags (one transfer).
fn flags(mask: &Tensor) -> Vec<bool> {
    let any = mask
        .sum_dim_intlist(1, false, Kind::Float)
        .gt(0.0)
        .to_device(Device::Cpu);
    Vec::<bool>::try_from(any).expect("bool flags")
}
