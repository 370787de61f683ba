//! Checkpoints of the FULL training state, so that a resumed run continues
//! where it stopped: agent weights (running-norm buffers included), decoder
//! and RND weights, both optimisers' moments and step counts, the counters
//! (updates = policy version, frames), the learner's RNG, the VAE task
//! buffer, the run id and the resolved config.
//!
//! Layout of one checkpoint, `RUN_DIR/ckpt-<updates>/`:
//!
//! | file | content |
//! |---|---|
//! | `agent.safetensors` | every variable of the agent's VarStore |
//! | `decoders.safetensors` | decoder weights (absent when there are none) |
//! | `rnd_predictor.safetensors`, `rnd_target.safetensors` | RND nets (BeBold, HyperX) |
//! | `opt.safetensors`, `opt_heads.safetensors` | `Adam::state()` of both optimisers |
//! | `buffer.bin` | the task buffer: length-prefixed protobuf `rl.v1.Trajectory`s |
//! | `config.toml` | the resolved `TrainConfig` |
//! | `meta.json` | format version, run id, updates, frames, RNG state |
//!
//! Atomicity: everything is written into `ckpt-<updates>.tmp/`, each file
//! fsynced, then the directory is renamed to `ckpt-<updates>/` and the run
//! dir fsynced. A crash leaves at worst a `*.tmp` directory, which loading
//! ignores and the next save removes. `meta.json` is written last, so a
//! directory without it is never complete.
//!
//! Not saved, on purpose: the actors' sampler state (seed streams live with
//! the actors) and the service's connections.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use common::rollout::TaskTrajectory;
use common::wire::{pb, TrajectoryShape};
use minigrid::splitmix::SplitMix64;
use prost::Message as _;
use tch::{nn, Tensor};

use crate::update::{Learner, SKIP_REASONS};

/// Bumped whenever the checkpoint layout changes incompatibly.
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;
/// Name prefix of checkpoint directories.
const PREFIX: &str = "ckpt-";
/// Suffix of checkpoints being written.
const TMP_SUFFIX: &str = ".tmp";

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// libtorch could not save or load tensors.
    #[error("{path}: {source}")]
    Torch {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: tch::TchError,
    },
    /// The checkpoint is not one this build can read.
    #[error("{path}: {why}")]
    Invalid {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
}

/// What `meta.json` holds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CheckpointMeta {
    /// [`CHECKPOINT_FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// The run id actors see in the handshake (stable across resumes).
    pub run_id: String,
    /// Updates done (= the policy version of the saved weights).
    pub updates: u64,
    /// Frames trained on.
    pub frames: u64,
    /// Tasks trained on (absent in checkpoints written before update
    /// budgets in frames existed: those runs took `tasks_per_update` tasks
    /// per update).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tasks: Option<u64>,
    /// State of the learner's SplitMix64 stream.
    pub rng_state: u64,
    /// Optimiser steps skipped so far, by reason (`Learner::skipped`; absent
    /// in checkpoints written before it was saved, and when none was: those
    /// resume counting from 0).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub skipped: BTreeMap<String, u64>,
    /// CRC-32 of every other file of the checkpoint, by file name (absent in
    /// checkpoints written before checksums existed: those load unverified).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub checksums: BTreeMap<String, u32>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_owned(),
        source,
    }
}

fn torch(path: &Path) -> impl FnOnce(tch::TchError) -> CheckpointError + '_ {
    move |source| CheckpointError::Torch {
        path: path.to_owned(),
        source,
    }
}

/// fsyncs a file or directory.
fn sync(path: &Path) -> Result<(), CheckpointError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut file = File::create(path).map_err(io(path))?;
    file.write_all(bytes).map_err(io(path))?;
    file.sync_all().map_err(io(path))
}

fn save_vs(vs: &nn::VarStore, path: &Path) -> Result<(), CheckpointError> {
    if vs.variables().is_empty() {
        return Ok(());
    }
    vs.save(path).map_err(torch(path))?;
    sync(path)
}

fn load_vs(vs: &mut nn::VarStore, path: &Path) -> Result<(), CheckpointError> {
    if vs.variables().is_empty() {
        return Ok(());
    }
    vs.load(path).map_err(torch(path))
}

fn save_tensors(named: &[(String, Tensor)], path: &Path) -> Result<(), CheckpointError> {
    Tensor::write_safetensors(named, path).map_err(torch(path))?;
    sync(path)
}

