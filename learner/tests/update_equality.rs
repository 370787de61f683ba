//! One learner update, for every variant, equals the reference update that
//! the code before the performance work computed (same weights, same batch,
//! same seeds): each weight tensor's change (its norm and four fixed random
//! projections of it) within 1e-4 relative, with an absolute floor of 1e-4
//! of the variant's largest change for tensors that barely move, and every
//! loss statistic within 3e-2 relative. So an optimisation that changes what an update computes
//! fails here, and study results stay comparable across optimisations.
//!
//! Why not tighter: libtorch picks its CPU kernels by processor, and the
//! same code and reference differ by up to ~3e-5 relative in the losses on
//! another CPU (seen: the reference written on the second session's machine,
//! checked on an AMD EPYC in the third, at the reference's own commit), and
//! by ~30% in the ~1e-6-sized changes of near-frozen biases.
//!
//! The reference lives in `tests/fixtures/update_reference.json`. It was
//! written by this test with `BIMRL_WRITE_UPDATE_REFERENCE=1` on the code of
//! the commit that added it; rewrite it only for a change that is meant to
//! alter the update (and say so in the commit).
//!
//! Alone in its test binary: libtorch's global RNG (weight init, the
//! latent noise, sampled actions) is then used by one thread only, so the
//! weights and the batch are the same on every run.

use std::collections::BTreeMap;
use std::path::PathBuf;

use common::rollout::TaskTrajectory;
use common::sampler::{Sampler, SeedStream};
use learner::config::TrainConfig;
use learner::update::Learner;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

const REL_TOL: f64 = 1e-4;
/// Loss statistics: the policy surrogate and approx-KL are means of terms
/// that nearly cancel (~1e-4 of the total loss), and the gradient norm of
/// later minibatches follows Adam's first steps, which turn sign noise in
/// tiny gradients into full-size steps; across CPUs they differ by up to 1%
/// (seen 0.94%). The weight changes above are the strict check.
const STATS_REL_TOL: f64 = 3e-2;
/// Of the variant's largest change norm: the floor for tensors that barely
/// move, whose float noise is large relative to their own change.
const FLOOR_OF_LARGEST: f64 = 1e-4;
const PROJECTIONS: usize = 4;

#[derive(Serialize, Deserialize, Debug)]
struct TensorChange {
    norm: f64,
    projections: Vec<f64>,
}

#[derive(Serialize, Deserialize, Debug)]
struct VariantReference {
    stats: BTreeMap<String, f64>,
    changes: BTreeMap<String, TensorChange>,
}

fn fixture_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/update_reference.json")
}

/// A small run with the default config's shape: two epochs of two
/// minibatches, buffer tasks in the ELBO, every loss on.
fn config(variant: &str, update_threads: usize) -> TrainConfig {
    let text = format!(
        "[run]\nenv_id = \"MiniGrid-MultiRoom-N4-S5-v1\"\nseed = 11\nupdate_threads = {update_threads}\n\
                [sampler]\nnum_envs = 6\ntasks_per_update = 6\n\
                [ppo]\nminibatches = 2\nepochs = 2\n\
                [elbo]\nelbo_times = 6\ndecode_times = 6\nbuffer_tasks_per_minibatch = 2\n\
                [value_prediction]\ntimes = 6\ndecode_times = 6\n[eval]\ntasks = 2\n"
    );
    TrainConfig::resolve(variant, Some(&text)).expect("config")
}

fn collect(learner: &Learner, first_seed: u64) -> Vec<TaskTrajectory> {
    let spec = minigrid::lookup(&learner.cfg.run.env_id).expect("env id");
    let n = learner.cfg.sampler.tasks_per_update;
    let mut sampler = Sampler::new(
        &learner.agent.model,
        spec,
        learner.cfg.run.episodes_per_task,
        n,
        SeedStream::training(first_seed, 1),
        Device::Cpu,
    );
    let mut tasks = Vec::new();
    sampler
        .run_round(&learner.agent.model, learner.version(), n, |t| {
            tasks.push(t)
        })
        .expect("acting");
    tasks
}

/// Every weight and buffer of the agent and the training heads, by name.
fn snapshot(learner: &Learner) -> BTreeMap<String, Vec<f64>> {
    let mut out = BTreeMap::new();
    let mut add = |prefix: &str, vars: std::collections::HashMap<String, Tensor>| {
        for (name, t) in vars {
            let flat = t.detach().to_kind(Kind::Double).flatten(0, -1);
            out.insert(
                format!("{prefix}{name}"),
                Vec::<f64>::try_from(&flat).expect("f64 values"),
            );
        }
    };
    add("agent/", learner.agent.vs.variables());
    add("heads/", learner.decoders_vs.variables());
    if let Some(rnd) = &learner.rnd {
        add("rnd/", rnd.predictor_vs.variables());
    }
    out
}

