//! The agent's memory: an episodic slot memory (one slot per step, multi-head
//! read, per-episode reference times, consolidation of the most referenced
//! slots), a Hebbian associative memory with learned meta-parameters, and the
//! attention that combines both readouts with the controller state as query.
//!
//! Every per-env difference (how many slots are filled, whether the Hebbian
//! matrix was written in this task) is a mask, so the whole batch runs in the
//! same few calls and an empty memory gives the empty readout for that env
//! only (bimrl-spec.md D7).

use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

use super::config::{MemoryConfig, ModelConfig, OBS_DIM};
use super::layers::{linear, linear_no_bias, Affine, LinearStack, RunningNorm};

/// Per-env memory state. Slot `i` of an env holds what it wrote at step `i`
/// of the current episode; `len` counts the filled slots.
#[derive(Debug)]
pub struct MemoryState {
    /// `[N, L, K]` episodic keys.
    pub epi_keys: Tensor,
    /// `[N, L, V]` episodic values.
    pub epi_values: Tensor,
    /// `[N, L, K]` Hebbian-encoded keys, for consolidation.
    pub hebb_keys: Tensor,
    /// `[N, L, V]` Hebbian-encoded values, for consolidation.
    pub hebb_values: Tensor,
    /// `[N, L]`: attention each slot received this episode (mean over heads).
    pub refs: Tensor,
    /// `[N]`: slots written this episode (float).
    pub len: Tensor,
    /// `[N, K, V]`: the Hebbian matrix.
    pub hebb: Tensor,
    /// `[N]`: 1 once the Hebbian matrix was written in this task.
    pub hebb_written: Tensor,
}

impl MemoryState {
    /// Empty memories for `n` envs.
    pub fn zeros(cfg: &ModelConfig, n: i64, device: tch::Device) -> MemoryState {
        let m = cfg.memory.as_ref().expect("memory config");
        let (k, v) = (cfg.memory_key_size(), value_size(cfg));
        let opts = (Kind::Float, device);
        MemoryState {
            epi_keys: Tensor::zeros([n, m.capacity, k], opts),
            epi_values: Tensor::zeros([n, m.capacity, v], opts),
            hebb_keys: Tensor::zeros([n, m.capacity, k], opts),
            hebb_values: Tensor::zeros([n, m.capacity, v], opts),
            refs: Tensor::zeros([n, m.capacity], opts),
            len: Tensor::zeros([n], opts),
            hebb: Tensor::zeros([n, k, v], opts),
            hebb_written: Tensor::zeros([n], opts),
        }
    }

    /// Keeps envs where `keep [N]` is 1 and empties the episodic part of the others.
    pub fn reset_episode(&mut self, keep: &Tensor) {
        let k3 = keep.reshape([-1, 1, 1]);
        self.epi_keys = &self.epi_keys * &k3;
        self.epi_values = &self.epi_values * &k3;
        self.hebb_keys = &self.hebb_keys * &k3;
        self.hebb_values = &self.hebb_values * &k3;
        self.refs = &self.refs * keep.reshape([-1, 1]);
        self.len = &self.len * keep;
    }

    /// Keeps envs where `keep [N]` is 1 and empties everything of the others.
    pub fn reset_task(&mut self, keep: &Tensor) {
        self.reset_episode(keep);
        self.hebb = &self.hebb * keep.reshape([-1, 1, 1]);
        self.hebb_written = &self.hebb_written * keep;
    }

    /// `reset_episode` in place, touching only the first `span` slots: for
    /// a state no one else holds, in a pass without a graph. Every slot at
    /// or past an env's `len` is zero (writes go to slot `len`, resets zero
    /// the rest), so with `span` at least the longest `len` this equals the
    /// full reset without rewriting the capacity's empty tail each time.
    pub fn reset_episode_in_place(&mut self, keep: &Tensor, span: i64) {
        let k3 = keep.reshape([-1, 1, 1]);
        for t in [
            &mut self.epi_keys,
            &mut self.epi_values,
            &mut self.hebb_keys,
            &mut self.hebb_values,
        ] {
            let _ = t.narrow(1, 0, span).g_mul_(&k3);
        }
        let _ = self.refs.narrow(1, 0, span).g_mul_(&keep.reshape([-1, 1]));
        let _ = self.len.g_mul_(keep);
    }

    /// `reset_task` in place (as `reset_episode_in_place`).
    pub fn reset_task_in_place(&mut self, keep: &Tensor, span: i64) {
        self.reset_episode_in_place(keep, span);
        let _ = self.hebb.g_mul_(&keep.reshape([-1, 1, 1]));
        let _ = self.hebb_written.g_mul_(keep);
    }

    /// A copy sharing the tensors.
    pub fn shallow(&self) -> MemoryState {
        MemoryState {
            epi_keys: self.epi_keys.shallow_clone(),
            epi_values: self.epi_values.shallow_clone(),
            hebb_keys: self.hebb_keys.shallow_clone(),
            hebb_values: self.hebb_values.shallow_clone(),
            refs: self.refs.shallow_clone(),
            len: self.len.shallow_clone(),
            hebb: self.hebb.shallow_clone(),
            hebb_written: self.hebb_written.shallow_clone(),
        }
    }

    /// A copy with tensors of its own (for passes that write in place).
    pub fn deep_copy(&self) -> MemoryState {
        MemoryState {
            epi_keys: self.epi_keys.copy(),
            epi_values: self.epi_values.copy(),
            hebb_keys: self.hebb_keys.copy(),
            hebb_values: self.hebb_values.copy(),
            refs: self.refs.copy(),
            len: self.len.copy(),
            hebb: self.hebb.copy(),
            hebb_written: self.hebb_written.copy(),
        }
    }

    /// A copy cut off from the autograd graph.
    pub fn detach(&self) -> MemoryState {
        MemoryState {
            epi_keys: self.epi_keys.detach(),
            epi_values: self.epi_values.detach(),
            hebb_keys: self.hebb_keys.detach(),
            hebb_values: self.hebb_values.detach(),
            refs: self.refs.detach(),
            len: self.len.detach(),
            hebb: self.hebb.detach(),
            hebb_written: self.hebb_written.detach(),
        }
    }
}

fn value_size(cfg: &ModelConfig) -> i64 {
    cfg.brim.as_ref().map_or(0, |b| b.controller_out)
}

