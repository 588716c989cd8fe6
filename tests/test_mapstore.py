import json
import os
import re

import numpy as np
import pytest

from services.common.datasets import ImageRecord
from services.common.errors import InvalidOption, MapFormatError, MapNotFound
from services.common.mapstore import ImageTable, MapArtifact, MapWriter, current_version, list_versions

FIELDS = dict(
    model={"name": "m", "config": {}},
    descriptor={"dim": 4, "raw_dim": 4, "preprocessing": {}},
    index={"factory": "Flat", "ntotal": 2},
    counts={"images": 2},
    frame={"type": "wgs84"},
    stages={"retrieve": {"available": True}},
)


def table() -> ImageTable:
    return ImageTable.from_records(
        [
            ImageRecord.from_latlon("a.jpg", 45.0, 9.0, heading=10.0),
            ImageRecord.from_latlon(
                "b.jpg",
                45.1,
                9.1,
                qvec=(1.0, 0.0, 0.0, 0.0),
                tvec=(1.0, 2.0, 3.0),
                camera={"model": "PINHOLE", "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]},
            ),
        ]
    )


def publish(maps_dir, version):
    with MapWriter(maps_dir, "city", version) as writer:
        writer.save_images(table())
        np.save(writer.dir / "descriptors.npy", np.eye(2, 4, dtype=np.float32))
        return writer.publish(FIELDS)


def test_publish_and_open_round_trip(tmp_path):
    publish(tmp_path, "v1")
    artifact = MapArtifact.open(tmp_path, "city")
    assert artifact.version == "v1" and len(artifact.images) == 2
    assert artifact.images.has_pose(1) and not artifact.images.has_pose(0)
    assert artifact.images.cameras[1]["params"] == [50.0, 50.0, 32.0, 24.0]
    assert artifact.images.heading[0] == 10.0
    assert set(artifact.manifest.files) == {"images.csv", "descriptors.npy"}


def test_new_version_switches_current_atomically(tmp_path):
    publish(tmp_path, "v1")
    publish(tmp_path, "v2")
    assert current_version(tmp_path, "city") == "v2"
    assert list_versions(tmp_path, "city") == ["v1", "v2"]


def test_failed_build_leaves_the_published_map_untouched(tmp_path):
    publish(tmp_path, "v1")
    with pytest.raises(RuntimeError):
        with MapWriter(tmp_path, "city", "v2") as writer:
            writer.save_images(table())
            raise RuntimeError("extraction crashed")
    assert current_version(tmp_path, "city") == "v1"
    assert sorted(p.name for p in (tmp_path / "city").iterdir()) == ["CURRENT", "v1"]


def test_corrupt_file_is_detected(tmp_path):
    publish(tmp_path, "v1")
    path = tmp_path / "city" / "v1" / "descriptors.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(MapFormatError, match="descriptors.npy does not match its checksum"):
        MapArtifact.open(tmp_path, "city")


def test_missing_file_is_detected(tmp_path):
    publish(tmp_path, "v1")
    (tmp_path / "city" / "v1" / "descriptors.npy").unlink()
    with pytest.raises(MapFormatError, match="incomplete: descriptors.npy is missing"):
        MapArtifact.open(tmp_path, "city")


def test_unsupported_format_version(tmp_path):
    publish(tmp_path, "v1")
    path = tmp_path / "city" / "v1" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["format_version"] = 99
    path.write_text(json.dumps(manifest))
    with pytest.raises(MapFormatError, match="v99 is not supported"):
        MapArtifact.open(tmp_path, "city")


def test_unknown_map_names_the_available_ones(tmp_path):
    publish(tmp_path, "v1")
    with pytest.raises(MapNotFound, match="unknown map 'town'; maps available: city"):
        MapArtifact.open(tmp_path, "town")
    with pytest.raises(MapNotFound):
        MapArtifact.open(tmp_path, "../etc")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MapNotFound, match="unknown map 'town'; no map is published yet$") as unknown:
        MapArtifact.open(empty, "town")
    # where the maps are is the operator's to know (the CLI prints it), not a client's
    assert str(empty) not in unknown.value.message
    assert f"maps directory {empty}; publish one with `vloc build FOLDER --name NAME" in unknown.value.operator_message


