//! Arbitrary bytes as what a subscriber receives: the first byte picks
//! 0. an `Observation` payload (postcard, detector → solver),
//! 1. a `Status` payload (postcard, solver → anyone), then its human, one-line and JSON renderings,
//! 2. a `CameraFrameHeader` (its fields from the next 40 bytes) splitting a frame slice,
//! 3. a `LidarScanHeader` (fields from the next 40 bytes) viewing a scan slice.
//!
//! For the slice headers the slice is the rest of the input, or (selector bit 7) a zeroed buffer
//! of exactly the length the header announces when that is at most 4 MiB, so the success path and
//! the in-place casts are reached too; bits 4..6 shift the slice start, for misaligned slices.
#![no_main]

use libfuzzer_sys::fuzz_target;
use planecal::ipc::{CameraFrameHeader, LidarScanHeader, SliceHeader};
use planecal::solve::Observation;
use planecal::status::Status;

/// Largest announced payload the target allocates to match a header (bytes).
const MAX_MATCHED_PAYLOAD_BYTES: usize = 4 << 20;

/// Reads fields off the front of a byte slice, zero when it runs out.
struct Fields<'a>(&'a [u8]);

impl Fields<'_> {
    fn u32(&mut self) -> u32 {
        let (head, rest) = self.0.split_at_checked(4).unwrap_or((&[], &[]));
        self.0 = rest;
        <[u8; 4]>::try_from(head).map_or(0, u32::from_le_bytes)
    }
    fn u64(&mut self) -> u64 {
        u64::from(self.u32()) | (u64::from(self.u32()) << 32)
    }
}

/// Runs `f` on the slice the selector asks for: `rest`, or a zeroed buffer of `announced` bytes
/// starting `shift` bytes into an 8-aligned allocation.
fn with_slice(sel: u8, rest: &[u8], announced: Option<usize>, f: impl FnOnce(&[u8])) {
    let shift = usize::from((sel >> 4) & 7);
    match announced {
        Some(len) if sel & 0x80 != 0 && len <= MAX_MATCHED_PAYLOAD_BYTES => {
            let words = vec![0u64; (len + shift).div_ceil(8)];
            let bytes: &[u8] = bytemuck_bytes(&words);
            if let Some(s) = bytes.get(shift..shift + len) {
                f(s);
            }
        }
        _ => f(rest.get(shift.min(rest.len())..).unwrap_or(&[])),
    }
}

/// The bytes of a `u64` buffer (native order; only the alignment matters here).
fn bytemuck_bytes(words: &[u64]) -> &[u8] {
    // SAFETY: any initialised `u64` memory is valid as bytes, the length is the same memory's.
    unsafe { std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), words.len() * 8) }
}

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    match sel & 3 {
        0 => {
            if let Ok(obs) = postcard::from_bytes::<Observation>(rest) {
                let _ = obs.camera_plane();
            }
        }
        1 => {
            if let Ok(status) = postcard::from_bytes::<Status>(rest) {
                let _ = status.render_human();
                let _ = status.render_line();
                let _ = status.to_json();
            }
        }
        2 => {
            let mut f = Fields(rest);
            let h = CameraFrameHeader {
                capture_time_ns: f.u64(),
                sequence: f.u64(),
                native_len: f.u64(),
                width: f.u32(),
                height: f.u32(),
                grey_stride: f.u32(),
                native_format: f.u32(),
                native_stride: f.u32(),
                reserved: f.u32(),
            };
            let body = f.0;
            with_slice(sel, body, h.payload_len().ok(), |s| {
                if let Ok((grey, native)) = h.split(s) {
                    assert_eq!(grey.len() + native.len(), s.len());
                    assert_eq!(Ok(grey.len()), h.grey_len().map_err(|_| ()));
                }
            });
        }
        _ => {
            let mut f = Fields(rest);
            let h = LidarScanHeader {
                host_receive_time_ns: f.u64(),
                sensor_serial: f.u64(),
                init_id: f.u32(),
                frame_id: f.u32(),
                height: f.u32(),
                width: f.u32(),
                valid_columns: f.u32(),
                reserved: f.u32(),
            };
            let body = f.0;
            with_slice(sel, body, h.payload_len().ok(), |s| {
                if let Ok(v) = h.view(s) {
                    let pixels = h.height as usize * h.width as usize;
                    assert_eq!(v.column_timestamps_ns.len(), h.width as usize);
                    assert_eq!(v.range_mm.len(), pixels);
                    assert_eq!(v.xyz_m.len(), pixels);
                    assert_eq!(v.column_status.len(), h.width as usize);
                }
            });
        }
    }
});
