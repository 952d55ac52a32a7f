#!/usr/bin/env python3
"""Deforming benchmark (issues #4 and #6): does ``surfkf fuse`` track a bump that TSDF smears?

    python scripts/bench_deforming.py --out DIR [--quick] [--seed N]
    python scripts/bench_deforming.py --out DIR --sweep 0,1 [--quick]   # settings study (surfkf only)

Scenario
--------
``blob(4)`` (2562 vertices, ~0.25 m across) seen all round for ``n_still`` instants (one view each),
then a :class:`surfkf.shapes.TravellingBump` that travels along a great-circle arc while it rises
and sinks back, watched by two fixed sensors per instant (``surfkf.simulate.deforming_sequence``,
160 x 120 px at 0.5 m, range noise sigma = 1 mm, 3 % 'ray' outliers, explicit seed).  The bump is
flat (the rest shape) at the first and last moving instant.

Methods, each producing one mesh per moving instant (after both of its frames)
------------------------------------------------------------------------------
* ``surfkf``: :class:`surfkf.fuse.Fuser` stepped frame by frame.  The template is what
  ``surfkf fuse`` builds: :func:`surfkf.templates.make_template` ('auto', data-driven resolution)
  on the still-phase points, robustly fitted to them by :func:`surfkf.fit.fit_surface`.
* ``tsdf``: open3d ``VoxelBlockGrid`` (``bench_peers.tsdf_fuse``) over all frames up to and including
  the instant (the still phase too), mesh extracted after every instant.  Re-integrating the
  prefix (same frames, same order) is incremental fusion with an extraction after every instant
  (up to open3d's float32 parallel sums: ~0.005 mm run to run).
* ``poisson``: screened Poisson (``bench_peers``) on the instant's two frames only: outlier removal,
  normals toward the sensors, a sweep of depths x density trims; the one setting with the best mean
  error over the instants is reported (an oracle choice that flatters Poisson).

Metric: the seen moving region
------------------------------
At moving instant ``t`` the region is the ground-truth faces (mesh at ``t``) that (a) lie in the
bump's support -- faces that move by more than 0.1 mm at some time of the motion window
(:func:`surfkf.shapes.moving_region_mask`: the band the bump sweeps, including where it has passed
and sunk back) -- and (b) are hit by a pixel ray of either of the instant's two sensors
(:func:`surfkf.metrics.seen_region_mask` on the truth at ``t``).  The error is the chamfer distance
of :func:`surfkf.metrics.compare_meshes` with that ``gt_face_mask`` (completeness from samples of
the region, accuracy from reconstruction samples whose closest true point is in the region),
averaged over the moving instants.  ``std`` is the mean posterior standard deviation along the
normal (:meth:`Fuser.normal_variance`) of the surfkf vertices whose closest true point is in the
region; ``rms`` is their RMS distance to the truth (a calibrated filter has rms ~ std).

Outputs in ``--out``: ``results.json``, ``results.md`` and ``deforming.png`` (error per instant per
method, surfkf's std per instant); ``--sweep`` writes ``sweep-g<grid>-<scenario>.json`` per scenario
and ``sweep.md`` over all of them found in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_peers import poisson_sweep, prepare_oriented_cloud, tsdf_fuse  # noqa: E402

SIGMA = 1e-3
#: Radius of the bump's support in Gaussian widths (weight exp(-2) = 0.14 of the peak at its edge).
SUPPORT_WIDTHS = 2.0
MM = 1e3


@dataclass(frozen=True)
class Scenario:
    """One deforming sequence: noise seed, bump height and the arc it travels."""

    seed: int = 0
    height: float = 0.008
    arc_deg: float = 90.0
    width: float = 0.025
    n_still: int = 8
    n_moving: int = 12
    sigma: float = SIGMA
    outlier_fraction: float = 0.03
    subdivisions: int = 4
    pixels: int = 160  # image width; height 3/4 of it, 40 degree horizontal field of view

    @property
    def name(self) -> str:
        px = "" if self.pixels == 160 else f"-px{self.pixels}"
        return f"seed{self.seed}-h{self.height * MM:g}mm-arc{self.arc_deg:g}{px}"

    def bump(self):
        from surfkf.shapes import TravellingBump

        a = np.radians(self.arc_deg)
        # From direction (1, 0, 0.3) along the arc in the plane through it and (0, 1, 0.3).
        e1 = np.array([1.0, 0.0, 0.3]) / np.linalg.norm([1.0, 0.0, 0.3])
        e2 = np.array([0.0, 1.0, 0.3]) - (np.array([0.0, 1.0, 0.3]) @ e1) * e1
        e2 /= np.linalg.norm(e2)
        end = np.cos(a) * e1 + np.sin(a) * e2
        return TravellingBump(start=tuple(e1), end=tuple(end), height=self.height, width=self.width,
                              t_start=float(self.n_still), t_end=float(self.n_still + self.n_moving - 1))

    def speed(self) -> float:
        """Mean speed of the bump centre over the surface, m/s (at the blob's mean radius 0.125 m)."""
        return np.radians(self.arc_deg) * 0.125 / (self.n_moving - 1)


@dataclass
class Data:
    scenario: Scenario
    seq: object
    V0: np.ndarray
    F: np.ndarray
    moving: np.ndarray  # (m,) bool, the band the bump sweeps over the whole motion
    instants: list  # per moving instant: dict(time, frames, mask)
    still_points: np.ndarray
    still_origins: np.ndarray


def make_data(sc: Scenario) -> Data:
    from surfkf.metrics import seen_region_mask
    from surfkf.shapes import blob, moving_region_mask
    from surfkf.simulate import Intrinsics, deforming_sequence, depth_scan_to_points

    V0, F = blob(sc.subdivisions, rng=0)
    bump = sc.bump()
    K = Intrinsics.from_fov(sc.pixels, sc.pixels * 3 // 4, 40.0)
    seq = deforming_sequence(V0, F, n_still=sc.n_still, n_moving=sc.n_moving, bump=bump, sigma=sc.sigma,
                             outlier_fraction=sc.outlier_fraction, intrinsics=K, rng=sc.seed)
    moving = moving_region_mask(V0, F, bump, threshold=1e-4)
    R = V0 - np.asarray(bump.center)
    rho = np.linalg.norm(R, axis=1)
    U = R / rho[:, None]
    still = [fr for fr in seq.frames if fr.time < sc.n_still - 0.5]
    P0 = np.vstack([depth_scan_to_points(fr.scan).points_world for fr in still])
    O0 = np.array([fr.camera.center for fr in still])
    instants = []
    for t in seq.times[sc.n_still:]:
        frs = [fr for fr in seq.frames if abs(fr.time - t) < 1e-9]
        Vt = seq.ground_truth(t)
        # The bump's support at t: within SUPPORT_WIDTHS Gaussian widths of its centre (defined
        # whatever its height, so the flat first and last instants test the return to rest).
        chord = rho * np.linalg.norm(U - bump.direction_at(t), axis=1)
        support = (chord <= SUPPORT_WIDTHS * bump.width)[F].any(axis=1)
        seen = seen_region_mask(Vt, F, [fr.camera for fr in frs])
        instants.append(dict(time=float(t), frames=frs, mask=support & seen, V=Vt))
    return Data(sc, seq, V0, F, moving, instants, P0, O0)


def frame_points(fr):
    from surfkf.simulate import depth_scan_to_points

    ps = depth_scan_to_points(fr.scan)
    return ps.points_world, ps.camera.center


def region_error(V, F, inst, F_gt, n_samples: int) -> dict:
    from surfkf.metrics import compare_meshes

    m = compare_meshes(V, F, inst["V"], F_gt, n_samples=n_samples, gt_face_mask=inst["mask"], rng=0)
    return dict(chamfer=m["chamfer"], accuracy=m["accuracy"], completeness=m["completeness"],
                hausdorff=m["hausdorff"])


# ------------------------------------------------------------------------------------------
# methods


def make_template(data: Data, resolution=None):
    """What ``surfkf fuse`` builds from the still phase: a sphere template fitted robustly."""
    from surfkf.fit import fit_surface
    from surfkf.templates import make_template as mk

    tmpl = mk("auto", data.still_points, resolution=resolution, origins=data.still_origins)
    return fit_surface(data.still_points, data.scenario.sigma, tmpl, prior="thin-plate", outliers="auto",
                       max_iterations=40).mesh


def run_surfkf(data: Data, template, settings, n_samples: int, *, variance: bool = True) -> dict:
    from surfkf.fuse import Fuser
    from surfkf.metrics import closest_points

    t0 = time.perf_counter()
    fuser = Fuser(template, settings)
    moving_times = {inst["time"]: k for k, inst in enumerate(data.instants)}
    rows = []
    for fr in data.seq.frames:
        P, center = frame_points(fr)
        # as `surfkf fuse` does for frames with a known sensor: attach along the rays
        fuser.step(P, data.scenario.sigma, fr.time, toward=center - P)
        k = moving_times.get(fr.time)
        if k is None or fr is not data.instants[k]["frames"][-1]:
            continue
        inst = data.instants[k]
        V = fuser.vertices()
        row = dict(time=inst["time"], **region_error(V, template.F, inst, data.F, n_samples))
        cp = closest_points(V, inst["V"], data.F)
        sel = inst["mask"][cp.faces]
        row["rms"] = float(np.sqrt(np.mean(cp.distances[sel] ** 2))) if sel.any() else float("nan")
        if variance:
            var = fuser.normal_variance()
            row["std"] = float(np.mean(np.sqrt(var[sel]))) if sel.any() else float("nan")
        rows.append(row)
    return dict(frames=rows, seconds=time.perf_counter() - t0, process_noise=fuser.process_noise,
                n_vertices=template.n_vertices)


def run_tsdf(data: Data, voxel: float, n_samples: int) -> dict:
    t0 = time.perf_counter()
    K = data.seq.frames[0].camera.intrinsics.K
    frames = list(data.seq.frames)
    rows = []
    for inst in data.instants:
        upto = [fr for fr in frames if fr.time <= inst["time"] + 1e-9]
        V, F, _ = tsdf_fuse([fr.scan.depth for fr in upto], K, [fr.camera.pose for fr in upto], voxel)
        rows.append(dict(time=inst["time"], **region_error(V, F, inst, data.F, n_samples)))
    return dict(frames=rows, seconds=time.perf_counter() - t0, voxel=voxel)


def run_poisson(data: Data, n_samples: int, depths, trims) -> dict:
    t0 = time.perf_counter()
    per_setting: dict = {}
    for inst in data.instants:
        clouds = [frame_points(fr) for fr in inst["frames"]]
        P = np.vstack([c[0] for c in clouds])
        O = np.vstack([np.broadcast_to(c[1], c[0].shape) for c in clouds])
        pcd, _ = prepare_oriented_cloud(P, O, orient="origins")
        for cand in poisson_sweep(pcd, depths, trims):
            key = f"depth {cand['depth']}, trim {cand['trim']:g}"
            err = region_error(cand["V"], cand["F"], inst, data.F, n_samples) if cand["F"].shape[0] else \
                dict(chamfer=float("nan"), accuracy=float("nan"), completeness=float("nan"), hausdorff=float("nan"))
            per_setting.setdefault(key, []).append(dict(time=inst["time"], **err))
    best = min(per_setting, key=lambda k: np.nanmean([r["chamfer"] for r in per_setting[k]]))
    return dict(frames=per_setting[best], setting=best, seconds=time.perf_counter() - t0,
                all_settings={k: float(np.nanmean([r["chamfer"] for r in v])) for k, v in per_setting.items()})


def mean_of(rows, key):
    return float(np.nanmean([r[key] for r in rows]))


# ------------------------------------------------------------------------------------------
# the benchmark


def benchmark(out: Path, quick: bool, seed: int, height: float = 0.008, arc_deg: float = 90.0) -> dict:
    from surfkf.fuse import FuseSettings

    sc = Scenario(seed=seed, height=height, arc_deg=arc_deg, n_moving=6 if quick else 12)
    n_samples = 20_000 if quick else 50_000
    data = make_data(sc)
    t0 = time.perf_counter()
    template = make_template(data, resolution=2562 if quick else None)
    t_template = time.perf_counter() - t0
    results = dict(scenario=dict(vars(sc), name=sc.name, speed_m_per_s=sc.speed()), quick=quick,
                   sigma=sc.sigma, template_vertices=template.n_vertices, template_seconds=t_template,
                   region_faces=[int(i["mask"].sum()) for i in data.instants], methods={})
    runs = {
        "surfkf rest (defaults)": FuseSettings(memory="rest"),
        "surfkf rest, q = 3 sigma": FuseSettings(memory="rest", process_noise=3 * sc.sigma),
        "surfkf recommended": FuseSettings(**RECOMMENDED),
        "surfkf sticky (defaults)": FuseSettings(memory="sticky"),
    }
    rows = [dict(time=i["time"], **region_error(template.V, template.F, i, data.F, n_samples)) for i in data.instants]
    results["methods"]["fitted rest shape (no tracking)"] = dict(frames=rows, seconds=0.0, setting="the template")
    for name, st in runs.items():
        r = run_surfkf(data, template, st, n_samples)
        r["settings"] = st.to_dict()
        results["methods"][name] = r
        print(f"{name}: {mean_of(r['frames'], 'chamfer') * MM:.3f} mm ({r['seconds']:.0f} s)", flush=True)
    for voxel in (2e-3,):  # 1 mm measured the same (1.27 vs 1.30 mm, docs/deforming.md) at twice the time
        r = run_tsdf(data, voxel, n_samples)
        results["methods"][f"tsdf voxel {voxel * MM:g} mm"] = r
        print(f"tsdf {voxel}: {mean_of(r['frames'], 'chamfer') * MM:.3f} mm ({r['seconds']:.0f} s)", flush=True)
    depths, trims = ((8,), (0.0, 0.05)) if quick else ((7, 8), (0.0, 0.02, 0.05, 0.1))
    r = run_poisson(data, n_samples, depths, trims)
    results["methods"]["poisson per instant (best of sweep)"] = r
    print(f"poisson: {mean_of(r['frames'], 'chamfer') * MM:.3f} mm ({r['seconds']:.0f} s)", flush=True)
    summarise(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "results.md").write_text(table(results))
    figure(results, out / "deforming.png")
    return results


#: Settings found by ``--sweep`` (docs/deforming.md): half the smoothness in the update, and process
#: noise 3 sigma per sqrt(s) so a bump that changes the surface by several sigma per instant is not
#: rejected as outliers.
RECOMMENDED = dict(memory=0.5, process_noise=3 * SIGMA)


def summarise(results: dict) -> None:
    tsdf = [k for k in results["methods"] if k.startswith("tsdf")]
    tsdf_best = min(mean_of(results["methods"][k]["frames"], "chamfer") for k in tsdf)
    for name, r in results["methods"].items():
        c = mean_of(r["frames"], "chamfer")
        r["mean_chamfer"] = c
        r["max_chamfer"] = float(np.nanmax([x["chamfer"] for x in r["frames"]]))
        r["ratio_to_tsdf"] = c / tsdf_best
        r["goal_met"] = bool(c <= 2 * results["sigma"] and c <= 0.5 * tsdf_best)  # issue #4
        r["every_instant_within_2_sigma"] = bool(r["max_chamfer"] <= 2 * results["sigma"])  # issue #6
        if "std" in r["frames"][0]:
            r["mean_std"] = mean_of(r["frames"], "std")
            r["mean_rms"] = mean_of(r["frames"], "rms")


def table(results: dict) -> str:
    sc = results["scenario"]
    lines = [
        f"Scenario {sc['name']}: bump {sc['height'] * MM:g} mm high, width {sc['width'] * MM:g} mm, "
        f"{sc['arc_deg']:g} deg arc over {sc['n_moving']} instants ({sc['speed_m_per_s'] * MM:.1f} mm/s), "
        f"sigma {sc['sigma'] * MM:g} mm, {sc['outlier_fraction'] * 100:g} % outliers; "
        f"template {results['template_vertices']} vertices.",
        "",
        "| method | setting | mean chamfer mm | max chamfer mm | x TSDF | mean std mm | vertex rms mm | goal #4 | "
        "goal #6 | seconds |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | --- | ---: |",
    ]
    for name, r in results["methods"].items():
        if "settings" in r:
            s = r["settings"]
            setting = f"memory {s['memory']}, q {r['process_noise'] * MM:g} mm/sqrt(s), relax {s['relax_time']:g} s"
        elif "voxel" in r:
            setting = f"voxel {r['voxel'] * MM:g} mm"
        else:
            setting = r["setting"]
        std = f"{r['mean_std'] * MM:.3f}" if "mean_std" in r else ""
        rms = f"{r['mean_rms'] * MM:.3f}" if "mean_rms" in r else ""
        lines.append(f"| {name} | {setting} | {r['mean_chamfer'] * MM:.3f} | {r['max_chamfer'] * MM:.3f} | "
                     f"{r['ratio_to_tsdf']:.2f} | {std} | {rms} | {'yes' if r['goal_met'] else 'no'} | "
                     f"{'yes' if r['every_instant_within_2_sigma'] else 'no'} | "
                     f"{r['seconds']:.0f} |")
    lines += ["", "Goal #4: mean chamfer <= 2 sigma and <= 0.5 x TSDF; goal #6: chamfer <= 2 sigma at every "
              "moving instant.", ""]
    return "\n".join(lines)


def figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (name, r) in enumerate(results["methods"].items()):
        color = plt.cm.tab10(i % 10)
        t = [x["time"] for x in r["frames"]]
        a.plot(t, [x["chamfer"] * MM for x in r["frames"]], marker="o", ms=3, color=color, label=name)
        if "std" in r["frames"][0]:
            b.plot(t, [x["std"] * MM for x in r["frames"]], marker="o", ms=3, color=color, label=f"{name}: mean std")
            b.plot(t, [x["rms"] * MM for x in r["frames"]], ls="--", lw=1, color=color, label=f"{name}: vertex rms")
    a.axhline(2 * results["sigma"] * MM, color="k", ls=":", lw=1, label="2 sigma")
    a.set(xlabel="time (s)", ylabel="chamfer over the seen bump support (mm)", yscale="log",
          title="error per instant")
    b.set(xlabel="time (s)", ylabel="mm", yscale="log", title="surfkf posterior std vs. actual error")
    a.legend(fontsize=7)
    b.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# the settings study


SWEEP_SCENARIOS = (Scenario(seed=0), Scenario(seed=1), Scenario(seed=0, arc_deg=45.0),
                   Scenario(seed=1, height=0.016), Scenario(seed=0, height=0.016, arc_deg=150.0),
                   Scenario(seed=1, pixels=80))
SWEEP_GRID = (dict(memory="rest"), dict(memory="rest", process_noise=3e-4), dict(memory="rest", process_noise=3e-3),
              dict(memory="rest", process_noise=1e-2), dict(memory="rest", relax_time=3.0),
              dict(memory="rest", relax_time=30.0), dict(memory="rest", iterations=1),
              dict(memory=0.5), dict(memory="sticky"), dict(memory="sticky", process_noise=1e-3))
#: Second round, after the first showed that the smoothness left in the update (K_s) matters most.
SWEEP_GRID_2 = (dict(memory=0.2), dict(memory=0.8), dict(memory=0.9), dict(memory=0.5, process_noise=3e-3),
                dict(memory=0.8, process_noise=3e-3), dict(memory=0.5, relax_time=30.0))


def sweep(out: Path, quick: bool, which, grid_no: int = 1) -> list:
    """surfkf settings x scenarios; one ``sweep-<scenario>.json`` per scenario, ``sweep.md`` over all."""
    from surfkf.fuse import FuseSettings

    out.mkdir(parents=True, exist_ok=True)
    grid = SWEEP_GRID if grid_no == 1 else SWEEP_GRID_2
    grid = grid[:3] if quick else grid
    for i in which:
        sc = SWEEP_SCENARIOS[i]
        if quick:
            sc = replace(sc, n_moving=6)
        data = make_data(sc)
        template = make_template(data, resolution=2562 if quick else None)
        rows = []
        for g in grid:
            r = run_surfkf(data, template, FuseSettings(**g), 30_000, variance=False)
            rows.append(dict(scenario=sc.name, speed_mm_s=sc.speed() * MM, settings=g, process_noise=r["process_noise"],
                             mean_chamfer=mean_of(r["frames"], "chamfer"),
                             max_chamfer=float(np.max([x["chamfer"] for x in r["frames"]])),
                             per_instant=[x["chamfer"] for x in r["frames"]], seconds=r["seconds"]))
            print(f"{sc.name} {g}: {rows[-1]['mean_chamfer'] * MM:.3f} mm ({r['seconds']:.0f} s)", flush=True)
        (out / f"sweep-g{grid_no}-{sc.name}.json").write_text(json.dumps(rows, indent=1) + "\n")
    rows = [r for p in sorted(out.glob("sweep-*.json")) for r in json.loads(p.read_text())]
    names = list(dict.fromkeys(r["scenario"] for r in rows))
    keys = list(dict.fromkeys(json.dumps(r["settings"]) for r in rows))
    cell = {(r["scenario"], json.dumps(r["settings"])): r for r in rows}
    lines = ["Mean (max) chamfer over the seen bump support, mm; columns: scenarios.", "",
             "| settings | " + " | ".join(names) + " |", "| --- |" + " ---: |" * len(names)]
    for k in keys:
        c = [cell.get((n, k)) for n in names]
        lines.append(f"| {k} | " + " | ".join(f"{x['mean_chamfer'] * MM:.3f} ({x['max_chamfer'] * MM:.2f})" if x else ""
                                              for x in c) + " |")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="small sizes (6 moving instants, 2562-vertex template)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed of the sequence [default: 0]")
    ap.add_argument("--height", type=float, default=8.0, help="bump height, mm [default: 8]")
    ap.add_argument("--arc", type=float, default=90.0, help="arc the bump travels, degrees [default: 90]")
    ap.add_argument("--sweep", default=None, metavar="I,J,...",
                    help="run the surfkf settings study instead, on these of SWEEP_SCENARIOS ('all' for every one)")
    ap.add_argument("--grid", type=int, choices=(1, 2), default=1, help="settings grid of --sweep [default: 1]")
    args = ap.parse_args(argv)
    if args.sweep is not None:
        which = range(len(SWEEP_SCENARIOS)) if args.sweep == "all" else [int(x) for x in args.sweep.split(",")]
        sweep(args.out, args.quick, which, args.grid)
    else:
        benchmark(args.out, args.quick, args.seed, args.height / MM, args.arc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
