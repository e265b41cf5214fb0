//! Arbitrary bytes as the live detector's journal (`planecal::daemon::journal::read_journal`,
//! what a restarted detector reads back): record framing, CRC-32C, postcard entries and their
//! plausibility checks. Bytes 0..8 are the reading time (host ns, little endian), so entries can
//! fall inside the journal's span; byte 8 picks the mode:
//! - even: the rest is the file as is (framing and checksums mostly fail: the torn-tail rule);
//! - odd: the rest is a list of `[len u16 le][payload]` records that the target frames with valid
//!   checksums, so the postcard decoding and the plausibility checks are reached; byte 8's bits
//!   1..7 cut that many bytes off the end (a torn last append).
#![no_main]

use crc::{CRC_32_ISCSI, Crc};
use libfuzzer_sys::fuzz_target;
use planecal::daemon::journal::read_journal;

const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// The records described by `spec`, framed as the journal frames them; with their count.
fn framed(spec: &[u8]) -> (Vec<u8>, usize) {
    let mut out = Vec::new();
    let mut n = 0;
    let mut rest = spec;
    while let Some((head, tail)) = rest.split_at_checked(2) {
        let len = usize::from(u16::from_le_bytes([head[0], head[1]])).min(tail.len());
        let (payload, next) = tail.split_at(len);
        out.extend_from_slice(&(len as u32).to_le_bytes());
        out.extend_from_slice(&CRC32C.checksum(payload).to_le_bytes());
        out.extend_from_slice(payload);
        n += 1;
        rest = next;
    }
    (out, n)
}

fuzz_target!(|data: &[u8]| {
    let Some((now, rest)) = data.split_at_checked(8) else {
        return;
    };
    let now_ns = u64::from_le_bytes(now.try_into().unwrap());
    let Some((&sel, rest)) = rest.split_first() else {
        return;
    };
    let owned;
    let (bytes, records) = if sel & 1 == 0 {
        // A record is at least its 8-byte header.
        (rest, rest.len() / 8)
    } else {
        let (all, n) = framed(rest);
        owned = all;
        let cut = usize::from(sel >> 1).min(owned.len());
        (&owned[..owned.len() - cut], n)
    };
    let contents = read_journal(bytes, now_ns);
    assert!(contents.restored.len() + contents.rejected <= records);
});
