"""The paper's evaluation (section IV) on the cohort: the same entry/target pairs for every planner.

For each test patient (fold), the GA3C model trained without that patient plans 20 entry/target
pairs (entries on the skull side, targets in the target region, joined through free space), and so
do A*, RRT* and the curvature-constrained references (``arcs``, ``lattice``). Every path is
measured the same way against one device (the catheter: its kappa_max and diameter). A success is
a **feasible** path; a planner that reached the target by an infeasible one is ``reached`` but not
a success, and its path is still measured for the paper's comparison.

**The oracle**: the ``lattice`` search, with ``oracle_budget_s`` per pair, says whether a pair has a
feasible path at all (solvable), has none at its resolution (proven), or is unknown (its budget ran
out). Feasible rates are given among the oracle-solvable pairs, so an impossible pair is never
counted as a planner's failure. Outputs:

* per planner: reached rate, feasible rate (all pairs and oracle-solvable pairs), time to a
  feasible path, length relative to the oracle's shortest, quantiles (25th, median, 75th) of
  computation time and smoothness index (Tables II and III), median length and clearances;
* Mann-Whitney U tests, GA3C against each baseline, on the reached paths' length, maximum
  curvature, mean and minimum clearance (the paper's Figs. 4 and 5), two-sided, with U and p;
* box plots of the min-max normalised features (Figs. 4-5), a map slice with each planner's path
  (Fig. 6), and a Markdown report with the paper's published numbers beside ours.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

from ..device import Device, default_device
from ..errors import InputReadError, PlannerInputError
from ..io_utils import atomic_path, write_json_atomic
from ..model.model_io import default_model_path, fold_model_path, training_patients
from ..planning import PlanningProblem, make_planner
from ..planning.measure import plan_and_measure
from ..space.gridgraph import connectivity_labels
from ..style import ENTRY_POINT_COLOR, PLANNER_LABELS, STRUCTURE_COLORS, TARGET_POINT_COLOR, hex_color, planner_color
from ..trajectory import DEFAULT_CONVERSION

FEATURES = ("length_mm", "max_curvature_per_mm", "mean_clearance_mm", "min_clearance_mm")
FEATURE_LABELS = {"length_mm": "path length", "max_curvature_per_mm": "maximum curvature",
                  "mean_clearance_mm": "mean distance from obstacles", "min_clearance_mm": "minimum distance from obstacles"}
_ACTION_SPACE_LABELS = {"grid": "on the paper's cell moves",
                        "steer": "in the bounded-curvature steering action space"}
# Segato et al. 2020, Tables II and III (one test map each).
PAPER_TABLES = {
    2: {"ga3c": {"time_s": (0.464, 0.699, 1.016), "smoothness": (0.358, 0.358, 0.500)},
        "astar": {"time_s": (0.009, 0.009, 0.013), "smoothness": (0.358, 0.439, 0.750)}},
    3: {"ga3c": {"time_s": (0.087, 0.109, 0.118), "smoothness": (0.090, 0.095, 0.125)},
        "rrtstar": {"time_s": (0.05, 0.053, 0.069), "smoothness": (0.286, 0.352, 0.352)}},
}


@dataclass
class EvaluationConfig:
    dim: int = 2
    pairs: int = 20
    folds: tuple[int, ...] = (7,)
    planners: tuple[str, ...] = ("ga3c", "astar", "rrtstar")
    model_paths: dict = field(default_factory=dict)      # fold -> model file; default: the shipped model
    rrtstar_budget_s: float = 1.0
    ga3c_mode: str = "best_of_k"
    ga3c_k: int | None = None                         # default: the planner's, per action space
    ga3c_action_space: str | None = None              # default per dimension (planning.ga3c_planner)
    ga3c_reversed_fraction: float | None = None       # steering rollouts run target -> entry (default the planner's)
    ga3c_reaim_insertions: bool = True                # steering: search the insertions again where rollouts fail
    fallback: str | None = None
    cohort_resolution: str = "reduced"
    grid_spacing_mm: float = 2.0
    device: Device | None = None                      # default: the default preset (the cohort grids' 2.5 mm)
    oracle_budget_s: float = 10.0                     # the lattice oracle's time budget per pair
    conversion: str = DEFAULT_CONVERSION
    seed: int = 2020
    objective: str = "safest"                         # the curvature planners' objective; the oracle's is shortest
    # Cohort folds: check feasible paths against the reference anatomy, and plan unsolvable pairs again
    # on the plain grid to name what made them unsolvable (evaluation.nogo).
    nogo_analysis: bool = True

    @property
    def resolved_device(self) -> Device:
        return self.device if self.device is not None else default_device()

    @property
    def kappa_max_per_mm(self) -> float:
        return self.resolved_device.kappa_max_per_mm


# Pairs per test patient: enough for any study; the draw tries 500 times as many.
MAX_PAIRS_PER_FOLD = 10_000


def check_pairs_count(count) -> None:
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or not 1 <= count <= MAX_PAIRS_PER_FOLD:
        raise PlannerInputError(f"the number of pairs per test patient must be an integer in [1, "
                                f"{MAX_PAIRS_PER_FOLD:,}], got {count}")


def draw_pairs(grid, count: int, seed: int) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """Entry (skull side) / target (target region) cell pairs joined through free space."""
    check_pairs_count(count)
    rng = np.random.default_rng(seed)
    labels = connectivity_labels(grid.free)
    entries = np.argwhere(grid.masks["entry"])
    targets = np.argwhere(grid.masks["target"])
    if len(entries) == 0 or len(targets) == 0:
        raise PlannerInputError("the map has no entry or no target region to draw pairs from")
    pairs, seen = [], set()
    for _ in range(500 * count):
        entry = tuple(int(v) for v in entries[rng.integers(len(entries))])
        target = tuple(int(v) for v in targets[rng.integers(len(targets))])
        if labels[entry] == labels[target] != 0 and (entry, target) not in seen:
            pairs.append((entry, target))
            seen.add((entry, target))
        if len(pairs) == count:
            return pairs
    raise PlannerInputError(f"could draw only {len(pairs)} connected entry/target pairs of {count}")


def fold_grid(patient_id: int, config: EvaluationConfig, nogo_anatomy: bool = True):
    from ..anatomy import cohort

    grid = cohort.get_grid(patient_id, config.cohort_resolution, spacing_mm=config.grid_spacing_mm,
                           nogo_anatomy=nogo_anatomy)
    grid = grid.with_catheter_radius(config.resolved_device.radius_mm)
    return grid if config.dim == 3 else cohort.map2d_through_target(grid)


def fold_model(config: EvaluationConfig, fold: int) -> Path:
    """The GA3C model that plans held-out patient ``fold``: the config's, else the shipped fold model
    (the shipped default model for fold 7); refused when missing or when its card lists the patient
    among its training maps."""
    model = config.model_paths.get(fold)
    if model is None:
        ramped = config.resolved_device.ramped
        candidate = fold_model_path(config.dim, fold, action_space=config.ga3c_action_space, ramped=ramped)
        if candidate.exists():
            model = candidate
        elif fold == 7:
            model = default_model_path(config.dim, config.ga3c_action_space, ramped)
        else:
            raise InputReadError(f"no GA3C model for fold {fold}: '{candidate}' does not exist; train it with "
                                 "Resources/Models/configs/train_folds.py or pass --model-dir")
    model = Path(model)
    if fold in training_patients(model):
        raise InputReadError(f"the GA3C model for fold {fold} ('{model}') was trained on patient {fold} (its card "
                             "lists it among its training maps); a test patient must be planned by a model that "
                             "never saw it")
    return model


def fold_planner(name: str, config: EvaluationConfig, fold: int):
    """The planner ``name`` as the evaluation runs it on held-out patient ``fold``: GA3C with that
    fold's model (:func:`fold_model`) and the config's GA3C options."""
    if name == "ga3c":
        return make_planner("ga3c", model_path=str(fold_model(config, fold)), mode=config.ga3c_mode, k=config.ga3c_k,
                            action_space=config.ga3c_action_space, reversed_fraction=config.ga3c_reversed_fraction,
                            reaim_insertions=config.ga3c_reaim_insertions, fallback=config.fallback,
                            conversion=config.conversion)
    return make_planner(name)


def _budget_s(name: str, config: EvaluationConfig) -> float | None:
    return {"rrtstar": config.rrtstar_budget_s, "lattice": config.oracle_budget_s}.get(name)


def run_evaluation(config: EvaluationConfig, progress=None, grids: dict | None = None,
                   ray_address: str | None = None) -> dict:
    """Plan every pair with every planner and the oracle; returns per-path records, the oracle's
    verdict per pair and the summary.

    ``grids`` maps a fold to its map; by default the cohort's cached grid of that patient (re-margined
    for the device). The ``lattice`` planner's run is the oracle's when it is one of the planners.
    With ``ray_address`` (``"local"`` or a cluster's address) each fold is a Ray task; the records
    are those of the serial run, in the same order, and ``progress`` sees a fold's records when
    it finishes.
    """
    grids = dict(grids or {})
    check_pairs_count(config.pairs)
    for fold in config.folds:                 # fail fast on a missing model, before any task starts
        for name in config.planners:
            fold_planner(name, config, fold)
    if ray_address is None:
        folds = [evaluate_fold(config, fold, grids.get(fold), progress) for fold in config.folds]
    else:
        from .. import cluster

        cluster.connect(ray_address)
        task = cluster.remote(evaluate_fold, num_cpus=1, max_retries=0)
        refs = [task.remote(config, fold, grids.get(fold)) for fold in config.folds]

        def fold_done(_index, outcome):
            for record in outcome[0] if progress is not None else ():
                progress(record)

        folds = cluster.gather_in_order(refs, fold_done)
    records = [record for fold_records, _, _, _ in folds for record in fold_records]
    oracle = [verdict for _, fold_oracle, _, _ in folds for verdict in fold_oracle]
    for fold, (_, _, grid, _) in zip(config.folds, folds):
        grids[fold] = grid
    device = folds[-1][3] if folds else config.resolved_device
    return {"config": {k: (list(v) if isinstance(v, tuple) else (v.to_dict() if isinstance(v, Device) else v))
                       for k, v in config.__dict__.items() if k != "model_paths"},
            "device": device.to_dict(), "records": records, "oracle": oracle,
            "summary": summarise(records, config, oracle), "grids": grids}


def evaluate_fold(config: EvaluationConfig, fold: int, grid=None, progress=None) -> tuple[list, list, object, Device]:
    """One held-out patient's pairs, every planner and the oracle: (records, oracle verdicts, the
    grid planned on, the device). ``grid`` defaults to the cohort's grid of the patient."""
    from ..threads import apply_thread_policy

    apply_thread_policy()                     # in a Ray worker, once per process (Ray sets OMP_NUM_THREADS)
    records, oracle = [], []
    planners = {name: fold_planner(name, config, fold) for name in config.planners}
    oracle_planner = planners.get("lattice") or make_planner("lattice")
    reference = plain = None
    if grid is None and config.nogo_analysis:     # a cohort patient: its reference anatomy is known
        from ..anatomy import cohort
        from .nogo import Reference

        reference = Reference(cohort.get_patient(fold, config.cohort_resolution))
        plain = fold_grid(fold, config, nogo_anatomy=False)
    grid = grid if grid is not None else fold_grid(fold, config)
    if config.device is None:
        device = default_device(diameter_mm=2 * grid.catheter_radius_mm)   # a given grid's own catheter
    else:
        device = config.resolved_device
        grid = grid.with_catheter_radius(device.radius_mm)
    pairs = draw_pairs(grid, config.pairs, config.seed + fold)
    for index, (entry, target) in enumerate(pairs):
        verdict = None
        for name, planner in planners.items():
            problem = PlanningProblem(grid, entry, target, budget_s=_budget_s(name, config), seed=index,
                                      device=device, objective=config.objective)
            measured = plan_and_measure(planner, problem, conversion=config.conversion)
            record = {"fold": fold, "pair": index, "entry_cell": list(entry), "target_cell": list(target),
                      **measured.record()}
            if measured.reached:
                record["waypoints_ijk"] = np.asarray(measured.result.waypoints_ijk).tolist()
                # Kept exact (the JSON records leave it out): a rounded curve bends at the rounding.
                record["trajectory_ras"] = np.asarray(measured.trajectory_ras, float).tolist()
            if measured.result.success and config.nogo_analysis:
                from .nogo import entry_angle_deg, path_findings
                record["nogo"] = path_findings(grid, measured.trajectory_ras)
                record["entry_angle_deg"] = entry_angle_deg(grid, entry, measured.trajectory_ras)
                if reference is not None:
                    record["reference"] = reference.findings(grid, measured.trajectory_ras)
            if name == "lattice" and config.objective == "shortest":
                verdict = _verdict(measured)
            records.append(record)
            if progress is not None:
                progress(record)
        if verdict is None:
            problem = PlanningProblem(grid, entry, target, budget_s=config.oracle_budget_s, seed=index,
                                      device=device, objective="shortest")
            verdict = _verdict(plan_and_measure(oracle_planner, problem, conversion=config.conversion))
        if plain is not None and verdict["verdict"] != "solvable":
            from .nogo import explain_unsolvable
            plain_grid = plain.with_catheter_radius(device.radius_mm)
            verdict["nogo_cause"] = explain_unsolvable(plain_grid, grid, entry, target, device,
                                                       config.oracle_budget_s, config.conversion)
        oracle.append({"fold": fold, "pair": index, **_pair_points(grid, entry, target), **verdict})
    return records, oracle, grid, device


