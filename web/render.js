// The viewer's geometry: map frame (metres, East-North-Up) → canvas pixels, for the top-down
// view and the orbiting 3-D view, and the frustum outlines both draw. Pure functions, so that
// tests (Node and the browser test) can compute where a camera must appear.

import { apply, poseCentre } from "./conventions.js";

/** Top-down view: the reference cameras' box grown by a quarter of its larger side plus 5 m on
 * every side, fit into the canvas with the aspect kept and centred, North up. */
export function topDownView(boxXy, width, height) {
  const [x0, y0, x1, y1] = boxXy;
  const margin = 0.25 * Math.max(x1 - x0, y1 - y0) + 5;
  const [w, h] = [x1 - x0 + 2 * margin, y1 - y0 + 2 * margin];
  const scale = Math.min(width / w, height / h); // pixels per metre
  const [cx, cy] = [(x0 + x1) / 2, (y0 + y1) / 2];
  return {
    scale,
    project: (p) => [width / 2 + (p[0] - cx) * scale, height / 2 - (p[1] - cy) * scale, 1],
  };
}

/** Orbit view: a pinhole looking at `target` from `distance` metres, turned by `yaw` (about Up,
 * from North, clockwise) and `pitch` (down from the horizon), focal 0.9 × the canvas' larger
 * side. `project` gives [u, v, depth]; depth ≤ 0 is behind the eye. */
export function orbitView(target, distance, yaw, pitch, width, height) {
  const [cy, sy, cp, sp] = [Math.cos(yaw), Math.sin(yaw), Math.cos(pitch), Math.sin(pitch)];
  const forward = [sy * cp, cy * cp, -sp];
  const right = [cy, -sy, 0];
  const down = [forward[1] * right[2] - forward[2] * right[1], forward[2] * right[0] - forward[0] * right[2], forward[0] * right[1] - forward[1] * right[0]];
  const eye = target.map((t, i) => t - distance * forward[i]);
  const f = 0.9 * Math.max(width, height);
  return {
    scale: f / distance,
    eye,
    project: (p) => {
      const d = [p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]];
      const z = d[0] * forward[0] + d[1] * forward[1] + d[2] * forward[2];
      const x = d[0] * right[0] + d[1] * right[1] + d[2] * right[2];
      const y = d[0] * down[0] + d[1] * down[1] + d[2] * down[2];
      return [width / 2 + (f * x) / z, height / 2 + (f * y) / z, z];
    },
  };
}

/** The map-frame apex and four far corners of a camera's frustum at `depth` metres. */
export function frustum(camFromWorld, pinhole, width, height, depth) {
  const { worldFromCam, centre } = poseCentre(camFromWorld);
  const [fx, fy, cx, cy] = pinhole;
  const corners = [[0, 0], [width, 0], [width, height], [0, height]].map(([u, v]) => {
    const ray = [((u - cx) / fx) * depth, ((v - cy) / fy) * depth, depth];
    return apply(worldFromCam, ray).map((x, i) => x + centre[i]);
  });
  return { centre, corners };
}

/** Splats points (flat xyz, flat rgb) into an ImageData as 2×2 squares. No depth test: later
 * points overwrite earlier ones, invisible at map densities and O(n). */
export function splatPoints(image, view, points, colors) {
  const { width, height } = image;
  const px = new Uint32Array(image.data.buffer);
  const n = points.length / 3;
  for (let i = 0; i < n; i++) {
    const [u, v, z] = view.project([points[3 * i], points[3 * i + 1], points[3 * i + 2]]);
    if (!(z > 0)) continue;
    const x = Math.floor(u), y = Math.floor(v);
    if (x < 0 || y < 0 || x >= width - 1 || y >= height - 1) continue;
    const c = (255 << 24) | (colors[3 * i + 2] << 16) | (colors[3 * i + 1] << 8) | colors[3 * i];
    const k = y * width + x;
    px[k] = c;
    px[k + 1] = c;
    px[k + width] = c;
    px[k + width + 1] = c;
  }
}

/** The map-frame position of a WGS84 fix, in the East-North-Up frame about `origin`. */
export function enuOfGeodetic(origin, latitude, longitude, altitude) {
  const ecef = (lat, lon, h) => {
    const [a, e2] = [6378137.0, 6.69437999014e-3];
    const [phi, lam] = [(lat * Math.PI) / 180, (lon * Math.PI) / 180];
    const n = a / Math.sqrt(1 - e2 * Math.sin(phi) ** 2);
    return [(n + h) * Math.cos(phi) * Math.cos(lam), (n + h) * Math.cos(phi) * Math.sin(lam), (n * (1 - e2) + h) * Math.sin(phi)];
  };
  const o = ecef(origin.latitude, origin.longitude, origin.altitude);
  const p = ecef(latitude, longitude, altitude);
  const d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
  const [phi, lam] = [(origin.latitude * Math.PI) / 180, (origin.longitude * Math.PI) / 180];
  const enuFromEcef = [
    [-Math.sin(lam), Math.cos(lam), 0],
    [-Math.sin(phi) * Math.cos(lam), -Math.sin(phi) * Math.sin(lam), Math.cos(phi)],
    [Math.cos(phi) * Math.cos(lam), Math.cos(phi) * Math.sin(lam), Math.sin(phi)],
  ];
  return apply(enuFromEcef, d);
}
