//! Hand-written conversions between the protobuf messages and the domain
//! types: whole-task trajectories and the handshake reply.
//!
//! Decoding is where untrusted bytes become domain values, so every decode
//! checks shapes against what the run expects ([`TrajectoryShape`]) and calls
//! [`TaskTrajectory::validate`]; a value that leaves this module is well
//! formed. Encoding cannot fail: the domain types are already valid.

use bytes::Bytes;

use super::pb;
use crate::model::ModelConfig;
use crate::rollout::{PolicyVersion, TaskTrajectory, TrajectoryError};

/// What the learner expects of every trajectory of the run (from its
/// handshake reply).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrajectoryShape {
    /// Floats of latent noise per step.
    pub latent: usize,
    /// H+: the most steps a task may have.
    pub horizon: usize,
}

/// Why a message from the wire cannot become a domain value.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum WireError {
    /// A required sub-message is absent.
    #[error("missing field {0}")]
    Missing(&'static str),
    /// The trajectory is malformed.
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    /// A scalar field has a value the protocol does not allow.
    #[error("field {field} = {value}: {why}")]
    Invalid {
        /// Field name.
        field: &'static str,
        /// The offending value.
        value: String,
        /// What is allowed.
        why: &'static str,
    },
}

impl WireError {
    /// A short, fixed label naming the kind of error: the `reason` label of
    /// the learner's rejection counter, so its cardinality stays bounded.
    pub fn reason(&self) -> &'static str {
        match self {
            WireError::Missing(_) => "missing_field",
            WireError::Invalid { .. } => "invalid_field",
            WireError::Trajectory(err) => match err {
                TrajectoryError::Length { .. } => "length",
                TrajectoryError::TooLong { .. } => "too_long",
                TrajectoryError::Empty => "empty",
                TrajectoryError::BadAction { .. } => "bad_action",
                TrajectoryError::NotFinite { .. } => "not_finite",
                TrajectoryError::Boundaries(_) => "boundaries",
                TrajectoryError::BadImage { .. } => "bad_image",
            },
        }
    }
}

impl From<TaskTrajectory> for pb::Trajectory {
    /// Moves the buffers into the message (no copy of images or floats).
    fn from(traj: TaskTrajectory) -> pb::Trajectory {
        pb::Trajectory {
            env_id: traj.env_id,
            seed: traj.seed,
            episodes: traj.episodes,
            images: Bytes::from(traj.images),
            actions: Bytes::from(traj.actions),
            rewards: traj.rewards,
            episode_start: traj.episode_start,
            terminal_images: Bytes::from(traj.terminal_images),
            behaviour_log_probs: traj.behaviour_log_probs,
            behaviour_values: traj.behaviour_values,
            latent_noise: traj.latent_noise,
            newness: traj.newness,
            policy_version: traj.policy_version,
        }
    }
}

impl From<&TaskTrajectory> for pb::Trajectory {
    fn from(traj: &TaskTrajectory) -> pb::Trajectory {
        pb::Trajectory::from(traj.clone())
    }
}

impl TryFrom<(pb::Trajectory, TrajectoryShape)> for TaskTrajectory {
    type Error = WireError;

    /// Decodes one task and checks it against the run's shape; the result
    /// passed [`TaskTrajectory::validate`].
    fn try_from(
        (msg, shape): (pb::Trajectory, TrajectoryShape),
    ) -> Result<TaskTrajectory, WireError> {
        // Reject an over-long task before copying its buffers: the horizon
        // is the one bound that does not depend on the other fields.
        let len = msg.actions.len();
        if len > shape.horizon {
            return Err(TrajectoryError::TooLong {
                len,
                horizon: shape.horizon,
            }
            .into());
        }
        let traj = TaskTrajectory {
            env_id: msg.env_id,
            seed: msg.seed,
            episodes: msg.episodes,
            images: Vec::from(msg.images),
            actions: Vec::from(msg.actions),
            rewards: msg.rewards,
            episode_start: msg.episode_start,
            terminal_images: Vec::from(msg.terminal_images),
            behaviour_log_probs: msg.behaviour_log_probs,
            behaviour_values: msg.behaviour_values,
            latent_noise: msg.latent_noise,
            newness: msg.newness,
            policy_version: msg.policy_version,
        };
        traj.validate(shape.latent, shape.horizon)?;
        Ok(traj)
    }
}

