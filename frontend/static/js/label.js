// The labelling page: lease a roll-out, correct every frame, submit once. The draft (the
// assignment and every correction so far) lives in localStorage, so a reload or a closed tab loses
// nothing; tabs of one browser share it (each write carries a revision, and a tab never writes over
// a newer one); the lease is renewed while the page is open, and its time left is reckoned from
// the server's clock, never this computer's. A person holds one open roll-out per tier: asking for
// work on another device gives back the same one, and "Return this roll-out" puts it back in the
// queue at once.

import { api, ApiError, detailText, setMessage } from "./api.js";
import { CorrectionControls, keyBelongsToFocus } from "./controls.js";
import { ArmOverlay } from "./overlay.js";
import { MODES, attentionReason, fillLabels, nextAttention } from "./timeline.js";

const app = document.getElementById("label-app");
const $ = (id) => document.getElementById(id);
const POLL_MS = Number(app.dataset.pollMs) || 10000;
const RENEW_MS = Number(app.dataset.renewMs) || 60000;
const USER = document.body.dataset.username || "anonymous";
const DRAFT_KEY = `ladder.label-draft.v1.${USER}`;
// Why the last draft was closed (submitted, expired), for the other tabs that still show it.
const CLOSED_KEY = `ladder.label-closed.v1.${USER}`;
// Opened from a crowd marketplace (pages/marketplace.py): one roll-out of the worker's
// marketplace session, leased for it, and handed back to MTurk (its form) or Prolific (its
// completion URL) once the labels are in. `done`: the session's roll-out was submitted before.
const MARKET = app.dataset.marketplace
  ? { kind: app.dataset.marketplace, session: app.dataset.marketplaceSession, done: app.dataset.marketplaceDone === "1" }
  : null;
const LEASE_PATH = MARKET ? `/marketplace/sessions/${encodeURIComponent(MARKET.session)}/assignment` : "/assignments";

const ui = {
  status: $("status"),
  workspace: $("workspace"),
  noWork: $("no-work"),
  expired: $("expired"),
  done: $("done"),
  released: $("released"),
  counter: $("counter"),
  scrub: $("scrub"),
  progress: $("progress"),
  progressText: $("progress-text"),
  submit: $("submit"),
  lease: $("lease"),
  leaseText: $("lease-text"),
  countdown: $("countdown"),
  draftNote: $("draft-note"),
  canvas: $("overlay"),
  timeline: $("timeline"),
  marksText: $("marks-text"),
  source: $("frame-source"),
  play: $("play"),
  speed: $("speed"),
  unsure: $("unsure"),
  mode: $("mode"),
};

let world = null;
let overlay = null;
let controls = null;
// The work in hand: {assignment, marks, unsure, mode, labels, done, index, rev}. `marks` are
// what the person said (timeline.js: a correction from a frame on, or "the robot is right from
// here"); `labels` are every frame's action filled in from them ([dRot, dExt, dTurn]); `done[i]`:
// the person has moved past frame i (Enter, or playing through it); `unsure[i]`: "I can't tell".
// (A draft saved before the turntable correction has [dRot, dExt]: the turn is the policy's; one
// saved before marks has its labels pinned as marks.) rev counts the draft's writes, so a tab can
// tell that another tab wrote after it last read.
let work = null;
let fill = null; // fillLabels' answer for the marks now: labels, their sources, the cut ones
// Undo and redo: snapshots of {marks, unsure, index} before each change. Nudges of one frame in
// a row (keys, one drag) are one step.
let undoStack = [];
let redoStack = [];
let lastChange = null;
// Playing the roll-out (Space): a timer that moves on one frame at a time.
const SPEEDS = [4, 6, 8, 10, 12, 15, 20]; // frames per second
let speedIndex = 3;
let playTimer = null;
// When the reservation ends, on performance.now()'s monotonic clock: learnt from the server's
// answers (expires_at against the server's own Date), null until the server has said.
let leaseDeadline = null;
let renewalsOver = false;
let renewError = ""; // why the last renewal could not reach the server, until one does
let lastExpiryCheck = -Infinity;
let images = [];
let pollTimer = null;
let renewTimer = null;
let expiryTimer = null;
let submitting = false;

function show(section) {
  for (const s of [ui.workspace, ui.noWork, ui.expired, ui.done, ui.released]) s.hidden = s !== section;
  $("return-confirm").hidden = true;
}

// --- draft ------------------------------------------------------------------------------------

function validDraft(draft) {
  return Boolean(
    draft && draft.assignment && Array.isArray(draft.labels) && Array.isArray(draft.done) &&
      draft.labels.length === draft.assignment.frames.length &&
      (draft.marks === undefined || (Array.isArray(draft.marks) && draft.marks.length === draft.labels.length)),
  );
}

// A draft from before marks (every frame the person moved past was pinned to its label) gets
// those as marks; either way the labels are filled in afresh from the marks.
function normalised(draft) {
  const n = draft.assignment.frames.length;
  const marks = Array.isArray(draft.marks)
    ? draft.marks
    : draft.labels.map((l, i) => (draft.done[i] && l ? { kind: "set", value: l } : null));
  const unsure = Array.isArray(draft.unsure) && draft.unsure.length === n ? draft.unsure : new Array(n).fill(false);
  const mode = MODES.includes(draft.mode) ? draft.mode : "carry";
  return { ...draft, marks, unsure, mode };
}

function readJson(key) {
  try {
    const raw = localStorage.getItem(key);
    return raw ? JSON.parse(raw) : null;
  } catch (err) {
    return null;
  }
}

