// The map viewer: the map's points, reference cameras and coverage from
// `GET /v1/maps/{id}/scene`, and the localized frames (from the capture page, live, or from a
// file) as frusta coloured by status with their accuracy circles.

import { bindKeyField, call } from "./api.js";
import { poseCentre } from "./conventions.js";
import { byId, el, fill, message, setText, table } from "./dom.js";
import { enuOfGeodetic, frustum, orbitView, splatPoints, topDownView } from "./render.js";
import * as frames from "./frames.js";

const COLOURS = { LOCALIZED: "#22c55e", NOT_LOCALIZED: "#ef4444", GROUND_TRUTH: "#eab308" };
const REFERENCE = "rgba(96, 165, 250, 0.75)";
const COVERAGE = "#a78bfa";

const mapId = decodeURIComponent(location.pathname.split("/")[2] || "");
const state = { scene: null, fileFrames: [], yaw: 0.6, pitch: 0.6, distance: null };

/** Frames of this map: the capture page's, then those loaded from a file. */
function visibleFrames() {
  return frames.load().filter((f) => f.map === mapId).concat(state.fileFrames);
}

/** A frame's map-frame centre: its pose, else (not localized) its GPS fix. */
function frameCentre(f) {
  if (f.cam_from_world) return poseCentre(f.cam_from_world).centre;
  if (f.gps) return enuOfGeodetic(state.scene.origin, f.gps.latitude, f.gps.longitude, f.gps.altitude ?? state.scene.origin.altitude);
  return null;
}

/** The frame's frustum with the first reference camera's intrinsics (answers carry none). */
function frustumOf(f, depth) {
  const c = state.scene.cameras[0] || { width: 4, height: 3, pinhole: [3, 3, 2, 1.5] };
  return frustum(f.cam_from_world, c.pinhole, c.width, c.height, depth);
}

function niceStep(span) {
  const raw = span / 8;
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw);
}

function polyline(ctx, view, pts, close) {
  ctx.beginPath();
  pts.forEach((p, i) => {
    const [u, v] = view.project(p);
    if (i === 0) ctx.moveTo(u, v);
    else ctx.lineTo(u, v);
  });
  if (close) ctx.closePath();
  ctx.stroke();
}

function drawFrustum(ctx, view, fr, colour, width) {
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  for (const c of fr.corners) polyline(ctx, view, [fr.centre, c], false);
  polyline(ctx, view, fr.corners, true);
}

