//! Fetching a sensor's metadata over its HTTP API: `GET /api/v1/sensor/metadata`, the endpoint
//! Ouster firmware 2.2 and later serves and the vendor SDK reads (`SensorHttpImp::metadata`). The
//! body is the vendor's nested metadata layout, which [`crate::SensorInfo`] parses; the text is
//! returned as the sensor sent it, so a recording or a state directory keeps exactly what the
//! sensor said.
//!
//! Firmware before 2.2 has no such endpoint (the SDK assembles the metadata there from several
//! older endpoints or the TCP command port): it answers 404, and the error says to save the
//! metadata file with the vendor's tools instead.
//!
//! The client is a minimal HTTP/1.1 GET on `std::net` (one request per connection,
//! `Connection: close`; bodies framed by `Content-Length`, `Transfer-Encoding: chunked` or the end
//! of the connection). A sensor on the vehicle network speaks plain HTTP; no TLS, proxy or
//! redirect is involved, so a general HTTP client crate would add code without adding function.
//!
//! A sensor that is still booting when the vehicle starts refuses connections or answers 5xx for
//! a while: [`fetch_metadata`] retries those until its deadline. A 4xx status or a body that is
//! not usable metadata is not transient and fails at once.

use crate::meta::{MetaError, SensorInfo};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// The sensor's metadata endpoint (firmware ≥ 2.2).
pub const METADATA_PATH: &str = "/api/v1/sensor/metadata";

/// The HTTP port when the host names none.
pub const DEFAULT_HTTP_PORT: u16 = 80;

/// Longest one attempt (connect, request, whole response) may take.
pub const ATTEMPT_TIMEOUT: Duration = Duration::from_secs(5);

/// Pause between attempts while the sensor is not answering yet.
pub const RETRY_INTERVAL: Duration = Duration::from_millis(500);

/// Largest response accepted, bytes (a 128-beam sensor's metadata is about 10 kB; a response
/// this large is not metadata).
pub const MAX_RESPONSE_BYTES: usize = 4 << 20;

/// Largest response head (status line and headers), bytes.
const MAX_HEAD_BYTES: usize = 16 << 10;

/// Why fetching the metadata failed. Every message names the host.
#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    /// The host could not be resolved or is malformed.
    #[error("sensor {host}: cannot resolve the address: {detail}")]
    Resolve {
        /// The host as configured.
        host: String,
        /// What went wrong.
        detail: String,
    },
    /// No usable answer before the deadline (the last attempt's failure is given).
    #[error(
        "sensor {host}: no metadata from http://{host}{METADATA_PATH} within {waited:?} ({attempts} attempts); last: {last}"
    )]
    Unreachable {
        /// The host as configured.
        host: String,
        /// Attempts made.
        attempts: u32,
        /// Time spent.
        waited: Duration,
        /// The last attempt's failure.
        last: String,
    },
    /// The sensor answered with a status that retrying does not change.
    #[error("sensor {host}: GET {METADATA_PATH} answered HTTP {status}{hint}")]
    Status {
        /// The host as configured.
        host: String,
        /// The HTTP status code.
        status: u16,
        /// What the status probably means.
        hint: &'static str,
    },
    /// The response is not HTTP, or its framing is broken.
    #[error("sensor {host}: bad HTTP response to GET {METADATA_PATH}: {detail}")]
    Protocol {
        /// The host as configured.
        host: String,
        /// What is wrong.
        detail: String,
    },
    /// The body is not metadata the driver can use.
    #[error("sensor {host}: the metadata from GET {METADATA_PATH} is unusable: {source}")]
    Metadata {
        /// The host as configured.
        host: String,
        /// The parse error (names the field).
        #[source]
        source: MetaError,
    },
}

/// One attempt's outcome when it did not produce a body.
#[derive(Debug)]
enum AttemptError {
    /// Worth another try (connection refused or reset, timeout, 5xx).
    Transient(String),
    /// The response is not HTTP or its framing is broken (not worth another try).
    Protocol(String),
    /// Not worth another try.
    Fatal(FetchError),
}

