"""Config loading: base + variant files, validation naming key and file, overrides."""

import dataclasses

import pytest
import yaml

from wspct3d_tf.config import CONFIG_DIR, Config, load_config, parse_override, save_config
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.variants import VARIANTS, variant_spec


def test_defaults_are_vs3d_constants():
    cfg = load_config()
    assert (cfg.xyz_map.height, cfg.xyz_map.width) == (64, 512)
    assert cfg.upm.grid_step == 0.2
    n = round((cfg.upm.x_range[1] - cfg.upm.x_range[0]) / cfg.upm.grid_step) * round(
        (cfg.upm.z_range[1] - cfg.upm.z_range[0]) / cfg.upm.grid_step)
    assert n == 122_500
    assert (cfg.distill.class_weight, cfg.distill.rotation_weight, cfg.distill.mask_weight) == (1, 5, 2)
    assert cfg.distill.score_mu == 0.70 and cfg.distill.score_sigma == 0.15


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_files_agree_with_table(variant):
    cfg = load_config(f"variant{variant}")
    spec = variant_spec(variant)
    assert cfg.student.variant == variant
    assert (cfg.student.proposals, cfg.student.backbone, cfg.student.num_sa_blocks) == (
        spec.proposals, spec.backbone, spec.num_sa_blocks)
    assert cfg.name == f"variant{variant}"


def test_paper_table_rows():
    assert variant_spec(3).num_sa_blocks == 0 and variant_spec(3).backbone == "resnet53"
    assert variant_spec(5).proposals == "uvpm" and variant_spec(5).num_sa_blocks == 4
    assert [variant_spec(v).backbone for v in (1, 2, 3, 4, 5)] == [
        "resnet53", "resnet50", "resnet53", "resnet50", "resnet50"]


def test_unknown_key_names_key_and_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("student:\n  num_sa_blockz: 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*student\.num_sa_blockz"):
        load_config(p)


def test_mistyped_value_names_key_and_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("upm:\n  grid_step: fast\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*upm\.grid_step"):
        load_config(p)


