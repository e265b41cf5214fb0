//! Camera intrinsics files: ROS `camera_info` YAML, the flat `K`/`D` layout, and OpenCV
//! FileStorage YAML.
//!
//! Three layouts are read, recognised by their keys:
//!
//! - **ROS camera_info** (what `camera_calibration` writes and `camera_info_manager` reads):
//!   `image_width`, `image_height`, `camera_name`, `camera_matrix: {rows: 3, cols: 3, data: [9]}`,
//!   `distortion_model` (`plumb_bob`, `rational_polynomial`, `equidistant`; `fisheye` is taken as
//!   `equidistant`), `distortion_coefficients: {rows: 1, cols: n, data: [n]}`,
//!   `rectification_matrix` (3×3) and `projection_matrix` (3×4), both optional.
//! - **Flat** (the `sensor_msgs/CameraInfo` field names, as e.g. the ACFR data set writes them):
//!   `width`, `height`, `distortion_model`, `D: [n]`, `K: [9]`, optional `R: [9]`, `P: [12]`.
//! - **OpenCV FileStorage** (`cv::FileStorage` YAML, e.g. the `calibration` sample's output): a
//!   `%YAML:1.0` first line (not valid YAML 1.2 directive syntax, so it is blanked before parsing),
//!   matrices tagged `!!opencv-matrix` as `{rows, cols, dt, data}`, keys `camera_matrix`,
//!   `distortion_coefficients`, `image_width`, `image_height`. There is no model name: the
//!   coefficient count decides (OpenCV's own rule): 4 (k1 k2 p1 p2) and 5 are `plumb_bob`, 8 is
//!   `rational_polynomial`, 12 and 14 (thin-prism s1..s4, tilt τx τy) are accepted only when the
//!   coefficients beyond the eighth are zero. A `distortion_model` key, when present, overrides
//!   the rule (so fisheye calibrations saved with one are read as such).
//!
//! A malformed file gives an [`IntrinsicsError`] naming the file, the field and what was expected.

use super::lens::{CameraModel, CameraModelError, Distortion};
use saphyr::{LoadableYamlNode, YamlOwned as Yaml};
use std::path::Path;

/// Largest deviation of K's fixed entries (K[1][0], K[2][0], K[2][1] = 0, K[2][2] = 1) accepted.
const CAMERA_MATRIX_FIXED_ENTRY_TOLERANCE: f64 = 1e-9;

/// Largest file accepted, bytes: an intrinsics file is a few kilobytes.
const MAX_INTRINSICS_FILE_BYTES: u64 = 1 << 20;

/// Why an intrinsics file was refused.
#[derive(Debug, thiserror::Error)]
pub enum IntrinsicsError {
    /// The file could not be read.
    #[error("reading intrinsics file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The file is not YAML.
    #[error("intrinsics file {path}: not valid YAML: {message}")]
    Syntax { path: String, message: String },
    /// A required field is absent.
    #[error("intrinsics file {path}: missing field `{field}` ({layout} layout)")]
    Missing {
        path: String,
        field: String,
        layout: &'static str,
    },
    /// A field has the wrong type, shape or value.
    #[error("intrinsics file {path}: field `{field}`: expected {expected}, found {found}")]
    Invalid {
        path: String,
        field: String,
        expected: String,
        found: String,
    },
    /// The distortion model is one this project does not implement.
    #[error(
        "intrinsics file {path}: field `{field}`: distortion model {model} is not supported (supported: plumb_bob, rational_polynomial, equidistant/fisheye)"
    )]
    UnsupportedModel {
        path: String,
        field: String,
        model: String,
    },
    /// The values were read but do not make a camera.
    #[error("intrinsics file {path}: {source}")]
    Model {
        path: String,
        source: CameraModelError,
    },
}

/// Which of the three layouts a file used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntrinsicsLayout {
    /// ROS `camera_info` YAML (`camera_matrix: {rows, cols, data}`).
    RosCameraInfo,
    /// Flat `K` / `D` lists.
    Flat,
    /// OpenCV FileStorage (`!!opencv-matrix`).
    OpenCvFileStorage,
}

impl IntrinsicsLayout {
    fn name(self) -> &'static str {
        match self {
            IntrinsicsLayout::RosCameraInfo => "ROS camera_info",
            IntrinsicsLayout::Flat => "flat K/D",
            IntrinsicsLayout::OpenCvFileStorage => "OpenCV FileStorage",
        }
    }
}

