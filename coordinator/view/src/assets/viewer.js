// relight's viewer: the scene's patches coloured by their radiosity, frame by frame.
//
// Reads ./api/scene (view.json, frames final, the PNG exposure, the tone map's constants),
// ./api/mesh (mesh.bin: see coordinator/src/view/scene_file.rs) and ./api/frame/K (frame K of
// radiosity.npy, loaded on demand). Colours are the PNG previews' own: smooth shading gives each
// corner the area-weighted mean radiosity of the coplanar patches meeting there (as
// image::corner_values, in the same f64 order), then `srgb(clamp(B * exposure))` per pixel with
// image::tone's constants. The URL carries the view: frame (1-based), ev, shading, cam.

import * as THREE from 'three';
import { OrbitControls } from './three/OrbitControls.js';

const TEXTURE_WIDTH = 4096; // texels per row of the value textures: id -> (id & 4095, id >> 12)
const CACHE_BYTES = 256 * 1024 * 1024; // frames kept in memory
const PREFETCH = 6; // frames fetched ahead while playing
const STATUS_POLL_MS = 1000; // while a job still writes frames

const $ = (id) => document.getElementById(id);
const ui = {
  canvas: $('canvas'), message: $('message'), readout: $('readout'), play: $('play'), frame: $('frame'),
  frameLabel: $('frame-label'), fps: $('fps'), ev: $('ev'), evLabel: $('ev-label'), shading: $('shading'),
  outline: $('outline'), jobCamera: $('job-camera'), link: $('link'), title: $('title'),
};

// What tests and measurements read (tests/browser/drive.mjs).
const probe = window.relight = {
  ready: false, firstPictureMs: null, shownFrame: 0, framesShown: 0, error: null, finalFrames: 0, picked: null,
};

function fail(message) {
  probe.error = message;
  ui.message.textContent = message;
  ui.message.classList.add('error');
}

async function fetchOk(url) {
  const response = await fetch(url);
  if (!response.ok) throw new Error(`${url}: ${response.status} ${(await response.text()).trim()}`);
  return response;
}

// --- mesh.bin ---------------------------------------------------------------------------------

function decodeMesh(buffer, view) {
  if (new Uint8Array(new Uint16Array([1]).buffer)[0] !== 1) throw new Error('this machine is big-endian');
  const magic = new TextDecoder().decode(new Uint8Array(buffer, 0, 6));
  if (magic !== 'RLMESH') throw new Error('mesh.bin: not a relight mesh');
  const header = new Uint32Array(buffer, 8, 6);
  const [version, patches, vertices, triangles, corners, frames] = header;
  if (version !== 1 || patches !== view.patches || frames !== view.frames) {
    throw new Error('mesh.bin does not match view.json: render again');
  }
  let at = 32;
  const take = (Type, count) => {
    const array = new Type(buffer, at, count);
    at += count * Type.BYTES_PER_ELEMENT;
    return array;
  };
  return {
    patches, vertices, triangles, corners, frames,
    area: take(Float64Array, patches),
    position: take(Float32Array, vertices * 3),
    firstVertex: take(Uint32Array, patches + 1),
    index: take(Uint32Array, triangles * 3),
    rows: take(Uint32Array, patches * 2),
    corner: take(Uint32Array, vertices * 2),
    light: take(Float32Array, frames * 12),
  };
}

// Per vertex, its rows (front, back): for flat shading and picking.
function vertexRows(mesh) {
  const rows = new Uint32Array(mesh.vertices * 2);
  for (let p = 0; p < mesh.patches; p++) {
    for (let v = mesh.firstVertex[p]; v < mesh.firstVertex[p + 1]; v++) {
      rows[v * 2] = mesh.rows[p * 2];
      rows[v * 2 + 1] = mesh.rows[p * 2 + 1];
    }
  }
  return rows;
}

// --- shaders -----------------------------------------------------------------------------------

