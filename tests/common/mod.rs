//! Test harness: the real `geoattn` binary on a free port, and a minimal HTTP/1.1 client.
#![allow(dead_code)]

pub mod grpc;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_geoattn")
}

pub struct Server {
    child: Child,
    pub addr: SocketAddr,
    /// The gRPC address (second stdout line).
    pub grpc_addr: SocketAddr,
}

impl Server {
    /// Start `geoattn serve` on port 0 with the repository's models, plus `extra` flags; wait for /ready.
    pub fn start(extra: &[&str]) -> Server {
        let mut cmd = Command::new(bin());
        cmd.arg("serve")
            .args(["--http-addr", "127.0.0.1:0", "--models-dir"])
            .arg(repo().join("models"))
            .args(extra)
            .args(if extra.contains(&"--grpc-addr") { &[][..] } else { &["--grpc-addr", "127.0.0.1:0"][..] })
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        let mut child = cmd.spawn().expect("start geoattn");
        let stdout = child.stdout.take().unwrap();
        let mut stdout = BufReader::new(stdout);
        let mut listening = |scheme: &str| -> SocketAddr {
            let mut line = String::new();
            stdout.read_line(&mut line).expect("read the listening line");
            line.trim()
                .strip_prefix(&format!("geoattn listening on {scheme}://"))
                .unwrap_or_else(|| panic!("unexpected line {line:?}"))
                .parse()
                .unwrap()
        };
        let addr = listening("http");
        let grpc_addr = listening("grpc");
        std::thread::spawn(move || std::io::copy(&mut stdout, &mut std::io::sink()));
        let server = Server { child, addr, grpc_addr };
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            if let Ok(r) = server.try_request("GET", "/ready", &[], b"") {
                if r.status == 200 {
                    break;
                }
            }
            assert!(Instant::now() < deadline, "server not ready after 120 s");
            std::thread::sleep(Duration::from_millis(50));
        }
        server
    }

    pub fn get(&self, path: &str) -> Reply {
        self.request("GET", path, &[], b"")
    }

    /// The value of one Prometheus series of `/metrics` (`name{labels}`), 0 while the series is absent.
    pub fn metric(&self, series: &str) -> f64 {
        let text = self.get("/metrics").text();
        text.lines().find_map(|l| l.strip_prefix(series).and_then(|v| v.trim().parse().ok())).unwrap_or(0.0)
    }

    pub fn post(&self, path: &str, content_type: &str, body: &[u8]) -> Reply {
        self.request("POST", path, &[("Content-Type", content_type)], body)
    }

    pub fn post_json(&self, path: &str, body: &serde_json::Value) -> Reply {
        self.post(path, "application/json", &serde_json::to_vec(body).unwrap())
    }

    pub fn request(&self, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Reply {
        self.try_request(method, path, headers, body).unwrap_or_else(|e| panic!("{method} {path}: {e}"))
    }

    pub fn try_request(
        &self,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &[u8],
    ) -> std::io::Result<Reply> {
        let mut s = TcpStream::connect(self.addr)?;
        s.set_read_timeout(Some(Duration::from_secs(300)))?;
        let mut head = format!(
            "{method} {path} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\nContent-Length: {}\r\n",
            self.addr,
            body.len()
        );
        for (k, v) in headers {
            head += &format!("{k}: {v}\r\n");
        }
        head += "\r\n";
        s.write_all(head.as_bytes())?;
        // The server may answer (e.g. 413) and close before reading everything; the answer still counts.
        let _ = s.write_all(body);
        let mut raw = Vec::new();
        s.read_to_end(&mut raw)?;
        Reply::parse(&raw)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[derive(Debug)]
pub struct Reply {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn parse(raw: &[u8]) -> std::io::Result<Reply> {
        let bad = |m: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, m.to_string());
        let end = raw.windows(4).position(|w| w == b"\r\n\r\n").ok_or_else(|| bad("no header end"))?;
        let head = std::str::from_utf8(&raw[..end]).map_err(|_| bad("header not UTF-8"))?;
        let mut lines = head.split("\r\n");
        let status = lines
            .next()
            .and_then(|l| l.split(' ').nth(1))
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| bad("status line"))?;
        let headers: Vec<(String, String)> = lines
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
            .collect();
        let mut body = raw[end + 4..].to_vec();
        if headers.iter().any(|(k, v)| k == "transfer-encoding" && v.contains("chunked")) {
            body = dechunk(&body).ok_or_else(|| bad("bad chunked body"))?;
        }
        Ok(Reply { status, headers, body })
    }

    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.text()))
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    /// Assert an error answer: status, kind, and that the message mentions `needle`.
    pub fn assert_error(&self, status: u16, kind: &str, needle: &str) {
        assert_eq!(self.status, status, "{}", self.text());
        let v = self.json();
        assert_eq!(v["error"]["kind"], kind, "{v}");
        let message = v["error"]["message"].as_str().unwrap();
        assert!(message.contains(needle), "message {message:?} should mention {needle:?}");
    }
}

