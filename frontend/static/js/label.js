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

const app = document.getElementById("label-app");
const $ = (id) => document.getElementById(id);
const POLL_MS = Number(app.dataset.pollMs) || 10000;
const RENEW_MS = Number(app.dataset.renewMs) || 60000;
const USER = document.body.dataset.username || "anonymous";
const DRAFT_KEY = `ladder.label-draft.v1.${USER}`;
// Why the last draft was closed (submitted, expired), for the other tabs that still show it.
const CLOSED_KEY = `ladder.label-closed.v1.${USER}`;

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
  draftNote: $("draft-note"),
  canvas: $("overlay"),
};

let world = null;
let overlay = null;
let controls = null;
// The work in hand: {assignment, labels: [[dRot, dExt, dTurn] | null], done: [bool], index, rev}.
// (A draft saved before the turntable correction has [dRot, dExt]: the turn is the policy's.)
// rev counts the draft's writes, so a tab can tell that another tab wrote after it last read.
let work = null;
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
      draft.labels.length === draft.assignment.frames.length,
  );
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
  if (validDraft(draft)) return draft;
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
    start(stored, true, { save: false });
    setMessage(ui.status, `Another tab of this browser took roll-out ${stored.assignment.rollout_id}; this tab shows it too.`, "warn");
    return;
  }
  const index = Math.min(work.index || 0, stored.labels.length - 1);
  work = { ...stored, index };
  showFrame(index, { save: false });
  setMessage(ui.status, "Labels were changed in another tab of this browser; this tab now shows them.", "warn");
}

function closedElsewhere(closed) {
  if (!work || closed.assignment_id !== work.assignment.assignment_id) return;
  const a = work.assignment;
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
    const { status, data, serverTime } = await api("POST", "/assignments", undefined, { expect: [204] });
    if (status === 204) {
      show(ui.noWork);
      setMessage(ui.status, "");
      $("last-checked").textContent = new Date().toLocaleTimeString();
      pollTimer = setTimeout(requestWork, POLL_MS);
      return;
    }
    learnDeadline(data.expires_at, serverTime);
    start({ assignment: data, labels: data.frames.map(() => null), done: data.frames.map(() => false), index: 0, rev: 0 }, false);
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
  work = state;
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
      : `Roll-out ${work.assignment.rollout_id} of run ${work.assignment.run_id}: ${frames.length} frames.`,
    resumed ? "ok" : "",
  );
  showFrame(Math.min(work.index || 0, frames.length - 1), { save });
  startLeaseTimers();
  ui.canvas.focus();
}

// --- frames -----------------------------------------------------------------------------------

function policyCorrection(frame) {
  const pc = frame.policy_control;
  return [pc[0], pc[1], pc[3]];
}

// A frame's correction: the one given, else the previous frame's (the starting value the paper's
// interface uses), else the policy's own control.
function startingCorrection(i) {
  if (work.labels[i]) return work.labels[i];
  for (let j = i - 1; j >= 0; j -= 1) if (work.labels[j]) return work.labels[j];
  return policyCorrection(work.assignment.frames[i]);
}

