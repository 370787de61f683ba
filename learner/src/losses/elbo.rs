//! The ELBO of the task-inference VAE with the paper's n-step factorisation:
//! state, reward (success) and action (inverse dynamics) decoders predict
//! 1 + n steps ahead from a latent time t and a decode time j anywhere in the
//! task (H+), with horizon discount; plus KL(q_t ‖ q_{t−1}) (VariBAD,
//! Zintgraf et al. 2020, https://arxiv.org/abs/1910.08348 eq. 5).

use common::model::decoders::Decoders;
use minigrid::splitmix::SplitMix64;
use tch::{Device, Kind, Reduction, Tensor};

use super::masked_mean;
use crate::batch::Layout;

/// KL(N(μ₁, σ₁²) ‖ N(μ₂, σ₂²)) summed over the last dimension.
pub fn gaussian_kl(mu1: &Tensor, logvar1: &Tensor, mu2: &Tensor, logvar2: &Tensor) -> Tensor {
    let kl = (logvar2 - logvar1) + (logvar1.exp() + (mu1 - mu2).square()) / logvar2.exp() - 1.0;
    kl.sum_dim_intlist(-1, false, Kind::Float) * 0.5
}

/// Per-step KL of the posterior sequence `[T, B, d]` to the previous
/// posterior (N(0, I) at a task's first step: the first of the sequence and
/// wherever `task_start [T, B]` is 1) or, with `to_prior`, to N(0, I).
pub fn sequence_kl(mu: &Tensor, logvar: &Tensor, task_start: &Tensor, to_prior: bool) -> Tensor {
    let zeros = mu.get(0).zeros_like().unsqueeze(0);
    if to_prior {
        let z = mu.zeros_like();
        return gaussian_kl(mu, logvar, &z, &z);
    }
    let t = mu.size()[0];
    // A task packed behind another in its lane starts from the prior, not
    // from the other task's last posterior.
    let carry = task_start.ones_like().g_sub(task_start).unsqueeze(2);
    let prev_mu = Tensor::cat(&[zeros.shallow_clone(), mu.narrow(0, 0, t - 1)], 0) * &carry;
    let prev_logvar = Tensor::cat(&[zeros, logvar.narrow(0, 0, t - 1)], 0) * carry;
    gaussian_kl(mu, logvar, &prev_mu, &prev_logvar)
}

/// Decode pairs sampled over a flattened `[T·B]` time-major batch.
pub struct DecodePairs {
    /// `[P]` rows of the latent time t.
    pub latent_rows: Tensor,
    /// `[P, 1 + n]` rows of the decode times j, j+1, … (clamped inside the task).
    pub rows: Tensor,
    /// `[P, 1 + n]` 1 where j + i lies inside the task.
    pub valid: Tensor,
}

/// Which decode pairs to draw for each task: `times` latent times ×
/// `decode` decode times, `horizons` (1 + n) targets each, the target of
/// horizon i at decode time + `offset` + i.
#[derive(Clone, Copy, Debug)]
pub struct PairSpec {
    /// Latent times per task.
    pub times: usize,
    /// Decode times per latent time.
    pub decode: usize,
    /// Targets per pair: 1 + n.
    pub horizons: usize,
    /// Steps from the decode time to the first target.
    pub offset: usize,
}

/// Decode pairs over a `[T, B]` batch laid out as `layout`, for its tasks
/// `tasks` (drawn task by task in that order, so the draws do not depend on
/// the layout); `None` when every chosen task is empty.
pub fn sample_pairs(
    rng: &mut SplitMix64,
    layout: &Layout,
    tasks: &[usize],
    spec: &PairSpec,
    device: Device,
) -> Option<DecodePairs> {
    let mut latent_rows = Vec::new();
    let mut rows = Vec::new();
    let mut valid = Vec::new();
    for &j in tasks {
        let len = layout.lengths[j];
        if len == 0 {
            continue;
        }
        for _ in 0..spec.times {
            let t = (rng.next_u64() % len as u64) as usize;
            for _ in 0..spec.decode {
                let d = (rng.next_u64() % len as u64) as usize;
                latent_rows.push(layout.cell(j, t) as i64);
                for i in 0..spec.horizons {
                    let u = d + spec.offset + i;
                    rows.push(layout.cell(j, u.min(len - 1)) as i64);
                    valid.push(if u < len { 1f32 } else { 0.0 });
                }
            }
        }
    }
    if latent_rows.is_empty() {
        return None;
    }
    let p = latent_rows.len() as i64;
    let h = spec.horizons as i64;
    Some(DecodePairs {
        latent_rows: Tensor::from_slice(&latent_rows).to_device(device),
        rows: Tensor::from_slice(&rows).reshape([p, h]).to_device(device),
        valid: Tensor::from_slice(&valid).reshape([p, h]).to_device(device),
    })
}

