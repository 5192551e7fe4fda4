//! The learned models: tile the cloud into patches, run each network's patches through its batcher, merge
//! the per-patch votes back onto the points. A rotation ensemble repeats that pass on rotated copies of the
//! cloud, each tiled anew (the networks see each neighbourhood turned, and the patches' borders fall
//! elsewhere), and averages the passes' answers, rotated back. Of a cloud whose first points only are asked
//! about (a scanner frame in its context), only those points get patches of their own; the rest fills the
//! patches' bands.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use rayon::prelude::*;

use super::{
    LEARNED_SHARP_THRESHOLD, Orient, Outputs, Pipeline, Prediction, Progress, RefinePasses, Rotations, Timings,
    apply_orient, cancellable, ms,
};
use crate::cancel::{Cancel, Cancelled};
use crate::engine::{Head, LearnedModel, ModelCard, Task};
use crate::error::{Error, Result};
use crate::geometry::knn::{KnnIndex, all_nearest_cancellable};
use crate::geometry::merge::{merge_normals, merge_scalar, patch_weights};
use crate::geometry::orient::SharpLabels;
use crate::geometry::refine::{NEIGHBOURS, refine_normals};
use crate::geometry::rotation::{Rotation, ensemble};
use crate::geometry::tiling::{Tiling, TilingParams, tile_around};
use crate::geometry::{Point, UnitFrame, dot, gather, morton_order, normalize_or};

/// What a request asks of a learned model once decoded: the cloud, of which the first `answered` points are asked
/// about (the rest is context), the outputs, their orientation and the rotations of the ensemble.
pub(super) struct LearnedJob {
    pub points: Arc<Vec<Point>>,
    pub answered: usize,
    pub outputs: Outputs,
    pub orient: Orient,
    pub rotations: Rotations,
    pub refine: RefinePasses,
}

/// The networks to run, each with the wanted tasks it answers.
type Heads = Vec<(Head, Vec<Task>)>;

/// The cloud a pass tiles: as the client sent it (the pass brings it into its unit frame) or already there.
enum PassInput {
    Sent(Arc<Vec<Point>>),
    Unit(Arc<Vec<Point>>),
}

/// One pass's answer, in the cloud's unit frame (normals rotated back), and what it cost.
struct Pass {
    normals: Option<Vec<Point>>,
    probability: Option<Vec<f32>>,
    /// Which points got a normal vote: all of a whole cloud, the asked points and their patches' bands of a cloud
    /// in its context (the rest holds a placeholder normal).
    voted: Option<Vec<bool>>,
    /// The cloud in its unit frame, and the frame where this pass made it.
    unit_points: Arc<Vec<Point>>,
    frame: Option<UnitFrame>,
    patches: usize,
    tiling: Duration,
    queue: Duration,
    inference: Duration,
    merge: Duration,
}

/// Patches done over all passes, and the total as far as it is known: the passes still to come are counted
/// at the size of the one running.
struct PassProgress {
    progress: Option<Progress>,
    done: AtomicUsize,
    passes: usize,
}

impl PassProgress {
    fn tick(&self, n: usize, pass: usize, pass_total: usize, done_before: usize) {
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        if let Some(p) = &self.progress {
            p(done, done_before + pass_total * (self.passes - pass));
        }
    }
}

impl Pipeline {
    pub(super) async fn run_learned(
        &self,
        model: &LearnedModel,
        job: LearnedJob,
        progress: Option<Progress>,
        cancel: &Cancel,
    ) -> Result<Prediction> {
        let LearnedJob { points, answered, outputs, orient: how, rotations, refine } = job;
        // The networks to run, each with the wanted tasks it answers: a task goes to the first network that
        // answers it, and a network with both heads runs once for both.
        let mut heads: Heads = Vec::new();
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
        let heads = Arc::new(heads);

        let rotations = ensemble(rotations.get());
        let progress = PassProgress { progress, done: AtomicUsize::new(0), passes: rotations.len() };
        let (mut t_tiling, mut t_queue, mut t_inference, mut t_merge) =
            (Duration::ZERO, Duration::ZERO, Duration::ZERO, Duration::ZERO);
        let mut patches = 0;
        // The first pass brings the cloud into its unit frame, where everything from there on works (normals do
        // not change under it); the later ones reuse it.
        let mut cloud = PassInput::Sent(points);
        let mut frame = None;
        let mut sum: Option<Pass> = None;
        for (i, rotation) in rotations.iter().enumerate() {
            let pass = self.learned_pass(&heads, cloud, *rotation, answered, (i, &progress), cancel);
            let pass = pass.await?;
            cloud = PassInput::Unit(pass.unit_points.clone());
            frame = frame.or(pass.frame);
            patches += pass.patches;
            t_tiling += pass.tiling;
            t_queue += pass.queue;
            t_inference += pass.inference;
            t_merge += pass.merge;
            // Folded as the passes come, so that at most two passes' answers are held.
            sum = Some(match sum {
                None => pass,
                Some(sum) => fold(sum, pass),
            });
        }
        self.observe_stage("tiling", t_tiling);
        let sum = sum.expect("one rotation at least");
        let how = match (how, frame) {
            (Orient::Viewpoint(v), Some(frame)) => Orient::Viewpoint(frame.apply(v)),
            (other, _) => other,
        };
        let finish = Finish { passes: rotations.len(), refine_passes: refine.get(), answered, how };
        let done = cancellable("merge", cancel, &self.metrics, move |stop| finish.run(sum, stop)).await?;
        let Finished { normals, probability, orient_confidence, .. } = done;
        t_merge += done.mean;
        self.observe_stage("merge", t_merge);
        self.observe_stage("refine", done.refine);
        self.observe_stage("orient", done.orient);
        // The response's `merge` is everything between the networks' answers and orientation.
        t_merge += done.refine;
        let t_orient = done.orient;
        let sharp = probability.as_ref().map(|p| p.iter().map(|&p| p >= LEARNED_SHARP_THRESHOLD).collect());
        Ok(Prediction {
            model: String::new(),
            points: Vec::new(),
            patches,
            normals,
            sharp,
            sharp_probability: probability,
            orient_confidence,
            file: Default::default(),
            timings: Timings {
                tiling: ms(t_tiling),
                queue: ms(t_queue),
                inference: ms(t_inference),
                merge: ms(t_merge),
                orient: ms(t_orient),
                ..Timings::default()
            },
        })
    }

