//! The live V4L2 source: the thin ioctl layer over the `v4l` crate (open, QUERYCAP, ENUM_*,
//! S_FMT, S_PARM, MMAP streaming, DQBUF). Negotiation, conversion, timestamp mapping, sequence
//! tracking, error classification and retry are the pure, unit-tested modules this calls.
//!
//! The `v4l` crate panics in a few places on data from the driver (a card name that is not
//! UTF-8, a colourspace enum value newer than the crate), and its stream's `Drop` panics when
//! STREAMOFF fails with anything but ENODEV. Calls that parse driver data are therefore run
//! under `catch_unwind` and reported as errors, and a stream whose STREAMOFF failed is leaked
//! instead of dropped (a bounded leak: one per reconnect).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::Duration;

use v4l::buffer::Type as BufType;
use v4l::frameinterval::FrameIntervalEnum;
use v4l::framesize::FrameSizeEnum;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture as _;

use crate::convert::{self, RawLayout};
use crate::device::{self, DeviceSelector, SequenceTracker, classify_io_error};
use crate::frame::{FourCc, Frame, FrameHeader};
use crate::negotiate::{self, AdvertisedFormat, Interval, Intervals, Mode, ModeRequest, Sizes};
use crate::retry::{RetryPolicy, is_disconnect, retry_with};
use crate::source::{
    FrameOptions, FrameSource, NextFrame, NextFrameInto, SourceCounters, SourceError,
};
use crate::timestamp::{BufferClock, Clocks, DequeueTiming, SystemClocks, TimestampMapper};

/// MMAP buffers to request: enough that a frame being converted does not stall the driver at
/// 30 fps, few enough to keep latency (and memory: 4 × 4.6 MB at 1920×1200 YUYV) low.
pub const DEFAULT_BUFFER_COUNT: u32 = 4;

/// Longest single wait passed to the driver; `v4l` converts the timeout to `i32` milliseconds and
/// panics on overflow, so longer waits are split.
const MAX_POLL_TIMEOUT: Duration = Duration::from_secs(3600);

/// Configuration of a live camera.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Config {
    /// Which device.
    pub device: DeviceSelector,
    /// Mode request (formats by preference, size, rate).
    pub mode: ModeRequest,
    /// Frame options (keep colour).
    pub options: FrameOptions,
    /// MMAP buffers.
    pub buffers: u32,
    /// Reconnect policy after an unplug.
    pub retry: RetryPolicy,
}

impl V4l2Config {
    /// Defaults for a device: any supported format, largest size, fastest rate.
    pub fn new(device: DeviceSelector) -> Self {
        Self {
            device,
            mode: ModeRequest::default(),
            options: FrameOptions::default(),
            buffers: DEFAULT_BUFFER_COUNT,
            retry: RetryPolicy::default(),
        }
    }
}

/// Runs a `v4l` call that may panic on unexpected driver data, as an error instead.
fn guarded<T>(
    device: &str,
    op: &'static str,
    f: impl FnOnce() -> std::io::Result<T>,
) -> Result<T, SourceError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(classify_io_error(device, op, e)),
        Err(_) => Err(SourceError::Io {
            device: device.to_string(),
            op,
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "the v4l crate could not parse the driver's answer",
            ),
        }),
    }
}

