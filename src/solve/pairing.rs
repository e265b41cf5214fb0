//! Pairing the two streams by time: the LiDAR clock's offset to the host clock, and the inputs the
//! hold tracker ([`super::hold`]) takes from the detector's camera side and the LiDAR extractor.
//!
//! Times follow the crate docs: host times are ns since the unix epoch at which a frame or packet
//! was received; LiDAR column timestamps are on the sensor's clock (ns since boot, or PTP/GPS
//! time). The map between them, `host = sensor + offset(sensor)`, is estimated here from packet
//! receive times, never assumed.
//!
//! # The offset estimate
//!
//! A packet is received after its last column was measured, by a network and stack delay that is
//! never negative: `host − sensor = offset + delay`, `delay ≥ delay_min ≥ 0`. The lower envelope of
//! `host − sensor` is therefore `offset + delay_min`: the minimum over a window rejects every delay
//! spike (they are all positive), and a least-squares line through the window minima of a long
//! history follows the drift of the two oscillators (tens of ppm). What is estimated is
//! `offset + delay_min`; `delay_min` (tens to hundreds of µs on a direct Ethernet link) is not
//! observable from one-way timestamps and is the scale of the error, as it should be for pairing
//! with camera frames 33 ms apart.
//!
//! Steps of either clock (an NTP or PTP correction, a sensor reboot) are detected: a sample below
//! the envelope by more than [`ClockConfig::step_tolerance_ns`] is impossible without one (delays
//! are positive), and several consecutive window minima above it mean the envelope moved up; in
//! both cases the history is dropped and the estimate restarts from the new samples.

use crate::camera::pnp::BoardPose;
use std::collections::VecDeque;

use super::{Corner, LidarPoint, PlaneFit};

/// The board as the detector found it in one camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameBoard {
    /// The detected inner corners.
    pub corners: Vec<Corner>,
    /// The planar PnP pose from those corners, with covariance and the pixel σ it used.
    pub pose: BoardPose,
}

/// One camera frame, with or without the board.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraDetection {
    /// Capture time, host clock, ns since the unix epoch.
    pub host_time_ns: u64,
    /// The board, when the detector found it.
    pub board: Option<FrameBoard>,
}

/// A packet's two clocks: when its last column was measured (sensor clock) and when the host
/// received it (host clock). The last column is the one measured just before the packet left.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PacketTime {
    /// Timestamp of the packet's last column, sensor clock, ns.
    pub sensor_ns: u64,
    /// Host receive time of the packet, ns since the unix epoch.
    pub host_ns: u64,
}

/// The board's returns in one scan, as the LiDAR extractor hands them over.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanBoard {
    /// Sensor-clock timestamps of the columns with returns on the board, ns.
    pub column_sensor_ns: Vec<u64>,
    /// The board's returns (its face).
    pub points: Vec<LidarPoint>,
    /// Returns on the board's edges, if the extractor found them.
    pub edge_points: Vec<LidarPoint>,
    /// The extractor's plane through `points`.
    pub plane: PlaneFit,
    /// The extractor's range noise (1σ along the beam), metres.
    pub sigma_range_m: f64,
}

/// One LiDAR scan, with or without the board.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarBoardScan {
    /// The scan's first packet.
    pub first_packet: PacketTime,
    /// The scan's last packet.
    pub last_packet: PacketTime,
    /// The board, when the extractor found it.
    pub board: Option<ScanBoard>,
}

