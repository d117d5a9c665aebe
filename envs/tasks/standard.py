"""ManiSkill's own tabletop tasks with the memory tasks' robot, cameras and controller.

No copies of their code: only the kwargs that give them the Panda with a wrist
camera and a time limit long enough for a scripted expert.
"""

from __future__ import annotations

STANDARD_TASKS = {
    # task id: control steps allowed (ManiSkill's defaults are tuned for RL, too short for experts)
    "PickCube-v1": 150,
    "PushCube-v1": 150,
    "StackCube-v1": 250,
}

INSTRUCTIONS = {
    "PickCube-v1": "pick up the red cube and move it to the green target",
    "PushCube-v1": "push the cube onto the red and white target",
    "StackCube-v1": "stack the red cube on top of the green cube",
}


# Objects ManiSkill hides from a task's cameras that its instruction names. PickCube hides its goal (its own RL
# observations carry the goal position as state); our policies see the task through the cameras, and without the
# green target in view the second half of every PickCube demonstration (carry the cube to the goal) depends on
# something the policy cannot observe, which a behaviour-cloned policy learns as a flight to the average goal.
SHOWN_OBJECTS = {"PickCube-v1": ("goal_site",)}


def standard_task_kwargs(task: str) -> dict:
    return {"robot_uids": "panda_wristcam"}
