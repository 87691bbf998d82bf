//! The WebSocket side of the rosbridge server: accept loop, one reader and one writer task per
//! client, and [`Bridge::publish`] for the feedback path.
//!
//! Every accepted socket gets `TCP_NODELAY` (ROS# collapses to ~23 Hz above 457-byte messages
//! under Nagle) and a small fixed kernel send buffer ([`CLIENT_SEND_BUFFER_BYTES`]), so what a
//! slow client cannot take piles up in its newest-wins [`Outbox`], not in the kernel. Inbound
//! frames go through the pure [`handle_frame`]; typed inputs are handed to the operator as
//! [`ClientEvent`]s. Outbound messages are pushed into each subscriber's
//! [`Outbox`] (bounded, newest wins) and never awaited, so a slow or stuck client cannot slow
//! the Zenoh callbacks or the other clients. Everything sent is a text frame (roslibpy refuses
//! binary frames); text and binary frames are both accepted (ROS# sends binary).

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{Map, Value};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tokio::sync::{Notify, mpsc};
use tokio::task::{JoinHandle, JoinSet};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;

use super::frame::{Action, ClientState, Inbound, TopicTable, handle_frame, param_response};
use super::outbox::{Next, Outbox};

/// A boxed future answering a `robot_description` request: the URDF text, or why not.
pub type ParamFuture = Pin<Box<dyn Future<Output = Result<String, String>> + Send>>;
/// Fetches `robot_description` (the operator asks the site's queryable).
pub type ParamFetcher = Arc<dyn Fn() -> ParamFuture + Send + Sync>;

/// Server settings.
#[derive(Debug, Clone)]
pub struct BridgeSettings {
    /// Listen address (default `0.0.0.0:9090`).
    pub bind: SocketAddr,
    /// Topic names and meaning.
    pub topics: TopicTable,
    /// Queue length used when a client subscribes with `queue_length` 0.
    pub default_queue: usize,
    /// Simultaneous clients accepted; more are refused.
    pub max_clients: usize,
}

/// Why the server cannot start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BridgeError {
    /// The listen address cannot be bound.
    #[error("cannot listen on {addr} for rosbridge clients: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
}

/// An event from one client connection.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientEvent {
    /// Connection number (unique within this server).
    pub client: u64,
    /// What happened.
    pub kind: ClientEventKind,
}

/// What a client did.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientEventKind {
    /// Published a valid input.
    Input(Inbound),
    /// Disconnected.
    Disconnected,
}

/// Counters of the server, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BridgeStats {
    /// Connections accepted since start.
    pub connections: u64,
    /// Clients connected now.
    pub clients: usize,
    /// Frames received.
    pub frames: u64,
    /// Frames or ops refused with a `status` reply.
    pub errors: u64,
    /// Outbound messages dropped by full queues (newest wins).
    pub dropped: u64,
}

struct Client {
    outbox: Mutex<Outbox>,
    wake: Notify,
}

impl Client {
    fn outbox(&self) -> MutexGuard<'_, Outbox> {
        // A panic while holding this lock cannot leave the queue inconsistent in a way that
        // matters (worst case a message is lost), so poisoning is ignored.
        self.outbox.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn push_control(&self, text: String) {
        self.outbox().push_control(Arc::from(text));
        self.wake.notify_one();
    }
}

struct Inner {
    settings: BridgeSettings,
    fetch_param: ParamFetcher,
    events: mpsc::Sender<ClientEvent>,
    clients: Mutex<HashMap<u64, Arc<Client>>>,
    connections: AtomicU64,
    frames: AtomicU64,
    errors: AtomicU64,
    dropped: AtomicU64,
}

impl Inner {
    fn clients(&self) -> MutexGuard<'_, HashMap<u64, Arc<Client>>> {
        self.clients.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Handle for publishing to clients; cheap to clone.
#[derive(Clone)]
pub struct Bridge {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Bridge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bridge")
            .field("stats", &self.stats())
            .finish()
    }
}

impl Bridge {
    /// Publishes `msg` on `topic` to every subscribed client (queued, never awaited).
    /// Returns the number of clients it was queued for.
    pub fn publish(&self, topic: &str, msg: Value) -> usize {
        let mut m = Map::new();
        m.insert("op".into(), "publish".into());
        m.insert("topic".into(), topic.into());
        m.insert("msg".into(), msg);
        let text: Arc<str> = Arc::from(Value::Object(m).to_string());
        let clients: Vec<Arc<Client>> = self.inner.clients().values().cloned().collect();
        let mut n = 0;
        for c in clients {
            let (queued, dropped) = {
                let mut o = c.outbox();
                let before = o.dropped;
                let queued = o.push_topic(topic, text.clone());
                (queued, o.dropped - before)
            };
            if queued {
                n += 1;
                c.wake.notify_one();
            }
            self.inner.dropped.fetch_add(dropped, Ordering::Relaxed);
        }
        n
    }

