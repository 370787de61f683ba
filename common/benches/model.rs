//! Criterion benches of the BIMRL model with one libtorch intra-op thread
//! (override with BIMRL_THREADS): `act` latency at batch 1/16/64/256, and the
//! whole-sequence forward + backward over a batch of MultiRoom-N4-S5-v1 tasks
//! (H+ = 320 steps).

use common::model::{Agent, ModelConfig, SequenceInputs};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use tch::{Device, Kind, Tensor};

const MAX_STEPS: i64 = 80; // MultiRoom-N4-S5-v1
const EPISODES: i64 = 4;

fn threads() -> i32 {
    std::env::var("BIMRL_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1)
}

/// A batch of `n` tasks of `t` steps with episode starts every `MAX_STEPS`.
fn task_batch(agent: &Agent, t: i64, n: i64) -> SequenceInputs {
    let opts = (Kind::Float, Device::Cpu);
    let episode_start = Tensor::zeros([t, n], opts);
    let task_start = Tensor::zeros([t, n], opts);
    let _ = task_start.get(0).fill_(1.0);
    for e in 0..(t + MAX_STEPS - 1) / MAX_STEPS {
        let _ = episode_start.get(e * MAX_STEPS).fill_(1.0);
    }
    SequenceInputs {
        images: Tensor::randint(11, [t, n, 147], opts),
        prev_actions: Tensor::randint(7, [t, n], (Kind::Int64, Device::Cpu)),
        rewards: Tensor::zeros([t, n], opts),
        episode_start,
        task_start,
        latent_noise: agent.model.sample_noise(t, n, Device::Cpu),
    }
}

fn bench_act(c: &mut Criterion) {
    tch::set_num_threads(threads());
    let agent = Agent::new(
        &ModelConfig::preset("bimrl", MAX_STEPS).expect("preset"),
        Device::Cpu,
        0,
    );
    let mut group = c.benchmark_group("act");
    for n in [1i64, 16, 64, 256] {
        let inputs = task_batch(&agent, MAX_STEPS, n);
        group.throughput(Throughput::Elements(n as u64));
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            let mut state = agent.model.initial_state(n, Device::Cpu);
            let mut t = 0;
            b.iter(|| {
                let step = SequenceInputs {
                    images: inputs.images.narrow(0, t, 1),
                    prev_actions: inputs.prev_actions.narrow(0, t, 1),
                    rewards: inputs.rewards.narrow(0, t, 1),
                    episode_start: inputs.episode_start.narrow(0, t, 1),
                    task_start: inputs.task_start.narrow(0, t, 1),
                    latent_noise: inputs.latent_noise.narrow(0, t, 1),
                };
                let out = agent.model.act(&mut state, &step, false).expect("act");
                t = (t + 1) % MAX_STEPS;
                out.actions
            })
        });
    }
    group.finish();
}

fn bench_forward_backward(c: &mut Criterion) {
    tch::set_num_threads(threads());
    let agent = Agent::new(
        &ModelConfig::preset("bimrl", MAX_STEPS).expect("preset"),
        Device::Cpu,
        0,
    );
    let mut group = c.benchmark_group("forward_backward");
    group.sample_size(10);
    let t = EPISODES * MAX_STEPS;
    for n in [16i64, 64] {
        let inputs = task_batch(&agent, t, n);
        group.throughput(Throughput::Elements((t * n) as u64));
        group.bench_with_input(BenchmarkId::new("tasks", n), &n, |b, &n| {
            b.iter(|| {
                let state = agent.model.initial_state(n, Device::Cpu);
                let (out, _) = agent.model.forward(&inputs, &state);
                let loss =
                    out.logits.square().mean(Kind::Float) + out.values.square().mean(Kind::Float);
                loss.backward();
                for v in agent.vs.trainable_variables() {
                    let mut g = v.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_act, bench_forward_backward);
criterion_main!(benches);
