//! The learner's metrics: a small thread-safe registry the trainer and the
//! gRPC service write into, and a tiny HTTP/1.1 server that exposes it in
//! the Prometheus text format at `GET /metrics`.
//!
//! The metric names are the project's one documented list (style rule 8):
//!
//! | name | type | meaning |
//! |---|---|---|
//! | `bimrl_frames_total` | counter | env steps trained on |
//! | `bimrl_updates_total` | counter | optimiser updates (policy versions published) |
//! | `bimrl_policy_version` | gauge | newest policy version |
//! | `bimrl_learner_fps` | gauge | env steps trained on per second, as the trainer measures it |
//! | `bimrl_loss{name}` | gauge | latest value of each loss term, named by the trainer |
//! | `bimrl_eval_return{episode}` | gauge | mean evaluation return of episode 1..=N of a task |
//! | `bimrl_learner_time_share{section}` | gauge | fraction of the trainer thread's wall time spent in `update`, `publish` (weights export + broadcast), `receive` (dequeuing trajectories: transport and waiting for actors), `eval` (the run recorder after each update: held-out evaluations, the CSV row, periodic checkpoints), `checkpoint` (the last checkpoint and the final evaluation when training stops) |
//! | `bimrl_trajectories_received_total` | counter | trajectory messages received (any outcome) |
//! | `bimrl_trajectories_accepted_total` | counter | trajectories queued for training |
//! | `bimrl_trajectories_rejected_total{reason}` | counter | malformed trajectories, by fixed reason label |
//! | `bimrl_trajectories_stale_total` | counter | trajectories outside the policy-lag window (at arrival or when the trainer takes them) |
//! | `bimrl_actors_connected` | gauge | actor incarnations registered by a handshake and not yet gone |
//! | `bimrl_handshakes_total` | counter | handshakes answered |
//! | `bimrl_actors_refused_total` | counter | handshakes refused because `--max-actors` actors were registered |
//! | `bimrl_connections_refused_total` | counter | TCP connections closed on accept because `--max-connections` were open |
//! | `bimrl_weight_fetches_total` | counter | `GetWeights` calls served |
//! | `bimrl_updates_skipped_total{reason}` | counter | optimiser steps skipped for a non-finite `loss` or `gradient` (`module gradient`: some modules sat a step out) |
//! | `bimrl_checkpoint_failures_total` | counter | periodic checkpoints that could not be written (training went on; older checkpoints stay) |
//! | `bimrl_policy_lag` | histogram | versions between the weights that acted a task and the learner's when it trained on it, per trained task |
//! | `bimrl_diagnostic{name}` | gauge | the latest update's diagnostics, named as the `metrics.csv` columns (`trainer::STAT_COLUMNS`): `bonus_mean`, `bonus_share`, `hebb_w_max_abs`, `hebb_w_norm`, `hebb_attention`, `hebb_meta_a_norm`, `hebb_meta_b_norm`, `belief_kl_ep1`…`belief_kl_ep4`, `policy_lag_min/mean/max`, `clipfrac_lag0`…`clipfrac_lag4plus`, `behaviour_weight_mean`, `behaviour_weight_truncated`, `lr_policy`, `lr_model`, `lr_hebb`, `updates_skipped`, `share_*` (each loss term's share of the total) |
//!
//! Nothing here blocks for long: counters are atomics, labelled families sit
//! behind a `Mutex` held only to insert or read a value, so the trainer's std
//! thread and the tokio tasks share one `Arc<Metrics>`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;

/// A float gauge stored as its bit pattern, so it can be set without a lock.
#[derive(Debug, Default)]
struct AtomicF64(AtomicU64);

impl AtomicF64 {
    fn set(&self, value: f64) {
        self.0.store(value.to_bits(), Ordering::Relaxed);
    }

    fn get(&self) -> f64 {
        f64::from_bits(self.0.load(Ordering::Relaxed))
    }
}

