//! The actor's side of the wire: a gRPC client of the learner with typed
//! calls (handshake, credit-respecting trajectory sender, policy-version
//! watch, verified weight download) and, in [`reconnect`], sessions that
//! survive learner restarts.
//!
//! It knows nothing about acting: the sampler hands it finished tasks and
//! asks it for weights at task boundaries. Every value read from the network
//! goes through `common::wire`'s checked conversions.

pub mod reconnect;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use common::rollout::{PolicyVersion, TaskTrajectory};
use common::wire::{self, pb, RunInfo, WeightsAssembler, WeightsError, WireError, MAX_CHUNK_BYTES};
use pb::actor_learner_client::ActorLearnerClient;
use prost::Message as _;
use tokio::sync::{mpsc, watch, Semaphore};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Status, Streaming};

pub use reconnect::{new_incarnation, run_with_reconnect, Backoff, Session, SessionConfig};

/// HTTP/2 PING interval, also while no RPC is open: a learner that vanished
/// without closing its sockets (node lost, partition) is noticed within
/// interval + timeout (20 s) instead of never, and the actor reconnects.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// A PING not answered within this drops the connection.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);
/// Dialling gives up after this (the reconnect loop then backs off).
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// Largest weight blob accepted (a hostile size never makes the actor
/// allocate more): 1 GiB is ~250× the largest BIMRL preset.
pub const MAX_WEIGHTS_BYTES: usize = 1 << 30;
/// Credits an actor may hold at once, whatever the learner grants: a bound
/// that keeps a buggy learner from overflowing the credit counter.
const MAX_CREDITS: usize = 1024;
/// Outcomes kept for the caller; older unread ones are dropped (their
/// counts still add up in [`TrajectorySender::counts`]).
const OUTCOME_BUFFER: usize = 64;
/// Trajectory messages queued between `send` and the HTTP/2 stream.
const OUTBOUND_BUFFER: usize = 4;

/// Why a learner call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The learner address does not parse as a URI.
    #[error("invalid learner address {addr:?}")]
    Address {
        /// The address given.
        addr: String,
        /// What tonic said.
        #[source]
        source: tonic::transport::Error,
    },
    /// The TLS CA file cannot be read.
    #[error("cannot read TLS CA file {path}")]
    ReadCa {
        /// The file.
        path: PathBuf,
        /// The IO error.
        #[source]
        source: std::io::Error,
    },
    /// An `https://` address without a CA to verify the learner against.
    #[error("{addr} uses https but no TLS CA (--tls-ca) was given")]
    MissingCa {
        /// The address given.
        addr: String,
    },
    /// The auth token cannot travel as gRPC metadata (non-ASCII).
    #[error("the auth token must be visible ASCII")]
    Token,
    /// Dialling or the TLS handshake failed.
    #[error("cannot connect to the learner at {addr}")]
    Connect {
        /// The address dialled.
        addr: String,
        /// What tonic said.
        #[source]
        source: tonic::transport::Error,
    },
    /// The learner answered an RPC with an error.
    #[error("learner refused {rpc}: {}: {}", .status.code(), .status.message())]
    Rpc {
        /// The RPC name.
        rpc: &'static str,
        /// The learner's status (boxed: a `Status` is large).
        status: Box<Status>,
    },
    /// The handshake reply is malformed.
    #[error("malformed handshake reply")]
    Handshake(#[source] WireError),
    /// The weight frames do not make up a valid blob.
    #[error("weight download failed")]
    Weights(#[source] WeightsError),
    /// The learner sent other weights than asked for.
    #[error("asked for weights version {asked}, got {got}")]
    WrongVersion {
        /// Version asked.
        asked: u64,
        /// Version received.
        got: u64,
    },
    /// The learner's run cannot be played by this build (unknown env id,
    /// weights that do not load into the announced model). Retried: a
    /// restarted learner may announce another run.
    #[error("cannot act for this learner: {why}")]
    Incompatible {
        /// What does not fit.
        why: String,
    },
    /// A trajectory too large for one message; it was not sent and used no
    /// credit (a sampler bug or a too-small `max_message_bytes`).
    #[error("trajectory of {bytes} bytes exceeds the {limit}-byte message limit")]
    TooLarge {
        /// Encoded size.
        bytes: usize,
        /// The limit.
        limit: usize,
    },
    /// The trajectory stream or policy watch ended; the session is over.
    #[error("{stream} stream closed by the learner{}", .status.as_ref().map(|s| format!(": {}: {}", s.code(), s.message())).unwrap_or_default())]
    Closed {
        /// Which stream.
        stream: &'static str,
        /// The learner's final status, when it ended with an error.
        status: Option<Box<Status>>,
    },
}

impl ClientError {
    fn rpc(rpc: &'static str, status: Status) -> ClientError {
        ClientError::Rpc {
            rpc,
            status: Box::new(status),
        }
    }

    /// Whether retrying cannot help: the configuration is wrong (address,
    /// CA file, token) or the learner refuses this actor for good (bad token,
    /// protocol mismatch, incompatible handshake). Everything else (learner
    /// down, stream reset, superseded incarnation) is worth a reconnect.
    pub fn is_fatal(&self) -> bool {
        match self {
            ClientError::Address { .. }
            | ClientError::ReadCa { .. }
            | ClientError::MissingCa { .. }
            | ClientError::Token
            | ClientError::Handshake(_) => true,
            ClientError::Rpc { rpc, status } => {
                matches!(
                    status.code(),
                    Code::Unauthenticated | Code::PermissionDenied
                ) || (*rpc == "Handshake"
                    && matches!(
                        status.code(),
                        Code::FailedPrecondition | Code::InvalidArgument
                    ))
            }
            ClientError::Closed { status, .. } => status.as_ref().is_some_and(|s| {
                matches!(s.code(), Code::Unauthenticated | Code::PermissionDenied)
            }),
            _ => false,
        }
    }
}

/// Adds `authorization: Bearer <token>` to every call when a token is set.
#[derive(Clone, Debug)]
struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(value) = &self.0 {
            req.metadata_mut().insert("authorization", value.clone());
        }
        Ok(req)
    }
}

