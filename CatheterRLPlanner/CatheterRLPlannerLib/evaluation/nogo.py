"""The evaluation's clinical check: what each planner's feasible paths pass, measured apart from the
planners' own map, and why pairs a plain map could solve are unsolvable with the no-go anatomy.

* **Crossings, by the project's labels**: a path crosses a structure when its axis comes closer
  to one of the structure's voxel centres than the catheter radius (exact k-d tree distances,
  :func:`..anatomy.structures.structure_distances_mm`, from the record's curve samples).
* **Margins**: a path keeps a structure's margin when that distance is at least radius + margin.
  The measurement already refuses a path short of a margin by exact distance along the whole curve
  (:func:`..trajectory.margin_shortfall_mm`), so every feasible path keeps them here too.
* **Against the cohort's reference**: the ventricles of ``csf_reference.nii.gz`` (made from the
  template's own tissue maps, never read by the grid) and the reference midline plane of
  ``patient.json``.
* **Unsolvable because of**: a pair the oracle cannot solve is planned again on the patient's
  plain grid (vessels, CST and the brain boundary, no margins). Where that oracle finds a path,
  the structures the path crosses, or only comes within the margin of, are what made the pair
  unsolvable.
"""

from __future__ import annotations

import numpy as np

from ..anatomy.structures import NOGO_STRUCTURES, structure_distances_mm

# Structures whose crossing a clinician rejects outright, and for which the reference is known.
CLINICAL_STRUCTURES = ("vessels", "cst", "ventricles", "sulci", "midline", "avoid")


def path_findings(grid, points_ras: np.ndarray) -> dict:
    """Per structure the axis distance (mm), whether the path crosses it, whether it keeps the margin."""
    radius = grid.catheter_radius_mm
    margins = grid.margins_mm
    distances = structure_distances_mm(grid, points_ras, names=NOGO_STRUCTURES)
    found = {}
    for name, distance in distances.items():
        if distance is None:
            continue
        margin = float(margins.get(name, 0.0))
        found[name] = {"distance_mm": round(distance, 3), "crosses": distance < radius,
                       "keeps_margin": distance >= radius + margin - 1e-6,
                       "beyond_margin_mm": round(distance - radius - margin, 3)}
    return found


def entry_angle_deg(grid, entry_cell, points_ras: np.ndarray) -> float | None:
    """The angle between the path's first tangent and the brain surface's inward normal at the entry
    (degrees; None where the grid has no surface there)."""
    from ..space.curves import inward_normal_mm

    normal_mm = inward_normal_mm(grid, entry_cell)
    points = np.asarray(points_ras, float)
    if normal_mm is None or len(points) < 2:
        return None
    ndim = grid.ndim
    normal_ras = grid.index_to_ras[:3, :ndim] @ (normal_mm[:ndim] / grid.spacing_mm)
    tangent = points[1] - points[0]
    cosine = float(normal_ras @ tangent / (np.linalg.norm(normal_ras) * np.linalg.norm(tangent)))
    return round(float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))), 2)


class Reference:
    """A cohort patient's reference ventricles and midline, for checking paths against them."""

    def __init__(self, patient) -> None:
        import SimpleITK as sitk
        from scipy import ndimage
        from scipy.spatial import cKDTree

        from ..anatomy.geometry import ImageGeometry
        from ..anatomy.readers import array_from_sitk

        image = sitk.ReadImage(str(patient.csf_reference))
        labels = array_from_sitk(image)
        geometry = ImageGeometry.from_sitk(image)
        ventricles = labels == 1
        surface = ventricles & ~ndimage.binary_erosion(ventricles, border_value=1)
        self.ventricles = cKDTree(geometry.ijk_to_ras_points(np.argwhere(surface).astype(float)))
        plane = patient.info["midline_reference"]
        self.normal_ras = np.asarray(plane["normal_ras"], float)
        self.offset_mm = float(plane["offset_mm"])

    def findings(self, grid, points_ras: np.ndarray) -> dict:
        """Whether the path crosses the reference ventricles, and the reference midline (only where
        the grid holds the midline as no-go: a target at the midline is excepted)."""
        points = np.asarray(points_ras, float)
        distance = float(self.ventricles.query(points, k=1)[0].min())
        out = {"ventricles_distance_mm": round(distance, 3),
               "crosses_ventricles": distance < grid.catheter_radius_mm}
        if grid.metadata.get("entry_hemisphere"):
            side = points @ self.normal_ras - self.offset_mm
            out["crosses_midline"] = bool(side.min() < 0 < side.max())
        return out


