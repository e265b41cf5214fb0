//! Frame-directory replay (DESIGN.md recording layout): `<recording>/camera/<t_ns>.png|.jpg|.jpeg|.pgm`,
//! `t_ns` the capture time in ns since the unix epoch, delivered in time order.
//!
//! Files with other names are skipped and counted (one warning lists how many and an example);
//! a corrupt frame is an error naming the file, and the next call continues with the next file,
//! so the caller decides whether to skip or stop. Frames are delivered as fast as they are asked
//! for; pacing to the recorded times is the caller's business (it knows the other sensor's clock).

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::frame::{Frame, PixelFormat, TimestampOrigin};
use crate::pgm::borrow_pgm;
use crate::source::{FrameOptions, FrameSource, NextFrame, SourceCounters, SourceError};
use crate::still::{StillError, StillFormat, decode_still};
use std::io::Read;

/// The frame directory's name inside a recording.
pub const CAMERA_DIR: &str = "camera";

/// Longest decimal `u64` (18446744073709551615).
const MAX_U64_DIGITS: usize = 20;

/// The capture time and format from a frame file name, or `None` if it is not
/// `<t_ns>.<png|jpg|jpeg|pgm>` with `t_ns` plain decimal digits (no sign, no leading zero except
/// "0" itself, at most `u64::MAX`).
pub fn parse_frame_name(name: &str) -> Option<(u64, StillFormat)> {
    let (stem, ext) = name.rsplit_once('.')?;
    let format = StillFormat::from_extension(ext)?;
    let canonical = !stem.is_empty()
        && stem.len() <= MAX_U64_DIGITS
        && stem.bytes().all(|b| b.is_ascii_digit())
        && (stem == "0" || !stem.starts_with('0'));
    if !canonical {
        return None;
    }
    stem.parse::<u64>().ok().map(|t| (t, format))
}

/// One frame file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameFile {
    /// Capture time (ns since the unix epoch).
    pub t_ns: u64,
    /// The file.
    pub path: PathBuf,
    /// Its format.
    pub format: StillFormat,
}

/// The frame files of a directory, sorted by time, and the entries that are not frame files.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct FrameListing {
    /// Frame files, strictly increasing `t_ns`.
    pub frames: Vec<FrameFile>,
    /// Entries skipped (other names, subdirectories).
    pub skipped: Vec<PathBuf>,
}

/// Lists a frame directory. Two files with the same `t_ns` (e.g. `5.png` and `5.jpg`) are an
/// error: which one is the frame is not knowable.
pub fn list_frames(dir: &Path) -> Result<FrameListing, SourceError> {
    let dir_err = |source| SourceError::Directory {
        path: dir.to_path_buf(),
        source,
    };
    let mut listing = FrameListing::default();
    for entry in std::fs::read_dir(dir).map_err(dir_err)? {
        let entry = entry.map_err(dir_err)?;
        let path = entry.path();
        let is_file = entry.file_type().map_err(dir_err)?.is_file()
            || std::fs::metadata(&path).is_ok_and(|m| m.is_file());
        let parsed = entry.file_name().to_str().and_then(parse_frame_name);
        match (is_file, parsed) {
            (true, Some((t_ns, format))) => listing.frames.push(FrameFile { t_ns, path, format }),
            _ => listing.skipped.push(path),
        }
    }
    listing
        .frames
        .sort_by(|a, b| a.t_ns.cmp(&b.t_ns).then_with(|| a.path.cmp(&b.path)));
    listing.skipped.sort();
    for pair in listing.frames.windows(2) {
        if let [a, b] = pair
            && a.t_ns == b.t_ns
        {
            return Err(SourceError::Directory {
                path: dir.to_path_buf(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!(
                        "two frames with time {} ns: {} and {}",
                        a.t_ns,
                        a.path.display(),
                        b.path.display()
                    ),
                ),
            });
        }
    }
    Ok(listing)
}

/// Replays a frame directory.
#[derive(Debug)]
pub struct ReplaySource {
    dir: PathBuf,
    frames: Vec<FrameFile>,
    next: usize,
    options: FrameOptions,
    counters: SourceCounters,
    /// The last frame file's bytes, reused from frame to frame (see [`ReplaySource::next_frame_ref`]).
    file_buf: Vec<u8>,
    /// The last decoded frame's grey plane, when it could not be borrowed from `file_buf`.
    decoded: Vec<u8>,
}

/// A frame whose grey plane is borrowed from the source's buffers, valid until the next call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameRef<'a> {
    /// Capture time (ns since the unix epoch).
    pub t_ns: u64,
    /// Index of the frame in the directory.
    pub sequence: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// 8-bit grey, row-major, tightly packed.
    pub grey: &'a [u8],
}

impl ReplaySource {
    /// Replays the frame directory `dir` (the `camera/` folder itself).
    pub fn open(dir: &Path, options: FrameOptions) -> Result<Self, SourceError> {
        let listing = list_frames(dir)?;
        if let Some(example) = listing.skipped.first() {
            tracing::warn!(
                dir = %dir.display(),
                skipped = listing.skipped.len(),
                example = %example.display(),
                "frame directory: skipping entries not named <t_ns>.png|.jpg|.jpeg|.pgm"
            );
        }
        let counters = SourceCounters {
            skipped_files: listing.skipped.len() as u64,
            ..SourceCounters::default()
        };
        tracing::info!(dir = %dir.display(), frames = listing.frames.len(), "replaying camera frames");
        Ok(Self {
            dir: dir.to_path_buf(),
            frames: listing.frames,
            next: 0,
            options,
            counters,
            file_buf: Vec::new(),
            decoded: Vec::new(),
        })
    }

