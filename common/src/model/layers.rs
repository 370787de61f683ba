//! Small building blocks shared by the model's modules: the conv state
//! embedding, per-unit ("group") linear maps and GRUs that run all BRIM units
//! in one batched matmul, linear stacks, and a GRU cell whose input half can
//! be computed for a whole sequence at once.
//!
//! Op count, not FLOPs, sets the speed of this model on a CPU (every libtorch
//! call costs microseconds whatever its size), so every block here is written
//! to take as few calls per step as possible.

use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

use super::config::OBS_DIM;

/// Orthogonal weights, zero bias: the reference's initialisation.
pub fn linear(path: nn::Path, inputs: i64, outputs: i64, gain: f64) -> nn::Linear {
    nn::linear(
        path,
        inputs,
        outputs,
        nn::LinearConfig {
            ws_init: Init::Orthogonal { gain },
            bs_init: Some(Init::Const(0.0)),
            bias: true,
        },
    )
}

/// A linear map without bias.
pub fn linear_no_bias(path: nn::Path, inputs: i64, outputs: i64) -> nn::Linear {
    nn::linear(
        path,
        inputs,
        outputs,
        nn::LinearConfig {
            ws_init: Init::Orthogonal { gain: 1.0 },
            bs_init: None,
            bias: false,
        },
    )
}

/// A chain of linear maps without nonlinearities (the memory's key, value and
/// query stacks), optionally ending in ReLU.
#[derive(Debug)]
pub struct LinearStack {
    layers: Vec<nn::Linear>,
    final_relu: bool,
}

impl LinearStack {
    /// `dims = [in, hidden…, out]`.
    pub fn new(path: nn::Path, dims: &[i64], final_relu: bool) -> LinearStack {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| linear(&path / format!("l{i}"), w[0], w[1], 1.0))
            .collect();
        LinearStack { layers, final_relu }
    }

    /// Applies the stack.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut out = self.layers[0].forward(x);
        for layer in &self.layers[1..] {
            out = layer.forward(&out);
        }
        if self.final_relu {
            out.relu()
        } else {
            out
        }
    }

    /// Whether the stack ends in a ReLU (which [`LinearStack::affine`] leaves out).
    pub fn ends_in_relu(&self) -> bool {
        self.final_relu
    }

    /// The stack as one affine map (it has no activation between layers;
    /// a final ReLU, if any, is the caller's to apply).
    pub fn affine(&self) -> Affine {
        Affine::of(&self.layers[0]).then_layers(&self.layers[1..])
    }
}

/// An affine map `x ↦ x·Wᵀ + b` composed from linear layers with nothing
/// between them. A recurrent step pays one `linear` (and one backward node
/// pair) for a whole chain when the chain is composed once per forward
/// call; gradients reach every layer's parameters through the products.
#[derive(Debug)]
pub struct Affine {
    /// `[out, in]`.
    pub w: Tensor,
    /// `[out]`.
    pub b: Option<Tensor>,
}

impl Affine {
    /// One layer.
    pub fn of(layer: &nn::Linear) -> Affine {
        Affine {
            w: layer.ws.shallow_clone(),
            b: layer.bs.as_ref().map(Tensor::shallow_clone),
        }
    }

    /// `next ∘ self`.
    pub fn then(&self, next: &nn::Linear) -> Affine {
        let b = self.b.as_ref().map(|b| next.ws.mv(b));
        let b = match (b, &next.bs) {
            (Some(b), Some(nb)) => Some(b + nb),
            (Some(b), None) => Some(b),
            (None, nb) => nb.as_ref().map(Tensor::shallow_clone),
        };
        Affine {
            w: next.ws.mm(&self.w),
            b,
        }
    }

    /// `self` then a linear `stack`.
    pub fn then_stack(&self, stack: &LinearStack) -> Affine {
        self.then_layers(&stack.layers)
    }

    /// `self` then each of `layers` in turn.
    fn then_layers(&self, layers: &[nn::Linear]) -> Affine {
        let start = Affine {
            w: self.w.shallow_clone(),
            b: self.b.as_ref().map(Tensor::shallow_clone),
        };
        layers.iter().fold(start, |map, layer| map.then(layer))
    }

