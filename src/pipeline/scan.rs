//! Scanner mode: the frames of a scan arrive one by one over a stream, and each is answered in the context
//! of every frame of its scan so far. A scan's first frame fixes its model and outputs; each frame's
//! viewpoint applies to that frame's points only; once the stream ends, every scan is predicted whole.

use std::collections::HashMap;
use std::ops::Range;
use std::sync::Mutex;
use std::time::Duration;

use super::{Input, Orient, Outputs, Pipeline, PredictRequest, Prediction};
use crate::error::{Error, Result};
use crate::geometry::{Point, orient};

/// One frame of a scan: its options and its decoded, validated points.
pub struct ScanFrame {
    pub model: String,
    pub outputs: Outputs,
    pub orient: Orient,
    pub points: Vec<Point>,
    /// How long decoding the points took.
    pub decode: Duration,
}

/// Where each frame's points lie in its scan's cloud, and the viewpoint they face (if any).
#[derive(Debug, Clone, Default)]
pub struct FrameViews(Vec<(Range<usize>, Option<Point>)>);

impl FrameViews {
    /// Orient the normals of each frame's rows towards that frame's viewpoint. The pipeline oriented the
    /// scan as a whole (consistently, or not at all): a viewpoint belongs to one frame's points only.
    pub fn orient(&self, prediction: &mut Prediction) {
        let Some(normals) = prediction.normals.as_mut() else { return };
        for (rows, viewpoint) in &self.0 {
            if let Some(v) = viewpoint {
                orient::orient_towards_viewpoint(&prediction.points[rows.clone()], &mut normals[rows.clone()], *v);
            }
        }
    }
}

/// A frame added to its scan: the request that predicts the scan so far, and this frame's place in it.
pub struct AddedFrame {
    pub request: PredictRequest,
    /// This frame's rows of the scan's prediction.
    pub rows: Range<usize>,
    pub views: FrameViews,
}

/// A scan once its stream has ended: the request that predicts it whole.
pub struct FinishedScan {
    pub scan_id: String,
    pub request: PredictRequest,
    pub views: FrameViews,
}

/// The points of one scan received so far.
struct Scan {
    points: Vec<Point>,
    views: FrameViews,
    model: String,
    outputs: Outputs,
    consistent: bool,
}

impl Scan {
    fn request(&self, points: Vec<Point>, decode: Duration) -> PredictRequest {
        PredictRequest {
            input: Input::Points { points, decode },
            model: self.model.clone(),
            outputs: self.outputs,
            orient: if self.consistent { Orient::Consistent } else { Orient::None },
        }
    }
}

#[derive(Default)]
struct State {
    by_id: HashMap<String, Scan>,
    /// Scan ids in the order their first frame came.
    order: Vec<String>,
}

/// The scans of one stream. Frames are added in arrival order, so that a frame's context is exactly the
/// frames of its scan before it.
pub struct StreamScans {
    state: Mutex<State>,
    /// The most points the scans of the stream may hold together.
    max_points: usize,
}

impl StreamScans {
    pub fn new(max_points: usize) -> Self {
        Self { state: Mutex::default(), max_points }
    }

    /// Add `frame` to the scan `scan_id`, refusing it when the stream would hold more points than its cap or
    /// the cloud limit, or when it starts a scan with a model that is not served.
    pub fn add(&self, pipeline: &Pipeline, scan_id: &str, frame: ScanFrame) -> Result<AddedFrame> {
        let max_points = pipeline.config().max_points;
        let mut state = self.state.lock().expect("scan state");
        let state = &mut *state;
        // All the scans of one stream together stay within the stream's cap and the cloud limit: each frame
        // re-predicts its scan's whole context, so the cap bounds the work one stream can ask for.
        let held: usize = state.by_id.values().map(|s| s.points.len()).sum();
        let count = held + frame.points.len();
        if count > self.max_points.min(max_points) {
            return Err(if self.max_points < max_points {
                Error::StreamPointsExceeded { count, max: self.max_points }
            } else {
                Error::TooManyPoints { count, max: max_points }
            });
        }
        if !state.by_id.contains_key(scan_id) {
            // The first frame fixes the scan's model and outputs; check the model before keeping any point.
            pipeline.model(&frame.model)?;
            state.order.push(scan_id.to_string());
            state.by_id.insert(
                scan_id.to_string(),
                Scan {
                    points: Vec::new(),
                    views: FrameViews::default(),
                    model: frame.model,
                    outputs: frame.outputs,
                    consistent: frame.orient == Orient::Consistent,
                },
            );
        }
        let scan = state.by_id.get_mut(scan_id).expect("inserted above");
        let start = scan.points.len();
        scan.points.extend_from_slice(&frame.points);
        let rows = start..scan.points.len();
        let viewpoint = match frame.orient {
            Orient::Viewpoint(v) => Some(v),
            _ => None,
        };
        scan.views.0.push((rows.clone(), viewpoint));
        let request = scan.request(scan.points.clone(), frame.decode);
        Ok(AddedFrame { request, rows: rows.clone(), views: FrameViews(vec![(rows, viewpoint)]) })
    }

