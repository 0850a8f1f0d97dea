// The labelling overlay (the paper's Fig. 2): a frame shown at 2x, the arm drawn from the frame's
// state, a pink ghost where the corrected arm would go, and the per-step bounds. The person drags
// sideways (around the base) to correct base rotation and along the arm to correct extension; a
// drag is locked to one degree of freedom, chosen by its first few pixels of movement. The
// turntable is corrected with its slider or Q/E: the table's mark (the magenta bar in the frame)
// is redrawn as a pink ghost where the corrected turn puts it, with the step's bounds on the rim.

import { Geometry } from "./geometry.js";

const COLOURS = {
  current: "rgba(127, 211, 255, 0.95)",
  currentFill: "rgba(127, 211, 255, 0.18)",
  ghost: "rgba(232, 62, 140, 1)",
  ghostFill: "rgba(232, 62, 140, 0.45)",
  bounds: "rgba(255, 224, 102, 0.95)",
  expert: "rgba(91, 227, 125, 1)",
};
const ROT = 0;
const EXT = 1;
const TURN = 3; // index in the state and the control; the correction's third component
// A whole extension bound (1 cm) is only 6.6 screen pixels at 2x: dragging along the arm moves
// the palm by this fraction of the pointer's travel, so it can be set precisely. Rotation is
// direct (the ghost follows the pointer round the base): its bound spans tens of pixels.
export const EXTENSION_DRAG_GAIN = 0.2;

export class ArmOverlay {
  constructor(canvas, world, { onChange = () => {} } = {}) {
    this.canvas = canvas;
    this.geom = new Geometry(world);
    this.onChange = onChange;
    this.image = null;
    this.state = null;
    this.correction = [0, 0, 0]; // [rotation, extension, turntable]
    this.policyControl = [0, 0, 0, 0];
    this.expert = null;
    this.drag = null;
    this.enabled = true;
    const dpr = window.devicePixelRatio || 1;
    this.dpr = dpr;
    canvas.width = Math.round(canvas.clientWidth * dpr) || 500 * dpr;
    canvas.height = canvas.width;
    this.ctx = canvas.getContext("2d");
    canvas.addEventListener("pointerdown", (e) => this.pointerDown(e));
    canvas.addEventListener("pointermove", (e) => this.pointerMove(e));
    canvas.addEventListener("pointerup", (e) => this.pointerUp(e));
    canvas.addEventListener("pointercancel", (e) => this.pointerUp(e));
  }

  // Show a frame: its image (an HTMLImageElement, possibly still loading), its state
  // {rotation, extension, gripper, turntable}, the policy's control, and a starting correction.
  show({ image, state, policyControl, correction, expert = null }) {
    this.image = image;
    this.state = state;
    this.policyControl = policyControl || [0, 0, 0, 0];
    this.expert = expert;
    this.correction = this.clamped(correction || this.policyAction());
    if (image && !image.complete) image.addEventListener("load", () => this.draw(), { once: true });
    this.draw();
  }

  // A correction within this frame's bounds. One of two components (a draft saved before the
  // page offered the turntable) takes the policy's own turn.
  clamped([dr, de, dt]) {
    if (dt === undefined) dt = this.policyControl[TURN];
    if (!this.state) return [dr, de, dt];
    return [
      this.geom.clamp(ROT, this.state.rotation, dr),
      this.geom.clamp(EXT, this.state.extension, de),
      this.geom.clamp(TURN, this.state.turntable, dt),
    ];
  }

  // The policy's own action for this frame as a correction: [rotation, extension, turntable].
  policyAction() {
    const pc = this.policyControl;
    return [pc[ROT], pc[EXT], pc[TURN]];
  }

  setCorrection(correction, source = "api") {
    this.correction = this.clamped(correction);
    this.draw();
    this.onChange(this.correction, source);
    return this.correction;
  }

  // The full 4-d label: rotation, extension and turntable from the person, the gripper the
  // policy's own (DESIGN.md §3, "What a tier can correct").
  label() {
    return [this.correction[0], this.correction[1], this.policyControl[2], this.correction[2]];
  }

  ghostState() {
    return this.geom.apply(this.state, this.label());
  }

  // +1 or -1: the sign of a rotation correction that moves the gripper to the right on screen,
  // so the arrow keys move the ghost the way they point whatever the arm's pose.
  rightwardRotationSign() {
    const g = this.geom;
    const a = g.toPixel(g.arm(this.state).palmCentre);
    const b = g.toPixel(g.arm({ ...this.state, rotation: this.state.rotation + 0.01 }).palmCentre);
    return b[0] > a[0] ? 1 : -1;
  }

  // --- drawing ---------------------------------------------------------------------------------

