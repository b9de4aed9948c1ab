"""``kneefmu`` command line: run the coupled stance simulation, report, build the FMUs, inspect/convert inputs.

Exit codes: 0 = every instant converged (or the command succeeded), 1 = some instants failed, or the results file
could not be written (disk full, I/O error: the message names the file and the OS error; the instants written
before are kept, ``--resume`` continues), 2 = bad input or usage (the message names the file / line / column or the
option; an existing results file without --resume / --overwrite, a resume by a different run, an --out that cannot
be written, a given FMU that is not one).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from kneefmu.errors import InputError, KneefmuError, ModelError
from kneefmu.resources import MUSCLE_SETS, gait_input_path
from kneefmu.stance.csv_format import load_stance_csv
from kneefmu.stance.inputs import DEFAULT_MASS_KG, GRAVITY, GRF, MOMENTS
from kneefmu.vocabulary import CONTACT_LAWS, DOFS, FIDELITIES

from .acceleration import METHODS, method_settings
from .coupling_interface import INTERFACES
from .fmu_files import DEFAULT_FMU_DIR, KNEE_FMU_NAME, MS_FMU_NAME, locate_fmus
from .instant_result import InstantResult
from .options import DEFAULT_ANKLE_RESERVES, DEFAULT_FALLBACKS, DEFAULT_FORCE_TOLERANCE, DEFAULT_METHOD, MasterOptions
from .run import RunSummary
from .run_inputs import ACTIVITIES, load_inputs

DEFAULTS = MasterOptions()


# --------------------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------------------
def parse_pct(spec: str) -> list[float]:
    """'0:100:5' (start:stop:step, stop included), '0,10,50' or '50' -> % stance values."""
    spec = spec.strip()
    try:
        if ":" in spec:
            parts = [float(p) for p in spec.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            start, stop = parts[0], parts[1]
            step = parts[2] if len(parts) == 3 else 5.0
            if step <= 0 or stop < start:
                raise ValueError
            n = int(np.floor((stop - start) / step + 1e-9)) + 1
            vals = [round(start + i * step, 10) for i in range(n)]
        else:
            vals = [float(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        raise InputError(f"cannot read '{spec}'", column="--pct",
                         allowed="start:stop:step (e.g. 0:100:5) or a comma list (e.g. 0,10,50)") from None
    if not vals or any(not (0.0 <= v <= 100.0) for v in vals) or any(np.diff(vals) <= 0):
        raise InputError(f"'{spec}' gives {vals}", column="--pct", allowed="strictly increasing values in 0..100")
    return vals


class Progress:
    """One overwritten progress line on stderr (if a terminal) + one line per finished instant on stdout."""

    def __init__(self, total: int, quiet: bool = False):
        self.total, self.quiet = total, quiet
        self.tty = sys.stderr.isatty()
        self.done = 0

    def iteration(self, j: int, pct: float, k: int, maxU: float, dF: float) -> None:
        if self.quiet or not self.tty:
            return
        sys.stderr.write(f"\r  instant {j + 1}/{self.total} ({pct:5.1f} %) iteration {k:3d}: "
                         f"max|U| {maxU:8.3f} N·m  max|dF| {dF:9.3f} N   ")
        sys.stderr.flush()

    def instant(self, r: InstantResult) -> None:
        if self.tty and not self.quiet:
            sys.stderr.write("\r" + " " * 100 + "\r")
        if not self.quiet:
            line = (f"instant {r.index + 1}/{self.total} ({r.pct:g} %): {r.status} after {r.iterations} knee "
                    f"solves, max|U| {r.residual_moment:.3g} N·m, max|dF| {r.residual_force:.3g} N, "
                    f"{r.timings.get('wall', float('nan')):.2f} s")
            if r.retried:
                line += f" with {r.strategy} (retry)"
            if r.reason:
                line += f" -- {r.reason}"
            print(line, flush=True)


# --------------------------------------------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------------------------------------------
def cmd_run(args) -> int:
    inputs, src = load_inputs(args.activity, args.inputs, args.body_mass)
    pct = parse_pct(args.pct)
    options = run_options(args, args.fidelity, args.vtk)
    if args.out:
        out = Path(args.out)
    else:  # the default name: never replaced unasked, the next free name instead (said below)
        stem = ACTIVITIES[args.activity] + ("" if args.fidelity == FIDELITIES[0] else "_" + args.fidelity)
        out = default_results_path(stem, args.method, keep_existing=not (args.resume or args.overwrite))
        if out.name != f"{stem}_{args.method}.h5":
            print(f"{out.parent / (stem + '_' + args.method + '.h5')} exists: writing {out} "
                  "(--resume continues that file, --overwrite replaces it)", flush=True)
    summary = run_and_print(args, inputs, src, pct, options, out)
    if not args.no_report and summary.n_converged:
        from .report import make_report

        report_dir = report_dir_of(out)
        files, _ = make_report(out, report_dir)
        print(f"report: {len(files)} files in {report_dir}", flush=True)
    return 0 if summary.all_converged else 1


def run_options(args, fidelity: str, vtk: str | None = None) -> MasterOptions:
    """The :class:`MasterOptions` of the run options (:func:`add_run_options`) at knee ``fidelity``."""
    settings = method_settings(args.method, args.omega, args.reuse)
    contact_law = None if args.contact_law is None else CONTACT_LAWS.index(args.contact_law)
    return MasterOptions(moment_tolerance=args.tolerance, force_tolerance=args.force_tolerance,
                         max_iterations=args.max_iterations, method=args.method, method_settings=settings,
                         stop_on_failure=args.stop_on_failure, interface=args.interface, contact_law=contact_law,
                         ankle_reserve=args.ankle_reserve, muscle_set=args.muscle_set,
                         free_rotations=False if args.prescribed_rotations else None,
                         fallbacks=parse_fallbacks(args.fallbacks), grf_point=args.grf_point,
                         inertia=not args.quasi_static, fidelity=fidelity, vtk_directory=vtk)


def _log(message: str) -> None:
    print(message, flush=True)


def run_and_print(args, inputs, src: Path, pct: list[float], options: MasterOptions, out: Path,
                  fmus: dict[str, Path] | None = None) -> RunSummary:
    """One coupled run (:func:`kneefmu_orchestrator.run.run_stance`) with the progress lines and the summary printed;
    ``fmus``: the FMU files by model identifier (default: ``--ms-fmu`` / ``--knee-fmu``, else built)."""
    from .run import run_stance

    ms_fmu, knee_fmu = (args.ms_fmu, args.knee_fmu) if fmus is None else (fmus[MS_FMU_NAME], fmus[KNEE_FMU_NAME])
    prog = Progress(len(pct), args.quiet)
    summary = run_stance(inputs, activity=args.activity, out=out, options=options, pct=pct, input_file=src,
                         ms_fmu=ms_fmu, knee_fmu=knee_fmu, fmu_dir=args.fmu_dir, resume=args.resume,
                         overwrite=args.overwrite, on_progress=prog.iteration, on_instant=prog.instant, log=_log)
    print(summary_text(summary), flush=True)
    return summary


def parse_fidelities(text: str) -> list[str]:
    """``--fidelities``: a comma list of distinct knee fidelities (:data:`kneefmu.vocabulary.FIDELITIES`)."""
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in FIDELITIES]
    if not names or unknown or len(set(names)) < len(names):
        why = f"unknown {', '.join(repr(n) for n in unknown)}" if unknown else "none or a repeated one"
        raise InputError(f"'{text}': {why}", column="--fidelities",
                         allowed="a comma list of distinct knee fidelities out of " + ", ".join(FIDELITIES))
    return names


def cmd_fidelities(args) -> int:
    """The same stance phase at each of ``--fidelities``: one results file per fidelity (``<out>/run_<fidelity>.h5``),
    then the report of the first and the comparison of all (:mod:`kneefmu_orchestrator.compare`) in ``--out``. The
    options, inputs, instants, results files and FMUs are checked for every fidelity before anything runs; a fidelity
    whose run fails (an error, or instants that did not converge) is reported and the others still run and are
    compared."""
    from .results import check_results_path
    from .run_inputs import select_instants

    fidelities = parse_fidelities(args.fidelities)
    inputs, src = load_inputs(args.activity, args.inputs, args.body_mass)
    pct = parse_pct(args.pct)
    out_dir = Path(args.out) if args.out else Path("results") / f"{ACTIVITIES[args.activity]}_fidelities"
    runs = {f: (run_options(args, f), out_dir / f"run_{f}.h5") for f in fidelities}
    for options, path in runs.values():
        options.validate()
        check_results_path(path, resume=args.resume, overwrite=args.overwrite)
    select_instants(inputs, pct)
    fmus = locate_fmus(args.fmu_dir, ms_fmu=args.ms_fmu, knee_fmu=args.knee_fmu, log=_log)
    failures: dict[str, str] = {}
    written: list[Path] = []
    for f, (options, path) in runs.items():
        print(f"== knee fidelity {f}: {path}", flush=True)
        before = path.stat().st_mtime_ns if path.exists() else None
        try:
            summary = run_and_print(args, inputs, src, pct, options, path, fmus)
            if not summary.all_converged:
                failures[f] = f"{summary.n_converged} of {summary.n_instants} instants converged"
        except Exception as exc:  # one fidelity's failure must not lose the other fidelities' runs
            failures[f] = f"run failed: {type(exc).__name__}: {exc}"
            print(f"kneefmu: knee fidelity {f}: {failures[f]}", file=sys.stderr, flush=True)
        if path.exists() and (args.resume or path.stat().st_mtime_ns != before):  # not a file from before
            written.append(path)
    notes = [f"knee fidelity {f}: {why}" + ("" if runs[f][1] in written else " (no results file: not compared)")
             for f, why in failures.items()]
    for note in notes:
        print(f"failed: {note}", flush=True)
    if not written:
        print("no results file written: nothing to compare", flush=True)
    elif not args.no_report:
        report_and_compare(written[0], written[1:], out_dir, notes=notes)
    return 0 if not failures else 1


def default_results_path(stem: str, method: str, *, keep_existing: bool, folder: Path = Path("results")) -> Path:
    """``results/<activity>_<method>.h5``; with ``keep_existing``, when that exists, the first free
    ``..._<n>.h5`` (n = 2, 3, ...)."""
    path = folder / f"{stem}_{method}.h5"
    n = 2
    while keep_existing and path.exists():
        path = folder / f"{stem}_{method}_{n}.h5"
        n += 1
    return path


def summary_text(summary: RunSummary) -> str:
    """The run summary printed by ``kneefmu run``: instants converged / failed / not run, the MS muscle set, this
    session's knee solves and wall time, peak forces in BW, peak TF loads, retried and failed instants."""
    results, n_total = summary.results, summary.n_instants
    options = summary.options
    its = [r.iterations for r in results]
    lines = [f"summary: {summary.n_converged}/{n_total} instants converged, {summary.n_failed} failed, "
             f"{summary.n_not_run} not run; results in {summary.out}"]
    n_mus = next((sum(k.startswith("F_") for k in r.ms_outputs) for r in results if r.ms_outputs), 0)
    lines.append(f"  MS muscle set: {options.muscle_set}" + (f" ({n_mus} muscles)" if n_mus else "")
                 + f", ankle-dorsiflexion reserve {options.ankle_reserve:g} N·m")
    if results:
        lines.append(f"  this session: {len(results)} instants, knee solves {sum(its)} (mean {np.mean(its):.1f}, "
                     f"max {max(its)}), wall time {summary.wall_time:.1f} s")
    bw = (summary.body_mass_kg or np.nan) * GRAVITY
    peaks: dict[str, float] = {}
    for r in results:
        if not r.converged:
            continue
        for name in ("tf_med_F", "tf_lat_F", "pf_F"):
            if name in r.knee_outputs:
                peaks[name] = max(peaks.get(name, -np.inf), r.knee_outputs[name])
        for m in r.knee_muscles:
            v = r.ms_outputs.get(f"F_{m}")
            if v is not None:
                peaks[f"F_{m}"] = max(peaks.get(f"F_{m}", -np.inf), v)
    if peaks:
        top = sorted(peaks.items(), key=lambda kv: -kv[1])[:6]
        lines.append("  peaks: " + ", ".join(f"{k} {v / bw:.2f} BW" for k, v in top))
    # TF: femoral cartilage on tibial cartilage only vs the total tibial load (+ meniscus), per side and both
    tf_peaks = []
    for side, cart, tib in (("medial", "tf_med_F", "tib_med_F"), ("lateral", "tf_lat_F", "tib_lat_F"),
                            ("both", "tf_F", "tib_F")):
        pairs = [(r.knee_outputs.get(cart, np.nan), r.knee_outputs[tib]) for r in results
                 if r.converged and tib in r.knee_outputs]
        if pairs:
            a, b = (np.nanmax(x) if np.isfinite(x).any() else np.nan for x in np.array(pairs).T)
            tf_peaks.append(f"{side} {a / bw:.2f} / {b / bw:.2f} BW")
    if tf_peaks:
        lines.append("  TF peaks, cartilage only / total tibial load (+ meniscus): " + ", ".join(tf_peaks))
    retried = [r for r in results if r.retried]
    if retried:
        lines.append("  converged on a retry: " + ", ".join(f"{r.pct:g} % ({r.strategy})" for r in retried))
    for r in results:
        if not r.converged:
            lines.append(f"  failed {r.pct:g} %: {r.reason}")
    return "\n".join(lines)


