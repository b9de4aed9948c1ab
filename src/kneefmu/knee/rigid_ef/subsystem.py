"""Knee fidelity ``"ef"``: rigid femur, tibia, patella and menisci with elastic-foundation articular contact, behind the
fidelity-neutral :class:`kneefmu.knee.interface.KneeSubsystem` (no FMI machinery). Per solve:

1. place the external loads on the leg below the knee (:func:`kneefmu.knee.external_loads.place_leg_loads`): the GRF
   at the measured centre of pressure with the measured free moment, or at the point of the sole where it reproduces
   given net knee moments (``grf_point="fitted"``, for inputs without a COP); the weights of the bodies distal to
   the knee and, when given, their inertial (d'Alembert) wrench;
2. solve the quasi-static equilibrium of tibia translations, patella and menisci
   (:func:`kneefmu.knee.rigid_ef.solver.solve_knee`), warm-started from a previous solution; with free rotations,
   also knee ab/adduction and rotation for zero unbalanced moments (:meth:`ElasticFoundationKnee.solve_free_rotations`);
3. report :class:`kneefmu.knee.interface.KneeOutputs` (the rigid-body details, :class:`~kneefmu.knee.rigid_ef.solver.
   KneeSolution`, stay behind :meth:`ElasticFoundationKnee.solve_prescribed` / :meth:`~ElasticFoundationKnee.
   solve_free_rotations`).

The contact law can be the .osim's own (``"osim"``: linear in smith2019), ``"linear"`` or ``"nonlinear"``.
The state (bytes) is the converged joint coordinates of the free bodies and the free-rotation Jacobian hint with the
pose it was computed at (JSON; floats round-trip exactly).

Repeatability: a :meth:`ElasticFoundationKnee.solve` with ``from_latest`` False is a function of its inputs and
``start`` only, bit for bit: it forgets the object's solver hints first (the wrap-geodesic warm starts,
:meth:`KneeMechanics.reset_wrap_warm_starts`, and the free-rotation Jacobian, which it takes from ``start`` instead).
With ``from_latest`` the hints of the latest solve are kept (results then agree within the solver tolerances).
The rigid-body level solves keep the hints; :meth:`ElasticFoundationKnee.forget_hints` makes them repeatable.

Iteration budget: one :meth:`~ElasticFoundationKnee.solve` (``SolveOptions.iteration_budget``), one
:meth:`~ElasticFoundationKnee.solve_prescribed` or one :meth:`~ElasticFoundationKnee.solve_free_rotations`
(``iteration_budget``) may use that many Newton iterations in all, every knee solve of the free-rotation search
together; then :class:`kneefmu.knee.rigid_ef.solver.IterationBudgetExceeded` (a ConvergenceError) with the residual.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from kneefmu.errors import ConvergenceError, InputError
from kneefmu.knee.external_loads import LegLoadInputs, LegLoads, place_leg_loads
from kneefmu.knee.interface import (
    DEFAULT_ITERATION_BUDGET,
    CompartmentContact,
    KneeDescription,
    KneeLoadSet,
    KneeOutputs,
    KneeSubsystem,
    SolveOptions,
)
from kneefmu.knee.ligaments import ligament_group
from kneefmu.knee.rigid_ef.mechanics import KneeLoads, KneeMechanics
from kneefmu.knee.rigid_ef.solver import (
    WARM_DIRECT_MAX_ITER,
    IterationBudget,
    IterationBudgetExceeded,
    KneeSolution,
    solve_knee,
    solve_knee_free_rotations,
)
from kneefmu.vocabulary import (
    COMPARTMENTS,
    CONTACT_LAWS,
    DOFS,
    KNEE_SECONDARY,
    PAIR_KEYS,
    PELVIS,
    PLACEMENT_COORDS,
    TF_PAIR,
    TF_SPLIT,
    TIBIAL_LOADS,
)

_STATE_TAG = "kneefmu-ef-state-1"
_log = logging.getLogger("kneefmu.knee")

FREE_ROT_TOLERANCE = 0.25  # N·m, free rotations: max |U_add|, |U_rot| (a third of the coupled loop's 0.8 N·m)
FREE_ROT_JACOBIAN_REUSE = np.radians(0.5)  # rad: the last Jacobian is reused while no other angle moved more
FREE_ROT_FD_STEP = np.radians(0.25)  # rad, finite-difference step of the free-rotation Jacobian
FREE_ROT_RADIUS = np.radians(2.0)  # rad, first trust radius of the free-rotation Newton steps
FREE_ROT_MAX_RADIUS = np.radians(8.0)
FREE_ROT_MIN_RADIUS = np.radians(0.01)


@dataclass
class EFKneeResult:
    solution: KneeSolution
    external: LegLoads
    rotations: tuple[float, float] | None = None  # (knee_add_r, knee_rot_r) solved when free_rotations, rad
    newton_iterations: int = 0  # every Newton iteration of the solve (all its knee solves): what the budget counts


class ElasticFoundationKnee(KneeSubsystem):
    """The rigid-body elastic-foundation knee. ``tol_force`` (N), ``tol_moment`` (N·m; None: the fidelity's
    :attr:`default_tolerances`) and ``max_iterations`` are the settings of :meth:`solve_prescribed` /
    :meth:`solve_free_rotations`; :meth:`solve` takes them from its options."""

    fidelity = "ef"
    #: Newton steps of a direct warm solve before the continuation from the previous solution (solve_knee)
    warm_direct_max_iter = WARM_DIRECT_MAX_ITER
    #: how free secondary rotations are found: "search" (:meth:`solve_free_rotations`: a trust region over whole knee
    #: solves, Jacobian by differences; fine at 0.1 s a solve) or "newton" (:meth:`solve_free_rotations_newton`: the
    #: two rotations are unknowns of the knee's own Newton, one solve; with a measured GRF point, else the search;
    #: the search is its fallback)
    free_rotation_method = "search"
    #: (Jacobian of the free rotations' moments, the pose without knee_add_r/knee_rot_r it was computed at), kept by
    #: solve_free_rotations between calls; not set until the first call
    _free_jacobian: tuple[np.ndarray | None, dict[str, float] | None]

    def __init__(self, model: KneeMechanics | None = None, *, contact_law: str = "osim",
                 tol_force: float | None = None, tol_moment: float | None = None, max_iterations: int = 40):
        self.model = model if model is not None else KneeMechanics()
        self._osim_specs = [pair.spec for pair in self.model.contact_pairs]
        self.configure(contact_law=contact_law)
        self.max_iterations = int(max_iterations)
        self.tol_force, self.tol_moment = self.tolerances(SolveOptions(force_tolerance=tol_force,
                                                                        moment_tolerance=tol_moment))
        self.muscles = list(self.model.muscle_paths)  # osim names of the knee-crossing muscles
        self.description = self._describe()
        self._latest: KneeSolution | None = None  # latest converged solution: a solver hint, not state
        self._latest_rot: tuple[float, float] | None = None

    def configure(self, *, contact_law: str = "osim") -> None:
        if contact_law not in CONTACT_LAWS:
            raise InputError(f"contact law {contact_law!r}", column="contact_law", allowed=", ".join(CONTACT_LAWS))
        for pair, spec in zip(self.model.contact_pairs, self._osim_specs):
            pair.spec = spec if contact_law == "osim" else replace(spec, law=contact_law)
        self.contact_law = contact_law

    def _describe(self) -> KneeDescription:
        km = self.model
        maps: dict[str, int] = {}
        for pair in km.contact_pairs:
            keys = [PAIR_KEYS.get(pair.name, pair.name)] + (list(TF_SPLIT) if pair.name == TF_PAIR else [])
            maps.update(dict.fromkeys(keys, pair.casting.mesh.n_faces))
        sk = km.skeleton
        return KneeDescription(
            muscles=tuple(self.muscles),
            insertions=tuple((name, point) for _, _, name, point in km.insertion_points()),
            coordinates=tuple(km.free_coordinate_names()),
            coordinate_defaults={c: sk.coordinates[c].default for c in DOFS + PLACEMENT_COORDS},
            ligament_groups=tuple(sorted({ligament_group(n) for n in km.ligament_names})),
            ligament_bundles=tuple(km.ligament_names),
            pressure_maps={k: maps[k] for k in sorted(maps, key=list(COMPARTMENTS).index) if k in COMPARTMENTS})

    # ------------------------------------------------------------------------------------ the knee interface
    def solve(self, pose: Mapping[str, float], loads: KneeLoadSet, options: SolveOptions) -> KneeOutputs:
        """:class:`kneefmu.knee.interface.KneeSubsystem` solve: warm start from ``options.start`` (or the latest
        solution with ``from_latest``), prescribed or free secondary rotations."""
        self.tol_force, self.tol_moment = self.tolerances(options)
        self.max_iterations = int(options.max_iterations)
        pose = dict(pose)
        start = decode_state(options.start) if options.start is not None else None
        if not options.from_latest:
            # a function of the inputs and the start only: no hint of earlier solves (bitwise repeatable)
            self.forget_hints()
            if options.start is not None:
                self._free_jacobian = decode_free_jacobian(options.start)
        initial = self._latest if (options.from_latest and self._latest is not None) else start
        budget = options.iteration_budget
        if options.free_rotations:
            if options.from_latest and self._latest_rot is not None:
                pose["knee_add_r"], pose["knee_rot_r"] = self._latest_rot
            res = None
            if self.free_rotation_method == "newton" and loads.external.grf_point == "measured":
                try:
                    res = self.solve_free_rotations_newton(pose, loads.muscle_forces, loads.external, initial=initial,
                                                           iteration_budget=budget)
                except IterationBudgetExceeded:
                    raise
                except ConvergenceError as exc:
                    # the search follows, from the Newton's last accepted iterate (a stall near the solution, e.g.
                    # at a contact point's jump, then costs the search one prescribed-rotation solve)
                    best = (exc.details or {}).get("best")
                    rot = None if best is None else best[0].knee_rotations
                    _log.info("free rotations by Newton failed (%s); the search over knee solves follows%s", exc,
                              "" if rot is None else " from its last iterate")
                    if best is not None and rot is not None:
                        pose["knee_add_r"], pose["knee_rot_r"] = float(rot[0]), float(rot[1])
                        self.model.set_prescribed({k: v for k, v in pose.items() if k not in PLACEMENT_COORDS})
                        initial = self.model.coordinates_of(best[0])
            if res is None:
                res = self.solve_free_rotations(pose, loads.muscle_forces, loads.external, initial=initial,
                                                iteration_budget=budget)
        else:
            res = self.solve_prescribed(pose, loads.muscle_forces, loads.external, initial=initial,
                                        iteration_budget=budget)
        rot = res.rotations if res.rotations is not None else (pose["knee_add_r"], pose["knee_rot_r"])
        out = self._outputs(res, (float(rot[0]), float(rot[1])))
        self._latest, self._latest_rot = res.solution, out.rotations
        return out

    def _outputs(self, res: EFKneeResult, rotations: tuple[float, float]) -> KneeOutputs:
        s, ext = res.solution, res.external
        ins_keys = [(mi, k) for mi, k, _, _ in self.model.insertion_points()]
        return KneeOutputs(
            unbalanced_moments=np.array(s.unbalanced_moments, dtype=float),
            muscle_moments=np.array(s.muscle_moments, dtype=float),
            insertions=np.array([s.deformed_insertions[key] for key in ins_keys], dtype=float).reshape(-1, 3),
            coordinates={c: s.coordinates[c] for c in self.description.coordinates},
            rotations=rotations,
            contact={k: CompartmentContact(c.force, c.magnitude, c.area, c.peak_pressure, c.mean_pressure,
                                           c.center_of_pressure) for k, c in s.contact.items()},
            tibial={k: (s.tibial[k].magnitude, s.tibial[k].force) for k in TIBIAL_LOADS if k in s.tibial},
            ligament_groups=dict(s.ligament_forces),
            ligament_bundles=dict(s.ligament_bundle_forces),
            external_knee_moments=np.array(ext.knee_moments_applied, dtype=float),
            free_moment=ext.free_moment_norm,
            cop_offset=float(ext.cop_offset),
            grf_point_calcn=np.array(ext.point_calcn, dtype=float),
            residual_force=float(s.max_force_residual),
            residual_moment=float(s.max_moment_residual),
            tibia_equilibrium_error=float(np.linalg.norm(s.residual[0:3])),
            iterations=int(s.iterations),
            solve_time=float(s.solve_time),
            state=encode_state(s.coordinates, free_jacobian=getattr(self, "_free_jacobian", None)),
            pressure_maps={k: c.pressure for k, c in s.contact.items()})

    def forget_hints(self) -> None:
        """Forget the solver hints kept between solves (the wrap-geodesic warm starts of every path and the
        free-rotation Jacobian; not the latest solution, which only ``from_latest`` uses): the next solve depends only
        on its inputs and its start, bit for bit."""
        self.model.reset_wrap_warm_starts()
        self._free_jacobian = (None, None)

    # ------------------------------------------------------------------------------- rigid-body level solves

    def solve_free_rotations(self, pose: Mapping[str, float], muscle_forces: Mapping[str, float], loads: LegLoadInputs,
                             initial: KneeSolution | dict | None = None, *,
                             tolerance: float = FREE_ROT_TOLERANCE, max_iterations: int = 30,
                             iteration_budget: int | None = DEFAULT_ITERATION_BUDGET) -> EFKneeResult:
        """Like :meth:`solve_prescribed`, but knee ab/adduction and rotation are unknowns too (flexion stays
        prescribed): they are found, starting from the values in ``pose``, so that the unbalanced knee_add and knee_rot
        moments u vanish (max |u| < ``tolerance`` N·m). The knee then carries its frontal and transverse loads itself;
        only the flexion moment is left to the muscles.

        Method: trust-region Newton on the two rotations (:func:`trust_region_step`), Jacobian by finite differences
        (kept between calls at the same pose, Broyden-updated after accepted steps, recomputed when a step fails), merit
        |u|^2; a step is accepted only when it lowers the merit. The two moments are strongly coupled under load (the
        Jacobian is nearly singular: a combined ab/adduction + rotation barely changes them), so the step is
        limited as a whole, never per component. ``max_iterations`` counts knee solves. ``iteration_budget``: Newton
        iterations of all these knee solves together (None = unlimited). Raises ConvergenceError when the rotations
        are not found, IterationBudgetExceeded (a ConvergenceError) when the budget is used up."""
        x = np.array([pose.get("knee_add_r", 0.0), pose.get("knee_rot_r", 0.0)], dtype=float)
        solves = 0
        budget = IterationBudget(iteration_budget)
        u: np.ndarray | None = None

        def at(x, warm):
            nonlocal solves
            solves += 1
            try:
                r = self._solve_prescribed(dict(pose, knee_add_r=float(x[0]), knee_rot_r=float(x[1])),
                                           muscle_forces, loads, warm, budget)
            except IterationBudgetExceeded as exc:
                self._free_jacobian = (None, None)
                where = ("" if u is None else f"; rotation search: {solves} knee solves, U_add {u[0]:+.3f}, U_rot "
                         f"{u[1]:+.3f} N·m at add {np.degrees(x[0]):+.2f}, rot {np.degrees(x[1]):+.2f} deg")
                raise IterationBudgetExceeded(str(exc).removesuffix(f" (residual {exc.residual:.3e})") + where,
                                              residual=exc.residual, details=dict(exc.details, knee_solves=solves)
                                              ) from None
            return r.solution.unbalanced_moments[1:].copy(), r

        def fd_jacobian(x, u, res):
            return np.column_stack([(at(x + FREE_ROT_FD_STEP * e, res.solution)[0] - u) / FREE_ROT_FD_STEP
                                    for e in np.eye(2)])

        u, res = at(x, initial)
        J: np.ndarray | None
        J_pose: dict[str, float] | None
        J, J_pose = getattr(self, "_free_jacobian", (None, None))
        if J_pose is None or any(abs(pose.get(k, 0.0) - J_pose.get(k, 0.0)) > FREE_ROT_JACOBIAN_REUSE
                                 for k in (set(pose) | set(J_pose)) - set(KNEE_SECONDARY)):
            J = None  # the Jacobian of another pose: the moments' coupling changes quickly with flexion and load
        fresh = False
        if J is None and np.max(np.abs(u)) >= tolerance:
            J, fresh = fd_jacobian(x, u, res), True
        radius = FREE_ROT_RADIUS
        trial_error = ""
        while np.max(np.abs(u)) >= tolerance:
            if solves >= max_iterations or radius < FREE_ROT_MIN_RADIUS:
                self._free_jacobian = (None, None)
                why = "knee solve budget used" if solves >= max_iterations else "trust region collapsed"
                raise ConvergenceError(f"knee ab/adduction and rotation at zero unbalanced moment not found ({why}: "
                                       f"{solves} knee solves; U_add {u[0]:+.3f}, U_rot {u[1]:+.3f} N·m at add "
                                       f"{np.degrees(x[0]):+.2f}, rot {np.degrees(x[1]):+.2f} deg"
                                       + (f"; last failed trial: {trial_error}" if trial_error else "") + ")",
                                       residual=float(np.max(np.abs(u))),
                                       details={"knee_add_r": float(x[0]), "knee_rot_r": float(x[1]),
                                                "U_knee_add_r": float(u[0]), "U_knee_rot_r": float(u[1]),
                                                "knee_solves": solves, "newton_iterations": budget.used})
            if J is None:  # computed before the loop whenever |u| >= tolerance, and kept (or rebuilt) in it
                raise RuntimeError("free knee rotations: no Jacobian for the trust-region step")
            dx = trust_region_step(J, u, radius)
            try:
                u2, res2 = at(x + dx, res.solution)
            except IterationBudgetExceeded:
                raise
            except ConvergenceError as exc:
                u2, res2, trial_error = None, None, str(exc)[:160]
            predicted = u @ u - (u + J @ dx) @ (u + J @ dx)
            actual = -np.inf if u2 is None else u @ u - u2 @ u2
            if u2 is not None and actual > 0:
                J = J + np.outer((u2 - u) - J @ dx, dx) / (dx @ dx)  # Broyden update
                x, u, res, fresh = x + dx, u2, res2, False
                if actual > 0.75 * predicted and np.linalg.norm(dx) > 0.99 * radius:
                    radius = min(2.0 * radius, FREE_ROT_MAX_RADIUS)
                elif actual < 0.25 * predicted:
                    radius *= 0.5
            else:
                radius = min(radius, np.linalg.norm(dx)) * 0.5
                if not fresh:  # a stale (Broyden / earlier call) model: rebuild it here before shrinking further
                    J, fresh = fd_jacobian(x, u, res), True
        self._free_jacobian = (J, {k: v for k, v in pose.items() if k not in ("knee_add_r", "knee_rot_r")})
        res.rotations = (float(x[0]), float(x[1]))
        res.newton_iterations = budget.used
        return res

    def solve_free_rotations_newton(self, pose: Mapping[str, float], muscle_forces: Mapping[str, float],
                                    loads: LegLoadInputs, initial: KneeSolution | dict | None = None, *,
                                    iteration_budget: int | None = DEFAULT_ITERATION_BUDGET) -> EFKneeResult:
        """Like :meth:`solve_free_rotations` (the same equations: knee_add_r and knee_rot_r at zero unbalanced
        moment, here below ``tol_moment``), by one Newton on all unknowns
        (:func:`kneefmu.knee.rigid_ef.solver.solve_knee_free_rotations`), starting from the rotations in ``pose``.
        The GRF acts at its measured COP whatever the rotations (``loads.grf_point`` "measured": the point is placed
        once, relative to the tibia reference point, :attr:`KneeLoads.grf_arm`, as the search places it again at every
        rotation); the weights turn with the leg. Raises ConvergenceError (the caller's fallback is the search)."""
        if loads.grf_point != "measured":
            raise InputError("free rotations by Newton need the measured GRF point (a fitted point depends on the "
                             "rotations)", column="grf_point", allowed="measured")
        budget = IterationBudget(iteration_budget)
        angles, placed, knee_loads = self._placed_loads(pose, muscle_forces, loads)
        X = self.model.poses(self.model.default_state())
        knee_loads.grf_arm = X["calcn_r"].apply(placed.point_calcn) - X["tibia_proximal_r"].p
        try:
            sol = solve_knee_free_rotations(self.model, angles, knee_loads, initial, tol_force=self.tol_force,
                                            tol_moment=self.tol_moment, max_iter=self.max_iterations, budget=budget)
        except ConvergenceError as exc:
            exc.details["newton_iterations"] = budget.used
            raise
        if sol.prescribed is None:
            raise RuntimeError("free-rotation Newton: the solution holds no pose")
        rot = (float(sol.prescribed["knee_add_r"]), float(sol.prescribed["knee_rot_r"]))
        # the external loads as the search reports them: placed at the rotations found
        _, placed, _ = self._placed_loads(dict(pose, knee_add_r=rot[0], knee_rot_r=rot[1]), muscle_forces, loads)
        self.model.set_prescribed(sol.prescribed)
        return EFKneeResult(sol, placed, rotations=rot, newton_iterations=sol.newton_iterations)

    def _placed_loads(self, pose: Mapping[str, float], muscle_forces: Mapping[str, float], loads: LegLoadInputs
                      ) -> tuple[dict[str, float], LegLoads, KneeLoads]:
        """(prescribed angles, the placed leg loads, the mechanics' loads) of a pose (sets it as prescribed)."""
        for name in pose:
            if name not in DOFS + PELVIS + PLACEMENT_COORDS:
                raise InputError(f"unknown pose input {name!r}", column=name, allowed=", ".join(DOFS))
        for name, f in muscle_forces.items():
            if name not in self.model.muscle_paths and name not in self.model.muscle_abbrev:
                raise InputError(f"{name!r} is not a knee-crossing muscle of the model", column=name,
                                 allowed=", ".join(self.muscles))
            if not np.isfinite(f) or f < 0:
                raise InputError(f"muscle force {name} = {f}", column=name, allowed="finite, >= 0 N")
        angles = {k: v for k, v in pose.items() if k not in PLACEMENT_COORDS}
        self.model.set_prescribed(angles)
        placed = place_leg_loads(self.model.skeleton, {**self.model.prescribed,
                                                       **{k: pose[k] for k in PLACEMENT_COORDS if k in pose}}, loads)
        knee_loads = KneeLoads(muscle_forces=dict(muscle_forces), grf=placed.grf, grf_point_calcn=placed.point_calcn,
                               free_moment=placed.free_moment, point_forces=placed.point_forces)
        return angles, placed, knee_loads

    def solve_prescribed(self, pose: Mapping[str, float], muscle_forces: Mapping[str, float], loads: LegLoadInputs,
                         initial: KneeSolution | dict | None = None, *,
                         iteration_budget: int | None = DEFAULT_ITERATION_BUDGET) -> EFKneeResult:
        """``pose``: the 7 prescribed angles (rad, :data:`DOFS`; pelvis_tilt/list/rot (rad) and
        the measured pelvis and knee translations (m, :data:`kneefmu.knee.external_loads.PLACEMENT_COORDS`: they place
        the leg in ground for the COP) optional); ``muscle_forces``: osim name -> tension (N)
        of knee-crossing muscles (missing = 0); ``loads``: GRF, COP, free moment, inertial loads (ground frame) or the
        net knee moments of a fitted GRF point (:class:`kneefmu.knee.external_loads.LegLoadInputs`);
        ``iteration_budget``: Newton iterations the solve may use in all (None = unlimited), then
        IterationBudgetExceeded (a ConvergenceError) with the residual."""
        return self._solve_prescribed(pose, muscle_forces, loads, initial, IterationBudget(iteration_budget))

    def _solve_prescribed(self, pose: Mapping[str, float], muscle_forces: Mapping[str, float], loads: LegLoadInputs,
                          initial: KneeSolution | dict | None, budget: IterationBudget) -> EFKneeResult:
        angles, placed, knee_loads = self._placed_loads(pose, muscle_forces, loads)
        try:
            sol = solve_knee(self.model, angles, knee_loads, initial, tol_force=self.tol_force,
                             tol_moment=self.tol_moment, max_iter=self.max_iterations, budget=budget,
                             warm_direct_max_iter=self.warm_direct_max_iter)
        except ConvergenceError as exc:
            exc.details["newton_iterations"] = budget.used  # so far, over every knee solve sharing the budget
            raise
        return EFKneeResult(sol, placed, newton_iterations=sol.newton_iterations)


def trust_region_step(J: np.ndarray, u: np.ndarray, radius: float) -> np.ndarray:
    """Step dx minimising |u + J dx| with |dx| <= radius (Levenberg–Marquardt form
    dx = -(J^T J + lam I)^-1 J^T u, lam >= 0 found by bisection on |dx| = radius when the Gauss–Newton step is
    longer than the radius)."""
    JtJ, g = J.T @ J, J.T @ u
    n = len(u)

    def step(lam):
        return -np.linalg.lstsq(JtJ + lam * np.eye(n), g, rcond=None)[0]

    dx = step(0.0)
    if np.linalg.norm(dx) <= radius:
        return dx
    lo, hi = 0.0, max(float(np.linalg.norm(g)) / radius, 1e-12)
    while np.linalg.norm(step(hi)) > radius:
        hi *= 4.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(step(mid)) > radius:
            lo = mid
        else:
            hi = mid
    return step(hi)


def passive_neutral_rotations(unit: ElasticFoundationKnee, flexion: float, *, base_pose: dict[str, float] | None = None,
                              start: tuple[float, float] = (0.0, 0.0), initial=None, tolerance: float = 0.2,
                              max_iterations: int = 24) -> tuple[float, float, KneeSolution]:
    """Knee ab/adduction and rotation (rad) at which the unloaded knee is balanced at ``flexion`` (rad): the roots of
    the unbalanced knee_add/knee_rot moments with no muscle force, GRF or weight
    (:meth:`ElasticFoundationKnee.solve_free_rotations` without loads, from ``start``). Returns (add, rot, solution).

    This is the model's own passive path, the starting value where no measured secondary rotations exist (the
    measured stair-ascent ensemble): prescribing rotations away from it costs about 5 N·m per degree of varus
    unloaded."""
    pose = dict(base_pose or {}, knee_flex_r=flexion, knee_add_r=start[0], knee_rot_r=start[1])
    unloaded = LegLoadInputs(np.zeros(3), knee_moments=np.zeros(3), grf_point="fitted")
    res = unit.solve_free_rotations(pose, {}, unloaded, initial=initial, tolerance=tolerance,
                                    max_iterations=max_iterations)
    if res.rotations is None:  # solve_free_rotations always sets them
        raise RuntimeError("solve_free_rotations returned no rotations")
    return res.rotations[0], res.rotations[1], res.solution


def encode_state(coordinates: Mapping[str, float],
                 free_jacobian: tuple[np.ndarray | None, Mapping[str, float] | None] | None = None) -> bytes:
    """The ef knee's restorable state: the converged free-body joint coordinates (m, rad) and, when there is one, the
    free-rotation Jacobian hint (2 x 2, N·m/rad) with the pose it was computed at, as tagged JSON bytes."""
    d: dict = {"format": _STATE_TAG, "coordinates": {k: float(v) for k, v in coordinates.items()}}
    if free_jacobian is not None and free_jacobian[0] is not None and free_jacobian[1] is not None:
        d["free_jacobian"] = {"J": [[float(v) for v in row] for row in np.asarray(free_jacobian[0], dtype=float)],
                              "pose": {k: float(v) for k, v in free_jacobian[1].items()}}
    return json.dumps(d, separators=(",", ":")).encode("utf-8")


def decode_state(blob: bytes) -> dict[str, float]:
    """Inverse of :func:`encode_state`; InputError for bytes that are not an ef knee state."""
    try:
        d = json.loads(bytes(blob).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"not an ef knee state: {exc}") from exc
    if not isinstance(d, dict) or d.get("format") != _STATE_TAG:
        raise InputError("not an ef knee state", allowed=_STATE_TAG)
    return {str(k): float(v) for k, v in d["coordinates"].items()}


def decode_free_jacobian(blob: bytes) -> tuple[np.ndarray | None, dict[str, float] | None]:
    """The free-rotation Jacobian hint of a state (:func:`encode_state`): (J, pose), or (None, None) when the state
    has none."""
    decode_state(blob)  # checks the format
    fj = json.loads(bytes(blob).decode("utf-8")).get("free_jacobian")
    if not isinstance(fj, dict):
        return None, None
    try:
        J = np.array(fj["J"], dtype=float)
        pose = {str(k): float(v) for k, v in fj["pose"].items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"ef knee state: bad free-rotation Jacobian: {exc}") from exc
    if J.shape != (2, 2):
        raise InputError(f"ef knee state: free-rotation Jacobian of shape {J.shape}", allowed="(2, 2)")
    return J, pose
