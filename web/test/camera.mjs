// The operator page's camera view in a real headless Chromium (Debian's `chromium`, whose
// WebCodecs decodes H.264) driven by playwright-core. Run by tests/tests/clients/camera_views.rs,
// which owns a real operator agent and a camera publisher (H.264 from teleop-camera, the
// capture-time code in every picture).
//
// Checks here: the page decodes and draws the stream on #video-canvas; the capture-time code is
// read back from the drawn canvas's pixels (40 blocks a row, b = width / 40, two rows, magic
// 0xA5, XOR) and matches the frame the page says it drew; the code against the draw time on the
// operator clock (the page's clock sync) is the glass-to-glass delay, reported per sample;
// #video-stale is hidden while pictures come; in (emulated) VR the screen shows and pictures
// keep coming, and the left controller's squeeze carries the screen; after the test stops the
// camera, #video-stale shows.
//
// Protocol as web/test/page.mjs: one JSON object per line; a line with "step" waits for "ok" on
// stdin; the last line has "result". Exit status 0 only if every check here passed.
//
// node camera.mjs URL [--samples N] [--chromium PATH]

import { chromium } from 'playwright-core';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import readline from 'node:readline';

const argv = process.argv.slice(2);
const url = argv[0];
const opt = (name, dflt) => {
  const i = argv.indexOf(name);
  return i >= 0 ? argv[i + 1] : dflt;
};
const executablePath = opt('--chromium', '/usr/bin/chromium');
const nSamples = Number(opt('--samples', '60'));
// --arm-check: around a move the test makes (steps `before_move`, `after_move`), report the drawn
// picture as a coarse luma grid, so the test can see where the picture changed.
const armCheck = argv.includes('--arm-check');

