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
//! controller, memory write; the value predictor and the world model only
//! need the previous step of the level below, so each runs in its own loop.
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

use brim::{BrimLevel, ProjectedInputs};
use encoder::Encoder;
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

/// `[U, N, H]` → `[N, U·H]`.
fn flat_units(h: &Tensor) -> Tensor {
    let n = h.size()[1];
    h.transpose(0, 1).reshape([n, -1])
}

/// The states before each step (after that step's task reset) of a level
/// whose states after each step are `after [T][U, N, H]`, flattened to
/// `[T·N, U·H]` for the next level's top-down input.
fn previous_states(initial: &Tensor, after: &[Tensor], keep_task: &Tensor) -> Tensor {
    let t_len = after.len();
    let mut prev = Vec::with_capacity(t_len);
    for t in 0..t_len {
        let h = if t == 0 { initial } else { &after[t - 1] };
        prev.push(flat_units(
            &(h * keep_task.get(t as i64).reshape([1, -1, 1])),
        ));
    }
    Tensor::cat(&prev, 0)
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
        self.forward_impl(inputs, state, false)
    }

    /// `forward`; with `exclusive`, memory tensors of `state` are updated in
    /// place (only `act` does this: under no-grad, on a state it replaces).
    fn forward_impl(
        &self,
        inputs: &SequenceInputs,
        state: &RecurrentState,
        exclusive: bool,
    ) -> (SequenceOutput, RecurrentState) {
        let size = inputs.images.size();
        let (t_len, n) = (size[0], size[1]);
        let m = t_len * n;
        let obs =
            Self::observation_vector(&inputs.images, &inputs.episode_start, &inputs.task_start)
                .reshape([m, OBS_DIM]);
        let prev_a = inputs.prev_actions.to_kind(Kind::Float).reshape([m, 1]);
        let rew = inputs.rewards.to_kind(Kind::Float).reshape([m, 1]);
        let keep_task = 1.0 - &inputs.task_start; // [T, N]
        let task_flags = flags(&inputs.task_start);
        let epi_end = &inputs.episode_start * &keep_task;
        let epi_flags = flags(&epi_end);

        // Task inference.
        let gi = self.encoder.input_gates(&obs, &prev_a, &rew);
        let mut h = state.encoder.shallow_clone();
        let mut hs = Vec::with_capacity(t_len as usize);
        // Per-step views from one `split`: its backward is one concatenation,
        // where per-step `narrow`s would each materialise a full-size gradient.
        let gi_steps = gi.split(n, 0);
        for t in 0..t_len {
            if task_flags[t as usize] {
                h = &h * keep_task.get(t).unsqueeze(1);
            }
            h = self.encoder.gru.step(&gi_steps[t as usize], &h);
            hs.push(h.shallow_clone());
        }
        let encoder_hidden = Tensor::cat(&hs, 0); // [T·N, H]
        let posterior = self.encoder.posterior(&encoder_hidden);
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
            PolicyInput::RecurrentHidden => encoder_hidden.shallow_clone(),
        };

        let mut new_state = RecurrentState {
            encoder: h,
            world_model: None,
            value_predictor: None,
            controller: None,
            memory: None,
        };

        // Level 1: the world model (no top-down input).
        let mut world_model_out = None;
        let mut prev_h1 = None;
        if let (Some(level), Some(h0)) = (&self.world_model, &state.world_model) {
            let z = sample.as_ref().expect("BRIM models are VAEs").detach();
            let x1 = Tensor::cat(&[level.embedding.forward(&obs, &prev_a, &rew), z], 1);
            let proj = level.cell.project(&level.candidates(&x1, None));
            let (after, out) = self.run_level(level, &proj, h0, &keep_task, &task_flags, n);
            prev_h1 = Some(previous_states(h0, &after, &keep_task).detach());
            new_state.world_model = after
                .last()
                .map(Tensor::shallow_clone)
                .or(Some(h0.shallow_clone()));
            world_model_out = Some(out);
        }

        // Level 2: the value predictor (top-down from the world model).
        let mut value_predictor_out = None;
        let mut prev_h2 = None;
        if let (Some(level), Some(h0)) = (&self.value_predictor, &state.value_predictor) {
            let belief = belief.as_ref().expect("BRIM models are VAEs");
            let x1 = Tensor::cat(
                &[
                    level.embedding.forward(&obs, &prev_a, &rew),
                    belief.shallow_clone(),
                ],
                1,
            );
            let td = prev_h1.as_ref().and_then(|low| level.top_down_input(low));
            let proj = level.cell.project(&level.candidates(&x1, td.as_ref()));
            let (after, out) = self.run_level(level, &proj, h0, &keep_task, &task_flags, n);
            prev_h2 = Some(previous_states(h0, &after, &keep_task).detach());
            new_state.value_predictor = after
                .last()
                .map(Tensor::shallow_clone)
                .or(Some(h0.shallow_clone()));
            value_predictor_out = Some(out);
        }

        // Level 3: the controller with the memory.
        let mut controller_out = None;
        let mut memory_read = None;
        let mut memory_events = None;
        if let (Some(level), Some(h0)) = (&self.controller, &state.controller) {
            let belief = belief.as_ref().expect("BRIM models are VAEs");
            let emb = level.embedding.forward(&obs, &prev_a, &rew);
            let base = Tensor::cat(&[emb, belief.shallow_clone()], 1); // [T·N, in − mem]
            let td = prev_h2.as_ref().and_then(|low| level.top_down_input(low));
            let queries = self.memory.as_ref().map(|mem| mem.queries(&obs, belief));
            let mem_state = state.memory.as_ref().map(memory::MemoryState::shallow);
            let steps = StepContext {
                level,
                base: &base,
                td: td.as_ref(),
                keep_task: &keep_task,
                task_flags: &task_flags,
                epi_flags: &epi_flags,
                epi_end: &epi_end,
                n,
            };
            // A learner recompute from a task start takes the two-pass route:
            // the memory's contents depend on past controller outputs only
            // through `detach`, so one no-grad pass fixes them and a second
            // pass reads the memory for all steps in a few batched calls.
            let fresh = task_flags.first().copied().unwrap_or(false)
                && inputs.task_start.get(0).min().double_value(&[]) == 1.0;
            let two_pass = !exclusive && gi.requires_grad() && fresh && self.memory.is_some();
            let pass = if two_pass {
                let first = tch::no_grad(|| {
                    self.controller_loop(&steps, queries.as_ref(), mem_state, h0, false, true)
                });
                self.controller_second_pass(
                    &steps,
                    queries.as_ref().expect("memory queries"),
                    &first,
                    h0,
                    &inputs.episode_start,
                )
            } else {
                self.controller_loop(&steps, queries.as_ref(), mem_state, h0, exclusive, false)
            };
            new_state.controller = Some(pass.h3);
            new_state.memory = pass.memory;
            controller_out = Some(Tensor::cat(&pass.outs, 0));
            if let (Some(q), Some(values)) = (&queries, pass.values) {
                let k = q.epi_key.size()[1];
                memory_events = Some(MemoryEvents {
                    keys: q.epi_key.reshape([t_len, n, k]),
                    queries: q.epi_query.reshape([t_len, n, -1, k]),
                    values: values.reshape([t_len, n, -1]),
                });
            }
            if !pass.reads.is_empty() {
                memory_read = Some(Tensor::cat(&pass.reads, 0));
            }
        }

        let features = self
            .policy
            .features(&obs, &task_repr, controller_out.as_ref());
        let (logits, values) = self.policy.forward(&features);
        let seq = |x: Tensor| {
            let last = x.size()[1];
            x.reshape([t_len, n, last])
        };
        let output = SequenceOutput {
            logits: seq(logits),
            values: values.reshape([t_len, n]),
            encoder_hidden: seq(encoder_hidden),
            latent_mean: posterior.as_ref().map(|(mu, _)| seq(mu.shallow_clone())),
            latent_logvar: posterior.as_ref().map(|(_, lv)| seq(lv.shallow_clone())),
            latent_sample: sample.map(seq),
            world_model_out: world_model_out.map(seq),
            value_predictor_out: value_predictor_out.map(seq),
            controller_out: controller_out.map(seq),
            memory_read: memory_read.map(seq),
            memory_events,
        };
        (output, new_state)
    }

    /// The controller and memory, step by step. With `record`, also returns
    /// the Hebbian events (for the second pass).
    fn controller_loop(
        &self,
        cx: &StepContext,
        queries: Option<&memory::MemoryQueries>,
        mut mem_state: Option<memory::MemoryState>,
        h0: &Tensor,
        exclusive: bool,
        record: bool,
    ) -> ControllerPass {
        let n = cx.n;
        let t_len = cx.task_flags.len() as i64;
        let mut h3 = h0.shallow_clone();
        let mut outs = Vec::with_capacity(t_len as usize);
        let mut reads = Vec::with_capacity(t_len as usize);
        let mut written = Vec::with_capacity(t_len as usize);
        let mut events = Vec::new();
        let base_steps = cx.base.split(n, 0);
        let td_steps = cx.td.map(|td| td.split(n, 0));
        let q_steps = queries.map(|q| q.split_steps(n));
        for t in 0..t_len {
            let ti = t as usize;
            if cx.task_flags[ti] {
                h3 = &h3 * cx.keep_task.get(t).reshape([1, -1, 1]);
            }
            let mut x1 = base_steps[ti].shallow_clone();
            if let (Some(mem), Some(ms), Some(q)) =
                (&self.memory, mem_state.as_mut(), q_steps.as_ref())
            {
                if cx.epi_flags[ti] {
                    let ending = cx.epi_end.get(t);
                    if record && mem.hebbian() {
                        events.push(recorded_consolidation(mem, ms, &ending, t, t_len));
                    }
                    mem.consolidate(ms, &ending);
                    ms.reset_episode(&(1.0 - &ending));
                }
                if cx.task_flags[ti] {
                    if record && t > 0 {
                        let keep = cx.keep_task.get(t);
                        events.push(memory::HebbianEvent {
                            step: t,
                            chosen_steps: None,
                            gate: keep.zeros_like(),
                            keep: Some(keep),
                        });
                    }
                    ms.reset_task(&cx.keep_task.get(t));
                }
                let read = mem.read(ms, &q[ti], &h3, exclusive);
                x1 = Tensor::cat(&[x1, read.combined.shallow_clone()], 1);
                reads.push(read.combined);
            }
            let td_t = td_steps.as_ref().map(|td| td[ti].shallow_clone());
            let proj = cx
                .level
                .cell
                .project(&cx.level.candidates(&x1, td_t.as_ref()));
            h3 = cx.level.cell.step(&proj, &h3).hidden;
            let o3 = cx.level.output(&h3);
            if let (Some(mem), Some(ms), Some(q)) =
                (&self.memory, mem_state.as_mut(), q_steps.as_ref())
            {
                written.push(mem.write(ms, &q[ti], &o3, exclusive));
            }
            outs.push(o3);
        }
        let values = (!written.is_empty()).then(|| Tensor::cat(&written, 0));
        ControllerPass {
            h3,
            outs,
            reads,
            values,
            memory: mem_state,
            events,
        }
    }

    /// The second pass of a recompute: memory readouts of every step in
    /// batched calls from the first pass's (detached) controller outputs, then
    /// the controller loop with the graph.
    fn controller_second_pass(
        &self,
        cx: &StepContext,
        q: &memory::MemoryQueries,
        first: &ControllerPass,
        h0: &Tensor,
        episode_start: &Tensor,
    ) -> ControllerPass {
        let mem = self.memory.as_ref().expect("memory");
        let n = cx.n;
        let t_len = cx.task_flags.len() as i64;
        let o3_fixed = Tensor::cat(&first.outs, 0); // [T·N, V], no graph
        let (epi_values, hebb_values) = mem.encode_values(&o3_fixed);
        let episode = episode_start.cumsum(0, Kind::Float).transpose(0, 1); // [N, T]
        let (ek, ev) = mem.episodic_tokens(q, &epi_values, &episode, t_len, n);
        let hebb = mem
            .hebbian()
            .then(|| mem.hebbian_tokens(q, &hebb_values, &first.events, t_len, n))
            .map(|(hk, hv)| (hk.split(n, 0), hv.split(n, 0)));
        let (ek_s, ev_s) = (ek.split(n, 0), ev.split(n, 0));
        let base_steps = cx.base.split(n, 0);
        let td_steps = cx.td.map(|td| td.split(n, 0));
        let mut h3 = h0.shallow_clone();
        let mut outs = Vec::with_capacity(t_len as usize);
        let mut reads = Vec::with_capacity(t_len as usize);
        for t in 0..t_len {
            if cx.task_flags[t as usize] {
                h3 = &h3 * cx.keep_task.get(t).reshape([1, -1, 1]);
            }
            let ti = t as usize;
            let (keys, values) = match &hebb {
                Some((hk, hv)) => (
                    Tensor::stack(&[ek_s[ti].shallow_clone(), hk[ti].shallow_clone()], 1),
                    Tensor::stack(&[ev_s[ti].shallow_clone(), hv[ti].shallow_clone()], 1),
                ),
                None => (ek_s[ti].unsqueeze(1), ev_s[ti].unsqueeze(1)),
            };
            let m = mem.combine_readouts(&h3, &keys, &values);
            let x1 = Tensor::cat(&[base_steps[ti].shallow_clone(), m.shallow_clone()], 1);
            reads.push(m);
            let td_t = td_steps.as_ref().map(|td| td[ti].shallow_clone());
            let proj = cx
                .level
                .cell
                .project(&cx.level.candidates(&x1, td_t.as_ref()));
            h3 = cx.level.cell.step(&proj, &h3).hidden;
            outs.push(cx.level.output(&h3));
        }
        ControllerPass {
            h3: first.h3.shallow_clone(),
            outs,
            reads,
            values: Some(epi_values),
            memory: first.memory.as_ref().map(memory::MemoryState::shallow),
            events: Vec::new(),
        }
    }

    /// Runs one level over all steps; returns the states after each step and
    /// the outputs `[T·N, out]`.
    fn run_level(
        &self,
        level: &BrimLevel,
        proj: &ProjectedInputs,
        h0: &Tensor,
        keep_task: &Tensor,
        task_flags: &[bool],
        n: i64,
    ) -> (Vec<Tensor>, Tensor) {
        let t_len = task_flags.len();
        let mut h = h0.shallow_clone();
        let mut after = Vec::with_capacity(t_len);
        let (keys, values) = (proj.keys.split(n, 0), proj.values.split(n, 0));
        for (t, &task_start) in task_flags.iter().enumerate() {
            if task_start {
                h = &h * keep_task.get(t as i64).reshape([1, -1, 1]);
            }
            let inputs = ProjectedInputs {
                keys: keys[t].shallow_clone(),
                values: values[t].shallow_clone(),
            };
            h = level.cell.step(&inputs, &h).hidden;
            after.push(h.shallow_clone());
        }
        // [T, U, N, H] → [U, T·N, H] for one output call.
        let stacked = Tensor::stack(&after, 0).permute([1, 0, 2, 3]).reshape([
            level.cell.units(),
            -1,
            level.cell.unit_hidden(),
        ]);
        (after, level.output(&stacked))
    }

    /// One step for `N` env slots under no-grad: samples (or, with `greedy`,
    /// takes the argmax of) the policy and advances `state`. `inputs` hold
    /// T = 1 step.
    pub fn act(
        &self,
        state: &mut RecurrentState,
        inputs: &SequenceInputs,
        greedy: bool,
    ) -> ActOutput {
        tch::no_grad(|| {
            // The state's memory tensors are updated in place: they belong to
            // `state`, which is replaced by the result right after.
            let (output, new_state) = self.forward_impl(inputs, state, true);
            *state = new_state;
            let logits = output.logits.get(0); // [N, 7]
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
            ActOutput {
                actions,
                log_probs,
                entropy,
                values,
                output,
            }
        })
    }
}

