//! The actor's client against the learner's service, in-process on
//! 127.0.0.1:0: what a real actor sees (typed handshake, credits that stall
//! it, outcomes, policy notices, verified weights, TLS, reconnects), and the
//! real acting loop paced by a slow trainer's credits. Every wait is bounded
//! by a timeout.

use std::sync::Arc;
use std::time::{Duration, Instant};

use actor::client::{
    run_with_reconnect, Backoff, ClientError, LearnerClient, OutcomeKind, SessionConfig,
    TrajectorySender,
};
use common::model::ModelConfig;
use common::rollout::TaskTrajectory;
use common::wire;
use learner::metrics::Metrics;
use learner::service::{
    serve, Channels, PolicySnapshot, ServeError, ServiceConfig, Submitted, TlsIdentity,
    DEFAULT_INITIAL_CREDITS, DEFAULT_MAX_ACTORS, DEFAULT_MAX_CONNECTIONS,
};
use minigrid::IMAGE_LEN;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;

const ENV: &str = "MiniGrid-Empty-5x5-v0";
const TOKEN: &str = "t0ken";
const LIMIT: Duration = Duration::from_secs(10);
const QUIET: Duration = Duration::from_millis(300);

fn config() -> ServiceConfig {
    ServiceConfig {
        run_id: "it-run".into(),
        model_config: ModelConfig::bimrl(100),
        env_id: ENV.into(),
        episodes_per_task: 4,
        latent_dim: 8,
        horizon: 400,
        max_policy_lag: 4,
        actor_num_envs: 3,
        auth_token: Some(TOKEN.into()),
        max_message_bytes: wire::DEFAULT_MAX_MESSAGE_BYTES,
        initial_credits: DEFAULT_INITIAL_CREDITS,
        max_actors: DEFAULT_MAX_ACTORS,
        max_connections: DEFAULT_MAX_CONNECTIONS,
    }
}

fn sample(len: usize, version: u64) -> TaskTrajectory {
    let mut episode_start = vec![false; len];
    for e in 0..4 {
        episode_start[e * len / 4] = true;
    }
    TaskTrajectory {
        env_id: ENV.into(),
        seed: 9,
        episodes: 4,
        images: vec![2; len * IMAGE_LEN],
        actions: vec![2; len],
        rewards: vec![0.0; len],
        episode_start,
        terminal_images: vec![2; 4 * IMAGE_LEN],
        behaviour_log_probs: vec![-1.0; len],
        behaviour_values: vec![0.0; len],
        latent_noise: vec![0.5; len * 8],
        newness: vec![0.0; len],
        policy_version: version,
    }
}

struct Learner {
    addr: String,
    metrics: Arc<Metrics>,
    policy: watch::Sender<Arc<PolicySnapshot>>,
    trajectories: mpsc::Receiver<Submitted>,
    stop: oneshot::Sender<()>,
    server: JoinHandle<Result<(), ServeError>>,
}

async fn start(capacity: usize, tls: Option<TlsIdentity>) -> Learner {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("binds");
    let addr = listener.local_addr().expect("addr").to_string();
    let metrics = Arc::new(Metrics::new());
    let (policy, policy_rx) = watch::channel(Arc::new(PolicySnapshot::new(1, vec![0u8; 16])));
    let (traj_tx, trajectories) = mpsc::channel(capacity);
    let (stop, stop_rx) = oneshot::channel::<()>();
    let server = tokio::spawn(serve(
        listener,
        config(),
        Channels {
            policy: policy_rx,
            trajectories: traj_tx,
        },
        metrics.clone(),
        tls,
        async {
            let _ = stop_rx.await;
        },
    ));
    Learner {
        addr,
        metrics,
        policy,
        trajectories,
        stop,
        server,
    }
}

