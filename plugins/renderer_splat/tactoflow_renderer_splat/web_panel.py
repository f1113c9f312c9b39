"""The paper's "lightweight UI": a loopback-only web page showing the latest rendered
frame, with a slider for every live parameter of the node (orbit, FOV, exposure, the
deformer's EMA coefficient, ...).

Standard library only (`http.server`). A slider calls the same in-process parameter
path as `tactoflow param set` (the runtime's parameter handler, under the stage's lock),
so validation, limits and logging are shared, not duplicated. Endpoints:

    GET  /                  the page
    GET  /state             {"frame": seq, "controls": [{stage, param, value, min, max, ...}]}
    GET  /frame.png?after=N the newest frame once its sequence number exceeds N (long poll, 2 s)
    POST /param             {"stage", "param", "value"} -> {"stage", "param", "value", "frame"}

The server binds 127.0.0.1 only. Against other web pages in the same browser it accepts
a Host header naming the loopback address only (no DNS rebinding) and a POST body of
Content-Type application/json only (cross-origin pages cannot send one without a CORS
preflight, which this server never grants).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit

from tactoflow.errors import TactoflowError
from tactoflow.messages import Image
from tactoflow.stage import Kind, Port, Stage, param, param_infos

from .png import encode_png

HOST = "127.0.0.1"


# ------------------------------------------------------------------ runtime parameter access


def node_set_param(node: Any, stage_id: str, name: str, value: Any) -> Any:
    """Set a live parameter of a stage on a running node through ``NodeRuntime.set_param``
    (validated, under the stage's lock, logged); returns the coerced value."""
    return node.set_param(stage_id, name, value)


def node_live_params(node: Any, only: list[str] | None = None) -> list[dict]:
    """Every live numeric parameter of the node's stages (or just the `only` STAGE.PARAM ones)."""
    out = []
    for sid, runner in node.by_id.items():
        params = runner.stage.params  # replaced whole on set: reading it needs no lock
        for info in param_infos(type(params)):
            key = f"{sid}.{info.name}"
            if not info.live or (only and key not in only):
                continue
            value = getattr(params, info.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            out.append({"stage": sid, "param": info.name, "value": value, "min": info.minimum, "max": info.maximum,
                        "integer": isinstance(value, int), "description": info.description})
    if only:
        missing = sorted(set(only) - {f"{c['stage']}.{c['param']}" for c in out})
        if missing:
            raise TactoflowError(f"web_panel controls: {', '.join(missing)} is not a live numeric parameter of a stage "
                                 "on this node; list them with `tactoflow plugins` (live ones are marked)")
    return out


# ------------------------------------------------------------------ the page

_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>tactoflow view</title>
<style>
 body { font: 14px system-ui, sans-serif; background: #1b1d22; color: #ddd; margin: 16px; }
 #view { max-width: 100%; background: #000; display: block; }
 .row { display: grid; grid-template-columns: 16em 1fr 6em; gap: 8px; align-items: center; margin: 4px 0; max-width: 56em; }
 .row input[type=range] { width: 100%; }
 #status { color: #8a8; margin: 6px 0; } #status.err { color: #e77; }
</style></head>
<body>
<img id="view" alt="rendered view" data-seq="-1">
<div id="status">waiting for the first frame...</div>
<div id="controls"></div>
<script>
"use strict";
const img = document.getElementById("view"), status = document.getElementById("status");
const sleep = ms => new Promise(r => setTimeout(r, ms));
let seq = -1, frames = 0, t0 = performance.now();
async function poll() {
  for (;;) {
    try {
      const r = await fetch("/frame.png?after=" + seq, {cache: "no-store"});
      if (r.status !== 200) { await sleep(200); continue; }
      const s = Number(r.headers.get("X-Frame-Seq"));
      const url = URL.createObjectURL(await r.blob());
      const shown = await new Promise(res => { img.onload = () => res(true); img.onerror = () => res(false); img.src = url; });
      if (!shown || !img.naturalWidth) { URL.revokeObjectURL(url); await sleep(200); continue; }  // not decoded: ask again
      if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
      img.dataset.url = url; seq = s; img.dataset.seq = String(s); frames++;
      if (!status.classList.contains("err")) {
        status.textContent = "frame " + s + ", " + (1000 * frames / (performance.now() - t0)).toFixed(1) + " fps shown";
      }
    } catch (e) { await sleep(500); }
  }
}
function control(c) {
  const row = document.createElement("div"); row.className = "row";
  const id = c.stage + "." + c.param;
  const label = document.createElement("label"); label.textContent = id; label.title = c.description;
  const out = document.createElement("span"); out.textContent = c.value;
  const input = document.createElement("input"); input.id = id; input.name = id;
  if (c.min !== null && c.max !== null) {
    input.type = "range"; input.min = c.min; input.max = c.max;
    input.step = c.integer ? 1 : (c.max - c.min) / 200;
  } else { input.type = "number"; input.step = "any"; }
  input.value = c.value;
  let busy = false, pending = null;
  async function send(v) {
    busy = true;
    try {
      const r = await fetch("/param", {method: "POST", headers: {"Content-Type": "application/json"},
                                       body: JSON.stringify({stage: c.stage, param: c.param, value: v})});
      const doc = await r.json();
      if (r.ok) {
        out.textContent = Number(doc.value).toPrecision(4); input.dataset.applied = String(doc.value);
        document.body.dataset.lastSetFrame = String(doc.frame);
        status.classList.remove("err");
      } else { status.textContent = doc.error; status.classList.add("err"); }
    } finally {
      busy = false;
      if (pending !== null) { const p = pending; pending = null; send(p); }
    }
  }
  input.addEventListener("input", () => {
    const v = c.integer ? parseInt(input.value) : parseFloat(input.value);
    if (busy) pending = v; else send(v);
  });
  row.append(label, input, out); return row;
}
fetch("/state").then(r => r.json()).then(doc => {
  const box = document.getElementById("controls");
  for (const c of doc.controls) box.append(control(c));
  document.body.dataset.ready = "1";
});
poll();
</script></body></html>
"""


# ------------------------------------------------------------------ the stage


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    panel: "WebPanel"

    def handle_error(self, request: Any, client_address: Any) -> None:
        import sys

        exc = sys.exc_info()[1]
        if isinstance(exc, (BrokenPipeError, ConnectionResetError)):
            self.panel._disconnects += 1  # a closed tab mid-frame: counted, not a traceback
            return
        super().handle_error(request, client_address)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        self.server.panel._requests += 1  # counted, not printed: the page polls continuously

    def _send(self, code: int, body: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, code: int, doc: dict) -> None:
        self._send(code, json.dumps(doc, default=str).encode(), "application/json")

    def _host_ok(self) -> bool:
        host = (self.headers.get("Host") or "").rsplit(":", 1)[0]
        if host in (HOST, "localhost", "[::1]"):
            return True
        self._json(HTTPStatus.FORBIDDEN, {"error": f"Host {host!r} refused: open the panel at http://{HOST}:<port>/"})
        return False

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        if not self._host_ok():
            return
        url = urlsplit(self.path)
        panel = self.server.panel
        if url.path == "/":
            self._send(HTTPStatus.OK, _PAGE.encode(), "text/html; charset=utf-8")
        elif url.path == "/state":
            self._json(HTTPStatus.OK, {"frame": panel.frame_seq, "controls": panel.controls()})
        elif url.path == "/frame.png":
            try:
                after = int(parse_qs(url.query).get("after", ["-1"])[0])
            except ValueError:
                self._json(HTTPStatus.BAD_REQUEST, {"error": "after must be an integer frame number"})
                return
            got = panel.wait_frame(after, timeout=2.0)
            if got is None:
                self._send(HTTPStatus.NO_CONTENT, b"", "image/png")
            else:
                seq, png = got
                self._send(HTTPStatus.OK, png, "image/png", {"X-Frame-Seq": str(seq)})
        else:
            self._json(HTTPStatus.NOT_FOUND, {"error": f"no page {url.path}; open /"})

    def do_POST(self) -> None:  # noqa: N802
        if not self._host_ok():
            return
        if urlsplit(self.path).path != "/param":
            self._json(HTTPStatus.NOT_FOUND, {"error": "POST /param only"})
            return
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            self._json(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, {"error": "send Content-Type: application/json"})
            return
        try:
            n = int(self.headers.get("Content-Length") or 0)
            doc = json.loads(self.rfile.read(min(n, 1 << 16)) or b"{}")
            stage, name, value = doc["stage"], doc["param"], doc["value"]
        except (ValueError, KeyError, TypeError):
            self._json(HTTPStatus.BAD_REQUEST, {"error": 'body must be JSON {"stage": ..., "param": ..., "value": ...}'})
            return
        try:
            self._json(HTTPStatus.OK, self.server.panel.set_param_on_node(str(stage), str(name), value))
        except TactoflowError as e:
            self._json(HTTPStatus.BAD_REQUEST, {"error": str(e)})


class WebPanel(Stage):
    name = "web_panel"
    kind = Kind.SINK
    summary = "a loopback-only web page with the latest rendered image and sliders for the node's live parameters"
    inputs = (Port("image", Image.type_name, "the frames to show (e.g. render_splat's image)"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        port: int = param(8765, "TCP port on 127.0.0.1 (0 = any free one; the URL is logged)", minimum=0, maximum=65535)
        controls: list[str] = param([], "STAGE.PARAM sliders to show; empty = every live numeric parameter of the node")
        png_level: int = param(1, "PNG compression level (0-9; 1 is fast)", minimum=0, maximum=9)

    url: str = ""

    def start(self, ctx) -> None:
        self._node = getattr(ctx, "node", None)  # the runtime's NodeRuntime; absent in the test harness
        self._cond = threading.Condition()
        self._seq = -1
        self._image: Image | None = None
        self._png: tuple[int, bytes] | None = None
        self._requests = 0
        self._param_sets = 0
        self._disconnects = 0
        if self._node is not None:
            node_live_params(self._node, list(self.params.controls))  # unknown controls fail at start
        try:
            self._server = _Server((HOST, self.params.port), _Handler)
        except OSError as e:
            raise TactoflowError(f"web_panel: cannot listen on {HOST}:{self.params.port} ({e.strerror}); "
                                 "pick another port (web_panel.port, 0 = any free one)") from None
        self._server.panel = self
        self.url = f"http://{HOST}:{self._server.server_address[1]}/"
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name=f"tf-{ctx.stage_id}-http", daemon=True)
        self._thread.start()
        ctx.log(f"web panel at {self.url}" + ("" if self._node else " (no runtime node: sliders disabled)"))

    # -- called from the HTTP threads ----------------------------------------------------
    @property
    def frame_seq(self) -> int:
        return self._seq

    def controls(self) -> list[dict]:
        if self._node is None:
            return []
        return node_live_params(self._node, list(self.params.controls))

    def set_param_on_node(self, stage: str, name: str, value: Any) -> dict:
        if self._node is None:
            raise TactoflowError("web_panel runs without a pipeline node; sliders need `tactoflow run`")
        allowed = {(c["stage"], c["param"]) for c in self.controls()}
        if (stage, name) not in allowed:
            raise TactoflowError(f"{stage}.{name} is not one of this panel's controls; "
                                 "add it to web_panel.controls or make it live in its stage")
        new = node_set_param(self._node, stage, name, value)
        self._param_sets += 1
        return {"stage": stage, "param": name, "value": new, "frame": self._seq}

    def wait_frame(self, after: int, timeout: float) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._seq <= after or self._image is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            seq, image, cached = self._seq, self._image, self._png
        if cached is not None and cached[0] == seq:
            return cached
        png = (seq, encode_png(image.rgb, self.params.png_level))
        self._png = png
        return png

    # -- the stage -----------------------------------------------------------------------
    def process(self, port: str, msg: Image, ctx) -> None:
        with self._cond:
            self._seq += 1
            self._image = msg
            self._cond.notify_all()
        ctx.count("frames")

    def stop(self, ctx) -> None:
        server = getattr(self, "_server", None)
        if server is not None:
            server.shutdown()
            server.server_close()
            self._thread.join(timeout=2.0)
            ctx.count("http_requests", self._requests)
            ctx.count("param_sets", self._param_sets)
            ctx.count("client_disconnects", self._disconnects)