function toneDefines(tone) {
  const f = (x) => Number(x).toPrecision(9);
  return `#define SRGB_LINEAR_LIMIT ${f(tone.linear_limit)}
#define SRGB_LINEAR_SLOPE ${f(tone.linear_slope)}
#define SRGB_SCALE ${f(tone.scale)}
#define SRGB_OFFSET ${f(tone.offset)}
#define SRGB_GAMMA ${f(tone.gamma)}
vec3 srgb(vec3 linear) {
  vec3 x = clamp(linear, 0.0, 1.0);
  return mix(SRGB_SCALE * pow(x, vec3(1.0 / SRGB_GAMMA)) - SRGB_OFFSET, SRGB_LINEAR_SLOPE * x,
             lessThanEqual(x, vec3(SRGB_LINEAR_LIMIT)));
}
`;
}

const VERTEX = `precision highp float;
precision highp int;
uniform mat4 modelViewMatrix;
uniform mat4 projectionMatrix;
uniform highp sampler2D uValues;
uniform bool uSmooth;
in vec3 position;
in uvec2 aRow;
in uvec2 aCorner;
out vec3 vFront;
out vec3 vBack;
out vec3 vView;
flat out uvec2 vRow;
vec3 valueOf(uint id) { return texelFetch(uValues, ivec2(int(id & 4095u), int(id >> 12)), 0).rgb; }
void main() {
  uvec2 ids = uSmooth ? aCorner : aRow;
  vFront = valueOf(ids.x);
  vBack = valueOf(ids.y);
  vRow = aRow;
  vec4 view = modelViewMatrix * vec4(position, 1.0);
  vView = view.xyz;
  gl_Position = projectionMatrix * view;
}`;

// Until a frame is final (uPreview), the patches are drawn grey by how squarely they face the
// eye, so that a job's scene can be looked around while it runs.
const FRAGMENT = (tone) => `precision highp float;
precision highp int;
uniform float uExposure;
uniform bool uPreview;
in vec3 vFront;
in vec3 vBack;
in vec3 vView;
flat in uvec2 vRow;
out vec4 colour;
${toneDefines(tone)}
void main() {
  if (uPreview) {
    vec3 normal = normalize(cross(dFdx(vView), dFdy(vView)));
    colour = vec4(vec3(0.12 + 0.3 * abs(dot(normal, normalize(vView)))), 1.0);
    return;
  }
  colour = vec4(srgb((gl_FrontFacing ? vFront : vBack) * uExposure), 1.0);
}`;

// Picking: the row under the pointer, plus one, in the four bytes of the pixel (0: none).
const PICK_FRAGMENT = `precision highp float;
precision highp int;
in vec3 vFront;
in vec3 vBack;
in vec3 vView;
flat in uvec2 vRow;
out vec4 colour;
void main() {
  uint id = (gl_FrontFacing ? vRow.x : vRow.y) + 1u;
  colour = vec4(uvec4(id & 255u, (id >> 8) & 255u, (id >> 16) & 255u, id >> 24)) / 255.0;
}`;

const LIGHT_VERTEX = `precision highp float;
uniform mat4 modelViewMatrix;
uniform mat4 projectionMatrix;
in vec3 position;
void main() { gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0); }`;

const LIGHT_FRAGMENT = (tone) => `precision highp float;
uniform vec3 uExitance;
uniform float uExposure;
out vec4 colour;
${toneDefines(tone)}
void main() { colour = vec4(srgb(uExitance * uExposure), 1.0); }`;

function valueTexture(count) {
  const height = Math.max(1, Math.ceil(count / TEXTURE_WIDTH));
  const texture = new THREE.DataTexture(new Float32Array(TEXTURE_WIDTH * height * 4), TEXTURE_WIDTH, height,
    THREE.RGBAFormat, THREE.FloatType);
  texture.minFilter = texture.magFilter = THREE.NearestFilter;
  texture.generateMipmaps = false;
  return texture;
}

// --- the scene ---------------------------------------------------------------------------------