/// The `v4l` enumeration results as plain data for [`negotiate::negotiate`].
pub fn advertised_from_v4l(
    formats: &[(v4l::format::Description, Vec<v4l::framesize::FrameSize>)],
    intervals_for: &mut dyn FnMut(FourCc, u32, u32) -> Vec<v4l::frameinterval::FrameInterval>,
) -> Vec<AdvertisedFormat> {
    let to_interval = |f: v4l::Fraction| Interval {
        numerator: f.numerator,
        denominator: f.denominator,
    };
    let mut convert_intervals = |code: FourCc, w: u32, h: u32| -> Intervals {
        let list = intervals_for(code, w, h);
        if list.is_empty() {
            return Intervals::Unknown;
        }
        let mut discrete = Vec::new();
        for iv in list {
            match iv.interval {
                FrameIntervalEnum::Discrete(f) => discrete.push(to_interval(f)),
                FrameIntervalEnum::Stepwise(s) => {
                    return Intervals::Stepwise {
                        min: to_interval(s.min),
                        max: to_interval(s.max),
                        step: to_interval(s.step),
                    };
                }
            }
        }
        Intervals::Discrete(discrete)
    };
    formats
        .iter()
        .map(|(desc, sizes)| {
            let code = FourCc(desc.fourcc.repr);
            let mut discrete = Vec::new();
            let mut stepwise = None;
            for s in sizes {
                match &s.size {
                    FrameSizeEnum::Discrete(d) => discrete.push((
                        d.width,
                        d.height,
                        convert_intervals(code, d.width, d.height),
                    )),
                    FrameSizeEnum::Stepwise(st) => {
                        stepwise = Some(Sizes::Stepwise {
                            min_width: st.min_width,
                            max_width: st.max_width,
                            step_width: st.step_width.max(1),
                            min_height: st.min_height,
                            max_height: st.max_height,
                            step_height: st.step_height.max(1),
                            intervals: convert_intervals(code, st.max_width, st.max_height),
                        });
                    }
                }
            }
            AdvertisedFormat {
                fourcc: code,
                description: desc.description.clone(),
                sizes: stepwise.unwrap_or(Sizes::Discrete(discrete)),
            }
        })
        .collect()
}

/// An open, configured, streaming device.
struct Capture {
    // Field order matters: the stream (its mapped buffers) is dropped before the device.
    stream: Option<v4l::io::mmap::Stream<'static>>,
    _device: v4l::Device,
    path: PathBuf,
    card: String,
    mode: Mode,
    layout: RawLayout,
}

impl Drop for Capture {
    fn drop(&mut self) {
        if let Some(mut stream) = self.stream.take() {
            match stream.stop() {
                Ok(()) => drop(stream),
                Err(e) if e.raw_os_error() == Some(libc::ENODEV) => drop(stream),
                Err(e) => {
                    tracing::warn!(device = %self.path.display(), error = %e, "STREAMOFF failed; leaking the stream rather than panicking in v4l's Drop");
                    std::mem::forget(stream);
                }
            }
        }
    }
}

