//! Service-level tests: a real server on 127.0.0.1:0 in-process, driven by
//! the generated client (the actor's client is tested end to end in the
//! integration binary). Every wait is bounded by a timeout.

use super::*;
use minigrid::IMAGE_LEN;
use pb::actor_learner_client::ActorLearnerClient;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::task::JoinHandle;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::Code;

const ENV: &str = "MiniGrid-Empty-5x5-v0";
const ACTOR: &str = "actor-0";
/// Bound on every wait that should succeed.
const LIMIT: Duration = Duration::from_secs(10);
/// How long to watch for something that must not happen.
const QUIET: Duration = Duration::from_millis(300);

fn config() -> ServiceConfig {
    ServiceConfig {
        run_id: "test-run".into(),
        model_config: ModelConfig::bimrl(100),
        env_id: ENV.into(),
        episodes_per_task: 4,
        latent_dim: 8,
        horizon: 400,
        max_policy_lag: 2,
        actor_num_envs: 3,
        auth_token: None,
        max_message_bytes: wire::DEFAULT_MAX_MESSAGE_BYTES,
        // These tests read the stream's grants one by one: keep them few.
        initial_credits: 2,
        max_actors: DEFAULT_MAX_ACTORS,
        max_connections: DEFAULT_MAX_CONNECTIONS,
    }
}

/// A well-formed task of `len` steps over 4 episodes, acted by `version`.
fn sample(len: usize, version: u64) -> TaskTrajectory {
    let mut episode_start = vec![false; len];
    for e in 0..4 {
        episode_start[e * len / 4] = true;
    }
    TaskTrajectory {
        env_id: ENV.into(),
        seed: 5,
        episodes: 4,
        images: vec![1; len * IMAGE_LEN],
        actions: (0..len).map(|i| (i % 7) as u8).collect(),
        rewards: vec![0.0; len],
        episode_start,
        terminal_images: vec![1; 4 * IMAGE_LEN],
        behaviour_log_probs: vec![-1.9; len],
        behaviour_values: vec![0.1; len],
        latent_noise: vec![0.0; len * 8],
        newness: vec![0.0; len],
        policy_version: version,
    }
}

fn message(sequence: u64, incarnation: u64, traj: pb::Trajectory) -> pb::TrajectoryMessage {
    pb::TrajectoryMessage {
        actor_id: ACTOR.into(),
        incarnation,
        sequence,
        trajectory: Some(traj),
    }
}

struct Harness {
    addr: std::net::SocketAddr,
    metrics: Arc<Metrics>,
    policy: watch::Sender<Arc<PolicySnapshot>>,
    trajectories: mpsc::Receiver<Submitted>,
    stop: oneshot::Sender<()>,
    server: JoinHandle<Result<(), ServeError>>,
}

async fn start(cfg: ServiceConfig, capacity: usize, tls: Option<TlsIdentity>) -> Harness {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
    let addr = listener.local_addr().expect("local addr");
    let metrics = Arc::new(Metrics::new());
    let (policy, policy_rx) = watch::channel(Arc::new(PolicySnapshot::new(10, vec![7u8; 100])));
    let (traj_tx, trajectories) = mpsc::channel(capacity);
    let (stop, stop_rx) = oneshot::channel::<()>();
    let channels = Channels {
        policy: policy_rx,
        trajectories: traj_tx,
    };
    let server = tokio::spawn(serve(
        listener,
        cfg,
        channels,
        metrics.clone(),
        tls,
        async {
            let _ = stop_rx.await;
        },
    ));
    Harness {
        addr,
        metrics,
        policy,
        trajectories,
        stop,
        server,
    }
}

impl Harness {
    async fn client(&self) -> ActorLearnerClient<Channel> {
        let channel = Endpoint::from_shared(format!("http://{}", self.addr))
            .expect("valid uri")
            .connect()
            .await
            .expect("connects");
        // Larger than the server's limits, so tests can send what the server
        // must refuse.
        ActorLearnerClient::new(channel)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }

