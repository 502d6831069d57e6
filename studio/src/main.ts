// The studio page: sketch a job spec, submit it, follow it, play and inspect the result.
import "./style.css";
import {
  ApiError,
  apiKey,
  downloadLink,
  follow,
  getJson,
  getText,
  postJson,
  setApiKey,
  type Clip,
  type Job,
  type JobSpec,
  type Report,
} from "./api";
import { Player, type Footstep } from "./player";
import {
  ConvergencePlot,
  drawTimeline,
  energyPlot,
  forcePlot,
  spansOfClip,
  spansOfPhases,
  torquePlot,
} from "./plots";

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;
const FINISHED = ["succeeded", "failed", "cancelled"];

const state: {
  spec: JobSpec | null;
  job: Job | null;
  report: Report | null;
  clips: Clip[];
  abort: AbortController | null;
  progressEvents: number;
} = { spec: null, job: null, report: null, clips: [], abort: null, progressEvents: 0 };

const player = new Player($("viewport"));
const preview = new Player($("preview"));
const convergence = new ConvergencePlot($("convergence"));

function say(text: string, error = false): void {
  const message = $("message");
  message.textContent = text;
  message.classList.toggle("error", error);
}

async function guarded(action: () => Promise<void>): Promise<void> {
  try {
    await action();
  } catch (error) {
    say(error instanceof ApiError ? `${error.status}: ${error.message}` : String(error), true);
  }
}

// -- the sketch ---------------------------------------------------------------------

function footsteps(spec: JobSpec): Footstep[] {
  return spec.phases.flatMap((phase, i) =>
    phase.contacts.flatMap((c, k) =>
      c.position ? [{ x: c.position[0], z: c.position[1], facingDeg: c.facing_deg ?? 0, phase: i, contact: k }] : [],
    ),
  );
}

function renderSpec(spec: JobSpec): void {
  state.spec = spec;
  ($("spec-name") as HTMLInputElement).value = spec.name;
  ($("jump-height") as HTMLInputElement).value = String(spec.controls?.jump_height_m ?? "");
  ($("jump-length") as HTMLInputElement).value = String(spec.controls?.jump_length_m ?? "");
  ($("turn") as HTMLInputElement).value = String(spec.controls?.turn_deg ?? "");
  const weights = spec.weights ?? { torque: 1, acceleration: 1, prior: 1 };
  ($("w-torque") as HTMLInputElement).value = String(weights.torque);
  ($("w-accel") as HTMLInputElement).value = String(weights.acceleration);
  ($("w-prior") as HTMLInputElement).value = String(weights.prior);
  ($("time-limit") as HTMLInputElement).value = String(spec.solver?.time_limit_s ?? 600);
  for (const which of ["start", "end"] as const) {
    const pose = spec[`${which}_pose`] as { clip?: string; frame?: number } | undefined;
    ($(`${which}-clip`) as HTMLSelectElement).value = pose?.clip ?? "";
    ($(`${which}-frame`) as HTMLInputElement).value = pose?.clip ? String(pose.frame ?? 0) : "";
  }
  renderKeyPoses(spec);
  const body = $("phases").querySelector("tbody")!;
  body.replaceChildren(
    ...spec.phases.map((phase, i) => {
      const row = document.createElement("tr");
      const contacts = phase.contacts.map((c) => c.limb.replace("_foot", "")).join(" + ") || "flight";
      const positions = phase.contacts
        .map((c, k) =>
          c.position
            ? `<input data-phase="${i}" data-contact="${k}" data-axis="0" type="number" step="0.01" value="${c.position[0]}" aria-label="phase ${i} ${c.limb} x">` +
              `<input data-phase="${i}" data-contact="${k}" data-axis="1" type="number" step="0.01" value="${c.position[1]}" aria-label="phase ${i} ${c.limb} z">`
            : "",
        )
        .join("<br>");
      row.innerHTML = `<td>${i}</td><td>${contacts}</td><td><input data-duration="${i}" type="number" step="0.01" min="0.05" value="${phase.duration ?? ""}" aria-label="phase ${i} duration"></td><td>${positions}</td>`;
      return row;
    }),
  );
  ($("spec-json") as HTMLTextAreaElement).value = JSON.stringify(spec, null, 2);
  player.showFootsteps(footsteps(spec));
  drawTimeline($("timeline") as HTMLCanvasElement, spansOfPhases(spec.phases), player.time);
}

