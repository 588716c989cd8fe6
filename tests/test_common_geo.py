import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from services.common.geo import distances_m, format_metres, haversine_m, latlon_to_utm, utm_to_latlon
from services.common.georegistration import (
    ECEF_TANGENT,
    LEGACY_FLAT,
    WGS84_A,
    GeoRegistration,
    ecef_to_geodetic,
    geodetic_to_ecef,
)

lats = st.floats(min_value=-79.9, max_value=83.9, allow_nan=False)
lons = st.floats(min_value=-179.99, max_value=179.99, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(lats, lons)
@example(72.0, 7.0)  # Svalbard 31X, 4 deg from its meridian: 2.2 mm (a CI run found it)
@example(56.5, 3.01)  # Norway 32V, 6 deg from its meridian: 4.7 cm
def test_utm_round_trip_is_millimetric_in_regular_zones(lat, lon):
    # the series of the utm package lose accuracy away from the central meridian: ~0.8 mm at the
    # 3 deg edge of a regular zone, up to ~5 cm in the widened Norway (32V) and Svalbard (31X-37X)
    # zones, which reach 6 deg from it (measured on 20k random points). Both are far below the
    # 20 m cells and 25 m thresholds the distances feed.
    c = latlon_to_utm(lat, lon)
    lat2, lon2 = utm_to_latlon(c.east, c.north, c.zone, c.letter)
    from_meridian = abs((lon - (6 * c.zone - 183) + 180) % 360 - 180)
    assert haversine_m(lat, lon, lat2, lon2) < (2e-3 if from_meridian <= 3.0 + 1e-9 else 0.1)


@settings(max_examples=200, deadline=None)
@given(lats, lons, st.floats(min_value=-30, max_value=30), st.floats(min_value=-30, max_value=30))
def test_same_zone_utm_distance_agrees_with_great_circle(lat, lon, de, dn):
    a = latlon_to_utm(lat, lon)
    lat2, lon2 = utm_to_latlon(a.east + de, a.north + dn, a.zone, a.letter)
    assert abs(haversine_m(lat, lon, lat2, lon2) - math.hypot(de, dn)) < 0.05 * math.hypot(de, dn) + 0.01


def test_distance_across_a_zone_boundary_uses_the_great_circle():
    # two points 20 m apart either side of the 6 deg E boundary between zones 31 and 32
    west, east = latlon_to_utm(45.0, 5.99987), latlon_to_utm(45.0, 6.00013)
    assert (west.zone, east.zone) == (31, 32)
    d = distances_m(
        45.0,
        5.99987,
        west.east,
        west.north,
        west.zone,
        np.array([45.0]),
        np.array([6.00013]),
        np.array([east.east]),
        np.array([east.north]),
        np.array([east.zone]),
    )
    assert d[0] == pytest.approx(20.5, abs=0.5)
    # their raw UTM coordinates are hundreds of km apart: using them would be wrong
    assert math.hypot(west.east - east.east, west.north - east.north) > 100_000


def test_london_bridge_and_st_pauls_are_about_a_kilometre_apart():
    # coordinates of the landmarks fixture
    assert haversine_m(51.50788, -0.08773, 51.51381, -0.09845) == pytest.approx(1000, rel=0.1)


def test_out_of_range_latitude_is_refused():
    with pytest.raises(ValueError, match="outside the UTM range"):
        latlon_to_utm(85.0, 0.0)


def test_distances_are_printed_at_the_precision_they_have():
    # a refined pose states centimetres: "0.0 m" would say nothing
    assert [format_metres(v) for v in (0.0153, 0.994, 3.254, 42.44, float("inf"))] == [
        "1.5 cm",
        "99.4 cm",
        "3.25 m",
        "42.4 m",
        "unbounded",
    ]


def test_one_zone_number_either_side_of_the_equator_is_two_frames():
    """Two photos 22 m apart across the equator share zone 17; the southern northing carries a
    false origin of 10,000 km, so the planar distance of their UTM coordinates is wrong."""
    north, south = latlon_to_utm(0.0001, -78.5), latlon_to_utm(-0.0001, -78.5)
    assert north.zone == south.zone == 17
    d = distances_m(
        0.0001,
        -78.5,
        north.east,
        north.north,
        north.zone,
        np.array([0.0001, -0.0001]),
        np.array([-78.5, -78.5]),
        np.array([north.east, south.east]),
        np.array([north.north, south.north]),
        np.array([17, 17]),
    )
    assert d[0] == 0.0 and d[1] == pytest.approx(haversine_m(0.0001, -78.5, -0.0001, -78.5), abs=0.01)


def test_ecef_of_the_ellipsoids_defining_points():
    semi_minor = WGS84_A * math.sqrt(1 - 6.69437999014e-3)
    assert np.allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [WGS84_A, 0, 0], atol=1e-6)
    assert np.allclose(geodetic_to_ecef(0.0, 90.0, 10.0), [0, WGS84_A + 10, 0], atol=1e-6)
    assert np.allclose(geodetic_to_ecef(-90.0, 0.0, 0.0), [0, 0, -semi_minor], atol=1e-6)
    assert np.allclose(ecef_to_geodetic([[0, 0, semi_minor + 5]]), [[90.0, 0.0, 5.0]], atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-89.9, 89.9),
    st.floats(-180.0, 180.0),
    st.tuples(*(st.floats(-5000.0, 5000.0),) * 2, st.floats(-100.0, 100.0)),
)
def test_the_local_frame_round_trips_and_its_distances_are_the_earths(lat, lon, point):
    geo = GeoRegistration(lat, lon, 50.0)
    glat, glon, height = geo.to_latlon([point])[0]
    assert -180.0 <= glon <= 180.0
    assert np.allclose(geo.from_latlon(glat, glon, height)[0], point, atol=1e-6)
    # the great circle (a sphere: within 0.7 % of the ellipsoid's distances) between the anchor
    # and the point's foot on the ellipsoid
    ground = math.hypot(point[0], point[1])
    assert haversine_m(lat, lon, glat, glon) == pytest.approx(ground, rel=7e-3, abs=1e-3)


