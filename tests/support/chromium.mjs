// Debian's headless Chromium for the browser tests, started through playwright-core.
//
// launch(modules, extraArgs): `modules` is the folder whose node_modules holds playwright-core;
// Chromium is /usr/bin/chromium or $VISAGE_CHROMIUM. Exits 3, saying what is missing, when it is
// not there or does not start. WebGL runs in SwiftShader (software).
//
// driverNote: SwiftShader's performance notes about its own pixel read-back (screenshots), which
// are the browser's, not the page's.

import { existsSync } from 'node:fs';
import { join } from 'node:path';
import { createRequire } from 'node:module';

export const driverNote = /GL Driver Message \(OpenGL, Performance, [A-Z_]+, \w+\): GPU stall due to ReadPixels( \(this message will no longer repeat\))?$/;

export async function launch(modules, extraArgs = []) {
  const require = createRequire(join(modules, 'package.json'));
  const { chromium } = require('playwright-core');
  const executablePath = process.env.VISAGE_CHROMIUM || '/usr/bin/chromium';
  if (!existsSync(executablePath)) {
    console.error(`Chromium is not at ${executablePath}: install Debian's package (apt-get install chromium) or set VISAGE_CHROMIUM`);
    process.exit(3);
  }
  try {
    return await chromium.launch({
      executablePath,
      headless: true,
      args: ['--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
        '--disable-quic', '--no-first-run', '--disable-background-networking',
        '--disable-component-update', '--disable-sync', ...extraArgs],
    });
  } catch (e) {
    console.error(`Chromium (${executablePath}) did not start: ${e.message}`);
    process.exit(3);
  }
}
