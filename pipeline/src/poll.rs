//! How a processing stage waits for its next input: the hybrid wait.
//!
//! A WaitSet wake-up costs a futex wake and a scheduler hand-over (60-150 us on a shared VM);
//! a busy poll costs nothing per hop but a whole core. At a steady camera rate the next frame
//! arrives about one period after the last one, so the hybrid sleeps in the WaitSet until just
//! before that moment and spins only across a short window around it:
//!
//! 1. [`ArrivalPredictor`] keeps the mean interval between arrivals (an exponential average
//!    that ignores stalls: an interval more than [`STALL_FACTOR`] times the mean restarts it);
//! 2. the spin window is `spin_us` long, centred on the predicted arrival;
//! 3. before the window: sleep in the WaitSet (an early frame still wakes the thread), asking
//!    to wake early by the timed wait's own lateness ([`WakeLead`]);
//! 4. in the window: check the subscriber, [`std::thread::yield_now`] between checks so that a
//!    stage sharing the core (the upstream one producing the frame) keeps running;
//! 5. after the window with nothing: back to the WaitSet until the next event;
//! 6. where windows keep missing (the input's timing varies by more than the window), the
//!    stage stops spinning and waits as `wait` does, probing one window in 16 ([`SpinPayoff`]).
//!
//! The CPU cost is at most `spin_us` plus the wake lead per frame, and close to none where
//! spinning does not pay; a frame outside the window costs a normal wake-up, never more. The
//! stage loop ([`crate::runtime::run_stage`]) calls [`ArrivalPredictor::observe`] with each
//! frame's arrival.

use crate::rt::now_ns;

/// An interval longer than this many times the mean is a stall, not the rate: the mean
/// restarts from the next interval.
pub const STALL_FACTOR: u64 = 4;
/// Weight of a new interval in the mean, as a shift (1/8).
const MEAN_SHIFT: u32 = 3;

/// The expected arrival time of the next input, from the intervals seen so far.
#[derive(Debug, Clone, Default)]
pub struct ArrivalPredictor {
    last_ns: Option<u64>,
    mean_interval_ns: Option<u64>,
}

impl ArrivalPredictor {
    /// A predictor that has seen nothing yet (it predicts nothing until two arrivals).
    pub fn new() -> Self {
        Self::default()
    }

    /// Record an arrival at `t_ns`.
    pub fn observe(&mut self, t_ns: u64) {
        if let Some(last) = self.last_ns {
            let interval = t_ns.saturating_sub(last);
            self.mean_interval_ns = match self.mean_interval_ns {
                None => Some(interval),
                Some(mean) if interval > mean.saturating_mul(STALL_FACTOR) => None,
                Some(mean) => {
                    let mean = mean as i128;
                    Some((mean + ((interval as i128 - mean) >> MEAN_SHIFT)) as u64)
                }
            };
        }
        self.last_ns = Some(t_ns);
    }

    /// The mean interval between arrivals, if the rate is known, ns.
    pub fn mean_interval_ns(&self) -> Option<u64> {
        self.mean_interval_ns
    }

    /// The predicted arrival of the next input, if the rate is known.
    pub fn next_arrival_ns(&self) -> Option<u64> {
        Some(self.last_ns? + self.mean_interval_ns?)
    }

    /// The spin window `[open, close)` of `spin_us` centred on the predicted arrival.
    pub fn spin_window_ns(&self, spin_us: u64) -> Option<(u64, u64)> {
        let at = self.next_arrival_ns()?;
        let half = spin_us * 500;
        Some((at.saturating_sub(half), at + half))
    }
}

/// How early the hybrid wait must ask to wake: a timed WaitSet wait ends late by the
/// scheduler's timer slack and wake-up cost (0.1-0.5 ms on a shared VM, microseconds on an
/// isolated core). Twice the mean overshoot of the timed waits that ended without a frame,
/// at most [`MAX_WAKE_LEAD_NS`].
#[derive(Debug, Clone, Default)]
pub struct WakeLead {
    mean_overshoot_ns: u64,
}

/// The largest wake lead, ns: beyond it spinning costs more than the wake-up it saves.
pub const MAX_WAKE_LEAD_NS: u64 = 2_000_000;

