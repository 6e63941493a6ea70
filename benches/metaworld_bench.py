"""Python side of `promptlam-env bench`: MetaWorld 3.1.1 on MuJoCo 3.17.0.

Times `env.step` with uniform random actions (resetting at the horizon), and
offscreen rendering with mujoco.Renderer from the same moved-back free camera
with the same visual settings as the Rust side (no shadows, no multisampling).
Prints one JSON object.

Usage: metaworld_bench.py TASK STEPS FRAMES
"""

import json
import sys
import time

import numpy as np

import metaworld
from metaworld.sawyer_xyz_env import SawyerXYZEnv


def _reset_mocap_welds(self):
    import mujoco

    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i][:11] = np.array(
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]
                )


SawyerXYZEnv.reset_mocap_welds = _reset_mocap_welds


def main(task: str, steps: int, frames: int) -> None:
    import mujoco

    name = f"{task}-v3"
    mt1 = metaworld.MT1(name, seed=0)
    env = mt1.train_classes[name]()
    env.set_task(mt1.train_tasks[0])
    env.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, 4))
    start = time.perf_counter()
    for a in actions:
        _, _, _, truncated, _ = env.step(a)
        if truncated:
            env.reset()
    step_s = time.perf_counter() - start

    out = {"task": task, "env_steps_per_s": steps / step_s}
    env.model.vis.quality.shadowsize = 0
    env.model.vis.quality.offsamples = 0
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(env.model, cam)
    cam.lookat[:] = [0.0, 0.65, 0.0]
    cam.distance, cam.azimuth, cam.elevation = 2.2, 145.0, -25.0
    for size in (64, 128):
        renderer = mujoco.Renderer(env.model, size, size)
        renderer.update_scene(env.data, camera=cam)
        renderer.render()
        start = time.perf_counter()
        env.reset()
        for _ in range(frames):
            _, _, _, truncated, _ = env.step(rng.uniform(-1, 1, size=4))
            if truncated:
                env.reset()
            renderer.update_scene(env.data, camera=cam)
            renderer.render()
        out[f"render_{size}_fps"] = frames / (time.perf_counter() - start)
        renderer.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
