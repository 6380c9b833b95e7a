// Reads a NumPy .npz in the browser: the file torchphong render --save-gbuffer, tp.onnx.save_inputs and
// export/run_numpy.py use (one .npy per graph input, in a zip archive, stored uncompressed as np.savez writes it).
// readNpz(ArrayBuffer) -> {name: {dtype, shape, data: Float32Array}}; every array is converted to float32.

const LITTLE = true;

function zipEntries(buffer) {
  const view = new DataView(buffer);
  // The end-of-central-directory record: the last 0x06054b50 within the final 64 KiB + 22 bytes.
  let end = -1;
  for (let i = buffer.byteLength - 22; i >= Math.max(0, buffer.byteLength - 65557); i--) {
    if (view.getUint32(i, LITTLE) === 0x06054b50) { end = i; break; }
  }
  if (end < 0) throw new Error('not a .npz (zip) file: no end of central directory');
  let count = view.getUint16(end + 10, LITTLE);
  let offset = view.getUint32(end + 16, LITTLE);
  if (offset === 0xffffffff || count === 0xffff) {  // zip64: the locator sits just before the record
    const locator = end - 20;
    if (view.getUint32(locator, LITTLE) !== 0x07064b50) throw new Error('.npz: broken zip64 locator');
    const record = Number(view.getBigUint64(locator + 8, LITTLE));
    count = Number(view.getBigUint64(record + 32, LITTLE));
    offset = Number(view.getBigUint64(record + 48, LITTLE));
  }
  const entries = [];
  const decoder = new TextDecoder();
  for (let k = 0; k < count; k++) {
    if (view.getUint32(offset, LITTLE) !== 0x02014b50) throw new Error('.npz: broken central directory');
    const method = view.getUint16(offset + 10, LITTLE);
    let size = view.getUint32(offset + 24, LITTLE);  // uncompressed (= compressed: stored)
    const nameLength = view.getUint16(offset + 28, LITTLE);
    const extraLength = view.getUint16(offset + 30, LITTLE);
    const commentLength = view.getUint16(offset + 32, LITTLE);
    let local = view.getUint32(offset + 42, LITTLE);
    const name = decoder.decode(new Uint8Array(buffer, offset + 46, nameLength));
    // Zip64 extra field (id 1): in order, the 64-bit size, compressed size and local header offset, each only
    // where its 32-bit field is 0xffffffff.
    const compressed = view.getUint32(offset + 20, LITTLE);
    let p = offset + 46 + nameLength;
    const extraEnd = p + extraLength;
    while (p + 4 <= extraEnd) {
      const id = view.getUint16(p, LITTLE), len = view.getUint16(p + 2, LITTLE);
      if (id === 1) {
        let q = p + 4;
        if (size === 0xffffffff) { size = Number(view.getBigUint64(q, LITTLE)); q += 8; }
        if (compressed === 0xffffffff) q += 8;
        if (local === 0xffffffff) local = Number(view.getBigUint64(q, LITTLE));
      }
      p += 4 + len;
    }
    if (method !== 0) throw new Error(`${name}: compressed (np.savez_compressed); save with np.savez`);
    const start = local + 30 + view.getUint16(local + 26, LITTLE) + view.getUint16(local + 28, LITTLE);
    entries.push({ name, bytes: new Uint8Array(buffer, start, size) });
    offset += 46 + nameLength + extraLength + commentLength;
  }
  return entries;
}

const TYPES = { f4: [Float32Array, 4], f8: [Float64Array, 8], f2: [Uint16Array, 2], i4: [Int32Array, 4],
                i8: [BigInt64Array, 8], u1: [Uint8Array, 1], b1: [Uint8Array, 1] };

function halfToFloat(h) {
  const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 0x1f, f = h & 0x3ff;
  if (e === 0) return s * f * 2 ** -24;
  if (e === 31) return f ? NaN : s * Infinity;
  return s * (1 + f / 1024) * 2 ** (e - 15);
}

export function readNpy(bytes, name = 'array') {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  if (bytes[0] !== 0x93 || String.fromCharCode(...bytes.subarray(1, 6)) !== 'NUMPY') {
    throw new Error(`${name}: not a .npy array`);
  }
  const major = bytes[6];
  const headerLength = major === 1 ? view.getUint16(8, LITTLE) : view.getUint32(8, LITTLE);
  const headerStart = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(bytes.subarray(headerStart, headerStart + headerLength));
  const descr = /'descr':\s*'([<>|=])(\w\d)'/.exec(header);
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header);
  if (!descr || !shape) throw new Error(`${name}: unreadable .npy header ${header}`);
  if (/'fortran_order':\s*True/.test(header)) throw new Error(`${name}: Fortran-ordered; save a C-contiguous array`);
  if (descr[1] === '>') throw new Error(`${name}: big-endian data`);
  const type = TYPES[descr[2]];
  if (!type) throw new Error(`${name}: unsupported dtype ${descr[2]}`);
  const dims = shape[1].split(',').map((s) => s.trim()).filter((s) => s).map(Number);
  const count = dims.reduce((a, b) => a * b, 1);
  const start = headerStart + headerLength;
  const raw = bytes.slice(start, start + count * type[1]);  // a copy: aligned for the typed array
  const values = new type[0](raw.buffer, 0, count);
  const data = new Float32Array(count);
  for (let i = 0; i < count; i++) {
    data[i] = descr[2] === 'f2' ? halfToFloat(values[i]) : Number(values[i]);
  }
  return { dtype: 'float32', shape: dims, data };
}

export function readNpz(buffer) {
  const arrays = {};
  for (const { name, bytes } of zipEntries(buffer)) {
    if (!name.endsWith('.npy')) continue;
    const key = name.slice(0, -4);
    arrays[key] = readNpy(bytes, key);
  }
  return arrays;
}
