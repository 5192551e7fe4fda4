//! Protocol adapters. They parse requests into the pipeline's types, predict through the one serving path
//! ([`serving::Serving`]), answer errors from the one status table ([`status`]) and encode answers; no
//! geometry here.

pub mod auth;
pub mod bounded_json;
pub mod connection_cap;
pub mod connections;
pub mod docs;
pub mod grpc;
pub mod grpc_codec;
pub mod grpc_gate;
pub mod grpc_handshake;
pub mod grpc_streaming;
pub mod http;
pub mod http_error;
pub mod kserve;
pub mod proto;
pub mod serving;
pub mod status;
pub mod viewer;