def _pair_points(grid, entry, target) -> dict:
    """A pair's entry and target in RAS (mm), for the report's pair-by-pair table."""
    points = grid.index_to_ras_points(np.asarray([entry, target], float))
    return {"entry_ras": [round(float(v), 2) for v in points[0]], "target_ras": [round(float(v), 2) for v in points[1]]}


def _verdict(measured) -> dict:
    """The oracle's answer for a pair: solvable (with its shortest length), proven unsolvable, or unknown."""
    result = measured.result
    if result.success:
        return {"verdict": "solvable", "length_mm": measured.metrics.length_mm, "time_s": result.time_s,
                "proven_shortest": bool(result.stats.get("proven_shortest"))}
    if result.stats.get("proven"):
        return {"verdict": "unsolvable", "length_mm": None, "time_s": result.time_s, "proven_shortest": False}
    return {"verdict": "unknown", "length_mm": None, "time_s": result.time_s, "proven_shortest": False}


def _quantiles(values) -> tuple[float, float, float] | None:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if len(values) == 0:
        return None
    return tuple(float(q) for q in np.percentile(values, [25, 50, 75]))


def summarise(records: list[dict], config: EvaluationConfig, oracle: list[dict] | None = None) -> dict:
    """Per planner the rates, times and medians; the oracle's counts; GA3C's Mann-Whitney tests on
    the reached paths (see the module docstring)."""
    oracle = oracle or []
    verdicts = {(o["fold"], o["pair"]): o for o in oracle}
    solvable = {key for key, o in verdicts.items() if o["verdict"] == "solvable"}
    summary: dict = {"planners": {}, "tests": {},
                     "oracle": {"pairs": len(verdicts), "solvable": len(solvable),
                                "unsolvable_proven": sum(o["verdict"] == "unsolvable" for o in oracle),
                                "unknown": sum(o["verdict"] == "unknown" for o in oracle),
                                "time_s_median": (float(np.median([o["time_s"] for o in oracle])) if oracle
                                                  else None)}}
    by_planner = {name: [r for r in records if r["planner"] == name] for name in config.planners}
    for name, rows in by_planner.items():
        reached = [r for r in rows if r["reached"]]
        feasible = [r for r in rows if r["success"]]
        on_solvable = [r for r in rows if (r["fold"], r["pair"]) in solvable]
        time_q = _quantiles([r["time_s"] for r in rows])
        smooth_q = _quantiles([r["smoothness_index"] for r in reached])
        ratios = [r["length_mm"] / verdicts[(r["fold"], r["pair"])]["length_mm"] for r in feasible
                  if (r["fold"], r["pair"]) in solvable]
        entry = {"paths": len(rows), "reached_rate": len(reached) / max(len(rows), 1),
                 "success_rate": len(feasible) / max(len(rows), 1),
                 "feasible_rate": len(feasible) / max(len(rows), 1),
                 "feasible_of_solvable": (sum(r["success"] for r in on_solvable) / len(on_solvable)
                                          if on_solvable else None),
                 "feasible_on_solvable": sum(r["success"] for r in on_solvable), "solvable_pairs": len(on_solvable),
                 "collision_free_rate_of_reached": (sum(1 for r in reached if r["collision_free"]) / len(reached)
                                                    if reached else None),
                 "fallback_used": sum(1 for r in rows if r.get("fallback")),
                 "time_s_q25": time_q[0] if time_q else None, "time_s_median": time_q[1] if time_q else None,
                 "time_s_q75": time_q[2] if time_q else None,
                 "time_to_feasible_s_median": (float(np.median([r["time_s"] for r in feasible])) if feasible else None),
                 "length_ratio_to_oracle_median": float(np.median(ratios)) if ratios else None,
                 "length_ratio_to_oracle_max": float(np.max(ratios)) if ratios else None,
                 "smoothness_q25": smooth_q[0] if smooth_q else None,
                 "smoothness_median": smooth_q[1] if smooth_q else None,
                 "smoothness_q75": smooth_q[2] if smooth_q else None}
        for feature in FEATURES:
            q = _quantiles([r[feature] for r in reached])
            entry[f"{feature}_median"] = q[1] if q else None
        summary["planners"][name] = entry
    if "ga3c" in by_planner:
        ga3c = [r for r in by_planner["ga3c"] if r["reached"]]
        for baseline in (n for n in config.planners if n != "ga3c"):
            other = [r for r in by_planner[baseline] if r["reached"]]
            tests = {}
            for feature in FEATURES + ("smoothness_index",):
                a = [r[feature] for r in ga3c if r[feature] is not None]
                b = [r[feature] for r in other if r[feature] is not None]
                if len(a) >= 2 and len(b) >= 2:
                    u, p = stats.mannwhitneyu(a, b, alternative="two-sided")
                    tests[feature] = {"U": float(u), "p": float(p), "n_ga3c": len(a), f"n_{baseline}": len(b),
                                      "median_ga3c": float(np.median(a)), f"median_{baseline}": float(np.median(b))}
                else:
                    tests[feature] = None
            summary["tests"][f"ga3c_vs_{baseline}"] = tests
    if any(r.get("nogo") is not None for r in records):
        from .nogo import summarise_nogo
        summary["nogo"] = summarise_nogo(records, oracle, config.planners)
    return summary


