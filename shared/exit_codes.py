"""The exit status of every pvonav process: the ``pvonav`` sub-commands, the tools and the
services alike.

* :data:`EXIT_OK` (0): done.
* :data:`EXIT_FAILED` (1): the job could not be done: nothing reachable (no router
  answered, a service cannot join the bus), an e-stop or a goal not confirmed,
  nothing heard, a file that could not be written.
* :data:`EXIT_BAD_INPUT` (2): the input was refused before anything ran: arguments,
  a config file, a scenario, a map, credentials. argparse exits 2 for bad
  arguments too.
"""

from __future__ import annotations

from typing import Final

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILED", "EXIT_OK"]

EXIT_OK: Final = 0
EXIT_FAILED: Final = 1
EXIT_BAD_INPUT: Final = 2
