import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))  # the test harness module

from server_harness import SUITE_THREADS

os.environ["OMP_NUM_THREADS"] = str(SUITE_THREADS)  # every process a test starts inherits it; torch reads it

import pytest
import torch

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
