//! `bimrl_minigrid._native`: the MiniGrid engine (the `minigrid` crate) as a
//! Python extension module. The Gymnasium classes around it live in
//! `bimrl_minigrid/__init__.py`; this module does the stepping.
//!
//! - [`Env`]: one env with minigrid's `reset`/`step` results, observation
//!   dicts built fresh each step (a caller may keep them).
//! - [`VectorEnv`]: N envs stepped in one call with the GIL released, results
//!   written into numpy arrays allocated once (the same arrays every step),
//!   Gymnasium's next-step autoreset.
//! - Either can play meta-RL tasks instead of episodes (`episodes_per_task`):
//!   one layout for N episodes, reseeded before each (`minigrid::MetaTask`).
//!
//! Errors a caller can cause (unknown id, bad action, bad seed, stepping a
//! finished task or an env never reset) are Python exceptions, never panics.

use std::collections::hash_map::RandomState;
use std::hash::{BuildHasher, Hasher};

use minigrid::render::render_full;
use minigrid::splitmix::SplitMix64;
use minigrid::{
    lookup, Action, EnvSpec, MetaTask, MiniGridEnv, Mission, Observation, IMAGE_LEN, VIEW_SIZE,
};
use numpy::ndarray::ArrayView3;
use numpy::{
    PyArray1, PyArray3, PyArray4, PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString, PyTuple};

/// Every id the engine knows, in registry order (Farama ids and `SpecZoo-9x9`).
#[pyfunction]
fn registered_ids() -> Vec<&'static str> {
    minigrid::REGISTRY.iter().map(|spec| spec.id).collect()
}

fn spec_for(env_id: &str) -> PyResult<EnvSpec> {
    lookup(env_id).map_err(|e| PyValueError::new_err(e.to_string()))
}

fn action_from(value: i64) -> PyResult<Action> {
    Action::try_from(value).map_err(|_| {
        PyValueError::new_err(format!(
            "invalid action {value}: MiniGrid actions are 0..=6 \
             (left, right, forward, pickup, drop, toggle, done)"
        ))
    })
}

/// A seed the OS picked, for a task started without one (the engine does the
/// same for a first seedless episode reset, as Python does).
fn os_seed() -> u64 {
    RandomState::new().build_hasher().finish()
}

/// What one step of a slot reports, in Gymnasium's terms.
#[derive(Clone, Copy, Debug, Default)]
struct SlotStep {
    reward: f64,
    /// Gymnasium's flags: in task mode they are set only at the task end.
    terminated: bool,
    truncated: bool,
    /// Index of the episode this step belonged to (0 outside task mode).
    episode: usize,
    /// That episode ended (in task mode the env already shows the next one).
    episode_end: bool,
}

impl SlotStep {
    fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One env: plain episodes, or meta-RL tasks of N episodes on one layout.
// A task also keeps its terminal observation (~150 bytes more). Slots live in
// a Vec, one per env, and are never moved while stepping; a Box would only add
// a pointer chase per step.
#[allow(clippy::large_enum_variant)]
enum Slot {
    Episodes {
        env: MiniGridEnv,
        was_reset: bool,
    },
    Tasks {
        task: MetaTask,
        /// Seeds of the tasks that seedless resets start: a SplitMix64 stream
        /// from the last explicit seed, so a seeded run stays reproducible.
        next_seeds: Option<SplitMix64>,
    },
}

impl Slot {
    fn new(spec: EnvSpec, episodes_per_task: Option<usize>) -> PyResult<Slot> {
        Ok(match episodes_per_task {
            None => Slot::Episodes {
                env: MiniGridEnv::new(spec),
                was_reset: false,
            },
            Some(0) => {
                return Err(PyValueError::new_err(
                    "episodes_per_task must be at least 1",
                ))
            }
            Some(n) => Slot::Tasks {
                task: MetaTask::new(spec, n),
                next_seeds: None,
            },
        })
    }

    /// `reset(seed)`: a new episode (a seedless one continues the env's RNG
    /// stream, as minigrid's does) or a new task on `seed`'s layout.
    fn reset(&mut self, seed: Option<u64>) {
        match self {
            Slot::Episodes { env, was_reset } => {
                env.reset(seed);
                *was_reset = true;
            }
            Slot::Tasks { task, next_seeds } => {
                let seed = match (seed, next_seeds.as_mut()) {
                    (Some(s), _) => s,
                    (None, Some(stream)) => stream.next_u64(),
                    (None, None) => os_seed(),
                };
                *next_seeds = Some(SplitMix64::for_seed(seed));
                task.reset_task(seed);
            }
        }
    }

