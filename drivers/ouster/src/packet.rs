//! Lidar packet layout for every supported UDP profile, zero-copy parsing with checked slices, and
//! an encoder (scan columns → packet payloads).
//!
//! Layout (as the vendor SDK's `packet_format` defines it):
//! ```text
//! packet  = [packet header (32 B; LEGACY: none)] columns_per_packet × column [packet footer (32 B; LEGACY: none)]
//! column  = column header (12 B; LEGACY 16 B) pixels_per_column × pixel [column footer (LEGACY: 4 B status)]
//! column header: timestamp u64 @0, measurement_id u16 @8, status u16 @10 (LEGACY: frame_id u16 @10,
//!                encoder u32 @12, status u32 in the column footer)
//! STANDARD header: packet_type u16 @0, frame_id u16 @2, init_id u24 @4, serial u40 @7,
//!                  alert_flags u8 @12, countdown_thermal @16, countdown_shot_limiting @17,
//!                  thermal_shutdown low nibble @18, shot_limiting low nibble @19
//! FUSA header:     packet_type u8 @0, init_id u24 @1, frame_id u32 @4, alert_flags u8 @8,
//!                  serial u40 @11, then as STANDARD from byte 16
//! footer: CRC-64/XZ of every byte before the last 8, little-endian, in the last 8 bytes
//! ```
//! Pixel fields (bit offsets within the pixel, little-endian; `<<n` = value is scaled up by 2^n):
//! - LEGACY (12 B): range 0..20, flags 28..32, reflectivity 32..40, signal 48..64, near_ir 64..80
//! - RNG19_RFL8_SIG16_NIR16 (12 B): range 0..19, flags 19..24, reflectivity 32..40, signal 48..64,
//!   near_ir 64..80
//! - RNG19_RFL8_SIG16_NIR16_DUAL (16 B): range 0..19, flags 19..24, reflectivity 24..32,
//!   range2 32..51, flags2 51..56, reflectivity2 56..64, signal 64..80, signal2 80..96,
//!   near_ir 96..112
//! - RNG15_RFL8_NIR8 (4 B): range 0..15 <<3, flags 15, reflectivity 16..24, near_ir 24..32 <<4
//! - RNG15_RFL8_NIR8_DUAL and FUSA_RNG15_RFL8_NIR8_DUAL (8 B): range 0..15 <<3, flags 15,
//!   reflectivity 16..24, near_ir 24..32 <<4, range2 32..47 <<3, flags2 47, reflectivity2 48..56
//!
//! Packet size is never taken as proof of a profile (an 8448-byte packet is both 32-beam dual and
//! 128-beam low-data-rate): the profile comes from the metadata and the size is checked against it.

use crate::meta::{FirmwareVersion, HeaderType, SensorInfo, UdpProfile};

/// Size of an IMU packet of the LEGACY IMU profile.
pub const IMU_PACKET_BYTES: usize = 48;
/// Firmware from which the packet footer holds a CRC-64/XZ (earlier firmware writes zeros or
/// placeholder bytes there).
pub const FIRST_FIRMWARE_WITH_CRC: FirmwareVersion = FirmwareVersion {
    major: 2,
    minor: 5,
    patch: 0,
};
/// Column status bit that marks a column as valid.
pub const COLUMN_VALID_BIT: u32 = 0x1;

const CRC64_XZ: crc::Crc<u64, crc::Table<16>> =
    crc::Crc::<u64, crc::Table<16>>::new(&crc::CRC_64_XZ);

/// CRC-64/XZ of `bytes`, as Ouster firmware ≥ 2.5 writes it in the packet footer.
pub fn crc64_xz(bytes: &[u8]) -> u64 {
    CRC64_XZ.checksum(bytes)
}

