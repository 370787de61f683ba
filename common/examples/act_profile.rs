//! Quick timing of `act` per preset and batch size (a profiling aid; the
//! criterion benches are the reference numbers).

use common::model::{Agent, ModelConfig, SequenceInputs};
use tch::{Device, Kind, Tensor};

fn main() {
    tch::set_num_threads(1);
    let args: Vec<String> = std::env::args().collect();
    let presets: Vec<&str> = if args.len() > 1 {
        args[1].split(',').collect()
    } else {
        vec!["bimrl", "bimrl-no-memory", "varibad", "rl2"]
    };
    let n: i64 = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(64);
    for preset in presets {
        let agent = Agent::new(
            &ModelConfig::preset(preset, 80).expect("preset"),
            Device::Cpu,
            0,
        );
        let mut state = agent.model.initial_state(n, Device::Cpu);
        let prepared = tch::no_grad(|| agent.model.prepare(n, Device::Cpu));
        let opts = (Kind::Float, Device::Cpu);
        let images = Tensor::randint(11, [1, n, 147], opts);
        let steps = 200;
        let start = std::time::Instant::now();
        for t in 0..steps {
            let first = if t % 80 == 0 { 1.0 } else { 0.0 };
            let inputs = SequenceInputs {
                images: images.shallow_clone(),
                prev_actions: Tensor::zeros([1, n], (Kind::Int64, Device::Cpu)),
                rewards: Tensor::zeros([1, n], opts),
                episode_start: Tensor::full([1, n], first, opts),
                task_start: Tensor::full([1, n], if t == 0 { 1.0 } else { 0.0 }, opts),
                latent_noise: agent.model.sample_noise(1, n, Device::Cpu),
            };
            let _ = agent
                .model
                .act_prepared(&prepared, &mut state, &inputs, false);
        }
        let per = start.elapsed().as_secs_f64() / steps as f64;
        println!(
            "{preset:20} batch {n:4}: {:7.3} ms/step, {:8.0} frames/s",
            per * 1e3,
            n as f64 / per
        );
    }
}