    fn step(&mut self, action: Action) -> PyResult<SlotStep> {
        match self {
            Slot::Episodes { env, was_reset } => {
                if !*was_reset {
                    return Err(PyRuntimeError::new_err("call reset() before step()"));
                }
                let step = env.step(action);
                Ok(SlotStep {
                    reward: step.reward,
                    terminated: step.terminated,
                    truncated: step.truncated,
                    episode: 0,
                    episode_end: step.done(),
                })
            }
            Slot::Tasks { task, .. } => {
                if task.is_finished() {
                    return Err(PyRuntimeError::new_err(
                        "the task is over (or never started): call reset() before step()",
                    ));
                }
                let step = task.step(action);
                Ok(SlotStep {
                    reward: step.reward,
                    terminated: step.task_end && step.terminated,
                    truncated: step.task_end && step.truncated,
                    episode: step.episode,
                    episode_end: step.episode_end,
                })
            }
        }
    }

    fn env(&self) -> &MiniGridEnv {
        match self {
            Slot::Episodes { env, .. } => env,
            Slot::Tasks { task, .. } => task.env(),
        }
    }

    fn observation(&self) -> &Observation {
        self.env().observation()
    }

    fn terminal_observation(&self) -> Option<&Observation> {
        match self {
            Slot::Episodes { .. } => None,
            Slot::Tasks { task, .. } => Some(task.terminal_observation()),
        }
    }

    fn is_task(&self) -> bool {
        matches!(self, Slot::Tasks { .. })
    }
}

fn image_array<'py>(py: Python<'py>, obs: &Observation) -> Bound<'py, PyArray3<u8>> {
    let view = ArrayView3::from_shape((VIEW_SIZE, VIEW_SIZE, 3), &obs.image[..])
        .expect("an observation is 7x7x3");
    PyArray3::from_array(py, &view)
}

/// The mission as a Python string, made again only when the text changes.
struct MissionText {
    mission: Mission,
    text: Py<PyString>,
}

impl MissionText {
    fn new(py: Python<'_>, mission: Mission) -> MissionText {
        MissionText {
            mission,
            text: PyString::new(py, &mission.to_string()).unbind(),
        }
    }

    fn refresh(&mut self, py: Python<'_>, mission: Mission) {
        if mission != self.mission {
            *self = MissionText::new(py, mission);
        }
    }
}

