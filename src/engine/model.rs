//! One ONNX file: its `geoattn.*` metadata (the model card the server adapts to) and its session. A file is one
//! network answering one or several tasks (`geoattn.tasks = "normals,sharp"`: one trunk, both heads; the older
//! one-head files say `geoattn.task`). What the graph takes per patch is told by its input names ([`GraphInputs`]):
//! the current files take their input features, computed here from each patch's xyz kNN (`geoattn.k` columns,
//! nearest first); older ones take the raw points, with or without that kNN.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::{Session, SessionInputValue};
use ort::value::{Tensor, TensorElementType, ValueType};
use serde::Serialize;

use super::graph_rewrite::{self, Rewrite};
use super::{Provider, Task};
use crate::geometry::knn::patch_neighbours;
use crate::geometry::patch_features::{FeatureLayout, LOCAL_PCA_V1, local_pca_features};

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("{path}: {message}")]
    Session { path: PathBuf, message: String },
    #[error("{path}: metadata `{key}` {problem}")]
    Metadata { path: PathBuf, key: &'static str, problem: String },
    #[error("{path}: {message}")]
    Contract { path: PathBuf, message: String },
}

/// What a model file says about itself (`metadata_props`).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ModelCard {
    /// `dgcnn` or `ga`.
    pub arch: String,
    /// What the network answers, in the order of its values per patch.
    pub tasks: Vec<Task>,
    /// Points per patch the network was trained at.
    pub patch_points: usize,
    /// Neighbours of its in-graph kNN; patches must have at least this many points.
    pub k: usize,
    pub version: String,
    /// Data recipe id.
    pub data: String,
    /// Validation metrics recorded at export.
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
    pub file: String,
}

/// A graph's inputs, by contract.
#[derive(Debug, Clone, PartialEq)]
enum GraphInputs {
    /// `features` [B,N,F] and `pca_normals` [B,N,3|6] (`geoattn.features = local-pca-v1`), computed here from the
    /// patch's xyz kNN; and, where the graph has it, `neighbours` int64 [B,N,w]: the first w columns of that kNN.
    Features { layout: FeatureLayout, neighbours: Option<usize> },
    /// `points` [B,N,3] raw coordinates, and `neighbours` int64 [B,N,geoattn.k] when it takes the kNN from outside.
    Points { neighbours: bool },
}

pub struct OnnxModel {
    pub card: ModelCard,
    pub provider: Provider,
    inputs: GraphInputs,
    /// Sessions of the same file, one per batch that may run at once (ort runs a session with `&mut self`).
    sessions: Vec<Mutex<Session>>,
    /// A session with more intra-op threads (by default those of all `sessions` together) for a batch that has
    /// the model to itself: a lone patch on one single-threaded session would leave the other cores idle.
    solo: Option<Mutex<Session>>,
}

