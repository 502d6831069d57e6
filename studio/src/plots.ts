// Plots under the player and beside the job: uPlot charts over the API's series.
import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import type { ContactPhase, Phase, Series } from "./api";

function size(container: HTMLElement): { width: number; height: number } {
  return { width: Math.max(container.clientWidth, 240), height: 170 };
}

/** Objective and max violation per reported iteration, log scale. */
export class ConvergencePlot {
  private readonly x: number[] = [];
  private readonly objective: number[] = [];
  private readonly violation: number[] = [];
  private readonly plot: uPlot;

  constructor(container: HTMLElement) {
    this.plot = new uPlot(
      {
        ...size(container),
        scales: { x: { time: false }, y: { distr: 3 } },
        axes: [{ label: "update" }, { label: "log scale" }],
        series: [
          {},
          { label: "objective", stroke: "#1c7ed6" },
          { label: "max violation", stroke: "#e03131" },
        ],
      },
      [[], [], []],
      container,
    );
  }

  reset(): void {
    this.x.length = this.objective.length = this.violation.length = 0;
    this.plot.setData([[], [], []]);
  }

  add(objective: number, violation: number): void {
    this.x.push(this.x.length);
    this.objective.push(Math.max(Math.abs(objective), 1e-12));
    this.violation.push(Math.max(violation, 1e-12));
    this.plot.setData([this.x, this.objective, this.violation]);
  }

  get points(): number {
    return this.x.length;
  }
}

/** The three components of one joint's torque (N m) over time. */
export function torquePlot(container: HTMLElement, series: Series, joint: string): uPlot {
  container.replaceChildren();
  const values = series.joint_torques_nm[joint] ?? [];
  return new uPlot(
    {
      ...size(container),
      scales: { x: { time: false } },
      axes: [{ label: "s" }, { label: "N m" }],
      series: [
        {},
        { label: "x", stroke: "#e03131" },
        { label: "y", stroke: "#2f9e44" },
        { label: "z", stroke: "#1c7ed6" },
      ],
    },
    [series.times_s, ...[0, 1, 2].map((k) => values.map((v) => v[k]))],
    container,
  );
}

/** Per foot: vertical force, tangential force and the friction cone's bound. */
export function forcePlot(container: HTMLElement, series: Series, friction: number): uPlot {
  container.replaceChildren();
  const columns: number[][] = [series.times_s];
  for (const foot of [0, 1]) {
    const f = series.foot_forces_n.map((row) => row[foot]);
    columns.push(f.map((v) => v[1]));
    columns.push(f.map((v) => Math.hypot(v[0], v[2])));
    columns.push(f.map((v) => friction * Math.max(v[1], 0)));
  }
  const foot = (name: string, color: string) => [
    { label: `${name} vertical`, stroke: color, width: 2 },
    { label: `${name} tangential`, stroke: color, dash: [4, 3] },
    { label: `${name} mu x vertical`, stroke: color, dash: [1, 3] },
  ];
  return new uPlot(
    {
      ...size(container),
      scales: { x: { time: false } },
      axes: [{ label: "s" }, { label: "N" }],
      series: [{}, ...foot("left", "#1c7ed6"), ...foot("right", "#f08c00")],
    },
    columns as uPlot.AlignedData,
    container,
  );
}

/** Retained energy against d (Equation 2). */
export function energyPlot(container: HTMLElement, energy: number[]): uPlot {
  container.replaceChildren();
  return new uPlot(
    {
      ...size(container),
      scales: { x: { time: false }, y: { range: [0, 1] } },
      axes: [{ label: "d" }, { label: "energy" }],
      series: [{}, { label: "retained energy", stroke: "#5f3dc4", points: { show: true } }],
    },
    [energy.map((_, i) => i + 1), energy],
    container,
  );
}

type Span = { start: number; end: number; label: string };

const COLOURS: Record<string, string> = { double: "#74c0fc", left: "#b2f2bb", right: "#ffd8a8", flight: "#eeeeee" };

export function spansOfPhases(phases: Phase[]): Span[] {
  let t = 0;
  return phases.map((phase) => {
    const limbs = phase.contacts.map((c) => c.limb);
    const label =
      limbs.length === 0 ? "flight" : limbs.length > 1 ? "double" : limbs[0].startsWith("left") ? "left" : "right";
    const span = { start: t, end: t + (phase.duration ?? 0), label };
    t = span.end;
    return span;
  });
}

export function spansOfClip(contacts: ContactPhase[]): Span[] {
  return contacts.map((c) => ({ start: c.start_time, end: c.end_time, label: c.label }));
}

/** Contact phases as coloured bars with a cursor at ``time``. */
export function drawTimeline(canvas: HTMLCanvasElement, spans: Span[], time: number): void {
  canvas.width = canvas.clientWidth;
  const ctx = canvas.getContext("2d");
  if (!ctx) return;
  const total = spans.length ? spans[spans.length - 1].end : 1;
  const scale = canvas.width / Math.max(total, 1e-9);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = "11px sans-serif";
  for (const span of spans) {
    ctx.fillStyle = COLOURS[span.label] ?? "#dddddd";
    ctx.fillRect(span.start * scale, 0, (span.end - span.start) * scale, canvas.height);
    ctx.fillStyle = "#333";
    ctx.fillText(span.label, span.start * scale + 3, 17);
  }
  ctx.fillStyle = "#c92a2a";
  ctx.fillRect(time * scale - 1, 0, 2, canvas.height);
}