/// Settings of the [`ClockOffsetEstimator`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockConfig {
    /// Length of a window whose minimum is one point of the lower envelope, ns of sensor time.
    pub window_ns: u64,
    /// Windows kept for the drift fit (the history is `window_ns × history_windows` long).
    pub history_windows: usize,
    /// A window history shorter than this is fitted by a constant (the drift is not yet
    /// measurable against the envelope's noise).
    pub min_windows_for_drift: usize,
    /// A sample below the envelope, or this many consecutive window minima above it, by more
    /// than this is a clock step, ns.
    pub step_tolerance_ns: f64,
    /// Consecutive window minima above the envelope that confirm an upward step.
    pub step_confirm_windows: usize,
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig {
            // 1 s windows over a minute: an Ouster sends 640–2560 packets per second, so each
            // window's minimum sits within a few µs of the envelope; a minute of 50 ppm drift is
            // 3 ms, which the line follows.
            window_ns: 1_000_000_000,
            history_windows: 60,
            min_windows_for_drift: 3,
            step_tolerance_ns: 500_000.0,
            step_confirm_windows: 3,
        }
    }
}

/// A sample this many windows older than the newest is a jump of the sensor clock (reboot,
/// time-source change), not a late packet.
const MAX_LATE_WINDOWS: u64 = 2;

/// One point of the lower envelope: the smallest `host − sensor` of a window.
#[derive(Debug, Clone, Copy, PartialEq)]
struct EnvelopePoint {
    /// Sensor time of the minimum, ns.
    sensor_ns: u64,
    /// `host − sensor` relative to [`ClockOffsetEstimator::reference_ns`], ns.
    offset_rel_ns: f64,
}

/// A line `offset_rel = a + b · (sensor − t0)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    t0_ns: u64,
    a_ns: f64,
    b: f64,
}

impl Line {
    fn at(&self, sensor_ns: u64) -> f64 {
        self.a_ns + self.b * signed_diff(sensor_ns, self.t0_ns)
    }
}

fn signed_diff(a: u64, b: u64) -> f64 {
    (i128::from(a) - i128::from(b)) as f64
}

/// Estimates `host = sensor + offset(sensor)` from packets' (sensor, host) time pairs: the lower
/// envelope of `host − sensor`, window minima fitted by a line (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ClockOffsetEstimator {
    config: ClockConfig,
    /// `host − sensor` of the first sample: offsets are stored relative to it, so an f64 keeps
    /// ns resolution (absolute epoch times need 61 bits).
    reference_ns: Option<i128>,
    /// Closed windows on the envelope, oldest first.
    history: VecDeque<EnvelopePoint>,
    /// Closed windows above the envelope, awaiting confirmation of an upward step.
    above: Vec<EnvelopePoint>,
    /// The open window: its index and its minimum so far.
    current: Option<(u64, EnvelopePoint)>,
    line: Option<Line>,
    steps: usize,
    samples: u64,
}

impl ClockOffsetEstimator {
    /// An estimator with no samples.
    pub fn new(config: ClockConfig) -> Self {
        ClockOffsetEstimator {
            config,
            reference_ns: None,
            history: VecDeque::new(),
            above: Vec::new(),
            current: None,
            line: None,
            steps: 0,
            samples: 0,
        }
    }

    /// Adds one packet's time pair.
    pub fn push(&mut self, sensor_ns: u64, host_ns: u64) {
        let raw = i128::from(host_ns) - i128::from(sensor_ns);
        let reference = *self.reference_ns.get_or_insert(raw);
        let point = EnvelopePoint {
            sensor_ns,
            offset_rel_ns: (raw - reference) as f64,
        };
        self.samples += 1;
        let window = sensor_ns / self.config.window_ns.max(1);
        // A sample below the envelope cannot happen without a clock step (delays are positive);
        // nor can the sensor clock run backwards. Only a fitted envelope counts: the open first
        // window's minimum so far may still be far above it.
        let below = self
            .line
            .is_some_and(|l| point.offset_rel_ns < l.at(sensor_ns) - self.config.step_tolerance_ns);
        // A packet late by a window or two (reordering, or fed twice) is no news; the sensor
        // clock jumping far back is a reboot or a time-source change.
        let late = self.current.is_some_and(|(w, _)| window < w);
        let backwards = self
            .current
            .is_some_and(|(w, _)| window + MAX_LATE_WINDOWS < w);
        if late && !backwards && !below {
            return;
        }
        if below || backwards {
            tracing::debug!(
                sensor_ns,
                host_ns,
                "LiDAR clock step: offset history dropped"
            );
            self.restart();
        }
        match &mut self.current {
            Some((w, min)) if *w == window => {
                if point.offset_rel_ns < min.offset_rel_ns {
                    *min = point;
                }
            }
            _ => {
                if let Some((_, min)) = self.current.take() {
                    self.close_window(min);
                }
                self.current = Some((window, point));
            }
        }
    }

