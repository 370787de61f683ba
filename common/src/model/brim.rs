//! BRIM levels: a BRIM cell (units with their own GRUs, top-k activation
//! through input attention with a null input, inter-unit communication
//! attention) plus the level's own (s, a, r) embedding, its top-down
//! projection and its output head; and [`FusedLevels`], which steps every
//! present level at once: all units of all levels in one batched matmul,
//! because per-op overhead, not FLOPs, sets this model's speed.
//!
//! Unit states are `[U, N, H]` per level, `[L·U, N, H]` fused (units first)
//! so every per-unit product is a single `bmm` without transposes.

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::config::BrimConfig;
use super::layers::{
    gru_update_along, linear, linear_no_bias, GroupGru, GroupLinear, SarParts, SimpleVision,
};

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

    /// The (s, a, r) embedding parts (run together with the other levels'
    /// and the encoder's through `layers::SarBank`).
    pub fn sar(&self) -> SarParts<'_> {
        SarParts {
            vision: &self.vision,
            action: &self.action,
            reward: &self.reward,
        }
    }

    /// `[N, input_embed]` from the (s, a, r) features `[N, s + a + r]`.
    pub fn from_sar(&self, sar: &Tensor) -> Tensor {
        self.out.forward(&sar.relu())
    }
}

/// A BRIM cell's parameters: input-attention key/value/query maps, per-unit
/// GRUs and communication attention. The cell never steps alone: every
/// present level's cell runs inside one [`FusedLevels`] step.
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
    input_value: i64,
    comm_heads: i64,
    comm_dim: i64,
    bounded: bool,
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
            bounded: cfg.bounded_state,
            top_k: cfg.top_k,
            input_key: cfg.input_key,
            input_value: cfg.input_value,
            comm_heads: cfg.comm_heads,
            comm_dim: cfg.comm_dim,
        }
    }

    /// The key and value maps stacked: `[key + value, in]`.
    pub fn kv_weight(&self) -> Tensor {
        Tensor::cat(&[&self.key.ws, &self.value.ws], 0)
    }

    /// Keys ‖ values `[M, key + value]` of candidate inputs `x [M, in]`.
    pub fn project_kv(&self, x: &Tensor) -> Tensor {
        x.linear::<Tensor>(&self.kv_weight(), None)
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

/// Top-k gating: along `dim` of `null_prob`, the `n_off` entries with the
/// largest null-input probability get 0, the rest 1.
pub fn top_k_off_mask(null_prob: &Tensor, n_off: i64, dim: i64) -> Tensor {
    let ones = null_prob.ones_like();
    if n_off == 0 {
        return ones;
    }
    let (_, idx) = null_prob.topk(n_off, dim, true, false);
    ones.scatter_value(dim, &idx, 0.0)
}

/// What one fused step produces.
pub struct BrimStep {
    /// New unit states `[L·U, H, N]` (batch innermost).
    pub hidden: Tensor,
    /// Activity mask `[L, U, N]` (1 = active).
    pub active: Tensor,
}

/// The top-down candidate of every level: level l's is level l − 1's
/// previous state (detached) through l's top-down map composed with its key
/// and value maps. Levels without a top-down link get a zero map and a
/// −1e9 score, so the candidate drops out of their softmax exactly.
#[derive(Debug)]
struct TopDownKv {
    /// `[L, key + value, U·H]`.
    weight: Tensor,
    /// `[L, key + value, 1]`.
    bias: Tensor,
    /// `[L]` int64 source level of each level (itself for level 0).
    source: Tensor,
    /// `[L, 1, 3, 1]` score offsets, when some level has no link.
    score_bias: Option<Tensor>,
}

/// The present BRIM levels (world model, value predictor, controller, in that
/// order) run as one cell of L·U units: every per-unit product is one `bmm`
/// over all levels' units, and the attention of each level over its own
/// candidates, its top-k gating and its units' communication are batched over
/// levels. Nothing mixes across levels: a level's units see only its
/// candidates and talk only among themselves (the tests check each level
/// against itself stepped alone).
///
/// Inside the loop unit states are `[L·U, H, N]`: level-major, batch
/// innermost. With N innermost every attention is a broadcast product summed
/// over a middle axis and every softmax runs over a middle axis, which
/// libtorch vectorises along N; over a last axis of 3 or 4 entries, and as
/// `bmm`s of 4×8 matrices, the same work costs several times more. The
/// fused weights are concatenations of the levels' own parameters (built per
/// forward call), so gradients reach each level's variables and checkpoints
/// keep their names.
#[derive(Debug)]
pub struct FusedLevels {
    levels: i64,
    units: i64,
    hidden: i64,
    input_key: i64,
    input_value: i64,
    comm_heads: i64,
    comm_dim: i64,
    n_off: i64,
    /// Squash active units' new states with tanh (`BrimConfig::bounded_state`).
    bounded: bool,
    /// `[L·U, key, H]`, pre-scaled by 1/√key.
    query: Tensor,
    /// `[L·U, 3H, value]`, `[L·U, 3H, H]`, `[L·U, 3H, 1]`, `[L·U, 3H, 1]`.
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    /// `[L·U, 3·heads·d, H]`, query rows pre-scaled by 1/√d.
    comm_qkv: Tensor,
    /// `[L·U, H, heads·d]`.
    comm_out: Tensor,
    top_down: Option<TopDownKv>,
    /// `[L, 1, key + value, N]` zeros: the null input.
    null_kv: Tensor,
}

impl FusedLevels {
    /// Fuses `levels` (all built from one `BrimConfig`) for batches of `n`.
    pub fn new(levels: &[&BrimLevel], n: i64, device: Device) -> FusedLevels {
        let first = &levels[0].cell;
        let l = levels.len() as i64;
        let (u, h) = (first.units, first.hidden);
        let (key, value) = (first.input_key, first.input_value);
        let (heads, d) = (first.comm_heads, first.comm_dim);
        // Concatenated over levels, last two axes swapped (bmm reads the
        // transposed strides directly).
        let cat_t = |f: &dyn Fn(&BrimCell) -> &Tensor| -> Tensor {
            let parts: Vec<&Tensor> = levels.iter().map(|lv| f(&lv.cell)).collect();
            Tensor::cat(&parts, 0).transpose(1, 2)
        };
        let query = cat_t(&|c| &c.query.weight) * (1.0 / (key as f64).sqrt());
        let qkv_scale: Vec<f32> = (0..3 * heads * d)
            .map(|i| {
                if i < heads * d {
                    1.0 / (d as f32).sqrt()
                } else {
                    1.0
                }
            })
            .collect();
        let qkv_scale = Tensor::from_slice(&qkv_scale)
            .to_device(device)
            .reshape([1, -1, 1]);
        let comm_qkv = cat_t(&|c| &c.comm_qkv.weight) * qkv_scale;
        let top_down = levels.iter().any(|lv| lv.top_down.is_some()).then(|| {
            let kv = key + value;
            let mut weights = Vec::with_capacity(levels.len());
            let mut biases = Vec::with_capacity(levels.len());
            let mut offsets = Vec::with_capacity(levels.len() * 3);
            for lv in levels {
                match &lv.top_down {
                    Some(td) => {
                        let w = lv.cell.kv_weight(); // [kv, in]
                        weights.push(w.mm(&td.ws)); // [kv, U·H]
                        let b = td.bs.as_ref().map_or_else(
                            || Tensor::zeros([kv, 1], (Kind::Float, device)),
                            |b| w.mm(&b.unsqueeze(1)),
                        );
                        biases.push(b);
                        offsets.extend([0f32, 0.0, 0.0]);
                    }
                    None => {
                        weights.push(Tensor::zeros([kv, u * h], (Kind::Float, device)));
                        biases.push(Tensor::zeros([kv, 1], (Kind::Float, device)));
                        offsets.extend([0f32, -1e9, 0.0]);
                    }
                }
            }
            let source: Vec<i64> = (0..l).map(|i| (i - 1).max(0)).collect();
            TopDownKv {
                weight: Tensor::stack(&weights, 0),
                bias: Tensor::stack(&biases, 0),
                source: Tensor::from_slice(&source).to_device(device),
                score_bias: offsets.iter().any(|&o| o != 0.0).then(|| {
                    Tensor::from_slice(&offsets)
                        .reshape([l, 1, 3, 1])
                        .to_device(device)
                }),
            }
        });
        FusedLevels {
            levels: l,
            units: u,
            hidden: h,
            input_key: key,
            input_value: value,
            comm_heads: heads,
            comm_dim: d,
            n_off: u - first.top_k,
            bounded: first.bounded,
            query,
            w_ih: cat_t(&|c| &c.gru.w_ih),
            w_hh: cat_t(&|c| &c.gru.w_hh),
            b_ih: cat_t(&|c| &c.gru.b_ih),
            b_hh: cat_t(&|c| &c.gru.b_hh),
            comm_qkv,
            comm_out: cat_t(&|c| &c.comm_out.weight),
            top_down,
            null_kv: Tensor::zeros([l, 1, key + value, n], (Kind::Float, device)),
        }
    }

    /// Levels fused.
    pub fn levels(&self) -> i64 {
        self.levels
    }

    /// One step of every level from this step's bottom-up candidates
    /// `x_kv [L, key + value, N]` (each level's `project_kv` of its input,
    /// transposed) and the unit states `h [L·U, H, N]` (contiguous, after
    /// this step's resets).
    pub fn step(&self, x_kv: &Tensor, h: &Tensor) -> BrimStep {
        let (l, u, hd) = (self.levels, self.units, self.hidden);
        let n = h.size()[2];
        let (key, value) = (self.input_key, self.input_value);
        let mut candidates = vec![x_kv.unsqueeze(1)];
        if let Some(td) = &self.top_down {
            // Each level reads the flattened state of the level below.
            let below = h.detach().view([l, u * hd, n]).index_select(0, &td.source);
            candidates.push(td.bias.baddbmm(&td.weight, &below, 1, 1).unsqueeze(1));
        }
        candidates.push(self.null_kv.shallow_clone());
        let kv = Tensor::cat(&candidates, 1); // [L, C+1, key+value, N]
        let c1 = kv.size()[1];
        let kv = kv.split_with_sizes([key, value], 2);
        let keys = kv[0].unsqueeze(1); // [L, 1, C+1, key, N]
        let values = kv[1].unsqueeze(1);
        // Scores [L, U, C+1, N]; the null input (zero key) scores 0.
        let q = self.query.bmm(h).view([l, u, 1, key, n]);
        let scores = (q * keys).sum_dim_intlist(3, false, Kind::Float);
        // Out of place: `+=` would modify a graph tensor in place.
        let scores = match self.top_down.as_ref().and_then(|td| td.score_bias.as_ref()) {
            Some(bias) => scores + bias,
            None => scores,
        };
        let probs = scores.softmax(2, Kind::Float);
        let active = top_k_off_mask(&probs.select(2, c1 - 1), self.n_off, 1); // [L, U, N]
        let mask = active.view([l * u, 1, n]);
        // [L, U, value, N]; the null value is 0 so it drops out of the sum.
        let unit_in = (probs.unsqueeze(3) * values)
            .sum_dim_intlist(2, false, Kind::Float)
            .view([l * u, value, n])
            * &mask;
        let gi = self.b_ih.baddbmm(&self.w_ih, &unit_in, 1, 1);
        let gh = self.b_hh.baddbmm(&self.w_hh, h, 1, 1);
        let h_new = gru_update_along(&gi, &gh, h, hd, 1);
        // Communication among each level's units: [3, L, heads, U, d, N].
        let (heads, d) = (self.comm_heads, self.comm_dim);
        let qkv = self
            .comm_qkv
            .bmm(&h_new)
            .view([l, u, 3, heads, d, n])
            .permute([2, 0, 3, 1, 4, 5]);
        let qkv = qkv.unbind(0);
        let (cq, ck, cv) = (&qkv[0], &qkv[1], &qkv[2]);
        // [L, heads, U_query, U_key, N]
        let att = (cq.unsqueeze(3) * ck.unsqueeze(2))
            .sum_dim_intlist(4, false, Kind::Float)
            .softmax(3, Kind::Float);
        let comm = (att.unsqueeze(4) * cv.unsqueeze(2))
            .sum_dim_intlist(3, false, Kind::Float) // [L, heads, U, d, N]
            .permute([0, 2, 1, 3, 4])
            .reshape([l * u, heads * d, n]);
        // Active units take the GRU update plus the communication; inactive
        // ones keep their state exactly (mask is 0/1).
        let updated = h_new + self.comm_out.bmm(&comm);
        let updated = if self.bounded {
            updated.tanh()
        } else {
            updated
        };
        let hidden = h + &mask * (updated - h);
        BrimStep { hidden, active }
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

    /// The level output from flattened unit states `[M, U·H]`.
    pub fn output(&self, flat: &Tensor) -> Tensor {
        self.out2.forward(&self.out1.forward(flat).relu())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Agent, ModelConfig};

    const CPU: Device = Device::Cpu;

    /// One level stepped alone, written the direct way (candidates stacked,
    /// per-level attention, GRU, communication): what the fused step must
    /// reproduce for every level.
    fn reference_step(
        level: &BrimLevel,
        x: &Tensor,
        lower: Option<&Tensor>,
        h: &Tensor,
    ) -> (Tensor, Tensor) {
        let c = &level.cell;
        let n = h.size()[1];
        let mut cands = vec![x.shallow_clone()];
        if let (Some(td), Some(low)) = (&level.top_down, lower) {
            cands.push(td.forward(&low.transpose(0, 1).reshape([n, -1])));
        }
        let cand = Tensor::stack(&cands, 1); // [N, C, in]
        let n_c = cand.size()[1];
        let keys = c.key.forward(&cand);
        let values = c.value.forward(&cand);
        let q = c.query.forward(h).transpose(0, 1); // [N, U, key]
        let scores = q.bmm(&keys.transpose(1, 2)) / (c.input_key as f64).sqrt();
        let scores = Tensor::cat(
            &[scores, Tensor::zeros([n, c.units, 1], (Kind::Float, CPU))],
            2,
        );
        let probs = scores.softmax(2, Kind::Float);
        let active = top_k_off_mask(&probs.select(2, n_c), c.units - c.top_k, 1); // [N, U]
        let unit_in = probs.narrow(2, 0, n_c).bmm(&values) * active.unsqueeze(2);
        let mask = active.transpose(0, 1).unsqueeze(2);
        let h_new = c.gru.step(&unit_in.transpose(0, 1), h);
        let (heads, d) = (c.comm_heads, c.comm_dim);
        let qkv = c
            .comm_qkv
            .forward(&h_new)
            .reshape([c.units, n, 3, heads, d])
            .permute([2, 1, 3, 0, 4]);
        let att = (qkv.get(0).matmul(&qkv.get(1).transpose(2, 3)) / (d as f64).sqrt())
            .softmax(3, Kind::Float);
        let comm = att
            .matmul(&qkv.get(2))
            .permute([2, 0, 1, 3])
            .reshape([c.units, n, heads * d]);
        let h_comm = &h_new + c.comm_out.forward(&comm);
        let h_comm = if c.bounded { h_comm.tanh() } else { h_comm };
        (&mask * h_comm + (1.0 - &mask) * h, active)
    }

    /// Uniform values in [-1, 1) from a fixed stream: weights and inputs
    /// drawn from libtorch's global RNG would differ from run to run, since
    /// tests on other threads draw from (and seed) it concurrently.
    fn uniform(rng: &mut minigrid::splitmix::SplitMix64, shape: &[i64]) -> Tensor {
        let len: i64 = shape.iter().product();
        let v: Vec<f32> = (0..len)
            .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0)
            .collect();
        Tensor::from_slice(&v).reshape(shape)
    }

    /// Overwrites every weight of `agent` with `scale` × [`uniform`].
    fn fill_weights(agent: &Agent, rng: &mut minigrid::splitmix::SplitMix64, scale: f64) {
        tch::no_grad(|| {
            for (_, mut v) in agent.vs.variables() {
                let fill = uniform(rng, &v.size()) * scale;
                v.copy_(&fill);
            }
        });
    }

    fn levels(agent: &Agent) -> Vec<&BrimLevel> {
        let m = &agent.model;
        [&m.world_model, &m.value_predictor, &m.controller]
            .into_iter()
            .flatten()
            .collect()
    }

    #[test]
    fn fused_step_equals_each_level_stepped_alone() {
        for (preset, bounded) in [
            ("bimrl", true),
            ("bimrl", false),
            ("bimrl-no-value-pred", true),
            ("bimrl-no-memory", true),
        ] {
            let mut cfg = ModelConfig::preset(preset, 8).expect("preset");
            if let Some(b) = cfg.brim.as_mut() {
                b.bounded_state = bounded;
            }
            let agent = Agent::new(&cfg, CPU, 3);
            let mut rng = minigrid::splitmix::SplitMix64::for_seed(1);
            fill_weights(&agent, &mut rng, 0.3);
            let mut pattern = |shape: &[i64]| uniform(&mut rng, shape);
            let lv = levels(&agent);
            let n = 5;
            let xs: Vec<Tensor> = lv
                .iter()
                .map(|l| pattern(&[n, l.cell.key.ws.size()[1]]) * 1.5)
                .collect();
            let hs: Vec<Tensor> = lv
                .iter()
                .map(|l| pattern(&[l.cell.units, n, l.cell.hidden]) * 1.5)
                .collect();
            let fused = FusedLevels::new(&lv, n, CPU);
            let x_kv = Tensor::stack(
                &lv.iter()
                    .zip(&xs)
                    .map(|(l, x)| l.cell.project_kv(x).tr())
                    .collect::<Vec<_>>(),
                0,
            );
            let h = Tensor::cat(&hs, 0).transpose(1, 2).contiguous();
            let step = fused.step(&x_kv, &h);
            let units = lv[0].cell.units;
            let got = step.hidden.transpose(1, 2).split(units, 0);
            for (i, level) in lv.iter().enumerate() {
                let lower = (i > 0).then(|| &hs[i - 1]);
                let (want, active) = reference_step(level, &xs[i], lower, &hs[i]);
                let diff = (&got[i] - &want).abs().max().double_value(&[]);
                assert!(diff < 1e-5, "{preset} level {i}: off by {diff}");
                let got_active = step.active.get(i as i64).transpose(0, 1);
                assert!(
                    got_active.equal(&active),
                    "{preset} level {i}: gating differs"
                );
            }
        }
    }

    #[test]
    fn bounded_unit_states_stay_in_the_gru_range_over_long_sequences() {
        // Large inputs and states: the communication residual alone would
        // let the carried GRU state leave [-1, 1]; squashed, it never does.
        for bounded in [true, false] {
            let mut cfg = ModelConfig::bimrl(8);
            if let Some(b) = cfg.brim.as_mut() {
                b.bounded_state = bounded;
            }
            let agent = Agent::new(&cfg, CPU, 0);
            // The same weights on every run (a random init once drew a
            // communication too weak to push the unbounded state out: CI).
            let mut rng = minigrid::splitmix::SplitMix64::for_seed(7);
            fill_weights(&agent, &mut rng, 0.3);
            let lv = levels(&agent);
            let n = 4;
            let mut fused = tch::no_grad(|| FusedLevels::new(&lv, n, CPU));
            // A strong communication: the residual then pushes an unbounded
            // state out of range.
            fused.comm_out = &fused.comm_out * 10.0;
            let kv = lv[0].cell.input_key + lv[0].cell.input_value;
            let mut h = Tensor::zeros([12, 8, n], (Kind::Float, CPU));
            let mut largest = 0f64;
            for t in 0..300 {
                let x_kv = Tensor::ones([3, kv, n], (Kind::Float, CPU)) * (t % 7) as f64;
                h = tch::no_grad(|| fused.step(&x_kv, &h).hidden);
                largest = largest.max(h.abs().max().double_value(&[]));
            }
            if bounded {
                assert!(largest <= 1.0, "bounded state reached {largest}");
            } else {
                // The inputs do exercise the residual: unbounded, it leaves the range.
                assert!(largest > 1.0, "unbounded state stayed at {largest}");
            }
        }
    }

    #[test]
    fn fused_step_keeps_inactive_units_unchanged_and_runs_top_k() {
        let agent = Agent::new(&ModelConfig::bimrl(8), CPU, 0);
        let lv = levels(&agent);
        let n = 5;
        let fused = FusedLevels::new(&lv, n, CPU);
        let kv = lv[0].cell.input_key + lv[0].cell.input_value;
        let x_kv = Tensor::randn([3, kv, n], (Kind::Float, CPU));
        let h = Tensor::randn([12, 8, n], (Kind::Float, CPU));
        let step = fused.step(&x_kv, &h);
        assert_eq!(step.hidden.size(), [12, 8, 5]);
        assert_eq!(step.active.size(), [3, 4, 5]);
        let active: Vec<f32> = Vec::try_from(
            step.active
                .sum_dim_intlist(1, false, Kind::Float)
                .reshape([-1]),
        )
        .expect("active");
        assert!(active.iter().all(|&a| a == 3.0), "top-3 of 4: {active:?}");
        let inactive = step.active.eq(0.0).reshape([12, n]);
        let unchanged = (&step.hidden - &h)
            .abs()
            .sum_dim_intlist(1, false, Kind::Float)
            .eq(0.0);
        let changed_inactive = inactive.logical_and(&unchanged.logical_not());
        assert_eq!(changed_inactive.any().int64_value(&[]), 0);
    }

    #[test]
    fn top_k_gating_switches_off_the_units_most_drawn_to_the_null_input() {
        // 4 units, top-3: the unit with the largest null probability goes off.
        let null_prob =
            Tensor::from_slice(&[0.1f32, 0.7, 0.3, 0.2, 0.9, 0.1, 0.5, 0.6]).view([2, 4]);
        let mask = top_k_off_mask(&null_prob, 1, 1);
        assert_eq!(
            Vec::<f32>::try_from(mask.view([-1])).expect("mask"),
            [1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0]
        );
    }
}
