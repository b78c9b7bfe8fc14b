// visage's page: pick or create a session, see its neutral mesh, play a clip through a track
// (the built-in sample video, or a folder of frames), drive the mesh live from a webcam, and
// download the clip as GLB. Everything it does is a call of the public API; nothing is fetched
// from anywhere but this service.
//
// Conventions: frame positions arrive as little-endian f32 x, y, z per vertex in upload order
// (mesh units, y up), the order of `GET /v1/sessions/{id}/mesh?plain=true`; landmarks are image
// pixels (y down); the head pose (`x-head-pose`) is a unit quaternion [x, y, z, w] and a
// translation in mesh units, applied to the node holding the mesh as the GLB answers do.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const $ = (id) => document.getElementById(id);

// What the page holds; `window.visage` exposes it to scripts and to the test suite.
const state = {
  session: null, // the summary of the session shown
  geometry: null, // the shown mesh's geometry (positions in upload order)
  rest: null, // its neutral positions
  clip: null, // { frames: [{ positions, pose, landmarks, url }], fps, images, track }
  recording: null, // the webcam's frames, for the download: { images, track }
  playing: false,
  webcam: { on: false, frames: 0, log: [], fps: 0, latencyMs: 0 },
  clipPlays: 0,
  errors: [],
};
window.visage = state;

// ---------------------------------------------------------------- the service
/** A failed answer, in words: the problem+json title, detail and pointer when there is one. */
async function problemOf(r) {
  let text = `${r.status} ${r.statusText}`;
  const type = r.headers.get('content-type') || '';
  if (type.includes('json')) {
    try {
      const p = await r.json();
      text = `${p.title || r.status}: ${p.detail || ''}${p.pointer ? ` (at ${p.pointer})` : ''}`;
    } catch (_) { /* the status line is all there is */ }
  }
  const e = new Error(text);
  e.status = r.status;
  return e;
}

// The API key, when the service wants one: asked for on the first 401, kept in this tab's
// sessionStorage (never in localStorage, never in the page's URL), sent as a Bearer header.
const KEY_SLOT = 'visage.apiKey';
let asking = null;
/** Shows the key form and resolves with what the user enters. */
function askForKey(why) {
  if (asking) return asking;
  const form = $('key-form');
  $('key-why').textContent = why;
  form.hidden = false;
  $('api-key').focus();
  asking = new Promise((resolve) => {
    form.onsubmit = (ev) => {
      ev.preventDefault();
      const key = $('api-key').value.trim();
      if (!key) return;
      sessionStorage.setItem(KEY_SLOT, key);
      form.hidden = true;
      asking = null;
      resolve(key);
    };
  });
  return asking;
}

/** fetch with the tab's API key that throws the service's problem on a non-2xx answer. */
async function api(path, options = {}) {
  for (;;) {
    const key = sessionStorage.getItem(KEY_SLOT);
    const headers = new Headers(options.headers || {});
    if (key) headers.set('authorization', `Bearer ${key}`);
    let r;
    try {
      r = await fetch(path, { ...options, headers });
    } catch (e) {
      throw new Error(`the service did not answer ${path}: ${e.message}`);
    }
    if (r.status === 401) {
      const p = await problemOf(r);
      sessionStorage.removeItem(KEY_SLOT);
      await askForKey(key ? `That key was refused (${p.message}). Enter another.` : 'This service needs an API key.');
      continue;
    }
    if (!r.ok) throw await problemOf(r);
    return r;
  }
}

const json = (body) => ({ method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(body) });

function showError(e) {
  const box = $('error');
  box.textContent = e.message || String(e);
  box.hidden = false;
  state.errors.push(box.textContent);
}
function clearError() { $('error').hidden = true; }
/** Runs an action of a button, showing what went wrong in words. */
const action = (f) => async (ev) => {
  if (ev) ev.preventDefault();
  clearError();
  try { await f(ev); } catch (e) { showError(e); }
};