/// The non-recurrent memory inputs of one or more steps, computed from the
/// observation and the belief alone (so a whole sequence is done at once).
pub struct MemoryQueries {
    /// `[N, K]` episodic write key.
    pub epi_key: Tensor,
    /// `[N, heads, K]` episodic read queries.
    pub epi_query: Tensor,
    /// `[N, K]` Hebbian write key (after ReLU; normalised when consolidated).
    pub hebb_key: Tensor,
    /// `[N, K]` Hebbian read query (after ReLU, z-normalised with the key
    /// statistics).
    pub hebb_query: Tensor,
}

impl MemoryQueries {
    /// Per-step views of queries computed for a flattened `[T·N]` batch
    /// (one `split` per tensor: cheap to differentiate through).
    pub fn split_steps(&self, n: i64) -> Vec<MemoryQueries> {
        let parts = [
            &self.epi_key,
            &self.epi_query,
            &self.hebb_key,
            &self.hebb_query,
        ]
        .map(|t| t.split(n, 0));
        let [ek, eq, hk, hq] = parts;
        ek.into_iter()
            .zip(eq)
            .zip(hk)
            .zip(hq)
            .map(
                |(((epi_key, epi_query), hebb_key), hebb_query)| MemoryQueries {
                    epi_key,
                    epi_query,
                    hebb_key,
                    hebb_query,
                },
            )
            .collect()
    }

    /// Rows `t*n .. (t+1)*n` of queries computed for a flattened `[T·N]` batch.
    pub fn step(&self, t: i64, n: i64) -> MemoryQueries {
        MemoryQueries {
            epi_key: self.epi_key.narrow(0, t * n, n),
            epi_query: self.epi_query.narrow(0, t * n, n),
            hebb_key: self.hebb_key.narrow(0, t * n, n),
            hebb_query: self.hebb_query.narrow(0, t * n, n),
        }
    }
}

/// What a read returns.
pub struct MemoryRead {
    /// `[N, V]` combined readout m_t (the controller's memory input).
    pub combined: Tensor,
    /// `[N, heads, span]` episodic attention over the leading slots that
    /// any env has filled (`Memory::span`; zeros for an env's unfilled ones).
    pub attention: Tensor,
    /// `[N, heads, 1, S]` the combining attention on each readout token
    /// (episodic, then Hebbian).
    pub token_attention: Tensor,
}

/// The episodic memory's layers (VarStore path `episodic/`): the write
/// key from (observation, belief), the value encoder of controller outputs,
/// the multi-head read queries, and the read-out into a key/value token.
#[derive(Debug)]
pub struct Episodic {
    state: nn::Linear,
    key: LinearStack,
    value: LinearStack,
    query: LinearStack,
    query_heads: nn::Linear,
    aggregate: nn::Linear,
    read_key: LinearStack,
    read_value: LinearStack,
}

/// The Hebbian memory's layers and meta-parameters (VarStore path
/// `hebbian/`): write key and value encoders, the read query, the read-out,
/// the rule's rates and the running statistics of keys and values.
#[derive(Debug)]
pub struct Hebbian {
    state: nn::Linear,
    key: LinearStack,
    value: LinearStack,
    query: LinearStack,
    query_out: nn::Linear,
    aggregate: nn::Linear,
    read_key: LinearStack,
    read_value: LinearStack,
    /// γ₊ meta-parameters `[K, V]`, used raw (bimrl-spec.md D17).
    pub a: Tensor,
    /// γ₋ meta-parameters `[V, V]`, used raw.
    pub b: Tensor,
    /// Running statistics of the Hebbian keys (z-normalised before C = KᵀV,
    /// R = KᵀK and for the read query); moved only by the learner.
    pub key_norm: RunningNorm,
    /// Running statistics of the Hebbian values (normalised before C; the
    /// readout is de-normalised with them).
    pub value_norm: RunningNorm,
}

/// The attention that combines the readout tokens with the controller's
/// previous state as query (VarStore path `combine/`).
#[derive(Debug)]
pub struct Combine {
    query1: nn::Linear,
    query2: nn::Linear,
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    out: nn::Linear,
}

/// What a part's write key and read query see: its projection `state` of the
/// observation `[M, 148]` beside the detached belief `[M, 2·latent]`.
fn key_input(state: &nn::Linear, obs: &Tensor, belief: &Tensor) -> Tensor {
    Tensor::cat(&[state.forward(obs), belief.shallow_clone()], 1)
}

/// The memory's chains of linear layers without activations between them,
/// each composed into one affine map: a live memory step (and acting) pays
/// one `linear` per chain instead of one per layer, and the second pass of a
/// recompute one per step for the combining query instead of three.
#[derive(Debug)]
pub struct MemoryMaps {
    /// The controller's flattened state → the combining attention's query
    /// (`query1`, `query2`, `q`).
    query: Affine,
    /// The episodic heads' readout `[.., heads·V]` → the token's key ‖ value,
    /// each already through the combining attention's `k` or `v`.
    epi_tokens: Affine,
    /// The de-normalised Hebbian readout `[.., V]` → the token's key ‖ value.
    hebb_tokens: Affine,
    /// A controller output → the episodic value ‖ the Hebbian value (before
    /// the latter's final ReLU).
    values: Affine,
}

/// The memory module: its three parts and the sizes they share.
#[derive(Debug)]
pub struct Memory {
    cfg: MemoryConfig,
    key_size: i64,
    value_size: i64,
    episodic: Episodic,
    /// The Hebbian part (its meta-parameters and norms are read by the
    /// learner's regulariser and normaliser updates).
    pub hebbian: Hebbian,
    combine: Combine,
}