/// The largest round size a handshake may suggest: an actor builds that many
/// envs and their batched state up front.
pub const MAX_SUGGESTED_NUM_ENVS: u32 = 4096;

/// The typed handshake reply: what an actor needs to know about the run
/// before it can act.
#[derive(Clone, Debug, PartialEq)]
pub struct RunInfo {
    /// Identifies the training run.
    pub run_id: String,
    /// The learner's protocol version.
    pub protocol_version: u32,
    /// The model the actor must build.
    pub model_config: ModelConfig,
    /// Registered env id of the tasks.
    pub env_id: String,
    /// Episodes per task.
    pub episodes_per_task: u32,
    /// Floats of latent noise per step.
    pub latent_dim: u32,
    /// H+ = episodes × max_steps.
    pub horizon: u32,
    /// The learner's policy version when it replied.
    pub policy_version: PolicyVersion,
    /// How far behind the learner a trajectory's version may be.
    pub max_policy_lag: u64,
    /// Tasks per actor round the learner suggests (its `sampler.num_envs`);
    /// 0 when the learner predates the field.
    pub num_envs: u32,
}

impl RunInfo {
    /// The shape every trajectory of this run must have.
    pub fn trajectory_shape(&self) -> TrajectoryShape {
        TrajectoryShape {
            latent: self.latent_dim as usize,
            horizon: self.horizon as usize,
        }
    }
}

impl From<&RunInfo> for pb::HandshakeReply {
    fn from(run: &RunInfo) -> pb::HandshakeReply {
        pb::HandshakeReply {
            run_id: run.run_id.clone(),
            protocol_version: run.protocol_version,
            model_config_json: run.model_config.to_json(),
            env_id: run.env_id.clone(),
            episodes_per_task: run.episodes_per_task,
            latent_dim: run.latent_dim,
            horizon: run.horizon,
            policy_version: run.policy_version,
            max_policy_lag: run.max_policy_lag,
            num_envs: run.num_envs,
        }
    }
}

impl TryFrom<pb::HandshakeReply> for RunInfo {
    type Error = WireError;

