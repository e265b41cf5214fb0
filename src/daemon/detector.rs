//! The detector process: camera frames and LiDAR scans in, observations out.
//!
//! Each frame goes through the camera stage as it arrives; frames' detections and received
//! scans wait in a [`Merger`] that hands them on in the order [`crate::pipeline::calibrate`]
//! uses, so both give the same observations. A scan goes through the LiDAR stage when the merger
//! releases it (as `calibrate` searches it where it takes its place in that order): the camera
//! detections before it are known then, and with a known extrinsic (`--prior`, the boot check's
//! stored result) they predict where the board is ([`crate::pipeline::prior`]).

use super::bench::StatKind;
use super::camera::stopped_or;
use super::recording::Recording;
use super::{DaemonError, DetectorMessage, DetectorSummary, PEER_WAIT_TIMEOUT, wait_for};
use crate::board::detect::{DetectorConfig, GreyView};
use crate::ipc::{
    CameraSubscriber, FLAG_END_OF_STREAM, Flow, Ipc, IpcConfig, LidarSubscriber, Role, RunEnd,
    Woken,
};
use crate::lidar::ExtractConfig;
use crate::pipeline::camera::{CameraStage, CameraStageError};
use crate::pipeline::lidar::LidarStage;
use crate::pipeline::prior::{ExtrinsicPrior, Predictor};
use crate::solve::Observation;
use crate::solve::hold::{HoldConfig, HoldTracker};
use crate::solve::pairing::{CameraDetection, LidarBoardScan, PacketTime};
use ouster::LidarScan;
use std::collections::VecDeque;
use std::time::Duration;

/// A scan's stage result with its arrival time (the host time of its last packet).
#[derive(Debug, Clone)]
pub struct TimedScan {
    /// Host time its last packet arrived, ns.
    pub arrival_host_ns: u64,
    /// The board scan.
    pub scan: LidarBoardScan,
    /// Its packets' clock pairs.
    pub packets: Vec<PacketTime>,
}

/// What the merger orders scans by: the host time the scan's last packet arrived.
pub trait Arrival {
    /// Host time its last packet arrived, ns.
    fn arrival_host_ns(&self) -> u64;
}

impl Arrival for TimedScan {
    fn arrival_host_ns(&self) -> u64 {
        self.arrival_host_ns
    }
}

/// A scan in the detector's merger: received and not yet searched, or searched already (a
/// crashed predecessor's, from its journal).
// Moved, never copied, and few wait at a time: boxing would only add an allocation per scan.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum PendingScan {
    /// Received: searched when the merger releases it.
    Received {
        /// Host time its first packet arrived, ns.
        first_host_ns: u64,
        /// Host time its last packet arrived, ns.
        arrival_host_ns: u64,
        /// The scan.
        scan: LidarScan,
    },
    /// The LiDAR stage's result.
    Searched(TimedScan),
}

impl Arrival for PendingScan {
    fn arrival_host_ns(&self) -> u64 {
        match self {
            PendingScan::Received {
                arrival_host_ns, ..
            } => *arrival_host_ns,
            PendingScan::Searched(s) => s.arrival_host_ns,
        }
    }
}

/// What the merger hands to the tracker next.
// Short-lived (one per item, moved straight into the tracker): boxing would only add an
// allocation per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Merged<S = TimedScan> {
    /// A camera detection.
    Frame(CameraDetection),
    /// A LiDAR scan.
    Scan(S),
}

/// Orders two independently arriving streams as `calibrate` does: before each frame, every scan
/// that had arrived by the frame's capture time; after the last frame, the remaining scans.
///
/// A frame is released once the LiDAR stream has passed its time (a later scan arrived after it)
/// or ended; a scan once a frame at or after its arrival is known, or the camera stream ended.
/// Each stream must arrive in its own time order (a driver publishes in order).
#[derive(Debug)]
pub struct Merger<S = TimedScan> {
    frames: VecDeque<CameraDetection>,
    scans: VecDeque<S>,
    camera_ended: bool,
    lidar_ended: bool,
    last_scan_arrival_ns: Option<u64>,
    /// Live mode: release an item anyway once the other stream lags by more than this.
    max_wait_ns: Option<u64>,
    newest_ns: u64,
}