impl Memory {
    /// Built from the model config (which must have `memory` and `brim`).
    pub fn new(path: nn::Path, cfg: &ModelConfig) -> Memory {
        let m = cfg.memory.clone().expect("memory config");
        let k = cfg.memory_key_size();
        let v = value_size(cfg);
        let hid = m.stack_hidden;
        let controller_flat = cfg.brim.as_ref().map_or(0, |b| b.units * b.unit_hidden);
        let epi = &path / "episodic";
        let heb = &path / "hebbian";
        let comb = &path / "combine";
        Memory {
            key_size: k,
            value_size: v,
            // Created in this order (episodic, Hebbian, combining), which
            // fixes the initialisation draws.
            episodic: Episodic {
                state: linear(&epi / "state", OBS_DIM, m.state_key, 1.0),
                key: LinearStack::new(&epi / "key", &[k, hid, k, hid, k], false),
                value: LinearStack::new(&epi / "value", &[v, hid, v, hid, v], false),
                query: LinearStack::new(&epi / "query", &[k, hid, hid, k], false),
                query_heads: linear(&epi / "query_heads", k, m.read_heads * k, 1.0),
                aggregate: linear(&epi / "aggregate", m.read_heads * v, v, 1.0),
                read_key: LinearStack::new(&epi / "read_key", &[v, hid, v], false),
                read_value: LinearStack::new(&epi / "read_value", &[v, hid, v], false),
            },
            hebbian: Hebbian {
                state: linear(&heb / "state", OBS_DIM, m.state_key, 1.0),
                key: LinearStack::new(&heb / "key", &[k, hid, hid, k], true),
                value: LinearStack::new(&heb / "value", &[v, hid, hid, v], true),
                query: LinearStack::new(&heb / "query", &[k, hid, hid, k], false),
                query_out: linear(&heb / "query_out", k, k, 1.0),
                aggregate: linear(&heb / "aggregate", v, v, 1.0),
                read_key: LinearStack::new(&heb / "read_key", &[v, hid, v], false),
                read_value: LinearStack::new(&heb / "read_value", &[v, hid, v], false),
                a: heb.set_group(super::GROUP_HEBB_META).var(
                    "meta_a",
                    &[k, v],
                    Init::Randn {
                        mean: 0.0,
                        stdev: 0.01,
                    },
                ),
                b: heb.set_group(super::GROUP_HEBB_META).var(
                    "meta_b",
                    &[v, v],
                    Init::Randn {
                        mean: 0.0,
                        stdev: 0.01,
                    },
                ),
                key_norm: RunningNorm::new(&heb / "key_norm", k),
                value_norm: RunningNorm::new(&heb / "value_norm", v),
            },
            combine: Combine {
                query1: linear(&comb / "query1", controller_flat, controller_flat, 1.0),
                query2: linear(&comb / "query2", controller_flat, v, 1.0),
                q: linear_no_bias(&comb / "q", v, v),
                k: linear_no_bias(&comb / "k", v, v),
                v: linear_no_bias(&comb / "v", v, v),
                out: linear_no_bias(&comb / "out", v, v),
            },
            cfg: m,
        }
    }

    /// Write keys and read queries from `obs [M, 148]` and the detached
    /// belief `[M, 2·latent]`.
    pub fn queries(&self, obs: &Tensor, belief: &Tensor) -> MemoryQueries {
        let m = obs.size()[0];
        let epi_in = key_input(&self.episodic.state, obs, belief);
        let hebb_in = key_input(&self.hebbian.state, obs, belief);
        MemoryQueries {
            epi_key: self.episodic.key.forward(&epi_in),
            epi_query: self
                .episodic
                .query_heads
                .forward(&self.episodic.query.forward(&epi_in))
                .reshape([m, self.cfg.read_heads, self.key_size]),
            hebb_key: self.hebbian.key.forward(&hebb_in),
            hebb_query: self.hebbian.key_norm.forward(
                &self
                    .hebbian
                    .query_out
                    .forward(&self.hebbian.query.forward(&hebb_in))
                    .relu(),
            ),
        }
    }

    /// `[N, span]` 1 for the filled slots among the first `span`.
    fn filled_to(&self, state: &MemoryState, span: i64) -> Tensor {
        let slots = Tensor::arange(span, (Kind::Float, state.len.device()));
        slots
            .unsqueeze(0)
            .lt_tensor(&state.len.unsqueeze(1))
            .to_kind(Kind::Float)
    }

    /// How many leading slots a step's reads, consolidation and resets
    /// must cover: on the CPU the longest filled episode of the batch (at
    /// least 1), read back from `len`; elsewhere the capacity, where that
    /// read would stall the device every step. Slots past it are empty in
    /// every env, so work on them is masked out anyway — and that work is
    /// most of a late-training step: episodes of ~20 steps in a capacity of
    /// 270 on KeyCorridorS3 (docs/performance.md, 'The memory's span').
    pub fn span(&self, state: &MemoryState) -> i64 {
        let cap = self.cfg.capacity;
        if state.len.device() != tch::Device::Cpu {
            return cap;
        }
        let longest = state.len.max().double_value(&[]);
        (longest.ceil() as i64).clamp(1, cap)
    }

    /// Reads both memories with this step's queries and combines the
    /// readouts with the controller's previous state, flattened
    /// `controller [N, U·H]`, as query. Adds the episodic attention to the reference counters.
    pub fn read(
        &self,
        maps: &MemoryMaps,
        state: &mut MemoryState,
        q: &MemoryQueries,
        controller: &Tensor,
        in_place: bool,
    ) -> MemoryRead {
        let n = q.epi_key.size()[0];
        let k = self.key_size;
        let span = self.span(state);
        let keys = state.epi_keys.narrow(1, 0, span);
        let values = state.epi_values.narrow(1, 0, span);
        let filled = self.filled_to(state, span).unsqueeze(1); // [N, 1, span]
        let scores = q.epi_query.bmm(&keys.transpose(1, 2)) * (1.0 / (k as f64).sqrt());
        let scores = scores.masked_fill(&filled.eq(0.0), -1e9);
        // Unfilled slots get exactly 0; an empty memory gives all zeros.
        let attention = scores.softmax(2, Kind::Float) * &filled;
        let heads = attention.bmm(&values).reshape([n, -1]);
        // Each token already projected to the combining attention's keys and
        // values (aggregate, read-out and projection composed).
        let epi = maps.epi_tokens.forward(&heads).chunk(2, 1);
        let referenced = attention.mean_dim(1, false, Kind::Float).detach();
        if in_place {
            let _ = state.refs.narrow(1, 0, span).g_add_(&referenced);
        } else {
            let cap = self.cfg.capacity;
            let head = state.refs.narrow(1, 0, span) + referenced;
            state.refs = if span == cap {
                head
            } else {
                Tensor::cat(&[head, state.refs.narrow(1, span, cap - span)], 1)
            };
        }

        let mut tokens_k = vec![epi[0].shallow_clone()];
        let mut tokens_v = vec![epi[1].shallow_clone()];
        if self.cfg.hebbian {
            let raw = q.hebb_query.unsqueeze(1).bmm(&state.hebb).squeeze_dim(1);
            let written = state.hebb_written.unsqueeze(1);
            let hebb = (maps
                .hebb_tokens
                .forward(&self.hebbian.value_norm.denormalize(&raw))
                * written)
                .chunk(2, 1);
            tokens_k.push(hebb[0].shallow_clone());
            tokens_v.push(hebb[1].shallow_clone());
        }
        let keys = self.split_heads(&Tensor::stack(&tokens_k, 1)); // [N, heads, S, d]
        let values = self.split_heads(&Tensor::stack(&tokens_v, 1));
        let (combined, token_attention) =
            self.combine_projected(&maps.query.forward(controller), &keys, &values);
        MemoryRead {
            combined,
            attention,
            token_attention,
        }
    }