impl WakeLead {
    /// Record a timed wait that was to end at `due_ns` and ended at `woke_ns` with no frame.
    pub fn observe(&mut self, due_ns: u64, woke_ns: u64) {
        let overshoot = woke_ns.saturating_sub(due_ns).min(MAX_WAKE_LEAD_NS) as i128;
        let mean = self.mean_overshoot_ns as i128;
        self.mean_overshoot_ns = (mean + ((overshoot - mean) >> MEAN_SHIFT)) as u64;
    }

    /// How long before the spin window the timed wait should end, ns.
    pub fn lead_ns(&self) -> u64 {
        (2 * self.mean_overshoot_ns).min(MAX_WAKE_LEAD_NS)
    }
}

/// Whether spinning pays at a stage: the share of spin windows that caught their frame, as
/// an exponential average (weight 1/8). Below [`MIN_SPIN_HIT_RATE`] the stage sleeps through
/// its windows as `wait` does, and spins one window in [`SPIN_PROBE_EVERY`] to notice when its
/// input has become regular again. A stage after one whose time varies by more than the window
/// (the stages after inference) stops paying for spins that miss.
#[derive(Debug, Clone)]
pub struct SpinPayoff {
    /// Hit rate in 1/256 units.
    hit_rate_q8: u32,
    skipped: u32,
}

/// The hit rate, out of 256, below which a stage stops spinning.
pub const MIN_SPIN_HIT_RATE: u32 = 128;
/// While spinning does not pay, one window in this many is still spun (a probe).
pub const SPIN_PROBE_EVERY: u32 = 16;

impl Default for SpinPayoff {
    fn default() -> Self {
        // Optimistic: a new stage spins until its windows show they miss.
        Self {
            hit_rate_q8: 256,
            skipped: 0,
        }
    }
}

impl SpinPayoff {
    /// Whether to spin across the window that is opening now.
    pub fn should_spin(&mut self) -> bool {
        if self.hit_rate_q8 >= MIN_SPIN_HIT_RATE {
            return true;
        }
        self.skipped += 1;
        if self.skipped >= SPIN_PROBE_EVERY {
            self.skipped = 0;
            return true;
        }
        false
    }

    /// Record whether a spun window caught its frame.
    pub fn record(&mut self, caught: bool) {
        let target = if caught { 256 } else { 0 } as i64;
        let rate = self.hit_rate_q8 as i64;
        self.hit_rate_q8 = (rate + (target - rate) / 8) as u32;
    }
}

/// What the hybrid wait should do now ([`hybrid_step`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HybridStep {
    /// Sleep in the WaitSet for at most this long (an event ends it early).
    Sleep {
        /// Longest sleep, ns.
        for_ns: u64,
    },
    /// Spin (check, yield) until this time.
    Spin {
        /// End of the spin window, ns.
        until_ns: u64,
    },
}

/// The hybrid wait's decision at `now_ns`: before the window sleep until `lead_ns` before it
/// opens (at most `max_sleep_ns`), then spin until it closes; after it (or with no rate yet)
/// sleep `max_sleep_ns`.
pub fn hybrid_step(
    predictor: &ArrivalPredictor,
    spin_us: u64,
    lead_ns: u64,
    now_ns: u64,
    max_sleep_ns: u64,
) -> HybridStep {
    match predictor.spin_window_ns(spin_us) {
        Some((open, _)) if now_ns < open.saturating_sub(lead_ns) => HybridStep::Sleep {
            for_ns: (open - lead_ns - now_ns).min(max_sleep_ns),
        },
        Some((_, close)) if now_ns < close => HybridStep::Spin { until_ns: close },
        _ => HybridStep::Sleep {
            for_ns: max_sleep_ns,
        },
    }
}

