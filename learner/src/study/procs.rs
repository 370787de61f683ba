//! The processes of one study run, which the study loop treats as one unit:
//! an in-process training child, or a learner serving gRPC on a local port
//! with its actor children (a group's `actors = N`). A unit is started,
//! polled (an actor that exits while its learner trains is started again,
//! as a cluster would replace it), stopped (SIGTERM to every process: the
//! learner finishes its update and checkpoints) or killed.
//!
//! A distributed run's processes stop when the study process dies
//! (`--exit-with-parent`: the learner checkpoints as on SIGTERM): its
//! learner would otherwise wait for actors that died, or its actors retry
//! a learner that finished, forever. An in-process child has no partner to
//! lose, so it finishes its run as an orphan.

use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};

use anyhow::{bail, Context, Result};
use tokio::process::{Child, Command};

use super::{StudyRun, StudySpec, LOCK_FILE};
use crate::config::TrainConfig;
use crate::distributed::ADDR_FILE;

/// An actor that exits this many times in one study session fails its run
/// (a wrong binary or a refused connection, not churn).
const MAX_ACTOR_EXITS: u32 = 5;

/// glibc's variable for the size from which `malloc` maps memory of its
/// own instead of carving it from the heap.
const MMAP_THRESHOLD: &str = "MALLOC_MMAP_THRESHOLD_";

/// The allocator setting a study's learners run with, unless the study's
/// own environment sets it (then the children inherit that). glibc's
/// threshold is dynamic: once a large block is freed it rises (to 32 MiB),
/// so the update's big, short-lived tensors come from the heap, which
/// fragments and keeps its high-water mark; pinned, the blocks above it are
/// mapped and unmapped, and returned to the system. On KeyCorridorS3R2 a
/// VariBAD+BeBold run peaked at 1.97 GiB pinned at 128 KiB against
/// 2.39 GiB unpinned, and a HyperX run at 1.82 GiB pinned at 4 MiB against
/// 1.80 at 128 KiB. The pin is 2 MiB, where libtorch's huge pages start
/// ([`common::edge::enable_huge_pages`]): every mapped tensor faults in
/// 2 MiB pages, and the many smaller ones, which at 128 KiB were mapped and
/// faulted in 4 KiB pages each time, stay in the heap (page faults fell
/// from ~14 % of an N4-S5 learner's CPU time to ~4 %; docs/performance.md,
/// "Huge pages"). The soak drill pins 128 KiB for its own RSS-floor test.
fn learner_allocator_env(set_by_user: bool) -> Option<(&'static str, &'static str)> {
    (!set_by_user).then_some((MMAP_THRESHOLD, "2097152"))
}

/// The binaries a study starts.
#[derive(Clone, Debug)]
pub struct Binaries {
    /// `learner`: every run's trainer.
    pub learner: PathBuf,
    /// `actor`: a distributed run's acting processes.
    pub actor: PathBuf,
}

/// One running study run: its trainer and, distributed, its actors.
pub(super) struct RunProcs {
    trainer: Child,
    actors: Vec<ActorProc>,
    /// A distributed run's actors' arguments until its learner has
    /// published its address (then `--learner-addr` joins them).
    waiting: Option<Vec<Vec<String>>>,
    actor_bin: PathBuf,
    dir: PathBuf,
    /// Why the run failed although its trainer may still be exiting.
    failure: Option<String>,
}

struct ActorProc {
    child: Child,
    args: Vec<String>,
    log: PathBuf,
    exits: u32,
}