    async fn shutdown(self) {
        let _ = self.stop.send(());
        tokio::time::timeout(LIMIT, self.server)
            .await
            .expect("server stops in time")
            .expect("server task did not panic")
            .expect("server stopped cleanly");
    }
}

async fn handshake(
    client: &mut ActorLearnerClient<Channel>,
    incarnation: u64,
) -> Result<pb::HandshakeReply, Status> {
    client
        .handshake(pb::HandshakeRequest {
            actor_id: ACTOR.into(),
            incarnation,
            protocol_version: wire::PROTOCOL_VERSION,
        })
        .await
        .map(Response::into_inner)
}

/// Opens a trajectory stream: the sender for messages and the acks.
async fn open(
    client: &mut ActorLearnerClient<Channel>,
) -> (mpsc::Sender<pb::TrajectoryMessage>, Streaming<pb::Ack>) {
    let (tx, rx) = mpsc::channel(16);
    let acks = client
        .stream_trajectories(ReceiverStream::new(rx))
        .await
        .expect("stream opens")
        .into_inner();
    (tx, acks)
}

async fn next_ack(acks: &mut Streaming<pb::Ack>) -> Result<pb::Ack, Status> {
    tokio::time::timeout(LIMIT, acks.message())
        .await
        .expect("an ack in time")
        .and_then(|ack| ack.ok_or_else(|| Status::aborted("ack stream ended")))
}

/// The next ack that answers a message (credit-only grants skipped), or
/// the stream's error.
async fn next_answer(acks: &mut Streaming<pb::Ack>) -> Result<pb::Ack, Status> {
    loop {
        let ack = next_ack(acks).await?;
        if ack.outcome() != pb::Outcome::Unspecified {
            return Ok(ack);
        }
    }
}

/// Reads credit-only acks until `n` credits were granted.
async fn grants(acks: &mut Streaming<pb::Ack>, n: u32) {
    let mut got = 0;
    while got < n {
        let ack = next_ack(acks).await.expect("a grant");
        assert_eq!(ack.outcome(), pb::Outcome::Unspecified, "{ack:?}");
        got += ack.credits;
    }
}

fn self_signed() -> (String, String) {
    let cert = rcgen::generate_simple_self_signed(vec!["127.0.0.1".to_owned()])
        .expect("generates a certificate");
    (cert.cert.pem(), cert.signing_key.serialize_pem())
}

#[tokio::test]
async fn handshake_replies_with_the_run_and_refuses_another_protocol_version() {
    let h = start(config(), 4, None).await;
    let mut client = h.client().await;
    let reply = handshake(&mut client, 1).await.expect("handshake");
    let run = RunInfo::try_from(reply).expect("a valid reply");
    assert_eq!(run.run_id, "test-run");
    assert_eq!(run.env_id, ENV);
    assert_eq!(run.model_config, ModelConfig::bimrl(100));
    assert_eq!(
        (run.episodes_per_task, run.latent_dim, run.horizon),
        (4, 8, 400)
    );
    assert_eq!((run.policy_version, run.max_policy_lag), (10, 2));
    assert_eq!(
        run.num_envs, 3,
        "the config's env slots, for actors without --num-envs"
    );
    assert_eq!(h.metrics.actors_connected(), 1);

    let err = client
        .handshake(pb::HandshakeRequest {
            actor_id: ACTOR.into(),
            incarnation: 1,
            protocol_version: wire::PROTOCOL_VERSION + 6,
        })
        .await
        .expect_err("refused");
    assert_eq!(err.code(), Code::FailedPrecondition);
    let theirs = (wire::PROTOCOL_VERSION + 6).to_string();
    let ours = wire::PROTOCOL_VERSION.to_string();
    assert!(
        err.message().contains(&theirs) && err.message().contains(&ours),
        "{}",
        err.message()
    );
    let err = client
        .handshake(pb::HandshakeRequest {
            actor_id: String::new(),
            incarnation: 1,
            protocol_version: wire::PROTOCOL_VERSION,
        })
        .await
        .expect_err("refused");
    assert_eq!(err.code(), Code::InvalidArgument);
    h.shutdown().await;
}

