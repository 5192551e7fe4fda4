//! `geoattn predict` on a cloud larger than its memory limit: the file is read in spatial chunks, each with a halo
//! of the points its own points' neighbourhoods reach, and the answers are streamed to the output file.
//!
//! 1. **Survey**: one pass over the file for its box and its extremes, a second for the box that holds all but its
//!    far strays, a third for a histogram of its points over that box, from which the chunks are planned
//!    ([`plan`]): boxes of cells that hold, halo included, what one chunk may.
//! 2. **Distribute**: a fourth pass writes each point to the chunk that owns it and to the chunks whose halo it is
//!    in ([`scratch`]).
//! 3. **Predict**: each chunk through the model (as one request whose own points are the chunk's and whose
//!    context is its halo); the answers are kept by point index.
//! 4. **Orient** (`consistent`): every chunk splats its own points into one grid of the whole cloud, which is then
//!    filled from outside; every chunk is oriented against that grid; the chunks' components are joined over their
//!    halos ([`join`]).
//! 5. **Write**: one pass in the file's order, positions from the input and answers from the scratch files.
//!
//! Reads binary PLY, C-order NPY, LAS, LAZ and E57 (`formats::stream`). Peak memory is one chunk's work, a
//! histogram and a grid of fixed size, and the scratch files' buffers: at most [`PCA_BYTES_PER_POINT`] or
//! [`LEARNED_BYTES_PER_POINT`] bytes a point of the largest chunk and [`FIXED_BYTES`] (see [`chunk_points`]).

mod join;
mod neighbours;
mod output;
pub mod plan;
mod scratch;
pub mod size;

use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::formats::records::RecordFile;
use crate::formats::stream::PointFile;
use crate::formats::{Annotated, FileContext, Format};
use crate::geometry::Point;
use crate::geometry::orient::{self, ComponentViews, OutsideOfChunks, OutsideOfChunksBuilder, SharpLabels};
use crate::pipeline::{Orient, Outputs, PCA_MODEL, Pipeline};
use output::Output;
pub use output::check as check_output;
use plan::{Histogram, Plan};
use scratch::{ByIndex, ChunkPoints, ScratchDir, Spills};

/// What a point of a chunk may cost while `pca` predicts and orients it (the orientation's graph, relations and
/// patches are the larger part). A bound with room: bench/out_of_core.py's 4M-point cloud at `--memory-limit 600M`
/// peaks at 269 MiB in all, in chunks of up to 1.01M points.
pub const PCA_BYTES_PER_POINT: u64 = 330;
/// The same for a learned model: its tiles, patches, votes and filter, then the orientation (`ga` on the same
/// part at `--memory-limit 1G`: 422 MiB in all, sessions included, in chunks of up to 415k points read).
pub const LEARNED_BYTES_PER_POINT: u64 = 700;
/// What the run holds beside its chunk: the histogram and its summed tables, the cells' readers, the whole
/// cloud's grid, the scratch files' buffers and the join's votes.
pub const FIXED_BYTES: u64 = 96 << 20;
/// Sampling distances of halo around a chunk: pca's neighbourhood and orientation's graph (`pca`); a patch of a
/// learned model reaches about 26 on a flat sheet at 2048 points, and its normal filter a few more.
const PCA_HALO_SPACINGS: f32 = 8.0;
const LEARNED_HALO_SPACINGS: f32 = 32.0;
/// The smallest chunk worth running: a memory limit that leaves less is refused.
pub const MIN_CHUNK_POINTS: u64 = 1 << 16;

/// Bytes of one point's answer in the scratch file: its normal, sharp probability and the clean labels.
const ANSWER_BYTES: usize = 20;
/// Bytes of one point's orientation: its component (and sign, in the top bit) and its confidence.
const SIGN_BYTES: usize = 8;
const FLIPPED: u32 = 1 << 31;

/// The `k`-th little-endian 4-byte word of a scratch record, as a u32 or an f32.
fn u32_at(record: &[u8], k: usize) -> u32 {
    u32::from_le_bytes(record[4 * k..4 * k + 4].try_into().expect("4 bytes"))
}

