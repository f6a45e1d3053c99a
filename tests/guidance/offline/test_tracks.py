"""Logged tracks: every format read from a real file, compared with the truth it was written from."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guidance.contracts.frames import GeoOrigin
from guidance.contracts.scenario import TrackMotion, load_scenario
from guidance.offline.motion import build_trajectory
from guidance.offline.tracks import RawTrack, TrackError, clean_samples, differentiate, load_track
from tests.support.trackfiles import ORIGIN, circle_truth, geodetic, write_dataflash, write_tlog, write_ulog

T = np.round(np.arange(0.0, 10.0, 0.1), 6)  # 10 Hz for 10 s
INSIDE = np.linspace(0.0, 9.8, 397)  # evaluation times strictly inside the track
# Tolerances, from how the files quantise: tlog and DataFlash store lat/lon as int 1e-7 deg
# (1.1 cm north, 0.75 cm east here) and tlog velocity in cm/s; interpolating a 20 m circle
# linearly between 10 Hz samples adds a sagitta of R (1 - cos(v dt / 2R)) = 1 mm.
POS_TOL_INT = 0.012  # m
VEL_TOL_RECORDED = 0.01  # m/s
# Central differences of a circle: (v dt)^2 / (6 R) = 0.13 mm/s inside; one-sided at the
# two ends: v^2 dt / (2 R) = 0.04 m/s.
VEL_TOL_DIFF = 0.045  # m/s


def track(path: Path, **kw) -> object:
    return load_track(TrackMotion(file=str(path), **kw), base_dir=None, scenario=None)


def _err(tr, t=INSIDE):
    p, v = tr.trajectory.at(t)
    P, V = circle_truth(t)
    return float(np.abs(p - P).max()), float(np.abs(v - V).max())


# ----------------------------------------------------------------------------- CSV
def test_csv_swarm_frame_with_velocity(tmp_path: Path) -> None:
    pos, vel = circle_truth(T)
    f = tmp_path / "c.csv"
    f.write_text("t,x,y,vx,vy\n" + "".join(f"{t},{p[0]:.17g},{p[1]:.17g},{v[0]:.17g},{v[1]:.17g}\n" for t, p, v in zip(T, pos, vel)))
    tr = track(f)
    pe, ve = _err(tr)
    assert pe < 1.1e-3 and ve < 1e-2  # linear interpolation of a circle only
    assert tr.report.velocity == "recorded" and tr.report.samples_used == T.size
    # At the samples themselves it is exact.
    p, v = tr.trajectory.at(T[:50])
    assert np.allclose(p, pos[:50], atol=1e-12) and np.allclose(v, vel[:50], atol=1e-12)


def test_csv_without_velocity_is_differentiated(tmp_path: Path) -> None:
    f = tmp_path / "lin.csv"
    t = np.arange(0, 5.01, 0.25)
    f.write_text("# a comment line\ntime,north,east\n\n" + "".join(f"{a},{1 + 2 * a},{-0.5 * a}\n" for a in t))
    tr = track(f)
    _, v = tr.trajectory.at(np.array([0.0, 1.3, 4.9]))
    assert np.allclose(v, [[2.0, -0.5]] * 3, atol=1e-12)  # exact for a straight line
    assert tr.report.velocity == "differentiated"
    assert any("differentiated" in line for line in tr.report.lines())


def test_csv_geodetic_goes_through_the_frames(tmp_path: Path) -> None:
    pos, _ = circle_truth(T)
    geo = geodetic(pos)
    f = tmp_path / "g.csv"
    f.write_text("t,lat,lon,alt\n" + "".join(f"{t},{g[0]:.17g},{g[1]:.17g},{g[2]:.17g}\n" for t, g in zip(T, geo)))
    tr = track(f)
    pe, ve = _err(tr)
    assert pe < 1.1e-3 and ve < VEL_TOL_DIFF
    assert "geodetic" in tr.report.source
    # Without altitude the origin's altitude is taken: the planar position barely moves.
    f2 = tmp_path / "g2.csv"
    f2.write_text("t,lat,lon\n" + "".join(f"{t},{g[0]:.17g},{g[1]:.17g}\n" for t, g in zip(T, geo)))
    pe2, _ = _err(track(f2))
    assert pe2 < 2e-3


def test_geodetic_uses_the_scenario_origin(tmp_path: Path) -> None:
    other = GeoOrigin(-33.8, 151.2, 10.0)
    pos, _ = circle_truth(T)
    geo = geodetic(pos, origin=other)
    f = tmp_path / "g.csv"
    f.write_text("t,lat,lon,alt\n" + "".join(f"{t},{g[0]:.17g},{g[1]:.17g},{g[2]:.17g}\n" for t, g in zip(T, geo)))

    class Sc:  # only .origin is read
        origin = type("O", (), {"lat_deg": other.lat_deg, "lon_deg": other.lon_deg, "alt_m": other.alt_m})

    tr = load_track(TrackMotion(file=str(f)), base_dir=None, scenario=Sc)
    p, _ = tr.trajectory.at(INSIDE)
    assert np.abs(p - circle_truth(INSIDE)[0]).max() < 1.1e-3


@pytest.mark.parametrize(
    "text, expected",
    [
        ("", "empty CSV track"),
        ("1,2,3\n4,5,6\n", "line 1: the first row must be a header"),
        ("t,x,z\n0,1,2\n", "line 1: column 3 'z' is not a known column"),
        ("t,x\n0,1\n", "missing column(s) y"),
        ("x,y\n0,1\n", "no time column `t`"),
        ("t,x,y,lat\n0,1,2,3\n", "mixes swarm-frame"),
        ("t,x,y,vx\n0,1,2,3\n", "give both vx and vy"),
        ("t,x,x\n0,1,2\n", "named twice"),
        ("t,x,y\n0,1,2\n1,2\n", "line 3: 2 fields, the header names 3"),
        ("t,x,y\n0,1,2\n1,2,abc\n", "line 3: column 'y': 'abc' is not a number"),
        ("t,lat,lon\n0,91,8\n", "line 2: lat 91.0 / lon 8.0 out of range"),
        ("t,x,y\n", "no position samples"),
        ("t,x,y\nnan,1,2\n", "no usable samples"),
    ],
)
def test_malformed_csv_names_file_line_and_problem(tmp_path: Path, text: str, expected: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(TrackError) as exc:
        track(f)
    assert str(f) in str(exc.value) and expected in str(exc.value), str(exc.value)


def test_binary_garbage_as_csv_is_a_track_error(tmp_path: Path) -> None:
    f = tmp_path / "bad.csv"
    f.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(TrackError, match="not a text"):
        track(f)


def test_out_of_order_duplicates_gaps_and_nan_are_reported(tmp_path: Path) -> None:
    rows = ["t,x,y"]
    stamps = [0.0, 0.1, 0.2, 0.2, 0.15, 0.3, 0.4, 2.0, 2.1, 2.1, 2.2]
    for k, t in enumerate(stamps):
        x = "nan" if k == 6 else f"{t * 10}"
        rows.append(f"{t},{x},{1.0 if k == 3 else 0.0}")
    f = tmp_path / "messy.csv"
    f.write_text("\n".join(rows) + "\n")
    tr = track(f)
    r = tr.report
    assert r.samples_read == 11
    assert r.non_finite_skipped == 1
    assert r.out_of_order_dropped == 1  # 0.15 after 0.2
    assert r.duplicates_merged == 2  # 0.2 twice, 2.1 twice
    assert r.samples_used == 7
    assert len(r.gaps) == 1 and r.gaps[0] == pytest.approx((0.3, 2.0))
    p, _ = tr.trajectory.at(0.2)
    assert p == pytest.approx([2.0, 0.5])  # the two 0.2 samples merged into their mean
    p, _ = tr.trajectory.at(1.15)  # inside the gap: interpolated
    assert p == pytest.approx([11.5, 0.0])
    text = "\n".join(r.lines())
    for word in ("1 non-finite skipped", "1 out of order dropped", "2 duplicate stamps merged", "1 gaps longer than"):
        assert word in text


def test_time_offset_and_hold_at_both_ends(tmp_path: Path) -> None:
    f = tmp_path / "o.csv"
    f.write_text("t,x,y,vx,vy\n100,0,0,1,0\n101,1,0,1,0\n102,2,0,1,0\n")
    tr = load_track(TrackMotion(file="o.csv", time_offset_s=0.5), base_dir=tmp_path)
    # scenario t = stamp - first stamp - offset: the first sample is at t = -0.5.
    p, v = tr.trajectory.at(np.array([-1.0, 0.0, 1.5, 5.0]))
    assert p[:, 0] == pytest.approx([0.0, 0.5, 2.0, 2.0])
    assert v[:, 0] == pytest.approx([0.0, 1.0, 1.0, 0.0])


def test_smoothing_reduces_differentiation_noise() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 0.05)
    pos, vel = circle_truth(t)
    noisy = pos + rng.normal(0, 0.02, pos.shape)
    raw = differentiate(t, noisy)
    smooth = differentiate(t, noisy, smoothing_s=0.5)
    inner = slice(20, -20)
    e_raw = np.sqrt(np.mean((raw[inner] - vel[inner]) ** 2))
    e_smooth = np.sqrt(np.mean((smooth[inner] - vel[inner]) ** 2))
    assert e_smooth < e_raw / 3, (e_raw, e_smooth)
    # A window over 0.5 s at 20 Hz averages 11 samples; a constant velocity is untouched.
    lin = np.stack([2 * t, -t], axis=1)
    assert np.allclose(differentiate(t, lin, 0.5), [[2.0, -1.0]], atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)), min_size=1, max_size=40),
       st.floats(0, 2))
def test_any_sample_order_gives_a_valid_track(rows, smoothing) -> None:
    a = np.asarray(rows, dtype=np.float64)
    tr = clean_samples(RawTrack(a[:, 0], a[:, 1:3], None, "t,x,y"), "hyp.csv", "csv", smoothing_s=smoothing)
    tt = tr.trajectory.t
    assert np.all(np.diff(tt) > 0)
    r = tr.report
    assert r.samples_used + r.out_of_order_dropped + r.duplicates_merged == r.samples_read
    p, v = tr.trajectory.at(np.linspace(tt[0] - 1, tt[-1] + 1, 7))
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(v))


# ----------------------------------------------------------------------------- tlog
def _tlog_samples(sysid=1, t0=1.7e9):
    pos, vel = circle_truth(T)
    return [(t0 + t, sysid, p, v) for t, p, v in zip(T, pos, vel)]


def test_tlog_matches_truth(tmp_path: Path) -> None:
    f = write_tlog(tmp_path / "a.tlog", _tlog_samples())
    tr = track(f)
    pe, ve = _err(tr)
    assert pe < POS_TOL_INT and ve < VEL_TOL_RECORDED, (pe, ve)
    assert tr.report.source == "GLOBAL_POSITION_INT sysid 1" and tr.report.samples_used == T.size


def test_tlog_picks_the_sysid_and_says_which_exist(tmp_path: Path) -> None:
    other = [(t, 7, p + 100.0, v) for t, _, p, v in _tlog_samples()]
    mixed = sorted(_tlog_samples(3) + other, key=lambda s: s[0])
    f = write_tlog(tmp_path / "two.tlog", mixed)
    with pytest.raises(TrackError, match=r"several systems \(3, 7\); set sysid"):
        track(f)
    with pytest.raises(TrackError, match=r"no GLOBAL_POSITION_INT from sysid 4 \(systems in the file: 3, 7\)"):
        track(f, sysid=4)
    pe, _ = _err(track(f, sysid=3))
    assert pe < POS_TOL_INT
    p, _ = track(f, sysid=7).trajectory.at(INSIDE)
    assert np.abs(p - circle_truth(INSIDE)[0] - 100.0).max() < POS_TOL_INT


def test_truncated_tlog_keeps_its_complete_part(tmp_path: Path) -> None:
    f = write_tlog(tmp_path / "a.tlog", _tlog_samples(), heartbeat_every=0)
    data = f.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])  # in the middle of a record
    tr = track(cut)
    assert 45 <= tr.report.samples_used <= 51
    pe, _ = _err(tr, INSIDE[INSIDE < tr.trajectory.t[-1]])
    assert pe < POS_TOL_INT


def test_tlog_garbage_and_empty(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    g = tmp_path / "g.tlog"
    g.write_bytes(rng.integers(0, 256, 20000, dtype=np.uint8).tobytes())
    with pytest.raises(TrackError, match="no GLOBAL_POSITION_INT"):
        track(g)
    e = tmp_path / "e.tlog"
    e.write_bytes(b"")
    with pytest.raises(TrackError, match="too short"):
        track(e)


# ----------------------------------------------------------------------------- DataFlash
def test_dataflash_pos_matches_truth(tmp_path: Path) -> None:
    pos, _ = circle_truth(T)
    tr = track(write_dataflash(tmp_path / "a.bin", T + 50.0, pos))
    pe, ve = _err(tr)
    assert pe < POS_TOL_INT and ve < VEL_TOL_DIFF + 0.015, (pe, ve)  # + lat/lon quantisation differentiated
    assert tr.report.source == "POS" and tr.report.velocity == "differentiated"


def test_dataflash_gps_uses_speed_and_course_and_skips_no_fix(tmp_path: Path) -> None:
    pos, vel = circle_truth(T)
    fix = np.where((T > 3.0) & (T < 3.45), 1, 3)
    tr = track(write_dataflash(tmp_path / "g.bin", T, pos, kind="GPS", vel=vel, fix=fix))
    away = INSIDE[(INSIDE < 2.95) | (INSIDE > 3.55)]
    pe, ve = _err(tr, away)
    assert pe < POS_TOL_INT and ve < VEL_TOL_RECORDED, (pe, ve)
    # Across the 0.5 s without a fix the chord of the arc: sagitta R (1 - cos(v 0.5 / 2R)) = 2.5 cm.
    pe_gap, _ = _err(tr, np.linspace(3.0, 3.5, 11))
    assert pe_gap < 20 * (1 - math.cos(4 * 0.5 / 40)) + POS_TOL_INT
    assert tr.report.invalid_skipped == int((fix < 3).sum()) == 4
    assert tr.report.velocity == "recorded"


def test_dataflash_garbage(tmp_path: Path) -> None:
    g = tmp_path / "g.bin"
    g.write_bytes(b"\xa3\x95" + bytes(range(256)) * 8)
    with pytest.raises(TrackError, match="DataFlash"):
        track(g)
    h = tmp_path / "h.bin"
    h.write_bytes(b"hello, not a log" * 10)
    with pytest.raises(TrackError, match="not a DataFlash"):
        track(h)


# ----------------------------------------------------------------------------- ULog
def test_ulog_matches_truth_with_and_without_velocity(tmp_path: Path) -> None:
    pos, vel = circle_truth(T)
    tr = track(write_ulog(tmp_path / "a.ulg", T + 12.5, pos))
    pe, ve = _err(tr)
    assert pe < 1.1e-3 and ve < VEL_TOL_DIFF, (pe, ve)  # lat/lon doubles: interpolation only
    assert tr.report.velocity == "differentiated"
    tr = track(write_ulog(tmp_path / "v.ulg", T + 12.5, pos, vel=vel))
    pe, ve = _err(tr)
    assert pe < 1.1e-3 and ve < VEL_TOL_RECORDED
    assert tr.report.velocity == "recorded"


def test_ulog_malformed(tmp_path: Path) -> None:
    g = tmp_path / "g.ulg"
    g.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(8) + b"\xff" * 100)
    with pytest.raises(TrackError) as exc:
        track(g)
    assert str(g) in str(exc.value)
    h = tmp_path / "h.ulg"
    h.write_bytes(b"\x00" * 64)
    with pytest.raises(TrackError, match="not a PX4 ULog"):
        track(h)
    pos, _ = circle_truth(T)
    full = write_ulog(tmp_path / "full.ulg", T, pos).read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(full[: len(full) - 300])
    tr = track(cut)
    assert 0 < tr.report.samples_used < T.size


def test_auto_format_by_content_and_unknown(tmp_path: Path) -> None:
    pos, _ = circle_truth(T)
    f = write_ulog(tmp_path / "track.log", T, pos)  # no telling suffix: sniffed
    assert track(f).report.format == "ulg"
    m = tmp_path / "run.dat"
    m.write_bytes(b"\x89MCAP0\r\n" + bytes(10))
    with pytest.raises(TrackError, match="MCAP run log, not a track"):
        track(m)
    with pytest.raises(TrackError, match="no such track file"):
        track(tmp_path / "missing.csv")


# ----------------------------------------------------------------------------- scenarios
def test_shipped_csv_scenario_builds_its_target() -> None:
    sc = load_scenario("track-csv")
    traj = build_trajectory(sc.target, sc)
    p, v = traj.at(np.array([0.0, 5.0]))
    assert p[0] == pytest.approx([0.0, 1.0])
    assert p[1] == pytest.approx([4.0, 1.0 + 0.6 * math.sin(2.5)], abs=1e-4)
    assert v[1] == pytest.approx([0.8, 0.3 * math.cos(2.5)], abs=0.01)  # differentiated and smoothed


def _run_cli(*argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "guidance", *argv], capture_output=True, text=True, timeout=60,
                          cwd=cwd)


def test_csv_and_geodetic_csv_tracks_drive_simulate(tmp_path: Path) -> None:
    # A geodetic CSV of the same S-curve as the shipped swarm-frame one, about the default origin.
    base = load_scenario("track-csv")
    src = Path(base.path)
    rows = [r for r in (src.parent / "tracks/target-s-curve.csv").read_text().splitlines() if r and r[0].isdigit()]
    a = np.array([[float(x) for x in r.split(",")] for r in rows])
    geo = geodetic(a[:, 1:3], alt_up=10.0, origin=ORIGIN)
    (tmp_path / "geo.csv").write_text("t,lat,lon,alt\n" + "".join(
        f"{t},{g[0]:.17g},{g[1]:.17g},{g[2]:.17g}\n" for t, g in zip(a[:, 0], geo)))
    text = src.read_text().replace('name = "track-csv"', 'name = "track-geo"').replace(
        'file = "tracks/target-s-curve.csv"', 'file = "geo.csv"').replace("duration_s = 12.0", "duration_s = 6.0").replace("dt_s = 0.002", "dt_s = 0.005")
    (tmp_path / "track-geo.toml").write_text(text)
    # Both through the real CLI; a shorter run of the shipped scenario keeps the test fast.
    short = src.read_text().replace("duration_s = 12.0", "duration_s = 6.0").replace("dt_s = 0.002", "dt_s = 0.005")
    (tmp_path / "tracks").mkdir()
    (tmp_path / "tracks/target-s-curve.csv").write_text((src.parent / "tracks/target-s-curve.csv").read_text())
    (tmp_path / "track-csv.toml").write_text(short)
    results = {}
    for name in ("track-csv", "track-geo"):
        out = tmp_path / f"{name}.mcap"
        p = _run_cli("-q", "simulate", str(tmp_path / f"{name}.toml"), "--json", "--no-progress", "--out", str(out))
        # 0 or 1: half the shipped run ends mid-curve, where the criteria need not hold (the full
        # run's are checked in tests/guidance/offline/test_criteria.py); never a usage error.
        assert p.returncode in (0, 1), p.stderr
        results[name] = json.loads(p.stdout)
        assert out.is_file()
    a_sum, b_sum = results["track-csv"], results["track-geo"]
    assert a_sum["criteria"].keys() == b_sum["criteria"].keys() and a_sum["passed"] == b_sum["passed"]
    # The same path through two formats: the runs agree to the geodetic round trip.
    assert b_sum["final_distance_m"] == pytest.approx(a_sum["final_distance_m"], abs=5e-3)
    assert a_sum["min_separation_m"] == pytest.approx(b_sum["min_separation_m"], abs=5e-3)


def test_simulate_with_a_bad_track_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "t.csv").write_text("t,x,q\n0,0,0\n")
    src = Path(load_scenario("track-csv").path).read_text().replace('file = "tracks/target-s-curve.csv"', 'file = "t.csv"')
    (tmp_path / "bad.toml").write_text(src)
    p = _run_cli("simulate", str(tmp_path / "bad.toml"), "--out", "none", "--no-progress")
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert f"{tmp_path / 't.csv'}: line 1: column 3 'q' is not a known column" in p.stderr


def test_stand_in_tlog_replays_as_tracks(tmp_path: Path) -> None:
    """The stand-in's own .tlog (`sitl --tlog`): each vehicle's GLOBAL_POSITION_INT as a track.

    The vehicles stay on the ground at their placement, so the truth is the scenario's start
    positions; tolerance: lat/lon quantisation (int 1e-7 deg: 1.1 cm north, 0.75 cm east).
    """
    import time

    from tests.support.sitl import sitl_process

    sc = load_scenario("paper-4.2a")
    tlog = tmp_path / "sitl.tlog"
    with sitl_process("paper-4.2a", args=["--tlog", str(tlog)]):
        time.sleep(1.5)  # the stand-in buffers its tlog; it is complete once the child has exited
    truth = sc.initial_positions()
    with pytest.raises(TrackError, match="several systems"):
        load_track(TrackMotion(file=str(tlog)), scenario=sc)
    for k, sysid in enumerate(sc.uav_ids()):
        tr = load_track(TrackMotion(file=str(tlog), sysid=sysid), scenario=sc)
        assert tr.report.samples_used >= 10
        p, v = tr.trajectory.at(np.linspace(0, tr.trajectory.t[-1], 20))
        assert np.abs(p - truth[k]).max() < POS_TOL_INT, (sysid, p[0], truth[k])
        assert np.abs(v).max() < VEL_TOL_RECORDED