impl OnnxModel {
    /// Load `path` into `sessions` sessions of `threads` intra-op threads each, and on CPU a solo session of
    /// `solo_threads` where that is more than `threads`; on CPU with the graph rewritten to the server's own
    /// kernels unless `rewrite` is false, each rewrite kept only where the rewritten graph answers a probe patch
    /// as the file does ([`OnnxModel::check_rewrites`]).
    pub fn load(
        env: &Environment,
        path: &Path,
        threads: usize,
        sessions: usize,
        solo_threads: usize,
        provider: Provider,
        rewrites: &[Rewrite],
    ) -> Result<Self, LoadError> {
        let fail = |e: &dyn std::fmt::Display| LoadError::Session { path: path.to_path_buf(), message: e.to_string() };
        let original = match (provider, rewrites.is_empty()) {
            (Provider::Cpu, false) => Some(std::fs::read(path).map_err(|e| fail(&e))?),
            _ => None,
        };
        // The graph the sessions load: the rewritten one, until it is refused or fails its check.
        let graph = std::cell::RefCell::new(match &original {
            Some(bytes) => graph_rewrite::for_cpu_with(bytes, rewrites).map_err(|e| fail(&e))?,
            None => None,
        });
        let open_with = |provider: Provider, threads: usize| -> Result<(Session, Provider), LoadError> {
            let builder = || {
                let builder = Session::builder(env).map_err(|e| fail(&e))?;
                let builder = builder.with_intra_threads(threads.max(1)).map_err(|e| fail(&e))?;
                Ok::<_, LoadError>(register_provider(builder, provider))
            };
            let (mut plain, provider) = builder()?;
            let rewritten = graph.borrow().clone();
            if let (Some(bytes), Provider::Cpu) = (rewritten, provider) {
                let domain = graph_rewrite::operators().map_err(|e| fail(&e))?;
                let mut with_kernels = plain.with_operators(domain).map_err(|e| fail(&e))?;
                match with_kernels.commit_from_memory(&bytes) {
                    Ok(session) => return Ok((session, provider)),
                    // The rewrite matches node patterns, not tensor types: a graph it misjudged (a fused chain over
                    // integer tensors, say) is refused by ONNX Runtime and still loads as written.
                    Err(e) => {
                        tracing::warn!(path = %path.display(), error = %e, "the rewritten graph did not load; loading the file as written");
                        graph.replace(None);
                        plain = builder()?.0;
                    }
                }
            }
            Ok((plain.commit_from_file(path).map_err(|e| fail(&e))?, provider))
        };
        let open = |provider: Provider| open_with(provider, threads);
        let (session, provider) = open(provider)?;

        let meta = session.metadata().map_err(|e| fail(&e))?;
        let get = |key: &'static str| {
            meta.custom(key).ok_or_else(|| LoadError::Metadata {
                path: path.to_path_buf(),
                key,
                problem: "is missing".into(),
            })
        };
        let number = |key: &'static str| -> Result<usize, LoadError> {
            let v = get(key)?;
            v.trim().parse().map_err(|_| LoadError::Metadata {
                path: path.to_path_buf(),
                key,
                problem: format!("`{v}` is not a positive integer"),
            })
        };
        let declared = meta.custom("geoattn.tasks").or_else(|| meta.custom("geoattn.task"));
        let declared = declared.ok_or_else(|| LoadError::Metadata {
            path: path.to_path_buf(),
            key: "geoattn.tasks",
            problem: "is missing".into(),
        })?;
        let tasks = parse_tasks(&declared).map_err(|problem| LoadError::Metadata {
            path: path.to_path_buf(),
            key: "geoattn.tasks",
            problem,
        })?;
        let card = ModelCard {
            arch: get("geoattn.arch")?,
            tasks,
            patch_points: number("geoattn.patch_points")?,
            k: number("geoattn.k")?,
            version: get("geoattn.version").unwrap_or_default(),
            data: get("geoattn.data").unwrap_or_default(),
            metrics: get("geoattn.metrics")
                .ok()
                .and_then(|m| serde_json::from_str(&m).ok())
                .unwrap_or(serde_json::Value::Null),
            file: path.display().to_string(),
        };
        if card.patch_points < card.k.max(1) {
            return Err(LoadError::Contract {
                path: path.to_path_buf(),
                message: format!("patch_points {} < k {}", card.patch_points, card.k),
            });
        }
        let contract = |message: String| LoadError::Contract { path: path.to_path_buf(), message };
        let declared_features = meta.custom("geoattn.features");
        drop(meta);
        let inputs = graph_inputs(&session, &card, declared_features.as_deref()).map_err(contract)?;
        for task in &card.tasks {
            let output = task.output_name();
            if !session.outputs().iter().any(|o| o.name() == output) {
                return Err(contract(format!("no output named `{output}` for task {}", task.as_str())));
            }
        }
        let mut model = Self { card, provider, inputs, sessions: vec![Mutex::new(session)], solo: None };
        if let Some(original) = original.filter(|_| graph.borrow().is_some()) {
            let open_plain = || {
                let kept = graph.replace(None);
                let plain = open(provider).map(|(s, _)| s);
                graph.replace(kept);
                plain
            };
            let open_made = |made: &[Rewrite]| -> Result<Option<Session>, LoadError> {
                let Some(bytes) = graph_rewrite::for_cpu_with(&original, made).map_err(|e| fail(&e))? else {
                    return Ok(None);
                };
                graph.replace(Some(bytes));
                let session = open(provider)?.0;
                Ok(graph.borrow().is_some().then_some(session))
            };
            match model.check_rewrites(rewrites, open_plain()?, open_made).map_err(|e| fail(&e))? {
                Checked::Passed => {}
                Checked::Without(session) => model.sessions[0] = Mutex::new(session),
                Checked::AsWritten(plain) => {
                    graph.replace(None);
                    model.sessions[0] = Mutex::new(plain);
                }
            }
        }
        // The other sessions only once the file has passed its checks, on the graph that passed them.
        for _ in 1..sessions.max(1) {
            model.sessions.push(Mutex::new(open(provider)?.0));
        }
        if solo_threads > threads.max(1) && provider == Provider::Cpu {
            model.solo = Some(Mutex::new(open_with(provider, solo_threads)?.0));
        }
        Ok(model)
    }

    /// The first session runs the rewritten graph: it must answer a probe patch as the file as written does
    /// (`plain`), or the rewrites are left out one at a time (`open_made` opens a session of the file with the
    /// rewrites given, `None` where that leaves nothing to rewrite or the graph is refused) until one answers
    /// as the file does; where none does, the file is served as written. A kernel that answers wrong is then a
    /// warning at start and a slower server, never a wrong answer.
    fn check_rewrites(
        &self,
        rewrites: &[Rewrite],
        mut plain: Session,
        mut open_made: impl FnMut(&[Rewrite]) -> Result<Option<Session>, LoadError>,
    ) -> Result<Checked, String> {
        let n = self.card.patch_points;
        let probe = probe_patch(n);
        let reference = self.run_on(&mut plain, probe.clone(), 1, n)?;
        // A kernel that fails on the probe (shapes it refuses) counts as one that answers otherwise.
        let agrees = |made: &[Rewrite], answered: Result<Vec<f32>, String>| match answered {
            Ok(answered) => answers_agree(&self.card.tasks, &reference, &answered, n, Tolerance::of(made)),
            Err(e) => {
                tracing::warn!(file = %self.card.file, error = %e, "a rewritten graph failed on the probe patch");
                false
            }
        };
        if agrees(rewrites, self.run(probe.clone(), 1, n)) {
            tracing::debug!(file = %self.card.file, "the rewritten graph answers a probe patch as the file does");
            return Ok(Checked::Passed);
        }
        tracing::warn!(file = %self.card.file, "the rewritten graph answers a probe patch otherwise than the file; leaving rewrites out");
        for &left_out in rewrites {
            let made: Vec<Rewrite> = rewrites.iter().copied().filter(|&r| r != left_out).collect();
            let Some(mut session) = open_made(&made).map_err(|e| e.to_string())? else { continue };
            if agrees(&made, self.run_on(&mut session, probe.clone(), 1, n)) {
                tracing::warn!(file = %self.card.file, left_out = left_out.as_str(), "serving the graph without one rewrite");
                return Ok(Checked::Without(session));
            }
        }
        tracing::warn!(file = %self.card.file, "no rewrite passes; serving the file as written");
        Ok(Checked::AsWritten(plain))
    }

    /// Run `b` patches of `n` points (`points.len() == b * n * 3`) on a free session. Returns, patch after
    /// patch, each task's values in `card.tasks` order (`n * 3` normals, `n` logits), checked against the contract.
    pub fn run(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        // The batcher runs at most `sessions.len()` batches at once, so one of them is free.
        let mut session = self
            .sessions
            .iter()
            .find_map(|s| s.try_lock().ok())
            .unwrap_or_else(|| self.sessions[0].lock().unwrap_or_else(|poisoned| poisoned.into_inner()));
        self.run_on(&mut session, points, b, n)
    }

    /// `run` for a batch that has the model to itself, spread over every session's threads where there is a
    /// session for that (`solo`).
    pub fn run_alone(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        match self.solo.as_ref().and_then(|s| s.try_lock().ok()) {
            Some(mut solo) => self.run_on(&mut solo, points, b, n),
            None => self.run(points, b, n),
        }
    }

    /// Whether `run_alone` uses more threads than `run`.
    pub fn has_solo_session(&self) -> bool {
        self.solo.is_some()
    }

    fn run_on(&self, session: &mut Session, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        let outputs = session.run(self.feeds(points, b, n)?);
        let outputs = outputs.map_err(|e| e.to_string())?;
        let mut per_task = Vec::with_capacity(self.card.tasks.len());
        for &task in &self.card.tasks {
            let name = task.output_name();
            let value = outputs.get(name).ok_or_else(|| format!("no output `{name}`"))?;
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| e.to_string())?;
            let want: Vec<i64> = match task {
                Task::Normals => vec![b as i64, n as i64, 3],
                Task::Sharp => vec![b as i64, n as i64],
            };
            if shape.as_ref() != want.as_slice() {
                return Err(format!("output `{name}` has shape {:?}, expected {want:?}", shape.as_ref()));
            }
            per_task.push((task.width() * n, data));
        }
        let mut out = Vec::with_capacity(b * n * self.card.values_per_point());
        for patch in 0..b {
            for &(len, data) in &per_task {
                out.extend_from_slice(&data[patch * len..(patch + 1) * len]);
            }
        }
        Ok(out)
    }
}

