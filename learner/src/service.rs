//! The learner's gRPC service: handshakes, the trajectory stream with its
//! credit-based backpressure, the policy-version broadcast and chunked weight
//! downloads, plus `grpc.health.v1`. It is the only place where errors
//! become a `Status` ([`status`]).
//!
//! The service knows nothing about training. The trainer talks to it through
//! two channels ([`Channels`]): it publishes weights on a `watch` channel and
//! consumes validated trajectories from a bounded `mpsc` queue. Every
//! trajectory is decoded and validated here; a malformed one is answered
//! REJECTED in its Ack and counted, a well-formed one from a policy outside
//! the lag window is answered STALE and counted, and neither reaches the
//! trainer.
//!
//! Backpressure: each credit given to an actor is backed by a reserved slot
//! of the trainer's queue (a tokio `OwnedPermit`), so the queue's capacity
//! is the credit pool. When the trainer is slow, no slot frees up, no credit
//! is granted, and actors wait; nothing buffers without bound. A stream asks
//! for `initial_credits` slots, or for its fair share of the pool when more
//! streams are open than the pool gives that many each: with a pool of one
//! update's worth, a stream that holds credits and sends nothing must not
//! end up holding every slot while another actor waits.
//!
//! Auth: with a token configured, every `rl.v1.ActorLearner` RPC needs
//! `authorization: Bearer <token>`. `grpc.health.v1` stays unauthenticated on
//! purpose: Kubernetes gRPC probes cannot send metadata, and health reveals
//! only SERVING / NOT_SERVING.

use std::collections::HashMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use bytes::Bytes;
use common::model::ModelConfig;
use common::rollout::{PolicyVersion, TaskTrajectory};
use common::wire::{self, pb, RunInfo, TrajectoryShape, WeightsChunks, MAX_CHUNK_BYTES};
use pb::actor_learner_server::{ActorLearner, ActorLearnerServer};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Response, Status, Streaming};

use crate::auth::{AuthError, BearerAuth};
use crate::metrics::Metrics;

/// HTTP/2 PING interval on idle connections. Without it a learner never
/// notices an actor whose host vanished (no FIN, no RST), and its stream and
/// queue slots stay reserved forever. With the timeout below, a peer cut off
/// without a word is noticed within 20 s (measured by
/// `tests/drills/netns-partition.sh`); 10 s is well below typical NAT idle
/// timeouts, and tonic servers (ours) do not enforce gRPC-core's ping policy.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// A PING not answered within this closes the connection.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);
/// TCP-level keepalive, a second line of defence under HTTP/2 PINGs.
pub const TCP_KEEPALIVE: Duration = Duration::from_secs(60);
/// A TLS handshake not finished by then is dropped (slowloris guard).
pub const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// After the shutdown signal, connections get this long to close before
/// `serve` returns anyway.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);
/// Credits a stream holds (each backed by a queue slot once available):
/// 16 lets an actor stream a round of tasks with 16 in flight instead of
/// waiting a round trip per task (with 2, sending 64 tasks took longer
/// than playing them), while a default queue still serves several actors.
pub const DEFAULT_INITIAL_CREDITS: u32 = 16;
/// Longest accepted `actor_id`, in bytes.
pub const MAX_ACTOR_ID_BYTES: usize = 128;
/// A handshake never followed by a trajectory stream stops counting as a
/// connected actor after this long.
const HANDSHAKE_GRACE: Duration = Duration::from_secs(60);
/// Acks buffered per stream before the stream stops reading (an actor that
/// does not read its acks stalls only itself).
const ACK_BUFFER: usize = 8;
/// Policy notices buffered per watcher; only the newest matters.
const NOTICE_BUFFER: usize = 2;
/// Label of trajectories of another env than the run's.
const REASON_UNKNOWN_ENV: &str = "unknown_env";
/// Label of trajectories with another episode count than the run's.
const REASON_EPISODES: &str = "episodes";

