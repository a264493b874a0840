"""Goal-reaching evaluation of deform-wm policies: goal sets, metrics, Rerun recordings, reports.

`deform-eval` (eval.evaluate:main) plans grips toward goal shapes with a checkpoint, executes
them in the simulator, and compares the result with baselines. `eval.lerobot_env` registers
the simulator as a goal-conditioned LeRobot env plugin for `lerobot-eval`.
"""
