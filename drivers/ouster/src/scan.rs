//! Scan assembly: lidar packets → [`LidarScan`]s, one per frame id.
//!
//! The batching rules are the vendor SDK's `ScanBatcher` (so that decoded scans match it exactly):
//! - a packet with a new frame id ends the scan in progress; that packet starts the next scan;
//! - a scan is also ended as soon as every packet slot of the column window has arrived (so a late
//!   duplicate of the finished frame is dropped rather than starting a bogus scan);
//! - packets of the frame just finished (duplicates) or of the frame before the current one
//!   (reordered) are dropped and counted;
//! - only columns whose status has the valid bit are written; every other column of the scan is
//!   zero in all channels, with zero timestamp, measurement id and status;
//! - `complete` = every column of the column window (which may wrap around 0) is valid.
//!
//! Images are row-major, `pixel = row * width + column`, staggered (column = measurement id) as the
//! sensor sends them; [`LidarScan::destagger`] gives the destaggered view.
//!
//! Buffers are allocated once per batcher/scan; steady state allocates nothing per packet.

use crate::meta::SensorInfo;
use crate::packet::{IMU_PACKET_BYTES, LidarPacket, PacketError, PacketFormat, Pixel, PixelLayout};

/// One assembled frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarScan {
    /// Columns (measurement ids per frame).
    pub width: usize,
    /// Rows (beams).
    pub height: usize,
    /// Frame id of the packets.
    pub frame_id: u32,
    /// Every column of the column window arrived valid.
    pub complete: bool,
    /// Range, mm (first return).
    pub range: Vec<u32>,
    /// Reflectivity.
    pub reflectivity: Vec<u8>,
    /// Signal photons (empty when the profile has none or it is not kept, see [`Channels`]).
    pub signal: Vec<u16>,
    /// Near-infrared photons.
    pub near_ir: Vec<u16>,
    /// Flags.
    pub flags: Vec<u8>,
    /// Second-return range, mm (empty for single-return profiles).
    pub range2: Vec<u32>,
    /// Second-return reflectivity (empty for single-return profiles).
    pub reflectivity2: Vec<u8>,
    /// Second-return signal (only RNG19 dual).
    pub signal2: Vec<u16>,
    /// Second-return flags (empty for single-return profiles).
    pub flags2: Vec<u8>,
    /// Per column: sensor timestamp, ns (0 where the column did not arrive valid).
    pub timestamps_ns: Vec<u64>,
    /// Per column: measurement id (0 where the column did not arrive valid).
    pub measurement_ids: Vec<u16>,
    /// Per column: status word (0 where the column did not arrive valid).
    pub status: Vec<u32>,
    /// Per packet slot (`measurement_id / columns_per_packet`): host receive time, ns (0 = none).
    pub packet_host_time_ns: Vec<u64>,
    /// Per packet slot: alert flags.
    pub alert_flags: Vec<u8>,
    /// Thermal shutdown status of the frame's first packet (0 = normal).
    pub thermal_shutdown: u8,
    /// Shot limiting status of the frame's first packet (0 = normal).
    pub shot_limiting: u8,
    /// Countdown to thermal shutdown, s.
    pub countdown_thermal_shutdown: u8,
    /// Countdown to shot limiting, s.
    pub countdown_shot_limiting: u8,
    /// Packets batched into this scan.
    pub packets: u32,
}

/// Which per-pixel channels a scan keeps, beyond range and reflectivity (always kept). A channel
/// not kept is an empty `Vec` in the [`LidarScan`] and is never decoded, which is most of the
/// decoding cost: the board detector needs only range (for xyz) and reflectivity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Channels {
    /// SIGNAL (and SIGNAL2), when the profile has it.
    pub signal: bool,
    /// NEAR_IR.
    pub near_ir: bool,
    /// FLAGS (and FLAGS2).
    pub flags: bool,
    /// The second return's range, reflectivity, signal and flags, when the profile has one.
    pub second_return: bool,
}

impl Channels {
    /// Every channel the profile has (the default; what the golden tests compare to the SDK).
    pub const ALL: Self = Self {
        signal: true,
        near_ir: true,
        flags: true,
        second_return: true,
    };
    /// Range and reflectivity only: what the board detector uses.
    pub const RANGE_REFLECTIVITY: Self = Self {
        signal: false,
        near_ir: false,
        flags: false,
        second_return: false,
    };
}

impl Default for Channels {
    fn default() -> Self {
        Self::ALL
    }
}

