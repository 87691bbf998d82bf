// The site's cameras on the operator page (docs/CONTRACT.md §5): the operator agent forwards
// each camera's H.264 access units on the page's origin, WebSocket `/camera/{name}`; this file
// decodes them with WebCodecs (VideoDecoder, optimizeForLatency, Annex B so no `description`),
// draws each picture on the 2D canvas #video-canvas in the decoder's output callback, and tells
// the agent when (`drawn`, page clock; the agent converts it to its clock and publishes
// CameraDrawn to the site). In VR the same canvas is the texture of a screen in front of the
// operator that the left controller's squeeze picks up and moves.
//
// Messages (operator/src/camera/wire.rs): binary = u32 big-endian header length N, N bytes of
// JSON header {seq, t_ns, keyframe, width, height, codec, codec_string, t_received_ns}, then
// the access unit. Text = JSON with a `type`: clock / clock_done / offset (an NTP-style clock
// sync: the agent learns this page's clock offset and tells it back), drawn, keyframe (the
// decoder fell behind or failed: the agent asks the site for an IDR), hello.
//
// The shown age is capture → now: (page now + offset to the operator clock) − t_ns, which
// assumes the site and operator clocks agree (the site's own ledger judges the draw reports
// through its clock sync with the operator). `#video-stale` shows past STALE_MS without a new
// picture.

import * as THREE from 'three';

const STALE_MS = 500;
const CAMERAS_POLL_MS = 2000;
const CLOCK_EVERY_MS = 2000;
const CLOCK_BURST = 8;
const DRAW_LOG = 300; // draws remembered for the tests (window.teleop.video.draws)
const MAX_DECODE_QUEUE = 5; // past this the page skips to the next IDR (and asks for one)
const KEYFRAME_ASK_MS = 1000; // the page asks for an IDR at most this often

const pageNow = () => performance.timeOrigin + performance.now();

