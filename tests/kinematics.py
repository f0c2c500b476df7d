"""Inverse kinematics for scripted solutions in the tests: a palm pose from the right arm's six joints."""

import numpy as np


def quat_to_matrix(q):
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def solve_palm_ik(sim, target_p, target_r, start, point=(0.0, 0.0, 0.0), iterations=200):
    """Damped least squares on the right arm's six joints (robot 0) from ``start`` (44 joints), with
    Newton's FK in the loop (``sim.reset`` moves every world's robots: plan before a run): the palm
    frame's ``point`` at ``target_p`` and its rotation ``target_r``."""
    palm = sim.robots[0].palm_body
    lower, upper = sim.joint_limits()
    q = np.clip(np.asarray(start, dtype=np.float64).copy(), lower, upper)

    def residual(qv):
        sim.reset(np.ones(sim.num_worlds, bool), np.tile(qv, (sim.num_worlds, 1)))
        b = sim.body_poses()[0, palm].astype(np.float64)
        r = quat_to_matrix(b[3:])
        return np.concatenate([b[:3] + r @ point - target_p, 0.1 * (r - target_r).ravel()])

    for _ in range(iterations):
        e = residual(q)
        if np.linalg.norm(e) < 1e-6:
            break
        jac = np.zeros((12, 6))
        for j in range(6):
            dq = np.zeros_like(q)
            dq[j] = 1e-4
            jac[:, j] = (residual(q + dq) - e) / 1e-4
        step = np.linalg.solve(jac.T @ jac + 1e-6 * np.eye(6), -jac.T @ e)
        q[:6] = np.clip(q[:6] + np.clip(step, -0.2, 0.2), lower[:6], upper[:6])
    assert np.linalg.norm(residual(q)) < 1e-4, f"IK did not reach {target_p} (from {start[:6]})"
    return q