/// Flattened `[T·B, …]` views of a batch the ELBO reads.
pub struct ElboData<'a> {
    /// `[T·B, d]` decoder latent (z ‖ o1).
    pub latent: &'a Tensor,
    /// `[T·B, 148]` observations acted on.
    pub obs: &'a Tensor,
    /// `[T·B, 148]` next observations.
    pub next_obs: &'a Tensor,
    /// `[T·B]` int64 actions.
    pub actions: &'a Tensor,
    /// `[T·B]` extrinsic rewards.
    pub rewards: &'a Tensor,
}

/// The ELBO's terms (each already averaged).
#[derive(Debug)]
pub struct ElboTerms {
    /// State-prediction MSE.
    pub state: Tensor,
    /// Success BCE.
    pub reward: Tensor,
    /// Action NLL.
    pub action: Tensor,
}

fn horizon_weights(horizons: i64, discount: f64, like: &Tensor) -> Tensor {
    let w: Vec<f32> = (0..horizons)
        .map(|i| discount.powi(i as i32) as f32)
        .collect();
    Tensor::from_slice(&w).to_device(like.device()).unsqueeze(0)
}

impl DecodePairs {
    /// Pairs `start .. start + len`.
    fn narrow(&self, start: i64, len: i64) -> DecodePairs {
        DecodePairs {
            latent_rows: self.latent_rows.narrow(0, start, len),
            rows: self.rows.narrow(0, start, len),
            valid: self.valid.narrow(0, start, len),
        }
    }
}

/// The reconstruction terms over the sampled pairs (the caller adds the
/// KL), with their gradient already taken, `chunk` pairs at a time: each
/// chunk's graph is built, differentiated and freed before the next, so the
/// decoders' activations are bounded by the chunk instead of growing with
/// the tasks of a minibatch (24 × 24 pairs per task; at ~170 tasks per
/// update they were most of the learner's peak memory). The decoders'
/// gradients accumulate in place; the latent's comes back as `latent_grad`,
/// for the caller to pass on to the encoder (`(latent · grad).sum()` in its
/// own backward). `scale` weighs the state, reward and action terms in that
/// gradient. The returned terms hold values only; a minibatch's loss and
/// gradients equal the unchunked ones up to the order of float sums.
pub fn reconstruction_backward(
    dec: &Decoders,
    data: &ElboData,
    pairs: &DecodePairs,
    discount: f64,
    scale: [f64; 3],
    chunk: usize,
) -> (ElboTerms, Option<Tensor>) {
    let p = pairs.rows.size()[0];
    let leaf = |x: &Tensor| x.detach().set_requires_grad(true);
    let latent = leaf(data.latent);
    // Each frame's embedded state, next state and action, once: the pairs
    // gather them (a task's 24 × 24 pairs at 3 horizons read each of its
    // frames ~5 times, and the reward and action decoders both embedded
    // each read), and their gradients come back like the latent's.
    let embedded = FrameEmbeddings {
        obs: dec.embed_states(data.obs),
        next_obs: dec.embed_states(data.next_obs),
        actions: dec.embed_actions(data.actions),
    };
    let leaves = FrameEmbeddings {
        obs: leaf(&embedded.obs),
        next_obs: leaf(&embedded.next_obs),
        actions: leaf(&embedded.actions),
    };
    let chunk_data = ElboData {
        latent: &latent,
        ..*data
    };
    let zero = || Tensor::zeros([], (Kind::Float, data.latent.device()));
    let mut sums = ElboTerms {
        state: zero(),
        reward: zero(),
        action: zero(),
    };
    let step = chunk.max(1) as i64;
    let mut start = 0;
    while start < p {
        let len = step.min(p - start);
        let part = reconstruction_over(
            dec,
            &chunk_data,
            &leaves,
            &pairs.narrow(start, len),
            discount,
            p,
        );
        let loss = &part.state * scale[0] + &part.reward * scale[1] + &part.action * scale[2];
        if loss.requires_grad() {
            loss.backward();
        }
        tch::no_grad(|| {
            sums.state += part.state.detach();
            sums.reward += part.reward.detach();
            sums.action += part.action.detach();
        });
        start += len;
    }
    let into_embeddings: Vec<Tensor> = [
        (&embedded.obs, &leaves.obs),
        (&embedded.next_obs, &leaves.next_obs),
        (&embedded.actions, &leaves.actions),
    ]
    .into_iter()
    .filter_map(|(e, l)| {
        let g = l.grad();
        (g.defined() && e.requires_grad()).then(|| (e * g).sum(Kind::Float))
    })
    .collect();
    if !into_embeddings.is_empty() {
        Tensor::stack(&into_embeddings, 0)
            .sum(Kind::Float)
            .backward();
    }
    let grad = latent.grad();
    (sums, grad.defined().then_some(grad))
}

