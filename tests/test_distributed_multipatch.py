"""pipelines/multipatch.yaml over real Zenoh on loopback: one process per patch plus the reconstruction.

Each patch node is its own process (its own "host"); the recon node is the hub
(calibrate, tile, record) and the shape node runs the reconstruction (a deformer and a
propagator per patch region, merged onto one object, rendered): seven processes. These tests check what a multi-host deployment relies on: timestamps
aligned across nodes whose clocks disagree (and jump), nothing lost on the way into the
recording, a patch that dies or freezes flagged stale within a lease and marked stale
in the tiled frames, its region of the reconstructed object held at its last
deformation (and marked) while the other regions go on, and the same patch rejoining
without restarting anything else.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from tactoflow.geometry.cage import load_cage
from tactoflow.geometry.ply import read_ply
from tactoflow.messages import GaussianState, Image, RawFrame, TactileFrame
from tactoflow.recording import read_messages
from tactoflow.stages.merge import region_weights
from tactoflow.transport import Transport

from .helpers import REPO_ROOT, cli, free_port, wait_running

# Seven processes at 4 x 500 Hz share the machine with whatever else runs on it. The default
# bounds are what a loaded 2-core CI machine still meets and what a broken build does not
# (an uncorrected 2.5 s skew, a stall until a 10 s timeout, a stale flag that never sets);
# TACTOFLOW_STRICT_TIMING=1 asserts the issue's own figures (lag < 20 ms, detection < 1.5 s),
# for a quiet machine: `TACTOFLOW_STRICT_TIMING=1 python -m pytest tests/test_distributed_multipatch.py`.
STRICT = os.environ.get("TACTOFLOW_STRICT_TIMING", "") not in ("", "0")
MAX_MEDIAN_LAG_MS = 20.0 if STRICT else 250.0
MAX_DETECT_S = 1.5 if STRICT else 5.0
MAX_STALE_BEFORE_KILL = 0.5 if STRICT else 0.9
# the patches' scan rate: the pipeline's 500 Hz when strict; else 200 Hz (the paper's lower rate), so a hub on
# a slow, shared 2-core machine keeps up (measured 2026-12-17: at 4 x 500 Hz a hub that took ~1100 messages/s
# fell 9 s behind). Throughput at 500 Hz is `tactoflow bench`'s to measure.
PATCH_RATE_HZ = 500 if STRICT else 200
NODE_RUN_S = 300  # --duration of the nodes of a test that stops them itself

PIPELINE = REPO_ROOT / "pipelines" / "multipatch.yaml"
ASSETS = REPO_ROOT / "pipelines" / "multipatch"
PATCHES = 4

# a host whose wall clock is off (and may step): what a patch node without NTP looks like
SKEWED_LAUNCHER = textwrap.dedent("""\
    import os, sys, threading, time
    _real = time.time_ns
    skew, jump = int(os.environ["TF_SKEW_NS"]), int(os.environ.get("TF_JUMP_NS", "0"))
    flag, step = os.environ.get("TF_JUMP_FILE", ""), [0]
    def watch():  # the clock steps once the test creates the flag file
        while not os.path.exists(flag):
            time.sleep(0.02)
        step[0] = jump
    if flag and jump:
        threading.Thread(target=watch, daemon=True).start()
    def fake_ns():
        return _real() + skew + step[0]
    time.time_ns = fake_ns
    time.time = lambda: fake_ns() / 1e9
    from tactoflow.cli import main
    sys.exit(main(sys.argv[1:]))
    """)


def _node(tmp_path: Path, node: str, port: int, duration: float, *, skew_ns: int = 0, jump_ns: int = 0,
          jump_file: Path | None = None) -> subprocess.Popen:
    args = ["run", str(PIPELINE), "--node", node, "--listen", f"tcp/127.0.0.1:{port}", "--duration", str(duration),
            "--json", "--status-interval", "0", "--set", f"rec.path={tmp_path / 'multipatch.mcap'}"]
    if node.startswith("patch"):
        args += ["--set", f"{node}.rate_hz={PATCH_RATE_HZ}"]
    elif node == "recon":
        args += ["--set", f"lowpass.sample_rate_hz={PATCH_RATE_HZ}"]
    env = dict(os.environ)
    if skew_ns or jump_ns:
        launcher = tmp_path / "skewed_host.py"
        launcher.write_text(SKEWED_LAUNCHER)
        env.update(TF_SKEW_NS=str(skew_ns), TF_JUMP_NS=str(jump_ns), TF_JUMP_FILE=str(jump_file or ""),
                   PYTHONPATH=str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
        cmd = [sys.executable, str(launcher), *args]
    else:
        cmd = [sys.executable, "-m", "tactoflow.cli", *args]
    # from the repository root: the pipeline's checkpoint, object and cage paths are relative to it
    return subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _start_recon(tmp_path: Path, port: int, duration: float, shape: bool = True) -> tuple[list[subprocess.Popen], Transport]:
    """The recon node (the hub) and the shape node, once every stage of both runs (they subscribe only then)."""
    procs = [_node(tmp_path, "recon", port, duration)]
    client = Transport.client("multipatch", [f"tcp/127.0.0.1:{port}"])
    try:
        wait_running(client, "recon", procs[0])
        if shape:
            procs.append(_node(tmp_path, "shape", port, duration))
            wait_running(client, "shape", procs[-1])
    except AssertionError as e:
        client.close()
        for p in procs:
            p.kill()
        raise AssertionError(f"{e}: {procs[-1].communicate()[1][-3000:]}") from None
    return procs, client


def _wait_quiet(read: Callable[[], object], what: str, quiet_s: float, timeout: float) -> None:
    """Until ``read()`` returns the same value, not None, for ``quiet_s`` seconds."""
    deadline, last, since = time.monotonic() + timeout, None, time.monotonic()
    while time.monotonic() < deadline:
        value = read()
        if value is None or value != last:
            last, since = value, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.1)
    raise AssertionError(f"{what} after {timeout} s: {last}")


def _finish(proc: subprocess.Popen, timeout: float = 60) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out)


def _recon_stats(client: Transport, node: str = "recon") -> dict | None:
    replies = client.get(f"@stats/{node}", timeout=2.0)
    return json.loads(replies[0][1]) if replies else None


def _recon_stats_now(client: Transport, timeout: float = 20.0) -> dict:
    """The recon node's stats, asking again while a hub busy with four streams answers late."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (st := _recon_stats(client)) is not None:
            return st
    raise AssertionError(f"the recon node did not answer a stats query within {timeout} s")


