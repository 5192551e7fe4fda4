//! The one serving path every protocol adapter shares: readiness (the pipeline appears once models have
//! loaded), the request timeout and the request/error counters. Every prediction of every protocol (`/v1`
//! HTTP, geoattn gRPC, KServe v2 over HTTP and gRPC) goes through [`Serving::predict`], i.e. through the one
//! [`Pipeline::predict`], and every outcome through [`Serving::counted`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::pipeline::{Pipeline, PredictRequest, Prediction};

/// Readiness in two steps, so that every readiness surface (HTTP `/ready`, `/v2/health/ready`, KServe
/// `ServerReady`, grpc.health.v1) flips from the client's point of view at once: the pipeline is
/// [installed](Readiness::install) first and serves requests from then on, the gRPC health service is told,
/// and only then is readiness [announced](Readiness::announce). A client that saw one probe say ready never
/// finds another one still loading.
#[derive(Clone, Default)]
pub struct Readiness {
    pipeline: Arc<OnceLock<Arc<Pipeline>>>,
    announced: Arc<AtomicBool>,
}

impl Readiness {
    pub fn install(&self, pipeline: Arc<Pipeline>) {
        let _ = self.pipeline.set(pipeline);
    }

    pub fn announce(&self) {
        assert!(self.pipeline.get().is_some(), "readiness announced before the pipeline was installed");
        self.announced.store(true, Ordering::Release);
    }

    /// The pipeline, once installed (requests need nothing more).
    pub fn pipeline(&self) -> Result<&Arc<Pipeline>> {
        self.pipeline.get().ok_or(Error::NotReady)
    }

    /// What readiness probes report.
    pub fn is_ready(&self) -> bool {
        self.announced.load(Ordering::Acquire)
    }
}

/// The fields are private, so that adapters time and count requests only through the methods below.
#[derive(Clone)]
pub struct Serving {
    readiness: Readiness,
    metrics: Metrics,
    request_timeout: Duration,
}

impl Serving {
    pub fn new(readiness: Readiness, metrics: Metrics, request_timeout: Duration) -> Self {
        Self { readiness, metrics, request_timeout }
    }

    pub fn pipeline(&self) -> Result<Arc<Pipeline>> {
        self.readiness.pipeline().cloned()
    }

    pub fn is_ready(&self) -> bool {
        self.readiness.is_ready()
    }

    /// The server's metrics (for `/metrics`, and the access checks in front of the adapters).
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// One prediction under the request timeout, counted as `protocol` in the metrics. The caller hands the
    /// request's outcome to [`Serving::counted`].
    pub async fn predict(&self, protocol: &str, request: PredictRequest) -> Result<Prediction> {
        let pipeline = self.pipeline()?;
        self.metrics.count_request(protocol, &request.options.model, &pipeline.model_names());
        let timeout = self.request_timeout;
        tokio::time::timeout(timeout, pipeline.predict(request, None)).await.map_err(|_| Error::Timeout(timeout))?
    }

    /// `outcome`, its failure counted (and logged) once: every adapter hands each request's outcome through
    /// here, whichever step failed — reading its wire format, the prediction, or writing the answer.
    pub fn counted<T>(&self, outcome: Result<T>) -> Result<T> {
        if let Err(e) = &outcome {
            self.count_error(e);
        }
        outcome
    }

    /// Count (and log) a refused or failed request that is not a request's outcome: a stream's delivery.
    pub fn count_error(&self, e: &Error) {
        let kind = e.kind();
        self.metrics.count_error(kind);
        if kind.is_server_fault() {
            tracing::warn!(kind = kind.as_str(), error = %e, "request failed");
        } else {
            tracing::debug!(kind = kind.as_str(), error = %e, "request refused");
        }
    }
}