/// Fetches the metadata of the sensor at `host` (`name`, `a.b.c.d`, `name:port`, `[v6]:port`),
/// retrying connection failures, timeouts and 5xx answers until `deadline` has passed (at least
/// one attempt is made). Returns the body text after checking that it parses as metadata.
pub fn fetch_metadata(host: &str, deadline: Duration) -> Result<(String, SensorInfo), FetchError> {
    let start = Instant::now();
    let mut attempts = 0u32;
    loop {
        attempts += 1;
        let left = deadline.saturating_sub(start.elapsed());
        let budget = ATTEMPT_TIMEOUT.min(left).max(Duration::from_millis(100));
        let last = match attempt(host, budget) {
            Ok(body) => {
                let text = String::from_utf8(body).map_err(|e| FetchError::Metadata {
                    host: host.to_owned(),
                    source: MetaError::Invalid {
                        field: "$".into(),
                        expected: "UTF-8 JSON text".into(),
                        found: format!("invalid UTF-8 at byte {}", e.utf8_error().valid_up_to()),
                    },
                })?;
                let info =
                    SensorInfo::from_json_str(&text).map_err(|source| FetchError::Metadata {
                        host: host.to_owned(),
                        source,
                    })?;
                return Ok((text, info));
            }
            Err(AttemptError::Fatal(e)) => return Err(e),
            Err(AttemptError::Protocol(detail)) => {
                return Err(FetchError::Protocol {
                    host: host.to_owned(),
                    detail,
                });
            }
            Err(AttemptError::Transient(why)) => why,
        };
        let waited = start.elapsed();
        if waited + RETRY_INTERVAL >= deadline {
            return Err(FetchError::Unreachable {
                host: host.to_owned(),
                attempts,
                waited,
                last,
            });
        }
        if attempts == 1 || attempts.is_power_of_two() {
            tracing::info!(host, attempts, error = %last, "sensor not answering yet; retrying");
        }
        std::thread::sleep(RETRY_INTERVAL);
    }
}

/// The socket addresses of `host`, with [`DEFAULT_HTTP_PORT`] unless it names a port.
fn resolve(host: &str) -> Result<Vec<SocketAddr>, AttemptError> {
    let fatal = |detail: String| {
        AttemptError::Fatal(FetchError::Resolve {
            host: host.to_owned(),
            detail,
        })
    };
    // `[v6]`, `[v6]:port`, a bare v6 address, `name`, `name:port`.
    let (name, port) = if let Some(rest) = host.strip_prefix('[') {
        let Some((v6, after)) = rest.split_once(']') else {
            return Err(fatal("'[' without ']'".into()));
        };
        let port = match after.strip_prefix(':') {
            Some(p) => Some(p),
            None if after.is_empty() => None,
            None => return Err(fatal(format!("unexpected {after:?} after ']'"))),
        };
        (v6, port)
    } else if host.matches(':').count() > 1 {
        (host, None)
    } else {
        match host.split_once(':') {
            Some((n, p)) => (n, Some(p)),
            None => (host, None),
        }
    };
    let port = match port {
        None => DEFAULT_HTTP_PORT,
        Some(p) => p
            .parse::<u16>()
            .map_err(|_| fatal(format!("port {p:?} is not a number 0–65535")))?,
    };
    if name.is_empty() {
        return Err(fatal("empty host name".into()));
    }
    // A name that does not resolve may be mDNS not up yet on a booting vehicle: transient.
    let addrs: Vec<SocketAddr> = (name, port)
        .to_socket_addrs()
        .map_err(|e| AttemptError::Transient(format!("resolving {name}: {e}")))?
        .collect();
    if addrs.is_empty() {
        return Err(AttemptError::Transient(format!(
            "{name} resolved to no address"
        )));
    }
    Ok(addrs)
}

