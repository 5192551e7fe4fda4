//! The one entry point every protocol uses: request in, prediction out.
//!
//! decode → validate → tile → batch → model → merge → orient. CPU-heavy steps run on blocking threads; the
//! model step goes through each network's dynamic batcher. Dropping the `predict` future (client gone,
//! timeout) drops the patch receivers, which withdraws the request's patches that have not run yet, and
//! sets the request's [`Cancel`] flag, which stops the CPU stages already running on blocking threads.

pub mod budget;
#[cfg(test)]
mod cancel_tests;
mod chunk;
mod learned;
mod models;
mod pca;
mod prediction;
mod request;
pub mod scan;
#[cfg(test)]
mod tests;

use std::sync::Arc;
use std::time::{Duration, Instant};

pub use chunk::ChunkAnswer;
pub use models::{EngineSummary, ServedModel};
pub use prediction::{Prediction, Progress, Timings};
pub(crate) use request::Count;
pub use request::{Input, Orient, Outputs, PredictRequest, RefinePasses, RequestOptions, Rotations};

use self::budget::PointBudget;
use crate::cancel::{Cancel, Cancelled};
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::formats::{self, Cloud};
use crate::geometry::knn::NearestRows;
use crate::geometry::pca::PcaParams;
use crate::geometry::{Point, orient};
use crate::metrics::Metrics;
use models::ModelKind;

/// Name of the built-in classical model.
pub const PCA_MODEL: &str = "pca";
pub const DEFAULT_MODEL: &str = "ga";
/// Sigmoid probability at which a learned model calls a point sharp.
pub const LEARNED_SHARP_THRESHOLD: f32 = 0.5;

#[derive(Debug, Clone, Copy)]
pub struct PipelineConfig {
    pub max_points: usize,
    pub pca: PcaParams,
    /// Share of a patch that is its own cell (the rest is context): see `TilingParams::with_cell_fraction`.
    pub cell_fraction: f32,
    /// Rotated copies per patch for a request that names none.
    pub rotations: Rotations,
    /// Passes of the normal filter over a learned model's merged normals for a request that names none.
    pub refine: RefinePasses,
    /// The points all the requests in progress may hold together (at least `max_points`).
    pub max_points_in_flight: usize,
}

pub struct Pipeline {
    engine: Arc<Engine>,
    config: PipelineConfig,
    metrics: Metrics,
    /// Each request holds its cloud's points of it from decoding to its answer: the memory of every request in
    /// progress is bounded by it, however many connections send at once.
    in_flight: PointBudget,
}

/// Milliseconds, to the microsecond.
fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}

/// Run CPU-bound work off the async runtime; a panic becomes an internal error, not a dead server.
pub async fn blocking<T: Send + 'static>(what: &'static str, f: impl FnOnce() -> T + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f).await.map_err(|e| {
        tracing::error!(stage = what, error = %e, "blocking stage failed");
        Error::Internal(format!("{what} failed"))
    })
}

/// [`blocking`] for a stage that stops once `cancel` is set. The request's future is gone by then, so the
/// stop is counted (`requests_cancelled_total{stage}`) on the blocking thread, as the work ends.
async fn cancellable<T: Send + 'static>(
    what: &'static str,
    cancel: &Cancel,
    metrics: &Metrics,
    f: impl FnOnce(&Cancel) -> std::result::Result<T, Cancelled> + Send + 'static,
) -> Result<T> {
    let cancel = cancel.clone();
    let stopped = metrics.cancelled.with_label_values(&[what]);
    let result = blocking(what, move || {
        let result = f(&cancel);
        if result.is_err() {
            stopped.inc();
        }
        result
    });
    Ok(result.await??)
}

impl Pipeline {
    pub fn new(engine: Arc<Engine>, config: PipelineConfig, metrics: Metrics) -> Self {
        let in_flight = PointBudget::new(config.max_points_in_flight.max(config.max_points), "points-in-flight");
        Self { engine, config, metrics, in_flight }
    }

    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    pub async fn predict(&self, request: PredictRequest, progress: Option<Progress>) -> Result<Prediction> {
        use tracing::Instrument as _;
        let span = tracing::info_span!("predict", model = %crate::error::clip(&request.options.model), points = tracing::field::Empty);
        self.predict_in_span(request, progress).instrument(span).await
    }

