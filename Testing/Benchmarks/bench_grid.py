"""Benchmark: the full 256^3, 1 mm occupancy grid built from three 256^3 inputs.

    .venv/bin/python Testing/Benchmarks/bench_grid.py [--repeats 3] [--json]

Inputs are a cohort patient's T1, ToF and CST label map resampled (outside the timed region) onto
256^3 grids of their own: T1 1 mm axis-aligned, ToF 0.8 mm oblique, CST 1 mm shifted by half a
voxel, so the timed build really resamples all three. Reports wall time per stage and the peak
resident memory of the process (ru_maxrss). Target: <= 20 s on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy import cohort
from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, rotation_matrix
from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid


def resample_to(image_path: Path, geometry: ImageGeometry, interpolator) -> sitk.Image:
    image = sitk.ReadImage(str(image_path))
    return sitk.Resample(image, geometry.to_sitk_reference(image.GetPixelID()), sitk.Transform(), interpolator, 0.0)


def make_inputs(out: Path, patient_id: int) -> dict:
    patient = cohort.get_patient(patient_id, "full")
    centre = np.asarray(json.loads(patient.structures.read_text(encoding="utf-8"))["structures"]["thalamus_right"]["centre_ras"])
    t1_geometry = ImageGeometry.centred_cube(centre, 256.0, 1.0)
    tof_matrix = np.eye(4)
    rotation = rotation_matrix("R", 9.0) @ rotation_matrix("S", -4.0)
    tof_matrix[:3, :3] = rotation * 0.8
    tof_matrix[:3, 3] = centre - rotation @ (np.full(3, 0.8 * 255 / 2))
    tof_geometry = ImageGeometry(shape=(256, 256, 256), ijk_to_ras=tof_matrix)
    cst_geometry = ImageGeometry.centred_cube(centre + 0.5, 256.0, 1.0)
    paths = {"t1": out / "t1.nii", "tof": out / "tof.nii", "cst": out / "cst.nii"}
    sitk.WriteImage(resample_to(patient.t1, t1_geometry, sitk.sitkLinear), str(paths["t1"]))
    sitk.WriteImage(resample_to(patient.tof, tof_geometry, sitk.sitkLinear), str(paths["tof"]))
    sitk.WriteImage(resample_to(patient.cst_label, cst_geometry, sitk.sitkNearestNeighbor), str(paths["cst"]))
    return {"paths": paths, "structures": patient.structures}


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed_builds(folder: Path, structures: Path, repeats: int) -> dict:
    """Runs in a fresh process so that its peak RSS is the build's own."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        grid = build_grid(folder / "t1.nii", folder / "tof.nii", folder / "cst.nii", TargetSpec(name="thalamus_right"),
                          GridConfig(), structures_file=structures)
        times.append(time.perf_counter() - started)
    return {"grid_shape": list(grid.shape), "times": times, "peak_rss_mib": peak_rss_mib(),
            "voxel_counts": grid.voxel_counts()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--patient", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--child", nargs=2, metavar=("FOLDER", "STRUCTURES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(timed_builds(Path(args.child[0]), Path(args.child[1]), args.repeats)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        inputs = make_inputs(Path(tmp), args.patient)
        child = subprocess.run([sys.executable, __file__, "--repeats", str(args.repeats), "--child", tmp,
                                str(inputs["structures"])], capture_output=True, text=True, check=True)
    measured = json.loads(child.stdout)
    times = measured["times"]
    result = {
        "grid_shape": measured["grid_shape"], "input_shapes": [256, 256, 256],
        "build_time_s_median": round(statistics.median(times), 2), "build_time_s_all": [round(t, 2) for t in times],
        "peak_rss_mib": round(measured["peak_rss_mib"], 1),
        "target_s": 20.0, "meets_target": statistics.median(times) <= 20.0,
        "voxel_counts": measured["voxel_counts"],
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"256^3 grid from three 256^3 inputs: median {result['build_time_s_median']} s over {args.repeats} "
              f"runs {result['build_time_s_all']}, peak RSS {result['peak_rss_mib']} MiB "
              f"(target <= 20 s: {'met' if result['meets_target'] else 'MISSED'})")


if __name__ == "__main__":
    main()
