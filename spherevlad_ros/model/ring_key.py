"""The panorama's ring key and ring spectrum appended to a descriptor, as a model file and the trainer compute them.

The ring key is the panorama's mean over azimuth, one value per row: with the height signal, the mean height of
each range ring (Scan Context's ring key). The ring spectrum is the magnitude of the azimuthal harmonics 1..K of
coarse rings (the mean of adjacent rows): how a ring's height varies around the sensor. A column roll of the
panorama only turns the harmonics' phases, so both are the same for every roll and appending them keeps the
invariant network's exact roll invariance.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class RingSpectrum:
    """Append the magnitudes of azimuthal harmonics 1..`harmonics` of `rings` coarse rings, at `weight`."""

    weight: float = 1.0
    rings: int = 16
    harmonics: int = 8

    def __post_init__(self) -> None:
        if isinstance(self.weight, bool) or not isinstance(self.weight, (int, float)):
            raise ValueError(f"ring_spectrum weight must be a number, got {self.weight!r}")
        if not math.isfinite(self.weight) or self.weight <= 0.0:
            raise ValueError(f"ring_spectrum weight must be a finite number > 0, got {self.weight!r}")
        for key in ("rings", "harmonics"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ring_spectrum {key} must be a positive integer, got {value!r}")
        object.__setattr__(self, "weight", float(self.weight))

    @property
    def dim(self) -> int:
        """Values it appends."""
        return self.rings * self.harmonics

    def check(self, bandwidth: int) -> None:
        """ValueError unless the 2b x 2b panorama of `bandwidth` has whole coarse rings and these harmonics."""
        if (2 * bandwidth) % self.rings:
            raise ValueError(f"ring_spectrum rings must divide the panorama's {2 * bandwidth} rows, got {self.rings}")
        if self.harmonics > bandwidth:
            raise ValueError(f"ring_spectrum harmonics must be at most {bandwidth} (half the columns), got "
                             f"{self.harmonics}")  # fmt: skip

    def to_dict(self) -> dict:
        """Plain dict (for model file metadata)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, value: object) -> RingSpectrum:
        """From a metadata / recipe mapping {weight, rings, harmonics} (missing keys take the defaults)."""
        if not isinstance(value, dict) or set(value) - {"weight", "rings", "harmonics"}:
            raise ValueError(f"ring_spectrum should be a mapping of weight, rings and harmonics, got {value!r}")
        return cls(**value)


def ring_spectrum(panoramas: torch.Tensor, rings: int, harmonics: int) -> torch.Tensor:
    """Unit vectors [B, rings * harmonics]: |harmonic k| / W of each coarse ring of panoramas [B, 1, H, W]."""
    b, h, w = panoramas.size(0), panoramas.size(2), panoramas.size(3)
    coarse = panoramas.reshape(b, rings, h // rings, w).mean(2)
    angle = torch.outer(
        torch.arange(w, dtype=panoramas.dtype, device=panoramas.device),
        torch.arange(1, harmonics + 1, dtype=panoramas.dtype, device=panoramas.device),
    ) * (2.0 * math.pi / w)
    real = torch.matmul(coarse, torch.cos(angle))
    imag = torch.matmul(coarse, torch.sin(angle))
    spectrum = torch.sqrt(real * real + imag * imag).flatten(1) * (1.0 / w)
    return spectrum / torch.linalg.vector_norm(spectrum, 2.0, [1], True).clamp_min(1e-12)


def append_ring_features(
    descriptors: torch.Tensor,
    panoramas: torch.Tensor,
    key_weight: float,
    spectrum_weight: float = 0.0,
    rings: int = 16,
    harmonics: int = 8,
) -> torch.Tensor:
    """[d, w_k k, w_s s] / sqrt(1 + w_k^2 + w_s^2) for unit descriptors d [B, D] of panoramas [B, 1, H, W]: k the
    unit ring keys [B, H] (left out at w_k = 0), s the unit ring spectra [B, rings * harmonics] (at w_s = 0)."""
    parts = [descriptors]
    total = 1.0
    if key_weight > 0.0:
        ring = panoramas.mean(3).flatten(1)
        parts.append(ring / torch.linalg.vector_norm(ring, 2.0, [1], True).clamp_min(1e-12) * key_weight)
        total += key_weight * key_weight
    if spectrum_weight > 0.0:
        parts.append(ring_spectrum(panoramas, rings, harmonics) * spectrum_weight)
        total += spectrum_weight * spectrum_weight
    return torch.cat(parts, 1) * (1.0 / math.sqrt(total))
