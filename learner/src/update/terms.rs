//! The minibatch loss as named terms, each computed from the recomputed
//! outputs by its own function (PPO's three, the ELBO, level-2 value
//! prediction, the memory's two, RND), and their weighted sum, so that the
//! total reads as one line per coefficient.
//!
//! The term functions draw from the learner's RNG in a fixed order (ELBO
//! pairs, value-prediction pairs, retrieval times): the update-equality test
//! pins that order.

use std::collections::BTreeMap;

use common::model::{action_log_probs, policy_entropy, ExplorationBonus, SequenceOutput, OBS_DIM};
use common::rollout::TaskTrajectory;
use minigrid::splitmix::SplitMix64;
use tch::{Kind, Tensor};

use super::{
    decoder_latent, episode_ids, hyper_state, Learner, CLIPFRAC_BY_LAG, LAG_CLIPPED, LAG_STEPS,
};
use crate::batch::{tensor_to_per_task, TaskBatch};
use crate::losses::elbo::{kl_term, reconstruction_backward, sample_pairs, ElboData, PairSpec};
use crate::losses::masked_mean;
use crate::losses::ppo::{normalize, policy_loss, value_loss};
use crate::losses::regularizers::{hebbian_l2, retrieval_loss};
use crate::losses::value_prediction::value_prediction_loss;

/// Statistics a term reports, by `metrics.csv` key.
pub(super) type TermStats = BTreeMap<&'static str, f64>;

/// What the terms of one minibatch read: its tasks (the current ones first,
/// then the VAE buffer's), the recomputed outputs and the per-step targets of
/// the current tasks (zero on the buffer's).
pub(super) struct Minibatch<'a> {
    pub batch: TaskBatch,
    pub out: SequenceOutput,
    /// The update's tasks and which of them are this minibatch's.
    pub tasks: &'a [TaskTrajectory],
    pub chosen: &'a [usize],
    /// `[T, B]` valid steps of the current tasks: PPO's mask.
    pub policy_mask: Tensor,
    /// `[T, B]` GAE advantages, returns, the values they were computed with,
    /// and value-prediction targets.
    pub advantages: Tensor,
    pub returns: Tensor,
    pub old_values: Tensor,
    pub vp_targets: Tensor,
    /// `[T, B]` log-probabilities of the proximal policy PPO clips against:
    /// the behaviour policy's, or the current weights' for stale tasks
    /// (`Learner::proximal_policy`).
    pub prox_log_probs: Tensor,
    /// `[T, B]` weights of the advantages: 1, or the truncated ratio
    /// π_current / π_behaviour for stale tasks.
    pub behaviour_weights: Tensor,
}

impl Minibatch<'_> {
    fn rows(&self) -> i64 {
        self.batch.t_len * self.batch.b
    }

    fn flat_obs(&self) -> Tensor {
        self.batch.obs.reshape([self.rows(), OBS_DIM])
    }
}

/// PPO's terms, unweighted.
pub(super) struct PpoTerms {
    pub policy: Tensor,
    pub value: Tensor,
    pub entropy: Tensor,
}

/// The memory's terms, unweighted; absent where the variant has no such part.
pub(super) struct MemoryTerms {
    pub retrieval: Option<Tensor>,
    pub hebb_l2: Option<Tensor>,
}

/// The ELBO of a minibatch whose reconstruction gradients are already
/// taken (`Learner::elbo_terms`).
pub(super) struct ElboLoss {
    /// The ELBO's value; only its KL term still carries a graph.
    pub value: Tensor,
    /// `(latent · ∂reconstruction/∂latent).sum()`, weighted as in the loss:
    /// differentiated with the rest of the loss it passes the
    /// reconstruction's gradient on to the encoder. Its value means nothing.
    pub encoder_grad: Option<Tensor>,
}

/// The weighted terms of the total, named, so a term that swamps the others
/// shows in its share and a non-finite one can be named.
#[derive(Default)]
pub(super) struct WeightedSum {
    pub terms: Vec<(&'static str, Tensor)>,
    total: Option<Tensor>,
}

impl WeightedSum {
    /// Adds `coef · term` under `name` (an absent term adds nothing).
    pub fn add(&mut self, name: &'static str, term: Option<&Tensor>, coef: f64) {
        let Some(term) = term else { return };
        let weighted = if coef == 1.0 {
            term.shallow_clone()
        } else {
            term * coef
        };
        self.total = Some(match self.total.take() {
            Some(total) => total + &weighted,
            None => weighted.shallow_clone(),
        });
        self.terms.push((name, weighted));
    }

