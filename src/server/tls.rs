//! Optional direct TLS (rustls with the ring provider) for deployments without an ingress.
//! With `tls_cert` and `tls_key` set, both listeners speak TLS only; ALPN offers `h2` (gRPC,
//! HTTP/2) and `http/1.1`.
//!
//! Handshakes run in their own tasks, bounded in number and time, so a client that opens a
//! socket and never finishes its handshake holds neither the accept loop nor memory for long.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch, Semaphore};
use tokio_rustls::rustls;
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;

use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};

/// A handshake not done in this time is dropped.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Handshakes in progress at once; beyond it new connections are closed at once.
pub const MAX_PENDING_HANDSHAKES: usize = 1024;

/// The PEM files of the server's certificate chain and private key.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    // `err`, not `source`: the message already says it, so error chains do not repeat it.
    #[error("cannot read the TLS certificate file {path}: {err}")]
    ReadCert { path: String, err: std::io::Error },
    #[error("cannot read the TLS key file {path}: {err}")]
    ReadKey { path: String, err: std::io::Error },
    #[error("the TLS certificate file {path} holds no certificate: {problem} (expected PEM `-----BEGIN CERTIFICATE-----` blocks, leaf first)")]
    BadCert { path: String, problem: String },
    #[error("the TLS key file {path} holds no private key: {problem} (expected one PEM PKCS#8, PKCS#1 or SEC1 private key)")]
    BadKey { path: String, problem: String },
    #[error("the TLS key {key} does not match the certificate {cert}: {problem}")]
    Mismatch { cert: String, key: String, problem: String },
}

fn certificates(path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let shown = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|err| TlsError::ReadCert { path: shown.clone(), err })?;
    let certs = CertificateDer::pem_slice_iter(&bytes)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| TlsError::BadCert { path: shown.clone(), problem: e.to_string() })?;
    if certs.is_empty() {
        return Err(TlsError::BadCert { path: shown, problem: "no PEM certificate block".into() });
    }
    Ok(certs)
}

fn private_key(path: &Path) -> Result<PrivateKeyDer<'static>, TlsError> {
    let shown = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|err| TlsError::ReadKey { path: shown.clone(), err })?;
    PrivateKeyDer::from_pem_slice(&bytes).map_err(|e| TlsError::BadKey { path: shown, problem: e.to_string() })
}

/// Reads and checks the PEM files: rustls verifies that the key is the certificate's.
pub fn server_config(files: &TlsFiles) -> Result<Arc<rustls::ServerConfig>, TlsError> {
    let certs = certificates(&files.cert)?;
    let key = private_key(&files.key)?;
    // ring rather than aws-lc-rs: no cmake/C build; its cost is no post-quantum key exchange
    // (rustls 0.23.48 deprecates it for that reason alone).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mismatch = |e: rustls::Error| TlsError::Mismatch {
        cert: files.cert.display().to_string(),
        key: files.key.display().to_string(),
        problem: e.to_string(),
    };
    let mut cfg = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(mismatch)?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(mismatch)?;
    cfg.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(Arc::new(cfg))
}

/// A listener of finished TLS connections, for `axum::serve`. It stops accepting (and closes
/// the socket, so new connections are refused) when `shutdown` turns true.
pub struct TlsListener {
    rx: mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)>,
    local: SocketAddr,
}

impl TlsListener {
    pub fn new(tcp: TcpListener, cfg: Arc<rustls::ServerConfig>, mut shutdown: watch::Receiver<bool>) -> std::io::Result<Self> {
        let local = tcp.local_addr()?;
        let (tx, rx) = mpsc::channel(64);
        let acceptor = TlsAcceptor::from(cfg);
        let pending = Arc::new(Semaphore::new(MAX_PENDING_HANDSHAKES));
        tokio::spawn(async move {
            loop {
                let accepted = tokio::select! {
                    a = tcp.accept() => a,
                    _ = shutdown.wait_for(|s| *s) => break,
                };
                let (stream, peer) = match accepted {
                    Ok(a) => a,
                    Err(e) => {
                        // EMFILE and the like: back off instead of spinning.
                        tracing::warn!(error = %e, "TLS listener: accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let Ok(permit) = pending.clone().try_acquire_owned() else {
                    tracing::warn!(%peer, "TLS listener: too many handshakes in progress; closing the connection");
                    continue;
                };
                // Nagle + delayed ACK would add up to 40 ms to small HTTP/2 frames.
                let _ = stream.set_nodelay(true);
                let (acceptor, tx) = (acceptor.clone(), tx.clone());
                tokio::spawn(async move {
                    let _permit = permit;
                    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(stream)).await {
                        Ok(Ok(tls)) => {
                            let _ = tx.send((tls, peer)).await;
                        }
                        Ok(Err(e)) => tracing::info!(%peer, error = %e, "TLS handshake failed"),
                        Err(_) => tracing::info!(%peer, "TLS handshake timed out"),
                    }
                });
            }
        });
        Ok(Self { rx, local })
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(c) => c,
            // The accept loop has stopped (shutdown): no more connections.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

/// Plain TCP with `TCP_NODELAY` (Nagle + delayed ACK would add up to 40 ms to small HTTP/2
/// frames); a local type so that both listeners record the peer address the same way.
pub struct PlainListener(pub TcpListener);

impl axum::serve::Listener for PlainListener {
    type Io = TcpStream;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let (stream, peer) = axum::serve::Listener::accept(&mut self.0).await;
        let _ = stream.set_nodelay(true);
        (stream, peer)
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        self.0.local_addr()
    }
}