type Grpc = ActorLearnerClient<InterceptedService<Channel, BearerToken>>;

/// A connection to the learner. Cheap to clone (clones share the HTTP/2
/// connection), so the sampler can keep one for weight downloads while the
/// streams run on another.
#[derive(Clone, Debug)]
pub struct LearnerClient {
    grpc: Grpc,
    max_message_bytes: usize,
}

impl LearnerClient {
    /// Dials the learner at `addr` (`http://host:port`, `https://host:port`,
    /// or `host:port`, which means https when a CA is given). With
    /// `tls_ca_path`, the learner's certificate must chain to that PEM CA
    /// (a self-signed learner certificate is its own CA). Fails fast when
    /// the learner cannot be reached within [`CONNECT_TIMEOUT`].
    pub async fn connect(
        addr: &str,
        auth_token: Option<&str>,
        tls_ca_path: Option<&Path>,
    ) -> Result<LearnerClient, ClientError> {
        let uri = if addr.contains("://") {
            addr.to_owned()
        } else if tls_ca_path.is_some() {
            format!("https://{addr}")
        } else {
            format!("http://{addr}")
        };
        if uri.starts_with("https://") && tls_ca_path.is_none() {
            return Err(ClientError::MissingCa {
                addr: addr.to_owned(),
            });
        }
        let address_error = |source| ClientError::Address {
            addr: addr.to_owned(),
            source,
        };
        let mut endpoint = Endpoint::from_shared(uri)
            .map_err(address_error)?
            .connect_timeout(CONNECT_TIMEOUT)
            .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
            .keep_alive_timeout(KEEPALIVE_TIMEOUT)
            .keep_alive_while_idle(true)
            .tcp_nodelay(true)
            // Lets multi-MB weight downloads use the link's bandwidth
            // instead of 64 KiB windows.
            .http2_adaptive_window(true);
        if let Some(path) = tls_ca_path {
            let pem = std::fs::read(path).map_err(|source| ClientError::ReadCa {
                path: path.to_owned(),
                source,
            })?;
            let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            endpoint = endpoint.tls_config(tls).map_err(address_error)?;
        }
        let token = match auth_token {
            Some(token) => Some(
                MetadataValue::try_from(format!("Bearer {token}"))
                    .map_err(|_| ClientError::Token)?,
            ),
            None => None,
        };
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| ClientError::Connect {
                addr: addr.to_owned(),
                source,
            })?;
        let max_message_bytes = wire::DEFAULT_MAX_MESSAGE_BYTES;
        let grpc = ActorLearnerClient::with_interceptor(channel, BearerToken(token))
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes);
        Ok(LearnerClient {
            grpc,
            max_message_bytes,
        })
    }

    /// Sets the limit on one message both ways (default
    /// [`wire::DEFAULT_MAX_MESSAGE_BYTES`]); keep it equal to the learner's.
    pub fn with_max_message_bytes(mut self, max_message_bytes: usize) -> LearnerClient {
        self.grpc = self
            .grpc
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes);
        self.max_message_bytes = max_message_bytes;
        self
    }

    /// Introduces `(actor_id, incarnation)` to the learner and returns what
    /// the run expects. Must precede [`LearnerClient::open_trajectories`].
    pub async fn handshake(
        &mut self,
        actor_id: &str,
        incarnation: u64,
    ) -> Result<RunInfo, ClientError> {
        let reply = self
            .grpc
            .handshake(pb::HandshakeRequest {
                actor_id: actor_id.to_owned(),
                incarnation,
                protocol_version: wire::PROTOCOL_VERSION,
            })
            .await
            .map_err(|status| ClientError::rpc("Handshake", status))?
            .into_inner();
        RunInfo::try_from(reply).map_err(ClientError::Handshake)
    }

    /// Opens the trajectory stream of a handshaken incarnation.
    pub async fn open_trajectories(
        &mut self,
        actor_id: &str,
        incarnation: u64,
    ) -> Result<TrajectorySender, ClientError> {
        let (outbound, outbound_rx) = mpsc::channel(OUTBOUND_BUFFER);
        let acks = self
            .grpc
            .stream_trajectories(ReceiverStream::new(outbound_rx))
            .await
            .map_err(|status| ClientError::rpc("StreamTrajectories", status))?
            .into_inner();
        let credits = Arc::new(Semaphore::new(0));
        let state = Arc::new(StreamState::default());
        let (outcomes_tx, outcomes) = mpsc::channel(OUTCOME_BUFFER);
        let reader = tokio::spawn(read_acks(acks, credits.clone(), state.clone(), outcomes_tx));
        Ok(TrajectorySender {
            actor_id: actor_id.to_owned(),
            incarnation,
            next_sequence: 0,
            outbound,
            credits,
            state,
            outcomes,
            max_message_bytes: self.max_message_bytes,
            reader,
        })
    }

    /// Subscribes to the learner's policy versions; returns once the first
    /// (current) version has arrived, so [`PolicyWatch::latest_version`] is
    /// meaningful from the start.
    pub async fn watch_policy(&mut self, actor_id: &str) -> Result<PolicyWatch, ClientError> {
        let mut notices = self
            .grpc
            .watch_policy(pb::WatchRequest {
                actor_id: actor_id.to_owned(),
            })
            .await
            .map_err(|status| ClientError::rpc("WatchPolicy", status))?
            .into_inner();
        let first = match notices.message().await {
            Ok(Some(notice)) => notice.version,
            Ok(None) => {
                return Err(ClientError::Closed {
                    stream: "policy watch",
                    status: None,
                })
            }
            Err(status) => return Err(ClientError::rpc("WatchPolicy", status)),
        };
        let (tx, rx) = watch::channel(first);
        let task = tokio::spawn(async move {
            loop {
                match notices.message().await {
                    Ok(Some(notice)) => {
                        // Versions are monotonic; an older notice (a resumed
                        // learner) still replaces ours, since it is the only
                        // version the learner can serve.
                        if tx.send(notice.version).is_err() {
                            return;
                        }
                    }
                    Ok(None) => return,
                    Err(status) => {
                        tracing::warn!(code = ?status.code(), message = status.message(), "policy watch ended");
                        return;
                    }
                }
            }
        });
        Ok(PolicyWatch { rx, task })
    }

    /// Downloads the weights of `version` (0 = the newest) and returns them
    /// with their version once every frame was checked and the checksum
    /// matches.
    pub async fn fetch_weights(
        &mut self,
        version: PolicyVersion,
    ) -> Result<(PolicyVersion, Vec<u8>), ClientError> {
        let mut frames = self
            .grpc
            .get_weights(pb::WeightsRequest { version })
            .await
            .map_err(|status| ClientError::rpc("GetWeights", status))?
            .into_inner();
        let mut assembler = WeightsAssembler::new(MAX_WEIGHTS_BYTES, MAX_CHUNK_BYTES);
        while let Some(frame) = frames
            .message()
            .await
            .map_err(|status| ClientError::rpc("GetWeights", status))?
        {
            assembler.push(frame).map_err(ClientError::Weights)?;
        }
        let (got, blob) = assembler.finish().map_err(ClientError::Weights)?;
        if version != 0 && got != version {
            return Err(ClientError::WrongVersion {
                asked: version,
                got,
            });
        }
        Ok((got, blob))
    }
}

