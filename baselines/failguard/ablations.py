"""The paper's Table 4, each ablation as a change of the default FailGuardConfig."""

from __future__ import annotations

ABLATIONS: dict[str, dict] = {
    "fixed_large_noise": {"noise": "fixed_large"},
    "fixed_small_noise": {"noise": "fixed_small"},
    "timestep_noise": {"noise": "timestep"},
    "uniform_noise": {"noise": "uniform"},
    "laplace_noise": {"noise": "laplace"},
    "all_trajectories": {"train_on": "all_trajectories"},
    "no_contrastive": {"contrastive": "none"},
    "no_bce": {"use_bce": False},
    "mixed_data_oracle": {"train_on": "mixed"},
}