/// Errors from building a packet format or parsing a packet.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PacketError {
    /// The metadata's profile is not one this crate decodes.
    #[error("lidar UDP profile {0} is not supported")]
    UnknownProfile(String),
    /// The metadata describes a packet that cannot exist (e.g. larger than a UDP datagram).
    #[error("metadata gives an impossible packet layout: {0}")]
    BadLayout(String),
    /// The datagram's size is not the one the metadata's profile implies.
    #[error("packet is {len} bytes, expected {expected} for this profile")]
    PacketTruncated {
        /// Datagram size.
        len: usize,
        /// Size the metadata implies.
        expected: usize,
    },
    /// The header's serial or init_id is not the metadata's.
    #[error(
        "packet from sensor {serial} init_id {init_id}, metadata says {expected_serial} / {expected_init_id}"
    )]
    IdMismatch {
        /// Serial in the packet.
        serial: u64,
        /// Init id in the packet.
        init_id: u32,
        /// Serial in the metadata.
        expected_serial: u64,
        /// Init id in the metadata.
        expected_init_id: u32,
    },
    /// The footer CRC does not match the packet.
    #[error("packet CRC {found:#018x} does not match computed {computed:#018x}")]
    BadCrc {
        /// CRC in the footer.
        found: u64,
        /// CRC of the bytes.
        computed: u64,
    },
    /// A column's measurement id is beyond the frame width.
    #[error("measurement id {m_id} outside 0..{width}")]
    BadMeasurementId {
        /// Id in the packet.
        m_id: u16,
        /// Columns per frame.
        width: u32,
    },
}

/// Whether the packet footer's CRC is checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CrcPolicy {
    /// Firmware ≥ 2.5 with a STANDARD header: the footer holds a CRC; check it (a footer that is all
    /// zeros is tolerated and counted, as firmware does not always fill it).
    Verify,
    /// LEGACY (no footer), FUSA header (no CRC in the SDK's definition), firmware < 2.5 (placeholder
    /// footer) or unknown firmware: not checked.
    Skip,
}

/// Which pixel layout a profile uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelLayout {
    /// LEGACY, 12 bytes.
    Legacy,
    /// RNG19_RFL8_SIG16_NIR16, 12 bytes.
    Single,
    /// RNG19_RFL8_SIG16_NIR16_DUAL, 16 bytes.
    Dual,
    /// RNG15_RFL8_NIR8, 4 bytes.
    LowRate,
    /// RNG15_RFL8_NIR8_DUAL / FUSA_RNG15_RFL8_NIR8_DUAL, 8 bytes.
    LowRateDual,
}

impl PixelLayout {
    /// Bytes per pixel.
    pub const fn bytes(self) -> usize {
        match self {
            Self::Legacy | Self::Single => 12,
            Self::Dual => 16,
            Self::LowRate => 4,
            Self::LowRateDual => 8,
        }
    }
    /// Whether the profile has a second return.
    pub const fn has_second_return(self) -> bool {
        matches!(self, Self::Dual | Self::LowRateDual)
    }
    /// Whether the profile has a SIGNAL channel.
    pub const fn has_signal(self) -> bool {
        matches!(self, Self::Legacy | Self::Single | Self::Dual)
    }
}

/// One decoded pixel; channels a profile lacks are zero.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Pixel {
    /// Range, mm.
    pub range_mm: u32,
    /// Reflectivity.
    pub reflectivity: u8,
    /// Signal photons.
    pub signal: u16,
    /// Near-infrared photons.
    pub near_ir: u16,
    /// Flags.
    pub flags: u8,
    /// Second-return range, mm.
    pub range2_mm: u32,
    /// Second-return reflectivity.
    pub reflectivity2: u8,
    /// Second-return signal.
    pub signal2: u16,
    /// Second-return flags.
    pub flags2: u8,
}

#[inline(always)]
fn le_u16(b: &[u8], at: usize) -> u16 {
    match b.get(at..at + 2) {
        Some(&[a, c]) => u16::from_le_bytes([a, c]),
        _ => 0,
    }
}
#[inline(always)]
fn le_u32(b: &[u8], at: usize) -> u32 {
    match b.get(at..at + 4) {
        Some(&[a, c, d, e]) => u32::from_le_bytes([a, c, d, e]),
        _ => 0,
    }
}
#[inline(always)]
fn le_u64(b: &[u8], at: usize) -> u64 {
    match b.get(at..at + 8).and_then(|s| <[u8; 8]>::try_from(s).ok()) {
        Some(a) => u64::from_le_bytes(a),
        None => 0,
    }
}
#[inline(always)]
fn byte(b: &[u8], at: usize) -> u8 {
    b.get(at).copied().unwrap_or(0)
}