impl LidarScan {
    /// An empty scan of the right shape and of every channel of `fmt`.
    pub fn new(fmt: &PacketFormat) -> Self {
        Self::with_channels(fmt, Channels::ALL)
    }

    /// An empty scan of the right shape for `fmt`, keeping `keep`'s channels (the others are
    /// empty vectors).
    pub fn with_channels(fmt: &PacketFormat, keep: Channels) -> Self {
        let w = fmt.columns_per_frame as usize;
        let h = fmt.pixels_per_column;
        let n = w * h;
        let dual = fmt.pixel.has_second_return() && keep.second_return;
        let sig = fmt.pixel.has_signal() && keep.signal;
        let plane = |on: bool| if on { vec![0; n] } else { Vec::new() };
        let plane8 = |on: bool| if on { vec![0u8; n] } else { Vec::new() };
        let slots = w.div_ceil(fmt.columns_per_packet.max(1));
        Self {
            width: w,
            height: h,
            frame_id: 0,
            complete: false,
            range: vec![0; n],
            reflectivity: vec![0; n],
            signal: plane(sig),
            near_ir: plane(keep.near_ir),
            flags: plane8(keep.flags),
            range2: if dual { vec![0; n] } else { Vec::new() },
            reflectivity2: plane8(dual),
            signal2: plane(dual && sig),
            flags2: plane8(dual && keep.flags),
            timestamps_ns: vec![0; w],
            measurement_ids: vec![0; w],
            status: vec![0; w],
            packet_host_time_ns: vec![0; slots],
            alert_flags: vec![0; slots],
            thermal_shutdown: 0,
            shot_limiting: 0,
            countdown_thermal_shutdown: 0,
            countdown_shot_limiting: 0,
            packets: 0,
        }
    }

    /// Number of columns whose status is valid.
    pub fn valid_columns(&self) -> usize {
        self.status.iter().filter(|s| *s & 1 != 0).count()
    }

    /// Number of pixels with a non-zero first-return range.
    pub fn valid_pixels(&self) -> usize {
        self.range.iter().filter(|r| **r != 0).count()
    }

    /// Timestamp of the first valid column (in measurement-id order), ns.
    pub fn first_valid_column_timestamp_ns(&self) -> Option<u64> {
        self.status
            .iter()
            .zip(&self.timestamps_ns)
            .find(|(s, _)| **s & 1 != 0)
            .map(|(_, t)| *t)
    }

    /// Destaggers `img` (row-major, `width × height`) into `out`: row `r` is shifted right by
    /// `pixel_shift_by_row[r]` columns (cyclically), i.e. `out[r, (c + s) mod w] = img[r, c]`,
    /// as the SDK's `destagger(img, shifts, inverse=false)`.
    pub fn destagger<T: Copy + Default>(
        img: &[T],
        width: usize,
        pixel_shift_by_row: &[i32],
        out: &mut Vec<T>,
    ) {
        out.clear();
        out.resize(img.len(), T::default());
        if width == 0 {
            return;
        }
        for ((src, dst), s) in img
            .chunks_exact(width)
            .zip(out.chunks_exact_mut(width))
            .zip(pixel_shift_by_row.iter().chain(std::iter::repeat(&0)))
        {
            let w = width as i64;
            let off = ((i64::from(*s) % w + w) % w) as usize;
            let (head, tail) = src.split_at(width - off);
            if let Some(d) = dst.get_mut(off..) {
                d.copy_from_slice(head);
            }
            if let Some(d) = dst.get_mut(..off) {
                d.copy_from_slice(tail);
            }
        }
    }

    /// Pixel (`row`, `col`) decoded back into the packet's pixel struct (for tests and tools).
    pub fn pixel(&self, row: usize, col: usize) -> Option<Pixel> {
        let i = row.checked_mul(self.width)?.checked_add(col)?;
        if col >= self.width {
            return None;
        }
        Some(Pixel {
            range_mm: *self.range.get(i)?,
            reflectivity: *self.reflectivity.get(i)?,
            signal: self.signal.get(i).copied().unwrap_or(0),
            near_ir: *self.near_ir.get(i)?,
            flags: *self.flags.get(i)?,
            range2_mm: self.range2.get(i).copied().unwrap_or(0),
            reflectivity2: self.reflectivity2.get(i).copied().unwrap_or(0),
            signal2: self.signal2.get(i).copied().unwrap_or(0),
            flags2: self.flags2.get(i).copied().unwrap_or(0),
        })
    }
}

