//! Mapping V4L2 buffer timestamps onto the host realtime clock (DESIGN.md: frame time is
//! nanoseconds since the unix epoch on the host clock).
//!
//! Most drivers stamp buffers with CLOCK_MONOTONIC (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`), taken
//! at start or end of frame, which is closer to the exposure than the time we dequeue. The offset
//! realtime − monotonic is estimated from paired clock reads: read monotonic, realtime, monotonic;
//! the pair whose two monotonic reads are closest bounds the error by half their gap (the process
//! may be preempted between reads, so we take the best of several). NTP steps and slews move the
//! realtime clock but not the monotonic one, so the offset is re-estimated periodically.
//!
//! Everything here is pure: the clocks come in through the [`Clocks`] trait, so tests drive it
//! with synthetic clocks.

use crate::frame::TimestampOrigin;

/// How often the realtime − monotonic offset is re-estimated (ns). NTP slews at most 500 ppm, so
/// in 1 s the offset drifts at most 0.5 ms; a step is caught within a second.
pub const OFFSET_REESTIMATE_PERIOD_NS: i64 = 1_000_000_000;

/// Paired reads per offset estimate; the one with the smallest monotonic gap wins.
pub const OFFSET_SAMPLES: usize = 8;

/// A driver timestamp older than this (relative to the dequeue, ns) is not believed: no camera
/// buffers a frame for a whole second; such a stamp comes from a broken clock or a stale buffer.
pub const MAX_TIMESTAMP_AGE_NS: i64 = 1_000_000_000;

/// A driver timestamp may be this far after the dequeue's monotonic read (ns) without being
/// rejected: the two come from the same clock, so only rounding separates them.
pub const MAX_TIMESTAMP_LEAD_NS: i64 = 1_000_000;

/// The two host clocks, read through a trait so tests can substitute synthetic ones.
pub trait Clocks {
    /// CLOCK_MONOTONIC in ns.
    fn monotonic_ns(&self) -> i64;
    /// CLOCK_REALTIME in ns since the unix epoch.
    fn realtime_ns(&self) -> i64;
}

/// The host's real clocks (`clock_gettime`).
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClocks;

// time_t and c_long are i32 on 32-bit targets: the conversions are not useless there.
#[allow(clippy::useless_conversion)]
fn clock_gettime_ns(clock: libc::clockid_t) -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC and CLOCK_REALTIME always exist
    // on Linux, so the call cannot fail (if it did, `ts` would stay zero and the timestamp checks
    // downstream reject it).
    unsafe {
        libc::clock_gettime(clock, &mut ts);
    }
    i64::from(ts.tv_sec)
        .saturating_mul(1_000_000_000)
        .saturating_add(i64::from(ts.tv_nsec))
}

impl Clocks for SystemClocks {
    fn monotonic_ns(&self) -> i64 {
        clock_gettime_ns(libc::CLOCK_MONOTONIC)
    }
    fn realtime_ns(&self) -> i64 {
        clock_gettime_ns(libc::CLOCK_REALTIME)
    }
}

/// One bracketed clock read: monotonic, then realtime, then monotonic again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockPair {
    /// Monotonic before the realtime read (ns).
    pub mono_before_ns: i64,
    /// Realtime (ns since the epoch).
    pub real_ns: i64,
    /// Monotonic after the realtime read (ns).
    pub mono_after_ns: i64,
}

impl ClockPair {
    /// Reads the clocks once.
    pub fn read(clocks: &impl Clocks) -> Self {
        let mono_before_ns = clocks.monotonic_ns();
        let real_ns = clocks.realtime_ns();
        let mono_after_ns = clocks.monotonic_ns();
        Self {
            mono_before_ns,
            real_ns,
            mono_after_ns,
        }
    }

    /// Gap between the two monotonic reads (ns): twice the bound on the offset's error.
    pub fn latency_ns(&self) -> i64 {
        self.mono_after_ns.saturating_sub(self.mono_before_ns)
    }
}