#[tokio::test]
async fn with_a_token_every_rpc_but_health_needs_it() {
    let cfg = ServiceConfig {
        auth_token: Some("s3cret".into()),
        ..config()
    };
    let h = start(cfg, 4, None).await;
    let mut client = h.client().await;
    let err = handshake(&mut client, 1).await.expect_err("no token");
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = client
        .get_weights(pb::WeightsRequest { version: 0 })
        .await
        .expect_err("no token");
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = client
        .watch_policy(pb::WatchRequest::default())
        .await
        .expect_err("no token");
    assert_eq!(err.code(), Code::Unauthenticated);
    let (_tx, rx) = mpsc::channel::<pb::TrajectoryMessage>(1);
    let err = client
        .stream_trajectories(ReceiverStream::new(rx))
        .await
        .expect_err("no token");
    assert_eq!(err.code(), Code::Unauthenticated);

    let with = |token: &str| {
        let mut req = Request::new(pb::HandshakeRequest {
            actor_id: ACTOR.into(),
            incarnation: 1,
            protocol_version: wire::PROTOCOL_VERSION,
        });
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {token}").parse().expect("ascii"),
        );
        req
    };
    let err = client
        .handshake(with("wrong"))
        .await
        .expect_err("bad token");
    assert_eq!(err.code(), Code::Unauthenticated);
    client.handshake(with("s3cret")).await.expect("accepted");

    // Probes cannot send tokens: health answers without one.
    let channel = Endpoint::from_shared(format!("http://{}", h.addr))
        .expect("uri")
        .connect()
        .await
        .expect("connects");
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "rl.v1.ActorLearner".into(),
        })
        .await
        .expect("health answers")
        .into_inner();
    assert_eq!(
        reply.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    h.shutdown().await;
}

#[tokio::test]
async fn malformed_trajectories_are_rejected_and_counted_and_good_ones_pass() {
    let mut h = start(config(), 8, None).await;
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("handshake");
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;

    let mut bad_action = pb::Trajectory::from(sample(40, 10));
    let mut actions = bad_action.actions.to_vec();
    actions[3] = 9;
    bad_action.actions = actions.into();
    let mut short = pb::Trajectory::from(sample(40, 10));
    short.rewards.pop();
    let mut nan = pb::Trajectory::from(sample(40, 10));
    nan.behaviour_log_probs[2] = f32::NAN;
    let mut other_env = pb::Trajectory::from(sample(40, 10));
    other_env.env_id = "MiniGrid-Bogus-v0".into();
    let cases = [
        (bad_action, "bad_action"),
        (short, "length"),
        (nan, "not_finite"),
        (other_env, "unknown_env"),
    ];
    for (seq, (traj, reason)) in cases.into_iter().enumerate() {
        tx.send(message(seq as u64 + 1, 1, traj))
            .await
            .expect("sends");
        let ack = next_ack(&mut acks).await.expect("an ack");
        assert_eq!(ack.sequence, seq as u64 + 1);
        assert_eq!(ack.outcome(), pb::Outcome::Rejected, "{reason}: {ack:?}");
        assert_eq!(ack.credits, 1, "a rejection returns its credit");
        assert_eq!(h.metrics.rejected(reason), 1, "{reason}");
    }
    let good = sample(40, 10);
    tx.send(message(9, 1, pb::Trajectory::from(&good)))
        .await
        .expect("sends");
    let ack = next_ack(&mut acks).await.expect("an ack");
    assert_eq!((ack.sequence, ack.outcome()), (9, pb::Outcome::Accepted));
    assert_eq!(ack.policy_version, 10);
    let submitted = tokio::time::timeout(LIMIT, h.trajectories.recv())
        .await
        .expect("forwarded in time")
        .expect("one trajectory");
    assert_eq!(submitted.actor_id, ACTOR);
    assert_eq!(submitted.incarnation, 1);
    assert_eq!(submitted.trajectory, good);
    assert!(h.trajectories.try_recv().is_err(), "only the good one");
    assert_eq!(h.metrics.accepted(), 1);
    h.shutdown().await;
}

