//! Command line and environment configuration. Every limit is explicit: a flag and a `GEOATTN_*` variable.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};

use crate::api::auth::ApiKey;
use crate::api::connections::ConnectionLimits;
use crate::engine::EngineConfig;
use crate::engine::graph_rewrite::{DensePrecision, Rewrite};
use crate::geometry::pca::PcaParams;
use crate::geometry::tiling::DEFAULT_CELL_FRACTION;
use crate::pipeline::{DEFAULT_MODEL, PipelineConfig, RefinePasses, Rotations};

#[derive(Debug, Parser)]
#[command(
    name = "geoattn",
    version,
    about = "Unit normals and sharp-feature labels for every point of a 3D point cloud"
)]
pub struct Cli {
    /// Log as JSON lines instead of human-readable text (filter with RUST_LOG).
    #[arg(long, global = true, env = "GEOATTN_LOG_JSON")]
    pub log_json: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve the HTTP and gRPC APIs.
    Serve(ServeArgs),
    /// Predict normals and sharp features for one file (.ply, .xyz, .npy) and write the result.
    Predict(PredictArgs),
    /// Predict every file of a list (or one worker's share of it) into a directory.
    Batch(BatchArgs),
    /// Measure tiling, queue, inference and merge cost per model on one cloud.
    Bench(BenchArgs),
    /// Write the patches the learned models' pipeline cuts one cloud into (.npy uint32 [patches, patch points]).
    Tile(TileArgs),
}

/// The largest cloud `geoattn serve` accepts unless told otherwise; `geoattn predict` takes any size.
pub const SERVE_MAX_POINTS: usize = 2_000_000;