/// The content of an intrinsics file.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraIntrinsics {
    /// The lens model of the raw (unrectified) image.
    pub model: CameraModel,
    /// `camera_name`, when the file gives one.
    pub camera_name: Option<String>,
    /// The rectification rotation R (row-major 3×3), when given (stereo rectification; identity
    /// for a monocular camera). Not applied by [`CameraIntrinsics::model`].
    pub rectification: Option<[[f64; 3]; 3]>,
    /// The projection matrix P of the rectified image (row-major 3×4), when given.
    pub projection: Option<[[f64; 4]; 3]>,
    /// The layout the file used.
    pub layout: IntrinsicsLayout,
}

/// A matrix as OpenCV FileStorage stores it (`!!opencv-matrix`), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenCvMatrix {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// The entries, row-major, `rows · cols` of them.
    pub data: Vec<f64>,
}

impl OpenCvMatrix {
    /// Entry (r, c), `None` out of range.
    pub fn get(&self, r: usize, c: usize) -> Option<f64> {
        if r >= self.rows || c >= self.cols {
            return None;
        }
        self.data.get(r * self.cols + c).copied()
    }
}

/// Reads an intrinsics file in any of the three layouts (see the module docs).
pub fn load_intrinsics(path: &Path) -> Result<CameraIntrinsics, IntrinsicsError> {
    let text = read_text(path)?;
    parse_intrinsics(&text, &path.display().to_string())
}

/// Parses the text of an intrinsics file; `origin` names it in errors (usually its path).
pub fn parse_intrinsics(text: &str, origin: &str) -> Result<CameraIntrinsics, IntrinsicsError> {
    let doc = parse_document(text, origin)?;
    let ctx = Ctx { path: origin };
    let root = untag(&doc);
    if root.as_mapping().is_none() {
        return Err(ctx.invalid("(document root)", "a mapping of keys", describe(root)));
    }
    let layout = if root.contains_mapping_key("K") || root.contains_mapping_key("D") {
        IntrinsicsLayout::Flat
    } else if text_has_opencv_markers(text) || matrix_has_dt(root) {
        IntrinsicsLayout::OpenCvFileStorage
    } else {
        IntrinsicsLayout::RosCameraInfo
    };
    tracing::debug!(path = origin, layout = layout.name(), "reading intrinsics");
    match layout {
        IntrinsicsLayout::Flat => parse_flat(root, &ctx),
        IntrinsicsLayout::RosCameraInfo | IntrinsicsLayout::OpenCvFileStorage => {
            parse_matrix_layout(root, &ctx, layout)
        }
    }
}

/// Reads one `!!opencv-matrix` (or ROS-style `{rows, cols, data}`) entry of a YAML file, e.g.
/// `extrinsic_parameters` of an OpenCV calibration output.
pub fn load_opencv_matrix(path: &Path, key: &str) -> Result<OpenCvMatrix, IntrinsicsError> {
    let text = read_text(path)?;
    let origin = path.display().to_string();
    let doc = parse_document(&text, &origin)?;
    let ctx = Ctx { path: &origin };
    let root = untag(&doc);
    let node = root
        .as_mapping_get(key)
        .ok_or_else(|| IntrinsicsError::Missing {
            path: origin.clone(),
            field: key.to_string(),
            layout: IntrinsicsLayout::OpenCvFileStorage.name(),
        })?;
    ctx.matrix(node, key, None, None)
}

