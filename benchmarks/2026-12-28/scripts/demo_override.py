"""`oscd demo` with one change override into OUT (e.g. fusion.online_mask_threshold 0.5, the online
threshold before session 28). usage: demo_override.py KEY VALUE OUT"""
import sys
from flows import demo
key, value, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
demo.DEMO_PRESETS["demo"]["change"] = {**demo.DEMO_PRESETS["demo"]["change"], key: value}
from flows.commands.campaign import prefect_env
print(demo.run_demo(out, prepare=prefect_env)["rounds"])
