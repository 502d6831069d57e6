// The 3D player: BVH figures on a ground grid, footstep targets, ground-reaction
// arrows and the centre-of-mass path. Scene units are metres, Y up.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { BVHLoader } from "three/examples/jsm/loaders/BVHLoader.js";
import type { Series } from "./api";

const GRAVITY = 9.81;

type Figure = { group: THREE.Group; mixer: THREE.AnimationMixer; duration: number; root: THREE.Bone };

export type Footstep = { x: number; z: number; facingDeg: number; phase: number; contact: number };

export class Player {
  readonly scene = new THREE.Scene();
  private readonly camera: THREE.PerspectiveCamera;
  private readonly renderer: THREE.WebGLRenderer;
  private readonly controls: OrbitControls;
  private readonly clock = new THREE.Clock();
  private readonly overlays = new THREE.Group();
  private readonly footsteps = new THREE.Group();
  private readonly raycaster = new THREE.Raycaster();
  private readonly ground = new THREE.Plane(new THREE.Vector3(0, 1, 0), 0);
  private dragging: THREE.Object3D | null = null;
  private figures: Figure[] = [];
  private series: Series | null = null;
  private weight = 700;
  private arrows: THREE.ArrowHelper[] = [];
  time = 0;
  playing = false;
  speed = 1;
  onTime: (t: number) => void = () => {};
  /** A footstep target dragged on the ground to ``(x, z)`` metres. */
  onFootstep: (step: Footstep) => void = () => {};

