//! IPv4, IPv6 and UDP headers, checked before anything is trusted.
//!
//! Every length field is checked against the bytes actually present; a packet that fails a check
//! is reported as [`Malformed`] and skipped by the reader. Checksums are not verified: captures
//! taken on the sending host carry unfinished checksums when the NIC offloads them, and a bad
//! checksum would only hide data the reader can otherwise decode.

use std::net::{Ipv4Addr, Ipv6Addr};

/// IP protocol number of UDP.
pub(crate) const PROTO_UDP: u8 = 17;
/// The largest IPv4 datagram (total length is a 16-bit field), hence the reassembly bound.
pub(crate) const IPV4_MAX_PAYLOAD_BYTES: usize = 65_535;

const IPV4_MIN_HEADER_BYTES: usize = 20;
const IPV6_HEADER_BYTES: usize = 40;
const UDP_HEADER_BYTES: usize = 8;

/// Why a packet was not decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Malformed {
    /// Fewer bytes than the fixed header.
    Short,
    /// The version nibble is not the one the link layer announced.
    Version,
    /// IPv4 header length below 20 bytes or beyond the packet.
    HeaderLength,
    /// A length field (IPv4 total length, IPv6 payload length, UDP length) disagrees with the data.
    Length,
    /// A fragment whose offset and length do not fit a datagram, or a non-final fragment whose
    /// length is not a multiple of 8.
    Fragment,
}

fn be16(b: &[u8], at: usize) -> Result<u16, Malformed> {
    match b.get(at..at + 2) {
        Some(&[hi, lo]) => Ok(u16::from_be_bytes([hi, lo])),
        _ => Err(Malformed::Short),
    }
}

/// A checked IPv4 packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Ipv4Packet<'a> {
    pub src: Ipv4Addr,
    pub dst: Ipv4Addr,
    pub protocol: u8,
    pub id: u16,
    /// More-fragments flag.
    pub more_fragments: bool,
    /// Fragment offset in bytes.
    pub fragment_offset: usize,
    /// The packet's payload, cut at the total length (link padding and FCS removed).
    pub payload: &'a [u8],
}

impl Ipv4Packet<'_> {
    /// True when this packet is one fragment of a larger datagram.
    pub(crate) fn is_fragment(&self) -> bool {
        self.more_fragments || self.fragment_offset != 0
    }
}

/// Parses an IPv4 header (options allowed) and cuts the payload at the total length.
pub(crate) fn parse_ipv4(b: &[u8]) -> Result<Ipv4Packet<'_>, Malformed> {
    let header = b.get(..IPV4_MIN_HEADER_BYTES).ok_or(Malformed::Short)?;
    let version_ihl = *header.first().ok_or(Malformed::Short)?;
    if version_ihl >> 4 != 4 {
        return Err(Malformed::Version);
    }
    let ihl = usize::from(version_ihl & 0x0f) * 4;
    if ihl < IPV4_MIN_HEADER_BYTES || ihl > b.len() {
        return Err(Malformed::HeaderLength);
    }
    let total = usize::from(be16(b, 2)?);
    // A total length beyond the captured bytes means the capture cut the packet (snaplen): the
    // data is incomplete, so it is skipped rather than passed on short.
    if total < ihl || total > b.len() {
        return Err(Malformed::Length);
    }
    let id = be16(b, 4)?;
    let flags_offset = be16(b, 6)?;
    let addr = |at: usize| -> Result<Ipv4Addr, Malformed> {
        match b.get(at..at + 4) {
            Some(&[a, b2, c, d]) => Ok(Ipv4Addr::new(a, b2, c, d)),
            _ => Err(Malformed::Short),
        }
    };
    Ok(Ipv4Packet {
        src: addr(12)?,
        dst: addr(16)?,
        protocol: *b.get(9).ok_or(Malformed::Short)?,
        id,
        more_fragments: flags_offset & 0x2000 != 0,
        fragment_offset: usize::from(flags_offset & 0x1fff) * 8,
        payload: b.get(ihl..total).ok_or(Malformed::Length)?,
    })
}

/// A checked IPv6 packet, extension headers walked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Ipv6Packet<'a> {
    pub src: Ipv6Addr,
    pub dst: Ipv6Addr,
    /// The upper-layer protocol after the extension headers (for a fragment: of the datagram).
    pub protocol: u8,
    /// Set when a fragment header says this is one piece of a larger datagram.
    pub fragment: Option<Ipv6Fragment>,
    /// The upper-layer payload, or for a fragment the fragment's data.
    pub payload: &'a [u8],
}

/// The fragment header of an IPv6 fragment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Ipv6Fragment {
    /// Identification.
    pub id: u32,
    /// Offset in bytes.
    pub offset: usize,
    /// More-fragments flag.
    pub more: bool,
}