impl Learner {
    /// A handshaken client for `actor_id` (incarnation 1) and its open
    /// trajectory stream (the client is returned too: it must outlive it).
    async fn stream(&self, actor_id: &str) -> (LearnerClient, TrajectorySender) {
        let mut client = LearnerClient::connect(&self.addr, Some(TOKEN), None)
            .await
            .expect("connects");
        client.handshake(actor_id, 1).await.expect("handshake");
        let sender = client
            .open_trajectories(actor_id, 1)
            .await
            .expect("stream opens");
        (client, sender)
    }

    async fn stop(self) {
        let _ = self.stop.send(());
        tokio::time::timeout(LIMIT, self.server)
            .await
            .expect("stops in time")
            .expect("no panic")
            .expect("clean stop");
    }
}

#[tokio::test]
async fn an_actor_handshakes_streams_tasks_and_pulls_new_weights() {
    let mut learner = start(8, None).await;
    let mut client = LearnerClient::connect(&learner.addr, Some(TOKEN), None)
        .await
        .expect("connects");
    let run = client.handshake("actor-a", 77).await.expect("handshake");
    assert_eq!(
        (run.env_id.as_str(), run.horizon, run.policy_version),
        (ENV, 400, 1)
    );
    assert_eq!(run.model_config, ModelConfig::bimrl(100));

    let mut sender = client
        .open_trajectories("actor-a", 77)
        .await
        .expect("stream opens");
    let mut watch = client.watch_policy("actor-a").await.expect("watch opens");
    assert_eq!(watch.latest_version(), 1);

    let good = sample(40, 1);
    let seq = sender.send(good.clone()).await.expect("sent");
    let outcome = tokio::time::timeout(LIMIT, sender.next_outcome())
        .await
        .expect("in time")
        .expect("an outcome");
    assert_eq!(
        (outcome.sequence, outcome.kind),
        (seq, OutcomeKind::Accepted)
    );
    let submitted = learner.trajectories.recv().await.expect("forwarded");
    assert_eq!(
        (submitted.actor_id.as_str(), submitted.incarnation),
        ("actor-a", 77)
    );
    assert_eq!(submitted.trajectory, good);

    let mut bad = sample(40, 1);
    bad.latent_noise.pop();
    sender.send(bad).await.expect("sent");
    let outcome = tokio::time::timeout(LIMIT, sender.next_outcome())
        .await
        .expect("in time")
        .expect("an outcome");
    assert_eq!(outcome.kind, OutcomeKind::Rejected);
    assert!(
        outcome.reason.contains("latent_noise"),
        "{}",
        outcome.reason
    );
    assert_eq!(learner.metrics.rejected("length"), 1);
    assert_eq!(sender.counts().accepted, 1);

    // A 3.5 MiB blob at version 2: announced, then fetched and verified.
    let blob: Vec<u8> = (0..(7usize << 19)).map(|i| (i % 251) as u8).collect();
    learner
        .policy
        .send(Arc::new(PolicySnapshot::new(2, blob.clone())))
        .expect("published");
    let version = tokio::time::timeout(LIMIT, watch.changed())
        .await
        .expect("in time")
        .expect("announced");
    assert_eq!(version, 2);
    let (got, weights) = client.fetch_weights(0).await.expect("downloads");
    assert_eq!((got, weights.len()), (2, blob.len()));
    assert!(weights == blob);
    let err = client.fetch_weights(1).await.expect_err("gone");
    assert!(!err.is_fatal(), "{err}");
    learner.stop().await;
}

#[tokio::test]
async fn a_third_send_waits_until_the_trainer_drains_one() {
    let mut learner = start(2, None).await;
    let (_client, mut sender) = learner.stream("actor-b").await;
    for _ in 0..2 {
        tokio::time::timeout(LIMIT, sender.send(sample(20, 1)))
            .await
            .expect("a credit in time")
            .expect("sent");
    }
    let mut third = Box::pin(sender.send(sample(20, 1)));
    assert!(
        tokio::time::timeout(QUIET, &mut third).await.is_err(),
        "the third send must wait for a credit"
    );
    learner.trajectories.recv().await.expect("drains one");
    tokio::time::timeout(LIMIT, third)
        .await
        .expect("proceeds once a slot frees up")
        .expect("sent");
    learner.stop().await;
}