  draw() {
    const { ctx, canvas, geom } = this;
    const k = canvas.width / geom.size;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#222";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    ctx.setTransform(k, 0, 0, k, 0, 0);
    if (this.image && this.image.complete && this.image.naturalWidth) {
      ctx.imageSmoothingEnabled = false; // show the frame's real pixels, only larger
      ctx.drawImage(this.image, 0, 0, geom.size, geom.size);
    }
    if (!this.state) return;
    // Pixel coordinates put integers at pixel centres; canvas puts them at pixel corners.
    ctx.translate(0.5, 0.5);
    ctx.lineJoin = "round";
    this.drawTable();
    this.drawBounds();
    this.drawArm(this.state, COLOURS.current, COLOURS.currentFill, 1 / k * 2);
    this.drawArm(this.ghostState(), COLOURS.ghost, COLOURS.ghostFill, (1 / k) * 2);
    if (this.expert) {
      // On top of the ghost, dashed, so both stay visible where they coincide.
      const expertState = geom.apply(this.state, this.expert);
      this.drawArm(expertState, COLOURS.expert, null, (1 / k) * 3, [4 / k, 3 / k]);
      this.polygon(geom.tableMark(expertState.turntable), COLOURS.expert, null, (1 / k) * 3, [4 / k, 3 / k]);
    }
    this.drawHandle();
  }

  polygon(points, stroke, fill, width, dash = []) {
    const { ctx, geom } = this;
    ctx.beginPath();
    points.forEach((p, i) => {
      const [u, v] = geom.toPixel(p);
      if (i === 0) ctx.moveTo(u, v);
      else ctx.lineTo(u, v);
    });
    ctx.closePath();
    if (fill) {
      ctx.fillStyle = fill;
      ctx.fill();
    }
    ctx.setLineDash(dash);
    ctx.strokeStyle = stroke;
    ctx.lineWidth = width;
    ctx.stroke();
    ctx.setLineDash([]);
  }

  drawArm(state, stroke, fill, width, dash = []) {
    const arm = this.geom.arm(state);
    this.polygon(arm.shaft, stroke, fill, width, dash);
    this.polygon(arm.palm, stroke, fill, width, dash);
    arm.fingers.forEach((f) => this.polygon(f, stroke, fill, width, dash));
  }

  // The turntable: the mark where it is (outlined) and where the correction turns it (the ghost),
  // and the arc of the rim the mark may sweep this step.
  drawTable() {
    const { geom, state } = this;
    const k = this.canvas.width / geom.size;
    const ghost = this.ghostState();
    const r = geom.g.table_mark.outer + 0.006;
    const [lo, hi] = geom.range(TURN, state.turntable);
    this.boundsArc(state.turntable + lo, state.turntable + hi, 24, (a) => [
      r * Math.cos(a),
      r * Math.sin(a),
    ]);
    this.polygon(geom.tableMark(state.turntable), COLOURS.current, null, 1 / k);
    this.polygon(geom.tableMark(ghost.turntable), COLOURS.ghost, COLOURS.ghostFill, 2 / k);
  }

  // A step's reach as a dashed arc: `at(angle)` is the world point of each angle in [from, to].
  boundsArc(from, to, n, at) {
    const { ctx, geom } = this;
    const k = this.canvas.width / geom.size;
    ctx.beginPath();
    for (let i = 0; i <= n; i += 1) {
      const [u, v] = geom.toPixel(at(from + ((to - from) * i) / n));
      if (i === 0) ctx.moveTo(u, v);
      else ctx.lineTo(u, v);
    }
    ctx.setLineDash([4 / k, 3 / k]);
    ctx.strokeStyle = COLOURS.bounds;
    ctx.lineWidth = 2 / k;
    ctx.stroke();
    ctx.setLineDash([]);
  }

