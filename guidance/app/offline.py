"""Offline subcommands: ``simulate``, ``plot``, ``summary`` and ``scenarios``."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from guidance.contracts.scenario import DEFAULT_SCENARIO, ScenarioError, list_scenarios, load_scenario

log = logging.getLogger("guidance.commands")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run a scenario offline (in-process, deterministic, no network)",
                       description="Run a scenario offline: fixed step, deterministic, no network. Writes a run log "
                                   "(MCAP), prints a summary, and exits 1 if the scenario's pass criteria fail.")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"scenario name or file (default {DEFAULT_SCENARIO})")
    p.add_argument("--out", metavar="PATH", help="run log to write (default runs/<scenario>-sim.mcap); 'none' to skip")
    p.add_argument("--plot", metavar="PNG", help="also write the plot of the run to this PNG")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.add_argument("--count", type=int, metavar="N", help="override the swarm size (first N of the placement)")
    p.add_argument("--kinematics", choices=["single_integrator", "first_order"],
                   help="override the scenario's vehicle model")
    p.add_argument("--control-hz", type=float, metavar="HZ",
                   help="run the law at this rate, held in between (as the live daemon does); default every step")
    p.add_argument("--latency-ms", type=float, metavar="MS",
                   help="the law sees the world this much late (the live pipeline's latency); default 0")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("plot", help="plot a run log (trajectories, distances, clearances) to a PNG")
    p.add_argument("run_log", metavar="RUN_LOG", help="an MCAP run log from simulate, record or up")
    p.add_argument("--out", metavar="PNG", help="image to write (default: the log's path with .png)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("summary", help="print the summary of a run log")
    p.add_argument("run_log", metavar="RUN_LOG")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--scenario", help="judge against this scenario's criteria (default: the one the log names)")
    p.set_defaults(func=cmd_summary)

    p = sub.add_parser("scenarios", help="list the shipped scenarios")
    p.set_defaults(func=cmd_scenarios)


def _progress(enabled: bool):  # noqa: ANN202
    """A progress callback (rich bar on a terminal, a log line every 10 % otherwise)."""
    if not enabled:
        return None, lambda: None
    if sys.stderr.isatty():
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("simulating"), BarColumn(), TextColumn("{task.fields[t]:>7.2f} s"),
                       TimeRemainingColumn(), transient=True)
        bar.start()
        task = bar.add_task("sim", total=1.0, t=0.0)
        return (lambda t, d: bar.update(task, completed=t / d, t=t)), bar.stop
    last = [-1]

    def report(t: float, d: float) -> None:
        decile = int(10 * t / d)
        if decile > last[0]:
            last[0] = decile
            log.info("simulated %.1f of %.1f s", t, d)

    return report, lambda: None


def format_summary(summary: dict, name: str) -> str:
    """Human-readable summary lines."""
    def m(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.4f} m"

    lines = [f"scenario {name}: {summary['agents']} agents, {summary['duration_s']:.2f} s"]
    lines.append(f"  min separation        {m(summary['min_separation_m'])}")
    if "true_min_separation_m" in summary:  # up on the stand-in: its own positions, every physics step
        lines.append(f"  ... by the stand-in   {m(summary['true_min_separation_m'])}")
    lines.append(f"  min obstacle clearance {m(summary['min_clearance_m'])}")
    finals = summary["final_distance_m"]
    if len(finals) <= 10:
        lines.append("  final distance        " + ", ".join("n/a" if d is None else f"{d:.3f}" for d in finals) + " m")
    else:
        ok = [d for d in finals if d is not None]
        lines.append(f"  final distance        min {min(ok):.3f}, mean {sum(ok) / len(ok):.3f}, max {max(ok):.3f} m")
    cap = summary["capture_time_s"]
    lines.append(f"  capture time          {'never' if cap is None else f'{cap:.3f} s'}")
    for crit, v in summary.get("criteria", {}).items():
        value = "n/a" if v["value"] is None else f"{v['value']:.4g}"
        lines.append(f"  criterion {crit:<24} limit {v['limit']:<8g} value {value:<10} {'PASS' if v['passed'] else 'FAIL'}")
    if summary["passed"] is not None:
        lines.append(f"  result                {'PASSED' if summary['passed'] else 'FAILED'}")
    return "\n".join(lines)


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def cmd_simulate(args: argparse.Namespace) -> int:
    import msgspec

    from guidance.offline.analysis import series_from_sim, summarize
    from guidance.offline.plot import plot_run
    from guidance.offline.simulate import simulate, write_run_log

    sc = load_scenario(args.scenario, count=args.count)
    changes = {"model": args.kinematics, "control_hz": args.control_hz,
               "latency_s": None if args.latency_ms is None else args.latency_ms / 1e3}
    changes = {k: v for k, v in changes.items() if v is not None}
    if changes:
        try:
            sc = msgspec.structs.replace(sc, kinematics=msgspec.convert(
                msgspec.structs.asdict(sc.kinematics) | changes, type(sc.kinematics)))
        except msgspec.ValidationError as exc:
            raise ScenarioError(f"{sc.path}: command line: {exc}") from None
    report, stop = _progress(not args.no_progress)
    try:
        result = simulate(sc, progress=report)
    finally:
        stop()
    exact = {"min_separation_m": _finite_or_none(result.min_separation_m),
             "min_clearance_m": _finite_or_none(result.min_clearance_m),
             "capture_time_s": result.capture_time_s}
    series = series_from_sim(result)
    summary = summarize(series, sc.criteria, sc.run.capture_radius_m, exact=exact, r=sc.law.r)
    summary["scenario"] = sc.name
    out = None if args.out == "none" else Path(args.out or f"runs/{sc.name}-sim.mcap")
    if out is not None:
        write_run_log(result, sc, out)
        summary["run_log"] = str(out)
    if args.plot:
        plot_run(series, args.plot, title=f"{sc.name} (simulate)", r=sc.law.r, rho0=sc.law.rho0)
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary, sc.name))
        if out is not None:
            print(f"  run log               {out}")
        if args.plot:
            print(f"  plot                  {args.plot}")
    return 1 if summary["passed"] is False else 0


def _load_series(path: str):  # noqa: ANN202
    from guidance.logs.runlog import RunLogError, read_run_log
    from guidance.offline.analysis import series_from_log

    try:
        runlog = read_run_log(path)
        return runlog, series_from_log(runlog)
    except (RunLogError, ValueError) as exc:
        raise SystemExit(f"swarm-guidance: {exc}") from None


def cmd_plot(args: argparse.Namespace) -> int:
    from guidance.offline.plot import plot_run

    runlog, series = _load_series(args.run_log)
    out = args.out or str(Path(args.run_log).with_suffix(".png"))
    r = rho0 = None
    name = runlog.metadata.get("scenario", Path(args.run_log).stem)
    try:
        sc = load_scenario(runlog.metadata.get("scenario_path") or name)
        r, rho0 = sc.law.r, sc.law.rho0
    except ValueError:
        pass  # a log from elsewhere: plot without reference lines
    plot_run(series, out, title=f"{name} ({runlog.metadata.get('source', 'log')})", r=r, rho0=rho0)
    print(out)
    return 0


def cmd_summary(args: argparse.Namespace) -> int:
    from guidance.offline.analysis import summarize

    runlog, series = _load_series(args.run_log)
    name = args.scenario or runlog.metadata.get("scenario_path") or runlog.metadata.get("scenario")
    criteria, capture, r = None, 0.05, None
    if name:
        try:
            sc = load_scenario(name)
            criteria, capture, r = sc.criteria, sc.run.capture_radius_m, sc.law.r
        except ValueError as exc:
            if args.scenario:
                raise
            log.warning("judging without criteria: %s", exc)
    summary = summarize(series, criteria, capture, r=r)
    summary["scenario"] = runlog.metadata.get("scenario", "")
    if runlog.truncated:
        summary["truncated"] = True
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary, summary["scenario"] or str(args.run_log)))
    return 1 if summary["passed"] is False else 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:<14} {sc.count:>5} UAVs  {sc.scenario.description}")
    return 0
