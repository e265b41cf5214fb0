//! The payloads of the services: `#[repr(C)]` user headers with versioned type names, and the
//! layout of the byte slice that follows each header.
//!
//! Every image and scan travels as one byte slice sized exactly for that sample, preceded by a
//! fixed-size user header that says how to read the slice. The header's iceoryx2 type name carries
//! a version (`planecal.CameraFrame.v1`): a process built with a different layout cannot open the
//! service, it fails with [`IpcError::ServiceOpen`](super::IpcError::ServiceOpen) instead of
//! misreading memory. Bump the version whenever a field or the slice layout changes.
//!
//! The slice comes from another process and is untrusted: every view checks the lengths against
//! the header before it hands out sub-slices.

use super::IpcError;
use iceoryx2::prelude::ZeroCopySend;

/// Alignment of every payload slice in bytes. The lidar slice is read in place as `u64`, `u32` and
/// `f32` arrays, so its start must be aligned at least to 8; 64 (a cache line) also suits SIMD
/// readers of the images.
pub const PAYLOAD_ALIGNMENT_BYTES: usize = 64;

/// A user header that describes the byte slice following it.
pub trait SliceHeader: ZeroCopySend + Default + Copy + core::fmt::Debug + 'static {
    /// The iceoryx2 service (and event) name, without instance prefix (the prefix lives in the
    /// config, not in the name).
    const SERVICE: &'static str;
    /// Exact length in bytes of the slice this header describes, or an error naming the field that
    /// makes it impossible (overflow).
    fn payload_len(&self) -> Result<usize, IpcError>;
}

fn mul(service: &'static str, field: &'static str, a: usize, b: usize) -> Result<usize, IpcError> {
    a.checked_mul(b).ok_or_else(|| IpcError::Malformed {
        service,
        detail: format!("{field} overflows usize ({a} × {b})"),
    })
}

fn add(service: &'static str, field: &'static str, a: usize, b: usize) -> Result<usize, IpcError> {
    a.checked_add(b).ok_or_else(|| IpcError::Malformed {
        service,
        detail: format!("{field} overflows usize ({a} + {b})"),
    })
}

fn to_usize(v: impl TryInto<usize>) -> usize {
    // u32/u64 → usize is lossless on the 64-bit targets planecal supports; saturate otherwise so a
    // later length check fails cleanly.
    v.try_into().unwrap_or(usize::MAX)
}

/// Header of one camera frame (`CameraFrame` service, camera → detector).
///
/// The slice is `[grey plane: grey_stride × height bytes][native plane: native_len bytes]`. The grey
/// plane is 8-bit, row-major, `width` pixels used per row of `grey_stride` bytes. The native plane is
/// optional (`native_len = 0`): the frame in the camera's own format (e.g. YUYV, RGB24), for colour
/// overlays; `native_format` is its V4L2 FourCC.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("planecal.CameraFrame.v2")]
pub struct CameraFrameHeader {
    /// Capture time, ns since the unix epoch on the host clock.
    pub capture_time_ns: u64,
    /// Frame counter of the driver; gaps mean dropped frames.
    pub sequence: u64,
    /// Length of the native plane in bytes (0 when there is none).
    pub native_len: u64,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Bytes per row of the grey plane (≥ width).
    pub grey_stride: u32,
    /// V4L2 FourCC of the native plane (little-endian, as V4L2 defines it), 0 when there is none.
    pub native_format: u32,
    /// Bytes per row of the native plane (0 when there is none or the format is compressed).
    pub native_stride: u32,
    /// Stream flags ([`FLAG_END_OF_STREAM`]); 0 for an ordinary frame. (v1 had `reserved` here.)
    pub flags: u32,
}

/// Header flag: the last message of a replayed stream. It carries no data (its slice is a
/// placeholder of a few bytes, ignored); the receiver flushes what it holds and finishes.
pub const FLAG_END_OF_STREAM: u32 = 1;

impl CameraFrameHeader {
    /// Length of the grey plane in bytes.
    pub fn grey_len(&self) -> Result<usize, IpcError> {
        mul(
            Self::SERVICE,
            "grey_stride × height",
            to_usize(self.grey_stride),
            to_usize(self.height),
        )
    }

