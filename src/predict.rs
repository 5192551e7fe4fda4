//! `geoattn predict` (one file) and `geoattn batch` (a list of files, or one worker's share of it): each file read
//! whole, or chunk by chunk where it does not fit the memory limit (`geoattn::chunked`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::{input_format, read_input, start_engine};
use geoattn::chunked;
use geoattn::config::{BatchArgs, MAX_BATCH_FILES, PredictArgs, RunArgs};
use geoattn::formats::{self, Format, stream::PointFile};
use geoattn::metrics::Metrics;
use geoattn::pipeline::{
    Input, Orient, Outputs, PCA_MODEL, Pipeline, PipelineConfig, PredictRequest, Progress, RequestOptions,
};

/// `geoattn predict INPUT -o OUTPUT`.
pub(crate) async fn one(args: PredictArgs) -> Result<(), String> {
    let run = Run::start(&args.run).await?;
    run.file(&args.input, &args.output).await
}

/// `geoattn batch LIST --output-dir DIR`: this worker's files, one after another through one pipeline. An answer
/// is written under a temporary name and renamed once complete, so a worker that is stopped and run again (a Job's
/// retry) skips what it finished and redoes what it did not.
pub(crate) async fn batch(args: BatchArgs) -> Result<(), String> {
    let count = args.count as usize;
    if args.index >= count {
        return Err(format!("--index {} is not below --count {count}", args.index));
    }
    let files = list_files(&args.list)?;
    let mine: Vec<&PathBuf> =
        files.iter().enumerate().filter(|(p, _)| p % count == args.index).map(|(_, f)| f).collect();
    std::fs::create_dir_all(&args.output_dir).map_err(|e| format!("{}: {e}", args.output_dir.display()))?;
    let run = Run::start(&args.run).await?;
    let (mut done, mut skipped) = (0, 0);
    for input in &mine {
        let output = output_for(input, &args.output_dir, &args.extension)?;
        if output.exists() {
            skipped += 1;
            continue;
        }
        let name = output.file_name().and_then(|n| n.to_str()).ok_or("output names are UTF-8")?;
        let partial = output.with_file_name(format!(".partial-{name}"));
        run.file(input, &partial).await.map_err(|e| format!("{}: {e}", input.display()))?;
        std::fs::rename(&partial, &output).map_err(|e| format!("{}: {e}", output.display()))?;
        done += 1;
    }
    eprintln!(
        "batch {}/{count}: {} of {} files in {} ({done} written, {skipped} already there)",
        args.index,
        mine.len(),
        files.len(),
        args.list.display()
    );
    Ok(())
}

/// The input files a list names, relative ones from the list's directory.
fn list_files(list: &Path) -> Result<Vec<PathBuf>, String> {
    let text = std::fs::read_to_string(list).map_err(|e| format!("{}: {e}", list.display()))?;
    let base = list.parent().unwrap_or(Path::new("."));
    let files: Vec<PathBuf> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| base.join(l))
        .take(MAX_BATCH_FILES + 1)
        .collect();
    if files.len() > MAX_BATCH_FILES {
        return Err(format!("{}: more than {MAX_BATCH_FILES} files; split the list", list.display()));
    }
    Ok(files)
}

/// Where the answer to `input` goes: `dir`, the input's stem and `extension` (`same`: the input's own).
fn output_for(input: &Path, dir: &Path, extension: &str) -> Result<PathBuf, String> {
    let stem = input.file_stem().ok_or_else(|| format!("{}: no file name", input.display()))?;
    let ext = match extension {
        "same" => input.extension().and_then(|e| e.to_str()).unwrap_or("ply"),
        other => other.trim_start_matches('.'),
    };
    Ok(dir.join(stem).with_extension(ext))
}

/// One pipeline and what to do with every file it is given.
struct Run<'a> {
    pipeline: Pipeline,
    args: &'a RunArgs,
    outputs: Outputs,
    orient: Orient,
    /// What the process holds once started, models loaded: what every file's run is sized beside. Measured once,
    /// because a file's freed memory stays resident for the next file's to reuse: measured again after each file,
    /// a batch worker would shrink the chunks of every file after its largest.
    resident: u64,
}

impl<'a> Run<'a> {
    async fn start(args: &'a RunArgs) -> Result<Self, String> {
        let outputs = Outputs::parse(args.outputs.split(',')).map_err(|e| e.to_string())?;
        let orient = Orient::parse(&args.orient).map_err(|e| e.to_string())?;
        let metrics = Metrics::new();
        let engine = start_engine(&args.engine, &metrics, args.model != PCA_MODEL).await?;
        // A file on disk is the user's own: any size it is (the server keeps its limit for its clients).
        let config = PipelineConfig {
            max_points: args.engine.max_points.unwrap_or(usize::MAX),
            max_points_in_flight: usize::MAX,
            ..args.engine.pipeline_config()
        };
        let pipeline = Pipeline::new(Arc::new(engine), config, metrics);
        Ok(Self { pipeline, args, outputs, orient, resident: geoattn::memory::resident().unwrap_or(0) })
    }

