"""Campaigns: many bench runs on a Dask cluster, one table of results.

``tval-bench campaign SPEC.toml --out DIR [--workers N] [--scheduler ADDRESS] [--resume]``

.. code-block:: toml

    [campaign]
    name = "holdout"
    seeds = [1, 2, 3]            # or seeds = { first = 1, count = 50 }
    particles = 2000             # optional overrides applied to every run
    duration_s = 120.0
    policies = ["regulated"]     # any of regulated, passive, always_on
    [[scenario]]
    name = "eudc-mixed"          # a built-in scenario ...
    [[scenario]]
    file = "my-surfaces.toml"    # ... or a scenario file (relative to the spec)

The runs are the product scenarios x seeds x policies. Each has a stable id, the first
16 hex digits of the SHA-256 of its full configuration: the scenario file's text (and
that of the cycle file it names), the seed, the overrides, the policy and the package
version. Each run does what ``tval-bench run`` does (the ECU in the loop on the virtual
bus, lock-step), in a Dask worker, and writes ``DIR/runs/<id>/``: ``timeseries.npz``,
``bus.log`` with its side file, ``report.md`` (figures with ``--figures``) and, last,
``summary.json``, the mark of a complete run. The worker returns the summary only.

Without ``--scheduler`` the command starts a ``distributed.LocalCluster`` of
``--workers`` processes (default: the machine's cores), one thread each, and closes it at
the end. With ``--scheduler tcp://HOST:PORT`` it submits to a running cluster (``dask
scheduler`` and ``dask worker``, or one that ``dask-jobqueue`` starts on Slurm or PBS);
every worker must then see ``DIR`` at the same path (a shared file system).

Results: ``DIR/campaign.parquet`` and ``.csv`` (:data:`RUN_COLUMNS`, one row per run),
``DIR/cycles.parquet`` and ``.csv`` (:data:`CYCLE_COLUMNS`, one row per learning cycle of
every run), rows ordered by id, and ``DIR/campaign.md`` (:mod:`sim_bench.campaign_report`).
A failed run is a row with status ``failed`` and its error; the others go on. When
``DIR`` already holds this spec's campaign, runs whose folder has a complete summary are
not run again, failed ones are (``--resume`` says so explicitly; ``--figures`` then draws
only the runs that run); a different spec in ``DIR`` is refused, and so is a folder
another campaign process holds (``DIR/.lock``). Each attempt writes into a fresh folder
put in place when it ends, so no file of an earlier attempt stays. Ctrl-C (or SIGTERM)
cancels what is left and writes the tables of what finished. Every scenario file is
checked when the spec is read, as ``tval-bench run`` checks it, but for a cycle file it
cannot read, which is that run's failure.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import time
import tomllib
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from sim_bench.learning import COVERAGE_Z
from sim_bench.report import SummaryError, read_summary, write_report
from sim_bench.scenario import (
    MAX_SEED,
    ScenarioError,
    builtin_scenario_text,
    builtin_scenarios,
    check_duration_s,
    parse_scenario,
)
from tval_ecu.config import EcuConfigError, default_config, with_particles
from tval_ecu.tomlfile import TOO_DEEP
from tval_ecu.version import package_version

#: Spec keys of ``[campaign]``.
_CAMPAIGN_KEYS: Final = ("name", "seeds", "particles", "duration_s", "policies")
#: The most runs a campaign lists (scenarios x seeds x policies): each is a job and a row,
#: so a larger product is refused before the jobs are built.
MAX_RUNS: Final = 100_000
#: TVAL policies a campaign may run.
POLICIES: Final = ("regulated", "passive", "always_on")
#: Built-in surfaces with a D-error column of their own; other surfaces go to "custom".
TABLE_SURFACES: Final = ("dry", "wet", "snow", "ice")

#: Columns of ``campaign.parquet``: (name, Arrow type).
RUN_COLUMNS: Final[tuple[tuple[str, pa.DataType], ...]] = (
    ("id", pa.string()),
    ("scenario", pa.string()),
    ("scenario_file", pa.string()),
    ("seed", pa.int64()),
    ("policy", pa.string()),
    ("particles", pa.int64()),
    ("duration_s", pa.float64()),
    ("status", pa.string()),
    ("error", pa.string()),
    ("wall_s", pa.float64()),
    ("worker_s", pa.float64()),
    ("sim_s", pa.float64()),
    ("speed_error_max_kmh", pa.float64()),
    ("speed_error_rms_kmh", pa.float64()),
    ("mean_power_kw", pa.float64()),
    ("mean_power_regen_kw", pa.float64()),
    ("d_error_max_pct", pa.float64()),
    *((f"d_error_{s}_pct", pa.float64()) for s in (*TABLE_SURFACES, "custom")),
    ("cycles", pa.int64()),
    ("cycles_full_weight", pa.int64()),
    ("cycles_within_5pct", pa.int64()),
    ("z_mean_square", pa.float64()),
    ("z_abs_max", pa.float64()),
    ("coverage_68_pct", pa.float64()),
    ("coverage_90_pct", pa.float64()),
    ("coverage_95_pct", pa.float64()),
    ("stop_dist_optimistic_pct", pa.float64()),
    ("accel_error_active_rms_m_s2", pa.float64()),
    ("accel_error_active_peak_m_s2", pa.float64()),
    ("identified_after_full_median_s", pa.float64()),
    # The belief's calibration, bounds and change detection (sim_bench/learning.py; null
    # where the run's summary has no such figure): the interval coverage at the ends of
    # the cycles reaching w1 = 1; over the moving time, the true D below the published
    # 5 % quantile, within the 5 % to 95 % quantiles, the belief flagged at the prior
    # box's edge, the road's Magic Formula outside the prior box (%); the moving time
    # itself (s); the silent road changes, those missed and the median delay of their
    # detection (missed ones infinite: null if the median is); the false alarms, and per
    # 1,000 s of moving time; the detections attributed to sensor-visible changes.
    *((f"coverage_{name}_cycle_end_pct", pa.float64()) for name in COVERAGE_Z),
    ("d_below_p05_pct", pa.float64()),
    ("quantile_90_coverage_pct", pa.float64()),
    ("prior_edge_pct", pa.float64()),
    ("truth_outside_prior_pct", pa.float64()),
    ("moving_time_s", pa.float64()),
    ("silent_changes", pa.int64()),
    ("silent_changes_missed", pa.int64()),
    ("silent_change_delay_median_s", pa.float64()),
    ("change_false_alarms", pa.int64()),
    ("change_false_alarms_per_1000_s", pa.float64()),
    ("visible_change_detections", pa.int64()),
    ("ecu_step_errors", pa.int64()),
    ("frames_lost", pa.int64()),
    ("tval_package", pa.string()),
    ("tval_git_commit", pa.string()),
)
#: The last columns of ``cycles.parquet``, float64 (None where not a finite number):
#: (column, key of the learning cycle in the run's ``summary.json``, ``tval.cycles``).
_CYCLE_VALUES: Final = (
    ("speed_m_s", "speed_end_m_s"),
    ("d_true", "d_true"),
    ("d_est", "d_end"),
    ("d_std", "d_std_end"),
    ("d_error_pct", "d_error_end_pct"),
    ("d_error_over_std", "d_error_over_std_end"),
    ("fmax_rear_error_over_std", "fmax_rear_error_over_std"),
    ("identified_after_full_s", "identified_after_full_s"),
    ("stop_dist_published_m", "stop_dist_min_end_m"),
    ("stop_dist_true_m", "stop_dist_true_end_m"),
    ("d_p05", "d_p05_end"),
    ("d_p95", "d_p95_end"),
)
#: Columns of ``cycles.parquet``.
CYCLE_COLUMNS: Final[tuple[tuple[str, pa.DataType], ...]] = (
    ("run_id", pa.string()),
    ("scenario", pa.string()),
    ("seed", pa.int64()),
    ("policy", pa.string()),
    ("t_start_s", pa.float64()),
    ("t_end_s", pa.float64()),
    ("full_weight", pa.bool_()),
    ("surface", pa.string()),
    *((column, pa.float64()) for column, _ in _CYCLE_VALUES),
)
#: Columns that depend on the machine (left out when two campaigns' tables are compared):
#: the run's simulation alone, and all the worker spent on it (reading the scenario,
#: simulating, writing the folder; None for a run complete before this invocation).
WALL_COLUMNS: Final = ("wall_s", "worker_s")


class CampaignError(ValueError):
    """A campaign spec or output folder that cannot be used; the message says which key."""


@dataclass(frozen=True, slots=True)
class RunJob:
    """One run of a campaign, everything a worker needs (picklable, paths absolute)."""

    id: str
    scenario: str
    scenario_text: str
    scenario_source: str
    scenario_dir: str
    seed: int
    policy: str
    particles: int | None
    duration_s: float | None


@dataclass(frozen=True, slots=True)
class CampaignSpec:
    """A checked spec: its name, its text (kept in the output folder) and its runs."""

    name: str
    text: str
    jobs: tuple[RunJob, ...]


# -- the spec ---------------------------------------------------------------------------


def load_spec(path: Path) -> CampaignSpec:
    """Read and check a campaign spec (module docstring); raise :class:`CampaignError`."""
    try:
        text = path.read_text("utf-8")
    except FileNotFoundError:
        raise CampaignError(f"campaign spec {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"campaign spec {str(path)!r} cannot be read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise CampaignError(f"{path}: not valid TOML: {TOO_DEEP}") from None
    return parse_spec(data, text, path.parent, str(path))


def parse_spec(data: Mapping[str, Any], text: str, base: Path, src: str) -> CampaignSpec:
    """Check parsed TOML (:func:`load_spec`); scenario files are read, not yet parsed."""
    unknown = [k for k in data if k not in ("campaign", "scenario")]
    if unknown:
        raise CampaignError(f"{src}: unknown table {unknown[0]!r}; allowed: campaign, scenario")
    table = data.get("campaign")
    if not isinstance(table, Mapping):
        raise CampaignError(f"{src}: missing table [campaign]")
    for key in table:
        if key not in _CAMPAIGN_KEYS:
            raise CampaignError(
                f"{src}: unknown key campaign.{key!r}; allowed keys: {', '.join(_CAMPAIGN_KEYS)}"
            )
    name = table.get("name")
    if not isinstance(name, str) or not name:
        raise CampaignError(f"{src}: campaign.name is missing (a non-empty string)")
    seeds = _seeds(table.get("seeds"), src)
    particles = table.get("particles")
    if particles is not None:
        if isinstance(particles, bool) or not isinstance(particles, int):
            raise CampaignError(f"{src}: campaign.particles = {particles!r} must be an integer")
        try:
            with_particles(default_config(), particles)
        except EcuConfigError as exc:
            raise CampaignError(f"{src}: campaign.particles: {exc}") from None
    duration = table.get("duration_s")
    if duration is not None:
        try:
            duration = check_duration_s(duration, f"{src}: campaign.duration_s")
        except ScenarioError as exc:
            raise CampaignError(str(exc)) from None
    policies = table.get("policies", ["regulated"])
    if (
        not isinstance(policies, list)
        or not policies
        or any(p not in POLICIES for p in policies)
        or len(set(policies)) != len(policies)
    ):
        raise CampaignError(
            f"{src}: campaign.policies = {policies!r} must be a list of distinct names "
            f"from {', '.join(POLICIES)}"
        )
    entries = data.get("scenario")
    if not isinstance(entries, list) or not entries:
        raise CampaignError(f"{src}: no [[scenario]] entries (name = built-in, or file = path)")
    scenarios = [_scenario_entry(e, i, base, src) for i, e in enumerate(entries)]
    labels = [label for label, *_ in scenarios]
    for label in labels:
        if labels.count(label) > 1:
            raise CampaignError(
                f"{src}: two [[scenario]] entries are named {label!r} (their scenario files' "
                "name): the tables tell runs apart by it"
            )
    n_runs = len(scenarios) * len(seeds) * len(policies)
    if n_runs > MAX_RUNS:
        raise CampaignError(
            f"{src}: {len(scenarios)} scenarios x {len(seeds)} seeds x {len(policies)} policies "
            f"= {n_runs} runs; a campaign holds at most {MAX_RUNS}"
        )
    jobs = []
    for label, scen_text, source, folder in scenarios:
        for seed in seeds:
            for policy in policies:
                config = {
                    "scenario": scen_text,
                    "cycle_file": _cycle_file_digest(scen_text, Path(folder)),
                    "seed": seed,
                    "policy": policy,
                    "particles": particles,
                    "duration_s": duration,
                    "version": package_version(),
                }
                digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
                jobs.append(
                    RunJob(
                        digest[:16],
                        label,
                        scen_text,
                        source,
                        folder,
                        seed,
                        policy,
                        particles,
                        duration,
                    )
                )
    ids = [j.id for j in jobs]
    if len(set(ids)) != len(ids):
        raise CampaignError(f"{src}: the same run is listed twice (a scenario given twice?)")
    return CampaignSpec(name, text, tuple(sorted(jobs, key=lambda j: j.id)))


def _seeds(value: object, src: str) -> tuple[int, ...]:
    def ok(s: object) -> bool:
        return isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_SEED

    if isinstance(value, list) and value and all(ok(s) for s in value):
        if len(set(value)) != len(value):
            raise CampaignError(f"{src}: campaign.seeds lists a seed twice: {value}")
        return tuple(int(s) for s in value)
    if isinstance(value, Mapping) and set(value) == {"first", "count"}:
        first, count = value["first"], value["count"]
        if isinstance(count, int) and count > MAX_RUNS:
            raise CampaignError(
                f"{src}: campaign.seeds.count = {count} is more than a campaign's {MAX_RUNS} runs"
            )
        if ok(first) and ok(count) and count >= 1 and first + count - 1 <= MAX_SEED:
            return tuple(range(int(first), int(first) + int(count)))
    raise CampaignError(
        f"{src}: campaign.seeds = {value!r} must be a non-empty list of integers in "
        f"0..{MAX_SEED} or {{ first = N, count = M }}"
    )


def _scenario_entry(entry: object, i: int, base: Path, src: str) -> tuple[str, str, str, str]:
    """(label, TOML text, source name, folder for relative paths) of one [[scenario]]."""
    where = f"scenario[{i}]"
    if not isinstance(entry, Mapping) or set(entry) - {"name", "file"} or len(entry) != 1:
        raise CampaignError(f"{src}: {where} needs exactly one of name (built-in) or file")
    if "name" in entry:
        name = entry["name"]
        names = builtin_scenarios()
        if name not in names:
            raise CampaignError(
                f"{src}: {where}.name = {name!r} is not a built-in scenario ({', '.join(names)})"
            )
        text, source, folder = builtin_scenario_text(str(name))
        return str(name), text, source, str(folder)
    file = entry["file"]
    if not isinstance(file, str):
        raise CampaignError(f"{src}: {where}.file must be a path string")
    path = (base / file).resolve()
    try:
        text = path.read_text("utf-8")
        data = tomllib.loads(text)
    except FileNotFoundError:
        raise CampaignError(f"{src}: {where}.file {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CampaignError(f"{src}: {where}.file {str(path)!r}: {exc}") from None
    label = data.get("name") if isinstance(data.get("name"), str) else path.stem
    _check_scenario(data, str(path), path.parent, f"{src}: {where}")
    return str(label), text, str(path), str(path.parent)


def _check_scenario(data: Mapping[str, Any], source: str, folder: Path, where: str) -> None:
    """Refuse a scenario file the bench would refuse, but for a cycle file it cannot read.

    A missing or unreadable cycle file is the run's failure (a row with its error), as a
    file that may appear on a cluster's shared folder later; every other error in the
    scenario is the spec's.
    """
    try:
        parse_scenario(data, source, folder)
    except ScenarioError as exc:
        cycle = data.get("cycle")
        file = cycle.get("file") if isinstance(cycle, Mapping) else None
        if isinstance(file, str) and not (folder / file).is_file():
            return
        raise CampaignError(f"{where}: {exc}") from None


def _cycle_file_digest(text: str, folder: Path) -> str | None:
    """SHA-256 of the cycle file a scenario names (None: a built-in cycle or none found)."""
    try:
        cycle = tomllib.loads(text).get("cycle", {})
    except tomllib.TOMLDecodeError:
        return None
    file = cycle.get("file") if isinstance(cycle, Mapping) else None
    if not isinstance(file, str):
        return None
    try:
        return hashlib.sha256((folder / file).read_bytes()).hexdigest()
    except OSError:
        return "unreadable"


# -- one run, in a worker ---------------------------------------------------------------


def execute_run(job: RunJob, runs_dir: str, figures: bool = False) -> dict[str, Any]:
    """Run one job as ``tval-bench run`` would, write its folder, return its outcome.

    Returns ``{"id", "status": "ok", "summary"}`` or ``{"id", "status": "failed",
    "error"}``: an error in the run is the run's result, never the worker's.
    """
    # Imported here: a worker process imports the bench (and compiles or loads the
    # ECU's kernels) at its first run, not when the scheduler unpickles the function.
    from sim_bench.bus_link import BusOptions
    from sim_bench.report import write_summary
    from sim_bench.runner import run_on_bus
    from tval_ecu.config import default_config, parse_policy, with_particles, with_policy

    t0 = time.perf_counter()
    final = Path(runs_dir) / job.id
    # A fresh folder per attempt, put in place when the attempt ends: no file of an
    # earlier attempt stays beside this one's, and a run still going on a remote worker
    # after a Ctrl-C does not write into the folder of its rerun.
    out = Path(runs_dir) / f".{job.id}.{uuid.uuid4().hex}"
    try:
        out.mkdir(parents=True)
        scenario = parse_scenario(
            tomllib.loads(job.scenario_text), job.scenario_source, Path(job.scenario_dir)
        )
        scenario = dataclasses.replace(scenario, seed=job.seed)
        if job.duration_s is not None:
            scenario = dataclasses.replace(scenario, duration_s=job.duration_s)
        config = with_policy(
            with_particles(default_config(scenario.vehicle), job.particles),
            parse_policy(job.policy, "campaign.policies"),
        )
        result = run_on_bus(scenario, BusOptions(log_path=out / "bus.log", ecu_config=config))
        summary = {**result.summary, "campaign_run_id": job.id}
        np.savez_compressed(out / "timeseries.npz", **result.timeseries)  # type: ignore[arg-type]
        write_report(out, result.timeseries, summary, plots=figures)
        write_summary(out / "summary.json", summary)  # last: the run is complete
        outcome: dict[str, Any] = {"id": job.id, "status": "ok", "summary": read_summary(out)}
    except Exception as exc:
        message = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(OSError):
            out.mkdir(parents=True, exist_ok=True)
            (out / "error.txt").write_text(message + "\n\n" + traceback.format_exc(), "utf-8")
        outcome = {"id": job.id, "status": "failed", "error": message}
    with contextlib.suppress(OSError):
        shutil.rmtree(final, ignore_errors=True)
        out.rename(final)
    outcome["worker_s"] = time.perf_counter() - t0
    return outcome


# -- the campaign -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CampaignResult:
    """What a campaign did: outcomes by id, how many ran now, and whether it was cut short."""

    outcomes: dict[str, dict[str, Any]]
    ran: int
    skipped: int
    interrupted: bool
    wall_s: float


def prepare_folder(spec: CampaignSpec, out: Path, resume: bool) -> dict[str, dict[str, Any]]:
    """Create or check ``out``; return the outcomes of runs already complete in it.

    Raises
    ------
    CampaignError
        ``out`` holds another campaign, or ``--resume`` finds no campaign there.
    """
    marker = out / "campaign.json"
    ids = [j.id for j in spec.jobs]
    if marker.is_file():
        try:
            previous = json.loads(marker.read_text("utf-8"))
        except (OSError, ValueError, RecursionError) as exc:
            raise CampaignError(f"{marker} cannot be read: {exc}") from None
        if not isinstance(previous, dict) or not isinstance(previous.get("run_ids"), list):
            raise CampaignError(f"{marker} is not a campaign's record: choose another --out")
        if previous["run_ids"] != ids:
            same_name = previous.get("name") == spec.name
            raise CampaignError(
                f"{out} holds another campaign ({previous.get('name')!r}, "
                f"{len(previous['run_ids'])} runs"
                + (
                    ": the same name, but the run ids differ (the spec, a scenario or cycle "
                    "file, or the package version changed)"
                    if same_name
                    else ""
                )
                + "); choose another --out"
            )
    elif resume:
        raise CampaignError(f"--resume: {out} holds no campaign (no campaign.json)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.toml").write_text(spec.text, "utf-8")
    marker.write_text(
        json.dumps({"name": spec.name, "run_ids": ids, "tval": package_version()}, indent=1),
        "utf-8",
    )
    return complete_runs(spec.jobs, out)


def complete_runs(jobs: Sequence[RunJob], out: Path) -> dict[str, dict[str, Any]]:
    """Outcomes of the jobs whose folder holds a complete, readable summary."""
    done: dict[str, dict[str, Any]] = {}
    for job in jobs:
        folder = out / "runs" / job.id
        if (folder / "summary.json").is_file():
            try:
                summary = read_summary(folder)
            except SummaryError:
                continue
            if not summary.get("interrupted", False):
                done[job.id] = {"id": job.id, "status": "ok", "summary": summary}
    return done


def run_campaign(
    spec: CampaignSpec,
    out: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    figures: bool = False,
    on_done: Callable[[dict[str, Any], int, int], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
) -> CampaignResult:
    """Run the spec's missing runs on Dask and write the tables (module docstring).

    Parameters
    ----------
    spec, out
        The campaign and its output folder.
    workers
        Processes of the embedded ``LocalCluster`` (default: the cores this process may
        use).
    scheduler
        Address of a running Dask scheduler instead (``tcp://HOST:PORT``).
    resume, figures
        As the command's options.
    on_done
        Called with each finished run's outcome, the number finished and the total.
    on_start
        Called once with the number of runs already complete and the total.

    Raises
    ------
    CampaignError
        The folder cannot be used (another campaign, locked by another process), or the
        scheduler cannot be reached.
    """
    from distributed import as_completed

    t0 = time.perf_counter()
    out = out.absolute()  # not resolve(): the path other nodes mount
    outcomes = prepare_folder(spec, out, resume)
    lock = _lock_folder(out)
    try:
        skipped = len(outcomes)
        if on_start is not None:
            on_start(skipped, len(spec.jobs))
        todo = [j for j in spec.jobs if j.id not in outcomes]
        ran = 0
        interrupted = False
        # A token per invocation in the task keys: two campaigns of one spec on a shared
        # scheduler are two sets of tasks, not one.
        token = uuid.uuid4().hex[:8]
        try:
            if todo:
                with _client(scheduler, workers) as client:
                    futures = {
                        client.submit(
                            execute_run,
                            job,
                            str(out / "runs"),
                            figures,
                            key=f"tval-run-{job.id}-{token}",
                            pure=False,
                        ): job
                        for job in todo
                    }
                    try:
                        for future in as_completed(list(futures)):
                            job = futures[future]
                            try:
                                outcome = future.result()
                            except Exception as exc:  # a worker died (KilledWorker, ...)
                                outcome = {
                                    "id": job.id,
                                    "status": "failed",
                                    "error": f"worker: {type(exc).__name__}: {exc}",
                                }
                            outcomes[job.id] = outcome
                            ran += 1
                            if on_done is not None:
                                on_done(outcome, skipped + ran, len(spec.jobs))
                    except KeyboardInterrupt:
                        interrupted = True
                        client.cancel(list(futures))
        except KeyboardInterrupt:  # during the cluster's start or shut-down
            interrupted = True
        with _signals_ignored():
            if interrupted:
                # Runs that completed while the interrupt arrived are complete: count them.
                for job_id, outcome in complete_runs(todo, out).items():
                    outcomes.setdefault(job_id, outcome)
            write_tables(spec, outcomes, out)
            from sim_bench.campaign_report import write_campaign_report

            write_campaign_report(out)
    finally:
        lock.close()
    return CampaignResult(outcomes, ran, skipped, interrupted, time.perf_counter() - t0)


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int | None) -> Iterator[Any]:
    """A Dask client: of a running scheduler, or of an embedded LocalCluster."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, ValueError, TypeError) as exc:
            raise CampaignError(f"Dask scheduler {scheduler}: {exc}") from None
        with client:
            if not client.scheduler_info().get("workers"):
                print(
                    f"tval-bench: the Dask scheduler {scheduler} has no workers yet; the runs "
                    "wait for them",
                    file=sys.stderr,
                )
            yield client
        return
    n = workers if workers is not None else len(os.sched_getaffinity(0))
    # memory_limit=0: no nanny kills a run for its memory (tval-bench run would finish it).
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        memory_limit=0,
        silence_logs=40,
    )
    try:
        with Client(cluster) as client:
            yield client
    finally:
        with _signals_ignored():
            cluster.close()


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored (a second Ctrl-C must not cut the tables short)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class _FolderLock:
    def __init__(self, fd: int) -> None:
        self._fd = fd

    def close(self) -> None:
        os.close(self._fd)


