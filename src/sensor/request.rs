//! The request metadata schema: one schema for the library, the HTTP JSON,
//! `queries.jsonl` and the docs. Every field is optional; validation lives in `validate`.

use serde::{Deserialize, Serialize};

/// Default cap on the metadata JSON size: the schema is a few hundred bytes, so 64 KiB is generous
/// and still bounds the parser's work on hostile input.
pub const DEFAULT_MAX_METADATA_BYTES: usize = 64 * 1024;

/// Request metadata as sent by the client, before validation.
///
/// Nested objects reject unknown fields (a typo such as `"lat"` must not silently drop the GPS).
/// The top level does not, so wrappers (e.g. a `queries.jsonl` line with an `image` field) can
/// `#[serde(flatten)]` it; `from_json_bytes` checks the top-level keys itself.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RequestMetadata {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraMeta>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gps: Option<GpsMeta>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<HeadingMeta>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gravity: Option<GravityMeta>,
    /// RFC 3339 timestamp, e.g. "2026-12-13T10:00:00Z".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture_time: Option<String>,
    /// Free-form capture-condition hint; "night" lowers the matching threshold.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<String>,
    /// The 2D-3D matcher: "direct", "lighterglue" or "auto"; absent = the server's default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matcher: Option<String>,
    /// Long side (px) the query is resized to for the feature network; absent = the server's
    /// default. Signed so that a negative value gets the range in its error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub query_long_side: Option<i64>,
    /// The frame's pose in the client's odometry; frames that carry it are fused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub odometry: Option<OdometryMeta>,
    /// The `fusion_state` of the previous answer of this sequence (HTTP).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_state: Option<String>,
}

/// A camera pose in the client's visual-inertial odometry, in the client's convention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OdometryMeta {
    /// ARKIT, ARCORE or COLMAP.
    pub convention: String,
    pub rotation_wxyz: Vec<f64>,
    pub translation: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session_id: Option<String>,
    /// NORMAL (default) or LIMITED.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking_state: Option<String>,
    /// Odometry clock, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp_s: Option<f64>,
}

/// COLMAP camera in the pixels of the upright (EXIF-applied) image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMeta {
    pub model: String,
    /// Signed so that 0 and negative values get a validation error naming the range, not a parse error.
    pub width: i64,
    pub height: i64,
    pub params: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpsMeta {
    pub latitude: f64,
    pub longitude: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub altitude: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizontal_accuracy_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vertical_accuracy_m: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadingMeta {
    /// Optical-axis azimuth, degrees clockwise from true north.
    pub degrees: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accuracy_deg: Option<f64>,
}

/// Down direction in the camera frame (x right, y down, z forward); normalised on input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GravityMeta {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accuracy_deg: Option<f64>,
}

/// The top-level fields of the schema.
pub const TOP_LEVEL_FIELDS: [&str; 11] =
    ["map", "camera", "gps", "heading", "gravity", "capture_time", "condition", "matcher", "query_long_side", "odometry", "fusion_state"];

/// Why the metadata bytes could not be read as the schema.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MetadataParseError {
    #[error("request metadata is {size} bytes; at most {limit} bytes are allowed")]
    TooLarge { size: usize, limit: usize },
    #[error("request metadata field `{path}`: {message}")]
    Field { path: String, message: String },
    #[error("request metadata is not valid JSON: {0}")]
    Syntax(String),
}

impl RequestMetadata {
    /// Parses metadata JSON. Errors name the JSON path of the offending field (e.g. `gps.latitude`).
    pub fn from_json_bytes(bytes: &[u8], max_bytes: usize) -> Result<Self, MetadataParseError> {
        if bytes.len() > max_bytes {
            return Err(MetadataParseError::TooLarge { size: bytes.len(), limit: max_bytes });
        }
        // serde's derived structs also accept a JSON array (fields by position): `["lund"]`
        // would be taken as `{"map": "lund"}`, past the unknown-field check below.
        if let Some(&c) = bytes.iter().find(|b| !b.is_ascii_whitespace()) {
            if c != b'{' {
                return Err(MetadataParseError::Syntax(format!(
                    "expected a JSON object `{{...}}` at the top level, found `{}`",
                    char::from(c).escape_default()
                )));
            }
        }
        let de = &mut serde_json::Deserializer::from_slice(bytes);
        let parsed: Result<Self, _> = serde_path_to_error::deserialize(de);
        match parsed {
            Ok(m) => {
                // Top-level keys: the typed parse succeeded, so this is an object.
                if let Ok(serde_json::Value::Object(obj)) = serde_json::from_slice::<serde_json::Value>(bytes) {
                    if let Some(k) = obj.keys().find(|k| !TOP_LEVEL_FIELDS.contains(&k.as_str())) {
                        return Err(MetadataParseError::Field {
                            path: k.clone(),
                            message: format!("unknown field; allowed: {}", TOP_LEVEL_FIELDS.join(", ")),
                        });
                    }
                }
                Ok(m)
            }
            Err(e) => {
                let path = e.path().to_string();
                let inner = e.into_inner();
                if inner.is_syntax() || inner.is_eof() || path == "." {
                    return Err(MetadataParseError::Syntax(inner.to_string()));
                }
                Err(MetadataParseError::Field { path, message: explain(&inner.to_string()) })
            }
        }
    }
}

/// JSON has no NaN/Infinity, so clients that serialise them as strings get a targeted message.
fn explain(serde_msg: &str) -> String {
    let lower = serde_msg.to_ascii_lowercase();
    if lower.contains("invalid type: string") && (lower.contains("\"nan\"") || lower.contains("inf")) {
        return format!("NaN and infinities are not allowed; send a finite JSON number ({serde_msg})");
    }
    serde_msg.to_string()
}