    /// Episodic readout tokens of every step of a sequence at once: each
    /// step's queries attend over the earlier steps of its own episode (what
    /// the step-by-step memory would hold), given every step's write key and
    /// encoded value. `episode [N, T]` holds episode ids. Returns `(key,
    /// value)` tokens `[T·N, V]` (time-major rows), already through the
    /// combining attention's key and value maps. Exact only for a
    /// sequence that starts at a task start (empty memory).
    pub fn episodic_tokens(
        &self,
        maps: &MemoryMaps,
        q: &MemoryQueries,
        values: &Tensor,
        episode: &Tensor,
        t_len: i64,
        n: i64,
    ) -> (Tensor, Tensor) {
        let (k, v) = (self.key_size, self.value_size);
        let heads = self.cfg.read_heads;
        let cap = self.cfg.capacity;
        let queries = q
            .epi_query
            .reshape([t_len, n, heads, k])
            .permute([1, 0, 2, 3]); // [N, T, H, K]
        let keys = q.epi_key.reshape([t_len, n, k]).transpose(0, 1); // [N, T, K]
        let vals = values.reshape([t_len, n, v]).transpose(0, 1); // [N, T, V]
        let device = values.device();
        let mut outs = Vec::new();
        let mut c0 = 0;
        while c0 < t_len {
            let c = cap.min(t_len - c0);
            let w0 = (c0 - cap).max(0);
            let w = c0 + c - w0;
            let qc = queries.narrow(1, c0, c).reshape([n, c * heads, k]);
            let kw = keys.narrow(1, w0, w);
            let vw = vals.narrow(1, w0, w);
            let same = episode
                .narrow(1, c0, c)
                .unsqueeze(2)
                .eq_tensor(&episode.narrow(1, w0, w).unsqueeze(1));
            let tq = Tensor::arange_start(c0, c0 + c, (Kind::Int64, device)).unsqueeze(1);
            let tk = Tensor::arange_start(w0, w0 + w, (Kind::Int64, device)).unsqueeze(0);
            let visible = same
                .logical_and(&tk.lt_tensor(&tq).unsqueeze(0))
                .to_kind(Kind::Float); // [N, c, w]
            let visible = visible
                .unsqueeze(2)
                .expand([n, c, heads, w], false)
                .reshape([n, c * heads, w]);
            let scores = qc.bmm(&kw.transpose(1, 2)) * (1.0 / (k as f64).sqrt());
            let att = scores
                .masked_fill(&visible.eq(0.0), -1e9)
                .softmax(2, Kind::Float)
                * &visible;
            outs.push(att.bmm(&vw).reshape([n, c, heads * v]));
            c0 += c;
        }
        let heads_out = Tensor::cat(&outs, 1)
            .transpose(0, 1)
            .reshape([t_len * n, heads * v]);
        let tokens = maps.epi_tokens.forward(&heads_out).chunk(2, 1);
        (tokens[0].shallow_clone(), tokens[1].shallow_clone())
    }

    /// Hebbian readout tokens of every step at once. Each env's Hebbian
    /// matrix starts empty and changes only at its own `events` (a
    /// consolidation of the listed steps, or a task reset), and every step
    /// reads the matrix in force at its start. `hebb_values [T·N, V]` are
    /// the encoded values of every step. Returns `(key, value)` tokens
    /// `[T·N, V]`, already through the combining attention's maps.
    ///
    /// The events are replayed by rank, not by step: round j applies every
    /// env's j-th event at once, so a batch pays a few rounds (an env has
    /// one event per episode end) however its envs' episode ends are spread
    /// over time, where a replay step by step paid one update per distinct
    /// step. An env untouched in a round keeps its matrix exactly (its gate
    /// is 0 and its keep factor 1), as it did in the step-by-step replay.
    pub fn hebbian_tokens(
        &self,
        maps: &MemoryMaps,
        q: &MemoryQueries,
        hebb_values: &Tensor,
        events: &[HebbianEvent],
        t_len: i64,
        n: i64,
    ) -> (Tensor, Tensor) {
        let (k, v) = (self.key_size, self.value_size);
        let device = hebb_values.device();
        let keys = q.hebb_key.reshape([t_len, n, k]).transpose(0, 1); // [N, T, K]
        let vals = hebb_values.reshape([t_len, n, v]).transpose(0, 1); // [N, T, V]
        let query = q.hebb_query.reshape([t_len, n, k]).transpose(0, 1); // [N, T, K]
        let rule = HebbianRule {
            w_max: self.cfg.w_max,
            lr: self.cfg.hebb_lr,
            steps: self.cfg.hebb_steps,
        };
        let (a, b) = (&self.hebbian.a, &self.hebbian.b);
        // Consolidation sees z-normalised keys and values (D17).
        let keys = self.hebbian.key_norm.forward(&keys);
        let vals = self.hebbian.value_norm.forward(&vals);
        let plan = EventRounds::plan(events, t_len as usize, n as usize);
        let mut w = Tensor::zeros([n, k, v], (Kind::Float, device));
        let mut written = Tensor::zeros([n], (Kind::Float, device));
        let mut matrices = vec![w.shallow_clone()];
        let mut flags = vec![written.shallow_clone()];
        let to_device =
            |host: &[f32], shape: &[i64]| Tensor::from_slice(host).reshape(shape).to_device(device);
        for round in &plan.rounds {
            if let Some(chosen) = &round.chosen {
                let picked = &keys * to_device(chosen, &[n, t_len]).unsqueeze(2);
                let kt = picked.transpose(1, 2);
                let gate = to_device(&round.gate, &[n]);
                w = hebbian_update(
                    &w,
                    a,
                    b,
                    &kt.bmm(&vals),
                    &kt.bmm(&picked),
                    &rule,
                    &gate.reshape([-1, 1, 1]),
                );
                written = written.maximum(&gate);
            }
            if let Some(keep) = &round.keep {
                let keep = to_device(keep, &[n]);
                w = &w * keep.reshape([-1, 1, 1]);
                written = &written * keep;
            }
            matrices.push(w.shallow_clone());
            flags.push(written.shallow_clone());
        }
        // [R+1, N, T]: at [j, n, t] 1 where env n's step t reads the matrix
        // after j of its events.
        let reads = to_device(&plan.reads, &[plan.rounds.len() as i64 + 1, n, t_len]);
        let raw = (query.unsqueeze(0).matmul(&Tensor::stack(&matrices, 0)) * reads.unsqueeze(3))
            .sum_dim_intlist(0, false, Kind::Float) // [N, T, V]
            .transpose(0, 1)
            .reshape([t_len * n, v]);
        let written = (reads * Tensor::stack(&flags, 0).unsqueeze(2))
            .sum_dim_intlist(0, false, Kind::Float) // [N, T]
            .transpose(0, 1)
            .reshape([t_len * n, 1]);
        let tokens = (maps
            .hebb_tokens
            .forward(&self.hebbian.value_norm.denormalize(&raw))
            * written)
            .chunk(2, 1);
        (tokens[0].shallow_clone(), tokens[1].shallow_clone())
    }

