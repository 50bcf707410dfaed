"""Evaluation protocols (METHOD.md §2, §5, §6, §7) as library functions returning plain dicts:
`eval.detect` (the change-detection benchmark and `oscd detect`'s scene run),
`eval.pose` (the localisation benchmark with its pycolmap anchor) and `eval.update` (the
scene-update benchmark). The CLI only parses arguments and prints what these return."""
