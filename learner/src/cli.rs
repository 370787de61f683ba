//! The `learner` command line: parse, resolve the config, then run either the
//! in-process trainer (`--in-process`: envs, model and updates in this one
//! process) or the gRPC learner that actors connect to.

use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use clap::Parser;
use tonic_health::pb::health_check_response::ServingStatus;

use crate::config::TrainConfig;
use crate::distributed::Listeners;
use crate::service::DEFAULT_INITIAL_CREDITS;

/// Command line of `learner`.
#[derive(Parser, Debug)]
#[command(
    name = "learner",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("BIMRL_BUILD_COMMIT"), ")"),
    about = "BIMRL learner: trains BIMRL (or a baseline) on MiniGrid meta-RL tasks"
)]
pub struct Args {
    /// A study (a grid of runs) or its report instead of one run.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Port of the gRPC service actors connect to.
    #[arg(long, default_value_t = 50051)]
    pub port: u16,
    /// TOML file overriding configs/bimrl.toml (any subset of its fields).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model variant: bimrl, bimrl-no-memory, bimrl-no-hebbian, bimrl-no-value-pred,
    /// bimrl-no-nstep, varibad, rl2, varibad-bebold, hyperx.
    #[arg(long)]
    pub variant: Option<String>,
    /// MiniGrid env id of the tasks (default from the config).
    #[arg(long)]
    pub env: Option<String>,
    /// Run directory (config, metrics, checkpoints, plots).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Resume from the newest checkpoint in the run dir (starts fresh if none).
    #[arg(long)]
    pub resume: bool,
    /// Training budget in frames (overrides the config).
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Threads each update splits its lanes over (overrides the config's
    /// `run.update_threads`; the same update, computed in parts). 2 uses
    /// the second core of a 2-core machine while the learner updates.
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub update_threads: Option<usize>,
    /// Port of the Prometheus metrics endpoint.
    #[arg(long)]
    pub metrics_port: Option<u16>,
    /// Shared secret actors must present (also BIMRL_AUTH_TOKEN).
    #[arg(long, env = "BIMRL_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// TLS certificate (PEM) of the gRPC service.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Drop trajectories acted by weights more than K versions old (at
    /// arrival, and again when the trainer takes them off the queue; 0 =
    /// on-policy, as in-process training is, at the cost of the actors'
    /// queued rounds). Tasks inside the window train by decoupled PPO
    /// (`ppo.decoupled`, on in the default config): clipped against the
    /// current weights' policy and weighted by π_current / π_behaviour, so
    /// a lag of a few versions does not anchor the policy to the one that
    /// acted. Measured (scripts/measure-policy-lag.sh, 2 cores, default
    /// config): 1 actor trains on tasks 3 versions old, 4 actors on tasks up
    /// to 9 old. Plain PPO at that lag (clip against the behaviour policy)
    /// kept BIMRL on N4-S5 near the uniform policy for 100 updates
    /// (docs/results.md, the eleventh and twelfth sessions).
    #[arg(long, default_value_t = 8)]
    pub max_policy_lag: u64,
    /// Device: cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Train in this process, without actors or network.
    #[arg(long)]
    pub in_process: bool,
    /// Print the model's module tree with parameter counts and exit.
    #[arg(long)]
    pub describe: bool,
    /// Write a checkpoint every this many updates (0 = only at shutdown);
    /// one is always written when training stops.
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u64,
    /// Checkpoints kept in the run dir (the newest).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    pub keep_checkpoints: u64,
    /// Trajectory queue slots shared by all actors as credits (0 =
    /// tasks_per_update, one update's worth). More slots let more actors
    /// send without waiting, but queued tasks age by about slots /
    /// tasks_per_update versions before they are trained on.
    #[arg(long, default_value_t = 0)]
    pub queue_capacity: usize,
    /// Queue slots one actor may hold as credits, i.e. tasks it may have in
    /// flight. Enough to stream a round of tasks without a round trip per
    /// task; fewer spreads a small queue more evenly over many actors.
    #[arg(long, default_value_t = DEFAULT_INITIAL_CREDITS,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub actor_credits: u32,
    /// Actors registered at once; one more is refused with
    /// RESOURCE_EXHAUSTED and retries with backoff.
    #[arg(long, default_value_t = crate::service::DEFAULT_MAX_ACTORS,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub max_actors: usize,
    /// TCP connections open at once; past it new ones are closed on accept
    /// (a connection that sends nothing for 10 s is closed too).
    #[arg(long, default_value_t = crate::service::DEFAULT_MAX_CONNECTIONS,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub max_connections: usize,
    /// Benchmarking: accept trajectories and drop them without training, so
    /// the actors are the bottleneck.
    #[arg(long, hide = true)]
    pub discard: bool,
    /// Probe mode, for container health checks: ask the learner at this
    /// address (`http://HOST:PORT`, plaintext) for its `grpc.health.v1`
    /// status of the whole server (service ""), print it and exit 0 when
    /// SERVING, 1 otherwise (also on no answer within 3 s). Trains nothing.
    #[arg(long, value_name = "URL")]
    pub health_check: Option<String>,
    /// Stop as on SIGTERM (finish the update, checkpoint) when the process
    /// that started this learner exits (`learner study` starts its
    /// distributed runs' learners so).
    #[arg(long)]
    pub exit_with_parent: bool,
}

/// The subcommands; without one, `learner` trains one run.
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Runs every (task, variant, seed) of a study spec as in-process
    /// training children, `--jobs` at a time; started again it skips
    /// finished runs and resumes unfinished ones from their checkpoints.
    Study {
        /// The study spec (TOML; see results/paper-study.toml).
        spec: PathBuf,
        /// Runs at a time (default: the spec's `jobs`, else the core count).
        #[arg(long)]
        jobs: Option<usize>,
        /// List the runs and their state, start nothing.
        #[arg(long)]
        dry_run: bool,
        /// Only the runs of these env ids (comma-separated; default all).
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Only the runs of these variants (comma-separated; default all).
        #[arg(long, value_delimiter = ',')]
        variants: Vec<String>,
        /// Only the runs of these seeds (comma-separated; default all).
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<i64>,
        /// Seconds between progress tables when stdout is not a terminal.
        #[arg(long, default_value_t = 60)]
        table_every: u64,
    },
    /// Writes the study's figures and results page from its runs' CSVs.
    Report {
        /// The study spec whose runs to report.
        spec: PathBuf,
        /// Where the figures go (default: the spec's out_dir).
        #[arg(long)]
        figures: Option<PathBuf>,
        /// The results page to write.
        #[arg(long, default_value = "docs/results.md")]
        page: PathBuf,
    },
    /// Plays a trained agent on held-out tasks (the final evaluation's) and
    /// writes an animated GIF of every step of their episodes: the full grid
    /// beside the agent's 7×7 view, with episode, step and return.
    Watch {
        /// The run dir: its config.toml, and weights from final/ (else its
        /// newest intact checkpoint).
        run_dir: PathBuf,
        /// A weights dir (weights.safetensors + model.json) to use instead.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Index of the first held-out task.
        #[arg(long, default_value_t = 0)]
        task: u64,
        /// Tasks to play, one after the other.
        #[arg(long, default_value_t = 1)]
        tasks: u64,
        /// Sample actions from the policy instead of taking the argmax.
        #[arg(long)]
        sampled: bool,
        /// The GIF to write (default: RUN_DIR/agent-task<TASK>.gif).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Milliseconds per step (at least 20).
        #[arg(long, default_value_t = 120)]
        step_ms: u16,
    },
}

