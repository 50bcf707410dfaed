"""Test-wide settings: one torch thread per process; how pytest-xdist groups the tests.

The suite's tensors are small; with several processes on a 2-core machine (helpers,
Prefect's server, pycolmap), two OpenMP threads each spin against each other and made
the same test several times slower.
"""

import pytest
import torch

torch.set_num_threads(1)

#: the modules that run campaign flows under the session's Prefect harness (campaign_helpers)
CAMPAIGN = {"test_cli.py", "test_flows.py", "test_object_store.py", "test_ops.py", "test_report.py"}
#: tests of those modules that use none of it (their own processes and servers): any worker
OWN_PROCESSES = {"test_a_killed_rounds_site_slot_is_freed_on_the_ephemeral_server"}


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist with `--dist loadgroup` (`make test` on a machine with 2+ cores): a
    module's tests run on one worker (its module and session fixtures are built once), and the
    campaign modules all on the same one (one Prefect harness, one survey and one round-1
    template per session), except tests of theirs that start their own processes."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        name = item.path.name
        if item.originalname in OWN_PROCESSES:
            group = item.originalname
        else:
            group = "campaign" if name in CAMPAIGN else name
        item.add_marker(pytest.mark.xdist_group(group))
