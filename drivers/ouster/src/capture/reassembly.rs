//! IP fragment reassembly with bounded memory.
//!
//! Fragments are keyed by (source, destination, protocol, identification), as RFC 791 (IPv4)
//! and RFC 8200 (IPv6, 32-bit identification) define a datagram. Each datagram in flight owns a reusable 64 KiB buffer and a sorted list of the byte
//! ranges received, so fragments may arrive in any order, more than once, or overlapping:
//!
//! - a fragment entirely inside data already received is a duplicate and is ignored;
//! - an overlap whose bytes agree with what was received is accepted (it changes nothing);
//! - an overlap whose bytes *disagree* makes the datagram ambiguous (the classic overlapping-
//!   fragment attack and the mark of a corrupt capture), so the whole datagram is dropped, as
//!   RFC 5722 requires for IPv6;
//! - a final fragment that contradicts the known end, or data beyond it, drops the datagram too.
//!
//! Memory is bounded: at most `max_in_flight` datagrams are held, each for at most `max_age_ns`
//! of capture time after its first fragment. When a new datagram needs a slot and none is free the
//! oldest is evicted. Every datagram given up this way is counted in `dropped`.
//!
//! The time of a reassembled datagram is the time of the fragment that completed it: that is
//! when a receiving socket would have had it (Linux stamps the reassembled packet with its last
//! fragment's time), so replay and live timing agree.

use std::net::IpAddr;

use super::ip::IPV4_MAX_PAYLOAD_BYTES;

/// How many incomplete datagrams may be held at once by default.
pub const DEFAULT_MAX_IN_FLIGHT: usize = 64;
/// How long (capture time) an incomplete datagram is kept by default. Ouster fragments arrive
/// within microseconds of each other; a second without completion means a fragment was lost.
pub const DEFAULT_MAX_AGE_NS: u64 = 1_000_000_000;

/// What identifies one datagram's fragments.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct FragmentKey {
    pub src: IpAddr,
    pub dst: IpAddr,
    pub protocol: u8,
    pub id: u32,
}

#[derive(Debug)]
struct Slot {
    key: FragmentKey,
    in_use: bool,
    first_time_ns: u64,
    /// The datagram's length, known once the last fragment (MF = 0) arrived.
    total: Option<usize>,
    /// Received byte ranges, sorted, disjoint and not adjacent (merged).
    ranges: Vec<(usize, usize)>,
    /// Reused across datagrams; grows to at most 64 KiB.
    buf: Vec<u8>,
}

/// The result of adding one fragment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Added {
    /// Stored; the datagram is still incomplete.
    Pending,
    /// The datagram is complete: its bytes are `payload(slot)`, of length `len`.
    Complete { slot: usize, len: usize },
    /// Nothing new in it (already received).
    Duplicate,
    /// The fragment cannot belong to any datagram (offset + length beyond 64 KiB, or a non-final
    /// fragment whose length is not a multiple of 8): ignored.
    Invalid,
    /// The fragment contradicted the datagram's other fragments: the datagram was dropped.
    Conflict,
}

/// Reassembles IP datagrams from fragments.
#[derive(Debug)]
pub(crate) struct Reassembler {
    slots: Vec<Slot>,
    max_in_flight: usize,
    max_age_ns: u64,
    /// Datagrams given up (evicted for age or room, contradicted, or left at end of stream).
    pub dropped: u64,
}

impl Reassembler {
    pub(crate) fn new(max_in_flight: usize, max_age_ns: u64) -> Self {
        Self {
            slots: Vec::new(),
            max_in_flight: max_in_flight.max(1),
            max_age_ns,
            dropped: 0,
        }
    }

    /// The bytes of a datagram reported `Complete`; valid until the next call to `add`.
    pub(crate) fn payload(&self, slot: usize, len: usize) -> &[u8] {
        self.slots
            .get(slot)
            .and_then(|s| s.buf.get(..len))
            .unwrap_or(&[])
    }

    /// Number of datagrams currently held incomplete.
    pub(crate) fn in_flight(&self) -> usize {
        self.slots.iter().filter(|s| s.in_use).count()
    }

    /// Drops every incomplete datagram (end of stream), counting them.
    pub(crate) fn flush(&mut self) {
        for slot in &mut self.slots {
            if slot.in_use {
                slot.in_use = false;
                self.dropped += 1;
            }
        }
    }

    /// Adds one fragment: `offset` in bytes, `more` the MF flag, `data` its payload, received at
    /// `time_ns`.
    pub(crate) fn add(
        &mut self,
        key: FragmentKey,
        time_ns: u64,
        offset: usize,
        more: bool,
        data: &[u8],
    ) -> Added {
        let end = offset.saturating_add(data.len());
        if end > IPV4_MAX_PAYLOAD_BYTES
            || (more && (!data.len().is_multiple_of(8) || data.is_empty()))
        {
            return Added::Invalid;
        }
        let index = match self.slots.iter().position(|s| s.in_use && s.key == key) {
            Some(i) => i,
            None => self.open(key, time_ns),
        };
        let Some(slot) = self.slots.get_mut(index) else {
            return Added::Invalid;
        };
        match slot.insert(offset, end, more, data) {
            Ok(duplicate) => match slot.total {
                Some(total) if slot.ranges == [(0, total)] => {
                    slot.in_use = false;
                    Added::Complete {
                        slot: index,
                        len: total,
                    }
                }
                _ if duplicate => Added::Duplicate,
                _ => Added::Pending,
            },
            Err(()) => {
                slot.in_use = false;
                self.dropped += 1;
                Added::Conflict
            }
        }
    }

