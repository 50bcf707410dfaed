"""What the stages show in the Prefect UI while they run (issue 15): the progress artifact
of the online stage. The flows add the round's table artifact and event (`flows.ops`)."""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from pathlib import Path

from oscd_core.io import list_images

log = logging.getLogger(__name__)


def artifact_key(site_id: str, what: str) -> str:
    """Artifact keys allow lowercase letters, digits and dashes only."""
    return re.sub(r"[^a-z0-9-]+", "-", f"oscd-{site_id}-{what}".lower()).strip("-")


def round_progress(site_id: str, round: int, source) -> Callable[[int], None]:
    """A progress artifact of the online stage, 0–100 % of the frames expected (`count`,
    else the images in the folder now; a watched folder grows, so it is capped at 100 %);
    returns `update(n_frames)`. Outside a Prefect run: a no-op."""
    from prefect.context import FlowRunContext, TaskRunContext

    if TaskRunContext.get() is None and FlowRunContext.get() is None:
        return lambda n: None
    from prefect.artifacts import create_progress_artifact, update_progress_artifact

    try:
        aid = create_progress_artifact(0.0, key=artifact_key(site_id, "progress"),
                                       description=f"site {site_id} round {round}: online detection")
    except Exception as exc:  # noqa: BLE001
        log.info("round %d: no progress artifact (%s)", round, exc)
        return lambda n: None

    expected = source.count or len(list_images(source.folder)) if Path(source.folder).is_dir() else source.count

    def update(n: int) -> None:
        total = max(expected or n, n)
        try:
            update_progress_artifact(aid, min(100.0, 100.0 * n / max(total, 1)),
                                     description=f"site {site_id} round {round}: {n} frame(s) processed")
        except Exception as exc:  # noqa: BLE001 - the UI must never stop a round
            log.debug("progress artifact update failed: %s", exc)

    return update