/// Everything the service needs to know about the run, set once at start.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    /// Identifies the training run (sent in the handshake).
    pub run_id: String,
    /// The model actors must build (sent as JSON in the handshake).
    pub model_config: ModelConfig,
    /// The only env id accepted in trajectories.
    pub env_id: String,
    /// Episodes per task; trajectories must have exactly this many.
    pub episodes_per_task: u32,
    /// Floats of latent noise per step.
    pub latent_dim: u32,
    /// H+ = episodes × max_steps: the most steps a task may have.
    pub horizon: u32,
    /// A trajectory acted with version `v` is STALE unless
    /// `current - max_policy_lag <= v <= current` when it arrives.
    pub max_policy_lag: u64,
    /// Tasks per round the handshake tells actors to play when they were
    /// not given `--num-envs` (the config's `sampler.num_envs`).
    pub actor_num_envs: u32,
    /// Bearer token every ActorLearner RPC must carry; `None` turns auth off.
    pub auth_token: Option<String>,
    /// Limit on one gRPC message in either direction (decoding and
    /// encoding), e.g. [`wire::DEFAULT_MAX_MESSAGE_BYTES`]; weight chunks are
    /// 1 MiB, so it only has to exceed the largest trajectory.
    pub max_message_bytes: usize,
    /// Credits a fresh trajectory stream asks slots for, e.g.
    /// [`DEFAULT_INITIAL_CREDITS`].
    pub initial_credits: u32,
    /// Actors (ids) registered at once; a handshake from one more is refused
    /// with RESOURCE_EXHAUSTED (the actor backs off and tries again), e.g.
    /// [`DEFAULT_MAX_ACTORS`].
    pub max_actors: usize,
    /// TCP connections open at once; past it new ones are closed at once,
    /// e.g. [`DEFAULT_MAX_CONNECTIONS`]. Connections that send nothing for
    /// [`FIRST_BYTE_TIMEOUT`] after they open are closed too.
    pub max_connections: usize,
}

/// Default of [`ServiceConfig::max_actors`].
pub const DEFAULT_MAX_ACTORS: usize = 256;
/// Default of [`ServiceConfig::max_connections`]: room for every actor's
/// connection several times over, far below the descriptor limits of hosts
/// and containers (here 20,000).
pub const DEFAULT_MAX_CONNECTIONS: usize = 2048;
/// A connection that has sent no byte by then is closed (idle or slowloris
/// connections cannot hold descriptors and tasks for long).
pub const FIRST_BYTE_TIMEOUT: Duration = Duration::from_secs(10);

impl ServiceConfig {
    fn validate(&self) -> Result<(), ServeError> {
        let fail = |why: String| Err(ServeError::Config(why));
        if self.env_id.is_empty() {
            return fail("env_id is empty".into());
        }
        if self.episodes_per_task == 0 || self.horizon == 0 {
            return fail(format!(
                "episodes_per_task ({}) and horizon ({}) must be positive",
                self.episodes_per_task, self.horizon
            ));
        }
        if self.max_actors == 0 || self.max_connections == 0 {
            return fail(format!(
                "max_actors ({}) and max_connections ({}) must be at least 1",
                self.max_actors, self.max_connections
            ));
        }
        if self.actor_num_envs > wire::MAX_SUGGESTED_NUM_ENVS {
            return fail(format!(
                "actor_num_envs = {} is above the {} envs an actor accepts from a handshake",
                self.actor_num_envs,
                wire::MAX_SUGGESTED_NUM_ENVS
            ));
        }
        if self.initial_credits == 0 {
            return fail("initial_credits must be at least 1".into());
        }
        // A weight chunk plus its framing must fit in one message.
        if self.max_message_bytes < MAX_CHUNK_BYTES + 1024 {
            return fail(format!(
                "max_message_bytes = {} is below one weight chunk ({MAX_CHUNK_BYTES} bytes + framing)",
                self.max_message_bytes
            ));
        }
        if matches!(&self.auth_token, Some(t) if t.trim().is_empty() || t.trim() != t) {
            return fail("auth_token is empty or has surrounding whitespace".into());
        }
        Ok(())
    }
}

/// One published set of weights. Cheap to clone and share: the blob is a
/// reference-counted `Bytes`, and its checksum is computed once here rather
/// than per download.
#[derive(Clone, Debug)]
pub struct PolicySnapshot {
    version: PolicyVersion,
    weights: Bytes,
    checksum: u32,
}

impl PolicySnapshot {
    /// The weights `blob` (opaque bytes, e.g. a safetensors export) at
    /// `version`.
    pub fn new(version: PolicyVersion, blob: impl Into<Bytes>) -> PolicySnapshot {
        let weights = blob.into();
        let checksum = wire::weights::checksum(&weights);
        PolicySnapshot {
            version,
            weights,
            checksum,
        }
    }

    /// The policy version.
    pub fn version(&self) -> PolicyVersion {
        self.version
    }

    /// The weight blob.
    pub fn weights(&self) -> &Bytes {
        &self.weights
    }
}

/// A validated trajectory on its way to the trainer.
#[derive(Clone, Debug, PartialEq)]
pub struct Submitted {
    /// The actor that sent it.
    pub actor_id: String,
    /// That actor's incarnation.
    pub incarnation: u64,
    /// The message's sequence number in that incarnation's stream.
    pub sequence: u64,
    /// The task; it passed `validate(latent_dim, horizon)`, has the run's
    /// env id and episode count, and a version within the lag window.
    pub trajectory: TaskTrajectory,
}