impl PixelLayout {
    /// Decodes one pixel from its bytes (`px.len() >= self.bytes()`; shorter input gives zeros).
    /// Each layout takes a fixed-size array view once, so the field reads need no bounds checks.
    #[inline(always)]
    pub fn decode(self, px: &[u8]) -> Pixel {
        #[inline(always)]
        fn w32(a: &[u8], at: usize) -> u32 {
            le_u32(a, at)
        }
        match self {
            Self::Legacy => {
                let Some(a) = px.first_chunk::<12>() else {
                    return Pixel::default();
                };
                let w0 = u32::from_le_bytes([a[0], a[1], a[2], a[3]]);
                Pixel {
                    range_mm: w0 & 0x000f_ffff,
                    flags: (w0 >> 28) as u8,
                    reflectivity: a[4],
                    signal: u16::from_le_bytes([a[6], a[7]]),
                    near_ir: u16::from_le_bytes([a[8], a[9]]),
                    ..Pixel::default()
                }
            }
            Self::Single => {
                let Some(a) = px.first_chunk::<12>() else {
                    return Pixel::default();
                };
                let w0 = u32::from_le_bytes([a[0], a[1], a[2], a[3]]);
                Pixel {
                    range_mm: w0 & 0x0007_ffff,
                    flags: ((w0 >> 19) & 0x1f) as u8,
                    reflectivity: a[4],
                    signal: u16::from_le_bytes([a[6], a[7]]),
                    near_ir: u16::from_le_bytes([a[8], a[9]]),
                    ..Pixel::default()
                }
            }
            Self::Dual => {
                let Some(a) = px.first_chunk::<16>() else {
                    return Pixel::default();
                };
                let w0 = u32::from_le_bytes([a[0], a[1], a[2], a[3]]);
                let w1 = u32::from_le_bytes([a[4], a[5], a[6], a[7]]);
                Pixel {
                    range_mm: w0 & 0x0007_ffff,
                    flags: ((w0 >> 19) & 0x1f) as u8,
                    reflectivity: (w0 >> 24) as u8,
                    range2_mm: w1 & 0x0007_ffff,
                    flags2: ((w1 >> 19) & 0x1f) as u8,
                    reflectivity2: (w1 >> 24) as u8,
                    signal: u16::from_le_bytes([a[8], a[9]]),
                    signal2: u16::from_le_bytes([a[10], a[11]]),
                    near_ir: u16::from_le_bytes([a[12], a[13]]),
                }
            }
            Self::LowRate => {
                let Some(a) = px.first_chunk::<4>() else {
                    return Pixel::default();
                };
                let w0 = u32::from_le_bytes(*a);
                Pixel {
                    range_mm: (w0 & 0x7fff) << 3,
                    flags: ((w0 >> 15) & 1) as u8,
                    reflectivity: (w0 >> 16) as u8,
                    near_ir: ((w0 >> 24) as u16) << 4,
                    ..Pixel::default()
                }
            }
            Self::LowRateDual => {
                if px.len() < 8 {
                    return Pixel::default();
                }
                let w0 = w32(px, 0);
                let w1 = w32(px, 4);
                Pixel {
                    range_mm: (w0 & 0x7fff) << 3,
                    flags: ((w0 >> 15) & 1) as u8,
                    reflectivity: (w0 >> 16) as u8,
                    near_ir: ((w0 >> 24) as u16) << 4,
                    range2_mm: (w1 & 0x7fff) << 3,
                    flags2: ((w1 >> 15) & 1) as u8,
                    reflectivity2: (w1 >> 16) as u8,
                    ..Pixel::default()
                }
            }
        }
    }