// Write the draft, unless another tab has written a newer one since this tab read it: then take
// that one instead (its labels were given later than this tab's view of them). Returns whether
// this tab's draft was written.
function saveDraft() {
  if (!work) return false;
  const stored = readJson(DRAFT_KEY);
  if (validDraft(stored)) {
    if (stored.assignment.assignment_id !== work.assignment.assignment_id || (stored.rev || 0) !== (work.rev || 0)) {
      adoptDraft(stored);
      return false;
    }
  } else if (work.rev) {
    const closed = readJson(CLOSED_KEY);
    if (closed && closed.assignment_id === work.assignment.assignment_id) {
      closedElsewhere(closed);
      return false;
    }
  }
  const rev = (work.rev || 0) + 1;
  try {
    localStorage.setItem(DRAFT_KEY, JSON.stringify({ ...work, rev, savedAt: new Date().toISOString() }));
    work.rev = rev; // only once written: a failed write must not look newer than what is stored
    ui.draftNote.textContent = `Draft saved in this browser at ${new Date().toLocaleTimeString()}.`;
  } catch (err) {
    ui.draftNote.textContent = `Could not save a draft in this browser (${err.message}).`;
  }
  return true;
}

function loadDraft() {
  const draft = readJson(DRAFT_KEY);
  if (validDraft(draft)) return normalised(draft);
  if (localStorage.getItem(DRAFT_KEY) !== null) {
    console.warn("discarding an unreadable draft");
    localStorage.removeItem(DRAFT_KEY);
  }
  return null;
}

// The draft is finished with (submitted, or the server said it expired): tell the other tabs why,
// then remove it.
function dropDraft(reason, text) {
  try {
    localStorage.setItem(CLOSED_KEY, JSON.stringify({ assignment_id: work && work.assignment.assignment_id, reason, text }));
  } catch (err) {
    // Nothing to tell other tabs with; they find the draft gone.
  }
  localStorage.removeItem(DRAFT_KEY);
}

// --- other tabs -----------------------------------------------------------------------------------

// Another tab of this browser wrote the draft: show its labels here (this tab's own frame stays
// on screen), and say so, rather than let a later key press here write over them.
function adoptDraft(stored) {
  const same = work && stored.assignment.assignment_id === work.assignment.assignment_id;
  if (!same) {
    start(normalised(stored), true, { save: false });
    setMessage(ui.status, `Another tab of this browser took roll-out ${stored.assignment.rollout_id}; this tab shows it too.`, "warn");
    return;
  }
  const index = Math.min(work.index || 0, stored.labels.length - 1);
  stopPlaying();
  work = { ...normalised(stored), index };
  undoStack = [];
  redoStack = [];
  refill();
  showFrame(index, { save: false });
  setMessage(ui.status, "Labels were changed in another tab of this browser; this tab now shows them.", "warn");
}

function closedElsewhere(closed) {
  if (!work || closed.assignment_id !== work.assignment.assignment_id) return;
  const a = work.assignment;
  stopPlaying();
  stopLeaseTimers();
  work = null;
  if (closed.reason === "expired") {
    $("expired-text").textContent = closed.text;
    show(ui.expired);
  } else if (closed.reason === "released") {
    $("released-text").textContent = `In another tab of this browser: ${closed.text}`;
    show(ui.released);
  } else {
    $("done-text").textContent = `In another tab of this browser: ${closed.text || `submitted roll-out ${a.rollout_id}.`}`;
    show(ui.done);
  }
  setMessage(ui.status, "");
}

function onStorage(e) {
  if (e.key !== DRAFT_KEY) return;
  const stored = readJson(DRAFT_KEY);
  if (validDraft(stored)) {
    if (!work || stored.assignment.assignment_id !== work.assignment.assignment_id || (stored.rev || 0) !== (work.rev || 0)) {
      adoptDraft(stored);
    }
  } else if (work && e.newValue === null) {
    const closed = readJson(CLOSED_KEY);
    if (closed) closedElsewhere(closed);
  }
}

// --- getting work -------------------------------------------------------------------------------

async function requestWork() {
  clearTimeout(pollTimer);
  try {
    const { status, data, serverTime } = await api("POST", LEASE_PATH, undefined, { expect: [204, 409] });
    if (status === 409 && MARKET && /submitted already/.test(detailText(data && data.detail))) {
      // This session's roll-out was submitted already (in another tab): hand it back.
      await handBack({ auto: false });
      return;
    }
    if (status === 409) throw new ApiError(409, data && data.detail);
    if (status === 204) {
      show(ui.noWork);
      setMessage(ui.status, "");
      $("last-checked").textContent = new Date().toLocaleTimeString();
      pollTimer = setTimeout(requestWork, POLL_MS);
      return;
    }
    learnDeadline(data.expires_at, serverTime);
    if (MARKET) {
      // The session's lease first (so it is bound to this session), then its draft if any.
      const draft = loadDraft();
      if (draft && draft.assignment.assignment_id === data.assignment_id) {
        start(draft, true);
        return;
      }
    }
    const n = data.frames.length;
    start(
      {
        assignment: data,
        marks: new Array(n).fill(null),
        unsure: new Array(n).fill(false),
        mode: "carry",
        labels: new Array(n).fill(null),
        done: new Array(n).fill(false),
        index: 0,
        rev: 0,
      },
      false,
    );
    if (data.resumed) {
      // Reserved for this person earlier, elsewhere: the same roll-out again, not a second one.
      setMessage(
        ui.status,
        `Roll-out ${data.rollout_id} was already reserved for you (in another browser or on another device), so here it is again. ` +
          "Labels given there are not here; whichever copy is submitted first counts.",
        "warn",
      );
    }
  } catch (err) {
    // A network hiccup or a server error: say so, and keep trying.
    setMessage(ui.status, `Could not get work: ${err.message}. Trying again shortly.`, "error");
    pollTimer = setTimeout(requestWork, POLL_MS);
  }
}

