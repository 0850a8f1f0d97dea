// Correction by exception: the person marks only the frames where something changes, and every
// other frame's action is filled in from the marks around it. Pure functions (no page, no DOM),
// so the rule is one piece of code the page, its tests and the benchmark all exercise.
//
// A mark is null (nothing said here), {kind: "set", value: [rotation, extension, turntable]} (a
// correction from this frame on) or {kind: "accept"} (the robot's own action is right from this
// frame on). An unmarked frame takes:
//   - before any mark: the robot's own action (the policy's control) of that frame;
//   - after an "accept": the robot's own action of that frame;
//   - after a "set": that correction carried over, or, in "blend" mode and with another "set"
//     mark further on, the straight-line blend of the two (keyframes).
// Each filled value is then held inside that frame's own bounds (clamp(i, value)).

export const MODES = ["carry", "blend"];

function lerp(a, b, f) {
  return a.map((x, k) => x + (b[k] - x) * f);
}

// -> {labels: [[r, e, t]], source: ["set"|"accept"|"robot"|"carry"|"blend"], clamped: [bool]}
// `clamped[i]`: the carried or blended value did not fit frame i's bounds and was cut there.
export function fillLabels(marks, policy, clamp, mode = "carry") {
  const n = policy.length;
  const labels = new Array(n);
  const source = new Array(n);
  const clamped = new Array(n).fill(false);
  // The next "set" mark after each frame (for blending), found in one pass from the end.
  const nextSet = new Array(n).fill(-1);
  let upcoming = -1;
  for (let i = n - 1; i >= 0; i -= 1) {
    nextSet[i] = upcoming;
    const m = marks[i];
    if (m && m.kind === "set") upcoming = i;
    else if (m && m.kind === "accept") upcoming = -1; // a blend never runs through an accept
  }
  let last = -1;
  for (let i = 0; i < n; i += 1) {
    const m = marks[i];
    let raw;
    if (m && m.kind === "set") {
      raw = m.value;
      source[i] = "set";
      last = i;
    } else if (m && m.kind === "accept") {
      raw = policy[i];
      source[i] = "accept";
      last = i;
    } else if (last < 0 || marks[last].kind === "accept") {
      raw = policy[i];
      source[i] = "robot";
    } else if (mode === "blend" && nextSet[i] >= 0) {
      const q = nextSet[i];
      raw = lerp(marks[last].value, marks[q].value, (i - last) / (q - last));
      source[i] = "blend";
    } else {
      raw = marks[last].value;
      source[i] = "carry";
    }
    const value = clamp(i, raw);
    labels[i] = value;
    if (source[i] === "carry" || source[i] === "blend") {
      clamped[i] = value.some((x, k) => Math.abs(x - raw[k]) > 1e-12);
    }
  }
  return { labels, source, clamped };
}

// The next frame after `from` (wrapping round) that needs the person's eyes: first one not yet
// seen; when every frame has been seen, one whose carried correction had to be cut to fit its
// bounds (the correction given earlier does not hold there as given), or one marked "I can't
// tell". -1 when none does.
export function nextAttention(from, seen, fill, unsure = []) {
  const n = seen.length;
  const tests = [(j) => !seen[j], (j) => fill.clamped[j] || Boolean(unsure[j])];
  for (const test of tests) {
    for (let step = 1; step <= n; step += 1) {
      const j = (from + step) % n;
      if (test(j)) return j;
    }
  }
  return -1;
}

// Why a frame needs attention, in words (for the status line), or "".
export function attentionReason(j, seen, fill, unsure = []) {
  if (!seen[j]) return "not seen yet";
  if (fill.clamped[j]) return "the action carried here does not fit this frame's bounds";
  if (unsure[j]) return "marked “I can't tell”";
  return "";
}
