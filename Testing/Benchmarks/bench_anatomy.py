"""The no-go anatomy against the cohort's reference: CSF segmentation Dice and midline error.

    python Testing/Benchmarks/bench_anatomy.py [--resolution full|reduced] [--out FILE]

For every cohort patient: the Dice of the T1's ventricles and sulcal CSF (anatomy.segmentation.csf_from_t1)
against the reference the cohort carries from the template's own grey/white-matter maps, and the
distance from the reference midline (the template's plane R = 0 carried by the patient's
deformation) to the estimated mid-sagittal plane (anatomy.midline), median and maximum over a
grid of points of the reference midline.
"""

import argparse
import json
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import SimpleITK as sitk

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "CatheterRLPlanner"))

from CatheterRLPlannerLib.anatomy import cohort  # noqa: E402
from CatheterRLPlannerLib.anatomy.geometry import array_from_sitk  # noqa: E402
from CatheterRLPlannerLib.anatomy.midline import midsagittal_plane  # noqa: E402
from CatheterRLPlannerLib.anatomy.segmentation import brain_mask_from_t1, csf_from_t1  # noqa: E402


def dice(a, b) -> float:
    return 2.0 * float((a & b).sum()) / float(a.sum() + b.sum())


def deformation_of(info: dict) -> cohort.Deformation:
    d = info["deformation"]
    return cohort.Deformation(np.array(d["scale"]), np.array(d["rotation"]), np.array(d["translation_mm"]),
                              np.array(d["wave_vectors_per_mm"]).reshape(-1, 3),
                              np.array(d["wave_amplitudes_mm"]).reshape(-1, 3), np.array(d["wave_phases"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", choices=("full", "reduced"), default="full")
    parser.add_argument("--out")
    args = parser.parse_args()
    rows = []
    for patient_id in cohort.DEFAULT_PATIENT_IDS:
        patient = cohort.get_patient(patient_id, args.resolution)
        image = sitk.ReadImage(str(patient.t1))
        brain = brain_mask_from_t1(image)
        started = time.perf_counter()
        csf = csf_from_t1(image, brain)
        csf_s = time.perf_counter() - started
        reference = array_from_sitk(sitk.ReadImage(str(patient.csf_reference)))
        started = time.perf_counter()
        plane = midsagittal_plane(brain.mask, brain.geometry, array_from_sitk(image))
        plane_s = time.perf_counter() - started
        a, s = np.meshgrid(np.linspace(-60, 40, 21), np.linspace(-20, 60, 17))
        truth = deformation_of(patient.info).to_patient(np.stack([np.zeros(a.size), a.ravel(), s.ravel()], 1))
        error = np.abs(plane.signed_distance_mm(truth))
        row = {"patient": patient_id, "ventricles_dice": round(dice(csf.ventricles, reference == 1), 3),
               "sulci_dice": round(dice(csf.sulci, (reference == 2) & brain.mask), 3),
               "ventricles_ml": csf.stats()["ventricles_ml"], "midline_error_median_mm": round(float(np.median(error)), 2),
               "midline_error_max_mm": round(float(error.max()), 2), "csf_s": round(csf_s, 2),
               "midline_s": round(plane_s, 2)}
        rows.append(row)
        print(json.dumps(row))
    if args.out:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        Path(args.out).write_text(json.dumps({"command": " ".join(["python"] + sys.argv), "commit": commit,
                                              "date": date.today().isoformat(), "resolution": args.resolution,
                                              "patients": rows}, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
