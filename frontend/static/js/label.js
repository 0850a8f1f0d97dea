// The labelling page: lease a roll-out, correct every frame, submit once. The draft (the
// assignment and every correction so far) lives in localStorage, so a reload or a closed tab loses
// nothing; the lease is renewed while the page is open.

import { api, ApiError, detailText, formatTime, setMessage } from "./api.js";
import { CorrectionControls, keyBelongsToFocus } from "./controls.js";
import { ArmOverlay } from "./overlay.js";

const app = document.getElementById("label-app");
const $ = (id) => document.getElementById(id);
const POLL_MS = Number(app.dataset.pollMs) || 10000;
const RENEW_MS = Number(app.dataset.renewMs) || 60000;
const USER = document.body.dataset.username || "anonymous";
const DRAFT_KEY = `ladder.label-draft.v1.${USER}`;

const ui = {
  status: $("status"),
  workspace: $("workspace"),
  noWork: $("no-work"),
  expired: $("expired"),
  done: $("done"),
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
// The work in hand: {assignment, labels: [[dRot, dExt, dTurn] | null], done: [bool], index}.
// (A draft saved before the turntable correction has [dRot, dExt]: the turn is the policy's.)
let work = null;
let images = [];
let pollTimer = null;
let renewTimer = null;
let expiryTimer = null;
let submitting = false;

function show(section) {
  for (const s of [ui.workspace, ui.noWork, ui.expired, ui.done]) s.hidden = s !== section;
}

// --- draft ------------------------------------------------------------------------------------

function saveDraft() {
  if (!work) return;
  try {
    localStorage.setItem(DRAFT_KEY, JSON.stringify({ ...work, savedAt: new Date().toISOString() }));
    ui.draftNote.textContent = `Draft saved in this browser at ${new Date().toLocaleTimeString()}.`;
  } catch (err) {
    ui.draftNote.textContent = `Could not save a draft in this browser (${err.message}).`;
  }
}

function loadDraft() {
  try {
    const raw = localStorage.getItem(DRAFT_KEY);
    const draft = raw ? JSON.parse(raw) : null;
    if (draft && draft.assignment && Array.isArray(draft.labels) && draft.labels.length === draft.assignment.frames.length) {
      return draft;
    }
  } catch (err) {
    console.warn("discarding an unreadable draft", err);
  }
  localStorage.removeItem(DRAFT_KEY);
  return null;
}

function dropDraft() {
  localStorage.removeItem(DRAFT_KEY);
}

// --- getting work -------------------------------------------------------------------------------

async function requestWork() {
  clearTimeout(pollTimer);
  try {
    const { status, data } = await api("POST", "/assignments", undefined, { expect: [204] });
    if (status === 204) {
      show(ui.noWork);
      setMessage(ui.status, "");
      $("last-checked").textContent = new Date().toLocaleTimeString();
      pollTimer = setTimeout(requestWork, POLL_MS);
      return;
    }
    start({ assignment: data, labels: data.frames.map(() => null), done: data.frames.map(() => false), index: 0 }, false);
  } catch (err) {
    // A network hiccup or a server error: say so, and keep trying.
    setMessage(ui.status, `Could not get work: ${err.message}. Trying again shortly.`, "error");
    pollTimer = setTimeout(requestWork, POLL_MS);
  }
}

function start(state, resumed) {
  work = state;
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
  showFrame(Math.min(work.index || 0, frames.length - 1));
  saveDraft();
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

function showFrame(i) {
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
  saveDraft();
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
  if (work && work.index > 0) showFrame(work.index - 1);
}

// --- lease --------------------------------------------------------------------------------------

function startLeaseTimers() {
  clearInterval(renewTimer);
  clearInterval(expiryTimer);
  showLease();
  renewLease();
  renewTimer = setInterval(renewLease, RENEW_MS);
  expiryTimer = setInterval(() => {
    if (work && Date.now() > new Date(work.assignment.expires_at).getTime()) leaseExpired();
  }, 1000);
}

function showLease() {
  ui.lease.textContent = `Reserved for you until ${formatTime(work.assignment.expires_at)}; renewed while this page is open.`;
}

async function renewLease() {
  if (!work) return;
  try {
    const { status, data } = await api("POST", `/assignments/${encodeURIComponent(work.assignment.assignment_id)}/renew`, undefined, {
      expect: [404, 409],
    });
    if (status === 200) {
      work.assignment.expires_at = data.expires_at;
      showLease();
      saveDraft();
    } else if (status === 409 && /longest a lease is renewed/.test(detailText(data && data.detail))) {
      // Held as long as a roll-out may be: no more renewals, but the time left is still usable.
      clearInterval(renewTimer);
      ui.lease.textContent = `This roll-out cannot be reserved any longer: submit before ${formatTime(work.assignment.expires_at)}.`;
      ui.lease.className = "lease message warn";
    } else {
      leaseExpired(true);
    }
  } catch (err) {
    // Offline for a moment: the draft is safe; the next renewal tries again.
    ui.lease.textContent = `Could not renew the reservation (${err.message}); retrying.`;
  }
}

function leaseExpired(fromServer = false) {
  if (!work) return;
  const a = work.assignment;
  clearInterval(renewTimer);
  clearInterval(expiryTimer);
  overlay.enabled = false;
  controls.setEnabled(false);
  // `fromServer`: the server refused a renewal or the submit (its clock decides); otherwise the
  // page's own timer saw the reservation's end pass.
  const when = fromServer ? "" : ` at ${formatTime(a.expires_at)}`;
  $("expired-text").textContent =
    `Your reservation of roll-out ${a.rollout_id} expired${when}, so its labels can no longer be submitted. ` +
    "The roll-out has gone back to the queue; take a new one to go on labelling.";
  dropDraft();
  work = null;
  setMessage(ui.status, "");
  show(ui.expired);
  $("new-work").focus();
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
      if (/expired/.test(detail)) leaseExpired(true);
      else setMessage(ui.status, `The server refused these labels: ${detail}`, "error");
      return;
    }
    if (status === 422) {
      setMessage(ui.status, `The server refused these labels: ${detailText(data && data.detail)}`, "error");
      return;
    }
    clearInterval(renewTimer);
    clearInterval(expiryTimer);
    dropDraft();
    const a = work.assignment;
    work = null;
    $("done-text").textContent = `Submitted ${data.labels} labels for roll-out ${a.rollout_id} (cost ${Number(data.cost).toFixed(3)}).`;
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
  ui.scrub.addEventListener("input", () => work && showFrame(Number(ui.scrub.value)));
  ui.submit.addEventListener("click", submit);
  $("new-work").addEventListener("click", requestWork);
  $("next-rollout").addEventListener("click", requestWork);
  document.addEventListener("keydown", onKey);
  window.ladder = { overlay, world, get work() { return work; } };

  const draft = loadDraft();
  if (draft) {
    if (Date.now() < new Date(draft.assignment.expires_at).getTime()) {
      start(draft, true);
      return;
    }
    work = draft;
    leaseExpired();
    return;
  }
  await requestWork();
}

main();
