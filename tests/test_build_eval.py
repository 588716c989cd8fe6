"""`vloc build` and `vloc eval` on the real fixtures, through the real CLI entry point."""

import json

import numpy as np
import pytest

from index_builder.cli import main
from index_builder.evaluate import evaluate
from services.common.mapstore import MapArtifact, current_version


def test_corridor_recall_with_the_default_model(corridor_map, shared_data, maps_dir, tmp_path):
    artifact = MapArtifact.open(maps_dir, "corridor")
    assert artifact.manifest.counts["images"] == 111 and artifact.manifest.descriptor.dim == 1280
    report = evaluate(artifact, shared_data / "corridor" / "queries", out_dir=tmp_path, progress=False)
    r = report["retrieval"]  # the server's answers (the cascade until retrieve)
    # measured 84.7 / 100 / 100 (docs/descriptor.md); off-the-shelf ImageNet features
    assert r["R@1"] >= 80 and r["R@5"] >= 97 and r["R@10"] >= 99
    assert report["queries"] == 111 and report["queries_without_positive"] == 0
    # no D&C on this map: the server searches the whole index, so the answers are its recall
    assert report["answer"]["retrieve_scope"] == {"exhaustive": 111} and report["answer"]["timeouts"] == 0
    assert report["diagnostics"] == {"exhaustive retrieval": r}
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["retrieval"] == r and len(saved["per_query"]) == 111
    first = saved["per_query"][0]
    assert first["stage"] == "retrieve" and first["status"] in ("ok", "low_confidence")
    assert len(first["image_ids"]) == 20 and first["location"]["lat"] == first["truth"]["lat"]
    png = (tmp_path / "eval.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 20_000


def test_landmarks_recall_across_four_zones(landmarks_map, shared_data, maps_dir):
    artifact = MapArtifact.open(maps_dir, "landmarks")
    assert artifact.manifest.frame["utm_zones"] == ["18S", "30U", "31U", "33T"]
    report = evaluate(artifact, shared_data / "landmarks" / "queries", progress=False)
    # 5 queries, one per landmark; measured R@1 40, R@5 80, R@10 80 (docs/descriptor.md)
    assert report["retrieval"]["R@5"] >= 80 and report["retrieval"]["R@20"] == 100


def test_retrieval_calibration_is_stored_and_sane(corridor_map):
    calibration = corridor_map.manifest.calibration["retrieve"]
    assert calibration["kind"] == "logistic" and calibration["features"] == ["margin"]
    assert calibration["weights"][0] >= 0  # a larger margin never lowers the confidence
    assert calibration["n"] == 200 and calibration["images"] == 111  # 200 draws of 111 frames


def test_cli_build_and_eval(shared_data, tmp_path, capsys):
    maps = tmp_path / "maps"
    assert (
        main(
            [
                "build",
                str(shared_data / "landmarks" / "database"),
                "--name",
                "lm",
                "--maps-dir",
                str(maps),
                "--resize",
                "shorter_side:256",
                "--index",
                "HNSW32",
                "--quiet",
            ]
        )
        == 0
    )
    assert "published lm/" in capsys.readouterr().out
    first = current_version(maps, "lm")
    assert (
        main(
            [
                "eval",
                str(shared_data / "landmarks" / "queries"),
                "--map",
                "lm",
                "--maps-dir",
                str(maps),
                "--out",
                str(tmp_path / "ev"),
                "--quiet",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "| answer     | until retrieve       |" in out and "| diagnostic | exhaustive retrieval |" in out
    assert "R@1" in out and (tmp_path / "ev" / "eval.png").is_file()
    # a second build with --no-publish leaves the served version alone
    assert (
        main(
            [
                "build",
                str(shared_data / "landmarks" / "database"),
                "--name",
                "lm",
                "--maps-dir",
                str(maps),
                "--resize",
                "shorter_side:256",
                "--no-publish",
                "--quiet",
            ]
        )
        == 0
    )
    assert current_version(maps, "lm") == first


def test_cli_errors_are_one_clear_line(shared_data, tmp_path, capsys):
    assert main(["build", str(tmp_path / "nowhere"), "--name", "x", "--maps-dir", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["build", str(shared_data / "toy_sf" / "database"), "--name", "x", "--maps-dir", str(tmp_path)]) == 2
    assert "none of its 17 images is geotagged" in capsys.readouterr().err
    assert (
        main(
            [
                "build",
                str(shared_data / "corridor" / "database"),
                "--name",
                "x",
                "--maps-dir",
                str(tmp_path),
                "--index",
                "NotAnIndex",
                "--quiet",
            ]
        )
        == 2
    )
    assert "invalid FAISS index factory string 'NotAnIndex'" in capsys.readouterr().err
    assert not (tmp_path / "x" / "CURRENT").exists()
    assert main(["eval", str(shared_data / "corridor" / "queries"), "--map", "nope", "--maps-dir", str(tmp_path)]) == 2
    assert "unknown map 'nope'" in capsys.readouterr().err


def test_compressed_index_with_rescore_matches_exact_top1(corridor_map, maps_dir):
    from services.index.store import FaissStore

    x = MapArtifact.open(maps_dir, "corridor").descriptors()
    exact = FaissStore.build(x, "Flat").search(x[:50], 5)
    compressed = FaissStore.build(x, "PQ16x4", rescore=50).search(x[:50], 5)
    assert np.array_equal(exact.ids[:, 0], compressed.ids[:, 0])
    assert np.allclose(exact.similarities, compressed.similarities, atol=1e-5)


def test_a_refine_schedule_the_machine_cannot_run_is_refused_before_the_build(
    shared_data, tmp_path, capsys, cpu_without_bf16
):
    """Refused in one line before any extraction: a bf16 schedule on a CPU without native bf16,
    an unknown schedule, and a schedule with no scene to refine over."""
    corridor = str(shared_data / "corridor" / "database")
    common = ["--name", "x", "--maps-dir", str(tmp_path), "--quiet"]
    scene = ["--scene", str(shared_data / "meshes" / "cow" / "cow.obj"), "--scene-geo", "45,7,0"]
    assert main(["build", corridor, *common, *scene, "--refine-preset", "cpu-bf16"]) == 2
    assert "bf16 features need a CPU that computes bf16 natively" in capsys.readouterr().err
    assert main(["build", corridor, *common, *scene, "--refine-preset", "fastest"]) == 2
    assert "unknown refinement preset 'fastest'" in capsys.readouterr().err
    assert main(["build", corridor, *common, "--refine-preset", "cpu-bf16"]) == 2
    assert "--refine-preset cpu-bf16 needs --scene" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_eval_refine_on_a_map_without_a_3d_model_names_both_ways_to_build_one(corridor_map, maps_dir, shared_data):
    """It named --scene only, though PnP refines on an --sfm reconstruction as well."""
    import pytest

    from services.common.errors import InvalidOption

    with pytest.raises(InvalidOption, match="build it with --scene .* or --sfm"):
        evaluate(MapArtifact.open(maps_dir, "corridor"), shared_data / "corridor" / "queries", refine=True)


def test_a_build_stopped_by_sigterm_removes_its_staging_and_publishes_nothing(shared_data, tmp_path):
    """``kill`` or a container stopping sends SIGTERM: the build died at once and left its
    staging directory (often gigabytes) behind until the next build of that map. Now it unwinds
    as from Ctrl-C: staging removed, nothing published, exit 128 + 15, saying so."""
    import signal
    import subprocess
    import sys
    import time

    build = subprocess.Popen(
        [sys.executable, "-m", "index_builder.cli", "build", str(shared_data / "corridor" / "database")]
        + ["--name", "stopped", "--maps-dir", str(tmp_path), "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not list((tmp_path / "stopped").glob(".staging-*")):
        assert build.poll() is None and time.monotonic() < deadline, "the build ended before it staged anything"
        time.sleep(0.05)
    build.send_signal(signal.SIGTERM)
    _, err = build.communicate(timeout=60)
    assert build.returncode == 128 + signal.SIGTERM, err
    assert "terminated: nothing was published" in err and "Traceback" not in err, err
    assert not (tmp_path / "stopped").exists()  # its staging and the map folder it made for it


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--version", "../../escape"], "map version '../../escape' must be 1-64 characters"),
        (["--version", ""], "map version '' must be"),
        (["--batch-size", "0"], "--batch-size 0: must be at least 1"),
        (["--rescore", "-5"], "--rescore -5: must be at least 0"),
        (["--top-cells", "0"], "--top-cells 0: must be 1 to 10000"),
        (["--rerank-k", "1000"], "--rerank-k 1000: must be 1 to 100, a request's own bounds"),
    ],
)
def test_build_refuses_bad_counts_and_versions_before_it_reads_an_image(flags, says, shared_data, tmp_path, capsys):
    """--version ../../escape published outside the maps directory; --batch-size 0 built as
    usual; --rerank-k 1000 stored a map default every request would exceed."""
    source = shared_data / "corridor" / "database"
    assert main(["build", str(source), "--name", "x", "--maps-dir", str(tmp_path / "maps"), *flags, "--quiet"]) == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "escape").exists() and not (tmp_path / "maps").exists()


def test_an_index_the_map_cannot_train_is_refused_before_extraction(shared_data, tmp_path, capsys, monkeypatch):
    """IVF4,PQ8 on a few images extracted them all, then FAISS refused to train (256 codebook
    entries from fewer points) with a traceback; the count is known before any extraction."""
    import index_builder.build as build

    def no_extraction(*args, **kwargs):
        raise AssertionError("extraction started")

    monkeypatch.setattr(build, "make_network", no_extraction)
    args = ["build", str(shared_data / "corridor" / "database"), "--name", "x", "--maps-dir", str(tmp_path)]
    assert main([*args, "--index", "IVF4,PQ8", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "index 'IVF4,PQ8' trains on at least 256 vectors and this map has 111 images" in err, err
    assert main([*args, "--index", "IVF256,Flat", "--quiet"]) == 2
    assert "at least 256 vectors" in capsys.readouterr().err
    assert main([*args, "--dnc", "--cell-lists", "PQ8", "--quiet"]) == 2
    assert (
        "PQ8 cell lists need at least 9,984 images to train their codebooks; this map has 111"
        in capsys.readouterr().err
    )


def test_unreadable_images_are_skipped_and_reported_before_extraction(tmp_path):
    """One damaged JPEG stopped a whole build when the extraction reached it; a header vloc
    cannot decode is now skipped with its reason at load, like a malformed name."""
    import io

    from PIL import Image

    from index_builder.build import without_unreadable_images
    from services.common.datasets import Dataset, ImageRecord
    from services.common.errors import DatasetError

    good, noisy, noisy_png = io.BytesIO(), io.BytesIO(), io.BytesIO()
    Image.new("RGB", (64, 48), (90, 120, 30)).save(good, format="JPEG")
    pixels = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(noisy, format="JPEG")
    Image.fromarray(pixels).save(noisy_png, format="PNG")
    files = {
        "good.jpg": good.getvalue(),
        "cut.jpg": good.getvalue()[:40],
        "text.jpg": b"not a photo",
        "tiny.jpg": _jpeg(8, 8),
        # an interrupted copy: the header whole, the pixel data cut at 60 %; it stopped a build
        # when the extraction reached it
        "copying.jpg": noisy.getvalue()[: len(noisy.getvalue()) * 6 // 10],
        "copying.png": noisy_png.getvalue()[: len(noisy_png.getvalue()) * 6 // 10],
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    records = [ImageRecord.from_latlon(name, 45.0, 9.0) for name in files]
    checked = without_unreadable_images(Dataset(root=tmp_path, records=records), progress=False)
    assert [r.path for r in checked.records] == ["good.jpg"]
    reasons = {p.file: p.reason for p in checked.problems}
    assert reasons.keys() == {"cut.jpg", "text.jpg", "tiny.jpg", "copying.jpg", "copying.png"}
    assert "the JPEG data is truncated or corrupt (image file is truncated" in reasons["copying.jpg"]
    assert "the PNG data is corrupt" in reasons["copying.png"]
    assert "header is corrupt" in reasons["cut.jpg"] and "not an image Pillow recognises" in reasons["text.jpg"]
    assert "at least 16x16" in reasons["tiny.jpg"]
    with pytest.raises(DatasetError, match="none of its 5 images can be read; the first, cut.jpg: "):
        without_unreadable_images(Dataset(root=tmp_path, records=records[1:]), progress=False)


def test_a_photo_listed_twice_at_one_place_is_kept_once_and_blank_frames_elsewhere_stay(tmp_path, caplog):
    """A folder copied into itself put every photo in the map twice: each its own nearest
    neighbour, a second 'view' that retrieval and the calibration's pseudo-queries find. The
    same bytes at another place (Nordland's first 17 frames are one blank frame, 10 m apart)
    are two places, kept with a warning."""
    from index_builder.build import without_copies
    from services.common.datasets import Dataset, ImageRecord

    photo, other = _jpeg(64, 48), _jpeg(48, 64)
    (tmp_path / "backup").mkdir()
    for name, data in {"a.jpg": photo, "backup/a.jpg": photo, "b.jpg": other, "far.jpg": photo}.items():
        (tmp_path / name).write_bytes(data)
    records = [
        ImageRecord.from_latlon("a.jpg", 45.0, 9.0),
        ImageRecord.from_latlon("b.jpg", 45.0, 9.0),
        ImageRecord.from_latlon("backup/a.jpg", 45.0, 9.0),
        ImageRecord.from_latlon("far.jpg", 45.0, 9.001),  # 79 m east
    ]
    with caplog.at_level("WARNING", logger="vloc.build"):
        checked = without_copies(Dataset(root=tmp_path, records=records))
    assert [r.path for r in checked.records] == ["a.jpg", "b.jpg", "far.jpg"]
    assert [str(p) for p in checked.problems] == [
        "backup/a.jpg: a copy of a.jpg (the same bytes at the same place): kept once"
    ]
    assert "the same bytes at different places: 1 images (e.g. far.jpg, as a.jpg): kept" in caplog.text


def _jpeg(width: int, height: int) -> bytes:
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (width, height)).save(buffer, format="JPEG")
    return buffer.getvalue()


def test_usage_errors_found_after_parsing_are_one_line_and_exit_2(tmp_path, capsys):
    """--prior with two numbers exited 1 without 'error:'; --out naming a file was a raw
    '[Errno 17] File exists' after the evaluation."""
    assert main(["localize", "photo.jpg", "--prior", "45,9"]) == 2
    assert capsys.readouterr().err == "error: --prior takes 3 comma-separated numbers, got '45,9'\n"
    (tmp_path / "a-file").write_text("x")
    assert (
        main(["eval", str(tmp_path), "--map", "m", "--maps-dir", str(tmp_path), "--out", str(tmp_path / "a-file")]) == 2
    )
    assert "--out " + str(tmp_path / "a-file") + " is a file; name a folder" in capsys.readouterr().err