    /// Encodes one pixel into `px` (`px.len() >= self.bytes()`); values are truncated to the
    /// field widths (ranges of low-rate profiles to multiples of 8 mm).
    pub fn encode(self, p: &Pixel, px: &mut [u8]) {
        let mut put = |at: usize, bytes: &[u8]| {
            if let Some(dst) = px.get_mut(at..at + bytes.len()) {
                dst.copy_from_slice(bytes);
            }
        };
        match self {
            Self::Legacy => {
                let w0 = (p.range_mm & 0x000f_ffff) | (u32::from(p.flags & 0xf) << 28);
                put(0, &w0.to_le_bytes());
                put(4, &[p.reflectivity, 0]);
                put(6, &p.signal.to_le_bytes());
                put(8, &p.near_ir.to_le_bytes());
                put(10, &[0, 0]);
            }
            Self::Single => {
                let w0 = (p.range_mm & 0x0007_ffff) | (u32::from(p.flags & 0x1f) << 19);
                put(0, &w0.to_le_bytes());
                put(4, &[p.reflectivity, 0]);
                put(6, &p.signal.to_le_bytes());
                put(8, &p.near_ir.to_le_bytes());
                put(10, &[0, 0]);
            }
            Self::Dual => {
                let w0 = (p.range_mm & 0x0007_ffff)
                    | (u32::from(p.flags & 0x1f) << 19)
                    | (u32::from(p.reflectivity) << 24);
                let w1 = (p.range2_mm & 0x0007_ffff)
                    | (u32::from(p.flags2 & 0x1f) << 19)
                    | (u32::from(p.reflectivity2) << 24);
                put(0, &w0.to_le_bytes());
                put(4, &w1.to_le_bytes());
                put(8, &p.signal.to_le_bytes());
                put(10, &p.signal2.to_le_bytes());
                put(12, &p.near_ir.to_le_bytes());
                put(14, &[0, 0]);
            }
            Self::LowRate => {
                let w0 = ((p.range_mm >> 3) & 0x7fff)
                    | (u32::from(p.flags & 1) << 15)
                    | (u32::from(p.reflectivity) << 16)
                    | (u32::from((p.near_ir >> 4) as u8) << 24);
                put(0, &w0.to_le_bytes());
            }
            Self::LowRateDual => {
                let w0 = ((p.range_mm >> 3) & 0x7fff)
                    | (u32::from(p.flags & 1) << 15)
                    | (u32::from(p.reflectivity) << 16)
                    | (u32::from((p.near_ir >> 4) as u8) << 24);
                let w1 = ((p.range2_mm >> 3) & 0x7fff)
                    | (u32::from(p.flags2 & 1) << 15)
                    | (u32::from(p.reflectivity2) << 16);
                put(0, &w0.to_le_bytes());
                put(4, &w1.to_le_bytes());
            }
        }
    }
}

/// The byte layout of one sensor's lidar packets, derived from its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct PacketFormat {
    /// Profile.
    pub profile: UdpProfile,
    /// Pixel layout of the profile.
    pub pixel: PixelLayout,
    /// Header layout.
    pub header: HeaderType,
    /// Beams.
    pub pixels_per_column: usize,
    /// Columns per packet.
    pub columns_per_packet: usize,
    /// Columns per frame.
    pub columns_per_frame: u32,
    /// Packet header bytes.
    pub packet_header_bytes: usize,
    /// Column header bytes.
    pub column_header_bytes: usize,
    /// Column footer bytes.
    pub column_footer_bytes: usize,
    /// Packet footer bytes.
    pub packet_footer_bytes: usize,
    /// Bytes per column.
    pub column_bytes: usize,
    /// Bytes per packet.
    pub packet_bytes: usize,
    /// Whether the footer CRC is checked.
    pub crc: CrcPolicy,
    /// Serial the packets must carry (non-LEGACY).
    pub serial: u64,
    /// Init id the packets must carry (non-LEGACY).
    pub init_id: u32,
}

