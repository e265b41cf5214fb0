//! Hand-built captures for the reader tests, written byte by byte from the format specs
//! (pcap: draft-ietf-opsawg-pcap; pcapng: draft-ietf-opsawg-pcapng; Linux SLL/SLL2: the
//! tcpdump.org link-type pages; IPv4: RFC 791; UDP: RFC 768) and independent of the crate's writer.
// Test helpers outside #[test] functions are not covered by clippy.toml's allow-*-in-tests.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]
#![allow(dead_code)]

use std::net::Ipv4Addr;

pub const SRC: Ipv4Addr = Ipv4Addr::new(192, 168, 1, 50);
pub const DST: Ipv4Addr = Ipv4Addr::new(192, 168, 1, 1);

/// A UDP header + payload (checksum 0: legal in IPv4).
pub fn udp(src_port: u16, dst_port: u16, payload: &[u8]) -> Vec<u8> {
    let mut u = Vec::new();
    u.extend_from_slice(&src_port.to_be_bytes());
    u.extend_from_slice(&dst_port.to_be_bytes());
    u.extend_from_slice(&((8 + payload.len()) as u16).to_be_bytes());
    u.extend_from_slice(&[0, 0]);
    u.extend_from_slice(payload);
    u
}

/// An IPv4 packet. `options` must be a multiple of 4 bytes.
#[allow(clippy::too_many_arguments)]
pub fn ipv4_with(
    src: Ipv4Addr,
    dst: Ipv4Addr,
    protocol: u8,
    id: u16,
    offset: usize,
    more: bool,
    options: &[u8],
    body: &[u8],
) -> Vec<u8> {
    assert!(options.len().is_multiple_of(4));
    let ihl = 5 + options.len() / 4;
    let total = ihl * 4 + body.len();
    let mut p = vec![(0x40 | ihl) as u8, 0];
    p.extend_from_slice(&(total as u16).to_be_bytes());
    p.extend_from_slice(&id.to_be_bytes());
    let fo = (offset / 8) as u16 | if more { 0x2000 } else { 0 };
    p.extend_from_slice(&fo.to_be_bytes());
    p.extend_from_slice(&[64, protocol, 0, 0]);
    p.extend_from_slice(&src.octets());
    p.extend_from_slice(&dst.octets());
    p.extend_from_slice(options);
    p.extend_from_slice(body);
    p
}

/// An unfragmented IPv4/UDP packet.
pub fn ipv4_udp(src: Ipv4Addr, dst: Ipv4Addr, sport: u16, dport: u16, payload: &[u8]) -> Vec<u8> {
    ipv4_with(src, dst, 17, 1, 0, false, &[], &udp(sport, dport, payload))
}

/// The IPv4 fragments of one UDP datagram, `chunk` bytes of IP payload each (multiple of 8).
pub fn fragments(
    src: Ipv4Addr,
    dst: Ipv4Addr,
    id: u16,
    sport: u16,
    dport: u16,
    payload: &[u8],
    chunk: usize,
) -> Vec<Vec<u8>> {
    assert!(chunk.is_multiple_of(8));
    let body = udp(sport, dport, payload);
    let mut out = Vec::new();
    let mut at = 0;
    while at < body.len() {
        let end = (at + chunk).min(body.len());
        out.push(ipv4_with(
            src,
            dst,
            17,
            id,
            at,
            end < body.len(),
            &[],
            &body[at..end],
        ));
        at = end;
    }
    out
}

/// An IPv6/UDP packet.
pub fn ipv6_udp(
    sport: u16,
    dport: u16,
    payload: &[u8],
    fragment_header: Option<(u16, bool)>,
) -> Vec<u8> {
    let mut body = Vec::new();
    let first_next = if let Some((offset8, more)) = fragment_header {
        body.extend_from_slice(&[17, 0]);
        body.extend_from_slice(&((offset8 << 3) | u16::from(more)).to_be_bytes());
        body.extend_from_slice(&[0, 0, 0, 9]);
        44
    } else {
        17
    };
    body.extend_from_slice(&udp(sport, dport, payload));
    let mut p = vec![0x60, 0, 0, 0];
    p.extend_from_slice(&(body.len() as u16).to_be_bytes());
    p.extend_from_slice(&[first_next, 64]);
    p.extend_from_slice(&[0xfe, 0x80, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1]);
    p.extend_from_slice(&[0xfe, 0x80, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2]);
    p.extend_from_slice(&body);
    p
}

