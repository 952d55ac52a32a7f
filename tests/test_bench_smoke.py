"""Smoke test of scripts/bench.py --quick: it runs end to end, writes its tables, and the numbers
it reports are the ones surfkf.metrics gives (no method silently missing or mis-scored)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUNNY = ROOT.parent / "shared" / "data" / "stanford_bunny"


def _bench():
    spec = importlib.util.spec_from_file_location("bench", ROOT / "scripts" / "bench.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _check_rows(rows, methods):
    assert [r["method"] for r in rows if r["method"] in methods] == list(methods)
    for r in rows:
        assert 0 < r["accuracy"] and 0 < r["completeness"]
        assert math.isclose(r["chamfer"], (r["accuracy"] + r["completeness"]) / 2, rel_tol=1e-9)
        assert all(0 <= f <= 1 for f in r["fscore"]) and r["fscore"] == sorted(r["fscore"])
        assert r["seconds"] > 0


def test_quick_synthetic(tmp_path):
    bench = _bench()
    assert bench.main(["--quick", "--out", str(tmp_path), "--modes", "ray", "--no-bunny"]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    rows = res["datasets"]["synthetic-ray"]
    _check_rows(rows, ["surfkf fit", "surfkf fuse", "poisson (best of sweep)", "tsdf"])
    # surfkf's surfaces are closed spheres deformed to the data, at 1 mm noise within a few mm.
    for r in rows[:2]:
        assert r["closed"] and r["chamfer"] < 2e-3
    md = (tmp_path / "results.md").read_text()
    assert "| surfkf fuse | defaults |" in md and "### synthetic-ray" in md


def test_quick_bunny(tmp_path):
    if not (BUNNY / "data" / "bun.conf").exists():
        pytest.skip(f"{BUNNY} absent")
    bench = _bench()
    assert bench.main(["--quick", "--out", str(tmp_path), "--modes", ""]) == 0
    rows = json.loads((tmp_path / "results.json").read_text())["datasets"]["bunny"]
    _check_rows(rows, ["surfkf fuse", "poisson (best of sweep)"])


def test_bunny_skips_cleanly(tmp_path, monkeypatch):
    bench = _bench()
    monkeypatch.setattr(bench, "BUNNY", tmp_path / "nowhere")
    assert bench.bunny(tmp_path, True, 1000, log=lambda *_: None) is None
