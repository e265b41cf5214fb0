//! Finding a camera: by device path or by name, and the pure pieces of device handling (error
//! classification, sequence tracking) that the V4L2 source uses and tests drive without a device.

use std::path::{Path, PathBuf};

use crate::source::SourceError;

/// Where V4L2 devices list their names.
pub const SYSFS_VIDEO4LINUX: &str = "/sys/class/video4linux";

/// Which camera to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSelector {
    /// A device node, e.g. `/dev/video0` or a udev symlink `/dev/v4l/by-id/…`.
    Path(PathBuf),
    /// The V4L2 card name (`/sys/class/video4linux/*/name`, `VIDIOC_QUERYCAP` card), e.g.
    /// "HD Pro Webcam C920": exact match first, then a unique case-insensitive substring.
    Name(String),
}

impl DeviceSelector {
    /// A path if the string starts with `/`, else a name.
    pub fn parse(s: &str) -> Self {
        if s.starts_with('/') {
            DeviceSelector::Path(PathBuf::from(s))
        } else {
            DeviceSelector::Name(s.to_string())
        }
    }
}

impl std::fmt::Display for DeviceSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSelector::Path(p) => write!(f, "{}", p.display()),
            DeviceSelector::Name(n) => write!(f, "\"{n}\""),
        }
    }
}

/// A video device node and its name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NamedNode {
    /// `/dev/videoN`.
    pub path: PathBuf,
    /// Its V4L2 name.
    pub name: String,
}

/// Lists `/sys/class/video4linux/video*` with their names, sorted by node number. An absent
/// sysfs directory (no V4L2 devices, or a container) gives an empty list.
pub fn list_video_nodes(sysfs: &Path) -> Vec<NamedNode> {
    let Ok(entries) = std::fs::read_dir(sysfs) else {
        return Vec::new();
    };
    let mut nodes: Vec<(u32, NamedNode)> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let file = e.file_name().to_str()?.to_string();
            let index: u32 = file.strip_prefix("video")?.parse().ok()?;
            let name = std::fs::read_to_string(e.path().join("name"))
                .ok()?
                .trim()
                .to_string();
            Some((
                index,
                NamedNode {
                    path: PathBuf::from("/dev").join(&file),
                    name,
                },
            ))
        })
        .collect();
    nodes.sort_by_key(|(i, _)| *i);
    nodes.into_iter().map(|(_, n)| n).collect()
}