#[tokio::test]
async fn stale_trajectories_are_counted_and_dropped() {
    let mut h = start(config(), 8, None).await;
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("handshake");
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    // The learner is at version 10 with max_policy_lag 2.
    for (seq, version, outcome) in [
        (1, 7, pb::Outcome::Stale),
        (2, 11, pb::Outcome::Stale),
        (3, 8, pb::Outcome::Accepted),
    ] {
        tx.send(message(seq, 1, sample(20, version).into()))
            .await
            .expect("sends");
        let ack = next_ack(&mut acks).await.expect("an ack");
        assert_eq!(ack.outcome(), outcome, "version {version}: {ack:?}");
    }
    assert_eq!(h.metrics.stale(), 2);
    let submitted = h.trajectories.recv().await.expect("the fresh one");
    assert_eq!(submitted.trajectory.policy_version, 8);
    h.shutdown().await;
}

#[tokio::test]
async fn credits_follow_the_queue_and_a_full_queue_stalls_the_actor() {
    let mut h = start(config(), 2, None).await;
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("handshake");
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    for seq in 1..=2 {
        tx.send(message(seq, 1, sample(20, 10).into()))
            .await
            .expect("sends");
        let ack = next_ack(&mut acks).await.expect("an ack");
        assert_eq!(ack.outcome(), pb::Outcome::Accepted);
        assert_eq!(ack.credits, 0, "an accepted task keeps its slot");
    }
    // The queue holds two tasks and nobody consumes: no credit may come.
    assert!(
        tokio::time::timeout(QUIET, acks.message()).await.is_err(),
        "a credit was granted with a full queue"
    );
    let first = h.trajectories.recv().await.expect("queued");
    assert_eq!(first.trajectory.policy_version, 10);
    grants(&mut acks, 1).await;
    // And no more than the one slot that freed up.
    assert!(tokio::time::timeout(QUIET, acks.message()).await.is_err());
    h.shutdown().await;
}

#[tokio::test]
async fn sending_without_a_credit_or_a_handshake_ends_the_stream() {
    let h = start(config(), 2, None).await;
    let mut client = h.client().await;
    // No handshake for incarnation 5.
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    tx.send(message(1, 5, sample(20, 10).into()))
        .await
        .expect("sends");
    let err = next_ack(&mut acks).await.expect_err("refused");
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");

    handshake(&mut client, 6).await.expect("handshake");
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    for seq in 1..=3 {
        // The third has no credit behind it.
        let _ = tx.send(message(seq, 6, sample(20, 10).into())).await;
    }
    let mut outcome = Ok(());
    for _ in 0..3 {
        if let Err(err) = next_ack(&mut acks).await {
            outcome = Err(err);
            break;
        }
    }
    let err = outcome.expect_err("the stream ends");
    assert_eq!(err.code(), Code::ResourceExhausted, "{err}");
    h.shutdown().await;
}

#[tokio::test]
async fn the_connected_gauge_follows_handshakes_streams_and_restarts() {
    let h = start(config(), 4, None).await;
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("handshake");
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    tx.send(message(1, 1, sample(20, 10).into()))
        .await
        .expect("sends");
    next_answer(&mut acks).await.expect("accepted");
    assert_eq!(h.metrics.actors_connected(), 1);

    // The actor restarts: a new incarnation supersedes the old one, whose
    // stream is refused from then on.
    handshake(&mut client, 2).await.expect("handshake");
    assert_eq!(h.metrics.actors_connected(), 1);
    tx.send(message(2, 1, sample(20, 10).into()))
        .await
        .expect("sends");
    let err = next_answer(&mut acks).await.expect_err("superseded");
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
    assert!(err.message().contains("superseded"), "{}", err.message());
    assert_eq!(h.metrics.actors_connected(), 1);

    // The new incarnation's stream closes: the actor is gone.
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    tx.send(message(1, 2, sample(20, 10).into()))
        .await
        .expect("sends");
    next_answer(&mut acks).await.expect("accepted");
    drop(tx);
    // Credit grants may still arrive before the learner closes its side.
    let closed = async {
        loop {
            match acks.message().await {
                Ok(Some(ack)) => assert_eq!(ack.outcome(), pb::Outcome::Unspecified),
                Ok(None) => return,
                Err(err) => panic!("the stream should end cleanly: {err}"),
            }
        }
    };
    tokio::time::timeout(LIMIT, closed)
        .await
        .expect("the learner closes its side");
    let gone = async {
        while h.metrics.actors_connected() != 0 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    };
    tokio::time::timeout(LIMIT, gone)
        .await
        .expect("gauge drops to 0");
    h.shutdown().await;
}

