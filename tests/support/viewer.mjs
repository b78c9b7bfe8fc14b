// Drives visage's own page (GET /) in headless Chromium as a user would: creates a session from the
// sample face, runs webcam mode on a fake camera (a y4m file), plays the sample clip to its end, then
// makes the service refuse an upload and reads the error the page shows. Reports what it saw as JSON
// on stdout.
//
// usage: node viewer.mjs <modules> <url> <y4m> <out>
//   <modules>  folder whose node_modules holds playwright-core
//   <url>      the service, e.g. http://127.0.0.1:8080
//   <y4m>      the fake camera's video
//   <out>      folder for viewer-webcam.png and viewer.png (webcam mode, then the clip's end)
//
// The report: `console` (warnings, errors and page errors before the deliberate refusal), `webcam`
// (the page's per-frame log: latency, how far the mesh moved from the previous frame and from the
// neutral, whether a face was found), `clip` (frames tracked, plays finished), `downloaded` (the
// clip GLB the page saved: name, size, magic), `refusal` (the
// error text the page showed, and the console lines of that step). Chromium is Debian's
// (/usr/bin/chromium, or $VISAGE_CHROMIUM).

import { join } from 'node:path';
import { readFile } from 'node:fs/promises';
import { launch, driverNote } from './chromium.mjs';

const [modules, url, y4m, outDir] = process.argv.slice(2);
const webcamFrames = Number(process.env.VISAGE_VIEWER_FRAMES || 40);
const timer = setTimeout(() => { console.error('viewer check timed out after 300 s'); process.exit(4); }, 300_000);
const browser = await launch(modules, ['--use-fake-ui-for-media-stream', '--use-fake-device-for-media-stream',
  `--use-file-for-fake-video-capture=${y4m}`]);
const context = await browser.newContext({ viewport: { width: 1400, height: 640 } });
await context.grantPermissions(['camera'], { origin: url });
const tab = await context.newPage();
let consoleLog = [];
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
await tab.screenshot({ path: join(outDir, 'viewer-webcam.png') });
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
// the clip as GLB, built by the service from the same frames
const [download] = await Promise.all([tab.waitForEvent('download', { timeout: 240_000 }), tab.click('#download')])
  .catch((e) => fail(`no download (${e.message.split('\n')[0]})`));
const glbPath = join(outDir, 'viewer-clip.glb');
await download.saveAs(glbPath);
const glb = await readFile(glbPath);
const downloaded = { name: download.suggestedFilename(), bytes: glb.length, magic: glb.subarray(0, 4).toString('latin1') };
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
process.stdout.write(JSON.stringify({ console: seen, webcam, clip, downloaded, refusal }));
