"""The import rules of docs/design.md, checked on the source: who may import whom."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"fgbench": ROOT / "fgbench", "fgbench.baselines": ROOT / "baselines"}


def _modules() -> dict[str, Path]:
    out = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            if package == "fgbench" and path.is_relative_to(ROOT / "fgbench" / "baselines"):
                continue
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package, *parts])] = path
    return out


def _imports(path: Path) -> set[str]:
    """Every module an `import` statement of the file names, at any depth (function-level too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


MODULES = _modules()


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _violations(importers: list[str], forbidden: tuple[str, ...], forbidden_packages: tuple[str, ...] = ()) -> list[str]:
    """"m imports x" for each module m of `importers` whose source imports a module under `forbidden`
    (a package in `forbidden_packages` itself allowed, only what is inside it not)."""
    return [f"{m} imports {i}" for m in importers for i in sorted(_imports(MODULES[m]))
            if any(_under(i, f) for f in forbidden) and i not in forbidden_packages]


def test_every_package_folder_is_in_pyproject_s_package_list():
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {m for m, path in MODULES.items() if path.name == "__init__.py"}
    assert folders - listed == set()


def test_the_module_list_is_complete():
    assert {"fgbench.cli", "fgbench.protocols.detection", "fgbench.baselines.distance"} <= set(MODULES)


def test_baselines_never_import_protocols_the_cli_leaderboard_or_report():
    baselines = [m for m in MODULES if _under(m, "fgbench.baselines")]
    assert _violations(baselines, ("fgbench.protocols", "fgbench.cli", "fgbench.leaderboard",
                                             "fgbench.report", "fgbench.grid")) == []


@pytest.mark.parametrize("module", ["fgbench.metrics", "fgbench.results", "fgbench.tables", "fgbench.provenance",
                                    "fgbench.data", "fgbench.cache"])
def test_metrics_and_results_never_import_envs_or_policies(module):
    assert _violations([module], ("fgbench.envs", "fgbench.policy", "fgbench.rollout", "fgbench.fastcontrol",
                                  "fgbench.pipeline", "fgbench.demos", "robosuite", "mujoco")) == []


def test_the_core_never_imports_a_concrete_baseline():
    """Detectors are found through the registry (fgbench.detector imports the package to load the built-ins)."""
    core = [m for m in MODULES if not _under(m, "fgbench.baselines")]
    assert _violations(core, ("fgbench.baselines",), forbidden_packages=("fgbench.baselines",)) == []


def test_reading_results_needs_no_simulator():
    """What the leaderboard, the report's store and a results writer import at module level."""
    code = ("import sys; import fgbench.leaderboard, fgbench.results, fgbench.provenance, fgbench.data, "
            "fgbench.grid, fgbench.protocols.base, fgbench.protocols.detection, fgbench.protocols.timing, "
            "fgbench.protocols.restart, fgbench.protocols.ablation, fgbench.protocols.common; "
            "print(sorted(m for m in ('robosuite', 'mujoco', 'torch', 'h5py') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", out.stderr