/// Starts `run`'s processes (the trainer's pid goes into the run's lock).
pub(super) fn spawn(
    spec: &StudySpec,
    run: &StudyRun,
    out: &Path,
    bins: &Binaries,
) -> Result<RunProcs> {
    let dir = run.dir(out);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let config = spec.run_config(run);
    let cfg_path = dir.join("study-run.toml");
    std::fs::write(&cfg_path, &config)
        .with_context(|| format!("writing {}", cfg_path.display()))?;
    let mut cmd = Command::new(&bins.learner);
    let mut actor_args = Vec::new();
    if run.actors == 0 {
        cmd.arg("--in-process");
    } else {
        if !bins.actor.is_file() {
            bail!(
                "no actor binary at {} (a distributed run starts the actor found beside the learner)",
                bins.actor.display()
            );
        }
        let num_envs = TrainConfig::resolve(&run.variant, Some(&config))
            .context("resolving the run's config")?
            .sampler
            .num_envs;
        // Port 0: the learner binds a free port itself and publishes it in
        // its run dir; the actors start once it does (`poll`).
        match std::fs::remove_file(dir.join(ADDR_FILE)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("removing the old {ADDR_FILE}"));
            }
            _ => {}
        }
        cmd.arg("--port").arg("0").arg("--exit-with-parent");
        if let Some(lag) = run.max_policy_lag {
            cmd.arg("--max-policy-lag").arg(lag.to_string());
        }
        for k in 1..=run.actors {
            actor_args.push(vec![
                "--num-envs".to_owned(),
                num_envs.to_string(),
                "--threads".to_owned(),
                "1".to_owned(),
                "--actor-id".to_owned(),
                format!("study-{}-{k}", run.label().replace(' ', "-")),
                "--seed".to_owned(),
                seed_slot(run.seed, k).to_string(),
                "--exit-with-parent".to_owned(),
            ]);
        }
    }
    cmd.arg("--resume")
        .arg("--variant")
        .arg(&run.variant)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--run-dir")
        .arg(&dir)
        .arg("--checkpoint-every")
        .arg(spec.checkpoint_every.unwrap_or(5).to_string());
    if let Some((key, value)) = learner_allocator_env(std::env::var_os(MMAP_THRESHOLD).is_some()) {
        cmd.env(key, value);
    }
    let log = dir.join("train.log");
    redirect(&mut cmd, &log)?;
    let trainer = cmd
        .spawn()
        .with_context(|| format!("running {}", bins.learner.display()))?;
    if let Some(pid) = trainer.id() {
        std::fs::write(dir.join(LOCK_FILE), format!("{pid}\n")).context("writing the lock")?;
    }
    Ok(RunProcs {
        trainer,
        actors: Vec::new(),
        waiting: (!actor_args.is_empty()).then_some(actor_args),
        actor_bin: bins.actor.clone(),
        dir,
        failure: None,
    })
}

impl RunProcs {
    fn start_actor(&self, args: &[String], log: &Path) -> Result<Child> {
        let mut cmd = Command::new(&self.actor_bin);
        cmd.args(args);
        redirect(&mut cmd, log)?;
        cmd.spawn()
            .with_context(|| format!("running {}", self.actor_bin.display()))
    }

    /// The trainer's exit status once it has exited (its actors are then
    /// stopped), with the failure that made the study stop it, if any. The
    /// actors start once the learner serves; one that exited meanwhile is
    /// started again.
    pub(super) async fn poll(&mut self) -> Result<Option<(ExitStatus, Option<String>)>> {
        if let Some(status) = self.trainer.try_wait().context("watching a run")? {
            self.kill_actors().await;
            return Ok(Some((status, self.failure.take())));
        }
        if let Some(port) = self.waiting.as_ref().and_then(|_| served_port(&self.dir)) {
            let addr = format!("http://127.0.0.1:{port}");
            for (k, mut args) in self.waiting.take().into_iter().flatten().enumerate() {
                args.splice(0..0, ["--learner-addr".to_owned(), addr.clone()]);
                let log = self.dir.join(format!("actor-{}.log", k + 1));
                let child = self.start_actor(&args, &log)?;
                self.actors.push(ActorProc {
                    child,
                    args,
                    log,
                    exits: 0,
                });
            }
        }
        for i in 0..self.actors.len() {
            let Some(status) = self.actors[i]
                .child
                .try_wait()
                .context("watching an actor")?
            else {
                continue;
            };
            let actor = &mut self.actors[i];
            actor.exits += 1;
            let why = format!(
                "actor {} exited ({status}); {}",
                i + 1,
                super::last_line(&actor.log)
            );
            if actor.exits >= MAX_ACTOR_EXITS {
                if self.failure.is_none() {
                    self.failure = Some(format!("{why} ({MAX_ACTOR_EXITS} times)"));
                    self.signal_all();
                }
                continue;
            }
            tracing::warn!(run = %self.dir.display(), "{why}: starting it again");
            let (args, log) = (actor.args.clone(), actor.log.clone());
            self.actors[i].child = self.start_actor(&args, &log)?;
        }
        Ok(None)
    }

