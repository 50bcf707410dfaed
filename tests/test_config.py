"""Presets that say what they do, one override function, and the device plumbing of every
`gpu` preset (checked up to the first CUDA call on a machine without CUDA)."""

import numpy as np
import pytest
import torch

from oscd_core.camera import Camera
from oscd_core.change import ChangeConfig
from oscd_core.config import apply_overrides, parse_assignments
from oscd_core.errors import InputError
from oscd_core.features import FeatureConfig, get_extractor
from oscd_core.pose import PoseConfig
from oscd_core.recon.sfm import SfMConfig
from oscd_core.recon.train import TrainConfig, train_reference, training_device

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present: the gpu presets run for real "
                             "(make gpu-check), the no-CUDA error path cannot be reached")


def test_presets_state_their_resolved_values():
    dump = ChangeConfig.preset("cpu").model_dump()
    assert dump["cues"]["pixel_quantile"] == 0.98 and dump["cues"]["pixel_floor"] == 0.3
    assert dump["cues"]["feature_floor"] == 7.0 and "device" not in dump and dump["render_backend"] == "numba"
    assert None not in dump["cues"].values()
    paper = ChangeConfig.preset("paper").cues
    assert (paper.pixel_cue, paper.feature_upsample, paper.pixel_quantile, paper.pixel_floor, paper.feature_floor) \
        == ("l1_dssim", 1.0, 1.0, 0.0, 0.0)
    assert ChangeConfig.preset("cpu") == ChangeConfig.preset("cpu", {})
    # masks and refinement: the paper's m > 0.5 after 3000 steps; ours blends the frame's cue, a budget per view
    pf, ours = ChangeConfig.preset("paper").fusion, ChangeConfig.preset("cpu").fusion
    assert (pf.mask_rule, pf.refinement_steps(4), pf.refinement_steps(25)) == ("fused", 3000, 3000)
    assert ours.mask_rule == "fused_cue" and ours.refinement_steps(4) == 4 * ours.refine_steps_per_view
    assert ours.offline_budget(4) == 4 * (ours.n_iter + ours.refine_steps_per_view) and pf.offline_budget(4) == 3000
    assert ChangeConfig.preset("gpu").fusion.model_dump(exclude={"path"}) == ours.model_dump(exclude={"path"})
    with pytest.raises(InputError, match="unknown change-detection preset"):
        ChangeConfig.preset("turbo")


def test_apply_overrides_is_validated():
    cfg = ChangeConfig.preset("cpu", {"cues.pixel_cue": "l1_dssim", "fusion": {"n_iter": "8"}, "max_side": "320"})
    assert cfg.cues.pixel_cue == "l1_dssim" and cfg.fusion.n_iter == 8 and cfg.max_side == 320
    assert apply_overrides(TrainConfig.preset("cpu"), {"iterations": "300"}).iterations == 300
    with pytest.raises(InputError, match="unknown setting 'cues.bogus'"):
        ChangeConfig.preset("cpu", {"cues.bogus": 1})
    with pytest.raises(InputError, match="max_side is a value, not a section"):
        ChangeConfig.preset("cpu", {"max_side.x": 1})
    with pytest.raises(InputError, match="invalid setting fusion.mask_rule"):
        ChangeConfig.preset("cpu", {"fusion.mask_rule": "vote"})
    # "none" unsets an optional setting, and is a bad value for one that may not be None
    from oscd_core.update import UpdateConfig

    assert UpdateConfig.preset("cpu").carve_photo is not None
    assert apply_overrides(UpdateConfig.preset("cpu"), {"carve_photo": "None"}).carve_photo is None
    with pytest.raises(InputError, match="invalid setting carve_samples"):
        apply_overrides(UpdateConfig.preset("cpu"), {"carve_samples": "none"})
    assert parse_assignments(["a.b=1", " c = x "]) == {"a.b": "1", "c": "x"}
    with pytest.raises(InputError, match="KEY=VALUE"):
        parse_assignments(["nokey"])


def test_every_gpu_preset_constructs_and_asks_for_cuda():
    change, train = ChangeConfig.preset("gpu"), TrainConfig.preset("gpu")
    assert change.cues.device == "cuda" and change.pose.features.device == "cuda" and change.max_side == 1008
    assert train.device == "cuda" and train.backend == "gsplat"
    assert SfMConfig.preset("gpu").use_gpu and PoseConfig.preset("gpu").features.device == "cuda"
    assert FeatureConfig.preset("gpu").device == "cuda"
    with pytest.raises(InputError, match="gsplat rasteriser runs on CUDA only"):
        training_device(train.model_copy(update={"device": "cpu"}))


@NO_CUDA
def test_gpu_presets_stop_before_the_first_cuda_call_without_cuda():
    cam = Camera(40.0, 40.0, 16.0, 12.0, 32, 24)
    with pytest.raises(InputError, match="CUDA is not available"):
        train_reference([np.zeros((24, 32, 3), np.float32)] * 2, [cam, cam], np.zeros((4, 3)), None,
                        TrainConfig.preset("gpu"))
    with pytest.raises(InputError, match="CUDA is not available"):
        get_extractor(FeatureConfig.preset("gpu"))


@NO_CUDA
def test_gpu_check_script_says_no_gpu_in_one_line():
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, str(repo / "scripts" / "gpu_check.py")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 1 and p.stderr.strip().splitlines() == [
        "gpu-check: no CUDA GPU is visible on this machine; nothing was checked"]
