import math
import textwrap

import pytest

from fgbench.errors import SpecError, UnknownNameError
from fgbench.taskspec import TASKS, get_task, load_task_file

EXPECTED_ENVS = {
    "lift": "Lift",
    "can": "PickPlaceCan",
    "square": "NutAssemblySquare",
    "tool_hang": "ToolHang",
    "transport": "TwoArmTransport",
}
EXPECTED_HORIZONS = {"lift": 400, "can": 400, "square": 400, "tool_hang": 700, "transport": 700}


def test_five_robomimic_tasks_with_robomimic_horizons():
    assert TASKS.names() == sorted(EXPECTED_ENVS)
    for name, env in EXPECTED_ENVS.items():
        spec = get_task(name)
        assert spec.env_name == env
        assert spec.horizon == EXPECTED_HORIZONS[name]
        assert set(spec.modalities) == {"low_dim", "image"}
        assert "in_domain" in spec.variants
        assert spec.modality("image").image_size == 84
    assert get_task("transport").robots == ("Panda", "Panda")
    assert get_task("transport").env_kwargs == {"env_configuration": "opposed"}
    assert {n: get_task(n).success_target for n in EXPECTED_ENVS} == {
        "lift": 0.5, "can": 0.5, "square": 0.5, "tool_hang": 0.3, "transport": 0.5}


def _placement(task, variant, sampler):
    [change] = [p for p in get_task(task).variant(variant).placements if p.sampler == sampler]
    return change


def test_table5_values_are_the_papers():
    lift = get_task("lift")
    assert _placement("lift", "ood_position", "ObjectSampler").x_range == (-0.05, 0.03)
    assert _placement("lift", "ood_position", "ObjectSampler").y_range == (-0.01, 0.03)
    [mat] = lift.variant("ood_material").materials
    assert (mat.specular, mat.shininess) == (0.7, 0.2)
    assert lift.variant("ood_texture").materials[0].texture == "blue-wood.png"
    can = get_task("can").variant("ood_object")
    assert can.env_kwargs == {"single_object_mode": 2, "object_type": "milk"}
    assert get_task("square").variant("ood_nut_shape").env_name == "NutAssemblyRound"
    assert _placement("square", "ood_position", "*NutSampler").x_range == (-0.125, -0.12)
    # tool_hang: centres move, robosuite's tolerances stay
    assert _placement("tool_hang", "ood_stand_position", "standObjectSampler").x_range == (-0.10, -0.10)
    frame = _placement("tool_hang", "ood_frame_position", "frameObjectSampler")
    assert sum(frame.x_range) / 2 == pytest.approx(-0.02) and sum(frame.y_range) / 2 == pytest.approx(-0.22)
    rot = _placement("tool_hang", "ood_frame_rotation", "frameObjectSampler").rotation
    assert sum(rot) / 2 == pytest.approx(-5 * math.pi / 18)
    rot = _placement("tool_hang", "ood_tool_rotation", "toolObjectSampler").rotation
    assert sum(rot) / 2 == pytest.approx(math.pi / 3)
    tool = _placement("tool_hang", "ood_tool_position", "toolObjectSampler")
    assert sum(tool.y_range) / 2 == pytest.approx(-0.18)
    transport = get_task("transport")
    assert transport.variant("ood_texture").materials[0].texture == "blue-wood.png"
    assert sum(_placement("transport", "ood_bin_position", "target_binObjectSampler").x_range) / 2 == pytest.approx(-0.21)
    assert sum(_placement("transport", "ood_hammer_rotation", "payloadObjectSampler").rotation) / 2 == pytest.approx(
        -math.pi / 2)


def test_ood_all_composes_every_table5_change():
    for name in TASKS.names():
        spec = get_task(name)
        table5 = [v for v in spec.variants.values() if v.table5]
        if len(table5) < 2:
            assert "ood_all" not in spec.variants  # can has a single change
            continue
        combined = spec.variant("ood_all")
        assert len(combined.placements) == sum(len(v.placements) for v in table5)
        assert len(combined.materials) == sum(len(v.materials) for v in table5)
    assert get_task("square").variant("ood_all").env_name == "NutAssemblyRound"
    # harder variants outside Table 5 are not part of ood_all
    assert all(p.x_range != (0.05, 0.10) for p in get_task("lift").variant("ood_all").placements)


