"""A long soak of the whole local stack: RSS and CPU per process over time, counters, log completeness.

    python -m bench.soak                                   # 30 min, swarm-200, output under /tmp/soak/
    python -m bench.soak --minutes 5 --count 50 --out /tmp/soak/short

It runs ``up``'s :class:`guidance.app.up.LocalStack` (router in this process; record, sitl,
daemon, bridge as children) on the scenario with its ``duration_s`` set to the soak's length,
and every ``--sample-s`` seconds reads each process's RSS (``/proc/PID/status`` VmRSS) and
CPU time (``/proc/PID/stat``). The parts' metrics on ``{prefix}/metrics/**`` give the
daemon's overruns, missed ticks, drops and superseded samples and the bridge's overruns
and drops. Memory growth is judged after a warm-up: the median RSS of the last three
samples against the median of the three at the end of ``--warmup-s`` (goal: under 5 %).
After the ordered stop, the run log is read once (streamed): per state and setpoint key the
number of samples against the number its rate gives over the key's own span, and the
largest gap. Writes ``soak.json`` (commit, machine, series, figures) and prints a summary.
Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import re
import statistics
import subprocess
import threading
import time
from pathlib import Path

import zenoh

from bench.proc import cpu_seconds
from guidance.app.up import LocalStack
from guidance.contracts import wire
from guidance.contracts.scenario import Scenario, load_scenario
from guidance.runtime.signals import stop_on_signals

__all__ = ["scenario_copy", "rss_bytes", "machine", "commit", "ProcessSampler", "MetricsWatch", "log_completeness"]

log = logging.getLogger("bench.soak")


def scenario_copy(name: str, out_dir: Path, duration_s: float | None = None, count: int | None = None,
                  extra_toml: str = "", **keys: float) -> Scenario:
    """The scenario ``name`` written into ``out_dir`` with ``[run] duration_s`` (s) and any other ``keys`` already
    in its file replaced (the first line ``key = ...``, e.g. ``altitude_m=5.0``), ``extra_toml`` appended
    (tables the original does not have), then loaded (with ``count`` if given)."""
    base = load_scenario(name)
    text = Path(base.path).read_text()
    if duration_s is not None:
        keys["duration_s"] = duration_s
    for key, value in keys.items():
        text, n = re.subn(rf"(?m)^{re.escape(key)}\s*=.*$", f"{key} = {value!r}", text, count=1)
        if n != 1:
            raise ValueError(f"{base.path}: no `{key} = ...` line to replace")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / Path(base.path).name
    path.write_text(text + "\n" + extra_toml)
    return load_scenario(path, count=count)


def rss_bytes(pid: int) -> int | None:
    """Resident set size (bytes) of ``pid``, None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def machine() -> dict:
    """What ran the measurement: host, CPUs, Python, load average at the time."""
    return {"host": platform.node(), "cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "loadavg": [round(x, 2) for x in os.getloadavg()]}


def commit() -> str:
    """``git rev-parse HEAD`` of the working tree (plus ``-dirty`` if it has changes)."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return f"{head}-dirty" if dirty else head


class ProcessSampler:
    """RSS and CPU share of named processes every ``period_s``, in a thread; ``series[name]`` rows."""

    def __init__(self, pids: dict[str, int], period_s: float) -> None:
        self.pids = dict(pids)
        self.period_s = period_s
        self.series: dict[str, list[dict]] = {n: [] for n in pids}
        self._last: dict[str, tuple[float, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)
        self.t0 = time.monotonic()

    def _sample(self) -> None:
        now = time.monotonic()
        for name, pid in self.pids.items():
            rss = rss_bytes(pid)
            try:
                cpu = cpu_seconds(pid)
            except (OSError, IndexError, ValueError):
                continue
            if rss is None:
                continue
            prev = self._last.get(name)
            share = None if prev is None else 100.0 * (cpu - prev[1]) / max(now - prev[0], 1e-9)
            self._last[name] = (now, cpu)
            self.series[name].append({"t_s": round(now - self.t0, 2), "rss_mb": round(rss / 2**20, 2),
                                      "cpu_s": round(cpu, 2), "cpu_pct": None if share is None else round(share, 1)})

    def _run(self) -> None:
        self._sample()
        while not self._stop.wait(self.period_s):
            self._sample()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)
        self._sample()


class MetricsWatch:
    """The latest ``Metrics`` of every part (``metrics/{part}/{name}``) and a time series of each."""

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.latest: dict[str, dict] = {}
        self.series: dict[str, list[dict]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"{prefix}/metrics/**", self._on)
        self.t0 = time.monotonic()

    def _on(self, s: zenoh.Sample) -> None:
        try:
            m = wire.decode(s.payload.to_bytes(), wire.Metrics)
        except wire.WireError:
            return
        name = str(s.key_expr).rsplit("/metrics/", 1)[1]
        with self._lock:
            self.latest[name] = m.values
            self.series.setdefault(name, []).append({"t_s": round(time.monotonic() - self.t0, 2), **m.values})

    def close(self) -> None:
        self._sub.undeclare()


def log_completeness(path: Path, prefix: str, rates: dict[str, float], window: tuple[float, float] | None = None) -> dict:
    """Per kind (``state``, ``setpoint``, ...; ``rates[kind]`` in Hz): samples in the log against what each
    key's rate gives over the key's own span (or over ``window``, Unix s, when given), and the largest gap (s).

    Streams the MCAP file once (a long run's log does not fit a list in memory); a cut tail counts as damage.
    """
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    kinds = {f"{prefix}/{k}/": k for k in rates}
    spans: dict[str, list] = {}  # topic -> [count, first, last, max_gap]
    chan_topic: dict[int, str] = {}
    damaged = None
    lo, hi = (window if window is not None else (-math.inf, math.inf))
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=False, record_size_limit=1 << 30).records:
                if isinstance(record, Channel):
                    head, _, leaf = record.topic.rpartition("/")
                    if head + "/" in kinds and leaf:  # {prefix}/{kind}/{one chunk}
                        chan_topic[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = chan_topic.get(record.channel_id)
                    if topic is None:
                        continue
                    t = record.log_time / 1e9  # a live log's stamps are Unix time
                    if not lo <= t <= hi:
                        continue
                    s = spans.get(topic)
                    if s is None:
                        spans[topic] = [1, t, t, 0.0]
                    else:
                        s[0] += 1
                        s[3] = max(s[3], t - s[2])
                        s[2] = t
        except Exception as exc:  # noqa: BLE001 - any damage ends the stream; what was read stays counted
            damaged = f"{type(exc).__name__}: {exc}"
    out: dict = {"damaged": damaged}
    for prefix_k, kind in kinds.items():
        rows = [v for t, v in spans.items() if t.startswith(prefix_k)]
        rate = rates[kind]
        if not rows:
            out[kind] = {"keys": 0}
            continue
        expected = [(hi - lo if window is not None else r[2] - r[1]) * rate + 1 for r in rows]
        got = [r[0] for r in rows]
        out[kind] = {"keys": len(rows), "samples": sum(got), "expected": round(sum(expected)),
                     "completeness_pct": round(100.0 * sum(got) / sum(expected), 3),
                     "worst_key_pct": round(100.0 * min(g / e for g, e in zip(got, expected)), 3),
                     "max_gap_s": round(max(r[3] for r in rows), 3)}
    return out


def _growth(rows: list[dict], warm_s: float) -> dict:
    """RSS (MB) at the end of the warm-up and at the end (medians of three samples), and the growth (%)."""
    after = [r for r in rows if r["t_s"] >= warm_s]
    if len(after) < 6:
        return {"growth_pct": None, "note": "too few samples after the warm-up"}
    warm = statistics.median(r["rss_mb"] for r in after[:3])
    end = statistics.median(r["rss_mb"] for r in after[-3:])
    shares = [r["cpu_pct"] for r in after if r["cpu_pct"] is not None]
    return {"rss_warm_mb": warm, "rss_end_mb": end, "rss_max_mb": max(r["rss_mb"] for r in rows),
            "growth_pct": round(100.0 * (end - warm) / warm, 2),
            "cpu_pct_mean": round(statistics.fmean(shares), 1) if shares else None,
            "cpu_pct_max": max(shares) if shares else None}


_COUNTERS = {"guidance": ("ticks", "overruns", "missed_ticks", "dropped", "superseded", "setpoints_published",
                          "uavs_live", "uavs_stale", "uavs_dropped"),
             "bridge": ("ticks", "overruns", "drops", "setpoints_sent", "setpoints_received", "phases")}


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> dict:
    """The soak; ``stop`` (set by SIGINT/SIGTERM in :func:`main`) ends it early, in order, with its figures."""
    stop = stop or threading.Event()
    out = Path(args.out)
    sc = scenario_copy(args.scenario, out, duration_s=args.minutes * 60.0, count=args.count)
    stack = LocalStack(sc, out / "run")
    started = time.time()
    result: dict = {"bench": "soak", "scenario": sc.name, "count": sc.count, "minutes": args.minutes,
                    "commit": commit(), "machine": machine(), "started_unix": started,
                    "note": "machine shared with other jobs: CPU shares include their contention"}
    sampler = watch = None
    failure = None
    world_window = [None, None]
    try:
        stack.start()
        watch = MetricsWatch(stack.session, sc.prefix)
        pids = {"supervisor+router": os.getpid(), **{n: p.pid for n, p in stack.parts.items()}}
        sampler = ProcessSampler(pids, args.sample_s)
        sampler.start()
        v = stack.view
        deadline = time.monotonic() + args.bringup_timeout
        while not v.world_running:
            if stop.is_set():
                raise RuntimeError("stopped by a signal during bring-up")
            if time.monotonic() > deadline:
                raise RuntimeError(f"not all flying after {args.bringup_timeout} s: {v.phases}")
            if stack.crashed():
                raise RuntimeError(f"{stack.crashed()} exited during bring-up")
            time.sleep(0.5)
        world_window[0] = time.time()
        flying_at = time.monotonic() - sampler.t0
        result["bringup_s"] = round(flying_at, 1)
        log.info("all %d flying after %.1f s; soaking %.0f min", sc.count, flying_at, args.minutes)
        end_by = time.monotonic() + args.minutes * 60.0 + 120.0
        last = 0.0
        while v.world_running or not v.world_started:
            dead = [p.name for p in stack.parts.values() if p.returncode is not None]
            if dead:
                failure = f"{', '.join(dead)} exited during the soak"
                break
            if time.monotonic() > end_by:
                failure = "the scenario clock did not finish in time"
                break
            if stop.is_set():
                failure = f"stopped by a signal at t = {v.world_st:.0f} s"
                break
            if time.monotonic() - last > 60.0:
                last = time.monotonic()
                log.info("t = %.0f s; %s", v.world_st, {k: {c: m.get(c) for c in ("overruns", "missed_ticks")}
                                                        for k, m in watch.latest.items()})
            time.sleep(1.0)
        world_window[1] = time.time()
    except RuntimeError as exc:
        failure = str(exc)
    finally:
        if sampler is not None:
            sampler.stop()
        if watch is not None:
            watch_latest, watch_series = dict(watch.latest), dict(watch.series)
            watch.close()
        stack.shutdown()
    result["failure"] = failure
    result["crashed"] = stack.crashed()
    result["phases_at_end"] = dict(stack.view.phases)
    if sampler is not None:
        warm_s = (result.get("bringup_s") or 0.0) + args.warmup_s
        result["warmup_s"] = args.warmup_s
        result["processes"] = {n: _growth(rows, warm_s) for n, rows in sampler.series.items()}
        result["series"] = sampler.series
    if watch is not None:
        result["counters"] = {name: {k: vals.get(k) for k in _COUNTERS.get(name.split("/")[0], ()) if k in vals}
                              for name, vals in watch_latest.items()}
        result["metrics_series"] = watch_series
    if stack.run_log.exists() and world_window[0] is not None:
        r = sc.rates
        win = (world_window[0] + 5.0, (world_window[1] or time.time()) - 2.0)
        result["log"] = {"path": str(stack.run_log), "bytes": stack.run_log.stat().st_size,
                         "window_unix": win,
                         **log_completeness(stack.run_log, sc.prefix,
                                            {"state": r.telemetry_hz, "setpoint": r.guidance_hz}, window=win)}
    result["wall_s"] = round(time.time() - started, 1)
    (out / "soak.json").write_text(json.dumps(result, indent=1))
    return result


def summary_text(res: dict) -> str:
    lines = [f"soak: {res['scenario']} x {res['count']} for {res['minutes']} min at {res['commit'][:12]} "
             f"on {res['machine']['host']} ({res['machine']['cpus']} CPUs; {res['note']})",
             f"failure: {res['failure']}; crashed: {res['crashed'] or 'none'}; bring-up {res.get('bringup_s')} s",
             "| process | RSS after warm-up | RSS at end | growth | CPU mean | CPU max |", "|---|---:|---:|---:|---:|---:|"]
    for name, g in res.get("processes", {}).items():
        if g.get("growth_pct") is None:
            lines.append(f"| {name} | - | - | - | - | - |")
            continue
        lines.append(f"| {name} | {g['rss_warm_mb']:.1f} MB | {g['rss_end_mb']:.1f} MB | {g['growth_pct']:+.2f} % | "
                     f"{g['cpu_pct_mean']} % | {g['cpu_pct_max']} % |")
    for name, c in res.get("counters", {}).items():
        lines.append(f"counters {name}: {json.dumps(c)}")
    lg = res.get("log")
    if lg:
        for kind in ("state", "setpoint"):
            k = lg.get(kind, {})
            if k.get("keys"):
                lines.append(f"log {kind}: {k['samples']} of {k['expected']} ({k['completeness_pct']} %), "
                             f"worst key {k['worst_key_pct']} %, largest gap {k['max_gap_s']} s over {k['keys']} keys")
        lines.append(f"log: {lg['bytes'] / 2**20:.0f} MB, damaged: {lg['damaged']}")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="swarm-200")
    p.add_argument("--count", type=int, help="override the swarm size")
    p.add_argument("--minutes", type=float, default=30.0, help="scenario time flown (default 30)")
    p.add_argument("--sample-s", type=float, default=10.0, help="RSS/CPU sampling period (s)")
    p.add_argument("--warmup-s", type=float, default=300.0, help="growth is measured from this long after take-off")
    p.add_argument("--bringup-timeout", type=float, default=180.0)
    p.add_argument("--out", default=f"/tmp/soak/soak-{time.strftime('%Y%m%d-%H%M%S')}")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    with stop_on_signals(log) as stop:  # a Ctrl-C or a kill still stops the stack in order and reports
        res = run(args, stop)
    print(summary_text(res))
    print(f"result: {Path(args.out) / 'soak.json'}")


if __name__ == "__main__":
    main()
