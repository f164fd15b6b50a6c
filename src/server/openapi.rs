//! `GET /openapi.json` (utoipa) and `GET /docs`.
//!
//! The component schemas are generated from the proto's file descriptor set with its
//! `json_name`s, so the documented HTTP JSON is by construction the proto's JSON mapping, and a
//! test checks that the server's actual JSON has exactly those names. `/docs` is a small
//! self-contained page (no CDN, no assets fetched at build time) that renders the document.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type as PType};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorSet};
use utoipa::openapi::path::{HttpMethod, OperationBuilder, ParameterBuilder, ParameterIn};
use utoipa::openapi::request_body::RequestBodyBuilder;
use utoipa::openapi::schema::{ArrayBuilder, KnownFormat, ObjectBuilder, SchemaFormat, Type};
use utoipa::openapi::{
    ComponentsBuilder, ContentBuilder, InfoBuilder, OpenApiBuilder, PathItem, PathsBuilder, Ref, RefOr, Required,
    ResponseBuilder, Schema,
};

use super::error::{ErrorBody, ErrorDetail};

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
        // proto3 JSON writes 64-bit integers as strings.
        PType::Int64 | PType::Uint64 | PType::Sint64 | PType::Fixed64 | PType::Sfixed64 => {
            o.schema_type(Type::String).format(Some(SchemaFormat::KnownFormat(KnownFormat::Int64)))
        }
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

fn json_ref(name: &str) -> utoipa::openapi::Content {
    ContentBuilder::new().schema(Some(Ref::from_schema_name(name))).build()
}

fn ok(description: &str, schema: &str) -> utoipa::openapi::Response {
    ResponseBuilder::new().description(description).content("application/json", json_ref(schema)).build()
}

fn err(description: &str) -> utoipa::openapi::Response {
    ResponseBuilder::new().description(description).content("application/json", json_ref("ErrorBody")).build()
}

fn localize_operation(id: &str, summary: &str) -> OperationBuilder {
    let multipart = ObjectBuilder::new()
        .schema_type(Type::Object)
        .property(
            "image",
            ObjectBuilder::new().schema_type(Type::String).format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary))),
        )
        .required("image")
        .property("metadata", Ref::from_schema_name("RequestMetadata"));
    OperationBuilder::new()
        .operation_id(Some(id))
        .tag("localization")
        .summary(Some(summary))
        .request_body(Some(
            RequestBodyBuilder::new()
                .required(Some(Required::True))
                .content("multipart/form-data", ContentBuilder::new().schema(Some(multipart)).build())
                .content("application/json", json_ref("LocalizeRequest"))
                .build(),
        ))
        .response("200", ok("LOCALIZED or NOT_LOCALIZED (with a reason)", "LocalizeResult"))
        .response("400", err("malformed body: bad JSON, wrong type, missing image part"))
        .response("401", err("missing or invalid API key"))
        .response("404", err("unknown map"))
        .response("413", err("body, metadata or image pixels over the limit"))
        .response("415", err("neither multipart/form-data nor application/json"))
        .response("422", err("a value out of range (latitude, NaN, zero gravity, camera params...)"))
        .response("429", err("overloaded or over the caller's rate limit; see Retry-After"))
        .response("503", err("not ready or shutting down"))
        .response("504", err("deadline exceeded (x-request-timeout-ms or the 10 s default)"))
}

fn query(name: &str, required: bool, description: &str) -> utoipa::openapi::path::Parameter {
    ParameterBuilder::new()
        .name(name)
        .parameter_in(ParameterIn::Query)
        .required(if required { Required::True } else { Required::False })
        .description(Some(description))
        .schema(Some(ObjectBuilder::new().schema_type(Type::Number)))
        .build()
}

/// The `{id}` path parameter: a map id (`sensloc map build --id`).
fn map_id() -> utoipa::openapi::path::Parameter {
    ParameterBuilder::new()
        .name("id")
        .parameter_in(ParameterIn::Path)
        .required(Required::True)
        .description(Some("a map id, as GET /v1/maps lists them"))
        .schema(Some(ObjectBuilder::new().schema_type(Type::String).pattern(Some("^[a-z0-9_-]{1,64}$"))))
        .build()
}