/// Spin until `ready()` or `until_ns`, yielding the core between checks; whether it became
/// ready.
pub fn spin_until(until_ns: u64, mut ready: impl FnMut() -> bool) -> bool {
    loop {
        if ready() {
            return true;
        }
        if now_ns() >= until_ns {
            return false;
        }
        std::thread::yield_now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn predicts_one_mean_interval_after_the_last_arrival() {
        let mut p = ArrivalPredictor::new();
        assert_eq!(p.next_arrival_ns(), None);
        p.observe(100 * MS);
        assert_eq!(p.next_arrival_ns(), None, "one arrival gives no rate");
        p.observe(133 * MS);
        assert_eq!(p.next_arrival_ns(), Some(166 * MS));
        // A late frame moves the mean by an eighth of its lateness.
        p.observe(174 * MS);
        assert_eq!(p.next_arrival_ns(), Some(174 * MS + 33 * MS + MS));
    }

    #[test]
    fn a_stall_restarts_the_rate_instead_of_stretching_it() {
        let mut p = ArrivalPredictor::new();
        for k in 0..10 {
            p.observe(k * 10 * MS);
        }
        p.observe(90 * MS + 500 * MS);
        assert_eq!(p.next_arrival_ns(), None, "a 50x interval is a stall");
        p.observe(600 * MS);
        p.observe(610 * MS);
        assert_eq!(p.next_arrival_ns(), Some(620 * MS));
    }

    #[test]
    fn sleeps_before_the_window_spins_inside_and_sleeps_after() {
        let mut p = ArrivalPredictor::new();
        p.observe(0);
        p.observe(33 * MS);
        let (open, close) = p.spin_window_ns(400).unwrap();
        assert_eq!((open, close), (66 * MS - 200_000, 66 * MS + 200_000));
        assert_eq!(
            hybrid_step(&p, 400, 0, 40 * MS, 50 * MS),
            HybridStep::Sleep {
                for_ns: open - 40 * MS
            }
        );
        assert_eq!(
            hybrid_step(&p, 400, 0, 40 * MS, 5 * MS),
            HybridStep::Sleep { for_ns: 5 * MS },
            "never longer than the stop poll"
        );
        assert_eq!(
            hybrid_step(&p, 400, 0, 66 * MS, 50 * MS),
            HybridStep::Spin { until_ns: close }
        );
        assert_eq!(
            hybrid_step(&p, 400, 0, close, 50 * MS),
            HybridStep::Sleep { for_ns: 50 * MS }
        );
        assert_eq!(
            hybrid_step(&ArrivalPredictor::new(), 400, 0, 0, 50 * MS),
            HybridStep::Sleep { for_ns: 50 * MS }
        );
    }

    #[test]
    fn wakes_early_by_twice_the_timed_waits_overshoot() {
        let mut p = ArrivalPredictor::new();
        p.observe(0);
        p.observe(33 * MS);
        let mut lead = WakeLead::default();
        assert_eq!(lead.lead_ns(), 0);
        for k in 0..64 {
            lead.observe(k * MS, k * MS + 300_000);
        }
        let l = lead.lead_ns();
        assert!((590_000..=600_000).contains(&l), "lead {l}");
        let (open, _) = p.spin_window_ns(400).unwrap();
        assert_eq!(
            hybrid_step(&p, 400, l, 40 * MS, 50 * MS),
            HybridStep::Sleep {
                for_ns: open - l - 40 * MS
            }
        );
        assert!(matches!(
            hybrid_step(&p, 400, l, open - l, 50 * MS),
            HybridStep::Spin { .. }
        ));
        lead.observe(0, 10_000 * MS);
        assert!(lead.lead_ns() <= MAX_WAKE_LEAD_NS, "a stall is capped");
    }

    #[test]
    fn spinning_stops_where_windows_miss_and_probes_to_come_back() {
        let mut p = SpinPayoff::default();
        assert!(p.should_spin());
        // Windows that miss: after a few the stage sleeps through them.
        let mut spun = 0;
        for _ in 0..40 {
            if p.should_spin() {
                spun += 1;
                p.record(false);
            }
        }
        assert!(spun < 20, "spun {spun} of 40 missing windows");
        // Asleep, it still probes one window in SPIN_PROBE_EVERY ...
        let probes = (0..64).filter(|_| p.should_spin()).count();
        assert_eq!(probes, 64 / SPIN_PROBE_EVERY as usize);
        // ... and windows that catch bring the spinning back.
        for _ in 0..64 {
            if p.should_spin() {
                p.record(true);
            }
        }
        for _ in 0..16 {
            p.record(true);
        }
        assert!(p.should_spin() && p.should_spin());
    }

    #[test]
    fn spin_ends_when_ready_or_at_the_deadline() {
        let mut checks = 0;
        assert!(spin_until(now_ns() + 1_000 * MS, || {
            checks += 1;
            checks == 3
        }));
        assert_eq!(checks, 3);
        assert!(!spin_until(now_ns(), || false));
    }
}
