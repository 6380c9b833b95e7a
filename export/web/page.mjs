// The live shading page (index.html): onnxruntime-web runs an exported shading graph on a G-buffer .npz.
//
// Settings: the model (one of the loaded graphs), light 0's position (x, y, z; its w, point or directional,
// stays as in the G-buffer) and the shininess, which replaces the G-buffer's material_shininess by one value
// for every pixel. The image is the graph's linear output in 8-bit sRGB, the batch side by side, exactly as
// export/run_numpy.py writes it. config.json (written by torchphong serve-web) names the files to load first;
// the file pickers load others. window.tpPage tells a test what was drawn: frames, settings, ms.
import { readNpz } from './npz.mjs';

const $ = (id) => document.getElementById(id);
const status = (text, error = false) => { $('status').textContent = text; $('status').className = error ? 'error' : ''; };
const state = { models: [], sessions: new Map(), gbuffer: null, busy: false, pending: false };
window.tpPage = { frames: 0, settings: null, ms: null, error: null, runtime: '' };

ort.env.wasm.wasmPaths = new URL('ort/', location.href).href;

function settings() {
  return {
    model: Number($('model').value),
    light: [Number($('light-x').value), Number($('light-y').value), Number($('light-z').value)],
    shininess: Number($('shininess').value),
  };
}

function showValues() {
  for (const id of ['light-x', 'light-y', 'light-z', 'shininess']) {
    $(id).parentElement.querySelector('output').textContent = Number($(id).value).toFixed(id === 'shininess' ? 0 : 2);
  }
  $('model-name').textContent = state.models[Number($('model').value)]?.name ?? '';
}

async function session(index) {
  if (!state.sessions.has(index)) {
    const s = await ort.InferenceSession.create(state.models[index].bytes, { executionProviders: ['wasm'] });
    state.sessions.set(index, s);
  }
  return state.sessions.get(index);
}

function halfBits(x) {  // float32 -> float16 bits, round to nearest even (for a float16 export's inputs)
  const f = new Float32Array([x]), u = new Uint32Array(f.buffer)[0];
  const sign = (u >>> 16) & 0x8000, exp = ((u >>> 23) & 0xff) - 127 + 15, mant = u & 0x7fffff;
  if (exp >= 31) return sign | 0x7c00 | (((u >>> 23) & 0xff) === 0xff && mant ? 0x200 : 0);
  if (exp <= 0) {
    if (exp < -10) return sign;
    const m = (mant | 0x800000) >>> (1 - exp + 13), rest = (mant | 0x800000) & ((1 << (1 - exp + 13)) - 1);
    const half = 1 << (1 - exp + 12);
    return sign | (m + (rest > half || (rest === half && (m & 1)) ? 1 : 0));
  }
  let h = sign | (exp << 10) | (mant >>> 13);
  const rest = mant & 0x1fff;
  if (rest > 0x1000 || (rest === 0x1000 && (h & 1))) h += 1;
  return h;
}

function tensor(type, data, shape) {
  if (type === 'float16') return new ort.Tensor('float16', Uint16Array.from(data, halfBits), shape);
  return new ort.Tensor('float32', data, shape);
}

function feeds(sess, s) {
  const g = state.gbuffer;
  const f = {};
  const meta = sess.inputMetadata ?? [];
  for (const name of sess.inputNames) {
    const m = meta.find?.((x) => x.name === name);
    const type = m && m.type === 'float16' ? 'float16' : 'float32';
    let { data, shape } = g[name] ?? {};
    if (!data) throw new Error(`the G-buffer has no ${name}`);
    if (name === 'light_position' && shape[1] > 0) {
      data = data.slice();
      for (let b = 0; b < shape[0]; b++) data.set(s.light, b * shape[1] * 4);  // light 0's x, y, z in every batch
    }
    if (name === 'material_shininess') {
      data = new Float32Array([s.shininess]);
      shape = [1, 1, 1, 1];
    }
    f[name] = tensor(type, data, shape);
  }
  return f;
}

function toFloat(t) {
  if (t.type !== 'float16') return t.data;
  const out = new Float32Array(t.data.length);
  for (let i = 0; i < out.length; i++) out[i] = Number(t.data[i]);  // Float16Array, or bits below
  if (t.data instanceof Uint16Array) {
    for (let i = 0; i < out.length; i++) {
      const h = t.data[i], e = (h >> 10) & 0x1f, m = h & 0x3ff, sg = h & 0x8000 ? -1 : 1;
      out[i] = e === 0 ? sg * m * 2 ** -24 : e === 31 ? (m ? NaN : sg * Infinity) : sg * (1 + m / 1024) * 2 ** (e - 15);
    }
  }
  return out;
}