class Viewer {
  constructor(info, mesh) {
    this.info = info;
    this.view = info.view;
    this.mesh = mesh;
    this.frameBytes = this.view.rows * 12;
    this.cache = new Map(); // frame (1-based) -> Float32Array rows x 3, in use order
    this.loading = new Map(); // frame -> Promise
    this.cacheFrames = Math.max(PREFETCH + 2, Math.floor(CACHE_BYTES / Math.max(1, this.frameBytes)));
    this.finalFrames = info.status.final_frames;
    this.frame = 1;
    this.values = null;
    this.playing = false;
    this.renderer = new THREE.WebGLRenderer({ canvas: ui.canvas, antialias: true });
    this.renderer.setClearColor(0x000000, 1);
    this.renderer.outputColorSpace = THREE.LinearSRGBColorSpace; // our shaders encode sRGB themselves
    this.scene = new THREE.Scene();
    this.pickScene = new THREE.Scene();
    this.buildMesh();
    this.buildLight();
    this.buildCamera();
    this.pickTarget = new THREE.WebGLRenderTarget(1, 1, { type: THREE.UnsignedByteType });
    this.cornerWeights = this.cornerWeightsOf();
  }

  buildMesh() {
    const m = this.mesh;
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(m.position, 3));
    const rows = new THREE.Uint32BufferAttribute(vertexRows(m), 2);
    rows.gpuType = THREE.IntType;
    const corners = new THREE.Uint32BufferAttribute(m.corner, 2);
    corners.gpuType = THREE.IntType;
    geometry.setAttribute('aRow', rows);
    geometry.setAttribute('aCorner', corners);
    geometry.setIndex(new THREE.Uint32BufferAttribute(m.index, 1));
    geometry.computeBoundingSphere();
    this.rowTexture = valueTexture(this.view.rows);
    this.cornerTexture = valueTexture(m.corners);
    this.uniforms = {
      uValues: { value: this.cornerTexture }, uSmooth: { value: true }, uExposure: { value: 1 },
      uPreview: { value: true },
    };
    const side = THREE.DoubleSide; // sides = "both": one row seen from either side
    this.material = new THREE.RawShaderMaterial({
      glslVersion: THREE.GLSL3, vertexShader: VERTEX, fragmentShader: FRAGMENT(this.info.tone),
      uniforms: this.uniforms, side,
    });
    const pick = new THREE.RawShaderMaterial({
      glslVersion: THREE.GLSL3, vertexShader: VERTEX, fragmentShader: PICK_FRAGMENT, uniforms: this.uniforms, side,
    });
    this.scene.add(new THREE.Mesh(geometry, this.material));
    this.pickScene.add(new THREE.Mesh(geometry, pick));
  }

  buildLight() {
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(12), 3));
    geometry.setIndex([0, 1, 2, 0, 2, 3]);
    this.lightUniforms = { uExitance: { value: new THREE.Vector3() }, uExposure: this.uniforms.uExposure };
    const material = new THREE.RawShaderMaterial({
      glslVersion: THREE.GLSL3, vertexShader: LIGHT_VERTEX, fragmentShader: LIGHT_FRAGMENT(this.info.tone),
      uniforms: this.lightUniforms, side: THREE.FrontSide, // it emits on the side u x v only
    });
    this.light = new THREE.Mesh(geometry, material);
    this.light.frustumCulled = false;
    const edges = new THREE.BufferGeometry(); // the same corners, as a loop without the diagonal
    edges.setAttribute('position', geometry.attributes.position);
    this.outline = new THREE.LineLoop(edges, new THREE.LineBasicMaterial({ color: 0xffd75e }));
    this.outline.frustumCulled = false;
    this.scene.add(this.light, this.outline);
  }

  buildCamera() {
    const min = new THREE.Vector3(...this.view.bounds_min);
    const max = new THREE.Vector3(...this.view.bounds_max);
    this.centre = min.clone().add(max).multiplyScalar(0.5);
    this.size = Math.max(max.distanceTo(min), 1e-6);
    const job = this.view.camera;
    this.camera = new THREE.PerspectiveCamera(job ? job.fov_y_deg : 50, 1, 1, 2);
    if (job) this.camera.up.set(...job.up).normalize();
    this.controls = new OrbitControls(this.camera, ui.canvas);
    this.controls.addEventListener('change', () => this.requestRender());
  }

  // The view of the job's camera: its eye, target, up and vertical field of view.
  jobCamera() {
    const job = this.view.camera;
    if (job) {
      this.setCamera(new THREE.Vector3(...job.eye), new THREE.Vector3(...job.look_at));
      this.camera.fov = job.fov_y_deg;
    } else {
      const eye = this.centre.clone().add(new THREE.Vector3(0.9, 0.6, 1.2).multiplyScalar(this.size));
      this.setCamera(eye, this.centre.clone());
    }
  }

  setCamera(eye, target) {
    this.camera.position.copy(eye);
    this.controls.target.copy(target);
    this.camera.lookAt(target);
    this.controls.update();
  }

  cornerWeightsOf() {
    const m = this.mesh;
    const weights = new Float64Array(m.corners);
    for (let p = 0; p < m.patches; p++) {
      for (let v = m.firstVertex[p]; v < m.firstVertex[p + 1]; v++) {
        weights[m.corner[v * 2]] += m.area[p];
        if (m.corner[v * 2 + 1] !== m.corner[v * 2]) weights[m.corner[v * 2 + 1]] += m.area[p];
      }
    }
    return weights;
  }

  // --- frames ----------------------------------------------------------------------------------

  load(k) {
    if (this.cache.has(k)) return Promise.resolve(this.cache.get(k));
    if (!this.loading.has(k)) {
      const promise = fetchOk(`api/frame/${k}`).then((r) => r.arrayBuffer()).then((buffer) => {
        if (buffer.byteLength !== this.frameBytes) throw new Error(`frame ${k}: ${buffer.byteLength} bytes`);
        const values = new Float32Array(buffer);
        this.cache.set(k, values);
        while (this.cache.size > this.cacheFrames) this.cache.delete(this.cache.keys().next().value);
        return values;
      }).finally(() => this.loading.delete(k));
      this.loading.set(k, promise);
    }
    return this.loading.get(k);
  }

  // Shows frame k (1-based) once its values are here.
  async show(k) {
    const values = await this.load(k);
    this.cache.delete(k);
    this.cache.set(k, values); // most recently used
    this.frame = k;
    this.values = values;
    this.upload();
    this.placeLight(k);
    probe.shownFrame = k;
    probe.framesShown++;
    this.requestRender();
  }

  upload() {
    if (!this.values) return;
    const smooth = ui.shading.value === 'smooth';
    this.uniforms.uSmooth.value = smooth;
    this.uniforms.uValues.value = smooth ? this.cornerTexture : this.rowTexture;
    if (smooth) this.uploadCorners(); else this.uploadRows();
  }

  uploadRows() {
    const data = this.rowTexture.image.data;
    const values = this.values;
    for (let r = 0, n = this.view.rows; r < n; r++) {
      data[r * 4] = values[r * 3];
      data[r * 4 + 1] = values[r * 3 + 1];
      data[r * 4 + 2] = values[r * 3 + 2];
    }
    this.rowTexture.needsUpdate = true;
  }

  // image::corner_values: per corner, sum of B_i A_i over its patches (f64, patch order) / sum A_i.
  uploadCorners() {
    const m = this.mesh;
    const sums = this.cornerSums || (this.cornerSums = new Float64Array(m.corners * 3));
    sums.fill(0);
    const values = this.values;
    const add = (corner, row, area) => {
      sums[corner * 3] += values[row * 3] * area;
      sums[corner * 3 + 1] += values[row * 3 + 1] * area;
      sums[corner * 3 + 2] += values[row * 3 + 2] * area;
    };
    for (let p = 0; p < m.patches; p++) {
      const area = m.area[p];
      for (let v = m.firstVertex[p]; v < m.firstVertex[p + 1]; v++) {
        add(m.corner[v * 2], m.rows[p * 2], area);
        if (m.corner[v * 2 + 1] !== m.corner[v * 2]) add(m.corner[v * 2 + 1], m.rows[p * 2 + 1], area);
      }
    }
    const data = this.cornerTexture.image.data;
    for (let c = 0; c < m.corners; c++) {
      const w = this.cornerWeights[c];
      data[c * 4] = sums[c * 3] / w;
      data[c * 4 + 1] = sums[c * 3 + 1] / w;
      data[c * 4 + 2] = sums[c * 3 + 2] / w;
    }
    this.cornerTexture.needsUpdate = true;
  }

  placeLight(k) {
    const l = this.mesh.light.subarray((k - 1) * 12, k * 12);
    const c = new THREE.Vector3(l[0], l[1], l[2]);
    const u = new THREE.Vector3(l[3], l[4], l[5]).multiplyScalar(0.5);
    const v = new THREE.Vector3(l[6], l[7], l[8]).multiplyScalar(0.5);
    const corners = [c.clone().sub(u).sub(v), c.clone().add(u).sub(v), c.clone().add(u).add(v), c.clone().sub(u).add(v)];
    const position = this.light.geometry.attributes.position;
    corners.forEach((p, i) => position.setXYZ(i, p.x, p.y, p.z));
    position.needsUpdate = true;
    this.lightUniforms.uExitance.value.set(l[9], l[10], l[11]);
  }

  // Exposure: the PNG frames' (run.json), else 1 / the 99th percentile of the first frame's
  // patch values (image::exposure's rule, over patches instead of pixels); times 2^EV.
  baseExposure() {
    if (this.info.png_exposure) return this.info.png_exposure;
    if (this.autoExposure) return this.autoExposure;
    if (!this.values) return 1;
    const peaks = [];
    for (let r = 0; r < this.view.rows; r++) {
      const peak = Math.max(this.values[r * 3], this.values[r * 3 + 1], this.values[r * 3 + 2]);
      if (peak > 0) peaks.push(peak);
    }
    peaks.sort((a, b) => a - b);
    const p99 = peaks.length ? peaks[Math.floor((peaks.length - 1) * 0.99)] : 0;
    this.autoExposure = p99 > 0 ? 1 / p99 : 1;
    return this.autoExposure;
  }

  // --- drawing ---------------------------------------------------------------------------------

  requestRender() {
    if (this.renderPending) return;
    this.renderPending = true;
    requestAnimationFrame(() => {
      this.renderPending = false;
      this.render();
    });
  }

  fitCanvas() {
    const job = this.view.camera;
    const fixed = new URLSearchParams(location.search).get('size') === 'job' && job;
    const stage = ui.canvas.parentElement;
    const [w, h] = fixed ? [job.width, job.height] : [stage.clientWidth, stage.clientHeight];
    this.renderer.setPixelRatio(fixed ? 1 : window.devicePixelRatio);
    if (ui.canvas.clientWidth !== w || ui.canvas.clientHeight !== h || !this.sized) {
      this.renderer.setSize(w, h, true);
      this.sized = true;
    }
    this.camera.aspect = w / Math.max(1, h);
  }

  render() {
    this.fitCanvas();
    const distance = this.camera.position.distanceTo(this.centre);
    this.camera.far = distance + this.size * 1.5;
    this.camera.near = this.camera.far * 1e-4;
    this.camera.updateProjectionMatrix();
    this.uniforms.uExposure.value = this.baseExposure() * Math.pow(2, Number(ui.ev.value));
    this.outline.visible = ui.outline.checked && this.values !== null;
    this.light.visible = this.values !== null;
    this.uniforms.uPreview.value = this.values === null;
    this.renderer.render(this.scene, this.camera);
    probe.renders = (probe.renders || 0) + 1;
  }

  // The row under canvas point (x, y) in CSS pixels, or -1.
  pick(x, y) {
    const size = this.renderer.getSize(new THREE.Vector2());
    const ratio = this.renderer.getPixelRatio();
    this.camera.setViewOffset(size.x * ratio, size.y * ratio, Math.floor(x * ratio), Math.floor(y * ratio), 1, 1);
    this.renderer.setRenderTarget(this.pickTarget);
    this.renderer.setClearColor(0x000000, 0);
    this.renderer.clear();
    this.renderer.render(this.pickScene, this.camera);
    this.renderer.setRenderTarget(null);
    this.renderer.setClearColor(0x000000, 1);
    this.camera.clearViewOffset();
    const pixel = new Uint8Array(4);
    this.renderer.readRenderTargetPixels(this.pickTarget, 0, 0, 1, 1, pixel);
    return (pixel[0] | (pixel[1] << 8) | (pixel[2] << 16) | (pixel[3] << 24)) - 1;
  }
}