impl PacketFormat {
    /// The format of `info`'s packets.
    pub fn new(info: &SensorInfo) -> Result<Self, PacketError> {
        let pixel = match &info.udp_profile {
            UdpProfile::Legacy => PixelLayout::Legacy,
            UdpProfile::Rng19Rfl8Sig16Nir16 => PixelLayout::Single,
            UdpProfile::Rng19Rfl8Sig16Nir16Dual => PixelLayout::Dual,
            UdpProfile::Rng15Rfl8Nir8 => PixelLayout::LowRate,
            UdpProfile::Rng15Rfl8Nir8Dual | UdpProfile::FusaRng15Rfl8Nir8Dual => {
                PixelLayout::LowRateDual
            }
            UdpProfile::Unsupported(s) => return Err(PacketError::UnknownProfile(s.clone())),
        };
        let legacy = pixel == PixelLayout::Legacy;
        let ppc = info.pixels_per_column as usize;
        let cpp = info.columns_per_packet as usize;
        if ppc == 0 || cpp == 0 {
            return Err(PacketError::BadLayout(
                "zero beams or columns per packet".into(),
            ));
        }
        let (ph, ch, cf, pf) = if legacy {
            (0, 16, 4, 0)
        } else {
            (32, 12, 0, 32)
        };
        let column_bytes = ch + ppc * pixel.bytes() + cf;
        let packet_bytes = ph + cpp * column_bytes + pf;
        if packet_bytes > 65_507 {
            return Err(PacketError::BadLayout(format!(
                "{packet_bytes}-byte packets do not fit a UDP datagram"
            )));
        }
        let header = if legacy {
            HeaderType::Standard
        } else {
            info.header_type
        };
        let crc = if !legacy
            && header == HeaderType::Standard
            && info
                .firmware_version
                .is_some_and(|v| v >= FIRST_FIRMWARE_WITH_CRC)
        {
            CrcPolicy::Verify
        } else {
            CrcPolicy::Skip
        };
        Ok(Self {
            profile: info.udp_profile.clone(),
            pixel,
            header,
            pixels_per_column: ppc,
            columns_per_packet: cpp,
            columns_per_frame: info.columns_per_frame,
            packet_header_bytes: ph,
            column_header_bytes: ch,
            column_footer_bytes: cf,
            packet_footer_bytes: pf,
            column_bytes,
            packet_bytes,
            crc,
            serial: info.serial,
            init_id: info.init_id,
        })
    }

    /// Whether this is the LEGACY profile (no packet header or footer).
    pub fn is_legacy(&self) -> bool {
        self.pixel == PixelLayout::Legacy
    }

    /// Parses `buf` as one of this sensor's lidar packets: size, serial/init_id and (per
    /// [`CrcPolicy`]) CRC are checked. No allocation, no panic on any input.
    pub fn parse<'a>(&'a self, buf: &'a [u8]) -> Result<LidarPacket<'a>, PacketError> {
        let p = self.parse_unchecked_ids(buf)?;
        if !self.is_legacy() {
            let (serial, init_id) = (p.serial(), p.init_id());
            // An identity the metadata does not know (0) is not checked.
            let serial_bad = self.serial != 0 && serial != self.serial;
            let init_bad = self.init_id != 0 && init_id != self.init_id;
            if serial_bad || init_bad {
                return Err(PacketError::IdMismatch {
                    serial,
                    init_id,
                    expected_serial: self.serial,
                    expected_init_id: self.init_id,
                });
            }
        }
        if self.crc == CrcPolicy::Verify {
            p.check_crc()?;
        }
        Ok(p)
    }

    /// As [`Self::parse`] but checks only the size (for tools that look at foreign packets).
    pub fn parse_unchecked_ids<'a>(
        &'a self,
        buf: &'a [u8],
    ) -> Result<LidarPacket<'a>, PacketError> {
        if buf.len() != self.packet_bytes {
            return Err(PacketError::PacketTruncated {
                len: buf.len(),
                expected: self.packet_bytes,
            });
        }
        Ok(LidarPacket { buf, fmt: self })
    }
}

/// A lidar packet whose size matches its format: accessors read checked slices.
#[derive(Debug, Clone, Copy)]
pub struct LidarPacket<'a> {
    buf: &'a [u8],
    fmt: &'a PacketFormat,
}

/// One column of a lidar packet.
#[derive(Debug, Clone, Copy)]
pub struct Column<'a> {
    buf: &'a [u8],
    fmt: &'a PacketFormat,
}