/** Everything one view shows; `ground` is the height of the 3-D view's grid. */
function draw(canvas, view, ground) {
  const s = state.scene;
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  const image = ctx.createImageData(width, height);
  new Uint32Array(image.data.buffer).fill(0xff0c0908);
  splatPoints(image, view, s.points, s.colors);
  ctx.putImageData(image, 0, 0);

  // ENU grid about the coverage centre, with a step of 1, 2 or 5 × 10^k metres.
  const r = s.coverage.radius_m + 10;
  const step = niceStep(2 * r);
  const [gx, gy] = s.coverage.center_xy.map((v) => Math.round(v / step) * step);
  ctx.strokeStyle = "rgba(255,255,255,0.12)";
  ctx.lineWidth = 1;
  for (let k = -Math.ceil(r / step) - 1; k <= Math.ceil(r / step) + 1; k++) {
    const [a, b] = [-r - step, r + step];
    polyline(ctx, view, [[gx + k * step, gy + a, ground], [gx + k * step, gy + b, ground]], false);
    polyline(ctx, view, [[gx + a, gy + k * step, ground], [gx + b, gy + k * step, ground]], false);
  }
  // Coverage circle.
  ctx.strokeStyle = COVERAGE;
  ctx.setLineDash([6, 4]);
  const circle = (c, rad, z) => Array.from({ length: 65 }, (_, i) => [c[0] + rad * Math.cos((i * Math.PI) / 32), c[1] + rad * Math.sin((i * Math.PI) / 32), z]);
  polyline(ctx, view, circle(s.coverage.center_xy, s.coverage.radius_m, ground), false);
  ctx.setLineDash([]);

  const depth = Math.max(0.5, 0.04 * 2 * s.coverage.radius_m);
  for (const c of s.cameras) drawFrustum(ctx, view, frustum({ rotation_wxyz: c.rotation_wxyz, translation: c.translation }, c.pinhole, c.width, c.height, depth), REFERENCE, 1);

  for (const f of visibleFrames()) {
    const colour = COLOURS[f.status] || COLOURS.NOT_LOCALIZED;
    const centre = frameCentre(f);
    if (!centre) continue;
    const accuracy = f.horizontal_m ?? f.gps?.horizontal_accuracy_m;
    if (accuracy) {
      ctx.strokeStyle = colour;
      ctx.lineWidth = 1.5;
      polyline(ctx, view, circle(centre, accuracy, centre[2]), false);
    }
    if (f.cam_from_world) drawFrustum(ctx, view, frustumOf(f, 1.5 * depth), colour, 2.5);
    const [u, v, z] = view.project(centre);
    if (z > 0) {
      ctx.fillStyle = colour;
      ctx.beginPath();
      ctx.arc(u, v, 5, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
}

function drawNorth(canvas) {
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#e6e6e6";
  ctx.font = "bold 16px system-ui, sans-serif";
  ctx.fillText("N", 18, 26);
  ctx.strokeStyle = "#e6e6e6";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(23, 60);
  ctx.lineTo(23, 32);
  ctx.lineTo(18, 40);
  ctx.moveTo(23, 32);
  ctx.lineTo(28, 40);
  ctx.stroke();
}

/** The orbiting view alone: what a drag or a wheel turn changes. */
function renderOrbit() {
  const s = state.scene;
  if (!s) return;
  const orbit = byId("orbit");
  const zs = s.cameras.map((c) => c.centre[2]).sort((a, b) => a - b);
  const ground = zs.length ? zs[0] - 1.5 : 0;
  const target = [s.coverage.center_xy[0], s.coverage.center_xy[1], ground];
  state.distance ??= 2.2 * (s.coverage.radius_m + 10);
  draw(orbit, orbitView(target, state.distance, state.yaw, state.pitch, orbit.width, orbit.height), ground);
}

/** Both views and the frame list: what a new scene or new frames change. */
function render() {
  const s = state.scene;
  if (!s) return;
  const top = byId("top");
  draw(top, topDownView(s.coverage.box_xy, top.width, top.height), 0);
  drawNorth(top);
  setText(byId("scale"), `Grid ${niceStep(2 * (s.coverage.radius_m + 10))} m.`);
  renderOrbit();

  const list = visibleFrames().slice(-10).reverse();
  fill(
    byId("frames"),
    list.length
      ? table(list.map((f) => [f.time || "", `${f.status}${f.reason ? ` (${f.reason})` : ""}${f.horizontal_m != null ? `, ±${f.horizontal_m.toFixed(2)} m` : ""}, ${f.num_inliers} inliers, from ${f.source}`]))
      : el("p", { class: "dim" }, "No frames yet: localize from /app, or load a file of answers."),
  );
}

async function loadScene() {
  document.body.dataset.state = "loading";
  message(`loading map ${mapId} …`);
  const r = await call(`/v1/maps/${encodeURIComponent(mapId)}/scene`);
  if (!r.ok) {
    state.scene = null;
    message(r.status === 401 ? `${r.error} (type the API key above)` : r.error, true);
    document.body.dataset.state = "error";
    return;
  }
  const s = r.body;
  state.scene = s;
  setText(byId("map-name"), `${s.name} (${s.map})`);
  const sent = s.points.length / 3;
  fill(
    byId("map-info"),
    table([
      ["version", s.version],
      ["origin", `${s.origin.latitude.toFixed(7)}, ${s.origin.longitude.toFixed(7)}, ${s.origin.altitude.toFixed(1)} m`],
      ["reference cameras", String(s.cameras.length)],
      ["points", sent === s.num_points_total ? String(sent) : `${sent} of ${s.num_points_total}: ${s.subsample_rule}`],
      ["coverage radius", `${s.coverage.radius_m.toFixed(1)} m`],
    ]),
  );
  render();
  message("");
  document.body.dataset.points = String(sent);
  document.body.dataset.renderMs = String(Math.round(performance.now()));
  document.body.dataset.state = "ready";
}

function orbitControls() {
  const canvas = byId("orbit");
  let last = null;
  canvas.addEventListener("pointerdown", (e) => {
    last = [e.clientX, e.clientY];
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!last) return;
    state.yaw += (e.clientX - last[0]) * 0.01;
    state.pitch = Math.min(1.5, Math.max(0.05, state.pitch + (e.clientY - last[1]) * 0.01));
    last = [e.clientX, e.clientY];
    renderOrbit();
  });
  canvas.addEventListener("pointerup", () => (last = null));
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    state.distance *= Math.exp(e.deltaY * 0.001);
    renderOrbit();
  });
}

function main() {
  bindKeyField(byId("api-key"), loadScene);
  byId("frames-file").addEventListener("change", async (e) => {
    const file = e.target.files[0];
    if (!file) return;
    try {
      state.fileFrames = frames.framesOfText(await file.text(), file.name).filter((f) => !f.map || f.map === mapId);
      message(`${state.fileFrames.length} frames from ${file.name}`);
    } catch (err) {
      message(`${file.name}: ${err.message}`, true);
    }
    render();
  });
  byId("clear-frames").addEventListener("click", () => {
    frames.clear();
    state.fileFrames = [];
    render();
  });
  window.addEventListener("storage", (e) => {
    if (e.key === frames.STORE_KEY) render();
  });
  orbitControls();
  loadScene();
}

main();