impl OnnxModel {
    /// The graph's inputs for `b` patches of `n` points.
    fn feeds(
        &self,
        points: Vec<f32>,
        b: usize,
        n: usize,
    ) -> Result<Vec<(&'static str, SessionInputValue<'static>)>, String> {
        let tensor_error = |e: ort::Error| e.to_string();
        let k = self.card.k.min(n);
        let knn = |patch: &[f32]| patch_neighbours(patch, k);
        let mut feeds: Vec<(&'static str, SessionInputValue<'static>)> = Vec::with_capacity(3);
        match self.inputs {
            GraphInputs::Points { neighbours } => {
                if neighbours {
                    let rows: Vec<i64> = points.chunks_exact(n * 3).flat_map(knn).collect();
                    feeds.push(("neighbours", Tensor::from_array(([b, n, k], rows)).map_err(tensor_error)?.into()));
                }
                feeds.push(("points", Tensor::from_array(([b, n, 3], points)).map_err(tensor_error)?.into()));
            }
            GraphInputs::Features { layout, neighbours } => {
                if k < layout.neighbours() {
                    return Err(format!(
                        "patches of {n} points are smaller than the features' {} neighbours",
                        layout.neighbours()
                    ));
                }
                let mut features = Vec::with_capacity(b * n * layout.width());
                let mut normals = Vec::with_capacity(b * n * layout.normals_width());
                let mut first_columns: Vec<i64> = Vec::with_capacity(b * n * neighbours.unwrap_or(0));
                for patch in points.chunks_exact(n * 3) {
                    let rows = knn(patch);
                    let (f, p) = local_pca_features(patch, &rows, k, layout);
                    features.extend_from_slice(&f);
                    normals.extend_from_slice(&p);
                    if let Some(w) = neighbours {
                        first_columns.extend(rows.chunks_exact(k).flat_map(|row| &row[..w]));
                    }
                }
                let features = Tensor::from_array(([b, n, layout.width()], features)).map_err(tensor_error)?;
                let normals = Tensor::from_array(([b, n, layout.normals_width()], normals)).map_err(tensor_error)?;
                feeds.push(("features", features.into()));
                feeds.push(("pca_normals", normals.into()));
                if let Some(w) = neighbours {
                    feeds.push((
                        "neighbours",
                        Tensor::from_array(([b, n, w], first_columns)).map_err(tensor_error)?.into(),
                    ));
                }
            }
        }
        Ok(feeds)
    }

