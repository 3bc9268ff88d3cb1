"""``pvonav eval``'s command line, checked: the suite, the input modes, the seeds, the
planners, the workers and where to write (:func:`parse_options` -> :class:`EvalOptions`).

Kept apart from :mod:`services.launcher.eval`, which runs the suite, so that it
imports no torch: a bad flag is refused before torch loads.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Final, Literal, cast

from shared.scenario import INPUT_MODES, SCENARIO_DIR, InputMode, suite_scenarios

__all__ = [
    "DEFAULT_SEEDS",
    "PLANNERS",
    "SUITE_DIR",
    "EvalError",
    "EvalOptions",
    "PlannerName",
    "parse_options",
]

PlannerName = Literal[
    "pvonav",
    "paper",
    "pvonav-diff-drive",
    "paper-diff-drive",
    "navground-hl",
    "navground-orca",
]
PLANNERS: Final[tuple[PlannerName, ...]] = (
    "pvonav",
    "paper",
    "pvonav-diff-drive",
    "paper-diff-drive",
    "navground-hl",
    "navground-orca",
)
"""``*-diff-drive``: the same rule driving a differential-drive robot made from the
scene's holonomic one (``shared.scenario.diff_drive_robot_table``)."""
SUITE_DIR: Final = SCENARIO_DIR / "suite"
DEFAULT_SEEDS: Final = 3


class EvalError(ValueError):
    """An eval that cannot start: a bad argument, a planner that cannot run here."""


@dataclass(frozen=True, slots=True, kw_only=True)
class EvalOptions:
    """A parsed ``pvonav eval`` command line (see :func:`parse_options`)."""

    suite: tuple[str, ...]
    inputs: tuple[InputMode, ...]
    seeds: tuple[int, ...]
    planners: tuple[PlannerName, ...]
    jobs: int
    out: Path
    as_json: bool = False
    quiet: bool = False

    def command_line(self) -> list[str]:
        """The command line that repeats this eval exactly (suite resolved, seeds listed)."""
        return [
            "pvonav",
            "eval",
            "--suite",
            *self.suite,
            "--inputs",
            ",".join(self.inputs),
            "--seed-list",
            ",".join(str(s) for s in self.seeds),
            "--planner",
            ",".join(self.planners),
            "--jobs",
            str(self.jobs),
            "--out",
            str(self.out),
        ]


def _split(values: Sequence[str]) -> list[str]:
    return [part.strip() for value in values for part in value.split(",") if part.strip()]


def _suite(items: Sequence[str] | None) -> tuple[str, ...]:
    if not items:
        names = suite_scenarios()
        if not names:
            raise EvalError(f"--suite: no scenarios in {SUITE_DIR}; name files or directories")
        return tuple(names)
    out: list[str] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            files = sorted(path.glob("*.toml"))
            if not files:
                raise EvalError(f"--suite: {item} is a directory with no .toml scenario in it")
            out += [str(f.resolve()) for f in files]
        elif path.is_file():
            out.append(str(path.resolve()))
        else:
            out.append(item)  # a name; load_scenario resolves it, or refuses it
    return tuple(dict.fromkeys(out))


def _seeds(count: int | None, listed: str | None) -> tuple[int, ...]:
    if listed is not None:
        try:
            seeds = tuple(int(s) for s in _split([listed]))
        except ValueError:
            raise EvalError(
                f"--seed-list: {listed!r} is not a comma-separated list of integers"
            ) from None
        if not seeds:
            raise EvalError("--seed-list: give at least one seed")
        return tuple(dict.fromkeys(seeds))
    n = DEFAULT_SEEDS if count is None else count
    if n < 1:
        raise EvalError(f"--seeds: {n} must be >= 1")
    return tuple(range(n))


def parse_options(
    *,
    suite: Sequence[str] | None,
    inputs: str | None,
    seeds: int | None,
    seed_list: str | None,
    planners: Sequence[str] | None,
    jobs: int | None,
    out: Path | None,
    as_json: bool = False,
    quiet: bool = False,
) -> EvalOptions:
    """Check and normalise the command line's values.

    Raises:
        EvalError: a value out of range, with the flag in the message.
    """
    modes = _split([inputs]) if inputs is not None else list(INPUT_MODES)
    for mode in modes:
        if mode not in INPUT_MODES:
            raise EvalError(f"--inputs: {mode!r} is not one of {', '.join(INPUT_MODES)}")
    names = _split(planners) if planners else ["pvonav"]
    for name in names:
        if name not in PLANNERS:
            raise EvalError(f"--planner: {name!r} is not one of {', '.join(PLANNERS)}")
    workers = (os.cpu_count() or 1) if jobs is None else jobs
    if workers < 1:
        raise EvalError(f"--jobs: {workers} must be >= 1")
    if not modes:
        raise EvalError("--inputs: give at least one input mode")
    return EvalOptions(
        suite=_suite(suite),
        inputs=cast(tuple[InputMode, ...], tuple(dict.fromkeys(modes))),
        seeds=_seeds(seeds, seed_list),
        planners=cast(tuple[PlannerName, ...], tuple(dict.fromkeys(names))),
        jobs=workers,
        out=out if out is not None else Path("runs") / f"eval-{datetime.now():%Y%m%d-%H%M%S}",
        as_json=as_json,
        quiet=quiet,
    )