  constructor(private readonly container: HTMLElement) {
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    container.appendChild(this.renderer.domElement);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.05, 200);
    this.camera.position.set(3.5, 2.0, 3.5);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.set(0, 0.9, 0.6);
    this.scene.background = new THREE.Color(0xf4f5f7);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x888888, 2.5));
    const grid = new THREE.GridHelper(12, 24, 0x888888, 0xcccccc);
    this.scene.add(grid, this.overlays, this.footsteps);
    this.listenForDrags(this.renderer.domElement);
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    this.renderer.setAnimationLoop(() => this.frame());
  }

  private resize(): void {
    const { clientWidth: w, clientHeight: h } = this.container;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  get figureCount(): number {
    return this.figures.length;
  }

  get duration(): number {
    return Math.max(0, ...this.figures.map((f) => f.duration));
  }

  /** Replace the figures: the first is the motion, the others overlays (other colours). */
  clear(): void {
    for (const figure of this.figures) this.scene.remove(figure.group);
    this.figures = [];
    this.overlays.clear();
    this.arrows = [];
    this.series = null;
    this.time = 0;
  }

  /** A BVH figure (metres per file unit); with ``besideX``, moved so that its first
  frame's root stands at ``x = besideX, z = 0`` (a raw clip starts anywhere). */
  addFigure(bvh: string, metresPerUnit: number, color: number, besideX: number | null = null): void {
    const result = new BVHLoader().parse(bvh);
    const root = result.skeleton.bones[0];
    const group = new THREE.Group();
    group.scale.setScalar(metresPerUnit);
    const track = result.clip.tracks.find((t) => t.name === `${root.name}.position`);
    if (besideX !== null && track) {
      group.position.set(besideX - track.values[0] * metresPerUnit, 0, -track.values[2] * metresPerUnit);
    }
    group.add(root);
    const helper = new THREE.SkeletonHelper(root);
    const material = helper.material as THREE.LineBasicMaterial;
    material.color = new THREE.Color(color);
    material.linewidth = 2;
    this.scene.add(group, helper);
    group.userData.helper = helper;
    const mixer = new THREE.AnimationMixer(root);
    mixer.clipAction(result.clip).play();
    this.figures.push({ group, mixer, duration: result.clip.duration, root });
    this.seek(this.time);
  }

  removeOverlays(): void {
    for (const figure of this.figures.slice(1)) {
      this.scene.remove(figure.group, figure.group.userData.helper);
    }
    this.figures = this.figures.slice(0, 1);
  }

  /** The spec's footstep targets, which the mouse can drag on the ground. */
  showFootsteps(steps: Footstep[]): void {
    this.footsteps.clear();
    const geometry = new THREE.BoxGeometry(0.1, 0.01, 0.24);
    const material = new THREE.MeshBasicMaterial({ color: 0x2f7de1, transparent: true, opacity: 0.55 });
    for (const step of steps) {
      const mark = new THREE.Mesh(geometry, material);
      mark.position.set(step.x, 0.005, step.z);
      mark.rotation.y = (step.facingDeg * Math.PI) / 180;
      mark.userData.step = step;
      this.footsteps.add(mark);
    }
  }

  private pointer(event: PointerEvent, element: HTMLElement): THREE.Vector2 {
    const rect = element.getBoundingClientRect();
    return new THREE.Vector2(
      ((event.clientX - rect.left) / rect.width) * 2 - 1,
      -((event.clientY - rect.top) / rect.height) * 2 + 1,
    );
  }

  private listenForDrags(element: HTMLElement): void {
    element.addEventListener("pointerdown", (event) => {
      this.raycaster.setFromCamera(this.pointer(event, element), this.camera);
      const hit = this.raycaster.intersectObjects(this.footsteps.children)[0];
      if (!hit) return;
      this.dragging = hit.object;
      this.controls.enabled = false;
      element.setPointerCapture(event.pointerId);
    });
    element.addEventListener("pointermove", (event) => {
      if (!this.dragging) return;
      this.raycaster.setFromCamera(this.pointer(event, element), this.camera);
      const point = this.raycaster.ray.intersectPlane(this.ground, new THREE.Vector3());
      if (point) this.dragging.position.set(point.x, 0.005, point.z);
    });
    element.addEventListener("pointerup", () => {
      if (!this.dragging) return;
      const mark = this.dragging;
      this.dragging = null;
      this.controls.enabled = true;
      const step = mark.userData.step as Footstep;
      const round = (v: number) => Math.round(v * 1000) / 1000;
      this.onFootstep({ ...step, x: round(mark.position.x), z: round(mark.position.z) });
    });
  }

  /** Where footstep ``index`` is drawn on the canvas (pixels), for tests. */
  footstepOnScreen(index: number): number[] {
    const mark = this.footsteps.children[index];
    if (!mark) return [];
    const p = mark.getWorldPosition(new THREE.Vector3()).project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return [rect.left + ((p.x + 1) / 2) * rect.width, rect.top + ((1 - p.y) / 2) * rect.height];
  }

  /** Ground-reaction arrows (1 m per body weight) and the COM path from a report. */
  showSeries(series: Series, massKg: number): void {
    this.series = series;
    this.weight = massKg * GRAVITY;
    const path = new THREE.BufferGeometry().setFromPoints(
      series.com_m.map(([x, y, z]) => new THREE.Vector3(x, y, z)),
    );
    this.overlays.add(new THREE.Line(path, new THREE.LineBasicMaterial({ color: 0xd9480f })));
    this.arrows = [0, 1].map(() => {
      const arrow = new THREE.ArrowHelper(new THREE.Vector3(0, 1, 0), new THREE.Vector3(), 1, 0x2b8a3e);
      this.overlays.add(arrow);
      return arrow;
    });
    this.updateArrows();
  }

  private updateArrows(): void {
    const series = this.series;
    if (!series || this.arrows.length === 0) return;
    const times = series.times_s;
    let i = 0;
    while (i + 1 < times.length && times[i + 1] <= this.time) i++;
    this.arrows.forEach((arrow, foot) => {
      const [fx, fy, fz] = series.foot_forces_n[i][foot];
      const [cx, cy, cz] = series.cop_m[i][foot];
      const force = new THREE.Vector3(fx, fy, fz);
      const length = force.length() / this.weight;
      arrow.visible = series.feet_down[i][foot] && length > 1e-3;
      if (!arrow.visible) return;
      arrow.position.set(cx, cy, cz);
      arrow.setDirection(force.normalize());
      arrow.setLength(length, Math.min(0.1, 0.3 * length), 0.05);
    });
  }

  seek(t: number): void {
    this.time = Math.min(Math.max(t, 0), this.duration);
    for (const figure of this.figures) figure.mixer.setTime(Math.min(this.time, figure.duration));
    this.updateArrows();
    this.onTime(this.time);
  }

  private frame(): void {
    const dt = this.clock.getDelta();
    if (this.playing && this.duration > 0) {
      const next = this.time + dt * this.speed;
      this.seek(next > this.duration ? next % this.duration : next);
    }
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  /** World bounding box of the first figure's joints (metres), for tests. */
  boundingBox(): number[] {
    const box = new THREE.Box3();
    const first = this.figures[0];
    if (!first) return [];
    first.group.updateMatrixWorld(true);
    first.root.traverse((bone) => box.expandByPoint(bone.getWorldPosition(new THREE.Vector3())));
    return [...box.min.toArray(), ...box.max.toArray()];
  }
}
