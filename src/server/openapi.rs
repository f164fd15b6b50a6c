//! `GET /openapi.json` and `GET /docs`.
//!
//! The component schemas are generated (utoipa) from the proto's file descriptor set with its
//! `json_name`s, so the documented HTTP JSON is by construction the proto's JSON mapping, and a
//! test checks that the server's actual JSON has exactly those names. The request messages then
//! get the constraints the validator enforces (ranges, required fields, formats, no unknown
//! fields) from the same constants, and a test holds the validator to each bound. Every
//! operation lists every status it can answer with, errors with the one `ErrorBody`. `/docs` is
//! a small self-contained page (no CDN, no assets fetched at build time) that renders the
//! document.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type as PType};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorSet};
use serde_json::{json, Value};
use utoipa::openapi::schema::{ArrayBuilder, KnownFormat, ObjectBuilder, SchemaFormat, Type};
use utoipa::openapi::security::{ApiKey, ApiKeyValue, Http, HttpAuthScheme, SecurityScheme};
use utoipa::openapi::{ComponentsBuilder, InfoBuilder, OpenApiBuilder, Ref, RefOr, Schema};

use super::deadline::HTTP_TIMEOUT_HEADER;
use super::error::{grpc_code_name, ErrorBody, ErrorDetail, ErrorKind};
use super::http::DEEP_VALUES;
use super::MAX_COVERAGE_RADIUS_M;
use crate::pose::camera::CameraModel;
use crate::sensor::request::DEFAULT_MAX_METADATA_BYTES;
use crate::matching::Matcher;
use crate::sensor::validate::{ALTITUDE_RANGE_M, HEADING_RANGE_DEG, MAX_ACCURACY_DEG, MAX_ACCURACY_M, MAX_CAMERA_SIDE, QUERY_LONG_SIDE_RANGE};

const PACKAGE: &str = "sensloc.v1";

pub fn descriptor_set() -> Result<FileDescriptorSet, prost::DecodeError> {
    FileDescriptorSet::decode(super::proto::FILE_DESCRIPTOR_SET)
}

/// Messages of the sensloc package by short name, nested map-entry types included as
/// `Outer.Entry`.
pub fn messages(fds: &FileDescriptorSet) -> BTreeMap<String, DescriptorProto> {
    let mut out = BTreeMap::new();
    for f in fds.file.iter().filter(|f| f.package() == PACKAGE) {
        for m in &f.message_type {
            for n in &m.nested_type {
                out.insert(format!("{}.{}", m.name(), n.name()), n.clone());
            }
            out.insert(m.name().to_string(), m.clone());
        }
    }
    out
}

fn enum_values(fds: &FileDescriptorSet, type_name: &str) -> Vec<String> {
    let short = type_name.rsplit('.').next().unwrap_or(type_name);
    fds.file
        .iter()
        .flat_map(|f| f.enum_type.iter())
        .find(|e| e.name() == short)
        .map(|e| e.value.iter().map(|v| v.name().to_string()).collect())
        .unwrap_or_default()
}

/// `.sensloc.v1.LocalizeResult.TimingMsEntry` → `LocalizeResult.TimingMsEntry`.
pub fn short_type(type_name: &str) -> String {
    type_name.trim_start_matches('.').trim_start_matches(PACKAGE).trim_start_matches('.').to_string()
}

fn scalar(fds: &FileDescriptorSet, f: &FieldDescriptorProto) -> RefOr<Schema> {
    let o = ObjectBuilder::new();
    let o = match f.r#type() {
        PType::Double | PType::Float => o.schema_type(Type::Number).format(Some(SchemaFormat::KnownFormat(KnownFormat::Double))),
        PType::Int32 | PType::Sint32 | PType::Sfixed32 => {
            o.schema_type(Type::Integer).format(Some(SchemaFormat::KnownFormat(KnownFormat::Int32)))
        }
        PType::Uint32 | PType::Fixed32 => o.schema_type(Type::Integer).minimum(Some(0)),
        // The HTTP server writes 64-bit integers as JSON numbers (proto3 JSON writes strings, and
        // its parsers accept both).
        PType::Int64 | PType::Sint64 | PType::Sfixed64 => {
            o.schema_type(Type::Integer).format(Some(SchemaFormat::KnownFormat(KnownFormat::Int64)))
        }
        PType::Uint64 | PType::Fixed64 => o.schema_type(Type::Integer).minimum(Some(0)),
        PType::Bool => o.schema_type(Type::Boolean),
        PType::String => o.schema_type(Type::String),
        PType::Bytes => o.schema_type(Type::String).format(Some(SchemaFormat::KnownFormat(KnownFormat::Byte))),
        PType::Enum => o.schema_type(Type::String).enum_values(Some(enum_values(fds, f.type_name()))),
        PType::Message | PType::Group => return Ref::from_schema_name(short_type(f.type_name())).into(),
    };
    o.into()
}

fn message_schema(fds: &FileDescriptorSet, msgs: &BTreeMap<String, DescriptorProto>, m: &DescriptorProto, skip: &[&str]) -> Schema {
    let mut o = ObjectBuilder::new().schema_type(Type::Object);
    for f in m.field.iter().filter(|f| !skip.contains(&f.name())) {
        let map_entry = (f.r#type() == PType::Message)
            .then(|| msgs.get(&short_type(f.type_name())))
            .flatten()
            .filter(|e| e.options.as_ref().is_some_and(|o| o.map_entry()));
        let schema: RefOr<Schema> = match map_entry {
            Some(entry) => {
                let value = entry.field.iter().find(|x| x.name() == "value").map(|v| scalar(fds, v));
                let mut obj = ObjectBuilder::new().schema_type(Type::Object);
                if let Some(RefOr::T(v)) = value {
                    obj = obj.additional_properties(Some(v));
                }
                obj.into()
            }
            None if f.label() == Label::Repeated => ArrayBuilder::new().items(scalar(fds, f)).into(),
            None => scalar(fds, f),
        };
        o = o.property(f.json_name(), schema);
    }
    o.into()
}

/// Error responses by status: what each means on any route. An operation lists the statuses it
/// can answer with, and may say more about one.
fn error_meaning(status: u16) -> &'static str {
    match status {
        400 => "malformed request: an unknown or repeated query parameter, a query value that is not a number, a bad `x-request-timeout-ms`",
        401 => "missing or invalid API key (when the server has API keys)",
        403 => "a valid key without the right",
        404 => "no such resource",
        413 => "body, metadata or image pixels over the limit",
        415 => "an unsupported Content-Type",
        422 => "a value out of range",
        429 => "over the caller's rate limit (when one is set); see Retry-After",
        500 => "internal error; the server log has the details under the response's x-request-id",
        503 => "not ready (maps loading, warming up) or draining for shutdown",
        504 => "deadline exceeded (x-request-timeout-ms or the 10 s default)",
        _ => "error",
    }
}

