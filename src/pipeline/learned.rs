//! The learned models: tile the cloud into patches, run each network's patches through its batcher, merge
//! the per-patch votes back onto the points. Of a cloud whose first points only are asked about (a scanner
//! frame in its context), only those points get patches of their own; the rest fills the patches' bands.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{
    LEARNED_SHARP_THRESHOLD, Orient, Outputs, Pipeline, Prediction, Progress, Timings, apply_orient, cancellable, ms,
};
use crate::cancel::Cancel;
use crate::engine::{Head, LearnedModel, ModelCard, Task};
use crate::error::{Error, Result};
use crate::geometry::knn::KnnIndex;
use crate::geometry::merge::{merge_normals, merge_scalar, patch_weights};
use crate::geometry::tiling::{Tiling, TilingParams, tile_around};
use crate::geometry::{Point, UnitFrame};

/// What a request asks of a learned model once decoded: the cloud, of which the first `answered` points are asked
/// about (the rest is context), the outputs and their orientation.
pub(super) struct LearnedJob {
    pub points: Arc<Vec<Point>>,
    pub answered: usize,
    pub outputs: Outputs,
    pub orient: Orient,
}

impl Pipeline {
    pub(super) async fn run_learned(
        &self,
        model: &LearnedModel,
        job: LearnedJob,
        progress: Option<Progress>,
        cancel: &Cancel,
    ) -> Result<Prediction> {
        let LearnedJob { points, answered, outputs, orient: how } = job;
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
            let cell_fraction = self.config.cell_fraction;
            cancellable("tiling", cancel, &self.metrics, move |stop| {
                let frame = UnitFrame::of(&points);
                let how = match how {
                    Orient::Viewpoint(v) => Orient::Viewpoint(frame.apply(v)),
                    other => other,
                };
                let points = Arc::new(frame.apply_all(&points));
                stop.check()?;
                let index = KnnIndex::new(&points);
                let tilings = sizes
                    .into_iter()
                    .map(|p| {
                        let params = TilingParams::with_cell_fraction(p, cell_fraction);
                        Ok((p, Arc::new(tile_around(&points, &index, params, answered, stop)?)))
                    })
                    .collect::<std::result::Result<BTreeMap<usize, Arc<Tiling>>, _>>()?;
                Ok((points, how, tilings))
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
        let (normals, probability, t_merge, t_orient) = cancellable("merge", cancel, &self.metrics, move |stop| {
            let t = Instant::now();
            let m = pts.len();
            let probability = sharp_votes.map(|(votes, tiling)| {
                let weights = patch_weights(&pts, &tiling);
                let probs: Vec<Vec<f32>> = (0..tiling.patches.len())
                    .map(|p| votes.of_patch(p).iter().map(|&l| sigmoid(l)).collect())
                    .collect();
                merge_scalar(m, &tiling, &weights, &probs)
            });
            stop.check()?;
            let mut normals = normals_votes.map(|(votes, tiling)| {
                let weights = patch_weights(&pts, &tiling);
                let normals: Vec<Vec<Point>> = (0..tiling.patches.len())
                    .map(|p| votes.of_patch(p).chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
                    .collect();
                merge_normals(m, &tiling, &weights, &normals)
            });
            let t_merge = t.elapsed();
            stop.check()?;
            let t = Instant::now();
            // Only the points asked about: the context beyond the patches' bands has no votes to orient.
            if let Some(n) = normals.as_mut() {
                let probability = probability.as_deref().map(|p| &p[..answered]);
                apply_orient(&pts[..answered], &mut n[..answered], probability, how, None, stop)?;
            }
            Ok((normals, probability, t_merge, t.elapsed()))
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
