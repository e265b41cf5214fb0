//! The calibration board: its geometry (from `board.toml`, DESIGN.md) and, in submodules, finding it
//! in camera images.

pub mod detect;

use nalgebra::{Point2, Point3};
use serde::Deserialize;
use std::path::Path;

/// A planar checkerboard, in the board frame of the crate docs: inner corner (c, r) at (c·s, r·s, 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Board {
    /// Inner corners along board x (columns) and along board y (rows).
    pub inner_corners: [usize; 2],
    /// Edge length of one square, metres.
    pub square_m: f64,
    /// Physical extent in the board frame: xmin, ymin, xmax, ymax (metres). `None` for camera-only
    /// use; then the board is taken to end one square beyond the outer inner corners.
    pub outline_m: Option<[f64; 4]>,
}

/// Why a board definition was refused.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    #[error("reading board file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("board file {path}: {message}")]
    Parse { path: String, message: String },
    #[error("board file {path}: field `{field}`: {expected}")]
    Invalid {
        path: String,
        field: &'static str,
        expected: String,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BoardFile {
    board: BoardSection,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BoardSection {
    pattern: String,
    inner_corners: [i64; 2],
    square_m: f64,
    outline_m: Option<[f64; 4]>,
}

/// Largest inner-corner count per axis accepted; larger boards are almost certainly a typo.
const MAX_INNER_CORNERS_PER_AXIS: i64 = 64;

impl Board {
    /// Reads `board.toml`.
    pub fn from_file(path: &Path) -> Result<Self, BoardError> {
        let text = std::fs::read_to_string(path).map_err(|source| BoardError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses the text of a `board.toml`; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, BoardError> {
        let file: BoardFile = toml::from_str(text).map_err(|e| BoardError::Parse {
            path: origin.to_string(),
            message: e.message().to_string()
                + &e.span()
                    .map(|s| format!(" (at byte {})", s.start))
                    .unwrap_or_default(),
        })?;
        let b = file.board;
        let invalid = |field: &'static str, expected: &str| BoardError::Invalid {
            path: origin.to_string(),
            field,
            expected: expected.to_string(),
        };
        if b.pattern != "checkerboard" {
            return Err(invalid(
                "board.pattern",
                "\"checkerboard\" (the only pattern supported)",
            ));
        }
        let [c, r] = b.inner_corners;
        if !(2..=MAX_INNER_CORNERS_PER_AXIS).contains(&c)
            || !(2..=MAX_INNER_CORNERS_PER_AXIS).contains(&r)
        {
            return Err(invalid("board.inner_corners", "two integers in 2..=64"));
        }
        if !(b.square_m.is_finite() && b.square_m > 0.0 && b.square_m < 1.0) {
            return Err(invalid(
                "board.square_m",
                "a square size in metres, 0 < s < 1",
            ));
        }
        let (c, r) = (c as usize, r as usize);
        if let Some(o) = b.outline_m {
            let s = b.square_m;
            let ok = o.iter().all(|v| v.is_finite())
                && o[0] < 0.0
                && o[1] < 0.0
                && o[2] > (c - 1) as f64 * s
                && o[3] > (r - 1) as f64 * s;
            if !ok {
                return Err(invalid(
                    "board.outline_m",
                    "[xmin, ymin, xmax, ymax] in metres, enclosing every inner corner",
                ));
            }
        }
        Ok(Board {
            inner_corners: [c, r],
            square_m: b.square_m,
            outline_m: b.outline_m,
        })
    }

    /// Number of inner corners.
    pub fn corner_count(&self) -> usize {
        self.inner_corners[0] * self.inner_corners[1]
    }

    /// Position of inner corner (c, r) in the board frame.
    pub fn corner(&self, c: usize, r: usize) -> Point3<f64> {
        Point3::new(c as f64 * self.square_m, r as f64 * self.square_m, 0.0)
    }

    /// The physical outline (xmin, ymin, xmax, ymax), or one square beyond the outer inner corners.
    pub fn outline(&self) -> [f64; 4] {
        self.outline_m.unwrap_or_else(|| {
            let s = self.square_m;
            [
                -s,
                -s,
                self.inner_corners[0] as f64 * s,
                self.inner_corners[1] as f64 * s,
            ]
        })
    }

    /// The outline's corners in the board plane, counter-clockwise from (xmin, ymin).
    pub fn outline_polygon(&self) -> [Point2<f64>; 4] {
        let [x0, y0, x1, y1] = self.outline();
        [
            Point2::new(x0, y0),
            Point2::new(x1, y0),
            Point2::new(x1, y1),
            Point2::new(x0, y1),
        ]
    }

    /// Whether the square whose top-left corner is at (−s + i·s, −s + j·s) is black (DESIGN.md:
    /// black when i + j is even).
    pub fn square_is_black(i: i64, j: i64) -> bool {
        (i + j).rem_euclid(2) == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const A3: &str = r#"
[board]
pattern = "checkerboard"
inner_corners = [8, 5]
square_m = 0.040
outline_m = [-0.070, -0.0685, 0.350, 0.2285]
"#;

    #[test]
    fn parses_the_design_example() {
        let b = Board::from_toml_str(A3, "board.toml").unwrap();
        assert_eq!(b.inner_corners, [8, 5]);
        assert_eq!(b.corner_count(), 40);
        assert_eq!(b.corner(7, 4), Point3::new(7.0 * 0.04, 4.0 * 0.04, 0.0));
        let [x0, y0, x1, y1] = b.outline();
        assert!(((x1 - x0) - 0.420).abs() < 1e-12 && ((y1 - y0) - 0.297).abs() < 1e-12);
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (A3.replace("[8, 5]", "[8, 0]"), "board.inner_corners"),
            (A3.replace("0.040", "-0.04"), "board.square_m"),
            (A3.replace("-0.070", "0.070"), "board.outline_m"),
            (
                A3.replace("\"checkerboard\"", "\"charuco\""),
                "board.pattern",
            ),
        ];
        for (text, field) in cases {
            let err = Board::from_toml_str(&text, "b.toml")
                .unwrap_err()
                .to_string();
            assert!(err.contains(field) && err.contains("b.toml"), "{err}");
        }
        let err =
            Board::from_toml_str("[board]\npattern = \"checkerboard\"\n", "b.toml").unwrap_err();
        assert!(err.to_string().contains("inner_corners"), "{err}");
    }

    #[test]
    fn outline_defaults_to_one_square_margin() {
        let b = Board::from_toml_str(
            &A3.replace("outline_m = [-0.070, -0.0685, 0.350, 0.2285]\n", ""),
            "b",
        )
        .unwrap();
        assert_eq!(b.outline(), [-0.04, -0.04, 0.32, 0.2]);
    }
}
