//! Unit tests of the model: shapes and masks of every block, top-k gating, the
//! Hebbian rule on a hand-computed example, reference times and
//! consolidation, per-env resets, the nearest-key distance, the agreement of
//! the one-step and whole-sequence paths, and weight files.

use tch::{Device, Kind, Tensor};

use super::config::{ModelConfig, PRESETS};
use super::memory::{hebbian_update, kth_nearest_distance, HebbianRule, MemoryState};
use super::{Agent, RecurrentState, SequenceInputs, SequenceOutput};

const CPU: Device = Device::Cpu;

/// A random `[T, N]` trajectory batch with the given episode and task starts.
fn inputs(
    agent: &Agent,
    t_len: i64,
    n: i64,
    episode_starts: &[(i64, i64)],
    task_starts: &[(i64, i64)],
) -> SequenceInputs {
    tch::manual_seed(7);
    let images = Tensor::randint(11, [t_len, n, 147], (Kind::Float, CPU));
    let prev_actions = Tensor::randint(7, [t_len, n], (Kind::Int64, CPU));
    let rewards = Tensor::rand([t_len, n], (Kind::Float, CPU))
        .gt(0.9)
        .to_kind(Kind::Float)
        * 0.7;
    let episode_start = Tensor::zeros([t_len, n], (Kind::Float, CPU));
    let task_start = Tensor::zeros([t_len, n], (Kind::Float, CPU));
    for &(t, i) in task_starts {
        let _ = task_start.get(t).get(i).fill_(1.0);
        let _ = episode_start.get(t).get(i).fill_(1.0);
    }
    for &(t, i) in episode_starts {
        let _ = episode_start.get(t).get(i).fill_(1.0);
    }
    let latent_noise = agent.model.sample_noise(t_len, n, CPU);
    SequenceInputs {
        images,
        prev_actions,
        rewards,
        episode_start,
        task_start,
        latent_noise,
    }
}

fn step_of(x: &SequenceInputs, t: i64) -> SequenceInputs {
    SequenceInputs {
        images: x.images.narrow(0, t, 1),
        prev_actions: x.prev_actions.narrow(0, t, 1),
        rewards: x.rewards.narrow(0, t, 1),
        episode_start: x.episode_start.narrow(0, t, 1),
        task_start: x.task_start.narrow(0, t, 1),
        latent_noise: x.latent_noise.narrow(0, t, 1),
    }
}

/// The largest difference relative to the values' scale (at least 1):
/// batched and one-step matmuls round differently, and a recurrence over
/// tens of steps carries that rounding forward in proportion to magnitude.
fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = a.abs().max().double_value(&[]).max(1.0);
    (a - b).abs().max().double_value(&[]) / scale
}

fn outputs_of(out: &SequenceOutput) -> Vec<(&'static str, Tensor)> {
    let mut v = vec![
        ("logits", out.logits.shallow_clone()),
        ("values", out.values.shallow_clone()),
    ];
    for (name, t) in [
        ("latent_mean", &out.latent_mean),
        ("latent_logvar", &out.latent_logvar),
        ("world_model_out", &out.world_model_out),
        ("value_predictor_out", &out.value_predictor_out),
        ("controller_out", &out.controller_out),
        ("memory_read", &out.memory_read),
    ] {
        if let Some(t) = t {
            v.push((name, t.shallow_clone()));
        }
    }
    v
}

