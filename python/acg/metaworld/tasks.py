"""The Meta-World v3 tasks of this benchmark and LeRobot's difficulty groups.

The groups are LeRobot 0.4.4's `DIFFICULTY_TO_TASKS` (lerobot/envs/metaworld_config.json), the
task descriptions its `TASK_DESCRIPTIONS`, and the experts its `TASK_POLICY_MAPPING` (classes of
`metaworld.policies`); only the entries of the tasks used here are copied, so that the harness does
not need LeRobot installed.
"""

from __future__ import annotations

from typing import Dict, List

# task -> (LeRobot difficulty group, metaworld.policies class, LeRobot's task description)
TASKS: Dict[str, tuple] = {
    "button-press-v3": ("easy", "SawyerButtonPressV3Policy", "Press a button"),
    "drawer-open-v3": ("easy", "SawyerDrawerOpenV3Policy", "Open a drawer"),
    "reach-v3": ("easy", "SawyerReachV3Policy", "Reach a goal position"),
    "door-open-v3": ("easy", "SawyerDoorOpenV3Policy", "Open a door with a revolving joint"),
    "peg-insert-side-v3": ("medium", "SawyerPegInsertionSideV3Policy", "Insert a peg sideways"),
    "push-wall-v3": ("medium", "SawyerPushWallV3Policy", "Bypass a wall and push a puck to a goal"),
    "assembly-v3": ("hard", "SawyerAssemblyV3Policy", "Pick up a nut and place it onto a peg"),
    "pick-place-v3": ("hard", "SawyerPickPlaceV3Policy", "Pick and place a puck to a goal"),
    "push-v3": ("hard", "SawyerPushV3Policy", "Push the puck to a goal"),
    "shelf-place-v3": ("very_hard", "SawyerShelfPlaceV3Policy", "Pick and place a puck onto a shelf"),
}

GROUPS: List[str] = ["easy", "medium", "hard", "very_hard"]

# The tasks of --quick: one easy, one medium, one hard (the fine-grained ones).
QUICK_TASKS: List[str] = ["button-press-v3", "peg-insert-side-v3", "pick-place-v3"]


def group_of(task: str) -> str:
    return TASKS[task][0]


def parse_tasks(spec: str) -> List[str]:
    """`all`, or a comma-separated list of the tasks above (in the given order, no repeats)."""
    if spec.strip() == "all":
        return list(TASKS)
    names = [t.strip() for t in spec.split(",") if t.strip()]
    if not names:
        raise ValueError("--tasks: empty list")
    for t in names:
        if t not in TASKS:
            raise ValueError(f"--tasks: unknown task {t!r} (known: {', '.join(TASKS)}, or all)")
    if len(set(names)) != len(names):
        raise ValueError(f"--tasks: a task is listed twice in {spec!r}")
    return names
