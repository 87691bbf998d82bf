//! The browser page (docs/CONTRACT.md §7 `--web`): a small HTTP/1.1 server for the built page
//! (`web/dist`: HTML, the bundled JavaScript, CSS) and, on the same origin, the agent's
//! rosbridge WebSocket at [`ROSBRIDGE_PATH`]. The page is one more rosbridge client: an upgrade
//! of `/rosbridge` is handed to [`Bridge::serve_upgraded`], the handler every rosbridge client
//! gets, so clutch, scale, lease gating and watchdogs apply to it unchanged. With
//! `--web-tls CERT KEY` the same port speaks TLS, so a headset off localhost gets a secure
//! context (WebXR needs one) and the page's `wss://…/rosbridge` uses the same certificate.
//!
//! The cameras ride on the same origin too: `GET /cameras` lists them (JSON,
//! [`crate::camera::CameraInfo`]) and `/camera/{name}` is the WebSocket of one camera's frames,
//! its clock sync and draw reports ([`crate::camera::wire`]), under the same Origin check as
//! `/rosbridge`.
//!
//! The server only reads files below the assets directory: a request path is accepted only when
//! every segment is made of `[A-Za-z0-9._-]` and none is `..` or starts with a dot. Nothing is
//! fetched at run time (no CDN): the page's third-party JavaScript is bundled from npm at build
//! time (`npm ci && npm run build` in `web/`).
//!
//! Owns: the listener, the request parsing and the static responses.
//! Must never: serve a file outside the assets directory, block the runtime on disk I/O
//! (tokio::fs), or keep a connection whose request head is too large or too slow.

use std::net::SocketAddr;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::task::{JoinHandle, JoinSet};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::Role;

use teleop_protocol::camera::CameraName;

use crate::camera::CameraHub;
use crate::rosbridge::Bridge;

/// The path of the rosbridge WebSocket on the page's origin.
pub const ROSBRIDGE_PATH: &str = "/rosbridge";
/// The camera list (`GET`, JSON).
pub const CAMERAS_PATH: &str = "/cameras";
/// The prefix of a camera's WebSocket, `/camera/{name}`.
pub const CAMERA_PREFIX: &str = "/camera/";
/// Largest request head read, bytes.
pub const MAX_HEAD_BYTES: usize = 16 * 1024;
/// A request head must arrive within this long (also the keep-alive idle timeout).
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(10);
/// The command that builds the page, run from the repository root.
pub const BUILD_COMMAND: &str = "npm ci --prefix web && npm run build --prefix web";

/// `[web]` in the operator's TOML.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WebConfig {
    /// Address of the page and its `/rosbridge` WebSocket, e.g. `127.0.0.1:8080` (`--web`); off
    /// unless set.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bind: Option<SocketAddr>,
    /// Directory of the built page (default: `web/dist` of the source tree this agent was built
    /// from).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub assets_dir: Option<PathBuf>,
    /// PEM certificate chain for https/wss (`--web-tls CERT KEY`); with `tls_key`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for https/wss; with `tls_cert`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_key: Option<PathBuf>,
}

/// Validated `[web]`.
#[derive(Debug, Clone, PartialEq)]
pub struct WebSettings {
    /// Listen address.
    pub bind: SocketAddr,
    /// The built page.
    pub assets_dir: PathBuf,
    /// Certificate chain and key (PEM), for https.
    pub tls: Option<(PathBuf, PathBuf)>,
}

/// The built page's default location: `web/dist` next to the crate.
pub fn default_assets_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("web")
        .join("dist")
}

impl WebConfig {
    /// The settings, or `None` when the page is off; `Err((key, message))` when invalid.
    pub fn settings(&self) -> Result<Option<WebSettings>, (&'static str, String)> {
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((c.clone(), k.clone())),
            (None, None) => None,
            (Some(_), None) => return Err(("web.tls_key", "tls_cert needs tls_key".into())),
            (None, Some(_)) => return Err(("web.tls_cert", "tls_key needs tls_cert".into())),
        };
        let Some(bind) = self.bind else {
            if tls.is_some() || self.assets_dir.is_some() {
                return Err((
                    "web.bind",
                    "the page is off (no bind address) but other [web] keys are set".into(),
                ));
            }
            return Ok(None);
        };
        Ok(Some(WebSettings {
            bind,
            assets_dir: self.assets_dir.clone().unwrap_or_else(default_assets_dir),
            tls,
        }))
    }
}