impl<'a> LidarPacket<'a> {
    /// The raw bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.buf
    }
    /// Packet type (1 = lidar); 0 for LEGACY, which has none.
    pub fn packet_type(&self) -> u16 {
        match (self.fmt.is_legacy(), self.fmt.header) {
            (true, _) => 0,
            (false, HeaderType::Standard) => le_u16(self.buf, 0),
            (false, HeaderType::Fusa) => u16::from(byte(self.buf, 0)),
        }
    }
    /// Frame id (16 bits; 32 bits with the FUSA header).
    pub fn frame_id(&self) -> u32 {
        match (self.fmt.is_legacy(), self.fmt.header) {
            (true, _) => u32::from(le_u16(self.buf, 10)),
            (false, HeaderType::Standard) => u32::from(le_u16(self.buf, 2)),
            (false, HeaderType::Fusa) => le_u32(self.buf, 4),
        }
    }
    /// Init id (0 for LEGACY).
    pub fn init_id(&self) -> u32 {
        match (self.fmt.is_legacy(), self.fmt.header) {
            (true, _) => 0,
            (false, HeaderType::Standard) => le_u32(self.buf, 4) & 0x00ff_ffff,
            (false, HeaderType::Fusa) => le_u32(self.buf, 1) & 0x00ff_ffff,
        }
    }
    /// Serial number (0 for LEGACY).
    pub fn serial(&self) -> u64 {
        match (self.fmt.is_legacy(), self.fmt.header) {
            (true, _) => 0,
            (false, HeaderType::Standard) => le_u64(self.buf, 7) & 0xff_ffff_ffff,
            (false, HeaderType::Fusa) => le_u64(self.buf, 11) & 0xff_ffff_ffff,
        }
    }
    fn header_byte(&self, at: usize) -> u8 {
        if self.fmt.is_legacy() {
            0
        } else {
            byte(self.buf, at)
        }
    }
    /// Alert flags.
    pub fn alert_flags(&self) -> u8 {
        match self.fmt.header {
            HeaderType::Standard => self.header_byte(12),
            HeaderType::Fusa => self.header_byte(8),
        }
    }
    /// Seconds until thermal shutdown (when imminent).
    pub fn countdown_thermal_shutdown(&self) -> u8 {
        self.header_byte(16)
    }
    /// Seconds until shot limiting (when imminent).
    pub fn countdown_shot_limiting(&self) -> u8 {
        self.header_byte(17)
    }
    /// Thermal shutdown status (0 = normal).
    pub fn thermal_shutdown(&self) -> u8 {
        self.header_byte(18) & 0x0f
    }
    /// Shot limiting status (0 = normal): low nibble of byte 19 (bits 152..156, as the current SDK
    /// reads it; an older SDK revision read bits 156..160).
    pub fn shot_limiting(&self) -> u8 {
        self.header_byte(19) & 0x0f
    }
    /// The CRC stored in the footer (`None` for LEGACY).
    pub fn footer_crc(&self) -> Option<u64> {
        (!self.fmt.is_legacy()).then(|| le_u64(self.buf, self.buf.len().saturating_sub(8)))
    }
    /// Checks the footer CRC; an all-zero footer CRC is accepted (firmware may leave it unset).
    pub fn check_crc(&self) -> Result<(), PacketError> {
        let Some(found) = self.footer_crc() else {
            return Ok(());
        };
        if found == 0 {
            return Ok(());
        }
        let body = self
            .buf
            .get(..self.buf.len().saturating_sub(8))
            .unwrap_or(&[]);
        let computed = crc64_xz(body);
        if computed == found {
            Ok(())
        } else {
            Err(PacketError::BadCrc { found, computed })
        }
    }
    /// Column `i` (`None` past `columns_per_packet`).
    #[inline]
    pub fn column(&self, i: usize) -> Option<Column<'a>> {
        if i >= self.fmt.columns_per_packet {
            return None;
        }
        let start = self.fmt.packet_header_bytes + i * self.fmt.column_bytes;
        self.buf
            .get(start..start + self.fmt.column_bytes)
            .map(|buf| Column { buf, fmt: self.fmt })
    }
    /// All columns.
    pub fn columns(&self) -> impl Iterator<Item = Column<'a>> + '_ {
        (0..self.fmt.columns_per_packet).filter_map(|i| self.column(i))
    }
}