def test_a_version_is_one_folder_name_when_written_opened_or_pointed_at(tmp_path):
    """A version named ../../x wrote outside the maps directory, opening one read another map,
    and CURRENT naming one was followed there."""
    maps = tmp_path / "maps"
    publish(maps, "v1")
    for bad in ("../../escape", "..", "v1/../v1", ""):
        with pytest.raises(InvalidOption, match="must be 1-64 characters"):
            MapWriter(maps, "city", bad)
        with pytest.raises(InvalidOption, match="must be 1-64 characters"):
            MapArtifact.open(maps, "city", bad)
    with pytest.raises(MapNotFound):  # a name no map can have, beside a version
        MapArtifact.open(maps, "../maps/city", "v1")
    (maps / "city" / "CURRENT").write_text("../../escape\n")
    with pytest.raises(MapFormatError, match="which is not a version name"):
        MapArtifact.open(maps, "city")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]


def test_a_manifest_written_before_the_typed_sections_reads_unchanged():
    """A format-1 manifest as the builder wrote it before the sections were typed (string-keyed
    dicts, free-form reports inside them): every field reads as an attribute, nothing is lost."""
    from services.common.manifest import Manifest

    written = {
        "format": "vloc-map",
        "format_version": 1,
        "name": "town",
        "version": "v1",
        "created_at": "2026-12-13T19:47:25+00:00",
        "model": {
            "name": "effnet-lite0-gem",
            "config": {"level": "head", "p": 3.0},
            "weights": None,
            "weights_sha256": None,
        },
        "descriptor": {
            "dim": 1280,
            "raw_dim": 1280,
            "pca": None,
            "dtype": "float32",
            "normalised": True,
            "preprocessing": {"mode": "shorter_side", "size": 512, "width": None, "max_side": 1024},
        },
        "index": {"factory": "Flat", "metric": "inner_product", "ntotal": 48, "rescore": 0},
        "counts": {"images": 48, "skipped": 0, "zones": ["32T"]},
        "frame": {"type": "wgs84", "utm_zones": ["32T"]},
        "stages": {
            "classify": {"available": True},
            "retrieve": {"available": True},
            "rerank": {"available": True},
            "refine": {"available": True},
        },
        "calibration": {
            "retrieve": {
                "kind": "logistic",
                "features": ["margin"],
                "mean": [0.1],
                "std": [0.1],
                "weights": [1.0],
                "bias": 0.0,
                "radius_m": 25.0,
            }
        },
        "dnc": {
            "format": "vloc-dnc",
            "format_version": 2,
            "report": {"dropped_cells": 1},
            "default_top_n": 10,
            "cell_size_m": 20.0,
            "unreachable_images": 0,
            "restrict_retrieval": True,
            "restrict_basis": {"n": 10, "heldout_lr": 1.0, "reachable_fraction": 1.0, "min": 0.9},
        },
        "rerank": {"preset": "xfeat-mnn", "config": {"name": "xfeat-mnn"}, "default_k": 10, "store": {"images": 48}},
        "scene": {
            "file": "scene/town.obj",
            "up": [0.0, 0.0, 1.0],
            "posed_images": 48,
            "refine": {"preset": "cpu", "scale": 1.0},
            "geo": {"type": "enu", "lat": 45.0628, "lon": 7.6624, "height": 240.0},
        },
    }
    manifest = Manifest.model_validate(written)
    assert manifest.dnc.default_top_n == 10 and manifest.dnc.report == {"dropped_cells": 1}
    assert manifest.rerank.default_k == 10 and manifest.scene.refine.preset == "cpu"
    assert manifest.index.nprobe == 16 and manifest.retrieval_radius_m == 25.0  # a default where the file had none
    dumped = manifest.model_dump()
    for section in ("model", "descriptor", "calibration", "dnc", "rerank", "counts"):
        assert {k: v for k, v in dumped[section].items() if k in written[section]} == written[section], section