def test_a_map_across_the_antimeridian_stays_metric():
    """Taveuni (Fiji): the 180th meridian crosses it. A point 42.6 m east of an anchor 21 m west
    of the meridian has longitude -179.9998; the flat conversion made it 38,000 km west."""
    geo = GeoRegistration(-16.80, 179.9998, 0.0)
    east = geo.from_latlon(-16.80, -179.9998, 0.0)[0]
    assert east[0] == pytest.approx(haversine_m(-16.80, 179.9998, -16.80, -179.9998), rel=7e-3)
    assert abs(east[1]) < 0.01
    lat, lon, _ = geo.to_latlon([[50.0, 0.0, 0.0]])[0]
    assert -180.0 <= lon < -179.9 and latlon_to_utm(lat, lon).zone == 1


def test_a_map_geo_registered_before_the_exact_conversion_keeps_its_flat_one():
    """A geo section written before `conversion` was recorded: its database coordinates and SfM
    fit were made with the flat conversion, so it is read with it (1.1 m apart at 3 km)."""
    old = GeoRegistration.from_dict(
        {"lat": 45.0, "lon": 7.0, "height": 100.0, "axes": "x east, y north, z up (metres)"}
    )
    new = GeoRegistration.from_dict(GeoRegistration(45.0, 7.0, 100.0).to_dict())
    assert (old.conversion, new.conversion) == (LEGACY_FLAT, ECEF_TANGENT)
    lat, lon, height = old.to_latlon([[0.0, 1000.0, 5.0]])[0]
    assert height == 105.0 and 111_000 < 1000.0 / (lat - 45.0) < 111_300  # flat: no curvature
    assert np.allclose(old.from_latlon(lat, lon, height)[0], [0.0, 1000.0, 5.0], atol=1e-6)
    far = np.array([[3000.0, 0.0, 0.0]])
    apart = np.linalg.norm(new.from_latlon(*old.to_latlon(far)[0]) - far)
    assert 0.7 < apart < 1.5  # what the exact conversion corrects at 3 km
    with pytest.raises(ValueError, match="unknown geo conversion 'spherical'"):
        GeoRegistration.from_dict({"lat": 45.0, "lon": 7.0, "height": 0.0, "conversion": "spherical"})


@pytest.mark.parametrize("lat", [45.0, -33.9, 69.6])
def test_heading_and_geopose_rotation_are_north_at_the_camera_not_at_the_anchor(lat):
    """A camera 20 km east of the map's anchor looking along its own meridian: the scene frame's
    north is the anchor's, which turns from the camera's by the meridians' convergence (0.18 deg
    at 45 N here); its compass heading read 359.82 deg and its GeoPose was turned as much. The
    oracle: the target points 10 m along the camera's meridian and parallel."""
    from services.common.geometry import Pose, quat_to_matrix
    from services.common.georegistration import geo_pose

    geo = GeoRegistration(lat, 7.0, 0.0)
    camera_lat, camera_lon, _ = geo.to_latlon([[20_000.0, 0.0, 0.0]])[0]
    north_step = 10.0 / 111_000.0
    east_step = 10.0 / (111_000.0 * math.cos(math.radians(camera_lat)))
    eye = geo.from_latlon(camera_lat, camera_lon, 1.6)[0]
    for target, heading in (((camera_lat + north_step, camera_lon), 0.0), ((camera_lat, camera_lon + east_step), 90.0)):
        ahead = geo.from_latlon(*target, 1.6)[0]
        pose = Pose.look_at(eye, ahead, up=geo.from_latlon(camera_lat, camera_lon, 11.6)[0] - eye)
        block = geo_pose(geo.to_dict(), pose.qvec, pose.tvec)
        off = (block["heading_deg"] - heading + 180.0) % 360.0 - 180.0
        assert abs(off) <= 0.01, block["heading_deg"]  # 0.01: heading_deg's rounding
        forward_enu = quat_to_matrix(block["enu_quaternion_wxyz"]) @ [0.0, 0.0, 1.0]
        expected = [math.sin(math.radians(heading)), math.cos(math.radians(heading)), 0.0]
        assert np.allclose(forward_enu, expected, atol=2e-5), forward_enu