    /// The sum of every added term.
    pub fn total(&self) -> Tensor {
        self.total
            .as_ref()
            .map_or_else(|| Tensor::from(0f32), Tensor::shallow_clone)
    }
}

impl Learner {
    /// PPO's clipped surrogate, clipped value loss and entropy on the current
    /// tasks; also the clip fraction by policy lag (summed steps per bucket,
    /// divided after the epochs).
    pub(super) fn ppo_terms(&self, mb: &Minibatch, stats: &mut TermStats) -> PpoTerms {
        let p = &self.cfg.ppo;
        let out = &mb.out;
        let logp = action_log_probs(&out.logits, &mb.batch.actions);
        let entropy = masked_mean(&policy_entropy(&out.logits), &mb.policy_mask);
        let adv = if p.normalize_advantages {
            normalize(&mb.advantages, &mb.policy_mask)
        } else {
            mb.advantages.shallow_clone()
        };
        // The weights are ≥ 0, so weighting the advantage weights the
        // clipped surrogate's min term by term.
        let adv = adv * &mb.behaviour_weights;
        let pl = policy_loss(&logp, &mb.prox_log_probs, &adv, p.clip, &mb.policy_mask);
        let vl = value_loss(
            &out.values,
            &mb.old_values,
            &mb.returns,
            p.value_clip,
            &mb.policy_mask,
        );
        let lag_of = |i: usize| {
            (self.updates.saturating_sub(mb.tasks[i].policy_version) as usize)
                .min(CLIPFRAC_BY_LAG.len() - 1)
        };
        let clipped = tch::no_grad(|| {
            let ratio = (&logp - &mb.prox_log_probs).exp();
            let c = (ratio - 1.0).abs().gt(p.clip).to_kind(Kind::Float) * &mb.policy_mask;
            let per_task = |x: &Tensor| tensor_to_per_task(x, &mb.batch.layout);
            (per_task(&c), per_task(&mb.policy_mask))
        });
        for (j, &i) in mb.chosen.iter().enumerate() {
            let bucket = lag_of(i);
            let sum = |v: &[Vec<f32>]| v[j].iter().map(|&x| f64::from(x)).sum::<f64>();
            *stats.entry(LAG_CLIPPED[bucket]).or_insert(0.0) += sum(&clipped.0);
            *stats.entry(LAG_STEPS[bucket]).or_insert(0.0) += sum(&clipped.1);
        }
        stats.insert("losses/policy", pl.pg_loss.double_value(&[]));
        stats.insert("losses/value", vl.double_value(&[]));
        stats.insert("losses/entropy", entropy.double_value(&[]));
        stats.insert("losses/clipfrac", pl.clipfrac);
        stats.insert("losses/approx_kl", pl.approx_kl);
        PpoTerms {
            policy: pl.pg_loss,
            value: vl,
            entropy,
        }
    }

    /// The negative ELBO over every task of the minibatch (current and
    /// buffer): n-step reconstruction of states, rewards and actions from
    /// sampled (latent time, decode time) pairs, plus the KL term, each with
    /// its weight inside the ELBO. The reconstruction is differentiated here,
    /// in chunks of `elbo.chunk_pairs` pairs (`reconstruction_backward`), so
    /// the gradients must be zeroed before this runs; the caller adds
    /// `ElboLoss::encoder_grad` to the loss it differentiates.
    pub(super) fn elbo_terms(&mut self, mb: &Minibatch, stats: &mut TermStats) -> Option<ElboLoss> {
        let dec = self.decoders.as_ref()?;
        let e = &self.cfg.elbo;
        if e.coef <= 0.0 {
            return None;
        }
        let (m, mu, lv) = (
            decoder_latent(&mb.out)?,
            mb.out.latent_mean.as_ref()?,
            mb.out.latent_logvar.as_ref()?,
        );
        let all: Vec<usize> = (0..mb.batch.layout.tasks()).collect();
        let spec = PairSpec {
            times: e.elbo_times,
            decode: e.decode_times,
            horizons: 1 + dec.n_step() as usize,
            offset: 0,
        };
        let pairs = sample_pairs(&mut self.rng, &mb.batch.layout, &all, &spec, self.device)?;
        let rows = mb.rows();
        let data = ElboData {
            latent: &m,
            obs: &mb.flat_obs(),
            next_obs: &mb.batch.next_obs.reshape([rows, OBS_DIM]),
            actions: &mb.batch.actions.reshape([rows]),
            rewards: &mb.batch.rewards.reshape([rows]),
        };
        let scale = [e.state_coef, e.reward_coef, e.action_coef].map(|c| c * e.coef);
        let (rec, latent_grad) =
            reconstruction_backward(dec, &data, &pairs, e.horizon_discount, scale, e.chunk_pairs);
        let kl = kl_term(
            mu,
            lv,
            &mb.batch.valid,
            &mb.batch.inputs.task_start,
            e.kl_to_prior,
        );
        let elbo = &rec.state * e.state_coef
            + &rec.reward * e.reward_coef
            + &rec.action * e.action_coef
            + &kl * e.kl_weight;
        stats.insert("losses/elbo_state", rec.state.double_value(&[]));
        stats.insert("losses/elbo_reward", rec.reward.double_value(&[]));
        stats.insert("losses/elbo_action", rec.action.double_value(&[]));
        stats.insert("losses/elbo_kl", kl.double_value(&[]));
        Some(ElboLoss {
            value: elbo,
            encoder_grad: latent_grad.map(|g| (&m * g).sum(Kind::Float)),
        })
    }