#[tokio::test]
async fn an_oversized_task_is_refused_before_it_uses_a_credit() {
    let learner = start(2, None).await;
    let mut client = LearnerClient::connect(&learner.addr, Some(TOKEN), None)
        .await
        .expect("connects")
        .with_max_message_bytes(2 << 20);
    client.handshake("actor-f", 1).await.expect("handshake");
    let mut sender = client
        .open_trajectories("actor-f", 1)
        .await
        .expect("stream opens");
    let granted = async {
        while sender.credits() < 2 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    };
    tokio::time::timeout(LIMIT, granted).await.expect("credits");
    // ~2.9 MiB of images alone.
    let err = sender.send(sample(20_000, 1)).await.expect_err("too large");
    assert!(
        matches!(err, ClientError::TooLarge { limit, .. } if limit == 2 << 20),
        "{err}"
    );
    assert_eq!(sender.credits(), 2);
    learner.stop().await;
}

#[tokio::test]
async fn a_wrong_token_is_fatal() {
    let learner = start(2, None).await;
    let mut client = LearnerClient::connect(&learner.addr, Some("nope"), None)
        .await
        .expect("connects");
    let err = client.handshake("actor-c", 1).await.expect_err("refused");
    assert!(err.is_fatal(), "{err}");
    assert!(
        matches!(&err, ClientError::Rpc { status, .. } if status.code() == tonic::Code::Unauthenticated)
    );
    learner.stop().await;
}

#[tokio::test]
async fn the_client_speaks_tls_to_a_self_signed_learner() {
    let cert =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".to_owned()]).expect("certificate");
    let cert_pem = cert.cert.pem();
    let identity = TlsIdentity::from_pem(cert_pem.clone(), cert.signing_key.serialize_pem());
    let learner = start(2, Some(identity)).await;
    let ca_path = std::env::temp_dir().join(format!(
        "bimrl-it-ca-{}-{}.pem",
        std::process::id(),
        actor::client::new_incarnation()
    ));
    std::fs::write(&ca_path, &cert_pem).expect("writes the CA");
    let connected = LearnerClient::connect(&learner.addr, Some(TOKEN), Some(&ca_path)).await;
    let _ = std::fs::remove_file(&ca_path);
    let mut client = connected.expect("TLS handshake");
    let run = client
        .handshake("actor-d", 1)
        .await
        .expect("handshake over TLS");
    assert_eq!(run.run_id, "it-run");
    learner.stop().await;
}

#[tokio::test]
async fn reconnects_use_a_new_incarnation_and_drop_the_old_session() {
    let learner = start(4, None).await;
    let cfg = SessionConfig {
        learner_addr: learner.addr.clone(),
        auth_token: Some(TOKEN.into()),
        tls_ca: None,
        actor_id: "actor-e".into(),
        max_message_bytes: wire::DEFAULT_MAX_MESSAGE_BYTES,
    };
    let mut backoff = Backoff::new(Duration::from_millis(5), Duration::from_millis(20), 0.25, 1);
    let mut incarnations = Vec::new();
    let run = run_with_reconnect(&cfg, &mut backoff, |mut session| {
        incarnations.push(session.incarnation);
        let first = incarnations.len() == 1;
        async move {
            session
                .trajectories
                .send(sample(20, 1))
                .await
                .expect("sent");
            if first {
                // As if the stream broke mid-task.
                return Err(ClientError::Closed {
                    stream: "trajectory",
                    status: None,
                });
            }
            Ok(session.trajectories.next_outcome().await)
        }
    });
    let outcome = tokio::time::timeout(LIMIT, run)
        .await
        .expect("in time")
        .expect("the second session succeeds")
        .expect("an outcome");
    assert_eq!(outcome.kind, OutcomeKind::Accepted);
    assert_eq!(incarnations.len(), 2);
    assert_ne!(incarnations[0], incarnations[1]);
    assert_eq!(backoff.attempt(), 1);
    learner.stop().await;
}

