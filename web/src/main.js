// The operator's browser page (docs/CONTRACT.md §7 `--web`): one more rosbridge client of
// teleop-operator, on the page's own origin (`/rosbridge`, so https gives wss with the same
// certificate). It reads /joint_states, /teleop/ee_pose, /wrench, /teleop/status, the ghosts
// (/teleop/site_target, /teleop/commanded_pose, /teleop/predicted_pose) and the URDF
// (`/rosapi/get_param robot_description`); it drives exactly as the Unity client does, with
// /teleop/target_pose (the virtual end-effector copy in the base frame), /teleop/engage (the
// clutch), /teleop/gripper and /teleop/estop (docs/UNITY.md). The agent does the rest (delta
// since clutch-in, scale, lease gating, keep-alive, watchdogs).
//
// The site's cameras (video.js): a 2D canvas beside the 3D view, a movable screen in VR, fed by
// the agent's `/camera/{name}` WebSocket and decoded with WebCodecs.
//
// `?xr=emulate` installs Meta's WebXR emulator (iwer) before anything looks at navigator.xr:
// the tests drive the emulated headset and controllers through `window.teleopXR`.

import * as THREE from 'three';
import URDFLoader from 'urdf-loader';
import { Ros, Topic, Param } from 'roslib';
import { XRDevice, metaQuest3 } from 'iwer';
import { startVideo } from './video.js';

const params = new URLSearchParams(location.search);
const emulated = params.get('xr') === 'emulate';
if (emulated) {
  const device = new XRDevice(metaQuest3);
  // One view instead of two: the emulated headset renders in software.
  device.stereoEnabled = false;
  device.installRuntime({ forceInstall: true });
  window.teleopXR = device;
}

// ---------------------------------------------------------------------------------------------
// State shown and sent. Poses are in the robot base frame (x forward, y left, z up, metres).

const STEP_M = 0.005; // one key press while clutched
const DRAG_M_PER_PX = 0.0005; // mouse drag while clutched
const SEND_HZ = 60; // desktop pose samples (VR sends at the XR frame rate)

const state = {
  connected: false,
  status: null,
  joints: null, // {name: position}
  measured: null, // {p: [x,y,z], q: [x,y,z,w]}
  received: {}, // kind → performance.now() of the newest message
  clutch: false,
  mode: 'desktop',
  hand: null, // desktop: the virtual end-effector copy being dragged
  gripper: 0,
  vrClutch: false,
  vrGripper: 0,
  vrEstopHeld: false,
  sentPoses: 0,
};
window.teleop = state;

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------------------------------------
// rosbridge

const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
const ros = new Ros({ url: `${scheme}://${location.host}/rosbridge` });
ros.on('connection', () => {
  state.connected = true;
  $('conn').textContent = 'connected';
  loadRobot();
});
ros.on('close', () => {
  state.connected = false;
  $('conn').textContent = 'disconnected';
});
ros.on('error', () => {
  $('conn').textContent = 'error';
});

const topic = (name, messageType, extra = {}) =>
  new Topic({ ros, name, messageType, queue_length: 1, ...extra });

const targetPub = topic('/teleop/target_pose', 'geometry_msgs/PoseStamped');
const engagePub = topic('/teleop/engage', 'std_msgs/Bool');
const gripperPub = topic('/teleop/gripper', 'std_msgs/Float32');
const estopPub = topic('/teleop/estop', 'std_msgs/String');

function stamp() {
  const ms = Date.now();
  return { sec: Math.floor(ms / 1000), nanosec: (ms % 1000) * 1e6 };
}

function sendPose(p, q) {
  targetPub.publish({
    header: { stamp: stamp(), frame_id: 'base' },
    pose: {
      position: { x: p[0], y: p[1], z: p[2] },
      orientation: { x: q[0], y: q[1], z: q[2], w: q[3] },
    },
  });
  state.sentPoses += 1;
}

function sendEngage(on) {
  engagePub.publish({ data: on });
}

function sendGripper(v) {
  gripperPub.publish({ data: v });
}

function estop(why) {
  estopPub.publish({ data: why });
  if (state.clutch) setClutch(false);
  $('why').textContent = `E-stop sent (${why})`;
}

const poseOf = (m) => ({
  p: [m.pose.position.x, m.pose.position.y, m.pose.position.z],
  q: [m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w],
});

