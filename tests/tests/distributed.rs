//! The real `learner` and `actor` binaries as child processes on loopback:
//! training across the wire, an actor killed and replaced, a learner
//! stopped with SIGTERM and resumed on the same port, and hostile requests
//! (no token, malformed, oversized, stale) while training goes on; and the
//! same two libraries in this one process, stopped by their shutdown futures.
//!
//! The binaries are (re)built once per test run with the same cargo and
//! target dir as this test (`cargo build -p learner -p actor`), because
//! `cargo test` builds the bins of the package under test only. Every
//! process is killed when its handle drops, every wait is bounded, and the
//! tests take turns (one lock): each starts libtorch processes, and the CI
//! machine has few cores.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{mpsc, Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use actor::client::{LearnerClient, OutcomeKind};
use common::model::{Agent, ModelConfig};
use common::rollout::TaskTrajectory;
use common::sampler::{Sampler, SeedStream};
use common::wire::pb;
use minigrid::lookup;

const ENV: &str = "MiniGrid-Empty-5x5-v0";
const TOKEN: &str = "it-secret";
/// A tiny run: 4 tasks per update, one epoch, evaluation of 2 tasks.
const TINY: &str = "[run]\nenv_id = \"MiniGrid-Empty-5x5-v0\"\ntotal_frames = 10000000\n\
[sampler]\nnum_envs = 4\ntasks_per_update = 4\n[ppo]\nminibatches = 1\nepochs = 1\n\
[eval]\nevery_updates = 3\ntasks = 2\n";

/// One distributed test at a time.
fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Paths of the freshly built `learner` and `actor`, of this test's own
/// profile (a release test run must not pick up stale release binaries).
fn binaries() -> &'static (PathBuf, PathBuf) {
    static BUILT: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut args = vec!["build", "--quiet", "-p", "learner", "-p", "actor"];
        if !cfg!(debug_assertions) {
            args.push("--release");
        }
        let status = Command::new(cargo)
            .args(&args)
            .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building learner and actor failed");
        (
            integration_tests::workspace_binary("learner"),
            integration_tests::workspace_binary("actor"),
        )
    })
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bimrl-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// A child process killed on drop, with its stdout lines collected.
struct Proc {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    new_line: mpsc::Receiver<String>,
    name: String,
}

