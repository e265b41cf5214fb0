//! Ouster LiDAR driver: sensor metadata, lidar packet decoding for every UDP profile, scan assembly,
//! the xyz lookup table, the pcap/pcapng reader with IPv4 reassembly, the live UDP receiver, the
//! metadata fetch over the sensor's HTTP API ([`http`]) and the
//! packet/pcap writer. Knows the sensor and nothing of IPC.
//!
//! Decoding data flow (each step checked against the vendor SDK's output on the shared captures):
//! ```text
//! metadata JSON ──► meta::SensorInfo ──► packet::PacketFormat (profile, header type, sizes, CRC policy)
//! capture / socket ──► UDP payload ──► scan::classify ──► scan::ScanBatcher::push ──► scan::LidarScan
//!                                                                   xyz::XyzLut ──► xyz (sensor frame, m)
//! ```

pub mod capture;
pub mod http;
pub mod meta;
pub mod packet;
pub mod scan;
pub mod source;
pub mod udp;
pub mod xyz;

pub use meta::SensorInfo;
pub use scan::{Channels, LidarScan, ScanBatcher};
pub use xyz::XyzLut;