#[derive(Debug, Clone, Args)]
pub struct EngineArgs {
    /// Directory with the *.onnx models and their geoattn.* metadata (default: the first of ./models, models/
    /// beside the binary, ../share/geoattn/models beside the binary, /usr/local/share/geoattn/models and
    /// /usr/share/geoattn/models that exists).
    #[arg(long, env = "GEOATTN_MODELS_DIR")]
    pub models_dir: Option<PathBuf>,
    /// Intra-op threads per ONNX Runtime session (0: one thread per session, and a session per core).
    #[arg(long, env = "GEOATTN_THREADS", default_value_t = 0)]
    pub threads: usize,
    /// Sessions per model: batches of one model that run at once (0: the cores divided by --threads). Separate
    /// batches on separate cores keep every core busy where one batch's small operators would leave them idle.
    #[arg(long, env = "GEOATTN_SESSIONS", default_value_t = 0)]
    pub sessions: usize,
    /// Intra-op threads of each model's solo session, which runs a batch that has the model to itself (nothing
    /// else running or waiting, no other request in progress), so that one patch alone does not leave all cores
    /// but one idle (0: --threads x --sessions; 1: no solo session, such a batch runs like any other). CPU only.
    #[arg(long, env = "GEOATTN_SOLO_THREADS", default_value_t = 0)]
    pub solo_threads: usize,
    /// Largest batch of patches per model run [default: 1 on CPU, 32 on CUDA].
    #[arg(long, env = "GEOATTN_MAX_BATCH")]
    pub max_batch: Option<usize>,
    /// Longest wait for a batch to fill, in milliseconds [default: 0 on CPU, 5 on CUDA].
    #[arg(long, env = "GEOATTN_MAX_QUEUE_DELAY_MS")]
    pub max_queue_delay_ms: Option<f64>,
    /// Patches that may wait per model queue; requests arriving at a full queue get 429.
    #[arg(long, env = "GEOATTN_QUEUE_CAPACITY", default_value_t = 1024)]
    pub queue_capacity: usize,
    /// On CPU, run the networks' neighbour selections and reductions on the server's own kernels (the graph
    /// rewritten at load, each rewrite kept only where the rewritten graph answers a probe patch as the file
    /// does); `false` serves the files exactly as written, slower.
    #[arg(long, env = "GEOATTN_GRAPH_REWRITE", default_value_t = true, action = clap::ArgAction::Set)]
    pub graph_rewrite: bool,
    /// On CPU, the precision of the networks' dense layers past their last neighbour selection (the embedding, the
    /// shared layer, the heads): `auto` multiplies in bfloat16 and sums in float32 where the CPU has AVX-512 BF16
    /// (docs/model-contract.md gives the accuracy it was measured at), float32 elsewhere; `float32` everywhere.
    /// The neighbour selections are float32 either way. Only with --graph-rewrite.
    #[arg(long, env = "GEOATTN_DENSE_PRECISION", value_enum, default_value_t = DensePrecision::Auto)]
    pub dense_precision: DensePrecision,
    /// Largest cloud accepted, in points (default: 2,000,000 for `serve`, no limit for `predict`).
    #[arg(long, env = "GEOATTN_MAX_POINTS")]
    pub max_points: Option<usize>,
    /// The points all the requests in progress may hold together, from decoding to their answer (0: four times
    /// --max-points; never below it). It bounds the server's memory however many clients send at once; a
    /// request that finds it spent is answered 429 / RESOURCE_EXHAUSTED (retry later).
    #[arg(long, env = "GEOATTN_MAX_POINTS_IN_FLIGHT", default_value_t = 0)]
    pub max_points_in_flight: usize,
    /// Neighbours of the classical pca model.
    #[arg(long, env = "GEOATTN_PCA_K", default_value_t = 16)]
    pub pca_k: usize,
    /// Surface variation at which the pca model calls a point sharp (default: the value that maximises balanced
    /// accuracy on the 12 training ABC models, models/eval/results.md).
    #[arg(long, env = "GEOATTN_PCA_SHARP_THRESHOLD", default_value_t = PcaParams::default().sharp_threshold)]
    pub pca_sharp_threshold: f32,
    /// Multiple of a cloud's noise floor (its lower-quartile surface variation) added to the pca sharp threshold,
    /// so that a noisy cloud is not called sharp everywhere; 0 keeps the threshold fixed (models/eval/pca_threshold.md).
    #[arg(long, env = "GEOATTN_PCA_NOISE_FACTOR", default_value_t = PcaParams::default().noise_factor)]
    pub pca_noise_factor: f32,
    /// Share of a patch that is its own cell, the rest its context band (0.3 to 0.95): each point is predicted
    /// about 1 / this many times. Higher is faster; the cells' border points then see less context.
    #[arg(long, env = "GEOATTN_CELL_FRACTION", default_value_t = DEFAULT_CELL_FRACTION, value_parser = cell_fraction)]
    pub cell_fraction: f32,
    /// Passes a learned model makes over the cloud for a request that does not say (1 to 16), each turned by another
    /// rotation and tiled anew: their answers, rotated back, are averaged. More is more accurate and costs as many
    /// times the inference (models/README.md, "Rotation ensemble").
    #[arg(long, env = "GEOATTN_ROTATIONS", default_value = "1", value_parser = rotations)]
    pub rotations: Rotations,
    /// Passes of the feature-preserving normal filter over a learned model's answer (0 to 8; 0 serves the networks'
    /// normals as they are): each point's normal becomes the principal axis of its own and its 32 nearest points'
    /// normals, weighted by how closely each agrees with it (models/README.md, "Normal refinement"). A request's
    /// `refine` overrides it.
    #[arg(long, env = "GEOATTN_REFINE_PASSES", default_value = "2", value_parser = refine_passes)]
    pub refine_passes: RefinePasses,
}

fn refine_passes(s: &str) -> Result<RefinePasses, String> {
    RefinePasses::parse(s).map_err(|e| e.to_string())
}

fn rotations(s: &str) -> Result<Rotations, String> {
    Rotations::parse(s).map_err(|e| e.to_string())
}

fn cell_fraction(s: &str) -> Result<f32, String> {
    let f: f32 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if (0.3..=0.95).contains(&f) { Ok(f) } else { Err(format!("{f} is outside 0.3 to 0.95")) }
}