/// An estimate of realtime − monotonic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OffsetEstimate {
    /// realtime − monotonic (ns).
    pub offset_ns: i64,
    /// Half the monotonic gap of the pair it came from: the bound on its error (ns).
    pub uncertainty_ns: i64,
    /// Monotonic time of the estimate (ns).
    pub at_mono_ns: i64,
}

/// The offset from the pair with the smallest monotonic gap; `None` for no valid pair (a pair
/// whose monotonic clock ran backwards is invalid).
pub fn estimate_offset(pairs: &[ClockPair]) -> Option<OffsetEstimate> {
    let best = pairs
        .iter()
        .filter(|p| p.latency_ns() >= 0)
        .min_by_key(|p| p.latency_ns())?;
    let mid = best.mono_before_ns + best.latency_ns() / 2;
    Some(OffsetEstimate {
        offset_ns: best.real_ns.saturating_sub(mid),
        uncertainty_ns: (best.latency_ns() + 1) / 2,
        at_mono_ns: mid,
    })
}

/// The clock a V4L2 buffer's timestamp is on (`V4L2_BUF_FLAG_TIMESTAMP_MASK`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BufferClock {
    /// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`: CLOCK_MONOTONIC.
    Monotonic,
    /// `V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN`: no usable clock.
    Unknown,
    /// `V4L2_BUF_FLAG_TIMESTAMP_COPY`: copied from an output buffer (mem2mem); not a capture time.
    Copy,
}

impl BufferClock {
    /// From the V4L2 buffer flags word.
    pub fn from_flags(flags: u32) -> Self {
        match flags & 0x0000_e000 {
            0x0000_2000 => BufferClock::Monotonic,
            0x0000_4000 => BufferClock::Copy,
            _ => BufferClock::Unknown,
        }
    }
}

/// What is known at one dequeue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DequeueTiming {
    /// The buffer's timestamp (ns), as the driver gave it (`timeval` converted).
    pub buffer_ns: i64,
    /// The clock the flags say it is on.
    pub clock: BufferClock,
    /// Host monotonic time right after the dequeue (ns).
    pub dequeue_mono_ns: i64,
    /// Host realtime right after the dequeue (ns since the epoch).
    pub dequeue_real_ns: i64,
}

/// Turns buffer timestamps into host realtime, keeping the offset estimate fresh and the output
/// strictly increasing in the driver's own clock.
#[derive(Debug, Clone)]
pub struct TimestampMapper {
    offset: Option<OffsetEstimate>,
    last_buffer_ns: Option<i64>,
    reestimate_period_ns: i64,
    /// Frames stamped from the dequeue time instead of the driver's timestamp.
    pub fallbacks: u64,
}

impl Default for TimestampMapper {
    fn default() -> Self {
        Self::new(OFFSET_REESTIMATE_PERIOD_NS)
    }
}

impl TimestampMapper {
    /// A mapper that re-estimates its offset every `reestimate_period_ns`.
    pub fn new(reestimate_period_ns: i64) -> Self {
        Self {
            offset: None,
            last_buffer_ns: None,
            reestimate_period_ns,
            fallbacks: 0,
        }
    }

    /// The current offset estimate.
    pub fn offset(&self) -> Option<OffsetEstimate> {
        self.offset
    }

    /// Whether the offset should be re-estimated at monotonic time `now_mono_ns`.
    pub fn needs_estimate(&self, now_mono_ns: i64) -> bool {
        match self.offset {
            None => true,
            Some(o) => now_mono_ns.saturating_sub(o.at_mono_ns) >= self.reestimate_period_ns,
        }
    }

    /// Re-estimates from fresh paired reads when due (reads the clocks [`OFFSET_SAMPLES`] times).
    pub fn refresh(&mut self, clocks: &impl Clocks) {
        if self.needs_estimate(clocks.monotonic_ns()) {
            let pairs: Vec<ClockPair> = (0..OFFSET_SAMPLES)
                .map(|_| ClockPair::read(clocks))
                .collect();
            self.update(&pairs);
        }
    }

