//! Sensor metadata: one typed [`SensorInfo`] from either JSON layout the sensor or the vendor SDK
//! writes.
//!
//! Two layouts exist (firmware 1.12 – 3.x):
//! - **flat** ("legacy"): every field at the top level (`beam_altitude_angles`, `prod_sn`,
//!   `data_format {…}`, `lidar_mode`, …);
//! - **nested** ("non-legacy"): `sensor_info`, `beam_intrinsics`, `imu_intrinsics`,
//!   `lidar_intrinsics`, `config_params`, `lidar_data_format`, `calibration_status`.
//!
//! The vendor SDK (`parse_and_validate_metadata`) converts flat to nested and then fills missing
//! fields with defaults. We do the same, with these documented fallbacks (each is what the SDK does):
//! - no `columns_per_frame`: taken from `lidar_mode` (e.g. `1024x10` → 1024);
//! - no `pixels_per_column`: the number of beam angles (the SDK takes the beam count of
//!   `prod_line` first, but 16-beam sensors on firmware 1.x send 64 rows and 64 angles), else the
//!   beam count of `prod_line` (`OS-1-128` → 128);
//! - no `pixel_shift_by_row`: the SDK's default for the mode (`[18, 12, 6, 0]` repeated for 1024
//!   columns, `[9, 6, 3, 0]` for 512, `[36, 24, 12, 0]` for 2048), cut or zero-padded to the beam
//!   count;
//! - no `columns_per_packet`: 16; no `column_window`: all columns; no `udp_profile_lidar`: LEGACY;
//! - no `lidar_to_sensor_transform` / `imu_to_sensor_transform`: the SDK's defaults;
//! - no `lidar_origin_to_beam_origin_mm`: by product line (OS-0 27.67, OS-1 15.806, OS-2 13.762,
//!   gen-1 12.163); no `beam_to_lidar_transform`: identity with that offset along x;
//! - no `prod_sn` (Ouster Studio's reduced configs): serial 0 = unknown;
//! - no `initialization_id`: 0 (firmware before 2.0 has none); an unknown (0) serial or init id is
//!   not checked against packets; no `calibration_status`: ignored
//!   (the SDK rejects a nested file without it, but nothing here needs it).
//!
//! Where the SDK only warns but the result would be wrong for calibration we refuse: all-zero beam
//! angles ([`MetaError::Invalid`]). A file that mixes the two layouts (some nested sections, some
//! flat fields) is refused, as the SDK does ([`MetaError::MixedLayout`]). Beam angle arrays whose
//! length disagrees with the beam count are refused (the SDK's "critical" issue).

use serde_json::Value;
use std::path::Path;

/// Errors from reading metadata. Each names the JSON field (as a dotted path) it is about.
#[derive(Debug, thiserror::Error)]
pub enum MetaError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The text is not JSON.
    #[error("not valid JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// A required field is absent.
    #[error("missing field `{field}`")]
    Missing {
        /// Dotted path of the field.
        field: String,
    },
    /// A field is present but its value cannot be used.
    #[error("invalid field `{field}`: expected {expected}, found {found}")]
    Invalid {
        /// Dotted path of the field.
        field: String,
        /// What was expected.
        expected: String,
        /// What the file has.
        found: String,
    },
    /// Some nested sections and some flat (legacy) top-level fields at once.
    #[error(
        "metadata mixes the nested layout (has {nested:?}) and the flat layout (has {flat:?}); \
         a nested file must contain all of sensor_info, beam_intrinsics, imu_intrinsics, \
         lidar_intrinsics, config_params"
    )]
    MixedLayout {
        /// Nested sections found.
        nested: Vec<String>,
        /// Flat fields found.
        flat: Vec<String>,
    },
}