    /// The episodic and Hebbian value encodings of controller outputs
    /// `[M, V]` (detached: values never train the controller).
    pub fn encode_values(&self, maps: &MemoryMaps, o3: &Tensor) -> (Tensor, Tensor) {
        let values = maps.values.forward(&o3.detach()).chunk(2, 1);
        let hebb = if self.hebbian.value.ends_in_relu() {
            values[1].relu()
        } else {
            values[1].shallow_clone()
        };
        (values[0].shallow_clone(), hebb)
    }

    /// The raw (unnormalised) Hebbian write keys and values of `(obs [M, 148],
    /// belief [M, 2·latent], o3 [M, V])` steps: what the running statistics
    /// are fitted on.
    pub fn hebbian_keys_values(
        &self,
        obs: &Tensor,
        belief: &Tensor,
        o3: &Tensor,
    ) -> (Tensor, Tensor) {
        let hebb_in = key_input(&self.hebbian.state, obs, belief);
        (
            self.hebbian.key.forward(&hebb_in),
            self.hebbian.value.forward(&o3.detach()),
        )
    }

    /// Folds raw Hebbian keys `[M, K]` and values `[M, V]` into the running
    /// statistics (the learner calls this between updates, never while
    /// acting or recomputing).
    pub fn update_hebbian_norms(&mut self, keys: &Tensor, values: &Tensor) {
        self.hebbian.key_norm.update(keys);
        self.hebbian.value_norm.update(values);
    }

    /// Whether the Hebbian memory is on.
    pub fn hebbian_enabled(&self) -> bool {
        self.cfg.hebbian
    }

    /// Readout tokens `[.., S, V]` (already projected by the combining
    /// attention's key or value map, [`MemoryMaps`]) split into heads:
    /// `[.., heads, S, d]`.
    pub fn split_heads(&self, tokens: &Tensor) -> Tensor {
        let heads = self.cfg.combine_heads;
        let d = self.value_size / heads;
        let mut shape = tokens.size();
        let s = shape.len();
        shape[s - 1] = heads;
        shape.push(d);
        tokens.reshape(shape.as_slice()).transpose(-3, -2)
    }

    /// The combined readout of the controller's previous state, flattened
    /// `controller [N, U·H]`, over per-head token keys and values
    /// `[N, heads, S, d]` from [`Memory::split_heads`].
    pub fn combine_readouts_projected(
        &self,
        maps: &MemoryMaps,
        controller: &Tensor,
        keys: &Tensor,
        values: &Tensor,
    ) -> Tensor {
        self.combine_projected(&maps.query.forward(controller), keys, values)
            .0
    }

    /// The affine chains of the read, the combination and the write, each
    /// composed into one map (see [`MemoryMaps`]). Build once per forward
    /// call or weight version: the maps hold products of the weights.
    pub fn maps(&self) -> MemoryMaps {
        let c = &self.combine;
        let tokens = |aggregate: &nn::Linear, read_key: &LinearStack, read_value: &LinearStack| {
            let agg = Affine::of(aggregate);
            Affine::concat(&[
                agg.then_stack(read_key).then(&c.k),
                agg.then_stack(read_value).then(&c.v),
            ])
        };
        MemoryMaps {
            query: Affine::of(&c.query1).then(&c.query2).then(&c.q),
            epi_tokens: tokens(
                &self.episodic.aggregate,
                &self.episodic.read_key,
                &self.episodic.read_value,
            ),
            hebb_tokens: tokens(
                &self.hebbian.aggregate,
                &self.hebbian.read_key,
                &self.hebbian.read_value,
            ),
            values: Affine::concat(&[self.episodic.value.affine(), self.hebbian.value.affine()]),
        }
    }

    /// Multi-head attention of one projected query `[N, V]` over per-head token keys
    /// and values `[N, heads, S, d]`: the output and the attention
    /// `[N, heads, 1, S]`.
    fn combine_projected(&self, query: &Tensor, k: &Tensor, v: &Tensor) -> (Tensor, Tensor) {
        let n = query.size()[0];
        let heads = self.cfg.combine_heads;
        let d = self.value_size / heads;
        let q = query.reshape([n, heads, 1, d]);
        let att =
            (q.matmul(&k.transpose(2, 3)) * (1.0 / (d as f64).sqrt())).softmax(3, Kind::Float);
        let out = self
            .combine
            .out
            .forward(&att.matmul(v).reshape([n, self.value_size]));
        (out, att)
    }