fn load_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>, CheckpointError> {
    Ok(Tensor::read_safetensors(path)
        .map_err(torch(path))?
        .into_iter()
        .collect())
}

/// The checkpoint directory of `updates` inside `run_dir`.
pub fn checkpoint_dir(run_dir: &Path, updates: u64) -> PathBuf {
    run_dir.join(format!("{PREFIX}{updates}"))
}

/// Complete checkpoints in `run_dir`, oldest first (`*.tmp` and anything
/// else ignored).
pub fn list(run_dir: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(run_dir) else {
        return Vec::new();
    };
    let mut found: Vec<(u64, PathBuf)> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let updates = name.strip_prefix(PREFIX)?.parse::<u64>().ok()?;
            let path = e.path();
            path.join("meta.json").is_file().then_some((updates, path))
        })
        .collect();
    found.sort();
    found
}

/// The newest complete checkpoint in `run_dir`, if any.
pub fn latest(run_dir: &Path) -> Option<PathBuf> {
    list(run_dir).pop().map(|(_, p)| p)
}

#[cfg(test)]
thread_local! {
    /// Test hook: `save` of this update fails as a full disk would.
    pub(crate) static FAIL_SAVE_AT: std::cell::Cell<Option<u64>> = const { std::cell::Cell::new(None) };
}

/// Writes `learner`'s full state as `run_dir/ckpt-<updates>/` (atomically),
/// then keeps only the newest `keep` checkpoints (`keep` ≥ 1). Returns the
/// checkpoint's directory.
pub fn save(
    learner: &Learner,
    run_id: &str,
    run_dir: &Path,
    keep: usize,
) -> Result<PathBuf, CheckpointError> {
    let done = checkpoint_dir(run_dir, learner.updates);
    let tmp = run_dir.join(format!("{PREFIX}{}{TMP_SUFFIX}", learner.updates));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    #[cfg(test)]
    if FAIL_SAVE_AT.with(std::cell::Cell::get) == Some(learner.updates) {
        return Err(CheckpointError::Io {
            path: tmp,
            source: std::io::Error::other("injected write failure (no space left)"),
        });
    }
    save_vs(&learner.agent.vs, &tmp.join("agent.safetensors"))?;
    save_vs(&learner.decoders_vs, &tmp.join("decoders.safetensors"))?;
    if let Some(rnd) = &learner.rnd {
        save_vs(&rnd.predictor_vs, &tmp.join("rnd_predictor.safetensors"))?;
        save_vs(&rnd.target_vs, &tmp.join("rnd_target.safetensors"))?;
    }
    save_tensors(&learner.opt.state(), &tmp.join("opt.safetensors"))?;
    save_tensors(
        &learner.opt_heads.state(),
        &tmp.join("opt_heads.safetensors"),
    )?;
    let mut buffer = Vec::new();
    for task in learner.buffer.iter() {
        pb::Trajectory::from(task)
            .encode_length_delimited(&mut buffer)
            .expect("a Vec grows as needed");
    }
    write_synced(&tmp.join("buffer.bin"), &buffer)?;
    write_synced(&tmp.join("config.toml"), learner.cfg.to_toml().as_bytes())?;
    let mut checksums = BTreeMap::new();
    for entry in std::fs::read_dir(&tmp).map_err(io(&tmp))? {
        let path = entry.map_err(io(&tmp))?.path();
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        checksums.insert(name, crc32fast::hash(&bytes));
    }
    let meta = CheckpointMeta {
        format_version: CHECKPOINT_FORMAT_VERSION,
        run_id: run_id.to_owned(),
        updates: learner.updates,
        frames: learner.frames,
        tasks: Some(learner.tasks),
        rng_state: learner.rng.state(),
        skipped: learner
            .skipped
            .iter()
            .map(|(reason, n)| ((*reason).to_owned(), *n))
            .collect(),
        checksums,
    };
    let json = serde_json::to_string_pretty(&meta).expect("meta serialises");
    write_synced(&tmp.join("meta.json"), json.as_bytes())?;
    sync(&tmp)?;
    if done.exists() {
        // The same update saved twice (e.g. a periodic save, then shutdown).
        std::fs::remove_dir_all(&done).map_err(io(&done))?;
    }
    std::fs::rename(&tmp, &done).map_err(io(&done))?;
    sync(run_dir)?;
    prune(run_dir, keep.max(1))?;
    Ok(done)
}

