"""The fidelity-neutral knee interface: what every knee fidelity takes, returns and declares.

A knee fidelity (today ``"ef"``, :class:`kneefmu.knee.rigid_ef.subsystem.ElasticFoundationKnee`; a continuum
finite-element knee next) implements :class:`KneeSubsystem`. The knee FMU and the orchestrator see only this module:
adding a fidelity means implementing the class and registering it in :data:`kneefmu.knee.fidelities.FIDELITY_CLASSES`;
the FMU slave and the master need no change.

Per solve (one stance instant, quasi-static)::

    outputs = knee.solve(pose, KneeLoadSet(muscle_forces, external), SolveOptions(...))

* ``pose``: the prescribed angles (rad, :data:`kneefmu.vocabulary.DOFS`), the pelvis orientation (rad,
  :data:`~kneefmu.vocabulary.PELVIS`, optional) and the measured placement translations (m,
  :data:`~kneefmu.vocabulary.PLACEMENT_COORDS`, optional). With ``free_rotations`` the knee_add_r / knee_rot_r values
  are the starting values of the knee's own secondary rotations.
* ``loads``: tensions of the knee-crossing muscles (N) and the external loads on the leg below the knee
  (:class:`kneefmu.knee.external_loads.LegLoadInputs`: GRF, COP, free moment, inertial wrench, or the net knee moments
  a fitted GRF point reproduces).
* :class:`KneeOutputs`: every output the knee FMU exposes, in SI units and the frames of docs/conventions.md, plus the
  solver state as bytes (restorable start of the next solve: the FMU state) and per-triangle pressure maps as arrays.

A solve that does not converge raises :class:`kneefmu.errors.ConvergenceError` with its residual; it never returns a
guess.
"""

from __future__ import annotations

import base64
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from kneefmu.errors import InputError
from kneefmu.knee.external_loads import LegLoadInputs
from kneefmu.vocabulary import COMPARTMENTS


@dataclass(frozen=True)
class KneeDescription:
    """What a knee declares before any solve: the names (and so the FMU variables) of its inputs and outputs.

    Every fidelity of one model (smith2019) has the same description; the knee FMU declares its variables from it."""

    muscles: tuple[str, ...]  # knee-crossing muscles (OpenSim names): the muscle-force inputs, in order
    insertions: tuple[tuple[str, str], ...]  # (muscle, path point name): the deformed-insertion outputs, in order
    coordinates: tuple[str, ...]  # solved secondary coordinates (tibiofemoral translations, patella, menisci)
    coordinate_defaults: Mapping[str, float]  # default value of every model coordinate (start values; rad or m)
    ligament_groups: tuple[str, ...]  # ligaments (sum of their bundles), output order
    ligament_bundles: tuple[str, ...]  # ligament bundles, output order
    pressure_maps: Mapping[str, int]  # contact compartment -> number of triangles of its per-triangle pressure map


@dataclass(frozen=True)
class KneeLoadSet:
    """The loads of one solve: muscle tensions (N; OpenSim names or the table's abbreviations, missing = 0) and the
    external loads on the leg below the knee."""

    muscle_forces: Mapping[str, float]
    external: LegLoadInputs


#: Newton iterations one solve may use in all (every load step, continuation step, cold fallback and free-rotation knee
#: solve): past it the solve fails with a ConvergenceError and its residual instead of running on (the knee FMU's
#: parameter ``solve_iteration_budget``). Measured on the ef knee, 2026-12-16: the largest total of one solve in the two
#: main jobs (``kneefmu run stair-ascent`` and ``run level-walking``, defaults, 146 knee solves) is 178 (walking 0 %,
#: heel strike, a free-rotation search; stair ascent: 89; mean 15); the default is about 3x that, rounded up. One
#: iteration costs 40-90 ms (one to four assemblies), so the budget bounds a solve to about 30-55 s. A hopeless solve
#: (all 13 knee-crossing muscles at 1e4 N at walking poses) gives up by itself after 290-430 iterations (15-37 s);
#: a smaller budget (e.g. 200, still above the main jobs' 178) stops it after ~10 s.
DEFAULT_ITERATION_BUDGET = 600


