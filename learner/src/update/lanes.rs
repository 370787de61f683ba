//! An update's model passes split by lanes over `run.update_threads`
//! threads. A batch's lanes are independent recurrent sequences, so each
//! thread runs the model over a contiguous range of them and their outputs
//! are concatenated as if one pass had run them all. Why: at the update's
//! batch sizes the model's ops cost by `[T, B]` cell, not by call (half the
//! lanes of a minibatch take ~3/4 of its time; docs/performance.md), and
//! the second core has nothing else to do while the learner updates.
//!
//! With a graph the cut lies at the outputs: each part's outputs are
//! detached into leaves, the loss is built and differentiated on the
//! calling thread as before (the decoders, heads and every term see one
//! whole-minibatch output), and then each part back-propagates its leaves'
//! gradients through its own graph on its own thread. The parts' parameter
//! gradients come back as values and are added in lane order, so an update
//! is as deterministic as a serial one and equals it up to the order of
//! float sums (`update::tests::an_update_split_over_two_threads_equals_the_serial_update`).

use common::model::{Agent, MemoryEvents, Model, RecurrentState, SequenceInputs, SequenceOutput};
use tch::{Device, Kind, Tensor};

/// The outputs of `model` over `inputs` (`n` lanes) from fresh states, in
/// truncated-BPTT chunks of `tbptt` steps when `tbptt` is shorter than the
/// sequence (0: full BPTT).
pub(super) fn sequence_forward(
    model: &Model,
    inputs: &SequenceInputs,
    n: i64,
    tbptt: i64,
    device: Device,
) -> SequenceOutput {
    let state = model.initial_state(n, device);
    let t_len = inputs.len();
    if tbptt == 0 || tbptt >= t_len {
        return model.forward(inputs, &state).0;
    }
    let mut parts = Vec::new();
    let mut state: RecurrentState = state;
    let mut start = 0;
    while start < t_len {
        let len = tbptt.min(t_len - start);
        let chunk = map_inputs(inputs, |x| x.narrow(0, start, len));
        let (out, next) = model.forward(&chunk, &state);
        parts.push(out);
        state = next.detach();
        start += len;
    }
    cat_outputs(parts, 0)
}

/// How a pass is split: the agent, one replica per extra thread, and the
/// lanes' truncation. A replica is a second copy of the agent's weights,
/// not a view of them: libtorch's tensors are not `Sync` in Rust, so each
/// thread owns the model it runs (moved in and back), and the replica's
/// weights are copied from the agent's before every pass.
pub(super) struct LaneSplit<'a> {
    pub agent: &'a Agent,
    pub replicas: &'a mut Vec<Agent>,
    pub tbptt: i64,
    pub device: Device,
}

/// The graphs of a split pass, to be back-propagated after the loss's own
/// backward has filled its leaves' gradients.
pub(super) struct LaneGraphs {
    parts: Vec<PartGraph>,
}

/// One part of a split pass with a graph.
struct PartGraph {
    /// (output with its graph, the leaf the loss read instead).
    pairs: Vec<(Tensor, Tensor)>,
    /// The trainable weights of the model that ran it, in name order (the
    /// same order for every part).
    weights: Vec<Tensor>,
}

/// An agent's trainable weights in name order (the optimiser's order).
fn trainable(agent: &Agent) -> Vec<Tensor> {
    super::named_group(&agent.vs, |_| 0)
        .into_iter()
        .map(|(_, t, _)| t)
        .collect()
}

/// Runs `first` on this thread and each of `rest` on a scoped thread of its
/// own; a panic in any of them resumes here once all are joined.
fn fan_out<A, B: Send>(
    first: impl FnOnce() -> A,
    rest: Vec<impl FnOnce() -> B + Send>,
) -> (A, Vec<B>) {
    std::thread::scope(|s| {
        // Named so that `top -H` tells a lane's thread from the main thread
        // (an unnamed thread inherits the process's name).
        let handles: Vec<_> = rest
            .into_iter()
            .enumerate()
            .map(|(i, f)| {
                std::thread::Builder::new()
                    .name(format!("update-lane-{}", i + 1))
                    .spawn_scoped(s, f)
                    .unwrap_or_else(|err| panic!("spawning an update lane thread: {err}"))
            })
            .collect();
        let a = first();
        let b = handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect();
        (a, b)
    })
}

