from pathlib import Path

import pytest
from PIL import Image

from services.common.datasets import load_dataset, parse_vpr_name, read_csv, read_vpr_folder
from services.common.errors import DatasetError


def test_vpr_names_of_the_corridor(shared_data):
    ds = read_vpr_folder(shared_data / "corridor" / "database")
    assert len(ds) == 111 and not ds.problems
    first = next(r for r in ds.records if "frame000" in r.path)
    assert (first.east, first.north, first.zone, first.letter) == (500000.0, 5000000.0, 32, "T")
    assert first.lat == pytest.approx(45.15348) and first.note == "frame000"


def test_landmarks_span_four_utm_zones(shared_data):
    ds = load_dataset(shared_data / "landmarks" / "database")
    assert {r.zone for r in ds.records} == {18, 30, 31, 33}


def test_basename_is_parsed_not_the_path():
    r = parse_vpr_name("some@dir/@0500010.00@5000000.00@32@T@45.15348@9.00013@@@090@@@@@frame001@.jpg")
    assert r.east == 500010.0 and r.heading == 90.0


def test_utm_only_names_get_lat_lon():
    r = parse_vpr_name("@0500000.00@5000000.00@32@T@@@@@@@@@@@@.jpg")
    assert r.lat == pytest.approx(45.1535, abs=1e-3) and r.lon == pytest.approx(9.0, abs=1e-4)


def test_malformed_names_are_reported_and_the_rest_loads(tmp_path):
    good = "@0500000.00@5000000.00@32@T@45.15348@9.00000@@@@@@@@a@.jpg"
    for name in (good, "holiday.jpg", "@x@y@32@T@@@@@@@@@@@.jpg"):
        Image.new("RGB", (20, 20)).save(tmp_path / name)
    ds = read_vpr_folder(tmp_path)
    assert [r.note for r in ds.records] == ["a"]
    reasons = {p.file: p.reason for p in ds.problems}
    assert "expected '@'-separated fields" in reasons["holiday.jpg"]
    assert "could not convert" in reasons["@x@y@32@T@@@@@@@@@@@.jpg"]


def test_images_paths_listing_is_used_instead_of_globbing(tmp_path):
    folder = tmp_path / "database"
    (folder / "sub").mkdir(parents=True)
    name = "sub/@0500000.00@5000000.00@32@T@45.15348@9.00000@@@@@@@@listed@.jpg"
    Image.new("RGB", (20, 20)).save(folder / name)
    Image.new("RGB", (20, 20)).save(folder / "@0500010.00@5000000.00@32@T@45.15348@9.0001@@@@@@@@unlisted@.jpg")
    (tmp_path / "database_images_paths.txt").write_text(name + "\n")
    assert [r.note for r in read_vpr_folder(folder).records] == ["listed"]


def test_csv_with_a_bad_row(tmp_path):
    for name in ("a.jpg", "b.jpg", "c.jpg"):
        Image.new("RGB", (20, 20)).save(tmp_path / name)
    (tmp_path / "map.csv").write_text(
        "path,lat,lon,heading\na.jpg,45.0,9.0,90\nb.jpg,north,9.0,\nc.jpg,45.1,9.1,\ngone.jpg,45.2,9.2,\n"
    )
    ds = read_csv(tmp_path / "map.csv")
    assert [r.path for r in ds.records] == ["a.jpg", "c.jpg"] and ds.records[0].heading == 90.0
    assert ds.problems[0].file == "map.csv:3" and "north" in ds.problems[0].reason
    assert ds.problems[1].file == "map.csv:5" and "gone.jpg not found" in ds.problems[1].reason


def test_csv_without_the_required_columns(tmp_path):
    (tmp_path / "map.csv").write_text("file,latitude\n")
    with pytest.raises(DatasetError, match=r"lacks column\(s\) \['lat', 'lon', 'path'\]"):
        read_csv(tmp_path / "map.csv")


def test_exif_gps(tmp_path):
    exif = Image.Exif()
    gps = exif.get_ifd(0x8825)
    gps.update({1: "N", 2: (48.0, 53.0, 12.156), 3: "E", 4: (2.0, 20.0, 35.16)})
    Image.new("RGB", (32, 32)).save(tmp_path / "photo.jpg", exif=exif)
    Image.new("RGB", (32, 32)).save(tmp_path / "nogps.jpg")
    ds = load_dataset(tmp_path)
    assert ds.source == "exif" and len(ds) == 1
    assert ds.records[0].lat == pytest.approx(48.88671, abs=1e-5) and ds.records[0].lon == pytest.approx(
        2.34310, abs=1e-5
    )
    assert ds.problems[0].file == "nogps.jpg"


def test_a_folder_without_geotags_is_a_clear_error(shared_data, tmp_path):
    """It says how many images there are, the three ways vloc reads coordinates, and why the
    first image has none; a folder with no images says that instead."""
    with pytest.raises(DatasetError) as refused:
        load_dataset(shared_data / "toy_sf" / "database")
    message = str(refused.value)
    assert "none of its 17 images is geotagged" in message and "EXIF GPS" in message, message
    assert "CSV with columns path,lat,lon" in message and "The first, db1.jpg: expected '@'" in message, message
    (tmp_path / "notes.txt").write_text("not a photo")
    with pytest.raises(DatasetError, match=r"no images \(\.jpeg, \.jpg, \.png, \.webp\) in it or its subfolders"):
        load_dataset(tmp_path)