def test_a_corrupt_publish_is_refused_and_the_version_before_keeps_serving(tmp_path, caplog):
    from services.common.errors import MapFormatError
    from services.common.registry import MapRegistry

    publish(tmp_path, "v1")
    registry = MapRegistry(tmp_path)
    assert registry.get("city").version == "v1"
    publish(tmp_path, "v2")
    descriptors = tmp_path / "city" / "v2" / "descriptors.npy"
    descriptors.write_bytes(descriptors.read_bytes()[:-4] + b"\x00\x00\x80\x7f")  # same size, other bytes
    with caplog.at_level("ERROR", logger="vloc.maps"):
        assert registry.get("city").version == "v1"  # CURRENT says v2; v2 fails its checksum
        assert registry.get("city").version == "v1"
    refused = [r for r in caplog.records if "refused" in r.getMessage()]
    assert len(refused) == 1 and "still serving v1" in refused[0].getMessage()  # said once, not per request
    assert "does not match its checksum" in registry.refused()["city/v2"]
    with pytest.raises(MapFormatError, match="corrupt"):
        registry.get("city", "v2")  # asked for by name, the bad version is not silently replaced
    restarted = MapRegistry(tmp_path)  # a process started after the bad publish serves the newest good one
    assert restarted.get("city").version == "v1" and list(restarted.refused()) == ["city/v2"]
    (tmp_path / "city" / "v1" / "images.csv").unlink()
    with pytest.raises(MapFormatError):
        MapRegistry(tmp_path).get("city")  # with no version that opens, the error reaches the caller


def test_a_killed_builds_staging_is_removed_by_the_next_build_and_a_running_ones_kept(tmp_path, caplog):
    import subprocess
    import sys

    # a real process that has ended: its pid names a build that was killed before it could clean up
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(ended.stdout)
    map_dir = tmp_path / "city"
    killed = map_dir / f"{MapWriter.STAGING_PREFIX}v1-{dead_pid}"
    running = map_dir / f"{MapWriter.STAGING_PREFIX}v2-{os.getppid()}"  # the test runner's parent: alive
    for staging in (killed, running):
        (staging / "part").mkdir(parents=True)
        (staging / "part" / "descriptors.npy").write_bytes(b"x" * 1024)

    with caplog.at_level("WARNING", logger="vloc.maps"), MapWriter(tmp_path, "city") as writer:
        writer.save_images(table())
        writer.publish(FIELDS)

    assert not killed.exists()
    assert running.is_dir() and (running / "part" / "descriptors.npy").stat().st_size == 1024
    assert f"pid {dead_pid}" in caplog.text
    assert len(MapArtifact.open(tmp_path, "city").images) == 2  # the new version published beside them


def test_vloc_publish_lists_publishes_and_rolls_back(tmp_path, capsys):
    """A --no-publish build was then "unknown map" everywhere, with no command to publish it."""
    from index_builder.cli import main

    with MapWriter(tmp_path, "city", "v1") as writer:
        writer.save_images(table())
        writer.publish(FIELDS, make_current=False)
    with pytest.raises(
        MapNotFound, match=r"map 'city' has no published version; its versions: v1 .*vloc publish city v1"
    ):
        MapArtifact.open(tmp_path, "city")
    assert main(["publish", "city", "v1", "--maps-dir", str(tmp_path)]) == 0
    assert "published city/v1 (was none)" in capsys.readouterr().out
    publish(tmp_path, "v2")
    assert current_version(tmp_path, "city") == "v2"
    assert main(["publish", "city", "--maps-dir", str(tmp_path)]) == 0
    listed = capsys.readouterr().out.splitlines()
    # each version with what tells it from the others: when, how many images, which stages, its fit
    assert re.fullmatch(r"  v1  \d{4}-\d\d-\d\d \d\d:\d\d UTC, 2 images, retrieve; built", listed[0]), listed
    assert listed[1].startswith("* v2  ") and len(listed) == 2
    assert main(["publish", "city", "v1", "--maps-dir", str(tmp_path)]) == 0  # roll back
    assert MapArtifact.open(tmp_path, "city").version == "v1"
    assert main(["publish", "city", "v3", "--maps-dir", str(tmp_path)]) == 2
    assert "map 'city' has no version 'v3'; its versions: v1, v2" in capsys.readouterr().err
    assert main(["publish", "town", "--maps-dir", str(tmp_path)]) == 2
    assert "unknown map 'town'; maps available: city" in capsys.readouterr().err


def test_a_first_build_that_fails_leaves_no_empty_map_folder(tmp_path):
    with pytest.raises(RuntimeError):
        with MapWriter(tmp_path, "town", "v1"):
            raise RuntimeError("the build failed")
    assert list(tmp_path.iterdir()) == []
    publish(tmp_path, "v1")
    with pytest.raises(RuntimeError):
        with MapWriter(tmp_path, "city", "v2"):
            raise RuntimeError("the build failed")
    assert sorted(p.name for p in (tmp_path / "city").iterdir()) == ["CURRENT", "v1"]


