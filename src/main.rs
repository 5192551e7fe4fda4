//! `geoattn serve | predict | batch | bench | tile`.

mod bench;
mod predict;
mod tile;

use std::io::Write as _;
use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;

use clap::Parser;
use tracing_subscriber::EnvFilter;

use geoattn::api::connections;
use geoattn::api::grpc::{GrpcConfig, GrpcServer};
use geoattn::api::grpc_handshake::PrefaceTimeouts;
use geoattn::api::http::{self, AppState, HttpConfig};
use geoattn::api::serving::{Readiness, Serving};
use geoattn::config::{Cli, Command, EngineArgs, MIN_BUDGET_POINTS, MemoryBudgets, MemoryFit, ServeArgs, seconds};
use geoattn::engine::{Engine, EngineError, LoadedModels, runtime};
use geoattn::formats::Format;
use geoattn::metrics::Metrics;
use geoattn::pipeline::{Pipeline, PipelineConfig};

fn main() -> ExitCode {
    cap_malloc_arenas();
    let cli = Cli::parse();
    init_logging(cli.log_json);
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let result = runtime.block_on(async {
        match cli.command {
            Command::Serve(args) => serve(args).await,
            Command::Predict(args) => predict::one(args).await,
            Command::Batch(args) => predict::batch(args).await,
            Command::Bench(args) => bench::run(args).await,
            Command::Tile(args) => tile::run(args),
        }
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("error: {message}");
            ExitCode::from(2)
        }
    }
}

fn init_logging(json: bool) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,ort=warn"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// glibc's malloc gives each thread that allocates at once an arena of its own, up to eight per core, and keeps
/// what each arena freed: with the async runtime's, rayon's and ONNX Runtime's threads all allocating, the
/// server's resident memory under load settles about a fifth above what two arenas hold (bench/soak.py under a
/// memory ceiling), for the same throughput. A `MALLOC_ARENA_MAX` in the environment still wins.
fn cap_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: called first in main, before any other thread exists; mallopt only sets a tunable.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 2);
        }
    }
}

/// Load the learned models (needs ONNX Runtime) or, when `need_onnx` is false, run with `pca` only.
pub(crate) async fn start_engine(args: &EngineArgs, metrics: &Metrics, need_onnx: bool) -> Result<Engine, String> {
    if !need_onnx {
        return Ok(Engine::classical_only());
    }
    let config = args.engine_config();
    let loaded = {
        let config = config.clone();
        tokio::task::spawn_blocking(move || LoadedModels::load(&config)).await.map_err(|e| e.to_string())?
    };
    match loaded {
        Ok(loaded) => Ok(Engine::start(loaded, &config, metrics)),
        Err(EngineError::ModelsDir(dir, e)) => {
            tracing::warn!(
                dir = %dir.display(),
                error = %e,
                "no models directory (set --models-dir or GEOATTN_MODELS_DIR); serving the classical pca model only"
            );
            Ok(Engine::classical_only())
        }
        Err(e) => Err(e.to_string()),
    }
}