impl LaneSplit<'_> {
    fn threads(&self) -> usize {
        self.replicas.len() + 1
    }

    /// Whether a pass runs serially: no replica, or one lane to run.
    fn serial(&self, n: i64) -> bool {
        self.replicas.is_empty() || n < 2
    }

    /// Runs `pass` on every part's lanes: the first part on this thread
    /// with the agent, each other on its own thread with a replica.
    /// Returns each part's result and the trainable weights it read.
    fn run<R: Send>(
        &mut self,
        inputs: &SequenceInputs,
        n: i64,
        pass: impl Fn(&Model, &SequenceInputs, i64) -> R + Sync,
    ) -> Vec<(R, Vec<Tensor>)> {
        let mut parts = lane_ranges(n, self.threads())
            .into_iter()
            .map(|(start, len)| {
                let lanes = map_inputs(inputs, |x| x.narrow(1, start, len).contiguous());
                (lanes, len)
            });
        let first = parts.next();
        let rest: Vec<(SequenceInputs, i64)> = parts.collect();
        let mut replicas = std::mem::take(self.replicas);
        let idle = replicas.split_off(rest.len().min(replicas.len()));
        for replica in &mut replicas {
            tch::no_grad(|| replica.vs.copy(&self.agent.vs))
                .expect("a replica holds the agent's variables");
        }
        let pass = &pass;
        let others: Vec<_> = replicas
            .into_iter()
            .zip(rest)
            .map(|(replica, (lanes, len))| {
                move || {
                    let r = pass(&replica.model, &lanes, len);
                    let weights = trainable(&replica);
                    (replica, r, weights)
                }
            })
            .collect();
        let agent = self.agent;
        let (head, others) = fan_out(
            || first.map(|(lanes, len)| (pass(&agent.model, &lanes, len), trainable(agent))),
            others,
        );
        let mut results: Vec<(R, Vec<Tensor>)> = head.into_iter().collect();
        let mut returned = Vec::with_capacity(others.len());
        for (replica, r, weights) in others {
            returned.push(replica);
            results.push((r, weights));
        }
        returned.extend(idle);
        *self.replicas = returned;
        results
    }

    /// A pass without a graph (the update's current-weights pass).
    pub fn forward_no_grad(&mut self, inputs: &SequenceInputs, n: i64) -> SequenceOutput {
        let (tbptt, device) = (self.tbptt, self.device);
        if self.serial(n) {
            return tch::no_grad(|| sequence_forward(&self.agent.model, inputs, n, tbptt, device));
        }
        // Grad mode is per thread: each part sets its own.
        let parts = self.run(inputs, n, |model, lanes, len| {
            tch::no_grad(|| sequence_forward(model, lanes, len, tbptt, device))
        });
        tch::no_grad(|| cat_outputs(parts.into_iter().map(|(out, _)| out).collect(), 1))
    }

    /// A pass with a graph: the outputs the loss reads and, when split, the
    /// graphs `LaneGraphs::backward` finishes the backward through.
    pub fn forward(
        &mut self,
        inputs: &SequenceInputs,
        n: i64,
    ) -> (SequenceOutput, Option<LaneGraphs>) {
        let (tbptt, device) = (self.tbptt, self.device);
        if self.serial(n) {
            let out = sequence_forward(&self.agent.model, inputs, n, tbptt, device);
            return (out, None);
        }
        let parts = self.run(inputs, n, |model, lanes, len| {
            tch::with_grad(|| sequence_forward(model, lanes, len, tbptt, device))
        });
        let mut graphs = Vec::with_capacity(parts.len());
        let leaves: Vec<SequenceOutput> = parts
            .into_iter()
            .map(|(part, weights)| {
                let mut pairs = Vec::new();
                let leaves = map_outputs(part, |t| {
                    if !t.requires_grad() {
                        return t;
                    }
                    let leaf = t.detach().set_requires_grad(true);
                    pairs.push((t, leaf.shallow_clone()));
                    leaf
                });
                graphs.push(PartGraph { pairs, weights });
                leaves
            })
            .collect();
        (cat_outputs(leaves, 1), Some(LaneGraphs { parts: graphs }))
    }
}