@dataclass(frozen=True)
class SolveOptions:
    """How to solve. ``start``: the state of an earlier solve (:attr:`KneeOutputs.state`), or None for a cold start;
    ``from_latest``: start from this knee object's latest converged solution when it has one, even when a ``start``
    is given (faster when a host iterates at one communication point; results agree within the tolerances; False: the
    solve is a function of its inputs and ``start`` only, bit for bit, whatever the object solved before);
    ``iteration_budget``: Newton iterations the whole solve may use (every load step, continuation step, cold
    fallback and free-rotation knee solve), then a ConvergenceError with the residual."""

    free_rotations: bool = True
    #: N and N·m, every free body; None: the fidelity's own (:attr:`KneeSubsystem.default_tolerances`)
    force_tolerance: float | None = None
    moment_tolerance: float | None = None
    max_iterations: int = 40  # Newton iterations per load step
    start: bytes | None = None
    from_latest: bool = False
    iteration_budget: int = DEFAULT_ITERATION_BUDGET  # Newton iterations of the whole solve, all steps together

    def __post_init__(self):
        for name, v, lo, hi in (("force_tolerance", self.force_tolerance, 1e-9, 10.0),
                                ("moment_tolerance", self.moment_tolerance, 1e-10, 1.0)):
            if v is not None and not (np.isfinite(v) and lo <= v <= hi):
                raise InputError(f"{name} = {v}", column=name, allowed=f"[{lo:g}, {hi:g}] or None (the fidelity's)")
        if not (1 <= int(self.max_iterations) <= 1000):
            raise InputError(f"max_iterations = {self.max_iterations}", column="max_iterations", allowed="[1, 1000]")
        if not (isinstance(self.iteration_budget, (int, np.integer)) and self.iteration_budget >= 1):
            raise InputError(f"iteration_budget = {self.iteration_budget!r}", column="iteration_budget",
                             allowed="an integer >= 1")


@dataclass(frozen=True)
class CompartmentContact:
    """Contact of one compartment (femur_distal_r frame; force on the tibia / patella / meniscus side)."""

    force: np.ndarray  # (3,) N
    magnitude: float  # N
    area: float  # m^2
    peak_pressure: float  # Pa
    mean_pressure: float  # Pa, over the contact area
    center_of_pressure: np.ndarray  # (3,) m, nan when there is no contact


@dataclass(frozen=True)
class KneeOutputs:
    """Everything one knee solve reports (the knee FMU's outputs)."""

    unbalanced_moments: np.ndarray  # (3,) N·m, knee_flex/add/rot: the moment the muscles still have to supply
    muscle_moments: np.ndarray  # (3,) N·m, knee moment of the applied muscle forces
    insertions: np.ndarray  # (n, 3) m, femur_r frame, in KneeDescription.insertions order
    coordinates: Mapping[str, float]  # solved secondary coordinates (m, rad)
    rotations: tuple[float, float]  # (knee_add_r, knee_rot_r) used by the solve, rad (solved when free_rotations)
    contact: Mapping[str, CompartmentContact]  # compartment key (kneefmu.vocabulary.COMPARTMENTS) -> contact
    tibial: Mapping[str, tuple[float, np.ndarray]]  # TIBIAL_LOADS key -> (magnitude N, force (3,) N femur_distal_r)
    ligament_groups: Mapping[str, float]  # N
    ligament_bundles: Mapping[str, float]  # N
    external_knee_moments: np.ndarray  # (3,) N·m, net knee moments implied by the applied external loads
    free_moment: float  # N·m, what a fitted GRF point could not reproduce (0 with the measured COP)
    cop_offset: float  # m, fitted GRF point to the given COP (nan when unknown)
    grf_point_calcn: np.ndarray  # (3,) m, GRF point of application, calcn_r frame
    residual_force: float  # N, largest force residual over the free bodies
    residual_moment: float  # N·m, largest moment residual over the free bodies
    tibia_equilibrium_error: float  # N, force imbalance of the tibia
    iterations: int
    solve_time: float  # s
    state: bytes  # restorable solver state (SolveOptions.start of the next solve; the FMU state)
    pressure_maps: Mapping[str, np.ndarray] = field(default_factory=dict)  # compartment -> per-triangle Pa
    #: tissue outputs of a continuum fidelity (kneefmu.vocabulary.TISSUE_OUTPUTS name -> Pa or -); empty at ``ef``
    tissue: Mapping[str, float] = field(default_factory=dict)