function srgb8(x) {  // IEC 61966-2-1, clamped, as export/run_numpy.py's to_srgb8
  const v = Math.min(Math.max(x, 0), 1);
  const s = v <= 0.0031308 ? 12.92 * v : 1.055 * Math.pow(v, 1 / 2.4) - 0.055;
  return Math.floor(s * 255 + 0.5);
}

function draw(image) {
  const [b, , h, w] = image.dims;
  const data = toFloat(image);
  const canvas = $('canvas');
  canvas.width = b * w;
  canvas.height = h;
  const pixels = new ImageData(b * w, h);
  for (let n = 0; n < b; n++) {
    for (let y = 0; y < h; y++) {
      for (let x = 0; x < w; x++) {
        const o = ((y * b * w) + n * w + x) * 4;
        for (let c = 0; c < 3; c++) pixels.data[o + c] = srgb8(data[((n * 3 + c) * h + y) * w + x]);
        pixels.data[o + 3] = 255;
      }
    }
  }
  canvas.getContext('2d').putImageData(pixels, 0, 0);
}

async function render() {
  if (!state.gbuffer || !state.models.length) return;
  if (state.busy) { state.pending = true; return; }  // one frame at a time; the latest settings win
  state.busy = true;
  try {
    do {
      state.pending = false;
      const s = settings();
      const sess = await session(s.model);
      const t0 = performance.now();
      const out = await sess.run(feeds(sess, s));
      const ms = performance.now() - t0;
      draw(out[sess.outputNames[0]]);
      Object.assign(window.tpPage, { frames: window.tpPage.frames + 1, settings: s, ms });
      status(`${state.models[s.model].name}: ${ms.toFixed(1)} ms per frame (${$('canvas').width}x${$('canvas').height})\n` +
             `onnxruntime-web ${ort.env.versions.web}, WASM, ${ort.env.wasm.numThreads} threads` +
             `${self.crossOriginIsolated ? '' : ' (page not cross-origin isolated: one thread)'}`);
    } while (state.pending);
  } catch (err) {
    window.tpPage.error = String((err && err.message) || err);
    status(window.tpPage.error, true);
  } finally {
    state.busy = false;
  }
}

function useGbuffer(arrays) {
  state.gbuffer = arrays;
  const lp = arrays.light_position;
  for (const id of ['light-x', 'light-y', 'light-z']) $(id).disabled = !lp || lp.shape[1] === 0;
  if (lp && lp.shape[1] > 0) ['light-x', 'light-y', 'light-z'].forEach((id, i) => { $(id).value = lp.data[i]; });
  if (arrays.material_shininess) $('shininess').value = arrays.material_shininess.data[0];
  showValues();
}

function useModels(models) {
  state.models = models;
  state.sessions.clear();
  $('model').max = String(Math.max(0, models.length - 1));
  $('model').value = '0';
  showValues();
}

async function fetchBytes(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return new Uint8Array(await r.arrayBuffer());
}

async function start() {
  for (const id of ['model', 'light-x', 'light-y', 'light-z', 'shininess']) {
    $(id).addEventListener('input', () => { showValues(); render(); });
  }
  $('model-files').addEventListener('change', async (e) => {
    useModels(await Promise.all([...e.target.files].map(async (f) => ({ name: f.name, bytes: new Uint8Array(await f.arrayBuffer()) }))));
    render();
  });
  $('gbuffer-file').addEventListener('change', async (e) => {
    useGbuffer(readNpz(await e.target.files[0].arrayBuffer()));
    render();
  });
  const r = await fetch('config.json');
  if (!r.ok) { status('choose an exported model (.onnx) and a G-buffer (.npz)'); return; }
  const config = await r.json();
  useModels(await Promise.all(config.models.map(async (m) => ({ name: m.name, bytes: await fetchBytes(m.url) }))));
  useGbuffer(readNpz((await fetchBytes(config.gbuffer)).buffer));
  await render();
}

start().catch((err) => { window.tpPage.error = String((err && err.message) || err); status(window.tpPage.error, true); });
