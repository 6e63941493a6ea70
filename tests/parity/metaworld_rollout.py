"""Reference rollouts from Python MetaWorld 3.1.1 on MuJoCo 3.17.0.

For one MT10 task: builds the env through MetaWorld's MT1 benchmark, resets
it, and steps it with the task's scripted expert plus seeded Gaussian noise
(so the run covers contact, grasping and success). Writes the reset vector
(object and goal positions), the actions, and every observation, reward and
success flag as JSON, for the Rust env to replay (tests/tests/env_parity.rs).

Usage: metaworld_rollout.py TASK STEPS SEED OUT.json
"""

import json
import sys

import numpy as np

import metaworld
import metaworld.policies as policies
from metaworld.sawyer_xyz_env import SawyerXYZEnv

# MuJoCo 3.17 weld rows are 12 wide; MetaWorld writes 11 values into them.
def _reset_mocap_welds(self):
    import mujoco

    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i][:11] = np.array(
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]
                )


SawyerXYZEnv.reset_mocap_welds = _reset_mocap_welds

EXPERTS = {
    "reach": "SawyerReachV3Policy",
    "push": "SawyerPushV3Policy",
    "pick-place": "SawyerPickPlaceV3Policy",
    "door-open": "SawyerDoorOpenV3Policy",
    "drawer-open": "SawyerDrawerOpenV3Policy",
    "drawer-close": "SawyerDrawerCloseV3Policy",
    "button-press-topdown": "SawyerButtonPressTopdownV3Policy",
    "peg-insert-side": "SawyerPegInsertionSideV3Policy",
    "window-open": "SawyerWindowOpenV3Policy",
    "window-close": "SawyerWindowCloseV3Policy",
}


def main(task: str, steps: int, seed: int, out: str) -> None:
    name = f"{task}-v3"
    mt1 = metaworld.MT1(name, seed=seed)
    env = mt1.train_classes[name]()
    env.set_task(mt1.train_tasks[0])
    expert = getattr(policies, EXPERTS[task])()
    rng = np.random.default_rng(seed)

    obs0, _ = env.reset()
    record = {
        "task": task,
        "rand_vec": np.asarray(env._last_rand_vec, dtype=np.float64).tolist(),
        "obs0": obs0.tolist(),
        "actions": [],
        "obs": [],
        "rewards": [],
        "success": [],
        "expert_actions": [],
    }
    obs = obs0
    for _ in range(steps):
        clean = np.asarray(expert.get_action(obs), dtype=np.float64)
        action = np.clip(clean + rng.normal(0.0, 0.1, size=4), -1.0, 1.0)
        obs, reward, _, truncated, info = env.step(action)
        record["expert_actions"].append(clean.tolist())
        record["actions"].append(action.tolist())
        record["obs"].append(np.asarray(obs, dtype=np.float64).tolist())
        record["rewards"].append(float(reward))
        record["success"].append(bool(info["success"]))
        if truncated:
            break
    with open(out + ".tmp", "w") as f:
        json.dump(record, f)
    import os

    os.replace(out + ".tmp", out)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
