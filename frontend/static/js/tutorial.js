// The tutorial: (1) a virtual robot moved through the simulator by the person's corrections,
// (2) practice frames whose simulated-expert answers are known, with feedback on each.

import { api, setMessage } from "./api.js";
import { CorrectionControls, formatExtension, formatRotation, formatTurntable, keyBelongsToFocus } from "./controls.js";
import { ArmOverlay } from "./overlay.js";

const $ = (id) => document.getElementById(id);
const MIN_SIM_STEPS = 3;
const status = $("status");
let world = null;
let part = "sim";

// --- part 1: the virtual robot ---------------------------------------------------------------------

const sim = { overlay: null, controls: null, frame: null, correction: [0, 0, 0], steps: 0, busy: false };

function loadImage(src) {
  const img = new Image();
  img.alt = "";
  img.src = src;
  return img;
}

function showSim(frame) {
  sim.frame = frame;
  sim.overlay.show({
    image: loadImage(frame.image_url),
    state: frame.state,
    policyControl: [0, 0, 0, 0],
    correction: sim.correction,
  });
  sim.controls.update(sim.overlay.correction);
  $("sim-counter").textContent = `Step ${frame.step} of ${frame.max_steps}`;
  $("sim-outcome").textContent = frame.outcome_text;
  $("sim-step").disabled = frame.done;
  const ready = sim.steps >= MIN_SIM_STEPS || frame.outcome > 0;
  $("to-practice").disabled = !ready;
  $("sim-hint").textContent = ready ? "Ready for the practice frames when you are." : `Move the robot ${MIN_SIM_STEPS - sim.steps} more step(s) to continue.`;
  if (frame.done) setMessage(status, `The episode is over: ${frame.outcome_text}. Start over to try again.`, frame.outcome === 2 ? "ok" : "warn");
}

async function simReset() {
  sim.correction = [0, 0, 0];
  const { data } = await api("POST", "/tutorial/sim/reset", {});
  setMessage(status, "");
  showSim(data);
}

async function simStep() {
  if (sim.busy || !sim.frame || sim.frame.done) return;
  sim.busy = true;
  try {
    sim.correction = [...sim.overlay.correction];
    const { data } = await api("POST", "/tutorial/sim/step", { control: sim.overlay.label() });
    sim.steps += 1;
    showSim(data);
  } catch (err) {
    setMessage(status, `The simulator refused the step: ${err.message}`, "error");
    if (err.status === 404) await simReset();
  } finally {
    sim.busy = false;
  }
}

// --- part 2: practice frames -----------------------------------------------------------------------

const practice = { overlay: null, controls: null, items: [], index: 0, images: [], checked: false, results: [] };

function showPractice(i) {
  practice.index = i;
  practice.checked = false;
  const item = practice.items[i];
  practice.overlay.enabled = true;
  practice.controls.setEnabled(true);
  // Each practice frame is a scene of its own: it starts from its own starting action (as a
  // policy's), never from the answer given to the frame before.
  practice.overlay.show({ image: practice.images[i], state: item.state, policyControl: item.policy_control, correction: null });
  practice.controls.update(practice.overlay.correction);
  $("practice-counter").textContent = `Practice frame ${i + 1} of ${practice.items.length}`;
  $("feedback").hidden = true;
  $("practice-check").hidden = false;
  practice.overlay.canvas.focus();
}