    /// Tile the cloud turned by `rotation`, run every network on its patches and merge their votes; the normals
    /// come back turned back. `at`: this pass's index and the request's progress.
    async fn learned_pass(
        &self,
        heads: &Arc<Heads>,
        cloud: PassInput,
        rotation: Rotation,
        answered: usize,
        at: (usize, &PassProgress),
        cancel: &Cancel,
    ) -> Result<Pass> {
        let (pass, progress) = at;
        // The passes run one after another: every patch counted so far is an earlier pass's.
        let done_before = progress.done.load(Ordering::Relaxed);
        // One tiling per distinct patch size (the networks of a one-head-per-file model may differ).
        // Each with the fewest points its networks take: a smaller cloud is one patch of its own size down to it.
        let sizes: BTreeMap<usize, usize> = heads.iter().fold(BTreeMap::new(), |mut sizes, (h, _)| {
            let smallest = sizes.entry(h.card.patch_points).or_insert(1);
            *smallest = (*smallest).max(h.card.k);
            sizes
        });
        let t = Instant::now();
        let cell_fraction = self.config.cell_fraction;
        let (unit_points, frame, points, tilings) = cancellable("tiling", cancel, &self.metrics, move |stop| {
            let (unit, frame) = match cloud {
                PassInput::Sent(points) => {
                    let frame = UnitFrame::of(&points);
                    (Arc::new(frame.apply_all(&points)), Some(frame))
                }
                PassInput::Unit(points) => (points, None),
            };
            stop.check()?;
            let turned = if rotation == Rotation::IDENTITY {
                unit.clone()
            } else {
                Arc::new(unit.iter().map(|&p| rotation.apply(p)).collect())
            };
            stop.check()?;
            let index = KnnIndex::new(&turned);
            let tilings = sizes
                .into_iter()
                .map(|(p, smallest)| {
                    let params = TilingParams::with_cell_fraction(p, cell_fraction).with_smallest_patch(smallest);
                    Ok((p, Arc::new(tile_around(&turned, &index, params, answered, stop)?)))
                })
                .collect::<std::result::Result<BTreeMap<usize, Arc<Tiling>>, _>>()?;
            Ok((unit, frame, turned, tilings))
        })
        .await?;
        let t_tiling = t.elapsed();

        let total: usize = heads.iter().map(|(h, _)| tilings[&h.card.patch_points].patches.len()).sum();
        let tick = |n: usize| progress.tick(n, pass, total, done_before);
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
                let votes = TaskVotes::of(run.clone(), &head.card, task, tiling.patch_points);
                match task {
                    Task::Normals => normals_votes = Some((votes, tiling.clone())),
                    Task::Sharp => sharp_votes = Some((votes, tiling.clone())),
                }
            }
        }
        let patches = tilings.values().map(|t| t.patches.len()).max().unwrap_or(0);

        let pts = points.clone();
        let (normals, probability, voted, t_merge) = cancellable("merge", cancel, &self.metrics, move |stop| {
            let t = Instant::now();
            let m = pts.len();
            // The sharp and the normal votes are merged side by side: each merge is parallel over the points, but
            // reads memory more than it computes.
            let (probability, normals) = rayon::join(
                || {
                    sharp_votes.map(|(votes, tiling)| {
                        let weights = patch_weights(&pts, &tiling);
                        let probs: Vec<Vec<f32>> = (0..tiling.patches.len())
                            .into_par_iter()
                            .map(|p| votes.of_patch(p).iter().map(|&l| sigmoid(l)).collect())
                            .collect();
                        merge_scalar(m, &tiling, &weights, &probs)
                    })
                },
                || {
                    normals_votes.as_ref().map(|(votes, tiling)| {
                        let weights = patch_weights(&pts, tiling);
                        let normals: Vec<Vec<Point>> = (0..tiling.patches.len())
                            .into_par_iter()
                            .map(|p| votes.of_patch(p).chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
                            .collect();
                        let mut merged = merge_normals(m, tiling, &weights, &normals);
                        if rotation != Rotation::IDENTITY {
                            merged.par_iter_mut().for_each(|n| *n = rotation.unapply(*n));
                        }
                        merged
                    })
                },
            );
            stop.check()?;
            let voted = normals_votes.as_ref().map(|(_, tiling)| {
                let mut voted = vec![false; m];
                for patch in &tiling.patches {
                    patch.indices[..patch.real_len].iter().for_each(|&i| voted[i as usize] = true);
                }
                voted
            });
            Ok((normals, probability, voted, t.elapsed()))
        })
        .await?;
        Ok(Pass {
            normals,
            probability,
            voted,
            unit_points,
            frame,
            patches,
            tiling: t_tiling,
            queue,
            inference,
            merge: t_merge,
        })
    }
}

