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
    assert reasons["@x@y@32@T@@@@@@@@@@@.jpg"] == "'x' is not a number"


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
    (tmp_path / "map.csv").write_text("name,y\n")
    with pytest.raises(DatasetError, match=r"the header 'name,y' lacks column\(s\) \['lat', 'lon', 'path'\]"):
        read_csv(tmp_path / "map.csv")
    (tmp_path / "map.csv").write_text("file,latitude\n")  # the longer names are understood
    with pytest.raises(DatasetError, match=r"lacks column\(s\) \['lon'\]"):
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


def gps_photo(path: Path, gps: dict, size=(32, 32)) -> None:
    exif = Image.Exif()
    exif.get_ifd(0x8825).update(gps)
    Image.new("RGB", size).save(path, exif=exif)


PARIS = {1: "N", 2: (48.0, 53.0, 12.156), 3: "E", 4: (2.0, 20.0, 35.16)}


def test_a_folder_of_named_and_exif_photos_keeps_both(shared_data, tmp_path):
    """One VPR-named file among a phone's photos made the folder a VPR one, and every EXIF photo
    was skipped for its name (the map published with one image)."""
    named = next((shared_data / "landmarks" / "database").iterdir())
    (tmp_path / named.name).write_bytes(named.read_bytes())
    gps_photo(tmp_path / "IMG_0001.jpg", PARIS)
    Image.new("RGB", (32, 32)).save(tmp_path / "IMG_0002.jpg")  # neither
    ds = load_dataset(tmp_path)
    assert ds.source == "vpr-names+exif" and sorted(r.path for r in ds.records) == sorted(["IMG_0001.jpg", named.name])
    assert ds.records == sorted(ds.records, key=lambda r: r.path)  # ids in path order, whatever read them
    [problem] = ds.problems
    assert problem.file == "IMG_0002.jpg" and "its EXIF: no EXIF GPS" in problem.reason


def test_photos_vloc_cannot_read_and_hidden_folders_are_reported_not_passed_over(tmp_path):
    gps_photo(tmp_path / "IMG_0001.jpg", PARIS)
    (tmp_path / "IMG_0002.HEIC").write_bytes(b"\x00\x00\x00\x18ftypheic" + b"\x00" * 64)
    (tmp_path / ".thumbnails").mkdir()
    gps_photo(tmp_path / ".thumbnails" / "IMG_0001.jpg", PARIS)
    (tmp_path / "._IMG_0001.jpg").write_bytes(b"\x00\x05\x16\x07")  # macOS AppleDouble
    (tmp_path / "@eaDir").mkdir()
    gps_photo(tmp_path / "@eaDir" / "thumb.jpg", PARIS)
    ds = load_dataset(tmp_path)
    assert [r.path for r in ds.records] == ["IMG_0001.jpg"]
    reasons = {p.file: p.reason for p in ds.problems}
    assert reasons["IMG_0002.HEIC"] == "HEIC is not a format vloc reads: convert it to JPEG (or PNG, WebP)"
    [hidden] = [p for p in ds.problems if "hidden" in p.reason]
    assert hidden.file == "._IMG_0001.jpg, .thumbnails/, @eaDir/", hidden
    assert hidden.reason.startswith("3 hidden or system folders and files not read")
    (tmp_path / "IMG_0001.jpg").unlink()
    with pytest.raises(DatasetError, match=r"no images \(.*\) in it or its subfolders; not read: IMG_0002.HEIC: HEIC"):
        load_dataset(tmp_path)


@pytest.mark.parametrize(
    "gps, lat, lon",
    [
        ({1: "N", 2: 48.886710, 3: "E", 4: 2.343100}, 48.88671, 2.3431),  # degrees alone
        ({1: "N", 2: (48.0, 53.2026), 3: "E", 4: (2.0, 20.586)}, 48.88671, 2.3431),  # degrees, decimal minutes
        ({1: "s", 2: (33.0, 51.0, 0.0), 3: "e", 4: (151.0, 12.0, 0.0)}, -33.85, 151.2),  # lower case
        ({1: "S\x00", 2: (33.0, 51.0, 0.0), 3: "E\x00", 4: (151.0, 12.0, 0.0)}, -33.85, 151.2),  # NUL-padded
    ],
)
def test_gps_tags_as_cameras_and_tools_write_them(gps, lat, lon, tmp_path):
    gps_photo(tmp_path / "p.jpg", gps)
    [record] = load_dataset(tmp_path).records
    assert record.lat == pytest.approx(lat, abs=1e-5) and record.lon == pytest.approx(lon, abs=1e-5)