/// One GET, within `budget`.
fn attempt(host: &str, budget: Duration) -> Result<Vec<u8>, AttemptError> {
    let start = Instant::now();
    let addrs = resolve(host)?;
    let mut stream = None;
    let mut last = String::new();
    for a in &addrs {
        let left = budget.saturating_sub(start.elapsed());
        if left.is_zero() {
            break;
        }
        match TcpStream::connect_timeout(a, left) {
            Ok(s) => {
                stream = Some(s);
                break;
            }
            Err(e) => last = format!("connecting to {a}: {e}"),
        }
    }
    let Some(mut stream) = stream else {
        return Err(AttemptError::Transient(if last.is_empty() {
            "no time left to connect".into()
        } else {
            last
        }));
    };
    let transient = |what: &str| {
        let what = what.to_owned();
        move |e: std::io::Error| AttemptError::Transient(format!("{what}: {e}"))
    };
    let request = format!(
        "GET {METADATA_PATH} HTTP/1.1\r\nHost: {host}\r\nAccept: application/json\r\n\
         User-Agent: planecal-ouster\r\nConnection: close\r\n\r\n"
    );
    stream
        .set_write_timeout(Some(budget.saturating_sub(start.elapsed()).max(MIN_IO)))
        .map_err(transient("setting the write timeout"))?;
    stream
        .write_all(request.as_bytes())
        .map_err(transient("sending the request"))?;
    let response = read_response(&mut stream, start, budget)?;
    match response.status {
        200 => Ok(response.body),
        s if (500..600).contains(&s) => Err(AttemptError::Transient(format!(
            "HTTP {s} (the sensor may still be starting)"
        ))),
        status => Err(AttemptError::Fatal(FetchError::Status {
            host: host.to_owned(),
            status,
            hint: match status {
                404 => {
                    " (no metadata endpoint: firmware before 2.2? save the metadata with the \
                     vendor's tools and set lidar.metadata)"
                }
                _ => "",
            },
        })),
    }
}

/// Smallest socket timeout set (zero means "none" to the OS).
const MIN_IO: Duration = Duration::from_millis(10);

/// A parsed response.
#[derive(Debug)]
struct Response {
    status: u16,
    body: Vec<u8>,
}

/// How the body ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Framing {
    Length(usize),
    Chunked,
    Close,
}

