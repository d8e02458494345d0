"""The ablation protocol: every Table-4 switch on the same rollouts, rows beside the full method."""

import pandas as pd
import pytest

from fgbench.errors import UnknownNameError
from fgbench.profile import PROFILES
from fgbench.protocols import ablation

TINY = {"hidden_dim": 16, "layers": 1, "heads": 2, "ffn_dim": 32, "window": 4, "steps": 20, "eval_every": 10,
        "batch_size": 8, "negatives_per_positive": 2, "lr": 1e-3}


@pytest.fixture
def patched_sets(monkeypatch, synthetic_sets):
    monkeypatch.setattr(ablation, "collect_sets", lambda *a, **k: synthetic_sets)
    return synthetic_sets


def test_every_ablation_scores_the_same_rollouts(tmp_path, monkeypatch, patched_sets):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    profile = PROFILES.get("smoke").with_overrides(detector_config={"failguard": TINY}, detector_seeds=1)
    names = ["full", "no_bce", "mixed_data_oracle"]
    # workers=1: the synthetic sets exist in this process only (worker processes load theirs from the cache)
    path = ablation.run_ablation("lift", "low_dim", profile, ablations=names, workers=1, log=lambda m: None)
    df = pd.read_csv(path)
    assert set(df.ablation) == set(names)
    assert df.rollout_files.nunique() == 1  # identical rollouts for every row
    auroc = df[(df.pool == "pooled") & (df.metric == "auroc")].set_index("ablation").value
    assert auroc.notna().all() and len(auroc) == 3
    trained = df[df.metric == "training_rollouts"].set_index("ablation").value
    assert trained["mixed_data_oracle"] == 12 and trained["full"] == 9  # the oracle also sees real failures
    configs = df.drop_duplicates("ablation").set_index("ablation").detector_config
    assert '"use_bce": false' in configs["no_bce"] and "use_bce" not in configs["full"]


def test_unknown_ablation_names_the_known_ones(patched_sets):
    with pytest.raises(UnknownNameError, match="laplace_noise"):
        ablation.run_ablation("lift", "low_dim", PROFILES.get("smoke"), ablations=["no_such_thing"])


def test_failguard_plus_ablations_sit_beside_failguards_in_one_table(tmp_path, monkeypatch, patched_sets):
    """Another detector's ablations: rows keyed by detector, its own leaderboard section without the
    paper's column; a detector that declares none is refused in one line."""
    from fgbench.errors import FgbenchError
    from fgbench.protocols.base import PROTOCOLS

    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    profile = PROFILES.get("smoke").with_overrides(detector_config={"failguard": TINY, "failguard_plus": TINY},
                                                   detector_seeds=1)
    ablation.run_ablation("lift", "low_dim", profile, ablations=["full", "no_bce"], workers=1, log=lambda m: None)
    path = ablation.run_ablation("lift", "low_dim", profile, ablations=["full", "no_squash"], workers=1,
                                 log=lambda m: None, detector="failguard_plus")
    df = pd.read_csv(path)
    assert {(d, a) for d, a in zip(df.detector, df.ablation)} == {
        ("failguard", "full"), ("failguard", "no_bce"), ("failguard_plus", "full"), ("failguard_plus", "no_squash")}
    squash = df[(df.detector == "failguard_plus")].drop_duplicates("ablation").set_index("ablation").detector_config
    assert '"squash": 0.0' in squash["no_squash"] and "squash" not in squash["full"]
    section = "\n".join(PROTOCOLS.get("ablation").section(df, {}, "smoke"))
    assert section.index("## FailGuard ablations (the paper's Table 4)") < section.index("## failguard_plus ablations")
    plus_part = section[section.index("## failguard_plus ablations"):]
    assert "| no_squash |" in plus_part and "paper AUROC" not in plus_part
    with pytest.raises(FgbenchError, match="declares no ablations"):
        ablation.run_ablation("lift", "low_dim", profile, detector="mahalanobis", workers=1)