#[tokio::test]
async fn an_oversized_message_is_refused_with_a_status_and_the_server_lives_on() {
    let cfg = ServiceConfig {
        max_message_bytes: 2 << 20,
        horizon: 20_000,
        ..config()
    };
    let h = start(cfg, 4, None).await;
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("handshake");
    let (tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    // ~2.9 MiB of images alone.
    tx.send(message(1, 1, sample(20_000, 10).into()))
        .await
        .expect("sends");
    let err = next_ack(&mut acks).await.expect_err("too large");
    assert!(
        matches!(err.code(), Code::ResourceExhausted | Code::OutOfRange),
        "{err}"
    );
    let mut client = h.client().await;
    handshake(&mut client, 2)
        .await
        .expect("the server still answers");
    h.shutdown().await;
}

#[tokio::test]
async fn garbage_bytes_do_not_take_the_server_down() {
    let h = start(config(), 4, None).await;
    let garbage: Vec<u8> = (0..4096u32)
        .map(|i| i.wrapping_mul(2_654_435_761) as u8)
        .collect();
    for payload in [
        &b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"[..],
        &garbage[..],
        &b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x04\xff\xff\xff\xff\xff"[..],
    ] {
        let mut stream = tokio::net::TcpStream::connect(h.addr)
            .await
            .expect("connects");
        let _ = stream.write_all(payload).await;
        let mut sink = Vec::new();
        // The server closes the connection (or we give up waiting).
        let _ =
            tokio::time::timeout(Duration::from_millis(500), stream.read_to_end(&mut sink)).await;
    }
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("still serving");
    h.shutdown().await;
}

#[tokio::test]
async fn weights_travel_in_verified_chunks_and_new_versions_are_announced() {
    let h = start(config(), 4, None).await;
    let blob: Vec<u8> = (0..(7usize << 19)).map(|i| (i ^ (i >> 9)) as u8).collect();
    h.policy
        .send(Arc::new(PolicySnapshot::new(11, blob.clone())))
        .expect("published");
    let mut client = h.client().await;
    let mut notices = client
        .watch_policy(pb::WatchRequest::default())
        .await
        .expect("watch opens")
        .into_inner();
    let first = tokio::time::timeout(LIMIT, notices.message())
        .await
        .expect("in time")
        .expect("ok")
        .expect("a notice");
    assert_eq!(first.version, 11);

    let mut frames = client
        .get_weights(pb::WeightsRequest { version: 0 })
        .await
        .expect("download starts")
        .into_inner();
    let mut asm = wire::WeightsAssembler::new(64 << 20, MAX_CHUNK_BYTES);
    let mut n_frames = 0;
    while let Some(frame) = tokio::time::timeout(LIMIT, frames.message())
        .await
        .expect("in time")
        .expect("frame ok")
    {
        assert!(frame.data.len() <= MAX_CHUNK_BYTES);
        n_frames += 1;
        asm.push(frame).expect("consistent frame");
    }
    assert_eq!(n_frames, 4);
    assert_eq!(asm.finish(), Ok((11, blob)));

    let err = client
        .get_weights(pb::WeightsRequest { version: 3 })
        .await
        .expect_err("gone");
    assert_eq!(err.code(), Code::NotFound);

    h.policy
        .send(Arc::new(PolicySnapshot::new(12, vec![1, 2, 3])))
        .expect("published");
    let next = tokio::time::timeout(LIMIT, notices.message())
        .await
        .expect("in time")
        .expect("ok")
        .expect("a notice");
    assert_eq!(next.version, 12);
    h.shutdown().await;
}

#[tokio::test]
async fn shutdown_ends_open_streams_and_serve_returns() {
    let h = start(config(), 4, None).await;
    let mut client = h.client().await;
    handshake(&mut client, 1).await.expect("handshake");
    let (_tx, mut acks) = open(&mut client).await;
    grants(&mut acks, 2).await;
    let mut notices = client
        .watch_policy(pb::WatchRequest::default())
        .await
        .expect("watch opens")
        .into_inner();
    let _ = notices.message().await;
    // Within LIMIT, and well before SHUTDOWN_GRACE is the reason.
    let started = Instant::now();
    h.shutdown().await;
    assert!(
        started.elapsed() < SHUTDOWN_GRACE,
        "{:?}",
        started.elapsed()
    );
    assert!(matches!(acks.message().await, Ok(None) | Err(_)));
}

#[tokio::test]
async fn tls_works_with_a_self_signed_certificate() {
    let (cert, key) = self_signed();
    let h = start(config(), 4, Some(TlsIdentity::from_pem(cert.clone(), key))).await;
    let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&cert));
    let channel = Endpoint::from_shared(format!("https://{}", h.addr))
        .expect("uri")
        .tls_config(tls)
        .expect("tls config")
        .connect()
        .await
        .expect("TLS handshake");
    let mut client = ActorLearnerClient::new(channel);
    handshake(&mut client, 1).await.expect("handshake over TLS");
    // A plaintext client cannot talk to it.
    let plain = Endpoint::from_shared(format!("http://{}", h.addr))
        .expect("uri")
        .connect()
        .await;
    if let Ok(channel) = plain {
        let mut client = ActorLearnerClient::new(channel);
        assert!(handshake(&mut client, 2).await.is_err());
    }
    h.shutdown().await;
}