/// Every metric of the learner (see the module doc for the list).
#[derive(Debug, Default)]
pub struct Metrics {
    frames_total: AtomicU64,
    updates_total: AtomicU64,
    policy_version: AtomicU64,
    learner_fps: AtomicF64,
    losses: Mutex<BTreeMap<String, f64>>,
    eval_returns: Mutex<BTreeMap<u32, f64>>,
    time_share: Mutex<BTreeMap<&'static str, f64>>,
    received_total: AtomicU64,
    accepted_total: AtomicU64,
    rejected_total: Mutex<BTreeMap<&'static str, u64>>,
    stale_total: AtomicU64,
    actors_connected: AtomicU64,
    handshakes_total: AtomicU64,
    actors_refused_total: AtomicU64,
    connections_refused_total: AtomicU64,
    weight_fetches_total: AtomicU64,
    updates_skipped: Mutex<BTreeMap<&'static str, u64>>,
    checkpoint_failures: AtomicU64,
    diagnostics: Mutex<BTreeMap<&'static str, f64>>,
    policy_lag: Mutex<LagHistogram>,
}

/// Upper bounds of the `bimrl_policy_lag` buckets (versions).
const LAG_BOUNDS: [u64; 7] = [0, 1, 2, 3, 4, 8, 16];

/// A cumulative histogram of policy lags.
#[derive(Debug, Default)]
struct LagHistogram {
    /// Observations ≤ each bound of [`LAG_BOUNDS`].
    buckets: [u64; LAG_BOUNDS.len()],
    count: u64,
    sum: u64,
}

