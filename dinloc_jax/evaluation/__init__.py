"""Evaluation: recall at the InLoc thresholds, bootstrap intervals and paired comparisons, cumulative
curves, the HTML report, the batched ablation and the real-data experiments."""

from dinloc_jax.evaluation.ablation import (  # noqa: F401
    DEFAULT_GRID,
    AblationError,
    AblationOutput,
    grid_settings,
    parse_grid,
    run_ablation,
    run_query_grid,
    run_query_loop,
)
from dinloc_jax.evaluation.ablation_inputs import (  # noqa: F401
    CACHE_VERSION,
    GRID_FIELDS,
    QueryInputs,
    SettingResult,
    cached_inputs,
    load_inputs,
    prepare_query,
    save_inputs,
)
from dinloc_jax.evaluation.ablation_report import (  # noqa: F401
    METRIC_COLUMNS,
    format_rows,
    plot_heatmaps,
)
from dinloc_jax.evaluation.evaluate import (  # noqa: F401
    MISS_CAUSES,
    THRESHOLDS,
    EvaluateError,
    comparisons_json,
    evaluate,
    format_analysis,
    format_comparisons,
    format_table,
    hits_at,
    miss_analysis,
    plot_curves,
    pose_errors,
    read_results,
    summarize,
    threshold_key,
)
from dinloc_jax.evaluation.realdata import (  # noqa: F401
    REAL_THRESHOLDS,
    add_experiment_arguments,
    format_consistency,
    format_real,
    ground_truth_consistency,
    peer_pose,
    run_experiment,
    run_real,
    split_difficulty,
    summarize_real,
)
from dinloc_jax.evaluation.report import (  # noqa: F401
    POINTS_3D,
    REPORT_WIDTH,
    build_report,
)
from dinloc_jax.evaluation.statistics import (  # noqa: F401
    BOOTSTRAP_SAMPLES,
    PairedComparison,
    bootstrap_ci,
    bootstrap_mean_ci,
    paired_comparison,
)