#[test]
fn every_preset_produces_the_documented_shapes() {
    for name in PRESETS {
        let cfg = ModelConfig::preset(name, 20).expect(name);
        let agent = Agent::new(&cfg, CPU, 1);
        let x = inputs(&agent, 6, 3, &[(3, 1)], &[(0, 0), (0, 1), (0, 2)]);
        let state = agent.model.initial_state(3, CPU);
        let (out, next) = agent.model.forward(&x, &state);
        assert_eq!(out.logits.size(), [6, 3, 7], "{name}");
        assert_eq!(out.values.size(), [6, 3], "{name}");
        assert_eq!(
            out.encoder_hidden.size(),
            [6, 3, cfg.encoder.hidden],
            "{name}"
        );
        let vae = cfg.decoders.is_some();
        assert_eq!(
            out.latent_mean.as_ref().map(Tensor::size),
            vae.then(|| vec![6, 3, 8]),
            "{name}"
        );
        let brim = cfg.brim.as_ref();
        assert_eq!(
            out.controller_out.as_ref().map(Tensor::size),
            brim.map(|_| vec![6, 3, 16]),
            "{name}"
        );
        assert_eq!(
            out.world_model_out.as_ref().map(Tensor::size),
            brim.filter(|b| b.world_model).map(|_| vec![6, 3, 8]),
            "{name}"
        );
        assert_eq!(
            out.value_predictor_out.as_ref().map(Tensor::size),
            brim.filter(|b| b.value_predictor).map(|_| vec![6, 3, 16]),
            "{name}"
        );
        assert_eq!(
            out.memory_read.as_ref().map(Tensor::size),
            cfg.memory.as_ref().map(|_| vec![6, 3, 16]),
            "{name}"
        );
        if let Some(m) = &next.memory {
            assert_eq!(m.epi_keys.size(), [3, 20, 48], "{name}");
            assert_eq!(m.epi_values.size(), [3, 20, 16], "{name}");
            // 6 steps written for envs 0 and 2, 3 for env 1 (its episode restarted at t = 3).
            assert_eq!(
                Vec::<f32>::try_from(&m.len).expect("len"),
                [6.0, 3.0, 6.0],
                "{name}"
            );
            let hebbian = cfg.memory.as_ref().is_some_and(|m| m.hebbian);
            assert_eq!(
                Vec::<f32>::try_from(&m.hebb_written).expect("w"),
                [0.0, if hebbian { 1.0 } else { 0.0 }, 0.0],
                "{name}"
            );
        }
        assert!(
            out.logits.isfinite().all().int64_value(&[]) == 1,
            "{name}: non-finite logits"
        );
    }
}

#[test]
fn one_step_and_whole_sequence_paths_agree_across_boundaries() {
    for name in ["bimrl", "bimrl-no-value-pred", "varibad", "rl2"] {
        let cfg = ModelConfig::preset(name, 12).expect(name);
        let mut agent = Agent::new(&cfg, CPU, 3);
        fit_hebbian_norms(&mut agent);
        let (t_len, n) = (30, 3);
        // Env 0: episodes start at 0, 9, 20. Env 1: a new task at 14.
        // Env 2: episodes of 12 steps (the full capacity), then a task start.
        // (Episodes never exceed the capacity: it is the env's max_steps.)
        let x = inputs(
            &agent,
            t_len,
            n,
            &[(9, 0), (20, 0), (5, 1), (22, 1), (12, 2)],
            &[(0, 0), (0, 1), (0, 2), (14, 1), (24, 2)],
        );
        assert_sequence_matches_stepping(&agent, &x, name);
    }
}