/// What the controller loop needs besides the memory.
struct StepContext<'a> {
    level: &'a BrimLevel,
    base: &'a Tensor,
    td: Option<&'a Tensor>,
    keep_task: &'a Tensor,
    task_flags: &'a [bool],
    epi_flags: &'a [bool],
    epi_end: &'a Tensor,
    n: i64,
}

/// What one controller pass produces.
struct ControllerPass {
    h3: Tensor,
    outs: Vec<Tensor>,
    reads: Vec<Tensor>,
    values: Option<Tensor>,
    memory: Option<memory::MemoryState>,
    events: Vec<memory::HebbianEvent>,
}

/// The consolidation about to happen at step `t`, as a Hebbian event over
/// sequence steps: slot i of an ending episode of length H_e is step t − H_e + i.
fn recorded_consolidation(
    mem: &Memory,
    ms: &memory::MemoryState,
    ending: &Tensor,
    t: i64,
    t_len: i64,
) -> memory::HebbianEvent {
    let chosen = mem.consolidation_mask(ms); // [N, L]
    let n = chosen.size()[0];
    let cap = chosen.size()[1];
    let chosen_host =
        Vec::<f32>::try_from(chosen.reshape([-1]).to_device(Device::Cpu)).expect("mask");
    let len_host = Vec::<f32>::try_from(ms.len.to_device(Device::Cpu)).expect("len");
    let gate_host =
        Vec::<f32>::try_from((ending * ms.len.gt(0.0).to_kind(Kind::Float)).to_device(Device::Cpu))
            .expect("gate");
    let mut steps = vec![0f32; (n * t_len) as usize];
    for env in 0..n as usize {
        if gate_host[env] == 0.0 {
            continue;
        }
        let start = t - len_host[env] as i64;
        for i in 0..cap as usize {
            let step = start + i as i64;
            if chosen_host[env * cap as usize + i] > 0.0 && (0..t_len).contains(&step) {
                steps[env * t_len as usize + step as usize] = 1.0;
            }
        }
    }
    let device = ending.device();
    memory::HebbianEvent {
        step: t,
        chosen_steps: Some(
            Tensor::from_slice(&steps)
                .reshape([n, t_len])
                .to_device(device),
        ),
        gate: Tensor::from_slice(&gate_host).to_device(device),
        keep: None,
    }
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
