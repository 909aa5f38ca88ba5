// Colour tables: SemanticKITTI classes (from the project's map), confidence, votes.

export const GREY = [95, 95, 95];
export const SELECTED = [255, 255, 255];
// Raw id 0 (unlabeled / don't care) is black in the official map: invisible on the dark
// canvas, so it is drawn dim grey here (the legend says so).
const UNLABELED = [70, 70, 70];

/** (65536 * 3) Uint8Array: raw semantic id (low 16 bits) -> RGB; unknown ids grey. */
export function classLut(legend) {
  const lut = new Uint8Array(65536 * 3).fill(128);
  for (const r of legend.raw) lut.set(r.raw_id === 0 ? UNLABELED : r.color, r.raw_id * 3);
  return lut;
}

export function classNames(legend) {
  const names = new Map();
  for (const r of legend.raw) names.set(r.raw_id, r.name);
  return names;
}

// Viridis, sampled at 9 stops and interpolated to 256 entries.
const VIRIDIS = [
  [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
  [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
];

export const confidenceLut = (() => {
  const lut = new Uint8Array(256 * 3);
  for (let i = 0; i < 256; i++) {
    const t = (i / 255) * (VIRIDIS.length - 1);
    const k = Math.min(VIRIDIS.length - 2, Math.floor(t));
    const f = t - k;
    for (let c = 0; c < 3; c++) lut[i * 3 + c] = VIRIDIS[k][c] * (1 - f) + VIRIDIS[k + 1][c] * f;
  }
  return lut;
})();

export const cssRgb = (c) => `rgb(${c[0]},${c[1]},${c[2]})`;

/** Colour of ``v`` of ``T`` teachers agreeing: red (only the chosen one) .. green (all). */
export function votesColor(v, T) {
  const t = T <= 1 ? 1 : Math.max(0, Math.min(1, (v - 1) / (T - 1)));
  return t < 0.5
    ? [230, Math.round(60 + 340 * t), 40]
    : [Math.round(230 - 380 * (t - 0.5)), 230, Math.round(40 + 80 * (t - 0.5))];
}

export function confidenceColor(c) {
  const i = Math.max(0, Math.min(255, Math.round(c * 255))) * 3;
  return [confidenceLut[i], confidenceLut[i + 1], confidenceLut[i + 2]];
}
