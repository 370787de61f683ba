//! The one integration-test binary of the workspace (every link of libtorch
//! is expensive, so cross-crate tests share it).
//!
//! - `cli`: the thin binaries' command lines.
//! - `learning`: in-process BIMRL learns MiniGrid-Empty-5x5 (held-out episode 4 ≥ 0.8).
//! - `tidy`: repository-wide style rules that a compiler does not check.
//! - `net`: the actor's client against the learner's service over loopback.
//! - `checkpoint`: the learner's full-state checkpoints (save, load, prune).
//! - `distributed`: the real `learner` and `actor` binaries as child
//!   processes (training, actor loss, learner restart, hostile requests).

mod checkpoint;
mod distributed;
mod learning;
mod net;

mod cli {
    use clap::Parser;

    #[test]
    fn actor_and_learner_print_help() {
        for (name, err) in [
            (
                "actor",
                actor::Args::try_parse_from(["actor", "--help"])
                    .map(|_| ())
                    .unwrap_err(),
            ),
            (
                "learner",
                learner::Args::try_parse_from(["learner", "--help"])
                    .map(|_| ())
                    .unwrap_err(),
            ),
        ] {
            assert_eq!(err.kind(), clap::error::ErrorKind::DisplayHelp, "{name}");
            assert!(err.to_string().contains("Usage"), "{name}: {err}");
        }
    }

    /// Without `--num-envs` an actor plays rounds of what the learner's
    /// handshake says (its `sampler.num_envs`: one round is one update's
    /// worth); a learner that says nothing (0) gets the default config's.
    #[test]
    fn the_actor_batch_defaults_to_the_learners_env_slots() {
        let parse = |extra: &[&str]| {
            let mut argv = vec!["actor", "--learner-addr", "http://x:1"];
            argv.extend_from_slice(extra);
            actor::Args::try_parse_from(argv).expect("parses").num_envs
        };
        let cfg = learner::config::TrainConfig::for_variant("bimrl").expect("defaults");
        let mut run = common::wire::RunInfo {
            run_id: "r".into(),
            protocol_version: common::wire::PROTOCOL_VERSION,
            model_config: common::model::ModelConfig::bimrl(100),
            env_id: "MiniGrid-Empty-5x5-v0".into(),
            episodes_per_task: 4,
            latent_dim: 8,
            horizon: 400,
            policy_version: 0,
            max_policy_lag: 3,
            num_envs: 5,
        };
        assert_eq!(parse(&[]), None);
        assert_eq!(actor::round_size(parse(&[]), &run), 5);
        assert_eq!(actor::round_size(parse(&["--num-envs", "7"]), &run), 7);
        run.num_envs = 0;
        assert_eq!(actor::round_size(None, &run), cfg.sampler.num_envs);
        assert_eq!(actor::FALLBACK_NUM_ENVS, cfg.sampler.num_envs);
    }

    #[test]
    fn learner_rejects_an_unknown_env_listing_the_known_ones() {
        let args = learner::Args::try_parse_from(["learner", "--env", "MiniGrid-Bogus-v0"])
            .expect("parses");
        let msg = format!(
            "{:#}",
            learner::run(args, std::future::pending()).unwrap_err()
        );
        assert!(
            msg.contains("MiniGrid-Bogus-v0") && msg.contains("MiniGrid-MultiRoom-N4-S5-v1"),
            "{msg}"
        );
    }
}

mod tidy {
    use std::path::{Path, PathBuf};

    fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
        for entry in std::fs::read_dir(dir).expect("readable dir") {
            let path = entry.expect("dir entry").path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if path.is_dir() {
                if !matches!(name, "target" | "fixtures" | ".git") && !name.starts_with(".venv") {
                    rust_files(&path, out);
                }
            } else if name.ends_with(".rs") {
                out.push(path);
            }
        }
    }

    /// Every Rust file opens with a `//!` comment saying why it exists.
    #[test]
    fn every_rust_file_has_a_module_doc() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("workspace root");
        let mut files = Vec::new();
        for krate in [
            "minigrid",
            "common",
            "actor",
            "learner",
            "tests",
            "python",
            "tools/torch-opcount",
        ] {
            rust_files(&root.join(krate), &mut files);
        }
        assert!(files.len() > 20, "found only {} files", files.len());
        // Files pulled in with include! are fragments, not modules.
        let missing: Vec<_> = files
            .iter()
            .filter(|f| !f.ends_with("build_rpath.rs"))
            .filter(|f| {
                let text = std::fs::read_to_string(f).expect("utf-8 source");
                !text.trim_start().starts_with("//!")
            })
            .collect();
        assert!(
            missing.is_empty(),
            "files without a //! module doc: {missing:?}"
        );
    }

    /// The Python bindings allow `unsafe_code` only for what pyo3's macros
    /// expand to (python/Cargo.toml); their own source writes none.
    #[test]
    fn python_bindings_write_no_unsafe_code() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("workspace root");
        let mut files = Vec::new();
        rust_files(&root.join("python/src"), &mut files);
        assert!(!files.is_empty(), "no sources under python/src");
        for f in files {
            let text = std::fs::read_to_string(&f).expect("utf-8 source");
            assert!(
                !text.contains("unsafe"),
                "{} contains `unsafe`",
                f.display()
            );
        }
    }

    /// The engine library stays free of tch, tonic and IO (ARCHITECTURE.md).
    /// Cargo already refuses tch and tonic there (the crate does not depend
    /// on them; scripts/test.sh checks `cargo tree`); IO is what this catches.
    /// The `minigrid` CLI under `src/bin` reads and writes files by design.
    #[test]
    fn minigrid_engine_imports_no_tch_or_tonic() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("workspace root");
        let mut files = Vec::new();
        rust_files(&root.join("minigrid/src"), &mut files);
        let cli = root.join("minigrid/src/bin");
        files.retain(|f| !f.starts_with(&cli));
        assert!(files.len() > 10, "found only {} engine files", files.len());
        for f in files {
            let text = std::fs::read_to_string(&f).expect("utf-8 source");
            for banned in ["tch::", "tonic::", "std::fs", "std::net"] {
                assert!(!text.contains(banned), "{} uses {banned}", f.display());
            }
        }
    }
}