impl LaneGraphs {
    /// Back-propagates each part's leaf gradients through its graph (one
    /// thread per part) and adds the weights' gradients to `agent`'s
    /// `.grad` in lane order. Call after the loss's backward.
    pub fn backward(self, agent: &Agent) {
        let mut parts = self.parts.into_iter();
        let first = parts.next();
        let rest: Vec<_> = parts.map(|part| move || part_gradients(part)).collect();
        let (head, rest) = fan_out(|| first.map(part_gradients), rest);
        let per_part: Vec<Vec<Option<Tensor>>> = head.into_iter().chain(rest).collect();
        for (i, p) in trainable(agent).iter().enumerate() {
            let mut total: Option<Tensor> = None;
            for g in per_part
                .iter()
                .filter_map(|g| g.get(i).and_then(Option::as_ref))
            {
                total = Some(match total {
                    Some(t) => t + g,
                    None => g.shallow_clone(),
                });
            }
            let Some(total) = total else { continue };
            let mut grad = p.grad();
            if grad.defined() {
                let _ = grad.g_add_(&total);
            } else {
                // No `.grad` yet (a first step): d(Σ p·g)/dp is g, exactly.
                tch::with_grad(|| (p * total.detach()).sum(Kind::Float).backward());
            }
        }
    }
}

/// The gradients of one part's parameters (None where the part's graph
/// does not reach one) from its leaves' gradients.
fn part_gradients(part: PartGraph) -> Vec<Option<Tensor>> {
    let params = &part.weights;
    let terms: Vec<Tensor> = part
        .pairs
        .iter()
        .filter_map(|(out, leaf)| {
            let g = leaf.grad();
            g.defined().then(|| (out * g).sum(Kind::Float))
        })
        .collect();
    if terms.is_empty() || params.is_empty() {
        return params.iter().map(|_| None).collect();
    }
    let root = terms
        .iter()
        .skip(1)
        .fold(terms[0].shallow_clone(), |a, t| a + t);
    Tensor::run_backward(&[root], params, false, false)
        .into_iter()
        .map(|g| g.defined().then_some(g))
        .collect()
}

/// Contiguous `(start, len)` ranges of `n` lanes, `threads` of them (fewer
/// when there are fewer lanes), sizes within one of each other.
fn lane_ranges(n: i64, threads: usize) -> Vec<(i64, i64)> {
    let k = (threads as i64).clamp(1, n.max(1));
    (0..k)
        .map(|i| {
            let start = n * i / k;
            (start, n * (i + 1) / k - start)
        })
        .collect()
}

fn map_inputs(inputs: &SequenceInputs, f: impl Fn(&Tensor) -> Tensor) -> SequenceInputs {
    SequenceInputs {
        images: f(&inputs.images),
        prev_actions: f(&inputs.prev_actions),
        rewards: f(&inputs.rewards),
        episode_start: f(&inputs.episode_start),
        task_start: f(&inputs.task_start),
        latent_noise: f(&inputs.latent_noise),
    }
}

/// `out` with `f` applied to each of its tensors.
fn map_outputs(out: SequenceOutput, mut f: impl FnMut(Tensor) -> Tensor) -> SequenceOutput {
    SequenceOutput {
        logits: f(out.logits),
        values: f(out.values),
        encoder_hidden: f(out.encoder_hidden),
        latent_mean: out.latent_mean.map(&mut f),
        latent_logvar: out.latent_logvar.map(&mut f),
        latent_sample: out.latent_sample.map(&mut f),
        world_model_out: out.world_model_out.map(&mut f),
        value_predictor_out: out.value_predictor_out.map(&mut f),
        controller_out: out.controller_out.map(&mut f),
        memory_read: out.memory_read.map(&mut f),
        memory_events: out.memory_events.map(|e| MemoryEvents {
            keys: f(e.keys),
            queries: f(e.queries),
            values: f(e.values),
        }),
        hebbian_attention: out.hebbian_attention.map(&mut f),
        hebbian_consolidations: out.hebbian_consolidations.map(&mut f),
    }
}

