import sys
import textwrap
from importlib import metadata

import numpy as np
import pytest

from fgbench import registry as registry_module
from fgbench.data import Rollout
from fgbench.detector import DETECTORS, Detector, get_detector, register_detector
from fgbench.errors import FgbenchError, UnknownNameError
from fgbench.registry import Registry


def test_decorator_registers_and_unknown_name_lists_known():
    reg = Registry("widget")

    @reg.register("alpha")
    class Alpha:
        pass

    reg.add("beta", object())
    assert reg.get("alpha") is Alpha
    assert reg.names() == ["alpha", "beta"]
    with pytest.raises(UnknownNameError) as err:
        reg.get("gamma")
    assert "unknown widget 'gamma'" in str(err.value)
    assert "alpha, beta" in str(err.value)


def test_duplicate_and_invalid_names_are_rejected():
    reg = Registry("widget")
    reg.add("alpha", 1)
    with pytest.raises(FgbenchError, match="already registered"):
        reg.add("alpha", 2)
    reg.add("alpha", 3, replace=True)
    assert reg.get("alpha") == 3
    with pytest.raises(FgbenchError, match="invalid widget name"):
        reg.add("has space", 4)


def test_builtin_sanity_detectors_are_registered():
    assert {"episode_length", "random"} <= set(DETECTORS.names())
    with pytest.raises(UnknownNameError, match="known detectors: .*episode_length"):
        get_detector("no_such_detector")


def test_register_detector_requires_a_detector_subclass():
    with pytest.raises(TypeError, match="subclass"):
        register_detector("not_a_detector")(int)


def test_entry_point_plugin_adds_a_detector(tmp_path, monkeypatch):
    """A method author's package registers through the fgbench.detectors entry-point group."""
    (tmp_path / "my_plugin_pkg.py").write_text(textwrap.dedent("""
        from fgbench.detector import Detector

        class ConstantDetector(Detector):
            def fit(self, train): pass
            def reset(self): pass
            def step(self, frame): return 0.25
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = metadata.EntryPoint(name="constant_plugin", value="my_plugin_pkg:ConstantDetector", group="fgbench.detectors")
    monkeypatch.setattr(registry_module.metadata, "entry_points",
                        lambda group=None: [ep] if group == "fgbench.detectors" else [])
    reg = Registry("detector", entry_point_group="fgbench.detectors")
    cls = reg.get("constant_plugin")
    assert issubclass(cls, Detector)
    rollout = Rollout(features=np.zeros((4, 3)), success=True)
    np.testing.assert_array_equal(cls().score(rollout), [0.25] * 4)
    sys.modules.pop("my_plugin_pkg", None)


def test_broken_plugin_gives_a_clear_error(monkeypatch):
    ep = metadata.EntryPoint(name="broken", value="no_such_module_xyz:Thing", group="fgbench.detectors")
    monkeypatch.setattr(registry_module.metadata, "entry_points", lambda group=None: [ep])
    reg = Registry("detector", entry_point_group="fgbench.detectors")
    with pytest.raises(FgbenchError, match="could not load detector plug-in 'broken'"):
        reg.names()


def test_unknown_name_errors_survive_a_worker_process_boundary():
    import pickle

    from fgbench.errors import UnknownNameError

    err = pickle.loads(pickle.dumps(UnknownNameError("task", "stack", ["lift", "can"])))
    assert str(err) == "unknown task 'stack'; known tasks: can, lift" and err.known == ["can", "lift"]
