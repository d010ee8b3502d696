// btfdist viewer: decodes a compressed BTF in a WebGL2 fragment shader with the library's scene
// (btfdist/viz/render.py), interpolation weights (btfdist/model/mesh.py, btfdist/model/sampling.py) and tone
// mapping (btfdist/viz/show.py). Everything it loads comes from the server that served this page.
"use strict";

const VERTEX = `#version 300 es
in vec2 a_pos;
void main() { gl_Position = vec4(a_pos, 0.0, 1.0); }`;

function fragmentSource(maxGroups, maxCandidates) {
  return `#version 300 es
precision highp float; precision highp int; precision highp sampler2D; precision highp isampler2D;
#define MAXG ${maxGroups}
#define MAXC ${maxCandidates}
uniform sampler2D u_basis, u_coef, u_vtri, u_ltri;
uniform isampler2D u_labels, u_vsamp, u_lsamp, u_vcells, u_lcells;
uniform int u_W, u_size, u_shape, u_G, u_C, u_rows, u_nlight, u_rank, u_K, u_grid, u_ny, u_nx;
uniform int u_vC, u_lC;
uniform bool u_local, u_cos;
uniform float u_h, u_exposure, u_vlo, u_vstep, u_llo, u_lstep;
uniform vec2 u_repeat;
uniform vec3 u_toward, u_right, u_down, u_light;
out vec4 outColor;

vec4 fetchF(sampler2D s, int i) { return texelFetch(s, ivec2(i % u_W, i / u_W), 0); }
ivec4 fetchI(isampler2D s, int i) { return texelFetch(s, ivec2(i % u_W, i / u_W), 0); }

// btfdist.model.mesh: the first candidate of the cell that contains q, else the one with the largest
// smallest weight; weights clamped to [0, 1], snapped, normalized.
void locate(vec3 d, sampler2D tri, isampler2D samp, isampler2D cells, float lo, float step, int C,
            out ivec3 samples, out vec3 weights) {
  vec2 q = d.xy / (1.0 + d.z);
  ivec2 cell = clamp(ivec2(floor((q - lo) / step)), ivec2(0), ivec2(u_grid - 1));
  int base = (cell.y * u_grid + cell.x) * C;
  float best = -3.0e38; vec3 bw = vec3(1.0, 0.0, 0.0); int bt = 0;
  for (int c = 0; c < MAXC; ++c) {
    if (c >= C) break;
    int t = fetchI(cells, base + c).x;
    vec4 a = fetchF(tri, 2 * t), b = fetchF(tri, 2 * t + 1);
    vec2 dd = q - a.xy;
    float wb = a.z * dd.x + a.w * dd.y, wc = b.x * dd.x + b.y * dd.y;
    vec3 w = vec3(1.0 - wb - wc, wb, wc);
    float m = min(min(w.x, w.y), w.z);
    if (c == 0 || m > best) { best = m; bw = w; bt = t; }
    if (m >= -1e-12) break;
  }
  vec3 w = clamp(bw, 0.0, 1.0);
  w = mix(w, vec3(0.0), lessThan(w, vec3(1e-9)));
  w = mix(w, vec3(1.0), greaterThan(w, vec3(1.0 - 1e-9)));
  weights = w / (w.x + w.y + w.z);
  samples = fetchI(samp, bt).xyz;
}

// btfdist.model.sampling.texel_weights, "wrap"
void axis(float coord, int n, out int i0, out int i1, out float f) {
  float pos = coord * float(n) - 0.5;
  float fl = floor(pos);
  f = pos - fl;
  if (f > 1.0 - 1e-9) { fl += 1.0; f = 0.0; } else if (f < 1e-9) { f = 0.0; }
  int i = int(fl);
  i0 = ((i % n) + n) % n;
  i1 = (i0 + 1) % n;
}

float laneMask(int j) { return (j < u_rank || j == u_K - 1) ? 1.0 : 0.0; }

vec4 coefAt(int texel, int g) {
  int j = 4 * g;
  return fetchF(u_coef, texel * u_G + g) * vec4(laneMask(j), laneMask(j + 1), laneMask(j + 2), laneMask(j + 3));
}

vec3 contract(int bid, vec4 cf[MAXG], ivec3 vs, vec3 vw, ivec3 ls, vec3 lw) {
  vec3 value = vec3(0.0);
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) {
      float w = vw[a] * lw[b];
      if (w == 0.0) continue;
      int row = vs[a] * u_nlight + ls[b];
      for (int c = 0; c < 3; ++c) {
        if (c >= u_C) break;
        int base = ((bid * u_rows + row) * u_C + c) * u_G;
        float s = 0.0;
        for (int g = 0; g < MAXG; ++g) {
          if (g >= u_G) break;
          s += dot(fetchF(u_basis, base + g), cf[g]);
        }
        value[c] += w * s;
      }
    }
  }
  return value;
}

float srgb(float x) {
  x = clamp(x, 0.0, 1.0);
  return x <= 0.0031308 ? 12.92 * x : 1.055 * pow(x, 1.0 / 2.4) - 0.055;
}

void main() {
  int j = int(gl_FragCoord.x), i = u_size - 1 - int(gl_FragCoord.y);
  float sx = ((float(j) + 0.5) / float(u_size) * 2.0 - 1.0) * u_h;
  float sy = ((float(i) + 0.5) / float(u_size) * 2.0 - 1.0) * u_h;
  vec3 o = sx * u_right + sy * u_down;          // on the image plane through the origin
  vec3 p, n, t; vec2 uv;
  outColor = vec4(0.0, 0.0, 0.0, 1.0);
  if (u_shape == 0) {                           // plane z = 0
    if (u_toward.z <= 1e-9) return;
    p = o - (o.z / u_toward.z) * u_toward;
    if (abs(p.x) > 1.0 || abs(p.y) > 1.0) return;
    n = vec3(0.0, 0.0, 1.0); t = vec3(1.0, 0.0, 0.0);
    uv = vec2((p.x + 1.0) / 2.0 * u_repeat.x, (p.y + 1.0) / 2.0 * u_repeat.y);
  } else {
    if (u_shape == 1) {                         // unit sphere
      float r2 = dot(o, o);
      if (r2 > 1.0) return;
      p = o + sqrt(1.0 - r2) * u_toward;
      n = normalize(p);
    } else {                                    // cylinder x^2 + z^2 = 1, |y| <= 1
      float a = u_toward.x * u_toward.x + u_toward.z * u_toward.z;
      if (a < 1e-12) return;
      float b = o.x * u_toward.x + o.z * u_toward.z;
      float c = o.x * o.x + o.z * o.z - 1.0;
      float disc = b * b - a * c;
      if (disc < 0.0) return;
      p = o + ((-b + sqrt(disc)) / a) * u_toward;
      if (abs(p.y) > 1.0) return;
      n = normalize(vec3(p.x, 0.0, p.z));
    }
    float lon = atan(p.x, p.z);
    t = vec3(cos(lon), 0.0, -sin(lon));
    float v = u_shape == 1 ? acos(clamp(-n.y, -1.0, 1.0)) / 3.141592653589793 : (p.y + 1.0) / 2.0;
    uv = vec2((lon / 6.283185307179586 + 0.5) * u_repeat.x, v * u_repeat.y);
  }
  vec3 bt = cross(n, t);
  vec3 l = vec3(dot(u_light, t), dot(u_light, bt), dot(u_light, n));
  if (l.z <= 0.0) return;
  vec3 vv = vec3(dot(u_toward, t), dot(u_toward, bt), max(dot(u_toward, n), 0.0));
  vv = normalize(vv);
  l = normalize(l);
  ivec3 vs, ls; vec3 vw, lw;
  locate(vv, u_vtri, u_vsamp, u_vcells, u_vlo, u_vstep, u_vC, vs, vw);
  locate(l, u_ltri, u_lsamp, u_lcells, u_llo, u_lstep, u_lC, ls, lw);
  int x0, x1, y0, y1; float fx, fy;
  axis(uv.x, u_nx, x0, x1, fx);
  axis(uv.y, u_ny, y0, y1, fy);
  int tex[4] = int[4](y0 * u_nx + x0, y0 * u_nx + x1, y1 * u_nx + x0, y1 * u_nx + x1);
  float tw[4] = float[4]((1.0 - fy) * (1.0 - fx), (1.0 - fy) * fx, fy * (1.0 - fx), fy * fx);
  vec3 value = vec3(0.0);
  vec4 cf[MAXG];
  if (!u_local) {
    for (int g = 0; g < MAXG; ++g) {
      if (g >= u_G) break;
      cf[g] = tw[0] * coefAt(tex[0], g) + tw[1] * coefAt(tex[1], g) + tw[2] * coefAt(tex[2], g)
            + tw[3] * coefAt(tex[3], g);
    }
    value = contract(0, cf, vs, vw, ls, lw);
  } else {
    for (int k = 0; k < 4; ++k) {
      if (tw[k] == 0.0) continue;
      for (int g = 0; g < MAXG; ++g) {
        if (g >= u_G) break;
        cf[g] = coefAt(tex[k], g);
      }
      value += tw[k] * contract(fetchI(u_labels, tex[k]).x, cf, vs, vw, ls, lw);
    }
  }
  if (!u_cos) value *= l.z;
  if (u_C < 3) value = vec3(value.x);
  vec3 e = value * u_exposure;
  outColor = vec4(srgb(e.x), srgb(e.y), srgb(e.z), 1.0);
}`;
}

