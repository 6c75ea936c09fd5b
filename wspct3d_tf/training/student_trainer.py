"""Train the student from the frozen teacher: the library behind `tools/train_student.py`.

A run folder holds::

    RUN_DIR/config.yaml        resolved config (what ran)
    RUN_DIR/checkpoints/       weights after each epoch (atomic)
    RUN_DIR/backup/            BackupAndRestore state (a killed run resumes from here)
    RUN_DIR/logs/              TensorBoard
    RUN_DIR/training_log.csv   per-epoch losses, learning rate, val AP
    RUN_DIR/student.keras      the trained student (what users keep)

BackupAndRestore saves at epoch ends (keeping the previous backup too); a killed run
restarts at the last finished epoch with weights, Adam state and `optimizer.iterations`
(hence the learning-rate schedule) restored, and a damaged latest backup falls back to
the previous one (`callbacks.ResumableBackup`). A resume whose config changes the
model's shape is refused before anything is written (`check_resume`); `config.yaml` is
written only once the config has built a model. Labels are read only by the
evaluation callback, on the val split.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import keras

from wspct3d_tf.config import Config, changed_keys, load_yaml_text, save_config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.errors import CheckpointError, ConfigError
from wspct3d_tf.training.callbacks import AtomicModelCheckpoint, ProgressLogger, ResumableBackup, make_eval_callback
from wspct3d_tf.training.distill_model import DistillationModel
from wspct3d_tf.training.pipeline import cache_dir_for, precompute_teacher_targets, train_cue_statistics
from wspct3d_tf.training.precision import compile_distillation, resolve_for_xla, student_policy
from wspct3d_tf.training.seeding import seed_run
from wspct3d_tf.training.train_cache import make_cached_train_dataset

log = logging.getLogger(__name__)

STUDENT_FILE = "student.keras"
BACKUP_DIR = "backup"
LOG_FILE = "training_log.csv"
MODEL_SECTIONS = ("student", "xyz_map")  # config sections that shape the network (a backup needs them equal)
NOT_SHAPING = {"student.proposals", "student.attention_dropout", "student.crop_impl"}  # same variables


@dataclasses.dataclass
class TrainResult:
    run_dir: Path
    student_path: Path
    history: dict
    steps: int
    resumed_epoch: int = 0  # > 0: resumed from RUN_DIR/backup after this many epochs
    recovered: str | None = None  # what was recovered from a damaged backup


def tensorboard_available() -> bool:
    """Whether the `tensorboard` package (needed by keras' TensorBoard callback) is importable."""
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


def run_state(out_dir: str | Path) -> str:
    """"new", "interrupted" (a backup to resume from) or "finished" (student.keras, no backup)."""
    out = Path(out_dir)
    if (out / BACKUP_DIR).is_dir():
        return "interrupted"
    return "finished" if (out / STUDENT_FILE).is_file() else "new"


def changed_model_keys(cfg: Config, saved: dict) -> list[str]:
    """Dotted `MODEL_SECTIONS` keys whose value in `cfg` differs from a saved config dict."""
    return [f"{k}={old!r}->{new!r}" for k, old, new in changed_keys(cfg, saved, MODEL_SECTIONS, NOT_SHAPING)]


def check_resume(cfg: Config, out_dir: str | Path) -> None:
    """Refuse to resume an interrupted run with a config that shapes another model.

    Raises:
        ConfigError: naming the changed keys (old -> new value).
    """
    import yaml

    out = Path(out_dir)
    saved_path = out / "config.yaml"
    if run_state(out) != "interrupted" or not saved_path.is_file():
        return
    try:
        saved = load_yaml_text(saved_path.read_text()) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ConfigError(f"{saved_path}: unreadable ({type(e).__name__}); cannot check the resume") from None
    changed = changed_model_keys(cfg, saved)
    if changed:
        raise ConfigError(f"{out} holds an interrupted run of another model shape ({', '.join(changed)}); "
                          f"resume it with its own settings ({saved_path}), use another --out, "
                          "or --force to start it over")


def clear_run(out_dir: str | Path) -> None:
    """Forget an earlier run in this folder (backup, checkpoints, log) so training starts over."""
    import shutil

    out = Path(out_dir)
    for sub in (BACKUP_DIR, "checkpoints"):
        shutil.rmtree(out / sub, ignore_errors=True)
    (out / LOG_FILE).unlink(missing_ok=True)


def plan_epochs(cfg: Config, steps: int | None = None, epochs: int | None = None) -> tuple[int, int]:
    """(epochs, steps_per_epoch) from a step budget or an epoch count (config defaults)."""
    spe = cfg.distill.steps_per_epoch
    for name, value in (("steps", steps), ("epochs", epochs)):
        if value is not None and value < 1:
            raise ConfigError(f"{name} must be >= 1, got {value}")
    if steps is not None:
        spe = max(1, min(spe, steps))
        return max(1, math.ceil(steps / spe)), spe
    if epochs is not None:
        return max(1, epochs), spe
    return max(1, math.ceil(cfg.distill.steps / spe)), spe


def resolve_strategy(strategy):
    """A `tf.distribute.Strategy` from a name (training.strategy.make_strategy) or as given."""
    if isinstance(strategy, str):
        from wspct3d_tf.training.strategy import make_strategy

        return make_strategy(strategy)
    return strategy


def is_chief(strategy) -> bool:
    """True unless this process is a non-chief worker of a multi-worker cluster."""
    resolver = getattr(strategy, "cluster_resolver", None)
    if resolver is None or not resolver.cluster_spec().as_dict():
        return True
    if resolver.task_type == "chief":
        return True
    has_chief = "chief" in resolver.cluster_spec().as_dict()
    return resolver.task_type == "worker" and resolver.task_id == 0 and not has_chief


def build_student_model(cfg: Config):
    """The student of the config's variant (models.factory.build_student)."""
    from wspct3d_tf.models.factory import build_student, xyz_channel_indices

    m = cfg.xyz_map
    return build_student(cfg.student, (m.height, m.width, len(m.channels)), xyz_channel_indices(m.channels))


def load_teacher_model(teacher):
    """A teacher keras.Model from a model or a `.keras` path (CheckpointError when unreadable)."""
    if teacher is None or isinstance(teacher, keras.Model):
        return teacher
    from wspct3d_tf.models.teacher import load_teacher

    return load_teacher(teacher)


def save_student(student: keras.Model, path: str | Path) -> Path:
    """Save the student as `.keras`, atomically (`utils.io.atomic_path`: usual file mode, fsynced)."""
    from wspct3d_tf.utils.io import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        student.save(tmp, overwrite=True)
    return path


def set_cue_statistics(student: keras.Model, dataset, cache: Path, cfg: Config, module: str) -> bool:
    """A cue-head student's cue standardised over this training split's proposals (`CueStandardize`);
    False where the student has none. A resumed run's backup restores the same weights afterwards."""
    try:
        layer = student.get_layer("cue_standardize")
    except ValueError:
        return False
    layer.set_statistics(*train_cue_statistics(dataset, cache, cfg, module))
    return True


def train_student(cfg: Config, out_dir: str | Path, teacher=None, data_root: str | Path | None = None,
                  cache_dir: str | Path | None = None, strategy="default", steps: int | None = None,
                  epochs: int | None = None, student: keras.Model | None = None,
                  student_builder=None, extra_callbacks=(), evaluate: bool = True,
                  verbose: int = 1, force: bool = False) -> TrainResult:
    """Distil the teacher into the student on the training split; save RUN_DIR/student.keras.

    Args:
        cfg: resolved config (`cfg.data.root`, `cfg.student`, `cfg.distill`, ...).
        out_dir: run folder (created; reused to resume).
        teacher: keras.Model or `.keras` path of the trained teacher (needed unless the
            cached teacher outputs already exist).
        data_root, cache_dir: override `cfg.data.root` / the cache folder.
        strategy: "default" | "mirrored" | "multiworker" or a tf.distribute.Strategy.
        steps / epochs: training length (default cfg.distill.steps).
        student: an already built student (tests); default builds the config's variant.
        student_builder: callable() -> student, called inside the strategy scope.
        extra_callbacks: more keras callbacks (tests use one that crashes).
        evaluate: add the KITTI val-AP callback when the val split has labels.
        force: start over, discarding an interrupted run's backup and log in `out_dir`.

    Returns:
        TrainResult (run dir, student path, history dict, optimizer steps done).
    """
    out = Path(out_dir)
    root = Path(data_root or cfg.data.root)
    cfg.data.root = str(root)
    if force:
        clear_run(out)
    # first: initial weights from the config's seed (not the process's), and TF's thread count, which is
    # fixed once TF starts (training/seeding.py)
    seed_run(cfg)
    check_resume(cfg, out)  # before anything in the run folder is touched
    cache = cache_dir_for(cfg, root, cache_dir)
    module = cfg.student.proposals
    dataset = KittiDataset(root, split=cfg.data.train_split)  # never opens label_2

    teacher_model = load_teacher_model(teacher)
    online = cfg.distill.teacher_mode == "online"
    if not online and teacher_model is not None:
        precompute_teacher_targets(teacher_model, dataset, cache, cfg, module, show_progress=verbose > 0)
    if online and teacher_model is None:
        raise CheckpointError("distill.teacher_mode 'online' needs a teacher model")
    ds = make_cached_train_dataset(cfg, dataset, cache, module)  # performance.train_cache

    strat = resolve_strategy(strategy)
    with strat.scope():
        resolve_for_xla(cfg)  # XLA: "gather" crops (no CropAndResize kernel in XLA), a fixed student batch
        if student is None:
            with student_policy(cfg.performance.precision):  # dtype policy before the student is built
                student = student_builder() if student_builder is not None else build_student_model(cfg)
        set_cue_statistics(student, dataset, cache, cfg, module)
        model = DistillationModel.from_cfg(student, cfg, teacher=teacher_model if online else None)
        n_epochs, spe = plan_epochs(cfg, steps, epochs)
        compile_distillation(model, cfg, n_epochs * spe)  # optimizer (loss-scaled if mixed_float16), XLA, ...
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")  # only now: the config is valid and builds a model

    if not is_chief(strat):  # other workers write their own copies, never over the chief's files
        out = out / f"worker_{strat.cluster_resolver.task_id}"
        out.mkdir(parents=True, exist_ok=True)
    backup = ResumableBackup(out / BACKUP_DIR, log_file=out / LOG_FILE)
    callbacks = [
        backup,
        AtomicModelCheckpoint(out / "checkpoints"),
        keras.callbacks.CSVLogger(str(out / LOG_FILE), append=True),
    ]
    if tensorboard_available():
        callbacks.append(keras.callbacks.TensorBoard(str(out / "logs"), update_freq="epoch",
                                                     write_graph=False, profile_batch=0))
    else:
        log.warning("tensorboard is not installed: no RUN_DIR/logs (pip install tensorboard)")
    if evaluate and cfg.distill.eval_every_epochs > 0:
        cb = make_eval_callback(cfg, root, cache, every_epochs=cfg.distill.eval_every_epochs)
        if cb is not None:
            callbacks.insert(1, cb)  # before the CSV logger so AP lands in the log
    callbacks += list(extra_callbacks)
    if verbose:
        callbacks.append(ProgressLogger(n_epochs, spe))
    hist = model.fit(ds, epochs=n_epochs, steps_per_epoch=spe, callbacks=callbacks, verbose=0, shuffle=False)
    path = save_student(model.student, out / STUDENT_FILE)
    return TrainResult(out, path, dict(hist.history), int(model.optimizer.iterations.numpy()),
                       resumed_epoch=backup.resumed_epoch, recovered=backup.recovered)