function start(state, resumed, { save = true } = {}) {
  const sameLease = work && work.assignment.assignment_id === state.assignment.assignment_id;
  stopPlaying();
  work = state;
  undoStack = [];
  redoStack = [];
  lastChange = null;
  refill();
  if (!sameLease && resumed) leaseDeadline = null; // until the server says again
  const frames = work.assignment.frames;
  images = frames.map((f) => {
    const img = new Image();
    img.decoding = "async";
    img.alt = "";
    img.src = f.image_url;
    return img;
  });
  ui.scrub.max = String(frames.length - 1);
  show(ui.workspace);
  overlay.enabled = true;
  controls.setEnabled(true);
  setMessage(
    ui.status,
    resumed
      ? `Resumed your draft of roll-out ${work.assignment.rollout_id}: ${work.done.filter(Boolean).length} of ${frames.length} frames labelled.`
      : `Roll-out ${work.assignment.rollout_id} of run ${work.assignment.run_id}: ${frames.length} frames` +
          (work.assignment.context_frames
            ? ` to label, of its ${work.assignment.context_frames.length}.`
            : "."),
    resumed ? "ok" : "",
  );
  startContext(work.assignment);
  showFrame(Math.min(work.index || 0, frames.length - 1), { save });
  startLeaseTimers();
  ui.canvas.focus();
}

// --- the roll-out around the frames to label (a run labelled per state) -------------------------
// An assignment may hold some of its roll-out's frames (the others went to another tier, or need
// no label); `context_frames` is the whole roll-out, shown beside them to see, not to label.

function startContext(assignment) {
  const box = $("rollout-context");
  const context = assignment.context_frames;
  box.hidden = !context;
  if (!context) return;
  const yours = context.filter((f) => f.to_label).length;
  $("context-summary").textContent = `The whole roll-out: you label ${yours} of its ${context.length} frames`;
  const scrub = $("context-scrub");
  scrub.max = String(context.length - 1);
  scrub.oninput = () => showContextFrame(Number(scrub.value));
}

function showContextFrame(j) {
  const context = work.assignment.context_frames;
  const f = context[j];
  const scrub = $("context-scrub");
  scrub.value = String(j);
  scrub.setAttribute("aria-valuetext", `frame t = ${f.t}`);
  const img = $("context-image");
  img.src = f.image_url;
  img.alt = `Frame t = ${f.t} of the roll-out`;
  $("context-frame").textContent = `Frame t = ${f.t} of ${context.length}: ${f.to_label ? "one of yours to label" : "not yours to label"}.`;
  $("context-frame").dataset.toLabel = String(f.to_label);
}

// --- frames -----------------------------------------------------------------------------------

function policyCorrection(frame) {
  const pc = frame.policy_control;
  return [pc[0], pc[1], pc[3]];
}

// A correction [rotation, extension, turntable] held inside frame i's own bounds.
function clampAt(i, [dr, de, dt]) {
  const s = work.assignment.frames[i].state;
  const g = overlay.geom;
  if (dt === undefined) dt = work.assignment.frames[i].policy_control[3];
  return [g.clamp(0, s.rotation, dr), g.clamp(1, s.extension, de), g.clamp(3, s.turntable, dt)];
}

// Every frame's action from the marks (timeline.js).
function refill() {
  fill = fillLabels(work.marks, work.assignment.frames.map(policyCorrection), clampAt, work.mode);
  work.labels = fill.labels.map((l) => [...l]);
}

function showFrame(i, { save = true } = {}) {
  const frames = work.assignment.frames;
  work.index = i;
  const frame = frames[i];
  overlay.show({
    image: images[i],
    state: frame.state,
    policyControl: frame.policy_control,
    correction: work.labels[i],
  });
  controls.update(overlay.correction);
  showFrameStatus();
  ui.scrub.value = String(i);
  ui.scrub.setAttribute("aria-valuetext", `frame ${i + 1} of ${frames.length}`);
  if (work.assignment.context_frames) {
    // The whole roll-out's viewer follows: at this frame, among the ones around it.
    const j = work.assignment.context_frames.findIndex((f) => f.frame_id === frame.frame_id);
    if (j >= 0) showContextFrame(j);
  }
  $("prev").disabled = i === 0;
  updateProgress();
  if (save) saveDraft();
}

// The counter, and what this frame's action is: the person's, carried, blended or the robot's.
function showFrameStatus() {
  const i = work.index;
  const n = work.assignment.frames.length;
  ui.counter.textContent = `Frame ${i + 1} of ${n}${work.done[i] ? " ✓" : ""}`;
  const words = {
    set: "yours, set on this frame",
    accept: "the robot's own action (accepted from here)",
    robot: "the robot's own action",
    carry: "yours, carried over from an earlier frame",
    blend: "blended between your marks before and after",
  };
  let text = `Action: ${words[fill.source[i]]}`;
  if (fill.clamped[i]) text += ", cut to this frame's bounds";
  if (work.unsure[i]) text += ". Marked “I can't tell”.";
  ui.source.textContent = text;
  ui.unsure.setAttribute("aria-pressed", String(Boolean(work.unsure[i])));
  ui.mode.textContent = work.mode === "blend" ? "Between marks: blend" : "Between marks: carry";
  ui.mode.setAttribute("aria-pressed", String(work.mode === "blend"));
  drawTimeline();
  showCue();
}