function showFrame(i, { save = true } = {}) {
  const frames = work.assignment.frames;
  work.index = i;
  const frame = frames[i];
  overlay.show({
    image: images[i],
    state: frame.state,
    policyControl: frame.policy_control,
    correction: startingCorrection(i),
  });
  // The starting value (clamped to this frame's bounds) is this frame's label until changed.
  work.labels[i] = [...overlay.correction];
  controls.update(overlay.correction);
  ui.counter.textContent = `Frame ${i + 1} of ${frames.length}${work.done[i] ? " ✓" : ""}`;
  ui.scrub.value = String(i);
  ui.scrub.setAttribute("aria-valuetext", `frame ${i + 1} of ${frames.length}`);
  $("prev").disabled = i === 0;
  updateProgress();
  if (save) saveDraft();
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

function next() {
  if (!work) return;
  const n = work.assignment.frames.length;
  clearNotice();
  work.labels[work.index] = [...overlay.correction];
  work.done[work.index] = true;
  if (work.index < n - 1) {
    showFrame(work.index + 1);
  } else {
    showFrame(work.index);
    const missing = work.done.indexOf(false);
    if (missing >= 0) {
      setMessage(ui.status, `Frame ${missing + 1} is not labelled yet.`, "warn");
      showFrame(missing);
    } else {
      setMessage(ui.status, "Every frame is labelled. Check any frame with the slider, then submit.", "ok");
      ui.submit.focus();
    }
  }
}

function previous() {
  if (!work || work.index === 0) return;
  clearNotice();
  showFrame(work.index - 1);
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

function showLease() {
  const left = leaseLeftMs();
  ui.lease.className = "lease";
  if (renewError) {
    const time = left === null ? "" : ` It is reserved for another ${formatLeft(left)} by the server's clock as last seen.`;
    ui.lease.textContent = `Could not reach the server to renew the reservation (${renewError}); retrying. Your draft is kept.${time}`;
    ui.lease.className = "lease message warn";
    return;
  }
  if (left === null) {
    ui.lease.textContent = "Checking your reservation with the server…";
  } else if (renewalsOver) {
    ui.lease.textContent = `This roll-out cannot be reserved any longer: submit within ${formatLeft(left)}.`;
    ui.lease.className = "lease message warn";
  } else if (left > 0) {
    ui.lease.textContent = `Reserved for you for another ${formatLeft(left)}; renewed while this page is open.`;
  } else {
    ui.lease.textContent = "Your reservation's time is up by the server's clock; checking with the server. Your draft is kept.";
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
  submitting = true;
  updateProgress();
  // The person's rotation, extension and turntable; the gripper is the policy's own.
  const labels = frames.map((f, i) => {
    const [dr, de, dt = f.policy_control[3]] = work.labels[i];
    return { frame_id: f.frame_id, control: [dr, de, f.policy_control[2], dt] };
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
    const text = `Submitted your labels for all ${frames.length} frames of roll-out ${a.rollout_id} (cost ${Number(data.cost).toFixed(3)}).`;
    dropDraft("submitted", text);
    work = null;
    $("done-text").textContent = text;
    setMessage(ui.status, "Labels submitted.", "ok");
    show(ui.done);
    $("next-rollout").focus();
  } catch (err) {
    setMessage(ui.status, `Submitting failed: ${err instanceof ApiError ? err.message : err}. Your draft is kept; try again.`, "error");
  } finally {
    submitting = false;
    if (work) updateProgress();
  }
}

// --- wiring -------------------------------------------------------------------------------------

function onKey(e) {
  if (!work || keyBelongsToFocus(e) || e.ctrlKey || e.metaKey || e.altKey) return;
  if (e.key === "Enter") {
    e.preventDefault();
    if (e.shiftKey) previous();
    else next();
    return;
  }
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
    onChange: (c) => {
      if (!work) return;
      work.labels[work.index] = [...c];
      controls.update(c);
      saveDraft();
    },
  });
  controls = new CorrectionControls($("controls"), overlay, world);
  $("next").addEventListener("click", next);
  $("prev").addEventListener("click", previous);
  ui.scrub.addEventListener("input", () => {
    if (!work) return;
    clearNotice();
    showFrame(Number(ui.scrub.value));
  });
  ui.submit.addEventListener("click", submit);
  $("new-work").addEventListener("click", requestWork);
  $("next-rollout").addEventListener("click", requestWork);
  $("after-release").addEventListener("click", requestWork);
  $("return").addEventListener("click", askRelease);
  $("return-yes").addEventListener("click", release);
  $("return-no").addEventListener("click", keepLabelling);
  document.addEventListener("keydown", onKey);
  window.addEventListener("storage", onStorage);
  window.ladder = { overlay, world, get work() { return work; } };

  // A draft is resumed whatever this computer's clock says: the first renewal asks the server
  // whether its reservation still holds.
  const draft = loadDraft();
  if (draft) {
    start(draft, true);
    return;
  }
  await requestWork();
}

main();
