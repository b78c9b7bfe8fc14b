// Runs the Khronos glTF validator on one file and prints its issue counts as JSON.
// Usage: node validate-gltf.js <module-dir> <file.glb>
const path = require('path');
const fs = require('fs');
const validator = require(path.join(process.argv[2], 'node_modules', 'gltf-validator'));
const data = new Uint8Array(fs.readFileSync(process.argv[3]));
validator.validateBytes(data, { maxIssues: 100 }).then((report) => {
  const i = report.issues;
  console.log(JSON.stringify({
    errors: i.numErrors, warnings: i.numWarnings, infos: i.numInfos, hints: i.numHints,
    messages: i.messages.map((m) => `${m.severity} ${m.code} ${m.pointer || ''} ${m.message}`),
  }));
}).catch((e) => { console.error(String(e)); process.exit(2); });
