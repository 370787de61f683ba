//! PPO's clipped surrogate, clipped Huber value loss and entropy bonus.
//! CleanRL's `ppo.py` names; https://arxiv.org/abs/1707.06347 (eq. 7).

use tch::{Kind, Reduction, Tensor};

use super::masked_mean;

/// Policy-loss outputs.
#[derive(Debug)]
pub struct PolicyLoss {
    /// −E[min(ratio·A, clip(ratio)·A)].
    pub pg_loss: Tensor,
    /// Fraction of steps whose ratio was clipped.
    pub clipfrac: f64,
    /// E[(ratio − 1) − log ratio], the low-variance KL estimate.
    pub approx_kl: f64,
}

/// The clipped surrogate over masked steps.
pub fn policy_loss(
    new_logp: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    clip: f64,
    mask: &Tensor,
) -> PolicyLoss {
    let logratio = new_logp - old_logp;
    let ratio = logratio.exp();
    let pg1 = -adv * &ratio;
    let pg2 = -adv * ratio.clamp(1.0 - clip, 1.0 + clip);
    let pg_loss = masked_mean(&pg1.maximum(&pg2), mask);
    let (clipfrac, approx_kl) = tch::no_grad(|| {
        let clipped = (&ratio - 1.0).abs().gt(clip).to_kind(Kind::Float);
        let kl = (&ratio - 1.0) - &logratio;
        (
            masked_mean(&clipped, mask).double_value(&[]),
            masked_mean(&kl, mask).double_value(&[]),
        )
    });
    PolicyLoss {
        pg_loss,
        clipfrac,
        approx_kl,
    }
}

/// max(Huber(V, R), Huber(V_old + clip(V − V_old, ±ε), R)) over masked steps.
pub fn value_loss(
    values: &Tensor,
    old_values: &Tensor,
    returns: &Tensor,
    clip: f64,
    mask: &Tensor,
) -> Tensor {
    let clipped = old_values + (values - old_values).clamp(-clip, clip);
    let l1 = values.smooth_l1_loss(returns, Reduction::None, 1.0);
    let l2 = clipped.smooth_l1_loss(returns, Reduction::None, 1.0);
    masked_mean(&l1.maximum(&l2), mask)
}

/// Advantages normalised to zero mean and unit variance over masked steps.
pub fn normalize(adv: &Tensor, mask: &Tensor) -> Tensor {
    let mean = masked_mean(adv, mask);
    let var = masked_mean(&(adv - &mean).square(), mask);
    (adv - mean) / (var.sqrt() + 1e-8) * mask
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    #[test]
    fn clipping_by_hand() {
        // ratios e^0 = 1, e^0.2 ≈ 1.2214, e^-0.2 ≈ 0.8187 with ε = 0.1.
        let old = t(&[0.0, 0.0, 0.0]);
        let new = t(&[0.0, 0.2, -0.2]);
        let adv = t(&[1.0, 1.0, -1.0]);
        let mask = t(&[1.0, 1.0, 1.0]);
        let out = policy_loss(&new, &old, &adv, 0.1, &mask);
        // per step: max(−A·r, −A·clip(r)) = [−1, −1.1, 0.9] → mean −0.4
        assert!((out.pg_loss.double_value(&[]) + 0.4).abs() < 1e-6);
        assert!((out.clipfrac - 2.0 / 3.0).abs() < 1e-6);
        // With unchanged log-probs nothing is clipped and the loss is −E[A].
        let out = policy_loss(&old, &old, &adv, 0.1, &mask);
        assert!((out.pg_loss.double_value(&[]) + 1.0 / 3.0).abs() < 1e-6 && out.clipfrac == 0.0);
        assert!(out.approx_kl.abs() < 1e-9);
    }

    #[test]
    fn value_clipping_by_hand() {
        // V_old = 0, V = 1, R = 1, ε = 0.2: unclipped loss 0, clipped value 0.2
        // → Huber(0.2, 1) = 0.5·0.8² = 0.32 (|d| < 1); the max is 0.32.
        let l = value_loss(&t(&[1.0]), &t(&[0.0]), &t(&[1.0]), 0.2, &t(&[1.0]));
        assert!((l.double_value(&[]) - 0.32).abs() < 1e-6);
        // Far off: V = 4, V_old = 3.9, R = 0 → Huber(4, 0) = 3.5 beats Huber(4, 0) clipped (same).
        let l = value_loss(&t(&[4.0]), &t(&[3.9]), &t(&[0.0]), 0.2, &t(&[1.0]));
        assert!((l.double_value(&[]) - 3.5).abs() < 1e-6);
        // Masked steps do not count.
        let l = value_loss(
            &t(&[1.0, 5.0]),
            &t(&[1.0, 0.0]),
            &t(&[1.0, 0.0]),
            0.2,
            &t(&[1.0, 0.0]),
        );
        assert!(l.double_value(&[]).abs() < 1e-9);
    }

    #[test]
    fn normalisation_ignores_padding() {
        let adv = normalize(&t(&[1.0, 3.0, 100.0]), &t(&[1.0, 1.0, 0.0]));
        let v = Vec::<f32>::try_from(adv).expect("floats");
        assert!(
            (v[0] + 1.0).abs() < 1e-4 && (v[1] - 1.0).abs() < 1e-4 && v[2] == 0.0,
            "{v:?}"
        );
    }
}
