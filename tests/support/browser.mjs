// Loads GLBs through three.js's GLTFLoader in headless Chromium, as a web
// client would, plays their clips, and reports what it saw as JSON on stdout.
//
// usage: node browser.mjs <modules> <cases> <out>
//   <modules>  folder whose node_modules holds playwright-core (three.js is the
//              committed copy in assets/web/three)
//   <cases>    folder with cases.json ({"cases": [{"name", "glb", "time"?}]})
//              and the GLBs it names
//   <out>      folder for screenshot.png
//
// Per case the report holds the world-space positions of every mesh vertex
// (rest + Σ weight · target at `time`, node transforms applied; meshes in
// scene order), the largest |‖n‖ − 1| of the rest normals and of the
// morphed normals, the morph target count and names, and each named
// target's influence at `time`. `console` holds every
// console warning or error and page error (`driverNotes` the GL driver's
// read-back performance notes, which are not about the asset). Chromium is Debian's
// (/usr/bin/chromium, or $VISAGE_CHROMIUM).

import { createServer } from 'node:http';
import { readFile } from 'node:fs/promises';
import { join, extname, normalize, dirname } from 'node:path';
import { launch, driverNote } from './chromium.mjs';
import { fileURLToPath } from 'node:url';

const [modules, casesDir, outDir] = process.argv.slice(2);
// the three.js the service's own page serves (assets/web/three: the npm package's files, unchanged)
const three = join(dirname(fileURLToPath(import.meta.url)), '..', '..', 'assets', 'web', 'three');
const types = { '.js': 'text/javascript', '.glb': 'model/gltf-binary', '.json': 'application/json', '.html': 'text/html' };

const page = `<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/addons/"}}</script>
<style>body{margin:0;background:#181a1e}</style></head><body>
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
window.runCases = async (cases) => {
  const loader = new GLTFLoader();
  const report = {};
  const shown = [];
  for (const c of cases) {
    const gltf = await loader.loadAsync('/cases/' + c.glb);
    const scene = gltf.scene;
    let mixer = null;
    if (gltf.animations.length) {
      mixer = new THREE.AnimationMixer(scene);
      for (const a of gltf.animations) mixer.clipAction(a).play();
      mixer.setTime(c.time ?? 0);
    }
    scene.updateMatrixWorld(true);
    const positions = [];
    let restNormal = 0, morphNormal = 0, targets = 0, names = [];
    const influences = {};
    scene.traverse((o) => {
      if (!o.isMesh) return;
      const g = o.geometry;
      const p = g.attributes.position, n = g.attributes.normal;
      const mp = g.morphAttributes.position || [], mn = g.morphAttributes.normal || [];
      const w = o.morphTargetInfluences || [];
      targets = Math.max(targets, mp.length);
      if (o.morphTargetDictionary) {
        names = Object.keys(o.morphTargetDictionary);
        for (const [name, t] of Object.entries(o.morphTargetDictionary)) influences[name] = w[t] ?? 0;
      }
      const v = new THREE.Vector3(), nn = new THREE.Vector3();
      for (let i = 0; i < p.count; i++) {
        v.fromBufferAttribute(p, i);
        for (let t = 0; t < mp.length; t++) {
          if (w[t]) { v.x += w[t] * mp[t].getX(i); v.y += w[t] * mp[t].getY(i); v.z += w[t] * mp[t].getZ(i); }
        }
        v.applyMatrix4(o.matrixWorld);
        positions.push(v.x, v.y, v.z);
        if (n) {
          nn.fromBufferAttribute(n, i);
          restNormal = Math.max(restNormal, Math.abs(nn.length() - 1));
          for (let t = 0; t < mn.length; t++) {
            if (w[t]) { nn.x += w[t] * mn[t].getX(i); nn.y += w[t] * mn[t].getY(i); nn.z += w[t] * mn[t].getZ(i); }
          }
          morphNormal = Math.max(morphNormal, Math.abs(nn.length() - 1));
        }
      }
    });
    report[c.name] = { positions, restNormal, morphNormal, targets, names, influences, animations: gltf.animations.length };
    shown.push(scene);
  }
  // draw every case side by side, as a client would show them
  const renderer = new THREE.WebGLRenderer({ antialias: true });
  renderer.setSize(240 * shown.length, 320);
  document.body.appendChild(renderer.domElement);
  const world = new THREE.Scene();
  world.background = new THREE.Color(0x181a1e);
  world.add(new THREE.HemisphereLight(0xffffff, 0x404040, 1.2));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  sun.position.set(-0.4, 0.5, 1);
  world.add(sun);
  shown.forEach((s, i) => {
    const box = new THREE.Box3().setFromObject(s);
    const size = box.getSize(new THREE.Vector3()), centre = box.getCenter(new THREE.Vector3());
    const k = 1.8 / Math.max(size.y, 1e-9);
    const holder = new THREE.Group();
    holder.add(s);
    s.position.sub(centre);
    holder.scale.setScalar(k);
    holder.position.set((i - (shown.length - 1) / 2) * 1.5, 0, 0);
    world.add(holder);
  });
  const cam = new THREE.OrthographicCamera(-0.75 * shown.length, 0.75 * shown.length, 1.0, -1.0, 0.01, 100);
  cam.position.set(0, 0, 10);
  renderer.render(world, cam);
  return report;
};
window.pageReady = true;
</script></body></html>`;

const server = createServer(async (req, res) => {
  try {
    const url = new URL(req.url, 'http://x');
    let file = null;
    if (url.pathname === '/') {
      res.writeHead(200, { 'content-type': 'text/html' });
      return res.end(page);
    } else if (url.pathname.startsWith('/three/')) {
      file = join(three, normalize(url.pathname.slice(7)).replace(/^(\.\.[/\\])+/, ''));
    } else if (url.pathname.startsWith('/cases/')) {
      file = join(casesDir, normalize(url.pathname.slice(7)).replace(/^(\.\.[/\\])+/, ''));
    } else if (url.pathname === '/favicon.ico') {
      res.writeHead(204);
      return res.end();
    }
    if (!file) { res.writeHead(404); return res.end(); }
    const body = await readFile(file);
    res.writeHead(200, { 'content-type': types[extname(file)] || 'application/octet-stream' });
    res.end(body);
  } catch (e) {
    res.writeHead(404);
    res.end(String(e));
  }
});
await new Promise((r) => server.listen(0, '127.0.0.1', r));
const port = server.address().port;

const timer = setTimeout(() => { console.error('browser check timed out after 180 s'); process.exit(4); }, 180_000);
const browser = await launch(modules);
const tab = await browser.newPage();
const consoleLog = [];
const driverNotes = [];
// SwiftShader's performance notes about its own pixel read-back (the
// screenshot) are the browser's, not the asset's: kept apart, reported.
tab.on('console', (m) => {
  if (m.type() !== 'warning' && m.type() !== 'error') return;
  if (driverNote.test(m.text())) driverNotes.push(m.text());
  else consoleLog.push(`${m.type()}: ${m.text()}`);
});
tab.on('pageerror', (e) => consoleLog.push(`pageerror: ${e.message}`));
await tab.goto(`http://127.0.0.1:${port}/`);
await tab.waitForFunction(() => window.pageReady === true);
const { cases } = JSON.parse(await readFile(join(casesDir, 'cases.json'), 'utf8'));
const report = await tab.evaluate((c) => window.runCases(c), cases);
await tab.screenshot({ path: join(outDir, 'screenshot.png') });
await browser.close();
server.close();
clearTimeout(timer);
process.stdout.write(JSON.stringify({ console: consoleLog, driverNotes, cases: report }));