/// The newest policy version the learner announced. The receiver is a
/// plain `tokio::sync::watch`, readable from a std thread with `borrow()`.
#[derive(Debug)]
pub struct PolicyWatch {
    rx: watch::Receiver<PolicyVersion>,
    task: JoinHandle<()>,
}

impl PolicyWatch {
    /// The newest version announced so far.
    pub fn latest_version(&self) -> PolicyVersion {
        *self.rx.borrow()
    }

    /// Waits for the next announced version; `Closed` once the learner's
    /// stream ended (reconnect).
    pub async fn changed(&mut self) -> Result<PolicyVersion, ClientError> {
        self.rx.changed().await.map_err(|_| ClientError::Closed {
            stream: "policy watch",
            status: None,
        })?;
        Ok(*self.rx.borrow_and_update())
    }

    /// Whether the learner's stream has ended.
    pub fn is_closed(&self) -> bool {
        self.task.is_finished()
    }

    /// A receiver of the versions, for another task or thread.
    pub fn receiver(&self) -> watch::Receiver<PolicyVersion> {
        self.rx.clone()
    }
}

impl Drop for PolicyWatch {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// What the learner made of one sent trajectory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Outcome {
    /// The sequence number `send` returned.
    pub sequence: u64,
    /// Accepted, rejected or stale.
    pub kind: OutcomeKind,
    /// Why, for rejected and stale ones.
    pub reason: String,
    /// The learner's policy version when it answered.
    pub learner_version: PolicyVersion,
}