async fn serve(args: ServeArgs) -> Result<(), String> {
    let api_key = args.api_key()?;
    let cors_origin = args
        .cors_origin
        .as_deref()
        .map(|o| o.parse().map_err(|_| format!("--cors-origin {o:?} is not a valid header value")))
        .transpose()?;
    let limits = args.connection_limits();
    let memory = MemoryFit::of_this_process();
    let budgets = args.memory_budgets(memory);
    log_budgets(memory, budgets);
    // Fail before listening when ONNX Runtime is missing: the message says how to install it.
    runtime::find_library().map_err(|e| e.to_string())?;
    let request_timeout = seconds(args.request_timeout_s);
    let metrics = Metrics::new();
    let readiness = Readiness::default();
    // One serving path, shared by every protocol: one readiness, one timeout, one set of counters.
    let serving = Serving::new(readiness.clone(), metrics.clone(), request_timeout);
    let state = AppState::new(
        serving.clone(),
        HttpConfig { max_body_bytes: args.max_body_bytes, api_key: api_key.clone(), cors_origin },
    );
    let listener = tokio::net::TcpListener::bind(args.http_addr)
        .await
        .map_err(|e| format!("cannot listen on {}: {e}", args.http_addr))?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    // Machine-readable line for scripts and tests that bind port 0.
    println!("geoattn listening on http://{addr}");
    let _ = std::io::stdout().flush();
    tracing::info!(%addr, "HTTP listening");
    let grpc_config = GrpcConfig {
        max_message_bytes: args.grpc_max_message_bytes,
        stream_concurrency: args.grpc_stream_concurrency,
        max_stream_points: if args.grpc_max_stream_points == 0 { usize::MAX } else { args.grpc_max_stream_points },
        stream_points_budget: budgets.stream_points,
        max_concurrent_streams: args.grpc_max_concurrent_streams,
        api_key,
        preface_timeouts: PrefaceTimeouts { idle: limits.idle, header_read: limits.header_read },
        max_connections: limits.max_connections,
        keepalive_interval: seconds(args.grpc_keepalive_interval_s),
        keepalive_timeout: seconds(args.grpc_keepalive_timeout_s),
        unary_timeout: request_timeout + limits.body_read,
        stream_idle_timeout: limits.idle,
    };
    let grpc = GrpcServer::bind(args.grpc_addr, serving, grpc_config)
        .await
        .map_err(|e| format!("cannot listen on {}: {e}", args.grpc_addr))?;
    let grpc_addr = grpc.local_addr().map_err(|e| e.to_string())?;
    // Second machine-readable line. A reader that stopped after the first must not take the server down.
    let _ =
        writeln!(std::io::stdout(), "geoattn listening on grpc://{grpc_addr}").and_then(|_| std::io::stdout().flush());
    tracing::info!(%grpc_addr, "gRPC listening");
    let grpc_health = grpc.health();
    let grpc_server = tokio::spawn(grpc.serve(shutdown_signal()));

    let counters = metrics.listener("http");
    let server = tokio::spawn(connections::serve(listener, http::router(state), limits, counters, shutdown_signal()));

    // Load while already answering /health (and 503 on /ready).
    let engine = start_engine(&args.engine, &metrics, true).await?;
    let config = PipelineConfig {
        max_points: budgets.max_points,
        max_points_in_flight: budgets.points_in_flight,
        ..args.engine.pipeline_config()
    };
    let pipeline = Pipeline::new(Arc::new(engine), config, metrics);
    tracing::info!(models = ?pipeline.model_names(), "ready");
    // Requests are served from `install`; the probes all say ready only after gRPC health does.
    readiness.install(Arc::new(pipeline));
    grpc_health.serving().await;
    readiness.announce();

    server.await.map_err(|e| format!("server task failed: {e}"))?;
    grpc_server.await.map_err(|e| format!("gRPC server task failed: {e}"))?
}

/// What the server lets its clients hold, and why: a limit that leaves less than the flags ask for is a warning.
fn log_budgets(memory: Option<MemoryFit>, budgets: MemoryBudgets) {
    let MemoryBudgets { max_points, points_in_flight, stream_points } = budgets;
    let Some(memory) = memory else {
        tracing::info!(max_points, points_in_flight, stream_points, "budgets (memory limit unknown)");
        return;
    };
    let mib = |b: u64| b >> 20;
    let (limit_mib, usable_mib) = (mib(memory.limit), mib(memory.usable()));
    if points_in_flight <= MIN_BUDGET_POINTS {
        tracing::warn!(limit_mib, usable_mib, points_in_flight, "the memory limit leaves next to nothing for requests");
    }
    tracing::info!(limit_mib, usable_mib, max_points, points_in_flight, stream_points, "budgets sized to memory");
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutting down");
}

fn input_format(path: &Path) -> Result<Format, String> {
    Format::from_extension(path).ok_or_else(|| {
        format!("{}: unknown input extension (use .e57, .las, .laz, .pcd, .ply, .xyz or .npy)", path.display())
    })
}

pub(crate) fn read_input(path: &Path) -> Result<(Format, Vec<u8>), String> {
    let format = input_format(path)?;
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((format, bytes))
}
