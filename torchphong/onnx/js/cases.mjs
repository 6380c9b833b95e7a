// The parity cases of torchphong's check, run in onnxruntime-node or onnxruntime-web: one runner for both.
//
// The Python side (torchphong/onnx/js_runtime.py) writes a folder: manifest.json (which models, levels and
// input sets), each model file and each input tensor as raw little-endian bytes (float32, or float16 for a
// float16 export). This module reads them through `io` (node's fs or the page's fetch), runs every set at every
// optimization level and writes each output tensor back as raw bytes, plus result.json, which holds only names,
// dtypes, shapes, file names, timings and the runtime's own error messages. No tensor crosses as text.

const ARRAYS = { float32: Float32Array, float16: Uint16Array, float64: Float64Array, int64: BigInt64Array,
                 int32: Int32Array, bool: Uint8Array };

function tensorFromBytes(ort, spec, bytes) {
  const Type = ARRAYS[spec.dtype];
  if (!Type) throw new Error(`${spec.name}: unsupported dtype ${spec.dtype}`);
  // A fresh, aligned copy: the bytes may sit at an offset a typed array of this element size cannot start at.
  const copy = new Uint8Array(bytes.byteLength);
  copy.set(bytes);
  const data = new Type(copy.buffer, 0, bytes.byteLength / Type.BYTES_PER_ELEMENT);
  return new ort.Tensor(spec.dtype, data, spec.shape);
}

function tensorBytes(tensor) {
  const d = tensor.data;
  return new Uint8Array(d.buffer, d.byteOffset, d.byteLength);
}

function message(err) {
  return String((err && err.message) || err).trim();
}

export async function runJobs(ort, manifest, io) {
  const options = (level) => {
    const o = { graphOptimizationLevel: level, executionProviders: [manifest.provider], logSeverityLevel: 3 };
    if (manifest.provider === 'cpu' && manifest.threads) {
      o.intraOpNumThreads = manifest.threads;
      o.interOpNumThreads = 1;
    }
    return o;
  };
  const jobs = [];
  for (const [j, job] of manifest.jobs.entries()) {
    const model = await io.read(job.model);
    const levels = {};
    for (const level of job.levels) {
      const cases = [];
      let session = null;
      try {
        session = await ort.InferenceSession.create(model, options(level));
      } catch (err) {
        // A graph this runtime cannot load fails every case at this level, with the runtime's exact message.
        for (let i = 0; i < job.cases.length; i++) cases.push({ error: `cannot load the graph: ${message(err)}` });
        levels[level] = cases;
        continue;
      }
      try {
        for (const [i, c] of job.cases.entries()) {
          try {
            const feeds = {};
            for (const spec of c.inputs) feeds[spec.name] = tensorFromBytes(ort, spec, await io.read(spec.file));
            const out = await session.run(feeds);
            const times = [];
            for (let r = 0; r < (job.repeats || 0); r++) {
              const t0 = performance.now();
              await session.run(feeds);
              times.push(performance.now() - t0);
            }
            const outputs = [];
            for (const name of session.outputNames) {
              const file = `out_${j}_${level}_${i}_${name}.bin`;
              await io.write(file, tensorBytes(out[name]));
              outputs.push({ name, dtype: out[name].type, shape: Array.from(out[name].dims), file });
            }
            cases.push({ outputs, times_ms: times });
          } catch (err) {
            cases.push({ error: message(err) });
          }
        }
      } finally {
        await session.release();
      }
      levels[level] = cases;
    }
    jobs.push({ levels });
  }
  return { jobs };
}
