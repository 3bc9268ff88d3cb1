"""Torch device names in service configs: checked in two steps.

Its form wherever a config is read (``pvonav up`` also reads the configs of
services that run on other hosts: :func:`parse_device`), and whether this
machine has it when the service starts (:func:`usable_device`, refused as a
configuration error, exit 2, not a traceback once the first tensor lands).
"""

from __future__ import annotations

import torch

__all__ = ["DEVICE_TYPES", "parse_device", "usable_device"]

DEVICE_TYPES = ("cpu", "cuda")
"""The torch device types pvonav computes on (``cuda`` or ``cuda:N`` where there is one)."""


def parse_device(name: str) -> torch.device:
    """``name`` as a torch device of :data:`DEVICE_TYPES`, whether or not this machine has it.

    Raises:
        ValueError: not a torch device name, or a type pvonav does not run on.
    """
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as error:
        raise ValueError(
            f"device {name!r} is not a torch device name; allowed: cpu, cuda, cuda:N"
        ) from error
    if device.type not in DEVICE_TYPES:
        raise ValueError(f"device {name!r}: allowed types are cpu and cuda, got {device.type}")
    return device


def usable_device(name: str, *, option: str = "device") -> torch.device:
    """``name`` as a torch device that this machine can compute on (at start-up).

    Args:
        name: the device's name.
        option: how it was given, for the message (``--device``, ``<file>: device``).

    Raises:
        ValueError: as :func:`parse_device`, or CUDA asked for where there is none
            (or not that many devices), naming ``option`` and ``name``.
    """
    try:
        device = parse_device(name)
    except ValueError as error:
        raise ValueError(f"{option}: {error}") from error
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = (
                f"torch {torch.__version__} is built without CUDA"
                if torch.version.cuda is None
                else "no CUDA device is visible"
            )
            raise ValueError(f"{option} {name!r}: CUDA is not available here ({why}); use cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"{option} {name!r}: this machine has {count} CUDA device(s), "
                f"cuda:0 to cuda:{count - 1}"
            )
    return device
