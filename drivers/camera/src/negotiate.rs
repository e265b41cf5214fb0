//! Choosing a capture mode from what the device advertises (`VIDIOC_ENUM_FMT`,
//! `VIDIOC_ENUM_FRAMESIZES`, `VIDIOC_ENUM_FRAMEINTERVALS`, as plain data) and what the config asks.
//!
//! Rules: the size must match exactly when given (the intrinsics belong to one resolution); when
//! not given, the largest. The rate is the advertised one closest to the request within
//! [`FPS_TOLERANCE_REL`] when given, else the fastest. Formats are tried in the preference order
//! (the config's list, or [`PixelFormat::V4L2_DEFAULT_PREFERENCE`]), and only those the driver
//! converts. A failure lists what the device offers.

use std::fmt;

use crate::frame::{FourCc, PixelFormat};

/// How far the achieved frame rate may be from the requested one (relative). UVC cameras
/// advertise e.g. 333333 × 100 ns for "30 fps" (30.0003); 2% covers every such rounding while
/// still rejecting 25 for 30.
pub const FPS_TOLERANCE_REL: f64 = 0.02;

/// A frame interval in seconds, `numerator / denominator`, as V4L2 gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interval {
    /// Seconds numerator.
    pub numerator: u32,
    /// Seconds denominator.
    pub denominator: u32,
}

impl Interval {
    /// The rate in frames per second; `None` for a zero numerator or denominator.
    pub fn fps(self) -> Option<f64> {
        (self.numerator != 0 && self.denominator != 0)
            .then(|| f64::from(self.denominator) / f64::from(self.numerator))
    }
}

/// The intervals advertised for one size.
#[derive(Debug, Clone, PartialEq)]
pub enum Intervals {
    /// A list (`V4L2_FRMIVAL_TYPE_DISCRETE`).
    Discrete(Vec<Interval>),
    /// A range (`V4L2_FRMIVAL_TYPE_STEPWISE`, or `CONTINUOUS` with step 1/…), in seconds.
    Stepwise {
        /// Shortest interval (fastest rate).
        min: Interval,
        /// Longest interval.
        max: Interval,
        /// Step.
        step: Interval,
    },
    /// The driver does not enumerate intervals (some GMSL drivers): the rate is whatever the
    /// sensor is configured to.
    Unknown,
}

/// The sizes advertised for one pixel format.
#[derive(Debug, Clone, PartialEq)]
pub enum Sizes {
    /// A list of (width, height, intervals) (`V4L2_FRMSIZE_TYPE_DISCRETE`).
    Discrete(Vec<(u32, u32, Intervals)>),
    /// A range (`V4L2_FRMSIZE_TYPE_STEPWISE` / `CONTINUOUS`); the intervals are those the
    /// driver gives for the chosen size, supplied by `intervals_for`.
    Stepwise {
        /// Minimum width.
        min_width: u32,
        /// Maximum width.
        max_width: u32,
        /// Width step (≥ 1).
        step_width: u32,
        /// Minimum height.
        min_height: u32,
        /// Maximum height.
        max_height: u32,
        /// Height step (≥ 1).
        step_height: u32,
        /// Intervals (V4L2 enumerates them per size; drivers with stepwise sizes give the same
        /// range for every size in practice).
        intervals: Intervals,
    },
}

/// One advertised pixel format and its sizes.
#[derive(Debug, Clone, PartialEq)]
pub struct AdvertisedFormat {
    /// The fourcc.
    pub fourcc: FourCc,
    /// The driver's description ("YUYV 4:2:2").
    pub description: String,
    /// The sizes.
    pub sizes: Sizes,
}

/// What the config asks for.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModeRequest {
    /// Formats in order of preference; empty = [`PixelFormat::V4L2_DEFAULT_PREFERENCE`].
    pub formats: Vec<PixelFormat>,
    /// Width and height in pixels; `None` = the largest the format offers.
    pub size: Option<(u32, u32)>,
    /// Frames per second; `None` = the fastest for the size.
    pub fps: Option<f64>,
}