async function checkPractice() {
  if (practice.checked) return;
  const item = practice.items[practice.index];
  const mine = practice.overlay.label();
  const { data } = await api("POST", `/tutorial/practice/${item.id}/answer`, { control: mine });
  practice.checked = true;
  const given = [mine[0], mine[1], mine[3]];
  practice.results.push(data.agrees);
  practice.overlay.enabled = false;
  practice.controls.setEnabled(false);
  practice.overlay.show({ image: practice.images[practice.index], state: item.state, policyControl: item.policy_control, correction: given, expert: data.expert_control });
  const verdict = $("feedback-verdict");
  setMessage(verdict, data.message, data.agrees ? "ok" : "warn");
  $("fb-you-rot").textContent = formatRotation(mine[0]);
  $("fb-exp-rot").textContent = formatRotation(data.expert_control[0]);
  $("fb-you-ext").textContent = formatExtension(mine[1]);
  $("fb-exp-ext").textContent = formatExtension(data.expert_control[1]);
  $("fb-you-turn").textContent = formatTurntable(mine[3]);
  $("fb-exp-turn").textContent = formatTurntable(data.expert_control[3]);
  $("feedback").hidden = false;
  $("practice-check").hidden = true;
  const last = practice.index === practice.items.length - 1;
  $("practice-next").textContent = last ? "Finish the tutorial" : "Next practice frame";
  $("practice-next").focus();
}

function nextPractice() {
  if (practice.index < practice.items.length - 1) showPractice(practice.index + 1);
  else finish();
}

async function startPractice() {
  part = "practice";
  $("sim-part").hidden = true;
  $("practice-part").hidden = false;
  $("step-sim").className = "done";
  $("step-practice").className = "active";
  setMessage(status, "Loading the practice frames…");
  const { data } = await api("GET", "/tutorial/practice");
  practice.items = data.items;
  if (!practice.items.length) {
    setMessage(status, "No practice frames are available yet; you can go straight to labelling.", "warn");
    finish();
    return;
  }
  practice.images = practice.items.map((it) => loadImage(it.image_url));
  setMessage(status, `${practice.items.length} practice frames; their answers come from the simulated expert.`);
  showPractice(0);
}

function finish() {
  part = "finish";
  $("practice-part").hidden = true;
  $("finish-part").hidden = false;
  $("step-practice").className = "done";
  $("step-finish").className = "active";
  const agreed = practice.results.filter(Boolean).length;
  $("finish-text").textContent = practice.results.length
    ? `You agreed with the simulated expert on ${agreed} of ${practice.results.length} practice frames. Frames like these appear unannounced in real work; your agreement with them is your quality score.`
    : "You are ready to label.";
  setMessage(status, "");
  $("go-label").focus();
}

// --- keyboard and start-up ---------------------------------------------------------------------------

function onKey(e) {
  if (keyBelongsToFocus(e) || e.ctrlKey || e.metaKey || e.altKey) return;
  if (part === "sim") {
    if (e.key === "Enter") {
      e.preventDefault();
      simStep();
    } else if (sim.controls.handleKey(e)) e.preventDefault();
  } else if (part === "practice") {
    if (e.key === "Enter") {
      e.preventDefault();
      if (practice.checked) nextPractice();
      else checkPractice();
    } else if (!practice.checked && practice.controls.handleKey(e)) e.preventDefault();
  }
}

async function main() {
  try {
    world = (await api("GET", "/world")).data;
  } catch (err) {
    setMessage(status, `Could not load the robot's geometry: ${err.message}`, "error");
    return;
  }
  sim.overlay = new ArmOverlay($("sim-canvas"), world, { onChange: (c) => sim.controls.update(c) });
  sim.controls = new CorrectionControls($("sim-controls"), sim.overlay, world);
  practice.overlay = new ArmOverlay($("practice-canvas"), world, { onChange: (c) => practice.controls.update(c) });
  practice.controls = new CorrectionControls($("practice-controls"), practice.overlay, world);
  $("sim-step").addEventListener("click", simStep);
  $("sim-reset").addEventListener("click", simReset);
  $("to-practice").addEventListener("click", startPractice);
  $("practice-check").addEventListener("click", checkPractice);
  $("practice-next").addEventListener("click", nextPractice);
  document.addEventListener("keydown", onKey);
  window.ladder = { sim, practice, world };
  try {
    await simReset();
    $("sim-canvas").focus();
  } catch (err) {
    setMessage(status, `Could not start the virtual robot: ${err.message}`, "error");
  }
}

main();