def test_a_thumbnail_of_a_loaded_version_whose_files_were_moved_away_is_a_404_naming_it(tmp_path):
    """`mv maps/corridor/<CURRENT> away` while serving: the thumbnail route was a plain-text 500."""
    from services.common.mapstore import read_thumbnail

    with MapWriter(tmp_path, "city", "v1") as writer:
        writer.save_images(table())
        (writer.dir / "thumbnails.bin").write_bytes(b"ab")
        np.save(writer.dir / "thumbnails.idx.npy", np.array([0, 1, 2]))
        writer.publish(FIELDS)
    artifact = MapArtifact.open(tmp_path, "city")
    assert read_thumbnail(artifact, 1) == b"b"
    (tmp_path / "city" / "v1").rename(tmp_path / "v1-moved")
    with pytest.raises(MapNotFound, match=r"map city version v1 are gone \(thumbnails.idx.npy is missing\)") as gone:
        read_thumbnail(artifact, 1)
    assert gone.value.http_status == 404 and str(tmp_path) not in gone.value.message


def test_a_map_served_from_the_version_before_a_corrupt_publish_is_ready_and_says_so(tmp_path, caplog):
    """A same-size corrupt publish made /readyz 503 "no map can be served" (and the stages
    NOT_SERVING) while every request was answered from the version before it; after the file
    was repaired the version stayed refused until a restart."""
    import time

    from services.common.readiness import MapReadiness
    from services.common.registry import MapRegistry

    publish(tmp_path, "v1")
    registry, warmed = MapRegistry(tmp_path), []
    readiness = MapReadiness(
        registry, lambda name, version: warmed.append(version), ready_without_maps=False, check_s=3600
    )
    readiness.start()
    readiness.stop()
    assert readiness.report() == (True, {"status": "ready", "maps": ["city"]})
    publish(tmp_path, "v2")
    descriptors = tmp_path / "city" / "v2" / "descriptors.npy"
    original = descriptors.read_bytes()
    descriptors.write_bytes(original[:-4] + b"\x00\x00\x80\x7f")  # same size, other bytes
    with caplog.at_level("WARNING", logger="vloc.health"):
        readiness.check()
    ready, body = readiness.report()
    assert ready and body["maps"] == ["city"] and "unavailable" not in body, body
    assert body["refused"]["city"]["version"] == "v2" and body["refused"]["city"]["serving"] == "v1"
    assert "does not match its checksum" in body["refused"]["city"]["reason"]
    assert any("serving v1; its published version v2 is refused" in r.getMessage() for r in caplog.records)
    assert warmed == ["v1"]  # warmed up as served: the refused version is not asked for by name

    time.sleep(0.05)  # a repair seconds later, as a person makes it: a new mtime
    descriptors.write_bytes(original)
    readiness.check()
    assert readiness.report() == (True, {"status": "ready", "maps": ["city"]})
    assert warmed == ["v1", "v2"] and registry.get("city").version == "v2"


def test_not_ready_is_logged_with_its_reason(tmp_path, caplog):
    """The line said "no map can be served" when a stage service the gateway needs was down."""
    from services.common.readiness import MapReadiness
    from services.common.registry import MapRegistry

    publish(tmp_path, "v1")
    down = []
    readiness = MapReadiness(
        MapRegistry(tmp_path),
        lambda name, version: None,
        ready_without_maps=False,
        check_s=3600,
        dependencies=lambda: down[0] if down else None,
    )
    readiness.start()
    readiness.stop()
    down.append("the index service at 127.0.0.1:1 answers UNREACHABLE")
    with caplog.at_level("WARNING", logger="vloc.health"):
        readiness.check()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("now NOT ready")]
    assert lines == [
        "now NOT ready: a service this gateway needs is down: the index service at 127.0.0.1:1 answers UNREACHABLE"
    ]


