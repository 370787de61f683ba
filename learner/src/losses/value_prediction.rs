//! The level-2 (value predictor) n-step loss: from the value predictor's
//! output o2 at a time t′ and (s_j, a_j, a_{j+1}, …), the value decoder
//! predicts the returns G(s_{j+1}), G(s_{j+2}), … (targets: the paper's k-step
//! TD returns with the current critic, or GAE-λ returns); squared error summed
//! over horizons, averaged over pairs.

use common::model::decoders::Decoders;
use tch::{Kind, Tensor};

use super::elbo::DecodePairs;

/// The loss. `o2 [T·B, 16]`, `obs [T·B, 148]`, `actions [T·B]` and
/// `targets [T·B]` (G(s_u) at every row u) are flattened time-major; the
/// pairs' rows are decode times j, j+1, …; the target of horizon i is row
/// j + 1 + i, given by `target_rows`/`target_valid`.
pub fn value_prediction_loss(
    dec: &Decoders,
    o2: &Tensor,
    obs: &Tensor,
    actions: &Tensor,
    targets: &Tensor,
    pairs: &DecodePairs,
    target_pairs: &DecodePairs,
) -> Option<Tensor> {
    let p = pairs.rows.size()[0];
    let h = pairs.rows.size()[1];
    let src = o2.index_select(0, &pairs.latent_rows);
    let s_j = obs.index_select(0, &pairs.rows.select(1, 0));
    let acts = actions
        .index_select(0, &pairs.rows.reshape([-1]))
        .reshape([p, h]);
    let pred = dec.predict_values(&src, &s_j, &acts)?;
    let target = targets
        .index_select(0, &target_pairs.rows.reshape([-1]))
        .reshape([p, h])
        .detach();
    let err = (pred - target).square() * &target_pairs.valid;
    Some(err.sum(Kind::Float) / p as f64)
}