/// One env (`bimrl_minigrid.MiniGridEnv` wraps it as a `gymnasium.Env`).
#[pyclass(module = "bimrl_minigrid._native")]
struct Env {
    slot: Slot,
    mission: MissionText,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (env_id, episodes_per_task = None))]
    fn new(py: Python<'_>, env_id: &str, episodes_per_task: Option<usize>) -> PyResult<Env> {
        let slot = Slot::new(spec_for(env_id)?, episodes_per_task)?;
        let mission = MissionText::new(py, slot.env().mission());
        Ok(Env { slot, mission })
    }

    /// `reset(seed=None) -> (obs, info)`.
    #[pyo3(signature = (seed = None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        self.slot.reset(seed);
        self.mission.refresh(py, self.slot.env().mission());
        let info = PyDict::new(py);
        if self.slot.is_task() {
            info.set_item(intern!(py, "episode"), 0)?;
        }
        Ok((self.obs_dict(py, self.slot.observation())?, info))
    }

    /// `step(action) -> (obs, reward, terminated, truncated, info)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: i64,
    ) -> PyResult<(Bound<'py, PyDict>, f64, bool, bool, Bound<'py, PyDict>)> {
        let step = self.slot.step(action_from(action)?)?;
        let info = PyDict::new(py);
        if self.slot.is_task() {
            info.set_item(intern!(py, "episode"), step.episode)?;
            info.set_item(intern!(py, "episode_end"), step.episode_end)?;
            if step.episode_end && !step.done() {
                // The env already shows the next episode of the same layout.
                self.mission.refresh(py, self.slot.env().mission());
                if let Some(terminal) = self.slot.terminal_observation() {
                    info.set_item(
                        intern!(py, "terminal_observation"),
                        self.obs_dict(py, terminal)?,
                    )?;
                }
            }
        }
        let obs = self.obs_dict(py, self.slot.observation())?;
        Ok((obs, step.reward, step.terminated, step.truncated, info))
    }

    /// The full grid as an RGB image `[height * 32, width * 32, 3]`.
    fn render<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<u8>> {
        let image = render_full(self.slot.env());
        let view = ArrayView3::from_shape((image.height, image.width, 3), &image.pixels[..])
            .expect("render_full returns height x width x 3 bytes");
        PyArray3::from_array(py, &view)
    }

    /// `Grid.encode()` of the full grid, `[width, height, 3]` (as minigrid's).
    fn grid_encoding<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<u8>> {
        let grid = self.slot.env().grid();
        let flat: Vec<u8> = grid.encode().into_iter().flatten().flatten().collect();
        let view = ArrayView3::from_shape((grid.width(), grid.height(), 3), &flat[..])
            .expect("width x height x 3 codes");
        PyArray3::from_array(py, &view)
    }

    /// The agent's cell `(x, y)`.
    #[getter]
    fn agent_pos(&self) -> (i32, i32) {
        self.slot.env().agent_pos()
    }

    /// The agent's direction (0 east, 1 south, 2 west, 3 north).
    #[getter]
    fn agent_dir(&self) -> u8 {
        self.slot.env().agent_dir()
    }

    /// Steps taken in the current episode.
    #[getter]
    fn step_count(&self) -> u32 {
        self.slot.env().step_count()
    }

    /// The registered id.
    #[getter]
    fn env_id(&self) -> &'static str {
        self.slot.env().spec().id
    }

    /// Grid width.
    #[getter]
    fn width(&self) -> usize {
        self.slot.env().spec().width
    }

    /// Grid height.
    #[getter]
    fn height(&self) -> usize {
        self.slot.env().spec().height
    }

    /// Steps until an episode is truncated.
    #[getter]
    fn max_steps(&self) -> u32 {
        self.slot.env().spec().max_steps
    }
}

impl Env {
    fn obs_dict<'py>(&self, py: Python<'py>, obs: &Observation) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        dict.set_item(intern!(py, "image"), image_array(py, obs))?;
        dict.set_item(intern!(py, "direction"), obs.direction)?;
        dict.set_item(intern!(py, "mission"), self.mission.text.bind(py))?;
        Ok(dict)
    }
}

/// The arrays a vector step writes, allocated once; every step returns them.
struct Buffers {
    image: Py<PyArray4<u8>>,
    direction: Py<PyArray1<i64>>,
    reward: Py<PyArray1<f64>>,
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    episode: Py<PyArray1<i64>>,
    episode_end: Py<PyArray1<bool>>,
}

/// N envs stepped together (`bimrl_minigrid.VectorEnv` wraps it as a
/// `gymnasium.vector.VectorEnv`).
#[pyclass(module = "bimrl_minigrid._native")]
struct VectorEnv {
    slots: Vec<Slot>,
    /// Seed of env i's first reset is `seed + i` when reset gets none.
    seed: Option<u64>,
    ever_reset: bool,
    /// Next-step autoreset: env i ended last step and resets on this one.
    autoreset: Vec<bool>,
    /// Which envs were reset during the last call (their missions may change).
    was_reset: Vec<bool>,
    actions: Vec<Action>,
    missions: Vec<MissionText>,
    buffers: Buffers,
}

/// The results of stepping every slot; written without the GIL.
struct StepOut<'a> {
    image: &'a mut [u8],
    direction: &'a mut [i64],
    reward: &'a mut [f64],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
    episode: &'a mut [i64],
    episode_end: &'a mut [bool],
}