/// Lidar UDP packet profile (`udp_profile_lidar`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum UdpProfile {
    /// Firmware < 2.0 layout: no packet header, 12-byte pixels, per-column status word.
    Legacy,
    /// Single return, 19-bit range, 12-byte pixels.
    Rng19Rfl8Sig16Nir16,
    /// Dual return, 19-bit ranges, 16-byte pixels.
    Rng19Rfl8Sig16Nir16Dual,
    /// Low data rate: 15-bit range in 8 mm units, 4-byte pixels.
    Rng15Rfl8Nir8,
    /// Low data rate dual return, 8-byte pixels.
    Rng15Rfl8Nir8Dual,
    /// Functional-safety dual return (FUSA header), 8-byte pixels.
    FusaRng15Rfl8Nir8Dual,
    /// A profile this crate does not decode (named as the metadata names it).
    Unsupported(String),
}

impl UdpProfile {
    /// Parses the metadata's profile string.
    pub fn from_name(name: &str) -> Self {
        match name {
            "LEGACY" => Self::Legacy,
            "RNG19_RFL8_SIG16_NIR16" => Self::Rng19Rfl8Sig16Nir16,
            "RNG19_RFL8_SIG16_NIR16_DUAL" => Self::Rng19Rfl8Sig16Nir16Dual,
            "RNG15_RFL8_NIR8" => Self::Rng15Rfl8Nir8,
            "RNG15_RFL8_NIR8_DUAL" => Self::Rng15Rfl8Nir8Dual,
            "FUSA_RNG15_RFL8_NIR8_DUAL" => Self::FusaRng15Rfl8Nir8Dual,
            other => Self::Unsupported(other.to_owned()),
        }
    }

    /// The name as the metadata writes it.
    pub fn name(&self) -> &str {
        match self {
            Self::Legacy => "LEGACY",
            Self::Rng19Rfl8Sig16Nir16 => "RNG19_RFL8_SIG16_NIR16",
            Self::Rng19Rfl8Sig16Nir16Dual => "RNG19_RFL8_SIG16_NIR16_DUAL",
            Self::Rng15Rfl8Nir8 => "RNG15_RFL8_NIR8",
            Self::Rng15Rfl8Nir8Dual => "RNG15_RFL8_NIR8_DUAL",
            Self::FusaRng15Rfl8Nir8Dual => "FUSA_RNG15_RFL8_NIR8_DUAL",
            Self::Unsupported(s) => s,
        }
    }
}

/// Lidar packet header layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HeaderType {
    /// The 32-byte eUDP header (16-bit frame id at byte 2, init_id at 4, serial at 7).
    Standard,
    /// The functional-safety header (init_id at byte 1, 32-bit frame id at 4, serial at 11).
    Fusa,
}

impl HeaderType {
    /// The name as the metadata writes it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Standard => "STANDARD",
            Self::Fusa => "FUSA",
        }
    }
}

/// Firmware version `major.minor.patch`, where the metadata gives one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FirmwareVersion {
    /// Major.
    pub major: u32,
    /// Minor.
    pub minor: u32,
    /// Patch.
    pub patch: u32,
}

/// A row-major 4×4 homogeneous transform, translation in millimetres (as Ouster metadata gives it).
pub type Mat4Mm = [[f64; 4]; 4];

