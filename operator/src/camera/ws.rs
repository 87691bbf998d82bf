//! One browser viewer's WebSocket, `/camera/{name}` (upgraded by [`crate::web`] after its
//! Origin check; the messages are in [`super::wire`]).
//!
//! On open: the viewer is registered with the hub (at most [`super::service::MAX_VIEWERS`]),
//! greeted with the camera list, and a keyframe is asked for, so its first frame is the next
//! IDR. A writer task sends the viewer's control messages first, then its queued frames, and
//! logs each frame sent (for the draw reports). The reader answers clock requests, finishes
//! clock exchanges, and turns draw reports into `CameraDrawn` on the operator clock.
//!
//! Owns: the socket's two tasks. Must never: block the hub (the writer only pops), trust a
//! page's draw report for a frame it was not sent, or publish one before the page's clock
//! offset is known.

use std::net::SocketAddr;
use std::sync::Arc;

use futures_util::{SinkExt, StreamExt};
use teleop_protocol::camera::{CameraDrawn, CameraName};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

use super::service::{CameraHub, Control, Viewer, wall_ms};
use super::wire::{self, PageMessage};

enum Out {
    Text(String),
    Frame(Arc<super::viewer::FrameMsg>),
}

fn next_out(v: &Viewer) -> Option<Out> {
    let mut s = v.state();
    if let Some(c) = s.control.pop_front() {
        return Some(Out::Text(match c {
            Control::Text(t) => t,
            Control::ClockReply { id, t0_ms, t1_ms } => {
                let t2_ms = s.clock.replied(id, wall_ms()).unwrap_or(t1_ms);
                wire::clock_reply(id, t0_ms, t1_ms, t2_ms)
            }
        }));
    }
    let f = s.queue.pop()?;
    s.sent.sent(f.seq, f.t_received_ns);
    Some(Out::Frame(f))
}

impl CameraHub {
    /// Serves one viewer of camera `name` on an upgraded socket until it closes.
    pub async fn serve_viewer<S>(&self, ws: WebSocketStream<S>, name: CameraName, peer: SocketAddr)
    where
        S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let (mut sink, mut source) = ws.split();
        let Some(v) = self.register_viewer(&name) else {
            tracing::warn!(%peer, "camera viewer refused: too many viewers");
            let close = CloseFrame {
                code: CloseCode::Again,
                reason: "too many camera viewers".into(),
            };
            let _ = sink.send(Message::Close(Some(close))).await;
            return;
        };
        tracing::info!(%peer, camera = %name, viewer = v.id, "camera viewer connected");
        let names: Vec<String> = self.cameras().into_iter().map(|c| c.name).collect();
        v.push_control(Control::Text(wire::hello_message(name.as_str(), &names)));
        self.want_keyframe(&name);

        let wv = v.clone();
        let mut writer = tokio::spawn(async move {
            loop {
                let msg = match next_out(&wv) {
                    Some(Out::Text(t)) => Message::text(t),
                    Some(Out::Frame(f)) => Message::Binary(f.bytes.clone()),
                    None => {
                        wv.wake.notified().await;
                        continue;
                    }
                };
                if let Err(e) = sink.send(msg).await {
                    tracing::debug!(error = %e, "camera viewer send failed");
                    return;
                }
            }
        });

        loop {
            let msg = tokio::select! {
                m = source.next() => m,
                _ = &mut writer => break,
            };
            match msg {
                Some(Ok(Message::Text(t))) => self.on_text(&v, t.as_str()),
                Some(Ok(Message::Binary(_))) => v.state().refused += 1,
                Some(Ok(Message::Close(_))) | None => break,
                Some(Ok(_)) => {}
                Some(Err(e)) => {
                    tracing::debug!(%peer, error = %e, "camera viewer read error");
                    break;
                }
            }
        }
        writer.abort();
        self.unregister_viewer(v.id);
        tracing::info!(%peer, camera = %name, viewer = v.id, "camera viewer disconnected");
    }

    fn on_text(&self, v: &Viewer, text: &str) {
        let t1_ms = wall_ms();
        let msg = match wire::parse_page_message(text) {
            Ok(m) => m,
            Err(e) => {
                let mut s = v.state();
                s.refused += 1;
                if s.refused.is_power_of_two() {
                    tracing::debug!(error = %e, count = s.refused, "camera viewer message refused");
                }
                return;
            }
        };
        match msg {
            PageMessage::Clock { t0_ms } => {
                let id = v.state().clock.on_request(t0_ms, t1_ms, t1_ms);
                if let Ok(id) = id {
                    v.push_control(Control::ClockReply { id, t0_ms, t1_ms });
                }
            }
            PageMessage::ClockDone { id, t3_ms } => {
                let est = {
                    let mut s = v.state();
                    s.clock.on_done(id, t3_ms).ok().and(s.clock.estimate())
                };
                if let Some(e) = est {
                    v.push_control(Control::Text(wire::offset_message(e.offset_ms, e.rtt_ms)));
                }
            }
            PageMessage::Drawn {
                seq,
                t_drawn_page_ms,
            } => {
                let report = {
                    let mut s = v.state();
                    let t_drawn_ns = s.clock.to_operator_ns(t_drawn_page_ms);
                    match t_drawn_ns {
                        Some(t) => s.sent.drawn(seq).map(|rx| (t, rx)),
                        None => None,
                    }
                    .map(|(t_drawn_ns, t_received_ns)| {
                        s.drawn += 1;
                        CameraDrawn {
                            name: v.camera.to_string(),
                            seq,
                            t_drawn_ns,
                            t_received_ns: Some(t_received_ns),
                        }
                    })
                };
                match report {
                    Some(d) => {
                        self.publish_drawn(d);
                    }
                    None => v.state().refused += 1,
                }
            }
        }
    }
}
