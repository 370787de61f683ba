//! Memory losses: the memory-retrieval loss (events written with the same
//! per-episode resets, read back with each event's own query, regressed on the
//! stored value; the authors' `compute_memory_loss`) and the L2 penalty on the
//! Hebbian meta-parameters.

use common::model::memory::Memory;
use common::model::MemoryEvents;
use tch::{Kind, Tensor};

/// coef·(‖A‖₂ + ‖B‖₂) (Frobenius norms), with libtorch's norm as the
/// authors' `torch.linalg.norm`: its backward is 0 where the norm is 0.
/// A hand-written `sqrt(Σx²)` has an infinite derivative there, and the
/// Hebbian StepLR drives A and B to the learning rate's scale (B ≈ 1e-23
/// after 400 updates), where Σx² underflows to 0 in float: every gradient
/// of B became NaN and training stopped (seed 1 on N4-S5 at 4.44M frames).
pub fn hebbian_l2(a: &Tensor, b: &Tensor, coef: f64) -> Tensor {
    (a.norm() + b.norm()) * coef
}

/// Squared error between the memory's readout for `query_times [B, Q]`
/// (int64 step indices of each lane; those where `query_mask [B, Q]` is 0
/// are not queries) and the values those events stored, each query seeing
/// the events of its own episode (`episode [T, B]` int64 ids, unique in a
/// lane; `valid [T, B]`), as at the episode's end; divided by the mean
/// squared stored value, so the loss is scale-free (1 for a zero readout).
pub fn retrieval_loss(
    memory: &Memory,
    events: &MemoryEvents,
    episode: &Tensor,
    valid: &Tensor,
    query_times: &Tensor,
    query_mask: &Tensor,
) -> Tensor {
    // [B, T, …] layouts.
    let keys = events.keys.transpose(0, 1);
    let values = events.values.transpose(0, 1);
    let queries = events.queries.transpose(0, 1);
    let ep = episode.transpose(0, 1); // [B, T]
    let ok = valid.transpose(0, 1);
    let size = queries.size();
    let (b, heads, k) = (size[0], size[2], size[3]);
    let q = query_times.size()[1];
    let qidx = query_times
        .unsqueeze(2)
        .unsqueeze(3)
        .expand([b, q, heads, k], false);
    let picked_queries = queries.gather(1, &qidx, false); // [B, Q, heads, K]
    let v = values.size()[2];
    let target = values
        .gather(1, &query_times.unsqueeze(2).expand([b, q, v], false), false)
        .detach();
    let q_ep = ep.gather(1, query_times, false); // [B, Q]
    let visible = q_ep
        .unsqueeze(2)
        .eq_tensor(&ep.unsqueeze(1))
        .to_kind(Kind::Float)
        * ok.unsqueeze(1); // [B, Q, T]
    let q_ok = ok.gather(1, query_times, false) * query_mask; // [B, Q]
    let pred = memory.retrieve(&picked_queries, &keys, &values, &visible);
    let err = (pred - &target).square().mean_dim(2, false, Kind::Float) * &q_ok;
    // Relative to the stored values' own scale (detached): the values are
    // encodings of controller outputs whose scale drifts freely, and a raw
    // squared error grows with its square (it reached 1e10 in a long run)
    // while carrying no more information.
    let n = q_ok.sum(Kind::Float).clamp_min(1.0);
    let scale = (target.square().mean_dim(2, false, Kind::Float) * &q_ok).sum(Kind::Float) / &n;
    err.sum(Kind::Float) / n / (scale + 1e-8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hebbian_l2_by_hand() {
        let a = Tensor::from_slice(&[3.0f32, 4.0]);
        let b = Tensor::from_slice(&[0.0f32, 2.0]);
        assert!((hebbian_l2(&a, &b, 0.5).double_value(&[]) - 3.5).abs() < 1e-6);
    }

    /// The penalty's gradient stays finite where Σx² underflows or is 0
    /// (then it is the subgradient 0, as `torch.linalg.norm` gives: libtorch
    /// sums the squares in float, so at 1e-23 the norm is already 0), and
    /// is x/‖x‖ where the norm is representable.
    #[test]
    fn hebbian_l2_gradient_is_finite_at_and_near_zero() {
        for scale in [0.0, 1e-30, 1e-23, 1e-15, 0.01] {
            let opts = (Kind::Float, tch::Device::Cpu);
            let a = (Tensor::ones([48, 16], opts) * scale).set_requires_grad(true);
            let b = (Tensor::ones([16, 16], opts) * scale).set_requires_grad(true);
            hebbian_l2(&a, &b, 1e-4).backward();
            for (name, t, n) in [("A", &a, 48.0 * 16.0), ("B", &b, 16.0 * 16.0)] {
                let g = t.grad();
                assert!(
                    bool::try_from(g.isfinite().all()).unwrap(),
                    "gradient of {name} at scale {scale} is not finite"
                );
                // d‖x‖/dx = x/‖x‖ = 1/√n for a constant x ≠ 0.
                let unit = 1e-4 / f64::sqrt(n);
                let got = g.abs().max().double_value(&[]);
                if scale >= 1e-15 {
                    assert!(
                        (got - unit).abs() <= 1e-3 * unit,
                        "{name} at {scale}: {got}"
                    );
                } else {
                    assert!(got <= unit * 1.001, "{name} at {scale}: {got}");
                }
            }
        }
    }
}
