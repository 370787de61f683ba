//! Adam with parameter groups and checkpointable state, gradient-norm
//! clipping, and the learning-rate schedules. Our own (a few tensor ops per
//! parameter) because libtorch's optimiser state cannot be saved through tch,
//! and a resumed run must continue exactly.
//!
//! Adam: Kingma & Ba 2015, https://arxiv.org/abs/1412.6980 (Algorithm 1).

use std::collections::BTreeMap;

use tch::{Kind, Tensor};

/// One parameter with its moment estimates.
#[derive(Debug)]
struct Slot {
    name: String,
    param: Tensor,
    group: usize,
    m: Tensor,
    v: Tensor,
}

/// Adam over named parameters split into groups with their own learning rates.
#[derive(Debug)]
pub struct Adam {
    slots: Vec<Slot>,
    lrs: BTreeMap<usize, f64>,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i64,
}

impl Adam {
    /// `params`: (name, tensor, group). Learning rates are set per group.
    pub fn new(params: Vec<(String, Tensor, usize)>, beta1: f64, beta2: f64, eps: f64) -> Adam {
        let slots = params
            .into_iter()
            .map(|(name, param, group)| Slot {
                m: param.zeros_like().detach(),
                v: param.zeros_like().detach(),
                name,
                param,
                group,
            })
            .collect();
        Adam {
            slots,
            lrs: BTreeMap::new(),
            beta1,
            beta2,
            eps,
            step: 0,
        }
    }

    /// Sets a group's learning rate.
    pub fn set_lr(&mut self, group: usize, lr: f64) {
        self.lrs.insert(group, lr);
    }

    /// A group's learning rate (0 when never set).
    pub fn lr(&self, group: usize) -> f64 {
        self.lrs.get(&group).copied().unwrap_or(0.0)
    }

    /// The first parameter (by name) whose gradient holds a NaN or an
    /// infinity: the diagnosis of a non-finite update.
    pub fn first_nonfinite_grad(&self) -> Option<&str> {
        self.slots
            .iter()
            .find(|s| {
                let g = s.param.grad();
                g.defined() && !bool::try_from(g.isfinite().all()).unwrap_or(false)
            })
            .map(|s| s.name.as_str())
    }

    /// Test and drill hook: turns the gradients of the module of the first
    /// parameter with a gradient (`every`: of all parameters) into NaN;
    /// returns the poisoned module.
    pub fn poison_grads(&mut self, every: bool) -> Option<String> {
        let first = self.slots.iter().find(|s| s.param.grad().defined())?;
        let module = module_of(&first.name).to_owned();
        for s in &self.slots {
            let mut g = s.param.grad();
            if g.defined() && (every || module_of(&s.name) == module) {
                let _ = g.fill_(f64::NAN);
            }
        }
        Some(module)
    }

