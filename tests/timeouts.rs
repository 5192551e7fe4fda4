//! Connection limits on both ports, seen from a raw TCP client: half-sent headers, stalled bodies, idle
//! connections and gRPC connections that never send the HTTP/2 preface are closed within their timeouts.

mod common;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use common::Server;

/// The header and body timeouts; the idle timeout is several times longer, so that a connection closed at the
/// wrong one of them is told apart.
const TIMEOUT_S: f64 = 1.0;
const IDLE_S: f64 = 6.0;
/// What the server may take past a deadline to close (scheduling, a loaded machine).
const SLACK_S: f64 = 2.0;
/// How long a test waits for the server to close before calling it held open.
const PATIENCE: Duration = Duration::from_secs(20);

fn server() -> Server {
    let t = TIMEOUT_S.to_string();
    Server::start(&[
        "--header-read-timeout-s",
        &t,
        "--body-read-timeout-s",
        &t,
        "--idle-timeout-s",
        &IDLE_S.to_string(),
        "--request-timeout-s",
        "60",
    ])
}

fn connect(addr: SocketAddr) -> TcpStream {
    let s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(PATIENCE)).unwrap();
    s
}

/// Everything the server sends until it closes the connection, and when it closed it (from `since`).
/// Panics when the server holds the connection open past [`PATIENCE`].
fn read_until_closed(s: &mut TcpStream, since: Instant) -> (Vec<u8>, Duration) {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return (got, since.elapsed()),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                panic!("the connection was still open after {PATIENCE:?}; received {:?}", String::from_utf8_lossy(&got))
            }
            // A reset is a close too.
            Err(_) => return (got, since.elapsed()),
        }
    }
}

/// Closed at `timeout_s` (not before, and not much after: in particular not at a longer timeout).
fn assert_closed_at(what: &str, closed_after: Duration, timeout_s: f64) {
    assert!(closed_after >= Duration::from_secs_f64(timeout_s * 0.9), "{what}: closed too early ({closed_after:?})");
    assert!(
        closed_after <= Duration::from_secs_f64(timeout_s + SLACK_S),
        "{what}: closed after {closed_after:?}, past its {timeout_s} s timeout"
    );
}

fn assert_closed_after_the_timeout(what: &str, closed_after: Duration) {
    assert_closed_at(what, closed_after, TIMEOUT_S);
}

fn assert_closed_after_the_idle_timeout(what: &str, closed_after: Duration) {
    assert_closed_at(what, closed_after, IDLE_S);
}

#[test]
fn half_sent_headers_are_closed_within_the_header_timeout() {
    let server = server();
    for (what, sent) in [
        ("one byte", &b"P"[..]),
        ("half a request line", b"POST /v1/pre"),
        ("half a header", b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Le"),
    ] {
        let mut s = connect(server.addr);
        s.write_all(sent).unwrap();
        let t = Instant::now();
        let (_, after) = read_until_closed(&mut s, t);
        assert_closed_after_the_timeout(what, after);
    }

    // A head that starts after the connection sat silent for a while has its own header timeout from its first byte.
    let mut s = connect(server.addr);
    std::thread::sleep(Duration::from_secs_f64(IDLE_S / 2.0));
    s.write_all(b"GET /heal").unwrap();
    let t = Instant::now();
    let (_, after) = read_until_closed(&mut s, t);
    assert_closed_after_the_timeout("a head started late", after);

    // Trickled one byte at a time, each well within the timeout: the whole head still has one timeout.
    let mut s = connect(server.addr);
    let head =
        b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nX-Padding: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa\r\n";
    let t = Instant::now();
    let mut sent = 0;
    for &b in head {
        if s.write_all(&[b]).is_err() {
            break;
        }
        sent += 1;
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(sent < head.len(), "the server let a trickled head run for {:?}", t.elapsed());
    let (_, after) = read_until_closed(&mut s, t);
    assert_closed_after_the_timeout("trickled header", after);
    assert_eq!(server.get("/health").status, 200);
}

#[test]
fn a_stalled_body_is_answered_408_and_closed() {
    let server = server();
    for path in ["/v1/predict?model=pca", "/v2/models/pca/infer"] {
        let mut s = connect(server.addr);
        let head = format!(
            "POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\nContent-Length: 1200\r\n\r\n"
        );
        s.write_all(head.as_bytes()).unwrap();
        s.write_all(&[0u8; 120]).unwrap();
        let t = Instant::now();
        let (answer, after) = read_until_closed(&mut s, t);
        let answer = String::from_utf8_lossy(&answer);
        assert!(answer.starts_with("HTTP/1.1 408"), "{path}: {answer}");
        assert!(answer.contains("did not arrive within"), "{path}: {answer}");
        assert_closed_after_the_timeout(path, after);
    }
    let r = server.post(
        "/v1/predict?model=pca",
        "application/octet-stream",
        &common::raw_f32(&common::plane(5, [0.0, 0.0, 1.0])),
    );
    assert_eq!(r.status, 200, "a body sent at once is not affected: {}", r.text());
    let r = server.get("/metrics");
    assert!(r.text().contains("geoattn_errors_total{kind=\"body_timeout\"} 2"), "{}", r.text());
}

#[test]
fn idle_connections_are_closed_within_the_idle_timeout() {
    let server = server();
    // A connection that never sends anything.
    let mut s = connect(server.addr);
    let t = Instant::now();
    let (_, after) = read_until_closed(&mut s, t);
    assert_closed_after_the_idle_timeout("silent connection", after);

    // A keep-alive connection after its answer.
    let mut s = connect(server.addr);
    s.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut answer = vec![0u8; 4096];
    let n = s.read(&mut answer).unwrap();
    assert!(String::from_utf8_lossy(&answer[..n]).starts_with("HTTP/1.1 200"));
    let t = Instant::now();
    let (_, after) = read_until_closed(&mut s, t);
    assert_closed_after_the_idle_timeout("keep-alive connection", after);
}

#[test]
fn grpc_connections_that_never_handshake_are_closed() {
    let server = server();
    for (what, sent) in [("one byte of a preface", &b"P"[..]), ("half a preface", b"PRI * HTTP/2.0\r\n")] {
        let mut s = connect(server.grpc_addr);
        s.write_all(sent).unwrap();
        let t = Instant::now();
        let (_, after) = read_until_closed(&mut s, t);
        assert_closed_after_the_timeout(what, after);
    }
    let mut s = connect(server.grpc_addr);
    let t = Instant::now();
    let (_, after) = read_until_closed(&mut s, t);
    assert_closed_after_the_idle_timeout("a gRPC connection that sends nothing", after);
}
