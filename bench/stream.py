#!/usr/bin/env python3
"""The WebSocket stream's table: a real clip at 30 frames/s, a 120 frames/s flood, and fan-out to
three sessions, against a running server.

    target/release/visage &                    # VISAGE_STORE=memory: keeps the disk clean
    python3 bench/stream.py [--base 127.0.0.1:8080] [--data ../shared/data] [--pid PID]

Needs `pip install websockets`. The frames are the Megamind clip's JPEGs (720x528) from the shared
data; `--pid` adds the server's resident memory before and after the flood. Latency is from sending a
frame to receiving its (last) answer, on the client.
"""
import argparse
import asyncio
import glob
import json
import os
import time
import urllib.request
import uuid

import websockets


def post_json(base, path, body):
    req = urllib.request.Request(f"http://{base}{path}", json.dumps(body).encode(),
                                 {"content-type": "application/json"})
    return json.load(urllib.request.urlopen(req))


def post_multipart(base, path, parts):
    boundary = uuid.uuid4().hex
    body = b""
    for name, (data, ctype) in parts.items():
        body += (f"--{boundary}\r\ncontent-disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\n"
                 f"content-type: {ctype}\r\n\r\n").encode() + data + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    req = urllib.request.Request(f"http://{base}{path}", body,
                                 {"content-type": f"multipart/form-data; boundary={boundary}"})
    return json.load(urllib.request.urlopen(req))


def metric(base, name):
    text = urllib.request.urlopen(f"http://{base}/metrics").read().decode()
    return sum(float(l.rsplit(" ", 1)[1]) for l in text.splitlines() if l.startswith(name))


def rss_mb(pid):
    if not pid:
        return None
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return None


def pct(v, p):
    v = sorted(v)
    return v[min(len(v) - 1, int(p / 100 * len(v)))] if v else float("nan")


async def run(base, session, frames, fps, query, targets):
    """Sends `frames` at `fps` (0: as fast as the socket takes them); returns per-frame latencies (ms,
    frames whose every target answered), answers, drops and whether every answer was in order and
    finite."""
    url = f"ws://{base}/v1/sessions/{session}/stream?format=json&{query}"
    sent_at, got, lat, dropped = {}, {}, [], 0
    ordered, finite = True, True
    async with websockets.connect(url, max_size=None) as ws:
        async def reader():
            nonlocal dropped, ordered, finite
            last = -1
            while True:
                a = json.loads(await ws.recv())
                if "error" in a:
                    raise RuntimeError(a["error"])
                k = a["frame"]
                ordered &= k >= last
                last = k
                finite &= all(x == x and abs(x) < 1e6 for x in a["positions"][:300])
                if a["session"] == session:
                    dropped += a["stats"]["dropped"]
                got[k] = got.get(k, 0) + 1
                if got[k] == targets:
                    lat.append((time.perf_counter() - sent_at[k]) * 1e3)
                    if k == len(frames) - 1:
                        return
        task = asyncio.create_task(reader())
        t0 = time.perf_counter()
        for k, f in enumerate(frames):
            if fps:
                await asyncio.sleep(max(0.0, t0 + k / fps - time.perf_counter()))
            sent_at[k] = time.perf_counter()
            await ws.send(f)
        await asyncio.wait_for(task, 120)
    return lat, len(got), dropped, ordered and finite


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default="127.0.0.1:8080")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--pid", type=int, default=None)
    ap.add_argument("--frames", type=int, default=270)
    a = ap.parse_args()
    files = sorted(glob.glob(os.path.join(a.data, "video/megamind/frames/*.jpg")))[: a.frames]
    frames = [open(f, "rb").read() for f in files]
    face = post_json(a.base, "/v1/sessions", {"sample": "face"})
    proc = post_json(a.base, "/v1/sessions", {"sample": "procedural"})
    obj = open(os.path.join(a.data, "ict-facekit/face_neutral_tri.obj"), "rb").read()
    config = {"features": face["feature_vertices"], "mouth_corners": face["mouth_corners"]}
    upload = post_multipart(a.base, "/v1/sessions", {"mesh": (obj, "model/obj"),
                                                     "config": (json.dumps(config).encode(), "application/json")})
    rows = []

    def row(name, lat, answered, dropped, ok, extra=""):
        rows.append(f"| {name} | {len(frames)} | {answered} | {dropped} | {pct(lat, 50):.1f} | {pct(lat, 95):.1f} "
                    f"| {'yes' if ok else 'NO'} | {extra} |")

    q = "reference=first_frame"
    lat, n, d, ok = asyncio.run(run(a.base, face["id"], frames, 30, q, 1))
    row("Megamind at 30 frames/s, sample face", lat, n, d, ok)
    before = rss_mb(a.pid)
    lat, n, d, ok = asyncio.run(run(a.base, face["id"], frames, 120, q, 1))
    after = rss_mb(a.pid)
    mem = f"RSS {before:.0f} → {after:.0f} MB" if before else ""
    row("Megamind at 120 frames/s (a flood), sample face", lat, n, d, ok, mem)
    det0 = metric(a.base, "visage_stream_detections_total")
    also = f"{proc['id']},{upload['id']}"
    lat, n, d, ok = asyncio.run(run(a.base, face["id"], frames, 30, f"{q}&also={also}", 3))
    det = metric(a.base, "visage_stream_detections_total") - det0
    row("fan-out at 30 frames/s: sample face + procedural + uploaded OBJ", lat, n, d, ok,
        f"{det:.0f} detections for {n} frames answered")
    print("| stream | sent | answered | dropped | p50 ms | p95 ms | in order, finite | notes |")
    print("|---|---:|---:|---:|---:|---:|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
