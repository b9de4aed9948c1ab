"""Rebuild the model data that kneefmu ships under models/ from the read-only sources in ../shared/data.

Usage:  python scripts/build_models.py [--shared PATH_TO_shared/data]

What it does (reproducible; running it twice gives the same files):
  * copies smith2019.osim and the contact/bone meshes the knee unit uses into models/smith2019/
    (binary STL, metres, body frames, unchanged vertices);
  * copies the 34-muscle PCSA table into models/ms/ and writes the extended table models/ms/muscles_extended.csv
    (the 34 rows unchanged + the smith2019 ankle and foot muscles the 34 lack, PCSA by the rule in
    ``extended_muscle_table``);
  * copies the licence texts; models/NOTICE names every source.
Gait inputs are built by scripts/build_gait_inputs.py.
"""

from __future__ import annotations

import argparse
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"

MESHES = [
    "smith2019-R-femur-cartilage.stl", "smith2019-R-femur-bone.stl",
    "smith2019-R-tibia-cartilage.stl", "smith2019-R-tibia-bone.stl",
    "smith2019-R-patella-cartilage.stl", "smith2019-R-patella-bone.stl",
    "smith2019-R-medial-meniscus-superior.stl", "smith2019-R-medial-meniscus-inferior.stl",
    "smith2019-R-lateral-meniscus-superior.stl", "smith2019-R-lateral-meniscus-inferior.stl",
    "smith2019-R-medial-meniscus.stl", "smith2019-R-lateral-meniscus.stl",
]


#: right-leg ankle and foot muscles of smith2019.osim that the 34 lack: (abbrev, osim name, group)
EXTENDED_MUSCLES = [
    ("TA", "tibant_r", "dorsiflexors"),
    ("TP", "tibpost_r", "plantarflexors"),
    ("PB", "perbrev_r", "peronei"),
    ("PL", "perlong_r", "peronei"),
    ("PT", "pertert_r", "dorsiflexors"),
    ("FDL", "fdl_r", "plantarflexors"),
    ("FHL", "fhl_r", "plantarflexors"),
    ("EDL", "edl_r", "dorsiflexors"),
    ("EHL", "ehl_r", "dorsiflexors"),
]


def default_shared() -> Path:
    return ROOT.parent / "shared" / "data"


def build(shared: Path) -> None:
    src_knee = shared / "knee" / "smith2019"
    dst_knee = MODELS / "smith2019"
    (dst_knee / "Geometry").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src_knee / "smith2019.osim", dst_knee / "smith2019.osim")
    for name in MESHES:
        shutil.copyfile(src_knee / "Geometry" / name, dst_knee / "Geometry" / name)
    shutil.copyfile(shared / "knee" / "LICENSE-jam-resources.txt", dst_knee / "LICENSE-jam-resources.txt")
    (MODELS / "ms").mkdir(exist_ok=True)
    shutil.copyfile(shared / "ms" / "muscles_34.csv", MODELS / "ms" / "muscles_34.csv")
    (MODELS / "ms" / "muscles_extended.csv").write_text(
        extended_muscle_table(shared / "ms" / "muscles_34.csv", src_knee / "smith2019.osim"))


def max_isometric_forces(osim: Path) -> dict[str, float]:
    """max_isometric_force (N) of every muscle of an .osim file, by name."""
    out = {}
    for m in ET.parse(osim).getroot().iter("Millard2012EquilibriumMuscle"):
        out[m.get("name")] = float(m.find("max_isometric_force").text)
    return out


def extended_muscle_table(table_34: Path, osim: Path) -> str:
    """Text of muscles_extended.csv: the data rows of ``table_34`` unchanged, then EXTENDED_MUSCLES.

    PCSA rule of the added muscles: the 34's PCSA relate to the smith2019 max_isometric_force of their actuators
    by no single factor (PCSA/F_iso spans 0.91-3.32 mm^2/N), so an added muscle gets PCSA = F_iso * median over the
    34 of PCSA/F_iso (= F_iso / sigma with the sigma that median implies), rounded to 1 mm^2 like the 34."""
    lines = table_34.read_text().splitlines()
    data = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    header, rows = data[0], data[1:]
    cols = header.split(",")
    if cols != ["abbrev", "osim_name", "pcsa_mm2", "group", "crosses"]:
        raise SystemExit(f"{table_34}: unexpected columns {cols}")
    f_iso = max_isometric_forces(osim)
    ratios = np.array([float(r.split(",")[2]) / f_iso[r.split(",")[1]] for r in rows])  # mm^2 per N
    k = float(np.median(ratios))
    have = {r.split(",")[1] for r in rows}
    added = []
    for abbrev, name, group in EXTENDED_MUSCLES:
        if name not in f_iso or name in have:
            raise SystemExit(f"{name}: not a muscle of {osim.name}, or already in the 34")
        added.append(f"{abbrev},{name},{round(f_iso[name] * k):d},{group},ankle")
    head = [
        f"# The {len(rows)} lower-limb muscles of muscles_34.csv (rows unchanged; PCSA in mm^2 as tabulated in the "
        "source study) plus the",
        f"# {len(added)} right-leg ankle and foot muscles of smith2019.osim that the 34 lack "
        "(tibialis anterior/posterior, peronei, long toe flexors/extensors).",
        "# PCSA of the added muscles: PCSA = F_iso * k, F_iso = max_isometric_force of the smith2019 actuator,",
        f"# k = median over the 34 of PCSA/F_iso = {k:.4f} mm^2/N (i.e. PCSA = F_iso/sigma, sigma = {1 / k:.4f} MPa), "
        "rounded to 1 mm^2.",
        f"# No single factor reproduces the 34: their PCSA/F_iso spans {ratios.min():.3f}-{ratios.max():.3f} mm^2/N "
        "(the median is a choice, not the source study's rule).",
        "# 'osim_name', 'group', 'crosses' as in muscles_34.csv. Written by scripts/build_models.py (do not edit).",
    ]
    return "\n".join(head + [header] + rows + added) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=default_shared(), help="path to shared/data")
    args = ap.parse_args()
    build(args.shared)
    print(f"models rebuilt under {MODELS}")


if __name__ == "__main__":
    main()
