"""A corpus task of vlmagent's own: go to one colored object among grey ones.

``vlmagent/GoToAmongGrey-v0``: BabyAI's single 8x8 room with seven distractors, all grey
(boxes, balls, keys), and one object of another color to go to. It teaches what
GoToRedBallGrey asks (find the one object the mission names among look-alikes of one
color, in a room larger than the view) without ever being it: the target is never a red
ball (:func:`vlmagent.pretrain.corpus.forbidden_reason` keeps GoToRedBall* out by name;
this env keeps the task out by construction, and a test checks its scenes).
"""

from __future__ import annotations

from typing import Any

#: The gymnasium id (registered on import of this module).
ENV_ID = "vlmagent/GoToAmongGrey-v0"
#: Object kinds and colors the target is drawn from: every pair but GoToRedBallGrey's.
TARGET_KINDS = ("ball", "box", "key")
TARGET_COLORS = ("red", "green", "blue", "purple", "yellow")
EXCLUDED_TARGET = ("ball", "red")


def _env_class() -> type:
    from minigrid.envs.babyai.core.roomgrid_level import RoomGridLevel
    from minigrid.envs.babyai.core.verifier import GoToInstr, ObjDesc

    class GoToAmongGrey(RoomGridLevel):
        """One room, one colored target (never a red ball), ``num_dists`` grey others."""

        def __init__(self, room_size: int = 8, num_dists: int = 7, **kwargs: Any) -> None:
            self.num_dists = num_dists
            super().__init__(num_rows=1, num_cols=1, room_size=room_size, **kwargs)

        def gen_mission(self) -> None:
            self.place_agent()
            pairs = [(k, c) for k in TARGET_KINDS for c in TARGET_COLORS
                     if (k, c) != EXCLUDED_TARGET]
            kind, color = pairs[self._rand_int(0, len(pairs))]
            obj, _ = self.add_object(0, 0, kind, color)
            for dist in self.add_distractors(num_distractors=self.num_dists, all_unique=False):
                dist.color = "grey"
            self.check_objs_reachable()
            self.instrs = GoToInstr(ObjDesc(obj.type, obj.color))

    return GoToAmongGrey


def make(**kwargs: Any) -> Any:
    """The env (gymnasium's entry point)."""
    return _env_class()(**kwargs)


def register() -> None:
    """Register :data:`ENV_ID` with gymnasium (once)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=f"{__name__}:make", disable_env_checker=True)


register()
