//! `minigrid oracle`: the full-knowledge return of many layouts, the
//! ceiling a results table's later episodes are read against.

use std::time::Instant;

use anyhow::{Context, Result};
use minigrid::planner::shortest_solution;
use minigrid::{EnvSpec, MiniGridEnv};

/// Searches every seed's layout and prints the mean optimal return, the
/// mean shortest length and how many were solvable within `max_steps`.
pub fn run(spec: EnvSpec, seeds: &[u64], max_states: usize, per_seed: bool) -> Result<()> {
    let started = Instant::now();
    let mut env = MiniGridEnv::new(spec);
    let (mut solved, mut returns, mut lengths) = (0usize, 0.0f64, 0usize);
    let mut last_progress = Instant::now();
    for (i, &seed) in seeds.iter().enumerate() {
        env.reset(Some(seed));
        let solution = shortest_solution(&env, max_states)
            .with_context(|| format!("{} seed {seed}", spec.id))?;
        match &solution {
            Some(s) => {
                solved += 1;
                returns += s.reward;
                lengths += s.actions.len();
                if per_seed {
                    println!(
                        "seed {seed}: {} steps, return {:.4}",
                        s.actions.len(),
                        s.reward
                    );
                }
            }
            None if per_seed => {
                println!("seed {seed}: no solution within {} steps", spec.max_steps)
            }
            None => {}
        }
        if last_progress.elapsed().as_secs() >= 10 {
            eprintln!("{}/{} layouts searched", i + 1, seeds.len());
            last_progress = Instant::now();
        }
    }
    let n = seeds.len();
    println!(
        "{}: {n} layouts, {solved} solvable; optimal return {:.4} (mean over all, 0 where unsolvable), \
         {:.1} steps on average where solvable, max_steps {}; {:.1} s",
        spec.id,
        returns / n as f64,
        lengths as f64 / solved.max(1) as f64,
        spec.max_steps,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