/// How long `--health-check` waits for the connection and the answer together.
pub const HEALTH_CHECK_TIMEOUT: Duration = Duration::from_secs(3);

/// Asks `addr` (`http://HOST:PORT`) for the `grpc.health.v1` status of the
/// service "" (the whole server), within `timeout` for connecting and the
/// answer together.
pub fn health_check(addr: &str, timeout: Duration) -> Result<ServingStatus> {
    use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
    let endpoint = tonic::transport::Endpoint::from_shared(addr.to_owned())
        .with_context(|| format!("bad address {addr:?} (expected http://HOST:PORT)"))?
        .connect_timeout(timeout)
        .timeout(timeout);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    runtime.block_on(async {
        let probe = async {
            let channel = endpoint
                .connect()
                .await
                .with_context(|| format!("connecting to {addr}"))?;
            let reply = HealthClient::new(channel)
                .check(HealthCheckRequest {
                    service: String::new(),
                })
                .await
                .context("grpc.health.v1.Health/Check")?;
            Ok(reply.into_inner().status())
        };
        tokio::time::timeout(timeout, probe)
            .await
            .map_err(|_| anyhow!("no answer from {addr} within {timeout:?}"))?
    })
}

/// Defaults, variant preset, `--config` file, then the command-line overrides.
pub fn resolve_config(args: &Args) -> Result<TrainConfig> {
    let user = match &args.config {
        Some(path) => Some(
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
        ),
        None => None,
    };
    // The variant given on the command line wins over the file's.
    let file_variant = user
        .as_deref()
        .and_then(|t| toml::from_str::<toml::Value>(t).ok())
        .and_then(|v| v.get("run")?.get("variant")?.as_str().map(str::to_owned));
    let variant = args
        .variant
        .clone()
        .or(file_variant)
        .unwrap_or_else(|| "bimrl".to_owned());
    let mut merged = user.unwrap_or_default();
    merged.push('\n');
    let mut cfg =
        TrainConfig::resolve(&variant, Some(&merged)).context("resolving the training config")?;
    if let Some(env) = &args.env {
        cfg.run.env_id = env.clone();
    }
    if let Some(frames) = args.max_frames {
        cfg.run.total_frames = frames;
    }
    if let Some(threads) = args.update_threads {
        cfg.run.update_threads = threads;
    }
    if args.env.is_some() || args.max_frames.is_some() || args.update_threads.is_some() {
        cfg.validate().context("applying command-line overrides")?;
    }
    Ok(cfg)
}

