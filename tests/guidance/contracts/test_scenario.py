"""Scenario files: the shipped ones load, placements generate, errors name file and key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from guidance.contracts.scenario import (
    DEFAULT_SCENARIO,
    ScenarioError,
    list_scenarios,
    load_scenario,
)
from guidance.offline.motion import build_trajectory

SHIPPED = ["paper-4.1", "paper-4.2a", "paper-4.2b", "crossing", "swarm-50", "swarm-200"]

MINIMAL = """
[scenario]
name = "t"
[run]
duration_s = 1.0
[swarm]
placement = { kind = "list", positions = [[0.0, 0.0], [1.0, 0.0]] }
[target]
kind = "linear"
start = [5.0, 0.0]
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_scenarios_load() -> None:
    assert set(SHIPPED) <= set(list_scenarios())
    assert DEFAULT_SCENARIO in SHIPPED
    for name in list_scenarios():
        sc = load_scenario(name)
        q = sc.initial_positions()
        assert q.shape == (sc.count, 2) and np.all(np.isfinite(q))
        assert sc.prefix == f"swarm/{sc.name}"


def test_paper_scenarios_are_as_in_guidance_law_md() -> None:
    s41, s42a, s42b = (load_scenario(n) for n in ("paper-4.1", "paper-4.2a", "paper-4.2b"))
    for sc in (s41, s42a, s42b):
        np.testing.assert_array_equal(sc.initial_positions(), [[0, 0], [0.2792, -0.25], [0.2666, 0.25]])
        p = sc.law_params
        assert (p.xi1, p.xi2, p.rho0, p.q_d, p.r) == (2.0, 1.0, 0.3, 0.5, 0.2)
        assert sc.target.kind == "paper"
    assert s41.obstacles == []
    (o,) = s42a.obstacles
    assert (o.radius_m, tuple(o.motion.start), tuple(o.motion.velocity)) == (0.2, (2.5, 1.3), (-1.1, 0.0))
    (o,) = s42b.obstacles
    assert (o.radius_m, tuple(o.motion.start), tuple(o.motion.velocity)) == (0.2, (2.5, 4.25), (0.0, -0.363))


