//! A structure-aware fuzzer of the trajectory path every actor message
//! takes on the learner: protobuf decode → conversion → validation
//! (`pb::Trajectory` → [`TaskTrajectory`]). Each case is either arbitrary
//! bytes or a well-formed task with one field mutated (lengths, NaN/inf,
//! out-of-range actions and image codes, boundary flags, episode counts,
//! huge length claims, env id, version). Every case must end in a refusal
//! with a fixed reason label or in a task that keeps every invariant the
//! learner relies on — never in a panic. The unit test runs a bounded
//! number of cases; `cargo run --release -p common --example fuzz_wire --
//! --cases N` runs as many as asked and reports the counts.

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};

use prost::Message as _;

use super::convert::TrajectoryShape;
use super::pb;
use crate::rollout::TaskTrajectory;
use minigrid::splitmix::SplitMix64;
use minigrid::IMAGE_LEN;

/// The shape the fuzzed messages are judged against.
pub const SHAPE: TrajectoryShape = TrajectoryShape {
    latent: 8,
    horizon: 400,
};

/// Outcome counts of a fuzzing run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FuzzReport {
    /// Cases run.
    pub cases: u64,
    /// Messages that did not decode as protobuf.
    pub undecodable: u64,
    /// Tasks accepted (each checked against the learner's invariants).
    pub accepted: u64,
    /// Refusals by reason label.
    pub refused: BTreeMap<&'static str, u64>,
    /// Panics (must stay 0), with the first case's description.
    pub panics: u64,
    /// Accepted tasks that broke an invariant (must stay 0).
    pub broken: u64,
    /// The first failure (panic or broken invariant), for the report.
    pub first_failure: Option<String>,
}

/// A well-formed task of `len` steps over `episodes` episodes.
pub fn valid_task(rng: &mut SplitMix64, len: usize, episodes: u32) -> TaskTrajectory {
    let mut episode_start = vec![false; len];
    for e in 0..episodes as usize {
        episode_start[e * len / episodes as usize] = true;
    }
    let f = |rng: &mut SplitMix64| (rng.next_u64() % 1000) as f32 / 1000.0;
    TaskTrajectory {
        env_id: "MiniGrid-Empty-5x5-v0".into(),
        seed: rng.next_u64(),
        episodes,
        images: (0..len * IMAGE_LEN)
            .map(|_| (rng.next_u64() % 11) as u8)
            .collect(),
        actions: (0..len).map(|_| (rng.next_u64() % 7) as u8).collect(),
        rewards: (0..len).map(|_| f(rng)).collect(),
        episode_start,
        terminal_images: (0..episodes as usize * IMAGE_LEN)
            .map(|_| (rng.next_u64() % 11) as u8)
            .collect(),
        behaviour_log_probs: (0..len).map(|_| -f(rng)).collect(),
        behaviour_values: (0..len).map(|_| f(rng)).collect(),
        latent_noise: (0..len * SHAPE.latent).map(|_| f(rng) - 0.5).collect(),
        newness: (0..len).map(|_| f(rng)).collect(),
        policy_version: rng.next_u64() % 100,
    }
}

/// The invariants the learner relies on for an accepted task.
fn invariant_violation(t: &TaskTrajectory) -> Option<String> {
    let len = t.len();
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    let checks = [
        (len > 0 && len <= SHAPE.horizon, "length in 1..=H+"),
        (t.images.len() == len * IMAGE_LEN, "images length"),
        (
            t.rewards.len() == len && t.episode_start.len() == len,
            "per-step lengths",
        ),
        (t.latent_noise.len() == len * SHAPE.latent, "noise length"),
        (t.actions.iter().all(|&a| a <= 6), "actions in 0..=6"),
        (
            t.images.iter().chain(&t.terminal_images).all(|&v| v <= 10),
            "image codes",
        ),
        (
            finite(&t.rewards)
                && finite(&t.behaviour_log_probs)
                && finite(&t.behaviour_values)
                && finite(&t.latent_noise)
                && finite(&t.newness),
            "finite floats",
        ),
        (
            t.episode_start.first() == Some(&true),
            "step 0 starts an episode",
        ),
        (
            t.episode_start.iter().filter(|&&s| s).count() == t.episodes as usize,
            "episode starts match episodes",
        ),
        (
            t.terminal_images.len() == t.episodes as usize * IMAGE_LEN,
            "terminal images",
        ),
        (
            t.rewards.iter().all(|r| (0.0..=1.0).contains(r)),
            "rewards in [0, 1]",
        ),
    ];
    checks
        .iter()
        .find(|(ok, _)| !ok)
        .map(|(_, what)| (*what).to_owned())
}

