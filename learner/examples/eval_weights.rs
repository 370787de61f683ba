//! Held-out evaluation of saved weights (a run's `final/` dir or any
//! `Agent::save` dir) with greedy and with sampled actions, side by side.
//! Usage: eval_weights DIR ENV_ID [TASKS] [EPISODES]

use std::path::Path;

use common::model::Agent;
use learner::eval::evaluate;
use minigrid::lookup;
use tch::Device;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(dir), Some(env)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: eval_weights DIR ENV_ID [TASKS] [EPISODES]");
    };
    let tasks: usize = args.get(3).map_or(Ok(64), |v| v.parse())?;
    let episodes: usize = args.get(4).map_or(Ok(4), |v| v.parse())?;
    tch::set_num_threads(1);
    let agent = Agent::load(Path::new(dir), Device::Cpu)?;
    let spec = lookup(env)?;
    for greedy in [true, false] {
        let r = evaluate(&agent.model, spec, episodes, tasks, greedy, 0, Device::Cpu)?;
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "{} over {tasks} held-out tasks: return per episode [{}], success [{}]",
            if greedy { "greedy " } else { "sampled" },
            fmt(&r.returns),
            fmt(&r.success)
        );
    }
    Ok(())
}