/// Reads the response: the head, then the body by its framing, all within `budget` of `start`.
fn read_response(
    stream: &mut TcpStream,
    start: Instant,
    budget: Duration,
) -> Result<Response, AttemptError> {
    let mut buf: Vec<u8> = Vec::with_capacity(16 << 10);
    let mut eof = false;
    let mut chunk = [0u8; 8192];
    let mut read_more = |buf: &mut Vec<u8>, eof: &mut bool| -> Result<(), AttemptError> {
        let left = budget.saturating_sub(start.elapsed());
        if left.is_zero() {
            return Err(AttemptError::Transient(format!(
                "no complete response within {budget:?} ({} bytes so far)",
                buf.len()
            )));
        }
        stream
            .set_read_timeout(Some(left.max(MIN_IO)))
            .map_err(|e| AttemptError::Transient(format!("setting the read timeout: {e}")))?;
        match stream.read(&mut chunk) {
            Ok(0) => *eof = true,
            Ok(n) => {
                buf.extend_from_slice(chunk.get(..n).unwrap_or_default());
                if buf.len() > MAX_RESPONSE_BYTES {
                    return Err(protocol(format!(
                        "response larger than {MAX_RESPONSE_BYTES} bytes"
                    )));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                return Err(AttemptError::Transient(format!(
                    "reading the response ({} bytes so far): {e}",
                    buf.len()
                )));
            }
        }
        Ok(())
    };
    // The head.
    let head_end = loop {
        if let Some(i) = find(&buf, b"\r\n\r\n") {
            break i + 4;
        }
        if buf.len() > MAX_HEAD_BYTES {
            return Err(protocol(format!(
                "no end of the headers in the first {MAX_HEAD_BYTES} bytes"
            )));
        }
        if eof {
            return Err(if buf.is_empty() {
                // A server that accepts and closes at once is starting (or restarting).
                AttemptError::Transient("the connection closed before any response".into())
            } else {
                protocol(format!(
                    "the connection closed inside the headers ({} bytes: {:?})",
                    buf.len(),
                    preview(&buf)
                ))
            });
        }
        read_more(&mut buf, &mut eof)?;
    };
    let (head, _) = buf.split_at_checked(head_end).unwrap_or((&buf, &[]));
    let (status, framing) = parse_head(head)?;
    // The body.
    loop {
        let body = buf.get(head_end..).unwrap_or_default();
        match framing {
            Framing::Length(n) if body.len() >= n => {
                return Ok(Response {
                    status,
                    body: body.get(..n).unwrap_or_default().to_vec(),
                });
            }
            Framing::Chunked => {
                if let Some(decoded) = decode_chunked(body)? {
                    return Ok(Response {
                        status,
                        body: decoded,
                    });
                }
            }
            Framing::Close if eof => {
                return Ok(Response {
                    status,
                    body: body.to_vec(),
                });
            }
            _ => {}
        }
        if eof {
            return Err(protocol(format!(
                "the connection closed inside the body ({} bytes, framing {framing:?})",
                body.len()
            )));
        }
        read_more(&mut buf, &mut eof)?;
    }
}

fn protocol(detail: String) -> AttemptError {
    AttemptError::Protocol(detail)
}

/// The status code and the body framing of a response head.
fn parse_head(head: &[u8]) -> Result<(u16, Framing), AttemptError> {
    let text = std::str::from_utf8(head)
        .map_err(|_| protocol(format!("the headers are not text: {:?}", preview(head))))?;
    let mut lines = text.split("\r\n");
    let status_line = lines.next().unwrap_or_default();
    let mut parts = status_line.splitn(3, ' ');
    let version = parts.next().unwrap_or_default();
    if !version.starts_with("HTTP/1.") {
        return Err(protocol(format!(
            "not an HTTP/1.x status line: {:?}",
            preview(status_line.as_bytes())
        )));
    }
    let status = parts
        .next()
        .and_then(|s| s.parse::<u16>().ok())
        .filter(|s| (100..600).contains(s))
        .ok_or_else(|| protocol(format!("no status code in {status_line:?}")))?;
    let mut length = None;
    let mut chunked = false;
    for line in lines.filter(|l| !l.is_empty()) {
        let Some((name, value)) = line.split_once(':') else {
            return Err(protocol(format!("header line without ':': {line:?}")));
        };
        let value = value.trim();
        if name.eq_ignore_ascii_case("content-length") {
            let n = value
                .parse::<usize>()
                .map_err(|_| protocol(format!("Content-Length {value:?} is not a number")))?;
            if length.is_some_and(|l| l != n) {
                return Err(protocol("two different Content-Length headers".into()));
            }
            if n > MAX_RESPONSE_BYTES {
                return Err(protocol(format!(
                    "Content-Length {n} is larger than {MAX_RESPONSE_BYTES} bytes"
                )));
            }
            length = Some(n);
        } else if name.eq_ignore_ascii_case("transfer-encoding") {
            // RFC 9112 §6.1: chunked is the final coding when present; any other coding we
            // cannot decode.
            let last = value.rsplit(',').next().unwrap_or_default().trim();
            if last.eq_ignore_ascii_case("chunked") && !value.contains(',') {
                chunked = true;
            } else {
                return Err(protocol(format!("unsupported Transfer-Encoding {value:?}")));
            }
        }
    }
    // RFC 9112 §6.3: Transfer-Encoding overrides Content-Length.
    let framing = if chunked {
        Framing::Chunked
    } else if let Some(n) = length {
        Framing::Length(n)
    } else {
        Framing::Close
    };
    Ok((status, framing))
}

/// Decodes a chunked body: `None` while it is incomplete.
fn decode_chunked(mut data: &[u8]) -> Result<Option<Vec<u8>>, AttemptError> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = find(data, b"\r\n") else {
            return Ok(None);
        };
        let (line, rest) = data.split_at_checked(eol).unwrap_or((data, &[]));
        let rest = rest.get(2..).unwrap_or_default();
        let line = std::str::from_utf8(line)
            .map_err(|_| protocol("a chunk size line is not text".into()))?;
        // Chunk extensions (";name=value") are ignored.
        let size_text = line.split(';').next().unwrap_or_default().trim();
        let size = usize::from_str_radix(size_text, 16)
            .map_err(|_| protocol(format!("bad chunk size {size_text:?}")))?;
        if out.len().saturating_add(size) > MAX_RESPONSE_BYTES {
            return Err(protocol(format!(
                "chunked body larger than {MAX_RESPONSE_BYTES} bytes"
            )));
        }
        if size == 0 {
            // Trailer fields, then an empty line.
            let mut t = rest;
            loop {
                let Some(eol) = find(t, b"\r\n") else {
                    return Ok(None);
                };
                if eol == 0 {
                    return Ok(Some(out));
                }
                t = t.get(eol + 2..).unwrap_or_default();
            }
        }
        let Some((chunk, after)) = rest.split_at_checked(size) else {
            return Ok(None);
        };
        match after.get(..2) {
            None => return Ok(None),
            Some(b"\r\n") => {}
            Some(_) => return Err(protocol("a chunk is not followed by CRLF".into())),
        }
        out.extend_from_slice(chunk);
        data = after.get(2..).unwrap_or_default();
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// The start of some bytes, for an error message.
fn preview(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes.get(..80).unwrap_or(bytes)).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunked_bodies_decode_and_incomplete_ones_wait() {
        let body =
            b"4\r\nWiki\r\n6;ext=1\r\npedia \r\nE\r\nin \r\n\r\nchunks.\r\n0\r\nX-T: 1\r\n\r\n";
        assert_eq!(
            decode_chunked(body).unwrap().unwrap(),
            b"Wikipedia in \r\n\r\nchunks."
        );
        for cut in 0..body.len() {
            assert!(decode_chunked(&body[..cut]).unwrap().is_none(), "cut {cut}");
        }
        assert!(decode_chunked(b"zz\r\n").is_err());
        assert!(decode_chunked(b"2\r\nabX\r\n").is_err());
    }

    #[test]
    fn heads_give_status_and_framing() {
        let h = b"HTTP/1.1 200 OK\r\nContent-Length: 12\r\n\r\n";
        assert_eq!(parse_head(h).unwrap(), (200, Framing::Length(12)));
        let h = b"HTTP/1.1 200 OK\r\ncontent-length: 12\r\nTransfer-Encoding: chunked\r\n\r\n";
        assert_eq!(parse_head(h).unwrap(), (200, Framing::Chunked));
        let h = b"HTTP/1.0 404 Not Found\r\n\r\n";
        assert_eq!(parse_head(h).unwrap(), (404, Framing::Close));
        assert!(parse_head(b"SSH-2.0-OpenSSH\r\n\r\n").is_err());
        assert!(parse_head(b"HTTP/1.1 abc\r\n\r\n").is_err());
        assert!(
            parse_head(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: gzip, chunked\r\n\r\n").is_err()
        );
    }

    #[test]
    fn hosts_resolve_with_the_default_or_their_port() {
        let a = resolve("127.0.0.1").unwrap();
        assert_eq!(a, ["127.0.0.1:80".parse().unwrap()]);
        let a = resolve("127.0.0.1:8080").unwrap();
        assert_eq!(a, ["127.0.0.1:8080".parse().unwrap()]);
        let a = resolve("[::1]:81").unwrap();
        assert_eq!(a, ["[::1]:81".parse().unwrap()]);
        let a = resolve("::1").unwrap();
        assert_eq!(a, ["[::1]:80".parse().unwrap()]);
        assert!(matches!(
            resolve("1.2.3.4:http"),
            Err(AttemptError::Fatal(_))
        ));
        assert!(matches!(resolve("[::1"), Err(AttemptError::Fatal(_))));
    }
}