/// An error an operation can answer with: the status, what it means there (else the status's
/// general meaning), and which error kinds of that status (none listed: all of them).
type ErrorSpec<'a> = (u16, Option<&'a str>, &'a [ErrorKind]);

/// One error response: its meaning, its error kinds, the error body, and the headers that come
/// with it.
fn error_response((status, more, only): ErrorSpec) -> Value {
    let kinds: Vec<String> = ErrorKind::ALL
        .iter()
        .filter(|k| k.http_status().as_u16() == status && (only.is_empty() || only.contains(k)))
        .map(|k| format!("`{}`", k.name()))
        .collect();
    let mut description = more.map_or_else(|| error_meaning(status).to_string(), str::to_string);
    description.push_str(&format!(" (error kind {})", kinds.join(" or ")));
    let mut r = json!({
        "description": description,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}},
    });
    if status == 429 {
        r["headers"] = json!({
            "Retry-After": {
                "description": "seconds to wait before retrying: the predicted queue wait (admission) or the time to the next token (rate limit), rounded up",
                "required": true,
                "schema": {"type": "integer", "minimum": 1},
            },
            "retry-after-ms": {
                "description": "the same advice in milliseconds",
                "required": true,
                "schema": {"type": "integer", "minimum": 1},
            },
        });
    }
    if status == 401 {
        r["headers"] = json!({"WWW-Authenticate": {"required": true, "schema": {"type": "string", "const": "Bearer"}}});
    }
    r
}

fn json_response(description: &str, schema: Value) -> Value {
    json!({"description": description, "content": {"application/json": {"schema": schema}}})
}

fn schema_ref(name: &str) -> Value {
    json!({"$ref": format!("#/components/schemas/{name}")})
}

/// An operation: `responses` are the success answers; `errors` the error statuses, each with an
/// optional route-specific meaning. Every route can answer 400 and 500.
fn operation(id: &str, tag: &str, summary: &str, responses: Value, errors: &[ErrorSpec]) -> Value {
    let mut all = responses;
    for status in [400, 500] {
        if !errors.iter().any(|(s, _, _)| *s == status) {
            all[status.to_string()] = error_response((status, None, &[]));
        }
    }
    for e in errors {
        all[e.0.to_string()] = error_response(*e);
    }
    json!({"operationId": id, "tags": [tag], "summary": summary, "responses": all})
}

/// Routes behind the API key: anonymous when the server has no keys, else either scheme.
fn user_security() -> Value {
    json!([{}, {"bearer": []}, {"api_key": []}])
}

/// The `{id}` path parameter: a map id (`sensloc map build --id`).
fn map_id() -> Value {
    json!({
        "name": "id", "in": "path", "required": true,
        "description": "a map id, as GET /v1/maps lists them",
        "schema": {"type": "string", "pattern": MAP_ID_PATTERN},
    })
}

/// A numeric query parameter.
fn number_query(name: &str, required: bool, description: &str, min: f64, max: f64) -> Value {
    json!({
        "name": name, "in": "query", "required": required, "description": description,
        "schema": {"type": "number", "minimum": min, "maximum": max},
    })
}

/// `[a-z0-9_-]{1,64}`: what `sensloc map build` and the bundle loader accept, so no other id can
/// name a loaded map.
const MAP_ID_PATTERN: &str = "^[a-z0-9_-]{1,64}$";

fn localize_operation(id: &str, summary: &str) -> Value {
    let mut op = operation(
        id,
        "localization",
        summary,
        json!({"200": json_response("LOCALIZED, or NOT_LOCALIZED with a reason", schema_ref("LocalizeResult"))}),
        &[
            (400, Some("malformed body: bad JSON, a wrong type, an unknown field or part, a missing image; or a malformed query or header"), &[]),
            (401, None, &[]),
            (404, Some("unknown map"), &[]),
            (408, Some("the body did not arrive whole within body_read_timeout_s of the headers; the connection is closed"), &[]),
            (413, None, &[]),
            (415, Some("neither multipart/form-data nor application/json"), &[]),
            (422, Some("a value out of range (latitude, zero gravity, camera parameters...), an image that is not JPEG or PNG, a body naming another map than the route"), &[]),
            (429, Some("overloaded (the predicted queue wait is over its bound, or the upload budget is full) or over the caller's rate limit; see Retry-After"), &[]),
            (500, None, &[]),
            (503, None, &[]),
            (504, None, &[]),
        ],
    );
    let min_side = crate::features::preprocess::ImageLimits::default().min_side;
    let image_text = format!("the JPEG or PNG file, complete, both sides at least {min_side} pixels");
    let image = json!({"type": "string", "format": "binary", "description": image_text});
    let multipart = json!({
        "type": "object",
        "properties": {"image": image, "metadata": schema_ref("RequestMetadata")},
        "required": ["image"],
        "additionalProperties": false,
    });
    op["requestBody"] = json!({
        "required": true,
        "description": format!(
            "Body at most --max-body-bytes (default {} MiB), metadata at most --max-metadata-bytes (default {} KiB), \
             image at most --max-pixels (default {} pixels).",
            super::config::DEFAULT_MAX_BODY_BYTES >> 20,
            DEFAULT_MAX_METADATA_BYTES >> 10,
            super::config::DEFAULT_MAX_PIXELS,
        ),
        "content": {
            "multipart/form-data": {
                "schema": multipart,
                "encoding": {
                    "image": {"contentType": "image/jpeg, image/png"},
                    "metadata": {"contentType": "application/json"},
                },
            },
            "application/json": {"schema": schema_ref("LocalizeRequest")},
        },
    });
    op["description"] = json!(format!(
        "multipart/form-data: an `image` part ({image_text}) and an optional `metadata` part (JSON, \
         `RequestMetadata`), no other parts. application/json: `LocalizeRequest`, the metadata fields plus \
         `image_base64`. Every metadata field is optional; the ones given are range-checked as documented."
    ));
    op["security"] = user_security();
    op["parameters"] = json!([{
        "name": HTTP_TIMEOUT_HEADER, "in": "header", "required": false,
        "description": "the request's deadline in milliseconds (default 10 000), capped by --max-deadline-ms",
        "schema": {"type": "integer", "minimum": 0},
    }]);
    op
}

