"""Figures to see what each matcher keeps and where localization fails; every plot function returns a Figure.

Figures are built on matplotlib's Agg canvas directly (no pyplot state), so they render the same in a script,
a test or a notebook. ``save_plots(outputs_dir)`` writes a run's standard figures as PNG next to its results
(the CLI's ``--plots``). The notebooks in ``notebooks/`` call only what is exported here, so that they hold no
logic. One module per subject:

- ``figures``: the Agg canvas, PNG output, the shared colours;
- ``matches``: matches across an image pair, stage by stage, and keypoints;
- ``tables``: recall per threshold and relative-pose tables drawn as figures;
- ``curves``: cumulative pose errors and training logs;
- ``runs``: a localization run read back from its outputs, its worst queries and their 2D-3D inliers;
- ``two_view``: one pair with ground truth, each matcher's decisions and LeCoT's stages;
- ``scene3d``: the interactive 3D view of a map and its queries (plotly, an optional extra; returns a plotly Figure).
"""
from .figures import (
    CONDITION_STYLES, GT_INLIER_PX, INLIER_COLOUR, KEPT_COLOUR, OUTLIER_COLOUR, PLOT_FILES, PRUNED_COLOUR,
    RUN_COLOURS, figure_png, new_figure, png_uncompressed, read_image, save_figure, show, zlib_works,
)
from .matches import plot_keypoints, plot_match_stages, plot_matches
from .tables import plot_pose_eval_table, plot_table, plot_threshold_table
from .curves import plot_cumulative_errors, plot_training_curves, read_training_log
from .runs import (
    QueryInliers, Run, RunSplit, load_run, plot_query_gallery, query_inliers, read_errors, run_errors,
    run_summaries, save_plots, worst_queries,
)
from .two_view import (
    PairData, candidates, default_pair, epipolar_error_px, evaluate_pruners, given_mask, lecot_stages, load_pair,
    localize_args, matcher_conf, nn_candidates, pair_inputs, pair_precision_recall_table, run_matcher,
    split_cameras,
)
from .scene3d import QueryPose, plot_scene, plotly_available, sample_points
