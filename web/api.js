// The pages' one way to the server: the public API, with the key the user typed. Keys live in
// sessionStorage (gone with the tab), never in the URL.

const KEY_STORE = "sensloc.api_key";

export function apiKey() {
  return sessionStorage.getItem(KEY_STORE) || "";
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_STORE, key);
  else sessionStorage.removeItem(KEY_STORE);
}

/** Fills the page's key field from the tab's store and keeps the store in step; `onChange`
 * reloads what the key gates. */
export function bindKeyField(input, onChange) {
  input.value = apiKey();
  input.addEventListener("change", () => {
    setApiKey(input.value.trim());
    onChange();
  });
}

/** `{ok, status, body}`, where body is the parsed JSON (or null), and `error` the server's
 * `ErrorBody` message when it sent one. Never throws for HTTP errors. */
export async function call(path, init = {}) {
  const headers = new Headers(init.headers || {});
  const key = apiKey();
  if (key) headers.set("x-api-key", key);
  let response;
  try {
    response = await fetch(path, { ...init, headers, cache: "no-store" });
  } catch (e) {
    return { ok: false, status: 0, body: null, error: `network error: ${e.message}` };
  }
  let body = null;
  try {
    body = await response.json();
  } catch {
    body = null;
  }
  const error = response.ok ? null : body?.error?.message || `HTTP ${response.status}`;
  return { ok: response.ok, status: response.status, body, error };
}

/** POST /v1/localize (or /v1/maps/{id}/localize) as multipart: `image` JPEG + `metadata` JSON. */
export function localize(jpeg, metadata, mapId) {
  const form = new FormData();
  form.append("image", jpeg, "frame.jpg");
  form.append("metadata", new Blob([JSON.stringify(metadata)], { type: "application/json" }));
  const path = mapId ? `/v1/maps/${encodeURIComponent(mapId)}/localize` : "/v1/localize";
  return call(path, { method: "POST", body: form });
}