function toVector(theta, phi) {
  const t = theta * Math.PI / 180, p = phi * Math.PI / 180;
  return [Math.sin(t) * Math.cos(p), Math.sin(t) * Math.sin(p), Math.cos(t)];
}
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const scale = (a, s) => a.map((x) => x * s);
const sub = (a, b) => a.map((x, i) => x - b[i]);
const norm = (a) => scale(a, 1 / Math.hypot(a[0], a[1], a[2]));
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];

// btfdist.viz.render.camera
function camera(view) {
  const toward = toVector(view[0], view[1]);
  let down = sub([0, 1, 0], scale(toward, toward[1]));
  if (Math.hypot(...down) < 1e-6) down = sub([0, 0, -1], scale(toward, toward[2]));
  down = norm(down);
  const right = norm(cross(scale(toward, -1), down));
  return { toward, right, down };
}

class Viewer {
  constructor(canvas, meta, blobs) {
    this.meta = meta;
    this.canvas = canvas;
    const gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: false, alpha: false });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    const maxTex = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    this.W = Math.min(4096, maxTex);
    this.textures = {};
    let unit = 0;
    const texture = (name, data, channels, integer) => {
      const texels = Math.ceil(data.length / channels);
      const height = Math.max(1, Math.ceil(texels / this.W));
      if (height > maxTex) throw new Error(`${name}: ${texels} texels do not fit a ${maxTex}^2 texture`);
      const Arr = integer ? Int32Array : Float32Array;
      const padded = new Arr(this.W * height * channels);
      padded.set(data);
      const tex = gl.createTexture();
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(gl.TEXTURE_2D, tex);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
      const [internal, format, type] = integer
        ? (channels === 4 ? [gl.RGBA32I, gl.RGBA_INTEGER, gl.INT] : [gl.R32I, gl.RED_INTEGER, gl.INT])
        : (channels === 4 ? [gl.RGBA32F, gl.RGBA, gl.FLOAT] : [gl.R32F, gl.RED, gl.FLOAT]);
      gl.texImage2D(gl.TEXTURE_2D, 0, internal, this.W, height, 0, format, type, padded);
      this.textures[name] = unit++;
    };
    texture("u_basis", blobs.basis, 4, false);
    texture("u_coef", blobs.coef, 4, false);
    texture("u_labels", blobs.labels, 1, true);
    for (const [prefix, mesh] of [["v", meta.view_mesh], ["l", meta.light_mesh]]) {
      const T = mesh.n_triangles;
      const tri = new Float32Array(T * 8), samp = new Int32Array(T * 4);
      for (let t = 0; t < T; ++t) {
        tri.set([mesh.origin[2 * t], mesh.origin[2 * t + 1], mesh.inverse[4 * t], mesh.inverse[4 * t + 1],
                 mesh.inverse[4 * t + 2], mesh.inverse[4 * t + 3], 0, 0], 8 * t);
        samp.set([mesh.samples[3 * t], mesh.samples[3 * t + 1], mesh.samples[3 * t + 2], 0], 4 * t);
      }
      texture(`u_${prefix}tri`, tri, 4, false);
      texture(`u_${prefix}samp`, samp, 4, true);
      texture(`u_${prefix}cells`, new Int32Array(mesh.cells), 1, true);
    }
    const maxC = Math.max(meta.view_mesh.n_candidates, meta.light_mesh.n_candidates);
    this.program = this.compile(VERTEX, fragmentSource(meta.groups, maxC));
    gl.useProgram(this.program);
    const buffer = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 3, -1, -1, 3]), gl.STATIC_DRAW);
    const loc = gl.getAttribLocation(this.program, "a_pos");
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
    for (const [name, u] of Object.entries(this.textures)) gl.uniform1i(this.uniform(name), u);
    const d = meta.defaults;
    this.state = { shape: d.shape, light: d.light.slice(), view: d.view.slice(), rank: d.rank, exposure: d.exposure,
                   size: d.size };
  }

  compile(vs, fs) {
    const gl = this.gl;
    const shader = (type, src) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
      return s;
    };
    const p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, vs));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("link: " + gl.getProgramInfoLog(p));
    return p;
  }

  uniform(name) { return this.gl.getUniformLocation(this.program, name); }

  draw() {
    const gl = this.gl, m = this.meta, s = this.state;
    if (this.canvas.width !== s.size) { this.canvas.width = s.size; this.canvas.height = s.size; }
    gl.viewport(0, 0, s.size, s.size);
    const cam = camera(s.view);
    const shape = m.shapes.indexOf(s.shape);
    const ints = { u_W: this.W, u_size: s.size, u_shape: shape, u_G: m.groups, u_C: Math.min(3, m.channels.length),
                   u_rows: m.rows, u_nlight: m.n_light, u_rank: s.rank, u_K: m.components, u_grid: m.view_mesh.grid,
                   u_ny: m.ny, u_nx: m.nx, u_vC: m.view_mesh.n_candidates, u_lC: m.light_mesh.n_candidates,
                   u_local: m.local ? 1 : 0, u_cos: m.cosine_in_data ? 1 : 0 };
    for (const [k, v] of Object.entries(ints)) gl.uniform1i(this.uniform(k), v);
    const floats = { u_h: m.extent[s.shape], u_exposure: s.exposure, u_vlo: m.view_mesh.lo,
                     u_vstep: m.view_mesh.step, u_llo: m.light_mesh.lo, u_lstep: m.light_mesh.step };
    for (const [k, v] of Object.entries(floats)) gl.uniform1f(this.uniform(k), v);
    gl.uniform2fv(this.uniform("u_repeat"), m.repeat[s.shape]);
    gl.uniform3fv(this.uniform("u_toward"), cam.toward);
    gl.uniform3fv(this.uniform("u_right"), cam.right);
    gl.uniform3fv(this.uniform("u_down"), cam.down);
    gl.uniform3fv(this.uniform("u_light"), toVector(s.light[0], s.light[1]));
    const t0 = performance.now();
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));   // waits for the frame
    this.lastMs = performance.now() - t0;
  }

  readPixels() {   // RGBA, row 0 at the top (as the library's images)
    const gl = this.gl, n = this.state.size;
    const buf = new Uint8Array(n * n * 4);
    gl.readPixels(0, 0, n, n, gl.RGBA, gl.UNSIGNED_BYTE, buf);
    const out = new Uint8Array(n * n * 4);
    for (let r = 0; r < n; ++r) out.set(buf.subarray((n - 1 - r) * n * 4, (n - r) * n * 4), r * n * 4);
    return out;
  }
}