type KeyPose = { time: number; clip: string; frame: number };

function renderKeyPoses(spec: JobSpec): void {
  const keys = (spec.key_poses as KeyPose[] | undefined) ?? [];
  const options = state.clips.map((c) => `<option value="${c.id}">${c.id}</option>`).join("");
  $("key-poses").querySelector("tbody")!.replaceChildren(
    ...keys.map((key, i) => {
      const row = document.createElement("tr");
      row.innerHTML =
        `<td><input data-key="${i}" data-field="time" type="number" step="0.01" min="0" value="${key.time}" aria-label="key pose ${i} time"></td>` +
        `<td><select data-key="${i}" data-field="clip" aria-label="key pose ${i} clip">${options}</select></td>` +
        `<td><input data-key="${i}" data-field="frame" type="number" step="1" min="0" value="${key.frame ?? 0}" aria-label="key pose ${i} frame"></td>` +
        `<td><button data-remove="${i}" aria-label="remove key pose ${i}">x</button></td>`;
      row.querySelector("select")!.value = key.clip ?? "";
      row.querySelector("button")!.addEventListener("click", () => {
        const edited = editedSpec();
        (edited.key_poses as KeyPose[]).splice(i, 1);
        renderSpec(edited);
      });
      return row;
    }),
  );
}

function number(id: string): number | null {
  const value = ($(id) as HTMLInputElement).value;
  return value === "" ? null : Number(value);
}

/** The form's edits applied to the spec. */
function editedSpec(): JobSpec {
  const spec: JobSpec = structuredClone(state.spec!);
  spec.name = ($("spec-name") as HTMLInputElement).value || spec.name;
  spec.controls = {
    ...(spec.controls ?? {}),
    jump_height_m: number("jump-height"),
    jump_length_m: number("jump-length"),
    turn_deg: number("turn"),
  };
  spec.weights = {
    torque: number("w-torque") ?? 1,
    acceleration: number("w-accel") ?? 1,
    prior: number("w-prior") ?? 1,
  };
  spec.solver = { ...(spec.solver ?? {}), time_limit_s: number("time-limit") ?? 600 };
  for (const which of ["start", "end"] as const) {
    const clip = ($(`${which}-clip`) as HTMLSelectElement).value;
    if (clip) spec[`${which}_pose`] = { clip, frame: number(`${which}-frame`) ?? 0 };
  }
  const keys: KeyPose[] = [];
  for (const field of $("key-poses").querySelectorAll<HTMLInputElement | HTMLSelectElement>("[data-key]")) {
    const i = Number(field.dataset.key);
    keys[i] = keys[i] ?? { time: 0, clip: "", frame: 0 };
    if (field.dataset.field === "clip") keys[i].clip = field.value;
    else keys[i][field.dataset.field as "time" | "frame"] = Number(field.value);
  }
  spec.key_poses = keys;
  for (const input of $("phases").querySelectorAll<HTMLInputElement>("input[data-duration]")) {
    spec.phases[Number(input.dataset.duration)].duration = input.value === "" ? null : Number(input.value);
  }
  for (const input of $("phases").querySelectorAll<HTMLInputElement>("input[data-axis]")) {
    const contact = spec.phases[Number(input.dataset.phase)].contacts[Number(input.dataset.contact)];
    contact.position![Number(input.dataset.axis)] = Number(input.value);
  }
  return spec;
}

// -- jobs ---------------------------------------------------------------------------

function showJob(job: Job): void {
  state.job = job;
  $("job-id").textContent = job.id;
  const termination = job.termination ? ` (${job.termination.status})` : "";
  const validity = job.validity ? `, check ${job.validity.passed ? "passed" : "failed"}` : "";
  const error = job.error ? `: ${job.error.kind}: ${job.error.message}` : "";
  $("job-state").textContent = job.state + termination + validity + error;
  $("job-queue").textContent = job.queue_position === null ? "-" : String(job.queue_position);
  if (job.progress) showProgress(job.progress.stage, job.progress.stages, job.progress.iteration, job.progress.fraction);
  ($("cancel") as HTMLButtonElement).disabled = FINISHED.includes(job.state);
}

