//! One ONNX file: its `geoattn.*` metadata (the model card the server adapts to) and its session.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::Tensor;
use serde::Serialize;

use super::{Provider, Task};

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
    pub task: Task,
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
    output: String,
    // ort sessions run with `&mut self`; one batch at a time per model is what the batcher wants anyway.
    session: Mutex<Session>,
}

impl OnnxModel {
    pub fn load(env: &Environment, path: &Path, threads: usize, provider: Provider) -> Result<Self, LoadError> {
        let fail = |e: &dyn std::fmt::Display| LoadError::Session { path: path.to_path_buf(), message: e.to_string() };
        let mut builder = Session::builder(env).map_err(|e| fail(&e))?;
        builder = builder.with_intra_threads(threads.max(1)).map_err(|e| fail(&e))?;
        let (builder, provider) = register_provider(builder, provider);
        let mut builder = builder;
        let session = builder.commit_from_file(path).map_err(|e| fail(&e))?;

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
        let task = match get("geoattn.task")?.as_str() {
            "normals" => Task::Normals,
            "sharp" => Task::Sharp,
            other => {
                return Err(LoadError::Metadata {
                    path: path.to_path_buf(),
                    key: "geoattn.task",
                    problem: format!("`{other}` is not normals|sharp"),
                });
            }
        };
        let card = ModelCard {
            arch: get("geoattn.arch")?,
            task,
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
        let output = task.output_name();
        if !session.outputs().iter().any(|o| o.name() == output) {
            return Err(contract(format!("no output named `{output}` for task {task:?}")));
        }
        Ok(Self { card, provider, input, output: output.to_string(), session: Mutex::new(session) })
    }

    /// Run `b` patches of `n` points (`points.len() == b * n * 3`). Returns `b * n * 3` normals or `b * n`
    /// logits, row-major, checked against the contract.
    pub fn run(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        let tensor = Tensor::from_array(([b, n, 3], points)).map_err(|e| e.to_string())?;
        let mut session = self.session.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let outputs = session.run(ort::inputs![self.input.as_str() => tensor]).map_err(|e| e.to_string())?;
        let value = outputs.get(&self.output).ok_or_else(|| format!("no output `{}`", self.output))?;
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| e.to_string())?;
        let want: Vec<i64> = match self.card.task {
            Task::Normals => vec![b as i64, n as i64, 3],
            Task::Sharp => vec![b as i64, n as i64],
        };
        if shape.as_ref() != want.as_slice() {
            return Err(format!("output `{}` has shape {:?}, expected {want:?}", self.output, shape.as_ref()));
        }
        Ok(data.to_vec())
    }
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