// ---------------------------------------------------------------- the 3D view
const view = $('view');
/** Whether WebGL runs in software (SwiftShader, llvmpipe): then the page draws without
 * multisampling at one pixel per CSS pixel, which keeps a software-rendered page near the server's
 * frame rate. */
function softwareGl() {
  const gl = document.createElement('canvas').getContext('webgl2');
  if (!gl) return false;
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
  gl.getExtension('WEBGL_lose_context')?.loseContext();
  return /swiftshader|llvmpipe|software/i.test(String(name));
}
const software = softwareGl();
const renderer = new THREE.WebGLRenderer({ antialias: !software });
// Under software GL (no GPU: headless runs, some servers) every pixel costs CPU the service shares, so
// the mesh is drawn at half resolution there (webcam mode, 2 cores: 9-10 -> 15-17 frames/s).
renderer.setPixelRatio(software ? 0.5 : Math.min(window.devicePixelRatio, 2));
view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1b1e24);
scene.add(new THREE.HemisphereLight(0xffffff, 0x3a3f48, 1.3));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(-0.4, 0.5, 1);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 1000);
const controls = new OrbitControls(camera, renderer.domElement);
controls.addEventListener('change', () => render());
// the head pose goes on this node, as on the root node of a GLB answer
const head = new THREE.Group();
scene.add(head);
let mesh = null;

function resize() {
  const w = Math.max(view.clientWidth, 1), h = Math.max(view.clientHeight, 1);
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  render();
}
window.addEventListener('resize', resize);
let pending = false;
function render() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; renderer.render(scene, camera); });
}

/** Shows `geometry` (upload order) as the mesh, the camera framing it. */
function showMesh(geometry) {
  if (mesh) { head.remove(mesh); mesh.geometry.dispose(); }
  geometry.computeVertexNormals();
  mesh = new THREE.Mesh(geometry, new THREE.MeshStandardMaterial({ color: 0xc9b7a8, roughness: 0.7, side: THREE.DoubleSide }));
  head.add(mesh);
  head.position.set(0, 0, 0);
  head.quaternion.identity();
  geometry.computeBoundingBox();
  const box = geometry.boundingBox, centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3());
  const r = Math.max(size.x, size.y, size.z);
  camera.near = r / 100; camera.far = r * 100;
  camera.position.copy(centre).add(new THREE.Vector3(0, 0, 2.4 * r));
  controls.target.copy(centre);
  controls.update();
  resize();
}

/** Puts one frame on the mesh: its positions (f32, upload order) and its head pose. */
function showFrame(positions, pose) {
  if (!state.geometry) return;
  const attr = state.geometry.attributes.position;
  attr.array.set(positions);
  attr.needsUpdate = true;
  state.geometry.computeVertexNormals();
  if (pose) {
    head.quaternion.set(pose.rotation[0], pose.rotation[1], pose.rotation[2], pose.rotation[3]);
    head.position.set(pose.translation[0], pose.translation[1], pose.translation[2]);
  } else {
    head.quaternion.identity();
    head.position.set(0, 0, 0);
  }
  render();
}

// ---------------------------------------------------------------- sessions
function label(s) {
  const what = s.sample ? `sample ${s.sample}` : s.source_format;
  return `${s.id.slice(0, 8)} · ${what} · ${s.uploaded_vertices} vertices`;
}

async function listSessions(select) {
  const { sessions } = await (await api('/v1/sessions')).json();
  const box = $('sessions');
  box.replaceChildren(...sessions.map((s) => new Option(label(s), s.id)));
  if (!sessions.length) box.append(new Option('no session yet: create one', ''));
  const want = select || state.session?.id || location.hash.slice(1);
  if (sessions.some((s) => s.id === want)) box.value = want;
  return sessions;
}

