//! The actor: steps many MiniGrid tasks with batched no-grad inference and
//! streams whole-task trajectories to the learner.
//!
//! # Layout
//! - [`client`]: the gRPC client (handshake, credit-respecting sender,
//!   policy watch, weight download) and reconnecting sessions.
//! - [`pacing`]: how many tasks a round plays.
//! - [`run`]: the acting loop below.
//!
//! # The acting loop
//! Per session (see [`client::run_with_reconnect`]): handshake, build the
//! model the learner announced in `RunInfo.model_config`, download the
//! newest weights, then repeat: play one round of `num_envs` whole tasks
//! (`--num-envs`, else the learner's `sampler.num_envs` from the handshake)
//! with one set of weights ([`Sampler::run_round`]) on a blocking thread
//! (libtorch inference is CPU-bound and must not stall the runtime's IO
//! tasks, which keep reading acks and policy notices) while the session
//! task streams the previous round's tasks (each send waits for a credit);
//! when both are done, at the task boundary, swap in newer weights if the
//! learner announced a version other than the one acting. Every task is
//! played by one policy version from its first step to its last, and the
//! sends (a round trip per credit) overlap the next round instead of
//! delaying it; a round's tasks reach the learner one round later.
//!
//! That overlap is taken only while credits are to spare (more than the
//! unsent round needs). Short of credits the learner is the bottleneck, and
//! a round played ahead would only age: then the loop sends, waits for a
//! credit, swaps in the newest weights and plays, so a slow learner trains
//! one actor's tasks about one version after the weights that played them.
//! And then a round plays only the credits in hand
//! ([`pacing::RoundSizer`]): an actor with a share of the queue plays its
//! share, not a full round that would wait for the others'.
//!
//! On a disconnect the session's sampler and unsent tasks are dropped (the
//! learner never sees a task spanning two sessions), the client backs off
//! and handshakes again with a new incarnation.
//!
//! # Seeds
//! Training seeds must not overlap between actors. Each actor process
//! draws from `SeedStream::training(slot, SEED_SLOTS)`: the seeds `≡ slot
//! (mod 2^24)`, with `slot` = `--seed` when given (reproducible; give each
//! actor its own), otherwise a hash of the actor id, the pid and the start
//! time. The stream's position survives reconnects, so a session never
//! replays seeds of the previous one. Hashed slots collide with
//! probability about n²/2^25 for n actors (0.03 % for 100); give explicit
//! `--seed`s for guaranteed disjointness. Each stream holds 2^24 seeds
//! before it would reach the held-out evaluation range (`EVAL_SEED_BASE` =
//! 2^48), i.e. 16 M tasks per actor.

pub mod client;
pub mod pacing;

use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use common::model::Agent;
use common::sampler::{Sampler, SeedStream};
use common::wire::RunInfo;
use minigrid::lookup;
use tch::Device;
use tokio::sync::watch;

use client::{run_with_reconnect, Backoff, ClientError, Session, SessionConfig, TrajectorySender};
use common::rollout::TaskTrajectory;

/// Seed-stream slots: actor `slot` plays the seeds `≡ slot (mod 2^24)`.
pub const SEED_SLOTS: u64 = 1 << 24;

/// Command line of `actor`.
#[derive(Parser, Debug)]
#[command(
    name = "actor",
    version,
    about = "BIMRL actor: steps MiniGrid tasks and streams them to a learner"
)]
pub struct Args {
    /// Learner address, e.g. http://127.0.0.1:50051 (https://… with --tls-ca).
    #[arg(long)]
    pub learner_addr: String,
    /// Environments stepped in one batch (= tasks per round); default: what
    /// the learner's handshake says (its config's `sampler.num_envs`, one
    /// update's worth), or FALLBACK_NUM_ENVS from a learner that says nothing.
    #[arg(long)]
    pub num_envs: Option<usize>,
    /// Shared secret the learner requires (also BIMRL_AUTH_TOKEN).
    #[arg(long, env = "BIMRL_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// PEM CA to verify the learner's TLS certificate (enables TLS; a
    /// self-signed learner certificate is its own CA).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// libtorch intra-op threads of this process.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(i32).range(1..))]
    pub threads: i32,
    /// Stable actor name (labels the learner's logs); default hostname-pid.
    #[arg(long)]
    pub actor_id: Option<String>,
    /// Device of inference: cpu or cuda[:N].
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Seed-stream slot in 0..2^24 (default: hashed from id, pid and time);
    /// give every actor its own for reproducible, disjoint training seeds.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop when the process that started this actor exits (`learner
    /// study` starts its distributed runs' actors so).
    #[arg(long)]
    pub exit_with_parent: bool,
}

/// `hostname-pid`.
fn default_actor_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "actor".to_owned());
    format!("{host}-{}", std::process::id())
}