fn read_text(path: &Path) -> Result<String, IntrinsicsError> {
    let io = |source| IntrinsicsError::Io {
        path: path.display().to_string(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_INTRINSICS_FILE_BYTES {
        return Err(IntrinsicsError::Invalid {
            path: path.display().to_string(),
            field: "(file)".into(),
            expected: format!("at most {MAX_INTRINSICS_FILE_BYTES} bytes"),
            found: format!("{len} bytes"),
        });
    }
    std::fs::read_to_string(path).map_err(io)
}

/// Parses YAML, blanking OpenCV's `%YAML:1.0` line (kept as an empty line so that error line
/// numbers still match the file).
fn parse_document(text: &str, origin: &str) -> Result<Yaml, IntrinsicsError> {
    let cleaned: String = if text.trim_start().starts_with("%YAML:") {
        let start = text.len() - text.trim_start().len();
        let (head, rest) = text.split_at(start);
        let rest_after_line = rest.find('\n').map_or("", |i| rest.get(i..).unwrap_or(""));
        format!("{head}{rest_after_line}")
    } else {
        text.to_string()
    };
    let docs = Yaml::load_from_str(&cleaned).map_err(|e| IntrinsicsError::Syntax {
        path: origin.to_string(),
        message: e.to_string(),
    })?;
    let mut docs = docs.into_iter();
    let first = docs.next().ok_or_else(|| IntrinsicsError::Syntax {
        path: origin.to_string(),
        message: "the file holds no YAML document".into(),
    })?;
    Ok(first)
}

fn text_has_opencv_markers(text: &str) -> bool {
    text.trim_start().starts_with("%YAML:") || text.contains("!!opencv-matrix")
}

/// OpenCV matrices carry a `dt` (element type) key that ROS's do not.
fn matrix_has_dt(root: &Yaml) -> bool {
    root.as_mapping_get("camera_matrix")
        .map(untag)
        .is_some_and(|m| m.contains_mapping_key("dt"))
}

/// The node under a tag (`!!opencv-matrix`, any user tag), or the node itself.
fn untag(y: &Yaml) -> &Yaml {
    match y {
        Yaml::Tagged(_, inner) => untag(inner),
        other => other,
    }
}

fn describe(y: &Yaml) -> String {
    let y = untag(y);
    if let Some(s) = y.as_str() {
        format!("the string {s:?}")
    } else if let Some(i) = y.as_integer() {
        format!("the integer {i}")
    } else if let Some(f) = y.as_floating_point() {
        format!("the number {f}")
    } else if let Some(b) = y.as_bool() {
        format!("the boolean {b}")
    } else if let Some(v) = y.as_vec() {
        format!("a list of {} items", v.len())
    } else if y.is_mapping() {
        "a mapping".to_string()
    } else if y.is_null() {
        "null".to_string()
    } else {
        "an unparseable value".to_string()
    }
}

struct Ctx<'a> {
    path: &'a str,
}

impl Ctx<'_> {
    fn invalid(&self, field: &str, expected: &str, found: String) -> IntrinsicsError {
        IntrinsicsError::Invalid {
            path: self.path.to_string(),
            field: field.to_string(),
            expected: expected.to_string(),
            found,
        }
    }

    fn missing(&self, field: &str, layout: IntrinsicsLayout) -> IntrinsicsError {
        IntrinsicsError::Missing {
            path: self.path.to_string(),
            field: field.to_string(),
            layout: layout.name(),
        }
    }

    fn required<'y>(
        &self,
        map: &'y Yaml,
        key: &str,
        layout: IntrinsicsLayout,
    ) -> Result<&'y Yaml, IntrinsicsError> {
        map.as_mapping_get(key)
            .ok_or_else(|| self.missing(key, layout))
    }

    fn number(&self, y: &Yaml, field: &str) -> Result<f64, IntrinsicsError> {
        let y = untag(y);
        let v = y
            .as_floating_point()
            .or_else(|| y.as_integer().map(|i| i as f64))
            .ok_or_else(|| self.invalid(field, "a number", describe(y)))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.invalid(field, "a finite number", format!("{v}")))
        }
    }

    fn size(&self, y: &Yaml, field: &str) -> Result<u32, IntrinsicsError> {
        let y = untag(y);
        y.as_integer()
            .and_then(|i| u32::try_from(i).ok())
            .filter(|&i| i > 0)
            .ok_or_else(|| self.invalid(field, "a positive integer (pixels)", describe(y)))
    }

    fn numbers(&self, y: &Yaml, field: &str) -> Result<Vec<f64>, IntrinsicsError> {
        let y = untag(y);
        let items = y
            .as_vec()
            .ok_or_else(|| self.invalid(field, "a list of numbers", describe(y)))?;
        items
            .iter()
            .enumerate()
            .map(|(i, item)| self.number(item, &format!("{field}[{i}]")))
            .collect()
    }

    /// A `{rows, cols, data}` matrix (OpenCV or ROS style), checking the shape when given.
    fn matrix(
        &self,
        y: &Yaml,
        field: &str,
        rows: Option<usize>,
        cols: Option<usize>,
    ) -> Result<OpenCvMatrix, IntrinsicsError> {
        let m = untag(y);
        if !m.is_mapping() {
            return Err(self.invalid(field, "a matrix {rows, cols, data}", describe(m)));
        }
        let get = |key: &str| {
            m.as_mapping_get(key)
                .ok_or_else(|| IntrinsicsError::Missing {
                    path: self.path.to_string(),
                    field: format!("{field}.{key}"),
                    layout: "matrix",
                })
        };
        let dim = |key: &str, want: Option<usize>| -> Result<usize, IntrinsicsError> {
            let node = get(key)?;
            let n = untag(node)
                .as_integer()
                .and_then(|i| usize::try_from(i).ok())
                .filter(|&n| n > 0)
                .ok_or_else(|| {
                    self.invalid(
                        &format!("{field}.{key}"),
                        "a positive integer",
                        describe(node),
                    )
                })?;
            match want {
                Some(w) if w != n => {
                    Err(self.invalid(&format!("{field}.{key}"), &w.to_string(), n.to_string()))
                }
                _ => Ok(n),
            }
        };
        let r = dim("rows", rows)?;
        let c = dim("cols", cols)?;
        if let Some(dt) = m.as_mapping_get("dt") {
            let dt_str = untag(dt).as_str().unwrap_or("");
            if !matches!(dt_str, "d" | "f") {
                return Err(self.invalid(
                    &format!("{field}.dt"),
                    "\"d\" or \"f\" (a floating-point matrix)",
                    describe(dt),
                ));
            }
        }
        let data_field = format!("{field}.data");
        let data = self.numbers(get("data")?, &data_field)?;
        if data.len() != r * c {
            return Err(self.invalid(
                &data_field,
                &format!("{} numbers (rows · cols = {r} · {c})", r * c),
                format!("{} numbers", data.len()),
            ));
        }
        Ok(OpenCvMatrix {
            rows: r,
            cols: c,
            data,
        })
    }
}

