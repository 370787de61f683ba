//! Property tests: any action sequence on any registered env keeps the grid's
//! invariants, and the same seed with the same actions gives the same
//! trajectory.

use minigrid::{Action, MiniGridEnv, ObjectKind, REGISTRY};
use proptest::prelude::*;

/// (boxes, keys + balls including those hidden in boxes). Opening a box
/// removes it and reveals its contents, so the first never grows and the
/// second never changes: nothing else creates or destroys objects.
fn movable_count(env: &MiniGridEnv) -> (usize, usize) {
    let mut boxes = 0;
    let mut loose = 0;
    let all = env
        .grid()
        .iter()
        .filter_map(|(_, _, c)| c)
        .chain(env.carrying());
    for obj in all {
        match obj.kind {
            ObjectKind::Box => {
                boxes += 1;
                loose += usize::from(obj.contains.is_some());
            }
            ObjectKind::Key | ObjectKind::Ball => loose += 1,
            _ => {}
        }
    }
    (boxes, loose)
}

fn walls(env: &MiniGridEnv) -> Vec<(usize, usize)> {
    env.grid()
        .iter()
        .filter(|(_, _, c)| c.is_some_and(|o| o.kind == ObjectKind::Wall))
        .map(|(x, y, _)| (x, y))
        .collect()
}

fn check_invariants(
    env: &MiniGridEnv,
    steps_taken: u32,
    walls0: &[(usize, usize)],
) -> Result<(), TestCaseError> {
    let (x, y) = env.agent_pos();
    prop_assert!(
        env.grid().in_bounds(x, y),
        "agent off the grid at ({x}, {y})"
    );
    let under = env.grid().get(x as usize, y as usize);
    prop_assert!(
        under.is_none_or(|o| o.can_overlap()),
        "agent stands on {under:?}"
    );
    prop_assert!(env.agent_dir() < 4);
    prop_assert_eq!(env.step_count(), steps_taken);
    // Walls are never created or destroyed.
    prop_assert_eq!(walls(env), walls0);
    // The agent's own view cell shows what it carries.
    let own = env.observation().cell(3, 6);
    prop_assert_eq!(own, env.carrying().map_or([1, 0, 0], |o| o.encode()));
    prop_assert_eq!(env.observation().direction, env.agent_dir());
    // No agent code is ever emitted.
    prop_assert!(env.observation().image.chunks(3).all(|c| c[0] <= 9));
    Ok(())
}

fn env_strategy() -> impl Strategy<Value = usize> {
    0..REGISTRY.len()
}

fn actions_strategy() -> impl Strategy<Value = Vec<Action>> {
    prop::collection::vec((0..7usize).prop_map(|i| Action::ALL[i]), 1..400)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn any_action_sequence_keeps_the_grid_invariants(
        env_idx in env_strategy(), seed in 0u64..1_000_000, actions in actions_strategy()
    ) {
        let spec = REGISTRY[env_idx];
        let mut env = MiniGridEnv::new(spec);
        env.reset(Some(seed));
        let (boxes0, loose0) = movable_count(&env);
        let walls0 = walls(&env);
        let mut steps = 0;
        for action in actions {
            let step = env.step(action);
            steps += 1;
            check_invariants(&env, steps, &walls0)?;
            let (boxes, loose) = movable_count(&env);
            prop_assert!(boxes <= boxes0, "a box appeared");
            prop_assert_eq!(loose, loose0, "a key or ball appeared or vanished");
            prop_assert_eq!(step.truncated, env.step_count() >= spec.max_steps);
            // A reward only comes with success, and it is the reference's
            // 1 − 0.9·step_count/max_steps (stepping past the end keeps
            // counting, so it can drop below 0.1 there).
            if step.reward != 0.0 {
                prop_assert!(step.terminated);
                let expected = 1.0 - 0.9 * (f64::from(env.step_count()) / f64::from(spec.max_steps));
                prop_assert_eq!(step.reward.to_bits(), expected.to_bits());
                if env.step_count() <= spec.max_steps {
                    // (At step_count == max_steps it is 1 − 0.9 = 0.0999…98 in f64.)
                    prop_assert!(step.reward > 0.1 - 1e-12 && step.reward <= 1.0);
                }
            }
        }
    }

    #[test]
    fn same_seed_same_trajectory(
        env_idx in env_strategy(), seed in 0u64..1_000_000, actions in actions_strategy()
    ) {
        let spec = REGISTRY[env_idx];
        let mut a = MiniGridEnv::new(spec);
        let mut b = MiniGridEnv::new(spec);
        prop_assert_eq!(a.reset(Some(seed)), b.reset(Some(seed)));
        for action in actions {
            let (sa, sb) = (a.step(action), b.step(action));
            prop_assert_eq!(sa, sb);
            prop_assert_eq!(a.observation(), b.observation());
            if sa.done() {
                // Seedless resets continue both streams identically.
                prop_assert_eq!(a.reset(None), b.reset(None));
                prop_assert_eq!(a.grid(), b.grid());
            }
        }
    }
}

#[test]
fn truncation_fires_at_max_steps_and_stays_on() {
    for spec in REGISTRY {
        let mut env = MiniGridEnv::new(*spec);
        env.reset(Some(3));
        for n in 1..=spec.max_steps + 5 {
            let step = env.step(Action::Left);
            assert_eq!(
                step.truncated,
                n >= spec.max_steps,
                "{} at step {n}",
                spec.id
            );
            assert!(!step.terminated);
        }
    }
}

#[test]
fn reset_with_the_same_seed_repeats_the_layout_after_play() {
    for spec in REGISTRY {
        let mut env = MiniGridEnv::new(*spec);
        let first = *env.reset(Some(123));
        let grid = env.grid().clone();
        for _ in 0..50 {
            env.step(Action::Forward);
            env.step(Action::Toggle);
        }
        assert_eq!(*env.reset(Some(123)), first, "{}", spec.id);
        assert_eq!(env.grid(), &grid, "{}", spec.id);
    }
}