    /// Steps taken.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// Zeroes every gradient.
    pub fn zero_grad(&mut self) {
        for s in &mut self.slots {
            let mut g = s.param.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Scales gradients so their global L2 norm is at most `max`; returns
    /// the norm before clipping.
    pub fn clip_grad_norm(&mut self, max: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .slots
            .iter()
            .map(|s| s.param.grad())
            .filter(Tensor::defined)
            .collect();
        clip_norm(grads, max)
    }

    /// Clips each module's gradients to norm `max` on its own, a module
    /// being the first component of the parameter name (`encoder`,
    /// `controller`, `policy`, …): each loss trains its own modules, so one
    /// loss's large gradients must not shrink another's. Returns every
    /// module's norm before clipping.
    pub fn clip_grad_norm_per_module(&mut self, max: f64) -> ModuleNorms {
        let mut by_module: BTreeMap<&str, Vec<Tensor>> = BTreeMap::new();
        for s in &self.slots {
            let g = s.param.grad();
            if g.defined() {
                by_module.entry(module_of(&s.name)).or_default().push(g);
            }
        }
        ModuleNorms(
            by_module
                .into_iter()
                .map(|(module, grads)| (module.to_owned(), clip_norm(grads, max)))
                .collect(),
        )
    }

    /// One Adam step on every parameter with a gradient.
    pub fn step(&mut self) {
        self.step_except(&[]);
    }

    /// One Adam step on every parameter with a gradient outside the
    /// modules `skip` (first name components): their gradients are zeroed
    /// and their weights and moments left as they are. Why: a module whose
    /// own loss's gradient overflowed has no direction to clip to, and the
    /// other modules' gradients, from other losses, are still good.
    pub fn step_except(&mut self, skip: &[&str]) {
        let skipped = |name: &str| skip.contains(&module_of(name));
        for s in self.slots.iter_mut().filter(|s| skipped(&s.name)) {
            let mut g = s.param.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        tch::no_grad(|| {
            for s in &mut self.slots {
                let g = s.param.grad();
                if !g.defined() || skipped(&s.name) {
                    continue;
                }
                let lr = self.lrs.get(&s.group).copied().unwrap_or(0.0);
                let _ = s.m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = s.v.g_mul_scalar_(b2).g_add_(&(g.square() * (1.0 - b2)));
                let denom = (&s.v / bc2).sqrt() + self.eps;
                let update = (&s.m / bc1) / denom * lr;
                let _ = s.param.g_sub_(&update);
            }
        });
    }

    /// The moment estimates and step count, for checkpoints.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("step".to_owned(), Tensor::from_slice(&[self.step]))];
        for s in &self.slots {
            out.push((format!("m.{}", s.name), s.m.shallow_clone()));
            out.push((format!("v.{}", s.name), s.v.shallow_clone()));
        }
        out
    }

    /// Restores what `state` saved; fails on missing or mis-shaped entries.
    pub fn load_state(&mut self, saved: &BTreeMap<String, Tensor>) -> Result<(), String> {
        let step = saved.get("step").ok_or("optimiser state has no step")?;
        self.step = step.int64_value(&[0]);
        tch::no_grad(|| {
            for s in &mut self.slots {
                for (prefix, dst) in [("m", &mut s.m), ("v", &mut s.v)] {
                    let key = format!("{prefix}.{}", s.name);
                    let src = saved
                        .get(&key)
                        .ok_or_else(|| format!("optimiser state lacks {key}"))?;
                    if src.size() != dst.size() {
                        return Err(format!(
                            "optimiser state {key} has shape {:?}, expected {:?}",
                            src.size(),
                            dst.size()
                        ));
                    }
                    dst.copy_(src);
                }
            }
            Ok(())
        })
    }
}

/// The module a parameter belongs to: the first component of its name
/// (`encoder`, `controller`, `policy`, …), the unit of per-module clipping
/// and skipping.
pub fn module_of(name: &str) -> &str {
    name.split('.').next().unwrap_or("")
}

/// Gradient norms by module before clipping, in module-name order: what
/// the step guard tests, and what names the module whose gradient exploded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModuleNorms(pub Vec<(String, f64)>);

impl ModuleNorms {
    /// The largest finite norm (0 when there is none): the size of the
    /// step that is taken when non-finite modules sit it out.
    pub fn finite_max(&self) -> f64 {
        self.0
            .iter()
            .map(|(_, n)| *n)
            .filter(|n| n.is_finite())
            .fold(0.0, f64::max)
    }

    /// The modules whose norm is NaN or infinite. Norms are summed in f64,
    /// so this happens only where some gradient element is itself NaN or
    /// infinite: it names the module that holds it.
    pub fn non_finite(&self) -> Vec<&str> {
        self.0
            .iter()
            .filter(|(_, n)| !n.is_finite())
            .map(|(m, _)| m.as_str())
            .collect()
    }

    /// The modules whose norm passes `limit`, with their norms.
    pub fn above(&self, limit: f64) -> Vec<(&str, f64)> {
        self.0
            .iter()
            .filter(|(_, n)| *n > limit)
            .map(|(m, n)| (m.as_str(), *n))
            .collect()
    }
}

fn clip_norm(grads: Vec<Tensor>, max: f64) -> f64 {
    tch::no_grad(|| {
        if grads.is_empty() {
            return 0.0;
        }
        // In f64: squares of f32 gradients overflow past 1.8e19, and a norm
        // that overflowed would skip a step whose gradients are all finite.
        let sq: Vec<Tensor> = grads
            .iter()
            .map(|g| g.to_kind(Kind::Double).square().sum(Kind::Double))
            .collect();
        let norm = Tensor::stack(&sq, 0)
            .sum(Kind::Double)
            .sqrt()
            .double_value(&[]);
        if norm.is_finite() && norm > max {
            let scale = max / (norm + 1e-6);
            for mut g in grads {
                let _ = g.g_mul_scalar_(scale);
            }
        }
        norm
    })
}

/// Linear annealing factor `1 − done/total` (never below 0).
pub fn linear_anneal(done: u64, total: u64) -> f64 {
    (1.0 - done as f64 / total.max(1) as f64).max(0.0)
}

/// StepLR factor `gamma^(update / step)`.
pub fn step_lr(update: u64, step: usize, gamma: f64) -> f64 {
    gamma.powi((update / step.max(1) as u64) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_first_step_moves_by_lr_against_the_gradient() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone(), 0)], 0.9, 0.999, 1e-8);
        opt.set_lr(0, 0.1);
        let loss = (&p * Tensor::from_slice(&[3.0f32, -0.5])).sum(Kind::Float);
        loss.backward();
        opt.step();
        // m̂ = g, v̂ = g² → the step is lr·sign(g).
        let v = Vec::<f32>::try_from(p.detach()).expect("p");
        assert!(
            (v[0] - 0.9).abs() < 1e-5 && (v[1] + 1.9).abs() < 1e-5,
            "{v:?}"
        );
    }

    #[test]
    fn clipping_scales_to_the_norm() {
        let p = Tensor::from_slice(&[0.0f32, 0.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone(), 0)], 0.9, 0.999, 1e-8);
        (&p * Tensor::from_slice(&[3.0f32, 4.0]))
            .sum(Kind::Float)
            .backward();
        let norm = opt.clip_grad_norm(1.0);
        assert!((norm - 5.0).abs() < 1e-5);
        let g = Vec::<f32>::try_from(p.grad()).expect("grad");
        assert!(
            (g[0] - 0.6).abs() < 1e-4 && (g[1] - 0.8).abs() < 1e-4,
            "{g:?}"
        );
    }

    /// Two modules with the given gradients, after `backward`.
    fn two_modules(a: [f32; 2], b: [f32; 2]) -> (Adam, Tensor, Tensor) {
        let pa = Tensor::from_slice(&[0.0f32, 0.0]).set_requires_grad(true);
        let pb = Tensor::from_slice(&[0.0f32, 0.0]).set_requires_grad(true);
        let opt = Adam::new(
            vec![
                ("a.w".into(), pa.shallow_clone(), 0),
                ("b.w".into(), pb.shallow_clone(), 0),
            ],
            0.9,
            0.999,
            1e-8,
        );
        let loss = (&pa * Tensor::from_slice(&a)).sum(Kind::Float)
            + (&pb * Tensor::from_slice(&b)).sum(Kind::Float);
        loss.backward();
        (opt, pa, pb)
    }

    #[test]
    fn a_norm_past_f32_range_is_clipped_and_names_its_module() {
        // Finite f32 gradients whose squares overflow f32 (1e20² > 3.4e38).
        let (mut opt, pa, pb) = two_modules([1e20, 1e20], [3.0, 4.0]);
        let norms = opt.clip_grad_norm_per_module(0.5);
        let a = norms.0[0].1;
        assert_eq!(norms.0[0].0, "a");
        assert!((a / (2f64.sqrt() * 1e20) - 1.0).abs() < 1e-6, "{norms:?}");
        assert!((norms.0[1].1 - 5.0).abs() < 1e-6, "{norms:?}");
        assert_eq!(norms.finite_max(), a);
        assert!(norms.non_finite().is_empty());
        assert_eq!(norms.above(500.0), vec![("a", a)]);
        // Both modules clipped on their own to 0.5, a's direction kept.
        for (p, want) in [(&pa, [0.353_553, 0.353_553]), (&pb, [0.3, 0.4])] {
            let g = Vec::<f32>::try_from(p.grad()).expect("grad");
            assert!(
                g.iter().zip(want).all(|(x, w)| (x - w).abs() < 1e-5),
                "{g:?}"
            );
        }
    }

    #[test]
    fn a_nan_gradient_names_its_module_and_leaves_the_finite_norms() {
        let (mut opt, _pa, _pb) = two_modules([3.0, 4.0], [f32::NAN, 0.0]);
        let norms = opt.clip_grad_norm_per_module(0.5);
        assert!(norms.0[1].1.is_nan(), "{norms:?}");
        assert!((norms.finite_max() - 5.0).abs() < 1e-6, "{norms:?}");
        assert_eq!(norms.non_finite(), vec!["b"]);
        assert_eq!(opt.first_nonfinite_grad(), Some("b.w"));
    }

    #[test]
    fn a_skipped_module_keeps_its_weights_and_moments_while_the_others_step() {
        let (mut opt, pa, pb) = two_modules([f32::INFINITY, 1.0], [3.0, 4.0]);
        opt.set_lr(0, 0.1);
        let norms = opt.clip_grad_norm_per_module(0.5);
        assert_eq!(norms.non_finite(), vec!["a"]);
        opt.step_except(&["a"]);
        assert_eq!(Vec::<f32>::try_from(&pa).expect("a"), vec![0.0, 0.0]);
        assert_eq!(
            Vec::<f32>::try_from(pa.grad()).expect("grad"),
            vec![0.0, 0.0]
        );
        // Adam's first step moves each element by lr against its gradient.
        let b = Vec::<f32>::try_from(&pb).expect("b");
        assert!(b.iter().all(|x| (x + 0.1).abs() < 1e-5), "{b:?}");
        let state: BTreeMap<String, Tensor> = opt.state().into_iter().collect();
        for m in ["m.a.w", "v.a.w"] {
            assert_eq!(
                Vec::<f32>::try_from(&state[m]).expect(m),
                vec![0.0, 0.0],
                "{m}"
            );
        }
        assert!(Vec::<f32>::try_from(&state["m.b.w"])
            .expect("m.b.w")
            .iter()
            .all(|x| *x != 0.0));
    }

    #[test]
    fn schedules() {
        assert_eq!(linear_anneal(0, 10), 1.0);
        assert!((linear_anneal(5, 10) - 0.5).abs() < 1e-12);
        assert_eq!(linear_anneal(20, 10), 0.0);
        assert_eq!(step_lr(19, 20, 0.1), 1.0);
        assert!((step_lr(20, 20, 0.1) - 0.1).abs() < 1e-12);
        assert!((step_lr(45, 20, 0.1) - 0.01).abs() < 1e-12);
    }
}
