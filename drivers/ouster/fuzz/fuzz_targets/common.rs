//! Metadata the targets decode with: the shared captures' own metadata where the shared data is
//! found (so seeds from those captures reach deep into the batcher), else none.

use ouster::meta::SensorInfo;
use ouster::scan::{LidarScan, ScanBatcher};
use std::cell::RefCell;
use std::path::PathBuf;
use std::sync::OnceLock;

/// Capture and metadata pairs of the shared data.
pub const PAIRS: [(&str, &str); 8] = [
    (
        "OS-1-32-G_v2.1.1_1024x10.pcap",
        "OS-1-32-G_v2.1.1_1024x10.json",
    ),
    (
        "OS-2-128-U1_v2.3.0_1024x10.pcap",
        "OS-2-128-U1_v2.3.0_1024x10.json",
    ),
    (
        "OS-0-32-U1_v2.2.0_1024x10.pcap",
        "OS-0-32-U1_v2.2.0_1024x10.json",
    ),
    (
        "OS-1-128_v2.3.0_1024x10_lb_n3.pcap",
        "OS-1-128_v2.3.0_1024x10.json",
    ),
    (
        "OS-1-128_767798045_1024x10_20230712_120049.pcap",
        "OS-1-128_767798045_1024x10_20230712_120049.json",
    ),
    ("crc_test.pcap", "crc_test.json"),
    ("shot_limiting_test.pcap", "shot_limiting_test.json"),
    ("windowed_frame1.pcap", "windowed_frame1_0.json"),
];

/// The shared Ouster captures folder.
pub fn pcaps_dir() -> PathBuf {
    if let Ok(d) = std::env::var("OUSTER_FUZZ_PCAPS") {
        return PathBuf::from(d);
    }
    let local = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../../shared/data/ouster/pcaps"
    ));
    if local.is_dir() {
        local
    } else {
        PathBuf::from("/work/shared/data/ouster/pcaps")
    }
}

/// Every metadata of [`PAIRS`] that parses.
pub fn infos() -> &'static [SensorInfo] {
    static INFOS: OnceLock<Vec<SensorInfo>> = OnceLock::new();
    INFOS.get_or_init(|| {
        let dir = pcaps_dir();
        PAIRS
            .iter()
            .filter_map(|(_, m)| SensorInfo::from_path(&dir.join(m)).ok())
            .collect()
    })
}

thread_local! {
    /// One batcher and scan per metadata, reset between inputs: allocating a 128×1024 scan per
    /// input would dominate the fuzzing time.
    static BATCHERS: RefCell<Vec<Option<(ScanBatcher, LidarScan)>>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with the (reset) batcher and scan of metadata `i`; nothing if that metadata has no
/// decodable profile.
#[allow(dead_code)] // The seed generator shares this module but does not batch.
pub fn with_batcher(i: usize, f: impl FnOnce(&SensorInfo, &mut ScanBatcher, &mut LidarScan)) {
    let infos = infos();
    let Some(info) = infos.get(i) else { return };
    BATCHERS.with(|cell| {
        let mut v = cell.borrow_mut();
        if v.is_empty() {
            v.extend(infos.iter().map(|inf| {
                ScanBatcher::new(inf).ok().map(|b| {
                    let s = b.new_scan();
                    (b, s)
                })
            }));
        }
        if let Some(Some((b, s))) = v.get_mut(i) {
            b.reset();
            f(info, b, s);
        }
    });
}