def json_summary(result: dict) -> dict:
    """The CLI's --json: per planner, the headline numbers and the per-feature p values."""
    out = {}
    for name, entry in result["summary"]["planners"].items():
        out[name] = {key: entry[key] for key in ("success_rate", "reached_rate", "feasible_of_solvable",
                                                 "time_s_q25", "time_s_median", "time_s_q75",
                                                 "time_to_feasible_s_median", "length_ratio_to_oracle_median",
                                                 "smoothness_median", "feasible_rate")}
        if name != "ga3c":
            tests = result["summary"]["tests"].get(f"ga3c_vs_{name}", {})
            out[name]["p_values_vs_ga3c"] = {f: (t["p"] if t else None) for f, t in tests.items()}
    out["oracle"] = result["summary"]["oracle"]
    if "ga3c" in out:
        out["ga3c"]["p_values"] = {baseline.split("_vs_")[1]: {f: (t["p"] if t else None) for f, t in tests.items()}
                                   for baseline, tests in result["summary"]["tests"].items()}
    return out


# --------------------------------------------------------------------------------------------
# Pictures and report
# --------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def box_plots(records: list[dict], planners: tuple[str, ...], path: Path, title: str) -> None:
    """Figs. 4-5: each feature min-max normalised over all planners' paths, one box per planner."""
    plt = _pyplot()
    figure, axes = plt.subplots(1, len(FEATURES), figsize=(3.2 * len(FEATURES), 3.6))
    for axis, feature in zip(axes, FEATURES):
        values = {n: np.array([r[feature] for r in records if r["planner"] == n and r["reached"]])
                  for n in planners}
        pooled = np.concatenate([v for v in values.values() if len(v)]) if any(len(v) for v in values.values()) else np.zeros(1)
        lo, hi = float(pooled.min()), float(pooled.max())
        scale = (hi - lo) or 1.0
        data = [(values[n] - lo) / scale for n in planners]
        box = axis.boxplot(data, patch_artist=True, widths=0.6)
        for patch, name in zip(box["boxes"], planners):
            patch.set_facecolor(hex_color(planner_color(name)))
        axis.set_xticks(range(1, len(planners) + 1), [PLANNER_LABELS.get(n, n) for n in planners])
        axis.set_title(FEATURE_LABELS[feature], fontsize=9)
        axis.set_ylim(-0.05, 1.05)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=110, format="png")
    plt.close(figure)


