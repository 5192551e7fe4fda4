//! gRPC clients of the real binary and the clouds and messages the gRPC tests share.

use geoattn::api::grpc::proto::geoattn::v1 as pb;
use pb::point_cloud_service_client::PointCloudServiceClient;
use tonic::transport::Channel;

use super::Server;

pub type Point = [f32; 3];

pub async fn client(server: &Server) -> PointCloudServiceClient<Channel> {
    PointCloudServiceClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .expect("connect")
        .max_decoding_message_size(usize::MAX)
        .max_encoding_message_size(usize::MAX)
}

pub fn le_bytes(points: &[Point]) -> Vec<u8> {
    points.iter().flatten().flat_map(|c| c.to_le_bytes()).collect()
}

/// The inverse of [`le_bytes`].
pub fn points_of_le_bytes(raw: &[u8]) -> Vec<Point> {
    let f = |b: &[u8]| f32::from_le_bytes(b.try_into().unwrap());
    raw.chunks_exact(12).map(|c| [f(&c[0..4]), f(&c[4..8]), f(&c[8..12])]).collect()
}

/// n x n grid on z = 0.5 in [0, 1]^2, slightly jittered.
pub fn plane(n: usize) -> Vec<Point> {
    let mut out = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let jitter = ((i * 7919 + j * 104729) % 97) as f32 / 97.0 * 0.2 / n as f32;
            out.push([i as f32 / n as f32 + jitter, j as f32 / n as f32 - jitter, 0.5]);
        }
    }
    out
}

pub fn request(points: &[Point], model: &str) -> pb::PredictRequest {
    pb::PredictRequest { points_f32le: le_bytes(points), model: model.into(), ..Default::default() }
}

pub fn normals(r: &pb::PredictResponse) -> Vec<Point> {
    r.normals.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

pub fn dot(a: Point, b: Point) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn frame(id: u64, points: &[Point]) -> pb::Frame {
    pb::Frame { id, request: Some(request(points, "pca")), ..Default::default() }
}

/// Fraction of points whose (unoriented) normals agree within `degrees`.
pub fn agreement(a: &[Point], b: &[Point], degrees: f32) -> f64 {
    assert_eq!(a.len(), b.len());
    let cos = degrees.to_radians().cos();
    a.iter().zip(b).filter(|(x, y)| dot(**x, **y).abs() >= cos).count() as f64 / a.len() as f64
}

/// Points on the surface of the unit cube (grid on each face, shared edges once), jittered within the faces so
/// that no two neighbours are equally far (kNN ties would make answers depend on the order of the points).
pub fn jittered_cube(n: usize) -> Vec<Point> {
    let mut out: Vec<Point> = Vec::new();
    let mut s = 0x2545F4914F6CDD1Du64;
    let mut jitter = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.2 / n as f32
    };
    let g = |i: usize| i as f32 / (n - 1) as f32;
    for axis in 0..3 {
        for side in [0.0, 1.0] {
            for i in 0..n {
                for j in 0..n {
                    let mut p = [0.0; 3];
                    p[axis] = side;
                    p[(axis + 1) % 3] = g(i);
                    p[(axis + 2) % 3] = g(j);
                    if out.contains(&p) {
                        continue;
                    }
                    // Move interior grid points only, so the cube's edges stay straight.
                    for a in [(axis + 1) % 3, (axis + 2) % 3] {
                        let d = jitter();
                        if p[a] > 0.0 && p[a] < 1.0 {
                            p[a] += d;
                        }
                    }
                    out.push(p);
                }
            }
        }
    }
    out
}