/// Request constraints the validator enforces, by `(message, field)`, merged into the generated
/// schemas (a test sends each bound and a value past it to the validator).
fn field_constraints() -> Vec<(&'static str, &'static str, Value)> {
    let accuracy_m = json!({"exclusiveMinimum": 0, "maximum": MAX_ACCURACY_M, "description": "1-sigma metres; omit if unknown"});
    let accuracy_deg = json!({"exclusiveMinimum": 0, "maximum": MAX_ACCURACY_DEG, "description": "1-sigma degrees; omit if unknown"});
    let n_params: Vec<usize> = CameraModel::ALL.iter().map(|m| m.num_params()).collect();
    let per_model: Vec<String> = CameraModel::ALL.iter().map(|m| format!("{} {}", m.name(), m.num_params())).collect();
    let map = json!({"pattern": MAP_ID_PATTERN, "description": "a map id (GET /v1/maps); omit to pick by GPS"});
    let matcher = json!({"enum": Matcher::ALL.map(|m| m.name()), "description": "the 2D-3D matcher; lighterglue needs a map with keypoints (format 2); omit for the server's default"});
    let (lo, hi) = QUERY_LONG_SIDE_RANGE;
    let long_side = json!({"minimum": lo, "maximum": hi, "description": "pixels; the network input's long side; omit for the server's default"});
    vec![
        ("Camera", "model", json!({"enum": CameraModel::ALL.map(|m| m.name())})),
        ("Camera", "width", json!({"minimum": 1, "maximum": MAX_CAMERA_SIDE, "description": "pixels of the upright image"})),
        ("Camera", "height", json!({"minimum": 1, "maximum": MAX_CAMERA_SIDE, "description": "pixels of the upright image"})),
        (
            "Camera",
            "params",
            json!({
                "minItems": n_params.iter().min(), "maxItems": n_params.iter().max(),
                "description": format!("COLMAP order, exactly as many as the model has ({}); focal lengths > 0", per_model.join(", ")),
            }),
        ),
        ("Gps", "latitude", json!({"minimum": -90, "maximum": 90})),
        ("Gps", "longitude", json!({"minimum": -180, "maximum": 180})),
        ("Gps", "altitude", json!({"minimum": ALTITUDE_RANGE_M.0, "maximum": ALTITUDE_RANGE_M.1, "description": "metres above the WGS84 ellipsoid"})),
        ("Gps", "horizontal_accuracy_m", accuracy_m.clone()),
        ("Gps", "vertical_accuracy_m", accuracy_m),
        ("Heading", "degrees", json!({"minimum": HEADING_RANGE_DEG.0, "maximum": HEADING_RANGE_DEG.1, "description": "optical axis azimuth, clockwise from true north; wrapped into [0, 360)"})),
        ("Heading", "accuracy_deg", accuracy_deg.clone()),
        ("Gravity", "accuracy_deg", accuracy_deg),
        ("LocalizeRequest", "map", map.clone()),
        ("RequestMetadata", "map", map),
        ("LocalizeRequest", "capture_time", json!({"format": "date-time", "description": "RFC 3339"})),
        ("RequestMetadata", "capture_time", json!({"format": "date-time", "description": "RFC 3339"})),
        ("LocalizeRequest", "matcher", matcher.clone()),
        ("RequestMetadata", "matcher", matcher),
        ("LocalizeRequest", "query_long_side", long_side.clone()),
        ("RequestMetadata", "query_long_side", long_side),
        ("Odometry", "convention", json!({"enum": ["ARKIT", "ARCORE", "COLMAP"]})),
        ("Odometry", "rotation_wxyz", json!({"minItems": 4, "maxItems": 4, "description": "unit quaternion w, x, y, z (norm 1 within 1e-3)"})),
        ("Odometry", "translation", json!({"minItems": 3, "maxItems": 3, "description": "metres"})),
        ("Odometry", "tracking_state", json!({"enum": ["NORMAL", "LIMITED"]})),
        ("Odometry", "session_id", json!({"minLength": 1, "maxLength": crate::fusion::odometry::MAX_SESSION_LEN, "pattern": "^[!-~]+$"})),
        ("LocalizeRequest", "fusion_state", json!({"maxLength": crate::fusion::state::MAX_TOKEN_BYTES, "description": "the fusion_state of the previous answer of this sequence, unchanged; needs odometry"})),
        ("RequestMetadata", "fusion_state", json!({"maxLength": crate::fusion::state::MAX_TOKEN_BYTES, "description": "the fusion_state of the previous answer of this sequence, unchanged; needs odometry"})),
        ("LocalizeRequest", "image_base64", json!({"description": "the JPEG or PNG file (as for the multipart `image` part), standard or URL-safe base64, padding optional"})),
    ]
}

/// Required fields of the request messages; these and every other request message refuse
/// unknown fields.
const REQUEST_REQUIRED: [(&str, &[&str]); 7] = [
    ("Odometry", &["convention", "rotation_wxyz", "translation"]),
    ("Camera", &["model", "width", "height", "params"]),
    ("Gps", &["latitude", "longitude"]),
    ("Heading", &["degrees"]),
    ("Gravity", &["x", "y", "z"]),
    ("LocalizeRequest", &["image_base64"]),
    ("RequestMetadata", &[]),
];

