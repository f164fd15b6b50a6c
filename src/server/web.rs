//! The browser client: `/app` (capture and localize) and `/maps/{id}/view` (the map viewer),
//! plain HTML, CSS and ES modules from `web/`, embedded in the binary (no CDN, no build step).
//!
//! The pages hold no data: everything they show comes from the keyed API (`/v1/...`) with the
//! key the user types, so they get exactly the API's authentication, rate limits and CORS. The
//! viewer page is the same for every id (answering 404 here would tell a caller without a key
//! which maps exist). Every page and asset carries a Content-Security-Policy that allows
//! scripts, styles and connections from this origin only and no inline script.

use axum::extract::Path;
use axum::http::{header, HeaderName, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::error::{ApiError, ErrorKind};

/// Scripts, styles, fetches and media from this origin only; no inline script, no plugins, no
/// framing, no form posts elsewhere. `blob:` images are the captured frames the page previews.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
     img-src 'self' blob: data:; media-src 'self' blob: mediastream:; connect-src 'self'; \
     base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// The sensors the capture page asks for, from this origin only.
const PERMISSIONS_POLICY: &str = "camera=(self), geolocation=(self), accelerometer=(self), gyroscope=(self), magnetometer=(self), microphone=()";

struct Asset {
    name: &'static str,
    media: &'static str,
    body: &'static str,
}

macro_rules! asset {
    ($name:literal, $media:expr) => {
        Asset { name: $name, media: $media, body: include_str!(concat!("../../web/", $name)) }
    };
}

const JS: &str = "text/javascript; charset=utf-8";
const ASSETS: &[Asset] = &[
    asset!("app.html", "text/html; charset=utf-8"),
    asset!("viewer.html", "text/html; charset=utf-8"),
    asset!("style.css", "text/css; charset=utf-8"),
    asset!("api.js", JS),
    asset!("app.js", JS),
    asset!("conventions.js", JS),
    asset!("dom.js", JS),
    asset!("frames.js", JS),
    asset!("render.js", JS),
    asset!("viewer.js", JS),
];

/// The names under `/web/`.
pub fn asset_names() -> impl Iterator<Item = &'static str> {
    ASSETS.iter().map(|a| a.name)
}

pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/app", get(|| async { page("app.html") }))
        .route("/maps/{id}/view", get(|Path(_id): Path<String>| async { page("viewer.html") }))
        .route("/web/{file}", get(|Path(file): Path<String>| async move { page(&file) }))
}

fn page(name: &str) -> Response {
    let Some(a) = ASSETS.iter().find(|a| a.name == name) else {
        let names: Vec<&str> = asset_names().collect();
        return ApiError::new(ErrorKind::NotFound, format!("no web asset {name:?}")).with_field("file", names.join(", ")).into_response();
    };
    let mut r = ([(header::CONTENT_TYPE, a.media)], a.body).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CONTENT_SECURITY_POLICY));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(HeaderName::from_static("permissions-policy"), HeaderValue::from_static(PERMISSIONS_POLICY));
    // The files change with the binary; revalidating costs little and never serves a stale mix.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether `html` has an inline event handler attribute (` onclick=` and the like).
    fn has_inline_handler(html: &str) -> bool {
        html.match_indices(" on").any(|(i, _)| {
            let name: String = html[i + 3..].chars().take_while(char::is_ascii_lowercase).collect();
            !name.is_empty() && html[i + 3 + name.len()..].starts_with('=')
        })
    }

    #[test]
    fn pages_have_no_inline_script_style_or_handler() {
        assert!(has_inline_handler("<a onclick=\"x()\">") && !has_inline_handler("<p> only once</p>"));
        for a in ASSETS.iter().filter(|a| a.name.ends_with(".html")) {
            for (i, tag) in a.body.match_indices("<script").map(|(i, _)| (i, &a.body[i..])) {
                let open = &tag[..tag.find('>').unwrap()];
                assert!(open.contains("src=\"/web/"), "{}: inline or foreign script at byte {i}: {open}", a.name);
                assert!(tag[open.len() + 1..].starts_with("</script>"), "{}: script with a body at byte {i}", a.name);
            }
            assert!(!has_inline_handler(a.body), "{}: inline event handler", a.name);
            assert!(!a.body.contains("style=\""), "{}: inline style", a.name);
            assert!(!a.body.contains("://"), "{}: a foreign URL", a.name);
        }
    }

    #[test]
    fn scripts_never_parse_strings_as_markup() {
        for a in ASSETS.iter().filter(|a| a.name.ends_with(".js")) {
            for sink in ["innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"] {
                assert!(!a.body.contains(sink), "{} uses {sink}", a.name);
            }
        }
    }

    #[test]
    fn every_file_of_web_is_embedded() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("web");
        for e in std::fs::read_dir(dir).unwrap() {
            let path = e.unwrap().path();
            if path.is_file() {
                let name = path.file_name().unwrap().to_str().unwrap().to_string();
                assert!(asset_names().any(|n| n == name), "web/{name} is not in ASSETS");
            }
        }
    }
}
