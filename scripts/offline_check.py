"""What the offline checks of a detector's scores share (scripts/embedding_knn_check.py,
scripts/fusion_check.py): one cell's rollouts of a split, and the AUROC of per-step scores over
*all* its test rollouts (every adaptive batch, so not the protocol's pooled set) and per condition."""

from __future__ import annotations

import numpy as np
from sklearn.metrics import roc_auc_score

from fgbench.profile import PROFILES, Profile
from fgbench.protocols.common import MIN_CLASS_COUNT, RolloutSets, collect_sets


class OfflineCheck:
    def __init__(self, task: str, split: str = "dev", modality: str = "low_dim"):
        self.profile: Profile = PROFILES.get("default").with_overrides(split=split)
        self.profile.apply_sim()
        self.sets: RolloutSets = collect_sets(task, modality, self.profile, workers=1)
        self.failed = np.array([not r.success for r in self.sets.test])
        conditions = dict.fromkeys(r.condition for r in self.sets.test)
        self.by_condition = [np.array([k for k, r in enumerate(self.sets.test) if r.condition == c]) for c in conditions]

    def auroc(self, per_step: list[np.ndarray]) -> tuple[float, float, int]:
        """AUROC of each rollout's maximum over all test rollouts; the mean within-condition AUROC
        over conditions with both classes at the pool floor; how many such conditions."""
        score = np.array([s.max() for s in per_step])
        within = [roc_auc_score(self.failed[i], score[i]) for i in self.by_condition
                  if min(self.failed[i].sum(), len(i) - self.failed[i].sum()) >= MIN_CLASS_COUNT]
        return roc_auc_score(self.failed, score), float(np.mean(within)), len(within)
