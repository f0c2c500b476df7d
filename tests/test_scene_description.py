"""Scenes as data: the framework demo (a coacd bowl, a cabinet whose drawer slides on a prismatic
joint) loads with the stated hulls and joint, robots are told apart by role, and the dynamics stay
mirror-symmetric through contact."""

import sys
from pathlib import Path

import mujoco
import newton
import numpy as np
import pytest
import warp as wp
from newton.solvers import SolverMuJoCo
from pxr import Usd, UsdGeom, UsdPhysics

from symdex.groups import C2, mirror_xz
from symdex.sim.assets import AssetError, read_robots, scene_path
from symdex.sim.entities import RigidObject
from symdex.sim.scene_description import ArticulatedObject, Joint, Link, MeshSpec, Scene, Shape
from symdex.sim.simulation import SimConfig, Simulation
from symdex.sim.symmetry import derive_symmetry

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import author_usd  # noqa: E402
from framework_demo import BOWL, DRAWER_TRAVEL, FRAMEWORK_DEMO, half_bowl  # noqa: E402

MIRROR = np.array([1.0, -1.0, 1.0])
# Measured on Warp CPU (float32) over 20 policy steps (120 physics steps) with random mirrored
# actions, the ball rolling across the bowl and the drawer creeping shut: 8.9e-7 m, the round-off of
# the arms' forward kinematics (already 6.9e-7 m at the start); bowl and ball agree to ~3e-7 m.
MIRROR_TOL = 1e-5
CABINET = next(o for o in FRAMEWORK_DEMO.objects if o.name == "cabinet")


@pytest.fixture(scope="module")
def demo() -> Simulation:
    return Simulation(SimConfig(scene="framework_demo", num_worlds=2))


def world_shapes(sim: Simulation) -> int:
    return len(sim.model.shape_body.numpy()) // sim.num_worlds


def test_bowl_is_the_stated_convex_hulls_and_newton_keeps_them(demo):
    """coacd's hulls are written as meshes with the convexHull approximation; Newton imports each as a
    convex mesh of the same vertices (scipy's hull), not the bounding box it falls back to."""
    stage = Usd.Stage.Open(str(scene_path("framework_demo")))
    hulls = stage.GetPrimAtPath("/World/bowl/hulls").GetChildren()
    counts = [len(UsdGeom.Mesh(p).GetPointsAttr().Get()) for p in hulls]
    assert len(hulls) == BOWL.hulls == 12 and max(counts) <= BOWL.max_hull_vertices == 32
    assert all(p.GetAttribute("physics:approximation").Get() == "convexHull" for p in hulls)
    model, bowl = demo.model, RigidObject.find(demo, "/World/bowl")
    assert [int(model.shape_type.numpy()[s]) for s in bowl.shapes] == [int(newton.GeoType.CONVEX_MESH)] * BOWL.hulls
    assert [len(model.shape_source[s].vertices) for s in bowl.shapes] == counts
    assert {model.shape_source[s].maxhullvert for s in bowl.shapes} == {BOWL.max_hull_vertices}
    # The scene turns on multi-point convex contacts, so the hulls do not rock on the table.
    assert not demo.solver.mjw_model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)


def test_every_shape_kind_reaches_newton_as_itself(demo):
    kinds = {"/World/ball/collision": newton.GeoType.SPHERE, "/World/cabinet/drawer/handle": newton.GeoType.CAPSULE,
             "/World/cabinet/drawer/post_left": newton.GeoType.CYLINDER,
             "/World/cabinet/carcass/back": newton.GeoType.BOX, "/World/tote/floor": newton.GeoType.BOX}
    labels = list(demo.model.shape_label)[:world_shapes(demo)]
    for label, kind in kinds.items():
        assert demo.model.shape_type.numpy()[labels.index(label)] == int(kind), label
    assert demo.model.shape_body.numpy()[labels.index("/World/tote/floor")] == -1  # a fixture is static


def test_drawer_slides_out_on_a_passive_prismatic_joint(demo):
    model = demo.model
    slide = demo.world_joint_labels.index("/World/cabinet/joints/slide")
    dof, coord = model.joint_qd_start.numpy()[slide], model.joint_q_start.numpy()[slide]
    assert model.joint_type.numpy()[slide] == int(newton.JointType.PRISMATIC)
    limits = model.joint_limit_lower.numpy()[dof], model.joint_limit_upper.numpy()[dof]
    assert limits == (0.0, pytest.approx(DRAWER_TRAVEL))
    spec = CABINET.joints[0]
    got = [getattr(model, f"joint_{k}").numpy()[dof] for k in ("stiffness", "damping", "friction")]
    np.testing.assert_allclose(got, [spec.stiffness, spec.damping, spec.friction], rtol=1e-6)
    assert demo.solver.mjw_model.nu == demo.robot_dofs  # the drawer is not actuated
    q = model.joint_q.numpy()
    q[coord] = 0.05
    state = model.state()
    newton.eval_fk(model, wp.array(q, dtype=float, device=model.device), model.joint_qd, state)
    drawer = demo.world_body_labels.index("/World/cabinet/drawer")
    # Out towards the robots, along -x.
    np.testing.assert_allclose(state.body_q.numpy()[drawer, :3], (CABINET.pos[0] - 0.05, 0.0, 0.0), atol=1e-6)


def test_only_the_robot_role_makes_a_robot(demo):
    assert [r.name for r in demo.robots] == ["right_robot", "left_robot"] and demo.robot_dofs == 44
    symmetry = derive_symmetry(demo, C2, mirror_xz())
    assert symmetry.agent_perm == (1, 0) and symmetry.joints.dim == 44
    for body in ("/World/bowl", "/World/ball", "/World/cabinet/carcass", "/World/cabinet/drawer"):
        b = demo.world_body_labels.index(body)
        assert symmetry.body_image[b] == b  # on the mirror plane: its own image