/// Concatenates parts' outputs along time (`dim` 0: truncated-BPTT chunks)
/// or lanes (`dim` 1: a split pass).
pub(super) fn cat_outputs(parts: Vec<SequenceOutput>, dim: i64) -> SequenceOutput {
    let cat = |f: &dyn Fn(&SequenceOutput) -> Option<&Tensor>| -> Option<Tensor> {
        let v: Option<Vec<&Tensor>> = parts.iter().map(f).collect();
        v.map(|v| Tensor::cat(&v, dim))
    };
    let lanes = dim == 1;
    let events = |f: &dyn Fn(&MemoryEvents) -> &Tensor| cat(&|o| o.memory_events.as_ref().map(f));
    // Retrieval reads stay within a chunk's episodes, and consolidations
    // are diagnostics of whole passes: both are dropped along time.
    let memory_events = match (lanes, events(&|e| &e.keys)) {
        (true, Some(keys)) => Some(MemoryEvents {
            keys,
            queries: events(&|e| &e.queries).expect("every part has memory events"),
            values: events(&|e| &e.values).expect("every part has memory events"),
        }),
        _ => None,
    };
    let consolidations = if lanes {
        cat_consolidations(&parts)
    } else {
        None
    };
    SequenceOutput {
        logits: cat(&|o| Some(&o.logits)).expect("logits"),
        values: cat(&|o| Some(&o.values)).expect("values"),
        encoder_hidden: cat(&|o| Some(&o.encoder_hidden)).expect("hidden"),
        latent_mean: cat(&|o| o.latent_mean.as_ref()),
        latent_logvar: cat(&|o| o.latent_logvar.as_ref()),
        latent_sample: cat(&|o| o.latent_sample.as_ref()),
        world_model_out: cat(&|o| o.world_model_out.as_ref()),
        value_predictor_out: cat(&|o| o.value_predictor_out.as_ref()),
        controller_out: cat(&|o| o.controller_out.as_ref()),
        memory_read: cat(&|o| o.memory_read.as_ref()),
        memory_events,
        hebbian_attention: cat(&|o| o.hebbian_attention.as_ref()),
        hebbian_consolidations: consolidations,
    }
}

/// `[E, 3, N]` consolidation records of the parts side by side. Each part
/// has one row per step at which any of its lanes consolidated, so the
/// parts' `E` differ: the shorter are padded with rows whose gate (row 2)
/// is 0, which every reader masks out.
fn cat_consolidations(parts: &[SequenceOutput]) -> Option<Tensor> {
    let present: Vec<&Tensor> = parts
        .iter()
        .filter_map(|o| o.hebbian_consolidations.as_ref())
        .collect();
    if present.is_empty() {
        return None;
    }
    let rows = present.iter().map(|c| c.size()[0]).max().unwrap_or(0);
    let padded: Vec<Tensor> = parts
        .iter()
        .map(|o| {
            let lanes = o.logits.size()[1];
            match &o.hebbian_consolidations {
                Some(c) if c.size()[0] == rows => c.shallow_clone(),
                Some(c) => {
                    let pad = Tensor::zeros([rows - c.size()[0], 3, lanes], (c.kind(), c.device()));
                    Tensor::cat(&[c.shallow_clone(), pad], 0)
                }
                None => Tensor::zeros([rows, 3, lanes], (Kind::Float, o.logits.device())),
            }
        })
        .collect();
    Some(Tensor::cat(&padded, 2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_ranges_cover_every_lane_once_in_order() {
        for (n, threads) in [(1i64, 2usize), (2, 2), (7, 2), (9, 3), (3, 8), (64, 1)] {
            let ranges = lane_ranges(n, threads);
            assert_eq!(ranges.len() as i64, (threads as i64).min(n));
            let mut next = 0;
            for &(start, len) in &ranges {
                assert_eq!(start, next);
                assert!(len == n / ranges.len() as i64 || len == n / ranges.len() as i64 + 1);
                next = start + len;
            }
            assert_eq!(next, n);
        }
    }
}
