"""Point-in-solid for structure models made of several overlapping closed parts (the simulated turbine, its
approximate model in a run), on an open3d `RaycastingScene` (site frame, metres).

Ray-parity occupancy alone calls a point in the overlap of two parts "outside" (it crosses two surfaces), so a
point also counts as inside when the first surface met along any of five fixed directions is seen from behind
(the parts' normals point outwards). Used by the simulator's revisit checks and review's waypoint placement.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=np.float32)


def inside_parts(scene: Any, point_m: ArrayLike) -> bool:
    """Whether `point_m` lies inside the closed parts of `scene` (open3d.t.geometry.RaycastingScene)."""
    import open3d as o3d  # heavy; only callers that already built a scene get here

    p = np.asarray(point_m, dtype=np.float32).reshape(1, 3)
    if bool(scene.compute_occupancy(o3d.core.Tensor.from_numpy(p), nsamples=5).numpy()[0]):
        return True
    rays = np.hstack([np.repeat(p, len(_DIRECTIONS), axis=0), _DIRECTIONS])
    ans = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    facing = np.einsum("ij,ij->i", ans["primitive_normals"].numpy(), _DIRECTIONS) > 0.0
    return bool(np.any(hit & facing))