/// Counters of what the batcher did with packets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchStats {
    /// Lidar packets accepted into a scan.
    pub lidar_packets: u64,
    /// Packets of the wrong size for the metadata's profile.
    pub size_mismatch: u64,
    /// Packets whose serial or init_id is not the metadata's.
    pub id_mismatch: u64,
    /// Packets whose footer CRC is wrong.
    pub bad_crc: u64,
    /// Duplicates of a finished frame, dropped.
    pub dropped_duplicate: u64,
    /// Late packets of the previous frame, dropped.
    pub dropped_reordered: u64,
    /// Columns with a measurement id beyond the frame width, ignored.
    pub bad_measurement_id: u64,
    /// Scans emitted.
    pub scans: u64,
}

/// Kind of a UDP datagram in a capture or on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatagramKind {
    /// Size matches the metadata's lidar packets (identity is checked when parsed).
    Lidar,
    /// An IMU packet (on the IMU port, or the 48-byte LEGACY IMU size).
    Imu,
    /// A zone-monitor packet (on the zone-monitor port).
    ZoneMonitor,
    /// Anything else.
    Other,
}

/// Classifies a datagram by destination port and size, never by size alone as a profile: the
/// lidar packet size comes from the metadata. Lidar packets are accepted on any port (captures are
/// often recorded with other ports than the metadata's), their identity is checked at parse.
pub fn classify(
    info: &SensorInfo,
    fmt: Option<&PacketFormat>,
    dst_port: u16,
    len: usize,
) -> DatagramKind {
    if fmt.is_some_and(|f| f.packet_bytes == len) {
        return DatagramKind::Lidar;
    }
    if info.udp_port_imu == Some(dst_port) || len == IMU_PACKET_BYTES {
        return DatagramKind::Imu;
    }
    if info.udp_port_zm == Some(dst_port) {
        return DatagramKind::ZoneMonitor;
    }
    DatagramKind::Other
}

#[derive(Debug)]
struct State {
    in_progress: bool,
    current_id: u32,
    finished_id: Option<u32>,
    max_frame_id: u64,
    written: Vec<bool>,
    slot_in_window: Vec<bool>,
    slot_seen: Vec<bool>,
    expected_slots: usize,
    seen_slots: usize,
    window: (u32, u32),
    cache: Vec<u8>,
    cache_host_ns: u64,
    has_cache: bool,
    stats: BatchStats,
    keep: Channels,
}

/// Assembles packets into scans (see the module docs for the rules).
#[derive(Debug)]
pub struct ScanBatcher {
    fmt: PacketFormat,
    st: State,
}

impl ScanBatcher {
    /// A batcher for `info`'s packets, decoding every channel.
    pub fn new(info: &SensorInfo) -> Result<Self, PacketError> {
        Self::with_channels(info, Channels::ALL)
    }

    /// A batcher for `info`'s packets whose scans keep only `keep`'s channels (range and
    /// reflectivity always): channels not kept are not decoded.
    pub fn with_channels(info: &SensorInfo, keep: Channels) -> Result<Self, PacketError> {
        let fmt = PacketFormat::new(info)?;
        let w = fmt.columns_per_frame as usize;
        let cpp = fmt.columns_per_packet;
        let slots = w.div_ceil(cpp);
        let mut slot_in_window = vec![false; slots];
        for m in 0..info.columns_per_frame {
            if info.in_window(m)
                && let Some(s) = slot_in_window.get_mut(m as usize / cpp)
            {
                *s = true;
            }
        }
        let expected_slots = slot_in_window.iter().filter(|s| **s).count();
        let max_frame_id = match fmt.header {
            crate::meta::HeaderType::Fusa if !fmt.is_legacy() => u64::from(u32::MAX),
            _ => u64::from(u16::MAX),
        };
        Ok(Self {
            st: State {
                in_progress: false,
                current_id: 0,
                finished_id: None,
                max_frame_id,
                written: vec![false; w],
                slot_seen: vec![false; slots],
                slot_in_window,
                expected_slots,
                seen_slots: 0,
                window: info.column_window,
                cache: Vec::with_capacity(fmt.packet_bytes),
                cache_host_ns: 0,
                has_cache: false,
                stats: BatchStats::default(),
                keep,
            },
            fmt,
        })
    }

    /// The packet format.
    pub fn format(&self) -> &PacketFormat {
        &self.fmt
    }

    /// A scan with the right shape for this batcher (allocate once, reuse).
    pub fn new_scan(&self) -> LidarScan {
        LidarScan::with_channels(&self.fmt, self.st.keep)
    }

