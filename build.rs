//! Generates the gRPC code (tonic + prost) for `proto/geoattn/v1/pointcloud.proto` and
//! `proto/inference/grpc_service.proto`, plus the file descriptor set that server reflection serves, and the
//! ONNX model messages (`proto/onnx/onnx-ml.proto`, from the onnx package) the model loader rewrites.
//! protoc comes from `protoc-bin-vendored` unless `PROTOC` is set.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var_os("PROTOC").is_none() {
        // SAFETY: build scripts are single-threaded here; nothing else reads the environment concurrently.
        unsafe { std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?) };
    }
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let protos = ["proto/geoattn/v1/pointcloud.proto", "proto/inference/grpc_service.proto"];
    tonic_prost_build::configure()
        // prost's codec, behind a bound on the objects a message decodes into (src/api/grpc_codec.rs).
        .codec_path("crate::api::grpc_codec::BoundedProstCodec")
        .file_descriptor_set_path(out.join("geoattn_descriptor.bin"))
        .compile_protos(&protos, &["proto"])?;
    let onnx = "proto/onnx/onnx-ml.proto";
    tonic_prost_build::configure().build_client(false).build_server(false).compile_protos(&[onnx], &["proto"])?;
    for p in protos.iter().chain([&onnx]) {
        println!("cargo:rerun-if-changed={p}");
    }
    Ok(())
}