// The action of this step, readable: extension in millimetres and rotation in degrees, each a
// bar across its per-step bound with what this frame's limits allow and the robot's own action.
function showCue() {
  const g = overlay.geom;
  const rows = [
    ["extension", 1, overlay.correction[1], 1000, "mm"],
    ["rotation", 0, overlay.correction[0], 180 / Math.PI, "°"],
  ];
  for (const [name, index, value, scale, unit] of rows) {
    const row = document.querySelector(`[data-cue=${name}]`);
    const b = g.bounds[index];
    const at = (v) => `${(((v + b) / (2 * b)) * 100).toFixed(2)}%`;
    const [lo, hi] = g.range(index, overlay.state[world.control_names[index]]);
    const shown = value * scale;
    row.querySelector("[data-cue-value]").textContent =
      `${shown >= 0 ? "+" : "−"}${Math.abs(shown).toFixed(1)}${unit === "°" ? "°" : " mm"}`;
    const allowed = row.querySelector(".cue-allowed");
    allowed.style.left = at(lo);
    allowed.style.width = `${((hi - lo) / (2 * b)) * 100}%`;
    row.querySelector(".cue-zero").style.left = at(0);
    const set = row.querySelector(".cue-set");
    set.style.left = at(Math.min(0, value));
    set.style.width = `${(Math.abs(value) / (2 * b)) * 100}%`;
    row.querySelector(".cue-robot").style.left = at(overlay.policyControl[index]);
  }
}

// The roll-out at a glance: one cell per frame (seen or not, the person's marks, the frame shown).
function drawTimeline() {
  const c = ui.timeline;
  const n = work.assignment.frames.length;
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(c.clientWidth * dpr));
  const h = Math.max(1, Math.round(c.clientHeight * dpr));
  if (c.width !== w || c.height !== h) {
    c.width = w;
    c.height = h;
  }
  const ctx = c.getContext("2d");
  ctx.clearRect(0, 0, w, h);
  const cell = w / n;
  for (let i = 0; i < n; i += 1) {
    const x = i * cell;
    ctx.fillStyle = work.done[i] ? "#c9d6ea" : "#eef1f6";
    ctx.fillRect(x, 0, Math.max(1, cell - (cell > 3 ? 1 : 0)), h);
    const src = fill.source[i];
    if (src === "carry" || src === "blend") {
      ctx.fillStyle = "rgba(232, 62, 140, 0.35)";
      ctx.fillRect(x, h * 0.55, cell, h * 0.45);
    }
    const m = work.marks[i];
    if (m) {
      ctx.fillStyle = m.kind === "set" ? "#e83e8c" : "#1e7d3c";
      ctx.fillRect(x, h * 0.3, Math.max(2, cell * 0.6), h * 0.7);
    }
    if (fill.clamped[i]) {
      ctx.fillStyle = "#e0a800";
      ctx.fillRect(x, 0, cell, h * 0.25);
    }
    if (work.unsure[i]) {
      ctx.fillStyle = "#9a5b00";
      ctx.fillRect(x, 0, cell, h * 0.5);
    }
  }
  ctx.strokeStyle = "#1d2330";
  ctx.lineWidth = Math.max(2, dpr * 2);
  ctx.strokeRect(work.index * cell + 1, 1, Math.max(2, cell - 2), h - 2);
  const sets = work.marks.filter((m) => m && m.kind === "set").length;
  const accepts = work.marks.filter((m) => m && m.kind === "accept").length;
  const unsure = work.unsure.filter(Boolean).length;
  ui.marksText.textContent =
    `${sets} action${sets === 1 ? "" : "s"} set, ${accepts} “robot is right”` +
    `${unsure ? `, ${unsure} “can't tell”` : ""}`;
}

// What the status line said about the roll-out as it was (resumed with k labelled, an earlier
// warning) is stale once the person moves on: the counter and the progress bar say what is true.
function clearNotice() {
  setMessage(ui.status, "");
}

function updateProgress() {
  const n = work.assignment.frames.length;
  const k = work.done.filter(Boolean).length;
  ui.progress.max = n;
  ui.progress.value = k;
  ui.progressText.textContent = `${k} of ${n}`;
  ui.submit.disabled = submitting || k < n;
  ui.submit.textContent = k < n ? `Submit all labels (${n - k} to go)` : "Submit all labels";
}

// --- marks and undo -----------------------------------------------------------------------------

function snapshot() {
  return { marks: work.marks.map((m) => (m ? { ...m } : null)), unsure: [...work.unsure], index: work.index };
}

// Remember the state before a change; `tag` names changes that are one step with the one before
// (nudges of the same frame).
function remember(tag = null) {
  if (tag && tag === lastChange) return;
  undoStack.push(snapshot());
  if (undoStack.length > 500) undoStack.shift();
  redoStack = [];
  lastChange = tag;
}

function restore(from, to) {
  if (!work || !from.length) return;
  stopPlaying();
  to.push(snapshot());
  const s = from.pop();
  work.marks = s.marks;
  work.unsure = s.unsure;
  lastChange = null;
  refill();
  showFrame(Math.min(s.index, work.assignment.frames.length - 1));
}