fn parse_matrix_layout(
    root: &Yaml,
    ctx: &Ctx<'_>,
    layout: IntrinsicsLayout,
) -> Result<CameraIntrinsics, IntrinsicsError> {
    let width = ctx.size(ctx.required(root, "image_width", layout)?, "image_width")?;
    let height = ctx.size(ctx.required(root, "image_height", layout)?, "image_height")?;
    let k = ctx.matrix(
        ctx.required(root, "camera_matrix", layout)?,
        "camera_matrix",
        Some(3),
        Some(3),
    )?;
    let d_node = ctx.required(root, "distortion_coefficients", layout)?;
    let d = ctx.matrix(d_node, "distortion_coefficients", None, None)?;
    if d.rows != 1 && d.cols != 1 {
        return Err(ctx.invalid(
            "distortion_coefficients",
            "a 1×n or n×1 vector",
            format!("a {}×{} matrix", d.rows, d.cols),
        ));
    }
    let model_name = match root.as_mapping_get("distortion_model") {
        Some(node) => Some(
            untag(node)
                .as_str()
                .ok_or_else(|| {
                    ctx.invalid("distortion_model", "a model name (string)", describe(node))
                })?
                .to_string(),
        ),
        None if layout == IntrinsicsLayout::RosCameraInfo => {
            return Err(ctx.missing("distortion_model", layout));
        }
        None => None,
    };
    let distortion = distortion_from(
        ctx,
        model_name.as_deref(),
        "distortion_model",
        &d.data,
        "distortion_coefficients.data",
    )?;
    let rectification = match root.as_mapping_get("rectification_matrix") {
        Some(node) => Some(rows3(
            &ctx.matrix(node, "rectification_matrix", Some(3), Some(3))?
                .data,
        )),
        None => None,
    };
    let projection = match root.as_mapping_get("projection_matrix") {
        Some(node) => Some(rows34(
            &ctx.matrix(node, "projection_matrix", Some(3), Some(4))?
                .data,
        )),
        None => None,
    };
    let camera_name = root
        .as_mapping_get("camera_name")
        .and_then(|n| untag(n).as_str())
        .map(str::to_string);
    let model = camera_from(
        ctx,
        width,
        height,
        &k.data,
        "camera_matrix.data",
        distortion,
    )?;
    Ok(CameraIntrinsics {
        model,
        camera_name,
        rectification,
        projection,
        layout,
    })
}

