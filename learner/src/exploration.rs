//! Exploration bonuses computed at update time from a batch: the baselines'
//! random network distillation (RND) bonuses — BeBold (Zhang et al. 2020,
//! https://arxiv.org/abs/2012.08621: novelty difference gated by an episodic
//! first visit) and HyperX (Zintgraf et al. 2021, https://arxiv.org/abs/2010.01062:
//! RND on the hyper-state (s, belief) plus the VAE reconstruction error, both
//! annealed) — and the first-visit gate. BIMRL's memory curiosity is in
//! `update.rs` (its newness α comes from the actors).

use std::collections::HashSet;

use common::rollout::TaskTrajectory;
use minigrid::IMAGE_LEN;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::batch::Layout;

/// An MLP `dims[0] → … → dims[last]` with ReLUs between layers.
#[derive(Debug)]
struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    fn new(path: nn::Path, dims: &[i64]) -> Mlp {
        Mlp {
            layers: dims
                .windows(2)
                .enumerate()
                .map(|(i, w)| nn::linear(&path / format!("l{i}"), w[0], w[1], Default::default()))
                .collect(),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i + 1 < self.layers.len() {
                h = h.relu();
            }
        }
        h
    }
}

/// A fixed random target network and a trained predictor; novelty is the
/// predictor's error.
#[derive(Debug)]
pub struct Rnd {
    /// The target's (frozen) weights.
    pub target_vs: nn::VarStore,
    /// The predictor's weights (trained by `loss`).
    pub predictor_vs: nn::VarStore,
    target: Mlp,
    predictor: Mlp,
}

impl Rnd {
    /// BeBold's sizes: target in→128×3→128, predictor in→1024→1024→128→128→128.
    pub fn new(input: i64, device: Device, seed: i64) -> Rnd {
        tch::manual_seed(seed);
        let mut target_vs = nn::VarStore::new(device);
        let predictor_vs = nn::VarStore::new(device);
        let target = Mlp::new(target_vs.root() / "target", &[input, 128, 128, 128, 128]);
        let predictor = Mlp::new(
            predictor_vs.root() / "predictor",
            &[input, 1024, 1024, 128, 128, 128],
        );
        target_vs.freeze();
        Rnd {
            target_vs,
            predictor_vs,
            target,
            predictor,
        }
    }

    /// Per-row squared prediction error `[M]` (graph through the predictor).
    pub fn error(&self, x: &Tensor) -> Tensor {
        let target = tch::no_grad(|| self.target.forward(x));
        (self.predictor.forward(x) - target)
            .square()
            .sum_dim_intlist(1, false, Kind::Float)
    }

    /// Novelty ‖f(x) − g(x)‖ without gradient.
    pub fn novelty(&self, x: &Tensor) -> Tensor {
        tch::no_grad(|| self.error(x).sqrt())
    }

    /// The predictor's training loss on visited inputs.
    pub fn loss(&self, x: &Tensor) -> Tensor {
        self.error(x).mean(Kind::Float)
    }
}

/// `[T, B]` cells of `layout`: 1 where the next observation of step t is seen
/// for the first time in its episode (BeBold's episodic gate, keyed on the
/// full observation).
pub fn first_visit(tasks: &[&TaskTrajectory], layout: &Layout) -> Vec<f32> {
    let mut gate = vec![0f32; layout.cells()];
    for (j, task) in tasks.iter().enumerate() {
        let mut seen: HashSet<&[u8]> = HashSet::new();
        let mut terminal = 0;
        for t in 0..task.len() {
            if task.episode_start[t] {
                seen.clear();
                seen.insert(&task.images[t * IMAGE_LEN..(t + 1) * IMAGE_LEN]);
            }
            let ends = t + 1 == task.len() || task.episode_start[t + 1];
            let next = if ends {
                let s = &task.terminal_images[terminal * IMAGE_LEN..(terminal + 1) * IMAGE_LEN];
                terminal += 1;
                s
            } else {
                &task.images[(t + 1) * IMAGE_LEN..(t + 2) * IMAGE_LEN]
            };
            if seen.insert(next) {
                gate[layout.cell(j, t)] = 1.0;
            }
        }
    }
    gate
}

/// BeBold: max(N(s′) − 0.5·N(s), 0)·first_visit(s′)·scale, `[T·B]`.
pub fn bebold_bonus(
    rnd: &Rnd,
    obs: &Tensor,
    next_obs: &Tensor,
    first: &Tensor,
    scale: f64,
) -> Tensor {
    ((rnd.novelty(next_obs) - rnd.novelty(obs) * 0.5).clamp_min(0.0) * first * scale).detach()
}

/// The annealed weight of a HyperX bonus at `frames` of `total` frames.
pub fn hyperx_weight(initial: f64, frames: u64, total: u64, fraction: f64) -> f64 {
    let horizon = (total as f64 * fraction).max(1.0);
    initial * (1.0 - frames as f64 / horizon).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hyperx_anneals_linearly_to_zero() {
        assert_eq!(hyperx_weight(2.0, 0, 100, 0.5), 2.0);
        assert!((hyperx_weight(2.0, 25, 100, 0.5) - 1.0).abs() < 1e-12);
        assert_eq!(hyperx_weight(2.0, 80, 100, 0.5), 0.0);
    }

    #[test]
    fn rnd_learns_what_it_sees() {
        let rnd = Rnd::new(4, Device::Cpu, 0);
        let x = Tensor::from_slice(&[1.0f32, 0.0, 2.0, -1.0]).reshape([1, 4]);
        let before = rnd.novelty(&x).double_value(&[0]);
        let params: Vec<(String, Tensor, usize)> = rnd
            .predictor_vs
            .variables()
            .into_iter()
            .map(|(n, t)| (n, t, 0))
            .collect();
        let mut opt = crate::optim::Adam::new(params, 0.9, 0.999, 1e-8);
        opt.set_lr(0, 1e-3);
        for _ in 0..50 {
            opt.zero_grad();
            rnd.loss(&x).backward();
            opt.step();
        }
        assert!(rnd.novelty(&x).double_value(&[0]) < before * 0.5);
    }
}