const out = (obj) => process.stdout.write(`${JSON.stringify(obj)}\n`);
const rl = readline.createInterface({ input: process.stdin });
const lines = rl[Symbol.asyncIterator]();
async function step(name, extra = {}) {
  out({ step: name, ...extra });
  const { value, done } = await lines.next();
  if (done) throw new Error(`the test closed stdin at step ${name}`);
  if (value.trim() !== 'ok') throw new Error(`step ${name}: ${value}`);
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

const checks = {};
const consoleErrors = [];
let context;
let failed = null;

async function waitFor(page, fn, what, timeoutMs = 30000, arg = null) {
  try {
    await page.waitForFunction(fn, arg, { timeout: timeoutMs, polling: 50 });
  } catch (e) {
    const v = await page.evaluate(() => JSON.stringify(window.teleop && window.teleop.video));
    throw new Error(`timed out waiting for ${what} (video: ${v}): ${e.message}`);
  }
}

// In the page: the drawn picture as GRID_W x GRID_H mean-luma cells (row-major, 0..255).
function lumaGrid() {
  const GRID_W = 64;
  const GRID_H = 48;
  const c = document.getElementById('video-canvas');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  const cw = c.width / GRID_W;
  const ch = c.height / GRID_H;
  const cells = [];
  for (let gy = 0; gy < GRID_H; gy += 1) {
    for (let gx = 0; gx < GRID_W; gx += 1) {
      let sum = 0;
      let n = 0;
      for (let y = Math.floor(gy * ch); y < Math.floor((gy + 1) * ch); y += 1) {
        for (let x = Math.floor(gx * cw); x < Math.floor((gx + 1) * cw); x += 1) {
          const o = (y * c.width + x) * 4;
          sum += 0.299 * d[o] + 0.587 * d[o + 1] + 0.114 * d[o + 2];
          n += 1;
        }
      }
      cells.push(Math.round(sum / Math.max(1, n)));
    }
  }
  return { w: GRID_W, h: GRID_H, width: c.width, height: c.height, cells };
}

// In the page: the capture-time code of the picture on #video-canvas, and what the page says it
// drew last. Pure pixel reading, independent of the page's own code.
function readCanvas() {
  const c = document.getElementById('video-canvas');
  const g = c.getContext('2d');
  const w = c.width;
  const b = Math.floor(w / 40);
  const d = g.getImageData(0, 0, w, 2 * b).data;
  const lo = Math.floor(b / 4);
  const hi = b - lo;
  const bit = (row, col) => {
    let sum = 0;
    let n = 0;
    for (let y = row * b + lo; y < row * b + hi; y += 1) {
      for (let x = col * b + lo; x < col * b + hi; x += 1) {
        const o = (y * w + x) * 4;
        sum += 0.299 * d[o] + 0.587 * d[o + 1] + 0.114 * d[o + 2];
        n += 1;
      }
    }
    return sum / n >= 128 ? 1n : 0n;
  };
  let r0 = 0n;
  let r1 = 0n;
  for (let i = 0; i < 40; i += 1) {
    r0 = (r0 << 1n) | bit(0, i);
    r1 = (r1 << 1n) | bit(1, i);
  }
  const magic = r0 >> 32n;
  const t = ((r0 & 0xffffffffn) << 32n) | (r1 >> 8n);
  let xor = 0n;
  for (let k = 0n; k < 8n; k += 1n) xor ^= (t >> (8n * k)) & 0xffn;
  const ok = magic === 0xa5n && xor === (r1 & 0xffn);
  const v = window.teleop.video;
  return {
    ok,
    t_ns: ok ? t.toString() : null,
    last: v.last,
    offset_ms: v.offsetMs,
    rtt_ms: v.rttMs,
    width: c.width,
    height: c.height,
  };
}

try {
  if (!fs.existsSync(executablePath)) {
    throw new Error(
      `${executablePath} is missing: install Chromium with \`apt-get update && apt-get install -y chromium\``,
    );
  }
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'teleop-chromium-'));
  context = await chromium.launchPersistentContext(profile, {
    executablePath,
    headless: true,
    viewport: { width: 1280, height: 720 },
    args: [
      '--no-sandbox',
      '--disable-gpu',
      '--disable-quic',
      '--no-first-run',
      '--disable-background-networking',
      '--disable-component-update',
      '--disable-sync',
      '--use-gl=angle',
      '--use-angle=swiftshader',
      '--enable-unsafe-swiftshader',
    ],
  });
  const page = context.pages()[0] || (await context.newPage());
  page.on('console', (m) => {
    if (m.type() === 'error') consoleErrors.push(m.text());
  });
  page.on('pageerror', (e) => consoleErrors.push(`pageerror: ${e.message}`));

  await page.goto(`${url}/?xr=emulate`);
  checks.webcodecs = await page.evaluate(() => typeof VideoDecoder === 'function');
  if (!checks.webcodecs) throw new Error('this Chromium has no WebCodecs VideoDecoder');
  await waitFor(
    page,
    () => window.teleop && window.teleop.video && window.teleop.video.drawn >= 30,
    'thirty drawn pictures',
    60000,
  );
  await waitFor(page, () => window.teleop.video.offsetMs !== null, 'the clock sync');
  checks.first = await page.evaluate(() => ({
    camera: window.teleop.video.camera,
    cameras: window.teleop.video.cameras,
    drawn: window.teleop.video.drawn,
    skipped: window.teleop.video.skipped,
    decodeErrors: window.teleop.video.decodeErrors,
    offset_ms: window.teleop.video.offsetMs,
    rtt_ms: window.teleop.video.rttMs,
    keyframeAsks: window.teleop.video.keyframeAsks || 0,
    maxRenderMs: window.teleop.timing.maxFrameMs,
    panelShown: !document.getElementById('video').hidden,
    selectorShown: !document.getElementById('camera-select').hidden,
  }));

  // Glass to glass: the code in the pixels against the draw time of that picture.
  const samples = [];
  let unreadable = 0;
  let mismatched = 0;
  for (let k = 0; k < nSamples; k += 1) {
    const r = await page.evaluate(readCanvas);
    if (!r.ok || !r.last) {
      unreadable += 1;
    } else {
      const codeNs = BigInt(r.t_ns);
      // The header's t_ns went through a JSON number (a double): equal to within a microsecond.
      const diffNs = Math.abs(Number(codeNs - BigInt(Math.round(r.last.t_ns))));
      if (diffNs > 1000) {
        mismatched += 1;
      } else {
        const delay = r.last.t_drawn_page_ms + r.offset_ms - Number(codeNs) / 1e6;
        samples.push({ seq: r.last.seq, delay_ms: delay });
      }
    }
    await sleep(97);
  }
  const delays = samples.map((s) => s.delay_ms).sort((a, b) => a - b);
  const q = (p) => delays[Math.min(delays.length - 1, Math.floor(p * delays.length))];
  checks.glass_to_glass = {
    n: delays.length,
    unreadable,
    mismatched,
    p50_ms: q(0.5),
    p99_ms: q(0.99),
    min_ms: delays[0],
    max_ms: delays[delays.length - 1],
  };
  if (delays.length < nSamples / 2) {
    throw new Error(`only ${delays.length} of ${nSamples} samples read the code: ${JSON.stringify(checks.glass_to_glass)}`);
  }
  if (mismatched > 0) throw new Error(`the pixels showed another frame than the page reported ${mismatched} times`);
  checks.stale_while_streaming = await page.evaluate(() => !document.getElementById('video-stale').hidden);
  if (checks.stale_while_streaming) throw new Error('#video-stale shows while pictures come');
  checks.age_text = await page.evaluate(() => document.getElementById('video-age').textContent);
  await step('drawn', { drawn: await page.evaluate(() => window.teleop.video.drawn) });
  if (armCheck) {
    await step('before_move', { grid: await page.evaluate(lumaGrid) });
    await sleep(500);
    await step('after_move', { grid: await page.evaluate(lumaGrid) });
  }

  // VR: the screen is shown in front of the operator and pictures keep coming.
  await page.click('#enter-vr');
  await waitFor(page, () => window.teleop.mode === 'vr', 'the VR session');
  const before = await page.evaluate(() => window.teleop.video.drawn);
  await sleep(1500);
  checks.vr = await page.evaluate((n) => ({
    screen: window.teleop.video.vrScreen,
    drawnSince: window.teleop.video.drawn - n,
  }), before);
  if (!checks.vr.screen || checks.vr.drawnSince <= 0) throw new Error(`VR: ${JSON.stringify(checks.vr)}`);
  // Grab the screen with the left squeeze, carry it 0.3 m to the left, let go.
  await page.evaluate(() => window.teleopXR.controllers.left.position.set(-0.3, 1.3, -0.5));
  await sleep(500);
  const at = await page.evaluate(() => window.teleop.video.screenPos);
  await page.evaluate(() => window.teleopXR.controllers.left.updateButtonValue('squeeze', 1));
  await sleep(500);
  await page.evaluate(() => window.teleopXR.controllers.left.position.set(-0.6, 1.3, -0.5));
  await waitFor(page, (x0) => window.teleop.video.screenPos[0] < x0 - 0.25, 'the screen to follow the left hand', 20000, at[0]);
  await page.evaluate(() => window.teleopXR.controllers.left.updateButtonValue('squeeze', 0));
  await sleep(500);
  await page.evaluate(() => window.teleopXR.controllers.left.position.set(-0.3, 1.3, -0.5));
  await sleep(800);
  checks.vr.screen_moved = await page.evaluate((a) => {
    const p = window.teleop.video.screenPos;
    return [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
  }, at);
  const [dx, dy, dz] = checks.vr.screen_moved;
  if (Math.abs(dx + 0.3) > 0.02 || Math.abs(dy) > 0.02 || Math.abs(dz) > 0.02) {
    throw new Error(`the screen moved ${JSON.stringify(checks.vr.screen_moved)}, not 0.3 m left and stayed`);
  }
  // The emulated headset's overlay covers the page now: the button is clicked from inside.
  await page.evaluate(() => document.getElementById('enter-vr').click());
  await waitFor(page, () => window.teleop.mode === 'desktop', 'the end of the VR session');

  // The camera stops: the banner shows.
  await step('stop_camera');
  await waitFor(
    page,
    () => !document.getElementById('video-stale').hidden,
    '#video-stale to show',
    10000,
  );
  checks.stale_text = await page.evaluate(() => document.getElementById('video-stale').textContent);
  checks.final = await page.evaluate(() => ({
    keyframeAsks: window.teleop.video.keyframeAsks || 0,
    maxRenderMs: window.teleop.timing.maxFrameMs,
    drawn: window.teleop.video.drawn,
    received: window.teleop.video.received,
    skipped: window.teleop.video.skipped,
    decodeErrors: window.teleop.video.decodeErrors,
  }));
} catch (e) {
  failed = e.message;
} finally {
  if (context) await context.close().catch(() => {});
}
out({ result: { ok: failed === null, error: failed, checks, console_errors: consoleErrors } });
rl.close();
process.exit(failed === null ? 0 : 1);
