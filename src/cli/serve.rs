//! `sensloc serve`: load every map bundle below `--maps`, warm up, serve HTTP and gRPC until
//! SIGTERM/SIGINT, then drain in-flight requests (bounded by `--drain-timeout-s`) and exit 0.
//! SIGHUP reloads the maps (as `POST /v1/admin/maps/reload` does): the new set is loaded and
//! checked beside the serving one and swapped in only if every bundle passes.

use std::time::Duration;

use anyhow::Context as _;

use crate::server::{self, Loader, ServeSettings, ServerConfig};

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub settings: ServeSettings,
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let cfg = args.settings.resolve()?;
    let drain = cfg.drain_timeout;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the tokio runtime")?;
    let result = rt.block_on(serve(cfg));
    // Localizations still running on the blocking pool after a forced drain are not waited for.
    rt.shutdown_timeout(drain.min(Duration::from_secs(5)));
    result
}

/// The production loader: every bundle below the maps directory.
pub fn localizer_loader(cfg: &ServerConfig) -> Loader {
    let (dir, localizer) = (cfg.maps_dir.clone(), cfg.localizer.clone());
    Box::new(move || server::engine::localizer_engine(&dir, localizer.clone()))
}

async fn serve(cfg: ServerConfig) -> anyhow::Result<()> {
    tracing::info!(simd = %crate::matching::simd::isa().describe(), cap = crate::matching::simd::cap().name(), "matcher kernels");
    if cfg.api_keys.is_enabled() {
        tracing::info!(keys = ?cfg.api_keys.names(), "API keys required on /v1");
    } else {
        tracing::warn!("no --api-keys-file: authentication is off");
    }
    let rl = &cfg.rate_limit;
    if rl.is_on() {
        tracing::info!(per_s = rl.per_s, burst = rl.burst, per_address = rl.per_address, "rate limit on");
    }
    if let Some(t) = &cfg.tls {
        tracing::info!(cert = %t.cert.display(), "TLS on both listeners");
    }
    if !cfg.cors_allowed_origins.is_empty() {
        tracing::info!(origins = ?cfg.cors_allowed_origins, "CORS on");
    }
    if cfg.admin_keys.is_enabled() {
        tracing::info!(keys = ?cfg.admin_keys.names(), "admin API on /v1/admin (admin keys)");
    } else {
        tracing::info!("no --admin-keys-file: the admin API is disabled (reload maps with SIGHUP)");
    }
    // Before loading, so that a SIGHUP during start-up does not kill the process (its default).
    let mut hangup = reload_signal();
    let loader = localizer_loader(&cfg);
    let srv = server::start(cfg, loader).await?;
    // One machine-readable line per milestone on stdout, for scripts and tests.
    println!("sensloc listening http={} grpc={}", srv.http_addr, srv.grpc_addr);
    let signal = shutdown_signal();
    tokio::pin!(signal);
    tokio::select! {
        r = srv.wait_ready(Duration::MAX) => {
            if let Err(e) = r {
                srv.shutdown().await;
                return Err(e);
            }
            println!("sensloc ready");
        }
        s = &mut signal => {
            tracing::info!(signal = s, "signal before ready; shutting down");
            srv.shutdown().await;
            return Ok(());
        }
    }
    let s = loop {
        tokio::select! {
            s = &mut signal => break s,
            Some(()) = hangup.recv() => {
                match srv.core.reload_maps().await {
                    Ok(r) => println!("sensloc reloaded generation={}", r.generation),
                    Err(e) => {
                        tracing::error!(error = %e.message, "SIGHUP reload failed");
                        println!("sensloc reload failed");
                    }
                }
            }
        }
    };
    tracing::info!(signal = s, "draining");
    let report = srv.shutdown().await;
    if report.drained {
        tracing::info!(seconds = report.seconds, "drained; bye");
        println!("sensloc stopped drained=true");
        Ok(())
    } else {
        println!("sensloc stopped drained=false");
        anyhow::bail!("drain timeout: some requests were cut off after {:.1} s", report.seconds)
    }
}

/// One item per SIGHUP; never yields where there is no SIGHUP.
fn reload_signal() -> tokio::sync::mpsc::Receiver<()> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::hangup()) {
            Ok(mut hup) => {
                tokio::spawn(async move {
                    while hup.recv().await.is_some() {
                        // A reload already queued covers this signal too.
                        let _ = tx.try_send(());
                    }
                });
            }
            Err(e) => tracing::warn!(error = %e, "cannot listen for SIGHUP; use POST /v1/admin/maps/reload"),
        }
    }
    #[cfg(not(unix))]
    drop(tx);
    rx
}

/// SIGTERM (orchestrators) or SIGINT (Ctrl-C); its name.
async fn shutdown_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = tokio::signal::ctrl_c() => "SIGINT",
            },
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
                "SIGINT"
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "SIGINT"
    }
}