    fn restart(&mut self) {
        self.history.clear();
        self.above.clear();
        self.current = None;
        self.line = None;
        self.steps += 1;
    }

    fn close_window(&mut self, min: EnvelopePoint) {
        let high = self.line.is_some_and(|l| {
            min.offset_rel_ns > l.at(min.sensor_ns) + self.config.step_tolerance_ns
        });
        if high {
            self.above.push(min);
            if self.above.len() >= self.config.step_confirm_windows.max(1) {
                tracing::debug!("LiDAR clock step up: offset history dropped");
                let above = std::mem::take(&mut self.above);
                self.history.clear();
                self.history.extend(above);
                self.steps += 1;
                self.refit();
            }
            return;
        }
        // A short excursion above the envelope (a congested second) is dropped.
        self.above.clear();
        self.history.push_back(min);
        while self.history.len() > self.config.history_windows.max(1) {
            self.history.pop_front();
        }
        self.refit();
    }

    /// Least-squares line through the window minima (a constant while the history is short).
    fn refit(&mut self) {
        let Some(first) = self.history.front() else {
            self.line = None;
            return;
        };
        let t0 = first.sensor_ns;
        let n = self.history.len() as f64;
        let mean_t = self
            .history
            .iter()
            .map(|p| signed_diff(p.sensor_ns, t0))
            .sum::<f64>()
            / n;
        let mean_o = self.history.iter().map(|p| p.offset_rel_ns).sum::<f64>() / n;
        let (mut stt, mut sto) = (0.0, 0.0);
        for p in &self.history {
            let dt = signed_diff(p.sensor_ns, t0) - mean_t;
            stt += dt * dt;
            sto += dt * (p.offset_rel_ns - mean_o);
        }
        let b = if self.history.len() >= self.config.min_windows_for_drift && stt > 0.0 {
            sto / stt
        } else {
            0.0
        };
        self.line = Some(Line {
            t0_ns: t0,
            a_ns: mean_o - b * mean_t,
            b,
        });
    }

    /// The envelope at a sensor time, relative to the reference: the fitted line, or while no
    /// window has closed, the open window's minimum.
    fn envelope_rel(&self, sensor_ns: u64) -> Option<f64> {
        match (&self.line, &self.current) {
            (Some(l), _) => Some(l.at(sensor_ns)),
            (None, Some((_, min))) => Some(min.offset_rel_ns),
            (None, None) => None,
        }
    }

    /// The estimated `host − sensor` at a sensor time, ns (the true offset plus the smallest
    /// delay); `None` before the first sample.
    pub fn offset_ns(&self, sensor_ns: u64) -> Option<i128> {
        let reference = self.reference_ns?;
        let rel = self.envelope_rel(sensor_ns)?;
        Some(reference + rel.round() as i128)
    }

    /// A sensor time mapped to the host clock, ns since the unix epoch; `None` before the first
    /// sample or when the result is outside the u64 range.
    pub fn to_host_ns(&self, sensor_ns: u64) -> Option<u64> {
        let host = i128::from(sensor_ns) + self.offset_ns(sensor_ns)?;
        u64::try_from(host).ok()
    }

    /// The fitted drift of the host clock against the sensor clock, parts per million (0 until
    /// [`ClockConfig::min_windows_for_drift`] windows have closed).
    pub fn drift_ppm(&self) -> f64 {
        self.line.map_or(0.0, |l| l.b * 1e6)
    }

    /// Clock steps detected so far.
    pub fn steps_detected(&self) -> usize {
        self.steps
    }