def _lock_folder(out: Path) -> _FolderLock:
    """An exclusive lock on the campaign folder (``DIR/.lock``) for this process."""
    import fcntl

    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise CampaignError(f"{out} is in use by another tval-bench campaign") from None
    return _FolderLock(fd)


# -- the tables -------------------------------------------------------------------------


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


def _int(x: Any) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) else None


def run_row(job: RunJob, outcome: dict[str, Any] | None) -> dict[str, Any]:
    """One row of ``campaign.parquet`` (:data:`RUN_COLUMNS`)."""
    row: dict[str, Any] = {name: None for name, _ in RUN_COLUMNS}
    row.update(
        id=job.id,
        scenario=job.scenario,
        scenario_file=job.scenario_source,
        seed=job.seed,
        policy=job.policy,
        particles=job.particles if job.particles is not None else _default_particles(),
        duration_s=job.duration_s,
    )
    if outcome is None:
        row.update(status="not run", error="the campaign was interrupted before this run completed")
        return row
    row["worker_s"] = _num(outcome.get("worker_s"))
    if outcome["status"] != "ok":
        row.update(status="failed", error=outcome.get("error"))
        return row
    s = outcome["summary"]
    bus = s.get("bus", {})
    tval = s.get("tval") or {}
    by_surface = tval.get("d_error_end_abs_max_pct_by_surface") or {}
    by_surface = {k: v for k, v in by_surface.items() if isinstance(v, int | float)}
    custom = [v for k, v in by_surface.items() if k not in TABLE_SURFACES]
    full = [
        c
        for c in tval.get("cycles", [])
        if c.get("t_full_s") is not None and isinstance(c.get("d_error_end_pct"), int | float)
    ]
    cover = tval.get("d_interval_coverage_pct") or {}
    acc = tval.get("accel_error_active_m_s2") or {}
    version = s.get("tval_version") or {}
    row.update(
        status="ok",
        wall_s=_num(s.get("wall_s")),
        sim_s=_num(s.get("sim_s")),
        speed_error_max_kmh=_num(s.get("speed_error_max_kmh")),
        speed_error_rms_kmh=_num(s.get("speed_error_rms_kmh")),
        mean_power_kw=_num(s.get("mean_power_kw")),
        mean_power_regen_kw=_num(s.get("mean_power_regen_kw")),
        d_error_max_pct=_num(max(by_surface.values())) if by_surface else None,
        d_error_custom_pct=_num(max(custom)) if custom else None,
        cycles=int(tval.get("cycle_count") or 0),
        cycles_full_weight=len(full),
        cycles_within_5pct=sum(1 for c in full if abs(c["d_error_end_pct"]) <= 5.0),
        z_mean_square=_num(tval.get("fmax_rear_error_over_std_mean_square")),
        z_abs_max=_num(tval.get("fmax_rear_error_over_std_abs_max")),
        coverage_68_pct=_num(cover.get("68")),
        coverage_90_pct=_num(cover.get("90")),
        coverage_95_pct=_num(cover.get("95")),
        stop_dist_optimistic_pct=_num(tval.get("stop_dist_min_optimistic_pct")),
        accel_error_active_rms_m_s2=_num(acc.get("rms")),
        accel_error_active_peak_m_s2=_num(acc.get("peak")),
        identified_after_full_median_s=_num(tval.get("identified_after_full_median_s")),
        d_below_p05_pct=_num(tval.get("d_below_p05_pct")),
        quantile_90_coverage_pct=_num(tval.get("d_quantile_90_coverage_pct")),
        prior_edge_pct=_num(tval.get("prior_edge_pct")),
        truth_outside_prior_pct=_num(tval.get("truth_outside_prior_pct")),
        moving_time_s=_num(tval.get("moving_time_s")),
        silent_changes=_int(tval.get("silent_change_count")),
        silent_changes_missed=_int(tval.get("silent_change_missed_count")),
        silent_change_delay_median_s=_num(tval.get("silent_change_delay_median_s")),
        change_false_alarms=_int(tval.get("change_false_alarm_count")),
        change_false_alarms_per_1000_s=_num(tval.get("change_false_alarms_per_1000_s")),
        visible_change_detections=_int(tval.get("visible_change_detection_count")),
        ecu_step_errors=bus.get("ecu_step_errors"),
        frames_lost=bus.get("frames_lost"),
        tval_package=version.get("package"),
        tval_git_commit=version.get("git_commit"),
    )
    for surface in TABLE_SURFACES:
        row[f"d_error_{surface}_pct"] = _num(by_surface.get(surface))
    cover_end = tval.get("d_interval_coverage_cycle_end_pct") or {}
    for name in COVERAGE_Z:
        row[f"coverage_{name}_cycle_end_pct"] = _num(cover_end.get(name))
    return row


