//! The browser viewer at `GET /viewer`: a static page and its ES modules, compiled into the binary so the
//! server needs no files beside it and the page loads nothing from elsewhere. The page calls the same
//! `/v1/predict` any client calls (raw f32 in, binary PLY out), from the same origin, so it needs no CORS.
//!
//! Every answer carries a Content-Security-Policy that allows only this origin: no inline script or
//! style, no other hosts, no framing. The files hold no client data, so [`super::auth`] leaves them open;
//! the predictions they make still need the key, which the page asks for.

use axum::Router;
use axum::extract::Path;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

const PAGE_PATH: &str = "/viewer";

/// `connect-src 'self'`: the page may call this server's API and nothing else. (The predicted PLY is
/// saved from a `blob:` link the page makes itself; a download is not something CSP governs.)
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; \
                   base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

struct Asset {
    /// Under `/viewer/`.
    name: &'static str,
    mime: &'static str,
    body: &'static [u8],
}

macro_rules! asset {
    ($name:literal, $mime:expr) => {
        Asset { name: $name, mime: $mime, body: include_bytes!(concat!("viewer/", $name)) }
    };
}

const JS: &str = "text/javascript; charset=utf-8";

const INDEX: &[u8] = include_bytes!("viewer/index.html");

const ASSETS: &[Asset] = &[
    asset!("viewer.css", "text/css; charset=utf-8"),
    asset!("icon.svg", "image/svg+xml"),
    asset!("main.js", JS),
    asset!("api.js", JS),
    asset!("cloud.js", JS),
    asset!("colors.js", JS),
    asset!("camera.js", JS),
    asset!("render.js", JS),
    // The demo of `/viewer?demo=fandisk`: a copy of the test suite's tests/data/fandisk-4k.ply (the image
    // builds from src/ alone; tests/viewer_http.rs keeps the two equal).
    asset!("demo/fandisk.ply", "application/x-ply"),
];

/// The viewer's routes, for any outer router state (the HTTP router merges them).
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new().route(PAGE_PATH, get(page)).route("/viewer/{*name}", get(file))
}

/// Whether `path` is the page or one of its files: what [`super::auth`] serves without the key. Exact
/// names, so a path that merely starts with `/viewer/` is not let through.
pub fn serves(path: &str) -> bool {
    path == PAGE_PATH || path.strip_prefix("/viewer/").is_some_and(|name| find(name).is_some())
}

fn find(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

async fn page() -> Response {
    respond("text/html; charset=utf-8", INDEX)
}

async fn file(Path(name): Path<String>) -> Response {
    match find(&name) {
        Some(asset) => respond(asset.mime, asset.body),
        None => StatusCode::NOT_FOUND.into_response(),
    }
}

fn respond(mime: &'static str, body: &'static [u8]) -> Response {
    let headers = [
        (header::CONTENT_TYPE, HeaderValue::from_static(mime)),
        (header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP)),
        (header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff")),
        (header::REFERRER_POLICY, HeaderValue::from_static("no-referrer")),
        // Revalidate every load: a new binary brings new files under the same names.
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    (headers, body).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_page_and_its_files_are_served_open() {
        assert!(serves("/viewer"));
        assert!(serves("/viewer/main.js"));
        assert!(serves("/viewer/demo/fandisk.ply"));
        for closed in ["/viewer/", "/viewer/missing.js", "/viewer/../v1/models", "/viewerx", "/v1/predict"] {
            assert!(!serves(closed), "{closed}");
        }
    }

    #[test]
    fn the_page_loads_only_embedded_files() {
        let page = std::str::from_utf8(INDEX).unwrap();
        for name in ["viewer/viewer.css", "viewer/main.js", "viewer/icon.svg"] {
            assert!(page.contains(&format!("\"{name}\"")), "{name}");
        }
        assert!(!page.contains("http:") && !page.contains("https:"), "no other hosts");
        assert!(!page.contains("<script>") && !page.contains("style="), "nothing inline, as the CSP demands");
    }
}