fn open_capture(path: &Path, config: &V4l2Config) -> Result<Capture, SourceError> {
    let name = path.display().to_string();
    if !path.exists() {
        return Err(SourceError::DeviceNotFound {
            device: name,
            detail: "no such device node".into(),
        });
    }
    let dev = guarded(&name, "open", || v4l::Device::with_path(path))?;
    let caps = guarded(&name, "VIDIOC_QUERYCAP", || dev.query_caps())?;
    let flags = caps.capabilities;
    if !flags.contains(v4l::capability::Flags::VIDEO_CAPTURE) {
        return Err(SourceError::NotCapture {
            device: name,
            detail: format!("{} ({}): {flags:?}", caps.card, caps.driver),
        });
    }
    if !flags.contains(v4l::capability::Flags::STREAMING) {
        return Err(SourceError::NotCapture {
            device: name,
            detail: "no streaming I/O (MMAP) support".into(),
        });
    }
    let descs = guarded(&name, "VIDIOC_ENUM_FMT", || dev.enum_formats())?;
    let mut formats = Vec::with_capacity(descs.len());
    for d in descs {
        // A format whose sizes cannot be enumerated is still listed (empty) for the error text.
        let sizes = guarded(&name, "VIDIOC_ENUM_FRAMESIZES", || {
            dev.enum_framesizes(d.fourcc)
        })
        .unwrap_or_default();
        formats.push((d, sizes));
    }
    let advertised = advertised_from_v4l(&formats, &mut |code, w, h| {
        guarded(&name, "VIDIOC_ENUM_FRAMEINTERVALS", || {
            dev.enum_frameintervals(v4l::FourCC { repr: code.0 }, w, h)
        })
        .unwrap_or_default()
    });
    let mode = negotiate::negotiate(&advertised, &config.mode).map_err(|source| {
        SourceError::Negotiate {
            device: name.clone(),
            source,
        }
    })?;
    let Some(code) = mode.format.fourcc() else {
        return Err(SourceError::FormatRejected {
            device: name,
            asked: mode.format.to_string(),
            got: "none".into(),
        });
    };
    let asked = v4l::Format::new(mode.width, mode.height, v4l::FourCC { repr: code.0 });
    let set = guarded(&name, "VIDIOC_S_FMT", || dev.set_format(&asked))?;
    if (set.width, set.height, set.fourcc.repr) != (mode.width, mode.height, code.0) {
        return Err(SourceError::FormatRejected {
            device: name,
            asked: format!("{} {}x{}", mode.format, mode.width, mode.height),
            got: format!("{} {}x{}", FourCc(set.fourcc.repr), set.width, set.height),
        });
    }
    if let Some(iv) = mode.interval {
        let params =
            v4l::video::capture::Parameters::new(v4l::Fraction::new(iv.numerator, iv.denominator));
        match guarded(&name, "VIDIOC_S_PARM", || dev.set_params(&params)) {
            Ok(p) => {
                tracing::info!(device = %name, interval = %format!("{}/{}", p.interval.numerator, p.interval.denominator), "frame interval set")
            }
            // Some drivers (GMSL, CSI) have no S_PARM; the sensor's own rate applies.
            Err(e) => {
                tracing::warn!(device = %name, error = %e, "could not set the frame interval")
            }
        }
    }
    let stream = guarded(&name, "VIDIOC_REQBUFS", || {
        v4l::io::mmap::Stream::with_buffers(&dev, BufType::VideoCapture, config.buffers.max(2))
    })?;
    let layout = RawLayout {
        width: mode.width,
        height: mode.height,
        bytes_per_line: set.stride,
    };
    tracing::info!(device = %name, card = %caps.card, format = %mode.format, width = mode.width, height = mode.height, stride = set.stride, "camera streaming");
    Ok(Capture {
        stream: Some(stream),
        _device: dev,
        path: path.to_path_buf(),
        card: caps.card,
        mode,
        layout,
    })
}

fn open_selected(config: &V4l2Config) -> Result<Capture, SourceError> {
    match &config.device {
        DeviceSelector::Path(p) => open_capture(p, config),
        DeviceSelector::Name(n) => {
            let candidates = device::match_name(
                &device::list_video_nodes(Path::new(device::SYSFS_VIDEO4LINUX)),
                n,
            )?;
            let mut last = None;
            for path in candidates {
                match open_capture(&path, config) {
                    Ok(c) => return Ok(c),
                    // The metadata node of a UVC camera shares its name: try the next node.
                    Err(e @ SourceError::NotCapture { .. }) => last = Some(e),
                    Err(e) => return Err(e),
                }
            }
            Err(last.unwrap_or_else(|| SourceError::DeviceNotFound {
                device: format!("\"{n}\""),
                detail: "no capture node".into(),
            }))
        }
    }
}

/// A live V4L2 camera.
pub struct V4l2Source {
    config: V4l2Config,
    capture: Option<Capture>,
    mapper: TimestampMapper,
    clocks: SystemClocks,
    sequence: SequenceTracker,
    counters: SourceCounters,
    description: String,
}

impl std::fmt::Debug for V4l2Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Source")
            .field("device", &self.description)
            .field("counters", &self.counters)
            .finish()
    }
}

