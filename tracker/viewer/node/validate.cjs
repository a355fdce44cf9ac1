// Validate glTF files with the Khronos glTF-Validator (npm gltf-validator).
// usage: node validate.cjs FILE.glb...   prints one JSON report per line: {file, issues: {numErrors,
// numWarnings, numInfos, numHints, messages}, info}; exit status 0 (the test reads the counts).
const fs = require('fs');
const path = require('path');
const validator = require(path.join(__dirname, '..', '..', '..', 'node_modules', 'gltf-validator'));

(async () => {
  for (const file of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
      uri: path.basename(file), maxIssues: 100,
      externalResourceFunction: () => Promise.reject(new Error('no external resources')),
    });
    console.log(JSON.stringify({file, issues: report.issues, info: report.info}));
  }
})().catch((e) => { console.error(String(e)); process.exit(1); });