    /// Level 2's value prediction on the current tasks: its decoder predicts
    /// the value targets of 1 + n steps from (state, action) pairs, the
    /// targets drawn one step later from the same stream of times.
    pub(super) fn value_prediction_terms(
        &mut self,
        mb: &Minibatch,
        stats: &mut TermStats,
    ) -> Option<Tensor> {
        let dec = self.decoders.as_ref()?;
        let o2 = mb.out.value_predictor_out.as_ref()?;
        let v = &self.cfg.value_prediction;
        if v.coef <= 0.0 {
            return None;
        }
        let current: Vec<usize> = (0..mb.chosen.len()).collect();
        let mut rng_pairs = SplitMix64::for_seed(self.rng.next_u64());
        let mut rng_targets = rng_pairs.clone();
        let mut spec = PairSpec {
            times: v.times,
            decode: v.decode_times,
            horizons: 1 + dec.value_n_step() as usize,
            offset: 0,
        };
        let layout = &mb.batch.layout;
        let pairs = sample_pairs(&mut rng_pairs, layout, &current, &spec, self.device);
        spec.offset = 1;
        let targets = sample_pairs(&mut rng_targets, layout, &current, &spec, self.device);
        let rows = mb.rows();
        let vp = value_prediction_loss(
            dec,
            &o2.reshape([rows, -1]),
            &mb.flat_obs(),
            &mb.batch.actions.reshape([rows]),
            &mb.vp_targets.reshape([rows]),
            &pairs?,
            &targets?,
        )?;
        stats.insert("losses/value_prediction", vp.double_value(&[]));
        Some(vp)
    }

    /// The memory's terms: retrieval (the episodic read regressed on stored
    /// values at random query times) and the L2 of the Hebbian
    /// meta-parameters (its own coefficient inside).
    pub(super) fn memory_terms(&mut self, mb: &Minibatch, stats: &mut TermStats) -> MemoryTerms {
        let mut terms = MemoryTerms {
            retrieval: None,
            hebb_l2: None,
        };
        let Some(mem) = &self.agent.model.memory else {
            return terms;
        };
        let ml = &self.cfg.memory_loss;
        if let (true, Some(events)) = (ml.retrieval_coef > 0.0, &mb.out.memory_events) {
            let q = ml.retrieval_events.max(1);
            let layout = &mb.batch.layout;
            // Drawn task by task (the layout does not change the draws),
            // then gathered per lane: a lane holds q queries per task.
            let mut per_lane: Vec<Vec<i64>> = vec![Vec::new(); layout.lanes];
            for (j, &len) in layout.lengths.iter().enumerate() {
                for _ in 0..q {
                    let t = (self.rng.next_u64() % len.max(1) as u64) as usize;
                    if len > 0 {
                        per_lane[layout.lane[j]].push((layout.start[j] + t) as i64);
                    }
                }
            }
            let width = per_lane.iter().map(Vec::len).max().unwrap_or(0).max(1);
            let (mut times, mut mask) = (Vec::new(), Vec::new());
            for lane in &per_lane {
                times.extend(lane.iter().copied().chain(std::iter::repeat(0)).take(width));
                mask.extend((0..width).map(|i| if i < lane.len() { 1f32 } else { 0.0 }));
            }
            let shape = [layout.lanes as i64, width as i64];
            let times = Tensor::from_slice(&times)
                .reshape(shape)
                .to_device(self.device);
            let mask = Tensor::from_slice(&mask)
                .reshape(shape)
                .to_device(self.device);
            let episode = episode_ids(&mb.batch, self.device);
            let rl = retrieval_loss(mem, events, &episode, &mb.policy_mask, &times, &mask);
            stats.insert("losses/memory_retrieval", rl.double_value(&[]));
            terms.retrieval = Some(rl);
        }
        if ml.hebb_l2 > 0.0 && mem.hebbian_enabled() {
            let l2 = hebbian_l2(&mem.hebbian.a, &mem.hebbian.b, ml.hebb_l2);
            stats.insert("losses/hebb_l2", l2.double_value(&[]));
            terms.hebb_l2 = Some(l2);
        }
        terms
    }

    /// The RND predictor's loss on the valid steps (BeBold on observations,
    /// HyperX on hyper-states).
    pub(super) fn rnd_terms(&self, mb: &Minibatch, stats: &mut TermStats) -> Option<Tensor> {
        let rnd = self.rnd.as_ref()?;
        let rows = mb.rows();
        let valid_rows = mb.batch.valid.reshape([rows]).nonzero().squeeze_dim(1);
        let input = match self.agent.config().exploration {
            ExplorationBonus::HyperX => {
                hyper_state(&mb.out, &mb.batch.next_obs).map(|h| h.detach())
            }
            _ => Some(mb.batch.next_obs.reshape([rows, OBS_DIM])),
        }?;
        let rl = rnd.loss(&input.index_select(0, &valid_rows));
        stats.insert("losses/rnd", rl.double_value(&[]));
        Some(rl)
    }
}