/// Everything this crate needs to know about one sensor, from its metadata JSON.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorInfo {
    /// Serial number (`prod_sn`); 0 when the metadata has none.
    pub serial: u64,
    /// Firmware revision string (`build_rev`), e.g. `v2.3.0` or a git hash on dev builds.
    pub firmware: String,
    /// Parsed firmware version: from `build_rev`, else from `image_rev` (`…-v3.2.0-…`).
    pub firmware_version: Option<FirmwareVersion>,
    /// Product line, e.g. `OS-1-128`.
    pub prod_line: String,
    /// Initialization id, changes at every sensor (re)init; 0 where the firmware has none.
    pub init_id: u32,
    /// Lidar mode string, e.g. `1024x10`.
    pub lidar_mode: String,
    /// Columns of a full rotation.
    pub columns_per_frame: u32,
    /// Rotation rate, frames per second.
    pub frequency_hz: u32,
    /// Lidar UDP profile.
    pub udp_profile: UdpProfile,
    /// Lidar packet header layout.
    pub header_type: HeaderType,
    /// Columns per lidar packet.
    pub columns_per_packet: u32,
    /// Beams (rows).
    pub pixels_per_column: u32,
    /// Inclusive range of measurement ids the sensor sends; `start > end` wraps around 0.
    pub column_window: (u32, u32),
    /// Per-row column shift that destaggers the image.
    pub pixel_shift_by_row: Vec<i32>,
    /// Beam altitude angles, degrees, one per row.
    pub beam_altitude_angles_deg: Vec<f64>,
    /// Beam azimuth angles, degrees, one per row.
    pub beam_azimuth_angles_deg: Vec<f64>,
    /// Beam origin relative to the lidar frame (mm).
    pub beam_to_lidar_transform: Mat4Mm,
    /// Lidar frame to sensor frame (mm).
    pub lidar_to_sensor_transform: Mat4Mm,
    /// IMU frame to sensor frame (mm).
    pub imu_to_sensor_transform: Mat4Mm,
    /// Distance from the lidar origin to the beam origin (mm).
    pub lidar_origin_to_beam_origin_mm: f64,
    /// UDP port of lidar packets, if the metadata gives a non-zero one.
    pub udp_port_lidar: Option<u16>,
    /// UDP port of IMU packets, if given.
    pub udp_port_imu: Option<u16>,
    /// UDP port of zone-monitor packets, if given.
    pub udp_port_zm: Option<u16>,
}

/// The SDK's `default_lidar_to_sensor`.
pub const DEFAULT_LIDAR_TO_SENSOR: Mat4Mm = [
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 36.18],
    [0.0, 0.0, 0.0, 1.0],
];

/// The SDK's `default_imu_to_sensor`.
pub const DEFAULT_IMU_TO_SENSOR: Mat4Mm = [
    [1.0, 0.0, 0.0, 6.253],
    [0.0, 1.0, 0.0, -11.775],
    [0.0, 0.0, 1.0, 7.645],
    [0.0, 0.0, 0.0, 1.0],
];

/// Largest beam count and column count any Ouster mode has; bounds allocations from metadata.
const MAX_PIXELS_PER_COLUMN: u32 = 256;
const MAX_COLUMNS_PER_FRAME: u32 = 4096;
const MAX_COLUMNS_PER_PACKET: u32 = 64;

const NESTED_SECTIONS: [&str; 5] = [
    "sensor_info",
    "beam_intrinsics",
    "imu_intrinsics",
    "lidar_intrinsics",
    "config_params",
];
const FLAT_MARKERS: [&str; 6] = [
    "beam_altitude_angles",
    "beam_azimuth_angles",
    "prod_sn",
    "prod_line",
    "data_format",
    "lidar_mode",
];

/// Where each field lives in the two layouts.
struct Layout<'a> {
    root: &'a Value,
    nested: bool,
}

impl<'a> Layout<'a> {
    /// Looks `name` up in a nested `section`, or at the top level of a flat file (or in
    /// `flat_section` when given, e.g. `data_format`). Returns the value and its dotted path.
    fn get(
        &self,
        section: &str,
        flat_section: Option<&str>,
        name: &str,
    ) -> (Option<&'a Value>, String) {
        if self.nested {
            let v = self.root.get(section).and_then(|s| s.get(name));
            (v, format!("{section}.{name}"))
        } else if let Some(fs) = flat_section {
            let v = self.root.get(fs).and_then(|s| s.get(name));
            (v, format!("{fs}.{name}"))
        } else {
            (self.root.get(name), name.to_owned())
        }
    }
}

fn describe(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 60 {
        format!("{}…", s.chars().take(60).collect::<String>())
    } else {
        s
    }
}

fn invalid(field: &str, expected: &str, v: &Value) -> MetaError {
    MetaError::Invalid {
        field: field.to_owned(),
        expected: expected.to_owned(),
        found: describe(v),
    }
}

fn as_u32(v: &Value, field: &str) -> Result<u32, MetaError> {
    v.as_u64()
        .and_then(|x| u32::try_from(x).ok())
        .ok_or_else(|| invalid(field, "a non-negative integer", v))
}

