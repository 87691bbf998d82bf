// What a Foxglove viewer needs of a `foxglove.CompressedVideo` channel, checked message by
// message for foxglove_view.cjs (live) and mcap_check.cjs (recording): the JSON fields, the
// base64 `data` as an H.264 Annex B access unit (start code first; the NAL unit types it holds,
// so a keyframe can be told to carry SPS, PPS and an IDR slice), and the message stamp against
// the channel's log time. Only counts and a small sample leave here, never the picture.
"use strict";

// nal_unit_type of every NAL unit in an Annex B byte stream (3- or 4-byte start codes).
function nalTypes(bytes) {
  const types = [];
  for (let i = 0; i + 3 < bytes.length; i += 1) {
    if (bytes[i] === 0 && bytes[i + 1] === 0 && bytes[i + 2] === 1) {
      types.push(bytes[i + 3] & 0x1f);
      i += 3;
    }
  }
  return types;
}

function startsWithStartCode(b) {
  return (b.length > 3 && b[0] === 0 && b[1] === 0 && b[2] === 1) ||
    (b.length > 4 && b[0] === 0 && b[1] === 0 && b[2] === 0 && b[3] === 1);
}

function stampNs(ts) {
  if (!ts || !Number.isInteger(ts.sec) || !Number.isInteger(ts.nsec)) return null;
  return (BigInt(ts.sec) * 1000000000n + BigInt(ts.nsec)).toString();
}

// Per-topic tallies of the checks above.
class VideoStats {
  constructor() {
    this.messages = 0;
    this.annexb = 0;          // `data` decodes from base64 and starts with a start code
    this.formats = [];        // distinct `format` values
    this.frame_ids = [];      // distinct `frame_id` values
    this.stamped = 0;         // `timestamp` is {sec, nsec} and equals the log time
    this.keyframes = 0;       // `keyframe: true`
    this.idr_complete = 0;    // keyframes holding SPS (7), PPS (8) and an IDR slice (5)
    this.flag_mismatches = 0; // `keyframe` disagrees with the presence of an IDR slice
    this.seq_backwards = 0;   // `seq` not above the previous message's
    this.first_keyframe = null;
    this.sample = null;
    this.lastSeq = null;
  }

  add(msg, logTimeNs) {
    this.messages += 1;
    if (!this.formats.includes(msg.format)) this.formats.push(msg.format);
    if (!this.frame_ids.includes(msg.frame_id)) this.frame_ids.push(msg.frame_id);
    const stamp = stampNs(msg.timestamp);
    if (stamp !== null && stamp === logTimeNs.toString()) this.stamped += 1;
    const bytes = typeof msg.data === "string" ? Buffer.from(msg.data, "base64") : Buffer.alloc(0);
    // Buffer.from ignores characters outside the alphabet: re-encoding must give the text back.
    const isBase64 = typeof msg.data === "string" && bytes.toString("base64") === msg.data;
    const types = nalTypes(bytes);
    if (isBase64 && startsWithStartCode(bytes)) this.annexb += 1;
    const hasIdr = types.includes(5);
    if (msg.keyframe === true) {
      this.keyframes += 1;
      if (hasIdr && types.includes(7) && types.includes(8)) this.idr_complete += 1;
    }
    if ((msg.keyframe === true) !== hasIdr) this.flag_mismatches += 1;
    if (this.lastSeq !== null && !(msg.seq > this.lastSeq)) this.seq_backwards += 1;
    this.lastSeq = msg.seq;
    if (this.first_keyframe === null) this.first_keyframe = msg.keyframe === true;
    if (this.sample === null) {
      this.sample = { format: msg.format, frame_id: msg.frame_id, timestamp: msg.timestamp,
                      seq: msg.seq, keyframe: msg.keyframe, data_bytes: bytes.length,
                      nal_types: types, has_data: typeof msg.data === "string" };
    }
  }

  toJSON() {
    const { lastSeq, ...rest } = this;
    return rest;
  }
}

module.exports = { VideoStats, nalTypes };
