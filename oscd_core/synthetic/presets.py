"""Named presets of the synthetic inspection-site generator (issue 3; METHOD.md §0).

A `SynthConfig` fixes everything about a generated site except the seed: site type
(indoor room / outdoor yard), capture mode (forward-facing / 360°), image size, view
counts, how many changes a round holds and how strong the distractors are. Presets are
named `<size>_<site>_<mode>` (size: `tiny` for unit tests, `bench` for benchmarks);
`tiny` and `bench` alone are aliases of the indoor forward-facing variants.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from ..errors import InputError


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CaptureConfig(_Frozen):
    """Image size, intrinsics and view counts of the two captures."""

    width: int = 320
    height: int = 240
    hfov_deg: float = Field(62.0, description="horizontal field of view of every camera")
    n_reference: int = 60
    n_inference: int = 25
    supersample: int = Field(2, description="s×s rays per pixel for the colour images")
    n_reference_points: int = Field(20000, description="surface points written to sparse_gt/points3D.txt")
    large_texture: int = Field(1024, description="texture size (px) of floors, walls, ground and fences")


class ChangeConfig(_Frozen):
    """How many relevant changes a round holds and how visible they must be."""

    n_objects: tuple[int, int] = Field((13, 18), description="movable objects in the initial site (min, max)")
    n_changes: tuple[int, int] = Field((6, 12), description="relevant changes per round (min, max)")
    subtle_fraction: float = Field(0.3, description="share of changes made subtle (small object / close colour)")
    min_views: int = Field(3, description="inference views that must see each change")
    min_pixels: int = Field(40, description="full-resolution pixels a view must see of a change to count")
    visibility_scale: float = Field(0.25, description="resolution factor of the visibility check renders")
    max_tries: int = Field(40, description="candidate draws per change before giving up on it")


class DistractorConfig(_Frozen):
    """Nuisances of an inspection round that must NOT be flagged as change."""

    exposure: tuple[float, float] = (0.75, 1.3)
    white_balance: float = Field(0.08, description="max relative per-channel gain deviation")
    gamma: tuple[float, float] = (0.85, 1.15)
    per_view_exposure: float = Field(0.05, description="auto-exposure flicker, relative, per view")
    light_move: float = Field(1.5, description="indoor: light displacement (m); outdoor: sun shift ×20°")
    reference_noise: float = Field(0.004, description="sensor noise σ of the reference capture (of 1.0)")
    inference_noise: float = Field(0.012, description="sensor noise σ of the inference captures")


class SynthConfig(_Frozen):
    """Everything about a synthetic site except the seed."""

    name: str
    site: Literal["indoor", "outdoor"]
    mode: Literal["ff", "360"]
    capture: CaptureConfig = CaptureConfig()
    changes: ChangeConfig = ChangeConfig()
    distractors: DistractorConfig = DistractorConfig()


def _variants(size: str, capture: CaptureConfig, changes: ChangeConfig) -> dict[str, SynthConfig]:
    out = {}
    for site in ("indoor", "outdoor"):
        for mode in ("ff", "360"):
            name = f"{size}_{site}_{mode}"
            out[name] = SynthConfig(name=name, site=site, mode=mode, capture=capture, changes=changes)
    return out


PRESETS: dict[str, SynthConfig] = {
    # unit tests of every stage: seconds to generate, a handful of changes
    **_variants("tiny", CaptureConfig(width=160, height=120, n_reference=12, n_inference=6,
                                      n_reference_points=3000, large_texture=512),
                ChangeConfig(n_objects=(10, 12), n_changes=(4, 5), min_views=2, min_pixels=12,
                             visibility_scale=0.5)),
    # benchmarks (the `dev` suite): PASLCD-like capture at 320×240
    **_variants("bench", CaptureConfig(), ChangeConfig()),
}
ALIASES = {"tiny": "tiny_indoor_ff", "bench": "bench_indoor_ff"}


def preset_names() -> list[str]:
    return sorted(PRESETS) + sorted(ALIASES)


def get_preset(name: str | SynthConfig) -> SynthConfig:
    """Look up a preset by name (or pass a config through)."""
    if isinstance(name, SynthConfig):
        return name
    key = ALIASES.get(name, name)
    if key not in PRESETS:
        raise InputError(f"unknown synthetic preset {name!r}; choose one of: {', '.join(preset_names())}")
    return PRESETS[key]