/// The decoders' shared embeddings of every frame `[T·B, …]`.
struct FrameEmbeddings {
    obs: Tensor,
    next_obs: Tensor,
    actions: Tensor,
}

/// The terms over `pairs` as sums divided by `denominator` pairs (all of
/// the minibatch's, when `pairs` is one chunk of them).
fn reconstruction_over(
    dec: &Decoders,
    data: &ElboData,
    emb: &FrameEmbeddings,
    pairs: &DecodePairs,
    discount: f64,
    denominator: i64,
) -> ElboTerms {
    let p = pairs.rows.size()[0];
    let h = pairs.rows.size()[1];
    let m = data.latent.index_select(0, &pairs.latent_rows);
    let flat_rows = pairs.rows.reshape([-1]);
    let gather = |x: &Tensor| x.index_select(0, &flat_rows);
    let actions = gather(data.actions).reshape([p, h]);
    let e_actions = gather(&emb.actions).reshape([p, h, -1]);
    let e_next = gather(&emb.next_obs).reshape([p, h, -1]);
    let e_s_j = emb.obs.index_select(0, &pairs.rows.select(1, 0));
    let weights = horizon_weights(h, discount, &m) * &pairs.valid; // [P, H]
    let mut terms = ElboTerms {
        state: Tensor::zeros([], (Kind::Float, m.device())),
        reward: Tensor::zeros([], (Kind::Float, m.device())),
        action: Tensor::zeros([], (Kind::Float, m.device())),
    };
    if let Some(pred) = dec.predict_states(&m, &e_s_j, &e_actions) {
        let next = gather(data.next_obs).reshape([p, h, -1]);
        // One fused op and node instead of sub + square (the same bits, and
        // the same gradient: test below): on a minibatch's [6912, 3, 148]
        // forward 3.9-4.5 against 7.3-9.8 ms, backward 9.5-10.2 against
        // 11.6-16.9 ms (torch 2.15, 1 thread, 22 Dec 2026).
        let err = pred
            .mse_loss(&next, Reduction::None)
            .mean_dim(2, false, Kind::Float); // [P, H]
        terms.state = (err * &weights).sum(Kind::Float) / denominator as f64;
    }
    if let Some(logits) = dec.predict_rewards(&m, &e_next, &e_actions) {
        let success = gather(data.rewards)
            .reshape([p, h])
            .gt(0.0)
            .to_kind(Kind::Float);
        let bce = logits.binary_cross_entropy_with_logits::<Tensor>(
            &success,
            None,
            None,
            Reduction::None,
        );
        terms.reward = (bce * &weights).sum(Kind::Float) / denominator as f64;
    }
    let states = Tensor::cat(&[e_s_j.unsqueeze(1), e_next], 1); // [P, 1 + H, se]
    if let Some(logits) = dec.predict_actions(&m, &states) {
        let nll = -logits
            .log_softmax(-1, Kind::Float)
            .gather(2, &actions.unsqueeze(2), false)
            .squeeze_dim(2);
        terms.action = (nll * &weights).sum(Kind::Float) / denominator as f64;
    }
    terms
}

