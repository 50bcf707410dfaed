"""Online and refined F1 on GT poses (the `cpu` preset + overrides), pairwise on the same cues, and
the share of pixels flagged, per scene: one online round each, then the preset's refinement.
usage: screen.py OUT.json 'section.key=value,…' SCENE…  (results keyed by overrides and scene)"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores


def parse(text):
    def value(v):
        try:
            return int(v)
        except ValueError:
            try:
                return float(v)
            except ValueError:
                return v
    return {k: value(v) for k, v in (kv.split("=") for kv in text.split(",") if kv)}


def each_round(out, tag, scenes):
    """The resumable per-scene loop of a screen: for every scene not yet in OUT, its `scene_setup` with
    the `cpu` preset + the overrides of `tag` and one online round on GT poses. Yields (rows, key, su,
    detector, online masks); the caller sets rows[key] and calls `save`."""
    rows = json.loads(out.read_text()) if out.exists() else {}
    for scene in map(Path, scenes):
        key = f"{tag}|{scene.name}"
        if key in rows:
            continue
        su = scene_setup(scene)
        su["cfg"] = ChangeConfig.preset("cpu", parse(tag))
        det, on = online_round(su)
        yield rows, key, su, det, on


def save(out, rows, key):
    """Print one row and write every row to OUT."""
    print(key, " ".join(f"{k} {v:.4f}" for k, v in rows[key].items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))


def main():
    out, tag = Path(sys.argv[1]), sys.argv[2]
    for rows, key, su, det, on in each_round(out, tag, sys.argv[3:]):
        pw = {v.name: (v.cue.reshape(v.height, v.width) > su["cfg"].baselines.pairwise_threshold).numpy()
              for v in det.state.views}
        ref = refine(det.state, progress=None)
        gt = su["gt"]
        rows[key] = {"pairwise": scores(pw, gt)["f1"], "online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
                     "flagged_online": float(np.mean([m.mean() for m in on.values()])),
                     "flagged_refined": float(np.mean([m.mean() for m in ref.values()]))}
        save(out, rows, key)


if __name__ == "__main__":
    main()