def _wait_recorder_drained(client: Transport, quiet_s: float = 1.0, timeout: float = 30.0) -> None:
    """Until the recon node's recorder has taken no message for ``quiet_s``: on a loaded machine the
    hub can be seconds behind the patches when they stop, and SIGINT finalises what it holds."""
    def processed():
        return ((_recon_stats(client) or {}).get("stages", {}).get("rec") or {}).get("processed")

    _wait_quiet(processed, "the recorder was still taking messages (processed)", quiet_s, timeout)


def _wait_event(client: Transport, stage: str, event: str, after: float, timeout: float = 10.0, *,
                node: str = "recon", port: str | None = None) -> dict:
    deadline, st = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        st = _recon_stats(client, node) or st  # a late answer (None) keeps the last one for the message below
        for e in (st or {}).get("events", []):
            if e["stage"] == stage and e["event"] == event and e["time"] >= after and port in (None, e["port"]):
                return e
        time.sleep(0.05)
    raise AssertionError(f"no '{event}' event for stage {stage} on {node} within {timeout} s; last stats: {st}")


def test_distributed_multipatch_timestamps_aligned_across_skewed_clocks(tmp_path):
    """Five processes; patch1's host clock is 2.5 s fast and then steps back 0.7 s: its frames still line up.
    The shape node (four deformers and a renderer) has no part in this, and left out it does not
    starve the hub of the machine's two cores."""
    port = free_port()
    (recon,), client = _start_recon(tmp_path, port, 60, shape=False)
    flag = tmp_path / "step_the_clock"
    patches = {i: _node(tmp_path, f"patch{i}", port, 10, **({"skew_ns": 2_500_000_000, "jump_ns": -700_000_000,
                                                               "jump_file": flag} if i == 1 else {}))
               for i in range(PATCHES)}
    # the step comes 3 s into patch1's run (its estimate has settled by then), however long
    # seven processes took to start on this machine
    wait_running(client, "patch1", patches[1])
    time.sleep(3.0)
    flag.touch()
    p_stats = {i: _finish(p) for i, p in patches.items()}
    try:
        _wait_recorder_drained(client)
    finally:
        client.close()
    recon.send_signal(signal.SIGINT)  # every patch is done: finalise the recording
    r_stats = _finish(recon)

    # an NTP-style estimate is good to half the round trip of its best exchange: on a loaded
    # machine that can pass 10 ms, so the bound is 5 ms plus it (strict: 5 ms)
    def tol(clock):
        return 5.0 + (0.0 if STRICT else 0.5 * (clock["rtt_ms"] or 0.0))

    clock1 = p_stats[1]["clock"]
    assert clock1["offset_ms"] == pytest.approx(2500 - 700, abs=tol(clock1)), clock1  # local minus hub, after the step
    assert clock1["jumps"] == 1 and clock1["last_jump_ms"] == pytest.approx(-700, abs=5.0), clock1
    assert [e["event"] for e in p_stats[1]["events"]] == ["clock_step"]
    for i in (0, 2, 3):
        c = p_stats[i]["clock"]
        assert abs(c["offset_ms"]) < tol(c) and c["jumps"] == 0, (i, c)

    # nothing lost on the way: every frame each patch emitted is in the recording, once
    # (sorted: across patch1's clock step a few frames are stamped out of order, as on a real host)
    seqs = {i: sorted(RawFrame.decode(m.data).seq for m in read_messages(tmp_path / "multipatch.mcap", topics=[f"raw{i}"]))
            for i in range(PATCHES)}
    for i in range(PATCHES):
        emitted = p_stats[i]["stages"][f"patch{i}"]["emitted"]
        assert emitted > 1000 and seqs[i] == list(range(emitted)), f"patch{i}"
    assert r_stats["stages"]["rec"]["dropped"] == 0 and r_stats["decode_errors"] == {}

    # data times are in the hub's clock: the recorder (on the hub) sees each frame a few ms after its stamp,
    # for the skewed patch as for the others (uncorrected it would be -2500 ms, then -1800 ms). A hub
    # that falls behind (a starved CPU) delays every patch alike: the skewed patch's lag must match the
    # others'; strict, every lag is also within the issue's 20 ms
    lag = {i: np.array([(m.publish_time_ns - m.log_time_ns) / 1e6
                        for m in read_messages(tmp_path / "multipatch.mcap", topics=[f"raw{i}"])]) for i in range(PATCHES)}
    for i in range(PATCHES):
        assert np.percentile(lag[i], 1) > -20.0, f"patch{i}: frames stamped in the future"
        if STRICT:
            assert np.median(lag[i]) < MAX_MEDIAN_LAG_MS, f"patch{i}: median lag {np.median(lag[i]):.1f} ms"
    others = np.median(np.concatenate([lag[i] for i in (0, 2, 3)]))
    assert abs(np.median(lag[1]) - others) < (MAX_MEDIAN_LAG_MS if STRICT else 1000.0), \
        f"patch1 median lag {np.median(lag[1]):.1f} ms, the others {others:.1f} ms"
    # and the tile pairs the skewed patch like any other
    tile = r_stats["stages"]["tile"]["counters"]
    assert tile.get("stale_patch1", 0) <= 2 * max(tile.get(f"stale_patch{i}", 0) for i in (0, 2, 3)) + 200