def report_dir_of(results: Path) -> Path:
    """Default folder of the report of a results file: ``<folder>/<stem>_report``."""
    return results.parent / (results.stem + "_report")


def parse_fallbacks(text: str) -> tuple[str, ...]:
    """``--fallbacks``: comma list of retry strategies, or 'none'."""
    text = text.strip()
    return () if text in ("", "none") else tuple(t.strip() for t in text.split(",") if t.strip())


def cmd_report(args) -> int:
    out = Path(args.out) if args.out else report_dir_of(Path(args.results))
    pressure_at = None
    if args.pressure_at:
        try:
            pressure_at = [float(x) for x in args.pressure_at.split(",") if x.strip()]
        except ValueError:
            raise InputError(f"cannot read '{args.pressure_at}'", column="--pressure-at",
                             allowed="comma list of % stance values, e.g. 25,50") from None
        if not pressure_at or any(not (0.0 <= v <= 100.0) for v in pressure_at):
            raise InputError(f"'{args.pressure_at}'", column="--pressure-at", allowed="% stance values in 0..100")
    report_and_compare(args.results, args.compare, out, pressure_at=pressure_at)
    return 0


def report_and_compare(results: str | Path, compare: Sequence[str | Path] | None, out: Path,
                       pressure_at: Sequence[float] | None = None, notes: Sequence[str] = ()) -> None:
    """The report of ``results`` and, unless ``compare`` is None, its comparison with the runs ``compare`` (none: the
    run alone) in ``out``; the tables printed, then the files."""
    from .report import make_report

    cfiles, ctext = compare_first(results, compare, out, validation=False, notes=notes)
    files, table = make_report(results, out, pressure_at=pressure_at)
    print(table)
    if compare is not None:
        print(ctext)
    for f in files + cfiles:
        print(f"wrote {f}")


