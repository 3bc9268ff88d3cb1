"""The supervisor: the one process that sends velocity commands to the robot.

It forwards the planner's proposals while every input is fresh and sane, and
brakes on any fault (stale inputs, lost liveliness, invalid or unsafe
proposals, e-stop). ``supervisor.py`` is its pure state machine,
``config.py`` its configuration; ``node.py`` wires it to the bus and a clock.
"""
