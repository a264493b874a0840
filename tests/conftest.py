import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration per video otherwise
# Ray (the scale-out tests): a single-machine cluster on the loopback address, and agents that may
# start slowly on a busy 2-core machine (Ray aborts the node when its agents miss the deadline).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")
os.environ.setdefault("RAY_AUTH_MODE", "disabled")  # the test cluster is loopback-only and lives minutes