def path_picture(grid, records: list[dict], path: Path, title: str) -> None:
    """Fig. 6: a 2D map (or the 3D grid's slice through the target) with each planner's path."""
    plt = _pyplot()
    if grid.ndim == 3:
        index = int(np.round(np.argwhere(grid.masks["target"])[:, 1].mean()))
        occupancy = grid.occupancy[:, index, :]
        project = lambda cells: np.asarray(cells)[:, [0, 2]]
    else:
        occupancy = grid.occupancy
        project = lambda cells: np.asarray(cells)
    figure, axis = plt.subplots(figsize=(6, 6))
    axis.imshow(~occupancy.T, origin="lower", cmap="gray", interpolation="nearest")
    target = grid.masks["target"] if grid.ndim == 2 else grid.masks["target"][:, index, :]
    axis.contour(target.T.astype(float), levels=[0.5], colors=hex_color(STRUCTURE_COLORS["target"]), linewidths=1.0)
    for record in records:
        if not record["reached"]:
            continue
        # The measured trajectory (the curve every metric is computed on), in grid coordinates.
        cells = project(grid.ras_to_index_points(np.asarray(record["trajectory_ras"], float)))
        axis.plot(cells[:, 0], cells[:, 1], color=hex_color(planner_color(record["planner"])), linewidth=1.6,
                  label=PLANNER_LABELS.get(record["planner"], record["planner"]))
        axis.plot(*cells[0], "o", color=hex_color(ENTRY_POINT_COLOR), markersize=5)
        axis.plot(*cells[-1], "s", color=hex_color(TARGET_POINT_COLOR), markersize=5)
    axis.plot([], [], "o", color=hex_color(ENTRY_POINT_COLOR), label="entry")
    axis.plot([], [], "s", color=hex_color(TARGET_POINT_COLOR), label="target point")
    axis.plot([], [], color=hex_color(STRUCTURE_COLORS["target"]), linewidth=1.0, label="target region")
    handles, labels = axis.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    axis.legend(unique.values(), unique.keys(), loc="upper right", fontsize=8)
    axis.set_title(title + "\nwhite: free; black: obstacles, their margins and outside the brain", fontsize=9)
    axis.set_xticks([])
    axis.set_yticks([])
    _orient_axes(axis, grid, occupancy.shape)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=110, format="png")
    plt.close(figure)