@functools.cache
def _default_particles() -> int:
    # The ECU's particle count when the spec does not override it.
    from tval_ecu.config import default_config

    return default_config().step.estimator.n_particles


def cycle_rows(job: RunJob, outcome: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The rows of ``cycles.parquet`` of one run (:data:`CYCLE_COLUMNS`)."""
    if outcome is None or outcome["status"] != "ok":
        return []
    rows = []
    for c in (outcome["summary"].get("tval") or {}).get("cycles", []):
        rows.append(
            {
                "run_id": job.id,
                "scenario": job.scenario,
                "seed": job.seed,
                "policy": job.policy,
                "t_start_s": c["t_start_s"],
                "t_end_s": c["t_end_s"],
                "full_weight": c.get("t_full_s") is not None,
                "surface": c["surface"],
                **{column: _num(c.get(key)) for column, key in _CYCLE_VALUES},
            }
        )
    return rows


def _table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, pa.DataType]]) -> pa.Table:
    schema = pa.schema(list(columns))
    return pa.Table.from_pylist(list(rows), schema=schema)


def write_tables(
    spec: CampaignSpec, outcomes: Mapping[str, dict[str, Any]], out: Path
) -> tuple[pa.Table, pa.Table]:
    """Write ``campaign.parquet/.csv`` and ``cycles.parquet/.csv``; rows ordered by id."""
    runs = [run_row(j, outcomes.get(j.id)) for j in spec.jobs]
    cycles = [r for j in spec.jobs for r in cycle_rows(j, outcomes.get(j.id))]
    tables = (_table(runs, RUN_COLUMNS), _table(cycles, CYCLE_COLUMNS))
    for name, table in zip(("campaign", "cycles"), tables, strict=True):
        pq.write_table(table, out / f"{name}.parquet")
        pa_csv.write_csv(table, out / f"{name}.csv")
    return tables


def read_tables(out: Path) -> tuple[pa.Table, pa.Table]:
    """The two tables of a campaign folder (clear errors when they are missing)."""
    tables = []
    for name, columns in (("campaign", RUN_COLUMNS), ("cycles", CYCLE_COLUMNS)):
        path = out / f"{name}.parquet"
        try:
            table = pq.read_table(path)
        except FileNotFoundError:
            raise CampaignError(f"{path} not found: is {out} a campaign folder?") from None
        except (OSError, pa.ArrowInvalid) as exc:
            raise CampaignError(f"{path} is not a readable Parquet table: {exc}") from None
        missing = [c for c, _ in columns if c not in table.column_names]
        if missing:
            raise CampaignError(
                f"{path} lacks the columns {', '.join(missing)}: written by another version? "
                "Run the campaign again to rebuild its tables"
            )
        tables.append(table)
    return tables[0], tables[1]


def progress_printer(stream: Any = None) -> Callable[[dict[str, Any], int, int], None]:
    """An ``on_done`` for terminals without a progress bar: one line per finished run."""
    stream = stream if stream is not None else sys.stderr
    failures = 0
    ran = 0
    t0 = time.perf_counter()

    def done(outcome: dict[str, Any], finished: int, total: int) -> None:
        nonlocal failures, ran
        failures += outcome["status"] != "ok"
        ran += 1
        elapsed = time.perf_counter() - t0
        eta = elapsed / ran * (total - finished)
        print(
            f"[{finished}/{total}] {outcome['id']} {outcome['status']} "
            f"({failures} failed, {elapsed:.0f} s, about {eta:.0f} s left)",
            file=stream,
            flush=True,
        )

    return done
