"""Policy optimisation (thesis §2.7 Algorithm 1, §3.3 (3.11)-(3.13), §4.3 Tables 4.1/4.2).

- :class:`RBFFeatures`: standard scaler + union of RBF random-feature samplers, fitted once, frozen, torch.
- :class:`GaussianActor`, :class:`LinearCritic`: the networks of Tables 4.1 and 4.2 on those features.
- :class:`ActorCritic`: one-step actor-critic with the surrogate reward r − λ·penalty(c⁽ʳ⁾) (3.13).
- :class:`LagrangeMultiplier`: λ fixed or by projected dual ascent on a violation rate.
- :func:`save_policy`, :func:`load_policy`: a learned policy and its features in one weights-only file.
"""

from safelearn.agents.actor_critic import PENALTIES, ActorCritic, UpdateInfo
from safelearn.agents.checkpoint import load_policy, save_policy
from safelearn.agents.features import RBFFeatures
from safelearn.agents.lagrange import LagrangeMultiplier
from safelearn.agents.networks import GaussianActor, LinearCritic

__all__ = [
    "PENALTIES",
    "ActorCritic",
    "GaussianActor",
    "LagrangeMultiplier",
    "LinearCritic",
    "RBFFeatures",
    "UpdateInfo",
    "load_policy",
    "save_policy",
]
