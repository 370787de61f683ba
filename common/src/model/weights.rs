//! `Agent`: a model with the VarStore that owns its weights; deterministic
//! initialisation from a seed, save/load as safetensors beside the config as
//! JSON (with a format version), and `describe` (the module tree with
//! parameter counts).

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;
use tch::{nn, Device, Tensor};

use super::config::ModelConfig;
use super::Model;

/// Bumped whenever the weight layout changes incompatibly.
pub const WEIGHTS_FORMAT_VERSION: u32 = 2;
/// File holding the tensors.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// File holding the format version and the config.
pub const CONFIG_FILE: &str = "model.json";

/// Why weights could not be saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The metadata file is not what we write.
    #[error("{path}: not a BIMRL model file: {why}")]
    BadMeta {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
    /// Written by an incompatible version.
    #[error("weights format version {found}, this build reads version {expected}")]
    Version {
        /// Version in the file.
        found: u64,
        /// Version this build reads.
        expected: u32,
    },
    /// The stored config differs from the model's.
    #[error("weights were saved for a different model config: {0}")]
    ConfigMismatch(String),
    /// libtorch refused the tensors.
    #[error("loading tensors: {0}")]
    Tch(#[from] tch::TchError),
    /// The stored config is invalid.
    #[error(transparent)]
    Config(#[from] super::config::ConfigError),
    /// A tensor holds a NaN or an infinity: refused, nothing loaded.
    #[error("weights refused: {0} holds a non-finite value")]
    NonFinite(String),
}

/// A model and the VarStore owning its weights.
#[derive(Debug)]
pub struct Agent {
    /// The weights.
    pub vs: nn::VarStore,
    /// The network.
    pub model: Model,
}

impl Agent {
    /// A freshly initialised agent; the same seed gives the same weights.
    ///
    /// The initialisers draw from libtorch's one global generator, so two
    /// agents built at once on different threads (tests do) would interleave
    /// their draws; the lock keeps each seed-then-init sequence whole. Draws
    /// made elsewhere on other threads meanwhile can still interleave.
    pub fn new(cfg: &ModelConfig, device: Device, seed: i64) -> Agent {
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        // A panic inside another init leaves no state behind worth refusing.
        let _init = INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(device);
        let model = Model::new(vs.root(), cfg);
        Agent { vs, model }
    }

    /// The config.
    pub fn config(&self) -> &ModelConfig {
        self.model.config()
    }

    /// Loads weights in libtorch's stream format (what the learner
    /// broadcasts), refusing, with nothing changed, a blob that holds a NaN
    /// or an infinity in any tensor.
    pub fn load_weights_blob(&mut self, blob: &[u8]) -> Result<(), WeightsError> {
        let named = Tensor::load_multi_from_stream(std::io::Cursor::new(blob))?;
        if let Some((name, _)) = named
            .iter()
            .find(|(_, t)| !bool::try_from(t.isfinite().all()).unwrap_or(false))
        {
            return Err(WeightsError::NonFinite(name.clone()));
        }
        self.vs.load_from_stream(std::io::Cursor::new(blob))?;
        Ok(())
    }

    /// Writes `weights.safetensors` and `model.json` into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), WeightsError> {
        std::fs::create_dir_all(dir).map_err(|source| WeightsError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        self.vs.save(dir.join(WEIGHTS_FILE))?;
        let meta = serde_json::json!({
            "format_version": WEIGHTS_FORMAT_VERSION,
            "config": serde_json::to_value(self.config()).expect("config serialises"),
        });
        let path = dir.join(CONFIG_FILE);
        std::fs::write(&path, serde_json::to_string_pretty(&meta).expect("json")).map_err(
            |source| WeightsError::Io {
                path: path.display().to_string(),
                source,
            },
        )
    }

    /// Reads the config stored in `dir` (checking the format version).
    pub fn read_config(dir: &Path) -> Result<ModelConfig, WeightsError> {
        let path = dir.join(CONFIG_FILE);
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(&path).map_err(|source| WeightsError::Io {
            path: shown.clone(),
            source,
        })?;
        let meta: Value = serde_json::from_str(&text).map_err(|e| WeightsError::BadMeta {
            path: shown.clone(),
            why: e.to_string(),
        })?;
        let version = meta["format_version"]
            .as_u64()
            .ok_or_else(|| WeightsError::BadMeta {
                path: shown.clone(),
                why: "no format_version".into(),
            })?;
        if version != u64::from(WEIGHTS_FORMAT_VERSION) {
            return Err(WeightsError::Version {
                found: version,
                expected: WEIGHTS_FORMAT_VERSION,
            });
        }
        let cfg: ModelConfig =
            serde_json::from_value(meta["config"].clone()).map_err(|e| WeightsError::BadMeta {
                path: shown,
                why: format!("config: {e}"),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Builds the agent stored in `dir`.
    pub fn load(dir: &Path, device: Device) -> Result<Agent, WeightsError> {
        let cfg = Agent::read_config(dir)?;
        let mut agent = Agent::new(&cfg, device, 0);
        agent.vs.load(dir.join(WEIGHTS_FILE))?;
        Ok(agent)
    }

    /// Loads the weights in `dir` into this agent; fails, saying which config
    /// fields differ, when they were saved for another config.
    pub fn load_weights(&mut self, dir: &Path) -> Result<(), WeightsError> {
        let stored = Agent::read_config(dir)?;
        let differences = config_differences(&stored, self.config());
        if !differences.is_empty() {
            return Err(WeightsError::ConfigMismatch(differences.join("; ")));
        }
        self.vs.load(dir.join(WEIGHTS_FILE))?;
        Ok(())
    }

    /// The module tree with parameter counts (trainable parameters; running
    /// statistics are listed apart).
    pub fn describe(&self) -> String {
        describe_varstore(&self.vs, &format!("model ({})", self.config().preset))
    }
}

/// `field: stored → wanted` for every leaf that differs.
pub fn config_differences(stored: &ModelConfig, wanted: &ModelConfig) -> Vec<String> {
    let a = serde_json::to_value(stored).expect("config serialises");
    let b = serde_json::to_value(wanted).expect("config serialises");
    let mut out = Vec::new();
    diff_values("", &a, &b, &mut out);
    out
}

fn diff_values(prefix: &str, a: &Value, b: &Value, out: &mut Vec<String>) {
    match (a, b) {
        (Value::Object(ma), Value::Object(mb)) => {
            let keys: std::collections::BTreeSet<&String> = ma.keys().chain(mb.keys()).collect();
            for key in keys {
                let name = if prefix.is_empty() {
                    key.clone()
                } else {
                    format!("{prefix}.{key}")
                };
                diff_values(
                    &name,
                    ma.get(key).unwrap_or(&Value::Null),
                    mb.get(key).unwrap_or(&Value::Null),
                    out,
                );
            }
        }
        _ if a != b => out.push(format!("{prefix}: saved {a}, this model {b}")),
        _ => {}
    }
}

/// Parameter counts per module prefix, as an indented tree.
pub fn describe_varstore(vs: &nn::VarStore, title: &str) -> String {
    let mut counts: BTreeMap<String, (i64, i64)> = BTreeMap::new();
    let (mut total, mut buffers) = (0i64, 0i64);
    for (name, tensor) in vs.variables() {
        let numel: i64 = tensor.size().iter().product();
        let trainable = tensor.requires_grad();
        if trainable {
            total += numel;
        } else {
            buffers += numel;
        }
        let parts: Vec<&str> = name.split('.').collect();
        for depth in 1..parts.len().min(4) {
            let entry = counts.entry(parts[..depth].join(".")).or_insert((0, 0));
            if trainable {
                entry.0 += numel;
            } else {
                entry.1 += numel;
            }
        }
    }
    let mut out = format!("{title}: {total} parameters, {buffers} running-statistics values\n");
    for (prefix, (params, stats)) in &counts {
        let depth = prefix.matches('.').count();
        let leaf = prefix.rsplit('.').next().unwrap_or(prefix);
        let extra = if *stats > 0 {
            format!(" (+{stats} stats)")
        } else {
            String::new()
        };
        out.push_str(&format!(
            "{}{leaf:<24} {params:>8}{extra}\n",
            "  ".repeat(depth + 1)
        ));
    }
    out
}
