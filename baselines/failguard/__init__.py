"""FailGuard: failure detection learned from success rollouts only (the paper's §4, appendix C/D).

Input per step is f_t = [h_t, a_t], the policy's hidden state and action, standardised with the
statistics of the training successes. Negatives are simulated: for each success trajectory j and
feature dimension k, σ_jk² = var_t f_tk (over that trajectory's own steps), and

    f⁻_t = f⁺_t + ε_t,   ε_tk ~ N(0, σ_jk²)   drawn independently per step and dimension,

c negatives per positive window. A linear map to `hidden_dim`, a learned positional embedding and
a decoder-only (causal) transformer turn the window of the most recent steps into an embedding e
(the output at the window's last step); a linear head maps e to a logit ŷ. The loss is

    L = L_cont(e⁺, e⁻) + α · L_BCE(ŷ, y),   y = 0 for f⁺, 1 for f⁻ (failure-prone),

and the score of a step is σ(ŷ) of the window ending there. The paper names the contrastive term
without its formula; two standard choices are offered (`contrastive=`):

  "supcon" (default; Khosla et al. 2020, anchored on successes), over the batch B of embeddings
      zᵢ = eᵢ/‖eᵢ‖ with labels yᵢ:
          L = mean_{i: yᵢ=0}  -1/|P(i)| Σ_{p∈P(i)} log( exp(zᵢ·z_p/τ) / Σ_{a≠i} exp(zᵢ·z_a/τ) ),
      P(i) = {p ≠ i : y_p = 0}. Successes pull together and push simulated failures away; the
      failures are not anchors (see supcon_loss for why).
  "infonce": for each positive window j, anchor z⁺_j, positive z⁺ of another success window in
      the batch, negatives its own c augmentations:
      L = mean_j -log( exp(z⁺_j·z⁺_π(j)/τ) / (exp(z⁺_j·z⁺_π(j)/τ) + Σ_i exp(z⁺_j·z⁻_ji/τ)) ).
  "none": the "without contrastive loss" ablation.

Model selection (early stopping) uses only a held-out part of the *training successes* and their
augmentations: never a test rollout. Every ablation of the paper's Table 4 is a config switch
(ABLATIONS, in ablations.py); the oracle "mixed data" needs real failures and declares so.

The package: net.py (FailGuardNet and the losses), detector.py (FailGuardConfig, the training-window
sampler and its noise, the FailGuard detector), ablations.py (ABLATIONS), figures.py (the paper's
Figures 5 and 7, drawn by `FailGuard.figures` for `fgbench report`; imported only when drawn) and
plus.py (`failguard_plus`, fgbench's own improvement on the method, registered apart).
"""

from __future__ import annotations

from fgbench.baselines.failguard.ablations import ABLATIONS
from fgbench.baselines.failguard.detector import (CONTRASTIVE_KINDS, NOISE_KINDS, TRAIN_ON, FailGuard,
                                                  FailGuardConfig)
from fgbench.baselines.failguard.net import FailGuardNet, infonce_loss, supcon_loss
from fgbench.baselines.failguard.plus import ABLATIONS_PLUS, FailGuardPlus, FailGuardPlusConfig

__all__ = ["ABLATIONS", "ABLATIONS_PLUS", "CONTRASTIVE_KINDS", "NOISE_KINDS", "TRAIN_ON", "FailGuard", "FailGuardConfig",
           "FailGuardNet", "FailGuardPlus", "FailGuardPlusConfig", "infonce_loss", "supcon_loss"]
