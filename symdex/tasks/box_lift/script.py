"""Box-lift's scripted solution: both palms squeeze the box's sides and carry it to the goal.

Right-arm joint waypoints from inverse kinematics (the left arm's are their mirror image, planned on
the mirrored box), tracked at the action's rate limit, both arms moving on from a waypoint together
so that neither pushes or lifts the box alone.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..observations import PALM_SURFACE_POINT
from ..scripting import PlanFollower, plan_for_arm, solve_palm_ik
from . import PALM_FACE_REAR_HALF, RIGHT_APPROACH

if TYPE_CHECKING:
    from ...sim.simulation import Simulation
    from . import BoxLiftEnv

READY_OUTWARDS, READY_ABOVE = 0.06, 0.15  # the ready pose's palm, from the nominal grasp point (m)
# At stage 0 the box sits at its nominal pose, where squeezing it with the palms upright brings the
# two upper arms together above it (link 3 on link 3): turning the palms 0.3 rad about the sides'
# normals keeps the arms apart (the alignment gate allows 0.5 rad). Later stages move the box away
# from there, where upright palms do better (stages 5 and 10, seeds 0-7: 5 of 8 succeed upright,
# 3 and 2 tilted).
TILT = 0.3
# The palms' lift target over the goal: the box rides lower than the palms aim, as the arms sag and
# the box slides down between the tilted palms. 4 cm was enough on the convex collider's contacts
# (the box peaked at the goal's 0.18 m), not on the box-box primitive's (native_ccd off), where the
# tilted grip let the box slide 5 cm further and it peaked at 0.13 m, outside the goal's 5 cm. From
# 8 cm the box peaks at 0.183 m on the task's physics (success at step 54) and 0.171 m at 1/60 s
# substeps with the primitive and solver 4 / 2 (step 57).
LIFT_OVER_GOAL = 0.08


def grasp_point(env: BoxLiftEnv, box_p, box_r, agent: int) -> np.ndarray:
    """The target for an arm's palm point: on the side facing it, the face's wrist end at the rear edge."""
    half_x, half_y, _ = env.box_half_extents
    return box_p + box_r @ [PALM_FACE_REAR_HALF - half_x, (-1.0 if agent == 0 else 1.0) * half_y, 0.0]


# How far into the box's side each palm aims: the grip the PD controllers' error holds it by. At
# 2 cm stage-10 seed 1's box was never lifted at 1/100 s or 1/80 s substeps (configs/box_lift.toml);
# 3 cm lifts it at 1/80 s, 1/100 s, 1/120 s and on the task default alike (stage-10 seeds 0-7: 8 of
# 8 on each).
SQUEEZE_DEPTH = 0.03


def squeezed_at(env: BoxLiftEnv, box_p, box_yaw: float) -> np.ndarray:
    """The right palm point's target SQUEEZE_DEPTH into the side of a box at ``box_p`` turned by ``box_yaw``."""
    box_r = _yawed(box_yaw)
    return grasp_point(env, box_p, box_r, 0) - SQUEEZE_DEPTH * (box_r @ [0.0, -1.0, 0.0])


def _yawed(angle: float) -> np.ndarray:
    return np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])


def _tilted(angle: float) -> np.ndarray:  # about the box's y axis, the side's normal
    return np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])


def squeeze_and_lift_plan(env: BoxLiftEnv, planner: Simulation, box_p, box_yaw: float, start: np.ndarray,
                          tilt: float = TILT) -> list[tuple[np.ndarray, str]]:
    """The right arm's stops from the ready pose ``start``: over to the box's pose (the palm kept
    out from the side and above the box's top), down to 4 cm beside the grasp point, 2 cm into the
    box side, then on with the box to LIFT_OVER_GOAL above the goal, turning it to the goal's yaw
    over the last two thirds of the rise. ``tilt`` turns the palm about the side's normal."""
    box_r = _yawed(box_yaw)
    outwards = box_r @ [0.0, -1.0, 0.0]
    nominal = np.array([0.1, 0.0, box_p[2]])
    ready = grasp_point(env, nominal, np.eye(3), 0) + [0.0, -READY_OUTWARDS, READY_ABOVE]
    grasp = grasp_point(env, box_p, box_r, 0)
    over = grasp + READY_OUTWARDS * outwards + [0.0, 0.0, READY_ABOVE]
    targets = [(ready + (over - ready) * t, _yawed(box_yaw * t) @ _tilted(tilt * t), f"over {i}")
               for i, t in enumerate(np.linspace(0.2, 1.0, 5), start=1)]
    beside = grasp + 0.04 * outwards
    targets += [(beside, box_r @ _tilted(tilt), "beside"),
                (squeezed_at(env, box_p, box_yaw), box_r @ _tilted(tilt), "squeeze")]
    # The goal is unrotated and the last stage's boxes start up to 0.7 rad off it, past the hold's 0.5:
    # the palms stay on the box's sides while it turns about its centre, once it is off the table.
    lift = np.asarray(env.task.goal) + [0.0, 0.0, LIFT_OVER_GOAL] - box_p
    for i, (t, turned) in enumerate(((1 / 3, 0.0), (2 / 3, 0.5), (1.0, 1.0)), 1):
        yaw = box_yaw * (1.0 - turned)
        targets.append((squeezed_at(env, box_p + lift * t, yaw), _yawed(yaw) @ _tilted(tilt), f"lift {i}"))
    stops, q = [], start
    for target_p, target_r, phase in targets:
        q = solve_palm_ik(planner, target_p, target_r @ RIGHT_APPROACH, q, point=PALM_SURFACE_POINT)
        stops.append((np.concatenate([q[:6], start[6:22]]), phase))
    return stops


def scripted_solution(env: BoxLiftEnv, world: int, planner: Simulation, tilt: float | None = None) -> PlanFollower:
    """The squeeze and lift in world ``world``, planned from where its box is now; ``tilt`` (default:
    TILT at stage 0, else none) turns the palms about the sides' normals."""
    if tilt is None:
        tilt = TILT if env.curriculum_stage == 0 else 0.0
    box = env.sim.body_poses()[world, env.layout.box_body].astype(np.float64)
    box_p, box_yaw = box[:3], 2 * np.arctan2(box[5], box[6])  # the box rests upright: its turn is a yaw
    start = env.start_pose.numpy().astype(np.float64)
    plans = [plan_for_arm(env, arm, start, lambda view: squeeze_and_lift_plan(
        env, planner, view @ box_p, view[1, 1] * box_yaw, start, tilt)) for arm in range(env.num_agents)]
    command = env.sim.command

    def there(arm: int, stop: int) -> bool:
        joints = slice(22 * arm, 22 * arm + 22)
        return np.abs(plans[arm][stop][0] - command.numpy()[world, joints]).max() < 1e-3

    stop_of = {phase: k for k, (_, phase) in enumerate(plans[0])}

    def may_leave(arm, phase, arrived, steps, phases):
        # Both arms from the same waypoint at the same step: the other arm's command is at this stop too.
        return arrived > 0 and all(there(other, stop_of[phase]) for other in range(len(plans)) if other != arm)

    return PlanFollower(env, world, plans, may_leave)