    /// Maps of one input side by side: their outputs concatenated.
    pub fn concat(maps: &[Affine]) -> Affine {
        let ws: Vec<&Tensor> = maps.iter().map(|m| &m.w).collect();
        let b = maps.iter().any(|m| m.b.is_some()).then(|| {
            let bs: Vec<Tensor> = maps
                .iter()
                .map(|m| {
                    m.b.as_ref().map_or_else(
                        || Tensor::zeros([m.w.size()[0]], (m.w.kind(), m.w.device())),
                        Tensor::shallow_clone,
                    )
                })
                .collect();
            Tensor::cat(&bs, 0)
        });
        Affine {
            w: Tensor::cat(&ws, 0),
            b,
        }
    }

    /// Applies the map to `x [.., in]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.w, self.b.as_ref())
    }
}

/// Features after SimpleVision's convolution: 8 channels × 3 × 3.
const CONV_FEATURES: i64 = 72;

/// `SimpleVision(d)`: Conv2d(3→8, k5) → ReLU → Linear(72→64) → ReLU →
/// Linear(64→d−1), then the done flag appended (the reference appended
/// obs[146] by mistake; bimrl-spec.md D9).
#[derive(Debug)]
pub struct SimpleVision {
    pub(crate) conv: nn::Conv2D,
    pub(crate) fc1: nn::Linear,
    pub(crate) fc2: nn::Linear,
}

impl SimpleVision {
    /// A vision block producing `out` features (including the done flag).
    pub fn new(path: nn::Path, out: i64) -> SimpleVision {
        let conv_cfg = nn::ConvConfig::default();
        SimpleVision {
            conv: nn::conv2d(&path / "conv", 3, 8, 5, conv_cfg),
            fc1: linear(&path / "fc1", CONV_FEATURES, 64, 1.0),
            fc2: linear(&path / "fc2", 64, out - 1, 1.0),
        }
    }

    /// `obs`: `[N, 148]` (147 codes `[vx][vy][c]` + done flag) → `[N, out]`.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let n = obs.size()[0];
        let feat = self
            .conv
            .forward(&Self::image(obs))
            .relu()
            .reshape([n, CONV_FEATURES]);
        let feat = self.fc2.forward(&self.fc1.forward(&feat).relu());
        Tensor::cat(&[feat, Self::done_flag(obs)], 1)
    }

    /// The image of `obs [N, 148]` channels first, `[N, 3, 7, 7]` (the
    /// codes are stored `[vx][vy][c]`).
    fn image(obs: &Tensor) -> Tensor {
        let n = obs.size()[0];
        obs.narrow(1, 0, OBS_DIM - 1)
            .reshape([n, 7, 7, 3])
            .permute([0, 3, 1, 2])
    }

    /// The done flag of `obs [N, 148]`, `[N, 1]`.
    fn done_flag(obs: &Tensor) -> Tensor {
        obs.narrow(1, OBS_DIM - 1, 1)
    }
}

/// The (s, a, r) embedding parts of one module: `SimpleVision(s) ‖
/// ReLU(action(a)) ‖ ReLU(reward(r))`, the first half of the encoder's and of
/// every BRIM level's input.
#[derive(Clone, Copy, Debug)]
pub struct SarParts<'a> {
    /// State embedding.
    pub vision: &'a SimpleVision,
    /// Previous-action embedding (1 → A).
    pub action: &'a nn::Linear,
    /// Reward embedding (1 → R).
    pub reward: &'a nn::Linear,
}

impl SarParts<'_> {
    fn forward(&self, obs: &Tensor, prev_action: &Tensor, reward: &Tensor) -> Tensor {
        Tensor::cat(
            &[
                self.vision.forward(obs),
                self.action.forward(prev_action).relu(),
                self.reward.forward(reward).relu(),
            ],
            1,
        )
    }

    fn shapes(&self) -> Vec<Vec<i64>> {
        let v = self.vision;
        [
            &v.conv.ws,
            &v.fc1.ws,
            &v.fc2.ws,
            &self.action.ws,
            &self.reward.ws,
        ]
        .iter()
        .map(|t| t.size())
        .collect()
    }

    fn has_biases(&self) -> bool {
        let v = self.vision;
        v.conv.bs.is_some()
            && v.fc1.bs.is_some()
            && v.fc2.bs.is_some()
            && self.action.bs.is_some()
            && self.reward.bs.is_some()
    }
}

