//! Returns over a whole task: GAE(γ, λ) with only the task end terminal (the
//! episodes of a task form one BAMDP episode), and the k-step TD return of
//! the paper's value-prediction targets.
//!
//! GAE: Schulman et al. 2016, https://arxiv.org/abs/1506.02438 (eq. 16).

/// Advantages and λ-returns of one complete task: `δ_t = r_t + γ V_{t+1} − V_t`
/// with `V_T = 0` after the last step, `A_t = δ_t + γλ A_{t+1}`, `R_t = A_t + V_t`.
pub fn gae(rewards: &[f32], values: &[f32], gamma: f64, lambda: f64) -> (Vec<f32>, Vec<f32>) {
    assert_eq!(rewards.len(), values.len());
    let n = rewards.len();
    let mut adv = vec![0f32; n];
    let mut next_adv = 0f64;
    for t in (0..n).rev() {
        let next_value = if t + 1 < n {
            f64::from(values[t + 1])
        } else {
            0.0
        };
        let delta = f64::from(rewards[t]) + gamma * next_value - f64::from(values[t]);
        next_adv = delta + gamma * lambda * next_adv;
        adv[t] = next_adv as f32;
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// `G_{t:t+k} = Σ_{i<k} γ^i r_{t+i} + γ^k V_{t+k}`, truncated at the task end
/// (no bootstrap past it).
pub fn k_step_returns(rewards: &[f32], values: &[f32], gamma: f64, k: usize) -> Vec<f32> {
    assert_eq!(rewards.len(), values.len());
    let n = rewards.len();
    (0..n)
        .map(|t| {
            let mut g = 0f64;
            let mut discount = 1f64;
            for i in 0..k {
                if t + i >= n {
                    return g as f32;
                }
                g += discount * f64::from(rewards[t + i]);
                discount *= gamma;
            }
            if t + k < n {
                g += discount * f64::from(values[t + k]);
            }
            g as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn gae_by_hand() {
        // γ = 0.5, λ = 0.5; r = [1, 0, 2], V = [0.5, 1, 0].
        // δ = [1 + 0.5·1 − 0.5, 0 + 0 − 1, 2 − 0] = [1, −1, 2]
        // A_2 = 2; A_1 = −1 + 0.25·2 = −0.5; A_0 = 1 + 0.25·(−0.5) = 0.875
        let (adv, ret) = gae(&[1.0, 0.0, 2.0], &[0.5, 1.0, 0.0], 0.5, 0.5);
        close(&adv, &[0.875, -0.5, 2.0]);
        close(&ret, &[1.375, 0.5, 2.0]);
        // λ = 1 gives Monte-Carlo returns: 1 + 0.5·0 + 0.25·2 = 1.5, …
        let (_, ret) = gae(&[1.0, 0.0, 2.0], &[0.5, 1.0, 0.0], 0.5, 1.0);
        close(&ret, &[1.5, 1.0, 2.0]);
    }

    #[test]
    fn k_step_td_by_hand() {
        // γ = 0.5, k = 2; r = [1, 2, 3, 4], V = [10, 20, 30, 40].
        // G_0 = 1 + 0.5·2 + 0.25·30 = 9.5; G_1 = 2 + 1.5 + 0.25·40 = 13.5
        // G_2 = 3 + 2 (no bootstrap past the end) = 5; G_3 = 4
        close(
            &k_step_returns(&[1.0, 2.0, 3.0, 4.0], &[10.0, 20.0, 30.0, 40.0], 0.5, 2),
            &[9.5, 13.5, 5.0, 4.0],
        );
        // k = 1 is the one-step TD target.
        close(
            &k_step_returns(&[1.0, 2.0], &[3.0, 5.0], 0.9, 1),
            &[5.5, 2.0],
        );
    }
}