/// The service's two links to the trainer.
#[derive(Debug)]
pub struct Channels {
    /// Newest weights, published by the trainer (`watch::Sender::send`).
    /// When the trainer drops the sender, the version stays at its last
    /// value and watchers' streams end.
    pub policy: watch::Receiver<Arc<PolicySnapshot>>,
    /// Validated trajectories for the trainer. Its capacity is the credit
    /// pool shared by all actors; when the trainer drops the receiver,
    /// trajectory streams end with UNAVAILABLE.
    pub trajectories: mpsc::Sender<Submitted>,
}

/// The learner's TLS certificate chain and private key, PEM-encoded.
#[derive(Clone)]
pub struct TlsIdentity {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key.
        f.debug_struct("TlsIdentity").finish_non_exhaustive()
    }
}

impl TlsIdentity {
    /// From PEM bytes already in memory.
    pub fn from_pem(cert_pem: impl Into<Vec<u8>>, key_pem: impl Into<Vec<u8>>) -> TlsIdentity {
        TlsIdentity {
            cert_pem: cert_pem.into(),
            key_pem: key_pem.into(),
        }
    }

    /// Reads `--tls-cert` and `--tls-key` files.
    pub fn from_files(cert: &Path, key: &Path) -> Result<TlsIdentity, ServeError> {
        let read = |path: &Path| {
            std::fs::read(path).map_err(|source| ServeError::ReadTls {
                path: path.to_owned(),
                source,
            })
        };
        Ok(TlsIdentity::from_pem(read(cert)?, read(key)?))
    }
}

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The configuration is unusable.
    #[error("invalid service config: {0}")]
    Config(String),
    /// A TLS file cannot be read.
    #[error("cannot read TLS file {path}")]
    ReadTls {
        /// The file.
        path: PathBuf,
        /// The IO error.
        #[source]
        source: std::io::Error,
    },
    /// tonic failed (TLS setup or the accept loop).
    #[error("gRPC transport error")]
    Transport(#[from] tonic::transport::Error),
    /// The reflection service could not be built from the descriptors.
    #[error("gRPC reflection: {0}")]
    Reflection(String),
}

