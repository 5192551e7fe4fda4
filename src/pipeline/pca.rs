//! The classical model: PCA over each point's neighbourhood in the whole cloud, no tiling and no queue.

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{Orient, Outputs, PCA_MODEL, Pipeline, Prediction, Timings, apply_orient, cancellable, ms};
use crate::cancel::{Cancel, Cancelled};
use crate::error::Result;
use crate::geometry::knn::KnnIndex;
use crate::geometry::orient::SharpLabels;
use crate::geometry::pca::{PcaParams, noise_aware_threshold, pca_cancellable, sharp_probability};
use crate::geometry::{Point, UnitFrame, gather, morton_order, scatter};

impl Pipeline {
    pub(super) async fn run_pca(
        &self,
        points: Arc<Vec<Point>>,
        outputs: Outputs,
        how: Orient,
        cancel: &Cancel,
    ) -> Result<Prediction> {
        let params = self.config.pca;
        let classical = cancellable("pca", cancel, &self.metrics, move |stop| {
            classical(&points, params, outputs.normals.then_some(how), false, stop)
        })
        .await?;
        let Classical { normals, probability, orient_confidence, t_pca, t_orient, .. } = classical;
        self.observe_stage("pca", t_pca);
        self.observe_stage("orient", t_orient);
        let sharp = probability.iter().map(|&p| p >= 0.5).collect();
        Ok(Prediction {
            model: PCA_MODEL.into(),
            points: Vec::new(),
            patches: 0,
            normals: outputs.normals.then_some(normals),
            sharp: outputs.sharp.then_some(sharp),
            sharp_probability: outputs.sharp.then_some(probability),
            orient_confidence,
            file: Default::default(),
            // The whole cloud is one kNN computation: no tiling, no queue.
            timings: Timings { inference: ms(t_pca), orient: ms(t_orient), ..Timings::default() },
        })
    }
}

/// What the classical model gives one cloud.
pub(super) struct Classical {
    pub normals: Vec<Point>,
    /// The noise-aware labels (what the model answers).
    pub probability: Vec<f32>,
    /// The fixed threshold's labels, which orientation reads on a clean cloud, where asked for.
    pub fixed: Option<Vec<f32>>,
    pub orient_confidence: Option<Vec<f32>>,
    pub t_pca: Duration,
    pub t_orient: Duration,
}

/// PCA normals and sharp labels of `points`, oriented `how` where given; with `keep_fixed`, the fixed threshold's
/// labels too.
pub(super) fn classical(
    points: &[Point],
    params: PcaParams,
    how: Option<Orient>,
    keep_fixed: bool,
    stop: &Cancel,
) -> std::result::Result<Classical, Cancelled> {
    let t = Instant::now();
    // In the cloud's unit frame, as the learned models' passes: squared distances and covariances of a
    // cloud at 1e20 (or 1e-20) would overflow (underflow) f32, and the answer does not change under it.
    let frame = UnitFrame::of(points);
    let unit = frame.apply_all(points);
    let how = match how {
        Some(Orient::Viewpoint(v)) => Some(Orient::Viewpoint(frame.apply(v))),
        other => other,
    };
    // The stage runs on a copy in Morton order, so that the neighbour searches and covariances (and
    // the orientation after them) read memory close to what they just read: in arrival order a
    // cloud larger than the caches is read at random.
    let order = morton_order(&unit);
    let sorted = gather(&order, &unit);
    drop(unit);
    let index = KnnIndex::new(&sorted);
    let out = pca_cancellable(&sorted, &index, params.k, stop)?;
    drop(index);
    let labels = |threshold: f32| -> Vec<f32> {
        out.surface_variation.iter().map(|&s| sharp_probability(s, threshold)).collect()
    };
    let probability = labels(noise_aware_threshold(&out.surface_variation, &params));
    // Orientation reads the fixed threshold's labels on a clean cloud, which it was tuned with: on a clean part
    // with many curved faces (or a blade thinner than the sampling) the cloud's noise floor lifts the threshold,
    // and the patches orientation joins across the fewer sharp points then can flip a whole component
    // (bench/orient_abc.py, 00009724). On a noisy cloud the fixed threshold calls every point sharp, and the
    // noise-aware labels are what it reads.
    let fixed = (keep_fixed || matches!(how, Some(Orient::Consistent))).then(|| labels(params.sharp_threshold));
    let t_pca = t.elapsed();
    let mut normals = out.normals;
    let t = Instant::now();
    let mut confidence = None;
    if let Some(how) = how {
        let sharp = fixed.as_deref().map(|clean| SharpLabels { clean, noisy: &probability });
        confidence = apply_orient(&sorted, &mut normals, sharp, how, Some(out.neighbours), stop)?;
    }
    let t_orient = t.elapsed();
    let t = Instant::now();
    let normals = scatter(&order, &normals);
    let probability = scatter(&order, &probability);
    let fixed = if keep_fixed { fixed.map(|f| scatter(&order, &f)) } else { None };
    let orient_confidence = confidence.map(|c| scatter(&order, &c));
    Ok(Classical { normals, probability, fixed, orient_confidence, t_pca: t_pca + t.elapsed(), t_orient })
}
