"""The deforming benchmark in small (scripts/bench_deforming.py): a rest-mode filter tracks the
travelling bump, a sticky one (a static-object model) smears it.

Truths checked on the seen bump support (the definition of docs/deforming.md):
* tracking stays within the issue's bound, 2 sigma, at every moving instant, and its mean error
  is below a quarter of that of the non-tracking sticky filter on the same data (issue: half);
* the sticky filter's error peaks above sigma (the bump is really there to be missed) and it is
  overconfident there (posterior std far below its actual error), while the tracking filter's
  std is of the size of its actual error.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_deforming", ROOT / "scripts" / "bench_deforming.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def runs(bench):
    from surfkf.fuse import FuseSettings

    sc = bench.Scenario(seed=3, n_still=6, n_moving=6, pixels=120)
    data = bench.make_data(sc)
    template = bench.make_template(data, resolution=2562)
    out = {m: bench.run_surfkf(data, template, FuseSettings(memory=m), 20_000) for m in ("rest", "sticky")}
    return sc, out


def _col(run, key):
    return np.array([r[key] for r in run["frames"]])


def test_rest_mode_tracks_the_bump_within_two_sigma(runs):
    sc, out = runs
    rest, sticky = _col(out["rest"], "chamfer"), _col(out["sticky"], "chamfer")
    assert rest.max() <= 2 * sc.sigma, rest
    assert sticky.max() > sc.sigma, sticky  # measured 2.2 mm: a static model misses the bump
    assert rest.mean() <= 0.25 * sticky.mean(), (rest, sticky)  # measured 0.12


def test_tracking_std_matches_its_error_and_sticky_is_overconfident(runs):
    _, out = runs
    ratio = {m: _col(out[m], "std").mean() / _col(out[m], "rms").mean() for m in out}
    assert 0.33 < ratio["rest"] < 3.0, ratio
    assert ratio["sticky"] < 0.2, ratio
