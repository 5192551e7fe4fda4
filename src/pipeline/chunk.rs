//! One chunk of a cloud too large for memory (`crate::chunked`): the model's unoriented normals and sharp labels for
//! the chunk's own points, read in their halo of neighbouring points. Orientation comes later, over every chunk.

use std::sync::Arc;

use super::learned::LearnedJob;
use super::models::ModelKind;
use super::pca::{Classical, classical};
use super::{Orient, Outputs, Pipeline, cancellable};
use crate::cancel::Cancel;
use crate::error::Result;
use crate::geometry::Point;

/// A chunk's answer, for its first `own` points.
#[derive(Debug, Clone)]
pub struct ChunkAnswer {
    pub normals: Vec<Point>,
    /// What the model answers for `sharp_probability`.
    pub probability: Vec<f32>,
    /// The labels orientation reads on a clean cloud (pca's fixed threshold; a network's own labels).
    pub clean_probability: Vec<f32>,
    pub patches: usize,
}

impl Pipeline {
    /// Unoriented normals and sharp labels of the first `own` of `points` (the rest is their context), as the
    /// model would give them in the whole cloud where the context holds every neighbourhood they read.
    pub async fn predict_chunk(&self, model: &str, points: Vec<Point>, own: usize) -> Result<ChunkAnswer> {
        let model = self.model(model)?;
        let outputs = Outputs { normals: true, sharp: true };
        model.check_outputs(outputs)?;
        let cancel = Cancel::new();
        let _cancel_on_drop = cancel.on_drop();
        let _held = self.in_flight.take(points.len())?;
        match model.kind() {
            ModelKind::Classical => {
                let params = self.config.pca;
                let out = cancellable("pca", &cancel, &self.metrics, move |stop| {
                    classical(&points, params, None, true, stop)
                })
                .await?;
                let Classical { mut normals, mut probability, fixed, .. } = out;
                let mut clean_probability = fixed.expect("asked for");
                normals.truncate(own);
                probability.truncate(own);
                clean_probability.truncate(own);
                Ok(ChunkAnswer { normals, probability, clean_probability, patches: 0 })
            }
            ModelKind::Learned(m) => {
                let _in_flight = self.engine.in_flight.enter();
                let job = LearnedJob {
                    points: Arc::new(points),
                    answered: own,
                    outputs,
                    orient: Orient::None,
                    rotations: self.config.rotations,
                    refine: self.config.refine,
                };
                let prediction = self.run_learned(m, job, None, &cancel).await?;
                let mut normals = prediction.normals.expect("asked for");
                let mut probability = prediction.sharp_probability.expect("asked for");
                normals.truncate(own);
                probability.truncate(own);
                Ok(ChunkAnswer {
                    normals,
                    clean_probability: probability.clone(),
                    probability,
                    patches: prediction.patches,
                })
            }
        }
    }
}
