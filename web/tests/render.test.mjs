import test from "node:test";
import assert from "node:assert/strict";
import { enuOfGeodetic, frustum, orbitView, splatPoints, topDownView } from "../render.js";
import { frameOf, framesOfText } from "../frames.js";

const close = (a, b, tol, what) => assert.ok(Math.abs(a - b) <= tol, `${what}: ${a} vs ${b}`);

test("top-down view fits the grown camera box, North up", () => {
  // 40 × 20 m box: margin 0.25·40 + 5 = 15 m → 70 × 50 m into 700 × 700 px: 10 px/m.
  const v = topDownView([0, 0, 40, 20], 700, 700);
  close(v.scale, 10, 1e-12, "scale");
  const [u, w] = v.project([20, 10, 0]);
  close(u, 350, 1e-9, "centre u");
  close(w, 350, 1e-9, "centre v");
  const [u2, w2] = v.project([30, 20, 5]);
  assert.ok(u2 > u && w2 < w, "East is right and North is up");
});

test("orbit view puts the target in the middle and in front", () => {
  const v = orbitView([1, 2, 3], 50, 0.3, 0.7, 640, 480);
  const [u, w, z] = v.project([1, 2, 3]);
  close(u, 320, 1e-9, "u");
  close(w, 240, 1e-9, "v");
  close(z, 50, 1e-9, "depth");
  // Looking down at 0.7 rad, a point above the target is higher on screen.
  assert.ok(v.project([1, 2, 8])[1] < 240);
});

test("frustum corners are at the given depth in front of the camera", () => {
  const f = frustum({ rotation_wxyz: [1, 0, 0, 0], translation: [0, 0, 0] }, [100, 100, 50, 40], 100, 80, 2);
  assert.deepEqual(f.centre.map((x) => x + 0), [0, 0, 0]);
  for (const c of f.corners) close(c[2], 2, 1e-12, "depth");
  close(f.corners[0][0], -1, 1e-12, "left");
  close(f.corners[2][1], 0.8, 1e-12, "bottom");
});

test("points land on their pixel with their colour", () => {
  const image = { width: 10, height: 10, data: new Uint8ClampedArray(400) };
  const view = { project: (p) => [p[0], p[1], 1] };
  splatPoints(image, view, [3, 4, 0, -5, 0, 0], [10, 20, 30, 1, 2, 3]);
  const k = (4 * 10 + 3) * 4;
  assert.deepEqual([...image.data.slice(k, k + 4)], [10, 20, 30, 255]);
  assert.equal(image.data.filter((x) => x !== 0).length, 16, "one 2×2 splat, the off-canvas point dropped");
});

test("ENU of a fix: 0.001° North at 55.7° is about 111.3 m", () => {
  const o = { latitude: 55.7, longitude: 13.2, altitude: 40 };
  const e = enuOfGeodetic(o, 55.701, 13.2, 40);
  close(e[0], 0, 1e-6, "east");
  close(e[1], 111.3, 0.2, "north");
  close(e[2], 0, 0.01, "up");
  close(enuOfGeodetic(o, 55.7, 13.201, 40)[0], 62.8, 0.2, "east");
});

test("frames from a file: answers, arrays and queries.jsonl", () => {
  const answer = { status: "LOCALIZED", map: "lund", cam_from_world: { rotation_wxyz: [1, 0, 0, 0], translation: [0, 0, 0] }, accuracy: { horizontal_m: 0.3 }, inliers: { num_inliers: 99 } };
  assert.equal(framesOfText(JSON.stringify(answer), "f")[0].horizontal_m, 0.3);
  assert.equal(framesOfText(JSON.stringify([answer, answer]), "f").length, 2);
  const q = { id: "lund/day/03.jpg", gt: { cam_from_world: answer.cam_from_world }, request: { map: "lund", gps: { latitude: 1, longitude: 2 } } };
  const lines = `${JSON.stringify(q)}\n${JSON.stringify(q)}\n`;
  const got = framesOfText(lines, "queries.jsonl");
  assert.equal(got.length, 2);
  assert.equal(got[0].status, "GROUND_TRUTH");
  assert.throws(() => framesOfText('{"x": 1}', "bad"), /neither/);
  // A fix without altitude stays without one (the viewer then puts it at the map origin's).
  assert.equal(frameOf({ status: "NOT_LOCALIZED" }, { latitude: 1, longitude: 2 }, "app").gps.altitude, null);
});
