// The action controls beside the overlay: one labelled slider per degree of freedom (base
// rotation and turntable in degrees, arm extension in millimetres) kept in step with the overlay,
// and the keyboard: arrows or WASD nudge the arm, Q/E turn the table, Shift for larger steps, 0
// back to the policy's own action. What they hold is the whole action of this step (the label),
// [rotation, extension, turntable], not a difference from the policy's; the gripper stays the
// policy's own.

const DEG = Math.PI / 180;
export const KEY_STEP = { rotation: 1 * DEG, extension: 0.001, turntable: 1 * DEG }; // one key press
export const SHIFT_FACTOR = 5;

export function formatRotation(rad) {
  const deg = rad / DEG;
  return `${deg >= 0 ? "+" : "−"}${Math.abs(deg).toFixed(1)}°`;
}

export function formatExtension(m) {
  const mm = m * 1000;
  return `${mm >= 0 ? "+" : "−"}${Math.abs(mm).toFixed(1)} mm`;
}

// The turntable's angle is counter-clockwise positive, and so it turns on screen.
export function formatTurntable(rad) {
  return formatRotation(rad);
}

// Which way a rotation moves the palm on screen, in words (sign: +1 if a larger rotation moves
// it right, as ArmOverlay.rightwardRotationSign).
export function rotationDirection(rad, sign) {
  if (Math.abs(rad) < 0.05 * DEG) return "";
  return rad * sign > 0 ? " right" : " left";
}

export class CorrectionControls {
  // root holds the sliders [data-dof=rotation|extension|turntable] and their [data-out=...].
  constructor(root, overlay, world) {
    this.overlay = overlay;
    this.rot = root.querySelector("[data-dof=rotation]");
    this.ext = root.querySelector("[data-dof=extension]");
    this.turn = root.querySelector("[data-dof=turntable]");
    this.rotOut = root.querySelector("[data-out=rotation]");
    this.extOut = root.querySelector("[data-out=extension]");
    this.turnOut = root.querySelector("[data-out=turntable]");
    const [rb, eb, , tb] = world.step_bounds;
    // Sliders work in display units (degrees, millimetres); the bounds come from the server.
    this.rot.min = (-rb / DEG).toFixed(3);
    this.rot.max = (rb / DEG).toFixed(3);
    this.rot.step = "0.1";
    this.ext.min = (-eb * 1000).toFixed(3);
    this.ext.max = (eb * 1000).toFixed(3);
    this.ext.step = "0.1";
    this.turn.min = (-tb / DEG).toFixed(3);
    this.turn.max = (tb / DEG).toFixed(3);
    this.turn.step = "0.1";
    root.querySelectorAll("[data-bound=rotation]").forEach((el) => (el.textContent = `±${(rb / DEG).toFixed(0)}°`));
    root.querySelectorAll("[data-bound=extension]").forEach((el) => (el.textContent = `±${(eb * 1000).toFixed(0)} mm`));
    root.querySelectorAll("[data-bound=turntable]").forEach((el) => (el.textContent = `±${(tb / DEG).toFixed(0)}°`));
    this.rot.addEventListener("input", () => this.fromSlider(0, Number(this.rot.value) * DEG));
    this.ext.addEventListener("input", () => this.fromSlider(1, Number(this.ext.value) / 1000));
    this.turn.addEventListener("input", () => this.fromSlider(2, Number(this.turn.value) * DEG));
  }

  // One slider moved: only its component changes (the others keep their exact values rather
  // than snapping to their sliders' 0.1 steps).
  fromSlider(index, value) {
    const next = [...this.overlay.correction];
    next[index] = value;
    this.update(this.overlay.setCorrection(next, "slider"));
  }

  // Show a correction (already clamped by the overlay) on the sliders and their outputs.
  update([dr, de, dt]) {
    // The rotation slider's thumb goes the way the arm goes on screen: where a larger rotation
    // turns the arm left (counter-clockwise, as the arm enters from below), the slider runs
    // right to left, so its right end is the arm's rightmost reach.
    const sign = this.overlay.state ? this.overlay.rightwardRotationSign() : 1;
    this.rot.style.direction = sign > 0 ? "ltr" : "rtl";
    const rotText = `${formatRotation(dr)}${rotationDirection(dr, sign)}`;
    this.rot.value = String(dr / DEG);
    this.ext.value = String(de * 1000);
    this.turn.value = String(dt / DEG);
    this.rotOut.textContent = rotText;
    this.extOut.textContent = formatExtension(de);
    this.turnOut.textContent = formatTurntable(dt);
    this.rot.setAttribute("aria-valuetext", `base rotation this step ${rotText}`);
    this.ext.setAttribute("aria-valuetext", `arm extension this step ${formatExtension(de)}`);
    this.turn.setAttribute("aria-valuetext", `table turn this step ${formatTurntable(dt)}`);
  }

  setEnabled(on) {
    this.rot.disabled = !on;
    this.ext.disabled = !on;
    this.turn.disabled = !on;
  }

  // Whether a key press is one of the correction keys below (0 excepted: the page's own).
  isCorrectionKey(e) {
    const key = e.key.length === 1 ? e.key.toLowerCase() : e.key;
    return ["ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown", "a", "d", "w", "s", "q", "e"].includes(key);
  }

  // Nudge from a key press; returns true when the key was one of ours.
  handleKey(e) {
    const o = this.overlay;
    if (!o.state || !o.enabled) return false;
    const f = e.shiftKey ? SHIFT_FACTOR : 1;
    const [dr, de, dt] = o.correction;
    const key = e.key.length === 1 ? e.key.toLowerCase() : e.key;
    let next = null;
    if (key === "ArrowLeft" || key === "a") next = [dr - o.rightwardRotationSign() * KEY_STEP.rotation * f, de, dt];
    else if (key === "ArrowRight" || key === "d") next = [dr + o.rightwardRotationSign() * KEY_STEP.rotation * f, de, dt];
    else if (key === "ArrowUp" || key === "w") next = [dr, de + KEY_STEP.extension * f, dt];
    else if (key === "ArrowDown" || key === "s") next = [dr, de - KEY_STEP.extension * f, dt];
    // Q turns the table counter-clockwise, E clockwise (as they sit left and right of W).
    else if (key === "q") next = [dr, de, dt + KEY_STEP.turntable * f];
    else if (key === "e") next = [dr, de, dt - KEY_STEP.turntable * f];
    // 0: the policy's own action again (not [0, 0, 0], which would stop the arm).
    else if (key === "0") next = o.policyAction();
    if (!next) return false;
    this.update(o.setCorrection(next, "key"));
    return true;
  }
}

// True when a key press belongs to the focused element rather than to the page's shortcuts.
export function keyBelongsToFocus(e) {
  const t = e.target;
  if (!t || !t.tagName) return false;
  const tag = t.tagName.toLowerCase();
  if (tag === "textarea" || tag === "select") return true;
  // A focused slider takes its own arrow keys (the native, accessible behaviour); Enter stays ours.
  if (tag === "input") return t.type === "range" ? e.key.startsWith("Arrow") : true;
  if ((tag === "button" || tag === "a" || tag === "summary") && (e.key === "Enter" || e.key === " ")) return true;
  return false;
}
