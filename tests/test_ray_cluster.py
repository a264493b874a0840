"""deform-eval with --executor=ray against a real `ray start --head` cluster on 127.0.0.1 (started
and stopped here): the same results as the local run, timings aside."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tests.eval_fixtures import make_tiny_checkpoint, shared_goal_set

from eval.evaluate import run_cli

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.xdist_group("ray")  # one Ray cluster at a time (make test runs 2 workers)
TIMINGS = {"plan_time_s", "wall_time_s"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    port = free_port()
    ray_bin = Path(sys.executable).with_name("ray")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    head = subprocess.Popen([str(ray_bin), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
                             f"--port={port}", "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        for _ in range(240):  # the head is up once its GCS port accepts connections
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert head.poll() is None, "ray start --head exited early"
            time.sleep(0.5)
        else:
            raise TimeoutError(f"ray start --head: nothing listens on {address} after 120 s")
        yield address
    finally:
        head.send_signal(signal.SIGINT)  # `ray start --block` then stops the processes it started
        try:  # 1-2 s alone; inside the full suite it has hung until killed (60 s, the earlier timeout)
            head.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)  # our own session: the head and what it started


def strip_timings(x):
    if isinstance(x, dict):
        return {k: strip_timings(v) for k, v in x.items() if k not in TIMINGS}
    if isinstance(x, list):
        return [strip_timings(v) for v in x]
    return x


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_eval_on_a_ray_cluster_gives_the_local_results(cluster, tmp_path, tmp_path_factory):
    import ray

    goals, _ = shared_goal_set(tmp_path_factory)
    ckpt = make_tiny_checkpoint(tmp_path / "run")
    common = [f"--policy.path={ckpt}", f"--goals.path={goals}", "--random.draws=1", "--plan.horizon=1",
              "--update_cards=false"]
    local = run_cli([*common, f"--output_dir={tmp_path / 'local'}"])
    on_ray = run_cli([*common, f"--output_dir={tmp_path / 'ray'}", "--executor=ray", f"--ray.address={cluster}"])
    assert not ray.is_initialized()  # deform-eval left the cluster it joined
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("local", "ray"))
    assert len(a["methods"]) == 4 and all(len(m["per_goal"]) == 2 for m in a["methods"].values())
    assert strip_timings(b) == strip_timings(a)
    assert strip_timings(on_ray["methods"]) == strip_timings(local["methods"])