/// One `ListServices` reflection request, with `token` as bearer (or none).
fn list_services(
    token: Option<&str>,
) -> tonic::Request<
    tokio_stream::Iter<std::vec::IntoIter<tonic_reflection::pb::v1::ServerReflectionRequest>>,
> {
    use tonic_reflection::pb::v1::{
        server_reflection_request::MessageRequest, ServerReflectionRequest,
    };
    let mut req = tonic::Request::new(tokio_stream::iter(vec![ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    }]));
    if let Some(t) = token {
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {t}").parse().expect("ascii"),
        );
    }
    req
}

#[tokio::test]
async fn reflection_describes_the_service_to_token_holders_only() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let learner = start(4, None).await;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", learner.addr))
        .expect("endpoint")
        .connect()
        .await
        .expect("connects");
    let mut client = ServerReflectionClient::new(channel);
    let mut replies = tokio::time::timeout(
        LIMIT,
        client.server_reflection_info(list_services(Some(TOKEN))),
    )
    .await
    .expect("in time")
    .expect("answers")
    .into_inner();
    let reply = replies
        .message()
        .await
        .expect("a reply")
        .expect("one message");
    match reply.message_response {
        Some(MessageResponse::ListServicesResponse(list)) => {
            let names: Vec<&str> = list.service.iter().map(|s| s.name.as_str()).collect();
            assert!(names.contains(&"rl.v1.ActorLearner"), "{names:?}");
        }
        other => panic!("not a service list: {other:?}"),
    }
    let status = client
        .server_reflection_info(list_services(None))
        .await
        .expect_err("no token");
    assert_eq!(status.code(), tonic::Code::Unauthenticated);
    learner.stop().await;
}

/// A real learner service and real acting loops (`actor::run`, `actors`
/// of them, `num_envs` tasks a round) on a queue of `queue` slots, and a
/// trainer that does what the real one does with the update replaced by a
/// wait: take `queue` tasks, "update" for `update`, publish the next
/// version. The update must outlast a round by far (else the weights move
/// while a round plays, whatever the pacing), so it lasts at least four
/// times what the first update's tasks took to come. Returns each trained task's
/// lag (versions between its weights and the trainer's).
async fn lags_under_a_slow_trainer(
    actors: usize,
    num_envs: usize,
    queue: usize,
    update: Duration,
) -> Vec<u64> {
    // RL²'s few ops a step keep rounds short beside other tests; the
    // pacing does not depend on the model.
    let model = ModelConfig::preset("rl2", 100).expect("preset");
    let agent = common::model::Agent::new(&model, tch::Device::Cpu, 3);
    let blob = learner::distributed::export_weights(&agent).expect("weights");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("binds");
    let addr = listener.local_addr().expect("addr").to_string();
    let (policy, policy_rx) = watch::channel(Arc::new(PolicySnapshot::new(1, blob.clone())));
    let (traj_tx, mut trajectories) = mpsc::channel::<Submitted>(queue);
    let (stop, stop_rx) = oneshot::channel::<()>();
    let cfg = ServiceConfig {
        latent_dim: model.encoder.latent as u32,
        actor_num_envs: num_envs as u32,
        model_config: model,
        ..config()
    };
    let server = tokio::spawn(serve(
        listener,
        cfg,
        Channels {
            policy: policy_rx,
            trajectories: traj_tx,
        },
        Arc::new(Metrics::new()),
        None,
        async {
            let _ = stop_rx.await;
        },
    ));
    let mut acting = Vec::new();
    for k in 0..actors {
        let args = <actor::Args as clap::Parser>::parse_from([
            "actor".to_owned(),
            "--learner-addr".to_owned(),
            format!("http://{addr}"),
            "--auth-token".to_owned(),
            TOKEN.to_owned(),
            "--num-envs".to_owned(),
            num_envs.to_string(),
            "--seed".to_owned(),
            (5 + k).to_string(),
            "--actor-id".to_owned(),
            format!("slow-trainer-{k}"),
        ]);
        let (actor_stop, actor_stop_rx) = oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            actor::run(args, async {
                let _ = actor_stop_rx.await;
            })
        });
        acting.push((actor_stop, thread));
    }
    let mut lags = Vec::new();
    let mut update = update;
    let started = Instant::now();
    for current in 1..=6u64 {
        for _ in 0..queue {
            let task = tokio::time::timeout(Duration::from_secs(60), trajectories.recv())
                .await
                .expect("a task in time")
                .expect("the queue is open");
            lags.push(current - task.trajectory.policy_version);
        }
        if current == 1 {
            // The first tasks took connecting and a whole round: on a busy
            // machine the update stretches to stay well past a round.
            update = update.max(4 * started.elapsed());
        }
        tokio::time::sleep(update).await;
        policy
            .send(Arc::new(PolicySnapshot::new(current + 1, blob.clone())))
            .expect("published");
    }
    for (actor_stop, thread) in acting {
        let _ = actor_stop.send(());
        tokio::task::spawn_blocking(move || thread.join())
            .await
            .expect("joins")
            .expect("the actor did not panic")
            .expect("the actor stopped cleanly");
    }
    let _ = stop.send(());
    tokio::time::timeout(LIMIT, server)
        .await
        .expect("stops in time")
        .expect("no panic")
        .expect("clean stop");
    lags
}

