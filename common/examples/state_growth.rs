//! Diagnostic: plays held-out tasks with saved weights (greedy, zero latent
//! noise) and prints, every few steps, the largest magnitude of each
//! recurrent state and of the logits, and the first step where anything is
//! non-finite — to see which state diverges over a long task (it found the
//! unbounded BRIM residual, `BrimConfig::bounded_state`).
//! Usage: state_growth WEIGHTS_DIR ENV_ID [TASKS] [SEED_OFFSET] [EVERY]

use std::path::Path;

use common::model::Agent;
use common::sampler::{Lockstep, EVAL_SEED_BASE};
use minigrid::{lookup, Action};
use tch::{Device, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(dir), Some(env)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: state_growth WEIGHTS_DIR ENV_ID [TASKS] [SEED_OFFSET] [EVERY]");
    };
    let n: u64 = args.get(3).map_or(Ok(32), |v| v.parse())?;
    let offset: u64 = args.get(4).map_or(Ok(0), |v| v.parse())?;
    let every: usize = args.get(5).map_or(Ok(20), |v| v.parse())?;
    tch::set_num_threads(1);
    let agent = Agent::load(Path::new(dir), Device::Cpu)?;
    let spec = lookup(env)?;
    let seeds: Vec<u64> = (0..n).map(|i| EVAL_SEED_BASE + offset + i).collect();
    let mut play = Lockstep::new(spec, 4, &seeds);
    let mut state = agent.model.initial_state(n as i64, Device::Cpu);
    let amax = |t: &Tensor| t.abs().max().double_value(&[]);
    // How often each action is the argmax: a policy stuck on one action
    // shows here (greedy evaluations that time out).
    let mut chosen = [0u64; 7];
    for step in 0.. {
        if play.finished() {
            break;
        }
        let x = play.inputs(agent.config().encoder.latent, Device::Cpu);
        let out = match agent.model.act(&mut state, &x, true) {
            Ok(out) => out,
            Err(e) => {
                println!("step {step}: {e}");
                break;
            }
        };
        let mut report = vec![("encoder", amax(&state.encoder))];
        for (name, h) in [
            ("world_model", &state.world_model),
            ("value_predictor", &state.value_predictor),
            ("controller", &state.controller),
        ] {
            if let Some(h) = h {
                report.push((name, amax(h)));
            }
        }
        if let Some(m) = &state.memory {
            report.push(("epi_keys", amax(&m.epi_keys)));
            report.push(("epi_values", amax(&m.epi_values)));
            report.push(("hebb_W", amax(&m.hebb)));
        }
        report.push(("logits", amax(&out.output.logits)));
        if step % every == 0 || report.iter().any(|(_, v)| !v.is_finite()) {
            let line: Vec<String> = report.iter().map(|(k, v)| format!("{k} {v:.3e}")).collect();
            println!("step {step:4}: {}", line.join("  "));
        }
        let actions: Vec<Action> = Vec::<i64>::try_from(&out.actions)?
            .into_iter()
            .map(|a| Action::from_index(a as usize).expect("policy samples 0..7"))
            .collect();
        for a in &actions {
            chosen[*a as usize] += 1;
        }
        play.step(&actions);
    }
    let total = chosen.iter().sum::<u64>().max(1) as f64;
    let shares: Vec<String> = chosen
        .iter()
        .enumerate()
        .map(|(i, &c)| format!("{i}:{:.2}", c as f64 / total))
        .collect();
    println!(
        "greedy action shares (0 left, 1 right, 2 forward, 3 pickup, 4 drop, 5 toggle, 6 done): {}",
        shares.join(" ")
    );
    Ok(())
}