    async fn predict_in_span(&self, request: PredictRequest, progress: Option<Progress>) -> Result<Prediction> {
        let started = Instant::now();
        // Dropped with this future, however it ends: a stage still running then stops at its next check.
        let cancel = Cancel::new();
        let _cancel_on_drop = cancel.on_drop();
        let PredictRequest { input, options: RequestOptions { model: name, outputs, orient, rotations, refine } } =
            request;
        let rotations = rotations.unwrap_or(self.config.rotations);
        let refine = refine.unwrap_or(self.config.refine);
        let model = self.model(&name)?;
        model.check_outputs(outputs)?;
        let max_points = self.config.max_points;
        let (Cloud { points, file }, decode, answered) = match input {
            Input::Encoded { format, bytes } => {
                let t = Instant::now();
                let cloud = blocking("decode", move || formats::decode(format, bytes, max_points)).await??;
                let answered = cloud.points.len();
                (cloud, t.elapsed(), answered)
            }
            Input::Points { points, decode } => {
                formats::validate(&points, max_points)?;
                let answered = points.len();
                (Cloud::plain(points), decode, answered)
            }
            Input::Around { points, answered, decode } => {
                formats::validate(&points, max_points)?;
                let answered = answered.min(points.len());
                (Cloud::plain(points), decode, answered)
            }
        };
        // Towards each point's own sensor: the models predict unoriented, the sensors turn them after.
        let sensors = match orient {
            Orient::Sensor => Some(file.sensors.clone().ok_or(Error::NoSensors)?),
            _ => None,
        };
        let model_orient = if sensors.is_some() { Orient::None } else { orient };
        self.metrics.stage_seconds.with_label_values(&["decode"]).observe(decode.as_secs_f64());
        tracing::Span::current().record("points", points.len());
        let _held = self.in_flight.take(points.len())?;
        let points = Arc::new(points);
        let mut prediction = match model.kind() {
            ModelKind::Classical => self.run_pca(points.clone(), outputs, model_orient, &cancel).await?,
            ModelKind::Learned(m) => {
                let _in_flight = self.engine.in_flight.enter();
                let orient = model_orient;
                let job = learned::LearnedJob { points: points.clone(), answered, outputs, orient, rotations, refine };
                self.run_learned(m, job, progress, &cancel).await?
            }
        };
        prediction.points = Arc::try_unwrap(points).unwrap_or_else(|shared| shared.to_vec());
        if let (Some(sensors), Some(normals)) = (sensors, prediction.normals.as_mut()) {
            let t = Instant::now();
            prediction.orient_confidence = Some(orient::orient_towards_sensors(&prediction.points, normals, &sensors));
            self.observe_stage("orient", t.elapsed());
            prediction.timings.orient = ms(t.elapsed());
        }
        prediction.file = file;
        prediction.model = name.clone();
        prediction.timings.decode = ms(decode);
        prediction.timings.total = ms(started.elapsed());
        self.metrics.points.with_label_values(&[&name]).inc_by(prediction.points.len() as u64);
        self.metrics.patches.with_label_values(&[&name]).inc_by(prediction.patches as u64);
        self.metrics.request_seconds.with_label_values(&[&name]).observe(started.elapsed().as_secs_f64());
        let t = &prediction.timings;
        tracing::debug!(
            patches = prediction.patches,
            tiling_ms = t.tiling,
            queue_ms = t.queue,
            inference_ms = t.inference,
            merge_ms = t.merge,
            total_ms = t.total,
            "predicted"
        );
        Ok(prediction)
    }

    fn observe_stage(&self, stage: &str, d: Duration) {
        self.metrics.stage_seconds.with_label_values(&[stage]).observe(d.as_secs_f64());
    }
}

/// `known`: neighbour lists the model already computed, if any (orientation reuses them). Returns each point's
/// confidence in its sign, where the normals were oriented.
fn apply_orient(
    points: &[Point],
    normals: &mut [Point],
    sharp_probability: Option<orient::SharpLabels>,
    how: Orient,
    known: Option<NearestRows>,
    stop: &Cancel,
) -> std::result::Result<Option<Vec<f32>>, Cancelled> {
    match how {
        Orient::None => Ok(None),
        Orient::Consistent => orient::orient_consistent_with(points, normals, sharp_probability, known, stop).map(Some),
        // One pass over the normals: nothing to stop.
        Orient::Viewpoint(v) => Ok(Some(orient::orient_towards_viewpoint(points, normals, v))),
        // The pipeline orients towards sensors itself, in the file's order (see `predict_in_span`).
        Orient::Sensor => Ok(None),
    }
}