def _orient_axes(axis, grid, shape) -> None:
    """The anatomical direction at each edge of a slice picture, and a 20 mm scale bar."""
    from ..render import edge_letter

    if grid.ndim == 3:
        columns, rows = grid.index_to_ras[:3, 0], grid.index_to_ras[:3, 2]
        spacing = float(grid.spacing_mm[0])
    else:
        columns, rows = grid.index_to_ras[:3, 0], grid.index_to_ras[:3, 1]
        spacing = float(grid.spacing_mm[0])
    style = dict(fontsize=11, fontweight="bold", transform=axis.transAxes, ha="center", va="center",
                 bbox=dict(facecolor="white", edgecolor="none", pad=1.5))
    axis.text(0.98, 0.5, edge_letter(columns), **style)
    axis.text(0.02, 0.5, edge_letter(-columns), **style)
    axis.text(0.5, 0.98, edge_letter(rows), **style)
    axis.text(0.5, 0.02, edge_letter(-rows), **style)
    length = 20.0 / spacing
    x0, y0 = 0.04 * shape[0], 0.05 * shape[1]
    axis.plot([x0, x0 + length], [y0, y0], color="white", linewidth=3)
    axis.text(x0, y0 + 0.02 * shape[1], "20 mm", color="white", fontsize=8)


def profile_plot(grid, records: list[dict], path: Path, title: str) -> bool:
    """Clearance against depth along each reached path of ``records`` (one line per planner, dashed
    where infeasible), with the catheter radius as a red line. False when no record reached."""
    from ..trajectory import clearance_profile

    reached = [r for r in records if r["reached"]]
    if not reached:
        return False
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(7, 3.6))
    for record in reached:
        profile = clearance_profile(grid, np.asarray(record["trajectory_ras"], float))
        label = PLANNER_LABELS.get(record["planner"], record["planner"]) + ("" if record["success"] else " (infeasible)")
        axis.plot(profile["depth_mm"], np.minimum(profile["clearance_mm"], 1e3), color=hex_color(planner_color(
            record["planner"])), linestyle="-" if record["success"] else "--", linewidth=1.4, label=label)
    axis.axhline(grid.catheter_radius_mm, color=hex_color(STRUCTURE_COLORS["vessels"]), linewidth=1.2,
                 label="catheter radius")
    axis.set_xlabel("depth along the path (mm)")
    axis.set_ylabel("clearance (mm)")
    axis.set_ylim(bottom=0)
    axis.legend(fontsize=7, loc="upper right")
    axis.set_title(title, fontsize=10)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=110, format="png")
    plt.close(figure)
    return True


def _ga3c_values(records: list[dict], key: str) -> list:
    """The distinct values of a GA3C record field (what the evaluated models and planner used)."""
    return sorted({record.get(key) for record in records if record["planner"] == "ga3c"} - {None})


def _k_label(records: list[dict]) -> str:
    label = "/".join(str(k) for k in _ga3c_values(records, "rollouts")) or "-"
    reversed_counts = [count for count in _ga3c_values(records, "reversed_rollouts") if count]
    if reversed_counts:
        label += f", {'/'.join(str(count) for count in reversed_counts)} of them reversed"
    return label


