"""The thesis's state features (§4.3): a standard scaler, then a union of RBF random-feature samplers.

    z = (x − mean) / scale                                              (StandardScaler)
    φ_k(x) = √(2/D_k) · cos(z W_k + b_k),   k = 1..K                   (RBFSampler, gamma_k)
    φ(x) = [φ_1(x), ..., φ_K(x)]                                        (FeatureUnion), 400 features

with W_k ~ N(0, 2·gamma_k) (n, D_k) and b_k ~ U(0, 2π) (D_k,) the random Fourier features of the RBF kernel
exp(−gamma_k‖z − z'‖²) (Rahimi & Recht). scikit-learn fits the map once on given states (the caller samples
1000 states from the environment); the fitted scaler and sampler arrays are then copied into float64 tensors
and frozen, and the map is evaluated in torch, which is much faster than sklearn for small batches.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from safelearn.errors import ArgumentError

if TYPE_CHECKING:
    from sklearn.pipeline import Pipeline

DTYPE = torch.float64


class RBFFeatures:
    """Frozen feature map x (b, n) -> φ(x) (b, n_components), float64.

    Args:
        n_components: total number of random features, split as evenly as possible over the gammas (the
            first samplers get one more when it does not divide).
        gammas: RBF kernel parameters gamma_k of the samplers, each > 0.
        seed: seeds the samplers (one independent stream per sampler from numpy's SeedSequence).

    Attributes (after :meth:`fit`):
        pipeline_: the fitted scikit-learn Pipeline(StandardScaler, FeatureUnion) the tensors were copied
            from; None for a map restored by :meth:`from_state_dict`.
    """

    def __init__(
        self, n_components: int = 400, gammas: Sequence[float] = (5.0, 2.0, 1.0, 0.5), seed: int = 0
    ) -> None:
        gammas = tuple(float(g) for g in gammas)
        if not gammas or not all(np.isfinite(g) and g > 0 for g in gammas):
            raise ArgumentError(f"gammas must be a non-empty sequence of finite numbers > 0; got {gammas!r}")
        if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components < len(gammas):
            raise ArgumentError(
                f"n_components must be an int >= len(gammas)={len(gammas)}; got {n_components!r}"
            )
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ArgumentError(f"seed must be an int >= 0; got {seed!r}")
        self.n_components = n_components
        self.gammas = gammas
        self.seed = seed
        self.pipeline_: Pipeline | None = None
        self._mean: Tensor | None = None  # (n,)
        self._scale: Tensor | None = None  # (n,)
        self._W: Tensor | None = None  # (n, n_components)  [W_1 ... W_K]
        self._b: Tensor | None = None  # (n_components,)     [b_1 ... b_K]
        self._amplitude: Tensor | None = None  # (n_components,)  √(2/D_k) on the columns of sampler k

    @property
    def fitted(self) -> bool:
        return self._mean is not None

    @property
    def n(self) -> int:
        """State dimension the map was fitted on."""
        return int(self._fitted_mean().shape[0])

    @property
    def sizes(self) -> tuple[int, ...]:
        """D_k, the number of features of each sampler."""
        k = len(self.gammas)
        return tuple(self.n_components // k + (i < self.n_components % k) for i in range(k))

    def fit(self, states: Tensor | np.ndarray) -> RBFFeatures:
        """Fit the scaler and the samplers on states (N, n), N >= 2, once; the map is then frozen."""
        if self.fitted:
            raise RuntimeError("RBFFeatures is already fitted and frozen; build a new one to refit")
        X = np.asarray(torch.as_tensor(states, dtype=DTYPE).detach().cpu().numpy())
        if X.ndim != 2 or X.shape[0] < 2 or X.shape[1] < 1:
            raise ArgumentError(f"states must have shape (N >= 2, n >= 1); got {X.shape}")
        if not np.isfinite(X).all():
            raise ArgumentError("states must be finite; got NaN or inf")
        # scikit-learn loads here, not with the module: a run that builds no policy (and every error message
        # run.py prints before work starts) does not pay its ~1 s import
        from sklearn.kernel_approximation import RBFSampler
        from sklearn.pipeline import FeatureUnion, Pipeline
        from sklearn.preprocessing import StandardScaler

        seeds = np.random.SeedSequence(self.seed).generate_state(len(self.gammas))
        union = FeatureUnion(
            [
                (f"rbf{i}", RBFSampler(gamma=g, n_components=d, random_state=int(s)))
                for i, (g, d, s) in enumerate(zip(self.gammas, self.sizes, seeds, strict=True))
            ]
        )
        self.pipeline_ = Pipeline([("scaler", StandardScaler()), ("features", union)]).fit(X)
        scaler = self.pipeline_.named_steps["scaler"]
        samplers = [t for _, t in union.transformer_list]
        self._set(
            torch.as_tensor(scaler.mean_, dtype=DTYPE).clone(),
            torch.as_tensor(scaler.scale_, dtype=DTYPE).clone(),
            [torch.as_tensor(s.random_weights_, dtype=DTYPE).clone() for s in samplers],
            [torch.as_tensor(s.random_offset_, dtype=DTYPE).clone() for s in samplers],
        )
        return self

    def _set(self, mean: Tensor, scale: Tensor, weights: list[Tensor], offsets: list[Tensor]) -> None:
        """Store the fitted tensors and their concatenation over the samplers."""
        self._mean, self._scale = mean, scale
        self._W = torch.cat(weights, dim=1)
        self._b = torch.cat(offsets)
        self._amplitude = torch.cat(
            [torch.full((W.shape[1],), (2.0 / W.shape[1]) ** 0.5, dtype=DTYPE) for W in weights]
        )

    def __call__(self, x: Tensor) -> Tensor:
        """φ(x): (b, n) -> (b, n_components), float64 (differentiable in x, constant in the map)."""
        mean = self._fitted_mean()
        x = torch.as_tensor(x, dtype=DTYPE)
        if x.ndim != 2 or x.shape[1] != mean.shape[0] or x.shape[0] == 0:
            raise ArgumentError(f"x must have shape (batch >= 1, n={mean.shape[0]}); got {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise ArgumentError("x must be finite; got NaN or inf")
        z = (x - mean) / self._scale  # (b, n)
        return self._amplitude * torch.cos(z @ self._W + self._b)  # all samplers in one product

    def state_dict(self) -> dict[str, Any]:
        """The fitted map as tensors and plain values (torch.save-able, loadable with weights_only=True)."""
        mean = self._fitted_mean()
        return {
            "n_components": self.n_components,
            "gammas": list(self.gammas),
            "seed": self.seed,
            "mean": mean.clone(),
            "scale": self._scale.clone(),
            "weights": [W.clone() for W in torch.split(self._W, self.sizes, dim=1)],  # K x (n, D_k)
            "offsets": [b.clone() for b in torch.split(self._b, self.sizes)],  # K x (D_k,)
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> RBFFeatures:
        """Rebuild a fitted, frozen map from :meth:`state_dict` (no scikit-learn objects involved)."""
        missing = {"n_components", "gammas", "seed", "mean", "scale", "weights", "offsets"} - set(state)
        if missing:
            raise ArgumentError(f"state is missing the keys {sorted(missing)}")
        features = cls(int(state["n_components"]), state["gammas"], int(state["seed"]))
        mean = torch.as_tensor(state["mean"], dtype=DTYPE).clone()
        scale = torch.as_tensor(state["scale"], dtype=DTYPE).clone()
        weights = [torch.as_tensor(W, dtype=DTYPE).clone() for W in state["weights"]]
        offsets = [torch.as_tensor(b, dtype=DTYPE).clone() for b in state["offsets"]]
        n = mean.shape[0]
        shapes_ok = (
            mean.ndim == 1
            and scale.shape == (n,)
            and [tuple(W.shape) for W in weights] == [(n, d) for d in features.sizes]
            and [tuple(b.shape) for b in offsets] == [(d,) for d in features.sizes]
        )
        if not shapes_ok:
            raise ArgumentError(
                f"state tensors do not match n_components={features.n_components}, "
                f"gammas={features.gammas}: mean {tuple(mean.shape)}, scale {tuple(scale.shape)}, "
                f"weights {[tuple(W.shape) for W in weights]}, offsets {[tuple(b.shape) for b in offsets]}"
            )
        features._set(mean, scale, weights, offsets)
        return features

    def _fitted_mean(self) -> Tensor:
        if self._mean is None:
            raise RuntimeError("RBFFeatures is not fitted; call fit(states) first")
        return self._mean

    def __repr__(self) -> str:
        state = f"fitted on n={self.n}" if self.fitted else "not fitted"
        return (
            f"RBFFeatures(n_components={self.n_components}, gammas={self.gammas}, seed={self.seed}, {state})"
        )