async function loadSession(id) {
  if (!id) return;
  stopWebcam();
  const summary = await (await api(`/v1/sessions/${id}`)).json();
  const glb = await (await api(`/v1/sessions/${id}/mesh?plain=true`)).arrayBuffer();
  const gltf = await new GLTFLoader().parseAsync(glb, '');
  let geometry = null;
  gltf.scene.traverse((o) => { if (!geometry && o.isMesh) geometry = o.geometry; });
  if (!geometry || geometry.attributes.position.count !== summary.uploaded_vertices) {
    throw new Error(`the session's mesh has ${geometry?.attributes.position.count ?? 0} vertices, its summary says ${summary.uploaded_vertices}`);
  }
  state.session = summary;
  state.geometry = geometry;
  state.rest = geometry.attributes.position.array.slice();
  state.clip = null;
  state.recording = null;
  $('replay').disabled = true;
  $('download').disabled = true;
  showMesh(geometry);
  history.replaceState(null, '', `#${id}`);
  const face = summary.landmarks?.scheme ? `${summary.landmarks.scheme} landmarks` : `${summary.features} features`;
  $('session-info').textContent = `${summary.uploaded_vertices} vertices, ${summary.triangles} triangles, ${face}` +
    `${summary.has_reference_image ? ', a reference image' : ''}; factored in ${Math.round(summary.build_ms)} ms`;
}

async function newSampleSession() {
  const s = await (await api('/v1/sessions', json({ sample: 'face' }))).json();
  remember(s.id);
  await listSessions(s.id);
  await loadSession(s.id);
}

async function upload() {
  const file = $('mesh-file').files[0];
  if (!file) throw new Error('choose an OBJ or GLB file first');
  const text = $('features').value.trim();
  const features = text ? text.split(/[\s,;]+/).filter(Boolean).map(Number) : [];
  if (features.some((n) => !Number.isInteger(n) || n < 0)) throw new Error('features: write 16 vertex ids (whole numbers), separated by commas');
  const form = new FormData();
  form.append('mesh', file, file.name);
  form.append('config', JSON.stringify({ features }));
  const s = await (await api('/v1/sessions', { method: 'POST', body: form })).json();
  remember(s.id);
  await listSessions(s.id);
  await loadSession(s.id);
}

// The sessions this browser created (localStorage): the page opens one of these, never the newest
// of whoever else uses the service.
const OWN_SLOT = 'visage.ownSessions';
function ownSessions() {
  try { return JSON.parse(localStorage.getItem(OWN_SLOT) || '[]'); } catch (_) { return []; }
}
function remember(id) {
  localStorage.setItem(OWN_SLOT, JSON.stringify([id, ...ownSessions().filter((x) => x !== id)].slice(0, 50)));
}

// ---------------------------------------------------------------- frames and tracks
function requireSession() {
  if (!state.session) throw new Error('pick a session or create one first');
  return state.session.id;
}

async function createTrack(id, body) {
  const r = await api(`/v1/sessions/${id}/tracks`, body ? json(body) : { method: 'POST' });
  return (await r.json()).id;
}

/** A track for frames of a real face: detection and landmarks, the first frame as the neutral;
 * the session's own method when it has no landmark mapping. */
async function faceTrack(id) {
  try {
    const body = { method: 'landmarks', reference: 'first_frame' };
    return { id: await createTrack(id, body), body };
  } catch (e) {
    if (e.status !== 422) throw e;
    return { id: await createTrack(id, null), body: null };
  }
}

/** Posts one image to a track; answers its positions, head pose and landmarks. */
async function trackFrame(id, track, image, type) {
  const r = await api(`/v1/sessions/${id}/tracks/${track}/frames?landmarks=true`, {
    method: 'POST', headers: { 'content-type': type, accept: 'application/octet-stream' }, body: image,
  });
  const buffer = await r.arrayBuffer();
  const n = Number(r.headers.get('x-vertex-count')), m = Number(r.headers.get('x-landmark-count') || 0);
  const all = new Float32Array(buffer);
  if (all.length !== 3 * (n + m)) throw new Error(`the frame answer holds ${all.length} floats, not 3 × (${n} + ${m})`);
  const pose = r.headers.get('x-head-pose');
  return {
    positions: all.slice(0, 3 * n),
    landmarks: m ? all.slice(3 * n) : null,
    pose: pose ? JSON.parse(pose) : null,
    face: r.headers.get('x-face') !== 'false',
    solveMs: Number(r.headers.get('x-solve-ms') || 0),
    warning: frameWarning(r.headers),
  };
}