def _stale_regions(g: GaussianState) -> set[int]:
    """Regions merge_gaussians marked stale in this state (frame_id 'object?stale=1,2')."""
    ids = g.frame_id.partition("?stale=")[2]
    return {int(i) for i in ids.split(",")} if ids else set()


def _wait_merged_after(client: Transport, until: float, states: int, timeout: float = 60.0) -> None:
    """Until wall time ``until`` has passed and the shape node's merge has emitted ``states`` more states."""
    deadline, first = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        shape = _recon_stats(client, "shape")
        n = shape["stages"]["merge"]["emitted"] if shape else None
        first = n if first is None else first
        if n is not None and time.time() >= until and n - first >= states:
            return
        time.sleep(0.2)
    raise AssertionError(f"the shape node's merge emitted {None if first is None else n - first} states in {timeout} s")


def _wait_merge_live(client: Transport, quiet_s: float = 3.0, timeout: float = 20.0) -> None:
    """Until the shape node's merge has marked no region stale for ``quiet_s`` (every deformer is past its start-up)."""
    def marks():
        replies = client.get("@stats/shape", timeout=1.0)
        merge = json.loads(replies[0][1])["stages"]["merge"] if replies else {}
        if not merge.get("processed"):
            return None
        return {k: v for k, v in merge.get("counters", {}).items() if k.startswith("stale_")}

    _wait_quiet(marks, "the merge kept marking regions stale", quiet_s, timeout)