/// ±1 weights from a fixed xorshift stream per (tensor, projection).
fn signs(name: &str, j: usize, n: usize) -> impl Iterator<Item = f64> {
    let mut s: u64 = name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    }) ^ (j as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    (0..n).map(move |_| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        if s & 1 == 0 {
            1.0
        } else {
            -1.0
        }
    })
}

fn changes(
    before: &BTreeMap<String, Vec<f64>>,
    after: &BTreeMap<String, Vec<f64>>,
) -> BTreeMap<String, TensorChange> {
    before
        .iter()
        .map(|(name, b)| {
            let a = &after[name];
            let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
            let norm = d.iter().map(|x| x * x).sum::<f64>().sqrt();
            let projections = (0..PROJECTIONS)
                .map(|j| signs(name, j, d.len()).zip(&d).map(|(c, x)| c * x).sum())
                .collect();
            (name.clone(), TensorChange { norm, projections })
        })
        .collect()
}

fn one_update(variant: &str, update_threads: usize) -> VariantReference {
    let mut learner = Learner::new(config(variant, update_threads), Device::Cpu).expect("learner");
    // A first update fills the VAE buffer and moves the normalisers, so the
    // compared update has buffer tasks and non-trivial statistics.
    let warm = collect(&learner, 0);
    learner.update(&warm);
    let tasks = collect(&learner, 1000);
    let before = snapshot(&learner);
    let stats = learner.update(&tasks);
    let after = snapshot(&learner);
    VariantReference {
        stats: stats
            .into_iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, v)| (k.to_owned(), v))
            .collect(),
        changes: changes(&before, &after),
    }
}

fn close(got: f64, want: f64, scale: f64, floor: f64) -> bool {
    (got - want).abs() <= REL_TOL * scale.abs() + floor + 1e-9
}

#[test]
fn one_update_equals_the_reference_update_for_every_variant() {
    tch::set_num_threads(1);
    let mut computed = BTreeMap::new();
    for variant in common::model::PRESETS {
        computed.insert(variant.to_string(), one_update(variant, 1));
    }
    let path = fixture_path();
    if std::env::var_os("BIMRL_WRITE_UPDATE_REFERENCE").is_some() {
        std::fs::create_dir_all(path.parent().expect("fixture dir")).expect("mkdir");
        let text = serde_json::to_string_pretty(&computed).expect("json");
        std::fs::write(&path, text).expect("write reference");
        eprintln!("wrote {}", path.display());
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (write it with BIMRL_WRITE_UPDATE_REFERENCE=1 on the reference code)",
            path.display()
        )
    });
    let reference: BTreeMap<String, VariantReference> =
        serde_json::from_str(&text).expect("reference parses");
    let mut failures = Vec::new();
    for (variant, want) in &reference {
        let got = computed
            .get(variant)
            .unwrap_or_else(|| panic!("variant {variant} of the reference is no longer a preset"));
        compare(variant, got, want, &mut failures);
    }
    // The same update with its passes split by lanes over two threads
    // (`run.update_threads`), for a variant with and one without BRIM.
    for variant in ["bimrl", "varibad-bebold"] {
        let got = one_update(variant, 2);
        let label = format!("{variant} (update_threads = 2)");
        compare(&label, &got, &reference[variant], &mut failures);
    }
    assert!(
        failures.is_empty(),
        "{} differences from the reference update:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// Records in `failures` every way `got` differs from `want`.
fn compare(
    variant: &str,
    got: &VariantReference,
    want: &VariantReference,
    failures: &mut Vec<String>,
) {
    for (k, &w) in &want.stats {
        match got.stats.get(k) {
            Some(&g) if (g - w).abs() <= STATS_REL_TOL * w.abs() + 1e-9 => {}
            other => failures.push(format!("{variant} stat {k}: {other:?} vs {w}")),
        }
    }
    let largest = want.changes.values().map(|c| c.norm).fold(0.0, f64::max);
    let floor = FLOOR_OF_LARGEST * largest;
    for (name, w) in &want.changes {
        let Some(g) = got.changes.get(name) else {
            failures.push(format!("{variant} {name}: no such tensor now"));
            continue;
        };
        // A random ±1 projection of an error e is about ‖e‖ in size.
        let ok = close(g.norm, w.norm, w.norm, floor)
            && g.projections
                .iter()
                .zip(&w.projections)
                .all(|(a, b)| close(*a, *b, 4.0 * w.norm, floor));
        if !ok {
            failures.push(format!(
                "{variant} {name}: change norm {} vs {}, projections {:?} vs {:?}",
                g.norm, w.norm, g.projections, w.projections
            ));
        }
    }
    if got.changes.len() != want.changes.len() {
        failures.push(format!(
            "{variant}: {} tensors now, {} in the reference",
            got.changes.len(),
            want.changes.len()
        ));
    }
}
