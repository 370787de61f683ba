//! Training-only heads: the state, reward and action (inverse dynamics)
//! decoders of the ELBO with their n-step GRU extension, and the level-2
//! n-step value decoder (bimrl-spec.md §1 "Decoders", §2). They live in their
//! own VarStore: actors never receive them.
//!
//! Each decoder takes a batch of `P` (latent, time) pairs and predicts
//! `1 + n_step` horizons: a one-step head from an MLP over the latent and the
//! embedded inputs, then a GRU started from that MLP's features and fed the
//! following embedded inputs, with one output head per extra horizon.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::config::{DecoderConfig, ModelConfig, NUM_ACTIONS, OBS_DIM};
use super::layers::{linear, GruCell};

/// The shared body: embedded inputs → MLP, optional n-step GRU.
#[derive(Debug)]
struct Body {
    fc1: nn::Linear,
    fc2: nn::Linear,
    head: nn::Linear,
    n_step: Option<NStep>,
}

#[derive(Debug)]
struct NStep {
    init1: nn::Linear,
    init2: nn::Linear,
    gru: GruCell,
    heads: Vec<nn::Linear>,
}

impl Body {
    /// `extra` horizons beyond the one-step head.
    fn new(
        path: nn::Path,
        inputs: i64,
        cfg: &DecoderConfig,
        extra: i64,
        step_inputs: i64,
        out: i64,
    ) -> Body {
        let hid = cfg.hidden;
        let n_step = (extra > 0).then(|| NStep {
            init1: linear(&path / "nstep_init1", hid, hid, 1.0),
            init2: linear(&path / "nstep_init2", hid, cfg.n_step_hidden, 1.0),
            gru: GruCell::new(&path / "nstep_gru", step_inputs, cfg.n_step_hidden),
            heads: (0..extra)
                .map(|i| {
                    linear(
                        &path / format!("nstep_head{i}"),
                        cfg.n_step_hidden,
                        out,
                        1.0,
                    )
                })
                .collect(),
        });
        Body {
            fc1: linear(&path / "fc1", inputs, hid, 1.0),
            fc2: linear(&path / "fc2", hid, hid, 1.0),
            head: linear(&path / "head", hid, out, 1.0),
            n_step,
        }
    }

    fn features(&self, x: &Tensor) -> Tensor {
        self.fc2.forward(&self.fc1.forward(x).relu()).relu()
    }

    /// The one-step head alone, `x [P, in]` → `[P, out]`: horizon 0 of
    /// [`Body::forward`], without the n-step GRU.
    fn one_step(&self, x: &Tensor) -> Tensor {
        self.head.forward(&self.features(x))
    }

    /// `x [P, in]`, `steps [n][P, step_in]` → `[P, 1 + n, out]`.
    fn forward(&self, x: &Tensor, steps: &[Tensor]) -> Tensor {
        let feat = self.features(x);
        let mut outs = vec![self.head.forward(&feat)];
        if let Some(ns) = &self.n_step {
            let mut h = ns.init2.forward(&ns.init1.forward(&feat).relu());
            for (head, input) in ns.heads.iter().zip(steps) {
                h = ns.gru.step(&ns.gru.input_gates(input), &h);
                outs.push(head.forward(&h));
            }
        }
        Tensor::stack(&outs, 1)
    }

    fn horizons(&self) -> usize {
        1 + self.n_step.as_ref().map_or(0, |n| n.heads.len())
    }
}

/// All training-only heads of a model config.
#[derive(Debug)]
pub struct Decoders {
    state_embed: nn::Linear,
    action_embed: nn::Linear,
    state: Option<Body>,
    reward: Option<Body>,
    action: Option<Body>,
    value: Option<(nn::Linear, nn::Linear, Body)>,
    n_step: i64,
}

impl Decoders {
    /// `None` when the config has no decoders (RL²).
    pub fn new(path: nn::Path, cfg: &ModelConfig) -> Option<Decoders> {
        let d = cfg.decoders.as_ref()?;
        let latent = Self::latent_size(cfg);
        let (se, ae, n) = (d.state_embed, d.action_embed, d.n_step);
        let value = cfg.brim.as_ref().filter(|b| b.value_predictor).map(|b| {
            let p = &path / "value";
            (
                linear(&p / "state_embed", OBS_DIM, se, 1.0),
                linear(&p / "action_embed", 1, ae, 1.0),
                Body::new(
                    &p / "body",
                    b.value_predictor_out + se + ae,
                    d,
                    d.value_n_step,
                    ae,
                    1,
                ),
            )
        });
        Some(Decoders {
            state_embed: linear(&path / "state_embed", OBS_DIM, se, 1.0),
            action_embed: linear(&path / "action_embed", 1, ae, 1.0),
            state: d
                .state
                .then(|| Body::new(&path / "state", latent + se + ae, d, n, ae, OBS_DIM)),
            reward: d
                .reward
                .then(|| Body::new(&path / "reward", latent + se + ae, d, n, se + ae, 1)),
            action: d
                .action
                .then(|| Body::new(&path / "action", latent + 2 * se, d, n, se, NUM_ACTIONS)),
            value,
            n_step: d.n_step,
        })
    }