fn parse_flat(root: &Yaml, ctx: &Ctx<'_>) -> Result<CameraIntrinsics, IntrinsicsError> {
    let layout = IntrinsicsLayout::Flat;
    let width = ctx.size(ctx.required(root, "width", layout)?, "width")?;
    let height = ctx.size(ctx.required(root, "height", layout)?, "height")?;
    let k = flat_or_nested(ctx, ctx.required(root, "K", layout)?, "K")?;
    if k.len() != 9 {
        return Err(ctx.invalid(
            "K",
            "9 numbers (3×3, row-major)",
            format!("{} numbers", k.len()),
        ));
    }
    let d = ctx.numbers(ctx.required(root, "D", layout)?, "D")?;
    let model_node = ctx.required(root, "distortion_model", layout)?;
    let model_name = untag(model_node).as_str().ok_or_else(|| {
        ctx.invalid(
            "distortion_model",
            "a model name (string)",
            describe(model_node),
        )
    })?;
    let distortion = distortion_from(ctx, Some(model_name), "distortion_model", &d, "D")?;
    let rectification = match root.as_mapping_get("R") {
        Some(node) => {
            let r = flat_or_nested(ctx, node, "R")?;
            if r.len() != 9 {
                return Err(ctx.invalid("R", "9 numbers (3×3)", format!("{} numbers", r.len())));
            }
            Some(rows3(&r))
        }
        None => None,
    };
    let projection = match root.as_mapping_get("P") {
        Some(node) => {
            let p = flat_or_nested(ctx, node, "P")?;
            if p.len() != 12 {
                return Err(ctx.invalid("P", "12 numbers (3×4)", format!("{} numbers", p.len())));
            }
            Some(rows34(&p))
        }
        None => None,
    };
    let camera_name = root
        .as_mapping_get("camera_name")
        .and_then(|n| untag(n).as_str())
        .map(str::to_string);
    let model = camera_from(ctx, width, height, &k, "K", distortion)?;
    Ok(CameraIntrinsics {
        model,
        camera_name,
        rectification,
        projection,
        layout,
    })
}

/// A flat list, or a list of row lists, flattened row-major.
fn flat_or_nested(ctx: &Ctx<'_>, y: &Yaml, field: &str) -> Result<Vec<f64>, IntrinsicsError> {
    let items = untag(y)
        .as_vec()
        .ok_or_else(|| ctx.invalid(field, "a list of numbers", describe(y)))?;
    if items.iter().all(|i| untag(i).is_sequence()) && !items.is_empty() {
        let mut out = Vec::new();
        for (r, row) in items.iter().enumerate() {
            out.extend(ctx.numbers(row, &format!("{field}[{r}]"))?);
        }
        Ok(out)
    } else {
        ctx.numbers(y, field)
    }
}

fn rows3(v: &[f64]) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (dst, src) in out.iter_mut().flatten().zip(v) {
        *dst = *src;
    }
    out
}

fn rows34(v: &[f64]) -> [[f64; 4]; 3] {
    let mut out = [[0.0; 4]; 3];
    for (dst, src) in out.iter_mut().flatten().zip(v) {
        *dst = *src;
    }
    out
}

/// Names of OpenCV's distortion coefficients, in its order.
const OPENCV_COEFFICIENT_NAMES: [&str; 14] = [
    "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y",
];