    /// The channels this batcher's scans keep.
    pub fn channels(&self) -> Channels {
        self.st.keep
    }

    /// Counters so far.
    pub fn stats(&self) -> BatchStats {
        self.st.stats
    }

    /// Feeds one lidar datagram. Returns `Ok(true)` when `scan` now holds a finished scan (read it
    /// before the next call, which reuses it). Invalid packets (size, identity, CRC) are counted,
    /// dropped and returned as the error; the scan in progress is unaffected.
    pub fn push(
        &mut self,
        payload: &[u8],
        host_ns: u64,
        scan: &mut LidarScan,
    ) -> Result<bool, PacketError> {
        if self.st.has_cache {
            self.st.has_cache = false;
            let cached = std::mem::take(&mut self.st.cache);
            let host = self.st.cache_host_ns;
            if let Ok(p) = self.fmt.parse_unchecked_ids(&cached) {
                // Already validated when it arrived; it starts a new scan, so cannot finish one
                // unless it alone completes the window.
                if batch(&self.fmt, &mut self.st, &p, host, scan) {
                    self.st.cache = cached;
                    // Re-queue the new payload as cache: the finished scan must be read first.
                    return self.queue_after_finish(payload, host_ns);
                }
            }
            self.st.cache = cached;
        }
        let p = match self.fmt.parse(payload) {
            Ok(p) => p,
            Err(e) => {
                match e {
                    PacketError::PacketTruncated { .. } => self.st.stats.size_mismatch += 1,
                    PacketError::IdMismatch { .. } => self.st.stats.id_mismatch += 1,
                    PacketError::BadCrc { .. } => self.st.stats.bad_crc += 1,
                    _ => {}
                }
                return Err(e);
            }
        };
        let fid = p.frame_id();
        let st = &mut self.st;
        let prev_of =
            |cur: u32| -> bool { u64::from(cur) == (u64::from(fid) + 1) % (st.max_frame_id + 1) };
        if st.in_progress {
            if prev_of(st.current_id) {
                st.stats.dropped_reordered += 1;
                return Ok(false);
            }
            if st.current_id != fid {
                finalize(&self.fmt, st, scan);
                st.cache.clear();
                st.cache.extend_from_slice(payload);
                st.cache_host_ns = host_ns;
                st.has_cache = true;
                return Ok(true);
            }
        } else if let Some(done) = st.finished_id {
            if done == fid {
                st.stats.dropped_duplicate += 1;
                return Ok(false);
            }
            if prev_of(done) {
                st.stats.dropped_reordered += 1;
                return Ok(false);
            }
        }
        Ok(batch(&self.fmt, &mut self.st, &p, host_ns, scan))
    }

    fn queue_after_finish(&mut self, payload: &[u8], host_ns: u64) -> Result<bool, PacketError> {
        // The cached packet completed a scan by itself (a one-packet window); the finished scan
        // must be read first, so the new payload is checked now and kept for the next call —
        // unless it is a duplicate or late packet of the frame just finished.
        match self.fmt.parse(payload) {
            Ok(p) => {
                let fid = p.frame_id();
                let st = &mut self.st;
                if let Some(done) = st.finished_id {
                    if done == fid {
                        st.stats.dropped_duplicate += 1;
                        return Ok(true);
                    }
                    if u64::from(done) == (u64::from(fid) + 1) % (st.max_frame_id + 1) {
                        st.stats.dropped_reordered += 1;
                        return Ok(true);
                    }
                }
                st.cache.clear();
                st.cache.extend_from_slice(payload);
                st.cache_host_ns = host_ns;
                st.has_cache = true;
                Ok(true)
            }
            Err(e) => {
                match e {
                    PacketError::PacketTruncated { .. } => self.st.stats.size_mismatch += 1,
                    PacketError::IdMismatch { .. } => self.st.stats.id_mismatch += 1,
                    PacketError::BadCrc { .. } => self.st.stats.bad_crc += 1,
                    _ => {}
                }
                // The finished scan is still ready.
                Ok(true)
            }
        }
    }

    /// Forgets the stream so far (the scan in progress, a cached packet and the id of the last
    /// finished frame), e.g. when a capture is replayed again from its start. Counters are kept.
    pub fn reset(&mut self) {
        self.st.in_progress = false;
        self.st.has_cache = false;
        self.st.finished_id = None;
    }

