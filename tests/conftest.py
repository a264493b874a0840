import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration per video otherwise
# Ray (the scale-out tests): a single-machine cluster on the loopback address, and agents that may
# start slowly on a busy 2-core machine (Ray aborts the node when its agents miss the deadline).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")
os.environ.setdefault("RAY_AUTH_MODE", "disabled")  # the test cluster is loopback-only and lives minutes

# make test runs 2 pytest-xdist workers: each gets its share of the cores for torch (and the
# processes its tests start), instead of 2 x 2 spinning OpenMP threads on 2 cores.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _WORKERS)))

# The two groups that took longest (2026-12-17, 2 workers: ~13 and ~12 min of the 32 on a busy
# 2-core CPU) start first, so that the other modules fill in beside them instead of after them.
LONGEST_GROUPS = ("tests.test_planning_quality", "ray")


def pytest_configure(config):
    if _WORKERS > 1:
        import torch

        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's --dist loadgroup (make test), a module's tests stay in one worker, so
    its module-scoped fixtures (exports, trained checkpoints) are built once; a module that sets
    its own xdist_group (the Ray tests: one cluster at a time) joins that group instead."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    # stable: the order within each group stays
    items.sort(key=lambda item: item.get_closest_marker("xdist_group").args[0] not in LONGEST_GROUPS)
