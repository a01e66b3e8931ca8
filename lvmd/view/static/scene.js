// The 3D scene: line segments and markers in the site frame (m, z up, DESIGN.md §4), drawn with
// WebGL when the browser has it, else projected with the same matrix onto a 2D canvas.
// Written here (no third-party code): a few hundred segments need no engine.

const STATE_COLOURS = {
  connected: [0.24, 0.81, 0.43], stale: [0.94, 0.71, 0.16], lost: [0.94, 0.31, 0.31], unknown: [0.52, 0.58, 0.64],
};
const VERDICT_COLOURS = {
  accepted: [0.24, 0.81, 0.43], rejected: [0.94, 0.31, 0.31], degraded: [0.94, 0.71, 0.16],
};
export const colourOf = (state) => STATE_COLOURS[state] || STATE_COLOURS.unknown;

// -- small matrix helpers (column-major, as WebGL wants) -------------------------------------------
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
}
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const norm = (a) => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return scale(a, 1 / n); };
function lookAt(eye, center, up) {
  const z = norm(sub(eye, center)), x = norm(cross(up, z)), y = cross(z, x);
  return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0, -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
}
function mul(a, b) {
  const o = new Array(16).fill(0);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) o[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
  return o;
}

// -- the orbit camera ----------------------------------------------------------------------------------
export class OrbitCamera {
  constructor() { this.center = [0, 0, 0]; this.dist = 10; this.az = -0.9; this.el = 0.55; this.fovy = 0.8; }
  fit(bounds) {
    const [lo, hi] = bounds;
    this.center = scale(add(lo, hi), 0.5);
    this.dist = 1.6 * Math.max(2, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]));
  }
  preset(name) {
    const p = { iso: [-0.9, 0.55], top: [-Math.PI / 2, Math.PI / 2 - 1e-3], front: [-Math.PI / 2, 0], side: [0, 0] }[name];
    if (p) [this.az, this.el] = p;
  }
  eye() {
    const c = Math.cos(this.el);
    return add(this.center, scale([c * Math.cos(this.az), c * Math.sin(this.az), Math.sin(this.el)], this.dist));
  }
  matrix(aspect) {
    const view = lookAt(this.eye(), this.center, [0, 0, 1]);
    return mul(perspective(this.fovy, aspect, this.dist / 200, this.dist * 20), view);
  }
  orbit(dx, dy) { this.az -= dx * 0.008; this.el = Math.max(-1.55, Math.min(1.5699, this.el + dy * 0.008)); }
  zoom(f) { this.dist = Math.max(0.05, Math.min(500, this.dist * f)); }
  pan(dx, dy) {
    const e = sub(this.eye(), this.center), right = norm(cross([0, 0, 1], e)), up = norm(cross(e, right));
    const s = this.dist * 0.0015;
    this.center = add(this.center, add(scale(right, -dx * s), scale(up, dy * s)));
  }
}

// -- geometry -----------------------------------------------------------------------------------------
export class Geometry {
  constructor() { this.seg = []; this.col = []; this.pts = []; this.pcol = []; this.labels = []; }
  line(a, b, c) { this.seg.push(a[0], a[1], a[2], b[0], b[1], b[2]); this.col.push(...c, ...c); }
  poly(ps, c, closed) {
    for (let i = 0; i + 1 < ps.length; i++) this.line(ps[i], ps[i + 1], c);
    if (closed && ps.length > 2) this.line(ps[ps.length - 1], ps[0], c);
  }
  point(p, c) { this.pts.push(p[0], p[1], p[2]); this.pcol.push(...c); }
  label(p, text, css) { this.labels.push({ p, text, css }); }
}