    /// Samples pushed so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }
}

impl Default for ClockOffsetEstimator {
    fn default() -> Self {
        ClockOffsetEstimator::new(ClockConfig::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::synth::SynthRng;

    /// A synthetic pair of clocks: `host = sensor + offset0 + drift·(sensor − s0) + step + delay`.
    struct Clocks {
        s0: u64,
        offset0_ns: i128,
        drift: f64,
        /// (sensor time from which, step ns).
        step: Option<(u64, i128)>,
    }

    impl Clocks {
        fn true_offset(&self, sensor_ns: u64) -> i128 {
            let mut o = self.offset0_ns + (self.drift * signed_diff(sensor_ns, self.s0)) as i128;
            if let Some((at, step)) = self.step
                && sensor_ns >= at
            {
                o += step;
            }
            o
        }
    }

    const MIN_DELAY_NS: f64 = 150_000.0;
    const MEAN_EXTRA_DELAY_NS: f64 = 400_000.0;

    /// Runs `seconds` of packets at `rate_hz`; returns the worst |estimate − (offset + delay_min)|
    /// over packets after `settle_s` from the start (and from the step), and the estimator.
    fn run(
        clocks: &Clocks,
        seed: u64,
        seconds: f64,
        rate_hz: f64,
        settle_s: f64,
    ) -> (f64, ClockOffsetEstimator) {
        let mut rng = SynthRng::new(seed);
        let mut est = ClockOffsetEstimator::default();
        let n = (seconds * rate_hz) as u64;
        let period = 1e9 / rate_hz;
        let mut worst: f64 = 0.0;
        for k in 0..n {
            let sensor = clocks.s0 + (k as f64 * period) as u64;
            let mut delay = MIN_DELAY_NS - MEAN_EXTRA_DELAY_NS * (1.0 - rng.uniform()).ln();
            // 1 % of packets late by 5–80 ms (a scheduling hiccup, a burst on the link).
            if rng.uniform() < 0.01 {
                delay += rng.range(5e6, 80e6);
            }
            let host = i128::from(sensor) + clocks.true_offset(sensor) + delay as i128;
            let host = u64::try_from(host).unwrap();
            est.push(sensor, host);
            let since_start = (sensor - clocks.s0) as f64 * 1e-9;
            let since_step = clocks
                .step
                .map_or(f64::INFINITY, |(at, _)| signed_diff(sensor, at) * 1e-9);
            let settled = since_start > settle_s && (since_step < 0.0 || since_step > settle_s);
            if settled {
                let e = est.offset_ns(sensor).unwrap() - clocks.true_offset(sensor);
                worst = worst.max((e as f64 - MIN_DELAY_NS).abs());
            }
        }
        (worst, est)
    }

    #[test]
    fn offset_is_the_lower_envelope_with_drift_and_spikes() {
        for seed in 0..8 {
            let mut rng = SynthRng::new(100 + seed);
            let clocks = Clocks {
                // Sensor booted a few seconds to hours ago; the host is at a 2026 epoch.
                s0: (rng.range(3.0, 20_000.0) * 1e9) as u64,
                offset0_ns: 1_780_000_000_000_000_000 + (rng.range(0.0, 1e9) as i128),
                drift: if seed % 2 == 0 { 50e-6 } else { -50e-6 },
                step: None,
            };
            let (worst, est) = run(&clocks, seed, 90.0, 640.0, 5.0);
            eprintln!(
                "seed {seed}: worst |error − delay_min| {worst:.0} ns, drift {:.3} ppm",
                est.drift_ppm()
            );
            // The error is on the scale of the minimum delay: the envelope sits within a few µs
            // of offset + delay_min (the minimum of 640 exponential delays per window), far below
            // the 150 µs minimum delay itself.
            assert!(worst < 0.2 * MIN_DELAY_NS, "seed {seed}: worst {worst} ns");
            assert!(
                (est.drift_ppm() - clocks.drift * 1e6).abs() < 1.0,
                "drift {}",
                est.drift_ppm()
            );
            assert_eq!(est.steps_detected(), 0);
        }
    }

    #[test]
    fn clock_steps_either_way_are_followed() {
        for (seed, step_ns) in [
            (1u64, 3_000_000i128),
            (2, -3_000_000),
            (3, 40_000_000),
            (4, -250_000_000),
        ] {
            let s0 = 7_000_000_000;
            let clocks = Clocks {
                s0,
                offset0_ns: 1_780_000_000_000_000_000,
                drift: 50e-6,
                step: Some((s0 + 40_000_000_000, step_ns)),
            };
            // An upward step needs `step_confirm_windows` windows to be believed.
            let (worst, est) = run(&clocks, seed, 80.0, 640.0, 6.0);
            eprintln!("step {step_ns} ns: worst |error − delay_min| {worst:.0} ns");
            assert!(
                worst < 0.2 * MIN_DELAY_NS,
                "step {step_ns}: worst {worst} ns"
            );
            assert_eq!(est.steps_detected(), 1, "step {step_ns}");
        }
    }

    #[test]
    fn a_congested_second_is_not_a_step() {
        // Every packet of one second delayed by 3 ms: the window minimum is above the envelope
        // but it is one window, not a step; the estimate must not move.
        let mut est = ClockOffsetEstimator::default();
        let offset: u64 = 1_780_000_000_000_000_000;
        let mut rng = SynthRng::new(9);
        for k in 0..(30 * 640u64) {
            let sensor = 1_000_000_000 + k * 1_562_500;
            let congested = (20 * 640..21 * 640).contains(&k);
            let delay = MIN_DELAY_NS - MEAN_EXTRA_DELAY_NS * (1.0 - rng.uniform()).ln()
                + if congested { 3e6 } else { 0.0 };
            est.push(sensor, sensor + offset + delay as u64);
            let e = est.offset_ns(sensor).unwrap() - i128::from(offset);
            if k > 640 * 3 {
                assert!(
                    (e as f64 - MIN_DELAY_NS).abs() < 0.2 * MIN_DELAY_NS,
                    "k {k}: {e}"
                );
            }
        }
        assert_eq!(est.steps_detected(), 0);
    }

    #[test]
    fn late_packets_are_ignored_and_a_reboot_restarts() {
        let mut est = ClockOffsetEstimator::default();
        let offset: u64 = 1_780_000_000_000_000_000;
        let mut rng = SynthRng::new(11);
        let mut delay = || (MIN_DELAY_NS - MEAN_EXTRA_DELAY_NS * (1.0 - rng.uniform()).ln()) as u64;
        for k in 0..(10 * 640u64) {
            let sensor = 50_000_000_000 + k * 1_562_500;
            est.push(sensor, sensor + offset + delay());
            // Every tenth packet is also seen again 1.5 s late (reordered, or fed twice).
            if k % 10 == 0 && k > 1000 {
                let old = sensor - 1_500_000_000;
                est.push(old, old + offset + delay() + 1_500_000_000);
            }
        }
        assert_eq!(est.steps_detected(), 0);
        // The sensor reboots: its clock restarts near zero, the offset jumps by 50 s.
        for k in 0..(10 * 640u64) {
            let sensor = 1_000_000 + k * 1_562_500;
            est.push(sensor, sensor + offset + 50_000_000_000 + delay());
        }
        assert_eq!(est.steps_detected(), 1);
        let e = est.offset_ns(10_000_000_000).unwrap() - i128::from(offset + 50_000_000_000);
        assert!((e as f64 - MIN_DELAY_NS).abs() < 0.2 * MIN_DELAY_NS, "{e}");
    }

    #[test]
    fn no_estimate_before_the_first_sample() {
        let est = ClockOffsetEstimator::default();
        assert_eq!(est.offset_ns(5), None);
        assert_eq!(est.to_host_ns(5), None);
    }
}
