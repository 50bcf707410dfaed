"""`round_recall.py` with the detector's object segments computed by a variant of `seg_variants.py`
(gen, opacity:T, core:N).

    python rr_seg.py MODE STORE SITE_DIR K stored|survey [SECTION.KEY=VALUE ...]
"""
import os
import runpy
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import oscd_core.change.segments as S  # noqa: E402
from seg_variants import segments  # noqa: E402
from storage import CampaignStore  # noqa: E402

mode, store = sys.argv[1], sys.argv[2]
survey_ids = CampaignStore(store).site("bench-site").reference_splat(round=0).ids.numpy()
code = S.reference_segments
S.reference_segments = lambda g, cams, *a, **k: segments(mode, g, cams, code, survey_ids)
sys.argv = ["round_recall.py"] + sys.argv[2:]
runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "round_recall.py"), run_name="__main__")