/// The chosen mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mode {
    /// Pixel format.
    pub format: PixelFormat,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Frame interval to request; `None` when the driver enumerates none (leave it unset).
    pub interval: Option<Interval>,
}

/// Why no mode fits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NegotiateError {
    /// The device advertises no format the driver can convert.
    #[error("the device offers no supported pixel format; it offers: {offered}")]
    NoSupportedFormat {
        /// What the device offers, human readable.
        offered: OfferList,
    },
    /// Supported formats exist but none has the requested size and rate.
    #[error("no mode of {requested} among the preferred formats; the device offers: {offered}")]
    NoMatchingMode {
        /// The request, human readable.
        requested: String,
        /// What the device offers, human readable.
        offered: OfferList,
    },
}

/// The device's advertised modes, formatted for an error message.
#[derive(Debug, Clone, PartialEq)]
pub struct OfferList(pub Vec<AdvertisedFormat>);

impl fmt::Display for OfferList {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return write!(f, "nothing");
        }
        for (i, fmt_) in self.0.iter().enumerate() {
            if i > 0 {
                write!(f, "; ")?;
            }
            write!(f, "{} ({}):", fmt_.fourcc, fmt_.description)?;
            match &fmt_.sizes {
                Sizes::Discrete(list) => {
                    for (w, h, iv) in list {
                        write!(f, " {w}x{h}@{}", describe_intervals(iv))?;
                    }
                }
                Sizes::Stepwise {
                    min_width,
                    max_width,
                    step_width,
                    min_height,
                    max_height,
                    step_height,
                    intervals,
                } => {
                    write!(
                        f,
                        " {min_width}..{max_width} step {step_width} x {min_height}..{max_height} step {step_height} @{}",
                        describe_intervals(intervals)
                    )?;
                }
            }
        }
        Ok(())
    }
}

fn describe_intervals(iv: &Intervals) -> String {
    let fps = |i: &Interval| {
        i.fps().map_or("?".to_string(), |f| {
            format!("{f:.3}")
                .trim_end_matches('0')
                .trim_end_matches('.')
                .to_string()
        })
    };
    match iv {
        Intervals::Discrete(list) => {
            let v: Vec<String> = list.iter().map(fps).collect();
            format!("{{{}}}fps", v.join(","))
        }
        Intervals::Stepwise { min, max, .. } => format!("{}..{}fps", fps(max), fps(min)),
        Intervals::Unknown => "?fps".to_string(),
    }
}

fn step_fits(v: u32, min: u32, max: u32, step: u32) -> bool {
    v >= min && v <= max && (v - min).is_multiple_of(step.max(1))
}

/// The interval for a requested rate (or the fastest) among the advertised ones.
fn choose_interval(iv: &Intervals, fps: Option<f64>) -> Option<Option<Interval>> {
    let within = |candidate: f64, want: f64| (candidate - want).abs() <= FPS_TOLERANCE_REL * want;
    match iv {
        Intervals::Unknown => Some(None),
        Intervals::Discrete(list) => {
            let valid = list.iter().filter_map(|i| i.fps().map(|f| (*i, f)));
            let best = match fps {
                Some(want) => valid
                    .filter(|&(_, f)| within(f, want))
                    .min_by(|a, b| (a.1 - want).abs().total_cmp(&(b.1 - want).abs())),
                None => valid.max_by(|a, b| a.1.total_cmp(&b.1)),
            };
            best.map(|(i, _)| Some(i))
        }
        Intervals::Stepwise { min, max, .. } => {
            let (fast, slow) = (min.fps()?, max.fps()?);
            let Some(want) = fps else {
                return Some(Some(*min));
            };
            // Ask for the wanted interval in microseconds; the driver rounds it to its step (S_PARM
            // returns what it set, which the V4L2 source logs).
            if want > fast * (1.0 + FPS_TOLERANCE_REL) || want < slow * (1.0 - FPS_TOLERANCE_REL) {
                return None;
            }
            let den = 1_000_000u32;
            let num = ((f64::from(den) / want).round() as u32).max(1);
            let candidate = Interval {
                numerator: num,
                denominator: den,
            };
            candidate
                .fps()
                .filter(|&f| within(f, want))
                .map(|_| Some(candidate))
        }
    }
}