async function fetchBlob(name, Arr) {
  const r = await fetch(`data/${name}`);
  if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
  return new Arr(await r.arrayBuffer());
}

function setupControls(viewer) {
  const $ = (id) => document.getElementById(id);
  const m = viewer.meta, s = viewer.state;
  for (const name of m.shapes) $("shape").add(new Option(name, name));
  $("rank").max = m.rank;
  let rawTimer = null;
  const raw = () => {
    if (!m.has_raw) return;
    clearTimeout(rawTimer);
    rawTimer = setTimeout(() => {
      const q = new URLSearchParams({ light: s.light.join(","), view: s.view.join(","), shape: s.shape,
                                      size: s.size, exposure: s.exposure });
      $("raw").width = s.size; $("raw").height = s.size;
      $("raw").src = `render/raw.png?${q}`;
    }, 250);
  };
  const sync = () => {
    $("shape").value = s.shape;
    $("lt").value = s.light[0]; $("lp").value = s.light[1]; $("vt").value = s.view[0]; $("vp").value = s.view[1];
    $("rank").value = s.rank; $("exposure").value = Math.log2(s.exposure);
    $("ltv").textContent = `${s.light[0].toFixed(1)}°`; $("lpv").textContent = `${s.light[1].toFixed(1)}°`;
    $("vtv").textContent = `${s.view[0].toFixed(1)}°`; $("vpv").textContent = `${s.view[1].toFixed(1)}°`;
    $("rankv").textContent = `${s.rank} of ${m.rank}`; $("expv").textContent = s.exposure.toPrecision(3);
    viewer.draw();
    $("status").textContent = `${m.kind} store, ${m.ny} x ${m.nx} texels, ${m.n_view} views x ${m.n_light} lights, ` +
      `k = ${m.rank}; frame ${viewer.lastMs.toFixed(1)} ms`;
  };
  const wrap = (p) => ((p + 180) % 360 + 360) % 360 - 180;
  $("shape").onchange = () => { s.shape = $("shape").value; sync(); raw(); };
  for (const [id, key, idx] of [["lt", "light", 0], ["lp", "light", 1], ["vt", "view", 0], ["vp", "view", 1]]) {
    $(id).oninput = () => { s[key][idx] = parseFloat($(id).value); sync(); raw(); };
  }
  $("rank").oninput = () => { s.rank = parseInt($("rank").value, 10); sync(); };
  $("exposure").oninput = () => { s.exposure = 2 ** parseFloat($("exposure").value); sync(); raw(); };
  let drag = null;
  viewer.canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, key: e.shiftKey ? "view" : "light" };
    viewer.canvas.setPointerCapture(e.pointerId);
  });
  viewer.canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const d = s[drag.key];
    d[1] = wrap(d[1] + (e.clientX - drag.x) * 0.5);
    d[0] = Math.min(89.5, Math.max(0, d[0] + (e.clientY - drag.y) * 0.3));
    drag.x = e.clientX; drag.y = e.clientY;
    sync();
  });
  viewer.canvas.addEventListener("pointerup", () => { drag = null; raw(); });
  sync();
  raw();
  return sync;
}

window.btfViewer = { ready: (async () => {
  const status = document.getElementById("status");
  try {
    const meta = await (await fetch("meta.json")).json();
    const [basis, coef, labels] = await Promise.all([
      fetchBlob("basis.f32", Float32Array), fetchBlob("coef.f32", Float32Array), fetchBlob("labels.i32", Int32Array)]);
    const viewer = new Viewer(document.getElementById("view"), meta, { basis, coef, labels });
    if (meta.has_raw) document.getElementById("rawfig").hidden = false;
    const sync = setupControls(viewer);
    window.btfViewer.viewer = viewer;
    // for tests and scripts: set any of shape, light, view, rank, exposure, size; returns after drawing
    window.btfViewer.set = (state) => {
      for (const key of ["shape", "rank", "exposure", "size"]) if (key in state) viewer.state[key] = state[key];
      for (const key of ["light", "view"]) if (key in state) viewer.state[key] = state[key].slice();
      sync();
      return viewer.lastMs;
    };
    window.btfViewer.pixels = () => Array.from(viewer.readPixels());
    return true;
  } catch (err) {
    status.textContent = `error: ${err.message}`;
    status.classList.add("error");
    throw err;
  }
})() };
