"""KITTI evaluation, exactly the official devkit protocol (R11 and R40).

Entry points: `evaluate` (AP dict), `evaluate_detailed` (AP, curves, counts, notes),
`run_evaluation` (label and result folders); `report.format_table` / `report.write_json`,
`plots.save_pr_curves`, `callback.KittiEvalCallback` (imports keras).
"""

from wspct3d_tf.evaluation.kitti_eval import (EvalResult, evaluate, evaluate_detailed, load_annotations,
                                              run_evaluation)

__all__ = ["EvalResult", "evaluate", "evaluate_detailed", "load_annotations", "run_evaluation"]
