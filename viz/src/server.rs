//! The live Foxglove view: a `foxglove.websocket.v1` server (the server side of the Foxglove
//! WebSocket protocol: `serverInfo`, `advertise`, `subscribe` / `unsubscribe`, binary
//! `messageData`) on our tokio-tungstenite, serving the channels of [`crate::channels`].
//!
//! A producer (the site's publisher task, the operator's Zenoh feed) calls [`Hub::publish`];
//! the hub frames the message once per subscribed viewer and hands it to that viewer's bounded
//! queue without waiting. A viewer that reads slowly or not at all fills only its own queue:
//! what does not fit is dropped and counted ([`LiveStats::dropped`], per viewer and in all),
//! so no viewer can slow the producer or another viewer. Latched channels (the robot
//! description) are sent to each new subscriber at once.
//!
//! Owns: the listening socket, one task per viewer (reader and writer), the per-viewer queues
//! and their bounds, the counters.
//! Must never: block or await in [`Hub::publish`], hold a lock across an `.await`, run on the
//! control thread, or panic on a viewer's input (bad JSON, unknown ops and channels are
//! answered with a protocol `status` message and counted).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use serde_json::json;
use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::{HeaderValue, StatusCode};

use crate::channels::{MESSAGE_ENCODING, SCHEMA_ENCODING, Topic};

/// The WebSocket subprotocol of the Foxglove WebSocket protocol.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Frames a viewer's queue holds (about 0.3 s of every channel at 100 Hz feedback).
pub const QUEUE_FRAMES: usize = 256;
/// Viewers served at once; one more is refused at the handshake.
pub const MAX_VIEWERS: usize = 16;
/// Kernel send buffer of a viewer's socket (set on the listener, inherited by each accepted
/// socket): with the queue, what a stalled viewer can hold of this process's memory.
pub const SEND_BUFFER_BYTES: u32 = 128 << 10;
/// Largest text message read from a viewer (subscribe lists are small).
const MAX_CLIENT_MESSAGE: usize = 64 << 10;
/// Opcode of a binary `messageData` frame.
const OP_MESSAGE_DATA: u8 = 0x01;

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LiveError {
    /// The address could not be bound.
    #[error("cannot listen for Foxglove viewers on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
}

/// What the server has done, for status, tests and benchmarks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Viewers connected now.
    pub viewers: usize,
    /// Viewers accepted since start.
    pub accepted: u64,
    /// Viewers refused (over [`MAX_VIEWERS`] or without the subprotocol).
    pub refused: u64,
    /// Message frames queued to viewers.
    pub queued: u64,
    /// Message frames dropped because a viewer's queue was full.
    pub dropped: u64,
    /// Viewer messages that were not valid protocol (answered with a `status`).
    pub bad_requests: u64,
}

/// One viewer's counters, by connection order.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ViewerStats {
    /// Connection number (0 = the first viewer since start).
    pub id: u64,
    /// Frames queued to it.
    pub queued: u64,
    /// Frames dropped for it.
    pub dropped: u64,
}

#[derive(Debug)]
enum Out {
    Text(String),
    Binary(Vec<u8>),
}

/// A channel a hub serves: one of the fixed table, or one added at start-up (a camera's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Chan {
    Fixed(Topic),
    Extra(usize),
}

/// A channel beyond the fixed table, added when the hub is made (one per camera and kind):
/// its topic name is built at run time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExtraChannel {
    /// Topic name, e.g. `/camera/sim`.
    pub topic: String,
    /// Schema name.
    pub schema_name: &'static str,
    /// JSON schema text.
    pub schema: &'static [u8],
    /// Latched: a new subscriber gets the last message at once.
    pub latched: bool,
}

/// Channel id of the first extra channel (the fixed ones are 1…[`crate::channels::ALL`]`.len()`).
const EXTRA_CHANNEL_BASE: u32 = 1000;

#[derive(Debug)]
struct Viewer {
    id: u64,
    subs: Vec<(u32, Chan)>,
    tx: mpsc::Sender<Out>,
    queued: u64,
    dropped: u64,
}

