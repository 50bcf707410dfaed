"""The tests' tiny site and its distractor-only round (`../2026-12-26/scripts/tiny_distractors.py`) with
the refitted C_feat of `featguide_patch` (run before it was the default).
usage: tiny_featguide.py OUT.json R E 'section.key=value,…'…"""
import os, runpy, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from featguide_patch import install

install(int(sys.argv[2]), float(sys.argv[3]))
sys.argv = [sys.argv[0], sys.argv[1]] + sys.argv[4:]
runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts/tiny_distractors.py"),
               run_name="__main__")