/// Serves the ActorLearner service, `grpc.health.v1` (open) and server
/// reflection (`grpc.reflection.v1`, behind the same token as the service)
/// on `listener` until `shutdown` completes.
///
/// On shutdown: health turns NOT_SERVING, open trajectory and watch streams
/// end with OK (actors reconnect with backoff), and connections get
/// [`SHUTDOWN_GRACE`] to close before this returns anyway. Bind the listener
/// to `127.0.0.1:0` in tests.
pub async fn serve(
    listener: TcpListener,
    cfg: ServiceConfig,
    channels: Channels,
    metrics: Arc<Metrics>,
    tls: Option<TlsIdentity>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    cfg.validate()?;
    let max_message_bytes = cfg.max_message_bytes;
    let max_connections = cfg.max_connections;
    let metrics_for_conn = metrics.clone();
    let auth = AuthInterceptor(BearerAuth::new(cfg.auth_token.as_deref()));
    let (stop_tx, stop_rx) = watch::channel(false);
    let service = LearnerService {
        shared: Arc::new(Shared::new(cfg, channels, metrics, stop_rx)),
    };
    let grpc = ActorLearnerServer::new(service)
        .max_decoding_message_size(max_message_bytes)
        .max_encoding_message_size(max_message_bytes);
    let grpc = InterceptedService::new(grpc, auth.clone());
    // Reflection describes the service, so it answers under the same token.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServeError::Reflection(e.to_string()))?;
    let reflection = InterceptedService::new(reflection, auth);
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<ActorLearnerServer<LearnerService>>()
        .await;

    let mut builder = Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        // Multi-MB weight downloads across nodes would crawl with the
        // default 64 KiB windows; BDP-based windows grow as needed.
        .http2_adaptive_window(Some(true));
    if let Some(tls) = tls {
        let identity = Identity::from_pem(tls.cert_pem, tls.key_pem);
        builder = builder.tls_config(
            ServerTlsConfig::new()
                .identity(identity)
                .timeout(TLS_HANDSHAKE_TIMEOUT),
        )?;
    }
    let (fired_tx, fired_rx) = oneshot::channel::<()>();
    let signal = async move {
        shutdown.await;
        tracing::info!("learner service shutting down");
        health
            .set_not_serving::<ActorLearnerServer<LearnerService>>()
            .await;
        // "" is the whole server, which probes without a service name ask.
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        // Ends every open stream, which lets tonic's graceful shutdown
        // finish instead of waiting on long-lived RPCs.
        let _ = stop_tx.send(true);
        let _ = fired_tx.send(());
    };
    let server = builder
        .add_service(health_service)
        .add_service(grpc)
        .add_service(reflection)
        .serve_with_incoming_shutdown(
            conn::limited(
                listener,
                max_connections,
                FIRST_BYTE_TIMEOUT,
                TCP_KEEPALIVE,
                metrics_for_conn,
            ),
            signal,
        );
    let grace = async {
        match fired_rx.await {
            Ok(()) => tokio::time::sleep(SHUTDOWN_GRACE).await,
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        res = server => res.map_err(ServeError::from),
        () = grace => {
            tracing::warn!(grace = ?SHUTDOWN_GRACE, "connections still open after the shutdown grace period; returning anyway");
            Ok(())
        }
    }
}

/// Every way an RPC fails. Turned into a `Status` only by [`status`].
#[derive(Debug, thiserror::Error)]
enum ServiceError {
    #[error("protocol version mismatch: the actor speaks version {actor}, the learner speaks version {learner}")]
    ProtocolMismatch { actor: u32, learner: u32 },
    #[error(transparent)]
    Auth(#[from] AuthError),
    #[error("actor_id must be 1..={MAX_ACTOR_ID_BYTES} bytes, got {0}")]
    BadActorId(usize),
    #[error("actor {actor_id:?} incarnation {incarnation} has not handshaken; handshake first")]
    NotRegistered { actor_id: String, incarnation: u64 },
    #[error("actor {actor_id:?} incarnation {incarnation} was superseded by a newer handshake")]
    Superseded { actor_id: String, incarnation: u64 },
    #[error("a trajectory stream carries one actor incarnation; got {got} after {bound}")]
    MixedIdentity { bound: String, got: String },
    #[error("trajectory sent without a credit")]
    NoCredit,
    #[error("the learner serves at most {max} actors (--max-actors) and has {max} connected; try again later")]
    TooManyActors { max: usize },
    #[error("policy version {asked} is not held; the newest is {latest}")]
    WeightsGone { asked: u64, latest: u64 },
    #[error("the trainer stopped taking trajectories")]
    TrainerGone,
    /// The inbound stream failed (decoding, size limit, reset); tonic
    /// already built the Status.
    #[error("{}", .0.message())]
    Inbound(Status),
}

/// The one function that builds a `Status` from a service error.
fn status(err: ServiceError) -> Status {
    use tonic::Code;
    let code = match &err {
        ServiceError::ProtocolMismatch { .. } => Code::FailedPrecondition,
        ServiceError::Auth(_) => Code::Unauthenticated,
        ServiceError::BadActorId(_) | ServiceError::MixedIdentity { .. } => Code::InvalidArgument,
        ServiceError::NotRegistered { .. } | ServiceError::Superseded { .. } => {
            Code::FailedPrecondition
        }
        ServiceError::NoCredit | ServiceError::TooManyActors { .. } => Code::ResourceExhausted,
        ServiceError::WeightsGone { .. } => Code::NotFound,
        ServiceError::TrainerGone => Code::Unavailable,
        // Passed through below with tonic's own code.
        ServiceError::Inbound(_) => Code::Unknown,
    };
    match err {
        ServiceError::Inbound(inbound) => inbound,
        err => Status::new(code, err.to_string()),
    }
}

/// Checks the bearer token on every ActorLearner RPC.
#[derive(Clone, Debug)]
struct AuthInterceptor(BearerAuth);

impl tonic::service::Interceptor for AuthInterceptor {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        match self.0.check(req.metadata()) {
            Ok(()) => Ok(req),
            Err(err) => Err(status(err.into())),
        }
    }
}

/// One actor incarnation known to the learner.
#[derive(Debug)]
struct ActorEntry {
    incarnation: u64,
    /// Open trajectory streams of this incarnation (normally 0 or 1).
    streams: usize,
    handshaken_at: Instant,
}

/// Which actors are connected: an entry per actor id, created by a
/// handshake, replaced by a handshake with a new incarnation, and removed
/// when its last trajectory stream ends. Its size is `bimrl_actors_connected`.
#[derive(Debug)]
struct ActorRegistry {
    actors: Mutex<HashMap<String, ActorEntry>>,
    metrics: Arc<Metrics>,
}

impl ActorRegistry {
    fn lock(&self) -> MutexGuard<'_, HashMap<String, ActorEntry>> {
        // Entries are plain data updated in one statement each; a panic
        // elsewhere cannot leave one half-written.
        self.actors.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn publish(&self, actors: &HashMap<String, ActorEntry>) {
        self.metrics.set_actors_connected(actors.len() as u64);
    }

    /// Registers (or refreshes) `actor_id`'s `incarnation`; a new id past
    /// `max_actors` registered ones is refused.
    fn handshake(
        &self,
        actor_id: &str,
        incarnation: u64,
        max_actors: usize,
    ) -> Result<(), ServiceError> {
        let mut actors = self.lock();
        // Handshakes that never opened a stream (the actor died in between)
        // would otherwise count as connected forever.
        actors.retain(|_, e| e.streams > 0 || e.handshaken_at.elapsed() < HANDSHAKE_GRACE);
        if !actors.contains_key(actor_id) && actors.len() >= max_actors {
            self.metrics.inc_actors_refused();
            return Err(ServiceError::TooManyActors { max: max_actors });
        }
        match actors.get_mut(actor_id) {
            Some(entry) if entry.incarnation == incarnation => {
                entry.handshaken_at = Instant::now();
            }
            previous => {
                if let Some(old) = previous {
                    tracing::info!(
                        actor_id,
                        old = old.incarnation,
                        new = incarnation,
                        "actor restarted; its old incarnation is superseded"
                    );
                }
                actors.insert(
                    actor_id.to_owned(),
                    ActorEntry {
                        incarnation,
                        streams: 0,
                        handshaken_at: Instant::now(),
                    },
                );
            }
        }
        self.publish(&actors);
        Ok(())
    }

    /// Registers a stream of `(actor_id, incarnation)`; it must be the
    /// actor's current incarnation.
    fn bind(self: &Arc<Self>, actor_id: &str, incarnation: u64) -> Result<Binding, ServiceError> {
        let mut actors = self.lock();
        match actors.get_mut(actor_id) {
            Some(entry) if entry.incarnation == incarnation => {
                entry.streams += 1;
                Ok(Binding {
                    registry: self.clone(),
                    actor_id: actor_id.to_owned(),
                    incarnation,
                })
            }
            Some(_) => Err(ServiceError::Superseded {
                actor_id: actor_id.to_owned(),
                incarnation,
            }),
            None => Err(ServiceError::NotRegistered {
                actor_id: actor_id.to_owned(),
                incarnation,
            }),
        }
    }

    fn is_current(&self, actor_id: &str, incarnation: u64) -> bool {
        self.lock()
            .get(actor_id)
            .is_some_and(|e| e.incarnation == incarnation)
    }

    fn unbind(&self, actor_id: &str, incarnation: u64) {
        let mut actors = self.lock();
        if let Some(entry) = actors.get_mut(actor_id) {
            // A superseded incarnation's stream ending says nothing about
            // the new one.
            if entry.incarnation == incarnation {
                entry.streams = entry.streams.saturating_sub(1);
                if entry.streams == 0 {
                    actors.remove(actor_id);
                }
            }
        }
        self.publish(&actors);
    }
}

/// A trajectory stream's registration; dropping it (the stream ended, for
/// whatever reason) unregisters the stream.
#[derive(Debug)]
struct Binding {
    registry: Arc<ActorRegistry>,
    actor_id: String,
    incarnation: u64,
}

impl Drop for Binding {
    fn drop(&mut self) {
        self.registry.unbind(&self.actor_id, self.incarnation);
    }
}

/// State shared by every RPC.
#[derive(Debug)]
struct Shared {
    cfg: ServiceConfig,
    /// The reply minus `policy_version`, built once (the model config's
    /// JSON does not change during a run).
    reply_template: pb::HandshakeReply,
    shape: TrajectoryShape,
    policy: watch::Receiver<Arc<PolicySnapshot>>,
    trajectories: mpsc::Sender<Submitted>,
    metrics: Arc<Metrics>,
    registry: Arc<ActorRegistry>,
    /// Flips to `true` (or its sender drops) when the server shuts down.
    stop: watch::Receiver<bool>,
    /// Trajectory streams open now (each an [`OpenStream`]).
    open_streams: AtomicUsize,
}

/// What the service makes of one trajectory message.
#[derive(Debug)]
enum Verdict {
    /// Boxed: a trajectory's buffers header is large next to the others.
    Accepted(Box<TaskTrajectory>),
    Rejected {
        label: &'static str,
        reason: String,
    },
    Stale {
        reason: String,
    },
}

impl Shared {
    fn new(
        cfg: ServiceConfig,
        channels: Channels,
        metrics: Arc<Metrics>,
        stop: watch::Receiver<bool>,
    ) -> Shared {
        let run = RunInfo {
            run_id: cfg.run_id.clone(),
            protocol_version: wire::PROTOCOL_VERSION,
            model_config: cfg.model_config.clone(),
            env_id: cfg.env_id.clone(),
            episodes_per_task: cfg.episodes_per_task,
            latent_dim: cfg.latent_dim,
            horizon: cfg.horizon,
            policy_version: 0,
            max_policy_lag: cfg.max_policy_lag,
            num_envs: cfg.actor_num_envs,
        };
        let registry = Arc::new(ActorRegistry {
            actors: Mutex::new(HashMap::new()),
            metrics: metrics.clone(),
        });
        Shared {
            reply_template: pb::HandshakeReply::from(&run),
            shape: run.trajectory_shape(),
            cfg,
            policy: channels.policy,
            trajectories: channels.trajectories,
            metrics,
            registry,
            stop,
            open_streams: AtomicUsize::new(0),
        }
    }

    /// Slots one stream may hold as credits now: `initial_credits`, at most
    /// an equal share of the queue among the open streams (at least 1).
    fn credit_target(&self) -> usize {
        let streams = self.open_streams.load(Ordering::Relaxed).max(1);
        let share = (self.trajectories.max_capacity() / streams).max(1);
        (self.cfg.initial_credits as usize).min(share)
    }

    fn current_version(&self) -> PolicyVersion {
        self.policy.borrow().version()
    }

    fn judge(&self, msg: Option<pb::Trajectory>, current: PolicyVersion) -> Verdict {
        let Some(msg) = msg else {
            return Verdict::Rejected {
                label: "missing_field",
                reason: "missing field trajectory".into(),
            };
        };
        if msg.env_id != self.cfg.env_id {
            return Verdict::Rejected {
                label: REASON_UNKNOWN_ENV,
                reason: format!(
                    "env {:?} is not this run's env {:?}",
                    msg.env_id, self.cfg.env_id
                ),
            };
        }
        if msg.episodes != self.cfg.episodes_per_task {
            return Verdict::Rejected {
                label: REASON_EPISODES,
                reason: format!(
                    "task of {} episodes; this run's tasks have {}",
                    msg.episodes, self.cfg.episodes_per_task
                ),
            };
        }
        let traj = match TaskTrajectory::try_from((msg, self.shape)) {
            Ok(traj) => traj,
            Err(err) => {
                return Verdict::Rejected {
                    label: err.reason(),
                    reason: err.to_string(),
                }
            }
        };
        let version = traj.policy_version;
        let oldest = oldest_accepted(current, self.cfg.max_policy_lag);
        if version > current || version < oldest {
            return Verdict::Stale {
                reason: format!(
                    "acted with policy version {version}; the learner accepts {oldest}..={current}"
                ),
            };
        }
        Verdict::Accepted(Box::new(traj))
    }
}

/// The oldest policy version the lag window accepts while the learner is at
/// `current`: where a task arrives (the service) and where it is taken off
/// the queue to train (the trainer), one rule.
pub fn oldest_accepted(current: u64, max_policy_lag: u64) -> u64 {
    current.saturating_sub(max_policy_lag)
}

fn ack(sequence: u64, outcome: pb::Outcome, reason: String, version: u64, credits: u32) -> pb::Ack {
    pb::Ack {
        sequence,
        outcome: outcome as i32,
        reason,
        policy_version: version,
        credits,
    }
}

/// Resolves once the server is stopping (or its stop sender is gone).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|&stop| stop).await;
}