    /// Writes step t's slot: keys from the queries, values from the controller
    /// output `o3 [N, V]` (detached: the memory does not train the controller
    /// through its contents).
    ///
    /// With `in_place` the state's tensors are updated in place (passes
    /// under no-grad on a state nobody else holds); otherwise out of place,
    /// keeping the autograd graph.
    /// Returns the encoded episodic value written `[N, V]`.
    pub fn write(
        &self,
        maps: &MemoryMaps,
        state: &mut MemoryState,
        q: &MemoryQueries,
        o3: &Tensor,
        in_place: bool,
    ) -> Tensor {
        let (epi_value, hebb_value) = self.encode_values(maps, o3);
        let cap = self.cfg.capacity;
        let n = epi_value.size()[0];
        // Slot `len` of each env; a full memory drops the entry (adds zero).
        let room = state.len.lt(cap as f64).to_kind(Kind::Float).unsqueeze(1);
        let entries = [
            (&mut state.epi_keys, &q.epi_key * &room),
            (&mut state.epi_values, &epi_value * &room),
            (&mut state.hebb_keys, &q.hebb_key * &room),
            (&mut state.hebb_values, hebb_value * &room),
        ];
        if in_place {
            let rows = Tensor::arange(n, (Kind::Int64, epi_value.device()));
            let cols = state.len.clamp_max((cap - 1) as f64).to_kind(Kind::Int64);
            let index = [Some(rows), Some(cols)];
            for (dst, entry) in entries {
                let _ = dst.index_put_(&index, &entry, true);
            }
        } else {
            // Out of place, keeping the graph: a one-hot blend is far cheaper
            // under autograd than `index_put` on CPU.
            let slot = Tensor::arange(cap, (Kind::Float, epi_value.device()))
                .unsqueeze(0)
                .eq_tensor(&state.len.unsqueeze(1))
                .to_kind(Kind::Float)
                .unsqueeze(2); // [N, L, 1]
            for (dst, entry) in entries {
                *dst = &*dst + &slot * entry.unsqueeze(1);
            }
        }
        state.len = (&state.len + 1.0).clamp_max(cap as f64);
        epi_value
    }

    /// The episodic value readout for `Q` queries per env `[N, Q, heads, K]`
    /// over `S` stored events (`keys [N, S, K]`, `values [N, S, V]`), each query
    /// seeing the events where `visible [N, Q, S]` is 1: what the memory-
    /// retrieval loss regresses on the stored values.
    pub fn retrieve(
        &self,
        queries: &Tensor,
        keys: &Tensor,
        values: &Tensor,
        visible: &Tensor,
    ) -> Tensor {
        let size = queries.size();
        let (n, q, heads, k) = (size[0], size[1], size[2], size[3]);
        // [N, Q·heads, S]
        let scores = queries
            .reshape([n, q * heads, k])
            .bmm(&keys.transpose(1, 2))
            * (1.0 / (k as f64).sqrt());
        let vis = visible
            .unsqueeze(2)
            .expand([n, q, heads, -1], false)
            .reshape([n, q * heads, -1]);
        let att = scores
            .masked_fill(&vis.eq(0.0), -1e9)
            .softmax(2, Kind::Float)
            * &vis;
        let heads_out = att.bmm(values).reshape([n * q, heads * self.value_size]);
        self.episodic
            .read_value
            .forward(&self.episodic.aggregate.forward(&heads_out))
            .reshape([n, q, self.value_size])
    }

    /// Reference times r_i = refs_i / (H_e − i) over the episode's own length
    /// H_e, for filled slots; `-inf` elsewhere (bimrl-spec.md D6).
    pub fn reference_times(&self, state: &MemoryState) -> Tensor {
        self.reference_times_to(state, self.cfg.capacity)
    }

    /// `[N, span]`: `reference_times` of the first `span` slots.
    fn reference_times_to(&self, state: &MemoryState, span: i64) -> Tensor {
        let idx = Tensor::arange(span, (Kind::Float, state.len.device())).unsqueeze(0);
        let remaining = (state.len.unsqueeze(1) - &idx).clamp_min(1.0);
        let r = state.refs.narrow(1, 0, span) / remaining;
        r.masked_fill(&self.filled_to(state, span).eq(0.0), f64::NEG_INFINITY)
    }

    /// `[N, L]` 1 for the slots consolidated at this episode's end: the top
    /// `max(1, ⌊fraction·H_e⌋)` filled slots by reference time.
    pub fn consolidation_mask(&self, state: &MemoryState) -> Tensor {
        self.consolidation_mask_to(state, self.cfg.capacity)
    }

    /// `[N, span]`: `consolidation_mask` of the first `span` slots (every
    /// filled slot among them when `span` is at least the longest `len`).
    fn consolidation_mask_to(&self, state: &MemoryState, span: i64) -> Tensor {
        let r = self.reference_times_to(state, span);
        let l = span;
        let order = r.argsort(1, true);
        let ranks = Tensor::zeros_like(&r).scatter(
            1,
            &order,
            &Tensor::arange(l, (Kind::Float, r.device()))
                .unsqueeze(0)
                .expand([r.size()[0], l], false)
                .contiguous(),
        );
        let quota = (&state.len * self.cfg.consolidate_fraction)
            .floor()
            .clamp_min(1.0)
            * state.len.gt(0.0).to_kind(Kind::Float);
        ranks.lt_tensor(&quota.unsqueeze(1)).to_kind(Kind::Float) * self.filled_to(state, span)
    }

    /// Consolidates the ending episode of envs with `ending [N] = 1` into
    /// their Hebbian matrix: W ← W + η·ΔW, `hebb_steps` times, with
    /// ΔW = A·(w_max − W)ᵀ·C − (B·Wᵀ·R)ᵀ, C = KᵀV, R = KᵀK over the
    /// consolidated slots' z-normalised keys and values (A, B raw: D17).
    /// `span` is [`Memory::span`] of `state` (or more): the caller reads it
    /// back once for the step's consolidation and resets. Returns the
    /// consolidated slots `[N, span]` and the gate `[N]` (1 for the envs
    /// whose non-empty episode ends), or `None` without a Hebbian memory.
    pub fn consolidate(
        &self,
        state: &mut MemoryState,
        ending: &Tensor,
        span: i64,
    ) -> Option<(Tensor, Tensor)> {
        if !self.cfg.hebbian {
            return None;
        }
        // Slots past the span are in no env's episode: unchosen either way.
        let mask = self.consolidation_mask_to(state, span);
        let chosen = mask.unsqueeze(2); // [N, span, 1]
        let keys = self
            .hebbian
            .key_norm
            .forward(&state.hebb_keys.narrow(1, 0, span))
            * &chosen;
        let values = self
            .hebbian
            .value_norm
            .forward(&state.hebb_values.narrow(1, 0, span));
        let kt = keys.transpose(1, 2);
        let corr = kt.bmm(&values); // [N, K, V]
        let reg = kt.bmm(&keys); // [N, K, K]
        let gate = (ending * state.len.gt(0.0).to_kind(Kind::Float)).reshape([-1, 1, 1]);
        let w = hebbian_update(
            &state.hebb,
            &self.hebbian.a,
            &self.hebbian.b,
            &corr,
            &reg,
            &HebbianRule {
                w_max: self.cfg.w_max,
                lr: self.cfg.hebb_lr,
                steps: self.cfg.hebb_steps,
            },
            &gate,
        );
        state.hebb = w;
        let gate = gate.reshape([-1]);
        state.hebb_written = state.hebb_written.maximum(&gate);
        Some((mask, gate))
    }