/// Several modules' (s, a, r) embeddings over the same inputs, prepared to
/// run together: modules of equal sizes share one convolution (their
/// filters stacked) and batched matmuls, instead of a dozen calls each.
/// Holds weights derived from the modules' parameters: rebuild it after
/// the weights change.
#[derive(Debug)]
pub struct SarBank<'a> {
    parts: Vec<SarParts<'a>>,
    stacked: Option<StackedSar>,
}

/// The stacked weights of a `SarBank` (G modules).
#[derive(Debug)]
struct StackedSar {
    conv_w: Tensor,
    conv_b: Tensor,
    /// `[G, 1, 64]`, `[G, 72, 64]`, then fc2's, the action's and reward's.
    b1: Tensor,
    w1: Tensor,
    b2: Tensor,
    w2: Tensor,
    action_w: Tensor,
    action_b: Tensor,
    reward_w: Tensor,
    reward_b: Tensor,
}

impl<'a> SarBank<'a> {
    /// A bank over `parts`, stacked when they all have the same sizes.
    pub fn new(parts: Vec<SarParts<'a>>) -> SarBank<'a> {
        let same = parts.windows(2).all(|w| w[0].shapes() == w[1].shapes())
            && parts.iter().all(SarParts::has_biases);
        let stacked = (parts.len() > 1 && same).then(|| {
            fn bias(t: &Option<Tensor>) -> &Tensor {
                t.as_ref().expect("checked above")
            }
            let stack = |f: &dyn for<'p> Fn(&'p SarParts<'p>) -> &'p Tensor| -> Tensor {
                Tensor::stack(&parts.iter().map(f).collect::<Vec<_>>(), 0)
            };
            let cat = |f: &dyn for<'p> Fn(&'p SarParts<'p>) -> &'p Tensor| -> Tensor {
                Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0)
            };
            StackedSar {
                conv_w: cat(&|p| &p.vision.conv.ws),
                conv_b: cat(&|p| bias(&p.vision.conv.bs)),
                b1: stack(&|p| bias(&p.vision.fc1.bs)).unsqueeze(1),
                w1: stack(&|p| &p.vision.fc1.ws).transpose(1, 2),
                b2: stack(&|p| bias(&p.vision.fc2.bs)).unsqueeze(1),
                w2: stack(&|p| &p.vision.fc2.ws).transpose(1, 2),
                action_w: stack(&|p| &p.action.ws).transpose(1, 2),
                action_b: stack(&|p| bias(&p.action.bs)).unsqueeze(1),
                reward_w: stack(&|p| &p.reward.ws).transpose(1, 2),
                reward_b: stack(&|p| bias(&p.reward.bs)).unsqueeze(1),
            }
        });
        SarBank { parts, stacked }
    }

    /// Each module's features `[M, s + a + r]` of `obs [M, 148]`,
    /// `prev_action [M, 1]`, `reward [M, 1]`, in the order of the parts.
    pub fn forward(&self, obs: &Tensor, prev_action: &Tensor, reward: &Tensor) -> Vec<Tensor> {
        let Some(w) = &self.stacked else {
            return self
                .parts
                .iter()
                .map(|p| p.forward(obs, prev_action, reward))
                .collect();
        };
        let g = self.parts.len() as i64;
        let n = obs.size()[0];
        // [M, 8G, 3, 3] → [G, M, 72], each module's 72 features in its own order.
        let feat = SimpleVision::image(obs)
            .conv2d(&w.conv_w, Some(&w.conv_b), [1, 1], [0, 0], [1, 1], 1)
            .relu()
            .reshape([n, g, CONV_FEATURES])
            .transpose(0, 1);
        let hidden = w.b1.baddbmm(&feat, &w.w1, 1, 1).relu();
        let vision = w.b2.baddbmm(&hidden, &w.w2, 1, 1);
        let done = SimpleVision::done_flag(obs)
            .unsqueeze(0)
            .expand([g, n, 1], false);
        // The 1 → A maps as broadcast products: [1, M, 1] · [G, 1, A] + [G, 1, A].
        let action = (prev_action.unsqueeze(0) * &w.action_w + &w.action_b).relu();
        let reward = (reward.unsqueeze(0) * &w.reward_w + &w.reward_b).relu();
        Tensor::cat(&[vision, done, action, reward], 2).unbind(0)
    }
}

