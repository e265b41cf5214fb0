//! Arbitrary bytes as an observation log (`ObsLog::scan`, what the solver reads at restart):
//! header, record framing, CRC-32C, JSON records. Byte 0 picks the mode:
//! - even: the rest is the file as is (framing and checksums mostly fail: the torn-tail and
//!   corruption rules);
//! - odd: the rest is a list of `[kind u8][len u16 le][payload]` records that the target frames
//!   with valid checksums behind a valid header, so the JSON decoding of observations is reached;
//!   byte 0's bits 1..7 cut that many bytes off the end (a torn last append).
#![no_main]

use crc::{CRC_32_ISCSI, Crc};
use libfuzzer_sys::fuzz_target;
use planecal::output::obslog::{ObsLog, VERSION};
use std::path::Path;

const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// A log with valid header and checksums around the records described by `spec`.
fn framed(spec: &[u8]) -> Vec<u8> {
    let mut out = b"PCOBSLOG".to_vec();
    out.extend_from_slice(&VERSION.to_le_bytes());
    let crc = CRC32C.checksum(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    let mut rest = spec;
    while let Some((head, tail)) = rest.split_at_checked(3) {
        let [kind, l0, l1] = [head[0], head[1], head[2]];
        let len = usize::from(u16::from_le_bytes([l0, l1])).min(tail.len());
        let (payload, next) = tail.split_at(len);
        let mut len_kind = (len as u32).to_le_bytes().to_vec();
        len_kind.push(kind);
        let hcrc = CRC32C.checksum(&len_kind);
        out.extend_from_slice(&len_kind);
        out.extend_from_slice(&hcrc.to_le_bytes());
        out.extend_from_slice(payload);
        out.extend_from_slice(&CRC32C.checksum(payload).to_le_bytes());
        rest = next;
    }
    out
}

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    let path = Path::new("/fuzz/observations.log");
    let owned;
    let bytes = if sel & 1 == 0 {
        rest
    } else {
        owned = framed(rest);
        let cut = usize::from(sel >> 1).min(owned.len());
        &owned[..owned.len() - cut]
    };
    if let Ok(scan) = ObsLog::scan(bytes, path) {
        assert!(scan.valid_len <= bytes.len() as u64);
    }
});
