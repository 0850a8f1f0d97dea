// The camera and the arm's drawn geometry, re-implemented from backend/sim/camera.py and robot.py
// using the constants the server sends (GET /api/v1/world): no number here is retyped from the
// simulator.

export class Geometry {
  constructor(world) {
    this.world = world;
    const g = world.geometry;
    this.g = g;
    this.size = g.image_size;
    this.half = (g.image_size - 1) / 2;
    this.mpp = g.camera.metres_per_pixel;
    this.centre = g.camera.view_centre;
    this.bounds = world.step_bounds; // [rotation, extension, gripper, turntable]
    this.limits = world.joint_limits; // [[lo, hi] x 4]
  }

  // World metres -> image pixels (u right, v down), as camera.world_to_pixel.
  toPixel([x, y]) {
    return [this.half + (x - this.centre[0]) / this.mpp, this.half - (y - this.centre[1]) / this.mpp];
  }

  // Image pixels -> world metres, as camera.pixel_to_world.
  toWorld([u, v]) {
    return [this.centre[0] + (u - this.half) * this.mpp, this.centre[1] - (v - this.half) * this.mpp];
  }

  static direction(rotation) {
    return [-Math.sin(rotation), Math.cos(rotation)];
  }

  // The arm's parts in world coordinates for a state {rotation, extension, gripper}, as
  // robot.arm_geometry / robot.arm_polygons: rectangles given in the gripper's frame (along the
  // arm from the palm's front face, and to the arm's left), corners in the same order.
  arm(state) {
    const g = this.g;
    const [bx, by] = g.arm_base;
    const c = Math.cos(state.rotation);
    const s = Math.sin(state.rotation);
    const d = [-s, c];
    const n = [-c, -s];
    const p = [bx - state.extension * s, by + state.extension * c];
    const sw = g.shaft_width / 2;
    const pw = g.palm_width / 2;
    const fw = g.finger_width;
    const half = state.gripper / 2;
    const box = ([a0, a1, l0, l1]) =>
      [[a0, l0], [a1, l0], [a1, l1], [a0, l1]].map(([a, l]) => [p[0] + a * d[0] + l * n[0], p[1] + a * d[1] + l * n[1]]);
    const [shaft, palm, left, right] = [
      [-state.extension, Math.min(-g.palm_depth, -1e-6), -sw, sw],
      [-g.palm_depth, 0, -pw, pw],
      [0, g.finger_length, half, half + fw],
      [0, g.finger_length, -half - fw, -half],
    ].map(box);
    return {
      base: [bx, by],
      direction: d,
      lateral: n,
      palmCentre: p,
      gripperCentre: [p[0] + d[0] * g.finger_length / 2, p[1] + d[1] * g.finger_length / 2],
      shaft,
      palm,
      fingers: [left, right],
    };
  }

  // The turntable's mark (robot.table_mark_polygon) at a table angle: a radial bar, CCW corners.
  tableMark(turntable) {
    const m = this.g.table_mark;
    const d = [Math.cos(turntable), Math.sin(turntable)];
    const n = [-d[1], d[0]];
    const h = m.width / 2;
    const at = (r, l) => [r * d[0] + l * n[0], r * d[1] + l * n[1]];
    return [at(m.inner, -h), at(m.outer, -h), at(m.outer, h), at(m.inner, h)];
  }

  // The allowed range of one correction component for a state: the per-step bound, narrowed so
  // the corrected state stays inside the joint limits (never an empty range).
  range(index, value) {
    const b = this.bounds[index];
    const [lo, hi] = this.limits[index];
    const low = Math.min(0, Math.max(-b, lo - value));
    const high = Math.max(0, Math.min(b, hi - value));
    return [low, high];
  }

  clamp(index, value, delta) {
    const [low, high] = this.range(index, value);
    return Math.min(high, Math.max(low, delta));
  }

  // A state moved by a control, each component held inside its joint limits.
  apply(state, control) {
    const names = this.world.control_names;
    const out = { ...state };
    names.forEach((name, i) => {
      const [lo, hi] = this.limits[i];
      out[name] = Math.min(hi, Math.max(lo, state[name] + (control[i] || 0)));
    });
    return out;
  }
}
