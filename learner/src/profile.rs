//! Where an update's time goes. A [`Sections`] profile, when the learner
//! holds one, splits each update into named sections (batch assembly, the
//! current-weights pass, each epoch's recompute, each loss, backward, the
//! optimiser) and sums each section's wall time and libtorch op count, the
//! two figures that decide this model's speed (ARCHITECTURE.md,
//! "Performance"). The op counter is a plain function so that this crate
//! needs no C++: the profile bench passes `torch_opcount::count`.
//!
//! Sections are laps: `lap(name)` charges everything since the previous lap
//! to `name`, so the sections of an update add up to its whole time.

use std::time::{Duration, Instant};

/// One section's totals.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SectionTotal {
    /// Wall time.
    pub time: Duration,
    /// libtorch operator calls (0 without a counter).
    pub ops: u64,
    /// Laps charged.
    pub laps: u64,
}

/// Per-section wall time and op counts, in first-seen order.
#[derive(Debug)]
pub struct Sections {
    counter: Option<fn() -> u64>,
    mark: Instant,
    mark_ops: u64,
    totals: Vec<(&'static str, SectionTotal)>,
}

impl Sections {
    /// A profile; `counter` returns the running libtorch op count.
    pub fn new(counter: Option<fn() -> u64>) -> Self {
        let mark_ops = counter.map_or(0, |c| c());
        Sections {
            counter,
            mark: Instant::now(),
            mark_ops,
            totals: Vec::new(),
        }
    }

    /// Starts a new lap without charging the time since the last one (at the
    /// start of an update, so time between updates is not counted).
    pub fn restart(&mut self) {
        self.mark = Instant::now();
        self.mark_ops = self.counter.map_or(0, |c| c());
    }

    /// Charges the time and ops since the previous lap to `name`.
    pub fn lap(&mut self, name: &'static str) {
        let now = Instant::now();
        let ops = self.counter.map_or(0, |c| c());
        let dt = now - self.mark;
        let dops = ops.saturating_sub(self.mark_ops);
        self.mark = now;
        self.mark_ops = ops;
        let total = match self.totals.iter_mut().find(|(n, _)| *n == name) {
            Some((_, t)) => t,
            None => {
                self.totals.push((name, SectionTotal::default()));
                &mut self.totals.last_mut().expect("just pushed").1
            }
        };
        total.time += dt;
        total.ops += dops;
        total.laps += 1;
    }

    /// The totals so far, in the order the sections first ran.
    pub fn totals(&self) -> &[(&'static str, SectionTotal)] {
        &self.totals
    }

    /// Forgets the totals (after warm-up).
    pub fn clear(&mut self) {
        self.totals.clear();
        self.restart();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    static OPS: AtomicU64 = AtomicU64::new(0);
    fn fake_counter() -> u64 {
        OPS.load(Ordering::Relaxed)
    }

    #[test]
    fn laps_charge_what_happened_since_the_previous_lap() {
        let mut s = Sections::new(Some(fake_counter));
        OPS.fetch_add(5, Ordering::Relaxed);
        s.lap("a");
        OPS.fetch_add(2, Ordering::Relaxed);
        s.lap("b");
        OPS.fetch_add(3, Ordering::Relaxed);
        s.lap("a");
        let t = s.totals();
        assert_eq!(t.len(), 2);
        assert_eq!((t[0].0, t[0].1.ops, t[0].1.laps), ("a", 8, 2));
        assert_eq!((t[1].0, t[1].1.ops, t[1].1.laps), ("b", 2, 1));
        s.restart();
        OPS.fetch_add(100, Ordering::Relaxed);
        s.restart();
        s.lap("c");
        assert_eq!(
            s.totals()[2].1.ops,
            0,
            "restart must drop what came before it"
        );
    }
}