/// Applies the request constraints and the error body's enums to the generated schemas.
fn constrain(schemas: &mut Value) {
    for (msg, field, extra) in field_constraints() {
        let prop = &mut schemas[msg]["properties"][field];
        assert!(prop.is_object(), "constraint for {msg}.{field}, which the proto does not have");
        for (k, v) in extra.as_object().into_iter().flatten() {
            prop[k] = v.clone();
        }
    }
    for (msg, required) in REQUEST_REQUIRED {
        let s = &mut schemas[msg];
        if !required.is_empty() {
            s["required"] = json!(required);
        }
        s["additionalProperties"] = json!(false);
    }
    let detail = &mut schemas["ErrorDetail"]["properties"];
    detail["kind"]["enum"] = json!(ErrorKind::ALL.map(ErrorKind::name));
    let mut codes: Vec<&str> = ErrorKind::ALL.iter().map(|k| grpc_code_name(k.grpc_code())).collect();
    codes.sort_unstable();
    codes.dedup();
    detail["code"]["enum"] = json!(codes);
    detail["code"]["description"] = json!("the gRPC code name, the same as the gRPC API answers");
    detail["field"]["description"] = json!("the offending input (`gps.latitude`, `image`, a query parameter...)");
    detail["allowed"]["description"] = json!("what is accepted there");
}

/// `GET /v1/maps/{id}/scene`: what the map viewer draws (HTTP only; the proto does not have it).
fn map_scene_schema() -> Value {
    let vec = |n: usize, description: &str| json!({"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": description});
    let camera = json!({
        "type": "object", "additionalProperties": false,
        "required": ["name", "rotation_wxyz", "translation", "centre", "width", "height", "pinhole"],
        "properties": {
            "name": {"type": "string"},
            "rotation_wxyz": vec(4, "cam_from_world rotation, w x y z"),
            "translation": vec(3, "cam_from_world translation, metres"),
            "centre": vec(3, "camera centre in the map frame (ENU), metres"),
            "width": {"type": "integer", "minimum": 1},
            "height": {"type": "integer", "minimum": 1},
            "pinhole": vec(4, "fx, fy, cx, cy (pixels) of the COLMAP camera"),
        },
    });
    json!({
        "type": "object", "additionalProperties": false,
        "required": ["map", "name", "version", "origin", "num_points_total", "subsample_rule", "points", "colors", "cameras", "coverage"],
        "properties": {
            "map": {"type": "string"},
            "name": {"type": "string"},
            "version": {"type": "string"},
            "origin": {
                "type": "object", "additionalProperties": false, "required": ["latitude", "longitude", "altitude"],
                "description": "the WGS84 origin of the map's East-North-Up frame",
                "properties": {"latitude": {"type": "number"}, "longitude": {"type": "number"}, "altitude": {"type": "number"}},
            },
            "num_points_total": {"type": "integer", "minimum": 0},
            "subsample_rule": {"type": "string", "const": crate::map::scene::SUBSAMPLE_RULE},
            "points": {"type": "array", "items": {"type": "number"}, "description": "x, y, z (metres, ENU) of each sent point, flattened"},
            "colors": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}, "description": "r, g, b of each sent point, flattened"},
            "cameras": {"type": "array", "items": camera, "description": "the reference cameras"},
            "coverage": {
                "type": "object", "additionalProperties": false, "required": ["box_xy", "center_xy", "radius_m"],
                "properties": {
                    "box_xy": vec(4, "the reference cameras' x-y box: x0, y0, x1, y1 (metres)"),
                    "center_xy": vec(2, "its centre"),
                    "radius_m": {"type": "number", "minimum": 0},
                },
            },
        },
    })
}

/// Bodies of the operational routes, which the proto does not describe.
fn operational_schemas() -> Value {
    let map_version = json!({
        "type": "object", "required": ["id", "version"], "additionalProperties": false,
        "properties": {"id": {"type": "string"}, "version": {"type": "string"}},
    });
    json!({
        "MapVersion": map_version,
        "Readiness": {
            "type": "object",
            "required": ["ready", "phase", "map_failures"],
            "properties": {
                "ready": {"type": "boolean"},
                "phase": {"type": "string", "enum": ["loading_maps", "warming_up", "ready", "draining", "failed"]},
                "error": {"type": "string", "description": "why start-up failed (phase `failed`)"},
                "maps": {"type": "array", "items": schema_ref("MapVersion"), "description": "when ready"},
                "map_generation": {"type": "integer", "minimum": 1},
                "map_failures": {
                    "type": "array",
                    "description": "bundles refused at load (corrupt, truncated, checksum mismatch)",
                    "items": {
                        "type": "object", "required": ["map", "dir", "error"],
                        "properties": {"map": {"type": "string"}, "dir": {"type": "string"}, "error": {"type": "string"}},
                    },
                },
            },
        },
        "MapScene": map_scene_schema(),
        "Health": {
            "type": "object", "required": ["status"],
            "properties": {
                "status": {"type": "string", "const": "ok"},
                "inference": {"type": "string", "const": "ok", "description": "with ?deep=1"},
            },
        },
        "ReloadReport": {
            "type": "object", "required": ["generation", "previous_generation", "maps", "seconds"],
            "properties": {
                "generation": {"type": "integer", "minimum": 1},
                "previous_generation": {"type": "integer", "minimum": 1},
                "maps": {"type": "array", "items": schema_ref("MapVersion")},
                "seconds": {"type": "number", "minimum": 0},
            },
        },
    })
}

