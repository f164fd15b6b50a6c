//! `sensloc healthcheck`: GET a health URL and exit 0 on a 2xx answer, non-zero otherwise.
//! The slim container image has no curl, so the Dockerfile's HEALTHCHECK runs this instead.

use std::time::Duration;

/// Why a health check failed; each is a non-zero exit.
#[derive(Debug, thiserror::Error)]
pub enum HealthcheckError {
    #[error("invalid --url {url:?}: {problem} (allowed: an http:// URL such as http://127.0.0.1:8080/healthz)")]
    Url { url: String, problem: String },
    #[error("invalid --timeout-s {0}: allowed a finite number of seconds in (0, 300]")]
    Timeout(f64),
    #[error("{url}: no answer within {seconds} s")]
    TimedOut { url: String, seconds: f64 },
    #[error("{url}: request failed: {message}")]
    Request { url: String, message: String },
    #[error("{url}: unhealthy, HTTP {status}: {body}")]
    Unhealthy { url: String, status: u16, body: String },
}

#[derive(clap::Args, Debug)]
pub struct HealthcheckArgs {
    /// URL to GET; any 2xx answer is healthy (`/readyz` also checks that the maps are loaded).
    #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
    pub url: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
}

pub fn run(args: HealthcheckArgs) -> anyhow::Result<()> {
    match check(&args.url, args.timeout_s) {
        Ok(status) => {
            println!("healthy: HTTP {status}");
            Ok(())
        }
        Err(e) => {
            // One line and exit 1, without anyhow's backtrace: Docker keeps the check's output
            // in `docker inspect`, where a stack trace would only bury the reason.
            eprintln!("unhealthy: {e}");
            std::process::exit(1)
        }
    }
}

/// GETs `url`; Ok(status) on a 2xx answer within `timeout_s`.
pub fn check(url: &str, timeout_s: f64) -> Result<u16, HealthcheckError> {
    if !(timeout_s.is_finite() && timeout_s > 0.0 && timeout_s <= 300.0) {
        return Err(HealthcheckError::Timeout(timeout_s));
    }
    let parsed = reqwest::Url::parse(url).map_err(|e| HealthcheckError::Url { url: url.into(), problem: e.to_string() })?;
    if parsed.scheme() != "http" {
        // The client is built without TLS: the check runs inside the pod/container on loopback.
        return Err(HealthcheckError::Url { url: url.into(), problem: format!("scheme `{}`", parsed.scheme()) });
    }
    let timeout = Duration::from_secs_f64(timeout_s);
    let failed = |message: String| HealthcheckError::Request { url: url.into(), message };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| failed(e.to_string()))?;
    rt.block_on(async {
        let client = reqwest::Client::builder().timeout(timeout).build().map_err(|e| failed(e.to_string()))?;
        let resp = client.get(parsed).send().await.map_err(|e| {
            if e.is_timeout() {
                HealthcheckError::TimedOut { url: url.into(), seconds: timeout_s }
            } else {
                failed(error_chain(&e))
            }
        })?;
        let status = resp.status();
        if status.is_success() {
            return Ok(status.as_u16());
        }
        let body = resp.text().await.unwrap_or_default();
        let body: String = body.chars().take(300).collect();
        Err(HealthcheckError::Unhealthy { url: url.into(), status: status.as_u16(), body })
    })
}

/// reqwest's top-level message is terse ("error sending request"); the sources say why.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::net::TcpListener;

    /// A one-shot HTTP server on a loopback port that answers with `status` (or never answers).
    fn serve_once(status: Option<&'static str>) -> (String, std::thread::JoinHandle<()>) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/healthz", l.local_addr().unwrap());
        let h = std::thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            let mut buf = [0u8; 2048];
            let _ = s.read(&mut buf);
            match status {
                Some(st) => {
                    let body = "{\"status\":\"x\"}";
                    let _ = write!(s, "HTTP/1.1 {st}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}", body.len());
                }
                None => std::thread::sleep(Duration::from_millis(1500)),
            }
        });
        (url, h)
    }

    #[test]
    fn ok_on_200() {
        let (url, h) = serve_once(Some("200 OK"));
        assert_eq!(check(&url, 5.0).unwrap(), 200);
        h.join().unwrap();
    }

    #[test]
    fn fails_on_503_with_body() {
        let (url, h) = serve_once(Some("503 Service Unavailable"));
        match check(&url, 5.0) {
            Err(HealthcheckError::Unhealthy { status: 503, body, .. }) => assert!(body.contains("status")),
            other => panic!("expected Unhealthy 503, got {other:?}"),
        }
        h.join().unwrap();
    }

    #[test]
    fn fails_when_nothing_listens() {
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let err = check(&format!("http://127.0.0.1:{port}/healthz"), 2.0).unwrap_err();
        assert!(matches!(err, HealthcheckError::Request { .. }), "{err}");
    }

    #[test]
    fn times_out_on_a_silent_server() {
        let (url, h) = serve_once(None);
        let t = std::time::Instant::now();
        let err = check(&url, 0.3).unwrap_err();
        assert!(matches!(err, HealthcheckError::TimedOut { .. }), "{err}");
        assert!(t.elapsed() < Duration::from_millis(1200));
        h.join().unwrap();
    }

    #[test]
    fn rejects_bad_arguments() {
        assert!(matches!(check("127.0.0.1:8080/healthz", 1.0), Err(HealthcheckError::Url { .. })));
        assert!(matches!(check("https://127.0.0.1:8080/healthz", 1.0), Err(HealthcheckError::Url { .. })));
        assert!(matches!(check("http://127.0.0.1:8080/healthz", 0.0), Err(HealthcheckError::Timeout(_))));
        assert!(matches!(check("http://127.0.0.1:8080/healthz", f64::NAN), Err(HealthcheckError::Timeout(_))));
    }
}
