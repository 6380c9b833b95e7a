// torchphong's parity cases in onnxruntime-node: node node_runner.mjs NODE_MODULES DATA_DIR
//
// NODE_MODULES is the folder holding onnxruntime-node (export/web/node_modules after bash export/web/setup.sh);
// DATA_DIR the folder js_runtime.py wrote (manifest.json, the model, raw input tensors). Writes the outputs
// and result.json into DATA_DIR. Exits 0 when it could run the manifest (a case that fails is in the result).
import { readFile, writeFile } from 'node:fs/promises';
import { createRequire } from 'node:module';
import path from 'node:path';

import { runJobs } from './cases.mjs';

const [modules, dir] = process.argv.slice(2);
if (!modules || !dir) {
  console.error('usage: node node_runner.mjs NODE_MODULES DATA_DIR');
  process.exit(2);
}
// Resolve onnxruntime-node from the given node_modules, not from this file's folder (it is package data).
const require = createRequire(path.join(path.resolve(modules), 'index.js'));
const ort = require('onnxruntime-node');
const inside = (name) => {
  if (path.basename(name) !== name) throw new Error(`not a plain file name: ${name}`);
  return path.join(dir, name);
};
const io = {
  read: async (name) => new Uint8Array(await readFile(inside(name))),
  write: async (name, bytes) => writeFile(inside(name), bytes),
};
const manifest = JSON.parse(await readFile(path.join(dir, 'manifest.json'), 'utf8'));
const result = await runJobs(ort, manifest, io);
result.runtime = `onnxruntime-node ${ort.env.versions.node} (CPU, node ${process.versions.node})`;
await writeFile(path.join(dir, 'result.json'), JSON.stringify(result));