impl<S> Default for Merger<S> {
    fn default() -> Self {
        Merger {
            frames: VecDeque::new(),
            scans: VecDeque::new(),
            camera_ended: false,
            lidar_ended: false,
            last_scan_arrival_ns: None,
            max_wait_ns: None,
            newest_ns: 0,
        }
    }
}

impl<S: Arrival> Merger<S> {
    /// A merger for replay (waits for the other stream however long it takes).
    pub fn new() -> Self {
        Self::default()
    }

    /// A merger for live sensors: an item waits for the other stream at most `max_wait` (a dead
    /// sensor must not stall the other).
    pub fn live(max_wait: Duration) -> Self {
        Self {
            max_wait_ns: Some(u64::try_from(max_wait.as_nanos()).unwrap_or(u64::MAX)),
            ..Self::default()
        }
    }

    /// Adds a frame's detection.
    pub fn push_frame(&mut self, d: CameraDetection) {
        self.newest_ns = self.newest_ns.max(d.host_time_ns);
        self.frames.push_back(d);
    }

    /// Adds a scan.
    pub fn push_scan(&mut self, s: S) {
        let arrival = s.arrival_host_ns();
        self.newest_ns = self.newest_ns.max(arrival);
        self.last_scan_arrival_ns = Some(
            self.last_scan_arrival_ns
                .map_or(arrival, |t| t.max(arrival)),
        );
        self.scans.push_back(s);
    }

    /// The camera stream ended.
    pub fn end_camera(&mut self) {
        self.camera_ended = true;
    }

    /// The LiDAR stream ended.
    pub fn end_lidar(&mut self) {
        self.lidar_ended = true;
    }

    /// Both streams ended and everything was released.
    pub fn finished(&self) -> bool {
        self.camera_ended && self.lidar_ended && self.frames.is_empty() && self.scans.is_empty()
    }

    fn overdue(&self, t_ns: u64) -> bool {
        self.max_wait_ns
            .is_some_and(|w| self.newest_ns.saturating_sub(t_ns) > w)
    }

    /// The next item in time order whatever the other stream may still bring (live, once both
    /// sensors went quiet: nothing earlier is coming).
    pub fn pop_any(&mut self) -> Option<Merged<S>> {
        match (self.scans.front(), self.frames.front()) {
            (Some(s), Some(f)) if s.arrival_host_ns() > f.host_time_ns => {
                self.frames.pop_front().map(Merged::Frame)
            }
            (Some(_), _) => self.scans.pop_front().map(Merged::Scan),
            (None, Some(_)) => self.frames.pop_front().map(Merged::Frame),
            (None, None) => None,
        }
    }

    /// The next item whose place in the order is settled.
    pub fn pop(&mut self) -> Option<Merged<S>> {
        match (self.scans.front(), self.frames.front()) {
            (Some(s), Some(f)) => {
                if s.arrival_host_ns() <= f.host_time_ns {
                    self.scans.pop_front().map(Merged::Scan)
                } else {
                    self.frames.pop_front().map(Merged::Frame)
                }
            }
            (Some(s), None) => {
                if self.camera_ended || self.overdue(s.arrival_host_ns()) {
                    self.scans.pop_front().map(Merged::Scan)
                } else {
                    None
                }
            }
            (None, Some(f)) => {
                let passed = self
                    .last_scan_arrival_ns
                    .is_some_and(|t| t > f.host_time_ns);
                if self.lidar_ended || passed || self.overdue(f.host_time_ns) {
                    self.frames.pop_front().map(Merged::Frame)
                } else {
                    None
                }
            }
            (None, None) => None,
        }
    }
}

/// Spare scan buffers the detector keeps for the scans waiting in its merger (more are
/// allocated while more wait, as when the camera stalls; the extra ones are dropped).
const SPARE_SCANS: usize = 4;