/// `forward` over the whole of `x` and `act` one step at a time give the
/// same outputs and final states within 1e-5.
fn assert_sequence_matches_stepping(agent: &Agent, x: &SequenceInputs, name: &str) {
    let size = x.images.size();
    let (t_len, n) = (size[0], size[1]);
    let state = agent.model.initial_state(n, CPU);
    let (seq, seq_state) = agent.model.forward(x, &state);
    let mut step_state = agent.model.initial_state(n, CPU);
    let mut per_step: Vec<Vec<(&'static str, Tensor)>> = Vec::new();
    for t in 0..t_len {
        let out = agent
            .model
            .act(&mut step_state, &step_of(x, t), true)
            .expect("act");
        per_step.push(outputs_of(&out.output));
    }
    for (i, (field, whole)) in outputs_of(&seq).into_iter().enumerate() {
        let stepped = Tensor::cat(
            &per_step
                .iter()
                .map(|o| o[i].1.shallow_clone())
                .collect::<Vec<_>>(),
            0,
        );
        let d = max_diff(&whole, &stepped);
        assert!(d < 1e-5, "{name}: {field} differs by {d}");
    }
    for (a, b) in seq_state.tensors().into_iter().zip(step_state.tensors()) {
        assert!(max_diff(a, b) < 1e-5, "{name}: final states differ");
    }
}

/// The learner's two-pass recompute replays the Hebbian events by rank per
/// env; with every env ending its episodes at other steps (as tasks do once
/// an agent succeeds) that must still match stepping the memory one step at
/// a time.
#[test]
fn staggered_episode_ends_give_the_same_outputs_as_stepping() {
    let cfg = ModelConfig::preset("bimrl", 12).expect("bimrl");
    let mut agent = Agent::new(&cfg, CPU, 5);
    fit_hebbian_norms(&mut agent);
    let (t_len, n) = (36, 6);
    // Env i's episodes are 5 + i steps long (env 5: 10; none exceed the
    // capacity of 12), so almost every step ends some env's episode.
    let mut episodes = Vec::new();
    for i in 0..n {
        let mut t = 5 + i;
        while t < t_len {
            episodes.push((t, i));
            t += 5 + i;
        }
    }
    let tasks: Vec<(i64, i64)> = (0..n).map(|i| (0, i)).chain([(25, 1)]).collect();
    let x = inputs(&agent, t_len, n, &episodes, &tasks);
    assert_sequence_matches_stepping(&agent, &x, "bimrl, staggered");
}

/// Moves the Hebbian running statistics away from the identity (mean 0,
/// variance 1), so the tests exercise the normalisation they configure.
fn fit_hebbian_norms(agent: &mut Agent) {
    if let Some(mem) = agent.model.memory.as_mut() {
        let (keys, values) = norm_fit_batch();
        mem.update_hebbian_norms(&keys, &values);
    }
}

/// `[n, d]` values in [0, 1) from a fixed pattern (no global RNG: tests run
/// in parallel and libtorch's generator is shared).
fn pattern(n: i64, d: i64, phase: f64) -> Tensor {
    ((Tensor::arange(n * d, (Kind::Float, CPU)) * 0.7311 + phase).sin() * 43.758)
        .frac()
        .abs()
        .view([n, d])
}

/// The batch `fit_hebbian_norms` fits: keys in [0.5, 3.5), values in [−0.1, 0.1).
fn norm_fit_batch() -> (Tensor, Tensor) {
    (
        pattern(64, 48, 0.1) * 3.0 + 0.5,
        pattern(64, 16, 0.2) * 0.2 - 0.1,
    )
}

#[test]
fn nothing_survives_a_task_end() {
    let cfg = ModelConfig::preset("bimrl", 10).expect("bimrl");
    let agent = Agent::new(&cfg, CPU, 5);
    let (t_len, n) = (16, 2);
    let x = inputs(
        &agent,
        t_len,
        n,
        &[(4, 0), (6, 1)],
        &[(0, 0), (0, 1), (9, 0), (9, 1)],
    );
    let (whole, _) = agent.model.forward(&x, &agent.model.initial_state(n, CPU));
    // The same steps from the task start at t = 9 with a fresh state.
    let tail = SequenceInputs {
        images: x.images.narrow(0, 9, 7),
        prev_actions: x.prev_actions.narrow(0, 9, 7),
        rewards: x.rewards.narrow(0, 9, 7),
        episode_start: x.episode_start.narrow(0, 9, 7),
        task_start: x.task_start.narrow(0, 9, 7),
        latent_noise: x.latent_noise.narrow(0, 9, 7),
    };
    let (fresh, _) = agent
        .model
        .forward(&tail, &agent.model.initial_state(n, CPU));
    for ((field, a), (_, b)) in outputs_of(&whole).into_iter().zip(outputs_of(&fresh)) {
        let d = max_diff(&a.narrow(0, 9, 7), &b);
        assert!(d < 1e-5, "{field} remembers the previous task (diff {d})");
    }
}

#[test]
fn per_env_resets_touch_only_masked_envs() {
    let cfg = ModelConfig::preset("bimrl", 8).expect("bimrl");
    let agent = Agent::new(&cfg, CPU, 2);
    let x = inputs(&agent, 5, 3, &[], &[(0, 0), (0, 1), (0, 2)]);
    let (_, mut state) = agent.model.forward(&x, &agent.model.initial_state(3, CPU));
    // |x| summed per tensor for env i (levels keep envs on axis 1).
    let norms = |s: &RecurrentState, i: i64| -> Vec<f64> {
        let sum = |t: &Tensor| t.abs().sum(Kind::Double).double_value(&[]);
        let mut v = vec![sum(&s.encoder.get(i))];
        for level in [&s.world_model, &s.value_predictor, &s.controller]
            .into_iter()
            .flatten()
        {
            v.push(sum(&level.select(1, i)));
        }
        if let Some(m) = &s.memory {
            v.extend([
                sum(&m.epi_keys.get(i)) + sum(&m.epi_values.get(i)) + sum(&m.hebb_keys.get(i)),
                sum(&m.refs.get(i)),
                sum(&m.len.get(i)),
            ]);
        }
        v
    };
    let before: Vec<Vec<f64>> = (0..3).map(|i| norms(&state, i)).collect();
    state.reset_episode(&[false, true, false]);
    let m = state.memory.as_ref().expect("memory");
    assert_eq!(Vec::<f32>::try_from(&m.len).expect("len"), [5.0, 0.0, 5.0]);
    let mid: Vec<Vec<f64>> = (0..3).map(|i| norms(&state, i)).collect();
    // Env 1 lost its episodic memory only; envs 0 and 2 are untouched.
    assert_eq!(mid[0], before[0]);
    assert_eq!(mid[2], before[2]);
    assert_eq!(mid[1][..4], before[1][..4]);
    assert_eq!(mid[1][4..], [0.0, 0.0, 0.0]);
    state.reset_task(&[true, false, false]);
    let after: Vec<Vec<f64>> = (0..3).map(|i| norms(&state, i)).collect();
    assert!(
        after[0].iter().all(|&x| x == 0.0),
        "env 0 keeps task state: {:?}",
        after[0]
    );
    assert_eq!(after[2], before[2]);
}

/// Passes without a graph reset and read only the leading slots any env
/// has filled (`Memory::span`); that is exact because every slot at or past
/// an env's `len` stays zero, which this checks after a sequence of uneven
/// episodes, with the in-place resets against the full ones.
#[test]
fn work_on_the_memory_span_equals_work_on_the_whole_capacity() {
    let cfg = ModelConfig::preset("bimrl", 12).expect("bimrl");
    let mut agent = Agent::new(&cfg, CPU, 7);
    fit_hebbian_norms(&mut agent);
    let mem = agent.model.memory.as_ref().expect("memory");
    // After 10 steps env 0 is 3 steps into its second episode, env 1 10
    // steps into its first, env 2 one step into a new task: the longest
    // filled episode is 10 slots of 12.
    let x = inputs(&agent, 10, 3, &[(7, 0)], &[(0, 0), (0, 1), (0, 2), (9, 2)]);
    let (_, state) = agent.model.forward(&x, &agent.model.initial_state(3, CPU));
    let ms = state.memory.as_ref().expect("memory state");
    assert_eq!(
        Vec::<f32>::try_from(&ms.len).expect("len"),
        [3.0, 10.0, 1.0]
    );
    let span = mem.span(ms);
    assert_eq!(span, 10);
    let tail = |m: &MemoryState| -> f64 {
        let cap = mem.capacity();
        [&m.epi_keys, &m.epi_values, &m.hebb_keys, &m.hebb_values]
            .iter()
            .map(|t| {
                t.narrow(1, span, cap - span)
                    .abs()
                    .sum(Kind::Double)
                    .double_value(&[])
            })
            .sum::<f64>()
            + m.refs
                .narrow(1, span, cap - span)
                .abs()
                .sum(Kind::Double)
                .double_value(&[])
    };
    assert_eq!(tail(ms), 0.0, "slots past every env's len hold nothing");
    for keep in [[0.0f32, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]] {
        let keep = Tensor::from_slice(&keep);
        let mut full = ms.deep_copy();
        full.reset_task(&keep);
        let mut part = ms.deep_copy();
        part.reset_task_in_place(&keep, mem.span(&part));
        let fields = |m: &MemoryState| {
            vec![
                m.epi_keys.shallow_clone(),
                m.epi_values.shallow_clone(),
                m.hebb_keys.shallow_clone(),
                m.hebb_values.shallow_clone(),
                m.refs.shallow_clone(),
                m.len.shallow_clone(),
                m.hebb.shallow_clone(),
                m.hebb_written.shallow_clone(),
            ]
        };
        for (a, b) in fields(&full).iter().zip(fields(&part)) {
            assert_eq!(max_diff(a, &b), 0.0);
        }
        // The state was not shared: the in-place reset left `ms` alone.
        assert_eq!(
            Vec::<f32>::try_from(&ms.len).expect("len"),
            [3.0, 10.0, 1.0]
        );
    }
}

#[test]
fn hebbian_rule_matches_a_hand_computed_2x2_example() {
    let w = Tensor::from_slice(&[0.0f32, 0.02, 0.01, 0.0]).view([1, 2, 2]);
    let a = Tensor::from_slice(&[1.0f32, 0.5, 0.0, 2.0]).view([2, 2]);
    let b = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0]).view([2, 2]);
    // Two consolidated slots: keys (1, 0), (0, 1); values (1, 2), (3, 4).
    let keys = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0]).view([1, 2, 2]);
    let values = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([1, 2, 2]);
    let corr = keys.transpose(1, 2).bmm(&values);
    let reg = keys.transpose(1, 2).bmm(&keys);
    let rule = HebbianRule {
        w_max: 0.1,
        lr: 0.5,
        steps: 1,
    };
    let got = hebbian_update(
        &w,
        &a,
        &b,
        &corr,
        &reg,
        &rule,
        &Tensor::ones([1, 1, 1], (Kind::Float, CPU)),
    );
    // (w_max − W)ᵀ = [[0.1, 0.09], [0.08, 0.1]]; A·that = [[0.14, 0.14], [0.16, 0.2]];
    // ·C (C = [[1, 2], [3, 4]]) = [[0.56, 0.84], [0.76, 1.12]].
    // B·Wᵀ·R = Wᵀ = [[0, 0.01], [0.02, 0]]; transposed = W = [[0, 0.02], [0.01, 0]].
    // ΔW = [[0.56, 0.82], [0.75, 1.12]]; W + 0.5·ΔW:
    let want = [0.28f32, 0.43, 0.385, 0.56];
    let got: Vec<f32> = Vec::try_from(got.view([-1])).expect("w");
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    // A gate of 0 leaves W alone.
    let same = hebbian_update(
        &w,
        &a,
        &b,
        &corr,
        &reg,
        &rule,
        &Tensor::zeros([1, 1, 1], (Kind::Float, CPU)),
    );
    assert_eq!(max_diff(&same, &w), 0.0);
}