def test_distributed_multipatch_dead_and_frozen_patch_flagged_stale_region_held_and_rejoin(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    # the nodes run until the test stops them (SIGINT): long enough for a slow start-up, a late answer, a slow rejoin
    # (CI 2026-12-17: a 50 s run ended while the test still waited for the rejoin, so every stats query went unanswered)
    hubs, client = _start_recon(tmp_path, port, NODE_RUN_S)
    patches = {i: _node(tmp_path, f"patch{i}", port, NODE_RUN_S) for i in range(PATCHES)}
    procs = [*hubs, *patches.values()]
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            st = _recon_stats(client)
            if st and all(st["stages"][f"cal{i}"]["processed"] > 2 * PATCH_RATE_HZ for i in range(PATCHES)):  # 2 s of data
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"patches did not stream: {st}")
        _wait_merge_live(client)  # the "live before the kill" check below reads the last 3 s

        # a patch dies
        t_kill = time.time()
        patches[2].send_signal(signal.SIGKILL)
        stale = _wait_event(client, "cal2", "stale", t_kill)
        dead_detect_s = stale["time"] - t_kill
        # the shape node marks region 2 once its last frames have come through (a loaded hub may be behind)
        dead_marked = _wait_event(client, "merge", "stale", t_kill, timeout=30, node="shape", port="gauss2")
        top = cli("top", "--once", "--pipeline", "multipatch", "--connect", ep, "--timeout", "20")  # returns once all answered
        rows = {line.split()[1]: line.split() for line in top.stdout.splitlines()[1:] if line.startswith("recon ")}
        assert rows["cal2"][-1] == "raw" and rows["cal0"][-1] == "-", top.stdout
        # the dead window read below, as the frozen one: >= 3 s after the mark and some merged states, which
        # the recorder keeps at 2 Hz (CI 2026-12-24, a faster machine: `top` answered at once, and a fixed
        # 1.5 s sleep after it left 2 recorded states in the window)
        _wait_merged_after(client, dead_marked["time"] + 3.0, states=6)
        processed_while_dead = _recon_stats_now(client)["stages"]["tile"]["processed"]

        # it comes back: a new process, nothing else restarted. Its start-up (imports, joining the hub) takes
        # 3-4 s on an idle 2-core machine and over 20 s when the shape node's deformers hold both cores, and is
        # not what this checks: the hub is to see the patch's stage back once that stage runs
        t_back = time.time()
        patches[2].communicate()
        patches[2] = _node(tmp_path, "patch2", port, NODE_RUN_S)
        procs.append(patches[2])
        wait_running(client, "patch2", patches[2], timeout=90)
        rejoined = _wait_event(client, "cal2", "rejoined", t_back, timeout=MAX_DETECT_S + 10)
        dead_cleared = _wait_event(client, "merge", "rejoined", t_back, timeout=30, node="shape", port="gauss2")

        # the rejoin window read below, as the frozen one: seconds after the mark cleared and some merged states
        _wait_merged_after(client, dead_cleared["time"] + 3.0, states=6)
        # a patch freezes (SIGSTOP: process and its Zenoh session stop; the lease runs out)
        t_stop = time.time()
        patches[1].send_signal(signal.SIGSTOP)
        frozen = _wait_event(client, "cal1", "stale", t_stop)
        frozen_detect_s = frozen["time"] - t_stop
        frozen_marked = _wait_event(client, "merge", "stale", t_stop, timeout=30, node="shape", port="gauss1")
        # the frozen window read below: >= 3.5 s after the mark and a few merged states, which the recorder
        # keeps at 2 Hz (CI 2026-12-18: a fixed 1.5 s after the mark was seen held no recorded state at all)
        _wait_merged_after(client, frozen_marked["time"] + 4.0, states=8)
        t_cont = time.time()
        patches[1].send_signal(signal.SIGCONT)
        _wait_event(client, "cal1", "rejoined", t_cont)
        time.sleep(1.0)
        final_live = _recon_stats_now(client)
    finally:
        client.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.send_signal(signal.SIGINT)
        for p in procs:
            p.communicate(timeout=60)
    print(f"dead patch detected after {dead_detect_s:.3f} s ({stale['reason']}), its region marked after "
          f"{dead_marked['time'] - t_kill:.3f} s; frozen patch after {frozen_detect_s:.3f} s ({frozen['reason']}), "
          f"marked after {frozen_marked['time'] - t_stop:.3f} s; rejoin {rejoined['reason']}")
    assert dead_detect_s < MAX_DETECT_S and frozen_detect_s < MAX_DETECT_S
    assert "liveliness" in stale["reason"]
    assert final_live["stages"]["cal2"]["inputs"]["raw"]["state"] == "ok"
    assert final_live["stages"]["cal1"]["inputs"]["raw"]["state"] == "ok"
    assert final_live["stages"]["tile"]["processed"] > processed_while_dead  # the reconstruction kept running

    # the tiled frames: patch 2 marked stale while it was dead, not before
    frames = [(m.log_time_ns / 1e9, TactileFrame.decode(m.data).stale)
              for m in read_messages(tmp_path / "multipatch.mcap", topics=["smooth"])]
    dead = [2 in s for t, s in frames if t_kill + 0.3 < t < t_back]
    before = [2 in s for t, s in frames if t_kill - 0.6 < t < t_kill - 0.1]
    assert len(dead) > 0.4 * PATCH_RATE_HZ and np.mean(dead) > 0.95  # the window lasts >= 2 s
    assert len(before) > 0.2 * PATCH_RATE_HZ and np.mean(before) < MAX_STALE_BEFORE_KILL, np.mean(before)  # 0.5 s

    # the reconstructed object (merge_gaussians, recorded at 2 Hz): while patch 2 was dead its region
    # held its last deformation, marked stale, and the other regions kept moving; after the rejoin the
    # mark cleared; the frozen patch 1 the same way
    base = read_ply(ASSETS / "pneunet.ply").means
    w = region_weights(base, [load_cage(ASSETS / f"cage{i}.json") for i in range(PATCHES)], falloff_mm=10.0)
    only = [(w[r] > 0) & (np.delete(w, r, axis=0).sum(axis=0) == 0) for r in range(PATCHES)]  # [N] per region
    assert all(o.sum() > 50 for o in only)  # 318, 95, 70, 504 Gaussians bound to one region only
    states = [(m.log_time_ns / 1e9, GaussianState.decode(m.data))
              for m in read_messages(tmp_path / "multipatch.mcap", topics=["gaussians"])]
    held = [g for t, g in states if dead_marked["time"] + 0.5 < t < t_back]
    assert len(held) >= 3, [t - t_kill for t, _ in states]
    # region 2 marked in every one; another region late now and then on a loaded machine (as before the kill)
    assert all(2 in _stale_regions(g) for g in held), [g.frame_id for g in held]
    assert sum(_stale_regions(g) != {2} for g in held) <= max(1, 0.2 * len(held)), [g.frame_id for g in held]
    region2 = np.stack([g.means[only[2]] for g in held])  # [T, n, 3]
    assert np.array_equal(region2.min(axis=0), region2.max(axis=0))  # held: bit for bit
    region0 = np.stack([g.means[only[0]] for g in held])
    assert np.ptp(region0, axis=0).max() > 1e-3, "the live regions should keep deforming"
    before = [g for t, g in states if t_kill - 3.0 < t < t_kill]
    # live before the kill; on a loaded 2-core CI machine a region may miss its 0.5 s deadline now and then
    assert before and sum(bool(_stale_regions(g)) for g in before) <= max(1, 0.2 * len(before)), \
        [g.frame_id for g in before]
    rejoined_region = [g for t, g in states if dead_cleared["time"] + 0.5 < t < t_stop]
    assert rejoined_region and not any(2 in _stale_regions(g) for g in rejoined_region)
    frozen_region = [g for t, g in states if frozen_marked["time"] + 0.5 < t < t_cont]
    assert frozen_region and all(1 in _stale_regions(g) for g in frozen_region), [g.frame_id for g in frozen_region]
    assert sum(_stale_regions(g) != {1} for g in frozen_region) <= max(1, 0.2 * len(frozen_region)), \
        [g.frame_id for g in frozen_region]
    images = [Image.decode(m.data) for m in read_messages(tmp_path / "multipatch.mcap", topics=["image"])]
    assert len(images) >= 10 and images[-1].rgb.shape == (200, 320, 3)
