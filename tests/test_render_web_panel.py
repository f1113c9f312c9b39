"""The loopback web panel: its HTTP API over a real running node, and an end-to-end drive in
headless Chromium (a moved slider changes the next rendered frame).

CI needs Chromium and its driver for the browser test (it skips, saying so, without them):
    apt-get update && apt-get install -y chromium chromium-driver && pip install selenium
"""

from __future__ import annotations

import http.client
import json
import shutil
import textwrap
import time
import urllib.request

import numpy as np
import pytest

from tactoflow.geometry.ply import write_ply
from tactoflow.pipeline import parse_pipeline
from tactoflow.runtime import NodeRuntime
from tactoflow_renderer_splat.synthetic import torus_gaussians

CHROMIUM, CHROMEDRIVER = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")


@pytest.fixture
def node(tmp_path):
    """A running node: a static bent torus -> render_splat -> web_panel on a free loopback port."""
    ply = tmp_path / "torus.ply"
    write_ply(ply, torus_gaussians(3000, seed=2))
    spec = parse_pipeline(textwrap.dedent(f"""\
        name: panel
        stages:
          - id: robot
            plugin: splat_sequence
            params: {{object: {ply}, rate_hz: 10, period_s: 0, bend_deg: 30}}
            outputs: {{gaussians: gaussians}}
          - id: render
            plugin: render_splat
            params: {{backend: cpu, width: 96, height: 64, distance: 170, elevation: 35}}
            inputs: {{gaussians: {{topic: gaussians, queue: 1, policy: drop_oldest}}}}
            outputs: {{image: image, camera: camera}}
          - id: panel
            plugin: web_panel
            params: {{port: 0}}
            inputs: {{image: {{topic: image, queue: 1, policy: drop_oldest}}}}
        """))
    rt = NodeRuntime(spec, use_transport=False)
    rt.start()
    try:
        yield rt
    finally:
        rt.shutdown()


def _request(url: str, method: str = "GET", body: dict | None = None, headers: dict | None = None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def test_web_panel_serves_frames_and_sets_live_params_on_loopback(node):
    panel = node.by_id["panel"].stage
    assert panel.url.startswith("http://127.0.0.1:")
    status, body, _ = _request(panel.url + "state")
    doc = json.loads(body)
    controls = {f"{c['stage']}.{c['param']}": c for c in doc["controls"]}
    # every live numeric parameter of the node, with its declared range
    assert {"render.azimuth", "render.elevation", "render.distance", "render.fov", "render.exposure",
            "robot.bend_deg", "robot.period_s"} <= set(controls)
    assert (controls["render.exposure"]["min"], controls["render.exposure"]["max"]) == (-8.0, 8.0)
    status, png, headers = _request(panel.url + "frame.png?after=-1")
    assert status == 200 and png.startswith(b"\x89PNG") and int(headers["X-Frame-Seq"]) >= 0

    status, body, _ = _request(panel.url + "param", "POST", {"stage": "render", "param": "fov", "value": 30})
    assert status == 200 and json.loads(body)["value"] == 30.0
    assert node.by_id["render"].stage.params.fov == 30.0
    # the runtime's validation, one line with the limit
    status, body, _ = _request(panel.url + "param", "POST", {"stage": "render", "param": "fov", "value": 500})
    assert status == 400 and "above its maximum 150" in json.loads(body)["error"]
    status, body, _ = _request(panel.url + "param", "POST", {"stage": "render", "param": "width", "value": 5})
    assert status == 400 and "not one of this panel's controls" in json.loads(body)["error"]


def test_web_panel_refuses_foreign_hosts_and_form_posts(node):
    panel = node.by_id["panel"].stage
    port = int(panel.url.rsplit(":", 1)[1].strip("/"))
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/state", headers={"Host": "evil.example:80"})  # DNS rebinding
    assert conn.getresponse().status == 403
    conn.close()
    status, _, _ = _request(panel.url + "param", "POST", {"stage": "render", "param": "fov", "value": 30},
                            headers={"Content-Type": "text/plain"})  # a cross-site form or no-cors fetch
    assert status == 415
    assert node.by_id["render"].stage.params.fov == 50.0


@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                    reason="needs chromium and chromedriver: apt-get install -y chromium chromium-driver")
def test_web_panel_slider_in_headless_chromium_changes_the_next_frame(node, tmp_path):
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium: pip install selenium")
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 f"--user-data-dir={tmp_path / 'chromium'}"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    panel = node.by_id["panel"].stage
    # a digest of the pixels the page shows, read back from a canvas; null while the page is loading its
    # next frame into the image (CI 2026-12-18: read then, the canvas had width 0). One script runs
    # atomically in the page, so the check and the read see the same image
    digest_js = """
        const img = document.getElementById('view');
        if (!img.complete || !img.naturalWidth) return null;
        const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext('2d'); g.drawImage(img, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data;
        let s = 0; for (let i = 0; i < d.length; i++) s = (s * 31 + d[i]) % 2147483647;
        return [Number(img.dataset.seq), s, c.width];"""
    try:
        driver.set_page_load_timeout(30)
        driver.get(panel.url)
        wait = WebDriverWait(driver, 30, poll_frequency=0.1)
        wait.until(lambda d: d.execute_script("return document.body.dataset.ready") == "1")
        wait.until(lambda d: int(d.find_element(By.ID, "view").get_attribute("data-seq")) >= 1)
        # the page counts a frame once it decoded (web_panel.py); the digest waits until it is on screen too
        seq0, before, width = wait.until(lambda d: d.execute_script(digest_js))
        assert width == 96
        # the scene is static: without a change, later frames are the same picture
        wait.until(lambda d: int(d.find_element(By.ID, "view").get_attribute("data-seq")) > seq0)
        assert wait.until(lambda d: d.execute_script(digest_js))[1] == before

        slider = driver.find_element(By.ID, "render.azimuth")
        assert slider.get_attribute("type") == "range"
        slider.click()  # focus; the click itself moves it to the middle of the track
        for _ in range(10):
            slider.send_keys(Keys.ARROW_RIGHT)
        wait.until(lambda d: d.execute_script("return document.body.dataset.lastSetFrame") is not None)
        wait.until(lambda d: slider.get_attribute("data-applied") == slider.get_attribute("value"))
        applied = float(slider.get_attribute("data-applied"))
        assert node.by_id["render"].stage.params.azimuth == pytest.approx(applied)
        assert applied != 30.0
        set_at = int(driver.execute_script("return document.body.dataset.lastSetFrame"))
        # a frame rendered after the change (one more than any queued before it) shows the new view
        wait.until(lambda d: int(d.find_element(By.ID, "view").get_attribute("data-seq")) >= set_at + 2)
        seq1, after, _ = wait.until(lambda d: d.execute_script(digest_js))
        assert seq1 > seq0 and after != before
    finally:
        driver.quit()