/// The IPv6 fragments (RFC 8200 fragment header) of one UDP datagram, `chunk` bytes of
/// fragmentable part each (multiple of 8).
pub fn ipv6_fragments(
    id: u32,
    sport: u16,
    dport: u16,
    payload: &[u8],
    chunk: usize,
) -> Vec<Vec<u8>> {
    assert!(chunk.is_multiple_of(8));
    let body = udp(sport, dport, payload);
    let mut out = Vec::new();
    let mut at = 0;
    while at < body.len() {
        let end = (at + chunk).min(body.len());
        let more = end < body.len();
        let mut ext = vec![17, 0];
        ext.extend_from_slice(&((at as u16) | u16::from(more)).to_be_bytes());
        ext.extend_from_slice(&id.to_be_bytes());
        ext.extend_from_slice(&body[at..end]);
        let mut p = vec![0x60, 0, 0, 0];
        p.extend_from_slice(&(ext.len() as u16).to_be_bytes());
        p.extend_from_slice(&[44, 64]);
        p.extend_from_slice(&[0xfe, 0x80, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1]);
        p.extend_from_slice(&[0xfe, 0x80, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2]);
        p.extend_from_slice(&ext);
        out.push(p);
        at = end;
    }
    out
}

/// An Ethernet frame, with VLAN tags given as (TPID, VID), outermost first; padded to 60 bytes.
pub fn ethernet(ethertype: u16, tags: &[(u16, u16)], packet: &[u8]) -> Vec<u8> {
    let mut f = vec![
        0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0a, 0x0b, 0x0c, 0x0d, 0x0e, 0x0f,
    ];
    for &(tpid, vid) in tags {
        f.extend_from_slice(&tpid.to_be_bytes());
        f.extend_from_slice(&vid.to_be_bytes());
    }
    f.extend_from_slice(&ethertype.to_be_bytes());
    f.extend_from_slice(packet);
    if f.len() < 60 {
        f.resize(60, 0);
    }
    f
}

/// A Linux cooked (SLL, link type 113) frame.
pub fn sll(protocol: u16, packet: &[u8]) -> Vec<u8> {
    let mut f = vec![0, 0, 0, 1, 0, 6, 1, 2, 3, 4, 5, 6, 0, 0];
    f.extend_from_slice(&protocol.to_be_bytes());
    f.extend_from_slice(packet);
    f
}

/// A Linux cooked v2 (SLL2, link type 276) frame.
pub fn sll2(protocol: u16, packet: &[u8]) -> Vec<u8> {
    let mut f = protocol.to_be_bytes().to_vec();
    f.extend_from_slice(&[0, 0, 0, 0, 0, 3, 0, 1, 0, 6, 1, 2, 3, 4, 5, 6, 0, 0]);
    f.extend_from_slice(packet);
    f
}