    /// Whether any client subscribes to `topic` (lets callers skip building messages).
    pub fn has_subscribers(&self, topic: &str) -> bool {
        self.inner
            .clients()
            .values()
            .any(|c| c.outbox().is_subscribed(topic))
    }

    /// The topic table served.
    pub fn topics(&self) -> &TopicTable {
        &self.inner.settings.topics
    }

    /// Serves one more client whose WebSocket handshake was done elsewhere (the web page's
    /// server, [`crate::web`], upgrades `/rosbridge` on its own origin): the same handler,
    /// limits and counters as a client of the rosbridge port. Returns when it disconnects.
    pub async fn serve_upgraded<S>(&self, ws: WebSocketStream<S>, peer: SocketAddr)
    where
        S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let inner = self.inner.clone();
        if inner.clients().len() >= inner.settings.max_clients {
            tracing::warn!(%peer, max = inner.settings.max_clients, "rosbridge client refused: too many clients");
            return;
        }
        let id = inner.connections.fetch_add(1, Ordering::Relaxed);
        serve_ws(ws, peer, id, inner).await;
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> BridgeStats {
        BridgeStats {
            connections: self.inner.connections.load(Ordering::Relaxed),
            clients: self.inner.clients().len(),
            frames: self.inner.frames.load(Ordering::Relaxed),
            errors: self.inner.errors.load(Ordering::Relaxed),
            dropped: self.inner.dropped.load(Ordering::Relaxed),
        }
    }
}

/// A running server. Dropping it (or [`BridgeServer::shutdown`]) closes every connection.
pub struct BridgeServer {
    bridge: Bridge,
    addr: SocketAddr,
    task: JoinHandle<()>,
}

impl std::fmt::Debug for BridgeServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BridgeServer")
            .field("addr", &self.addr)
            .finish()
    }
}

impl BridgeServer {
    /// Binds and starts accepting clients. Inputs are sent to `events`; `robot_description`
    /// requests call `fetch_param`.
    pub async fn start(
        settings: BridgeSettings,
        fetch_param: ParamFetcher,
        events: mpsc::Sender<ClientEvent>,
    ) -> Result<Self, BridgeError> {
        let listener = listen(settings.bind).map_err(|source| BridgeError::Bind {
            addr: settings.bind,
            source,
        })?;
        let addr = listener.local_addr().map_err(|source| BridgeError::Bind {
            addr: settings.bind,
            source,
        })?;
        let inner = Arc::new(Inner {
            settings,
            fetch_param,
            events,
            clients: Mutex::new(HashMap::new()),
            connections: AtomicU64::new(0),
            frames: AtomicU64::new(0),
            errors: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
        });
        let bridge = Bridge {
            inner: inner.clone(),
        };
        let task = tokio::spawn(accept_loop(listener, inner));
        tracing::info!(%addr, "rosbridge v2 server listening");
        Ok(Self { bridge, addr, task })
    }

    /// The bound address (useful with port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The publishing handle.
    pub fn bridge(&self) -> Bridge {
        self.bridge.clone()
    }

    /// Stops accepting and closes every connection.
    pub fn shutdown(self) {
        self.task.abort();
    }
}

impl Drop for BridgeServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Kernel send buffer of each client socket, bytes (Linux doubles the figure for bookkeeping).
/// Set on the listener, so every accepted socket inherits it and send-buffer autotuning is off:
/// otherwise a client that reads slower than the feed has megabytes queued in the kernel
/// (seconds of stale messages) before its newest-wins [`Outbox`] ever drops anything.
pub const CLIENT_SEND_BUFFER_BYTES: u32 = 16 * 1024;

fn listen(addr: SocketAddr) -> std::io::Result<TcpListener> {
    let socket = if addr.is_ipv4() {
        TcpSocket::new_v4()?
    } else {
        TcpSocket::new_v6()?
    };
    // As `TcpListener::bind` does on Unix: a restarted operator can rebind at once.
    socket.set_reuseaddr(true)?;
    socket.set_send_buffer_size(CLIENT_SEND_BUFFER_BYTES)?;
    socket.bind(addr)?;
    socket.listen(1024)
}

async fn accept_loop(listener: TcpListener, inner: Arc<Inner>) {
    // Dropping the set (when this task is aborted) aborts every client task.
    let mut conns = JoinSet::new();
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(x) => x,
                    Err(e) => {
                        tracing::warn!(error = %e, "rosbridge accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                if inner.clients().len() >= inner.settings.max_clients {
                    tracing::warn!(%peer, max = inner.settings.max_clients, "rosbridge client refused: too many clients");
                    continue;
                }
                let id = inner.connections.fetch_add(1, Ordering::Relaxed);
                conns.spawn(serve_client(stream, peer, id, inner.clone()));
            }
            Some(_) = conns.join_next(), if !conns.is_empty() => {}
        }
    }
}

