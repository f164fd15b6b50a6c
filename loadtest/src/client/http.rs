//! Multipart `POST /v1/localize` (or a map-addressed path) over HTTP/1.1 keep-alive connections.

use std::collections::BTreeMap;

use futures_util::future::BoxFuture;
use sensloc::client::MULTIPART_BOUNDARY;

use super::{Outcome, Sender, StatusClass, Workload};

pub struct HttpSender {
    client: reqwest::Client,
    url: reqwest::Url,
    content_type: String,
    workload: Workload,
}

impl HttpSender {
    pub fn new(url: &str, workload: Workload, max_outstanding: usize) -> anyhow::Result<Self> {
        let client = reqwest::Client::builder().tcp_nodelay(true).pool_max_idle_per_host(max_outstanding).build()?;
        Ok(Self {
            client,
            url: url.parse()?,
            content_type: format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}"),
            workload,
        })
    }
}

/// The localizer's `timing_ms` from a JSON answer.
pub fn stages_from_json(body: &[u8]) -> BTreeMap<String, f64> {
    let v: serde_json::Value = serde_json::from_slice(body).unwrap_or_default();
    v["timing_ms"]
        .as_object()
        .map(|m| m.iter().filter_map(|(k, v)| v.as_f64().map(|x| (k.clone(), x))).collect())
        .unwrap_or_default()
}

impl Sender for HttpSender {
    fn send(&self, i: u64) -> BoxFuture<'static, Outcome> {
        let body = self.workload.multipart[(i % self.workload.multipart.len() as u64) as usize].clone();
        let req = self.client.post(self.url.clone()).header("content-type", &self.content_type).body(body);
        Box::pin(async move {
            let resp = match req.send().await {
                Ok(r) => r,
                Err(_) => return Outcome::of(StatusClass::Transport),
            };
            let class = StatusClass::from_http(resp.status().as_u16());
            let header = |name: &str| resp.headers().get(name).and_then(|v| v.to_str().ok()).map(str::to_owned);
            let retry_after = super::retry_after_from(header("retry-after-ms").as_deref(), header("retry-after").as_deref());
            // The body is always read, so that the connection goes back to the pool.
            match resp.bytes().await {
                Ok(b) if class == StatusClass::Ok => Outcome { stages_ms: stages_from_json(&b), ..Outcome::of(class) },
                Ok(_) if class == StatusClass::Rejected => Outcome::rejected(retry_after),
                Ok(_) => Outcome::of(class),
                Err(_) => Outcome::of(StatusClass::Transport),
            }
        })
    }
}