/// One linear map per unit, applied to all units in one batched matmul.
/// Input `[U, N, in]` → `[U, N, out]`.
#[derive(Debug)]
pub struct GroupLinear {
    pub(crate) weight: Tensor,
}

impl GroupLinear {
    /// Weights `0.01·N(0, 1)` like the reference's group layers.
    pub fn new(path: nn::Path, units: i64, inputs: i64, outputs: i64) -> GroupLinear {
        GroupLinear {
            weight: path.var(
                "w",
                &[units, inputs, outputs],
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.01,
                },
            ),
        }
    }

    /// `x`: `[U, N, in]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.bmm(&self.weight)
    }
}

/// A GRU cell whose input-to-hidden product can be computed ahead for every
/// step of a sequence (`input_gates`), leaving two calls per step for the
/// recurrent half.
#[derive(Debug)]
pub struct GruCell {
    w_ih: nn::Linear,
    w_hh: nn::Linear,
    hidden: i64,
}

impl GruCell {
    /// A GRU cell `inputs → hidden` with standard initialisation.
    pub fn new(path: nn::Path, inputs: i64, hidden: i64) -> GruCell {
        GruCell {
            w_ih: linear(&path / "ih", inputs, 3 * hidden, 1.0),
            w_hh: linear(&path / "hh", hidden, 3 * hidden, 1.0),
            hidden,
        }
    }

    /// Hidden size.
    pub fn hidden(&self) -> i64 {
        self.hidden
    }

    /// `x`: `[..., in]` → `[..., 3H]`.
    pub fn input_gates(&self, x: &Tensor) -> Tensor {
        self.w_ih.forward(x)
    }

    /// One step from precomputed input gates `gi` `[N, 3H]` and `h` `[N, H]`.
    pub fn step(&self, gi: &Tensor, h: &Tensor) -> Tensor {
        gru_update(gi, &self.w_hh.forward(h), h, self.hidden)
    }
}

/// The GRU update from input gates and hidden gates (PyTorch's gate order r, z, n).
pub fn gru_update(gi: &Tensor, gh: &Tensor, h: &Tensor, hidden: i64) -> Tensor {
    gru_update_along(gi, gh, h, hidden, gi.dim() as i64 - 1)
}

/// `gru_update` with the gates along axis `dim` (the fused BRIM cell keeps
/// the batch innermost).
pub fn gru_update_along(gi: &Tensor, gh: &Tensor, h: &Tensor, hidden: i64, dim: i64) -> Tensor {
    // Splits, not narrows: a split is one autograd node whose backward is one
    // cat, where each narrow's backward fills a zero tensor of the whole
    // input (docs/performance.md).
    let gi = gi.split_with_sizes([2 * hidden, hidden], dim);
    let gh = gh.split_with_sizes([2 * hidden, hidden], dim);
    let rz = (&gi[0] + &gh[0]).sigmoid().chunk(2, dim);
    let (r, z) = (&rz[0], &rz[1]);
    let n = (&gi[1] + r * &gh[1]).tanh();
    // (1 − z)·n + z·h  ==  n + z·(h − n)
    &n + z * (h - &n)
}

/// One GRU per unit, all units in one batched matmul. States `[U, N, H]`.
#[derive(Debug)]
pub struct GroupGru {
    pub(crate) w_ih: Tensor,
    pub(crate) w_hh: Tensor,
    pub(crate) b_ih: Tensor,
    pub(crate) b_hh: Tensor,
    hidden: i64,
}

