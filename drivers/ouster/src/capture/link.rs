//! Link layers: from a captured frame to the network-layer packet it carries.
//!
//! Supported link types (numbers from the tcpdump.org link-type registry):
//! Ethernet (1), Linux "cooked" SLL (113) and SLL2 (276), raw IP (101, and the DLT_RAW aliases 12
//! and 14 that some platforms write), IPv4-only (228), IPv6-only (229), BSD loopback NULL (0) and
//! LOOP (108). 802.1Q / 802.1ad VLAN tags are skipped, stacked to any depth, wherever an EtherType
//! appears (Ethernet, and SLL/SLL2 when the tag was kept in the packet).

/// How to decode the frames of one interface.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum LinkKind {
    /// IEEE 802.3 Ethernet II, 14-byte header.
    Ethernet,
    /// Linux cooked capture v1, 16-byte header, protocol at bytes 14..16.
    LinuxSll,
    /// Linux cooked capture v2, 20-byte header, protocol at bytes 0..2.
    LinuxSll2,
    /// Raw IP, version read from the first nibble.
    RawIp,
    /// Raw IPv4 only.
    Ipv4,
    /// Raw IPv6 only.
    Ipv6,
    /// BSD loopback: 4-byte address family in the capturing host's byte order.
    Null,
    /// OpenBSD loopback: 4-byte address family in network byte order.
    Loop,
}

impl LinkKind {
    /// The decoder for a capture link type, `None` when it is not one we decode.
    pub(crate) fn from_linktype(linktype: i32) -> Option<Self> {
        match linktype {
            1 => Some(Self::Ethernet),
            113 => Some(Self::LinuxSll),
            276 => Some(Self::LinuxSll2),
            101 | 12 | 14 => Some(Self::RawIp),
            228 => Some(Self::Ipv4),
            229 => Some(Self::Ipv6),
            0 => Some(Self::Null),
            108 => Some(Self::Loop),
            _ => None,
        }
    }
}

/// The network-layer packet a frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Network<'a> {
    /// An IPv4 packet (header included), possibly with trailing link padding.
    Ipv4(&'a [u8]),
    /// An IPv6 packet (header included), possibly with trailing link padding.
    Ipv6(&'a [u8]),
    /// Something else (ARP, LLDP, ...): skipped.
    Other,
    /// The frame is shorter than its link header says: skipped as malformed.
    Malformed,
}

const ETHERTYPE_IPV4: u16 = 0x0800;
const ETHERTYPE_IPV6: u16 = 0x86dd;
/// 802.1Q customer tag, 802.1ad service tag, and the pre-standard QinQ tags still seen in the wild.
const ETHERTYPES_VLAN: [u16; 4] = [0x8100, 0x88a8, 0x9100, 0x9200];

const ETHERNET_HEADER_BYTES: usize = 14;
const SLL_HEADER_BYTES: usize = 16;
const SLL2_HEADER_BYTES: usize = 20;
const NULL_HEADER_BYTES: usize = 4;

fn be16(b: &[u8], at: usize) -> Option<u16> {
    let bytes = b.get(at..at.checked_add(2)?)?;
    Some(u16::from_be_bytes([*bytes.first()?, *bytes.get(1)?]))
}

/// Decodes the link header of `frame`.
pub(crate) fn network(kind: LinkKind, frame: &[u8]) -> Network<'_> {
    match kind {
        LinkKind::Ethernet => match (be16(frame, 12), frame.get(ETHERNET_HEADER_BYTES..)) {
            (Some(ethertype), Some(rest)) => by_ethertype(ethertype, rest),
            _ => Network::Malformed,
        },
        LinkKind::LinuxSll => match (be16(frame, 14), frame.get(SLL_HEADER_BYTES..)) {
            (Some(protocol), Some(rest)) => by_ethertype(protocol, rest),
            _ => Network::Malformed,
        },
        LinkKind::LinuxSll2 => match (be16(frame, 0), frame.get(SLL2_HEADER_BYTES..)) {
            (Some(protocol), Some(rest)) => by_ethertype(protocol, rest),
            _ => Network::Malformed,
        },
        LinkKind::RawIp => match frame.first().map(|b| b >> 4) {
            Some(4) => Network::Ipv4(frame),
            Some(6) => Network::Ipv6(frame),
            Some(_) => Network::Other,
            None => Network::Malformed,
        },
        LinkKind::Ipv4 => Network::Ipv4(frame),
        LinkKind::Ipv6 => Network::Ipv6(frame),
        LinkKind::Null | LinkKind::Loop => {
            let (Some(family), Some(rest)) = (
                frame.get(..NULL_HEADER_BYTES),
                frame.get(NULL_HEADER_BYTES..),
            ) else {
                return Network::Malformed;
            };
            let mut word = [0u8; 4];
            word.copy_from_slice(family);
            // LOOP is in network order; NULL in the byte order of the machine that captured, which
            // the file does not say: accept either (the values cannot be confused).
            let candidates = if kind == LinkKind::Loop {
                [u32::from_be_bytes(word); 2]
            } else {
                [u32::from_le_bytes(word), u32::from_be_bytes(word)]
            };
            // AF_INET is 2 everywhere; AF_INET6 is 24 (NetBSD/OpenBSD), 28 (FreeBSD), 30 (macOS).
            if candidates.contains(&2) {
                Network::Ipv4(rest)
            } else if candidates.iter().any(|f| matches!(f, 24 | 28 | 30)) {
                Network::Ipv6(rest)
            } else {
                Network::Other
            }
        }
    }
}

/// Skips any stack of VLAN tags, then classifies by EtherType.
fn by_ethertype(mut ethertype: u16, mut rest: &[u8]) -> Network<'_> {
    // Each tag is 4 bytes (TCI, inner EtherType), so the loop ends when the frame does.
    while ETHERTYPES_VLAN.contains(&ethertype) {
        let (Some(inner), Some(after)) = (be16(rest, 2), rest.get(4..)) else {
            return Network::Malformed;
        };
        ethertype = inner;
        rest = after;
    }
    match ethertype {
        ETHERTYPE_IPV4 => Network::Ipv4(rest),
        ETHERTYPE_IPV6 => Network::Ipv6(rest),
        _ => Network::Other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacked_vlan_tags_are_skipped() {
        let mut frame = vec![0u8; 12];
        frame.extend_from_slice(&[0x88, 0xa8, 0x00, 0x05, 0x81, 0x00, 0x00, 0x07, 0x08, 0x00]);
        frame.extend_from_slice(&[0x45, 1, 2, 3]);
        assert_eq!(
            network(LinkKind::Ethernet, &frame),
            Network::Ipv4(&[0x45, 1, 2, 3])
        );
        // A tag cut short is malformed, not a panic.
        assert_eq!(
            network(LinkKind::Ethernet, &frame[..16]),
            Network::Malformed
        );
    }

    #[test]
    fn short_frames_are_malformed() {
        for kind in [
            LinkKind::Ethernet,
            LinkKind::LinuxSll,
            LinkKind::LinuxSll2,
            LinkKind::Null,
            LinkKind::RawIp,
        ] {
            assert_eq!(network(kind, &[]), Network::Malformed, "{kind:?}");
        }
    }
}
