"""Observations of a DoorKey task state for the two planner variants.

* **LATMOS-x** (:func:`vector_obs`, ``obs="vector"``): an explicit, normalised 15-d vector —
  agent x, y (scaled to [0, 1] by the grid size), direction one-hot (4), key carried, key x, y
  (the agent's cell while carried), door x, y, door open, door locked, goal x, y. In DoorKey the
  door cell fixes the splitting wall, so the vector determines the whole task state.
* **LATMOS-v** (:class:`ImageRenderer`, ``obs="image"``): the bird's-eye RGB frame of the grid, as
  ``env.get_frame(highlight=False, tile_size=t)`` draws it (MiniGrid renders every tile at 3×
  resolution and downsamples it, so a small ``t`` *is* the downscaled frame), channels first,
  uint8 ``[3, H·t, W·t]``. The renderer pastes MiniGrid's own tiles onto a cached background, which
  is pixel-identical to ``get_frame`` (a test checks it) and about 50× faster.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.core.errors import LatmosConfigError
from pipeline.planning.env import DOOR_LOCKED, DOOR_OPEN, Layout, TaskState

__all__ = ["OBS_TYPES", "VECTOR_DIM", "vector_obs", "ImageRenderer", "ObservationFn",
           "goal_states", "default_tile_size"]

OBS_TYPES = ("vector", "image")
VECTOR_DIM = 15


def vector_obs(layout: Layout, state: TaskState) -> np.ndarray:
    """The LATMOS-x observation of ``state`` (float32, length :data:`VECTOR_DIM`)."""
    sx, sy = 1.0 / (layout.width - 1), 1.0 / (layout.height - 1)
    d = [0.0, 0.0, 0.0, 0.0]
    d[state.dir] = 1.0
    kx, ky = (state.x, state.y) if state.has_key else layout.key_pos
    dx, dy = layout.door_pos
    gx, gy = layout.goal_pos
    return np.array(
        [state.x * sx, state.y * sy, *d, float(state.has_key), kx * sx, ky * sy, dx * sx, dy * sy,
         float(state.door == DOOR_OPEN), float(state.door == DOOR_LOCKED), gx * sx, gy * sy],
        dtype=np.float32,
    )


def default_tile_size(width: int, image_size: int = 32) -> int:
    """Pixels per cell so that the frame is about ``image_size`` pixels wide (at least 2)."""
    return max(2, int(round(image_size / width)))


class ImageRenderer:
    """Bird's-eye RGB frames of one layout (``[3, H*tile, W*tile]`` uint8), cached per state."""

    def __init__(self, layout: Layout, tile_size: int) -> None:
        from minigrid.core.grid import Grid
        from minigrid.core.world_object import Door, Goal, Key, Wall

        self.layout, self.tile = layout, int(tile_size)
        if self.tile < 1:
            raise LatmosConfigError(f"tile size must be >= 1, got {tile_size}")
        t = self.tile
        self._render_tile = lambda obj, agent_dir=None: Grid.render_tile(obj, agent_dir=agent_dir,
                                                                         highlight=False, tile_size=t)
        w, h = layout.width, layout.height
        bg = np.zeros((h * t, w * t, 3), dtype=np.uint8)
        wall, goal = Wall(), Goal()
        for y in range(h):
            for x in range(w):
                obj = wall if layout.walls[x, y] else (goal if (x, y) == layout.goal_pos else None)
                bg[y * t:(y + 1) * t, x * t:(x + 1) * t] = self._render_tile(obj)
        self._bg = bg
        self._key = Key(layout.key_color)
        self._doors = {}
        for st in (0, 1, 2):
            self._doors[st] = Door(layout.door_color, is_open=st == DOOR_OPEN, is_locked=st == DOOR_LOCKED)
        self._goal = goal
        self._cache: dict[TaskState, np.ndarray] = {}

    def _cell_obj(self, pos: tuple[int, int], state: TaskState) -> Any:
        if pos == self.layout.door_pos:
            return self._doors[state.door]
        if pos == self.layout.key_pos and not state.has_key:
            return self._key
        if pos == self.layout.goal_pos:
            return self._goal
        return None

    def frame_hwc(self, state: TaskState) -> np.ndarray:
        """The frame as MiniGrid returns it, ``[H*tile, W*tile, 3]`` uint8."""
        t = self.tile
        img = self._bg.copy()
        for pos in (self.layout.door_pos, self.layout.key_pos):
            img[pos[1] * t:(pos[1] + 1) * t, pos[0] * t:(pos[0] + 1) * t] = self._render_tile(self._cell_obj(pos, state))
        x, y = state.pos
        img[y * t:(y + 1) * t, x * t:(x + 1) * t] = self._render_tile(self._cell_obj((x, y), state), state.dir)
        return img

    def __call__(self, state: TaskState) -> np.ndarray:
        """The LATMOS-v observation, channels first ``[3, H*tile, W*tile]`` uint8."""
        img = self._cache.get(state)
        if img is None:
            img = self._cache[state] = np.ascontiguousarray(self.frame_hwc(state).transpose(2, 0, 1))
        return img


class ObservationFn:
    """``obs(state)`` for one layout and observation type; ``shape`` is the model's ``obs_shape``."""

    def __init__(self, layout: Layout, obs_type: str, tile_size: int | None = None) -> None:
        if obs_type not in OBS_TYPES:
            raise LatmosConfigError(f"unknown observation type {obs_type!r}; choose vector or image")
        self.layout, self.obs_type = layout, obs_type
        if obs_type == "image":
            self.renderer: ImageRenderer | None = ImageRenderer(layout, tile_size or default_tile_size(layout.width))
            t = self.renderer.tile
            self.shape = [3, layout.height * t, layout.width * t]
        else:
            self.renderer = None
            self.shape = [VECTOR_DIM]

    def __call__(self, state: TaskState) -> np.ndarray:
        return self.renderer(state) if self.renderer is not None else vector_obs(self.layout, state)

    def batch(self, states: list[TaskState]) -> np.ndarray:
        return np.stack([self(s) for s in states]) if states else np.zeros((0, *self.shape), np.float32)


def goal_states(layout: Layout) -> list[TaskState]:
    """Task states with the agent on the goal (key carried, door open), one per direction."""
    gx, gy = layout.goal_pos
    return [TaskState(gx, gy, d, True, DOOR_OPEN) for d in range(4)]