@pytest.mark.parametrize(
    "gps, says",
    [
        ({2: (48.0, 53.0, 12.0), 3: "E", 4: (2.0, 20.0, 35.0)}, "latitude has no N/S reference (None)"),
        ({1: "N", 2: (38.0, 75.0, 0.0), 3: "E", 4: (2.0, 20.0, 35.0)}, "minutes or seconds outside [0, 60)"),
        ({1: "N", 2: (48.0, 53.0, 12.0), 3: "E", 4: (2.0, 20.0, 35.0), 9: "V"}, "status is V (void)"),
        ({1: "N", 2: (0.0, 0.0, 0.0), 3: "E", 4: (0.0, 0.0, 0.0)}, "GPS 0, 0: what a camera without a fix writes"),
    ],
)
def test_gps_tags_that_place_no_photo_are_skipped_with_the_reason(gps, says, tmp_path):
    """Each was kept (north assumed, 75 minutes read as 1.25 degrees, a void fix, Null Island)."""
    gps_photo(tmp_path / "bad.jpg", gps)
    gps_photo(tmp_path / "good.jpg", PARIS)
    ds = load_dataset(tmp_path)
    assert [r.path for r in ds.records] == ["good.jpg"]
    assert ds.problems[0].file == "bad.jpg" and says in ds.problems[0].reason, ds.problems


def test_a_gps_tag_of_one_rational_or_an_empty_one_is_no_traceback(tmp_path):
    """Pillow hands a one-value tag over as a bare rational: 'IFDRational' object is not
    subscriptable stopped the build and `vloc eval`."""
    from PIL.TiffImagePlugin import IFDRational

    gps_photo(tmp_path / "one.jpg", {1: "N", 2: IFDRational(4888671, 100000), 3: "E", 4: IFDRational(23431, 10000)})
    gps_photo(tmp_path / "empty.jpg", {1: "N", 2: (IFDRational(0, 0),), 3: "E", 4: (2.0, 20.0, 35.0)})
    ds = load_dataset(tmp_path)
    assert [r.path for r in ds.records] == ["one.jpg"] and ds.records[0].lat == pytest.approx(48.88671)
    assert ds.problems[0].file == "empty.jpg" and "is empty or not degrees" in ds.problems[0].reason


def test_csvs_as_spreadsheets_write_them(tmp_path):
    for name in ("a.jpg", "café.jpg"):
        Image.new("RGB", (20, 20)).save(tmp_path / name)
    nfd = "cafe\u0301.jpg"  # how macOS spells the same name: 'e' and a combining accent
    # Excel's "CSV UTF-8": a byte-order mark, capitals and spaces in the header, CRLF
    (tmp_path / "bom.csv").write_bytes("\ufeffPath, Latitude ,Longitude\r\na.jpg,45.0,9.0\r\n".encode())
    assert [(r.path, r.lat) for r in read_csv(tmp_path / "bom.csv").records] == [("a.jpg", 45.0)]
    # a European spreadsheet: ';' between columns, ',' in decimals (refused with the reason)
    (tmp_path / "semi.csv").write_text(f"path;lat;lon\na.jpg;45.5;9.0\n{nfd};45,1;9,1\n")
    ds = read_csv(tmp_path / "semi.csv")
    assert [r.path for r in ds.records] == ["a.jpg"]
    assert ds.problems[0].reason == "'45,1' is not a number: write decimals with '.', not ','"
    (tmp_path / "nfd.csv").write_text(f"path,lat,lon\n{nfd},45.1,9.1\n")
    assert [r.path for r in read_csv(tmp_path / "nfd.csv").records] == ["café.jpg"]
    (tmp_path / "latin1.csv").write_bytes("path,lat,lon\nmünchen.jpg,48.1,11.6\n".encode("latin-1"))
    with pytest.raises(DatasetError, match=r"latin1.csv:2: not UTF-8 \(byte 0xfc\): save it as UTF-8"):
        read_csv(tmp_path / "latin1.csv")
