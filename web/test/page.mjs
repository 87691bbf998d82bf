// Drives the operator page in a real headless Chromium (Debian's `chromium`) with
// playwright-core, the page's WebXR emulated by iwer (`?xr=emulate`). Run by the Rust test
// tests/tests/clients/web_page.rs, which owns a real site (embedded simulator) and operator and
// checks the arm through its own Zenoh subscriber.
//
// Protocol: this script prints one JSON object per line on stdout. A line with "step" waits for
// one line on stdin from the test ("ok" or a JSON object with "error") before going on. The last
// line has "result". Exit status 0 only if every check here passed.
//
// node page.mjs URL [--screenshot FILE] [--chromium PATH]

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
const screenshot = opt('--screenshot', null);
const executablePath = opt('--chromium', '/usr/bin/chromium');

const out = (obj) => process.stdout.write(`${JSON.stringify(obj)}\n`);
const rl = readline.createInterface({ input: process.stdin });
const lines = rl[Symbol.asyncIterator]();
// Returns the test's answer: "ok", or "retry" (the site held for a reason of its own, e.g. a
// starved watchdog on a loaded machine: the move is done again).
async function step(name, extra = {}) {
  out({ step: name, ...extra });
  const { value, done } = await lines.next();
  if (done) throw new Error(`the test closed stdin at step ${name}`);
  const answer = value.trim();
  if (answer !== 'ok' && answer !== 'retry') throw new Error(`step ${name}: ${value}`);
  return answer;
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

const checks = {};
const consoleErrors = [];
let context;
let failed = null;

async function waitFor(page, fn, what, timeoutMs = 20000) {
  try {
    await page.waitForFunction(fn, null, { timeout: timeoutMs, polling: 100 });
  } catch (e) {
    const why = await page.evaluate(() => document.getElementById('why')?.textContent);
    throw new Error(`timed out waiting for ${what} (page says: ${why}): ${e.message}`);
  }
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
    viewport: { width: 1100, height: 700 },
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
  // Nothing may be fetched from anywhere but the agent (no CDN).
  const foreign = [];
  page.on('request', (r) => {
    if (!r.url().startsWith(url)) foreign.push(r.url());
  });

  await page.goto(`${url}/?xr=emulate`);
  await waitFor(
    page,
    () =>
      window.teleop &&
      window.teleop.connected &&
      window.teleop.joints &&
      window.teleop.measured &&
      window.teleop.status &&
      document.getElementById('why').textContent === 'arm loaded',
    'rosbridge, joint states and the URDF',
  );
  await sleep(800);

  // Non-blank WebGL canvas: pixels that differ from the clear colour, and arm-white ones.
  checks.pixels = await page.evaluate(() => {
    const c = document.getElementById('view');
    const w = 320;
    const h = Math.round((c.height / c.width) * w);
    const off = document.createElement('canvas');
    off.width = w;
    off.height = h;
    const g = off.getContext('2d');
    g.drawImage(c, 0, 0, w, h);
    const d = g.getImageData(0, 0, w, h).data;
    let differ = 0;
    let bright = 0;
    for (let i = 0; i < d.length; i += 4) {
      const dr = Math.abs(d[i] - 0x20) + Math.abs(d[i + 1] - 0x24) + Math.abs(d[i + 2] - 0x2a);
      if (dr > 40) differ += 1;
      if (d[i] > 170 && d[i + 1] > 170 && d[i + 2] > 170) bright += 1;
    }
    const gl = c.getContext('webgl2') || c.getContext('webgl');
    return { differ, bright, total: w * h, renderer: gl ? gl.getParameter(gl.RENDERER) : null };
  });
  if (checks.pixels.differ < 0.01 * checks.pixels.total || checks.pixels.bright < 50) {
    throw new Error(`the canvas looks blank: ${JSON.stringify(checks.pixels)}`);
  }

  // Joint values as shown in the HUD, for the test to compare with its Zenoh subscriber.
  const shown = await page.evaluate(() =>
    [...document.querySelectorAll('[data-joint]')].map((td) => Number(td.textContent)),
  );
  await step('joints', { shown });
  const hud = await page.evaluate(() => ({
    state: document.getElementById('state').textContent,
    holder: document.getElementById('holder').textContent,
    latency: document.getElementById('latency').textContent,
    speed: document.getElementById('speed').textContent,
    force: document.getElementById('force').textContent,
    ages: [...document.querySelectorAll('[data-age]')].map((td) => [td.dataset.age, td.textContent]),
  }));
  checks.hud = hud;

  // Desktop: hold C (clutch), six presses of W (+x, 5 mm each), hold, then release.
  await page.locator('#view').click({ position: { x: 600, y: 350 } });
  checks.desktop_attempts = 0;
  for (;;) {
    checks.desktop_attempts += 1;
    await step('desktop_before');
    await page.keyboard.down('c');
    await sleep(400);
    for (let i = 0; i < 6; i += 1) {
      await page.keyboard.press('w');
      await sleep(60);
    }
    // Mid-move: the target ghost ahead, the commanded and predicted ones between it and the arm.
    if (screenshot) {
      fs.mkdirSync(path.dirname(screenshot), { recursive: true });
      await page.screenshot({ path: screenshot });
    }
    await sleep(2500);
    await waitFor(page, () => window.teleop.received.predicted !== undefined, 'a predicted pose');
    checks.desktop_clutch = await page.evaluate(() => document.getElementById('clutch').textContent);
    const answer = await step('desktop_moved', {
      state: await page.evaluate(() => window.teleop.status && window.teleop.status.state),
      sent: await page.evaluate(() => window.teleop.sentPoses),
      timing: await page.evaluate(() => window.teleop.timing),
    });
    if (answer === 'ok') break;
    await page.keyboard.up('c');
    await sleep(800);
  }
  await page.keyboard.up('c');
  await sleep(1500);
  await step('desktop_released');

  // VR: "Enter VR" starts an immersive-vr session in the emulator; the right controller with
  // squeeze held moves 30 mm forward (XR −z); releasing squeeze holds even as it moves back.
  await page.getByRole('button', { name: 'Enter VR' }).click();
  await waitFor(
    page,
    () => window.teleopXR && window.teleopXR.activeSession && window.teleop.mode === 'vr',
    'an immersive-vr session',
  );
  checks.vr_session = await page.evaluate(() => ({
    mode: window.teleop.mode,
    active: Boolean(window.teleopXR.activeSession),
  }));
  await waitFor(page, () => window.teleop.xr.posed > 10, 'XR frames with a posed right controller');
  checks.vr_attempts = 0;
  const setRight = (dz) =>
    page.evaluate((d) => window.teleopXR.controllers.right.position.set(0.25, 1.5, -0.4 - d), dz);
  for (;;) {
    checks.vr_attempts += 1;
    await step('vr_before');
    const posesBefore = await page.evaluate(() => window.teleop.sentPoses);
    await page.evaluate(() => window.teleopXR.controllers.right.updateButtonValue('squeeze', 1));
    await sleep(400);
    for (let i = 1; i <= 10; i += 1) {
      await setRight(0.003 * i);
      await sleep(30);
    }
    await sleep(2500);
    checks.vr_poses_sent = (await page.evaluate(() => window.teleop.sentPoses)) - posesBefore;
    const answer = await step('vr_moved', {
      xr: await page.evaluate(() => window.teleop.xr),
      poses: checks.vr_poses_sent,
    });
    if (answer === 'ok') break;
    await page.evaluate(() => window.teleopXR.controllers.right.updateButtonValue('squeeze', 0));
    await sleep(300);
    await setRight(0);
    await sleep(800);
  }
  await page.evaluate(() => window.teleopXR.controllers.right.updateButtonValue('squeeze', 0));
  await sleep(300);
  await page.evaluate(() => window.teleopXR.controllers.right.position.set(0.25, 1.5, -0.4));
  await sleep(1200);
  await step('vr_released');
  // The emulator's canvas covers the page during the session, so the button is pressed from
  // script (a headset user ends the session from the browser's own menu).
  await page.evaluate(() => document.getElementById('enter-vr').click());
  await waitFor(page, () => window.teleop.mode === 'desktop', 'the end of the VR session');

  // E-stop: the button, then (after the test resets the site) the space key.
  await page.getByRole('button', { name: 'E-stop' }).click();
  await step('estop_button');
  await waitFor(page, () => document.getElementById('state').textContent === 'idle', 'idle after reset');
  await page.locator('#view').click({ position: { x: 600, y: 350 } });
  await page.keyboard.press('Space');
  await step('estop_key');
  await waitFor(page, () => document.getElementById('state').textContent === 'estop', 'estop in the HUD');

  checks.foreign_requests = foreign;
  if (foreign.length > 0) throw new Error(`requests off the agent: ${foreign.join(', ')}`);
} catch (e) {
  failed = e.message || String(e);
}
if (context) await context.close();
const ok = failed === null && consoleErrors.length === 0;
out({ result: { ok, failed, console_errors: consoleErrors, checks } });
rl.close();
process.exit(ok ? 0 : 1);
