"""An evaluation episode as an interactive 3-D replay: brax's HTML viewer (`brax.io.html`).

brax's viewer needs the env's `System` and, per frame, only the bodies' world positions and orientations (a
pipeline state's `x`: MJX's `xpos[1:]`, `xquat[1:]`). A recorded episode keeps every coordinate (`qpos`, the
goal's and an obstacle's joints too) every `frame_stride` low-level steps; MuJoCo's own forward kinematics on the
CPU turns each into the bodies' poses, so a replay needs neither JAX nor the episode run again, and works the
same for the reachers and brax's suite. At 500 Hz a frame every 8 steps (62.5 frames a second) keeps a
1000-step episode to 125 frames; the viewer plays them at the episode's own speed.

The file is self-contained data; the viewer's JavaScript (three.js and brax's viewer) loads from a CDN when it is
opened in a browser.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

REPLAY_FPS = 60.0  # frames a second a replay aims at (the stride rounds it: 62.5 at 500 Hz)


def frame_stride(dt: float) -> int:
    """Low-level steps between two replay frames."""
    return max(1, round(1.0 / (REPLAY_FPS * dt)))


@dataclass(frozen=True)
class Frame:
    """What brax's HTML serialiser reads of a pipeline state: `x`, the bodies' poses (world body excluded)."""

    x: object  # brax.base.Transform


def frames(mj_model: mujoco.MjModel, qpos: np.ndarray) -> list[Frame]:
    """One frame per row of `qpos` (frames, nq): the bodies' poses by MuJoCo's forward kinematics."""
    from brax.base import Transform

    data = mujoco.MjData(mj_model)
    out = []
    for q in np.asarray(qpos, np.float64).reshape(-1, mj_model.nq):
        data.qpos[:] = q
        mujoco.mj_kinematics(mj_model, data)
        out.append(Frame(Transform(pos=data.xpos[1:].copy(), rot=data.xquat[1:].copy())))
    return out


def replay_html(env, trace: dict) -> str:
    """The brax viewer page of a recorded episode (`cache.trace_record`), played at the episode's speed."""
    from brax.io import html

    frame_dt = float(trace["dt"]) * int(trace["qpos_stride"])
    sys = env.sys.tree_replace({"opt.timestep": frame_dt})  # the viewer plays one frame per opt.timestep
    return html.render(sys, frames(env.mj_model, np.asarray(trace["qpos"])), height="100vh", colab=False)