    fn check(&self) -> Result<(), IpcError> {
        if self.grey_stride < self.width {
            return Err(IpcError::Malformed {
                service: Self::SERVICE,
                detail: format!(
                    "grey_stride {} is smaller than width {}",
                    self.grey_stride, self.width
                ),
            });
        }
        Ok(())
    }

    /// Splits a frame slice into (grey plane, native plane), checking it has exactly the length the
    /// header describes.
    pub fn split<'a>(&self, bytes: &'a [u8]) -> Result<(&'a [u8], &'a [u8]), IpcError> {
        self.check()?;
        check_len(Self::SERVICE, self.payload_len()?, bytes.len())?;
        bytes
            .split_at_checked(self.grey_len()?)
            .ok_or_else(|| short(Self::SERVICE, self.grey_len().unwrap_or(0), bytes.len()))
    }

    /// Mutable form of [`CameraFrameHeader::split`], for a driver writing into a loaned slice.
    pub fn split_mut<'a>(
        &self,
        bytes: &'a mut [u8],
    ) -> Result<(&'a mut [u8], &'a mut [u8]), IpcError> {
        self.check()?;
        check_len(Self::SERVICE, self.payload_len()?, bytes.len())?;
        let grey = self.grey_len()?;
        let len = bytes.len();
        bytes
            .split_at_mut_checked(grey)
            .ok_or_else(|| short(Self::SERVICE, grey, len))
    }
}

impl SliceHeader for CameraFrameHeader {
    const SERVICE: &'static str = "planecal/CameraFrame";
    fn payload_len(&self) -> Result<usize, IpcError> {
        add(
            Self::SERVICE,
            "grey plane + native_len",
            self.grey_len()?,
            to_usize(self.native_len),
        )
    }
}

/// Header of one LiDAR scan (`LidarScan` service, lidar → detector).
///
/// The slice holds the scan as the packets delivered it (staggered: row = beam, column =
/// measurement id, row-major), so the detector runs exactly the computation `calibrate` runs on the
/// decoded capture, and the packets' host arrival times for the LiDAR-to-host clock estimate. In
/// this order, so each array starts aligned for its element type:
///
/// | array | element | count |
/// | --- | --- | --- |
/// | column timestamps, sensor clock (0 = column missing) | `u64` ns | width |
/// | packet host receive times (0 = packet missing) | `u64` ns since the unix epoch | packets |
/// | range, first return | `u32` mm (0 = no return) | height × width |
/// | column status | `u32` (Ouster status word; bit 0 = valid) | width |
/// | reflectivity, first return | `u8` | height × width |
///
/// v1 carried a destaggered range image and xyz instead; the detector's extractor needs the
/// staggered planes and the packet times, and computes xyz itself from its beam table.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("planecal.LidarScan.v2")]
pub struct LidarScanHeader {
    /// Host time at which the scan's first packet was received, ns since the unix epoch (pcap record
    /// time in replay).
    pub host_receive_time_ns: u64,
    /// Sensor serial number.
    pub sensor_serial: u64,
    /// Sensor init id (changes when the sensor restarts or is reconfigured).
    pub init_id: u32,
    /// Sensor frame id of this scan.
    pub frame_id: u32,
    /// Number of beams (rows).
    pub height: u32,
    /// Number of columns per scan.
    pub width: u32,
    /// Number of columns that arrived (≤ width); the scan is complete when it equals width.
    pub valid_columns: u32,
    /// Number of packet slots (width / columns per packet).
    pub packets: u32,
    /// Stream flags ([`FLAG_END_OF_STREAM`]); 0 for an ordinary scan.
    pub flags: u32,
    /// Keeps the struct free of implicit padding; always 0.
    pub reserved: u32,
}

/// Read-only view of a LiDAR scan slice.
#[derive(Debug, Clone, Copy)]
pub struct LidarScanView<'a> {
    /// Per-column timestamps, sensor clock, ns.
    pub column_timestamps_ns: &'a [u64],
    /// Per-packet-slot host receive time, ns since the unix epoch (0 = no packet).
    pub packet_host_time_ns: &'a [u64],
    /// Range per pixel, mm, staggered, row-major.
    pub range_mm: &'a [u32],
    /// Per-column status word.
    pub column_status: &'a [u32],
    /// Reflectivity per pixel, staggered, row-major.
    pub reflectivity: &'a [u8],
}