fn f32_at(record: &[u8], k: usize) -> f32 {
    f32::from_bits(u32_at(record, k))
}

/// What a run out of core is asked.
#[derive(Debug, Clone)]
pub struct Job {
    pub model: String,
    pub outputs: Outputs,
    pub orient: Orient,
    /// Points one chunk may hold, its halo included.
    pub chunk_points: u64,
    /// Where the scratch files go.
    pub scratch: PathBuf,
}

/// What a run did, for its report line.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub points: usize,
    pub chunks: usize,
    /// Points read by chunks, own and halo: over `points` by the halos' share.
    pub points_read: u64,
    pub largest_chunk: usize,
    pub patches: usize,
    /// Seconds per pass, in the order they ran.
    pub passes: Vec<(&'static str, f64)>,
}

/// The points a chunk may hold within `limit` bytes when the process already holds `resident`.
pub fn chunk_points(limit: u64, resident: u64, model: &str) -> Result<u64, String> {
    let per_point = if model == PCA_MODEL { PCA_BYTES_PER_POINT } else { LEARNED_BYTES_PER_POINT };
    let reserve = if model == PCA_MODEL { 0 } else { crate::config::MODELS_RESERVE };
    let left = limit.saturating_sub(resident + reserve + FIXED_BYTES);
    let points = left / per_point;
    if points < MIN_CHUNK_POINTS {
        return Err(format!(
            "a memory limit of {} MiB leaves {} MiB for the chunks of model {model} ({} bytes a point), under the \
             {MIN_CHUNK_POINTS} points of the smallest chunk; raise --memory-limit",
            limit >> 20,
            left >> 20,
            per_point
        ));
    }
    Ok(points)
}

/// Whether a cloud of `points` read from a file of `file_bytes` runs whole within `limit` bytes: the file and its
/// answer both in memory, and the model's work on every point at once.
pub fn fits_in_memory(limit: u64, resident: u64, model: &str, points: usize, file_bytes: u64) -> bool {
    let per_point = if model == PCA_MODEL { PCA_BYTES_PER_POINT } else { LEARNED_BYTES_PER_POINT };
    let reserve = if model == PCA_MODEL { 0 } else { crate::config::MODELS_RESERVE };
    let answer_bytes = 40 * points as u64;
    resident + reserve + file_bytes + answer_bytes + per_point * points as u64 <= limit
}

