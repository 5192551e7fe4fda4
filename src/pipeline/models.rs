//! The one model lookup: which models are served, what each can answer, and how the learned ones run.
//! Adapters describe models from here, never from the engine.

use super::{Outputs, PCA_MODEL, Pipeline};
use crate::engine::{BatchConfig, LearnedModel, ModelCard, Provider, Task};
use crate::error::{Error, Result};

/// A served model, as [`Pipeline::model`] found it.
#[derive(Clone, Copy)]
pub struct ServedModel<'a> {
    name: &'a str,
    kind: ModelKind<'a>,
    /// Neighbourhood size of the classical model.
    pca_k: usize,
}

#[derive(Clone, Copy)]
pub(super) enum ModelKind<'a> {
    Classical,
    Learned(&'a LearnedModel),
}

impl<'a> ServedModel<'a> {
    pub fn name(&self) -> &'a str {
        self.name
    }

    /// `pca`, which runs no network.
    pub fn is_classical(&self) -> bool {
        matches!(self.kind, ModelKind::Classical)
    }

    pub(super) fn kind(&self) -> ModelKind<'a> {
        self.kind
    }

    /// Whether the model can produce `task`'s output.
    pub fn answers(&self, task: Task) -> bool {
        match self.kind {
            ModelKind::Classical => true,
            ModelKind::Learned(m) => m.head(task).is_some(),
        }
    }

    /// The tasks the model answers, normals first.
    pub fn tasks(&self) -> Vec<Task> {
        [Task::Normals, Task::Sharp].into_iter().filter(|&t| self.answers(t)).collect()
    }

    /// The networks of a learned model (none for `pca`): what each file says about itself, and where it runs.
    pub fn networks(&self) -> Vec<(Provider, &'a ModelCard)> {
        match self.kind {
            ModelKind::Classical => Vec::new(),
            ModelKind::Learned(m) => m.networks.iter().map(|h| (h.provider, &h.card)).collect(),
        }
    }

    /// The largest patch the model's networks take (none for `pca`, which tiles nothing).
    pub fn patch_points(&self) -> Option<usize> {
        self.networks().iter().map(|(_, card)| card.patch_points).max()
    }

    /// Neighbourhood size.
    pub fn k(&self) -> usize {
        match self.kind {
            ModelKind::Classical => self.pca_k,
            ModelKind::Learned(_) => self.networks().iter().map(|(_, card)| card.k).max().unwrap_or(0),
        }
    }

    /// Refuses outputs the model cannot produce.
    pub fn check_outputs(&self, outputs: Outputs) -> Result<()> {
        for (wanted, task) in [(outputs.normals, Task::Normals), (outputs.sharp, Task::Sharp)] {
            if wanted && !self.answers(task) {
                return Err(Error::OutputUnavailable {
                    model: self.name.to_string(),
                    output: task.as_str(),
                    reason: format!("no loaded {} network answers {}", self.name, task.as_str()),
                });
            }
        }
        Ok(())
    }
}

/// How the learned models run, for the model listing.
pub struct EngineSummary<'a> {
    pub provider: Provider,
    pub batching: BatchConfig,
    /// Files found in the models directory that are not served, with the reason.
    pub skipped: &'a [String],
}

impl Pipeline {
    /// Served model names: the learned ones found on disk, then `pca`.
    pub fn model_names(&self) -> Vec<String> {
        self.engine.learned.keys().cloned().chain([PCA_MODEL.to_string()]).collect()
    }

    /// The served model called `name`; every protocol looks models up here.
    pub fn model(&self, name: &str) -> Result<ServedModel<'_>> {
        let pca_k = self.config.pca.k;
        if name == PCA_MODEL {
            return Ok(ServedModel { name: PCA_MODEL, kind: ModelKind::Classical, pca_k });
        }
        match self.engine.learned.get_key_value(name) {
            Some((name, model)) => Ok(ServedModel { name, kind: ModelKind::Learned(model), pca_k }),
            None => Err(Error::UnknownModel { name: name.to_string(), available: self.model_names().join(", ") }),
        }
    }

    /// Every served model, in [`Pipeline::model_names`] order.
    pub fn models(&self) -> Vec<ServedModel<'_>> {
        let pca_k = self.config.pca.k;
        let learned =
            self.engine.learned.iter().map(|(name, m)| ServedModel { name, kind: ModelKind::Learned(m), pca_k });
        learned.chain([ServedModel { name: PCA_MODEL, kind: ModelKind::Classical, pca_k }]).collect()
    }

    pub fn engine_summary(&self) -> EngineSummary<'_> {
        EngineSummary { provider: self.engine.provider, batching: self.engine.batching, skipped: &self.engine.skipped }
    }
}