    /// One file: whole where it fits the memory limit, chunk by chunk where it does not.
    async fn file(&self, input: &Path, output: &Path) -> Result<(), String> {
        let out_format = Format::from_extension(output)
            .filter(|f| !matches!(f, Format::Json | Format::RawF32))
            .ok_or_else(|| {
                format!(
                    "{}: unknown output extension (use .e57, .las, .laz, .pcd, .ply, .xyz or .npy)",
                    output.display()
                )
            })?;
        let format = input_format(input)?;
        if let Some(mut records) = PointFile::open(input, format).map_err(|e| e.to_string())? {
            let max_points = self.pipeline.config().max_points;
            if records.len() > max_points {
                return Err(geoattn::Error::TooManyPoints { count: records.len(), max: max_points }.to_string());
            }
            let limit = self.args.memory_limit();
            let resident = self.resident;
            let file_bytes = std::fs::metadata(input).map_or(0, |m| m.len());
            if !chunked::fits_in_memory(limit, resident, &self.args.model, records.len(), file_bytes) {
                return self.out_of_core(&mut records, input, output, out_format, limit, resident).await;
            }
        }
        self.whole(input, output, out_format).await
    }

    async fn whole(&self, input: &Path, output: &Path, out_format: Format) -> Result<(), String> {
        let (format, bytes) = read_input(input)?;
        let size = bytes.len();
        let options = RequestOptions {
            model: self.args.model.clone(),
            outputs: self.outputs,
            orient: self.orient,
            ..Default::default()
        };
        let request = PredictRequest { input: Input::Encoded { format, bytes }, options };
        let bars = MultiProgress::new();
        let stage = Stage::show(&bars, size);
        stage.say(format!("reading and predicting {} ({} MiB)", input.display(), size >> 20));
        let prediction =
            self.pipeline.predict(request, Some(progress_bar(bars.clone()))).await.map_err(|e| e.to_string())?;
        stage.say(format!("writing {} ({} points)", output.display(), prediction.points.len()));
        let encoded = formats::encode(out_format, &prediction.annotated()).map_err(|e| e.to_string())?;
        std::fs::write(output, encoded).map_err(|e| format!("{}: {e}", output.display()))?;
        stage.done();
        let t = prediction.timings;
        let stages: Vec<String> = t.stages().iter().map(|(name, ms)| format!("{name} {ms:.1} ms")).collect();
        eprintln!(
            "{}: {} points, {} patches, model {} -> {} ({})",
            input.display(),
            prediction.points.len(),
            prediction.patches,
            prediction.model,
            output.display(),
            stages.join(", ")
        );
        Ok(())
    }

    /// A cloud larger than `limit`: chunk by chunk, the answers streamed to the output.
    async fn out_of_core(
        &self,
        records: &mut PointFile,
        input: &Path,
        output: &Path,
        out_format: Format,
        limit: u64,
        resident: u64,
    ) -> Result<(), String> {
        chunked::check_output(output, out_format, records.format())?;
        let chunk_points = chunked::chunk_points(limit, resident, &self.args.model)?;
        let scratch = self.args.scratch_dir.clone().unwrap_or_else(std::env::temp_dir);
        let (outputs, orient) = (self.outputs, self.orient);
        let job = chunked::Job { model: self.args.model.clone(), outputs, orient, chunk_points, scratch };
        tracing::info!(points = records.len(), limit_mib = limit >> 20, chunk_points, "out of core");
        let bars = MultiProgress::new();
        let stage = Stage::show(&bars, LONG_FILE_BYTES);
        let say = |message: String| stage.say(message);
        let report = chunked::predict_file(&self.pipeline, records, output, out_format, &job, &say).await?;
        stage.done();
        let passes: Vec<String> = report.passes.iter().map(|(name, s)| format!("{name} {s:.1} s")).collect();
        eprintln!(
            "{}: {} points in {} chunks (largest {} points, {:.2} read per point), {} patches, model {} -> {} ({})",
            input.display(),
            report.points,
            report.chunks,
            report.largest_chunk,
            report.points_read as f64 / report.points as f64,
            report.patches,
            self.args.model,
            output.display(),
            passes.join(", ")
        );
        Ok(())
    }
}

/// The patches of a learned model done, under `bars`.
fn progress_bar(bars: MultiProgress) -> Progress {
    let bar: Arc<std::sync::OnceLock<ProgressBar>> = Arc::new(std::sync::OnceLock::new());
    Arc::new(move |done, total| {
        // Small clouds finish before a bar is worth drawing.
        if total < 16 {
            return;
        }
        let bar = bar.get_or_init(|| {
            let b = bars.add(ProgressBar::new(total as u64));
            b.set_style(
                ProgressStyle::with_template("{bar:40} {pos}/{len} patches ({per_sec}, eta {eta})")
                    .expect("valid template"),
            );
            b
        });
        bar.set_position(done as u64);
        if done >= total {
            bar.finish();
        }
    })
}

/// A file this large takes long enough to read, predict and write that the stage it is in is worth showing.
const LONG_FILE_BYTES: usize = 16 << 20;

/// What `geoattn predict` is doing to a long file, and for how long, on a terminal (nothing elsewhere).
struct Stage(Option<ProgressBar>);

impl Stage {
    /// A spinner under `bars` for a file of `bytes`, where it is long enough to be worth one.
    fn show(bars: &MultiProgress, bytes: usize) -> Self {
        Self((bytes >= LONG_FILE_BYTES).then(|| {
            let spinner = bars.add(ProgressBar::new_spinner());
            spinner.set_style(ProgressStyle::with_template("{spinner} {elapsed:>4} {msg}").expect("valid template"));
            spinner.enable_steady_tick(std::time::Duration::from_millis(200));
            spinner
        }))
    }

    fn say(&self, message: String) {
        if let Some(spinner) = &self.0 {
            spinner.set_message(message);
        }
    }

    fn done(self) {
        if let Some(spinner) = self.0 {
            spinner.finish_and_clear();
        }
    }
}
