//! BRIM levels: a BRIM cell (units with their own GRUs, top-k activation
//! through input attention with a null input, inter-unit communication
//! attention) plus the level's own (s, a, r) embedding, its top-down
//! projection and its output head. All units run in one batched matmul.
//!
//! Unit states are `[U, N, H]` (units first) so every per-unit product is a
//! single `bmm` without transposes.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::config::BrimConfig;
use super::layers::{linear, linear_no_bias, GroupGru, GroupLinear, SimpleVision};

/// The per-level embedding of (s_t, a_{t−1}, r_t): own SimpleVision, action and
/// reward embeddings, then ReLU → Linear to `input_embed`.
#[derive(Debug)]
pub struct LevelEmbedding {
    vision: SimpleVision,
    action: nn::Linear,
    reward: nn::Linear,
    out: nn::Linear,
}

impl LevelEmbedding {
    /// Built from the BRIM sizes.
    pub fn new(path: nn::Path, cfg: &BrimConfig) -> LevelEmbedding {
        LevelEmbedding {
            vision: SimpleVision::new(&path / "vision", cfg.state_embed),
            action: linear(&path / "action", 1, cfg.action_embed, 1.0),
            reward: linear(&path / "reward", 1, cfg.reward_embed, 1.0),
            out: linear(
                &path / "out",
                cfg.state_embed + cfg.action_embed + cfg.reward_embed,
                cfg.input_embed,
                1.0,
            ),
        }
    }

    /// `obs [N,148]`, `prev_action [N,1]`, `reward [N,1]` → `[N, input_embed]`.
    pub fn forward(&self, obs: &Tensor, prev_action: &Tensor, reward: &Tensor) -> Tensor {
        let cat = Tensor::cat(
            &[
                self.vision.forward(obs),
                self.action.forward(prev_action).relu(),
                self.reward.forward(reward).relu(),
            ],
            1,
        );
        self.out.forward(&cat.relu())
    }
}

/// The input-attention keys and values of a level's candidate inputs
/// (the null input has key 0 and value 0 and is not stored).
pub struct ProjectedInputs {
    /// `[N, C, key]`.
    pub keys: Tensor,
    /// `[N, C, value]`.
    pub values: Tensor,
}

/// What one BRIM step produces.
pub struct BrimStep {
    /// New unit states `[U, N, H]`.
    pub hidden: Tensor,
    /// Activity mask `[N, U]` (1 = active).
    pub active: Tensor,
}

/// A BRIM cell.
#[derive(Debug)]
pub struct BrimCell {
    key: nn::Linear,
    value: nn::Linear,
    query: GroupLinear,
    gru: GroupGru,
    comm_qkv: GroupLinear,
    comm_out: GroupLinear,
    units: i64,
    hidden: i64,
    top_k: i64,
    input_key: i64,
    comm_heads: i64,
    comm_dim: i64,
}

impl BrimCell {
    /// A cell over inputs of size `input_size`.
    pub fn new(path: nn::Path, cfg: &BrimConfig, input_size: i64) -> BrimCell {
        let (u, h) = (cfg.units, cfg.unit_hidden);
        BrimCell {
            key: linear_no_bias(&path / "input_key", input_size, cfg.input_key),
            value: linear_no_bias(&path / "input_value", input_size, cfg.input_value),
            query: GroupLinear::new(&path / "input_query", u, h, cfg.input_key),
            gru: GroupGru::new(&path / "gru", u, cfg.input_value, h),
            comm_qkv: GroupLinear::new(&path / "comm_qkv", u, h, 3 * cfg.comm_heads * cfg.comm_dim),
            comm_out: GroupLinear::new(&path / "comm_out", u, cfg.comm_heads * cfg.comm_dim, h),
            units: u,
            hidden: h,
            top_k: cfg.top_k,
            input_key: cfg.input_key,
            comm_heads: cfg.comm_heads,
            comm_dim: cfg.comm_dim,
        }
    }

    /// Keys and values of the candidate inputs `[N, C, in]` (any leading
    /// batch shape flattened into N by the caller).
    pub fn project(&self, candidates: &Tensor) -> ProjectedInputs {
        ProjectedInputs {
            keys: self.key.forward(candidates),
            values: self.value.forward(candidates),
        }
    }

    /// Which units win: the `units − top_k` units that attend most to the
    /// null input are switched off. `null_prob [N, U]` → mask `[N, U]`.
    pub fn top_k_mask(&self, null_prob: &Tensor) -> Tensor {
        let n_off = self.units - self.top_k;
        let ones = null_prob.ones_like();
        if n_off == 0 {
            return ones;
        }
        let (_, idx) = null_prob.topk(n_off, 1, true, false);
        ones.scatter_value(1, &idx, 0.0)
    }