/// KL term averaged over real steps (`valid [T, B]`), each task's first
/// step (`task_start [T, B]`) against N(0, I).
pub fn kl_term(
    mu: &Tensor,
    logvar: &Tensor,
    valid: &Tensor,
    task_start: &Tensor,
    to_prior: bool,
) -> Tensor {
    masked_mean(&sequence_kl(mu, logvar, task_start, to_prior), valid)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The state term's fused squared error is `(pred − next)²` to the bit,
    /// and so is its gradient (both scale by 2 exactly), so the change from
    /// `square` left every update as it was.
    #[test]
    fn the_fused_squared_error_has_squares_bits_and_gradient() {
        // One set of inputs for both paths: the global seed is shared with
        // the tests running on other threads, so reseeding per path races.
        let opts = (Kind::Float, Device::Cpu);
        let pred_data = Tensor::randn([64, 3, 148], opts);
        let next = Tensor::randn([64, 3, 148], opts);
        let weights = Tensor::rand([64, 3], opts);
        let grads = |fused: bool| {
            let pred = pred_data.copy().set_requires_grad(true);
            let err = if fused {
                pred.mse_loss(&next, Reduction::None)
            } else {
                (&pred - &next).square()
            };
            let loss = (err.mean_dim(2, false, Kind::Float) * &weights).sum(Kind::Float);
            loss.backward();
            (err.detach(), pred.grad())
        };
        let (err_a, grad_a) = grads(false);
        let (err_b, grad_b) = grads(true);
        assert!(err_a.equal(&err_b), "forward differs");
        assert!(grad_a.equal(&grad_b), "gradient differs");
    }

    #[test]
    fn gaussian_kl_by_hand() {
        let t = |v: &[f32]| Tensor::from_slice(v).reshape([1, -1]);
        // KL(N(0,1) ‖ N(0,1)) = 0.
        assert!(
            gaussian_kl(&t(&[0.0]), &t(&[0.0]), &t(&[0.0]), &t(&[0.0]))
                .double_value(&[0])
                .abs()
                < 1e-7
        );
        // KL(N(1,1) ‖ N(0,1)) = 0.5.
        assert!(
            (gaussian_kl(&t(&[1.0]), &t(&[0.0]), &t(&[0.0]), &t(&[0.0])).double_value(&[0]) - 0.5)
                .abs()
                < 1e-6
        );
        // KL(N(0,e²) ‖ N(0,1)) with logvar 2: 0.5·(e² − 1 − 2) = 2.1945.
        let got = gaussian_kl(&t(&[0.0]), &t(&[2.0]), &t(&[0.0]), &t(&[0.0])).double_value(&[0]);
        assert!((got - 0.5 * (2f64.exp() - 3.0)).abs() < 1e-5, "{got}");
        // KL(N(0,1) ‖ N(2, e⁰)) summed over 2 dims = 2·(0.5·4) = 4.
        let got = gaussian_kl(
            &t(&[0.0, 0.0]),
            &t(&[0.0, 0.0]),
            &t(&[2.0, 2.0]),
            &t(&[0.0, 0.0]),
        )
        .double_value(&[0]);
        assert!((got - 4.0).abs() < 1e-6);
    }

    #[test]
    fn sequence_kl_uses_the_previous_posterior() {
        // [T = 2, B = 1, d = 1]: μ = [1, 1], logvar 0: KL_0 = 0.5 (vs N(0,1)), KL_1 = 0.
        let mu = Tensor::from_slice(&[1.0f32, 1.0]).reshape([2, 1, 1]);
        let lv = mu.zeros_like();
        let starts = Tensor::from_slice(&[1.0f32, 0.0]).reshape([2, 1]);
        let kl = |to_prior: bool, starts: &Tensor| {
            Vec::<f32>::try_from(sequence_kl(&mu, &lv, starts, to_prior).reshape([-1])).expect("kl")
        };
        let one_task = kl(false, &starts);
        assert!(
            (one_task[0] - 0.5).abs() < 1e-6 && one_task[1].abs() < 1e-6,
            "{one_task:?}"
        );
        assert!((kl(true, &starts)[1] - 0.5).abs() < 1e-6);
        // A second task starting at step 1 of the lane is against the prior.
        let two_tasks = kl(false, &Tensor::from_slice(&[1.0f32, 1.0]).reshape([2, 1]));
        assert!((two_tasks[1] - 0.5).abs() < 1e-6, "{two_tasks:?}");
    }

    #[test]
    fn decode_pairs_point_inside_their_task() {
        let mut rng = SplitMix64::for_seed(1);
        // Two tasks of lengths 3 and 5 in a B = 2 batch, 3 horizons, offset 1.
        let spec = PairSpec {
            times: 4,
            decode: 4,
            horizons: 3,
            offset: 1,
        };
        let layout = Layout::padded(&[3, 5]);
        let pairs = sample_pairs(&mut rng, &layout, &[0, 1], &spec, Device::Cpu).expect("pairs");
        let rows = Vec::<i64>::try_from(pairs.rows.reshape([-1])).expect("rows");
        let valid = Vec::<f32>::try_from(pairs.valid.reshape([-1])).expect("valid");
        let latent = Vec::<i64>::try_from(&pairs.latent_rows).expect("latent");
        assert_eq!(latent.len(), 32);
        for (p, chunk) in rows.chunks(3).enumerate() {
            let task = (latent[p] % 2) as usize;
            let len = [3, 5][task];
            for (i, &r) in chunk.iter().enumerate() {
                assert_eq!(r as usize % 2, task, "pair {p} leaves its task");
                let t = r as usize / 2;
                assert!(t < len);
                // Consecutive horizons step forward until they hit the end.
                if i > 0 && valid[p * 3 + i] > 0.0 {
                    assert_eq!(t, chunk[i - 1] as usize / 2 + 1);
                }
            }
        }
        assert!(valid.contains(&0.0) && valid.contains(&1.0));
    }

    /// Packed behind one another, tasks get the same draws (as (task, step))
    /// as one per lane, and no pair reaches into a neighbour.
    #[test]
    fn decode_pairs_are_the_same_draws_in_a_packed_lane() {
        let lengths = [3, 5, 2];
        let spec = PairSpec {
            times: 3,
            decode: 3,
            horizons: 3,
            offset: 1,
        };
        let steps = |layout: &Layout| {
            let mut owner = vec![None; layout.cells()];
            for (j, &len) in layout.lengths.iter().enumerate() {
                for t in 0..len {
                    owner[layout.cell(j, t)] = Some((j, t));
                }
            }
            let pairs = sample_pairs(
                &mut SplitMix64::for_seed(7),
                layout,
                &[0, 1, 2],
                &spec,
                Device::Cpu,
            )
            .expect("pairs");
            let cells = |x: &Tensor| {
                Vec::<i64>::try_from(x.reshape([-1]))
                    .expect("rows")
                    .into_iter()
                    .map(|c| owner[c as usize].expect("a real step"))
                    .collect::<Vec<_>>()
            };
            (cells(&pairs.latent_rows), cells(&pairs.rows))
        };
        let packed = Layout::packed(&lengths);
        assert_eq!(packed.lanes, 2, "the 3- and 2-step tasks share a lane");
        let (latent, rows) = steps(&packed);
        assert_eq!(
            (latent.clone(), rows.clone()),
            steps(&Layout::padded(&lengths))
        );
        for (p, chunk) in rows.chunks(3).enumerate() {
            assert!(chunk.iter().all(|&(task, _)| task == latent[p].0));
        }
    }
}
