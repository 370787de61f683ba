//! Criterion bench of one engine step (random action, full observation,
//! resets included) for each of the paper's envs.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use minigrid::splitmix::SplitMix64;
use minigrid::{make, Action, PAPER_ENVS};

fn bench_steps(c: &mut Criterion) {
    let mut group = c.benchmark_group("minigrid_step");
    const BATCH: u64 = 1024;
    group.throughput(Throughput::Elements(BATCH));
    for id in PAPER_ENVS {
        let mut env = make(id).expect("registered");
        env.reset(Some(0));
        let mut mix = SplitMix64::for_seed(0);
        let actions: Vec<Action> = (0..BATCH)
            .map(|_| Action::ALL[(mix.next_u64() % 7) as usize])
            .collect();
        group.bench_function(id, |b| {
            b.iter(|| {
                for &a in &actions {
                    if env.step(a).done() {
                        env.reset(None);
                    }
                }
                std::hint::black_box(env.observation().image[0])
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_steps);
criterion_main!(benches);