/// Why the page's server cannot start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WebError {
    /// The page was not built.
    #[error(
        "the web page is not built ({missing} is missing); run `{BUILD_COMMAND}` in the repository, or set [web] assets_dir"
    )]
    NotBuilt {
        /// The missing file.
        missing: PathBuf,
    },
    /// The listen address cannot be bound.
    #[error("cannot listen on {addr} for the web page: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
    /// A TLS file cannot be read.
    #[error("--web-tls: cannot read {path}: {source}")]
    TlsRead {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The TLS files hold no usable certificate or key, or do not match.
    #[error("--web-tls: {0}")]
    Tls(String),
    /// The page needs the rosbridge server (it is the page's only link to the agent).
    #[error("--web needs the rosbridge server ([rosbridge] enabled = true)")]
    NoBridge,
}

/// A running page server. Dropping it stops it.
pub struct WebServer {
    addr: SocketAddr,
    tls: bool,
    task: JoinHandle<()>,
}

impl std::fmt::Debug for WebServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WebServer")
            .field("addr", &self.addr)
            .field("tls", &self.tls)
            .finish()
    }
}

impl Drop for WebServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

fn tls_acceptor(cert: &Path, key: &Path) -> Result<tokio_rustls::TlsAcceptor, WebError> {
    let read = |path: &Path| {
        std::fs::read(path).map_err(|source| WebError::TlsRead {
            path: path.to_owned(),
            source,
        })
    };
    let cert_pem = read(cert)?;
    let key_pem = read(key)?;
    let certs = rustls_pemfile::certs(&mut cert_pem.as_slice())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| WebError::Tls(format!("{}: {e}", cert.display())))?;
    if certs.is_empty() {
        return Err(WebError::Tls(format!(
            "{}: no PEM certificate",
            cert.display()
        )));
    }
    let key_der = rustls_pemfile::private_key(&mut key_pem.as_slice())
        .map_err(|e| WebError::Tls(format!("{}: {e}", key.display())))?
        .ok_or_else(|| WebError::Tls(format!("{}: no PEM private key", key.display())))?;
    // ring, not aws-lc: ring is the provider Zenoh's TLS transport already builds (aws-lc would
    // add a C and cmake build). rustls 0.23.48 deprecates it for lacking post-quantum key
    // exchange, which a page on the cell network does not need.
    #[allow(deprecated)]
    let provider = Arc::new(tokio_rustls::rustls::crypto::ring::default_provider());
    let config = tokio_rustls::rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| WebError::Tls(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(certs, key_der)
        .map_err(|e| WebError::Tls(e.to_string()))?;
    Ok(tokio_rustls::TlsAcceptor::from(Arc::new(config)))
}

/// Whether the built page is in `dir` (what [`WebServer::start`] checks first).
pub fn check_assets(dir: &Path) -> Result<(), WebError> {
    for file in ["index.html", "app.js"] {
        let p = dir.join(file);
        if !p.is_file() {
            return Err(WebError::NotBuilt { missing: p });
        }
    }
    Ok(())
}

/// Whether the TLS pair loads (what [`WebServer::start`] checks second).
pub fn check_tls(cert: &Path, key: &Path) -> Result<(), WebError> {
    tls_acceptor(cert, key).map(|_| ())
}

impl WebServer {
    /// Checks the built page, binds, and serves it with `bridge` on [`ROSBRIDGE_PATH`] (no
    /// cameras).
    pub async fn start(settings: &WebSettings, bridge: Bridge) -> Result<Self, WebError> {
        Self::start_with_cameras(settings, bridge, None).await
    }