/// The detector's computation without IPC: stages, merger and tracker.
#[derive(Debug)]
pub struct DetectorCore {
    camera: CameraStage,
    lidar: LidarStage,
    /// A scan of the metadata's shape, the pattern of every received one.
    template: LidarScan,
    /// Buffers of scans searched already, for the next received ones.
    spare: Vec<LidarScan>,
    tracker: HoldTracker,
    merger: Merger<PendingScan>,
    /// With a known extrinsic: the board predicted in each scan from the frames before it.
    predictor: Option<Predictor>,
    summary: DetectorSummary,
    /// Live: the stages' outputs are journaled for a restarted detector ([`super::journal`]).
    journal: Option<super::journal::Journal>,
    /// `planecal bench pipeline`: each searched scan's (last packet, search started, searched)
    /// host times, ns.
    searches: Option<Vec<(u64, u64, u64)>>,
}

impl DetectorCore {
    /// The stages for `rec`'s camera, board and LiDAR, with `calibrate`'s default settings.
    pub fn new(rec: &Recording, merger: Merger<PendingScan>) -> Result<Self, DaemonError> {
        let batcher = rec.batcher()?;
        let lidar = LidarStage::new(
            &rec.info,
            &rec.board,
            ExtractConfig::default(),
            batcher.format().columns_per_packet,
        )
        .map_err(|e| {
            DaemonError::Input(crate::pipeline::PipelineError::Profile {
                path: rec.metadata.clone(),
                message: e.to_string(),
            })
        })?;
        let camera = CameraStage::new(
            Box::new(rec.intrinsics.model.clone()),
            rec.board.clone(),
            DetectorConfig::default(),
        );
        let template = batcher.new_scan();
        Ok(Self {
            camera,
            lidar,
            template,
            spare: Vec::new(),
            tracker: HoldTracker::new(&rec.board, HoldConfig::default()),
            merger,
            predictor: None,
            summary: DetectorSummary::default(),
            journal: None,
            searches: None,
        })
    }

    /// Logs when each scan's search starts and ends (for the latency records of `planecal bench
    /// pipeline`: a scan is searched when the merger releases it, not when it arrives, so its
    /// record is taken then: end to end from its last packet, 'in detector' the search).
    pub fn log_searches(&mut self) {
        self.searches.get_or_insert_with(Vec::new);
    }

    /// The searches logged since the last call: (last packet, started, done) host times.
    pub fn take_searches(&mut self) -> Vec<(u64, u64, u64)> {
        self.searches
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }

    /// Searches each scan with the board predicted from `prior` and the camera's pose (as
    /// `calibrate` with [`crate::pipeline::CalibrateOptions::prior`]). Before any input.
    pub fn set_prior(&mut self, prior: ExtrinsicPrior, board: &crate::board::Board) {
        self.predictor = Some(Predictor::new(prior, board, self.lidar.config()));
    }

    /// Runs the camera stage on one grey frame and queues the detection.
    pub fn frame(&mut self, t_ns: u64, width: usize, height: usize, stride: usize, grey: &[u8]) {
        self.summary.frames += 1;
        let detection = GreyView::new(width, height, stride, grey)
            .map_err(CameraStageError::from)
            .and_then(|view| self.camera.process(t_ns, &view));
        match detection {
            Ok(d) => {
                if d.board.is_some() {
                    self.summary.frames_with_board += 1;
                }
                if let Some(j) = &mut self.journal {
                    j.record_frame(&d);
                }
                self.merger.push_frame(d);
            }
            Err(e) => {
                self.summary.frames_skipped += 1;
                tracing::warn!(t_ns, error = %e, "skipping camera frame");
            }
        }
    }