    /// Batches that can run at once: one per session.
    pub fn sessions(&self) -> usize {
        self.sessions.len()
    }
}

impl ModelCard {
    /// Floats per point across the network's tasks.
    pub fn values_per_point(&self) -> usize {
        self.tasks.iter().map(|t| t.width()).sum()
    }

    /// Where `task`'s values start within a patch's values, in floats per point (times `n` for the offset).
    pub fn offset_per_point(&self, task: Task) -> Option<usize> {
        let at = self.tasks.iter().position(|&t| t == task)?;
        Some(self.tasks[..at].iter().map(|t| t.width()).sum())
    }
}

/// The contract a graph's inputs follow, checked against its metadata: names, element types and static widths.
fn graph_inputs(session: &Session, card: &ModelCard, declared_features: Option<&str>) -> Result<GraphInputs, String> {
    let input = |name: &str| session.inputs().iter().find(|i| i.name() == name).map(|i| i.dtype().clone());
    // [B, N, width] of `element`, with `width` fixed where the graph fixes it.
    let shaped = |name: &str, dtype: &ValueType, element: TensorElementType| -> Result<Option<usize>, String> {
        let shape = dtype.tensor_shape().filter(|s| s.len() == 3 && dtype.tensor_type() == Some(element));
        let shape = shape.ok_or_else(|| format!("input `{name}` is {dtype}, expected {element} [B, N, width]"))?;
        Ok((shape[2] >= 0).then_some(shape[2] as usize))
    };
    let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
    let expected = |allowed: &[&str]| -> Result<(), String> {
        match names.iter().find(|n| !allowed.contains(n)) {
            Some(other) => Err(format!("unknown input `{other}` (the graph takes {allowed:?})")),
            None => Ok(()),
        }
    };
    let neighbours = input("neighbours");
    let neighbour_width = match &neighbours {
        Some(dtype) => shaped("neighbours", dtype, TensorElementType::Int64)?,
        None => None,
    };
    if let Some(features) = input("features") {
        expected(&["features", "pca_normals", "neighbours"])?;
        if declared_features != Some(LOCAL_PCA_V1) {
            return Err(format!(
                "input `features` needs metadata geoattn.features = {LOCAL_PCA_V1}, found {declared_features:?}"
            ));
        }
        let width = shaped("features", &features, TensorElementType::Float32)?;
        let layout = width.and_then(FeatureLayout::from_width);
        let layout =
            layout.ok_or_else(|| format!("input `features` is {features}, expected 20, 37 or 43 per point"))?;
        let normals = input("pca_normals").ok_or("input `features` without `pca_normals`")?;
        if shaped("pca_normals", &normals, TensorElementType::Float32)? != Some(layout.normals_width()) {
            return Err(format!(
                "input `pca_normals` is {normals}, expected float32 [B, N, {}]",
                layout.normals_width()
            ));
        }
        if card.k < layout.neighbours() {
            return Err(format!(
                "geoattn.k {} is fewer neighbours than the features read ({})",
                card.k,
                layout.neighbours()
            ));
        }
        let neighbours = match (neighbours, neighbour_width) {
            (None, _) => None,
            (Some(_), Some(w)) if w >= 1 && w <= card.k => Some(w),
            (Some(dtype), _) => {
                return Err(format!("input `neighbours` is {dtype}, expected int64 [B, N, 1..={}]", card.k));
            }
        };
        return Ok(GraphInputs::Features { layout, neighbours });
    }
    expected(&["points", "neighbours"])?;
    if input("points").is_none() {
        return Err("no input named `points` or `features`".into());
    }
    if let Some(dtype) = &neighbours {
        if neighbour_width.is_some_and(|w| w != card.k) {
            return Err(format!("input `neighbours` is {dtype}, expected int64 [B, N, {}]", card.k));
        }
    }
    Ok(GraphInputs::Points { neighbours: neighbours.is_some() })
}

