// The capture page: camera (getUserMedia), position (Geolocation API), heading and gravity
// (DeviceOrientationEvent) → `POST /v1/localize` at a chosen rate, showing each answer.

import { bindKeyField, call, localize } from "./api.js";
import { absoluteAlpha, cameraFromFov, DEFAULT_LONG_SIDE_FOV_DEG, priorFromOrientation } from "./conventions.js";
import { byId, fill, message, setText, table } from "./dom.js";
import * as frames from "./frames.js";

/** Frames are sent at most this long on their long side (the server's feature network runs at
 * 800 px by default; more only costs upload time). */
const MAX_SEND_SIDE = 1280;

const sensors = { gps: null, orientation: null, gpsError: "", orientationSource: "" };
const run = { timer: null, busy: false };

function screenAngle() {
  const a = screen.orientation?.angle ?? window.orientation ?? 0;
  return Number.isFinite(a) ? a : 0;
}

function showSensors() {
  const g = sensors.gps;
  const o = sensors.orientation;
  // Gravity does not depend on alpha; the heading means something only with an absolute one.
  const prior = o ? priorFromOrientation(o.alpha ?? 0, o.beta, o.gamma, screenAngle()) : null;
  const gravity = prior?.gravity;
  const heading = o?.alpha != null ? prior.heading : null;
  fill(
    byId("sensors"),
    table([
      ["GPS", g ? `${g.latitude.toFixed(7)}, ${g.longitude.toFixed(7)} ±${g.horizontal_accuracy_m?.toFixed(1) ?? "?"} m` : sensors.gpsError || "waiting"],
      ["heading", heading != null ? `${heading.toFixed(1)}° (${sensors.orientationSource})` : o ? "no absolute heading from this browser" : "waiting"],
      ["gravity (camera)", gravity ? gravity.map((v) => v.toFixed(3)).join(", ") : "waiting"],
    ]),
  );
}

function watchSensors() {
  if ("geolocation" in navigator) {
    navigator.geolocation.watchPosition(
      (p) => {
        const c = p.coords;
        sensors.gps = {
          latitude: c.latitude,
          longitude: c.longitude,
          ...(c.altitude != null ? { altitude: c.altitude } : {}),
          ...(c.accuracy != null ? { horizontal_accuracy_m: c.accuracy } : {}),
          ...(c.altitudeAccuracy != null && c.altitude != null ? { vertical_accuracy_m: c.altitudeAccuracy } : {}),
        };
        showSensors();
      },
      (e) => {
        sensors.gpsError = `no position: ${e.message}`;
        showSensors();
      },
      { enableHighAccuracy: true, maximumAge: 2000 },
    );
  } else {
    sensors.gpsError = "this browser has no Geolocation API";
  }
  const onOrientation = (e) => {
    if (e.beta == null || e.gamma == null) return;
    const alpha = absoluteAlpha(e);
    // An absolute reading wins; a relative one only fills in while none has come.
    if (alpha == null && sensors.orientation?.alpha != null) {
      sensors.orientation = { ...sensors.orientation, beta: e.beta, gamma: e.gamma };
    } else {
      sensors.orientation = { alpha, beta: e.beta, gamma: e.gamma, accuracy: Number.isFinite(e.webkitCompassAccuracy) && e.webkitCompassAccuracy >= 0 ? e.webkitCompassAccuracy : null };
      sensors.orientationSource = typeof e.webkitCompassHeading === "number" ? "compass, magnetic North" : "absolute orientation";
    }
    showSensors();
  };
  window.addEventListener("deviceorientationabsolute", onOrientation);
  window.addEventListener("deviceorientation", onOrientation);
}

/** The request metadata for a frame of `width`×`height` pixels, from the latest readings. */
function metadata(width, height) {
  const fov = Number(byId("fov").value) || DEFAULT_LONG_SIDE_FOV_DEG;
  const meta = { camera: cameraFromFov(width, height, fov), capture_time: new Date().toISOString() };
  if (sensors.gps) meta.gps = sensors.gps;
  const o = sensors.orientation;
  if (o) {
    const { gravity, heading } = priorFromOrientation(o.alpha ?? 0, o.beta, o.gamma, screenAngle());
    meta.gravity = { x: gravity[0], y: gravity[1], z: gravity[2] };
    if (o.alpha != null && heading != null) {
      meta.heading = { degrees: heading, ...(o.accuracy != null ? { accuracy_deg: Math.min(o.accuracy, 360) } : {}) };
    }
  }
  const map = byId("map").value;
  if (map) meta.map = map;
  return meta;
}

