//! The distributed learner: the gRPC service actors connect to, the
//! Prometheus endpoint, and the trainer thread that turns accepted tasks into
//! updates and publishes every new version of the weights.
//!
//! Threads: a small tokio runtime runs the service, the metrics server and
//! the signal handler; the trainer runs on its own std thread (libtorch work
//! must not block the runtime) and reaches the service only through the two
//! channels of [`Channels`]: it publishes on the `watch` sender and dequeues
//! from the bounded `mpsc` receiver. The trainer builds the [`Learner`]
//! itself (resuming from the newest checkpoint with `--resume`) and hands the
//! first snapshot back before anything is served, so actors never see a
//! version that was not trained.
//!
//! Shutdown: the caller's shutdown future (the binary's: SIGINT or SIGTERM)
//! sets the stop flag; the trainer finishes the update in progress (a
//! half-collected batch is dropped), writes the final checkpoint and returns;
//! then the service turns NOT_SERVING, ends its streams and
//! [`run_distributed`] returns. Reaching the frame budget takes the same path.
//! The caller binds the sockets ([`Listeners`]), so a test can serve on port 0
//! and stop the learner with a channel, in-process.
//!
//! Versions: the policy version is `Learner::updates`, which checkpoints
//! restore, so versions stay monotonic across a stop and `--resume`.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc as std_mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use common::model::Agent;
use common::sampler::RoundBudget;
use tch::Device;
use tokio::net::TcpListener;
use tokio::runtime::Handle;
use tokio::sync::{mpsc, watch};

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::ledger::{TaskLedger, TaskOrigin};
use crate::metrics::{serve_metrics, Metrics};
use crate::recorder::{CheckpointPolicy, RunRecorder};
use crate::service::{serve, Channels, PolicySnapshot, ServiceConfig, Submitted, TlsIdentity};
use crate::trainer::{diagnostic_values, train_returns};
use crate::update::Learner;

/// How long the trainer waits on an empty queue before it looks at the stop
/// flag again.
const RECV_POLL: Duration = Duration::from_millis(200);

/// What the distributed learner needs beyond the training config (all from
/// the command line).
#[derive(Clone, Debug)]
pub struct DistributedOptions {
    /// Bearer token actors must present.
    pub auth_token: Option<String>,
    /// TLS identity of the service (`None` = plaintext).
    pub tls: Option<TlsIdentity>,
    /// Versions a trajectory may lag behind the learner, at arrival and
    /// again when the trainer takes it off the queue.
    pub max_policy_lag: u64,
    /// Resume from the newest checkpoint of the run dir (fresh if none).
    pub resume: bool,
    /// Write a checkpoint every this many updates (0 = only at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept (the newest).
    pub keep_checkpoints: usize,
    /// Accept and drop trajectories without training (actor benchmarks).
    pub discard: bool,
    /// Trajectory queue slots (the credit pool of all actors); 0 picks
    /// `tasks_per_update`, one update's worth.
    pub queue_capacity: usize,
    /// Credits (queue slots) one actor stream may hold.
    pub actor_credits: u32,
    /// Actors registered at once (more are refused and retry).
    pub max_actors: usize,
    /// TCP connections open at once.
    pub max_connections: usize,
}

/// What the trainer thread reports once its learner exists.
struct Ready {
    snapshot: PolicySnapshot,
    run_id: String,
    updates: u64,
    frames: u64,
}

/// Seconds the trainer thread spent per section since it started.
#[derive(Debug, Default)]
struct SectionTimes {
    receive: f64,
    update: f64,
    publish: f64,
    eval: f64,
    checkpoint: f64,
}

impl SectionTimes {
    fn report(&self, metrics: &Metrics, wall: f64) {
        let wall = wall.max(1e-9);
        for (name, secs) in [
            ("receive", self.receive),
            ("update", self.update),
            ("publish", self.publish),
            ("eval", self.eval),
            ("checkpoint", self.checkpoint),
        ] {
            metrics.set_time_share(name, secs / wall);
        }
    }
}

