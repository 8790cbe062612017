"""Robot workers: the protocol that feeds simulated workers drives a robot (``pi2 worker --robot``).

- :mod:`.driver`: the :class:`RobotDriver` interface users implement, :class:`Reference`,
  :class:`Limits` and the limits check;
- :mod:`.sim`: ``--robot sim``, the MuJoCo via-point arm stepped in wall-clock time with sensor noise;
- :mod:`.runner`: one rollout at a time: reference → limits → operator → home → execute → task cost;
- :mod:`.confirm`: ``--confirm tty|key``; :mod:`.load`: ``--robot MODULE:CLASS``;
  :mod:`.worker`: the ``pi2 worker --robot`` entry point.

See ``docs/robots.md``.
"""

from .driver import Aborted, Limits, Reference, RobotDriver, Signals, check_reference

__all__ = ["Aborted", "Limits", "Reference", "RobotDriver", "Signals", "check_reference"]