    /// At the end of a stream: finishes the scan in progress (batching a cached packet first).
    /// Returns true when `scan` holds a scan; call until it returns false.
    pub fn flush(&mut self, scan: &mut LidarScan) -> bool {
        if self.st.has_cache {
            self.st.has_cache = false;
            let cached = std::mem::take(&mut self.st.cache);
            let host = self.st.cache_host_ns;
            let done = match self.fmt.parse_unchecked_ids(&cached) {
                Ok(p) => batch(&self.fmt, &mut self.st, &p, host, scan),
                Err(_) => false,
            };
            self.st.cache = cached;
            if done {
                return true;
            }
        }
        if self.st.in_progress {
            finalize(&self.fmt, &mut self.st, scan);
            return true;
        }
        false
    }
}

fn start_scan(fmt: &PacketFormat, st: &mut State, p: &LidarPacket<'_>, scan: &mut LidarScan) {
    st.in_progress = true;
    st.current_id = p.frame_id();
    st.seen_slots = 0;
    st.slot_seen.iter_mut().for_each(|s| *s = false);
    st.written.iter_mut().for_each(|w| *w = false);
    if scan.width != fmt.columns_per_frame as usize || scan.height != fmt.pixels_per_column {
        *scan = LidarScan::with_channels(fmt, st.keep);
    }
    scan.frame_id = p.frame_id();
    scan.complete = false;
    scan.timestamps_ns.iter_mut().for_each(|t| *t = 0);
    scan.measurement_ids.iter_mut().for_each(|t| *t = 0);
    scan.status.iter_mut().for_each(|t| *t = 0);
    scan.packet_host_time_ns.iter_mut().for_each(|t| *t = 0);
    scan.alert_flags.iter_mut().for_each(|t| *t = 0);
    scan.thermal_shutdown = p.thermal_shutdown();
    scan.shot_limiting = p.shot_limiting();
    scan.countdown_thermal_shutdown = p.countdown_thermal_shutdown();
    scan.countdown_shot_limiting = p.countdown_shot_limiting();
    scan.packets = 0;
}

/// Batches a validated packet of the current (or a new) frame; true when the scan finished.
fn batch(
    fmt: &PacketFormat,
    st: &mut State,
    p: &LidarPacket<'_>,
    host_ns: u64,
    scan: &mut LidarScan,
) -> bool {
    if !st.in_progress {
        st.finished_id = None;
        start_scan(fmt, st, p, scan);
    }
    st.stats.lidar_packets += 1;
    scan.packets += 1;
    let w = scan.width;
    let cpp = fmt.columns_per_packet;

    let first = p
        .column(0)
        .map(|c| c.measurement_id() as usize)
        .unwrap_or(usize::MAX);
    let slot = first / cpp.max(1);
    if let Some(t) = scan.packet_host_time_ns.get_mut(slot) {
        *t = host_ns;
    }
    if let Some(a) = scan.alert_flags.get_mut(slot) {
        *a = p.alert_flags();
    }
    if let Some(seen) = st.slot_seen.get_mut(slot)
        && !*seen
    {
        *seen = true;
        if st.slot_in_window.get(slot).copied().unwrap_or(false) {
            st.seen_slots += 1;
        }
    }

    // Fast path: all columns valid with consecutive ids inside the frame.
    let mut block = first + cpp <= w;
    if block {
        for (i, c) in p.columns().enumerate() {
            if !c.is_valid() || c.measurement_id() as usize != first + i {
                block = false;
                break;
            }
        }
    }
    if block {
        batch_block(fmt, p, first, scan);
        for (i, c) in p.columns().enumerate() {
            let m = first + i;
            if let (Some(t), Some(id), Some(s), Some(wr)) = (
                scan.timestamps_ns.get_mut(m),
                scan.measurement_ids.get_mut(m),
                scan.status.get_mut(m),
                st.written.get_mut(m),
            ) {
                *t = c.timestamp_ns();
                *id = c.measurement_id();
                *s = c.status();
                *wr = true;
            }
        }
    } else {
        for c in p.columns() {
            let m = c.measurement_id() as usize;
            if m >= w {
                st.stats.bad_measurement_id += 1;
                continue;
            }
            if !c.is_valid() {
                continue;
            }
            write_column(fmt, c.pixel_bytes(), m, scan);
            if let (Some(t), Some(id), Some(s), Some(wr)) = (
                scan.timestamps_ns.get_mut(m),
                scan.measurement_ids.get_mut(m),
                scan.status.get_mut(m),
                st.written.get_mut(m),
            ) {
                *t = c.timestamp_ns();
                *id = c.measurement_id();
                *s = c.status();
                *wr = true;
            }
        }
    }

    if st.expected_slots > 0 && st.seen_slots >= st.expected_slots {
        finalize(fmt, st, scan);
        return true;
    }
    false
}

