//! The one entry point every protocol uses: request in, prediction out.
//!
//! decode → validate → tile → batch → model → merge → orient. CPU-heavy steps run on blocking threads; the
//! model step goes through each network's dynamic batcher. Dropping the `predict` future (client gone,
//! timeout) drops the patch receivers, which withdraws the request's patches that have not run yet.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::engine::{Engine, Head, LearnedModel, ModelCard, Task};
use crate::error::{Error, Result};
use crate::formats::{self, Format};
use crate::geometry::knn::{KnnIndex, NearestRows};
use crate::geometry::merge::{merge_normals, merge_scalar, patch_weights};
use crate::geometry::pca::{PcaParams, pca, sharp_probability};
use crate::geometry::tiling::{Tiling, TilingParams, tile};
use crate::geometry::{Point, UnitFrame, gather, morton_order, orient, scatter};
use crate::metrics::Metrics;

/// Name of the built-in classical model.
pub const PCA_MODEL: &str = "pca";
pub const DEFAULT_MODEL: &str = "ga";
/// Sigmoid probability at which a learned model calls a point sharp.
pub const LEARNED_SHARP_THRESHOLD: f32 = 0.5;

/// Which outputs to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Outputs {
    pub normals: bool,
    pub sharp: bool,
}

impl Default for Outputs {
    fn default() -> Self {
        Self { normals: true, sharp: true }
    }
}

impl Outputs {
    pub fn parse<'a>(names: impl IntoIterator<Item = &'a str>) -> Result<Self> {
        let mut out = Outputs { normals: false, sharp: false };
        for name in names {
            match name.trim() {
                "normals" => out.normals = true,
                "sharp" => out.sharp = true,
                "" => {}
                other => return Err(Error::UnknownOutput(other.to_string())),
            }
        }
        if !out.normals && !out.sharp {
            return Err(Error::InvalidParameter {
                name: "outputs",
                message: "ask for at least one of `normals`, `sharp`".into(),
            });
        }
        Ok(out)
    }
}

/// How to choose the sign of the (unoriented) normals.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Orient {
    #[default]
    None,
    /// Propagation over the kNN graph, outward per connected component.
    Consistent,
    /// Towards a sensor position.
    Viewpoint([f32; 3]),
}

impl Orient {
    /// Query-string form: `none`, `consistent` or `viewpoint:x,y,z`.
    pub fn parse(s: &str) -> Result<Self> {
        let bad = |m: String| Error::InvalidParameter { name: "orient", message: m };
        match s.trim() {
            "" | "none" => Ok(Orient::None),
            "consistent" => Ok(Orient::Consistent),
            v if v.starts_with("viewpoint:") => {
                let coords: Vec<f32> = v["viewpoint:".len()..]
                    .split(',')
                    .map(|c| c.trim().parse::<f32>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| bad(format!("`{v}`: expected viewpoint:x,y,z with three numbers")))?;
                Self::viewpoint(&coords)
            }
            other => Err(bad(format!("`{other}`: expected none, consistent or viewpoint:x,y,z"))),
        }
    }

    pub fn viewpoint(coords: &[f32]) -> Result<Self> {
        match coords {
            [x, y, z] if [x, y, z].iter().all(|c| c.is_finite()) => Ok(Orient::Viewpoint([*x, *y, *z])),
            _ => Err(Error::InvalidParameter {
                name: "orient",
                message: "a viewpoint needs three finite coordinates".into(),
            }),
        }
    }
}