    /// Replays `<recording>/camera/`.
    pub fn open_recording(recording: &Path, options: FrameOptions) -> Result<Self, SourceError> {
        Self::open(&recording.join(CAMERA_DIR), options)
    }

    /// The frame files still to come and already delivered, in time order.
    pub fn frame_files(&self) -> &[FrameFile] {
        &self.frames
    }

    /// The next frame's grey plane without allocating per frame: the file is read into a buffer
    /// kept from the last frame, and an 8-bit PGM's samples are handed out from it as they are
    /// (a 1280×800 frame at 30 fps otherwise costs two fresh megabyte buffers a frame, whose page
    /// faults were most of the camera driver's CPU). Other formats are decoded as by
    /// [`FrameSource::next_frame`]; no colour plane is kept. `Ok(None)` at the end; an error
    /// names the file, and the next call continues with the next one.
    pub fn next_frame_ref(&mut self) -> Result<Option<FrameRef<'_>>, SourceError> {
        let Some(file) = self.frames.get(self.next) else {
            return Ok(None);
        };
        let sequence = self.next as u64;
        self.next += 1;
        let fail = |counters: &mut SourceCounters, source: StillError| {
            counters.decode_errors += 1;
            SourceError::File {
                path: file.path.clone(),
                source,
            }
        };
        self.file_buf.clear();
        if let Err(e) =
            std::fs::File::open(&file.path).and_then(|mut f| f.read_to_end(&mut self.file_buf))
        {
            return Err(fail(&mut self.counters, StillError::from(e)));
        }
        let decoded = &mut self.decoded;
        let mut decode = |data: &[u8]| -> Result<(u32, u32), StillError> {
            let img = decode_still(file.format, data, false)?;
            *decoded = img.grey;
            Ok((img.width, img.height))
        };
        let (width, height, grey) = match file.format {
            StillFormat::Pgm => match borrow_pgm(&self.file_buf) {
                Ok(Some(p)) => (p.width, p.height, p.grey),
                // A maxval other than 255: scaled by the full parser.
                Ok(None) => match decode(&self.file_buf) {
                    Ok((w, h)) => (w, h, self.decoded.as_slice()),
                    Err(e) => return Err(fail(&mut self.counters, e)),
                },
                Err(e) => return Err(fail(&mut self.counters, StillError::from(e))),
            },
            StillFormat::Jpeg | StillFormat::Png => match decode(&self.file_buf) {
                Ok((w, h)) => (w, h, self.decoded.as_slice()),
                Err(e) => return Err(fail(&mut self.counters, e)),
            },
        };
        self.counters.frames += 1;
        Ok(Some(FrameRef {
            t_ns: file.t_ns,
            sequence,
            width,
            height,
            grey,
        }))
    }
}

impl FrameSource for ReplaySource {
    fn next_frame(&mut self, _timeout: Duration) -> Result<NextFrame, SourceError> {
        let Some(file) = self.frames.get(self.next) else {
            return Ok(NextFrame::EndOfStream);
        };
        let sequence = self.next as u64;
        self.next += 1;
        let decoded = std::fs::read(&file.path)
            .map_err(crate::still::StillError::from)
            .and_then(|data| decode_still(file.format, &data, self.options.keep_colour));
        let img = match decoded {
            Ok(img) => img,
            Err(source) => {
                self.counters.decode_errors += 1;
                return Err(SourceError::File {
                    path: file.path.clone(),
                    source,
                });
            }
        };
        self.counters.frames += 1;
        Ok(NextFrame::Frame(Frame {
            t_ns: file.t_ns,
            sequence,
            width: img.width,
            height: img.height,
            grey: img.grey,
            rgb: img.rgb,
            native_format: PixelFormat::Image,
            timestamp_origin: TimestampOrigin::Recorded,
        }))
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        format!(
            "replay {} ({} frames, {} delivered)",
            self.dir.display(),
            self.frames.len(),
            self.next
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_names_parse_strictly() {
        assert_eq!(
            parse_frame_name("1700000000123456789.png"),
            Some((1_700_000_000_123_456_789, StillFormat::Png))
        );
        assert_eq!(parse_frame_name("5.JPG"), Some((5, StillFormat::Jpeg)));
        assert_eq!(parse_frame_name("5.jpeg"), Some((5, StillFormat::Jpeg)));
        assert_eq!(parse_frame_name("0.pgm"), Some((0, StillFormat::Pgm)));
        assert_eq!(
            parse_frame_name("18446744073709551615.png"),
            Some((u64::MAX, StillFormat::Png))
        );
        for bad in [
            "18446744073709551616.png",
            "-5.png",
            "+5.png",
            "05.png",
            "5.5.png",
            "5.bmp",
            "5",
            ".png",
            "frame_5.png",
            "5 .png",
            " 5.png",
            "5.png~",
            "١٢٣.png",
            "",
        ] {
            assert_eq!(parse_frame_name(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn listing_sorts_numerically_and_skips_others() {
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "100.pgm",
            "20.pgm",
            "3.pgm",
            "notes.txt",
            "007.pgm",
            ".hidden",
        ] {
            std::fs::write(dir.path().join(name), crate::pgm::write_pgm(1, 1, &[1])).unwrap();
        }
        std::fs::create_dir(dir.path().join("42.png")).unwrap();
        let l = list_frames(dir.path()).unwrap();
        let times: Vec<u64> = l.frames.iter().map(|f| f.t_ns).collect();
        assert_eq!(times, [3, 20, 100]);
        assert_eq!(l.skipped.len(), 4);
        std::fs::write(dir.path().join("20.png"), b"x").unwrap();
        let err = list_frames(dir.path()).unwrap_err().to_string();
        assert!(err.contains("two frames with time 20 ns"), "{err}");
        assert!(matches!(
            list_frames(&dir.path().join("missing")),
            Err(SourceError::Directory { .. })
        ));
    }
}