    /// As [`WebServer::start`], with `cameras` on [`CAMERAS_PATH`] and `/camera/{name}`.
    pub async fn start_with_cameras(
        settings: &WebSettings,
        bridge: Bridge,
        cameras: Option<CameraHub>,
    ) -> Result<Self, WebError> {
        check_assets(&settings.assets_dir)?;
        let tls = match &settings.tls {
            Some((c, k)) => Some(tls_acceptor(c, k)?),
            None => None,
        };
        let listener = TcpListener::bind(settings.bind)
            .await
            .map_err(|source| WebError::Bind {
                addr: settings.bind,
                source,
            })?;
        let addr = listener.local_addr().map_err(|source| WebError::Bind {
            addr: settings.bind,
            source,
        })?;
        let scheme = if tls.is_some() { "https" } else { "http" };
        tracing::info!(%addr, "web page on {scheme}://{addr}/ (rosbridge on {ROSBRIDGE_PATH})");
        let has_tls = tls.is_some();
        let assets: Arc<Path> = Arc::from(settings.assets_dir.as_path());
        let task = tokio::spawn(accept_loop(listener, assets, bridge, cameras, tls));
        Ok(Self {
            addr,
            tls: has_tls,
            task,
        })
    }

    /// The bound address (useful with port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
}

async fn accept_loop(
    listener: TcpListener,
    assets: Arc<Path>,
    bridge: Bridge,
    cameras: Option<CameraHub>,
    tls: Option<tokio_rustls::TlsAcceptor>,
) {
    // Dropping the set (when this task is aborted) closes every connection.
    let mut conns = JoinSet::new();
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(x) => x,
                    Err(e) => {
                        tracing::warn!(error = %e, "web accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let _ = stream.set_nodelay(true);
                let (assets, tls) = (assets.clone(), tls.clone());
                let ends = Ends { bridge: bridge.clone(), cameras: cameras.clone() };
                conns.spawn(async move {
                    match tls {
                        Some(acceptor) => {
                            match tokio::time::timeout(HEAD_TIMEOUT, acceptor.accept(stream)).await {
                                Ok(Ok(s)) => serve_conn(s, peer, &assets, &ends).await,
                                Ok(Err(e)) => tracing::debug!(%peer, error = %e, "web TLS handshake failed"),
                                Err(_) => tracing::debug!(%peer, "web TLS handshake timed out"),
                            }
                        }
                        None => serve_conn(stream, peer, &assets, &ends).await,
                    }
                });
            }
            Some(_) = conns.join_next(), if !conns.is_empty() => {}
        }
    }
}

/// One parsed request head.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Head {
    /// Method.
    pub method: String,
    /// Path without the query.
    pub path: String,
    /// `Sec-WebSocket-Key` of a WebSocket upgrade request.
    pub ws_key: Option<String>,
    /// `Connection: close` or HTTP/1.0.
    pub close: bool,
    /// Length of the head in the buffer, bytes.
    pub len: usize,
    /// A request body was announced (not accepted: the page only GETs).
    pub has_body: bool,
    /// An `Origin` header naming another host than `Host` (a page from elsewhere, open in the
    /// operator's browser, asking for the rosbridge socket that drives the arm: refused).
    pub cross_origin: bool,
}

/// Why a request head is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeadError {
    /// Not HTTP.
    #[error("malformed request: {0}")]
    Malformed(String),
    /// Larger than [`MAX_HEAD_BYTES`].
    #[error("request head larger than {MAX_HEAD_BYTES} bytes")]
    TooLarge,
}