fn build() -> Result<String, Box<dyn std::error::Error>> {
    let fds = descriptor_set()?;
    let msgs = messages(&fds);
    let mut components = ComponentsBuilder::new().schema_from::<ErrorBody>().schema_from::<ErrorDetail>();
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
    let open = |summary: &str, id: &str| OperationBuilder::new().operation_id(Some(id)).tag("operations").summary(Some(summary));
    let paths = PathsBuilder::new()
        .path("/v1/localize", PathItem::new(HttpMethod::Post, localize_operation("localize", "Localize one frame")))
        .path(
            "/v1/maps/{id}/localize",
            PathItem::new(
                HttpMethod::Post,
                localize_operation("localize_in_map", "Localize one frame in the given map").parameter(map_id()),
            ),
        )
        .path(
            "/v1/maps",
            PathItem::new(
                HttpMethod::Get,
                OperationBuilder::new().operation_id(Some("list_maps")).tag("maps").response("200", ok("the loaded maps", "ListMapsResponse")),
            ),
        )
        .path(
            "/v1/maps/{id}",
            PathItem::new(
                HttpMethod::Get,
                OperationBuilder::new()
                    .operation_id(Some("get_map"))
                    .tag("maps")
                    .parameter(map_id())
                    .response("200", ok("one map", "MapInfo"))
                    .response("404", err("unknown map")),
            ),
        )
        .path(
            "/v1/coverage",
            PathItem::new(
                HttpMethod::Get,
                OperationBuilder::new()
                    .operation_id(Some("check_coverage"))
                    .tag("maps")
                    .parameter(query("lat", true, "latitude, degrees"))
                    .parameter(query("lon", true, "longitude, degrees"))
                    .parameter(query("radius_m", false, "circle radius in metres (default 0)"))
                    .response("200", ok("maps whose coverage intersects the circle", "CheckCoverageResponse"))
                    .response("422", err("coordinates out of range")),
            ),
        )
        .path(
            "/v1/admin/maps/reload",
            PathItem::new(
                HttpMethod::Post,
                OperationBuilder::new()
                    .operation_id(Some("reload_maps"))
                    .tag("admin")
                    .summary(Some("Hot reload: load and verify every bundle beside the serving set, then swap atomically (admin key)"))
                    .response("200", ResponseBuilder::new().description("swapped: {generation, previous_generation, maps: [{id, version}], seconds}").build())
                    .response("401", err("no or unknown key"))
                    .response("403", err("a user key, or the admin API is disabled"))
                    .response("422", err("a bundle failed its checks; the serving set is unchanged")),
            ),
        )
        .path("/healthz", PathItem::new(HttpMethod::Get, open("Liveness; ?deep=1 runs one real inference", "healthz").response("200", ResponseBuilder::new().description("alive").build())))
        .path("/readyz", PathItem::new(HttpMethod::Get, open("Readiness: maps loaded and warm-up done", "readyz").response("200", ResponseBuilder::new().description("ready").build()).response("503", ResponseBuilder::new().description("loading, warming up, failed or draining").build())))
        .path("/metrics", PathItem::new(HttpMethod::Get, open("Prometheus metrics", "metrics").response("200", ResponseBuilder::new().description("text exposition format").build())));
    let doc = OpenApiBuilder::new()
        .info(
            InfoBuilder::new()
                .title("sensloc")
                .version(env!("CARGO_PKG_VERSION"))
                .description(Some(
                    "Visual localization with mobile sensor priors. Send `Authorization: Bearer <key>` or \
                     `x-api-key: <key>` when the server has API keys. JSON field names are the proto's JSON mapping.",
                ))
                .build(),
        )
        .paths(paths.build())
        .components(Some(components.build()))
        .build();
    Ok(doc.to_pretty_json()?)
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
        for p in ["/v1/localize", "/v1/maps/{id}/localize", "/v1/maps", "/v1/coverage", "/v1/admin/maps/reload", "/readyz", "/metrics"] {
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
            cam_from_world: Some(rigid),
            world_from_cam: Some(rigid),
            geo: Some(GeoPose { latitude: 1.0, longitude: 2.0, altitude: 3.0, heading_deg: 4.0, pitch_deg: 5.0, roll_deg: 6.0 }),
            accuracy: Some(Accuracy { horizontal_m: 1.0, vertical_m: 2.0, heading_deg: 3.0 }),
            inliers: InlierStats::default(),
            retrieval: RetrievalInfo::default(),
            timing_ms: [("total".to_string(), 1.0)].into_iter().collect(),
            capture_time: Some("2026-12-13T10:00:00Z".into()),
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
        same_names(&serde_json::json!({"maps": [map]}), "ListMapsResponse", &msgs, &[], "maps");
        let cov = crate::server::http::CoverageResponse { covered: true, map_ids: vec!["lund".into()] };
        same_names(&serde_json::to_value(&cov).unwrap(), "CheckCoverageResponse", &msgs, &[], "coverage");
        // The JSON body's image field is the proto's `image` under its json_name.
        let img = msgs["LocalizeRequest"].field.iter().find(|f| f.name() == "image").unwrap();
        assert_eq!(img.json_name(), crate::server::convert::IMAGE_BASE64_FIELD);
    }
}
