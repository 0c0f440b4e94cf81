"""What :meth:`~particlepred.smc.filter.PredictionFilter.update` did, as types a tracker can branch on.

``update(z)`` returns the model step it ran (a :class:`~particlepred.smc.filter.StepResult`) or
None, as it always has; why, and what it dropped on the way, are typed:

- ``filter.status``, an :class:`UpdateStatus`: the last call's :class:`UpdateReason`, the time it
  is about, a one-line message and the step's result when one ran;
- ``filter.flags``, the recent :class:`Flag` entries (what was dropped or replaced, with why):
  each *is* its message (a ``str``, so ``"not finite" in flag`` works as before) and carries its
  reason, time and track id besides.

Examples
--------
>>> s = UpdateStatus(UpdateReason.NOT_READY, 0.4, "pred 7: history shorter than 1 s")
>>> s.stepped, s.reason.name, str(s)
(False, 'NOT_READY', 'NOT_READY at t=0.4: pred 7: history shorter than 1 s')
>>> fl = Flag("track 7 at t=0.4: x is not finite", UpdateReason.OBSERVATION_REJECTED, t=0.4, track_id=7)
>>> "not finite" in fl, fl.reason is UpdateReason.OBSERVATION_REJECTED, fl.track_id
(True, True, 7)
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class UpdateReason(enum.Enum):
    """Why an update ran a model step or not (:attr:`UpdateStatus.reason`), and why a
    :class:`Flag` was raised (:attr:`Flag.reason`)."""

    ASSIMILATED = "assimilated"  # a model step ran and scored the pred's new position (rho's Bayes step)
    STARTED = "started"  # the first model step of a stream: nothing yet to score the position under
    RESTARTED_AFTER_GAP = "restarted after gap"  # a gap the buffer does not bridge: the stream began again
    NOT_READY = "not ready"  # a vehicle is unseen, or its history is shorter than 1 s
    WAITING_FOR_PAIR = "waiting for pair"  # one vehicle observed later than the other: wait for both
    NO_NEW_OBSERVATION = "no new observation"  # nothing of the pair after the last model step
    BEFORE_NEXT_GRID_TIME = "before next grid time"  # new observations, but short of the next 0.2 s grid time
    OBSERVATION_REJECTED = "observation rejected"  # a flag: an observation dropped (NaN, time backwards, a jump)
    COVARIANCE_IGNORED = "covariance ignored"  # a flag: the pred's covariance was unusable at a step
    PLAN_REPLACED = "plan replaced"  # a flag: a non-finite ego plan, the ego's marginal stood in
    YAW_TURNED = "yaw turned"  # a flag: a track's heading pointed against its velocity and is turned round


#: The reasons with which a model step ran (``UpdateStatus.result`` is then set).
STEPPED = frozenset({UpdateReason.ASSIMILATED, UpdateReason.STARTED, UpdateReason.RESTARTED_AFTER_GAP})


class Flag(str):
    """One entry of ``PredictionFilter.flags``: the message itself (a ``str``), with its
    :class:`UpdateReason`, the time it is about and the track id it names (NaN and None where
    not one). Immutable, as a ``str`` is."""

    def __new__(cls, message, reason, t=float("nan"), track_id=None):
        self = super().__new__(cls, message)
        object.__setattr__(self, "reason", UpdateReason(reason))
        object.__setattr__(self, "t", float(t))
        object.__setattr__(self, "track_id", track_id)
        return self

    def __setattr__(self, name, value):
        raise AttributeError(f"Flag is immutable (cannot set {name!r})")

    def __reduce__(self):  # str's own pickling would call __new__ with the message only
        return (Flag, (str(self), self.reason, self.t, self.track_id))

    def __repr__(self):
        return f"Flag({str(self)!r}, {self.reason})"


@dataclass(frozen=True)
class UpdateStatus:
    """What one ``update(z)`` call did.

    Attributes
    ----------
    reason : UpdateReason
    t : float
        The time it is about: the model step's grid time when one ran, else the pair's newest
        common observed time (NaN while a vehicle is unseen).
    message : str
        One line, for a log.
    result : StepResult or None
        The last model step this call ran (what ``update`` returned).
    n_steps : int
        Model steps this call ran (a slow feed may bring two).
    flags : tuple of Flag
        What this call dropped or replaced (also appended to ``filter.flags``).
    """

    reason: UpdateReason
    t: float
    message: str
    result: object = None
    n_steps: int = 0
    flags: tuple = field(default=())

    @property
    def stepped(self):
        """Whether a model step ran (``result`` is not None)."""
        return self.result is not None

    def __str__(self):
        return f"{self.reason.name} at t={self.t:g}: {self.message}"