impl Proc {
    fn spawn(bin: &Path, args: &[String], log: &Path, name: &str) -> Proc {
        let stderr = std::fs::File::create(log).expect("log file");
        let mut child = Command::new(bin)
            .args(args)
            .env("RUST_BACKTRACE", "0")
            .env("RUST_LOG", "info")
            .env_remove("BIMRL_AUTH_TOKEN")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(stderr))
            .spawn()
            .expect("spawns");
        let stdout = child.stdout.take().expect("stdout");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let (tx, new_line) = mpsc::channel();
        let sink = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                sink.lock().expect("lines").push(line.clone());
                let _ = tx.send(line);
            }
        });
        Proc {
            child,
            lines,
            new_line,
            name: name.to_owned(),
        }
    }

    /// The rest of the first stdout line starting with `prefix`.
    fn wait_line(&self, prefix: &str, limit: Duration) -> String {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(l) = self
                .lines
                .lock()
                .expect("lines")
                .iter()
                .find_map(|l| l.strip_prefix(prefix))
            {
                return l.trim().to_owned();
            }
            let left = deadline.saturating_duration_since(Instant::now());
            assert!(
                !left.is_zero(),
                "{}: no line {prefix:?} within {limit:?}",
                self.name
            );
            let _ = self
                .new_line
                .recv_timeout(left.min(Duration::from_millis(200)));
        }
    }

    fn signal(&self, sig: &str) {
        let status = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .expect("kill runs");
        assert!(status.success(), "kill {sig} {}", self.name);
    }

    fn wait_exit(&mut self, limit: Duration) -> ExitStatus {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "{} did not exit within {limit:?}",
                self.name
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A learner child with its gRPC and metrics ports.
struct LearnerProc {
    proc: Proc,
    port: u16,
    metrics_port: u16,
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {addr:?}"))
}

/// The learner's command line (without the program name) for the tiny run
/// in `dir` (its config written there, run dir `dir/run`); `rl2` unless
/// `extra` names a variant.
fn learner_args(dir: &Path, port: u16, extra: &[&str]) -> Vec<String> {
    let config = dir.join("tiny.toml");
    std::fs::write(&config, TINY).expect("config");
    let mut args: Vec<String> = [
        "--port",
        &port.to_string(),
        "--metrics-port",
        "0",
        "--config",
        &config.display().to_string(),
        "--run-dir",
        &dir.join("run").display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    if !extra.contains(&"--variant") {
        args.extend(["--variant".into(), "rl2".into()]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

/// The actor's command line (without the program name): id `tag`, and no
/// `--num-envs` (the learner's handshake gives TINY's 4).
fn actor_args(port: u16, extra: &[&str], tag: &str) -> Vec<String> {
    let mut args: Vec<String> = [
        "--learner-addr",
        &format!("http://127.0.0.1:{port}"),
        "--actor-id",
        tag,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn start_learner(dir: &Path, port: u16, extra: &[&str], tag: &str) -> LearnerProc {
    let args = learner_args(dir, port, extra);
    let proc = Proc::spawn(
        &binaries().0,
        &args,
        &dir.join(format!("learner-{tag}.log")),
        &format!("learner-{tag}"),
    );
    let port = port_of(&proc.wait_line("listening on ", Duration::from_secs(60)));
    let metrics_port = port_of(&proc.wait_line("metrics on ", Duration::from_secs(10)));
    LearnerProc {
        proc,
        port,
        metrics_port,
    }
}

fn start_actor(dir: &Path, port: u16, extra: &[&str], tag: &str) -> Proc {
    let args = actor_args(port, extra, tag);
    Proc::spawn(
        &binaries().1,
        &args,
        &dir.join(format!("actor-{tag}.log")),
        tag,
    )
}

/// `learner --describe | head -1` with the pipe already closed: the
/// learner exits with 141 (128 + SIGPIPE) and no panic, as a tool killed by
/// SIGPIPE would (Rust ignores SIGPIPE, and `println!` panics on EPIPE).
#[test]
fn a_closed_stdout_ends_the_learner_quietly() {
    let mut child = Command::new(&binaries().0)
        .args(["--describe", "--variant", "rl2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("learner starts");
    drop(child.stdout.take());
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut stderr)
        .expect("stderr readable");
    let status = child.wait().expect("learner exits");
    assert_eq!(status.code(), Some(141), "{status:?}; stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// Waits up to `limit` for `ok`, polling every 200 ms.
fn wait_for(limit: Duration, what: &str, ok: impl Fn() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < limit, "no {what} within {limit:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `learner::run` and `actor::run` on threads of this process, each stopped
/// by its shutdown future (a channel here, the signals in the binaries):
/// the actor returns Ok, the learner finishes its update, writes the final
/// checkpoint and returns Ok.
#[test]
fn learner_and_actor_run_in_process_and_stop_on_their_shutdown_futures() {
    use clap::Parser;
    let _turn = serial();
    let dir = scratch("in-process");
    let run_dir = dir.join("run");
    let args = learner_args(&dir, 0, &["--checkpoint-every", "0"]);
    // This run sizes its updates in frames: 4 tasks' horizons (4 x 100
    // steps each), in as many tasks as that takes.
    std::fs::write(
        dir.join("tiny.toml"),
        TINY.replace(
            "tasks_per_update = 4\n",
            "tasks_per_update = 4\nupdate_budget = \"frames\"\n",
        ),
    )
    .expect("config");
    let args = std::iter::once("learner".to_owned()).chain(args);
    let args = learner::Args::try_parse_from(args).expect("learner args");
    let (stop_learner, stopped) = tokio::sync::oneshot::channel::<()>();
    let learner = std::thread::spawn(move || {
        learner::run(args, async move {
            let _ = stopped.await;
        })
    });
    let addr_file = run_dir.join("learner.addr");
    wait_for(Duration::from_secs(60), "learner.addr", || {
        addr_file.exists()
    });
    let addr = std::fs::read_to_string(&addr_file).expect("learner.addr");
    let port = port_of(addr.trim());

    let args = std::iter::once("actor".to_owned()).chain(actor_args(port, &[], "in-process"));
    let args = actor::Args::try_parse_from(args).expect("actor args");
    let (stop_actor, stopped) = tokio::sync::oneshot::channel::<()>();
    let actor = std::thread::spawn(move || {
        actor::run(args, async move {
            let _ = stopped.await;
        })
    });
    // Two updates written to metrics.csv (its header is one line).
    let rows = || {
        std::fs::read_to_string(run_dir.join("metrics.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0)
    };
    wait_for(Duration::from_secs(120), "2 updates in metrics.csv", || {
        rows() >= 2
    });

    let _ = stop_actor.send(());
    let started = Instant::now();
    let acted = actor.join().expect("the actor thread panicked");
    assert!(acted.is_ok(), "actor: {acted:?}");
    assert!(
        started.elapsed() < Duration::from_secs(15),
        "actor took {:?}",
        started.elapsed()
    );
    let _ = stop_learner.send(());
    let trained = learner.join().expect("the learner thread panicked");
    assert!(trained.is_ok(), "learner: {trained:?}");
    let ckpts = learner::checkpoint::list(&run_dir);
    let (saved, path) = ckpts.last().cloned().expect("a final checkpoint");
    let meta = learner::checkpoint::read_meta(&path).expect("meta");
    assert!(
        saved >= 2 && meta.updates == saved && meta.frames > 0,
        "{meta:?}"
    );
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).expect("metrics.csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name| header.iter().position(|c| *c == name).expect("column");
    let (frames, tasks) = (col("frames"), col("tasks"));
    let mut before = 0.0;
    let mut total_tasks = 0.0;
    for line in lines {
        let cells: Vec<f64> = line
            .split(',')
            .map(|c| c.parse().unwrap_or(f64::NAN))
            .collect();
        assert!(
            cells[frames] - before >= 1600.0,
            "an update under 4 x 400 frames: {line}"
        );
        assert!(cells[tasks] >= 4.0, "{line}");
        before = cells[frames];
        total_tasks += cells[tasks];
    }
    assert_eq!(meta.tasks, Some(total_tasks as u64));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `GET /metrics` over a raw socket.
fn scrape(port: u16) -> String {
    let Ok(mut stream) = std::net::TcpStream::connect(("127.0.0.1", port)) else {
        return String::new();
    };
    let _ = stream.set_read_timeout(Some(Duration::from_secs(5)));
    let _ = stream.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");
    let mut text = String::new();
    let _ = stream.read_to_string(&mut text);
    text
}

/// The value of the sample `name` (with labels, exactly) in an exposition.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines().find_map(|l| {
        let rest = l.strip_prefix(name)?.strip_prefix(' ')?;
        match rest.trim() {
            "NaN" => Some(f64::NAN),
            v => v.parse().ok(),
        }
    })
}

/// Polls the metrics until `ok` holds; returns that scrape.
fn wait_metrics(port: u16, limit: Duration, what: &str, ok: impl Fn(&str) -> bool) -> String {
    let deadline = Instant::now() + limit;
    loop {
        let text = scrape(port);
        if ok(&text) {
            return text;
        }
        assert!(
            Instant::now() < deadline,
            "{what} not reached within {limit:?}; last scrape:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(250));
    }
}

fn version(text: &str) -> f64 {
    metric(text, "bimrl_policy_version").unwrap_or(-1.0)
}

#[test]
fn an_actor_trains_the_learner_and_a_killed_actor_is_replaced() {
    let _turn = serial();
    let dir = scratch("train");
    let learner = start_learner(&dir, 0, &[], "a");
    let actor_a = start_actor(&dir, learner.port, &[], "actor-a");
    let text = wait_metrics(
        learner.metrics_port,
        Duration::from_secs(90),
        "version 3",
        |t| version(t) >= 3.0,
    );
    assert!(
        metric(&text, "bimrl_frames_total").unwrap_or(0.0) > 0.0,
        "{text}"
    );
    assert!(
        metric(&text, "bimrl_updates_total").unwrap_or(0.0) >= 3.0,
        "{text}"
    );
    assert_eq!(metric(&text, "bimrl_actors_connected"), Some(1.0), "{text}");
    for loss in ["total", "policy", "value", "entropy"] {
        let v = metric(&text, &format!("bimrl_loss{{name=\"{loss}\"}}"));
        assert!(v.is_some_and(f64::is_finite), "loss {loss} = {v:?}\n{text}");
    }
    let share = metric(&text, "bimrl_learner_time_share{section=\"update\"}");
    assert!(share.is_some_and(|s| s > 0.0 && s <= 1.0), "{share:?}");
    // Without --num-envs the actor plays rounds of the learner config's
    // sampler.num_envs, which the handshake carries.
    let log = std::fs::read_to_string(dir.join("actor-actor-a.log")).expect("actor log");
    let acting = log
        .lines()
        .find(|l| l.contains(" acting "))
        .unwrap_or_else(|| panic!("no acting line in\n{log}"));
    assert!(acting.contains("num_envs=4"), "{acting}");

    // SIGKILL mid-task: the learner notices, keeps serving, and a new actor
    // takes over.
    drop(actor_a);
    let text = wait_metrics(
        learner.metrics_port,
        Duration::from_secs(30),
        "no actor connected",
        |t| metric(t, "bimrl_actors_connected") == Some(0.0),
    );
    let before = version(&text);
    let _actor_b = start_actor(&dir, learner.port, &[], "actor-b");
    let text = wait_metrics(
        learner.metrics_port,
        Duration::from_secs(60),
        "two more versions",
        |t| version(t) >= before + 2.0,
    );
    assert_eq!(metric(&text, "bimrl_actors_connected"), Some(1.0), "{text}");
    assert_eq!(metric(&text, "bimrl_handshakes_total"), Some(2.0), "{text}");
    // Progress lines are printed per update (stdout is not a terminal).
    learner.proc.wait_line("update ", Duration::from_secs(1));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_sigtermed_learner_checkpoints_and_resumes_and_its_actor_reconnects() {
    let _turn = serial();
    let dir = scratch("resume");
    let mut learner = start_learner(&dir, 0, &["--checkpoint-every", "0"], "first");
    let port = learner.port;
    let _actor = start_actor(&dir, port, &[], "actor-r");
    wait_metrics(
        learner.metrics_port,
        Duration::from_secs(90),
        "version 2",
        |t| version(t) >= 2.0,
    );
    learner.proc.signal("-TERM");
    let status = learner.proc.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "learner exit status {status:?}");
    let ckpts = learner::checkpoint::list(&dir.join("run"));
    let (saved, path) = ckpts.last().cloned().expect("a final checkpoint");
    let meta = learner::checkpoint::read_meta(&path).expect("meta");
    assert!(
        saved >= 2 && meta.updates == saved && meta.frames > 0,
        "{meta:?}"
    );

    // Same port, --resume: the actor finds it again by itself.
    let learner = start_learner(&dir, port, &["--resume"], "second");
    assert_eq!(learner.port, port);
    learner.proc.wait_line(
        &format!("resumed from {}", path.display()),
        Duration::from_secs(5),
    );
    let text = wait_metrics(
        learner.metrics_port,
        Duration::from_secs(90),
        "newer versions after resuming",
        |t| version(t) >= saved as f64 + 2.0,
    );
    assert_eq!(metric(&text, "bimrl_actors_connected"), Some(1.0), "{text}");
    let frames = metric(&text, "bimrl_frames_total").unwrap_or(0.0);
    assert!(frames > meta.frames as f64, "{frames} <= {}", meta.frames);
    assert!(metric(&text, "bimrl_updates_total").unwrap_or(0.0) >= saved as f64 + 2.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `learner --in-process` stopped by SIGTERM: it finishes the update in
/// progress, writes a checkpoint although its schedule writes none, and
/// exits 0; `--resume` goes on from that update, and SIGINT stops it the
/// same way (the binary's signals reach the synchronous trainer).
#[test]
fn an_in_process_run_stops_on_a_signal_with_a_checkpoint_and_resumes() {
    let _turn = serial();
    let dir = scratch("in-process-stop");
    let config = dir.join("tiny.toml");
    std::fs::write(&config, TINY).expect("config");
    let run = dir.join("run");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = [
            "--in-process",
            "--variant",
            "rl2",
            "--checkpoint-every",
            "0",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend([
            "--config".into(),
            config.display().to_string(),
            "--run-dir".into(),
            run.display().to_string(),
        ]);
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let last_checkpoint = || {
        let (saved, path) = learner::checkpoint::list(&run)
            .last()
            .cloned()
            .expect("a checkpoint");
        let meta = learner::checkpoint::read_meta(&path).expect("meta");
        assert_eq!(meta.updates, saved, "{meta:?}");
        (saved, path)
    };
    let mut first = Proc::spawn(&binaries().0, &args(&[]), &dir.join("first.log"), "first");
    first.wait_line("update     2 ", Duration::from_secs(120));
    assert!(
        learner::checkpoint::list(&run).is_empty(),
        "none on schedule"
    );
    first.signal("-TERM");
    let status = first.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "exit status {status:?}");
    first.wait_line("stopped: ", Duration::from_secs(1));
    let (saved, path) = last_checkpoint();
    assert!(saved >= 2, "checkpoint at update {saved}");
    assert!(!run.join("final_eval.csv").exists());

    let mut second = Proc::spawn(
        &binaries().0,
        &args(&["--resume"]),
        &dir.join("second.log"),
        "second",
    );
    second.wait_line(
        &format!("resumed from {}", path.display()),
        Duration::from_secs(30),
    );
    second.wait_line(
        &format!("update {:>5} ", saved + 1),
        Duration::from_secs(120),
    );
    second.signal("-INT");
    assert!(second.wait_exit(Duration::from_secs(60)).success());
    second.wait_line("stopped: ", Duration::from_secs(1));
    let (resaved, _) = last_checkpoint();
    assert!(resaved > saved, "{resaved} <= {saved}");
    let _ = std::fs::remove_dir_all(&dir);
}

async fn next_outcome(sender: &mut actor::client::TrajectorySender) -> actor::client::Outcome {
    tokio::time::timeout(Duration::from_secs(10), sender.next_outcome())
        .await
        .expect("an outcome in time")
        .expect("an outcome")
}

/// One real task of the tiny run, acted by a fresh RL² model.
fn real_task(version: u64) -> TaskTrajectory {
    let spec = lookup(ENV).expect("env");
    let cfg = ModelConfig::preset("rl2", i64::from(spec.max_steps)).expect("preset");
    let agent = Agent::new(&cfg, tch::Device::Cpu, 5);
    let mut sampler = Sampler::new(
        &agent.model,
        spec,
        4,
        1,
        SeedStream::training(123, 1 << 24),
        tch::Device::Cpu,
    );
    let mut tasks = Vec::new();
    sampler
        .run_round(&agent.model, version, 1, |t| tasks.push(t))
        .expect("round");
    tasks.pop().expect("one task")
}

#[test]
fn unauthenticated_malformed_oversized_and_stale_requests_are_refused_while_training_goes_on() {
    let _turn = serial();
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
        .block_on(hostile_requests());
}

/// The body of the test above (async: the raw clients are tonic's).
async fn hostile_requests() {
    let dir = scratch("hostile");
    let learner = start_learner(
        &dir,
        0,
        &["--auth-token", TOKEN, "--max-policy-lag", "0"],
        "h",
    );
    let _actor = start_actor(&dir, learner.port, &["--auth-token", TOKEN], "actor-h");
    let mp = learner.metrics_port;
    let wait = |limit, what: &'static str, ok: fn(&str) -> bool| {
        tokio::task::spawn_blocking(move || wait_metrics(mp, limit, what, ok))
    };
    wait(Duration::from_secs(90), "version 1", |t| version(t) >= 1.0)
        .await
        .expect("joined");
    let addr = format!("http://127.0.0.1:{}", learner.port);

    // No token, a wrong token: UNAUTHENTICATED, and fatal for the client.
    for token in [None, Some("wrong")] {
        let mut client = LearnerClient::connect(&addr, token, None)
            .await
            .expect("dials");
        let err = client.handshake("intruder", 1).await.expect_err("refused");
        assert!(err.is_fatal(), "{err}");
        assert!(
            matches!(&err, actor::client::ClientError::Rpc { status, .. }
                if status.code() == tonic::Code::Unauthenticated),
            "{err}"
        );
    }

    let mut client = LearnerClient::connect(&addr, Some(TOKEN), None)
        .await
        .expect("dials");
    client.handshake("raw", 7).await.expect("handshake");
    let mut sender = client.open_trajectories("raw", 7).await.expect("stream");
    // Malformed: one latent-noise float short.
    let mut bad = real_task(0);
    bad.latent_noise.pop();
    sender.send(bad).await.expect("sent");
    let outcome = next_outcome(&mut sender).await;
    assert_eq!(outcome.kind, OutcomeKind::Rejected, "{}", outcome.reason);

    // Stale: acted by version 0 while the learner is past it (lag 0).
    sender.send(real_task(0)).await.expect("sent");
    let outcome = next_outcome(&mut sender).await;
    assert_eq!(outcome.kind, OutcomeKind::Stale, "{}", outcome.reason);

    // Oversized: a 9 MiB message straight through the generated client.
    let channel = tonic::transport::Endpoint::from_shared(addr.clone())
        .expect("uri")
        .connect()
        .await
        .expect("dials");
    let mut raw = pb::actor_learner_client::ActorLearnerClient::new(channel)
        .max_encoding_message_size(64 << 20);
    let mut huge = pb::Trajectory::from(real_task(0));
    huge.images = vec![0u8; 9 << 20].into();
    let msg = pb::TrajectoryMessage {
        actor_id: "raw".into(),
        incarnation: 7,
        sequence: 0,
        trajectory: Some(huge),
    };
    let mut request = tonic::Request::new(tokio_stream::iter(vec![msg]));
    request.metadata_mut().insert(
        "authorization",
        format!("Bearer {TOKEN}").parse().expect("ascii"),
    );
    let status = match raw.stream_trajectories(request).await {
        Err(status) => status,
        Ok(response) => {
            // Credit grants may come first; the stream must end in an error.
            let mut acks = response.into_inner();
            loop {
                match tokio::time::timeout(Duration::from_secs(10), acks.message())
                    .await
                    .expect("the learner answers in time")
                {
                    Ok(Some(_grant)) => continue,
                    Ok(None) => panic!("the oversized message was not refused"),
                    Err(status) => break status,
                }
            }
        }
    };
    assert!(
        matches!(
            status.code(),
            tonic::Code::ResourceExhausted | tonic::Code::OutOfRange | tonic::Code::Internal
        ),
        "{status:?}"
    );

    let text = wait(Duration::from_secs(20), "counted", |t| {
        metric(t, "bimrl_trajectories_stale_total").unwrap_or(0.0) > 0.0
            && metric(t, "bimrl_trajectories_rejected_total{reason=\"length\"}").unwrap_or(0.0)
                > 0.0
    })
    .await
    .expect("joined");
    // Training goes on.
    let now = version(&text);
    let mp2 = learner.metrics_port;
    tokio::task::spawn_blocking(move || {
        wait_metrics(mp2, Duration::from_secs(60), "two more versions", |t| {
            version(t) >= now + 2.0
        })
    })
    .await
    .expect("joined");
    drop(learner);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_full_bimrl_model_trains_across_the_wire() {
    let _turn = serial();
    let dir = scratch("bimrl");
    let learner = start_learner(&dir, 0, &["--variant", "bimrl"], "b");
    let _actor = start_actor(&dir, learner.port, &[], "actor-bimrl");
    let text = wait_metrics(
        learner.metrics_port,
        Duration::from_secs(150),
        "one bimrl update",
        |t| version(t) >= 1.0,
    );
    for loss in ["total", "elbo_state", "memory_retrieval"] {
        let v = metric(&text, &format!("bimrl_loss{{name=\"{loss}\"}}"));
        assert!(v.is_some_and(f64::is_finite), "loss {loss} = {v:?}\n{text}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A study spec of RL² on Empty-5x5, seeds 1 and 2, tiny updates, a
/// checkpoint and an evaluation of 2 tasks after every update.
fn tiny_study(name: &str, frames: u64, final_tasks: usize) -> String {
    format!(
        "name = \"{name}\"\nout_dir = \"runs\"\nframes = {frames}\neval_tasks = 2\n\
         final_tasks = {final_tasks}\neval_every_updates = 1\ncheckpoint_every = 1\n\
         [[group]]\ntasks = [\"{ENV}\"]\nvariants = [\"rl2\"]\nseeds = [1, 2]\n\
         [overrides.sampler]\nnum_envs = 4\ntasks_per_update = 4\n\
         [overrides.ppo]\nminibatches = 1\nepochs = 1\n"
    )
}

/// Two studies over the same runs: a run another process locked after this
/// study started is left to it (not trained twice in one dir), and the study
/// ends when its own runs do.
#[test]
fn a_study_leaves_a_run_another_process_took_meanwhile() {
    let _turn = serial();
    let dir = scratch("study-busy");
    let spec = dir.join("study.toml");
    std::fs::write(&spec, tiny_study("busy", 1500, 2)).expect("spec");
    let run_dir = |seed: u32| dir.join(format!("runs/{ENV}/rl2/seed-{seed}"));
    let mut study = Proc::spawn(
        &binaries().0,
        &[
            "study".to_owned(),
            spec.display().to_string(),
            "--jobs".to_owned(),
            "1".to_owned(),
            "--table-every".to_owned(),
            "1".to_owned(),
        ],
        &dir.join("study.log"),
        "study",
    );
    study.wait_line("study \"busy\": 2 runs (0 done)", Duration::from_secs(30));
    // Seed 1 runs (one job); "another study" (this live test process) takes
    // seed 2 before seed 1 is done.
    assert!(!run_dir(1).join("final_eval.csv").exists(), "too quick");
    std::fs::create_dir_all(run_dir(2)).expect("dir");
    std::fs::write(
        run_dir(2).join("train.lock"),
        format!("{}\n", std::process::id()),
    )
    .expect("lock");
    let status = study.wait_exit(Duration::from_secs(300));
    assert!(status.success(), "{status:?}");
    assert!(run_dir(1).join("final_eval.csv").is_file());
    assert!(
        !run_dir(2).join("train.log").exists(),
        "seed 2 was started beside its owner"
    );
    // The final table names the owner.
    let pid = format!("pid {}", std::process::id());
    let lines = study.lines.lock().expect("lines").clone();
    assert!(
        lines
            .iter()
            .any(|l| l.contains("rl2 s2") && l.contains(&pid)),
        "{lines:#?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `learner report SPEC --page DIR/results.md`; returns the page.
fn report_page(dir: &Path, spec: &Path) -> String {
    let page = dir.join("results.md");
    let mut report = Proc::spawn(
        &binaries().0,
        &[
            "report".to_owned(),
            spec.display().to_string(),
            "--page".to_owned(),
            page.display().to_string(),
        ],
        &dir.join("report.log"),
        "report",
    );
    assert!(report.wait_exit(Duration::from_secs(60)).success());
    std::fs::read_to_string(&page).expect("page")
}

/// Column `col` of a run's `metrics.csv` (0 = frames, 1 = updates).
fn metrics_column<T: std::str::FromStr>(run: &Path, col: usize) -> Vec<T>
where
    T::Err: std::fmt::Debug,
{
    let csv = std::fs::read_to_string(run.join("metrics.csv")).expect("metrics");
    csv.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .nth(col)
                .expect("column")
                .parse()
                .expect("a number")
        })
        .collect()
}

/// The index of `name` in a run's `metrics.csv` header.
fn metrics_index(run: &Path, name: &str) -> usize {
    let csv = std::fs::read_to_string(run.join("metrics.csv")).expect("metrics");
    let header = csv.lines().next().expect("header");
    header
        .split(',')
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no column {name} in {header}"))
}

/// Pids of the live processes whose command line holds `needle`.
fn pids_with(needle: &str) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|c| String::from_utf8_lossy(&c).contains(needle))
        })
        .collect()
}

/// A study group with `actors = 1` trains through a learner and an actor
/// over gRPC: killed with SIGKILL, the study's learner checkpoints and both
/// exit by themselves; started again it resumes the run, finishes it, stops
/// the actor, and the report names the method. The group's
/// `max_policy_lag = 0` reaches the learner: every task it trained on was
/// acted by the weights it trained (lag 0 in every update's row).
#[test]
fn a_study_trains_a_run_through_a_learner_and_an_actor() {
    let _turn = serial();
    let dir = scratch("study-grpc");
    let spec = dir.join("study.toml");
    let text = tiny_study("grpc", 10_000, 2).replace(
        "seeds = [1, 2]",
        "seeds = [1]\nactors = 1\nmax_policy_lag = 0",
    );
    std::fs::write(&spec, text).expect("spec");
    let run = dir.join(format!("runs/{ENV}/rl2-grpc-1actor-lag0/seed-1"));
    let actor_id = "study-Empty-5x5-v0-rl2-grpc-1actor-lag0-s1-1";
    let args = vec![
        "study".to_owned(),
        spec.display().to_string(),
        "--table-every".to_owned(),
        "1".to_owned(),
    ];
    let mut first = Proc::spawn(&binaries().0, &args, &dir.join("study-1.log"), "study-1");
    first.wait_line("study \"grpc\": 1 runs (0 done)", Duration::from_secs(30));
    wait_for(Duration::from_secs(300), "a checkpoint", || {
        run.join("ckpt-1/meta.json").is_file()
    });
    assert!(!run.join("final_eval.csv").exists(), "finished too early");
    let learner_pid: u32 = std::fs::read_to_string(run.join("train.lock"))
        .expect("lock")
        .trim()
        .parse()
        .expect("pid");
    assert_eq!(pids_with(actor_id).len(), 1, "one actor");
    first.signal("-KILL");
    let _ = first.wait_exit(Duration::from_secs(10));
    wait_for(Duration::from_secs(120), "the orphans to exit", || {
        !Path::new(&format!("/proc/{learner_pid}")).exists() && pids_with(actor_id).is_empty()
    });
    let log = std::fs::read_to_string(run.join("train.log")).expect("log");
    assert!(
        log.contains("has exited: finishing the current update"),
        "{log}"
    );
    let mut second = Proc::spawn(&binaries().0, &args, &dir.join("study-2.log"), "study-2");
    let status = second.wait_exit(Duration::from_secs(600));
    assert!(status.success(), "the resumed study finishes");
    assert!(run.join("final_eval.csv").is_file());
    let log = std::fs::read_to_string(run.join("train.log")).expect("log");
    assert!(log.contains("resumed from"), "{log}");
    let actor_log = std::fs::read_to_string(run.join("actor-1.log")).expect("actor log");
    assert!(
        actor_log.contains("connected to the learner"),
        "{actor_log}"
    );
    let frames: Vec<u64> = metrics_column(&run, 0);
    assert!(frames.windows(2).all(|w| w[0] < w[1]), "{frames:?}");
    let updates: Vec<u64> = metrics_column(&run, 1);
    let want: Vec<u64> = (1..=updates.len() as u64).collect();
    assert_eq!(updates, want, "one row per update across the resume");
    assert!(frames.last().is_some_and(|&f| f >= 10_000), "{frames:?}");
    let lag: Vec<f64> = metrics_column(&run, metrics_index(&run, "policy_lag_max"));
    assert!(
        lag.iter().all(|&l| l == 0.0),
        "trained on stale tasks: {lag:?}"
    );
    assert!(pids_with(actor_id).is_empty(), "the actor outlived its run");
    let md = report_page(&dir, &spec);
    assert!(
        md.lines()
            .any(|l| l.starts_with("| rl2-grpc-1actor-lag0 | 1 (1) |")),
        "no finished distributed row in\n{md}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tiny study of 2 runs: interrupted with SIGTERM once both have a
/// checkpoint, started again (they resume, finish, and their CSVs hold one
/// row per update), started a third time (nothing left to run), reported.
#[test]
fn a_study_survives_interruption_resumes_and_reports() {
    let _turn = serial();
    let dir = scratch("study");
    let spec = dir.join("study.toml");
    std::fs::write(&spec, tiny_study("tiny", 6000, 4)).expect("spec");
    let run_dir = |seed: u32| dir.join(format!("runs/{ENV}/rl2/seed-{seed}"));
    let args = |extra: &[&str]| -> Vec<String> {
        let mut a = vec!["study".to_owned(), spec.display().to_string()];
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let mut first = Proc::spawn(
        &binaries().0,
        &args(&["--jobs", "2", "--table-every", "1"]),
        &dir.join("study-1.log"),
        "study-1",
    );
    first.wait_line("study \"tiny\": 2 runs (0 done)", Duration::from_secs(30));
    let deadline = Instant::now() + Duration::from_secs(300);
    while !(1..=2).all(|s| run_dir(s).join("ckpt-1/meta.json").is_file()) {
        assert!(Instant::now() < deadline, "no checkpoints within 300 s");
        std::thread::sleep(Duration::from_millis(200));
    }
    first.signal("-TERM");
    let status = first.wait_exit(Duration::from_secs(60));
    assert!(!status.success(), "an interrupted study reports it");
    for s in 1..=2 {
        assert!(
            !run_dir(s).join("train.lock").exists(),
            "seed {s}: lock left"
        );
        assert!(
            !run_dir(s).join("final_eval.csv").exists(),
            "seed {s} finished too early"
        );
        // SIGTERMed, not killed: the run checkpointed on its way out.
        let log = std::fs::read_to_string(run_dir(s).join("train.log")).expect("log");
        assert!(
            log.contains("stop requested: checkpointing"),
            "seed {s}:\n{log}"
        );
    }
    let mut second = Proc::spawn(
        &binaries().0,
        &args(&["--table-every", "5"]),
        &dir.join("study-2.log"),
        "study-2",
    );
    let status = second.wait_exit(Duration::from_secs(600));
    assert!(status.success(), "the resumed study finishes");
    for s in 1..=2 {
        let d = run_dir(s);
        assert!(d.join("final_eval.csv").is_file(), "seed {s} not done");
        let log = std::fs::read_to_string(d.join("train.log")).expect("log");
        assert!(
            log.contains("resumed from"),
            "seed {s} did not resume:\n{log}"
        );
        let updates: Vec<u64> = metrics_column(&d, 1);
        let want: Vec<u64> = (1..=updates.len() as u64).collect();
        assert_eq!(updates, want, "seed {s}: one row per update");
        let cfg = std::fs::read_to_string(d.join("config.toml")).expect("config");
        assert!(cfg.contains(&format!("seed = {s}")), "seed {s}: {cfg}");
        // One builds.csv row per trainer process: the start and the resume.
        let builds = std::fs::read_to_string(d.join("builds.csv")).expect("builds.csv");
        let rows: Vec<Vec<&str>> = builds
            .lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect();
        assert_eq!(rows.len(), 2, "seed {s}: {builds}");
        assert_eq!(rows[0][1], "0", "seed {s}: {builds}");
        assert!(rows[1][1].parse::<u64>().expect("updates") >= 1, "{builds}");
        assert!(
            !rows[0][2].is_empty() && rows[0][2] == rows[1][2],
            "{builds}"
        );
    }
    let commit = std::fs::read_to_string(run_dir(1).join("builds.csv")).expect("builds.csv");
    let commit = commit
        .lines()
        .nth(1)
        .and_then(|l| l.split(',').nth(2))
        .expect("commit");
    let mut third = Proc::spawn(
        &binaries().0,
        &args(&[]),
        &dir.join("study-3.log"),
        "study-3",
    );
    third.wait_line("study \"tiny\": 2 runs (2 done)", Duration::from_secs(30));
    assert!(third.wait_exit(Duration::from_secs(30)).success());
    let md = report_page(&dir, &spec);
    let row = md
        .lines()
        .find(|l| l.starts_with("| rl2 | 2 (2) |"))
        .unwrap_or_else(|| panic!("no finished rl2 row in\n{md}"));
    assert!(row.contains("| 4 |"), "4 final tasks: {row}");
    assert!(
        md.contains(&format!("built from `{commit}` (2 runs)")),
        "the runs' commit on the page:\n{md}"
    );
    assert!(dir.join("runs/empty-5x5-v0-methods.png").is_file());
    assert!(dir.join("runs/empty-5x5-v0-adaptation.png").is_file());
    // A bad spec is refused before anything starts, naming the field.
    std::fs::write(&spec, "name = \"x\"\nout_dir = \"r2\"\nframes = 10\n[[group]]\ntasks = [\"MiniGrid-Nope-v0\"]\nvariants = [\"rl2\"]\nseeds = [1]\n").expect("spec");
    let mut bad = Proc::spawn(
        &binaries().0,
        &args(&[]),
        &dir.join("study-bad.log"),
        "study-bad",
    );
    assert!(!bad.wait_exit(Duration::from_secs(30)).success());
    let err = std::fs::read_to_string(dir.join("study-bad.log")).expect("log");
    assert!(err.contains("group[0].tasks[0]"), "{err}");
    assert!(!dir.join("r2").exists(), "nothing started");
    std::fs::remove_dir_all(&dir).ok();
}
