"""The checked-in generated gRPC code is what scripts/gen_proto.sh makes from proto/ today."""

from __future__ import annotations

import filecmp
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GENERATED = REPO / "services" / "proto_gen"


def test_checked_in_generated_code_is_up_to_date(tmp_path):
    subprocess.run(
        [str(REPO / "scripts" / "gen_proto.sh"), str(tmp_path)],
        check=True,
        env={"PYTHON": sys.executable, "PATH": "/usr/bin:/bin"},
    )
    fresh = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    checked_in = sorted(
        p.relative_to(GENERATED) for p in GENERATED.rglob("*") if p.is_file() and "__pycache__" not in p.parts
    )
    assert fresh == checked_in, "services/proto_gen/ lists other files than scripts/gen_proto.sh makes"
    stale = [str(p) for p in fresh if not filecmp.cmp(tmp_path / p, GENERATED / p, shallow=False)]
    assert not stale, f"stale generated code {stale}: run ./scripts/gen_proto.sh and commit the result"


def test_services_are_in_versioned_packages():
    from services.proto_gen.vloc.v1 import localization_pb2, stages_pb2

    assert set(localization_pb2.DESCRIPTOR.services_by_name) == {"Localization"}
    assert set(stages_pb2.DESCRIPTOR.services_by_name) == {"Descriptor", "Index", "Rerank", "Pose"}
    assert localization_pb2.DESCRIPTOR.package == stages_pb2.DESCRIPTOR.package == "vloc.v1"
    sequence = localization_pb2.DESCRIPTOR.services_by_name["Localization"].methods_by_name["LocalizeSequence"]
    assert sequence.client_streaming and sequence.server_streaming
