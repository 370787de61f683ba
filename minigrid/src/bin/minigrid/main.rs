//! `minigrid`: replay, render, benchmark and demo the native MiniGrid engine.
//!
//! `replay` prints the record format of `tools/minigrid_dump.py` line for line,
//! so its output can be diffed against the Python reference directly.

mod bench;
mod demo;
mod oracle;
mod records;
mod render_png;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use minigrid::Action;

#[derive(Parser, Debug)]
#[command(
    name = "minigrid",
    version,
    about = "Seed-exact native MiniGrid (Farama minigrid 3.3.0 semantics)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Print reset/step records as JSON lines, in the exact format of the
    /// Python reference dump (`tools/minigrid_dump.py`).
    Replay {
        /// Registered env id, e.g. MiniGrid-MultiRoom-N4-S5-v1.
        #[arg(long)]
        env: String,
        /// Seed of the first reset.
        #[arg(long, conflicts_with = "seeds")]
        seed: Option<u64>,
        /// Several seeds, e.g. "0-19" or "3,5,8-10" (one record block each).
        #[arg(long)]
        seeds: Option<String>,
        /// Steps per seed (SplitMix64 actions). Ignored with --actions.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Play exactly this comma-separated action list (0..=6) instead.
        #[arg(long)]
        actions: Option<String>,
    },
    /// Draw the full grid and the agent's 7x7 view into a PNG.
    Render {
        /// Registered env id.
        #[arg(long)]
        env: String,
        /// Layout seed.
        #[arg(long)]
        seed: u64,
        /// Output PNG path.
        #[arg(long)]
        out: std::path::PathBuf,
        /// Take these actions (comma-separated) before drawing.
        #[arg(long)]
        actions: Option<String>,
    },
    /// Steps/second on one core: random actions, an observation every step,
    /// resets included. Prints one JSON line.
    Bench {
        /// Registered env id.
        #[arg(long)]
        env: String,
        /// Measuring time in seconds.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
    },
    /// Play meta-RL tasks (4 episodes on one layout each) with a random policy
    /// and report per-episode returns and speed.
    Demo {
        /// Registered env id.
        #[arg(long, default_value = "MiniGrid-MultiRoom-N4-S5-v1")]
        env: String,
        /// Number of tasks.
        #[arg(long, default_value_t = 2000)]
        tasks: u64,
        /// Episodes per task.
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        /// Where to write a PNG of the first task's layout.
        #[arg(long)]
        render: Option<std::path::PathBuf>,
    },
    /// The best return each layout allows: shortest solutions by
    /// breadth-first search (what an agent that knew the whole layout would
    /// score; a meta-RL agent's later episodes cannot beat it). The study's
    /// final evaluation plays seeds 282574488338432-282574488338631
    /// (2^48 + 2^40 + 0..200).
    Oracle {
        /// Registered env id.
        #[arg(long)]
        env: String,
        /// Seeds, e.g. "0-199" or "3,5,8-10".
        #[arg(long)]
        seeds: String,
        /// Give up on a layout after this many distinct states.
        #[arg(long, default_value_t = 5_000_000)]
        max_states: usize,
        /// Print one line per seed too.
        #[arg(long)]
        per_seed: bool,
    },
    /// List the registered env ids with their sizes and max_steps.
    List,
}

fn main() {
    if let Err(err) = run(Cli::parse()) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Replay {
            env,
            seed,
            seeds,
            steps,
            actions,
        } => {
            let spec = minigrid::lookup(&env)?;
            let seeds = match (seed, seeds) {
                (Some(s), None) => vec![s],
                (None, Some(list)) => parse_seeds(&list)?,
                (None, None) => bail!("give --seed S or --seeds LIST"),
                (Some(_), Some(_)) => unreachable!("clap rejects --seed with --seeds"),
            };
            let actions = actions.as_deref().map(parse_actions).transpose()?;
            let stdout = std::io::stdout().lock();
            records::replay(spec, &seeds, steps, actions.as_deref(), stdout)
        }
        Command::Render {
            env,
            seed,
            out,
            actions,
        } => {
            let spec = minigrid::lookup(&env)?;
            let actions = actions
                .as_deref()
                .map(parse_actions)
                .transpose()?
                .unwrap_or_default();
            render_png::render(spec, seed, &actions, &out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Bench { env, seconds } => {
            let spec = minigrid::lookup(&env)?;
            if !(seconds.is_finite() && seconds > 0.0) {
                bail!("--seconds must be a positive number, got {seconds}");
            }
            let steps_per_sec = bench::steps_per_second(spec, seconds);
            println!(
                "{}",
                serde_json::json!({ "env": env, "steps_per_sec": steps_per_sec.round() as u64 })
            );
            Ok(())
        }
        Command::Demo {
            env,
            tasks,
            episodes,
            render,
        } => {
            let spec = minigrid::lookup(&env)?;
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            demo::run(spec, tasks, episodes, render.as_deref())
        }
        Command::Oracle {
            env,
            seeds,
            max_states,
            per_seed,
        } => {
            let spec = minigrid::lookup(&env)?;
            oracle::run(spec, &parse_seeds(&seeds)?, max_states, per_seed)
        }
        Command::List => {
            for spec in minigrid::REGISTRY {
                println!(
                    "{:32} {:>2}x{:<2} max_steps {:>4}",
                    spec.id, spec.width, spec.height, spec.max_steps
                );
            }
            Ok(())
        }
    }
}

/// "0-19" or "3,5,8-10" → seeds.
fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let mut seeds = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some((a, b)) = part.split_once('-') {
            let a: u64 = a
                .trim()
                .parse()
                .with_context(|| format!("bad seed range {part:?}"))?;
            let b: u64 = b
                .trim()
                .parse()
                .with_context(|| format!("bad seed range {part:?}"))?;
            if b < a {
                bail!("bad seed range {part:?}: end before start");
            }
            seeds.extend(a..=b);
        } else {
            seeds.push(part.parse().with_context(|| format!("bad seed {part:?}"))?);
        }
    }
    if seeds.is_empty() {
        bail!("no seeds in {text:?}");
    }
    Ok(seeds)
}

/// "2,2,0,5" → actions, each checked to be 0..=6.
fn parse_actions(text: &str) -> Result<Vec<Action>> {
    text.split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| {
            let value: i64 = p.parse().with_context(|| format!("bad action {p:?}"))?;
            Ok(Action::try_from(value)?)
        })
        .collect()
}
