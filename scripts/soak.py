#!/usr/bin/env python3
"""Soak test: memory of `surfkf fuse` over a long sequence (not a unit test).

    python scripts/soak.py [--frames 1000] [--resolution 2562] [--out DIR] [--variance]

Builds a manifest that cycles through the bundled example frames (times 1 s apart), runs the
real `surfkf fuse` command on it in a child process, and samples the child's resident memory
(VmRSS from /proc) while it runs; prints RSS when the report shows frames 100 and N done
(via the checkpoint cadence) and the peak (VmHWM).  Memory must stay flat: the filter state is
O(vertices), frames are read one at a time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _status(pid: int) -> dict:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS", "VmHWM")):
                k, v = line.split(":")
                out[k] = int(v.split()[0]) / 1024.0  # MiB
    except OSError:
        pass
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--resolution", type=int, default=2562)
    ap.add_argument("--out", default=None)
    ap.add_argument("--variance", action="store_true",
                    help="write the default (calibrated) variance at the end instead of --variance off: its pass "
                         "over all frames is part of the run")
    args = ap.parse_args(argv)
    src = json.loads((ROOT / "meshes/example/manifest.json").read_text())
    base = ROOT / "meshes/example"
    frames = []
    for i in range(args.frames):
        f = dict(src["frames"][i % len(src["frames"])])
        f["points"] = str(base / f["points"])
        f["time"] = float(i)
        frames.append(f)
    work = Path(args.out or tempfile.mkdtemp(prefix="surfkf-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    man = work / "long.json"
    man.write_text(json.dumps(dict(src, frames=frames)))
    cmd = [sys.executable, "-m", "surfkf", "fuse", str(man), "-o", str(work / "run"), "--resolution",
           str(args.resolution), "--quiet", "--checkpoint-every", "10"] + ([] if args.variance else ["--variance", "off"])
    t0 = time.time()
    proc = subprocess.Popen(cmd, cwd=ROOT)
    samples = []  # (seconds, frames done, rss MiB)
    ckpt = work / "run" / "checkpoint.npz"
    last_m = None
    while proc.poll() is None:
        st = _status(proc.pid)
        done = None
        if ckpt.exists():
            m = ckpt.stat().st_mtime
            if m != last_m:
                last_m = m
                try:
                    import numpy as np

                    with np.load(ckpt, allow_pickle=False) as z:
                        done = int(z["frames_done"])
                except Exception:  # noqa: BLE001 - a checkpoint being replaced: try again
                    done = None
        if "VmRSS" in st:
            samples.append((time.time() - t0, done, st["VmRSS"], st.get("VmHWM", float("nan"))))
        time.sleep(0.2)
    if proc.returncode != 0:
        print(f"soak: fuse exited with {proc.returncode}", file=sys.stderr)
        return 1
    marks = {}
    for t, done, rss, hwm in samples:
        if done is not None:
            for mark in (100, args.frames // 2, args.frames):
                if done >= mark and mark not in marks:
                    marks[mark] = (t, rss, hwm)
    print(f"{args.frames} frames, {args.resolution} vertices, {time.time() - t0:.1f} s")
    for mark, (t, rss, hwm) in sorted(marks.items()):
        print(f"  after frame {mark:5d}: RSS {rss:7.1f} MiB (peak so far {hwm:7.1f} MiB) at {t:6.1f} s")
    peak = max(s[3] for s in samples)
    print(f"  peak RSS {peak:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