/** The session's stream (`GET /v1/sessions/{id}/stream`, a WebSocket) on track `track`:
 * `frame(blob)` sends a JPEG and answers its positions, head pose, landmarks and drops. */
async function openStream(id, track) {
  const key = sessionStorage.getItem(KEY_SLOT);
  const q = new URLSearchParams({ format: 'binary', landmarks: 'true', track });
  // a browser cannot set a WebSocket's Authorization header: the key goes as access_token
  if (key) q.set('access_token', key);
  const proto = location.protocol === 'https:' ? 'wss' : 'ws';
  const ws = new WebSocket(`${proto}://${location.host}/v1/sessions/${id}/stream?${q}`);
  ws.binaryType = 'arraybuffer';
  await new Promise((resolve, reject) => {
    ws.onopen = resolve;
    ws.onerror = () => reject(new Error('the stream did not open (is the session still there?)'));
  });
  let waiting = null;
  const settle = (f) => { const w = waiting; waiting = null; if (w) f(w); };
  ws.onmessage = (ev) => settle((w) => {
    if (typeof ev.data === 'string') {
      const p = JSON.parse(ev.data).error || {};
      w.reject(new Error(`${p.title || 'error'}: ${p.detail || ev.data}`));
    } else {
      w.resolve(streamAnswer(ev.data));
    }
  });
  ws.onclose = (ev) => settle((w) => w.reject(new Error(`the stream closed (${ev.code} ${ev.reason || ''})`)));
  return {
    frame: (blob) => new Promise((resolve, reject) => { waiting = { resolve, reject }; ws.send(blob); }),
    close: () => ws.close(),
  };
}

/** A binary stream answer: the 64-byte header (see docs/api.md), positions, then landmarks. */
function streamAnswer(buffer) {
  const h = new DataView(buffer);
  const flags = h.getUint16(20, true), n = h.getUint32(24, true), m = h.getUint32(28, true);
  const all = new Float32Array(buffer, 64, n + 3 * m);
  const f32 = (o, k) => Array.from({ length: k }, (_, i) => h.getFloat32(o + 4 * i, true));
  const pose = flags & 16 ? { rotation: f32(32, 4), translation: f32(48, 3), scale: h.getFloat32(60, true) } : null;
  return {
    positions: all.slice(0, n),
    landmarks: m ? all.slice(n) : null,
    pose,
    face: (flags & 1) !== 0,
    dropped: h.getUint32(4, true),
    solveMs: h.getFloat32(16, true),
    warning: flags & 4 ? 'implausible frame' : (flags & 2 ? '' : 'this frame did not converge: the face shown is the closest the solve came'),
  };
}

/** A frame's flags in words, or '' when the answer can be trusted (`x-implausible`, `x-settled`). */
function frameWarning(headers) {
  const reason = headers.get('x-implausible-reason');
  if (reason === 'diverged') return 'the solve diverged on this frame: showing the last good face, and the track starts clean';
  if (reason === 'displacement') return 'implausible frame: the points moved further than a face can (tracking has probably failed)';
  if (headers.get('x-implausible') === 'true') return 'implausible frame';
  if (headers.get('x-settled') === 'capped' || headers.get('x-settled') === 'recovered') return 'this frame did not converge: the face shown is the closest the solve came';
  return '';
}

