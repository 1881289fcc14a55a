import os
import sys
from pathlib import Path

# The suite's thread setting (server_harness.suite_threads checks it), before numpy or torch is loaded: both read
# OMP_NUM_THREADS when they load, and every process a test starts inherits it.
os.environ["OMP_NUM_THREADS"] = os.environ.get("DMIL_TEST_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))  # the test harness module

import pytest
import torch
from server_harness import SUITE_THREADS, ServerProcess
from serving import ML45, PANDA, tiny_demo

from dmil_deploy.algo.config import make_config
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import generic
from dmil_deploy.envs import synthetic
from dmil_deploy.train.export import export_checkpoint
from dmil_deploy.train.trainer import Trainer

torch.set_num_threads(SUITE_THREADS)


def pytest_report_header() -> str:
    return f"dmil-deploy suite: {SUITE_THREADS} thread(s) (DMIL_TEST_THREADS) in pytest, its processes and adaptation"


@pytest.fixture(scope="session")
def synthetic_bundle(tmp_path_factory):
    """A factory of small trained bundles of the synthetic family: `synthetic_bundle(name, steps, demos, **cfg)`
    meta-trains on `demos` demonstrations per training task (seed 0) and exports it as bundle `name`.
    Each test file asks for the size its thresholds were set on; the same arguments give the same bundle."""
    built: dict[tuple, Path] = {}

    def build(name: str, steps: int, demos: int, **cfg) -> Path:
        key = (name, steps, demos, tuple(sorted(cfg.items())))
        if key not in built:
            root = tmp_path_factory.mktemp(name)
            Trainer(
                synthetic.synthetic_config(steps=steps, seed=0, **cfg),
                synthetic.make_dataset(synthetic.train_tasks(), demos, seed=0),
                out_dir=root / "ckpt",
                extra={"env": "synthetic", "suite": "synthetic"},
                progress=False,
            ).train()
            built[key] = export_checkpoint(root / "ckpt", root / name)
        return built[key]

    return build


# ---------------------------------------------------------------------------------------------------- served bundles
# The servers and bundles of the server-safety tests (test_demo_poisoning, test_finite_actions, test_state_files,
# test_lifecycle_races, test_malformed_requests, test_request_limits): module-scoped, one per module that asks.


@pytest.fixture(scope="module")
def mw_demo():
    """One real Meta-world demonstration of door-unlock-v3 (an ML45 meta-test task), by the scripted expert."""
    from dmil_deploy.envs.registry import simulator
    from dmil_deploy.envs.rollout import expert_demos

    adapter = simulator("metaworld").make_adapter("door-unlock-v3")
    demos, _, _ = expert_demos(adapter, range(123, 124), 1, 0.1, 10)
    adapter.close()
    assert len(demos) == 1 and len(demos[0]) >= 50
    return demos[0]


@pytest.fixture(scope="module")
def mw_server(tmp_path_factory):
    state = tmp_path_factory.mktemp("safety-mw")
    srv = ServerProcess([ML45, PANDA], state / "s").wait_ready()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory) -> str:
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 20, "lr": 0.05})
    return str(initialised_bundle(tmp_path_factory.mktemp("tiny") / "tiny", cfg, generic(3, 2), obs_bound=1.0))


@pytest.fixture(scope="module")
def tiny_server(tiny_bundle, tmp_path_factory):
    state = tmp_path_factory.mktemp("safety-tiny") / "s"
    srv = ServerProcess([tiny_bundle], state, extra=["--max-body-mb", "1", "--body-timeout-s", "1"]).wait_ready()
    srv.client.adapt("bystander", [tiny_demo(9)])
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser():
    """A real headless Chromium (tests/page_browser.py), one per module; skipped (failed in CI) without one."""
    from page_browser import browser_or_skip

    driver = browser_or_skip()
    yield driver
    driver.quit()