def _action_space_label(records: list[dict]) -> str:
    used = _ga3c_values(records, "action_space")
    ramped = " (steering the curvature, which ramps at the device's rate)" if _ga3c_values(records, "curvature") else ""
    return " and ".join(_ACTION_SPACE_LABELS[space] for space in used) + ramped if used else "(not run)"


def _fmt(value, spec=".3f") -> str:
    return "-" if value is None else format(value, spec)


def _per_patient_table(records: list[dict], config: EvaluationConfig) -> list[str]:
    """Reached, feasible and median length and smoothness (of reached paths) of each planner, per test patient."""
    if len(config.folds) < 2:
        return []
    names = [PLANNER_LABELS.get(n, n) for n in config.planners]
    lines = ["## Per test patient", "",
             "Reached / feasible / median length (mm) / median smoothness index of the reached paths.", "",
             "| patient | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for fold in config.folds:
        cells = []
        for name in config.planners:
            rows = [r for r in records if r["fold"] == fold and r["planner"] == name]
            reached = [r for r in rows if r["reached"]]
            if not reached:
                cells.append(f"0/{len(rows)}")
                continue
            cells.append(f"{len(reached)}/{len(rows)} / {sum(r['success'] for r in rows)} / "
                         f"{np.median([r['length_mm'] for r in reached]):.1f} / "
                         f"{np.median([r['smoothness_index'] for r in reached if r['smoothness_index'] is not None] or [np.nan]):.2f}")
        lines.append(f"| {fold} | " + " | ".join(cells) + " |")
    return lines + [""]


def _model_listing(config: EvaluationConfig) -> list[str]:
    """Which model file planned each test patient, with its SHA-256 (first 16 hex digits)."""
    from ..io_utils import sha256_file

    lines = ["## The GA3C models", "", "| test patient | model | SHA-256 |", "| --- | --- | --- |"]
    for fold in config.folds:
        model = fold_model(config, fold)
        lines.append(f"| {fold} | `{model.name}` | `{sha256_file(model)[:16]}` |")
    return lines + [""]


def _ga3c_provenance(records: list[dict]) -> list[str]:
    """Where GA3C's feasible paths came from, and how many pieces the chosen curve has: a single
    piece is one arc from the insertion, planned before the policy's first step."""
    rows = [r for r in records if r["planner"] == "ga3c" and r["success"] and r.get("path_from")]
    if not rows:
        return []
    sources = {}
    for r in rows:
        sources[r["path_from"]] = sources.get(r["path_from"], 0) + 1
    lines = ["## What GA3C's paths came from", "",
             f"Of GA3C's {len(rows)} feasible paths: " + ", ".join(f"{n} from {k}" for k, n in sorted(sources.items()))
             + "."]
    ramped = [r for r in rows if r.get("chosen_policy_steps") is not None]
    if ramped:
        steps = [int(r["chosen_policy_steps"]) for r in ramped]
        steered = [n for n in steps if n > 0]
        lines[-1] += (f" With the curvature ramped, {sum(n == 0 for n in steps)} are the ramped connection from the "
                      f"insertion (no policy step) and {len(steered)} were steered by the policy before their "
                      "connection" + (f" (median {float(np.median(steered)):g} steps)." if steered else "."))
    pieces = [r.get("chosen_pieces") or 0 for r in rows if r.get("chosen_policy_steps") is None]
    if pieces:
        lines[-1] += (f" {sum(p == 1 for p in pieces)} are one arc from the insertion (no policy step), "
                      f"{sum(p == 2 for p in pieces)} have two pieces and {sum(p > 2 for p in pieces)} three or more "
                      "(steered by the policy or joined from its trail).")
    return lines + [""]


def _rate(value) -> str:
    return "-" if value is None else f"{value:.0%}"


def markdown_report(result: dict, config: EvaluationConfig, figures: dict[str, str]) -> str:
    summary = result["summary"]
    dim = config.dim
    device = Device(**result["device"])          # the device the run planned for
    oracle = summary["oracle"]
    folds = (f"leave-one-out over patients {', '.join(str(f) for f in config.folds)}" if len(config.folds) > 1
             else f"patient {config.folds[0]} held out")
    lines = [f"# GA3C evaluation, {dim}D ({folds})", "",
             f"{config.pairs} entry/target pairs per test patient, the same for every planner; each test patient "
             f"is planned by the GA3C model trained without it; RRT* budget "
             f"{config.rrtstar_budget_s:g} s; GA3C {_action_space_label(result['records'])}, mode "
             f"{config.ga3c_mode} (K={_k_label(result['records'])}), re-aimed insertions "
             f"{'on' if config.ga3c_reaim_insertions else 'off'}, fallback "
             f"{config.fallback or 'none'}; trajectory conversion '{config.conversion}' (arcs and lattice are "
             f"measured on their exact curves). Device '{device.name}': kappa_max {device.kappa_max_per_mm:g} "
             f"mm^-1, diameter {device.diameter_mm:g} mm"
             + (f", curvature rate at most {device.rate_per_mm2:g} mm^-2 from a {device.straight_entry_mm:g} mm "
                "straight entry" if device.ramped else "")
             + "; smoothness index = max curvature / kappa_max. A path is "
             "**feasible** when its clearance is at least the catheter radius everywhere, it keeps every no-go "
             "margin by exact distance to the structures' voxel centres, and its curvature is at most "
             "kappa_max" + (", changing at most at the device's rate" if device.ramped else "")
             + "; a planner succeeds only with a feasible path.", "",
             "## The oracle: which pairs have a feasible path at all", "",
             f"The lattice search (budget {config.oracle_budget_s:g} s per pair) found a feasible path on "
             f"**{oracle['solvable']} of {oracle['pairs']}** pairs, proved that **{oracle['unsolvable_proven']}** have "
             f"none at its resolution (arcs of bounded curvature, paths up to {make_planner('lattice').max_length_ratio:g} "
             f"times the straight distance), and left **{oracle['unknown']}** unknown (out of budget, or its path "
             "kept a margin by the interpolated map but not by exact distance, even planned again with that margin "
             "raised). Feasible rates below are also given among the "
             f"{oracle['solvable']} solvable pairs, so that an impossible pair is not read as a planner's failure.", "",
             "## Reached and feasible paths", "",
             "| planner | reached | feasible | feasible of oracle-solvable | time to a feasible path (median) | "
             "length / oracle's (median) |", "| --- | --- | --- | --- | --- | --- |"]
    for name, entry in summary["planners"].items():
        solvable_text = (f"{entry['feasible_on_solvable']}/{entry['solvable_pairs']} "
                         f"({_rate(entry['feasible_of_solvable'])})")
        lines.append(f"| {PLANNER_LABELS.get(name, name)} | {_rate(entry['reached_rate'])} | "
                     f"{_rate(entry['feasible_rate'])} | {solvable_text} | {_fmt(entry['time_to_feasible_s_median'])} s | "
                     f"{_fmt(entry['length_ratio_to_oracle_median'])} |")
    lines += ["", "A* and RRT* are not curvature-constrained: they reach the target, but their paths rarely keep "
              "kappa_max. Their reached paths are measured and compared below as in the paper.", "",
              "## Computation time and smoothness (Tables II and III), every reached path", "",
              "| planner | reached | feasible | time 25th | median | 75th | smoothness 25th | median | 75th | length median (mm) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, entry in summary["planners"].items():
        lines.append(f"| {PLANNER_LABELS.get(name, name)} (ours) | {_rate(entry['reached_rate'])} | "
                     f"{_rate(entry['feasible_rate'])} | "
                     f"{_fmt(entry['time_s_q25'])} s | {_fmt(entry['time_s_median'])} s | {_fmt(entry['time_s_q75'])} s | "
                     f"{_fmt(entry['smoothness_q25'], '.2f')} | {_fmt(entry['smoothness_median'], '.2f')} | "
                     f"{_fmt(entry['smoothness_q75'], '.2f')} | {_fmt(entry['length_mm_median'], '.1f')} |")
    for name, values in PAPER_TABLES[dim].items():
        t, s = values["time_s"], values["smoothness"]
        lines.append(f"| {PLANNER_LABELS[name]} (paper) | - | - | {t[0]} s | {t[1]} s | {t[2]} s | {s[0]} | {s[1]} | {s[2]} | - |")
    lines += ["", "The paper normalises curvature in its own (unpublished) way, so its smoothness indices are not "
              "on our scale; compare the ordering of the planners, not the values.", ""]
    lines += _plans_table(result, config)
    lines += _per_patient_table(result["records"], config)
    if summary.get("nogo"):
        from .nogo import markdown_section
        present = {name for r in result["records"] if r.get("nogo") for name in r["nogo"]}
        lines += markdown_section(summary["nogo"], present)
    lines += _ga3c_provenance(result["records"])
    if "ga3c" in config.planners:
        lines += _model_listing(config)
    lines += ["## Mann-Whitney U tests (two-sided), GA3C against each baseline, reached paths", ""]
    for comparison, tests in summary["tests"].items():
        baseline = comparison.split("_vs_")[1]
        lines += [f"### GA3C vs {PLANNER_LABELS.get(baseline, baseline)}", "",
                  f"| feature | median GA3C | median {PLANNER_LABELS.get(baseline, baseline)} | U | p | n |",
                  "| --- | --- | --- | --- | --- | --- |"]
        few = False
        for feature, test in tests.items():
            if test is None:
                lines.append(f"| {feature} | - | - | - | - | - |")
            else:
                counts = (test["n_ga3c"], test[f"n_{baseline}"])
                few |= min(counts) < MIN_TEST_SAMPLES
                lines.append(f"| {feature} | {test['median_ga3c']:.4g} | {test[f'median_{baseline}']:.4g} | "
                             f"{test['U']:.1f} | {test['p']:.3g} | {counts[0]}, {counts[1]} |")
        if few:
            lines.append(f"\nFewer than {MIN_TEST_SAMPLES} paths on a side: too few for these p-values to mean much.")
        lines.append("")
    lines += ["## Figures", ""]
    for caption, name in figures.items():
        lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    return "\n".join(lines) + "\n"


# Below this many reached paths on either side the report says a Mann-Whitney p-value means little.
MIN_TEST_SAMPLES = 20


def _recommended(feasible: list[dict], objective: str) -> dict:
    """The path the objective prefers among a pair's feasible ones: the most clearance (then the
    shorter) under ``safest``, the shortest under ``shortest``."""
    if objective == "shortest":
        return min(feasible, key=lambda r: r["length_mm"])
    return max(feasible, key=lambda r: (round(r["min_clearance_mm"], 3), -r["length_mm"]))


def _plans_table(result: dict, config: EvaluationConfig) -> list[str]:
    """The user's answer, pair by pair: where it enters and ends, the recommended path and the others."""
    records, oracle = result["records"], {(o["fold"], o["pair"]): o for o in result["oracle"]}
    lines = ["## The plans, pair by pair", "",
             f"The recommended path is the {config.objective} objective's pick among the feasible ones "
             + ("(the most clearance, then the shorter)" if config.objective == "safest" else "(the shortest)")
             + "; min clearance is from the catheter's axis to the nearest structure (vessels, CST, ventricles, "
             "sulci, midline and the brain boundary), beyond which the catheter's radius and the margins must fit.", "",
             "| patient | pair | entry RAS (mm) | target RAS (mm) | recommended | length (mm) | max curvature (1/mm) | "
             "min clearance (mm) | nearest no-go structure | other feasible paths (length / clearance, mm) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for key in sorted(oracle):
        pair = oracle[key]
        feasible = [r for r in records if (r["fold"], r["pair"]) == key and r["success"]]
        points = (",".join(f"{v:.1f}" for v in pair["entry_ras"]), ",".join(f"{v:.1f}" for v in pair["target_ras"])) \
            if "entry_ras" in pair else ("-", "-")
        if not feasible:
            why = {"unsolvable": "none: the oracle proves there is none", "unknown": "none: the oracle ran out of "
                   "budget"}.get(pair["verdict"], "none found, though the oracle has one")
            lines.append(f"| {key[0]} | {key[1]} | {points[0]} | {points[1]} | {why} | - | - | - | - | - |")
            continue
        best = _recommended(feasible, config.objective)
        others = "; ".join(f"{PLANNER_LABELS.get(r['planner'], r['planner'])} {r['length_mm']:.1f} / "
                           f"{r['min_clearance_mm']:.2f}" for r in feasible if r is not best) or "-"
        lines.append(f"| {key[0]} | {key[1]} | {points[0]} | {points[1]} | "
                     f"{PLANNER_LABELS.get(best['planner'], best['planner'])} | {best['length_mm']:.1f} | "
                     f"{best['max_curvature_per_mm']:.4f} | {best['min_clearance_mm']:.2f} | "
                     f"{best.get('nearest_structure') or '-'} | {others} |")
    return lines + [""]


def _figure_pair(records: list[dict], fold: int) -> int:
    """The pair the figures show: the first of the fold that the most planners solve (a pair no
    curvature planner solves would show only the infeasible paths of A* and RRT*)."""
    pairs = sorted({r["pair"] for r in records if r["fold"] == fold})
    solved = {pair: sum(r["success"] for r in records if r["fold"] == fold and r["pair"] == pair) for pair in pairs}
    return max(pairs, key=lambda pair: (solved[pair], -pair)) if pairs else 0


def write_outputs(result: dict, config: EvaluationConfig, out_dir: str | os.PathLike) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = {}
    box_name = f"boxplots_{config.dim}d.png"
    box_plots(result["records"], config.planners, out_dir / box_name,
              f"{config.dim}D: normalised features of every reached path (feasible or not)")
    figures[f"Normalised features ({'Fig. 4' if config.dim == 2 else 'Fig. 5'})"] = box_name
    first_fold = config.folds[0]
    pair = _figure_pair(result["records"], first_fold)
    pair_records = [r for r in result["records"] if r["fold"] == first_fold and r["pair"] == pair]
    picture_name = f"paths_{config.dim}d_patient{first_fold}.png"
    path_picture(result["grids"][first_fold], pair_records, out_dir / picture_name,
                 f"Patient {first_fold}, pair {pair}: each planner's path (Fig. 6)")
    figures[f"Paths of each planner on pair {pair} of patient {first_fold} (Fig. 6)"] = picture_name
    profile_name = f"clearance_profile_{config.dim}d_patient{first_fold}.png"
    if profile_plot(result["grids"][first_fold], pair_records, out_dir / profile_name,
                    f"Patient {first_fold}, pair {pair}: clearance along each planner's path"):
        figures["Clearance along each planner's path on that pair"] = profile_name
    if config.dim == 3:
        from ..render import render_scene
        paths: dict = {}
        for record in pair_records:
            if record["reached"]:
                paths.setdefault(record["planner"], []).append(np.asarray(record["trajectory_ras"]))
        if paths:
            first = next(iter(paths.values()))[0]
            for view in ("sagittal", "closeup"):
                name = f"render_3d_patient{first_fold}_{view}.png"
                render_scene(result["grids"][first_fold], paths, out_dir / name, view, entries_ras=[first[0]],
                             target_ras=first[-1], title=f"Patient {first_fold}, pair {pair}: {view} view")
                figures[f"3D rendering, {view} view (Fig. 7)"] = name
    records = [{k: v for k, v in r.items() if k != "trajectory_ras"} for r in result["records"]]
    write_json_atomic(out_dir / f"evaluation_{config.dim}d.json",
                      {"config": result["config"], "device": result["device"], "summary": result["summary"],
                       "oracle": result["oracle"], "records": records})
    with atomic_path(out_dir / f"report_{config.dim}d.md") as tmp:
        tmp.write_text(markdown_report(result, config, figures), encoding="utf-8")
    return {"report": str(out_dir / f"report_{config.dim}d.md"), "figures": figures}