/// JSON form: `"none"`, `"consistent"` or `{"viewpoint": [x, y, z]}`.
impl<'de> Deserialize<'de> for Orient {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Repr {
            Name(String),
            Viewpoint { viewpoint: Vec<f32> },
        }
        match Repr::deserialize(d).map_err(|_| {
            serde::de::Error::custom("`orient` must be \"none\", \"consistent\" or {\"viewpoint\": [x, y, z]}")
        })? {
            Repr::Name(name) if name == "viewpoint" || name.starts_with("viewpoint:") => {
                Orient::parse(&name).map_err(serde::de::Error::custom)
            }
            Repr::Name(name) => match name.as_str() {
                "none" => Ok(Orient::None),
                "consistent" => Ok(Orient::Consistent),
                other => Err(serde::de::Error::custom(format!(
                    "unknown orient `{other}`: expected none, consistent or {{\"viewpoint\": [x, y, z]}}"
                ))),
            },
            Repr::Viewpoint { viewpoint } => Orient::viewpoint(&viewpoint).map_err(serde::de::Error::custom),
        }
    }
}

pub enum Input {
    /// Bytes still to decode.
    Encoded { format: Format, bytes: Vec<u8> },
    /// Points an adapter already parsed (e.g. together with a JSON body), and how long that took.
    Points { points: Vec<Point>, decode: Duration },
}

pub struct PredictRequest {
    pub input: Input,
    pub model: String,
    pub outputs: Outputs,
    pub orient: Orient,
}

/// Milliseconds per stage. `inference` sums the batches this request's patches ran in (shared with other
/// requests when batched together); `queue` is the rest of the model stage's wall time.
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

#[derive(Debug, Clone)]
pub struct Prediction {
    pub model: String,
    pub points: Vec<Point>,
    pub patches: usize,
    pub normals: Option<Vec<Point>>,
    pub sharp: Option<Vec<bool>>,
    pub sharp_probability: Option<Vec<f32>>,
    pub timings: Timings,
}

impl Prediction {
    pub fn annotated(&self) -> formats::Annotated<'_> {
        formats::Annotated {
            points: &self.points,
            normals: self.normals.as_deref(),
            sharp: self.sharp.as_deref(),
            sharp_probability: self.sharp_probability.as_deref(),
        }
    }
}

/// Called with (patches done, patches total) as batches come back.
pub type Progress = Arc<dyn Fn(usize, usize) + Send + Sync>;

#[derive(Debug, Clone, Copy)]
pub struct PipelineConfig {
    pub max_points: usize,
    pub pca: PcaParams,
}

pub struct Pipeline {
    engine: Arc<Engine>,
    config: PipelineConfig,
    metrics: Metrics,
}

/// Milliseconds, to the microsecond.
fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}

/// Run CPU-bound work off the async runtime; a panic becomes an internal error, not a dead server.
async fn blocking<T: Send + 'static>(what: &'static str, f: impl FnOnce() -> T + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f).await.map_err(|e| {
        tracing::error!(stage = what, error = %e, "blocking stage failed");
        Error::Internal(format!("{what} failed"))
    })
}

enum Resolved<'a> {
    Pca,
    Learned(&'a LearnedModel),
}

impl Pipeline {
    pub fn new(engine: Arc<Engine>, config: PipelineConfig, metrics: Metrics) -> Self {
        Self { engine, config, metrics }
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Served model names: the learned ones found on disk, then `pca`.
    pub fn model_names(&self) -> Vec<String> {
        self.engine.learned.keys().cloned().chain([PCA_MODEL.to_string()]).collect()
    }

    fn resolve(&self, name: &str, outputs: Outputs) -> Result<Resolved<'_>> {
        if name == PCA_MODEL {
            return Ok(Resolved::Pca);
        }
        let Some(model) = self.engine.learned.get(name) else {
            return Err(Error::UnknownModel { name: name.to_string(), available: self.model_names().join(", ") });
        };
        for (wanted, task) in [(outputs.normals, Task::Normals), (outputs.sharp, Task::Sharp)] {
            if wanted && model.head(task).is_none() {
                return Err(Error::OutputUnavailable {
                    model: name.to_string(),
                    output: task.as_str(),
                    reason: format!("no loaded {name} network answers {}", task.as_str()),
                });
            }
        }
        Ok(Resolved::Learned(model))
    }