// A sensor: a marker, its boresight, and its field of view drawn `len` metres out.
export function addSensor(g, s, state, len) {
  const c = colourOf(state), [ax, ay, az] = s.axes, o = s.position, f = s.fov || { type: "none" };
  const L = f.range_m ? Math.min(len, f.range_m) : len;
  g.point(o, c);
  g.line(o, add(o, scale(az, L)), c);
  const at = (u, v) => add(o, add(scale(az, L), add(scale(ax, u * L), scale(ay, v * L))));
  if (f.type === "frustum") {
    const [l, r, b, t] = f.tan, corners = [at(l, b), at(r, b), at(r, t), at(l, t)];
    corners.forEach((p) => g.line(o, p, c));
    g.poly(corners, c, true);
  } else if (f.type === "cone") { // its rim at slant range L: a wide cone stays L across
    const h = (Math.min(f.half_deg, 89) * Math.PI) / 180, ring = [];
    const rim = (u, v) => add(o, add(scale(az, L * Math.cos(h)), add(scale(ax, u * L * Math.sin(h)), scale(ay, v * L * Math.sin(h)))));
    for (let i = 0; i < 16; i++) {
      const a = (i / 16) * 2 * Math.PI;
      ring.push(rim(Math.cos(a), Math.sin(a)));
      if (i % 4 === 0) g.line(o, ring[ring.length - 1], c);
    }
    g.poly(ring, c, true);
  } else { // sees all round: a ring about its own z axis
    const ring = [];
    for (let i = 0; i < 16; i++) {
      const a = (i / 16) * 2 * Math.PI;
      ring.push(add(o, add(scale(ax, 0.12 * Math.cos(a)), scale(ay, 0.12 * Math.sin(a)))));
    }
    g.poly(ring, c, true);
  }
  g.label(o, s.id, state);
}

// A covariance ellipsoid: its three principal ellipses, semi-axes k·√λ·v (scene.py ellipsoid_axes).
export function addEllipsoid(g, x, axes, k, c) {
  const pairs = [[0, 1], [1, 2], [0, 2]];
  for (const [i, j] of pairs) {
    const ring = [];
    for (let n = 0; n < 36; n++) {
      const a = (n / 36) * 2 * Math.PI;
      ring.push(add(x, add(scale(axes[i], k * Math.cos(a)), scale(axes[j], k * Math.sin(a)))));
    }
    g.poly(ring, c, true);
  }
}

export const verdictColour = (v) => VERDICT_COLOURS[v] || STATE_COLOURS.unknown;

export function addGrid(g, bounds) {
  const [lo, hi] = bounds, c = [0.2, 0.24, 0.3];
  const x0 = Math.floor(lo[0]) - 1, x1 = Math.ceil(hi[0]) + 1, y0 = Math.floor(lo[1]) - 1, y1 = Math.ceil(hi[1]) + 1;
  for (let x = x0; x <= x1; x++) g.line([x, y0, 0], [x, y1, 0], c);
  for (let y = y0; y <= y1; y++) g.line([x0, y, 0], [x1, y, 0], c);
  g.line([0, 0, 0], [1, 0, 0], [0.9, 0.3, 0.3]);
  g.line([0, 0, 0], [0, 1, 0], [0.3, 0.9, 0.3]);
  g.line([0, 0, 0], [0, 0, 1], [0.35, 0.6, 1.0]);
}

// -- renderers ------------------------------------------------------------------------------------------
const VS = "attribute vec3 p; attribute vec3 c; uniform mat4 m; varying vec3 v;" +
  "void main(){ gl_Position = m * vec4(p, 1.0); gl_PointSize = 7.0; v = c; }";
const FS = "precision mediump float; varying vec3 v; void main(){ gl_FragColor = vec4(v, 1.0); }";

