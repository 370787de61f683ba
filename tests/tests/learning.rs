//! The learning test: in-process BIMRL training on MiniGrid-Empty-5x5-v0
//! reaches a held-out episode-4 return of at least 0.8 within 55k frames
//! (a few minutes on 2 cores).

use learner::config::TrainConfig;
use tch::Device;

#[test]
fn bimrl_learns_empty_5x5_in_process() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/presets/empty5x5-fast.toml"
    ))
    .expect("the fast preset is checked in");
    let cfg = TrainConfig::resolve("bimrl", Some(&text)).expect("config");
    let dir = std::env::temp_dir().join(format!("bimrl-learning-{}", std::process::id()));
    let summary =
        learner::trainer::train_in_process(cfg, &dir, Device::Cpu, &Default::default(), |line| {
            eprintln!("{line}")
        })
        .expect("training runs");
    let best = summary
        .curve
        .iter()
        .map(|p| p.eval.returns[3])
        .fold(f64::NEG_INFINITY, f64::max);
    let last = summary
        .curve
        .last()
        .map(|p| p.eval.returns[3])
        .unwrap_or(0.0);
    eprintln!(
        "episode-4 held-out return: best {best:.3}, final {last:.3}, {} frames in {:.0} s",
        summary.frames, summary.seconds
    );
    assert!(
        last >= 0.8,
        "final held-out episode-4 return {last:.3} < 0.8 (best {best:.3})"
    );
    assert!(
        dir.join("metrics.csv").exists()
            && dir.join("learning_curve.png").exists()
            && dir.join("config.toml").exists()
    );
    std::fs::remove_dir_all(&dir).ok();
}