fn finalize(fmt: &PacketFormat, st: &mut State, scan: &mut LidarScan) {
    // Zero every column not written in this frame (all channels), as the SDK does.
    let w = scan.width;
    let h = scan.height;
    for m in 0..w {
        if st.written.get(m).copied().unwrap_or(false) {
            continue;
        }
        for r in 0..h {
            let i = r * w + m;
            zero_at(&mut scan.range, i);
            zero_at(&mut scan.reflectivity, i);
            zero_at(&mut scan.signal, i);
            zero_at(&mut scan.near_ir, i);
            zero_at(&mut scan.flags, i);
            zero_at(&mut scan.range2, i);
            zero_at(&mut scan.reflectivity2, i);
            zero_at(&mut scan.signal2, i);
            zero_at(&mut scan.flags2, i);
        }
    }
    let (a, b) = st.window;
    let valid = |m: u32| scan.status.get(m as usize).is_some_and(|s| s & 1 != 0);
    scan.complete = if a <= b {
        (a..=b).all(valid)
    } else {
        (a..fmt.columns_per_frame).all(valid) && (0..=b).all(valid)
    };
    st.in_progress = false;
    st.finished_id = Some(st.current_id);
    st.stats.scans += 1;
}

#[inline(always)]
fn zero_at<T: Default>(v: &mut [T], i: usize) {
    if let Some(x) = v.get_mut(i) {
        *x = T::default();
    }
}

/// Writes one column's pixels into column `m` (strided by the width).
fn write_column(fmt: &PacketFormat, px: &[u8], m: usize, scan: &mut LidarScan) {
    let n = fmt.pixel.bytes();
    let w = scan.width;
    for (r, bytes) in px.chunks_exact(n).enumerate() {
        let p = fmt.pixel.decode(bytes);
        let i = r * w + m;
        store(scan, i, &p);
    }
}

#[inline(always)]
fn store(scan: &mut LidarScan, i: usize, p: &Pixel) {
    if let Some(x) = scan.range.get_mut(i) {
        *x = p.range_mm;
    }
    if let Some(x) = scan.reflectivity.get_mut(i) {
        *x = p.reflectivity;
    }
    if let Some(x) = scan.signal.get_mut(i) {
        *x = p.signal;
    }
    if let Some(x) = scan.near_ir.get_mut(i) {
        *x = p.near_ir;
    }
    if let Some(x) = scan.flags.get_mut(i) {
        *x = p.flags;
    }
    if let Some(x) = scan.range2.get_mut(i) {
        *x = p.range2_mm;
    }
    if let Some(x) = scan.reflectivity2.get_mut(i) {
        *x = p.reflectivity2;
    }
    if let Some(x) = scan.signal2.get_mut(i) {
        *x = p.signal2;
    }
    if let Some(x) = scan.flags2.get_mut(i) {
        *x = p.flags2;
    }
}

/// Decodes a packet of `cpp` consecutive valid columns starting at `first` row by row, so writes
/// are contiguous along each image row.
fn batch_block(fmt: &PacketFormat, p: &LidarPacket<'_>, first: usize, scan: &mut LidarScan) {
    // Which block kernel fits the scan's channels: every channel of the profile, or range and
    // reflectivity only (the other planes empty). Any other mix takes the per-pixel path, which
    // stores into whatever planes exist.
    let n = scan.width * scan.height;
    let lean = scan.range.len() == n
        && scan.reflectivity.len() == n
        && [
            scan.signal.is_empty(),
            scan.near_ir.is_empty(),
            scan.flags.is_empty(),
            scan.range2.is_empty(),
            scan.reflectivity2.is_empty(),
            scan.signal2.is_empty(),
            scan.flags2.is_empty(),
        ]
        .iter()
        .all(|e| *e);
    if lean {
        match fmt.pixel {
            PixelLayout::Legacy => block_impl::<12, false, true, false>(fmt, p, first, scan, |b| {
                PixelLayout::Legacy.decode(b)
            }),
            PixelLayout::Single => block_impl::<12, false, true, false>(fmt, p, first, scan, |b| {
                PixelLayout::Single.decode(b)
            }),
            PixelLayout::Dual => block_impl::<16, true, true, false>(fmt, p, first, scan, |b| {
                PixelLayout::Dual.decode(b)
            }),
            PixelLayout::LowRate => {
                block_impl::<4, false, false, false>(fmt, p, first, scan, |b| {
                    PixelLayout::LowRate.decode(b)
                })
            }
            PixelLayout::LowRateDual => {
                block_impl::<8, true, false, false>(fmt, p, first, scan, |b| {
                    PixelLayout::LowRateDual.decode(b)
                })
            }
        }
        return;
    }
    match fmt.pixel {
        PixelLayout::Legacy => block_impl::<12, false, true, true>(fmt, p, first, scan, |b| {
            PixelLayout::Legacy.decode(b)
        }),
        PixelLayout::Single => block_impl::<12, false, true, true>(fmt, p, first, scan, |b| {
            PixelLayout::Single.decode(b)
        }),
        PixelLayout::Dual => {
            block_impl::<16, true, true, true>(fmt, p, first, scan, |b| PixelLayout::Dual.decode(b))
        }
        PixelLayout::LowRate => block_impl::<4, false, false, true>(fmt, p, first, scan, |b| {
            PixelLayout::LowRate.decode(b)
        }),
        PixelLayout::LowRateDual => block_impl::<8, true, false, true>(fmt, p, first, scan, |b| {
            PixelLayout::LowRateDual.decode(b)
        }),
    }
}

