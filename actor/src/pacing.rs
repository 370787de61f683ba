//! How many tasks the next round plays.
//!
//! A round's tasks all finish together and are then sent one credit at a
//! time, so tasks the learner cannot take soon wait in the actor and age:
//! with several actors sharing a learner's queue, each holds only its share
//! of the credits (16 / N), and a full round of 16 waited up to N updates to
//! be sent (four actors at the authors' rate: mean lag 2.6 versions, max 6).
//! A learner that is the slow side takes each actor's share in one burst per
//! update, and a task not sent on that burst's credits waits a whole update
//! more. So once the actor had to wait for the learner — its last sends and
//! the credit after them took a tenth of a round or longer — a round plays
//! only the credits in hand; while the learner keeps up (credits come back
//! within round trips), full rounds.

use std::time::Duration;

/// A span of sends and credit waits this long against the last round says
/// the learner, not the actor, is the slow side.
const SLOW_SHARE: f64 = 0.1;

/// Remembers the last round and the last wait, and sizes the next round.
#[derive(Debug, Clone)]
pub struct RoundSizer {
    num_envs: usize,
    /// Wall time of the last round played (zero before the first).
    round: Duration,
    /// Whether the last span of sends and waiting for a credit was long.
    learner_slow: bool,
}

impl RoundSizer {
    /// At most `num_envs` tasks a round (the sampler's batch); full rounds
    /// until a round and a wait were measured.
    pub fn new(num_envs: usize) -> Self {
        Self {
            num_envs: num_envs.max(1),
            round: Duration::ZERO,
            learner_slow: false,
        }
    }

    /// The last round took `elapsed`.
    pub fn played(&mut self, elapsed: Duration) {
        self.round = elapsed;
    }

    /// The actor sent what it held and waited until the learner granted a
    /// credit again: `elapsed` from the first send to that credit.
    pub fn sent_then_waited(&mut self, elapsed: Duration) {
        self.learner_slow =
            !self.round.is_zero() && elapsed.as_secs_f64() >= SLOW_SHARE * self.round.as_secs_f64();
    }

    /// Tasks for the next round, holding `credits` with `unsent` tasks still
    /// to send: between 1 and `num_envs`.
    pub fn next(&self, credits: usize, unsent: usize) -> usize {
        if self.learner_slow {
            credits.saturating_sub(unsent).clamp(1, self.num_envs)
        } else {
            self.num_envs
        }
    }
}

#[cfg(test)]
mod tests {
    use super::RoundSizer;
    use std::time::Duration;

    /// A sizer that has played one round of a second.
    fn after_a_round() -> RoundSizer {
        let mut s = RoundSizer::new(16);
        s.played(Duration::from_secs(1));
        s
    }

    #[test]
    fn full_rounds_until_a_round_and_a_wait_were_measured() {
        let mut s = RoundSizer::new(16);
        assert_eq!(s.next(0, 0), 16);
        // A long first wait, before any round: nothing to compare it with.
        s.sent_then_waited(Duration::from_secs(5));
        assert_eq!(s.next(2, 0), 16);
    }

    #[test]
    fn a_slow_learner_shrinks_rounds_to_the_credits_in_hand() {
        let mut s = after_a_round();
        s.sent_then_waited(Duration::from_secs(8));
        assert_eq!(s.next(4, 0), 4);
        assert_eq!(s.next(6, 2), 4);
        // Credits all taken by the unsent round: still one task, never none.
        assert_eq!(s.next(3, 3), 1);
        assert_eq!(s.next(0, 5), 1);
        // The only actor of a slow learner holds a whole round's credits.
        assert_eq!(s.next(16, 0), 16);
        assert_eq!(s.next(40, 0), 16);
    }

    #[test]
    fn a_learner_that_keeps_up_gets_full_rounds() {
        let mut s = after_a_round();
        // Sixteen sends on two credits, each waiting a round trip.
        s.sent_then_waited(Duration::from_millis(40));
        assert_eq!(s.next(2, 0), 16);
        // The newest wait counts, either way.
        s.sent_then_waited(Duration::from_millis(300));
        assert_eq!(s.next(2, 0), 2);
        s.sent_then_waited(Duration::from_millis(5));
        assert_eq!(s.next(2, 0), 16);
    }
}
