#!/usr/bin/env python3
"""The browser client in a real browser: Debian's headless Chromium, driven by Playwright
(the Python package; it never downloads a browser here, it is pointed at /usr/bin/chromium).

Against a real `sensloc serve` on loopback (API keys on):
  1. /app with a fake camera that plays a demo query (a y4m made from maps/lund/queries/03.jpg),
     geolocation and device orientation overridden through the DevTools protocol with that
     query's GPS, heading and gravity: the page must reach LOCALIZED within 5 s;
  2. /maps/lund/view: the frustum of that answer must be drawn where the server's pose puts it
     (the top-down fit rule recomputed here from the scene JSON, within 3 px on the 640×560
     canvas), and the 1,649 points rendered within 1 s;
  3. a 1M-point `map synth` bundle (subsampled by the server) rendered within 3 s;
  4. security: an unknown-map id made of HTML is shown as text; inline script is blocked by the
     Content-Security-Policy; no key, no scene.
Screenshots go to docs/ (--screenshots DIR). Figures are printed.

  .venv/bin/python tests/browser/test_web.py --bin target/debug/sensloc
"""

import argparse
import json
import math
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

import numpy as np
from PIL import Image
from playwright.sync_api import sync_playwright

ROOT = pathlib.Path(__file__).resolve().parents[2]
KEY = "browser-test-key-0123456789"
STATUS_RGB = {"LOCALIZED": (34, 197, 94)}  # web/viewer.js COLOURS
CANVAS = (640, 560)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_y4m(jpeg, out, frames=3):
    """A y4m (I420, BT.601 limited range) of one image, which Chromium's fake camera loops."""
    rgb = np.asarray(Image.open(jpeg).convert("RGB"), dtype=np.float32)
    h, w = rgb.shape[:2]
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    y = 16 + 0.257 * r + 0.504 * g + 0.098 * b
    u = 128 - 0.148 * r - 0.291 * g + 0.439 * b
    v = 128 + 0.439 * r - 0.368 * g - 0.071 * b
    sub = lambda c: c.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
    planes = b"".join(np.clip(np.rint(p), 0, 255).astype(np.uint8).tobytes() for p in (y, sub(u), sub(v)))
    with open(out, "wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F10:1 Ip A1:1 C420jpeg\n".encode())
        for _ in range(frames):
            f.write(b"FRAME\n" + planes)
    return w, h


