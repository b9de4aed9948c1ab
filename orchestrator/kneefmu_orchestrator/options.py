"""Settings of a coupled run (:class:`MasterOptions`) and their defaults: tolerances, iteration limit, acceleration
method, coupling interface, retries of a failed instant, and the knee / MS FMU parameters the run sets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from kneefmu.errors import InputError
from kneefmu.resources import DEFAULT_MUSCLE_SET, MUSCLE_SETS
from kneefmu.vocabulary import FIDELITIES, GRF_POINT_MODES

from .acceleration import METHODS, make_accelerator, method_settings
from .coupling_interface import INTERFACES
from .number_checks import count_in, real_in

__all__ = ["MasterOptions", "DEFAULT_METHOD", "DEFAULT_FORCE_TOLERANCE", "DEFAULT_ANKLE_RESERVE",
           "DEFAULT_ANKLE_RESERVES", "FREE_ROTATIONS", "PRESCRIBED_ROTATIONS", "DEFAULT_FALLBACKS"]

#: plain fixed point on the knee moment demand: it is contractive here, and on the stair ascent it needs fewer knee
#: solves and less time than Aitken or IQN-ILS, with no failed instant (benchmarks/bench_coupled.py, docs/method.md)
DEFAULT_METHOD = "fixed-point"
DEFAULT_FORCE_TOLERANCE = 10.0  # N (1.6 % BW at 61.9 kg); the MS moment band of 0.1 N·m alone leaves ~10 N of play
DEFAULT_ANKLE_RESERVE = 15.0  # N·m; see docs/method.md (the 34 muscles have no ankle dorsiflexor)
#: default ankle-dorsiflexion reserve per MS muscle set (N·m): the extended set has dorsiflexors and needs none
DEFAULT_ANKLE_RESERVES = {"34": DEFAULT_ANKLE_RESERVE, "extended": 0.0}
FREE_ROTATIONS = "free-rotations"  # retry strategy: the knee unit solves ab/adduction and rotation
#: retry strategy: knee ab/adduction and rotation prescribed from the inputs (when the main mode frees them)
PRESCRIBED_ROTATIONS = "prescribed-rotations"
#: retries of an instant that failed with the main method: constant relaxation (slow but steady where the
#: quasi-Newton model is misled by the optimiser's active-set changes), then free secondary rotations (for
#: prescribed ab/adduction and rotation that the muscles cannot balance), then prescribed ones; see docs/method.md
DEFAULT_FALLBACKS = ("relaxation", FREE_ROTATIONS, PRESCRIBED_ROTATIONS)


#: the ``kneefmu run`` option of each setting that has one (InputError names it)
OPTION_NAMES = {"moment_tolerance": "--tolerance", "force_tolerance": "--force-tolerance",
                "max_iterations": "--max-iterations", "method": "--method", "interface": "--interface",
                "contact_law": "--contact-law", "muscle_set": "--muscle-set", "ankle_reserve": "--ankle-reserve",
                "fallbacks": "--fallbacks", "grf_point": "--grf-point", "fidelity": "--fidelity",
                "vtk_directory": "--vtk"}
#: allowed real settings: (lowest, lowest included, highest (included), unit); the knee and MS FMU parameters as the
#: shipped FMUs declare them (fmus/kneefmu_fmus/slaves: ankle_dorsiflexion_reserve, sigma_max, moment_tolerance of
#: the MS FMU; force_tolerance, moment_tolerance of the knee FMU, whose 0 means "the fidelity's own", which None
#: leaves here). None = the FMU's default, except in REQUIRED.
REAL_RANGES: dict[str, tuple[float, bool, float, str]] = {
    "moment_tolerance": (0.0, False, np.inf, "N·m"),
    "force_tolerance": (0.0, False, np.inf, "N"),
    "ankle_reserve": (0.0, True, 1000.0, "N·m"),
    "knee_force_tolerance": (1e-9, True, 10.0, "N"),
    "knee_moment_tolerance": (1e-10, True, 1.0, "N·m"),
    "ms_moment_tolerance": (1e-6, True, 100.0, "N·m"),
    "sigma_max": (1e3, True, 1e8, "Pa"),
}
#: allowed integer settings (lowest, highest), both included; knee_max_iterations as the knee FMU declares it
COUNT_RANGES: dict[str, tuple[int, int]] = {"max_iterations": (1, 10000), "knee_max_iterations": (1, 1000)}
REQUIRED = ("moment_tolerance", "force_tolerance", "ankle_reserve", "max_iterations")


def _range_text(lo: float, lo_included: bool, hi: float, unit: str) -> str:
    low = f"{'>=' if lo_included else '>'} {lo:g} {unit}"
    return f"a finite number {low}" if not np.isfinite(hi) else f"a finite number {low}, <= {hi:g} {unit}"


def _accelerator(method: str, settings: dict) -> None:
    """Make the accelerator of ``method`` with ``settings`` (as the master will), the error naming the option."""
    names = {"omega": "--omega", "omega0": "--omega", "reuse": "--reuse"}
    try:
        make_accelerator(method, **settings)
    except InputError as e:
        if e.column not in names:
            raise
        raise InputError(f"{method} {e.column} = {settings.get(e.column)!r}", column=names[e.column],
                         allowed=e.allowed) from None


@dataclass
class MasterOptions:
    """Settings of the coupled iteration (SI). ``None`` knee/MS settings keep the FMU's default."""

    moment_tolerance: float = 0.8            #: N·m, max |U| of the three knee rotations
    force_tolerance: float = DEFAULT_FORCE_TOLERANCE  #: N, max change of the knee-crossing forces
    max_iterations: int = 30                 #: knee solves per instant
    method: str = DEFAULT_METHOD
    method_settings: dict = field(default_factory=dict)
    interface: str = "moments"               #: accelerate on the knee moment demand (3) or the muscle forces (13)
    stop_on_failure: bool = False
    contact_law: int | None = None           #: knee FMU: 0 as the .osim says, 1 linear, 2 nonlinear
    knee_force_tolerance: float | None = None
    knee_moment_tolerance: float | None = None
    knee_max_iterations: int | None = None
    ms_moment_tolerance: float | None = None
    sigma_max: float | None = None
    #: the knee FMU solves knee ab/adduction and rotation (flexion prescribed) and the MS unit's knee_add/knee_rot rows
    #: are released; False: prescribed (the source method); None (default): free when both FMUs can switch
    free_rotations: bool | None = None
    muscle_set: str = DEFAULT_MUSCLE_SET     #: MS FMU muscle set: "34" or "extended" (+ ankle and foot muscles)
    #: N·m capacity of the MS unit's ankle-dorsiflexion reserve (0 = none); None = the muscle set's default
    #: (DEFAULT_ANKLE_RESERVES: 15 N·m for "34", 0 for "extended"), filled in by validate()
    ankle_reserve: float | None = None
    fallbacks: tuple[str, ...] = DEFAULT_FALLBACKS  #: retries of a failed instant, in order (methods, free-rotations)
    #: "measured" COP, "fitted" to the net knee moments; None: measured when the inputs have a COP and the pelvis
    #: translations that place it and the knee FMU takes a COP, else fitted
    grf_point: str | None = None
    inertia: bool = True                     #: apply the inputs' leg inertial loads (False: quasi-static knee)
    fidelity: str = FIDELITIES[0]            #: knee FMU fidelity (kneefmu.vocabulary.FIDELITIES; "ef" the default)
    #: continuum fidelities: directory for the knee FMU's .vtu files of each converged instant (None: none)
    vtk_directory: str | None = None

    def validate(self) -> None:
        """Check every setting: an InputError naming its ``kneefmu run`` option (or, for a setting without one, the
        field) and the allowed range, before any FMU is built or loaded; fill in the muscle set's default ankle
        reserve. Ranges: :data:`REAL_RANGES`, :data:`COUNT_RANGES`, the method's settings
        (:func:`kneefmu_orchestrator.acceleration.method_settings`)."""
        if self.method not in METHODS:
            raise InputError(f"method {self.method!r}", column=OPTION_NAMES["method"], allowed=", ".join(METHODS))
        if not isinstance(self.method_settings, dict):
            raise InputError(f"method_settings {self.method_settings!r}", column="method_settings",
                             allowed="a dict of the method's constructor settings")
        _accelerator(self.method, self.method_settings)
        if self.interface not in INTERFACES:
            raise InputError(f"interface {self.interface!r}", column=OPTION_NAMES["interface"],
                             allowed=", ".join(INTERFACES))
        if self.contact_law not in (None, 0, 1, 2) or isinstance(self.contact_law, bool):
            raise InputError(f"contact law {self.contact_law!r}", column=OPTION_NAMES["contact_law"],
                             allowed="osim (0: as the .osim says), linear (1), nonlinear (2)")
        if self.grf_point not in (None, *GRF_POINT_MODES):
            raise InputError(f"grf point {self.grf_point!r}", column=OPTION_NAMES["grf_point"],
                             allowed=", ".join(GRF_POINT_MODES))
        if self.fidelity not in FIDELITIES:
            raise InputError(f"fidelity {self.fidelity!r}", column=OPTION_NAMES["fidelity"],
                             allowed=", ".join(FIDELITIES))
        if self.vtk_directory is not None and self.fidelity == FIDELITIES[0]:
            raise InputError(f"VTK export with knee fidelity {self.fidelity!r} (no deformable tissue)",
                             column=OPTION_NAMES["vtk_directory"],
                             allowed="a continuum fidelity: " + ", ".join(FIDELITIES[1:]))
        if self.muscle_set not in MUSCLE_SETS:
            raise InputError(f"muscle set {self.muscle_set!r}", column=OPTION_NAMES["muscle_set"],
                             allowed=", ".join(MUSCLE_SETS))
        if self.ankle_reserve is None:
            self.ankle_reserve = DEFAULT_ANKLE_RESERVES.get(self.muscle_set, 0.0)
        for name, (lo, lo_included, hi, unit) in REAL_RANGES.items():
            value = getattr(self, name)
            if value is None and name not in REQUIRED:
                continue
            if not real_in(value, lo, lo_included, hi):
                raise InputError(f"{name} = {value!r}", column=OPTION_NAMES.get(name, name),
                                 allowed=_range_text(lo, lo_included, hi, unit))
        for name, (lo, hi) in COUNT_RANGES.items():
            value = getattr(self, name)
            if value is None and name not in REQUIRED:
                continue
            if not count_in(value, lo, hi):
                raise InputError(f"{name} = {value!r}", column=OPTION_NAMES.get(name, name),
                                 allowed=f"an integer {lo}..{hi}")
        if isinstance(self.fallbacks, str):
            raise InputError(f"fallbacks {self.fallbacks!r}", column=OPTION_NAMES["fallbacks"],
                             allowed="a sequence of retry strategies")
        self.fallbacks = tuple(self.fallbacks)
        omega = self.method_settings.get("omega", self.method_settings.get("omega0"))
        for fb in self.fallbacks:
            if fb not in (FREE_ROTATIONS, PRESCRIBED_ROTATIONS) and fb not in METHODS:
                raise InputError(f"fallback {fb!r}", column=OPTION_NAMES["fallbacks"],
                                 allowed=", ".join([*METHODS, FREE_ROTATIONS, PRESCRIBED_ROTATIONS]))
            if fb in METHODS and fb != self.method:  # the retry's accelerator as the master makes it
                try:
                    _accelerator(fb, method_settings(fb, omega))
                except InputError as e:
                    raise InputError(f"{omega} (of --method {self.method}) is also the factor of the retry {fb!r} "
                                     "(--fallbacks)", column="--omega", allowed=e.allowed) from None

    def to_dict(self) -> dict:
        return asdict(self)
