"""surfkf.fuse_template: the template a fusion starts from."""

import numpy as np

from surfkf.fuse import FuseSettings
from surfkf.fuse_template import fuse_template


def _noisy_sphere(m=6000, r=0.1, noise=1e-3, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (r + noise * rng.standard_normal((m, 1)))


def test_a_prefitted_sphere_is_low_pass_filtered_like_the_implicit_template():
    """The pre-fit follows the preview's noise at the mesh scale; the filter would keep it."""
    P = _noisy_sphere()
    st = FuseSettings()
    kind, rough, _ = fuse_template(P, None, st, template="sphere", resolution=642, sigma=1e-3, template_smoothing=0)
    _, smooth, _ = fuse_template(P, None, st, template="sphere", resolution=642, sigma=1e-3)
    assert kind == "sphere" and np.array_equal(rough.F, smooth.F)
    dev_rough = np.std(np.linalg.norm(rough.V, axis=1) - 0.1)
    dev_smooth = np.std(np.linalg.norm(smooth.V, axis=1) - 0.1)
    assert dev_smooth < 0.7 * dev_rough, (dev_smooth, dev_rough)
    # the thin plate's low-pass flattens a curved surface only slightly (measured 0.8 mm at these
    # 15 mm edges; the filter's data then pull the surface back): far from a membrane's shrink
    shrink = 0.1 - np.linalg.norm(smooth.V, axis=1).mean()
    assert 0 <= shrink < 1.5e-3, shrink