fn step_all(
    slots: &mut [Slot],
    actions: &[Action],
    autoreset: &mut [bool],
    was_reset: &mut [bool],
    out: StepOut<'_>,
) -> PyResult<()> {
    for (i, slot) in slots.iter_mut().enumerate() {
        let step = if autoreset[i] {
            slot.reset(None);
            was_reset[i] = true;
            autoreset[i] = false;
            SlotStep::default()
        } else {
            was_reset[i] = false;
            let step = slot.step(actions[i])?;
            autoreset[i] = step.done();
            step
        };
        let obs = slot.observation();
        out.image[i * IMAGE_LEN..(i + 1) * IMAGE_LEN].copy_from_slice(&obs.image);
        out.direction[i] = i64::from(obs.direction);
        out.reward[i] = step.reward;
        out.terminated[i] = step.terminated;
        out.truncated[i] = step.truncated;
        out.episode[i] = step.episode as i64;
        out.episode_end[i] = step.episode_end;
    }
    Ok(())
}

fn borrow_err(e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(format!("a VectorEnv result array is in use elsewhere: {e}"))
}

#[pymethods]
impl VectorEnv {
    #[new]
    #[pyo3(signature = (env_id, num_envs, seed = None, episodes_per_task = None))]
    fn new(
        py: Python<'_>,
        env_id: &str,
        num_envs: usize,
        seed: Option<u64>,
        episodes_per_task: Option<usize>,
    ) -> PyResult<VectorEnv> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let spec = spec_for(env_id)?;
        let slots = (0..num_envs)
            .map(|_| Slot::new(spec, episodes_per_task))
            .collect::<PyResult<Vec<_>>>()?;
        let missions = slots
            .iter()
            .map(|s| MissionText::new(py, s.env().mission()))
            .collect();
        let n = num_envs;
        let buffers = Buffers {
            image: PyArray4::zeros(py, [n, VIEW_SIZE, VIEW_SIZE, 3], false).unbind(),
            direction: PyArray1::zeros(py, n, false).unbind(),
            reward: PyArray1::zeros(py, n, false).unbind(),
            terminated: PyArray1::from_vec(py, vec![false; n]).unbind(),
            truncated: PyArray1::from_vec(py, vec![false; n]).unbind(),
            episode: PyArray1::zeros(py, n, false).unbind(),
            episode_end: PyArray1::from_vec(py, vec![false; n]).unbind(),
        };
        Ok(VectorEnv {
            slots,
            seed,
            ever_reset: false,
            autoreset: vec![false; n],
            was_reset: vec![false; n],
            actions: vec![Action::Done; n],
            missions,
            buffers,
        })
    }

    /// `reset(seeds=None) -> (obs, info)`; `seeds` holds one seed (or None)
    /// per env. Without any, a first reset uses `seed + i`.
    #[pyo3(signature = (seeds = None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Option<Vec<Option<u64>>>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        let n = self.slots.len();
        let seeds = match seeds {
            Some(seeds) if seeds.len() != n => {
                return Err(PyValueError::new_err(format!(
                    "expected {n} seeds (one per env), got {}",
                    seeds.len()
                )))
            }
            Some(seeds) => seeds,
            None if !self.ever_reset => (0..n as u64)
                .map(|i| self.seed.map(|s| s.wrapping_add(i)))
                .collect(),
            None => vec![None; n],
        };
        self.ever_reset = true;
        let mut image = self
            .buffers
            .image
            .bind(py)
            .try_readwrite()
            .map_err(borrow_err)?;
        let mut direction = self
            .buffers
            .direction
            .bind(py)
            .try_readwrite()
            .map_err(borrow_err)?;
        let image = image.as_slice_mut().map_err(borrow_err)?;
        let direction = direction.as_slice_mut().map_err(borrow_err)?;
        for (i, (slot, seed)) in self.slots.iter_mut().zip(seeds).enumerate() {
            slot.reset(seed);
            let obs = slot.observation();
            image[i * IMAGE_LEN..(i + 1) * IMAGE_LEN].copy_from_slice(&obs.image);
            direction[i] = i64::from(obs.direction);
            self.missions[i].refresh(py, slot.env().mission());
        }
        self.autoreset.fill(false);
        let info = PyDict::new(py);
        if self.slots[0].is_task() {
            info.set_item(intern!(py, "episode"), self.buffers.episode.bind(py))?;
        }
        Ok((self.obs_dict(py)?, info))
    }

    /// `step(actions) -> (obs, rewards, terminated, truncated, info)`, with
    /// one action per env (a sequence or an integer array).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyDict>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyDict>,
    )> {
        if !self.ever_reset {
            return Err(PyRuntimeError::new_err("call reset() before step()"));
        }
        self.read_actions(actions)?;
        let b = &self.buffers;
        let (image, direction, reward) =
            (b.image.bind(py), b.direction.bind(py), b.reward.bind(py));
        let (terminated, truncated) = (b.terminated.bind(py), b.truncated.bind(py));
        let (episode, episode_end) = (b.episode.bind(py), b.episode_end.bind(py));
        {
            let mut image = image.try_readwrite().map_err(borrow_err)?;
            let mut direction = direction.try_readwrite().map_err(borrow_err)?;
            let mut reward = reward.try_readwrite().map_err(borrow_err)?;
            let mut terminated = terminated.try_readwrite().map_err(borrow_err)?;
            let mut truncated = truncated.try_readwrite().map_err(borrow_err)?;
            let mut episode = episode.try_readwrite().map_err(borrow_err)?;
            let mut episode_end = episode_end.try_readwrite().map_err(borrow_err)?;
            let out = StepOut {
                image: image.as_slice_mut().map_err(borrow_err)?,
                direction: direction.as_slice_mut().map_err(borrow_err)?,
                reward: reward.as_slice_mut().map_err(borrow_err)?,
                terminated: terminated.as_slice_mut().map_err(borrow_err)?,
                truncated: truncated.as_slice_mut().map_err(borrow_err)?,
                episode: episode.as_slice_mut().map_err(borrow_err)?,
                episode_end: episode_end.as_slice_mut().map_err(borrow_err)?,
            };
            let (slots, actions) = (&mut self.slots, &self.actions);
            let (autoreset, was_reset) = (&mut self.autoreset, &mut self.was_reset);
            py.detach(|| step_all(slots, actions, autoreset, was_reset, out))?;
        }
        for (i, slot) in self.slots.iter().enumerate() {
            if self.was_reset[i] || slot.is_task() {
                self.missions[i].refresh(py, slot.env().mission());
            }
        }
        let info = PyDict::new(py);
        if self.slots[0].is_task() {
            info.set_item(intern!(py, "episode"), episode)?;
            info.set_item(intern!(py, "episode_end"), episode_end)?;
        }
        Ok((
            self.obs_dict(py)?,
            reward.clone(),
            terminated.clone(),
            truncated.clone(),
            info,
        ))
    }

    /// Number of envs.
    #[getter]
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// The registered id.
    #[getter]
    fn env_id(&self) -> &'static str {
        self.slots[0].env().spec().id
    }
}

