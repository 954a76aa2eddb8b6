"""The paper's experiment protocol and its bookkeeping (section 5 and table 1), pure logic.

Protocol: a cycle of destination cameras (the paper's ``7, 5, 3, 7, 4, 8, 6``), one random
target pixel per position of the cycle (the same in every run), driven ``runs`` times in a
row: traversal ``i`` of a run goes from destination ``i`` to destination ``i + 1`` (the last
one back to the first), so a run is ``7->5, 5->3, 3->7, 7->4, 4->8, 8->6, 6->7``.

Scoring, as the paper does it:

* traversal time = end - first move: the pre-move computation (route through the camera
  graph, fields) is excluded, and reported on its own;
* a traversal succeeds when the robot stopped with its detected centre within
  ``success_radius_px`` (5 px) of the target; any collision makes it a failure;
* the table has a row per run and a column per traversal, ``x`` for failures; a run's total
  substitutes each failure with the mean time of the same traversal in the runs where it
  succeeded (the paper's caption);
* autonomy by time = 1 - (substituted time) / (sum of the run totals): the share of the
  experiment's time during which the robot was driven autonomously to success (the
  paper's 89.6 % is exactly this on its table);
* percent slower than the human = mean run total / human total - 1 (the paper's 8.4 %).

The runner that drives the robot (in the simulator, or a real building) plugs in through
:class:`TraversalRunner`; :func:`run_protocol` does the rest.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import random
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

from relay.atomic import write_atomic

DESTINATION_CYCLE = ("7", "5", "3", "7", "4", "8", "6")
SUCCESS_RADIUS_PX = 5.0
PATH_STEP_M = 0.02  # a record's true path keeps a point each this far from the last kept


def thin_path(points: Sequence[Sequence[float]],
              step_m: float = PATH_STEP_M) -> tuple[tuple[float, float], ...]:
    """``points`` (x, y m) keeping the first, each next one at least ``step_m`` from the last
    kept, and the last: a path's shape and length (to well under 1 %) in a few hundred
    points per traversal instead of one per frame."""
    rounded = [(round(float(p[0]), 4), round(float(p[1]), 4)) for p in points]
    kept: list[tuple[float, float]] = []
    for q in rounded:
        if not kept or math.dist(kept[-1], q) >= step_m:
            kept.append(q)
    if rounded and kept[-1] != rounded[-1]:
        kept.append(rounded[-1])
    return tuple(kept)


class ExperimentError(ValueError):
    """Records that do not fit the protocol (unknown runs, missing traversals, ...)."""


@dataclass(frozen=True)
class Destination:
    """One position of the cycle: a target pixel in a camera (and where that is, if known)."""

    index: int
    cam: str
    u: float
    v: float
    world: tuple[float, float] | None = None  # m; scorer's ground truth (human baseline)


@dataclass(frozen=True)
class Leg:
    run: int  # 1-based
    index: int  # position in the cycle: from destination index to index + 1
    src: Destination
    dst: Destination

    @property
    def label(self) -> str:
        return f"{self.src.cam}->{self.dst.cam}"


def protocol_legs(destinations: Sequence[Destination], runs: int) -> list[Leg]:
    if runs < 1:
        raise ExperimentError(f"runs must be >= 1, got {runs}")
    if len(destinations) < 2:
        raise ExperimentError("a cycle needs at least two destinations")
    n = len(destinations)
    return [Leg(run, i, destinations[i], destinations[(i + 1) % n])
            for run in range(1, runs + 1) for i in range(n)]


@dataclass(frozen=True)
class TraversalRecord:
    """What happened on one traversal, as the runner measured it."""

    run: int
    index: int
    src: str
    dst: str
    state: str  # the planner's outcome: succeeded | failed | aborted
    traversal_s: float  # first move to stop (message time), pre-move computation excluded
    reason: str = ""  # the planner's failure reason, if it failed
    final_error_px: float | None = None  # detected centre to target when it stopped
    collisions: int = 0  # scorer's count (simulator ground truth, or a bumper)
    premove_s: float = 0.0  # pre-move computation: goal to the first camera's controller
    # driving (route search, field, messages), wall s
    handovers: int = 0
    replans: int = 0
    first_move_s: float = 0.0  # goal to the first moving command: premove_s plus waiting
    # for the next frame and its detection (wall s)
    # The scorer's ground truth where it has one (the simulator): the robot's true floor
    # path (x, y m) from the first move to the stop, thinned to PATH_STEP_M, and the length
    # of the human's shortest path between the same destinations (m).
    path: tuple[tuple[float, float], ...] = ()
    human_path_m: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.traversal_s) and self.traversal_s >= 0):
            raise ExperimentError(f"traversal_s must be finite and >= 0, got "
                                  f"{self.traversal_s}")
        if self.collisions < 0 or self.premove_s < 0 or self.first_move_s < 0:
            raise ExperimentError("collisions, premove_s and first_move_s must be >= 0")
        if not all(len(p) == 2 and all(map(math.isfinite, p)) for p in self.path):
            raise ExperimentError("path must hold finite (x, y) points")

    @property
    def path_m(self) -> float | None:
        """The length of the true path (m), if the scorer had one."""
        if not self.path:
            return None
        return sum(math.dist(a, b) for a, b in itertools.pairwise(self.path))

    @property
    def label(self) -> str:
        return f"{self.src}->{self.dst}"

    def succeeded(self, radius_px: float = SUCCESS_RADIUS_PX) -> bool:
        return (self.state == "succeeded" and self.collisions == 0
                and self.final_error_px is not None and self.final_error_px <= radius_px)

    def failure(self, radius_px: float = SUCCESS_RADIUS_PX) -> str:
        """Why it counts as a failure ("" if it does not)."""
        if self.collisions:
            return "collision"
        if self.state != "succeeded":
            return self.reason or self.state
        if self.final_error_px is None or self.final_error_px > radius_px:
            return "missed target"
        return ""


@dataclass
class ExperimentResult:
    """All records of one experiment, with the paper's table and figures."""

    destinations: list[Destination]
    runs: int
    records: list[TraversalRecord]
    human_s: list[float] | None = None  # per traversal of the cycle
    success_radius_px: float = SUCCESS_RADIUS_PX

    def __post_init__(self) -> None:
        n = len(self.destinations)
        seen = set()
        for r in self.records:
            if not (1 <= r.run <= self.runs and 0 <= r.index < n):
                raise ExperimentError(f"record for run {r.run}, traversal {r.index} is outside "
                                      f"{self.runs} runs of {n} traversals")
            if (r.run, r.index) in seen:
                raise ExperimentError(f"two records for run {r.run}, traversal {r.index}")
            seen.add((r.run, r.index))
        if self.human_s is not None and len(self.human_s) != n:
            raise ExperimentError(f"human_s needs {n} times, got {len(self.human_s)}")

    # --- the table ---------------------------------------------------------------------------
    @property
    def labels(self) -> list[str]:
        d, n = self.destinations, len(self.destinations)
        return [f"{d[i].cam}->{d[(i + 1) % n].cam}" for i in range(n)]

    def record(self, run: int, index: int) -> TraversalRecord:
        for r in self.records:
            if (r.run, r.index) == (run, index):
                return r
        raise ExperimentError(f"no record for run {run}, traversal {index}")

    def cell(self, run: int, index: int) -> float | None:
        """The traversal time, or None for a failure."""
        r = self.record(run, index)
        return r.traversal_s if r.succeeded(self.success_radius_px) else None

    def substitutes(self) -> list[float]:
        """Per traversal, the time a failure is counted as: the mean of its successes (the
        human's time where it never succeeded)."""
        out = []
        for i, label in enumerate(self.labels):
            times = [c for run in range(1, self.runs + 1)
                     if (c := self.cell(run, i)) is not None]
            if times:
                out.append(sum(times) / len(times))
            elif self.human_s is not None:
                out.append(self.human_s[i])
            else:
                raise ExperimentError(f"traversal {label} failed in every run and there is no "
                                      "human time to count it as")
        return out

    def run_total(self, run: int) -> float:
        subs = self.substitutes()
        return sum(c if (c := self.cell(run, i)) is not None else subs[i]
                   for i in range(len(self.labels)))

    @property
    def successes(self) -> int:
        return sum(r.succeeded(self.success_radius_px) for r in self.records)

    def autonomy_by_time(self) -> float:
        """1 - substituted time / total time (a fraction)."""
        self._require_complete()
        subs = self.substitutes()
        substituted = sum(subs[r.index] for r in self.records
                          if not r.succeeded(self.success_radius_px))
        total = sum(self.run_total(run) for run in range(1, self.runs + 1))
        return 1.0 - substituted / total if total > 0 else 0.0

    def mean_run_total(self) -> float:
        self._require_complete()
        return sum(self.run_total(run) for run in range(1, self.runs + 1)) / self.runs

    def percent_slower_than_human(self) -> float | None:
        if self.human_s is None:
            return None
        return 100.0 * (self.mean_run_total() / sum(self.human_s) - 1.0)

    def percent_slower_successful_only(self) -> float | None:
        """The same comparison over the successful traversals only (no substitutes)."""
        if self.human_s is None:
            return None
        ok = [r for r in self.records if r.succeeded(self.success_radius_px)]
        human = sum(self.human_s[r.index] for r in ok)
        return 100.0 * (sum(r.traversal_s for r in ok) / human - 1.0) if human > 0 else None

    def premove_s(self, what: str = "premove_s") -> tuple[float, float]:
        """Mean and max pre-move computation time over all traversals (s); ``what`` =
        ``first_move_s`` for the time to the first moving command instead."""
        times = [getattr(r, what) for r in self.records]
        return (sum(times) / len(times), max(times)) if times else (0.0, 0.0)

    def _require_complete(self) -> None:
        missing = [(run, i) for run in range(1, self.runs + 1)
                   for i in range(len(self.destinations))
                   if not any((r.run, r.index) == (run, i) for r in self.records)]
        if missing:
            raise ExperimentError(f"{len(missing)} traversal(s) have no record, first "
                                  f"run {missing[0][0]} traversal {missing[0][1]}")

    # --- output ------------------------------------------------------------------------------
    def summary(self) -> dict:
        mean_pre, max_pre = self.premove_s()
        mean_move, max_move = self.premove_s("first_move_s")
        return {
            "traversals": len(self.records), "successes": self.successes,
            "failures": {f"{r.run}/{r.label}": r.failure(self.success_radius_px)
                         for r in self.records if not r.succeeded(self.success_radius_px)},
            "autonomy_by_time": self.autonomy_by_time(),
            "mean_run_total_s": self.mean_run_total(),
            "human_total_s": sum(self.human_s) if self.human_s else None,
            "percent_slower_than_human": self.percent_slower_than_human(),
            "percent_slower_successful_only": self.percent_slower_successful_only(),
            "premove_mean_s": mean_pre, "premove_max_s": max_pre,
            "first_move_mean_s": mean_move, "first_move_max_s": max_move,
        }

    def table_text(self) -> str:
        """The paper's table 1: seconds per traversal, 'x' for failures, totals, human."""
        labels = self.labels
        width = max(7, *(len(x) for x in labels))
        head = ["Run".ljust(5), *(x.rjust(width) for x in labels), "Total".rjust(8)]
        lines = [" | ".join(head[:-1]) + " || " + head[-1]]
        lines.append("-" * len(lines[0]))
        for run in range(1, self.runs + 1):
            cells = [("x" if (c := self.cell(run, i)) is None else f"{c:.1f}").rjust(width)
                     for i in range(len(labels))]
            lines.append(" | ".join([str(run).ljust(5), *cells]) + " || "
                         + f"{self.run_total(run):.1f}".rjust(8))
        if self.human_s is not None:
            lines.append("-" * len(lines[0]))
            cells = [f"{h:.1f}".rjust(width) for h in self.human_s]
            lines.append(" | ".join(["Human", *cells]) + " || "
                         + f"{sum(self.human_s):.1f}".rjust(8))
        s = self.summary()
        lines.append("")
        lines.append(f"successes: {s['successes']}/{s['traversals']} (within "
                     f"{self.success_radius_px:g} px, no collision)")
        for where, why in s["failures"].items():
            lines.append(f"  failed: run {where}: {why}")
        lines.append(f"autonomy by time: {100 * s['autonomy_by_time']:.1f} %")
        if s["percent_slower_than_human"] is not None:
            lines.append(f"slower than the human: {_fmt(s['percent_slower_than_human'])} % "
                         f"(mean run {_fmt(s['mean_run_total_s'])} s vs "
                         f"{_fmt(s['human_total_s'])} s; successful traversals only: "
                         f"{_fmt(s['percent_slower_successful_only'])} %)")
        lines.append(f"pre-move computation (route + field): mean "
                     f"{_fmt(s['premove_mean_s'], 1e3)} ms, max "
                     f"{_fmt(s['premove_max_s'], 1e3)} ms; first move after mean "
                     f"{_fmt(s['first_move_mean_s'], 1e3)} ms, max "
                     f"{_fmt(s['first_move_max_s'], 1e3)} ms")
        return "\n".join(lines)

    def to_csv(self) -> str:
        """One row per traversal."""
        buf = io.StringIO()
        fields = ["run", "index", "leg", "src", "dst", "success", "failure", "state",
                  "reason", "traversal_s", "premove_s", "final_error_px", "collisions",
                  "handovers", "replans", "first_move_s"]
        writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for r in sorted(self.records, key=lambda r: (r.run, r.index)):
            writer.writerow({
                "run": r.run, "index": r.index, "leg": r.label, "src": r.src, "dst": r.dst,
                "success": int(r.succeeded(self.success_radius_px)),
                "failure": r.failure(self.success_radius_px), "state": r.state,
                "reason": r.reason, "traversal_s": f"{r.traversal_s:.3f}",
                "premove_s": f"{r.premove_s:.4f}",
                "final_error_px": "" if r.final_error_px is None else f"{r.final_error_px:.2f}",
                "collisions": r.collisions, "handovers": r.handovers, "replans": r.replans,
                "first_move_s": f"{r.first_move_s:.4f}"})
        return buf.getvalue()

    def to_json(self) -> str:
        table = [[self.cell(run, i) for i in range(len(self.labels))]
                 for run in range(1, self.runs + 1)]
        body = {
            "format": "robot-relay/experiment", "version": 1, "runs": self.runs,
            "success_radius_px": self.success_radius_px,
            "destinations": [asdict(d) for d in self.destinations], "legs": self.labels,
            "table_s": table, "run_totals_s": [self.run_total(run)
                                               for run in range(1, self.runs + 1)],
            "human_s": self.human_s, "summary": self.summary(),
            "records": [dict(asdict(r), path_m=r.path_m)
                        for r in sorted(self.records, key=lambda r: (r.run, r.index))],
        }
        return json.dumps(body, indent=2)

    def write(self, csv_path: str | Path | None = None,
              json_path: str | Path | None = None) -> None:
        if csv_path:
            write_atomic(csv_path, self.to_csv().encode())
        if json_path:
            write_atomic(json_path, self.to_json().encode())


