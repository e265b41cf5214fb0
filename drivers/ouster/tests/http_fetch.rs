//! `ouster::http::fetch_metadata` against a local HTTP server (std `TcpListener`) serving a real
//! sensor's metadata file from `shared/data/ouster/metadata`: the body comes back byte for byte
//! whatever the framing (Content-Length, chunked in uneven pieces, end of connection), a sensor
//! that is down at first or answers 503 while booting is waited for, and a 404, a body that is not
//! metadata, a reply that is not HTTP, a body cut short and a sensor that never comes up each fail
//! with an error naming the host and what failed.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;

use ouster::SensorInfo;
use ouster::http::{FetchError, METADATA_PATH, fetch_metadata};
use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A firmware 2.5 sensor's metadata as `GET /api/v1/sensor/metadata` returns it (nested layout).
const META: &str = "ouster/metadata/2_5_0_os-992146000760-128.json";

fn metadata() -> Vec<u8> {
    std::fs::read(common::shared_data().join(META)).unwrap()
}

/// Reads one request head.
fn read_request(s: &mut TcpStream) -> String {
    let mut buf = Vec::new();
    let mut b = [0u8; 1024];
    while !buf.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = s.read(&mut b).unwrap();
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&b[..n]);
    }
    String::from_utf8(buf).unwrap()
}

/// Serves `replies` in order, one per connection, recording each request; a reply is written in
/// pieces with small pauses so the client reads it across many `read` calls.
fn serve(
    listener: TcpListener,
    replies: Vec<Vec<u8>>,
) -> (JoinHandle<()>, Arc<Mutex<Vec<String>>>) {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = Arc::clone(&seen);
    let h = std::thread::spawn(move || {
        for reply in replies {
            let (mut s, _) = listener.accept().unwrap();
            let req = read_request(&mut s);
            log.lock().unwrap().push(req);
            for piece in reply.chunks(1000) {
                if s.write_all(piece).is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            let _ = s.shutdown(Shutdown::Write);
        }
    });
    (h, seen)
}

fn with_length(status: &str, body: &[u8]) -> Vec<u8> {
    let mut r = format!(
        "HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    r.extend_from_slice(body);
    r
}

/// Chunked in pieces of 1, 7, 300, 4096 bytes, cycling (uneven on purpose), with an extension
/// on one chunk and a trailer.
fn chunked(body: &[u8]) -> Vec<u8> {
    let mut r = b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n".to_vec();
    let sizes = [1usize, 7, 300, 4096];
    let mut at = 0;
    let mut k = 0;
    while at < body.len() {
        let n = sizes[k % sizes.len()].min(body.len() - at);
        let ext = if k == 2 { ";x=y" } else { "" };
        r.extend_from_slice(format!("{n:X}{ext}\r\n").as_bytes());
        r.extend_from_slice(&body[at..at + n]);
        r.extend_from_slice(b"\r\n");
        at += n;
        k += 1;
    }
    r.extend_from_slice(b"0\r\nX-Trailer: 1\r\n\r\n");
    r
}

fn close_framed(body: &[u8]) -> Vec<u8> {
    let mut r = b"HTTP/1.0 200 OK\r\nContent-Type: application/json\r\n\r\n".to_vec();
    r.extend_from_slice(body);
    r
}

fn listener() -> (TcpListener, String) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let host = format!("127.0.0.1:{}", l.local_addr().unwrap().port());
    (l, host)
}

#[test]
fn the_body_comes_back_byte_for_byte_in_every_framing() {
    let body = metadata();
    let want = SensorInfo::from_json_str(std::str::from_utf8(&body).unwrap()).unwrap();
    for reply in [
        with_length("200 OK", &body),
        chunked(&body),
        close_framed(&body),
    ] {
        let (l, host) = listener();
        let (h, seen) = serve(l, vec![reply]);
        let (text, info) = fetch_metadata(&host, Duration::from_secs(10)).unwrap();
        h.join().unwrap();
        assert_eq!(text.as_bytes(), body.as_slice());
        assert_eq!(info.serial, want.serial);
        assert_eq!(info.init_id, want.init_id);
        let req = &seen.lock().unwrap()[0];
        assert!(
            req.starts_with(&format!("GET {METADATA_PATH} HTTP/1.1\r\n")),
            "{req}"
        );
        assert!(req.contains(&format!("\r\nHost: {host}\r\n")), "{req}");
    }
}

/// A sensor still booting: the port refuses connections for a while, then the server answers 503
/// twice, then the metadata. The fetch waits it out within its deadline.
#[test]
fn a_booting_sensor_is_waited_for() {
    let (l, host) = listener();
    let addr = l.local_addr().unwrap();
    drop(l); // down: connections are refused
    let body = metadata();
    let up = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(1200));
        let l = TcpListener::bind(addr).unwrap();
        let busy = with_length("503 Service Unavailable", b"{\"error\": \"starting\"}");
        serve(l, vec![busy.clone(), busy, with_length("200 OK", &body)])
    });
    let start = Instant::now();
    let (text, _) = fetch_metadata(&host, Duration::from_secs(20)).unwrap();
    let (h, seen) = up.join().unwrap();
    h.join().unwrap();
    assert!(start.elapsed() >= Duration::from_millis(1200));
    assert_eq!(text.as_bytes(), metadata().as_slice());
    assert_eq!(seen.lock().unwrap().len(), 3);
}

