"""``tval-bench``: run scenarios on the bench, with the ECU on the CAN bus or without it.

``tval-bench run --scenario eudc-mixed --out out/eudc-mixed`` runs the ECU in the same
process, lock-stepped with the bench on python-can's virtual bus (deterministic, faster
than real time), and writes timeseries.npz, summary.json, the plots and the bus log.
``tval-bench replay LOG --check`` replays a logged trace through the ECU and compares the
outputs; ``tval-bench compare DIR_A DIR_B`` prints two runs' headline figures side by
side; ``tval-bench campaign SPEC --out DIR`` runs many of them on Dask
(:mod:`sim_bench.campaign`). Exit codes: 0 done (replay: identical), 1 replay differs or
a campaign's run failed, 2 bad input (scenario, options, DBC, unreadable trace, campaign
spec or folder), 3 bus or Dask scheduler not available, 130 interrupted (the bus log is
still closed complete; a campaign's tables hold what finished), 141 stdout's reader went
away (``... | head``: no traceback). Every bad input is one line ``tval-bench: error: ...``
naming the input, printed before any long work starts (the output paths included).

Progress: on a terminal, a progress bar on stderr (``--quiet``: none). Elsewhere (a pipe,
a CI log) ``run`` prints a plain line on stderr at every tenth of the simulated duration,
and ``campaign`` one when it starts and one per finished run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from sim_bench.bus_link import ECU_MODES, BusOptions
from sim_bench.buslog import LOG_FORMATS, LogFormatError
from sim_bench.cycles import CycleError
from sim_bench.nodes import BenchSetupError
from sim_bench.replay import (
    read_side_file,
    replay,
    replay_realtime,
    side_file,
    write_outputs,
    write_reference,
)
from sim_bench.report import (
    SummaryError,
    compare_table,
    comparison,
    read_summary,
    report_from_dir,
    write_report,
    write_run,
    write_summary,
)
from sim_bench.runner import RunResult, run_offline, run_on_bus
from sim_bench.scenario import (
    ScenarioError,
    builtin_scenarios,
    check_duration_s,
    check_seed,
    load_scenario,
)
from tval_ecu.can.bus import BusOpenError, add_bus_arguments
from tval_ecu.can.dbc import CanDatabase, DbcError, load_database
from tval_ecu.can.trace import Trace, TraceError, add_max_gap_argument, read_trace, skipped_text
from tval_ecu.cli_args import (
    ArgumentError,
    add_policy_argument,
    check_output_dir,
    check_output_file,
    quiet_broken_pipe,
    stop_on_signals,
)
from tval_ecu.config import (
    EcuConfig,
    EcuConfigError,
    check_particles,
    default_config,
    load_config,
    parse_policy,
    with_particles,
    with_policy,
)
from tval_ecu.core.controller.tval import POLICY_NAMES, TvalPolicy
from tval_ecu.core.vehicle import VehicleConfigError
from tval_ecu.runtime.app import EcuSetupError
from tval_ecu.version import version_text

INPUT_ERRORS = (
    ArgumentError,
    ScenarioError,
    CycleError,
    VehicleConfigError,
    BenchSetupError,
    LogFormatError,
    DbcError,
    EcuConfigError,
    EcuSetupError,
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tval-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version", version=version_text())
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario on the bench and write its results")
    run.add_argument(
        "--scenario", required=True, help="built-in scenario name or path to a .toml file"
    )
    run.add_argument("--out", type=Path, required=True, help="output folder")
    run.add_argument(
        "--ecu",
        choices=ECU_MODES,
        default="internal",
        help="internal (default): the ECU runs in this process on the bus; external: an ECU "
        "in another process (tval-ecu) on --interface/--channel, needs --realtime; none: "
        "no bus, the driver's torques go straight to the plant",
    )
    add_bus_arguments(run, note="; others need --realtime")
    run.add_argument(
        "--realtime",
        action="store_true",
        help="pace the bench on the wall clock and run the ECU on its own scheduler "
        "(default: lock-step on simulated time)",
    )
    run.add_argument(
        "--log",
        type=Path,
        default=None,
        help=f"bus log file, format from its suffix {'/'.join(LOG_FORMATS)} "
        "(default: OUT/bus.log; .mf4 needs asammdf)",
    )
    run.add_argument(
        "--duration", type=float, default=None, help="simulate only the first S seconds"
    )
    run.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    run.add_argument(
        "--ecu-config", type=Path, default=None, help="ECU configuration TOML (internal ECU)"
    )
    run.add_argument(
        "--dbc",
        type=Path,
        default=None,
        help="DBC file (default: $TVAL_DBC, else the packaged tval.dbc)",
    )
    run.add_argument(
        "--particles",
        type=int,
        default=None,
        help="particles of the internal ECU's estimator (default 10000); fewer is faster",
    )
    add_policy_argument(run, "internal ECU's controller: ")
    run.add_argument(
        "--baselines",
        action="store_true",
        help="also run the other two policies on the same scenario and seed (into "
        "OUT/baselines/POLICY) and put the three side by side in OUT/summary.json",
    )
    run.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    run.add_argument(
        "--quiet",
        action="store_true",
        help="no progress (a bar on a terminal, else a line per tenth of the run) and no summary",
    )
    rep = sub.add_parser(
        "replay",
        help="replay a logged CAN trace through the ECU (open loop) and compare its outputs",
    )
    rep.add_argument("log", type=Path, help="trace: .log .asc .blf .trc .csv .mf4 (or .gz)")
    rep.add_argument(
        "--dbc",
        type=Path,
        default=None,
        help="DBC file (default: $TVAL_DBC, else the packaged tval.dbc)",
    )
    rep.add_argument("--out", type=Path, default=None, help="output folder (default: none)")
    rep.add_argument(
        "--check",
        action="store_true",
        help="compare the replayed ECU frames with those in the log; exit 1 if they differ",
    )
    rep.add_argument(
        "--update-ref",
        type=Path,
        default=None,
        metavar="REF",
        help="write a new reference trace: the log with its ECU frames replaced by the replay",
    )
    rep.add_argument(
        "--sort", action="store_true", help="sort frames whose timestamps go backwards"
    )
    add_max_gap_argument(rep)
    rep.add_argument(
        "--ecu-config",
        type=Path,
        default=None,
        help="ECU configuration TOML (default: the log's LOG.ecu.json, else built-in)",
    )
    rep.add_argument("--particles", type=int, default=None, help="override the particle count")
    rep.add_argument(
        "--realtime",
        action="store_true",
        help="play the inputs onto --interface/--channel at their recorded pace, for an ECU "
        "running there (tval-ecu), and record what it sends (no --check)",
    )
    add_bus_arguments(rep)
    sub.add_parser("scenarios", help="list the built-in scenarios")
    rpt = sub.add_parser(
        "report",
        help="rebuild report.md and the figures of an existing run folder (and its baselines)",
    )
    rpt.add_argument("run_dir", type=Path, help="output folder of a run (with summary.json)")
    rpt.add_argument("--no-plots", action="store_true", help="only report.md, no PNG figures")
    camp = sub.add_parser(
        "campaign",
        help="run many scenarios x seeds x policies on Dask and write one table of results",
    )
    camp.add_argument("spec", type=Path, help="campaign spec (TOML, see sim_bench/campaign.py)")
    camp.add_argument("--out", type=Path, required=True, help="campaign folder")
    camp.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes of the embedded Dask LocalCluster, one thread each (default: the "
        "machine's cores)",
    )
    camp.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="submit to a running Dask scheduler (tcp://HOST:PORT) instead; its workers "
        "must see --out at the same path",
    )
    camp.add_argument(
        "--resume",
        action="store_true",
        help="go on with the campaign in --out: run only the runs without a complete "
        "summary (also the default when --out holds the same spec)",
    )
    camp.add_argument("--figures", action="store_true", help="each run's PNG figures too")
    camp.add_argument("--quiet", action="store_true", help="no progress bar or lines")
    crep = sub.add_parser(
        "campaign-report", help="rebuild campaign.md and its figures from a campaign's tables"
    )
    crep.add_argument("campaign_dir", type=Path, help="campaign folder (with campaign.parquet)")
    crep.add_argument("--no-plots", action="store_true", help="only campaign.md, no PNG figures")
    cmp = sub.add_parser("compare", help="print the headline figures of two runs side by side")
    cmp.add_argument("run_a", type=Path, help="output folder of a run (with summary.json)")
    cmp.add_argument("run_b", type=Path, help="output folder of another run")
    return parser


def _run(
    args: argparse.Namespace,
    stop: threading.Event,
    policy: TvalPolicy | None = None,
    out: Path | None = None,
) -> RunResult:
    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = dataclasses.replace(scenario, duration_s=args.duration)
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    on_terminal = sys.stderr.isatty()
    progress = not args.quiet and on_terminal
    lines = sys.stderr if not args.quiet and not on_terminal else None
    if args.ecu == "none":
        if args.log is not None or args.realtime:
            raise BenchSetupError("--ecu none has no bus: --log and --realtime need an ECU")
        return run_offline(scenario, progress=progress, stop=stop, progress_lines=lines)
    if policy is None and args.tval_policy is not None:
        policy = parse_policy(args.tval_policy, "--tval-policy")
    if args.ecu != "internal" and (policy is not None or args.baselines):
        raise BenchSetupError(
            "--tval-policy and --baselines configure the internal ECU (--ecu internal)"
        )
    config = None
    if args.ecu_config is not None or args.particles is not None or policy is not None:
        base = load_config(args.ecu_config) if args.ecu_config is not None else None
        config = with_policy(
            with_particles(
                base if base is not None else default_config(scenario.vehicle), args.particles
            ),
            policy,
        )
    db = load_database(args.dbc)
    if out is not None:
        log_path = out / "bus.log"
    else:
        log_path = args.log if args.log is not None else args.out / "bus.log"
    options = BusOptions(
        ecu=args.ecu,
        interface=args.interface,
        channel=args.channel,
        realtime=args.realtime,
        log_path=log_path,
        ecu_config=config,
    )
    return run_on_bus(scenario, options, db, progress=progress, stop=stop, progress_lines=lines)


def _check_run_args(args: argparse.Namespace) -> None:
    """The checks of ``run``'s own values, before the scenario is loaded or anything runs.

    Raises
    ------
    ScenarioError
        ``--duration`` or ``--seed`` out of range.
    EcuConfigError
        ``--particles`` out of range (also with ``--ecu none``, which has no estimator).
    ArgumentError
        ``--out`` or ``--log`` cannot be written (so that a run does not fail only once
        it has simulated, when it writes its results).
    """
    if args.duration is not None:
        check_duration_s(args.duration, "--duration")
    if args.seed is not None:
        check_seed(args.seed, "--seed")
    if args.particles is not None:
        check_particles(args.particles, "--particles")
    check_output_dir(args.out, "--out")
    if args.log is not None:
        check_output_file(args.log, "--log")


def _check_replay_args(args: argparse.Namespace) -> None:
    """The checks of ``replay``'s own values and output paths, before the trace is read.

    Raises
    ------
    EcuConfigError
        ``--particles`` out of range.
    ArgumentError
        ``--out`` or ``--update-ref`` cannot be written.
    """
    if args.particles is not None:
        check_particles(args.particles, "--particles")
    if args.out is not None:
        check_output_dir(args.out, "--out")
    if args.update_ref is not None:
        check_output_file(args.update_ref, "--update-ref")


def _campaign(args: argparse.Namespace) -> int:
    # Imported here: Dask and pyarrow take a second to import, and only campaigns need them.
    from sim_bench.campaign import CampaignError, load_spec, progress_printer, run_campaign
    from sim_bench.campaign_report import write_campaign_report

    try:
        if args.command == "campaign-report":
            files = write_campaign_report(args.campaign_dir, plots=not args.no_plots)
            print(f"wrote {len(files)} files to {args.campaign_dir}")
            return 0
        max_workers = 4 * (os.cpu_count() or 1)
        if args.workers is not None and not 1 <= args.workers <= max_workers:
            raise CampaignError(
                f"--workers {args.workers} must be in 1..{max_workers} (at most four per core "
                "of this machine: each worker is a process running one CPU-bound run)"
            )
        if args.workers is not None and args.scheduler is not None:
            raise CampaignError("--workers sizes the embedded cluster: not with --scheduler")
        check_output_dir(args.out, "--out")
        spec = load_spec(args.spec)
    except (CampaignError, ArgumentError, OSError) as exc:
        print(f"tval-bench: error: {exc}", file=sys.stderr)
        return 2
    bar: Any = None
    on_done: Callable[[dict[str, Any], int, int], None] | None = None
    on_start: Callable[[int, int], None] | None = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        failures = 0

        def start(skipped: int, total: int) -> None:
            nonlocal bar
            # initial: the runs complete before do not count in the rate (the ETA).
            bar = tqdm(total=total, initial=skipped, unit="run", desc=spec.name)

        def show(outcome: dict[str, Any], finished: int, total: int) -> None:
            nonlocal failures
            failures += outcome["status"] != "ok"
            bar.update(finished - bar.n)
            bar.set_postfix_str(f"{failures} failed", refresh=True)

        on_start, on_done = start, show
    elif not args.quiet:

        def start_line(skipped: int, total: int) -> None:
            print(
                f"{spec.name}: {total - skipped} runs to do ({skipped} of {total} complete "
                "before); a line as each one ends",
                file=sys.stderr,
                flush=True,
            )

        on_start, on_done = start_line, progress_printer()

    def _on_term(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt  # SIGTERM (a batch system's time limit) as Ctrl-C

    previous = signal.signal(signal.SIGTERM, _on_term)
    try:
        result = run_campaign(
            spec,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            figures=args.figures,
            on_done=on_done,
            on_start=on_start,
        )
    except CampaignError as exc:
        print(f"tval-bench: error: {exc}", file=sys.stderr)
        return 3 if str(exc).startswith("Dask scheduler") else 2
    except OSError as exc:
        print(f"tval-bench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tval-bench: interrupted before the campaign started", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar is not None:
            bar.close()
    failed = sum(1 for o in result.outcomes.values() if o["status"] != "ok")
    print(
        f"{spec.name}: {result.ran} runs now, {result.skipped} complete before, {failed} "
        f"failed, {len(spec.jobs) - len(result.outcomes)} not run; {result.wall_s:.1f} s; "
        f"tables in {args.out}"
    )
    if result.interrupted:
        return 130
    return 1 if failed else 0


def _read_replay_trace(args: argparse.Namespace, db: CanDatabase) -> Trace:
    """The trace to replay, with a warning on stderr for the lines it skipped."""
    trace = read_trace(args.log, db, sort=args.sort, max_gap_s=args.max_gap_s)
    if trace.skipped_lines:
        print(f"tval-bench: warning: {skipped_text(trace)}", file=sys.stderr)
    return trace


def _replay_config(args: argparse.Namespace) -> tuple[EcuConfig, str]:
    """The ECU configuration to replay with, and where it came from.

    Without ``--ecu-config`` and without the log's side file the built-in configuration
    is used, with a warning on stderr.
    """
    if args.ecu_config is not None:
        config, source = load_config(args.ecu_config), f"{args.ecu_config} (--ecu-config)"
    else:
        recorded = read_side_file(args.log)
        if recorded is None:
            name = side_file(args.log).name
            config, source = default_config(), f"built-in default (no {name})"
            print(
                f"tval-bench: warning: {args.log} has no {name} beside it: replaying with the "
                f"built-in ECU configuration, which need not be the one that logged it "
                f"(--ecu-config chooses one)",
                file=sys.stderr,
            )
        else:
            config, source = recorded, str(side_file(args.log))
    if args.particles is not None:
        source += f", --particles {args.particles}"
    return with_particles(config, args.particles), source


def _interrupted(s: dict[str, Any]) -> int:
    """Say on stderr that a replay was interrupted and how far it got; return 130."""
    until = s.get("replayed_until_s")
    where = "before its first cycle" if until is None else f"at t = {until:.6f} s"
    print(f"tval-bench: interrupted {where}: the results cover the part replayed", file=sys.stderr)
    return 130


def _replay(args: argparse.Namespace) -> int:
    db = load_database(args.dbc)
    stop = threading.Event()
    if args.realtime:
        if args.check or args.update_ref is not None:
            raise BenchSetupError(
                "--realtime replays are not bit-exact: --check and --update-ref need simulated time"
            )
        trace = _read_replay_trace(args, db)
        with stop_on_signals(stop):
            result = replay_realtime(trace, db, args.interface, args.channel, stop=stop)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            write_outputs(args.out / "replay.log", result.outputs)
            write_summary(args.out / "summary.json", result.summary)
        s = result.summary
        print(
            f"played {s['input_frames_sent']} input frames onto {args.interface}:"
            f"{args.channel} ({s['input_frames_late_over_1ms']} late by over 1 ms); "
            f"recorded {s['output_frames']} ECU frames"
        )
        return _interrupted(s) if s["interrupted"] else 0
    trace = _read_replay_trace(args, db)
    config, source = _replay_config(args)
    with stop_on_signals(stop):
        result = replay(trace, db, config, check=args.check, config_source=source, stop=stop)
    s = result.summary
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_outputs(args.out / "replay.log", result.outputs)
        write_summary(args.out / "summary.json", s)
    if args.update_ref is not None:
        if s["interrupted"]:
            print(f"tval-bench: not writing {args.update_ref}: the replay was interrupted")
        else:
            n = write_reference(args.update_ref, trace, result.outputs, config, db)
            print(f"wrote reference {args.update_ref} ({n} frames)")
    print(
        f"replayed {s['input_frames_fed']} input frames in {s['ecu_cycles']} ECU cycles: "
        f"{s['output_frames']} output frames ({s['foreign_frames']} foreign and "
        f"{s['dlc_mismatch_frames']} wrong-length frames ignored, {s['skipped_lines']} "
        f"lines skipped); ECU configuration: {source}"
    )
    code = 0
    if args.check:
        compared = s.get("logged_output_frames_compared", s["logged_output_frames"])
        if result.divergence is None:
            print(f"identical: {compared} ECU frames match the log")
        else:
            print(f"DIFFERENT: {s['differing_frames']} frames differ; first: {result.divergence}")
            code = 1
    return _interrupted(s) if s["interrupted"] else code


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (module docstring)."""
    try:
        return _main(argv)
    except BrokenPipeError:
        return quiet_broken_pipe()


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "scenarios":
        print("\n".join(builtin_scenarios()))
        return 0
    if args.command == "compare":
        try:
            rows = [read_summary(args.run_a), read_summary(args.run_b)]
        except SummaryError as exc:
            print(f"tval-bench: error: {exc}", file=sys.stderr)
            return 2
        print(compare_table(rows, [str(args.run_a), str(args.run_b)]))
        return 0
    if args.command == "report":
        try:
            files = report_from_dir(args.run_dir, plots=not args.no_plots)
        except (SummaryError, OSError) as exc:
            print(f"tval-bench: error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {len(files)} files to {args.run_dir}")
        return 0
    if args.command in ("campaign", "campaign-report"):
        return _campaign(args)
    if args.command == "replay":
        try:
            _check_replay_args(args)
            return _replay(args)
        except (*INPUT_ERRORS, TraceError) as exc:
            print(f"tval-bench: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("tval-bench: interrupted before the replay started", file=sys.stderr)
            return 130
        except BusOpenError as exc:
            print(f"tval-bench: error: {exc}", file=sys.stderr)
            return 3
    # SIGINT and SIGTERM end the run at the next tick boundary, so the bus log and the
    # counts stay consistent (frames logged == frames sent).
    stop = threading.Event()
    baselines: dict[str, RunResult] = {}
    try:
        with stop_on_signals(stop):
            _check_run_args(args)
            result = _run(args, stop)
            if args.baselines and not result.summary["interrupted"]:
                main_policy = result.summary["tval_policy"]
                for name in POLICY_NAMES:
                    if name == main_policy or stop.is_set():
                        continue
                    out = args.out / "baselines" / name
                    out.mkdir(parents=True, exist_ok=True)
                    baselines[name] = _run(args, stop, TvalPolicy(name), out)
                    run = baselines[name]
                    write_run(run, out)
                    write_report(out, run.timeseries, run.summary, plots=not args.no_plots)
                result.summary["comparison"] = comparison(
                    result.summary, {name: r.summary for name, r in baselines.items()}
                )
    except INPUT_ERRORS as exc:
        print(f"tval-bench: error: {exc}", file=sys.stderr)
        return 2
    except BusOpenError as exc:
        print(f"tval-bench: error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("tval-bench: interrupted before the first tick", file=sys.stderr)
        return 130
    if result.summary["interrupted"]:
        # Ctrl-C or SIGTERM: what ran is written, marked interrupted, without plots.
        write_run(result, args.out)
        print(
            f"tval-bench: interrupted after {result.summary['sim_s']:.2f} s simulated; the bus "
            f"log was closed complete and {args.out / 'summary.json'} says interrupted",
            file=sys.stderr,
        )
        return 130
    files = write_run(result, args.out)
    files += write_report(
        args.out,
        result.timeseries,
        result.summary,
        {name: (r.timeseries, r.summary) for name, r in baselines.items()},
        plots=not args.no_plots,
    )
    if not args.quiet:
        s = result.summary
        print(
            f"{s['scenario']} (ecu {s['ecu']}): {s['sim_s']:.1f} s simulated in "
            f"{s['wall_s']:.2f} s ({s['real_time_factor']:.0f}x real time); speed error max "
            f"{s['speed_error_max_kmh']:.2f} km/h; mean power {s['mean_power_kw']:.2f} kW "
            f"({s['mean_power_regen_kw']:.2f} kW with regeneration)"
        )
        bus = s.get("bus")
        if bus is not None:
            print(
                f"bus: {bus['frames_logged']} frames logged to {bus['log']}; ECU cycles "
                f"{bus.get('ecu_cycles', 'n/a')}, MCU fallback {bus['mcu_fallback_s']:.2f} s"
            )
        tval = s.get("tval")
        if tval is not None:
            errors = ", ".join(
                f"{name} {err:.1f} %"
                for name, err in tval["d_error_end_abs_max_pct_by_surface"].items()
            )
            print(
                f"TVAL ({s['tval_policy']}): {tval['cycles_reaching_full_weight']} learning "
                f"cycles, {tval['active_time_s']:.1f} s active; largest D error at a cycle's "
                f"end: {errors or 'none'}"
            )
        for name, row in s.get("comparison", {}).items():
            ratio = row.get("power_ratio_vs_passive")
            print(
                f"  {name:>9}: mean power {row['mean_power_kw']:.2f} kW "
                f"({row['mean_power_regen_kw']:.2f} kW with regeneration)"
                + ("" if ratio is None else f", {ratio:.2f} x passive")
            )
        print(f"wrote {len(files)} files to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