// --- the page ------------------------------------------------------------------------------------

function readUrl(viewer) {
  const params = new URLSearchParams(location.search);
  const frame = Math.round(Number(params.get('frame') || 1));
  if (params.has('ev')) ui.ev.value = params.get('ev');
  if (params.get('shading') === 'flat' || params.get('shading') === 'smooth') ui.shading.value = params.get('shading');
  else if (viewer.view.camera) ui.shading.value = viewer.view.camera.shading;
  const cam = (params.get('cam') || '').split(',').map(Number);
  viewer.jobCamera();
  if (cam.length === 6 && cam.every(Number.isFinite)) {
    viewer.setCamera(new THREE.Vector3(cam[0], cam[1], cam[2]), new THREE.Vector3(cam[3], cam[4], cam[5]));
  }
  return Math.min(Math.max(1, Number.isFinite(frame) ? frame : 1), viewer.view.frames);
}

function viewUrl(viewer) {
  const params = new URLSearchParams(location.search);
  params.set('frame', viewer.frame);
  params.set('ev', Number(ui.ev.value).toFixed(1));
  params.set('shading', ui.shading.value);
  const p = viewer.camera.position, t = viewer.controls.target;
  const cam = [p.x, p.y, p.z, t.x, t.y, t.z].map((x) => Number(x.toPrecision(6)));
  params.set('cam', cam.join(','));
  return `?${params}`;
}