    /// Finds a slot for a new datagram: expires old ones, reuses a free one, grows up to the
    /// limit, or evicts the oldest.
    fn open(&mut self, key: FragmentKey, time_ns: u64) -> usize {
        for slot in &mut self.slots {
            if slot.in_use && time_ns.saturating_sub(slot.first_time_ns) > self.max_age_ns {
                slot.in_use = false;
                self.dropped += 1;
            }
        }
        let index = if let Some(free) = self.slots.iter().position(|s| !s.in_use) {
            free
        } else if self.slots.len() < self.max_in_flight {
            self.slots.push(Slot {
                key,
                in_use: false,
                first_time_ns: time_ns,
                total: None,
                ranges: Vec::with_capacity(32),
                buf: Vec::new(),
            });
            self.slots.len() - 1
        } else {
            // Full: give up the datagram that has waited longest.
            let oldest = self
                .slots
                .iter()
                .enumerate()
                .min_by_key(|(_, s)| s.first_time_ns)
                .map_or(0, |(i, _)| i);
            self.dropped += 1;
            oldest
        };
        if let Some(slot) = self.slots.get_mut(index) {
            slot.key = key;
            slot.in_use = true;
            slot.first_time_ns = time_ns;
            slot.total = None;
            slot.ranges.clear();
        }
        index
    }
}

impl Slot {
    /// Stores `data` at `[offset, end)`. `Ok(true)`: nothing new; `Err`: contradiction.
    fn insert(&mut self, offset: usize, end: usize, more: bool, data: &[u8]) -> Result<bool, ()> {
        if !more {
            match self.total {
                Some(total) if total != end => return Err(()),
                _ => {}
            }
            if self.ranges.last().is_some_and(|&(_, e)| e > end) {
                return Err(());
            }
            self.total = Some(end);
        } else if self.total.is_some_and(|total| end > total) {
            return Err(());
        }
        // Overlapping bytes must agree with what is already held.
        let mut covered = 0;
        for &(s, e) in &self.ranges {
            let (lo, hi) = (s.max(offset), e.min(end));
            if lo < hi {
                let held = self.buf.get(lo..hi).ok_or(())?;
                let new = data.get(lo - offset..hi - offset).ok_or(())?;
                if held != new {
                    return Err(());
                }
                covered += hi - lo;
            }
        }
        if covered == end - offset {
            return Ok(true);
        }
        if self.buf.len() < end {
            // Grows once per slot to the largest datagram seen, then is reused.
            self.buf.resize(end, 0);
        }
        self.buf
            .get_mut(offset..end)
            .ok_or(())?
            .copy_from_slice(data);
        self.merge(offset, end);
        Ok(false)
    }

    /// Inserts `[offset, end)` into the sorted range list, merging neighbours and overlaps.
    fn merge(&mut self, offset: usize, end: usize) {
        // Fast path: in-order arrival extends the last range.
        if let Some(last) = self.ranges.last_mut()
            && last.1 == offset
        {
            last.1 = end;
            return;
        }
        let mut lo = offset;
        let mut hi = end;
        self.ranges.retain(|&(s, e)| {
            if e < lo || s > hi {
                true
            } else {
                lo = lo.min(s);
                hi = hi.max(e);
                false
            }
        });
        let at = self.ranges.partition_point(|&(s, _)| s < lo);
        self.ranges.insert(at, (lo, hi));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const KEY: FragmentKey = FragmentKey {
        src: IpAddr::V4(std::net::Ipv4Addr::new(10, 0, 0, 1)),
        dst: IpAddr::V4(std::net::Ipv4Addr::new(10, 0, 0, 2)),
        protocol: 17,
        id: 7,
    };

    fn data(len: usize) -> Vec<u8> {
        (0..len).map(|i| (i * 31 % 251) as u8).collect()
    }

    #[test]
    fn merge_keeps_ranges_sorted_and_disjoint() {
        let mut r = Reassembler::new(4, u64::MAX);
        let d = data(48);
        assert_eq!(r.add(KEY, 0, 16, true, &d[16..24]), Added::Pending);
        assert_eq!(r.add(KEY, 0, 32, true, &d[32..40]), Added::Pending);
        assert_eq!(r.add(KEY, 0, 0, true, &d[0..8]), Added::Pending);
        assert_eq!(r.slots[0].ranges, vec![(0, 8), (16, 24), (32, 40)]);
        assert_eq!(r.add(KEY, 0, 8, true, &d[8..32]), Added::Pending);
        assert_eq!(r.slots[0].ranges, vec![(0, 40)]);
        assert_eq!(
            r.add(KEY, 0, 40, false, &d[40..48]),
            Added::Complete { slot: 0, len: 48 }
        );
        assert_eq!(r.payload(0, 48), &d[..]);
    }

    #[test]
    fn contradicting_end_drops() {
        let mut r = Reassembler::new(4, u64::MAX);
        let d = data(32);
        assert_eq!(r.add(KEY, 0, 16, false, &d[16..32]), Added::Pending);
        assert_eq!(r.add(KEY, 0, 8, false, &d[8..16]), Added::Conflict);
        assert_eq!(r.dropped, 1);
        assert_eq!(r.in_flight(), 0);
    }
}