// ---------------------------------------------------------------- the source frames
const overlay = $('overlay');
/** Draws `landmarks` (flat x, y, z in the frame's pixels) over the source frames; with `source` (a
 * canvas: the very frame they were found on) that frame goes under them. */
function drawLandmarks(landmarks, width, height, source) {
  const box = overlay.getBoundingClientRect();
  const w = Math.max(1, Math.round(box.width)), h = Math.max(1, Math.round(box.height));
  if (overlay.width !== w || overlay.height !== h) { overlay.width = w; overlay.height = h; }
  const g = overlay.getContext('2d');
  g.clearRect(0, 0, overlay.width, overlay.height);
  if (source) g.drawImage(source, 0, 0, overlay.width, overlay.height);
  if (!landmarks || !width) return;
  const k = overlay.width / width, ky = overlay.height / height;
  g.fillStyle = '#4fe08a';
  for (let i = 0; i + 2 < landmarks.length; i += 3) g.fillRect(landmarks[i] * k - 1, landmarks[i + 1] * ky - 1, 2, 2);
}

function showImage(url) {
  $('video').hidden = true;
  $('frame-box').style.aspectRatio = '';
  const img = $('frame');
  img.hidden = false;
  img.src = url;
}

// ---------------------------------------------------------------- clips
/** Runs `images` ([{ blob, type }]) through a new track, frame by frame, with a progress bar,
 * then plays the clip. */
async function runClip(images, fps, trackBody) {
  const id = requireSession();
  stopWebcam();
  const track = trackBody === undefined ? await faceTrack(id) : { id: await createTrack(id, trackBody), body: trackBody };
  const bar = $('progress');
  bar.hidden = false; bar.max = images.length; bar.value = 0;
  const frames = [];
  try {
    for (const [k, im] of images.entries()) {
      const f = await trackFrame(id, track.id, im.blob, im.type);
      const url = URL.createObjectURL(im.blob);
      frames.push({ ...f, url });
      bar.value = k + 1;
      $('frame-info').textContent = `tracking frame ${k + 1} of ${images.length}` + (f.warning ? ` · ⚠ ${f.warning}` : '');
      showImage(url);
      showFrame(f.positions, f.pose);
    }
  } finally {
    bar.hidden = true;
  }
  state.clip = { frames, fps, images, track: track.body };
  $('replay').disabled = false;
  $('download').disabled = false;
  await play();
}

async function play() {
  const clip = state.clip;
  if (!clip || state.playing) return;
  state.playing = true;
  const img = $('frame');
  const t0 = performance.now();
  let shown = -1;
  try {
    for (;;) {
      const k = Math.floor(((performance.now() - t0) / 1000) * clip.fps);
      if (k >= clip.frames.length || state.clip !== clip) break;
      if (k === shown) { await new Promise((r) => requestAnimationFrame(r)); continue; }
      shown = k;
      const f = clip.frames[k];
      showImage(f.url);
      showFrame(f.positions, f.pose);
      drawLandmarks(f.landmarks, img.naturalWidth, img.naturalHeight);
      $('frame-info').textContent = `frame ${k + 1} of ${clip.frames.length} at ${clip.fps} frames/s`;
      await new Promise((r) => requestAnimationFrame(r));
    }
  } finally {
    state.playing = false;
  }
  state.clipPlays += 1;
}

async function playSample() {
  requireSession();
  const clip = await (await api('/v1/samples/face/points')).json();
  const images = [];
  const bar = $('progress');
  bar.hidden = false; bar.max = clip.frames; bar.value = 0;
  $('frame-info').textContent = 'loading the sample video';
  for (let n = 0; n < clip.frames; n++) {
    images.push({ blob: await (await api(`/v1/samples/face/frames/${n}.png`)).blob(), type: 'image/png' });
    bar.value = n + 1;
  }
  // the session's own method: the sample face session tracks its rendered video with lk from
  // its reference points
  await runClip(images, clip.fps, null);
}

