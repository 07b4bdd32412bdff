//! The pages' files, built into the binary so that the viewer works offline: the viewer, the
//! live page, the login form, and three.js 0.187.0 (MIT, vendored from npm: `three.core.js`,
//! `three.module.js`, `OrbitControls.js`; see `assets/three/README.md`).

use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};

/// A served file.
pub struct Asset {
    pub name: &'static str,
    pub content_type: &'static str,
    pub bytes: &'static [u8],
}

macro_rules! asset {
    ($name:literal, $type:expr) => {
        Asset { name: $name, content_type: $type, bytes: include_bytes!(concat!("assets/", $name)) }
    };
}

const JS: &str = "text/javascript; charset=utf-8";
const HTML: &str = "text/html; charset=utf-8";
const TEXT: &str = "text/plain; charset=utf-8";

pub const ASSETS: &[Asset] = &[
    asset!("viewer.html", HTML),
    asset!("viewer.js", JS),
    asset!("live.html", HTML),
    asset!("live.js", JS),
    asset!("login.html", HTML),
    asset!("pages.css", "text/css; charset=utf-8"),
    asset!("three/three.core.js", JS),
    asset!("three/three.module.js", JS),
    asset!("three/OrbitControls.js", JS),
    asset!("three/LICENSE", TEXT),
    asset!("three/README.md", TEXT),
];

pub fn find(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

/// A text asset (the pages).
pub fn text(name: &str) -> &'static str {
    std::str::from_utf8(find(name).unwrap_or_else(|| panic!("no asset {name}")).bytes).expect("assets are UTF-8")
}

/// The asset as an answer; 404 for a name not built in.
pub fn response(name: &str) -> Response {
    match find(name) {
        Some(asset) => ([(header::CONTENT_TYPE, asset.content_type)], asset.bytes).into_response(),
        None => (StatusCode::NOT_FOUND, format!("no file {name} here\n")).into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every page loads only files built in (the viewer works offline): each `src`/`href`/
    /// `import` path a page or script names relative to it is an asset.
    #[test]
    fn pages_load_only_built_in_files() {
        for asset in ASSETS.iter().filter(|a| a.name.ends_with(".html") || a.name.ends_with(".js")) {
            let text = text(asset.name);
            for quote in ['"', '\''] {
                for piece in text.split(quote).skip(1).step_by(2) {
                    if let Some(rest) = piece.strip_prefix("./assets/") {
                        assert!(find(rest).is_some(), "{} names {piece}, not built in", asset.name);
                    }
                    assert!(
                        !piece.starts_with("http://") && !piece.starts_with("https://")
                            || asset.name.starts_with("three/"),
                        "{} loads {piece}",
                        asset.name
                    );
                }
            }
        }
    }
}