    /// Rebuilds the decoder's scan from a received one and queues it; the LiDAR stage searches
    /// it when the merger releases it.
    pub fn scan(
        &mut self,
        header: &crate::ipc::LidarScanHeader,
        view: &crate::ipc::LidarScanView<'_>,
    ) -> Result<(), DaemonError> {
        let t = &self.template;
        let (w, h) = (header.width as usize, header.height as usize);
        if w != t.width
            || h != t.height
            || view.packet_host_time_ns.len() != t.packet_host_time_ns.len()
        {
            return Err(DaemonError::Protocol {
                what: "lidar scan",
                detail: format!(
                    "{h}×{w} with {} packet slots, the metadata describes {}×{} with {}",
                    view.packet_host_time_ns.len(),
                    t.height,
                    t.width,
                    t.packet_host_time_ns.len()
                ),
            });
        }
        let mut s = self.spare.pop().unwrap_or_else(|| self.template.clone());
        s.frame_id = header.frame_id;
        s.complete = header.valid_columns == header.width;
        fill(&mut s.timestamps_ns, view.column_timestamps_ns);
        fill(&mut s.packet_host_time_ns, view.packet_host_time_ns);
        fill(&mut s.range, view.range_mm);
        fill(&mut s.status, view.column_status);
        fill(&mut s.reflectivity, view.reflectivity);
        self.summary.scans += 1;
        let packets = self.lidar.packet_times(&s);
        let first = packets.iter().map(|p| p.host_ns).min();
        let last = packets.iter().map(|p| p.host_ns).max();
        match (first, last) {
            (Some(first_host_ns), Some(arrival_host_ns)) => {
                self.merger.push_scan(PendingScan::Received {
                    first_host_ns,
                    arrival_host_ns,
                    scan: s,
                });
            }
            // No packet with a valid column: nothing to search (as the stage says).
            _ => self.spare.push(s),
        }
        Ok(())
    }

    /// Live: journals every later stage output in `journal`, after queueing `restored` (the
    /// outputs a crashed predecessor journaled, in their order) ahead of them; the LiDAR
    /// tracker takes the plates the predecessor's had remembered.
    pub fn resume_from_journal(&mut self, journal: super::journal::Journal, restored: Vec<Merged>) {
        self.lidar.restore_plates(journal.restored_plates());
        for item in restored {
            match item {
                Merged::Frame(d) => self.merger.push_frame(d),
                Merged::Scan(s) => self.merger.push_scan(PendingScan::Searched(s)),
            }
        }
        self.journal = Some(journal);
    }

    /// The merger (to end streams).
    pub fn merger_mut(&mut self) -> &mut Merger<PendingScan> {
        &mut self.merger
    }

    /// Hands one released item to the tracker (a received scan searched first, with the board
    /// predicted from the frames released before it); the observations it completed go to `out`.
    fn hand_on(&mut self, item: Merged<PendingScan>, out: &mut Vec<Observation>) {
        let timed = match item {
            Merged::Frame(d) => {
                if let Some(p) = &mut self.predictor {
                    p.observe(&d);
                }
                out.extend(self.tracker.push_camera(d));
                return;
            }
            Merged::Scan(PendingScan::Searched(s)) => s,
            Merged::Scan(PendingScan::Received {
                first_host_ns,
                arrival_host_ns,
                scan,
            }) => {
                let started_ns = self.searches.is_some().then(super::now_ns);
                let prior = self
                    .predictor
                    .as_ref()
                    .and_then(|p| p.predict(first_host_ns, arrival_host_ns));
                let result = self.lidar.process(&scan, prior.as_ref());
                if let (Some(log), Some(t0)) = (&mut self.searches, started_ns) {
                    log.push((arrival_host_ns, t0, super::now_ns()));
                }
                let frame_id = scan.frame_id;
                if self.spare.len() < SPARE_SCANS {
                    self.spare.push(scan);
                }
                match result {
                    Ok(Some((scan, packets))) => {
                        if scan.board.is_some() {
                            self.summary.scans_with_board += 1;
                        }
                        let timed = TimedScan {
                            arrival_host_ns,
                            scan,
                            packets,
                        };
                        if let Some(j) = &mut self.journal {
                            j.record_scan(&timed);
                            j.record_plates(arrival_host_ns, self.lidar.plates());
                        }
                        timed
                    }
                    Ok(None) => return,
                    Err(e) => {
                        tracing::warn!(frame_id, error = %e, "skipping lidar scan");
                        return;
                    }
                }
            }
        };
        for p in &timed.packets {
            self.tracker.observe_packet(*p);
        }
        out.extend(self.tracker.push_scan(timed.scan));
    }

