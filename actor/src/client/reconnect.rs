//! Sessions that survive learner restarts: exponential backoff with jitter
//! between attempts, and a fresh incarnation for every session.
//!
//! A tonic channel re-dials lazily but never resumes a stream, so recovery
//! lives here (distributed-notes §5): each attempt dials, handshakes with a
//! NEW random incarnation (the learner then knows the old session is dead,
//! as SEED RL's `run_id`) and reopens the streams. Whatever the caller had
//! in progress for the old session (a half-played task, pending outcomes)
//! is dropped with it, so the learner never sees a task spanning two
//! sessions.

use std::future::Future;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use common::wire::RunInfo;
use minigrid::splitmix::SplitMix64;

use super::{ClientError, LearnerClient, PolicyWatch, TrajectorySender};

/// Exponential backoff with multiplicative jitter: the base delay starts at
/// `initial`, doubles after every attempt up to `max`, and each delay drawn
/// is the base × a uniform factor in `[1 - jitter, 1 + jitter]`. Jitter
/// keeps a fleet of actors from reconnecting in lockstep after a learner
/// restart.
#[derive(Clone, Debug)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    jitter: f64,
    base: Duration,
    attempt: u32,
    rng: SplitMix64,
}

impl Backoff {
    /// A policy from its parameters; `jitter` is clamped to `[0, 1)` and
    /// `seed` makes the jitter sequence reproducible.
    pub fn new(initial: Duration, max: Duration, jitter: f64, seed: u64) -> Backoff {
        Backoff {
            initial,
            max: max.max(initial),
            jitter: if jitter.is_finite() {
                jitter.clamp(0.0, 0.999)
            } else {
                0.0
            },
            base: initial,
            attempt: 0,
            // The seed is the stream's state as given (not xored with the
            // golden ratio as `for_seed` does), so the jitter sequence of a
            // seed is the one this policy has always drawn.
            rng: SplitMix64::from_state(seed),
        }
    }

    /// The project's policy: 100 ms doubling to a 10 s cap, ±25 % jitter.
    pub fn standard(seed: u64) -> Backoff {
        Backoff::new(
            Duration::from_millis(100),
            Duration::from_secs(10),
            0.25,
            seed,
        )
    }

    /// The delay before the next attempt (and advances the policy).
    pub fn next_delay(&mut self) -> Duration {
        let base = self.base;
        self.base = (base * 2).min(self.max);
        self.attempt = self.attempt.saturating_add(1);
        base.mul_f64(1.0 + self.jitter * (2.0 * self.rng.next_f64() - 1.0))
    }

    /// Attempts since the last reset.
    pub fn attempt(&self) -> u32 {
        self.attempt
    }

    /// Back to the initial delay (after a session that worked).
    pub fn reset(&mut self) {
        self.base = self.initial;
        self.attempt = 0;
    }
}

/// A random incarnation: different for every call in every process (the
/// standard library's randomly keyed hasher over the clock and the pid), so
/// a restarted actor is never mistaken for its previous life.
pub fn new_incarnation() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut hasher = std::collections::hash_map::RandomState::new().build_hasher();
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    hasher.write_u128(nanos);
    hasher.write_u32(std::process::id());
    hasher.finish()
}

/// How to reach the learner and who this actor is.
#[derive(Clone, Debug)]
pub struct SessionConfig {
    /// Learner address (`http://host:port`, `https://…`, or `host:port`).
    pub learner_addr: String,
    /// Bearer token, when the learner requires one.
    pub auth_token: Option<String>,
    /// PEM CA of the learner's certificate (`--tls-ca`); `None` = plaintext.
    pub tls_ca: Option<PathBuf>,
    /// Stable actor name (e.g. the pod name).
    pub actor_id: String,
    /// Message limit both ways; equal to the learner's.
    pub max_message_bytes: usize,
}

/// One live session: handshaken, with its trajectory stream and policy
/// watch open. Dropping it closes both streams.
#[derive(Debug)]
pub struct Session {
    /// The connection, for `fetch_weights` (clone it freely).
    pub client: LearnerClient,
    /// What the learner said about the run.
    pub run: RunInfo,
    /// This session's incarnation.
    pub incarnation: u64,
    /// Pushes finished tasks.
    pub trajectories: TrajectorySender,
    /// The newest policy version.
    pub policy: PolicyWatch,
}

impl Session {
    /// Dials, handshakes as `(cfg.actor_id, incarnation)` and opens the
    /// streams.
    pub async fn start(cfg: &SessionConfig, incarnation: u64) -> Result<Session, ClientError> {
        let mut client = LearnerClient::connect(
            &cfg.learner_addr,
            cfg.auth_token.as_deref(),
            cfg.tls_ca.as_deref(),
        )
        .await?
        .with_max_message_bytes(cfg.max_message_bytes);
        let run = client.handshake(&cfg.actor_id, incarnation).await?;
        let trajectories = client.open_trajectories(&cfg.actor_id, incarnation).await?;
        let policy = client.watch_policy(&cfg.actor_id).await?;
        Ok(Session {
            client,
            run,
            incarnation,
            trajectories,
            policy,
        })
    }
}

/// A session that lasted this long counts as healthy: the next failure
/// starts backing off from the initial delay again. Shorter ones keep
/// growing the delay, so a learner that accepts handshakes and then drops
/// every stream is not hammered.
const HEALTHY_SESSION: Duration = Duration::from_secs(10);