impl V4l2Source {
    /// Opens, negotiates and starts streaming; errors name the device and what went wrong
    /// (missing, busy, permission, unsupported format with the list of modes it offers).
    pub fn open(config: V4l2Config) -> Result<Self, SourceError> {
        let capture = open_selected(&config)?;
        let description = describe_capture(&capture);
        Ok(Self {
            config,
            capture: Some(capture),
            mapper: TimestampMapper::default(),
            clocks: SystemClocks,
            sequence: SequenceTracker::default(),
            counters: SourceCounters::default(),
            description,
        })
    }

    /// The negotiated mode.
    pub fn mode(&self) -> Option<Mode> {
        self.capture.as_ref().map(|c| c.mode)
    }

    fn reconnect(&mut self, cause: String) -> Result<(), SourceError> {
        // Close the old stream and device first: the new node may reuse the path.
        self.capture = None;
        let config = &self.config;
        let result = retry_with(&config.retry, std::thread::sleep, |attempt| {
            open_selected(config).inspect_err(|e| {
                tracing::warn!(device = %config.device, attempt, error = %e, "camera reconnect failed");
            })
        });
        match result {
            Ok((c, attempt)) => {
                tracing::info!(device = %self.config.device, attempt, "camera reconnected");
                self.description = describe_capture(&c);
                self.capture = Some(c);
                self.sequence.restart();
                self.counters.reconnects += 1;
                Ok(())
            }
            Err((attempts, last)) => Err(SourceError::Disconnected {
                device: self.config.device.to_string(),
                attempts,
                last_error: last.map_or(cause, |e| e.to_string()),
            }),
        }
    }
}

/// A `timeval` in ns. `time_t` is i32 on 32-bit targets, so the conversions are not useless there.
#[allow(clippy::useless_conversion)]
fn timeval_ns(sec: libc::time_t, usec: libc::time_t) -> i64 {
    i64::from(sec)
        .saturating_mul(1_000_000_000)
        .saturating_add(i64::from(usec).saturating_mul(1000))
}

fn describe_capture(c: &Capture) -> String {
    let rate = c
        .mode
        .interval
        .and_then(Interval::fps)
        .map_or(String::new(), |f| format!(" @{f:.2}fps"));
    format!(
        "{} ({}) {} {}x{}{rate}",
        c.path.display(),
        c.card,
        c.mode.format,
        c.mode.width,
        c.mode.height
    )
}

