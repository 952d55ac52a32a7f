"""The template a fusion starts from, built from a preview of the scans (what ``surfkf fuse`` does).

:func:`fuse_template` chooses and prepares the template of :class:`surfkf.fuse.Fuser` from the
points (and outward normals) of the first frames:

* ``auto`` with data seen from all round: the implicit level-set template
  (:func:`surfkf.templates.implicit_or_sphere`, a sphere when it fails), low-pass filtered by a
  thin-plate prior at ``template_smoothing`` smoothing lengths (:func:`surfkf.prior.prior_smoothed`):
  the filter's prior acts on the deformation from the template, so it would otherwise keep the
  template's own fine-scale error;
* a generated sphere or plane: fitted robustly to the preview first, so the filter starts near
  the data and its rest shape is the object as first seen, then low-pass filtered the same way
  (the fit follows the preview's noise at the mesh scale: measured on a one-sided bumpy patch,
  fused RMS error 0.250 -> 0.224 mm and calibrated 2-sigma coverage 0.836 -> 0.930; all-round
  blob with ``--template sphere`` 0.060 -> 0.056 mm chamfer);
* a template file: used as it is, its faces turned outward if a closed one is wound inward
  (projective association culls back faces); the vertex order is kept.
"""

from __future__ import annotations

import numpy as np

from .surface import TriMesh

__all__ = ["TEMPLATE_PRIOR_SMOOTHING", "fuse_template"]

#: The implicit (and a pre-fitted sphere or plane) template is low-pass filtered by a thin-plate prior at this many smoothing
#: lengths (surfkf.prior.prior_smoothed).  Measured (fused chamfer, defaults otherwise):
#: synthetic blob with 5 % ray outliers 0.080 -> 0.060 mm, bundled example 0.099 -> 0.073,
#: bunny 0.078 -> 0.093 (surfkf fuse; in a script, 1.0: 0.067 / 0.082 / 0.083;
#: 2.0: 0.058 / 0.070 / 0.098).
TEMPLATE_PRIOR_SMOOTHING = 1.5
#: Fewest grid cells across the data of the fusion's implicit template: the filter's prior acts
#: on the deformation from the template and keeps its error, so its field stays at 80 cells and is
#: resampled to the vertex count (measured on the bundled example: 0.070 mm fused; the fit's 40,
#: which lets the count set the grid, gave 0.075 mm).
TEMPLATE_CELLS = 80


def fuse_template(points, normals, settings, *, template="auto", resolution=None, origins=None, sigma=0.001,
                  template_smoothing: float = TEMPLATE_PRIOR_SMOOTHING):
    """Choose, build and prepare the fusion template from preview points.

    Parameters
    ----------
    points : (n, 3) float64
        World-frame points of the first frames (subsampled).
    normals : (n, 3) float64 or None
        Their outward normals (:func:`surfkf.normals.scan_normals`); ``None``: no implicit template.
    settings : FuseSettings
        The filter's settings (prior, smoothing and outlier model of the sphere/plane pre-fit).
    template : str or path
        ``'auto'``, ``'implicit'``, ``'sphere'``, ``'plane'``, ``'path'`` or a mesh file.
    resolution : int or float, optional
        Target vertex count or spacing (:func:`surfkf.templates.make_template`).
    origins : (k, 3) float64, optional
        Sensor positions (steer ``auto`` between closed and open templates).
    sigma : float or (n,) float64
        Range noise (metres): of the sphere/plane pre-fit, and (its median) the bound on the
        implicit template's screening springs (:func:`surfkf.implicit.indicator_field`).
    template_smoothing : float
        Smoothing lengths of the low-pass of the implicit and the pre-fitted sphere/plane
        templates (0: none).

    Returns
    -------
    kind : str
        The template kind used (``'implicit'``, ``'sphere'``, ``'plane'``, ``'path'``, ``'file'``...).
    template : TriMesh
    warnings : list of str
        What the user should be told (fallbacks, flipped faces).
    """
    from .fit import fit_surface
    from .implicit import dense_samples
    from .mesh_energy import enclosed_volume
    from .metrics import is_closed
    from .templates import implicit_or_sphere, make_template, template_kind

    P0 = np.asarray(points, dtype=np.float64)
    N0 = normals
    warnings: list = []
    areas = None
    if N0 is not None:
        keep, areas = dense_samples(P0)  # stray returns would add blobs to the implicit field
        P0, N0 = P0[keep], np.asarray(N0)[keep]
        if np.ndim(sigma):
            sigma = np.asarray(sigma)[keep]
    kind = template_kind(template, P0, origins, N0 is not None)
    if kind == "implicit":
        kind, mesh, problem = implicit_or_sphere(template, P0, N0, resolution=resolution, sigma=sigma, areas=areas,
                                                 cells=TEMPLATE_CELLS)
        if problem:
            warnings.append(f"the implicit template failed ({problem}); using a sphere")
    else:
        mesh = make_template(kind, P0, resolution=resolution, origins=origins)
    if kind not in ("implicit", "sphere", "plane") and is_closed(mesh.F) and enclosed_volume(mesh.V, mesh.F) < 0:
        warnings.append("the template's faces are wound inward; fusing with them flipped (vertex order kept)")
        mesh = TriMesh(mesh.V, mesh.F[:, ::-1].copy())
    if kind in ("sphere", "plane"):
        mesh = fit_surface(P0, sigma, mesh, prior=settings.prior, smoothing=settings.smoothing,
                           outliers=settings.outliers, max_iterations=40).mesh
    if kind in ("implicit", "sphere", "plane") and template_smoothing > 0:
        from .prior import prior_smoothed

        ell = settings.smoothing or mesh.mean_edge_length
        # Always the thin plate: its null space keeps affine shapes, while a membrane low-pass is a
        # mean-curvature flow that shrinks a closed surface as a whole.
        mesh = prior_smoothed(mesh, template_smoothing * ell, "thin-plate")
    return str(kind), mesh, warnings