/// Frame and message limits of every client connection.
pub(crate) fn ws_config() -> WebSocketConfig {
    WebSocketConfig::default()
        .max_message_size(Some(1 << 20))
        .max_frame_size(Some(1 << 20))
}

async fn serve_client(stream: TcpStream, peer: SocketAddr, id: u64, inner: Arc<Inner>) {
    if let Err(e) = stream.set_nodelay(true) {
        tracing::warn!(%peer, error = %e, "cannot set TCP_NODELAY");
    }
    let handshake = tokio_tungstenite::accept_async_with_config(stream, Some(ws_config()));
    let ws = match tokio::time::timeout(Duration::from_secs(10), handshake).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => {
            tracing::warn!(%peer, error = %e, "rosbridge handshake failed");
            return;
        }
        Err(_) => {
            tracing::warn!(%peer, "rosbridge handshake timed out");
            return;
        }
    };
    serve_ws(ws, peer, id, inner).await;
}

/// One client after its handshake, on any byte stream (plain TCP, or TLS from the web page's
/// server).
async fn serve_ws<S>(ws: WebSocketStream<S>, peer: SocketAddr, id: u64, inner: Arc<Inner>)
where
    S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let (fetch_param, events) = (inner.fetch_param.clone(), inner.events.clone());
    tracing::info!(%peer, client = id, "rosbridge client connected");
    let (mut sink, mut source) = ws.split();
    let client = Arc::new(Client {
        outbox: Mutex::new(Outbox::new(
            inner.settings.default_queue,
            inner.settings.default_queue.max(64),
        )),
        wake: Notify::new(),
    });
    inner.clients().insert(id, client.clone());

    let writer_client = client.clone();
    let mut writer = tokio::spawn(async move {
        loop {
            let next = writer_client.outbox().pop_ready(Instant::now());
            match next {
                Next::Send(text) => {
                    if let Err(e) = sink.send(Message::text(text.as_ref())).await {
                        tracing::debug!(error = %e, "rosbridge send failed");
                        return;
                    }
                }
                Next::WaitUntil(t) => {
                    tokio::select! {
                        () = writer_client.wake.notified() => {}
                        () = tokio::time::sleep_until(t.into()) => {}
                    }
                }
                Next::Idle => writer_client.wake.notified().await,
            }
        }
    });

    let mut state = ClientState::new();
    loop {
        let msg = tokio::select! {
            msg = source.next() => msg,
            _ = &mut writer => break,
        };
        let msg = match msg {
            Some(Ok(m)) => m,
            Some(Err(e)) => {
                tracing::info!(%peer, error = %e, "rosbridge client read error");
                break;
            }
            None => break,
        };
        let errors_before = state.errors;
        let actions = match &msg {
            Message::Text(t) => handle_frame(&mut state, &inner.settings.topics, t.as_bytes()),
            Message::Binary(b) => handle_frame(&mut state, &inner.settings.topics, b),
            Message::Close(_) => break,
            _ => continue,
        };
        inner.frames.fetch_add(1, Ordering::Relaxed);
        let new_errors = state.errors - errors_before;
        if new_errors > 0 {
            inner.errors.fetch_add(new_errors, Ordering::Relaxed);
            tracing::debug!(%peer, errors = state.errors, "rosbridge frame refused");
        }
        for action in actions {
            match action {
                Action::Reply(text) => client.push_control(text),
                Action::Inbound(input) => {
                    let ev = ClientEvent {
                        client: id,
                        kind: ClientEventKind::Input(input),
                    };
                    if events.send(ev).await.is_err() {
                        tracing::debug!("operator input channel closed");
                    }
                }
                Action::Subscribe {
                    topic,
                    throttle_ms,
                    queue_length,
                } => client.outbox().subscribe(&topic, throttle_ms, queue_length),
                Action::Unsubscribe { topic } => client.outbox().unsubscribe(&topic),
                Action::GetParam {
                    id: call_id,
                    service,
                } => {
                    let fut = fetch_param();
                    let c = client.clone();
                    tokio::spawn(async move {
                        let fetched = fut.await;
                        let text = param_response(
                            &service,
                            call_id.as_ref(),
                            fetched.as_deref().map_err(String::as_str),
                        );
                        c.push_control(text);
                    });
                }
            }
        }
    }
    writer.abort();
    inner.clients().remove(&id);
    tracing::info!(%peer, client = id, frames = state.frames, errors = state.errors, "rosbridge client disconnected");
    let _ = events
        .send(ClientEvent {
            client: id,
            kind: ClientEventKind::Disconnected,
        })
        .await;
}