impl V4l2Source {
    /// Dequeues one buffer and converts it into `grey` (and `rgb`), or says why not.
    fn capture_into(
        &mut self,
        timeout: Duration,
        grey: &mut [u8],
        rgb: Option<&mut [u8]>,
    ) -> Result<NextFrameInto, SourceError> {
        if self.capture.is_none() {
            self.reconnect("device closed".into())?;
        }
        let Some(cap) = self.capture.as_mut() else {
            return Err(SourceError::Disconnected {
                device: self.config.device.to_string(),
                attempts: 0,
                last_error: "no capture".into(),
            });
        };
        let Some(stream) = cap.stream.as_mut() else {
            return Err(SourceError::Disconnected {
                device: self.config.device.to_string(),
                attempts: 0,
                last_error: "no stream".into(),
            });
        };
        stream.set_timeout(timeout.min(MAX_POLL_TIMEOUT));
        let device = cap.path.display().to_string();
        let result = CaptureStream::next(stream);
        let (data, meta) = match result {
            Ok(v) => v,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                return Ok(NextFrameInto::TimedOut);
            }
            Err(e) if is_disconnect(&e) => {
                tracing::warn!(device = %device, error = %e, "camera lost; reconnecting");
                self.reconnect(e.to_string())?;
                return Ok(NextFrameInto::TimedOut);
            }
            Err(e) => return Err(classify_io_error(&device, "VIDIOC_DQBUF", e)),
        };
        let dequeue_mono_ns = self.clocks.monotonic_ns();
        let dequeue_real_ns = self.clocks.realtime_ns();
        let (sequence, dropped) = self.sequence.observe(meta.sequence);
        self.counters.dropped += dropped;
        let flags: u32 = meta.flags.into();
        if meta.flags.contains(v4l::buffer::Flags::ERROR) {
            // The driver says the buffer is corrupt: count it as dropped, deliver nothing.
            self.counters.dropped += 1;
            return Ok(NextFrameInto::TimedOut);
        }
        let (width, height) = (cap.mode.width, cap.mode.height);
        let n = width as usize * height as usize;
        let size_error = |plane, len, needed| SourceError::BufferSize {
            sequence,
            width,
            height,
            plane,
            len,
            needed,
        };
        if grey.len() != n {
            return Err(size_error("grey", grey.len(), n));
        }
        let rgb = rgb.filter(|_| cap.mode.format.has_colour());
        if let Some(rgb) = rgb.as_deref()
            && rgb.len() != 3 * n
        {
            return Err(size_error("rgb", rgb.len(), 3 * n));
        }
        let has_rgb = rgb.is_some();
        let used = data.get(..meta.bytesused as usize).unwrap_or(data);
        if let Err(source) = convert::convert(cap.mode.format, used, cap.layout, grey, rgb) {
            self.counters.decode_errors += 1;
            return Err(SourceError::Convert {
                device,
                sequence,
                source,
            });
        }
        let native_format = cap.mode.format;
        self.mapper.refresh(&self.clocks);
        let buffer_ns = timeval_ns(meta.timestamp.sec, meta.timestamp.usec);
        let (t_ns, timestamp_origin) = self.mapper.map(DequeueTiming {
            buffer_ns,
            clock: BufferClock::from_flags(flags),
            dequeue_mono_ns,
            dequeue_real_ns,
        });
        self.counters.timestamp_fallbacks = self.mapper.fallbacks;
        self.counters.frames += 1;
        Ok(NextFrameInto::Frame(FrameHeader {
            t_ns,
            sequence,
            width,
            height,
            has_rgb,
            native_format,
            timestamp_origin,
        }))
    }
}

impl FrameSource for V4l2Source {
    fn next_frame(&mut self, timeout: Duration) -> Result<NextFrame, SourceError> {
        if self.capture.is_none() {
            self.reconnect("device closed".into())?;
        }
        let Some((w, h)) = self.frame_size() else {
            return Ok(NextFrame::TimedOut);
        };
        let n = w as usize * h as usize;
        let mut grey = vec![0u8; n];
        let mut rgb = self.config.options.keep_colour.then(|| vec![0u8; 3 * n]);
        match self.capture_into(timeout, &mut grey, rgb.as_deref_mut())? {
            NextFrameInto::Frame(hd) => Ok(NextFrame::Frame(Frame {
                t_ns: hd.t_ns,
                sequence: hd.sequence,
                width: hd.width,
                height: hd.height,
                grey,
                rgb: rgb.filter(|_| hd.has_rgb),
                native_format: hd.native_format,
                timestamp_origin: hd.timestamp_origin,
            })),
            NextFrameInto::TimedOut => Ok(NextFrame::TimedOut),
            NextFrameInto::EndOfStream => Ok(NextFrame::EndOfStream),
        }
    }

    fn next_frame_into(
        &mut self,
        timeout: Duration,
        grey: &mut [u8],
        rgb: Option<&mut [u8]>,
    ) -> Result<NextFrameInto, SourceError> {
        self.capture_into(timeout, grey, rgb)
    }

    fn frame_size(&self) -> Option<(u32, u32)> {
        self.capture.as_ref().map(|c| (c.mode.width, c.mode.height))
    }

    fn counters(&self) -> SourceCounters {
        self.counters
    }

