//! The page server of `--web` over real sockets: static files from the assets
//! directory and nothing outside it; the rosbridge WebSocket on the same origin (`/rosbridge`),
//! the same handler as the rosbridge port (get_param, an e-stop publish reaching the operator);
//! without the built page it refuses to start, naming the build command; with `--web-tls` the
//! same port speaks https and wss (a rustls client trusting a test CA made with rcgen).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use teleop_operator::config::{Config, RawConfig};
use teleop_operator::rosbridge::{BridgeServer, ClientEvent, ClientEventKind, Inbound};
use teleop_operator::web::{BUILD_COMMAND, WebError, WebServer, WebSettings};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tokio_tungstenite::tungstenite::Message;

const WAIT: Duration = Duration::from_secs(5);
const URDF: &str = "<robot name=\"rv5as\"/>";

async fn bridge() -> (BridgeServer, mpsc::Receiver<ClientEvent>) {
    let mut raw = RawConfig::default();
    raw.rosbridge.bind = "127.0.0.1:0".into();
    let settings = Config::from_raw(raw).unwrap().rosbridge.unwrap();
    let (tx, rx) = mpsc::channel(64);
    let fetch = Arc::new(|| -> teleop_operator::rosbridge::ParamFuture {
        Box::pin(async { Ok(URDF.to_owned()) })
    });
    (BridgeServer::start(settings, fetch, tx).await.unwrap(), rx)
}

fn assets() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("index.html"),
        "<!doctype html><title>t</title>",
    )
    .unwrap();
    std::fs::write(dir.path().join("app.js"), "console.log(1);").unwrap();
    dir
}

fn settings(
    dir: &std::path::Path,
    tls: Option<(std::path::PathBuf, std::path::PathBuf)>,
) -> WebSettings {
    WebSettings {
        bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        assets_dir: dir.to_owned(),
        tls,
    }
}

/// One HTTP/1.1 request with `Connection: close`; the status line and the body.
async fn http<S: AsyncRead + AsyncWrite + Unpin>(
    mut s: S,
    method: &str,
    path: &str,
) -> (String, String) {
    let req = format!("{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut buf))
        .await
        .unwrap()
        .unwrap();
    let text = String::from_utf8_lossy(&buf).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    (head.to_owned(), body.to_owned())
}

async fn next_text<S>(ws: &mut tokio_tungstenite::WebSocketStream<S>) -> Value
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    loop {
        let m = tokio::time::timeout(WAIT, ws.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        if let Message::Text(t) = m {
            return serde_json::from_str(t.as_str()).unwrap();
        }
    }
}

/// The rosbridge checks every client of the page's origin must pass.
async fn rosbridge_round_trip<S>(
    ws: &mut tokio_tungstenite::WebSocketStream<S>,
    events: &mut mpsc::Receiver<ClientEvent>,
) where
    S: AsyncRead + AsyncWrite + Unpin,
{
    let call = json!({"op": "call_service", "id": "p", "service": "rosapi/get_param",
                      "args": {"name": "robot_description"}});
    ws.send(Message::text(call.to_string())).await.unwrap();
    let r = next_text(ws).await;
    assert_eq!(r["op"], "service_response", "{r}");
    assert_eq!(r["result"], true, "{r}");
    let value: String = serde_json::from_str(r["values"]["value"].as_str().unwrap()).unwrap();
    assert_eq!(value, URDF);
    let estop =
        json!({"op": "publish", "topic": "/teleop/estop", "msg": {"data": "from the page"}});
    ws.send(Message::text(estop.to_string())).await.unwrap();
    let ev = tokio::time::timeout(WAIT, events.recv())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        ev.kind,
        ClientEventKind::Input(Inbound::Estop("from the page".into()))
    );
}