impl VectorEnv {
    fn read_actions(&mut self, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        let n = self.slots.len();
        let check_len = |got: usize| {
            if got == n {
                Ok(())
            } else {
                Err(PyValueError::new_err(format!(
                    "expected {n} actions (one per env), got {got}"
                )))
            }
        };
        // The fast path: an int64 array, as action_space.sample() gives.
        if let Ok(array) = actions.extract::<PyReadonlyArray1<'_, i64>>() {
            check_len(array.len())?;
            let values = array.as_array();
            for (slot, &value) in self.actions.iter_mut().zip(values.iter()) {
                *slot = action_from(value)?;
            }
            return Ok(());
        }
        let values: Vec<i64> = actions.extract().map_err(|_| {
            PyValueError::new_err(format!(
                "actions must be {n} integers (a sequence or an integer array)"
            ))
        })?;
        check_len(values.len())?;
        for (slot, value) in self.actions.iter_mut().zip(values) {
            *slot = action_from(value)?;
        }
        Ok(())
    }

    fn obs_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        dict.set_item(intern!(py, "image"), self.buffers.image.bind(py))?;
        dict.set_item(intern!(py, "direction"), self.buffers.direction.bind(py))?;
        let missions = PyTuple::new(py, self.missions.iter().map(|m| m.text.bind(py)))?;
        dict.set_item(intern!(py, "mission"), missions)?;
        Ok(dict)
    }
}

/// Image shape and layout constants, for the Python side's spaces.
#[pyfunction]
fn view_size() -> usize {
    VIEW_SIZE
}

/// The module: `Env`, `VectorEnv`, `registered_ids()`, `view_size()`.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VectorEnv>()?;
    m.add_function(wrap_pyfunction!(registered_ids, m)?)?;
    m.add_function(wrap_pyfunction!(view_size, m)?)?;
    Ok(())
}