def test_a_written_csv_reads_back_the_same_records(tmp_path):
    """write_csv and read_csv share one spelling of the pose and camera columns: a posed image
    with its camera, and one with neither, come back exactly (floats to the last bit)."""
    from services.common.datasets import ImageRecord, write_csv

    for name in ("a.jpg", "b.jpg"):
        Image.new("RGB", (8, 8)).save(tmp_path / name)
    camera = {"model": "SIMPLE_RADIAL", "width": 640, "height": 480, "params": [512.25, 320.0, 240.0, -0.01]}
    posed = ImageRecord.from_latlon(
        "a.jpg", 45.06234109042449, 7.6621333694, heading=91.5, qvec=(0.5, 0.5, -0.5, 0.5), tvec=(1 / 3, 1.6, 51.0)
    )
    posed.camera = camera
    bare = ImageRecord.from_latlon("b.jpg", -33.8688, 151.2093)
    write_csv(tmp_path / "db.csv", [posed, bare])
    back = read_csv(tmp_path / "db.csv").records
    assert [(r.path, r.lat, r.lon, r.heading, r.qvec, r.tvec, r.camera) for r in back] == [
        ("a.jpg", posed.lat, posed.lon, 91.5, posed.qvec, posed.tvec, camera),
        ("b.jpg", -33.8688, 151.2093, None, None, None, None),
    ]


def test_a_dataset_with_nothing_usable_says_why_before_any_build(tmp_path):
    """A CSV whose rows were all skipped went on to a ZeroDivisionError in the calibration; a
    folder whose EXIF GPS was out of range was told it had none; a listing file's entries were
    never checked to exist (the build died on the first missing one, after extraction began);
    --image-root beside a folder was dropped without a word."""
    Image.new("RGB", (32, 32)).save(tmp_path / "a.jpg")
    (tmp_path / "rows.csv").write_text("path,lat,lon,heading\na.jpg,45.0,9.0,nan\na.jpg,45,north,\n")
    with pytest.raises(DatasetError, match=r"none of its 2 rows is usable; the first, rows.csv:2: .*'nan'"):
        load_dataset(tmp_path / "rows.csv")
    (tmp_path / "header.csv").write_text("path,lat,lon\n")
    with pytest.raises(DatasetError, match=r"none of its 0 rows is usable \(it has a header and no rows\)"):
        load_dataset(tmp_path / "header.csv")
    with pytest.raises(DatasetError, match=r"--image-root /x is where a CSV's paths start; .* is a folder"):
        load_dataset(tmp_path, Path("/x"))

    exif_dir = tmp_path / "exif"
    exif_dir.mkdir()
    exif = Image.Exif()
    exif.get_ifd(0x8825).update({1: "N", 2: (45.0, 0.0, 0.0), 3: "E", 4: (201.0, 0.0, 0.0)})
    Image.new("RGB", (32, 32)).save(exif_dir / "far.jpg", exif=exif)
    with pytest.raises(DatasetError) as refused:
        load_dataset(exif_dir)
    assert "its EXIF: " in str(refused.value) and "201" in str(refused.value).split("its EXIF: ")[1], refused.value

    frames = tmp_path / "frames"
    frames.mkdir()
    name = "@0500000.00@5000000.00@32@T@45.15342@9.00000@@@@@@@0000@frame000@.jpg"
    Image.new("RGB", (32, 32)).save(frames / name)
    (tmp_path / "frames_images_paths.txt").write_text(f"{name}\n{name.replace('000@.jpg', '001@.jpg')}\n")
    ds = load_dataset(frames)
    assert [r.path for r in ds.records] == [name] and len(ds.problems) == 1
    assert "listed in frames_images_paths.txt, but there is no such file" in ds.problems[0].reason


def test_symlinked_folders_are_followed_once_and_broken_links_reported(tmp_path):
    """A folder whose images sat behind a folder link was 'no images'; a broken link was
    neither loaded nor counted among the skipped."""
    real = tmp_path / "real"
    real.mkdir()
    name = "@0500000.00@5000000.00@32@T@45.15342@9.00000@@@@@@@0000@frame000@.jpg"
    Image.new("RGB", (32, 32)).save(real / name)
    top = tmp_path / "top"
    top.mkdir()
    (top / "linked").symlink_to(real, target_is_directory=True)
    (real / "loop").symlink_to(top, target_is_directory=True)  # top/linked/loop/linked/... ends
    (top / "gone.jpg").symlink_to(tmp_path / "nowhere.jpg")
    ds = load_dataset(top)
    assert [r.path for r in ds.records] == [f"linked/{name}"]
    assert [(p.file, p.reason) for p in ds.problems] == [("gone.jpg", "a broken link: it points to no file")]