/** The current video frame as a JPEG, at most MAX_SEND_SIDE on its long side. */
async function capture() {
  const video = byId("video");
  const [w0, h0] = [video.videoWidth, video.videoHeight];
  if (!w0 || !h0) throw new Error("the camera has not delivered a frame yet");
  const s = Math.min(1, MAX_SEND_SIDE / Math.max(w0, h0));
  const [width, height] = [Math.round(w0 * s), Math.round(h0 * s)];
  const canvas = document.createElement("canvas");
  [canvas.width, canvas.height] = [width, height];
  canvas.getContext("2d").drawImage(video, 0, 0, width, height);
  const blob = await new Promise((resolve) => canvas.toBlob(resolve, "image/jpeg", 0.9));
  return { blob, width, height };
}

function showAnswer(r, roundTripMs) {
  const body = r.body || {};
  const status = r.ok ? body.status : "ERROR";
  const box = byId("status");
  setText(box, r.ok ? `${status}${body.reason ? ` (${body.reason})` : ""}` : `ERROR ${r.status}: ${r.error}`);
  box.className = `status ${["LOCALIZED", "NOT_LOCALIZED"].includes(status) ? status : "ERROR"}`;
  const rows = [];
  if (r.ok) {
    const a = body.accuracy;
    const i = body.inliers || {};
    rows.push(["map", `${body.map} (${body.map_version})`]);
    if (body.matcher) rows.push(["matcher", body.matcher]);
    if (a) rows.push(["accuracy", `±${a.horizontal_m.toFixed(2)} m horizontal, ±${a.vertical_m.toFixed(2)} m vertical, ±${a.heading_deg.toFixed(2)}° heading`]);
    rows.push(["inliers", `${i.num_inliers} of ${i.num_matches} matches (${((i.inlier_ratio || 0) * 100).toFixed(0)} %), median ${(i.median_reproj_error_px || 0).toFixed(2)} px`]);
    if (body.geo) rows.push(["position", `${body.geo.latitude.toFixed(7)}, ${body.geo.longitude.toFixed(7)}, ${body.geo.altitude.toFixed(2)} m; heading ${body.geo.heading_deg.toFixed(1)}°`]);
    byId("viewer-link").setAttribute("href", `/maps/${encodeURIComponent(body.map)}/view`);
  }
  fill(byId("answer"), table(rows));
  const timing = Object.entries(body.timing_ms || {}).map(([k, v]) => [k, Number(v).toFixed(1)]);
  timing.push(["round trip (this page)", roundTripMs.toFixed(1)]);
  fill(byId("timing"), table(timing));
  setText(byId("raw"), JSON.stringify(r.body, null, 2));
  document.body.dataset.status = status;
  document.body.dataset.state = "answered";
}

async function localizeOnce() {
  if (run.busy) return;
  run.busy = true;
  try {
    const { blob, width, height } = await capture();
    const meta = metadata(width, height);
    const t0 = performance.now();
    const r = await localize(blob, meta, meta.map);
    showAnswer(r, performance.now() - t0);
    if (r.ok) frames.append(frames.frameOf(r.body, meta.gps, "app"));
  } catch (e) {
    message(e.message, true);
  } finally {
    run.busy = false;
  }
}

async function loadMaps() {
  const r = await call("/v1/maps");
  const select = byId("map");
  const keep = select.value;
  fill(select, new Option("by GPS", ""));
  if (!r.ok) {
    message(r.status === 401 ? `${r.error} (type the API key above)` : r.error, true);
    return;
  }
  message("");
  for (const m of r.body.maps) select.append(new Option(`${m.name} (${m.id})`, m.id));
  select.value = keep;
}

async function start() {
  // iOS asks for motion-sensor permission, and only inside a user gesture.
  for (const E of [globalThis.DeviceOrientationEvent, globalThis.DeviceMotionEvent]) {
    if (typeof E?.requestPermission === "function") {
      try {
        await E.requestPermission();
      } catch {
        /* refused: the frame goes without heading and gravity */
      }
    }
  }
  watchSensors();
  try {
    const stream = await navigator.mediaDevices.getUserMedia({ video: { facingMode: { ideal: "environment" }, width: { ideal: 1280 } }, audio: false });
    byId("video").srcObject = stream;
    byId("once").disabled = false;
    byId("run").disabled = false;
    byId("start").disabled = true;
    document.body.dataset.state = "capturing";
    message("");
  } catch (e) {
    message(`no camera: ${e.message} (the page needs https:// or localhost, and camera permission)`, true);
  }
}

function toggleRun() {
  const button = byId("run");
  if (run.timer) {
    clearInterval(run.timer);
    run.timer = null;
    setText(button, "Localize continuously");
    return;
  }
  const every = Number(byId("interval").value) * 1000;
  run.timer = setInterval(localizeOnce, every);
  localizeOnce();
  setText(button, "Stop");
}

function main() {
  bindKeyField(byId("api-key"), loadMaps);
  byId("fov").value = String(DEFAULT_LONG_SIDE_FOV_DEG);
  byId("start").addEventListener("click", start);
  byId("once").addEventListener("click", localizeOnce);
  byId("run").addEventListener("click", toggleRun);
  showSensors();
  loadMaps();
}

main();