#[test]
fn unusable_configs_are_refused_before_binding() {
    let cases = [
        ServiceConfig {
            initial_credits: 0,
            ..config()
        },
        ServiceConfig {
            max_message_bytes: 1 << 20,
            ..config()
        },
        ServiceConfig {
            env_id: String::new(),
            ..config()
        },
        ServiceConfig {
            auth_token: Some(" ".into()),
            ..config()
        },
        ServiceConfig {
            actor_num_envs: common::wire::MAX_SUGGESTED_NUM_ENVS + 1,
            ..config()
        },
    ];
    for cfg in cases {
        assert!(
            matches!(cfg.validate(), Err(ServeError::Config(_))),
            "{cfg:?}"
        );
    }
    assert!(config().validate().is_ok());
}

#[tokio::test]
async fn actors_past_the_limit_are_refused_and_a_known_one_may_rehandshake() {
    let cfg = ServiceConfig {
        max_actors: 2,
        ..config()
    };
    let h = start(cfg, 4, None).await;
    let mut client = h.client().await;
    let hello = |id: &str, incarnation: u64| pb::HandshakeRequest {
        actor_id: id.into(),
        incarnation,
        protocol_version: wire::PROTOCOL_VERSION,
    };
    for id in ["a", "b"] {
        client.handshake(hello(id, 1)).await.expect("admitted");
    }
    let err = client
        .handshake(hello("c", 1))
        .await
        .expect_err("third actor");
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(err.message().contains("--max-actors"), "{}", err.message());
    // A registered actor restarting (new incarnation) is not a new actor.
    client
        .handshake(hello("a", 2))
        .await
        .expect("restart admitted");
    assert_eq!(h.metrics.actors_connected(), 2);
    assert!(h.metrics.render().contains("bimrl_actors_refused_total 1"));
    h.shutdown().await;
}
