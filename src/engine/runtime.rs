//! Finding and loading the ONNX Runtime shared library (ort `load-dynamic`).

use std::path::{Path, PathBuf};

/// Library file inside the PyPI wheel that `scripts/setup-ort.sh` unpacks into `.ort/`.
pub const PROJECT_LOCAL_LIB: &str = ".ort/onnxruntime/capi/libonnxruntime.so.1.31.1";
/// Where the docker image puts it.
pub const SYSTEM_LIB: &str = "/usr/local/lib/geoattn/libonnxruntime.so";

#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(
        "ONNX Runtime not found (looked at {searched}).\nInstall it with `scripts/setup-ort.sh` (pip-installs onnxruntime 1.31.1 into .ort/), or set ORT_DYLIB_PATH to a libonnxruntime.so of version 1.31 or newer."
    )]
    NotFound { searched: String },
    #[error("ONNX Runtime at {path} could not be loaded: {message}")]
    Load { path: PathBuf, message: String },
}

/// The places searched when `ORT_DYLIB_PATH` is not set, in order: `.ort/` relative to the current directory and to each
/// ancestor of the executable (so `target/debug/geoattn` finds the checkout's copy), then the docker path.
pub fn candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        out.push(cwd.join(PROJECT_LOCAL_LIB));
    }
    if let Ok(exe) = std::env::current_exe() {
        for dir in exe.ancestors().skip(1) {
            let p = dir.join(PROJECT_LOCAL_LIB);
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    out.push(PathBuf::from(SYSTEM_LIB));
    out
}

pub fn find_library() -> Result<PathBuf, RuntimeError> {
    // An explicit ORT_DYLIB_PATH is obeyed or reported, never silently replaced by another copy.
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(RuntimeError::NotFound { searched: format!("ORT_DYLIB_PATH={}", p.display()) })
        };
    }
    let candidates = candidates();
    candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| RuntimeError::NotFound {
        searched: candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
    })
}

/// Load the library and create the process-wide ONNX Runtime environment.
pub fn init(path: &Path) -> Result<ort::environment::Environment, RuntimeError> {
    let load = |message: String| RuntimeError::Load { path: path.to_path_buf(), message };
    let builder = ort::init_from(path).map_err(|e| load(e.to_string()))?;
    builder.with_name("geoattn").build().map_err(|e| load(e.to_string()))
}