function undo() {
  if (!undoStack.length) {
    setMessage(ui.status, "Nothing to undo.", "");
    return;
  }
  restore(undoStack, redoStack);
  setMessage(ui.status, `Undone (frame ${work.index + 1}).`, "");
}

function redo() {
  if (!redoStack.length) return;
  restore(redoStack, undoStack);
  setMessage(ui.status, `Redone (frame ${work.index + 1}).`, "");
}

// The person corrected this frame (a key, a drag, a slider): a "set" mark here; the frames after
// it up to the next mark follow.
function corrected(c, source) {
  if (!work) return;
  const i = work.index;
  remember(`${source === "drag" ? "drag" : "nudge"}:${i}`);
  work.marks[i] = { kind: "set", value: [...c] };
  refill();
  controls.update(overlay.correction);
  showFrameStatus();
  saveDraft();
}

// "The robot's own action is right from this frame on."
function accept() {
  if (!work) return;
  stopPlaying();
  clearNotice();
  remember();
  work.marks[work.index] = { kind: "accept" };
  work.done[work.index] = true; // judged: the robot is right here
  refill();
  showFrame(work.index);
}

function toggleUnsure() {
  if (!work) return;
  stopPlaying();
  remember();
  work.unsure[work.index] = !work.unsure[work.index];
  work.done[work.index] = true; // looked at, even if it could not be told
  setMessage(
    ui.status,
    work.unsure[work.index]
      ? `Frame ${work.index + 1}: “I can't tell”. It is sent as such: not used for training, not paid as a label.`
      : `Frame ${work.index + 1}: no longer marked “I can't tell”.`,
    "",
  );
  showFrame(work.index);
}

function toggleMode() {
  if (!work) return;
  remember();
  work.mode = work.mode === "blend" ? "carry" : "blend";
  refill();
  showFrame(work.index);
  setMessage(
    ui.status,
    work.mode === "blend"
      ? "Frames between two actions you set now blend from one to the next."
      : "Frames after an action you set now keep it until your next mark.",
    "",
  );
}

// The zoomed view (overlay.js), remembered in this browser.
const ZOOM_KEY = "ladder.label-zoom.v1";

function toggleZoom() {
  setZoom(!overlay.zoom);
}

function setZoom(on) {
  overlay.setZoom(on);
  const button = $("zoom");
  button.setAttribute("aria-pressed", String(on));
  button.textContent = on ? "Whole frame" : "Zoom on the arm";
  try {
    localStorage.setItem(ZOOM_KEY, on ? "1" : "0");
  } catch (err) {
    // Not remembered: it is only a preference.
  }
}

// --- moving through the roll-out ----------------------------------------------------------------

function next() {
  if (!work) return;
  stopPlaying();
  const n = work.assignment.frames.length;
  clearNotice();
  lastChange = null;
  // Enter pins this frame's action as shown (the next frame starts from it, as the paper's page).
  if (!work.marks[work.index]) {
    work.marks[work.index] = { kind: "set", value: [...work.labels[work.index]] };
    refill();
  }
  work.done[work.index] = true;
  if (work.index < n - 1) {
    showFrame(work.index + 1);
  } else {
    showFrame(work.index);
    finishedOrMissing();
  }
}

// At the end: the first frame not yet seen, or the submit button. Playing to the end does not
// move the focus there (a Space meant to pause would press Submit): Enter does.
function finishedOrMissing({ focusSubmit = true } = {}) {
  const missing = work.done.indexOf(false);
  if (missing >= 0) {
    setMessage(ui.status, `Frame ${missing + 1} is not labelled yet.`, "warn");
    showFrame(missing);
  } else {
    if (focusSubmit) {
      setMessage(ui.status, "Every frame is labelled. Check any frame with the slider, then submit.", "ok");
      ui.submit.focus();
    } else {
      setMessage(ui.status, "Every frame is labelled. Press Enter to go to Submit (or check any frame first).", "ok");
    }
  }
}

function previous() {
  if (!work || work.index === 0) return;
  stopPlaying();
  clearNotice();
  lastChange = null;
  showFrame(work.index - 1);
}

// One frame back or on, without pinning anything (after stopping a little late); a frame
// stepped past counts as seen, as one played past does.
function step(delta) {
  if (!work) return;
  stopPlaying();
  lastChange = null;
  const j = work.index + delta;
  if (j < 0 || j >= work.assignment.frames.length) return;
  clearNotice();
  if (delta > 0) work.done[work.index] = true;
  showFrame(j);
}

function jumpToAttention() {
  if (!work) return;
  stopPlaying();
  lastChange = null;
  work.done[work.index] = true; // the frame on screen has been seen
  const j = nextAttention(work.index, work.done, fill, work.unsure);
  if (j < 0) {
    setMessage(ui.status, "No frame needs attention: every frame is labelled. Submit when you are happy.", "ok");
    ui.submit.focus();
    return;
  }
  setMessage(ui.status, `Frame ${j + 1}: ${attentionReason(j, work.done, fill, work.unsure)}.`, "");
  showFrame(j);
}

function playing() {
  return playTimer !== null;
}

function showPlayState() {
  ui.play.textContent = playing() ? "❚❚ Pause" : "▶ Play";
  ui.play.setAttribute("aria-pressed", String(playing()));
  ui.speed.textContent = `${SPEEDS[speedIndex]} frames/s`;
}