export class Renderer {
  constructor(glCanvas, overlay) {
    this.canvas = glCanvas; this.overlay = overlay; this.ctx = overlay.getContext("2d");
    this.gl = null;
    try { this.gl = glCanvas.getContext("webgl", { antialias: true }) || glCanvas.getContext("experimental-webgl"); }
    catch (e) { this.gl = null; }
    if (this.gl) this.initGL();
    this.webgl = !!this.gl;
  }
  initGL() {
    const gl = this.gl, sh = (type, src) => {
      const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    };
    try {
      const prog = gl.createProgram();
      gl.attachShader(prog, sh(gl.VERTEX_SHADER, VS)); gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, FS));
      gl.linkProgram(prog);
      if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
      this.prog = prog; this.aP = gl.getAttribLocation(prog, "p"); this.aC = gl.getAttribLocation(prog, "c");
      this.uM = gl.getUniformLocation(prog, "m"); this.bufP = gl.createBuffer(); this.bufC = gl.createBuffer();
    } catch (e) { this.gl = null; }
  }
  resize() {
    const dpr = window.devicePixelRatio || 1, w = this.overlay.clientWidth, h = this.overlay.clientHeight;
    for (const cv of [this.canvas, this.overlay]) { cv.width = Math.max(1, w * dpr); cv.height = Math.max(1, h * dpr); }
    this.dpr = dpr; this.w = w; this.h = h;
  }
  draw(g, camera) {
    this.resize();
    const M = camera.matrix(this.w / Math.max(1, this.h)), ctx = this.ctx;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, this.w, this.h);
    if (this.gl) this.drawGL(g, M); else this.draw2D(g, M);
    ctx.font = "11px system-ui, sans-serif";
    for (const l of g.labels) {
      const s = this.project(M, l.p);
      if (!s) continue;
      ctx.fillStyle = l.css === "target" ? "#ffffff" : "#9aa7b5";
      ctx.fillText(l.text, s[0] + 6, s[1] - 6);
    }
  }
  project(M, p) {
    const x = M[0] * p[0] + M[4] * p[1] + M[8] * p[2] + M[12], y = M[1] * p[0] + M[5] * p[1] + M[9] * p[2] + M[13];
    const w = M[3] * p[0] + M[7] * p[1] + M[11] * p[2] + M[15];
    if (w <= 1e-6) return null;
    return [(x / w * 0.5 + 0.5) * this.w, (0.5 - y / w * 0.5) * this.h];
  }
  drawGL(g, M) {
    const gl = this.gl;
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0.063, 0.078, 0.102, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.useProgram(this.prog); gl.uniformMatrix4fv(this.uM, false, new Float32Array(M));
    const send = (pos, col) => {
      gl.bindBuffer(gl.ARRAY_BUFFER, this.bufP); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(pos), gl.DYNAMIC_DRAW);
      gl.enableVertexAttribArray(this.aP); gl.vertexAttribPointer(this.aP, 3, gl.FLOAT, false, 0, 0);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.bufC); gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(col), gl.DYNAMIC_DRAW);
      gl.enableVertexAttribArray(this.aC); gl.vertexAttribPointer(this.aC, 3, gl.FLOAT, false, 0, 0);
    };
    if (g.seg.length) { send(g.seg, g.col); gl.drawArrays(gl.LINES, 0, g.seg.length / 3); }
    if (g.pts.length) { send(g.pts, g.pcol); gl.drawArrays(gl.POINTS, 0, g.pts.length / 3); }
  }
  draw2D(g, M) {
    const ctx = this.ctx, css = (c) => `rgb(${c.map((v) => Math.round(v * 255)).join(",")})`;
    ctx.fillStyle = "#10141a"; ctx.fillRect(0, 0, this.w, this.h);
    ctx.lineWidth = 1;
    for (let i = 0; i < g.seg.length; i += 6) {
      const a = this.project(M, g.seg.slice(i, i + 3)), b = this.project(M, g.seg.slice(i + 3, i + 6));
      if (!a || !b) continue;
      ctx.strokeStyle = css(g.col.slice(i, i + 3));
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
    for (let i = 0; i < g.pts.length; i += 3) {
      const a = this.project(M, g.pts.slice(i, i + 3));
      if (!a) continue;
      ctx.fillStyle = css(g.pcol.slice(i, i + 3)); ctx.fillRect(a[0] - 3, a[1] - 3, 7, 7);
    }
  }
}

// Mouse and touch: drag orbits, shift-drag (or two fingers) pans, wheel (or pinch) zooms.
export function attachControls(el, camera, redraw) {
  let last = null, pinch = null;
  el.addEventListener("pointerdown", (e) => { last = [e.clientX, e.clientY]; el.setPointerCapture(e.pointerId); });
  el.addEventListener("pointerup", () => { last = null; });
  el.addEventListener("pointermove", (e) => {
    if (!last || pinch) return;
    const dx = e.clientX - last[0], dy = e.clientY - last[1];
    last = [e.clientX, e.clientY];
    if (e.shiftKey || e.buttons === 4) camera.pan(dx, dy); else camera.orbit(dx, dy);
    redraw();
  });
  el.addEventListener("wheel", (e) => { e.preventDefault(); camera.zoom(Math.exp(e.deltaY * 0.001)); redraw(); }, { passive: false });
  el.addEventListener("touchstart", (e) => {
    if (e.touches.length === 2) pinch = Math.hypot(e.touches[0].clientX - e.touches[1].clientX, e.touches[0].clientY - e.touches[1].clientY);
  });
  el.addEventListener("touchmove", (e) => {
    if (e.touches.length !== 2 || !pinch) return;
    const d = Math.hypot(e.touches[0].clientX - e.touches[1].clientX, e.touches[0].clientY - e.touches[1].clientY);
    camera.zoom(pinch / d); pinch = d; redraw();
  });
  el.addEventListener("touchend", () => { pinch = null; });
}