def test_unknown_variant_and_modality_list_the_known_ones():
    with pytest.raises(UnknownNameError, match="ood_position"):
        get_task("lift").variant("ood_nope")
    with pytest.raises(UnknownNameError, match="low_dim"):
        get_task("lift").modality("depth")
    with pytest.raises(UnknownNameError, match="known tasks: can, lift"):
        get_task("stack")


MINIMAL = """
name = "{name}"
env_name = "Lift"
robots = ["Panda"]
horizon = 50
[modalities.low_dim]
obs_keys = ["robot0_eef_pos", "object"]
[variants.in_domain]
{extra}
"""


def _write(tmp_path, name="my_lift", extra=""):
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(MINIMAL.format(name=name, extra=extra)))
    return path


def test_extra_task_file_registers_a_task(tmp_path, fresh_task_registry):
    from fgbench import taskspec

    path = _write(tmp_path, extra='[variants.ood_left]\nplacements = [{ sampler = "ObjectSampler", y_range = [-0.2, -0.1] }]')
    spec = load_task_file(path)
    assert taskspec.get_task("my_lift") is spec
    assert spec.variant("ood_left").placements[0].y_range == (-0.2, -0.1)


def test_task_files_from_environment_variable(tmp_path, monkeypatch, fresh_task_registry):
    from fgbench import taskspec

    monkeypatch.setenv("FGBENCH_TASK_FILES", str(_write(tmp_path, name="env_lift")))
    assert "env_lift" in taskspec.TASKS.names()
    assert "lift" in taskspec.TASKS.names()


@pytest.mark.parametrize(
    "extra, message",
    [
        ('[variants.ood_x]\ncolour = "blue"', "unknown key"),
        ('[variants.ood_x]\nplacements = [{ sampler = "S", x_range = [0.1, -0.1] }]', "is above high"),
        ('[variants.ood_x]\nplacements = [{ x_range = [0, 1] }]', "missing required key"),
        ('[variants.ood_x]\nmaterials = [{ material = "m", specular = 3.0 }]', "must lie in"),
        ('[variants.ood_all]\ncompose = ["ood_missing"]', "unknown variant 'ood_missing'"),
        ('[variants.shifted]\ndescription = "x"', "must be 'in_domain' or start with 'ood_'"),
    ],
)
def test_malformed_task_files_are_rejected_with_the_reason(tmp_path, extra, message, fresh_task_registry):
    with pytest.raises(SpecError, match=message):
        load_task_file(_write(tmp_path, extra=extra))


@pytest.mark.parametrize("value", ["2", "0", "true", '"high"'])
def test_success_target_must_be_a_rate(tmp_path, value, fresh_task_registry):
    path = _write(tmp_path)
    path.write_text(path.read_text().replace("horizon = 50", f"horizon = 50\nsuccess_target = {value}"))
    with pytest.raises(SpecError, match="success_target must be a number in"):
        load_task_file(path)


def test_missing_and_invalid_task_files(tmp_path):
    with pytest.raises(SpecError, match="does not exist"):
        load_task_file(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_task_file(bad)


def test_appearance_only_variants_are_marked():
    """Low-dim rollouts of these are copies of in-domain ones, so the detection protocol skips them."""
    lift = get_task("lift")
    assert lift.variant("ood_material").appearance_only and lift.variant("ood_texture").appearance_only
    assert not any(lift.variant(v).appearance_only for v in ("in_domain", "ood_position", "ood_all"))
    assert get_task("transport").variant("ood_texture").appearance_only
    assert not get_task("can").variant("ood_object").appearance_only
    # lift's ood_all adds only appearance to ood_position: its low-dim rollouts would be copies
    dyn = {v: lift.variant(v).dynamics for v in lift.variants}
    assert dyn["ood_all"] == dyn["ood_position"] != dyn["in_domain"] == dyn["ood_texture"] == dyn["ood_material"]
    square = get_task("square")
    assert len({square.variant(v).dynamics for v in ("ood_all", "ood_position", "ood_nut_shape")}) == 3
