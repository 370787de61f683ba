//! Where a learner update's time goes, section by section: wall time and
//! libtorch op count of the current-weights pass, each epoch's recompute,
//! each loss's terms, backward and the optimiser, plus acting, and the
//! resulting frames/s (in-process, one thread) and the peak RSS. Prints a table; see
//! docs/performance.md for what the figures mean and how they changed.
//!
//!     cargo bench -p learner --bench update_profile -- [--variant bimrl]
//!         [--env MiniGrid-MultiRoom-N4-S5-v1] [--updates 4] [--warmup 1]
//!         [--tasks-per-update N] [--minibatches N] [--config FILE] [--top-ops 25]
//!         [--checkpoint RUN_DIR/ckpt-N] [--no-pack] [--update-threads N]
//!
//! Times come from updates run with the op counter off; op counts from one
//! more update with it on (observing every op slows it; the last line says
//! by how much), which also times each operator and autograd node by name
//! and prints the `--top-ops` that took most. Defaults: the checked-in config
//! of the variant. With `--checkpoint` the learner is that checkpoint's (its
//! weights, optimiser state and its own `config.toml`, which then replaces
//! every config option): an untrained agent times out on every task, a
//! trained one plays the short, uneven tasks of late training, whose
//! updates cost differently. Rounds follow the config's `update_budget`.
//! `--no-pack` gives every task its own lane (the layout before packing:
//! the same update in more cells), to measure what packing saves.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use common::rollout::TaskTrajectory;
use common::sampler::{Sampler, SeedStream};
use learner::batch::Layout;
use learner::config::TrainConfig;
use learner::profile::Sections;
use learner::update::Learner;
use minigrid::lookup;
use tch::Device;

struct Args {
    variant: String,
    env: String,
    updates: usize,
    warmup: usize,
    overrides: String,
    top_ops: usize,
    checkpoint: Option<std::path::PathBuf>,
    pack: bool,
    /// `run.update_threads`, over the config's (a checkpoint's too).
    update_threads: Option<usize>,
}

fn parse_args() -> Result<Args> {
    let mut args = Args {
        variant: "bimrl".into(),
        env: "MiniGrid-MultiRoom-N4-S5-v1".into(),
        updates: 4,
        warmup: 1,
        overrides: String::new(),
        top_ops: 25,
        checkpoint: None,
        pack: true,
        update_threads: None,
    };
    let mut sampler = String::new();
    let mut ppo = String::new();
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = |name: &str| it.next().with_context(|| format!("{name} needs a value"));
        match a.as_str() {
            "--bench" => {}
            "--variant" => args.variant = value("--variant")?,
            "--env" => args.env = value("--env")?,
            "--updates" => args.updates = value("--updates")?.parse().context("--updates")?,
            "--warmup" => args.warmup = value("--warmup")?.parse().context("--warmup")?,
            "--top-ops" => args.top_ops = value("--top-ops")?.parse().context("--top-ops")?,
            "--tasks-per-update" => {
                let n: usize = value("--tasks-per-update")?
                    .parse()
                    .context("--tasks-per-update")?;
                sampler += &format!("tasks_per_update = {n}\nnum_envs = {n}\n");
            }
            "--minibatches" => {
                let n: usize = value("--minibatches")?.parse().context("--minibatches")?;
                ppo += &format!("minibatches = {n}\n");
            }
            "--checkpoint" => args.checkpoint = Some(value("--checkpoint")?.into()),
            "--no-pack" => args.pack = false,
            "--update-threads" => {
                let n: usize = value("--update-threads")?
                    .parse()
                    .context("--update-threads")?;
                args.update_threads = Some(n);
            }
            "--config" => {
                let path = value("--config")?;
                args.overrides +=
                    &std::fs::read_to_string(&path).with_context(|| format!("reading {path}"))?;
                args.overrides.push('\n');
            }
            other => bail!(
                "unknown argument {other:?} (see the doc comment of benches/update_profile.rs)"
            ),
        }
    }
    if !sampler.is_empty() {
        args.overrides += &format!("[sampler]\n{sampler}");
    }
    if !ppo.is_empty() {
        args.overrides += &format!("[ppo]\n{ppo}");
    }
    if args.updates == 0 {
        bail!("--updates must be at least 1");
    }
    if args.checkpoint.is_some() && !args.overrides.is_empty() {
        bail!("--checkpoint runs the checkpoint's own config: drop --config, --tasks-per-update and --minibatches");
    }
    Ok(args)
}