/// Predicts every point of `input` chunk by chunk and writes the answers to `output` as `format`. `stage` is told
/// what the run is doing as it goes.
pub async fn predict_file(
    pipeline: &Pipeline,
    input: &mut PointFile,
    output: &Path,
    format: Format,
    job: &Job,
    stage: &(dyn Fn(String) + Sync),
) -> Result<Report, String> {
    input.count().map_err(|e| e.to_string())?;
    let input = &*input;
    if input.len() > scratch::MAX_POINTS {
        // A header's count (a LAZ's cannot be checked against its compressed body before it is read).
        return Err(format!(
            "{}: its {} header declares {} points; out of core reads at most {}",
            input.path().display(),
            if input.format() == Format::Laz { "LAS" } else { input.format().name() },
            input.len(),
            scratch::MAX_POINTS
        ));
    }
    if input.is_empty() {
        return Err(crate::Error::EmptyCloud.to_string());
    }
    output::check(output, format, input.format())?;
    if job.orient == Orient::Sensor && !input.has_sensors() {
        return Err(crate::Error::NoSensors.to_string());
    }
    let mut report = Report { points: input.len(), ..Report::default() };
    let dir = ScratchDir::new(&job.scratch)?;
    let mut timed = Timed::start();

    stage(format!("surveying {} points", input.len()));
    // A file slow to read again (LAZ, E57) is read once: the later passes read a copy of its points.
    let copy = input.is_slow_to_read().then(|| dir.file("points"));
    if copy.is_some() {
        dir.check_room(12 * input.len() as u64)?;
    }
    let survey = Survey::of(input, copy.as_deref())?;
    let copied = match &copy {
        Some(path) => Some(PointFile::Records(RecordFile::raw_points(path, input.len()).map_err(|e| e.to_string())?)),
        None => None,
    };
    // The points, from the copy where there is one; what the file says of them (its origin, its scans) from the file.
    let points = copied.as_ref().unwrap_or(input);
    let mut spread = plan::Spread::new(survey.lo, survey.hi);
    points.for_each_block(|_, block| {
        spread.add(block);
        Ok(())
    })?;
    let (dense_lo, dense_hi) = spread.dense_box();
    let mut histogram = Histogram::new(dense_lo, dense_hi, plan::MAX_CELLS);
    points.for_each_block(|_, block| {
        histogram.add(block);
        Ok(())
    })?;
    let halo = if job.model == PCA_MODEL { PCA_HALO_SPACINGS } else { LEARNED_HALO_SPACINGS };
    let plan = Plan::new(histogram, job.chunk_points, halo);
    report.chunks = plan.chunks.len();
    timed.lap("survey");

    // Spills (16 bytes a point read), answers (20), and to orient: neighbour lists (40 a point read), signs (8) and
    // halo votes (8 a halo point).
    let read: u64 = plan.chunks.iter().map(|c| c.reach_points).sum();
    let n = input.len() as u64;
    let oriented = job.orient == Orient::Consistent;
    let orienting = 4 * orient::NEIGHBOURS as u64 * read + 8 * n + 8 * read.saturating_sub(n);
    dir.check_room(16 * read + ANSWER_BYTES as u64 * n + if oriented { orienting } else { 0 })?;
    stage(format!("distributing {} points over {} chunks", input.len(), plan.chunks.len()));
    let spills = distribute(points, &plan, &dir)?;
    timed.lap("distribute");

    let answers = ByIndex::create(dir.file("answers"), ANSWER_BYTES, input.len())?;
    let mut reach = Vec::new();
    for (c, path) in spills.iter().enumerate() {
        stage(format!("chunk {}/{}: predicting", c + 1, spills.len()));
        let chunk = ChunkPoints::read(path)?;
        report.points_read += chunk.points.len() as u64;
        report.largest_chunk = report.largest_chunk.max(chunk.points.len());
        if job.orient == Orient::Consistent {
            let samples = (8192 * chunk.own).div_ceil(input.len()).max(64);
            reach.extend(orient::reach_samples(&chunk.points, chunk.own, samples));
        }
        let own = chunk.own;
        let indices = chunk.indices[..own].to_vec();
        let answer = pipeline.predict_chunk(&job.model, chunk.points, own).await.map_err(|e| e.to_string())?;
        report.patches += answer.patches;
        let mut records = Vec::with_capacity(own * ANSWER_BYTES);
        for i in 0..own {
            for v in answer.normals[i].into_iter().chain([answer.probability[i], answer.clean_probability[i]]) {
                records.extend_from_slice(&v.to_le_bytes());
            }
        }
        answers.write(&indices, &records)?;
    }
    timed.lap("predict");

    let signs = if job.orient == Orient::Consistent {
        let spacing =
            orient::spacing_of(&reach).ok_or("every point coincides with its neighbours: nothing to orient")?;
        let builder = OutsideOfChunksBuilder::new(survey.lo, survey.hi, spacing, survey.extremes)
            .ok_or("the cloud's box has no finite grid: nothing to orient")?;
        for (c, path) in spills.iter().enumerate() {
            stage(format!("chunk {}/{}: the view from outside", c + 1, spills.len()));
            let chunk = ChunkPoints::read(path)?;
            let read = ChunkAnswers::read(&answers, &chunk)?;
            let never = crate::cancel::Cancel::never();
            let found =
                builder.splat_chunk(&chunk.points, &read.normals, chunk.own, &never).map_err(|_| "cancelled")?;
            if let Some(rows) = found {
                neighbours::write(&neighbours::path(&dir, c), &rows)?;
            }
        }
        let outside = builder.finish();
        timed.lap("outside");
        let signs = orient_chunks(&spills, input.len(), &answers, &outside, &dir, stage)?;
        timed.lap("orient");
        Some(signs)
    } else {
        None
    };

    stage(format!("writing {}", output.display()));
    if let Err(e) = write_output(input, points, &answers, signs.as_ref(), output, format, job) {
        // No half-written answer left for a reader to take for a whole one (a device or a pipe is left alone).
        if std::fs::metadata(output).is_ok_and(|m| m.is_file()) {
            let _ = std::fs::remove_file(output);
        }
        return Err(e);
    }
    timed.lap("write");
    report.passes = timed.laps;
    Ok(report)
}