/// The seed slot of this process (see the module doc).
fn seed_slot(args_seed: Option<u64>, actor_id: &str) -> Result<u64> {
    if let Some(seed) = args_seed {
        if seed >= SEED_SLOTS {
            bail!("--seed {seed} is out of range 0..{SEED_SLOTS}");
        }
        return Ok(seed);
    }
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write(actor_id.as_bytes());
    h.write_u64(client::new_incarnation());
    Ok(h.finish() % SEED_SLOTS)
}

/// Tasks per round when neither `--num-envs` nor the learner's handshake
/// gives one (a learner from before the handshake's `num_envs`): the default
/// config's `sampler.num_envs`.
pub const FALLBACK_NUM_ENVS: usize = 16;

/// Tasks per round: the actor's own `--num-envs`, else the learner's word.
pub fn round_size(requested: Option<usize>, run: &RunInfo) -> usize {
    match (requested, run.num_envs) {
        (Some(n), _) => n,
        (None, 0) => FALLBACK_NUM_ENVS,
        (None, n) => n as usize,
    }
}

/// What every session shares.
struct Shared {
    /// `--num-envs`, if given (else each session takes the handshake's).
    num_envs: Option<usize>,
    device: Device,
    /// The seed stream's position, carried from one session to the next.
    seeds: Mutex<SeedStream>,
    /// Set when the shutdown future resolves; checked between rounds and sends.
    stop: watch::Receiver<bool>,
    /// Frames sent (accepted or not), for the log.
    frames_sent: AtomicU64,
    /// Set with the stop: ends a round in play within one step, so that no
    /// thread is inside libtorch when the process exits.
    cancel: Arc<AtomicBool>,
}

/// Plays rounds on one session until the stop flag or an error.
async fn play(session: Session, ctx: &Shared) -> Result<(), ClientError> {
    let Session {
        mut client,
        run,
        mut trajectories,
        policy,
        ..
    } = session;
    let incompatible = |why: String| ClientError::Incompatible { why };
    let spec = lookup(&run.env_id).map_err(|e| incompatible(e.to_string()))?;
    let seed_base = ctx
        .seeds
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .next;
    let mut agent = Agent::new(&run.model_config, ctx.device, seed_base as i64);
    let (mut version, blob) = client.fetch_weights(0).await?;
    agent
        .load_weights_blob(&blob)
        .map_err(|e| incompatible(format!("weights version {version} do not load: {e}")))?;
    let start_seeds = *ctx.seeds.lock().unwrap_or_else(PoisonError::into_inner);
    let num_envs = round_size(ctx.num_envs, &run);
    let mut sampler = Sampler::new(
        &agent.model,
        spec,
        run.episodes_per_task as usize,
        num_envs,
        start_seeds,
        ctx.device,
    );
    tracing::info!(version, env = %run.env_id, model = %run.model_config.preset, num_envs, "acting");
    let mut stop = ctx.stop.clone();
    let mut last_log = Instant::now();
    let mut unsent: Vec<TaskTrajectory> = Vec::new();
    let mut sizer = pacing::RoundSizer::new(num_envs);
    loop {
        if *stop.borrow() {
            return Ok(());
        }
        // Play ahead only with credit to spare. When the credits in hand do
        // not cover the unsent round, the learner is the slow side: a round
        // played now would wait here for credits, then in the learner's
        // queue, and be trained on versions after the weights that played
        // it. So send first, wait for room, and play then (with the newest
        // weights, taken below): one actor's tasks are then about one version old
        // however slow the learner (the thirty-seventh session measured 1-4,
        // mean 3.2, when rounds were always played ahead).
        if trajectories.credits() <= unsent.len() {
            let waited_from = Instant::now();
            if send_all(
                &mut trajectories,
                std::mem::take(&mut unsent),
                ctx,
                &mut stop,
            )
            .await?
            {
                return Ok(());
            }
            tokio::select! {
                ready = trajectories.credit_ready() => ready?,
                _ = stop.wait_for(|s| *s) => return Ok(()),
            }
            sizer.sent_then_waited(waited_from.elapsed());
        }
        // Between rounds no task is in flight: the only place weights change.
        newest_weights(
            &mut client,
            &policy,
            &trajectories,
            &mut agent,
            &mut version,
        )
        .await?;
        // A slow learner gets no more tasks than the credits in hand
        // (`pacing`): with several actors on one queue, a full round would
        // wait here for the others' shares.
        let round_tasks = sizer.next(trajectories.credits(), unsent.len());
        // The next round plays on a blocking thread while this task streams
        // the previous round's tasks, so sending (and waiting for credits)
        // costs the round nothing.
        let cancel = ctx.cancel.clone();
        let round = tokio::task::spawn_blocking(move || {
            let started = Instant::now();
            let mut tasks = Vec::with_capacity(round_tasks);
            let played = sampler.run_round_until(
                &agent.model,
                version,
                round_tasks,
                |t| tasks.push(t),
                &cancel,
            );
            (sampler, agent, tasks, played, started.elapsed())
        });
        let sent = send_all(
            &mut trajectories,
            std::mem::take(&mut unsent),
            ctx,
            &mut stop,
        )
        .await;
        // Even after a failed send the round is awaited (≤ one round), so
        // the seed stream's position stays exact across reconnects.
        let (played_sampler, played_agent, tasks, played, took) = match round.await {
            Ok(played) => played,
            Err(e) => std::panic::resume_unwind(e.into_panic()),
        };
        sizer.played(took);
        sampler = played_sampler;
        agent = played_agent;
        if let Err(err) = played {
            // Weights that act badly: reconnect and fetch them again.
            return Err(incompatible(err.to_string()));
        }
        *ctx.seeds.lock().unwrap_or_else(PoisonError::into_inner) = sampler.seeds();
        if sent? {
            return Ok(());
        }
        unsent = tasks;
        if policy.is_closed() {
            return Err(ClientError::Closed {
                stream: "policy watch",
                status: None,
            });
        }
        if last_log.elapsed() >= Duration::from_secs(10) {
            let counts = trajectories.counts();
            tracing::info!(
                version,
                frames_sent = ctx.frames_sent.load(Ordering::Relaxed),
                accepted = counts.accepted,
                stale = counts.stale,
                rejected = counts.rejected,
                round_tasks,
                "acting"
            );
            last_log = Instant::now();
        }
    }
}

