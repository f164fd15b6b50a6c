// Browser sensors → the project's conventions (README "Conventions").
//
// DeviceOrientationEvent (W3C): alpha, beta, gamma in degrees are the intrinsic Z-X'-Y''
// rotation R = Rz(alpha) Rx(beta) Ry(gamma) taking device coordinates to Earth coordinates,
// with the device frame x right along the screen, y up along the screen, z out of the screen
// towards the user, and the Earth frame x East, y North, z Up. alpha is counter-clockwise:
// with "absolute" events it is measured from North.
//
// The rear camera looks out of the back of the phone (device -z). Its image is shown upright
// on the screen, so for a screen turned by `screenAngle` (screen.orientation.angle, counter-
// clockwise) the image axes are the screen's axes turned by -screenAngle about device z:
//   x_img = (cos a, -sin a, 0), y_img (down) = (-sin a, -cos a, 0), z_img = (0, 0, -1).
// The project's camera frame is x right, y down, z forward (COLMAP); `gravity` is the unit
// down direction in it and `heading` the optical axis' azimuth clockwise from true North.

const DEG = Math.PI / 180;

/** 3×3 matrices are row-major arrays of rows. */
export function matMul(a, b) {
  return a.map((row) => [0, 1, 2].map((j) => row[0] * b[0][j] + row[1] * b[1][j] + row[2] * b[2][j]));
}

export function transpose(m) {
  return [0, 1, 2].map((i) => [m[0][i], m[1][i], m[2][i]]);
}

export function apply(m, v) {
  return m.map((row) => row[0] * v[0] + row[1] * v[1] + row[2] * v[2]);
}

/** Earth-from-device rotation of a DeviceOrientationEvent's angles (degrees). */
export function earthFromDevice(alpha, beta, gamma) {
  const [ca, sa] = [Math.cos(alpha * DEG), Math.sin(alpha * DEG)];
  const [cb, sb] = [Math.cos(beta * DEG), Math.sin(beta * DEG)];
  const [cg, sg] = [Math.cos(gamma * DEG), Math.sin(gamma * DEG)];
  const rz = [[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]];
  const rx = [[1, 0, 0], [0, cb, -sb], [0, sb, cb]];
  const ry = [[cg, 0, sg], [0, 1, 0], [-sg, 0, cg]];
  return matMul(matMul(rz, rx), ry);
}

/** Device-from-camera rotation (columns: the image axes in device coordinates). */
export function deviceFromCamera(screenAngle = 0) {
  const [c, s] = [Math.cos(screenAngle * DEG), Math.sin(screenAngle * DEG)];
  return [
    [c, -s, 0],
    [-s, -c, 0],
    [0, 0, -1],
  ];
}

/** Below this horizontal share of the optical axis (about 10° from vertical) the heading is
 * undefined and left out, as every measurement may be missing. */
const MIN_HORIZONTAL = Math.sin(10 * DEG);

/**
 * The project's sensor prior from one orientation reading: `gravity` (unit, down, camera frame)
 * and `heading` (degrees, clockwise from North; null when the camera looks nearly straight up
 * or down). `alpha` must be absolute (from North) for the heading to mean anything.
 */
export function priorFromOrientation(alpha, beta, gamma, screenAngle = 0) {
  const earthFromCam = matMul(earthFromDevice(alpha, beta, gamma), deviceFromCamera(screenAngle));
  const camFromEarth = transpose(earthFromCam);
  const gravity = apply(camFromEarth, [0, 0, -1]);
  const axis = apply(earthFromCam, [0, 0, 1]);
  const horizontal = Math.hypot(axis[0], axis[1]);
  const heading = horizontal < MIN_HORIZONTAL ? null : ((Math.atan2(axis[0], axis[1]) / DEG) % 360 + 360) % 360;
  return { gravity, heading };
}

function normalize(v) {
  const n = Math.hypot(...v);
  return v.map((x) => x / n);
}

function cross(a, b) {
  return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
}