def explain_unsolvable(plain_grid, grid, entry, target, device, budget_s: float, conversion: str) -> dict:
    """Plan an unsolvable pair on the plain grid; name what its path breaks on the no-go grid."""
    from ..planning import PlanningProblem, make_planner
    from ..planning.measure import plan_and_measure

    if plain_grid.occupancy[tuple(entry)] or plain_grid.occupancy[tuple(target)]:
        return {"plain_verdict": "invalid"}
    problem = PlanningProblem(plain_grid, tuple(entry), tuple(target), budget_s=budget_s, device=device,
                              objective="shortest")
    measured = plan_and_measure(make_planner("lattice"), problem, conversion=conversion)
    if not measured.result.success:
        return {"plain_verdict": "unsolvable" if measured.result.stats.get("proven") else "unknown"}
    found = path_findings(grid, measured.trajectory_ras)
    return {"plain_verdict": "solvable",
            "crosses": sorted(name for name, item in found.items() if item["crosses"]),
            "within_margin": sorted(name for name, item in found.items()
                                    if not item["crosses"] and not item["keeps_margin"])}


def summarise_nogo(records: list[dict], oracle: list[dict], planners) -> dict:
    """Per planner: feasible paths, crossings per structure (labels and reference), margins kept,
    minimum clearance quantiles and median length; and the unsolvable pairs' causes."""
    out: dict = {"planners": {}}
    for name in planners:
        rows = [r for r in records if r["planner"] == name and r["success"] and r.get("nogo")]
        crosses = {s: sum(1 for r in rows if r["nogo"].get(s, {}).get("crosses")) for s in CLINICAL_STRUCTURES}
        margin_broken = sum(1 for r in rows if any(not item["keeps_margin"] for item in r["nogo"].values()))
        clearance = [r["min_clearance_mm"] for r in rows]
        beyond = [min(item["beyond_margin_mm"] for item in r["nogo"].values()) for r in rows if r["nogo"]]
        reference = [r["reference"] for r in rows if r.get("reference")]
        angles = [r["entry_angle_deg"] for r in rows if r.get("entry_angle_deg") is not None]
        out["planners"][name] = {
            "feasible": len(rows),
            "crossing": {s: crosses[s] for s in CLINICAL_STRUCTURES if any(s in r["nogo"] for r in rows)},
            "margin_broken": margin_broken,
            "closest_beyond_margin_mm": min(beyond) if beyond else None,
            "reference_ventricles_crossing": sum(1 for f in reference if f["crosses_ventricles"]),
            "reference_midline_crossing": sum(1 for f in reference if f.get("crosses_midline")),
            "reference_checked": len(reference),
            "min_clearance_mm_quantiles": (np.percentile(clearance, [10, 25, 50, 75, 90]).round(3).tolist()
                                           if clearance else None),
            "length_mm_median": float(np.median([r["length_mm"] for r in rows])) if rows else None,
            "entry_angle_deg_quantiles": (np.percentile(angles, [50, 90, 100]).round(1).tolist() if angles else None)}
    explained = [o["nogo_cause"] for o in oracle if o.get("nogo_cause")]
    solvable_plain = [c for c in explained if c["plain_verdict"] == "solvable"]
    out["unsolvable"] = {
        "pairs": sum(1 for o in oracle if o["verdict"] != "solvable"),
        "planned_on_plain_grid": len(explained),
        "plain_solvable": len(solvable_plain),
        "plain_unsolvable": sum(1 for c in explained if c["plain_verdict"] == "unsolvable"),
        "plain_unknown": sum(1 for c in explained if c["plain_verdict"] == "unknown"),
        "plain_invalid": sum(1 for c in explained if c["plain_verdict"] == "invalid"),
        "crosses": {s: sum(1 for c in solvable_plain if s in c["crosses"]) for s in CLINICAL_STRUCTURES},
        "within_margin_only": {s: sum(1 for c in solvable_plain if not c["crosses"] and s in c["within_margin"])
                               for s in CLINICAL_STRUCTURES},
        "margins_only": sum(1 for c in solvable_plain if not c["crosses"]),
    }
    return out


