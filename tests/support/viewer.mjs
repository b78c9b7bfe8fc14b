// Drives visage's own page (GET /) in headless Chromium as a user would: creates a session from the
// sample face, runs webcam mode on a fake camera (a y4m file), plays the sample clip to its end, then
// makes the service refuse an upload and reads the error the page shows. Reports what it saw as JSON
// on stdout.
//
// usage: node viewer.mjs <modules> <url> <y4m> <out>
//   <modules>  folder whose node_modules holds playwright-core
//   <url>      the service, e.g. http://127.0.0.1:8080
//   <y4m>      the fake camera's video
//   <out>      folder for viewer.png (the screenshot)
//
// The report: `console` (warnings, errors and page errors before the deliberate refusal), `webcam`
// (the page's per-frame log: latency, how far the mesh moved from the previous frame and from the
// neutral, whether a face was found), `clip` (frames tracked, plays finished), `refusal` (the
// error text the page showed, and the console lines of that step). Chromium is Debian's
// (/usr/bin/chromium, or $VISAGE_CHROMIUM).

import { existsSync } from 'node:fs';
import { join } from 'node:path';
import { createRequire } from 'node:module';

const [modules, url, y4m, outDir] = process.argv.slice(2);
const require = createRequire(join(modules, 'package.json'));
const { chromium } = require('playwright-core');
const executablePath = process.env.VISAGE_CHROMIUM || '/usr/bin/chromium';
if (!existsSync(executablePath)) {
  console.error(`Chromium is not at ${executablePath}: install Debian's package (apt-get install chromium) or set VISAGE_CHROMIUM`);
  process.exit(3);
}
const webcamFrames = Number(process.env.VISAGE_VIEWER_FRAMES || 40);
const timer = setTimeout(() => { console.error('viewer check timed out after 300 s'); process.exit(4); }, 300_000);

let browser;
try {
  browser = await chromium.launch({
    executablePath,
    headless: true,
    args: ['--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
      '--use-fake-ui-for-media-stream', '--use-fake-device-for-media-stream',
      `--use-file-for-fake-video-capture=${y4m}`,
      '--disable-quic', '--no-first-run', '--disable-background-networking',
      '--disable-component-update', '--disable-sync'],
  });
} catch (e) {
  console.error(`Chromium (${executablePath}) did not start: ${e.message}`);
  process.exit(3);
}
const context = await browser.newContext({ viewport: { width: 1400, height: 640 } });
await context.grantPermissions(['camera'], { origin: url });
const tab = await context.newPage();
let consoleLog = [];
// SwiftShader's notes about its own pixel read-back are the browser's, not the page's
const driverNote = /GL Driver Message \(OpenGL, Performance, [A-Z_]+, \w+\): GPU stall due to ReadPixels( \(this message will no longer repeat\))?$/;
tab.on('console', (m) => {
  if (m.type() !== 'warning' && m.type() !== 'error') return;
  if (!driverNote.test(m.text())) consoleLog.push(`${m.type()}: ${m.text()}`);
});
tab.on('pageerror', (e) => consoleLog.push(`pageerror: ${e.message}`));
const state = (f) => tab.evaluate(f);
const fail = async (what) => {
  const shown = await tab.$eval('#error', (e) => (e.hidden ? '' : e.textContent)).catch(() => '');
  const seen = await tab.evaluate(() => JSON.stringify({
    webcam: { on: window.visage.webcam.on, frames: window.visage.webcam.frames },
    stats: document.getElementById('webcam-stats').textContent,
    video: [document.getElementById('video').videoWidth, document.getElementById('video').readyState],
    errors: window.visage.errors,
  })).catch((e) => e.message);
  console.error(`page state: ${seen}`);
  console.error(`${what}; the page shows: ${shown || '(no error)'}; console: ${consoleLog.join(' | ')}`);
  await tab.screenshot({ path: join(outDir, 'viewer.png') }).catch(() => {});
  process.exit(5);
};

await tab.goto(`${url}/`);
await tab.waitForFunction(() => window.visage?.ready === true, null, { timeout: 60_000 }).catch(() => fail('the page did not start'));
// the server may hold sessions already, and the page shows the first: wait for the new one
const before = await state(() => window.visage.session?.id ?? null);
await tab.click('#new-sample');
await tab.waitForFunction((old) => window.visage.geometry && window.visage.session?.sample === 'face' && window.visage.session.id !== old, before, { timeout: 120_000 })
  .catch(() => fail('no sample session'));

// webcam mode
await tab.click('#webcam');
await tab.waitForFunction((n) => window.visage.webcam.frames >= n || window.visage.errors.length > 0, webcamFrames, { timeout: 180_000 })
  .catch((e) => fail(`webcam mode did not reach its frames (${e.message.split('\n')[0]})`));
const webcam = await state(() => ({ frames: window.visage.webcam.frames, fps: window.visage.webcam.fps, log: window.visage.webcam.log }));
await tab.click('#webcam');
await tab.waitForFunction(() => !window.visage.webcam.on);
if ((await state(() => window.visage.errors.length)) > 0) await fail('webcam mode failed');

// the sample clip, played to its end
await tab.click('#play-sample');
await tab.waitForFunction(() => window.visage.clipPlays >= 1 || window.visage.errors.length > 0, null, { timeout: 240_000 })
  .catch(() => fail('the sample clip did not play to its end'));
if ((await state(() => window.visage.errors.length)) > 0) await fail('the sample clip failed');
const clip = await state(() => ({ frames: window.visage.clip.frames.length, plays: window.visage.clipPlays }));
await tab.screenshot({ path: join(outDir, 'viewer.png') });
const seen = consoleLog;

// a refusal, shown in words: an upload whose features do not fit the mesh
consoleLog = [];
await tab.setInputFiles('#mesh-file', {
  name: 'tetra.obj', mimeType: 'model/obj',
  buffer: Buffer.from('v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n'),
});
await tab.fill('#features', '0, 1, 99');
await tab.click('#upload button[type=submit]');
await tab.waitForFunction(() => !document.getElementById('error').hidden, null, { timeout: 30_000 })
  .catch(() => fail('the refusal was not shown'));
const refusal = { text: await tab.$eval('#error', (e) => e.textContent), console: consoleLog };

await browser.close();
clearTimeout(timer);
process.stdout.write(JSON.stringify({ console: seen, webcam, clip, refusal }));
