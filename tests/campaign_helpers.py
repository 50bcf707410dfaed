"""Shared, once-per-session setup of the campaign tests (test_flows, test_cli, test_report).

Prefect runs under `prefect_test_harness` with a temporary PREFECT_HOME, result storage
and database, telemetry off. The `tiny` synthetic site, its reference survey and one
completed inspection round are computed once per session and copied per test, so every
test gets its own store without training again.
"""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import sys
import tempfile
from contextlib import ExitStack
from pathlib import Path

_ROOT = Path(tempfile.mkdtemp(prefix="oscd-campaign-tests-"))
atexit.register(shutil.rmtree, _ROOT, True)
os.environ.setdefault("PREFECT_HOME", str(_ROOT / "prefect-home"))
os.environ.setdefault("PREFECT_LOCAL_STORAGE_PATH", str(_ROOT / "prefect-results"))
os.environ.setdefault("PREFECT_RESULTS_PERSIST_BY_DEFAULT", "true")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "240")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

SITE = "tiny-site"
# small but real settings: the `test` 3DGS schedule, the CPU change detector
TRAIN = {"preset": "test", "iterations": 150, "max_side": 96, "densify_from": 50, "densify_until": 120,
         "densify_every": 50, "max_gaussians": 5000}
CHANGE = {"preset": "cpu", "pose": {"min_inliers": 15}}
REFINE_STEPS = 50
# the scene update at the scale of the tiny site, for the tests of a round's plumbing (stages,
# commits, retries, schedules, S3): the `tiny` demo preset's update (flows/demo.py), ~5x
# faster than the default `cpu` preset; the update's own behaviour is tested at `cpu`
UPDATE = {"preset": "cpu", "max_new_points": 500, "selective_max_gaussians": 1500, "selective_iterations": 60,
          "global_iterations": 20}

_stack = ExitStack()
atexit.register(_stack.close)


@functools.cache
def prefect_harness() -> None:
    """Enter one Prefect test harness (temporary SQLite database) for the whole session."""
    from prefect.settings import (PREFECT_LOCAL_STORAGE_PATH, PREFECT_RESULTS_PERSIST_BY_DEFAULT,
                                  temporary_settings)
    from prefect.testing.utilities import prefect_test_harness

    _stack.enter_context(temporary_settings(updates={
        PREFECT_LOCAL_STORAGE_PATH: str(_ROOT / "prefect-results"), PREFECT_RESULTS_PERSIST_BY_DEFAULT: True}))
    _stack.enter_context(prefect_test_harness(server_startup_timeout=240))


@functools.cache
def tiny_site() -> Path:
    """The `tiny` synthetic site with 2 rounds (reference_scene/, round_001/, round_002/)."""
    from oscd_core.synthetic import generate_site

    return generate_site("tiny", 0, _ROOT / "tiny-site", rounds=2)


def round_dirs(k: int) -> tuple[Path, Path]:
    base = tiny_site() / f"round_{k:03d}"
    return base / "inference_scene" / "images", base / "gt_mask"


@functools.cache
def _surveyed_template() -> Path:
    prefect_harness()
    from flows.campaign import reference_survey

    store = _ROOT / "template-surveyed"
    ref = tiny_site() / "reference_scene"
    out = reference_survey(SITE, str(ref / "images"), str(store), colmap=str(ref / "sparse_gt"), train=TRAIN)
    (store / "survey.json").write_text(repr(out))
    return store


@functools.cache
def _round1_template() -> Path:
    src = _surveyed_template()
    store = _ROOT / "template-round1"
    shutil.copytree(src, store)
    from flows.campaign import inspection_round

    images, gt = round_dirs(1)
    inspection_round(SITE, str(images), str(store), gt=str(gt), change=CHANGE, refine_steps=REFINE_STEPS,
                     batch_frames=4)
    return store


def _copy(template: Path, dest: Path) -> Path:
    shutil.copytree(template, dest, ignore=shutil.ignore_patterns(".locks"))
    return dest


def surveyed_store(dest: Path) -> Path:
    """A store (copy) holding SITE with its reference survey and no rounds."""
    return _copy(_surveyed_template(), dest)


def round1_store(dest: Path) -> Path:
    """A store (copy) holding SITE with round 1 complete."""
    return _copy(_round1_template(), dest)


def fail_stage(monkeypatch, stage: str, key: str, message: str, fail) -> dict[str, int]:
    """Count the online-detection calls and the calls of `tasks.steps.<stage>`, which
    raises `message` (injected) on call n while `fail(n)`; returns the live counts
    {"detect": n, key: m}."""
    from tasks import steps

    calls = {"detect": 0, key: 0}
    real_detect, real_stage = steps.detect_round, getattr(steps, stage)

    def counting_detect(*a, **kw):
        calls["detect"] += 1
        return real_detect(*a, **kw)

    def failing_stage(*a, **kw):
        calls[key] += 1
        if fail(calls[key]):
            raise RuntimeError(f"{message} (injected)")
        return real_stage(*a, **kw)

    monkeypatch.setattr(steps, "detect_round", counting_detect)
    monkeypatch.setattr(steps, stage, failing_stage)
    return calls


def fail_refinement_once(monkeypatch) -> dict[str, int]:
    """Count the online-detection calls and make the first post-refinement fail (injected);
    returns the live counts {"detect": n, "refine": m}."""
    return fail_stage(monkeypatch, "refine_round", "refine", "post-refinement crashed", lambda n: n == 1)


def oscd(*args: str, capsys) -> tuple[int, str, str]:
    """Run `oscd ARGS` in this process (same Prefect harness); (exit code, stdout, stderr)."""
    from flows.cli import main

    argv = sys.argv
    sys.argv = ["oscd", *args]
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    out, err = capsys.readouterr()
    return code, out, err
