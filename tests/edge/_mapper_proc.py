"""A mapper process for tests/edge/test_roles.py: the test pipeline's f3/f4 behind edge.mapper.Mapper.

    python tests/edge/_mapper_proc.py zmq ENDPOINT OUTBOX.db
    python tests/edge/_mapper_proc.py ros2 DOMAIN:TOPIC OUTBOX.db
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from calib import load_rig  # noqa: E402
from edge.config import SplitSection  # noqa: E402
from edge.mapper import Mapper  # noqa: E402
from edge.obswire import make_receiver  # noqa: E402
from edge.outbox import Outbox  # noqa: E402
from tests.edge.test_pipeline import RIG_PATH, make_pipeline  # noqa: E402


def main(transport: str, address: str, db: str) -> int:
    if transport == "ros2":
        domain, _, topic = address.partition(":")
        split = SplitSection(transport="ros2", topic=topic, domain_id=int(domain))
    else:
        split = SplitSection(transport="zmq", endpoint=address)
    p, _, _ = make_pipeline(load_rig(RIG_PATH))
    receiver = make_receiver(split)
    with Outbox(db, jsonl_path=None) as ob:
        m = Mapper(receiver, p, ob, commit_interval_s=1e9)
        print("ready", flush=True)
        try:
            end = m.run(duration_s=120)
        finally:
            m.close()
    print(json.dumps({"end": end, **m.stats, **receiver.describe(), "f3": p.counts.f3}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:4]))