export function startVideo({ scene, $, state }) {
  const panel = $('video');
  const canvas = $('video-canvas');
  const ctx = canvas.getContext('2d', { alpha: false });
  const select = $('camera-select');
  const stale = $('video-stale');
  const ageEl = $('video-age');

  const v = {
    cameras: [],
    camera: null,
    connected: false,
    offsetMs: null, // operator clock − page clock
    rttMs: null,
    received: 0,
    decoded: 0,
    drawn: 0,
    skipped: 0,
    decodeErrors: 0,
    last: null, // {seq, t_ns, t_received_ns, t_drawn_page_ms, width, height}
    lastDrawnAt: 0, // performance.now() of the newest draw
    draws: [],
  };
  state.video = v;

  let ws = null;
  let decoder = null;
  let codec = null;
  let needKey = true;
  let clockTimer = null;
  let keyframeAskedAt = -Infinity;
  const pending = new Map(); // chunk timestamp (seq) → header

  // ---- VR screen: a plane textured with the canvas, picked up by the left squeeze.
  const texture = new THREE.CanvasTexture(canvas);
  texture.colorSpace = THREE.SRGBColorSpace;
  const material = new THREE.MeshBasicMaterial({ map: texture, toneMapped: false });
  const screen = new THREE.Mesh(new THREE.PlaneGeometry(1, 1), material);
  screen.visible = false;
  screen.scale.set(0.8, 0.6, 1);
  scene.add(screen);
  let textureDirty = false;
  let grab = null; // the screen's pose in the grip's frame while held
  const gripM = new THREE.Matrix4();
  const screenM = new THREE.Matrix4();
  const tmpScale = new THREE.Vector3();

  // The decoder waits for an IDR: ask the agent for one (it rate-limits per camera too).
  function askKeyframe() {
    const now = performance.now();
    if (now - keyframeAskedAt < KEYFRAME_ASK_MS) return;
    if (ws && ws.readyState === WebSocket.OPEN) {
      keyframeAskedAt = now;
      v.keyframeAsks = (v.keyframeAsks || 0) + 1;
      ws.send(JSON.stringify({ type: 'keyframe' }));
    }
  }

  function resetDecoder() {
    if (decoder && decoder.state !== 'closed') {
      try {
        decoder.close();
      } catch {
        /* already closed */
      }
    }
    decoder = null;
    codec = null;
    needKey = true;
    pending.clear();
  }

  function onOutput(frame) {
    const h = pending.get(frame.timestamp);
    pending.delete(frame.timestamp);
    const w = frame.displayWidth;
    const ht = frame.displayHeight;
    if (canvas.width !== w || canvas.height !== ht) {
      canvas.width = w;
      canvas.height = ht;
      screen.scale.set(0.8, (0.8 * ht) / Math.max(w, 1), 1);
    }
    ctx.drawImage(frame, 0, 0, w, ht);
    frame.close();
    const tDrawn = pageNow();
    v.decoded += 1;
    v.lastDrawnAt = performance.now();
    textureDirty = true;
    if (!h) return;
    v.drawn += 1;
    v.last = {
      seq: h.seq,
      t_ns: h.t_ns,
      t_received_ns: h.t_received_ns,
      t_drawn_page_ms: tDrawn,
      width: w,
      height: ht,
    };
    v.draws.push({ seq: h.seq, t_ns: h.t_ns, t_drawn_page_ms: tDrawn });
    if (v.draws.length > DRAW_LOG) v.draws.shift();
    if (ws && ws.readyState === WebSocket.OPEN) {
      ws.send(JSON.stringify({ type: 'drawn', seq: h.seq, t_drawn_page_ms: tDrawn }));
    }
  }

  function onDecodeError(e) {
    v.decodeErrors += 1;
    console.warn(`video decoder: ${e.message}`);
    resetDecoder();
  }

  function onFrame(buf) {
    v.received += 1;
    const dv = new DataView(buf);
    if (buf.byteLength < 4) return;
    const n = dv.getUint32(0);
    if (4 + n > buf.byteLength) return;
    let h;
    try {
      h = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    } catch {
      return;
    }
    const au = new Uint8Array(buf, 4 + n);
    if (!decoder || decoder.state === 'closed' || codec !== h.codec_string) {
      if (!h.keyframe) {
        v.skipped += 1;
        askKeyframe();
        return;
      }
      resetDecoder();
      try {
        decoder = new VideoDecoder({ output: onOutput, error: onDecodeError });
        decoder.configure({ codec: h.codec_string, optimizeForLatency: true });
      } catch (e) {
        onDecodeError(e);
        return;
      }
      codec = h.codec_string;
    }
    if (needKey && !h.keyframe) {
      v.skipped += 1;
      askKeyframe();
      return;
    }
    if (decoder.decodeQueueSize > MAX_DECODE_QUEUE && !h.keyframe) {
      needKey = true;
      v.skipped += 1;
      askKeyframe();
      return;
    }
    needKey = false;
    pending.set(h.seq, h);
    if (pending.size > 120) pending.delete(pending.keys().next().value);
    try {
      decoder.decode(
        new EncodedVideoChunk({ type: h.keyframe ? 'key' : 'delta', timestamp: h.seq, data: au }),
      );
    } catch (e) {
      onDecodeError(e);
    }
  }

  function sendClock() {
    if (ws && ws.readyState === WebSocket.OPEN) {
      ws.send(JSON.stringify({ type: 'clock', t0_ms: pageNow() }));
    }
  }

  function onText(text) {
    let m;
    try {
      m = JSON.parse(text);
    } catch {
      return;
    }
    if (m.type === 'clock') {
      ws.send(JSON.stringify({ type: 'clock_done', id: m.id, t3_ms: pageNow() }));
    } else if (m.type === 'offset') {
      v.offsetMs = m.offset_ms;
      v.rttMs = m.rtt_ms;
    } else if (m.type === 'hello' && Array.isArray(m.cameras)) {
      listCameras(m.cameras.map((name) => ({ name })));
    }
  }

  function connect(name) {
    if (typeof VideoDecoder !== 'function') {
      // WebCodecs exists only in a secure context (https, or http on localhost).
      v.camera = name;
      ageEl.textContent = 'video needs WebCodecs: open the page over https (--web-tls)';
      return;
    }
    if (ws) {
      ws.onclose = null;
      ws.close();
    }
    clearInterval(clockTimer);
    resetDecoder();
    v.camera = name;
    v.connected = false;
    v.offsetMs = null;
    if (!name) return;
    const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
    const sock = new WebSocket(`${scheme}://${location.host}/camera/${name}`);
    sock.binaryType = 'arraybuffer';
    ws = sock;
    sock.onopen = () => {
      v.connected = true;
      // A burst to learn the offset quickly, then one exchange every CLOCK_EVERY_MS.
      for (let k = 0; k < CLOCK_BURST; k += 1) setTimeout(sendClock, 30 * k);
      clockTimer = setInterval(sendClock, CLOCK_EVERY_MS);
    };
    sock.onmessage = (e) => {
      if (typeof e.data === 'string') onText(e.data);
      else onFrame(e.data);
    };
    sock.onclose = () => {
      v.connected = false;
      clearInterval(clockTimer);
      if (ws === sock) setTimeout(() => ws === sock && connect(v.camera), 1000);
    };
  }

  function listCameras(list) {
    const names = list.map((c) => c.name).filter((n) => /^[a-z0-9_]{1,32}$/.test(n));
    const known = new Set([...v.cameras, ...names]);
    const all = [...known].sort();
    if (all.join(',') !== v.cameras.join(',')) {
      v.cameras = all;
      select.replaceChildren(
        ...all.map((n) => {
          const o = document.createElement('option');
          o.value = n;
          o.textContent = n;
          return o;
        }),
      );
    }
    select.hidden = v.cameras.length < 2;
    panel.hidden = v.cameras.length === 0;
    document.body.classList.toggle('has-video', v.cameras.length > 0);
    if (!v.camera && v.cameras.length) {
      const wanted = new URLSearchParams(location.search).get('camera');
      connect(v.cameras.includes(wanted) ? wanted : v.cameras[0]);
    }
    select.value = v.camera || '';
  }

  select.addEventListener('change', () => connect(select.value));

  async function pollCameras() {
    try {
      const r = await fetch('/cameras', { cache: 'no-store' });
      if (r.ok) {
        const body = await r.json();
        if (Array.isArray(body.cameras)) listCameras(body.cameras);
      }
    } catch {
      /* the agent is restarting: next poll */
    }
    setTimeout(pollCameras, CAMERAS_POLL_MS);
  }
  pollCameras();

  return {
    // Called with the HUD (10 Hz): age and the stale banner.
    hud(now) {
      v.vrScreen = screen.visible;
      v.screenPos = screen.position.toArray();
      if (!v.camera || typeof VideoDecoder !== 'function') return;
      const since = v.lastDrawnAt ? now - v.lastDrawnAt : Infinity;
      const isStale = since > STALE_MS;
      stale.hidden = !isStale;
      stale.textContent = v.lastDrawnAt
        ? `video stale: no new picture for ${(since / 1000).toFixed(1)} s`
        : 'video stale: waiting for the first picture';
      material.color.set(isStale ? 0xff7070 : 0xffffff);
      if (v.last && v.offsetMs !== null) {
        const age = pageNow() + v.offsetMs - v.last.t_ns / 1e6;
        const drawnAfter = v.last.t_drawn_page_ms + v.offsetMs - v.last.t_ns / 1e6;
        v.ageMs = age;
        ageEl.textContent = `${v.camera}: age ${age.toFixed(0)} ms (drawn ${drawnAfter.toFixed(0)} ms after capture)`;
      } else {
        ageEl.textContent = `${v.camera}: ${v.connected ? 'clock sync…' : 'connecting'}`;
      }
    },
    // Entering VR: the screen 1.3 m ahead, left of the arm, at eye height.
    enterVr() {
      screen.position.set(-0.35, 1.4, -1.3);
      screen.quaternion.identity();
      screen.visible = v.cameras.length > 0;
    },
    exitVr() {
      screen.visible = false;
      grab = null;
    },
    // Each XR frame: the left controller's squeeze carries the screen.
    xrInput(frame, refSpace) {
      for (const source of frame.session.inputSources) {
        if (source.handedness !== 'left' || !source.gripSpace || !source.gamepad) continue;
        const pose = frame.getPose(source.gripSpace, refSpace);
        if (!pose) continue;
        const b = source.gamepad.buttons;
        const squeeze = Boolean(b[1] && b[1].pressed);
        gripM.fromArray(pose.transform.matrix);
        if (squeeze && !grab) {
          screen.updateMatrix();
          grab = gripM.clone().invert().multiply(screen.matrix);
        } else if (!squeeze) {
          grab = null;
        }
        if (grab) {
          screenM.multiplyMatrices(gripM, grab);
          screenM.decompose(screen.position, screen.quaternion, tmpScale);
        }
      }
    },
    // Whether a camera stream is open (the page then spares it some of the main thread).
    active() {
      return v.connected;
    },
    // Before each render: upload the canvas only when a new picture was drawn.
    beforeRender() {
      if (textureDirty && screen.visible) {
        texture.needsUpdate = true;
        textureDirty = false;
      }
    },
    screen,
  };
}
