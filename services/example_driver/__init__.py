"""The example driver: a real robot's driver in miniature. It publishes LaserScan + Odometry
and obeys only sealed cmd_vel.

Start the stack without the simulator, then this in its place::

    pvonav up --scenario crossroad --input sensor --without sensor_sim --clock realtime
    python -m services.example_driver --scenario crossroad

On the machine of that ``pvonav up`` it needs no more: it connects to
``tcp/127.0.0.1:7447`` and finds the credentials the launcher made for that
port. Elsewhere, or for a stack given ``--credentials DIR``, add ``--connect
tcp/HOST:PORT --credentials DIR``.

Its "robot" is the simulator's world (:class:`services.sensor_sim.world.World`)
stepped in wall time: the scans it publishes are that world's, and the world's
robot moves only by the velocity commands it accepts. Everything else is what
a real driver must do, in this order:

1. **Join the bus**: one Zenoh session, a *client* of the stack's router
   (``--connect``; multicast scouting off), authenticated as the identity
   ``sensors`` (``--identity``; :mod:`shared.trust`) with the credentials of
   ``--credentials DIR`` (``pvonav keys DIR``), or of a local ``pvonav up``
   (:func:`shared.tool_bus.tool_session`). The router lets ``sensors`` put
   only ``sensor/scan`` and ``sensor/odometry`` and declare only
   ``alive/example_publisher``; everything it publishes is sealed with its
   signing key (:class:`shared.secure_bus.SecureBus`), which the estimator and
   the supervisor check. Not a peer: peers reach each other directly and
   bypass the router's access control. Keys come from ``--prefix``/``--robot``
   (:class:`shared.keys.Keys`). A stack run ``--insecure`` has no credentials:
   then a plain session, and ``--command-key-file`` is needed.
2. **Listen before announcing**: subscribe to ``control/cmd_vel``, then
   declare the liveliness token ``alive/<--name>`` (``pvonav list`` shows
   it; with credentials only the identity's own, ``example_publisher`` for
   ``sensors``).
3. **Every sensor cycle** (the scenario's ``step_s``): publish
   :class:`~shared.messages.Odometry` first, then the
   :class:`~shared.messages.LaserScan` taken at the same pose, both with the
   same ``seq`` (+1 per cycle, from 0) and ``stamp_ns`` (wall-clock ns when
   the data was true); the estimator pairs a scan with the odometry of its
   ``seq``. Encoding is :func:`shared.messages.encode`: a msgpack map, ranges
   as float32 raw bytes, ``+inf`` for "no return", angles in radians in the
   sensor frame, pose in ``odom``, twist in the body frame (``base_link``).
4. **Commands**: each ``cmd_vel`` payload is sealed by the supervisor
   (:mod:`shared.command_gate`): ``b"PVC2"``, an 8-byte epoch (random per
   supervisor process), a 32-byte HMAC-SHA256 tag, then an encoded
   :class:`~shared.messages.Twist`; the tag covers the magic, this robot's
   ``cmd_vel`` key, the epoch and the payload. Put each one through a
   :class:`shared.command_gate.CommandGate` built with the key shared with
   the supervisor (the credentials' ``command.key``, or
   ``--command-key-file``) and the ``cmd_vel`` key: it checks the tag,
   decodes, refuses a frame other than ``odom``, a command stamped more than
   ``--max-command-age-s`` away from now, a ``seq`` that does not increase
   within the epoch (a replay), and an old epoch; a restarted supervisor's
   new epoch is taken at once. Apply ``linear_mps[0:2]``, a velocity in the
   ``odom`` frame (the robot is holonomic). Anything refused is logged
   (rate-limited) and ignored.
5. **Dead-man**: with no valid command for ``--deadman-timeout-s`` the robot
   brakes to a stop by itself (the world clamps to its deceleration).
6. **Stop cleanly**: SIGINT/SIGTERM or ``--duration-s`` end the loop; the
   token, subscriptions and session close in ``with`` blocks.

``node.py`` is the process (the bus, the clock, the signals: steps 1, 2, 3, 5, 6);
``commands.py`` the command receiver and its dead-man (step 4); ``sensors.py`` what is
published each cycle; ``config.py`` the settings.
"""