/// Trajectory queue slots: `requested`, or when 0 one update's worth. A
/// queued task is trained about slots / `tasks_per_update` versions after
/// the weights that played it, so slots past one update buy a slow learner
/// nothing but stale tasks: at the authors' rate (8 optimiser steps a
/// version) `tasks_per_update + 16`, two updates' worth, had one actor's
/// tasks trained 1-4 versions late and the run falling behind the
/// in-process seeds (docs/results-authors-rate.md, the thirty-seventh
/// session). With an actor-bound learner the queue is near empty anyway.
pub fn queue_capacity(requested: usize, tasks_per_update: usize) -> usize {
    match requested {
        0 => tasks_per_update.max(1),
        n => n,
    }
}

/// A run id for a fresh run: the variant, the env and the start time.
fn fresh_run_id(cfg: &TrainConfig) -> String {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    format!("{}-{}-{secs}", cfg.run.variant, cfg.run.env_id)
}

/// The acting weights as one in-memory blob (every variable of the agent's
/// VarStore, running-norm buffers included, in libtorch's stream format);
/// actors load it with `VarStore::load_from_stream`.
pub fn export_weights(agent: &Agent) -> Result<Vec<u8>> {
    let mut blob = Vec::new();
    agent
        .vs
        .save_to_stream(&mut blob)
        .context("exporting the weights")?;
    Ok(blob)
}

/// Writes `text` to `path` through a temporary file and a rename, so a
/// reader never sees half a line.
fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
}