async function playFolder(files) {
  const images = [...files]
    .filter((f) => f.type === 'image/png' || f.type === 'image/jpeg')
    .sort((a, b) => a.name.localeCompare(b.name, undefined, { numeric: true }))
    .map((f) => ({ blob: f, type: f.type }));
  if (!images.length) throw new Error('the folder holds no PNG or JPEG frames');
  await runClip(images, 25, undefined);
}

/** The last clip (or webcam recording) as one animated GLB, built by the service. */
async function download() {
  const id = requireSession();
  const source = state.clip || state.recording;
  if (!source) throw new Error('play a clip or use the webcam first');
  const track = await createTrack(id, source.track);
  const form = new FormData();
  source.images.forEach((im, k) => form.append(`f${k}`, im.blob, `${String(k).padStart(5, '0')}.${im.type === 'image/png' ? 'png' : 'jpg'}`));
  const bar = $('progress');
  bar.hidden = false; bar.removeAttribute('value');
  $('frame-info').textContent = `building the clip of ${source.images.length} frames`;
  try {
    const r = await api(`/v1/sessions/${id}/tracks/${track}/animation?fps=${source.fps || 25}`, {
      method: 'POST', headers: { accept: 'model/gltf-binary' }, body: form,
    });
    const url = URL.createObjectURL(await r.blob());
    const a = document.createElement('a');
    a.href = url; a.download = 'clip.glb';
    document.body.append(a);
    a.click();
    a.remove();
    $('frame-info').textContent = `clip.glb: ${source.images.length} frames`;
  } finally {
    bar.hidden = true; bar.value = 0;
  }
}

// ---------------------------------------------------------------- webcam
const RECORD_LIMIT = 300;
/** Webcam frames are sent at most this wide (pixels). It costs a quarter of 640's capture, JPEG,
 * upload and decoding; the landmark model sees the face at 192 px either way, so a face that fills a
 * third of a 640-px frame (213 px) is upsampled from 107 px instead: less detail for small faces. */
const CAPTURE_WIDTH = 320;
let stream = null;

function stopWebcam() {
  state.webcam.on = false;
  if (stream) stream.getTracks().forEach((t) => t.stop());
  stream = null;
  $('webcam').textContent = 'Start the webcam';
}

