//! `minigrid bench`: single-core steps/second with random actions, a full
//! observation every step and resets inside the timed loop (the protocol of
//! `tools/minigrid_speed.py`).

use std::time::Instant;

use minigrid::splitmix::SplitMix64;
use minigrid::{Action, EnvSpec, MiniGridEnv};

/// Steps per second over about `seconds` of stepping.
pub fn steps_per_second(spec: EnvSpec, seconds: f64) -> f64 {
    let mut mix = SplitMix64::for_seed(0);
    // A fixed table of uniformly random actions, as the Python script uses.
    let actions: Vec<Action> = (0..1 << 16)
        .map(|_| Action::ALL[(mix.next_u64() % 7) as usize])
        .collect();
    let mut env = MiniGridEnv::new(spec);
    env.reset(Some(0));
    let mut steps: usize = 0;
    let start = Instant::now();
    loop {
        for _ in 0..4096 {
            let step = env.step(actions[steps & 0xffff]);
            steps += 1;
            if step.done() {
                env.reset(None);
            }
        }
        if start.elapsed().as_secs_f64() >= seconds {
            break;
        }
    }
    std::hint::black_box(env.observation());
    steps as f64 / start.elapsed().as_secs_f64()
}
