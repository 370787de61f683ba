//! Learner throughput: frames/s of `Learner::update` alone (tasks collected
//! beforehand with the sampler) and of the whole in-process loop, with the
//! process's peak RSS. Usage:
//!   bench_update [--variant bimrl] [--env MiniGrid-MultiRoom-N4-S5-v1] [--updates 3] [--config FILE]

use std::time::Instant;

use common::sampler::{Sampler, SeedStream};
use learner::config::TrainConfig;
use learner::update::Learner;
use minigrid::lookup;
use tch::Device;

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(str::to_owned)
        })
        .and_then(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() -> anyhow::Result<()> {
    let variant = arg("--variant").unwrap_or_else(|| "bimrl".into());
    let env = arg("--env").unwrap_or_else(|| "MiniGrid-MultiRoom-N4-S5-v1".into());
    let updates: usize = arg("--updates").and_then(|v| v.parse().ok()).unwrap_or(3);
    let user = arg("--config").map(std::fs::read_to_string).transpose()?;
    let mut text = user.unwrap_or_default();
    text.push_str(&format!("\n[run]\nenv_id = {env:?}\n"));
    let cfg = TrainConfig::resolve(&variant, Some(&text))?;
    let spec = lookup(&cfg.run.env_id)?;
    let mut learner = Learner::new(cfg.clone(), Device::Cpu)?;
    let mut sampler = Sampler::new(
        &learner.agent.model,
        spec,
        cfg.run.episodes_per_task,
        cfg.sampler.num_envs,
        SeedStream::training(0, 1),
        Device::Cpu,
    );
    let (mut sample_s, mut update_s, mut frames) = (0.0, 0.0, 0usize);
    for u in 0..updates {
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        sampler.run_round(
            &learner.agent.model,
            learner.version(),
            cfg.sampler.tasks_per_update,
            |t| tasks.push(t),
        )?;
        let t1 = Instant::now();
        let stats = learner.update(&tasks);
        let t2 = Instant::now();
        let f: usize = tasks.iter().map(|t| t.len()).sum();
        // The first update includes one-off allocations; count the rest.
        if u > 0 || updates == 1 {
            sample_s += (t1 - t0).as_secs_f64();
            update_s += (t2 - t1).as_secs_f64();
            frames += f;
        }
        println!(
            "update {u}: {f} frames, sampling {:.2}s, update {:.2}s, loss {:.3}",
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            stats.get("losses/total").copied().unwrap_or(f64::NAN)
        );
    }
    println!(
        "{{\"variant\":{variant:?},\"env\":{env:?},\"tasks_per_update\":{},\"update_frames_per_sec\":{:.0},\"in_process_frames_per_sec\":{:.0},\"peak_rss_mib\":{:.0}}}",
        cfg.sampler.tasks_per_update,
        frames as f64 / update_s,
        frames as f64 / (update_s + sample_s),
        peak_rss_mib()
    );
    Ok(())
}