def compare_first(results: str | Path, compare: Sequence[str | Path] | None, out: Path, validation: bool,
                  notes: Sequence[str] = ()) -> tuple[list[Path], str]:
    """``--compare OTHER.h5 ...``: check the runs (InputError, exit 2, before anything else is written) and write
    the comparison (:mod:`kneefmu_orchestrator.compare`); nothing when ``compare`` is None."""
    if compare is None:
        return [], ""
    from .compare import make_compare

    return make_compare(results, compare, out, validation=validation, notes=notes)


def cmd_validate(args) -> int:
    from .validation import make_validation

    out = Path(args.out) if args.out else report_dir_of(Path(args.results))
    cfiles, ctext = compare_first(args.results, args.compare, out, validation=True)
    files, table = make_validation(args.results, out)
    print(ctext if args.compare else table)   # with --compare: both runs' tables side by side
    for f in files + cfiles:
        print(f"wrote {f}")
    return 0


def cmd_export(args) -> int:
    from .results import export_csv, export_sto, load_results

    if args.vtk:
        from .pressure_maps import export_vtk

        files = export_vtk(args.results, args.vtk)
        n_vtp = sum(f.suffix == ".vtp" for f in files)
        print(f"wrote {n_vtp} .vtp files and {len(files) - n_vtp} .pvd collections (time = % stance) into "
              f"{args.vtk}: " + ", ".join(f.name for f in files if f.suffix == ".pvd"))
        if not args.out and args.format == "csv" and not args.table:
            return 0
    out = Path(args.out) if args.out else Path(args.results).with_suffix(".csv" if args.format == "csv" else ".sto")
    (export_csv if args.format == "csv" else export_sto)(load_results(args.results), out)
    print(f"wrote {out}")
    return 0