/// Resolves when the stop flag turns true (or its sender is gone).
async fn stopped(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Where a serving learner writes its gRPC address (`RUN_DIR/learner.addr`),
/// so that whoever started it with `--port 0` can point actors at it.
pub const ADDR_FILE: &str = "learner.addr";

/// The learner's bound sockets. The gRPC service's address is printed as
/// `listening on ADDR` and written to `RUN_DIR/learner.addr` once it serves,
/// the metrics endpoint's as `metrics on ADDR` and `RUN_DIR/metrics.addr`.
#[derive(Debug)]
pub struct Listeners {
    /// The gRPC service actors connect to.
    pub grpc: std::net::TcpListener,
    /// The Prometheus endpoint, if any.
    pub metrics: Option<std::net::TcpListener>,
}

impl Listeners {
    /// Binds `port` (and `metrics_port`) on all interfaces; 0 picks a free
    /// port. Connections that arrive before the learner serves wait in the
    /// backlog.
    pub fn bind(port: u16, metrics_port: Option<u16>) -> Result<Listeners> {
        let bind = |port: u16, what: &str| -> Result<std::net::TcpListener> {
            let listener = std::net::TcpListener::bind(("0.0.0.0", port))
                .with_context(|| format!("binding the {what} port {port}"))?;
            listener
                .set_nonblocking(true)
                .with_context(|| format!("making the {what} socket non-blocking"))?;
            Ok(listener)
        };
        Ok(Listeners {
            grpc: bind(port, "gRPC")?,
            metrics: metrics_port.map(|p| bind(p, "metrics")).transpose()?,
        })
    }
}

/// Runs the distributed learner on `listeners` until the frame budget is
/// reached or `shutdown` resolves (polled on the learner's runtime, so a
/// signal future may be passed).
pub fn run_distributed(
    cfg: TrainConfig,
    run_dir: &Path,
    device: Device,
    opts: DistributedOptions,
    listeners: Listeners,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("creating run dir {}", run_dir.display()))?;
    write_atomic(&run_dir.join("config.toml"), &cfg.to_toml())?;
    let model_cfg = cfg.model_config()?;
    let capacity = queue_capacity(opts.queue_capacity, cfg.sampler.tasks_per_update);
    let metrics = Arc::new(Metrics::new());
    let (stop_tx, stop_rx) = watch::channel(false);
    let stop_tx = Arc::new(stop_tx);
    let (traj_tx, traj_rx) = mpsc::channel::<Submitted>(capacity);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("learner-io")
        .build()
        .context("starting the tokio runtime")?;

    // The trainer builds (or resumes) the learner, reports the first
    // snapshot, then trains.
    let (ready_tx, ready_rx) = std_mpsc::channel::<Result<Ready>>();
    let (policy_tx_slot, policy_tx_rx) = std_mpsc::channel::<watch::Sender<Arc<PolicySnapshot>>>();
    let trainer = {
        let cfg = cfg.clone();
        let run_dir = run_dir.to_owned();
        let metrics = metrics.clone();
        let stop = stop_rx.clone();
        let handle = runtime.handle().clone();
        let opts = opts.clone();
        std::thread::Builder::new()
            .name("trainer".into())
            .spawn(move || -> Result<()> {
                let (mut learner, run_id) = match build_learner(&cfg, &run_dir, device, &opts) {
                    Ok(built) => built,
                    Err(err) => {
                        let _ = ready_tx.send(Err(err));
                        return Ok(());
                    }
                };
                let blob = export_weights(&learner.agent)?;
                let _ = ready_tx.send(Ok(Ready {
                    snapshot: PolicySnapshot::new(learner.version(), blob),
                    run_id: run_id.clone(),
                    updates: learner.updates,
                    frames: learner.frames,
                }));
                let Ok(policy_tx) = policy_tx_rx.recv() else {
                    return Ok(());
                };
                let mut trainer = Trainer {
                    cfg,
                    run_dir,
                    device,
                    opts,
                    metrics,
                    policy_tx,
                    traj_rx,
                    stop,
                    handle,
                    run_id,
                };
                trainer.train(&mut learner)
            })
            .context("starting the trainer thread")?
    };
    let ready = match ready_rx.recv() {
        Ok(Ok(ready)) => ready,
        Ok(Err(err)) => return Err(err),
        Err(_) => {
            return match trainer.join() {
                Ok(res) => res.and_then(|()| bail!("the trainer stopped before it started")),
                Err(_) => bail!("the trainer thread panicked while starting"),
            }
        }
    };
    metrics.add_frames(ready.frames);
    metrics.set_version(ready.updates);
    for _ in 0..ready.updates {
        metrics.inc_updates();
    }
    let (policy_tx, policy_rx) = watch::channel(Arc::new(ready.snapshot));
    let _ = policy_tx_slot.send(policy_tx);

    let service_cfg = ServiceConfig {
        run_id: ready.run_id,
        model_config: model_cfg.clone(),
        env_id: cfg.run.env_id.clone(),
        episodes_per_task: cfg.run.episodes_per_task as u32,
        latent_dim: model_cfg.encoder.latent as u32,
        horizon: cfg.horizon() as u32,
        max_policy_lag: opts.max_policy_lag,
        actor_num_envs: u32::try_from(cfg.sampler.num_envs).unwrap_or(u32::MAX),
        auth_token: opts.auth_token.clone(),
        max_message_bytes: common::wire::DEFAULT_MAX_MESSAGE_BYTES,
        initial_credits: opts.actor_credits,
        max_actors: opts.max_actors,
        max_connections: opts.max_connections,
    };
    let (max_policy_lag, actor_credits) = (opts.max_policy_lag, opts.actor_credits);
    let run_dir = run_dir.to_owned();
    let served = runtime.block_on(async move {
        let listener = TcpListener::from_std(listeners.grpc).context("serving the gRPC socket")?;
        let addr = listener.local_addr().context("bound address")?;
        write_atomic(&run_dir.join(ADDR_FILE), &format!("{addr}\n"))?;
        common::outln!("listening on {addr}");
        // The pacing goes into the run's log: a run dir's config.toml holds
        // the training config only, and these decide how stale its tasks are.
        tracing::info!(
            %addr,
            max_policy_lag,
            queue_capacity = capacity,
            actor_credits,
            "learner service listening"
        );
        if let Some(listener) = listeners.metrics {
            let listener = TcpListener::from_std(listener).context("serving the metrics socket")?;
            let addr = listener.local_addr().context("bound metrics address")?;
            write_atomic(&run_dir.join("metrics.addr"), &format!("{addr}\n"))?;
            common::outln!("metrics on {addr}");
            tokio::spawn(serve_metrics(
                listener,
                metrics.clone(),
                stopped(stop_rx.clone()),
            ));
        }
        let _ = std::io::stdout().flush();
        let stop = stop_tx.clone();
        tokio::spawn(async move {
            shutdown.await;
            let _ = stop.send(true);
        });
        let server = tokio::spawn(serve(
            listener,
            service_cfg,
            Channels {
                policy: policy_rx,
                trajectories: traj_tx,
            },
            metrics.clone(),
            opts.tls.clone(),
            stopped(stop_rx.clone()),
        ));
        let trained = tokio::task::spawn_blocking(move || trainer.join())
            .await
            .context("joining the trainer")?;
        // Budget reached, stopped by a signal, or failed: stop serving.
        let _ = stop_tx.send(true);
        let served = server.await.context("joining the service")?;
        let trained = match trained {
            Ok(res) => res,
            Err(_) => bail!("the trainer thread panicked"),
        };
        trained?;
        served.context("serving actors")?;
        Ok::<(), anyhow::Error>(())
    });
    runtime.shutdown_timeout(Duration::from_secs(1));
    served
}