// Play from the frame shown: each frame played past counts as seen with its filled-in action.
function play() {
  if (!work || playing()) return;
  const n = work.assignment.frames.length;
  clearNotice();
  lastChange = null;
  if (work.index >= n - 1) {
    work.done[work.index] = true;
    showFrame(work.index);
    finishedOrMissing({ focusSubmit: false });
    return;
  }
  const tick = () => {
    if (!work) return stopPlaying();
    work.done[work.index] = true;
    if (work.index >= n - 1) {
      stopPlaying();
      showFrame(work.index);
      finishedOrMissing({ focusSubmit: false });
      return;
    }
    showFrame(work.index + 1, { save: false });
  };
  playTimer = setInterval(tick, 1000 / SPEEDS[speedIndex]);
  showPlayState();
}

function stopPlaying() {
  if (!playing()) return;
  clearInterval(playTimer);
  playTimer = null;
  showPlayState();
  if (work) saveDraft();
}

function togglePlay() {
  if (playing()) stopPlaying();
  else play();
}

function changeSpeed(delta) {
  speedIndex = Math.max(0, Math.min(SPEEDS.length - 1, speedIndex + delta));
  if (playing()) {
    stopPlaying();
    play();
  }
  showPlayState();
}

// --- lease --------------------------------------------------------------------------------------

// The server's answer carried expires_at and the server's own time: the time left is their
// difference, counted down on the monotonic clock (this computer's clock may be hours off).
function learnDeadline(expiresAt, serverTime) {
  const end = Date.parse(expiresAt);
  if (Number.isFinite(end) && Number.isFinite(serverTime)) leaseDeadline = performance.now() + (end - serverTime);
}

function leaseLeftMs() {
  return leaseDeadline === null ? null : leaseDeadline - performance.now();
}

function formatLeft(ms) {
  const s = Math.max(0, Math.round(ms / 1000));
  return s >= 120 ? `${Math.round(s / 60)} min` : `${s} s`;
}

function stopLeaseTimers() {
  clearInterval(renewTimer);
  clearInterval(expiryTimer);
}

function startLeaseTimers() {
  stopLeaseTimers();
  renewalsOver = false;
  showLease();
  renewLease();
  renewTimer = setInterval(renewLease, RENEW_MS);
  expiryTimer = setInterval(expiryTick, 1000);
}

// Once a second: the time left, and at its end a question to the server, which alone decides
// whether the reservation has expired (the draft is never dropped on this page's own reckoning).
function expiryTick() {
  if (!work) return;
  showLease();
  const left = leaseLeftMs();
  if (left !== null && left <= 0 && performance.now() - lastExpiryCheck > 5000) {
    lastExpiryCheck = performance.now();
    renewLease();
  }
}

function showCountdown(left) {
  const c = ui.countdown;
  if (left === null) {
    c.textContent = "";
    c.className = "countdown";
    return;
  }
  const s = Math.max(0, Math.ceil(left / 1000));
  const text = `${Math.floor(s / 60)}:${String(s % 60).padStart(2, "0")}`;
  c.textContent = text;
  c.setAttribute("aria-label", `time left on your reservation: ${text}`);
  c.className = `countdown${s <= 300 ? " soon" : ""}`;
}

// The countdown (mm:ss by the server's clock, as last learnt) and a sentence about the lease.
function showLease() {
  const left = leaseLeftMs();
  ui.lease.className = "lease";
  showCountdown(left);
  if (renewError) {
    const time = left === null ? "" : ` It is reserved for another ${formatLeft(left)} by the server's clock as last seen.`;
    ui.leaseText.textContent = `Could not reach the server to renew the reservation (${renewError}); retrying. Your draft is kept.${time}`;
    ui.lease.className = "lease message warn";
    return;
  }
  if (left === null) {
    ui.leaseText.textContent = "Checking your reservation with the server…";
  } else if (renewalsOver) {
    ui.leaseText.textContent = `This roll-out cannot be reserved any longer: submit within ${formatLeft(left)}.`;
    ui.lease.className = "lease message warn";
  } else if (left > 0) {
    ui.leaseText.textContent = `Reserved for you for another ${formatLeft(left)}; renewed while this page is open.`;
  } else {
    ui.leaseText.textContent = "Your reservation's time is up by the server's clock; checking with the server. Your draft is kept.";
  }
}

async function renewLease() {
  if (!work) return;
  const id = work.assignment.assignment_id;
  try {
    const { status, data, serverTime } = await api("POST", `/assignments/${encodeURIComponent(id)}/renew`, undefined, {
      expect: [404, 409],
    });
    if (!work || work.assignment.assignment_id !== id) return;
    renewError = "";
    if (status === 200) {
      work.assignment.expires_at = data.expires_at;
      learnDeadline(data.expires_at, serverTime);
      showLease();
    } else if (status === 409 && /longest a lease is renewed/.test(detailText(data && data.detail))) {
      // Held as long as a roll-out may be: no more renewals, but the time left is still usable.
      clearInterval(renewTimer);
      renewalsOver = true;
      showLease();
    } else {
      leaseExpired();
    }
  } catch (err) {
    // Offline for a moment: the draft is safe; the next renewal tries again.
    renewError = err.message;
    showLease();
  }
}

// The server said this reservation is over (a refused renewal or submit).
function leaseExpired() {
  if (!work) return;
  const a = work.assignment;
  stopPlaying();
  stopLeaseTimers();
  overlay.enabled = false;
  controls.setEnabled(false);
  const text =
    `Your reservation of roll-out ${a.rollout_id} expired, so its labels can no longer be submitted. ` +
    "The roll-out has gone back to the queue; take a new one to go on labelling.";
  $("expired-text").textContent = text;
  dropDraft("expired", text);
  work = null;
  setMessage(ui.status, "");
  show(ui.expired);
  $("new-work").focus();
}