    fn describe(&self) -> String {
        self.description.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::PixelFormat;

    #[test]
    fn missing_device_is_reported_as_not_found() {
        let err = V4l2Source::open(V4l2Config::new(DeviceSelector::Path(
            "/dev/video-planecal-missing".into(),
        )))
        .unwrap_err();
        assert!(matches!(err, SourceError::DeviceNotFound { .. }), "{err}");
        assert!(
            err.to_string().contains("/dev/video-planecal-missing"),
            "{err}"
        );
    }

    #[test]
    fn a_non_v4l2_node_is_not_a_capture_device() {
        // /dev/null opens but does not answer VIDIOC_QUERYCAP (ENOTTY): the thin layer's real
        // ioctl path, without a camera.
        let err = V4l2Source::open(V4l2Config::new(DeviceSelector::Path("/dev/null".into())))
            .unwrap_err();
        assert!(matches!(err, SourceError::NotCapture { .. }), "{err}");
    }

    #[test]
    fn unknown_name_lists_what_is_there() {
        let err = V4l2Source::open(V4l2Config::new(DeviceSelector::Name(
            "No Such Camera 9000".into(),
        )))
        .unwrap_err();
        assert!(matches!(err, SourceError::DeviceNotFound { .. }), "{err}");
    }

    #[test]
    fn v4l_enumeration_converts_to_plain_data() {
        use v4l::framesize::{Discrete, FrameSize, Stepwise};
        let desc = |code: &[u8; 4], text: &str| v4l::format::Description {
            index: 0,
            typ: 1,
            flags: v4l::format::description::Flags::empty(),
            description: text.into(),
            fourcc: v4l::FourCC::new(code),
        };
        let formats = vec![
            (
                desc(b"YUYV", "YUYV 4:2:2"),
                vec![
                    FrameSize {
                        index: 0,
                        fourcc: v4l::FourCC::new(b"YUYV"),
                        typ: 1,
                        size: FrameSizeEnum::Discrete(Discrete {
                            width: 640,
                            height: 480,
                        }),
                    },
                    FrameSize {
                        index: 1,
                        fourcc: v4l::FourCC::new(b"YUYV"),
                        typ: 1,
                        size: FrameSizeEnum::Discrete(Discrete {
                            width: 1280,
                            height: 720,
                        }),
                    },
                ],
            ),
            (
                desc(b"GREY", "Grey"),
                vec![FrameSize {
                    index: 0,
                    fourcc: v4l::FourCC::new(b"GREY"),
                    typ: 3,
                    size: FrameSizeEnum::Stepwise(Stepwise {
                        min_width: 16,
                        max_width: 1920,
                        step_width: 0,
                        min_height: 16,
                        max_height: 1200,
                        step_height: 2,
                    }),
                }],
            ),
        ];
        let mut calls = Vec::new();
        let adv = advertised_from_v4l(&formats, &mut |code, w, h| {
            calls.push((code, w, h));
            if code == FourCc::new(b"YUYV") && w == 640 {
                vec![v4l::frameinterval::FrameInterval {
                    index: 0,
                    fourcc: v4l::FourCC::new(b"YUYV"),
                    width: w,
                    height: h,
                    typ: 1,
                    interval: FrameIntervalEnum::Discrete(v4l::Fraction::new(1, 30)),
                }]
            } else {
                vec![]
            }
        });
        assert_eq!(adv.len(), 2);
        assert_eq!(
            adv[0].sizes,
            Sizes::Discrete(vec![
                (
                    640,
                    480,
                    Intervals::Discrete(vec![Interval {
                        numerator: 1,
                        denominator: 30
                    }])
                ),
                (1280, 720, Intervals::Unknown),
            ])
        );
        assert!(matches!(
            adv[1].sizes,
            Sizes::Stepwise {
                step_width: 1,
                max_height: 1200,
                ..
            }
        ));
        assert_eq!(calls.len(), 3);
        let mode = negotiate::negotiate(
            &adv,
            &ModeRequest {
                formats: vec![],
                size: Some((640, 480)),
                fps: Some(30.0),
            },
        )
        .unwrap();
        assert_eq!(
            mode.format,
            PixelFormat::Grey,
            "GREY preferred over YUYV, stepwise size fits"
        );
    }
}
