"""The tests' lit OpenGL scene for the fitting tests: the synthetic rig's views of a clone at a
known posture and head pose."""
from __future__ import annotations

import numpy as np

from render.camera import so3_exp, so3_log
from tracker.tracking.fit import State

#: The posture and the head's turn away from the rig pose that the scene renders.
P_SCENE = np.array([1.2, 0.4, -0.3, -0.5, 0.8, 0.6])
TURN = np.array([0.03, -0.05, 0.02])


def lit_scene(clone, width: int, height: int, shift=(0.0, 0.0, 0.0)):
    """(cameras, State, images): `tracker.rig.synth.rig`'s views (width × height), the state (P_SCENE,
    the rig pose turned by TURN and moved by `shift` mm) and lit GL renders of it (BGR, as videos)."""
    from render.gl import Renderer
    from tracker.rig.synth import rig

    cams, rot, trans = rig(clone, width, height)
    rot = so3_log(so3_exp(rot) @ so3_exp(TURN))
    trans = trans + np.asarray(shift, np.float64)
    with Renderer(clone, texture_size=512) as r:
        images = [r.render(c, P_SCENE, rot, trans)[..., ::-1].copy() for c in cams]
    return cams, State.from_pose(P_SCENE, rot, trans), images
