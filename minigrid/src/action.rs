//! The seven MiniGrid actions. Stepping takes an `Action`, so an invalid
//! action cannot reach the engine; conversion from untrusted integers is
//! checked here, once.

/// `MiniGridEnv.Actions`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Action {
    /// Turn left.
    Left = 0,
    /// Turn right.
    Right = 1,
    /// Move forward.
    Forward = 2,
    /// Pick up the object in front.
    Pickup = 3,
    /// Drop the carried object in front.
    Drop = 4,
    /// Toggle (open a door, open a box).
    Toggle = 5,
    /// Do nothing (still counts a step).
    Done = 6,
}

/// An integer that names no action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("invalid action {0}: MiniGrid actions are 0..=6")]
pub struct InvalidAction(pub i64);

impl Action {
    /// Number of actions.
    pub const COUNT: usize = 7;

    /// All actions in index order.
    pub const ALL: [Action; 7] = [
        Action::Left,
        Action::Right,
        Action::Forward,
        Action::Pickup,
        Action::Drop,
        Action::Toggle,
        Action::Done,
    ];

    /// The action's index.
    #[inline]
    pub fn index(self) -> usize {
        self as usize
    }

    /// From an index known to be in range (e.g. a sampled categorical).
    #[inline]
    pub fn from_index(idx: usize) -> Option<Action> {
        Action::ALL.get(idx).copied()
    }
}

impl TryFrom<i64> for Action {
    type Error = InvalidAction;

    fn try_from(value: i64) -> Result<Action, InvalidAction> {
        usize::try_from(value)
            .ok()
            .and_then(Action::from_index)
            .ok_or(InvalidAction(value))
    }
}