/// A fresh learner, or the newest checkpoint's with `--resume`, and the
/// run id.
fn build_learner(
    cfg: &TrainConfig,
    run_dir: &Path,
    device: Device,
    opts: &DistributedOptions,
) -> Result<(Learner, String)> {
    let mut learner = Learner::new(cfg.clone(), device)?;
    let mut run_id = fresh_run_id(cfg);
    if opts.resume {
        match checkpoint::latest_intact(run_dir)? {
            Some(dir) => {
                let meta = checkpoint::load(&dir, &mut learner)
                    .with_context(|| format!("resuming from {}", dir.display()))?;
                run_id = meta.run_id;
                common::outln!(
                    "resumed from {} (update {}, {} frames)",
                    dir.display(),
                    meta.updates,
                    meta.frames
                );
                tracing::info!(checkpoint = %dir.display(), updates = meta.updates, frames = meta.frames, "resumed");
            }
            None => {
                tracing::info!(run_dir = %run_dir.display(), "no checkpoint to resume from; starting fresh");
            }
        }
    }
    Ok((learner, run_id))
}

/// The trainer thread's state.
struct Trainer {
    cfg: TrainConfig,
    run_dir: PathBuf,
    device: Device,
    opts: DistributedOptions,
    metrics: Arc<Metrics>,
    /// Newest weights; dropping it (when the trainer returns) ends the
    /// actors' policy watches.
    policy_tx: watch::Sender<Arc<PolicySnapshot>>,
    /// Accepted tasks; the service's streams hold the senders.
    traj_rx: mpsc::Receiver<Submitted>,
    stop: watch::Receiver<bool>,
    handle: Handle,
    run_id: String,
}

/// The one-line progress display: redrawn in place on a terminal, one line
/// per update otherwise (logs, pipes, tests).
struct Progress {
    tty: bool,
}

impl Progress {
    fn show(&self, line: &str) {
        let mut out = std::io::stdout().lock();
        if self.tty {
            let _ = write!(out, "\r{line}\x1b[K");
        } else {
            let _ = writeln!(out, "{line}");
        }
        let _ = out.flush();
    }

    fn finish(&self) {
        if self.tty {
            common::outln!();
        }
    }
}

impl Trainer {
    fn stopping(&self) -> bool {
        *self.stop.borrow()
    }

