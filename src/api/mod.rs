//! Protocol adapters. They parse requests into the pipeline's types, map errors to status codes and encode
//! answers; no geometry here.

pub mod docs;
pub mod http;
