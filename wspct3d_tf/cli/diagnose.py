"""`tools/diagnose.py`: the weak-supervision signal checked against the labels (diagnosis only).

    tools/diagnose.py --run runs/demo [--out diagnosis.json]
    tools/diagnose.py --data-root D --cache C [--config variant5] [--student S.keras] [--split train]
    tools/diagnose.py --run runs/demo --write-oracle-cache runs/demo/oracle_cache
    tools/diagnose.py --run runs/demo --mode test --direction-probe val

Reports proposals per frame and their recall, the teacher's precision above 0.7 and per
score band, its viewpoint error on true positives, the distillation's sampled positives and
padded slots, and (with a student) the student's rotation error and score calibration.
`--direction-probe SPLIT` adds how much front / back the proposals' points hold: a linear
probe fit on this split's positive test proposals and scored on SPLIT's; `--probe-fit teacher`
fits it label-free, on the teacher's directions over this split's training proposals.
Labels are read here only; nothing is trained. `--write-oracle-cache` writes an ORACLE
teacher cache (labels in place of the teacher) into a separate folder, for
`train_student --cache-dir ORACLE` to show the student side's upper bound.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from wspct3d_tf.cli.common import prog, run_tool

PROG = prog("diagnose")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="a run folder with config.yaml (e.g. a demo folder): data root, cache, "
                                 "student/student.keras are taken from it")
    p.add_argument("--data-root", help="labelled KITTI-format root (default: the run's config)")
    p.add_argument("--cache", help="prepared cache folder with the proposals and teacher outputs")
    p.add_argument("--teacher-cache", help="read the teacher outputs from this cache instead (e.g. an oracle one)")
    p.add_argument("--config", help="config file or name (default: the run's config.yaml, else variant5)")
    p.add_argument("--split", help="ImageSets split (default: the config's train split)")
    p.add_argument("--module", choices=("upm", "uvpm"), help="proposals (default: the config's)")
    p.add_argument("--mode", choices=("train", "test"), default="train",
                   help="training proposals (teacher rows) or test proposals")
    p.add_argument("--student", help="student .keras to check (default: RUN/student/student.keras if present)")
    p.add_argument("--no-student", action="store_true", help="skip the student even in a run folder")
    p.add_argument("--out", help="JSON report (default: RUN/diagnosis.json with --run)")
    p.add_argument("--direction-probe", metavar="SPLIT",
                   help="also fit a linear front / back probe on the split's positive test proposals and score "
                        "it on SPLIT's (how much heading the points hold, without the student)")
    p.add_argument("--probe-features", choices=("seven", "cue"), default="seven",
                   help="what the direction probe reads of each box's LiDAR returns: the seven numbers (default) "
                        "or the student's whole cue, the seven and the returns' profile along the axis "
                        "(proposals/direction_cue.py, student.direction_cue)")
    p.add_argument("--probe-fit", choices=("labels", "teacher"), default="labels",
                   help="fit the direction probe on the labels (default) or, label-free, on the teacher's "
                        "directions over the split's training proposals it scores above 0.7")
    p.add_argument("--write-oracle-cache", metavar="DIR",
                   help="write an ORACLE teacher cache (labels as teacher) to DIR, a separate folder")
    return p


def resolve(args):
    """(cfg, dataset, cache, student path or None, out path or None) from the arguments."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.training.pipeline import cache_dir_for

    run = Path(args.run) if args.run else None
    if run is not None and not run.is_dir():
        raise ConfigError(f"run folder not found: {run}")
    config = args.config or (run / "config.yaml" if run is not None and (run / "config.yaml").is_file() else "variant5")
    cfg = load_config(config)
    root = args.data_root or cfg.data.root
    if not root:
        raise ConfigError("no data root: pass --data-root or a --run whose config names one")
    cache = Path(args.cache) if args.cache else cache_dir_for(cfg, root)
    if run is not None and not args.cache and not cache.is_dir() and (run / "cache").is_dir():
        cache = run / "cache"
    student = args.student
    if student is None and run is not None and not args.no_student and (run / "student" / "student.keras").is_file():
        student = run / "student" / "student.keras"
    if args.no_student:
        student = None
    out = Path(args.out) if args.out else (run / "diagnosis.json" if run is not None else None)
    ds = KittiDataset(root, split=args.split or cfg.data.train_split)
    return cfg, ds, cache, student, out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run_tool(PROG, lambda: run(args))


def run(args) -> int:
    from wspct3d_tf.evaluation.diagnosis import diagnose, format_summary, write_oracle_cache
    from wspct3d_tf.utils.io import atomic_write_json

    cfg, ds, cache, student, out = resolve(args)
    if args.write_oracle_cache:
        dst = write_oracle_cache(ds, cache, args.write_oracle_cache, cfg, args.module)
        print(f"ORACLE teacher cache written: {dst} (train with --cache-dir {dst}; label the results 'oracle')")
        return 0
    rep = diagnose(ds, cache, cfg, args.module, args.mode, args.teacher_cache, student)
    title = "signal diagnosis" + (" [ORACLE teacher]" if rep["oracle_teacher"] else "")
    print(format_summary(rep, title), end="")
    if args.direction_probe:
        from wspct3d_tf.data.dataset import KittiDataset
        from wspct3d_tf.evaluation.direction_probe import direction_probe, format_probe

        held_out = KittiDataset(ds.root, split=args.direction_probe)
        fit_cache = Path(args.teacher_cache) if args.teacher_cache and args.probe_fit == "teacher" else cache
        rep["direction_probe"] = direction_probe(ds, held_out, cache, args.module or cfg.student.proposals,
                                                 fit_from=args.probe_fit, cfg=cfg, fit_cache=fit_cache,
                                                 features=args.probe_features)
        rep["direction_probe"].update(fit_split=args.split or cfg.data.train_split, score_split=args.direction_probe)
        print(format_probe(rep["direction_probe"]), end="")
    if out is not None:
        atomic_write_json(out, rep)
        print(f"report: {out}")
    return 0
