"""Stance-phase input data: joint angles, inverse-dynamics moments and the right ground reaction force.

One :class:`StanceInputs` holds, per stance instant (``pct`` = % stance, 0 = heel strike, 100 = toe off):

* ``angles`` (n, 7), rad, in :data:`ANGLES` order: hip_flex_r, hip_add_r, hip_rot_r, knee_flex_r, knee_add_r,
  knee_rot_r, ankle_flex_r — the model coordinates of smith2019/lenhart2015 (positive = flexion, adduction,
  the model's positive rotation sense, ankle dorsiflexion).
* ``moments`` (n, 7), N·m, in :data:`MOMENTS` order (``<coordinate>_moment``): OpenSim inverse-dynamics
  generalized forces = the *internal (net) joint moment* acting on the distal segment, **positive in the
  positive direction of the coordinate** (e.g. ``knee_flex_r_moment`` > 0 is a net knee-flexor moment, < 0
  a net knee-extensor moment; ``ankle_flex_r_moment`` < 0 is plantarflexor). Clinical "external flexion
  moment" = internal extensor moment = negative ``knee_flex_r_moment``.
* ``grf`` (n, 3), N: force of the ground on the right foot, ground frame x forward, y up, z right.
* optional ``cop`` (n, 3), m: its centre of pressure in the ground frame; ``free_moment`` (n,), N·m: the
  vertical (y) free torque about the COP; ``pelvis`` (n, 3), rad: pelvis_tilt, pelvis_list, pelvis_rot (the
  pelvis orientation in ground, which orients the leg, and so gravity and the GRF, for the knee unit; absent =
  neutral pelvis); ``knee_translations`` (n, 3), m: knee_tx_r, knee_ty_r, knee_tz_r
  (tibia relative to femur, in the model's knee joint frames); ``time`` (n,), s.
* ``body_mass_kg``; ``provenance`` per quantity (kind ``measured`` / ``sourced keypoint`` / ``template`` /
  ``model`` (computed with the shipped model) /
  ``unspecified`` + free-text detail); ``source`` free text; the imposed ``keypoints`` of a reconstruction.

When ``normalised`` is True the moments (and free moment) are N·m/kg and the GRF is in body weights
(multiples of m·g, g = 9.80665 m/s²); :func:`scale_to_mass` turns such data into SI for a given mass.

CSV layout (see docs/inputs.md): '#' metadata lines, then a header ``pct_stance,[time_s,]<angles>_deg,
[knee_t?_r_m,]<moments>_Nm,grf_r_v?_N,[cop_r_p?_m,][grf_r_ty_Nm]``; angles may be ``_rad`` instead of
``_deg``; normalised files use ``_Nm_per_kg`` and ``_BW``.

Validated ranges (model coordinate ranges, degrees): hip_flex −60..150, hip_add/hip_rot ±60, knee_flex
−10..160, knee_add/knee_rot ±50, ankle_flex ±90; knee translations ±0.1 m.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline, PchipInterpolator

from .errors import InputError
from .gait_io import OpenSimTable, read_csv_table, read_opensim_table, write_csv_table

__all__ = [
    "ANGLES", "MOMENTS", "GRF", "COP", "KNEE_TRANSLATIONS", "PELVIS", "PELVIS_TRANSLATIONS", "LEG_INERTIA",
    "FREE_MOMENT", "ANGLE_RANGES_DEG",
    "DEFAULT_MASS_KG", "GRAVITY", "PROVENANCE_KINDS", "Provenance", "Keypoint", "StanceInputs",
    "load_stance_csv", "save_stance_csv", "from_opensim", "resample", "scale_to_mass", "normalise",
    "reconstruct_curve", "detect_stance",
]

ANGLES: tuple[str, ...] = ("hip_flex_r", "hip_add_r", "hip_rot_r", "knee_flex_r", "knee_add_r", "knee_rot_r",
                           "ankle_flex_r")
MOMENTS: tuple[str, ...] = tuple(a + "_moment" for a in ANGLES)
GRF: tuple[str, ...] = ("grf_r_vx", "grf_r_vy", "grf_r_vz")
COP: tuple[str, ...] = ("cop_r_px", "cop_r_py", "cop_r_pz")
KNEE_TRANSLATIONS: tuple[str, ...] = ("knee_tx_r", "knee_ty_r", "knee_tz_r")
PELVIS: tuple[str, ...] = ("pelvis_tilt", "pelvis_list", "pelvis_rot")
PELVIS_TRANSLATIONS: tuple[str, ...] = ("pelvis_tx", "pelvis_ty", "pelvis_tz")
#: d'Alembert force (N, ground axes, at the tibia_r origin) and moment (N·m, ground axes, about it) of the bodies
#: distal to the knee (kneefmu.inverse_dynamics): the inertial loads the knee unit applies.
LEG_INERTIA: tuple[str, ...] = ("leg_inertial_fx", "leg_inertial_fy", "leg_inertial_fz", "leg_inertial_mx",
                                "leg_inertial_my", "leg_inertial_mz")
PELVIS_TRANSLATION_RANGE_M = (-100.0, 100.0)
PELVIS_RANGE_DEG = (-90.0, 90.0)
FREE_MOMENT = "grf_r_ty"
ANGLE_RANGES_DEG: dict[str, tuple[float, float]] = {
    "hip_flex_r": (-60.0, 150.0), "hip_add_r": (-60.0, 60.0), "hip_rot_r": (-60.0, 60.0),
    "knee_flex_r": (-10.0, 160.0), "knee_add_r": (-50.0, 50.0), "knee_rot_r": (-50.0, 50.0),
    "ankle_flex_r": (-90.0, 90.0),
}
TRANSLATION_RANGE_M = (-0.1, 0.1)
DEFAULT_MASS_KG = 61.9
GRAVITY = 9.80665
PROVENANCE_KINDS = ("measured", "sourced keypoint", "template", "model", "unspecified")
FORMAT_TAG = "kneefmu-stance-inputs: 1"


@dataclass(frozen=True)
class Provenance:
    """Where one column came from: ``kind`` in :data:`PROVENANCE_KINDS` plus free-text ``detail``."""

    kind: str
    detail: str = ""

    def __post_init__(self):
        if self.kind not in PROVENANCE_KINDS:
            raise InputError(f"unknown provenance kind '{self.kind}'", column="provenance",
                             allowed=", ".join(PROVENANCE_KINDS))


@dataclass(frozen=True)
class Keypoint:
    """A sourced value a reconstructed curve must pass through.

    ``value`` is in the column's display unit (deg for angles, N·m or N·m/kg for moments, N or BW for GRF).
    ``kind``: 'value' (the curve equals ``value`` at ``pct``), 'max'/'min' (``value`` is the curve's
    maximum/minimum, reached at ``pct``; ``pct`` None = timing not sourced, the template's timing is used).
    """

    column: str
    kind: str
    value: float
    pct: float | None
    citation: str = ""
    note: str = ""

    def __post_init__(self):
        if self.kind not in ("value", "max", "min"):
            raise InputError(f"keypoint kind '{self.kind}'", column=self.column, allowed="value, max, min")
        if self.kind == "value" and self.pct is None:
            raise InputError("a 'value' keypoint needs its % stance", column=self.column)
        if self.pct is not None and not 0.0 <= self.pct <= 100.0:
            raise InputError(f"keypoint at {self.pct} % stance", column=self.column, allowed="0..100")


def _as2d(a, n: int, k: int, name: str) -> np.ndarray:
    arr = np.array(a, dtype=float)
    if arr.shape != (n, k):
        raise InputError(f"shape {arr.shape}, expected ({n}, {k})", column=name)
    return arr


@dataclass
class StanceInputs:
    """Stance-phase inputs sampled at ``pct`` (% stance). See the module docstring for units and signs."""

    pct: np.ndarray
    angles: np.ndarray
    moments: np.ndarray
    grf: np.ndarray
    body_mass_kg: float | None
    cop: np.ndarray | None = None
    knee_translations: np.ndarray | None = None
    free_moment: np.ndarray | None = None
    pelvis: np.ndarray | None = None
    pelvis_translations: np.ndarray | None = None
    leg_inertia: np.ndarray | None = None
    time: np.ndarray | None = None
    normalised: bool = False
    provenance: dict[str, Provenance] = field(default_factory=dict)
    source: str = ""
    keypoints: tuple[Keypoint, ...] = ()
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        self.pct = np.array(self.pct, dtype=float).reshape(-1)
        n = self.pct.size
        self.angles = _as2d(self.angles, n, 7, "angles")
        self.moments = _as2d(self.moments, n, 7, "moments")
        self.grf = _as2d(self.grf, n, 3, "grf")
        if self.cop is not None:
            self.cop = _as2d(self.cop, n, 3, "cop")
        if self.knee_translations is not None:
            self.knee_translations = _as2d(self.knee_translations, n, 3, "knee_translations")
        if self.pelvis is not None:
            self.pelvis = _as2d(self.pelvis, n, 3, "pelvis")
        if self.pelvis_translations is not None:
            self.pelvis_translations = _as2d(self.pelvis_translations, n, 3, "pelvis_translations")
        if self.leg_inertia is not None:
            self.leg_inertia = _as2d(self.leg_inertia, n, 6, "leg_inertia")
        if self.free_moment is not None:
            self.free_moment = _as2d(np.reshape(self.free_moment, (-1, 1)), n, 1, FREE_MOMENT)[:, 0]
        if self.time is not None:
            self.time = _as2d(np.reshape(self.time, (-1, 1)), n, 1, "time_s")[:, 0]
        self.provenance = dict(self.provenance)
        for q in self.quantities():
            self.provenance.setdefault(q, Provenance("unspecified"))
        self.keypoints = tuple(self.keypoints)
        self.notes = tuple(self.notes)
        self.validate()

    # --- access -------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.pct.size

    def rows(self, idx: Sequence[int]) -> "StanceInputs":
        """The instants ``idx`` (row indices, increasing) of every per-instant array."""
        idx = np.asarray(idx, dtype=int)
        per_instant = ("pct", "angles", "moments", "grf", "cop", "knee_translations", "free_moment", "time", "pelvis",
                       "pelvis_translations", "leg_inertia")
        return replace(self, **{k: None if getattr(self, k) is None else getattr(self, k)[idx] for k in per_instant})

    def quantities(self) -> list[str]:
        """Names of the quantities present, in CSV column order."""
        q = list(ANGLES)
        if self.pelvis is not None:
            q += PELVIS
        if self.pelvis_translations is not None:
            q += PELVIS_TRANSLATIONS
        if self.knee_translations is not None:
            q += KNEE_TRANSLATIONS
        q += list(MOMENTS) + list(GRF)
        if self.cop is not None:
            q += COP
        if self.free_moment is not None:
            q.append(FREE_MOMENT)
        if self.leg_inertia is not None:
            q += LEG_INERTIA
        return q

    def column(self, name: str) -> np.ndarray:
        """One quantity in internal units (rad, m, N·m or N·m/kg, N or BW)."""
        for names, arr in ((ANGLES, self.angles), (MOMENTS, self.moments), (GRF, self.grf),
                           (COP, self.cop), (KNEE_TRANSLATIONS, self.knee_translations), (PELVIS, self.pelvis),
                           (PELVIS_TRANSLATIONS, self.pelvis_translations), (LEG_INERTIA, self.leg_inertia)):
            if name in names:
                if arr is None:
                    break
                return arr[:, names.index(name)].copy()
        else:
            if name == FREE_MOMENT and self.free_moment is not None:
                return self.free_moment.copy()
            if name in ("time", "time_s") and self.time is not None:
                return self.time.copy()
        raise InputError("no such quantity in these stance inputs", column=name,
                         allowed=", ".join(self.quantities()))

    def display(self, name: str) -> np.ndarray:
        """One quantity in its CSV display unit (angles in degrees, everything else as :meth:`column`)."""
        v = self.column(name)
        return np.degrees(v) if name in ANGLES or name in PELVIS else v

    # --- checks -------------------------------------------------------------------------------------
    def validate(self, *, source: str | None = None, row_lines: Sequence[int] | None = None) -> None:
        """Raise InputError naming the column (and file/line when known) for any value out of range."""
        def line(i):
            return int(row_lines[i]) if row_lines is not None else None

        if self.n < 2:
            raise InputError(f"{self.n} stance samples", source=source, column="pct_stance", allowed=">= 2")
        d = np.diff(self.pct)
        if np.any(d <= 0):
            i = int(np.argmax(d <= 0)) + 1
            raise InputError("% stance must strictly increase", source=source, line=line(i), column="pct_stance")
        bad = np.flatnonzero((self.pct < -1e-9) | (self.pct > 100 + 1e-9))
        if bad.size:
            raise InputError(f"{self.pct[bad[0]]:g} % stance", source=source, line=line(bad[0]),
                             column="pct_stance", allowed="0..100")
        for q in self.quantities():
            v = self.column(q)
            nf = np.flatnonzero(~np.isfinite(v))
            if nf.size:
                raise InputError("non-finite value", source=source, line=line(nf[0]), column=q,
                                 allowed="finite numbers")
        for j, a in enumerate(ANGLES):
            lo, hi = ANGLE_RANGES_DEG[a]
            deg = np.degrees(self.angles[:, j])
            out = np.flatnonzero((deg < lo - 1e-9) | (deg > hi + 1e-9))
            if out.size:
                raise InputError(f"angle {deg[out[0]]:.3f} deg out of the model coordinate range",
                                 source=source, line=line(out[0]), column=a, allowed=f"{lo:g}..{hi:g} deg")
        if self.pelvis is not None:
            lo, hi = PELVIS_RANGE_DEG
            for j, a in enumerate(PELVIS):
                deg = np.degrees(self.pelvis[:, j])
                out = np.flatnonzero((deg < lo) | (deg > hi))
                if out.size:
                    raise InputError(f"pelvis angle {deg[out[0]]:.3f} deg", source=source, line=line(out[0]),
                                     column=a, allowed=f"{lo:g}..{hi:g} deg")
        if self.pelvis_translations is not None:
            lo, hi = PELVIS_TRANSLATION_RANGE_M
            for j, a in enumerate(PELVIS_TRANSLATIONS):
                out = np.flatnonzero((self.pelvis_translations[:, j] < lo) | (self.pelvis_translations[:, j] > hi))
                if out.size:
                    raise InputError(f"pelvis translation {self.pelvis_translations[out[0], j]:g} m", source=source,
                                     line=line(out[0]), column=a, allowed=f"{lo:g}..{hi:g} m")
        if self.knee_translations is not None:
            lo, hi = TRANSLATION_RANGE_M
            for j, a in enumerate(KNEE_TRANSLATIONS):
                out = np.flatnonzero((self.knee_translations[:, j] < lo) | (self.knee_translations[:, j] > hi))
                if out.size:
                    raise InputError(f"translation {self.knee_translations[out[0], j]:g} m", source=source,
                                     line=line(out[0]), column=a, allowed=f"{lo:g}..{hi:g} m")
        if self.time is not None and np.any(np.diff(self.time) <= 0):
            raise InputError("time must strictly increase", source=source, column="time_s")
        if self.normalised:
            if self.body_mass_kg is not None:
                raise InputError("normalised data carry no body mass", source=source, column="body_mass_kg")
        elif self.body_mass_kg is None or not (0.0 < self.body_mass_kg < 500.0):
            raise InputError(f"body mass {self.body_mass_kg}", source=source, column="body_mass_kg",
                             allowed="0 < m < 500 kg")


# ------------------------------------------------------------------------------------------------------
# CSV
# ------------------------------------------------------------------------------------------------------
def _units(q: str, normalised: bool) -> str:
    if q in ANGLES or q in PELVIS:
        return "deg"
    if q in KNEE_TRANSLATIONS or q in COP or q in PELVIS_TRANSLATIONS:
        return "m"
    if q in MOMENTS or q == FREE_MOMENT or q in LEG_INERTIA[3:]:
        return "Nm_per_kg" if normalised else "Nm"
    if q in GRF or q in LEG_INERTIA[:3]:
        return "BW" if normalised else "N"
    raise KeyError(q)


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def save_stance_csv(inputs: StanceInputs, path: str | Path) -> None:
    """Write ``inputs`` as CSV; '#' header lines record body mass, source, per-column provenance, keypoints."""
    comments = [FORMAT_TAG,
                f"body_mass_kg: {'none' if inputs.body_mass_kg is None else _fmt(inputs.body_mass_kg)}",
                f"normalised: {'yes' if inputs.normalised else 'no'}"]
    for ln in inputs.source.splitlines() or [""]:
        comments.append(f"source: {ln}")
    for q in inputs.quantities():
        p = inputs.provenance[q]
        comments.append(f"provenance: {q} | {p.kind} | {p.detail}".rstrip(" |") if not p.detail
                        else f"provenance: {q} | {p.kind} | {p.detail}")
    for k in inputs.keypoints:
        pct = "template" if k.pct is None else _fmt(k.pct)
        fields = [f"column={k.column}", f"kind={k.kind}", f"pct={pct}", f"value={_fmt(k.value)}",
                  f"unit={_units(k.column, inputs.normalised)}", f"citation={k.citation}", f"note={k.note}"]
        comments.append("keypoint: " + " | ".join(f.replace("|", "/") if i > 4 else f
                                                  for i, f in enumerate(fields)))
    for note in inputs.notes:
        for ln in note.splitlines():
            comments.append(f"note: {ln}")
    labels = ["pct_stance"]
    cols = [inputs.pct]
    if inputs.time is not None:
        labels.append("time_s")
        cols.append(inputs.time)
    for q in inputs.quantities():
        labels.append(f"{q}_{_units(q, inputs.normalised)}")
        cols.append(inputs.display(q))
    write_csv_table(path, labels, np.column_stack(cols), comments)


def _parse_keypoint(text: str, source: str) -> Keypoint:
    kv = {}
    for part in text.split(" | "):
        if "=" not in part:
            raise InputError(f"malformed keypoint metadata '{text}'", source=source, column="keypoint")
        k, v = part.split("=", 1)
        kv[k.strip()] = v.strip()
    try:
        pct = None if kv["pct"] == "template" else float(kv["pct"])
        return Keypoint(kv["column"], kv["kind"], float(kv["value"]), pct, kv.get("citation", ""),
                        kv.get("note", ""))
    except (KeyError, ValueError) as e:
        raise InputError(f"malformed keypoint metadata '{text}' ({e})", source=source, column="keypoint") from None


def load_stance_csv(path: str | Path) -> StanceInputs:
    """Read a stance-inputs CSV (layout in the module docstring / docs/inputs.md)."""
    t = read_csv_table(path)
    src = t.source
    meta_mass: str | None = None
    normalised = False
    source_lines, notes, keypoints = [], [], []
    provenance: dict[str, Provenance] = {}
    for c in t.comments:
        key, _, val = c.partition(":")
        key, val = key.strip(), val.strip()
        if key == "body_mass_kg":
            meta_mass = val
        elif key == "normalised":
            normalised = val.lower() in ("yes", "true", "1")
        elif key == "source":
            source_lines.append(val)
        elif key == "provenance":
            parts = [p.strip() for p in val.split(" | ", 2)]
            if len(parts) < 2:
                raise InputError(f"malformed provenance metadata '{c}'", source=src, column="provenance")
            provenance[parts[0]] = Provenance(parts[1], parts[2] if len(parts) > 2 else "")
        elif key == "keypoint":
            keypoints.append(_parse_keypoint(val, src))
        elif key == "note":
            notes.append(val)
    def get(q: str, required: bool = True) -> np.ndarray | None:
        units = [_units(q, normalised)] + (["rad"] if q in ANGLES or q in PELVIS else [])
        for u in units:
            lab = f"{q}_{u}"
            if t.has(lab):
                v = t.column(lab)
                return np.radians(v) if u == "deg" else v
        if required:
            raise InputError("missing column", source=src, line=t.header_line, column=f"{q}_{units[0]}")
        return None

    def group(names: Sequence[str]) -> np.ndarray | None:
        vals = [get(q, required=False) for q in names]
        if all(v is None for v in vals):
            return None
        for q, v in zip(names, vals):
            if v is None:
                raise InputError("missing column (the group is all-or-none: " + ", ".join(names) + ")",
                                 source=src, line=t.header_line, column=f"{q}_{_units(q, normalised)}")
        return np.column_stack(vals)

    t.require(["pct_stance"])
    if meta_mass is None or meta_mass.lower() == "none":
        mass = None
    else:
        try:
            mass = float(meta_mass)
        except ValueError:
            raise InputError(f"body_mass_kg metadata '{meta_mass}' is not a number", source=src,
                             column="body_mass_kg") from None
    angles = np.column_stack([get(q) for q in ANGLES])
    moments = np.column_stack([get(q) for q in MOMENTS])
    grf = np.column_stack([get(q) for q in GRF])
    free = get(FREE_MOMENT, required=False)
    time = t.column("time_s") if t.has("time_s") else None
    fields = dict(pct=t.column("pct_stance"), angles=angles, moments=moments, grf=grf, body_mass_kg=mass,
                  cop=group(COP), knee_translations=group(KNEE_TRANSLATIONS), pelvis=group(PELVIS),
                  pelvis_translations=group(PELVIS_TRANSLATIONS), leg_inertia=group(LEG_INERTIA),
                  free_moment=free, time=time,
                  normalised=normalised, provenance=provenance, source="\n".join(source_lines),
                  keypoints=tuple(keypoints), notes=tuple(notes))
    try:
        return StanceInputs(**fields)
    except InputError as err:
        if err.source:
            raise
        # repeat the check with the file name and the line of each row, so the error says where
        probe = object.__new__(StanceInputs)
        probe.__dict__.update(fields)
        probe.validate(source=src, row_lines=t.row_lines)
        raise InputError(str(err), source=src, column=err.column, allowed=err.allowed) from None


# ------------------------------------------------------------------------------------------------------
# OpenSim files
# ------------------------------------------------------------------------------------------------------
def _plate_identifiers(ext_loads: str | Path, body: str) -> tuple[str, str, str]:
    src = str(ext_loads)
    try:
        root = ET.parse(src).getroot()
    except (OSError, ET.ParseError) as e:
        raise InputError(f"cannot read external loads XML ({e})", source=src) from None
    for ef in root.iter("ExternalForce"):
        if (ef.findtext("applied_to_body") or "").strip() == body:
            for tag in ("force_expressed_in_body", "point_expressed_in_body"):
                frame = (ef.findtext(tag) or "ground").strip()
                if frame != "ground":
                    raise InputError(f"{tag} is '{frame}'", source=src, column=tag, allowed="ground")
            return tuple((ef.findtext(t) or "").strip() for t in
                         ("force_identifier", "point_identifier", "torque_identifier"))  # type: ignore
    raise InputError(f"no ExternalForce applied to body '{body}'", source=src, column="applied_to_body")


def _check_window(tab: OpenSimTable, t0: float, t1: float, margin: float = 0.0) -> None:
    tt = tab.time
    if t0 - margin < tt[0] - 1e-9 or t1 + margin > tt[-1] + 1e-9:
        what = f" (with {margin * 1e3:g} ms either side for the time derivatives)" if margin else ""
        raise InputError(f"stance {t0:g}..{t1:g} s{what} is outside the file's time range", source=tab.source,
                         column="time", allowed=f"{tt[0]:g}..{tt[-1]:g} s")


def _moving_average(x: np.ndarray, k: int) -> np.ndarray:
    if k <= 1:
        return x.copy()
    pad = k // 2
    xp = np.pad(x, (pad, pad), mode="edge")
    return np.convolve(xp, np.ones(k) / k, mode="valid")


def detect_stance(grf_mot: str | Path, *, force_identifier: str = "ground_force_2_v",
                  threshold_n: float = 20.0) -> tuple[float, float]:
    """Heel strike and toe off (s) of the longest interval with vertical force > ``threshold_n`` (linear
    interpolation at the crossings)."""
    tab = read_opensim_table(grf_mot)
    t, fy = tab.time, tab.column(force_identifier + "y")
    on = fy > threshold_n
    if not on.any():
        raise InputError(f"vertical force never exceeds {threshold_n} N", source=tab.source,
                         column=force_identifier + "y")
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    starts, ends = edges[0::2], edges[1::2] - 1
    j = int(np.argmax(ends - starts))
    i0, i1 = starts[j], ends[j]

    def cross(a, b):
        return t[a] + (threshold_n - fy[a]) * (t[b] - t[a]) / (fy[b] - fy[a])
    hs = cross(i0 - 1, i0) if i0 > 0 else t[i0]
    to = cross(i1, i1 + 1) if i1 + 1 < t.size else t[i1]
    return float(hs), float(to)


def from_opensim(ik_mot: str | Path, id_sto: str | Path | None, grf_mot: str | Path, heel_strike: float,
                 toe_off: float, *, body_mass_kg: float, n_points: int = 101,
                 ext_loads: str | Path | None = None, body: str = "calcn_r",
                 force_identifier: str = "ground_force_2_v", point_identifier: str = "ground_force_2_p",
                 torque_identifier: str = "ground_torque_2_", coordinates: dict[str, str] | None = None,
                 moment_suffix: str = "_moment", grf_smoothing_s: float = 0.010,
                 knee_translations: bool = True, pelvis: bool = True, in_degrees: bool | None = None,
                 cutoff_hz: float = 6.0, dynamic: bool = True, model=None,
                 source: str = "") -> StanceInputs:
    """Build stance inputs from a user's OpenSim IK motion, GRF motion and (optionally) ID storage files.

    ``id_sto=None`` (recommended): the net joint moments are computed here by :mod:`kneefmu.inverse_dynamics`
    (Newton–Euler on the shipped model, or ``model``, an :class:`kneefmu.osim.OsimModel`; IK low-pass filtered at
    ``cutoff_hz`` with a zero-lag Butterworth; ``dynamic=False`` for quasi-static moments), the angles are the
    filtered IK, and the inertial loads of the leg below the knee and the pelvis translations are added, so that
    the knee unit applies exactly the loads the moments came from. With an ID file its moments are read instead:
    they must be net joint moments (no ligament or contact force active in that ID).

    ``coordinates`` maps our quantity names (:data:`ANGLES`, :data:`KNEE_TRANSLATIONS`) to the file's labels
    (default: identical); the ID column of coordinate ``c`` is ``c + moment_suffix``. With ``ext_loads``
    (an OpenSim ExternalLoads XML) the plate applied to ``body`` gives the identifiers; otherwise
    ``force_identifier + 'x'/'y'/'z'`` etc. are used. The force and COP moments (F_y·p) are smoothed by a
    centred moving average of ``grf_smoothing_s`` (0 = none) and the COP is their ratio, which preserves the
    moment of the smoothed force. Angles (with an ID file): IK values interpolated by cubic spline, converted to rad
    when the header says ``inDegrees=yes`` (override with ``in_degrees``); ID by cubic spline; GRF linearly.
    """
    if not toe_off > heel_strike:
        raise InputError(f"toe off {toe_off} s <= heel strike {heel_strike} s", column="toe_off")
    if n_points < 2:
        raise InputError(f"n_points = {n_points}", column="n_points", allowed=">= 2")
    if ext_loads is not None:
        force_identifier, point_identifier, torque_identifier = _plate_identifiers(ext_loads, body)
    cmap = {q: q for q in ANGLES + KNEE_TRANSLATIONS + PELVIS + PELVIS_TRANSLATIONS}
    cmap.update(coordinates or {})
    ik, gr = read_opensim_table(ik_mot), read_opensim_table(grf_mot)
    idt = read_opensim_table(id_sto) if id_sto is not None else None
    for tab in (ik, gr) + ((idt,) if idt is not None else ()):
        _check_window(tab, heel_strike, toe_off, margin=2.5e-3 if (tab is ik and idt is None) else 0.0)
    deg = ik.in_degrees if in_degrees is None else in_degrees
    if deg is None:
        raise InputError("header does not say inDegrees=yes/no; pass in_degrees", source=ik.source,
                         column="inDegrees")
    pct = np.linspace(0.0, 100.0, n_points)
    t = heel_strike + pct / 100.0 * (toe_off - heel_strike)

    tg = gr.time
    dt = float(np.median(np.diff(tg)))
    k = max(1, int(round(grf_smoothing_s / dt)) // 2 * 2 + 1) if grf_smoothing_s > 0 else 1
    f = [_moving_average(gr.column(force_identifier + a), k) for a in "xyz"]
    fy_raw = gr.column(force_identifier + "y")
    m_x = _moving_average(fy_raw * gr.column(point_identifier + "x"), k)
    m_z = _moving_average(fy_raw * gr.column(point_identifier + "z"), k)
    py = _moving_average(gr.column(point_identifier + "y"), k)
    tq = _moving_average(gr.column(torque_identifier + "y"), k)
    grf = np.column_stack([np.interp(t, tg, fi) for fi in f])
    fy_t = np.interp(t, tg, f[1])
    if np.any(fy_t <= 1.0):
        i = int(np.argmax(fy_t <= 1.0))
        raise InputError(f"vertical force {fy_t[i]:.3g} N at {t[i]:.4f} s ({pct[i]:g} % stance): the COP is "
                         "undefined; check heel strike/toe off", source=gr.source,
                         column=force_identifier + "y", allowed="> 1 N within stance")
    cop = np.column_stack([np.interp(t, tg, m_x) / fy_t, np.interp(t, tg, py), np.interp(t, tg, m_z) / fy_t])
    free = np.interp(t, tg, tq)

    has_pelvis = pelvis and all(ik.has(cmap[q]) for q in PELVIS)
    has_pelvis_t = has_pelvis and all(ik.has(cmap[q]) for q in PELVIS_TRANSLATIONS)
    leg_inertia = None
    if idt is None:
        from .inverse_dynamics import LegInverseDynamics, smooth_motion

        idyn = LegInverseDynamics(model)
        file_labels = {cmap[q]: q for q in cmap if ik.has(cmap[q])}
        ours = [lab for lab in ik.labels if lab != "time"]
        unknown = [lab for lab in ours if lab not in idyn.skeleton.coordinates and lab not in file_labels]
        keep = [lab for lab in ours if lab not in unknown]
        motion = smooth_motion(ik, in_degrees=deg, cutoff_hz=cutoff_hz, coordinates=keep, skeleton=idyn.skeleton,
                               rename=file_labels)
        loads = idyn.solve(motion, t, grf, cop, free, dynamic=dynamic)
        moments = loads.moments
        leg_inertia = np.column_stack([loads.leg_inertial_force, loads.leg_inertial_moment])

        def sample(names):
            return motion.sample(t, names)
        angles = sample(ANGLES)
        kt = sample(KNEE_TRANSLATIONS) if knee_translations else None
        pel = sample(PELVIS) if has_pelvis else None
        pel_t = sample(PELVIS_TRANSLATIONS) if has_pelvis_t else None
    else:
        def spline(tab: OpenSimTable, label: str) -> np.ndarray:
            return CubicSpline(tab.time, tab.column(label))(t)

        angles = np.column_stack([spline(ik, cmap[q]) for q in ANGLES])
        kt = np.column_stack([spline(ik, cmap[q]) for q in KNEE_TRANSLATIONS]) if knee_translations else None
        pel = np.column_stack([spline(ik, cmap[q]) for q in PELVIS]) if has_pelvis else None
        pel_t = np.column_stack([spline(ik, cmap[q]) for q in PELVIS_TRANSLATIONS]) if has_pelvis_t else None
        if deg:
            angles = np.radians(angles)
            pel = None if pel is None else np.radians(pel)
        moments = np.column_stack([spline(idt, cmap[q] + moment_suffix) for q in ANGLES])
    names = lambda p: f"{Path(p).name}"  # noqa: E731
    ik_columns = (ANGLES + (KNEE_TRANSLATIONS if kt is not None else ()) + (PELVIS if pel is not None else ())
                  + (PELVIS_TRANSLATIONS if pel_t is not None else ()))
    filt = f", {cutoff_hz:g} Hz zero-lag low-pass" if idt is None and cutoff_hz > 0 else ""
    prov = {q: Provenance("measured", f"inverse kinematics, {names(ik_mot)}{filt}") for q in ik_columns}
    if idt is not None:
        prov.update({q: Provenance("measured", f"inverse dynamics, {names(id_sto)}") for q in MOMENTS})
    else:
        how = ("net joint moment, kneefmu.inverse_dynamics (Newton-Euler on the model, "
               + ("dynamic" if dynamic else "quasi-static") + f") from {names(ik_mot)}{filt} and the force plate")
        prov.update({q: Provenance("model", how) for q in MOMENTS})
        prov.update({q: Provenance("model", "d'Alembert load of the bodies distal to the knee, kneefmu."
                                   f"inverse_dynamics, from {names(ik_mot)}{filt}") for q in LEG_INERTIA})
    gdet = f"force plate ({force_identifier}*), {names(grf_mot)}, {grf_smoothing_s * 1000:g} ms moving average"
    prov.update({q: Provenance("measured", gdet) for q in GRF + COP + (FREE_MOMENT,)})
    files = ", ".join(names(p) for p in (ik_mot, id_sto, grf_mot) if p is not None)
    src = source or (f"OpenSim files {files}; heel strike {heel_strike:.4f} s, toe off {toe_off:.4f} s")
    return StanceInputs(pct=pct, angles=angles, moments=moments, grf=grf, body_mass_kg=float(body_mass_kg),
                        cop=cop, knee_translations=kt, pelvis=pel, pelvis_translations=pel_t, leg_inertia=leg_inertia,
                        free_moment=free, time=t, provenance=prov, source=src)


# ------------------------------------------------------------------------------------------------------
# resampling and scaling
# ------------------------------------------------------------------------------------------------------
def resample(inputs: StanceInputs, pct: Iterable[float]) -> StanceInputs:
    """Cubic-spline (not-a-knot) resampling of every column to the % stance values ``pct``.

    Values at the original instants are reproduced exactly; no extrapolation beyond the data."""
    new = np.array(list(pct), dtype=float).reshape(-1)
    lo, hi = inputs.pct[0], inputs.pct[-1]
    bad = np.flatnonzero((new < lo - 1e-9) | (new > hi + 1e-9))
    if bad.size:
        raise InputError(f"{new[bad[0]]:g} % stance requested", column="pct_stance", allowed=f"{lo:g}..{hi:g}")
    if new.size < 2 or np.any(np.diff(new) <= 0):
        raise InputError("requested % stance must strictly increase (>= 2 values)", column="pct_stance")

    def rs(a):
        return None if a is None else CubicSpline(inputs.pct, a, axis=0)(new)
    return replace(inputs, pct=new, angles=rs(inputs.angles), moments=rs(inputs.moments), grf=rs(inputs.grf),
                   cop=rs(inputs.cop), knee_translations=rs(inputs.knee_translations), pelvis=rs(inputs.pelvis),
                   pelvis_translations=rs(inputs.pelvis_translations), leg_inertia=rs(inputs.leg_inertia),
                   free_moment=rs(inputs.free_moment), time=rs(inputs.time))


def scale_to_mass(inputs: StanceInputs, mass_kg: float = DEFAULT_MASS_KG) -> StanceInputs:
    """Moments and forces for a subject of ``mass_kg``.

    Normalised inputs (N·m/kg, BW) are multiplied by m (moments) and m·g (GRF); SI inputs are rescaled
    by ``mass_kg / body_mass_kg``. Angles, COP and translations are unchanged."""
    if not (0.0 < mass_kg < 500.0):
        raise InputError(f"mass {mass_kg} kg", column="mass_kg", allowed="0 < m < 500 kg")
    if inputs.normalised:
        fm, fg = mass_kg, mass_kg * GRAVITY
    else:
        fm = fg = mass_kg / inputs.body_mass_kg
    return replace(inputs, moments=inputs.moments * fm, grf=inputs.grf * fg,
                   free_moment=None if inputs.free_moment is None else inputs.free_moment * fm,
                   leg_inertia=_scaled_inertia(inputs.leg_inertia, fg, fm),
                   body_mass_kg=float(mass_kg), normalised=False)


def _scaled_inertia(a: np.ndarray | None, f_force: float, f_moment: float) -> np.ndarray | None:
    return None if a is None else np.column_stack([a[:, :3] * f_force, a[:, 3:] * f_moment])


def normalise(inputs: StanceInputs) -> StanceInputs:
    """Moments per kg (N·m/kg) and GRF in body weights, from SI inputs with a body mass."""
    if inputs.normalised:
        return replace(inputs)
    m = inputs.body_mass_kg
    return replace(inputs, moments=inputs.moments / m, grf=inputs.grf / (m * GRAVITY),
                   free_moment=None if inputs.free_moment is None else inputs.free_moment / m,
                   leg_inertia=_scaled_inertia(inputs.leg_inertia, 1.0 / (m * GRAVITY), 1.0 / m),
                   body_mass_kg=None, normalised=True)


# ------------------------------------------------------------------------------------------------------
# reconstruction of a curve from a template and sourced keypoints
# ------------------------------------------------------------------------------------------------------
def _extremum(fn, kind: str) -> tuple[float, float]:
    """Location and value of the max/min of ``fn`` on [0, 100] % stance (grid 0.01 %)."""
    x = np.linspace(0.0, 100.0, 10001)
    y = fn(x)
    i = int(np.argmax(y) if kind == "max" else np.argmin(y))
    return float(x[i]), float(y[i])


def reconstruct_curve(pct: np.ndarray, template: np.ndarray, keypoints: Sequence[Keypoint], *,
                      mode: str, min_lobe_fraction: float = 0.25) -> tuple[np.ndarray, list[Keypoint], dict]:
    """A smooth curve on ``pct`` (0..100) with the template's shape that passes through ``keypoints``.

    1. *Time warp*: every timed interior 'max'/'min' keypoint whose lobe exists in the template (for
       ``mode='scale'``: same sign and at least ``min_lobe_fraction`` of the keypoint's magnitude) moves the
       template's global max/min to the keypoint's timing; the warp is a monotone PCHIP through
       (0,0), the anchors and (100,100).
    2. *Amplitude*: ``mode='scale'`` (moments, forces) multiplies by the least-squares ratio of the peak
       keypoints to the matching template peaks; ``mode='offset'`` (angles) keeps the amplitude.
    3. *Correction*: a C1 piecewise-cubic Hermite function through the remaining residuals at the keypoints,
       with slope 0 at 'value' keypoints and the slope that makes the curve stationary at 'max'/'min'
       keypoints; in 'scale' mode it is pinned to 0 (slope 0) at 0 % and 100 % (the template's end values
       are kept), in 'offset' mode it is constant beyond the outermost keypoints.

    Untimed 'max'/'min' keypoints use the (warped) template's extremum timing and are rejected in 'scale'
    mode when that lobe does not exist. Returns (curve, keypoints with their pct resolved, info) where
    info = {'scale', 'anchors', 'rejected': [(keypoint, reason)]}.
    """
    if mode not in ("scale", "offset"):
        raise InputError(f"mode '{mode}'", column="mode", allowed="scale, offset")
    pct = np.asarray(pct, float)
    tpl = CubicSpline(pct, np.asarray(template, float))
    anchors, rejected = [], []
    peak_pairs = []                     # (keypoint, template peak value) for the amplitude fit

    def lobe_ok(kind, v):
        loc, val = _extremum(tpl, kind)
        if mode == "scale" and not (np.sign(val) == np.sign(v) and abs(val) >= min_lobe_fraction * abs(v)):
            return None
        return loc, val

    for kp in keypoints:
        if kp.kind in ("max", "min") and kp.pct is not None and 0.0 < kp.pct < 100.0:
            lo = lobe_ok(kp.kind, kp.value)
            if lo is not None:
                anchors.append((kp.pct, lo[0]))
                peak_pairs.append((kp, lo[1]))
    anchors.sort()
    xs = [0.0] + [a for a, _ in anchors] + [100.0]
    ys = [0.0] + [b for _, b in anchors] + [100.0]
    if np.any(np.diff(xs) <= 0) or np.any(np.diff(ys) <= 0):
        raise InputError("keypoint peak timings are not in the template's order (cannot warp monotonically)",
                         column=keypoints[0].column if keypoints else None)
    warp = PchipInterpolator(xs, ys)

    def q0(x):
        return tpl(warp(x))

    def dq0(x):
        return tpl(warp(x), 1) * warp(x, 1)

    resolved = []
    for kp in keypoints:
        if kp.pct is None:
            if mode == "scale":
                lo = lobe_ok(kp.kind, kp.value)
                if lo is None:
                    rejected.append((kp, "no matching lobe in the template and no sourced timing"))
                    continue
            loc, val = _extremum(q0, kp.kind)
            if mode == "scale":
                peak_pairs.append((kp, val))
            resolved.append(replace(kp, pct=round(loc, 2)))
        else:
            resolved.append(kp)
    s = 1.0
    if mode == "scale" and peak_pairs:
        tv = np.array([v for _, v in peak_pairs])
        kv = np.array([k.value for k, _ in peak_pairs])
        s = float(tv @ kv / (tv @ tv))
    nodes: dict[float, tuple[float, float]] = {}
    for kp in resolved:
        p = float(kp.pct)
        if p in nodes:
            raise InputError(f"two keypoints at {p:g} % stance", column=kp.column)
        r = kp.value - s * float(q0(p))
        slope = -s * float(dq0(p)) if kp.kind in ("max", "min") else 0.0
        nodes[p] = (r, slope)
    if mode == "scale":
        nodes.setdefault(0.0, (0.0, 0.0))
        nodes.setdefault(100.0, (0.0, 0.0))
    x = np.asarray(pct)
    if not nodes:
        corr = np.zeros_like(x)
    elif len(nodes) == 1:
        corr = np.full_like(x, next(iter(nodes.values()))[0])
    else:
        ps = np.array(sorted(nodes))
        rs = np.array([nodes[p][0] for p in ps])
        ds = np.array([nodes[p][1] for p in ps])
        h = CubicHermiteSpline(ps, rs, ds)
        corr = np.where(x < ps[0], rs[0], np.where(x > ps[-1], rs[-1], h(np.clip(x, ps[0], ps[-1]))))
    curve = s * q0(x) + corr
    return curve, resolved, {"scale": s, "anchors": anchors, "rejected": rejected}