    pub async fn predict(&self, request: PredictRequest, progress: Option<Progress>) -> Result<Prediction> {
        use tracing::Instrument as _;
        let span =
            tracing::info_span!("predict", model = %crate::error::clip(&request.model), points = tracing::field::Empty);
        self.predict_in_span(request, progress).instrument(span).await
    }

    async fn predict_in_span(&self, request: PredictRequest, progress: Option<Progress>) -> Result<Prediction> {
        let started = Instant::now();
        let PredictRequest { input, model: name, outputs, orient } = request;
        let model = self.resolve(&name, outputs)?;
        let max_points = self.config.max_points;
        let (points, decode) = match input {
            Input::Encoded { format, bytes } => {
                let t = Instant::now();
                let points = blocking("decode", move || formats::decode(format, &bytes, max_points)).await??;
                (points, t.elapsed())
            }
            Input::Points { points, decode } => {
                formats::validate(&points, max_points)?;
                (points, decode)
            }
        };
        self.metrics.stage_seconds.with_label_values(&["decode"]).observe(decode.as_secs_f64());
        tracing::Span::current().record("points", points.len());
        let points = Arc::new(points);
        let mut prediction = match model {
            Resolved::Pca => self.run_pca(points.clone(), outputs, orient).await?,
            Resolved::Learned(m) => self.run_learned(m, points.clone(), outputs, orient, progress).await?,
        };
        prediction.points = Arc::try_unwrap(points).unwrap_or_else(|shared| shared.to_vec());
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

    async fn run_pca(&self, points: Arc<Vec<Point>>, outputs: Outputs, how: Orient) -> Result<Prediction> {
        let params = self.config.pca;
        let (normals, probability, t_pca, t_orient) = blocking("pca", move || {
            let t = Instant::now();
            // The stage runs on a copy in Morton order, so that the neighbour searches and covariances (and
            // the orientation after them) read memory close to what they just read: in arrival order a
            // cloud past the caches is read at random (10M points took 14.2 s, 18 times 1M's 0.77 s; 8.9 s now).
            let order = morton_order(&points);
            let sorted = gather(&order, &points);
            let index = KnnIndex::new(&sorted);
            let out = pca(&sorted, &index, params.k);
            drop(index);
            let probability: Vec<f32> =
                out.surface_variation.iter().map(|&s| sharp_probability(s, params.sharp_threshold)).collect();
            let t_pca = t.elapsed();
            let mut normals = out.normals;
            let t = Instant::now();
            if outputs.normals {
                apply_orient(&sorted, &mut normals, Some(&probability), how, Some(out.neighbours));
            }
            let t_orient = t.elapsed();
            let t = Instant::now();
            let (normals, probability) = (scatter(&order, &normals), scatter(&order, &probability));
            (normals, probability, t_pca + t.elapsed(), t_orient)
        })
        .await?;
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
            // The whole cloud is one kNN computation: no tiling, no queue.
            timings: Timings { inference: ms(t_pca), orient: ms(t_orient), ..Timings::default() },
        })
    }

    fn observe_stage(&self, stage: &str, d: Duration) {
        self.metrics.stage_seconds.with_label_values(&[stage]).observe(d.as_secs_f64());
    }

    async fn run_learned(
        &self,
        model: &LearnedModel,
        points: Arc<Vec<Point>>,
        outputs: Outputs,
        how: Orient,
        progress: Option<Progress>,
    ) -> Result<Prediction> {
        // The networks to run, each with the wanted tasks it answers: a task goes to the first network that
        // answers it, and a network with both heads runs once for both.
        let mut heads: Vec<(Head, Vec<Task>)> = Vec::new();
        for (wanted, task) in [(outputs.normals, Task::Normals), (outputs.sharp, Task::Sharp)] {
            let Some(head) = model.head(task) else { continue };
            if !wanted {
                continue;
            }
            match heads.iter_mut().find(|(h, _)| h.card.file == head.card.file) {
                Some((_, tasks)) => tasks.push(task),
                None => heads.push((head.clone(), vec![task])),
            }
        }

        // One tiling per distinct patch size (the networks of a one-head-per-file model may differ).
        let sizes: Vec<usize> = {
            let mut s: Vec<usize> = heads.iter().map(|(h, _)| h.card.patch_points).collect();
            s.sort_unstable();
            s.dedup();
            s
        };
        let t = Instant::now();
        // Everything from here works in the cloud's unit frame; normals do not change under it.
        let (points, how, tilings) = {
            let points = points.clone();
            blocking("tiling", move || {
                let frame = UnitFrame::of(&points);
                let how = match how {
                    Orient::Viewpoint(v) => Orient::Viewpoint(frame.apply(v)),
                    other => other,
                };
                let points = Arc::new(frame.apply_all(&points));
                let index = KnnIndex::new(&points);
                let tilings: BTreeMap<usize, Arc<Tiling>> =
                    sizes.into_iter().map(|p| (p, Arc::new(tile(&points, &index, TilingParams::new(p))))).collect();
                (points, how, tilings)
            })
            .await?
        };
        let t_tiling = t.elapsed();
        self.observe_stage("tiling", t_tiling);

        let total: usize = heads.iter().map(|(h, _)| tilings[&h.card.patch_points].patches.len()).sum();
        let done = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let tick = |n: usize| {
            let d = done.fetch_add(n, std::sync::atomic::Ordering::Relaxed) + n;
            if let Some(p) = &progress {
                p(d, total);
            }
        };
        let runs = heads.iter().map(|(h, _)| run_head(h, points.clone(), tilings[&h.card.patch_points].clone(), &tick));
        let results = futures_join_all(runs).await;
        let mut normals_votes = None;
        let mut sharp_votes = None;
        let (mut queue, mut inference) = (Duration::ZERO, Duration::ZERO);
        for ((head, tasks), result) in heads.iter().zip(results) {
            let run = Arc::new(result?);
            queue += run.wall.saturating_sub(run.inference);
            inference += run.inference;
            let tiling = &tilings[&head.card.patch_points];
            for &task in tasks {
                let votes = TaskVotes::of(run.clone(), &head.card, task);
                match task {
                    Task::Normals => normals_votes = Some((votes, tiling.clone())),
                    Task::Sharp => sharp_votes = Some((votes, tiling.clone())),
                }
            }
        }
        let patches = tilings.values().map(|t| t.patches.len()).max().unwrap_or(0);

        let pts = points.clone();
        let (normals, probability, t_merge, t_orient) = blocking("merge", move || {
            let t = Instant::now();
            let m = pts.len();
            let probability = sharp_votes.map(|(votes, tiling)| {
                let weights = patch_weights(&pts, &tiling);
                let probs: Vec<Vec<f32>> = (0..tiling.patches.len())
                    .map(|p| votes.of_patch(p).iter().map(|&l| sigmoid(l)).collect())
                    .collect();
                merge_scalar(m, &tiling, &weights, &probs)
            });
            let mut normals = normals_votes.map(|(votes, tiling)| {
                let weights = patch_weights(&pts, &tiling);
                let normals: Vec<Vec<Point>> = (0..tiling.patches.len())
                    .map(|p| votes.of_patch(p).chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
                    .collect();
                merge_normals(m, &tiling, &weights, &normals)
            });
            let t_merge = t.elapsed();
            let t = Instant::now();
            if let Some(n) = normals.as_mut() {
                apply_orient(&pts, n, probability.as_deref(), how, None);
            }
            (normals, probability, t_merge, t.elapsed())
        })
        .await?;
        self.observe_stage("merge", t_merge);
        self.observe_stage("orient", t_orient);
        let sharp = probability.as_ref().map(|p| p.iter().map(|&p| p >= LEARNED_SHARP_THRESHOLD).collect());
        Ok(Prediction {
            model: String::new(),
            points: Vec::new(),
            patches,
            normals,
            sharp,
            sharp_probability: probability,
            timings: Timings {
                tiling: ms(t_tiling),
                queue: ms(queue),
                inference: ms(inference),
                merge: ms(t_merge),
                orient: ms(t_orient),
                ..Timings::default()
            },
        })
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `known`: neighbour lists the model already computed, if any (orientation reuses them).
fn apply_orient(
    points: &[Point],
    normals: &mut [Point],
    sharp_probability: Option<&[f32]>,
    how: Orient,
    known: Option<NearestRows>,
) {
    match how {
        Orient::None => {}
        Orient::Consistent => orient::orient_consistent_with(points, normals, sharp_probability, known),
        Orient::Viewpoint(v) => orient::orient_towards_viewpoint(points, normals, v),
    }
}

struct HeadRun {
    /// Per patch, in tiling order: every task of the network, in its card's order.
    values: Vec<Vec<f32>>,
    wall: Duration,
    inference: Duration,
}

/// One task's share of a network's answers: `values[p][range]` for patch `p`.
struct TaskVotes {
    run: Arc<HeadRun>,
    range: std::ops::Range<usize>,
}

impl TaskVotes {
    fn of(run: Arc<HeadRun>, card: &ModelCard, task: Task) -> Self {
        let n = card.patch_points;
        let at = card.offset_per_point(task).unwrap_or(0) * n;
        Self { run, range: at..at + task.width() * n }
    }

    /// The task's values for patch `p`: `patch_points * width` floats.
    fn of_patch(&self, p: usize) -> &[f32] {
        &self.run.values[p][self.range.clone()]
    }
}

async fn run_head(
    head: &Head,
    points: Arc<Vec<Point>>,
    tiling: Arc<Tiling>,
    tick: &(dyn Fn(usize) + Sync),
) -> Result<HeadRun> {
    let started = Instant::now();
    let patches: Vec<Vec<f32>> = tiling.patches.iter().map(|p| p.gather(&points)).collect();
    let receivers = head.batcher.submit(patches).await?;
    let mut values = Vec::with_capacity(receivers.len());
    let mut batches = std::collections::HashMap::new();
    for rx in receivers {
        let r =
            rx.await.map_err(|_| Error::Internal(format!("the {} batcher dropped a patch", head.batcher.name())))??;
        batches.insert(r.batch_id, r.inference);
        values.push(r.values);
        tick(1);
    }
    Ok(HeadRun { values, wall: started.elapsed(), inference: batches.values().sum() })
}

/// Await futures concurrently (on this task), results in order.
async fn futures_join_all<F: std::future::Future>(futures: impl IntoIterator<Item = F>) -> Vec<F::Output> {
    let mut futures: Vec<_> = futures.into_iter().map(Box::pin).collect();
    let mut out: Vec<Option<F::Output>> = futures.iter().map(|_| None).collect();
    std::future::poll_fn(|cx| {
        let mut pending = false;
        for (f, slot) in futures.iter_mut().zip(out.iter_mut()) {
            if slot.is_none() {
                match f.as_mut().poll(cx) {
                    std::task::Poll::Ready(v) => *slot = Some(v),
                    std::task::Poll::Pending => pending = true,
                }
            }
        }
        if pending { std::task::Poll::Pending } else { std::task::Poll::Ready(()) }
    })
    .await;
    out.into_iter().map(|v| v.expect("every future completed")).collect()
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;
    use crate::engine::{BatchConfig, Batcher, ModelCard, PatchModel, Provider};
    use crate::geometry::{dot, fibonacci_sphere as sphere};

    /// Stand-in network: classical PCA inside each patch (normals), and/or its surface variation as a logit;
    /// counts the patches it has run.
    struct PatchPca {
        n: usize,
        tasks: Vec<Task>,
        patches_run: AtomicUsize,
    }

    impl PatchModel for PatchPca {
        fn patch_points(&self) -> usize {
            self.n
        }
        fn values_per_point(&self) -> usize {
            self.tasks.iter().map(|t| t.width()).sum()
        }
        fn run(&self, points: Vec<f32>, _b: usize, n: usize) -> std::result::Result<Vec<f32>, String> {
            let mut out = Vec::new();
            for patch in points.chunks_exact(n * 3) {
                self.patches_run.fetch_add(1, Ordering::Relaxed);
                let pts: Vec<Point> = patch.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                let res = pca(&pts, &KnnIndex::new(&pts), 16);
                for task in &self.tasks {
                    match task {
                        Task::Normals => out.extend(res.normals.iter().flatten()),
                        Task::Sharp => out.extend(res.surface_variation.iter().map(|s| (s - 0.05) * 200.0)),
                    }
                }
            }
            Ok(out)
        }
    }

    fn network(tasks: Vec<Task>, n: usize) -> (Head, Arc<PatchPca>) {
        let name = tasks.iter().map(|t| t.as_str()).collect::<Vec<_>>().join("+");
        let card = ModelCard {
            arch: "fake".into(),
            tasks: tasks.clone(),
            patch_points: n,
            k: 16,
            version: "test".into(),
            data: "none".into(),
            metrics: serde_json::Value::Null,
            file: format!("memory-{name}"),
        };
        let config = BatchConfig { max_batch: 4, max_delay: Duration::ZERO, queue_capacity: 64 };
        let net = Arc::new(PatchPca { n, tasks, patches_run: AtomicUsize::new(0) });
        let batcher = Batcher::spawn(format!("fake-{name}"), net.clone(), config, Metrics::new());
        (Head { card, provider: Provider::Cpu, batcher }, net)
    }

    fn serving(networks: Vec<Head>) -> Pipeline {
        let model = LearnedModel { networks };
        let batching = BatchConfig { max_batch: 4, max_delay: Duration::ZERO, queue_capacity: 64 };
        let engine = Engine::from_heads(BTreeMap::from([("fake".to_string(), model)]), Provider::Cpu, batching);
        Pipeline::new(
            Arc::new(engine),
            PipelineConfig { max_points: 1_000_000, pca: PcaParams::default() },
            Metrics::new(),
        )
    }

    /// One network per task, of these patch sizes.
    fn pipeline(normals: Option<usize>, sharp: Option<usize>) -> Pipeline {
        let normals = normals.map(|n| network(vec![Task::Normals], n).0);
        let sharp = sharp.map(|n| network(vec![Task::Sharp], n).0);
        serving(normals.into_iter().chain(sharp).collect())
    }

    fn request(points: Vec<Point>, outputs: Outputs, orient: Orient) -> PredictRequest {
        PredictRequest {
            input: Input::Points { points, decode: Duration::ZERO },
            model: "fake".into(),
            outputs,
            orient,
        }
    }

    #[tokio::test]
    async fn tiles_merges_and_orients_a_sphere() {
        let p = pipeline(Some(256), Some(128));
        let pts = sphere(3000);
        let calls = Arc::new(AtomicUsize::new(0));
        let last = Arc::new(AtomicUsize::new(0));
        let progress: Progress = {
            let (calls, last) = (calls.clone(), last.clone());
            Arc::new(move |done, total| {
                calls.fetch_add(1, Ordering::Relaxed);
                if done == total {
                    last.store(total, Ordering::Relaxed);
                }
            })
        };
        let out =
            p.predict(request(pts.clone(), Outputs::default(), Orient::Consistent), Some(progress)).await.unwrap();
        assert_eq!(out.points, pts);
        assert!(out.patches >= 3000 / 128, "{} patches", out.patches);
        let normals = out.normals.unwrap();
        assert_eq!(normals.len(), 3000);
        for (q, n) in pts.iter().zip(&normals) {
            assert!(dot(*q, *n) > 0.99, "merged, oriented outward normal at {q:?}: {n:?}");
        }
        let prob = out.sharp_probability.unwrap();
        assert!(prob.iter().all(|&s| s < 0.5), "a sphere has no sharp points");
        assert_eq!(out.sharp.unwrap().iter().filter(|&&s| s).count(), 0);
        assert!(calls.load(Ordering::Relaxed) > 0);
        assert!(last.load(Ordering::Relaxed) > 0, "progress reached its total");
    }

    #[tokio::test]
    async fn a_two_head_network_runs_once_per_patch_for_both_outputs() {
        let (both, net) = network(vec![Task::Normals, Task::Sharp], 256);
        let two_heads = serving(vec![both]);
        let pts = sphere(3000);
        let out = two_heads.predict(request(pts.clone(), Outputs::default(), Orient::None), None).await.unwrap();
        assert_eq!(net.patches_run.load(Ordering::Relaxed), out.patches, "one run per patch, not one per output");
        let separate = pipeline(Some(256), Some(256));
        let reference = separate.predict(request(pts.clone(), Outputs::default(), Orient::None), None).await.unwrap();
        assert_eq!(out.normals, reference.normals, "the same normals as a normals-only network");
        assert_eq!(out.sharp_probability, reference.sharp_probability, "the same sharp answer as a sharp network");

        // Asked for one output, the network still runs once per patch and the other output is left out.
        let before = net.patches_run.load(Ordering::Relaxed);
        let sharp_only = Outputs { normals: false, sharp: true };
        let out = two_heads.predict(request(pts, sharp_only, Orient::None), None).await.unwrap();
        assert_eq!(net.patches_run.load(Ordering::Relaxed) - before, out.patches);
        assert!(out.normals.is_none());
        assert_eq!(out.sharp_probability, reference.sharp_probability);
    }

    #[tokio::test]
    async fn small_clouds_are_padded_and_answered_per_point() {
        let p = pipeline(Some(256), None);
        let pts = sphere(100);
        let out = p
            .predict(request(pts.clone(), Outputs { normals: true, sharp: false }, Orient::Viewpoint([0.0; 3])), None)
            .await
            .unwrap();
        assert_eq!(out.patches, 1);
        let normals = out.normals.unwrap();
        assert_eq!(normals.len(), 100);
        assert!(out.sharp.is_none() && out.sharp_probability.is_none());
        for (q, n) in pts.iter().zip(&normals) {
            assert!(dot(*q, *n) < -0.95, "towards the centre viewpoint: {q:?} {n:?}");
        }
    }

    #[tokio::test]
    async fn refuses_what_it_cannot_do() {
        let p = pipeline(Some(256), None);
        let err = p.predict(request(sphere(10), Outputs::default(), Orient::None), None).await.unwrap_err();
        assert!(matches!(err, Error::OutputUnavailable { output: "sharp", .. }), "{err}");
        let mut r = request(sphere(10), Outputs::default(), Orient::None);
        r.model = "nope".into();
        let err = p.predict(r, None).await.unwrap_err();
        assert_eq!(err.to_string(), "unknown model `nope`; available: fake, pca");
        let err = p
            .predict(request(Vec::new(), Outputs { normals: true, sharp: false }, Orient::None), None)
            .await
            .unwrap_err();
        assert!(matches!(err, Error::EmptyCloud));
    }

    #[test]
    fn option_parsing() {
        assert_eq!(Orient::parse("viewpoint:1,2,3").unwrap(), Orient::Viewpoint([1.0, 2.0, 3.0]));
        assert!(Orient::parse("viewpoint:1,2").is_err());
        assert!(Orient::parse("outward").is_err());
        assert_eq!(
            serde_json::from_str::<Orient>(r#"{"viewpoint": [0, 0, 5]}"#).unwrap(),
            Orient::Viewpoint([0.0, 0.0, 5.0])
        );
        assert_eq!(serde_json::from_str::<Orient>(r#""consistent""#).unwrap(), Orient::Consistent);
        assert!(serde_json::from_str::<Orient>(r#""sideways""#).is_err());
        assert_eq!(Outputs::parse(["sharp"]).unwrap(), Outputs { normals: false, sharp: true });
        assert!(matches!(Outputs::parse(["colour"]), Err(Error::UnknownOutput(_))));
    }
}