/**
 * Earth-from-camera rotation from the prior (gravity in the camera frame, heading in degrees):
 * the rows are East, North and Up written in camera coordinates.
 */
export function earthFromCameraOfPrior(gravity, heading) {
  const up = normalize(gravity).map((x) => -x);
  const along = up[2];
  const f = normalize([-along * up[0], -along * up[1], 1 - along * up[2]]); // optical axis, levelled
  const r = cross(f, up); // azimuth heading + 90°
  const [c, s] = [Math.cos(heading * DEG), Math.sin(heading * DEG)];
  const north = [0, 1, 2].map((i) => c * f[i] - s * r[i]);
  const east = [0, 1, 2].map((i) => s * f[i] + c * r[i]);
  return [east, north, up];
}

/**
 * The inverse of `priorFromOrientation`: the DeviceOrientationEvent angles (W3C ranges: alpha
 * [0, 360), beta [-180, 180), gamma [-90, 90)) that a phone in portrait-or-turned screen
 * orientation reports when its camera has this prior. Tests drive the page with it.
 */
export function orientationFromPrior(gravity, heading, screenAngle = 0) {
  const r = matMul(earthFromCameraOfPrior(gravity, heading), transpose(deviceFromCamera(screenAngle)));
  // gamma in [-90°, 90°] keeps cos(gamma) ≥ 0, so the sign of cos(beta) is that of r22.
  const sign = r[2][2] < 0 ? -1 : 1;
  const gamma = Math.atan2(-sign * r[2][0], sign * r[2][2]);
  const cg = Math.cos(gamma);
  const cb = Math.abs(cg) > 1e-9 ? r[2][2] / cg : -r[2][0] / Math.sin(gamma);
  const beta = Math.atan2(r[2][1], cb);
  const alpha = Math.atan2(-r[0][1] / cb, r[1][1] / cb);
  const wrap = (x, lo) => ((((x - lo) % 360) + 360) % 360) + lo;
  return { alpha: wrap(alpha / DEG, 0), beta: wrap(beta / DEG, -180), gamma: gamma / DEG };
}

/**
 * The absolute alpha of an orientation event: `webkitCompassHeading` (iOS: clockwise from
 * magnetic North) when present, else alpha itself when the event is absolute (Chrome's
 * `deviceorientationabsolute`), else null (relative alpha says nothing about North).
 */
export function absoluteAlpha(event) {
  if (typeof event.webkitCompassHeading === "number" && Number.isFinite(event.webkitCompassHeading)) {
    return (360 - event.webkitCompassHeading) % 360;
  }
  if (event.absolute && typeof event.alpha === "number") return event.alpha;
  return null;
}

/** Default field of view along the image's long side: a phone's main camera (26 mm equivalent
 * on a 4:3 sensor gives 67°). No browser reports the lens, so the page lets the user edit it. */
export const DEFAULT_LONG_SIDE_FOV_DEG = 67;

/** A COLMAP SIMPLE_PINHOLE camera for a frame of `width`×`height` pixels whose long side spans
 * `fovDeg` degrees. */
export function cameraFromFov(width, height, fovDeg) {
  const f = Math.max(width, height) / 2 / Math.tan((fovDeg * DEG) / 2);
  return { model: "SIMPLE_PINHOLE", width, height, params: [f, width / 2, height / 2] };
}

/** The long-side field of view (degrees) of a COLMAP camera's focal length. */
export function fovOfFocal(width, height, focal) {
  return (2 * Math.atan(Math.max(width, height) / 2 / focal)) / DEG;
}

/** cam_from_world {rotation_wxyz, translation} → world-from-camera rotation and centre. */
export function poseCentre(camFromWorld) {
  const [w, x, y, z] = camFromWorld.rotation_wxyz;
  const r = [
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ];
  const rt = transpose(r);
  const t = camFromWorld.translation;
  const c = apply(rt, t).map((v) => -v);
  return { worldFromCam: rt, centre: c };
}
