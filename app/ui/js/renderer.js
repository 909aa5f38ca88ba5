// A small WebGL2 point renderer with an orbit camera: one draw call for the frame's points
// (per-point colours), one for the neighbouring scans (one faint colour). Renders on demand.
// While the camera moves it draws a random subset sized so a draw takes about MOTION_MS
// (all points on a GPU; a fraction on software GL), at half resolution when full draws are
// slow (software GL: presenting a large canvas is a fixed cost per frame), and everything
// at full resolution once it stops.
// LiDAR frame: x forward, y left, z up (m).

const MOTION_MS = 25;      // draw-time budget while the camera moves
const SETTLE_MS = 180;     // full-quality redraw this long after the last movement

const VS = `#version 300 es
in vec3 pos;
in vec4 col;
uniform mat4 mvp;
uniform float size;
uniform vec4 flat_col;
uniform bool use_flat;
out vec4 v_col;
void main() {
  gl_Position = mvp * vec4(pos, 1.0);
  gl_PointSize = clamp(size * 25.0 / max(gl_Position.w, 0.1), 1.0, 6.0);
  v_col = use_flat ? flat_col : col;
}`;
const FS = `#version 300 es
precision mediump float;
in vec4 v_col;
out vec4 o;
void main() { o = v_col; }`;

// ------------------------------------------------------------------ column-major mat4
function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1,
    0, 0, 2 * far * near * nf, 0]);
}
function lookAt(eye, at, up) {
  let zx = eye[0] - at[0], zy = eye[1] - at[1], zz = eye[2] - at[2];
  let l = Math.hypot(zx, zy, zz); zx /= l; zy /= l; zz /= l;
  let xx = up[1] * zz - up[2] * zy, xy = up[2] * zx - up[0] * zz, xz = up[0] * zy - up[1] * zx;
  l = Math.hypot(xx, xy, xz) || 1; xx /= l; xy /= l; xz /= l;
  const yx = zy * xz - zz * xy, yy = zz * xx - zx * xz, yz = zx * xy - zy * xx;
  return new Float32Array([xx, yx, zx, 0, xy, yy, zy, 0, xz, yz, zz, 0,
    -(xx * eye[0] + xy * eye[1] + xz * eye[2]), -(yx * eye[0] + yy * eye[1] + yz * eye[2]),
    -(zx * eye[0] + zy * eye[1] + zz * eye[2]), 1]);
}
function mul(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c++)
    for (let r = 0; r < 4; r++)
      o[c * 4 + r] = a[r] * b[c * 4] + a[4 + r] * b[c * 4 + 1] + a[8 + r] * b[c * 4 + 2]
        + a[12 + r] * b[c * 4 + 3];
  return o;
}

export class Camera {
  constructor() { this.reset(); }
  reset() {
    this.target = [0, 0, 0];
    this.yaw = Math.PI;   // behind the sensor, looking along +x
    this.pitch = 0.6;
    this.dist = 45;
  }
  topDown() { this.pitch = Math.PI / 2 - 1e-3; this.yaw = Math.PI; }
  eye() {
    const cp = Math.cos(this.pitch);
    return [this.target[0] + this.dist * cp * Math.cos(this.yaw),
      this.target[1] + this.dist * cp * Math.sin(this.yaw),
      this.target[2] + this.dist * Math.sin(this.pitch)];
  }
  orbit(dx, dy) {
    this.yaw -= dx * 0.008;
    this.pitch = Math.max(-1.45, Math.min(Math.PI / 2 - 1e-3, this.pitch + dy * 0.008));
  }
  /** Camera right and up vectors (world). */
  axes() {
    const sy = Math.sin(this.yaw), cy = Math.cos(this.yaw);
    const sp = Math.sin(this.pitch), cp = Math.cos(this.pitch);
    return { right: [-sy, cy, 0], up: [-sp * cy, -sp * sy, cp] };
  }
  pan(dx, dy, height) {
    // screen pixels -> metres at the target's distance; the scene follows the mouse
    const s = (2 * this.dist * Math.tan(Math.PI / 6)) / height;
    const { right, up } = this.axes();
    for (let k = 0; k < 3; k++) this.target[k] += s * (-dx * right[k] + dy * up[k]);
  }
  zoom(factor) { this.dist = Math.max(1, Math.min(500, this.dist * factor)); }
  matrix(aspect) {
    return mul(perspective(Math.PI / 3, aspect, 0.1, 2000),
      lookAt(this.eye(), this.target, this.axes().up));
  }
}

