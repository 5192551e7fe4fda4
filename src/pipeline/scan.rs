//! Scanner mode: the frames of a scan arrive one by one over a stream, and each is answered in the context
//! of every frame of its scan so far. A scan's first frame fixes its model, outputs, rotations and refinement;
//! each frame's viewpoint applies to that frame's points only; once the stream ends, every scan is predicted whole.
//!
//! # What a frame costs
//!
//! A scan's points are kept in a [`GrowingIndex`], which a frame extends at the cost of its own points.
//! A frame is then predicted on a cloud of its own points and their neighbourhood among all the points so
//! far, not on the whole scan, so that a frame costs what its points and their surroundings cost however
//! long the scan has run:
//!
//! - `pca`: every point of the frame with all the scan's points at most as far as its k-th nearest (the
//!   model's k, the point itself included). A point's PCA reads only its k nearest, so **each frame point's
//!   answer is the one a request on the whole scan so far gives it** (up to the summation order of its
//!   covariance, ~1e-6, and which of several points exactly as far as its k-th a search picks). It is the
//!   answer the final message gives it only if its neighbourhood was already complete: a later frame that
//!   brings a point nearer than its k-th nearest changes it.
//! - learned models: every point of the scan within the frame's bounding box grown by the patch reach (the
//!   largest distance from a sample of the frame's points to its `patch_points`-th nearest). Only the
//!   frame's points get cells, hence patches, of their own ([`Input::Around`]); the context fills their
//!   bands, so that a patch at the frame's edge sees the earlier frames beside it. These are not the
//!   patches a request on the scan so far would make, so a frame's answers are estimates of that
//!   request's while the scan runs.
//!
//! Orientation of a frame's answer: `consistent` propagates over the frame's cloud (`pca`) or the frame's
//! points (learned), never the whole scan; a viewpoint orients the frame's points.
//!
//! # The final message
//!
//! Each scan's final message is a one-shot request on the whole scan (O(N) once, at the end): it equals a
//! `Predict` of the scan's points in the order received, exactly, except for frames' viewpoints, which
//! orient each frame's points towards its own.
//!
//! # Memory
//!
//! A stream holds its scans' points (12 bytes each), the same points in the scan's unit frame and their index
//! (about twice as much again), never more than
//! `--grpc-max-stream-points` (and `--max-points`) points in all: the frame past that is refused. All the
//! streams of a server together hold at most the points of one shared [`PointBudget`]
//! (`--grpc-stream-points-budget`): a frame that finds it spent is refused as an overload, and a stream gives
//! its points back when it ends. A stream keeps at most [`MAX_SCANS_PER_STREAM`] scans, each named by at most
//! [`MAX_SCAN_ID_BYTES`].

use std::collections::HashMap;
use std::ops::Range;
use std::sync::Mutex;
use std::time::Duration;

use tokio::sync::OwnedSemaphorePermit;

use super::budget::PointBudget;
use super::{Input, Orient, Pipeline, PredictRequest, Prediction, RequestOptions};
use crate::error::{Error, Result};
use crate::geometry::knn::growing::{Bounds, GrowingIndex};
use crate::geometry::{Point, UnitFrame, orient};

/// Frame points whose patch reach is measured to find a learned frame's context.
const REACH_SAMPLES: usize = 64;

/// One frame of a scan: its options and its decoded, validated points.
pub struct ScanFrame {
    /// The first frame's options hold for the whole scan, but for `orient`: a viewpoint is each frame's own.
    pub options: RequestOptions,
    pub points: Vec<Point>,
    /// How long decoding the points took.
    pub decode: Duration,
}

/// Where each frame's points lie in a prediction's rows, and the viewpoint they face (if any).
#[derive(Debug, Clone, Default)]
pub struct FrameViews(Vec<(Range<usize>, Option<Point>)>);