type PendingPermit = Pin<
    Box<
        dyn Future<Output = Result<mpsc::OwnedPermit<Submitted>, mpsc::error::SendError<()>>>
            + Send,
    >,
>;

/// The reservation in flight, or never when there is none.
async fn next_permit(
    pending: &mut Option<PendingPermit>,
) -> Result<mpsc::OwnedPermit<Submitted>, mpsc::error::SendError<()>> {
    match pending {
        Some(reservation) => reservation.await,
        None => std::future::pending().await,
    }
}

/// One trajectory stream: its registration and the queue slots backing the
/// credits it granted.
struct TrajectoryStream {
    shared: Arc<Shared>,
    binding: Option<Binding>,
    /// One reserved queue slot per credit the actor holds.
    slots: Vec<mpsc::OwnedPermit<Submitted>>,
    /// Counts the stream in `Shared::open_streams` while it lives.
    _open: OpenStream,
}

/// One open trajectory stream in `Shared::open_streams`, from creation to
/// drop.
struct OpenStream(Arc<Shared>);

impl OpenStream {
    fn new(shared: Arc<Shared>) -> OpenStream {
        shared.open_streams.fetch_add(1, Ordering::Relaxed);
        OpenStream(shared)
    }
}

impl Drop for OpenStream {
    fn drop(&mut self) {
        self.0.open_streams.fetch_sub(1, Ordering::Relaxed);
    }
}

