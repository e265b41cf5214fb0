//! Ouster LiDAR driver: sensor metadata, lidar packet decoding for every UDP profile, scan assembly,
//! the xyz lookup table, the pcap/pcapng reader with IPv4 reassembly, the live UDP receiver and the
//! packet/pcap writer. Knows the sensor and nothing of IPC.

pub mod capture;
pub mod meta;
pub mod packet;
pub mod scan;
pub mod source;
pub mod udp;
pub mod xyz;
