//! `GET /viewer` from the real binary: the page and its files are served from the binary under a strict CSP
//! and stay open when `--api-key` is set, while what they call still needs the key. (The page itself runs in
//! headless Chromium in tests/python/test_viewer.py.)

mod common;

use common::*;

const KEY: &str = "viewer-test-key";

#[test]
fn the_page_and_its_files_are_open_under_a_self_only_csp() {
    let server = Server::start(&["--api-key", KEY]);
    let page = server.get("/viewer");
    assert_eq!(page.status, 200);
    assert_eq!(page.header("content-type"), Some("text/html; charset=utf-8"));
    let csp = page.header("content-security-policy").expect("a CSP");
    assert!(csp.starts_with("default-src 'none';") && csp.contains("script-src 'self';"), "{csp}");
    assert!(csp.contains("connect-src 'self';") && csp.contains("frame-ancestors 'none'"), "{csp}");
    assert_eq!(page.header("x-content-type-options"), Some("nosniff"));

    // Every file the page and its modules name is there, with its type and the same CSP.
    let mut names: Vec<String> = Vec::new();
    for (from, quoted) in [(page.text(), "\"viewer/"), (server.get("/viewer/main.js").text(), "\"./")] {
        for part in from.split(quoted).skip(1) {
            names.push(part[..part.find('"').unwrap()].to_string());
        }
    }
    assert!(names.len() >= 8, "{names:?}");
    for name in names {
        let r = server.get(&format!("/viewer/{name}"));
        assert_eq!(r.status, 200, "{name}");
        let mime = r.header("content-type").unwrap();
        let expected = match name.rsplit('.').next().unwrap() {
            "js" => "text/javascript",
            "css" => "text/css",
            "svg" => "image/svg+xml",
            other => panic!("{name}: unexpected file type {other}"),
        };
        assert!(mime.starts_with(expected), "{name}: {mime}");
        assert_eq!(r.header("content-security-policy"), Some(csp), "{name}");
    }

    // The demo is the test suite's fandisk, byte for byte (a copy, so the docker build context needs no tests/).
    let demo = server.get("/viewer/demo/fandisk.ply");
    assert_eq!(demo.status, 200);
    assert_eq!(demo.body, std::fs::read(repo().join("tests/data/fandisk-4k.ply")).unwrap());

    // Paths that merely look like the viewer's are closed like any other.
    for closed in ["/viewer/missing.js", "/viewer/", "/viewerx"] {
        assert_eq!(server.get(closed).status, 401, "{closed}");
    }
    let auth = format!("Bearer {KEY}");
    assert_eq!(server.request("GET", "/viewer/missing.js", &[("Authorization", &auth)], b"").status, 404);
    server
        .post("/v1/predict?model=pca", "application/octet-stream", &raw_f32(&plane(5, [0.0, 0.0, 1.0])))
        .assert_error(401, "unauthorized", "Bearer");
}