    /// The decoder latent: z ‖ o1 when the world model is on, else z.
    pub fn latent_size(cfg: &ModelConfig) -> i64 {
        cfg.encoder.latent
            + cfg
                .brim
                .as_ref()
                .filter(|b| b.world_model)
                .map_or(0, |b| b.world_model_out)
    }

    /// Extra horizons the ELBO decoders predict (0 = one-step).
    pub fn n_step(&self) -> i64 {
        self.n_step
    }

    /// Extra horizons the value decoder predicts (0 without one).
    pub fn value_n_step(&self) -> i64 {
        self.value
            .as_ref()
            .map_or(0, |(_, _, body)| body.horizons() as i64 - 1)
    }

    /// The shared state embedding `[…, se]` of observations `[…, 148]`.
    pub fn embed_states(&self, s: &Tensor) -> Tensor {
        self.state_embed.forward(s).relu()
    }

    /// The shared action embedding `[…, ae]` of int64 actions `[…]`.
    pub fn embed_actions(&self, a: &Tensor) -> Tensor {
        self.action_embed
            .forward(&a.to_kind(Kind::Float).unsqueeze(-1))
            .relu()
    }

    /// Predicted next states `[P, 1 + n, 148]` from the latent `[P, d]`, the
    /// embedded `s_j [P, se]` and embedded actions `a_j.. [P, 1 + n, ae]`
    /// ([`Decoders::embed_states`], [`Decoders::embed_actions`]). The ELBO
    /// embeds each frame once and gathers the embeddings per pair (a pair's
    /// rows repeat across pairs).
    pub fn predict_states(
        &self,
        latent: &Tensor,
        s_j: &Tensor,
        actions: &Tensor,
    ) -> Option<Tensor> {
        let body = self.state.as_ref()?;
        let a = actions.unbind(1);
        let x = Tensor::cat(&[latent, s_j, &a[0]], 1);
        Some(body.forward(&x, &a[1..body.horizons()]))
    }

    /// Success logits `[P, 1 + n]` of r_{j+1}.. from the latent, the embedded
    /// next states `s_{j+1}.. [P, 1 + n, se]` and embedded actions
    /// `a_j.. [P, 1 + n, ae]`.
    pub fn predict_rewards(
        &self,
        latent: &Tensor,
        next_states: &Tensor,
        actions: &Tensor,
    ) -> Option<Tensor> {
        let body = self.reward.as_ref()?;
        let steps = Tensor::cat(&[next_states, actions], 2).unbind(1);
        let x = Tensor::cat(&[latent, &steps[0]], 1);
        Some(body.forward(&x, &steps[1..body.horizons()]).squeeze_dim(2))
    }

    /// Action logits `[P, 1 + n, 7]` of a_j.. from the latent and the embedded
    /// states `s_j, s_{j+1}, … [P, 2 + n, se]` (inverse dynamics).
    pub fn predict_actions(&self, latent: &Tensor, states: &Tensor) -> Option<Tensor> {
        let body = self.action.as_ref()?;
        let s = states.unbind(1);
        let x = Tensor::cat(&[latent, &s[0], &s[1]], 1);
        Some(body.forward(&x, &s[2..1 + body.horizons()]))
    }

    /// The one-step predictions of every ELBO decoder for `M` transitions,
    /// from the latent `[M, d]` and the embedded state `[M, se]`, next state
    /// `[M, se]` and action `[M, ae]`: next states `[M, 148]`, success
    /// logits `[M]`, action logits `[M, 7]` (each `None` without its
    /// decoder). Horizon 0 of the `predict_*` calls, without their n-step
    /// GRUs: what the curiosity bonuses read.
    pub fn one_step_predictions(
        &self,
        latent: &Tensor,
        state: &Tensor,
        next_state: &Tensor,
        action: &Tensor,
    ) -> (Option<Tensor>, Option<Tensor>, Option<Tensor>) {
        let state_pred = self
            .state
            .as_ref()
            .map(|b| b.one_step(&Tensor::cat(&[latent, state, action], 1)));
        let reward = self.reward.as_ref().map(|b| {
            b.one_step(&Tensor::cat(&[latent, next_state, action], 1))
                .squeeze_dim(1)
        });
        let action_logits = self
            .action
            .as_ref()
            .map(|b| b.one_step(&Tensor::cat(&[latent, state, next_state], 1)));
        (state_pred, reward, action_logits)
    }