// --- returning a roll-out -----------------------------------------------------------------------

// Ask first when labels would be dropped (inline, not a dialog: no work is lost by a slip).
function askRelease() {
  if (!work || submitting) return;
  const k = work.done.filter(Boolean).length;
  if (k === 0) {
    release();
    return;
  }
  $("return-question").textContent =
    `Return roll-out ${work.assignment.rollout_id} to the queue? ` +
    `The ${k} frame${k === 1 ? "" : "s"} you labelled will be dropped, and someone else may take it.`;
  $("return-confirm").hidden = false;
  $("return-no").focus();
}

function keepLabelling() {
  $("return-confirm").hidden = true;
  ui.canvas.focus();
}

async function release() {
  if (!work || submitting) return;
  $("return-confirm").hidden = true;
  const a = work.assignment;
  try {
    const { status, data } = await api("POST", `/assignments/${encodeURIComponent(a.assignment_id)}/release`, undefined, {
      expect: [404, 409],
    });
    if (status === 409) {
      setMessage(ui.status, `Could not return it: ${detailText(data && data.detail)}`, "error");
      return;
    }
  } catch (err) {
    setMessage(ui.status, `Could not return it: ${err.message}. Your draft is kept; try again.`, "error");
    return;
  }
  if (!work || work.assignment.assignment_id !== a.assignment_id) return;
  stopPlaying();
  stopLeaseTimers();
  overlay.enabled = false;
  controls.setEnabled(false);
  const text = `You returned roll-out ${a.rollout_id}: it has gone back to the queue, and nothing was charged.`;
  dropDraft("released", text);
  work = null;
  $("released-text").textContent = text;
  setMessage(ui.status, "");
  show(ui.released);
  $("after-release").focus();
}

// --- submit -------------------------------------------------------------------------------------

async function submit() {
  if (!work || submitting) return;
  const frames = work.assignment.frames;
  if (work.done.some((d) => !d)) {
    setMessage(ui.status, "Label every frame before submitting.", "warn");
    return;
  }
  stopPlaying();
  submitting = true;
  updateProgress();
  // The person's rotation, extension and turntable; the gripper is the policy's own.
  // A frame marked "I can't tell" still sends its filled-in action, flagged: the server records
  // it as unsure, and neither stores nor pays it as a label.
  const labels = frames.map((f, i) => {
    const [dr, de, dt = f.policy_control[3]] = work.labels[i];
    const label = { frame_id: f.frame_id, control: [dr, de, f.policy_control[2], dt] };
    if (work.unsure[i]) label.unsure = true;
    return label;
  });
  try {
    const { status, data } = await api("POST", `/assignments/${encodeURIComponent(work.assignment.assignment_id)}/labels`, { labels }, {
      expect: [409, 422],
    });
    if (status === 409) {
      const detail = detailText(data && data.detail);
      // Expired: say so plainly. Anything else (another tab submitted different labels first)
      // is the server's own words.
      if (/expired/.test(detail)) leaseExpired();
      else setMessage(ui.status, `The server refused these labels: ${detail}`, "error");
      return;
    }
    if (status === 422) {
      setMessage(ui.status, `The server refused these labels: ${detailText(data && data.detail)}`, "error");
      return;
    }
    stopLeaseTimers();
    const a = work.assignment;
    // Every frame shown was labelled; data.labels counts only those stored as labels (frames
    // mixed in to measure quality are not), so the person is told the frames they labelled.
    const unsure = work.unsure.filter(Boolean).length;
    const text =
      `Submitted your labels for all ${frames.length} frames of roll-out ${a.rollout_id} (cost ${Number(data.cost).toFixed(3)})` +
      (unsure ? `; ${unsure} marked “I can't tell”, not paid as labels.` : ".");
    dropDraft("submitted", text);
    work = null;
    $("done-text").textContent = text;
    setMessage(ui.status, "Labels submitted.", "ok");
    show(ui.done);
    if (MARKET) {
      await handBack({ auto: true });
      return;
    }
    $("next-rollout").focus();
  } catch (err) {
    setMessage(ui.status, `Submitting failed: ${err instanceof ApiError ? err.message : err}. Your draft is kept; try again.`, "error");
  } finally {
    submitting = false;
    if (work) updateProgress();
  }
}

// --- back to the marketplace --------------------------------------------------------------------

// The labels are in: close the marketplace session and hand the work back: MTurk's form posted
// to its externalSubmit (with the fields the server gives), or Prolific's completion URL. `auto`:
// right after submitting (a reload of a finished session waits for the worker's click).
async function handBack({ auto }) {
  stopLeaseTimers();
  show(ui.done);
  try {
    const { data } = await api("POST", `/marketplace/sessions/${encodeURIComponent(MARKET.session)}/complete`);
    if (!$("done-text").textContent) $("done-text").textContent = `Your ${data.labels} labels are in.`;
    if (data.marketplace === "mturk") {
      const form = $("marketplace-form");
      for (const [name, value] of Object.entries(data.fields)) {
        let input = form.elements.namedItem(name);
        if (!input) {
          input = document.createElement("input");
          input.type = "hidden";
          input.name = name;
          form.prepend(input);
        }
        input.value = value;
      }
      form.hidden = false;
      setMessage(ui.status, auto ? "Labels submitted. Sending your work to MTurk…" : "Your labels are in: submit the HIT to MTurk.", "ok");
      if (auto) form.requestSubmit();
      else $("marketplace-submit").focus();
    } else {
      const link = $("marketplace-return-link");
      link.href = data.redirect;
      $("marketplace-return").hidden = false;
      setMessage(ui.status, "Labels submitted. Taking you back to Prolific…", "ok");
      if (auto) window.location.assign(data.redirect);
      else link.focus();
    }
  } catch (err) {
    setMessage(ui.status, `Your labels are saved, but could not be handed back: ${err.message}. Reload this page to try again.`, "error");
  }
}