#[tokio::test]
async fn page_and_rosbridge_share_one_origin() {
    let (server, mut events) = bridge().await;
    let dir = assets();
    let web = WebServer::start(&settings(dir.path(), None), server.bridge())
        .await
        .unwrap();
    let addr = web.local_addr();
    let get = |method: &'static str, path: &'static str| async move {
        http(TcpStream::connect(addr).await.unwrap(), method, path).await
    };
    let (head, body) = get("GET", "/").await;
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(head.contains("Content-Type: text/html"), "{head}");
    assert!(body.contains("<title>t</title>"));
    let (head, body) = get("GET", "/app.js?v=2").await;
    assert!(head.contains("text/javascript"), "{head}");
    assert_eq!(body, "console.log(1);");
    let (head, body) = get("HEAD", "/app.js").await;
    assert!(
        head.starts_with("HTTP/1.1 200") && body.is_empty(),
        "{head}"
    );
    // Nothing outside the directory, nothing hidden, only GET/HEAD, rosbridge only as WebSocket.
    std::fs::write(dir.path().join(".secret"), "no").unwrap();
    for path in ["/../Cargo.toml", "/.secret", "/missing.js", "/%2e%2e/x"] {
        let (head, _) = get("GET", path).await;
        assert!(head.starts_with("HTTP/1.1 404"), "{path}: {head}");
    }
    let (head, _) = get("POST", "/").await;
    assert!(head.starts_with("HTTP/1.1 405"), "{head}");
    let (head, _) = get("GET", "/rosbridge").await;
    assert!(head.starts_with("HTTP/1.1 426"), "{head}");
    // A page from another origin, open in the operator's browser, cannot take the socket
    // that drives the arm.
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(
        format!(
            "GET /rosbridge HTTP/1.1\r\nHost: {addr}\r\nOrigin: http://evil.example\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
        )
        .as_bytes(),
    )
    .await
    .unwrap();
    let mut buf = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut buf))
        .await
        .unwrap()
        .unwrap();
    let reply = String::from_utf8_lossy(&buf);
    assert!(reply.starts_with("HTTP/1.1 403"), "{reply}");
    // Two requests on one keep-alive connection.
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /app.js HTTP/1.1\r\nHost: x\r\n\r\nGET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut buf = Vec::new();
    tokio::time::timeout(WAIT, s.read_to_end(&mut buf))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        String::from_utf8_lossy(&buf)
            .matches("HTTP/1.1 200 OK")
            .count(),
        2
    );

    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/rosbridge"))
        .await
        .unwrap();
    rosbridge_round_trip(&mut ws, &mut events).await;
    assert_eq!(
        server.bridge().stats().clients,
        1,
        "one more rosbridge client"
    );
}

#[tokio::test]
async fn without_the_built_page_it_names_the_build_command() {
    let (server, _events) = bridge().await;
    let empty = tempfile::tempdir().unwrap();
    let e = WebServer::start(&settings(empty.path(), None), server.bridge())
        .await
        .unwrap_err();
    assert!(matches!(e, WebError::NotBuilt { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains(BUILD_COMMAND) && msg.contains("index.html"),
        "{msg}"
    );
}

#[tokio::test]
async fn tls_serves_https_and_wss_on_the_same_port() {
    use tokio_rustls::rustls;
    let (server, mut events) = bridge().await;
    let dir = assets();
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_owned()]).unwrap();
    let (cert_path, key_path) = (dir.path().join("page.crt"), dir.path().join("page.key"));
    std::fs::write(&cert_path, cert.cert.pem()).unwrap();
    std::fs::write(&key_path, cert.signing_key.serialize_pem()).unwrap();
    // A key that is not PEM is refused with the file's name.
    let bad = dir.path().join("bad.key");
    std::fs::write(&bad, "not a key").unwrap();
    let e = WebServer::start(
        &settings(dir.path(), Some((cert_path.clone(), bad.clone()))),
        server.bridge(),
    )
    .await
    .unwrap_err();
    assert!(e.to_string().contains("bad.key"), "{e}");

    let web = WebServer::start(
        &settings(dir.path(), Some((cert_path, key_path))),
        server.bridge(),
    )
    .await
    .unwrap();
    let addr = web.local_addr();
    let mut roots = rustls::RootCertStore::empty();
    roots.add(cert.cert.der().clone()).unwrap();
    #[allow(deprecated)] // ring: the provider in the build (see teleop_operator::web)
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let client = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let connector = tokio_rustls::TlsConnector::from(Arc::new(client));
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let tls = connector
        .connect(name.clone(), TcpStream::connect(addr).await.unwrap())
        .await
        .unwrap();
    let (head, body) = http(tls, "GET", "/").await;
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(body.contains("<title>t</title>"));
    // Plain HTTP on the TLS port gets no page.
    let mut plain = TcpStream::connect(addr).await.unwrap();
    plain
        .write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(WAIT, plain.read_to_end(&mut buf)).await;
    assert!(!String::from_utf8_lossy(&buf).contains("<title>"));

    let tls = connector
        .connect(name, TcpStream::connect(addr).await.unwrap())
        .await
        .unwrap();
    let (mut ws, _) =
        tokio_tungstenite::client_async(format!("wss://localhost:{}/rosbridge", addr.port()), tls)
            .await
            .unwrap();
    rosbridge_round_trip(&mut ws, &mut events).await;
}