    /// SIGTERM to the trainer and every actor: the trainer checkpoints
    /// after its update in progress and exits.
    pub(super) fn signal_all(&self) {
        #[cfg(unix)]
        {
            use nix::sys::signal::{kill, Signal};
            use nix::unistd::Pid;
            let pids = std::iter::once(&self.trainer)
                .chain(self.actors.iter().map(|a| &a.child))
                .filter_map(|c| c.id().and_then(|p| i32::try_from(p).ok()));
            for pid in pids {
                let _ = kill(Pid::from_raw(pid), Signal::SIGTERM);
            }
        }
    }

    /// Waits until every process has exited.
    pub(super) async fn wait(&mut self) {
        let _ = self.trainer.wait().await;
        for a in &mut self.actors {
            let _ = a.child.wait().await;
        }
    }

    /// Kills every process and reaps it.
    pub(super) async fn kill(&mut self) {
        let _ = self.trainer.start_kill();
        let _ = self.trainer.wait().await;
        self.kill_actors().await;
    }

    async fn kill_actors(&mut self) {
        for a in &mut self.actors {
            let _ = a.child.start_kill();
            let _ = a.child.wait().await;
        }
    }
}

/// stdout and stderr appended to `log`, stdin closed, one libtorch thread,
/// killed when the study drops it.
fn redirect(cmd: &mut Command, log: &Path) -> Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    cmd.env("OMP_NUM_THREADS", "1")
        .stdin(Stdio::null())
        .stdout(file.try_clone().context("duplicating the log handle")?)
        .stderr(file)
        .kill_on_drop(true);
    Ok(())
}

/// The port in the learner's published address, once it serves.
fn served_port(dir: &Path) -> Option<u16> {
    let text = std::fs::read_to_string(dir.join(ADDR_FILE)).ok()?;
    text.trim()
        .parse::<std::net::SocketAddr>()
        .ok()
        .map(|a| a.port())
}

/// The actor's seed-stream slot (`actor --seed`, 0..2^24), fixed by (run
/// seed, actor) so a rerun replays the same training tasks; distinct for
/// seeds below 2^18 with up to 63 actors each.
fn seed_slot(seed: i64, actor: usize) -> u64 {
    const SLOTS: i64 = 1 << 24;
    (seed.wrapping_mul(64).wrapping_add(actor as i64)).rem_euclid(SLOTS) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learners_pin_the_mmap_threshold_unless_the_user_set_it() {
        assert_eq!(
            learner_allocator_env(false),
            Some(("MALLOC_MMAP_THRESHOLD_", "2097152"))
        );
        assert_eq!(learner_allocator_env(true), None);
    }

    #[test]
    fn actors_of_runs_get_distinct_seed_slots_in_range() {
        let mut seen = std::collections::BTreeSet::new();
        for seed in [-3, 0, 1, 2, 73, i64::MAX] {
            for actor in 1..=4 {
                let slot = seed_slot(seed, actor);
                assert!(slot < 1 << 24, "{slot}");
                assert!(seen.insert(slot), "seed {seed} actor {actor}: {slot} twice");
            }
        }
    }
}