function showProgress(stage: number, stages: number, iteration: number, fraction: number): void {
  $("job-stage").textContent = `${stage} of ${stages > 1 ? 2 : 1}, iteration ${iteration}`;
  ($("job-progress") as HTMLProgressElement).value = fraction;
}

async function submit(): Promise<void> {
  const spec = editedSpec();
  renderSpec(spec);
  const job = await postJson<Job>("/v1/jobs", spec);
  say(`submitted ${job.id}`);
  await watch(job);
}

async function watch(job: Job): Promise<void> {
  state.abort?.abort();
  const abort = new AbortController();
  state.abort = abort;
  convergence.reset();
  state.progressEvents = 0;
  showJob(job);
  const poll = setInterval(() => void getJson<Job>(`/v1/jobs/${job.id}`).then(showJob).catch(() => {}), 2000);
  try {
    await follow(
      job,
      (p) => {
        state.progressEvents++;
        convergence.add(p.objective, p.max_violation);
        showProgress(p.stage, p.stages, p.iteration, p.fraction);
      },
      (s) => {
        $("job-state").textContent = String(s.state);
        if (FINISHED.includes(String(s.state))) abort.abort();
      },
      abort.signal,
    );
  } catch (error) {
    if (!abort.signal.aborted) throw error;
  } finally {
    clearInterval(poll);
  }
  const final = await getJson<Job>(`/v1/jobs/${job.id}`);
  showJob(final);
  if (final.state !== "failed") await loadResult(final);
}

async function loadResult(job: Job): Promise<void> {
  const [bvh, report] = await Promise.all([getText(job.links.result), getJson<Report>(job.links.report)]);
  state.report = report;
  player.clear();
  player.addFigure(bvh, report.metres_per_unit, 0x1c1c1c);
  const mass = state.spec?.character.mass_kg ?? 70;
  player.showSeries(report.series, mass);
  ($("scrub") as HTMLInputElement).max = String(player.duration);
  const joints = Object.keys(report.series.joint_torques_nm);
  const select = $("joint") as HTMLSelectElement;
  select.replaceChildren(...joints.map((j) => new Option(j, j)));
  select.value = joints.find((j) => /knee/i.test(j)) ?? joints[0];
  torquePlot($("torque-plot"), report.series, select.value);
  const friction = Number((state.spec?.solver as { friction?: number } | undefined)?.friction ?? 1);
  forcePlot($("force-plot"), report.series, friction);
  const body = $("validity").querySelector("tbody")!;
  body.replaceChildren(
    ...report.validity.metrics.map((m) => {
      const row = document.createElement("tr");
      const result = m.value === null ? "n/a" : m.passed ? "pass" : "FAIL";
      row.className = m.value === null ? "" : m.passed ? "pass" : "fail";
      row.innerHTML = `<td>${m.metric}</td><td>${m.value === null ? "-" : m.value.toPrecision(3)}</td><td>${m.at_most ? "<=" : ">="} ${m.limit}</td><td>${m.unit}</td><td>${result}</td>`;
      return row;
    }),
  );
  await downloadLink($("download-bvh") as HTMLAnchorElement, job.links.result, `${job.id}.bvh`);
  await downloadLink($("download-report") as HTMLAnchorElement, job.links.report, `${job.id}.json`);
  player.playing = true;
  $("play").textContent = "Pause";
  say(`${job.name}: ${job.termination?.status ?? job.state}`);
}

// -- the database -------------------------------------------------------------------