// --- wiring -------------------------------------------------------------------------------------

// The page's keys beyond the action controls' own (controls.js): see the list on the page.
const PAGE_KEYS = {
  " ": togglePlay,
  ",": () => step(-1),
  ".": () => step(1),
  "<": () => step(-1),
  ">": () => step(1),
  "0": accept,
  n: jumpToAttention,
  x: toggleUnsure,
  i: toggleMode,
  v: toggleZoom,
  z: undo,
  "-": () => changeSpeed(-1),
  "+": () => changeSpeed(1),
  "=": () => changeSpeed(1),
};

function onKey(e) {
  if (!work || keyBelongsToFocus(e) || e.altKey) return;
  const key = e.key.length === 1 ? e.key.toLowerCase() : e.key;
  if (e.ctrlKey || e.metaKey) {
    // Ctrl+Z / Cmd+Z undo, with Shift (or Ctrl+Y) redo; every other chord is the browser's.
    if (key === "z" || key === "y") {
      e.preventDefault();
      if (key === "y" || e.shiftKey) redo();
      else undo();
    }
    return;
  }
  if (e.key === "Enter") {
    e.preventDefault();
    if (e.shiftKey) previous();
    else next();
    return;
  }
  if (key === "z" && e.shiftKey) {
    e.preventDefault();
    redo();
    return;
  }
  const action = PAGE_KEYS[key];
  if (action) {
    e.preventDefault();
    action();
    return;
  }
  // A correction while playing stops there first: the key applies to the frame on screen.
  if (playing() && controls.isCorrectionKey(e)) stopPlaying();
  if (controls.handleKey(e)) e.preventDefault();
}

async function main() {
  try {
    world = (await api("GET", "/world")).data;
  } catch (err) {
    setMessage(ui.status, `Could not load the robot's geometry: ${err.message}`, "error");
    return;
  }
  overlay = new ArmOverlay(ui.canvas, world, {
    onChange: (c, source) => corrected(c, source),
  });
  // A new drag is a new step to undo, and stops the playing.
  ui.canvas.addEventListener("pointerdown", () => {
    lastChange = null;
    stopPlaying();
  });
  ui.timeline.addEventListener("click", (e) => {
    if (!work) return;
    const rect = ui.timeline.getBoundingClientRect();
    const n = work.assignment.frames.length;
    const j = Math.min(n - 1, Math.max(0, Math.floor(((e.clientX - rect.left) / rect.width) * n)));
    stopPlaying();
    clearNotice();
    showFrame(j);
  });
  controls = new CorrectionControls($("controls"), overlay, world);
  for (const el of document.querySelectorAll("#cue [data-bound]")) {
    el.textContent = document.querySelector(`#controls [data-bound=${el.dataset.bound}]`).textContent;
  }
  $("next").addEventListener("click", next);
  $("prev").addEventListener("click", previous);
  ui.scrub.addEventListener("input", () => {
    if (!work) return;
    stopPlaying();
    clearNotice();
    showFrame(Number(ui.scrub.value));
  });
  ui.submit.addEventListener("click", submit);
  ui.play.addEventListener("click", togglePlay);
  $("slower").addEventListener("click", () => changeSpeed(-1));
  $("faster").addEventListener("click", () => changeSpeed(1));
  $("accept").addEventListener("click", accept);
  $("attention").addEventListener("click", jumpToAttention);
  $("undo").addEventListener("click", undo);
  $("redo").addEventListener("click", redo);
  ui.unsure.addEventListener("click", toggleUnsure);
  ui.mode.addEventListener("click", toggleMode);
  $("zoom").addEventListener("click", toggleZoom);
  setZoom(localStorage.getItem(ZOOM_KEY) === "1");
  window.addEventListener("resize", () => work && drawTimeline());
  showPlayState();
  $("new-work").addEventListener("click", requestWork);
  $("next-rollout").addEventListener("click", requestWork);
  $("after-release").addEventListener("click", requestWork);
  $("return").addEventListener("click", askRelease);
  $("return-yes").addEventListener("click", release);
  $("return-no").addEventListener("click", keepLabelling);
  document.addEventListener("keydown", onKey);
  window.addEventListener("storage", onStorage);
  window.ladder = {
    overlay,
    world,
    get work() {
      return work;
    },
    get playing() {
      return playing();
    },
  };

  if (MARKET && MARKET.done) {
    // The session's roll-out is in already (a reload after submitting): only the hand-back.
    $("done-text").textContent = "You have labelled this task's roll-out.";
    await handBack({ auto: false });
    return;
  }
  // A draft is resumed whatever this computer's clock says: the first renewal asks the server
  // whether its reservation still holds.
  const draft = MARKET ? null : loadDraft();
  if (draft) {
    start(draft, true);
    return;
  }
  await requestWork();
}

main();