/// Maximum columns per packet the block path handles (metadata allows up to 64).
const MAX_BLOCK_COLUMNS: usize = 64;

/// `N` = pixel bytes. One slice per channel and image row; each pixel is decoded once (in
/// registers) and its fields stored straight into the row slices. `ALL`: the scan has every
/// channel of the profile; else only range and reflectivity (the caller checked which).
#[inline(always)]
fn block_impl<const N: usize, const DUAL: bool, const SIG: bool, const ALL: bool>(
    fmt: &PacketFormat,
    p: &LidarPacket<'_>,
    first: usize,
    scan: &mut LidarScan,
    decode: impl Fn(&[u8]) -> Pixel,
) {
    let cpp = fmt.columns_per_packet.min(MAX_BLOCK_COLUMNS);
    let mut cols: [&[u8]; MAX_BLOCK_COLUMNS] = [&[]; MAX_BLOCK_COLUMNS];
    for (slot, c) in cols.iter_mut().zip(p.columns()) {
        *slot = c.pixel_bytes();
    }
    let h = scan.height;
    let n = scan.width * h;
    let sizes_ok = cols.iter().take(cpp).all(|c| c.len() == h * N)
        && first + cpp <= scan.width
        && scan.range.len() == n
        && scan.reflectivity.len() == n
        && (!ALL || all_planes_sized::<DUAL, SIG>(scan, n));
    if cpp == 16 && sizes_ok {
        let mut c16: [&[u8]; 16] = [&[]; 16];
        for (d, c) in c16.iter_mut().zip(cols.iter()) {
            *d = c;
        }
        if ALL {
            block16::<N, DUAL, SIG>(&c16, first, scan, decode);
        } else {
            block16_lean::<N>(&c16, first, scan, decode);
        }
        return;
    }
    let w = scan.width;
    let cols = cols.get(..cpp).unwrap_or(&[]);
    for r in 0..h {
        let start = r * w + first;
        let off = r * N;
        for (k, col) in cols.iter().enumerate() {
            let px = decode(col.get(off..off + N).unwrap_or(&[]));
            store(scan, start + k, &px);
        }
    }
}

/// Whether every plane of a profile with (`DUAL`, `SIG`) holds `n` entries.
fn all_planes_sized<const DUAL: bool, const SIG: bool>(scan: &LidarScan, n: usize) -> bool {
    scan.near_ir.len() == n
        && scan.flags.len() == n
        && (!SIG || scan.signal.len() == n)
        && (!DUAL
            || (scan.range2.len() == n
                && scan.reflectivity2.len() == n
                && scan.flags2.len() == n
                && (!SIG || scan.signal2.len() == n)))
}

/// As [`block16`] for a scan of range and reflectivity only: the other fields are never
/// computed, and each row is two contiguous 16-entry stores.
#[inline(always)]
#[allow(clippy::indexing_slicing)] // Sizes validated by the caller (see block_impl): indices are in range.
fn block16_lean<const N: usize>(
    cols: &[&[u8]; 16],
    first: usize,
    scan: &mut LidarScan,
    decode: impl Fn(&[u8]) -> Pixel,
) {
    let w = scan.width;
    for r in 0..scan.height {
        let s = r * w + first;
        let off = r * N;
        let range = &mut scan.range[s..s + 16];
        let refl = &mut scan.reflectivity[s..s + 16];
        for k in 0..16 {
            let px = decode(&cols[k][off..off + N]);
            range[k] = px.range_mm;
            refl[k] = px.reflectivity;
        }
    }
}