/// `normals`, `sharp` or both, comma-separated, each once.
fn parse_tasks(declared: &str) -> Result<Vec<Task>, String> {
    let mut tasks = Vec::new();
    for name in declared.split(',').map(str::trim) {
        let task = match name {
            "normals" => Task::Normals,
            "sharp" => Task::Sharp,
            other => return Err(format!("`{other}` is not normals|sharp")),
        };
        if tasks.contains(&task) {
            return Err(format!("`{name}` is listed twice"));
        }
        tasks.push(task);
    }
    Ok(tasks)
}

#[cfg(feature = "cuda")]
fn register_provider(
    builder: ort::session::builder::SessionBuilder,
    provider: Provider,
) -> (ort::session::builder::SessionBuilder, Provider) {
    if provider != Provider::Cuda {
        return (builder, Provider::Cpu);
    }
    let cuda = ort::ep::CUDA::default().build().error_on_failure();
    match builder.with_execution_providers([cuda]) {
        Ok(builder) => (builder, Provider::Cuda),
        Err(e) => {
            tracing::warn!(error = %e, "the CUDA execution provider could not start; running on CPU");
            (e.recover(), Provider::Cpu)
        }
    }
}

#[cfg(not(feature = "cuda"))]
fn register_provider(
    builder: ort::session::builder::SessionBuilder,
    _provider: Provider,
) -> (ort::session::builder::SessionBuilder, Provider) {
    (builder, Provider::Cpu)
}