async function loadDatabase(): Promise<void> {
  const [examples, clips] = await Promise.all([
    getJson<Record<string, JobSpec>>("/v1/examples"),
    getJson<Clip[]>("/v1/motions"),
  ]);
  state.clips = clips;
  const exampleSelect = $("examples") as HTMLSelectElement;
  exampleSelect.replaceChildren(...Object.keys(examples).map((name) => new Option(name, name)));
  exampleSelect.dataset.examples = JSON.stringify(examples);
  const ids = clips.map((c) => new Option(`${c.id} (${c.behavior})`, c.id));
  ($("from-clip") as HTMLSelectElement).replaceChildren(...ids.map((o) => o.cloneNode(true) as HTMLOptionElement));
  for (const which of ["start", "end"]) {
    ($(`${which}-clip`) as HTMLSelectElement).replaceChildren(
      new Option("as sketched", ""),
      ...clips.map((c) => new Option(c.id, c.id)),
    );
  }
  ($("overlay") as HTMLSelectElement).replaceChildren(new Option("none", ""), ...ids);
  const behaviours = [...new Set(clips.map((c) => c.behavior))].sort();
  ($("behavior") as HTMLSelectElement).replaceChildren(new Option("all", ""), ...behaviours.map((b) => new Option(b, b)));
  renderClips();
  if (!state.spec && Object.keys(examples).length) renderSpec(examples[Object.keys(examples)[0]]);
}

function renderClips(): void {
  const behaviour = ($("behavior") as HTMLSelectElement).value;
  const list = $("clips");
  list.replaceChildren(
    ...state.clips
      .filter((c) => !behaviour || c.behavior === behaviour)
      .map((clip) => {
        const item = document.createElement("li");
        const phases = clip.contacts.map((p) => `${p.label} ${(p.end_time - p.start_time).toFixed(2)}`).join(" > ");
        item.innerHTML = `<label><input type="checkbox" value="${clip.id}"> <b>${clip.id}</b> ${clip.behavior} · ${clip.convention} · ${clip.duration.toFixed(1)} s</label><small>${phases}</small>`;
        const button = document.createElement("button");
        button.textContent = "preview";
        button.addEventListener("click", () => void guarded(() => previewClip(clip)));
        item.append(button);
        return item;
      }),
  );
}

async function previewClip(clip: Clip): Promise<void> {
  const bvh = await getText(`/v1/motions/${clip.id}.bvh`);
  preview.clear();
  preview.addFigure(bvh, clip.length_unit, 0x364fc7);
  preview.playing = true;
  preview.onTime = (t) => drawTimeline($("clip-timeline") as HTMLCanvasElement, spansOfClip(clip.contacts), t);
}

async function showEnergy(): Promise<void> {
  const chosen = [...$("clips").querySelectorAll<HTMLInputElement>("input:checked")].map((i) => i.value);
  if (chosen.length === 0) throw new Error("tick the clips of a basis first");
  const result = await postJson<{ energy: number[]; d: number }>("/v1/bases:energy", { clips: chosen });
  energyPlot($("energy-plot"), result.energy.slice(0, 20));
  $("energy-note").textContent = `${chosen.join(", ")}: d = ${result.d} retains 90 % (Equation 2)`;
}

// -- wiring -------------------------------------------------------------------------