impl<'a> Column<'a> {
    /// Column timestamp, ns (sensor clock).
    #[inline]
    pub fn timestamp_ns(&self) -> u64 {
        le_u64(self.buf, 0)
    }
    /// Measurement id (column index in the frame).
    #[inline]
    pub fn measurement_id(&self) -> u16 {
        le_u16(self.buf, 8)
    }
    /// Column status (bit 0 = valid). LEGACY: the 32-bit footer word (0xffffffff when valid).
    #[inline]
    pub fn status(&self) -> u32 {
        if self.fmt.is_legacy() {
            le_u32(self.buf, self.buf.len().saturating_sub(4))
        } else {
            u32::from(le_u16(self.buf, 10))
        }
    }
    /// Whether the column carries a measurement.
    #[inline]
    pub fn is_valid(&self) -> bool {
        self.status() & COLUMN_VALID_BIT != 0
    }
    /// Encoder count (LEGACY only, else 0).
    pub fn encoder_count(&self) -> u32 {
        if self.fmt.is_legacy() {
            le_u32(self.buf, 12)
        } else {
            0
        }
    }
    /// The pixel bytes of the column: `pixels_per_column × pixel bytes`.
    #[inline]
    pub fn pixel_bytes(&self) -> &'a [u8] {
        let start = self.fmt.column_header_bytes;
        let len = self.fmt.pixels_per_column * self.fmt.pixel.bytes();
        self.buf.get(start..start + len).unwrap_or(&[])
    }
    /// Pixel `row`, decoded.
    pub fn pixel(&self, row: usize) -> Option<Pixel> {
        let n = self.fmt.pixel.bytes();
        self.pixel_bytes()
            .get(row * n..row * n + n)
            .map(|px| self.fmt.pixel.decode(px))
    }
}

/// What one column of a packet to encode holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ColumnHeader {
    /// Timestamp, ns.
    pub timestamp_ns: u64,
    /// Measurement id.
    pub measurement_id: u16,
    /// Status (bit 0 = valid).
    pub status: u32,
}

/// Packet-level fields of a packet to encode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PacketHeader {
    /// Frame id.
    pub frame_id: u32,
    /// Alert flags.
    pub alert_flags: u8,
    /// Thermal shutdown status.
    pub thermal_shutdown: u8,
    /// Shot limiting status.
    pub shot_limiting: u8,
    /// Thermal shutdown countdown.
    pub countdown_thermal_shutdown: u8,
    /// Shot limiting countdown.
    pub countdown_shot_limiting: u8,
}