/// How far a rewritten graph's answer may be from the file's on the probe patch: normals within `normal` on a
/// share `normals_share` of the points, sharp logits within `logit` (relative, above 1) on `logits_share`.
#[derive(Debug, Clone, Copy)]
struct Tolerance {
    normal: f32,
    normals_share: f64,
    logit: f32,
    logits_share: f64,
}

impl Tolerance {
    /// Kernels that round differently: a near-tie in some point's feature-space neighbours may pick the other
    /// neighbour, and the patch's global maximum carries that to every point a little
    /// (models/training/tests/test_onnx.py measures the same).
    const FLOAT32: Tolerance = Tolerance { normal: 1e-2, normals_share: 0.99, logit: 1e-3, logits_share: 0.95 };
    /// The layers past the selections in bfloat16 as well: each of their operands rounded to 8 significant bits.
    const BFLOAT16: Tolerance = Tolerance { normal: 3e-2, normals_share: 0.99, logit: 3e-2, logits_share: 0.95 };

    /// The tolerance of a graph with the rewrites `made`.
    fn of(made: &[Rewrite]) -> Self {
        if made.contains(&Rewrite::DenseBf16) { Self::BFLOAT16 } else { Self::FLOAT32 }
    }
}

/// Whether `answered` is `reference` within `tolerance`; a value not finite in one answer only is a disagreement.
fn answers_agree(tasks: &[Task], reference: &[f32], answered: &[f32], n: usize, tolerance: Tolerance) -> bool {
    let values: usize = tasks.iter().map(|t| t.width() * n).sum();
    if reference.len() != values || answered.len() != values {
        return false;
    }
    let mut at = 0;
    for task in tasks {
        let width = task.width();
        let (r, a) = (&reference[at..at + width * n], &answered[at..at + width * n]);
        at += width * n;
        if r.iter().zip(a).any(|(x, y)| x.is_finite() != y.is_finite()) {
            return false;
        }
        let close = r.chunks_exact(width).zip(a.chunks_exact(width)).filter(|(x, y)| match task {
            Task::Normals => x.iter().zip(*y).all(|(p, q)| !p.is_finite() || (p - q).abs() <= tolerance.normal),
            Task::Sharp => (x[0] - y[0]).abs() <= tolerance.logit * x[0].abs().max(1.0) || !x[0].is_finite(),
        });
        let needed = match task {
            Task::Normals => tolerance.normals_share,
            Task::Sharp => tolerance.logits_share,
        };
        if (close.count() as f64) < needed * n as f64 {
            return false;
        }
    }
    true
}

/// What [`OnnxModel::check_rewrites`] found of the rewritten graph.
enum Checked {
    /// It answers as the file does.
    Passed,
    /// It does not; this session of the graph with a rewrite left out does.
    Without(Session),
    /// Nothing rewritten answers as the file does: this session of the file as written.
    AsWritten(Session),
}