    /// Level-2 value predictions `[P, 1 + n]` of G(s_{j+1}).. from o2 `[P, 16]`,
    /// `s_j` and actions `a_j.. [P, 1 + n]`.
    pub fn predict_values(&self, o2: &Tensor, s_j: &Tensor, actions: &Tensor) -> Option<Tensor> {
        let (se, ae, body) = self.value.as_ref()?;
        let emb_a = |a: &Tensor| ae.forward(&a.to_kind(Kind::Float).unsqueeze(-1)).relu();
        let x = Tensor::cat(
            &[
                o2.shallow_clone(),
                se.forward(s_j).relu(),
                emb_a(&actions.select(1, 0)),
            ],
            1,
        );
        let steps: Vec<Tensor> = (1..body.horizons() as i64)
            .map(|i| emb_a(&actions.select(1, i)))
            .collect();
        Some(body.forward(&x, &steps).squeeze_dim(2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ModelConfig;
    use tch::Device;

    #[test]
    fn one_step_predictions_are_horizon_zero_of_the_full_decoders() {
        tch::manual_seed(7);
        let cfg = ModelConfig::preset("bimrl", 20).expect("bimrl");
        let vs = nn::VarStore::new(Device::Cpu);
        let dec = Decoders::new(vs.root(), &cfg).expect("decoders");
        let (m, h) = (6, 1 + dec.n_step());
        let latent = Tensor::randn([m, Decoders::latent_size(&cfg)], (Kind::Float, Device::Cpu));
        let states = Tensor::rand([m, 1 + h, OBS_DIM], (Kind::Float, Device::Cpu));
        let actions = Tensor::randint(7, [m, h], (Kind::Int64, Device::Cpu));
        let (s_j, next) = (states.select(1, 0), states.narrow(1, 1, h));
        let (e_s, e_a) = (dec.embed_states(&states), dec.embed_actions(&actions));
        let e_next = e_s.narrow(1, 1, h);
        let full_states = dec
            .predict_states(&latent, &e_s.select(1, 0), &e_a)
            .expect("state");
        let full_rewards = dec.predict_rewards(&latent, &e_next, &e_a).expect("reward");
        let full_actions = dec.predict_actions(&latent, &e_s).expect("action");
        let (one_s, one_r, one_a) = dec.one_step_predictions(
            &latent,
            &dec.embed_states(&s_j),
            &dec.embed_states(&next.select(1, 0)),
            &dec.embed_actions(&actions.select(1, 0)),
        );
        let close = |a: &Tensor, b: &Tensor| {
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "one-step differs by {diff}");
        };
        close(&one_s.expect("state"), &full_states.select(1, 0));
        close(&one_r.expect("reward"), &full_rewards.select(1, 0));
        close(&one_a.expect("action"), &full_actions.select(1, 0));
        // The later horizons read the later actions: another last action
        // moves the last horizon and no other.
        let other = Tensor::cat(
            &[
                actions.narrow(1, 0, h - 1),
                (actions.narrow(1, h - 1, 1) + 1).remainder(7),
            ],
            1,
        );
        let moved = dec
            .predict_states(&latent, &e_s.select(1, 0), &dec.embed_actions(&other))
            .expect("state");
        close(&moved.narrow(1, 0, h - 1), &full_states.narrow(1, 0, h - 1));
        let last = (moved.select(1, h - 1) - full_states.select(1, h - 1))
            .abs()
            .max()
            .double_value(&[]);
        assert!(last > 0.0, "the last horizon ignores its action");
    }

    #[test]
    fn the_no_nstep_ablation_keeps_the_value_decoders_horizon() {
        for (preset, elbo, value) in [("bimrl", 2, 2), ("bimrl-no-nstep", 0, 2)] {
            let cfg = ModelConfig::preset(preset, 20).expect(preset);
            let vs = nn::VarStore::new(Device::Cpu);
            let dec = Decoders::new(vs.root(), &cfg).expect("decoders");
            assert_eq!(
                (dec.n_step(), dec.value_n_step()),
                (elbo, value),
                "{preset}"
            );
            let p = 5;
            let o2 = Tensor::zeros([p, 16], (Kind::Float, Device::Cpu));
            let s = Tensor::zeros([p, OBS_DIM], (Kind::Float, Device::Cpu));
            let a = Tensor::zeros([p, 1 + value], (Kind::Int64, Device::Cpu));
            let pred = dec.predict_values(&o2, &s, &a).expect("value decoder");
            assert_eq!(pred.size(), [p, 1 + value], "{preset}");
            let states = dec
                .predict_states(
                    &Tensor::zeros([p, 16], (Kind::Float, Device::Cpu)),
                    &dec.embed_states(&s),
                    &dec.embed_actions(&a),
                )
                .expect("state decoder");
            assert_eq!(states.size()[1], 1 + elbo, "{preset}");
        }
    }
}
