"""Settings for every test, whatever its folder.

The suite runs in two pytest-xdist worker processes (``-n 2`` in pyproject.toml's
``[tool.pytest.ini_options] addopts``), one per core of the 2-core machine it is
sized for. Each worker is a process using torch, whose intra-op pool would take
every core: two workers would then run four busy threads on two cores. So every
test starts with this process's torch at :data:`TORCH_THREADS`: one thread in an
xdist worker (``PYTEST_XDIST_WORKER`` set), torch's own default in a serial run
(``-n 0``), set again before each test, for a test that ran a command in-process
(``pvonav run`` takes 2 threads) must not leave it otherwise. The closed-loop runs
are the same step for step at one thread or two.

Only this process's torch: the services that tests start as processes set
their own threads (``--threads``, default 1), and no environment variable is
set that they would inherit.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

# "gw0", "gw1", ... in an xdist worker; None in a serial run (``-n 0``).
XDIST_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
_torch_threads: int | None = None


def _set_torch_threads() -> None:
    import torch  # ~2 s: only once a test session starts

    global _torch_threads  # noqa: PLW0603  # torch's default, read once per process
    if _torch_threads is None:
        _torch_threads = 1 if XDIST_WORKER is not None else torch.get_num_threads()
    if torch.get_num_threads() != _torch_threads:
        torch.set_num_threads(_torch_threads)


def pytest_configure(config: pytest.Config) -> None:
    _set_torch_threads()


@pytest.fixture(autouse=True)
def _torch_threads_per_test() -> Iterator[None]:
    _set_torch_threads()
    yield