fn distortion_from(
    ctx: &Ctx<'_>,
    model: Option<&str>,
    model_field: &str,
    d: &[f64],
    d_field: &str,
) -> Result<Distortion, IntrinsicsError> {
    let count_error =
        |expected: &str| ctx.invalid(d_field, expected, format!("{} coefficients", d.len()));
    // Coefficients beyond what the models implement must be zero: refuse the rest, naming them.
    let check_zero_beyond = |n: usize| -> Result<(), IntrinsicsError> {
        let nonzero: Vec<&str> = d
            .iter()
            .enumerate()
            .skip(n)
            .filter(|(_, v)| **v != 0.0)
            .filter_map(|(i, _)| OPENCV_COEFFICIENT_NAMES.get(i).copied())
            .collect();
        if nonzero.is_empty() {
            Ok(())
        } else {
            Err(ctx.invalid(
                d_field,
                "zero thin-prism (s1..s4) and tilt (tau_x, tau_y) coefficients: planecal does not model them",
                format!("non-zero {}", nonzero.join(", ")),
            ))
        }
    };
    let c = |i: usize| d.get(i).copied().unwrap_or(0.0);
    let radtan = |d: &[f64]| -> Result<Distortion, IntrinsicsError> {
        match d.len() {
            4 | 5 => Ok(Distortion::PlumbBob {
                k1: c(0),
                k2: c(1),
                p1: c(2),
                p2: c(3),
                k3: c(4),
            }),
            8 | 12 | 14 => {
                check_zero_beyond(8)?;
                Ok(Distortion::RationalPolynomial {
                    k1: c(0),
                    k2: c(1),
                    p1: c(2),
                    p2: c(3),
                    k3: c(4),
                    k4: c(5),
                    k5: c(6),
                    k6: c(7),
                })
            }
            _ => Err(count_error(
                "4, 5, 8, 12 or 14 coefficients (OpenCV's counts)",
            )),
        }
    };
    match model {
        None => radtan(d),
        Some("plumb_bob") => {
            if d.len() == 4 || d.len() == 5 {
                radtan(d)
            } else {
                Err(count_error("5 coefficients k1 k2 p1 p2 k3 (plumb_bob)"))
            }
        }
        Some("rational_polynomial") => {
            if matches!(d.len(), 8 | 12 | 14) {
                radtan(d)
            } else {
                Err(count_error(
                    "8 coefficients k1 k2 p1 p2 k3 k4 k5 k6 (rational_polynomial)",
                ))
            }
        }
        Some("equidistant" | "fisheye") => match *d {
            [k1, k2, k3, k4] => Ok(Distortion::Equidistant { k1, k2, k3, k4 }),
            _ => Err(count_error("4 coefficients k1 k2 k3 k4 (equidistant)")),
        },
        Some(other) => Err(IntrinsicsError::UnsupportedModel {
            path: ctx.path.to_string(),
            field: model_field.to_string(),
            model: format!("{other:?}"),
        }),
    }
}