/// What follows the last pass: the passes' sums made means, the normals refined and oriented.
struct Finish {
    /// Rotations of the ensemble, one pass each.
    passes: usize,
    /// Passes of the normal filter.
    refine_passes: usize,
    answered: usize,
    how: Orient,
}

struct Finished {
    normals: Option<Vec<Point>>,
    probability: Option<Vec<f32>>,
    orient_confidence: Option<Vec<f32>>,
    mean: Duration,
    refine: Duration,
    orient: Duration,
}

impl Finish {
    fn run(self, sum: Pass, stop: &Cancel) -> std::result::Result<Finished, Cancelled> {
        let Pass { mut normals, mut probability, voted, unit_points: pts, .. } = sum;
        let t = Instant::now();
        if self.passes > 1 {
            if let Some(n) = normals.as_mut() {
                n.iter_mut().for_each(|v| *v = normalize_or(*v, [0.0, 0.0, 1.0]));
            }
            if let Some(p) = probability.as_mut() {
                p.iter_mut().for_each(|v| *v /= self.passes as f32);
            }
        }
        let mean = t.elapsed();
        stop.check()?;
        let t = Instant::now();
        if let (Some(n), Some(voted), true) = (normals.as_mut(), voted.as_deref(), self.refine_passes > 0) {
            refine_voted(&pts, n, voted, self.refine_passes, stop)?;
        }
        let refine = t.elapsed();
        let t = Instant::now();
        // Only the points asked about: the context beyond the patches' bands has no votes to orient.
        let answered = self.answered;
        let mut orient_confidence = None;
        if let Some(n) = normals.as_mut() {
            let probability = probability.as_deref().map(|p| SharpLabels::same(&p[..answered]));
            orient_confidence = apply_orient(&pts[..answered], &mut n[..answered], probability, self.how, None, stop)?;
        }
        Ok(Finished { normals, probability, orient_confidence, mean, refine, orient: t.elapsed() })
    }
}

/// Two passes' answers summed: probabilities added, each normal of `b` flipped to agree with `a`'s (normals are
/// unoriented) and added. The sums are normalised once every pass is in.
fn fold(mut a: Pass, b: Pass) -> Pass {
    if let (Some(sum), Some(add)) = (a.normals.as_mut(), b.normals) {
        for (s, n) in sum.iter_mut().zip(add) {
            let sign = if dot(*s, n) < 0.0 { -1.0 } else { 1.0 };
            *s = std::array::from_fn(|k| s[k] + sign * n[k]);
        }
    }
    if let (Some(sum), Some(add)) = (a.probability.as_mut(), b.probability) {
        sum.iter_mut().zip(add).for_each(|(s, p)| *s += p);
    }
    if let (Some(any), Some(add)) = (a.voted.as_mut(), b.voted) {
        any.iter_mut().zip(add).for_each(|(v, b)| *v |= b);
    }
    a
}

/// The normal filter over the points that got votes, each among its nearest voted points, so that an asked point
/// at the edge of its request's context is filtered as it would be in the whole cloud. It runs on a copy in Morton
/// order, so that the neighbour searches and the fits read memory close to what they just read.
fn refine_voted(
    points: &[Point],
    normals: &mut [Point],
    voted: &[bool],
    passes: usize,
    stop: &Cancel,
) -> std::result::Result<(), Cancelled> {
    let order: Vec<u32> = morton_order(points).into_iter().filter(|&i| voted[i as usize]).collect();
    let sorted = gather(&order, points);
    let mut sorted_normals = gather(&order, normals);
    let rows = all_nearest_cancellable(&sorted, &KnnIndex::new(&sorted), NEIGHBOURS, stop)?;
    refine_normals(&sorted, &mut sorted_normals, &rows, passes, stop)?;
    for (&i, n) in order.iter().zip(sorted_normals) {
        normals[i as usize] = n;
    }
    Ok(())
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
    /// `n`: the points of each patch of the run's tiling.
    fn of(run: Arc<HeadRun>, card: &ModelCard, task: Task, n: usize) -> Self {
        let at = card.offset_per_point(task).unwrap_or(0) * n;
        Self { run, range: at..at + task.width() * n }
    }

    /// The task's values for patch `p`: `n * width` floats.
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
