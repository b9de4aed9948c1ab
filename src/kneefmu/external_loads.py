"""External loads on the leg below the knee: where to apply the ground reaction force so that, with the segment
weights, it reproduces the reported (inverse-dynamics) knee moments.

Conventions
-----------
* World frame = OpenSim ground (x forward, y up, z right); the skeleton is evaluated from ``ground`` with the pelvis
  coordinates given (default 0 rotations), so "world" is the pelvis-anchored frame when the pelvis angles are 0.
* Knee moments ``tau`` (N·m) = generalized forces of knee_flex_r, knee_add_r, knee_rot_r (OpenSim ID sign: the
  moment the proximal side applies to the distal segment, positive in the positive coordinate direction). With the
  coordinate directions ``w_i`` (:meth:`kinematics.Skeleton.coordinate_directions`, origin ``o`` = tibia_proximal_r
  origin) the net knee moment vector M_net solves ``w_i . M_net = tau_i`` (the Grood–Suntay axes are not orthogonal).
* Static balance of the leg-below-knee free body about o::

      M_net + (r - o) x F + sum_k (c_k - o) x W_k + M_free = 0

  F: GRF (world), r: its point of application, W_k: weights (0, -w_k, 0) at the tibia_r and calcn_r centres of mass
  (defaults 29.78 N and 7.98 N), M_free: a free moment, non-zero only when needed.
* Solution: ``b = -M_net - sum (c_k - o) x W_k``; the part of b along F cannot come from a force F at any point, so
  ``M_free = (b . F^) F^`` (the smallest free moment) and ``r = o + F x b_perp / |F|^2 + lambda F`` (any lambda).
  **Choice of lambda**: r lies on the *sole plane*, the plane through the point ``(0, sole_height, 0)`` of the calcn_r
  frame with normal = calcn_r y axis (default sole_height = 0: the calcaneus origin, at the heel). If the line of
  action is parallel to that plane (|n.F| < 1e-3 |F|) the point of the line nearest the calcaneus origin is taken.
  If |F| < 1e-6 N there is no line: r = calcaneus origin and M_free = b.
* The point is returned in the calcn_r frame too (``point_calcn``): the knee unit keeps it fixed in the foot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .kinematics import Skeleton
from .transforms import Transform

KNEE_ROT_COORDS = ("knee_flex_r", "knee_add_r", "knee_rot_r")
TIBIA_WEIGHT_N = 29.78
FOOT_WEIGHT_N = 7.98
WEIGHT_BODIES = ("tibia_r", "calcn_r")


@dataclass
class GRFApplication:
    """Result of :func:`grf_application_point` (world = ground frame, N, m, N·m)."""

    grf: np.ndarray  # (3,) world
    point_world: np.ndarray  # (3,) world
    point_calcn: np.ndarray  # (3,) calcn_r frame
    free_moment: np.ndarray  # (3,) world, applied to the foot
    knee_moments_target: np.ndarray  # (3,) the reported moments
    knee_moments_reproduced: np.ndarray  # (3,) moments reproduced by GRF + weights + free moment

    @property
    def free_moment_norm(self) -> float:
        return float(np.linalg.norm(self.free_moment))


def _check_vec(name: str, v, n: int = 3) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be {n} finite numbers, got {v!r}", column=name)
    return a


def knee_moments_of_loads(skeleton: Skeleton, q: dict[str, float], forces, points, free_moment=None) -> np.ndarray:
    """Generalized forces (knee_flex/add/rot, N·m) that point forces (world) at ``points`` (world) plus a free
    moment apply to the leg below the knee."""
    return _knee_moments(skeleton.coordinate_directions(q, "knee_r"), forces, points, free_moment)


def _knee_moments(dirs, forces, points, free_moment=None) -> np.ndarray:
    """:func:`knee_moments_of_loads` with the knee coordinate directions already evaluated."""
    o = dirs[KNEE_ROT_COORDS[0]].o
    F = np.atleast_2d(np.asarray(forces, float))
    P = np.atleast_2d(np.asarray(points, float))
    M = np.cross(P - o, F).sum(axis=0) + (np.zeros(3) if free_moment is None else np.asarray(free_moment, float))
    Ft = F.sum(axis=0)
    return np.array([M @ dirs[c].w + Ft @ dirs[c].v for c in KNEE_ROT_COORDS])


def grf_application_point(skeleton: Skeleton, q: dict[str, float], grf, knee_moments, *,
                          tibia_weight: float = TIBIA_WEIGHT_N, foot_weight: float = FOOT_WEIGHT_N,
                          sole_height: float = 0.0) -> GRFApplication:
    """Point of application of ``grf`` (world, N) reproducing ``knee_moments`` (N·m, knee_flex/add/rot) at pose
    ``q`` (coordinate values; missing coordinates at model defaults, pelvis rotations default 0)."""
    if skeleton.root_body != "ground":
        raise InputError("grf_application_point needs a Skeleton rooted at 'ground'", column="skeleton",
                         allowed="Skeleton(model, root_body='ground')")
    F = _check_vec("grf", grf)
    tau = _check_vec("knee_moments", knee_moments)
    for name, w in (("tibia_weight", tibia_weight), ("foot_weight", foot_weight)):
        if not np.isfinite(w) or w < 0:
            raise InputError(f"{name} = {w}", column=name, allowed=">= 0 N")
    poses = skeleton.body_transforms(q, ["tibia_r", "calcn_r"])
    dirs = skeleton.coordinate_directions(q, "knee_r")
    o = dirs[KNEE_ROT_COORDS[0]].o
    Wm = np.column_stack([dirs[c].w for c in KNEE_ROT_COORDS])
    if abs(np.linalg.det(Wm)) < 1e-6:
        raise InputError("knee coordinate axes are (nearly) singular: knee_add_r too close to +-90 deg",
                         column="knee_add_r", allowed="|knee_add_r| < 80 deg")
    M_net = np.linalg.solve(Wm.T, tau)
    model = skeleton.model
    com = [poses[b].apply(model.bodies[b].mass_center) for b in WEIGHT_BODIES]
    weights = [np.array([0.0, -tibia_weight, 0.0]), np.array([0.0, -foot_weight, 0.0])]
    b = -M_net - sum(np.cross(c - o, w) for c, w in zip(com, weights))
    X_c: Transform = poses["calcn_r"]
    nF = float(np.linalg.norm(F))
    if nF < 1e-6:
        r = X_c.p.copy()
        M_free = b
    else:
        Fh = F / nF
        M_free = (b @ Fh) * Fh
        r0 = o + np.cross(F, b - M_free) / nF ** 2
        n = X_c.R[:, 1]
        p_sole = X_c.apply(np.array([0.0, sole_height, 0.0]))
        if abs(n @ F) > 1e-3 * nF:
            lam = n @ (p_sole - r0) / (n @ F)
        else:
            lam = Fh @ (X_c.p - r0) / nF
        r = r0 + lam * F
    W_all = [F] + weights
    P_all = [r] + com
    tau_rep = -_knee_moments(dirs, W_all, P_all, M_free)
    return GRFApplication(F, r, X_c.inverse().apply(r), M_free, tau, tau_rep)