def cmd_build(args) -> int:
    from kneefmu_fmus.build import main as build_main

    return build_main(["--dest", args.dest, *args.which])


def cmd_inputs_show(args) -> int:
    path = Path(args.file) if Path(args.file).exists() or args.file not in ACTIVITIES else \
        gait_input_path(ACTIVITIES[args.file])
    inp = load_stance_csv(path)
    unit_m = "N·m/kg" if inp.normalised else "N·m"
    unit_f = "BW" if inp.normalised else "N"
    print(f"{path}: {inp.n} rows, {inp.pct[0]:g}..{inp.pct[-1]:g} % stance, body mass "
          f"{'none (normalised)' if inp.body_mass_kg is None else f'{inp.body_mass_kg:g} kg'}")
    if inp.source:
        print(f"source: {inp.source}")
    print(f"{'column':28s} {'min':>10s} {'max':>10s}  unit   provenance")
    for j, a in enumerate(DOFS):
        v = np.degrees(inp.angles[:, j])
        print(f"{a + '_deg':28s} {v.min():10.3f} {v.max():10.3f}  deg    {inp.provenance[a].kind}")
    for j, q in enumerate(MOMENTS):
        v = inp.moments[:, j]
        print(f"{q:28s} {v.min():10.3f} {v.max():10.3f}  {unit_m:6s} {inp.provenance[q].kind}")
    for j, c in enumerate(GRF):
        v = inp.grf[:, j]
        print(f"{c:28s} {v.min():10.3f} {v.max():10.3f}  {unit_f:6s} {inp.provenance[c].kind}")
    for name in ("cop", "knee_translations", "free_moment", "time"):
        print(f"{name:28s} {'present' if getattr(inp, name) is not None else 'absent'}")
    from kneefmu.stance.plausibility import check_plausibility  # physiological ranges (docs/inputs.md)
    for w in check_plausibility(inp):
        print(f"warning: {w}")
    return 0