impl EngineArgs {
    pub fn engine_config(&self) -> EngineConfig {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = self.threads.max(1);
        let sessions = if self.sessions == 0 { (cores / threads).max(1) } else { self.sessions };
        let solo_threads = if self.solo_threads == 0 { threads * sessions } else { self.solo_threads };
        EngineConfig {
            models_dir: self.models_dir(),
            threads,
            sessions,
            solo_threads,
            max_batch: self.max_batch,
            max_queue_delay: self.max_queue_delay_ms.map(|ms| Duration::from_secs_f64(ms.max(0.0) / 1e3)),
            queue_capacity: self.queue_capacity,
            rewrites: if self.graph_rewrite { Rewrite::chosen(self.dense_precision) } else { Vec::new() },
        }
    }

    /// `--models-dir`, or the first place a packaged or built binary's models are found; `./models` where
    /// there is none (its absence is reported when the models load).
    pub fn models_dir(&self) -> PathBuf {
        if let Some(dir) = &self.models_dir {
            return dir.clone();
        }
        let beside_binary = std::env::current_exe().ok().and_then(|exe| exe.parent().map(PathBuf::from));
        let mut candidates = vec![PathBuf::from("models")];
        if let Some(bin) = beside_binary {
            candidates.push(bin.join("models"));
            candidates.push(bin.join("../share/geoattn/models"));
        }
        candidates.push(PathBuf::from("/usr/local/share/geoattn/models"));
        candidates.push(PathBuf::from("/usr/share/geoattn/models"));
        // A binary built from a checkout finds that checkout's models wherever it is run from.
        candidates.push(PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/models")));
        candidates.into_iter().find(|dir| has_models(dir)).unwrap_or_else(|| PathBuf::from("models"))
    }

    /// The server's largest cloud.
    pub fn serve_max_points(&self) -> usize {
        self.max_points.unwrap_or(SERVE_MAX_POINTS)
    }

    pub fn pipeline_config(&self) -> PipelineConfig {
        let max_points = self.serve_max_points();
        PipelineConfig {
            max_points,
            max_points_in_flight: match self.max_points_in_flight {
                0 => max_points.saturating_mul(4),
                n => n,
            },
            pca: PcaParams {
                k: self.pca_k.max(3),
                sharp_threshold: self.pca_sharp_threshold,
                noise_factor: self.pca_noise_factor.max(0.0),
            },
            cell_fraction: self.cell_fraction,
            rotations: self.rotations,
            refine: self.refine_passes,
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// HTTP listen address (port 0 picks a free port; the bound address is printed on stdout).
    #[arg(long, env = "GEOATTN_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// gRPC listen address: geoattn.v1 API, KServe v2 inference service, health and reflection (port 0 picks a
    /// free port; the bound address is printed on stdout).
    #[arg(long, env = "GEOATTN_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// Largest gRPC message received or sent, in bytes (a 1M-point cloud is 12 MB).
    #[arg(long, env = "GEOATTN_GRPC_MAX_MESSAGE_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub grpc_max_message_bytes: usize,
    /// Frames of one gRPC stream predicted at once; further frames are not read until one is answered.
    #[arg(long, env = "GEOATTN_GRPC_STREAM_CONCURRENCY", default_value_t = 4)]
    pub grpc_stream_concurrency: usize,
    /// Largest request body, in bytes.
    #[arg(long, env = "GEOATTN_MAX_BODY_BYTES", default_value_t = 128 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Requests taking longer are cancelled (their queued patches withdrawn) and answered 504.
    #[arg(long, env = "GEOATTN_REQUEST_TIMEOUT_S", default_value_t = 120.0)]
    pub request_timeout_s: f64,
    /// HTTP: a request head (request line and headers) must arrive whole within this many seconds of its first
    /// byte, or the connection is closed. gRPC: a new connection must send the HTTP/2 preface within it.
    #[arg(long, env = "GEOATTN_HEADER_READ_TIMEOUT_S", default_value_t = 10.0)]
    pub header_read_timeout_s: f64,
    /// HTTP: a request body must arrive whole within this many seconds, or the request is answered 408. gRPC: a
    /// unary call may take this long beyond --request-timeout-s to arrive.
    #[arg(long, env = "GEOATTN_BODY_READ_TIMEOUT_S", default_value_t = 60.0)]
    pub body_read_timeout_s: f64,
    /// HTTP: a connection with no request in progress that sends and receives nothing for this many seconds is
    /// closed (new connections, keep-alive connections between requests, readers that stopped reading). Keep it
    /// above the idle timeout of a load balancer in front (often 60 s), so that the balancer closes first and
    /// never sends a request on a connection we are closing.
    #[arg(long, env = "GEOATTN_IDLE_TIMEOUT_S", default_value_t = 75.0)]
    pub idle_timeout_s: f64,
    /// Connections each listener (HTTP, gRPC) holds open at once. Past it, HTTP answers the health probes
    /// (/health, /ready, /v2/health/*) on 16 more connections and 503 with Retry-After to anything else, and
    /// closes connections beyond those; gRPC closes new connections at once (clients see UNAVAILABLE and retry).
    #[arg(long, env = "GEOATTN_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,
    /// gRPC: seconds between HTTP/2 keepalive pings on a connection.
    #[arg(long, env = "GEOATTN_GRPC_KEEPALIVE_INTERVAL_S", default_value_t = 30.0)]
    pub grpc_keepalive_interval_s: f64,
    /// gRPC: a connection whose peer does not acknowledge a keepalive ping within this many seconds is closed.
    #[arg(long, env = "GEOATTN_GRPC_KEEPALIVE_TIMEOUT_S", default_value_t = 10.0)]
    pub grpc_keepalive_timeout_s: f64,
    /// gRPC PredictStream scanner mode: the most points all the scans of one stream may hold (0: the
    /// --max-points limit). It bounds a stream's memory (its points and their spatial index, both linear in
    /// the points) and the cost of its final messages; a frame that would pass it is answered
    /// RESOURCE_EXHAUSTED.
    #[arg(long, env = "GEOATTN_GRPC_MAX_STREAM_POINTS", default_value_t = 0)]
    pub grpc_max_stream_points: usize,
    /// gRPC PredictStream scanner mode: the most points the scans of all streams may hold together (0: four
    /// times --max-points). It bounds the memory of every stream together, however many connections and streams
    /// there are; a frame that finds it spent is answered RESOURCE_EXHAUSTED (retry later), and a stream's points
    /// are given back when it ends.
    #[arg(long, env = "GEOATTN_GRPC_STREAM_POINTS_BUDGET", default_value_t = 0)]
    pub grpc_stream_points_budget: usize,
    /// gRPC: calls one connection may have open at once (HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS); the client
    /// waits for one to end before it opens another.
    #[arg(long, env = "GEOATTN_GRPC_MAX_CONCURRENT_STREAMS", default_value_t = 64,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub grpc_max_concurrent_streams: u32,
    /// API key: when set, every route and RPC but liveness, readiness, /metrics, /docs, /openapi.json and gRPC
    /// health needs `Authorization: Bearer <key>` (HTTP 401 / UNAUTHENTICATED otherwise).
    #[arg(long, env = "GEOATTN_API_KEY", hide_env_values = true, conflicts_with = "api_key_file")]
    pub api_key: Option<Secret>,
    /// File holding the API key (e.g. a mounted Kubernetes Secret); surrounding whitespace is ignored.
    #[arg(long, env = "GEOATTN_API_KEY_FILE")]
    pub api_key_file: Option<PathBuf>,
    /// Browser origin allowed to call the HTTP API across origins (CORS), e.g. https://viewer.example.com.
    /// Unset: no CORS headers, browsers refuse cross-origin calls.
    #[arg(long, env = "GEOATTN_CORS_ORIGIN")]
    pub cors_origin: Option<String>,
    #[command(flatten)]
    pub engine: EngineArgs,
}

/// A command-line value never shown by `Debug`.
#[derive(Clone)]
pub struct Secret(pub String);

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Secret(s.to_string()))
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(..)")
    }
}