def markdown_section(nogo: dict, structures_present) -> list[str]:
    """The report's section on the no-go anatomy (see the module docstring)."""
    present = [s for s in CLINICAL_STRUCTURES if s in structures_present]
    lines = ["## The no-go anatomy: what the feasible paths pass", "",
             "Measured apart from the planners' map: exact distances from each path's axis to each structure's "
             "voxel centres. A path *crosses* a structure closer than the catheter radius, and *keeps the margin* "
             "at radius + margin (the measurement refuses a path short of a margin by exact distance, so every "
             "feasible path keeps them here too). The reference ventricles and midline are the cohort's "
             "own (from the template's tissue maps), which the grid never reads.", "",
             "| planner | feasible | " + " | ".join(f"crossing {s}" for s in present)
             + " | margin broken | reference ventricles / midline crossed | min clearance 10th / 25th / median / 75th"
               " / 90th (mm) | length median (mm) | entry angle to the surface normal, median / 90th / max (deg) |",
             "| --- | --- | " + " | ".join("---" for _ in present) + " | --- | --- | --- | --- | --- |"]
    for name, entry in nogo["planners"].items():
        q = entry["min_clearance_mm_quantiles"]
        quantiles = " / ".join(f"{v:.2f}" for v in q) if q else "-"
        length = f"{entry['length_mm_median']:.1f}" if entry["length_mm_median"] is not None else "-"
        crossing = " | ".join(str(entry["crossing"].get(s, "-")) for s in present)
        angles = entry["entry_angle_deg_quantiles"]
        angle_text = " / ".join(f"{v:.0f}" for v in angles) if angles else "-"
        lines.append(f"| {name} | {entry['feasible']} | {crossing} | {entry['margin_broken']} | "
                     f"{entry['reference_ventricles_crossing']} / {entry['reference_midline_crossing']} of "
                     f"{entry['reference_checked']} | {quantiles} | {length} | {angle_text} |")
    u = nogo["unsolvable"]
    lines += ["", "**Pairs the oracle cannot solve, and why.** Each is planned again by the oracle on the patient's "
              "plain grid (vessels, CST and the brain boundary, no margins); where that finds a path, the "
              "structures it crosses, or only comes within the margin of, made the pair unsolvable. "
              f"Of {u['pairs']} such pairs, {u['plain_solvable']} are solvable on the plain grid, "
              f"{u['plain_unsolvable']} are proven unsolvable there too, {u['plain_unknown']} unknown, and "
              f"{u['plain_invalid']} have an end inside an obstacle of the plain grid.", "",
              "| structure | plain path crosses it | plain path only within its margin |", "| --- | --- | --- |"]
    for s in CLINICAL_STRUCTURES:
        if u["crosses"].get(s) or u["within_margin_only"].get(s):
            lines.append(f"| {s} | {u['crosses'][s]} | {u['within_margin_only'][s]} |")
    lines += ["", f"Pairs lost to the margins alone (the plain path crosses nothing): {u['margins_only']}. A pair "
              "may count under several structures.", ""]
    return lines
