//! What the pipeline answers.

use std::sync::Arc;

use serde::Serialize;

use crate::formats;
use crate::geometry::Point;

/// Milliseconds per stage. `inference` sums the batches this request's patches ran in (shared with other
/// requests when batched together); `queue` is the rest of the model stage's wall time; `merge` is everything
/// between the networks' answers and orientation (the votes merged, the normals refined).
#[derive(Debug, Clone, Copy, Default, Serialize, utoipa::ToSchema)]
pub struct Timings {
    pub decode: f64,
    pub tiling: f64,
    pub queue: f64,
    pub inference: f64,
    pub merge: f64,
    pub orient: f64,
    pub total: f64,
}

impl Timings {
    /// Each stage by name, in the order a request goes through them: what every protocol reports.
    pub fn stages(&self) -> [(&'static str, f64); 7] {
        [
            ("decode", self.decode),
            ("tiling", self.tiling),
            ("queue", self.queue),
            ("inference", self.inference),
            ("merge", self.merge),
            ("orient", self.orient),
            ("total", self.total),
        ]
    }
}

#[derive(Debug, Clone)]
pub struct Prediction {
    pub model: String,
    pub points: Vec<Point>,
    pub patches: usize,
    pub normals: Option<Vec<Point>>,
    pub sharp: Option<Vec<bool>>,
    pub sharp_probability: Option<Vec<f32>>,
    /// Each normal's confidence in its sign, in [0, 1], where the normals were oriented (see
    /// [`orient_consistent`](crate::geometry::orient::orient_consistent) and
    /// [`orient_towards_viewpoint`](crate::geometry::orient::orient_towards_viewpoint)).
    pub orient_confidence: Option<Vec<f32>>,
    /// What the cloud's file held besides its points: the origin they are read less, sensors, the file itself.
    pub file: formats::FileContext,
    pub timings: Timings,
}

impl Prediction {
    pub fn annotated(&self) -> formats::Annotated<'_> {
        formats::Annotated {
            points: &self.points,
            normals: self.normals.as_deref(),
            sharp: self.sharp.as_deref(),
            sharp_probability: self.sharp_probability.as_deref(),
            orient_confidence: self.orient_confidence.as_deref(),
            file: &self.file,
        }
    }
}

/// Called with (patches done, patches total) as batches come back.
pub type Progress = Arc<dyn Fn(usize, usize) + Send + Sync>;
