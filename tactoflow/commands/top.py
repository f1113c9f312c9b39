"""`tactoflow top`: each running stage's state, rate, queue depth, drops and latency, live."""

from __future__ import annotations

import argparse
import json
import sys
import time

from tactoflow.commands import number


def _table(docs: list[dict], alive: set[str]) -> str:
    lines = [f"{'node':<10} {'stage':<16} {'state':<10} {'alive':<5} {'rate Hz':>8} {'queue':>6} {'drops':>7} "
             f"{'errors':>6} {'restarts':>8} {'hangs':>5} {'p50 ms':>8} {'p99 ms':>8}  stale inputs"]
    notes = []
    for doc in sorted(docs, key=lambda d: d["node"]):
        for sid, s in doc["stages"].items():
            q = sum(s["queue_depth"].values()) if s["queue_depth"] else 0
            p50 = "-" if s["latency_p50_ms"] is None else f"{s['latency_p50_ms']:.3f}"
            p99 = "-" if s["latency_p99_ms"] is None else f"{s['latency_p99_ms']:.3f}"
            live = "yes" if f"{doc['node']}/{sid}" in alive else "NO"
            stale = ",".join(s.get("stale_inputs") or []) or "-"
            lines.append(f"{doc['node']:<10} {sid:<16} {s['state']:<10} {live:<5} {s['rate_hz']:>8.1f} {q:>6} "
                         f"{s['dropped']:>7} {s['errors']:>6} {s.get('restarts', 0):>8} {s.get('hangs', 0):>5} "
                         f"{p50:>8} {p99:>8}  {stale}")
            if s["state"] in ("failed", "hung") and s.get("last_error"):
                notes.append(f"  {doc['node']}/{sid} {s['state']}: {s['last_error']}")
        for topic, n in sorted((doc.get("missing_frames") or {}).items()):
            if n:
                notes.append(f"  {doc['node']}: {n} frames missing on {topic} (sequence gaps: lost before this node)")
        clock = doc.get("clock") or {}
        if clock and not clock.get("hub") and clock.get("offset_ms") is not None:
            notes.append(f"  {doc['node']}: clock {clock['offset_ms']:+.3f} ms vs hub (rtt {clock['rtt_ms']:.3f} ms, "
                         f"{clock['jumps']} jumps)")
    # stages whose token is gone but whose node still answered (or whose node is gone): say so
    answered = {f"{d['node']}/{sid}" for d in docs for sid in d["stages"]}
    for key in sorted(alive - answered):
        notes.append(f"  {key}: alive (token) but its node did not answer")
    return "\n".join(lines + notes)


def cmd_top(args: argparse.Namespace) -> int:
    from tactoflow.cli import open_client
    from tactoflow.errors import TactoflowError

    transport = open_client(args)
    try:
        deadline = time.monotonic() + args.timeout
        shown = 0
        while True:
            replies = transport.get("@stats/*", timeout=1.0)
            alive = {k.split("@alive/", 1)[1] for k in transport.liveliness_keys("@alive/**")}
            if not replies:
                if time.monotonic() > deadline and shown == 0:
                    raise TactoflowError(f"no pipeline '{args.pipeline}' answered at {args.connect}; is it running?")
                time.sleep(0.2)
                continue
            by_node = {}
            for _, data in replies:
                doc = json.loads(data)
                by_node[doc["node"]] = doc
            if args.once:
                # a busy node may answer late: ask again until every node holding a liveliness token answered
                while time.monotonic() < deadline:
                    missing = {a.split("/", 1)[0] for a in alive} - set(by_node)
                    if not missing:
                        break
                    for _, data in transport.get("@stats/*", timeout=1.0):
                        doc = json.loads(data)
                        by_node[doc["node"]] = doc
                print(_table(list(by_node.values()), alive))
                return 0
            text = _table(list(by_node.values()), alive)
            sys.stdout.write("\x1b[2J\x1b[H" + f"tactoflow top: {args.pipeline} at {args.connect} (Ctrl-C quits)\n" + text + "\n")
            sys.stdout.flush()
            shown += 1
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return 0
    finally:
        transport.close()


def add_commands(sub) -> None:
    p = sub.add_parser("top", help="live view of a running pipeline's stages (state, rate, queues, drops, latency)")
    from tactoflow.cli import add_client_args

    add_client_args(p, "*", "pipeline name ('*': any running pipeline)")
    p.add_argument("--interval", type=number(float, 0, strict=True), default=1.0, help="seconds between refreshes")
    p.add_argument("--once", action="store_true", help="print one table and exit")
    p.add_argument("--timeout", type=number(float, 0, strict=True), default=5.0, help="seconds to wait for a first answer")
    p.set_defaults(func=cmd_top, uses_zenoh=True)