/// What one `learner` invocation does: a subcommand, or one of the modes
/// its flags select (the flags users type stay: `learner --port` serves).
#[derive(Debug)]
pub enum Mode<'a> {
    /// `study`, `report` or `watch`.
    Command(&'a Command),
    /// `--health-check URL`: probe a learner and exit.
    HealthCheck(&'a str),
    /// `--describe`: print the model's module tree.
    Describe,
    /// `--in-process`: envs, model and updates in this process.
    InProcess,
    /// The gRPC learner actors connect to (no mode flag).
    Serve,
}

impl Args {
    /// The mode these arguments select; a subcommand wins, then
    /// `--health-check`, `--describe`, `--in-process`.
    pub fn mode(&self) -> Mode<'_> {
        if let Some(command) = &self.command {
            Mode::Command(command)
        } else if let Some(addr) = &self.health_check {
            Mode::HealthCheck(addr)
        } else if self.describe {
            Mode::Describe
        } else if self.in_process {
            Mode::InProcess
        } else {
            Mode::Serve
        }
    }
}

/// Runs the learner in the mode `args` select. `shutdown` stops a serving
/// or in-process learner (after the update in progress and a final
/// checkpoint); the binary passes the stop signals, a test a channel.
pub fn run(args: Args, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()> {
    match args.mode() {
        Mode::Command(command) => run_command(command, &args),
        Mode::HealthCheck(addr) => {
            // Exit status 1 for anything but SERVING, as probes expect (not
            // the 2 of main's error path).
            match health_check(addr, HEALTH_CHECK_TIMEOUT) {
                Ok(ServingStatus::Serving) => {
                    common::outln!("SERVING");
                    return Ok(());
                }
                Ok(status) => common::outln!("{}", status.as_str_name()),
                Err(err) => common::outln!("UNREACHABLE: {err:#}"),
            }
            std::process::exit(1);
        }
        Mode::Describe => {
            let cfg = resolve_config(&args)?;
            let device = common::edge::parse_device(&args.device)?;
            let agent = common::model::Agent::new(&cfg.model_config()?, device, cfg.run.seed);
            common::out!("{}", agent.describe());
            Ok(())
        }
        Mode::InProcess => run_in_process(&args, stop_flag(shutdown)?),
        Mode::Serve => {
            let cfg = resolve_config(&args)?;
            let listeners = Listeners::bind(args.port, args.metrics_port)?;
            serve(&args, cfg, listeners, shutdown)
        }
    }
}

/// `study`, `report` and `watch`.
fn run_command(command: &Command, args: &Args) -> Result<()> {
    match command {
        Command::Study {
            spec,
            jobs,
            dry_run,
            tasks,
            variants,
            seeds,
            table_every,
        } => {
            let opts = crate::study::StudyOptions {
                jobs: *jobs,
                only: crate::study::RunFilter {
                    tasks: tasks.clone(),
                    variants: variants.clone(),
                    seeds: seeds.clone(),
                },
                binaries: {
                    let learner = std::env::current_exe().context("locating the learner binary")?;
                    let actor =
                        learner.with_file_name(format!("actor{}", std::env::consts::EXE_SUFFIX));
                    crate::study::Binaries { learner, actor }
                },
                table_every: Duration::from_secs(*table_every),
                dry_run: *dry_run,
            };
            crate::study::run_study(spec, &opts)
        }
        Command::Report {
            spec,
            figures,
            page,
        } => crate::report::write_report(spec, figures.as_deref(), page),
        Command::Watch {
            run_dir,
            weights,
            task,
            tasks,
            sampled,
            out,
            step_ms,
        } => {
            let opts = crate::video::WatchOptions {
                run_dir: run_dir.clone(),
                weights: weights.clone(),
                task: *task,
                tasks: *tasks,
                sampled: *sampled,
                out: out.clone(),
                step_ms: *step_ms,
            };
            let done = crate::video::watch(&opts, common::edge::parse_device(&args.device)?)?;
            for (seed, returns) in &done.tasks {
                let r: Vec<String> = returns.iter().map(|r| format!("{r:.2}")).collect();
                common::outln!("task seed {seed}: returns by episode {}", r.join(" "));
            }
            common::outln!("wrote {} ({} frames)", done.out.display(), done.frames);
            Ok(())
        }
    }
}

/// A flag set when `shutdown` completes, watched by a thread of its own: the
/// in-process trainer is synchronous and polls it between rounds and updates.
/// The thread's runtime lives on after that, for the tasks `shutdown`
/// spawned (the binary's "second signal exits at once").
fn stop_flag(shutdown: impl Future<Output = ()> + Send + 'static) -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the signal thread's runtime")?;
    std::thread::Builder::new()
        .name("stop-signal".into())
        .spawn(move || {
            runtime.block_on(async move {
                shutdown.await;
                flag.store(true, Ordering::SeqCst);
                std::future::pending::<()>().await
            })
        })
        .context("starting the signal thread")?;
    Ok(stop)
}

/// `--in-process`: trains in this process and prints the progress lines,
/// until the budget or `stop`.
fn run_in_process(args: &Args, stop: Arc<AtomicBool>) -> Result<()> {
    let cfg = resolve_config(args)?;
    let device = common::edge::parse_device(&args.device)?;
    let run_dir = run_dir(args, &cfg);
    common::outln!(
        "training {} on {} in-process for {} frames (per update {}, of {} episodes each), run dir {}",
        cfg.run.variant,
        cfg.run.env_id,
        cfg.run.total_frames,
        cfg.update_size(),
        cfg.run.episodes_per_task,
        run_dir.display()
    );
    let opts = crate::trainer::InProcessOptions {
        resume: args.resume,
        checkpoints: crate::recorder::CheckpointPolicy {
            every: args.checkpoint_every,
            keep: args.keep_checkpoints as usize,
        },
        stop,
    };
    let summary = crate::trainer::train_in_process(cfg, &run_dir, device, &opts, |line| {
        common::outln!("{line}")
    })?;
    if summary.stopped {
        common::outln!(
            "stopped: {} frames, {} updates in {:.0} s; the checkpoint is current, --resume goes on",
            summary.frames,
            summary.updates,
            summary.seconds
        );
    } else if let Some(last) = summary.curve.last() {
        let rets: Vec<String> = last
            .eval
            .returns
            .iter()
            .map(|r| format!("{r:.3}"))
            .collect();
        common::outln!(
            "done: {} frames, {} updates in {:.0} s; held-out return per episode [{}]",
            summary.frames,
            summary.updates,
            summary.seconds,
            rets.join(", ")
        );
    }
    Ok(())
}

/// The run dir: `--run-dir`, else one named after the config.
fn run_dir(args: &Args, cfg: &TrainConfig) -> PathBuf {
    args.run_dir
        .clone()
        .unwrap_or_else(|| crate::trainer::default_run_dir(cfg))
}

/// The gRPC learner on `listeners` until its budget or `shutdown`.
fn serve(
    args: &Args,
    cfg: TrainConfig,
    listeners: Listeners,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let device = common::edge::parse_device(&args.device)?;
    let run_dir = run_dir(args, &cfg);
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => Some(
            crate::service::TlsIdentity::from_files(cert, key)
                .context("loading the TLS identity")?,
        ),
        _ => None,
    };
    let opts = crate::distributed::DistributedOptions {
        auth_token: args.auth_token.clone(),
        tls,
        max_policy_lag: args.max_policy_lag,
        resume: args.resume,
        checkpoint_every: args.checkpoint_every,
        keep_checkpoints: args.keep_checkpoints as usize,
        discard: args.discard,
        queue_capacity: args.queue_capacity,
        actor_credits: args.actor_credits,
        max_actors: args.max_actors,
        max_connections: args.max_connections,
    };
    tracing::info!(
        variant = %cfg.run.variant,
        env = %cfg.run.env_id,
        total_frames = cfg.run.total_frames,
        update = %cfg.update_size(),
        run_dir = %run_dir.display(),
        "starting the distributed learner"
    );
    crate::distributed::run_distributed(cfg, &run_dir, device, opts, listeners, shutdown)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The probe against a bare `grpc.health.v1` server on port 0: SERVING,
    /// then NOT_SERVING, then an error (bounded by the timeout) once it is gone.
    #[test]
    fn health_check_reports_the_servers_status() {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = format!("http://{}", listener.local_addr().unwrap());
        let (reporter, service) = tonic_health::server::health_reporter();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = rt.spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming_shutdown(
                    tokio_stream::wrappers::TcpListenerStream::new(listener),
                    async {
                        let _ = stop_rx.await;
                    },
                ),
        );
        let timeout = Duration::from_secs(3);
        assert_eq!(
            health_check(&addr, timeout).unwrap(),
            ServingStatus::Serving
        );
        rt.block_on(reporter.set_service_status("", tonic_health::ServingStatus::NotServing));
        assert_eq!(
            health_check(&addr, timeout).unwrap(),
            ServingStatus::NotServing
        );
        stop_tx.send(()).unwrap();
        rt.block_on(server).unwrap().unwrap();
        let started = std::time::Instant::now();
        assert!(health_check(&addr, timeout).is_err());
        assert!(started.elapsed() < Duration::from_secs(5));
        assert!(health_check("not a url", timeout).is_err());
    }
}