/// Locks a metrics map; a panic elsewhere while it was held left at worst a
/// half-written number, which is no reason to stop reporting.
fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Metrics {
    /// An empty registry (every counter 0).
    pub fn new() -> Metrics {
        Metrics::default()
    }

    // ---- written by the trainer ----

    /// Adds `n` env steps trained on.
    pub fn add_frames(&self, n: u64) {
        self.frames_total.fetch_add(n, Ordering::Relaxed);
    }

    /// Counts one optimiser update.
    pub fn inc_updates(&self) {
        self.updates_total.fetch_add(1, Ordering::Relaxed);
    }

    /// Sets the newest policy version.
    pub fn set_version(&self, version: u64) {
        self.policy_version.store(version, Ordering::Relaxed);
    }

    /// Sets the trainer's measured throughput (env steps per second).
    pub fn set_fps(&self, fps: f64) {
        self.learner_fps.set(fps);
    }

    /// Sets the latest value of the loss term `name` (e.g. `"policy"`,
    /// `"value"`, `"kl"`); the trainer owns the set of names.
    pub fn set_loss(&self, name: &str, value: f64) {
        let mut losses = lock(&self.losses);
        match losses.get_mut(name) {
            Some(slot) => *slot = value,
            None => {
                losses.insert(name.to_owned(), value);
            }
        }
    }

    /// Sets the mean evaluation return of `episode` (1-based) of a task.
    pub fn set_eval_return(&self, episode: u32, value: f64) {
        lock(&self.eval_returns).insert(episode, value);
    }

    /// Sets the fraction of the trainer's wall time spent in `section`
    /// (a fixed label: `update`, `publish`, `receive`, `eval`, `checkpoint`).
    pub fn set_time_share(&self, section: &'static str, fraction: f64) {
        lock(&self.time_share).insert(section, fraction);
    }

    /// Counts `n` optimiser steps skipped for `reason` (`loss`, `gradient`).
    pub fn add_updates_skipped(&self, reason: &'static str, n: u64) {
        if n > 0 {
            *lock(&self.updates_skipped).entry(reason).or_insert(0) += n;
        }
    }

    /// Sets the count of checkpoints that could not be written.
    pub fn set_checkpoint_failures(&self, n: u64) {
        self.checkpoint_failures.store(n, Ordering::Relaxed);
    }

    /// Sets the diagnostic `name` (a `metrics.csv` column name).
    pub fn set_diagnostic(&self, name: &'static str, value: f64) {
        lock(&self.diagnostics).insert(name, value);
    }

    /// Records the policy lag of one trained task.
    pub fn observe_policy_lag(&self, lag: u64) {
        let mut h = lock(&self.policy_lag);
        for (bucket, bound) in h.buckets.iter_mut().zip(LAG_BOUNDS) {
            if lag <= bound {
                *bucket += 1;
            }
        }
        h.count += 1;
        h.sum += lag;
    }

    // ---- written by the service ----

    /// Counts one trajectory message received, whatever its outcome.
    pub fn inc_received(&self) {
        self.received_total.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one trajectory queued for training.
    pub fn inc_accepted(&self) {
        self.accepted_total.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one malformed trajectory under a fixed `reason` label.
    pub fn inc_rejected(&self, reason: &'static str) {
        *lock(&self.rejected_total).entry(reason).or_insert(0) += 1;
    }

    /// Counts one trajectory outside the policy-lag window.
    pub fn inc_stale(&self) {
        self.stale_total.fetch_add(1, Ordering::Relaxed);
    }

    /// Sets the number of connected actor incarnations.
    pub fn set_actors_connected(&self, n: u64) {
        self.actors_connected.store(n, Ordering::Relaxed);
    }

    /// Counts one handshake answered.
    pub fn inc_handshakes(&self) {
        self.handshakes_total.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one handshake refused for the actor limit.
    pub fn inc_actors_refused(&self) {
        self.actors_refused_total.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one connection closed on accept for the connection limit;
    /// returns the count so far.
    pub fn inc_connections_refused(&self) -> u64 {
        self.connections_refused_total
            .fetch_add(1, Ordering::Relaxed)
            + 1
    }

    /// Counts one weight download served.
    pub fn inc_weight_fetches(&self) {
        self.weight_fetches_total.fetch_add(1, Ordering::Relaxed);
    }

    // ---- read back (tests, logs) ----

    /// Trajectories rejected under `reason` so far.
    pub fn rejected(&self, reason: &str) -> u64 {
        lock(&self.rejected_total).get(reason).copied().unwrap_or(0)
    }

    /// Stale trajectories so far.
    pub fn stale(&self) -> u64 {
        self.stale_total.load(Ordering::Relaxed)
    }

    /// Trajectories accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted_total.load(Ordering::Relaxed)
    }

    /// Connected actor incarnations now.
    pub fn actors_connected(&self) -> u64 {
        self.actors_connected.load(Ordering::Relaxed)
    }

    /// The Prometheus text exposition (format 0.0.4) of every metric.
    pub fn render(&self) -> String {
        let mut out = String::with_capacity(2048);
        let counter = |out: &mut String, name: &str, help: &str, value: u64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}"
            );
        };
        let gauge = |out: &mut String, name: &str, help: &str, value: f64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {}",
                number(value)
            );
        };
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        counter(
            &mut out,
            "bimrl_frames_total",
            "Env steps trained on.",
            load(&self.frames_total),
        );
        counter(
            &mut out,
            "bimrl_updates_total",
            "Optimiser updates.",
            load(&self.updates_total),
        );
        gauge(
            &mut out,
            "bimrl_policy_version",
            "Newest policy version.",
            load(&self.policy_version) as f64,
        );
        gauge(
            &mut out,
            "bimrl_learner_fps",
            "Env steps trained on per second.",
            self.learner_fps.get(),
        );
        let _ = writeln!(
            out,
            "# HELP bimrl_loss Latest value of each loss term.\n# TYPE bimrl_loss gauge"
        );
        for (name, value) in lock(&self.losses).iter() {
            let _ = writeln!(
                out,
                "bimrl_loss{{name=\"{}\"}} {}",
                escape_label(name),
                number(*value)
            );
        }
        let _ = writeln!(
            out,
            "# HELP bimrl_eval_return Mean evaluation return per episode of a task.\n# TYPE bimrl_eval_return gauge"
        );
        for (episode, value) in lock(&self.eval_returns).iter() {
            let _ = writeln!(
                out,
                "bimrl_eval_return{{episode=\"{episode}\"}} {}",
                number(*value)
            );
        }
        let _ = writeln!(
            out,
            "# HELP bimrl_learner_time_share Fraction of the trainer's wall time per section.\n# TYPE bimrl_learner_time_share gauge"
        );
        for (section, value) in lock(&self.time_share).iter() {
            let _ = writeln!(
                out,
                "bimrl_learner_time_share{{section=\"{}\"}} {}",
                escape_label(section),
                number(*value)
            );
        }
        counter(
            &mut out,
            "bimrl_trajectories_received_total",
            "Trajectory messages received, any outcome.",
            load(&self.received_total),
        );
        counter(
            &mut out,
            "bimrl_trajectories_accepted_total",
            "Trajectories queued for training.",
            load(&self.accepted_total),
        );
        let _ = writeln!(
            out,
            "# HELP bimrl_trajectories_rejected_total Malformed trajectories by reason.\n# TYPE bimrl_trajectories_rejected_total counter"
        );
        for (reason, value) in lock(&self.rejected_total).iter() {
            let _ = writeln!(
                out,
                "bimrl_trajectories_rejected_total{{reason=\"{}\"}} {value}",
                escape_label(reason)
            );
        }
        counter(
            &mut out,
            "bimrl_trajectories_stale_total",
            "Trajectories outside the policy-lag window.",
            load(&self.stale_total),
        );
        gauge(
            &mut out,
            "bimrl_actors_connected",
            "Actor incarnations connected.",
            load(&self.actors_connected) as f64,
        );
        counter(
            &mut out,
            "bimrl_handshakes_total",
            "Handshakes answered.",
            load(&self.handshakes_total),
        );
        counter(
            &mut out,
            "bimrl_actors_refused_total",
            "Handshakes refused: the actor limit was reached.",
            load(&self.actors_refused_total),
        );
        counter(
            &mut out,
            "bimrl_connections_refused_total",
            "Connections closed on accept: the connection limit was reached.",
            load(&self.connections_refused_total),
        );
        counter(
            &mut out,
            "bimrl_weight_fetches_total",
            "Weight downloads served.",
            load(&self.weight_fetches_total),
        );
        counter(
            &mut out,
            "bimrl_checkpoint_failures_total",
            "Periodic checkpoints that could not be written.",
            load(&self.checkpoint_failures),
        );
        let _ = writeln!(
            out,
            "# HELP bimrl_updates_skipped_total Optimiser steps skipped for a non-finite loss or gradient.\n# TYPE bimrl_updates_skipped_total counter"
        );
        for (reason, value) in lock(&self.updates_skipped).iter() {
            let _ = writeln!(
                out,
                "bimrl_updates_skipped_total{{reason=\"{}\"}} {value}",
                escape_label(reason)
            );
        }
        {
            let h = lock(&self.policy_lag);
            let _ = writeln!(
                out,
                "# HELP bimrl_policy_lag Versions between the acting and the training weights, per trained task.\n# TYPE bimrl_policy_lag histogram"
            );
            for (bound, n) in LAG_BOUNDS.iter().zip(h.buckets) {
                let _ = writeln!(out, "bimrl_policy_lag_bucket{{le=\"{bound}\"}} {n}");
            }
            let _ = writeln!(out, "bimrl_policy_lag_bucket{{le=\"+Inf\"}} {}", h.count);
            let _ = writeln!(out, "bimrl_policy_lag_sum {}", h.sum);
            let _ = writeln!(out, "bimrl_policy_lag_count {}", h.count);
        }
        let _ = writeln!(
            out,
            "# HELP bimrl_diagnostic The latest update's diagnostics, named as the metrics.csv columns.\n# TYPE bimrl_diagnostic gauge"
        );
        for (name, value) in lock(&self.diagnostics).iter() {
            let _ = writeln!(
                out,
                "bimrl_diagnostic{{name=\"{}\"}} {}",
                escape_label(name),
                number(*value)
            );
        }
        out
    }
}

