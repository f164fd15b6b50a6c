// Unit tests of the sensor conversions: `node --test web/tests/`.
import test from "node:test";
import assert from "node:assert/strict";
import { cameraFromFov, fovOfFocal, orientationFromPrior, poseCentre, priorFromOrientation } from "../conventions.js";

const close = (a, b, tol, what) => assert.ok(Math.abs(a - b) <= tol, `${what}: ${a} vs ${b}`);
const closeVec = (a, b, tol, what) => a.forEach((v, i) => close(v, b[i], tol, `${what}[${i}]`));

test("an upright phone in portrait looks along its top's azimuth, gravity down the image", () => {
  // alpha 0: the device's top points North when flat; upright (beta 90) the camera looks North.
  let p = priorFromOrientation(0, 90, 0);
  closeVec(p.gravity, [0, 1, 0], 1e-12, "gravity");
  close(p.heading, 0, 1e-9, "heading");
  // alpha is counter-clockwise: 90 turns the camera to the West, 270 to the East.
  close(priorFromOrientation(90, 90, 0).heading, 270, 1e-9, "west");
  close(priorFromOrientation(270, 90, 0).heading, 90, 1e-9, "east");
});

test("tilting the phone back raises the optical axis: gravity gains a forward (+z) part", () => {
  // beta 60: the top leans away from the user by 30°, so the camera looks 30° below the horizon.
  const p = priorFromOrientation(0, 60, 0);
  closeVec(p.gravity, [0, Math.cos(Math.PI / 6), Math.sin(Math.PI / 6)], 1e-12, "gravity");
  close(p.heading, 0, 1e-9, "heading");
});

test("a phone flat on its back looks straight down: no heading, gravity along the optical axis", () => {
  const p = priorFromOrientation(123, 0, 0);
  closeVec(p.gravity, [0, 0, 1], 1e-12, "gravity");
  assert.equal(p.heading, null);
});

test("landscape: the image turns with the screen", () => {
  // Upright phone turned counter-clockwise onto its left side (gamma -90 in W3C terms) with the
  // screen at 90°: the image's down is still the world's down.
  const p = priorFromOrientation(0, 0, -90, 90);
  closeVec(p.gravity, [0, 1, 0], 1e-12, "gravity");
  // Without telling it the screen turned, gravity would point along the image's x.
  const wrong = priorFromOrientation(0, 0, -90, 0);
  close(Math.abs(wrong.gravity[0]), 1, 1e-12, "unturned");
});

test("orientationFromPrior inverts priorFromOrientation", () => {
  for (const [a, b, g, s] of [[10, 80, 5, 0], [200, 95, -20, 0], [300, 45, 30, 0], [35, 10, -80, 90], [120, 70, 60, 270], [359, 135, -45, 0]]) {
    const p = priorFromOrientation(a, b, g, s);
    const o = orientationFromPrior(p.gravity, p.heading, s);
    const q = priorFromOrientation(o.alpha, o.beta, o.gamma, s);
    closeVec(q.gravity, p.gravity, 1e-9, `gravity of ${[a, b, g, s]}`);
    close(((q.heading - p.heading + 540) % 360) - 180, 0, 1e-7, `heading of ${[a, b, g, s]}`);
    assert.ok(o.alpha >= 0 && o.alpha < 360 && o.beta >= -180 && o.beta < 180 && o.gamma >= -90 && o.gamma <= 90, JSON.stringify(o));
  }
});

test("the prior of a demo query survives the round trip through device angles", () => {
  // maps/lund/queries/queries.jsonl, lund/day/03.jpg.
  const g = [-0.0646126249916288, 0.9972423857195674, -0.03650798290835999];
  const o = orientationFromPrior(g, 342.17179172750383);
  const p = priorFromOrientation(o.alpha, o.beta, o.gamma);
  const n = Math.hypot(...g);
  closeVec(p.gravity, g.map((v) => v / n), 1e-9, "gravity");
  close(p.heading, 342.17179172750383, 1e-7, "heading");
});

test("intrinsics from the long side's field of view", () => {
  const c = cameraFromFov(1024, 768, 90);
  assert.equal(c.model, "SIMPLE_PINHOLE");
  closeVec(c.params, [512, 512, 384], 1e-9, "params");
  close(cameraFromFov(768, 1024, 90).params[0], 512, 1e-9, "portrait");
  close(fovOfFocal(1024, 768, 740.13), 69.35, 0.01, "lund");
});

test("pose centre is -R^T t", () => {
  // 90° about z: R maps x to y.
  const h = Math.SQRT1_2;
  const { centre } = poseCentre({ rotation_wxyz: [h, 0, 0, h], translation: [1, 2, 3] });
  // R^T t = (2, -1, 3).
  closeVec(centre, [-2, 1, -3], 1e-12, "centre");
});