impl Viewer {
    fn offer(&mut self, out: Out, stats: &Counters) {
        match self.tx.try_send(out) {
            Ok(()) => {
                self.queued += 1;
                stats.queued.fetch_add(1, Ordering::Relaxed);
            }
            Err(_) => {
                self.dropped += 1;
                stats.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

#[derive(Debug, Default)]
struct Counters {
    accepted: AtomicU64,
    refused: AtomicU64,
    queued: AtomicU64,
    dropped: AtomicU64,
    bad_requests: AtomicU64,
}

/// The producer's side: publish messages to every subscribed viewer. Cheap to share.
#[derive(Debug)]
pub struct Hub {
    name: String,
    topics: Vec<Topic>,
    extra: Vec<ExtraChannel>,
    viewers: Mutex<Vec<Viewer>>,
    latched: Mutex<Vec<Latched>>,
    stats: Counters,
    next_id: AtomicU64,
    queue_frames: usize,
}

/// A latched channel's last message: channel, log time, JSON.
type Latched = (Chan, u64, Arc<[u8]>);

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Plain data; a panic elsewhere mid-update leaves nothing half-done that matters here.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn channel_id(c: Chan) -> u32 {
    match c {
        Chan::Fixed(t) => t as u32 + 1,
        Chan::Extra(i) => EXTRA_CHANNEL_BASE + i as u32,
    }
}

fn message_frame(sub: u32, t_ns: u64, data: &[u8]) -> Vec<u8> {
    let mut f = Vec::with_capacity(13 + data.len());
    f.push(OP_MESSAGE_DATA);
    f.extend_from_slice(&sub.to_le_bytes());
    f.extend_from_slice(&t_ns.to_le_bytes());
    f.extend_from_slice(data);
    f
}

impl Hub {
    /// A hub named `name` (shown by Foxglove) serving `topics`, each viewer queue holding
    /// `queue_frames` frames.
    pub fn new(name: &str, topics: &[Topic], queue_frames: usize) -> Hub {
        Self::with_extra(name, topics, Vec::new(), queue_frames)
    }

    /// [`Hub::new`] serving also `extra` channels; publish on them with
    /// [`Hub::publish_extra`] by their index in `extra`.
    pub fn with_extra(
        name: &str,
        topics: &[Topic],
        extra: Vec<ExtraChannel>,
        queue_frames: usize,
    ) -> Hub {
        Hub {
            name: name.to_owned(),
            topics: topics.to_vec(),
            extra,
            viewers: Mutex::new(Vec::new()),
            latched: Mutex::new(Vec::new()),
            stats: Counters::default(),
            next_id: AtomicU64::new(0),
            queue_frames: queue_frames.max(1),
        }
    }

    /// True if some viewer subscribes to `topic` (a producer may skip building it otherwise).
    pub fn wants(&self, topic: Topic) -> bool {
        self.wants_chan(Chan::Fixed(topic))
    }

    /// True if some viewer subscribes to extra channel `index`.
    pub fn wants_extra(&self, index: usize) -> bool {
        self.wants_chan(Chan::Extra(index))
    }

    fn wants_chan(&self, c: Chan) -> bool {
        lock(&self.viewers)
            .iter()
            .any(|v| v.subs.iter().any(|(_, t)| *t == c))
    }

    /// The extra channels, in index order.
    pub fn extra_channels(&self) -> &[ExtraChannel] {
        &self.extra
    }

    /// Sends `data` (the channel's JSON) logged at `t_ns` to every viewer subscribed to
    /// `topic`; never waits. A latched topic keeps it for later subscribers. A topic this hub
    /// does not serve is ignored.
    pub fn publish(&self, topic: Topic, t_ns: u64, data: &[u8]) {
        if !self.topics.contains(&topic) {
            return;
        }
        self.publish_chan(Chan::Fixed(topic), topic.spec().latched, t_ns, data);
    }

    /// [`Hub::publish`] on extra channel `index`; an index this hub does not have is ignored.
    pub fn publish_extra(&self, index: usize, t_ns: u64, data: &[u8]) {
        let Some(c) = self.extra.get(index) else {
            return;
        };
        self.publish_chan(Chan::Extra(index), c.latched, t_ns, data);
    }

    fn publish_chan(&self, topic: Chan, latched: bool, t_ns: u64, data: &[u8]) {
        if latched {
            let mut l = lock(&self.latched);
            l.retain(|(t, _, _)| *t != topic);
            l.push((topic, t_ns, Arc::from(data)));
        }
        let mut viewers = lock(&self.viewers);
        for v in viewers.iter_mut() {
            let subs: Vec<u32> = v
                .subs
                .iter()
                .filter(|(_, t)| *t == topic)
                .map(|(s, _)| *s)
                .collect();
            for s in subs {
                v.offer(Out::Binary(message_frame(s, t_ns, data)), &self.stats);
            }
        }
    }

    /// The counters now.
    pub fn stats(&self) -> LiveStats {
        LiveStats {
            viewers: lock(&self.viewers).len(),
            accepted: self.stats.accepted.load(Ordering::Relaxed),
            refused: self.stats.refused.load(Ordering::Relaxed),
            queued: self.stats.queued.load(Ordering::Relaxed),
            dropped: self.stats.dropped.load(Ordering::Relaxed),
            bad_requests: self.stats.bad_requests.load(Ordering::Relaxed),
        }
    }

    /// Each connected viewer's counters.
    pub fn viewer_stats(&self) -> Vec<ViewerStats> {
        lock(&self.viewers)
            .iter()
            .map(|v| ViewerStats {
                id: v.id,
                queued: v.queued,
                dropped: v.dropped,
            })
            .collect()
    }

    fn server_info(&self) -> String {
        json!({"op": "serverInfo", "name": self.name, "capabilities": [],
               "supportedEncodings": [], "metadata": {},
               "sessionId": format!("{}-{}", self.name, std::process::id())})
        .to_string()
    }

    fn advertise(&self) -> String {
        let fixed = self.topics.iter().map(|t| {
            let c = t.spec();
            (Chan::Fixed(*t), c.name, c.schema_name, c.schema)
        });
        let extra = self
            .extra
            .iter()
            .enumerate()
            .map(|(i, c)| (Chan::Extra(i), c.topic.as_str(), c.schema_name, c.schema));
        let channels: Vec<_> = fixed
            .chain(extra)
            .map(|(id, topic, schema_name, schema)| {
                json!({"id": channel_id(id), "topic": topic, "encoding": MESSAGE_ENCODING,
                       "schemaName": schema_name,
                       "schema": String::from_utf8_lossy(schema),
                       "schemaEncoding": SCHEMA_ENCODING})
            })
            .collect();
        json!({"op": "advertise", "channels": channels}).to_string()
    }

    fn add_viewer(&self) -> Option<(u64, mpsc::Receiver<Out>)> {
        let mut viewers = lock(&self.viewers);
        if viewers.len() >= MAX_VIEWERS {
            return None;
        }
        let (tx, rx) = mpsc::channel(self.queue_frames);
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let mut v = Viewer {
            id,
            subs: Vec::new(),
            tx,
            queued: 0,
            dropped: 0,
        };
        v.offer(Out::Text(self.server_info()), &self.stats);
        v.offer(Out::Text(self.advertise()), &self.stats);
        viewers.push(v);
        self.stats.accepted.fetch_add(1, Ordering::Relaxed);
        Some((id, rx))
    }

    fn remove_viewer(&self, id: u64) {
        lock(&self.viewers).retain(|v| v.id != id);
    }

    /// Handles one text message of viewer `id`; a reply (`status`) for what it got wrong.
    fn on_request(&self, id: u64, text: &str) {
        let problem = match serde_json::from_str::<Request_>(text) {
            Ok(Request_::Subscribe { subscriptions }) => self.subscribe(id, &subscriptions),
            Ok(Request_::Unsubscribe { subscription_ids }) => {
                let mut viewers = lock(&self.viewers);
                if let Some(v) = viewers.iter_mut().find(|v| v.id == id) {
                    v.subs.retain(|(s, _)| !subscription_ids.contains(s));
                }
                None
            }
            Ok(Request_::Other) => Some("unsupported operation".to_owned()),
            Err(e) => Some(format!("not a protocol message: {e}")),
        };
        if let Some(message) = problem {
            self.stats.bad_requests.fetch_add(1, Ordering::Relaxed);
            let status = json!({"op": "status", "level": 1, "message": message}).to_string();
            let mut viewers = lock(&self.viewers);
            if let Some(v) = viewers.iter_mut().find(|v| v.id == id) {
                v.offer(Out::Text(status), &self.stats);
            }
        }
    }

    fn subscribe(&self, id: u64, subs: &[Subscription]) -> Option<String> {
        let latched: Vec<Latched> = lock(&self.latched).clone();
        let mut viewers = lock(&self.viewers);
        let v = viewers.iter_mut().find(|v| v.id == id)?;
        let mut problems = Vec::new();
        for s in subs {
            let topic = self
                .topics
                .iter()
                .map(|t| Chan::Fixed(*t))
                .chain((0..self.extra.len()).map(Chan::Extra))
                .find(|c| channel_id(*c) == s.channel_id);
            match topic {
                None => problems.push(format!("no channel {}", s.channel_id)),
                Some(_) if v.subs.iter().any(|(sid, _)| *sid == s.id) => {
                    problems.push(format!("subscription {} already in use", s.id))
                }
                Some(t) => {
                    v.subs.push((s.id, t));
                    if let Some((_, t_ns, data)) = latched.iter().find(|(lt, _, _)| *lt == t) {
                        v.offer(Out::Binary(message_frame(s.id, *t_ns, data)), &self.stats);
                    }
                }
            }
        }
        (!problems.is_empty()).then(|| problems.join("; "))
    }
}

#[derive(Debug, Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
enum Request_ {
    Subscribe {
        subscriptions: Vec<Subscription>,
    },
    Unsubscribe {
        #[serde(rename = "subscriptionIds")]
        subscription_ids: Vec<u32>,
    },
    #[serde(other)]
    Other,
}

#[derive(Debug, Deserialize)]
struct Subscription {
    id: u32,
    #[serde(rename = "channelId")]
    channel_id: u32,
}

/// A running server. Dropping it stops it.
#[derive(Debug)]
pub struct LiveServer {
    addr: SocketAddr,
    hub: Arc<Hub>,
    stop: watch::Sender<bool>,
}

impl LiveServer {
    /// Binds `addr` and serves `hub` on the current tokio runtime.
    pub async fn start(addr: SocketAddr, hub: Arc<Hub>) -> Result<LiveServer, LiveError> {
        let bind_err = |source| LiveError::Bind { addr, source };
        let socket = if addr.is_ipv4() {
            TcpSocket::new_v4()
        } else {
            TcpSocket::new_v6()
        }
        .map_err(bind_err)?;
        socket.set_reuseaddr(true).map_err(bind_err)?;
        socket
            .set_send_buffer_size(SEND_BUFFER_BYTES)
            .map_err(bind_err)?;
        socket.bind(addr).map_err(bind_err)?;
        let listener = socket.listen(64).map_err(bind_err)?;
        let local = listener.local_addr().unwrap_or(addr);
        let (stop, stop_rx) = watch::channel(false);
        tokio::spawn(accept_loop(listener, hub.clone(), stop_rx));
        tracing::info!("Foxglove live view on ws://{local} ({SUBPROTOCOL})");
        Ok(LiveServer {
            addr: local,
            hub,
            stop,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The producer's side.
    pub fn hub(&self) -> &Arc<Hub> {
        &self.hub
    }

    /// Stops accepting and closes every viewer.
    pub fn shutdown(&self) {
        let _ = self.stop.send(true);
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

async fn accept_loop(listener: TcpListener, hub: Arc<Hub>, mut stop: watch::Receiver<bool>) {
    loop {
        tokio::select! {
            _ = stop.changed() => return,
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    let _ = stream.set_nodelay(true);
                    tokio::spawn(serve(stream, peer, hub.clone(), stop.clone()));
                }
                Err(e) => {
                    tracing::warn!("Foxglove view: accept failed: {e}");
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                }
            }
        }
    }
}

/// The handshake: the viewer must offer the subprotocol, and it is echoed back.
#[allow(clippy::result_large_err)] // tungstenite's callback signature
fn choose_subprotocol(req: &Request, mut resp: Response) -> Result<Response, ErrorResponse> {
    let offered = req
        .headers()
        .get_all("Sec-WebSocket-Protocol")
        .iter()
        .filter_map(|h| h.to_str().ok())
        .flat_map(|h| h.split(','))
        .any(|p| p.trim() == SUBPROTOCOL);
    if !offered {
        let mut e = ErrorResponse::new(Some(format!("subprotocol {SUBPROTOCOL} required")));
        *e.status_mut() = StatusCode::BAD_REQUEST;
        return Err(e);
    }
    resp.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static(SUBPROTOCOL),
    );
    Ok(resp)
}

async fn serve(
    stream: TcpStream,
    peer: SocketAddr,
    hub: Arc<Hub>,
    mut stop: watch::Receiver<bool>,
) {
    let ws = match tokio_tungstenite::accept_hdr_async(stream, choose_subprotocol).await {
        Ok(ws) => ws,
        Err(e) => {
            hub.stats.refused.fetch_add(1, Ordering::Relaxed);
            tracing::debug!("Foxglove view: handshake with {peer} failed: {e}");
            return;
        }
    };
    let Some((id, mut rx)) = hub.add_viewer() else {
        hub.stats.refused.fetch_add(1, Ordering::Relaxed);
        tracing::warn!("Foxglove view: {peer} refused, {MAX_VIEWERS} viewers already");
        return;
    };
    tracing::info!("Foxglove viewer {id} connected from {peer}");
    let (mut sink, mut source) = ws.split();
    let writer = async {
        while let Some(out) = rx.recv().await {
            let m = match out {
                Out::Text(s) => Message::text(s),
                Out::Binary(b) => Message::binary(b),
            };
            if sink.send(m).await.is_err() {
                break;
            }
        }
    };
    let reader = async {
        while let Some(m) = source.next().await {
            match m {
                Ok(Message::Text(t)) if t.len() <= MAX_CLIENT_MESSAGE => {
                    hub.on_request(id, t.as_str())
                }
                Ok(Message::Text(_)) => hub.on_request(id, "message too large"),
                Ok(Message::Close(_)) | Err(_) => break,
                // Ping/pong is answered by tungstenite; binary client ops (service calls, client
                // publishing) are capabilities we do not advertise.
                Ok(_) => {}
            }
        }
    };
    tokio::select! {
        _ = writer => {}
        _ = reader => {}
        _ = stop.changed() => {}
    }
    hub.remove_viewer(id);
    tracing::info!("Foxglove viewer {id} ({peer}) gone");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(rx: &mut mpsc::Receiver<Out>) -> Vec<Out> {
        let mut v = Vec::new();
        while let Ok(o) = rx.try_recv() {
            v.push(o);
        }
        v
    }

    #[test]
    fn a_full_queue_drops_and_counts_for_that_viewer_only() {
        let hub = Hub::new("t", &[Topic::JointStates, Topic::RobotDescription], 4);
        let (a, mut rx_a) = hub.add_viewer().unwrap();
        let (b, mut rx_b) = hub.add_viewer().unwrap();
        let ch = channel_id(Chan::Fixed(Topic::JointStates));
        let sub = format!(r#"{{"op":"subscribe","subscriptions":[{{"id":7,"channelId":{ch}}}]}}"#);
        hub.on_request(a, &sub);
        hub.on_request(b, &sub);
        // serverInfo + advertise are queued; drain b only (a stalls).
        assert_eq!(frames(&mut rx_b).len(), 2);
        for i in 0..10u64 {
            hub.publish(Topic::JointStates, i, b"{}");
            let got = frames(&mut rx_b);
            assert_eq!(got.len(), 1, "the reading viewer gets every message");
            let Out::Binary(f) = &got[0] else {
                panic!("not binary")
            };
            assert_eq!(f[0], OP_MESSAGE_DATA);
            assert_eq!(u32::from_le_bytes([f[1], f[2], f[3], f[4]]), 7);
            assert_eq!(f[5..13], i.to_le_bytes());
            assert_eq!(&f[13..], b"{}");
        }
        let per: Vec<_> = hub.viewer_stats();
        assert_eq!(
            per[0].dropped,
            10 - 2,
            "the stalled viewer: queue of 4, 2 used"
        );
        assert_eq!(per[1].dropped, 0);
        assert_eq!(hub.stats().dropped, 8);
        assert_eq!(frames(&mut rx_a).len(), 4);
    }

    #[test]
    fn latched_description_reaches_a_late_subscriber_and_bad_requests_get_a_status() {
        let hub = Hub::new("t", &[Topic::RobotDescription], 16);
        hub.publish(Topic::RobotDescription, 5, br#"{"data":"<robot/>"}"#);
        let (a, mut rx) = hub.add_viewer().unwrap();
        let _ = frames(&mut rx);
        let ch = channel_id(Chan::Fixed(Topic::RobotDescription));
        hub.on_request(
            a,
            &format!(r#"{{"op":"subscribe","subscriptions":[{{"id":1,"channelId":{ch}}}]}}"#),
        );
        let got = frames(&mut rx);
        assert!(matches!(&got[..], [Out::Binary(f)] if f.ends_with(b"<robot/>\"}")));
        for bad in [
            "{",
            r#"{"op":"subscribe","subscriptions":[{"id":2,"channelId":999}]}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":12}]}"#,
            r#"{"op":"advertise","channels":[]}"#,
        ] {
            hub.on_request(a, bad);
        }
        assert_eq!(hub.stats().bad_requests, 4);
        let got = frames(&mut rx);
        assert_eq!(got.len(), 4);
        assert!(
            got.iter()
                .all(|o| matches!(o, Out::Text(t) if t.contains("\"status\"")))
        );
        // A topic the hub does not serve is not published.
        hub.publish(Topic::Tf, 1, b"{}");
        assert!(frames(&mut rx).is_empty());
        // Unsubscribed: nothing more.
        hub.on_request(a, r#"{"op":"unsubscribe","subscriptionIds":[1]}"#);
        hub.publish(Topic::RobotDescription, 6, b"{}");
        assert!(frames(&mut rx).is_empty());
        assert!(!hub.wants(Topic::RobotDescription));
    }

    #[test]
    fn extra_channels_are_advertised_published_and_latched() {
        let extra = vec![
            ExtraChannel {
                topic: "/camera/sim".into(),
                schema_name: "foxglove.CompressedVideo",
                schema: b"{}",
                latched: false,
            },
            ExtraChannel {
                topic: "/camera/sim/calibration".into(),
                schema_name: "foxglove.CameraCalibration",
                schema: b"{}",
                latched: true,
            },
        ];
        let hub = Hub::with_extra("t", &[Topic::Status], extra, 16);
        hub.publish_extra(1, 3, b"{\"K\":[]}");
        let (a, mut rx) = hub.add_viewer().unwrap();
        let got = frames(&mut rx);
        let Some(Out::Text(adv)) = got.get(1) else {
            panic!("no advertise: {got:?}")
        };
        assert!(adv.contains("/camera/sim/calibration") && adv.contains("\"id\":1001"));
        hub.on_request(
            a,
            r#"{"op":"subscribe","subscriptions":[{"id":4,"channelId":1000},{"id":5,"channelId":1001}]}"#,
        );
        // The latched calibration arrives on subscribing; the video only once published.
        let got = frames(&mut rx);
        assert!(matches!(&got[..], [Out::Binary(f)] if f[1..5] == 5u32.to_le_bytes()));
        assert!(hub.wants_extra(0));
        hub.publish_extra(0, 9, b"{}");
        hub.publish_extra(7, 9, b"{}");
        let got = frames(&mut rx);
        assert!(matches!(&got[..], [Out::Binary(f)] if f[1..5] == 4u32.to_le_bytes()));
        assert_eq!(hub.stats().bad_requests, 0);
    }
}