    /// The episodic write key of `(obs, belief)` pairs: what newness is
    /// measured with.
    pub fn episodic_key(&self, obs: &Tensor, belief: &Tensor) -> Tensor {
        let epi_in = key_input(&self.episodic.state, obs, belief);
        self.episodic.key.forward(&epi_in)
    }

    /// Episodic keys `[N, span, K]` and the filled mask `[N, span]` of a
    /// state, over the leading slots any env has filled (`span`).
    pub fn episodic_keys(&self, state: &MemoryState) -> (Tensor, Tensor) {
        let span = self.span(state);
        (
            state.epi_keys.narrow(1, 0, span),
            self.filled_to(state, span),
        )
    }

    /// Slots per episode.
    pub fn capacity(&self) -> i64 {
        self.cfg.capacity
    }
}

/// A change of the Hebbian matrix at the start of `step` (for
/// [`Memory::hebbian_tokens`]), recorded on the host by a pass that replays
/// the memory step by step.
#[derive(Debug)]
pub struct HebbianEvent {
    /// The step at whose start it happens.
    pub step: i64,
    /// `[N, T]` row-major, 1 for the steps consolidated now (the ending
    /// episode's chosen slots) of the envs whose `gate` is 1.
    pub chosen_steps: Option<Vec<f32>>,
    /// `[N]` consolidation gate: 1 for the envs whose episode ends.
    pub gate: Vec<f32>,
    /// `[N]` 0 for envs starting a new task (their matrix empties).
    pub keep: Option<Vec<f32>>,
}

impl HebbianEvent {
    /// Whether this event consolidates into env `env`'s matrix.
    fn consolidates(&self, env: usize) -> bool {
        self.chosen_steps.is_some() && self.gate[env] != 0.0
    }

    /// Whether this event empties env `env`'s matrix.
    fn resets(&self, env: usize) -> bool {
        self.keep.as_ref().is_some_and(|keep| keep[env] != 1.0)
    }
}

/// One round of [`EventRounds`]: every env's j-th event, as host tensors.
#[derive(Debug, PartialEq)]
struct EventRound {
    /// `[N, T]` consolidated steps (`None`: no env consolidates this round).
    chosen: Option<Vec<f32>>,
    /// `[N]` consolidation gates.
    gate: Vec<f32>,
    /// `[N]` keep factors (`None`: no env resets this round).
    keep: Option<Vec<f32>>,
}

/// Hebbian events regrouped by rank per env, and which matrix each step
/// reads: `reads[j][n][t]` is 1 where env n's step t comes after exactly j
/// of its events (an event at step t comes before step t's read).
#[derive(Debug, PartialEq)]
struct EventRounds {
    rounds: Vec<EventRound>,
    /// `[R + 1, N, T]` row-major.
    reads: Vec<f32>,
}

impl EventRounds {
    fn plan(events: &[HebbianEvent], t_len: usize, n: usize) -> EventRounds {
        // An env's events are those that change its matrix: a reset of a
        // matrix that is already empty is none (padded steps each start a
        // fresh task, so a padded tail would otherwise be one round a step).
        let mine: Vec<Vec<&HebbianEvent>> = (0..n)
            .map(|env| {
                let mut dirty = false;
                let mut list = Vec::new();
                for e in events {
                    let (adds, empties) = (e.consolidates(env), e.resets(env));
                    if adds || (empties && dirty) {
                        list.push(e);
                    }
                    dirty = (dirty || adds) && !empties;
                }
                list
            })
            .collect();
        let count = mine.iter().map(Vec::len).max().unwrap_or(0);
        let rounds = (0..count)
            .map(|j| {
                let mut round = EventRound {
                    chosen: None,
                    gate: vec![0.0; n],
                    keep: None,
                };
                for (env, list) in mine.iter().enumerate() {
                    let Some(e) = list.get(j) else { continue };
                    if let Some(chosen) = &e.chosen_steps {
                        if e.gate[env] != 0.0 {
                            let row = env * t_len..(env + 1) * t_len;
                            round.chosen.get_or_insert_with(|| vec![0.0; n * t_len])[row.clone()]
                                .copy_from_slice(&chosen[row]);
                            round.gate[env] = e.gate[env];
                        }
                    }
                    if let Some(keep) = &e.keep {
                        round.keep.get_or_insert_with(|| vec![1.0; n])[env] = keep[env];
                    }
                }
                round
            })
            .collect();
        let mut reads = vec![0.0; (count + 1) * n * t_len];
        for (env, list) in mine.iter().enumerate() {
            let mut seen = 0;
            for t in 0..t_len {
                while seen < list.len() && list[seen].step <= t as i64 {
                    seen += 1;
                }
                reads[(seen * n + env) * t_len + t] = 1.0;
            }
        }
        EventRounds { rounds, reads }
    }
}

/// The fixed hyperparameters of the Hebbian rule.
#[derive(Clone, Copy, Debug)]
pub struct HebbianRule {
    /// Weight bound w_max.
    pub w_max: f64,
    /// Step size η.
    pub lr: f64,
    /// Inner iterations.
    pub steps: i64,
}

/// `steps` iterations of W ← W + η·gate·ΔW with
/// ΔW = A·(w_max − W)ᵀ·C − (B·Wᵀ·R)ᵀ, for `w [N, K, V]`, rates `a [K, V]`,
/// `b [V, V]`, correlations `corr = KᵀV [N, K, V]`, `reg = KᵀK [N, K, K]`
/// and `gate [N, 1, 1]`.
pub fn hebbian_update(
    w: &Tensor,
    a: &Tensor,
    b: &Tensor,
    corr: &Tensor,
    reg: &Tensor,
    rule: &HebbianRule,
    gate: &Tensor,
) -> Tensor {
    let size = w.size();
    let (n, k, v) = (size[0], size[1], size[2]);
    let a = a.unsqueeze(0).expand([n, k, v], false);
    // (B·Wᵀ·R)ᵀ = R·W·Bᵀ (R = KᵀK is symmetric): two products, no transposes
    // of the result. The gate is 0 or 1, so η·gate scales exactly as η did.
    let bt = b.tr().unsqueeze(0).expand([n, v, v], false);
    let step = gate * rule.lr;
    let mut w = w.shallow_clone();
    for _ in 0..rule.steps {
        let grow = a.bmm(&w.rsub_scalar(rule.w_max).transpose(1, 2)).bmm(corr);
        let decay = reg.bmm(&w).bmm(&bt);
        w = &w + (grow - decay) * &step;
    }
    w
}