fn paths() -> Value {
    let user = |mut op: Value| {
        op["security"] = user_security();
        op
    };
    let api_errors = |extra: &[ErrorSpec<'static>]| {
        let mut e: Vec<ErrorSpec> = vec![(401, None, &[]), (429, None, &[ErrorKind::RateLimited]), (503, None, &[])];
        e.extend_from_slice(extra);
        e
    };
    let mut get_map = user(operation(
        "get_map",
        "maps",
        "One loaded map",
        json!({"200": json_response("one map", schema_ref("MapInfo"))}),
        &api_errors(&[(404, Some("unknown map"), &[])]),
    ));
    get_map["parameters"] = json!([map_id()]);
    let mut localize_in_map = localize_operation("localize_in_map", "Localize one frame in the given map");
    localize_in_map["parameters"].as_array_mut().map(|p| p.push(map_id()));
    let mut coverage = user(operation(
        "check_coverage",
        "maps",
        "Which maps cover a circle around a position",
        json!({"200": json_response("the maps whose coverage intersects the circle", schema_ref("CheckCoverageResponse"))}),
        &api_errors(&[
            (400, Some("a missing, unknown or repeated query parameter, or a value that is not a number"), &[]),
            (422, Some("a coordinate or radius out of range"), &[]),
        ]),
    ));
    coverage["parameters"] = json!([
        number_query("lat", true, "latitude, degrees", -90.0, 90.0),
        number_query("lon", true, "longitude, degrees", -180.0, 180.0),
        number_query("radius_m", false, "circle radius in metres (default 0)", 0.0, MAX_COVERAGE_RADIUS_M),
    ]);
    coverage["parameters"][2]["schema"]["default"] = json!(0);
    let mut reload = operation(
        "reload_maps",
        "admin",
        "Hot reload: load and verify every bundle beside the serving set, then swap atomically (admin key)",
        json!({"200": json_response("swapped", schema_ref("ReloadReport"))}),
        &[
            (401, Some("no or unknown key"), &[]),
            (403, Some("a user key, or the admin API is disabled (no --admin-keys-file)"), &[]),
            (422, Some("a bundle failed its checks; the serving set is unchanged"), &[]),
            (503, Some("no map set is loaded yet"), &[]),
        ],
    );
    reload["security"] = json!([{"bearer": []}, {"api_key": []}]);
    let mut healthz = operation(
        "healthz",
        "operations",
        "Liveness; ?deep=1 runs one real inference",
        json!({"200": json_response("alive (and, with deep, one inference ran)", schema_ref("Health"))}),
        &[
            (400, Some("an unknown or repeated query parameter, or a `deep` value not listed"), &[]),
            (429, Some("deep: the server is at capacity (admission control); see Retry-After"), &[ErrorKind::Overloaded]),
            (503, Some("deep: not ready yet"), &[]),
            (500, Some("deep: the inference failed"), &[]),
        ],
    );
    healthz["parameters"] = json!([{
        "name": "deep", "in": "query", "required": false,
        "description": "1 or true: run one real inference through admission control",
        "schema": {"type": "string", "enum": DEEP_VALUES},
    }]);
    let readyz = operation(
        "readyz",
        "operations",
        "Readiness: maps loaded and warm-up done",
        json!({
            "200": json_response("ready", schema_ref("Readiness")),
            "503": json_response("loading, warming up, failed or draining", schema_ref("Readiness")),
        }),
        &[],
    );
    let text = |description: &str, media: &str| json!({"description": description, "content": {media: {"schema": {"type": "string"}}}});
    let metrics = operation("metrics", "operations", "Prometheus metrics", json!({"200": text("text exposition format 0.0.4", "text/plain")}), &[]);
    let openapi = operation(
        "openapi",
        "operations",
        "This document",
        json!({"200": json_response("OpenAPI 3.1", json!({"type": "object"}))}),
        &[],
    );
    let docs = operation("docs", "operations", "A page rendering this document", json!({"200": text("HTML", "text/html")}), &[]);
    let mut scene = user(operation(
        "get_map_scene",
        "maps",
        "What the map viewer draws: points (subsampled), reference cameras, coverage, in the map's ENU frame",
        json!({"200": json_response("the scene", schema_ref("MapScene"))}),
        &api_errors(&[
            (400, Some("an unknown or repeated query parameter, or a `max_points` that is not an integer"), &[]),
            (404, Some("unknown map"), &[]),
            (422, Some("`max_points` out of range"), &[]),
        ]),
    ));
    scene["parameters"] = json!([map_id(), {
        "name": "max_points", "in": "query", "required": false,
        "description": format!("the most points to send (default {}); a larger map sends {}", crate::map::scene::DEFAULT_SCENE_POINTS, crate::map::scene::SUBSAMPLE_RULE),
        "schema": {"type": "integer", "minimum": 1, "maximum": crate::map::scene::MAX_SCENE_POINTS, "default": crate::map::scene::DEFAULT_SCENE_POINTS},
    }]);
    let page = |id: &str, summary: &str| operation(id, "web", summary, json!({"200": text("HTML", "text/html")}), &[]);
    let app = page("web_app", "The capture page: camera, GPS and orientation → /v1/localize (it calls the API with the key typed into it)");
    let mut view = page("web_map_view", "The map viewer of a map (the same page for every id; its data come from /v1/maps/{id}/scene)");
    // Any string: the page itself asks /v1/maps/{id}/scene, which refuses unknown ids.
    view["parameters"] = json!([{"name": "id", "in": "path", "required": true, "description": "a map id; the page shows what /v1/maps/{id}/scene answers for it", "schema": {"type": "string"}}]);
    let mut web_file = operation(
        "web_asset",
        "web",
        "A script or style sheet of the pages",
        json!({"200": {"description": "the file", "content": {"text/javascript": {"schema": {"type": "string"}}, "text/css": {"schema": {"type": "string"}}, "text/html": {"schema": {"type": "string"}}}}}),
        &[(404, Some("no such file"), &[])],
    );
    web_file["parameters"] = json!([{
        "name": "file", "in": "path", "required": true, "description": "one of the embedded files",
        "schema": {"type": "string", "enum": super::web::asset_names().collect::<Vec<_>>()},
    }]);
    json!({
        "/v1/localize": {"post": localize_operation("localize", "Localize one frame")},
        "/v1/maps/{id}/localize": {"post": localize_in_map},
        "/v1/maps": {"get": user(operation(
            "list_maps", "maps", "The loaded maps",
            json!({"200": json_response("the loaded maps", schema_ref("ListMapsResponse"))}),
            &api_errors(&[]),
        ))},
        "/v1/maps/{id}": {"get": get_map},
        "/v1/maps/{id}/scene": {"get": scene},
        "/v1/coverage": {"get": coverage},
        "/v1/admin/maps/reload": {"post": reload},
        "/healthz": {"get": healthz},
        "/readyz": {"get": readyz},
        "/metrics": {"get": metrics},
        "/openapi.json": {"get": openapi},
        "/docs": {"get": docs},
        "/app": {"get": app},
        "/maps/{id}/view": {"get": view},
        "/web/{file}": {"get": web_file},
    })
}

