//! The training losses as pure functions of tensors (or host slices), named
//! after the maths, each tested on hand-computed cases.

pub mod elbo;
pub mod gae;
pub mod ppo;
pub mod regularizers;
pub mod value_prediction;

use tch::{Kind, Tensor};

/// Mean of `x` over the entries where `mask` is 1 (0 when the mask is empty).
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    (x * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}