export class PointRenderer {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: false });
    if (!gl) throw new Error("WebGL2 is not available in this browser");
    this.gl = gl;
    this.camera = new Camera();
    this.version = 0;         // bumps whenever the view matrix changes
    this.pointSize = 2.0;
    this.showNeighbours = true;
    this.onFrame = null;      // (ms) after each draw
    this._pending = false;
    this._prog = this._program();
    this._main = { pos: gl.createBuffer(), col: gl.createBuffer(), order: gl.createBuffer(), n: 0, vao: gl.createVertexArray() };
    this.moving = false;
    this.lastFullMs = 0;      // cost of the last full draw (forced to finish), for the LOD
    this._settle = null;
    this._near = { pos: gl.createBuffer(), n: 0, vao: gl.createVertexArray() };
    this._setupVao(this._main, true);
    this._setupVao(this._near, false);
  }
  _program() {
    const gl = this.gl;
    const sh = (type, src) => {
      const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    };
    const p = gl.createProgram();
    gl.attachShader(p, sh(gl.VERTEX_SHADER, VS)); gl.attachShader(p, sh(gl.FRAGMENT_SHADER, FS));
    gl.bindAttribLocation(p, 0, "pos"); gl.bindAttribLocation(p, 1, "col");
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    this._u = {};
    for (const u of ["mvp", "size", "flat_col", "use_flat"]) this._u[u] = gl.getUniformLocation(p, u);
    return p;
  }
  _setupVao(set, withColour) {
    const gl = this.gl;
    gl.bindVertexArray(set.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, set.pos);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
    if (withColour) {
      gl.bindBuffer(gl.ARRAY_BUFFER, set.col);
      gl.enableVertexAttribArray(1);
      gl.vertexAttribPointer(1, 4, gl.UNSIGNED_BYTE, true, 0, 0);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, set.order); // random order: any prefix is uniform
    }
    gl.bindVertexArray(null);
  }
  /** xyz: Float32Array (N*3), the frame's points. */
  setPoints(xyz) {
    const gl = this.gl, n = xyz.length / 3;
    this.xyz = xyz;
    gl.bindBuffer(gl.ARRAY_BUFFER, this._main.pos);
    gl.bufferData(gl.ARRAY_BUFFER, xyz, gl.STATIC_DRAW);
    const order = new Uint32Array(n);
    for (let i = 0; i < n; i++) order[i] = i;
    for (let i = n - 1; i > 0; i--) { const j = (Math.random() * (i + 1)) | 0; const t = order[i]; order[i] = order[j]; order[j] = t; }
    gl.bindVertexArray(this._main.vao);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, order, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    this._main.n = n;
    this.setNeighbours(new Float32Array(0));
    this.version++;
    this.requestRender();
  }
  /** Neighbouring scans, Float32Array (M*3) in random order (the server shuffles them). */
  setNeighbours(xyz) {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this._near.pos);
    gl.bufferData(gl.ARRAY_BUFFER, xyz, gl.STATIC_DRAW);
    this._near.n = xyz.length / 3;
    this.requestRender();
  }
  /** rgba: Uint8Array (N*4). */
  setColours(rgba) {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this._main.col);
    gl.bufferData(gl.ARRAY_BUFFER, rgba, gl.DYNAMIC_DRAW);
    this.requestRender();
  }
  resize(scale = 1) {
    const c = this.canvas, dpr = (window.devicePixelRatio || 1) * scale;
    const w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  }
  /** The camera moved; ``moving``: part of an interaction (draw a subset until it settles). */
  viewChanged(moving = false) {
    this.version++;
    if (moving) {
      this.moving = true;
      clearTimeout(this._settle);
      this._settle = setTimeout(() => { this.moving = false; this.requestRender(); }, SETTLE_MS);
    }
    this.requestRender();
  }
  /** Share of the points drawn now: 1 at rest; in motion what fits in MOTION_MS. */
  fraction() {
    if (!this.moving || this.lastFullMs <= MOTION_MS) return 1;
    return Math.max(0.05, MOTION_MS / this.lastFullMs);
  }
  requestRender() {
    if (this._pending) return;
    this._pending = true;
    requestAnimationFrame(() => { this._pending = false; this.draw(); });
  }
  mvp() {
    return this.camera.matrix(this.canvas.clientWidth / Math.max(1, this.canvas.clientHeight));
  }
  /** Draw now. Full draws at rest are forced to finish (a one-pixel read) so their cost is
   *  known; ``sync`` forces that for motion draws too. Returns the time in ms. */
  draw(sync = false) {
    const t0 = performance.now();
    const f = this.fraction();
    const scale = this.moving && this.lastFullMs > 2 * MOTION_MS ? 0.5 : 1;
    const gl = this.gl;
    this.resize(scale);
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0.07, 0.07, 0.08, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(this._prog);
    gl.uniformMatrix4fv(this._u.mvp, false, this.mvp());
    gl.uniform1f(this._u.size, this.pointSize * scale);
    gl.uniform1i(this._u.use_flat, 0);
    gl.bindVertexArray(this._main.vao);
    if (f < 1) gl.drawElements(gl.POINTS, Math.round(this._main.n * f), gl.UNSIGNED_INT, 0);
    else gl.drawArrays(gl.POINTS, 0, this._main.n);
    if (this.showNeighbours && this._near.n) {
      gl.enable(gl.BLEND);
      gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
      gl.depthMask(false);
      gl.uniform1i(this._u.use_flat, 1);
      gl.uniform4f(this._u.flat_col, 0.55, 0.6, 0.7, 0.22);
      gl.uniform1f(this._u.size, this.pointSize * 0.7 * scale);
      gl.bindVertexArray(this._near.vao);
      gl.drawArrays(gl.POINTS, 0, Math.round(this._near.n * f));
      gl.depthMask(true);
      gl.disable(gl.BLEND);
    }
    gl.bindVertexArray(null);
    const full = f === 1 && scale === 1;
    if (sync || full) gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
    const ms = performance.now() - t0;
    if (full) this.lastFullMs = ms;
    this.lastScale = scale;
    this.lastFraction = f;
    if (this.onFrame) this.onFrame(ms);
    return ms;
  }
  /** Screen positions (CSS px) and view depth of every point, cached per view version.
   *  Returns {sx, sy, depth} Float32Arrays; points behind the camera get depth = Infinity. */
  project() {
    const w = this.canvas.clientWidth, h = this.canvas.clientHeight;
    const c = this._proj;
    if (c && c.version === this.version && c.n === this._main.n && c.w === w && c.h === h) return c;
    const m = this.mvp(), p = this.xyz, n = this._main.n;
    const sx = new Float32Array(n), sy = new Float32Array(n), depth = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      const x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
      const cw = m[3] * x + m[7] * y + m[11] * z + m[15];
      if (cw <= 0.1) { sx[i] = -1e9; sy[i] = -1e9; depth[i] = Infinity; continue; }
      sx[i] = ((m[0] * x + m[4] * y + m[8] * z + m[12]) / cw * 0.5 + 0.5) * w;
      sy[i] = (0.5 - (m[1] * x + m[5] * y + m[9] * z + m[13]) / cw * 0.5) * h;
      depth[i] = cw;
    }
    this._proj = { version: this.version, n, sx, sy, depth, w, h };
    return this._proj;
  }
}