topic('/joint_states', 'sensor_msgs/JointState').subscribe((m) => {
  const j = {};
  m.name.forEach((n, i) => {
    j[n] = m.position[i];
  });
  state.joints = j;
  state.received.joints = performance.now();
  if (robot) robot.setJointValues(j);
});
topic('/teleop/ee_pose', 'geometry_msgs/PoseStamped').subscribe((m) => {
  state.measured = poseOf(m);
  state.received.measured = performance.now();
  place(ghosts.measured, state.measured);
});
for (const [name, kind] of [
  ['/teleop/site_target', 'target'],
  ['/teleop/commanded_pose', 'commanded'],
  ['/teleop/predicted_pose', 'predicted'],
]) {
  topic(name, 'geometry_msgs/PoseStamped').subscribe((m) => {
    state.received[kind] = performance.now();
    place(ghosts[kind], poseOf(m));
  });
}
topic('/wrench', 'geometry_msgs/WrenchStamped').subscribe((m) => {
  const f = m.wrench.force;
  state.force = Math.hypot(f.x, f.y, f.z);
  state.received.wrench = performance.now();
});
topic('/teleop/status', 'std_msgs/String').subscribe((m) => {
  try {
    state.status = JSON.parse(m.data);
  } catch {
    return;
  }
  state.received.status = performance.now();
});

// ---------------------------------------------------------------------------------------------
// Scene: the robot base frame is z-up; three.js is y-up. `root` is the base frame.

const canvas = $('view');
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.xr.enabled = true;
renderer.xr.setReferenceSpaceType('local-floor');
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x20242a);
const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 50);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(2, 4, 3);
scene.add(sun);
const grid = new THREE.GridHelper(4, 40, 0x666666, 0x3a3f46);
scene.add(grid);

const video = startVideo({ scene, $, state });

const root = new THREE.Group();
root.rotation.x = -Math.PI / 2;
scene.add(root);

// A ghost is drawn over the arm (no depth test), so it stays visible inside the tool.
function ghost(color, radius, opacity) {
  const g = new THREE.Group();
  const ball = new THREE.Mesh(
    new THREE.SphereGeometry(radius, 24, 16),
    new THREE.MeshStandardMaterial({ color, transparent: true, opacity, depthTest: false }),
  );
  const axes = new THREE.AxesHelper(radius * 2.5);
  axes.material.depthTest = false;
  for (const o of [ball, axes]) {
    o.renderOrder = 10;
    g.add(o);
  }
  g.visible = false;
  root.add(g);
  return g;
}
const ghosts = {
  measured: ghost(0xffffff, 0.01, 0.6),
  target: ghost(0x3fb950, 0.03, 0.5),
  commanded: ghost(0xd29922, 0.024, 0.5),
  predicted: ghost(0x39c5cf, 0.036, 0.4),
};

function place(obj, pose) {
  obj.position.set(pose.p[0], pose.p[1], pose.p[2]);
  obj.quaternion.set(pose.q[0], pose.q[1], pose.q[2], pose.q[3]);
  obj.visible = true;
}

let robot = null;
function loadRobot() {
  if (robot) return;
  new Param({ ros, name: 'robot_description' }).get(
    (urdf) => {
      if (robot || typeof urdf !== 'string') return;
      robot = new URDFLoader().parse(urdf);
      root.add(robot);
      if (state.joints) robot.setJointValues(state.joints);
      $('why').textContent = 'arm loaded';
    },
    (err) => {
      $('why').textContent = `no robot_description: ${err}`;
      setTimeout(loadRobot, 1000);
    },
  );
}

// Desktop camera: in front of the arm and to its right, looking at the workspace.
camera.position.set(1.1, 0.8, 1.0);
camera.lookAt(0.3, 0.4, 0);

