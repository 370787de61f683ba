//! Quick timing of the whole-sequence forward (+ backward) per preset (a
//! profiling aid; the criterion benches are the reference numbers).
//! Usage: seq_profile [PRESETS] [N] [T], with LOSS=policy|l1l2enc.

use common::model::{Agent, ModelConfig, SequenceInputs};
use tch::{Device, Kind, Tensor};

fn main() {
    tch::set_num_threads(1);
    let args: Vec<String> = std::env::args().collect();
    let presets: Vec<&str> = if args.len() > 1 {
        args[1].split(',').collect()
    } else {
        vec!["bimrl", "bimrl-no-memory", "varibad"]
    };
    let n: i64 = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(64);
    let t: i64 = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(320);
    for preset in presets {
        let agent = Agent::new(
            &ModelConfig::preset(preset, 80).expect("preset"),
            Device::Cpu,
            0,
        );
        let opts = (Kind::Float, Device::Cpu);
        let episode_start = Tensor::zeros([t, n], opts);
        let _ = episode_start.get(0).fill_(1.0);
        let task_start = episode_start.copy();
        for e in 1..t / 80 {
            let _ = episode_start.get(e * 80).fill_(1.0);
        }
        let inputs = SequenceInputs {
            images: Tensor::randint(11, [t, n, 147], opts),
            prev_actions: Tensor::zeros([t, n], (Kind::Int64, Device::Cpu)),
            rewards: Tensor::zeros([t, n], opts),
            episode_start,
            task_start,
            latent_noise: agent.model.sample_noise(t, n, Device::Cpu),
        };
        let state = agent.model.initial_state(n, Device::Cpu);
        let start = std::time::Instant::now();
        let out = tch::no_grad(|| agent.model.forward(&inputs, &state).0);
        let fwd = start.elapsed().as_secs_f64();
        drop(out);
        let start = std::time::Instant::now();
        let (out, _) = agent.model.forward(&inputs, &state);
        let fwd_g = start.elapsed().as_secs_f64();
        // LOSS=policy (default) backpropagates through the controller only;
        // adding l1, l2 and enc also reaches the world model, the value
        // predictor and the encoder (what the learner's auxiliary losses do).
        let mode = std::env::var("LOSS").unwrap_or_else(|_| "policy".into());
        let mut terms = vec![
            out.logits.square().mean(Kind::Float),
            out.values.square().mean(Kind::Float),
        ];
        for (tag, extra) in [
            ("l1", &out.world_model_out),
            ("l2", &out.value_predictor_out),
            ("enc", &out.latent_mean),
        ] {
            if let (true, Some(o)) = (mode.contains(tag), extra) {
                terms.push(o.square().mean(Kind::Float));
            }
        }
        let loss = Tensor::stack(&terms, 0).sum(Kind::Float);
        let start = std::time::Instant::now();
        loss.backward();
        let bwd = start.elapsed().as_secs_f64();
        println!("{preset:20} N {n} T {t}: no-grad fwd {fwd:.2}s, fwd {fwd_g:.2}s, bwd {bwd:.2}s -> {:.0} frames/s fwd+bwd", (n * t) as f64 / (fwd_g + bwd));
    }
}
