"""The README's worked example: a detector in its own package, found through its entry point."""

import sys
import tomllib
from importlib import metadata
from pathlib import Path

from fgbench import detector as detector_module
from fgbench import registry as registry_module
from fgbench.profile import PROFILES
from fgbench.protocols.detection import evaluate

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "fgbench-zscore"


def test_example_package_registers_and_gets_scored_by_the_protocol(monkeypatch, synthetic_sets):
    builtin = detector_module.DETECTORS
    builtin.names()  # load the built-in detectors into the real registry before it is swapped out
    entry_points = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]["entry-points"]
    (name, target), = entry_points["fgbench.detectors"].items()
    ep = metadata.EntryPoint(name=name, value=target, group="fgbench.detectors")
    monkeypatch.syspath_prepend(str(EXAMPLE))  # what `pip install -e examples/fgbench-zscore` achieves
    monkeypatch.setattr(registry_module.metadata, "entry_points",
                        lambda group=None: [ep] if group == "fgbench.detectors" else [])
    fresh = registry_module.Registry("detector", entry_point_group="fgbench.detectors",
                                     loader=lambda: [fresh.add(n, builtin.get(n)) for n in builtin.names()])
    monkeypatch.setattr(detector_module, "DETECTORS", fresh)
    assert "zscore" in fresh.names() and "failguard" in fresh.names()

    rows = evaluate("zscore", 0, synthetic_sets, PROFILES.get("smoke"), "lift", "low_dim")
    auroc = [r["value"] for r in rows if r["pool"] == "pooled" and r["metric"] == "auroc"]
    assert auroc and auroc[0] > 0.9  # failures jump by 3 standard deviations: a z-score sees that
    sys.modules.pop("fgbench_zscore", None)
