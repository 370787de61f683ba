//! `minigrid demo`: meta-RL tasks with a uniformly random policy, to show the
//! engine and the task wrapper at work (per-episode success and return, speed).

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use minigrid::splitmix::SplitMix64;
use minigrid::{Action, EnvSpec, MetaTask};

/// Plays `n_tasks` tasks of `episodes` episodes each and prints a report.
pub fn run(spec: EnvSpec, n_tasks: u64, episodes: usize, render: Option<&Path>) -> Result<()> {
    println!(
        "MiniGrid demo: {n_tasks} tasks of {} ({}x{}, max_steps {}), {episodes} episodes per task \
         on one layout (H+ = {} steps), uniformly random actions",
        spec.id,
        spec.width,
        spec.height,
        spec.max_steps,
        episodes * spec.max_steps as usize
    );
    if let Some(path) = render {
        super::render_png::render(spec, 0, &[], path)?;
        println!("layout of task seed 0 drawn to {}", path.display());
    }
    let mut task = MetaTask::new(spec, episodes);
    let mut mix = SplitMix64::for_seed(1);
    let mut returns = vec![0.0f64; episodes];
    let mut successes = vec![0u64; episodes];
    let mut frames: u64 = 0;
    let start = Instant::now();
    let report_every = (n_tasks / 10).max(1);
    for seed in 0..n_tasks {
        task.reset_task(seed);
        loop {
            let action = Action::ALL[(mix.next_u64() % 7) as usize];
            let step = task.step(action);
            frames += 1;
            returns[step.episode] += step.reward;
            if step.reward > 0.0 {
                successes[step.episode] += 1;
            }
            if step.task_end {
                break;
            }
        }
        if (seed + 1) % report_every == 0 || seed + 1 == n_tasks {
            let secs = start.elapsed().as_secs_f64();
            println!(
                "  tasks {:>6}/{n_tasks}  frames {:>9}  {:>10.0} frames/s",
                seed + 1,
                frames,
                frames as f64 / secs.max(1e-9)
            );
        }
    }
    let n = n_tasks.max(1) as f64;
    for k in 0..episodes {
        println!(
            "  episode {}: mean return {:.4}, success rate {:.3}",
            k + 1,
            returns[k] / n,
            successes[k] as f64 / n
        );
    }
    println!("a random policy does not adapt: episode 4 is no better than episode 1");
    Ok(())
}
