//! Model execution: the registry of ONNX models, their sessions and execution providers, and one dynamic
//! batcher per model. The only module that touches `ort`.

pub mod batcher;
pub mod blocks;
pub mod custom_op;
pub mod dense_bf16;
pub mod edge_layer;
pub mod gather_add_leaky_relu;
pub mod gather_reduce;
pub mod graph_rewrite;
pub mod in_flight;
pub mod model;
pub mod mul_max;
pub mod product_max;
pub mod product_top_k;
pub mod row_products;
pub mod row_top_k;
pub mod runtime;
pub mod tensor_shapes;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;

pub use batcher::{BatchConfig, Batcher, PatchModel, PatchResult};
pub use in_flight::InFlight;
pub use model::{ModelCard, OnnxModel};

use crate::metrics::Metrics;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    Normals,
    Sharp,
}

impl Task {
    pub fn output_name(self) -> &'static str {
        match self {
            Task::Normals => "normals",
            Task::Sharp => "sharp_logit",
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Task::Normals => "normals",
            Task::Sharp => "sharp",
        }
    }

    /// Floats per point: a normal or a logit.
    pub fn width(self) -> usize {
        match self {
            Task::Normals => 3,
            Task::Sharp => 1,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    Cpu,
    Cuda,
}

impl Provider {
    pub fn as_str(self) -> &'static str {
        match self {
            Provider::Cpu => "cpu",
            Provider::Cuda => "cuda",
        }
    }

    /// Batching defaults: on CPU a patch costs less alone than in a batch (a batch's N x N kNN and attention
    /// scores overflow the caches), so one patch per run and no waiting, with one run per session at once; a
    /// GPU wants large batches and can afford a few milliseconds to fill them.
    pub fn default_batching(self) -> (usize, Duration) {
        match self {
            Provider::Cpu => (1, Duration::ZERO),
            Provider::Cuda => (32, Duration::from_millis(5)),
        }
    }
}

/// The provider the build asks for: CUDA when compiled with the `cuda` feature, else CPU.
pub const fn preferred_provider() -> Provider {
    if cfg!(feature = "cuda") { Provider::Cuda } else { Provider::Cpu }
}

#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub models_dir: PathBuf,
    /// Intra-op threads per session.
    pub threads: usize,
    /// Sessions per model: batches of one model that run at once.
    pub sessions: usize,
    /// Intra-op threads of the session for a batch that has its model to itself; no such session at 1 or below
    /// `threads`.
    pub solo_threads: usize,
    /// Overrides of the provider-dependent defaults.
    pub max_batch: Option<usize>,
    pub max_queue_delay: Option<Duration>,
    pub queue_capacity: usize,
    /// The rewrites that run the graphs on the server's own kernels on CPU ([`graph_rewrite`]), each checked at
    /// load; none serves the files as written.
    pub rewrites: Vec<graph_rewrite::Rewrite>,
}

/// One network of a learned model: what its file says about it, where it runs, and its queue.
#[derive(Clone)]
pub struct Head {
    pub card: ModelCard,
    pub provider: Provider,
    pub batcher: Batcher,
}

/// A served learned model (`dgcnn`, `ga`): one network with both heads, or one network per task.
#[derive(Clone, Default)]
pub struct LearnedModel {
    pub networks: Vec<Head>,
}

impl LearnedModel {
    /// The network that answers `task`, if any.
    pub fn head(&self, task: Task) -> Option<&Head> {
        self.networks.iter().find(|h| h.card.tasks.contains(&task))
    }

    /// Tasks answered by some network, normals first.
    pub fn tasks(&self) -> Vec<Task> {
        [Task::Normals, Task::Sharp].into_iter().filter(|&t| self.head(t).is_some()).collect()
    }
}