    /// One step from projected inputs and unit states `h [U, N, H]`.
    pub fn step(&self, inputs: &ProjectedInputs, h: &Tensor) -> BrimStep {
        let n = h.size()[1];
        // [U, N, key] → [N, U, key]
        let q = self.query.forward(h).transpose(0, 1);
        let scale = 1.0 / (self.input_key as f64).sqrt();
        // [N, U, C] scores of the real candidates; the null input scores 0.
        let scores = q.bmm(&inputs.keys.transpose(1, 2)) * scale;
        let scores = Tensor::cat(
            &[
                scores,
                Tensor::zeros([n, self.units, 1], (Kind::Float, h.device())),
            ],
            2,
        );
        let probs = scores.softmax(2, Kind::Float);
        let c = inputs.keys.size()[1];
        let active = self.top_k_mask(&probs.select(2, c));
        // [N, U, value]; the null value is 0 so it drops out of the sum.
        let unit_in = probs.narrow(2, 0, c).bmm(&inputs.values) * active.unsqueeze(2);
        let mask = active.transpose(0, 1).unsqueeze(2); // [U, N, 1]
        let h_new = self.gru.step(&unit_in.transpose(0, 1), h);
        // Communication between units, rows masked by activity.
        let (heads, d) = (self.comm_heads, self.comm_dim);
        let qkv = self
            .comm_qkv
            .forward(&h_new)
            .reshape([self.units, n, 3, heads, d])
            .permute([2, 1, 3, 0, 4]);
        let (cq, ck, cv) = (qkv.get(0), qkv.get(1), qkv.get(2)); // [N, heads, U, d]
        let att =
            (cq.matmul(&ck.transpose(2, 3)) * (1.0 / (d as f64).sqrt())).softmax(3, Kind::Float);
        let comm = att
            .matmul(&cv)
            .permute([2, 0, 1, 3])
            .reshape([self.units, n, heads * d]);
        let h_comm = &h_new + self.comm_out.forward(&comm) * &mask;
        let hidden = &mask * h_comm + (1.0 - &mask) * h;
        BrimStep { hidden, active }
    }

    /// Units.
    pub fn units(&self) -> i64 {
        self.units
    }

    /// Hidden size per unit.
    pub fn unit_hidden(&self) -> i64 {
        self.hidden
    }
}

/// One BRIM level: embedding, optional top-down projection, cell, output head.
#[derive(Debug)]
pub struct BrimLevel {
    /// The level's (s, a, r) embedding.
    pub embedding: LevelEmbedding,
    top_down: Option<nn::Linear>,
    /// The cell.
    pub cell: BrimCell,
    out1: nn::Linear,
    out2: nn::Linear,
}

impl BrimLevel {
    /// A level whose first candidate input has `input_size` features; with
    /// `top_down`, the lower level's state `[N, U·H]` is projected to that size.
    pub fn new(
        path: nn::Path,
        cfg: &BrimConfig,
        input_size: i64,
        top_down: bool,
        out: i64,
    ) -> BrimLevel {
        let flat = cfg.units * cfg.unit_hidden;
        BrimLevel {
            embedding: LevelEmbedding::new(&path / "embedding", cfg),
            top_down: top_down.then(|| linear(&path / "top_down", flat, input_size, 1.0)),
            cell: BrimCell::new(&path / "cell", cfg, input_size),
            out1: linear(&path / "out1", flat, 8, 1.0),
            out2: linear(&path / "out2", 8, out, 1.0),
        }
    }

    /// Whether a top-down input is expected.
    pub fn has_top_down(&self) -> bool {
        self.top_down.is_some()
    }

    /// The top-down input: the lower level's flattened state `[M, U·H]`
    /// (detached by the caller) projected to this level's input size.
    pub fn top_down_input(&self, lower: &Tensor) -> Option<Tensor> {
        self.top_down.as_ref().map(|td| td.forward(lower))
    }

    /// Candidate inputs `[M, C, in]` from the level input `x1 [M, in]` and the
    /// projected top-down input, if any.
    pub fn candidates(&self, x1: &Tensor, top_down: Option<&Tensor>) -> Tensor {
        match top_down {
            Some(td) => Tensor::stack(&[x1.shallow_clone(), td.shallow_clone()], 1),
            None => x1.unsqueeze(1),
        }
    }

    /// The level output from unit states `[U, N, H]`.
    pub fn output(&self, h: &Tensor) -> Tensor {
        let n = h.size()[1];
        let flat = h.transpose(0, 1).reshape([n, -1]);
        self.out2.forward(&self.out1.forward(&flat).relu())
    }
}