/// Runs `work` on a session, reconnecting with `backoff` whenever the
/// session cannot start or `work` fails with a retryable error; each
/// attempt uses a new incarnation and is logged at warn level.
///
/// Returns `work`'s value once it succeeds, or the first fatal error
/// ([`ClientError::is_fatal`]: bad address, token, protocol mismatch…).
/// To stop it (shutdown), drop the future, e.g. from a `select!`: it holds
/// nothing that needs cleaning up.
pub async fn run_with_reconnect<T, F, Fut>(
    cfg: &SessionConfig,
    backoff: &mut Backoff,
    mut work: F,
) -> Result<T, ClientError>
where
    F: FnMut(Session) -> Fut,
    Fut: Future<Output = Result<T, ClientError>>,
{
    loop {
        let incarnation = new_incarnation();
        let error = match Session::start(cfg, incarnation).await {
            Ok(session) => {
                tracing::info!(
                    actor_id = %cfg.actor_id,
                    incarnation,
                    run_id = %session.run.run_id,
                    policy_version = session.run.policy_version,
                    "connected to the learner"
                );
                let started = Instant::now();
                match work(session).await {
                    Ok(value) => return Ok(value),
                    Err(err) => {
                        if started.elapsed() >= HEALTHY_SESSION {
                            backoff.reset();
                        }
                        err
                    }
                }
            }
            Err(err) => err,
        };
        if error.is_fatal() {
            return Err(error);
        }
        let delay = backoff.next_delay();
        tracing::warn!(
            actor_id = %cfg.actor_id,
            attempt = backoff.attempt(),
            delay_ms = delay.as_millis() as u64,
            error = %error,
            "learner session failed; reconnecting with a new incarnation"
        );
        tokio::time::sleep(delay).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_its_cap_within_the_jitter_band() {
        let mut backoff = Backoff::standard(42);
        let mut base = Duration::from_millis(100);
        for attempt in 1..=20 {
            let delay = backoff.next_delay();
            assert!(
                delay >= base.mul_f64(0.75) && delay <= base.mul_f64(1.25),
                "attempt {attempt}: {delay:?} outside 0.75..1.25 × {base:?}"
            );
            assert_eq!(backoff.attempt(), attempt);
            base = (base * 2).min(Duration::from_secs(10));
        }
        // Capped: the last delays sit around 10 s.
        let late = backoff.next_delay();
        assert!(late >= Duration::from_millis(7500) && late <= Duration::from_millis(12_500));
        backoff.reset();
        assert_eq!(backoff.attempt(), 0);
        let first = backoff.next_delay();
        assert!(first >= Duration::from_millis(75) && first <= Duration::from_millis(125));
    }

    #[test]
    fn backoff_jitters_and_is_reproducible_from_its_seed() {
        let draws = |seed| {
            let mut b = Backoff::new(Duration::from_secs(1), Duration::from_secs(1), 0.25, seed);
            (0..200).map(|_| b.next_delay()).collect::<Vec<_>>()
        };
        let a = draws(7);
        assert_eq!(a, draws(7));
        assert_ne!(a, draws(8));
        let (lo, hi) = (a.iter().min().unwrap(), a.iter().max().unwrap());
        // Spread over most of the ±25 % band, never outside it.
        assert!(
            *lo >= Duration::from_millis(750) && *lo < Duration::from_millis(800),
            "{lo:?}"
        );
        assert!(
            *hi <= Duration::from_millis(1250) && *hi > Duration::from_millis(1200),
            "{hi:?}"
        );
        let no_jitter =
            Backoff::new(Duration::from_secs(1), Duration::from_secs(4), 0.0, 1).next_delay();
        assert_eq!(no_jitter, Duration::from_secs(1));
    }

    #[test]
    fn incarnations_differ_between_calls() {
        let a = new_incarnation();
        let b = new_incarnation();
        assert_ne!(a, b);
    }

    #[tokio::test]
    async fn a_bad_address_is_fatal_and_an_unreachable_learner_is_retried() {
        let cfg = SessionConfig {
            learner_addr: "http://bad address".into(),
            auth_token: None,
            tls_ca: None,
            actor_id: "a".into(),
            max_message_bytes: common::wire::DEFAULT_MAX_MESSAGE_BYTES,
        };
        let mut backoff = Backoff::standard(1);
        let res = run_with_reconnect(&cfg, &mut backoff, |_s| async { Ok(()) }).await;
        let err = res.expect_err("cannot parse");
        assert!(err.is_fatal(), "{err}");
        assert_eq!(backoff.attempt(), 0);

        // A port nobody listens on (bound, then closed) on loopback.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let cfg = SessionConfig {
            learner_addr: format!("127.0.0.1:{port}"),
            ..cfg
        };
        let mut backoff = Backoff::new(Duration::from_millis(1), Duration::from_millis(5), 0.25, 3);
        let attempts = tokio::time::timeout(
            Duration::from_secs(1),
            run_with_reconnect(&cfg, &mut backoff, |_s| async { Ok(()) }),
        )
        .await;
        assert!(attempts.is_err(), "keeps retrying an unreachable learner");
        assert!(backoff.attempt() >= 3, "{}", backoff.attempt());
    }
}