class Server:
    """`sensloc serve` on two free loopback ports, stopped on exit."""

    def __init__(self, binary, maps, keys_file):
        self.http, grpc = free_port(), free_port()
        self.base = f"http://127.0.0.1:{self.http}"
        self.proc = subprocess.Popen(
            [binary, "serve", "--maps", str(maps), "--http-addr", f"127.0.0.1:{self.http}", "--grpc-addr", f"127.0.0.1:{grpc}", "--api-keys-file", str(keys_file)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        deadline = time.time() + 180
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"the server exited: {self.proc.stderr.read().decode()[-2000:]}")
            try:
                with urllib.request.urlopen(self.base + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        return
            except (urllib.error.URLError, ConnectionError, OSError):
                pass
            time.sleep(0.3)
        raise SystemExit("the server did not become ready in 180 s")

    def get(self, path, key=KEY):
        req = urllib.request.Request(self.base + path, headers={"x-api-key": key} if key else {})
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, dict(r.headers), r.read()
        except urllib.error.HTTPError as e:
            return e.code, dict(e.headers), e.read()

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def expected_top_down_pixel(scene, centre):
    """The viewer's documented top-down rule (web/render.js topDownView), recomputed."""
    x0, y0, x1, y1 = scene["coverage"]["box_xy"]
    margin = 0.25 * max(x1 - x0, y1 - y0) + 5
    w, h = x1 - x0 + 2 * margin, y1 - y0 + 2 * margin
    scale = min(CANVAS[0] / w, CANVAS[1] / h)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return CANVAS[0] / 2 + (centre[0] - cx) * scale, CANVAS[1] / 2 - (centre[1] - cy) * scale


def device_quaternion(alpha, beta, gamma):
    """Rz(alpha) Rx(beta) Ry(gamma) (W3C device → Earth) as the sensor's {x, y, z, w}."""
    def about(axis, deg):
        h = math.radians(deg) / 2
        v = [0.0, 0.0, 0.0]
        v[axis] = math.sin(h)
        return (math.cos(h), *v)

    def mul(p, q):
        w1, x1, y1, z1 = p
        w2, x2, y2, z2 = q
        return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)

    w, x, y, z = mul(mul(about(2, alpha), about(0, beta)), about(1, gamma))
    return {"x": x, "y": y, "z": z, "w": w}


def centre_of(cam_from_world):
    w, x, y, z = cam_from_world["rotation_wxyz"]
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return -r.T @ np.array(cam_from_world["translation"])


def pixels(page, canvas, x, y, radius):
    return page.evaluate(
        """([id, x, y, r]) => {
            const c = document.getElementById(id);
            const d = c.getContext("2d").getImageData(x - r, y - r, 2 * r + 1, 2 * r + 1).data;
            const out = [];
            for (let i = 0; i < d.length; i += 4) out.push([d[i], d[i + 1], d[i + 2]]);
            return out;
        }""",
        [canvas, int(round(x)), int(round(y)), radius],
    )


def wait_ready(page, what, timeout_ms=15000):
    page.wait_for_function("() => ['ready', 'error'].includes(document.body.dataset.state)", timeout=timeout_ms)
    state = page.evaluate("() => document.body.dataset.state")
    if state != "ready":
        raise AssertionError(f"{what}: the viewer did not load: {page.text_content('#message')}")
    return float(page.evaluate("() => document.body.dataset.renderMs")), int(page.evaluate("() => document.body.dataset.points"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=str(ROOT / "target/debug/sensloc"))
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--screenshots", default=str(ROOT / "docs"))
    ap.add_argument("--synth-points", type=int, default=1_000_000)
    args = ap.parse_args()
    failures = []

    def check(ok, what):
        print(("ok   " if ok else "FAIL ") + what, flush=True)
        if not ok:
            failures.append(what)

    query = json.loads((ROOT / "maps/lund/queries/queries.jsonl").read_text().splitlines()[0])
    req = query["request"]
    work = pathlib.Path(tempfile.mkdtemp(prefix="sensloc-browser-"))
    keys = work / "keys.txt"
    keys.write_text(f"browser {KEY}\n")
    y4m = work / "query.y4m"
    width, height = write_y4m(ROOT / "maps/lund/queries" / query["image"], y4m)
    print(f"fake camera: {y4m} ({width}×{height}, from {query['id']})", flush=True)

    server = Server(args.bin, ROOT / "maps", keys)
    shots = pathlib.Path(args.screenshots)
    shots.mkdir(parents=True, exist_ok=True)
    try:
        # The pages: open, with the security headers; the data behind them: keyed.
        status, headers, _ = server.get("/app", key=None)
        csp = {k.lower(): v for k, v in headers.items()}.get("content-security-policy", "")
        check(status == 200 and "script-src 'self'" in csp and "'unsafe-inline'" not in csp, f"/app is served with a CSP without inline script ({csp!r})")
        check(server.get("/v1/maps/lund/scene", key=None)[0] == 401, "the scene needs the API key")

        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=args.chromium,
                headless=True,
                args=[
                    "--use-fake-device-for-media-stream",
                    f"--use-file-for-fake-video-capture={y4m}",
                    "--use-fake-ui-for-media-stream",
                    "--no-sandbox",
                ],
            )
            gps = req["gps"]
            context = browser.new_context(
                viewport={"width": 1400, "height": 1000},
                geolocation={"latitude": gps["latitude"], "longitude": gps["longitude"], "accuracy": gps["horizontal_accuracy_m"]},
                # Listing permissions denies the others: the motion sensors must be named too.
                permissions=["geolocation", "camera", "accelerometer", "gyroscope", "magnetometer"],
            )
            page = context.new_page()
            console = []
            page.on("console", lambda m: console.append(m.text))

            # 1. Capture.
            t_open = time.monotonic()
            page.goto(server.base + "/app")
            g = req["gravity"]
            orientation = page.evaluate(
                "async ([g, h]) => (await import('/web/conventions.js')).orientationFromPrior(g, h)",
                [[g["x"], g["y"], g["z"]], req["heading"]["degrees"]],
            )
            # Chromium's sensor emulation: an absolute-orientation reading reaches the page as an
            # absolute `deviceorientation` event (DeviceOrientation.setDeviceOrientationOverride
            # gives only relative ones, which carry no North).
            cdp = context.new_cdp_session(page)
            cdp.send("Emulation.setSensorOverrideEnabled", {"enabled": True, "type": "absolute-orientation"})
            reading = device_quaternion(orientation["alpha"], orientation["beta"], orientation["gamma"])
            cdp.send("Emulation.setSensorOverrideReadings", {"type": "absolute-orientation", "reading": {"quaternion": reading}})
            page.fill("#api-key", KEY)
            page.dispatch_event("#api-key", "change")
            focal = req["camera"]["params"][0]
            fov = 2 * math.degrees(math.atan(max(width, height) / 2 / focal))
            page.fill("#fov", f"{fov:.3f}")
            page.click("#start")
            page.wait_for_function("() => document.getElementById('video').videoWidth > 0", timeout=10000)
            t_click = time.monotonic()
            page.click("#once")
            page.wait_for_function("() => document.body.dataset.state === 'answered'", timeout=30000)
            t_answer = time.monotonic()
            status = page.evaluate("() => document.body.dataset.status")
            answer = json.loads(page.text_content("#raw"))
            check(status == "LOCALIZED", f"/app reached {status} ({page.text_content('#status')})")
            check(t_answer - t_open < 5.0, f"LOCALIZED {t_answer - t_open:.2f} s after opening /app (click → answer {t_answer - t_click:.2f} s; target < 5 s)")
            sensors = page.text_content("#sensors")
            check(f"{req['heading']['degrees']:.1f}°" in sensors, f"the page read the overridden heading ({sensors})")
            if answer.get("cam_from_world"):
                err = np.linalg.norm(centre_of(answer["cam_from_world"]) - centre_of(query["gt"]["cam_from_world"]))
                print(f"     position error against the query's ground truth: {err:.3f} m; timing_ms {answer['timing_ms']}", flush=True)
            page.screenshot(path=str(shots / "web-app.png"), full_page=True)

            # 2. Viewer: the frame lands where the server's pose puts it.
            page.goto(server.base + "/maps/lund/view")
            render_ms, points = wait_ready(page, "lund")
            check(points == 1649 and render_ms < 1000, f"viewer: lund's {points} points rendered {render_ms:.0f} ms after navigation (target < 1000 ms)")
            status_code, _, body = server.get("/v1/maps/lund/scene")
            scene = json.loads(body)
            if answer.get("cam_from_world"):
                u, v = expected_top_down_pixel(scene, centre_of(answer["cam_from_world"]))
                near = pixels(page, "top", u, v, 3)
                want = STATUS_RGB["LOCALIZED"]
                hit = sum(1 for c in near if max(abs(c[i] - want[i]) for i in range(3)) <= 8)
                check(hit >= 9, f"top-down: the LOCALIZED frame is drawn at ({u:.1f}, {v:.1f}) px ({hit} of 49 pixels within 3 px have its colour)")
                # And not where it is not: the same colour 60 px away would mean a misplaced frame.
                far = pixels(page, "top", u + 60 if u < 500 else u - 60, v, 3)
                check(not any(max(abs(c[i] - want[i]) for i in range(3)) <= 8 for c in far), "top-down: no frame colour 60 px away")
            # Frames from a file: the demo queries' ground truth, drawn amber where it belongs.
            page.set_input_files("#frames-file", str(ROOT / "maps/lund/queries/queries.jsonl"))
            page.wait_for_function("() => document.getElementById('message').textContent.includes('frames from')", timeout=5000)
            amber = (234, 179, 8)
            u, v = expected_top_down_pixel(scene, centre_of(query["gt"]["cam_from_world"]))
            hit = sum(1 for c in pixels(page, "top", u, v, 3) if max(abs(c[i] - amber[i]) for i in range(3)) <= 8)
            check(hit >= 9, f"top-down: the ground truth from queries.jsonl is drawn at ({u:.1f}, {v:.1f}) px ({hit} of 49 pixels)")
            before = pixels(page, "orbit", 320, 280, 40)
            page.mouse.move(900, 500)
            page.mouse.down()
            page.mouse.move(990, 470, steps=5)
            page.mouse.up()
            check(pixels(page, "orbit", 320, 280, 40) != before, "3-D view: dragging orbits")
            page.screenshot(path=str(shots / "web-viewer.png"), full_page=True)

            # 4. Security in the page (first: the pages so far broke no CSP rule themselves).
            unexpected = [c for c in console if "Content Security Policy" in c]
            check(not unexpected, f"the pages themselves violate no CSP rule ({unexpected})")
            hostile = "<img src=x id=pwned>"
            page.goto(server.base + "/maps/" + urllib.request.quote(hostile, safe="") + "/view")
            page.wait_for_function("() => document.body.dataset.state === 'error'", timeout=10000)
            msg = page.text_content("#message")
            check(hostile in msg and page.evaluate("() => document.getElementById('pwned') === null && document.images.length === 0"), f"a server string with markup is shown as text ({msg!r})")
            blocked = page.evaluate(
                """() => new Promise((resolve) => {
                    let violated = false;
                    document.addEventListener("securitypolicyviolation", () => (violated = true));
                    const s = document.createElement("script");
                    s.textContent = "window.__inline = 1";
                    document.body.append(s);
                    setTimeout(() => resolve({ ran: window.__inline === 1, violated }), 200);
                })"""
            )
            check(not blocked["ran"] and blocked["violated"], f"inline script is blocked by the CSP ({blocked})")
            fresh = browser.new_context().new_page()
            fresh.goto(server.base + "/maps/lund/view")
            fresh.wait_for_function("() => document.body.dataset.state === 'error'", timeout=10000)
            check("API key" in fresh.text_content("#message"), f"without a key the viewer says so ({fresh.text_content('#message')!r})")

            # 3. A big map, subsampled by the server.
            if args.synth_points:
                synth_maps = work / "maps"
                t0 = time.monotonic()
                subprocess.run(
                    [args.bin, "map", "synth", "--out", str(synth_maps / "synthetic"), "--points", str(args.synth_points), "--feature-model", str(ROOT / "models/xfeat/xfeat_dynamic.onnx")],
                    check=True,
                )
                print(f"     map synth: {time.monotonic() - t0:.1f} s", flush=True)
                big = Server(args.bin, synth_maps, keys)
                try:
                    page = context.new_page()
                    page.goto(big.base + "/app")
                    page.evaluate(f"() => sessionStorage.setItem('sensloc.api_key', {json.dumps(KEY)})")
                    page.goto(big.base + "/maps/synthetic/view")
                    render_ms, points = wait_ready(page, "synthetic", timeout_ms=30000)
                    check(render_ms < 3000, f"viewer: a {args.synth_points}-point map ({points} points sent) rendered {render_ms:.0f} ms after navigation (target < 3000 ms)")
                    page.screenshot(path=str(shots / "web-viewer-synthetic.png"))
                finally:
                    big.stop()
            browser.close()
    finally:
        server.stop()
    print(f"screenshots: {shots}/web-app.png, web-viewer.png" + (", web-viewer-synthetic.png" if args.synth_points else ""))
    if failures:
        print(f"{len(failures)} browser check(s) failed", file=sys.stderr)
        sys.exit(1)
    print("all browser checks passed")


if __name__ == "__main__":
    main()