impl GroupGru {
    /// `units` GRUs `inputs → hidden`, PyTorch's uniform(±1/√H) initialisation
    /// (the reference's all-ones init is a bug; bimrl-spec.md D9).
    pub fn new(path: nn::Path, units: i64, inputs: i64, hidden: i64) -> GroupGru {
        let bound = 1.0 / (hidden as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        GroupGru {
            w_ih: path.var("w_ih", &[units, inputs, 3 * hidden], init),
            w_hh: path.var("w_hh", &[units, hidden, 3 * hidden], init),
            b_ih: path.var("b_ih", &[units, 1, 3 * hidden], init),
            b_hh: path.var("b_hh", &[units, 1, 3 * hidden], init),
            hidden,
        }
    }

    /// `x` `[U, N, in]`, `h` `[U, N, H]` → new `h`.
    pub fn step(&self, x: &Tensor, h: &Tensor) -> Tensor {
        let gi = self.b_ih.baddbmm(x, &self.w_ih, 1, 1);
        let gh = self.b_hh.baddbmm(h, &self.w_hh, 1, 1);
        gru_update(&gi, &gh, h, self.hidden)
    }
}

/// Running mean and variance of a feature vector, kept as non-trainable
/// variables so they travel with the weights. Forward passes only read them;
/// the learner updates them explicitly (`update`) between training steps, so
/// actors and the learner's recompute always normalise identically.
#[derive(Debug)]
pub struct RunningNorm {
    mean: Tensor,
    var: Tensor,
    count: Tensor,
}

impl RunningNorm {
    /// Statistics of a `size`-vector, starting at mean 0, variance 1.
    pub fn new(path: nn::Path, size: i64) -> RunningNorm {
        let mean = path.zeros_no_train("mean", &[size]);
        let var = path.ones_no_train("var", &[size]);
        let mut count = path.zeros_no_train("count", &[1]);
        tch::no_grad(|| {
            let _ = count.fill_(1e-4);
        });
        RunningNorm { mean, var, count }
    }

    /// `(x − mean) / sqrt(var + 1e-8)`, clipped to ±10 as the reference does.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        ((x - &self.mean) / (&self.var + 1e-8).sqrt()).clamp(-10.0, 10.0)
    }

    /// `x / sqrt(var + 1e-8)`, clipped to ±10: a scale without a shift
    /// (VariBAD's reward normalisation by the return's deviation).
    pub fn scale(&self, x: &Tensor) -> Tensor {
        (x / (&self.var + 1e-8).sqrt()).clamp(-10.0, 10.0)
    }

    /// The inverse map without the clip: `x·sqrt(var + 1e-8) + mean`.
    pub fn denormalize(&self, x: &Tensor) -> Tensor {
        x * (&self.var + 1e-8).sqrt() + &self.mean
    }

    /// Folds a batch `[N, size]` into the statistics (parallel-variance update).
    pub fn update(&mut self, batch: &Tensor) {
        tch::no_grad(|| {
            let batch = batch
                .to_kind(Kind::Float)
                .reshape([-1, self.mean.size()[0]]);
            let n = batch.size()[0] as f64;
            // A non-finite batch would poison the statistics for good.
            if n == 0.0 || !bool::try_from(batch.isfinite().all()).unwrap_or(false) {
                return;
            }
            let b_mean = batch.mean_dim(0, false, Kind::Float);
            let b_var = batch.var_dim(0, false, false);
            let total = &self.count + n;
            let delta = &b_mean - &self.mean;
            let new_mean = &self.mean + &delta * n / &total;
            let m2 =
                &self.var * &self.count + b_var * n + delta.square() * &self.count * n / &total;
            let new_var = m2 / &total;
            self.mean.copy_(&new_mean);
            self.var.copy_(&new_var);
            self.count.copy_(&total);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Agent, ModelConfig};
    use tch::Device;

    #[test]
    fn stacked_embeddings_equal_each_module_run_alone() {
        let agent = Agent::new(&ModelConfig::bimrl(8), Device::Cpu, 4);
        let m = &agent.model;
        let mut parts = vec![m.encoder.sar()];
        parts.extend(
            [&m.world_model, &m.value_predictor, &m.controller]
                .into_iter()
                .flatten()
                .map(|l| l.embedding.sar()),
        );
        let bank = SarBank::new(parts.clone());
        assert!(bank.stacked.is_some(), "equal sizes must be stacked");
        tch::manual_seed(2);
        let opts = (Kind::Float, Device::Cpu);
        let obs = Tensor::cat(
            &[
                Tensor::randint(11, [6, OBS_DIM - 1], opts),
                Tensor::randint(2, [6, 1], opts),
            ],
            1,
        );
        let prev_action = Tensor::randint(7, [6, 1], opts);
        let reward = Tensor::rand([6, 1], opts);
        let got = bank.forward(&obs, &prev_action, &reward);
        assert_eq!(got.len(), parts.len());
        for (i, (g, p)) in got.iter().zip(&parts).enumerate() {
            let want = p.forward(&obs, &prev_action, &reward);
            let diff = (g - &want).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "module {i}: off by {diff}");
        }
    }
}
