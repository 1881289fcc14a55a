import sys
from pathlib import Path

import pytest
import torch

from dmil_deploy.envs import synthetic
from dmil_deploy.train.export import export_checkpoint
from dmil_deploy.train.trainer import Trainer

sys.path.insert(0, str(Path(__file__).parent))  # the test harness module

# Markers by module, so a subset can be run: `pytest -m "not sim"` (no simulator installed), `-m "not server"`.
# start a real dmil-server
SERVER = {"test_server", "test_safety", "test_sim_clients", "test_imports", "test_replies", "test_fleet"}
SIM = {"test_metaworld_pipeline", "test_robosuite_experts", "test_sim_clients", "test_safety"}  # step MuJoCo


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in SERVER:
            item.add_marker(pytest.mark.server)
        if module in SIM:
            item.add_marker(pytest.mark.sim)


@pytest.fixture(scope="session")
def synthetic_bundle(tmp_path_factory):
    """A factory of small trained bundles of the synthetic family: `synthetic_bundle(name, steps, demos, **cfg)`
    meta-trains on `demos` demonstrations per training task (one thread, seed 0) and exports it as bundle `name`.
    Each test file asks for the size its thresholds were set on; the same arguments give the same bundle."""
    built: dict[tuple, Path] = {}

    def build(name: str, steps: int, demos: int, **cfg) -> Path:
        key = (name, steps, demos, tuple(sorted(cfg.items())))
        if key not in built:
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            root = tmp_path_factory.mktemp(name)
            Trainer(
                synthetic.synthetic_config(steps=steps, seed=0, **cfg),
                synthetic.make_dataset(synthetic.train_tasks(), demos, seed=0),
                out_dir=root / "ckpt",
                extra={"env": "synthetic", "suite": "synthetic"},
                progress=False,
            ).train()
            torch.set_num_threads(threads)
            built[key] = export_checkpoint(root / "ckpt", root / name)
        return built[key]

    return build