fn build() -> Result<String, Box<dyn std::error::Error>> {
    let fds = descriptor_set()?;
    let msgs = messages(&fds);
    let mut components = ComponentsBuilder::new()
        .schema_from::<ErrorBody>()
        .schema_from::<ErrorDetail>()
        .security_scheme("bearer", SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)))
        .security_scheme("api_key", SecurityScheme::ApiKey(ApiKey::Header(ApiKeyValue::new("x-api-key"))));
    for (name, m) in &msgs {
        if m.options.as_ref().is_some_and(|o| o.map_entry()) {
            continue;
        }
        components = components.schema(name.clone(), message_schema(&fds, &msgs, m, &[]));
    }
    if let Some(req) = msgs.get("LocalizeRequest") {
        // The multipart `metadata` part: the request without the image.
        components = components.schema("RequestMetadata", message_schema(&fds, &msgs, req, &["image"]));
    }
    let doc = OpenApiBuilder::new()
        .info(
            InfoBuilder::new()
                .title("sensloc")
                .version(env!("CARGO_PKG_VERSION"))
                .description(Some(
                    "Visual localization with mobile sensor priors. Send `Authorization: Bearer <key>` or \
                     `x-api-key: <key>` when the server has API keys. JSON field names are the proto's JSON mapping \
                     (64-bit integers are JSON numbers). Every route takes exactly the query parameters listed \
                     here, each at most once; any other is refused with 400. Errors have one body \
                     (`ErrorBody`) on every route and status.",
                ))
                .build(),
        )
        .components(Some(components.build()))
        .build();
    let mut doc = serde_json::to_value(&doc)?;
    let schemas = &mut doc["components"]["schemas"];
    constrain(schemas);
    for (name, schema) in operational_schemas().as_object().into_iter().flatten() {
        schemas[name] = schema.clone();
    }
    doc["paths"] = paths();
    Ok(serde_json::to_string_pretty(&doc)?)
}

/// The OpenAPI document, built once.
pub fn document() -> Result<String, String> {
    static DOC: OnceLock<Result<String, String>> = OnceLock::new();
    DOC.get_or_init(|| build().map_err(|e| e.to_string())).clone()
}