/// Removes all but the newest `keep` complete checkpoints, and leftover
/// `*.tmp` directories of earlier crashes.
pub fn prune(run_dir: &Path, keep: usize) -> Result<(), CheckpointError> {
    let all = list(run_dir);
    let excess = all.len().saturating_sub(keep);
    for (_, path) in &all[..excess] {
        std::fs::remove_dir_all(path).map_err(io(path))?;
    }
    if let Ok(entries) = std::fs::read_dir(run_dir) {
        for e in entries.filter_map(Result::ok) {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(PREFIX) && name.ends_with(TMP_SUFFIX) {
                let path = e.path();
                if path.is_dir() {
                    std::fs::remove_dir_all(&path).map_err(io(&path))?;
                } else {
                    std::fs::remove_file(&path).map_err(io(&path))?;
                }
            }
        }
    }
    Ok(())
}

/// Reads `meta.json` of a checkpoint.
pub fn read_meta(dir: &Path) -> Result<CheckpointMeta, CheckpointError> {
    let path = dir.join("meta.json");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let meta: CheckpointMeta =
        serde_json::from_str(&text).map_err(|e| CheckpointError::Invalid {
            path: dir.to_owned(),
            why: format!("meta.json: {e}"),
        })?;
    if meta.format_version != CHECKPOINT_FORMAT_VERSION {
        return Err(CheckpointError::Invalid {
            path: dir.to_owned(),
            why: format!(
                "checkpoint format {} (this build reads {CHECKPOINT_FORMAT_VERSION})",
                meta.format_version
            ),
        });
    }
    Ok(meta)
}

/// Reads a checkpoint's meta and checks every file against its recorded
/// checksum: a torn (truncated) or bit-flipped checkpoint is an error that
/// names the file.
pub fn verify(dir: &Path) -> Result<CheckpointMeta, CheckpointError> {
    let meta = read_meta(dir)?;
    for (name, want) in &meta.checksums {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|e| CheckpointError::Invalid {
            path: dir.to_owned(),
            why: format!("{name}: {e}"),
        })?;
        let got = crc32fast::hash(&bytes);
        if got != *want {
            return Err(CheckpointError::Invalid {
                path: dir.to_owned(),
                why: format!(
                    "{name}: checksum {got:08x}, recorded {want:08x} (torn or corrupt, {} bytes)",
                    bytes.len()
                ),
            });
        }
    }
    Ok(meta)
}

/// The newest checkpoint of `run_dir` that verifies, skipping damaged ones
/// with a warning that names them; `Ok(None)` when there is none at all, an
/// error when every one is damaged.
pub fn latest_intact(run_dir: &Path) -> Result<Option<PathBuf>, CheckpointError> {
    let all = list(run_dir);
    let mut damaged = Vec::new();
    for (_, path) in all.iter().rev() {
        match verify(path) {
            Ok(_) => return Ok(Some(path.clone())),
            Err(err) => {
                tracing::warn!(checkpoint = %path.display(), error = %err, "skipping a damaged checkpoint");
                eprintln!("warning: skipping damaged checkpoint {err}");
                damaged.push(err.to_string());
            }
        }
    }
    if damaged.is_empty() {
        Ok(None)
    } else {
        Err(CheckpointError::Invalid {
            path: run_dir.to_owned(),
            why: format!("no intact checkpoint: {}", damaged.join("; ")),
        })
    }
}

/// The fields whose values differ between a checkpoint's training config
/// and `now`, as `field = saved (now value)`, leaving out what a resumed run
/// may change without changing what it trains: the frame budget, the thread
/// counts, the evaluation schedule and the non-finite guard.
fn training_differences(
    saved: &crate::config::TrainConfig,
    now: &crate::config::TrainConfig,
) -> Vec<String> {
    fn walk(prefix: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<String>) {
        match (a, b) {
            (toml::Value::Table(x), toml::Value::Table(y)) => {
                for (k, va) in x {
                    let name = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    match y.get(k) {
                        Some(vb) => walk(&name, va, vb, out),
                        None => out.push(format!("{name} = {va} (now unset)")),
                    }
                }
            }
            (x, y) if x != y => out.push(format!("{prefix} = {x} (now {y})")),
            _ => {}
        }
    }
    let mut saved = saved.clone();
    saved.run.total_frames = now.run.total_frames;
    saved.run.threads = now.run.threads;
    saved.run.update_threads = now.run.update_threads;
    saved.eval = now.eval.clone();
    saved.guard = now.guard.clone();
    let (Ok(a), Ok(b)) = (toml::Value::try_from(&saved), toml::Value::try_from(now)) else {
        return vec!["config (does not serialise)".into()];
    };
    let mut out = Vec::new();
    walk("", &a, &b, &mut out);
    out
}

