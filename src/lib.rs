//! geoattn: unit normals and sharp-feature labels for every point of a 3D point cloud.
//!
//! Data flows one way: an adapter ([`api`]) turns a request into [`pipeline::PredictRequest`]; the
//! [`pipeline`] decodes it ([`formats`]), tiles the cloud into patches ([`geometry`]), runs them through
//! a model's dynamic batcher ([`engine`]), merges the per-patch votes, orients the normals and hands the
//! answer back to the adapter to encode.

pub mod cancel;
pub mod chunked;
pub mod error;
pub mod formats;
pub mod geometry;

pub use error::{Error, ErrorKind, Result};
pub mod api;
pub mod config;
pub mod engine;
pub mod memory;
pub mod metrics;
pub mod pipeline;
#[cfg(test)]
pub(crate) mod test_rng;
