//! Protocol adapters. They parse requests into the pipeline's types, map errors to status codes and encode
//! answers; no geometry here.

pub mod auth;
pub mod bounded_json;
pub mod connection_cap;
pub mod connections;
pub mod docs;
pub mod grpc;
pub mod grpc_codec;
pub mod grpc_gate;
pub mod grpc_handshake;
pub mod http;
pub mod kserve;
pub mod serving;
pub mod status;
pub mod v2_decode;
pub mod v2_http;