    /// Fills the empty `tasks` from the queue until `budget` is met; false
    /// when a stop came first. The lag window holds here too, at training
    /// time: a task that aged in the queue past `max_policy_lag` versions
    /// behind `current` is dropped and counted stale, so with
    /// `--max-policy-lag 0` every trained task was acted by the weights it
    /// trains, as in-process (the actors' queued rounds are otherwise 3
    /// versions old with one actor).
    fn collect(
        &mut self,
        budget: RoundBudget,
        current: u64,
        tasks: &mut Vec<Submitted>,
    ) -> Result<bool> {
        let mut frames = 0;
        let oldest = crate::service::oldest_accepted(current, self.opts.max_policy_lag);
        while !budget.met_by(tasks.len(), frames) {
            if self.stopping() {
                return Ok(false);
            }
            let rx = &mut self.traj_rx;
            match self
                .handle
                .block_on(async { tokio::time::timeout(RECV_POLL, rx.recv()).await })
            {
                Ok(Some(submitted)) if submitted.trajectory.policy_version < oldest => {
                    self.metrics.inc_stale();
                }
                Ok(Some(submitted)) => {
                    frames += submitted.trajectory.len();
                    tasks.push(submitted);
                }
                // A stop closes the service, and with it the queue, maybe
                // before this loop saw the flag: that is a normal shutdown.
                Ok(None) if self.stopping() => return Ok(false),
                Ok(None) => bail!("the service closed the trajectory queue"),
                Err(_elapsed) => {}
            }
        }
        Ok(true)
    }