/// Seconds from the command line as a duration: at least a millisecond, at most a year (`Duration` panics on
/// NaN, infinite and negative values).
pub fn seconds(s: f64) -> Duration {
    Duration::from_secs_f64(if s.is_nan() { 0.001 } else { s.clamp(0.001, 365.0 * 86_400.0) })
}

/// What a point of a request in progress costs at most, in bytes: `ga` (the costliest model) on 400k points peaks
/// 411 bytes a point over the server's resident memory before it (its tiles, patches, votes, filter and orientation;
/// `pca` with orientation about 210).
pub const BYTES_PER_POINT_IN_FLIGHT: u64 = 512;
/// What a point of a scanner stream's scans costs while the stream lasts: its coordinates as sent, their copy in
/// the scan's unit frame and the scan's spatial index.
pub const BYTES_PER_SCAN_POINT: u64 = 64;
/// Memory the models take once every session has run, beyond what the process holds before it loads them (a
/// server that has run both learned models holds about 200 MiB between requests on 2 cores, about 290 MiB once
/// warmed under load).
pub const MODELS_RESERVE: u64 = 320 << 20;
/// The budgets never go below this many points, however little memory there is: a server that small is told so in
/// its log.
pub const MIN_BUDGET_POINTS: usize = 65_536;

/// The memory a server may use (its cgroup's limit or the machine's) and what it holds already.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryFit {
    pub limit: u64,
    pub resident: u64,
}

