//! Plain rollout types shared by actors and the learner: one whole task
//! (all its episodes) as the unit of data, and the policy version that
//! produced it. No tensors and no wire types here: `wire` converts these to
//! and from protobuf, the learner batches them into tensors.

use minigrid::Action;
use minigrid::IMAGE_LEN;

/// Monotonic version of the policy weights (bumped by every learner update).
pub type PolicyVersion = u64;

/// One finished task: `len` steps of one layout over its episodes, with what
/// the behaviour policy computed when acting.
///
/// Step `t` observes `images[t]` (the observation the action was chosen on),
/// takes `actions[t]` and receives `rewards[t]` (extrinsic). `episode_start[t]`
/// marks the first step of an episode (step 0 always). `terminal_images` holds
/// the terminal observation of every episode end, in order.
///
/// At an episode start inside a task (t > 0) `images[t]` is the previous
/// episode's terminal observation, which the model sees with its done flag
/// set; the env was already reset, so `actions[t]` is the new episode's first
/// action (VariBAD's BAMDP, bimrl-spec.md D20). The reset episode's first
/// observation is never shown: it equals the task's first one. Only the last
/// episode's terminal observation is not among `images`.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskTrajectory {
    /// Registered env id.
    pub env_id: String,
    /// Layout seed.
    pub seed: u64,
    /// Episodes in the task.
    pub episodes: u32,
    /// `[len × 147]` observation image codes.
    pub images: Vec<u8>,
    /// `[len]` actions (0..=6).
    pub actions: Vec<u8>,
    /// `[len]` extrinsic rewards.
    pub rewards: Vec<f32>,
    /// `[len]` first step of an episode.
    pub episode_start: Vec<bool>,
    /// `[episodes × 147]` terminal observations.
    pub terminal_images: Vec<u8>,
    /// `[len]` log π_behaviour(a_t).
    pub behaviour_log_probs: Vec<f32>,
    /// `[len]` critic values when acting.
    pub behaviour_values: Vec<f32>,
    /// `[len × latent]` reparameterisation noise used when acting.
    pub latent_noise: Vec<f32>,
    /// `[len]` newness α_t (distance of the next observation's memory key to
    /// its nearest episodic key), 0 where not computed.
    pub newness: Vec<f32>,
    /// Version of the weights that acted.
    pub policy_version: PolicyVersion,
}

/// Why a trajectory is malformed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TrajectoryError {
    /// A field's length does not fit the others.
    #[error("field {field} has length {got}, expected {want}")]
    Length {
        /// Field name.
        field: &'static str,
        /// Its length.
        got: usize,
        /// What the other fields imply.
        want: usize,
    },
    /// Longer than the task horizon H+.
    #[error("task of {len} steps exceeds the horizon H+ = {horizon}")]
    TooLong {
        /// Steps.
        len: usize,
        /// H+.
        horizon: usize,
    },
    /// Empty.
    #[error("empty trajectory")]
    Empty,
    /// An action index outside 0..=6.
    #[error("action {value} at step {step} is not a MiniGrid action")]
    BadAction {
        /// Step.
        step: usize,
        /// Value.
        value: u8,
    },
    /// NaN or infinite number.
    #[error("non-finite {field} at index {index}")]
    NotFinite {
        /// Field name.
        field: &'static str,
        /// Index.
        index: usize,
    },
    /// Episode boundaries do not add up.
    #[error("inconsistent episode boundaries: {0}")]
    Boundaries(String),
    /// An image code outside the MiniGrid encoding.
    #[error("image code {value} at index {index} is outside the MiniGrid encoding")]
    BadImage {
        /// Flat index.
        index: usize,
        /// Value.
        value: u8,
    },
}