/// A patch of `n` points to check a graph with: half on a sphere, half on a cube's faces, each jittered so that
/// no two neighbours are equally far (exact ties would pick neighbours by rounding), in the unit box.
fn probe_patch(n: usize) -> Vec<f32> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let jitter = |i: usize, axis: usize| (((i * 7919 + axis * 104_729) % 1009) as f32 / 1009.0 - 0.5) * 1e-3;
    let mut points = Vec::with_capacity(n * 3);
    for i in 0..n {
        let p = if i % 2 == 0 {
            let z = 1.0 - (i as f32 + 0.5) / n as f32 * 2.0;
            let r = (1.0 - z * z).max(0.0).sqrt();
            [0.3 * r * (golden * i as f32).cos(), 0.3 * r * (golden * i as f32).sin(), 0.3 * z]
        } else {
            let (u, v) = ((i * 37 % 97) as f32 / 97.0 - 0.5, (i * 61 % 89) as f32 / 89.0 - 0.5);
            let face = i % 6;
            let mut q = [u * 0.4, v * 0.4, 0.2];
            q.swap(2, face % 3);
            if face >= 3 {
                q[face % 3] = -q[face % 3];
            }
            [q[0] + 0.6, q[1], q[2]]
        };
        points.extend((0..3).map(|axis| p[axis] + jitter(i, axis)));
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    const TASKS: [Task; 2] = [Task::Normals, Task::Sharp];

    /// `n` points' normals and logits, as `run_on` lays them out for one patch.
    fn answer(n: usize) -> Vec<f32> {
        let normals = (0..n).flat_map(|i| [(i as f32).sin(), (i as f32).cos(), 0.0]);
        normals.chain((0..n).map(|i| i as f32 / 10.0 - 5.0)).collect()
    }

    #[test]
    fn rounding_and_a_few_flipped_ties_agree_a_wrong_kernel_does_not() {
        let n = 1000;
        let reference = answer(n);
        assert!(answers_agree(&TASKS, &reference, &reference, n, Tolerance::FLOAT32));
        let rounded: Vec<f32> = reference.iter().map(|v| v + 1e-5).collect();
        assert!(answers_agree(&TASKS, &reference, &rounded, n, Tolerance::FLOAT32), "float rounding");
        let mut flipped = reference.clone();
        for i in 0..5 {
            flipped[3 * i * 100] += 0.5;
        }
        assert!(answers_agree(&TASKS, &reference, &flipped, n, Tolerance::FLOAT32), "five points on a near-tie");
        let mut wrong = reference.clone();
        for i in 0..50 {
            wrong[3 * i * 20 + 1] = -wrong[3 * i * 20 + 1];
        }
        assert!(!answers_agree(&TASKS, &reference, &wrong, n, Tolerance::FLOAT32), "5% of the normals off");
        let mut logits = reference.clone();
        for v in &mut logits[3 * n..3 * n + 100] {
            *v += 1.0;
        }
        assert!(!answers_agree(&TASKS, &reference, &logits, n, Tolerance::FLOAT32), "10% of the logits off");
        let mut nan = reference.clone();
        nan[7] = f32::NAN;
        assert!(
            !answers_agree(&TASKS, &reference, &nan, n, Tolerance::FLOAT32),
            "a value not finite in one answer only"
        );
        assert!(!answers_agree(&TASKS, &reference, &reference[..3 * n], n, Tolerance::FLOAT32), "a task missing");
    }

    #[test]
    fn the_probe_patch_has_no_two_points_alike() {
        let probe = probe_patch(2048);
        let mut points: Vec<[u32; 3]> = probe.chunks_exact(3).map(|p| [p[0], p[1], p[2]].map(f32::to_bits)).collect();
        points.sort_unstable();
        points.dedup();
        assert_eq!(points.len(), 2048);
        assert!(probe.iter().all(|c| c.is_finite() && c.abs() < 1.0));
    }
}