def test_a_fault_loading_a_map_leaves_it_not_ready_and_is_retried_with_backoff(tmp_path):
    """Readiness now loads the map it checks (to learn the version served): a fault of vloc's
    while loading must leave the map not ready, like a failed warm-up, not end the check loop."""
    from services.common.readiness import MapReadiness
    from services.common.registry import MapRegistry

    publish(tmp_path, "v1")
    registry, now, loads = MapRegistry(tmp_path), [0.0], []

    def load(name, version=None):
        loads.append(now[0])
        raise RuntimeError("a bug")

    registry.get = load
    readiness = MapReadiness(registry, lambda n, v: None, ready_without_maps=False, check_s=3600, clock=lambda: now[0])
    readiness.start()
    readiness.stop()
    ready, body = readiness.report()
    assert not ready and body["unavailable"] == {"city": "loading failed: RuntimeError: a bug"}, body
    now[0] = 0.5
    readiness.check()  # within the first retry's second: not loaded again
    now[0] = 1.5
    readiness.check()
    assert loads == [0.0, 1.5]


def test_a_served_version_whose_folder_is_deleted_falls_back_and_readiness_agrees(tmp_path, caplog):
    """The published version's folder deleted while loaded: requests went on from the copy in
    memory while /readyz said 503, though the version before it could serve. Now the registry
    serves that one, readiness says so (ready, the deleted one under `refused`), and with no
    version left requests are a 404 and readiness not ready; a version put back serves again."""
    import shutil

    from services.common.readiness import MapReadiness
    from services.common.registry import MapRegistry

    publish(tmp_path, "v1")
    publish(tmp_path, "v2")
    registry = MapRegistry(tmp_path)
    readiness = MapReadiness(registry, lambda name, version: None, ready_without_maps=False, check_s=3600)
    readiness.start()
    readiness.stop()
    assert registry.get("city").version == "v2" and readiness.report() == (True, {"status": "ready", "maps": ["city"]})

    shutil.move(tmp_path / "city" / "v2", tmp_path / "v2-aside")  # deleted while served
    with caplog.at_level("ERROR", logger="vloc.maps"):
        assert registry.get("city").version == "v1"  # the next request, before any check runs
    assert "map city/v2 refused: the files of map city version v2 are gone" in caplog.text
    assert str(tmp_path / "city" / "v2") in caplog.text  # the log says where
    readiness.check()
    ready, body = readiness.report()
    assert ready and body["maps"] == ["city"] and "unavailable" not in body, body
    assert body["refused"]["city"]["version"] == "v2" and body["refused"]["city"]["serving"] == "v1", body
    assert "are gone" in body["refused"]["city"]["reason"] and str(tmp_path) not in json.dumps(body)
    with pytest.raises(MapNotFound):
        registry.get("city", "v2")  # asked for by name, it is gone, not served from memory

    shutil.rmtree(tmp_path / "city" / "v1")  # and the version before it
    with pytest.raises(MapNotFound) as gone:
        registry.get("city")
    assert gone.value.http_status == 404 and str(tmp_path) not in gone.value.message
    readiness.check()
    ready, body = readiness.report()
    assert not ready and "is missing" in body["unavailable"]["city"] and body["reason"] == "no map can be served"

    shutil.move(tmp_path / "v2-aside", tmp_path / "city" / "v2")  # put back: opened (and verified) again
    assert registry.get("city").version == "v2"
    readiness.check()
    assert readiness.report() == (True, {"status": "ready", "maps": ["city"]})


def test_a_served_version_readiness_finds_incomplete_is_not_served_either(tmp_path):
    """A file of the served version removed (its folder stays): readiness refuses it in the
    registry, and requests are answered from the version before it, as readiness says."""
    from services.common.readiness import MapReadiness
    from services.common.registry import MapRegistry

    publish(tmp_path, "v1")
    publish(tmp_path, "v2")
    registry = MapRegistry(tmp_path)
    readiness = MapReadiness(registry, lambda name, version: None, ready_without_maps=False, check_s=3600)
    readiness.start()
    readiness.stop()
    descriptors = tmp_path / "city" / "v2" / "descriptors.npy"
    kept = descriptors.read_bytes()
    descriptors.unlink()
    readiness.check()
    ready, body = readiness.report()
    assert ready and body["refused"]["city"] == {
        "version": "v2",
        "reason": "map city/v2 is incomplete: descriptors.npy is missing",
        "serving": "v1",
    }, body
    assert registry.get("city").version == "v1"
    descriptors.write_bytes(kept)
    assert registry.get("city").version == "v2"