impl TaskTrajectory {
    /// Steps in the task.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether there are no steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Checks shapes, ranges and boundary consistency against the expected
    /// latent size and horizon; never panics on any input.
    pub fn validate(&self, latent: usize, horizon: usize) -> Result<(), TrajectoryError> {
        let len = self.actions.len();
        if len == 0 {
            return Err(TrajectoryError::Empty);
        }
        if len > horizon {
            return Err(TrajectoryError::TooLong { len, horizon });
        }
        let checks: [(&'static str, usize, usize); 7] = [
            ("images", self.images.len(), len * IMAGE_LEN),
            ("rewards", self.rewards.len(), len),
            ("episode_start", self.episode_start.len(), len),
            ("behaviour_log_probs", self.behaviour_log_probs.len(), len),
            ("behaviour_values", self.behaviour_values.len(), len),
            ("latent_noise", self.latent_noise.len(), len * latent),
            ("newness", self.newness.len(), len),
        ];
        for (field, got, want) in checks {
            if got != want {
                return Err(TrajectoryError::Length { field, got, want });
            }
        }
        let episodes = self.episode_start.iter().filter(|&&s| s).count();
        if !self.episode_start[0] {
            return Err(TrajectoryError::Boundaries(
                "step 0 must start an episode".into(),
            ));
        }
        if episodes as u32 != self.episodes || self.episodes == 0 {
            return Err(TrajectoryError::Boundaries(format!(
                "{episodes} episode starts for a task of {} episodes",
                self.episodes
            )));
        }
        if self.terminal_images.len() != episodes * IMAGE_LEN {
            return Err(TrajectoryError::Length {
                field: "terminal_images",
                got: self.terminal_images.len(),
                want: episodes * IMAGE_LEN,
            });
        }
        for (step, &a) in self.actions.iter().enumerate() {
            if Action::from_index(a as usize).is_none() {
                return Err(TrajectoryError::BadAction { step, value: a });
            }
        }
        for (field, values) in [
            ("rewards", &self.rewards),
            ("behaviour_log_probs", &self.behaviour_log_probs),
            ("behaviour_values", &self.behaviour_values),
            ("latent_noise", &self.latent_noise),
            ("newness", &self.newness),
        ] {
            if let Some(index) = values.iter().position(|v| !v.is_finite()) {
                return Err(TrajectoryError::NotFinite { field, index });
            }
        }
        if let Some(index) = self.rewards.iter().position(|&r| !(0.0..=1.0).contains(&r)) {
            return Err(TrajectoryError::Boundaries(format!(
                "reward {} at step {index} outside [0, 1]",
                self.rewards[index]
            )));
        }
        for (index, &v) in self.images.iter().chain(&self.terminal_images).enumerate() {
            if v > 10 {
                return Err(TrajectoryError::BadImage { index, value: v });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(len: usize, episodes: u32) -> TaskTrajectory {
        let mut episode_start = vec![false; len];
        for e in 0..episodes as usize {
            episode_start[e * len / episodes as usize] = true;
        }
        TaskTrajectory {
            env_id: "MiniGrid-Empty-5x5-v0".into(),
            seed: 3,
            episodes,
            images: vec![1; len * IMAGE_LEN],
            actions: vec![2; len],
            rewards: vec![0.0; len],
            episode_start,
            terminal_images: vec![1; episodes as usize * IMAGE_LEN],
            behaviour_log_probs: vec![-1.9; len],
            behaviour_values: vec![0.1; len],
            latent_noise: vec![0.0; len * 8],
            newness: vec![0.0; len],
            policy_version: 4,
        }
    }

    #[test]
    fn a_well_formed_task_passes() {
        assert_eq!(sample(40, 4).validate(8, 400), Ok(()));
    }

    #[test]
    fn malformed_tasks_are_named_precisely() {
        let mut t = sample(40, 4);
        t.actions[7] = 9;
        assert_eq!(
            t.validate(8, 400),
            Err(TrajectoryError::BadAction { step: 7, value: 9 })
        );
        let mut t = sample(40, 4);
        t.rewards[3] = f32::NAN;
        assert_eq!(
            t.validate(8, 400),
            Err(TrajectoryError::NotFinite {
                field: "rewards",
                index: 3
            })
        );
        let t = sample(40, 4);
        assert_eq!(
            t.validate(8, 20),
            Err(TrajectoryError::TooLong {
                len: 40,
                horizon: 20
            })
        );
        let mut t = sample(40, 4);
        t.images.pop();
        assert!(matches!(
            t.validate(8, 400),
            Err(TrajectoryError::Length {
                field: "images",
                ..
            })
        ));
        let mut t = sample(40, 4);
        t.episode_start[0] = false;
        assert!(matches!(
            t.validate(8, 400),
            Err(TrajectoryError::Boundaries(_))
        ));
        let mut t = sample(40, 4);
        t.episodes = 3;
        assert!(matches!(
            t.validate(8, 400),
            Err(TrajectoryError::Boundaries(_))
        ));
        let mut t = sample(40, 4);
        t.images[5] = 200;
        assert_eq!(
            t.validate(8, 400),
            Err(TrajectoryError::BadImage {
                index: 5,
                value: 200
            })
        );
        let mut t = sample(4, 1);
        t.actions.clear();
        assert_eq!(t.validate(8, 400), Err(TrajectoryError::Empty));
    }
}
