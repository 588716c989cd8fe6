"""The servers run without the build's dependencies: importing and starting the index service
and the distributed gateway loads no torch (training lives in services/index/dnc_train.py and
index_builder), and the gateway, which searches nothing itself, loads no FAISS.

Each check runs in a fresh interpreter (this test process has imported torch long ago). A
meta-path finder records, for every watched package, who imported it first: the module, line and
function that ran the import, and the chain of modules being imported at the time, so a failure
names the import to cut rather than just saying "torch is loaded"."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
BUILD_ONLY = ("torch", "cv2", "matplotlib")  # the builder's: training, image resizing, plots

# runs first in the child: records the first import of each watched package, then lets it happen
_GUARD = """
import json, sys

WATCHED = set(json.loads(sys.argv[1]))
_FIRST = {}

class _RecordFirstImport:
    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        if top in WATCHED and top not in _FIRST:
            frame, importer, chain = sys._getframe(1), None, []
            while frame is not None:
                module = frame.f_globals.get("__name__", "?")
                if not module.startswith(("importlib", "_frozen_importlib")):
                    if importer is None:
                        importer = f"{module}:{frame.f_lineno} in {frame.f_code.co_name}()"
                    if frame.f_code.co_name == "<module>" and module not in chain:
                        chain.append(module)
                frame = frame.f_back
            _FIRST[top] = {"imported_by": importer, "while_importing": chain}
        return None  # record only: the import proceeds and the code under test runs unchanged

sys.meta_path.insert(0, _RecordFirstImport())
"""

_REPORT = """
print("IMPORT-REPORT " + json.dumps({"loaded": sorted(m for m in WATCHED if m in sys.modules), "first": _FIRST,
                                     "notes": NOTES}))
"""


def run_guarded(body: str, watched: tuple[str, ...], tmp_path: Path) -> dict:
    """Run ``body`` in a fresh interpreter (repository root on the path, ``MAPS`` an empty maps
    directory, ``NOTES`` a dict it may fill); returns what was loaded and who imported it."""
    maps = tmp_path / "maps"
    maps.mkdir()
    code = _GUARD + f"MAPS = {str(maps)!r}\nNOTES = {{}}\n" + textwrap.dedent(body) + _REPORT
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
    }
    for key in [k for k in env if k.startswith("VLOC_")]:  # the child's Settings come from the body alone
        del env[key]
    proc = subprocess.run(
        [sys.executable, "-c", code, json.dumps(watched)],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert proc.returncode == 0, f"the child process failed:\n{proc.stdout}\n{proc.stderr}"
    line = next(line for line in proc.stdout.splitlines() if line.startswith("IMPORT-REPORT "))
    return json.loads(line.removeprefix("IMPORT-REPORT "))


def explain(report: dict, packages) -> str:
    return "; ".join(
        f"{p} imported by {report['first'][p]['imported_by']} while importing "
        f"{' <- '.join(report['first'][p]['while_importing'])}"
        for p in packages
        if p in report["first"]
    )


INDEX_SERVICE = """
import grpc
from services.common.grpc_service import GrpcServer, check_health
from services.common.jobs import preload_and_watch
from services.common.registry import MapRegistry
from services.index.grpc_service import SERVICE_NAME, IndexServicer
from services.index.service import IndexService
from services.proto_gen.vloc.v1 import stages_pb2, stages_pb2_grpc

# as services.index.grpc_service.serve() puts it together, on a port the OS picks
registry = MapRegistry(MAPS, True)
servicer = IndexServicer(IndexService(registry))
server = GrpcServer(0, [SERVICE_NAME], "127.0.0.1", 2)
stages_pb2_grpc.add_IndexServicer_to_server(servicer, server.server)
server.start()
try:
    preload_and_watch(registry, servicer.preload, None)
    server.set_serving()
    address = f"127.0.0.1:{server.port}"
    NOTES["health"] = check_health(address, 10.0, SERVICE_NAME)
    with grpc.insecure_channel(address) as channel:  # one request through the servicer
        try:
            stages_pb2_grpc.IndexStub(channel).Search(stages_pb2.SearchRequest(k=1), timeout=10)
            NOTES["search"] = "OK"
        except grpc.RpcError as exc:
            NOTES["search"] = exc.code().name
finally:
    server.stop(0)
"""


def test_the_index_service_starts_without_torch(tmp_path):
    report = run_guarded(INDEX_SERVICE, BUILD_ONLY, tmp_path)
    assert report["notes"]["health"] == "SERVING"
    assert report["notes"]["search"] not in ("OK", "UNAVAILABLE", "UNKNOWN", "INTERNAL"), report["notes"]
    assert not report["loaded"], f"the index service loaded {report['loaded']}: {explain(report, report['loaded'])}"


DISTRIBUTED_GATEWAY = """
from fastapi.testclient import TestClient
from services.common.config import Settings
from services.gateway.server import build_distributed_app

# nothing listens on these ports: building and starting the gateway must not need its stages
settings = Settings(descriptor_addr="127.0.0.1:9", index_addr="127.0.0.1:9", maps_dir=MAPS, redis_url=None)
app = build_distributed_app(settings)
with TestClient(app) as client:  # runs the app's startup and shutdown
    NOTES["healthz"] = client.get("/healthz").status_code
    NOTES["maps"] = client.get("/maps").status_code
"""


@pytest.fixture(scope="module")
def gateway_report(tmp_path_factory):
    return run_guarded(DISTRIBUTED_GATEWAY, (*BUILD_ONLY, "faiss"), tmp_path_factory.mktemp("gateway"))


def test_the_distributed_gateway_starts_without_torch(gateway_report):
    # before the stage contracts moved to services/contracts, services.gateway.cascade imported
    # services.pose.service (torch) and services.gateway.server the in-process stages (cv2, faiss)
    assert gateway_report["notes"] == {"healthz": 200, "maps": 200}
    loaded = [p for p in BUILD_ONLY if p in gateway_report["loaded"]]
    assert not loaded, f"the distributed gateway loaded {loaded}: {explain(gateway_report, loaded)}"


def test_the_distributed_gateway_loads_no_faiss(gateway_report):
    # it only forwards searches to the index service
    assert "faiss" not in gateway_report["loaded"], explain(gateway_report, ["faiss"])
