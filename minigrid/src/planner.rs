//! Shortest solutions of a layout by breadth-first search over the engine's
//! own states: the return an agent that knew the whole layout could score.
//! A meta-RL agent that remembered episode 1 perfectly could reach it from
//! episode 2 on, so it bounds the episode-1 → 4 gain a task leaves room for.
//!
//! The search steps clones of the env, so it follows exactly the rules the
//! agent plays by (doors, keys, carrying, max_steps); states differ in pose,
//! what is carried and which cells changed since the start.

use std::collections::{HashSet, VecDeque};

use super::action::Action;
use super::env::MiniGridEnv;
use super::grid::WorldObj;

/// A shortest way to success.
#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    /// The actions, in order.
    pub actions: Vec<Action>,
    /// The env's reward on the last one.
    pub reward: f64,
}

/// Why no solution was found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SearchError {
    /// More distinct states than the limit.
    #[error("more than {0} states: search stopped")]
    TooManyStates(usize),
}

/// A state's identity: pose, carried object and the cells that differ from
/// the start grid (doors opened or unlocked, objects moved).
#[derive(Clone, PartialEq, Eq, Hash)]
struct Key {
    pos: (i32, i32),
    dir: u8,
    carrying: Option<WorldObj>,
    changed: Vec<(u16, Option<WorldObj>)>,
}

fn key(env: &MiniGridEnv, start: &[Option<WorldObj>]) -> Key {
    let changed = env
        .grid()
        .iter()
        .zip(start)
        .enumerate()
        .filter(|(_, ((_, _, now), was))| now != *was)
        .map(|(i, ((_, _, now), _))| (i as u16, now))
        .collect();
    Key {
        pos: env.agent_pos(),
        dir: env.agent_dir(),
        carrying: env.carrying(),
        changed,
    }
}

/// The shortest action sequence that ends `env`'s episode in success from
/// its current state within its `max_steps`, or `None` when none does.
/// Visits at most `max_states` distinct states.
pub fn shortest_solution(
    env: &MiniGridEnv,
    max_states: usize,
) -> Result<Option<Solution>, SearchError> {
    let start: Vec<Option<WorldObj>> = env.grid().iter().map(|(_, _, c)| c).collect();
    let max_steps = env.spec().max_steps;
    // Parent links of visited states: (parent index, action).
    let mut links: Vec<(usize, Action)> = Vec::new();
    let mut seen: HashSet<Key> = HashSet::new();
    seen.insert(key(env, &start));
    let mut frontier: VecDeque<(MiniGridEnv, usize)> = VecDeque::new();
    frontier.push_back((env.clone(), usize::MAX));
    let path = |links: &[(usize, Action)], mut at: usize| {
        let mut actions = Vec::new();
        while at != usize::MAX {
            let (parent, action) = links[at];
            actions.push(action);
            at = parent;
        }
        actions.reverse();
        actions
    };
    while let Some((state, at)) = frontier.pop_front() {
        if state.step_count() >= max_steps {
            continue;
        }
        // `Done` never changes a state.
        for action in Action::ALL.into_iter().filter(|&a| a != Action::Done) {
            let mut next = state.clone();
            let step = next.step(action);
            if step.terminated {
                if step.reward > 0.0 {
                    let mut actions = path(&links, at);
                    actions.push(action);
                    return Ok(Some(Solution {
                        actions,
                        reward: step.reward,
                    }));
                }
                continue;
            }
            if !seen.insert(key(&next, &start)) {
                continue;
            }
            if seen.len() > max_states {
                return Err(SearchError::TooManyStates(max_states));
            }
            links.push((at, action));
            frontier.push_back((next, links.len() - 1));
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::make;

    /// Replays `actions` on a fresh reset of `seed`: the last step must be
    /// the first success, with the reward the search reported.
    fn replays(id: &str, seed: u64, solution: &Solution) {
        let mut env = make(id).expect("env");
        env.reset(Some(seed));
        let (last, before) = solution.actions.split_last().expect("some actions");
        for a in before {
            assert!(!env.step(*a).done(), "{id} seed {seed}: ended early");
        }
        let step = env.step(*last);
        assert!(
            step.terminated && step.reward == solution.reward,
            "{id} {seed}"
        );
    }

    #[test]
    fn empty_5x5_is_solved_in_its_five_steps() {
        // Start (1, 1) facing east, goal (3, 3): 2 forward, turn, 2 forward.
        let mut env = make("MiniGrid-Empty-5x5-v0").expect("env");
        env.reset(Some(0));
        let s = shortest_solution(&env, 10_000)
            .expect("search")
            .expect("solved");
        assert_eq!(s.actions.len(), 5, "{:?}", s.actions);
        assert!((s.reward - (1.0 - 0.9 * 5.0 / 100.0)).abs() < 1e-12);
        replays("MiniGrid-Empty-5x5-v0", 0, &s);
    }

    #[test]
    fn solutions_replay_and_none_is_beaten_by_a_random_walk() {
        // Random walks that succeed are solutions too: the search must never
        // be longer than any of them.
        let mut rng = crate::splitmix::SplitMix64::for_seed(7);
        let mut walks_solved = 0;
        for id in [
            "MiniGrid-Empty-6x6-v0",
            "MiniGrid-DoorKey-5x5-v0",
            "MiniGrid-MultiRoom-N2-S4-v0",
            "MiniGrid-MultiRoom-N4-S5-v1",
            "MiniGrid-KeyCorridorS3R1-v0",
        ] {
            for seed in 0..6 {
                let mut env = make(id).expect("env");
                env.reset(Some(seed));
                let s = shortest_solution(&env, 2_000_000)
                    .expect("search")
                    .unwrap_or_else(|| panic!("{id} seed {seed}: unsolved"));
                replays(id, seed, &s);
                for _ in 0..200 {
                    let mut walk = env.clone();
                    for n in 1.. {
                        let a = Action::ALL[(rng.next_u64() % 7) as usize];
                        let step = walk.step(a);
                        if step.done() {
                            if step.terminated && step.reward > 0.0 {
                                assert!(s.actions.len() <= n, "{id} {seed}: walk of {n}");
                                walks_solved += 1;
                            }
                            break;
                        }
                    }
                }
            }
        }
        assert!(walks_solved > 100, "only {walks_solved} walks succeeded");
    }

    #[test]
    fn a_search_past_its_state_limit_says_so() {
        let mut env = make("MiniGrid-MultiRoom-N4-S5-v1").expect("env");
        env.reset(Some(3));
        assert_eq!(
            shortest_solution(&env, 5),
            Err(SearchError::TooManyStates(5))
        );
    }
}