/// The process's peak resident set (VmHWM), in MiB.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// One round of tasks under the config's update budget, and how long acting
/// took.
fn collect(learner: &Learner, sampler: &mut Sampler) -> Result<(Vec<TaskTrajectory>, Duration)> {
    let mut tasks = Vec::new();
    let t0 = Instant::now();
    sampler
        .run_round(
            &learner.agent.model,
            learner.version(),
            learner.cfg.round_budget(),
            |t| tasks.push(t),
        )
        .context("acting")?;
    Ok((tasks, t0.elapsed()))
}

fn frames_of(tasks: &[TaskTrajectory]) -> usize {
    tasks.iter().map(|t| t.len()).sum()
}

fn main() -> Result<()> {
    // As the binaries do (`THP_MEM_ALLOC_ENABLE=0` in the environment
    // profiles without huge pages).
    common::edge::enable_huge_pages();
    let args = parse_args()?;
    tch::set_num_threads(1);
    let cfg = match &args.checkpoint {
        Some(dir) => {
            let path = dir.join("config.toml");
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str::<TrainConfig>(&text)
                .with_context(|| format!("parsing {}", path.display()))?
        }
        None => {
            let user = format!("[run]\nenv_id = {:?}\n{}", args.env, args.overrides);
            TrainConfig::resolve(&args.variant, Some(&user)).context("config")?
        }
    };
    let mut cfg = cfg;
    if let Some(n) = args.update_threads {
        cfg.run.update_threads = n;
        cfg.validate().context("--update-threads")?;
    }
    let spec = lookup(&cfg.run.env_id)?;
    let mut learner = Learner::new(cfg.clone(), Device::Cpu)?;
    learner.pack_tasks = args.pack;
    if let Some(dir) = &args.checkpoint {
        let meta = learner::checkpoint::load(dir, &mut learner)
            .with_context(|| format!("loading {}", dir.display()))?;
        println!(
            "checkpoint {}: update {}, {} frames",
            dir.display(),
            meta.updates,
            meta.frames
        );
    }
    let mut sampler = Sampler::new(
        &learner.agent.model,
        spec,
        cfg.run.episodes_per_task,
        cfg.sampler.num_envs,
        SeedStream::training(0, 1),
        Device::Cpu,
    );
    sampler.newness_k = cfg.sampler.newness_k;
    println!(
        "update profile: {} on {}, {} per update, {} epochs x {} minibatches, {} update thread(s), {} timed updates, tasks {}, {}={}",
        cfg.run.variant,
        cfg.run.env_id,
        cfg.update_size(),
        cfg.ppo.epochs,
        cfg.ppo.minibatches,
        cfg.run.update_threads,
        args.updates,
        if args.pack { "packed into lanes" } else { "one per lane" },
        common::edge::HUGE_PAGES_VAR,
        std::env::var(common::edge::HUGE_PAGES_VAR).unwrap_or_default()
    );
    let params = |vs: &tch::nn::VarStore| -> i64 {
        vs.trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum()
    };
    println!(
        "parameters: agent {} (what actors run), decoders and heads {}",
        params(&learner.agent.vs),
        params(&learner.decoders_vs)
    );
    learner.profile = Some(Sections::new(None));
    for _ in 0..args.warmup {
        let (tasks, _) = collect(&learner, &mut sampler)?;
        learner.update(&tasks);
    }
    if let Some(p) = &mut learner.profile {
        p.clear();
    }
    let (mut act, mut upd) = (Duration::ZERO, Duration::ZERO);
    let (mut frames, mut padded, mut n_tasks) = (0usize, 0usize, 0usize);
    let mut packed_cells = 0usize;
    for _ in 0..args.updates {
        let (tasks, dt) = collect(&learner, &mut sampler)?;
        act += dt;
        let lengths: Vec<usize> = tasks.iter().map(|t| t.len()).collect();
        frames += frames_of(&tasks);
        padded += Layout::padded(&lengths).cells();
        packed_cells += Layout::packed(&lengths).cells();
        n_tasks += tasks.len();
        let t0 = Instant::now();
        learner.update(&tasks);
        upd += t0.elapsed();
    }
    let timed = learner.profile.take().expect("profile set");

    // One more round and update with the op counter on.
    torch_opcount::enable();
    let before = torch_opcount::count();
    let (tasks, _) = collect(&learner, &mut sampler)?;
    let act_ops = torch_opcount::count() - before;
    let counted_frames = frames_of(&tasks);
    learner.profile = Some(Sections::new(Some(torch_opcount::count)));
    torch_opcount::timing(true);
    let t0 = Instant::now();
    learner.update(&tasks);
    let counted_time = t0.elapsed();
    torch_opcount::timing(false);
    torch_opcount::disable();
    let op_table = torch_opcount::table(args.top_ops);
    let counted = learner.profile.take().expect("profile set");

    let n = args.updates as f64;
    let upd_ms = upd.as_secs_f64() * 1e3 / n;
    println!(
        "\n{:<30} {:>9} {:>7} {:>10} {:>7}",
        "section (mean per update)", "ms", "share", "ops", "µs/op"
    );
    let total_ops: u64 = counted.totals().iter().map(|(_, t)| t.ops).sum();
    for (name, t) in timed.totals() {
        let ms = t.time.as_secs_f64() * 1e3 / n;
        let ops = counted
            .totals()
            .iter()
            .find(|(c, _)| c == name)
            .map_or(0, |(_, c)| c.ops);
        println!(
            "{:<30} {:>9.1} {:>6.1}% {:>10} {:>7.2}",
            name,
            ms,
            100.0 * ms / upd_ms,
            ops,
            if ops > 0 {
                ms * 1e3 / ops as f64
            } else {
                f64::NAN
            }
        );
    }
    println!(
        "{:<30} {:>9.1} {:>6.1}% {:>10} {:>7.2}",
        "update",
        upd_ms,
        100.0,
        total_ops,
        upd_ms * 1e3 / total_ops.max(1) as f64
    );
    let act_ms = act.as_secs_f64() * 1e3 / n;
    println!(
        "{:<30} {:>9.1} {:>7} {:>10} {:>7.2}",
        "acting (same tasks)",
        act_ms,
        "",
        act_ops,
        act_ms * 1e3 / act_ops.max(1) as f64
    );
    println!(
        "\nframes/update {:.0} in {:.1} tasks; real frames fill {:.0}% of a [T, B] batch with a lane per task, {:.0}% packed",
        frames as f64 / n,
        n_tasks as f64 / n,
        100.0 * frames as f64 / padded.max(1) as f64,
        100.0 * frames as f64 / packed_cells.max(1) as f64
    );
    println!(
        "frames/s: in-process {:.0} (update alone {:.0}, acting alone {:.0}); ops/frame: update {:.1}, acting {:.1}",
        frames as f64 / (act + upd).as_secs_f64(),
        frames as f64 / upd.as_secs_f64(),
        frames as f64 / act.as_secs_f64(),
        total_ops as f64 / counted_frames.max(1) as f64,
        act_ops as f64 / counted_frames.max(1) as f64,
    );
    if let Some(mib) = peak_rss_mib() {
        println!("peak RSS {mib:.0} MiB");
    }
    println!(
        "(op counter and timer on: that update ran at {:.0} frames/s)",
        counted_frames as f64 / counted_time.as_secs_f64()
    );
    let counted_ms = counted_time.as_secs_f64() * 1e3;
    println!(
        "\n{:<44} {:>8} {:>9} {:>7} {:>7}",
        "operator or autograd node (counted update)", "calls", "ms", "share", "µs/call"
    );
    for row in &op_table {
        let ms = row.time.as_secs_f64() * 1e3;
        println!(
            "{:<44} {:>8} {:>9.1} {:>6.1}% {:>7.1}",
            row.name,
            row.calls,
            ms,
            100.0 * ms / counted_ms,
            ms * 1e3 / row.calls.max(1) as f64
        );
    }
    Ok(())
}