/// The learner's verdict on a trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutcomeKind {
    /// Queued for training.
    Accepted,
    /// Malformed; dropped.
    Rejected,
    /// Outside the policy-lag window; dropped.
    Stale,
}

/// Outcome totals of one stream.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OutcomeCounts {
    /// Accepted trajectories.
    pub accepted: u64,
    /// Rejected trajectories.
    pub rejected: u64,
    /// Stale trajectories.
    pub stale: u64,
}

/// What the ack reader shares with the sender.
#[derive(Debug, Default)]
struct StreamState {
    accepted: AtomicU64,
    rejected: AtomicU64,
    stale: AtomicU64,
    learner_version: AtomicU64,
    /// The learner's final error, once the stream ended with one.
    end: Mutex<Option<Status>>,
}

/// Pushes whole tasks to the learner, never more than the credits it
/// granted. Dropping it closes the stream (the learner frees this actor's
/// queue slots).
#[derive(Debug)]
pub struct TrajectorySender {
    actor_id: String,
    incarnation: u64,
    next_sequence: u64,
    outbound: mpsc::Sender<pb::TrajectoryMessage>,
    /// One permit per credit held; closed when the ack stream ends, which
    /// wakes a `send` waiting for credit.
    credits: Arc<Semaphore>,
    state: Arc<StreamState>,
    outcomes: mpsc::Receiver<Outcome>,
    max_message_bytes: usize,
    reader: JoinHandle<()>,
}

impl TrajectorySender {
    /// Sends one task, first waiting for a credit (this is where a slow
    /// learner stalls the actor). Returns the message's sequence number,
    /// which its [`Outcome`] repeats. Cancel-safe before the credit is
    /// taken; wrap it in a timeout or a `select!` with shutdown as needed.
    pub async fn send(&mut self, trajectory: TaskTrajectory) -> Result<u64, ClientError> {
        let sequence = self.next_sequence;
        let msg = pb::TrajectoryMessage {
            actor_id: self.actor_id.clone(),
            incarnation: self.incarnation,
            sequence,
            trajectory: Some(pb::Trajectory::from(trajectory)),
        };
        let bytes = msg.encoded_len();
        if bytes > self.max_message_bytes {
            return Err(ClientError::TooLarge {
                bytes,
                limit: self.max_message_bytes,
            });
        }
        match self.credits.acquire().await {
            Ok(permit) => permit.forget(),
            Err(_) => return Err(self.closed()),
        }
        if self.outbound.send(msg).await.is_err() {
            return Err(self.closed());
        }
        self.next_sequence += 1;
        Ok(sequence)
    }