/// One field of a well-formed message changed.
fn mutate(rng: &mut SplitMix64, msg: &mut pb::Trajectory) -> &'static str {
    let bad_float = |rng: &mut SplitMix64| match rng.next_u64() % 4 {
        0 => f32::NAN,
        1 => f32::INFINITY,
        2 => f32::NEG_INFINITY,
        _ => 1e30,
    };
    let pick = |rng: &mut SplitMix64, n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
    match rng.next_u64() % 14 {
        0 => {
            let n = pick(rng, msg.actions.len() + 2);
            msg.actions.truncate(n);
            "actions truncated"
        }
        1 => {
            let mut a = msg.actions.to_vec();
            let i = pick(rng, a.len());
            if let Some(x) = a.get_mut(i) {
                *x = 7 + (rng.next_u64() % 249) as u8;
            }
            msg.actions = a.into();
            "action out of range"
        }
        2 => {
            let i = pick(rng, msg.rewards.len());
            if let Some(x) = msg.rewards.get_mut(i) {
                *x = bad_float(rng);
            }
            "reward not finite or huge"
        }
        3 => {
            let i = pick(rng, msg.latent_noise.len());
            if let Some(x) = msg.latent_noise.get_mut(i) {
                *x = bad_float(rng);
            }
            "noise not finite"
        }
        4 => {
            let i = pick(rng, msg.behaviour_log_probs.len());
            if let Some(x) = msg.behaviour_log_probs.get_mut(i) {
                *x = bad_float(rng);
            }
            "log-prob not finite"
        }
        5 => {
            let i = pick(rng, msg.episode_start.len());
            if let Some(x) = msg.episode_start.get_mut(i) {
                *x = !*x;
            }
            "boundary flag flipped"
        }
        6 => {
            msg.episodes = match rng.next_u64() % 3 {
                0 => 0,
                1 => u32::MAX,
                _ => msg.episodes + 1,
            };
            "episode count"
        }
        7 => {
            let mut img = msg.images.to_vec();
            let i = pick(rng, img.len());
            if let Some(x) = img.get_mut(i) {
                *x = 11 + (rng.next_u64() % 245) as u8;
            }
            msg.images = img.into();
            "image code out of range"
        }
        8 => {
            let n = pick(rng, msg.images.len() + 1);
            msg.images = msg.images.slice(..n);
            "images truncated"
        }
        9 => {
            // A task far over the horizon: refused before any copy.
            msg.actions = vec![0u8; SHAPE.horizon * 64 + 1].into();
            "huge action count"
        }
        10 => {
            msg.newness.push(0.0);
            "one extra newness"
        }
        11 => {
            msg.terminal_images = msg.terminal_images.slice(..msg.terminal_images.len() / 2);
            "terminal images short"
        }
        12 => {
            msg.env_id = "MiniGrid-Other-v0".into();
            msg.policy_version = u64::MAX;
            "env id and version (judged by the service, not the conversion)"
        }
        _ => {
            msg.actions = msg.actions.slice(..0);
            msg.rewards.clear();
            "empty task"
        }
    }
}

/// Runs `cases` cases from `seed`: a quarter arbitrary bytes, the rest
/// mutated well-formed tasks.
pub fn run(cases: u64, seed: u64) -> FuzzReport {
    let mut rng = SplitMix64::for_seed(seed);
    let mut report = FuzzReport::default();
    for case in 0..cases {
        report.cases += 1;
        let (bytes, what) = if case % 4 == 0 {
            let n = (rng.next_u64() % 4096) as usize;
            let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
            (bytes, "arbitrary bytes")
        } else {
            let len = 4 + (rng.next_u64() % 60) as usize;
            let episodes = 1 + (rng.next_u64() % 4) as u32;
            let mut msg = pb::Trajectory::from(valid_task(&mut rng, len, episodes));
            let what = mutate(&mut rng, &mut msg);
            (msg.encode_to_vec(), what)
        };
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            let msg = pb::Trajectory::decode(bytes.as_slice()).ok()?;
            Some(TaskTrajectory::try_from((msg, SHAPE)))
        }));
        match outcome {
            Err(_) => {
                report.panics += 1;
                report
                    .first_failure
                    .get_or_insert_with(|| format!("case {case} ({what}): panic"));
            }
            Ok(None) => report.undecodable += 1,
            Ok(Some(Ok(task))) => {
                report.accepted += 1;
                if let Some(why) = invariant_violation(&task) {
                    report.broken += 1;
                    report
                        .first_failure
                        .get_or_insert_with(|| format!("case {case} ({what}): accepted but {why}"));
                }
            }
            Ok(Some(Err(err))) => *report.refused.entry(err.reason()).or_insert(0) += 1,
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hostile_trajectories_are_refused_with_a_reason_and_never_panic() {
        let report = run(20_000, 7);
        assert_eq!(report.panics, 0, "{:?}", report.first_failure);
        assert_eq!(report.broken, 0, "{:?}", report.first_failure);
        assert_eq!(report.cases, 20_000);
        // The mutations reach every refusal kind the conversion has.
        for label in [
            "length",
            "too_long",
            "empty",
            "bad_action",
            "not_finite",
            "boundaries",
            "bad_image",
        ] {
            assert!(
                report.refused.get(label).copied().unwrap_or(0) > 0,
                "{label}: {report:?}"
            );
        }
        assert!(report.undecodable > 0 && report.accepted > 0, "{report:?}");
    }
}