/// Swaps in the learner's newest weights when it announced a version other
/// than `version`, on the policy watch or in its latest ack (a credit can
/// arrive before the notice of the version published just before it).
async fn newest_weights(
    client: &mut client::LearnerClient,
    policy: &client::PolicyWatch,
    trajectories: &TrajectorySender,
    agent: &mut Agent,
    version: &mut u64,
) -> Result<(), ClientError> {
    let announced = policy.latest_version().max(trajectories.learner_version());
    if announced == *version {
        return Ok(());
    }
    let (got, blob) = client.fetch_weights(0).await?;
    agent
        .load_weights_blob(&blob)
        .map_err(|e| ClientError::Incompatible {
            why: format!("weights version {got} do not load: {e}"),
        })?;
    *version = got;
    Ok(())
}

/// Streams `tasks` in order, each after a credit; `Ok(true)` when a stop
/// signal came first (the rest are dropped).
async fn send_all(
    trajectories: &mut TrajectorySender,
    tasks: Vec<TaskTrajectory>,
    ctx: &Shared,
    stop: &mut watch::Receiver<bool>,
) -> Result<bool, ClientError> {
    for task in tasks {
        let frames = task.len() as u64;
        tokio::select! {
            sent = trajectories.send(task) => { sent?; }
            _ = stop.wait_for(|s| *s) => return Ok(true),
        }
        ctx.frames_sent.fetch_add(frames, Ordering::Relaxed);
    }
    Ok(false)
}

/// Runs the actor until `shutdown` resolves (the binary's: SIGINT or
/// SIGTERM; a test's: a channel) or a fatal error. The round in play is
/// cancelled within one step and its tasks are dropped; the runtime gives
/// it a second to leave libtorch.
pub fn run(args: Args, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()> {
    if args.num_envs == Some(0) {
        bail!("--num-envs must be at least 1");
    }
    let device = common::edge::parse_device(&args.device)?;
    tch::set_num_threads(args.threads);
    let actor_id = args.actor_id.clone().unwrap_or_else(default_actor_id);
    let slot = seed_slot(args.seed, &actor_id)?;
    let session = SessionConfig {
        learner_addr: args.learner_addr.clone(),
        auth_token: args.auth_token.clone(),
        tls_ca: args.tls_ca.clone(),
        actor_id: actor_id.clone(),
        max_message_bytes: common::wire::DEFAULT_MAX_MESSAGE_BYTES,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("actor-io")
        .build()
        .context("starting the tokio runtime")?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let ctx = Arc::new(Shared {
        num_envs: args.num_envs,
        device,
        seeds: Mutex::new(SeedStream::training(slot, SEED_SLOTS)),
        stop: stop_rx.clone(),
        frames_sent: AtomicU64::new(0),
        cancel: Arc::new(AtomicBool::new(false)),
    });
    tracing::info!(%actor_id, seed_slot = slot, learner = %args.learner_addr, "actor starting");
    let res = runtime.block_on(async {
        let cancel = ctx.cancel.clone();
        tokio::spawn(async move {
            shutdown.await;
            tracing::info!("stopping (the round in play is dropped)");
            cancel.store(true, Ordering::Relaxed);
            let _ = stop_tx.send(true);
        });
        let mut backoff = Backoff::standard(slot);
        let ctx_ref: &Shared = &ctx;
        let mut stop = stop_rx.clone();
        tokio::select! {
            res = run_with_reconnect(&session, &mut backoff, |s| play(s, ctx_ref)) => res,
            _ = stop.wait_for(|s| *s) => Ok(()),
        }
    });
    runtime.shutdown_timeout(Duration::from_secs(1));
    res.context("acting for the learner")?;
    tracing::info!(
        frames_sent = ctx.frames_sent.load(Ordering::Relaxed),
        "actor stopped"
    );
    Ok(())
}