fn as_port(v: &Value, field: &str) -> Result<Option<u16>, MetaError> {
    let p = v
        .as_u64()
        .and_then(|x| u16::try_from(x).ok())
        .ok_or_else(|| invalid(field, "a UDP port 0..65535", v))?;
    Ok((p != 0).then_some(p))
}

fn as_str<'v>(v: &'v Value, field: &str) -> Result<&'v str, MetaError> {
    v.as_str().ok_or_else(|| invalid(field, "a string", v))
}

fn as_f64_vec(v: &Value, field: &str) -> Result<Vec<f64>, MetaError> {
    let arr = v
        .as_array()
        .ok_or_else(|| invalid(field, "an array of numbers", v))?;
    arr.iter()
        .map(|x| {
            x.as_f64()
                .filter(|f| f.is_finite())
                .ok_or_else(|| invalid(field, "an array of finite numbers", x))
        })
        .collect()
}

fn as_mat4(v: &Value, field: &str) -> Result<Mat4Mm, MetaError> {
    let vals = as_f64_vec(v, field)?;
    // Some SDK versions write 4 rows of 4; accept that too.
    let vals = if vals.is_empty() {
        if let Some(rows) = v.as_array() {
            let mut out = Vec::with_capacity(16);
            for r in rows {
                out.extend(as_f64_vec(r, field)?);
            }
            out
        } else {
            vals
        }
    } else {
        vals
    };
    if vals.len() != 16 {
        return Err(invalid(field, "16 numbers (a row-major 4x4 matrix)", v));
    }
    let mut m = [[0.0; 4]; 4];
    for (i, x) in vals.iter().enumerate() {
        if let Some(cell) = m.get_mut(i / 4).and_then(|r| r.get_mut(i % 4)) {
            *cell = *x;
        }
    }
    Ok(m)
}

/// Parses `WxF` (e.g. `1024x10`) into (columns, frequency).
fn parse_mode(mode: &str) -> Option<(u32, u32)> {
    let (w, f) = mode.split_once('x')?;
    let w: u32 = w.parse().ok()?;
    let f: u32 = f.parse().ok()?;
    (w > 0 && f > 0 && w <= MAX_COLUMNS_PER_FRAME).then_some((w, f))
}

/// Beam count from a product line such as `OS-1-128`, `OS-1-16-A0`, `OS1-64`, `OS-0-32-U1`.
fn beams_of_prod_line(prod_line: &str) -> Option<u32> {
    prod_line
        .split('-')
        .filter_map(|p| p.parse::<u32>().ok())
        .find(|n| matches!(n, 16 | 32 | 64 | 128))
}

/// The SDK's `default_lidar_origin_to_beam_origin`.
fn default_lidar_origin_to_beam_origin_mm(prod_line: &str) -> f64 {
    if prod_line.starts_with("OS-0-") || prod_line.starts_with("OS0-") {
        27.67
    } else if prod_line.starts_with("OS-1-") || prod_line.starts_with("OS1-") {
        15.806
    } else if prod_line.starts_with("OS-2-") || prod_line.starts_with("OS2-") {
        13.762
    } else {
        12.163
    }
}

/// The SDK's `default_data_format` pixel shifts (built for 64 beams), resized to `rows` as the SDK
/// does (cut, or padded with zeros).
fn default_pixel_shift(columns: u32, rows: u32) -> Vec<i32> {
    let pattern: [i32; 4] = match columns {
        512 => [9, 6, 3, 0],
        2048 => [36, 24, 12, 0],
        _ => [18, 12, 6, 0],
    };
    let mut v: Vec<i32> = pattern.iter().copied().cycle().take(64).collect();
    v.resize(rows as usize, 0);
    v
}

