"""Real districts from OpenStreetMap: the bundled extract's parse, its projection, districts by seed, the splits,
bad input, and the pictures of `swarm world show`."""

from __future__ import annotations

import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from swarm.cli import main
from world import generate_city, load_scenario, make_env
from world.osm import bundled_path, district, load_buildings, parse_number, split_of_seed, tile_split, utm_crs


def test_the_bundled_extract_parses_with_its_height_rules_and_projection():
    buildings = load_buildings()
    assert len(buildings.rings) == 446
    assert buildings.rules() == {"height": 16, "levels": 138, "drawn": 292}
    assert buildings.crs == "EPSG:32635"  # UTM zone 35N: Helsinki lies at 24.9 E
    # UTM's scale factor keeps lengths within 0.1% inside a zone; measured on the extract's edges: 0.024%.
    assert 0 < buildings.scale_error < 1e-3
    ex, ey = buildings.extent_m
    assert 1000 < ex < 1070 and 1600 < ey < 1700
    assert all(r.min() >= -1e-6 for r in buildings.rings)


def test_tags_read_as_numbers_and_zones_by_longitude():
    assert parse_number("12.13 m") == pytest.approx(12.13)
    assert parse_number("18") == 18.0 and parse_number("3,5") == 3.5
    assert np.isnan(parse_number("tall")) and np.isnan(parse_number(None))
    assert utm_crs(24.94, 60.17) == "EPSG:32635" and utm_crs(-58.4, -34.6) == "EPSG:32721"


def test_heights_follow_the_rules_and_a_building_keeps_its_height_in_every_district():
    buildings = load_buildings()
    heights = buildings.heights(3.0, (9.0, 30.0))
    tagged = np.isfinite(buildings.height_tag)
    levels = ~tagged & np.isfinite(buildings.levels_tag)
    assert np.allclose(heights[tagged], buildings.height_tag[tagged])
    assert np.allclose(heights[levels], 3.0 * buildings.levels_tag[levels])
    drawn = ~tagged & ~levels
    assert np.all((heights[drawn] >= 9.0) & (heights[drawn] <= 30.0)) and heights[drawn].std() > 3.0
    assert np.array_equal(heights, load_buildings().heights(3.0, (9.0, 30.0)))


def test_the_same_seed_gives_the_same_district_and_seeds_give_other_ones():
    config = load_scenario("helsinki-held-out")
    a, b = district(config, 5), district(config, 5)
    assert a.origin == b.origin and a.target_zone == b.target_zone and a.ids == b.ids
    assert all(np.array_equal(x, y) for x, y in zip(a.rings, b.rings, strict=True))
    origins = {district(config, s).origin for s in range(8)}
    assert len(origins) == 8


def test_training_validation_and_held_out_districts_never_share_a_building_or_a_seed():
    config = load_scenario("helsinki-held-out")
    seen: dict[str, set[int]] = {"held-out": set(), "validation": set(), "training": set()}
    for seeds, split in ((range(0, 6), "held-out"), (range(500000, 500006), "validation"),
                         (range(1000, 1012), "training")):
        for seed in seeds:
            assert split_of_seed(seed) == split
            found = district(config, seed)
            assert found.split == split and tile_split(*found.tile) == split
            seen[split] |= set(found.ids)
    assert seen["held-out"] and seen["validation"] and seen["training"]
    assert not seen["held-out"] & seen["training"]
    assert not seen["held-out"] & seen["validation"]
    assert not seen["validation"] & seen["training"]
    # The shipped pools keep to their seed families.
    from world.pools import HELD_OUT, VALIDATION, is_training_pool, parse_city_seeds

    assert not is_training_pool(parse_city_seeds(load_scenario("helsinki-held-out").city_seeds))
    assert is_training_pool(parse_city_seeds(load_scenario("helsinki-wide").city_seeds))
    assert parse_city_seeds(load_scenario("helsinki-validation").city_seeds).overlaps(VALIDATION)
    assert not parse_city_seeds(load_scenario("helsinki-wide").city_seeds).overlaps(HELD_OUT)