function resize() {
  // The 3D view's own box: the page gives the camera panel the right part when there is one.
  const w = canvas.clientWidth || window.innerWidth;
  const h = canvas.clientHeight || window.innerHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
new ResizeObserver(resize).observe(canvas);
resize();

// ---------------------------------------------------------------------------------------------
// Desktop input: clutch on a held key, moves by keys or mouse drag.

function setClutch(on) {
  if (on === state.clutch) return;
  if (on) {
    if (!state.measured) return; // nothing to anchor the copy to yet
    state.hand = { p: [...state.measured.p], q: [...state.measured.q] };
    sendPose(state.hand.p, state.hand.q);
  }
  state.clutch = on;
  sendEngage(on);
}

const KEYS = {
  KeyW: [0, 1],
  KeyS: [0, -1],
  KeyA: [1, 1],
  KeyD: [1, -1],
  KeyR: [2, 1],
  KeyF: [2, -1],
};

window.addEventListener('keydown', (e) => {
  if (e.code === 'Space') {
    e.preventDefault();
    if (!e.repeat) estop('E-stop key (browser)');
    return;
  }
  if (e.code === 'KeyC') {
    if (!e.repeat) setClutch(true);
    return;
  }
  if (e.code === 'KeyG' && !e.repeat) {
    state.gripper = state.gripper > 0.5 ? 0 : 1;
    sendGripper(state.gripper);
    return;
  }
  const k = KEYS[e.code];
  if (k && state.clutch && state.hand) {
    state.hand.p[k[0]] += k[1] * STEP_M;
    sendPose(state.hand.p, state.hand.q);
  }
});
window.addEventListener('keyup', (e) => {
  if (e.code === 'KeyC') setClutch(false);
});
window.addEventListener('blur', () => setClutch(false));

let drag = null;
canvas.addEventListener('pointerdown', (e) => {
  drag = { x: e.clientX, y: e.clientY };
});
window.addEventListener('pointerup', () => {
  drag = null;
});
window.addEventListener('pointermove', (e) => {
  if (!drag || !state.clutch || !state.hand) return;
  // Screen right → base −y, screen up → base +x (the desktop camera looks along −x … roughly).
  const dx = e.clientX - drag.x;
  const dy = e.clientY - drag.y;
  drag = { x: e.clientX, y: e.clientY };
  state.hand.p[1] -= dx * DRAG_M_PER_PX;
  state.hand.p[0] -= dy * DRAG_M_PER_PX;
  sendPose(state.hand.p, state.hand.q);
});

// While clutched the copy is re-sent at SEND_HZ, so the agent sees a live pose stream (it
// clutches out after `stale_ms` without one, as it would for a headset that lost tracking).
// `timing`: the longest gap between two samples sent while clutched, and the longest frame
// (the tests report them).
state.timing = { lastSentMs: 0, maxGapMs: 0, maxFrameMs: 0 };
setInterval(() => {
  if (state.mode !== 'desktop' || !state.clutch || !state.hand) {
    state.timing.lastSentMs = 0;
    return;
  }
  const now = performance.now();
  if (state.timing.lastSentMs) {
    state.timing.maxGapMs = Math.max(state.timing.maxGapMs, now - state.timing.lastSentMs);
  }
  state.timing.lastSentMs = now;
  sendPose(state.hand.p, state.hand.q);
}, 1000 / SEND_HZ);

$('estop').addEventListener('click', () => estop('E-stop button (browser)'));

// ---------------------------------------------------------------------------------------------
// WebXR: right controller = hand, squeeze = clutch, trigger = gripper, A = E-stop. The arm is
// drawn at 1:1 beside the operator: its base 0.8 m in front and 0.5 m to the right, base x
// pointing away from the operator.

const vrButton = $('enter-vr');
let xrSession = null;
if (navigator.xr) {
  navigator.xr.isSessionSupported('immersive-vr').then((ok) => {
    vrButton.disabled = !ok;
    if (!ok) vrButton.title = 'this browser has no immersive-vr';
  });
} else {
  vrButton.title = 'WebXR needs a secure context (https or localhost) and a headset';
}
vrButton.addEventListener('click', async () => {
  if (xrSession) {
    await xrSession.end();
    return;
  }
  const session = await navigator.xr.requestSession('immersive-vr', {
    optionalFeatures: ['local-floor'],
  });
  xrSession = session;
  state.mode = 'vr';
  root.position.set(0.5, 0, -0.8);
  root.rotation.set(-Math.PI / 2, 0, Math.PI / 2);
  video.enterVr();
  session.addEventListener('end', () => {
    xrSession = null;
    video.exitVr();
    state.mode = 'desktop';
    setVrClutch(false);
    root.position.set(0, 0, 0);
    root.rotation.set(-Math.PI / 2, 0, 0);
    vrButton.textContent = 'Enter VR';
  });
  await renderer.xr.setSession(session);
  vrButton.textContent = 'Exit VR';
});

function setVrClutch(on) {
  if (on === state.vrClutch) return;
  state.vrClutch = on;
  state.clutch = on;
  sendEngage(on);
}

const inverseRoot = new THREE.Matrix4();
const handMatrix = new THREE.Matrix4();
const handPos = new THREE.Vector3();
const handQuat = new THREE.Quaternion();
const handScale = new THREE.Vector3();

state.xr = { frames: 0, right: 0, posed: 0 };
function xrInput(frame) {
  const refSpace = renderer.xr.getReferenceSpace();
  if (!frame || !refSpace) return;
  state.xr.frames += 1;
  video.xrInput(frame, refSpace);
  for (const source of frame.session.inputSources) {
    if (source.handedness !== 'right' || !source.gripSpace || !source.gamepad) continue;
    state.xr.right += 1;
    const pose = frame.getPose(source.gripSpace, refSpace);
    if (!pose) continue;
    state.xr.posed += 1;
    const b = source.gamepad.buttons;
    // The controller pose in the base frame: through the inverse of where the arm is drawn.
    root.updateMatrixWorld();
    inverseRoot.copy(root.matrixWorld).invert();
    handMatrix.fromArray(pose.transform.matrix).premultiply(inverseRoot);
    handMatrix.decompose(handPos, handQuat, handScale);
    const p = [handPos.x, handPos.y, handPos.z];
    const q = [handQuat.x, handQuat.y, handQuat.z, handQuat.w];
    const squeeze = Boolean(b[1] && b[1].pressed);
    if (squeeze && !state.vrClutch) sendPose(p, q);
    setVrClutch(squeeze);
    if (state.vrClutch) sendPose(p, q);
    const trigger = b[0] ? b[0].value : 0;
    if (Math.abs(trigger - state.vrGripper) > 0.02) {
      state.vrGripper = trigger;
      sendGripper(trigger);
    }
    const a = Boolean(b[4] && b[4].pressed);
    if (a && !state.vrEstopHeld) estop('E-stop (controller A)');
    state.vrEstopHeld = a;
  }
}

// ---------------------------------------------------------------------------------------------
// HUD, drawn at most 10 times a second.

let hudAt = 0;
function fmt(v, digits) {
  return typeof v === 'number' && Number.isFinite(v) ? v.toFixed(digits) : '–';
}
function hud(now) {
  if (now - hudAt < 100) return;
  hudAt = now;
  const s = state.status;
  const oneWay = s && s.latency_ms ? s.latency_ms.p50 : null;
  if (s) {
    const st = $('state');
    st.textContent = s.state;
    st.className = `state-${s.state}`;
    $('link').textContent = s.link || '–';
    $('holder').textContent = s.lease && s.lease.holder ? s.lease.holder : 'none';
    $('latency').textContent = s.latency_ms
      ? `${fmt(s.latency_ms.last, 1)} ms (p50 ${fmt(s.latency_ms.p50, 1)}, p99 ${fmt(s.latency_ms.p99, 1)})`
      : 'not measured';
    $('speed').textContent = fmt(s.speed_scale, 2);
    if (s.clutch_out) $('why').textContent = s.clutch_out.message;
  }
  $('force').textContent = state.force === undefined ? '–' : `${fmt(state.force, 1)} N`;
  $('clutch').textContent = state.clutch ? 'in' : 'out';
  $('mode').textContent = state.mode;
  video.hud(now);
  if (state.joints) {
    for (const td of document.querySelectorAll('[data-joint]')) {
      td.textContent = fmt(state.joints[td.dataset.joint], 4);
    }
  }
  // Age of what is shown: time since it arrived plus the one-way latency it travelled; the
  // predicted ghost is ahead of now by one latency (negative age).
  const l = typeof oneWay === 'number' ? oneWay : 0;
  for (const td of document.querySelectorAll('[data-age]')) {
    const at = state.received[td.dataset.age];
    if (at === undefined) continue;
    const since = now - at;
    td.textContent = fmt(td.dataset.age === 'predicted' ? since - l : since + l, 0);
  }
}

// On a desktop a slow (software) renderer must not starve the pose stream on the same thread:
// a frame that took r ms is followed by at least r ms without rendering (2 r while a camera
// picture is shown: its decoder's output and draw run on this thread too). In a headset every XR
// frame is rendered (the compositor paces it); the emulated headset (tests, software WebGL) is
// throttled like the desktop, its input still sampled every frame.
let nextRenderAt = 0;
renderer.setAnimationLoop((t, frame) => {
  if (frame) xrInput(frame);
  const now = performance.now();
  hud(now);
  if ((!frame || emulated) && now < nextRenderAt) return;
  video.beforeRender();
  renderer.render(scene, camera);
  const took = performance.now() - now;
  state.timing.maxFrameMs = Math.max(state.timing.maxFrameMs, took);
  nextRenderAt = now + (video.active() ? 3 : 2) * took;
});
