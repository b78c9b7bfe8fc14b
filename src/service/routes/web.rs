//! `GET /`, `/viewer` and `/web/{file}`: the browser page, static files embedded in the binary
//! (`assets/web/`). three.js is the npm package's own build (MIT, `assets/web/three/LICENSE`);
//! nothing is fetched from elsewhere at run time.

use crate::service::error::ApiError;
use axum::extract::Path;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};

/// One embedded file: its path under `/web/`, its media type and its bytes.
struct WebFile {
    path: &'static str,
    media_type: &'static str,
    bytes: &'static [u8],
}

macro_rules! web_file {
    ($path:literal, $media:expr) => {
        WebFile {
            path: $path,
            media_type: $media,
            bytes: include_bytes!(concat!("../../../assets/web/", $path)),
        }
    };
}

const JS: &str = "text/javascript; charset=utf-8";

/// Every file the page loads.
static FILES: &[WebFile] = &[
    web_file!("index.html", "text/html; charset=utf-8"),
    web_file!("viewer.js", JS),
    web_file!("viewer.css", "text/css; charset=utf-8"),
    web_file!("three/build/three.module.js", JS),
    web_file!("three/build/three.core.js", JS),
    web_file!("three/addons/controls/OrbitControls.js", JS),
    web_file!("three/addons/loaders/GLTFLoader.js", JS),
    web_file!("three/addons/utils/BufferGeometryUtils.js", JS),
    web_file!("three/addons/utils/SkeletonUtils.js", JS),
    web_file!("three/LICENSE", "text/plain; charset=utf-8"),
];

/// `VISAGE_WEB_DIR`, read once: a folder to serve the page's files from instead of the embedded
/// copies (for editing the page without rebuilding). Only the names in [`FILES`] are ever read.
fn web_dir() -> Option<&'static std::path::Path> {
    static DIR: std::sync::OnceLock<Option<std::path::PathBuf>> = std::sync::OnceLock::new();
    DIR.get_or_init(|| std::env::var_os("VISAGE_WEB_DIR").map(std::path::PathBuf::from))
        .as_deref()
}

fn file_response(f: &WebFile) -> Response {
    let body = match web_dir().map(|d| std::fs::read(d.join(f.path))) {
        Some(Ok(bytes)) => axum::body::Body::from(bytes),
        _ => axum::body::Body::from(f.bytes),
    };
    let mut r = body.into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(f.media_type));
    // the page and the library change with the binary: revalidate, never serve a stale copy
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    r
}

fn index() -> Response {
    match FILES.iter().find(|f| f.path == "index.html") {
        Some(f) => file_response(f),
        None => ApiError::internal("the page is not embedded").into_response(),
    }
}

/// `GET /` and `GET /viewer`: the page.
pub(crate) async fn page() -> Response {
    index()
}

/// `GET /web/{file}`: one of the page's files (`file` may hold `/`).
pub(crate) async fn web_file(Path(file): Path<String>) -> Result<Response, ApiError> {
    FILES
        .iter()
        .find(|f| f.path == file)
        .map(file_response)
        .ok_or_else(|| ApiError::not_found(format!("the page has no file '{file}'")))
}