/// Parses a request head from `buf`: `Ok(None)` while incomplete.
pub fn parse_head(buf: &[u8]) -> Result<Option<Head>, HeadError> {
    let mut headers = [httparse::EMPTY_HEADER; 48];
    let mut req = httparse::Request::new(&mut headers);
    let len = match req.parse(buf) {
        Ok(httparse::Status::Complete(n)) => n,
        Ok(httparse::Status::Partial) => {
            return if buf.len() >= MAX_HEAD_BYTES {
                Err(HeadError::TooLarge)
            } else {
                Ok(None)
            };
        }
        Err(e) => return Err(HeadError::Malformed(e.to_string())),
    };
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .and_then(|h| std::str::from_utf8(h.value).ok())
            .map(str::trim)
    };
    let has_token = |name: &str, token: &str| {
        header(name).is_some_and(|v| v.split(',').any(|t| t.trim().eq_ignore_ascii_case(token)))
    };
    let upgrade = has_token("upgrade", "websocket") && has_token("connection", "upgrade");
    let ws_key = if upgrade {
        header("sec-websocket-key").map(str::to_owned)
    } else {
        None
    };
    let target = req.path.unwrap_or("/");
    let path = target.split(['?', '#']).next().unwrap_or("/").to_owned();
    let lengths: Vec<&str> = req
        .headers
        .iter()
        .filter(|h| h.name.eq_ignore_ascii_case("content-length"))
        .map(|h| std::str::from_utf8(h.value).map_or("", str::trim))
        .collect();
    if lengths.len() > 1 || lengths.iter().any(|v| v.parse::<u64>().is_err()) {
        // Two lengths (or a non-numeric one) would let a body pass as the next request.
        return Err(HeadError::Malformed(
            "bad or repeated Content-Length".into(),
        ));
    }
    let has_body =
        lengths.first().is_some_and(|v| *v != "0") || header("transfer-encoding").is_some();
    // Browsers send `Origin` on WebSocket requests: scheme://host[:port]. Same origin = the
    // host[:port] the request was sent to (`Host`).
    let cross_origin = header("origin").is_some_and(|o| {
        let authority = o.split_once("://").map_or(o, |(_, a)| a);
        !header("host").is_some_and(|h| h.eq_ignore_ascii_case(authority))
    });
    Ok(Some(Head {
        method: req.method.unwrap_or("").to_owned(),
        path,
        ws_key,
        close: has_token("connection", "close") || req.version == Some(0),
        len,
        has_body,
        cross_origin,
    }))
}

/// The file under `assets` a request path names, or `None` if the path is not one we serve.
pub fn asset_path(assets: &Path, path: &str) -> Option<PathBuf> {
    let rel = path.strip_prefix('/')?;
    let rel = if rel.is_empty() { "index.html" } else { rel };
    let ok_segment = |s: &str| {
        !s.is_empty()
            && !s.starts_with('.')
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
    };
    if !rel.split('/').all(ok_segment) {
        return None;
    }
    let p = Path::new(rel);
    if !p.components().all(|c| matches!(c, Component::Normal(_))) {
        return None;
    }
    Some(assets.join(p))
}

/// The `Content-Type` of a file name.
pub fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()) {
        Some("html") => "text/html; charset=utf-8",
        Some("js" | "mjs") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("json" | "map") => "application/json",
        Some("png") => "image/png",
        Some("svg") => "image/svg+xml",
        Some("wasm") => "application/wasm",
        _ => "application/octet-stream",
    }
}

/// A plain-text refusal that closes the connection (the peer gets no second chance on it).
async fn refuse<S: AsyncWrite + Unpin>(s: &mut S, status: &str, body: &[u8]) {
    let _ = respond(s, status, "text/plain", body, false, true).await;
}

async fn respond<S: AsyncWrite + Unpin>(
    s: &mut S,
    status: &str,
    ctype: &str,
    body: &[u8],
    head_only: bool,
    close: bool,
) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nCache-Control: no-cache\r\nX-Content-Type-Options: nosniff\r\nConnection: {}\r\n\r\n",
        body.len(),
        if close { "close" } else { "keep-alive" }
    );
    s.write_all(head.as_bytes()).await?;
    if !head_only {
        s.write_all(body).await?;
    }
    s.flush().await
}

/// What the page's WebSockets lead to.
struct Ends {
    bridge: Bridge,
    cameras: Option<CameraHub>,
}

/// A WebSocket upgrade asked for: its `Sec-WebSocket-Key` and where it goes.
enum Upgrade {
    Rosbridge(String),
    Camera(String, CameraName),
}

/// The camera list's JSON body.
fn cameras_body(cameras: Option<&CameraHub>) -> Vec<u8> {
    let list = cameras.map(CameraHub::cameras).unwrap_or_default();
    serde_json::to_vec(&serde_json::json!({ "cameras": list })).unwrap_or_default()
}

