"""Synthetic inspection sites with exact ground truth: oscd's own change-detection benchmark
and the demo's embedded site (issue 3; the PASLCD-like setting of METHOD.md §0).

Entry points: `generate_site(preset, seed, out, rounds)`, `dev_suite()`, `suite_sites(name)`
(the `dev` suite and the held-out `test` one), the presets in `PRESETS` (`tiny_*`, `bench_*`,
aliases `tiny`, `bench`); `inject_site(real_dir, seed, out)` injects the same solids into a real
capture (issue 12). See design.md.
"""

from .generate import (DEV_SUITE, GENERATOR_VERSION, SUITES, TEST_SUITE, cache_root, cached_site, check_suite,
                       dev_suite, generate_site, load_manifest, round_dirs, suite_sites, write_preview)
from .inject import InjectConfig, inject_site
from .presets import PRESETS, SynthConfig, get_preset, preset_names

__all__ = ["DEV_SUITE", "GENERATOR_VERSION", "PRESETS", "SUITES", "SynthConfig", "TEST_SUITE", "cache_root",
           "cached_site", "check_suite", "dev_suite", "generate_site", "get_preset", "InjectConfig", "inject_site",
           "load_manifest", "preset_names", "round_dirs", "suite_sites", "write_preview"]