impl FrameViews {
    /// Orient the normals of each frame's rows towards that frame's viewpoint. The pipeline oriented the
    /// cloud as a whole (consistently, or not at all): a viewpoint belongs to one frame's points only.
    pub fn orient(&self, prediction: &mut Prediction) {
        let Some(normals) = prediction.normals.as_mut() else { return };
        for (rows, viewpoint) in &self.0 {
            if let Some(v) = viewpoint {
                let confidence =
                    orient::orient_towards_viewpoint(&prediction.points[rows.clone()], &mut normals[rows.clone()], *v);
                let all = prediction.orient_confidence.get_or_insert_with(|| vec![0.0; normals.len()]);
                all[rows.clone()].copy_from_slice(&confidence);
            }
        }
    }
}

/// Where a frame's answer lies in the prediction of its request.
pub struct FramePlace {
    /// The frame's rows of the prediction (the rest is context).
    pub rows: Range<usize>,
    pub views: FrameViews,
    /// Points of the scan so far, this frame's included: the points its context was drawn from.
    pub scan_points: usize,
}

/// A frame added to its scan: the request that predicts it in its context, and its place in the answer.
pub struct AddedFrame {
    pub request: PredictRequest,
    pub place: FramePlace,
}

/// A scan once its stream has ended: the request that predicts it whole.
pub struct FinishedScan {
    pub scan_id: String,
    pub request: PredictRequest,
    pub views: FrameViews,
}

/// What a frame's prediction reads around each of its points.
#[derive(Debug, Clone, Copy)]
enum Reach {
    /// The `k` nearest points (itself included).
    Neighbours(usize),
    /// The patches of a network taking this many points.
    Patch(usize),
}

/// The points of one scan received so far.
struct Scan {
    /// The points as the client sent them, in arrival order.
    points: Vec<Point>,
    /// The same points in the unit frame of the scan's first frame, where the context is searched: squared
    /// distances of raw coordinates overflow (1e20) or vanish (1e-20) in f32, as the pipeline's own would.
    index: GrowingIndex,
    unit: UnitFrame,
    views: FrameViews,
    /// The first frame's options, oriented consistently or not at all (viewpoints are the frames' own).
    options: RequestOptions,
    reach: Reach,
}

impl Scan {
    fn request(&self, input: Input) -> PredictRequest {
        PredictRequest { input, options: self.options.clone() }
    }

    /// The points of the scan, other than those of `frame`, that the prediction of `frame`'s points reads.
    fn context(&self, frame: Range<usize>) -> Vec<u32> {
        let outside = |i: &u32| !frame.contains(&(*i as usize));
        match self.reach {
            Reach::Neighbours(k) => self.index.neighbourhoods(frame.clone(), k).into_iter().filter(outside).collect(),
            Reach::Patch(p) => {
                let points = &self.index.points()[frame.clone()];
                let stride = points.len().div_ceil(REACH_SAMPLES).max(1);
                let sample: Vec<Point> = points.iter().step_by(stride).copied().collect();
                let reach2 = self.index.kth_nearest_dist2(&sample, p).into_iter().fold(0.0f32, f32::max);
                // Fewer points than a patch so far: every one of them is context.
                let bounds = if reach2.is_finite() {
                    Bounds::of(points).grown(reach2.sqrt())
                } else {
                    Bounds { lo: [f32::NEG_INFINITY; 3], hi: [f32::INFINITY; 3] }
                };
                self.index.inside(&bounds).into_iter().filter(outside).collect()
            }
        }
    }
}

/// Longest scan id a stream keeps, in bytes: each id is stored with its scan and echoed in its every answer.
pub const MAX_SCAN_ID_BYTES: usize = 256;
/// Most scans one stream holds at once: each keeps its own index and ends in a whole-scan request.
pub const MAX_SCANS_PER_STREAM: usize = 64;

#[derive(Default)]
struct State {
    by_id: HashMap<String, Scan>,
    /// Scan ids in the order their first frame came.
    order: Vec<String>,
    /// The scans' share of the server's budget: one permit per point they hold.
    permits: Option<OwnedSemaphorePermit>,
}

/// The scans of one stream. Frames are added in arrival order, so that a frame's context is exactly the
/// frames of its scan before it.
pub struct StreamScans {
    state: Mutex<State>,
    /// The most points the scans of the stream may hold together.
    max_points: usize,
    /// The server's budget of the points every stream holds, shared by all of them.
    budget: PointBudget,
}