/// Distance from each `query [N, K]` to its `k`-th nearest key among the
/// filled slots (`keys [N, L, K]`, `filled [N, L]`), 0 where fewer than `k`
/// slots are filled: the newness factor α_t of the intrinsic reward.
pub fn kth_nearest_distance(keys: &Tensor, filled: &Tensor, query: &Tensor, k: i64) -> Tensor {
    // Actors call this every step: few calls.
    let dist = (keys - query.unsqueeze(1))
        .norm_scalaropt_dim(2.0, [2i64].as_slice(), false)
        .masked_fill(&filled.eq(0.0), f64::INFINITY);
    let kk = k.min(dist.size()[1]);
    let (kth, _) = dist.kthvalue(kk, 1, false);
    let short = filled.sum_dim_intlist(1, false, Kind::Float).lt(k as f64);
    kth.masked_fill(&short, 0.0)
}

#[cfg(test)]
mod event_rounds_tests {
    use super::{EventRounds, HebbianEvent};

    fn consolidation(step: i64, gate: &[f32], chosen: &[f32]) -> HebbianEvent {
        HebbianEvent {
            step,
            chosen_steps: Some(chosen.to_vec()),
            gate: gate.to_vec(),
            keep: None,
        }
    }

    /// Three envs over 6 steps. Env 0 consolidates at 2 and 4; env 1 at 3,
    /// then starts a new task at 5; env 2 never changes. Step replay would
    /// take 4 events; by rank it is 2 rounds.
    #[test]
    fn events_regroup_by_rank_per_env_and_steps_read_the_matrix_in_force() {
        let (t, n) = (6, 3);
        let row = |env: usize, steps: &[usize]| {
            let mut v = vec![0.0; n * t];
            for &s in steps {
                v[env * t + s] = 1.0;
            }
            v
        };
        let mut both = row(0, &[0, 1]);
        both[t..2 * t].copy_from_slice(&row(1, &[1, 2])[t..2 * t]);
        let events = vec![
            consolidation(2, &[1.0, 0.0, 0.0], &row(0, &[0, 1])),
            consolidation(3, &[0.0, 1.0, 0.0], &row(1, &[1, 2])),
            consolidation(4, &[1.0, 0.0, 0.0], &row(0, &[3])),
            HebbianEvent {
                step: 5,
                chosen_steps: None,
                gate: vec![0.0; n],
                keep: Some(vec![1.0, 0.0, 1.0]),
            },
        ];
        let plan = EventRounds::plan(&events, t, n);
        assert_eq!(plan.rounds.len(), 2);
        assert_eq!(plan.rounds[0].gate, vec![1.0, 1.0, 0.0]);
        assert_eq!(plan.rounds[0].chosen.as_deref(), Some(both.as_slice()));
        assert_eq!(plan.rounds[0].keep, None);
        assert_eq!(plan.rounds[1].gate, vec![1.0, 0.0, 0.0]);
        assert_eq!(
            plan.rounds[1].chosen.as_deref(),
            Some(row(0, &[3]).as_slice())
        );
        assert_eq!(plan.rounds[1].keep, Some(vec![1.0, 0.0, 1.0]));
        // The matrix each step reads: the number of its env's events so far.
        let read = |env: usize| -> Vec<usize> {
            (0..t)
                .map(|s| {
                    (0..3)
                        .find(|&j| plan.reads[(j * n + env) * t + s] == 1.0)
                        .expect("one matrix per step")
                })
                .collect()
        };
        assert_eq!(read(0), vec![0, 0, 1, 1, 2, 2]);
        assert_eq!(read(1), vec![0, 0, 0, 1, 1, 2]);
        assert_eq!(read(2), vec![0; 6]);
        let ones: f32 = plan.reads.iter().sum();
        assert_eq!(ones as usize, n * t, "exactly one matrix per step and env");
    }

    /// Resets of an empty matrix (a padded tail: every padded step starts a
    /// fresh task) change nothing and make no rounds.
    #[test]
    fn resets_of_an_empty_matrix_are_no_events() {
        let reset = |step: i64, keep: &[f32]| HebbianEvent {
            step,
            chosen_steps: None,
            gate: vec![0.0; 2],
            keep: Some(keep.to_vec()),
        };
        let events = vec![
            reset(1, &[0.0, 1.0]),
            consolidation(2, &[0.0, 1.0], &[0.0; 10]),
            reset(3, &[0.0, 0.0]),
            reset(4, &[0.0, 0.0]),
        ];
        let plan = EventRounds::plan(&events, 5, 2);
        // Env 0: four resets of an empty matrix. Env 1: a consolidation at
        // 2, emptied at 3, then nothing.
        assert_eq!(plan.rounds.len(), 2);
        assert_eq!(plan.rounds[0].gate, vec![0.0, 1.0]);
        assert_eq!(plan.rounds[1].keep, Some(vec![1.0, 0.0]));
        let env0: f32 = (0..5).map(|t| plan.reads[t]).sum();
        assert_eq!(env0, 5.0, "env 0 reads the empty matrix throughout");
    }

    /// A consolidation gated off for an env (its episode was empty) and a
    /// task reset that keeps it are no events of that env.
    #[test]
    fn gated_off_and_kept_envs_are_untouched() {
        let events = vec![
            consolidation(1, &[0.0, 1.0], &[0.0, 0.0, 1.0, 0.0]),
            HebbianEvent {
                step: 1,
                chosen_steps: None,
                gate: vec![0.0, 0.0],
                keep: Some(vec![1.0, 1.0]),
            },
        ];
        let plan = EventRounds::plan(&events, 2, 2);
        assert_eq!(plan.rounds.len(), 1);
        assert_eq!(plan.rounds[0].gate, vec![0.0, 1.0]);
        assert_eq!(plan.rounds[0].keep, None);
        assert_eq!(plan.reads, vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }
}
