"""A small MuJoCo tabletop world: scene, scripted experts, rendering and masks.

``mujoco`` is imported only when an environment is made (see ``_gl.load_mujoco``),
so importing this package stays light.

    env = make_env("lift_cube", "robotwin", seed=0)
    policy = expert(env)
    for _ in range(64):
        images = env.render()           # camera -> uint8 [H, W, 3]
        env.step(policy.act())          # action: float32 [5] joint targets
    env.success()
"""

from copper_probe.data.sim.env import MASK_CLASSES, SimEnv, make_env
from copper_probe.data.sim.expert import expert
from copper_probe.data.sim.scene import LAYOUT_CAMERAS, TASKS

__all__ = ["LAYOUT_CAMERAS", "MASK_CLASSES", "TASKS", "SimEnv", "expert", "make_env"]
