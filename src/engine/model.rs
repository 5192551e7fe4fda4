//! One ONNX file: its `geoattn.*` metadata (the model card the server adapts to) and its session. A file is one
//! network answering one or several tasks (`geoattn.tasks = "normals,sharp"`: one trunk, both heads; the older
//! one-head files say `geoattn.task`). A file whose graph has a `neighbours` input gets each patch's xyz kNN
//! from here (`geoattn.k` columns, nearest first) instead of computing it in-graph.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{Tensor, TensorElementType};
use serde::Serialize;

use super::{Provider, Task};
use crate::geometry::knn::patch_neighbours;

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

pub struct OnnxModel {
    pub card: ModelCard,
    pub provider: Provider,
    input: String,
    /// The graph's `neighbours` input, when it takes the xyz kNN from outside.
    neighbours: Option<String>,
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
        let open_with = |provider: Provider, threads: usize| -> Result<(Session, Provider), LoadError> {
            let builder = Session::builder(env).map_err(|e| fail(&e))?;
            let builder = builder.with_intra_threads(threads.max(1)).map_err(|e| fail(&e))?;
            let (mut builder, provider) = register_provider(builder, provider);
            Ok((builder.commit_from_file(path).map_err(|e| fail(&e))?, provider))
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
        drop(meta);
        if card.patch_points < card.k.max(1) {
            return Err(LoadError::Contract {
                path: path.to_path_buf(),
                message: format!("patch_points {} < k {}", card.patch_points, card.k),
            });
        }
        let contract = |message: String| LoadError::Contract { path: path.to_path_buf(), message };
        let input = session.inputs().iter().find(|i| i.name() == "points").map(|i| i.name().to_string());
        let input = input.ok_or_else(|| contract("no input named `points`".into()))?;
        let neighbours = session.inputs().iter().find(|i| i.name() == "neighbours");
        if let Some(neighbours) = neighbours {
            let dtype = neighbours.dtype();
            if dtype.tensor_type() != Some(TensorElementType::Int64) {
                return Err(contract(format!("input `neighbours` is {dtype}, expected int64 [B, N, k]")));
            }
            let columns = dtype.tensor_shape().and_then(|s| s.get(2).copied());
            if dtype.tensor_shape().map(|s| s.len()) != Some(3)
                || columns.is_some_and(|c| c >= 0 && c as usize != card.k)
            {
                return Err(contract(format!("input `neighbours` is {dtype}, expected int64 [B, N, {}]", card.k)));
            }
        }
        let neighbours = neighbours.map(|i| i.name().to_string());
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
        Ok(Self { card, provider, input, neighbours, sessions: all, solo })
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
        let neighbours = match &self.neighbours {
            Some(name) => {
                let k = self.card.k.min(n);
                let rows: Vec<i64> = points.chunks_exact(n * 3).flat_map(|patch| patch_neighbours(patch, k)).collect();
                Some((name.as_str(), Tensor::from_array(([b, n, k], rows)).map_err(|e| e.to_string())?))
            }
            None => None,
        };
        let tensor = Tensor::from_array(([b, n, 3], points)).map_err(|e| e.to_string())?;
        let outputs = match neighbours {
            Some((name, rows)) => session.run(ort::inputs![self.input.as_str() => tensor, name => rows]),
            None => session.run(ort::inputs![self.input.as_str() => tensor]),
        };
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