async fn serve_conn<S>(mut s: S, peer: SocketAddr, assets: &Path, ends: &Ends)
where
    S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let Some(upgrade) = serve_http(&mut s, peer, assets, ends.cameras.as_ref()).await else {
        // A clean close (TLS: close_notify, so a client can tell it from a truncation).
        let _ = s.shutdown().await;
        return;
    };
    let key = match &upgrade {
        Upgrade::Rosbridge(k) | Upgrade::Camera(k, _) => k,
    };
    let accept = derive_accept_key(key.as_bytes());
    let reply = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n\r\n"
    );
    if s.write_all(reply.as_bytes()).await.is_err() || s.flush().await.is_err() {
        return;
    }
    let ws = WebSocketStream::from_raw_socket(
        s,
        Role::Server,
        Some(crate::rosbridge::server::ws_config()),
    )
    .await;
    match upgrade {
        Upgrade::Rosbridge(_) => ends.bridge.serve_upgraded(ws, peer).await,
        Upgrade::Camera(_, name) => {
            if let Some(c) = &ends.cameras {
                c.serve_viewer(ws, name, peer).await;
            }
        }
    }
}

/// Serves HTTP requests until the connection should close (`None`) or a WebSocket upgrade of
/// [`ROSBRIDGE_PATH`] or of a camera's `/camera/{name}` is asked for.
async fn serve_http<S>(
    mut s: &mut S,
    peer: SocketAddr,
    assets: &Path,
    cameras: Option<&CameraHub>,
) -> Option<Upgrade>
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    let mut buf: Vec<u8> = Vec::with_capacity(2048);
    loop {
        // Read until one whole head is buffered.
        let head = loop {
            match parse_head(&buf) {
                Ok(Some(h)) => break h,
                Ok(None) => {}
                Err(e) => {
                    tracing::debug!(%peer, error = %e, "web request refused");
                    refuse(&mut s, "400 Bad Request", b"bad request\n").await;
                    return None;
                }
            }
            let mut chunk = [0u8; 4096];
            match tokio::time::timeout(HEAD_TIMEOUT, s.read(&mut chunk)).await {
                Ok(Ok(0)) | Err(_) => return None,
                Ok(Ok(n)) => buf.extend_from_slice(&chunk[..n]),
                Ok(Err(e)) => {
                    tracing::debug!(%peer, error = %e, "web read failed");
                    return None;
                }
            }
        };
        buf.drain(..head.len);
        let camera = match head.path.strip_prefix(CAMERA_PREFIX) {
            Some(n) => match (CameraName::new(n), cameras) {
                (Ok(name), Some(_)) => Some(name),
                _ => {
                    refuse(&mut s, "404 Not Found", b"no such camera\n").await;
                    return None;
                }
            },
            None => None,
        };
        if head.path == ROSBRIDGE_PATH || camera.is_some() {
            let what = if camera.is_some() {
                "camera"
            } else {
                "rosbridge"
            };
            if head.cross_origin {
                tracing::warn!(%peer, "{what} upgrade from another origin refused");
                refuse(
                    &mut s,
                    "403 Forbidden",
                    b"this WebSocket is only for this origin's page\n",
                )
                .await;
                return None;
            }
            let Some(key) = head.ws_key.filter(|_| head.method == "GET") else {
                refuse(
                    &mut s,
                    "426 Upgrade Required",
                    format!("{what} is a WebSocket\n").as_bytes(),
                )
                .await;
                return None;
            };
            if !buf.is_empty() {
                // A client sends frames only after the 101; bytes now are not a WebSocket.
                refuse(&mut s, "400 Bad Request", b"bad request\n").await;
                return None;
            }
            return Some(match camera {
                Some(name) => Upgrade::Camera(key, name),
                None => Upgrade::Rosbridge(key),
            });
        }
        let head_only = head.method == "HEAD";
        let close = head.close || head.has_body;
        if head.has_body || !(head_only || head.method == "GET") {
            refuse(&mut s, "405 Method Not Allowed", b"GET only\n").await;
            return None;
        }
        if head.path == CAMERAS_PATH {
            let body = cameras_body(cameras);
            let sent = respond(
                &mut s,
                "200 OK",
                "application/json",
                &body,
                head_only,
                close,
            )
            .await;
            if sent.is_err() || close {
                return None;
            }
            continue;
        }
        let file = asset_path(assets, &head.path);
        let body = match &file {
            Some(p) => tokio::fs::read(p).await.ok(),
            None => None,
        };
        let sent = match (&file, body) {
            (Some(p), Some(body)) => {
                respond(&mut s, "200 OK", content_type(p), &body, head_only, close).await
            }
            _ => {
                respond(
                    &mut s,
                    "404 Not Found",
                    "text/plain",
                    b"not found\n",
                    head_only,
                    close,
                )
                .await
            }
        };
        if sent.is_err() || close {
            return None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heads_parse_and_upgrades_are_recognised() {
        assert_eq!(parse_head(b"GET / HTTP/1.1\r\nHost: x\r\n"), Ok(None));
        let h = parse_head(b"GET /app.js?v=1 HTTP/1.1\r\nHost: x\r\n\r\nrest")
            .unwrap()
            .unwrap();
        assert_eq!(h.path, "/app.js");
        assert_eq!(h.len, b"GET /app.js?v=1 HTTP/1.1\r\nHost: x\r\n\r\n".len());
        assert!(h.ws_key.is_none() && !h.close && !h.has_body);
        let h = parse_head(
            b"GET /rosbridge HTTP/1.1\r\nUpgrade: websocket\r\nConnection: keep-alive, Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
        )
        .unwrap()
        .unwrap();
        assert_eq!(h.ws_key.as_deref(), Some("dGhlIHNhbXBsZSBub25jZQ=="));
        assert!(matches!(
            parse_head(b"\x16\x03\x01garbage\r\n\r\n"),
            Err(HeadError::Malformed(_))
        ));
        let big = vec![b'a'; MAX_HEAD_BYTES];
        assert!(parse_head(&big).is_err());
        // Same origin or none: allowed; another host (or port): refused at the upgrade.
        let origin = |o: &str| {
            let req = format!("GET /rosbridge HTTP/1.1\r\nHost: 127.0.0.1:8080\r\n{o}\r\n");
            parse_head(req.as_bytes()).unwrap().unwrap().cross_origin
        };
        assert!(!origin("Origin: http://127.0.0.1:8080\r\n"));
        assert!(!origin("Origin: https://127.0.0.1:8080\r\n"));
        assert!(!origin(""));
        assert!(origin("Origin: http://evil.example\r\n"));
        assert!(origin("Origin: http://127.0.0.1:9999\r\n"));
        assert!(origin("Origin: null\r\n"));
        // Two Content-Lengths (or a non-numeric one) are refused, not guessed at.
        for h in [
            "Content-Length: 0\r\nContent-Length: 5\r\n",
            "Content-Length: five\r\n",
        ] {
            let req = format!("GET / HTTP/1.1\r\nHost: x\r\n{h}\r\n");
            assert!(
                matches!(parse_head(req.as_bytes()), Err(HeadError::Malformed(_))),
                "{h}"
            );
        }
        let mut long = b"GET / HTTP/1.1\r\nX: ".to_vec();
        long.resize(MAX_HEAD_BYTES, b'a');
        assert_eq!(parse_head(&long), Err(HeadError::TooLarge));
    }

    #[test]
    fn only_plain_paths_under_the_assets_are_served() {
        let a = Path::new("/srv/page");
        assert_eq!(asset_path(a, "/"), Some(a.join("index.html")));
        assert_eq!(asset_path(a, "/app.js"), Some(a.join("app.js")));
        assert_eq!(
            asset_path(a, "/img/x-1_2.png"),
            Some(a.join("img/x-1_2.png"))
        );
        for bad in [
            "/../etc/passwd",
            "/a/../../b",
            "/.env",
            "//etc/passwd",
            "/a%2e%2e/b",
            "/a\\b",
            "app.js",
            "/a//b",
        ] {
            assert_eq!(asset_path(a, bad), None, "{bad}");
        }
    }

    #[test]
    fn config_pairs_and_defaults() {
        assert_eq!(WebConfig::default().settings(), Ok(None));
        let c = WebConfig {
            bind: Some("127.0.0.1:0".parse().unwrap()),
            ..WebConfig::default()
        };
        let s = c.settings().unwrap().unwrap();
        assert_eq!(s.assets_dir, default_assets_dir());
        assert!(s.tls.is_none());
        let half = WebConfig {
            tls_cert: Some("c.pem".into()),
            ..c.clone()
        };
        assert_eq!(half.settings().unwrap_err().0, "web.tls_key");
        let off = WebConfig {
            assets_dir: Some("x".into()),
            ..WebConfig::default()
        };
        assert_eq!(off.settings().unwrap_err().0, "web.bind");
    }
}