impl TrajectoryStream {
    /// Answers one message, or says why the stream must end.
    fn handle(&mut self, msg: pb::TrajectoryMessage) -> Result<pb::Ack, ServiceError> {
        let identity = || format!("{:?}/{}", msg.actor_id, msg.incarnation);
        match &self.binding {
            None => {
                self.binding = Some(self.shared.registry.bind(&msg.actor_id, msg.incarnation)?);
            }
            Some(b) if b.actor_id != msg.actor_id || b.incarnation != msg.incarnation => {
                return Err(ServiceError::MixedIdentity {
                    bound: format!("{:?}/{}", b.actor_id, b.incarnation),
                    got: identity(),
                });
            }
            Some(b) => {
                if !self.shared.registry.is_current(&b.actor_id, b.incarnation) {
                    return Err(ServiceError::Superseded {
                        actor_id: b.actor_id.clone(),
                        incarnation: b.incarnation,
                    });
                }
            }
        }
        let slot = self.slots.pop().ok_or(ServiceError::NoCredit)?;
        let metrics = &self.shared.metrics;
        metrics.inc_received();
        let current = self.shared.current_version();
        let sequence = msg.sequence;
        match self.shared.judge(msg.trajectory, current) {
            Verdict::Accepted(trajectory) => {
                // The slot was reserved when the credit was granted, so this
                // cannot block or fail for want of room.
                slot.send(Submitted {
                    actor_id: msg.actor_id,
                    incarnation: msg.incarnation,
                    sequence,
                    trajectory: *trajectory,
                });
                metrics.inc_accepted();
                Ok(ack(
                    sequence,
                    pb::Outcome::Accepted,
                    String::new(),
                    current,
                    0,
                ))
            }
            Verdict::Rejected { label, reason } => {
                tracing::warn!(actor_id = %msg.actor_id, sequence, reason = %reason, "trajectory rejected");
                metrics.inc_rejected(label);
                // The slot still backs a credit: hand that credit back.
                self.slots.push(slot);
                Ok(ack(sequence, pb::Outcome::Rejected, reason, current, 1))
            }
            Verdict::Stale { reason } => {
                tracing::debug!(actor_id = %msg.actor_id, sequence, reason = %reason, "stale trajectory");
                metrics.inc_stale();
                self.slots.push(slot);
                Ok(ack(sequence, pb::Outcome::Stale, reason, current, 1))
            }
        }
    }

