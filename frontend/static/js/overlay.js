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
// Shift while dragging: this fraction of the pointer's travel, for the finest settings.
export const FINE_DRAG_GAIN = 0.2;
// The zoomed view: between ZOOM_MIN_PX and ZOOM_MAX_PX frame pixels across (about 9x to 2.5x
// on a 500 px canvas), with this margin round the arm's palm and the goal.
const ZOOM_MIN_PX = 56;
const ZOOM_MARGIN_PX = 22;
const ZOOM_MAX_PX = 100;
const GOALS = new WeakMap(); // image -> the goal's pixel (or null)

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
    this.zoom = false;
    this.view = null;
    this.dragView = null;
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
    if (this.dragView) this.view = this.dragView;
    else this.view = this.zoom && this.state ? this.zoomView() : { x0: -0.5, y0: -0.5, size: geom.size };
    const k = this.pxScale();
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#222";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    // The view's corner (x0, y0) is in pixel-centre coordinates (-0.5: the frame's edge).
    ctx.setTransform(k, 0, 0, k, -(this.view.x0 + 0.5) * k, -(this.view.y0 + 0.5) * k);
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
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    if (this.zoom) this.drawInset();
  }

  // Canvas pixels per image pixel in the view shown.
  pxScale() {
    const size = this.view ? this.view.size : this.geom.size;
    return this.canvas.width / size;
  }

  // --- zoom ------------------------------------------------------------------------------------

  // Where the yellow goal is in the frame (image pixels), found in the frame's own pixels once
  // per image (the assignment does not say where it is); null if it is not in view.
  goalPixel() {
    const img = this.image;
    if (!img || !img.complete || !img.naturalWidth) return null;
    if (GOALS.has(img)) return GOALS.get(img);
    let found = null;
    try {
      const n = this.geom.size;
      const c = document.createElement("canvas");
      c.width = n;
      c.height = n;
      const cx = c.getContext("2d", { willReadFrequently: true });
      cx.drawImage(img, 0, 0, n, n);
      const d = cx.getImageData(0, 0, n, n).data;
      let su = 0;
      let sv = 0;
      let count = 0;
      for (let i = 0; i < n * n; i += 1) {
        // The goal's colour (render.GOAL, 240 210 40): red and green high, blue low.
        if (d[4 * i] > 170 && d[4 * i + 1] > 150 && d[4 * i + 2] < 110) {
          su += i % n;
          sv += Math.floor(i / n);
          count += 1;
        }
      }
      if (count >= 4) found = [su / count, sv / count];
    } catch (err) {
      found = null; // an unreadable image: zoom on the arm alone
    }
    GOALS.set(img, found);
    return found;
  }

  // The square of the frame to show, in image pixels: the arm's palm (as it is and corrected)
  // and the goal if near, with a margin, inside the frame.
  zoomView() {
    const g = this.geom;
    const pts = [g.toPixel(g.arm(this.state).palmCentre), g.toPixel(g.arm(this.ghostState()).palmCentre)];
    const goal = this.goalPixel();
    // The goal too when it is near enough to keep the zoom at least 2.5x; else the palm alone
    // (the inset shows where the goal is).
    if (goal) {
      const far = pts.some((p) => Math.max(Math.abs(p[0] - goal[0]), Math.abs(p[1] - goal[1])) + 2 * ZOOM_MARGIN_PX > ZOOM_MAX_PX);
      if (!far) pts.push(goal);
    }
    const us = pts.map((p) => p[0]);
    const vs = pts.map((p) => p[1]);
    const cu = (Math.min(...us) + Math.max(...us)) / 2;
    const cv = (Math.min(...vs) + Math.max(...vs)) / 2;
    const span = Math.max(Math.max(...us) - Math.min(...us), Math.max(...vs) - Math.min(...vs));
    const size = Math.min(ZOOM_MAX_PX, Math.max(ZOOM_MIN_PX, span + 2 * ZOOM_MARGIN_PX));
    const lo = -0.5;
    const hi = g.size - 0.5 - size;
    return {
      x0: Math.min(hi, Math.max(lo, cu - size / 2)),
      y0: Math.min(hi, Math.max(lo, cv - size / 2)),
      size,
    };
  }

  setZoom(on) {
    this.zoom = Boolean(on);
    this.draw();
  }

  // The whole frame, small, in the top-left corner, with the zoomed square outlined.
  drawInset() {
    const { ctx, canvas, geom } = this;
    const w = Math.round(canvas.width * 0.28);
    const pad = Math.round(canvas.width * 0.015);
    ctx.fillStyle = "#111";
    ctx.fillRect(pad - 2, pad - 2, w + 4, w + 4);
    if (this.image && this.image.complete && this.image.naturalWidth) {
      ctx.imageSmoothingEnabled = true;
      ctx.drawImage(this.image, pad, pad, w, w);
    }
    const s = w / geom.size;
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = Math.max(1, canvas.width / 300);
    ctx.strokeRect(pad + (this.view.x0 + 0.5) * s, pad + (this.view.y0 + 0.5) * s, this.view.size * s, this.view.size * s);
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
    const k = this.pxScale();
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
    const k = this.pxScale();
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
    const k = this.pxScale();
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
    const k = this.pxScale();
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
    const v = this.view || { x0: -0.5, y0: -0.5, size: this.geom.size };
    return [
      v.x0 + ((e.clientX - rect.left) / rect.width) * v.size,
      v.y0 + ((e.clientY - rect.top) / rect.height) * v.size,
    ];
  }

  // Where a world point is on the page, in client (CSS) pixels: for tests and tooltips.
  clientPoint(xy) {
    const rect = this.canvas.getBoundingClientRect();
    const [u, v] = this.geom.toPixel(xy);
    const w = this.view || { x0: -0.5, y0: -0.5, size: this.geom.size };
    return [rect.left + ((u - w.x0) / w.size) * rect.width, rect.top + ((v - w.y0) / w.size) * rect.height];
  }

  pointerDown(e) {
    if (!this.enabled || !this.state || e.button !== 0) return;
    this.canvas.setPointerCapture(e.pointerId);
    // The view is held still for the drag (a zoomed view would otherwise follow the ghost and
    // move the ground under the pointer).
    this.dragView = this.view;
    const p = this.geom.toWorld(this.eventPixel(e));
    this.drag = { start: p, last: p, moved: [0, 0], from: [...this.correction], mode: null };
    e.preventDefault();
  }

  pointerMove(e) {
    if (!this.drag) return;
    const g = this.geom;
    if (this.dragView) this.view = this.dragView;
    const p = g.toWorld(this.eventPixel(e));
    // The pointer's travel, accumulated step by step so Shift (fine) can come and go mid-drag.
    const f = e.shiftKey ? FINE_DRAG_GAIN : 1;
    const l = this.drag.last;
    this.drag.moved = [this.drag.moved[0] + f * (p[0] - l[0]), this.drag.moved[1] + f * (p[1] - l[1])];
    this.drag.last = p;
    const m = this.drag.moved;
    const ghost = g.apply(this.state, [this.drag.from[0], this.drag.from[1], 0, 0]);
    const d = Geometry.direction(ghost.rotation);
    const n = [-d[1], d[0]]; // which way a larger rotation moves a point of the arm
    if (!this.drag.mode) {
      const raw = [p[0] - this.drag.start[0], p[1] - this.drag.start[1]];
      // Not yet a drag: under 3 frame pixels of the whole view (fewer when zoomed).
      if (Math.hypot(raw[0], raw[1]) < (3 * g.mpp * this.view.size) / g.size) return;
      const along = Math.abs(raw[0] * d[0] + raw[1] * d[1]);
      const across = Math.abs(raw[0] * n[0] + raw[1] * n[1]);
      this.drag.mode = along >= across ? "extension" : "rotation";
      this.canvas.classList.add(`drag-${this.drag.mode}`);
    }
    const next = [...this.drag.from];
    if (this.drag.mode === "extension") {
      next[EXT] = this.drag.from[EXT] + EXTENSION_DRAG_GAIN * (m[0] * d[0] + m[1] * d[1]);
    } else {
      // Sideways travel over a radius of at least the palm's: the ghost's palm follows the
      // pointer where the drag starts at or beyond it, and a drag near the base is no coarser
      // (an angle round the base would be: a pixel there is many degrees).
      const b = g.g.arm_base;
      const s = this.drag.start;
      const palm = g.arm(ghost).palmCentre;
      const radius = Math.max(Math.hypot(s[0] - b[0], s[1] - b[1]), Math.hypot(palm[0] - b[0], palm[1] - b[1]));
      next[ROT] = this.drag.from[ROT] + (m[0] * n[0] + m[1] * n[1]) / radius;
    }
    this.setCorrection(next, "drag");
  }

  pointerUp(e) {
    if (!this.drag) return;
    if (this.canvas.hasPointerCapture(e.pointerId)) this.canvas.releasePointerCapture(e.pointerId);
    this.canvas.classList.remove("drag-rotation", "drag-extension");
    this.drag = null;
    this.dragView = null;
    this.draw();
  }
}