    fn closed(&self) -> ClientError {
        let status = self
            .state
            .end
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        ClientError::Closed {
            stream: "trajectory",
            status: status.map(Box::new),
        }
    }

    /// Credits available now (sends that would not wait).
    pub fn credits(&self) -> usize {
        self.credits.available_permits()
    }

    /// Waits until a credit is held, without taking it: the acting loop
    /// plays a round only once the learner has room for its tasks, so
    /// that they are not played early and left to age in the actor.
    /// `Closed` once the stream ended.
    pub async fn credit_ready(&self) -> Result<(), ClientError> {
        match self.credits.acquire().await {
            Ok(_permit) => Ok(()),
            Err(_) => Err(self.closed()),
        }
    }

    /// The learner's policy version in its latest ack.
    pub fn learner_version(&self) -> PolicyVersion {
        self.state.learner_version.load(Ordering::Relaxed)
    }

    /// Outcome totals so far.
    pub fn counts(&self) -> OutcomeCounts {
        OutcomeCounts {
            accepted: self.state.accepted.load(Ordering::Relaxed),
            rejected: self.state.rejected.load(Ordering::Relaxed),
            stale: self.state.stale.load(Ordering::Relaxed),
        }
    }

    /// The next outcome not yet read, if one has arrived.
    pub fn try_next_outcome(&mut self) -> Option<Outcome> {
        self.outcomes.try_recv().ok()
    }

    /// Waits for the next outcome; `Closed` once the stream ended and every
    /// outcome was read.
    pub async fn next_outcome(&mut self) -> Result<Outcome, ClientError> {
        match self.outcomes.recv().await {
            Some(outcome) => Ok(outcome),
            None => Err(self.closed()),
        }
    }

    /// Whether the learner ended the stream.
    pub fn is_closed(&self) -> bool {
        self.reader.is_finished()
    }
}

impl Drop for TrajectorySender {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// Reads the learner's acks: adds granted credits, counts outcomes and
/// records how the stream ended.
async fn read_acks(
    mut acks: Streaming<pb::Ack>,
    credits: Arc<Semaphore>,
    state: Arc<StreamState>,
    outcomes: mpsc::Sender<Outcome>,
) {
    loop {
        let ack = match acks.message().await {
            Ok(Some(ack)) => ack,
            Ok(None) => break,
            Err(status) => {
                *state.end.lock().unwrap_or_else(PoisonError::into_inner) = Some(status);
                break;
            }
        };
        state
            .learner_version
            .store(ack.policy_version, Ordering::Relaxed);
        let room = MAX_CREDITS.saturating_sub(credits.available_permits());
        credits.add_permits((ack.credits as usize).min(room));
        let kind = match pb::Outcome::try_from(ack.outcome) {
            Ok(pb::Outcome::Unspecified) => continue,
            Ok(pb::Outcome::Accepted) => {
                state.accepted.fetch_add(1, Ordering::Relaxed);
                OutcomeKind::Accepted
            }
            Ok(pb::Outcome::Rejected) => {
                state.rejected.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(sequence = ack.sequence, reason = %ack.reason, "learner rejected a trajectory");
                OutcomeKind::Rejected
            }
            Ok(pb::Outcome::Stale) => {
                state.stale.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(sequence = ack.sequence, reason = %ack.reason, "learner found a trajectory stale");
                OutcomeKind::Stale
            }
            Err(_) => {
                tracing::warn!(
                    outcome = ack.outcome,
                    "unknown outcome from the learner (newer protocol?)"
                );
                continue;
            }
        };
        // Unread outcomes are dropped rather than stalling the credits.
        let _ = outcomes.try_send(Outcome {
            sequence: ack.sequence,
            kind,
            reason: ack.reason,
            learner_version: ack.policy_version,
        });
    }
    // Wakes any `send` waiting for a credit: the session is over.
    credits.close();
}
