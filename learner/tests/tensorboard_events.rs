//! The run dir's TensorBoard event files, read back by the `tensorboard`
//! package's own loader (`EventAccumulator`, from the project's Python venv
//! that `scripts/setup.sh` makes): every scalar that `metrics.csv` and
//! `eval.csv` hold is there at the same frames with the same value, and a run
//! resumed from an older checkpoint leaves exactly one point per update (the
//! points past the checkpoint that the first process wrote are dropped, as
//! its CSV rows are).
//!
//! Its own test binary: it trains, and libtorch's global RNG is shared by the
//! threads of one binary.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use learner::checkpoint;
use learner::config::TrainConfig;
use learner::recorder::CheckpointPolicy;
use learner::trainer::{train_in_process, InProcessOptions};
use tch::Device;

/// Loads every scalar of a log dir as {tag: [[step, value], ...]}, the way
/// TensorBoard's backend does (orphaned data purged on SessionLog START).
const READER: &str = r#"
import json, sys
from tensorboard.backend.event_processing import event_accumulator as ea
acc = ea.EventAccumulator(sys.argv[1], size_guidance={ea.SCALARS: 0}, purge_orphaned_data=True)
acc.Reload()
out = {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
print(json.dumps(out))
"#;

fn python() -> PathBuf {
    let venv = std::env::var_os("BIMRL_PY_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv-python"));
    let py = venv.join("bin/python");
    assert!(
        py.is_file(),
        "{} is missing: run scripts/setup.sh (it installs tensorboard there)",
        py.display()
    );
    py
}

fn read_scalars(dir: &Path) -> BTreeMap<String, Vec<(u64, f64)>> {
    let out = Command::new(python())
        .arg("-c")
        .arg(READER)
        .arg(dir)
        .output()
        .expect("running the tensorboard reader");
    assert!(
        out.status.success(),
        "the tensorboard reader failed (is tensorboard installed? scripts/setup.sh):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("reader's JSON");
    json.as_object()
        .expect("an object")
        .iter()
        .map(|(tag, points)| {
            let points = points
                .as_array()
                .expect("points")
                .iter()
                .map(|p| (p[0].as_u64().expect("step"), p[1].as_f64().expect("value")))
                .collect();
            (tag.clone(), points)
        })
        .collect()
}

/// A CSV as its header and rows of cells.
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).expect("csv");
    let mut lines = text.lines();
    let header = lines
        .next()
        .expect("header")
        .split(',')
        .map(str::to_owned)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(str::to_owned).collect())
        .collect();
    (header, rows)
}

fn col(header: &[String], name: &str) -> usize {
    header
        .iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no column {name}"))
}

fn tiny(frames: u64) -> TrainConfig {
    let text = format!(
        "[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\"\ntotal_frames = {frames}\n[sampler]\nnum_envs = 2\n\
         tasks_per_update = 2\nupdate_budget = \"tasks\"\n[ppo]\nminibatches = 1\nepochs = 1\n[elbo]\nelbo_times = 2\ndecode_times = 2\n\
         buffer_tasks_per_minibatch = 0\n[value_prediction]\ntimes = 2\ndecode_times = 2\n\
         [eval]\nevery_updates = 2\ntasks = 2\nfinal_tasks = 2\n"
    );
    TrainConfig::resolve("bimrl", Some(&text)).expect("config")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1e-3)
}

#[test]
fn event_files_hold_the_csv_scalars_and_survive_a_resume_from_an_older_checkpoint() {
    let dir = std::env::temp_dir().join(format!("bimrl-tb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let opts = InProcessOptions {
        resume: true,
        checkpoints: CheckpointPolicy { every: 2, keep: 10 },
        ..Default::default()
    };
    let first = train_in_process(tiny(1500), &dir, Device::Cpu, &opts, |_| {}).expect("run 1");
    assert!(first.updates >= 3, "{} updates", first.updates);
    // Resume from an older checkpoint than the last update the first
    // process logged, so it logs some updates a second time.
    let ckpts = checkpoint::list(&dir);
    let (newest, newest_dir) = ckpts.last().cloned().expect("checkpoints");
    std::fs::remove_dir_all(&newest_dir).expect("dropping the newest checkpoint");
    let resumed_at = checkpoint::list(&dir)
        .last()
        .map(|(u, _)| *u)
        .expect("older");
    assert!(resumed_at < newest, "{resumed_at} < {newest}");
    let second = train_in_process(tiny(first.frames + 600), &dir, Device::Cpu, &opts, |_| {})
        .expect("run 2");
    assert!(second.updates > first.updates);

    let files = std::fs::read_dir(&dir)
        .expect("dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("tfevents"))
        .count();
    assert_eq!(files, 2, "one event file per process");

    let tb = read_scalars(&dir);
    let (h, rows) = csv(&dir.join("metrics.csv"));
    let frames: Vec<u64> = rows
        .iter()
        .map(|r| r[col(&h, "frames")].parse().expect("frames"))
        .collect();
    assert_eq!(rows.len() as u64, second.updates, "one CSV row per update");
    // Each per-update scalar: one point per update, at the CSV's frames,
    // with the CSV's value.
    for (tag, column) in [
        ("perf/fps", "fps"),
        ("train/return_ep1", "train_return_ep1"),
        ("train/return_ep4", "train_return_ep4"),
        ("losses/total", "loss_total"),
        ("losses/policy", "loss_policy"),
        ("losses/elbo_kl", "elbo_kl"),
        ("optim/lr_policy", "lr_policy"),
        ("reward/bonus_share", "bonus_share"),
        ("lag/mean", "policy_lag_mean"),
    ] {
        let points = tb
            .get(tag)
            .unwrap_or_else(|| panic!("no tag {tag}; tags: {:?}", tb.keys()));
        let steps: Vec<u64> = points.iter().map(|p| p.0).collect();
        assert_eq!(steps, frames, "{tag}: steps are the CSV's frames");
        for (row, (_, v)) in rows.iter().zip(points) {
            let want: f64 = row[col(&h, column)].parse().expect("cell");
            // fps is written with one decimal.
            let ok = if column == "fps" {
                (want - v).abs() <= 0.051 + 1e-6 * want
            } else {
                close(want, *v)
            };
            assert!(ok, "{tag}: {v} vs the CSV's {want}");
        }
    }
    // Evaluations: per episode and action mode, at the eval rows' frames.
    let (eh, erows) = csv(&dir.join("eval.csv"));
    for mode in ["greedy", "sampled"] {
        let mine: Vec<&Vec<String>> = erows
            .iter()
            .filter(|r| r[col(&eh, "mode")] == mode)
            .collect();
        assert!(mine.len() >= 2, "{mode}: {} evaluations", mine.len());
        for what in ["return_ep1", "return_ep4", "success_ep4", "length_ep2"] {
            let tag = format!("eval_{mode}/{what}");
            let points = tb.get(&tag).unwrap_or_else(|| panic!("no tag {tag}"));
            assert_eq!(points.len(), mine.len(), "{tag}");
            for (row, (step, v)) in mine.iter().zip(points) {
                assert_eq!(
                    *step,
                    row[col(&eh, "frames")].parse::<u64>().expect("frames")
                );
                let want: f64 = row[col(&eh, what)].parse().expect("cell");
                assert!(close(want, *v), "{tag}: {v} vs {want}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