    /// Every scan, in the order its first frame came; the stream holds none after.
    pub fn finish(&self) -> Vec<FinishedScan> {
        let mut state = std::mem::take(&mut *self.state.lock().expect("scan state"));
        let order = std::mem::take(&mut state.order);
        order
            .into_iter()
            .filter_map(|scan_id| {
                let mut scan = state.by_id.remove(&scan_id)?;
                let points = std::mem::take(&mut scan.points);
                Some(FinishedScan { request: scan.request(points, Duration::ZERO), views: scan.views, scan_id })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::engine::Engine;
    use crate::geometry::pca::PcaParams;
    use crate::metrics::Metrics;
    use crate::pipeline::{PCA_MODEL, PipelineConfig};

    fn pipeline(max_points: usize) -> Pipeline {
        let config = PipelineConfig { max_points, pca: PcaParams::default() };
        Pipeline::new(Arc::new(Engine::classical_only()), config, Metrics::new())
    }

    fn frame(model: &str, points: usize, orient: Orient) -> ScanFrame {
        let points = (0..points).map(|i| [i as f32, (i * i % 7) as f32, 0.0]).collect();
        ScanFrame { model: model.into(), outputs: Outputs::default(), orient, points, decode: Duration::ZERO }
    }

    fn context(added: &AddedFrame) -> usize {
        match &added.request.input {
            Input::Points { points, .. } => points.len(),
            Input::Encoded { .. } => panic!("scans hand the pipeline points"),
        }
    }

    #[test]
    fn each_frame_is_predicted_with_the_frames_of_its_scan_before_it() {
        let (p, scans) = (pipeline(1000), StreamScans::new(1000));
        let first = scans.add(&p, "a", frame(PCA_MODEL, 10, Orient::Consistent)).unwrap();
        let other = scans.add(&p, "b", frame(PCA_MODEL, 4, Orient::None)).unwrap();
        let second = scans.add(&p, "a", frame("ignored after the first frame", 5, Orient::None)).unwrap();
        assert_eq!((first.rows.clone(), context(&first)), (0..10, 10));
        assert_eq!((other.rows.clone(), context(&other)), (0..4, 4));
        assert_eq!((second.rows.clone(), context(&second)), (10..15, 15));
        // The first frame fixed the scan's model and its consistent orientation.
        assert_eq!((second.request.model.as_str(), second.request.orient), (PCA_MODEL, Orient::Consistent));

        let finished = scans.finish();
        let ids: Vec<&str> = finished.iter().map(|s| s.scan_id.as_str()).collect();
        assert_eq!(ids, ["a", "b"], "in the order the scans began");
        assert_eq!(finished[0].views.0.len(), 2);
        assert!(scans.finish().is_empty(), "a finished stream holds no scan");
    }

    #[test]
    fn a_stream_holds_at_most_its_cap_and_the_cloud_limit() {
        let p = pipeline(100);
        let capped = StreamScans::new(30);
        capped.add(&p, "a", frame(PCA_MODEL, 20, Orient::None)).unwrap();
        let e = capped.add(&p, "b", frame(PCA_MODEL, 11, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::StreamPointsExceeded { count: 31, max: 30 }), "{e}");
        let uncapped = StreamScans::new(usize::MAX);
        uncapped.add(&p, "a", frame(PCA_MODEL, 60, Orient::None)).unwrap();
        let e = uncapped.add(&p, "a", frame(PCA_MODEL, 41, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::TooManyPoints { count: 101, max: 100 }), "{e}");
    }

    #[test]
    fn a_scan_of_an_unknown_model_keeps_no_point() {
        let (p, scans) = (pipeline(1000), StreamScans::new(1000));
        let e = scans.add(&p, "a", frame("nope", 10, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::UnknownModel { .. }), "{e}");
        let next = scans.add(&p, "a", frame(PCA_MODEL, 3, Orient::None)).unwrap();
        assert_eq!((next.rows.clone(), context(&next)), (0..3, 3));
    }

    #[test]
    fn a_viewpoint_orients_its_own_frame_only() {
        let points = vec![[0.0, 0.0, 0.0]; 4];
        let mut prediction = Prediction {
            model: PCA_MODEL.into(),
            points,
            patches: 0,
            normals: Some(vec![[0.0, 0.0, 1.0]; 4]),
            sharp: None,
            sharp_probability: None,
            timings: Default::default(),
        };
        FrameViews(vec![(0..2, Some([0.0, 0.0, -5.0])), (2..4, None)]).orient(&mut prediction);
        let z: Vec<f32> = prediction.normals.unwrap().iter().map(|n| n[2]).collect();
        assert_eq!(z, [-1.0, -1.0, 1.0, 1.0]);
    }
}
