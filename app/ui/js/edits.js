// The reviewer's working copy of a frame's labels, with undo and redo.

export class LabelEdits {
  /** labels: Uint32Array of raw ids (copied; the pseudo-label stays untouched). */
  constructor(labels) {
    this.labels = new Uint32Array(labels);
    this.undoStack = [];
    this.redoStack = [];
  }
  get dirty() { return this.undoStack.length > 0; }
  /** Give the points ``idx`` (Uint32Array) the raw id ``raw``. Returns the points changed. */
  assign(idx, raw) {
    const changed = idx.filter((i) => this.labels[i] !== raw);
    if (!changed.length) return 0;
    const before = new Uint32Array(changed.length);
    for (let k = 0; k < changed.length; k++) {
      before[k] = this.labels[changed[k]];
      this.labels[changed[k]] = raw;
    }
    this.undoStack.push({ idx: changed, before, raw });
    this.redoStack = [];
    return changed.length;
  }
  undo() {
    const e = this.undoStack.pop();
    if (!e) return false;
    for (let k = 0; k < e.idx.length; k++) this.labels[e.idx[k]] = e.before[k];
    this.redoStack.push(e);
    return true;
  }
  redo() {
    const e = this.redoStack.pop();
    if (!e) return false;
    for (let k = 0; k < e.idx.length; k++) this.labels[e.idx[k]] = e.raw;
    this.undoStack.push(e);
    return true;
  }
  /** The edited labels as a SemanticKITTI .label file (little-endian uint32 per point). */
  labelFile() {
    const out = new Uint8Array(this.labels.length * 4);
    const view = new DataView(out.buffer);
    for (let i = 0; i < this.labels.length; i++) view.setUint32(i * 4, this.labels[i], true);
    return new Blob([out], { type: "application/octet-stream" });
  }
}