impl MemoryFit {
    /// This process, now.
    pub fn of_this_process() -> Option<Self> {
        Some(Self { limit: crate::memory::limit()?, resident: crate::memory::resident()? })
    }

    /// Bytes left for requests and streams once the models are loaded.
    pub fn usable(&self) -> u64 {
        self.limit.saturating_sub(self.resident).saturating_sub(MODELS_RESERVE)
    }
}

/// The points a server lets its clients hold, sized so that everything it lets in fits its memory: past them a
/// request is answered 429 / RESOURCE_EXHAUSTED (or 413 for one cloud too large), never an OOM kill.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryBudgets {
    /// The largest cloud one request may send.
    pub max_points: usize,
    /// The points all requests in progress may hold together.
    pub points_in_flight: usize,
    /// The points the scans of all scanner streams may hold together.
    pub stream_points: usize,
}

impl ServeArgs {
    /// The budgets the flags ask for, within `memory`: three quarters of what is usable for requests in progress
    /// ([`BYTES_PER_POINT_IN_FLIGHT`] a point), a quarter for the scans of streams ([`BYTES_PER_SCAN_POINT`]).
    /// A budget given explicitly is kept as given; the largest cloud shrinks to the in-flight budget it derives.
    pub fn memory_budgets(&self, memory: Option<MemoryFit>) -> MemoryBudgets {
        let max_points = self.engine.serve_max_points();
        let asked = self.engine.pipeline_config().max_points_in_flight;
        let fits = |share: u64, per_point: u64| {
            memory.map_or(usize::MAX, |m| {
                usize::try_from(m.usable() / 4 * share / per_point).unwrap_or(usize::MAX).max(MIN_BUDGET_POINTS)
            })
        };
        let points_in_flight = match self.engine.max_points_in_flight {
            0 => asked.min(fits(3, BYTES_PER_POINT_IN_FLIGHT)),
            _ => asked,
        };
        let stream_points = match self.grpc_stream_points_budget {
            0 => max_points.saturating_mul(4).min(fits(1, BYTES_PER_SCAN_POINT)),
            n => n,
        };
        let max_points = match self.engine.max_points_in_flight {
            0 => max_points.min(points_in_flight),
            _ => max_points,
        };
        MemoryBudgets { max_points, points_in_flight, stream_points }
    }

    pub fn connection_limits(&self) -> ConnectionLimits {
        ConnectionLimits {
            header_read: seconds(self.header_read_timeout_s),
            body_read: seconds(self.body_read_timeout_s),
            idle: seconds(self.idle_timeout_s),
            max_connections: self.max_connections,
        }
    }

    /// The API key from --api-key or --api-key-file (none when neither is given).
    pub fn api_key(&self) -> Result<ApiKey, String> {
        match (&self.api_key, &self.api_key_file) {
            (Some(key), _) => ApiKey::new(&key.0).map_err(|e| format!("--api-key: {e}")),
            (None, Some(path)) => {
                let text =
                    std::fs::read_to_string(path).map_err(|e| format!("--api-key-file {}: {e}", path.display()))?;
                ApiKey::new(&text).map_err(|e| format!("--api-key-file {}: {e}", path.display()))
            }
            (None, None) => Ok(ApiKey::none()),
        }
    }
}