impl StreamScans {
    pub fn new(max_points: usize, budget: PointBudget) -> Self {
        Self { state: Mutex::default(), max_points, budget }
    }

    /// Add `frame` to the scan `scan_id`, refusing it when the stream would hold more points than its cap or
    /// the cloud limit, when its id is longer than [`MAX_SCAN_ID_BYTES`], when it would start a scan past
    /// [`MAX_SCANS_PER_STREAM`], or when it starts a scan with a model that is not served.
    pub fn add(&self, pipeline: &Pipeline, scan_id: &str, frame: ScanFrame) -> Result<AddedFrame> {
        if scan_id.len() > MAX_SCAN_ID_BYTES {
            return Err(Error::InvalidParameter {
                name: "scan_id",
                message: format!("{} bytes, more than the limit of {MAX_SCAN_ID_BYTES}", scan_id.len()),
            });
        }
        // A frame's points carry no sensors; its own viewpoint is how a scanner says where it was.
        if frame.options.orient == Orient::Sensor {
            return Err(Error::NoSensors);
        }
        let mut state = self.state.lock().expect("scan state");
        let state = &mut *state;
        // All the scans of one stream together stay within the stream's cap and the cloud limit: the cap
        // bounds the memory one stream holds, and the cost of its final messages.
        let held = state.permits.as_ref().map_or(0, OwnedSemaphorePermit::num_permits);
        let count = held + frame.points.len();
        let max = self.max_points.min(pipeline.config().max_points);
        if count > max {
            return Err(Error::StreamPointsExceeded { count, max });
        }
        let known = state.by_id.contains_key(scan_id);
        if !known && state.by_id.len() >= MAX_SCANS_PER_STREAM {
            return Err(Error::InvalidParameter {
                name: "scan_id",
                message: format!("a stream holds at most {MAX_SCANS_PER_STREAM} scans; end the stream to start more"),
            });
        }
        // Dropped, so given back, if the frame is refused below.
        let permit = self.budget.take(frame.points.len())?;
        if !known {
            // The first frame fixes the scan's model, outputs, rotations and refinement; check the model before keeping any point.
            let served = pipeline.model(&frame.options.model)?;
            let reach = match served.patch_points() {
                Some(p) => Reach::Patch(p),
                // As the classical model reads a neighbourhood (at least 3 points).
                None => Reach::Neighbours(pipeline.config().pca.k.max(3)),
            };
            state.order.push(scan_id.to_string());
            state.by_id.insert(
                scan_id.to_string(),
                Scan {
                    points: Vec::new(),
                    index: GrowingIndex::default(),
                    unit: UnitFrame::of(&frame.points),
                    views: FrameViews::default(),
                    options: RequestOptions {
                        orient: if frame.options.orient == Orient::Consistent {
                            Orient::Consistent
                        } else {
                            Orient::None
                        },
                        ..frame.options.clone()
                    },
                    reach,
                },
            );
        }
        let scan = state.by_id.get_mut(scan_id).expect("inserted above");
        let start = scan.index.len();
        scan.index.append(&scan.unit.apply_all(&frame.points));
        scan.points.extend_from_slice(&frame.points);
        match &mut state.permits {
            Some(held) => held.merge(permit),
            none => *none = Some(permit),
        }
        let in_scan = start..scan.index.len();
        let viewpoint = match frame.options.orient {
            Orient::Viewpoint(v) => Some(v),
            _ => None,
        };
        scan.views.0.push((in_scan.clone(), viewpoint));
        // The frame's points first, then its context in scan order.
        let mut points = frame.points;
        let own = 0..points.len();
        let all = &scan.points;
        points.extend(scan.context(in_scan).into_iter().map(|i| all[i as usize]));
        let request = scan.request(Input::Around { points, answered: own.end, decode: frame.decode });
        let place = FramePlace { rows: own.clone(), views: FrameViews(vec![(own, viewpoint)]), scan_points: all.len() };
        Ok(AddedFrame { request, place })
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
                let input = Input::Points { points, decode: Duration::ZERO };
                Some(FinishedScan { request: scan.request(input), views: scan.views, scan_id })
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
    use crate::geometry::tiling::DEFAULT_CELL_FRACTION;
    use crate::geometry::{dist2, dot};
    use crate::metrics::Metrics;
    use crate::pipeline::{PCA_MODEL, PipelineConfig};
    use crate::pipeline::{RefinePasses, Rotations};

    fn pipeline(max_points: usize) -> Pipeline {
        // A fixed pca threshold: the noise-aware one follows each request's own noise floor (a frame and its
        // context, not the whole scan), so the sharp probabilities would follow it too.
        let pca = PcaParams { noise_factor: 0.0, ..PcaParams::default() };
        let config = PipelineConfig {
            max_points,
            max_points_in_flight: max_points,
            pca,
            cell_fraction: DEFAULT_CELL_FRACTION,
            rotations: Rotations::ONE,
            refine: RefinePasses::DEFAULT,
        };
        Pipeline::new(Arc::new(Engine::classical_only()), config, Metrics::new())
    }

    fn frame(model: &str, points: usize, orient: Orient) -> ScanFrame {
        let points = (0..points).map(|i| [i as f32, (i * i % 7) as f32, 0.0]).collect();
        ScanFrame {
            options: RequestOptions { model: model.into(), orient, ..Default::default() },
            points,
            decode: Duration::ZERO,
        }
    }

    fn points_of(request: &PredictRequest) -> &[Point] {
        match &request.input {
            Input::Points { points, .. } | Input::Around { points, .. } => points,
            Input::Encoded { .. } => panic!("scans hand the pipeline points"),
        }
    }

    /// A wavy sheet of `n` × `n / 2` points (slightly jittered, so that no two neighbours tie), in order of
    /// x: cut into consecutive frames, it is a line scanner's sweep.
    fn sweep(n: usize) -> Vec<Point> {
        let mut cloud: Vec<Point> = (0..n * n / 2)
            .map(|i| {
                let jitter = |m: usize| ((i * 7919) % m) as f32 / m as f32 - 0.5;
                let (x, y) = ((i % n) as f32 + 0.3 * jitter(101), (i / n) as f32 + 0.3 * jitter(97));
                let (x, y) = (x / n as f32 * 2.0, y / n as f32 * 2.0);
                [x, y, 0.2 * (3.0 * x).sin() * (2.0 * y).cos()]
            })
            .collect();
        cloud.sort_by(|a, b| a[0].total_cmp(&b[0]));
        cloud
    }

    fn scan_frame(points: &[Point]) -> ScanFrame {
        ScanFrame { options: pca(), points: points.to_vec(), decode: Duration::ZERO }
    }

    fn whole(points: &[Point]) -> PredictRequest {
        PredictRequest { input: Input::Points { points: points.to_vec(), decode: Duration::ZERO }, options: pca() }
    }

    fn pca() -> RequestOptions {
        RequestOptions { model: PCA_MODEL.into(), ..Default::default() }
    }

    /// The largest difference between the answers `a[rows_a]` and `b[rows_b]`: 1 − |cos| of the normals
    /// (unoriented), and of the sharp probabilities.
    fn difference(a: &Prediction, rows_a: Range<usize>, b: &Prediction, rows_b: Range<usize>) -> (f32, f32) {
        let (na, nb) = (a.normals.as_ref().unwrap(), b.normals.as_ref().unwrap());
        let (pa, pb) = (a.sharp_probability.as_ref().unwrap(), b.sharp_probability.as_ref().unwrap());
        let normals = na[rows_a.clone()].iter().zip(&nb[rows_b.clone()]).map(|(x, y)| 1.0 - dot(*x, *y).abs());
        let probability = pa[rows_a].iter().zip(&pb[rows_b]).map(|(x, y)| (x - y).abs());
        (normals.fold(0.0, f32::max), probability.fold(0.0, f32::max))
    }

    #[test]
    fn a_frame_asking_for_its_sensor_is_refused_rather_than_left_unoriented() {
        let (p, scans) = (pipeline(1000), StreamScans::new(1000, PointBudget::new(usize::MAX, "test")));
        assert!(matches!(scans.add(&p, "a", frame(PCA_MODEL, 10, Orient::Sensor)), Err(Error::NoSensors)));
        let added = scans.add(&p, "a", frame(PCA_MODEL, 10, Orient::None)).unwrap();
        assert_eq!(added.place.scan_points, 10, "the refused frame added no points to its scan");
    }

    #[test]
    fn each_frame_is_answered_with_the_frames_of_its_scan_before_it() {
        let (p, scans) = (pipeline(1000), StreamScans::new(1000, PointBudget::new(usize::MAX, "test")));
        let first = scans.add(&p, "a", frame(PCA_MODEL, 10, Orient::Consistent)).unwrap();
        let other = scans.add(&p, "b", frame(PCA_MODEL, 4, Orient::None)).unwrap();
        let second = scans.add(&p, "a", frame("ignored after the first frame", 5, Orient::None)).unwrap();
        assert_eq!((first.place.rows.clone(), first.place.scan_points), (0..10, 10));
        assert_eq!((other.place.rows.clone(), other.place.scan_points), (0..4, 4));
        assert_eq!((second.place.rows.clone(), second.place.scan_points), (0..5, 15));
        // The frame's own points first, then context from the frame before it.
        let second_points = points_of(&second.request);
        assert_eq!(&second_points[..5], &frame(PCA_MODEL, 5, Orient::None).points[..]);
        assert!(second_points.len() > 5, "the first frame's points are context");
        // The first frame fixed the scan's model and its consistent orientation.
        assert_eq!(
            (second.request.options.model.as_str(), second.request.options.orient),
            (PCA_MODEL, Orient::Consistent)
        );

        let finished = scans.finish();
        let ids: Vec<&str> = finished.iter().map(|s| s.scan_id.as_str()).collect();
        assert_eq!(ids, ["a", "b"], "in the order the scans began");
        assert_eq!(finished[0].views.0.len(), 2);
        assert_eq!(points_of(&finished[0].request).len(), 15, "the final request holds the whole scan");
        assert!(scans.finish().is_empty(), "a finished stream holds no scan");
    }

    #[test]
    fn a_frame_draws_the_same_context_whatever_the_scan_s_scale() {
        let cloud = sweep(40);
        let (first, second) = cloud.split_at(cloud.len() / 2);
        let context_at = |scale: f32| {
            let moved = |points: &[Point]| -> Vec<Point> { points.iter().map(|p| p.map(|x| x * scale)).collect() };
            let (p, scans) = (pipeline(10_000), StreamScans::new(10_000, PointBudget::new(usize::MAX, "test")));
            scans.add(&p, "a", scan_frame(&moved(first))).unwrap();
            let added = scans.add(&p, "a", scan_frame(&moved(second))).unwrap();
            // Which of the first frame's points are context, by position in it.
            let first_moved = moved(first);
            let mut context: Vec<usize> = points_of(&added.request)[second.len()..]
                .iter()
                .map(|q| first_moved.iter().position(|p| p == q).expect("context comes from the first frame"))
                .collect();
            context.sort_unstable();
            context
        };
        let at_home = context_at(1.0);
        assert!(!at_home.is_empty() && at_home.len() < first.len(), "{} of {}", at_home.len(), first.len());
        // Squared raw distances overflow f32 at 1e20 and vanish at 1e-20.
        assert_eq!(context_at(1e20), at_home, "at 1e20");
        assert_eq!(context_at(1e-20), at_home, "at 1e-20");
    }

    #[test]
    fn a_stream_holds_at_most_its_cap_and_the_cloud_limit() {
        let p = pipeline(100);
        let capped = StreamScans::new(30, PointBudget::new(usize::MAX, "test"));
        capped.add(&p, "a", frame(PCA_MODEL, 20, Orient::None)).unwrap();
        let e = capped.add(&p, "b", frame(PCA_MODEL, 11, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::StreamPointsExceeded { count: 31, max: 30 }), "{e}");
        let uncapped = StreamScans::new(usize::MAX, PointBudget::new(usize::MAX, "test"));
        uncapped.add(&p, "a", frame(PCA_MODEL, 60, Orient::None)).unwrap();
        let e = uncapped.add(&p, "a", frame(PCA_MODEL, 41, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::StreamPointsExceeded { count: 101, max: 100 }), "{e}");
    }

    #[test]
    fn the_streams_of_a_server_share_one_budget_of_points() {
        let (p, budget) = (pipeline(100), PointBudget::new(50, "test"));
        let (a, b) = (StreamScans::new(100, budget.clone()), StreamScans::new(100, budget.clone()));
        a.add(&p, "a", frame(PCA_MODEL, 30, Orient::None)).unwrap();
        let e = b.add(&p, "b", frame(PCA_MODEL, 30, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::Overloaded { .. }), "{e}");
        let e = b.add(&p, "b", frame("nope", 10, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::UnknownModel { .. }), "{e}");
        assert_eq!(budget.available(), 20, "a refused frame holds nothing");
        b.add(&p, "b", frame(PCA_MODEL, 20, Orient::None)).unwrap();
        assert_eq!(budget.available(), 0);
        assert_eq!(a.finish().len(), 1);
        assert_eq!(budget.available(), 30, "an ended stream gives its points back");
        b.add(&p, "b", frame(PCA_MODEL, 30, Orient::None)).unwrap();
        drop(b);
        assert_eq!(budget.available(), 50, "so does a stream dropped midway (its client left)");
    }

    #[test]
    fn a_stream_keeps_short_scan_ids_and_a_bounded_number_of_scans() {
        let (p, scans) = (pipeline(10_000), StreamScans::new(usize::MAX, PointBudget::new(usize::MAX, "test")));
        let long = "x".repeat(MAX_SCAN_ID_BYTES + 1);
        let e = scans.add(&p, &long, frame(PCA_MODEL, 3, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::InvalidParameter { name: "scan_id", .. }), "{e}");
        for i in 0..MAX_SCANS_PER_STREAM {
            scans.add(&p, &format!("s{i}"), frame(PCA_MODEL, 3, Orient::None)).unwrap();
        }
        let e = scans.add(&p, "one more", frame(PCA_MODEL, 3, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::InvalidParameter { name: "scan_id", .. }), "{e}");
        // A scan already held still takes frames.
        scans.add(&p, "s0", frame(PCA_MODEL, 3, Orient::None)).unwrap();
        let finished = scans.finish();
        assert_eq!(finished.len(), MAX_SCANS_PER_STREAM);
        assert_eq!(finished.iter().map(|s| points_of(&s.request).len()).sum::<usize>(), 3 * MAX_SCANS_PER_STREAM + 3);
    }

    #[test]
    fn a_scan_of_an_unknown_model_keeps_no_point() {
        let (p, scans) = (pipeline(1000), StreamScans::new(1000, PointBudget::new(usize::MAX, "test")));
        let e = scans.add(&p, "a", frame("nope", 10, Orient::None)).err().unwrap();
        assert!(matches!(e, Error::UnknownModel { .. }), "{e}");
        let next = scans.add(&p, "a", frame(PCA_MODEL, 3, Orient::None)).unwrap();
        assert_eq!((next.place.rows.clone(), next.place.scan_points), (0..3, 3));
    }

    /// The points a frame's prediction runs on stay about the frame's own, however long the scan has run:
    /// the cost of a frame does not grow with the scan.
    #[test]
    fn a_frame_is_predicted_on_its_points_and_their_neighbourhood_only() {
        let cloud = sweep(200);
        let frames: Vec<&[Point]> = cloud.chunks(cloud.len() / 20).collect();
        let (p, scans) = (pipeline(cloud.len()), StreamScans::new(cloud.len(), PointBudget::new(usize::MAX, "test")));
        let processed: Vec<usize> =
            frames.iter().map(|f| points_of(&scans.add(&p, "sweep", scan_frame(f)).unwrap().request).len()).collect();
        let size = frames[0].len();
        assert_eq!(processed[0], size, "the first frame has no context");
        // The context is the band of earlier points next to the frame: a few columns of the sheet.
        assert!(processed.iter().all(|&n| n <= size + size / 2), "points processed per frame: {processed:?}");
        assert!(processed[1..].iter().all(|&n| n > size), "later frames read the frame before: {processed:?}");

        // A learned model's context is the band a patch reaches into, from the same index.
        let mut scan = Scan {
            points: Vec::new(),
            index: GrowingIndex::default(),
            unit: UnitFrame::of(frames[0]),
            views: FrameViews::default(),
            options: RequestOptions { model: "net".into(), ..Default::default() },
            reach: Reach::Patch(256),
        };
        let mut context = Vec::new();
        for f in &frames {
            let start = scan.index.len();
            scan.index.append(&scan.unit.apply_all(f));
            context.push(scan.context(start..scan.index.len()).len());
        }
        assert_eq!(context[0], 0);
        assert!(context[1..].iter().all(|&n| n >= 256 / 4 && n <= 2 * size), "context per frame: {context:?}");
        let (early, late) = (context[1..5].iter().max().unwrap(), context[15..].iter().max().unwrap());
        assert!(late <= &(2 * early), "the context does not grow with the scan: {context:?}");
    }

    /// For `pca`, a frame's answer is what a request on the scan so far gives its points; the final
    /// message is a request on the whole scan; and a frame's answer is the final one exactly for the points
    /// whose k nearest were all received by then.
    #[tokio::test]
    async fn pca_frames_answer_as_the_scan_so_far_and_the_final_as_the_whole_scan() {
        let cloud = sweep(120);
        let k = PcaParams::default().k;
        let (p, scans) = (pipeline(cloud.len()), StreamScans::new(cloud.len(), PointBudget::new(usize::MAX, "test")));
        let final_answer = p.predict(whole(&cloud), None).await.unwrap();
        let (mut complete, mut incomplete) = (0, 0);
        let mut start = 0;
        for f in cloud.chunks(cloud.len() / 10) {
            let added = scans.add(&p, "sweep", scan_frame(f)).unwrap();
            let rows = added.place.rows.clone();
            let answer = p.predict(added.request, None).await.unwrap();
            let in_scan = start..start + f.len();
            let so_far = p.predict(whole(&cloud[..in_scan.end]), None).await.unwrap();
            let (dn, dp) = difference(&answer, rows.clone(), &so_far, in_scan.clone());
            assert!(dn < 1e-5 && dp < 1e-5, "frame at {start}: 1 - |cos| {dn}, probability {dp}");

            // Against the final answer: equal where the neighbourhood was complete, not always elsewhere.
            for (row, i) in rows.zip(in_scan.clone()) {
                let mut d2: Vec<f32> = cloud[..in_scan.end].iter().map(|&q| dist2(q, cloud[i])).collect();
                d2.sort_unstable_by(f32::total_cmp);
                let later = cloud[in_scan.end..].iter().map(|&q| dist2(q, cloud[i])).fold(f32::INFINITY, f32::min);
                let (d, _) = difference(&answer, row..row + 1, &final_answer, i..i + 1);
                if later > d2[k - 1] {
                    complete += 1;
                    assert!(d < 1e-5, "point {i}, its neighbourhood complete: 1 - |cos| {d}");
                } else if d > 1e-4 {
                    incomplete += 1;
                }
            }
            start = in_scan.end;
        }
        assert!(complete > cloud.len() / 2, "{complete} points had their neighbourhood complete");
        assert!(incomplete > 0, "a point short of later neighbours answers differently");

        let finished = scans.finish().remove(0);
        let at_the_end = p.predict(finished.request, None).await.unwrap();
        assert_eq!(at_the_end.normals, final_answer.normals, "the final message is the one-shot request");
        assert_eq!(at_the_end.sharp_probability, final_answer.sharp_probability);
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
            orient_confidence: None,
            file: Default::default(),
            timings: Default::default(),
        };
        FrameViews(vec![(0..2, Some([0.0, 0.0, -5.0])), (2..4, None)]).orient(&mut prediction);
        let z: Vec<f32> = prediction.normals.unwrap().iter().map(|n| n[2]).collect();
        assert_eq!(z, [-1.0, -1.0, 1.0, 1.0]);
    }
}
