"""Save and load a learned policy: the actor's weights, its frozen feature map and metadata, one torch file.

The file holds only tensors and plain Python values ({"actor": state_dict, "m", "min_std", "features":
RBFFeatures.state_dict(), "metadata"}), so ``torch.load(path, weights_only=True)`` reads it without
unpickling arbitrary objects and without scikit-learn, and a policy can be re-evaluated long after training.
"""

from __future__ import annotations

from os import PathLike
from typing import Any

import torch
from torch import Tensor

from safelearn.agents.features import RBFFeatures
from safelearn.agents.networks import GaussianActor
from safelearn.errors import ArgumentError

_PLAIN = (str, int, float, bool, type(None), Tensor)


def _check_plain(value: Any, where: str) -> None:
    """Raise an ArgumentError unless value is made of str/int/float/bool/None/Tensor, lists, tuples, str-keyed dicts."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise ArgumentError(f"metadata keys must be str; got {key!r} in {where}")
            _check_plain(item, f"{where}[{key!r}]")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
    elif not isinstance(value, _PLAIN):
        raise ArgumentError(
            f"metadata must hold only str, int, float, bool, None, tensors, lists and dicts (loadable with "
            f"weights_only=True); {where} is a {type(value).__name__}: {value!r}"
        )


def save_policy(
    path: str | PathLike[str],
    actor: GaussianActor,
    features: RBFFeatures,
    metadata: dict[str, Any] | None = None,
) -> None:
    """Write actor weights, the feature map `features` (must be the actor's own) and metadata to `path`."""
    if not isinstance(actor, GaussianActor):
        raise ArgumentError(f"actor must be a GaussianActor; got {type(actor).__name__}")
    if features is not actor.features:
        raise ArgumentError("features must be the actor's own feature map (actor.features)")
    metadata = {} if metadata is None else metadata
    if not isinstance(metadata, dict):
        raise ArgumentError(f"metadata must be a dict or None; got {type(metadata).__name__}")
    _check_plain(metadata, "metadata")
    torch.save(
        {
            "actor": actor.state_dict(),
            "m": actor.m,
            "min_std": actor.min_std,
            "features": features.state_dict(),
            "metadata": metadata,
        },
        path,
    )


def load_policy(path: str | PathLike[str]) -> tuple[GaussianActor, RBFFeatures, dict[str, Any]]:
    """Read what :func:`save_policy` wrote (weights_only=True): (actor, its features, metadata)."""
    state = torch.load(path, weights_only=True)
    missing = {"actor", "m", "min_std", "features", "metadata"} - set(state)
    if missing:
        raise ArgumentError(f"{path} is not a saved policy: missing the keys {sorted(missing)}")
    features = RBFFeatures.from_state_dict(state["features"])
    actor = GaussianActor(features, m=int(state["m"]), min_std=float(state["min_std"]))
    actor.load_state_dict(state["actor"])
    return actor, features, state["metadata"]
