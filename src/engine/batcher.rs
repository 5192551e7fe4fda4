//! Dynamic batching: one queue and one task per model. Patches from concurrent requests wait in a bounded
//! queue; the task takes up to `max_batch` of them, waiting at most `max_delay` for the batch to fill,
//! and runs the batch on a blocking thread. A patch whose requester has gone (its receiver dropped) is
//! discarded before it runs.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use super::model::OnnxModel;
use crate::error::Error;
use crate::metrics::Metrics;

#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub max_delay: Duration,
    /// Patches that may wait in the queue; beyond it new requests are refused (overload).
    pub queue_capacity: usize,
}

/// What one patch got back.
#[derive(Debug)]
pub struct PatchResult {
    /// `patch_points * 3` normals or `patch_points` logits.
    pub values: Vec<f32>,
    /// Time from enqueue to the start of its batch.
    pub queued: Duration,
    /// Duration of the batch it ran in, and that batch's id (to count shared batches once).
    pub inference: Duration,
    pub batch_id: u64,
}

struct Job {
    points: Vec<f32>,
    enqueued: Instant,
    reply: oneshot::Sender<Result<PatchResult, Error>>,
}

#[derive(Clone)]
pub struct Batcher {
    name: Arc<str>,
    tx: mpsc::Sender<Job>,
    depth: prometheus::IntGauge,
}

impl Batcher {
    /// Start the batching task for `model` on the current tokio runtime.
    pub fn spawn(name: String, model: Arc<OnnxModel>, config: BatchConfig, metrics: Metrics) -> Self {
        let (tx, rx) = mpsc::channel(config.queue_capacity.max(1));
        let name: Arc<str> = name.into();
        let depth = metrics.queue_depth.with_label_values(&[&name]);
        tokio::spawn(run(name.clone(), model, config, rx, metrics));
        Self { name, tx, depth }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Patches waiting right now.
    pub fn depth(&self) -> usize {
        // Not exact under concurrency, which is fine for a gauge.
        self.tx.max_capacity() - self.tx.capacity()
    }

    /// Queue `patches` (each `patch_points * 3` floats). A request is admitted only if the queue has room for
    /// its first patch right now, otherwise it is refused with [`Error::Overloaded`]; once admitted, its
    /// remaining patches wait for room (back-pressure) so that one large cloud is not refused halfway.
    /// Dropping the returned receivers withdraws the patches that have not run yet.
    pub async fn submit(
        &self,
        patches: impl IntoIterator<Item = Vec<f32>>,
    ) -> Result<Vec<oneshot::Receiver<Result<PatchResult, Error>>>, Error> {
        let mut receivers = Vec::new();
        for (i, points) in patches.into_iter().enumerate() {
            let (reply, rx) = oneshot::channel();
            let job = Job { points, enqueued: Instant::now(), reply };
            if i == 0 {
                self.tx.try_send(job).map_err(|e| match e {
                    mpsc::error::TrySendError::Full(_) => Error::Overloaded { queue: self.name.to_string() },
                    mpsc::error::TrySendError::Closed(_) => Error::Internal(format!("the {} batcher has stopped", self.name)),
                })?;
            } else {
                self.tx.send(job).await.map_err(|_| Error::Internal(format!("the {} batcher has stopped", self.name)))?;
            }
            receivers.push(rx);
        }
        self.depth.set(self.depth() as i64);
        Ok(receivers)
    }
}

async fn run(name: Arc<str>, model: Arc<OnnxModel>, config: BatchConfig, mut rx: mpsc::Receiver<Job>, metrics: Metrics) {
    let n = model.card.patch_points;
    let per_patch = match model.card.task {
        super::Task::Normals => n * 3,
        super::Task::Sharp => n,
    };
    let mut batch_id = 0u64;
    let depth = metrics.queue_depth.with_label_values(&[&name]);
    while let Some(first) = rx.recv().await {
        let mut jobs = vec![first];
        let deadline = tokio::time::Instant::now() + config.max_delay;
        while jobs.len() < config.max_batch.max(1) {
            match rx.try_recv() {
                Ok(job) => jobs.push(job),
                Err(mpsc::error::TryRecvError::Disconnected) => break,
                Err(mpsc::error::TryRecvError::Empty) => {
                    if config.max_delay.is_zero() {
                        break;
                    }
                    match tokio::time::timeout_at(deadline, rx.recv()).await {
                        Ok(Some(job)) => jobs.push(job),
                        _ => break,
                    }
                }
            }
        }
        depth.set((rx.max_capacity() - rx.capacity()) as i64);

        let before = jobs.len();
        jobs.retain(|j| !j.reply.is_closed());
        let dropped = before - jobs.len();
        if dropped > 0 {
            metrics.patches_dropped.with_label_values(&[&name]).inc_by(dropped as u64);
        }
        if jobs.is_empty() {
            continue;
        }

        batch_id += 1;
        let b = jobs.len();
        let started = Instant::now();
        let mut input = Vec::with_capacity(b * n * 3);
        for job in &jobs {
            input.extend_from_slice(&job.points);
        }
        metrics.batch_size.with_label_values(&[&name]).observe(b as f64);
        for job in &jobs {
            metrics.queue_seconds.with_label_values(&[&name]).observe(started.duration_since(job.enqueued).as_secs_f64());
        }
        let m = model.clone();
        // spawn_blocking turns a panic inside ONNX Runtime glue into a JoinError instead of killing the task.
        let result = tokio::task::spawn_blocking(move || m.run(input, b, n)).await;
        let elapsed = started.elapsed();
        metrics.inference_seconds.with_label_values(&[&name]).observe(elapsed.as_secs_f64());
        match result {
            Ok(Ok(values)) => {
                for (job, chunk) in jobs.into_iter().zip(values.chunks_exact(per_patch)) {
                    let _ = job.reply.send(Ok(PatchResult {
                        values: chunk.to_vec(),
                        queued: started.duration_since(job.enqueued),
                        inference: elapsed,
                        batch_id,
                    }));
                }
            }
            Ok(Err(message)) => {
                tracing::error!(model = %name, %message, "batch failed");
                for job in jobs {
                    let _ = job.reply.send(Err(Error::Inference(message.clone())));
                }
            }
            Err(join) => {
                tracing::error!(model = %name, error = %join, "batch panicked");
                for job in jobs {
                    let _ = job.reply.send(Err(Error::Internal(format!("inference of {name} panicked"))));
                }
            }
        }
    }
    tracing::debug!(model = %name, "batcher stopped");
}
