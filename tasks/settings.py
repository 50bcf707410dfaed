"""Settings of the campaign stages: the survey's and a round's presets, where a round's
frames come from, and the config hash each commit records (ARCHITECTURE.md, "Orchestration")."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping

from pydantic import BaseModel, Field

from oscd_core.change import ChangeConfig

STOP_MARKER = "DONE"


class SurveyConfig(BaseModel):
    """Presets of the reference-survey stages (each a preset name of its stage)."""

    sfm: str = Field("cpu", description="SfMConfig preset (ignored when a COLMAP model is given)")
    train: str | dict = Field("cpu", description="TrainConfig preset, or {'preset': name, **overrides}")
    pose: str = Field("cpu", description="PoseConfig preset of the pose index")


class RoundConfig(BaseModel):
    """Settings of an inspection round."""

    change: str | dict = Field("cpu", description="ChangeConfig preset, or {'preset': name, **overrides}")
    refine_steps: int | None = Field(None, description="post-refinement steps (None: the preset's)")
    batch_frames: int = Field(8, ge=1, description="frames per committed batch while the round runs")
    store_cues: bool = Field(True, description="store each frame's combined cue C (float16) for the report")


class FrameSource(BaseModel):
    """Where a round's frames come from: a folder, possibly still being filled.

    watch=False: the images in the folder now. watch=True: also frames that arrive until
    the `stop_marker` file appears, `count` frames were seen or `timeout` s pass without
    a new frame."""

    folder: str
    watch: bool = False
    stop_marker: str = STOP_MARKER
    count: int | None = Field(None, ge=1)
    timeout: float | None = Field(None, gt=0)
    gt_dir: str | None = Field(None, description="ground-truth masks (same basenames), for metrics")


def config_hash(*configs: BaseModel | Mapping | None) -> str:
    doc = [c.model_dump(mode="json") if isinstance(c, BaseModel) else c for c in configs]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def round_config_hash(config: "RoundConfig") -> str:
    """The hash of a round's settings with the change-detection config resolved (every
    effective value, not only the preset name and its overrides)."""
    return config_hash(config, change_config(config.change))


def change_config(preset: str | Mapping, keep_cues: bool = False):
    """A ChangeConfig from a preset name or {"preset": name, "section.key": value, ...}."""
    spec = {"preset": preset} if isinstance(preset, str) else dict(preset)
    return ChangeConfig.preset(spec.pop("preset", "cpu"), {**spec, "keep_cues": keep_cues})