/// The seconds each pass took, in the order they ran.
struct Timed {
    last: Instant,
    laps: Vec<(&'static str, f64)>,
}

impl Timed {
    fn start() -> Self {
        Self { last: Instant::now(), laps: Vec::new() }
    }

    fn lap(&mut self, name: &'static str) {
        let now = Instant::now();
        self.laps.push((name, (now - self.last).as_secs_f64()));
        let mib = |b: Option<u64>| b.map_or(0, |b| b >> 20);
        let (resident_mib, peak_mib) = (mib(crate::memory::resident()), mib(crate::memory::peak_resident()));
        tracing::debug!(pass = name, resident_mib, peak_mib, "pass done");
        self.last = now;
    }
}

/// The cloud's box and its extremes along the hull test's directions.
struct Survey {
    lo: Point,
    hi: Point,
    extremes: [f32; 26],
}

impl Survey {
    /// The survey of `input`'s points, copied to `copy` as little-endian float32 triples where it is given.
    fn of(input: &PointFile, copy: Option<&Path>) -> Result<Self, String> {
        let directions = orient::hull_directions();
        let mut s = Survey { lo: [f32::INFINITY; 3], hi: [f32::NEG_INFINITY; 3], extremes: [f32::NEG_INFINITY; 26] };
        let io = |path: &Path, e: std::io::Error| format!("{}: {e}", path.display());
        let mut out = match copy {
            Some(path) => Some(BufWriter::with_capacity(1 << 20, File::create(path).map_err(|e| io(path, e))?)),
            None => None,
        };
        input.for_each_block(|_, block| {
            if let (Some(out), Some(path)) = (out.as_mut(), copy) {
                let bytes: Vec<u8> = block.iter().flatten().flat_map(|c| c.to_le_bytes()).collect();
                out.write_all(&bytes).map_err(|e| io(path, e))?;
            }
            for p in block {
                s.lo = std::array::from_fn(|a| s.lo[a].min(p[a]));
                s.hi = std::array::from_fn(|a| s.hi[a].max(p[a]));
                for (e, d) in s.extremes.iter_mut().zip(&directions) {
                    *e = e.max(crate::geometry::dot(*p, *d));
                }
            }
            Ok(())
        })?;
        if let (Some(mut out), Some(path)) = (out, copy) {
            out.flush().map_err(|e| io(path, e))?;
        }
        Ok(s)
    }
}

/// Every point written to the chunk that owns it and to those whose halo holds it.
fn distribute(input: &PointFile, plan: &Plan, dir: &ScratchDir) -> Result<Vec<PathBuf>, String> {
    let mut spills = Spills::create(dir, plan.chunks.len())?;
    input.for_each_block(|start, block| {
        for (i, &p) in block.iter().enumerate() {
            let (owner, others) = plan.readers(p);
            spills.push(owner, start + i, p, false)?;
            for &c in others {
                if plan.in_halo(c, p) {
                    spills.push(c, start + i, p, true)?;
                }
            }
        }
        Ok(())
    })?;
    spills.finish()
}

/// A chunk's answers, read back in the chunk's order (own points, then halo).
struct ChunkAnswers {
    normals: Vec<Point>,
    probability: Vec<f32>,
    clean: Vec<f32>,
}

impl ChunkAnswers {
    fn read(answers: &ByIndex, chunk: &ChunkPoints) -> Result<Self, String> {
        let (own, halo) = chunk.indices.split_at(chunk.own);
        let bytes = [answers.read(own)?, answers.read(halo)?].concat();
        let mut read = Self { normals: Vec::new(), probability: Vec::new(), clean: Vec::new() };
        for r in bytes.chunks_exact(ANSWER_BYTES) {
            read.normals.push([f32_at(r, 0), f32_at(r, 1), f32_at(r, 2)]);
            read.probability.push(f32_at(r, 3));
            read.clean.push(f32_at(r, 4));
        }
        Ok(read)
    }
}

/// Every chunk oriented against the whole cloud's view from outside, then the chunks' components joined over
/// their halos: each point's sign (relative to its answer's normal), with its unit's flip applied, and confidence.
fn orient_chunks(
    spills: &[PathBuf],
    points: usize,
    answers: &ByIndex,
    outside: &OutsideOfChunks,
    dir: &ScratchDir,
    stage: &(dyn Fn(String) + Sync),
) -> Result<Signed, String> {
    let signs = ByIndex::create(dir.file("signs"), SIGN_BYTES, points)?;
    let mut views: Vec<ComponentViews> = Vec::new();
    let mut sizes: Vec<u64> = Vec::new();
    // Each chunk's halo points with the unit and sign it gave them, on disk until the join reads them.
    let halo_file = |c: usize| dir.file(&format!("chunk-{c}.halo"));
    for (c, path) in spills.iter().enumerate() {
        stage(format!("chunk {}/{}: orienting", c + 1, spills.len()));
        let chunk = ChunkPoints::read(path)?;
        let read = ChunkAnswers::read(answers, &chunk)?;
        let mut normals = read.normals.clone();
        let labels = SharpLabels { clean: &read.clean, noisy: &read.probability };
        let never = crate::cancel::Cancel::never();
        let known = neighbours::read(&neighbours::path(dir, c), chunk.points.len())?;
        let oriented =
            orient::orient_chunk(&chunk.points, &mut normals, Some(labels), chunk.own, outside, known, &never)
                .map_err(|_| "cancelled".to_string())?;
        let first_unit = views.len() as u32;
        views.extend(&oriented.views);
        sizes.resize(views.len(), 0);
        let tagged: Vec<u32> = (0..chunk.points.len())
            .map(|i| {
                let unit = first_unit + oriented.component[i];
                let flipped = crate::geometry::dot(normals[i], read.normals[i]) < 0.0;
                unit | if flipped { FLIPPED } else { 0 }
            })
            .collect();
        let mut records = Vec::with_capacity(chunk.own * SIGN_BYTES);
        for i in 0..chunk.own {
            sizes[(tagged[i] & !FLIPPED) as usize] += 1;
            records.extend_from_slice(&tagged[i].to_le_bytes());
            records.extend_from_slice(&oriented.confidence[i].to_le_bytes());
        }
        signs.write(&chunk.indices[..chunk.own], &records)?;
        let halo: Vec<u8> = chunk.indices[chunk.own..]
            .iter()
            .zip(&tagged[chunk.own..])
            .flat_map(|(i, t)| i.to_le_bytes().into_iter().chain(t.to_le_bytes()))
            .collect();
        std::fs::write(halo_file(c), halo).map_err(|e| format!("{}: {e}", halo_file(c).display()))?;
        if views.len() >= FLIPPED as usize {
            return Err("too many components to join".into());
        }
    }
    stage("joining the chunks' signs".into());
    let mut votes = join::Votes::default();
    for c in 0..spills.len() {
        let bytes = std::fs::read(halo_file(c)).map_err(|e| format!("{}: {e}", halo_file(c).display()))?;
        let (indices, tagged): (Vec<u32>, Vec<u32>) =
            bytes.chunks_exact(8).map(|r| (u32_at(r, 0), u32_at(r, 1))).unzip();
        let owners = signs.read(&indices)?;
        for (k, &mine) in tagged.iter().enumerate() {
            let theirs = u32_at(&owners[k * SIGN_BYTES..], 0);
            votes.add(mine & !FLIPPED, theirs & !FLIPPED, (mine & FLIPPED) == (theirs & FLIPPED));
        }
    }
    let flips = join::flips(&views, &sizes, &votes);
    tracing::debug!(
        units = views.len(),
        pairs = votes.pairs(),
        flipped = flips.iter().filter(|&&f| f).count(),
        "chunks joined"
    );
    Ok(Signed { signs, flips })
}

/// Each point's orientation, and which of the units to flip.
struct Signed {
    signs: ByIndex,
    flips: Vec<bool>,
}

/// A block of the output as the writers see it: what the job asked for.
fn shaped<'a>(
    job: &Job,
    file: &'a FileContext,
    points: &'a [Point],
    normals: &'a [Point],
    sharp: &'a [bool],
    probability: &'a [f32],
    confidence: &'a [f32],
) -> Annotated<'a> {
    Annotated {
        points,
        normals: job.outputs.normals.then_some(normals),
        sharp: job.outputs.sharp.then_some(sharp),
        sharp_probability: job.outputs.sharp.then_some(probability),
        orient_confidence: (job.outputs.normals && job.orient != Orient::None).then_some(confidence),
        file,
    }
}

