// Localized frames shared between the capture page and the viewer of the same origin: the
// capture page appends each answer here, and the viewer redraws on the `storage` event, so a
// viewer open in another tab follows the phone live.

const STORE = "sensloc.frames";
/** Frames kept per map (oldest dropped first). */
export const MAX_FRAMES = 200;

/** One frame as the viewer draws it, from a `/v1/localize` answer and the request's GPS. */
export function frameOf(result, gps, source) {
  return {
    time: new Date().toISOString(),
    source,
    map: result.map || "",
    status: result.status || "NOT_LOCALIZED",
    reason: result.reason || "",
    cam_from_world: result.cam_from_world || null,
    horizontal_m: result.accuracy?.horizontal_m ?? null,
    num_inliers: result.inliers?.num_inliers ?? 0,
    gps: gps ? { latitude: gps.latitude, longitude: gps.longitude, altitude: gps.altitude ?? null, horizontal_accuracy_m: gps.horizontal_accuracy_m ?? null } : null,
  };
}

export function load() {
  try {
    const v = JSON.parse(localStorage.getItem(STORE) || "[]");
    return Array.isArray(v) ? v : [];
  } catch {
    return [];
  }
}

export function append(frame) {
  const all = load().concat([frame]);
  const keep = all.filter((f) => f.map === frame.map).slice(-MAX_FRAMES);
  const others = all.filter((f) => f.map !== frame.map);
  localStorage.setItem(STORE, JSON.stringify(others.concat(keep)));
}

export function clear() {
  localStorage.removeItem(STORE);
}

export const STORE_KEY = STORE;

/**
 * Frames from a file: a `/v1/localize` answer, an array of them, JSON lines of them, or a
 * `queries.jsonl` (its ground truth `gt.cam_from_world` drawn with status GROUND_TRUTH).
 */
export function framesOfText(text, source) {
  const trimmed = text.trim();
  let items;
  if (trimmed.startsWith("[")) items = JSON.parse(trimmed);
  else if (trimmed.startsWith("{") && !trimmed.includes("\n")) items = [JSON.parse(trimmed)];
  else items = trimmed.split("\n").filter((l) => l.trim()).map((l) => JSON.parse(l));
  return items.map((it) => {
    if (it.cam_from_world || it.status) return frameOf(it, null, source);
    if (it.gt?.cam_from_world) {
      const gps = it.request?.gps || null;
      return { ...frameOf({ status: "GROUND_TRUTH", cam_from_world: it.gt.cam_from_world, map: it.request?.map || "" }, gps, source), id: it.id || "" };
    }
    throw new Error("a line is neither a localize answer nor a queries.jsonl query");
  });
}