#[test]
fn reference_times_and_consolidation_on_a_hand_made_history() {
    let cfg = ModelConfig::bimrl(6);
    let agent = Agent::new(&cfg, CPU, 0);
    let mem = agent.model.memory.as_ref().expect("memory");
    let mut state = MemoryState::zeros(&cfg, 2, CPU);
    // Env 0: a 4-step episode. Slot i received attention refs[i] over the
    // H_e − i later steps. Env 1: a 1-step episode.
    state.len = Tensor::from_slice(&[4.0f32, 1.0]);
    state.refs = Tensor::from_slice(&[
        1.2f32, 0.9, 0.8, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0,
    ])
    .view([2, 6]);
    let r: Vec<f32> = Vec::try_from(mem.reference_times(&state).view([-1])).expect("r");
    // 1.2/4, 0.9/3, 0.8/2, 0/1 for the filled slots; -inf elsewhere.
    assert!(
        (r[0] - 0.3).abs() < 1e-6
            && (r[1] - 0.3).abs() < 1e-6
            && (r[2] - 0.4).abs() < 1e-6
            && r[3] == 0.0
    );
    assert!(r[4].is_infinite() && r[5].is_infinite());
    assert!((r[6] - 0.3).abs() < 1e-6 && r[7].is_infinite());
    // Top 50%: two slots of env 0 — slot 2 (0.4) and one of the tied 0.3s —
    // and never an unfilled slot; env 1 keeps its single slot.
    let chosen: Vec<f32> = Vec::try_from(mem.consolidation_mask(&state).view([-1])).expect("mask");
    assert_eq!(chosen[2], 1.0);
    assert_eq!(chosen[3], 0.0);
    assert_eq!(chosen[..6].iter().sum::<f32>(), 2.0);
    assert_eq!(chosen[6..], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
}

#[test]
fn kth_nearest_key_distance() {
    // One env, 3 filled slots of 4; query at the origin.
    let keys = Tensor::from_slice(&[3.0f32, 4.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0]).view([1, 4, 2]);
    let filled = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 0.0]).view([1, 4]);
    let query = Tensor::zeros([1, 2], (Kind::Float, CPU));
    let d = |k| kth_nearest_distance(&keys, &filled, &query, k).double_value(&[0]);
    assert!((d(1) - 1.0).abs() < 1e-6);
    assert!((d(2) - 2.0).abs() < 1e-6);
    assert!((d(3) - 5.0).abs() < 1e-6);
    // The unfilled slot at the origin is never the nearest; too few slots → 0.
    assert_eq!(d(4), 0.0);
}