fn camera_from(
    ctx: &Ctx<'_>,
    width: u32,
    height: u32,
    k: &[f64],
    k_field: &str,
    distortion: Distortion,
) -> Result<CameraModel, IntrinsicsError> {
    let [fx, skew, cx, k10, fy, cy, k20, k21, k22] = *k else {
        return Err(ctx.invalid(k_field, "9 numbers (3×3)", format!("{} numbers", k.len())));
    };
    for (i, value, want) in [(3, k10, 0.0), (6, k20, 0.0), (7, k21, 0.0), (8, k22, 1.0)] {
        if (value - want).abs() > CAMERA_MATRIX_FIXED_ENTRY_TOLERANCE {
            return Err(ctx.invalid(
                &format!("{k_field}[{i}]"),
                &format!("{want} (K = [fx s cx; 0 fy cy; 0 0 1])"),
                format!("{value}"),
            ));
        }
    }
    CameraModel::new(width, height, fx, fy, cx, cy, skew, distortion).map_err(|source| {
        // Name the entry of the file rather than the model's parameter where there is one.
        let index = match &source {
            CameraModelError::InvalidParameter { field, .. } => match *field {
                "fx" => Some(0),
                "skew" => Some(1),
                "cx" => Some(2),
                "fy" => Some(4),
                "cy" => Some(5),
                _ => None,
            },
            CameraModelError::NoValidFieldOfView { .. } => None,
        };
        match (index, &source) {
            (
                Some(i),
                CameraModelError::InvalidParameter {
                    field,
                    value,
                    expected,
                },
            ) => IntrinsicsError::Invalid {
                path: ctx.path.to_string(),
                field: format!("{k_field}[{i}] ({field})"),
                expected: (*expected).to_string(),
                found: format!("{value}"),
            },
            _ => IntrinsicsError::Model {
                path: ctx.path.to_string(),
                source,
            },
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::shared_data_dir;

    const ROS_CAMERA_INFO: &str = "\
image_width: 1280
image_height: 800
camera_name: front_wide
camera_matrix:
  rows: 3
  cols: 3
  data: [620.5, 0, 641.2, 0, 619.8, 398.7, 0, 0, 1]
distortion_model: rational_polynomial
distortion_coefficients:
  rows: 1
  cols: 8
  data: [1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [500.0, 0, 640.0, 0, 0, 500.0, 400.0, 0, 0, 0, 1, 0]
";

    #[test]
    #[allow(clippy::excessive_precision)] // the file's digits, verbatim
    fn reads_the_shared_opencv_file_exactly() {
        let path = shared_data_dir().join("checkerboards/opencv/left_intrinsics.yml");
        let info = load_intrinsics(&path).unwrap();
        assert_eq!(info.layout, IntrinsicsLayout::OpenCvFileStorage);
        let m = &info.model;
        assert_eq!([m.width, m.height], [640, 480]);
        // The file's digits parse to these doubles exactly.
        assert_eq!(m.fx, 5.3591573396163199e+02);
        assert_eq!(m.fy, 5.3591573396163199e+02);
        assert_eq!(m.cx, 3.4228315473308373e+02);
        assert_eq!(m.cy, 2.3557082909788173e+02);
        assert_eq!(m.skew, 0.0);
        assert_eq!(
            *m.distortion(),
            Distortion::PlumbBob {
                k1: -2.6637260909660682e-01,
                k2: -3.8588898922304653e-02,
                p1: 1.7831947042852964e-03,
                p2: -2.8122100441115472e-04,
                k3: 2.3839153080878486e-01,
            }
        );
        let ext = load_opencv_matrix(&path, "extrinsic_parameters").unwrap();
        assert_eq!((ext.rows, ext.cols), (13, 6));
        assert_eq!(ext.get(0, 0), Some(1.6866673097722978e-01));
        assert_eq!(ext.get(12, 5), Some(3.1243767202759759e-01));
        assert_eq!(ext.get(13, 0), None);
    }

    #[test]
    fn reads_the_acfr_flat_fisheye_file_exactly() {
        let path = shared_data_dir().join("checkerboards/acfr_fisheye/camera_info.yaml");
        let info = load_intrinsics(&path).unwrap();
        assert_eq!(info.layout, IntrinsicsLayout::Flat);
        let m = &info.model;
        assert_eq!([m.width, m.height], [1920, 1208]);
        assert_eq!(
            [m.fx, m.fy, m.cx, m.cy, m.skew],
            [1176.93, 1177.72, 962.275, 612.725, 0.0]
        );
        assert_eq!(
            *m.distortion(),
            Distortion::Equidistant {
                k1: -0.0540096,
                k2: -0.0784275,
                k3: 0.0959641,
                k4: -0.0515253
            }
        );
    }

    #[test]
    fn reads_ros_camera_info() {
        let info = parse_intrinsics(ROS_CAMERA_INFO, "camera.yaml").unwrap();
        assert_eq!(info.layout, IntrinsicsLayout::RosCameraInfo);
        assert_eq!(info.camera_name.as_deref(), Some("front_wide"));
        assert_eq!(info.rectification.unwrap()[1], [0.0, 1.0, 0.0]);
        assert_eq!(info.projection.unwrap()[1], [0.0, 500.0, 400.0, 0.0]);
        assert_eq!(
            info.model.distortion().coefficients(),
            vec![1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09]
        );
        assert_eq!(info.model.distortion().ros_name(), "rational_polynomial");
        // The other model names, and `fisheye` as `equidistant`.
        for (name, coeffs, want) in [
            (
                "plumb_bob",
                "[0.1, 0.01, 0.001, 0.002, 0.0003]",
                "plumb_bob",
            ),
            ("equidistant", "[0.1, 0.01, 0.001, 0.0001]", "equidistant"),
            ("fisheye", "[0.1, 0.01, 0.001, 0.0001]", "equidistant"),
        ] {
            let n = coeffs.split(',').count();
            let text = ROS_CAMERA_INFO
                .replace("rational_polynomial", name)
                .replace("cols: 8", &format!("cols: {n}"))
                .replace("[1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09]", coeffs);
            let info = parse_intrinsics(&text, "camera.yaml").unwrap();
            assert_eq!(info.model.distortion().ros_name(), want);
            assert_eq!(info.model.distortion().coefficients().len(), n);
        }
    }

    #[test]
    fn opencv_coefficient_counts() {
        let opencv = |d: &str, n: usize| {
            format!(
                "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\ndistortion_coefficients: !!opencv-matrix\n   rows: {n}\n   cols: 1\n   dt: d\n   data: [ {d} ]\n"
            )
        };
        let ok = |d: &str, n: usize| {
            parse_intrinsics(&opencv(d, n), "x.yml").map(|i| i.model.distortion().coefficients())
        };
        assert_eq!(
            ok("-0.1, 0.01, 0.001, 0.002", 4).unwrap(),
            vec![-0.1, 0.01, 0.001, 0.002, 0.0]
        );
        assert_eq!(ok("-0.1, 0.01, 0.001, 0.002, 0.5", 5).unwrap().len(), 5);
        assert_eq!(
            ok("1, 2, 3, 4, 5, 6, 7, 8", 8).unwrap(),
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
        );
        assert_eq!(
            ok("1, 2, 3, 4, 5, 6, 7, 8, 0, 0, 0, 0", 12).unwrap().len(),
            8
        );
        assert_eq!(
            ok("1, 2, 3, 4, 5, 6, 7, 8, 0, 0, 0, 0, 0, 0", 14)
                .unwrap()
                .len(),
            8
        );
        let err = ok("1, 2, 3, 4, 5, 6, 7, 8, 0, 0.1, 0, 0, 0, 0.2", 14)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("x.yml") && err.contains("distortion_coefficients.data"),
            "{err}"
        );
        assert!(err.contains("s2, tau_y"), "{err}");
        let err = ok("1, 2, 3", 3).unwrap_err().to_string();
        assert!(
            err.contains("4, 5, 8, 12 or 14") && err.contains("3 coefficients"),
            "{err}"
        );
        // A distortion_model key overrides the count rule (fisheye saved from cv::fisheye).
        let fish = opencv("0.1, 0.01, 0.001, 0.0001", 4) + "distortion_model: fisheye\n";
        let info = parse_intrinsics(&fish, "x.yml").unwrap();
        assert_eq!(info.model.distortion().ros_name(), "equidistant");
    }

    /// Each malformed file is refused with an error naming the file and the field.
    #[test]
    fn malformed_files_name_the_field() {
        let cases: Vec<(String, &str, &str)> = vec![
            (ROS_CAMERA_INFO.replace("image_width: 1280\n", ""), "image_width", "missing"),
            (ROS_CAMERA_INFO.replace("image_height: 800", "image_height: -3"), "image_height", "positive integer"),
            (ROS_CAMERA_INFO.replace("distortion_model: rational_polynomial\n", ""), "distortion_model", "missing"),
            (ROS_CAMERA_INFO.replace("rational_polynomial", "kannala_brandt8"), "distortion_model", "not supported"),
            (ROS_CAMERA_INFO.replace("cols: 8", "cols: 7"), "distortion_coefficients.data", "7 numbers"),
            (ROS_CAMERA_INFO.replace("619.8", "\"abc\""), "camera_matrix.data[4]", "a number"),
            (ROS_CAMERA_INFO.replace("619.8", ".nan"), "camera_matrix.data[4]", "finite"),
            (ROS_CAMERA_INFO.replace("0, 0, 1]", "0, 0, 2]"), "camera_matrix.data[8]", "expected 1"),
            (ROS_CAMERA_INFO.replace("620.5", "-620.5"), "camera_matrix.data[0] (fx)", "positive"),
            (ROS_CAMERA_INFO.replace("  rows: 3\n  cols: 3\n  data: [620.5", "  rows: 2\n  cols: 3\n  data: [620.5"), "camera_matrix.rows", "expected 3"),
            (ROS_CAMERA_INFO.replace("cols: 4", "cols: 3"), "projection_matrix.cols", "expected 4"),
            ("width: 10\nheight: 10\ndistortion_model: fisheye\nD: [0, 0, 0]\nK: [1, 0, 5, 0, 1, 5, 0, 0, 1]\n".into(), "D", "4 coefficients"),
            ("width: 10\nheight: 10\ndistortion_model: fisheye\nD: [0, 0, 0, 0]\nK: [1, 0, 5, 0, 1, 5, 0, 0]\n".into(), "K", "9 numbers"),
            ("width: 10\ndistortion_model: fisheye\nD: [0, 0, 0, 0]\nK: [1, 0, 5, 0, 1, 5, 0, 0, 1]\n".into(), "height", "missing"),
            ("[1, 2, 3]\n".into(), "document root", "mapping"),
            ("image_width: [unclosed\n".into(), "x.yaml", "not valid YAML"),
            ("".into(), "x.yaml", "no YAML document"),
        ];
        for (text, field, expected) in cases {
            let err = parse_intrinsics(&text, "x.yaml")
                .expect_err(field)
                .to_string();
            assert!(err.contains("x.yaml"), "{err}");
            assert!(err.contains(field), "{field}: {err}");
            assert!(err.contains(expected), "{field}/{expected}: {err}");
        }
        let err = load_intrinsics(Path::new("/nonexistent/camera.yaml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/camera.yaml"), "{err}");
    }
}
