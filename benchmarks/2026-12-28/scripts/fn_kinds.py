"""Recall per changed object (GT pixels inside its 3D boxes' image hulls), online and refined, and the combined
cue C at its missed pixels; GT poses, the cpu preset. usage: fn_kinds.py SCENE…"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import refined_round
from oscd_core.eval.campaign import box_hull
for scene in map(Path, sys.argv[1:]):
    r = refined_round(scene, record_cues=True)
    man = json.loads((scene / "manifest.json").read_text())
    changes = man["rounds"][0]["changes"]
    acc = {}
    for k, c in zip(r["names"], r["cues"]):
        g = r["gt"][k]; on = r["online"][k]; ref = r["refined"][k]; cam = r["poses"][k]
        if cam.width != g.shape[1]:
            cam = cam.resized(g.shape[1], g.shape[0])
        for ch in changes:
            h = np.zeros_like(g)
            for key in ("box_before", "box_after"):
                if ch.get(key):
                    h |= box_hull(cam, ch[key])
            gg = g & h
            key = f"{ch['kind']}{'/' + ch['params'].get('mode', '') if ch['kind'] == 'surface' else ''}{' subtle' if ch['subtle'] else ''} {ch['object_name']}"
            a = acc.setdefault(key, {"gt": 0, "on": 0, "ref": 0, "Cfn": []})
            a["gt"] += int(gg.sum()); a["on"] += int((gg & on).sum()); a["ref"] += int((gg & ref).sum())
            a["Cfn"].append(c["combined"][gg & ~ref])
    tot = sum(len(m.reshape(-1)) for m in r["gt"].values())
    print(scene.name)
    for key, a in sorted(acc.items(), key=lambda kv: -(kv[1]["gt"] - kv[1]["ref"])):
        cf = np.concatenate(a["Cfn"])
        if a["gt"] == 0: continue
        print(f"  {key:34s} gt {100*a['gt']/tot:.2f}% recall online {a['on']/a['gt']:.2f} refined {a['ref']/a['gt']:.2f} | C at misses median {np.median(cf) if len(cf) else 0:.2f} p90 {np.percentile(cf, 90) if len(cf) else 0:.2f}")
