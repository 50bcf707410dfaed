"""Screens of the object-level completion (`fusion.segment_fill`): one online round per scene (GT poses,
the `cpu` preset), its masks before completion, then per variant the online masks completed causally
(votes of frames 1..k) and the refined ones by all views.

    python fill_screen.py OUT.json MODE [fusion.KEY=VALUE ...] SCENE[:CACHE_ROOT] ...

MODE (the keys of the JSON files it wrote):
  link   one link, 2.0 / 2.5 / 3.0, no isolation check           -> fill_sweep.json   (L{link}/t{fill})
  pair   a segment at the short link inside one at the long one,
         before the size rule held for what is left              -> fill_sweep2.json  (L{a}in{b}/t{fill})
  cue    pair 1.5 in 3.0, votes only where the frame's cue C > c -> fill_sweep3.json  (C{c}/t{fill})
  final  the code's segments (`reference_segments` defaults)      -> fill_final.json   (L1.5in3.0/t{fill})
"""
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from common import online_round, scene_setup  # noqa: E402

from oscd_core.change.online import refine  # noqa: E402
from oscd_core.change.segments import SegmentVotes, complete, pixel_segments, reference_segments  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402


def scene_key(spec: str) -> str:
    scene = Path(spec.partition(":")[0])
    return scene.name if not scene.name.startswith("round_") else f"{scene.parent.name}/{scene.name}"


def each_scene(out: Path, specs):
    """(key, spec, rows) for each scene not yet in the JSON `out` (rows by scene), which is written after each."""
    rows = json.loads(out.read_text()) if out.exists() else {}
    for spec in specs:
        key = scene_key(spec)
        if key not in rows:
            yield key, spec, rows
            out.write_text(json.dumps(rows, indent=1))


def round_at(spec: str, overrides: dict | None = None):
    """(scene_setup dict, detector, online masks by frame) of one online round of SCENE[:CACHE_ROOT];
    `overrides`: settings of the `cpu` preset ({"fusion.n_iter": 4}, …)."""
    scene, _, root = spec.partition(":")
    su = scene_setup(Path(scene), Path(root) if root else None, overrides)
    det, online = online_round(su)
    return su, det, online


def each_round(out: Path, specs, overrides: dict | None = None):
    """(key, rows, scene_setup dict, detector, online masks) for each scene of `specs` not yet in the
    JSON `out` (`each_scene`), after one online round of it (`round_at`)."""
    for key, spec, rows in each_scene(out, specs):
        yield (key, rows, *round_at(spec, overrides))


def scene_round(spec: str, overrides: dict | None = None):
    """(scene_setup dict, state, online masks before completion, refined masks before completion);
    `overrides`: settings of the `cpu` preset ({"fusion.n_iter": 4}, …)."""
    su, det, _ = round_at(spec, overrides)
    st = det.state
    raw_on = st.kept_online_masks()
    refine(st, progress=None)
    return su, st, raw_on, st.refined_masks(whole_segments=False)


def completed(st, seg, raw_on, raw_ref, fill, strong=None):
    """(online masks completed causally, refined masks completed by all views) for segments `seg`;
    `strong`: per view, the pixels whose flag counts as a vote (default: every flagged pixel)."""
    names = [v.name for v in st.views]
    n = int(seg.max()) + 1
    labels = [pixel_segments(v, seg) for v in st.views]
    vote = (lambda name, m: m) if strong is None else (lambda name, m: m & strong[name])  # noqa: E731
    votes, on = SegmentVotes(n), {}
    for i, name in enumerate(names):
        votes.add(labels[i], vote(name, raw_on[name]))
        on[name] = complete(raw_on[name], labels[i], votes.whole(fill))
    votes = SegmentVotes(n)
    for i, name in enumerate(names):
        votes.add(labels[i], vote(name, raw_ref[name]))
    whole = votes.whole(fill)
    return on, {name: complete(raw_ref[name], labels[i], whole) for i, name in enumerate(names)}


def pair_segments(g, cams, fine_link, coarse_link):
    """Short-link segments inside long-link ones, as screened before the size rule held for what is left."""
    fine = reference_segments(g, cams, fine_link, None)
    coarse = reference_segments(g, cams, coarse_link, None)
    seg = np.where((fine >= 0) & (coarse >= 0), fine, -1)
    return np.where(seg >= 0, np.unique(seg, return_inverse=True)[1] - (seg.min() < 0), -1).astype(np.int32)


def variants(mode, su, st):
    """(key prefix, segments, strong-vote masks or None) of a MODE."""
    g, cams = su["ref"].gaussians, list(su["ref"].cameras.values())
    if mode == "link":
        return [(f"L{x}", reference_segments(g, cams, x, None), None) for x in (2.0, 2.5, 3.0)]
    if mode == "pair":
        return [(f"L{a}in{b}", pair_segments(g, cams, a, b), None)
                for a, b in ((1.5, 2.5), (1.5, 3.0), (2.0, 3.0), (1.5, 4.0))]
    if mode == "cue":
        seg = pair_segments(g, cams, 1.5, 3.0)
        return [(f"C{c}", seg, {v.name: v.cue.reshape(v.height, v.width).numpy() > c for v in st.views})
                for c in (0.0, 0.6, 0.9, 1.2)]
    if mode == "final":
        return [("L1.5in3.0", reference_segments(g, cams), None)]
    raise SystemExit(f"unknown MODE {mode!r}: link, pair, cue or final")


FILLS = {"link": (0.3, 0.35, 0.4, 0.45, 0.5, 0.6), "pair": (0.3, 0.35, 0.4, 0.45, 0.5),
         "cue": (0.2, 0.3, 0.4, 0.5), "final": (0.35, 0.4, 0.45, 0.5, 0.6)}


def main():
    out, mode = Path(sys.argv[1]), sys.argv[2]
    sets = [a for a in sys.argv[3:] if a.startswith("fusion.") and "=" in a]
    overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in sets)}
    for key, spec, rows in each_scene(out, sys.argv[3 + len(sets):]):
        t0 = time.time()
        su, st, raw_on, raw_ref = scene_round(spec, overrides)
        gt = su["gt"]
        row = {"base": {"online": scores(raw_on, gt)["f1"], "refined": scores(raw_ref, gt)["f1"]}}
        for prefix, seg, strong in variants(mode, su, st):
            for fill in FILLS[mode]:
                on, ref = completed(st, seg, raw_on, raw_ref, fill, strong)
                row[f"{prefix}/t{fill}"] = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
                                            "segments": int(seg.max()) + 1}
        row["seconds"] = time.time() - t0
        rows[key] = row
        print(key, " | ".join(f"{k} {v['online']:.4f}/{v['refined']:.4f}" for k, v in row.items()
                              if isinstance(v, dict)), flush=True)


if __name__ == "__main__":
    main()
