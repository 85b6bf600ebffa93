"""Meta-World benchmark for acg (the `[metaworld]` extra: `pip install .[metaworld]`).

    python -m acg.metaworld collect --tasks all --episodes 40 --out demos.npz
    python -m acg.metaworld eval --model assets/metaworld-gr00t-n15 --tasks all --methods vanilla,acg ...

Modules: `tasks` (the task set and LeRobot's difficulty groups), `envs` (the env as LeRobot builds
it), `noise` (the teleoperation noise model), `collect` (expert demonstrations), `metrics`
(ATV / JerkRMS of the end effector), `models` (a committed model's inputs from its task
embedding), `harness` (the evaluation). See docs/metaworld.md.
"""
