"""The success streak: the one counter behind the mission's success rule.

A formation is *reached* once every drone has been within the success radius of its target for
``Mission.formation_hold_steps`` control periods in a row (``training.success_hold_s``; docs/training.md). Training
(``swarmctl.envs.formation.FormationEnv``: a success ends the episode) and eval, ``sim`` and ``fly``
(``swarmctl.mission.sequence.FormationSequence``: a reached formation holds, then the next one starts) both count
the streak with ``SuccessStreak``; what counts as "inside" each step is theirs to say.
"""

from __future__ import annotations

import numpy as np


class SuccessStreak:
    """Per env, how many control periods in a row the formation has been inside, and whether that is enough.

    Args:
        num_envs: E.
        hold_steps: periods in a row needed (``Mission.formation_hold_steps``; at least 1).

    Shapes:
        ``count``: (E,) int. ``update(inside (E,) bool)`` -> (E,) bool.
    """

    def __init__(self, num_envs: int, hold_steps: int) -> None:
        self.hold_steps = max(1, int(hold_steps))
        self._hold = np.array(self.hold_steps, dtype=np.int64)  # 0-d constants: no conversion per call
        self._one = np.array(1, dtype=np.int64)
        self.count = np.zeros(int(num_envs), dtype=np.int64)
        """The current streak per env (updated in place)."""

    def update(self, inside: np.ndarray) -> np.ndarray:
        """Count one control period: an env inside extends its streak, any other starts over at 0.

        Returns:
            The envs whose streak is at least ``hold_steps`` now, (E,) bool (a fresh array).
        """
        count = self.count
        np.add(count, self._one, out=count)
        count[~np.asarray(inside, dtype=bool)] = 0
        return np.greater_equal(count, self._hold)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start the streak over in the envs of ``mask`` (default: all)."""
        if mask is None:
            self.count[...] = 0
        else:
            self.count[np.asarray(mask, dtype=bool)] = 0