/// Mutable view of a LiDAR scan slice, for a driver writing into a loaned slice.
#[derive(Debug)]
pub struct LidarScanViewMut<'a> {
    /// Per-column timestamps, sensor clock, ns.
    pub column_timestamps_ns: &'a mut [u64],
    /// Per-packet-slot host receive time, ns since the unix epoch (0 = no packet).
    pub packet_host_time_ns: &'a mut [u64],
    /// Range per pixel, mm, staggered, row-major.
    pub range_mm: &'a mut [u32],
    /// Per-column status word.
    pub column_status: &'a mut [u32],
    /// Reflectivity per pixel, staggered, row-major.
    pub reflectivity: &'a mut [u8],
}

impl LidarScanHeader {
    /// Byte lengths of the five arrays, in slice order.
    fn section_lens(&self) -> Result<[usize; 5], IpcError> {
        let s = Self::SERVICE;
        let w = to_usize(self.width);
        let pixels = mul(s, "height × width", to_usize(self.height), w)?;
        Ok([
            mul(s, "column timestamps", w, 8)?,
            mul(s, "packet times", to_usize(self.packets), 8)?,
            mul(s, "range image", pixels, 4)?,
            mul(s, "column status", w, 4)?,
            pixels,
        ])
    }

    fn cast_err(what: &'static str, e: bytemuck::PodCastError) -> IpcError {
        IpcError::Malformed {
            service: Self::SERVICE,
            detail: format!("{what} array cannot be read in place: {e:?}"),
        }
    }

    /// Views a scan slice as its typed arrays, checking its length and alignment.
    pub fn view<'a>(&self, bytes: &'a [u8]) -> Result<LidarScanView<'a>, IpcError> {
        let [a, b, c, d, _] = self.section_lens()?;
        check_len(Self::SERVICE, self.payload_len()?, bytes.len())?;
        let n = bytes.len();
        let s = Self::SERVICE;
        let (ts, rest) = bytes.split_at_checked(a).ok_or_else(|| short(s, a, n))?;
        let (pk, rest) = rest.split_at_checked(b).ok_or_else(|| short(s, a + b, n))?;
        let (range, rest) = rest
            .split_at_checked(c)
            .ok_or_else(|| short(s, a + b + c, n))?;
        let (status, refl) = rest
            .split_at_checked(d)
            .ok_or_else(|| short(s, a + b + c + d, n))?;
        Ok(LidarScanView {
            column_timestamps_ns: bytemuck::try_cast_slice(ts)
                .map_err(|e| Self::cast_err("column timestamp", e))?,
            packet_host_time_ns: bytemuck::try_cast_slice(pk)
                .map_err(|e| Self::cast_err("packet time", e))?,
            range_mm: bytemuck::try_cast_slice(range).map_err(|e| Self::cast_err("range", e))?,
            column_status: bytemuck::try_cast_slice(status)
                .map_err(|e| Self::cast_err("column status", e))?,
            reflectivity: refl,
        })
    }

    /// Mutable form of [`LidarScanHeader::view`].
    pub fn view_mut<'a>(&self, bytes: &'a mut [u8]) -> Result<LidarScanViewMut<'a>, IpcError> {
        let [a, b, c, d, _] = self.section_lens()?;
        check_len(Self::SERVICE, self.payload_len()?, bytes.len())?;
        let n = bytes.len();
        let s = Self::SERVICE;
        let (ts, rest) = bytes
            .split_at_mut_checked(a)
            .ok_or_else(|| short(s, a, n))?;
        let (pk, rest) = rest
            .split_at_mut_checked(b)
            .ok_or_else(|| short(s, a + b, n))?;
        let (range, rest) = rest
            .split_at_mut_checked(c)
            .ok_or_else(|| short(s, a + b + c, n))?;
        let (status, refl) = rest
            .split_at_mut_checked(d)
            .ok_or_else(|| short(s, a + b + c + d, n))?;
        Ok(LidarScanViewMut {
            column_timestamps_ns: bytemuck::try_cast_slice_mut(ts)
                .map_err(|e| Self::cast_err("column timestamp", e))?,
            packet_host_time_ns: bytemuck::try_cast_slice_mut(pk)
                .map_err(|e| Self::cast_err("packet time", e))?,
            range_mm: bytemuck::try_cast_slice_mut(range)
                .map_err(|e| Self::cast_err("range", e))?,
            column_status: bytemuck::try_cast_slice_mut(status)
                .map_err(|e| Self::cast_err("column status", e))?,
            reflectivity: refl,
        })
    }
}

