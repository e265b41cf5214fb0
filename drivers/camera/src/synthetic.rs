//! A synthetic frame source: frames from a generator closure or from a list of in-memory images,
//! at given times. For tests and `planecal simulate`/`demo`, where the truth is known.

use std::collections::VecDeque;
use std::time::Duration;

use crate::frame::{Frame, PixelFormat, TimestampOrigin};
use crate::source::{FrameOptions, FrameSource, NextFrame, SourceCounters, SourceError};
use crate::still::StillImage;

/// Draws frame `index` at time `t_ns` into `grey` (`width * height`, zeroed) and, when colour is
/// kept, `rgb` (`3 * width * height`); returning `false` ends the stream early.
pub type Generator = Box<dyn FnMut(u64, u64, &mut [u8], Option<&mut [u8]>) -> bool + Send>;

enum Frames {
    Images(VecDeque<(u64, StillImage)>),
    Generated {
        width: u32,
        height: u32,
        times: VecDeque<u64>,
        draw: Generator,
    },
}

/// Frames from a generator or a list, delivered immediately, in order, then end of stream.
pub struct SyntheticSource {
    frames: Frames,
    options: FrameOptions,
    index: u64,
    last_t_ns: Option<u64>,
    counters: SourceCounters,
    ended: bool,
}

impl std::fmt::Debug for SyntheticSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SyntheticSource")
            .field("index", &self.index)
            .field("counters", &self.counters)
            .finish()
    }
}

fn check_times(times: impl Iterator<Item = u64>) -> Result<(), SourceError> {
    let mut last: Option<u64> = None;
    for (i, t) in times.enumerate() {
        if last.is_some_and(|l| t <= l) {
            return Err(SourceError::Synthetic {
                index: i as u64,
                detail: format!(
                    "time {t} ns is not after the previous frame's {} ns",
                    last.unwrap_or(0)
                ),
            });
        }
        last = Some(t);
    }
    Ok(())
}

impl SyntheticSource {
    /// Frames from in-memory images at the given times (strictly increasing).
    pub fn from_images(
        images: Vec<(u64, StillImage)>,
        options: FrameOptions,
    ) -> Result<Self, SourceError> {
        check_times(images.iter().map(|(t, _)| *t))?;
        for (i, (_, img)) in images.iter().enumerate() {
            let n = img.width as usize * img.height as usize;
            let rgb_ok = img.rgb.as_ref().is_none_or(|c| c.len() == 3 * n);
            if n == 0 || img.grey.len() != n || !rgb_ok {
                return Err(SourceError::Synthetic {
                    index: i as u64,
                    detail: format!(
                        "image {}x{} has {} grey bytes",
                        img.width,
                        img.height,
                        img.grey.len()
                    ),
                });
            }
        }
        Ok(Self::new(Frames::Images(images.into()), options))
    }

    /// `times.len()` frames of `width × height` drawn by `draw` at the given times (strictly
    /// increasing).
    pub fn from_generator(
        width: u32,
        height: u32,
        times: Vec<u64>,
        options: FrameOptions,
        draw: Generator,
    ) -> Result<Self, SourceError> {
        check_times(times.iter().copied())?;
        if width == 0
            || height == 0
            || u64::from(width) * u64::from(height) > crate::convert::MAX_IMAGE_PIXELS
        {
            return Err(SourceError::Synthetic {
                index: 0,
                detail: format!("bad size {width}x{height}"),
            });
        }
        Ok(Self::new(
            Frames::Generated {
                width,
                height,
                times: times.into(),
                draw,
            },
            options,
        ))
    }

    fn new(frames: Frames, options: FrameOptions) -> Self {
        Self {
            frames,
            options,
            index: 0,
            last_t_ns: None,
            counters: SourceCounters::default(),
            ended: false,
        }
    }
}

impl FrameSource for SyntheticSource {
    fn next_frame(&mut self, _timeout: Duration) -> Result<NextFrame, SourceError> {
        if self.ended {
            return Ok(NextFrame::EndOfStream);
        }
        let keep = self.options.keep_colour;
        let next = match &mut self.frames {
            Frames::Images(list) => list.pop_front().map(|(t_ns, img)| {
                let rgb = if keep { img.rgb } else { None };
                (t_ns, img.width, img.height, img.grey, rgb)
            }),
            Frames::Generated {
                width,
                height,
                times,
                draw,
            } => match times.pop_front() {
                None => None,
                Some(t_ns) => {
                    let n = *width as usize * *height as usize;
                    let mut grey = vec![0u8; n];
                    let mut rgb = keep.then(|| vec![0u8; 3 * n]);
                    if draw(self.index, t_ns, &mut grey, rgb.as_deref_mut()) {
                        Some((t_ns, *width, *height, grey, rgb))
                    } else {
                        None
                    }
                }
            },
        };
        let Some((t_ns, width, height, grey, rgb)) = next else {
            self.ended = true;
            return Ok(NextFrame::EndOfStream);
        };
        let frame = Frame {
            t_ns,
            sequence: self.index,
            width,
            height,
            grey,
            rgb,
            native_format: PixelFormat::Image,
            timestamp_origin: TimestampOrigin::Recorded,
        };
        self.index += 1;
        self.last_t_ns = Some(t_ns);
        self.counters.frames += 1;
        Ok(NextFrame::Frame(frame))
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        match &self.frames {
            Frames::Images(list) => format!("synthetic: {} images left", list.len()),
            Frames::Generated {
                width,
                height,
                times,
                ..
            } => {
                format!(
                    "synthetic generator {width}x{height}, {} frames left",
                    times.len()
                )
            }
        }
    }
}