    /// Takes a new estimate from paired reads (keeps the old one if none is valid).
    pub fn update(&mut self, pairs: &[ClockPair]) {
        if let Some(estimate) = estimate_offset(pairs) {
            self.offset = Some(estimate);
        }
    }

    /// The frame's host realtime and where it came from. The driver's timestamp is used when it
    /// is on CLOCK_MONOTONIC, non-zero, not after the dequeue, not older than
    /// [`MAX_TIMESTAMP_AGE_NS`], later than the previous frame's, and an offset is known; else the
    /// dequeue realtime is used and counted in `fallbacks`.
    pub fn map(&mut self, timing: DequeueTiming) -> (u64, TimestampOrigin) {
        let buffer = timing.buffer_ns;
        let plausible = timing.clock == BufferClock::Monotonic
            && buffer > 0
            && buffer <= timing.dequeue_mono_ns.saturating_add(MAX_TIMESTAMP_LEAD_NS)
            && timing.dequeue_mono_ns.saturating_sub(buffer) <= MAX_TIMESTAMP_AGE_NS
            && self.last_buffer_ns.is_none_or(|last| buffer > last);
        if plausible {
            self.last_buffer_ns = Some(buffer);
        }
        match (plausible, self.offset) {
            (true, Some(o)) => {
                let t = buffer.saturating_add(o.offset_ns);
                (
                    u64::try_from(t).unwrap_or(0),
                    TimestampOrigin::DriverMonotonic,
                )
            }
            _ => {
                self.fallbacks += 1;
                (
                    u64::try_from(timing.dequeue_real_ns).unwrap_or(0),
                    TimestampOrigin::Dequeue,
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    /// Synthetic clocks: monotonic advances by a scripted delay per read; realtime = monotonic +
    /// an offset that the test can step or slew.
    struct FakeClocks {
        mono: Cell<i64>,
        offset: Cell<i64>,
        delays: Vec<i64>,
        reads: Cell<usize>,
    }

    impl FakeClocks {
        fn new(start_mono: i64, offset: i64, delays: Vec<i64>) -> Self {
            Self {
                mono: Cell::new(start_mono),
                offset: Cell::new(offset),
                delays,
                reads: Cell::new(0),
            }
        }
        fn tick(&self) {
            let i = self.reads.get();
            self.reads.set(i + 1);
            let d = self
                .delays
                .get(i % self.delays.len().max(1))
                .copied()
                .unwrap_or(0);
            self.mono.set(self.mono.get() + d);
        }
    }

    impl Clocks for FakeClocks {
        fn monotonic_ns(&self) -> i64 {
            self.tick();
            self.mono.get()
        }
        fn realtime_ns(&self) -> i64 {
            self.tick();
            self.mono.get() + self.offset.get()
        }
    }

    #[test]
    fn offset_from_min_latency_pair_is_within_its_bound() {
        let true_offset = 1_700_000_000_000_000_000i64 - 12_345_678_901;
        for seed in 0..50u64 {
            // Delays between reads: mostly small, some preemptions of up to 2 ms.
            let mut s = seed;
            let delays: Vec<i64> = (0..64)
                .map(|_| {
                    s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                    let r = (s >> 33) % 1000;
                    if r < 100 {
                        500_000 + (r as i64) * 15_000
                    } else {
                        20 + (r as i64 % 200)
                    }
                })
                .collect();
            let clocks = FakeClocks::new(5_000_000_000, true_offset, delays);
            let pairs: Vec<ClockPair> = (0..OFFSET_SAMPLES)
                .map(|_| ClockPair::read(&clocks))
                .collect();
            let est = estimate_offset(&pairs).unwrap();
            let min_latency = pairs.iter().map(ClockPair::latency_ns).min().unwrap();
            assert_eq!(est.uncertainty_ns, (min_latency + 1) / 2);
            assert!(
                (est.offset_ns - true_offset).abs() <= est.uncertainty_ns,
                "seed {seed}"
            );
            // Preemptions (0.5–2 ms) hit some pairs; the best pair of 8 avoids them.
            assert!(
                est.uncertainty_ns < 1_000,
                "seed {seed}: {}",
                est.uncertainty_ns
            );
        }
    }

    #[test]
    fn invalid_pairs_are_ignored() {
        assert!(estimate_offset(&[]).is_none());
        let backwards = ClockPair {
            mono_before_ns: 10,
            real_ns: 100,
            mono_after_ns: 5,
        };
        assert!(estimate_offset(&[backwards]).is_none());
        let good = ClockPair {
            mono_before_ns: 10,
            real_ns: 115,
            mono_after_ns: 20,
        };
        assert_eq!(estimate_offset(&[backwards, good]).unwrap().offset_ns, 100);
    }

    fn timing(buffer_ns: i64, mono: i64, offset: i64) -> DequeueTiming {
        DequeueTiming {
            buffer_ns,
            clock: BufferClock::Monotonic,
            dequeue_mono_ns: mono,
            dequeue_real_ns: mono + offset,
        }
    }

    #[test]
    fn monotonic_buffer_times_map_with_the_offset_and_follow_an_ntp_step() {
        let offset = 1_600_000_000_000_000_000i64;
        let clocks = FakeClocks::new(1_000_000_000, offset, vec![100]);
        let mut m = TimestampMapper::new(OFFSET_REESTIMATE_PERIOD_NS);
        m.refresh(&clocks);
        let latency_ns = 8_000_000; // the driver stamps 8 ms before we dequeue
        let mut mono = clocks.mono.get();
        for _ in 0..30 {
            mono += 33_333_333;
            let (t, origin) = m.map(timing(mono - latency_ns, mono, offset));
            assert_eq!(origin, TimestampOrigin::DriverMonotonic);
            let err = t as i64 - (mono - latency_ns + offset);
            assert!(err.abs() <= m.offset().unwrap().uncertainty_ns, "{err}");
        }
        // NTP steps realtime forward by 0.25 s: within one re-estimate period frames follow it.
        let step = 250_000_000;
        clocks.offset.set(offset + step);
        clocks.mono.set(mono);
        for _ in 0..40 {
            mono += 33_333_333;
            clocks.mono.set(mono);
            m.refresh(&clocks);
            let _ = m.map(timing(mono - latency_ns, mono, offset + step));
        }
        let (t, _) = m.map(timing(mono + 1000 - latency_ns, mono + 1000, offset + step));
        let err = t as i64 - (mono + 1000 - latency_ns + offset + step);
        assert!(
            err.abs() <= m.offset().unwrap().uncertainty_ns,
            "after step: {err}"
        );
        assert_eq!(m.fallbacks, 0);
    }

    #[test]
    fn offset_follows_an_ntp_slew_within_the_reestimate_bound() {
        // NTP slews realtime at up to 500 ppm. Between re-estimates the mapped time can lag the
        // true realtime by at most slew × period (0.5 ms per second) plus the estimate's own bound.
        let slew_ppm = 500i64;
        let base = 1_650_000_000_000_000_000i64;
        let run = |seed: i64, period_ns: i64| -> i64 {
            let clocks = FakeClocks::new(3_000_000_000 + seed * 1_000_003, base, vec![150 + seed]);
            let mut m = TimestampMapper::new(period_ns);
            let t0 = clocks.mono.get();
            let offset_at = |mono: i64| base + (mono - t0) * slew_ppm / 1_000_000;
            let mut mono = t0;
            let mut worst = 0i64;
            for _ in 0..300 {
                mono += 33_333_333;
                clocks.mono.set(mono);
                clocks.offset.set(offset_at(mono));
                m.refresh(&clocks);
                let stamp = mono - 5_000_000;
                let (t, origin) = m.map(timing(stamp, mono, offset_at(mono)));
                assert_eq!(origin, TimestampOrigin::DriverMonotonic);
                worst = worst.max((t as i64 - (stamp + offset_at(stamp))).abs());
            }
            worst
        };
        let bound = OFFSET_REESTIMATE_PERIOD_NS * slew_ppm / 1_000_000 + 1_000;
        for seed in 0..10i64 {
            let worst = run(seed, OFFSET_REESTIMATE_PERIOD_NS);
            assert!(
                worst <= bound,
                "seed {seed}: worst error {worst} ns > {bound} ns"
            );
            // Control: a mapper that never re-estimates drifts 5 ms over these 10 s.
            let stale = run(seed, i64::MAX);
            assert!(
                stale > 4 * bound,
                "seed {seed}: stale mapper error {stale} ns"
            );
        }
    }

    #[test]
    fn bad_buffer_times_fall_back_to_the_dequeue_time() {
        let offset = 1_600_000_000_000_000_000i64;
        let mut m = TimestampMapper::default();
        m.update(&[ClockPair {
            mono_before_ns: 1_000,
            real_ns: 1_000 + offset,
            mono_after_ns: 1_000,
        }]);
        let mono = 10_000_000_000i64;
        let real = (mono + offset) as u64;
        // No offset yet → fallback.
        let mut fresh = TimestampMapper::default();
        assert_eq!(
            fresh.map(timing(mono - 1, mono, offset)),
            (real, TimestampOrigin::Dequeue)
        );
        // Zero, unknown clock, copy clock, in the future, too old.
        assert_eq!(m.map(timing(0, mono, offset)).1, TimestampOrigin::Dequeue);
        let mut unknown = timing(mono - 5, mono, offset);
        unknown.clock = BufferClock::Unknown;
        assert_eq!(m.map(unknown), (real, TimestampOrigin::Dequeue));
        unknown.clock = BufferClock::Copy;
        assert_eq!(m.map(unknown).1, TimestampOrigin::Dequeue);
        assert_eq!(
            m.map(timing(mono + 2 * MAX_TIMESTAMP_LEAD_NS, mono, offset))
                .1,
            TimestampOrigin::Dequeue
        );
        assert_eq!(
            m.map(timing(mono - 2 * MAX_TIMESTAMP_AGE_NS, mono, offset))
                .1,
            TimestampOrigin::Dequeue
        );
        assert_eq!(m.fallbacks, 5);
        // A good one, then a repeat and a step backwards (non-monotonic) → fallback.
        assert_eq!(
            m.map(timing(mono - 10, mono, offset)),
            (
                (mono - 10 + offset) as u64,
                TimestampOrigin::DriverMonotonic
            )
        );
        assert_eq!(
            m.map(timing(mono - 10, mono + 5, offset)).1,
            TimestampOrigin::Dequeue
        );
        assert_eq!(
            m.map(timing(mono - 20, mono + 6, offset)).1,
            TimestampOrigin::Dequeue
        );
        assert_eq!(
            m.map(timing(mono + 1, mono + 7, offset)).1,
            TimestampOrigin::DriverMonotonic
        );
        assert_eq!(m.fallbacks, 7);
    }

    #[test]
    fn flags_decode_the_clock() {
        assert_eq!(
            BufferClock::from_flags(0x2000 | 0x1),
            BufferClock::Monotonic
        );
        assert_eq!(BufferClock::from_flags(0x4000), BufferClock::Copy);
        assert_eq!(BufferClock::from_flags(0x0), BufferClock::Unknown);
    }

    #[test]
    fn system_clocks_are_sane() {
        let c = SystemClocks;
        let p = ClockPair::read(&c);
        assert!(p.latency_ns() >= 0);
        // Realtime is after 2020 on any machine that runs this.
        assert!(p.real_ns > 1_577_836_800_000_000_000);
    }
}