#[test]
fn weights_round_trip_and_refuse_another_config() {
    let cfg = ModelConfig::preset("bimrl", 10).expect("bimrl");
    let agent = Agent::new(&cfg, CPU, 11);
    let dir = std::env::temp_dir().join(format!("bimrl-weights-{}", std::process::id()));
    agent.save(&dir).expect("save");
    let loaded = Agent::load(&dir, CPU).expect("load");
    let x = inputs(&agent, 5, 2, &[], &[(0, 0), (0, 1)]);
    let (a, _) = agent.model.forward(&x, &agent.model.initial_state(2, CPU));
    let (b, _) = loaded
        .model
        .forward(&x, &loaded.model.initial_state(2, CPU));
    assert_eq!(max_diff(&a.logits, &b.logits), 0.0);
    // Same seed, same weights; another seed, other weights.
    let again = Agent::new(&cfg, CPU, 11);
    let (c, _) = again.model.forward(&x, &again.model.initial_state(2, CPU));
    assert_eq!(max_diff(&a.logits, &c.logits), 0.0);
    let other = Agent::new(&cfg, CPU, 12);
    let (d, _) = other.model.forward(&x, &other.model.initial_state(2, CPU));
    assert!(max_diff(&a.logits, &d.logits) > 0.0);
    // Into a different config: the message names what differs.
    let mut small = ModelConfig::preset("bimrl", 10).expect("bimrl");
    small.encoder.hidden = 32;
    let mut wrong = Agent::new(&small, CPU, 0);
    let err = wrong.load_weights(&dir).unwrap_err().to_string();
    assert!(
        err.contains("encoder.hidden") && err.contains("64") && err.contains("32"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn describe_lists_modules_with_parameter_counts() {
    let agent = Agent::new(&ModelConfig::preset("bimrl", 80).expect("bimrl"), CPU, 0);
    let text = agent.describe();
    for module in [
        "encoder",
        "world_model",
        "value_predictor",
        "controller",
        "memory",
        "episodic",
        "hebbian",
        "policy",
    ] {
        assert!(text.contains(module), "{module} missing:\n{text}");
    }
    let total: i64 = agent
        .vs
        .trainable_variables()
        .iter()
        .map(|t| t.size().iter().product::<i64>())
        .sum();
    assert!(agent
        .vs
        .trainable_variables()
        .iter()
        .all(|t| t.requires_grad()));
    assert!(
        text.starts_with(&format!("model (bimrl): {total} parameters")),
        "{text}"
    );
}

#[test]
fn consolidation_uses_the_raw_meta_parameters_and_normalised_keys_and_values() {
    let cfg = ModelConfig::bimrl(6);
    let mut agent = Agent::new(&cfg, CPU, 0);
    fit_hebbian_norms(&mut agent);
    let mem = agent.model.memory.as_ref().expect("memory");
    // Signed meta-parameters: exp(·) or any positivity map would change W.
    tch::no_grad(|| {
        let (mut a, mut b) = (mem.hebbian.a.shallow_clone(), mem.hebbian.b.shallow_clone());
        a.copy_(&((pattern(48, 16, 0.3) - 0.5) * 0.6));
        b.copy_(&((pattern(16, 16, 0.4) - 0.5) * 0.6));
    });
    let mut state = MemoryState::zeros(&cfg, 2, CPU);
    state.len = Tensor::from_slice(&[4.0f32, 2.0]);
    state.hebb_keys = pattern(12, 48, 0.5).view([2, 6, 48]) * 3.0 + 0.5;
    state.hebb_values = pattern(12, 16, 0.6).view([2, 6, 16]) * 0.2 - 0.1;
    state.refs = pattern(2, 6, 0.7);
    state.hebb = (pattern(96, 16, 0.8).view([2, 48, 16]) - 0.5) * 0.02;
    let chosen = mem.consolidation_mask(&state).unsqueeze(2);
    // The statistics the norms were fitted on (count 64, prior count 1e-4).
    let (fit_k, fit_v) = norm_fit_batch();
    let z = |x: &Tensor, fit: &Tensor| {
        let mean = fit.mean_dim(0, false, Kind::Float);
        let std = fit.var_dim(0, false, false).sqrt();
        (x - mean) / std
    };
    let keys = z(&state.hebb_keys, &fit_k) * &chosen;
    let values = z(&state.hebb_values, &fit_v);
    let want = hebbian_update(
        &state.hebb,
        &mem.hebbian.a.detach(),
        &mem.hebbian.b.detach(),
        &keys.transpose(1, 2).bmm(&values),
        &keys.transpose(1, 2).bmm(&keys),
        &HebbianRule {
            w_max: 0.1,
            lr: 1e-4,
            steps: 4,
        },
        &Tensor::ones([2, 1, 1], (Kind::Float, CPU)),
    );
    let ending = Tensor::ones([2], (Kind::Float, CPU));
    let before = state.hebb.shallow_clone();
    let span = mem.span(&state);
    tch::no_grad(|| mem.consolidate(&mut state, &ending, span));
    let moved = (&state.hebb - &before).abs().max().double_value(&[]);
    let off = (&state.hebb - &want).abs().max().double_value(&[]);
    assert!(moved > 1e-4, "the update must move W (moved {moved})");
    assert!(off < 1e-3 * moved, "W off by {off} (moved {moved})");
}

/// Plays one task per seed on `env_id` with the untrained model (every slot
/// of one batch) and returns the largest |W| seen after any consolidation.
fn largest_hebbian_weight(env_id: &str, seeds: u64) -> f64 {
    use crate::sampler::Lockstep;
    use minigrid::{lookup, Action};
    let spec = lookup(env_id).expect("env");
    let cfg = ModelConfig::preset("bimrl", i64::from(spec.max_steps)).expect("bimrl");
    let agent = Agent::new(&cfg, CPU, 9);
    let seeds: Vec<u64> = (1000..1000 + seeds).collect();
    let mut play = Lockstep::new(spec, 4, &seeds);
    let mut state = agent.model.initial_state(seeds.len() as i64, CPU);
    // Uniformly random play from a local stream: diverse keys, and no draw
    // from libtorch's shared generator (tests run in parallel).
    let mut rng = minigrid::splitmix::SplitMix64::for_seed(5);
    let mut largest = 0f64;
    let mut consolidations = 0;
    while !play.finished() {
        let ended = play.episode_boundaries();
        agent
            .model
            .act(&mut state, &play.inputs(cfg.encoder.latent, CPU), true)
            .expect("act");
        // This step consolidated the episodes that just ended.
        let w = &state.memory.as_ref().expect("memory").hebb;
        for (i, _) in ended.iter().enumerate().filter(|(_, &e)| e) {
            largest = largest.max(w.get(i as i64).abs().max().double_value(&[]));
            consolidations += 1;
        }
        let actions: Vec<Action> = seeds
            .iter()
            .map(|_| Action::from_index((rng.next_u64() % 7) as usize).expect("action"))
            .collect();
        play.step(&actions);
    }
    assert_eq!(
        consolidations,
        3 * seeds.len(),
        "{env_id}: three consolidations per task"
    );
    largest
}

#[test]
fn the_hebbian_matrix_stays_bounded_over_whole_tasks() {
    // w_max = 0.1: a stable rule keeps |W| near it; the exp(A), exp(B) rule on
    // raw ReLU keys grew it to hundreds on KeyCorridor within one task.
    for env in ["MiniGrid-KeyCorridorS3R2-v0", "MiniGrid-MultiRoom-N6-v0"] {
        let largest = largest_hebbian_weight(env, 20);
        eprintln!("{env}: max |W| after a consolidation = {largest:.3e}");
        assert!(
            largest.is_finite() && largest <= 1.0,
            "{env}: max |W| = {largest}"
        );
    }
}

#[test]
fn non_finite_weights_are_refused_and_never_panic_when_acting() {
    let cfg = ModelConfig::preset("bimrl", 10).expect("bimrl");
    let good = Agent::new(&cfg, CPU, 1);
    let mut actor = Agent::new(&cfg, CPU, 2);
    let mut blob = Vec::new();
    good.vs.save_to_stream(&mut blob).expect("save");
    actor.load_weights_blob(&blob).expect("finite weights load");
    // One NaN weight anywhere: refused, and nothing of it is loaded.
    let bad = Agent::new(&cfg, CPU, 3);
    let poisoned = bad.vs.variables()["policy.actor_out.weight"].shallow_clone();
    tch::no_grad(|| {
        let _ = poisoned.get(0).get(0).fill_(f64::NAN);
    });
    let mut bad_blob = Vec::new();
    bad.vs.save_to_stream(&mut bad_blob).expect("save");
    let err = actor.load_weights_blob(&bad_blob).unwrap_err().to_string();
    assert!(
        err.contains("policy.actor_out.weight") && err.contains("non-finite"),
        "{err}"
    );
    let x = inputs(&actor, 1, 2, &[], &[(0, 0), (0, 1)]);
    let (want, _) = good.model.forward(&x, &good.model.initial_state(2, CPU));
    let (got, _) = actor.model.forward(&x, &actor.model.initial_state(2, CPU));
    assert_eq!(
        max_diff(&want.logits, &got.logits),
        0.0,
        "the refused blob changed weights"
    );
    // Acting on bad weights is an error naming the env slots, not a panic.
    let mut state = bad.model.initial_state(2, CPU);
    let err = bad.model.act(&mut state, &x, false).unwrap_err();
    assert_eq!(err, super::ActError::NonFiniteLogits { slots: vec![0, 1] });
}