    /// Hands every settled item to the tracker; the observations it completed.
    pub fn drain(&mut self) -> Vec<Observation> {
        let mut out = Vec::new();
        while let Some(item) = self.merger.pop() {
            self.hand_on(item, &mut out);
        }
        out
    }

    /// Live, after both sensors were quiet for a while: hands every queued item to the tracker
    /// and ends the hold in progress (its observation is published now rather than when the board
    /// is next seen moving). The tracker carries on with later items.
    pub fn flush_idle(&mut self) -> Vec<Observation> {
        let mut out = Vec::new();
        while let Some(item) = self.merger.pop_any() {
            self.hand_on(item, &mut out);
        }
        out.extend(self.tracker.finish());
        out
    }

    /// After both streams ended: the tracker's last observations.
    pub fn finish(&mut self) -> Vec<Observation> {
        let mut out = self.drain();
        out.extend(self.tracker.finish());
        out
    }

    /// The counts so far.
    pub fn summary(&self) -> DetectorSummary {
        let mut s = self.summary.clone();
        s.holds = self.tracker.stats().holds as u64;
        s
    }
}

/// The prior at `path` for [`DetectorCore::set_prior`]; `None`, with a warning, when it cannot
/// be used (the detector then searches as without one).
pub fn load_prior(path: &std::path::Path) -> Option<ExtrinsicPrior> {
    match ExtrinsicPrior::read(path) {
        Ok(p) => {
            tracing::info!(path = %path.display(), "predicting the board in each scan from this extrinsic");
            Some(p)
        }
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "prior not usable; searching each scan without it");
            None
        }
    }
}

fn fill<T: Copy>(dst: &mut Vec<T>, src: &[T]) {
    dst.clear();
    dst.extend_from_slice(src);
}

