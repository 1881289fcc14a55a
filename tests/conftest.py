import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # the test harness module

# Markers by module, so a subset can be run: `pytest -m "not sim"` (no simulator installed), `-m "not server"`.
SERVER = {"test_server", "test_safety", "test_sim_clients", "test_imports"}  # start a real dmil-server
SIM = {"test_metaworld_pipeline", "test_robosuite_experts", "test_sim_clients", "test_safety"}  # step MuJoCo


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in SERVER:
            item.add_marker(pytest.mark.server)
        if module in SIM:
            item.add_marker(pytest.mark.sim)