    fn try_from(msg: pb::HandshakeReply) -> Result<RunInfo, WireError> {
        let model_config =
            ModelConfig::from_json(&msg.model_config_json).map_err(|err| WireError::Invalid {
                field: "model_config_json",
                value: err.to_string(),
                why: "must be a valid ModelConfig",
            })?;
        for (field, value) in [
            ("episodes_per_task", msg.episodes_per_task),
            ("horizon", msg.horizon),
        ] {
            if value == 0 {
                return Err(WireError::Invalid {
                    field,
                    value: "0".into(),
                    why: "must be positive",
                });
            }
        }
        if msg.num_envs > MAX_SUGGESTED_NUM_ENVS {
            return Err(WireError::Invalid {
                field: "num_envs",
                value: msg.num_envs.to_string(),
                why: "must be at most 4096 (an actor allocates its envs at once)",
            });
        }
        if msg.env_id.is_empty() {
            return Err(WireError::Invalid {
                field: "env_id",
                value: String::new(),
                why: "must name a registered env",
            });
        }
        Ok(RunInfo {
            run_id: msg.run_id,
            protocol_version: msg.protocol_version,
            model_config,
            env_id: msg.env_id,
            episodes_per_task: msg.episodes_per_task,
            latent_dim: msg.latent_dim,
            horizon: msg.horizon,
            policy_version: msg.policy_version,
            max_policy_lag: msg.max_policy_lag,
            num_envs: msg.num_envs,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use minigrid::IMAGE_LEN;

    /// A well-formed task of `len` steps and `episodes` episodes, latent 8.
    pub(crate) fn sample(len: usize, episodes: u32) -> TaskTrajectory {
        let mut episode_start = vec![false; len];
        for e in 0..episodes as usize {
            episode_start[e * len / episodes as usize] = true;
        }
        TaskTrajectory {
            env_id: "MiniGrid-Empty-5x5-v0".into(),
            seed: 11,
            episodes,
            images: (0..len * IMAGE_LEN).map(|i| (i % 11) as u8).collect(),
            actions: (0..len).map(|i| (i % 7) as u8).collect(),
            rewards: vec![0.0; len],
            episode_start,
            terminal_images: vec![2; episodes as usize * IMAGE_LEN],
            behaviour_log_probs: vec![-1.9; len],
            behaviour_values: (0..len).map(|i| i as f32 * 0.01).collect(),
            latent_noise: (0..len * 8).map(|i| (i as f32).sin()).collect(),
            newness: vec![0.5; len],
            policy_version: 7,
        }
    }

    const SHAPE: TrajectoryShape = TrajectoryShape {
        latent: 8,
        horizon: 400,
    };

    #[test]
    fn a_task_round_trips_through_protobuf_bytes() {
        use prost::Message;
        let traj = sample(40, 4);
        let bytes = pb::Trajectory::from(&traj).encode_to_vec();
        let msg = pb::Trajectory::decode(bytes.as_slice()).expect("decodes");
        let back = TaskTrajectory::try_from((msg, SHAPE)).expect("valid");
        assert_eq!(back, traj);
    }

    #[test]
    fn malformed_tasks_are_rejected_with_a_fixed_reason() {
        type Corrupt = fn(&mut pb::Trajectory);
        let cases: [(&str, Corrupt); 6] = [
            ("bad_action", |m| {
                let mut a = m.actions.to_vec();
                a[3] = 7;
                m.actions = a.into();
            }),
            ("length", |m| {
                m.rewards.pop();
            }),
            ("not_finite", |m| m.behaviour_values[5] = f32::NAN),
            ("length", |m| {
                m.latent_noise.truncate(10);
            }),
            ("too_long", |m| {
                m.actions = vec![0u8; 401].into();
            }),
            ("bad_image", |m| {
                let mut i = m.images.to_vec();
                i[0] = 11;
                m.images = i.into();
            }),
        ];
        for (reason, corrupt) in cases {
            let mut msg = pb::Trajectory::from(sample(40, 4));
            corrupt(&mut msg);
            let err = TaskTrajectory::try_from((msg, SHAPE)).expect_err(reason);
            assert_eq!(err.reason(), reason, "{err}");
        }
    }

    #[test]
    fn the_handshake_reply_round_trips_and_checks_the_model_config() {
        let run = RunInfo {
            run_id: "run-1".into(),
            protocol_version: super::super::PROTOCOL_VERSION,
            model_config: ModelConfig::bimrl(100),
            env_id: "MiniGrid-Empty-5x5-v0".into(),
            episodes_per_task: 4,
            latent_dim: 8,
            horizon: 400,
            policy_version: 3,
            max_policy_lag: 20,
            num_envs: 16,
        };
        let msg = pb::HandshakeReply::from(&run);
        assert_eq!(RunInfo::try_from(msg.clone()), Ok(run.clone()));
        assert_eq!(
            run.trajectory_shape(),
            TrajectoryShape {
                latent: 8,
                horizon: 400
            }
        );
        let mut bad = msg.clone();
        bad.model_config_json = "{".into();
        assert!(matches!(
            RunInfo::try_from(bad),
            Err(WireError::Invalid {
                field: "model_config_json",
                ..
            })
        ));
        let mut bad = msg.clone();
        bad.horizon = 0;
        assert!(matches!(
            RunInfo::try_from(bad),
            Err(WireError::Invalid {
                field: "horizon",
                ..
            })
        ));
        // A learner from before the field says 0; a huge suggestion is refused.
        let mut old = msg.clone();
        old.num_envs = 0;
        assert_eq!(RunInfo::try_from(old).map(|r| r.num_envs), Ok(0));
        let mut most = msg.clone();
        most.num_envs = MAX_SUGGESTED_NUM_ENVS;
        assert!(RunInfo::try_from(most).is_ok());
        let mut bad = msg;
        bad.num_envs = MAX_SUGGESTED_NUM_ENVS + 1;
        let err = RunInfo::try_from(bad).expect_err("too many envs");
        assert!(
            matches!(err, WireError::Invalid { field: "num_envs", why, .. } if why.contains(&MAX_SUGGESTED_NUM_ENVS.to_string())),
            "{err}"
        );
    }
}
