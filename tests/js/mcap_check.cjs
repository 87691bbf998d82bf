// Opens a Teleop recording the way Foxglove does: @mcap/core's McapIndexedReader (summary,
// chunk indexes, seeking reads; lz4 chunks through lz4js). Checks every channel has a
// jsonschema schema, decodes every message as JSON, prints one JSON summary; exit 1 on any
// problem. `foxglove.CompressedVideo` channels are checked message by message (video.cjs) into
// `video[topic]`; the `/tf` parent/child pairs of every message are collected in `tf_frames`.
//
// usage: node mcap_check.cjs FILE.mcap
"use strict";
const fs = require("fs/promises");
const { McapIndexedReader } = require("@mcap/core");
const lz4 = require("lz4js");
const { VideoStats } = require("./video.cjs");

async function main() {
  const file = await fs.open(process.argv[2], "r");
  const size = BigInt((await file.stat()).size);
  const readable = {
    size: async () => size,
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      await file.read(buf, 0, Number(length), Number(offset));
      return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
    },
  };
  const decompressHandlers = {
    lz4: (buffer, decompressedSize) => Uint8Array.from(lz4.decompress(buffer, Number(decompressedSize))),
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const out = { library: reader.header.library, chunk_indexes: reader.chunkIndexes.length,
                statistics: reader.statistics ? Number(reader.statistics.messageCount) : null,
                channels: [], counts: {}, errors: [], metadata: [], samples: {},
                video: {}, tf_frames: [] };
  const schemaOf = new Map();
  const tfSeen = new Set();
  for (const c of reader.channelsById.values()) {
    const s = reader.schemasById.get(c.schemaId);
    const entry = { topic: c.topic, messageEncoding: c.messageEncoding,
                    schemaName: s ? s.name : null, schemaEncoding: s ? s.encoding : null };
    if (!s || s.encoding !== "jsonschema") out.errors.push(`${c.topic}: no jsonschema schema`);
    else {
      try { JSON.parse(new TextDecoder().decode(s.data)); }
      catch (e) { out.errors.push(`${c.topic}: schema is not JSON: ${e.message}`); }
    }
    out.channels.push(entry);
    schemaOf.set(c.topic, entry.schemaName);
  }
  for (const idx of reader.metadataIndexes) out.metadata.push(idx.name);
  const decoder = new TextDecoder();
  let total = 0;
  let last = -1n;
  for await (const m of reader.readMessages()) {
    const c = reader.channelsById.get(m.channelId);
    total += 1;
    if (m.logTime < last) out.errors.push(`log time goes back at message ${total}`);
    last = m.logTime;
    let msg;
    try { msg = JSON.parse(decoder.decode(m.data)); }
    catch (e) { out.errors.push(`${c.topic}: ${e.message}`); continue; }
    out.counts[c.topic] = (out.counts[c.topic] || 0) + 1;
    if (c.topic === "/tf") {
      const pairs = msg.transforms.map((x) => [x.parent_frame_id, x.child_frame_id]);
      for (const p of pairs) {
        const k = JSON.stringify(p);
        if (!tfSeen.has(k)) { tfSeen.add(k); out.tf_frames.push(p); }
      }
      // The first message of the robot's tree (the cameras' fixed frames come in one of their own).
      if (!("/tf" in out.samples) && pairs.some(([, child]) => !child.startsWith("camera_"))) {
        out.samples["/tf"] = pairs;
      }
    } else if (schemaOf.get(c.topic) === "foxglove.CompressedVideo") {
      if (!(c.topic in out.video)) out.video[c.topic] = new VideoStats();
      out.video[c.topic].add(msg, m.logTime);
    } else if (schemaOf.get(c.topic) === "foxglove.CameraCalibration" && !(c.topic in out.samples)) {
      out.samples[c.topic] = msg;
    } else if (c.topic === "/robot_description") {
      out.samples["/robot_description"] = { has_robot: msg.data.includes("<robot"), log_time: m.logTime.toString() };
    } else if (c.topic === "/site/measured" && !(c.topic in out.samples)) {
      out.samples[c.topic] = msg;
    }
  }
  out.messages = total;
  if (out.statistics !== null && out.statistics !== total) {
    out.errors.push(`statistics say ${out.statistics} messages, read ${total}`);
  }
  await file.close();
  process.stdout.write(JSON.stringify(out) + "\n");
  process.exit(out.errors.length === 0 ? 0 : 1);
}

main().catch((e) => {
  process.stdout.write(JSON.stringify({ fatal: String(e && e.stack || e) }) + "\n");
  process.exit(1);
});
