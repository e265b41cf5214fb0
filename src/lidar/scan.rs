//! The organised scan the extractor reads: destaggered grids, independent of the driver crate.

use super::LidarError;

/// One LiDAR scan as an organised range image, borrowed from whoever owns the buffers (the driver,
/// an IPC sample, the simulator).
///
/// All grids are `height × width`, row-major (`index = row · width + col`), **destaggered** (a
/// column is one azimuth). Row 0 is the highest beam, as the Ouster SDK orders them. The Ouster model
/// `xyz = range · beam_dir + beam_origin` holds per pixel; `xyz` is given too so the extractor does
/// not recompute it.
#[derive(Debug, Clone, Copy)]
pub struct ScanView<'a> {
    /// Beams (rows).
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Range per pixel, metres; 0 = no return.
    pub range_m: &'a [f32],
    /// Point per pixel in the Ouster sensor frame, metres (meaningless where range is 0).
    pub xyz_m: &'a [[f32; 3]],
    /// Unit beam direction per pixel, sensor frame.
    pub beam_dir: &'a [[f32; 3]],
    /// Beam origin per pixel, sensor frame, metres.
    pub beam_origin_m: &'a [[f32; 3]],
    /// Calibrated reflectivity per pixel, if the profile has it.
    pub reflectivity: Option<&'a [u16]>,
    /// Time of each measurement block, ns (the sensor's column timestamps, indexed by measurement
    /// id). A destaggered pixel of column `c` was measured within a few columns' time of block `c`
    /// (the row's pixel shift); the extractor uses these times only to date the board.
    pub column_time_ns: &'a [u64],
}

impl ScanView<'_> {
    /// Checks that every grid has `height · width` entries and the time row `width`.
    pub fn validate(&self) -> Result<(), LidarError> {
        let n = self
            .height
            .checked_mul(self.width)
            .ok_or(LidarError::BadShape {
                field: "height×width",
                len: usize::MAX,
                expected: 0,
            })?;
        // Pixel indices are kept as u32 (region lists, inliers).
        if n > u32::MAX as usize {
            return Err(LidarError::BadShape {
                field: "height×width",
                len: n,
                expected: u32::MAX as usize,
            });
        }
        if self.height < 2 || self.width < 2 {
            return Err(LidarError::BadShape {
                field: "height×width",
                len: n,
                expected: 4,
            });
        }
        let check = |field: &'static str, len: usize, expected: usize| {
            if len == expected {
                Ok(())
            } else {
                Err(LidarError::BadShape {
                    field,
                    len,
                    expected,
                })
            }
        };
        check("range_m", self.range_m.len(), n)?;
        check("xyz_m", self.xyz_m.len(), n)?;
        check("beam_dir", self.beam_dir.len(), n)?;
        check("beam_origin_m", self.beam_origin_m.len(), n)?;
        if let Some(r) = self.reflectivity {
            check("reflectivity", r.len(), n)?;
        }
        check("column_time_ns", self.column_time_ns.len(), self.width)?;
        Ok(())
    }
}

/// An owned scan (the simulator's output, a test fixture); [`Scan::view`] borrows it.
#[derive(Debug, Clone, Default)]
pub struct Scan {
    /// Beams (rows).
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// See [`ScanView::range_m`].
    pub range_m: Vec<f32>,
    /// See [`ScanView::xyz_m`].
    pub xyz_m: Vec<[f32; 3]>,
    /// See [`ScanView::beam_dir`].
    pub beam_dir: Vec<[f32; 3]>,
    /// See [`ScanView::beam_origin_m`].
    pub beam_origin_m: Vec<[f32; 3]>,
    /// See [`ScanView::reflectivity`].
    pub reflectivity: Option<Vec<u16>>,
    /// See [`ScanView::column_time_ns`].
    pub column_time_ns: Vec<u64>,
}

impl Scan {
    /// Borrows the scan as the view the extractor reads.
    pub fn view(&self) -> ScanView<'_> {
        ScanView {
            height: self.height,
            width: self.width,
            range_m: &self.range_m,
            xyz_m: &self.xyz_m,
            beam_dir: &self.beam_dir,
            beam_origin_m: &self.beam_origin_m,
            reflectivity: self.reflectivity.as_deref(),
            column_time_ns: &self.column_time_ns,
        }
    }
}