function wire(): void {
  const key = $("api-key") as HTMLInputElement;
  key.value = apiKey();
  key.addEventListener("change", () => {
    setApiKey(key.value);
    void guarded(loadDatabase);
  });
  $("load-example").addEventListener("click", () => {
    const examples = JSON.parse(($("examples") as HTMLSelectElement).dataset.examples ?? "{}");
    renderSpec(examples[($("examples") as HTMLSelectElement).value]);
  });
  $("load-clip").addEventListener("click", () =>
    void guarded(async () => renderSpec(await postJson<JobSpec>("/v1/specs:from-clip", { clip: ($("from-clip") as HTMLSelectElement).value }))),
  );
  $("spec-json").addEventListener("change", () =>
    void guarded(async () => renderSpec(JSON.parse(($("spec-json") as HTMLTextAreaElement).value))),
  );
  $("submit").addEventListener("click", () => void guarded(submit));
  $("add-key").addEventListener("click", () => {
    if (!state.spec) return;
    const spec = editedSpec();
    const total = spec.phases.reduce((t, p) => t + (p.duration ?? 0), 0);
    const clip = spec.character.clip;
    (spec.key_poses as KeyPose[]).push({ time: Math.round(50 * total) / 100, clip, frame: 0 });
    renderSpec(spec);
  });
  $("cancel").addEventListener("click", () =>
    void guarded(async () => {
      if (state.job) showJob(await postJson<Job>(state.job.links.cancel, undefined));
    }),
  );
  const play = $("play");
  const toggle = () => {
    player.playing = !player.playing;
    play.textContent = player.playing ? "Pause" : "Play";
  };
  play.addEventListener("click", toggle);
  $("viewport").addEventListener("keydown", (event) => {
    if (event.key === " ") {
      event.preventDefault();
      toggle();
    }
  });
  const scrub = $("scrub") as HTMLInputElement;
  scrub.addEventListener("input", () => player.seek(Number(scrub.value)));
  ($("speed") as HTMLSelectElement).addEventListener("change", (e) => {
    player.speed = Number((e.target as HTMLSelectElement).value);
  });
  player.onFootstep = (step) => {
    if (!state.spec) return;
    const spec = editedSpec();
    spec.phases[step.phase].contacts[step.contact].position = [step.x, step.z];
    renderSpec(spec);
    say(`phase ${step.phase} footstep moved to x ${step.x} m, z ${step.z} m`);
  };
  player.onTime = (t) => {
    scrub.value = String(t);
    $("clock").textContent = `${t.toFixed(2)} s`;
    if (state.spec) drawTimeline($("timeline") as HTMLCanvasElement, spansOfPhases(state.spec.phases), t);
  };
  ($("joint") as HTMLSelectElement).addEventListener("change", (e) => {
    if (state.report) torquePlot($("torque-plot"), state.report.series, (e.target as HTMLSelectElement).value);
  });
  ($("overlay") as HTMLSelectElement).addEventListener("change", (e) =>
    void guarded(async () => {
      player.removeOverlays();
      const clip = state.clips.find((c) => c.id === (e.target as HTMLSelectElement).value);
      if (clip) player.addFigure(await getText(`/v1/motions/${clip.id}.bvh`), clip.length_unit, 0x2f9e44);
    }),
  );
  ($("behavior") as HTMLSelectElement).addEventListener("change", renderClips);
  ($("show-basis") as HTMLInputElement).addEventListener("change", (e) =>
    void guarded(async () => {
      player.removeOverlays();
      if (!(e.target as HTMLInputElement).checked || !state.spec) return;
      const clips = (state.spec.basis as { clips?: string[] | string } | undefined)?.clips;
      const ids = Array.isArray(clips) ? clips : [];
      for (const [i, id] of ids.entries()) {
        const clip = state.clips.find((c) => c.id === id);
        if (!clip) continue;
        // Beside the motion, 1.5 m apart along -X, each on its own skeleton.
        player.addFigure(await getText(`/v1/motions/${id}.bvh`), clip.length_unit, 0x7048e8, -1.5 * (i + 1));
      }
    }),
  );
  $("energy-button").addEventListener("click", () => void guarded(showEnergy));
  for (const [tab, page] of [["tab-sketch", "sketch"], ["tab-database", "database"]]) {
    $(tab).addEventListener("click", () => {
      for (const other of ["sketch", "database"]) $(other).hidden = other !== page;
      document.querySelectorAll(".tab").forEach((t) => t.classList.toggle("active", t.id === tab));
      window.dispatchEvent(new Event("resize"));
    });
  }
}

// What the browser tests read: the animation clock and where the figure is.
declare global {
  interface Window {
    __studio: { time: () => number; playing: () => boolean; box: () => number[]; progressEvents: () => number; job: () => Job | null; duration: () => number; footstep: (i: number) => number[]; figures: () => number; spec: () => JobSpec | null };
  }
}
window.__studio = {
  time: () => player.time,
  playing: () => player.playing,
  box: () => player.boundingBox(),
  progressEvents: () => state.progressEvents,
  job: () => state.job,
  duration: () => player.duration,
  footstep: (i: number) => player.footstepOnScreen(i),
  figures: () => player.figureCount,
  spec: () => state.spec,
};

wire();
if (apiKey()) void guarded(loadDatabase);
else say("enter your API key (lowdim keys create NAME) to start");