impl SliceHeader for LidarScanHeader {
    const SERVICE: &'static str = "planecal/LidarScan";
    fn payload_len(&self) -> Result<usize, IpcError> {
        let s = Self::SERVICE;
        self.section_lens()?
            .into_iter()
            .try_fold(0usize, |acc, l| add(s, "scan slice", acc, l))
    }
}

/// Header of a serialised message (`Observation`, `Status`): the slice is the message encoded with
/// [postcard](https://docs.rs/postcard) (compact, stable wire format, serde).
pub trait MessageHeader: ZeroCopySend + Default + Copy + core::fmt::Debug + 'static {
    /// The iceoryx2 service (and event) name.
    const SERVICE: &'static str;
    /// Builds a header.
    fn new(codec: u32, schema_version: u32, sequence: u64, publish_time_ns: u64) -> Self;
    /// Codec id ([`CODEC_POSTCARD`]).
    fn codec(&self) -> u32;
    /// Version of the serialised Rust type ([`WireMessage::SCHEMA_VERSION`]).
    fn schema_version(&self) -> u32;
    /// Publisher's message counter.
    fn sequence(&self) -> u64;
    /// Host time of publishing, ns since the unix epoch.
    fn publish_time_ns(&self) -> u64;
}

/// Codec id of postcard 1.x in [`MessageHeader::codec`].
pub const CODEC_POSTCARD: u32 = 1;

/// A serde type sent over a message service. The schema version lets a receiver reject messages of
/// an incompatible build with a clear error instead of a garbled decode; bump it whenever the
/// serialised shape of the type changes.
pub trait WireMessage: serde::Serialize + serde::de::DeserializeOwned {
    /// Version of the serialised form.
    const SCHEMA_VERSION: u32;
}