fn dechunk(mut b: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let eol = b.windows(2).position(|w| w == b"\r\n")?;
        let size = usize::from_str_radix(std::str::from_utf8(&b[..eol]).ok()?.split(';').next()?.trim(), 16).ok()?;
        b = &b[eol + 2..];
        if size == 0 {
            return Some(out);
        }
        out.extend_from_slice(b.get(..size)?);
        b = b.get(size + 2..)?;
    }
}

/// A tilted plane through the origin with unit normal `n`, `side` x `side` jittered grid points.
pub fn plane(side: usize, n: [f32; 3]) -> Vec<[f32; 3]> {
    let a = if n[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let u = normalize(cross(n, a));
    let v = cross(n, u);
    let mut s = 12345u64;
    let mut rnd = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut pts = Vec::new();
    for i in 0..side {
        for j in 0..side {
            let (x, y) = ((i as f32 + 0.8 * rnd()) / side as f32, (j as f32 + 0.8 * rnd()) / side as f32);
            pts.push([0, 1, 2].map(|k| x * u[k] + y * v[k]));
        }
    }
    pts
}

/// `m` points spread evenly over the unit sphere around the origin (a Fibonacci lattice).
pub fn sphere(m: usize) -> Vec<[f32; 3]> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..m)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f32 + 0.5) / m as f32;
            let r = (1.0 - y * y).sqrt();
            let t = golden * i as f32;
            [r * t.cos(), y, r * t.sin()]
        })
        .collect()
}

/// Points on the surface of the unit cube, an `n` x `n` grid per face.
pub fn cube(n: usize) -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    for face in 0..6 {
        let (axis, side) = (face / 2, (face % 2) as f32);
        for i in 0..=n {
            for j in 0..=n {
                let mut p = [0.0; 3];
                p[axis] = side;
                p[(axis + 1) % 3] = i as f32 / n as f32;
                p[(axis + 2) % 3] = j as f32 / n as f32;
                pts.push(p);
            }
        }
    }
    pts.sort_by(|a, b| a.partial_cmp(b).unwrap());
    pts.dedup();
    pts
}

pub fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

pub fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = dot(a, a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

pub fn points_json(points: &[[f32; 3]]) -> serde_json::Value {
    serde_json::json!(points)
}

pub fn normals_of(v: &serde_json::Value) -> Vec<[f32; 3]> {
    v["normals"]
        .as_array()
        .expect("normals")
        .iter()
        .map(|n| {
            let a = n.as_array().unwrap();
            assert_eq!(a.len(), 3);
            [0, 1, 2].map(|k| a[k].as_f64().unwrap() as f32)
        })
        .collect()
}

pub fn f32s_of(v: &serde_json::Value, key: &str) -> Vec<f32> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key} missing: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

pub fn raw_f32(points: &[[f32; 3]]) -> Vec<u8> {
    points.iter().flatten().flat_map(|c| c.to_le_bytes()).collect()
}

pub fn read_fixture(name: &str) -> Vec<u8> {
    std::fs::read(repo().join("tests/data").join(name)).unwrap()
}

pub fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("geoattn-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}
