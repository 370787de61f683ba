//! `learner watch`: a briefly trained agent's run dir becomes a GIF with one
//! frame per state of every episode (each episode's start, then one per
//! action), from the final weights and from a checkpoint alike; bad run dirs
//! are refused with a message that says what is missing.
//!
//! Its own test binary: it trains, and libtorch's global RNG is shared by the
//! threads of one binary.

use std::path::Path;

use learner::config::TrainConfig;
use learner::recorder::CheckpointPolicy;
use learner::trainer::{train_in_process, InProcessOptions};
use learner::video::{watch, WatchOptions};
use tch::Device;

fn tiny(frames: u64) -> TrainConfig {
    let text = format!(
        "[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\"\ntotal_frames = {frames}\n[sampler]\nnum_envs = 2\n\
         tasks_per_update = 2\nupdate_budget = \"tasks\"\n[ppo]\nminibatches = 1\nepochs = 1\n[elbo]\nelbo_times = 2\ndecode_times = 2\n\
         buffer_tasks_per_minibatch = 0\n[value_prediction]\ntimes = 2\ndecode_times = 2\n\
         [eval]\nevery_updates = 0\ntasks = 2\nfinal_tasks = 2\n"
    );
    TrainConfig::resolve("bimrl", Some(&text)).expect("config")
}

/// (width, height, frames, delays) of a GIF, decoded by the gif crate.
fn decode(path: &Path) -> (u16, u16, usize, Vec<u16>) {
    let file = std::fs::File::open(path).expect("gif");
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut dec = opts.read_info(file).expect("a GIF header");
    let (w, h) = (dec.width(), dec.height());
    let mut delays = Vec::new();
    while let Some(frame) = dec.read_next_frame().expect("a frame") {
        assert!(
            frame.left + frame.width <= w && frame.top + frame.height <= h,
            "frame inside the canvas"
        );
        delays.push(frame.delay);
    }
    (w, h, delays.len(), delays)
}

#[test]
fn a_run_dir_plays_back_as_a_gif_of_every_step() {
    let dir = std::env::temp_dir().join(format!("bimrl-watch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let opts = InProcessOptions {
        resume: false,
        checkpoints: CheckpointPolicy { every: 1, keep: 2 },
        ..Default::default()
    };
    train_in_process(tiny(300), &dir, Device::Cpu, &opts, |_| {}).expect("training");
    assert!(dir.join("final/model.json").is_file());

    let mut w = WatchOptions {
        run_dir: dir.clone(),
        weights: None,
        task: 3,
        tasks: 2,
        sampled: true,
        out: Some(dir.join("final.gif")),
        step_ms: 50,
    };
    let done = watch(&w, Device::Cpu).expect("watching the final weights");
    assert_eq!(done.tasks.len(), 2);
    for (_, returns) in &done.tasks {
        assert_eq!(returns.len(), 4, "four episodes per task");
        assert!(returns.iter().all(|r| (0.0..=1.0).contains(r)));
    }
    let (width, height, frames, delays) = decode(&done.out);
    assert_eq!(frames, done.frames);
    assert!(width >= 300 && height >= 200, "{width}x{height}");
    // Each episode lasts 1..=100 steps (Empty-5x5's max_steps), and has one
    // frame more than its steps; an episode's first frame is held longer.
    assert!(
        (2 * 4 * 2..=2 * 4 * 101).contains(&frames),
        "{frames} frames"
    );
    assert!(delays.iter().all(|&d| d >= 5), "{delays:?}");

    // From the newest checkpoint when there are no final weights.
    std::fs::remove_dir_all(dir.join("final")).expect("dropping final/");
    w.out = None;
    w.tasks = 1;
    w.sampled = false;
    let done = watch(&w, Device::Cpu).expect("watching a checkpoint");
    assert_eq!(done.out, dir.join("agent-task3.gif"));
    assert_eq!(decode(&done.out).2, done.frames);

    // A dir that is not a run dir, and one with nothing to load.
    let bad = WatchOptions {
        run_dir: dir.join("nowhere"),
        ..w.clone()
    };
    let err = format!("{:#}", watch(&bad, Device::Cpu).expect_err("no run dir"));
    assert!(
        err.contains("config.toml") && err.contains("run dir"),
        "{err}"
    );
    for (_, ckpt) in learner::checkpoint::list(&dir) {
        std::fs::remove_dir_all(ckpt).expect("dropping a checkpoint");
    }
    let err = format!("{:#}", watch(&w, Device::Cpu).expect_err("no weights"));
    assert!(err.contains("neither final weights"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
