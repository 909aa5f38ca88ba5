// Screen-space selection: box, lasso (polygon) and brush (circle), either through the whole
// depth or only the nearest surface (points within a tolerance of the front-most depth at
// their pixel). Works on the renderer's cached projection {sx, sy, depth, w, h}.

const CELL = 4;          // px: the nearest-surface depth grid
const SURFACE_TOL = 0.4; // m, plus 3 % of the depth

/** Front-most depth per CELL x CELL screen cell over all points. */
function depthGrid(proj) {
  const gw = Math.ceil(proj.w / CELL) + 1, gh = Math.ceil(proj.h / CELL) + 1;
  const grid = new Float32Array(gw * gh).fill(Infinity);
  const { sx, sy, depth } = proj;
  for (let i = 0; i < sx.length; i++) {
    const cx = Math.floor(sx[i] / CELL), cy = Math.floor(sy[i] / CELL);
    if (cx < 0 || cy < 0 || cx >= gw || cy >= gh) continue;
    const k = cy * gw + cx;
    if (depth[i] < grid[k]) grid[k] = depth[i];
  }
  return { grid, gw, gh };
}

/** Indices (Uint32Array) of the points for which inside(x, y) holds, optionally only the
 *  nearest surface. bbox = [x0, y0, x1, y1] limits the test. */
function pick(proj, bbox, inside, surfaceOnly) {
  const { sx, sy, depth } = proj;
  const [x0, y0, x1, y1] = bbox;
  const dg = surfaceOnly ? depthGrid(proj) : null;
  const out = [];
  for (let i = 0; i < sx.length; i++) {
    const x = sx[i], y = sy[i];
    if (x < x0 || x > x1 || y < y0 || y > y1 || depth[i] === Infinity) continue;
    if (!inside(x, y)) continue;
    if (dg) {
      const cx = Math.floor(x / CELL), cy = Math.floor(y / CELL);
      // the front-most depth around the point (3 x 3 cells: points are a few px wide)
      let zmin = Infinity;
      for (let oy = -1; oy <= 1; oy++)
        for (let ox = -1; ox <= 1; ox++) {
          const gx = cx + ox, gy = cy + oy;
          if (gx >= 0 && gy >= 0 && gx < dg.gw && gy < dg.gh) zmin = Math.min(zmin, dg.grid[gy * dg.gw + gx]);
        }
      if (depth[i] > zmin + SURFACE_TOL + 0.03 * zmin) continue;
    }
    out.push(i);
  }
  return Uint32Array.from(out);
}

export function selectBox(proj, a, b, surfaceOnly) {
  const bbox = [Math.min(a[0], b[0]), Math.min(a[1], b[1]), Math.max(a[0], b[0]), Math.max(a[1], b[1])];
  return pick(proj, bbox, () => true, surfaceOnly);
}

/** Lasso: the polygon is filled on a 2D canvas once, then each point reads its pixel. */
export function selectLasso(proj, poly, surfaceOnly) {
  if (poly.length < 3) return new Uint32Array(0);
  const xs = poly.map((p) => p[0]), ys = poly.map((p) => p[1]);
  const bbox = [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
  const w = Math.ceil(proj.w), h = Math.ceil(proj.h);
  const cv = new OffscreenCanvas(w, h);
  const ctx = cv.getContext("2d");
  ctx.beginPath();
  poly.forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
  ctx.closePath();
  ctx.fill();
  const mask = ctx.getImageData(0, 0, w, h).data;
  const inside = (x, y) => {
    const px = Math.floor(x), py = Math.floor(y);
    return px >= 0 && py >= 0 && px < w && py < h && mask[(py * w + px) * 4 + 3] > 127;
  };
  return pick(proj, bbox, inside, surfaceOnly);
}

export function selectBrush(proj, c, r, surfaceOnly) {
  const r2 = r * r;
  const bbox = [c[0] - r, c[1] - r, c[0] + r, c[1] + r];
  return pick(proj, bbox, (x, y) => (x - c[0]) ** 2 + (y - c[1]) ** 2 <= r2, surfaceOnly);
}

/** The point under the cursor: the nearest to the camera within radius px, or -1. */
export function pointAt(proj, x, y, radius = 6) {
  const { sx, sy, depth } = proj;
  const r2 = radius * radius;
  let best = -1, bestD = Infinity, bestR = Infinity;
  for (let i = 0; i < sx.length; i++) {
    const dx = sx[i] - x, dy = sy[i] - y;
    const d2 = dx * dx + dy * dy;
    if (d2 > r2) continue;
    // prefer the front-most surface; among points at about the same depth, the closest one
    const z = depth[i];
    if (z < bestD - 0.5 || (Math.abs(z - bestD) <= 0.5 && d2 < bestR)) { best = i; bestD = z; bestR = d2; }
  }
  return best;
}
