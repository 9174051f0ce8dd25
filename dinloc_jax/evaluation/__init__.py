"""Evaluation: recall at the InLoc thresholds, bootstrap intervals and paired comparisons, cumulative
curves, the HTML report, the batched ablation and the real-data experiments.

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use)."""

from importlib import import_module

_SUBMODULES = (
    "statistics",
    "evaluate",
    "report",
    "ablation_inputs",
    "ablation_report",
    "ablation",
    "realdata",
)
_EXPORTS = {
    "BOOTSTRAP_SAMPLES": "dinloc_jax.evaluation.statistics",
    "bootstrap_ci": "dinloc_jax.evaluation.statistics",
    "bootstrap_mean_ci": "dinloc_jax.evaluation.statistics",
    "PairedComparison": "dinloc_jax.evaluation.statistics",
    "paired_comparison": "dinloc_jax.evaluation.statistics",
    "THRESHOLDS": "dinloc_jax.evaluation.evaluate",
    "MISS_CAUSES": "dinloc_jax.evaluation.evaluate",
    "threshold_key": "dinloc_jax.evaluation.evaluate",
    "hits_at": "dinloc_jax.evaluation.evaluate",
    "EvaluateError": "dinloc_jax.evaluation.evaluate",
    "read_results": "dinloc_jax.evaluation.evaluate",
    "pose_errors": "dinloc_jax.evaluation.evaluate",
    "summarize": "dinloc_jax.evaluation.evaluate",
    "format_table": "dinloc_jax.evaluation.evaluate",
    "miss_analysis": "dinloc_jax.evaluation.evaluate",
    "format_analysis": "dinloc_jax.evaluation.evaluate",
    "plot_curves": "dinloc_jax.evaluation.evaluate",
    "comparisons_json": "dinloc_jax.evaluation.evaluate",
    "format_comparisons": "dinloc_jax.evaluation.evaluate",
    "REPORT_WIDTH": "dinloc_jax.evaluation.report",
    "POINTS_3D": "dinloc_jax.evaluation.report",
    "build_report": "dinloc_jax.evaluation.report",
    "GRID_FIELDS": "dinloc_jax.evaluation.ablation_inputs",
    "CACHE_VERSION": "dinloc_jax.evaluation.ablation_inputs",
    "QueryInputs": "dinloc_jax.evaluation.ablation_inputs",
    "prepare_query": "dinloc_jax.evaluation.ablation_inputs",
    "save_inputs": "dinloc_jax.evaluation.ablation_inputs",
    "load_inputs": "dinloc_jax.evaluation.ablation_inputs",
    "cached_inputs": "dinloc_jax.evaluation.ablation_inputs",
    "SettingResult": "dinloc_jax.evaluation.ablation_inputs",
    "METRIC_COLUMNS": "dinloc_jax.evaluation.ablation_report",
    "format_rows": "dinloc_jax.evaluation.ablation_report",
    "plot_heatmaps": "dinloc_jax.evaluation.ablation_report",
    "DEFAULT_GRID": "dinloc_jax.evaluation.ablation",
    "AblationError": "dinloc_jax.evaluation.ablation",
    "parse_grid": "dinloc_jax.evaluation.ablation",
    "grid_settings": "dinloc_jax.evaluation.ablation",
    "run_query_grid": "dinloc_jax.evaluation.ablation",
    "run_query_loop": "dinloc_jax.evaluation.ablation",
    "AblationOutput": "dinloc_jax.evaluation.ablation",
    "run_ablation": "dinloc_jax.evaluation.ablation",
    "REAL_THRESHOLDS": "dinloc_jax.evaluation.realdata",
    "summarize_real": "dinloc_jax.evaluation.realdata",
    "format_real": "dinloc_jax.evaluation.realdata",
    "split_difficulty": "dinloc_jax.evaluation.realdata",
    "peer_pose": "dinloc_jax.evaluation.realdata",
    "ground_truth_consistency": "dinloc_jax.evaluation.realdata",
    "run_real": "dinloc_jax.evaluation.realdata",
    "format_consistency": "dinloc_jax.evaluation.realdata",
    "add_experiment_arguments": "dinloc_jax.evaluation.realdata",
    "run_experiment": "dinloc_jax.evaluation.realdata",
}
__all__ = [
    "AblationError",
    "AblationOutput",
    "BOOTSTRAP_SAMPLES",
    "CACHE_VERSION",
    "DEFAULT_GRID",
    "EvaluateError",
    "GRID_FIELDS",
    "METRIC_COLUMNS",
    "MISS_CAUSES",
    "POINTS_3D",
    "PairedComparison",
    "QueryInputs",
    "REAL_THRESHOLDS",
    "REPORT_WIDTH",
    "SettingResult",
    "THRESHOLDS",
    "add_experiment_arguments",
    "bootstrap_ci",
    "bootstrap_mean_ci",
    "build_report",
    "cached_inputs",
    "comparisons_json",
    "format_analysis",
    "format_comparisons",
    "format_consistency",
    "format_real",
    "format_rows",
    "format_table",
    "grid_settings",
    "ground_truth_consistency",
    "hits_at",
    "load_inputs",
    "miss_analysis",
    "paired_comparison",
    "parse_grid",
    "peer_pose",
    "plot_curves",
    "plot_heatmaps",
    "pose_errors",
    "prepare_query",
    "read_results",
    "run_ablation",
    "run_experiment",
    "run_query_grid",
    "run_query_loop",
    "run_real",
    "save_inputs",
    "split_difficulty",
    "summarize",
    "summarize_real",
    "threshold_key",
]


def __getattr__(name: str):
    # Submodules are imported on first use: importing the package stays light and no package
    # import can close a cycle between the layers.
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