  drawBounds() {
    const { ctx, geom, state } = this;
    const k = this.canvas.width / geom.size;
    const ghost = this.ghostState();
    const base = geom.g.arm_base;
    // Rotation: the arc the palm may sweep this step, at the ghost's extension.
    const [rLo, rHi] = geom.range(ROT, state.rotation);
    this.boundsArc(state.rotation + rLo, state.rotation + rHi, 32, (th) => {
      const d = Geometry.direction(th);
      return [base[0] + ghost.extension * d[0], base[1] + ghost.extension * d[1]];
    });
    // Rays at the rotation limits, from a little inside to a little outside the arc.
    for (const th of [state.rotation + rLo, state.rotation + rHi]) {
      const d = Geometry.direction(th);
      const a = geom.toPixel([base[0] + (ghost.extension - 0.02) * d[0], base[1] + (ghost.extension - 0.02) * d[1]]);
      const b = geom.toPixel([base[0] + (ghost.extension + 0.02) * d[0], base[1] + (ghost.extension + 0.02) * d[1]]);
      ctx.beginPath();
      ctx.moveTo(a[0], a[1]);
      ctx.lineTo(b[0], b[1]);
      ctx.stroke();
    }
    // Extension: the stretch of the (corrected) arm's axis the palm may move along this step.
    const [eLo, eHi] = geom.range(EXT, state.extension);
    const d = Geometry.direction(ghost.rotation);
    const nrm = [-d[1], d[0]];
    const p = (r) => [base[0] + r * d[0], base[1] + r * d[1]];
    const lo = p(state.extension + eLo);
    const hi = p(state.extension + eHi);
    const [u0, v0] = geom.toPixel(lo);
    const [u1, v1] = geom.toPixel(hi);
    ctx.beginPath();
    ctx.moveTo(u0, v0);
    ctx.lineTo(u1, v1);
    ctx.lineWidth = 4 / k;
    ctx.strokeStyle = COLOURS.bounds;
    ctx.stroke();
    const w = geom.g.palm_width / 2 + 0.01;
    for (const q of [lo, hi]) {
      const a = geom.toPixel([q[0] - w * nrm[0], q[1] - w * nrm[1]]);
      const b = geom.toPixel([q[0] + w * nrm[0], q[1] + w * nrm[1]]);
      ctx.beginPath();
      ctx.moveTo(a[0], a[1]);
      ctx.lineTo(b[0], b[1]);
      ctx.lineWidth = 2 / k;
      ctx.stroke();
    }
  }

  drawHandle() {
    const { ctx, geom } = this;
    const k = this.canvas.width / geom.size;
    const [u, v] = geom.toPixel(geom.arm(this.ghostState()).palmCentre);
    ctx.beginPath();
    ctx.arc(u, v, 6 / k, 0, Math.PI * 2);
    ctx.lineWidth = 2 / k;
    ctx.strokeStyle = "#fff";
    ctx.stroke();
  }

  // --- pointer -----------------------------------------------------------------------------

  // Pointer position in image pixel coordinates (integers at pixel centres).
  eventPixel(e) {
    const rect = this.canvas.getBoundingClientRect();
    return [
      ((e.clientX - rect.left) / rect.width) * this.geom.size - 0.5,
      ((e.clientY - rect.top) / rect.height) * this.geom.size - 0.5,
    ];
  }

  // Where a world point is on the page, in client (CSS) pixels: for tests and tooltips.
  clientPoint(xy) {
    const rect = this.canvas.getBoundingClientRect();
    const [u, v] = this.geom.toPixel(xy);
    return [rect.left + ((u + 0.5) / this.geom.size) * rect.width, rect.top + ((v + 0.5) / this.geom.size) * rect.height];
  }

  pointerDown(e) {
    if (!this.enabled || !this.state || e.button !== 0) return;
    this.canvas.setPointerCapture(e.pointerId);
    this.drag = { start: this.geom.toWorld(this.eventPixel(e)), from: [...this.correction], mode: null };
    e.preventDefault();
  }

  pointerMove(e) {
    if (!this.drag) return;
    const g = this.geom;
    const p = g.toWorld(this.eventPixel(e));
    const s = this.drag.start;
    const m = [p[0] - s[0], p[1] - s[1]];
    const ghost = g.apply(this.state, [this.drag.from[0], this.drag.from[1], 0, 0]);
    const d = Geometry.direction(ghost.rotation);
    if (!this.drag.mode) {
      if (Math.hypot(m[0], m[1]) < 3 * g.mpp) return; // not yet a drag
      const along = Math.abs(m[0] * d[0] + m[1] * d[1]);
      const across = Math.abs(m[0] * -d[1] + m[1] * d[0]);
      this.drag.mode = along >= across ? "extension" : "rotation";
      this.canvas.classList.add(`drag-${this.drag.mode}`);
    }
    const next = [...this.drag.from];
    if (this.drag.mode === "extension") {
      next[EXT] = this.drag.from[EXT] + EXTENSION_DRAG_GAIN * (m[0] * d[0] + m[1] * d[1]);
    } else {
      const b = g.g.arm_base;
      const a0 = Math.atan2(s[1] - b[1], s[0] - b[0]);
      const a1 = Math.atan2(p[1] - b[1], p[0] - b[0]);
      let da = a1 - a0;
      if (da > Math.PI) da -= 2 * Math.PI;
      if (da < -Math.PI) da += 2 * Math.PI;
      next[ROT] = this.drag.from[ROT] + da;
    }
    this.setCorrection(next, "drag");
  }

  pointerUp(e) {
    if (!this.drag) return;
    if (this.canvas.hasPointerCapture(e.pointerId)) this.canvas.releasePointerCapture(e.pointerId);
    this.canvas.classList.remove("drag-rotation", "drag-extension");
    this.drag = null;
  }
}