#[test]
fn a_sensor_that_never_answers_fails_at_the_deadline_naming_it() {
    let (l, host) = listener();
    drop(l);
    let start = Instant::now();
    let e = fetch_metadata(&host, Duration::from_millis(1600)).unwrap_err();
    let waited = start.elapsed();
    assert!(
        waited >= Duration::from_millis(1000) && waited < Duration::from_secs(8),
        "{waited:?}"
    );
    let FetchError::Unreachable { attempts, .. } = &e else {
        panic!("{e:?}");
    };
    assert!(*attempts >= 2, "{e}");
    let msg = e.to_string();
    assert!(msg.contains(&host) && msg.contains("refused"), "{msg}");
}

#[test]
fn not_found_is_not_retried_and_says_what_it_means() {
    let (l, host) = listener();
    let (h, seen) = serve(l, vec![with_length("404 Not Found", b"not found")]);
    let e = fetch_metadata(&host, Duration::from_secs(20)).unwrap_err();
    h.join().unwrap();
    assert_eq!(seen.lock().unwrap().len(), 1);
    assert!(matches!(e, FetchError::Status { status: 404, .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains(&host) && msg.contains("404") && msg.contains("lidar.metadata"),
        "{msg}"
    );
}

#[test]
fn garbage_fails_naming_the_host_and_what_is_wrong() {
    let body = metadata();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        // HTTP fine, the body is not JSON.
        (
            with_length("200 OK", b"<html>hello</html>"),
            "not valid JSON",
        ),
        // JSON, but not metadata (a malformed file of the shared set: no sensor_info).
        (
            with_length(
                "200 OK",
                &std::fs::read(
                    common::shared_data()
                        .join("ouster/metadata/malformed/incomplete_no_sensor_info_nonlegacy.json"),
                )
                .unwrap(),
            ),
            "sensor_info",
        ),
        // Not HTTP at all.
        (
            b"SSH-2.0-OpenSSH_9.6\r\n\r\n".to_vec(),
            "not an HTTP/1.x status line",
        ),
        // A body cut short of its Content-Length.
        (
            {
                let mut r = with_length("200 OK", &body);
                r.truncate(r.len() - 100);
                r
            },
            "closed inside the body",
        ),
        // A chunk size that is not hex.
        (
            b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n".to_vec(),
            "bad chunk size",
        ),
    ];
    for (reply, want) in cases {
        let (l, host) = listener();
        let (h, _) = serve(l, vec![reply]);
        let e = fetch_metadata(&host, Duration::from_secs(20)).unwrap_err();
        h.join().unwrap();
        let msg = format!(
            "{e}: {}",
            std::error::Error::source(&e)
                .map(|s| s.to_string())
                .unwrap_or_default()
        );
        assert!(
            msg.contains(&host) && msg.contains(want),
            "want {want:?}: {msg}"
        );
    }
}
