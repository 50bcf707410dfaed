"""screen.py with C_feat refitted to the images' edges (`featguide_patch`, run before it was the default).
XFeat's map is at a quarter of the frame's resolution, so C_feat spills 10–20 px beyond a changed object
onto what surrounds it; the filter refits it, window by window, as an affine function of the two images'
colours. usage: screen_featguide.py OUT.json R E 'section.key=value,…' SCENE…"""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
from featguide_patch import install

R, E = int(sys.argv[2]), float(sys.argv[3])
if R > 0:
    install(R, E)
import screen  # noqa: E402
sys.argv = [sys.argv[0], sys.argv[1], sys.argv[4] + f",_fg=R{R}e{E}"] + sys.argv[5:]
_parse = screen.parse
screen.parse = lambda text: {k: v for k, v in _parse(text).items() if not k.startswith("_")}
screen.main()