/// The common case, 16 columns per packet, with every size checked by the caller: column `k`
/// holds `height × N` bytes, each channel `width × height` entries, `first + 16 <= width`.
#[inline(always)]
#[allow(clippy::indexing_slicing)] // Sizes validated by the caller (see above): indices are in range.
fn block16<const N: usize, const DUAL: bool, const SIG: bool>(
    cols: &[&[u8]; 16],
    first: usize,
    scan: &mut LidarScan,
    decode: impl Fn(&[u8]) -> Pixel,
) {
    let w = scan.width;
    // Channels a profile lacks write into these scratch rows, so one loop serves every profile.
    let (mut d16, mut d32, mut d8a, mut d8b) = ([0u16; 16], [0u32; 16], [0u8; 16], [0u8; 16]);
    let mut d16b = [0u16; 16];
    for r in 0..scan.height {
        let s = r * w + first;
        let off = r * N;
        let range = &mut scan.range[s..s + 16];
        let refl = &mut scan.reflectivity[s..s + 16];
        let nir = &mut scan.near_ir[s..s + 16];
        let flags = &mut scan.flags[s..s + 16];
        let sig: &mut [u16] = if SIG {
            &mut scan.signal[s..s + 16]
        } else {
            &mut d16
        };
        let (range2, refl2, flags2): (&mut [u32], &mut [u8], &mut [u8]) = if DUAL {
            (
                &mut scan.range2[s..s + 16],
                &mut scan.reflectivity2[s..s + 16],
                &mut scan.flags2[s..s + 16],
            )
        } else {
            (&mut d32, &mut d8a, &mut d8b)
        };
        let sig2: &mut [u16] = if DUAL && SIG {
            &mut scan.signal2[s..s + 16]
        } else {
            &mut d16b
        };
        for k in 0..16 {
            let px = decode(&cols[k][off..off + N]);
            range[k] = px.range_mm;
            refl[k] = px.reflectivity;
            nir[k] = px.near_ir;
            flags[k] = px.flags;
            if SIG {
                sig[k] = px.signal;
            }
            if DUAL {
                range2[k] = px.range2_mm;
                refl2[k] = px.reflectivity2;
                flags2[k] = px.flags2;
                if SIG {
                    sig2[k] = px.signal2;
                }
            }
        }
    }
}

/// Encodes `scan` back into lidar packet payloads, one per packet slot of the column window, in
/// slot order starting at the window's first column (the order the sensor sends them). Column
/// headers come from the scan (`timestamps_ns`, `status`; the measurement id is the column), pixels
/// from its channels; `header` supplies the frame id and status bytes. `out` is reused.
pub fn encode_scan(
    fmt: &PacketFormat,
    info: &SensorInfo,
    scan: &LidarScan,
    header: &crate::packet::PacketHeader,
    out: &mut Vec<Vec<u8>>,
) -> Result<(), PacketError> {
    let cpp = fmt.columns_per_packet;
    let w = fmt.columns_per_frame as usize;
    if scan.width != w || scan.height != fmt.pixels_per_column {
        return Err(PacketError::BadLayout(format!(
            "scan is {}x{}, the format {}x{}",
            scan.height, scan.width, fmt.pixels_per_column, w
        )));
    }
    let slots = w / cpp;
    let first_slot = info.column_window.0 as usize / cpp;
    let mut n = 0;
    let mut cols = Vec::with_capacity(cpp);
    for k in 0..slots {
        let slot = (first_slot + k) % slots;
        let m0 = slot * cpp;
        if !(m0..m0 + cpp).any(|m| info.in_window(m as u32)) {
            continue;
        }
        cols.clear();
        for m in m0..m0 + cpp {
            cols.push(crate::packet::ColumnHeader {
                timestamp_ns: scan.timestamps_ns.get(m).copied().unwrap_or(0),
                measurement_id: m as u16,
                status: scan.status.get(m).copied().unwrap_or(0),
            });
        }
        if out.len() <= n {
            out.push(Vec::new());
        }
        let Some(buf) = out.get_mut(n) else {
            continue;
        };
        fmt.encode_packet(
            header,
            &cols,
            |i, row| scan.pixel(row, m0 + i).unwrap_or_default(),
            buf,
        )?;
        n += 1;
    }
    out.truncate(n);
    Ok(())
}