class KneeSubsystem(ABC):
    """A knee fidelity. Subclasses set :attr:`fidelity` and :attr:`description` and implement :meth:`solve`.

    The object may keep solver hints between solves (latest solution, Jacobians); everything a host must be able to
    restore travels in :attr:`KneeOutputs.state`."""

    fidelity: ClassVar[str]
    description: KneeDescription
    #: (force N, moment N·m): the equilibrium tolerances of every free body when :class:`SolveOptions` leaves them
    #: None (docs/continuum.md, "Equilibrium tolerances")
    default_tolerances: ClassVar[tuple[float, float]] = (1e-3, 1e-4)

    @classmethod
    def tolerances(cls, options: SolveOptions) -> tuple[float, float]:
        """The (force N, moment N·m) tolerances of a solve: the options', else :attr:`default_tolerances`."""
        f, m = cls.default_tolerances
        return (f if options.force_tolerance is None else float(options.force_tolerance),
                m if options.moment_tolerance is None else float(options.moment_tolerance))

    @abstractmethod
    def configure(self, *, contact_law: str = "osim") -> None:
        """Settings fixed for a run (the FMU's parameters): ``contact_law`` one of
        :data:`kneefmu.vocabulary.CONTACT_LAWS` (a fidelity without that choice accepts only ``"osim"``)."""

    @abstractmethod
    def solve(self, pose: Mapping[str, float], loads: KneeLoadSet, options: SolveOptions) -> KneeOutputs:
        """Quasi-static equilibrium of the knee at ``pose`` under ``loads``; raises ConvergenceError (with its
        residual) when not found, InputError for a bad input."""

    def export_tissue(self, directory: str | Path, stem: str = "knee") -> list[Path]:
        """Write the deformed tissue of the latest solve as VTK ``.vtu`` files (ParaView) into ``directory``, named
        ``<stem>_<part>.vtu``; returns their paths. A fidelity without deformable tissue (``ef``) writes nothing."""
        return []


# ----------------------------------------------------------------------------------- pressure maps as FMU data
#: Prefix of the knee FMU's String outputs that carry the per-triangle pressure maps (``pressure_<compartment>``).
PRESSURE_MAP_PREFIX = "pressure_"


def pressure_map_variable(compartment: str) -> str:
    """Name of the knee FMU's String output carrying a compartment's pressure map (``pressure_tf_med``, ...)."""
    return PRESSURE_MAP_PREFIX + COMPARTMENTS[compartment]


def pressure_map_compartment(variable: str) -> str:
    """Inverse of :func:`pressure_map_variable`."""
    stem = variable.removeprefix(PRESSURE_MAP_PREFIX)
    for key, s in COMPARTMENTS.items():
        if s == stem:
            return key
    raise InputError(f"{variable!r} is not a pressure-map variable",
                     allowed=", ".join(pressure_map_variable(k) for k in COMPARTMENTS))


def encode_pressure_map(p: np.ndarray) -> str:
    """A per-triangle pressure map (Pa) as FMU String data: base64 of little-endian float64 (exact)."""
    return base64.b64encode(np.ascontiguousarray(p, dtype="<f8").tobytes()).decode("ascii")


def decode_pressure_map(text: str, n_faces: int | None = None) -> np.ndarray:
    """Inverse of :func:`encode_pressure_map`; ``n_faces`` checks the length."""
    try:
        p = np.frombuffer(base64.b64decode(text.encode("ascii"), validate=True), dtype="<f8").astype(float)
    except (ValueError, UnicodeEncodeError) as exc:
        raise InputError(f"not an encoded pressure map: {exc}") from exc
    if n_faces is not None and p.size != n_faces:
        raise InputError(f"pressure map of {p.size} triangles", allowed=f"{n_faces} triangles")
    return p
