"""Browser dashboard (viser): symmetric rollouts side by side, their mirror error, per-subtask plots,
live training curves and rollout recordings. ``python -m symdex.dashboard --help``; a guide in
docs/dashboard.md.

Plug-in points: a ``frames.RolloutSource`` is what is shown (``rollout.SceneRollout`` for a bare
scene, ``task.TaskRollout`` for a task environment, ``recording.ReplaySource`` for a file); a
policy is any callable from observations to actions (``task.checkpoint_policy`` loads a runner
checkpoint; ``follow.CheckpointFollower`` swaps in a training run's newest one between episodes;
``task.ScriptedActions`` plays a task's scripted solution); ``training.DashboardLogWriter`` is a
runner callback for live training curves. ``page`` adds what viser's widgets lack (the tab title,
chart cursors, click-to-seek, the chart grid, a page-level status) through ``page.js``.
"""