function syncUi(viewer) {
  const { frames } = viewer.view;
  ui.frame.max = Math.max(1, viewer.finalFrames);
  ui.frame.value = viewer.frame;
  const streaming = viewer.finalFrames < frames ? ` (${viewer.finalFrames} final)` : '';
  ui.frameLabel.textContent = `frame ${viewer.frame} / ${frames}${streaming}`;
  const ev = Number(ui.ev.value);
  ui.evLabel.textContent = `${ev >= 0 ? '+' : ''}${ev.toFixed(1)} EV`;
  ui.play.textContent = viewer.playing ? 'pause' : 'play';
  const url = viewUrl(viewer);
  ui.link.href = url;
  const now = performance.now();
  if (!viewer.playing || now - (viewer.urlWritten || 0) > 1000) {
    history.replaceState(null, '', url); // the URL carries the view
    viewer.urlWritten = now;
  }
}

async function goTo(viewer, k) {
  k = Math.min(Math.max(1, k), Math.max(1, viewer.finalFrames));
  try {
    await viewer.show(k);
  } catch (e) {
    fail(String(e.message || e));
  }
  syncUi(viewer);
}

// Playback: the next frame when its time has come and its values are here (no frame skipped).
function play(viewer) {
  viewer.playing = !viewer.playing;
  syncUi(viewer);
  let last = performance.now();
  const step = async (now) => {
    if (!viewer.playing) return;
    const fps = Number(ui.fps.value);
    if (fps === 0 || now - last >= 1000 / fps) {
      last = now;
      const next = viewer.frame >= viewer.finalFrames ? 1 : viewer.frame + 1;
      for (let i = 1; i <= PREFETCH; i++) {
        const ahead = ((next - 1 + i) % viewer.finalFrames) + 1;
        viewer.load(ahead).catch(() => {});
      }
      await goTo(viewer, next);
    }
    requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
}

function readout(viewer, event) {
  const rect = ui.canvas.getBoundingClientRect();
  const row = viewer.pick(event.clientX - rect.left, event.clientY - rect.top);
  probe.picked = row;
  if (row < 0 || !viewer.values) {
    ui.readout.textContent = row < 0 ? '' : `patch ${row}: frame not loaded`;
    return;
  }
  const v = viewer.values.subarray(row * 3, row * 3 + 3);
  const patch = viewer.view.sides === 'both' ? `patch ${row}` : `row ${row}`;
  ui.readout.textContent = `${patch} · frame ${viewer.frame}: B = (${[...v].map((x) => x.toPrecision(4)).join(', ')}) W/m²`;
  probe.pickedValue = [...v];
}

function wire(viewer) {
  ui.frame.addEventListener('input', () => goTo(viewer, Number(ui.frame.value)));
  ui.play.addEventListener('click', () => play(viewer));
  ui.ev.addEventListener('input', () => { syncUi(viewer); viewer.requestRender(); });
  ui.shading.addEventListener('change', () => { viewer.upload(); syncUi(viewer); viewer.requestRender(); });
  ui.outline.addEventListener('change', () => viewer.requestRender());
  ui.jobCamera.addEventListener('click', () => { viewer.jobCamera(); syncUi(viewer); });
  viewer.controls.addEventListener('end', () => syncUi(viewer));
  let pending = null;
  ui.canvas.addEventListener('pointermove', (event) => {
    if (pending === null) {
      pending = requestAnimationFrame(() => { pending = null; readout(viewer, event); });
    }
  });
  window.addEventListener('resize', () => viewer.requestRender());
  window.addEventListener('keydown', (event) => {
    if (event.target instanceof HTMLInputElement || event.target instanceof HTMLSelectElement) return;
    if (event.key === ' ') { event.preventDefault(); play(viewer); }
    if (event.key === 'ArrowRight') goTo(viewer, viewer.frame + 1);
    if (event.key === 'ArrowLeft') goTo(viewer, viewer.frame - 1);
  });
}

// While a job still writes frames, ask how many are final.
function pollStatus(viewer) {
  if (viewer.finalFrames >= viewer.view.frames) return;
  setTimeout(async () => {
    try {
      const status = await (await fetchOk('api/status')).json();
      const first = viewer.finalFrames === 0 && status.final_frames > 0;
      viewer.finalFrames = probe.finalFrames = status.final_frames;
      if (first) await goTo(viewer, viewer.wanted);
      ui.message.textContent = status.final_frames ? '' : 'no frame is final yet: waiting for the job';
      syncUi(viewer);
    } catch (e) {
      fail(String(e.message || e));
    }
    pollStatus(viewer);
  }, STATUS_POLL_MS);
}

// Milliseconds since navigation at each step of the first picture (docs/viewer.md).
function mark(name) {
  probe.marks = probe.marks || {};
  probe.marks[name] = Math.round(performance.now());
}

async function main() {
  mark('script');
  const [info, meshBuffer] = await Promise.all([
    fetchOk('api/scene').then((r) => r.json()),
    fetchOk('api/mesh').then((r) => r.arrayBuffer()),
  ]);
  mark('fetched');
  const viewer = new Viewer(info, decodeMesh(meshBuffer, info.view));
  mark('built');
  window.relightViewer = viewer;
  document.title = `relight viewer: ${info.title}`;
  ui.title.textContent = `${info.title} · ${info.view.patches} patches · ${info.view.frames} frames` +
    (info.png_exposure ? ' · exposure of the PNG frames' : ' · exposure from the first frame shown (no PNG exposure in run.json)');
  probe.finalFrames = viewer.finalFrames;
  viewer.wanted = readUrl(viewer);
  wire(viewer);
  if (viewer.finalFrames > 0) {
    await goTo(viewer, viewer.wanted);
    mark('frame');
  } else {
    ui.message.textContent = 'no frame is final yet: waiting for the job';
    viewer.requestRender();
    syncUi(viewer);
  }
  await new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(resolve)));
  probe.firstPictureMs = performance.now();
  probe.ready = true;
  pollStatus(viewer);
}

main().catch((e) => fail(`cannot show this run: ${e.message || e}`));