    /// Runs until the actor closes the stream, the server stops or an
    /// error ends it; dropping `self` then frees the reserved slots and
    /// unregisters the stream.
    async fn run(
        mut self,
        mut inbound: Streaming<pb::TrajectoryMessage>,
        acks: mpsc::Sender<Result<pb::Ack, Status>>,
    ) {
        let mut stop = self.shared.stop.clone();
        let mut pending: Option<PendingPermit> = None;
        let end = loop {
            if pending.is_none() && self.slots.len() < self.shared.credit_target() {
                pending = Some(Box::pin(self.shared.trajectories.clone().reserve_owned()));
            }
            tokio::select! {
                biased;
                () = stopped(&mut stop) => break None,
                // The actor went away (its response stream was dropped).
                () = acks.closed() => break None,
                permit = next_permit(&mut pending) => {
                    pending = None;
                    let Ok(permit) = permit else {
                        break Some(ServiceError::TrainerGone);
                    };
                    self.slots.push(permit);
                    let version = self.shared.current_version();
                    let grant = ack(0, pb::Outcome::Unspecified, String::new(), version, 1);
                    if acks.send(Ok(grant)).await.is_err() {
                        break None;
                    }
                }
                msg = inbound.message() => match msg {
                    Ok(Some(msg)) => match self.handle(msg) {
                        Ok(ack) => {
                            if acks.send(Ok(ack)).await.is_err() {
                                break None;
                            }
                        }
                        Err(err) => break Some(err),
                    },
                    Ok(None) => break None,
                    Err(inbound_status) => break Some(ServiceError::Inbound(inbound_status)),
                },
            }
        };
        if let Some(err) = end {
            let actor = self.binding.as_ref().map(|b| b.actor_id.clone());
            match &err {
                // An actor hanging up mid-stream is routine.
                ServiceError::Inbound(s) if s.code() == tonic::Code::Cancelled => {
                    tracing::debug!(actor_id = ?actor, error = %err, "trajectory stream cancelled");
                }
                _ => {
                    tracing::warn!(actor_id = ?actor, error = %err, "trajectory stream ended with an error");
                }
            }
            let _ = acks.send(Err(status(err))).await;
        }
    }
}

