"""How the tools show what they hear: messages summarised (arrays by dtype, shape, min and
max, never dumped), as JSON or as text; sizes; keys; a navigation status in one line."""

from __future__ import annotations

import math
from dataclasses import fields, is_dataclass

import numpy as np

from shared.clock import NS_PER_S
from shared.keys import Keys
from shared.messages import MessageBase, NavStatus

__all__ = [
    "format_nav_status",
    "human_bytes",
    "message_fields",
    "short_key",
    "summarise",
    "text_value",
]


def _json_float(value: float) -> float | str:
    # JSON has no infinities or NaN: say them as strings rather than emit invalid JSON.
    if math.isfinite(value):
        return value
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def summarise(value: object) -> object:
    """A JSON-ready summary of a message field: arrays as dtype, shape, min and max."""
    if isinstance(value, np.ndarray):
        summary: dict[str, object] = {"dtype": str(value.dtype), "shape": list(value.shape)}
        if value.size:
            summary["min"] = summarise(value.min().item())
            summary["max"] = summarise(value.max().item())
        else:
            summary["min"] = summary["max"] = None
        return summary
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return _json_float(value)
    if isinstance(value, tuple | list):
        return [summarise(v) for v in value]
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: summarise(getattr(value, f.name)) for f in fields(value)}
    return str(value)


def message_fields(message: MessageBase) -> dict[str, object]:
    """Every wire field of ``message`` in wire order, summarised (:func:`summarise`)."""
    return {name: summarise(getattr(message, name)) for name in type(message).wire_fields}


def text_value(value: object) -> str:
    """A summarised value (:func:`summarise`) as text."""
    if isinstance(value, dict) and set(value) == {"dtype", "shape", "min", "max"}:
        shape = ", ".join(str(s) for s in value["shape"])
        if value["min"] is None:
            return f"{value['dtype']}[{shape}] (empty)"
        low, high = text_value(value["min"]), text_value(value["max"])
        return f"{value['dtype']}[{shape}]  min {low}  max {high}"
    if isinstance(value, float):
        text = f"{value:.6g}"
        return text + ".0" if text.lstrip("-").isdigit() else text  # 0.0, not 0
    if isinstance(value, list):
        return "(" + ", ".join(text_value(v) for v in value) + ")"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {text_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str) and value in {"inf", "-inf", "nan"}:
        return value
    return repr(value) if isinstance(value, str) else str(value)


def human_bytes(n: float) -> str:
    """``n`` bytes as B, KiB, MiB or GiB."""
    for unit in ("B", "KiB", "MiB"):
        if abs(n) < 1024.0:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} GiB"


def short_key(keys: Keys, key: str) -> str:
    """``key`` relative to the robot's root, for tables."""
    return key.removeprefix(keys.root + "/")


def format_nav_status(status: NavStatus) -> str:
    """One line: state, reason, goal, distance left and for how long (as the planner said)."""
    x, y = status.goal_m
    goal = "the scenario's goal" if status.goal_seq < 0 else f"goal seq {status.goal_seq}"
    left = (
        "distance unknown"
        if not math.isfinite(status.remaining_m)
        else f"{status.remaining_m:.2f} m to go"
    )
    held_s = max(0, status.stamp_ns - status.since_ns) / NS_PER_S
    return (
        f"{status.state} ({status.reason}) for {held_s:.1f} s; {goal} at ({x:.2f}, {y:.2f}) m "
        f"in odom, {left}"
    )
