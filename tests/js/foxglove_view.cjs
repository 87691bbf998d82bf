// A Foxglove viewer made of the official client: @foxglove/ws-protocol's FoxgloveClient over
// the `ws` WebSocket. Connects to a Teleop --foxglove server, records serverInfo and the
// advertised channels, subscribes, decodes every message as JSON, and prints one JSON summary.
// `foxglove.CompressedVideo` channels are checked message by message (video.cjs) into
// `video[topic]`; the `/tf` parent/child pairs of every message are collected in `tf_frames`.
//
// usage: node foxglove_view.cjs ws://HOST:PORT [--topics /a,/b] [--min N] [--timeout-s S]
//                                               [--window-s S] [--keyframes K]
// Ends when every subscribed topic has --min messages (one for a latched channel: the robot
// description and camera calibrations), every video channel --keyframes keyframes, and
// --window-s has passed since the first message (when given); or at --timeout-s (exit 1:
// something missing).
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const { VideoStats } = require("./video.cjs");

function arg(name, dflt) {
  const i = process.argv.indexOf(name);
  return i > 0 ? process.argv[i + 1] : dflt;
}
const url = process.argv[2];
const wanted = arg("--topics", "");
const min = Number(arg("--min", "1"));
const timeoutS = Number(arg("--timeout-s", "20"));
const windowS = Number(arg("--window-s", "0"));
const keyframes = Number(arg("--keyframes", "0"));
const VIDEO = "foxglove.CompressedVideo";
const LATCHED = ["std_msgs/String", "foxglove.CameraCalibration"];

const out = { server: null, channels: [], subscribed: [], counts: {}, first_ns: {}, last_ns: {},
              decode_errors: [], status: [], samples: {}, video: {}, tf_frames: [] };
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const bySub = new Map();
const schemaOf = new Map();
const tfSeen = new Set();
const decoder = new TextDecoder();
let firstAt = null;

function finish(code) {
  out.protocol = ws.protocol;
  process.stdout.write(JSON.stringify(out) + "\n");
  try { client.close(); } catch (_) { /* already closed */ }
  process.exit(code);
}

function done() {
  if (out.subscribed.length === 0) return false;
  // The robot description and the calibrations are latched: one message per subscription.
  const need = (t) => (LATCHED.includes(schemaOf.get(t)) ? 1 : min);
  if (!out.subscribed.every((t) => (out.counts[t] || 0) >= need(t))) return false;
  const videoTopics = out.subscribed.filter((t) => schemaOf.get(t) === VIDEO);
  if (!videoTopics.every((t) => out.video[t] && out.video[t].keyframes >= keyframes)) return false;
  return windowS <= 0 || (firstAt !== null && Date.now() - firstAt >= windowS * 1000);
}

client.on("serverInfo", (info) => { out.server = info; });
client.on("status", (s) => { out.status.push(s); });
client.on("error", (e) => { out.decode_errors.push(`client error: ${e && e.message}`); });
client.on("close", () => finish(done() ? 0 : 1));
client.on("advertise", (channels) => {
  for (const c of channels) {
    let schemaOk = true;
    try { JSON.parse(c.schema); } catch (_) { schemaOk = false; }
    out.channels.push({ id: c.id, topic: c.topic, encoding: c.encoding, schemaName: c.schemaName,
                        schemaEncoding: c.schemaEncoding, schemaParses: schemaOk });
    schemaOf.set(c.topic, c.schemaName);
    const take = wanted === "" || wanted.split(",").includes(c.topic);
    if (take) {
      bySub.set(client.subscribe(c.id), c.topic);
      out.subscribed.push(c.topic);
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const topic = bySub.get(subscriptionId);
  if (topic === undefined) {
    out.decode_errors.push(`message for unknown subscription ${subscriptionId}`);
    return;
  }
  if (firstAt === null) firstAt = Date.now();
  let msg;
  try {
    msg = JSON.parse(decoder.decode(data));
  } catch (e) {
    out.decode_errors.push(`${topic}: ${e.message}`);
    return;
  }
  out.counts[topic] = (out.counts[topic] || 0) + 1;
  const t = timestamp.toString();
  if (!(topic in out.first_ns)) out.first_ns[topic] = t;
  out.last_ns[topic] = t;
  if (topic === "/robot_description") {
    out.samples[topic] = { length: msg.data.length, has_robot: msg.data.includes("<robot"),
                           visuals: (msg.data.match(/<visual>/g) || []).length };
  } else if (topic === "/tf") {
    const pairs = msg.transforms.map((x) => [x.parent_frame_id, x.child_frame_id]);
    for (const p of pairs) {
      const k = JSON.stringify(p);
      if (!tfSeen.has(k)) { tfSeen.add(k); out.tf_frames.push(p); }
    }
    // The newest message of the robot's tree (the cameras' fixed frames come in one of their own).
    if (pairs.some(([, child]) => !child.startsWith("camera_"))) out.samples[topic] = pairs;
  } else if (schemaOf.get(topic) === VIDEO) {
    if (!(topic in out.video)) out.video[topic] = new VideoStats();
    out.video[topic].add(msg, timestamp);
  } else if (!(topic in out.samples)) {
    out.samples[topic] = msg;
  }
  if (done()) finish(0);
});

setTimeout(() => finish(done() ? 0 : 1), timeoutS * 1000);