async function startWebcam() {
  const id = requireSession();
  if (state.webcam.on) { stopWebcam(); return; }
  if (!navigator.mediaDevices?.getUserMedia) throw new Error('this browser gives no camera here (a camera needs http://localhost or https)');
  stream = await navigator.mediaDevices.getUserMedia({ video: { width: { ideal: 640 }, height: { ideal: 480 } }, audio: false });
  const video = $('video');
  video.srcObject = stream;
  // The camera's video is the source, not the picture: the page shows each frame it sent, under the
  // landmarks found on it, so the two always agree, and the browser composites nothing at the
  // camera's own rate.
  video.hidden = true;
  $('frame').hidden = true;
  await video.play();
  while (!video.videoWidth) await new Promise((r) => requestAnimationFrame(r));
  $('frame-box').style.aspectRatio = `${video.videoWidth} / ${video.videoHeight}`;
  const track = await faceTrack(id);

  state.clip = null;
  state.recording = { images: [], track: track.body, fps: 25 };
  state.webcam = { on: true, frames: 0, log: [], fps: 0, latencyMs: 0 };
  $('webcam').textContent = 'Stop the webcam';
  $('replay').disabled = true;
  $('download').disabled = false;
  // Two CPU-backed canvases, taken in turn: the frame on the server stays drawn while the next is
  // captured (read back for JPEG every time, so kept off the GPU).
  const canvases = [document.createElement('canvas'), document.createElement('canvas')];
  let turn = 0;
  const done = [];
  let previous = state.rest.slice();
  /** The camera's current frame as JPEG, and how long that took. */
  const capture = async () => {
    const canvas = canvases[turn];
    turn = 1 - turn;
    const g = canvas.getContext('2d', { willReadFrequently: true });
    const k = Math.min(1, CAPTURE_WIDTH / video.videoWidth);
    const w = Math.round(video.videoWidth * k), h = Math.round(video.videoHeight * k);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    const tc = performance.now();
    g.drawImage(video, 0, 0, w, h);
    const blob = await new Promise((r) => canvas.toBlob(r, 'image/jpeg', 0.85));
    return { blob, canvas, ms: performance.now() - tc };
  };
  // One frame in flight: the server never holds more than one of ours, so a slow server drops
  // frames instead of queueing them. The next frame is captured and encoded while this one is
  // on the server.
  // frames go over the session's stream (a WebSocket): no request per frame, and a server that
  // falls behind drops stale frames (latest wins) and says how many
  const live = await openStream(id, track.id);
  let dropped = 0;
  let next = capture();
  while (state.webcam.on && state.session?.id === id) {
    const { blob, canvas, ms: captureMs } = await next;
    const t0 = performance.now();
    const answer = live.frame(blob);
    next = capture();
    let f;
    try {
      f = await answer;
    } catch (e) {
      stopWebcam();
      live.close();
      throw e;
    }
    dropped += f.dropped;
    const t1 = performance.now();
    if (!state.webcam.on) break;
    if (state.recording.images.length < RECORD_LIMIT) state.recording.images.push({ blob, type: 'image/jpeg' });
    showFrame(f.positions, f.pose);
    drawLandmarks(f.landmarks, canvas.width, canvas.height, canvas);
    const applyMs = performance.now() - t1;
    let fromPrevious = 0, fromRest = 0;
    for (let i = 0; i < f.positions.length; i++) {
      fromPrevious = Math.max(fromPrevious, Math.abs(f.positions[i] - previous[i]));
      fromRest = Math.max(fromRest, Math.abs(f.positions[i] - state.rest[i]));
    }
    previous = f.positions;
    done.push(t1);
    while (done.length && t1 - done[0] > 2000) done.shift();
    const w = state.webcam;
    w.frames += 1;
    w.latencyMs = t1 - t0;
    w.fps = done.length > 1 ? (1000 * (done.length - 1)) / (t1 - done[0]) : 0;
    w.log.push({ latencyMs: w.latencyMs, captureMs, applyMs, fromPrevious, fromRest, face: f.face, solveMs: f.solveMs, at: t1 });
    if (w.log.length > 1000) w.log.shift();
    w.dropped = dropped;
    $('webcam-stats').textContent = `${w.fps.toFixed(1)} frames/s · round trip ${w.latencyMs.toFixed(0)} ms (server ${f.solveMs.toFixed(1)} ms)` +
      ` · ${dropped} dropped · ${f.face ? 'face' : 'no face'} · frame ${w.frames}` + (f.warning ? ` · ⚠ ${f.warning}` : '');
  }
  live.close();
}

// ---------------------------------------------------------------- wiring
$('refresh').addEventListener('click', action(() => listSessions()));
$('sessions').addEventListener('change', action((ev) => loadSession(ev.target.value)));
$('new-sample').addEventListener('click', action(newSampleSession));
$('upload').addEventListener('submit', action(upload));
$('play-sample').addEventListener('click', action(playSample));
$('folder').addEventListener('change', action((ev) => playFolder(ev.target.files)));
$('replay').addEventListener('click', action(play));
$('download').addEventListener('click', action(download));
$('webcam').addEventListener('click', action(startWebcam));
window.addEventListener('unhandledrejection', (ev) => showError(ev.reason || new Error('failed')));

resize();
action(async () => {
  try {
    const sessions = await listSessions();
    // the session in the address, else the newest this browser made; never another client's
    const mine = ownSessions();
    const want = location.hash.slice(1) || sessions.find((x) => mine.includes(x.id))?.id;
    if (want) await loadSession(want);
  } finally {
    state.ready = true;
  }
})();