def test_paper_route_is_continuous_with_printed_velocity() -> None:
    traj = build_trajectory(load_scenario("paper-4.1").target)
    t = np.array([0.0, np.pi / 4, np.pi / 2 - 1e-9, np.pi / 2 + 1e-9, 3.0])
    pos, vel = traj.at(t)
    np.testing.assert_allclose(pos[0], [-1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pos[2], pos[3], atol=1e-8)  # continuous at pi/2
    np.testing.assert_allclose(vel[1], [np.cos(np.pi / 4), np.sin(np.pi / 4)])  # (cos(pi/2 - t), sin(pi/2 - t))
    np.testing.assert_allclose(vel[4], [1.2, 0.0])
    np.testing.assert_allclose(pos[4], [1.2 * (3.0 - np.pi / 2), 1.0])
    # Velocity is the derivative of position on both pieces.
    for t0 in (0.7, 2.5):
        p1, _ = traj.at(t0 + 1e-6)
        p0, v0 = traj.at(t0 - 1e-6)
        np.testing.assert_allclose((p1 - p0) / 2e-6, v0, atol=1e-6)


def test_size_comes_from_the_config_and_count_override(tmp_path: Path) -> None:
    assert load_scenario("swarm-50").count == 50
    assert load_scenario("swarm-200").count == 200
    sc = load_scenario("swarm-200", count=20)
    full = load_scenario("swarm-200").initial_positions()
    np.testing.assert_array_equal(sc.initial_positions(), full[:20])  # the generator's first N


@pytest.mark.parametrize("placement", [
    '{ kind = "grid", spacing_m = 2.0 }',
    '{ kind = "circle", radius_m = 10.0 }',
    '{ kind = "random", region_min = [0.0, 0.0], region_max = [40.0, 40.0], min_spacing_m = 2.0, seed = 3 }',
])
def test_generators_first_n_are_stable(tmp_path: Path, placement: str) -> None:
    text = MINIMAL.replace('placement = { kind = "list", positions = [[0.0, 0.0], [1.0, 0.0]] }',
                           f"count = 30\nplacement = {placement}")
    sc = load_scenario(write(tmp_path, text))
    q = sc.initial_positions()
    np.testing.assert_allclose(sc.with_count(7).initial_positions(), q[:7])
    d = np.hypot(*(q[:, None] - q[None]).transpose(2, 0, 1))[np.triu_indices(30, 1)]
    assert d.min() >= 2.0 - 1e-9


def test_random_placement_is_seeded_and_spaced(tmp_path: Path) -> None:
    text = MINIMAL.replace('placement = { kind = "list", positions = [[0.0, 0.0], [1.0, 0.0]] }',
                           'count = 500\nplacement = { kind = "random", region_min = [0.0, 0.0], '
                           'region_max = [100.0, 100.0], min_spacing_m = 3.0, seed = 1 }')
    a = load_scenario(write(tmp_path, text)).initial_positions()
    b = load_scenario(write(tmp_path, text, "b.toml")).initial_positions()
    np.testing.assert_array_equal(a, b)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(a).query(a, k=2)
    assert d[:, 1].min() >= 3.0
    assert np.all((a >= 0) & (a <= 100))


def test_impossible_random_placement_is_a_clear_error(tmp_path: Path) -> None:
    text = MINIMAL.replace('placement = { kind = "list", positions = [[0.0, 0.0], [1.0, 0.0]] }',
                           'count = 100\nplacement = { kind = "random", region_min = [0.0, 0.0], '
                           'region_max = [5.0, 5.0], min_spacing_m = 3.0 }')
    sc = load_scenario(write(tmp_path, text))
    with pytest.raises(ScenarioError, match="could not place 100 UAVs"):
        sc.initial_positions()


@pytest.mark.parametrize(("edit", "key", "what"), [
    (("duration_s = 1.0", "duration_s = -1.0"), "run.duration_s", "> 0"),
    (("duration_s = 1.0", 'duration_s = "long"'), "run.duration_s", "Expected `float`"),
    (("duration_s = 1.0", "duration_s = nan"), "run.duration_s", "Expected `float` > 0.0"),
    (("[target]", "altitude_m = inf\n[target]"), "swarm.altitude_m", "must be finite"),
    (("[run]", "[run]\nspeed = 3"), "run.speed", "unknown key"),
    (("duration_s = 1.0\n", ""), "run.duration_s", "required key is missing"),
    (('kind = "linear"', 'kind = "teleport"'), "target.kind", "Invalid value 'teleport'"),
    (("[[0.0, 0.0], [1.0, 0.0]]", "[[0.0, 0.0], [1.0]]"), "swarm.placement.positions[1]", "length 2"),
    (("[target]", "[law]\nxi1 = 0\n[target]"), "law.xi1", "> 0"),
    (("[target]", "[law]\nq_d = 0.1\n[target]"), "law.q_d", "must exceed law.r"),
    (("[target]", "[swarm.extra]\n[target]"), "swarm.extra", "unknown key"),
    (("placement =", "count = 5\nplacement ="), "swarm.count", "exceeds the 2 positions"),
    (("[target]", '[[obstacles]]\nname = "a b"\nradius_m = 1.0\nmotion = { kind = "linear", start = [0.0, 0.0] }\n[target]'),
     "obstacles[0]", "letters, digits"),
    (("[target]", '[vehicles]\nsigning_key = "abc"\n[target]'), "vehicles.signing_key", "64 hex"),
    (("[target]", '[vehicles]\nport_base = 70000\n[target]'), "vehicles.port_base", "<= 65535"),
])
def test_config_errors_name_file_key_and_expectation(tmp_path: Path, edit: tuple[str, str], key: str, what: str) -> None:
    old, new = edit
    assert old in MINIMAL
    path = write(tmp_path, MINIMAL.replace(old, new, 1))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(str(path) + ": ")
    assert key in msg and what in msg, msg


def test_not_toml_is_a_clear_error(tmp_path: Path) -> None:
    path = write(tmp_path, "[scenario\nname=")
    with pytest.raises(ScenarioError, match=r"s\.toml: not valid TOML"):
        load_scenario(path)


def test_unknown_name_lists_known_ones() -> None:
    with pytest.raises(ScenarioError, match="no such scenario.*paper-4.1"):
        load_scenario("no-such-scenario")


def test_count_beyond_explicit_list_names_scenario() -> None:
    with pytest.raises(ScenarioError, match=r"paper-4\.1\.toml.*lists 3 positions, 4 were asked for"):
        load_scenario("paper-4.1", count=4)


def test_cli_reports_config_error_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from guidance.app.cli import main

    path = write(tmp_path, MINIMAL.replace("duration_s = 1.0", "duration_s = 0"))
    assert main(["simulate", str(path), "--out", "none", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "run.duration_s" in err
