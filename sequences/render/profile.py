"""Render profiles: image degradations applied on top of the ideal render, to ask how results
depend on image quality (the clean profile is the renderer's original output, byte for byte).

Units: grey levels (0–255) for noise, a gain about mid-grey for contrast, seconds for the
exposure window (centred on the frame timestamp) over which motion blur integrates the
trajectory.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

MID_GREY = 128.0


@dataclass(frozen=True)
class RenderProfile:
    """How a rendered frame departs from the ideal image."""

    name: str
    noise_sigma: float = 1.0     # grey levels of per-pixel Gaussian sensor noise
    contrast: float = 1.0        # gain about MID_GREY before noise (texture strength)
    blur_subframes: int = 1      # radiance renders averaged over the exposure (odd: the middle
    exposure_s: float = 0.0      # one is at the frame timestamp); exposure window, seconds
    description: str = ""

    def __post_init__(self) -> None:
        if self.noise_sigma < 0:
            raise ValueError(f"render profile {self.name}: noise_sigma must be ≥ 0")
        if not 0 < self.contrast <= 1:
            raise ValueError(f"render profile {self.name}: contrast must be in (0, 1]")
        if self.blur_subframes < 1 or self.blur_subframes % 2 == 0:
            raise ValueError(f"render profile {self.name}: blur_subframes must be odd ≥ 1")
        if self.exposure_s < 0 or (self.blur_subframes > 1) != (self.exposure_s > 0):
            raise ValueError(f"render profile {self.name}: exposure_s > 0 exactly when "
                             "blur_subframes > 1")

    def subframe_offsets_s(self) -> list[float]:
        """Times (s, relative to the frame timestamp) of the blur subframes other than the
        middle one."""
        k = self.blur_subframes
        if k == 1:
            return []
        return [self.exposure_s * (i / (k - 1) - 0.5) for i in range(k) if i != k // 2]

    def folder_suffix(self) -> str:
        """'' for the clean profile (render folders keep their names), else '-<name>'."""
        return "" if self.name == CLEAN else f"-{self.name}"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


CLEAN = "clean"
PROFILES: dict[str, RenderProfile] = {p.name: p for p in (
    RenderProfile(CLEAN, description="the ideal render with 1 grey level of sensor noise"),
    RenderProfile("degraded", noise_sigma=3.0, contrast=0.5, blur_subframes=3,
                  exposure_s=0.010,
                  description="half the texture contrast, 3 grey levels of noise, motion "
                  "blur over a 10 ms exposure (3 subframes): closer to EuRoC's real images, "
                  "whose blur and low-contrast walls the clean render lacks"),
)}


def get_profile(name: str) -> RenderProfile:
    """The profile called `name` (ValueError listing the known ones otherwise)."""
    if name not in PROFILES:
        raise ValueError(f"unknown render profile {name!r} (known: {', '.join(PROFILES)})")
    return PROFILES[name]
