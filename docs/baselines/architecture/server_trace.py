"""The server path of the architecture baseline: a real dmil-server on loopback with the shipped ML10 bundle, ONE
`POST /adapt` (the first few-shot demonstration of drawer-open-v3 in the baseline's data), then Zenoh act queries
on 60 fixed observations; writes what came back (the adaptation report's losses, skill usage and demonstration
digest; per act reply the action's float32 bytes, the version and the skill) as JSON. compare.py compares two.

    .venv/bin/python docs/baselines/architecture/server_trace.py data/ML10-b20 OUT/server_trace.json
"""

from __future__ import annotations

import json
import secrets
import sys
import tempfile
from pathlib import Path

import numpy as np

from dmil_deploy.client import ActClient, open_session
from dmil_deploy.data.format import load_split
from server.launch import ServerProcess

ROOT = Path(__file__).resolve().parents[3]
TASK = "drawer-open-v3"
REPORT_KEYS = ("steps", "lr", "seed", "demos", "demo_steps", "high_loss_before", "high_loss_after",
               "low_loss_before", "low_loss_after", "skill_usage", "switch_rate", "demo_digest")  # fmt: skip


def trace(data: str) -> dict:
    demo = load_split(data, "fewshot", [TASK])[TASK][0]
    with tempfile.TemporaryDirectory() as state:
        bundle = str(ROOT / "bundles" / "metaworld-ml10")
        server = ServerProcess([bundle], Path(state) / "s", token=secrets.token_hex(16))
        try:
            result = server.wait_ready().client.adapt("arm-trace", [demo])
            session = open_session([server.zenoh_endpoint])
            client = ActClient(session, "arm-trace", timeout=2.0, reply_key=result["reply_key"])
            acts = []
            for obs in demo.observations[:60]:
                r = client.act(obs)
                assert r.fresh, r.reason
                acts.append({"action": np.asarray(r.action, "<f4").tobytes().hex(), "version": r.version,
                             "skill": r.skill})  # fmt: skip
            client.close()
            session.close()
        finally:
            server.stop()
    report = {k: result["report"][k] for k in REPORT_KEYS}
    return {"task": TASK, "version": result["version"], "report": report, "acts": acts}


if __name__ == "__main__":
    Path(sys.argv[2]).write_text(json.dumps(trace(sys.argv[1]), indent=1) + "\n")