macro_rules! message_header {
    ($(#[$doc:meta])* $name:ident, $type_name:literal, $service:literal) => {
        $(#[$doc])*
        #[repr(C)]
        #[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
        #[type_name($type_name)]
        pub struct $name {
            /// Codec of the slice ([`CODEC_POSTCARD`]).
            pub codec: u32,
            /// [`WireMessage::SCHEMA_VERSION`] of the encoded type.
            pub schema_version: u32,
            /// Publisher's message counter.
            pub sequence: u64,
            /// Host time of publishing, ns since the unix epoch.
            pub publish_time_ns: u64,
        }

        impl MessageHeader for $name {
            const SERVICE: &'static str = $service;
            fn new(codec: u32, schema_version: u32, sequence: u64, publish_time_ns: u64) -> Self {
                Self { codec, schema_version, sequence, publish_time_ns }
            }
            fn codec(&self) -> u32 {
                self.codec
            }
            fn schema_version(&self) -> u32 {
                self.schema_version
            }
            fn sequence(&self) -> u64 {
                self.sequence
            }
            fn publish_time_ns(&self) -> u64 {
                self.publish_time_ns
            }
        }
    };
}

message_header!(
    /// Header of an `Observation` (detector → solver).
    ObservationHeader,
    "planecal.Observation.v3",
    "planecal/Observation"
);
message_header!(
    /// Header of a `Status` (solver → anyone; late joiners get the latest).
    StatusHeader,
    "planecal.Status.v1",
    "planecal/Status"
);

fn check_len(service: &'static str, expected: usize, got: usize) -> Result<(), IpcError> {
    if expected != got {
        return Err(IpcError::Malformed {
            service,
            detail: format!("slice is {got} bytes, header describes {expected}"),
        });
    }
    Ok(())
}

fn short(service: &'static str, need: usize, got: usize) -> IpcError {
    IpcError::Malformed {
        service,
        detail: format!("slice is {got} bytes, needs at least {need}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headers_have_no_implicit_padding() {
        // repr(C) with the declared fields only: any padding would be uninitialised bytes in
        // shared memory and a layout that differs between compilers.
        assert_eq!(core::mem::size_of::<CameraFrameHeader>(), 3 * 8 + 6 * 4);
        assert_eq!(core::mem::size_of::<LidarScanHeader>(), 2 * 8 + 8 * 4);
        assert_eq!(core::mem::size_of::<ObservationHeader>(), 2 * 4 + 2 * 8);
    }

    #[test]
    fn type_names_are_versioned() {
        // SAFETY: type_name is unsafe only because implementors promise layout equality.
        unsafe {
            assert_eq!(
                <CameraFrameHeader as ZeroCopySend>::type_name(),
                "planecal.CameraFrame.v2"
            );
            assert_eq!(
                <LidarScanHeader as ZeroCopySend>::type_name(),
                "planecal.LidarScan.v2"
            );
            assert_eq!(
                <ObservationHeader as ZeroCopySend>::type_name(),
                "planecal.Observation.v3"
            );
            assert_eq!(
                <StatusHeader as ZeroCopySend>::type_name(),
                "planecal.Status.v1"
            );
        }
    }

    #[test]
    fn camera_split_checks_lengths() {
        let h = CameraFrameHeader {
            width: 4,
            height: 3,
            grey_stride: 5,
            native_len: 7,
            ..Default::default()
        };
        assert_eq!(h.payload_len().unwrap(), 22);
        let buf: Vec<u8> = (0..22).collect();
        let (g, n) = h.split(&buf).unwrap();
        assert_eq!(g, &buf[..15]);
        assert_eq!(n, &buf[15..]);
        assert!(matches!(
            h.split(&buf[..21]),
            Err(IpcError::Malformed { .. })
        ));
        let bad = CameraFrameHeader {
            grey_stride: 3,
            ..h
        };
        assert!(matches!(bad.split(&buf), Err(IpcError::Malformed { .. })));
        let huge = CameraFrameHeader {
            width: u32::MAX,
            grey_stride: u32::MAX,
            height: u32::MAX,
            native_len: u64::MAX,
            ..h
        };
        assert!(huge.payload_len().is_err());
    }

    #[test]
    fn lidar_view_round_trip() {
        let h = LidarScanHeader {
            height: 3,
            width: 5,
            packets: 2,
            ..Default::default()
        };
        let len = h.payload_len().unwrap();
        assert_eq!(len, 5 * 8 + 2 * 8 + 15 * 4 + 5 * 4 + 15);
        // u64-backed storage: aligned like the shared-memory payload.
        let mut store = vec![0u64; len.div_ceil(8)];
        let bytes = &mut bytemuck::cast_slice_mut::<u64, u8>(&mut store)[..len];
        {
            let v = h.view_mut(bytes).unwrap();
            for (i, t) in v.column_timestamps_ns.iter_mut().enumerate() {
                *t = 1_000 + i as u64;
            }
            for (i, t) in v.packet_host_time_ns.iter_mut().enumerate() {
                *t = 9_000 + i as u64;
            }
            for (i, r) in v.range_mm.iter_mut().enumerate() {
                *r = 10 * i as u32;
            }
            for (i, s) in v.column_status.iter_mut().enumerate() {
                *s = i as u32 % 2;
            }
            for (i, f) in v.reflectivity.iter_mut().enumerate() {
                *f = 100 + i as u8;
            }
        }
        let v = h.view(bytes).unwrap();
        assert_eq!(v.column_timestamps_ns, &[1000, 1001, 1002, 1003, 1004]);
        assert_eq!(v.packet_host_time_ns, &[9000, 9001]);
        assert_eq!(v.range_mm[14], 140);
        assert_eq!(v.column_status, &[0, 1, 0, 1, 0]);
        assert_eq!(v.reflectivity[14], 114);
        assert!(h.view(&bytes[..len - 1]).is_err());
        // Misaligned start is reported, not read.
        let mut store2 = vec![0u64; len.div_ceil(8) + 1];
        let b2 = &bytemuck::cast_slice_mut::<u64, u8>(&mut store2)[1..=len];
        assert!(matches!(h.view(b2), Err(IpcError::Malformed { .. })));
    }
}