/// `/docs`: renders /openapi.json with a few lines of inline script.
pub const DOCS_HTML: &str = r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>sensloc API</title>
<style>body{font:14px/1.4 system-ui,sans-serif;max-width:60em;margin:2em auto;padding:0 1em}
code,pre{background:#f4f4f4;padding:0 .2em}pre{padding:.5em;overflow:auto}h3{margin-bottom:.2em}
.m{display:inline-block;min-width:3.5em;font-weight:bold}</style></head>
<body><h1>sensloc API</h1>
<p>Machine-readable: <a href="/openapi.json">/openapi.json</a> (OpenAPI 3.1). gRPC: <code>sensloc.v1.Localization</code> with server reflection.</p>
<div id="ops">Loading…</div><h2>Schemas</h2><div id="schemas"></div>
<script>
fetch('/openapi.json').then(r=>r.json()).then(d=>{
 const esc=s=>String(s).replace(/[&<>]/g,c=>({'&':'&amp;','<':'&lt;','>':'&gt;'}[c]));
 let h='';
 for(const [p,item] of Object.entries(d.paths)){for(const [m,op] of Object.entries(item)){
  h+=`<h3><span class="m">${m.toUpperCase()}</span> <code>${esc(p)}</code></h3><p>${esc(op.summary||'')}</p><ul>`;
  for(const [c,r] of Object.entries(op.responses||{}))h+=`<li><b>${c}</b> ${esc(r.description)}</li>`;
  h+='</ul>';}}
 document.getElementById('ops').innerHTML=h;
 let s='';for(const [n,sc] of Object.entries(d.components.schemas)){
  s+=`<h3>${esc(n)}</h3><pre>${esc(JSON.stringify(sc.properties||sc,null,1))}</pre>`;}
 document.getElementById('schemas').innerHTML=s;
}).catch(e=>{document.getElementById('ops').textContent='cannot load /openapi.json: '+e});
</script></body></html>
"#;

#[cfg(test)]
mod tests {
    use super::*;

    /// OpenAPI requires a `schema` (or `content`) on every parameter; validators and generators
    /// refuse operations without one.
    #[test]
    fn every_parameter_has_a_schema() {
        let doc: serde_json::Value = serde_json::from_str(&document().unwrap()).unwrap();
        let mut n = 0;
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                for p in op["parameters"].as_array().into_iter().flatten() {
                    n += 1;
                    assert!(p["schema"].is_object(), "{method} {path}: parameter {} has no schema", p["name"]);
                }
            }
        }
        assert!(n >= 5, "only {n} parameters in the document");
    }

    #[test]
    fn document_builds_and_has_the_routes() {
        let doc: serde_json::Value = serde_json::from_str(&document().unwrap()).unwrap();
        for p in ["/v1/localize", "/v1/maps/{id}/localize", "/v1/maps", "/v1/maps/{id}/scene", "/v1/coverage", "/v1/admin/maps/reload", "/readyz", "/metrics", "/app", "/maps/{id}/view", "/web/{file}"] {
            assert!(doc["paths"].get(p).is_some(), "missing {p}");
        }
        let result = &doc["components"]["schemas"]["LocalizeResult"]["properties"];
        assert!(result.get("cam_from_world").is_some() && result.get("timing_ms").is_some(), "{result}");
        let req = &doc["components"]["schemas"]["LocalizeRequest"]["properties"];
        assert!(req.get("image_base64").is_some(), "{req}");
        let gps = &doc["components"]["schemas"]["Gps"]["properties"];
        assert!(gps.get("horizontal_accuracy_m").is_some(), "{gps}");
        let meta = &doc["components"]["schemas"]["RequestMetadata"]["properties"];
        assert!(meta.get("image_base64").is_none() && meta.get("gravity").is_some(), "{meta}");
    }

    fn operations(doc: &serde_json::Value) -> Vec<(String, String, serde_json::Value)> {
        let mut out = Vec::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                out.push((path.clone(), method.clone(), op.clone()));
            }
        }
        out
    }

    /// Every error status is a row of the error table, with the one error body; every route
    /// documents 400 and 500, and the key-protected ones 401 and 429.
    #[test]
    fn every_operation_documents_its_errors() {
        let doc: serde_json::Value = serde_json::from_str(&document().unwrap()).unwrap();
        let statuses: Vec<u16> = ErrorKind::ALL.iter().map(|k| k.http_status().as_u16()).collect();
        let ops = operations(&doc);
        assert!(ops.len() >= 11, "{} operations", ops.len());
        for (path, method, op) in ops {
            let responses = op["responses"].as_object().unwrap();
            for must in ["400", "500"] {
                assert!(responses.contains_key(must), "{method} {path} does not document {must}");
            }
            let keyed = op["security"].as_array().is_some_and(|s| s.iter().any(|r| r.get("bearer").is_some()));
            if keyed {
                assert!(responses.contains_key("401"), "{method} {path}: keyed but no 401");
            }
            if keyed && path != "/v1/admin/maps/reload" {
                assert!(responses.contains_key("429"), "{method} {path}: rate-limited but no 429");
            }
            for (code, r) in responses {
                let n: u16 = code.parse().unwrap();
                assert!(r["description"].is_string(), "{method} {path} {code}: no description");
                if n >= 400 && !(path == "/readyz" && n == 503) {
                    assert!(statuses.contains(&n), "{method} {path}: {code} is no error kind's status");
                    assert_eq!(r["content"]["application/json"]["schema"]["$ref"], "#/components/schemas/ErrorBody", "{method} {path} {code}");
                }
            }
        }
    }

    /// The documented query parameters are exactly those the router lets through.
    #[test]
    fn query_parameters_are_the_routers() {
        let doc: serde_json::Value = serde_json::from_str(&document().unwrap()).unwrap();
        for (path, method, op) in operations(&doc) {
            let documented: Vec<&str> = op["parameters"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|p| p["in"] == "query")
                .map(|p| p["name"].as_str().unwrap())
                .collect();
            assert_eq!(documented, super::super::http::query_params(&path), "{method} {path}");
        }
    }

    /// A valid metadata object that touches every constrained field.
    fn full_metadata() -> serde_json::Value {
        json!({
            "map": "lund",
            "camera": {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 320.0, 240.0]},
            "gps": {"latitude": 55.7, "longitude": 13.19, "altitude": 10.0, "horizontal_accuracy_m": 5.0, "vertical_accuracy_m": 5.0},
            "heading": {"degrees": 10.0, "accuracy_deg": 5.0},
            "gravity": {"x": 0.0, "y": 1.0, "z": 0.0, "accuracy_deg": 2.0},
            "capture_time": "2026-12-13T10:00:00Z",
            "condition": "night",
        })
    }

    fn accepted(v: &serde_json::Value) -> bool {
        let bytes = serde_json::to_vec(v).unwrap();
        crate::sensor::RequestMetadata::from_json_bytes(&bytes, 1 << 16).is_ok_and(|m| crate::sensor::validate(&m).is_ok())
    }

    /// Each documented bound is accepted and a value just past it refused; each required field
    /// is required, unknown fields are refused and the camera models are the documented ones.
    #[test]
    fn documented_request_constraints_are_the_validators() {
        let doc: serde_json::Value = serde_json::from_str(&document().unwrap()).unwrap();
        let schemas = &doc["components"]["schemas"];
        let base = full_metadata();
        assert!(accepted(&base));
        let mut bounds = 0;
        for (msg, key) in [("Camera", "camera"), ("Gps", "gps"), ("Heading", "heading"), ("Gravity", "gravity")] {
            for (field, p) in schemas[msg]["properties"].as_object().unwrap() {
                let integer = p["type"] == "integer";
                let step = |b: f64| if integer { 1.0 } else { (b.abs() * 1e-9).max(1e-9) };
                let set = |x: f64| {
                    let mut v = base.clone();
                    v[key][field] = if integer { json!(x as i64) } else { json!(x) };
                    v
                };
                if let Some(lo) = p["minimum"].as_f64() {
                    assert!(accepted(&set(lo)), "{msg}.{field} = {lo} (minimum) refused");
                    assert!(!accepted(&set(lo - step(lo))), "{msg}.{field} below {lo} accepted");
                    bounds += 1;
                }
                if let Some(lo) = p["exclusiveMinimum"].as_f64() {
                    assert!(!accepted(&set(lo)), "{msg}.{field} = {lo} (exclusive minimum) accepted");
                    assert!(accepted(&set(lo + step(lo))), "{msg}.{field} just above {lo} refused");
                    bounds += 1;
                }
                if let Some(hi) = p["maximum"].as_f64() {
                    assert!(accepted(&set(hi)), "{msg}.{field} = {hi} (maximum) refused");
                    assert!(!accepted(&set(hi + step(hi))), "{msg}.{field} above {hi} accepted");
                    bounds += 1;
                }
            }
            for field in schemas[msg]["required"].as_array().unwrap() {
                let mut v = base.clone();
                v[key].as_object_mut().unwrap().remove(field.as_str().unwrap());
                assert!(!accepted(&v), "{msg} without {field} accepted");
            }
            assert_eq!(schemas[msg]["additionalProperties"], false, "{msg}");
            let mut v = base.clone();
            v[key]["unknown_field"] = json!(1);
            assert!(!accepted(&v), "{msg} with an unknown field accepted");
        }
        assert!(bounds >= 15, "only {bounds} bounds checked");
        let models = schemas["Camera"]["properties"]["model"]["enum"].as_array().unwrap();
        for m in models {
            let n = CameraModel::from_name(m.as_str().unwrap()).unwrap().num_params();
            let mut v = base.clone();
            v["camera"]["model"] = m.clone();
            v["camera"]["params"] = json!(vec![500.0; n]);
            assert!(accepted(&v), "camera model {m} refused");
        }
        assert_eq!(models.len(), CameraModel::ALL.len());
        for meta in ["LocalizeRequest", "RequestMetadata"] {
            assert_eq!(schemas[meta]["additionalProperties"], false, "{meta}");
        }
        let mut v = base.clone();
        v["unknown_field"] = json!(1);
        assert!(!accepted(&v), "metadata with an unknown field accepted");
        let mut v = base.clone();
        v["capture_time"] = json!("yesterday");
        assert!(!accepted(&v), "a capture_time that is no date-time accepted");
    }

    use crate::localizer::{Accuracy, GeoPose, InlierStats, LocalizeResult, Reason, RetrievalInfo, Rigid, Status};
    use crate::sensor::request::{CameraMeta, GpsMeta, GravityMeta, HeadingMeta};
    use crate::sensor::RequestMetadata;

    /// Every key of `v` is a proto field's json_name and every proto field appears in `v`
    /// (a fully populated value), recursively through message-typed fields.
    fn same_names(v: &serde_json::Value, msg: &str, msgs: &BTreeMap<String, DescriptorProto>, skip: &[&str], path: &str) {
        let m = &msgs[msg];
        let obj = v.as_object().unwrap_or_else(|| panic!("{path}: not an object: {v}"));
        let fields: Vec<&FieldDescriptorProto> = m.field.iter().filter(|f| !skip.contains(&f.name())).collect();
        for k in obj.keys() {
            assert!(fields.iter().any(|f| f.json_name() == k), "{path}.{k}: in the JSON but not in proto {msg}");
        }
        for f in fields {
            let child = obj.get(f.json_name()).unwrap_or_else(|| panic!("{path}.{}: in proto {msg} but not in the JSON", f.json_name()));
            let t = short_type(f.type_name());
            let is_map = msgs.get(&t).is_some_and(|e| e.options.as_ref().is_some_and(|o| o.map_entry()));
            if f.r#type() == PType::Message && !is_map {
                let p = format!("{path}.{}", f.json_name());
                match child {
                    serde_json::Value::Array(items) => items.iter().for_each(|i| same_names(i, &t, msgs, &[], &p)),
                    one => same_names(one, &t, msgs, &[], &p),
                }
            }
        }
    }

    #[test]
    fn http_json_names_are_the_proto_json_names() {
        let fds = descriptor_set().unwrap();
        let msgs = messages(&fds);
        let rigid = Rigid { rotation_wxyz: [1.0, 0.0, 0.0, 0.0], translation: [1.0, 2.0, 3.0] };
        let result = LocalizeResult {
            status: Status::NotLocalized,
            reason: Some(Reason::LowConfidence),
            map: "lund".into(),
            map_version: "abc".into(),
            map_generation: 3,
            matcher: "lighterglue".into(),
            cam_from_world: Some(rigid),
            world_from_cam: Some(rigid),
            geo: Some(GeoPose { latitude: 1.0, longitude: 2.0, altitude: 3.0, heading_deg: 4.0, pitch_deg: 5.0, roll_deg: 6.0 }),
            accuracy: Some(Accuracy { horizontal_m: 1.0, vertical_m: 2.0, heading_deg: 3.0 }),
            inliers: InlierStats::default(),
            retrieval: RetrievalInfo::default(),
            timing_ms: [("total".to_string(), 1.0)].into_iter().collect(),
            capture_time: Some("2026-12-13T10:00:00Z".into()),
            candidate: None,
            fused: Some(crate::localizer::FusedPose {
                status: Status::Localized,
                reason: Some(Reason::TrackingLimited),
                cam_from_world: Some(rigid),
                world_from_cam: Some(rigid),
                geo: Some(GeoPose { latitude: 1.0, longitude: 2.0, altitude: 3.0, heading_deg: 4.0, pitch_deg: 5.0, roll_deg: 6.0 }),
                accuracy: Some(Accuracy { horizontal_m: 1.0, vertical_m: 2.0, heading_deg: 3.0 }),
                map_from_odom: Some(rigid),
                map_from_odom_covariance: vec![0.0; 36],
                frames_used: 2,
                num_inliers: 80,
                agreed: Some(true),
                solve_ms: 1.0,
            }),
            fusion_state: Some("v1.x.y".into()),
        };
        same_names(&serde_json::to_value(&result).unwrap(), "LocalizeResult", &msgs, &[], "result");
        let meta = RequestMetadata {
            map: Some("lund".into()),
            camera: Some(CameraMeta { model: "PINHOLE".into(), width: 4, height: 3, params: vec![1.0, 1.0, 2.0, 1.5] }),
            gps: Some(GpsMeta { latitude: 1.0, longitude: 2.0, altitude: Some(3.0), horizontal_accuracy_m: Some(4.0), vertical_accuracy_m: Some(5.0) }),
            heading: Some(HeadingMeta { degrees: 1.0, accuracy_deg: Some(2.0) }),
            gravity: Some(GravityMeta { x: 0.0, y: 1.0, z: 0.0, accuracy_deg: Some(1.0) }),
            capture_time: Some("2026-12-13T10:00:00Z".into()),
            condition: Some("night".into()),
            matcher: Some("auto".into()),
            query_long_side: Some(1024),
            odometry: Some(crate::sensor::request::OdometryMeta {
                convention: "ARKIT".into(),
                rotation_wxyz: vec![1.0, 0.0, 0.0, 0.0],
                translation: vec![0.0; 3],
                session_id: Some("s".into()),
                tracking_state: Some("NORMAL".into()),
                timestamp_s: Some(1.0),
            }),
            fusion_state: Some("v1.x.y".into()),
        };
        same_names(&serde_json::to_value(&meta).unwrap(), "LocalizeRequest", &msgs, &["image"], "metadata");
        let map = crate::server::MapInfo {
            id: "lund".into(),
            name: "Lund".into(),
            version: "v".into(),
            origin: crate::server::GeoPoint { latitude: 1.0, longitude: 2.0, altitude: 3.0 },
            num_images: 1,
            num_points: 2,
            coverage_center: crate::server::GeoPoint { latitude: 1.0, longitude: 2.0, altitude: 3.0 },
            coverage_radius_m: 9.0,
        };
        let failure = crate::server::reload::ReloadFailure { error: "e".into(), kept_generation: 1, at_unix_s: 2.0 };
        same_names(&serde_json::json!({"maps": [map], "last_reload_failure": failure}), "ListMapsResponse", &msgs, &[], "maps");
        let cov = crate::server::http::CoverageResponse { covered: true, map_ids: vec!["lund".into()] };
        same_names(&serde_json::to_value(&cov).unwrap(), "CheckCoverageResponse", &msgs, &[], "coverage");
        // The JSON body's image field is the proto's `image` under its json_name.
        let img = msgs["LocalizeRequest"].field.iter().find(|f| f.name() == "image").unwrap();
        assert_eq!(img.json_name(), crate::server::convert::IMAGE_BASE64_FIELD);
    }
}
