//! Checkpoints of the learner's full state (`learner::checkpoint`):
//! save → load into a fresh learner restores weights, optimiser moments,
//! counters, RNG and task buffer exactly; `*.tmp` leftovers and incomplete
//! directories are ignored; only the newest N are kept.

use std::collections::BTreeMap;

use common::sampler::{Sampler, SeedStream};
use learner::checkpoint::{checkpoint_dir, latest, list, load, save};
use learner::config::TrainConfig;
use learner::update::Learner;
use minigrid::lookup;
use tch::{nn, Device, Tensor};

fn config(variant: &str) -> TrainConfig {
    TrainConfig::resolve(
        variant,
        Some(
            "[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\"\ntotal_frames = 100000\n\
             [sampler]\nnum_envs = 2\ntasks_per_update = 2\nupdate_budget = \"tasks\"\n\
             [ppo]\nminibatches = 1\nepochs = 1\n",
        ),
    )
    .expect("config")
}

fn vs_values(vs: &nn::VarStore) -> BTreeMap<String, Vec<f32>> {
    vs.variables()
        .into_iter()
        .map(|(k, t)| {
            let v =
                Vec::<f32>::try_from(t.to_kind(tch::Kind::Float).reshape([-1])).expect("values");
            (k, v)
        })
        .collect()
}

fn opt_values(state: Vec<(String, Tensor)>) -> BTreeMap<String, Vec<f64>> {
    state
        .into_iter()
        .map(|(k, t)| {
            let v =
                Vec::<f64>::try_from(t.to_kind(tch::Kind::Double).reshape([-1])).expect("values");
            (k, v)
        })
        .collect()
}

fn trained(cfg: &TrainConfig) -> Learner {
    let mut learner = Learner::new(cfg.clone(), Device::Cpu).expect("learner");
    let spec = lookup(&cfg.run.env_id).expect("env");
    let mut sampler = Sampler::new(
        &learner.agent.model,
        spec,
        cfg.run.episodes_per_task,
        2,
        SeedStream::training(0, 1),
        Device::Cpu,
    );
    let mut tasks = Vec::new();
    sampler
        .run_round(&learner.agent.model, 0, 2, |t| tasks.push(t))
        .expect("round");
    learner.update(&tasks);
    learner
}