def test_a_district_has_its_target_zone_in_free_space_and_starts_from_which_the_target_is_reached():
    from world.osm import lattice_reaches
    from world.prisms import distances_to_prisms

    env = make_env("helsinki-held-out")
    try:
        for seed in range(4):
            env.reset(seed=seed)
            city = env.city
            x0, y0, x1, y1 = city.target_zone
            zone = np.array([[x, y, 0.0] for x in np.linspace(x0, x1, 5) for y in np.linspace(y0, y1, 9)])
            assert distances_to_prisms(zone, city.prisms).min() > 1.9
            assert x0 >= 150.0 and x1 <= 196.0
            for start in env.positions:
                assert 3.0 <= start[0] <= 20.0
                assert distances_to_prisms(start[None], city.prisms)[0] > env.config.uav_radius_m
                assert lattice_reaches(env.config, city, start)
    finally:
        env.close()


def _osm_xml(path: Path, buildings: list[list[tuple[float, float]]], tags: str = "") -> Path:
    """A small OpenStreetMap XML file with one closed way tagged building per list of (lon, lat) corners."""
    nodes, ways, nid = [], [], 1
    for k, corners in enumerate(buildings):
        refs = []
        for lon, lat in corners:
            nodes.append(f'<node id="{nid}" version="1" lat="{lat:.7f}" lon="{lon:.7f}"/>')
            refs.append(nid)
            nid += 1
        refs.append(refs[0])
        nd = "".join(f'<nd ref="{r}"/>' for r in refs)
        ways.append(f'<way id="{k + 1}" version="1">{nd}<tag k="building" v="yes"/>{tags}</way>')
    path.write_text(textwrap.dedent(f"""\
        <?xml version="1.0" encoding="UTF-8"?>
        <osm version="0.6" generator="test">{"".join(nodes)}{"".join(ways)}</osm>
        """))
    return path


def _square(lon: float, lat: float, side_deg: float) -> list[tuple[float, float]]:
    return [(lon, lat), (lon + side_deg, lat), (lon + side_deg, lat + side_deg * 0.5), (lon, lat + side_deg * 0.5)]


def test_bad_input_gives_one_line_errors(tmp_path, capsys):
    def error(*args: str) -> str:
        assert main(["world", "show", "--scenario", "helsinki-held-out", "--out", str(tmp_path / "out"), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        return err

    assert "does not exist" in error("--osm", str(tmp_path / "missing.osm.pbf"))
    junk = tmp_path / "junk.osm.pbf"
    junk.write_bytes(b"\x00\x01 not a map at all" * 40)
    assert "is not an OpenStreetMap .osm.pbf file" in error("--osm", str(junk))
    # A map with four buildings far apart: every window has too few of them.
    sparse = _osm_xml(tmp_path / "sparse.osm", [_square(24.90 + 0.02 * i, 60.10 + 0.01 * j, 0.0004)
                                                 for i in range(2) for j in range(2)])
    message = error("--osm", str(sparse))
    assert "no district" in message or "does not fit" in message
    # A map paved with one tall building: no take-off strip is free.
    paved = _osm_xml(tmp_path / "paved.osm", [_square(24.90, 60.10, 0.03)] +
                     [_square(24.90 + 0.001 * i, 60.13, 0.0002) for i in range(6)], '<tag k="height" v="80"/>')
    message = error("--osm", str(paved))
    assert "no district" in message or "does not fit" in message
    # Fixed starts that a district's building covers.
    message = error("--city-seed", "5", "--osm", str(bundled_path()), "--scenario", "helsinki")
    assert message == ("swarm world: error: starts[0]=(8.0, 40.0, 10.0) touches a building or the city's edge in "
                       "city 5: move it or draw starts in a start_region")


def test_world_show_draws_a_real_district_and_list_names_it(tmp_path, capsys):
    assert main(["world", "show", "--scenario", "helsinki", "--out", str(tmp_path)]) == 0
    printed = [Path(p) for p in capsys.readouterr().out.split()]
    assert {p.name for p in printed} >= {"helsinki_map.png", "helsinki_views_x4.png"}
    view = cv2.imread(str(tmp_path / "helsinki_uav_0_view.png"))
    assert view.shape == (84, 84, 3) and view.std() > 5
    assert main(["world", "list", "--scenario", "helsinki-held-out", "--cities", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].startswith("city 0 ") and "held-out window" in lines[0]
    assert main(["world", "list"]) == 0
    assert any(line.startswith("helsinki ") for line in capsys.readouterr().out.splitlines())


def test_the_district_renders_every_building_in_its_own_colour():
    env = make_env("helsinki")
    try:
        env.reset(seed=0)
        frame = env.observe("uav_1")
        colours = {tuple(c) for c in frame.reshape(-1, 3)}
        assert len(colours) > 10
        city = generate_city(env.config)
        assert city.footprints and len(city.footprints) == city.n_buildings
    finally:
        env.close()