/// The nodes whose name matches: all exact matches if any, else all case-insensitive substring
/// matches. A UVC camera has several nodes with one name (capture and metadata); the caller opens
/// them in order and keeps the first capture device. Error if none match, listing the names seen.
pub fn match_name(nodes: &[NamedNode], name: &str) -> Result<Vec<PathBuf>, SourceError> {
    let exact: Vec<PathBuf> = nodes
        .iter()
        .filter(|n| n.name == name)
        .map(|n| n.path.clone())
        .collect();
    if !exact.is_empty() {
        return Ok(exact);
    }
    let lower = name.to_lowercase();
    let partial: Vec<&NamedNode> = nodes
        .iter()
        .filter(|n| n.name.to_lowercase().contains(&lower))
        .collect();
    let distinct_names: std::collections::BTreeSet<&str> =
        partial.iter().map(|n| n.name.as_str()).collect();
    match distinct_names.len() {
        1 => Ok(partial.iter().map(|n| n.path.clone()).collect()),
        0 => Err(SourceError::DeviceNotFound {
            device: format!("\"{name}\""),
            detail: if nodes.is_empty() {
                "no V4L2 devices on this machine".to_string()
            } else {
                format!(
                    "devices present: {}",
                    nodes
                        .iter()
                        .map(|n| format!("{} \"{}\"", n.path.display(), n.name))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            },
        }),
        _ => Err(SourceError::DeviceNotFound {
            device: format!("\"{name}\""),
            detail: format!(
                "ambiguous: matches {}; give the full name or a path",
                distinct_names
                    .iter()
                    .map(|n| format!("\"{n}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }),
    }
}

/// Turns an I/O error from opening or configuring a device into the error a caller can act on.
pub fn classify_io_error(device: &str, op: &'static str, err: std::io::Error) -> SourceError {
    let device = device.to_string();
    match err.raw_os_error() {
        Some(libc::ENOENT) | Some(libc::ENXIO) if op == "open" => SourceError::DeviceNotFound {
            device,
            detail: "no such device node".into(),
        },
        Some(libc::ENODEV) if op == "open" => SourceError::DeviceNotFound {
            device,
            detail: "device node exists but the device is gone".into(),
        },
        Some(libc::EBUSY) => SourceError::DeviceBusy { device },
        Some(libc::EACCES) | Some(libc::EPERM) => SourceError::PermissionDenied { device },
        Some(libc::ENOTTY) | Some(libc::EINVAL) if op == "VIDIOC_QUERYCAP" => {
            SourceError::NotCapture {
                device,
                detail: "it does not answer VIDIOC_QUERYCAP".into(),
            }
        }
        _ => SourceError::Io {
            device,
            op,
            source: err,
        },
    }
}

/// Extends the driver's 32-bit frame sequence to 64 bits across wraps and reconnects, and counts
/// the frames the driver dropped (gaps).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SequenceTracker {
    last_driver: Option<u32>,
    last: Option<u64>,
}

impl SequenceTracker {
    /// The 64-bit sequence of a buffer with driver sequence `seq` and how many frames were
    /// dropped since the previous one.
    pub fn observe(&mut self, seq: u32) -> (u64, u64) {
        let (out, dropped) = match (self.last_driver, self.last) {
            (Some(prev), Some(last)) => {
                let step = u64::from(seq.wrapping_sub(prev));
                if step == 0 || step > u64::from(u32::MAX / 2) {
                    // Repeated or backwards: the driver restarted its count. Keep ours increasing.
                    (last + 1, 0)
                } else {
                    (last + step, step - 1)
                }
            }
            (_, Some(last)) => (last + 1, 0),
            _ => (u64::from(seq), 0),
        };
        self.last_driver = Some(seq);
        self.last = Some(out);
        (out, dropped)
    }

    /// After a reconnect: the driver's count restarts, ours continues.
    pub fn restart(&mut self) {
        self.last_driver = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nodes() -> Vec<NamedNode> {
        let n = |i: u32, name: &str| NamedNode {
            path: PathBuf::from(format!("/dev/video{i}")),
            name: name.into(),
        };
        vec![
            n(0, "HD Pro Webcam C920"),
            n(1, "HD Pro Webcam C920"),
            n(2, "GMSL2 IMX390 cam0"),
            n(3, "GMSL2 IMX390 cam1"),
        ]
    }

    #[test]
    fn names_match_exactly_then_by_unique_substring() {
        let all = nodes();
        assert_eq!(
            match_name(&all, "HD Pro Webcam C920").unwrap(),
            [PathBuf::from("/dev/video0"), PathBuf::from("/dev/video1")]
        );
        assert_eq!(match_name(&all, "c920").unwrap().len(), 2);
        assert_eq!(
            match_name(&all, "GMSL2 IMX390 cam1").unwrap(),
            [PathBuf::from("/dev/video3")]
        );
        let err = match_name(&all, "imx390").unwrap_err().to_string();
        assert!(
            err.contains("ambiguous") && err.contains("cam0") && err.contains("cam1"),
            "{err}"
        );
        let err = match_name(&all, "Brio").unwrap_err().to_string();
        assert!(err.contains("/dev/video2 \"GMSL2 IMX390 cam0\""), "{err}");
        let err = match_name(&[], "Brio").unwrap_err().to_string();
        assert!(err.contains("no V4L2 devices"), "{err}");
    }

    #[test]
    fn sysfs_listing_reads_names_in_node_order() {
        let dir = tempfile::tempdir().unwrap();
        for (node, name) in [
            ("video10", "b\n"),
            ("video2", "a\n"),
            ("v4l-subdev0", "x\n"),
        ] {
            std::fs::create_dir(dir.path().join(node)).unwrap();
            std::fs::write(dir.path().join(node).join("name"), name).unwrap();
        }
        let l = list_video_nodes(dir.path());
        assert_eq!(
            l,
            [
                NamedNode {
                    path: "/dev/video2".into(),
                    name: "a".into()
                },
                NamedNode {
                    path: "/dev/video10".into(),
                    name: "b".into()
                },
            ]
        );
        assert!(list_video_nodes(&dir.path().join("absent")).is_empty());
    }

    #[test]
    fn io_errors_are_classified() {
        let e = |code| std::io::Error::from_raw_os_error(code);
        assert!(matches!(
            classify_io_error("/dev/video0", "open", e(libc::ENOENT)),
            SourceError::DeviceNotFound { .. }
        ));
        assert!(matches!(
            classify_io_error("/dev/video0", "VIDIOC_S_FMT", e(libc::EBUSY)),
            SourceError::DeviceBusy { .. }
        ));
        assert!(matches!(
            classify_io_error("/dev/video0", "VIDIOC_STREAMON", e(libc::EBUSY)),
            SourceError::DeviceBusy { .. }
        ));
        assert!(matches!(
            classify_io_error("/dev/video0", "open", e(libc::EACCES)),
            SourceError::PermissionDenied { .. }
        ));
        assert!(matches!(
            classify_io_error("/dev/null", "VIDIOC_QUERYCAP", e(libc::ENOTTY)),
            SourceError::NotCapture { .. }
        ));
        assert!(matches!(
            classify_io_error("/dev/video0", "VIDIOC_DQBUF", e(libc::EINVAL)),
            SourceError::Io {
                op: "VIDIOC_DQBUF",
                ..
            }
        ));
        let msg = classify_io_error("/dev/video0", "open", e(libc::EACCES)).to_string();
        assert!(msg.contains("video' group"), "{msg}");
    }

    #[test]
    fn sequences_extend_and_count_drops() {
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(10), (10, 0));
        assert_eq!(t.observe(11), (11, 0));
        assert_eq!(t.observe(14), (14, 2));
        // Wrap of the 32-bit counter.
        let mut w = SequenceTracker::default();
        assert_eq!(w.observe(u32::MAX - 1), (u64::from(u32::MAX - 1), 0));
        assert_eq!(w.observe(u32::MAX), (u64::from(u32::MAX), 0));
        assert_eq!(w.observe(1), (u64::from(u32::MAX) + 2, 1));
        // Reconnect: the driver restarts at 0, ours continues.
        t.restart();
        assert_eq!(t.observe(0), (15, 0));
        assert_eq!(t.observe(1), (16, 0));
        // A driver that repeats or goes backwards without a reconnect.
        assert_eq!(t.observe(1), (17, 0));
        assert_eq!(t.observe(0), (18, 0));
    }
}
