//! What the gRPC and KServe v2 adapters share: the readiness cell (the pipeline appears once models have
//! loaded), the request timeout and the request/error counters. Every prediction goes through
//! [`Serving::predict`], i.e. through the one [`Pipeline::predict`].

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::pipeline::{Pipeline, PredictRequest, Prediction};

/// Empty while the models load; set once.
pub type ReadyCell = Arc<OnceLock<Arc<Pipeline>>>;

#[derive(Clone)]
pub struct Serving {
    pub ready: ReadyCell,
    pub metrics: Metrics,
    pub request_timeout: Duration,
}

impl Serving {
    pub fn new(ready: ReadyCell, metrics: Metrics, request_timeout: Duration) -> Self {
        Self { ready, metrics, request_timeout }
    }

    pub fn pipeline(&self) -> Result<Arc<Pipeline>> {
        self.ready.get().cloned().ok_or(Error::NotReady)
    }

    pub fn is_ready(&self) -> bool {
        self.ready.get().is_some()
    }

    /// One prediction under the request timeout, counted as `protocol` in the metrics. The caller counts
    /// a failure once, with [`Serving::count_error`].
    pub async fn predict(&self, protocol: &str, request: PredictRequest) -> Result<Prediction> {
        let pipeline = self.pipeline()?;
        self.metrics.requests.with_label_values(&[protocol, &request.model]).inc();
        let timeout = self.request_timeout;
        tokio::time::timeout(timeout, pipeline.predict(request, None)).await.map_err(|_| Error::Timeout(timeout))?
    }

    /// Count (and log) a refused or failed request.
    pub fn count_error(&self, e: &Error) {
        self.metrics.errors.with_label_values(&[e.kind()]).inc();
        if matches!(e, Error::Inference(_) | Error::Internal(_)) {
            tracing::warn!(kind = e.kind(), error = %e, "request failed");
        } else {
            tracing::debug!(kind = e.kind(), error = %e, "request refused");
        }
    }
}