/// Parses an IPv6 header and walks hop-by-hop, routing, destination-options, fragment and AH
/// extension headers to the upper-layer protocol.
pub(crate) fn parse_ipv6(b: &[u8]) -> Result<Ipv6Packet<'_>, Malformed> {
    let header = b.get(..IPV6_HEADER_BYTES).ok_or(Malformed::Short)?;
    if header.first().map(|v| v >> 4) != Some(6) {
        return Err(Malformed::Version);
    }
    let payload_len = usize::from(be16(b, 4)?);
    // Zero means a jumbogram (hop-by-hop option): not something a LiDAR sends.
    if payload_len == 0 {
        return Err(Malformed::Length);
    }
    let mut rest = b
        .get(IPV6_HEADER_BYTES..IPV6_HEADER_BYTES + payload_len)
        .ok_or(Malformed::Length)?;
    let mut next = *b.get(6).ok_or(Malformed::Short)?;
    let addr = |at: usize| -> Result<Ipv6Addr, Malformed> {
        let bytes: [u8; 16] = b
            .get(at..at + 16)
            .and_then(|s| s.try_into().ok())
            .ok_or(Malformed::Short)?;
        Ok(Ipv6Addr::from(bytes))
    };
    let mut fragment = None;
    // Each extension header is at least 8 bytes, so the walk ends with the packet.
    loop {
        let ext_len = match next {
            0 | 43 | 60 => (usize::from(*rest.get(1).ok_or(Malformed::Short)?) + 1) * 8,
            44 => {
                let offset_flags = be16(rest, 2)?;
                let id = match rest.get(4..8) {
                    Some(&[a, b2, c, d]) => u32::from_be_bytes([a, b2, c, d]),
                    _ => return Err(Malformed::Short),
                };
                let offset = usize::from(offset_flags & 0xfff8);
                let more = offset_flags & 1 != 0;
                // An "atomic" fragment (offset 0, no more) is a whole datagram: walk on.
                if offset != 0 || more {
                    fragment = Some(Ipv6Fragment { id, offset, more });
                    // What follows is fragment data, not headers.
                    next = *rest.first().ok_or(Malformed::Short)?;
                    rest = rest.get(8..).ok_or(Malformed::Length)?;
                    break;
                }
                8
            }
            51 => (usize::from(*rest.get(1).ok_or(Malformed::Short)?) + 2) * 4,
            _ => break,
        };
        next = *rest.first().ok_or(Malformed::Short)?;
        rest = rest.get(ext_len..).ok_or(Malformed::Length)?;
    }
    Ok(Ipv6Packet {
        src: addr(8)?,
        dst: addr(24)?,
        protocol: next,
        fragment,
        payload: rest,
    })
}

/// A checked UDP datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct UdpDatagram<'a> {
    pub src_port: u16,
    pub dst_port: u16,
    pub payload: &'a [u8],
}

/// Parses a UDP header; the payload is cut at the UDP length, which must fit the data.
pub(crate) fn parse_udp(b: &[u8]) -> Result<UdpDatagram<'_>, Malformed> {
    let src_port = be16(b, 0)?;
    let dst_port = be16(b, 2)?;
    let len = usize::from(be16(b, 4)?);
    if len < UDP_HEADER_BYTES || len > b.len() {
        return Err(Malformed::Length);
    }
    Ok(UdpDatagram {
        src_port,
        dst_port,
        payload: b.get(UDP_HEADER_BYTES..len).ok_or(Malformed::Length)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ipv4(ihl_words: u8, total: u16, payload_len: usize) -> Vec<u8> {
        let mut p = vec![0u8; usize::from(ihl_words.max(5)) * 4 + payload_len];
        p[0] = 0x40 | ihl_words;
        p[2..4].copy_from_slice(&total.to_be_bytes());
        p[9] = PROTO_UDP;
        p[12..16].copy_from_slice(&[10, 0, 0, 1]);
        p[16..20].copy_from_slice(&[10, 0, 0, 2]);
        p
    }

    #[test]
    fn ipv4_options_are_skipped_and_padding_cut() {
        let mut p = ipv4(7, 28 + 3, 3);
        p[28..31].copy_from_slice(&[7, 8, 9]);
        p.extend_from_slice(&[0xee; 10]); // Ethernet padding
        let ip = parse_ipv4(&p).unwrap();
        assert_eq!(ip.payload, &[7, 8, 9]);
        assert_eq!(ip.src, Ipv4Addr::new(10, 0, 0, 1));
    }

    #[test]
    fn bad_ipv4_lengths_are_malformed() {
        assert_eq!(parse_ipv4(&ipv4(4, 20, 0)), Err(Malformed::HeaderLength));
        assert_eq!(
            parse_ipv4(&ipv4(15, 60, 0)[..40]),
            Err(Malformed::HeaderLength)
        );
        assert_eq!(parse_ipv4(&ipv4(5, 19, 0)), Err(Malformed::Length));
        assert_eq!(parse_ipv4(&ipv4(5, 30, 5)), Err(Malformed::Length));
        assert_eq!(parse_ipv4(&[0x45; 10]), Err(Malformed::Short));
    }

    #[test]
    fn udp_length_beyond_payload_is_malformed() {
        assert_eq!(
            parse_udp(&[0, 1, 0, 2, 0, 20, 0, 0, 1, 2]),
            Err(Malformed::Length)
        );
        assert_eq!(parse_udp(&[0, 1, 0, 2, 0, 7, 0, 0]), Err(Malformed::Length));
        let d = parse_udp(&[0, 1, 0, 2, 0, 10, 0, 0, 1, 2, 3]).unwrap();
        assert_eq!((d.src_port, d.dst_port, d.payload), (1, 2, &[1u8, 2][..]));
    }
}