    fn train(&mut self, learner: &mut Learner) -> Result<()> {
        let cfg = self.cfg.clone();
        let episodes = cfg.run.episodes_per_task;
        let mut recorder = if self.opts.discard {
            None
        } else {
            Some(RunRecorder::open(
                &cfg,
                &self.run_dir,
                self.device,
                learner,
                &self.run_id,
                CheckpointPolicy {
                    every: self.opts.checkpoint_every,
                    keep: self.opts.keep_checkpoints,
                },
            )?)
        };
        let progress = Progress {
            tty: std::io::stdout().is_terminal(),
        };
        let start = Instant::now();
        let frames_at_start = learner.frames;
        let mut times = SectionTimes::default();
        let mut ledger = match recorder {
            Some(_) => Some(TaskLedger::open(&self.run_dir, learner.updates)?),
            None => None,
        };
        let mut submitted = Vec::with_capacity(cfg.sampler.tasks_per_update);
        let mut tasks = Vec::with_capacity(cfg.sampler.tasks_per_update);
        while learner.frames < cfg.run.total_frames {
            submitted.clear();
            let started = Instant::now();
            let complete = self.collect(cfg.round_budget(), learner.version(), &mut submitted)?;
            times.receive += started.elapsed().as_secs_f64();
            if !complete {
                break;
            }
            // The trajectories move into the update's batch; the ledger
            // keeps where they came from.
            let origins: Vec<TaskOrigin> = submitted.iter().map(TaskOrigin::of).collect();
            tasks.clear();
            tasks.extend(submitted.drain(..).map(|s| s.trajectory));
            let frames: u64 = tasks.iter().map(|t| t.len() as u64).sum();
            let Some(rec) = recorder.as_mut() else {
                learner.frames += frames;
                self.metrics.add_frames(frames);
                let fps = (learner.frames - frames_at_start) as f64 / start.elapsed().as_secs_f64();
                self.metrics.set_fps(fps);
                progress.show(&format!(
                    "discard | frames {:>9} | {fps:>7.0} fps received | actors {}",
                    learner.frames,
                    self.metrics.actors_connected()
                ));
                continue;
            };
            let train_returns = train_returns(&tasks, episodes);
            let started = Instant::now();
            let frames_before = learner.frames;
            for t in &tasks {
                self.metrics
                    .observe_policy_lag(learner.version().saturating_sub(t.policy_version));
            }
            let skipped_before = learner.skipped.clone();
            let stats = learner.update(&tasks);
            times.update += started.elapsed().as_secs_f64();
            for (reason, n) in &learner.skipped {
                let new = n - skipped_before.get(reason).copied().unwrap_or(0);
                self.metrics.add_updates_skipped(reason, new);
            }
            if let Err(err) = learner.health() {
                // Never publish bad weights. Skipped steps left the weights
                // as they were, so those are the last good ones to keep.
                if matches!(err, crate::update::LearnerError::NonFinite { .. }) {
                    rec.checkpoint(learner)?;
                }
                return Err(err).context("training stopped");
            }

            let started = Instant::now();
            let blob = export_weights(&learner.agent)?;
            self.policy_tx
                .send_replace(Arc::new(PolicySnapshot::new(learner.version(), blob)));
            times.publish += started.elapsed().as_secs_f64();

            let fps = rec.fps(learner);
            let m = &self.metrics;
            m.add_frames(learner.frames - frames_before);
            m.inc_updates();
            m.set_version(learner.version());
            m.set_fps(fps);
            for (name, value) in &stats {
                if let Some(short) = name.strip_prefix("losses/") {
                    m.set_loss(short, *value);
                }
            }
            for (name, value) in diagnostic_values(&stats) {
                m.set_diagnostic(name, value);
            }
            // The update's tasks, before its checkpoint (a resume drops the
            // rows of updates the checkpoint does not hold).
            if let Some(ledger) = ledger.as_mut() {
                ledger.append(learner.updates, &origins)?;
            }
            // Evaluation, the CSV row and the periodic checkpoint.
            let started = Instant::now();
            rec.record(learner, &train_returns, &stats)?;
            times.eval += started.elapsed().as_secs_f64();
            m.set_checkpoint_failures(rec.checkpoint_failures());
            if let Some(e) = rec.headline() {
                for (k, r) in e.returns.iter().enumerate() {
                    m.set_eval_return(k as u32 + 1, *r);
                }
            }
            let wall = start.elapsed().as_secs_f64();
            times.report(m, wall);
            let eval_ep = rec
                .headline()
                .and_then(|e| e.returns.last().copied())
                .map_or_else(|| "-".to_owned(), |r| format!("{r:.3}"));
            progress.show(&format!(
                "update {:>5} | frames {:>9} | {:>6.0} fps | version {} | eval ep{episodes} {eval_ep} | loss {:.4} | actors {} | transport {:.1}%",
                learner.updates,
                learner.frames,
                fps,
                learner.version(),
                stats.get("losses/total").copied().unwrap_or(f64::NAN),
                m.actors_connected(),
                100.0 * (times.publish + times.receive) / wall.max(1e-9),
            ));
        }
        progress.finish();
        if let Some(rec) = recorder.as_mut() {
            let started = Instant::now();
            rec.finish(learner)?;
            times.checkpoint += started.elapsed().as_secs_f64();
            let wall = start.elapsed().as_secs_f64();
            times.report(&self.metrics, wall);
            tracing::info!(
                updates = learner.updates,
                frames = learner.frames,
                wall_s = format!("{wall:.1}"),
                receive_share = format!("{:.3}", times.receive / wall.max(1e-9)),
                update_share = format!("{:.3}", times.update / wall.max(1e-9)),
                publish_share = format!("{:.3}", times.publish / wall.max(1e-9)),
                eval_share = format!("{:.3}", times.eval / wall.max(1e-9)),
                checkpoint_share = format!("{:.3}", times.checkpoint / wall.max(1e-9)),
                "trainer stopped"
            );
            common::outln!(
                "trainer time: update {:.1} s, publish {:.2} s, receive {:.1} s, eval + record {:.1} s, final {:.2} s of {wall:.1} s",
                times.update, times.publish, times.receive, times.eval, times.checkpoint
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::queue_capacity;

    #[test]
    fn the_default_queue_holds_one_update() {
        assert_eq!(queue_capacity(0, 16), 16);
        assert_eq!(queue_capacity(0, 0), 1);
        assert_eq!(queue_capacity(40, 16), 40);
    }
}
