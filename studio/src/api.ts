// The lowdim HTTP API, same origin, with the key kept in the browser's storage.
import { fetchEventSource } from "@microsoft/fetch-event-source";

const KEY = "lowdim.apiKey";

export type JobSpec = {
  name: string;
  character: { clip: string; mass_kg?: number };
  phases: Phase[];
  controls?: { jump_height_m?: number | null; jump_length_m?: number | null; turn_deg?: number | null };
  weights?: { torque: number; acceleration: number; prior: number };
  solver?: { time_limit_s?: number; [k: string]: unknown };
  [k: string]: unknown;
};
export type Contact = { limb: string; part?: string; position?: [number, number] | null; facing_deg?: number | null };
export type Phase = { contacts: Contact[]; duration?: number | null };
export type Progress = { stage: number; stages: number; iteration: number; objective: number; max_violation: number; fraction: number };
export type Job = {
  id: string;
  name: string;
  state: string;
  queue_position: number | null;
  progress: Progress | null;
  termination: { status: string; converged: boolean } | null;
  validity: { passed: boolean; failures: string[] } | null;
  error: { kind: string; message: string } | null;
  links: { result: string; report: string; events: string; cancel: string };
};
export type ContactPhase = { start_time: number; end_time: number; left: string; right: string; label: string };
export type Clip = { id: string; behavior: string; convention: string; frames: number; fps: number; duration: number; length_unit: number; contacts: ContactPhase[] };
export type Series = {
  times_s: number[];
  com_m: number[][];
  joint_torques_nm: Record<string, number[][]>;
  foot_forces_n: number[][][];
  cop_m: number[][][];
  feet_down: boolean[][];
};
export type Report = {
  metres_per_unit: number;
  validity: { passed: boolean; metrics: { metric: string; value: number | null; limit: number; unit: string; at_most: boolean; passed: boolean }[] };
  series: Series;
};

export class ApiError extends Error {
  constructor(readonly status: number, message: string) {
    super(message);
  }
}

export function apiKey(): string {
  return localStorage.getItem(KEY) ?? "";
}

export function setApiKey(key: string): void {
  localStorage.setItem(KEY, key.trim());
}

function headers(extra: Record<string, string> = {}): Record<string, string> {
  return { Authorization: `Bearer ${apiKey()}`, ...extra };
}

async function checked(response: Response): Promise<Response> {
  if (response.ok) return response;
  let message = `${response.status} ${response.statusText}`;
  try {
    const problem = await response.json();
    message = problem.detail ?? problem.title ?? message;
  } catch {
    // not a problem document
  }
  throw new ApiError(response.status, message);
}

export async function getJson<T>(path: string): Promise<T> {
  return (await checked(await fetch(path, { headers: headers() }))).json() as Promise<T>;
}

export async function getText(path: string): Promise<string> {
  return (await checked(await fetch(path, { headers: headers() }))).text();
}

export async function postJson<T>(path: string, body: unknown): Promise<T> {
  const response = await fetch(path, {
    method: "POST",
    headers: headers({ "Content-Type": "application/json" }),
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  return (await checked(response)).json() as Promise<T>;
}

/** Follow a job's server-sent events until its final state (or `signal` aborts). */
export function follow(
  job: Job,
  onProgress: (p: Progress) => void,
  onState: (state: Record<string, unknown>) => void,
  signal: AbortSignal,
): Promise<void> {
  return fetchEventSource(job.links.events, {
    headers: headers(),
    signal,
    openWhenHidden: true,
    onmessage(event) {
      const data = JSON.parse(event.data || "{}");
      if (event.event === "progress") onProgress(data as Progress);
      if (event.event === "state") onState(data);
    },
    onerror(error) {
      throw error; // no silent retries: the job page polls as a fallback
    },
  });
}

/** A file behind the API key, as a link the browser can save. */
export async function downloadLink(anchor: HTMLAnchorElement, path: string, name: string): Promise<void> {
  const blob = await (await checked(await fetch(path, { headers: headers() }))).blob();
  anchor.href = URL.createObjectURL(blob);
  anchor.download = name;
  anchor.hidden = false;
}