fn has_models(dir: &std::path::Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries.flatten().any(|e| e.path().extension().is_some_and(|x| x.eq_ignore_ascii_case("onnx")))
    })
}

#[derive(Debug, Clone, Args)]
pub struct PredictArgs {
    /// Input cloud: .e57, .las, .laz, .pcd, .ply (ASCII or binary), .xyz (x y z per line) or .npy
    /// (float32/float64 [M, 3]).
    pub input: PathBuf,
    /// Output file: .e57, .las, .laz or .pcd (the input's file with the predictions added when it is of the same
    /// kind; docs/formats.md), .ply (binary, x y z nx ny nz sharp sharp_probability, and orient_confidence with
    /// --orient), .xyz (x y z nx ny nz sharp_prob) or .npy (float32 [M, 7]).
    #[arg(short, long)]
    pub output: PathBuf,
    #[command(flatten)]
    pub run: RunArgs,
}

/// What `predict` and `batch` do to each file.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Model: ga, dgcnn or pca.
    #[arg(long, default_value = DEFAULT_MODEL)]
    pub model: String,
    /// none, consistent, sensor (each point towards its scan's sensor: E57 poses, PCD VIEWPOINT) or
    /// viewpoint:x,y,z.
    #[arg(long, default_value = "none")]
    pub orient: String,
    /// Comma-separated outputs: normals, sharp.
    #[arg(long, default_value = "normals,sharp")]
    pub outputs: String,
    /// Memory the run may use, as 600M, 4Gi or bytes (default: the smaller of 4 GiB and half the memory this
    /// process may have). A binary .ply, .npy or uncompressed .las cloud that does not fit is read in spatial chunks,
    /// each with a halo, and its answers streamed to the output (.ply, .npy or .xyz); docs/out-of-core.md.
    #[arg(long, env = "GEOATTN_MEMORY_LIMIT", value_parser = crate::chunked::size::parse_size)]
    pub memory_limit: Option<u64>,
    /// Where a run out of core keeps its chunks and answers, about 60 bytes a point (default: the system's
    /// temporary directory).
    #[arg(long, env = "GEOATTN_SCRATCH_DIR")]
    pub scratch_dir: Option<PathBuf>,
    #[command(flatten)]
    pub engine: EngineArgs,
}

impl RunArgs {
    /// `--memory-limit`, or the smaller of 4 GiB and half of what this process may use.
    pub fn memory_limit(&self) -> u64 {
        self.memory_limit.unwrap_or_else(|| crate::memory::limit().map_or(4 << 30, |m| (m / 2).min(4 << 30)))
    }
}

/// Files a run of `geoattn batch` takes at most from its list.
pub const MAX_BATCH_FILES: usize = 1 << 20;

#[derive(Debug, Clone, Args)]
pub struct BatchArgs {
    /// A text file naming one input cloud per line (blank lines and lines starting with `#` skipped); relative
    /// names are read from the list's directory.
    pub list: PathBuf,
    /// Where each answer goes: the input's file name with --extension in place of its own.
    #[arg(long)]
    pub output_dir: PathBuf,
    /// This worker's share of the list: the files at positions p with p % --count == --index (a Kubernetes
    /// Indexed Job sets JOB_COMPLETION_INDEX).
    #[arg(long, env = "JOB_COMPLETION_INDEX", default_value_t = 0)]
    pub index: usize,
    /// Workers the list is shared among (an Indexed Job's completions).
    #[arg(long, env = "GEOATTN_BATCH_COUNT", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub count: u32,
    /// Output format of every answer: ply, npy, xyz, or the input's own (`same`: a scanner file comes back with
    /// the predictions added).
    #[arg(long, default_value = "ply")]
    pub extension: String,
    #[command(flatten)]
    pub run: RunArgs,
}