/// Runs the detector until both input streams ended (replay) or a stop: receives, processes,
/// publishes observations, and at the end a [`DetectorMessage::EndOfStream`].
pub fn run(
    config: &IpcConfig,
    rec: &Recording,
    prior: Option<ExtrinsicPrior>,
) -> Result<DetectorSummary, DaemonError> {
    let ipc = Ipc::open(config, Role::Detector)?;
    let mut core = DetectorCore::new(rec, Merger::new())?;
    if let Some(p) = prior {
        core.set_prior(p, &rec.board);
    }
    let mut publisher = ipc.observation_publisher::<DetectorMessage>()?;
    // Observations sent before the solver subscribes would reach no one.
    if !wait_for(&ipc, PEER_WAIT_TIMEOUT, || publisher.subscriber_count() > 0)? {
        return Err(stopped_or(&ipc, "detector"));
    }
    // Subscribe to the sensors only now, right before receiving: the replay drivers start
    // publishing as soon as a subscriber is registered, and iceoryx2 silently drops samples for a
    // registered subscriber that has not yet connected its side (it connects when it receives)
    // once its queue is full. Subscribing before waiting for the solver lost frames and scans
    // whenever the solver was slow to start (seen under load: 29 of 46 scans received). The
    // lossless publishers also resend what reached no one (`SlicePublisher::publish_with`).
    let camera: CameraSubscriber = ipc.camera_subscriber()?;
    let lidar: LidarSubscriber = ipc.lidar_subscriber()?;
    let waiter = ipc.waiter()?;
    let mut failure: Option<DaemonError> = None;
    let mut published = 0u64;
    // Latency records for `planecal bench pipeline` (off unless its variable names a file).
    let mut stats = super::bench::LatencyLog::from_env();
    if stats.enabled() {
        core.log_searches();
    }
    // The reference time of the last input handled: an observation is charged to it.
    let mut last_reference_ns = 0u64;
    let mut step = |woken: Woken,
                    core: &mut DetectorCore,
                    publisher: &mut crate::ipc::MessagePublisher<
        DetectorMessage,
        crate::ipc::ObservationHeader,
    >|
     -> Result<Flow, DaemonError> {
        // Whichever source woke us, take from both in turn until both are empty: draining one
        // queue completely first would starve the other while its publisher keeps refilling it
        // (lossless replay), and the merger needs both streams to advance.
        let _ = woken;
        loop {
            let mut progress = false;
            if let Some(sample) = camera.receive()? {
                progress = true;
                let h = *sample.header();
                if h.flags & FLAG_END_OF_STREAM != 0 {
                    core.merger_mut().end_camera();
                } else {
                    let received_ns = super::now_ns();
                    let (grey, _) = sample.planes()?;
                    core.frame(
                        h.capture_time_ns,
                        h.width as usize,
                        h.height as usize,
                        h.grey_stride as usize,
                        grey,
                    );
                    stats.record(StatKind::Frame, h.capture_time_ns, received_ns);
                    last_reference_ns = h.capture_time_ns;
                }
            }
            if let Some(sample) = lidar.receive()? {
                progress = true;
                let h = *sample.header();
                if h.flags & FLAG_END_OF_STREAM != 0 {
                    core.merger_mut().end_lidar();
                } else {
                    let view = sample.scan()?;
                    core.scan(&h, &view)?;
                    // A scan is complete with its last packet.
                    let last_packet_ns = view.packet_host_time_ns.iter().copied().max();
                    last_reference_ns = last_packet_ns.unwrap_or(h.host_receive_time_ns);
                }
            }
            if !progress {
                break;
            }
            // Observations as soon as they are complete, not after the queues ran dry.
            for o in core.drain() {
                let received_ns = super::now_ns();
                publisher.publish(&DetectorMessage::Observation(Box::new(o)))?;
                stats.record(StatKind::Observation, last_reference_ns, received_ns);
                published += 1;
            }
            for (reference_ns, received_ns, done_ns) in core.take_searches() {
                stats.record_done(StatKind::Scan, reference_ns, received_ns, done_ns);
            }
        }
        let ended = {
            let m = core.merger_mut();
            m.camera_ended && m.lidar_ended
        };
        let observations = if ended { core.finish() } else { core.drain() };
        for o in observations {
            let received_ns = super::now_ns();
            publisher.publish(&DetectorMessage::Observation(Box::new(o)))?;
            stats.record(StatKind::Observation, last_reference_ns, received_ns);
            published += 1;
        }
        for (reference_ns, received_ns, done_ns) in core.take_searches() {
            stats.record_done(StatKind::Scan, reference_ns, received_ns, done_ns);
        }
        if ended {
            let mut summary = core.summary();
            summary.observations = published;
            publisher.publish(&DetectorMessage::EndOfStream(summary))?;
            return Ok(Flow::Stop);
        }
        Ok(Flow::Continue)
    };
    let end = waiter.run(&[&camera, &lidar], None, |woken| {
        match step(woken, &mut core, &mut publisher) {
            Ok(flow) => flow,
            Err(e) => {
                failure = Some(e);
                Flow::Stop
            }
        }
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    if end == RunEnd::StopRequested {
        return Err(DaemonError::Stopped);
    }
    if let Err(e) = stats.write() {
        tracing::warn!(error = %e, "latency records not written");
    }
    // Keep the observation segment alive until the solver has read it and left.
    wait_for(&ipc, Duration::MAX, || publisher.subscriber_count() == 0)?;
    let summary = core.summary();
    tracing::info!(?summary, "detector done");
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::synth::SynthRng;

    fn frame(t: u64) -> CameraDetection {
        CameraDetection {
            host_time_ns: t,
            board: None,
        }
    }

    fn scan(a: u64) -> TimedScan {
        let p = PacketTime {
            sensor_ns: a,
            host_ns: a,
        };
        TimedScan {
            arrival_host_ns: a,
            scan: LidarBoardScan {
                first_packet: p,
                last_packet: p,
                board: None,
            },
            packets: vec![p],
        }
    }

    /// `calibrate`'s order: before each frame every scan arrived by its time, then the rest.
    fn reference(frames: &[u64], scans: &[u64]) -> Vec<(bool, u64)> {
        let mut out = Vec::new();
        let mut s = scans.iter().peekable();
        for &f in frames {
            while let Some(&&a) = s.peek() {
                if a > f {
                    break;
                }
                out.push((false, a));
                s.next();
            }
            out.push((true, f));
        }
        out.extend(s.map(|&a| (false, a)));
        out
    }

    fn key(m: Merged) -> (bool, u64) {
        match m {
            Merged::Frame(f) => (true, f.host_time_ns),
            Merged::Scan(s) => (false, s.arrival_host_ns),
        }
    }

    /// Whatever the interleaving of the two streams' arrivals (each in its own order), the
    /// merger releases items in `calibrate`'s order — over many random streams, including ties.
    #[test]
    fn merge_order_equals_calibrate_order_for_any_interleaving() {
        for seed in 0..300u64 {
            let mut rng = SynthRng::new(seed);
            let mut times = |n: usize, step: f64| {
                let mut t = 1_000u64;
                (0..n)
                    .map(|_| {
                        // Coarse steps so that equal times occur.
                        t += (rng.range(0.0, step) as u64) * 10;
                        t
                    })
                    .collect::<Vec<u64>>()
            };
            let frames = times(1 + (seed % 17) as usize, 6.0);
            let scans = times(1 + (seed % 11) as usize, 9.0);
            let want = reference(&frames, &scans);
            let mut rng = SynthRng::new(seed ^ 0xabcd);
            let mut m = Merger::new();
            let (mut fi, mut si) = (0, 0);
            let mut got = Vec::new();
            while fi < frames.len() || si < scans.len() || !m.finished() {
                let pick_frame = if fi >= frames.len() {
                    false
                } else if si >= scans.len() {
                    true
                } else {
                    rng.uniform() < 0.5
                };
                if fi < frames.len() && pick_frame {
                    m.push_frame(frame(frames[fi]));
                    fi += 1;
                    if fi == frames.len() {
                        m.end_camera();
                    }
                } else if si < scans.len() {
                    m.push_scan(scan(scans[si]));
                    si += 1;
                    if si == scans.len() {
                        m.end_lidar();
                    }
                }
                while let Some(x) = m.pop() {
                    got.push(key(x));
                }
                if fi == frames.len() && si == scans.len() {
                    assert!(m.finished(), "seed {seed}: items left after both ends");
                }
            }
            assert_eq!(got, want, "seed {seed}: frames {frames:?} scans {scans:?}");
        }
    }

    /// A frame is not released while a scan arriving before it may still come.
    #[test]
    fn frame_waits_for_the_lidar_stream_to_pass_its_time() {
        let mut m = Merger::new();
        m.push_frame(frame(100));
        assert!(m.pop().is_none());
        m.push_scan(scan(90));
        assert_eq!(m.pop().map(key), Some((false, 90)));
        assert!(m.pop().is_none(), "a scan at ≤ 100 may still arrive");
        m.push_scan(scan(130));
        assert_eq!(m.pop().map(key), Some((true, 100)));
        assert!(m.pop().is_none(), "a frame at ≤ 130 may still arrive");
        m.end_camera();
        assert_eq!(m.pop().map(key), Some((false, 130)));
    }

    /// Live: a stalled stream holds the other back at most the configured wait.
    #[test]
    fn live_merger_releases_after_the_wait() {
        let mut m = Merger::live(Duration::from_nanos(50));
        m.push_frame(frame(100));
        m.push_frame(frame(140));
        assert!(m.pop().is_none());
        m.push_frame(frame(160));
        assert_eq!(m.pop().map(key), Some((true, 100)));
        assert!(m.pop().is_none());
    }
}
