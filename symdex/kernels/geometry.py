"""Small Warp functions shared by the task kernels: frames, angles, writing observation rows."""

import warp as wp


@wp.func
def rotation_angle(a: wp.mat33, b: wp.mat33) -> float:
    """Geodesic angle between two rotations; unlike a quaternion difference it has no sign ambiguity."""
    c = (wp.trace(wp.transpose(a) * b) - 1.0) * 0.5
    return wp.acos(wp.clamp(c, -1.0, 1.0))


@wp.func
def body_rotation(body_q: wp.array(dtype=wp.transform), index: int) -> wp.mat33:
    return wp.quat_to_matrix(wp.transform_get_rotation(body_q[index]))


@wp.func
def body_position(body_q: wp.array(dtype=wp.transform), index: int) -> wp.vec3:
    return wp.transform_get_translation(body_q[index])


@wp.func
def write_vec3(out: wp.array2d(dtype=float), row: int, col: int, v: wp.vec3) -> int:
    for i in range(3):
        out[row, col + i] = v[i]
    return col + 3


@wp.func
def write_mat33(out: wp.array2d(dtype=float), row: int, col: int, m: wp.mat33) -> int:
    """Row-major, the layout the 9-D rotation representation R -> Q R Q^T acts on."""
    for i in range(3):
        for j in range(3):
            out[row, col + 3 * i + j] = m[i, j]
    return col + 9


@wp.func
def normalized_joint(q: float, lower: float, upper: float) -> float:
    """Joint position scaled to [-1, 1] by its limits; equivariant because mirrored limits are negated."""
    return 2.0 * (q - lower) / (upper - lower) - 1.0


@wp.func
def yaw_rotation(yaw: float) -> wp.quat:
    return wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw)


@wp.kernel
def signed_permutation_rows(
    src: wp.array2d(dtype=float), perm: wp.array(dtype=int), sign: wp.array(dtype=float),
    dst: wp.array2d(dtype=float),
):
    """dst[r, i] = sign[i] * src[r, perm[i]]: a group element acting on every observation row."""
    r, i = wp.tid()
    dst[r, i] = sign[i] * src[r, perm[i]]