#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Cloud to measure on (.ply, .xyz, .npy); without it, a synthetic cube surface of --points points.
    #[arg(long)]
    pub input: Option<PathBuf>,
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    /// Comma-separated models to measure.
    #[arg(long, default_value = "pca,dgcnn,ga")]
    pub models: String,
    /// Runs per model (the first is a warm-up and not counted).
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Also time tiling and merging alone at these patch sizes (comma-separated), without any model.
    #[arg(long, default_value = "1024")]
    pub tiling_patch_points: String,
    /// Orientation to time with each model: none, consistent or viewpoint:x,y,z (the orient_ms column).
    #[arg(long, default_value = "none")]
    pub orient: String,
    #[command(flatten)]
    pub engine: EngineArgs,
}

/// Largest patch `geoattn tile` cuts, in points (the shipped networks' files declare 2048).
pub const MAX_TILE_PATCH_POINTS: usize = 1 << 16;

#[derive(Debug, Clone, Args)]
pub struct TileArgs {
    /// Input cloud: .ply, .xyz or .npy, as `predict` reads it.
    pub input: PathBuf,
    /// Output .npy: uint32 [patches, patch points], each row a patch's cloud indices, its centre first and the
    /// rest by distance to it; a cloud smaller than a patch is one row padded by repeating points.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Points per patch (a model's geoattn.patch_points).
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..=MAX_TILE_PATCH_POINTS as i64))]
    pub patch_points: u32,
    /// Share of a patch that is its own cell, as the server's --cell-fraction.
    #[arg(long, env = "GEOATTN_CELL_FRACTION", default_value_t = DEFAULT_CELL_FRACTION, value_parser = cell_fraction)]
    pub cell_fraction: f32,
    /// Largest cloud accepted, in points.
    #[arg(long, env = "GEOATTN_MAX_POINTS", default_value_t = 2_000_000)]
    pub max_points: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn serve(flags: &[&str]) -> ServeArgs {
        let cli = Cli::parse_from(["geoattn", "serve"].iter().chain(flags));
        match cli.command {
            Command::Serve(args) => args,
            _ => unreachable!(),
        }
    }

    const MIB: u64 = 1 << 20;

    #[test]
    fn without_a_known_limit_the_budgets_are_the_flags() {
        let b = serve(&[]).memory_budgets(None);
        assert_eq!(b, MemoryBudgets { max_points: 2_000_000, points_in_flight: 8_000_000, stream_points: 8_000_000 });
    }

    #[test]
    fn a_memory_limit_sizes_the_default_budgets() {
        // 1 GiB, 32 MiB resident: 1024 - 32 - 320 = 672 MiB usable, 504 MiB for requests, 168 MiB for streams.
        let memory = MemoryFit { limit: 1024 * MIB, resident: 32 * MIB };
        let b = serve(&[]).memory_budgets(Some(memory));
        let in_flight = (504 * MIB / BYTES_PER_POINT_IN_FLIGHT) as usize;
        assert_eq!(b.points_in_flight, in_flight);
        assert_eq!(b.stream_points, (168 * MIB / BYTES_PER_SCAN_POINT) as usize);
        assert_eq!(b.max_points, in_flight, "no one cloud larger than all requests may hold");
        // A machine with room keeps the flags' defaults.
        let big = MemoryFit { limit: 64 << 30, resident: 32 * MIB };
        assert_eq!(serve(&[]).memory_budgets(Some(big)), serve(&[]).memory_budgets(None));
    }

    #[test]
    fn budgets_given_are_kept_and_a_tiny_limit_leaves_the_floor() {
        let tiny = MemoryFit { limit: 256 * MIB, resident: 64 * MIB };
        let b = serve(&[]).memory_budgets(Some(tiny));
        assert_eq!(
            (b.points_in_flight, b.stream_points, b.max_points),
            (MIN_BUDGET_POINTS, MIN_BUDGET_POINTS, MIN_BUDGET_POINTS)
        );
        let given = serve(&["--max-points-in-flight", "5000000", "--grpc-stream-points-budget", "7"]);
        let b = given.memory_budgets(Some(tiny));
        assert_eq!((b.points_in_flight, b.stream_points, b.max_points), (5_000_000, 7, 2_000_000));
    }
}
