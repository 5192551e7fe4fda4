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

use super::{Provider, Task, graph_rewrite};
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
    /// `solo_threads` where that is more than `threads`.
    pub fn load(
        env: &Environment,
        path: &Path,
        threads: usize,
        sessions: usize,
        solo_threads: usize,
        provider: Provider,
    ) -> Result<Self, LoadError> {
        let fail = |e: &dyn std::fmt::Display| LoadError::Session { path: path.to_path_buf(), message: e.to_string() };
        // On CPU the graph's feature-space selections and edge activations run on the server's own kernels
        // (graph_rewrite).
        let rewritten = match provider {
            Provider::Cpu => {
                let bytes = std::fs::read(path).map_err(|e| fail(&e))?;
                graph_rewrite::for_cpu(&bytes).map_err(|e| fail(&e))?
            }
            _ => None,
        };
        let rewritten_refused = std::cell::Cell::new(false);
        let open_with = |provider: Provider, threads: usize| -> Result<(Session, Provider), LoadError> {
            let builder = || {
                let builder = Session::builder(env).map_err(|e| fail(&e))?;
                let builder = builder.with_intra_threads(threads.max(1)).map_err(|e| fail(&e))?;
                Ok::<_, LoadError>(register_provider(builder, provider))
            };
            let (mut plain, provider) = builder()?;
            if let (Some(bytes), Provider::Cpu, false) = (&rewritten, provider, rewritten_refused.get()) {
                let domain = graph_rewrite::operators().map_err(|e| fail(&e))?;
                let mut with_kernels = plain.with_operators(domain).map_err(|e| fail(&e))?;
                match with_kernels.commit_from_memory(bytes) {
                    Ok(session) => return Ok((session, provider)),
                    // The rewrite matches node patterns, not tensor types: a graph it misjudged (a fused chain over
                    // integer tensors, say) is refused by ONNX Runtime and still loads as written.
                    Err(e) => {
                        tracing::warn!(path = %path.display(), error = %e, "the rewritten graph did not load; loading the file as written");
                        rewritten_refused.set(true);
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
        // The other sessions only once the file has passed its checks.
        let mut all = vec![Mutex::new(session)];
        for _ in 1..sessions.max(1) {
            all.push(Mutex::new(open(provider)?.0));
        }
        let solo = if solo_threads > threads.max(1) && provider == Provider::Cpu {
            Some(Mutex::new(open_with(provider, solo_threads)?.0))
        } else {
            None
        };
        Ok(Self { card, provider, inputs, sessions: all, solo })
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