def test_dynamics_are_mirror_symmetric_through_contact(demo):
    """World 1 starts as the mirror image of world 0 (robots through the derived joint map, the bowl
    shifted and turned, the ball rolling across it, the drawer part open on the mirror plane) and,
    under mirrored actions, every body stays the image of its partner."""
    sim, symmetry = demo, derive_symmetry(demo, C2, mirror_xz())
    rep = symmetry.joints(1)
    rng = np.random.default_rng(7)
    q = np.clip(sim.default_q + rng.normal(0.0, 0.1, sim.robot_dofs), *sim.joint_limits())[None]
    joint_q = sim.model.joint_q.numpy().reshape(2, -1)
    joint_qd = np.zeros_like(sim.model.joint_qd.numpy()).reshape(2, -1)
    bowl, ball = RigidObject.find(sim, "/World/bowl"), RigidObject.find(sim, "/World/ball")
    for obj, yaw in ((bowl, 0.2), (ball, 0.0)):
        p = joint_q[0, obj.coord:obj.coord + 3] + (0.0, 0.01, 0.0)
        quat = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])  # x y z w
        joint_q[0, obj.coord:obj.coord + 7] = [*p, *quat]
        joint_q[1, obj.coord:obj.coord + 7] = [*(MIRROR * p), *(quat * (-1, 1, -1, 1))]  # R -> H R H
    joint_qd[0, ball.dof:ball.dof + 3] = (0.25, 0.15, 0.0)
    joint_qd[1, ball.dof:ball.dof + 3] = MIRROR * (0.25, 0.15, 0.0)
    slide = sim.model.joint_q_start.numpy()[sim.world_joint_labels.index("/World/cabinet/joints/slide")]
    joint_q[:, slide] = 0.03
    sim.state_0.joint_q.assign(joint_q.ravel())
    sim.state_0.joint_qd.assign(joint_qd.ravel())
    sim.reset(np.ones(2, bool), np.concatenate([q, rep.apply(q)]))
    start = sim.body_poses()[0, :, :3].copy()
    error = 0.0
    for _ in range(20):
        a = rng.uniform(-1.0, 1.0, (1, sim.robot_dofs))
        sim.step(np.concatenate([a, rep.apply(a)]))
        p = sim.body_poses()[:, :, :3].astype(np.float64)
        assert np.isfinite(p).all() and not sim.step_overflow.numpy().any()
        error = max(error, np.abs(MIRROR * p[0] - p[1, symmetry.body_image]).max())
    moved = np.linalg.norm(p[0] - start, axis=1)
    assert moved[ball.body] > 0.01 and moved[sim.robots[0].palm_body] > 0.01, "the check needs motion"
    assert sim.state_0.joint_q.numpy()[slide] < 0.03  # the spring pulls the drawer shut
    assert error < MIRROR_TOL, f"mirror error {error:.2e} m"


def test_a_floating_articulated_object_is_an_object_with_si_joint_parameters(tmp_path):
    """A case with a hinged lid, its root free: one free and one revolute joint, limits and damping
    back in radians, and no robot in the scene."""
    hinge = Joint("hinge", "revolute", "base", "lid", axis=(0.0, 1.0, 0.0), anchor=(-0.05, 0.0, 0.035),
                  limits=(0.0, 1.5), stiffness=0.3, damping=0.02, friction=0.01, armature=0.001)
    case = ArticulatedObject("case", (Link("base", (Shape("shell", "box", (0.05, 0.04, 0.03)),), mass=0.5),
                                      Link("lid", (Shape("panel", "box", (0.05, 0.04, 0.005)),), pos=(0.0, 0.0, 0.035),
                                           mass=0.1)), (hinge,), pos=(0.0, 0.0, 0.2), fixed=False)
    path = tmp_path / "case.usda"
    author_usd.write_scene(Scene("case", (case,), table=(0.8, 1.2)), path, {})
    builder = newton.ModelBuilder()
    SolverMuJoCo.register_custom_attributes(builder)
    builder.add_usd(str(path))
    model = builder.finalize("cpu")
    assert model.joint_type.numpy().tolist() == [int(newton.JointType.FREE), int(newton.JointType.REVOLUTE)]
    keys = ("limit_lower", "limit_upper", "stiffness", "damping", "friction", "armature")
    got = [getattr(model, f"joint_{k}").numpy()[-1] for k in keys]
    np.testing.assert_allclose(got, [0.0, 1.5, 0.3, 0.02, 0.01, 0.001], rtol=1e-5)
    with pytest.raises(AssetError, match="no robot"):
        read_robots(path)


def test_an_articulation_without_a_role_is_refused(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))
    UsdPhysics.ArticulationRootAPI.Apply(UsdGeom.Xform.Define(stage, "/World/thing").GetPrim())
    stage.GetRootLayer().Save()
    with pytest.raises(AssetError, match="symdex:role None"):
        read_robots(tmp_path / "bare.usda")


def test_descriptions_are_checked():
    with pytest.raises(ValueError, match="mass"):
        Link("l", (), mass=1.0, density=500.0)
    with pytest.raises(ValueError, match="size"):
        Shape("s", "capsule", (0.1,))
    with pytest.raises(ValueError, match="even"):
        MeshSpec(half_bowl, hulls=3, max_hull_vertices=16, mirror_y=True)
    with pytest.raises(ValueError, match="limits"):
        Joint("j", "prismatic", "a", "b", (1.0, 0.0, 0.0), (0.1, 0.0))