def test_bool_is_not_an_int(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("seed: true\n")
    with pytest.raises(ConfigError, match="seed"):
        load_config(p)


def test_unknown_variant_is_an_error(tmp_path):
    p = tmp_path / "v9.yaml"
    p.write_text(f"_base_: {CONFIG_DIR / 'base.yaml'}\nstudent:\n  variant: 9\n")
    with pytest.raises(ConfigError, match="unknown variant 9"):
        load_config(p)
    with pytest.raises(ConfigError, match="unknown variant"):
        variant_spec("seven")


def test_base_chain_and_overrides(tmp_path):
    parent = tmp_path / "parent.yaml"
    parent.write_text("seed: 7\nstudent:\n  crop_size: 64\n")
    child = tmp_path / "child.yaml"
    child.write_text("_base_: parent.yaml\nstudent:\n  mask_size: 16\n")
    cfg = load_config(child, overrides={"student.crop_size": 32})
    assert cfg.seed == 7 and cfg.student.mask_size == 16 and cfg.student.crop_size == 32


def test_base_cycle_is_an_error(tmp_path):
    (tmp_path / "a.yaml").write_text("_base_: b.yaml\n")
    (tmp_path / "b.yaml").write_text("_base_: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")


def test_missing_file_is_an_error():
    with pytest.raises(ConfigError, match="not found"):
        load_config("no_such_config_anywhere")


def test_save_and_reload_round_trip(tmp_path):
    cfg = load_config("variant4", overrides={"seed": 11})
    out = tmp_path / "run" / "config.yaml"
    save_config(cfg, out)
    again = load_config(out)
    assert dataclasses.asdict(again) == dataclasses.asdict(cfg)
    assert yaml.safe_load(out.read_text())["seed"] == 11


def test_parse_override():
    assert parse_override("student.crop_size=32") == ("student.crop_size", 32)
    assert parse_override("data.root=/x/y") == ("data.root", "/x/y")
    with pytest.raises(ConfigError):
        parse_override("nonsense")


def test_exponent_floats_read_as_numbers_in_overrides_and_files(tmp_path):
    """YAML 1.1 reads `1e-3` (no dot) as a string, which the number check refused: `--set distill.l2=1e-3`
    and `l2: 1e-5` in a config file failed. Both read as floats now; strings stay strings."""
    assert parse_override("distill.l2=1e-3") == ("distill.l2", 0.001)
    assert parse_override("distill.l2=-2E+2")[1] == -200.0 and parse_override("x=.5e1")[1] == 5.0
    assert parse_override("data.root=1e")[1] == "1e" and parse_override("a=abc")[1] == "abc"
    assert load_config("variant5", {"distill.l2": parse_override("distill.l2=1e-3")[1]}).distill.l2 == 0.001
    p = tmp_path / "c.yaml"
    p.write_text(f"_base_: {CONFIG_DIR / 'variant5.yaml'}\ndistill:\n  l2: 1e-4\n  learning_rate: 3e-4\n")
    cfg = load_config(p)
    assert cfg.distill.l2 == 1e-4 and cfg.distill.learning_rate == 3e-4


def test_every_config_file_loads():
    for p in sorted(CONFIG_DIR.glob("*.yaml")):
        assert isinstance(load_config(p), Config)


def test_crop_jitter_must_be_a_share_below_one_half():
    assert load_config("variant5", {"distill.crop_jitter": 0.1}).distill.crop_jitter == 0.1
    assert load_config("variant5").distill.crop_jitter == 0.0  # VS3D: fixed crops
    for bad in (-0.1, 0.5):
        with pytest.raises(ConfigError, match="distill.crop_jitter"):
            load_config("variant5", {"distill.crop_jitter": bad})


def test_teacher_viewpoint_loss_is_checked():
    assert load_config("variant5").teacher.viewpoint_loss == "categorical"  # ours; tables name it
    assert load_config("variant5", {"teacher.viewpoint_loss": "vs3d"}).teacher.viewpoint_loss == "vs3d"
    with pytest.raises(ConfigError, match="teacher.viewpoint_loss"):
        load_config("variant5", {"teacher.viewpoint_loss": "bce"})


def test_proposal_axis_is_checked_and_box_needs_boxes_with_a_yaw():
    """`student.proposal_axis`: a known name; "box" refuses VS3D's unaligned all-anchor training / test
    anchors of a UPM student (yaw 0), "geometric" takes them."""
    on = {"student.crop_frame": "proposal"}
    assert load_config("variant5", on).student.proposal_axis == "box"  # UVPM's proposals carry UPM's yaw
    with pytest.raises(ConfigError, match="student.proposal_axis must be one of"):
        load_config("variant5", {**on, "student.proposal_axis": "teacher"})
    with pytest.raises(ConfigError, match="unaligned"):
        load_config("variant4", on)  # UPM, distill.train_anchors "all"
    assert load_config("variant4", {**on, "student.proposal_axis": "geometric"}).student.proposal_axis == "geometric"
    both = {**on, "distill.train_anchors": "proposals", "distill.detect_anchors": "proposals"}
    assert load_config("variant4", both).student.proposal_axis == "box"
    with pytest.raises(ConfigError, match="unaligned"):
        load_config("variant4", {**on, "distill.train_anchors": "proposals"})  # the test anchors still "all"
    assert load_config("variant4").student.proposal_axis == "box"  # unused with the velodyne crop frame


def test_uvpm_candidate_and_rotation_names_are_checked_at_load():
    assert load_config("variant5", {"uvpm.candidates": "clusters"}).uvpm.candidates == "clusters"
    assert load_config("variant5", {"uvpm.candidates": "anchors"}).uvpm.candidates == "anchors"
    for key, bad in (("uvpm.candidates", "seeds"), ("uvpm.rotation_source", "teacher")):
        with pytest.raises(ConfigError, match=key):
            load_config("variant5", {key: bad})


def test_demo_config_carries_the_demo_sizes_into_the_student_config(tmp_path):
    from wspct3d_tf.inference.demo import DemoSize, demo_config

    size = DemoSize(student_steps=80, student_lr=2e-4, student_samples=16, student_crop_jitter=0.05)
    cfg = demo_config(5, size, tmp_path / "demo")
    assert cfg.distill.crop_jitter == pytest.approx(0.05)
    assert cfg.distill.steps_per_epoch == 20 and cfg.distill.learning_rate == pytest.approx(2e-4)
    assert cfg.distill.num_positives == cfg.distill.num_negatives == 16
    assert demo_config(5, DemoSize(), tmp_path / "d").distill.crop_jitter == DemoSize().student_crop_jitter
    assert demo_config(5, DemoSize(), tmp_path / "d").distill.teacher_flip is True  # the demo reads both looks
    assert demo_config(5, DemoSize(teacher_flip=False), tmp_path / "e").distill.teacher_flip is False
    assert load_config("variant5").distill.teacher_flip is False  # the configs keep VS3D's one look
    assert demo_config(5, DemoSize(), tmp_path / "d").distill.rotation_weight == DemoSize().student_rotation_weight
    assert demo_config(5, DemoSize(student_rotation_weight=5.0), tmp_path / "f").distill.rotation_weight == 5.0
    assert load_config("variant5").distill.rotation_weight == 5.0  # the configs keep VS3D's 1 / 5 / 2
    for key in ("distill.rotation_weight", "distill.class_weight", "distill.mask_weight"):
        with pytest.raises(ConfigError, match=key):
            load_config("variant5", {key: -1.0})


def test_demo_config_carries_the_students_mirror_settings(tmp_path):
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.inference.demo import DemoSize, demo_config

    cfg = demo_config(5, DemoSize(student_mirror=0.5, student_flip=True), tmp_path / "demo")
    assert cfg.distill.mirror_augment == pytest.approx(0.5) and cfg.distill.student_flip is True
    plain = demo_config(5, DemoSize(student_mirror=0.0, student_flip=False), tmp_path / "plain")
    assert plain.distill.mirror_augment == 0.0 and plain.distill.student_flip is False
    base = load_config("variant5")
    assert base.distill.mirror_augment == 0.0 and base.distill.student_flip is False  # configs: VS3D
    with pytest.raises(ConfigError, match="mirror_augment"):
        load_config("variant5", {"distill.mirror_augment": 1.5})
    turned = demo_config(5, DemoSize(student_world_rotation=0.25), tmp_path / "turned")
    assert turned.distill.world_rotation == pytest.approx(0.25)
    assert base.distill.world_rotation == 0.0  # configs: VS3D never turns a scene
    with pytest.raises(ConfigError, match="world_rotation"):
        load_config("variant5", {"distill.world_rotation": 2.0})
    placed = DemoSize(student_position_input=True)
    assert demo_config(5, placed, tmp_path / "placed").student.position_input is True
    assert demo_config(0, placed, tmp_path / "placed0").student.position_input is False  # VS3D's student has none
    assert demo_config(5, DemoSize(student_position_input=False), tmp_path / "unplaced").student.position_input is False


def test_demo_set_overrides_win_and_a_folder_resumes_only_with_its_config(tmp_path):
    """`tools/demo.py --set KEY=VALUE` applies over the demo's own sizes; a demo folder with finished
    stages refuses another config (its stages would not match) and names what differs."""
    import io

    from wspct3d_tf.cli.demo import build_parser
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.inference.demo import DemoSize, _check_resume, _Stages, demo_config

    args = build_parser().parse_args(["--out", "x", "--set", "student.crop_frame=proposal",
                                      "--set", "distill.max_anchors=64"])
    assert args.overrides == ["student.crop_frame=proposal", "distill.max_anchors=64"]
    cfg = demo_config(5, DemoSize(), tmp_path, {"student.crop_frame": "proposal", "distill.max_anchors": 64})
    assert cfg.student.crop_frame == "proposal" and cfg.distill.max_anchors == 64  # over the demo's 256
    assert demo_config(5, DemoSize(), tmp_path).distill.max_anchors == DemoSize().max_anchors
    with pytest.raises(ConfigError, match="crop_frame"):
        demo_config(0, DemoSize(), tmp_path, {"student.crop_frame": "proposal"})  # VS3D's student refuses it
    out = tmp_path / "demo"
    plain = demo_config(5, DemoSize(), out)
    save_config(plain, out / "config.yaml")
    _check_resume(out, cfg)  # nothing finished yet: a fresh start with any config
    _Stages(out, io.StringIO()).run("synthetic", lambda: None)
    _check_resume(out, demo_config(5, DemoSize(), out))  # the same config resumes
    with pytest.raises(ConfigError, match="student.crop_frame"):
        _check_resume(out, cfg)


def test_options_of_ours_names_what_a_run_sets_away_from_the_papers_value(tmp_path):
    """Tables list the options of ours a run sets (`format_options_of_ours`): at their listed paper /
    VS3D values a config has none; the package defaults keep two of ours, and the demo adds its own."""
    from wspct3d_tf.config import OPTIONS_OF_OURS, YAW_OPTIONS_OF_OURS, format_options_of_ours, options_of_ours
    from wspct3d_tf.inference.demo import DemoSize, demo_config

    assert set(YAW_OPTIONS_OF_OURS) <= set(OPTIONS_OF_OURS)
    paper = load_config("variant5", dict(OPTIONS_OF_OURS))  # every listed value is one the config takes
    assert options_of_ours(paper) == {}
    assert format_options_of_ours(paper).startswith("Options of ours: none")
    assert options_of_ours(load_config("variant5")) == {"student.rotation_frame": "local", "student.fusion": "gap",
                                                        "teacher.viewpoint_loss": "categorical"}
    assert "student.fusion" not in options_of_ours(load_config("variant0"))  # VS3D's student has no fusion choice
    demo = demo_config(5, DemoSize(), tmp_path, {"student.crop_frame": "proposal", "distill.rotation_target": "axis"})
    ours = options_of_ours(demo)
    assert ours["student.position_input"] is True and ours["distill.teacher_flip"] is True
    assert ours["distill.rotation_weight"] == DemoSize().student_rotation_weight != 5.0  # the demo's 25 is ours
    assert "teacher.dropout" not in ours and demo.teacher.dropout == 0.0  # the demo's VS3D teacher: VS3D's none
    vs3d_half = load_config("variant5", {"teacher.architecture": "vs3d", "teacher.dropout": 0.5})
    assert options_of_ours(vs3d_half)["teacher.dropout"] == 0.5  # dropout on VS3D's teacher is ours
    assert "teacher.dropout" not in options_of_ours(load_config("variant5"))  # VGG16 teacher: VGG's 0.5
    heavier = load_config("variant5", {"distill.rotation_weight": 25})  # VS3D's 1 / 5 / 2 loss weights: 5 is VS3D's
    assert options_of_ours(heavier)["distill.rotation_weight"] == 25
    assert "distill.rotation_weight" not in options_of_ours(load_config("variant5", {"distill.rotation_weight": 5}))
    assert options_of_ours(demo, YAW_OPTIONS_OF_OURS) == {"student.crop_frame": "proposal",
                                                         "distill.rotation_target": "axis"}
    text = format_options_of_ours(demo)
    assert "student.crop_frame=proposal (paper / VS3D: velodyne)" in text
    assert "student.position_input=true (paper / VS3D: false)" in text