/// Picks the mode, or says why none fits and what the device offers.
pub fn negotiate(
    advertised: &[AdvertisedFormat],
    request: &ModeRequest,
) -> Result<Mode, NegotiateError> {
    let offered = || OfferList(advertised.to_vec());
    let preference: &[PixelFormat] = if request.formats.is_empty() {
        &PixelFormat::V4L2_DEFAULT_PREFERENCE
    } else {
        &request.formats
    };
    let supported: Vec<(PixelFormat, &AdvertisedFormat)> = preference
        .iter()
        .filter_map(|&pf| {
            advertised
                .iter()
                .find(|a| PixelFormat::from_fourcc(a.fourcc) == Some(pf))
                .map(|a| (pf, a))
        })
        .collect();
    if supported.is_empty() {
        let any_convertible = advertised
            .iter()
            .any(|a| PixelFormat::from_fourcc(a.fourcc).is_some());
        if !any_convertible {
            return Err(NegotiateError::NoSupportedFormat { offered: offered() });
        }
    }
    for (format, adv) in supported {
        let candidates: Vec<(u32, u32, &Intervals)> = match &adv.sizes {
            Sizes::Discrete(list) => list.iter().map(|(w, h, iv)| (*w, *h, iv)).collect(),
            Sizes::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
                intervals,
            } => match request.size {
                Some((w, h)) => {
                    if step_fits(w, *min_width, *max_width, *step_width)
                        && step_fits(h, *min_height, *max_height, *step_height)
                    {
                        vec![(w, h, intervals)]
                    } else {
                        vec![]
                    }
                }
                None => vec![(*max_width, *max_height, intervals)],
            },
        };
        let mut sized: Vec<(u32, u32, &Intervals)> = match request.size {
            Some(size) => candidates
                .into_iter()
                .filter(|&(w, h, _)| (w, h) == size)
                .collect(),
            None => candidates,
        };
        // Largest first, so "no size given" takes the largest that has the rate.
        sized.sort_by_key(|&(w, h, _)| std::cmp::Reverse(u64::from(w) * u64::from(h)));
        for (width, height, iv) in sized {
            if let Some(interval) = choose_interval(iv, request.fps) {
                return Ok(Mode {
                    format,
                    width,
                    height,
                    interval,
                });
            }
        }
    }
    let requested = format!(
        "{} {} {}",
        if request.formats.is_empty() {
            "any supported format".to_string()
        } else {
            request
                .formats
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("/")
        },
        request
            .size
            .map_or("any size".to_string(), |(w, h)| format!("{w}x{h}")),
        request
            .fps
            .map_or("at any rate".to_string(), |f| format!("at {f} fps")),
    );
    Err(NegotiateError::NoMatchingMode {
        requested,
        offered: offered(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iv(fps: u32) -> Interval {
        Interval {
            numerator: 1,
            denominator: fps,
        }
    }

    /// A Logitech C920-style UVC webcam: YUYV up to 30 fps only at small sizes, MJPEG 30 fps at
    /// every size. UVC gives intervals in 100 ns units (333333/10000000 for 30 fps).
    fn uvc_webcam() -> Vec<AdvertisedFormat> {
        let uvc = |hundred_ns: u32| Interval {
            numerator: hundred_ns,
            denominator: 10_000_000,
        };
        let yuyv_sizes = vec![
            (
                640,
                480,
                Intervals::Discrete(vec![
                    uvc(333_333),
                    uvc(500_000),
                    uvc(666_666),
                    uvc(1_000_000),
                ]),
            ),
            (
                1280,
                720,
                Intervals::Discrete(vec![uvc(1_000_000), uvc(2_000_000)]),
            ),
            (1920, 1080, Intervals::Discrete(vec![uvc(2_000_000)])),
        ];
        let mjpg_sizes = vec![
            (
                640,
                480,
                Intervals::Discrete(vec![uvc(333_333), uvc(666_666)]),
            ),
            (
                1280,
                720,
                Intervals::Discrete(vec![uvc(333_333), uvc(666_666)]),
            ),
            (
                1920,
                1080,
                Intervals::Discrete(vec![uvc(333_333), uvc(666_666)]),
            ),
        ];
        vec![
            AdvertisedFormat {
                fourcc: FourCc::new(b"YUYV"),
                description: "YUYV 4:2:2".into(),
                sizes: Sizes::Discrete(yuyv_sizes),
            },
            AdvertisedFormat {
                fourcc: FourCc::new(b"MJPG"),
                description: "Motion-JPEG".into(),
                sizes: Sizes::Discrete(mjpg_sizes),
            },
            AdvertisedFormat {
                fourcc: FourCc::new(b"H264"),
                description: "H.264".into(),
                sizes: Sizes::Discrete(vec![(1920, 1080, Intervals::Discrete(vec![iv(30)]))]),
            },
        ]
    }

    /// A GMSL camera (e.g. Sony IMX390 behind a MAX9296 deserialiser): UYVY only, one size, no
    /// interval enumeration.
    fn gmsl_camera() -> Vec<AdvertisedFormat> {
        vec![AdvertisedFormat {
            fourcc: FourCc::new(b"UYVY"),
            description: "UYVY 4:2:2".into(),
            sizes: Sizes::Discrete(vec![(1920, 1280, Intervals::Unknown)]),
        }]
    }

    /// A grey industrial camera (e.g. a FLIR/Basler mono via a V4L2 driver): GREY with stepwise
    /// sizes and a continuous interval range 1..60 fps.
    fn industrial_grey() -> Vec<AdvertisedFormat> {
        vec![
            AdvertisedFormat {
                fourcc: FourCc::new(b"GREY"),
                description: "8-bit Greyscale".into(),
                sizes: Sizes::Stepwise {
                    min_width: 64,
                    max_width: 1920,
                    step_width: 16,
                    min_height: 64,
                    max_height: 1200,
                    step_height: 2,
                    intervals: Intervals::Stepwise {
                        min: iv(60),
                        max: iv(1),
                        step: Interval {
                            numerator: 1,
                            denominator: 1_000_000,
                        },
                    },
                },
            },
            AdvertisedFormat {
                fourcc: FourCc::new(b"Y16 "),
                description: "16-bit Greyscale".into(),
                sizes: Sizes::Discrete(vec![(1920, 1200, Intervals::Discrete(vec![iv(30)]))]),
            },
        ]
    }

    #[test]
    fn uvc_webcam_prefers_yuyv_when_the_rate_allows_else_mjpeg() {
        let dev = uvc_webcam();
        let m = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![],
                size: Some((640, 480)),
                fps: Some(30.0),
            },
        )
        .unwrap();
        assert_eq!((m.format, m.width, m.height), (PixelFormat::Yuyv, 640, 480));
        assert_eq!(
            m.interval,
            Some(Interval {
                numerator: 333_333,
                denominator: 10_000_000
            })
        );
        // 1920x1080 at 30: YUYV only does 5 fps there, so MJPEG.
        let m = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![],
                size: Some((1920, 1080)),
                fps: Some(30.0),
            },
        )
        .unwrap();
        assert_eq!(m.format, PixelFormat::Mjpeg);
        // Explicit preference for MJPEG wins even where YUYV would do.
        let m = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![PixelFormat::Mjpeg, PixelFormat::Yuyv],
                size: Some((640, 480)),
                fps: Some(15.0),
            },
        )
        .unwrap();
        assert_eq!(m.format, PixelFormat::Mjpeg);
        assert_eq!(
            m.interval,
            Some(Interval {
                numerator: 666_666,
                denominator: 10_000_000
            })
        );
        // No size, no rate: the largest YUYV size at its fastest rate.
        let m = negotiate(&dev, &ModeRequest::default()).unwrap();
        assert_eq!(
            (m.format, m.width, m.height),
            (PixelFormat::Yuyv, 1920, 1080)
        );
        assert_eq!(m.interval.unwrap().fps().unwrap(), 5.0);
        // No size, 30 fps: the largest YUYV size that does 30 is 640x480.
        let m = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![PixelFormat::Yuyv],
                size: None,
                fps: Some(30.0),
            },
        )
        .unwrap();
        assert_eq!((m.width, m.height), (640, 480));
    }

    #[test]
    fn unavailable_modes_list_what_the_device_offers() {
        let dev = uvc_webcam();
        let err = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![],
                size: Some((1280, 800)),
                fps: Some(30.0),
            },
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, NegotiateError::NoMatchingMode { .. }));
        assert!(msg.contains("1280x800 at 30 fps"), "{msg}");
        assert!(
            msg.contains("YUYV (YUYV 4:2:2): 640x480@{30,20,15,10}fps"),
            "{msg}"
        );
        assert!(msg.contains("MJPG"), "{msg}");
        // 25 fps is not 30 fps (outside the tolerance).
        assert!(
            negotiate(
                &dev,
                &ModeRequest {
                    formats: vec![],
                    size: Some((640, 480)),
                    fps: Some(25.0)
                }
            )
            .is_err()
        );
        // A device that offers only H.264.
        let h264 = vec![dev[2].clone()];
        let err = negotiate(&h264, &ModeRequest::default()).unwrap_err();
        assert!(matches!(err, NegotiateError::NoSupportedFormat { .. }));
        assert!(
            err.to_string().contains("H264 (H.264): 1920x1080@{30}fps"),
            "{err}"
        );
    }

    #[test]
    fn gmsl_uyvy_without_intervals() {
        let dev = gmsl_camera();
        let m = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![],
                size: Some((1920, 1280)),
                fps: Some(30.0),
            },
        )
        .unwrap();
        assert_eq!(
            m,
            Mode {
                format: PixelFormat::Uyvy,
                width: 1920,
                height: 1280,
                interval: None
            }
        );
        // Asking for YUYV only on a UYVY-only camera fails and says UYVY is there.
        let err = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![PixelFormat::Yuyv],
                size: None,
                fps: None,
            },
        )
        .unwrap_err();
        assert!(err.to_string().contains("UYVY"), "{err}");
    }

    #[test]
    fn stepwise_sizes_and_continuous_rates() {
        let dev = industrial_grey();
        let m = negotiate(
            &dev,
            &ModeRequest {
                formats: vec![],
                size: Some((1280, 800)),
                fps: Some(25.0),
            },
        )
        .unwrap();
        assert_eq!(
            (m.format, m.width, m.height),
            (PixelFormat::Grey, 1280, 800)
        );
        assert!((m.interval.unwrap().fps().unwrap() - 25.0).abs() < 1e-3);
        // Off the width grid (64 + 16k): rejected.
        assert!(
            negotiate(
                &dev,
                &ModeRequest {
                    formats: vec![],
                    size: Some((1000, 800)),
                    fps: None
                }
            )
            .is_err()
        );
        // Faster than the sensor: rejected; no size: the maximum at the fastest rate.
        assert!(
            negotiate(
                &dev,
                &ModeRequest {
                    formats: vec![],
                    size: Some((1280, 800)),
                    fps: Some(120.0)
                }
            )
            .is_err()
        );
        let m = negotiate(&dev, &ModeRequest::default()).unwrap();
        assert_eq!((m.width, m.height, m.interval), (1920, 1200, Some(iv(60))));
    }
}