/// A sample value as Prometheus spells it (`NaN`, `+Inf`, `-Inf`).
fn number(value: f64) -> String {
    if value.is_nan() {
        "NaN".into()
    } else if value.is_infinite() {
        if value > 0.0 { "+Inf" } else { "-Inf" }.into()
    } else {
        value.to_string()
    }
}

/// Escapes a label value (backslash, double quote and newline).
fn escape_label(value: &str) -> String {
    let mut out = String::with_capacity(value.len());
    for c in value.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '"' => out.push_str("\\\""),
            '\n' => out.push_str("\\n"),
            c => out.push(c),
        }
    }
    out
}

/// Most request-head bytes read before answering; a scraper's GET is ~200.
const MAX_REQUEST_HEAD: usize = 8 * 1024;
/// A connection that has not sent its request head by then is dropped.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);
/// Connections served at once; more wait in the kernel's accept queue.
const MAX_CONNECTIONS: usize = 32;

/// Serves `GET /metrics` on `listener` until `shutdown` completes.
///
/// HTTP/1.1 with one request per connection (`Connection: close`): a
/// scraper needs no more, and every connection is bounded in bytes, time and
/// number, so garbage or slow clients cost nothing but their own connection.
/// `GET /metrics` (any query string) answers 200 with the exposition; any
/// other well-formed request 404; an unparseable one 400.
pub async fn serve_metrics(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    shutdown: impl Future<Output = ()>,
) {
    let slots = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    tokio::pin!(shutdown);
    loop {
        let slot = tokio::select! {
            _ = &mut shutdown => return,
            slot = slots.clone().acquire_owned() => match slot {
                Ok(slot) => slot,
                Err(_) => return,
            },
        };
        let accepted = tokio::select! {
            _ = &mut shutdown => return,
            accepted = listener.accept() => accepted,
        };
        let (stream, peer) = match accepted {
            Ok(conn) => conn,
            Err(err) => {
                // Transient (e.g. out of file descriptors): back off a
                // little rather than spin.
                tracing::warn!(error = %err, "metrics: accept failed");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let metrics = metrics.clone();
        tokio::spawn(async move {
            if let Err(err) = answer(stream, &metrics).await {
                tracing::debug!(%peer, error = %err, "metrics: connection ended with an error");
            }
            drop(slot);
        });
    }
}

/// Reads one request head and writes one response.
async fn answer(mut stream: TcpStream, metrics: &Metrics) -> std::io::Result<()> {
    let mut head = Vec::with_capacity(512);
    let mut buf = [0u8; 1024];
    let read_head = async {
        while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < MAX_REQUEST_HEAD {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            head.extend_from_slice(&buf[..n]);
        }
        Ok::<_, std::io::Error>(())
    };
    match tokio::time::timeout(REQUEST_TIMEOUT, read_head).await {
        Ok(res) => res?,
        Err(_) => return Ok(()),
    }
    let (status, content_type, body) = match route(&head) {
        Route::Metrics => (
            "200 OK",
            "text/plain; version=0.0.4; charset=utf-8",
            metrics.render(),
        ),
        Route::NotFound => ("404 Not Found", "text/plain", "not found\n".to_owned()),
        Route::BadRequest => ("400 Bad Request", "text/plain", "bad request\n".to_owned()),
    };
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(response.as_bytes()).await?;
    stream.shutdown().await
}

/// What a request head asks for.
#[derive(Debug, PartialEq, Eq)]
enum Route {
    Metrics,
    NotFound,
    BadRequest,
}

fn route(head: &[u8]) -> Route {
    let line_end = head
        .windows(2)
        .position(|w| w == b"\r\n")
        .unwrap_or(head.len());
    let Ok(line) = std::str::from_utf8(&head[..line_end]) else {
        return Route::BadRequest;
    };
    let mut parts = line.split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Route::BadRequest;
    };
    if !version.starts_with("HTTP/1.") {
        return Route::BadRequest;
    }
    let path = target.split('?').next().unwrap_or(target);
    if method == "GET" && path == "/metrics" {
        Route::Metrics
    } else {
        Route::NotFound
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn get(addr: std::net::SocketAddr, request: &[u8]) -> String {
        let mut stream = TcpStream::connect(addr).await.expect("connects");
        stream.write_all(request).await.expect("writes");
        let mut out = Vec::new();
        stream.read_to_end(&mut out).await.expect("reads");
        String::from_utf8_lossy(&out).into_owned()
    }

    #[test]
    fn requests_are_routed_and_garbage_is_a_bad_request() {
        assert_eq!(
            route(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n"),
            Route::Metrics
        );
        assert_eq!(route(b"GET /metrics?x=1 HTTP/1.0\r\n\r\n"), Route::Metrics);
        assert_eq!(route(b"GET / HTTP/1.1\r\n\r\n"), Route::NotFound);
        assert_eq!(route(b"POST /metrics HTTP/1.1\r\n\r\n"), Route::NotFound);
        assert_eq!(route(b"\xff\xfe\x00garbage"), Route::BadRequest);
        assert_eq!(route(b""), Route::BadRequest);
        assert_eq!(
            route(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"),
            Route::BadRequest
        );
    }

    #[test]
    fn the_exposition_names_every_metric_and_escapes_labels() {
        let m = Metrics::new();
        m.add_frames(1000);
        m.inc_updates();
        m.set_version(5);
        m.set_fps(1234.5);
        m.set_loss("policy", -0.25);
        m.set_loss("we\"ird", f64::NAN);
        m.set_eval_return(1, 0.5);
        m.set_eval_return(4, 0.9);
        m.inc_received();
        m.inc_rejected("bad_action");
        m.inc_stale();
        m.set_actors_connected(3);
        for lag in [0, 3, 3, 5, 40] {
            m.observe_policy_lag(lag);
        }
        m.add_updates_skipped("gradient", 2);
        m.set_diagnostic("hebb_w_max_abs", 0.05);
        let text = m.render();
        for line in [
            "bimrl_policy_lag_bucket{le=\"0\"} 1",
            "bimrl_policy_lag_bucket{le=\"2\"} 1",
            "bimrl_policy_lag_bucket{le=\"3\"} 3",
            "bimrl_policy_lag_bucket{le=\"8\"} 4",
            "bimrl_policy_lag_bucket{le=\"16\"} 4",
            "bimrl_policy_lag_bucket{le=\"+Inf\"} 5",
            "bimrl_policy_lag_sum 51",
            "bimrl_policy_lag_count 5",
            "bimrl_updates_skipped_total{reason=\"gradient\"} 2",
            "bimrl_diagnostic{name=\"hebb_w_max_abs\"} 0.05",
            "bimrl_frames_total 1000",
            "bimrl_updates_total 1",
            "bimrl_policy_version 5",
            "bimrl_learner_fps 1234.5",
            "bimrl_loss{name=\"policy\"} -0.25",
            "bimrl_loss{name=\"we\\\"ird\"} NaN",
            "bimrl_eval_return{episode=\"1\"} 0.5",
            "bimrl_eval_return{episode=\"4\"} 0.9",
            "bimrl_trajectories_received_total 1",
            "bimrl_trajectories_rejected_total{reason=\"bad_action\"} 1",
            "bimrl_trajectories_stale_total 1",
            "bimrl_actors_connected 3",
        ] {
            assert!(
                text.lines().any(|l| l == line),
                "missing {line:?} in\n{text}"
            );
        }
    }

    #[tokio::test]
    async fn the_endpoint_serves_metrics_404s_and_survives_garbage() {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
        let addr = listener.local_addr().expect("addr");
        let metrics = Arc::new(Metrics::new());
        metrics.set_version(3);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_metrics(listener, metrics, async {
            let _ = stop_rx.await;
        }));
        let run = async {
            let ok = get(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await;
            assert!(ok.starts_with("HTTP/1.1 200 OK\r\n"), "{ok}");
            assert!(
                ok.contains("Content-Type: text/plain; version=0.0.4"),
                "{ok}"
            );
            assert!(ok.contains("bimrl_policy_version 3"), "{ok}");
            assert!(ok.contains("bimrl_trajectories_rejected_total"), "{ok}");
            let missing = get(addr, b"GET /nope HTTP/1.1\r\n\r\n").await;
            assert!(missing.starts_with("HTTP/1.1 404"), "{missing}");
            let garbage = get(addr, &[0xde, 0xad, 0xbe, 0xef, b'\r', b'\n', b'\r', b'\n']).await;
            assert!(garbage.starts_with("HTTP/1.1 400"), "{garbage}");
            // A client that connects and hangs up at once.
            drop(TcpStream::connect(addr).await.expect("connects"));
            let again = get(addr, b"GET /metrics HTTP/1.0\r\n\r\n").await;
            assert!(again.starts_with("HTTP/1.1 200 OK"), "{again}");
        };
        tokio::time::timeout(Duration::from_secs(10), run)
            .await
            .expect("metrics endpoint answered in time");
        let _ = stop_tx.send(());
        tokio::time::timeout(Duration::from_secs(5), server)
            .await
            .expect("server stopped")
            .expect("server task did not panic");
    }
}
