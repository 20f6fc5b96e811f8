"""``FeatureNovelty``: how far a camera policy's trunk features lie from those it was trained on.

MC dropout over the dense head measures how much the head's draws disagree about a frame. A
frame with something the perception has never seen can still give features on which every draw
agrees: the trunk maps the unfamiliar pixels somewhere the head was never trained, and nothing
in the head's dropout says so. The features themselves do: the training frames' features fill a
low-dimensional subspace of the trunk's output (a few dozen principal directions hold nearly all
of their variance), and a novel object pushes a frame's features out of it.

``FeatureNovelty`` keeps the training features' mean and leading principal directions and
scores a frame by the squared distance of its features from that subspace, in units of the
training frames' mean squared distance: about 1 on frames like the training ones, large on
frames unlike them. It is a deterministic (feature-density) estimate of epistemic uncertainty,
in the family of the residual and Mahalanobis scores of the out-of-distribution literature; the
policy reports it beside the Monte-Carlo moments (``MCPrediction.novelty``).
"""

import torch
from torch import nn


class FeatureNovelty(nn.Module):
    """Squared distance of features from the training features' principal subspace.

    Args:
        feature_dim: Width ``D`` of the features (a perception ensemble's members side by side).
        dims: Principal directions kept, ``1 <= dims < D``.
    """

    def __init__(self, feature_dim: int, dims: int) -> None:
        super().__init__()
        if not (isinstance(feature_dim, int) and feature_dim >= 2):
            raise ValueError(
                f"FeatureNovelty.feature_dim must be an integer >= 2, got {feature_dim!r}"
            )
        if not (isinstance(dims, int) and 1 <= dims < feature_dim):
            raise ValueError(
                f"FeatureNovelty.dims must be an integer in [1, {feature_dim - 1}], got {dims!r}"
            )
        self.feature_dim, self.dims = feature_dim, dims
        self.register_buffer("mean", torch.zeros(feature_dim))
        self.register_buffer("basis", torch.zeros(feature_dim, dims))
        self.register_buffer("scale", torch.ones(()))

    @classmethod
    def fit(cls, features: torch.Tensor, dims: int) -> "FeatureNovelty":
        """The novelty of training ``features`` ``(rows, D)``: their mean, their ``dims``
        leading principal directions (in float64) and their mean squared residual.

        Raises:
            ValueError: For a non-2-D, non-finite or too small ``features``.
        """
        if features.ndim != 2:
            raise ValueError(
                f"FeatureNovelty.fit needs features (rows, D), got {tuple(features.shape)}"
            )
        rows, width = features.shape
        novelty = cls(width, dims)
        if rows <= dims:
            raise ValueError(f"FeatureNovelty.fit needs more than dims={dims} rows, got {rows}")
        features = features.detach().to(torch.float64)
        if not torch.isfinite(features).all():
            raise ValueError("FeatureNovelty.fit: the features are not all finite")
        mean = features.mean(0)
        centred = features - mean
        _, vectors = torch.linalg.eigh(centred.T @ centred)  # ascending eigenvalues
        novelty.mean.copy_(mean)
        novelty.basis.copy_(vectors[:, -dims:].flip(1))
        residual = novelty.residual(features.to(novelty.mean.dtype))
        novelty.scale.copy_(residual.mean().clamp_min(torch.finfo(torch.float32).tiny))
        return novelty

    def residual(self, features: torch.Tensor) -> torch.Tensor:
        """The squared distance ``(batch,)`` of ``features`` ``(batch, D)`` from the subspace."""
        if features.ndim != 2 or features.shape[1] != self.feature_dim:
            raise ValueError(
                f"FeatureNovelty expects features (batch, {self.feature_dim}), "
                f"got {tuple(features.shape)}"
            )
        centred = features.to(self.mean.dtype) - self.mean
        return (centred - (centred @ self.basis) @ self.basis.T).square().sum(1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """The novelty ``(batch,)``: :meth:`residual` in units of the training mean."""
        return self.residual(features) / self.scale

    def model_config(self) -> dict:
        """Plain-type description (the buffers are in the state dict)."""
        return {"feature_dim": self.feature_dim, "dims": self.dims}