def cmd_inputs_convert(args) -> int:
    from kneefmu.stance.csv_format import save_stance_csv
    from kneefmu.stance.opensim_import import detect_stance, from_opensim

    for p in (args.ik, args.id, args.grf):
        if not Path(p).is_file():
            raise InputError("file does not exist", source=p)
    if args.heel_strike is None or args.toe_off is None:
        hs, to = detect_stance(args.grf, force_identifier=args.force_identifier, threshold_n=args.threshold)
        hs = args.heel_strike if args.heel_strike is not None else hs
        to = args.toe_off if args.toe_off is not None else to
    else:
        hs, to = args.heel_strike, args.toe_off
    inp = from_opensim(args.ik, args.id, args.grf, hs, to, body_mass_kg=args.body_mass, ext_loads=args.ext_loads,
                       force_identifier=args.force_identifier,
                       point_identifier=args.force_identifier[:-1] + "p" if args.force_identifier.endswith("v")
                       else args.force_identifier, n_points=args.points,
                       source=f"converted by kneefmu inputs convert from {args.ik}, {args.id}, {args.grf}")
    save_stance_csv(inp, args.out)
    print(f"wrote {args.out}: stance {hs:.4f}..{to:.4f} s, {inp.n} rows")
    return 0


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of a coupled run, shared by ``run`` and ``fidelities`` (:func:`run_options` reads them; each
    command adds its own: ``--fidelity``, ``--vtk``, ``--out`` FILE.h5 resp. ``--fidelities``, ``--out`` DIR)."""
    p.add_argument("activity", choices=list(ACTIVITIES), help="shipped activity (its input file unless --inputs)")
    p.add_argument("--inputs", metavar="FILE.csv", help="stance input CSV (docs/inputs.md) instead of the shipped one")
    p.add_argument("--pct", default="0:100:5", help="instants in %% stance: start:stop:step (stop included) or a "
                   "comma list (default 0:100:5 = 21 instants)")
    p.add_argument("--body-mass", type=float, metavar="KG", help="scale the inputs to this body mass (normalised "
                   f"inputs: default {DEFAULT_MASS_KG} kg; SI inputs: rescaled from their own mass; the model's leg "
                   "weights do not scale, so rescaled net moments no longer match the measured loads exactly)")
    p.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS),
                   help="interface acceleration (on the interface chosen by --interface; default "
                        f"{DEFAULT_METHOD}, see benchmarks/bench_coupled.py)")
    p.add_argument("--interface", default="moments", choices=list(INTERFACES),
                   help="interface the acceleration works on: the MS unit's knee moment demand (3 values, default) "
                        "or the 13 knee-crossing muscle forces")
    p.add_argument("--omega", type=float, default=0.5, help="relaxation factor (relaxation) or first-step factor "
                   "(aitken, iqn-ils); default 0.5")
    p.add_argument("--reuse", type=int, default=0, help="iqn-ils: reuse the columns of this many previous "
                   "instants (default 0)")
    p.add_argument("--tolerance", type=float, default=DEFAULTS.moment_tolerance, metavar="N·m",
                   help=f"convergence: every unbalanced knee moment below this (default {DEFAULTS.moment_tolerance:g} "
                        "N·m)")
    p.add_argument("--force-tolerance", type=float, default=DEFAULT_FORCE_TOLERANCE, metavar="N",
                   help="convergence: largest change of a knee-crossing muscle force between two iterations "
                        f"(default {DEFAULT_FORCE_TOLERANCE:g} N)")
    p.add_argument("--max-iterations", type=int, default=DEFAULTS.max_iterations, metavar="N",
                   help="knee solves allowed per attempt at an instant before the attempt fails (default "
                        f"{DEFAULTS.max_iterations})")
    p.add_argument("--muscle-set", choices=list(MUSCLE_SETS), default=DEFAULTS.muscle_set,
                   help="muscles of the MS unit: 34 (the source study's, models/ms/muscles_34.csv; no ankle "
                        "dorsiflexor) or extended (the 34 + the smith2019 ankle and foot muscles, tibialis anterior "
                        f"included; models/ms/muscles_extended.csv); default {DEFAULTS.muscle_set}")
    p.add_argument("--ankle-reserve", type=float, default=None, metavar="N·m",
                   help="capacity of the explicit ankle-dorsiflexion reserve actuator of the MS unit (the 34 muscles "
                        "have no dorsiflexor; its moment is recorded per instant); 0 = none (default: "
                        + ", ".join(f"{v:g} N·m with --muscle-set {k}" for k, v in DEFAULT_ANKLE_RESERVES.items())
                        + ")")
    p.add_argument("--prescribed-rotations", action="store_true",
                   help="prescribe knee ab/adduction and rotation from the inputs (the source method; the muscles then "
                        "balance all three knee moments) instead of the default: the knee unit solves them from its "
                        "own equilibrium (flexion prescribed, the MS unit's knee_add/knee_rot equations released)")
    p.add_argument("--fallbacks", default=",".join(DEFAULT_FALLBACKS), metavar="LIST",
                   help="retries of an instant that fails with --method, in order, each from the instant's start: an "
                        f"acceleration method ({', '.join(METHODS)}), free-rotations (the knee's own rotations for "
                        "that instant) or prescribed-rotations (the inputs' rotations for that instant); a retry "
                        "identical to the main attempt is dropped; 'none' = no retry (default "
                        f"{','.join(DEFAULT_FALLBACKS)})")
    p.add_argument("--grf-point", choices=["measured", "fitted"],
                   help="where the knee unit applies the GRF: the measured centre of pressure with the measured free "
                        "moment, or the sole point that reproduces the input's net knee moments (the source method, "
                        "for inputs without a COP); default: measured when the inputs have a COP")
    p.add_argument("--quasi-static", action="store_true",
                   help="leave out the inertial loads of the leg below the knee (leg_inertial_* input columns)")
    p.add_argument("--contact-law", choices=list(CONTACT_LAWS),
                   help="knee contact law: osim (as the .osim says), linear, nonlinear (default: the FMU's)")
    p.add_argument("--resume", action="store_true", help="continue an existing results file: skip instants "
                   "already written (refused unless the file was written by the same run: activity, inputs, body "
                   "mass, instants, options and FMUs; paths, --stop-on-failure, --quiet, --no-report may differ)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results file (default: an existing "
                   "--out is refused unless --resume or --overwrite is given)")
    p.add_argument("--stop-on-failure", action="store_true", help="stop at the first failed instant (default: "
                   "record it and continue)")
    p.add_argument("--fmu-dir", default=str(DEFAULT_FMU_DIR), help="where the FMUs are built (rebuilt if missing or "
                   f"older than their slave scripts; default {DEFAULT_FMU_DIR})")
    p.add_argument("--ms-fmu", metavar="FILE.fmu", help="use this MS FMU as is (no build)")
    p.add_argument("--knee-fmu", metavar="FILE.fmu", help="use this knee FMU as is (no build)")
    p.add_argument("--quiet", action="store_true", help="no per-instant lines, only the summary")


# --------------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kneefmu", description="Coupled knee / musculoskeletal FMU simulation of the "
                                "stance phase (FMI 2.0 co-simulation).")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the coupled knee/MS simulation over the stance phase",
                       description="Run the coupled knee / musculoskeletal iteration at each stance instant and "
                                   "write an HDF5 results file (written instant by instant; --resume continues it).")
    add_run_options(r)
    r.add_argument("--fidelity", choices=list(FIDELITIES), default=FIDELITIES[0],
                   help="knee fidelity: ef (rigid bodies, elastic-foundation contact; default), fe-isotropic "
                        "(deformable cartilage, neo-Hookean finite elements), fe-fibril (fibril-reinforced, "
                        "depth-dependent cartilage; docs/continuum.md)")
    r.add_argument("--vtk", metavar="DIR", help="continuum fidelities: write the deformed cartilage of every instant "
                   "as VTK files into DIR (knee_t<time>_<part>.vtu: displacement, stresses, strains, zones; ParaView)")
    r.add_argument("--out", metavar="FILE.h5", help="results file (default results/<activity>_<method>.h5); never "
                   "replaced unasked: see --resume, --overwrite")
    r.add_argument("--no-report", action="store_true", help="do not write the figures and summary table "
                   "(default: written to <out>_report/ after the run, as `kneefmu report` does)")
    r.set_defaults(func=cmd_run)

    fid = sub.add_parser("fidelities", help="the same stance phase at several knee fidelities, side by side",
                         description="Run the same activity, inputs, instants and options at each knee fidelity of "
                                     "--fidelities (one results file each, DIR/run_<fidelity>.h5), then write the "
                                     "report of the first and the comparison of all (compare_*.png, compare.csv) "
                                     "into DIR. A fidelity whose run fails does not stop the others.")
    add_run_options(fid)
    fid.add_argument("--fidelities", default=",".join(FIDELITIES), metavar="LIST",
                     help="comma list of knee fidelities, run in this order, the first is run A of the comparison "
                          f"(allowed: {', '.join(FIDELITIES)}; default {','.join(FIDELITIES)})")
    fid.add_argument("--out", metavar="DIR", help="folder of the results files run_<fidelity>.h5 and the comparison "
                     "(default results/<activity>_fidelities/); an existing results file is never replaced unasked: "
                     "see --resume, --overwrite")
    fid.add_argument("--no-report", action="store_true", help="do not write the report and the comparison")
    fid.set_defaults(func=cmd_fidelities)

    rep = sub.add_parser("report", help="figures (PNG) and a peak/timing table from a results file")
    rep.add_argument("results", help="results .h5 file")
    rep.add_argument("--out", metavar="DIR", help="output folder (default <results>_report/)")
    rep.add_argument("--pressure-at", metavar="PCT,...", help="%% stance of the pressure-map figures, e.g. 25,50 "
                     "(nearest converged instant with maps; default: peak TF and peak PF force instants + 25/50/75 "
                     "%% when present)")
    rep.add_argument("--compare", metavar="OTHER.h5", nargs="+", help="one to five other runs of the same activity "
                     "and inputs (e.g. --prescribed-rotations vs the default, or other knee fidelities): compare_*.png "
                     "and compare.csv, all runs side by side (this file is run A, the others B, C, ... in order)")
    rep.set_defaults(func=cmd_report)

    val = sub.add_parser("validate", help="compare a run with in-vivo knee loads and COMAK (table + figures)",
                         description="Peak tibial loads, medial share, muscle-group and ligament forces of a "
                                     "results file against models/validation/ (docs/validation.md): prints the "
                                     "table, writes validation.csv and validation_*.png.")
    val.add_argument("results", help="results .h5 file")
    val.add_argument("--out", metavar="DIR", help="output folder (default <results>_report/)")
    val.add_argument("--compare", metavar="OTHER.h5", nargs="+", help="one to five other runs of the same activity "
                     "and inputs: all runs' validation tables side by side (validation_compare.csv), compare_*.png, "
                     "compare.csv")
    val.set_defaults(func=cmd_validate)

    ex = sub.add_parser("export", help="time series of every output as CSV or OpenSim .sto; --vtk: pressure maps "
                        "for ParaView")
    ex.add_argument("results", help="results .h5 file")
    ex.add_argument("--format", choices=["csv", "sto"], default="csv")
    ex.add_argument("--out", metavar="FILE")
    ex.add_argument("--vtk", metavar="DIR", help="write the contact pressure maps as VTK PolyData (.vtp per surface "
                    "per instant + .pvd collections for ParaView) into DIR; with --vtk the table is written only "
                    "if --out, --format sto or --table is given")
    ex.add_argument("--table", action="store_true", help="with --vtk: also write the CSV table")
    ex.set_defaults(func=cmd_export)

    b = sub.add_parser("build-fmus", help="build the FMUs (fmus/kneefmu_fmus/slaves/kneefmu_*_slave.py)")
    b.add_argument("--dest", default="build/fmus", help="output folder (default build/fmus)")
    b.add_argument("which", nargs="*", help="short names (ms, knee) or slave scripts (default all)")
    b.set_defaults(func=cmd_build)

    i = sub.add_parser("inputs", help="inspect or convert stance input files")
    isub = i.add_subparsers(dest="inputs_command", required=True)
    s = isub.add_parser("show", help="summary of a stance input CSV (ranges, provenance)")
    s.add_argument("file", help="CSV file, or an activity name (level-walking, stair-ascent)")
    s.set_defaults(func=cmd_inputs_show)
    c = isub.add_parser("convert", help="OpenSim IK .mot + ID .sto + GRF .mot -> stance CSV")
    c.add_argument("--ik", required=True, help="IK .mot (angles)")
    c.add_argument("--id", required=True, help="inverse dynamics .sto (<coordinate>_moment columns)")
    c.add_argument("--grf", required=True, help="GRF .mot")
    c.add_argument("--ext-loads", help="ExternalLoads .xml naming the plate applied to calcn_r")
    c.add_argument("--force-identifier", default="ground_force_2_v", help="GRF force column stem")
    c.add_argument("--heel-strike", type=float, help="s (default: detected from the GRF)")
    c.add_argument("--toe-off", type=float, help="s (default: detected from the GRF)")
    c.add_argument("--threshold", type=float, default=20.0, help="N, stance detection threshold")
    c.add_argument("--body-mass", type=float, required=True, help="kg")
    c.add_argument("--points", type=int, default=101, help="rows (default 101 = every 1 %%)")
    c.add_argument("--out", required=True, help="output CSV")
    c.set_defaults(func=cmd_inputs_convert)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except InputError as exc:
        print(f"kneefmu: error: {exc}", file=sys.stderr)
        return 2
    except ModelError as exc:
        print(f"kneefmu: model error: {exc}", file=sys.stderr)
        return 2
    except KneefmuError as exc:
        print(f"kneefmu: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("kneefmu: interrupted (finished instants are in the results file; use --resume)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