/// Loads the checkpoint in `dir` into `learner`, which must have been built
/// from the same config (checked field by field against `config.toml`,
/// except the frame budget, which a resumed run may extend, the thread
/// count, the evaluation schedule and the guard). Returns the checkpoint's
/// meta (run id, counters).
pub fn load(dir: &Path, learner: &mut Learner) -> Result<CheckpointMeta, CheckpointError> {
    let invalid = |why: String| CheckpointError::Invalid {
        path: dir.to_owned(),
        why,
    };
    let meta = verify(dir)?;
    let cfg_path = dir.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).map_err(io(&cfg_path))?;
    let mut saved: crate::config::TrainConfig =
        toml::from_str(&text).map_err(|e| invalid(format!("config.toml: {e}")))?;
    saved.run.total_frames = learner.cfg.run.total_frames;
    if saved.model_config().ok() != learner.cfg.model_config().ok() {
        return Err(invalid(format!(
            "saved for variant {} on {}, not {} on {}",
            saved.run.variant, saved.run.env_id, learner.cfg.run.variant, learner.cfg.run.env_id
        )));
    }
    let changed = training_differences(&saved, &learner.cfg);
    if !changed.is_empty() {
        return Err(invalid(format!(
            "trained with other settings than now ({}): resume with the run's own config \
             (its config.toml) or start a new run dir",
            changed.join(", ")
        )));
    }
    load_vs(&mut learner.agent.vs, &dir.join("agent.safetensors"))?;
    load_vs(&mut learner.decoders_vs, &dir.join("decoders.safetensors"))?;
    if let Some(rnd) = learner.rnd.as_mut() {
        load_vs(
            &mut rnd.predictor_vs,
            &dir.join("rnd_predictor.safetensors"),
        )?;
        load_vs(&mut rnd.target_vs, &dir.join("rnd_target.safetensors"))?;
    }
    for (name, opt) in [
        ("opt.safetensors", &mut learner.opt),
        ("opt_heads.safetensors", &mut learner.opt_heads),
    ] {
        let path = dir.join(name);
        opt.load_state(&load_tensors(&path)?)
            .map_err(|why| invalid(format!("{name}: {why}")))?;
    }
    let path = dir.join("buffer.bin");
    let mut bytes = Vec::new();
    File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(io(&path))?;
    let model_cfg = learner
        .cfg
        .model_config()
        .map_err(|e| invalid(e.to_string()))?;
    let shape = TrajectoryShape {
        latent: model_cfg.encoder.latent as usize,
        horizon: learner.cfg.horizon(),
    };
    let mut tasks = Vec::new();
    let mut rest = bytes.as_slice();
    while !rest.is_empty() {
        let msg = pb::Trajectory::decode_length_delimited(&mut rest)
            .map_err(|e| invalid(format!("buffer.bin: {e}")))?;
        tasks.push(
            TaskTrajectory::try_from((msg, shape))
                .map_err(|e| invalid(format!("buffer.bin: {e}")))?,
        );
    }
    learner.buffer.clear();
    for task in tasks {
        learner.buffer.push(task);
    }
    learner.updates = meta.updates;
    learner.frames = meta.frames;
    learner.tasks = meta
        .tasks
        .unwrap_or(meta.updates * learner.cfg.sampler.tasks_per_update as u64);
    learner.rng = SplitMix64::from_state(meta.rng_state);
    learner.skipped.clear();
    for (reason, n) in &meta.skipped {
        match SKIP_REASONS.iter().find(|known| *known == reason) {
            Some(known) => {
                learner.skipped.insert(known, *n);
            }
            None => {
                tracing::warn!(%reason, count = n, "checkpoint counts skipped steps for an unknown reason; not restored")
            }
        }
    }
    // Learning rates follow the restored update count, not update 0.
    learner.apply_schedules();
    Ok(meta)
}
