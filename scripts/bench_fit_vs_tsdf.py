#!/usr/bin/env python3
"""Issue-2 goal check: `surfkf fit --template sphere` vs open3d TSDF (2 mm voxels) on clean all-round scans.

    python scripts/bench_fit_vs_tsdf.py

blob(5) (0.25 m), 10 simulated depth views, sigma 0.5 mm along the ray, no outliers.
"""
import sys, time, numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from bench_peers import tsdf_fuse
from surfkf.shapes import blob
from surfkf.simulate import static_sequence, depth_scan_to_points
from surfkf.fit import fit_surface
from surfkf.metrics import compare_meshes
V, F = blob(5)
seq = static_sequence(V, F, n_views=10, sigma=0.0005, rng=11)
P = np.vstack([depth_scan_to_points(f.scan).points_world for f in seq.frames])
t = time.time(); r = fit_surface(P, 0.0005, "sphere"); tf = time.time() - t
m = compare_meshes(r.V, r.F, V, F)
print("fit  sigma 0.5mm clean: acc %.3f comp %.3f chamfer %.3f F@1 %.3f  %.1fs (%d pts, %d verts)" % (m["accuracy"]*1e3, m["completeness"]*1e3, m["chamfer"]*1e3, m["fscore"][1], tf, len(P), r.mesh.n_vertices))
K = seq.frames[0].camera.intrinsics.K
Vt, Ft, ts = tsdf_fuse([f.scan.depth for f in seq.frames], K, [f.camera.pose for f in seq.frames], 0.002)
m = compare_meshes(Vt, Ft, V, F)
print("tsdf 2mm sigma 0.5mm clean: acc %.3f comp %.3f chamfer %.3f F@1 %.3f  %.1fs" % (m["accuracy"]*1e3, m["completeness"]*1e3, m["chamfer"]*1e3, m["fscore"][1], ts))