impl PacketFormat {
    /// Encodes one packet into `out` (resized to `packet_bytes`): `columns[i]` and
    /// `pixel(i, row)` give column `i`'s header and pixels. The footer gets a valid CRC-64/XZ for
    /// STANDARD headers (FUSA footers are left zero). Serial and init id come from the metadata.
    pub fn encode_packet(
        &self,
        header: &PacketHeader,
        columns: &[ColumnHeader],
        mut pixel: impl FnMut(usize, usize) -> Pixel,
        out: &mut Vec<u8>,
    ) -> Result<(), PacketError> {
        if columns.len() != self.columns_per_packet {
            return Err(PacketError::BadLayout(format!(
                "{} columns given, a packet has {}",
                columns.len(),
                self.columns_per_packet
            )));
        }
        out.clear();
        out.resize(self.packet_bytes, 0);
        let legacy = self.is_legacy();
        if !legacy {
            let mut put = |at: usize, bytes: &[u8]| {
                if let Some(dst) = out.get_mut(at..at + bytes.len()) {
                    dst.copy_from_slice(bytes);
                }
            };
            let sn = (self.serial & 0xff_ffff_ffff).to_le_bytes();
            let id = (self.init_id & 0x00ff_ffff).to_le_bytes();
            match self.header {
                HeaderType::Standard => {
                    put(0, &1u16.to_le_bytes());
                    put(2, &(header.frame_id as u16).to_le_bytes());
                    put(4, &id[..3]);
                    put(7, &sn[..5]);
                    put(12, &[header.alert_flags]);
                }
                HeaderType::Fusa => {
                    put(0, &[1]);
                    put(1, &id[..3]);
                    put(4, &header.frame_id.to_le_bytes());
                    put(8, &[header.alert_flags]);
                    put(11, &sn[..5]);
                }
            }
            put(16, &[header.countdown_thermal_shutdown]);
            put(17, &[header.countdown_shot_limiting]);
            put(18, &[header.thermal_shutdown & 0x0f]);
            put(19, &[header.shot_limiting & 0x0f]);
        }
        let n = self.pixel.bytes();
        for (i, ch) in columns.iter().enumerate() {
            let start = self.packet_header_bytes + i * self.column_bytes;
            let Some(col) = out.get_mut(start..start + self.column_bytes) else {
                continue;
            };
            let (head, rest) = col.split_at_mut(self.column_header_bytes.min(col.len()));
            if let Some(d) = head.get_mut(0..8) {
                d.copy_from_slice(&ch.timestamp_ns.to_le_bytes());
            }
            if let Some(d) = head.get_mut(8..10) {
                d.copy_from_slice(&ch.measurement_id.to_le_bytes());
            }
            if legacy {
                if let Some(d) = head.get_mut(10..12) {
                    d.copy_from_slice(&(header.frame_id as u16).to_le_bytes());
                }
                // Encoder count: 90112 ticks per turn on the legacy firmware.
                let ticks = u32::from(ch.measurement_id) * (90_112 / self.columns_per_frame.max(1));
                if let Some(d) = head.get_mut(12..16) {
                    d.copy_from_slice(&ticks.to_le_bytes());
                }
                let foot = rest.len().saturating_sub(4);
                if let Some(d) = rest.get_mut(foot..) {
                    d.copy_from_slice(&ch.status.to_le_bytes());
                }
            } else if let Some(d) = head.get_mut(10..12) {
                d.copy_from_slice(&(ch.status as u16).to_le_bytes());
            }
            for (row, px) in rest
                .chunks_exact_mut(n)
                .take(self.pixels_per_column)
                .enumerate()
            {
                self.pixel.encode(&pixel(i, row), px);
            }
        }
        if !legacy && self.header == HeaderType::Standard {
            let body_len = self.packet_bytes - 8;
            let crc = crc64_xz(out.get(..body_len).unwrap_or(&[]));
            if let Some(d) = out.get_mut(body_len..) {
                d.copy_from_slice(&crc.to_le_bytes());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc64_xz_check_value() {
        // The catalogue check value of CRC-64/XZ.
        assert_eq!(crc64_xz(b"123456789"), 0x995d_c9bb_df19_39fa);
    }

    #[test]
    fn pixel_layouts_round_trip_field_limits() {
        let layouts = [
            PixelLayout::Legacy,
            PixelLayout::Single,
            PixelLayout::Dual,
            PixelLayout::LowRate,
            PixelLayout::LowRateDual,
        ];
        for l in layouts {
            let p = Pixel {
                range_mm: 0x7fff << 3,
                reflectivity: 0xab,
                signal: if l.has_signal() { 0xbeef } else { 0 },
                near_ir: match l {
                    PixelLayout::LowRate | PixelLayout::LowRateDual => 0xab << 4,
                    _ => 0xcafe,
                },
                flags: match l {
                    PixelLayout::LowRate | PixelLayout::LowRateDual => 1,
                    PixelLayout::Legacy => 0xf,
                    _ => 0x1f,
                },
                range2_mm: if l.has_second_return() {
                    0x7fff << 3
                } else {
                    0
                },
                reflectivity2: if l.has_second_return() { 0x12 } else { 0 },
                signal2: if l == PixelLayout::Dual { 0x3344 } else { 0 },
                flags2: match l {
                    PixelLayout::Dual => 0x15,
                    PixelLayout::LowRateDual => 1,
                    _ => 0,
                },
            };
            let mut buf = vec![0u8; l.bytes()];
            l.encode(&p, &mut buf);
            assert_eq!(l.decode(&buf), p, "{l:?}");
        }
    }
}
