#!/usr/bin/env python3
"""Screenshot of a recording in Rerun's web viewer, from headless Chromium.

    web_viewer_screenshot.py RECORDING.rrd OUT.png [--wait-s 25] [--size 1400x900]
    web_viewer_screenshot.py --url VIEWER_URL OUT.png …     (a viewer already served, e.g. `viz --serve`)

Serves RECORDING with the venv's `rerun --serve-web` (gRPC + web viewer on free ports), opens the
viewer in headless Chromium (Debian's `chromium`, software WebGL) and writes OUT.png once the page
has had `--wait-s` seconds to load and render. Chromium's `--screenshot` fires at the page's load
event, so the viewer is embedded in a page whose load is held back by one slow sub-resource.

Prints one JSON line: {"png": OUT, "distinct_colors": N, "scene_nonbackground": F}, where F is
the fraction of pixels of the 3-D view region that differ from its most common colour (a blank or
still-loading canvas gives ~0, a drawn scene well above 0.1).
"""
import argparse
import http.server
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse

from PIL import Image


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port, limit_s=30):
    deadline = time.time() + limit_s
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    sys.exit(f"port {port} did not open within {limit_s} s")


def hold_page_server(viewer_url, hold_s):
    page = (
        '<!doctype html><html><body style="margin:0;background:#000">'
        f'<iframe src="{viewer_url}" style="border:0;width:100vw;height:100vh"></iframe>'
        '<img src="/hold" style="display:none"></body></html>'
    ).encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            if self.path.startswith("/hold"):
                time.sleep(hold_s)
                body, kind = b"", "image/gif"
            else:
                body, kind = page, "text/html"
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?")
    ap.add_argument("out")
    ap.add_argument("--url", help="screenshot this web-viewer URL instead of serving RECORDING")
    ap.add_argument("--wait-s", type=float, default=25.0)
    ap.add_argument("--size", default="1400x900")
    ap.add_argument("--rerun", default=os.path.join(os.path.dirname(sys.executable), "rerun"))
    ap.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    a = ap.parse_args()
    if a.url is None and (a.recording is None or not os.path.isfile(a.recording)):
        sys.exit(f"no recording at {a.recording} (give RECORDING.rrd or --url)")
    if not shutil.which(a.chromium) and not os.path.isfile(a.chromium):
        sys.exit("headless Chromium not found: install Debian's `chromium` (scripts/setup.sh does)")
    viewer = None
    if a.url is None:
        grpc, web = free_port(), free_port()
        viewer = subprocess.Popen(
            [a.rerun, "--serve-web", "--port", str(grpc), "--web-viewer-port", str(web), a.recording],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the venv's `rerun` wraps the native viewer: stop the group
        )
    try:
        if viewer is not None:
            wait_port(grpc)
            wait_port(web)
            proxy = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
            url = f"http://127.0.0.1:{web}/?url={proxy}"
        else:
            url = a.url
        page = hold_page_server(url, a.wait_s)
        w, h = a.size.split("x")
        cmd = [
            a.chromium, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
            "--enable-unsafe-swiftshader", "--use-angle=swiftshader", f"--window-size={w},{h}",
            f"--screenshot={os.path.abspath(a.out)}", f"http://127.0.0.1:{page.server_address[1]}/",
        ]
        done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=a.wait_s + 90)
        page.shutdown()
        if done.returncode != 0 or not os.path.isfile(a.out):
            sys.exit(f"chromium failed ({done.returncode}): {done.stderr.decode(errors='replace')[-2000:]}")
    finally:
        if viewer is not None:
            try:
                os.killpg(viewer.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            viewer.wait()
    im = Image.open(a.out).convert("RGB")
    width, height = im.size
    colors = im.getcolors(1 << 24)
    scene = im.crop((int(width * 0.16), int(height * 0.08), int(width * 0.45), int(height * 0.75)))
    counts = scene.getcolors(1 << 24)
    top, total = max(counts)[0], sum(n for n, _ in counts)
    print(json.dumps({"png": a.out, "distinct_colors": len(colors), "scene_nonbackground": round(1 - top / total, 4)}))


if __name__ == "__main__":
    main()