/// One pass in the file's order: positions, the answers and their orientation, written as `format`.
fn write_output(
    input: &PointFile,
    points_of: &PointFile,
    answers: &ByIndex,
    signed: Option<&Signed>,
    output: &Path,
    format: Format,
    job: &Job,
) -> Result<(), String> {
    // Positions go out in the file's own frame (a far cloud was read less its origin), with the scan each point
    // came from where the file has several (no points yet: the header's scans are those of no point).
    let header_file = FileContext {
        origin: input.origin(),
        sensors: input.sensors_of(0, 0).filter(|_| input.scans() > 1).map(Arc::new),
        source: None,
    };
    let mut out = Output::create(output, format, input, &shaped(job, &header_file, &[], &[], &[], &[], &[]))?;
    points_of.for_each_block(|start, points| {
        let end = start + points.len();
        let (mut normals, mut probability) = (Vec::with_capacity(points.len()), Vec::with_capacity(points.len()));
        for r in answers.read_range(start, end)?.chunks_exact(ANSWER_BYTES) {
            normals.push([f32_at(r, 0), f32_at(r, 1), f32_at(r, 2)]);
            probability.push(f32_at(r, 3));
        }
        let file = FileContext { sensors: input.sensors_of(start, end).map(Arc::new), ..header_file.clone() };
        let mut confidence = Vec::new();
        match (job.orient, signed) {
            (Orient::Consistent, Some(Signed { signs, flips })) => {
                for (r, n) in signs.read_range(start, end)?.chunks_exact(SIGN_BYTES).zip(&mut normals) {
                    let tagged = u32_at(r, 0);
                    if ((tagged & FLIPPED) != 0) != flips[(tagged & !FLIPPED) as usize] {
                        *n = n.map(|c| -c);
                    }
                    confidence.push(f32_at(r, 1));
                }
            }
            (Orient::Viewpoint(v), _) => confidence = orient::orient_towards_viewpoint(points, &mut normals, v),
            (Orient::Sensor, _) => {
                let sensors = file.sensors.as_deref().ok_or_else(|| crate::Error::NoSensors.to_string())?;
                confidence = orient::orient_towards_sensors(points, &mut normals, sensors);
            }
            _ => {}
        }
        let sharp: Vec<bool> = probability.iter().map(|&p| p >= 0.5).collect();
        out.write(&shaped(job, &file, points, &normals, &sharp, &probability, &confidence))
            .map_err(|e| format!("{}: {e}", output.display()))
    })?;
    out.finish().map_err(|e| format!("{}: {e}", output.display()))
}