/// A legacy pcap file.
pub fn pcap(linktype: u32, nanos: bool, big_endian: bool, records: &[(u64, Vec<u8>)]) -> Vec<u8> {
    let w32 = |v: u32| {
        if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let w16 = |v: u16| {
        if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let mut out = Vec::new();
    out.extend_from_slice(&w32(if nanos { 0xa1b2_3c4d } else { 0xa1b2_c3d4 }));
    out.extend_from_slice(&w16(2));
    out.extend_from_slice(&w16(4));
    out.extend_from_slice(&w32(0));
    out.extend_from_slice(&w32(0));
    out.extend_from_slice(&w32(65535));
    out.extend_from_slice(&w32(linktype));
    for (t_ns, frame) in records {
        let sec = (t_ns / 1_000_000_000) as u32;
        let sub = (t_ns % 1_000_000_000) as u32;
        out.extend_from_slice(&w32(sec));
        out.extend_from_slice(&w32(if nanos { sub } else { sub / 1000 }));
        out.extend_from_slice(&w32(frame.len() as u32));
        out.extend_from_slice(&w32(frame.len() as u32));
        out.extend_from_slice(frame);
    }
    out
}

/// A pcapng file builder.
pub struct PcapNg {
    pub bytes: Vec<u8>,
    big_endian: bool,
}

impl PcapNg {
    pub fn new(big_endian: bool) -> Self {
        let mut s = Self {
            bytes: Vec::new(),
            big_endian,
        };
        s.section();
        s
    }

    fn w32(&self, v: u32) -> [u8; 4] {
        if self.big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    }
    fn w16(&self, v: u16) -> [u8; 2] {
        if self.big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    }

    fn block(&mut self, block_type: u32, body: &[u8]) {
        let mut body = body.to_vec();
        while !body.len().is_multiple_of(4) {
            body.push(0);
        }
        let len = (12 + body.len()) as u32;
        let (t, l) = (self.w32(block_type), self.w32(len));
        self.bytes.extend_from_slice(&t);
        self.bytes.extend_from_slice(&l);
        self.bytes.extend_from_slice(&body);
        self.bytes.extend_from_slice(&l);
    }

    /// A new section header block (resets the interfaces).
    pub fn section(&mut self) {
        let mut body = Vec::new();
        body.extend_from_slice(&self.w32(0x1a2b_3c4d));
        body.extend_from_slice(&self.w16(1));
        body.extend_from_slice(&self.w16(0));
        body.extend_from_slice(&u64::MAX.to_le_bytes()); // section length unknown (-1)
        self.block(0x0a0d_0d0a, &body);
    }

    /// An interface description block; `tsresol` None leaves the default (µs).
    pub fn interface(&mut self, linktype: u16, tsresol: Option<u8>) {
        self.interface_with_offset(linktype, tsresol, None);
    }

    /// An interface description block with an `if_tsoffset` (seconds) option.
    pub fn interface_with_offset(
        &mut self,
        linktype: u16,
        tsresol: Option<u8>,
        offset_s: Option<i64>,
    ) {
        let mut body = Vec::new();
        body.extend_from_slice(&self.w16(linktype));
        body.extend_from_slice(&self.w16(0));
        body.extend_from_slice(&self.w32(65535));
        if let Some(r) = tsresol {
            body.extend_from_slice(&self.w16(9)); // if_tsresol
            body.extend_from_slice(&self.w16(1));
            body.extend_from_slice(&[r, 0, 0, 0]);
        }
        if let Some(offset) = offset_s {
            body.extend_from_slice(&self.w16(14)); // if_tsoffset
            body.extend_from_slice(&self.w16(8));
            let v = if self.big_endian {
                offset.to_be_bytes()
            } else {
                offset.to_le_bytes()
            };
            body.extend_from_slice(&v);
        }
        if tsresol.is_some() || offset_s.is_some() {
            body.extend_from_slice(&self.w16(0)); // opt_endofopt
            body.extend_from_slice(&self.w16(0));
        }
        self.block(1, &body);
    }

    /// An enhanced packet block with a raw timestamp in the interface's units.
    pub fn packet(&mut self, if_id: u32, ticks: u64, frame: &[u8]) {
        let mut body = Vec::new();
        body.extend_from_slice(&self.w32(if_id));
        body.extend_from_slice(&self.w32((ticks >> 32) as u32));
        body.extend_from_slice(&self.w32(ticks as u32));
        body.extend_from_slice(&self.w32(frame.len() as u32));
        body.extend_from_slice(&self.w32(frame.len() as u32));
        body.extend_from_slice(frame);
        self.block(6, &body);
    }

    /// A simple packet block (no interface id, no timestamp).
    pub fn simple_packet(&mut self, frame: &[u8]) {
        let mut body = Vec::new();
        body.extend_from_slice(&self.w32(frame.len() as u32));
        body.extend_from_slice(frame);
        self.block(3, &body);
    }

    /// A block of a type the reader ignores (a name resolution block, empty).
    pub fn other(&mut self) {
        let end = [0u8; 4];
        self.block(4, &end);
    }
}
