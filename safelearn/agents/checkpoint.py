"""Save and load a learned policy: the actor's weights, its frozen feature map and metadata, one torch file.

The file holds only tensors and plain Python values ({"kind": "rbf" | "affine", "actor": state_dict, "m",
"min_std", "features": RBFFeatures.state_dict() or None, "metadata"}, and for an affine actor its "reference",
"low", "high"), so ``torch.load(path, weights_only=True)`` reads it without unpickling arbitrary objects and
without scikit-learn, and a policy can be re-evaluated long after training. A file without "kind" is the
thesis's actor (the format before affine policies).
"""

from __future__ import annotations

from os import PathLike
from typing import Any

import torch
from torch import Tensor

from safelearn.agents.affine import AffineActor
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
    actor: GaussianActor | AffineActor,
    features: RBFFeatures | None,
    metadata: dict[str, Any] | None = None,
) -> None:
    """Write actor weights, the feature map `features` (must be the actor's own) and metadata to `path`."""
    if not isinstance(actor, GaussianActor | AffineActor):
        raise ArgumentError(f"actor must be a GaussianActor or an AffineActor; got {type(actor).__name__}")
    if features is not actor.features:
        raise ArgumentError("features must be the actor's own feature map (actor.features)")
    metadata = {} if metadata is None else metadata
    if not isinstance(metadata, dict):
        raise ArgumentError(f"metadata must be a dict or None; got {type(metadata).__name__}")
    _check_plain(metadata, "metadata")
    state = {
        "kind": "rbf" if isinstance(actor, GaussianActor) else "affine",
        "actor": actor.state_dict(),
        "m": actor.m,
        "min_std": actor.min_std,
        "features": None if features is None else features.state_dict(),
        "metadata": metadata,
    }
    if isinstance(actor, AffineActor):
        state |= {"reference": actor.reference.clone(), "low": actor.low.clone(), "high": actor.high.clone()}
    torch.save(state, path)


def load_policy(
    path: str | PathLike[str],
) -> tuple[GaussianActor | AffineActor, RBFFeatures | None, dict[str, Any]]:
    """Read what :func:`save_policy` wrote (weights_only=True): (actor, its features, metadata)."""
    state = torch.load(path, weights_only=True)
    kind = state.get("kind", "rbf")
    missing = {"actor", "m", "min_std", "features", "metadata"} - set(state)
    missing |= {"reference", "low", "high"} - set(state) if kind == "affine" else set()
    if missing or kind not in ("rbf", "affine"):
        raise ArgumentError(
            f"{path} is not a saved policy: missing the keys {sorted(missing)} (kind {kind!r})"
        )
    features = None if state["features"] is None else RBFFeatures.from_state_dict(state["features"])
    if kind == "rbf":
        actor = GaussianActor(features, m=int(state["m"]), min_std=float(state["min_std"]))
    else:
        actor = AffineActor(
            state["reference"], state["low"], state["high"], features, min_std=float(state["min_std"])
        )
    actor.load_state_dict(state["actor"])
    return actor, features, state["metadata"]