pub struct Engine {
    pub learned: BTreeMap<String, LearnedModel>,
    pub provider: Provider,
    pub batching: BatchConfig,
    /// Files that were found but could not be served, with the reason.
    pub skipped: Vec<String>,
    /// Learned-model requests in progress (the batchers' test for a lone batch).
    pub in_flight: InFlight,
    _env: Option<Arc<ort::environment::Environment>>,
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Runtime(#[from] runtime::RuntimeError),
    #[error("cannot read the models directory {0}: {1}")]
    ModelsDir(PathBuf, std::io::Error),
}

/// Sessions loaded from disk, not yet serving (loading is blocking work; serving needs the runtime).
pub struct LoadedModels {
    env: Arc<ort::environment::Environment>,
    models: Vec<OnnxModel>,
    skipped: Vec<String>,
}

impl LoadedModels {
    /// Load ONNX Runtime and every `*.onnx` in `config.models_dir`. Files that fail to load are logged and
    /// skipped; a missing runtime library is an error.
    pub fn load(config: &EngineConfig) -> Result<Self, EngineError> {
        let lib = runtime::find_library()?;
        tracing::info!(library = %lib.display(), "loading ONNX Runtime");
        let env = Arc::new(runtime::init(&lib)?);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&config.models_dir)
            .map_err(|e| EngineError::ModelsDir(config.models_dir.clone(), e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "onnx") && p.is_file())
            .collect();
        files.sort();
        let mut models = Vec::new();
        let mut skipped = Vec::new();
        for file in files {
            match OnnxModel::load(
                &env,
                &file,
                config.threads,
                config.sessions,
                config.solo_threads,
                preferred_provider(),
                &config.rewrites,
            ) {
                Ok(m) => {
                    tracing::info!(file = %file.display(), arch = %m.card.arch, tasks = ?m.card.tasks, patch_points = m.card.patch_points, k = m.card.k, provider = m.provider.as_str(), "model loaded");
                    models.push(m);
                }
                Err(e) => {
                    tracing::error!(error = %e, "model skipped");
                    skipped.push(e.to_string());
                }
            }
        }
        Ok(Self { env, models, skipped })
    }
}

impl Engine {
    /// No learned models (the classical `pca` model needs none).
    pub fn classical_only() -> Self {
        let provider = Provider::Cpu;
        let (max_batch, max_delay) = provider.default_batching();
        Self {
            learned: BTreeMap::new(),
            provider,
            batching: BatchConfig { max_batch, max_delay, queue_capacity: 0 },
            skipped: Vec::new(),
            in_flight: InFlight::default(),
            _env: None,
        }
    }

    /// Serve `learned` models built elsewhere (e.g. with stand-in networks in tests), whose batchers count
    /// requests in `in_flight`.
    pub fn from_heads(
        learned: BTreeMap<String, LearnedModel>,
        provider: Provider,
        batching: BatchConfig,
        in_flight: InFlight,
    ) -> Self {
        Self { learned, provider, batching, skipped: Vec::new(), in_flight, _env: None }
    }

    /// Start a batcher per loaded model; must run inside a tokio runtime.
    pub fn start(loaded: LoadedModels, config: &EngineConfig, metrics: &Metrics) -> Self {
        let provider =
            if loaded.models.iter().any(|m| m.provider == Provider::Cuda) { Provider::Cuda } else { Provider::Cpu };
        let (max_batch, max_delay) = provider.default_batching();
        let batching = BatchConfig {
            max_batch: config.max_batch.unwrap_or(max_batch).max(1),
            max_delay: config.max_queue_delay.unwrap_or(max_delay),
            queue_capacity: config.queue_capacity.max(1),
        };
        let mut learned: BTreeMap<String, LearnedModel> = BTreeMap::new();
        let mut skipped = loaded.skipped;
        let in_flight = InFlight::default();
        for m in loaded.models {
            let entry = learned.entry(m.card.arch.clone()).or_default();
            if let Some(task) = m.card.tasks.iter().find(|&&t| entry.head(t).is_some()) {
                let existing = entry.head(*task).map(|h| h.card.file.clone()).unwrap_or_default();
                let msg = format!(
                    "{}: a {} {} network is already served from {existing}",
                    m.card.file,
                    m.card.arch,
                    task.as_str(),
                );
                tracing::warn!("{msg}");
                skipped.push(msg);
                continue;
            }
            let queue = queue_name(&m.card);
            metrics.provider.with_label_values(&[&queue, m.provider.as_str()]).set(1);
            let (card, provider) = (m.card.clone(), m.provider);
            let batcher = Batcher::spawn(queue, Arc::new(m), batching, in_flight.clone(), metrics.clone());
            entry.networks.push(Head { card, provider, batcher });
        }
        tracing::info!(
            provider = provider.as_str(),
            max_batch = batching.max_batch,
            max_delay_ms = batching.max_delay.as_secs_f64() * 1e3,
            queue_capacity = batching.queue_capacity,
            "engine started"
        );
        Self { learned, provider, batching, skipped, in_flight, _env: Some(loaded.env) }
    }
}

/// `ga` for a network with every head, `ga-normals` for a one-task network.
fn queue_name(card: &ModelCard) -> String {
    match card.tasks.as_slice() {
        [task] => format!("{}-{}", card.arch, task.as_str()),
        _ => card.arch.clone(),
    }
}