/// The ActorLearner implementation.
#[derive(Debug)]
struct LearnerService {
    shared: Arc<Shared>,
}

#[tonic::async_trait]
impl ActorLearner for LearnerService {
    async fn handshake(
        &self,
        request: Request<pb::HandshakeRequest>,
    ) -> Result<Response<pb::HandshakeReply>, Status> {
        let req = request.into_inner();
        if req.protocol_version != wire::PROTOCOL_VERSION {
            return Err(status(ServiceError::ProtocolMismatch {
                actor: req.protocol_version,
                learner: wire::PROTOCOL_VERSION,
            }));
        }
        if req.actor_id.is_empty() || req.actor_id.len() > MAX_ACTOR_ID_BYTES {
            return Err(status(ServiceError::BadActorId(req.actor_id.len())));
        }
        if let Err(err) = self.shared.registry.handshake(
            &req.actor_id,
            req.incarnation,
            self.shared.cfg.max_actors,
        ) {
            tracing::warn!(actor_id = %req.actor_id, error = %err, "actor refused");
            return Err(status(err));
        }
        self.shared.metrics.inc_handshakes();
        tracing::info!(actor_id = %req.actor_id, incarnation = req.incarnation, "actor handshake");
        let mut reply = self.shared.reply_template.clone();
        reply.policy_version = self.shared.current_version();
        Ok(Response::new(reply))
    }

    type StreamTrajectoriesStream = ReceiverStream<Result<pb::Ack, Status>>;

    async fn stream_trajectories(
        &self,
        request: Request<Streaming<pb::TrajectoryMessage>>,
    ) -> Result<Response<Self::StreamTrajectoriesStream>, Status> {
        let (acks, acks_rx) = mpsc::channel(ACK_BUFFER);
        let stream = TrajectoryStream {
            shared: self.shared.clone(),
            binding: None,
            slots: Vec::new(),
            _open: OpenStream::new(self.shared.clone()),
        };
        // A task of its own, so that credits are granted and a vanished
        // actor is noticed even while nothing arrives.
        tokio::spawn(stream.run(request.into_inner(), acks));
        Ok(Response::new(ReceiverStream::new(acks_rx)))
    }

    type WatchPolicyStream = ReceiverStream<Result<pb::PolicyNotice, Status>>;

    async fn watch_policy(
        &self,
        _request: Request<pb::WatchRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        let (notices, notices_rx) = mpsc::channel(NOTICE_BUFFER);
        let mut policy = self.shared.policy.clone();
        let mut stop = self.shared.stop.clone();
        tokio::spawn(async move {
            let mut last_sent = None;
            loop {
                let version = policy.borrow_and_update().version();
                if last_sent != Some(version) {
                    let notice = pb::PolicyNotice { version };
                    if notices.send(Ok(notice)).await.is_err() {
                        return;
                    }
                    last_sent = Some(version);
                }
                tokio::select! {
                    changed = policy.changed() => if changed.is_err() { return },
                    () = stopped(&mut stop) => return,
                    () = notices.closed() => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(notices_rx)))
    }

    type GetWeightsStream = tokio_stream::Iter<
        std::iter::Map<WeightsChunks, fn(pb::WeightsChunk) -> Result<pb::WeightsChunk, Status>>,
    >;

    async fn get_weights(
        &self,
        request: Request<pb::WeightsRequest>,
    ) -> Result<Response<Self::GetWeightsStream>, Status> {
        let asked = request.into_inner().version;
        // One snapshot for the whole download: a version published midway
        // cannot mix into these frames.
        let snapshot = self.shared.policy.borrow().clone();
        if asked != 0 && asked != snapshot.version() {
            return Err(status(ServiceError::WeightsGone {
                asked,
                latest: snapshot.version(),
            }));
        }
        self.shared.metrics.inc_weight_fetches();
        let chunks = WeightsChunks::new(
            snapshot.version(),
            snapshot.weights().clone(),
            snapshot.checksum,
            MAX_CHUNK_BYTES,
        );
        let ok: fn(pb::WeightsChunk) -> Result<pb::WeightsChunk, Status> = Ok;
        Ok(Response::new(tokio_stream::iter(chunks.map(ok))))
    }
}

mod conn;
#[cfg(test)]
mod tests;