# ---------------------------------------------------------------------------------------------
# Running it.


class TraversalRunner(Protocol):
    """What drives the robot for :func:`run_protocol` (the simulator, or a building)."""

    def choose_destinations(self, cycle: Sequence[str],
                            rng: random.Random) -> list[Destination]:
        """A random target pixel in each camera of the cycle (seen by it, on the floor)."""

    def place_at(self, destination: Destination) -> None:
        """Bring the robot to the first destination before the first run (not scored)."""

    def traverse(self, leg: Leg) -> TraversalRecord:
        """Send the traversal goal for ``leg.dst``, wait for its outcome, measure it."""

    def human_time_s(self, src: Destination, dst: Destination) -> float:
        """The human baseline for one traversal of the cycle."""


def run_protocol(runner: TraversalRunner, *, cycle: Sequence[str] = DESTINATION_CYCLE,
                 runs: int = 5, seed: int = 0,
                 on_record: Callable[[TraversalRecord], None] | None = None,
                 success_radius_px: float = SUCCESS_RADIUS_PX) -> ExperimentResult:
    """Run ``runs`` cycles through ``runner`` and score them."""
    rng = random.Random(seed)
    destinations = runner.choose_destinations(cycle, rng)
    if [d.cam for d in destinations] != list(cycle):
        raise ExperimentError(f"the runner chose destinations in cameras "
                              f"{[d.cam for d in destinations]}, expected {list(cycle)}")
    legs = protocol_legs(destinations, runs)
    runner.place_at(destinations[0])
    records = []
    for leg in legs:
        record = runner.traverse(leg)
        if (record.run, record.index) != (leg.run, leg.index):
            raise ExperimentError(f"the runner answered traversal {record.run}/{record.index} "
                                  f"for {leg.run}/{leg.index}")
        records.append(record)
        if on_record:
            on_record(record)
    n = len(destinations)
    human = [runner.human_time_s(destinations[i], destinations[(i + 1) % n]) for i in range(n)]
    return ExperimentResult(destinations, runs, records, human, success_radius_px)


def _fmt(value: float | None, scale: float = 1.0) -> str:
    """A figure of the summary with one decimal, or "n/a" where it has none (e.g. the
    successful-only comparison of a run without a successful traversal)."""
    return "n/a" if value is None else f"{scale * value:.1f}"