#[test]
fn save_then_load_restores_weights_optimisers_counters_and_buffer() {
    for variant in ["bimrl", "varibad-bebold"] {
        let cfg = config(variant);
        let mut learner = trained(&cfg);
        learner.skipped.insert("gradient", 2);
        learner.skipped.insert("module gradient", 5);
        let dir = std::env::temp_dir().join(format!("bimrl-ckpt-{variant}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = save(&learner, "run-1", &dir, 3).expect("saves");
        assert_eq!(path, checkpoint_dir(&dir, 1));
        let mut fresh = Learner::new(cfg.clone(), Device::Cpu).expect("learner");
        let meta = load(&path, &mut fresh).expect("loads");
        assert_eq!(meta.run_id, "run-1");
        assert_eq!(
            (fresh.updates, fresh.frames, fresh.tasks),
            (learner.updates, learner.frames, learner.tasks)
        );
        assert_eq!(fresh.tasks, 2);
        assert!(fresh.frames > 0);
        assert_eq!(fresh.rng.state(), learner.rng.state());
        assert_eq!(fresh.skipped, learner.skipped);
        assert_eq!(fresh.skipped_total(), 7);
        assert_eq!(vs_values(&fresh.agent.vs), vs_values(&learner.agent.vs));
        assert_eq!(
            vs_values(&fresh.decoders_vs),
            vs_values(&learner.decoders_vs)
        );
        if let (Some(a), Some(b)) = (&fresh.rnd, &learner.rnd) {
            assert_eq!(vs_values(&a.predictor_vs), vs_values(&b.predictor_vs));
            assert_eq!(vs_values(&a.target_vs), vs_values(&b.target_vs));
        }
        assert_eq!(
            opt_values(fresh.opt.state()),
            opt_values(learner.opt.state())
        );
        assert_eq!(
            opt_values(fresh.opt_heads.state()),
            opt_values(learner.opt_heads.state())
        );
        assert_eq!(fresh.buffer.len(), learner.buffer.len());
        assert!(fresh.buffer.iter().eq(learner.buffer.iter()));
        // A larger budget, another thread count or evaluation schedule may
        // resume; other training settings may not, and the refusal names them.
        let mut longer = cfg.clone();
        longer.run.total_frames *= 2;
        longer.run.threads = 2;
        longer.eval.tasks += 1;
        let mut resumed = Learner::new(longer, Device::Cpu).expect("learner");
        load(&path, &mut resumed).expect("a longer run resumes");
        let mut frames = cfg.clone();
        frames.sampler.update_budget = learner::config::UpdateBudget::Frames;
        let mut budget = Learner::new(frames, Device::Cpu).expect("learner");
        let err = load(&path, &mut budget).unwrap_err().to_string();
        assert!(
            err.contains("sampler.update_budget = \"tasks\" (now \"frames\")"),
            "{err}"
        );
        // Checkpoints from before the task counter: tasks_per_update per update.
        let meta_path = path.join("meta.json");
        let text = std::fs::read_to_string(&meta_path).expect("meta");
        let mut json: serde_json::Value = serde_json::from_str(&text).expect("json");
        json.as_object_mut().expect("object").remove("tasks");
        json.as_object_mut().expect("object").remove("skipped");
        std::fs::write(&meta_path, json.to_string()).expect("write meta");
        let mut old = Learner::new(cfg.clone(), Device::Cpu).expect("learner");
        old.tasks = 99;
        old.skipped.insert("loss", 1);
        let meta = load(&path, &mut old).expect("an old checkpoint loads");
        assert_eq!((meta.tasks, old.tasks), (None, 2));
        assert_eq!(old.skipped_total(), 0, "an old checkpoint counts from 0");
        let mut other = cfg.clone();
        other.ppo.epochs += 1;
        other.ppo.clip = 0.2;
        let mut changed = Learner::new(other, Device::Cpu).expect("learner");
        let err = load(&path, &mut changed).unwrap_err().to_string();
        assert!(
            err.contains("ppo.epochs") && err.contains("ppo.clip = 0.05 (now 0.2)"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn tmp_dirs_are_ignored_and_only_the_newest_are_kept() {
    let cfg = config("rl2");
    let mut learner = Learner::new(cfg, Device::Cpu).expect("learner");
    let dir = std::env::temp_dir().join(format!("bimrl-ckpt-keep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    assert!(latest(&dir).is_none());
    for updates in [3, 7, 12, 20] {
        learner.updates = updates;
        save(&learner, "r", &dir, 3).expect("saves");
    }
    let kept: Vec<u64> = list(&dir).into_iter().map(|(u, _)| u).collect();
    assert_eq!(kept, vec![7, 12, 20]);
    // A crash while writing ckpt-99 left its tmp dir (and a dir without
    // meta.json): neither counts.
    std::fs::create_dir_all(dir.join("ckpt-99.tmp")).expect("tmp");
    std::fs::write(dir.join("ckpt-99.tmp/meta.json"), "{}").expect("junk");
    std::fs::create_dir_all(dir.join("ckpt-98")).expect("incomplete");
    assert_eq!(latest(&dir), Some(checkpoint_dir(&dir, 20)));
    let mut fresh = Learner::new(config("rl2"), Device::Cpu).expect("learner");
    load(&checkpoint_dir(&dir, 20), &mut fresh).expect("loads");
    assert_eq!(fresh.updates, 20);
    // The next save sweeps the leftover tmp dir.
    learner.updates = 21;
    save(&learner, "r", &dir, 3).expect("saves");
    assert!(!dir.join("ckpt-99.tmp").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn resume_skips_torn_and_bit_flipped_checkpoints_and_refuses_when_none_is_intact() {
    let cfg = config("rl2");
    let learner = trained(&cfg);
    let dir = std::env::temp_dir().join(format!("bimrl-ckpt-torn-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut l = learner;
    let mut paths = Vec::new();
    for _ in 0..3 {
        paths.push(save(&l, "run-t", &dir, 5).expect("saves"));
        l.updates += 1;
    }
    let meta = learner::checkpoint::read_meta(&paths[2]).expect("meta");
    assert!(
        meta.checksums.contains_key("buffer.bin")
            && meta.checksums.contains_key("agent.safetensors"),
        "{:?}",
        meta.checksums
    );
    assert_eq!(
        learner::checkpoint::latest_intact(&dir).expect("ok"),
        Some(paths[2].clone())
    );
    // Newest torn (truncated buffer), the one before bit-flipped: the oldest wins.
    let buffer = paths[2].join("buffer.bin");
    let bytes = std::fs::read(&buffer).expect("read");
    std::fs::write(&buffer, &bytes[..bytes.len() / 2]).expect("truncate");
    let weights = paths[1].join("agent.safetensors");
    let mut w = std::fs::read(&weights).expect("read");
    let mid = w.len() / 2;
    w[mid] ^= 0x10;
    std::fs::write(&weights, &w).expect("flip");
    assert_eq!(
        learner::checkpoint::latest_intact(&dir).expect("ok"),
        Some(paths[0].clone())
    );
    let err = load(
        &paths[2],
        &mut Learner::new(cfg.clone(), Device::Cpu).expect("learner"),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("buffer.bin") && err.contains("torn or corrupt"),
        "{err}"
    );
    let mut fresh = Learner::new(cfg.clone(), Device::Cpu).expect("learner");
    load(&paths[0], &mut fresh).expect("the intact one loads");
    // Every one damaged: refused, naming them.
    std::fs::write(paths[0].join("config.toml"), "garbage").expect("damage");
    let err = learner::checkpoint::latest_intact(&dir)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no intact checkpoint"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