/// One actor, a trainer whose updates outlast a round, a queue of one
/// round: every task reaches the trainer at most one version after the
/// weights that played it. An actor that always plays its next round while
/// the last one waits for credits hands it tasks two versions old from the
/// third update on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_trainer_gets_tasks_played_by_the_weights_it_just_replaced() {
    let lags = lags_under_a_slow_trainer(1, 3, 3, Duration::from_millis(1500)).await;
    assert!(
        lags.iter().all(|&lag| lag <= 1),
        "tasks trained more than one version after the weights that played them: {lags:?}"
    );
}

/// Two actors of 4-task rounds sharing a queue of 4: each holds 2 credits,
/// and once the actors have measured that the trainer is the slow side (its
/// first three updates take the full rounds played before that), every task
/// reaches it at most one version after the weights that played it, because
/// each actor plays its share. Full rounds left half of each waiting in the
/// actor for the next update's credits: tasks two versions old at every
/// other update.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actors_sharing_a_slow_trainers_queue_play_no_more_than_it_takes() {
    let lags = lags_under_a_slow_trainer(2, 4, 4, Duration::from_secs(3)).await;
    assert!(
        lags[3 * 4..].iter().all(|&lag| lag <= 1),
        "from the fourth update on, tasks trained more than one version after the \
         weights that played them: {lags:?}"
    );
}

/// Two streams on a queue of 4: one sends a task whenever it holds a
/// credit, the other holds its credits and sends nothing. The idle one keeps
/// at most its share (2), so the busy one goes on getting credits; asking
/// each for `initial_credits` (16) let the idle stream gather every slot the
/// busy one freed, until it held all 4 and the busy one waited for ever.
#[tokio::test]
async fn an_idle_stream_holds_no_more_than_its_share_of_the_queue() {
    let mut learner = start(4, None).await;
    let (_busy_client, mut busy) = learner.stream("busy").await;
    let (_idle_client, idle) = learner.stream("idle").await;
    for _ in 0..24 {
        tokio::time::timeout(LIMIT, busy.send(sample(20, 1)))
            .await
            .expect("the busy stream gets a credit in time")
            .expect("sent");
        learner.trajectories.recv().await.expect("drains one");
    }
    tokio::time::sleep(QUIET).await;
    assert!(
        idle.credits() <= 2,
        "the idle stream holds {} of the 4 slots",
        idle.credits()
    );
    learner.stop().await;
}
