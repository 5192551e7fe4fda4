//! Generated from `proto/` by build.rs: the messages and services of geoattn's own gRPC API and of KServe
//! v2. Its own module, so that the adapters of both APIs depend on it and not on each other.

pub mod geoattn {
    pub mod v1 {
        tonic::include_proto!("geoattn.v1");
    }
}
pub mod inference {
    tonic::include_proto!("inference");
}
/// Descriptors of both protos, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("geoattn_descriptor");
