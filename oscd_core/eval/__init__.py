"""Evaluation protocols (METHOD.md §2, §6, §7) as library functions returning plain dicts:
`eval.detect` (the change-detection benchmark and `oscd detect`'s scene run) and
`eval.pose` (the localisation benchmark with its pycolmap anchor). The CLI only parses
arguments and prints what these return."""