/// Firmware version from `v2.3.0`, `v2.4.0-259-g648…`, `v2.2.0-rc.1`, or an image name containing
/// `-v3.2.0-alpha.1+…`.
fn parse_version(s: &str) -> Option<FirmwareVersion> {
    let start = s.find('v').and_then(|i| {
        // Find a 'v' followed by a digit.
        s.char_indices()
            .skip(i)
            .find(|(j, c)| {
                *c == 'v'
                    && s.get(j + 1..)
                        .and_then(|r| r.chars().next())
                        .is_some_and(|d| d.is_ascii_digit())
            })
            .map(|(j, _)| j + 1)
    })?;
    let rest = s.get(start..)?;
    let mut it = rest.split(|c: char| !c.is_ascii_digit());
    let major = it.next()?.parse().ok()?;
    let minor = it.next()?.parse().ok()?;
    let patch = it.next().and_then(|p| p.parse().ok()).unwrap_or(0);
    Some(FirmwareVersion {
        major,
        minor,
        patch,
    })
}

impl SensorInfo {
    /// Reads and parses a metadata file.
    pub fn from_path(path: &Path) -> Result<Self, MetaError> {
        let text = std::fs::read_to_string(path).map_err(|source| MetaError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json_str(&text)
    }

    /// Parses metadata JSON text (either layout).
    pub fn from_json_str(text: &str) -> Result<Self, MetaError> {
        let root: Value = serde_json::from_str(text)?;
        Self::from_json(&root)
    }

    /// Parses an already-decoded JSON value (either layout).
    pub fn from_json(root: &Value) -> Result<Self, MetaError> {
        if !root.is_object() {
            return Err(invalid("$", "a JSON object", root));
        }
        let nested_found: Vec<String> = NESTED_SECTIONS
            .iter()
            .filter(|k| root.get(**k).is_some())
            .map(|k| (*k).to_owned())
            .collect();
        let flat_found: Vec<String> = FLAT_MARKERS
            .iter()
            .filter(|k| root.get(**k).is_some())
            .map(|k| (*k).to_owned())
            .collect();
        let nested = !nested_found.is_empty();
        if nested && !flat_found.is_empty() {
            return Err(MetaError::MixedLayout {
                nested: nested_found,
                flat: flat_found,
            });
        }
        if nested {
            for s in NESTED_SECTIONS {
                if root.get(s).is_none() {
                    return Err(MetaError::Missing {
                        field: s.to_owned(),
                    });
                }
            }
        }
        let l = Layout { root, nested };
        fn req((v, path): (Option<&Value>, String)) -> Result<(&Value, String), MetaError> {
            match v {
                Some(v) if !v.is_null() => Ok((v, path)),
                _ => Err(MetaError::Missing { field: path }),
            }
        }
        fn opt((v, path): (Option<&Value>, String)) -> (Option<&Value>, String) {
            (v.filter(|x| !x.is_null()), path)
        }

        // sensor_info
        let serial = match opt(l.get("sensor_info", None, "prod_sn")) {
            (Some(sn_v), sn_path) => match sn_v {
                Value::String(s) => s.trim().parse::<u64>().ok(),
                Value::Number(n) => n.as_u64(),
                _ => None,
            }
            .filter(|s| *s < (1u64 << 40))
            .ok_or_else(|| invalid(&sn_path, "a decimal serial number below 2^40", sn_v))?,
            // Ouster Studio's reduced configs carry only the intrinsics: serial unknown (0), and
            // packet identity is then not checked.
            (None, _) => 0,
        };
        let prod_line = match opt(l.get("sensor_info", None, "prod_line")) {
            (Some(v), p) => as_str(v, &p)?.to_owned(),
            (None, _) => String::new(),
        };
        let firmware = match opt(l.get("sensor_info", None, "build_rev")) {
            (Some(v), p) => as_str(v, &p)?.to_owned(),
            (None, _) => String::new(),
        };
        let image_rev = match opt(l.get("sensor_info", None, "image_rev")) {
            (Some(v), p) => as_str(v, &p)?.to_owned(),
            (None, _) => String::new(),
        };
        let firmware_version = parse_version(&firmware).or_else(|| {
            // image_rev looks like ousteros-image-prod-bootes-v3.2.0-rc.7+2026…
            image_rev
                .find("-v")
                .and_then(|i| image_rev.get(i + 1..))
                .and_then(parse_version)
        });
        let init_id = match opt(l.get("sensor_info", None, "initialization_id")) {
            (Some(v), p) => {
                let id = as_u32(v, &p)?;
                if id >= 1 << 24 {
                    return Err(invalid(&p, "a 24-bit initialization id", v));
                }
                id
            }
            (None, _) => 0,
        };

        // config / mode
        let lidar_mode = match opt(l.get("config_params", None, "lidar_mode")) {
            (Some(v), p) => Some((as_str(v, &p)?.to_owned(), p)),
            (None, _) => None,
        };
        let mode_dims = match &lidar_mode {
            Some((m, p)) => Some(parse_mode(m).ok_or_else(|| MetaError::Invalid {
                field: p.clone(),
                expected: "a lidar mode like 1024x10".into(),
                found: m.clone(),
            })?),
            None => None,
        };

        // data format
        let cpf = match opt(l.get(
            "lidar_data_format",
            Some("data_format"),
            "columns_per_frame",
        )) {
            (Some(v), p) => {
                let w = as_u32(v, &p)?;
                if w == 0 || w > MAX_COLUMNS_PER_FRAME {
                    return Err(invalid(&p, "1..4096 columns", v));
                }
                if let Some((mw, _)) = mode_dims
                    && mw != w
                {
                    return Err(MetaError::Invalid {
                        field: p,
                        expected: format!("{mw} columns, as lidar_mode says"),
                        found: w.to_string(),
                    });
                }
                w
            }
            (None, p) => mode_dims.map(|(w, _)| w).ok_or(MetaError::Missing {
                field: format!("{p} (or lidar_mode)"),
            })?,
        };
        let frequency_hz = match opt(l.get("lidar_data_format", Some("data_format"), "fps")) {
            (Some(v), p) => as_u32(v, &p)?,
            (None, _) => mode_dims.map(|(_, f)| f).unwrap_or(10),
        };
        let lidar_mode = lidar_mode
            .map(|(m, _)| m)
            .unwrap_or_else(|| format!("{cpf}x{frequency_hz}"));

        let alt_key = l.get("beam_intrinsics", None, "beam_altitude_angles");
        let az_key = l.get("beam_intrinsics", None, "beam_azimuth_angles");
        let (alt_v, alt_path) = req(alt_key)?;
        let (az_v, az_path) = req(az_key)?;
        let alt = as_f64_vec(alt_v, &alt_path)?;
        let az = as_f64_vec(az_v, &az_path)?;

        let ppc = match opt(l.get(
            "lidar_data_format",
            Some("data_format"),
            "pixels_per_column",
        )) {
            (Some(v), p) => {
                let h = as_u32(v, &p)?;
                if h == 0 || h > MAX_PIXELS_PER_COLUMN {
                    return Err(invalid(&p, "1..256 beams", v));
                }
                h
            }
            // The rows the packets carry: the beam angle arrays (which must agree), else the
            // product line's beam count. (The SDK takes the product line first, but 16-beam
            // sensors on firmware 1.x send 64 rows with 64 angles, 48 of them zero.)
            (None, _) => u32::try_from(alt.len().max(az.len()))
                .ok()
                .filter(|n| (1..=MAX_PIXELS_PER_COLUMN).contains(n))
                .or_else(|| beams_of_prod_line(&prod_line))
                .unwrap_or(64),
        };
        let rows = ppc as usize;
        if alt.len() != rows {
            return Err(MetaError::Invalid {
                field: alt_path.clone(),
                expected: format!("{rows} angles (one per beam)"),
                found: format!("{} angles", alt.len()),
            });
        }
        if az.len() != rows {
            return Err(MetaError::Invalid {
                field: az_path.clone(),
                expected: format!("{rows} angles (one per beam)"),
                found: format!("{} angles", az.len()),
            });
        }
        if alt.iter().all(|a| *a == 0.0) {
            return Err(MetaError::Invalid {
                field: alt_path.clone(),
                expected: "calibrated beam angles (at least one non-zero)".into(),
                found: "all zero".into(),
            });
        }

        let cpp = match opt(l.get(
            "lidar_data_format",
            Some("data_format"),
            "columns_per_packet",
        )) {
            (Some(v), p) => as_u32(v, &p)?,
            (None, _) => match opt(l.get("config_params", None, "columns_per_packet")) {
                (Some(v), p) => as_u32(v, &p)?,
                (None, _) => 16,
            },
        };
        if cpp == 0 || cpp > MAX_COLUMNS_PER_PACKET || cpf % cpp != 0 {
            return Err(MetaError::Invalid {
                field: "lidar_data_format.columns_per_packet".into(),
                expected: format!("1..{MAX_COLUMNS_PER_PACKET} dividing {cpf}"),
                found: cpp.to_string(),
            });
        }

        let column_window =
            match opt(l.get("lidar_data_format", Some("data_format"), "column_window")) {
                (Some(v), p) => {
                    let arr = v.as_array().filter(|a| a.len() == 2);
                    let (a, b) = match arr.map(|a| (a.first(), a.get(1))) {
                        Some((Some(a), Some(b))) => (as_u32(a, &p)?, as_u32(b, &p)?),
                        _ => return Err(invalid(&p, "[start, end]", v)),
                    };
                    if a >= cpf || b >= cpf {
                        return Err(invalid(&p, &format!("column ids below {cpf}"), v));
                    }
                    (a, b)
                }
                (None, _) => (0, cpf - 1),
            };

        let pixel_shift_by_row = match opt(l.get(
            "lidar_data_format",
            Some("data_format"),
            "pixel_shift_by_row",
        )) {
            (Some(v), p) => {
                let arr = v
                    .as_array()
                    .ok_or_else(|| invalid(&p, "an array of integers", v))?;
                let mut out = Vec::with_capacity(arr.len());
                for x in arr {
                    let s = x
                        .as_i64()
                        .and_then(|s| i32::try_from(s).ok())
                        .filter(|s| s.unsigned_abs() < cpf)
                        .ok_or_else(|| {
                            invalid(&p, &format!("integers of magnitude below {cpf}"), x)
                        })?;
                    out.push(s);
                }
                if out.len() != rows {
                    return Err(MetaError::Invalid {
                        field: p,
                        expected: format!("{rows} shifts (one per beam)"),
                        found: format!("{} shifts", out.len()),
                    });
                }
                out
            }
            (None, _) => default_pixel_shift(cpf, ppc),
        };

        let profile_name = match opt(l.get(
            "lidar_data_format",
            Some("data_format"),
            "udp_profile_lidar",
        )) {
            (Some(v), p) => Some(as_str(v, &p)?.to_owned()),
            (None, _) => match opt(l.get("config_params", None, "udp_profile_lidar")) {
                (Some(v), p) => Some(as_str(v, &p)?.to_owned()),
                (None, _) => None,
            },
        };
        let udp_profile = profile_name
            .as_deref()
            .map(UdpProfile::from_name)
            .unwrap_or(UdpProfile::Legacy);

        let header_name = match opt(l.get("lidar_data_format", Some("data_format"), "header_type"))
        {
            (Some(v), p) => Some((as_str(v, &p)?.to_owned(), p)),
            (None, _) => match opt(l.get("config_params", None, "header_type")) {
                (Some(v), p) => Some((as_str(v, &p)?.to_owned(), p)),
                (None, _) => None,
            },
        };
        let header_type = match header_name {
            Some((h, _)) if h == "STANDARD" => HeaderType::Standard,
            Some((h, _)) if h == "FUSA" => HeaderType::Fusa,
            Some((h, p)) => {
                return Err(MetaError::Invalid {
                    field: p,
                    expected: "STANDARD or FUSA".into(),
                    found: h,
                });
            }
            // Before header_type existed, the FUSA header came only with the FUSA profile.
            None if udp_profile == UdpProfile::FusaRng15Rfl8Nir8Dual => HeaderType::Fusa,
            None => HeaderType::Standard,
        };

        let lidar_to_sensor_transform =
            match opt(l.get("lidar_intrinsics", None, "lidar_to_sensor_transform")) {
                (Some(v), p) => as_mat4(v, &p)?,
                (None, _) => DEFAULT_LIDAR_TO_SENSOR,
            };
        let imu_to_sensor_transform =
            match opt(l.get("imu_intrinsics", None, "imu_to_sensor_transform")) {
                (Some(v), p) => as_mat4(v, &p)?,
                (None, _) => DEFAULT_IMU_TO_SENSOR,
            };
        let lidar_origin_to_beam_origin_mm =
            match opt(l.get("beam_intrinsics", None, "lidar_origin_to_beam_origin_mm")) {
                (Some(v), p) => v
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| invalid(&p, "a number (mm)", v))?,
                (None, _) => default_lidar_origin_to_beam_origin_mm(&prod_line),
            };
        let beam_to_lidar_transform =
            match opt(l.get("beam_intrinsics", None, "beam_to_lidar_transform")) {
                (Some(v), p) => as_mat4(v, &p)?,
                (None, _) => [
                    [1.0, 0.0, 0.0, lidar_origin_to_beam_origin_mm],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            };

        let port = |name: &str| -> Result<Option<u16>, MetaError> {
            match opt(l.get("config_params", None, name)) {
                (Some(v), p) => as_port(v, &p),
                (None, _) => Ok(None),
            }
        };
        let udp_port_lidar = port("udp_port_lidar")?;
        let udp_port_imu = port("udp_port_imu")?;
        let udp_port_zm = port("udp_port_zm")?;

        Ok(Self {
            serial,
            firmware,
            firmware_version,
            prod_line,
            init_id,
            lidar_mode,
            columns_per_frame: cpf,
            frequency_hz,
            udp_profile,
            header_type,
            columns_per_packet: cpp,
            pixels_per_column: ppc,
            column_window,
            pixel_shift_by_row,
            beam_altitude_angles_deg: alt,
            beam_azimuth_angles_deg: az,
            beam_to_lidar_transform,
            lidar_to_sensor_transform,
            imu_to_sensor_transform,
            lidar_origin_to_beam_origin_mm,
            udp_port_lidar,
            udp_port_imu,
            udp_port_zm,
        })
    }

    /// Whether measurement id `m` lies in the column window (which may wrap around 0).
    pub fn in_window(&self, m: u32) -> bool {
        let (a, b) = self.column_window;
        if a <= b {
            (a..=b).contains(&m)
        } else {
            m >= a || m <= b
        }
    }

    /// Number of columns in the column window.
    pub fn window_columns(&self) -> u32 {
        let (a, b) = self.column_window;
        if a <= b {
            b - a + 1
        } else {
            self.columns_per_frame - a + b + 1
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_parse_from_build_and_image_revs() {
        let v = |s| parse_version(s).map(|v| (v.major, v.minor, v.patch));
        assert_eq!(v("v2.3.0"), Some((2, 3, 0)));
        assert_eq!(v("v2.4.0-259-g648711140"), Some((2, 4, 0)));
        assert_eq!(v("v2.2.0-rc.1"), Some((2, 2, 0)));
        assert_eq!(v("v3.2.0-alpha.1+20240812193256"), Some((3, 2, 0)));
        assert_eq!(v("035522cb7ffa0b1f8c4adff238e03ca3397973c8"), None);
        assert_eq!(v("767798045"), None);
    }

    #[test]
    fn windows_wrap_around() {
        let mut text = String::from(
            r#"{"prod_sn":"1","prod_line":"OS-1-16","lidar_mode":"512x10",
            "beam_altitude_angles":[1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1],
            "beam_azimuth_angles":[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0],
            "data_format":{"column_window":[500,10]}}"#,
        );
        let info = SensorInfo::from_json_str(&text).unwrap();
        assert_eq!(info.window_columns(), 12 + 11);
        assert!(info.in_window(505) && info.in_window(0) && info.in_window(10));
        assert!(!info.in_window(11) && !info.in_window(499));
        assert_eq!(
            info.pixel_shift_by_row,
            vec![9, 6, 3, 0, 9, 6, 3, 0, 9, 6, 3, 0, 9, 6, 3, 0]
        );
        text = text.replace("[500,10]", "[500,512]");
        let err = SensorInfo::from_json_str(&text).unwrap_err();
        assert!(
            err.to_string().contains("data_format.column_window"),
            "{err}"
        );
    }
}
